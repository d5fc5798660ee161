"""Command-line interface: ``rdjax <command> ...`` (also ``python -m rdjax``).

Every command validates its input first; a problem is reported as one line on stderr with
exit code 2 and no output file.  Output files are written atomically.  SIGINT and SIGTERM
end any command with exit code 130 / 143 and one line (``rdjax.cli.signals``).  The parser
and the dispatch live in ``rdjax.cli.app``; each command in its own module with
``register(subparsers)``, whose library call is one function of the layer below.

This package's own import is light (no jax): the console script installs the signal
handling before anything slow is imported.
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """Run one command in this process; returns its exit code (KeyboardInterrupt -> 130)."""
    from rdjax.cli.app import main as _main

    return _main(argv)


def build_parser():
    from rdjax.cli.app import build_parser as _build

    return _build()


def run() -> None:
    """The ``rdjax`` console script: main() under rdjax's signal handling (installed before
    jax is imported)."""
    import sys

    from rdjax.cli import signals

    signals.install()
    # named in an interruption's line before the parser (behind jax's import) knows it
    signals.set_command(next((a for a in sys.argv[1:] if not a.startswith("-")), ""))
    sys.exit(main())
