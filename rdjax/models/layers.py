"""Building blocks of the networks (Flax NNX, float32): the MLP, the LSTM cell, the DeepONet
encoder of lam and the sensor grid.

Every layer has ``dtype = param_dtype = float32``; inputs are cast to float32 on entry (the
package enables x64 globally).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rdjax.config import ModelConfig
from rdjax.errors import UserError
from rdjax.numerics.grid import Grid

F32 = jnp.float32


def sensor_points(n_sensors: int) -> np.ndarray:
    """Equispaced sensor coordinates x_i = i/(n_sensors-1) on [0, 1]."""
    return Grid(n_sensors).x


def sensor_matrix(nx: int, n_sensors: int) -> np.ndarray:
    """(n_sensors, nx) float64 matrix taking lam on the nx data grid to the sensor points:
    an exact subsample where the grids nest, linear interpolation otherwise."""
    if n_sensors < 2 or nx < 2:
        raise UserError(f"need >= 2 sensors and grid points, got n_sensors={n_sensors}, nx={nx}")
    xs = sensor_points(n_sensors)
    xg = Grid(nx).x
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

    def delta(self, x):
        """MLP(x) - MLP(0), with the relative precision of x however small x is.

        Subtracting two float32 evaluations loses everything below eps * |MLP(0)|: for an
        input of 1e-7 the difference is rounding noise, a floor under which a closed loop
        that feeds on it cannot decay.  Here each layer carries the activation a0 at x = 0
        and the increment d separately: W x + b = (W 0 + b) + W x, and, exactly,

            silu(a + e) - silu(a) = e sigma(a + e) + a (sigma(a + e) - sigma(a)),
            sigma(a + e) - sigma(a) = tanh(e/2) (1 - tanh(a/2) tanh((a + e)/2)) / 2,

        so no two nearly equal numbers are ever subtracted.  The output layer's bias cancels."""
        d = jnp.asarray(x, F32)
        a0 = None
        for layer in self.layers[:-1]:
            w, b = layer.kernel[...], layer.bias[...]
            a0 = b if a0 is None else nnx.silu(a0) @ w + b  # pre-activation at x = 0
            e = d @ w
            t0, t1 = jnp.tanh(0.5 * a0), jnp.tanh(0.5 * (a0 + e))
            d = e * jax.nn.sigmoid(a0 + e) + a0 * (0.5 * jnp.tanh(0.5 * e) * (1.0 - t0 * t1))
        return d @ self.layers[-1].kernel[...]


class LSTMCell(nnx.Module):
    """Standard LSTM cell (gates i, f, g, o), input projection split into a constant part
    (the embedding z) and the scalar measurement p.  Forget-gate bias starts at 1.

    ``jump_input``: a second scalar input r_j with its own weights (zero at the start), the
    homogeneous DeepONet-LSTM's log scale jumps; the cell state c is multiplied by exp(-r_j)
    before sample j, so that it stays in the units of the current scale.

    ``zero_preserving``: the cell candidate g sees only [p, h] (no z weights, no bias), so a
    zero measurement history leaves the state at exactly zero whatever z_lam does to the
    gates i, f, o.  With the output taken as Q(h) - Q(0) the network then maps p = 0 to U = 0
    exactly, as the (linear) output-feedback operator does: no learned offset remains for the
    closed loop to integrate late in the horizon."""

    def __init__(self, d_const: int, hidden: int, *, zero_preserving: bool = False,
                 min_decay: float = 0.0, jump_input: bool = False, rngs: nnx.Rngs):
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
        if jump_input:  # a second scalar input r (the homogeneous LSTM's scale jumps), from 0
            self.w_r = nnx.Param(jnp.zeros((4 * H,), F32))
        self.jump_input = jump_input
        self.hidden = H
        self.zero_preserving = zero_preserving
        # the forget gate's ceiling exp(-min_decay) (ModelConfig.lstm_min_decay): 1 is the
        # paper's cell, whose saturated forget gates can hold a memory that never fades
        self.forget_max = float(np.exp(-min_decay))

    def const_gates(self, z):
        """W_z z + b: the time-invariant part of the gate pre-activations (..., 4H)."""
        gz = jnp.asarray(z, F32) @ self.w_z[...] + self.b[...]
        if self.zero_preserving:
            H = self.hidden
            zero = jnp.zeros((*gz.shape[:-1], H), F32)
            gz = jnp.concatenate([gz[..., : 2 * H], zero, gz[..., 2 * H :]], axis=-1)
        return gz

    def _cell(self, w_p, w_h, gz, carry, p, r=None):
        c, h = carry
        gates = gz + p[..., None] * w_p + h @ w_h
        if r is not None:
            c = c * jnp.exp(-r)[..., None]
            gates = gates + r[..., None] * self.w_r[...]
        i, f, g, o = jnp.split(gates, 4, axis=-1)
        forget = jax.nn.sigmoid(f)
        if self.forget_max < 1.0:
            forget = self.forget_max * forget
        c = forget * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), h

    def step(self, gz, carry, p, r=None):
        """One sample p (...,) (and, with jump_input, r (...,)) -> (carry, h)."""
        return self._cell(self.w_p[...], self.w_h[...], gz, carry, jnp.asarray(p, F32),
                          None if r is None else jnp.asarray(r, F32))

    def scan(self, gz, p_seq, r_seq=None):
        """gz (..., 4H); p_seq (..., T) (and, with jump_input, r_seq (..., T)) -> h (..., T, H)
        from the zero state."""
        w_p, w_h = self.w_p[...], self.w_h[...]
        carry0 = self.zero_carry(gz.shape[:-1])
        ps = jnp.moveaxis(jnp.asarray(p_seq, F32), -1, 0)
        if r_seq is None:
            _, hs = jax.lax.scan(lambda cr, p: self._cell(w_p, w_h, gz, cr, p), carry0, ps)
        else:
            rs = jnp.moveaxis(jnp.asarray(r_seq, F32), -1, 0)
            _, hs = jax.lax.scan(lambda cr, pr: self._cell(w_p, w_h, gz, cr, *pr), carry0,
                                 (ps, rs))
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
