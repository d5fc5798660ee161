"""kill -9 and resume (issue #22, item 2), on the real command line.

For each of ``rdjax data``, ``train``, ``kernel-operator``, ``finetune`` and ``dagger`` on the
tiny config: start the command as a subprocess, SIGKILL it (after its first chunk or checkpoint
is on disk plus a random delay; for the cheap ones a second time, at a random time from its
start, wherever that lands), check that nothing under a final name is half-written, run the same
command again to the end, and compare with an uninterrupted run of it: the data set's files
byte for byte; for the training stages the history (less its timing fields), the metadata and
the final weights bit for bit (the CPU runs are deterministic).  A killed ``rdjax eval`` and
``rdjax robustness`` (which write everything at the end) rerun to the same tables, byte for
byte.  The uninterrupted reference runs are each stage's own command on the reference outputs
of the stages before it.

Every run is a subprocess; they run side by side (``SLOTS`` at a time, in background threads
started by the module fixture), and each test waits for its own and compares.  The killed runs
and their reruns share a JAX persistent compilation cache (a rerun skips most of its compiling;
an entry torn by the kill is only a warning and a recompile for jax); the reference runs of the
training stages compile cold, so their comparison also covers compiling in another process
(those of eval and robustness, which resume nothing, fill the cache for their killed runs).
The kill times come from generators seeded per command.  ``-s`` prints the table of every
kill (the fault, where it landed, what the rerun said it resumed from, what was lost) and the
CPU time of every process.
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
SEED = int(os.environ.get("RDJAX_KILL_SEED", "20240222"))  # another seed: other kill times
SLOTS = threading.BoundedSemaphore(3)  # processes at once (on 2 cores one compiles, ...)
ENV = {k: v for k, v in os.environ.items()
       if k != "PJRT_NPROC" and not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT"))}
OUTCOMES: list[dict] = []
CPU: list[tuple] = []  # (ref or kill, log name, CPU s, wall s) of every rdjax process


class Proc:
    """``rdjax ARGS`` running in the background, its output in ``log``."""

    def __init__(self, args, log: Path, *, cache: Path | None = None):
        self.args, self.log = [str(a) for a in args], log
        self.fh = open(log, "wb")
        self.t0 = time.monotonic()
        env = ENV if cache is None else {**ENV, "JAX_COMPILATION_CACHE_DIR": str(cache),
                                         "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
        self.p = subprocess.Popen([sys.executable, "-m", "rdjax", *self.args], cwd=ROOT,
                                  env=env, stdout=self.fh, stderr=subprocess.STDOUT)

    def cpu(self) -> float:
        """CPU seconds (user + system, all threads) used so far, from /proc; the last value
        read while it ran."""
        try:
            f = Path(f"/proc/{self.p.pid}/stat").read_text().rsplit(")", 1)[1].split()
            self._cpu = (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
        return getattr(self, "_cpu", 0.0)

    def poll(self):
        self.cpu()
        return self.p.poll()

    def wait(self, timeout=1200) -> "Proc":
        while self.poll() is None and time.monotonic() - self.t0 < timeout:
            time.sleep(0.2)
        rc = self.p.wait(1)
        self.fh.close()
        self.seconds = time.monotonic() - self.t0
        CPU.append((self.log.parent.name, self.log.stem, self.cpu(), time.monotonic() - self.t0))
        assert rc == 0, f"rdjax {' '.join(self.args)} exited {rc}:\n{self.text()[-3000:]}"
        return self

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def kill(self) -> bool:
        """SIGKILL; False if it had already ended."""
        alive = self.poll() is None
        if alive:
            os.kill(self.p.pid, signal.SIGKILL)
        self.p.wait()
        self.fh.close()
        CPU.append((self.log.parent.name, self.log.stem, self.cpu(), time.monotonic() - self.t0))
        return alive


def run_to_end(args, log: Path, cache: Path | None = None) -> Proc:
    with SLOTS:
        return Proc(args, log, cache=cache).wait()


# ------------------------------------------------------------------------ the commands


def _args(name: str, wd: Path, src: Path | None = None) -> list:
    """Each stage's command: the tiny config, a few tens of seconds, a checkpoint often."""
    tiny = ["--config", "tiny", "--workdir", wd]
    return {
        # 20 chunks of 2 lam (compiling is most of a tiny run; then each chunk takes ~0.1 s)
        "data": ["data", *tiny, "--no-progress", "--set", "data.n_lam=40",
                 "--set", "data.chunk_lam=2"],
        "inputs": ["data", *tiny, "--no-progress"],  # the tiny data set the other stages read
        "train": ["train", *tiny, "--loss", "mod", "--epochs", "10", "--no-progress",
                  "--set", "train.ckpt_seconds=0"],
        "kernel-operator": ["kernel-operator", *tiny, "--epochs", "1500",
                            "--set", "kernel_op.resume_every=100"],
        "finetune": ["finetune", *tiny, "--from", src, "--out", wd / "models" / "ft",
                     "--steps", "40", "--batch", "2", "--n-val", "2",
                     "--set", "finetune.val_every=1", "--set", "finetune.resume_every=5"],
        "dagger": ["dagger", *tiny, "--from", src, "--out", wd / "models" / "dg",
                   "--rounds", "2", "--epochs", "2", "--cl-cases", "2",
                   "--set", "train.ckpt_seconds=0"],
        "eval": ["eval", *tiny, "--checkpoint", f"mod={src}", "--no-progress"],
        "robustness": ["robustness", *tiny, "--T", "0.5"],  # reference laws only: no models
    }[name]


# an evaluation resumes nothing (it writes its outputs together at the end): what its kill
# tests is that the rerun is whole and equal, so it may reuse the reference's compiled programs
EVALUATIONS = ("eval", "robustness")
NEEDS = {"data": None, "inputs": None, "robustness": None, "train": "inputs",
         "kernel-operator": "inputs", "finetune": "train", "dagger": "train", "eval": "train"}


class Pipeline:
    """Background jobs (threads) by name: "ref:X" an uninterrupted run of X, "kill:X" the
    kills of X and its final run; each waits for the reference runs it reads."""

    def __init__(self, root: Path):
        self.root, self.threads, self.results, self.errors = root, {}, {}, {}

    def add(self, key: str, fn) -> None:
        def run():
            try:
                self.results[key] = fn()
            except BaseException as e:  # re-raised in the test that waits for it
                self.errors[key] = e

        self.threads[key] = threading.Thread(target=run, name=key, daemon=True)
        self.threads[key].start()

    def wait(self, key: str, timeout: float = 1800):
        self.threads[key].join(timeout)
        if self.threads[key].is_alive():
            raise TimeoutError(f"{key} still running after {timeout} s")
        if key in self.errors:
            raise RuntimeError(f"background job {key} failed") from self.errors[key]
        return self.results[key]

    def prepare(self, name: str, wd: Path) -> Path | None:
        """Copy the stage's inputs (the reference data set) into ``wd``; the source model."""
        wd.mkdir(parents=True)
        if NEEDS[name] is None:
            return None
        shutil.copytree(self.wait("ref:inputs") / "data", wd / "data")
        if NEEDS[name] == "train":
            return self.wait("ref:train") / "models" / "deeponet-lstm-mod"
        return None

    def reference(self, name: str) -> Path:
        wd = self.root / "ref" / name
        src = self.prepare(name, wd)
        cache = self.root / "kill" / ".jax-cache" if name in EVALUATIONS else None
        run_to_end(_args(name, wd, src), self.root / "ref" / f"{name}.log", cache)
        return wd

    def killed(self, name: str, spec: dict) -> Path:
        wd = self.root / "kill" / name
        src = self.prepare(name, wd)
        if name in EVALUATIONS:  # after the reference, from its compiled programs
            self.wait(f"ref:{name}")
        kill_and_finish(name, _args(name, wd, src), wd, **spec(wd))
        return wd


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    import rdjax.models.checkpoint  # noqa: F401  (imported here, not first in a thread)
    import rdjax.models.controller  # noqa: F401
    import rdjax.models.kernel_operator  # noqa: F401

    pl = Pipeline(tmp_path_factory.mktemp("kill-resume"))
    (pl.root / "ref").mkdir()
    (pl.root / "kill").mkdir()
    # the longest chains first (robustness: two whole runs of ~2 min; inputs -> train -> dagger)
    order = ("robustness", "inputs", "train", "kernel-operator", "data", "dagger", "finetune",
             "eval")
    for name in order:  # every reference job exists before a job that waits for it
        pl.add(f"ref:{name}", lambda n=name: pl.reference(n))
    for name in order[:1] + order[2:]:
        pl.add(f"kill:{name}", lambda n=name: pl.killed(n, SPECS[n]))
    yield pl
    if OUTCOMES:
        print("\n| command | fault injected | landed | rerun | lost |\n|---|---|---|---|---|")
        for o in sorted(OUTCOMES, key=lambda o: o["command"]):
            print(f"| {o['command']} | {o['fault']} | {o['landed']} | {o['rerun']} | "
                  f"{o['lost']} |")
        for kind, name, cpu, wall in sorted(CPU):
            print(f"{kind}/{name}: {cpu:.0f} CPU s, {wall:.0f} s wall")
        print(f"{len(CPU)} rdjax processes, {sum(c[2] for c in CPU):.0f} CPU s in all")


# ------------------------------------------------------------------------ the kills


def kill_and_finish(name, args, wd: Path, *, tries, ready=lambda: True, landed, resumed):
    """For each (when, (lo, hi)) of ``tries``: start ``rdjax args`` and SIGKILL it at a time
    drawn from U(lo, hi), counted from its start (``when`` = "start"), from when ``ready()``
    (its first chunk or checkpoint is on disk: "ready") or from when ``when = (label,
    condition)`` holds, then check that nothing is half-written;
    then run it to the end.  ``landed(wd, output)``: (where the kill landed, the work it lost:
    done but not yet in a chunk or checkpoint); ``resumed(output)``: what the next run said it
    resumed from (None: nothing)."""
    rng = np.random.default_rng([SEED, sorted(NEEDS).index(name)])
    cache = wd.parent / ".jax-cache"  # the killed runs' compiled programs, for their reruns
    pending = None
    for i, (when, (lo, hi)) in enumerate(tries):
        with SLOTS:
            p = Proc(args, wd.parent / f"{name}-kill{i}.log", cache=cache)
            label, cond = {"start": (None, None), "ready": ("its first checkpoint", ready)}.get(
                when, when) if isinstance(when, str) else when
            while cond is not None and p.poll() is None and not cond():
                time.sleep(0.02)
            t_ready = time.monotonic() - p.t0
            delay = float(rng.uniform(lo, hi))
            end = time.monotonic() + delay
            while p.poll() is None and time.monotonic() < end:
                time.sleep(0.02)
            at = time.monotonic() - p.t0
            killed = p.kill()
        if pending is not None:
            pending["rerun"] = resumed(p.text()) or "(killed before it said)"
        fault = (f"SIGKILL {delay:.2f} s after {label} ({t_ready:.1f} s in)" if cond
                 else f"SIGKILL at a random {delay:.2f} s from its start")
        where, lost = landed(wd, p.text()) if killed else (
            f"the run had ended (rc {p.p.returncode}) before the kill", "nothing")
        pending = {"command": name, "fault": fault, "landed": f"{at:.1f} s in: {where}",
                   "rerun": "-", "lost": lost}
        OUTCOMES.append(pending)
        assert_nothing_torn(wd)
    final = run_to_end(args, wd.parent / f"{name}-final.log", cache)
    pending["rerun"] = f"{resumed(final.text()) or 'from nothing'} (ran {final.seconds:.0f} s)"
    junk = sorted(str(q.relative_to(wd)) for q in wd.rglob(".*")
                  if q.name != ".rdjax.lock" and ".resume" not in q.name)
    if junk:  # temporaries of a killed writer that nothing removes
        pending["lost"] += f"; left behind: {junk}"


def assert_nothing_torn(wd: Path) -> None:
    """Every file under a final name is whole: .npz loads, .json and .jsonl parse, .png ends
    with its IEND chunk, every orbax checkpoint folder reads back.  Temporary files and folders
    (hidden, beside their final name) and the dead process's lock are skipped."""
    from rdjax.models.checkpoint import read_meta

    def temporary(part: str) -> bool:
        return part.startswith(".") and not part.endswith((".resume", ".resume.npz"))

    for path in wd.rglob("*"):
        rel = path.relative_to(wd).parts
        if any(temporary(q) for q in rel) or "orbax-checkpoint-tmp" in str(path):
            continue
        if path.is_dir() and path.name in ("best", "latest") and path.parent.name == \
                "checkpoints":
            read_meta(path.parent, path.name)  # UserError if torn
        if not path.is_file() or "checkpoints" in rel:
            continue
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                for k in z.files:
                    z[k]
        elif path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".jsonl":
            for line in path.read_text().splitlines():
                json.loads(line)
        elif path.suffix == ".png":
            assert path.read_bytes()[-8:-4] == b"IEND", path


# ------------------------------------------------------------------------ reading the runs


EPOCH, STEP = r'"epoch": (\d+)', r'"step": (\d+)'  # the progress lines of a log


def _last_int(pattern: str, text: str):
    m = re.findall(pattern, text)
    return int(m[-1]) if m else None


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines()) if path.is_file() else 0


def _untimed(obj):
    """A record without its timing fields (seconds, wall times)."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if "seconds" not in k}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def _jsonl(path: Path) -> list:
    return [json.loads(s) for s in path.read_text().splitlines()]


def _max_diff(a, b) -> float:
    """max |a - b| over the leaves of two pytrees of one structure (0.0: bit for bit)."""
    import jax

    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and jax.tree.structure(a) == jax.tree.structure(b)
    out = 0.0
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        if not np.array_equal(x, y):
            out = max(out, float(np.max(np.abs(x.astype(float) - y.astype(float)))))
    return out


def _state_record(path: Path):
    """The JSON record of a resume state (rdjax.models.resume), or None."""
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return json.loads(z["record"].tobytes().decode())


def _latest_epoch(mdir: Path) -> int:
    from rdjax.models.checkpoint import read_meta

    got = read_meta(mdir / "checkpoints", "latest") if (mdir / "checkpoints").is_dir() else None
    return int(got[0]["epoch"]) if got else 0


def _epochs_landed(mdir: Path):
    h, c = _lines(mdir / "history.jsonl"), _latest_epoch(mdir)
    return (f"{h} epochs in history.jsonl, latest checkpoint epoch {c}",
            f"{max(0, h - c)} finished epoch(s) not yet checkpointed + the epoch in progress")


def _said(pattern: str, fmt: str):
    """resumed(output): ``fmt`` of the last match of ``pattern``, or None."""
    return lambda text: fmt.format(m[-1]) if (m := re.findall(pattern, text)) else None


def no_resume_state_left(wd: Path) -> None:
    left = [p for p in wd.rglob("*") if ".resume" in p.name or p.name == "chunks"]
    assert not left, left


def _meta(model: Path) -> dict:
    from rdjax.models.checkpoint import find_checkpoint_root, read_meta

    return read_meta(find_checkpoint_root(model), "best")[0]


def _net(model: Path):
    from rdjax.models.controller import load_neural_controller

    return load_neural_controller(model, kind="neural").params


# ------------------------------------------------------------------------ the kill plans


def _data_spec(wd):
    chunks = wd / "data" / "chunks"

    def landed(wd, out):
        n = len(list(chunks.glob("chunk_*.npz")))
        done = (wd / "data" / "meta.json").is_file()
        return (f"{n} of 20 chunks on disk{', meta.json written' if done else ''}",
                "nothing" if done else "the chunk being simulated")

    return dict(tries=[("ready", (0.0, 2.0)), ("start", (2.0, 9.0))],
                ready=lambda: any(chunks.glob("chunk_*.npz")), landed=landed,
                resumed=_said(r"(\d+) of \d+ chunks resumed", "{} chunks reused"))


def _train_spec(wd):
    mdir = wd / "models" / "deeponet-lstm-mod"
    latest = mdir / "checkpoints" / "latest"
    return dict(
        tries=[("ready", (0.0, 3.0)), ("start", (3.0, 15.0))],
        ready=lambda: latest.is_dir() and any(p.name.isdigit() for p in latest.iterdir()),
        landed=lambda wd, out: _epochs_landed(mdir),
        resumed=lambda out: (f"from epoch {int(m[-1]) - 1}" if (m := re.findall(
            r"epochs (\d+)-\d+ in", out)) else None))


def _kop_spec(wd):
    state = wd / "models" / ".kernel-operator.resume.npz"

    def landed(wd, text):
        rec, e = _state_record(state), _last_int(EPOCH, text)
        at = rec["epoch"] if rec else 0
        return (f"resume state at epoch {at}, last progress line epoch {e}",
                f"the epochs since {at} (< kernel_op.resume_every = 100)")

    return dict(tries=[("ready", (0.0, 3.0)), ("start", (2.0, 12.0))], ready=state.is_file,
                landed=landed, resumed=_said(r"resumed from epoch (\d+)", "from epoch {}"))


def _finetune_spec(wd):
    state = wd / "models" / ".ft.resume.npz"

    def landed(wd, text):
        rec, s = _state_record(state), _last_int(STEP, text) or 0
        at = rec["step"] if rec else 0
        return (f"step {s} validated, resume state at step {at}",
                f"{max(0, s - at)} step(s) + the step in progress")

    def ready():  # a state past the first (step 0) one: the kill lands among the steps
        return (_state_record(state) or {}).get("step", 0) >= 5

    return dict(tries=[("ready", (0.0, 2.0))], ready=ready, landed=landed,
                resumed=_said(r"resumed from step (\d+)", "from step {}"))


def _dagger_spec(wd):
    out = wd / "models" / "dg"
    work = out.parent / ".dg.resume"

    def landed(wd, text):
        done = sorted(int(p.parent.name) for p in work.glob("rounds/*/round.json"))
        rolled = sorted(int(p.parent.name) for p in work.glob("rounds/*/rollouts.npz"))
        cur = max(rolled, default=None)
        if out.is_dir() or cur is None:
            return (f"rounds done {done}, output {'written' if out.is_dir() else 'not yet'}",
                    "nothing" if out.is_dir() else "the rollouts in progress")
        if cur in done and cur == 2:
            return f"rounds done {done}: writing the output", "the final write"
        if cur in done:
            return f"rounds done {done}, rolling out round {cur + 1}", "those rollouts"
        where, lost = _epochs_landed(next((work / "rounds" / str(cur) / "models").glob("*"),
                                          work / "none"))
        return f"rounds done {done}, round {cur} rolled out, {where}", f"in round {cur}: {lost}"

    def resumed(text):
        said = re.findall(r"(rounds finished [^\n]*|round \d+: resumed from epoch \d+)", text)
        return "; ".join(said) or None

    round_1 = ("round 1 finished", (work / "rounds" / "1" / "round.json").is_file)
    return dict(tries=[("ready", (0.0, 20.0)), (round_1, (0.0, 3.0))], landed=landed,
                resumed=resumed, ready=lambda: any(work.glob("rounds/*/rollouts.npz")))


def _evaluation_spec(t_kill):
    def spec(wd):
        def landed(wd, out):
            have = sorted(p.name for p in (wd / "eval").iterdir()) if (wd / "eval").is_dir() \
                else []
            return f"eval/ holds {have}", "the evaluation so far (it reruns whole)"

        return dict(tries=[("start", t_kill)], landed=landed,
                    resumed=lambda text: "from nothing (an evaluation reruns whole)")
    return spec


SPECS = {"data": _data_spec, "train": _train_spec, "kernel-operator": _kop_spec,
         "finetune": _finetune_spec, "dagger": _dagger_spec,
         "eval": _evaluation_spec((4.0, 20.0)), "robustness": _evaluation_spec((4.0, 25.0))}


# ------------------------------------------------------------------------ the tests


def test_data_set_bytes(pipe):
    wd, ref = pipe.wait("kill:data"), pipe.wait("ref:data")
    for f in ("train.npz", "val.npz", "test.npz", "meta.json"):
        assert (wd / "data" / f).read_bytes() == (ref / "data" / f).read_bytes(), f
    no_resume_state_left(wd)


def test_train_history_and_weights(pipe):
    from rdjax.models.checkpoint import restore_checkpoint

    wd, ref = pipe.wait("kill:train"), pipe.wait("ref:train")
    a, b = (d / "models" / "deeponet-lstm-mod" for d in (wd, ref))
    assert _untimed(_jsonl(a / "history.jsonl")) == _untimed(_jsonl(b / "history.jsonl"))
    for which in ("latest", "best"):
        ra, rb = (restore_checkpoint(m / "checkpoints", which) for m in (a, b))
        assert ra.step == rb.step and _untimed(ra.meta) == _untimed(rb.meta)
        assert _max_diff(ra.params, rb.params) == 0.0, which
    assert (a / "config.json").read_bytes() == (b / "config.json").read_bytes()


def test_kernel_operator_history_and_weights(pipe):
    from rdjax.models.kernel_operator import load_kernel_operator

    wd, ref = pipe.wait("kill:kernel-operator"), pipe.wait("ref:kernel-operator")
    a, b = (d / "models" / "kernel-operator" for d in (wd, ref))
    ka, kb = load_kernel_operator(a), load_kernel_operator(b)
    assert _max_diff(ka.params, kb.params) == 0.0
    assert ka.history == kb.history and len(ka.history) == 31
    assert _untimed(_meta(a)) == _untimed(_meta(b))
    no_resume_state_left(wd)


def test_finetune_history_and_weights(pipe):
    wd, ref = pipe.wait("kill:finetune"), pipe.wait("ref:finetune")
    a, b = (d / "models" / "ft" for d in (wd, ref))
    ha, hb = _jsonl(a / "finetune_history.jsonl"), _jsonl(b / "finetune_history.jsonl")
    assert [h["step"] for h in ha] == list(range(41))
    assert _untimed(ha) == _untimed(hb)
    assert _max_diff(_net(a), _net(b)) == 0.0
    assert _untimed(_meta(a)) == _untimed(_meta(b))
    no_resume_state_left(wd)


def test_dagger_record_and_weights(pipe):
    wd, ref = pipe.wait("kill:dagger"), pipe.wait("ref:dagger")
    a, b = (d / "models" / "dg" for d in (wd, ref))
    ra, rb = (json.loads((m / "dagger.json").read_text()) for m in (a, b))
    assert _untimed(ra) == _untimed(rb) and [r["round"] for r in ra["rounds"]] == [0, 1, 2]
    assert _max_diff(_net(a), _net(b)) == 0.0
    assert _untimed(_meta(a)) == _untimed(_meta(b))
    if ra["best_round"]:
        assert _untimed(_jsonl(a / "history.jsonl")) == _untimed(_jsonl(b / "history.jsonl"))
    no_resume_state_left(wd)


TABLES = {"eval": ("table1.json", "table1.md", "test_stats.json", "test_stats.md",
                   "test_bands.json", "test_bands.md"),
          "robustness": ("robustness.json", "robustness.md")}


@pytest.mark.parametrize("name", ["eval", "robustness"])
def test_killed_evaluation_reruns_to_the_same_tables(pipe, name):
    wd, ref = pipe.wait(f"kill:{name}"), pipe.wait(f"ref:{name}")
    for f in TABLES[name]:
        assert (wd / "eval" / f).read_bytes() == (ref / "eval" / f).read_bytes(), f
