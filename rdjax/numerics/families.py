"""Reaction coefficients and initial conditions used by the paper and the data sets."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def chebyshev_lam(nu, x, amplitude: float = 50.0):
    """lam(x) = amplitude * cos(nu * arccos(x)) (paper: amplitude 50, nu ~ U[4, 9]).

    ``nu`` may be a scalar or an array; the result has shape nu.shape + x.shape."""
    nu = jnp.asarray(nu, jnp.float64)
    x = jnp.asarray(x, jnp.float64)
    return amplitude * jnp.cos(nu[..., None] * jnp.arccos(jnp.clip(x, -1.0, 1.0)))


def sine_series(coeffs, x):
    """u0(x) = sum_k a_k sin(k pi x), k = 1..len(a) (vanishes at both ends).

    ``coeffs`` (..., K) -> (..., len(x))."""
    coeffs = jnp.asarray(coeffs, jnp.float64)
    x = jnp.asarray(x, jnp.float64)
    k = jnp.arange(1, coeffs.shape[-1] + 1)
    return jnp.einsum("...k,kx->...x", coeffs, jnp.sin(jnp.pi * k[:, None] * x[None, :]))


def sample_sine_coeffs(k_dir, k_norm, shape: tuple, *, modes: int, decay: float,
                       norm_min: float, norm_max: float):
    """Random smooth initial conditions u0 = sum_{k<=modes} a_k sin(k pi x) (the data set's
    family): a_k ~ N(0, 1) / k**decay from ``k_dir``, then scaled so that
    ||u0||_L2 = sqrt(sum_k a_k^2 / 2) ~ U[norm_min, norm_max] from ``k_norm``.
    Returns float64 coefficients of shape ``shape + (modes,)``."""
    f64 = jnp.float64
    k = jnp.arange(1, modes + 1, dtype=f64)
    a = jax.random.normal(k_dir, (*shape, modes), f64) / k**decay
    r = jax.random.uniform(k_norm, shape, f64, norm_min, norm_max)
    return a * (r / jnp.sqrt(0.5 * jnp.sum(a * a, axis=-1)))[..., None]
