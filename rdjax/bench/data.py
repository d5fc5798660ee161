"""Benchmarks of the data stage: the paper configuration (T = 2, dt_s = 1e-3, 10 u0 per lam)
on a subset of ``N_CHUNKS`` chunks of 100 lam, in a fresh subprocess (so that its start-up,
compilation and peak memory are its own).

Lines: the measured subset (whole process wall time, trajectories/s including compilation,
steady-state trajectories/s after the first chunk, peak RSS) and ``data_paper_wall_s_extrapolated``
= subset process wall + the remaining paper trajectories at the steady rate: an
extrapolation, not a measurement (``rdjax data --config paper`` measures the real thing)."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time

from rdjax.config import get_config, replace
from rdjax.data.generate import make_dataset

N_CHUNKS = 3


def _child(workdir: str, n_chunks: int) -> None:
    import resource

    paper = get_config("paper")
    cfg = replace(paper, data=replace(paper.data, n_lam=n_chunks * paper.data.chunk_lam))
    stamps = []
    t0 = time.perf_counter()
    s = make_dataset(cfg, seed=0, workdir=workdir,
                     progress=lambda d, t: stamps.append((time.perf_counter(), d)))
    wall = time.perf_counter() - t0
    (t1, d1), (t2, d2) = stamps[1], stamps[-1]
    print(json.dumps({
        "n": s["n_trajectories"], "wall": wall, "steady": (d2 - d1) / (t2 - t1),
        "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "paper_n": paper.data.n_lam * paper.data.n_ic, "devices": s["n_devices"],
    }))


def run():
    with tempfile.TemporaryDirectory(prefix="rdjax-bench-data-") as tmp:
        code = f"from rdjax.bench.data import _child; _child({tmp!r}, {N_CHUNKS})"
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           check=True)
        proc_wall = time.perf_counter() - t0
    m = json.loads(r.stdout.strip().splitlines()[-1])
    n = m["n"]
    yield {"name": f"data_paper_subset{n}_process_wall_s", "value": proc_wall, "unit": "s"}
    # make_dataset's own wall time over the subset, compilation included
    yield {"name": "data_paper_trajectories_per_second", "value": n / m["wall"],
           "unit": "trajectories/s"}
    # after the first chunk (compiled), on m["devices"] device(s)
    yield {"name": "data_paper_steady_trajectories_per_second", "value": m["steady"],
           "unit": "trajectories/s"}
    # not measured: subset process wall + the rest of the paper's 10,000 at the steady rate
    yield {"name": "data_paper_wall_s_extrapolated",
           "value": proc_wall + (m["paper_n"] - n) / m["steady"], "unit": "s"}
    yield {"name": f"data_paper_subset{n}_peak_rss_mb", "value": m["rss_mb"], "unit": "MB"}
