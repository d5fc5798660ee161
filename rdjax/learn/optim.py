"""The one optimiser factory of rdjax: clipped AdamW on a warm-up + cosine schedule, with
optional per-leaf step scales (``leaf_scale``), as optax transforms.

Every stage that changes weights builds its optimiser here, from its own config section:

    supervised training   ``for_training(cfg.train, steps_per_epoch, epochs)``
    closed-loop fine-tune ``for_finetuning(net, cfg.finetune)`` (the DeepONet-LTI's log decay
                          rates step at ``lr_decay_scale`` x the rest)
    kernel operator       ``for_kernel_operator(cfg.kernel_op, steps_per_epoch)``
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from rdjax.config import FinetuneConfig, KernelOperatorConfig, TrainConfig


def steps_per_epoch(n_train: int, batch_size: int) -> int:
    return max(1, n_train // batch_size)


def warmup_cosine(lr: float, *, total: int, warmup: int = 0, init_frac: float = 1.0,
                  end_frac: float = 0.0) -> optax.Schedule:
    """Linear from init_frac * lr to lr over ``warmup`` steps, then cosine to end_frac * lr at
    step ``total``."""
    return optax.warmup_cosine_decay_schedule(init_value=init_frac * lr, peak_value=lr,
                                              warmup_steps=warmup, decay_steps=total,
                                              end_value=lr * end_frac)


def make_optimizer(schedule, *, clip_norm: float, weight_decay: float = 0.0,
                   leaf_scale=None) -> optax.GradientTransformation:
    """Global-norm clipping, AdamW on ``schedule`` (plain Adam at weight_decay = 0: adding
    0 x params changes no update), then ``leaf_scale`` (an optax transform scaling some
    leaves' steps) where given."""
    parts = [optax.clip_by_global_norm(clip_norm),
             optax.adamw(schedule, weight_decay=weight_decay)]
    if leaf_scale is not None:
        parts.append(leaf_scale)
    return optax.chain(*parts)


def for_training(t: TrainConfig, n_steps_epoch: int, epochs: int):
    """(tx, schedule) of supervised training: warm-up from 1 % of train.lr over
    train.warmup_epochs, cosine to train.lr_final_frac of it."""
    total = max(1, epochs * n_steps_epoch)
    warm = min(max(0, t.warmup_epochs * n_steps_epoch), total - 1)
    sched = warmup_cosine(t.lr, total=total, warmup=warm, init_frac=1e-2 if warm else 1.0,
                          end_frac=t.lr_final_frac)
    return make_optimizer(sched, clip_norm=t.clip_norm, weight_decay=t.weight_decay), sched


def for_finetuning(net, fc: FinetuneConfig):
    """Fine-tuning: a linear warm-up from 0 (a fresh Adam moves every weight by ~lr from the
    first step, which destabilised an already fine-tuned paper model within 25 steps: val
    norm u(T) 7e-5 -> 6e13), cosine to fc.lr_end_frac x fc.lr; the bank's log decay rates step at
    fc.lr_decay_scale x the rest."""
    warm = max(1, min(50, fc.steps // 10))
    sched = warmup_cosine(fc.lr, total=max(fc.steps, warm + 1), warmup=warm, init_frac=0.0,
                          end_frac=fc.lr_end_frac)
    return make_optimizer(sched, clip_norm=fc.clip_norm,
                          leaf_scale=decay_step_scale(net, fc.lr_decay_scale))


def for_kernel_operator(kc: KernelOperatorConfig, n_steps_epoch: int):
    """The kernel operator: cosine from kc.lr to 1 % of it over all epochs, clipped at 1."""
    sched = warmup_cosine(kc.lr, total=kc.epochs * n_steps_epoch, end_frac=0.01)
    return make_optimizer(sched, clip_norm=1.0)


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
