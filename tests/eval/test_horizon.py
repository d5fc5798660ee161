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
from rdjax.eval.horizon import CLIMB, FLOOR, climb, long_horizon, markdown, summary, verdict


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


def test_climb_after_table_1s_horizon():
    """A loop that falls to T = 2, climbs back to 5x its value there by 6.5 s and then decays
    passes the verdict, and the climb says how far and when; one that only falls climbs 1x;
    one below the floor from T = 2 on has no climb (float noise), nor has one that blew up."""
    t = np.linspace(0.0, 30.0, 3001)
    bump = 1e-4 * np.exp(-t) + 5e-4 * np.exp(-2.0) * np.exp(-((t - 6.5) / 1.5) ** 2) \
        * np.where(t > 2, 1.0, 0.0) + 1e-12
    ref = float(bump[200])
    v = verdict(t, bump, t_ref=2.0)
    assert v["verdict"] == "decays" and v["t_ref"] == 2.0 and v["t_peak"] == pytest.approx(6.5)
    assert v["climb"] == pytest.approx(float(bump[200:].max()) / ref, rel=1e-12)
    assert 4.0 < v["climb"] < 6.0
    falls = verdict(t, 1e-2 * np.exp(-t), t_ref=2.0)
    assert falls["climb"] == 1.0 and falls["t_peak"] == 2.0
    assert verdict(t, 1e-9 * np.exp(-t) * (1 + t ** 2), t_ref=2.0)["climb"] is None
    assert verdict(t, np.full_like(t, np.inf), t_ref=2.0)["climb"] is None
    assert "climb" not in verdict(t, bump)  # without t_ref: the robustness study's rows
    assert climb(t, bump, 2.0) == {k: v[k] for k in ("t_ref", "l2_ref", "t_peak", "l2_peak",
                                                         "climb")}


def test_summary_and_markdown_name_a_climb():
    row = dict(nu=8.8, controller="finetuned", t_mid=5.0, l2_mid=7e-5, t_before=20.0,
               l2_before=4e-6, T=30.0, l2_end=1.2e-7, verdict="decays", t_ref=2.0,
               l2_ref=1.7e-5, t_peak=6.5, l2_peak=8.3e-5, climb=8.3e-5 / 1.7e-5)
    flat = {**row, "controller": "backstepping", "t_peak": 2.0, "climb": 1.0}
    low = {**row, "controller": "mod", "climb": CLIMB * 0.99}
    line = summary([flat, row, low])
    assert line == ("long horizon (T = 30 s): every controller decays; climbing back after "
                    "T = 2 s to 2x or more: finetuned 4.9x at nu 8.8")
    md = markdown([flat, row]).splitlines()
    assert md[0].endswith("| largest norm u after 2 s / norm u(2) |")
    assert md[2].endswith("| decays | 1 |") and md[3].endswith("| decays | 4.9x at 6.5 s |")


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
    # every row also says how far it climbs after Table 1's horizon (the tiny config's T)
    assert all(r["t_ref"] == pytest.approx(sim.T, abs=sim.dt_sample) for r in rows)
    assert got["backstepping"]["climb"] in (None, 1.0)  # below the floor, or only falling
    assert got["mod"]["climb"] > 1.0 and got["mod"]["t_peak"] == got["mod"]["T"]  # the drift
