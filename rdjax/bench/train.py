"""Benchmarks of the train stage: optimiser steps (forward + backward + AdamW) per second at the
paper's model size, as sequence-steps/s and sequences/s, on whatever devices JAX sees; the
DeepONet-LSTM against the DeepONet-LTI on the 0.5 ms sequences."""

from __future__ import annotations

import time

import jax
import numpy as np

from rdjax.config import get_config, replace
from rdjax.learn.optim import for_training
from rdjax.learn.sharding import data_mesh
from rdjax.learn.steps import make_steps
from rdjax.models.registry import init_params, param_counts


def _train_rate(cfg, kind: str, *, batch: int, length: int, repeats: int = 3):
    mesh = data_mesh()
    g, params = init_params(cfg.model, kind, key=jax.random.key(0))
    tx, _ = for_training(cfg.train, 100, 10)
    opt = jax.jit(tx.init)(params)
    step, _ = make_steps(g, tx, alpha=cfg.train.alpha, beta=cfg.train.beta, mesh=mesh)
    rng = np.random.default_rng(0)
    lam = rng.normal(size=(batch, cfg.model.n_sensors)).astype(np.float32)
    p = rng.normal(size=(batch, length)).astype(np.float32)
    U = rng.normal(size=(batch, length)).astype(np.float32)
    w = np.ones(batch, np.float32)
    params, opt, t = step(params, opt, lam, p, U, w)  # compile
    jax.block_until_ready(t)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        params, opt, t = step(params, opt, lam, p, U, w)
        jax.block_until_ready(t)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run():
    cfg = get_config("paper")
    T = int(round(cfg.data.T / (cfg.train.stride * cfg.data.dt_sample))) + 1
    B = cfg.train.batch_size
    n = param_counts(cfg.model, "deeponet-lstm")["total"]
    dev = f"{len(jax.devices())} {jax.devices()[0].platform}"
    sec = _train_rate(cfg, "deeponet-lstm", batch=B, length=T)
    tag = f"paper size ({n} params), batch {B}, {T} samples, {dev}"
    yield {"name": f"train deeponet-lstm sequence-steps/s [{tag}]", "value": B * T / sec,
           "unit": "sequence-steps/s"}
    yield {"name": f"train deeponet-lstm sequences/s [{tag}]", "value": B / sec,
           "unit": "sequences/s"}
    yield {"name": f"train deeponet-lstm time per sequence-step [{tag}]",
           "value": sec / (B * T) * 1e6, "unit": "us"}
    sec = _train_rate(cfg, "deeponet", batch=B, length=T)
    yield {"name": f"train deeponet (memoryless) sequences/s [paper size, batch {B}, {T} "
                   f"samples, {dev}]", "value": B / sec, "unit": "sequences/s"}
    # the DeepONet-LTI: one FFT convolution per sequence instead of a recurrence
    c05 = get_config("paper-05ms")
    T05 = int(round(c05.data.T / (c05.train.stride * c05.data.dt_sample))) + 1
    for k in ("deeponet-lstm", "deeponet-lti"):
        sec = _train_rate(c05, k, batch=B, length=T05)
        nk = param_counts(c05.model, k)["total"]
        yield {"name": f"train {k} sequence-steps/s [paper-05ms ({nk} params), batch {B}, "
                       f"{T05} samples, {dev}]", "value": B * T05 / sec,
               "unit": "sequence-steps/s"}
    q = get_config("quick")
    Tq = int(round(q.data.T / (q.train.stride * q.data.dt_sample))) + 1
    sec = _train_rate(replace(q), "deeponet-lstm", batch=q.train.batch_size, length=Tq)
    nq = param_counts(q.model, "deeponet-lstm")["total"]
    yield {"name": f"train deeponet-lstm sequences/s [quick size ({nq} params), batch "
                   f"{q.train.batch_size}, {Tq} samples, {dev}]",
           "value": q.train.batch_size / sec, "unit": "sequences/s"}
