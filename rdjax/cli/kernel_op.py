"""`rdjax kernel-operator`: train the kernel-operator baseline (Krstic, Bhan & Shi 2024), a
DeepONet lam -> (k1, g1) used inside the exact observer and control law, on the data set's
training lam; `rdjax eval` then runs it beside the DeepONet-LSTM.
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, replace
from pathlib import Path

import jax
import numpy as np

from rdjax.cli.common import add_run_args, config_of, refuse_overwrite, workdir_of
from rdjax.data.store import load_split
from rdjax.io import atomic_dir
from rdjax.learn.kernel_operator import relative_errors, train_kernel_operator, unique_lams
from rdjax.models.kernel_operator import DIRNAME, save_kernel_operator
from rdjax.models.resume import clear_resume, resume_path


def cmd_kernel_operator(args) -> None:
    cfg = config_of(args, {"epochs": "kernel_op.epochs", "seed": "kernel_op.seed"})
    workdir = workdir_of(args, cfg)
    out = Path(args.out or workdir / "models" / DIRNAME)
    refuse_overwrite(out, args.overwrite)
    tr, va = load_split(workdir, cfg, "train"), load_split(workdir, cfg, "val")
    lt, kt, gt = unique_lams(tr)
    lv, kv, gv = unique_lams(va)
    kc = replace(cfg.kernel_op, nx=cfg.data.nx, n_sensors=cfg.model.n_sensors)

    def progress(rec):
        print(json.dumps(rec), flush=True)

    resume = resume_path(out)  # a killed run's state: the rerun continues from it
    op = train_kernel_operator(lt, kt, gt, lv, kv, gv, cfg=kc, progress=progress,
                               resume=resume, log=lambda s: print(s, file=sys.stderr, flush=True))
    pk, pg = jax.jit(op.gains)(lv)
    ek, eg = relative_errors(np.asarray(pk), kv), relative_errors(np.asarray(pg), gv)
    val = {"k1_rel_err_median": float(np.median(ek)), "k1_rel_err_max": float(ek.max()),
           "g1_rel_err_median": float(np.median(eg)), "g1_rel_err_max": float(eg.max()),
           "n_lam": int(len(lv))}
    with atomic_dir(out) as tmp:
        save_kernel_operator(tmp, op, extra={"data_config": asdict(cfg.data), "val": val})
    clear_resume(resume)
    print(f"kernel operator: {op.n_params} parameters, {len(lt)} training lam, "
          f"{op.train_seconds:.1f} s; validation ({len(lv)} lam) max|err|/max|ref|: "
          f"k1 median {np.median(ek):.2e} max {ek.max():.2e}, g1 median {np.median(eg):.2e} "
          f"max {eg.max():.2e}; wrote {out}")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "kernel-operator",
        help="train the kernel-operator baseline (DeepONet lam -> k1, g1) on the data set",
        description=(
            "Train a DeepONet lam -> (k(1,.), g1) on the distinct training lam of the data set "
            "(their solved kernels), the approach of Krstic, Bhan and Shi (Automatica 2024). "
            "rdjax eval runs it inside the exact observer and control law. A killed run rerun "
            "resumes from its last resume state (kernel_op.resume_every)."
        ),
    )
    add_run_args(p)
    p.add_argument("--epochs", type=int, default=None, help="training epochs (default 3000)")
    p.add_argument("--out", default=None,
                   help=f"output directory (default <workdir>/models/{DIRNAME})")
    p.add_argument("--seed", type=int, default=None, help="kernel_op.seed (default 0)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.set_defaults(func=cmd_kernel_operator)
