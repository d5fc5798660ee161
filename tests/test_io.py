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
