# %% [markdown]
# # Table 1 on a 0.1 ms output grid: the zero-order hold made visible
#
# `rdjax eval` integrates E_U and E_u on the data's 1 ms grid.  A controller held for 1 ms is
# then sampled only at its own update instants, so the error inside each hold interval does
# not show.  This script re-runs the three Table 1 cases (u0 = sin(pi x), T = 2) with the
# simulator's output grid refined to 0.1 ms (the plant's propagator is exact, so only the
# sampling of U, p and u changes) and prints norm u(T), E_u and E_U for each model, one line
# per (model, nu) (`--json PATH` also writes the rows):
#
#     python experiments/fine_grid.py pretrained/paper-finetuned pretrained/paper-05ms-finetuned-sm2
#
# From Python, `main(argv, out=None)` returns one row per (model, nu) with keys model,
# hold_s (the controller's sample period), grid_s (the output grid), nu, l2T, E_u, E_U.

# %%
import argparse

import jax
import jax.numpy as jnp

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, write_rows
from rdjax.errors import UserError
from rdjax.eval.cases import table1_cases
from rdjax.eval.metrics import compare
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_with_gains

NUS = (4.3, 6.5, 8.8)
_sim = jax.jit(simulate_with_gains, static_argnames=("cfg", "controller", "save_fields"))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="+", help="DeepONet-LSTM or DeepONet-LTI model directories")
    ap.add_argument("--dt", type=float, default=1e-4, help="output grid (s); default 1e-4")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def model_rows(model: str, ld, *, dt: float, fine: SimConfig, nus=NUS) -> list[dict]:
    """One row per nu for the loaded controller `ld` (from the directory `model`) on the
    output grid `fine` (period dt)."""
    lams, u0s = table1_cases(fine.x, nus)
    ncfg = SimConfig(dt_sample=dt, control_every=ld.control_every(dt))
    rows = []
    for nu, lam, u0 in zip(nus, jnp.asarray(lams), jnp.asarray(u0s)):
        k1, g1 = gains(lam)
        bs = _sim(lam, k1, g1, u0, cfg=fine, controller=BACKSTEPPING, save_fields=True)
        nn = _sim(lam, k1, g1, u0, cfg=ncfg, controller=ld.controller, params=ld.params,
                  save_fields=True)
        m = compare(nn, bs, fine)
        rows.append({"model": model, "hold_s": ld.dt_sample, "grid_s": dt, "nu": nu,
                     "l2T": float(m.l2T), "E_u": float(m.E_u), "E_U": float(m.E_U)})
    return rows


def line(row: dict) -> str:
    """The script's text line for one row."""
    return (f"{row['model']} (hold {row['hold_s'] * 1e3:g} ms, grid {row['grid_s'] * 1e3:g} ms) "
            f"nu={row['nu']}: norm u(T) {row['l2T']:.2e}  E_u {row['E_u']:.2e}  "
            f"E_U {row['E_U']:.2e}")


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """One row per (model, nu) (see the module docstring); `out` or --json also writes them."""
    args = parse_args(argv)
    try:
        fine = SimConfig(dt_sample=args.dt)
    except ValueError as e:
        raise UserError(f"--dt: {e}") from None
    loaded = [(model, load_neural_controller(model, kind="neural")) for model in args.models]
    rows = [r for model, ld in loaded for r in model_rows(model, ld, dt=args.dt, fine=fine)]
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main, lines=lambda rows: map(line, rows))
