"""What every command shares: argument types, the lam and u0 options, the run options
(--config, --workdir), the default workdir, the overwrite guard and the progress bar.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import threading
from pathlib import Path

import numpy as np

from rdjax.config import PRESETS, Config, default_workdir
from rdjax.data.sampling import initial_condition, read_profiles
from rdjax.data.store import load_split
from rdjax.errors import UserError
from rdjax.eval.metrics import summary_stats
from rdjax.io import atomic_write_json
from rdjax.numerics.families import chebyshev_lam, sine_series
from rdjax.numerics.grid import Grid
from rdjax.overrides import apply_overrides, load_config, parse_set


def config_help() -> str:
    """The --config help text of every command."""
    return ("config preset (" + ", ".join(
        f"{n} (default)" if n == "quick" else n for n in sorted(PRESETS))
        + ") or a .toml / .json config file (docs/cli.md, 'Configs')")


def add_run_args(parser, *, workdir: bool = True, required: bool = False) -> None:
    """The --config, --set (and --workdir) options every stage command shares."""
    parser.add_argument("--config", default=None if required else "quick",
                        required=required, metavar="NAME|FILE", help=config_help())
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="change one config field (typed by the field), e.g. --set "
                        "train.lr=3e-4; repeatable, applied after --config")
    if workdir:
        parser.add_argument("--workdir", default=None, help="run folder (default runs/<config>)")


def config_of(args, flags: dict[str, str] | None = None) -> Config:
    """The run's config: --config (a preset or a file), then each --set, then the command's own
    flags that set a field (``flags``: argument name -> "section.field"; a flag left at None is
    not given). A bad flag value is reported under the flag's name (--w-sup, not
    finetune.w_sup); the checks are the config's own (rdjax.config)."""
    cfg = apply_overrides(load_config(args.config), parse_set(args.set))
    given = {f: getattr(args, a) for a, f in (flags or {}).items() if getattr(args, a) is not None}
    if not given:
        return cfg
    try:
        return apply_overrides(cfg, given, what="option")
    except UserError as e:
        msg = str(e).replace("option: ", "")
        for a, f in flags.items():
            msg = re.sub(rf"(?<![\w.]){re.escape(f)}\b", "--" + a.replace("_", "-"), msg)
        raise UserError(msg) from None


def finite_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {s!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {s!r}")
    return v


def float_list(s: str) -> list[float]:
    try:
        vals = [float(t) for t in s.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {s!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected finite comma-separated numbers, got {s!r}")
    return vals


def read_profile(path: str, what: str, nx: int) -> np.ndarray:
    """A .npy of values at n >= 5 equispaced points on [0,1] (ends included), on the nx grid."""
    return read_profiles(path, f"{what} file", Grid(nx).x, ndim=1)


VALIDATED_NU = (3.0, 10.0)  # the nu range of the kernel solver's measured accuracy


def lam_from_args(args, nx: int) -> np.ndarray:
    if args.lam is not None:
        return read_profile(args.lam, "lam", nx)
    lo, hi = VALIDATED_NU
    if not lo <= args.nu <= hi:
        print(f"warning: nu = {args.nu:g} is outside [{lo:g}, {hi:g}], where the kernels' "
              f"accuracy is measured (docs/numerics.md); check the result", file=sys.stderr)
    return np.asarray(chebyshev_lam(args.nu, Grid(nx).x))


def u0_from_args(args, nx: int) -> np.ndarray:
    x = Grid(nx).x
    if args.u0 is not None:
        u0 = read_profile(args.u0, "u0", nx)
        scale = max(1.0, float(np.max(np.abs(u0))))
        if abs(u0[0]) > 1e-6 * scale or abs(u0[-1]) > 1e-6 * scale:
            raise UserError(
                f"u0 must vanish at both ends (u(0)=0 and u(1)=U(0)=0); "
                f"got u0(0)={u0[0]:.3g}, u0(1)={u0[-1]:.3g}"
            )
        u0 = u0.copy()
        u0[0] = u0[-1] = 0.0
        return u0
    return np.asarray(sine_series(np.asarray(args.u0_sine), x))


def add_lam_args(p):
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument(
        "--nu", type=finite_float, help="lam(x) = 50 cos(nu arccos x) (paper: nu in [4, 9])"
    )
    g.add_argument(
        "--lam",
        metavar="FILE.npy",
        help="lam at n >= 5 equispaced points of [0,1], ends included (interpolated to --nx)",
    )


def workdir_of(args, cfg) -> Path:
    """--workdir, or the config's default run folder (rdjax.config.default_workdir)."""
    return Path(args.workdir) if getattr(args, "workdir", None) else default_workdir(cfg)


def refuse_overwrite(out: Path, overwrite: bool) -> None:
    """UserError unless ``out`` is new or --overwrite was given."""
    if Path(out).exists() and not overwrite:
        raise UserError(f"{out} exists; pass --overwrite to replace it")


def split_cases(workdir, cfg: Config, split: str, n: int):
    """(lam (n, nx), u0 (n, nx)) of n trajectories evenly spaced through a data split, for the
    experiments that run a controller on part of one (``--split S --n N``)."""
    ts = load_split(workdir, cfg, split)
    if not 1 <= n <= len(ts.nu):
        raise UserError(f"--n must be in 1..{len(ts.nu)} for the {split} split, got {n}")
    idx = np.linspace(0, len(ts.nu) - 1, n).round().astype(int)
    return ts.lam[idx], initial_condition(ts.u0_coeffs[idx], ts.x)


def spread(m) -> dict:
    """The median / p90 of E_U and the median norm u(T) of one controller's Metrics (as
    ``rdjax.eval.metrics.summary_stats`` gives them)."""
    st = summary_stats({"m": m})["m"]
    return {k: st[k] for k in ("E_U_median", "E_U_p90", "l2T_median")}


def write_rows(rows: list[dict], path) -> list[dict]:
    """``rows`` written as JSON to ``path`` (atomically) where a path is given; returns them."""
    if path is not None:
        atomic_write_json(path, rows)
    return rows


def run_experiment(main, *, lines=None, code: int = 1):
    """The command line of an ``experiments/`` script: ``main()``'s rows printed as JSON lines
    (or as ``lines(rows)``), exit 0; a UserError is one line on stderr and exit ``code``."""
    try:
        rows = main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(code) from None
    for text in (lines(rows) if lines else map(json.dumps, rows)):
        print(text)
    raise SystemExit(0)


class Progress:
    """A tqdm bar on stderr, redrawn every second by a helper thread so that its clock moves
    during a long compile or chunk.  ``update(k, total)`` from the library's progress
    callbacks; ``training(event, info)`` is ``train_model``'s callback (one tick per optimiser
    step; epoch, losses and best in the bar).  A context manager; disabled, it does nothing."""

    def __init__(self, desc: str, unit: str, *, enabled: bool = True):
        self.desc, self.unit, self.enabled = desc, unit, enabled
        self.bar = None
        self._stop = threading.Event()
        self._thread = None

    def __enter__(self):
        return self

    def _open(self, total: int, initial: int = 0) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=total, initial=initial, unit=self.unit, desc=self.desc,
                        file=sys.stderr, dynamic_ncols=True)
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()

    def update(self, k: int, total: int) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            self._open(total)
        self.bar.total = total
        self.bar.update(k)

    def training(self, event: str, info: dict) -> None:
        if not self.enabled:
            return
        if event == "start" and self.bar is None:
            per = info["steps_per_epoch"]
            self.desc = f"epoch {info['start_epoch']}/{info['epochs']}"
            self._open(info["epochs"] * per, initial=info["start_epoch"] * per)
        elif event == "step" and self.bar is not None:
            self.bar.update(1)
        elif event == "epoch" and self.bar is not None:
            self.bar.set_description(f"epoch {info['epoch']}/{info['epochs']}", refresh=False)
            self.bar.set_postfix(train=f"{info['train_loss']:.3e}", val=f"{info['val_loss']:.3e}",
                                 best=f"{info['best_val']:.3e}", refresh=False)

    def _beat(self) -> None:
        while not self._stop.wait(1.0):
            bar = self.bar
            if bar is not None:
                bar.refresh()

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.bar is not None:
            self.bar.close()
        return False
