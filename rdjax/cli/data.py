"""CLI of the data stage: ``rdjax data --config NAME|FILE [--set F=V] [--seed S] [--workdir D]``."""

from __future__ import annotations

import contextlib
import os
import re
import sys

from rdjax.cli.common import Progress, add_run_args, config_of, workdir_of
from rdjax.data.devices import cpu_pool_env, is_primary, join_cluster, primary_lock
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
    cfg = config_of(args, {"chunk_lam": "data.chunk_lam"})
    seed = cfg.seed if args.seed is None else args.seed
    workdir = workdir_of(args, cfg)
    if (workdir / "data").exists() and not (workdir / "data").is_dir():
        raise UserError(f"{workdir / 'data'} exists and is not a directory")
    with joined(args, workdir):
        with Progress("rdjax data", "traj", enabled=not args.no_progress and is_primary()) as bar:
            done = [0]

            def progress(n: int, total: int) -> None:  # make_dataset reports the running count
                bar.update(n - done[0], total)
                done[0] = n

            summary = make_dataset(cfg, seed=seed, workdir=workdir, progress=progress,
                                   force=args.force)
        if is_primary():
            for line in summary_lines(summary):
                print(line)


def add_cluster_args(p) -> None:
    """--distributed and the options that name the cluster by hand (also for rdjax train)."""
    g = p.add_argument_group(
        "several processes", "one process per host (or per device), every one running the "
        "same command on a shared --workdir (docs/cli.md, 'Several processes')")
    g.add_argument("--distributed", action="store_true",
                   help="join a multi-process JAX run first (jax.distributed.initialize: "
                   "detects SLURM / Open MPI, else needs the three options below)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0 (default: $JAX_COORDINATOR_ADDRESS, or what "
                   "the cluster gives)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N",
                   help="number of processes")
    g.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="this process's id, 0..N-1 (0 writes the shared files)")
    g.add_argument("--join-timeout", type=float, default=300.0, metavar="S",
                   help="give up (one line, exit 2) if the cluster is not complete after S "
                   "seconds (default 300)")


@contextlib.contextmanager
def joined(args, workdir):
    """Join the cluster where --distributed asks for it, and hold the workdir lock on process
    0 (without --distributed, rdjax.cli.main holds it)."""
    if not args.distributed:
        given = [f for f in ("coordinator", "num_processes", "process_id")
                 if getattr(args, f) is not None]
        if given:
            raise UserError(f"--{given[0].replace('_', '-')} needs --distributed")
        yield
        return
    if not args.join_timeout > 0:
        raise UserError(f"--join-timeout must be > 0, got {args.join_timeout}")
    join_cluster(coordinator=args.coordinator, num_processes=args.num_processes,
                 process_id=args.process_id, timeout=args.join_timeout)
    import jax

    try:
        with primary_lock(workdir, f"rdjax {args.command} --distributed --workdir {workdir}"):
            yield
    except UserError:
        _exit_at_once(2)
        raise
    except jax.errors.JaxRuntimeError as e:  # typically: a peer died (its sockets closed)
        _exit_at_once(2)
        raise UserError(f"process {jax.process_index()} of {jax.process_count()}: the run "
                        f"failed: {str(e).splitlines()[0][:300]}") from None
    except Exception:  # a bug: its traceback, then out
        _exit_at_once(1)
        raise


def _exit_at_once(code: int) -> None:
    """A process that failed leaves as soon as its one-line error is out, without waiting at
    jax's shutdown barrier for peers that may never come (a minute, then a C++ abort); the
    others see its sockets close.  Registered after jax's own exit handler, so it runs first."""
    import atexit

    def leave():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)

    atexit.register(leave)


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
    p.add_argument("--force", action="store_true",
                   help="regenerate even if a complete matching data set exists")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_cluster_args(p)
    p.set_defaults(func=cmd_data)
