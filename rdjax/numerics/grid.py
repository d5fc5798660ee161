"""Grids and interpolation operators (static metadata, numpy-built constants).

Everything here is built once in numpy (float64) and closed over by jitted code as a constant:
grids are hashable, frozen, and carry no traced data.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """Equispaced grid x_i = i/(nx-1) on [0, 1] with trapezoid weights: the data grid of lam,
    u0, the kernels and the fields, the sensor points of the networks, the kernel lattices."""

    nx: int = 101

    def __post_init__(self):
        if int(self.nx) != self.nx or self.nx < 2:
            raise ValueError(f"a grid needs nx >= 2 points, got {self.nx}")

    @property
    def x(self) -> np.ndarray:
        return np.linspace(0.0, 1.0, self.nx)

    @property
    def dx(self) -> float:
        return 1.0 / (self.nx - 1)

    @property
    def weights(self) -> np.ndarray:
        w = np.full(self.nx, self.dx)
        w[0] = w[-1] = 0.5 * self.dx
        return w


@functools.lru_cache(maxsize=64)
def _cheb_cached(n: int):
    # Gauss-Lobatto points mapped to [0,1], ascending: x_j = (1 - cos(pi j/n))/2.
    j = np.arange(n + 1)
    s = np.cos(np.pi * j / n)  # descending on [-1,1]
    x = 0.5 * (1.0 - s)
    # Differentiation matrix on [-1,1] (Trefethen, Spectral Methods in MATLAB), then map.
    c = np.ones(n + 1)
    c[0] = c[-1] = 2.0
    c = c * (-1.0) ** j
    S = s[:, None] - s[None, :]
    D = np.outer(c, 1.0 / c) / (S + np.eye(n + 1))
    D = D - np.diag(D.sum(axis=1))
    # s = 1 - 2x  =>  d/dx = -2 d/ds
    D = -2.0 * D
    # Clenshaw-Curtis weights on [0,1]
    w = _clenshaw_curtis(n) * 0.5
    for a in (x, D, w):
        a.setflags(write=False)
    return x, D, w


def _clenshaw_curtis(n: int) -> np.ndarray:
    """Clenshaw-Curtis quadrature weights on [-1,1] for the n+1 Chebyshev points."""
    theta = np.pi * np.arange(n + 1) / n
    w = np.zeros(n + 1)
    v = np.ones(n - 1)
    if n % 2 == 0:
        w[0] = w[n] = 1.0 / (n**2 - 1)
        for k in range(1, n // 2):
            v -= 2.0 * np.cos(2 * k * theta[1:-1]) / (4 * k * k - 1)
        v -= np.cos(n * theta[1:-1]) / (n**2 - 1)
    else:
        w[0] = w[n] = 1.0 / n**2
        for k in range(1, (n - 1) // 2 + 1):
            v -= 2.0 * np.cos(2 * k * theta[1:-1]) / (4 * k * k - 1)
    w[1:-1] = 2.0 * v / n
    return w


@dataclass(frozen=True)
class Chebyshev:
    """Chebyshev-Gauss-Lobatto collocation on [0,1] with n+1 points (x_0 = 0, x_n = 1)."""

    n: int = 40

    def __post_init__(self):
        if int(self.n) != self.n or not (8 <= self.n <= 160):
            raise ValueError(f"Chebyshev collocation needs 8 <= n <= 160 intervals, got {self.n}")

    @property
    def x(self) -> np.ndarray:
        return _cheb_cached(self.n)[0]

    @property
    def D(self) -> np.ndarray:
        return _cheb_cached(self.n)[1]

    @property
    def D2(self) -> np.ndarray:
        D = self.D
        return D @ D

    @property
    def weights(self) -> np.ndarray:
        return _cheb_cached(self.n)[2]

    def to_points(self, xq: np.ndarray) -> np.ndarray:
        """Matrix (len(xq), n+1) evaluating the collocation polynomial at xq (barycentric)."""
        return barycentric_matrix(self.x, np.asarray(xq, dtype=np.float64), cheb=True)


def barycentric_matrix(xn: np.ndarray, xq: np.ndarray, *, cheb: bool) -> np.ndarray:
    n = len(xn) - 1
    if cheb:
        wb = (-1.0) ** np.arange(n + 1)
        wb[0] *= 0.5
        wb[-1] *= 0.5
    else:  # generic barycentric weights
        wb = 1.0 / np.prod(xn[:, None] - xn[None, :] + np.eye(n + 1), axis=1)
    diff = xq[:, None] - xn[None, :]
    exact = np.isclose(diff, 0.0, atol=1e-15, rtol=0.0)
    diff = np.where(exact, 1.0, diff)
    M = wb[None, :] / diff
    M = M / M.sum(axis=1, keepdims=True)
    rows = exact.any(axis=1)
    M[rows] = exact[rows].astype(np.float64)
    return M


@functools.lru_cache(maxsize=128)
def _lagrange_cached(nx: int, xq_key: tuple, order: int) -> np.ndarray:
    xq = np.array(xq_key)
    xn = Grid(nx).x
    h = 1.0 / (nx - 1)
    p = min(order, nx - 1)  # degree
    M = np.zeros((len(xq), nx))
    for r, xv in enumerate(xq):
        # stencil of p+1 points centred on xv, shifted inside [0, nx-1]
        start = int(np.floor(xv / h - (p - 1) / 2.0))
        start = min(max(start, 0), nx - 1 - p)
        idx = np.arange(start, start + p + 1)
        nodes = xn[idx]
        for a, ia in enumerate(idx):
            others = np.delete(nodes, a)
            M[r, ia] = np.prod((xv - others) / (nodes[a] - others))
    M.setflags(write=False)
    return M


def lagrange_matrix(nx: int, xq: np.ndarray, order: int = 7) -> np.ndarray:
    """Matrix (len(xq), nx) of local Lagrange interpolation of degree ``order`` from the
    equispaced nx-point grid on [0,1] to the points xq (exact on the grid points)."""
    xq = np.asarray(xq, dtype=np.float64)
    if xq.min() < -1e-12 or xq.max() > 1 + 1e-12:
        raise ValueError("interpolation points must lie in [0, 1]")
    return _lagrange_cached(int(nx), tuple(np.round(xq, 15).tolist()), int(order))
