# %% [markdown]
# # Where a network's closed-loop E_U comes from: its own error, and the loop's gain on it
#
# A neural controller's E_U (DESIGN.md §3) is measured in its own closed loop, so it mixes
# two things:
#
# - the network's error as a function approximator: `E_U teacher-forced`, the network fed
#   the p(t_j) of the backstepping run, its outputs compared with U_bs but never applied;
# - the closed loop's response to that error: an error v(t) added to the controller's output
#   moves the plant, the measurement and so every later U.  `gain` is ||dU|| / ||v|| for a
#   small constant v added to the exact law over a window (the linear closed loop's gain on
#   an additive controller error; it does not depend on the size of v).
#
# Usage (one row, printed as a JSON line, per nu and window, then per nu for the checkpoint;
# `--json PATH` also writes the list of rows):
#
#     python experiments/error_budget.py --period 5e-4 \
#         --checkpoint pretrained/paper-05ms-finetuned-sm2
#
# Without --checkpoint only the gains are given.  The period is the controller's (its
# checkpoint's when given), and the output grid equals it, as in `rdjax eval`.
#
# From Python, `main(argv, out=None)` returns the rows: gain rows with keys nu, period,
# window ([t0, t1]), gain; checkpoint rows with keys nu, period, checkpoint,
# E_U_teacher_forced, E_U_closed_loop.

# %%
import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, write_rows
from rdjax.errors import UserError
from rdjax.eval.cases import table1_cases
from rdjax.eval.metrics import rel_error as E_U_of
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_with_gains

_sim = jax.jit(simulate_with_gains, static_argnames=("cfg", "controller"))


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nus", type=float, nargs="+", default=[4.3, 6.5, 8.8])
    ap.add_argument("--period", type=float, default=None,
                    help="sample period in s (default 1 ms, or the checkpoint's)")
    ap.add_argument("--windows", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.5],
                    metavar="T0 T1",
                    help="pairs t0 t1 of the error windows (default 0 0.05 0.1 0.5)")
    ap.add_argument("--v", type=float, default=1e-3,
                    help="size of the added error (default 1e-3)")
    ap.add_argument("--checkpoint", help="a neural model directory: also its teacher-forced "
                    "and closed-loop E_U")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


@dataclasses.dataclass(frozen=True)
class AddedError:
    """The exact law (continuous observer) plus v over [t0, t1), held at the sample period."""

    t0: float
    t1: float
    v: float
    dt: float
    feedback: Feedback = Feedback.OBSERVER

    def init(self, params, lam):
        return jnp.zeros((), jnp.int32)

    def step(self, params, j, p):
        t = j * self.dt
        return j + 1, jnp.where((t >= self.t0) & (t < self.t1), self.v, 0.0).astype(p.dtype)


def rel_error(U, U_bs, dt):
    """||U - U_bs|| / ||U_bs|| on I_T with sample period dt, rdjax.eval.metrics.rel_error."""
    return float(E_U_of(jnp.asarray(U), U_bs, dt))


def teacher_forced(loaded, lam, p):
    """The network's outputs for lam when fed the measurements p (never applied to the plant)."""
    ctrl, params = loaded.controller, loaded.params
    step = lambda s, pj: ctrl.step(params, s, pj)  # noqa: E731
    return jax.lax.scan(step, ctrl.init(params, lam), p)[1]


def setup(args: argparse.Namespace):
    """Check the arguments: (the loaded checkpoint or None, SimConfig, windows); UserError."""
    try:
        if not all(np.isfinite(args.nus)):
            raise UserError(f"--nus must be finite numbers, got {args.nus}")
        if not (np.isfinite(args.v) and args.v != 0):
            raise UserError(f"--v must be a finite non-zero number, got {args.v}")
        loaded, period = None, args.period
        if args.checkpoint:
            from rdjax.models.controller import load_neural_controller

            loaded = load_neural_controller(args.checkpoint)
            if period is not None and abs(period - loaded.dt_sample) > 1e-12:
                raise UserError(f"--period {period:g} conflicts with the checkpoint's "
                                f"{loaded.dt_sample:g} s; leave it out")
            period = loaded.dt_sample
        cfg = SimConfig(dt_sample=1e-3 if period is None else period)
        pairs = list(zip(args.windows[::2], args.windows[1::2]))
        if len(args.windows) % 2 or any(not 0 <= a < b <= cfg.T for a, b in pairs):
            raise UserError(f"--windows takes pairs 0 <= t0 < t1 <= {cfg.T}, "
                            f"got {args.windows}")
        for a, b in pairs:
            if not np.any((cfg.t >= a) & (cfg.t < b)):
                raise UserError(f"window [{a:g}, {b:g}) holds no sample of the "
                                f"{cfg.dt_sample:g} s grid")
    except ValueError as e:
        raise UserError(str(e)) from None
    return loaded, cfg, pairs


def budget_rows(nus, *, cfg: SimConfig, windows, v: float, loaded=None,
                checkpoint: str | None = None) -> list[dict]:
    """Per nu: one gain row per window, then (with `loaded`) the checkpoint's row."""
    rows = []
    lams, u0s = table1_cases(cfg.x, np.asarray(nus))
    for nu, lam, u0 in zip(nus, lams, u0s):
        lam, u0 = jnp.asarray(lam), jnp.asarray(u0)
        k1, g1 = gains(lam, cfg.kernel)
        bs = _sim(lam, k1, g1, u0, cfg=cfg, controller=BACKSTEPPING)
        U_bs = np.asarray(bs.U)
        for t0, t1 in windows:
            tr = _sim(lam, k1, g1, u0, cfg=cfg, controller=AddedError(t0, t1, v, cfg.dt_sample))
            dU = np.asarray(tr.U) - U_bs
            n_on = int(np.sum((cfg.t >= t0) & (cfg.t < t1)))
            rows.append({"nu": nu, "period": cfg.dt_sample, "window": [t0, t1],
                         "gain": float(np.linalg.norm(dU) / (abs(v) * np.sqrt(n_on)))})
        if loaded is None:
            continue
        U_cl = _sim(lam, k1, g1, u0, cfg=cfg, controller=loaded.controller,
                    params=loaded.params).U
        rows.append({"nu": nu, "period": cfg.dt_sample, "checkpoint": checkpoint,
                     "E_U_teacher_forced": rel_error(teacher_forced(loaded, lam, bs.p), U_bs,
                                                     cfg.dt_sample),
                     "E_U_closed_loop": rel_error(U_cl, U_bs, cfg.dt_sample)})
    return rows


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """The rows described in the module docstring; `out` or --json also writes them."""
    args = parse_args(argv)
    loaded, cfg, windows = setup(args)
    rows = budget_rows(args.nus, cfg=cfg, windows=windows, v=args.v, loaded=loaded,
                       checkpoint=args.checkpoint)
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main)
