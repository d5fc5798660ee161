"""The plant as an environment for reinforcement learning and other outside loops.

    from rdjax.env import EnvConfig, Environment, digital_backstepping, rollout
    env = Environment(EnvConfig(dt=1e-3, T=2.0))
    state, obs = env.reset(jax.random.key(0))             # lam, u0 from the families
    state, obs, reward, done, info = env.step(state, 0.0)  # U held over one period

Functional and jittable (``rdjax.env.core``), on the simulator's exact propagator; rdjax's
sampled controllers run as policies (``rdjax.env.policy``); ``rdjax.env.gym`` wraps it as a
``gymnasium.Env`` and a ``gymnasium.vector.VectorEnv`` (needs the ``gym`` extra:
``pip install 'rdjax[gym]'``).  Docs: docs/env.md.
"""

from rdjax.env.config import EnvConfig
from rdjax.env.core import Environment, EnvState
from rdjax.env.policy import (
    ControllerPolicy,
    Rollout,
    digital_backstepping,
    model_policy,
    rollout,
    rollout_batch,
    rollout_loop,
)

__all__ = ["ControllerPolicy", "EnvConfig", "EnvState", "Environment", "Rollout",
           "digital_backstepping", "model_policy", "rollout", "rollout_batch", "rollout_loop"]
