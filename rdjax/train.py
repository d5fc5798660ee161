"""Training of the DeepONet-LSTM and of the memoryless DeepONet (paper section IV.B).

One entry point, ``train_model(cfg, workdir=..., kind=..., loss=...)``; everything else here is a
pure building block it composes (normaliser, losses, schedule, sharded train step, checkpoints).

Units.  The networks see and produce *normalised* quantities, computed from the training split
only and stored with every checkpoint (``Normaliser``):

    lam~ = (S lam - mean_i) / std                  S: data grid -> sensors; per-sensor mean,
                                                   one global std (lam(1) = 50 for every nu)
    p~_j = p_j w_j / s_p,   U~_j = U_j w_j / s_U,  t_j = j dt,  dt = stride * dt_sample

p and U are scaled, never centred, so that a zero measurement history maps to zero.  The time
weight w_j (``time_weight``, ``TrainConfig.norm_floor``) is 1 for norm_floor = 1 (the paper's
plain normalisation); smaller floors undo the e^{-pi^2 t} decay of the training envelope down
to that fraction of its peak.  s_p and s_U are the training-set RMS of the weighted signals.

What makes the closed loop accurate (measured on the quick set, see the report of issue 4):
- the loop integrates any offset of the controller late in the horizon: a bias of 0.02 in U
  holds ||u|| near 0.1 for ever.  ``ModelConfig.zero_preserving`` removes it structurally
  (p = 0 gives U = 0 exactly, as for the linear operator); then plain normalisation works and
  ||u(T)|| reaches 1e-5..1e-3;
- the loop amplifies early errors: +5% on U over the first 50 ms alone costs E_U = 6% at
  nu = 6.5.  The early transient is what the loss must get right, hence ``prefix_frac`` /
  ``full_every`` (most steps on the first part of the horizon, a valid causal example from
  t = 0, and cheaper) and ``hold_mean`` targets (the best held value over each sample period);
- the controller holds U for dt: the period itself costs E_U (sampled backstepping at nu = 6.5:
  10.7% at 5 ms, 3.6% at 2 ms);
- ``excite_per_lam`` adds disturbed backstepping loops labelled exactly by the operator
  T[lam, p], teaching the response to p off the data set's trajectories.

Losses (paper eqs. for L_U, L_dU, L_amp), all in the normalised units above, averaged over the
sequences of a batch and the samples of each sequence:

    L_U   = mean_{i,k} (U~N_ik - U~_ik)^2
    L_dU  = mean_{i,k>=1} (U~N_ik - U~N_i,k-1)^2
    L_amp = mean_{i,k} U~N_ik^2
    L_mod = L_U + alpha L_dU + beta L_amp          (MSE model: alpha = beta = 0)

Checkpoints (orbax ``CheckpointManager``), in ``<model_dir>/checkpoints/``::

    latest/<step>/{params, opt_state, meta}        every epoch; resume point
    best/<step>/{params, opt_state, meta}          whenever the validation loss improves

``params`` and ``opt_state`` are StandardSave pytrees; ``meta`` is JSON with the model kind,
loss, epoch, step, losses, the resolved config and the normaliser.  Beside them:
``history.jsonl`` (one line per epoch) and ``config.json``.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from rdjax.config import Config, check_matches, from_dict, to_dict
from rdjax.errors import UserError
from rdjax.model import ModelKind, abstract_split, init_params, model_kind, sensor_matrix

F32 = jnp.float32
CHECKPOINT_FORMAT = "rdjax-checkpoint-1"


class LossKind(enum.Enum):
    MSE = "mse"
    MOD = "mod"


def loss_kind(name: str | LossKind) -> LossKind:
    if isinstance(name, LossKind):
        return name
    try:
        return LossKind(name)
    except ValueError:
        choices = [k.value for k in LossKind]
        raise UserError(f"unknown loss {name!r}; choose one of {choices}") from None


def loss_weights(cfg: Config, loss: LossKind) -> tuple[float, float]:
    """(alpha, beta) of L_mod; (0, 0) for the MSE model."""
    return (cfg.train.alpha, cfg.train.beta) if loss is LossKind.MOD else (0.0, 0.0)


# ----------------------------------------------------------------------------- normaliser


class Normaliser(NamedTuple):
    """Training-split statistics (float64 arrays); travels with the model as a pytree."""

    lam_mean: jax.Array  # (n_sensors,)
    lam_std: jax.Array  # ()
    p_scale: jax.Array  # ()
    U_scale: jax.Array  # ()
    log_w: jax.Array  # (n_w,) log of the time weight w_j; held at log_w[-1] for j >= n_w
    dt: jax.Array  # ()  sample period of the sequences (the controller's period)

    def lam(self, lam_grid):
        """lam on the data grid (..., nx) -> normalised lam at the sensors (..., n_s), float32."""
        lam_grid = jnp.asarray(lam_grid, jnp.float64)
        S = sensor_matrix(lam_grid.shape[-1], self.lam_mean.shape[-1])
        lam_s = lam_grid @ jnp.asarray(S.T)
        return ((lam_s - self.lam_mean) / self.lam_std).astype(F32)

    def weight(self, j):
        """w_j at sample index j (float64; index clamped to the stored horizon)."""
        j = jnp.clip(jnp.asarray(j), 0, self.log_w.shape[-1] - 1)
        return jnp.exp(self.log_w[j])

    def p(self, p, j):
        return (jnp.asarray(p, jnp.float64) * (self.weight(j) / self.p_scale)).astype(F32)

    def U(self, U, j):
        return (jnp.asarray(U, jnp.float64) * (self.weight(j) / self.U_scale)).astype(F32)

    def U_inv(self, Un, j):
        """Normalised U~ back to physical U (float64)."""
        return jnp.asarray(Un, jnp.float64) * (self.U_scale / self.weight(j))

    def to_json(self) -> dict:
        return {k: np.asarray(v, np.float64).tolist() for k, v in self._asdict().items()}

    @classmethod
    def from_json(cls, d: dict) -> Normaliser:
        try:
            vals = {k: jnp.asarray(np.asarray(d[k], np.float64)) for k in cls._fields}
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"normaliser record is incomplete or invalid: {e}") from None
        if not all(bool(jnp.all(jnp.isfinite(v))) for v in vals.values()):
            raise UserError("normaliser record contains non-finite values")
        return cls(**vals)


def time_weight(p, *, floor: float) -> np.ndarray:
    """log w_j = log(e_0 / max(e_j, floor * max e)), e_j = training RMS of p at sample j.

    floor = 1 gives w = 1 (the paper's plain scalar normalisation); smaller floors keep the
    decaying late part of the horizon at O(1) down to ``floor`` of the peak envelope."""
    if not (0 < floor <= 1):
        raise UserError(f"train.norm_floor must be in (0, 1], got {floor}")
    env = np.sqrt(np.mean(np.asarray(p, np.float64) ** 2, axis=0))
    env = np.maximum(env, floor * env.max())
    if floor >= 1:
        return np.zeros_like(env)
    return np.log(env[0]) - np.log(env)


def fit_normaliser(lam, p, U, *, n_sensors: int, dt: float, floor: float) -> Normaliser:
    """Statistics of the training split: lam (N, nx), p and U (N, T) sampled every dt."""
    lam = np.asarray(lam, np.float64)
    p = np.asarray(p, np.float64)
    U = np.asarray(U, np.float64)
    lam_s = lam @ sensor_matrix(lam.shape[-1], n_sensors).T
    mean = lam_s.mean(axis=0)
    std = float(np.sqrt(np.mean((lam_s - mean) ** 2)))
    log_w = time_weight(p, floor=floor)
    w = np.exp(log_w)
    p_scale = float(np.sqrt(np.mean((p * w) ** 2)))
    U_scale = float(np.sqrt(np.mean((U * w) ** 2)))
    for name, v in (("lam", std), ("p", p_scale), ("U", U_scale)):
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"cannot normalise: the training split's {name} scale is {v}")
    f = lambda v: jnp.asarray(v, jnp.float64)
    return Normaliser(f(mean), f(std), f(p_scale), f(U_scale), f(log_w), f(dt))


# ----------------------------------------------------------------------------- data


class Sequences(NamedTuple):
    """Sequences at the controller sample period, physical units (float64 numpy)."""

    lam: np.ndarray  # (N, nx) on the data grid
    p: np.ndarray  # (N, T)
    U: np.ndarray  # (N, T)


def write_model_config(model_dir, kind: ModelKind, loss: LossKind, cfg: Config) -> None:
    """A model directory's ``config.json`` (model kind, loss, resolved config), atomically."""
    from rdjax.io import atomic_write_json

    atomic_write_json(Path(model_dir) / "config.json",
                      {"model": kind.value, "loss": loss.value, "config": to_dict(cfg)})


def target_options(t) -> dict:
    """The ``subsample`` keywords that define a model's targets, from its TrainConfig: every
    caller that builds training sequences for a model passes these, so a new target option
    is threaded in one place."""
    return {"hold_mean": t.hold_mean, "lead": t.lead}


def subsample(lam, p, U, *, stride: int, hold_mean: bool = False, lead: float = 0.0) -> Sequences:
    """p_j = p(t_j) at t_j = j * stride * dt_sample.  Targets: U(t_j), or with ``hold_mean``
    the mean of U over the hold interval [t_j, t_{j+1}) (the best constant for a zero-order
    hold; U(T) at the last sample), or with ``lead`` > 0 (which takes precedence) U(t_j + lead
    * dt), linear between the data's samples and U(T) past the end.

    A held input lags the law it samples by half a period; ``lead=0.5`` targets the value
    half a period ahead, which a controller that reads only p up to t_j must predict.  For
    backstepping fed the samples of p at 0.5 ms (``rdjax.digital``), the same lead taken by
    extrapolation lowers E_u at nu = 6.5 from 1.6e-2 to 1.7e-3."""
    lam, p, U = (np.asarray(a, np.float64) for a in (lam, p, U))
    if p.ndim != 2 or p.shape != U.shape or lam.ndim != 2 or lam.shape[0] != p.shape[0]:
        raise UserError(
            f"expected lam (N, nx) and p, U (N, n_t); got {lam.shape}, {p.shape}, {U.shape}"
        )
    if not (isinstance(stride, int) and stride >= 1):
        raise UserError(f"train.stride must be a positive integer, got {stride!r}")
    if (p.shape[1] - 1) % stride:
        raise UserError(
            f"train.stride={stride} does not divide the {p.shape[1] - 1} sample intervals "
            f"of the data"
        )
    for name, a in (("lam", lam), ("p", p), ("U", U)):
        if not np.all(np.isfinite(a)):
            raise UserError(f"the training data contain non-finite {name}")
    if not (math.isfinite(lead) and 0.0 <= lead <= 1.0):
        raise UserError(f"train.lead must be in [0, 1] (a fraction of the sample period), "
                        f"got {lead!r}")
    Us = U[:, ::stride].copy()
    if lead > 0:
        pos = np.minimum(np.arange(Us.shape[1]) * stride + lead * stride, U.shape[1] - 1)
        i0 = np.minimum(np.floor(pos).astype(int), U.shape[1] - 2)
        w = pos - i0
        Us = (1.0 - w) * U[:, i0] + w * U[:, i0 + 1]
    elif hold_mean and stride > 1:
        n = (U.shape[1] - 1) // stride
        Us[:, :n] = U[:, :-1].reshape(U.shape[0], n, stride).mean(axis=2)
    return Sequences(lam, p[:, ::stride].copy(), Us)


class NormSeq(NamedTuple):
    lam: np.ndarray  # (N, n_s) float32
    p: np.ndarray  # (N, T) float32
    U: np.ndarray  # (N, T) float32


def normalise(nrm: Normaliser, s: Sequences) -> NormSeq:
    j = np.arange(s.p.shape[-1])
    return NormSeq(
        np.asarray(nrm.lam(s.lam)), np.asarray(nrm.p(s.p, j)), np.asarray(nrm.U(s.U, j))
    )


def lam_groups(lam) -> list[np.ndarray]:
    """For each sequence, the indices of all sequences sharing its lam (rows equal)."""
    _, inv = np.unique(np.asarray(lam), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    members = [np.flatnonzero(inv == g) for g in range(inv.max() + 1)]
    return [members[g] for g in inv]


def mix_batch(rng: np.random.Generator, idx, data: NormSeq, groups, prob: float):
    """The batch ``idx`` with each sequence, with probability ``prob``, replaced by a random
    combination sum_k c_k (p_k, U_k), c ~ N(0, 1/n), of the n sequences sharing its lam.
    The output-feedback operator p -> U is linear for a fixed lam, so these are exact
    input/output pairs; they teach the network superposition and a range of amplitudes."""
    lam, p, U = data.lam[idx], data.p[idx].copy(), data.U[idx].copy()
    if prob <= 0:
        return lam, p, U
    for b, i in enumerate(idx):
        m = groups[i]
        if len(m) < 2 or rng.random() >= prob:
            continue
        c = rng.normal(size=len(m)) / np.sqrt(len(m))
        p[b] = c @ data.p[m]
        U[b] = c @ data.U[m]
    return lam, p.astype(np.float32), U.astype(np.float32)


def scale_batch(rng: np.random.Generator, p, U, scale_max: float):
    """Each sequence (p_b, U_b) times its own c, log c ~ U[-log scale_max, log scale_max]: for a
    fixed lam, p -> U is linear, so (c p, c U) is an exact pair at another amplitude (the
    normaliser is linear too, so scaling normalised sequences is the same)."""
    if scale_max <= 1.0:
        return p, U
    c = np.exp(rng.uniform(-np.log(scale_max), np.log(scale_max), (p.shape[0], 1)))
    return (p * c).astype(np.float32), (U * c).astype(np.float32)


def load_sequences(workdir, cfg: Config, split_name: str) -> Sequences:
    """One split of the data stage's output, subsampled by train.stride."""
    from rdjax.data import load_split  # the data stage

    ts = load_split(workdir, cfg, split_name)
    return subsample(ts.lam, ts.p, ts.U, stride=cfg.train.stride, **target_options(cfg.train))


class ClosedLoopCases(NamedTuple):
    """Validation cases run in closed loop with the network (float64, data grid)."""

    lam: np.ndarray  # (n, nx)
    k1: np.ndarray  # (n, nx)
    g1: np.ndarray  # (n, nx)
    u0: np.ndarray  # (n, nx)
    U: np.ndarray  # (n, n_t) backstepping reference at the data's sample period


def load_closed_loop_cases(workdir, cfg: Config, n: int) -> ClosedLoopCases:
    """Up to n validation trajectories spread over the val split's lam, with their u0.

    With amplitude augmentation (train.scale_max = S > 1) the same cases follow once more with
    u0 and the reference U times S (exact: the closed loop is linear), so that selection by
    the closed-loop score also asks for stability at the largest amplitude trained on: the
    failures left at 1 ms were at the top of the data's amplitude range."""
    from rdjax.data import initial_condition, load_split

    ts = load_split(workdir, cfg, "val")
    idx = np.unique(np.linspace(0, ts.lam.shape[0] - 1, min(n, ts.lam.shape[0])).astype(int))
    u0 = np.asarray(initial_condition(ts.u0_coeffs[idx], ts.x))
    cases = ClosedLoopCases(ts.lam[idx], ts.k1[idx], ts.g1[idx], u0, ts.U[idx])
    S = float(cfg.train.scale_max)
    if S > 1.0:
        cases = ClosedLoopCases(*(np.concatenate([a, a * c]) for a, c in zip(
            cases, (1.0, 1.0, 1.0, S, S), strict=True)))
    return cases


def make_closed_loop_eval(graphdef, cfg: Config, nrm: Normaliser, kind: ModelKind):
    """Jitted params -> (E_U (n,), ||u(T)|| (n,)) of the network in closed loop on the cases,
    on the data's output grid with the controller held for ``stride`` samples (as the
    evaluation stage measures it)."""
    from rdjax.data import sim_config
    from rdjax.neural import NeuralController
    from rdjax.simulate import simulate_with_gains

    d = cfg.data
    sim = sim_config(d, control_every=cfg.train.stride)
    ctrl = NeuralController(graphdef, kind)

    @jax.jit
    def run(params, cases: ClosedLoopCases):
        def one(lam, k1, g1, u0, U_ref):
            tr = simulate_with_gains(lam, k1, g1, u0, cfg=sim, controller=ctrl,
                                     params={"net": params, "norm": nrm})
            e = jnp.sqrt(jnp.sum((tr.U - U_ref) ** 2) / jnp.sum(U_ref**2))
            return jnp.where(jnp.isfinite(e), e, jnp.inf), tr.l2[-1]

        return jax.vmap(one)(*cases)

    return run


def closed_loop_score(E_U, l2T) -> float:
    """Selection score: mean of min(E_U, 1), +1 for each case not stabilised (||u(T)|| > 1e-2)."""
    E_U, l2T = np.asarray(E_U), np.asarray(l2T)
    bad = ~np.isfinite(l2T) | (l2T > 1e-2)
    return float(np.mean(np.minimum(np.nan_to_num(E_U, nan=1.0, posinf=1.0), 1.0) + bad))


# ----------------------------------------------------------------------------- excitation data
#
# The data set holds only backstepping closed loops: for each lam the measurement histories
# p span the few directions excited by smooth initial conditions.  In closed loop the network's
# own errors push p off that set, and how it reacts there decides stability.  The output-
# feedback operator T[lam, p] (observer driven by p, its boundary and output the control law
# U = int k1 uhat) is defined for *any* history p, so the train stage can label extra inputs
# exactly: closed loops under backstepping plus a random boundary disturbance d(t), whose p
# are the kind of deviations a slightly wrong controller causes, each labelled with T[lam, p].


def observer_operator(lam, k1, g1, *, nx: int, n_cheb: int, dt: float, order: int = 7):
    """Exact discretisation of p -> U = T[lam, p] over one sample period dt, p linear between
    samples (first-order hold): x_{k+1} = Phi x_k + G0 p_k + G1 (p_{k+1} - p_k), U_k = row x_k.

    Same collocation as ``rdjax.simulate`` (Chebyshev nodes, spectral u_x(0), Clenshaw-Curtis
    weights, U = int k1 uhat with the U(1) term folded in)."""
    from rdjax.grid import Chebyshev, lagrange_matrix

    ch = Chebyshev(n_cheb)
    n, m = n_cheb, n_cheb - 1
    D, w = ch.D, ch.weights
    D2 = D @ D
    to = jnp.asarray(lagrange_matrix(nx, ch.x, order))
    lam_c, k1_c, g1_c = to @ lam, to @ k1, to @ g1
    Ap = jnp.asarray(D2[1:n, 1:n]) + jnp.diag(lam_c[1:-1])
    cp_int, cp_N, D2iN = jnp.asarray(D[0, 1:n]), float(D[0, n]), jnp.asarray(D2[1:n, n])
    row = jnp.asarray(w[1:n]) * k1_c[1:-1] / (1.0 - w[n] * k1_c[-1])
    g = g1_c[1:-1]
    # uhat' = uhat_xx + lam uhat + g1 (p - uhat_x(0)),  uhat(1) = U = row . uhat
    A = Ap - jnp.outer(g, cp_int) + jnp.outer(D2iN - g * cp_N, row)
    M = jnp.zeros((m + 2, m + 2), A.dtype)
    M = M.at[:m, :m].set(A * dt).at[:m, m].set(g * dt).at[m, m + 1].set(1.0)
    E = jax.scipy.linalg.expm(M)
    return E[:m, :m], E[:m, m], E[:m, m + 1], row


def apply_operator(op, p):
    """U_k = T[lam, p](t_k) for a sampled history p (n,), from the zero observer state."""
    Phi, G0, G1, row = op

    def step(x, pp):
        pk, pk1 = pp
        return Phi @ x + G0 * pk + G1 * (pk1 - pk), row @ x

    xT, U = jax.lax.scan(step, jnp.zeros(Phi.shape[0], Phi.dtype), (p[:-1], p[1:]))
    return jnp.concatenate([U, (row @ xT)[None]])


@dataclasses.dataclass(frozen=True)
class _Disturbed:
    """Backstepping output feedback plus a held disturbance d_j (params: (n_ctrl,) array)."""

    feedback: Any = None

    def __post_init__(self):
        from rdjax.simulate import Feedback

        object.__setattr__(self, "feedback", Feedback.OBSERVER)

    def init(self, params, lam):
        return jnp.zeros((), jnp.int32)

    def step(self, params, j, p):
        return j + 1, params[jnp.minimum(j, params.shape[0] - 1)]


def sample_u0(rng: np.random.Generator, shape: tuple, cfg: Config) -> np.ndarray:
    """Smooth initial conditions like the data set's: sum_k a_k sin(k pi x), a_k ~ N(0,1) /
    k^ic_decay, scaled to ||u0|| ~ U[ic_norm_min, ic_norm_max]."""
    d = cfg.data
    x = np.linspace(0.0, 1.0, d.nx)
    k = np.arange(1, d.ic_modes + 1)
    a = rng.normal(size=(*shape, d.ic_modes)) / k**d.ic_decay
    u0 = a @ np.sin(np.pi * k[:, None] * x[None, :])
    norm = np.sqrt(np.trapezoid(u0**2, x, axis=-1))
    u0 *= (rng.uniform(d.ic_norm_min, d.ic_norm_max, shape) / norm)[..., None]
    u0[..., 0] = u0[..., -1] = 0.0
    return u0


def map_chunks(fn, arrays, chunk: int):
    """``fn`` over the rows of ``arrays`` in chunks of ``chunk`` rows, the last one padded by
    wrapping (one compilation); the outputs (a pytree of arrays with a leading row axis) are
    concatenated as numpy arrays."""
    n = arrays[0].shape[0]
    chunk = max(1, min(chunk, n))
    parts = []
    for s in range(0, n, chunk):
        idx = np.arange(s, s + chunk) % n
        out = fn(*(jnp.asarray(a[idx]) for a in arrays))
        parts.append(jax.tree.map(lambda a, k=min(n, s + chunk) - s: np.asarray(a)[:k], out))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


def excitation_sequences(cfg: Config, lams, *, key: jax.Array, per_lam: int) -> Sequences:
    """``per_lam`` disturbed backstepping closed loops for each lam (rows of ``lams``), labelled
    with the exact operator T[lam, p]; at the data's sample period (not yet subsampled).

    d(t) = s e^{-r t} sum_{m<=10} a_m sin(m pi t / T + phi_m), a_m ~ N(0,1)/m, held over each
    control period; s ~ logU(excite_sigma) (units of U), r ~ U[0, excite_decay_max]."""
    from rdjax.data import sim_config
    from rdjax.kernels import gains
    from rdjax.simulate import simulate_with_gains

    d, t = cfg.data, cfg.train
    lams = np.unique(np.asarray(lams, np.float64), axis=0)
    L = lams.shape[0]
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    u0 = sample_u0(rng, (L, per_lam), cfg)
    dtc = t.stride * d.dt_sample
    tc = np.arange(int(round(d.T / dtc)) + 1) * dtc
    M = 10
    a = rng.normal(size=(L, per_lam, M)) / np.arange(1, M + 1)
    phase = rng.uniform(0, 2 * np.pi, (L, per_lam, M))
    lo, hi = t.excite_sigma
    sig = np.exp(rng.uniform(np.log(lo), np.log(hi), (L, per_lam)))
    rate = rng.uniform(0.0, t.excite_decay_max, (L, per_lam))
    arg = np.pi * np.arange(1, M + 1)[:, None] * tc[None, :] / d.T  # (M, n_c)
    dist = np.einsum("lim,limt->lit", a, np.sin(arg[None, None] + phase[..., None]))
    dist *= sig[..., None] * np.exp(-rate[..., None] * tc)
    sim = sim_config(d, control_every=t.stride)

    def one_lam(lam, u0s, ds):
        k1, g1 = gains(lam)
        run = lambda u, dd: simulate_with_gains(lam, k1, g1, u, cfg=sim, controller=_Disturbed(),
                                                params=dd)
        tr = jax.vmap(run)(u0s, ds)
        op = observer_operator(lam, k1, g1, nx=d.nx, n_cheb=d.n_cheb, dt=d.dt_sample)
        return tr.p, jax.vmap(lambda p: apply_operator(op, p))(tr.p)

    fn = jax.jit(jax.vmap(one_lam))
    P, U = map_chunks(fn, (lams, u0, dist), 16)
    P = P.reshape(L * per_lam, -1)
    U = U.reshape(L * per_lam, -1)
    lam_rep = np.repeat(lams[:, None], per_lam, 1).reshape(L * per_lam, -1)
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(U), axis=1)
    return Sequences(lam_rep[ok], P[ok], U[ok])


# ----------------------------------------------------------------------------- losses


def loss_terms(pred, target, w=None, *, alpha: float = 0.0, beta: float = 0.0) -> dict:
    """L_U, L_dU, L_amp and L_mod = L_U + alpha L_dU + beta L_amp for (B, T) predictions and
    targets; w (B,) weights sequences (0 for padding), mean over sequences and samples."""
    pred = jnp.asarray(pred)
    target = jnp.asarray(target)
    if w is None:
        w = jnp.ones(pred.shape[:1], pred.dtype)
    wsum = jnp.maximum(jnp.sum(w), 1e-30)
    avg = lambda a: jnp.sum(w * jnp.mean(a, axis=-1)) / wsum
    mse = avg((pred - target) ** 2)
    du = avg(jnp.diff(pred, axis=-1) ** 2)
    amp = avg(pred**2)
    return {"total": mse + alpha * du + beta * amp, "mse": mse, "du": du, "amp": amp}


# ----------------------------------------------------------------------------- optimiser


def steps_per_epoch(n_train: int, batch_size: int) -> int:
    return max(1, n_train // batch_size)


def make_optimizer(cfg: Config, n_steps_epoch: int, epochs: int):
    t = cfg.train
    total = max(1, epochs * n_steps_epoch)
    warm = min(max(0, t.warmup_epochs * n_steps_epoch), total - 1)
    sched = optax.warmup_cosine_decay_schedule(
        init_value=t.lr * 1e-2 if warm else t.lr,
        peak_value=t.lr,
        warmup_steps=warm,
        decay_steps=total,
        end_value=t.lr * t.lr_final_frac,
    )
    tx = optax.chain(
        optax.clip_by_global_norm(t.clip_norm),
        optax.adamw(sched, weight_decay=t.weight_decay),
    )
    return tx, sched


# ----------------------------------------------------------------------------- devices


def data_mesh(devices=None) -> jax.sharding.Mesh:
    devs = list(devices) if devices is not None else jax.devices()
    return jax.make_mesh(
        (len(devs),), ("data",), axis_types=(jax.sharding.AxisType.Auto,), devices=devs
    )


def _effective_batch(batch_size: int, n_train: int, n_dev: int) -> int:
    b = min(batch_size, n_train)
    b = (b // n_dev) * n_dev
    if b < 1:
        raise UserError(
            f"{n_train} training sequences cannot fill a batch across {n_dev} devices"
        )
    return b


def seq_weights(U, gamma: float, eps: float = 1e-4) -> np.ndarray:
    """Per-sequence loss weights (mean_k U~_k^2 + eps)^(-gamma), normalised targets U (B, T):
    gamma = 0 is the paper's plain mean; gamma = 1 weighs every trajectory by its relative
    error, like the metric E_U (small-control lam such as nu ~ 9 count as much as the rest)."""
    if gamma == 0:
        return np.ones(U.shape[0], np.float32)
    return (np.mean(np.asarray(U, np.float64) ** 2, axis=1) + eps) ** (-gamma)


def early_weight(n: int, dt: float, a: float, tau: float) -> np.ndarray:
    """Per-sample weights 1 + a exp(-t_j / tau) over a horizon of n samples, mean 1: the loop
    amplifies errors of the first tens of ms (see the module notes)."""
    w = 1.0 + a * np.exp(-np.arange(n) * dt / tau) if a > 0 else np.ones(n)
    return (w / w.mean()).astype(np.float32)


def late_weight(n: int, dt: float, rate: float, cap: float) -> np.ndarray:
    """Per-sample weights min(exp(2 rate t_j), cap) over n samples, mean 1.  The closed
    loop's U decays at about pi^2 s^-1, so a plain L_U ignores the fit after the first 0.2 s
    (1 % of U's energy), and the loop then amplifies that misfit (``experiments/
    error_budget.py``); rate = 5 s^-1 weighs a sample at 0.5 s 150 times one at t = 0."""
    t = np.arange(n) * dt
    w = np.minimum(np.exp(np.minimum(2.0 * rate * t, 700.0)), cap) if rate > 0 else np.ones(n)
    return (w / w.mean()).astype(np.float32)


def make_steps(graphdef, tx, *, alpha: float, beta: float, mesh, rel_weight: float = 0.0,
               time_w=None):
    """Jitted train and evaluation steps: params replicated, batches sharded on 'data'.

    The objective weighs sequences by w (``seq_weights``) and, with ``time_w`` (n_t,), the
    samples of the L_U term; the reported terms are the plain unweighted losses."""
    repl = NamedSharding(mesh, P())
    tw = None if time_w is None else np.asarray(time_w, np.float32)

    def loss_fn(params, lam, p, U, w):
        pred = nnx.merge(graphdef, params)(lam, p)
        terms = loss_terms(pred, U, (w > 0).astype(pred.dtype), alpha=alpha, beta=beta)
        if rel_weight == 0 and tw is None:
            return terms["total"], terms
        obj = loss_terms(pred, U, w, alpha=alpha, beta=beta)
        if tw is None:
            return obj["total"], terms
        e2 = (pred - U) ** 2 * jnp.asarray(tw[: pred.shape[-1]])
        mse_w = jnp.sum(w * jnp.mean(e2, axis=-1)) / jnp.maximum(jnp.sum(w), 1e-30)
        return obj["total"] - obj["mse"] + mse_w, terms

    @jax.jit
    def train_step(params, opt_state, lam, p, U, w):
        (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, lam, p, U, w)
        updates, opt_state = tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        params = jax.lax.with_sharding_constraint(params, repl)
        return params, opt_state, terms

    @jax.jit
    def eval_step(params, lam, p, U, w):
        return loss_fn(params, lam, p, U, w)[1]

    return train_step, eval_step


@functools.lru_cache(maxsize=16)
def _steps_for(graphdef, train_cfg, spe, n_epochs, alpha, beta, devices, loss_fn, dt, n_t):
    """Optimiser and jitted steps, reused by later calls with the same setting (one
    compilation per shape); ``loss_fn`` is part of the key so that a replaced
    ``loss_terms`` (tests) is picked up."""
    tx, sched = make_optimizer(Config(train=train_cfg), spe, n_epochs)
    tw = None
    if train_cfg.early_weight > 0:
        tw = early_weight(n_t, dt, train_cfg.early_weight, train_cfg.early_tau)
    if train_cfg.late_rate > 0:
        lw = late_weight(n_t, dt, train_cfg.late_rate, train_cfg.late_cap)
        tw = lw if tw is None else (tw * lw / np.mean(tw * lw)).astype(np.float32)
    train_step, eval_step = make_steps(graphdef, tx, alpha=alpha, beta=beta,
                                       mesh=data_mesh(devices), rel_weight=train_cfg.rel_weight,
                                       time_w=tw)
    return tx, sched, train_step, eval_step


@functools.lru_cache(maxsize=16)
def _jit_init(tx):
    return jax.jit(tx.init)


def _put(mesh, *arrays):
    sh = NamedSharding(mesh, P("data"))
    return tuple(jax.device_put(jnp.asarray(a), sh) for a in arrays)


def evaluate(eval_step, params, data: NormSeq, *, batch: int, mesh) -> dict:
    """Losses over a whole split, in fixed-size padded chunks (one compilation)."""
    n = data.p.shape[0]
    sums = {}
    for s in range(0, n, batch):
        idx = np.arange(s, min(s + batch, n))
        pad = batch - len(idx)
        sel = np.concatenate([idx, np.zeros(pad, int)])
        w = np.concatenate([np.ones(len(idx)), np.zeros(pad)]).astype(np.float32)
        terms = eval_step(params, *_put(mesh, data.lam[sel], data.p[sel], data.U[sel], w))
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(idx)
    return {k: v / n for k, v in sums.items()}


# ----------------------------------------------------------------------------- checkpoints


def model_name(kind: ModelKind, loss: LossKind) -> str:
    return f"{kind.value}-{loss.value}"


def model_dir(workdir, kind, loss) -> Path:
    return Path(workdir) / "models" / model_name(model_kind(kind), loss_kind(loss))


# Fields of the resolved config that a checkpoint must share with the config it is used with.
_MATCH_KEYS = {
    "model": None,  # every model field
    "train": ("stride", "norm_floor", "hold_mean", "lead", "cl_val_every"),
    "data": ("nx", "dt_sample", "T"),
}


def check_config(stored: dict, cfg: Config, *, what: str, resume: bool = True) -> None:
    """UserError naming the first field where a checkpoint's config differs from cfg.
    ``resume=False`` checks only what defines the trained function (not how the best
    checkpoint was selected), for stages that start a new model from it (rdjax.dagger)."""
    cur = to_dict(cfg)
    defaults = to_dict(Config())
    for section, keys in _MATCH_KEYS.items():
        if not resume and keys is not None:
            keys = tuple(k for k in keys if k != "cl_val_every")
        if section not in stored:
            raise UserError(f"{what} has no {section!r} section in its stored config")
        # a field added after the checkpoint was written has its default's meaning there
        have = {**defaults[section], **stored[section]}
        if keys is None:
            keys = tuple(sorted(set(have) | set(cur[section])))
        check_matches(have, cur[section], what=what, keys=keys)


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def _manager(path: Path, *, create: bool):
    ocp = _ocp()
    opts = ocp.CheckpointManagerOptions(
        max_to_keep=1, create=create, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(path.absolute(), options=opts)


def _pure(state) -> dict:
    """Parameters (nnx.State) -> nested dict of host arrays with string keys."""

    def strkeys(d):
        return {str(k): strkeys(v) for k, v in d.items()} if isinstance(d, dict) else np.asarray(d)

    return strkeys(nnx.to_pure_dict(state))


def _leaves(tree) -> dict:
    """Any pytree (the optimiser state) -> {"000": leaf, ...} of host arrays."""
    return {f"{i:04d}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(tree))}


def save_checkpoint(mngr, step: int, params, opt_state, meta: dict) -> None:
    ocp = _ocp()
    mngr.save(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(_pure(params)),
            opt_state=ocp.args.StandardSave(_leaves(opt_state)),
            meta=ocp.args.JsonSave(meta),
        ),
        force=True,
    )
    mngr.wait_until_finished()


class Restored(NamedTuple):
    params: nnx.State
    opt_state: Any  # None unless an optimiser template was given
    meta: dict
    step: int
    path: Path


def find_checkpoint_root(path) -> Path:
    """Accept a model directory (holding checkpoints/) or its checkpoints/ folder."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"checkpoint directory not found: {p}")
    if (p / "checkpoints").is_dir():
        return p / "checkpoints"
    if (p / "best").is_dir() or (p / "latest").is_dir():
        return p
    if p.name in ("best", "latest") and p.is_dir():
        return p.parent
    raise UserError(
        f"{p} holds no rdjax checkpoints (expected checkpoints/best or checkpoints/latest)"
    )


def read_meta(root: Path, which: str) -> tuple[dict, int] | None:
    """The JSON metadata of the newest checkpoint in root/which, or None where there is none."""
    d = root / which
    if not d.is_dir():
        return None
    ocp = _ocp()
    try:
        mngr = _manager(d, create=False)
        step = mngr.latest_step()
        if step is None:
            return None
        r = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        meta = dict(r["meta"])
    except UserError:
        raise
    except Exception as e:  # orbax raises many types for a damaged directory
        raise UserError(f"checkpoint {d} is corrupt or unreadable: {_one_line(e)}") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        fmt = meta.get("format")
        raise UserError(f"checkpoint {d} is not an rdjax checkpoint (format {fmt!r})")
    return meta, int(step)


def stored_config(meta: dict) -> Config:
    """The resolved config of a checkpoint.  Fields added since it was written take the value
    that reproduces the model it holds (zero_preserving did not exist: the paper's LSTM)."""
    d = json.loads(json.dumps(meta["config"]))
    d.setdefault("model", {}).setdefault("zero_preserving", False)
    return from_dict(d)


def restore_checkpoint(root: Path, which: str, *, opt_template=None) -> Restored:
    """Restore params (and the optimiser state if a template is given) of root/which."""
    got = read_meta(root, which)
    if got is None:
        raise UserError(f"no checkpoint in {root / which}")
    meta, step = got
    try:
        cfg = stored_config(meta)
        kind = model_kind(meta["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"checkpoint {root / which} has an invalid config record: {e}") from None
    template = abstract_split(cfg.model, kind).params
    sds = lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype)
    abstract_params = jax.tree.map(sds, _pure_abstract(template))
    ocp = _ocp()
    items = {"params": ocp.args.StandardRestore(abstract_params)}
    if opt_template is not None:
        abstract_opt = {
            f"{i:04d}": sds(a) for i, a in enumerate(jax.tree.leaves(opt_template))
        }
        items["opt_state"] = ocp.args.StandardRestore(abstract_opt)
    bad = f"checkpoint {root / which} does not match its model or is corrupt"
    try:
        r = _manager(root / which, create=False).restore(step, args=ocp.args.Composite(**items))
    except Exception as e:
        raise UserError(f"{bad}: {_one_line(e)}") from None
    params = _state_from_pure(template, r["params"], bad)
    if not all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(params)):
        raise UserError(f"checkpoint {root / which} holds non-finite parameters")
    opt_state = None
    if opt_template is not None:
        leaves = [r["opt_state"][k] for k in sorted(r["opt_state"])]
        want = jax.tree.leaves(opt_template)
        if len(leaves) != len(want) or any(
            np.shape(a) != np.shape(b) for a, b in zip(leaves, want, strict=True)
        ):
            raise UserError(f"{bad}: optimiser state differs from the config's optimiser")
        opt_state = jax.tree.unflatten(
            jax.tree.structure(opt_template), [jnp.asarray(a) for a in leaves]
        )
    return Restored(params, opt_state, meta, step, root / which)


def _state_from_pure(template: nnx.State, pure: dict, bad: str) -> nnx.State:
    """Rebuild an nnx.State shaped like ``template`` from a string-keyed nested dict."""

    def walk(t, d, path):
        if isinstance(t, dict):
            if not isinstance(d, dict) or set(map(str, t)) != set(d):
                raise UserError(f"{bad}: parameter tree differs at {'/'.join(path) or 'root'}")
            return {k: walk(v, d[str(k)], path + [str(k)]) for k, v in t.items()}
        if np.shape(d) != tuple(t.shape):
            raise UserError(
                f"{bad}: parameter {'/'.join(path)} has shape {np.shape(d)}, expected {t.shape}"
            )
        return jnp.asarray(d, t.dtype)

    vals = walk(nnx.to_pure_dict(template), pure, [])
    state = jax.tree.map(lambda a: a, template)
    nnx.replace_by_pure_dict(state, vals)
    return state


def _pure_abstract(state) -> dict:
    """Like ``_pure`` for an abstract state (ShapeDtypeStruct leaves), keys as strings, in the
    same leaf order as ``jax.tree.leaves(state)``."""

    def strkeys(d):
        return {str(k): strkeys(v) for k, v in d.items()} if isinstance(d, dict) else d

    return strkeys(nnx.to_pure_dict(state))


def _one_line(e: BaseException) -> str:
    s = f"{type(e).__name__}: {e}"
    return s.splitlines()[0][:300]


# ----------------------------------------------------------------------------- training


@dataclasses.dataclass
class TrainResult:
    model_dir: Path
    epochs_done: int
    best_epoch: int
    best_val: float
    history: list[dict]
    seconds: float
    resumed_from: int  # epoch of the checkpoint training resumed from (0: fresh)
    n_params: int


Callback = Callable[[str, dict], None]


def _read_history(path: Path, upto: int) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            break
        if rec.get("epoch", 0) > upto:
            break
        out.append(rec)
    return out


def _write_history(path: Path, recs: list[dict]) -> None:
    from rdjax.io import atomic_write_text

    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in recs))


def _check_finite(value: float, what: str, epoch: int, last_good: int, ckpt: Path) -> None:
    if not math.isfinite(value):
        kept = (
            f"the last good checkpoint (epoch {last_good}) is kept in {ckpt}"
            if last_good > 0
            else "no checkpoint had been written yet"
        )
        raise UserError(
            f"training stopped: the {what} loss became {value} in epoch {epoch}; {kept}. "
            f"Lower train.lr or train.clip_norm and rerun"
        )


def train_model(
    cfg: Config,
    *,
    workdir,
    kind: ModelKind | str = ModelKind.DEEPONET_LSTM,
    loss: LossKind | str = LossKind.MSE,
    epochs: int | None = None,
    data: dict[str, Sequences] | None = None,
    callback: Callback | None = None,
    devices=None,
    init=None,
) -> TrainResult:
    """Train (or resume training of) one model; writes ``model_dir(workdir, kind, loss)``.

    ``data`` maps "train" and "val" to ``Sequences`` (already subsampled by train.stride); by
    default both splits are read from ``<workdir>/data`` with ``rdjax.data.load_split``.
    ``callback(event, info)`` receives "start", "step" and "epoch" events (the CLI's progress
    bar); library code prints nothing.  ``init = (params, normaliser)`` starts a new model
    directory from those weights and that normaliser instead of a fresh initialisation
    (rdjax.dagger: each aggregation round continues from the previous round's model)."""
    kind, loss = model_kind(kind), loss_kind(loss)
    t_cfg = cfg.train
    n_epochs = t_cfg.epochs if epochs is None else int(epochs)
    if n_epochs < 1:
        raise UserError(f"epochs must be >= 1, got {n_epochs}")
    if not (np.isfinite(t_cfg.scale_max) and t_cfg.scale_max >= 1.0):
        raise UserError(f"train.scale_max must be a number >= 1, got {t_cfg.scale_max!r}")
    cb = callback or (lambda ev, info: None)
    cases = None
    if data is None:
        data = {s: load_sequences(workdir, cfg, s) for s in ("train", "val")}
        if t_cfg.cl_val_every > 0:
            cases = load_closed_loop_cases(workdir, cfg, t_cfg.cl_val_cases)
    elif t_cfg.cl_val_every > 0:
        cases = data.get("closed_loop")
    tr, va = data["train"], data["val"]
    if tr.p.shape[0] < 1 or va.p.shape[0] < 1:
        raise UserError("the train and val splits must each hold at least one trajectory")
    dt = t_cfg.stride * cfg.data.dt_sample
    n_t = int(round(cfg.data.T / dt)) + 1
    for name, s in (("train", tr), ("val", va)):
        if s.lam.shape[1] != cfg.data.nx or s.p.shape[1] != n_t:
            raise UserError(
                f"the {name} sequences (lam on {s.lam.shape[1]} points, {s.p.shape[1]} "
                f"samples) do not fit the config (nx={cfg.data.nx}, T={cfg.data.T} at "
                f"{dt:g} s: {n_t} samples)"
            )
    mdir = model_dir(workdir, kind, loss)
    root = mdir / "checkpoints"
    hist_path = mdir / "history.jsonl"
    what = f"checkpoint in {root}"

    key = jax.random.key(t_cfg.seed)
    k_init, k_shuffle, k_excite = jax.random.split(key, 3)
    tr_bs = tr
    if t_cfg.excite_per_lam > 0:
        cb("excite", {"per_lam": t_cfg.excite_per_lam})
        ex = excitation_sequences(cfg, tr.lam, key=k_excite, per_lam=t_cfg.excite_per_lam)
        ex = subsample(*ex, stride=t_cfg.stride, **target_options(t_cfg))
        tr = Sequences(*(np.concatenate([a, b]) for a, b in zip(tr, ex, strict=True)))

    mesh = data_mesh(devices)
    n_dev = mesh.devices.size
    B = _effective_batch(t_cfg.batch_size, tr.p.shape[0], n_dev)
    spe = steps_per_epoch(tr.p.shape[0], B)
    alpha, beta = loss_weights(cfg, loss)

    graphdef, params = init_params(cfg.model, kind, key=k_init)
    tx, sched, train_step, eval_step = _steps_for(
        graphdef, dataclasses.replace(t_cfg, epochs=n_epochs), spe, n_epochs, alpha, beta,
        tuple(mesh.devices.flat), loss_terms,
        dt, n_t,
    )
    opt_state = _jit_init(tx)(params)

    start_epoch, step, best_val, best_epoch, history = 0, 0, math.inf, 0, []
    latest = read_meta(root, "latest") if root.is_dir() else None
    if latest is not None:
        meta, _ = latest
        check_config(meta.get("config", {}), cfg, what=what)
        if meta.get("model") != kind.value or meta.get("loss") != loss.value:
            raise UserError(
                f"{what} holds a {meta.get('model')}/{meta.get('loss')} model, "
                f"not {kind.value}/{loss.value}"
            )
        stored = meta.get("data", {})
        for k, v in (("nx", cfg.data.nx), ("n_t", n_t)):
            if stored.get(k) != v:
                raise UserError(f"{what} was trained on data with {k}={stored.get(k)!r}, "
                                f"the data given have {k}={v}")
        r = restore_checkpoint(root, "latest", opt_template=opt_state)
        params, opt_state = r.params, r.opt_state
        nrm = Normaliser.from_json(meta["normaliser"])
        start_epoch, step = int(meta["epoch"]), int(meta["step"])
        best_val, best_epoch = float(meta["best_val"]), int(meta["best_epoch"])
        history = _read_history(hist_path, start_epoch)
    elif init is not None:
        params, nrm = init
        opt_state = _jit_init(tx)(params)
    else:
        nrm = fit_normaliser(  # the data set's training split only
            tr_bs.lam, tr_bs.p, tr_bs.U, n_sensors=cfg.model.n_sensors, dt=dt,
            floor=t_cfg.norm_floor
        )
    mdir.mkdir(parents=True, exist_ok=True)
    write_model_config(mdir, kind, loss, cfg)
    _write_history(hist_path, history)

    ntr, nva = normalise(nrm, tr), normalise(nrm, va)
    groups = lam_groups(tr.lam)
    cl_eval = None
    if cases is not None:
        cases = ClosedLoopCases(*(jnp.asarray(a) for a in cases))
        cl_eval = make_closed_loop_eval(graphdef, cfg, nrm, kind)
    repl = NamedSharding(mesh, P())
    params = jax.device_put(params, repl)
    opt_state = jax.device_put(opt_state, repl)
    n_params = int(sum(np.prod(a.shape) for a in jax.tree.leaves(params)))

    data_rec = {
        "nx": int(tr.lam.shape[1]),
        "n_t": int(tr.p.shape[1]),
        "stride": t_cfg.stride,
        "dt_control": dt,
        "n_train": int(tr_bs.p.shape[0]),
        "n_excite": int(tr.p.shape[0] - tr_bs.p.shape[0]),
        "n_val": int(va.p.shape[0]),
    }

    def meta_for(epoch, val, val_mse):
        return {
            "format": CHECKPOINT_FORMAT,
            "model": kind.value,
            "loss": loss.value,
            "epoch": epoch,
            "step": step,
            "val_loss": val,
            "val_mse": val_mse,
            "best_val": best_val,
            "best_epoch": best_epoch,
            "n_params": n_params,
            "data": data_rec,
            "normaliser": nrm.to_json(),
            "config": to_dict(cfg),
        }

    mngr_latest = _manager(root / "latest", create=True)
    mngr_best = _manager(root / "best", create=True)
    cb("start", {"epochs": n_epochs, "start_epoch": start_epoch, "steps_per_epoch": spe,
                 "batch": B, "devices": n_dev, "n_params": n_params, "model_dir": str(mdir)})
    t_start = time.perf_counter()
    last_good = start_epoch
    N = ntr.p.shape[0]
    n_prefix = max(2, int(round(t_cfg.prefix_frac * ntr.p.shape[1])))
    seq_scale = 1.0 / float(np.mean(seq_weights(ntr.U, t_cfg.rel_weight)))  # mean weight 1
    # Checkpoints are written at most every ckpt_seconds, at the end, and on any exit through
    # an exception (Ctrl-C, NaN stop): a kill -9 loses at most ckpt_seconds of training.
    pending = {"latest": None, "best": None}
    last_write = time.perf_counter()

    def flush():
        for which, mngr in (("latest", mngr_latest), ("best", mngr_best)):
            snap = pending[which]
            if snap is not None:
                save_checkpoint(mngr, *snap)
                pending[which] = None

    try:
        for epoch in range(start_epoch + 1, n_epochs + 1):
            t0 = time.perf_counter()
            k_epoch = jax.random.fold_in(k_shuffle, epoch)
            perm = np.asarray(jax.random.permutation(k_epoch, N))
            seed_words = np.asarray(jax.random.key_data(k_epoch)).ravel().tolist()
            rng = np.random.default_rng(seed_words)
            acc, n_acc = None, 0
            for b in range(spe):
                idx = perm[b * B : (b + 1) * B]
                lam_b, p_b, U_b = mix_batch(rng, idx, ntr, groups, t_cfg.mix_prob)
                p_b, U_b = scale_batch(rng, p_b, U_b, t_cfg.scale_max)
                w = (seq_weights(U_b, t_cfg.rel_weight) * seq_scale).astype(np.float32)
                full = step % t_cfg.full_every == 0
                if not full:  # a prefix from t = 0 is a valid causal example, and cheaper
                    p_b, U_b = p_b[:, :n_prefix], U_b[:, :n_prefix]
                params, opt_state, terms = train_step(
                    params, opt_state, *_put(mesh, lam_b, p_b, U_b, w)
                )
                if full:  # the reported training loss is over whole sequences
                    acc = terms if acc is None else jax.tree.map(jnp.add, acc, terms)
                    n_acc += 1
                step += 1
                cb("step", {"epoch": epoch, "step": step})
            if acc is None:
                acc, n_acc = terms, 1
            train_terms = {k: float(v) / n_acc for k, v in acc.items()}
            _check_finite(train_terms["total"], "training", epoch, last_good, root)
            val_terms = evaluate(eval_step, params, nva, batch=B, mesh=mesh)
            _check_finite(val_terms["total"], "validation", epoch, last_good, root)
            cl = None
            if cl_eval is not None and (epoch % t_cfg.cl_val_every == 0 or epoch == n_epochs):
                E_U, l2T = cl_eval(params, cases)
                cl = {"cl_score": closed_loop_score(E_U, l2T),
                      "cl_E_U_median": float(np.median(np.asarray(E_U)))}
            if cl_eval is None:
                score = val_terms["total"]
            else:  # select on the closed-loop score, where it was measured
                score = cl["cl_score"] if cl is not None else math.inf
            improved = score < best_val
            if improved:
                best_val, best_epoch = score, epoch
            meta = meta_for(epoch, val_terms["total"], val_terms["mse"])
            pending["latest"] = (epoch, params, opt_state, meta)
            if improved:
                pending["best"] = (epoch, params, opt_state, meta)
            last_good = epoch
            rec = {
                "epoch": epoch,
                "train_loss": train_terms["total"],
                "val_loss": val_terms["total"],
                "train_mse": train_terms["mse"],
                "val_mse": val_terms["mse"],
                "train_du": train_terms["du"],
                "train_amp": train_terms["amp"],
                "lr": float(sched(step - 1)),
                "seconds": time.perf_counter() - t0,
                **(cl or {}),
            }
            history.append(rec)
            with open(hist_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            if time.perf_counter() - last_write >= t_cfg.ckpt_seconds or epoch == n_epochs:
                flush()
                last_write = time.perf_counter()
            cb("epoch", dict(rec, epochs=n_epochs, best_val=best_val, best_epoch=best_epoch))
    finally:
        flush()
        mngr_latest.close()
        mngr_best.close()
    return TrainResult(
        model_dir=mdir,
        epochs_done=max(start_epoch, n_epochs),
        best_epoch=best_epoch,
        best_val=best_val,
        history=history,
        seconds=time.perf_counter() - t_start,
        resumed_from=start_epoch,
        n_params=n_params,
    )


def load_trained(path, *, which: str = "best"):
    """(cfg, kind, loss, graphdef, params, normaliser, meta) of a trained model directory."""
    root = find_checkpoint_root(path)
    r = restore_checkpoint(root, which)
    cfg = stored_config(r.meta)
    kind = model_kind(r.meta["model"])
    graphdef = abstract_split(cfg.model, kind).graphdef
    nrm = Normaliser.from_json(r.meta["normaliser"])
    return cfg, kind, loss_kind(r.meta["loss"]), graphdef, r.params, nrm, r.meta


def predict(graphdef, params, nrm: Normaliser, lam_grid, p) -> jax.Array:
    """Sequence path in physical units: lam (..., nx) and p (..., T) at the controller
    period -> U (..., T) float64."""
    j = jnp.arange(p.shape[-1])
    model = nnx.merge(graphdef, params)
    Un = model(nrm.lam(lam_grid), nrm.p(p, j))
    return nrm.U_inv(Un, j)

