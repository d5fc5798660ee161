"""Robustness study pieces: the noisy-measurement wrapper and the report (the whole study on
the tiny preset is in the slow tier)."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.eval.robustness import NoisyController, Row, breaks, markdown
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import SimConfig, simulate_with_gains

ROOT = Path(__file__).resolve().parents[2]


@dataclasses.dataclass(frozen=True)
class Proportional:
    """U_j = -gain * p_j (a sampled output feedback, enough to exercise the wrapper)."""

    gain: float = 0.5
    feedback: Feedback = Feedback.NONE

    def init(self, params, lam):
        return ()

    def step(self, params, state, p):
        return state, -self.gain * p


_CFG = SimConfig(T=0.2, control_every=2)
# static controller: equal wrappers share one compilation
_sim = jax.jit(simulate_with_gains, static_argnames=("cfg", "controller"))
_gains = jax.jit(gains, static_argnums=1)


def _run(ctrl):
    lam = chebyshev_lam(8.8, _CFG.x)
    k1, g1 = _gains(lam, _CFG.kernel)
    u0 = jnp.sin(jnp.pi * jnp.asarray(_CFG.x)).at[-1].set(0.0)
    return _sim(lam, k1, g1, u0, cfg=_CFG, controller=ctrl)


def test_noise_free_wrapper_is_the_base_controller_and_noise_is_reproducible():
    base = _run(Proportional())
    np.testing.assert_allclose(np.asarray(_run(NoisyController(Proportional(), 0.0)).U),
                               np.asarray(base.U), rtol=0, atol=1e-13)
    a, b = _run(NoisyController(Proportional(), 0.1)), _run(NoisyController(Proportional(), 0.1))
    np.testing.assert_array_equal(np.asarray(a.U), np.asarray(b.U))  # fixed seed
    dU = np.asarray(a.U) - np.asarray(base.U)
    # the first sample's U = -0.5 (p + n): its deviation is -0.5 n, of the size of 0.5 sigma
    assert 0 < np.max(np.abs(dU)) < 5 * 0.5 * 0.1 * 4
    assert np.std(dU[::2][:20]) > 0.005


def test_breaks_and_markdown():
    rows = [Row("nominal", 6.5, "sin(pi x)", "mod", 1e-5, 0.03, 0.02, 1e-5),
            Row("noise sigma=0.5", 6.5, "sin(pi x)", "mod", 3.0, 0.9, 0.8, 3.0),
            Row("nominal", 6.5, "sin(pi x)", "kernel-operator", float("nan"), 1.0, 1.0, 1.0),
            Row("nominal", 6.5, "sin(pi x)", "backstepping", 1e-8, 0.0, 0.0, 1e-8)]
    b = breaks(rows)
    assert b == {"mod": ["noise sigma=0.5 (nu=6.5)"], "kernel-operator": ["nominal (nu=6.5)"],
                 "backstepping": []}
    md = markdown(rows)
    assert "| nominal | 6.5 | sin(pi x) | mod | 1.000e-05 |" in md
    assert "**backstepping**: stabilised in every case" in md


@pytest.mark.slow
def test_robustness_cli_on_tiny(tmp_path):
    def rdjax(*a):
        r = subprocess.run([sys.executable, "-m", "rdjax", *map(str, a)], capture_output=True,
                           text=True, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-3000:]

    rdjax("data", "--config", "tiny", "--workdir", tmp_path)
    rdjax("train", "--config", "tiny", "--loss", "mod", "--workdir", tmp_path, "--no-progress")
    rdjax("robustness", "--config", "tiny", "--workdir", tmp_path, "--T", "0.6")
    import json

    rows = json.loads((tmp_path / "eval" / "robustness.json").read_text())
    scen = {r["scenario"] for r in rows}
    assert {"nominal", "nu outside [4, 9]", "unseen u0", "noise sigma=0.1", "period x2",
            "T=0.6"} <= scen
    assert (tmp_path / "eval" / "robustness_nu.png").stat().st_size > 10_000
    assert "## Robustness" in (tmp_path / "report.md").read_text()
