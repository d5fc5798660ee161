# %% [markdown]
# # What a decay floor does to a trained DeepONet-LTI, before any fine-tuning
#
# `rdjax finetune --lti-min-rate R` first projects the network's filter bank onto the floor
# R s^-1 (`rdjax.finetune.project_decay_floor`: modes already faster keep their poles, the
# slower ones go to the floor).  This probe runs Table 1 (u0 = sin(pi x)) for the network as
# it is and projected onto each floor, with no training, and prints one JSON line per
# (floor, nu): how many modes moved, norm u(T), E_u and E_U, as `rdjax eval` measures them:
#
#     python experiments/floor_projection.py pretrained/paper-05ms-lti-lead --rates 6 7 8
#
# The projection lowers norm u(T) at once (the slow modes set it) and costs E_U, which the
# fine-tuning stage then wins back (README, "Fine-tuning under a decay floor").

# %%
import argparse
import json
import math
import sys

import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.data.sampling import sim_config
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.learn.finetune import project_decay_floor
from rdjax.models.controller import load_neural_controller
from rdjax.models.registry import merge, min_decay_of_rate

ap = argparse.ArgumentParser()
ap.add_argument("checkpoint", help="a DeepONet-LTI model directory")
ap.add_argument("--rates", type=float, nargs="+", default=[6.0, 7.0, 8.0],
                help="floors in s^-1 (default 6 7 8)")
args = ap.parse_args()
try:
    ld = load_neural_controller(args.checkpoint, kind="deeponet-lti")
    floors = [min_decay_of_rate(r, ld.dt_sample) for r in args.rates]
except UserError as e:
    sys.exit(f"error: {e}")
cfg = ld.config
sim = sim_config(cfg.data)
lams, u0s = table1_cases(sim.x, cfg.eval.nus)
every = ld.control_every(sim.dt_sample)


def decays(loaded):
    model = merge(loaded.controller.graphdef, loaded.params["net"])
    return -np.real(np.asarray(model.bank.poles()[0]))  # per sample


base = decays(ld)
variants = {"none": (ld, 0)}
for rate, m in zip(args.rates, floors, strict=True):
    variants[f"{rate:g}"] = (project_decay_floor(ld, m), int(np.sum(base < m)))
m, _ = evaluate_cases(lams, u0s, cfg=sim,
                      controllers={k: (v[0].controller, every) for k, v in variants.items()},
                      params={k: v[0].params for k, v in variants.items()},
                      chunk=len(cfg.eval.nus))
for name, (_, moved) in variants.items():
    for i, nu in enumerate(cfg.eval.nus):
        rate = None if name == "none" else float(name)
        rec = {"floor": rate, "moved": moved, "nu": nu, "l2T": float(m[name].l2T[i]),
               "E_u": float(m[name].E_u[i]), "E_U": float(m[name].E_U[i])}
        assert all(math.isfinite(v) for v in rec.values() if isinstance(v, float))
        print(json.dumps(rec))
