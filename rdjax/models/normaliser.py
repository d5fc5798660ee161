"""The normaliser: training-split statistics that travel with every model.

The networks see and produce *normalised* quantities, computed from the training split only
and stored with every checkpoint (``Normaliser``):

    lam~ = (S lam - mean_i) / std                  S: data grid -> sensors; per-sensor mean,
                                                   one global std (lam(1) = 50 for every nu)
    p~_j = p_j w_j / s_p,   U~_j = U_j w_j / s_U,  t_j = j dt,  dt = stride * dt_sample

p and U are scaled, never centred, so that a zero measurement history maps to zero.  The time
weight w_j (``time_weight``, ``TrainConfig.norm_floor``) is 1 for norm_floor = 1 (the paper's
plain normalisation); smaller floors undo the e^{-pi^2 t} decay of the training envelope down
to that fraction of its peak.  s_p and s_U are the training-set RMS of the weighted signals.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.data.sequences import Sequences
from rdjax.errors import UserError
from rdjax.models.layers import sensor_matrix

F32 = jnp.float32


def standardise_lam(lam_grid, mean, std, *, xp=jnp):
    """lam on the data grid (..., nx) -> (S lam - mean) / std at the len(mean) sensor points,
    float32, with S = ``sensor_matrix``: the lam input of every network (the DeepONet
    encoders and the kernel operator).  ``xp=np`` computes it in numpy."""
    lam_grid = xp.asarray(lam_grid, xp.float64)
    S = sensor_matrix(lam_grid.shape[-1], np.shape(mean)[-1])
    return ((lam_grid @ xp.asarray(S.T) - mean) / std).astype(xp.float32)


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
        return standardise_lam(lam_grid, self.lam_mean, self.lam_std)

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


class NormSeq(NamedTuple):
    lam: np.ndarray  # (N, n_s) float32
    p: np.ndarray  # (N, T) float32
    U: np.ndarray  # (N, T) float32


def normalise(nrm: Normaliser, s: Sequences) -> NormSeq:
    j = np.arange(s.p.shape[-1])
    return NormSeq(
        np.asarray(nrm.lam(s.lam)), np.asarray(nrm.p(s.p, j)), np.asarray(nrm.U(s.U, j))
    )


class KernelNormaliser(NamedTuple):
    """The kernel operator's statistics (training split): lam standardised as the networks'
    is but with a per-sensor std, and k1, g1 scaled by their standard deviations."""

    lam_mean: np.ndarray  # (n_sensors,)
    lam_std: np.ndarray  # (n_sensors,)
    k_scale: float
    g_scale: float

    def lam(self, lam_grid, *, xp=jnp):
        return standardise_lam(lam_grid, self.lam_mean, self.lam_std, xp=xp)


def fit_kernel_normaliser(lam, k1, g1, *, n_sensors: int) -> KernelNormaliser:
    """KernelNormaliser of per-lam gains (arrays (L, nx), float64)."""
    lam = np.asarray(lam, np.float64)
    s = lam @ sensor_matrix(lam.shape[-1], n_sensors).T
    return KernelNormaliser(lam_mean=s.mean(0), lam_std=s.std(0) + 1e-6,
                            k_scale=float(np.std(k1)) + 1e-12, g_scale=float(np.std(g1)) + 1e-12)
