# %% [markdown]
# # Table 1 on a 0.1 ms output grid: the zero-order hold made visible
#
# `rdjax eval` integrates E_U and E_u on the data's 1 ms grid.  A controller held for 1 ms is
# then sampled only at its own update instants, so the error inside each hold interval does
# not show.  This script re-runs the three Table 1 cases (u0 = sin(pi x), T = 2) with the
# simulator's output grid refined to 0.1 ms (the plant's propagator is exact, so only the
# sampling of U, p and u changes) and prints norm u(T), E_u and E_U for each model:
#
#     python experiments/fine_grid.py pretrained/paper-1ms-finetuned pretrained/paper-finetuned

# %%
import argparse

import jax
import jax.numpy as jnp

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.errors import UserError
from rdjax.eval.cases import table1_cases
from rdjax.eval.metrics import compare
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_with_gains

ap = argparse.ArgumentParser()
ap.add_argument("models", nargs="+", help="DeepONet-LSTM or DeepONet-LTI model directories")
ap.add_argument("--dt", type=float, default=1e-4, help="output grid (s); default 1e-4")
args = ap.parse_args()

try:
    fine = SimConfig(dt_sample=args.dt)
except ValueError as e:
    raise SystemExit(f"error: --dt: {e}") from None
sim = jax.jit(simulate_with_gains, static_argnames=("cfg", "controller", "save_fields"))
nus = (4.3, 6.5, 8.8)
lams, u0s = table1_cases(fine.x, nus)
for model in args.models:
    try:
        ld = load_neural_controller(model, kind="neural")
        ncfg = SimConfig(dt_sample=args.dt, control_every=ld.control_every(args.dt))
    except UserError as e:
        raise SystemExit(f"error: {e}") from None
    for nu, lam, u0 in zip(nus, jnp.asarray(lams), jnp.asarray(u0s)):
        k1, g1 = gains(lam)
        bs = sim(lam, k1, g1, u0, cfg=fine, controller=BACKSTEPPING, save_fields=True)
        nn = sim(lam, k1, g1, u0, cfg=ncfg, controller=ld.controller, params=ld.params,
                 save_fields=True)
        m = compare(nn, bs, fine)
        print(f"{model} (hold {ld.dt_sample * 1e3:g} ms, grid {args.dt * 1e3:g} ms) nu={nu}: "
              f"norm u(T) {float(m.l2T):.2e}  E_u {float(m.E_u):.2e}  E_U {float(m.E_U):.2e}")
