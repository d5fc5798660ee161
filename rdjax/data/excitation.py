"""Excitation data: backstepping closed loops plus a random boundary disturbance.

The data set holds only backstepping closed loops: for each lam the measurement histories p
span the few directions excited by smooth initial conditions.  In closed loop the network's
own errors push p off that set, and how it reacts there decides stability.  The output-
feedback operator T[lam, p] (``rdjax.numerics.compensator``) is defined for *any* history p, so
the train stage can label extra inputs exactly: closed loops under backstepping plus a random
boundary disturbance d(t), whose p are the kind of deviations a slightly wrong controller
causes, each labelled with T[lam, p] (``train.excite_per_lam``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.config import Config
from rdjax.data.sampling import initial_condition, sim_config, u0_coeffs
from rdjax.data.sequences import Sequences, map_chunks
from rdjax.numerics.compensator import apply_operator, observer_operator
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import simulate_with_gains


@dataclasses.dataclass(frozen=True)
class _Disturbed:
    """Backstepping output feedback plus a held disturbance d_j (params: (n_ctrl,) array)."""

    feedback: Any = None

    def __post_init__(self):
        object.__setattr__(self, "feedback", Feedback.OBSERVER)

    def init(self, params, lam):
        return jnp.zeros((), jnp.int32)

    def step(self, params, j, p):
        return j + 1, params[jnp.minimum(j, params.shape[0] - 1)]


def excitation_sequences(cfg: Config, lams, *, key: jax.Array, per_lam: int) -> Sequences:
    """``per_lam`` disturbed backstepping closed loops for each lam (rows of ``lams``), labelled
    with the exact operator T[lam, p]; at the data's sample period (not yet subsampled).

    d(t) = s e^{-r t} sum_{m<=10} a_m sin(m pi t / T + phi_m), a_m ~ N(0,1)/m, held over each
    control period; s ~ logU(excite_sigma) (units of U), r ~ U[0, excite_decay_max]."""
    d, t = cfg.data, cfg.train
    lams = np.unique(np.asarray(lams, np.float64), axis=0)
    L = lams.shape[0]
    k_dir, k_norm, k_rest = jax.random.split(key, 3)
    x = sim_config(d).x
    u0 = initial_condition(np.asarray(u0_coeffs(d, k_dir, k_norm, (L, per_lam))), x)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_rest)).ravel().tolist())
    dtc = t.stride * d.dt_sample
    tc = np.arange(int(round(d.T / dtc)) + 1) * dtc
    M = 10
    a = rng.normal(size=(L, per_lam, M)) / np.arange(1, M + 1)
    phase = rng.uniform(0, 2 * np.pi, (L, per_lam, M))
    lo, hi = t.excite_sigma
    sig = np.exp(rng.uniform(np.log(lo), np.log(hi), (L, per_lam)))
    rate = rng.uniform(0.0, t.excite_decay_max, (L, per_lam))
    arg = np.pi * np.arange(1, M + 1)[:, None] * tc[None, :] / d.T  # (M, n_c)
    dist = np.einsum("lim,limt->lit", a, np.sin(arg[None, None] + phase[..., None]))
    dist *= sig[..., None] * np.exp(-rate[..., None] * tc)
    sim = sim_config(d, control_every=t.stride)

    def one_lam(lam, u0s, ds):
        k1, g1 = gains(lam)
        run = lambda u, dd: simulate_with_gains(lam, k1, g1, u, cfg=sim, controller=_Disturbed(),
                                                params=dd)
        tr = jax.vmap(run)(u0s, ds)
        op = observer_operator(lam, k1, g1, nx=d.nx, n_cheb=d.n_cheb, dt=d.dt_sample)
        return tr.p, jax.vmap(lambda p: apply_operator(op, p))(tr.p)

    fn = jax.jit(jax.vmap(one_lam))
    P, U = map_chunks(fn, (lams, u0, dist), 16)
    P = P.reshape(L * per_lam, -1)
    U = U.reshape(L * per_lam, -1)
    lam_rep = np.repeat(lams[:, None], per_lam, 1).reshape(L * per_lam, -1)
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(U), axis=1)
    return Sequences(lam_rep[ok], P[ok], U[ok])
