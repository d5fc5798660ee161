"""``python -m rdjax``."""

from rdjax.cli import run

run()
