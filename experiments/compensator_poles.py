# %% [markdown]
# # The output-feedback operator p -> U as a linear system: its poles per nu
#
# For a fixed lam, backstepping output feedback (observer + control law) is a linear
# time-invariant system from the measurement p to the input U, the compensator
#
#     uhat' = uhat_xx + lam uhat + g1 (p - uhat_x(0)),   uhat(1) = U = int k1 uhat,
#
# which is what a DeepONet-LSTM has to reproduce for each lam.  This script gives, per nu,
# the compensator's poles with the largest real part (on the same collocation as the
# simulator, `rdjax.train.observer_operator`, the operator the DAgger labels use) and the
# plant's largest eigenvalue (open-loop growth rate), one row per nu (printed as one JSON
# line each; `--json PATH` also writes the list of rows):
#
#     python experiments/compensator_poles.py --nus 4.25 4.75 5.25 5.75 6.25 6.75 7.25 7.75
#
# `--check` also drives the compensator with a recorded backstepping run's p (the simulator's,
# u0 = sin(pi x), T = 2) and adds how far its output is from that run's U.
#
# From Python, `main(argv, out=None)` returns the rows: keys nu, compensator_poles (a list of
# [real, imag], rounded to 1e-3), compensator_max_real, plant_growth_rate, and with --check
# U_rel_err_on_recorded_p.

# %%
import argparse

import jax.numpy as jnp
import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment, write_rows
from rdjax.errors import UserError
from rdjax.numerics.compensator import apply_operator, observer_operator
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.grid import Chebyshev, lagrange_matrix
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_jit


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--nus", type=float, nargs="+", default=[4.3, 6.5, 8.8])
    ap.add_argument("--dt", type=float, default=1e-4,
                    help="period of the exact discretisation the poles are read from (s)")
    ap.add_argument("--n-poles", type=int, default=3)
    ap.add_argument("--check", action="store_true",
                    help="also compare the compensator's output on a recorded p with that run's U")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows here")
    return ap.parse_args(argv)


def poles_row(nu: float, *, cfg: SimConfig, dt: float, n_poles: int, check: bool) -> dict:
    """The compensator's slowest poles and the plant's growth rate at one nu."""
    x = jnp.asarray(cfg.x)
    ch = Chebyshev(cfg.n_cheb)
    to = lagrange_matrix(cfg.nx, ch.x, cfg.interp_order)
    n = cfg.n_cheb
    lam = chebyshev_lam(jnp.float64(nu), x)
    k1, g1 = gains(lam)
    Phi, G0, G1, row = observer_operator(lam, k1, g1, nx=cfg.nx, n_cheb=cfg.n_cheb, dt=dt)
    ev = np.log(np.linalg.eigvals(np.asarray(Phi)).astype(complex)) / dt
    ev = ev[np.argsort(-ev.real, kind="stable")][:n_poles]
    # the plant u_t = u_xx + lam u, u(0) = u(1) = 0 on the same nodes (open loop, U = 0)
    Ap = (ch.D @ ch.D)[1:n, 1:n] + np.diag((to @ np.asarray(lam))[1:-1])
    plant = float(np.max(np.linalg.eigvals(Ap).real))
    rec = {"nu": nu, "compensator_poles": [[round(float(e.real), 3), round(float(e.imag), 3)]
                                           for e in ev],
           "compensator_max_real": float(ev[0].real), "plant_growth_rate": plant}
    if check:
        tr = simulate_jit(lam, jnp.sin(jnp.pi * x), cfg=cfg, controller=BACKSTEPPING)
        op = observer_operator(lam, k1, g1, nx=cfg.nx, n_cheb=cfg.n_cheb, dt=cfg.dt_sample)
        U = np.asarray(apply_operator(op, tr.p))
        rec["U_rel_err_on_recorded_p"] = float(np.max(np.abs(U - np.asarray(tr.U)))
                                               / np.max(np.abs(np.asarray(tr.U))))
    return rec


def main(argv: list[str] | None = None, *, out: str | None = None) -> list[dict]:
    """One row per nu (see the module docstring); `out` or --json also writes them."""
    args = parse_args(argv)
    if not (np.isfinite(args.dt) and args.dt > 0 and args.n_poles >= 1):
        raise UserError("--dt must be positive and --n-poles >= 1")
    if not np.all(np.isfinite(args.nus)):
        raise UserError(f"--nus must be finite numbers, got {args.nus}")
    cfg = SimConfig()
    rows = [poles_row(nu, cfg=cfg, dt=args.dt, n_poles=args.n_poles, check=args.check)
            for nu in args.nus]
    return write_rows(rows, out if out is not None else args.json)


# %%
if __name__ == "__main__":
    run_experiment(main)
