"""Speed of the environment (issue 23): ``python -m rdjax.bench env``.

For 1, 64 and 1,024 parallel plants, T = 2 s, at the 1 ms and 0.5 ms periods (2,000 and
4,000 steps), with digital backstepping (float64, its observer driven by the samples of p)
as the policy:

    jit   : the whole episode in one ``lax.scan`` (policy and plant jitted together)
    loop  : a Python loop calling the jitted batched policy and the jitted batched step once
            per period (``rdjax.env.rollout_loop``'s route), timed over ``LOOP_STEPS`` steps
    gym   : the gymnasium adapters with a numpy policy (U = -0.1 p) on the host: the single
            ``Env`` (n = 1) and the ``VectorEnv`` (n = 64, 1,024), 1 ms, ``LOOP_STEPS`` steps

Env-steps per second count every plant: n * steps / seconds.  ``episode`` is a whole T = 2 s
batch: reset (kernel solves and the exact propagators) + the policy's init + the steps, all
jitted (the loop's is the reset plus ``steps`` times its measured per-step time).  Compile
time is excluded (each program runs once before it is timed).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.bench.core import _rec
from rdjax.env import EnvConfig, Environment, digital_backstepping
from rdjax.env.policy import _loop_fns

SIZES = (1, 64, 1024)
PERIODS = ((1e-3, "1ms"), (5e-4, "05ms"))
LOOP_STEPS = 200
T = 2.0


def _block(x):
    return jax.block_until_ready(x)


def _timed(fn, *args):
    """(seconds, result) of one call, after one untimed call (compile, warm-up)."""
    _block(fn(*args))
    t0 = time.perf_counter()
    out = _block(fn(*args))
    return time.perf_counter() - t0, out


def _episode_fn(env, pol):
    """Jitted (states, policy states) -> the whole episode's rewards, scan over periods."""

    def run(states, pstates):
        step = jax.vmap(env.step)
        act = jax.vmap(pol.act, in_axes=(None, 0, 0))
        obs0 = jax.vmap(env.observe)(states)

        def body(carry, _):
            s, ps, obs = carry
            ps, U = act(None, ps, obs)
            s, obs, r, _, _ = step(s, U)
            return (s, ps, obs), r

        (s, _, _), r = jax.lax.scan(body, (states, pstates, obs0), None,
                                    length=env.config.n_steps)
        return s.z, r

    return jax.jit(run)


def _jit_and_loop(dt, tag):
    env = Environment(EnvConfig(T=T, dt=dt))
    pol = digital_backstepping(env)
    N = env.config.n_steps
    reset, act, step = _loop_fns(env, pol)
    episode = _episode_fn(env, pol)
    note = f"digital backstepping, T={T:g} s, {N} steps, float64"
    for n in SIZES:
        keys = jax.random.split(jax.random.key(n), n)
        t_reset, (states, obs) = _timed(reset, keys)
        t_init, pst = _timed(act.init, None, states.lam)
        t_ep, _ = _timed(episode, states, pst)
        yield _rec(f"env_jit_n{n}_{tag}_steps_per_second", n * N / t_ep, "1/s", note=note)
        yield _rec(f"env_jit_episode_n{n}_{tag}_seconds", t_reset + t_init + t_ep, "s",
                   note=f"{n} episodes: reset {t_reset:.3g} s + policy init {t_init:.3g} s + "
                        f"steps {t_ep:.3g} s")
        # the loop's programs donate their state: compile them on copies
        copy = lambda t: jax.tree.map(jnp.copy, t)
        _, U = act(None, copy(pst), obs)
        _block(step(copy(states), U))
        s, o, p = states, obs, pst
        t0 = time.perf_counter()
        for _ in range(LOOP_STEPS):
            p, U = act(None, p, o)
            s, o, _, _, _ = step(s, U)
        _block(o)
        per = (time.perf_counter() - t0) / LOOP_STEPS
        yield _rec(f"env_loop_n{n}_{tag}_steps_per_second", n / per, "1/s",
                   note=f"Python loop, jitted policy + jitted step, {LOOP_STEPS} steps timed")
        yield _rec(f"env_loop_episode_n{n}_{tag}_seconds", t_reset + t_init + N * per, "s",
                   note=f"reset + policy init + {N} x the measured per-step time")


def _gym():
    from rdjax.env.gym import ReactionDiffusionEnv, ReactionDiffusionVectorEnv

    for n in SIZES:
        env = (ReactionDiffusionEnv(T=T) if n == 1 else ReactionDiffusionVectorEnv(n, T=T))
        obs, _ = env.reset(seed=0)
        env.step(np.zeros(env.action_space.shape))  # compile
        t0 = time.perf_counter()
        for _ in range(LOOP_STEPS):
            obs, *_ = env.step(-0.1 * obs[..., :1])
        per = (time.perf_counter() - t0) / LOOP_STEPS
        yield _rec(f"env_gym_n{n}_1ms_steps_per_second", n / per, "1/s",
                   note=f"gymnasium {'Env' if n == 1 else 'VectorEnv'}, numpy policy, "
                        f"{LOOP_STEPS} steps timed")
        t0 = time.perf_counter()
        env.reset(seed=1)
        yield _rec(f"env_gym_reset_n{n}_1ms_seconds", time.perf_counter() - t0, "s")


def run():
    jnp.zeros(())  # start the backend before timing
    for dt, tag in PERIODS:
        yield from _jit_and_loop(dt, tag)
    try:
        import gymnasium  # noqa: F401
    except ImportError:  # the gym extra is not installed
        return
    yield from _gym()
