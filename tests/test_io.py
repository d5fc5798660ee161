"""Atomic, pickle-free file I/O (rdjax.io): a failed write leaves nothing under the final
name and the previous file intact; readers never unpickle and turn bad files into one line."""

import os

import numpy as np
import pytest

from rdjax.errors import UserError
from rdjax.io import atomic_save_npz, atomic_write_json, atomic_write_text, load_json, load_npz


def test_npz_round_trip_and_deterministic_bytes(tmp_path):
    a = {"x": np.arange(5.0), "k": np.array(3)}
    atomic_save_npz(tmp_path / "a.npz", **a)
    atomic_save_npz(tmp_path / "b.npz", **a)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    back = load_npz(tmp_path / "a.npz", required=("x", "k"))
    np.testing.assert_array_equal(back["x"], a["x"])
    with pytest.raises(UserError, match="lacks arrays"):
        load_npz(tmp_path / "a.npz", required=("y",))


def test_object_arrays_are_never_pickled(tmp_path):
    with pytest.raises(TypeError, match="refusing to pickle"):
        atomic_save_npz(tmp_path / "o.npz", o=np.array([{"a": 1}], dtype=object))
    assert not (tmp_path / "o.npz").exists()
    np.save(tmp_path / "p.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    os.replace(tmp_path / "p.npy", tmp_path / "p.npz")
    with pytest.raises(UserError, match="cannot read"):
        load_npz(tmp_path / "p.npz")


def test_a_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "t.json"
    atomic_write_json(path, {"v": 1})

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(path, "half")
    monkeypatch.undo()
    assert load_json(path) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["t.json"]  # no temporary left behind


def test_unreadable_files_are_one_line_user_errors(tmp_path):
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(UserError, match="cannot read"):
        load_json(tmp_path / "bad.json")
    with pytest.raises(UserError, match="file not found"):
        load_json(tmp_path / "missing.json")


def test_staged_files_replace_together_or_not_at_all(tmp_path, monkeypatch):
    from rdjax.io import abandon_unfinished, staged_files

    final = tmp_path / "eval"
    names = ("a.json", "b.json", "c.json")
    with staged_files(final, names) as out:
        for n in names:
            atomic_write_json(out / n, {"v": 1})
    before = {n: (final / n).read_bytes() for n in names}

    calls = []

    def fsync_fails_on_the_third(fd):  # the disk fills up half way through the outputs
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync_fails_on_the_third)
    with pytest.raises(OSError, match="No space"):
        with staged_files(final, names) as out:
            for n in names:
                atomic_write_json(out / n, {"v": 2})
    monkeypatch.undo()
    assert {n: (final / n).read_bytes() for n in names} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]  # no staging folder left

    # an exit that cannot unwind (a signal): abandon_unfinished removes the staging folder
    ctx = staged_files(final, names)
    out = ctx.__enter__()
    atomic_write_json(out / "a.json", {"v": 3})
    abandon_unfinished()
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["eval"]
    assert {n: (final / n).read_bytes() for n in names} == before


def test_abandon_unfinished_undoes_files_folders_and_locks(tmp_path):
    import contextlib

    from rdjax.io import LOCK, abandon_unfinished, atomic_dir, workdir_lock

    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "old.txt").write_text("old")
    with contextlib.ExitStack() as stack:
        fh = stack.enter_context(_open_atomic(tmp_path / "f.bin"))
        fh.write(b"half")
        new = stack.enter_context(atomic_dir(tmp_path / "d"))
        (new / "new.txt").write_text("new")
        stack.enter_context(workdir_lock(tmp_path / "wd", "rdjax test"))
        assert (tmp_path / "wd" / LOCK).is_file()
        abandon_unfinished()  # what the signal watchdog does before os._exit
        assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]
        assert [p.name for p in (tmp_path / "d").iterdir()] == ["old.txt"]
        stack.pop_all()  # the process would have ended here: no unwinding


def _open_atomic(path):
    from rdjax.io import _atomic_file

    return _atomic_file(path)


def test_a_write_that_cannot_start_names_the_path_and_leaves_nothing(tmp_path, capsys,
                                                                     monkeypatch):
    """An output under a file, or in a folder it may not write: the error names the output
    (not the temporary file), the CLI says it in one line, exit 1, and nothing is written."""
    from rdjax.cli import main
    from rdjax.io import atomic_write_text

    (tmp_path / "f").write_text("x")
    with pytest.raises(NotADirectoryError) as e:
        atomic_write_text(tmp_path / "f" / "sub" / "o.txt", "y")
    assert e.value.filename == str(tmp_path / "f" / "sub" / "o.txt")
    assert f"{tmp_path / 'f'} is a file" in str(e.value)
    assert main(["kernels", "--nu", "5", "--out", str(tmp_path / "f" / "k.npz")]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"rdjax kernels: error: cannot write: {tmp_path / 'f' / 'k.npz'}: "
                   f"{tmp_path / 'f'} is a file, not a folder (the previous outputs are "
                   f"untouched)")
    assert (tmp_path / "f").read_text() == "x"
    import tempfile

    def denied(*a, **kw):  # a folder it may not write (chmod does not stop root)
        raise PermissionError(13, "Permission denied", str(tmp_path / ".o.txt.x.tmp"))

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    with pytest.raises(PermissionError) as e:
        atomic_write_text(tmp_path / "o.txt", "y")
    assert e.value.filename == str(tmp_path / "o.txt") and e.value.strerror == "Permission denied"
    from rdjax.io import atomic_dir, staged_files

    for folder in (atomic_dir, staged_files):  # a folder output: the same
        args = (tmp_path / "f" / "out",) if folder is atomic_dir else (tmp_path / "f" / "out", ())
        with pytest.raises(NotADirectoryError, match="is a file, not a folder"), folder(*args):
            pass
