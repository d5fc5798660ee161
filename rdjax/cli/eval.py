"""`rdjax eval`: Table 1, test-split statistics, figures and report.md.
"""

from __future__ import annotations

import sys

from rdjax.cli.common import Progress, add_run_args, config_of, workdir_of
from rdjax.eval.horizon import summary as horizon_summary
from rdjax.eval.report import run_eval, stats_markdown, table_markdown, targets_summary


def cmd_eval(args) -> None:
    cfg = config_of(args)
    workdir = workdir_of(args, cfg)
    with Progress("rdjax eval", "closed loop", enabled=not args.no_progress) as bar:
        res = run_eval(cfg, workdir, args.checkpoint, test_split=not args.no_test_split,
                       log=lambda s: print(s, file=sys.stderr), progress=bar.update)
    print(table_markdown(res["rows"]))
    print(targets_summary(res["rows"]))
    if res["long"] is not None:
        print(horizon_summary(res["long"]))
    if res["stats"] is not None:
        print(stats_markdown(res["stats"]))
    print(f"report: {workdir / 'report.md'}")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="closed-loop evaluation: Table 1, test-split statistics, figures, report.md",
        description=(
            "Run the trained controllers in closed loop against backstepping (same plant, grid "
            "and solver) and write <workdir>/eval/table1.{md,json}, test_stats.{md,json}, "
            "test_bands.{md,json} (the test split per band of nu), long_horizon.{md,json} (does "
            "norm u keep decaying to eval.long_T, 30 s by default?), figures and "
            "<workdir>/report.md."
        ),
    )
    add_run_args(p)
    p.add_argument(
        "--checkpoint", action="append", metavar="[ROLE=]DIR",
        help="model directory to evaluate instead of <workdir>/models/*; ROLE is mse, mod, "
        "deeponet, dagger, finetuned, lti, lti-finetuned or kernel-operator (read from the "
        "model's own files if left out); repeatable",
    )
    p.add_argument("--no-test-split", action="store_true",
                   help="skip the held-out test-split statistics")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval)
