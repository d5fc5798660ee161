"""DeepONet-LSTM (paper section IV), the memoryless DeepONet ablation and the DeepONet-LTI (a
lam-conditioned linear time-invariant memory of p, ``DeepONetLTI``), in Flax NNX, float32.

Both models work in *normalised* units (see ``rdjax.train.Normaliser``): ``lam`` is the
reaction coefficient at the ``n_sensors`` sensor points, standardised; ``p`` and the output
``U`` are the scaled measurement and control.

DeepONet-LSTM::

    b = B(lam) in R^m          branch MLP on lam at the sensors
    t_i = T(x_i) in R^m        trunk MLP on each sensor coordinate x_i
    eta_i = sum_k b_k t_ik + b0            eta in R^{n_sensors}   (DeepONet encoder D)
    z = E(eta) in R^{d_lam}                embedding MLP (time invariant)
    (c_j, h_j) = LSTM([z, p_j], (c_{j-1}, h_{j-1})),  (c_{-1}, h_{-1}) = 0
    U_j = Q(h_j)                           output MLP

Two paths run the same cell: ``__call__(lam, p)`` over whole sequences (``lax.scan``, for
training) and ``encode`` + ``step`` one sample at a time (for the closed loop), with z computed
once.  The LSTM input projection splits as W_x [z, p_j] = W_z z + w_p p_j, so the z part is
computed once per sequence on both paths.

Memoryless DeepONet (the ablation of the paper's remark): U_j = sum_k B_k(lam) T_k(p_j) + b0,
branch on lam, trunk on the current measurement only.

Every layer has ``dtype = param_dtype = float32``; inputs are cast to float32 on entry (the
package enables x64 globally).
"""

from __future__ import annotations

import enum
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rdjax.config import ModelConfig
from rdjax.errors import UserError

F32 = jnp.float32


class ModelKind(enum.Enum):
    DEEPONET_LSTM = "deeponet-lstm"
    DEEPONET = "deeponet"
    DEEPONET_LTI = "deeponet-lti"


# the recurrent controllers: they keep a memory of the measurement history
RECURRENT = frozenset({ModelKind.DEEPONET_LSTM, ModelKind.DEEPONET_LTI})


def model_kind(name: str | ModelKind) -> ModelKind:
    if isinstance(name, ModelKind):
        return name
    try:
        return ModelKind(name)
    except ValueError:
        raise UserError(
            f"unknown model {name!r}; choose one of {[k.value for k in ModelKind]}"
        ) from None


def sensor_points(n_sensors: int) -> np.ndarray:
    """Equispaced sensor coordinates x_i = i/(n_sensors-1) on [0, 1]."""
    return np.linspace(0.0, 1.0, n_sensors)


def sensor_matrix(nx: int, n_sensors: int) -> np.ndarray:
    """(n_sensors, nx) float64 matrix taking lam on the nx data grid to the sensor points:
    an exact subsample where the grids nest, linear interpolation otherwise."""
    if n_sensors < 2 or nx < 2:
        raise UserError(f"need >= 2 sensors and grid points, got n_sensors={n_sensors}, nx={nx}")
    xs = sensor_points(n_sensors)
    xg = np.linspace(0.0, 1.0, nx)
    S = np.zeros((n_sensors, nx))
    pos = xs * (nx - 1)
    lo = np.clip(np.floor(pos + 1e-9).astype(int), 0, nx - 2)
    frac = pos - lo
    frac[np.abs(frac) < 1e-9] = 0.0
    hi_exact = np.abs(frac - 1.0) < 1e-9
    lo[hi_exact] += 1
    frac[hi_exact] = 0.0
    rows = np.arange(n_sensors)
    S[rows, np.minimum(lo, nx - 1)] += 1.0 - frac
    nz = frac > 0
    S[rows[nz], lo[nz] + 1] += frac[nz]
    assert np.allclose(S @ xg, xs)
    return S


class MLP(nnx.Module):
    """in -> [width] * depth -> out, SiLU between layers, linear output."""

    def __init__(self, n_in: int, width: int, depth: int, n_out: int, *, rngs: nnx.Rngs,
                 out_bias: bool = True):
        sizes = [n_in] + [width] * depth + [n_out]
        n = len(sizes) - 1
        self.layers = nnx.List(
            [
                nnx.Linear(a, b, use_bias=out_bias or i < n - 1, dtype=F32, param_dtype=F32,
                           rngs=rngs)
                for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True))
            ]
        )

    def __call__(self, x):
        x = jnp.asarray(x, F32)
        for layer in self.layers[:-1]:
            x = nnx.silu(layer(x))
        return self.layers[-1](x)


class LSTMCell(nnx.Module):
    """Standard LSTM cell (gates i, f, g, o), input projection split into a constant part
    (the embedding z) and the scalar measurement p.  Forget-gate bias starts at 1.

    ``zero_preserving``: the cell candidate g sees only [p, h] (no z weights, no bias), so a
    zero measurement history leaves the state at exactly zero whatever z_lam does to the
    gates i, f, o.  With the output taken as Q(h) - Q(0) the network then maps p = 0 to U = 0
    exactly, as the (linear) output-feedback operator does: no learned offset remains for the
    closed loop to integrate late in the horizon."""

    def __init__(self, d_const: int, hidden: int, *, zero_preserving: bool = False,
                 rngs: nnx.Rngs):
        H = hidden
        n_in = d_const + 1
        glorot = nnx.initializers.glorot_uniform()
        ortho = nnx.initializers.orthogonal()
        wx = glorot(rngs.params(), (n_in, 4 * H), F32)
        b = jnp.zeros((4 * H,), F32).at[H : 2 * H].set(1.0)
        if zero_preserving:  # drop the g block (columns 2H:3H) of the z weights and the bias
            keep = np.r_[0 : 2 * H, 3 * H : 4 * H]
            self.w_z = nnx.Param(wx[:d_const][:, keep])
            self.b = nnx.Param(b[keep])
        else:
            self.w_z = nnx.Param(wx[:d_const])
            self.b = nnx.Param(b)
        self.w_p = nnx.Param(wx[d_const])
        wh = jnp.concatenate([ortho(rngs.params(), (H, H), F32) for _ in range(4)], axis=1)
        self.w_h = nnx.Param(wh)
        self.hidden = H
        self.zero_preserving = zero_preserving

    def const_gates(self, z):
        """W_z z + b: the time-invariant part of the gate pre-activations (..., 4H)."""
        gz = jnp.asarray(z, F32) @ self.w_z[...] + self.b[...]
        if self.zero_preserving:
            H = self.hidden
            zero = jnp.zeros((*gz.shape[:-1], H), F32)
            gz = jnp.concatenate([gz[..., : 2 * H], zero, gz[..., 2 * H :]], axis=-1)
        return gz

    @staticmethod
    def _cell(w_p, w_h, gz, carry, p):
        c, h = carry
        gates = gz + p[..., None] * w_p + h @ w_h
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), h

    def step(self, gz, carry, p):
        return self._cell(self.w_p[...], self.w_h[...], gz, carry, jnp.asarray(p, F32))

    def scan(self, gz, p_seq):
        """gz (..., 4H); p_seq (..., T) -> h (..., T, H) from the zero state."""
        w_p, w_h = self.w_p[...], self.w_h[...]
        carry0 = self.zero_carry(gz.shape[:-1])
        ps = jnp.moveaxis(jnp.asarray(p_seq, F32), -1, 0)
        _, hs = jax.lax.scan(lambda cr, p: self._cell(w_p, w_h, gz, cr, p), carry0, ps)
        return jnp.moveaxis(hs, 0, -2)

    def zero_carry(self, batch_shape=()):
        z = jnp.zeros((*batch_shape, self.hidden), F32)
        return (z, z)


class DeepONetEncoder(nnx.Module):
    """eta_i = sum_k B_k(lam) T_k(x_i) + b0 at the sensor points (the DeepONet D_theta)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.branch = MLP(cfg.n_sensors, cfg.width, cfg.depth, cfg.m, rngs=rngs)
        self.trunk = MLP(1, cfg.width, cfg.depth, cfg.m, rngs=rngs)
        self.bias = nnx.Param(jnp.zeros((), F32))
        self.n_sensors = cfg.n_sensors

    def __call__(self, lam):
        b = self.branch(lam)  # (..., m)
        t = self.trunk(jnp.asarray(sensor_points(self.n_sensors)[:, None], F32))  # (n_s, m)
        return b @ t.T + self.bias[...]


class DeepONetLSTM(nnx.Module):
    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.encoder = DeepONetEncoder(cfg, rngs=rngs)
        self.embed = MLP(cfg.n_sensors, cfg.width, cfg.embed_depth, cfg.d_lam, rngs=rngs)
        self.lstm = LSTMCell(cfg.d_lam, cfg.lstm_hidden, zero_preserving=cfg.zero_preserving,
                             rngs=rngs)
        self.q = MLP(cfg.lstm_hidden, cfg.q_width, cfg.q_depth, 1, rngs=rngs,
                     out_bias=not cfg.zero_preserving)  # a bias would cancel in Q(h) - Q(0)
        self.zero_preserving = cfg.zero_preserving

    def _out(self, h):
        U = self.q(h)[..., 0]
        if self.zero_preserving:
            U = U - self.q(jnp.zeros((1, h.shape[-1]), F32))[0, 0]
        return U

    def encode(self, lam):
        """lam (..., n_sensors) normalised -> z_lam (..., d_lam)."""
        return self.embed(self.encoder(lam))

    def init_state(self, lam):
        """Controller memory for the one-sample path: (gate constants, zero carry)."""
        gz = self.lstm.const_gates(self.encode(lam))
        return gz, self.lstm.zero_carry(gz.shape[:-1])

    def step(self, state, p):
        """One sample: state from ``init_state``, p (...,) -> (state, U (...,))."""
        gz, carry = state
        carry, h = self.lstm.step(gz, carry, p)
        return (gz, carry), self._out(h)

    def __call__(self, lam, p):
        """Whole sequences: lam (..., n_sensors), p (..., T) -> U (..., T)."""
        gz = self.lstm.const_gates(self.encode(lam))
        hs = self.lstm.scan(gz, p)
        return self._out(hs)


class DeepONet(nnx.Module):
    """Memoryless ablation: U_j = sum_k B_k(lam) T_k(p_j) + b0 (with ``zero_preserving``:
    T_k(p) - T_k(0) and no b0, so that p = 0 gives U = 0)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.branch = MLP(cfg.n_sensors, cfg.width, cfg.depth, cfg.m, rngs=rngs)
        # with zero_preserving the trunk's output bias would cancel in T(p) - T(0)
        self.trunk = MLP(1, cfg.width, cfg.depth, cfg.m, rngs=rngs,
                         out_bias=not cfg.zero_preserving)
        self.zero_preserving = cfg.zero_preserving
        if not cfg.zero_preserving:
            self.bias = nnx.Param(jnp.zeros((), F32))

    def _bias(self):
        return 0.0 if self.zero_preserving else self.bias[...]

    def init_state(self, lam):
        return self.branch(lam)

    def _trunk(self, p):
        t = self.trunk(jnp.asarray(p, F32)[..., None])
        if self.zero_preserving:  # U(lam, p = 0) = 0 exactly
            t = t - self.trunk(jnp.zeros((1,), F32))
        return t

    def step(self, state, p):
        return state, jnp.sum(state * self._trunk(p), axis=-1) + self._bias()

    def __call__(self, lam, p):
        b = self.branch(lam)[..., None, :]  # (..., 1, m)
        return jnp.sum(b * self._trunk(p), axis=-1) + self._bias()


MIN_DECAY = 1e-4  # per sample: the filter bank's default slowest possible decay


class ModalFilterBank(nnx.Module):
    """K stable complex modes shared by every lam: h_kj = lam_k h_k,j-1 + |1 - lam_k| p_j.

    lam_k = exp(-(exp(a_k) + m) + i theta_k) per sample, so |lam_k| <= exp(-m) < 1 in
    float32 too, whatever a_k, theta_k: the filter bank is stable by construction.  The floor
    m (``ModelConfig.lti_min_decay``) is 1e-4 by default, 0.2 s^-1 at 0.5 ms, far below the
    slowest compensator pole; a floor near that pole (4e-3 = 8 s^-1 at 0.5 ms) keeps the
    bank from the slow, lightly damped modes that the fit never pays for (the data's p
    decays at pi^2 s^-1) and that the closed loop then keeps as its slowest modes.  The gain
    |1 - lam_k| gives every mode unit gain at zero frequency.  Initialised with per-sample
    decay rates exp(a_k) log-uniform in [1e-3, 1] and frequencies uniform in [0, 0.2] rad per
    sample (at 0.5 ms: 2 to 2000 s^-1, 0 to 400 rad/s), a range that covers the
    observer-based compensator's slowest poles (about -10 to -36 s^-1 at 15 to 52 rad/s,
    ``experiments/compensator_poles.py``)."""

    def __init__(self, n_modes: int, *, min_decay: float = MIN_DECAY, rngs: nnx.Rngs):
        K = n_modes
        self.min_decay = float(min_decay)
        u = (jnp.arange(K, dtype=F32) + 0.5) / K
        self.log_decay = nnx.Param(jnp.log(1e-3) + u * (jnp.log(1.0) - jnp.log(1e-3)))
        self.theta = nnx.Param(0.2 * jax.random.uniform(rngs.params(), (K,), F32))
        self.n_modes = K

    def poles(self):
        """(log lam_k complex64 (K,), input gain |1 - lam_k| float32 (K,))."""
        log_l = -(jnp.exp(self.log_decay[...]) + self.min_decay) + 1j * self.theta[...]
        return log_l.astype(jnp.complex64), jnp.abs(1.0 - jnp.exp(log_l)).astype(F32)

    def impulse(self, n_t: int):
        """Response of each mode to a unit p at sample 0: (K, n_t) complex64; the recursion's
        to float32 tolerance (computed as gain * exp(n log lam), which is the more accurate of
        the two: 2.4e-7 relative over 4001 samples, the recursion 2.8e-6)."""
        log_l, gain = self.poles()
        n = jnp.arange(n_t, dtype=F32)
        return gain[:, None] * jnp.exp(log_l[:, None] * n[None, :])


class DeepONetLTI(nnx.Module):
    """DeepONet encoder of lam + a linear time-invariant memory of p (``deeponet-lti``).

    For every lam the output-feedback operator p -> U is linear and time invariant (the
    observer-based compensator), and it is stable (``experiments/compensator_poles.py``).
    This model has exactly that structure: a shared bank of K stable complex modes
    (``ModalFilterBank``, K = ``cfg.lstm_hidden``) filters p, and the lam branch gives the
    residues and the direct term::

        z = E(D(lam))                              as in DeepONet-LSTM
        (r_1..r_K, d) = R(z)                       residues (complex) and feedthrough
        U_j = sum_k Re(r_k h_kj) + d p_j           h from ModalFilterBank

    ``cfg.lti_first_weight`` w multiplies the first sample p_0 (in both paths).  The exact
    law is a convolution integral from t = 0, int_0^t k(t - s) p(s) ds, and p jumps at t = 0
    (p(0) = u0'(0) with the observer at rest); a sum over the samples with a fixed kernel
    gives p_0 the full weight of an interior sample, where the trapezoid rule gives it half,
    an error 1/2 dt k(t_j) p_0 that lasts as long as the kernel.  w = 0.5 removes it.

    It is a DeepONet whose trunk is the filter bank's state: U is linear in p for every lam,
    so p = 0 gives U = 0 exactly and the response to a measurement the training data never
    showed is the same impulse response that fits the data.  The whole-sequence path is one
    causal convolution per sequence with the impulse response sum_k Re(r_k g_k lam_k^n) + d
    delta_n (FFT, O(T log T)); the one-sample path runs the recursion.  The two agree to
    float32 tolerance."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.encoder = DeepONetEncoder(cfg, rngs=rngs)
        self.embed = MLP(cfg.n_sensors, cfg.width, cfg.embed_depth, cfg.d_lam, rngs=rngs)
        self.bank = ModalFilterBank(cfg.lstm_hidden, min_decay=cfg.lti_min_decay, rngs=rngs)
        self.r = MLP(cfg.d_lam, cfg.q_width, cfg.q_depth, 2 * cfg.lstm_hidden + 1, rngs=rngs)
        self.first_weight = float(cfg.lti_first_weight)
        last = self.r.layers[-1]
        last.kernel[...] = 0.1 * last.kernel[...]  # start near U = 0

    def encode(self, lam):
        return self.embed(self.encoder(lam))

    def _residues(self, lam):
        """(r (..., K) complex64, d (...,) float32) for normalised lam (..., n_sensors)."""
        out = self.r(self.encode(lam))
        K = self.bank.n_modes
        return (out[..., :K] + 1j * out[..., K : 2 * K]).astype(jnp.complex64), out[..., 2 * K]

    def init_state(self, lam):
        """(residues, feedthrough, filter states, weight of the next sample)."""
        r, d = self._residues(lam)
        w = jnp.full(d.shape, self.first_weight, F32)
        return r, d, jnp.zeros(r.shape, jnp.complex64), w

    def step(self, state, p):
        r, d, h, w = state
        p = w * jnp.asarray(p, F32)
        log_l, gain = self.bank.poles()
        h = jnp.exp(log_l) * h + gain * p[..., None]
        U = jnp.sum(jnp.real(r * h), axis=-1) + d * p
        return (r, d, h, jnp.ones_like(w)), U

    def impulse_response(self, lam, n_t: int):
        """(..., n_t) float32 per lam: the convolution kernel, U for a unit p at one sample
        and zero elsewhere (the first sample p_0 enters times ``first_weight``)."""
        r, d = self._residues(lam)
        g = self.bank.impulse(n_t)  # (K, n_t)
        kern = jnp.real(r) @ jnp.real(g) - jnp.imag(r) @ jnp.imag(g)
        return kern.at[..., 0].add(d)

    def __call__(self, lam, p):
        p = jnp.asarray(p, F32)
        if self.first_weight != 1.0:
            p = p.at[..., 0].multiply(self.first_weight)
        n_t = p.shape[-1]
        kern = self.impulse_response(lam, n_t)
        n_fft = 1 << int(np.ceil(np.log2(2 * n_t)))
        U = jnp.fft.irfft(jnp.fft.rfft(kern, n_fft) * jnp.fft.rfft(p, n_fft), n_fft)
        return U[..., :n_t].astype(F32)


_CLASSES = {ModelKind.DEEPONET_LSTM: DeepONetLSTM, ModelKind.DEEPONET: DeepONet,
            ModelKind.DEEPONET_LTI: DeepONetLTI}


def build_model(cfg: ModelConfig, kind: ModelKind | str, *, key: jax.Array) -> nnx.Module:
    """A freshly initialised model (float32 parameters) from an explicit PRNG key."""
    kind = model_kind(kind)
    check_model_config(cfg)
    return _CLASSES[kind](cfg, rngs=nnx.Rngs(params=key))


@functools.lru_cache(maxsize=32)
def _jitted_init(cfg: ModelConfig, kind: ModelKind):
    return jax.jit(lambda key: nnx.split(_CLASSES[kind](cfg, rngs=nnx.Rngs(params=key)),
                                         nnx.Param)[1])


def init_params(cfg: ModelConfig, kind: ModelKind | str, *, key: jax.Array) -> Split:
    """(graphdef, freshly initialised parameters) like ``split(build_model(...))``, with the
    initialisation compiled once per (cfg, kind) instead of run op by op (much faster)."""
    kind = model_kind(kind)
    check_model_config(cfg)
    return Split(abstract_split(cfg, kind).graphdef, _jitted_init(cfg, kind)(key))


def check_model_config(cfg: ModelConfig) -> None:
    for name in ("n_sensors", "width", "m", "d_lam", "lstm_hidden", "q_width"):
        v = getattr(cfg, name)
        if not (isinstance(v, int) and v >= 1):
            raise UserError(f"model.{name} must be a positive integer, got {v!r}")
    for name in ("depth", "embed_depth", "q_depth"):
        v = getattr(cfg, name)
        if not (isinstance(v, int) and v >= 0):
            raise UserError(f"model.{name} must be a non-negative integer, got {v!r}")
    if not (isinstance(cfg.lti_min_decay, float) and 0.0 < cfg.lti_min_decay < 1.0):
        raise UserError(f"model.lti_min_decay must be a number in (0, 1) (per sample), got "
                        f"{cfg.lti_min_decay!r}")
    if not (isinstance(cfg.lti_first_weight, float) and 0.0 <= cfg.lti_first_weight <= 1.0):
        raise UserError(f"model.lti_first_weight must be a number in [0, 1], got "
                        f"{cfg.lti_first_weight!r}")
    if cfg.n_sensors < 2:
        raise UserError(f"model.n_sensors must be >= 2, got {cfg.n_sensors}")


class Split(NamedTuple):
    graphdef: nnx.GraphDef  # static, hashable
    params: nnx.State  # every array of the model: the trainable parameters (nnx.Param)


def split(model: nnx.Module) -> Split:
    g, params = nnx.split(model, nnx.Param)
    return Split(g, params)


@functools.lru_cache(maxsize=32)
def abstract_split(cfg: ModelConfig, kind: ModelKind) -> Split:
    """Graph definition and abstract state for (cfg, kind), built without computing."""
    model = nnx.eval_shape(lambda: build_model(cfg, kind, key=jax.random.key(0)))
    return split(model)


def merge(graphdef: nnx.GraphDef, params) -> nnx.Module:
    return nnx.merge(graphdef, params)


def param_counts(model_or_cfg, kind: ModelKind | str | None = None) -> dict:
    """{"total": N, "parts": {top-level submodule: count}} of the trainable parameters."""
    if isinstance(model_or_cfg, ModelConfig):
        params = abstract_split(model_or_cfg, model_kind(kind)).params
    else:
        params = nnx.state(model_or_cfg, nnx.Param)
    parts: dict[str, int] = {}
    for path, leaf in nnx.to_flat_state(params):
        n = int(np.prod(leaf.value.shape)) if hasattr(leaf, "value") else int(np.prod(leaf.shape))
        name = ".".join(str(k) for k in path[:2]) if path[0] == "encoder" else str(path[0])
        parts[name] = parts.get(name, 0) + n
    return {"total": sum(parts.values()), "parts": parts}
