# %% [markdown]
# # Closed-loop eigenvalues of a DeepONet-LTI controller, per lam
#
# The DeepONet-LTI is linear in p for each lam, so its sampled-data closed loop with the plant
# is one matrix M(lam) (`rdjax.certify`): the spectral radius of M decides exponential
# stability, and log(rho) / dt is the decay rate.  This script gives one row per nu of
# Table 1's family lam = 50 cos(nu arccos x) (default: 3 to 10, past the training range 4 to
# 9), with the closed-loop rate of the network (the whole state; and of the slowest mode in
# which the plant states take part, rdjax.certify.plant_rate) and of continuous backstepping
# on the same collocation, and with `--split test` a summary row over a data split's lam;
# each row is printed as one JSON line (`--json PATH` also writes the list of rows):
#
#     python experiments/lti_certificate.py pretrained/paper-05ms-lti-floor-finetuned --split test
#
# (`--workdir` holds the data set; default runs/<the model's config>.)  A zero-preserving
# DeepONet-LSTM is accepted too: its rows are those of its loop linearised about c = h = 0
# (`rdjax.eval.certify.lstm_linearisation`), local stability only.
#
# From Python, `main(argv, out=None)` returns the rows: per nu the keys nu, rate_network,
# rate_plant_modes, rate_backstepping, stable; the summary row has split, n,
# stable_fraction, rate_max, rate_median, rate_min, rate_plant_modes_max,
# rate_plant_modes_median, seconds.

# %%
import argparse
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, write_rows
from rdjax.data.sampling import sim_config
from rdjax.data.store import load_split
from rdjax.errors import UserError
from rdjax.eval.certify import closed_loop_matrix, decay_rate, plant_rate
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback, build_propagator

_gains = jax.jit(gains)
_bs = jax.jit(lambda lam, k1, g1, sim: build_propagator(lam, k1, g1, cfg=sim,
                                                        feedback=Feedback.OBSERVER).Phi,
              static_argnames=("sim",))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("model", help="a deeponet-lti model directory")
    ap.add_argument("--nus", type=float, nargs="+", default=list(np.arange(3.0, 10.01, 0.25)))
    ap.add_argument("--split", choices=["train", "val", "test"], default=None,
                    help="also summarise the closed-loop rates over this data split's lam")
    ap.add_argument("--workdir", default=None, help="run folder with data/ (for --split)")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def rates(loaded, sim, lam):
    """(network rate, rate of its slowest plant mode, backstepping rate) for one lam."""
    dt = loaded.dt_sample
    k1, g1 = _gains(lam)
    M = closed_loop_matrix(loaded, lam, k1, g1, sim=sim)
    bs = _bs(lam, k1, g1, sim=sim)
    return decay_rate(M, dt), plant_rate(M, sim.n_cheb - 1, dt), decay_rate(np.asarray(bs), dt)


def nu_rows(loaded, sim, nus) -> list[dict]:
    x = jnp.asarray(sim.x)
    rows = []
    for nu in nus:
        net, plant, bs = rates(loaded, sim, chebyshev_lam(jnp.float64(nu), x))
        rows.append({"nu": round(float(nu), 4), "rate_network": net, "rate_plant_modes": plant,
                     "rate_backstepping": bs, "stable": net < 0})
    return rows


def split_row(loaded, sim, split, name: str) -> dict:
    """The closed-loop rates summarised over the distinct lam of a data split."""
    t0 = time.perf_counter()
    lams = np.unique(np.asarray(split.lam), axis=0)  # one row per lam, not per trajectory
    got = np.array([rates(loaded, sim, jnp.asarray(lam))[:2] for lam in lams])
    net, plant = got[:, 0], got[:, 1]
    return {"split": name, "n": int(net.size), "stable_fraction": float(np.mean(net < 0)),
            "rate_max": float(net.max()), "rate_median": float(np.median(net)),
            "rate_min": float(net.min()), "rate_plant_modes_max": float(plant.max()),
            "rate_plant_modes_median": float(np.median(plant)),
            "seconds": round(time.perf_counter() - t0, 1)}


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """The rows described in the module docstring; `out` or --json also writes them."""
    args = parse_args(argv)
    if not np.all(np.isfinite(args.nus)):
        raise UserError(f"--nus must be finite numbers, got {args.nus}")
    loaded = load_neural_controller(args.model, kind="neural")
    cfg = loaded.config
    # the simulator's grid and collocation at the controller's own period (T is unused)
    sim = replace(sim_config(cfg.data), dt_sample=loaded.dt_sample, control_every=1)
    split = None
    if args.split:
        split = load_split(Path(args.workdir or f"runs/{cfg.name}"), cfg, args.split)
    rows = nu_rows(loaded, sim, args.nus)
    if split is not None:
        rows.append(split_row(loaded, sim, split, args.split))
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main, code=2)
