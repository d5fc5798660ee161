"""What a model is: its kind (``ModelKind``: DeepONet-LSTM, memoryless DeepONet, DeepONet-LTI)
and training loss (``LossKind``), the class of each kind, initialisation (``build_model``,
``init_params`` compiled once per (config, kind)), the abstract parameter tree a checkpoint is
restored into, and parameter counts.
"""

from __future__ import annotations

import enum
import functools
import math
from typing import NamedTuple

import jax
import numpy as np
from flax import nnx

from rdjax.config import ModelConfig
from rdjax.errors import UserError
from rdjax.models.networks import DeepONet, DeepONetLSTM, DeepONetLTI


class LossKind(enum.Enum):
    MSE = "mse"
    MOD = "mod"


def _parse(cls, name, what: str):
    """``cls(name)`` for an enum member's value (members pass through); UserError naming the
    choices otherwise."""
    if isinstance(name, cls):
        return name
    try:
        return cls(name)
    except ValueError:
        raise UserError(f"unknown {what} {name!r}; choose one of "
                        f"{[k.value for k in cls]}") from None


def loss_kind(name: str | LossKind) -> LossKind:
    return _parse(LossKind, name, "loss")


class ModelKind(enum.Enum):
    DEEPONET_LSTM = "deeponet-lstm"
    DEEPONET = "deeponet"
    DEEPONET_LTI = "deeponet-lti"


RECURRENT = frozenset({ModelKind.DEEPONET_LSTM, ModelKind.DEEPONET_LTI})


def model_kind(name: str | ModelKind) -> ModelKind:
    return _parse(ModelKind, name, "model")


_CLASSES = {ModelKind.DEEPONET_LSTM: DeepONetLSTM, ModelKind.DEEPONET: DeepONet,
            ModelKind.DEEPONET_LTI: DeepONetLTI}


def _model_class(cfg: ModelConfig, kind: ModelKind):
    if cfg.homogeneous and kind is not ModelKind.DEEPONET_LSTM:
        raise UserError(f"model.homogeneous applies to a deeponet-lstm model, not {kind.value}")
    return _CLASSES[kind]


def build_model(cfg: ModelConfig, kind: ModelKind | str, *, key: jax.Array) -> nnx.Module:
    """A freshly initialised model (float32 parameters) from an explicit PRNG key."""
    kind = model_kind(kind)
    return _model_class(cfg, kind)(cfg, rngs=nnx.Rngs(params=key))


@functools.lru_cache(maxsize=32)
def _jitted_init(cfg: ModelConfig, kind: ModelKind):
    cls = _model_class(cfg, kind)
    return jax.jit(lambda key: nnx.split(cls(cfg, rngs=nnx.Rngs(params=key)), nnx.Param)[1])


def init_params(cfg: ModelConfig, kind: ModelKind | str, *, key: jax.Array) -> Split:
    """(graphdef, freshly initialised parameters) like ``split(build_model(...))``, with the
    initialisation compiled once per (cfg, kind) instead of run op by op (much faster)."""
    kind = model_kind(kind)
    return Split(abstract_split(cfg, kind).graphdef, _jitted_init(cfg, kind)(key))


class Split(NamedTuple):
    graphdef: nnx.GraphDef  # static, hashable
    params: nnx.State  # every array of the model: the trainable parameters (nnx.Param)


def split(model: nnx.Module) -> Split:
    g, params = nnx.split(model, nnx.Param)
    return Split(g, params)


@functools.lru_cache(maxsize=32)
def abstract_split(cfg: ModelConfig, kind: ModelKind) -> Split:
    """Graph definition and abstract state for (cfg, kind), built without computing."""
    model = nnx.eval_shape(lambda: build_model(cfg, kind, key=jax.random.key(0)))
    return split(model)


def merge(graphdef: nnx.GraphDef, params) -> nnx.Module:
    return nnx.merge(graphdef, params)


def param_counts(model_or_cfg, kind: ModelKind | str | None = None) -> dict:
    """{"total": N, "parts": {top-level submodule: count}} of the trainable parameters."""
    if isinstance(model_or_cfg, ModelConfig):
        params = abstract_split(model_or_cfg, model_kind(kind)).params
    else:
        params = nnx.state(model_or_cfg, nnx.Param)
    parts: dict[str, int] = {}
    for path, leaf in nnx.to_flat_state(params):
        n = int(np.prod(leaf.value.shape)) if hasattr(leaf, "value") else int(np.prod(leaf.shape))
        name = ".".join(str(k) for k in path[:2]) if path[0] == "encoder" else str(path[0])
        parts[name] = parts.get(name, 0) + n
    return {"total": sum(parts.values()), "parts": parts}


def min_decay_of_rate(rate: float, dt: float, flag: str = "--lti-min-rate") -> float:
    """--lti-min-rate (or --lstm-min-rate) RATE (s^-1) as a decay per sample of period dt."""
    if not (math.isfinite(rate) and 0.0 < rate * dt < 1.0):
        raise UserError(f"{flag} must be a positive rate below {1 / dt:g} s^-1 "
                        f"(one e-fold per sample), got {rate}")
    return rate * dt
