"""The long-horizon check (rdjax.eval.horizon): the verdict on known curves, and on closed
loops built to decay, to settle at a residual and to drift up."""

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.config import get_config
from rdjax.data.sampling import sim_config
from rdjax.eval.controllers import build_controllers
from rdjax.eval.horizon import FLOOR, long_horizon, markdown, summary, verdict


@pytest.mark.parametrize("curve, expected", [
    (lambda t: np.exp(-3 * t), "decays"),
    (lambda t: 1e-4 + 0 * t, "stalls"),  # the LSTM residual above the floor
    (lambda t: 1e-4 * np.exp(-0.05 * t), "stalls"),  # decaying, but not 10x in 25 s
    (lambda t: 1e-5 * (1 + t), "grows"),  # the drift seen at nu = 8.8
    (lambda t: np.where(t < 5, np.exp(-t), 1e-8), "decays"),  # settled below FLOOR
    (lambda t: np.where(t < 25, np.exp(-t), 1e-4), "grows"),  # fine until the end
])
def test_verdict_on_known_curves(curve, expected):
    t = np.linspace(0.0, 30.0, 3001)
    v = verdict(t, curve(t))
    assert v["verdict"] == expected, v
    assert (v["t_mid"], v["t_before"], v["T"]) == (5.0, 20.0, 30.0)


def test_marks_shrink_with_a_short_horizon():
    v = verdict(np.linspace(0.0, 3.0, 301), np.exp(-np.linspace(0.0, 3.0, 301)))
    assert (v["t_mid"], v["t_before"]) == (1.0, 2.0) and v["verdict"] == "stalls"  # e^-2 > 1/10


@dataclasses.dataclass(frozen=True)
class Offset:
    """A sampled controller plus bias + ramp * (samples so far)."""

    base: object
    bias: float = 0.0
    ramp: float = 0.0

    @property
    def feedback(self):
        return self.base.feedback

    def init(self, params, lam):
        return (self.base.init(params, lam), jnp.zeros(()))

    def step(self, params, state, p):
        base, k = state
        base, U = self.base.step(params, base, p)
        return (base, k + 1), U + self.bias + self.ramp * k


def test_long_horizon_tells_decay_from_a_residual_and_a_drift(tmp_path):
    cfg = get_config("tiny")
    sim = sim_config(cfg.data)
    ctrls, params, _ = build_controllers(cfg, sim, Path(tmp_path), None, lambda s: None)
    digital, every = ctrls["digital-backstepping"]
    mine = {"mse": (Offset(digital, bias=1e-2), every),  # a residual: settles near 1e-3
            "mod": (Offset(digital, ramp=1e-5), every)}  # a drift up
    rows = long_horizon(sim, mine, params, (6.5,), T=cfg.eval.long_T)
    got = {r["controller"]: r for r in rows}
    assert {k: r["verdict"] for k, r in got.items()} == {
        "backstepping": "decays", "mse": "stalls", "mod": "grows"}, markdown(rows)
    assert got["backstepping"]["l2_end"] < FLOOR
    assert got["mse"]["l2_end"] > 1e-4 and got["mod"]["l2_end"] > got["mod"]["l2_before"]
    assert summary(rows).startswith("long horizon (T = 3 s): mse stalls at nu 6.5; mod grows")
