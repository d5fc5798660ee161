"""The one checkpoint format of rdjax's networks (orbax ``CheckpointManager``).

In ``<model_dir>/checkpoints/``::

    latest/<step>/{params, opt_state, meta}        every epoch; resume point
    best/<step>/{params, opt_state, meta}          whenever the validation score improves

``params`` and ``opt_state`` are StandardSave pytrees; ``meta`` is JSON with the format tag,
the model kind, loss, epoch, step, losses, the resolved config and the normaliser.  Beside
them: ``history.jsonl`` (one line per epoch) and ``config.json`` (``write_model_config``).
A checkpoint is checked against the config that reads it (``check_config``); a damaged one is
a one-line ``UserError``, never a traceback.
"""

from __future__ import annotations

import difflib
import json
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rdjax.config import Config, check_matches, from_dict, to_dict
from rdjax.errors import UserError
from rdjax.io import atomic_write_json, load_json
from rdjax.models.normaliser import Normaliser
from rdjax.models.registry import LossKind, ModelKind, abstract_split, loss_kind, model_kind

CHECKPOINT_FORMAT = "rdjax-checkpoint-1"


def write_model_config(model_dir, kind: ModelKind, loss: LossKind, cfg: Config) -> None:
    """A model directory's ``config.json`` (model kind, loss, resolved config), atomically."""
    atomic_write_json(Path(model_dir) / "config.json",
                      {"model": kind.value, "loss": loss.value, "config": to_dict(cfg)})


def model_name(kind: ModelKind, loss: LossKind) -> str:
    return f"{kind.value}-{loss.value}"


def model_dir(workdir, kind, loss) -> Path:
    return Path(workdir) / "models" / model_name(model_kind(kind), loss_kind(loss))


_MATCH_KEYS = {
    "model": None,  # every model field
    "train": ("stride", "norm_floor", "hold_mean", "lead", "cl_val_every"),
    "data": ("nx", "dt_sample", "T"),
}


def check_config(stored: dict, cfg: Config, *, what: str, resume: bool = True) -> None:
    """UserError naming the first field where a checkpoint's config differs from cfg.
    ``resume=False`` checks only what defines the trained function (not how the best
    checkpoint was selected), for stages that start a new model from it (rdjax.learn.dagger)."""
    cur = to_dict(cfg)
    defaults = to_dict(Config())
    for section, keys in _MATCH_KEYS.items():
        if not resume and keys is not None:
            keys = tuple(k for k in keys if k != "cl_val_every")
        if section not in stored:
            raise UserError(f"{what} has no {section!r} section in its stored config")
        # a field added after the checkpoint was written has its default's meaning there
        have = {**defaults[section], **stored[section]}
        if keys is None:
            keys = tuple(sorted(set(have) | set(cur[section])))
        check_matches(have, cur[section], what=what, keys=keys)


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


def checkpoint_manager(path: Path, *, create: bool):
    ocp = _ocp()
    opts = ocp.CheckpointManagerOptions(
        max_to_keep=1, create=create, enable_async_checkpointing=False
    )
    return ocp.CheckpointManager(path.absolute(), options=opts)


def _pure(state) -> dict:
    """Parameters (nnx.State) -> nested dict of host arrays with string keys."""

    def strkeys(d):
        return {str(k): strkeys(v) for k, v in d.items()} if isinstance(d, dict) else np.asarray(d)

    return strkeys(nnx.to_pure_dict(state))


def _leaves(tree) -> dict:
    """Any pytree (the optimiser state) -> {"000": leaf, ...} of host arrays."""
    return {f"{i:04d}": np.asarray(a) for i, a in enumerate(jax.tree.leaves(tree))}


def save_checkpoint(mngr, step: int, params, opt_state, meta: dict) -> None:
    ocp = _ocp()
    mngr.save(
        step,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(_pure(params)),
            opt_state=ocp.args.StandardSave(_leaves(opt_state)),
            meta=ocp.args.JsonSave(meta),
        ),
        force=True,
    )
    mngr.wait_until_finished()


def save_model(model_dir, step: int, params, meta: dict) -> Path:
    """One network's weights as both its best and its latest checkpoint, without optimiser
    state: what a stage that ends with one network writes (closed-loop fine-tuning, the
    kernel operator).  Returns the checkpoint root."""
    root = Path(model_dir) / "checkpoints"
    for which in ("best", "latest"):
        mngr = checkpoint_manager(root / which, create=True)
        save_checkpoint(mngr, step, params, np.zeros(1), meta)
        mngr.close()
    return root


class Restored(NamedTuple):
    params: nnx.State
    opt_state: Any  # None unless an optimiser template was given
    meta: dict
    step: int
    path: Path


def _pretrained_dir() -> Path:
    """The committed models: ``pretrained/`` of a source checkout, or ``rdjax/pretrained``
    inside an installed wheel (setup.py copies the indexed models there)."""
    here = Path(__file__).resolve().parents[1]
    for d in (here.parent / "pretrained", here / "pretrained"):
        if (d / "index.json").is_file():
            return d
    return here.parent / "pretrained"


PRETRAINED = _pretrained_dir()


def pretrained_index() -> list[dict]:
    """The committed models (pretrained/index.json), or [] where there is none."""
    path = PRETRAINED / "index.json"
    return load_json(path)["models"] if path.is_file() else []


def resolve_model(path_or_name) -> Path:
    """A model directory, or the name of a committed model in the index
    (``paper-05ms-lti-floor-finetuned`` for ``pretrained/paper-05ms-lti-floor-finetuned``)."""
    p = Path(path_or_name)
    if p.exists() or len(p.parts) != 1:
        return p
    names = {m["name"] for m in pretrained_index()}
    return PRETRAINED / p.name if p.name in names else p


def find_checkpoint_root(path) -> Path:
    """Accept a model directory (holding checkpoints/), its checkpoints/ folder, or the index
    name of a committed model."""
    p = resolve_model(path)
    if not p.exists():
        near = difflib.get_close_matches(str(path), [m["name"] for m in pretrained_index()], 3)
        raise UserError(f"checkpoint directory not found: {p}" + (
            f" (a committed model: {', '.join(near)}?)" if near and len(p.parts) == 1 else ""))
    if (p / "checkpoints").is_dir():
        return p / "checkpoints"
    if (p / "best").is_dir() or (p / "latest").is_dir():
        return p
    if p.name in ("best", "latest") and p.is_dir():
        return p.parent
    raise UserError(
        f"{p} holds no rdjax checkpoints (expected checkpoints/best or checkpoints/latest)"
        + _what_instead(p)
    )


def model_folder(path) -> Path:
    """The model directory (the one holding checkpoints/ and config.json) of any form
    ``find_checkpoint_root`` accepts: the directory, its checkpoints/ or best/ folder, or a
    committed model's index name."""
    return _folder_of(find_checkpoint_root(path))


def _folder_of(root: Path) -> Path:
    """The model directory of a checkpoint root (``find_checkpoint_root``'s answer)."""
    return root.parent if root.name == "checkpoints" else root


def read_meta(root: Path, which: str) -> tuple[dict, int] | None:
    """The JSON metadata of the newest checkpoint in root/which, or None where there is none."""
    d = root / which
    if not d.is_dir():
        return None
    ocp = _ocp()
    try:
        mngr = checkpoint_manager(d, create=False)
        step = mngr.latest_step()
        if step is None:
            return None
        r = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        meta = dict(r["meta"])
    except UserError:
        raise
    except Exception as e:  # orbax raises many types for a damaged directory
        raise UserError(f"checkpoint {d} is corrupt or unreadable: {_one_line(e)}") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        fmt = meta.get("format")
        raise UserError(f"checkpoint {d} is not an rdjax checkpoint (format {fmt!r})")
    return meta, int(step)


def stored_config(meta: dict) -> Config:
    """The resolved config of a checkpoint.  Fields added since it was written take the value
    that reproduces the model it holds (zero_preserving did not exist: the paper's LSTM;
    precise_zero did not exist: Q(h) - Q(0) as two evaluations subtracted)."""
    d = json.loads(json.dumps(meta["config"]))
    d.setdefault("model", {}).setdefault("zero_preserving", False)
    d["model"].setdefault("precise_zero", False)
    return from_dict(d)


def _what_instead(p: Path) -> str:
    """What a folder that holds no model is, where rdjax wrote it ("" if nothing known)."""
    meta = p / "meta.json"
    if meta.is_file() and '"rdjax.data"' in meta.read_text()[:4000]:
        return ": it is an rdjax data set (rdjax data), not a model"
    models = sorted(d.name for d in (p / "models").glob("*") if (d / "checkpoints").is_dir()) \
        if (p / "models").is_dir() else []
    if models or (p / "data").is_dir():
        where = ", ".join(f"{p / 'models' / m}" for m in models) or "none yet"
        return f": it is a run folder; its models: {where}"
    return ""


KERNEL_OPERATOR = "kernel-operator"  # the model record of the kernel operator's checkpoints


def restore_checkpoint(root: Path, which: str, *, opt_template=None, template=None) -> Restored:
    """Restore params (and the optimiser state if a template is given) of root/which.
    ``template``: the abstract parameters where they are not a network of the config tree
    (the kernel operator); by default they are built from the stored config and kind."""
    got = read_meta(root, which)
    if got is None:
        raise UserError(f"no checkpoint in {root / which}")
    meta, step = got
    if template is None and meta.get("model") == KERNEL_OPERATOR:
        raise UserError(f"{root.parent} is the kernel-operator baseline (learned kernels with "
                        f"the classical observer), not a neural controller: evaluate it with "
                        f"rdjax eval --checkpoint kernel-operator={root.parent}")
    if template is None:
        try:
            cfg = stored_config(meta)
            kind = model_kind(meta["model"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"checkpoint {root / which} has an invalid config record: "
                            f"{e}") from None
        template = abstract_split(cfg.model, kind).params
    sds = lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype)
    abstract_params = jax.tree.map(sds, _pure_abstract(template))
    ocp = _ocp()
    items = {"params": ocp.args.StandardRestore(abstract_params)}
    if opt_template is not None:
        abstract_opt = {
            f"{i:04d}": sds(a) for i, a in enumerate(jax.tree.leaves(opt_template))
        }
        items["opt_state"] = ocp.args.StandardRestore(abstract_opt)
    bad = f"checkpoint {root / which} does not match its model or is corrupt"
    try:
        mngr = checkpoint_manager(root / which, create=False)
        r = mngr.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:
        raise UserError(f"{bad}: {_one_line(e)}") from None
    params = _state_from_pure(template, r["params"], bad)
    if not all(bool(jnp.all(jnp.isfinite(a))) for a in jax.tree.leaves(params)):
        raise UserError(f"checkpoint {root / which} holds non-finite parameters")
    opt_state = None
    if opt_template is not None:
        leaves = [r["opt_state"][k] for k in sorted(r["opt_state"])]
        want = jax.tree.leaves(opt_template)
        if len(leaves) != len(want) or any(
            np.shape(a) != np.shape(b) for a, b in zip(leaves, want, strict=True)
        ):
            raise UserError(f"{bad}: optimiser state differs from the config's optimiser")
        opt_state = jax.tree.unflatten(
            jax.tree.structure(opt_template), [jnp.asarray(a) for a in leaves]
        )
    return Restored(params, opt_state, meta, step, root / which)


def _state_from_pure(template: nnx.State, pure: dict, bad: str) -> nnx.State:
    """Rebuild an nnx.State shaped like ``template`` from a string-keyed nested dict."""

    def walk(t, d, path):
        if isinstance(t, dict):
            if not isinstance(d, dict) or set(map(str, t)) != set(d):
                raise UserError(f"{bad}: parameter tree differs at {'/'.join(path) or 'root'}")
            return {k: walk(v, d[str(k)], path + [str(k)]) for k, v in t.items()}
        if np.shape(d) != tuple(t.shape):
            raise UserError(
                f"{bad}: parameter {'/'.join(path)} has shape {np.shape(d)}, expected {t.shape}"
            )
        return jnp.asarray(d, t.dtype)

    vals = walk(nnx.to_pure_dict(template), pure, [])
    state = jax.tree.map(lambda a: a, template)
    nnx.replace_by_pure_dict(state, vals)
    return state


def _pure_abstract(state) -> dict:
    """Like ``_pure`` for an abstract state (ShapeDtypeStruct leaves), keys as strings, in the
    same leaf order as ``jax.tree.leaves(state)``."""

    def strkeys(d):
        return {str(k): strkeys(v) for k, v in d.items()} if isinstance(d, dict) else d

    return strkeys(nnx.to_pure_dict(state))


def _one_line(e: BaseException) -> str:
    s = f"{type(e).__name__}: {e}"
    return s.splitlines()[0][:300]


def load_trained(path, *, which: str = "best"):
    """(cfg, kind, loss, graphdef, params, normaliser, meta) of a trained model directory."""
    root = find_checkpoint_root(path)
    r = restore_checkpoint(root, which)
    cfg = stored_config(r.meta)
    kind = model_kind(r.meta["model"])
    graphdef = abstract_split(cfg.model, kind).graphdef
    nrm = Normaliser.from_json(r.meta["normaliser"])
    return cfg, kind, loss_kind(r.meta["loss"]), graphdef, r.params, nrm, r.meta


def init_from(path, cfg, *, kind: str):
    """(params, normaliser) of the trained model at ``path`` for a new run of ``cfg``: the
    network config must be the same; the normaliser keeps the source's lam, p and U scales and
    takes the new config's controller period.  UserError if the two do not fit."""
    src_cfg, src_kind, _, _, params, nrm, _ = load_trained(path)
    if src_kind is not model_kind(kind):
        raise UserError(f"--init-from {path} holds a {src_kind.value} model, not {kind}")
    # the DeepONet-LTI's decay floor and first-sample weight act on the same parameters:
    # the new run starts from the source's weights under its own setting
    have, want = to_dict(src_cfg.model), to_dict(cfg.model)
    for k in ("lti_min_decay", "first_weight", "lstm_min_decay", "precise_zero"):
        have[k] = want[k]
    if have != want:
        diff = sorted(k for k, v in want.items() if have.get(k) != v)
        raise UserError(f"--init-from {path}: its network differs from the {cfg.name} "
                        f"config's in {', '.join(diff)}")
    if cfg.train.norm_floor < 1 or bool(jnp.any(nrm.log_w != 0)):
        raise UserError("--init-from needs the plain scalar normalisation (train.norm_floor "
                        "= 1) in both the source and the new config")
    dt = cfg.train.stride * cfg.data.dt_sample
    return params, nrm._replace(dt=jnp.asarray(dt, jnp.float64))


def model_role(path) -> str:
    """The role a model directory plays in an evaluation, read from its own files (never
    from its name): "kernel-operator"; "deeponet" (the memoryless ablation); "lti" or
    "lti-finetuned" (DeepONet-LTI); "finetuned" or "dagger" (DeepONet-LSTM after closed-loop
    fine-tuning or DAgger), else "mse" or "mod" by its training loss."""
    root = find_checkpoint_root(path)
    got = read_meta(root, "best") or read_meta(root, "latest")
    if got is None:
        raise UserError(f"no checkpoint in {root}")
    meta = got[0]
    kind = meta.get("model")
    if kind == "kernel-operator":
        return kind
    tuned = "finetune" in meta or "blend" in meta
    if kind == "deeponet":
        return "deeponet"
    if kind == "deeponet-lti":
        return "lti-finetuned" if tuned else "lti"
    if kind != "deeponet-lstm":
        raise UserError(f"{path}: unknown model kind {kind!r} in its checkpoint")
    model_dir = _folder_of(root)
    if tuned:
        return "finetuned"
    if any((model_dir / f).is_file() for f in ("dagger.json", "dagger_run.json")):
        return "dagger"
    return str(meta.get("loss", "mod"))
