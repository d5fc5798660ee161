"""Several processes, really (issue 22, item 4): two CPU processes on this machine joined by
``jax.distributed`` (coordinator on 127.0.0.1, jax's default gloo CPU collectives, one CPU
device each) against one process with two CPU devices.  ``rdjax data --distributed`` writes
the same bytes, ``rdjax train --distributed`` the same loss history and weights; a cluster
that does not form is one line and exit code 2.  Every process is a subprocess with a hard
time limit; both are killed on a failure."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

LIMIT = 240  # seconds, per command (both processes together)
FILES = ("train.npz", "val.npz", "test.npz", "meta.json")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict:
    """The environment of a process with ``devices`` CPU devices."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    env["XLA_FLAGS"] = " ".join(flags)
    env["JAX_NUM_CPU_DEVICES"] = str(devices)
    return env


def _cmd(*args) -> list[str]:
    return [sys.executable, "-m", "rdjax", *map(str, args), "--no-progress"]


def one_process(cwd: Path, *args) -> subprocess.CompletedProcess:
    """``rdjax ARGS`` as one process with two CPU devices."""
    r = subprocess.run(_cmd(*args), cwd=cwd, env=_env(2), capture_output=True, text=True,
                       timeout=LIMIT)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def processes(cwd: Path, *args, ids=(0, 1), n: int = 2, join_timeout: float = 60,
              port: int | None = None) -> list[dict]:
    """``rdjax ARGS --distributed ...`` as the processes ``ids`` of an n-process run (one CPU
    device each): [{"rc", "out", "err"}] in the order of ``ids``."""
    port = port or _free_port()
    logs, procs = [], []
    try:
        for i in ids:
            out, err = cwd / f"p{i}-{port}.out", cwd / f"p{i}-{port}.err"
            logs.append((out, err))
            with open(out, "w") as fo, open(err, "w") as fe:
                procs.append(subprocess.Popen(
                    _cmd(*args, "--distributed", "--coordinator", f"127.0.0.1:{port}",
                         "--num-processes", n, "--process-id", i, "--join-timeout",
                         join_timeout),
                    cwd=cwd, env=_env(1), stdout=fo, stderr=fe))
        deadline = time.monotonic() + LIMIT
        for p in procs:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        pytest.fail(f"rdjax {args[0]} over {n} processes ran past {LIMIT} s")
    finally:
        for p in procs:  # on any failure: neither process outlives the test
            if p.poll() is None:
                p.kill()
                p.wait()
    return [{"rc": p.returncode, "out": o.read_text(), "err": e.read_text()}
            for p, (o, e) in zip(procs, logs, strict=True)]


def _ok(runs: list[dict]) -> list[dict]:
    for i, r in enumerate(runs):
        assert r["rc"] == 0, f"process {i}: {r['err'][-3000:]}"
    return runs


@pytest.fixture(scope="module")
def data_runs(tmp_path_factory):
    """The tiny data set made by one process with two devices (one/) and by two processes
    with one device each (two/)."""
    root = tmp_path_factory.mktemp("distributed")
    t0 = time.perf_counter()
    one_process(root, "data", "--config", "tiny", "--workdir", root / "one")
    t1 = time.perf_counter()
    runs = _ok(processes(root, "data", "--config", "tiny", "--workdir", root / "two"))
    t2 = time.perf_counter()
    print(f"\nrdjax data --config tiny: 1 process x 2 devices {t1 - t0:.1f} s, "
          f"2 processes x 1 device {t2 - t1:.1f} s")
    return root, runs


def test_data_on_two_processes_has_the_same_bytes(data_runs):
    root, runs = data_runs
    one, two = root / "one" / "data", root / "two" / "data"
    for name in FILES:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name
    gen = json.loads((two / "generation.json").read_text())
    assert gen["processes"] == 2 and gen["n_devices"] == 2
    assert not (two / "chunks").exists()  # assembled once, by process 0, chunks removed
    assert not (root / "two" / ".rdjax.lock").exists()
    assert "20 trajectories" in runs[0]["out"] and runs[1]["out"] == ""  # process 0 reports

    # a second run finds the data set complete on every process
    again = _ok(processes(root, "data", "--config", "tiny", "--workdir", root / "two"))
    assert "already complete" in again[0]["out"]
    for name in FILES:
        assert (one / name).read_bytes() == (two / name).read_bytes(), name


def test_training_on_two_processes_has_the_same_losses(data_runs):
    from rdjax.models.checkpoint import load_trained

    root, _ = data_runs
    t0 = time.perf_counter()
    one_process(root, "train", "--config", "tiny", "--workdir", root / "one")
    t1 = time.perf_counter()
    runs = _ok(processes(root, "train", "--config", "tiny", "--workdir", root / "two"))
    t2 = time.perf_counter()
    mdir = Path("models") / "deeponet-lstm-mse"
    hist = [[json.loads(line) for line in (root / w / mdir / "history.jsonl").open()]
            for w in ("one", "two")]
    assert [r["epoch"] for r in hist[0]] == [r["epoch"] for r in hist[1]] == [1, 2, 3]
    keys = ("train_loss", "val_loss", "train_mse", "val_mse", "train_du", "train_amp", "lr")
    worst = max(abs(a[k] - b[k]) for a, b in zip(*hist, strict=True) for k in keys)
    print(f"\nrdjax train --config tiny: 1 process x 2 devices {t1 - t0:.1f} s, "
          f"2 processes x 1 device {t2 - t1:.1f} s; max |loss difference| {worst:.3g}")
    for a, b in zip(*hist, strict=True):
        for k in keys:
            assert abs(a[k] - b[k]) <= 1e-6 * max(1.0, abs(a[k])), (a["epoch"], k, a[k], b[k])
    p1 = load_trained(root / "one" / mdir)[4]
    p2 = load_trained(root / "two" / mdir)[4]
    import jax

    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p2), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    for f in ("loss.png", "config.json"):
        assert (root / "two" / mdir / f).is_file()
    assert "epochs 1-3" in runs[0]["out"] and runs[1]["out"] == ""
    assert not (root / "two" / ".rdjax.lock").exists()


def test_a_cluster_that_does_not_form_is_one_line(tmp_path):
    # process 1 without a coordinator, and process 0 without its peer, side by side
    lone1 = processes(tmp_path, "data", "--config", "tiny", "--workdir", tmp_path / "w1",
                      ids=(1,), join_timeout=2)
    lone0 = processes(tmp_path, "data", "--config", "tiny", "--workdir", tmp_path / "w0",
                      ids=(0,), join_timeout=2)
    for r, what in ((lone1[0], "no coordinator"), (lone0[0], "did not come")):
        assert r["rc"] == 2, r["err"][-2000:]
        lines = r["err"].strip().splitlines()
        assert len(lines) == 1 and what in lines[0], r["err"][-2000:]
    # the workdir lock, held by a live process: process 0 says who holds it, process 1 why
    wd = tmp_path / "held"
    wd.mkdir()
    (wd / ".rdjax.lock").write_text(json.dumps({"pid": os.getpid(), "command": "the test",
                                                "host": os.uname().nodename}))
    held = processes(tmp_path, "data", "--config", "tiny", "--workdir", wd)
    assert [r["rc"] for r in held] == [2, 2]
    assert "in use by process" in held[0]["err"].splitlines()[-1]
    assert "process 0 could not take the lock" in held[1]["err"].splitlines()[-1]
    assert (wd / ".rdjax.lock").is_file() and not (wd / "data").exists()
