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
# This script prints the three for each period, one line per (period, controller), on an
# output grid equal to the period (as `rdjax eval` does for a controller of that period),
# u0 = sin(pi x), T = 2 (`--json PATH` also writes the rows):
#
#     python experiments/hold_floors.py --periods 1e-3 5e-4 2.5e-4
#
# From Python, `main(argv, out=None)` returns one row per (period, controller, nu), with keys
# period (s), controller, nu, E_U, E_u.

# %%
import argparse
import itertools

import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, write_rows
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.numerics.digital import DigitalBackstepping
from rdjax.numerics.simulate import SAMPLED_BACKSTEPPING, SimConfig


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--periods", type=float, nargs="+", default=[1e-3, 5e-4, 2.5e-4],
                    help="sample periods in s (each divides T = 2)")
    ap.add_argument("--nus", type=float, nargs="+", default=[4.3, 6.5, 8.8])
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def period_rows(h: float, cfg: SimConfig, nus: np.ndarray) -> list[dict]:
    """The three controllers at sample period h (output grid cfg), one row per nu."""
    lams, u0s = table1_cases(cfg.x, nus)
    ctrls = {"sampled-backstepping": (SAMPLED_BACKSTEPPING, 1),
             "digital-backstepping": (DigitalBackstepping(dt=h), 1),
             "digital-lead-0.5": (DigitalBackstepping(dt=h, lead=0.5), 1)}
    ms, _ = evaluate_cases(lams, u0s, cfg=cfg, controllers=ctrls, params={}, chunk=len(nus))
    return [{"period": h, "controller": name, "nu": float(nu), "E_U": float(ms[name].E_U[i]),
             "E_u": float(ms[name].E_u[i])} for name in ctrls for i, nu in enumerate(nus)]


def lines(rows: list[dict]) -> list[str]:
    """The script's text lines: one per (period, controller), its cells side by side."""
    out = []
    for (h, name), group in itertools.groupby(rows, lambda r: (r["period"], r["controller"])):
        cells = "  ".join(f"nu {r['nu']:g}: E_U {r['E_U']:.2e} E_u {r['E_u']:.2e}"
                          for r in group)
        out.append(f"{h * 1e3:g} ms  {name:21s} {cells}")
    return out


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """One row per (period, controller, nu); `out` or --json also writes them."""
    args = parse_args(argv)
    nus = np.asarray(args.nus)
    if not np.all(np.isfinite(nus)):
        raise UserError(f"--nus must be finite numbers, got {args.nus}")
    try:  # every period checked before anything runs
        cfgs = {h: SimConfig(dt_sample=h) for h in args.periods}
    except ValueError as e:
        raise UserError(str(e)) from None
    rows = [r for h, cfg in cfgs.items() for r in period_rows(h, cfg, nus)]
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main, lines=lines)
