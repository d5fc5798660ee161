"""`rdjax finetune`: closed-loop fine-tuning through the differentiable simulator."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from rdjax.cli.common import (
    add_run_args,
    config_of,
    refuse_overwrite,
    workdir_of,
)
from rdjax.config import IMIT, TAIL_REF, FinetuneConfig
from rdjax.data.sampling import initial_condition, sim_config
from rdjax.data.sequences import subsample, target_options
from rdjax.data.store import load_split
from rdjax.errors import UserError
from rdjax.io import atomic_dir
from rdjax.learn.finetune import (
    NonFiniteObjective,
    cap_forget_gate,
    finetune,
    project_decay_floor,
    save_finetuned,
    scaled_cases,
    set_first_weight,
    single_mode_cases,
)
from rdjax.learn.finetune_objective import selection_score
from rdjax.models.checkpoint import write_model_config
from rdjax.models.controller import load_neural_controller
from rdjax.models.registry import min_decay_of_rate
from rdjax.models.resume import clear_resume, resume_path

VAL_SEED = 1_000_003  # the single-mode validation cases' seed, independent of --seed


# the flags that set a finetune field (the rest: --set finetune.FIELD=VALUE)
OBJECTIVE_FLAGS = {f: f"finetune.{f}" for f in (
    "n_val", "val_single_mode", "w_imit", "imit", "w_track", "w_tail", "tail_ref", "tail_from",
    "w_effort", "w_sup")}
FLAGS = {**OBJECTIVE_FLAGS, **{f: f"finetune.{f}" for f in (
    "steps", "batch", "lr", "lr_decay_scale", "T", "detach_plant", "single_mode", "nu_range",
    "ema", "scale_max", "seed")}}


def cmd_finetune(args) -> None:
    # every option is a config field, checked by the config before anything is loaded
    cfg = config_of(args, FLAGS)
    fc = cfg.finetune
    workdir = workdir_of(args, cfg)
    T = min(1.0, cfg.data.T) if fc.T is None else fc.T
    if T > cfg.data.T:
        raise UserError(f"--T must be in (0, {cfg.data.T}], got {T}")
    src = _source(args, workdir)
    loaded = load_neural_controller(src, kind="neural")
    out = Path(args.out or workdir / "models" / f"{loaded.kind.value}-finetuned")
    refuse_overwrite(out, args.overwrite)
    every = loaded.control_every(cfg.data.dt_sample)  # UserError unless the data step divides
    sim = sim_config(cfg.data, T=T)
    if sim.n_samples % every:
        raise UserError(f"--T {T} is not a whole number of control periods "
                        f"({loaded.dt_sample:g} s)")
    tr, va = load_split(workdir, cfg, "train"), load_split(workdir, cfg, "val")
    lam_t, u0_t, keep = _training_cases(fc, tr, cfg.data)
    lam_v, u0_v, n_val = validation_cases(fc, cfg.data, va)
    loaded, projected = _projected(args.lti_min_rate, fc.lr_decay_scale, loaded)
    if args.lstm_min_rate is not None:
        if loaded.kind.value != "deeponet-lstm":
            raise UserError(f"--lstm-min-rate applies to a deeponet-lstm model (its forget "
                            f"gate), not {loaded.kind.value}")
        loaded = cap_forget_gate(loaded, min_decay_of_rate(args.lstm_min_rate,
                                                           loaded.dt_sample, "--lstm-min-rate"))
        projected = True
    if args.first_weight is not None:
        loaded = set_first_weight(loaded, args.first_weight)
        projected = True
    if args.lead is not None:  # the supervised term's targets U(t_j + lead dt) (train.lead)
        loaded = replace(loaded, config=replace(loaded.config, train=replace(
            loaded.config.train, lead=args.lead)))
        projected = True
    fc = replace(fc, n_val=lam_v.shape[0], val_every=max(1, min(fc.val_every, fc.steps)))
    sup_data = None
    if fc.w_sup > 0:
        sup_data = (supervised_sequences(loaded, cfg.data, tr, keep),
                    supervised_sequences(loaded, cfg.data, va, n_val))

    def write(net, hist):
        with atomic_dir(out) as tmp:
            save_finetuned(src, tmp, net, hist, fc, config=loaded.config if projected else None)
            if projected:
                write_model_config(tmp, loaded.kind, loaded.loss, loaded.config)
            elif (src / "config.json").is_file():
                shutil.copy2(src / "config.json", tmp / "config.json")

    resume = resume_path(out)  # a killed run's state: the rerun continues from it
    try:
        net, hist, sec = finetune(
            loaded, (lam_t, initial_condition(u0_t, sim.x)),
            (lam_v, initial_condition(u0_v, sim.x)), sim=sim, fc=fc,
            on_eval=lambda rec, _net: print(json.dumps(rec), file=sys.stderr, flush=True),
            sup_data=sup_data, resume=resume,
            log=lambda s: print(s, file=sys.stderr, flush=True))
    except NonFiniteObjective as e:
        write(e.best_net, e.history)
        clear_resume(resume)
        k = min(e.history, key=lambda h: selection_score(h, fc.select))["step"]
        raise UserError(f"{e}; stopped, and wrote the best network so far (validation at step "
                        f"{k}) to {out}") from None
    write(net, hist)
    clear_resume(resume)
    kept = min(hist, key=lambda h: selection_score(h, fc.select))
    shown = "median" if fc.select == "median" else "objective"  # "last" keeps the final step
    print(f"fine-tuned {fc.steps} steps in {sec:.0f} s; kept step {kept['step']}, validation "
          f"{'median E_U' if shown == 'median' else 'objective'} "
          f"{selection_score(kept, shown):.4g} (start {selection_score(hist[0], shown):.4g}); "
          f"wrote {out}")


def _source(args, workdir: Path) -> Path:
    """--from, else the DAgger model where `rdjax dagger` made one, else the supervised one."""
    if args.source:
        return Path(args.source)
    src = workdir / "models" / "deeponet-lstm-dagger"
    return src if src.is_dir() else workdir / "models" / "deeponet-lstm-mod"


def _training_cases(fc, tr, d):
    """(lams, sine coefficients, mask of the split's cases kept): the training split within
    finetune.nu_range, plus finetune.single_mode x as many single-mode cases, and with
    finetune.scale_max > 1 a copy of all of them at another scale of u0."""
    lam_t, u0_t = tr.lam, tr.u0_coeffs
    keep = np.ones(lam_t.shape[0], bool)
    if fc.nu_range is not None:
        lo, hi = fc.nu_range
        keep = (tr.nu >= lo) & (tr.nu <= hi)
        if keep.sum() < fc.batch:
            raise UserError(f"--nu-range {lo:g} {hi:g} leaves {int(keep.sum())} training "
                            f"cases, fewer than --batch {fc.batch}")
        lam_t, u0_t = lam_t[keep], u0_t[keep]
    lam_t, u0_t = _with_extra_cases(lam_t, u0_t, fc.single_mode, fc.scale_max,
                                    decay=d.ic_decay, seed=fc.seed)
    if lam_t.shape[0] < fc.batch or (fc.w_sup > 0 and int(keep.sum()) < fc.batch):
        raise UserError(f"--batch {fc.batch} exceeds the {int(keep.sum())} training cases")
    return lam_t, u0_t, keep


def _projected(lti_min_rate, lr_decay_scale, loaded):
    """(the model, whether it was projected onto --lti-min-rate's decay floor)."""
    if loaded.kind.value != "deeponet-lti" and (lr_decay_scale != 1.0
                                                  or lti_min_rate is not None):
        raise UserError("--lr-decay-scale and --lti-min-rate apply to a deeponet-lti model "
                        f"(its filter bank), not {loaded.kind.value}")
    if lti_min_rate is None:
        return loaded, False
    return project_decay_floor(loaded, min_decay_of_rate(lti_min_rate,
                                                         loaded.dt_sample)), True


def validation_cases(fc, d, va):
    """(lams, sine coefficients, n_val): the first finetune.n_val val cases (at most the
    whole split), plus finetune.val_single_mode x as many single-mode ones (a fixed seed: every
    run selects on the same cases), and with finetune.scale_max > 1 a copy of all of them at
    another scale of u0."""
    n = va.lam.shape[0]
    n_val = min(fc.n_val, n) if fc.n_val == FinetuneConfig.n_val else fc.n_val
    if n_val > n:
        raise UserError(f"--n-val must be in [1, {n}] (the validation split), got {n_val}")
    lam_v, u0_v = va.lam[:n_val], va.u0_coeffs[:n_val]
    lam_v, u0_v = _with_extra_cases(lam_v, u0_v, fc.val_single_mode, fc.scale_max,
                                    decay=d.ic_decay, seed=VAL_SEED)
    return lam_v, u0_v, n_val


def _with_extra_cases(lams, coeffs, single_mode: float, scale_max: float, *, decay: float,
                      seed: int):
    """The cases plus single_mode x as many single-mode ones, then (scale_max > 1) a copy of
    all of them at another scale of u0: the training and the validation set alike."""
    if single_mode:
        lam_1, c_1 = single_mode_cases(lams, coeffs, single_mode, decay=decay, seed=seed)
        lams, coeffs = np.concatenate([lams, lam_1]), np.concatenate([coeffs, c_1])
    if scale_max > 1:
        lam_s, c_s = scaled_cases(lams, coeffs, scale_max, seed=seed)
        lams, coeffs = np.concatenate([lams, lam_s]), np.concatenate([coeffs, c_s])
    return lams, coeffs


def supervised_sequences(loaded, d, split, rows):
    """(lam, p, U) of a split's recorded sequences (``rows``: a mask or a count) at the
    controller's period, as in training: the supervised term's data."""
    m = slice(0, rows) if isinstance(rows, int) else rows
    return subsample(split.lam[m], split.p[m], split.U[m], stride=loaded.control_every(
        d.dt_sample), **target_options(loaded.config.train))


def add_objective_args(p) -> None:
    """The objective's options, shared by finetune, blend and average (rdjax.cli.combine)."""
    p.add_argument("--n-val", type=int, default=None,
                   help=f"validation closed loops (default {FinetuneConfig.n_val}, or the whole "
                   "validation split where it is smaller)")
    p.add_argument("--val-single-mode", type=float, default=None, metavar="F",
                   help="add F x --n-val single-mode cases (as --single-mode, from the val "
                   "split's lams, a fixed seed) to the validation set that picks the best "
                   "checkpoint (default 0)")
    p.add_argument("--w-imit", type=float, default=None,
                   help=f"weight of the closed-loop imitation term I(E_U) against the backstepping "
                   f"run (default {FinetuneConfig.w_imit})")
    p.add_argument("--imit", choices=IMIT, default=None,
                   help="imitation term per closed loop: sq = E_U^2 (default; led by the worst "
                   "cases), abs = E_U, log = log10 E_U^2 (led by the typical case)")
    p.add_argument("--w-track", type=float, default=None,
                   help=f"weight of the on-policy expert term, U against the backstepping law "
                   f"on the network's own observer state (default {FinetuneConfig.w_track})")
    p.add_argument("--w-tail", type=float, default=None,
                   help=f"weight of the log late-state penalty (default {FinetuneConfig.w_tail}; "
                   "0: closed-loop imitation only)")
    p.add_argument("--tail-ref", choices=TAIL_REF, default=None,
                   help="late state energy against: total = all of backstepping's energy "
                   "(log, pushes without end), bs = backstepping's own late energy, "
                   "log10(ratio + 1) (no push below backstepping's final state)")
    p.add_argument("--tail-from", type=float, default=None, metavar="F",
                   help="the late window is [F T, T] (default 0.5; its energy is mostly that "
                   "at F T, so a larger F weighs the slowest closed-loop modes, which set "
                   "norm u(T))")
    p.add_argument("--w-effort", type=float, default=None,
                   help=f"weight of the control-effort term (default {FinetuneConfig.w_effort})")
    p.add_argument("--w-sup", type=float, default=None,
                   help="weight of the supervised term I(E_tf): the network fed the recorded "
                   "p of --batch training sequences (teacher-forced) against their U; keeps "
                   f"the supervised fit (default {FinetuneConfig.w_sup})")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "finetune",
        help="fine-tune a trained DeepONet-LSTM in closed loop (gradients through the scan)",
        description=(
            "Optimise the network weights through the differentiable closed loop (plant + "
            "observer + neural controller) on training-split (lam, u0) pairs: closed-loop E_U "
            "plus a log penalty on the late state energy, and optionally the supervised "
            "(teacher-forced) error on the recorded sequences. Writes an rdjax model directory; "
            "a killed run rerun resumes from its last resume state (finetune.resume_every)."
        ),
    )
    add_run_args(p)
    p.add_argument("--from", dest="source", default=None,
                   help="model to start from (default <workdir>/models/deeponet-lstm-dagger if "
                   "present, else <workdir>/models/deeponet-lstm-mod)")
    p.add_argument("--out", default=None,
                   help="output model (default <workdir>/models/<kind>-finetuned, kind the "
                   "source's: deeponet-lstm or deeponet-lti)")
    p.add_argument("--steps", type=int, default=None,
                   help=f"optimiser steps (default {FinetuneConfig.steps})")
    p.add_argument("--batch", type=int, default=None,
                   help=f"closed loops per step (default {FinetuneConfig.batch})")
    p.add_argument("--lr", type=float, default=None,
                   help="peak learning rate (default 3e-5; 2e-4 destabilised the quick model)")
    p.add_argument("--scale-max", type=float, default=None, metavar="S",
                   help="add a copy of every training case with u0 times a factor "
                   "log-uniform in [1/S, S]: the network, fitted at the data's scale, is "
                   "not linear in u0 as the law is; the validation set gets the same copies, "
                   "a fixed seed (default 1: off)")
    p.add_argument("--ema", type=float, default=None, metavar="DECAY",
                   help="validate and keep the moving average of the iterates (decay per step, "
                   "e.g. 0.99: about the last 100 steps) instead of the iterate itself; it "
                   "averages out the step-to-step noise of a small batch (default 0: off)")
    p.add_argument("--lr-decay-scale", type=float, default=None, metavar="S",
                   help="deeponet-lti: the filter bank's log decay rates step at S x --lr "
                   "(default 1; a log-rate moves a pole's decay by the fraction lr per step, "
                   "too little for fine-tuning to move the slow closed-loop modes)")
    p.add_argument("--lti-min-rate", type=float, default=None, metavar="RATE",
                   help="deeponet-lti: before fine-tuning, project the filter bank onto the "
                   "decay floor RATE s^-1 (modes already faster keep their poles, slower ones "
                   "go to the floor; stored as the model's lti_min_decay)")
    p.add_argument("--lstm-min-rate", type=float, default=None, metavar="RATE",
                   help="deeponet-lstm: cap the forget gate so that every cell forgets at "
                   "RATE s^-1 at least (stored as the model's lstm_min_decay; saturated "
                   "forget gates can hold the closed loop at a zero decay rate)")
    p.add_argument("--first-weight", type=float, default=None, metavar="W",
                   help="before fine-tuning, make the model read its first sample p_0 times W "
                   "(stored as the model's first_weight; choose W on a data split with "
                   "experiments/first_sample.py --split val)")
    p.add_argument("--lead", type=float, default=None, metavar="FRAC",
                   help="the supervised term's targets U(t_j + FRAC dt) (stored as the "
                   "model's train.lead; default: the model's own)")
    p.add_argument("--T", type=float, default=None,
                   help="horizon of the training closed loops in s (default 1, or the data "
                   "horizon where that is shorter; truncation bounds cost and memory)")
    add_objective_args(p)
    p.add_argument("--detach-plant", action="store_true", default=None,
                   help="no gradient through the plant: the network sees stop_gradient(p) "
                   "(with --w-imit 0 --w-track 1: DAgger on the network's own closed loop)")
    p.add_argument("--single-mode", type=float, default=None, metavar="F",
                   help="add F x N training cases whose u0 is a single sine mode of the same "
                   "norm (a random training lam; mode k with probability ~ k^-ic_decay): the "
                   "mixtures of the data alone let mode errors cancel (default 0)")
    p.add_argument("--nu-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="train on the training-split cases with nu in [LO, HI] only "
                   "(validation keeps the whole split)")
    p.add_argument("--seed", type=int, default=None, help="default finetune.seed (0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.set_defaults(func=cmd_finetune)
