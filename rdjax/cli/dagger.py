"""`rdjax dagger`: aggregate the network's own closed loops, labelled by backstepping, and
continue training on them (rdjax.learn.dagger)."""

from __future__ import annotations

import sys
from pathlib import Path

from rdjax.cli.common import add_run_args, config_of, refuse_overwrite, workdir_of
from rdjax.config import DaggerConfig
from rdjax.errors import UserError
from rdjax.learn.dagger import dagger
from rdjax.models.controller import load_neural_controller

# the flags that set a config field (the rest: --set dagger.FIELD=VALUE)
FLAGS = {"rounds": "dagger.rounds", "epochs": "dagger.epochs", "lr": "dagger.lr",
         "cl_cases": "dagger.cl_cases", "scale_max": "train.scale_max"}


def cmd_dagger(args) -> None:
    cfg = config_of(args, FLAGS)
    workdir = workdir_of(args, cfg)
    src = Path(args.source or workdir / "models" / "deeponet-lstm-mod")
    if args.out is None:  # named after the source's kind (deeponet-lstm or deeponet-lti)

        kind = load_neural_controller(src, kind="neural").kind.value
        out = workdir / "models" / f"{kind}-dagger"
    else:
        out = Path(args.out)
    refuse_overwrite(out, args.overwrite)
    if not (workdir / "data").is_dir():
        raise UserError(f"no data set in {workdir / 'data'}; run `rdjax data --config "
                        f"{args.config} --workdir {workdir}` first")
    dc = cfg.dagger
    rec = dagger(cfg, workdir=workdir, source=src, out=out, dc=dc,
                 log=lambda s: print(s, file=sys.stderr, flush=True))
    r0, rb = rec["rounds"][0], rec["rounds"][rec["best_round"]]
    print(f"DAgger: {dc.rounds} rounds in {rec['seconds']:.0f} s; closed-loop validation "
          f"E_U median {r0['cl_E_U_median']:.3g} -> {rb['cl_E_U_median']:.3g} (score "
          f"{r0['cl_score']:.4g} -> {rb['cl_score']:.4g}, round {rec['best_round']}); wrote {out}")


def register(subparsers) -> None:
    d = DaggerConfig()
    p = subparsers.add_parser(
        "dagger",
        help="continue training on the network's own closed loops labelled by backstepping",
        description=(
            "Dataset aggregation: each round runs the model in closed loop on the training "
            "(lam, u0), labels every measured p history with the backstepping law's output, "
            "adds them to the training set and trains on; the best model on the closed-loop "
            "validation score (the source included) is written as an rdjax model directory. A "
            "killed run rerun resumes: finished rounds are kept, a round's training resumes "
            "from its checkpoint."
        ),
    )
    add_run_args(p)
    p.add_argument("--from", dest="source", default=None,
                   help="model to start from (default <workdir>/models/deeponet-lstm-mod)")
    p.add_argument("--out", default=None,
                   help="output model (default <workdir>/models/<kind>-dagger, kind the "
                   "source's: deeponet-lstm or deeponet-lti)")
    p.add_argument("--rounds", type=int, default=None, help=f"default {d.rounds}")
    p.add_argument("--epochs", type=int, default=None,
                   help=f"training epochs per round (default {d.epochs})")
    p.add_argument("--lr", type=float, default=None, help=f"peak learning rate (default {d.lr})")
    p.add_argument("--cl-cases", type=int, default=None,
                   help=f"validation closed loops for the selection (default {d.cl_cases})")
    p.add_argument("--scale-max", type=float, default=None,
                   help="scale each training sequence by c, log c ~ U[-log S, log S] (exact: "
                        "p -> U is linear); default: the config's train.scale_max (1, off)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.set_defaults(func=cmd_dagger)
