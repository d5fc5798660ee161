"""Training sequences: the data set's closed loops at the controller's sample period.

``subsample`` turns the stored (lam, p, U) at the data period into ``Sequences`` at
``train.stride`` times that period, with the targets a model is trained on (``target_options``:
U(t_j), the hold-interval mean, or U half a period ahead).  ``ClosedLoopCases`` are validation
cases run in closed loop by the learned controllers (``rdjax.eval.validation``).  ``map_chunks``
runs a jitted function over many rows in fixed-size chunks (one compilation).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.config import Config
from rdjax.data.sampling import initial_condition
from rdjax.data.store import load_split
from rdjax.errors import UserError


class Sequences(NamedTuple):
    """Sequences at the controller sample period, physical units (float64 numpy)."""

    lam: np.ndarray  # (N, nx) on the data grid
    p: np.ndarray  # (N, T)
    U: np.ndarray  # (N, T)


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
    backstepping fed the samples of p at 0.5 ms (``rdjax.numerics.digital``), the same lead taken by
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


def lam_groups(lam) -> list[np.ndarray]:
    """For each sequence, the indices of all sequences sharing its lam (rows equal)."""
    _, inv = np.unique(np.asarray(lam), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    members = [np.flatnonzero(inv == g) for g in range(inv.max() + 1)]
    return [members[g] for g in inv]


def load_sequences(workdir, cfg: Config, split_name: str) -> Sequences:
    """One split of the data stage's output, subsampled by train.stride."""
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
    ts = load_split(workdir, cfg, "val")
    idx = np.unique(np.linspace(0, ts.lam.shape[0] - 1, min(n, ts.lam.shape[0])).astype(int))
    u0 = np.asarray(initial_condition(ts.u0_coeffs[idx], ts.x))
    cases = ClosedLoopCases(ts.lam[idx], ts.k1[idx], ts.g1[idx], u0, ts.U[idx])
    S = float(cfg.train.scale_max)
    if S > 1.0:
        cases = ClosedLoopCases(*(np.concatenate([a, a * c]) for a, c in zip(
            cases, (1.0, 1.0, 1.0, S, S), strict=True)))
    return cases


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
