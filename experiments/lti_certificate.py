# %% [markdown]
# # Closed-loop eigenvalues of a DeepONet-LTI controller, per lam
#
# The DeepONet-LTI is linear in p for each lam, so its sampled-data closed loop with the plant
# is one matrix M(lam) (`rdjax.certify`): the spectral radius of M decides exponential
# stability, and log(rho) / dt is the decay rate.  This script prints one JSON line per nu of
# Table 1's family lam = 50 cos(nu arccos x) (default: 3 to 10, past the training range 4 to
# 9), with the closed-loop rate of the network (the whole state; and of the slowest mode in
# which the plant states take part, rdjax.certify.plant_rate) and of continuous backstepping
# on the same collocation, and with `--split test` a summary over a data split's lam:
#
#     python experiments/lti_certificate.py pretrained/paper-05ms-lti --split test
#
# (`--workdir` holds the data set; default runs/<the model's config>.)

# %%
import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.data.sampling import sim_config
from rdjax.data.store import load_split
from rdjax.errors import UserError
from rdjax.eval.certify import closed_loop_matrix, decay_rate, plant_rate
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback, build_propagator

ap = argparse.ArgumentParser()
ap.add_argument("model", help="a deeponet-lti model directory")
ap.add_argument("--nus", type=float, nargs="+", default=list(np.arange(3.0, 10.01, 0.25)))
ap.add_argument("--split", choices=["train", "val", "test"], default=None,
                help="also summarise the closed-loop rates over this data split's lam")
ap.add_argument("--workdir", default=None, help="run folder with data/ (for --split)")
args = ap.parse_args()
if not np.all(np.isfinite(args.nus)):
    raise SystemExit(f"error: --nus must be finite numbers, got {args.nus}")
try:
    loaded = load_neural_controller(args.model, kind="deeponet-lti")
    cfg = loaded.config
    # the simulator's grid and collocation at the controller's own period (T is unused)
    sim = replace(sim_config(cfg.data), dt_sample=loaded.dt_sample, control_every=1)
    split = None
    if args.split:
        split = load_split(Path(args.workdir or f"runs/{cfg.name}"), cfg, args.split)
except UserError as e:
    print(f"error: {e}", file=sys.stderr)
    raise SystemExit(2) from None
x = jnp.asarray(sim.x)
dt = loaded.dt_sample


_gains = jax.jit(gains)
_bs = jax.jit(lambda lam, k1, g1: build_propagator(lam, k1, g1, cfg=sim,
                                                   feedback=Feedback.OBSERVER).Phi)


def rates(lam):
    k1, g1 = _gains(lam)
    M = closed_loop_matrix(loaded, lam, k1, g1, sim=sim)
    bs = _bs(lam, k1, g1)
    return decay_rate(M, dt), plant_rate(M, sim.n_cheb - 1, dt), decay_rate(np.asarray(bs), dt)


# %%
for nu in args.nus:
    net, plant, bs = rates(chebyshev_lam(jnp.float64(nu), x))
    print(json.dumps({"nu": round(float(nu), 4), "rate_network": net, "rate_plant_modes": plant,
                      "rate_backstepping": bs, "stable": net < 0}))

# %%
if split is not None:
    t0 = time.perf_counter()
    lams = np.unique(np.asarray(split.lam), axis=0)  # one row per lam, not per trajectory
    got = np.array([rates(jnp.asarray(lam))[:2] for lam in lams])
    net, plant = got[:, 0], got[:, 1]
    print(json.dumps({"split": args.split, "n": int(net.size),
                      "stable_fraction": float(np.mean(net < 0)),
                      "rate_max": float(net.max()), "rate_median": float(np.median(net)),
                      "rate_min": float(net.min()), "rate_plant_modes_max": float(plant.max()),
                      "rate_plant_modes_median": float(np.median(plant)),
                      "seconds": round(time.perf_counter() - t0, 1)}))
