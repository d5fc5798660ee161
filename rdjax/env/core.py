"""The plant as a functional environment: ``reset(key, lam, u0) -> (state, obs)`` and
``step(state, U) -> (state, obs, reward, done, info)``, pure and jittable, for one plant;
``jax.vmap`` them over a batch (``Environment.reset_batch`` / ``step_batch`` do).

It is the simulator's plant, not a copy of it: ``rdjax.numerics.propagator.build_propagator``
with ``Feedback.NONE`` gives the exact one-period propagator of [u, uhat] (u on the plant's
discretisation, ``EnvConfig.plant``: the Chebyshev collocation or the independent finite
differences; the observer uhat runs on the Chebyshev nodes, driven by the applied U and the
continuous p, exactly as in ``rdjax.numerics.simulate``, whose output functions give the
norms and the label U_bs), so that

    z_{k+1} = Phi z_k + Gamma U_k,        p_k = cp . u_k + cp_N U_{k-1}

with U_k held over [t_k, t_{k+1}) and p_k measured at t_k with the boundary value still held
from the previous period (U_{-1} = 0): the simulator's closed loop, one period per call.
A sampled controller run against it step by step (``rdjax.env.policy``) reproduces
``simulate`` to rounding.  Float64 throughout (``import rdjax`` enables x64).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.env.config import EnvConfig
from rdjax.errors import UserError
from rdjax.numerics.families import chebyshev_lam, sample_sine_coeffs, sine_series
from rdjax.numerics.kernels import gains as solve_gains
from rdjax.numerics.propagator import Feedback, build_propagator, operators, plant_operators
from rdjax.numerics.simulate import output_fns

F64 = jnp.float64


class EnvState(NamedTuple):
    """One environment's state (a pytree; batched states have a leading axis)."""

    z: jax.Array  # (mp + m,) [u, uhat] at the interior plant and Chebyshev nodes at t_k
    U_prev: jax.Array  # () the boundary value held over the last period (u(1, t_k^-))
    k: jax.Array  # () int32 step index, t_k = k dt
    p_hist: jax.Array  # (history+1,) p_k, p_{k-1}, ...
    lam: jax.Array  # (nx,)
    n0: jax.Array  # () ||u0||, the reward's scale
    Phi: jax.Array  # (mp + m, mp + m) exact propagator over one period (Feedback.NONE)
    Gamma: jax.Array  # (mp + m,)
    Kobs: jax.Array  # (mp + m,) U_bs = Kobs . z: the backstepping law on the observer state


@dataclass(frozen=True)
class Environment:
    """u_t = u_xx + lam(x) u, u(0) = 0, u(1) = U, p = u_x(0), one control period per step.

        env = Environment(EnvConfig(dt=1e-3))
        state, obs = jax.jit(env.reset)(key)            # lam, u0 drawn from the families
        state, obs, r, done, info = jax.jit(env.step)(state, U)

    Hashable (a static argument of jit).  See ``EnvConfig`` for the observation and reward.
    """

    config: EnvConfig = EnvConfig()

    def __post_init__(self):
        if not isinstance(self.config, EnvConfig):
            raise UserError(f"Environment needs an EnvConfig, got {type(self.config).__name__}")

    # -- the families ----------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        return self.config.sim.x

    def sample_lam(self, key) -> jax.Array:
        """lam = amplitude cos(nu arccos x), nu ~ U[nu_min, nu_max] (one plant)."""
        c = self.config
        nu = jax.random.uniform(key, (), F64, c.nu_min, c.nu_max)
        return chebyshev_lam(nu, self.x, c.amplitude)

    def sample_u0(self, key) -> jax.Array:
        """The data set's smooth sine-series initial condition (one plant)."""
        c = self.config
        k_dir, k_norm = jax.random.split(key)
        a = sample_sine_coeffs(k_dir, k_norm, (), modes=c.ic_modes, decay=c.ic_decay,
                               norm_min=c.ic_norm_min, norm_max=c.ic_norm_max)
        return sine_series(a, self.x)

    def draw(self, key) -> tuple[jax.Array, jax.Array]:
        """(lam, u0) from the families: what ``reset(key)`` simulates."""
        k_lam, k_u0 = jax.random.split(key)
        return self.sample_lam(k_lam), self.sample_u0(k_u0)

    # -- reset and step ------------------------------------------------------------------
    def reset(self, key, lam=None, u0=None, gains=None) -> tuple[EnvState, jax.Array]:
        """New episode from u(., 0) = u0, uhat(., 0) = 0, U_{-1} = 0.  lam and u0 (on the nx
        grid) are drawn from the config's families with ``key`` where not given.  Builds the
        gains (kernel solve; or takes ``gains=(k1, g1)`` of lam, e.g. from the kernel
        operator) and the exact propagator: the costly part of an episode.  The gains set only
        the built-in observer behind ``U_bs`` and ``l2hat``; the plant itself needs none."""
        c, sim = self.config, self.config.sim
        if lam is None or u0 is None:
            lam_d, u0_d = self.draw(key)
            lam = lam_d if lam is None else lam
            u0 = u0_d if u0 is None else u0
        lam, u0 = jnp.asarray(lam, F64), jnp.asarray(u0, F64)
        if lam.shape != (c.nx,) or u0.shape != (c.nx,):
            raise UserError(f"reset: lam and u0 must each be given on the nx={c.nx} grid (one "
                            f"plant; vmap for a batch), got {lam.shape} and {u0.shape}")
        k1, g1 = solve_gains(lam, c.kernel) if gains is None else gains
        prop = build_propagator(lam, k1, g1, cfg=sim, feedback=Feedback.NONE)
        po = plant_operators(sim)
        u0_p = jnp.asarray(po.from_grid) @ u0
        z0 = jnp.concatenate([u0_p[1:-1], jnp.zeros((c.n_cheb - 1,), F64)])
        zero = jnp.zeros((), F64)
        p0 = self._p(z0, zero)
        n0 = self._outputs(prop.Kobs)(z0, zero, p0)["l2"]
        state = EnvState(z=z0, U_prev=zero, k=jnp.zeros((), jnp.int32),
                         p_hist=jnp.zeros((c.history + 1,), F64).at[0].set(p0), lam=lam,
                         n0=n0, Phi=prop.Phi, Gamma=prop.Gamma, Kobs=prop.Kobs)
        return state, self.observe(state)

    def step(self, state: EnvState, U) -> tuple[EnvState, jax.Array, jax.Array, jax.Array, dict]:
        """Hold U (clipped to +-u_max) over [t_k, t_{k+1}); return the state at t_{k+1}, its
        observation, the reward of the step, done = terminated | truncated, and info (the
        applied "U", "t" = t_{k+1}, "l2" = ||u||, "l2hat", "l2err" = ||uhat - u||, "U_bs",
        "terminated", "truncated")."""
        c = self.config
        U = jnp.clip(jnp.asarray(U, F64).reshape(()), -c.u_max, c.u_max)
        out = self._outputs(state.Kobs)
        l2_before = out(state.z, state.U_prev, state.p_hist[0])["l2"]
        z = state.Phi @ state.z + state.Gamma * U
        p = self._p(z, U)
        k = state.k + 1
        hist = jnp.concatenate([p[None], state.p_hist[:-1]])
        new = state._replace(z=z, U_prev=U, k=k, p_hist=hist)
        l2 = out(z, U, p)["l2"]
        n0 = jnp.maximum(state.n0, jnp.finfo(F64).tiny)
        truncated = k >= c.n_steps
        blew_up = ~jnp.isfinite(l2) | (l2 > c.blowup_ratio * n0)
        terminated = blew_up & ~truncated
        success = truncated & ~blew_up & (l2 <= c.success_ratio * n0)
        reward = ((l2_before - l2) / n0 - c.effort_weight * c.dt * (U / n0) ** 2
                  + c.terminal_bonus * success)
        info = {**self.summary(new), "terminated": terminated, "truncated": truncated}
        return new, self.observe(new), reward, terminated | truncated, info

    def summary(self, state: EnvState) -> dict:
        """What ``step`` reports of the state it reached: "U" (the boundary value held over
        the last period; 0 at reset), "t" = t_k, "l2" = ||u(., t_k)||, "l2hat" =
        ||uhat||, "l2err" = ||uhat - u||, "U_bs" = the backstepping law on uhat(., t_k)."""
        out = self._outputs(state.Kobs)(state.z, state.U_prev, state.p_hist[0])
        return {"U": state.U_prev, "t": state.k * self.config.dt, "l2": out["l2"],
                "l2hat": out["l2hat"], "l2err": out["l2err"], "U_bs": out["U_obs"]}

    def observe(self, state: EnvState) -> jax.Array:
        """The observation of a state (see ``EnvConfig``)."""
        c = self.config
        parts = [state.p_hist]
        if c.observe_lam:
            parts.append(state.lam)
        if c.observe_backstepping:
            parts.append((state.Kobs @ state.z)[None])
        if c.observe_time:
            parts.append((state.k * (c.dt / c.T)).astype(F64)[None])
        return jnp.concatenate(parts)

    @staticmethod
    def measurement(obs) -> jax.Array:
        """p_k, the current sample of u_x(0), from an observation (or a batch of them)."""
        return obs[..., 0]

    def field(self, state: EnvState) -> jax.Array:
        """u(., t_k) on the equispaced nx grid (boundary value u(1) = the held U)."""
        po = plant_operators(self.config.sim)
        mp = po.L_int.shape[0]
        full = jnp.concatenate([jnp.zeros((1,), F64), state.z[:mp], state.U_prev[None]])
        return jnp.asarray(po.to_grid) @ full

    # -- batches -------------------------------------------------------------------------
    def reset_batch(self, keys, lams=None, u0s=None, gains=None):
        """vmap of ``reset`` over keys (B,) and, where given, lams (B, nx), u0s (B, nx) and
        gains ((B, nx), (B, nx))."""
        return jax.vmap(self.reset)(keys, lams, u0s, gains)

    def step_batch(self, states, U):
        """vmap of ``step`` over a batch of states and actions U (B,)."""
        return jax.vmap(self.step)(states, U)

    # -- helpers -------------------------------------------------------------------------
    def _p(self, z, U_held):
        """p = u_x(0) of the plant, its boundary value U_held."""
        po = plant_operators(self.config.sim)
        mp = po.L_int.shape[0]
        return jnp.asarray(po.c_int) @ z[:mp] + po.c_N * U_held

    def _outputs(self, Kobs):
        """The simulator's own per-sample outputs (``rdjax.numerics.simulate.output_fns``:
        l2, l2hat, l2err, U_obs) of a state z with the boundary value U."""
        sim = self.config.sim
        po = plant_operators(sim)
        return output_fns(operators(sim), po, _KobsOnly(Kobs), self.config.n_cheb - 1,
                           po.L_int.shape[0], F64, False)[0]


class _KobsOnly(NamedTuple):
    Kobs: jax.Array
