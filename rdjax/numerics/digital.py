"""Backstepping implemented digitally: the observer driven by the *samples* of p.

``rdjax.numerics.simulate.BACKSTEPPING`` folds the observer into the plant's propagator, so
it reads p continuously and no measurement noise can reach it; ``SAMPLED_BACKSTEPPING``
holds the exact law but its observer is still continuous.  ``DigitalBackstepping`` is what
one would deploy next to a sampled neural controller: at each sample t_k it reads p_k,
advances the observer over one period with p linear between the last two samples (the
exact discretisation of ``rdjax.numerics.compensator.observer_operator``) and applies
U_k = int k1 uhat(t_k), held until t_{k+1}.  It sees exactly the measurements a neural
controller sees, noise included.

``lead`` > 0 applies U_k + lead (U_k - U_{k-1}) instead: the law extrapolated ``lead`` of a
period ahead.  A held input lags the law it samples by half a period; ``lead=0.5`` removes
that lag, and E_u at nu = 6.5 falls about tenfold at every period, 1.62e-2 -> 1.69e-3 at
0.5 ms (still first order in the period; ``experiments/hold_floors.py``).  The networks'
version is ``train.lead``.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from rdjax.numerics.compensator import observer_operator
from rdjax.numerics.kernels import DEFAULT_KERNEL, KernelConfig, gains
from rdjax.numerics.propagator import Feedback


class DigitalState(NamedTuple):
    op: tuple  # (Phi, G0, G1, row) of observer_operator for this lam and period
    x: jax.Array  # observer state at the last sample
    p_prev: jax.Array
    j: jax.Array
    U_prev: jax.Array  # the law at the last sample (before any lead)


@dataclasses.dataclass(frozen=True)
class DigitalBackstepping:
    dt: float  # the controller's sample period
    nx: int = 101
    n_cheb: int = 32
    kernel: KernelConfig = DEFAULT_KERNEL
    feedback: Feedback = Feedback.NONE
    lead: float = 0.0  # fraction of a period the applied input is extrapolated ahead

    def init(self, params, lam):
        k1, g1 = gains(lam, self.kernel)
        op = observer_operator(lam, k1, g1, nx=self.nx, n_cheb=self.n_cheb, dt=self.dt)
        x0 = jnp.zeros(op[0].shape[0], lam.dtype)
        zero = jnp.zeros((), lam.dtype)
        return DigitalState(op, x0, zero, jnp.zeros((), jnp.int32), zero)

    def step(self, params, state: DigitalState, p):
        Phi, G0, G1, row = state.op
        adv = Phi @ state.x + G0 * state.p_prev + G1 * (p - state.p_prev)
        x = jnp.where(state.j > 0, adv, state.x)  # uhat(., 0) = 0
        U = row @ x
        out = U + self.lead * (U - state.U_prev) if self.lead else U
        return DigitalState(state.op, x, p, state.j + 1, U), out
