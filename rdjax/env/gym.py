"""gymnasium adapters of ``rdjax.env.Environment``: a single ``gymnasium.Env`` and a
``gymnasium.vector.VectorEnv`` (needs the ``gym`` extra: ``pip install 'rdjax[gym]'``).

    import rdjax.env.gym  # registers the ids below
    env = gymnasium.make("rdjax/ReactionDiffusion-v0", dt=5e-4)
    envs = gymnasium.make_vec("rdjax/ReactionDiffusion-v0", num_envs=1024,
                              vectorization_mode="vector_entry_point")

Both take an ``EnvConfig`` and/or its fields as keywords.  Observations are float64 Boxes
(``EnvConfig`` says what they hold), the action a Box of shape (1,) in [-u_max, u_max]
(the boundary value held over one period).  ``reset(seed=..., options=...)``: options may
give "lam" and/or "u0" on the nx grid (the vector env: one per env or one for all), or
"nu" for lam = amplitude cos(nu arccos x); the rest is drawn from the config's families
with the env's seeded generator.  ``step`` returns (obs, reward, terminated, truncated,
info) with info "U" (applied), "t", "l2" = ||u||, "l2hat", "l2err", "U_bs" (the
backstepping law on the observer state: an imitation label).  The vector env resets an
episode on the step after it ends (gymnasium's next-step autoreset: that step's action is
ignored, its reward is 0 and its info is the new episode's start) and accepts
options["reset_mask"].  The state stays on the JAX device (``.state``, replaced, and its
buffers donated, at every step); each step is one jitted call and one transfer of a packed
array.
"""

from __future__ import annotations

import dataclasses

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from rdjax.env.config import EnvConfig
from rdjax.env.core import Environment
from rdjax.errors import UserError
from rdjax.numerics.families import chebyshev_lam

ENV_ID = "rdjax/ReactionDiffusion-v0"
INFO_KEYS = ("U", "t", "l2", "l2hat", "l2err", "U_bs")
F64 = jnp.float64


def _config(config: EnvConfig | None, fields: dict) -> EnvConfig:
    base = EnvConfig() if config is None else config
    if not isinstance(base, EnvConfig):
        raise UserError(f"config must be an EnvConfig, got {type(base).__name__}")
    unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(EnvConfig)})
    if unknown:
        raise UserError(f"unknown environment setting(s) {unknown}; see rdjax.env.EnvConfig")
    return dataclasses.replace(base, **fields) if fields else base


def _check_render(render_mode):
    if render_mode is not None:
        raise UserError(f"render_mode {render_mode!r} is not supported (only None)")


def _spaces(cfg: EnvConfig):
    obs = spaces.Box(-np.inf, np.inf, (cfg.obs_size,), np.float64)
    act = spaces.Box(-cfg.u_max, cfg.u_max, (1,), np.float64)
    return obs, act


def _packed_step(env: Environment):
    """step -> (state, [obs, reward, terminated, truncated, *INFO_KEYS]) in one array."""

    def f(state, U):
        s, obs, r, _, info = env.step(state, U)
        extra = [r, info["terminated"], info["truncated"], *(info[k] for k in INFO_KEYS)]
        return s, jnp.concatenate([obs, jnp.stack([jnp.asarray(e, F64) for e in extra])])

    return f


def _unpack(packed: np.ndarray, d: int):
    obs = packed[..., :d]
    r, term, trunc = packed[..., d], packed[..., d + 1] > 0.5, packed[..., d + 2] > 0.5
    info = {k: packed[..., d + 3 + i] for i, k in enumerate(INFO_KEYS)}
    return obs, r, term, trunc, info


def _key(rng: np.random.Generator):
    return jax.random.key(int(rng.integers(0, 2**63 - 1)))


def _profile(cfg: EnvConfig, a, what: str, batch: int | None):
    """A lam or u0 option as float64 (nx,) or, for a vector env, (batch, nx)."""
    a = np.asarray(a, np.float64)
    if batch is not None and a.shape == (cfg.nx,):
        a = np.broadcast_to(a, (batch, cfg.nx))
    want = (cfg.nx,) if batch is None else (batch, cfg.nx)
    if a.shape != want or not np.all(np.isfinite(a)):
        raise UserError(f"reset option {what!r} must be finite values of shape {want}, got "
                        f"shape {a.shape}")
    return jnp.asarray(a)


def _lam_u0(cfg: EnvConfig, x, options: dict | None, batch: int | None):
    opts = dict(options or {})
    opts.pop("reset_mask", None)
    unknown = sorted(set(opts) - {"lam", "u0", "nu"})
    if unknown:
        raise UserError(f"unknown reset option(s) {unknown}; use lam, u0 or nu")
    if "lam" in opts and "nu" in opts:
        raise UserError("reset options: give lam or nu, not both")
    lam = opts.get("lam")
    if "nu" in opts:
        nu = np.asarray(opts["nu"], np.float64)
        if batch is not None and nu.ndim == 0:
            nu = np.full((batch,), float(nu))
        if nu.shape != (() if batch is None else (batch,)) or not np.all(np.isfinite(nu)):
            raise UserError(f"reset option 'nu' must be finite, one per env, got {nu!r}")
        lam = np.asarray(chebyshev_lam(nu, x, cfg.amplitude))
    lam = None if lam is None else _profile(cfg, lam, "lam", batch)
    u0 = opts.get("u0")
    u0 = None if u0 is None else _profile(cfg, u0, "u0", batch)
    return lam, u0


class ReactionDiffusionEnv(gymnasium.Env):
    """One plant u_t = u_xx + lam u, u(0) = 0, u(1) = U, observed through p = u_x(0)."""

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None, *, render_mode=None, **fields):
        _check_render(render_mode)
        self.config = _config(config, fields)
        self.env = Environment(self.config)
        self.observation_space, self.action_space = _spaces(self.config)
        self.render_mode = None
        self._draw = jax.jit(self.env.draw)
        self._reset_fn = jax.jit(self.env.reset)  # always given lam and u0: one program
        self._step_fn = jax.jit(_packed_step(self.env), donate_argnums=0)
        self.state = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        lam, u0 = _lam_u0(self.config, self.env.x, options, None)
        key = _key(self.np_random)
        lam_d, u0_d = self._draw(key)
        lam, u0 = lam_d if lam is None else lam, u0_d if u0 is None else u0
        self.state, obs = self._reset_fn(key, lam, u0)
        return np.asarray(obs), {}

    def step(self, action):
        if self.state is None:
            raise UserError("call reset() before step()")
        U = np.asarray(action, np.float64).reshape(-1)
        if U.shape != (1,):
            raise UserError(f"the action is one boundary value U (shape (1,)), got {U.shape}")
        self.state, packed = self._step_fn(self.state, U[0])
        obs, r, term, trunc, info = _unpack(np.asarray(packed), self.config.obs_size)
        return obs, float(r), bool(term), bool(trunc), {k: float(v) for k, v in info.items()}


class ReactionDiffusionVectorEnv(VectorEnv):
    """``num_envs`` independent plants stepped together in one jitted call."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, config: EnvConfig | None = None, *, render_mode=None,
                 **fields):
        _check_render(render_mode)
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise UserError(f"num_envs must be a positive integer, got {num_envs!r}")
        self.num_envs = num_envs
        self.config = _config(config, fields)
        self.env = Environment(self.config)
        self.single_observation_space, self.single_action_space = _spaces(self.config)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self._draw = jax.jit(jax.vmap(self.env.draw))
        self._reset_batch = jax.jit(self.env.reset_batch)  # always given lams, u0s: one program
        # the state is donated: its propagators pass through unchanged, and would otherwise
        # be copied at every step (31 MB for 1,024 plants)
        self._step_fn = jax.jit(jax.vmap(_packed_step(self.env)), donate_argnums=0)
        self._scatter = jax.jit(
            lambda st, idx, new: jax.tree.map(lambda a, b: a.at[idx].set(b), st, new),
            donate_argnums=0)
        # (obs, [*INFO_KEYS]) of a batch of states: what a restarted env reports
        self._observe = jax.jit(jax.vmap(lambda st: (
            self.env.observe(st),
            jnp.stack([jnp.asarray(v, F64) for v in
                       (self.env.summary(st)[k] for k in INFO_KEYS)]))))
        self.state = None
        self._autoreset = np.zeros(num_envs, bool)

    def _keys(self, n: int):
        return jax.random.split(_key(self.np_random), n)

    def _reset_fn(self, keys, lams=None, u0s=None):
        lam_d, u0_d = self._draw(keys)
        return self._reset_batch(keys, lam_d if lams is None else lams,
                                 u0_d if u0s is None else u0s)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        n = self.num_envs
        lam, u0 = _lam_u0(self.config, self.env.x, options, n)
        mask = (options or {}).get("reset_mask")
        new, obs = self._reset_fn(self._keys(n), lam, u0)
        if mask is not None and self.state is not None:
            mask = np.asarray(mask, bool)
            if mask.shape != (n,):
                raise UserError(f"reset_mask must have shape ({n},), got {mask.shape}")
            idx = jnp.asarray(np.nonzero(mask)[0])
            self.state = self._scatter(self.state, idx, jax.tree.map(lambda a: a[idx], new))
            self._autoreset[mask] = False
            return np.asarray(self._observe(self.state)[0]), {}
        self.state = new
        self._autoreset[:] = False
        return np.asarray(obs), {}

    def step(self, actions):
        if self.state is None:
            raise UserError("call reset() before step()")
        n = self.num_envs
        U = np.asarray(actions, np.float64).reshape(-1)
        if U.shape != (n,):
            raise UserError(f"the actions are one boundary value per env (shape ({n}, 1)), got "
                            f"{np.shape(actions)}")
        self.state, packed = self._step_fn(self.state, jnp.asarray(U))
        obs, r, term, trunc, info = _unpack(np.array(packed), self.config.obs_size)
        done = self._autoreset
        if done.any():  # next-step autoreset: these envs start anew, their action ignored
            obs, r, term, trunc = self._restart(done, obs, r, term, trunc, info)
        self._autoreset = term | trunc
        return obs, r, term, trunc, info

    def _restart(self, done, obs, r, term, trunc, info):
        idx = np.nonzero(done)[0]
        nb = min(self.num_envs, 1 << int(len(idx) - 1).bit_length())  # few distinct shapes
        keys = self._keys(len(idx))
        pad = nb - len(idx)  # padded with copies of the first, which write the same values
        idx_p = np.concatenate([idx, np.full(pad, idx[0])])
        keys = jnp.concatenate([keys, jnp.broadcast_to(keys[:1], (pad,) + keys.shape[1:])])
        new, new_obs = self._reset_fn(keys, None, None)
        self.state = self._scatter(self.state, jnp.asarray(idx_p), new)
        obs[idx] = np.asarray(new_obs)[: len(idx)]
        r[idx], term[idx], trunc[idx] = 0.0, False, False
        new_info = np.asarray(self._observe(new)[1])[: len(idx)]
        for i, k in enumerate(INFO_KEYS):
            info[k][idx] = new_info[:, i]
        return obs, r, term, trunc


def register() -> None:
    """Register ``rdjax/ReactionDiffusion-v0`` with gymnasium (idempotent; done on import)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="rdjax.env.gym:ReactionDiffusionEnv",
                           vector_entry_point="rdjax.env.gym:ReactionDiffusionVectorEnv")


register()
