"""
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from rdjax.config import Config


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


def decay_step_scale(net, factor: float):
    """optax transform multiplying the updates of the filter bank's log decay rates
    (``bank.log_decay``, the DeepONet-LTI's) by ``factor``; the identity for other networks
    or factor 1."""
    if factor == 1.0:
        return optax.identity()

    def is_decay(path):
        keys = [getattr(k, "key", getattr(k, "name", None)) for k in path]
        return "bank" in keys and "log_decay" in keys

    mult = jax.tree_util.tree_map_with_path(
        lambda path, leaf: jnp.asarray(factor if is_decay(path) else 1.0, leaf.dtype), net)
    return optax.stateless(lambda updates, params=None: jax.tree.map(jnp.multiply, updates, mult))
