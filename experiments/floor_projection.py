# %% [markdown]
# # What a decay floor does to a trained DeepONet-LTI, before any fine-tuning
#
# `rdjax finetune --lti-min-rate R` first projects the network's filter bank onto the floor
# R s^-1 (`rdjax.finetune.project_decay_floor`: modes already faster keep their poles, the
# slower ones go to the floor).  This probe runs Table 1 (u0 = sin(pi x)) for the network as
# it is and projected onto each floor, with no training, and gives one row per (floor, nu),
# printed as one JSON line each (`--json PATH` also writes the list of rows): how many modes
# moved, norm u(T), E_u and E_U, as `rdjax eval` measures them:
#
#     python experiments/floor_projection.py pretrained/paper-05ms-lti-lead --rates 6 7 8
#
# The projection lowers norm u(T) at once (the slow modes set it) and costs E_U, which the
# fine-tuning stage then wins back (README, "Fine-tuning under a decay floor").
#
# From Python, `main(argv, out=None)` returns the rows, with keys floor (s^-1; None for the
# network as it is), moved, nu, l2T, E_u, E_U.

# %%
import argparse
import math

import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, write_rows
from rdjax.data.sampling import sim_config
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.learn.finetune import project_decay_floor
from rdjax.models.controller import load_neural_controller
from rdjax.models.registry import merge, min_decay_of_rate


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", help="a DeepONet-LTI model directory")
    ap.add_argument("--rates", type=float, nargs="+", default=[6.0, 7.0, 8.0],
                    help="floors in s^-1 (default 6 7 8)")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def decays(loaded):
    model = merge(loaded.controller.graphdef, loaded.params["net"])
    return -np.real(np.asarray(model.bank.poles()[0]))  # per sample


def floor_rows(ld, rates) -> list[dict]:
    """Table 1 of the loaded DeepONet-LTI `ld`, as it is and projected onto each floor."""
    floors = [min_decay_of_rate(r, ld.dt_sample) for r in rates]
    cfg = ld.config
    sim = sim_config(cfg.data)
    lams, u0s = table1_cases(sim.x, cfg.eval.nus)
    every = ld.control_every(sim.dt_sample)
    base = decays(ld)
    variants = {"none": (ld, 0)}
    for rate, m in zip(rates, floors, strict=True):
        variants[f"{rate:g}"] = (project_decay_floor(ld, m), int(np.sum(base < m)))
    m, _ = evaluate_cases(lams, u0s, cfg=sim,
                          controllers={k: (v[0].controller, every) for k, v in variants.items()},
                          params={k: v[0].params for k, v in variants.items()},
                          chunk=len(cfg.eval.nus))
    rows = []
    for name, (_, moved) in variants.items():
        for i, nu in enumerate(cfg.eval.nus):
            rate = None if name == "none" else float(name)
            rec = {"floor": rate, "moved": moved, "nu": nu, "l2T": float(m[name].l2T[i]),
                   "E_u": float(m[name].E_u[i]), "E_U": float(m[name].E_U[i])}
            assert all(math.isfinite(v) for v in rec.values() if isinstance(v, float))
            rows.append(rec)
    return rows


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """One row per (floor, nu) (see the module docstring); `out` or --json also writes them."""
    args = parse_args(argv)
    ld = load_neural_controller(args.checkpoint, kind="deeponet-lti")
    rows = floor_rows(ld, args.rates)
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main)
