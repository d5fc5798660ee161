"""rdjax.env: the functional environment against the simulator's closed loop, its batching
and jit, the policies, and its config's errors.  Tiny horizons keep the tier fast; the
compiled programs are shared through module fixtures."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rdjax  # noqa: F401  (x64)
from rdjax.env import (
    ControllerPolicy,
    EnvConfig,
    Environment,
    digital_backstepping,
    model_policy,
    rollout_batch,
    rollout_loop,
)
from rdjax.errors import UserError
from rdjax.numerics import BACKSTEPPING, chebyshev_lam, simulate_batch, sine_series

CFG = EnvConfig(T=0.04, dt=1e-3, history=2, observe_backstepping=True, observe_time=True)
ENV = Environment(CFG)
NU = (5.0, 8.5)


def _cases(env):
    x = env.x
    lams = chebyshev_lam(jnp.asarray(NU), x)
    u0s = jnp.stack([sine_series(jnp.array([1.0, -0.4, 0.2]), x),
                     sine_series(jnp.array([-0.6, 0.0, 0.5, 0.3]), x)])
    return lams, u0s


@pytest.fixture(scope="module")
def digital_runs():
    """(rollout_batch of digital backstepping, the simulator's trajectories) for two cases."""
    lams, u0s = _cases(ENV)
    pol = digital_backstepping(ENV)
    keys = jax.random.split(jax.random.key(0), 2)
    ro = jax.jit(rollout_batch, static_argnums=(0, 1))(ENV, pol, None, keys, lams, u0s)
    sim = jax.jit(simulate_batch, static_argnames=("cfg", "controller"))
    tr, _, _ = sim(lams, u0s[:, None], cfg=CFG.sim, controller=pol.controller)
    return ro, jax.tree.map(lambda a: a[:, 0], tr), (lams, u0s, keys, pol)


def test_digital_backstepping_policy_equals_the_simulator(digital_runs):
    ro, tr, _ = digital_runs
    N = CFG.n_steps
    assert ro.U.shape == (2, N) and ro.obs.shape == (2, N + 1, CFG.obs_size)
    sl = CFG.obs_slices()
    scale = float(jnp.abs(tr.U).max())
    assert scale > 0.1  # the controller acts
    np.testing.assert_allclose(ro.U, tr.U[:, :N], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(ro.obs[..., 0], tr.p, rtol=0,
                               atol=1e-10 * float(jnp.abs(tr.p).max()))
    # the history is the past p, the label the simulator's on-policy U_obs, the time t / T
    np.testing.assert_array_equal(ro.obs[:, 1:, 1], ro.obs[:, :-1, 0])
    np.testing.assert_allclose(ro.obs[..., sl["U_bs"].start], tr.U_obs, atol=1e-10 * scale)
    np.testing.assert_allclose(ro.obs[0, :, sl["t"].start], np.arange(N + 1) / N, atol=1e-12)
    np.testing.assert_allclose(ro.info["l2err"], tr.l2err[:, 1:], rtol=1e-10, atol=1e-14)
    assert ro.done[:, -1].all() and not ro.done[:, :-1].any()
    assert bool(ro.info["truncated"][:, -1].all()) and not bool(ro.info["terminated"].any())


def test_reward_telescopes_to_the_decrease_of_the_norm(digital_runs):
    ro, tr, _ = digital_runs
    n0 = tr.l2[:, 0]  # U_{-1} = 0 and U_0 = 0 (the observer starts at zero)
    np.testing.assert_allclose(ro.reward.sum(1), 1.0 - ro.info["l2"][:, -1] / n0, rtol=1e-12)


def test_batched_step_is_the_single_step_and_jit_is_eager(digital_runs):
    ro = digital_runs[0]
    states = ro.final  # a batch of two mid-run states (their episodes have ended: no matter)
    U = jnp.array([0.3, -1.2])
    b = jax.jit(ENV.step_batch)(states, U)
    step1 = jax.jit(ENV.step)
    for i in range(2):
        one = jax.tree.map(lambda a, i=i: a[i], states)
        for got in (step1(one, U[i]), ENV.step(one, U[i])):
            jax.tree.map(lambda g, w, i=i: np.testing.assert_allclose(g, w[i], rtol=1e-13,
                                                                       atol=1e-15), got, b)


@pytest.mark.slow  # four more compiled programs (~10 s of CPU)
def test_python_loop_equals_scan(digital_runs):
    ro, _, (lams, u0s, keys, pol) = digital_runs
    lo = rollout_loop(ENV, pol, None, keys, lams, u0s)
    np.testing.assert_allclose(lo.U, ro.U, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lo.obs, ro.obs, rtol=0, atol=1e-12)


@pytest.mark.slow  # two more compiled closed loops
def test_the_independent_plant_is_the_simulators_too():
    env = Environment(dataclasses.replace(CFG, plant="fd", n_fd=61))
    lams, u0s = _cases(env)
    pol = digital_backstepping(env)
    keys = jax.random.split(jax.random.key(0), 2)
    ro = jax.jit(rollout_batch, static_argnums=(0, 1))(env, pol, None, keys, lams, u0s)
    sim = jax.jit(simulate_batch, static_argnames=("cfg", "controller"))
    tr, _, _ = sim(lams, u0s[:, None], cfg=env.config.sim, controller=pol.controller)
    N = env.config.n_steps
    scale = float(jnp.abs(tr.U).max())
    np.testing.assert_allclose(ro.U, tr.U[:, 0, :N], rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(ro.obs[..., 0], tr.p[:, 0], rtol=0, atol=1e-10 * scale)
    # (the norms are not compared: the env's are at t_k^- with the held U, the simulator's at
    # t_k^+ with the new one, and the FD plant's interpolated uhat - u sees the boundary value)
    ref, _, _ = sim(lams, u0s[:, None], cfg=CFG.sim, controller=pol.controller)
    assert float(jnp.abs(tr.U - ref.U).max()) > 1e-6 * scale  # it is another plant


def test_reset_draws_from_the_families_reproducibly():
    cfg = dataclasses.replace(CFG, nu_min=6.0, nu_max=6.0, ic_norm_min=0.8, ic_norm_max=0.8)
    env = Environment(cfg)
    k = jax.random.key(3)
    lam = env.sample_lam(k)
    np.testing.assert_allclose(lam, chebyshev_lam(6.0, env.x), atol=1e-12)
    u0 = env.sample_u0(k)
    assert abs(float(jnp.sqrt(jnp.trapezoid(u0**2, env.x))) - 0.8) < 1e-3
    np.testing.assert_array_equal(env.sample_u0(k), u0)
    assert u0[0] == 0 and abs(float(u0[-1])) < 1e-12


@pytest.mark.slow  # two compiled closed loops with a network: ~15 s of CPU
@pytest.mark.parametrize("name, period", [("paper-05ms-lti-floor-finetuned", 5e-4),
                                          ("paper-mod", 2e-3)])
def test_pretrained_network_policy_equals_the_simulator(name, period):
    env = Environment(EnvConfig(T=20 * period, dt=period))
    pol, params = model_policy(name, env)
    lams, u0s = _cases(env)
    keys = jax.random.split(jax.random.key(1), 2)
    ro = jax.jit(rollout_batch, static_argnums=(0, 1))(env, pol, params, keys, lams, u0s)
    sim = jax.jit(simulate_batch, static_argnames=("cfg", "controller"))
    tr, _, _ = sim(lams, u0s[:, None], cfg=env.config.sim, controller=pol.controller,
                   params=params)
    N = env.config.n_steps
    scale = float(jnp.abs(tr.U).max())
    assert scale > 0.1
    other = Environment(EnvConfig(T=0.02, dt=1e-3 if period != 1e-3 else 5e-4))
    with pytest.raises(UserError, match=f"{period * 1e3:g} ms controller"):
        model_policy(name, other)
    # the network steps in float32 in both: equal to float32 rounding
    np.testing.assert_allclose(ro.U, tr.U[:, 0, :N], rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(ro.obs[..., 0], tr.p[:, 0], rtol=0,
                               atol=1e-6 * float(jnp.abs(tr.p).max()))


def test_a_folded_law_is_refused():
    with pytest.raises(UserError, match="only sampled controllers"):
        ControllerPolicy(BACKSTEPPING)


@pytest.mark.parametrize("fields, match", [
    ({"dt": 3e-3, "T": 0.01}, "whole number of sample periods"),
    ({"dt": -1e-3}, "sample period must be positive"),
    ({"n_cheb": 8}, "n_cheb must be an integer in"),
    ({"nu_min": 9.0, "nu_max": 4.0}, "nu_min=9.0 exceeds"),
    ({"history": -1}, "history must be >= 0"),
    ({"history": 1.5}, "history must be an integer"),
    ({"u_max": 0.0}, "u_max must be positive"),
    ({"effort_weight": float("nan")}, "effort_weight must be a finite number"),
    ({"observe_lam": 1}, "observe_lam must be true or false"),
    ({"plant": "spectral"}, "plant must be one of chebyshev, fd"),
    ({"ic_norm_min": 2.0}, "ic_norm_min <= ic_norm_max"),
])
def test_bad_config_is_a_one_line_user_error(fields, match):
    with pytest.raises(UserError, match=match) as e:
        EnvConfig(**fields)
    assert "\n" not in str(e.value)


def test_reset_with_the_wrong_grid_is_a_user_error():
    with pytest.raises(UserError, match="nx=101 grid"):
        ENV.reset(jax.random.key(0), jnp.zeros(50), jnp.zeros(101))
