"""The long-horizon check (rdjax.eval.horizon) of every committed model: Table 1's cases
(nu = 4.3, 6.5, 8.8, u0 = sin(pi x)) run to T = 30 s, judged decays / stalls / grows.
Writes pretrained/long_horizon-<config>.json, which the model cards quote and
tests/test_pretrained.py checks against a fresh run.

    python experiments/long_horizon.py        # about 2.5 min on the 2-core CPU

It also runs every committed DeepONet-LSTM on issue #24's grid (11 nu in [4, 9] x 4 u0, to
T = 30 s) and writes pretrained/long_horizon_grid.json (``--grid-only``: that part alone); each
row also holds how far norm u climbs back after T = 2 s (rdjax.eval.horizon.climb).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

import rdjax  # noqa: F401
from rdjax.cli.common import run_experiment
from rdjax.config import get_config
from rdjax.data.sampling import sim_config
from rdjax.eval.controllers import build_controllers
from rdjax.eval.horizon import CLIMB, climbing, long_horizon, summary, verdicts
from rdjax.eval.robustness import initial_conditions
from rdjax.io import atomic_write_json
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.families import chebyshev_lam

PRE = Path(__file__).resolve().parents[1] / "pretrained"
T_LONG = 30.0
NUS = (4.3, 6.5, 8.8)
# record -> (config, the committed models evaluated together (role=name), as in their Table 1)
GROUPS = {
    "paper": ("paper", ("mse=paper-mse", "mod=paper-mod", "finetuned=paper-finetuned",
                        "deeponet=paper-deeponet", "kernel-operator=paper-kernel-operator")),
    "paper-05ms": ("paper-05ms", ("lti=paper-05ms-lti-lead",
                                  "lti-finetuned=paper-05ms-lti-floor-finetuned",
                                  "finetuned=paper-05ms-finetuned-sm2")),
    "paper-05ms-lstm-lead": ("paper-05ms", ("finetuned=paper-05ms-lstm-lead",)),
    "paper-05ms-lstm-swa": ("paper-05ms", ("finetuned=paper-05ms-lstm-swa",)),
    "paper-05ms-lstm-swa2": ("paper-05ms", ("finetuned=paper-05ms-lstm-swa2",)),
}


def measure(record: str, specs=None) -> dict:
    config, group = GROUPS[record]
    cfg = get_config(config)
    sim = sim_config(cfg.data)
    ctrls, params, sources = build_controllers(cfg, sim, Path("/nonexistent"),
                                               list(specs or group), lambda s: None)
    ctrls = {k: v for k, v in ctrls.items() if k != "open-loop"}
    t0 = time.perf_counter()
    rows = long_horizon(sim, ctrls, params, NUS, T=T_LONG)
    models = {role: Path(p).name for role, p in sources.items()}
    return {"config": config, "T": T_LONG, "models": models, "rows": rows,
            "seconds": round(time.perf_counter() - t0, 1)}


def path_of(record: str) -> Path:
    return PRE / f"long_horizon-{record}.json"


# issue #24's grid for the DeepONet-LSTMs: 11 nu across the training range, u0 = sin(pi x)
# and the robustness study's three other initial conditions
GRID_NUS = tuple(float(v) for v in np.linspace(4.0, 9.0, 11))
GRID_PATH = PRE / "long_horizon_grid.json"


def grid_cases(x) -> tuple[np.ndarray, np.ndarray, list[tuple[float, str]]]:
    """(lams, u0s, [(nu, u0 name)]): every nu of GRID_NUS with each of the four u0."""
    u0 = {"sin(pi x)": np.sin(np.pi * x), **initial_conditions(x)}
    u0["sin(pi x)"][[0, -1]] = 0.0
    keys = [(nu, name) for nu in GRID_NUS for name in u0]
    lams = np.stack([np.asarray(chebyshev_lam(nu, x)) for nu, _ in keys])
    return lams, np.stack([u0[name] for _, name in keys]), keys


def measure_grid(name: str) -> dict:
    """The verdict of the committed model ``name`` on every case of the grid, to T = 30 s."""
    ld = load_neural_controller(name, kind="neural")
    sim = sim_config(ld.config.data)
    lams, u0s, keys = grid_cases(np.asarray(sim.x))
    t0 = time.perf_counter()
    ctrl = {"net": (ld.controller, ld.control_every(sim.dt_sample))}
    net = verdicts(sim, ctrl, {"net": ld.params}, lams, u0s, T=T_LONG)["net"]
    rows = [dict(nu=round(nu, 4), u0=u0, **v) for (nu, u0), v in zip(keys, net)]
    fails = [f"nu {r['nu']:g} {r['u0']}: {r['verdict']}" for r in rows if r["verdict"] != "decays"]
    climbs = [f"nu {r['nu']:g} {r['u0']}: {r['climb']:.1f}x" for r in climbing(rows)]
    return {"model": name, "T": T_LONG, "rows": rows, "decays_everywhere": not fails,
            "fails": fails, "climbs": climbs, "seconds": round(time.perf_counter() - t0, 1)}


def lstm_names() -> list[str]:
    index = json.loads((PRE / "index.json").read_text())["models"]
    return [m["name"] for m in index if m["kind"] == "deeponet-lstm"]


def main(argv=None) -> list[str]:
    argv = sys.argv[1:] if argv is None else argv
    lines = []
    if "--grid-only" not in argv:
        for record in GROUPS:
            rec = measure(record)
            atomic_write_json(path_of(record), rec)
            lines.append(f"{path_of(record).name} ({rec['seconds']:.0f} s): "
                         f"{summary(rec['rows'])}")
    grid = {name: measure_grid(name) for name in lstm_names()}
    atomic_write_json(GRID_PATH, grid)
    for name, rec in grid.items():
        lines.append(f"{GRID_PATH.name} {name} ({rec['seconds']:.0f} s): "
                     + ("decays everywhere" if rec["decays_everywhere"]
                        else "not everywhere: " + "; ".join(rec["fails"]))
                     + (f"; climbs back {CLIMB:g}x or more after T = 2 s in {len(rec['climbs'])}"
                        f" of {len(rec['rows'])} cases" if rec["climbs"] else ""))
    return lines


if __name__ == "__main__":
    run_experiment(main, lines=lambda lines: lines)
