"""experiments/tour.ipynb executes top to bottom (nbclient, on this interpreter's own ipykernel)
and prints the numbers it should: the kernel against its Bessel closed form, the blessed
model's closed loop at nu = 6.5, the gradient against a finite difference."""

import re
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "experiments" / "tour.ipynb"


def _number(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in the notebook's output:\n{text}"
    return float(m.group(1))


# measured on the 2-core CPU beside a training run: 36-76 s to execute (64 s for this test)
@pytest.mark.slow
def test_tour_notebook_executes_and_checks_out(monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")  # the kernel inherits it: no figures rendered
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # which interpreter ran it: "python3" must be this one's ipykernel (the venv), not another
    nb.cells.append(nbformat.v4.new_code_cell("import sys; print('kernel prefix:', sys.prefix)"))
    NotebookClient(nb, timeout=120, kernel_name="python3",
                   resources={"metadata": {"path": str(ROOT)}}).execute()
    out = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                  for o in c.outputs if o.get("name") == "stdout")

    assert f"kernel prefix: {sys.prefix}\n" in out
    # (a) constant lam = 50: the kernel against -lam y I1(z)/z (measured: 1.6e-08 relative)
    assert _number(r"max \|k - k_Bessel\| = .*relative (\S+)\)", out) < 1e-7
    assert _number(r"max \|k1 - k\(1, \.\)\| = (\S+)", out) < 1e-12
    # (b) the model's own period, and its Table 1 row at nu = 6.5 (5.6e-08 / 5.5e-03 / 6.8e-03)
    assert "deeponet-lti, control period 0.5 ms, 4000 samples" in out
    assert _number(r"backstepping: norm u\(T\) = (\S+)", out) < 1e-6
    assert _number(r"network: +norm u\(T\) = ([^,]+),", out) < 1e-4
    assert _number(r"E_u = ([^,]+),", out) < 1e-2
    assert _number(r"E_U = (\S+)", out) < 1e-2
    # (c) the gradient through the scan, and a finite difference along a random direction
    gnorm = _number(r"global norm of dJ/dw = (\S+)", out)
    assert 0 < gnorm < 1e3
    assert _number(r"five-point stencil .* relative difference (\S+)", out) < 1e-3
