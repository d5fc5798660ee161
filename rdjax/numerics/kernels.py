"""Backstepping control and observer kernels for u_t = u_xx + lam(x) u.

Control kernel k on 0 <= y <= x <= 1:  k_xx - k_yy = lam(y) k,  k(x,0) = 0,
k(x,x) = -1/2 int_0^x lam.  Observer kernel by the reflection identity
g[lam](x,y) = k[lam~](1-y, 1-x), lam~(s) = lam(1-s), so g1(x) = -g(x,0) = -k[lam~](1, 1-x).

Method.  In characteristic coordinates (xi, eta) = (x+y, x-y) the kernel solves the Goursat
problem G_{xi eta} = lam(y)/4 G.  A cell-centred, four-corner-averaged scheme on a lattice of
step delta in x and y marches one x-level at a time (each level is explicit and vectorised
over y):

    (1 - c/4) k(x+d, y) = (1 + c/4) (k(x, y+d) + k(x, y-d)) - (1 - c/4) k(x-d, y),
    c = d^2 lam(y),

with k(x,0) = 0 and the diagonal value from the trapezoid integral of lam on the same lattice.
The scheme is symmetric in x, so its error is a series in d^2, d^4, ...; Romberg
(Richardson) extrapolation over lattices delta = dx/r for the refinement factors r in
``levels`` removes the leading terms (2 -> 4 -> 6th order for three levels).  lam, given on
the equispaced output grid, is carried to each lattice by local Lagrange interpolation of
degree ``interp_order``.  Everything is linear in lam-weighted arithmetic: jit, vmap and
reverse-mode differentiation in lam all work.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from rdjax.numerics.grid import Grid, lagrange_matrix


@dataclass(frozen=True)
class KernelConfig:
    """Static settings of the kernel solver (hashable; pass as a static argument)."""

    levels: tuple[int, ...] = (2, 4)
    interp_order: int = 7

    def __post_init__(self):
        lv = tuple(self.levels)
        if not lv or any(int(r) != r or r < 2 or r % 2 for r in lv):
            raise ValueError(f"kernel levels must be even integers >= 2, got {lv}")
        if any(b <= a for a, b in zip(lv, lv[1:])):
            raise ValueError(f"kernel levels must increase, got {lv}")


DEFAULT_KERNEL = KernelConfig()


def _check_lam(lam):
    if lam.ndim != 1:
        raise ValueError(f"lam must be 1-D (values on an equispaced grid); got shape {lam.shape}")
    if lam.shape[0] < 5:
        raise ValueError(f"lam needs at least 5 grid points, got {lam.shape[0]}")


def _march(lam_f: jax.Array, delta: float, *, keep_levels: bool):
    """Leapfrog march on the lattice of step delta; lam_f holds lam at y = m delta, m=0..M.

    Returns the last level k(1, m delta) (M+1,), and optionally all levels (M+1, M+1)."""
    M = lam_f.shape[0] - 1
    dtype = lam_f.dtype
    # Lambda(x) = int_0^x lam by the cumulative trapezoid rule on the same lattice.
    Lam = jnp.concatenate(
        [jnp.zeros((1,), dtype), jnp.cumsum(0.5 * delta * (lam_f[1:] + lam_f[:-1]))]
    )
    diag = -0.5 * Lam
    c = delta * delta * lam_f
    a = (1.0 + 0.25 * c) / (1.0 - 0.25 * c)
    m = jnp.arange(M + 1)

    lev0 = jnp.zeros((M + 1,), dtype)
    lev1 = jnp.zeros((M + 1,), dtype).at[1].set(diag[1])

    def step(carry, n):
        prev, cur = carry  # levels n-1 and n
        up = jnp.concatenate([cur[1:], jnp.zeros((1,), dtype)])
        dn = jnp.concatenate([jnp.zeros((1,), dtype), cur[:-1]])
        new = a * (up + dn) - prev
        nn = n + 1
        valid = (m < nn) & ((m - nn) % 2 == 0) & (m > 0)
        new = jnp.where(valid, new, 0.0)
        new = jnp.where(m == nn, diag, new)
        return (cur, new), (new if keep_levels else None)

    (_, last), hist = jax.lax.scan(step, (lev0, lev1), jnp.arange(1, M))
    if keep_levels:
        hist = jnp.concatenate([lev0[None], lev1[None], hist], axis=0)
    return last, hist


def _romberg(vals: list[jax.Array], levels: tuple[int, ...]) -> jax.Array:
    """Richardson extrapolation of a d^2-series over lattices d = dx / r."""
    table = list(vals)
    order = 2
    for sweep in range(1, len(table)):
        new = []
        for i in range(len(table) - 1):
            q = (levels[i + sweep] / levels[i]) ** order
            new.append((q * table[i + 1] - table[i]) / (q - 1.0))
        table = new
        order += 2
    return table[0]


def _k1_impl(lam: jax.Array, cfg: KernelConfig, keep_full: bool):
    _check_lam(lam)
    nx = lam.shape[0]
    dx = 1.0 / (nx - 1)
    ks, fulls = [], []
    for r in cfg.levels:
        M = (nx - 1) * r
        xf = Grid(M + 1).x
        L = jnp.asarray(lagrange_matrix(nx, xf, cfg.interp_order), lam.dtype)
        lam_f = L @ lam
        last, hist = _march(lam_f, dx / r, keep_levels=keep_full)
        ks.append(last[::r])
        if keep_full:
            fulls.append(hist[::r, ::r])
    k1 = _romberg(ks, cfg.levels)
    full = _romberg(fulls, cfg.levels) if keep_full else None
    return k1, full


def control_gain(lam: jax.Array, cfg: KernelConfig = DEFAULT_KERNEL) -> jax.Array:
    """k1(y) = k(1, y) on the equispaced grid of ``lam`` (shape (nx,) -> (nx,))."""
    return _k1_impl(jnp.asarray(lam), cfg, False)[0]


def observer_gain(lam: jax.Array, cfg: KernelConfig = DEFAULT_KERNEL) -> jax.Array:
    """g1(x) = -g(x, 0) on the equispaced grid of ``lam`` (shape (nx,) -> (nx,))."""
    lam = jnp.asarray(lam)
    return -_k1_impl(lam[::-1], cfg, False)[0][::-1]


def gains(lam: jax.Array, cfg: KernelConfig = DEFAULT_KERNEL) -> tuple[jax.Array, jax.Array]:
    """(k1, g1) for one lam; jit/vmap it, e.g. ``jax.jit(jax.vmap(gains))(lams)``."""
    return control_gain(lam, cfg), observer_gain(lam, cfg)


def control_kernel(lam: jax.Array, cfg: KernelConfig = DEFAULT_KERNEL) -> jax.Array:
    """Full kernel K[i, j] = k(x_i, y_j) on the grid of ``lam``, zero above the diagonal."""
    return _k1_impl(jnp.asarray(lam), cfg, True)[1]


def observer_kernel(lam: jax.Array, cfg: KernelConfig = DEFAULT_KERNEL) -> jax.Array:
    """Full kernel G[i, j] = g(x_i, y_j) on the grid of ``lam``, zero below the diagonal
    (g lives on 0 <= y <= x <= 1 as well; here G[i, j] is stored for j <= i)."""
    lam = jnp.asarray(lam)
    Kt = _k1_impl(lam[::-1], cfg, True)[1]  # Kt[a, b] = k[lam~](x_a, y_b)
    # g(x_i, y_j) = k[lam~](1 - y_j, 1 - x_i) = Kt[n-1-j, n-1-i]
    return Kt[::-1, ::-1].T


gains_batch = jax.jit(jax.vmap(gains, in_axes=(0, None)), static_argnums=1)
