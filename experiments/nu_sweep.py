# %% [markdown]
# # Table 1 around each of its three nu: how representative is one cell?
#
# Table 1 scores a model at three points, nu = 4.3, 6.5 and 8.8 with u0 = sin(pi x).  This
# script runs the same case (lam = 50 cos(nu arccos x), u0 = sin(pi x), the config's grid and
# horizon) at every nu in a window around each of them and prints, per model and window, the
# value at the centre next to the median, min and max over the window.  A cell whose centre
# sits far from its window's median is a point the window does not support: two models that
# differ there may not differ nearby.
#
#     python experiments/nu_sweep.py --config paper-05ms pretrained/paper-05ms-mod-long \
#         pretrained/paper-05ms-finetuned-sm [--half-width 0.2] [--n 9] [--plot sweep.png]
#
# One JSON line per (model, nu) case, then one per (model, window) summary.

# %%
import argparse
import json
from pathlib import Path

import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.config import get_config
from rdjax.data.sampling import sim_config
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.models.controller import load_neural_controller

ap = argparse.ArgumentParser()
ap.add_argument("models", nargs="+", help="DeepONet-LSTM or DeepONet-LTI model directories")
ap.add_argument("--config", default="paper-05ms", help="grid, horizon and sample period")
ap.add_argument("--centres", type=float, nargs="+", default=[4.3, 6.5, 8.8])
ap.add_argument("--half-width", type=float, default=0.2,
                help="window nu +- this (default 0.2: inside the training range 4 to 9)")
ap.add_argument("--n", type=int, default=9, help="odd number of nu per window (default 9)")
ap.add_argument("--plot", default=None, help="write E_U against nu to this PNG")
args = ap.parse_args()
if args.n < 3 or args.n % 2 == 0 or not (np.isfinite(args.half_width) and args.half_width > 0):
    raise SystemExit("error: --n must be odd and >= 3 and --half-width > 0")
if not np.all(np.isfinite(args.centres)):
    raise SystemExit(f"error: --centres must be finite numbers, got {args.centres}")

# %%
try:
    d = get_config(args.config).data
    cfg = sim_config(d)
    loaded = {m: load_neural_controller(m, kind="neural") for m in args.models}
    ctrls = {m: (ld.controller, ld.control_every(d.dt_sample)) for m, ld in loaded.items()}
except UserError as e:
    raise SystemExit(f"error: {e}") from None
offsets = np.linspace(-args.half_width, args.half_width, args.n)
nus = np.concatenate([c + offsets for c in args.centres])
lams, u0s = table1_cases(cfg.x, nus)
metrics, _ = evaluate_cases(lams, u0s, cfg=cfg, controllers=ctrls,
                            params={m: ld.params for m, ld in loaded.items()})

# %%
names = ("l2T", "E_u", "E_U")
for m in args.models:
    for i, nu in enumerate(nus):
        print(json.dumps({"model": m, "nu": round(float(nu), 6),
                          **{k: float(getattr(metrics[m], k)[i]) for k in names}}))
for m in args.models:
    for j, c in enumerate(args.centres):
        w = slice(j * args.n, (j + 1) * args.n)
        rec = {"model": m, "window": [round(c - args.half_width, 6), round(c + args.half_width, 6)]}
        for k in names:
            v = np.asarray(getattr(metrics[m], k))[w]
            rec[k] = {"centre": float(v[args.n // 2]), "median": float(np.median(v)),
                      "min": float(v.min()), "max": float(v.max())}
        print(json.dumps(rec))

# %%
if args.plot:
    from rdjax.eval.plots import plt, save

    fig, axes = plt.subplots(1, len(args.centres), figsize=(4 * len(args.centres), 3.2),
                             sharey=True)
    for j, (c, ax) in enumerate(zip(args.centres, np.atleast_1d(axes), strict=True)):
        w = slice(j * args.n, (j + 1) * args.n)
        for m in args.models:
            ax.semilogy(nus[w], np.asarray(metrics[m].E_U)[w], "o-", ms=3,
                        label=Path(m.rstrip("/")).name)
        ax.axvline(c, color="k", lw=0.5)
        ax.axhline(1e-2, color="r", lw=0.5, ls="--")
        ax.set_xlabel("nu")
    np.atleast_1d(axes)[0].set_ylabel("E_U, u0 = sin(pi x)")
    np.atleast_1d(axes)[0].legend(fontsize=6)
    save(fig, Path(args.plot))
