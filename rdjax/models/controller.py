"""Trained networks as closed-loop controllers (the ``Controller`` protocol of
``rdjax.numerics.simulate``).

    ctrl, params = neural_controller(graphdef, params, normaliser)
    traj = simulate_with_gains(lam, k1, g1, u0, cfg=SimConfig(dt_sample=dt), controller=ctrl,
                               params=params)

``ctrl`` is a frozen, hashable dataclass (a static argument of ``jit``); ``params`` is a pure
pytree ``{"net": nnx.State, "norm": Normaliser}``, so ``jax.grad`` with respect to the network
weights through the whole closed-loop scan works like for any JAX function.

At each sample t_j the controller reads p_j, normalises it (float64, ``Normaliser.p``), steps
the network in float32 and returns U_j in physical units as float64, held by the simulator
over [t_j, t_{j+1}).  The memory (LSTM carry, or the DeepONet-LTI's filter states) starts from
zero and z_lam is computed once, in ``init``.
The memoryless DeepONet uses the same adapter (its state is the branch output).

The controller's sample period is the one it was trained at, ``stride * dt_sample`` of the
data (``LoadedController.dt_sample``); run the simulator with that period.

``predict`` runs the same network over whole sequences (the training path) in physical
units; ``load_neural_controller(path)`` reads a model directory written by any stage.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from rdjax.config import Config
from rdjax.errors import UserError
from rdjax.models.checkpoint import find_checkpoint_root, load_trained
from rdjax.models.normaliser import Normaliser
from rdjax.models.registry import (
    RECURRENT,
    LossKind,
    ModelKind,
)
from rdjax.numerics.propagator import Feedback


def predict(graphdef, params, nrm: Normaliser, lam_grid, p) -> jax.Array:
    """Sequence path in physical units: lam (..., nx) and p (..., T) at the controller
    period -> U (..., T) float64."""
    j = jnp.arange(p.shape[-1])
    model = nnx.merge(graphdef, params)
    Un = model(nrm.lam(lam_grid), nrm.p(p, j))
    return nrm.U_inv(Un, j)


class NeuralState(NamedTuple):
    net: Any  # the model's one-sample state (LSTM: gate constants and carry; LTI: residues,
    #           feedthrough, filter states and the next sample's weight)
    j: jax.Array  # sample index, t_j = j * dt


@dataclasses.dataclass(frozen=True)
class NeuralController:
    """DeepONet-LSTM, DeepONet-LTI (or memoryless DeepONet) output-feedback controller."""

    graphdef: nnx.GraphDef
    kind: ModelKind = ModelKind.DEEPONET_LSTM
    feedback: Feedback = Feedback.NONE

    def init(self, params, lam):
        nrm: Normaliser = params["norm"]
        model = nnx.merge(self.graphdef, params["net"])
        return NeuralState(model.init_state(nrm.lam(lam)), jnp.zeros((), jnp.int32))

    def step(self, params, state: NeuralState, p):
        nrm: Normaliser = params["norm"]
        model = nnx.merge(self.graphdef, params["net"])
        net, Un = model.step(state.net, nrm.p(p, state.j))
        U = nrm.U_inv(Un, state.j)
        return NeuralState(net, state.j + 1), U


def neural_controller(graphdef, params, nrm: Normaliser, kind: ModelKind = ModelKind.DEEPONET_LSTM):
    """(controller, params pytree) for a model given by nnx.split and its normaliser."""
    return NeuralController(graphdef, kind), {"net": params, "norm": nrm}


@dataclasses.dataclass(frozen=True)
class LoadedController:
    controller: NeuralController
    params: dict  # {"net": nnx.State, "norm": Normaliser}
    dt_sample: float  # the controller's sample period (stride * data dt_sample)
    nx: int  # grid of lam the controller expects
    config: Config  # resolved config it was trained with
    kind: ModelKind
    loss: LossKind
    stride: int  # dt_sample / data dt_sample
    epoch: int
    path: Path

    def control_every(self, dt: float) -> int:
        """Simulator samples per control period on an output grid of step ``dt``; UserError
        unless ``dt`` divides the period the controller was trained at."""
        every = self.dt_sample / dt if dt > 0 else 0.0
        if round(every) < 1 or abs(every - round(every)) > 1e-6:
            raise UserError(f"{self.path}: the controller samples every {self.dt_sample:g} s; "
                            f"an output step of {dt:g} s does not divide that period")
        return int(round(every))


_KINDS = {  # the --controller name -> the model kinds it accepts
    "neural": RECURRENT,
    "deeponet-lstm": frozenset({ModelKind.DEEPONET_LSTM}),
    "deeponet-lti": frozenset({ModelKind.DEEPONET_LTI}),
    "deeponet": frozenset({ModelKind.DEEPONET}),
}


def load_neural_controller(
    checkpoint_dir, kind: str | None = "neural", *, which: str = "best"
) -> LoadedController:
    """Load the best (or latest) checkpoint of a model directory (or its checkpoints/ folder).

    ``kind``: "neural" (a recurrent model: DeepONet-LSTM or DeepONet-LTI), "deeponet-lstm",
    "deeponet-lti", "deeponet" (memoryless ablation), or None for any.
    A corrupt checkpoint, or one holding the other kind of model, raises UserError."""
    if kind is not None and kind not in _KINDS:
        raise UserError(f"unknown neural controller {kind!r}; choose one of {sorted(_KINDS)}")
    if which not in ("best", "latest"):
        raise UserError(f"which must be 'best' or 'latest', got {which!r}")
    root = find_checkpoint_root(checkpoint_dir)
    if not (root / which).is_dir() and (root / "latest").is_dir():
        which = "latest"
    cfg, mkind, loss, graphdef, params, nrm, meta = load_trained(root, which=which)
    if kind is not None and mkind not in _KINDS[kind]:
        rec = mkind in RECURRENT
        want = "recurrent" if kind == "neural" else kind
        role = {ModelKind.DEEPONET_LSTM: "mod=DIR (or another DeepONet-LSTM role)",
                ModelKind.DEEPONET_LTI: "lti=DIR or lti-finetuned=DIR",
                ModelKind.DEEPONET: "deeponet=DIR"}[mkind]
        raise UserError(
            f"{checkpoint_dir} holds a {mkind.value} model, not a {want} one "
            f"(simulate it with --controller {'neural' if rec else 'deeponet'}; evaluate it "
            f"as {role})"
        )
    nx = int(meta.get("data", {}).get("nx", cfg.data.nx))
    ctrl, p = neural_controller(graphdef, params, nrm, mkind)
    return LoadedController(
        controller=ctrl,
        params=p,
        dt_sample=cfg.train.stride * cfg.data.dt_sample,
        nx=nx,
        config=cfg,
        kind=mkind,
        loss=loss,
        stride=cfg.train.stride,
        epoch=int(meta["epoch"]),
        path=root / which,
    )
