"""`rdjax kernels` and `rdjax simulate`: the numerical core from the command line.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.cli.common import add_lam_args, finite_float, float_list, lam_from_args, u0_from_args
from rdjax.errors import UserError
from rdjax.io import atomic_save_npz
from rdjax.models.controller import load_neural_controller
from rdjax.numerics.grid import Grid
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BUILTIN_CONTROLLERS, SimConfig, simulate


def cmd_kernels(args) -> None:
    if args.nx < 5:
        raise UserError(f"--nx must be >= 5, got {args.nx}")
    lam = lam_from_args(args, args.nx)
    k1, g1 = jax.jit(gains)(lam)
    atomic_save_npz(
        args.out, x=Grid(args.nx).x, lam=lam, k1=np.asarray(k1), g1=np.asarray(g1)
    )
    print(f"wrote {args.out}: k1 = k(1, y) and g1 on {args.nx} points; k(1, 1) = "
          f"{float(k1[-1]):.6g}, max |g1| = {float(np.max(np.abs(g1))):.6g}")


def cmd_simulate(args) -> None:
    if args.T <= 0:
        raise UserError(f"--T must be positive, got {args.T}")
    if args.dt_sample is not None and args.dt_sample <= 0:
        raise UserError(f"--dt-sample must be positive, got {args.dt_sample}")
    params = None
    dt = args.dt_sample
    every = 1
    if args.controller in BUILTIN_CONTROLLERS:
        if args.checkpoint is not None:
            raise UserError(f"--checkpoint is for neural controllers, not {args.controller}")
        controller = BUILTIN_CONTROLLERS[args.controller]
        dt = 1e-3 if dt is None else dt
        nx, n_cheb = args.nx or 101, args.n_cheb
    else:
        if args.checkpoint is None:
            raise UserError(f"--controller {args.controller} needs --checkpoint DIR")
        loaded = load_neural_controller(args.checkpoint, kind=args.controller)
        controller, params = loaded.controller, loaded.params
        # the model's own period; --dt-sample only asks for a finer output grid
        dt = loaded.dt_sample if dt is None else dt
        every = loaded.control_every(dt)
        if args.nx is not None and args.nx != loaded.nx:
            raise UserError(f"--nx {args.nx}: the model in {args.checkpoint} reads lam on its "
                            f"own grid of {loaded.nx} points; leave --nx out")
        nx, n_cheb = loaded.nx, args.n_cheb
    try:
        cfg = SimConfig(nx=nx, n_cheb=n_cheb, T=args.T, dt_sample=dt, control_every=every,
                        plant=args.plant, n_fd=args.fd_nodes)
    except ValueError as e:
        raise UserError(str(e)) from None
    lam = lam_from_args(args, nx)
    u0 = u0_from_args(args, nx)
    run = jax.jit(simulate, static_argnames=("cfg", "controller", "save_fields"))
    tr = run(
        jnp.asarray(lam),
        jnp.asarray(u0),
        cfg=cfg,
        controller=controller,
        params=params,
        save_fields=args.save_fields,
    )
    out = dict(
        t=tr.t, U=tr.U, p=tr.p, l2=tr.l2, l2hat=tr.l2hat, l2err=tr.l2err, x=cfg.x, uT=tr.uT
    )
    if args.save_fields:
        out.update(u_xt=tr.u_xt, uhat_xt=tr.uhat_xt)
    out = {k: np.asarray(v) for k, v in out.items()}
    if not all(np.all(np.isfinite(v)) for v in out.values()):
        raise UserError("the simulation produced non-finite values (overflow); no file written")
    atomic_save_npz(args.out, **out)
    print(f"wrote {args.out}: {args.controller}, T = {args.T:g} s at {dt:g} s: norm u(T) = "
          f"{float(out['l2'][-1]):.3e}, max |U| = {float(np.max(np.abs(out['U']))):.4g}")


def register(sub) -> None:
    p = sub.add_parser(
        "kernels",
        help="backstepping gains k1 = k(1,.) and g1 = -g(.,0) for one lam",
        description="Write x, lam, k1 = k(1,y) and g1(x) = -g(x,0) on an equispaced grid.",
    )
    add_lam_args(p)
    p.add_argument("--nx", type=int, default=101, help="equispaced grid points (default 101)")
    p.add_argument("--out", required=True, metavar="FILE.npz", help="output file")
    p.set_defaults(func=cmd_kernels)

    p = sub.add_parser(
        "simulate",
        help="one closed-loop run of plant + observer + controller",
        description=(
            "Simulate u_t = u_xx + lam u, u(0)=0, u(1)=U(t), p = u_x(0) from u0 and write "
            "t, U, p, l2 = ||u||, l2hat = ||uhat||, l2err = ||uhat - u||, x and uT = u(x,T)."
        ),
    )
    add_lam_args(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--u0", metavar="FILE.npy", help="u0 at n >= 5 equispaced points, u0(0)=u0(1)=0")
    g.add_argument(
        "--u0-sine",
        type=float_list,
        metavar="a1,a2,...",
        help="u0 = sum_k a_k sin(k pi x)",
    )
    p.add_argument(
        "--controller",
        required=True,
        choices=[
            "open-loop", "state-feedback", "backstepping", "sampled-backstepping", "neural",
            "deeponet",
        ],
        help="open-loop (U=0), state-feedback (U = int k1 u), backstepping (observer-based "
        "output feedback), sampled-backstepping (the same law sampled every --dt-sample and "
        "held), neural (a recurrent model: DeepONet-LSTM or DeepONet-LTI) or deeponet "
        "(memoryless ablation; both need --checkpoint)",
    )
    p.add_argument("--checkpoint", metavar="DIR", help="trained model for neural / deeponet")
    p.add_argument("--T", type=finite_float, default=2.0, help="horizon in s (default 2)")
    p.add_argument(
        "--dt-sample",
        type=finite_float,
        default=None,
        help="sample period of the outputs (default 0.001, or a neural model's own control "
        "period, which must be a multiple of it: the model's input is held in between)",
    )
    p.add_argument("--nx", type=int, default=None,
                   help="output grid points (default 101; a neural model uses its own grid)")
    p.add_argument("--n-cheb", type=int, default=32, help="Chebyshev intervals of the solver")
    p.add_argument("--plant", choices=("chebyshev", "fd"), default="chebyshev",
                   help="the plant's discretisation: the solver's Chebyshev collocation "
                   "(default) or second-order finite differences on --fd-nodes uniform nodes")
    p.add_argument("--fd-nodes", type=int, default=201,
                   help="nodes of the fd plant (default 201)")
    p.add_argument(
        "--save-fields", action="store_true", help="also write u_xt and uhat_xt (time x space)"
    )
    p.add_argument("--out", required=True, metavar="FILE.npz", help="output file")
    p.set_defaults(func=cmd_simulate)

