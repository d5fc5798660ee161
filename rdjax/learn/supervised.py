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

import contextlib
import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.config import Config, to_dict
from rdjax.data.devices import agree, barrier, is_primary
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
from rdjax.learn.sharding import data_mesh, effective_batch, put_replicated, put_sharded
from rdjax.learn.steps import evaluate, jit_init, steps_for
from rdjax.models.checkpoint import (
    CHECKPOINT_FORMAT,
    check_config,
    checkpoint_manager,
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
    if is_primary():  # the one writer of the shared files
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


class _Context(NamedTuple):
    """What stays fixed over a run: the data, the compiled steps and where things go."""

    cfg: Config
    n_epochs: int
    mesh: Any
    batch: int
    spe: int  # optimiser steps per epoch
    sched: Any
    train_step: Any
    eval_step: Any
    ntr: Any  # normalised training sequences (NormSeq)
    nva: Any
    groups: list
    n_prefix: int
    seq_scale: float
    cl_eval: Any  # jitted closed-loop validation, or None
    cases: Any
    k_shuffle: jax.Array
    root: Path
    hist_path: Path
    cb: Any  # the caller's progress callback


@dataclasses.dataclass
class _State:
    """What changes over a run (and is checkpointed)."""

    params: Any
    opt_state: Any
    nrm: Normaliser
    start_epoch: int = 0
    step: int = 0
    best_val: float = math.inf
    best_epoch: int = 0
    history: list = dataclasses.field(default_factory=list)


def _training_data(cfg: Config, workdir, data):
    """(train, val, closed-loop cases or None): given, or read from ``<workdir>/data``."""
    t = cfg.train
    if data is None:
        data = {s: load_sequences(workdir, cfg, s) for s in ("train", "val")}
        cases = load_closed_loop_cases(workdir, cfg, t.cl_val_cases) if t.cl_val_every > 0 \
            else None
    else:
        cases = data.get("closed_loop") if t.cl_val_every > 0 else None
    tr, va = data["train"], data["val"]
    if tr.p.shape[0] < 1 or va.p.shape[0] < 1:
        raise UserError("the train and val splits must each hold at least one trajectory")
    dt = t.stride * cfg.data.dt_sample
    n_t = int(round(cfg.data.T / dt)) + 1
    for name, s in (("train", tr), ("val", va)):
        if s.lam.shape[1] != cfg.data.nx or s.p.shape[1] != n_t:
            raise UserError(
                f"the {name} sequences (lam on {s.lam.shape[1]} points, {s.p.shape[1]} "
                f"samples) do not fit the config (nx={cfg.data.nx}, T={cfg.data.T} at "
                f"{dt:g} s: {n_t} samples)"
            )
    return tr, va, cases, dt, n_t


def _with_excitation(cfg: Config, tr: Sequences, key, cb) -> Sequences:
    t = cfg.train
    if t.excite_per_lam <= 0:
        return tr
    cb("excite", {"per_lam": t.excite_per_lam})
    ex = excitation_sequences(cfg, tr.lam, key=key, per_lam=t.excite_per_lam)
    ex = subsample(*ex, stride=t.stride, **target_options(t))
    return Sequences(*(np.concatenate([a, b]) for a, b in zip(tr, ex, strict=True)))


def _initial_state(cfg, kind, loss, root, params, opt_state, *, init, tr_bs, dt, n_t,
                   hist_path) -> _State:
    """Resume from ``root/latest`` where it exists (checked against the config), else start
    from ``init = (params, normaliser)``, else from fresh weights and the training split's
    normaliser."""
    what = f"checkpoint in {root}"
    latest = read_meta(root, "latest") if root.is_dir() else None
    if latest is not None:
        meta, _ = latest
        check_config(meta.get("config", {}), cfg, what=what)
        if meta.get("model") != kind.value or meta.get("loss") != loss.value:
            raise UserError(f"{what} holds a {meta.get('model')}/{meta.get('loss')} model, "
                            f"not {kind.value}/{loss.value}")
        stored = meta.get("data", {})
        for k, v in (("nx", cfg.data.nx), ("n_t", n_t)):
            if stored.get(k) != v:
                raise UserError(f"{what} was trained on data with {k}={stored.get(k)!r}, "
                                f"the data given have {k}={v}")
        r = restore_checkpoint(root, "latest", opt_template=opt_state)
        epoch = int(meta["epoch"])
        return _State(r.params, r.opt_state, Normaliser.from_json(meta["normaliser"]), epoch,
                      int(meta["step"]), float(meta["best_val"]), int(meta["best_epoch"]),
                      _read_history(hist_path, epoch))
    if init is not None:
        return _State(init[0], opt_state, init[1])
    nrm = fit_normaliser(tr_bs.lam, tr_bs.p, tr_bs.U, n_sensors=cfg.model.n_sensors, dt=dt,
                         floor=cfg.train.norm_floor)  # the data set's training split only
    return _State(params, opt_state, nrm)


def _train_epoch(ctx: _Context, st: _State, epoch: int) -> dict:
    """One pass over the training split; returns the mean loss terms of its full-sequence
    steps (the prefix steps train on the first ``prefix_frac`` of the horizon only)."""
    t = ctx.cfg.train
    k_epoch = jax.random.fold_in(ctx.k_shuffle, epoch)
    perm = np.asarray(jax.random.permutation(k_epoch, ctx.ntr.p.shape[0]))
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_epoch)).ravel().tolist())
    acc, n_acc, terms = None, 0, None
    for b in range(ctx.spe):
        idx = perm[b * ctx.batch : (b + 1) * ctx.batch]
        lam_b, p_b, U_b = mix_batch(rng, idx, ctx.ntr, ctx.groups, t.mix_prob)
        p_b, U_b = scale_batch(rng, p_b, U_b, t.scale_max)
        w = (seq_weights(U_b, t.rel_weight) * ctx.seq_scale).astype(np.float32)
        full = st.step % t.full_every == 0
        if not full:  # a prefix from t = 0 is a valid causal example, and cheaper
            p_b, U_b = p_b[:, : ctx.n_prefix], U_b[:, : ctx.n_prefix]
        st.params, st.opt_state, terms = ctx.train_step(
            st.params, st.opt_state, *put_sharded(ctx.mesh, lam_b, p_b, U_b, w))
        if full:  # the reported training loss is over whole sequences
            acc = terms if acc is None else jax.tree.map(jnp.add, acc, terms)
            n_acc += 1
        st.step += 1
        ctx.cb("step", {"epoch": epoch, "step": st.step})
    if acc is None:
        acc, n_acc = terms, 1
    return {k: float(v) / n_acc for k, v in acc.items()}


def _validate(ctx: _Context, st: _State, epoch: int):
    """(validation loss terms, closed-loop record or None, selection score)."""
    val = evaluate(ctx.eval_step, st.params, ctx.nva, batch=ctx.batch, mesh=ctx.mesh)
    if ctx.cl_eval is None:
        return val, None, val["total"]
    if epoch % ctx.cfg.train.cl_val_every and epoch != ctx.n_epochs:
        return val, None, math.inf  # select on the closed-loop score, where it was measured
    E_U, l2T = ctx.cl_eval(st.params, ctx.cases)
    cl = {"cl_score": closed_loop_score(E_U, l2T),
          "cl_E_U_median": float(np.median(np.asarray(E_U)))}
    return val, cl, cl["cl_score"]


class _Checkpoints:
    """latest/ and best/ managers; snapshots are written at most every ``ckpt_seconds``, at the
    end and on any exit through an exception (Ctrl-C, NaN stop): a kill -9 loses at most
    ``ckpt_seconds`` of training."""

    def __init__(self, root: Path, every: float):
        self.mngr = {w: checkpoint_manager(root / w, create=True) for w in ("latest", "best")}
        self.pending = {"latest": None, "best": None}
        self.every, self.last = every, time.perf_counter()

    def offer(self, snap, *, improved: bool, final: bool) -> None:
        self.pending["latest"] = snap
        if improved:
            self.pending["best"] = snap
        # every process saves together (orbax's barriers): process 0's clock decides
        if agree(final or time.perf_counter() - self.last >= self.every):
            self.flush()
            self.last = time.perf_counter()

    def flush(self) -> None:
        # best before latest: a kill between the two must not leave latest (the resume
        # point) past an improvement that best/ has not recorded
        for which in sorted(self.mngr, key=lambda w: w != "best"):
            mngr = self.mngr[which]
            if self.pending[which] is not None:
                save_checkpoint(mngr, *self.pending[which])
                self.pending[which] = None

    def close(self, *, quiet: bool = False) -> None:
        # quiet (several processes, on an error): a dead peer's barrier must not hide the error
        with contextlib.suppress(Exception) if quiet else contextlib.nullcontext():
            self.flush()
        for m in self.mngr.values():
            m.close()


def _meta(st: _State, kind, loss, cfg, val, data_rec, n_params, epoch) -> dict:
    return {"format": CHECKPOINT_FORMAT, "model": kind.value, "loss": loss.value,
            "epoch": epoch, "step": st.step, "val_loss": val["total"], "val_mse": val["mse"],
            "best_val": st.best_val, "best_epoch": st.best_epoch, "n_params": n_params,
            "data": data_rec, "normaliser": st.nrm.to_json(), "config": to_dict(cfg)}


def _epoch_record(epoch, tr_terms, val, cl, lr, seconds) -> dict:
    return {"epoch": epoch, "train_loss": tr_terms["total"], "val_loss": val["total"],
            "train_mse": tr_terms["mse"], "val_mse": val["mse"], "train_du": tr_terms["du"],
            "train_amp": tr_terms["amp"], "lr": lr, "seconds": seconds, **(cl or {})}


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
    default both splits are read from ``<workdir>/data`` (``rdjax.data.sequences``).
    ``callback(event, info)`` receives "start", "step" and "epoch" events (the CLI's progress
    bar); library code prints nothing.  ``init = (params, normaliser)`` starts a new model
    directory from those weights and that normaliser instead of a fresh initialisation
    (rdjax.learn.dagger: each aggregation round continues from the previous round's model)."""
    kind, loss = model_kind(kind), loss_kind(loss)
    n_epochs = cfg.train.epochs if epochs is None else int(epochs)
    if n_epochs < 1:
        raise UserError(f"epochs must be >= 1, got {n_epochs}")
    cb = callback or (lambda ev, info: None)
    ctx, st, data_rec, mdir = _setup(cfg, workdir, kind, loss, n_epochs, data, cb, devices, init)
    n_params = int(sum(np.prod(a.shape) for a in jax.tree.leaves(st.params)))
    ckpt = _Checkpoints(ctx.root, cfg.train.ckpt_seconds)
    cb("start", {"epochs": n_epochs, "start_epoch": st.start_epoch, "steps_per_epoch": ctx.spe,
                 "batch": ctx.batch, "devices": ctx.mesh.devices.size, "n_params": n_params,
                 "model_dir": str(mdir)})
    t_start = time.perf_counter()
    last_good = st.start_epoch
    try:
        for epoch in range(st.start_epoch + 1, n_epochs + 1):
            t0 = time.perf_counter()
            tr_terms = _train_epoch(ctx, st, epoch)
            _check_finite(tr_terms["total"], "training", epoch, last_good, ctx.root)
            val, cl, score = _validate(ctx, st, epoch)
            _check_finite(val["total"], "validation", epoch, last_good, ctx.root)
            improved = score < st.best_val
            if improved:
                st.best_val, st.best_epoch = score, epoch
            meta = _meta(st, kind, loss, cfg, val, data_rec, n_params, epoch)
            last_good = epoch
            rec = _epoch_record(epoch, tr_terms, val, cl, float(ctx.sched(st.step - 1)),
                                time.perf_counter() - t0)
            st.history.append(rec)
            _write_history(ctx.hist_path, st.history)
            ckpt.offer((epoch, st.params, st.opt_state, meta), improved=improved,
                       final=epoch == n_epochs)
            cb("epoch", dict(rec, epochs=n_epochs, best_val=st.best_val,
                             best_epoch=st.best_epoch))
    except BaseException:
        ckpt.close(quiet=jax.process_count() > 1)
        raise
    ckpt.close()
    return TrainResult(model_dir=mdir, epochs_done=max(st.start_epoch, n_epochs),
                       best_epoch=st.best_epoch, best_val=st.best_val, history=st.history,
                       seconds=time.perf_counter() - t_start, resumed_from=st.start_epoch,
                       n_params=n_params)


def _setup(cfg, workdir, kind, loss, n_epochs, data, cb, devices, init):
    """(context, initial state, the data record of the checkpoints, model directory)."""
    t = cfg.train
    tr, va, cases, dt, n_t = _training_data(cfg, workdir, data)
    mdir = model_dir(workdir, kind, loss)
    root, hist_path = mdir / "checkpoints", mdir / "history.jsonl"
    k_init, k_shuffle, k_excite = jax.random.split(jax.random.key(t.seed), 3)
    tr_bs, tr = tr, _with_excitation(cfg, tr, k_excite, cb)
    mesh = data_mesh(devices)
    B = effective_batch(t.batch_size, tr.p.shape[0], mesh.devices.size)
    spe = steps_per_epoch(tr.p.shape[0], B)
    alpha, beta = loss_weights(cfg, loss)
    graphdef, params = init_params(cfg.model, kind, key=k_init)
    tx, sched, train_step, eval_step = steps_for(
        graphdef, dataclasses.replace(t, epochs=n_epochs), spe, n_epochs, alpha, beta,
        tuple(mesh.devices.flat), loss_terms, dt, n_t)
    st = _initial_state(cfg, kind, loss, root, params, jit_init(tx)(params), init=init,
                        tr_bs=tr_bs, dt=dt, n_t=n_t, hist_path=hist_path)
    if init is not None and st.start_epoch == 0:
        st.opt_state = jit_init(tx)(st.params)
    barrier("read the checkpoints")  # every process has read them before any is written
    if is_primary():
        mdir.mkdir(parents=True, exist_ok=True)
        write_model_config(mdir, kind, loss, cfg)
    _write_history(hist_path, st.history)
    ntr, nva = normalise(st.nrm, tr), normalise(st.nrm, va)
    cl_eval = None
    if cases is not None:
        cases = ClosedLoopCases(*put_replicated(mesh, tuple(cases), commit=False))
        cl_eval = make_closed_loop_eval(graphdef, cfg, st.nrm, kind)
    st.params, st.opt_state = put_replicated(mesh, (st.params, st.opt_state))
    data_rec = {"nx": int(tr.lam.shape[1]), "n_t": int(tr.p.shape[1]), "stride": t.stride,
                "dt_control": dt, "n_train": int(tr_bs.p.shape[0]),
                "n_excite": int(tr.p.shape[0] - tr_bs.p.shape[0]), "n_val": int(va.p.shape[0])}
    ctx = _Context(
        cfg=cfg, n_epochs=n_epochs, mesh=mesh, batch=B, spe=spe, sched=sched,
        train_step=train_step, eval_step=eval_step, ntr=ntr, nva=nva, groups=lam_groups(tr.lam),
        n_prefix=max(2, int(round(t.prefix_frac * ntr.p.shape[1]))),
        seq_scale=1.0 / float(np.mean(seq_weights(ntr.U, t.rel_weight))),  # mean weight 1
        cl_eval=cl_eval, cases=cases, k_shuffle=k_shuffle, root=root, hist_path=hist_path,
        cb=cb)
    return ctx, st, data_rec, mdir
