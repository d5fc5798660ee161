"""The random inputs of a data set: nu, the initial conditions and the split.

Sampling (all from ``jax.random.key(seed)``, split into one key per purpose)::

    nu_l  ~ U[nu_min, nu_max],            lam_l(x) = amplitude cos(nu_l arccos x)
                                          (or row l of data.lam_file, nu_l = NaN)
    a_lik ~ N(0, 1) / k**ic_decay,        u0_li(x) = sum_{k=1..ic_modes} a_lik sin(k pi x)
    a_li  <- a_li * r_li / ||u0_li||,     r_li ~ U[ic_norm_min, ic_norm_max]
    split:  a random permutation of the lam ids, cut at the fractions ``split``

with ||u0|| = sqrt(int_0^1 u0^2) = sqrt(sum_k a_k^2 / 2) (exact for the sine series;
``rdjax.numerics.families.sample_sine_coeffs``).  Everything is drawn up front for all lam, so
the data do not depend on how the work is chunked or sharded.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.config import DataConfig
from rdjax.errors import UserError
from rdjax.io import load_npy
from rdjax.numerics.families import chebyshev_lam, sample_sine_coeffs, sine_series
from rdjax.numerics.grid import lagrange_matrix
from rdjax.numerics.simulate import SimConfig


class Samples(NamedTuple):
    """The random inputs of a data set (numpy, float64)."""

    nu: np.ndarray  # (n_lam,)
    u0_coeffs: np.ndarray  # (n_lam, n_ic, ic_modes)
    split: dict[str, np.ndarray]  # split name -> ascending lam ids


def sim_config(dc: DataConfig, *, T: float | None = None, control_every: int = 1) -> SimConfig:
    """The simulator config of a data config: its grid, resolution and sample period, over
    its horizon or ``T``, with the sampled controller stepping every ``control_every``
    samples (UserError if the combination is invalid)."""
    try:
        return SimConfig(nx=dc.nx, n_cheb=dc.n_cheb, T=dc.T if T is None else T,
                         dt_sample=dc.dt_sample, control_every=control_every)
    except ValueError as e:  # name the data config only where it alone is at fault
        raise UserError(str(e) if (T, control_every) != (None, 1) else f"data config: {e}") \
            from None


def split_counts(n_lam: int, fractions) -> tuple[int, int, int]:
    """(n_train, n_val, n_test): val and test rounded, at least 1 each when their fraction is
    positive and n_lam allows it; train gets the rest."""
    _, fv, ft = fractions
    n_val = int(round(fv * n_lam))
    n_test = int(round(ft * n_lam))
    if fv > 0 and n_val == 0 and n_lam - n_test >= 2:
        n_val = 1
    if ft > 0 and n_test == 0 and n_lam - n_val >= 2:
        n_test = 1
    n_train = n_lam - n_val - n_test
    if n_train < 1:
        raise UserError(f"data.n_lam={n_lam} is too small for the split {tuple(fractions)}")
    return n_train, n_val, n_test


def read_profiles(path, what: str, x: np.ndarray, *, ndim: int) -> np.ndarray:
    """Real, finite values at n >= 5 equispaced points of [0, 1] (ends included) from a .npy
    file, one profile (``ndim=1``) or one per row (``ndim=2``), on the points x (local Lagrange
    interpolation of degree <= 7; the values themselves where x is that grid).  UserError,
    naming ``what``, otherwise.  The one reader of the user's lam and u0 files: ``rdjax
    simulate --lam/--u0``, ``rdjax kernels --lam`` and ``data.lam_file``."""
    a = load_npy(path)
    layout = "a 1-D array" if ndim == 1 else "a 2-D array, one profile per row,"
    if a.dtype.kind not in "fiu" or a.ndim != ndim or a.shape[-1] < 5:
        raise UserError(f"{what} {path} must hold {layout} of real numbers at n >= 5 "
                        f"equispaced points of [0, 1]; got {a.dtype} of shape {a.shape}")
    a = np.asarray(a, np.float64)
    if not np.all(np.isfinite(a)):
        raise UserError(f"{what} {path} contains NaN or inf")
    n, x = a.shape[-1], np.asarray(x, np.float64)
    if x.shape == (n,) and np.array_equal(x, np.linspace(0.0, 1.0, n)):
        return a
    return a @ lagrange_matrix(n, x, min(7, n - 1)).T


_READ: dict = {}  # data.lam_file on a grid, by (path, mtime, size, grid): read once per run


def lam_profiles(dc: DataConfig, x: np.ndarray) -> np.ndarray:
    """The lam of ``data.lam_file`` on the points x: (n_lam, len(x)); UserError unless the file
    holds n_lam rows of n >= 5 finite values at equispaced points of [0, 1]."""
    x = np.asarray(x, np.float64)
    try:
        st = os.stat(dc.lam_file)
        key = (str(dc.lam_file), st.st_mtime_ns, st.st_size, x.tobytes())
    except OSError:
        key = None  # read_profiles says what is wrong
    if key not in _READ:
        a = read_profiles(dc.lam_file, "data.lam_file", x, ndim=2)
        if a.shape[0] != dc.n_lam:
            raise UserError(f"data.lam_file {dc.lam_file} holds {a.shape[0]} lam profiles; "
                            f"set data.n_lam={a.shape[0]} (it is {dc.n_lam})")
        if key is None:
            return a
        _READ.clear()
        _READ[key] = a
    return _READ[key]


def lam_of(dc: DataConfig, nu: np.ndarray, ids: np.ndarray, x: np.ndarray) -> np.ndarray:
    """lam of the data set's lam ids on x: the paper family at nu[ids], or rows of
    data.lam_file."""
    if dc.lam_file:
        return lam_profiles(dc, x)[ids]
    return np.asarray(chebyshev_lam(nu[ids], x, dc.amplitude))


def sample_inputs(dc: DataConfig, *, key: jax.Array) -> Samples:
    """Draw nu, the initial-condition coefficients and the split from ``key`` (module doc).
    With data.lam_file, nu is NaN (the lam are the file's rows, in order)."""
    k_nu, k_dir, k_norm, k_split = jax.random.split(key, 4)
    f64 = jnp.float64
    if dc.lam_file:
        lam_profiles(dc, np.linspace(0.0, 1.0, 5))  # checks the file now, in one line
    # on the CPU backend whatever the default device, so the inputs are the same everywhere
    with jax.default_device(jax.local_devices(backend="cpu")[0]):
        nu = jax.random.uniform(k_nu, (dc.n_lam,), f64, dc.nu_min, dc.nu_max)
        if dc.lam_file:
            nu = jnp.full((dc.n_lam,), jnp.nan, f64)
        a = u0_coeffs(dc, k_dir, k_norm, (dc.n_lam, dc.n_ic))
        perm = np.asarray(jax.random.permutation(k_split, dc.n_lam))
    n_tr, n_va, _ = split_counts(dc.n_lam, dc.split)
    cuts = {"train": perm[:n_tr], "val": perm[n_tr : n_tr + n_va], "test": perm[n_tr + n_va :]}
    split = {s: np.sort(v).astype(np.int64) for s, v in cuts.items()}
    return Samples(nu=np.asarray(nu), u0_coeffs=np.asarray(a), split=split)


def u0_coeffs(dc: DataConfig, k_dir, k_norm, shape: tuple):
    """The data config's initial-condition family (``rdjax.numerics.families.
    sample_sine_coeffs``): sine coefficients of shape ``shape + (ic_modes,)``."""
    return sample_sine_coeffs(k_dir, k_norm, shape, modes=dc.ic_modes, decay=dc.ic_decay,
                              norm_min=dc.ic_norm_min, norm_max=dc.ic_norm_max)


def initial_condition(u0_coeffs, x) -> np.ndarray:
    """u0 on the grid x from stored coefficients (..., K), ends set to exactly 0: the initial
    state the data set was simulated from."""
    u0 = np.array(sine_series(np.asarray(u0_coeffs), np.asarray(x)))
    u0[..., 0] = 0.0
    u0[..., -1] = 0.0
    return u0
