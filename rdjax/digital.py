"""Backstepping implemented digitally: the observer driven by the *samples* of p.

``rdjax.simulate.BACKSTEPPING`` folds the observer into the plant's propagator, so it reads p
continuously and no measurement noise can reach it; ``SAMPLED_BACKSTEPPING`` holds the exact
law but its observer is still continuous.  ``DigitalBackstepping`` is what one would deploy
next to a sampled neural controller: at each sample t_k it reads p_k, advances the observer
over one period with p linear between the last two samples (the exact discretisation of
``rdjax.train.observer_operator``) and applies U_k = int k1 uhat(t_k), held until t_{k+1}.  It
sees exactly the measurements a neural controller sees, noise included.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from rdjax.kernels import DEFAULT_KERNEL, KernelConfig, gains
from rdjax.simulate import Feedback


class DigitalState(NamedTuple):
    op: tuple  # (Phi, G0, G1, row) of observer_operator for this lam and period
    x: jax.Array  # observer state at the last sample
    p_prev: jax.Array
    j: jax.Array


@dataclasses.dataclass(frozen=True)
class DigitalBackstepping:
    dt: float  # the controller's sample period
    nx: int = 101
    n_cheb: int = 32
    kernel: KernelConfig = DEFAULT_KERNEL
    feedback: Feedback = Feedback.NONE

    def init(self, params, lam):
        from rdjax.train import observer_operator

        k1, g1 = gains(lam, self.kernel)
        op = observer_operator(lam, k1, g1, nx=self.nx, n_cheb=self.n_cheb, dt=self.dt)
        x0 = jnp.zeros(op[0].shape[0], lam.dtype)
        return DigitalState(op, x0, jnp.zeros((), lam.dtype), jnp.zeros((), jnp.int32))

    def step(self, params, state: DigitalState, p):
        Phi, G0, G1, row = state.op
        adv = Phi @ state.x + G0 * state.p_prev + G1 * (p - state.p_prev)
        x = jnp.where(state.j > 0, adv, state.x)  # uhat(., 0) = 0
        return DigitalState(state.op, x, p, state.j + 1), row @ x
