"""``pip install .`` (a wheel, not editable) into a clean virtual environment gives a working
command line and the blessed models by name, with no source checkout in sight (slow tier:
it installs jax and the other dependencies, from PyPI or pip's cache)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rdjax

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]


def sh(*args, cwd=None, timeout=900):
    r = subprocess.run(list(map(str, args)), cwd=cwd, capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, f"{' '.join(map(str, args))}:\n{r.stdout[-2000:]}{r.stderr[-3000:]}"
    return r


def test_wheel_in_a_clean_venv(tmp_path):
    sh(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", tmp_path / "dist", ROOT)
    (whl,) = (tmp_path / "dist").glob("rdjax-*.whl")
    venv = tmp_path / "venv"
    sh(getattr(sys, "_base_executable", sys.executable), "-m", "venv", venv)
    sh(venv / "bin" / "pip", "install", "-q", whl)
    away = tmp_path / "elsewhere"  # no checkout here or above
    away.mkdir()
    exe = venv / "bin" / "rdjax"

    r = sh(exe, "--version", cwd=away)
    assert r.stdout.startswith(f"rdjax {rdjax.__version__} (jax "), r.stdout
    r = sh(venv / "bin" / "python", "-c",
           "import rdjax, rdjax.models.checkpoint as c; print(rdjax.__file__); print(c.PRETRAINED)",
           cwd=away)
    where, models = r.stdout.split()
    assert where.startswith(str(venv)) and models.startswith(str(venv)), r.stdout

    sh(exe, "simulate", "--nu", "6.5", "--u0-sine", "1", "--controller", "backstepping",
       "--T", "0.2", "--out", "bs.npz", cwd=away)
    name = "paper-05ms-lti-floor-finetuned"
    argv = ["simulate", "--nu", "6.5", "--u0-sine", "1", "--controller", "neural",
            "--checkpoint", name, "--T", "0.2"]
    sh(exe, *argv, "--out", "nn.npz", cwd=away)

    # the installed copy of the model is the committed one: the same closed loop as here
    from rdjax.cli import main

    assert main([*argv, "--out", str(tmp_path / "here.npz")]) == 0
    a, b = np.load(away / "nn.npz"), np.load(tmp_path / "here.npz")
    np.testing.assert_allclose(a["U"], b["U"], rtol=1e-6, atol=1e-12)
    assert np.load(away / "bs.npz")["l2"][-1] < np.load(away / "bs.npz")["l2"][0]
