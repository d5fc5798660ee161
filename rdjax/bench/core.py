"""Benchmarks of the numerical core (compile excluded unless the name says so)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.numerics.families import chebyshev_lam, sine_series
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate


def _time(fn, *args, repeats=3):
    best = np.inf
    for r in range(repeats):
        a = [x * (1.0 + 1e-6 * (r + 1)) for x in args]  # new values, same shapes
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        best = min(best, time.perf_counter() - t0)
    return best


def _rec(name, value, unit, **extra):
    return {"name": name, "value": float(value), "unit": unit, **extra}


def run():
    x = np.linspace(0.0, 1.0, 101)
    key = jax.random.key(0)
    k_nu, k_ic = jax.random.split(key)
    nus = jax.random.uniform(k_nu, (1000,), minval=3.0, maxval=10.0)
    lams = chebyshev_lam(nus, x)

    kern1 = jax.jit(gains)
    t0 = time.perf_counter()
    jax.block_until_ready(kern1(lams[0]))
    yield _rec("kernels_single_compile_seconds", time.perf_counter() - t0, "s")
    yield _rec("kernels_single_seconds", _time(kern1, lams[0], repeats=5), "s")
    kernb = jax.jit(jax.vmap(gains))
    t0 = time.perf_counter()
    jax.block_until_ready(kernb(lams))
    yield _rec("kernels_batch1000_compile_seconds", time.perf_counter() - t0, "s")
    yield _rec("kernels_batch1000_seconds", _time(kernb, lams), "s", target=2.0)

    cfg = SimConfig()
    coeffs = jax.random.normal(k_ic, (100, 10, 6)) / jnp.arange(1, 7) ** 1.5
    u0s = sine_series(coeffs, x)
    sim1 = jax.jit(lambda l, u: simulate(l, u, cfg=cfg, controller=BACKSTEPPING).l2)
    t0 = time.perf_counter()
    jax.block_until_ready(sim1(lams[0], u0s[0, 0]))
    yield _rec("closed_loop_single_compile_seconds", time.perf_counter() - t0, "s")
    yield _rec("closed_loop_single_seconds", _time(sim1, lams[0], u0s[0, 0], repeats=5), "s")

    def batch(lams100, u0s):
        one = lambda l, u: simulate(l, u, cfg=cfg, controller=BACKSTEPPING)
        tr = jax.vmap(jax.vmap(one, in_axes=(None, 0)))(lams100, u0s)
        return tr.U, tr.p, tr.l2, tr.l2err

    simb = jax.jit(batch)
    t0 = time.perf_counter()
    jax.block_until_ready(simb(lams[:100], u0s))
    yield _rec("closed_loop_batch1000_compile_seconds", time.perf_counter() - t0, "s")
    sec = _time(simb, lams[:100], u0s, repeats=2)
    yield _rec(
        "closed_loop_batch1000_seconds", sec, "s", target=10.0,
        note="100 lam x 10 u0, T=2, dt_s=1e-3, n_cheb=32, kernels included",
    )
    yield _rec("closed_loop_trajectories_per_second", 1000.0 / sec, "1/s")

    # the same batch on the independent plant (SimConfig(plant="fd")): 201 FD nodes, the
    # Chebyshev observer beside it (a 230-state loop against 62)
    fd = SimConfig(plant="fd", n_fd=201)

    def batch_fd(lams100, u0s):
        one = lambda l, u: simulate(l, u, cfg=fd, controller=BACKSTEPPING)
        tr = jax.vmap(jax.vmap(one, in_axes=(None, 0)))(lams100, u0s)
        return tr.U, tr.p, tr.l2, tr.l2err

    simf = jax.jit(batch_fd)
    jax.block_until_ready(simf(lams[:100], u0s))
    sec_fd = _time(simf, lams[:100], u0s, repeats=2)
    yield _rec("closed_loop_fd201_batch1000_seconds", sec_fd, "s",
               note="as closed_loop_batch1000 on the FD plant, n_fd=201")
