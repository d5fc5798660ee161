"""`rdjax finetune`: closed-loop fine-tuning through the differentiable simulator."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

from rdjax.config import add_run_args
from rdjax.errors import UserError
from rdjax.io import atomic_dir

VAL_SEED = 1_000_003  # the single-mode validation cases' seed, independent of --seed


def cmd_finetune(args) -> None:
    from dataclasses import replace

    import numpy as np

    from rdjax.config import get_config
    from rdjax.data import initial_condition, load_split
    from rdjax.finetune import FinetuneConfig, finetune, save_finetuned
    from rdjax.neural import load_neural_controller
    from rdjax.simulate import SimConfig

    cfg = get_config(args.config)
    workdir = Path(args.workdir or f"runs/{cfg.name}")
    if args.source:
        src = Path(args.source)
    else:  # the DAgger model where `rdjax dagger` made one, else the supervised one
        src = workdir / "models" / "deeponet-lstm-dagger"
        if not src.is_dir():
            src = workdir / "models" / "deeponet-lstm-mod"
    out = Path(args.out or workdir / "models" / "deeponet-lstm-finetuned")
    if args.steps < 1 or args.batch < 1:
        raise UserError("--steps and --batch must be >= 1")
    if not (0 < args.T <= cfg.data.T):
        raise UserError(f"--T must be in (0, {cfg.data.T}], got {args.T}")
    if out.exists() and not args.overwrite:
        raise UserError(f"{out} exists; pass --overwrite to replace it")
    loaded = load_neural_controller(src, kind="neural")
    d = cfg.data
    try:
        sim = SimConfig(nx=d.nx, n_cheb=d.n_cheb, T=args.T, dt_sample=d.dt_sample)
    except ValueError as e:
        raise UserError(str(e)) from None
    if sim.n_samples % int(round(loaded.dt_sample / d.dt_sample)):
        raise UserError(f"--T {args.T} is not a whole number of control periods")
    tr, va = load_split(workdir, cfg, "train"), load_split(workdir, cfg, "val")
    x = sim.x
    lam_t, u0_t = tr.lam, tr.u0_coeffs
    keep = np.ones(lam_t.shape[0], bool)
    if args.nu_range is not None:
        lo, hi = args.nu_range
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise UserError(f"--nu-range needs LO < HI, got {lo} {hi}")
        keep = (tr.nu >= lo) & (tr.nu <= hi)
        if keep.sum() < args.batch:
            raise UserError(f"--nu-range {lo:g} {hi:g} leaves {int(keep.sum())} training "
                            f"cases, fewer than --batch {args.batch}")
        lam_t, u0_t = lam_t[keep], u0_t[keep]
    if args.single_mode:
        from rdjax.finetune import single_mode_cases

        lam_1, u0_1 = single_mode_cases(lam_t, u0_t, args.single_mode,
                                        decay=d.ic_decay, seed=args.seed)
        lam_t, u0_t = np.concatenate([lam_t, lam_1]), np.concatenate([u0_t, u0_1])
    for name in ("w_imit", "w_track", "w_tail", "w_effort", "w_sup"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            raise UserError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    if args.n_val < 1:
        raise UserError(f"--n-val must be >= 1, got {args.n_val}")
    lam_v, u0_v = va.lam[: args.n_val], va.u0_coeffs[: args.n_val]
    if args.val_single_mode:  # a fixed seed: every run selects on the same validation cases
        from rdjax.finetune import single_mode_cases

        lam_1, u0_1 = single_mode_cases(lam_v, u0_v, args.val_single_mode,
                                        decay=d.ic_decay, seed=VAL_SEED)
        lam_v, u0_v = np.concatenate([lam_v, lam_1]), np.concatenate([u0_v, u0_1])
    fc = FinetuneConfig(steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                        n_val=lam_v.shape[0], w_imit=args.w_imit, imit=args.imit,
                        w_track=args.w_track, w_tail=args.w_tail, w_effort=args.w_effort,
                        w_sup=args.w_sup, tail_ref=args.tail_ref,
                        detach_plant=args.detach_plant)
    sup_data = None
    if fc.w_sup > 0:  # the recorded sequences at the controller's period, as in training
        from rdjax.train import subsample

        every, hold = loaded.control_every(d.dt_sample), loaded.config.train.hold_mean
        sup_data = tuple(subsample(s.lam[m], s.p[m], s.U[m], stride=every, hold_mean=hold)
                         for s, m in ((tr, keep), (va, slice(0, args.n_val))))
    fc = replace(fc, val_every=max(1, min(fc.val_every, fc.steps)))

    def log(rec, _net):
        print(json.dumps(rec), file=sys.stderr, flush=True)

    net, hist, sec = finetune(
        loaded,
        (lam_t, np.asarray(initial_condition(u0_t, x))),
        (lam_v, np.asarray(initial_condition(u0_v, x))),
        sim=sim, fc=fc, on_eval=log, sup_data=sup_data,
    )
    with atomic_dir(out) as tmp:
        save_finetuned(src, tmp, net, hist, fc)
        for f in ("config.json", "history.jsonl", "loss.png"):
            if (src / f).is_file():
                shutil.copy2(src / f, tmp / f)
    print(f"fine-tuned {args.steps} steps in {sec:.0f} s; best validation objective "
          f"{min(h['val'] for h in hist):.4g} (start {hist[0]['val']:.4g}); wrote {out}")


def register(subparsers) -> None:
    from rdjax.finetune import IMIT, TAIL_REF, FinetuneConfig

    p = subparsers.add_parser(
        "finetune",
        help="fine-tune a trained DeepONet-LSTM in closed loop (gradients through the scan)",
        description=(
            "Optimise the network weights through the differentiable closed loop (plant + "
            "observer + neural controller) on training-split (lam, u0) pairs: closed-loop E_U "
            "plus a log penalty on the late state energy, and optionally the supervised "
            "(teacher-forced) error on the recorded sequences. Writes an rdjax model directory."
        ),
    )
    add_run_args(p)
    p.add_argument("--from", dest="source", default=None,
                   help="model to start from (default <workdir>/models/deeponet-lstm-dagger if "
                   "present, else <workdir>/models/deeponet-lstm-mod)")
    p.add_argument("--out", default=None,
                   help="output model (default <workdir>/models/deeponet-lstm-finetuned)")
    p.add_argument("--steps", type=int, default=200, help="optimiser steps (default 200)")
    p.add_argument("--batch", type=int, default=8, help="closed loops per step (default 8)")
    p.add_argument("--lr", type=float, default=3e-5,
                   help="peak learning rate (default 3e-5; 2e-4 destabilised the quick model)")
    p.add_argument("--T", type=float, default=1.0,
                   help="horizon of the training closed loops in s (default 1; truncation "
                   "bounds cost and memory)")
    p.add_argument("--n-val", type=int, default=32, help="validation closed loops (default 32)")
    p.add_argument("--w-imit", type=float, default=FinetuneConfig.w_imit,
                   help=f"weight of the closed-loop imitation term I(E_U) against the backstepping "
                   f"run (default {FinetuneConfig.w_imit})")
    p.add_argument("--imit", choices=IMIT, default=FinetuneConfig.imit,
                   help="imitation term per closed loop: sq = E_U^2 (default; led by the worst "
                   "cases), abs = E_U, log = log10 E_U^2 (led by the typical case)")
    p.add_argument("--w-track", type=float, default=FinetuneConfig.w_track,
                   help=f"weight of the on-policy expert term, U against the backstepping law "
                   f"on the network's own observer state (default {FinetuneConfig.w_track})")
    p.add_argument("--detach-plant", action="store_true",
                   help="no gradient through the plant: the network sees stop_gradient(p) "
                   "(with --w-imit 0 --w-track 1: DAgger on the network's own closed loop)")
    p.add_argument("--w-tail", type=float, default=FinetuneConfig.w_tail,
                   help=f"weight of the log late-state penalty (default {FinetuneConfig.w_tail}; "
                   "0: closed-loop imitation only)")
    p.add_argument("--tail-ref", choices=TAIL_REF, default=FinetuneConfig.tail_ref,
                   help="late state energy against: total = all of backstepping's energy "
                   "(log, pushes without end), bs = backstepping's own late energy, "
                   "log10(ratio + 1) (no push below backstepping's final state)")
    p.add_argument("--w-effort", type=float, default=FinetuneConfig.w_effort,
                   help=f"weight of the control-effort term (default {FinetuneConfig.w_effort})")
    p.add_argument("--w-sup", type=float, default=FinetuneConfig.w_sup,
                   help="weight of the supervised term I(E_tf): the network fed the recorded "
                   "p of --batch training sequences (teacher-forced) against their U; keeps "
                   f"the supervised fit (default {FinetuneConfig.w_sup})")
    p.add_argument("--single-mode", type=float, default=0.0, metavar="F",
                   help="add F x N training cases whose u0 is a single sine mode of the same "
                   "norm (a random training lam; mode k with probability ~ k^-ic_decay): the "
                   "mixtures of the data alone let mode errors cancel (default 0)")
    p.add_argument("--val-single-mode", type=float, default=0.0, metavar="F",
                   help="add F x --n-val single-mode cases (as --single-mode, from the val "
                   "split's lams, a fixed seed) to the validation set that picks the best "
                   "checkpoint (default 0)")
    p.add_argument("--nu-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="train on the training-split cases with nu in [LO, HI] only "
                   "(validation keeps the whole split)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.set_defaults(func=cmd_finetune)
