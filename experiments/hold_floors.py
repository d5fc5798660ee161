# %% [markdown]
# # What a sampled controller can reach: the exact law at several sample periods
#
# Table 1's targets (E_U, E_u <= 1e-2 at nu = 4.3, 6.5, 8.8) are distances from the
# *continuous* backstepping closed loop.  A controller that reads p and holds U every h
# seconds starts from two floors, both first order in h:
#
# - `sampled-backstepping`: the exact law with the continuous observer, sampled and held
#   (the hold alone);
# - `digital-backstepping`: the exact law with its observer fed only the samples of p, as one
#   would deploy it beside a sampled neural controller (hold and sampled measurement).
#
# and a third that is not a floor:
#
# - `digital-lead-0.5`: digital backstepping applying U_k + 0.5 (U_k - U_{k-1}), the law
#   extrapolated half a period ahead, which removes the hold's half-period lag (what
#   `rdjax train --lead 0.5` asks of a network): E_u about ten times lower at each period.
#
# This script prints the three for each period, on an output grid equal to the period (as
# `rdjax eval` does for a controller of that period), u0 = sin(pi x), T = 2:
#
#     python experiments/hold_floors.py --periods 1e-3 5e-4 2.5e-4

# %%
import argparse

import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.numerics.digital import DigitalBackstepping
from rdjax.numerics.simulate import SAMPLED_BACKSTEPPING, SimConfig

ap = argparse.ArgumentParser()
ap.add_argument("--periods", type=float, nargs="+", default=[1e-3, 5e-4, 2.5e-4],
                help="sample periods in s (each divides T = 2)")
ap.add_argument("--nus", type=float, nargs="+", default=[4.3, 6.5, 8.8])
args = ap.parse_args()

nus = np.asarray(args.nus)
if not np.all(np.isfinite(nus)):
    raise SystemExit(f"error: --nus must be finite numbers, got {args.nus}")
try:  # every period checked before anything runs
    cfgs = {h: SimConfig(dt_sample=h) for h in args.periods}
except ValueError as e:
    raise SystemExit(f"error: {e}") from None
for h, cfg in cfgs.items():
    lams, u0s = table1_cases(cfg.x, nus)
    ctrls = {"sampled-backstepping": (SAMPLED_BACKSTEPPING, 1),
             "digital-backstepping": (DigitalBackstepping(dt=h), 1),
             "digital-lead-0.5": (DigitalBackstepping(dt=h, lead=0.5), 1)}
    ms, _ = evaluate_cases(lams, u0s, cfg=cfg, controllers=ctrls, params={}, chunk=len(nus))
    for name in ctrls:
        m = ms[name]
        cells = "  ".join(f"nu {nu:g}: E_U {float(m.E_U[i]):.2e} E_u {float(m.E_u[i]):.2e}"
                          for i, nu in enumerate(nus))
        print(f"{h * 1e3:g} ms  {name:21s} {cells}")
