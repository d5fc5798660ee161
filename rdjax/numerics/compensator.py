"""The exact sampled compensator: the backstepping output-feedback law as a discrete-time map.

For a fixed lam the observer-based law p -> U = T[lam, p] (observer driven by p, its boundary
value and output the control law U = int k1 uhat) is linear and time invariant.  With p linear
between samples (first-order hold) it is propagated exactly over one sample period dt,

    x_{k+1} = Phi x_k + G0 p_k + G1 (p_{k+1} - p_k),     U_k = row . x_k,

on the simulator's own collocation (``rdjax.numerics.simulate.operators``: Chebyshev nodes,
spectral u_x(0), Clenshaw-Curtis weights, the U(1) term of the integral folded in).  It labels
any measured history exactly (DAgger, excitation data) and runs digital backstepping.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rdjax.numerics.propagator import collocate, operators_for


def observer_operator(lam, k1, g1, *, nx: int, n_cheb: int, dt: float, order: int = 7):
    """Exact discretisation of p -> U = T[lam, p] over one sample period dt, p linear between
    samples (first-order hold): x_{k+1} = Phi x_k + G0 p_k + G1 (p_{k+1} - p_k), U_k = row x_k.

    Same collocation as ``rdjax.numerics.simulate`` (Chebyshev nodes, spectral u_x(0),
    Clenshaw-Curtis weights, U = int k1 uhat with the U(1) term folded in)."""
    o = operators_for(nx, n_cheb, order)
    c = collocate(lam, k1, g1, o)
    m = n_cheb - 1
    row, g = c.row, c.g
    cp_N, D2iN = o.cp_N, jnp.asarray(o.D2iN)
    # uhat' = uhat_xx + lam uhat + g1 (p - uhat_x(0)),  uhat(1) = U = row . uhat
    A = c.Ap - c.inj + jnp.outer(D2iN - g * cp_N, row)
    M = jnp.zeros((m + 2, m + 2), A.dtype)
    M = M.at[:m, :m].set(A * dt).at[:m, m].set(g * dt).at[m, m + 1].set(1.0)
    E = jax.scipy.linalg.expm(M)
    return E[:m, :m], E[:m, m], E[:m, m + 1], row


def apply_operator(op, p):
    """U_k = T[lam, p](t_k) for a sampled history p (n,), from the zero observer state."""
    Phi, G0, G1, row = op

    def step(x, pp):
        pk, pk1 = pp
        return Phi @ x + G0 * pk + G1 * (pk1 - pk), row @ x

    xT, U = jax.lax.scan(step, jnp.zeros(Phi.shape[0], Phi.dtype), (p[:-1], p[1:]))
    return jnp.concatenate([U, (row @ xT)[None]])
