"""Robustness study (issue 6): the controllers of an evaluation outside the conditions they were
trained in.  Every scenario is a set of (lam, u0) cases run through ``rdjax.eval.cases`` against
backstepping on the same plant, grid and solver:

    nominal      nu = 4.3, 6.5, 8.8, u0 = sin(pi x), the data's T (Table 1's cases)
    nu           nu = 3, 3.5, 9.5, 10: outside the training range [4, 9] (u0 = sin(pi x))
    ic           unseen initial conditions (the training family is 6 decaying sine modes):
                 a bump 16 x^2 (1 - x)^2, 4 x (1 - x) e^x, and 0.5 sin(8 pi x)
    noise        p_j + N(0, sigma^2) read by the sampled controllers (the networks and digital
                 backstepping, whose observer is fed the same samples), sigma = 0.01, 0.1,
                 0.5 (p(0) = pi for sin(pi x)); backstepping's continuous observer and the
                 sampled exact law (continuous observer) cannot see it
    period       the learned controllers held for twice their training period (digital
                 backstepping re-discretised for that period)
    horizon      T = 5 s (practical stability: ||u|| settles at a level set by the
                 approximation error, paper Theorem 2); reported with max ||u|| over [T-1, T]

A controller counts as stabilised when ||u(T)|| <= 1e-2 (as in the test-split statistics).
"""

from __future__ import annotations

import dataclasses
from dataclasses import replace
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.eval.cases import ORDER, evaluate_cases
from rdjax.eval.metrics import stabilised
from rdjax.numerics.digital import DigitalBackstepping
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import Controller, SimConfig

NOMINAL_NUS = (4.3, 6.5, 8.8)
OUTSIDE_NUS = (3.0, 3.5, 9.5, 10.0)
NOISE_SIGMAS = (0.01, 0.1, 0.5)


class NoisyState(NamedTuple):
    base: Any
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class NoisyController:
    """Any sampled controller reading p_j + sigma * N(0, 1) (fixed seed per case)."""

    base: Controller
    sigma: float
    seed: int = 0

    @property
    def feedback(self) -> Feedback:
        return self.base.feedback

    def init(self, params, lam):
        key = jax.random.fold_in(jax.random.key(self.seed),
                                 jnp.int32(jnp.round(1e3 * jnp.sum(jnp.abs(lam)))))
        return NoisyState(self.base.init(params, lam), key)

    def step(self, params, state: NoisyState, p):
        key, sub = jax.random.split(state.key)
        noisy = p + self.sigma * jax.random.normal(sub, (), p.dtype)
        base, U = self.base.step(params, state.base, noisy)
        return NoisyState(base, key), U


def initial_conditions(x: np.ndarray) -> dict[str, np.ndarray]:
    ics = {
        "bump 16x^2(1-x)^2": 16 * x**2 * (1 - x) ** 2,
        "4x(1-x)e^x": 4 * x * (1 - x) * np.exp(x),
        "0.5 sin(8 pi x)": 0.5 * np.sin(8 * np.pi * x),
    }
    for v in ics.values():
        v[[0, -1]] = 0.0
    return ics


class Row(NamedTuple):
    scenario: str
    nu: float
    ic: str
    controller: str
    l2T: float
    E_U: float
    E_u: float
    tail_max: float  # max ||u(t)|| over the last second (or the last 20 % for short runs)


def _rows(scenario, nus, ic_names, m, tr, sim: SimConfig, keep=None) -> list[Row]:
    n_tail = max(1, min(int(round(1.0 / sim.dt_sample)), sim.n_samples // 5))
    out = []
    names = [n for n in ORDER if n in m] + [n for n in m if n not in ORDER]
    for i, (nu, ic) in enumerate(zip(nus, ic_names)):
        for name in names:
            if keep is not None and name not in keep:
                continue
            mm = m[name]
            out.append(Row(
                scenario, float(nu), ic, name, float(mm.l2T[i]),
                float(mm.E_U[i]), float(mm.E_u[i]),
                float(np.max(np.asarray(tr[name].l2[i])[-n_tail:])),
            ))
    return out


def run_study(sim: SimConfig, controllers: dict, params: dict, *, log=print,
              horizon: float = 5.0):
    """All scenarios; returns (rows, {"nu": (nus, l2T by controller), "T5": (t, l2 by
    controller at nu = 6.5)}) for the figures."""
    x = sim.x
    sin1 = np.sin(np.pi * x)
    sin1[[0, -1]] = 0.0
    sampled = {n: c for n, c in controllers.items() if c[0].feedback is Feedback.NONE
               and n != "open-loop"}
    rows: list[Row] = []
    figs: dict = {}

    def cases(nus, u0s, cfg=sim, ctrls=controllers):
        lams = np.asarray(chebyshev_lam(jnp.asarray(nus), x))
        return evaluate_cases(lams, np.asarray(u0s), cfg=cfg, controllers=ctrls, params=params,
                              chunk=len(nus))

    nus = NOMINAL_NUS + OUTSIDE_NUS
    m, tr = cases(nus, np.repeat(sin1[None], len(nus), 0))
    rows += _rows("nominal", NOMINAL_NUS, ["sin(pi x)"] * 3,
                  {k: _take(v, slice(0, 3)) for k, v in m.items()},
                  {k: _take(v, slice(0, 3)) for k, v in tr.items()}, sim)
    rows += _rows("nu outside [4, 9]", OUTSIDE_NUS, ["sin(pi x)"] * 4,
                  {k: _take(v, slice(3, None)) for k, v in m.items()},
                  {k: _take(v, slice(3, None)) for k, v in tr.items()}, sim)
    order = np.argsort(nus)
    figs["nu"] = (np.asarray(nus)[order], {k: np.asarray(v.l2T)[order] for k, v in m.items()})
    log("robustness: nominal and nu outside the range done")

    ics = initial_conditions(x)
    for nu in (6.5,):
        m, tr = cases([nu] * len(ics), np.stack(list(ics.values())))
        rows += _rows("unseen u0", [nu] * len(ics), list(ics), m, tr, sim)
    log("robustness: unseen initial conditions done")

    if sampled:
        for sigma in NOISE_SIGMAS:
            noisy = {n: (NoisyController(c[0], sigma), *c[1:]) for n, c in sampled.items()}
            m, tr = cases(NOMINAL_NUS, np.repeat(sin1[None], 3, 0), ctrls=noisy)
            rows += _rows(f"noise sigma={sigma}", NOMINAL_NUS, ["sin(pi x)"] * 3, m, tr, sim,
                          keep=set(noisy))
        log("robustness: measurement noise done")
        slow = {n: (_slowed(c[0]), 2 * c[1], *c[2:]) for n, c in sampled.items()}
        m, tr = cases(NOMINAL_NUS, np.repeat(sin1[None], 3, 0), ctrls=slow)
        rows += _rows("period x2", NOMINAL_NUS, ["sin(pi x)"] * 3, m, tr, sim, keep=set(slow))
        log("robustness: doubled sample period done")

    long = replace(sim, T=horizon)
    m, tr = cases(NOMINAL_NUS, np.repeat(sin1[None], 3, 0), cfg=long)
    rows += _rows(f"T={horizon:g}", NOMINAL_NUS, ["sin(pi x)"] * 3, m, tr, long)
    figs["T5"] = (long.t, {k: np.asarray(v.l2)[1] for k, v in tr.items()})
    log(f"robustness: horizon T={horizon:g} done")
    return rows, figs


def _slowed(ctrl):
    """The controller held twice as long.  A learned one keeps its weights (it was trained
    at the original period); digital backstepping is re-discretised for the new period, so
    its row is the exact law sampled at twice the period."""
    if isinstance(ctrl, DigitalBackstepping):
        return dataclasses.replace(ctrl, dt=2 * ctrl.dt)
    return ctrl


def _take(tree, sl):
    return jax.tree.map(lambda a: np.asarray(a)[sl], tree)


def breaks(rows: list[Row]) -> dict[str, list[str]]:
    """controller -> the scenario cases where it is not stabilised (||u(T)|| > 1e-2)."""
    fails: dict[str, dict[str, list[str]]] = {}
    for r in rows:
        d = fails.setdefault(r.controller, {})
        if not stabilised(r.l2T):
            d.setdefault(r.scenario, []).append(
                f"nu={r.nu:g}" + ("" if r.ic == "sin(pi x)" else f" {r.ic}"))
    return {c: [f"{s} ({', '.join(v)})" for s, v in d.items()] for c, d in fails.items()}


def markdown(rows: list[Row]) -> str:
    f = lambda v: f"{v:.3e}" if np.isfinite(v) else str(v)
    lines = ["| scenario | nu | u0 | controller | norm u(T) | max norm u, tail | E_U | E_u |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.controller == "backstepping":
            lines.append(f"| {r.scenario} | {r.nu:g} | {r.ic} | backstepping | {f(r.l2T)} | "
                         f"{f(r.tail_max)} | - | - |")
        else:
            lines.append(f"| {r.scenario} | {r.nu:g} | {r.ic} | {r.controller} | {f(r.l2T)} | "
                         f"{f(r.tail_max)} | {f(r.E_U)} | {f(r.E_u)} |")
    lines.append("")
    lines.append("Where each controller is not stabilised (norm u(T) > 1e-2):")
    lines.append("")
    for name, where in breaks(rows).items():
        lines.append(f"- **{name}**: "
                     + ("; ".join(where) if where else "stabilised in every case"))
    return "\n".join(lines) + "\n"
