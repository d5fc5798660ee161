"""Exact data augmentation: for a fixed lam the output-feedback operator p -> U is linear, so
combinations and rescalings of recorded pairs are recorded pairs too.
"""

from __future__ import annotations

import numpy as np

from rdjax.models.normaliser import NormSeq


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
