"""`rdjax robustness`: the controllers of `rdjax eval` under noise, unseen nu and initial
conditions, a doubled sample period and a longer horizon, and on plants they were not made
for: another discretisation, a wrong lam, a delayed input, a bias on p, T = eval.long_T
(rdjax.eval.robustness)."""

from __future__ import annotations

import sys
import time

from rdjax.cli.common import add_run_args, config_of, workdir_of
from rdjax.errors import UserError
from rdjax.eval import plots
from rdjax.eval.cases import eval_sim
from rdjax.eval.controllers import build_controllers
from rdjax.eval.robustness import mismatch_study, run_study
from rdjax.eval.robustness_report import markdown
from rdjax.io import atomic_write_json, atomic_write_text, staged_files

MARK = "<!-- robustness -->"


ROBUSTNESS_FILES = ("robustness.json", "robustness.md", "robustness_nu.png", "robustness_T.png",
                    "robustness_mismatch.png", "robustness_long.png")


def cmd_robustness(args) -> None:
    cfg = config_of(args)
    workdir = workdir_of(args, cfg)
    if not args.T > 0:
        raise UserError(f"--T must be > 0, got {args.T}")
    d = cfg.data
    sim = eval_sim(cfg)  # the simulator the data config implies, on eval.plant
    log = lambda s: print(s, file=sys.stderr, flush=True)
    controllers, params, sources = build_controllers(cfg, sim, workdir, args.checkpoint, log)
    t0 = time.perf_counter()
    rows, figs = run_study(sim, controllers, params, log=log, horizon=args.T)
    if not args.no_mismatch:
        more, mfigs = mismatch_study(sim, controllers, params, log=log, long_T=cfg.eval.long_T,
                                     fd_nodes=cfg.eval.fd_nodes)
        rows += more
        figs.update(mfigs)
    # the four outputs replace the previous ones together (rdjax.io.staged_files)
    with staged_files(workdir / "eval", ROBUSTNESS_FILES) as out:
        atomic_write_json(out / "robustness.json", [r._asdict() for r in rows])
        md = markdown(rows)
        atomic_write_text(out / "robustness.md", md)
        nus, l2T = figs["nu"]
        plots.l2T_vs_nu(nus, {k: v for k, v in l2T.items() if k != "open-loop"},
                        out / "robustness_nu.png", lo=d.nu_min, hi=d.nu_max)
        t, l2 = figs["T5"]
        plots.l2_norms(t, {k: v for k, v in l2.items() if k != "open-loop"},
                       out / "robustness_T.png", title=f"nu = 6.5 over T = {args.T:g} s")
        if "mismatch" in figs:
            plots.mismatch(*figs["mismatch"], out / "robustness_mismatch.png")
        if "long" in figs:
            plots.l2T_vs_nu(*figs["long"], out / "robustness_long.png", lo=d.nu_min,
                            hi=d.nu_max)
    out = workdir / "eval"
    section = (f"{MARK}\n## Robustness\n\nModels: "
               + ", ".join(f"{k} = `{v}`" for k, v in sources.items())
               + f"\n\n{md}\n![robustness across nu](eval/robustness_nu.png)\n\n"
               f"![long horizon](eval/robustness_T.png)\n"
               + ("" if "mismatch" not in figs else
                  "\n![plant mismatch](eval/robustness_mismatch.png)\n")
               + ("" if "long" not in figs else
                  f"\n![norm u(T) at T = {cfg.eval.long_T:g} s across nu]"
                  f"(eval/robustness_long.png)\n"))
    report = workdir / "report.md"
    text = report.read_text() if report.is_file() else ""
    text = (text.split(MARK)[0].rstrip() + "\n\n" if text else "") + section
    atomic_write_text(report, text)
    print(md)
    print(f"robustness: {len(rows)} rows in {time.perf_counter() - t0:.0f} s; "
          f"{out / 'robustness.md'}")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "robustness",
        help="robustness study: noise on p, nu outside the training range, unseen u0, "
        "a doubled sample period, a longer horizon, and plant mismatch",
        description=(
            "Run the controllers `rdjax eval` finds (or --checkpoint ones) in the scenarios of "
            "rdjax.eval.robustness and write <workdir>/eval/robustness.{md,json}, its figures "
            "and a section of <workdir>/report.md.  The mismatch rows run each controller on "
            "the fd plant (eval.fd_nodes nodes), with the plant's lam (1+eps) x the told one "
            "(eps = +-0.1, +-0.2) or at nu +- 0.25, its input delayed 1 and 2 control periods, "
            "a bias on p, and over T = eval.long_T on nu = 3 ... 10, each against "
            "backstepping on the nominal plant; --set eval.plant=fd runs the whole study on "
            "the fd plant."
        ),
    )
    add_run_args(p)
    p.add_argument("--checkpoint", action="append", metavar="[ROLE=]DIR",
                   help="model directory (as for rdjax eval); repeatable")
    p.add_argument("--T", type=float, default=5.0, help="the long horizon in s (default 5)")
    p.add_argument("--no-mismatch", action="store_true",
                   help="skip the mismatch rows (plant, lam, delay, bias, T = eval.long_T)")
    p.set_defaults(func=cmd_robustness)
