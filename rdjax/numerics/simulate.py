"""Closed-loop simulation of u_t = u_xx + lam(x) u, u(0)=0, u(1)=U(t), p = u_x(0).

Space: Chebyshev-Gauss-Lobatto collocation with ``n_cheb`` intervals on [0,1] (spectral
second derivative, spectral p = u_x(0), Clenshaw-Curtis weights for the L2 norms and the
control integral).  The state is z = [u, uhat] at the interior nodes; the boundary value
u(1) = uhat(1) = U is eliminated.

Time: for a fixed lam the plant, the observer and every linear continuous-time feedback law
are linear and time invariant, and so is the plant under an input held over a sample period.
The stepper therefore propagates *exactly* over one sample period dt_s,

    z_{k+1} = Phi z_k + Gamma v_k,     [Phi Gamma; 0 1] = expm([A_cl B; 0 0] dt_s),

where A_cl folds in the controller's continuous law (none, U = K u, or U = K uhat) and v_k is
the controller's sampled output, held over [t_k, t_{k+1}) (zero-order hold).  There is no
time-step error and no stability limit: the only discretisation is in space.

Controllers share one protocol (see ``Controller``): a static ``feedback`` (which continuous
law is folded into the propagator) plus ``init(params, lam) -> state`` and
``step(params, state, p_k) -> (state, v_k)`` for the sampled part.  The scan never branches
on which controller it runs; a neural controller implements ``step`` with its network and is
differentiated through the whole scan like any other JAX function.

The observer (uhat(.,0) = 0, injection g1 (p - uhat_x(0))) runs for every controller, driven
by the applied U, so ||uhat - u|| is meaningful even where the control law ignores it.

The plant: ``SimConfig.plant`` = "chebyshev" (the observer's own collocation) or "fd" (an
independent discretisation: second-order finite differences on ``n_fd`` uniform nodes, see
``rdjax.numerics.propagator``); only the plant that makes p from U changes.  Mismatch, for the
robustness study: ``lam_plant`` (the plant's lam, the controller told ``lam``), ``p_bias`` (a
constant added to every p that is read: the controller's and the observer's) and
``SimConfig.input_delay`` (the plant receives the sampled input that many output samples late,
a whole number of control periods; zero before the first arrives).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.numerics.grid import Grid
from rdjax.numerics.kernels import DEFAULT_KERNEL, KernelConfig, gains
from rdjax.numerics.propagator import (
    PLANTS,
    Feedback,
    build_propagator,
    operators,
    plant_operators,
)


@dataclass(frozen=True)
class SimConfig:
    """Static simulator settings.  ``nx`` is the equispaced grid on which lam and u0 are
    given and fields are returned; ``n_cheb`` the collocation resolution."""

    nx: int = 101
    n_cheb: int = 32
    T: float = 2.0
    dt_sample: float = 1e-3
    kernel: KernelConfig = field(default_factory=lambda: DEFAULT_KERNEL)
    interp_order: int = 7
    control_every: int = 1  # the sampled controller steps every this many output samples
    plant: str = "chebyshev"  # the plant's discretisation: "chebyshev" | "fd" (PLANTS)
    n_fd: int = 201  # nodes of the "fd" plant's uniform grid (both ends included)
    input_delay: int = 0  # output samples the plant's input lags the sampled law's output

    def __post_init__(self):
        if not (isinstance(self.nx, int) and self.nx >= 5):
            raise ValueError(f"nx must be an integer >= 5, got {self.nx!r}")
        if not (isinstance(self.n_cheb, int) and 16 <= self.n_cheb <= 160):
            raise ValueError(
                f"n_cheb must be an integer in [16, 160] (fewer nodes do not resolve "
                f"|lam| <= 50 stably), got {self.n_cheb!r}"
            )
        if not (math.isfinite(self.T) and self.T > 0):
            raise ValueError(f"horizon T must be a positive number, got {self.T!r}")
        if not (math.isfinite(self.dt_sample) and self.dt_sample > 0):
            raise ValueError(f"sample period must be positive, got {self.dt_sample!r}")
        if self.dt_sample > self.T:
            raise ValueError(f"sample period {self.dt_sample} exceeds the horizon T={self.T}")
        ratio = self.T / self.dt_sample
        if abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            raise ValueError(
                f"horizon T={self.T} must be a whole number of sample periods dt={self.dt_sample}"
            )
        if not (isinstance(self.control_every, int) and self.control_every >= 1):
            raise ValueError(f"control_every must be an integer >= 1, got {self.control_every!r}")
        if self.n_samples % self.control_every:
            raise ValueError(
                f"the horizon ({self.n_samples} samples) must be a whole number of control "
                f"periods ({self.control_every} samples)"
            )
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        if isinstance(self.n_fd, bool) or not (isinstance(self.n_fd, int) and self.n_fd >= 5):
            raise ValueError(f"n_fd must be an integer >= 5, got {self.n_fd!r}")
        d = self.input_delay
        if isinstance(d, bool) or not (isinstance(d, int) and d >= 0):
            raise ValueError(f"input_delay must be an integer >= 0 (samples), got {d!r}")
        if d % self.control_every:
            raise ValueError(f"input_delay ({d} samples) must be a whole number of control "
                             f"periods ({self.control_every} samples)")

    @property
    def n_samples(self) -> int:
        """Number of sample intervals; outputs are at t_k = k dt_s, k = 0..n_samples."""
        return int(round(self.T / self.dt_sample))

    @property
    def dt_control(self) -> float:
        return self.dt_sample * self.control_every

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n_samples + 1) * self.dt_sample

    @property
    def x(self) -> np.ndarray:
        return Grid(self.nx).x


class Controller(Protocol):
    """What the closed-loop scan needs of a controller."""

    feedback: Feedback

    def init(self, params: Any, lam: jax.Array) -> Any: ...

    def step(self, params: Any, state: Any, p: jax.Array) -> tuple[Any, jax.Array]: ...


@dataclass(frozen=True)
class _Linear:
    """Continuous linear law only (the sampled part outputs 0)."""

    feedback: Feedback

    def init(self, params, lam):
        return ()

    def step(self, params, state, p):
        return state, jnp.zeros((), p.dtype)


OPEN_LOOP = _Linear(Feedback.NONE)


STATE_FEEDBACK = _Linear(Feedback.STATE)


BACKSTEPPING = _Linear(Feedback.OBSERVER)


SAMPLED_BACKSTEPPING = _Linear(Feedback.OBSERVER_SAMPLED)


BUILTIN_CONTROLLERS = {
    "open-loop": OPEN_LOOP,
    "state-feedback": STATE_FEEDBACK,
    "backstepping": BACKSTEPPING,
    "sampled-backstepping": SAMPLED_BACKSTEPPING,
}


class Trajectory(NamedTuple):
    """Closed-loop outputs at the sample times t_k = k dt_s (k = 0..n_samples)."""

    t: jax.Array  # (n+1,)
    U: jax.Array  # (n+1,) control applied over [t_k, t_{k+1})
    p: jax.Array  # (n+1,) u_x(0, t_k)
    l2: jax.Array  # (n+1,) ||u(., t_k)||
    l2hat: jax.Array  # (n+1,) ||uhat(., t_k)||
    l2err: jax.Array  # (n+1,) ||uhat - u||
    uT: jax.Array  # (nx,) u(x, T) on the equispaced grid
    u_xt: jax.Array | None = None  # (n+1, nx) with save_fields
    uhat_xt: jax.Array | None = None
    # (n+1,) the backstepping law on the current observer state, int k1 uhat(., t_k) with
    # uhat(1) = the value it would set: what backstepping would apply now.  Equal to U under
    # backstepping; under any other controller the on-policy expert label (rdjax.learn.finetune)
    U_obs: jax.Array | None = None


def _l2(w_int, w_N, v_int, v_N):
    return jnp.sqrt(jnp.maximum(jnp.sum(w_int * v_int**2) + w_N * v_N**2, 0.0))


def simulate_with_gains(
    lam: jax.Array,
    k1: jax.Array,
    g1: jax.Array,
    u0: jax.Array,
    *,
    cfg: SimConfig,
    controller: Controller,
    params: Any = None,
    save_fields: bool = False,
    remat: bool = False,
    lam_plant: jax.Array | None = None,
    p_bias: jax.Array | None = None,
) -> Trajectory:
    """Closed loop from u(.,0) = u0 (equispaced grid, u0[0] = u0[-1] = 0), uhat(.,0) = 0.

    ``remat=True`` rematerialises each control period in the backward pass (jax.checkpoint):
    reverse-mode memory then grows with the number of control periods only.

    Mismatch: the plant has ``lam_plant`` (default lam; the controller and its gains are told
    lam); ``p_bias`` (a scalar) is added to every p read, by the controller and the observer
    (Trajectory.p is the plant's own); ``cfg.input_delay`` delays the sampled law's output
    (a law with a continuous part, Feedback.STATE or OBSERVER, cannot be delayed: ValueError).
    """
    o = operators(cfg)
    po = plant_operators(cfg)
    m = cfg.n_cheb - 1
    mp = po.L_int.shape[0]
    dtype = lam.dtype
    f = lambda a: jnp.asarray(a, dtype)
    n_delay = cfg.input_delay // cfg.control_every
    if n_delay and controller.feedback in (Feedback.STATE, Feedback.OBSERVER):
        raise ValueError(f"an input delay applies to a sampled law; {controller.feedback.value} "
                         f"has a continuous part (run it sampled: Feedback.OBSERVER_SAMPLED)")
    prop = build_propagator(lam, k1, g1, cfg=cfg, feedback=controller.feedback,
                            lam_plant=lam_plant, bias=p_bias is not None)
    u0_c = f(po.from_grid) @ u0
    z0 = jnp.concatenate([u0_c[1:-1], jnp.zeros((m,), dtype)])
    cstate0 = controller.init(params, lam)
    cp_int = f(po.c_int)
    cp_N = po.c_N
    outputs, full = output_fns(o, po, prop, m, mp, dtype, save_fields)
    bias = None if p_bias is None else jnp.asarray(p_bias, dtype)

    def advance(z, v):
        z = prop.Phi @ z + prop.Gamma * v
        return z if bias is None else z + prop.Gamma_b * bias

    def substep(v, z):
        # one output sample with the sampled input v held; U is continuous within the hold
        U = prop.Kc @ z + prop.Kv * v
        p = cp_int @ z[:mp] + cp_N * U
        return outputs(z, U, p), advance(z, v)

    def control_step(carry, _):
        z, cstate, v_prev, buf = carry
        Ucont = prop.Kc @ z
        # measurement at the control instant, boundary value held from the previous period
        p = cp_int @ z[:mp] + cp_N * (Ucont + prop.Kv * v_prev)
        cstate, v = controller.step(params, cstate, p if bias is None else p + bias)
        v = prop.Ks @ z + jnp.asarray(v, dtype)
        if n_delay:  # the plant gets the value of n_delay control periods ago
            v, buf = buf[0], jnp.concatenate([buf[1:], v[None]])
        out0, z = substep(v, z)
        out0["p"] = p
        if every > 1:
            z, rest = jax.lax.scan(lambda zz, _: substep(v, zz)[::-1], z, None, length=every - 1)
            outs = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), out0, rest)
        else:
            outs = jax.tree.map(lambda a: a[None], out0)
        return (z, cstate, v, buf), outs

    every = cfg.control_every
    n_ctrl = cfg.n_samples // every
    buf0 = jnp.zeros((n_delay,), dtype) if n_delay else ()
    carry0 = (z0, cstate0, jnp.zeros((), dtype), buf0)
    body = jax.checkpoint(control_step) if remat else control_step
    carry, outs = jax.lax.scan(body, carry0, None, length=n_ctrl)
    # the final sample t = T: measure and let the controller act once more
    _, last = control_step(carry, None)
    last = jax.tree.map(lambda a: a[:1], last)
    outs = jax.tree.map(
        lambda a, b: jnp.concatenate([a.reshape((-1,) + a.shape[2:]), b]), outs, last
    )
    zT = carry[0]
    return Trajectory(t=f(cfg.t), uT=full(zT[:mp], outs["U"][-1]), u_xt=outs.get("u_xt"),
                      uhat_xt=outs.get("uhat_xt"),
                      **{k: outs[k] for k in ("U", "p", "l2", "l2hat", "l2err", "U_obs")})


def output_fns(o, po, prop, m: int, mp: int, dtype, save_fields: bool):
    """(outputs(z, U, p) -> dict of one sample's outputs, full(v_int, U) -> the plant's field
    on the equispaced grid) of the closed loop's state z = [u (plant, mp), uhat (m)]: the one
    definition of the per-sample outputs, shared by ``simulate`` and ``rdjax.env``."""
    f = lambda a: jnp.asarray(a, dtype)
    w_int, to_grid = f(o.w_int), f(o.to_grid)
    pw_int, p_to_grid = f(po.w_int), f(po.to_grid)
    zero1 = jnp.zeros((1,), dtype)

    def full(v_int, U):
        return p_to_grid @ jnp.concatenate([zero1, v_int, U[None]])

    def full_obs(v_int, U):
        return to_grid @ jnp.concatenate([zero1, v_int, U[None]])

    def outputs(z, U, p):
        u, uh = z[:mp], z[mp:]
        if po.obs_to_plant is None:  # one collocation for both
            err = _l2(w_int, o.w_N, uh - u, jnp.zeros((), dtype))
        else:  # uhat at the plant's nodes, the norm by the plant's quadrature
            uh_p = f(po.obs_to_plant) @ jnp.concatenate([zero1, uh, U[None]])
            err = _l2(pw_int, po.w_N, uh_p[1:-1] - u, jnp.zeros((), dtype))
        out = dict(
            U=U,
            p=p,
            l2=_l2(pw_int, po.w_N, u, U),
            l2hat=_l2(w_int, o.w_N, uh, U),
            l2err=err,
            U_obs=prop.Kobs @ z,
        )
        if save_fields:
            out["u_xt"] = full(u, U)
            out["uhat_xt"] = full_obs(uh, U)
        return out

    return outputs, full


def simulate(
    lam: jax.Array,
    u0: jax.Array,
    *,
    cfg: SimConfig = SimConfig(),
    controller: Controller = BACKSTEPPING,
    params: Any = None,
    save_fields: bool = False,
    lam_plant: jax.Array | None = None,
    p_bias: jax.Array | None = None,
) -> Trajectory:
    """Kernels + closed loop for one (lam, u0) pair on the equispaced grid of ``cfg``
    (``lam_plant``, ``p_bias``: mismatch, see ``simulate_with_gains``).

    Jit with ``jax.jit(simulate, static_argnames=("cfg", "controller", "save_fields"))`` and
    vmap over lam and u0 freely; a new lam does not recompile."""
    _check_shapes(lam, u0, cfg)
    k1, g1 = gains(lam, cfg.kernel)
    return simulate_with_gains(
        lam, k1, g1, u0, cfg=cfg, controller=controller, params=params, save_fields=save_fields,
        lam_plant=lam_plant, p_bias=p_bias,
    )


def _check_shapes(lam, u0, cfg):
    if lam.shape[-1] != cfg.nx or u0.shape[-1] != cfg.nx:
        raise ValueError(
            f"lam and u0 must be given on the nx={cfg.nx} grid, got {lam.shape} and {u0.shape}"
        )


def simulate_batch(
    lams: jax.Array,
    u0s: jax.Array,
    *,
    cfg: SimConfig = SimConfig(),
    controller: Controller = BACKSTEPPING,
    params: Any = None,
    save_fields: bool = False,
) -> tuple[Trajectory, jax.Array, jax.Array]:
    """lams (L, nx), u0s (L, M, nx): M initial conditions per lam.  Kernels and the
    propagator are computed once per lam.  Returns (trajectories with leading (L, M),
    k1 (L, nx), g1 (L, nx))."""
    k1, g1 = jax.vmap(gains, in_axes=(0, None))(lams, cfg.kernel)
    sim = lambda lam, k, g, u0: simulate_with_gains(
        lam, k, g, u0, cfg=cfg, controller=controller, params=params, save_fields=save_fields
    )
    inner = jax.vmap(sim, in_axes=(None, None, None, 0))
    traj = jax.vmap(inner, in_axes=(0, 0, 0, 0))(lams, k1, g1, u0s)
    return traj, k1, g1


simulate_jit = jax.jit(simulate, static_argnames=("cfg", "controller", "save_fields"))


simulate_batch_jit = jax.jit(simulate_batch, static_argnames=("cfg", "controller", "save_fields"))
