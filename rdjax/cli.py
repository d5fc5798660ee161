"""Command-line interface: ``rdjax <command> ...`` (also ``python -m rdjax``).

Every command validates its input first; a problem is reported as one line on stderr with
exit code 2 and no output file.  Output files are written atomically.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from pathlib import Path

import numpy as np

from rdjax.errors import UserError

# Stage modules each expose ``register(subparsers)``; they add their own commands.
_STAGE_MODULES = ("rdjax.cli_data", "rdjax.cli_train", "rdjax.cli_eval", "rdjax.cli_finetune",
                  "rdjax.cli_kernel_op", "rdjax.cli_robust", "rdjax.cli_dagger")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's default prints the usage too)
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def _finite_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {s!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {s!r}")
    return v


def _float_list(s: str) -> list[float]:
    try:
        vals = [float(t) for t in s.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {s!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"expected finite comma-separated numbers, got {s!r}")
    return vals


def read_profile(path: str, what: str, nx: int) -> np.ndarray:
    """A .npy of values at n >= 5 equispaced points on [0,1] (ends included), on the nx grid."""
    from rdjax.grid import lagrange_matrix
    from rdjax.io import load_npy

    a = load_npy(path)
    if a.dtype.kind not in "fiu":
        raise UserError(f"{what} file {path} holds {a.dtype} values, expected real numbers")
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] < 5:
        raise UserError(
            f"{what} file {path} must hold a 1-D array of >= 5 values on an equispaced grid "
            f"of [0,1], got shape {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise UserError(f"{what} file {path} contains NaN or inf")
    if a.shape[0] == nx:
        return a
    xq = np.linspace(0.0, 1.0, nx)
    return lagrange_matrix(a.shape[0], xq, min(7, a.shape[0] - 1)) @ a


def _lam_from_args(args, nx: int) -> np.ndarray:
    from rdjax.lam import chebyshev_lam

    if args.lam is not None:
        return read_profile(args.lam, "lam", nx)
    return np.asarray(chebyshev_lam(args.nu, np.linspace(0.0, 1.0, nx)))


def _u0_from_args(args, nx: int) -> np.ndarray:
    from rdjax.lam import sine_series

    x = np.linspace(0.0, 1.0, nx)
    if args.u0 is not None:
        u0 = read_profile(args.u0, "u0", nx)
        scale = max(1.0, float(np.max(np.abs(u0))))
        if abs(u0[0]) > 1e-6 * scale or abs(u0[-1]) > 1e-6 * scale:
            raise UserError(
                f"u0 must vanish at both ends (u(0)=0 and u(1)=U(0)=0); "
                f"got u0(0)={u0[0]:.3g}, u0(1)={u0[-1]:.3g}"
            )
        u0 = u0.copy()
        u0[0] = u0[-1] = 0.0
        return u0
    return np.asarray(sine_series(np.asarray(args.u0_sine), x))


def _add_lam_args(p):
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument(
        "--nu", type=_finite_float, help="lam(x) = 50 cos(nu arccos x) (paper: nu in [4, 9])"
    )
    g.add_argument(
        "--lam",
        metavar="FILE.npy",
        help="lam at n >= 5 equispaced points of [0,1], ends included (interpolated to --nx)",
    )


def cmd_kernels(args) -> None:
    import jax

    from rdjax.io import atomic_save_npz
    from rdjax.kernels import gains

    if args.nx < 5:
        raise UserError(f"--nx must be >= 5, got {args.nx}")
    lam = _lam_from_args(args, args.nx)
    k1, g1 = jax.jit(gains)(lam)
    atomic_save_npz(
        args.out, x=np.linspace(0, 1, args.nx), lam=lam, k1=np.asarray(k1), g1=np.asarray(g1)
    )


def cmd_simulate(args) -> None:
    import jax
    import jax.numpy as jnp

    from rdjax.io import atomic_save_npz
    from rdjax.simulate import BUILTIN_CONTROLLERS, SimConfig, simulate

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
        nx, n_cheb = args.nx, args.n_cheb
    else:
        if args.checkpoint is None:
            raise UserError(f"--controller {args.controller} needs --checkpoint DIR")
        from rdjax.neural import load_neural_controller

        loaded = load_neural_controller(args.checkpoint, kind=args.controller)
        controller, params = loaded.controller, loaded.params
        dt = 1e-3 if dt is None else dt
        every = loaded.control_every(dt)
        nx, n_cheb = loaded.nx, args.n_cheb
    try:
        cfg = SimConfig(nx=nx, n_cheb=n_cheb, T=args.T, dt_sample=dt, control_every=every)
    except ValueError as e:
        raise UserError(str(e)) from None
    lam = _lam_from_args(args, nx)
    u0 = _u0_from_args(args, nx)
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


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="rdjax", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser(
        "kernels",
        help="backstepping gains k1 = k(1,.) and g1 = -g(.,0) for one lam",
        description="Write x, lam, k1 = k(1,y) and g1(x) = -g(x,0) on an equispaced grid.",
    )
    _add_lam_args(p)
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
    _add_lam_args(p)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--u0", metavar="FILE.npy", help="u0 at n >= 5 equispaced points, u0(0)=u0(1)=0")
    g.add_argument(
        "--u0-sine",
        type=_float_list,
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
    p.add_argument("--T", type=_finite_float, default=2.0, help="horizon in s (default 2)")
    p.add_argument(
        "--dt-sample",
        type=_finite_float,
        default=None,
        help="sample period of the outputs (default 0.001); a neural controller keeps its "
        "checkpoint's control period, which must be a multiple of it (zero-order hold)",
    )
    p.add_argument("--nx", type=int, default=101, help="output grid points (default 101)")
    p.add_argument("--n-cheb", type=int, default=32, help="Chebyshev intervals of the solver")
    p.add_argument(
        "--save-fields", action="store_true", help="also write u_xt and uhat_xt (time x space)"
    )
    p.add_argument("--out", required=True, metavar="FILE.npz", help="output file")
    p.set_defaults(func=cmd_simulate)

    for mod in _STAGE_MODULES:
        importlib.import_module(mod).register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    out = getattr(args, "out", None)
    try:
        if args.command in ("kernels", "simulate") and out is not None and Path(out).is_dir():
            raise UserError(f"--out {out} is a directory")
        args.func(args)
    except UserError as e:
        sys.stderr.write(f"rdjax {args.command}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("rdjax: interrupted\n")
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
