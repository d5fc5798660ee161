"""Backstepping kernels: closed forms, convergence order, reflection identity, PDE residual,
jit/vmap/grad behaviour."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import i1, jv

from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import (
    KernelConfig,
    control_gain,
    control_kernel,
    gains,
    observer_gain,
    observer_kernel,
)

X = np.linspace(0.0, 1.0, 101)


def bessel_k(lam, x, y):
    """Closed form k(x,y) = -lam y I1(z)/z, z = sqrt(lam (x^2-y^2)) (J1 for lam < 0)."""
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    z = np.sqrt(abs(lam) * np.maximum(x**2 - y**2, 0.0))
    safe = np.where(z > 1e-12, z, 1.0)
    f = (i1(safe) if lam > 0 else jv(1, safe)) / safe
    f = np.where(z > 1e-12, f, 0.5)
    return np.where(y <= x + 1e-14, -lam * y * f, 0.0)


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


k1_jit = jax.jit(control_gain, static_argnums=1)
g1_jit = jax.jit(observer_gain, static_argnums=1)


@pytest.mark.parametrize("lam0", [50.0, 30.0, 10.0, -20.0, -50.0])
def test_constant_lam_closed_form(lam0):
    lam = jnp.full(101, lam0)
    assert rel(k1_jit(lam, KernelConfig()), bessel_k(lam0, 1.0, X)) < 1e-7
    # observer: g(x,y) = k(1-y, 1-x) for constant lam, so g1(x) = -k(1, 1-x)
    assert rel(g1_jit(lam, KernelConfig()), -bessel_k(lam0, 1.0, 1.0 - X)) < 1e-7


def test_convergence_order():
    """Raw lattice scheme is second order; two-level Romberg is fourth order."""
    lam0 = 40.0
    ex = bessel_k(lam0, 1.0, X)
    lam = jnp.full(101, lam0)
    raw = [rel(k1_jit(lam, KernelConfig(levels=(r,))), ex) for r in (2, 4, 8)]
    slopes = np.diff(np.log(raw)) / np.log(0.5)
    assert np.all(np.abs(slopes - 2.0) < 0.05), slopes
    rich = [rel(k1_jit(lam, KernelConfig(levels=(r, 2 * r))), ex) for r in (2, 4)]
    slope4 = np.log(rich[0] / rich[1]) / np.log(2.0)
    assert 3.7 < slope4 < 4.3, (rich, slope4)


@pytest.mark.parametrize("nu", [3.0, 4.3, 6.5, 8.8, 10.0])
def test_chebyshev_family_accuracy(nu):
    """Default settings on 101 points vs a 3-level Romberg solution from 801 points."""
    xf = np.linspace(0.0, 1.0, 801)
    lam_f = chebyshev_lam(nu, xf)
    ref_cfg = KernelConfig(levels=(2, 4, 8))
    k_ref = np.asarray(k1_jit(lam_f, ref_cfg))[::8]
    g_ref = np.asarray(g1_jit(lam_f, ref_cfg))[::8]
    lam = chebyshev_lam(nu, X)
    assert rel(k1_jit(lam, KernelConfig()), k_ref) < 1e-6
    assert rel(g1_jit(lam, KernelConfig()), g_ref) < 1e-6


def test_full_kernel_closed_form_and_boundary():
    lam0 = 35.0
    K = np.asarray(control_kernel(jnp.full(101, lam0)))
    XX, YY = np.meshgrid(X, X, indexing="ij")
    ref = bessel_k(lam0, XX, YY)
    assert rel(K, ref) < 1e-7
    assert np.allclose(K[:, 0], 0.0, atol=1e-14)  # k(x,0) = 0
    assert np.allclose(np.diag(K), -0.5 * lam0 * X, atol=1e-9)  # k(x,x) = -1/2 int lam
    assert np.all(K[np.triu_indices(101, 1)] == 0.0)


def test_observer_kernel_pde_and_boundary_conditions():
    """g_xx - g_yy = -lam(x) g, g(1,y) = 0, g(x,x) = -1/2 int_x^1 lam (non-constant lam)."""
    nu = 6.5
    lam = np.asarray(chebyshev_lam(nu, X))
    G = np.asarray(observer_kernel(jnp.asarray(lam)))
    h = X[1]
    # boundary conditions
    assert np.max(np.abs(G[-1, :])) < 1e-9 * np.max(np.abs(G))
    xf = np.linspace(0, 1, 100001)
    lf = np.asarray(chebyshev_lam(nu, xf))
    cum = np.concatenate([[0], np.cumsum(0.5 * (lf[1:] + lf[:-1]) * (xf[1] - xf[0]))])
    tail = cum[-1] - cum[::1000]
    assert np.max(np.abs(np.diag(G) + 0.5 * tail)) < 1e-6 * np.max(np.abs(G))
    # PDE residual by second differences at interior points well inside the triangle
    i, j = np.meshgrid(np.arange(2, 99), np.arange(2, 99), indexing="ij")
    mask = j < i - 2
    i, j = i[mask], j[mask]
    gxx = (G[i + 1, j] - 2 * G[i, j] + G[i - 1, j]) / h**2
    gyy = (G[i, j + 1] - 2 * G[i, j] + G[i, j - 1]) / h**2
    res = gxx - gyy + lam[i] * G[i, j]
    scale = np.max(np.abs(lam[i] * G[i, j]))
    assert np.max(np.abs(res)) / scale < 2e-3  # O(h^2) of the finite-difference check
    # g1 = -g(x, 0) matches the observer gain
    g1 = np.asarray(observer_gain(jnp.asarray(lam)))
    assert rel(-G[:, 0], g1) < 1e-12


def test_vmap_equals_loop_and_jit_equals_eager():
    lams = chebyshev_lam(jnp.array([4.0, 6.0, 9.0]), X)
    batched = jax.jit(jax.vmap(gains))(lams)
    for b in range(3):
        k1, g1 = gains(lams[b])  # eager
        np.testing.assert_allclose(batched[0][b], k1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(batched[1][b], g1, rtol=0, atol=1e-12)


def test_new_lam_does_not_recompile():
    traces = []

    def f(lam):
        traces.append(1)
        return gains(lam)

    fj = jax.jit(f)
    for nu in (4.0, 5.0, 7.5):
        jax.block_until_ready(fj(chebyshev_lam(nu, X)))
    assert len(traces) == 1


def test_gradient_in_lam_matches_finite_difference():
    lam = chebyshev_lam(6.5, X)
    direction = jnp.asarray(np.sin(3 * X) + X**2)
    w = jnp.asarray(np.cos(2 * X))
    J = lambda l: jnp.sum(w * gains(l)[0]) + jnp.sum(w * gains(l)[1])
    g = jax.jit(jax.grad(J))(lam)
    eps = 1e-4
    fd = (J(lam + eps * direction) - J(lam - eps * direction)) / (2 * eps)
    assert abs(float(jnp.dot(g, direction)) - float(fd)) < 1e-7 * max(1.0, abs(float(fd)))


def test_bad_settings_refused():
    with pytest.raises(ValueError, match="even"):
        KernelConfig(levels=(3,))
    with pytest.raises(ValueError, match="increase"):
        KernelConfig(levels=(4, 2))
    with pytest.raises(ValueError, match="1-D"):
        control_gain(jnp.ones((3, 101)))
