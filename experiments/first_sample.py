# %% [markdown]
# # How much of a network's Table 1 error is its first sample?
#
# The exact law is a convolution from t = 0, U(t) = int_0^t k(t - s) p(s) ds (plus the
# observer's state, zero at t = 0), and p jumps at t = 0: p(0) = u0'(0).  A recurrent
# network that sums its samples gives p_0 the weight of every later sample, where the
# trapezoid rule gives it half; the error, 1/2 dt k(t_j) p_0, lasts as long as the kernel.
# This probe runs Table 1 (u0 = sin(pi x)) with the controller's first measurement scaled by
# each c (the network itself unchanged) and gives one row per (c, nu), printed as one JSON
# line each (`--json PATH` also writes the list of rows):
#
#     python experiments/first_sample.py runs/late5/models/deeponet-lti-mod --c 1 0.75 0.5
#
# With `--split val --workdir WD --n N` it runs N trajectories of that data split instead
# (evenly spaced through it) and gives one row per c with the median / p90 of E_U and the
# median norm u(T): a c chosen there is chosen without looking at Table 1.
#
# A network trained under c = 1 has partly absorbed the error into its kernel, so its best c
# need not be 1/2; `rdjax train --model deeponet-lti --first-weight 0.5` trains the
# network under the trapezoid weight instead (rdjax.model.DeepONetLTI).
#
# From Python, `main(argv, out=None)` returns the rows, with keys c, nu, l2T, E_u, E_U.

# %%
import argparse
import dataclasses
from typing import Any

import jax.numpy as jnp

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, split_cases, spread, write_rows
from rdjax.data.sampling import sim_config
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases, table1_cases
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.propagator import Feedback


@dataclasses.dataclass(frozen=True)
class FirstScaled:
    """A controller whose first measurement is multiplied by ``c`` before ``inner`` reads it."""

    inner: Any
    c: float
    feedback: Feedback = Feedback.NONE

    def init(self, params, lam):
        return self.inner.init(params, lam), jnp.zeros((), jnp.int32)

    def step(self, params, state, p):
        s, j = state
        s, U = self.inner.step(params, s, jnp.where(j == 0, self.c * p, p))
        return (s, j + 1), U


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoint", help="a DeepONet-LSTM or DeepONet-LTI model directory")
    ap.add_argument("--c", type=float, nargs="+", default=[1.0, 0.75, 0.5])
    ap.add_argument("--split", choices=("table1", "train", "val", "test"), default="table1",
                    help="Table 1's three cases (default) or N trajectories of a data split")
    ap.add_argument("--workdir", default=None, help="the data set's workdir (with --split)")
    ap.add_argument("--n", type=int, default=96, help="trajectories of the split (default 96)")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def first_sample_rows(ld, cs) -> list[dict]:
    """Table 1 of the loaded controller `ld` with its first sample scaled by each c in `cs`."""
    cfg = ld.config
    sim = sim_config(cfg.data)
    lams, u0s = table1_cases(sim.x, cfg.eval.nus)
    ctrls = {f"c={c:g}": (FirstScaled(ld.controller, float(c)), ld.control_every(sim.dt_sample))
             for c in cs}
    m, _ = evaluate_cases(lams, u0s, cfg=sim, controllers=ctrls,
                          params={k: ld.params for k in ctrls}, chunk=len(cfg.eval.nus))
    return [{"c": c, "nu": nu, "l2T": float(m[name].l2T[i]), "E_u": float(m[name].E_u[i]),
             "E_U": float(m[name].E_U[i])}
            for c, name in zip(cs, ctrls, strict=True) for i, nu in enumerate(cfg.eval.nus)]


def split_rows(ld, cs, workdir, split: str, n: int) -> list[dict]:
    """E_U median / p90 and median norm u(T) over n trajectories of a data split, per c."""
    lams, u0s = split_cases(workdir, ld.config, split, n)
    sim = sim_config(ld.config.data)
    ctrls = {f"c={c:g}": (FirstScaled(ld.controller, float(c)), ld.control_every(sim.dt_sample))
             for c in cs}
    m, _ = evaluate_cases(lams, u0s, cfg=sim, controllers=ctrls,
                          params={k: ld.params for k in ctrls})
    return [{"c": c, "split": split, "n": n, **spread(m[name])}
            for c, name in zip(cs, ctrls, strict=True)]


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """One row per (c, nu), or per c with --split (see the module docstring); `out` or
    --json also writes them."""
    args = parse_args(argv)
    ld = load_neural_controller(args.checkpoint)
    if args.split == "table1":
        rows = first_sample_rows(ld, args.c)
    elif args.workdir is None:
        raise UserError("--split needs --workdir (the folder that holds the data set)")
    else:
        rows = split_rows(ld, args.c, args.workdir, args.split, args.n)
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main)
