"""Closed-loop runs of many (lam, u0) cases against the backstepping reference, chunked and
jitted: the engine of Table 1, the test split and the robustness study.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.data.sampling import sim_config
from rdjax.eval.metrics import compare
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, Controller, SimConfig, simulate_with_gains

ORDER = (
    "backstepping", "sampled-backstepping", "digital-backstepping", "mse", "mod", "dagger",
    "finetuned", "lti", "lti-finetuned", "deeponet", "kernel-operator", "open-loop",
)


def table1_cases(x, nus) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Table 1 cases on the grid x: lam = 50 cos(nu arccos x) for each nu and
    u0 = sin(pi x), set to 0 at both ends (float64 arrays (len(nus), len(x)))."""
    lams = np.asarray(chebyshev_lam(jnp.asarray(nus, jnp.float64), jnp.asarray(x)))
    u0s = np.repeat(np.sin(np.pi * np.asarray(x, np.float64))[None], len(nus), 0)
    u0s[:, [0, -1]] = 0.0
    return lams, u0s


def eval_sim(cfg) -> SimConfig:
    """The simulator of an evaluation of ``cfg`` (a rdjax.config.Config): the data config's
    grid, resolution, horizon and period, on the plant ``cfg.eval.plant`` (UserError where
    the data config is invalid)."""
    sim = sim_config(cfg.data)
    if cfg.eval.plant == sim.plant:
        return sim
    return replace(sim, plant=cfg.eval.plant, n_fd=cfg.eval.fd_nodes)


CHUNK = 50  # closed loops per compiled batch (evaluate_cases)


def _no_fields(tr):
    return tr._replace(u_xt=None, uhat_xt=None)


def make_evaluator(cfg: SimConfig, controllers: dict[str, tuple[Controller, int]], *,
                   keep_fields: bool = True, ref_cfg: SimConfig | None = None,
                   mismatch: bool = False):
    """Jitted, vmapped functions for a batch of cases (leading axis):

        reference(lams, u0s) -> (k1, g1, backstepping Trajectory with fields)
        run[name](lams, k1, g1, u0s, params, ref) -> (Metrics, Trajectory, with fields only
                                                      if keep_fields)
        (mismatch=True: run[name](lams, k1, g1, u0s, params, ref, lams_plant, biases), the
        plant's lam and a bias on p per case; rdjax.numerics.simulate.simulate_with_gains)

    The reference runs on ``ref_cfg`` (default ``cfg``): the controllers on a plant other than
    the reference's (another discretisation, an input delay) are measured against
    backstepping on the nominal one.  A "backstepping" entry of ``controllers`` is run like
    any other (on the mismatched plant) instead of standing for the reference.

    ``controllers`` maps a name to (controller, control_every) or (controller, control_every,
    gains_fn): gains_fn(params, lam) -> (k1, g1) replaces the solved gains (the kernel-operator
    baseline runs the exact law on learned gains).  Backstepping is always the reference.  Each
    controller is its own program, called one after another: jaxlib 0.10.2 on the CPU can
    deadlock when one program runs two closed-loop scans side by side."""

    rc = cfg if ref_cfg is None else ref_cfg

    def ref_one(lam, u0):
        k1, g1 = gains(lam, rc.kernel)
        return k1, g1, simulate_with_gains(lam, k1, g1, u0, cfg=rc, controller=BACKSTEPPING,
                                           save_fields=True)

    def run_one(ctrl, every, gains_fn=None):
        c = replace(cfg, control_every=every)

        def one(lam, k1, g1, u0, params, ref, lam_p=None, bias=None):
            if gains_fn is not None:  # e.g. the kernel operator: learned gains, exact law
                k1, g1 = gains_fn(params, lam)
                params = None
            tr = simulate_with_gains(lam, k1, g1, u0, cfg=c, controller=ctrl, params=params,
                                     save_fields=True, lam_plant=lam_p, p_bias=bias)
            return compare(tr, ref, cfg), tr if keep_fields else _no_fields(tr)

        axes = (0, 0, 0, 0, None, 0) + ((0, 0) if mismatch else ())
        return jax.jit(jax.vmap(one, in_axes=axes))

    runs = {name: run_one(*controllers[name]) for name in controllers}
    return jax.jit(jax.vmap(ref_one)), runs


def evaluate_cases(
    lams: np.ndarray,
    u0s: np.ndarray,
    *,
    cfg: SimConfig,
    controllers: dict[str, tuple[Controller, int]],
    params: dict[str, Any],
    chunk: int = CHUNK,
    keep_fields: bool = False,
    fields_for: int | None = None,
    progress=None,
    ref_cfg: SimConfig | None = None,
    lams_plant: np.ndarray | None = None,
    biases: np.ndarray | None = None,
):
    """Metrics for many (lam, u0) cases (arrays (N, nx)), chunked to bound memory.

    Mismatch (the robustness study): the controllers run on ``cfg`` and the reference,
    backstepping on the nominal plant, on ``ref_cfg`` (default ``cfg``); ``lams_plant`` (N, nx)
    is the plant's lam where it differs from the lam the controllers are told, ``biases`` (N,)
    a constant bias on every p read (see ``make_evaluator``).

    Returns ({name: Metrics of arrays (N,)}, trajectories) where trajectories (fields included
    only with keep_fields) are numpy arrays with leading axis N; "backstepping" is included.

    fields_for=K keeps the fields of the first K cases only, and returns the trajectories of
    those K: one compiled program serves a batch that mixes a few cases to plot with many to
    score (rdjax eval runs Table 1 and the test split so, compiling each controller once).

    ``progress(k)`` is called after each batch of k closed loops (the reference, then each
    controller): N * (len(controllers) + 1) in all."""
    if fields_for is not None:
        if not 0 <= fields_for <= lams.shape[0]:
            raise ValueError(f"fields_for={fields_for} is outside 0..{lams.shape[0]}")
        keep_fields = True
    mismatch = lams_plant is not None or biases is not None
    if mismatch:
        lams_plant = np.asarray(lams if lams_plant is None else lams_plant)
        biases = np.zeros(lams.shape[0]) if biases is None else np.asarray(biases, np.float64)
        if lams_plant.shape != lams.shape or biases.shape != lams.shape[:1]:
            raise ValueError(f"lams_plant {lams_plant.shape} and biases {biases.shape} must "
                             f"match the {lams.shape[0]} cases")
    reference, runs = make_evaluator(cfg, controllers, keep_fields=keep_fields, ref_cfg=ref_cfg,
                                     mismatch=mismatch)
    tick = progress if progress is not None else (lambda k: None)
    self_compare = jax.jit(jax.vmap(lambda r: compare(r, r, cfg)))

    n = lams.shape[0]
    out_m, out_t = [], []
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        lb, ub = jnp.asarray(lams[s:e]), jnp.asarray(u0s[s:e])
        extra = (jnp.asarray(lams_plant[s:e]), jnp.asarray(biases[s:e])) if mismatch else ()
        pad = chunk - (e - s) if n > chunk else 0
        if pad:
            rep = lambda a, k=pad: jnp.concatenate([a, jnp.repeat(a[-1:], k, 0)])
            lb, ub = rep(lb), rep(ub)
            extra = tuple(rep(a) for a in extra)
        cut = lambda a, k=e - s: np.asarray(a)[:k]
        # the cases of this chunk whose trajectories are returned
        k_tr = e - s if fields_for is None else max(0, min(e, fields_for) - s)
        cut_tr = lambda a, k=k_tr: np.asarray(a)[:k]
        k1, g1, ref = reference(lb, ub)
        tick(e - s)
        ms, ts = {}, {}
        for name, run in runs.items():
            m, tr = run(lb, k1, g1, ub, params.get(name), ref, *extra)
            ms[name] = jax.tree.map(cut, m)
            tick(e - s)
            if k_tr:
                ts[name] = jax.tree.map(cut_tr, tr)
        if "backstepping" not in runs:  # else it ran on the mismatched plant, above
            ms["backstepping"] = jax.tree.map(cut, self_compare(ref))
        out_m.append(ms)
        if k_tr:
            if "backstepping" not in runs:
                ts["backstepping"] = jax.tree.map(cut_tr,
                                                  ref if keep_fields else _no_fields(ref))
            out_t.append(ts)
    cat = lambda *xs: np.concatenate(xs, axis=0)
    return jax.tree.map(cat, *out_m), (jax.tree.map(cat, *out_t) if out_t else {})
