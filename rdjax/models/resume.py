"""Resume states of the stages that are not ``rdjax train`` (closed-loop fine-tuning, the
kernel operator, DAgger): what a killed run needs to continue where it was.

A resume state is one ``.npz`` file, written atomically (``rdjax.io.atomic_save_npz``): the
leaves of named pytrees (weights, optimiser state, RNG key data) and a JSON record (format
tag, the run's identity, step, history, ...) stored as bytes.  It lies beside the stage's
output (``resume_path``: ``<parent>/.<output name>.resume.npz``, hidden; a stage that needs a
folder uses ``resume_dir``), is written every few steps, is read back only by a run with the
same identity (a dict of the settings and input digests that determine the run's result;
another identity is refused with one line, as ``rdjax train`` refuses a checkpoint of another
config) and is deleted once the stage has written its output.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import numpy as np

from rdjax.errors import UserError
from rdjax.io import atomic_save_npz, load_npz

RESUME_FORMAT = "rdjax-resume-1"


def resume_path(out) -> Path:
    """The resume state of the stage whose output is ``out``."""
    out = Path(out)
    return out.parent / f".{out.name}.resume.npz"


def resume_dir(out) -> Path:
    """The resume folder of a stage that keeps several files (rdjax.learn.dagger)."""
    out = Path(out)
    return out.parent / f".{out.name}.resume"


def digest(*trees) -> str:
    """sha256 of the leaves (dtype, shape and bytes) of any pytrees of arrays."""
    h = hashlib.sha256()
    for tree in trees:
        for a in jax.tree.leaves(tree):
            a = np.ascontiguousarray(np.asarray(a))
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def check_identity(stored: dict, current: dict, *, path: Path) -> None:
    """UserError naming the first field where a resume state's run differs from this one."""
    a, b = _flat(json.loads(json.dumps(stored))), _flat(json.loads(json.dumps(current)))
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            raise UserError(f"{path} is the resume state of an interrupted run with {k}="
                            f"{a.get(k)!r}, but this run has {k}={b.get(k)!r}; rerun it as it "
                            f"was to resume, or delete {path} to start afresh")


def save_resume(path, *, trees: dict, record: dict) -> None:
    """Write the leaves of each named pytree and the JSON ``record`` to ``path``, atomically."""
    arrays = {f"{name}.{i:04d}": np.asarray(a) for name, tree in trees.items()
              for i, a in enumerate(jax.tree.leaves(tree))}
    rec = json.dumps({"format": RESUME_FORMAT, **record})
    atomic_save_npz(path, record=np.frombuffer(rec.encode(), np.uint8), **arrays)


def load_resume(path, *, templates: dict, identity: dict):
    """(trees shaped like ``templates``, record) of the resume state at ``path``, or None where
    there is none.  UserError if it is unreadable, of another format, or of another run."""
    path = Path(path)
    if not path.is_file():
        return None
    z = load_npz(path, required=("record",))
    try:
        rec = json.loads(z["record"].tobytes().decode())
    except (ValueError, UnicodeDecodeError):
        raise UserError(f"{path} is not a readable resume state; delete it to start afresh") \
            from None
    if rec.get("format") != RESUME_FORMAT:
        raise UserError(f"{path} is not an rdjax resume state (format {rec.get('format')!r}); "
                        f"delete it to start afresh")
    check_identity(rec.get("identity", {}), identity, path=path)
    trees = {}
    for name, tpl in templates.items():
        want = jax.tree.leaves(tpl)
        got = [z.get(f"{name}.{i:04d}") for i in range(len(want))]
        if any(g is None or g.shape != np.shape(w) or g.dtype != np.asarray(w).dtype
               for g, w in zip(got, want, strict=True)) or f"{name}.{len(want):04d}" in z:
            raise UserError(f"{path}: its {name} does not match this run's; delete it to start "
                            f"afresh")
        trees[name] = jax.tree.unflatten(jax.tree.structure(tpl),
                                         [jax.numpy.asarray(g) for g in got])
    return trees, rec


def clear_resume(path) -> None:
    """Remove a resume state (the stage has written its output)."""
    Path(path).unlink(missing_ok=True)
