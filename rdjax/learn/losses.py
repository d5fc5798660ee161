"""Supervised losses (paper eqs. for L_U, L_dU, L_amp) and their sample and sequence weights.

All in the normalised units of ``rdjax.models.normaliser``, averaged over the sequences of a
batch and the samples of each sequence:

    L_U   = mean_{i,k} (U~N_ik - U~_ik)^2
    L_dU  = mean_{i,k>=1} (U~N_ik - U~N_i,k-1)^2
    L_amp = mean_{i,k} U~N_ik^2
    L_mod = L_U + alpha L_dU + beta L_amp          (MSE model: alpha = beta = 0)
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rdjax.config import Config
from rdjax.models.registry import LossKind


def loss_weights(cfg: Config, loss: LossKind) -> tuple[float, float]:
    """(alpha, beta) of L_mod; (0, 0) for the MSE model."""
    return (cfg.train.alpha, cfg.train.beta) if loss is LossKind.MOD else (0.0, 0.0)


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
