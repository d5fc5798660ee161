"""The closed-loop fine-tuning objective, run through the differentiable simulator.

    L = mean over cases of   w_imit I(E_U)                          (imitation, in closed loop)
                           + w_track int (U - sg(U_obs))^2 dt / int U_bs^2 dt
                                                                    (on-policy expert)
                           + w_tail * log10( int_{tail_from T}^T ||u||^2 dt
                                             / int_0^T ||u_bs||^2 dt + eps )
          (or, with tail_ref="bs", w_tail * log10( late energy / backstepping's own + 1 ))
                           + w_effort * int U^2 dt / int U_bs^2 dt  (control effort)
        + mean over training sequences of  w_sup I(E_tf)           (supervised, teacher-forced)

I(E) is E^2 (``imit="sq"``), E (``"abs"``) or log10 E^2 (``"log"``: the mean of logs is led
by the typical case, as a median is).  E_tf = ||U_nn[p] - U|| / ||U|| feeds the network a
recorded backstepping run's p.  U_obs = int k1 uhat is what backstepping would apply on the
network's own closed loop; sg is stop-gradient.  E_U is measured on the network's *own*
closed-loop trajectory, with the evaluation's quadrature (``rdjax.eval.metrics``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.config import FinetuneConfig
from rdjax.data.sequences import map_chunks
from rdjax.errors import UserError
from rdjax.eval.metrics import STABLE_TOL, rel_error_sq, trapezoid
from rdjax.models.controller import predict
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_with_gains


def _imit(e2, fc: FinetuneConfig):
    """I(E) of a squared relative error E^2 (module docstring)."""
    return {"sq": lambda e2: e2, "abs": lambda e2: jnp.sqrt(e2 + fc.tail_eps),
            "log": lambda e2: jnp.log10(e2 + fc.tail_eps)}[fc.imit](e2)


def _objective(U, l2, U_obs, U_bs, l2_bs, dt, fc: FinetuneConfig):
    n = l2.shape[-1]
    trap = lambda f: trapezoid(f, dt)  # the evaluation's quadrature (rdjax.eval.metrics)
    ref = trap(U_bs**2)
    E_U2 = rel_error_sq(U, U_bs, dt)
    track = trap((U - jax.lax.stop_gradient(U_obs)) ** 2) / ref
    i0 = min(int(fc.tail_from * (n - 1) + 0.5), n - 2)  # n // 2 at 1/2; two samples at least
    late = trap(l2[..., i0:] ** 2)
    if fc.tail_ref == "bs":  # the late energy against backstepping's own: saturates below it
        tail = late / trap(l2_bs[..., i0:] ** 2)
        tail_term = jnp.log10(tail + 1.0)
    else:
        tail = late / trap(l2_bs**2)
        tail_term = jnp.log10(tail + fc.tail_eps)
    effort = trap(U**2) / ref
    # tail_eps also keeps sqrt and log finite (and differentiable) at E_U = 0
    imit = _imit(E_U2, fc)
    total = (fc.w_imit * imit + fc.w_track * track + fc.w_tail * tail_term
             + fc.w_effort * effort)
    return total, {"E_U": jnp.sqrt(E_U2), "track": jnp.sqrt(track), "tail": tail,
                   "l2T": l2[..., -1]}


@dataclass(frozen=True)
class DetachedInput:
    """A controller that sees its measurement through stop_gradient: the closed loop runs as
    before, but gradients reach the weights only through the network's own recurrence."""

    inner: object

    @property
    def feedback(self):
        return self.inner.feedback

    def init(self, params, lam):
        return self.inner.init(params, lam)

    def step(self, params, state, p):
        return self.inner.step(params, state, jax.lax.stop_gradient(p))


def make_loss(controller, sim: SimConfig, every: int, fc: FinetuneConfig):
    ncfg = replace(sim, control_every=every)
    if fc.detach_plant:
        controller = DetachedInput(controller)

    def case(net, norm, lam, u0, ref):
        tr = simulate_with_gains(lam, ref.k1, ref.g1, u0, cfg=ncfg, controller=controller,
                                 params={"net": net, "norm": norm}, remat=True)
        return _objective(tr.U, tr.l2, tr.U_obs, ref.U, ref.l2, sim.dt_sample, fc)

    def loss(net, norm, lams, u0s, refs):
        tot, aux = jax.vmap(case, in_axes=(None, None, 0, 0, 0))(net, norm, lams, u0s, refs)
        return jnp.mean(tot), aux

    return loss


def make_supervised_loss(graphdef, fc: FinetuneConfig):
    """(net, norm, lam (B, nx), p (B, n), U (B, n)) -> (mean_b w_sup I(E_tf,b), E_tf (B,)):
    the network's sequence path (``rdjax.models.controller.predict``) on recorded p against
    the recorded U, physical units."""
    def loss(net, norm, lam, p, U):
        pred = predict(graphdef, net, norm, lam, p)
        e2 = jnp.sum((pred - U) ** 2, -1) / jnp.maximum(jnp.sum(U**2, -1), 1e-300)
        return fc.w_sup * jnp.mean(_imit(e2, fc)), jnp.sqrt(e2)

    return loss


class Reference(NamedTuple):
    k1: jax.Array
    g1: jax.Array
    U: jax.Array
    l2: jax.Array


def make_reference(sim: SimConfig):
    """Jitted (lams, u0s) -> Reference: gains and the backstepping U, ||u|| of each case.  Its
    own program, run before the loss: jaxlib 0.10.2 on the CPU can deadlock when one program
    runs two closed-loop scans side by side."""

    def one(lam, u0):
        k1, g1 = gains(lam, sim.kernel)
        ref = simulate_with_gains(lam, k1, g1, u0, cfg=sim, controller=BACKSTEPPING)
        return Reference(k1, g1, ref.U, ref.l2)

    return jax.jit(jax.vmap(one))


def make_validator(loaded, val_cases, *, sim: SimConfig, fc: FinetuneConfig, sup_val=None):
    """net -> (objective, aux): the fine-tuning objective on the first ``fc.n_val`` validation
    cases (lams, u0s), with the supervised term on ``sup_val`` = (lam, p, U) recorded sequences
    when fc.w_sup > 0 -- what picks the best fine-tuning checkpoint (and ``rdjax blend``'s
    weight).  aux: per-case E_U, track, tail, l2T (and E_tf)."""
    controller, norm = loaded.controller, loaded.params["norm"]
    val_fn = jax.jit(make_loss(controller, sim, loaded.control_every(sim.dt_sample), fc))
    lv, uv = (np.asarray(a)[: fc.n_val] for a in val_cases)

    ref_v = map_chunks(make_reference(sim), (lv, uv), 200)
    use_sup = fc.w_sup > 0
    if use_sup:
        if sup_val is None:
            raise UserError("w_sup > 0 needs the recorded validation sequences")
        val_sup = jax.jit(make_supervised_loss(controller.graphdef, fc))
        sv = [jnp.asarray(np.asarray(a)[: fc.n_val]) for a in sup_val]

    def validate(net):
        v, aux = val_fn(net, norm, jnp.asarray(lv), jnp.asarray(uv), ref_v)
        v = float(v)
        if use_sup:
            v_s, e_tf = val_sup(net, norm, *sv)
            v, aux = v + float(v_s), {**aux, "E_tf": e_tf}
        return v, aux

    return validate


def validation_summary(v, aux) -> dict:
    rec = {"val": v, "val_E_U_median": float(np.median(aux["E_U"])),
           "val_track_median": float(np.median(aux["track"])),
           "val_l2T_max": float(np.max(aux["l2T"]))}
    if "E_tf" in aux:
        rec["val_E_tf_median"] = float(np.median(aux["E_tf"]))
    return rec


def selection_score(rec: dict, select: str) -> float:
    """The score (lower is better) that picks the kept checkpoint from a validation record
    (validation_summary): its objective (``select="objective"``), its median E_U where every
    validation loop ends stabilised, norm u(T) <= STABLE_TOL, and +inf where one does not
    (``"median"``: the statistic the test split is judged on), or minus its step (``"last"``:
    the final validation, whatever its score)."""
    if select == "objective":
        return float(rec["val"])
    if select == "last":
        return -float(rec["step"])
    return float(rec["val_E_U_median"]) if rec["val_l2T_max"] <= STABLE_TOL else float("inf")
