"""The chunks a data set is generated in: their inputs, files, fingerprint and reuse.

Each chunk of ``chunk_lam`` lam is saved as it completes, stamped with a fingerprint of
(format, versions, platform, seed, data config); a rerun reuses only chunks with the expected
fingerprint and regenerates the rest, so a killed run resumes and never mixes chunks of two
configs or seeds.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import numpy as np

import rdjax
from rdjax.config import Config, DataConfig, to_dict
from rdjax.data.sampling import Samples, initial_condition, lam_of
from rdjax.data.store import FORMAT, SPLITS
from rdjax.errors import UserError
from rdjax.io import load_npz, sha256_file

CHUNK_ARRAYS = ("fingerprint", "chunk", "lam_start", "nu", "lam", "k1", "g1", "u0_coeffs",
                 "U", "p", "l2T", "maxU")


def fingerprint(cfg: Config, seed: int) -> str:
    """Identity of the bytes a run produces: chunks and data sets are reused only on a match."""
    ident = {
        "format": FORMAT,
        "rdjax": rdjax.__version__,
        "jax": jax.__version__,
        "platform": jax.devices()[0].platform,
        "seed": int(seed),
        "data": to_dict(cfg.data),
    }
    if cfg.data.lam_file:  # the user's lam by content, not only by path
        ident["lam_file_sha256"] = sha256_file(cfg.data.lam_file)
    else:  # the data sets made before the field existed keep their fingerprint
        del ident["data"]["lam_file"]
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def chunk_path(root: Path, i: int) -> Path:
    return root / "chunks" / f"chunk_{i:05d}.npz"


def chunk_inputs(dc: DataConfig, s: Samples, x: np.ndarray, i: int):
    """lam (c, nx), u0 (c, n_ic, nx) of chunk i, padded to chunk_lam with its last lam."""
    c = dc.chunk_lam
    ids = np.arange(i * c, min((i + 1) * c, dc.n_lam))
    ids = np.concatenate([ids, np.full(c - len(ids), ids[-1])])
    lam = lam_of(dc, s.nu, ids, x)
    return lam, initial_condition(s.u0_coeffs[ids], x)


def load_chunk(path: Path, *, fp: str, i: int, dc: DataConfig, s: Samples, n_t: int):
    """The chunk's arrays if it is complete and belongs to this run, else None."""
    try:
        z = load_npz(path, required=CHUNK_ARRAYS)
    except UserError:
        return None
    lo = i * dc.chunk_lam
    n = min(dc.chunk_lam, dc.n_lam - lo)
    ok = (
        str(z["fingerprint"]) == fp
        and int(z["chunk"]) == i
        and int(z["lam_start"]) == lo
        and z["U"].shape == (n, dc.n_ic, n_t)
        and z["p"].shape == (n, dc.n_ic, n_t)
        and z["k1"].shape == (n, dc.nx)
        and np.array_equal(z["nu"], s.nu[lo : lo + n], equal_nan=True)
        and np.array_equal(z["u0_coeffs"], s.u0_coeffs[lo : lo + n])
    )
    return z if ok else None


def remove_chunks(root: Path) -> None:
    """Remove the chunks and any temporary files a killed writer left (rdjax.io names them
    ``.<name>.<random>.tmp``)."""
    d = root / "chunks"
    if d.is_dir():
        for pattern in ("chunk_*.npz", ".chunk_*.tmp"):
            for f in d.glob(pattern):
                f.unlink(missing_ok=True)
        try:
            d.rmdir()
        except OSError:
            pass
    for name in (*(f"{s}.npz" for s in SPLITS), "meta.json", "generation.json"):
        for f in root.glob(f".{name}.*.tmp"):
            f.unlink(missing_ok=True)
