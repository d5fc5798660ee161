"""CLI of the data stage: ``rdjax data --config NAME|FILE [--set F=V] [--seed S] [--workdir D]``."""

from __future__ import annotations

import os
import re

from rdjax.cli.common import Progress, add_run_args, config_of, workdir_of
from rdjax.data.devices import cpu_pool_env
from rdjax.data.generate import make_dataset, summary_lines
from rdjax.errors import UserError


def _seed(s: str) -> int:
    import argparse

    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {s!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def _forced_cpu_devices() -> int:
    """CPU devices requested through the environment (before jax starts its backend)."""
    n = 1
    m = re.search(r"--xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    if m:
        n = max(n, int(m.group(1)))
    v = os.environ.get("JAX_NUM_CPU_DEVICES", "")
    if v.strip().isdigit():
        n = max(n, int(v))
    return n


def cmd_data(args) -> None:
    # must happen before jax creates its CPU client (see rdjax.data.cpu_pool_env)
    os.environ.update(cpu_pool_env(_forced_cpu_devices()))

    if args.distributed:
        import jax

        try:
            jax.distributed.initialize()
        except Exception as e:  # any failure to join the cluster is reported as one line
            raise UserError(f"jax.distributed.initialize() failed: {e}".splitlines()[0]) from None
    cfg = config_of(args, {"chunk_lam": "data.chunk_lam"})
    seed = cfg.seed if args.seed is None else args.seed
    workdir = workdir_of(args, cfg)
    if (workdir / "data").exists() and not (workdir / "data").is_dir():
        raise UserError(f"{workdir / 'data'} exists and is not a directory")
    with Progress("rdjax data", "traj", enabled=not args.no_progress) as bar:
        done = [0]

        def progress(n: int, total: int) -> None:  # make_dataset reports the running count
            bar.update(n - done[0], total)
            done[0] = n

        summary = make_dataset(cfg, seed=seed, workdir=workdir, progress=progress,
                               force=args.force)
    for line in summary_lines(summary):
        print(line)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "data",
        help="closed-loop data set under backstepping output feedback",
        description=(
            "Sample lam = 50 cos(nu arccos x) and sine-series initial conditions, simulate the "
            "backstepping output-feedback closed loop for every pair, split by lam into "
            "train/val/test and write <workdir>/data (train/val/test.npz, meta.json). "
            "Resumes an interrupted run; a complete, matching data set is kept."
        ),
    )
    add_run_args(p, workdir=False, required=True)
    p.add_argument("--seed", type=_seed, default=None,
                   help="generating seed (default: the config's seed)")
    p.add_argument("--workdir", default=None, metavar="DIR",
                   help="run directory (default runs/<config>); data go to DIR/data")
    p.add_argument("--chunk-lam", type=int, default=None, metavar="N",
                   help="lam per chunk = per device per step (default: the config's); sets "
                   "memory per device, and the stored bytes (at the 1e-13 level) with it")
    p.add_argument("--distributed", action="store_true",
                   help="multi-host: call jax.distributed.initialize() first (every host runs "
                   "the same command on a shared --workdir)")
    p.add_argument("--force", action="store_true",
                   help="regenerate even if a complete matching data set exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_data)
