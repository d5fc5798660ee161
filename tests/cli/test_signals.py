"""SIGINT and SIGTERM at random moments of every long command (slow tier).

Each try runs the real command line (``python -m rdjax``, which installs rdjax's signal
handling) in a fresh copy of a tiny run folder, sends SIGINT or SIGTERM after a random delay,
and asserts: exit code 130 / 143 (or 0 when the command finished first), within 3 s of the
signal; stderr ending with the one line ``rdjax CMD: interrupted (SIGxxx)``, with no
traceback and no fatal error; and in the folder no temporary file or folder, no workdir
lock, every file that was there before unchanged, and every new file complete (each .npz and
.json reads back, no orbax temporary checkpoint).
"""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

TRIES = 10  # interrupted tries per command (tries that finish first do not count)
MAX_DELAY = 12.0  # s after the start; every command below runs longer than this here
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}

COMMANDS = {
    "data": "data --config tiny --workdir {fresh} --no-progress",
    "train": "train --config tiny --loss mod --workdir {wd} --no-progress",
    "kernel-operator": "kernel-operator --config tiny --epochs 50 --workdir {wd}",
    "dagger": "dagger --config tiny --workdir {wd} --from {wd}/models/deeponet-lstm-mse "
              "--rounds 1 --epochs 2",
    "finetune": "finetune --config tiny --workdir {wd} --from {wd}/models/deeponet-lstm-mse "
                "--steps 10",
    "eval": "eval --config tiny --workdir {wd} --no-progress",
    "robustness": "robustness --config tiny --workdir {wd}",
    "reproduce": "reproduce paper-mse --tiny --workdir {fresh}",
    "simulate": "simulate --nu 6.5 --u0-sine 1 --controller backstepping --T 20 "
                "--out {wd}/sim.npz",
}
DELAY = {"simulate": 3.0}  # its run is short


def rdjax(*args: str) -> None:
    r = subprocess.run([sys.executable, "-m", "rdjax", *args], env=ENV, capture_output=True,
                       text=True)
    assert r.returncode == 0, f"rdjax {' '.join(args)}:\n{r.stderr[-3000:]}"


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A tiny run folder with data and one trained model (mse)."""
    wd = tmp_path_factory.mktemp("sigbase") / "run"
    rdjax("data", "--config", "tiny", "--workdir", str(wd), "--no-progress")
    rdjax("train", "--config", "tiny", "--loss", "mse", "--workdir", str(wd), "--no-progress")
    return wd


def snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


def leftovers(root: Path) -> list[str]:
    """Temporary files and folders of rdjax's atomic writers and orbax, and locks."""
    bad = []
    for p in root.rglob("*"):
        n = p.name
        if n.endswith(".tmp") or n == ".rdjax.lock" or "orbax-checkpoint-tmp" in n:
            bad.append(str(p))
        elif p.is_dir() and n.startswith(".") and not n.endswith(".resume") \
                and not p.is_symlink():
            bad.append(str(p))  # atomic_dir's hidden sibling (not a stage's resume state)
    return bad


def incomplete(root: Path, before: dict[str, str]) -> list[str]:
    bad = []
    for rel in sorted(set(snapshot(root)) - set(before)):
        p = root / rel
        try:
            if p.suffix == ".npz":
                with np.load(p, allow_pickle=False) as z:
                    [z[k] for k in z.files]
            elif p.suffix == ".json":
                json.loads(p.read_text())
            elif p.suffix == ".jsonl":  # may be empty (a stage's history before its first epoch)
                [json.loads(line) for line in p.read_text().splitlines()]
            elif p.stat().st_size == 0 and p.suffix in (".md", ".png"):
                bad.append(rel)
        except Exception as e:  # noqa: BLE001  (any failure to read back is the finding)
            bad.append(f"{rel}: {type(e).__name__}")
    return bad


@pytest.mark.parametrize("command", list(COMMANDS))
def test_signal_at_random_moments(command, base, tmp_path):
    rng = np.random.default_rng(list(COMMANDS).index(command))
    outcomes = []
    interrupted = 0
    for i in range(3 * TRIES):
        if interrupted == TRIES:
            break
        root = tmp_path / f"try{i}"
        wd = root / "run"
        shutil.copytree(base, wd, symlinks=True)
        argv = COMMANDS[command].format(wd=wd, fresh=root / "fresh").split()
        before = snapshot(root)
        sig = (signal.SIGINT, signal.SIGTERM)[int(rng.integers(2))]
        delay = float(rng.uniform(0.3, DELAY.get(command, MAX_DELAY)))
        proc = subprocess.Popen([sys.executable, "-m", "rdjax", *argv], env=ENV,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(delay)
        sent = time.monotonic()
        proc.send_signal(sig)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
            pytest.fail(f"{command}: no exit 30 s after {sig.name} at {delay:.1f} s")
        stop = time.monotonic() - sent
        where = f"{command}: {sig.name} at {delay:.1f} s"
        if proc.returncode == 0:  # finished before the signal
            outcomes.append((delay, sig.name, 0, stop))
            continue
        interrupted += 1
        outcomes.append((delay, sig.name, proc.returncode, stop))
        assert proc.returncode == 128 + sig, f"{where}: exit {proc.returncode}\n{err[-2000:]}"
        assert stop < 3.0, f"{where}: took {stop:.1f} s to stop"
        lines = err.strip().splitlines()
        assert lines and lines[-1] == f"rdjax {command}: interrupted ({sig.name})", \
            f"{where}: stderr ends {lines[-3:]}"
        assert "Traceback" not in err and "Fatal" not in err, f"{where}:\n{err[-2000:]}"
        assert leftovers(root) == [], f"{where}: left {leftovers(root)}"
        after = snapshot(root)
        changed = [k for k, h in before.items() if after.get(k) != h]
        assert changed == [], f"{where}: changed or removed {changed}"
        assert incomplete(root, before) == [], f"{where}: incomplete {incomplete(root, before)}"
        shutil.rmtree(root)
    assert interrupted == TRIES, f"{command}: only {interrupted} tries were interrupted"
    print(f"\n{command}: " + ", ".join(f"{d:.1f}s {s} -> {c} in {t:.2f}s"
                                         for d, s, c, t in outcomes))
