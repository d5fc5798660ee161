"""Training of the kernel-operator baseline (``rdjax.models.kernel_operator``) on the per-lam
gains of the data set (train split), validated on the val split.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from rdjax.config import KernelOperatorConfig
from rdjax.errors import UserError
from rdjax.learn.optim import for_kernel_operator
from rdjax.models.kernel_operator import (
    KernelDeepONet,
    TrainedKernelOperator,
)
from rdjax.models.normaliser import fit_kernel_normaliser
from rdjax.models.resume import digest, load_resume, save_resume


def train_kernel_operator(
    lam_tr, k1_tr, g1_tr, lam_va, k1_va, g1_va, *, cfg: KernelOperatorConfig, progress=None,
    resume=None, log=None,
) -> TrainedKernelOperator:
    """Fit on per-lam gains (arrays (L, nx), float64).  Relative L2 losses on both gains.

    ``resume``: a resume state's path (rdjax.models.resume), written every
    ``cfg.resume_every`` epochs (weights, optimiser state, epoch, history) and, where it exists
    and belongs to this run (the same settings and gains), continued from, with ``log("resumed
    from epoch N ...")``; epoch ep shuffles with fold_in(key, ep), so a killed run rerun ends
    with the weights and history of an uninterrupted one.  The caller deletes it once it has
    written the result."""
    lam_tr, lam_va = np.asarray(lam_tr), np.asarray(lam_va)
    nrm = fit_kernel_normaliser(lam_tr, k1_tr, g1_tr, n_sensors=cfg.n_sensors)
    key = jax.random.key(cfg.seed)
    k_init, k_shuf = jax.random.split(key)
    model = KernelDeepONet(cfg, rngs=nnx.Rngs(params=k_init))
    graphdef, params = nnx.split(model, nnx.Param)

    def prep(lam, k1, g1):
        ln = nrm.lam(lam, xp=np)
        return ln, (k1 / nrm.k_scale).astype(np.float32), (g1 / nrm.g_scale).astype(np.float32)

    tr = tuple(map(jnp.asarray, prep(lam_tr, np.asarray(k1_tr), np.asarray(g1_tr))))
    va = tuple(map(jnp.asarray, prep(lam_va, np.asarray(k1_va), np.asarray(g1_va))))
    n = tr[0].shape[0]
    bs = min(cfg.batch_size, n)
    steps_per_epoch = max(1, n // bs)
    tx = for_kernel_operator(cfg, steps_per_epoch)
    opt = tx.init(params)

    def loss_fn(params, ln, kn, gn):
        pk, pg = nnx.merge(graphdef, params)(ln)
        return jnp.mean((pk - kn) ** 2) + jnp.mean((pg - gn) ** 2)

    @jax.jit
    def epoch(params, opt, key):
        perm = jax.random.permutation(key, n)[: steps_per_epoch * bs].reshape(steps_per_epoch, bs)

        def step(carry, idx):
            params, opt = carry
            loss, g = jax.value_and_grad(loss_fn)(params, tr[0][idx], tr[1][idx], tr[2][idx])
            upd, opt = tx.update(g, opt, params)
            return (optax.apply_updates(params, upd), opt), loss

        (params, opt), losses = jax.lax.scan(step, (params, opt), perm)
        return params, opt, jnp.mean(losses), loss_fn(params, *va)

    history, start, elapsed = [], 0, 0.0
    ident = {"kernel_op": {k: v for k, v in asdict(cfg).items() if k != "resume_every"},
             "inputs": digest(lam_tr, k1_tr, g1_tr, lam_va, k1_va, g1_va)} if resume else None
    got = load_resume(resume, templates={"params": params, "opt": opt},
                      identity=ident) if resume else None
    if got is not None:
        trees, rec = got
        params, opt = trees["params"], trees["opt"]
        history, start, elapsed = rec["history"], int(rec["epoch"]), float(rec["seconds"])
        if log:
            log(f"resumed from epoch {start} of {cfg.epochs} ({resume})")
    t0 = time.perf_counter() - elapsed
    for ep in range(start, cfg.epochs):
        params, opt, ltr, lva = epoch(params, opt, jax.random.fold_in(k_shuf, ep))
        if ep % 50 == 0 or ep == cfg.epochs - 1:
            rec = {"epoch": ep, "train_loss": float(ltr), "val_loss": float(lva)}
            history.append(rec)
            if not np.isfinite(rec["train_loss"]):
                raise UserError(f"kernel operator training diverged at epoch {ep} (loss {ltr})")
            if progress is not None:
                progress(rec)
        if resume and (ep + 1) % cfg.resume_every == 0 and ep + 1 < cfg.epochs:
            save_resume(resume, trees={"params": params, "opt": opt},
                        record={"identity": ident, "epoch": ep + 1, "history": history,
                                "seconds": time.perf_counter() - t0})
    return TrainedKernelOperator(cfg, graphdef, params, nrm, history, time.perf_counter() - t0)


def unique_lams(ts):
    """(lam, k1, g1) once per distinct lam of a split (arrays (L, nx))."""
    _, first = np.unique(np.asarray(ts.lam_id), return_index=True)
    return ts.lam[first], ts.k1[first], ts.g1[first]


def relative_errors(pred, ref) -> np.ndarray:
    """max_x |pred - ref| / max_x |ref| per row."""
    return np.max(np.abs(pred - ref), -1) / np.max(np.abs(ref), -1)
