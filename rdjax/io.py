"""Atomic, pickle-free file I/O.

Every writer goes through a temporary file in the destination folder and ``os.replace``, so a
killed process never leaves a half-written file under the final name.  Readers never unpickle
(``allow_pickle=False``) and turn unreadable files into ``UserError`` with a one-line message.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from rdjax.errors import UserError

_UMASK = os.umask(0)
os.umask(_UMASK)

# what this process is in the middle of writing (temporary files and folders, the workdir
# locks it holds), each with how to undo it: for an exit that cannot wait for the unwinding
# (rdjax.cli.signals), ``abandon_unfinished`` does what the context managers would have done
_UNFINISHED: dict[int, Any] = {}
_next_key = iter(range(1 << 62))


@contextlib.contextmanager
def _unfinished(undo):
    key = next(_next_key)
    _UNFINISHED[key] = undo
    try:
        yield
    finally:
        _UNFINISHED.pop(key, None)


def abandon_unfinished() -> None:
    """Undo every write this process has not finished (newest first) and release its locks:
    temporary files and folders are removed, a replaced folder is put back."""
    for key in sorted(_UNFINISHED, reverse=True):
        undo = _UNFINISHED.pop(key, None)
        if undo is not None:
            with contextlib.suppress(Exception):
                undo()


def _beside(path: Path, make):
    """``make()``: a temporary file or folder beside the output ``path``, its folders made
    first; an OSError names ``path``, not the temporary one, and says so where a parent of
    ``path`` is a file."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return make()
    except OSError as e:
        files = [p for p in path.parents if p.exists() and not p.is_dir()]
        if files:
            raise NotADirectoryError(errno.ENOTDIR, f"{files[-1]} is a file, not a folder",
                                     str(path)) from None
        raise type(e)(e.errno, e.strerror, str(path)) from None


def _tmp_in(path: Path, suffix: str):
    fd, tmp = _beside(path, lambda: tempfile.mkstemp(prefix=f".{path.name}.",
                                                     suffix=suffix + ".tmp", dir=path.parent))
    os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual permissions
    return fd, Path(tmp)


@contextlib.contextmanager
def _atomic_file(path: Path, suffix: str = ""):
    """A binary file handle on a temporary file beside ``path``; when the body succeeds the
    file is flushed, synced and put at ``path``; on any error it is removed."""
    fd, tmp = _tmp_in(path, suffix)
    try:
        with _unfinished(lambda: tmp.unlink(missing_ok=True)):
            with os.fdopen(fd, "wb") as fh:
                yield fh
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with _atomic_file(Path(path)) as fh:
        fh.write(data)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Build a directory in a hidden sibling and put it at ``path`` only when the body
    succeeds (replacing what was there); on any error the sibling is removed and ``path``
    is left as it was."""
    path = Path(path)
    tmp = Path(_beside(path, lambda: tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.")))
    old = []

    def undo():
        if old and (old[0] / "d").exists() and not path.exists():
            os.replace(old[0] / "d", path)  # put the previous output back
        shutil.rmtree(tmp, ignore_errors=True)
        if old:
            shutil.rmtree(old[0], ignore_errors=True)

    try:
        with _unfinished(undo):
            yield tmp
            tmp.chmod(0o777 & ~_UMASK)
            if path.exists():
                old.append(Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.old.")))
                os.replace(path, old[0] / "d")
            os.replace(tmp, path)
    except BaseException:
        undo()
        raise
    if old:
        shutil.rmtree(old[0], ignore_errors=True)


@contextlib.contextmanager
def staged_files(final: str | os.PathLike, names: tuple[str, ...]):
    """A staging folder beside the folder ``final`` for a set of outputs written together:
    when the body succeeds, each of ``names`` it holds replaces the one in ``final`` and each
    it lacks is removed from ``final`` (other files in ``final`` stay).  On an error, or an
    abrupt exit, nothing in ``final`` changes."""
    final = Path(final)
    tmp = Path(_beside(final, lambda: tempfile.mkdtemp(dir=final.parent,
                                                       prefix=f".{final.name}.")))
    try:
        with _unfinished(lambda: shutil.rmtree(tmp, ignore_errors=True)):
            yield tmp
            extra = sorted(set(os.listdir(tmp)) - set(names))
            if extra:
                raise RuntimeError(f"unlisted outputs {extra} staged for {final}")
            final.mkdir(exist_ok=True)
            for n in names:
                if (tmp / n).exists():
                    os.replace(tmp / n, final / n)
                else:
                    (final / n).unlink(missing_ok=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def atomic_save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """np.savez (uncompressed, deterministic bytes for the same arrays) written atomically."""
    clean = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise TypeError(f"array {k!r} has dtype object; refusing to pickle")
        clean[k] = a
    # np.savez writes zip entries with a fixed timestamp, so equal arrays give equal bytes
    with _atomic_file(Path(path), ".npz") as fh:
        np.savez(fh, **clean)


def load_npz(path: str | os.PathLike, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Load every array of an .npz file eagerly, never unpickling."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise UserError(f"cannot read {path}: {type(e).__name__}: {e}".splitlines()[0]) from None
    missing = [k for k in required if k not in out]
    if missing:
        raise UserError(f"{path} lacks arrays {missing}")
    return out


def load_npy(path: str | os.PathLike) -> np.ndarray:
    """A numeric .npy array; UserError with the real diagnosis otherwise (never unpickles)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"file not found: {path}")
    with open(path, "rb") as f:
        head = f.read(6)
    if head != b"\x93NUMPY":
        raise UserError(f"{path} is not a .npy file (it does not start with the .npy header; "
                        f"a text file?): write the array with numpy.save")
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as e:
        if "allow_pickle" in str(e) or "pickled" in str(e):
            raise UserError(f"{path} holds Python objects (an object array), not numbers; "
                            f"rdjax reads numeric arrays only: save a float array with "
                            f"numpy.save") from None
        raise UserError(f"cannot read {path}: {e}".splitlines()[0]) from None
    except (OSError, EOFError) as e:
        raise UserError(f"cannot read {path}: {type(e).__name__}: {e}".splitlines()[0]) from None


def load_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise UserError(f"file not found: {path}")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise UserError(f"cannot read {path}: {e}".splitlines()[0]) from None


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


LOCK = ".rdjax.lock"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


@contextlib.contextmanager
def workdir_lock(workdir: str | os.PathLike, command: str):
    """One writer per workdir: ``<workdir>/.rdjax.lock`` holds the pid and command of the
    process running a stage there.  A second process is refused at once with a line naming
    the first; a lock whose process is dead is taken over; the same process may nest (rdjax
    reproduce runs its stages in-process)."""
    wd = Path(workdir)
    made = [d for d in (wd, *wd.parents) if not d.exists()]  # removed at the end if empty
    wd.mkdir(parents=True, exist_ok=True)
    path = wd / LOCK
    me = os.getpid()
    record = json.dumps({"pid": me, "command": command, "host": os.uname().nodename})
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                other = json.loads(path.read_text())
                pid = int(other["pid"])
            except (OSError, ValueError, KeyError, TypeError):
                other, pid = {}, -1
            if pid == me:  # nested: the outer holder releases it
                yield
                return
            same_host = other.get("host", os.uname().nodename) == os.uname().nodename
            if pid > 0 and (_alive(pid) or not same_host):
                raise UserError(f"{wd} is in use by process {pid} "
                                f"({other.get('command', '?')}, host {other.get('host', '?')}); "
                                f"wait for it or use another --workdir") from None
            with contextlib.suppress(FileNotFoundError):  # a dead process's lock
                path.unlink()
            continue
        with os.fdopen(fd, "w") as f:
            f.write(record)

        def release():
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            with contextlib.suppress(OSError):  # what the stage left nothing in
                for d in made:
                    d.rmdir()

        try:
            with _unfinished(release):
                yield
        finally:
            release()
        return
    raise UserError(f"cannot take the lock {path}")
