"""The kernel-operator baseline (Krstic, Bhan & Shi, Automatica 2024): a DeepONet
lam -> (k1, g1), used inside the *exact* observer and control law.

    k1_hat(x_i) = sum_k B^k_k(lam) T_k(x_i) + c_k,   g1_hat(x_i) = sum_k B^g_k(lam) T_k(x_i) + c_g

Branch MLP on lam at the sensor points (standardised with training statistics), one trunk MLP
on x shared by both outputs, targets scaled by their training standard deviation.  In closed
loop the learned gains replace the solved ones in ``simulate_with_gains`` with the backstepping
controller; nothing else changes.  Training: ``rdjax.learn.kernel_operator``.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rdjax.config import KernelOperatorConfig
from rdjax.errors import UserError
from rdjax.models.checkpoint import (
    CHECKPOINT_FORMAT,
    KERNEL_OPERATOR,
    find_checkpoint_root,
    read_meta,
    restore_checkpoint,
    save_model,
)
from rdjax.models.layers import MLP
from rdjax.models.normaliser import KernelNormaliser

F32 = jnp.float32


class KernelDeepONet(nnx.Module):
    def __init__(self, cfg: KernelOperatorConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.branch = MLP(cfg.n_sensors, cfg.width, cfg.depth, 2 * cfg.m, rngs=rngs)
        self.trunk = MLP(1, cfg.width, cfg.depth, cfg.m, rngs=rngs)
        self.bias = nnx.Param(jnp.zeros((2,), F32))

    def __call__(self, lam_n):
        """lam_n (..., n_sensors) normalised -> (k1_n, g1_n) each (..., nx), normalised."""
        x = jnp.linspace(0.0, 1.0, self.cfg.nx, dtype=F32)[:, None]  # float32 trunk input
        t = nnx.silu(self.trunk(x))  # (nx, m)
        b = self.branch(lam_n)  # (..., 2m)
        bk, bg = b[..., : self.cfg.m], b[..., self.cfg.m :]
        return bk @ t.T + self.bias[0], bg @ t.T + self.bias[1]


def predict_gains(graphdef, params, nrm: KernelNormaliser, lam, cfg: KernelOperatorConfig):
    """lam (..., nx) float64 -> (k1_hat, g1_hat) float64 on the nx grid (jittable)."""
    model = nnx.merge(graphdef, params)
    kn, gn = model(nrm.lam(lam))
    return kn.astype(jnp.float64) * nrm.k_scale, gn.astype(jnp.float64) * nrm.g_scale


class TrainedKernelOperator(NamedTuple):
    cfg: KernelOperatorConfig
    graphdef: nnx.GraphDef
    params: nnx.State
    nrm: KernelNormaliser
    history: list
    train_seconds: float

    def gains(self, lam):
        return predict_gains(self.graphdef, self.params, self.nrm, lam, self.cfg)

    @property
    def n_params(self) -> int:
        return int(sum(np.prod(v.shape) for v in jax.tree.leaves(self.params)))


KIND = KERNEL_OPERATOR  # the model record of its checkpoints
DIRNAME = "kernel-operator"  # its default folder under <workdir>/models


def save_kernel_operator(path, op: TrainedKernelOperator, *, extra: dict | None = None) -> None:
    """The kernel operator in rdjax's one checkpoint format (``rdjax.models.checkpoint``):
    its weights, and in the metadata its config, normaliser, training history and ``extra``."""
    meta = {"format": CHECKPOINT_FORMAT, "model": KIND, "epoch": op.cfg.epochs, "step": 0,
            "kernel_op": asdict(op.cfg), "normaliser": _nrm_json(op.nrm),
            "history": op.history, "train_seconds": op.train_seconds, **(extra or {})}
    save_model(path, 0, op.params, meta)


def _nrm_json(nrm: KernelNormaliser) -> dict:
    return {k: np.asarray(v).tolist() for k, v in nrm._asdict().items()}


def load_kernel_operator(path) -> TrainedKernelOperator:
    root = find_checkpoint_root(path)
    got = read_meta(root, "best") or read_meta(root, "latest")
    if got is None:
        raise UserError(f"no checkpoint in {root}")
    meta = got[0]
    if meta.get("model") != KIND:
        raise UserError(f"{path} holds a {meta.get('model')} model, not a kernel operator "
                        f"(train one with `rdjax kernel-operator`)")
    try:
        cfg = KernelOperatorConfig(**meta["kernel_op"])
        nrm = KernelNormaliser(**{k: np.asarray(v) if isinstance(v, list) else float(v)
                                  for k, v in meta["normaliser"].items()})
    except (KeyError, TypeError) as e:
        raise UserError(f"{path}: malformed kernel-operator record ({e})") from None
    graphdef, abstract = nnx.split(
        nnx.eval_shape(lambda: KernelDeepONet(cfg, rngs=nnx.Rngs(params=0))), nnx.Param)
    which = "best" if (root / "best").is_dir() else "latest"
    params = restore_checkpoint(root, which, template=abstract).params
    return TrainedKernelOperator(cfg, graphdef, params, nrm, meta.get("history", []),
                                 float(meta.get("train_seconds", 0.0)))


def describe(op: TrainedKernelOperator) -> str:
    return json.dumps({"params": op.n_params, "train_seconds": round(op.train_seconds, 1)})


def load_checked(path, nx: int):
    """Load a kernel operator and check it fits a grid of nx points (UserError otherwise)."""
    op = load_kernel_operator(path)
    if op.cfg.nx != nx:
        raise UserError(f"kernel operator {path} has nx={op.cfg.nx}; the config needs nx={nx}")
    return op
