# %% [markdown]
# # rdjax from a notebook: kernels, closed loop, the neural controller
#
# A script with cells (`# %%`): open it in VS Code / Jupyter (jupytext) or run it whole:
#
#     python experiments/notebook_closed_loop.py [MODEL] [--out FIG.png]
#
# MODEL is a trained DeepONet-LSTM (or DeepONet-LTI) model directory, or the index name of a
# committed one (pretrained/index.json); the default, paper-05ms-lti-floor-finetuned, is in
# every clone. Without a display and without --out the figure goes to
# runs/notebook_closed_loop.png (the script says so). The tests run this file on a tiny model;
# experiments/tour.ipynb is the same tour as a Jupyter notebook, executed by the tests.

# %%
import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rdjax  # noqa: F401  (enables float64 for the numerics)
from rdjax.eval.metrics import compare
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_with_gains

DEFAULT_OUT = "runs/notebook_closed_loop.png"
ap = argparse.ArgumentParser()
ap.add_argument("model", nargs="?", default="paper-05ms-lti-floor-finetuned",
                help="model directory or committed model name (default: %(default)s)")
ap.add_argument("--nu", type=float, default=6.5)
ap.add_argument("--out", default=None,
                help="save the figure here (PNG); without a display the default is "
                     f"{DEFAULT_OUT}")
args = ap.parse_args(sys.argv[1:] if "ipykernel" not in sys.modules else [])

# %% Load the trained model (a missing or mismatched one is a one-line error)
from rdjax.errors import UserError  # noqa: E402

try:
    loaded = load_neural_controller(args.model, kind="neural")
except UserError as e:
    raise SystemExit(f"error: {e}") from None

# %% Kernels for a batch of reaction coefficients: one jitted, vmapped call
x = np.linspace(0.0, 1.0, 101)
lams = chebyshev_lam(jnp.linspace(4.0, 9.0, 64), x)
k1s, g1s = jax.jit(jax.vmap(gains))(lams)
print("kernels:", k1s.shape, "k(1,1) for nu=4..9:", np.asarray(k1s[::16, -1]).round(3))

# %% The closed loop under backstepping (exact observer + control law)
lam = chebyshev_lam(args.nu, x)
u0 = jnp.sin(jnp.pi * jnp.asarray(x))
k1, g1 = jax.jit(gains)(lam)
cfg = SimConfig(dt_sample=min(1e-3, loaded.dt_sample))  # output grid: 1 ms or the model's period
sim = jax.jit(simulate_with_gains, static_argnames=("cfg", "controller", "save_fields"))
bs = sim(lam, k1, g1, u0, cfg=cfg, controller=BACKSTEPPING, save_fields=True)
print(f"backstepping: ||u(T)|| = {float(bs.l2[-1]):.3e}, max|U| = {float(jnp.abs(bs.U).max()):.2f}")

# %% The neural controller in the same loop (zero-order hold at its own sample period)
every = loaded.control_every(cfg.dt_sample)  # simulator samples per control period
ncfg = SimConfig(T=cfg.T, dt_sample=cfg.dt_sample, control_every=every)
nn = sim(lam, k1, g1, u0, cfg=ncfg, controller=loaded.controller, params=loaded.params,
         save_fields=True)
m = compare(nn, bs, cfg)
print(f"neural: ||u(T)|| = {float(m.l2T):.3e}, E_u = {float(m.E_u):.3e}, E_U = {float(m.E_U):.3e}")

# %% Gradient of a closed-loop cost with respect to the network weights (fine-tuning's core)
def cost(params):
    tr = simulate_with_gains(lam, k1, g1, u0, cfg=ncfg, controller=loaded.controller,
                             params=params)
    return jnp.sum(tr.l2**2) * cfg.dt_sample


grads = jax.jit(jax.grad(cost))(loaded.params)
gnorm = float(jnp.sqrt(sum(jnp.sum(g**2) for g in jax.tree.leaves(grads["net"]))))
print(f"|d cost / d weights| = {gnorm:.3e}")

# %% Plot
import matplotlib  # noqa: E402

matplotlib.use("Agg" if args.out else matplotlib.get_backend())
import matplotlib.pyplot as plt  # noqa: E402

# headless (no display, matplotlib fell back to a file backend) and no --out: plt.show() would
# draw nothing, so save to the default file instead
NON_INTERACTIVE = {"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"}
out = args.out
if out is None and "ipykernel" not in sys.modules \
        and matplotlib.get_backend().lower() in NON_INTERACTIVE:
    out = DEFAULT_OUT

fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
t = np.asarray(bs.t)
ax[0].plot(t, bs.U, "k--", label="backstepping")
name = "DeepONet-LTI" if loaded.kind.value == "deeponet-lti" else "DeepONet-LSTM"
ax[0].plot(t, nn.U, "r", label=name)
ax[0].set_xlabel("t")
ax[0].set_ylabel("U(t)")
ax[0].legend()
ax[1].semilogy(t, bs.l2, "k--", t, nn.l2, "r")
ax[1].set_xlabel("t")
ax[1].set_ylabel("||u(t)||")
fig.tight_layout()
if out:
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    print("figure:", out if args.out else f"{Path(out).resolve()} (no display; --out FILE to "
          "choose the file)")
else:
    plt.show()
