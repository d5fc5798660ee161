"""CLI commands of the train stage: ``rdjax train`` and ``rdjax model-info``.
"""

from __future__ import annotations

import json

from rdjax.cli.common import Progress, add_run_args, config_of, workdir_of
from rdjax.cli.data import add_cluster_args, joined
from rdjax.config import replace
from rdjax.data.devices import is_primary
from rdjax.errors import UserError
from rdjax.eval.plots import plot_history
from rdjax.learn.supervised import train_model
from rdjax.models.checkpoint import init_from
from rdjax.models.registry import min_decay_of_rate, model_kind, param_counts


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train the DeepONet-LSTM (or the DeepONet-LTI, or the memoryless DeepONet) on the "
        "data stage's output",
        description=(
            "Train one model on <workdir>/data and write <workdir>/models/<model>-<loss>/ "
            "(orbax checkpoints best/ and latest/, history.jsonl, loss.png). Rerunning resumes "
            "from the latest checkpoint."
        ),
    )
    add_run_args(p)
    p.add_argument("--loss", choices=["mse", "mod"], default="mse",
                   help="mse (L_U) or mod (L_U + alpha L_dU + beta L_amp)")
    p.add_argument("--model", choices=["deeponet-lstm", "deeponet-lti", "deeponet"],
                   default="deeponet-lstm",
                   help="deeponet-lstm (default), deeponet-lti (lam-conditioned linear "
                   "time-invariant memory, rdjax.models.networks.DeepONetLTI) or deeponet "
                   "(memoryless ablation)")
    p.add_argument("--epochs", type=int, default=None, help="set train.epochs")
    p.add_argument("--lr", type=float, default=None, help="set train.lr (peak)")
    p.add_argument("--init-from", default=None, metavar="DIR",
                   help="start from the weights and normaliser scales of a trained model with "
                   "the same network config (e.g. a 1 ms model for the 0.5 ms config) instead "
                   "of a fresh initialisation")
    p.add_argument("--lead", type=float, default=None, metavar="FRAC",
                   help="override train.lead: targets U(t_j + FRAC * dt) instead of U(t_j) "
                   "(0.5 compensates the zero-order hold's half-sample lag)")
    p.add_argument("--lti-min-rate", type=float, default=None, metavar="RATE",
                   help="DeepONet-LTI: every filter mode decays at least at RATE s^-1 (sets "
                   "model.lti_min_decay = RATE * the controller period; default 0.2 s^-1 at "
                   "0.5 ms); an --init-from source with another floor is moved to this one")
    p.add_argument("--late-rate", type=float, default=None, metavar="RATE",
                   help="override train.late_rate: L_U weights min(exp(2 RATE t), "
                   "train.late_cap) that make the fit after the first 0.2 s count")
    p.add_argument("--first-weight", "--lti-first-weight", dest="first_weight", type=float,
                   default=None, metavar="W",
                   help="weigh the first sample p_0 by W (model.first_weight; DeepONet-LTI: in "
                   "the convolution, 0.5 the trapezoid rule for a history that starts at "
                   "t = 0; DeepONet-LSTM: p_0 enters the cell times W)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_cluster_args(p)
    p.set_defaults(func=cmd_train)

    p = subparsers.add_parser(
        "model-info",
        help="trainable parameter counts of a model as JSON",
        description='Print {"total": N, "parts": {name: count}} for a config preset.',
    )
    add_run_args(p, workdir=False)
    p.add_argument("--model", choices=["deeponet-lstm", "deeponet-lti", "deeponet"],
                   default="deeponet-lstm")
    p.set_defaults(func=cmd_model_info)


def cmd_model_info(args) -> None:
    cfg = config_of(args)
    print(json.dumps(param_counts(cfg.model, model_kind(args.model))))


# the flags that set a config field (the rest of the config: --set SECTION.FIELD=VALUE)
FLAGS = {"epochs": "train.epochs", "lr": "train.lr", "lead": "train.lead",
         "late_rate": "train.late_rate", "first_weight": "model.first_weight"}


def cmd_train(args) -> None:
    cfg = config_of(args, FLAGS)
    if args.lti_min_rate is not None:
        cfg = replace(cfg, model=replace(cfg.model, lti_min_decay=min_decay_of_rate(
            args.lti_min_rate, cfg.train.stride * cfg.data.dt_sample)))
    if args.model != "deeponet-lti" and args.lti_min_rate is not None:
        raise UserError("--lti-min-rate applies to --model deeponet-lti only")
    if args.model == "deeponet" and args.first_weight is not None:
        raise UserError("--first-weight applies to a model with memory (deeponet-lstm, "
                        "deeponet-lti), not the memoryless deeponet")
    workdir = workdir_of(args, cfg)
    if not (workdir / "data").is_dir():
        raise UserError(f"no data set in {workdir / 'data'}; run `rdjax data --config "
                        f"{args.config} --workdir {workdir}` first")
    with joined(args, workdir):  # --distributed: every process trains, process 0 writes
        res = _train(args, cfg, workdir)
    if not is_primary():
        return
    if res.resumed_from >= res.epochs_done:
        msg = f"already trained to epoch {res.epochs_done}"
    else:
        msg = f"epochs {res.resumed_from + 1}-{res.epochs_done} in {res.seconds:.0f} s"
    what = ("closed-loop validation score" if cfg.train.cl_val_every > 0
            else "validation loss")
    print(f"{res.model_dir}: {msg}; best {what} {res.best_val:.4g} at epoch "
          f"{res.best_epoch} ({res.n_params} parameters)")


def _train(args, cfg, workdir):
    init = None
    if args.init_from is not None:
        init = init_from(args.init_from, cfg, kind=args.model)
    try:
        with Progress("train", "step", enabled=not args.no_progress and is_primary()) as bar:
            return train_model(cfg, workdir=workdir, kind=args.model, loss=args.loss,
                               callback=bar.training, init=init)
    finally:
        mdir = workdir / "models" / f"{args.model}-{args.loss}"
        if is_primary() and (mdir / "history.jsonl").is_file():
            plot_history(mdir / "history.jsonl", mdir / "loss.png",
                         title=f"{args.model}, {args.loss} loss ({cfg.name})")
