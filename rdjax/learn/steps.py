"""The jitted training and evaluation steps of supervised training.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from rdjax.learn.losses import early_weight, late_weight, loss_terms
from rdjax.learn.optim import for_training
from rdjax.learn.sharding import data_mesh, put_sharded
from rdjax.models.normaliser import NormSeq


def make_steps(graphdef, tx, *, alpha: float, beta: float, mesh, rel_weight: float = 0.0,
               time_w=None, terms_fn=loss_terms):
    """Jitted train and evaluation steps: params replicated, batches sharded on 'data'.

    The objective weighs sequences by w (``seq_weights``) and, with ``time_w`` (n_t,), the
    samples of the L_U term; the reported terms are the plain unweighted losses."""
    repl = NamedSharding(mesh, P())
    tw = None if time_w is None else np.asarray(time_w, np.float32)

    def loss_fn(params, lam, p, U, w):
        pred = nnx.merge(graphdef, params)(lam, p)
        terms = terms_fn(pred, U, (w > 0).astype(pred.dtype), alpha=alpha, beta=beta)
        if rel_weight == 0 and tw is None:
            return terms["total"], terms
        obj = terms_fn(pred, U, w, alpha=alpha, beta=beta)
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
def steps_for(graphdef, train_cfg, spe, n_epochs, alpha, beta, devices, loss_fn, dt, n_t):
    """Optimiser and jitted steps, reused by later calls with the same setting (one
    compilation per shape); ``loss_fn`` is part of the key so that a replaced
    ``loss_terms`` (tests) is picked up."""
    tx, sched = for_training(train_cfg, spe, n_epochs)
    tw = None
    if train_cfg.early_weight > 0:
        tw = early_weight(n_t, dt, train_cfg.early_weight, train_cfg.early_tau)
    if train_cfg.late_rate > 0:
        lw = late_weight(n_t, dt, train_cfg.late_rate, train_cfg.late_cap)
        tw = lw if tw is None else (tw * lw / np.mean(tw * lw)).astype(np.float32)
    train_step, eval_step = make_steps(graphdef, tx, alpha=alpha, beta=beta,
                                       mesh=data_mesh(devices), rel_weight=train_cfg.rel_weight,
                                       time_w=tw, terms_fn=loss_fn)
    return tx, sched, train_step, eval_step


@functools.lru_cache(maxsize=16)
def jit_init(tx):
    return jax.jit(tx.init)


def evaluate(eval_step, params, data: NormSeq, *, batch: int, mesh) -> dict:
    """Losses over a whole split, in fixed-size padded chunks (one compilation)."""
    n = data.p.shape[0]
    sums = {}
    for s in range(0, n, batch):
        idx = np.arange(s, min(s + batch, n))
        pad = batch - len(idx)
        sel = np.concatenate([idx, np.zeros(pad, int)])
        w = np.concatenate([np.ones(len(idx)), np.zeros(pad)]).astype(np.float32)
        terms = eval_step(params, *put_sharded(mesh, data.lam[sel], data.p[sel], data.U[sel], w))
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(idx)
    return {k: v / n for k, v in sums.items()}
