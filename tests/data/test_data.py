"""Data stage (rdjax.data, `rdjax data`) on the tiny preset: determinism, split by lam, stored
trajectories equal rdjax.simulate, round trip, config-mismatch / corrupt-file errors, resume
without mixing chunks, 2-device sharding giving the same bytes, CLI bad input."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rdjax.cli import main
from rdjax.config import get_config, replace
from rdjax.data.generate import make_dataset
from rdjax.data.sampling import initial_condition, sample_inputs
from rdjax.data.store import SPLITS, load_meta, load_split
from rdjax.errors import UserError
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_batch_jit, simulate_jit

ROOT = Path(__file__).resolve().parents[2]
TINY = get_config("tiny")
DATA_FILES = tuple(f"{s}.npz" for s in SPLITS) + ("meta.json",)


def file_bytes(workdir):
    return {f: (Path(workdir) / "data" / f).read_bytes() for f in DATA_FILES}


def with_data(cfg, **changes):
    return replace(cfg, data=replace(cfg.data, **changes))


class Stop(Exception):
    pass


def stop_after(n_calls):
    calls = []

    def progress(done, total):
        calls.append(done)
        if len(calls) > n_calls:
            raise Stop

    return progress


@pytest.fixture(scope="module")
def ref(tiny_dataset):
    return tiny_dataset


def test_summary_and_layout(ref):
    wd, s = ref
    assert s["n_trajectories"] == 20 and not s["reused"] and s["chunks_total"] == 2
    assert s["splits"] == {"train": 16, "val": 2, "test": 2}
    assert s["max_abs_U"] > 0 and 0.0 <= s["frac_l2T_le_1e-4"] <= 1.0
    assert sorted(p.name for p in (wd / "data").iterdir()) == sorted(
        [*DATA_FILES, "generation.json"]
    )  # chunks removed once complete
    meta = load_meta(wd)
    assert meta["seed"] == 0 and meta["config"]["data"]["n_lam"] == 10
    assert meta["rdjax_version"] and len(meta["files"]["train"]["sha256"]) == 64


def test_same_seed_same_bytes_other_seed_other_data(ref, tmp_path):
    wd, _ = ref
    make_dataset(TINY, seed=0, workdir=tmp_path / "a")
    assert file_bytes(tmp_path / "a") == file_bytes(wd)
    make_dataset(TINY, seed=1, workdir=tmp_path / "b")
    a, b = load_split(wd, TINY, "train"), load_split(tmp_path / "b", TINY, "train")
    assert not np.array_equal(a.nu, b.nu) and not np.array_equal(a.U, b.U)
    assert load_meta(tmp_path / "b")["split"] != load_meta(wd)["split"]


def test_rerun_keeps_complete_data_set(ref):
    wd, _ = ref
    before = file_bytes(wd)
    s = make_dataset(TINY, seed=0, workdir=wd)
    assert s["reused"] and file_bytes(wd) == before


def test_split_by_lam_disjoint_and_complete(ref):
    wd, _ = ref
    meta = load_meta(wd)
    ids = {s: set(meta["split"][s]) for s in SPLITS}
    assert all(ids[a].isdisjoint(ids[b]) for a in SPLITS for b in SPLITS if a < b)
    assert set().union(*ids.values()) == set(range(TINY.data.n_lam))
    for s in SPLITS:
        ts = load_split(wd, TINY, s)
        assert set(ts.lam_id.tolist()) == ids[s]
        assert len(ts.lam_id) == len(ids[s]) * TINY.data.n_ic
    # the split is a function of the seed alone
    again = sample_inputs(TINY.data, key=jax.random.key(0)).split
    assert {s: again[s].tolist() for s in SPLITS} == meta["split"]


def test_round_trip_fields(ref):
    wd, _ = ref
    d = TINY.data
    n_t = round(d.T / d.dt_sample) + 1
    ts = load_split(wd, TINY, "train")
    N = 16
    for name, shape in dict(lam=(N, d.nx), p=(N, n_t), U=(N, n_t), t=(n_t,), x=(d.nx,),
                            nu=(N,), u0_coeffs=(N, d.ic_modes), lam_id=(N,), k1=(N, d.nx),
                            g1=(N, d.nx), l2T=(N,)).items():
        a = getattr(ts, name)
        assert a.shape == shape, name
        assert a.dtype == (np.int64 if name == "lam_id" else np.float64), name
    assert np.array_equal(ts.t, np.arange(n_t) * d.dt_sample)
    assert np.allclose(ts.lam, np.asarray(chebyshev_lam(ts.nu, ts.x)), rtol=0, atol=1e-12)
    assert np.all((ts.nu >= d.nu_min) & (ts.nu <= d.nu_max))
    norms = np.sqrt(0.5 * np.sum(ts.u0_coeffs**2, axis=1))
    assert np.all((norms >= d.ic_norm_min - 1e-12) & (norms <= d.ic_norm_max + 1e-12))
    assert np.array_equal(ts.maxU, np.max(np.abs(ts.U), axis=1))
    # rows of one lam share lam, k1, g1
    same = ts.lam_id == ts.lam_id[0]
    assert same.sum() == d.n_ic and np.all(ts.k1[same] == ts.k1[0])


def test_stored_trajectories_equal_simulate(ref):
    """Each stored row is exactly what the simulator gives for its chunk (same batch shape:
    bitwise), and agrees with a lone `simulate` of the same lam and u0 to roundoff.  The lone
    run differs by ~2e-11 of the peak: the exponential propagator's ~4e-14 roundoff (which
    depends on the batch shape) accumulated over the samples."""
    wd, _ = ref
    d = TINY.data
    cfg = SimConfig(nx=d.nx, n_cheb=d.n_cheb, T=d.T, dt_sample=d.dt_sample)
    s = sample_inputs(d, key=jax.random.key(0))
    for split, rows in (("train", (0, 7, 15)), ("test", (1,))):
        ts = load_split(wd, TINY, split)
        for i in rows:
            lid, ic = int(ts.lam_id[i]), int(ts.ic_id[i])
            c = d.chunk_lam
            ids = np.arange(lid // c * c, (lid // c + 1) * c)
            lams = chebyshev_lam(s.nu[ids], ts.x)
            tr, k1, _ = simulate_batch_jit(lams, initial_condition(s.u0_coeffs[ids], ts.x),
                                           cfg=cfg, controller=BACKSTEPPING)
            j = int(np.flatnonzero(ids == lid)[0])
            assert np.array_equal(np.asarray(tr.U[j, ic]), ts.U[i])
            assert np.array_equal(np.asarray(tr.p[j, ic]), ts.p[i])
            assert np.array_equal(np.asarray(k1[j]), ts.k1[i])
            assert np.array_equal(np.asarray(lams[j]), ts.lam[i])

            u0 = initial_condition(ts.u0_coeffs[i], ts.x)
            np.testing.assert_array_equal(u0, initial_condition(s.u0_coeffs[lid, ic], ts.x))
            one = simulate_jit(ts.lam[i], u0, cfg=cfg, controller=BACKSTEPPING)
            for got, want in ((ts.U[i], one.U), (ts.p[i], one.p)):
                want = np.asarray(want)
                assert np.max(np.abs(got - want)) <= 1e-10 * np.max(np.abs(want))
            assert abs(float(one.l2[-1]) - ts.l2T[i]) <= 1e-10 * float(np.max(one.l2))


@pytest.mark.parametrize(
    "changes, field",
    [
        (dict(n_lam=12), "n_lam"),
        (dict(dt_sample=2e-3), "dt_sample"),
        (dict(T=1.0), "T"),
        (dict(nx=51), "nx"),
        (dict(nu_max=10.0), "nu_max"),
        (dict(ic_decay=2.0), "ic_decay"),
        (dict(split=(0.6, 0.2, 0.2)), "split"),
    ],
)
def test_config_mismatch_is_a_user_error(ref, changes, field):
    wd, _ = ref
    with pytest.raises(UserError, match=field):
        load_split(wd, with_data(TINY, **changes), "train")


def test_chunk_size_and_seed_checks(ref):
    wd, _ = ref
    load_split(wd, with_data(TINY, chunk_lam=3), "val")  # chunking does not define the data
    load_split(wd, TINY, "val", seed=0)
    with pytest.raises(UserError, match="seed"):
        load_split(wd, TINY, "val", seed=1)
    with pytest.raises(UserError, match="unknown split"):
        load_split(wd, TINY, "validation")


def test_corrupt_or_missing_files_are_user_errors(ref, tmp_path):
    wd, _ = ref
    shutil.copytree(wd, tmp_path / "c")
    data = tmp_path / "c" / "data"
    with open(data / "train.npz", "r+b") as fh:  # truncate
        fh.truncate(1000)
    with pytest.raises(UserError, match="corrupt"):
        load_split(tmp_path / "c", TINY, "train")
    raw = bytearray((data / "val.npz").read_bytes())  # flip one byte of the data
    raw[-5000] ^= 1
    (data / "val.npz").write_bytes(bytes(raw))
    with pytest.raises(UserError, match="corrupt"):
        load_split(tmp_path / "c", TINY, "val")
    (data / "test.npz").unlink()
    with pytest.raises(UserError, match="missing"):
        load_split(tmp_path / "c", TINY, "test")
    (data / "meta.json").write_text("{not json")
    with pytest.raises(UserError, match="cannot read"):
        load_split(tmp_path / "c", TINY, "train")
    with pytest.raises(UserError, match="no complete data set"):
        load_split(tmp_path / "nothing", TINY, "train")
    # a damaged data set is regenerated, not kept
    s = make_dataset(TINY, seed=0, workdir=tmp_path / "c")
    assert not s["reused"] and s["replaced"] and file_bytes(tmp_path / "c") == file_bytes(wd)


def test_killed_run_resumes_without_mixing_chunks(ref, tmp_path):
    wd, _ = ref
    run = tmp_path / "r"
    # a run of another seed killed after its first chunk leaves a stale chunk
    with pytest.raises(Stop):
        make_dataset(TINY, seed=1, workdir=run, progress=stop_after(1))
    chunks = sorted((run / "data" / "chunks").glob("chunk_*.npz"))
    assert [c.name for c in chunks] == ["chunk_00000.npz"]
    with pytest.raises(UserError, match="interrupted run"):
        load_split(run, TINY, "train")
    # seed 0, killed after one chunk: the seed-1 chunk is discarded, not reused
    with pytest.raises(Stop):
        make_dataset(TINY, seed=0, workdir=run, progress=stop_after(1))
    assert not (run / "data" / "meta.json").exists()
    # a torn chunk file (as from a crash of a non-atomic writer) is regenerated too
    (run / "data" / "chunks" / "chunk_00001.npz").write_bytes(b"PK\x03\x04 torn")
    (run / "data" / "chunks" / ".chunk_00001.npz.x1y2.npz.tmp").write_bytes(b"killed writer")
    (run / "data" / ".train.npz.x1y2.npz.tmp").write_bytes(b"killed writer")
    seen = []
    s = make_dataset(TINY, seed=0, workdir=run, progress=lambda d, t: seen.append(d))
    assert s["chunks_reused"] == 1 and seen[0] == 10  # chunk 0 of seed 0 resumed
    assert file_bytes(run) == file_bytes(wd)
    assert not (run / "data" / "chunks").exists()
    assert not list((run / "data").glob(".*.tmp"))


def _cli(args, env_extra=None):
    env = {**os.environ, **(env_extra or {})}
    env.pop("PJRT_NPROC", None)
    return subprocess.run([sys.executable, "-m", "rdjax", "data", *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)


def test_two_devices_same_bytes(ref, tmp_path):
    """Sharded over 2 CPU devices (XLA_FLAGS must be set before jax starts: a subprocess)."""
    wd, _ = ref
    r = _cli(["--config", "tiny", "--workdir", tmp_path / "two", "--no-progress"],
             {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    assert r.returncode == 0, r.stderr[-3000:]
    gen = json.loads((tmp_path / "two" / "data" / "generation.json").read_text())
    assert gen["n_devices"] == 2, gen
    assert file_bytes(tmp_path / "two") == file_bytes(wd)
    assert "trajectories/s" in r.stdout and "max|U|" in r.stdout and "||u(T)|| <= 1e-4" in r.stdout


def test_too_small_cpu_pool_falls_back_to_one_device(ref, tmp_path):
    """Library call with 2 CPU devices but a 2-thread pool (jaxlib's batched LU can deadlock
    there): a warning, one device, the same bytes."""
    wd, _ = ref
    code = (
        "import warnings, sys; from rdjax.config import get_config; "
        "from rdjax.data import make_dataset\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    s = make_dataset(get_config('tiny'), seed=0, workdir=sys.argv[1])\n"
        "print(s['n_devices'], any('PJRT_NPROC' in str(x.message) for x in w))\n"
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "PJRT_NPROC": "2"}
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "one")], capture_output=True,
                       text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split() == ["1", "True"]
    assert file_bytes(tmp_path / "one") == file_bytes(wd)


def run_main(argv):
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize(
    "argv",
    [
        ["data", "--config", "nope"],
        ["data", "--config", "tiny", "--seed", "-1"],
        ["data", "--config", "tiny", "--seed", "x"],
        ["data", "--config", "tiny", "--chunk-lam", "0"],
        ["data"],
    ],
)
def test_cli_bad_input_exit_2_one_line(argv, capsys, tmp_path):
    assert run_main([*argv, "--workdir", str(tmp_path / "w")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]
    assert not (tmp_path / "w").exists()


def test_lam_file_gives_the_same_data_as_the_family_it_samples(tiny_dataset, tmp_path):
    """data.lam_file: the tiny data set's own lam written to a .npy (one row per lam id)
    and read back gives the same closed loops; a file of the wrong shape is one line."""
    from rdjax.config import get_config
    from rdjax.data.generate import make_dataset
    from rdjax.data.store import load_split
    from rdjax.overrides import apply_overrides

    wd, _ = tiny_dataset
    cfg = get_config("tiny")
    splits = {s: load_split(wd, cfg, s) for s in ("train", "val", "test")}
    n = cfg.data.n_lam
    lam = np.zeros((n, cfg.data.nx))
    for sp in splits.values():
        lam[sp.lam_id] = sp.lam
    path = tmp_path / "lams.npy"
    np.save(path, lam)
    cfg2 = apply_overrides(cfg, {"data.lam_file": str(path)})
    make_dataset(cfg2, seed=0, workdir=tmp_path / "wd")
    for s, sp in splits.items():
        sp2 = load_split(tmp_path / "wd", cfg2, s)
        assert np.all(np.isnan(sp2.nu))
        np.testing.assert_allclose(sp2.lam, sp.lam, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sp2.p, sp.p, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(sp2.U, sp.U, rtol=1e-9, atol=1e-12)
    # the data set is checked against the config that reads it
    with pytest.raises(UserError, match="lam_file"):
        load_split(tmp_path / "wd", cfg, "train")
    np.save(tmp_path / "bad.npy", lam[:3])
    with pytest.raises(UserError, match=r"holds 3 lam profiles; set data.n_lam=3"):
        make_dataset(apply_overrides(cfg, {"data.lam_file": str(tmp_path / "bad.npy")}),
                     seed=0, workdir=tmp_path / "wd2")
    with pytest.raises(UserError, match="data.lam_file must be an existing .npy file"):
        apply_overrides(cfg, {"data.lam_file": str(tmp_path / "none.npy")})
