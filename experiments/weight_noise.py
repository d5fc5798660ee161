# %% [markdown]
# # How flat is a fine-tuned network's optimum?
#
# A fresh Adam moves every weight by about lr per step whatever its gradient, so on a noisy
# batch a run near an optimum is a random walk of about lr sqrt(steps) per weight.  This probe
# adds Gaussian noise of standard deviation sigma to every weight of the network (the
# normaliser untouched) and runs N trajectories of a data split in closed loop, one row per
# (sigma, draw) with the median / p90 of E_U and the median norm u(T) (draw d is the same
# direction at every sigma: a line through the optimum):
#
#     python experiments/weight_noise.py pretrained/paper-05ms-lstm-lead --workdir WD \
#         --split val --n 96 --sigma 0 1e-5 3e-5 1e-4 --draws 2
#
# If noise of the size of a few hundred fine-tuning steps already raises the median as much
# as the runs drift, the runs' drift is the optimiser's noise, not a worse objective.
#
# From Python, `main(argv, out=None)` returns the rows, with keys sigma, draw, E_U_median,
# E_U_p90, l2T_median.

# %%
import argparse

import jax
import jax.numpy as jnp

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, split_cases, spread, write_rows
from rdjax.data.sampling import sim_config
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases
from rdjax.models.controller import load_neural_controller


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", help="a DeepONet-LSTM or DeepONet-LTI model directory")
    ap.add_argument("--workdir", required=True, help="the folder that holds the data set")
    ap.add_argument("--split", choices=("train", "val", "test"), default="val")
    ap.add_argument("--n", type=int, default=96, help="trajectories of the split (default 96)")
    ap.add_argument("--sigma", type=float, nargs="+", default=[0.0, 1e-5, 1e-4])
    ap.add_argument("--draws", type=int, default=1, help="noise draws per sigma > 0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def perturbed(params, sigma: float, key):
    """params with sigma x N(0, 1) added to every floating leaf of the network (params["net"]);
    the same key gives the same direction at every sigma."""
    leaves, tree = jax.tree.flatten(params["net"])
    keys = jax.random.split(key, len(leaves))
    noisy = [a + (sigma * jax.random.normal(k, a.shape, a.dtype)
                  if jnp.issubdtype(a.dtype, jnp.floating) else 0)
             for a, k in zip(leaves, keys, strict=True)]
    return {**params, "net": jax.tree.unflatten(tree, noisy)}


def noise_rows(ld, workdir, split: str, n: int, sigmas, draws: int, seed: int) -> list[dict]:
    lams, u0s = split_cases(workdir, ld.config, split, n)
    if draws < 1:
        raise UserError(f"--draws must be >= 1, got {draws}")
    sim = sim_config(ld.config.data)
    key = jax.random.key(seed)
    runs = [(s, d) for s in sigmas for d in range(draws if s > 0 else 1)]
    names = [f"sigma={s:g}#{d}" for s, d in runs]
    params = {nm: perturbed(ld.params, s, jax.random.fold_in(key, d)) if s > 0 else ld.params
              for nm, (s, d) in zip(names, runs, strict=True)}
    ctrls = {nm: (ld.controller, ld.control_every(sim.dt_sample)) for nm in names}
    m, _ = evaluate_cases(lams, u0s, cfg=sim, controllers=ctrls, params=params)
    return [{"sigma": s, "draw": d, "split": split, "n": n, **spread(m[nm])}
            for (s, d), nm in zip(runs, names, strict=True)]


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    args = parse_args(argv)
    ld = load_neural_controller(args.checkpoint)
    rows = noise_rows(ld, args.workdir, args.split, args.n, args.sigma, args.draws, args.seed)
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main)
