"""The parser and the dispatch of ``rdjax <command> ...``: unknown options named, the workdir
lock taken for the commands that write one, UserError -> one line and exit 2,
KeyboardInterrupt (SIGINT, or SIGTERM through ``rdjax.cli.signals``) -> one line and 130 /
143.  Each command lives in its own module with ``register(subparsers)``.
"""

from __future__ import annotations

import argparse
import difflib
import importlib
import shlex
import sys
from pathlib import Path

import jax

import rdjax
from rdjax.cli import signals
from rdjax.cli.common import workdir_of
from rdjax.errors import UserError
from rdjax.io import workdir_lock
from rdjax.overrides import load_config

# each exposes ``register(subparsers)``, in the order of the pipeline
_STAGE_MODULES = ("rdjax.cli.simulate", "rdjax.cli.data", "rdjax.cli.train", "rdjax.cli.eval",
                  "rdjax.cli.finetune", "rdjax.cli.combine", "rdjax.cli.kernel_op",
                  "rdjax.cli.robust", "rdjax.cli.dagger", "rdjax.cli.reproduce")


# the commands that write a workdir: one at a time there (rdjax.io.workdir_lock); reproduce
# takes its own workdir's lock, and its stages nest inside it
_WRITERS = ("data", "train", "finetune", "dagger", "kernel-operator")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's default prints the usage too)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="rdjax", description="Neural-operator output-feedback boundary control "
                 "of reaction-diffusion PDEs.")
    ap.add_argument("--version", action="version",
                    version=f"rdjax {rdjax.__version__} (jax {jax.__version__})")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    for mod in _STAGE_MODULES:
        importlib.import_module(mod).register(sub)
    # reproduce runs the other commands: it is handed this module's main (no import cycle)
    sub.choices["reproduce"].set_defaults(run_command=main)
    return ap


def _unknown_option(ap, argv: list[str]) -> str | None:
    """The first --option of argv its command does not have, with the closest one it has
    (argparse would first report a missing required option instead, which misleads)."""
    sub = next(a for a in ap._actions if isinstance(a, argparse._SubParsersAction))
    cmd = next((a for a in argv if not a.startswith("-")), None)
    if cmd not in sub.choices:
        return None
    known = [o for o in sub.choices[cmd]._option_string_actions if o.startswith("--")]
    for tok in argv[argv.index(cmd) + 1:]:
        if tok == "--":
            break
        if not tok.startswith("--") or len(tok) < 3 or tok[2].isdigit():
            continue
        opt = tok.split("=", 1)[0]
        if opt in known or any(k.startswith(opt) for k in known):  # argparse's abbreviations
            continue
        near = difflib.get_close_matches(opt, known, n=1)
        return f"unknown option {opt}" + (f" (did you mean {near[0]}?)" if near else "")
    return None


_depth = [0]  # main() calls running in this process (reproduce runs its stages through it)


def main(argv: list[str] | None = None) -> int:
    _depth[0] += 1
    try:
        return _main(argv)
    finally:
        _depth[0] -= 1


def _main(argv: list[str] | None) -> int:
    ap = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    bad = _unknown_option(ap, argv)
    if bad is not None:
        cmd = next(a for a in argv if not a.startswith("-"))
        sys.stderr.write(f"rdjax {cmd}: error: {bad}\n")
        return 2
    args = ap.parse_args(argv)
    if _depth[0] == 1:
        signals.set_command(args.command)
    out = getattr(args, "out", None)
    try:
        if args.command in ("kernels", "simulate") and out is not None and Path(out).is_dir():
            raise UserError(f"--out {out} is a directory")
        # a --distributed run has one process per host on a shared workdir: the command takes
        # the lock itself, on process 0, once it has joined the cluster
        if args.command in _WRITERS and not getattr(args, "distributed", False):
            wd = workdir_of(args, load_config(args.config))
            with workdir_lock(wd, shlex.join(["rdjax", *argv])):
                args.func(args)
        else:
            args.func(args)
    except UserError as e:
        sys.stderr.write(f"rdjax {args.command}: error: {e}\n")
        return 2
    except OSError as e:  # a full disk, a folder it may not write: the writes were atomic,
        # so the previous outputs are as they were
        where = f": {e.filename}" if e.filename else ""
        sys.stderr.write(f"rdjax {args.command}: error: cannot write{where}: "
                         f"{e.strerror or e} (the previous outputs are untouched)\n")
        return 1
    except KeyboardInterrupt:
        if _depth[0] > 1:  # a stage of reproduce: the outer command reports it
            raise
        return signals.report()
    return 0

