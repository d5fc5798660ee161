"""Closed-loop validation of a network during training: E_U and norm u(T) on validation cases.

``make_closed_loop_eval`` runs the network in closed loop on ``ClosedLoopCases`` at the
evaluation's settings (the data grid, the controller held for ``stride`` samples) and returns
per-case E_U and norm u(T) (``rdjax.eval.metrics``); ``closed_loop_score`` turns them into the
score that selects the checkpoint a training run keeps.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rdjax.config import Config
from rdjax.data.sampling import sim_config
from rdjax.data.sequences import ClosedLoopCases
from rdjax.eval.metrics import rel_error
from rdjax.models.controller import NeuralController
from rdjax.models.normaliser import Normaliser
from rdjax.models.registry import ModelKind
from rdjax.numerics.simulate import simulate_with_gains


def make_closed_loop_eval(graphdef, cfg: Config, nrm: Normaliser, kind: ModelKind):
    """Jitted params -> (E_U (n,), ||u(T)|| (n,)) of the network in closed loop on the cases,
    on the data's output grid with the controller held for ``stride`` samples (as the
    evaluation stage measures it)."""
    d = cfg.data
    sim = sim_config(d, control_every=cfg.train.stride)
    ctrl = NeuralController(graphdef, kind)

    @jax.jit
    def run(params, cases: ClosedLoopCases):
        def one(lam, k1, g1, u0, U_ref):
            tr = simulate_with_gains(lam, k1, g1, u0, cfg=sim, controller=ctrl,
                                     params={"net": params, "norm": nrm})
            e = rel_error(tr.U, U_ref, d.dt_sample)  # the evaluation's E_U
            return jnp.where(jnp.isfinite(e), e, jnp.inf), tr.l2[-1]

        return jax.vmap(one)(*cases)

    return run
