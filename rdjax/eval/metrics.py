"""
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.numerics.simulate import SimConfig


def closed_loop_score(E_U, l2T) -> float:
    """Selection score: mean of min(E_U, 1), +1 for each case not stabilised (||u(T)|| > 1e-2)."""
    E_U, l2T = np.asarray(E_U), np.asarray(l2T)
    bad = ~np.isfinite(l2T) | (l2T > 1e-2)
    return float(np.mean(np.minimum(np.nan_to_num(E_U, nan=1.0, posinf=1.0), 1.0) + bad))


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
