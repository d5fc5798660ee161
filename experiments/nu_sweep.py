# %% [markdown]
# # Table 1 around each of its three nu: how representative is one cell?
#
# Table 1 scores a model at three points, nu = 4.3, 6.5 and 8.8 with u0 = sin(pi x).  This
# script runs the same case (lam = 50 cos(nu arccos x), u0 = sin(pi x), the config's grid and
# horizon) at every nu in a window around each of them and gives, per model and window, the
# value at the centre next to the median, min and max over the window.  A cell whose centre
# sits far from its window's median is a point the window does not support: two models that
# differ there may not differ nearby.
#
#     python experiments/nu_sweep.py --config paper-05ms pretrained/paper-05ms-finetuned-sm2 \
#         [--half-width 0.2] [--n 9] [--plot sweep.png]
#
# One row per (model, nu) case, then one per (model, window) summary, each printed as one
# JSON line (`--json PATH` also writes the list of rows).  From Python, `main(argv, out=None)`
# returns the rows: case rows with keys model, nu, l2T, E_u, E_U; window rows with keys
# model, window ([lo, hi]) and l2T, E_u, E_U, each a dict of centre, median, min, max.

# %%
import argparse
from pathlib import Path

import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, write_rows
from rdjax.config import get_config
from rdjax.data.sampling import sim_config
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.models.controller import load_neural_controller

NAMES = ("l2T", "E_u", "E_U")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="+", help="DeepONet-LSTM or DeepONet-LTI model directories")
    ap.add_argument("--config", default="paper-05ms", help="grid, horizon and sample period")
    ap.add_argument("--centres", type=float, nargs="+", default=[4.3, 6.5, 8.8])
    ap.add_argument("--half-width", type=float, default=0.2,
                    help="window nu +- this (default 0.2: inside the training range 4 to 9)")
    ap.add_argument("--n", type=int, default=9, help="odd number of nu per window (default 9)")
    ap.add_argument("--plot", default=None, help="write E_U against nu to this PNG")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def sweep(models, *, config: str, centres, half_width: float, n: int):
    """(nus, metrics per model) of the Table 1 case at n nu in each window."""
    d = get_config(config).data
    cfg = sim_config(d)
    loaded = {m: load_neural_controller(m, kind="neural") for m in models}
    ctrls = {m: (ld.controller, ld.control_every(d.dt_sample)) for m, ld in loaded.items()}
    offsets = np.linspace(-half_width, half_width, n)
    nus = np.concatenate([c + offsets for c in centres])
    lams, u0s = table1_cases(cfg.x, nus)
    metrics, _ = evaluate_cases(lams, u0s, cfg=cfg, controllers=ctrls,
                                params={m: ld.params for m, ld in loaded.items()})
    return nus, metrics


def sweep_rows(models, nus, metrics, *, centres, half_width: float, n: int) -> list[dict]:
    """The case rows, then the window rows (see the module docstring)."""
    rows = []
    for m in models:
        for i, nu in enumerate(nus):
            rows.append({"model": m, "nu": round(float(nu), 6),
                         **{k: float(getattr(metrics[m], k)[i]) for k in NAMES}})
    for m in models:
        for j, c in enumerate(centres):
            w = slice(j * n, (j + 1) * n)
            rec = {"model": m, "window": [round(c - half_width, 6), round(c + half_width, 6)]}
            for k in NAMES:
                v = np.asarray(getattr(metrics[m], k))[w]
                rec[k] = {"centre": float(v[n // 2]), "median": float(np.median(v)),
                          "min": float(v.min()), "max": float(v.max())}
            rows.append(rec)
    return rows


def plot_sweep(path, models, nus, metrics, *, centres, n: int) -> None:
    """E_U against nu, one panel per window, written to the PNG `path`."""
    from rdjax.eval.plots import plt, save

    fig, axes = plt.subplots(1, len(centres), figsize=(4 * len(centres), 3.2), sharey=True)
    for j, (c, ax) in enumerate(zip(centres, np.atleast_1d(axes), strict=True)):
        w = slice(j * n, (j + 1) * n)
        for m in models:
            ax.semilogy(nus[w], np.asarray(metrics[m].E_U)[w], "o-", ms=3,
                        label=Path(m.rstrip("/")).name)
        ax.axvline(c, color="k", lw=0.5)
        ax.axhline(1e-2, color="r", lw=0.5, ls="--")
        ax.set_xlabel("nu")
    np.atleast_1d(axes)[0].set_ylabel("E_U, u0 = sin(pi x)")
    np.atleast_1d(axes)[0].legend(fontsize=6)
    save(fig, Path(path))


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """The rows described in the module docstring; `out` or --json also writes them, and
    --plot draws E_U against nu."""
    args = parse_args(argv)
    if args.n < 3 or args.n % 2 == 0 or not (np.isfinite(args.half_width)
                                             and args.half_width > 0):
        raise UserError("--n must be odd and >= 3 and --half-width > 0")
    if not np.all(np.isfinite(args.centres)):
        raise UserError(f"--centres must be finite numbers, got {args.centres}")
    window = dict(centres=args.centres, half_width=args.half_width, n=args.n)
    nus, metrics = sweep(args.models, config=args.config, **window)
    rows = sweep_rows(args.models, nus, metrics, **window)
    write_rows(rows, out if out is not None else args.json)
    if args.plot:
        plot_sweep(args.plot, args.models, nus, metrics, centres=args.centres, n=args.n)
    return rows


# %%
if __name__ == "__main__":
    run_experiment(main)
