"""``make bench``: prints one JSON line {"name", "value", "unit"} per measurement.

Each stage contributes a module with ``run() -> Iterable[dict]``; run one with
``python -m rdjax.bench core`` (names: core, data, train, speed, env)."""

from __future__ import annotations

import importlib
import json
import sys

_MODULES = {"core": "rdjax.bench.core", "data": "rdjax.bench.data", "train": "rdjax.bench.train",
            "speed": "rdjax.bench.speed", "env": "rdjax.bench.env"}


def main(argv=None) -> int:
    names = (argv if argv is not None else sys.argv[1:]) or list(_MODULES)
    for n in names:
        if n not in _MODULES:
            sys.stderr.write(
                f"rdjax.bench: unknown benchmark group {n!r}; choose from {list(_MODULES)}\n"
            )
            return 2
        for rec in importlib.import_module(_MODULES[n]).run():
            print(json.dumps(rec), flush=True)
    return 0


