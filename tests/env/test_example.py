"""experiments/env_imitation.py end to end at a toy size (slow tier: it compiles five closed
loops)."""

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_env_imitation_runs_and_writes_its_results(tmp_path):
    spec = importlib.util.spec_from_file_location(
        "env_imitation", ROOT / "experiments" / "env_imitation.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rows = mod.main(["--out", str(tmp_path), "--episodes", "4", "--rounds", "1",
                     "--test", "2", "--features", "8"])
    assert [r["round"] for r in rows if "round" in r] == [0, 1]
    evals = [r for r in rows if "controller" in r]
    names = {r["controller"] for r in evals}
    assert names == {"digital-backstepping", "imitation", "paper-mod"}
    db = [r for r in evals if r["controller"] == "digital-backstepping" and r["nu"] != "test"]
    assert all(r["E_U_vs_digital"] == 0.0 and r["norm_uT"] < 1e-5 for r in db)
    assert (tmp_path / "closed_loop.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["rows"] == evals and saved["policy_weights"] == 9 * 57
