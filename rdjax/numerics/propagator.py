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

The plant.  ``SimConfig.plant`` picks the discretisation of the *plant* only (the observer,
the kernels and the control law stay on the Chebyshev collocation above):

    chebyshev   the same collocation as the observer (the default; ``operators``)
    fd          an independent one (``fd_operators``): the method of lines with second-order
                central differences on a uniform grid of ``n_fd`` nodes, the Dirichlet node
                u_{N-1} = U as the actuation and p = (-3 u_0 + 4 u_1 - u_2) / (2h), u_0 = 0,
                the one-sided second-order difference, as the measurement; trapezoid weights
                for its norms.  Held over a period it is LTI too, and is propagated by the same
                exact exponential (the observer, driven by the FD plant's p, beside it).

``PlantOps`` is what the simulator needs of either.  ``build_propagator`` also takes a plant
lam different from the controller's (``lam_plant``: model mismatch) and returns the response
``Gamma_b`` of one period to a unit constant bias on the measured p (``bias=True``).
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.numerics.grid import Chebyshev, Grid, barycentric_matrix, lagrange_matrix

PLANTS = ("chebyshev", "fd")  # SimConfig.plant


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


class PlantOps(NamedTuple):
    """Numpy constants of the plant's discretisation: nodes 0..n (x = 0 and 1 included), the
    unknowns at the interior nodes 1..n-1, u(0) = 0 and u(1) = U eliminated."""

    kind: str
    L_int: np.ndarray  # (mp, mp) d^2/dx^2 on the interior nodes
    L_iN: np.ndarray  # (mp,) its column of u(1) = U
    c_int: np.ndarray  # p = u_x(0) = c_int . u_interior + c_N U
    c_N: float
    w_int: np.ndarray  # quadrature weights of the interior nodes and of x = 1
    w_N: float
    from_grid: np.ndarray  # (n+1, nx) equispaced -> plant nodes
    to_grid: np.ndarray  # (nx, n+1) plant nodes -> equispaced
    obs_to_plant: np.ndarray | None  # (n+1, n_cheb+1) Chebyshev -> plant nodes (None: same)


def plant_operators(cfg) -> PlantOps:
    """The plant's constants of a SimConfig (``cfg.plant``: "chebyshev" or "fd")."""
    if getattr(cfg, "plant", "chebyshev") == "fd":
        return fd_operators(cfg.n_fd, cfg.nx, cfg.n_cheb, cfg.interp_order)
    o = operators(cfg)
    return PlantOps("chebyshev", o.D2ii, o.D2iN, o.cp_int, o.cp_N, o.w_int, o.w_N, o.to_cheb,
                    o.to_grid, None)


@functools.lru_cache(maxsize=32)
def fd_operators(n_fd: int, nx: int, n_cheb: int, interp_order: int) -> PlantOps:
    """Second-order finite differences on the uniform grid x_i = i h, h = 1/(n_fd - 1)."""
    if not (isinstance(n_fd, int) and n_fd >= 5):
        raise ValueError(f"the FD plant needs n_fd >= 5 nodes, got {n_fd!r}")
    n = n_fd - 1
    h = 1.0 / n
    mp = n - 1
    L = (np.diag(np.full(mp, -2.0)) + np.diag(np.ones(mp - 1), 1)
         + np.diag(np.ones(mp - 1), -1)) / h**2
    L_iN = np.zeros(mp)
    L_iN[-1] = 1.0 / h**2
    c = np.zeros(n + 1)  # one-sided, second order: (-3 u_0 + 4 u_1 - u_2) / (2h)
    c[:3] = np.array([-3.0, 4.0, -1.0]) / (2 * h)
    w = Grid(n_fd).weights
    xf = Grid(n_fd).x
    ops = PlantOps("fd", L, L_iN, c[1:n], float(c[n]), w[1:n], float(w[n]),
                   lagrange_matrix(nx, xf, interp_order),
                   lagrange_matrix(n_fd, Grid(nx).x, interp_order),
                   barycentric_matrix(Chebyshev(n_cheb).x, xf, cheb=True))
    for a in ops:
        if isinstance(a, np.ndarray):
            a.setflags(write=False)
    return ops


class PlantBlock(NamedTuple):
    """The plant for one lam: u' = A u + B U, p = c . u + c_N U, and the state-feedback row."""

    A: jax.Array  # (mp, mp)
    B: jax.Array  # (mp,)
    row: jax.Array  # (mp,) U = row . u: int_0^1 k1 u dy on the plant's nodes, U(1) folded in
    denom: jax.Array  # ()


def plant_block(lam_plant, k1, po: PlantOps) -> PlantBlock:
    """The plant's operator for its lam (given on the equispaced grid)."""
    f = lambda a: jnp.asarray(a, lam_plant.dtype)
    lam_p = f(po.from_grid) @ lam_plant
    k1_p = f(po.from_grid) @ k1
    denom = 1.0 - po.w_N * k1_p[-1]
    return PlantBlock(f(po.L_int) + jnp.diag(lam_p[1:-1]), f(po.L_iN),
                      f(po.w_int) * k1_p[1:-1] / denom, denom)


class Propagator(NamedTuple):
    """Exact one-sample-period propagator of the closed loop for one lam."""

    Phi: jax.Array  # (2m, 2m)
    Gamma: jax.Array  # (2m,)
    Kc: jax.Array  # (2m,)  U = Kc z + Kv * (Ks z_k + v_k), the bracket held over a period
    Kv: jax.Array  # ()     coefficient of the held part (1 unless the law contains U itself)
    Ks: jax.Array  # (2m,)  sampled (held) linear law
    Kobs: jax.Array  # (2m,)  the backstepping law on the observer state (Trajectory.U_obs)
    # (2m,) one period's response to a unit constant bias on the measured p (bias=True only);
    # with the plant's mp unknowns in place of m, the state is (mp + m,) throughout
    Gamma_b: jax.Array | None = None


def build_propagator(
    lam: jax.Array,
    k1: jax.Array,
    g1: jax.Array,
    *,
    cfg,
    feedback: Feedback,
    lam_plant: jax.Array | None = None,
    bias: bool = False,
) -> Propagator:
    """Propagator for lam, k1, g1 given on the equispaced grid (nx,); ``cfg`` is a
    ``rdjax.numerics.simulate.SimConfig`` (its grid, resolution, plant and sample period).

    The observer and the laws use lam, k1, g1; the plant uses ``lam_plant`` (default: lam).
    ``bias=True`` also gives Gamma_b, the response over one period to a unit bias on the p
    that the observer reads (its injection g1 (p + b - uhat_x(0)))."""
    o = operators(cfg)
    dt = cfg.dt_sample
    m = cfg.n_cheb - 1
    f = lambda a: jnp.asarray(a, lam.dtype)
    c = collocate(lam, k1, g1, o)
    Ap, denom, row, inj = c.Ap, c.denom, c.row, c.inj
    po = plant_operators(cfg)
    if po.kind == "chebyshev" and lam_plant is None:
        pl = PlantBlock(Ap, f(o.D2iN), row, denom)  # the plant is the observer's collocation
    else:
        pl = plant_block(lam if lam_plant is None else lam_plant, k1, po)
    mp = pl.A.shape[0]
    if po.kind == "chebyshev":
        A = jnp.block([[pl.A, jnp.zeros((m, m), lam.dtype)], [inj, Ap - inj]])
        B = jnp.concatenate([f(o.D2iN), f(o.D2iN)])
    else:
        # the observer reads the FD plant's p = c . u + c_N U against its own uhat_x(0)
        A = jnp.block([[pl.A, jnp.zeros((mp, m), lam.dtype)],
                       [jnp.outer(c.g, f(po.c_int)), Ap - inj]])
        B = jnp.concatenate([pl.B, f(o.D2iN) + c.g * (po.c_N - o.cp_N)])
    zero = jnp.zeros((m,), lam.dtype)
    zero_p = jnp.zeros((mp,), lam.dtype)
    n = mp + m
    none = jnp.zeros((n,), lam.dtype)
    Kc, Kv, Ks = none, jnp.ones((), lam.dtype), none
    if feedback is Feedback.STATE:
        Kc, Kv = jnp.concatenate([pl.row, zero]), 1.0 / pl.denom
    elif feedback is Feedback.OBSERVER:
        Kc, Kv = jnp.concatenate([zero_p, row]), 1.0 / denom
    elif feedback is Feedback.OBSERVER_SAMPLED:
        Ks = jnp.concatenate([zero_p, row])
    elif feedback is not Feedback.NONE:  # pragma: no cover - enum is closed
        raise ValueError(f"unknown feedback {feedback}")
    Acl = A + jnp.outer(B, Kc)
    Bv = B * Kv
    aug = jnp.zeros((n + 1, n + 1), lam.dtype)
    aug = aug.at[:n, :n].set(Acl * dt).at[:n, n].set(Bv * dt)
    E = jax.scipy.linalg.expm(aug)
    Gamma_b = None
    if bias:  # a second exponential, so that Phi and Gamma are those of the unbiased loop
        Gb = jnp.concatenate([zero_p, c.g])
        Eb = jax.scipy.linalg.expm(aug.at[:n, n].set(Gb * dt))
        Gamma_b = Eb[:n, n]
    return Propagator(Phi=E[:n, :n], Gamma=E[:n, n], Kc=Kc, Kv=Kv, Ks=Ks,
                      Kobs=jnp.concatenate([zero_p, row]), Gamma_b=Gamma_b)
