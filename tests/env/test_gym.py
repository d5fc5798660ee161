"""rdjax.env.gym: gymnasium's env checker on the single env, the vector env with 1,024
episodes, autoreset and options."""

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

import rdjax  # noqa: E402, F401
from rdjax.env.gym import ENV_ID, ReactionDiffusionEnv, ReactionDiffusionVectorEnv  # noqa: E402
from rdjax.errors import UserError  # noqa: E402
from rdjax.numerics import chebyshev_lam  # noqa: E402


def test_gymnasium_env_checker_passes():
    env = ReactionDiffusionEnv(nx=21, n_cheb=16, ic_modes=3, T=0.005, history=1,
                               observe_backstepping=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the advice on unbounded and unnormalised Boxes
        check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0, options={"nu": 6.0})
    assert obs.shape == (3,) and obs.dtype == np.float64 and info == {}
    for k in range(5):
        obs, r, term, trunc, info = env.step(np.array([0.0]))
        assert not term and trunc == (k == 4) and info["t"] == pytest.approx((k + 1) * 1e-3)
    with pytest.raises(UserError, match="unknown reset option"):
        env.reset(options={"mu": 1.0})


def test_make_and_make_vec_with_the_registered_id():
    env = gymnasium.make(ENV_ID, T=0.005, dt=5e-4)  # nothing compiles before reset
    assert env.unwrapped.config.n_steps == 10
    with pytest.raises(UserError, match="unknown environment setting"):
        ReactionDiffusionEnv(Dt=1.0)
    envs = gymnasium.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point",
                              T=0.005)
    assert envs.observation_space.shape == (3, 1) and envs.action_space.shape == (3, 1)


SMALL = dict(nx=21, n_cheb=16, ic_modes=3, T=0.003)  # a coarse plant: cheap resets


@pytest.fixture(scope="module")
def envs():
    return ReactionDiffusionVectorEnv(1024, **SMALL)


def test_vector_env_runs_1024_episodes_with_next_step_autoreset(envs):
    n = 1024
    obs, _ = envs.reset(seed=7)
    assert obs.shape == (n, 1) and np.isfinite(obs).all()
    first = obs.copy()
    for k in range(3):
        obs, r, term, trunc, info = envs.step(-0.1 * obs)  # a proportional law, numpy side
        assert r.shape == (n,) and np.isfinite(r).all() and not term.any()
        assert trunc.all() == (k == 2)
        np.testing.assert_allclose(info["t"], (k + 1) * 1e-3)
    obs, r, term, trunc, info = envs.step(np.zeros((n, 1)))  # the autoreset step
    assert (r == 0).all() and not (term | trunc).any() and (info["t"] == 0).all()
    assert not np.allclose(obs, first)  # new episodes, new draws
    obs, r, term, trunc, info = envs.step(np.zeros((n, 1)))
    np.testing.assert_allclose(info["t"], 1e-3)
    np.testing.assert_array_equal(envs.reset(seed=7)[0], first)  # the seed fixes the draws


def test_vector_reset_options_and_mask(envs):
    x = envs.env.x
    lam = np.asarray(chebyshev_lam(7.0, x))
    u0 = np.sin(np.pi * x)
    obs0, _ = envs.reset(seed=0, options={"lam": lam, "u0": u0})
    assert np.allclose(obs0, obs0[0])  # the same plant in every env
    envs.step(np.ones((1024, 1)))
    stepped = envs.step(np.ones((1024, 1)))[0]
    mask = np.zeros(1024, bool)
    mask[0] = True
    obs, _ = envs.reset(options={"lam": lam, "u0": u0, "reset_mask": mask})
    np.testing.assert_allclose(obs[0], obs0[0], rtol=1e-14)  # only the first starts anew
    np.testing.assert_array_equal(obs[1:], stepped[1:])
    with pytest.raises(UserError, match="one boundary value per env"):
        envs.step(np.zeros((2, 1)))
