"""Robustness study (issue 6): the controllers of an evaluation outside the conditions they were
trained in.  Every scenario is a set of (lam, u0) cases run through ``rdjax.eval.cases`` against
backstepping on the same plant, grid and solver:

    nominal      nu = 4.3, 6.5, 8.8, u0 = sin(pi x), the data's T (Table 1's cases)
    nu           nu = 3, 3.5, 9.5, 10: outside the training range [4, 9] (u0 = sin(pi x))
    ic           unseen initial conditions (the training family is 6 decaying sine modes):
                 a bump 16 x^2 (1 - x)^2, 4 x (1 - x) e^x, and 0.5 sin(8 pi x)
    amplitude    u0 = a sin(pi x), a = 0.1, 0.3, 3, 10 (nu = 4.3, 6.5, 8.8): the plant and
                 every backstepping law are linear in u0, so their E_U does not depend on a;
                 a learned controller's does, by as much as it is not linear
    noise        p_j + N(0, sigma^2) read by the sampled controllers (the networks and digital
                 backstepping, whose observer is fed the same samples), sigma = 0.01, 0.1,
                 0.5 (p(0) = pi for sin(pi x)); backstepping's continuous observer and the
                 sampled exact law (continuous observer) cannot see it
    period       the learned controllers held for twice their training period (digital
                 backstepping re-discretised for that period)
    horizon      T = 5 s (practical stability: ||u|| settles at a level set by the
                 approximation error, paper Theorem 2); reported with max ||u|| over [T-1, T]

Mismatch (issue 23; ``mismatch_study``): the controllers on a plant other than the one they
were made for, each row's E_U against backstepping on the *nominal* plant (same told lam, u0):

    plant fd     the independent discretisation (second-order finite differences on
                 eval.fd_nodes = 201 uniform nodes; rdjax.numerics.propagator)
    lam          the controller told lam, the plant (1 + eps) lam, eps = -0.2, -0.1, 0.1, 0.2
    nu           ... or told lam(nu), the plant lam(nu +- 0.25)
    delay        the plant receives the sampled input one and two control periods late (zero
                 until the first arrives); the continuous laws (backstepping, the kernel
                 operator) are run sampled and held at the data period dt_s for these rows
    bias         a constant b = 1e-3, 1e-2, 1e-1 added to every p read (the controller's, the
                 observer's); p(0) = pi
    long         T = eval.long_T (30 s) on nu = 3 ... 10: norm u(T) and rdjax.eval.horizon's
                 verdict over the last 5 s (decays / stalls / grows)

all on nu = 4.3, 6.5, 8.8 and u0 = sin(pi x) but the long rows.  ``margins`` reads off the
largest eps, delay and bias each controller is stabilised at, at every nu; it and the other
summaries of the rows (the tables) are in ``rdjax.eval.robustness_report``.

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
from rdjax.eval.horizon import verdict
from rdjax.numerics.digital import DigitalBackstepping
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import BACKSTEPPING, SAMPLED_BACKSTEPPING, Controller, SimConfig

NOMINAL_NUS = (4.3, 6.5, 8.8)
OUTSIDE_NUS = (3.0, 3.5, 9.5, 10.0)
NOISE_SIGMAS = (0.01, 0.1, 0.5)
EPS = (-0.2, -0.1, 0.1, 0.2)  # the plant's lam is (1 + eps) x the controller's
NU_OFFSETS = (-0.25, 0.25)  # ... or lam(nu + offset)
DELAYS = (1, 2)  # control periods
BIASES = (1e-3, 1e-2, 1e-1)  # on p
LONG_NUS = (3.0, 4.0, 5.0, 6.5, 8.0, 9.0, 10.0)
AMPLITUDES = (0.1, 0.3, 3.0, 10.0)  # u0 = a sin(pi x)
LAST = 5.0  # s: does norm u still decrease over the last LAST seconds of the long horizon?

# scenario names of the mismatch rows (each row's ``param`` holds its eps, offset, delay, bias)
FD = "plant fd"
LAM = "plant lam x(1+eps)"
NU = "plant nu+offset"
DELAY = "input delay"
BIAS = "bias on p"
LONG = "long"
AMPLITUDE = "amplitude"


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
    param: float | None = None  # a mismatch row's eps, nu offset, delay (periods) or bias
    verdict: str = ""  # a long row's rdjax.eval.horizon.verdict over the last LAST s


def _rows(scenario, nus, ic_names, m, tr, sim: SimConfig, keep=None, param=None) -> list[Row]:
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
                float(np.max(np.asarray(tr[name].l2[i])[-n_tail:])), param,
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

    k = len(NOMINAL_NUS)
    m, tr = cases(NOMINAL_NUS * len(AMPLITUDES),
                  np.concatenate([a * np.repeat(sin1[None], k, 0) for a in AMPLITUDES]))
    for j, a in enumerate(AMPLITUDES):
        sl = slice(j * k, (j + 1) * k)
        rows += _rows(f"{AMPLITUDE} a={a:g}", NOMINAL_NUS, [f"{a:g} sin(pi x)"] * k,
                      {n: _take(v, sl) for n, v in m.items()},
                      {n: _take(v, sl) for n, v in tr.items()}, sim, param=a)
    log("robustness: amplitudes done")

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


def mismatch_study(sim: SimConfig, controllers: dict, params: dict, *, log=print,
                   long_T: float = 30.0, fd_nodes: int = 201, long_nus=LONG_NUS):
    """The mismatch rows (see the module's docstring) for the controllers of ``run_study``
    (open loop left out, backstepping added as a controller); returns (rows, {"mismatch":
    (scenario labels, {controller: max over nu of norm u(T)}), "long": (nus, {controller:
    norm u(T)})}).  ``long_T`` = 0 skips the long rows."""
    x = sim.x
    sin1 = np.sin(np.pi * x)
    sin1[[0, -1]] = 0.0
    ctrls = {"backstepping": (BACKSTEPPING, 1),
             **{n: c for n, c in controllers.items() if n != "open-loop"}}
    nus = np.asarray(NOMINAL_NUS)
    k = len(nus)
    ics = ["sin(pi x)"] * k
    lam_of = lambda v: np.asarray(chebyshev_lam(jnp.asarray(v, jnp.float64), jnp.asarray(x)))
    told = lam_of(nus)
    u0s = np.repeat(sin1[None], k, 0)
    rows: list[Row] = []

    def run(cfg, cs, lams, lams_plant=None, biases=None, u0=u0s):
        return evaluate_cases(lams, u0, cfg=cfg, controllers=cs, params=params, chunk=len(lams),
                              ref_cfg=sim, lams_plant=lams_plant, biases=biases)

    fd = replace(sim, plant="fd", n_fd=fd_nodes)
    m, tr = run(fd, ctrls, told)
    rows += _rows(f"{FD} N={fd_nodes}", nus, ics, m, tr, sim, param=float(fd_nodes))
    log(f"robustness: the fd plant ({fd_nodes} nodes) done")

    # lam, nu and bias: one batch (the plant's lam and the bias are data, not compiled in)
    variants = ([(f"{LAM}, eps={e:+g}", e, (1 + e) * told, 0.0) for e in EPS]
                + [(f"{NU}, offset={o:+g}", o, lam_of(nus + o), 0.0) for o in NU_OFFSETS]
                + [(f"{BIAS} b={b:g}", b, told, b) for b in BIASES])
    lams_plant = np.concatenate([v[2] for v in variants])
    biases = np.concatenate([np.full(k, v[3]) for v in variants])
    m, tr = run(sim, ctrls, np.tile(told, (len(variants), 1)), lams_plant, biases,
                np.tile(u0s, (len(variants), 1)))
    for j, (name, param, _, _) in enumerate(variants):
        sl = slice(j * k, (j + 1) * k)
        rows += _rows(name, nus, ics, {n: _take(v, sl) for n, v in m.items()},
                      {n: _take(v, sl) for n, v in tr.items()}, sim, param=param)
    log("robustness: lam, nu and bias mismatch done")

    every = max(c[1] for c in ctrls.values())  # the learned controllers' period (samples)
    held = {n: ((SAMPLED_BACKSTEPPING, 1, *c[2:]) if c[0].feedback is Feedback.OBSERVER else c)
            for n, c in ctrls.items() if c[0].feedback is not Feedback.STATE}
    for d in DELAYS:
        cfg = replace(sim, input_delay=d * every)
        ms = f"{d * every * sim.dt_sample * 1e3:g} ms"
        m, tr = run(cfg, {n: c for n, c in held.items() if (d * every) % c[1] == 0}, told)
        rows += _rows(f"{DELAY} {d} period{'s' if d > 1 else ''} ({ms})", nus, ics, m, tr, sim,
                      param=float(d))
    log("robustness: input delays done")

    figs = {"mismatch": _worst(rows)}
    if long_T > 0:
        long = replace(sim, T=long_T)
        ln = np.asarray(long_nus, np.float64)
        m, tr = evaluate_cases(lam_of(ln), np.repeat(sin1[None], len(ln), 0), cfg=long,
                               controllers={n: c for n, c in ctrls.items()
                                            if n != "backstepping"},
                               params=params, chunk=len(ln))
        t = np.asarray(long.t)
        for r in _rows(f"{LONG} T={long_T:g}", ln, ["sin(pi x)"] * len(ln), m, tr, long):
            i = int(np.argmin(np.abs(ln - r.nu)))
            v = verdict(t, np.asarray(tr[r.controller].l2[i]), window=min(LAST, long_T / 3))
            rows.append(r._replace(verdict=v["verdict"]))
        figs["long"] = (ln, {n: np.asarray(v.l2T) for n, v in m.items()})
        log(f"robustness: long horizon T={long_T:g} on {len(ln)} nu done")
    return rows, figs


def _worst(rows: list[Row]):
    """(scenario labels in order, {controller: max over its nu of norm u(T)}) of the mismatch
    rows (NaN where a controller has no row in a scenario)."""
    scen = list(dict.fromkeys(r.scenario for r in rows))
    names = list(dict.fromkeys(r.controller for r in rows))
    worst = {n: np.full(len(scen), np.nan) for n in names}
    for r in rows:
        j = scen.index(r.scenario)
        v = r.l2T if np.isfinite(r.l2T) else np.inf
        worst[r.controller][j] = np.nanmax([worst[r.controller][j], v])
    return scen, worst


def _slowed(ctrl):
    """The controller held twice as long.  A learned one keeps its weights (it was trained
    at the original period); digital backstepping is re-discretised for the new period, so
    its row is the exact law sampled at twice the period."""
    if isinstance(ctrl, DigitalBackstepping):
        return dataclasses.replace(ctrl, dt=2 * ctrl.dt)
    return ctrl


def _take(tree, sl):
    return jax.tree.map(lambda a: np.asarray(a)[sl], tree)
