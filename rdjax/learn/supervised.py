"""Supervised training of the DeepONet-LSTM, the DeepONet-LTI and the memoryless DeepONet
(paper section IV.B): ``train_model(cfg, workdir=..., kind=..., loss=...)``.

What makes the closed loop accurate (measured on the quick set):
- the loop integrates any offset of the controller late in the horizon: a bias of 0.02 in U
  holds ||u|| near 0.1 for ever.  ``ModelConfig.zero_preserving`` removes it structurally
  (p = 0 gives U = 0 exactly, as for the linear operator); then plain normalisation works and
  ||u(T)|| reaches 1e-5..1e-3;
- the loop amplifies early errors: +5% on U over the first 50 ms alone costs E_U = 6% at
  nu = 6.5.  The early transient is what the loss must get right, hence ``prefix_frac`` /
  ``full_every`` (most steps on the first part of the horizon, a valid causal example from
  t = 0, and cheaper) and ``hold_mean`` targets (the best held value over each sample period);
- the controller holds U for dt: the period itself costs E_U (sampled backstepping at nu = 6.5:
  10.7% at 5 ms, 3.6% at 2 ms);
- ``excite_per_lam`` adds disturbed backstepping loops labelled exactly by the operator
  T[lam, p], teaching the response to p off the data set's trajectories (``rdjax.data.excitation``).

Checkpoints: ``rdjax.models.checkpoint``; resuming continues from ``latest``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from rdjax.config import Config, to_dict
from rdjax.data.excitation import excitation_sequences
from rdjax.data.sequences import (
    ClosedLoopCases,
    Sequences,
    lam_groups,
    load_closed_loop_cases,
    load_sequences,
    subsample,
    target_options,
)
from rdjax.errors import UserError
from rdjax.eval.metrics import closed_loop_score
from rdjax.eval.validation import make_closed_loop_eval
from rdjax.io import atomic_write_text
from rdjax.learn.augment import mix_batch, scale_batch
from rdjax.learn.losses import loss_terms, loss_weights, seq_weights
from rdjax.learn.optim import steps_per_epoch
from rdjax.learn.sharding import _effective_batch, _put, data_mesh
from rdjax.learn.steps import _jit_init, _steps_for, evaluate
from rdjax.models.checkpoint import (
    CHECKPOINT_FORMAT,
    _manager,
    check_config,
    load_trained,
    model_dir,
    read_meta,
    restore_checkpoint,
    save_checkpoint,
    write_model_config,
)
from rdjax.models.normaliser import Normaliser, fit_normaliser, normalise
from rdjax.models.registry import LossKind, ModelKind, init_params, loss_kind, model_kind


@dataclasses.dataclass
class TrainResult:
    model_dir: Path
    epochs_done: int
    best_epoch: int
    best_val: float
    history: list[dict]
    seconds: float
    resumed_from: int  # epoch of the checkpoint training resumed from (0: fresh)
    n_params: int


Callback = Callable[[str, dict], None]


def _read_history(path: Path, upto: int) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            break
        if rec.get("epoch", 0) > upto:
            break
        out.append(rec)
    return out


def _write_history(path: Path, recs: list[dict]) -> None:
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in recs))


def _check_finite(value: float, what: str, epoch: int, last_good: int, ckpt: Path) -> None:
    if not math.isfinite(value):
        kept = (
            f"the last good checkpoint (epoch {last_good}) is kept in {ckpt}"
            if last_good > 0
            else "no checkpoint had been written yet"
        )
        raise UserError(
            f"training stopped: the {what} loss became {value} in epoch {epoch}; {kept}. "
            f"Lower train.lr or train.clip_norm and rerun"
        )


def train_model(
    cfg: Config,
    *,
    workdir,
    kind: ModelKind | str = ModelKind.DEEPONET_LSTM,
    loss: LossKind | str = LossKind.MSE,
    epochs: int | None = None,
    data: dict[str, Sequences] | None = None,
    callback: Callback | None = None,
    devices=None,
    init=None,
) -> TrainResult:
    """Train (or resume training of) one model; writes ``model_dir(workdir, kind, loss)``.

    ``data`` maps "train" and "val" to ``Sequences`` (already subsampled by train.stride); by
    default both splits are read from ``<workdir>/data`` with ``rdjax.data.load_split``.
    ``callback(event, info)`` receives "start", "step" and "epoch" events (the CLI's progress
    bar); library code prints nothing.  ``init = (params, normaliser)`` starts a new model
    directory from those weights and that normaliser instead of a fresh initialisation
    (rdjax.learn.dagger: each aggregation round continues from the previous round's model)."""
    kind, loss = model_kind(kind), loss_kind(loss)
    t_cfg = cfg.train
    n_epochs = t_cfg.epochs if epochs is None else int(epochs)
    if n_epochs < 1:
        raise UserError(f"epochs must be >= 1, got {n_epochs}")
    if not (np.isfinite(t_cfg.scale_max) and t_cfg.scale_max >= 1.0):
        raise UserError(f"train.scale_max must be a number >= 1, got {t_cfg.scale_max!r}")
    cb = callback or (lambda ev, info: None)
    cases = None
    if data is None:
        data = {s: load_sequences(workdir, cfg, s) for s in ("train", "val")}
        if t_cfg.cl_val_every > 0:
            cases = load_closed_loop_cases(workdir, cfg, t_cfg.cl_val_cases)
    elif t_cfg.cl_val_every > 0:
        cases = data.get("closed_loop")
    tr, va = data["train"], data["val"]
    if tr.p.shape[0] < 1 or va.p.shape[0] < 1:
        raise UserError("the train and val splits must each hold at least one trajectory")
    dt = t_cfg.stride * cfg.data.dt_sample
    n_t = int(round(cfg.data.T / dt)) + 1
    for name, s in (("train", tr), ("val", va)):
        if s.lam.shape[1] != cfg.data.nx or s.p.shape[1] != n_t:
            raise UserError(
                f"the {name} sequences (lam on {s.lam.shape[1]} points, {s.p.shape[1]} "
                f"samples) do not fit the config (nx={cfg.data.nx}, T={cfg.data.T} at "
                f"{dt:g} s: {n_t} samples)"
            )
    mdir = model_dir(workdir, kind, loss)
    root = mdir / "checkpoints"
    hist_path = mdir / "history.jsonl"
    what = f"checkpoint in {root}"

    key = jax.random.key(t_cfg.seed)
    k_init, k_shuffle, k_excite = jax.random.split(key, 3)
    tr_bs = tr
    if t_cfg.excite_per_lam > 0:
        cb("excite", {"per_lam": t_cfg.excite_per_lam})
        ex = excitation_sequences(cfg, tr.lam, key=k_excite, per_lam=t_cfg.excite_per_lam)
        ex = subsample(*ex, stride=t_cfg.stride, **target_options(t_cfg))
        tr = Sequences(*(np.concatenate([a, b]) for a, b in zip(tr, ex, strict=True)))

    mesh = data_mesh(devices)
    n_dev = mesh.devices.size
    B = _effective_batch(t_cfg.batch_size, tr.p.shape[0], n_dev)
    spe = steps_per_epoch(tr.p.shape[0], B)
    alpha, beta = loss_weights(cfg, loss)

    graphdef, params = init_params(cfg.model, kind, key=k_init)
    tx, sched, train_step, eval_step = _steps_for(
        graphdef, dataclasses.replace(t_cfg, epochs=n_epochs), spe, n_epochs, alpha, beta,
        tuple(mesh.devices.flat), loss_terms,
        dt, n_t,
    )
    opt_state = _jit_init(tx)(params)

    start_epoch, step, best_val, best_epoch, history = 0, 0, math.inf, 0, []
    latest = read_meta(root, "latest") if root.is_dir() else None
    if latest is not None:
        meta, _ = latest
        check_config(meta.get("config", {}), cfg, what=what)
        if meta.get("model") != kind.value or meta.get("loss") != loss.value:
            raise UserError(
                f"{what} holds a {meta.get('model')}/{meta.get('loss')} model, "
                f"not {kind.value}/{loss.value}"
            )
        stored = meta.get("data", {})
        for k, v in (("nx", cfg.data.nx), ("n_t", n_t)):
            if stored.get(k) != v:
                raise UserError(f"{what} was trained on data with {k}={stored.get(k)!r}, "
                                f"the data given have {k}={v}")
        r = restore_checkpoint(root, "latest", opt_template=opt_state)
        params, opt_state = r.params, r.opt_state
        nrm = Normaliser.from_json(meta["normaliser"])
        start_epoch, step = int(meta["epoch"]), int(meta["step"])
        best_val, best_epoch = float(meta["best_val"]), int(meta["best_epoch"])
        history = _read_history(hist_path, start_epoch)
    elif init is not None:
        params, nrm = init
        opt_state = _jit_init(tx)(params)
    else:
        nrm = fit_normaliser(  # the data set's training split only
            tr_bs.lam, tr_bs.p, tr_bs.U, n_sensors=cfg.model.n_sensors, dt=dt,
            floor=t_cfg.norm_floor
        )
    mdir.mkdir(parents=True, exist_ok=True)
    write_model_config(mdir, kind, loss, cfg)
    _write_history(hist_path, history)

    ntr, nva = normalise(nrm, tr), normalise(nrm, va)
    groups = lam_groups(tr.lam)
    cl_eval = None
    if cases is not None:
        cases = ClosedLoopCases(*(jnp.asarray(a) for a in cases))
        cl_eval = make_closed_loop_eval(graphdef, cfg, nrm, kind)
    repl = NamedSharding(mesh, P())
    params = jax.device_put(params, repl)
    opt_state = jax.device_put(opt_state, repl)
    n_params = int(sum(np.prod(a.shape) for a in jax.tree.leaves(params)))

    data_rec = {
        "nx": int(tr.lam.shape[1]),
        "n_t": int(tr.p.shape[1]),
        "stride": t_cfg.stride,
        "dt_control": dt,
        "n_train": int(tr_bs.p.shape[0]),
        "n_excite": int(tr.p.shape[0] - tr_bs.p.shape[0]),
        "n_val": int(va.p.shape[0]),
    }

    def meta_for(epoch, val, val_mse):
        return {
            "format": CHECKPOINT_FORMAT,
            "model": kind.value,
            "loss": loss.value,
            "epoch": epoch,
            "step": step,
            "val_loss": val,
            "val_mse": val_mse,
            "best_val": best_val,
            "best_epoch": best_epoch,
            "n_params": n_params,
            "data": data_rec,
            "normaliser": nrm.to_json(),
            "config": to_dict(cfg),
        }

    mngr_latest = _manager(root / "latest", create=True)
    mngr_best = _manager(root / "best", create=True)
    cb("start", {"epochs": n_epochs, "start_epoch": start_epoch, "steps_per_epoch": spe,
                 "batch": B, "devices": n_dev, "n_params": n_params, "model_dir": str(mdir)})
    t_start = time.perf_counter()
    last_good = start_epoch
    N = ntr.p.shape[0]
    n_prefix = max(2, int(round(t_cfg.prefix_frac * ntr.p.shape[1])))
    seq_scale = 1.0 / float(np.mean(seq_weights(ntr.U, t_cfg.rel_weight)))  # mean weight 1
    # Checkpoints are written at most every ckpt_seconds, at the end, and on any exit through
    # an exception (Ctrl-C, NaN stop): a kill -9 loses at most ckpt_seconds of training.
    pending = {"latest": None, "best": None}
    last_write = time.perf_counter()

    def flush():
        for which, mngr in (("latest", mngr_latest), ("best", mngr_best)):
            snap = pending[which]
            if snap is not None:
                save_checkpoint(mngr, *snap)
                pending[which] = None

    try:
        for epoch in range(start_epoch + 1, n_epochs + 1):
            t0 = time.perf_counter()
            k_epoch = jax.random.fold_in(k_shuffle, epoch)
            perm = np.asarray(jax.random.permutation(k_epoch, N))
            seed_words = np.asarray(jax.random.key_data(k_epoch)).ravel().tolist()
            rng = np.random.default_rng(seed_words)
            acc, n_acc = None, 0
            for b in range(spe):
                idx = perm[b * B : (b + 1) * B]
                lam_b, p_b, U_b = mix_batch(rng, idx, ntr, groups, t_cfg.mix_prob)
                p_b, U_b = scale_batch(rng, p_b, U_b, t_cfg.scale_max)
                w = (seq_weights(U_b, t_cfg.rel_weight) * seq_scale).astype(np.float32)
                full = step % t_cfg.full_every == 0
                if not full:  # a prefix from t = 0 is a valid causal example, and cheaper
                    p_b, U_b = p_b[:, :n_prefix], U_b[:, :n_prefix]
                params, opt_state, terms = train_step(
                    params, opt_state, *_put(mesh, lam_b, p_b, U_b, w)
                )
                if full:  # the reported training loss is over whole sequences
                    acc = terms if acc is None else jax.tree.map(jnp.add, acc, terms)
                    n_acc += 1
                step += 1
                cb("step", {"epoch": epoch, "step": step})
            if acc is None:
                acc, n_acc = terms, 1
            train_terms = {k: float(v) / n_acc for k, v in acc.items()}
            _check_finite(train_terms["total"], "training", epoch, last_good, root)
            val_terms = evaluate(eval_step, params, nva, batch=B, mesh=mesh)
            _check_finite(val_terms["total"], "validation", epoch, last_good, root)
            cl = None
            if cl_eval is not None and (epoch % t_cfg.cl_val_every == 0 or epoch == n_epochs):
                E_U, l2T = cl_eval(params, cases)
                cl = {"cl_score": closed_loop_score(E_U, l2T),
                      "cl_E_U_median": float(np.median(np.asarray(E_U)))}
            if cl_eval is None:
                score = val_terms["total"]
            else:  # select on the closed-loop score, where it was measured
                score = cl["cl_score"] if cl is not None else math.inf
            improved = score < best_val
            if improved:
                best_val, best_epoch = score, epoch
            meta = meta_for(epoch, val_terms["total"], val_terms["mse"])
            pending["latest"] = (epoch, params, opt_state, meta)
            if improved:
                pending["best"] = (epoch, params, opt_state, meta)
            last_good = epoch
            rec = {
                "epoch": epoch,
                "train_loss": train_terms["total"],
                "val_loss": val_terms["total"],
                "train_mse": train_terms["mse"],
                "val_mse": val_terms["mse"],
                "train_du": train_terms["du"],
                "train_amp": train_terms["amp"],
                "lr": float(sched(step - 1)),
                "seconds": time.perf_counter() - t0,
                **(cl or {}),
            }
            history.append(rec)
            with open(hist_path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
            if time.perf_counter() - last_write >= t_cfg.ckpt_seconds or epoch == n_epochs:
                flush()
                last_write = time.perf_counter()
            cb("epoch", dict(rec, epochs=n_epochs, best_val=best_val, best_epoch=best_epoch))
    finally:
        flush()
        mngr_latest.close()
        mngr_best.close()
    return TrainResult(
        model_dir=mdir,
        epochs_done=max(start_epoch, n_epochs),
        best_epoch=best_epoch,
        best_val=best_val,
        history=history,
        seconds=time.perf_counter() - t_start,
        resumed_from=start_epoch,
        n_params=n_params,
    )


def init_from(path, cfg, *, kind: str):
    """(params, normaliser) of the trained model at ``path`` for a new run of ``cfg``: the
    network config must be the same; the normaliser keeps the source's lam, p and U scales and
    takes the new config's controller period.  UserError if the two do not fit."""
    import jax.numpy as jnp


    src_cfg, src_kind, _, _, params, nrm, _ = load_trained(path)
    if src_kind is not model_kind(kind):
        raise UserError(f"--init-from {path} holds a {src_kind.value} model, not {kind}")
    # the DeepONet-LTI's decay floor and first-sample weight act on the same parameters:
    # the new run starts from the source's weights under its own setting
    have, want = to_dict(src_cfg.model), to_dict(cfg.model)
    for k in ("lti_min_decay", "lti_first_weight"):
        have[k] = want[k]
    if have != want:
        diff = sorted(k for k, v in want.items() if have.get(k) != v)
        raise UserError(f"--init-from {path}: its network differs from the {cfg.name} "
                        f"config's in {', '.join(diff)}")
    if cfg.train.norm_floor < 1 or bool(jnp.any(nrm.log_w != 0)):
        raise UserError("--init-from needs the plain scalar normalisation (train.norm_floor "
                        "= 1) in both the source and the new config")
    dt = cfg.train.stride * cfg.data.dt_sample
    return params, nrm._replace(dt=jnp.asarray(dt, jnp.float64))
