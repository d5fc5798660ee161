"""The one definition of the metrics (paper Table 1), used by checkpoint selection, closed-loop
fine-tuning, the evaluation and the robustness study:

    ||u(., T)||_L2                                            final-state norm
    E_u = ||u_* - u_bs||_L2(Q_T) / ||u_bs||_L2(Q_T),          Q_T = (0, 1) x (0, T)
    E_U = ||U_* - U_bs||_L2(0,T) / ||U_bs||_L2(0,T)

with u_bs, U_bs the same lam and u0 under backstepping output feedback.  Integrals: the
trapezoid rule in t (at the output sample period, where a sampled controller's held input is
known exactly) and on the equispaced x grid.  A case counts as *stabilised* when norm u(T) <=
``STABLE_TOL`` (1e-2); the stricter ``CONVERGED_TOL`` (1e-4) is the Table 1 target.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.data.store import CONVERGED_TOL  # norm u(T) at or below: the Table 1 target
from rdjax.numerics.simulate import SimConfig

STABLE_TOL = 1e-2  # norm u(T) at or below: stabilised


def trapezoid(f, dx, axis=-1):
    """Trapezoid rule of samples f at spacing dx along ``axis``."""
    f = jnp.moveaxis(f, axis, -1)
    return dx * (jnp.sum(f, axis=-1) - 0.5 * (f[..., 0] + f[..., -1]))


def norm_t(f, dt):
    """||f||_L2(0,T) of samples at spacing dt (last axis)."""
    return jnp.sqrt(trapezoid(f**2, dt))


def norm_xt(f, dx, dt):
    """||f||_L2(Q_T) of a field (..., n_t, nx)."""
    return jnp.sqrt(trapezoid(trapezoid(f**2, dx, axis=-1), dt, axis=-1))


def rel_error_sq(U, U_ref, dt):
    """E_U^2 = ||U - U_ref||^2 / ||U_ref||^2 over (0, T) (last axis): the square, which the
    fine-tuning objective differentiates."""
    return trapezoid((U - U_ref) ** 2, dt) / trapezoid(U_ref**2, dt)


def rel_error(U, U_ref, dt):
    """E_U = ||U - U_ref||_L2(0,T) / ||U_ref||_L2(0,T) (last axis)."""
    return norm_t(U - U_ref, dt) / norm_t(U_ref, dt)


def stabilised(l2T, tol: float = STABLE_TOL):
    """norm u(T) finite and at most ``tol`` (numpy bool array)."""
    l2T = np.asarray(l2T)
    return np.isfinite(l2T) & (l2T <= tol)


def closed_loop_score(E_U, l2T) -> float:
    """Selection score: mean of min(E_U, 1), +1 for each case not stabilised."""
    E_U = np.asarray(E_U)
    return float(np.mean(np.minimum(np.nan_to_num(E_U, nan=1.0, posinf=1.0), 1.0)
                         + ~stabilised(l2T)))


class Metrics(NamedTuple):
    l2T: jax.Array
    E_u: jax.Array
    E_U: jax.Array
    max_abs_U: jax.Array


def compare(tr, ref, cfg: SimConfig) -> Metrics:
    """Metrics of trajectory ``tr`` against the backstepping trajectory ``ref`` (both with
    fields, same output grid)."""
    dx = 1.0 / (cfg.nx - 1)
    dt = cfg.dt_sample
    E_u = norm_xt(tr.u_xt - ref.u_xt, dx, dt) / norm_xt(ref.u_xt, dx, dt)
    E_U = rel_error(tr.U, ref.U, dt)
    return Metrics(l2T=tr.l2[-1], E_u=E_u, E_U=E_U, max_abs_U=jnp.max(jnp.abs(tr.U)))


def quantile(v, q: float) -> float:
    """np.quantile's (linear) q-quantile of ``v`` (no NaN; inf allowed), but inf where it
    interpolates towards an inf and the sample itself where it falls on one: numpy gives NaN
    wherever an inf is a neighbour (inf - inf, or inf x 0)."""
    s = np.sort(np.asarray(v, dtype=np.float64))
    pos = q * (s.size - 1)
    lo = int(np.floor(pos))
    if pos == lo:
        return float(s[lo])
    if np.isinf(s[lo + 1]):
        return float("inf")
    return float(np.quantile(s, q))


def summary_stats(metrics: dict[str, Metrics], *, stable_tol: float = STABLE_TOL) -> dict:
    """Median / 90th percentile / max of E_U and E_u, and the fraction stabilised
    (||u(T)|| <= stable_tol), per controller."""
    out = {}
    for name, m in metrics.items():
        row = {"n": int(np.asarray(m.l2T).shape[0])}
        for key in ("E_U", "E_u", "l2T"):
            v = np.asarray(getattr(m, key), dtype=np.float64)
            v = np.where(np.isfinite(v), v, np.inf)
            row[f"{key}_median"] = float(np.median(v))
            row[f"{key}_p90"] = quantile(v, 0.9)
            row[f"{key}_max"] = float(np.max(v))
        row["frac_stabilised"] = float(np.mean(stabilised(m.l2T, stable_tol)))
        row["frac_l2T_le_1e-4"] = float(np.mean(stabilised(m.l2T, CONVERGED_TOL)))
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


def band_stats(metrics: dict[str, Metrics], nu, edges, *,
               stable_tol: float = STABLE_TOL) -> list[dict]:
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
                         "frac_stabilised": float(np.mean(stabilised(l2T, stable_tol)))})
    return rows
