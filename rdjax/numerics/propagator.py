"""The discretisation of the closed loop for one lam: Chebyshev collocation and the exact
one-sample-period propagator.

Space: Chebyshev-Gauss-Lobatto collocation with ``n_cheb`` intervals on [0,1] (spectral
second derivative, spectral p = u_x(0), Clenshaw-Curtis weights for the L2 norms and the
control integral): ``operators``.  ``collocate`` carries lam and the gains to the nodes, the
one place where the plant operator, the control-law row (the U(1) term folded in) and the
observer gain are built, for the simulator and the exact sampled compensator alike.

Time: for a fixed lam the plant, the observer and every linear continuous-time feedback law
(``Feedback``) are linear and time invariant, and so is the plant under an input held over a
sample period; ``build_propagator`` gives [Phi Gamma; 0 1] = expm([A_cl B; 0 0] dt_s).
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.numerics.grid import Chebyshev, Grid, barycentric_matrix, lagrange_matrix


class Feedback(enum.Enum):
    """Continuous-time linear law folded exactly into the propagator."""

    NONE = "none"  # U = v (sampled part only)
    STATE = "state"  # U = int k1 u + v
    OBSERVER = "observer"  # U = int k1 uhat + v
    OBSERVER_SAMPLED = "observer-sampled"  # U = int k1 uhat(t_k) + v_k, held (sample and hold)


class Ops(NamedTuple):
    """Numpy constants of the discretisation (closed over as constants by jit)."""

    D2ii: np.ndarray
    D2iN: np.ndarray
    cp_int: np.ndarray  # p = u_x(0) = cp_int . u_interior + cp_N u(1)
    cp_N: float
    w_int: np.ndarray  # Clenshaw-Curtis weights of the interior nodes and of x = 1
    w_N: float
    to_cheb: np.ndarray  # (n+1, nx) equispaced -> Chebyshev nodes
    to_grid: np.ndarray  # (nx, n+1) Chebyshev -> equispaced


def operators(cfg) -> Ops:
    """The collocation constants of a SimConfig (its grid, resolution and interpolation)."""
    return operators_for(cfg.nx, cfg.n_cheb, cfg.interp_order)


@functools.lru_cache(maxsize=32)
def operators_for(nx: int, n_cheb: int, interp_order: int) -> Ops:
    ch = Chebyshev(n_cheb)
    D, D2, w = ch.D, ch.D2, ch.weights
    n = n_cheb
    ops = Ops(
        D2ii=D2[1:n, 1:n],
        D2iN=D2[1:n, n],
        cp_int=D[0, 1:n],
        cp_N=float(D[0, n]),
        w_int=w[1:n],
        w_N=float(w[n]),
        to_cheb=lagrange_matrix(nx, ch.x, interp_order),
        to_grid=barycentric_matrix(ch.x, Grid(nx).x, cheb=True),
    )
    for a in ops:
        if isinstance(a, np.ndarray):
            a.setflags(write=False)
    return ops


class Collocated(NamedTuple):
    """One lam and its gains on the collocation nodes: what the plant, the observer and the
    control law are built from (the simulator and the exact sampled compensator alike)."""

    Ap: jax.Array  # (m, m) d^2/dx^2 + lam on the interior nodes (u(0) = 0, u(1) eliminated)
    row: jax.Array  # (m,) U = row . w: int_0^1 k1 w dy with the w(1) = U term folded in
    denom: jax.Array  # () 1 - w_N k1(1), the fold's divisor
    g: jax.Array  # (m,) the observer gain g1 on the interior nodes
    inj: jax.Array  # (m, m) the observer's output injection: g (x) the row of p = u_x(0)


def collocate(lam, k1, g1, o: Ops) -> Collocated:
    """lam, k1, g1 given on the equispaced grid (nx,) -> ``Collocated``."""
    f = lambda a: jnp.asarray(a, lam.dtype)
    lam_c = f(o.to_cheb) @ lam
    k1_c = f(o.to_cheb) @ k1
    g1_c = f(o.to_cheb) @ g1
    Ap = f(o.D2ii) + jnp.diag(lam_c[1:-1])
    inj = jnp.outer(g1_c[1:-1], f(o.cp_int))
    # U = int_0^1 k1 w dy over [0, w_int, U]  =>  U (1 - w_N k1(1)) = sum w_int k1 w_int
    denom = 1.0 - o.w_N * k1_c[-1]
    return Collocated(Ap, f(o.w_int) * k1_c[1:-1] / denom, denom, g1_c[1:-1], inj)


class Propagator(NamedTuple):
    """Exact one-sample-period propagator of the closed loop for one lam."""

    Phi: jax.Array  # (2m, 2m)
    Gamma: jax.Array  # (2m,)
    Kc: jax.Array  # (2m,)  U = Kc z + Kv * (Ks z_k + v_k), the bracket held over a period
    Kv: jax.Array  # ()     coefficient of the held part (1 unless the law contains U itself)
    Ks: jax.Array  # (2m,)  sampled (held) linear law
    Kobs: jax.Array  # (2m,)  the backstepping law on the observer state (Trajectory.U_obs)


def build_propagator(
    lam: jax.Array,
    k1: jax.Array,
    g1: jax.Array,
    *,
    cfg,
    feedback: Feedback,
) -> Propagator:
    """Propagator for lam, k1, g1 given on the equispaced grid (nx,); ``cfg`` is a
    ``rdjax.numerics.simulate.SimConfig`` (its grid, resolution and sample period)."""
    o = operators(cfg)
    dt = cfg.dt_sample
    m = cfg.n_cheb - 1
    f = lambda a: jnp.asarray(a, lam.dtype)
    c = collocate(lam, k1, g1, o)
    Ap, denom, row, inj = c.Ap, c.denom, c.row, c.inj
    Z = jnp.zeros((m, m), lam.dtype)
    A = jnp.block([[Ap, Z], [inj, Ap - inj]])
    B = jnp.concatenate([f(o.D2iN), f(o.D2iN)])
    zero = jnp.zeros((m,), lam.dtype)
    none = jnp.zeros((2 * m,), lam.dtype)
    Kc, Kv, Ks = none, jnp.ones((), lam.dtype), none
    if feedback is Feedback.STATE:
        Kc, Kv = jnp.concatenate([row, zero]), 1.0 / denom
    elif feedback is Feedback.OBSERVER:
        Kc, Kv = jnp.concatenate([zero, row]), 1.0 / denom
    elif feedback is Feedback.OBSERVER_SAMPLED:
        Ks = jnp.concatenate([zero, row])
    elif feedback is not Feedback.NONE:  # pragma: no cover - enum is closed
        raise ValueError(f"unknown feedback {feedback}")
    Acl = A + jnp.outer(B, Kc)
    Bv = B * Kv
    aug = jnp.zeros((2 * m + 1, 2 * m + 1), lam.dtype)
    aug = aug.at[: 2 * m, : 2 * m].set(Acl * dt).at[: 2 * m, 2 * m].set(Bv * dt)
    E = jax.scipy.linalg.expm(aug)
    return Propagator(Phi=E[: 2 * m, : 2 * m], Gamma=E[: 2 * m, 2 * m], Kc=Kc, Kv=Kv, Ks=Ks,
                      Kobs=jnp.concatenate([zero, row]))
