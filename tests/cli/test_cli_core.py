"""`rdjax kernels` / `rdjax simulate`: outputs, and bad input -> one line, exit 2, no file."""

import subprocess
import sys

import numpy as np
import pytest

from rdjax.cli import main


def run(argv):
    try:
        return main(argv)
    except SystemExit as e:  # argparse errors
        return e.code


def test_version_and_what_a_command_wrote(tmp_path, capsys):
    import rdjax

    assert run(["--version"]) == 0
    assert capsys.readouterr().out.strip().startswith(f"rdjax {rdjax.__version__}")
    out = tmp_path / "s.npz"
    assert run(["simulate", "--nu", "6.5", "--u0-sine", "1", "--controller", "backstepping",
                "--T", "0.2", "--out", str(out)]) == 0
    line = capsys.readouterr().out.strip()
    l2 = float(np.load(out)["l2"][-1])
    assert line.startswith(f"wrote {out}") and f"norm u(T) = {l2:.3e}" in line, line


def test_kernels_writes_arrays(tmp_path, capsys):
    out = tmp_path / "k.npz"
    assert run(["kernels", "--nu", "6.5", "--nx", "51", "--out", str(out)]) == 0
    assert capsys.readouterr().out.startswith(f"wrote {out}")
    z = np.load(out, allow_pickle=False)
    assert set(z.files) == {"x", "lam", "k1", "g1"}
    assert z["k1"].shape == (51,)
    xf = np.linspace(0, 1, 200001)
    total = np.trapezoid(50 * np.cos(6.5 * np.arccos(xf)), xf)
    assert abs(z["k1"][-1] + 0.5 * total) < 1e-6 * abs(z["k1"][-1])  # k(1,1) = -1/2 int lam


def test_kernels_from_file_matches_nu(tmp_path):
    x = np.linspace(0, 1, 201)
    np.save(tmp_path / "lam.npy", 50 * np.cos(6.5 * np.arccos(x)))
    argv = ["kernels", "--lam", str(tmp_path / "lam.npy"), "--out", str(tmp_path / "a.npz")]
    assert run(argv) == 0
    assert run(["kernels", "--nu", "6.5", "--out", str(tmp_path / "b.npz")]) == 0
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert np.max(np.abs(a["k1"] - b["k1"])) < 1e-8 * np.max(np.abs(b["k1"]))


def test_simulate_writes_contract_arrays(tmp_path):
    out = tmp_path / "s.npz"
    argv = ["simulate", "--nu", "6.5", "--u0-sine", "1,0.2", "--controller", "backstepping",
            "--T", "0.1", "--save-fields", "--out", str(out)]
    assert run(argv) == 0
    z = np.load(out, allow_pickle=False)
    assert {"t", "U", "p", "l2", "l2hat", "l2err", "x", "uT", "u_xt", "uhat_xt"} <= set(z.files)
    assert z["t"].shape == (101,) and z["u_xt"].shape == (101, 101)
    # boundary values included in the fields, and consistent with U and l2
    np.testing.assert_allclose(z["u_xt"][:, -1], z["U"], atol=1e-12)
    np.testing.assert_allclose(z["u_xt"][:, 0], 0.0, atol=1e-12)
    l2_grid = np.sqrt(np.trapezoid(z["u_xt"] ** 2, z["x"], axis=1))
    np.testing.assert_allclose(l2_grid, z["l2"], rtol=5e-3)  # trapezoid on 101 points
    np.testing.assert_allclose(z["uT"], z["u_xt"][-1], atol=1e-12)


def test_simulate_u0_file(tmp_path):
    x = np.linspace(0, 1, 41)
    np.save(tmp_path / "u0.npy", np.sin(np.pi * x))
    out = tmp_path / "s.npz"
    assert run(["simulate", "--nu", "5", "--u0", str(tmp_path / "u0.npy"), "--controller",
                "open-loop", "--T", "0.05", "--out", str(out)]) == 0
    ref = tmp_path / "r.npz"
    assert run(["simulate", "--nu", "5", "--u0-sine", "1", "--controller", "open-loop",
                "--T", "0.05", "--out", str(ref)]) == 0
    np.testing.assert_allclose(np.load(out)["l2"], np.load(ref)["l2"], rtol=1e-6)


def _bad_files(tmp_path):
    x = np.linspace(0, 1, 21)
    np.save(tmp_path / "nan.npy", np.where(x > 0.5, np.nan, x))
    np.save(tmp_path / "2d.npy", np.zeros((3, 21)))
    np.save(tmp_path / "short.npy", np.zeros(4))
    np.save(tmp_path / "notzero.npy", np.cos(x))
    np.save(tmp_path / "inf.npy", np.where(x > 0.5, np.inf, np.sin(np.pi * x)))
    (tmp_path / "garbage.npy").write_bytes(b"this is not numpy")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp_path / "ok.npy", np.sin(np.pi * x))


SIM = ["simulate", "--controller", "backstepping", "--T", "0.01"]


@pytest.mark.parametrize(
    "argv, needle",
    [
        (SIM + ["--lam", "{d}/nan.npy", "--u0-sine", "1"], "NaN"),
        (SIM + ["--lam", "{d}/2d.npy", "--u0-sine", "1"], "1-D"),
        (SIM + ["--lam", "{d}/short.npy", "--u0-sine", "1"], ">= 5"),
        (SIM + ["--nu", "6", "--u0", "{d}/notzero.npy"], "vanish"),
        (SIM + ["--nu", "6", "--u0", "{d}/inf.npy"], "NaN or inf"),
        (SIM + ["--nu", "6", "--u0", "{d}/missing.npy"], "not found"),
        (SIM + ["--nu", "6", "--u0", "{d}/garbage.npy"], "is not a .npy file"),
        (SIM + ["--nu", "6", "--u0", "{d}/obj.npy"], "holds Python objects (an object array)"),
        (["simulate", "--nu", "6", "--u0-sine", "1", "--controller", "backstepping",
          "--T", "0"], "--T must be positive"),
        (["simulate", "--nu", "6", "--u0-sine", "1", "--controller", "backstepping",
          "--T", "-1"], "--T must be positive"),
        (["simulate", "--nu", "6", "--u0-sine", "1", "--controller", "magic"], "invalid choice"),
        (["simulate", "--nu", "six", "--u0-sine", "1", "--controller", "backstepping"],
         "not a number"),
        (["simulate", "--nu", "nan", "--u0-sine", "1", "--controller", "backstepping"],
         "not a finite number"),
        (["simulate", "--nu", "6", "--u0-sine", "1,x", "--controller", "backstepping"],
         "comma-separated"),
        (["simulate", "--nu", "6", "--u0-sine", "1", "--controller", "neural"], "--checkpoint"),
        (["simulate", "--nu", "6", "--u0-sine", "1", "--controller", "backstepping",
          "--T", "1", "--dt-sample", "0.3"], "whole number"),
        (["kernels", "--lam", "{d}/nan.npy"], "NaN"),
        (["kernels", "--nu", "6", "--nx", "3"], "--nx"),
    ],
)
def test_bad_input_exit_2_no_output(tmp_path, capsys, argv, needle):
    _bad_files(tmp_path)
    out = tmp_path / "out.npz"
    argv = [a.format(d=tmp_path) for a in argv] + ["--out", str(out)]
    assert run(argv) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.npz")]


def test_console_script_exit_code(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "rdjax", "simulate", "--nu", "6", "--u0-sine", "1",
         "--controller", "backstepping", "--T", "0", "--out", str(tmp_path / "o.npz")],
        capture_output=True, text=True,
    )
    assert r.returncode == 2
    assert r.stderr.strip().startswith("rdjax simulate: error:")
    assert "Traceback" not in r.stderr


def test_help_documents_every_option():
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert run(["simulate", "--help"]) == 0
    text = buf.getvalue()
    for opt in ("--nu", "--lam", "--u0", "--u0-sine", "--controller", "--T", "--dt-sample",
                "--save-fields", "--out", "--checkpoint"):
        assert opt in text


def test_atomic_dir_replaces_on_success_and_keeps_the_old_output_on_failure(tmp_path):
    from rdjax.io import atomic_dir

    out = tmp_path / "model"
    with atomic_dir(out) as d:
        (d / "a.txt").write_text("first")
    assert (out / "a.txt").read_text() == "first"
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as d:
            (d / "a.txt").write_text("half")
            raise RuntimeError("killed")
    assert (out / "a.txt").read_text() == "first"
    with atomic_dir(out) as d:
        (d / "b.txt").write_text("second")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["model"]  # no hidden leftovers


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--nuu", "6.5", "--u0-sine", "1", "--out", "o.npz"],
     "rdjax simulate: error: unknown option --nuu (did you mean --nu?)"),
    (["train", "--config", "tiny", "--epochz", "3"],
     "rdjax train: error: unknown option --epochz (did you mean --epochs?)"),
    (["eval", "--config", "tiny", "--zzz"], "rdjax eval: error: unknown option --zzz\n"),
    (["train", "--config", "tiny", "--set", "train.epoch=3"],
     "'train.epoch' is not a config field (did you mean train.epochs?)"),
    (["train", "--config", "tiny", "--set", "train.epochs=three"],
     "--set: train.epochs must be an integer, got 'three'"),
    (["train", "--config", "nope.yaml"], "unknown config 'nope.yaml'"),
])
def test_unknown_options_and_fields_are_named(argv, needle, capsys, tmp_path, monkeypatch):
    """An unknown option or config field is named, with the closest valid one, before any
    other check (argparse alone reports a missing required option first)."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert needle in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_abbreviated_options_still_work(capsys, tmp_path):
    out = tmp_path / "o.npz"
    assert main(["simulate", "--nu", "6.5", "--u0-sin", "1", "--controller", "backstepping",
                 "--T", "0.1", "--out", str(out)]) == 0
    assert out.is_file()


def test_wrong_files_get_their_real_diagnosis(tmp_path, capsys):
    """A text file named .npy, an object array, the kernel operator or a data set given as a
    neural model: each named for what it is; never advice to unpickle."""
    txt = tmp_path / "u0.npy"
    txt.write_text("0 1 2 3 4\n")
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    base = ["simulate", "--nu", "6.5", "--controller", "backstepping", "--out",
            str(tmp_path / "o.npz")]
    cases = [
        (base + ["--u0", str(txt)], "is not a .npy file"),
        (base + ["--u0", str(obj)], "holds Python objects (an object array), not numbers"),
        (["simulate", "--nu", "6.5", "--u0-sine", "1", "--controller", "neural",
          "--checkpoint", "paper-kernel-operator", "--out", str(tmp_path / "o.npz")],
         "is the kernel-operator baseline"),
    ]
    data = tmp_path / "wd" / "data"
    data.mkdir(parents=True)
    (data / "meta.json").write_text('{"kind": "rdjax.data"}')
    cases.append((["simulate", "--nu", "6.5", "--u0-sine", "1", "--controller", "neural",
                   "--checkpoint", str(data), "--out", str(tmp_path / "o.npz")],
                  "it is an rdjax data set"))
    cases.append((["simulate", "--nu", "6.5", "--u0-sine", "1", "--controller", "neural",
                   "--checkpoint", str(tmp_path / "wd"), "--out", str(tmp_path / "o.npz")],
                  "it is a run folder; its models: none yet"))
    for argv, needle in cases:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and "allow_pickle" not in err, err
        assert not (tmp_path / "o.npz").exists()


def test_nu_outside_the_validated_range_warns_once(tmp_path, capsys):
    assert main(["kernels", "--nu", "100", "--out", str(tmp_path / "k.npz")]) == 0
    err = capsys.readouterr().err
    assert err.count("warning: nu = 100 is outside [3, 10]") == 1
    assert main(["kernels", "--nu", "6.5", "--out", str(tmp_path / "k.npz")]) == 0
    assert "warning" not in capsys.readouterr().err


def test_one_writer_per_workdir(tmp_path, capsys):
    """A stage on a workdir that a live process holds is refused at once, naming it; the
    lock of a killed process is taken over; nothing is left behind."""
    wd = tmp_path / "wd"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from rdjax.io import workdir_lock\n"
         f"with workdir_lock({str(wd)!r}, 'rdjax train --config tiny'):\n"
         "    print('held', flush=True); time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for cmd in (["train"], ["data"], ["finetune"], ["dagger"], ["kernel-operator"]):
            assert main([*cmd, "--config", "tiny", "--workdir", str(wd)]) == 2
            err = capsys.readouterr().err
            assert f"is in use by process {holder.pid} (rdjax train --config tiny" in err, err
    finally:
        holder.kill()
        holder.wait()
    assert (wd / ".rdjax.lock").is_file()  # left by the killed process
    # taken over: the command now fails for its own reason (no data), and releases the lock
    assert main(["train", "--config", "tiny", "--workdir", str(wd)]) == 2
    assert "no data set in" in capsys.readouterr().err
    assert not (wd / ".rdjax.lock").exists()


@pytest.mark.parametrize("fault", ["full disk", "unwritable folder"])
def test_a_write_that_fails_is_one_line_and_keeps_the_previous_output(fault, tmp_path, capsys,
                                                                      monkeypatch):
    import errno
    import os
    import tempfile

    out = tmp_path / "s.npz"
    argv = ["simulate", "--nu", "6.5", "--u0-sine", "1", "--controller", "backstepping",
            "--T", "0.1", "--out", str(out)]
    assert run(argv) == 0
    before = out.read_bytes()
    capsys.readouterr()
    if fault == "full disk":
        def fail(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        monkeypatch.setattr(os, "fsync", fail)
    else:
        def fail(*a, dir=None, **k):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(dir))
        monkeypatch.setattr(tempfile, "mkstemp", fail)
    assert run(argv[:-4] + ["--T", "0.2", "--out", str(out)]) == 1
    monkeypatch.undo()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rdjax simulate: error: cannot write"), err
    assert ("No space left on device" if fault == "full disk" else "Permission denied") in err[0]
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["s.npz"]


def test_progress_counts_training_steps_from_a_resumed_epoch(capsys):
    """The one progress bar (rdjax.cli.common.Progress): train_model's events tick it once
    per optimiser step from the resumed epoch, and a disabled bar writes nothing."""
    from rdjax.cli.common import Progress

    events = [("start", dict(epochs=3, steps_per_epoch=4, start_epoch=1))]
    for epoch in (2, 3):
        events += [("step", {})] * 4
        events.append(("epoch", dict(epoch=epoch, epochs=3, train_loss=1.0, val_loss=2.0,
                                     best_val=2.0)))
    with Progress("train", "step") as bar:
        for ev in events:
            bar.training(*ev)
        assert (bar.bar.n, bar.bar.total) == (12, 12)
        assert bar.bar.desc.startswith("epoch 3/3")
    assert "12/12" in capsys.readouterr().err
    with Progress("train", "step", enabled=False) as off:
        for ev in events:
            off.training(*ev)
        off.update(1, 2)
    assert off.bar is None and capsys.readouterr().err == ""
