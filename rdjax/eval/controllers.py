"""The controllers of an evaluation: trained models by role, the kernel operator, and the
reference laws (open loop, the exact law sampled and held, digital backstepping).
"""

from __future__ import annotations

from pathlib import Path

from rdjax.errors import UserError
from rdjax.models.checkpoint import model_role
from rdjax.models.controller import load_neural_controller
from rdjax.models.kernel_operator import DIRNAME, load_checked, predict_gains
from rdjax.numerics.digital import DigitalBackstepping
from rdjax.numerics.simulate import BACKSTEPPING, OPEN_LOOP, SAMPLED_BACKSTEPPING

ROLES = {  # each role takes only its kind of model, so that tables and figures label it right
    "mse": ("deeponet-lstm-mse", "deeponet-lstm"),
    "mod": ("deeponet-lstm-mod", "deeponet-lstm"),
    "deeponet": ("deeponet-mod", "deeponet"),
    "finetuned": ("deeponet-lstm-finetuned", "deeponet-lstm"),
    "dagger": ("deeponet-lstm-dagger", "deeponet-lstm"),
    "lti": ("deeponet-lti-mod", "deeponet-lti"),  # rdjax.models.networks.DeepONetLTI
    "lti-finetuned": ("deeponet-lti-finetuned", "deeponet-lti"),
}


def _role_of(spec: str) -> tuple[str, str]:
    """(role, path) of a --checkpoint [ROLE=]DIR."""
    if "=" in spec:
        role, path = spec.split("=", 1)
        if role not in (*ROLES, "kernel-operator"):
            raise UserError(
                f"--checkpoint {spec}: unknown role {role!r}; use mse, mod, deeponet, dagger, "
                f"finetuned, lti, lti-finetuned or kernel-operator"
            )
        return role, path
    return model_role(spec), spec  # read from the model's own files, never its name


def load_controllers(workdir: Path, specs: list[str] | None):
    """{role: (path, LoadedController)} of the neural models, and (path, kernel operator) or
    None.  Without specs, the default model directories under workdir/models that exist."""
    todo, kop = [], None
    if specs:
        seen = {}
        for spec in specs:
            role, path = _role_of(spec)
            if role in seen:
                raise UserError(f"--checkpoint {spec}: role {role} is already given to "
                                f"{seen[role]}; each role takes one model (write ROLE=DIR)")
            seen[role] = path
            if role == "kernel-operator":
                kop = path
            else:
                todo.append((role, path, ROLES[role][1]))
    else:
        for role, (dirname, kind) in ROLES.items():
            path = workdir / "models" / dirname
            if path.exists():
                todo.append((role, str(path), kind))
        if (workdir / "models" / DIRNAME).exists():
            kop = str(workdir / "models" / DIRNAME)
    found = {}
    if todo:
        for role, path, kind in todo:
            found[role] = (path, load_neural_controller(path, kind=kind))
    return found, kop


def check_fits(path, ld, cfg, sim) -> None:
    """A one-line error unless the loaded model ``ld`` (from ``path``) was trained under the
    config ``cfg`` (the model says which config it belongs to) on the simulator's grid."""
    if ld.config.name != cfg.name:
        raise UserError(f"model {path} was trained with config {ld.config.name} (a "
                        f"{ld.dt_sample * 1e3:g} ms controller), not {cfg.name}; evaluate "
                        f"it with --config {ld.config.name}")
    if ld.nx != sim.nx:
        raise UserError(f"model {path} (nx={ld.nx}) does not fit the {cfg.name} simulator "
                        f"(nx={sim.nx})")


def build_controllers(cfg, sim, workdir: Path, specs: list[str] | None, log):
    """({name: (controller, control_every[, gains_fn])}, {name: params}, {name: source path})
    of the trained models (see load_controllers), the kernel operator if there is one, the open
    loop and the exact law sampled and held at the learned controllers' period."""
    loaded, kop_path = load_controllers(workdir, specs)
    if not loaded:
        log("note: no trained models found; evaluating backstepping and open loop only")
    controllers, params, sources = {}, {}, {}
    for role, (path, ld) in loaded.items():
        check_fits(path, ld, cfg, sim)
        controllers[role] = (ld.controller, ld.control_every(sim.dt_sample))
        params[role] = ld.params
        sources[role] = path
    if kop_path is not None:
        kop = load_checked(kop_path, sim.nx)
        gains_fn = lambda pr, lam, op=kop: predict_gains(op.graphdef, pr[0], pr[1], lam, op.cfg)
        controllers["kernel-operator"] = (BACKSTEPPING, 1, gains_fn)
        params["kernel-operator"] = (kop.params, kop.nrm)
        sources["kernel-operator"] = kop_path
    controllers["open-loop"] = (OPEN_LOOP, 1)
    # the exact law sampled and held at the learned controllers' period: their E_U floor
    periods = sorted({c[1] for c in controllers.values()})
    controllers["sampled-backstepping"] = (SAMPLED_BACKSTEPPING, periods[-1])
    # ... and implemented digitally: the observer fed the same samples of p as the networks

    controllers["digital-backstepping"] = (
        DigitalBackstepping(dt=periods[-1] * sim.dt_sample, nx=sim.nx, n_cheb=sim.n_cheb,
                            kernel=sim.kernel), periods[-1])
    return controllers, params, sources
