"""DeepONet-LSTM (paper section IV), the memoryless DeepONet ablation and the DeepONet-LTI (a
lam-conditioned linear time-invariant memory of p, ``DeepONetLTI``), in Flax NNX, float32.

Both models work in *normalised* units (see ``rdjax.models.normaliser.Normaliser``): ``lam`` is the
reaction coefficient at the ``n_sensors`` sensor points, standardised; ``p`` and the output
``U`` are the scaled measurement and control.

DeepONet-LSTM::

    b = B(lam) in R^m          branch MLP on lam at the sensors
    t_i = T(x_i) in R^m        trunk MLP on each sensor coordinate x_i
    eta_i = sum_k b_k t_ik + b0            eta in R^{n_sensors}   (DeepONet encoder D)
    z = E(eta) in R^{d_lam}                embedding MLP (time invariant)
    (c_j, h_j) = LSTM([z, w_j p_j], (c_{j-1}, h_{j-1})),  (c_{-1}, h_{-1}) = 0
    U_j = Q(h_j)                           output MLP

Homogeneous (``cfg.homogeneous``): with m_j the running peak of |w_j p_j| and s_j = sign x m_j
(the sign of the first nonzero sample), the cell reads [z, p_j / s_j, log(m_j / m_{j-1})], its
state c is multiplied by m_{j-1} / m_j when the peak grows, and U_j = s_j Q(h_j): a history
times a gives U times a exactly (``_rescale``), as the exact law's U is linear in u0.

w_0 = ``cfg.first_weight`` (1, the paper's cell, by default) and w_j = 1 after: the first
sample's weight, as in the DeepONet-LTI (issue #24: the loop at nu = 6.5 is most sensitive to
the network's answer to p_0 = u0'(0), which arrives with the observer at rest).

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

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rdjax.config import ModelConfig
from rdjax.models.layers import F32, MLP, DeepONetEncoder, LSTMCell


class DeepONetLSTM(nnx.Module):
    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.encoder = DeepONetEncoder(cfg, rngs=rngs)
        self.embed = MLP(cfg.n_sensors, cfg.width, cfg.embed_depth, cfg.d_lam, rngs=rngs)
        self.lstm = LSTMCell(cfg.d_lam, cfg.lstm_hidden, zero_preserving=cfg.zero_preserving,
                             min_decay=cfg.lstm_min_decay, jump_input=cfg.homogeneous,
                             rngs=rngs)
        self.q = MLP(cfg.lstm_hidden, cfg.q_width, cfg.q_depth, 1, rngs=rngs,
                     out_bias=not cfg.zero_preserving)  # a bias would cancel in Q(h) - Q(0)
        self.zero_preserving = cfg.zero_preserving
        self.precise_zero = cfg.precise_zero
        self.first_weight = float(cfg.first_weight)  # p_0 enters the cell times this
        self.homogeneous = cfg.homogeneous  # the cell reads p / s_j, U = s_j Q(h) (_rescale)

    def _out(self, h):
        if self.zero_preserving and self.precise_zero:  # Q(h) - Q(0), precise (MLP.delta)
            return self.q.delta(h)[..., 0]
        U = self.q(h)[..., 0]
        if self.zero_preserving:
            U = U - self.q(jnp.zeros((1, h.shape[-1]), F32))[0, 0]
        return U

    def encode(self, lam):
        """lam (..., n_sensors) normalised -> z_lam (..., d_lam)."""
        return self.embed(self.encoder(lam))

    def init_state(self, lam):
        """Controller memory for the one-sample path: (gate constants, zero carry, weight of
        the next sample), and for the homogeneous cell the running peak and its sign (0, 0)."""
        gz = self.lstm.const_gates(self.encode(lam))
        w = jnp.full(gz.shape[:-1], self.first_weight, F32)
        carry = self.lstm.zero_carry(gz.shape[:-1])
        if self.homogeneous:
            zero = jnp.zeros(gz.shape[:-1], F32)
            carry = (carry, zero, zero)
        return gz, carry, w

    def step(self, state, p):
        """One sample: state from ``init_state``, p (...,) -> (state, U (...,))."""
        gz, carry, w = state
        carry, U = self._sample(gz, carry, w * jnp.asarray(p, F32))
        return (gz, carry, jnp.ones_like(w)), U

    def _sample(self, gz, carry, p):
        """The cell and output on one (weighted) sample: (carry, U)."""
        if not self.homogeneous:
            carry, h = self.lstm.step(gz, carry, p)
            return carry, self._out(h)
        ch, peak, sign = carry
        peak, sign, q, r, s = _rescale(peak, sign, p)
        ch, h = self.lstm.step(gz, ch, q, r)
        return (ch, peak, sign), s * self._out(h)

    def __call__(self, lam, p):
        """Whole sequences: lam (..., n_sensors), p (..., T) -> U (..., T)."""
        gz = self.lstm.const_gates(self.encode(lam))
        p = jnp.asarray(p, F32)
        if self.first_weight != 1.0:
            p = p.at[..., 0].multiply(self.first_weight)
        if not self.homogeneous:
            return self._out(self.lstm.scan(gz, p))
        q, r, s = _rescale_seq(p)  # the scales of the whole history at once (cummax)
        return s * self._out(self.lstm.scan(gz, q, r))


TINY = 1e-30  # the homogeneous cell's scale below which a history counts as zero


def _rescale(peak, sign, p):
    """The homogeneous DeepONet-LSTM's input map on one sample p (...,): the running peak
    m_j = max(m_{j-1}, |p_j|), the sign of the first nonzero sample, the scale
    s_j = sign max(m_j, TINY), the cell's input q_j = p_j / s_j in [-1, 1] and the log jump
    r_j = log(m_j / m_{j-1}) (0 until a nonzero sample has been seen).  Multiplying every p by
    a != 0 multiplies s by a and leaves q and r unchanged, so U = s Q(h) is linear in a;
    p = 0 throughout gives sign 0 and U = 0.  Returns (peak, sign, q, r, s)."""
    new_peak = jnp.maximum(peak, jnp.abs(p))
    sign = jnp.where(sign == 0, jnp.sign(p), sign)
    return (new_peak, sign) + _scaled(p, new_peak, peak, sign)


def _rescale_seq(p):
    """``_rescale`` over a whole history p (..., T) at once: (q, r, s), each (..., T)."""
    peak = jax.lax.cummax(jnp.abs(p), axis=p.ndim - 1)
    prev = jnp.concatenate([jnp.zeros_like(peak[..., :1]), peak[..., :-1]], axis=-1)
    seen = peak > 0  # a nonzero sample at or before j
    first = jnp.argmax(p != 0, axis=-1)[..., None]  # the first nonzero sample (0 if none)
    sign = jnp.where(seen, jnp.sign(jnp.take_along_axis(p, first, axis=-1)), 0.0)
    return _scaled(p, peak, prev, sign)


def _scaled(p, peak, prev, sign):
    """(q, r, s) of samples p given the running peak m_j (``peak``), m_{j-1} (``prev``) and the
    sign: the scale s = sign max(m_j, TINY), q = p / s (0 while sign = 0) and the log jump
    r = log(m_j / m_{j-1}) (0 until m_{j-1} > TINY), all float32."""
    s = sign * jnp.maximum(peak, TINY)
    q = jnp.where(sign == 0, 0.0, p / jnp.where(sign == 0, 1.0, s))
    r = jnp.where(prev > TINY, jnp.log(jnp.maximum(peak, TINY) / jnp.maximum(prev, TINY)), 0.0)
    return q.astype(F32), r.astype(F32), s.astype(F32)


class DeepONet(nnx.Module):
    """Memoryless ablation: U_j = sum_k B_k(lam) T_k(p_j) + b0 (with ``zero_preserving``:
    T_k(p) - T_k(0) and no b0, so that p = 0 gives U = 0)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.branch = MLP(cfg.n_sensors, cfg.width, cfg.depth, cfg.m, rngs=rngs)
        # with zero_preserving the trunk's output bias would cancel in T(p) - T(0)
        self.trunk = MLP(1, cfg.width, cfg.depth, cfg.m, rngs=rngs,
                         out_bias=not cfg.zero_preserving)
        self.zero_preserving = cfg.zero_preserving
        self.precise_zero = cfg.precise_zero
        if not cfg.zero_preserving:
            self.bias = nnx.Param(jnp.zeros((), F32))

    def _bias(self):
        return 0.0 if self.zero_preserving else self.bias[...]

    def init_state(self, lam):
        return self.branch(lam)

    def _trunk(self, p):
        p = jnp.asarray(p, F32)[..., None]
        if self.zero_preserving and self.precise_zero:  # U(lam, 0) = 0, T(p) - T(0) precise
            return self.trunk.delta(p)
        t = self.trunk(p)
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

    ``cfg.first_weight`` w multiplies the first sample p_0 (in both paths).  The exact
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
        self.first_weight = float(cfg.first_weight)
        last = self.r.layers[-1]
        last.kernel[...] = 0.1 * last.kernel[...]  # start near U = 0

    def encode(self, lam):
        return self.embed(self.encoder(lam))

    def residues(self, lam):
        """(r (..., K) complex64, d (...,) float32) for normalised lam (..., n_sensors)."""
        out = self.r(self.encode(lam))
        K = self.bank.n_modes
        return (out[..., :K] + 1j * out[..., K : 2 * K]).astype(jnp.complex64), out[..., 2 * K]

    def init_state(self, lam):
        """(residues, feedthrough, filter states, weight of the next sample)."""
        r, d = self.residues(lam)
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
        r, d = self.residues(lam)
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
