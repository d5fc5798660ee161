"""The kernel-operator baseline (Krstic, Bhan & Shi, Automatica 2024): a DeepONet
lam -> (k1, g1), used inside the *exact* observer and control law.

    k1_hat(x_i) = sum_k B^k_k(lam) T_k(x_i) + c_k,   g1_hat(x_i) = sum_k B^g_k(lam) T_k(x_i) + c_g

Branch MLP on lam at the sensor points (standardised with training statistics), one trunk MLP
on x shared by both outputs, targets scaled by their training standard deviation.  Trained on
the per-lam gains of the data set (train split), validated on the val split.  In closed loop
the learned gains replace the solved ones in ``rdjax.simulate.simulate_with_gains`` with the
backstepping controller; nothing else changes.  Parameters are stored as a flat .npz (no
pickle) beside a JSON file with the config and normaliser.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from rdjax.errors import UserError
from rdjax.io import atomic_save_npz, atomic_write_json, load_json, load_npz
from rdjax.model import MLP

F32 = jnp.float32


@dataclass(frozen=True)
class KernelOperatorConfig:
    nx: int = 101
    n_sensors: int = 101
    width: int = 128
    depth: int = 3
    m: int = 64
    epochs: int = 3000
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0


class KernelDeepONet(nnx.Module):
    def __init__(self, cfg: KernelOperatorConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.branch = MLP(cfg.n_sensors, cfg.width, cfg.depth, 2 * cfg.m, rngs=rngs)
        self.trunk = MLP(1, cfg.width, cfg.depth, cfg.m, rngs=rngs)
        self.bias = nnx.Param(jnp.zeros((2,), F32))

    def __call__(self, lam_n):
        """lam_n (..., n_sensors) normalised -> (k1_n, g1_n) each (..., nx), normalised."""
        x = jnp.linspace(0.0, 1.0, self.cfg.nx, dtype=F32)[:, None]
        t = nnx.silu(self.trunk(x))  # (nx, m)
        b = self.branch(lam_n)  # (..., 2m)
        bk, bg = b[..., : self.cfg.m], b[..., self.cfg.m :]
        return bk @ t.T + self.bias[0], bg @ t.T + self.bias[1]


class KernelNormaliser(NamedTuple):
    lam_mean: np.ndarray  # (n_sensors,)
    lam_std: np.ndarray
    k_scale: float
    g_scale: float


def _sensors(lam, cfg: KernelOperatorConfig):
    idx = np.round(np.linspace(0, cfg.nx - 1, cfg.n_sensors)).astype(int)
    return lam[..., idx]


def predict_gains(graphdef, params, nrm: KernelNormaliser, lam, cfg: KernelOperatorConfig):
    """lam (..., nx) float64 -> (k1_hat, g1_hat) float64 on the nx grid (jittable)."""
    model = nnx.merge(graphdef, params)
    ln = (_sensors(jnp.asarray(lam), cfg) - nrm.lam_mean) / nrm.lam_std
    kn, gn = model(ln.astype(F32))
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


def train_kernel_operator(
    lam_tr, k1_tr, g1_tr, lam_va, k1_va, g1_va, *, cfg: KernelOperatorConfig, progress=None
) -> TrainedKernelOperator:
    """Fit on per-lam gains (arrays (L, nx), float64).  Relative L2 losses on both gains."""
    lam_tr, lam_va = np.asarray(lam_tr), np.asarray(lam_va)
    s_tr = _sensors(lam_tr, cfg)
    nrm = KernelNormaliser(
        lam_mean=s_tr.mean(0), lam_std=s_tr.std(0) + 1e-6,
        k_scale=float(np.std(k1_tr)) + 1e-12, g_scale=float(np.std(g1_tr)) + 1e-12,
    )
    key = jax.random.PRNGKey(cfg.seed)
    k_init, k_shuf = jax.random.split(key)
    model = KernelDeepONet(cfg, rngs=nnx.Rngs(params=k_init))
    graphdef, params = nnx.split(model, nnx.Param)

    def prep(lam, k1, g1):
        ln = ((_sensors(lam, cfg) - nrm.lam_mean) / nrm.lam_std).astype(np.float32)
        return ln, (k1 / nrm.k_scale).astype(np.float32), (g1 / nrm.g_scale).astype(np.float32)

    tr = tuple(map(jnp.asarray, prep(lam_tr, np.asarray(k1_tr), np.asarray(g1_tr))))
    va = tuple(map(jnp.asarray, prep(lam_va, np.asarray(k1_va), np.asarray(g1_va))))
    n = tr[0].shape[0]
    bs = min(cfg.batch_size, n)
    steps_per_epoch = max(1, n // bs)
    sched = optax.cosine_decay_schedule(cfg.lr, cfg.epochs * steps_per_epoch, alpha=0.01)
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(sched))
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

    history = []
    t0 = time.perf_counter()
    for ep in range(cfg.epochs):
        params, opt, ltr, lva = epoch(params, opt, jax.random.fold_in(k_shuf, ep))
        if ep % 50 == 0 or ep == cfg.epochs - 1:
            rec = {"epoch": ep, "train_loss": float(ltr), "val_loss": float(lva)}
            history.append(rec)
            if not np.isfinite(rec["train_loss"]):
                raise UserError(f"kernel operator training diverged at epoch {ep} (loss {ltr})")
            if progress is not None:
                progress(rec)
    return TrainedKernelOperator(cfg, graphdef, params, nrm, history, time.perf_counter() - t0)


def _value(v):
    return v.get_value() if hasattr(v, "get_value") else v


def save_kernel_operator(path, op: TrainedKernelOperator) -> None:
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    flat = {"/".join(map(str, k)): np.asarray(_value(v))
            for k, v in nnx.to_flat_state(op.params)}
    atomic_save_npz(path / "params.npz", **flat)
    atomic_write_json(path / "kernel_operator.json", {
        "config": asdict(op.cfg),
        "normaliser": {k: np.asarray(v).tolist() for k, v in op.nrm._asdict().items()},
        "history": op.history,
        "train_seconds": op.train_seconds,
    })


def load_kernel_operator(path) -> TrainedKernelOperator:
    path = Path(path)
    meta = load_json(path / "kernel_operator.json")
    try:
        cfg = KernelOperatorConfig(**meta["config"])
        nrm = KernelNormaliser(**{k: np.asarray(v) if isinstance(v, list) else float(v)
                                  for k, v in meta["normaliser"].items()})
    except (KeyError, TypeError) as e:
        raise UserError(f"{path}: malformed kernel_operator.json ({e})") from None
    model = nnx.eval_shape(lambda: KernelDeepONet(cfg, rngs=nnx.Rngs(params=0)))
    graphdef, abstract = nnx.split(model, nnx.Param)
    flat = load_npz(path / "params.npz")
    leaves = []
    for k, v in nnx.to_flat_state(abstract):
        name = "/".join(map(str, k))
        shape = _value(v).shape
        if name not in flat or flat[name].shape != shape:
            raise UserError(f"{path}: parameter {name} missing or of the wrong shape")
        leaves.append((k, jnp.asarray(flat[name], F32)))
    params = nnx.from_flat_state(leaves)
    return TrainedKernelOperator(cfg, graphdef, params, nrm, meta.get("history", []),
                                 float(meta.get("train_seconds", 0.0)))


def describe(op: TrainedKernelOperator) -> str:
    return json.dumps({"params": op.n_params, "train_seconds": round(op.train_seconds, 1)})
