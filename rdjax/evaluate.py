"""Closed-loop evaluation against the backstepping reference (paper Table 1, DESIGN.md s.3).

    ||u(.,T)||,   E_u = ||u_* - u_bs||_L2(Q_T) / ||u_bs||_L2(Q_T),
                  E_U = ||U_* - U_bs||_L2(0,T) / ||U_bs||_L2(0,T),

with u_bs, U_bs the same lam and u0 under backstepping output feedback.  Both runs share the
plant, grid and solver; outputs are compared at the output sample period (1e-3 s by
default), where a sampled controller's zero-order-held input is known exactly.  Integrals:
trapezoid rule in t and on the equispaced x grid.  No plotting here (see cli_eval).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.kernels import gains
from rdjax.simulate import BACKSTEPPING, Controller, SimConfig, simulate_with_gains

# the row order of every table (Table 1 and the test statistics show only these;
# the band table and the robustness table put any other controller last)
ORDER = (
    "backstepping", "sampled-backstepping", "digital-backstepping", "mse", "mod", "dagger",
    "finetuned", "lti", "lti-finetuned", "deeponet", "kernel-operator", "open-loop",
)


def table1_cases(x, nus) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Table 1 cases on the grid x: lam = 50 cos(nu arccos x) for each nu and
    u0 = sin(pi x), set to 0 at both ends (float64 arrays (len(nus), len(x)))."""
    from rdjax.lam import chebyshev_lam

    lams = np.asarray(chebyshev_lam(jnp.asarray(nus, jnp.float64), jnp.asarray(x)))
    u0s = np.repeat(np.sin(np.pi * np.asarray(x, np.float64))[None], len(nus), 0)
    u0s[:, [0, -1]] = 0.0
    return lams, u0s


class Metrics(NamedTuple):
    l2T: jax.Array
    E_u: jax.Array
    E_U: jax.Array
    max_abs_U: jax.Array


def _trapz(f, dx, axis=-1):
    f = jnp.moveaxis(f, axis, -1)
    return dx * (jnp.sum(f, axis=-1) - 0.5 * (f[..., 0] + f[..., -1]))


def _norm_QT(f, dx, dt):
    return jnp.sqrt(_trapz(_trapz(f**2, dx, axis=-1), dt, axis=-1))


def _norm_IT(f, dt):
    return jnp.sqrt(_trapz(f**2, dt))


def compare(tr, ref, cfg: SimConfig) -> Metrics:
    """Metrics of trajectory ``tr`` against the backstepping trajectory ``ref`` (both with
    fields, same output grid)."""
    dx = 1.0 / (cfg.nx - 1)
    dt = cfg.dt_sample
    E_u = _norm_QT(tr.u_xt - ref.u_xt, dx, dt) / _norm_QT(ref.u_xt, dx, dt)
    E_U = _norm_IT(tr.U - ref.U, dt) / _norm_IT(ref.U, dt)
    return Metrics(l2T=tr.l2[-1], E_u=E_u, E_U=E_U, max_abs_U=jnp.max(jnp.abs(tr.U)))


CHUNK = 50  # closed loops per compiled batch (evaluate_cases)


def _no_fields(tr):
    return tr._replace(u_xt=None, uhat_xt=None)


def make_evaluator(cfg: SimConfig, controllers: dict[str, tuple[Controller, int]], *,
                   keep_fields: bool = True):
    """Jitted, vmapped functions for a batch of cases (leading axis):

        reference(lams, u0s) -> (k1, g1, backstepping Trajectory with fields)
        run[name](lams, k1, g1, u0s, params, ref) -> (Metrics, Trajectory, with fields only
                                                      if keep_fields)

    ``controllers`` maps a name to (controller, control_every) or (controller, control_every,
    gains_fn): gains_fn(params, lam) -> (k1, g1) replaces the solved gains (the kernel-operator
    baseline runs the exact law on learned gains).  Backstepping is always the reference.  Each
    controller is its own program, called one after another: jaxlib 0.10.2 on the CPU can
    deadlock when one program runs two closed-loop scans side by side."""

    def ref_one(lam, u0):
        k1, g1 = gains(lam, cfg.kernel)
        return k1, g1, simulate_with_gains(lam, k1, g1, u0, cfg=cfg, controller=BACKSTEPPING,
                                           save_fields=True)

    def run_one(ctrl, every, gains_fn=None):
        c = replace(cfg, control_every=every)

        def one(lam, k1, g1, u0, params, ref):
            if gains_fn is not None:  # e.g. the kernel operator: learned gains, exact law
                k1, g1 = gains_fn(params, lam)
                params = None
            tr = simulate_with_gains(lam, k1, g1, u0, cfg=c, controller=ctrl, params=params,
                                     save_fields=True)
            return compare(tr, ref, cfg), tr if keep_fields else _no_fields(tr)

        return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, 0)))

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
):
    """Metrics for many (lam, u0) cases (arrays (N, nx)), chunked to bound memory.

    Returns ({name: Metrics of arrays (N,)}, trajectories) where trajectories (fields included
    only with keep_fields) are numpy arrays with leading axis N; "backstepping" is included.

    fields_for=K keeps the fields of the first K cases only, and returns the trajectories of
    those K: one compiled program serves a batch that mixes a few cases to plot with many to
    score (rdjax eval runs Table 1 and the test split so, compiling each controller once)."""
    if fields_for is not None:
        if not 0 <= fields_for <= lams.shape[0]:
            raise ValueError(f"fields_for={fields_for} is outside 0..{lams.shape[0]}")
        keep_fields = True
    reference, runs = make_evaluator(cfg, controllers, keep_fields=keep_fields)
    self_compare = jax.jit(jax.vmap(lambda r: compare(r, r, cfg)))

    n = lams.shape[0]
    out_m, out_t = [], []
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        lb, ub = jnp.asarray(lams[s:e]), jnp.asarray(u0s[s:e])
        pad = chunk - (e - s) if n > chunk else 0
        if pad:
            lb = jnp.concatenate([lb, jnp.repeat(lb[-1:], pad, 0)])
            ub = jnp.concatenate([ub, jnp.repeat(ub[-1:], pad, 0)])
        cut = lambda a, k=e - s: np.asarray(a)[:k]
        # the cases of this chunk whose trajectories are returned
        k_tr = e - s if fields_for is None else max(0, min(e, fields_for) - s)
        cut_tr = lambda a, k=k_tr: np.asarray(a)[:k]
        k1, g1, ref = reference(lb, ub)
        ms, ts = {}, {}
        for name, run in runs.items():
            m, tr = run(lb, k1, g1, ub, params.get(name), ref)
            ms[name] = jax.tree.map(cut, m)
            if k_tr:
                ts[name] = jax.tree.map(cut_tr, tr)
        ms["backstepping"] = jax.tree.map(cut, self_compare(ref))
        out_m.append(ms)
        if k_tr:
            ts["backstepping"] = jax.tree.map(cut_tr, ref if keep_fields else _no_fields(ref))
            out_t.append(ts)
        if progress is not None:
            progress(e - s)
    cat = lambda *xs: np.concatenate(xs, axis=0)
    return jax.tree.map(cat, *out_m), (jax.tree.map(cat, *out_t) if out_t else {})


def summary_stats(metrics: dict[str, Metrics], *, stable_tol: float = 1e-2) -> dict:
    """Median / 90th percentile / max of E_U and E_u, and the fraction stabilised
    (||u(T)|| <= stable_tol), per controller."""
    out = {}
    for name, m in metrics.items():
        row = {"n": int(np.asarray(m.l2T).shape[0])}
        for key in ("E_U", "E_u", "l2T"):
            v = np.asarray(getattr(m, key), dtype=np.float64)
            v = np.where(np.isfinite(v), v, np.inf)
            row[f"{key}_median"] = float(np.median(v))
            row[f"{key}_p90"] = float(np.quantile(v, 0.9))
            row[f"{key}_max"] = float(np.max(v))
        l2T = np.asarray(m.l2T)
        row["frac_stabilised"] = float(np.mean(np.isfinite(l2T) & (l2T <= stable_tol)))
        row["frac_l2T_le_1e-4"] = float(np.mean(np.isfinite(l2T) & (l2T <= 1e-4)))
        out[name] = row
    return out


def band_edges(nu_min: float, nu_max: float, width: float = 0.5) -> np.ndarray:
    """Edges of the nu bands the test split is summarised in: [nu_min, nu_max] cut into
    round((nu_max - nu_min) / width) equal bands (at least one); a single nu (nu_min ==
    nu_max) gets the one band nu +- width / 2."""
    if not (np.isfinite(width) and width > 0):
        raise ValueError(f"band width must be a positive number, got {width}")
    if not (np.isfinite(nu_min) and np.isfinite(nu_max) and nu_min <= nu_max):
        raise ValueError(f"need finite nu_min <= nu_max, got {nu_min}, {nu_max}")
    if nu_min == nu_max:
        return np.array([nu_min - width / 2, nu_max + width / 2])
    n = max(1, int(round((nu_max - nu_min) / width)))
    return np.linspace(nu_min, nu_max, n + 1)


def band_stats(metrics: dict[str, Metrics], nu, edges, *, stable_tol: float = 1e-2) -> list[dict]:
    """Test-split statistics per band of nu: one row per (controller, non-empty band)
    {"controller", "nu_lo", "nu_hi", "n", "E_U_median", "E_u_median", "l2T_median",
    "l2T_max", "frac_stabilised"}.  Bands are [lo, hi) except the last, [lo, hi]; a case
    outside [edges[0], edges[-1]] is in none.  Where one nu range is harder than the others,
    this is where it shows (a median over the whole split hides it)."""
    nu = np.asarray(nu, np.float64)
    edges = np.asarray(edges, np.float64)
    if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError("band edges must be an increasing sequence of at least two values")
    rows = []
    for name, m in metrics.items():
        vals = {k: np.asarray(getattr(m, k), np.float64) for k in ("E_U", "E_u", "l2T")}
        if any(v.shape != nu.shape for v in vals.values()):
            raise ValueError(f"{name}: metrics of {vals['l2T'].shape} cases for {nu.shape} nu")
        vals = {k: np.where(np.isfinite(v), v, np.inf) for k, v in vals.items()}
        for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
            last = j == edges.size - 2
            sel = (nu >= lo) & ((nu <= hi) if last else (nu < hi))
            if not sel.any():
                continue
            l2T = vals["l2T"][sel]
            rows.append({"controller": name, "nu_lo": float(lo), "nu_hi": float(hi),
                         "n": int(sel.sum()),
                         "E_U_median": float(np.median(vals["E_U"][sel])),
                         "E_u_median": float(np.median(vals["E_u"][sel])),
                         "l2T_median": float(np.median(l2T)), "l2T_max": float(np.max(l2T)),
                         "frac_stabilised": float(np.mean(l2T <= stable_tol))})
    return rows
