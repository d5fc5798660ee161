"""The long-horizon check (rdjax.eval.horizon) of every committed model: Table 1's cases
(nu = 4.3, 6.5, 8.8, u0 = sin(pi x)) run to T = 30 s, judged decays / stalls / grows.
Writes pretrained/long_horizon-<config>.json, which the model cards quote and
tests/test_pretrained.py checks against a fresh run.

    python experiments/long_horizon.py        # about 2.5 min on the 2-core CPU
"""

from __future__ import annotations

import time
from pathlib import Path

import rdjax  # noqa: F401
from rdjax.cli.common import run_experiment
from rdjax.config import get_config
from rdjax.data.sampling import sim_config
from rdjax.eval.controllers import build_controllers
from rdjax.eval.horizon import long_horizon, summary
from rdjax.io import atomic_write_json

PRE = Path(__file__).resolve().parents[1] / "pretrained"
T_LONG = 30.0
NUS = (4.3, 6.5, 8.8)
# config -> the committed models evaluated together (role=name), as in their Table 1
GROUPS = {
    "paper": ("mse=paper-mse", "mod=paper-mod", "finetuned=paper-finetuned",
              "deeponet=paper-deeponet", "kernel-operator=paper-kernel-operator"),
    "paper-05ms": ("lti=paper-05ms-lti-lead", "lti-finetuned=paper-05ms-lti-floor-finetuned",
                   "finetuned=paper-05ms-finetuned-sm2"),
}


def measure(config: str, specs=None) -> dict:
    cfg = get_config(config)
    sim = sim_config(cfg.data)
    ctrls, params, sources = build_controllers(cfg, sim, Path("/nonexistent"),
                                               list(specs or GROUPS[config]), lambda s: None)
    ctrls = {k: v for k, v in ctrls.items() if k != "open-loop"}
    t0 = time.perf_counter()
    rows = long_horizon(sim, ctrls, params, NUS, T=T_LONG)
    models = {role: Path(p).name for role, p in sources.items()}
    return {"config": config, "T": T_LONG, "models": models, "rows": rows,
            "seconds": round(time.perf_counter() - t0, 1)}


def path_of(config: str) -> Path:
    return PRE / f"long_horizon-{config}.json"


def main(argv=None) -> list[str]:
    lines = []
    for config in GROUPS:
        rec = measure(config)
        atomic_write_json(path_of(config), rec)
        lines.append(f"{path_of(config).name} ({rec['seconds']:.0f} s): {summary(rec['rows'])}")
    return lines


if __name__ == "__main__":
    run_experiment(main, lines=lambda lines: lines)
