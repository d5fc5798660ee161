# %% [markdown]
# # The output-feedback operator p -> U as a linear system: its poles per nu
#
# For a fixed lam, backstepping output feedback (observer + control law) is a linear
# time-invariant system from the measurement p to the input U, the compensator
#
#     uhat' = uhat_xx + lam uhat + g1 (p - uhat_x(0)),   uhat(1) = U = int k1 uhat,
#
# which is what a DeepONet-LSTM has to reproduce for each lam.  This script prints, per nu,
# the compensator's poles with the largest real part (on the same collocation as the
# simulator, `rdjax.train.observer_operator`, the operator the DAgger labels use) and the
# plant's largest eigenvalue (open-loop growth rate), one JSON line per nu:
#
#     python experiments/compensator_poles.py --nus 4.25 4.75 5.25 5.75 6.25 6.75 7.25 7.75
#
# `--check` also drives the compensator with a recorded backstepping run's p (the simulator's,
# u0 = sin(pi x), T = 2) and prints how far its output is from that run's U.

# %%
import argparse
import json

import jax.numpy as jnp
import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.numerics.compensator import apply_operator, observer_operator
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.grid import Chebyshev, lagrange_matrix
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_jit

ap = argparse.ArgumentParser()
ap.add_argument("--nus", type=float, nargs="+", default=[4.3, 6.5, 8.8])
ap.add_argument("--dt", type=float, default=1e-4,
                help="period of the exact discretisation the poles are read from (s)")
ap.add_argument("--n-poles", type=int, default=3)
ap.add_argument("--check", action="store_true",
                help="also compare the compensator's output on a recorded p with that run's U")
args = ap.parse_args()
if not (np.isfinite(args.dt) and args.dt > 0 and args.n_poles >= 1):
    raise SystemExit("error: --dt must be positive and --n-poles >= 1")
if not np.all(np.isfinite(args.nus)):
    raise SystemExit(f"error: --nus must be finite numbers, got {args.nus}")

# %%
cfg = SimConfig()
x = jnp.asarray(cfg.x)
ch = Chebyshev(cfg.n_cheb)
to = lagrange_matrix(cfg.nx, ch.x, cfg.interp_order)
n = cfg.n_cheb
for nu in args.nus:
    lam = chebyshev_lam(jnp.float64(nu), x)
    k1, g1 = gains(lam)
    Phi, G0, G1, row = observer_operator(lam, k1, g1, nx=cfg.nx, n_cheb=cfg.n_cheb, dt=args.dt)
    ev = np.log(np.linalg.eigvals(np.asarray(Phi)).astype(complex)) / args.dt
    ev = ev[np.argsort(-ev.real, kind="stable")][: args.n_poles]
    # the plant u_t = u_xx + lam u, u(0) = u(1) = 0 on the same nodes (open loop, U = 0)
    Ap = (ch.D @ ch.D)[1:n, 1:n] + np.diag((to @ np.asarray(lam))[1:-1])
    plant = float(np.max(np.linalg.eigvals(Ap).real))
    rec = {"nu": nu, "compensator_poles": [[round(float(e.real), 3), round(float(e.imag), 3)]
                                           for e in ev],
           "compensator_max_real": float(ev[0].real), "plant_growth_rate": plant}
    if args.check:
        tr = simulate_jit(lam, jnp.sin(jnp.pi * x), cfg=cfg, controller=BACKSTEPPING)
        op = observer_operator(lam, k1, g1, nx=cfg.nx, n_cheb=cfg.n_cheb, dt=cfg.dt_sample)
        U = np.asarray(apply_operator(op, tr.p))
        rec["U_rel_err_on_recorded_p"] = float(np.max(np.abs(U - np.asarray(tr.U)))
                                               / np.max(np.abs(np.asarray(tr.U))))
    print(json.dumps(rec))
