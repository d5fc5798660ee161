"""rdjax's sampled controllers as policies of the environment, and episode runners.

Any controller of the simulator's ``Controller`` protocol that reads only p (its
``feedback`` is ``Feedback.NONE``: digital backstepping, the trained networks) runs against
the environment unchanged: ``init(params, lam)`` once per episode, then at each step
``step(params, state, p_k) -> (state, U_k)`` on the p_k of the observation.  Run at the
environment's period it gives the simulator's closed loop (``simulate`` with
``SimConfig(dt_sample=dt)``) to rounding.

    env = Environment(EnvConfig(dt=1e-3))
    pol = digital_backstepping(env)
    ro = jax.jit(rollout, static_argnums=(0, 1))(env, pol, None, key, lam, u0)

``rollout`` is one jitted episode (``lax.scan``); ``rollout_loop`` drives the same policy
and environment from a Python loop (one jitted call each per step), the way an external RL
loop does.  Laws folded into the simulator's propagator (``BACKSTEPPING``, ...) are not
sampled controllers and cannot be policies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from rdjax.env.core import Environment, EnvState
from rdjax.errors import UserError
from rdjax.numerics.digital import DigitalBackstepping
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import Controller


@dataclass(frozen=True)
class ControllerPolicy:
    """A sampled controller that reads only p, as a policy: obs -> U (hashable, static)."""

    controller: Controller

    def __post_init__(self):
        fb = getattr(self.controller, "feedback", None)
        if fb is not Feedback.NONE:
            raise UserError(
                f"only sampled controllers that read p alone can be policies; this one folds "
                f"the continuous law {getattr(fb, 'value', fb)!r} into the plant's propagator "
                f"(use rdjax.numerics.DigitalBackstepping for backstepping)")

    def init(self, params, lam):
        return self.controller.init(params, lam)

    def act(self, params, pstate, obs):
        """(new policy state, U) for an observation; reads only its p_k."""
        return self.controller.step(params, pstate, Environment.measurement(obs))


def digital_backstepping(env: Environment, *, lead: float = 0.0) -> ControllerPolicy:
    """Backstepping with its observer driven by the samples of p, at the env's period."""
    c = env.config
    return ControllerPolicy(DigitalBackstepping(dt=c.dt, nx=c.nx, n_cheb=c.n_cheb,
                                                kernel=c.kernel, lead=lead))


def model_policy(path_or_name, env: Environment) -> tuple[ControllerPolicy, Any]:
    """(policy, params) of a trained network (a model directory or the name of a committed
    one, e.g. ``paper-05ms-lti-floor-finetuned``); UserError unless it was trained at the
    environment's period and grid."""
    from rdjax.models.controller import load_neural_controller

    ld = load_neural_controller(path_or_name, kind=None)
    c = env.config
    if abs(ld.dt_sample - c.dt) > 1e-9 * c.dt:
        raise UserError(f"{path_or_name} is a {ld.dt_sample * 1e3:g} ms controller; run it in an "
                        f"environment with dt={ld.dt_sample:g}, not {c.dt:g}")
    if ld.nx != c.nx:
        raise UserError(f"{path_or_name} reads lam on nx={ld.nx} points; the environment has "
                        f"nx={c.nx}")
    return ControllerPolicy(ld.controller), ld.params


class Rollout(NamedTuple):
    """One episode (leading axes of a batch first): obs (N+1, d) at t_0..t_N, U, reward,
    done (N,), info (dict of (N,) arrays, see ``Environment.step``), and the final state."""

    obs: jax.Array
    U: jax.Array
    reward: jax.Array
    done: jax.Array
    info: dict
    final: EnvState


def rollout(env: Environment, policy, params, key, lam=None, u0=None, gains=None) -> Rollout:
    """One whole episode of ``policy`` (``init(params, lam)``, ``act(params, pstate, obs)``)
    in one ``lax.scan``; jit with ``static_argnums=(0, 1)`` and vmap over key, lam, u0
    (``gains``: see ``Environment.reset``)."""
    state, obs0 = env.reset(key, lam, u0, gains)
    pstate = policy.init(params, state.lam)

    def body(carry, _):
        s, ps, obs = carry
        ps, U = policy.act(params, ps, obs)
        s, obs, r, done, info = env.step(s, U)
        return (s, ps, obs), (obs, r, done, info)

    (final, _, _), (obs, r, done, info) = jax.lax.scan(
        body, (state, pstate, obs0), None, length=env.config.n_steps)
    return Rollout(jnp.concatenate([obs0[None], obs]), info["U"], r, done, info, final)


def rollout_batch(env: Environment, policy, params, keys, lams=None, u0s=None,
                  gains=None) -> Rollout:
    """``rollout`` vmapped over keys (B,) and, where given, lams and u0s (B, nx)."""
    one = lambda k, l, u, g: rollout(env, policy, params, k, l, u, g)
    return jax.vmap(one)(keys, lams, u0s, gains)


def rollout_loop(env: Environment, policy, params, keys, lams=None, u0s=None, gains=None, *,
                 steps: int | None = None) -> Rollout:
    """The same batch of episodes driven from a Python loop: one jitted policy call and one
    jitted environment step per control period (what an RL library's loop does).  ``steps``
    stops early (for timing); the default is the whole episode."""
    reset, act, step = _loop_fns(env, policy)
    state, obs = reset(keys, lams, u0s, gains)
    pstate = act.init(params, state.lam)
    out = [[] for _ in range(4)]
    obs_all = [obs]
    for _ in range(env.config.n_steps if steps is None else steps):
        pstate, U = act(params, pstate, obs)
        state, obs, r, done, info = step(state, U)
        for lst, v in zip(out, (U, r, done, info)):
            lst.append(v)
        obs_all.append(obs)
    U, r, done, info = out
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a, axis=1), *xs)
    return Rollout(jnp.stack(obs_all, axis=1), jnp.stack(U, axis=1), jnp.stack(r, axis=1),
                   jnp.stack(done, axis=1), stack(info), state)


class _Act:
    def __init__(self, policy):
        self.init = jax.jit(jax.vmap(policy.init, in_axes=(None, 0)))
        self._act = jax.jit(jax.vmap(policy.act, in_axes=(None, 0, 0)), donate_argnums=1)

    def __call__(self, params, pstate, obs):
        return self._act(params, pstate, obs)


_LOOP_CACHE: dict = {}


def _loop_fns(env: Environment, policy):
    """Jitted batched reset, policy and step, cached per (env, policy) so that repeated
    loops do not recompile.  The policy and the step *donate* the state they are given (it
    is invalid after the call): without that, every call copies the per-plant propagators
    that pass through it unchanged (31 MB for 1,024 plants), five times the cost of the
    step itself."""
    key = (env, policy)
    if key not in _LOOP_CACHE:
        _LOOP_CACHE[key] = (jax.jit(env.reset_batch), _Act(policy),
                            jax.jit(env.step_batch, donate_argnums=0))
    return _LOOP_CACHE[key]
