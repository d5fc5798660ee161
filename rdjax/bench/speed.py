"""Speed of the two routes from a new lam to a working controller, and of one control step
(issue 6): ``python -m rdjax.bench speed``.

    neural      : DeepONet branch + embedding + LSTM gate constants (``init_state``), paper size
    kernel-op   : the kernel-operator DeepONet lam -> (k1, g1) (default size, random weights)
    numerical   : our batched kernel solve (``rdjax.numerics.kernels.gains``, <= 4e-8 accurate), and
                  the same plus the exact observer propagator (expm) the simulator builds

Per control step: one LSTM step plus the output net (float32) against one observer update
of the exact discretisation (float64): uhat <- Phi uhat + Gamma U, with U = K uhat and the
injection of p, on the 31 interior Chebyshev nodes.  Both are timed inside a jitted scan of
2000 steps (the per-step compute) and as one jitted call from Python (dispatch included).
Weights are random: the cost does not depend on them.  Compile time is excluded."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rdjax.bench.core import _rec, _time
from rdjax.config import KernelOperatorConfig, get_config
from rdjax.models.kernel_operator import KernelDeepONet
from rdjax.models.layers import sensor_matrix
from rdjax.models.registry import ModelKind, build_model
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback, build_propagator
from rdjax.numerics.simulate import SimConfig

F32 = jnp.float32


def _compiled(fn, *args):
    jax.block_until_ready(fn(*args))
    return fn


def run():
    x = np.linspace(0.0, 1.0, 101)
    nus = jax.random.uniform(jax.random.key(1), (1000,), minval=4.0, maxval=9.0)
    lams = chebyshev_lam(nus, x)
    mc = get_config("paper").model
    S = jnp.asarray(sensor_matrix(101, mc.n_sensors), F32)
    from flax import nnx

    model = build_model(mc, ModelKind.DEEPONET_LSTM, key=jax.random.key(0))
    gd, params = nnx.split(model, nnx.Param)

    def neural_init(params, lam):
        m = nnx.merge(gd, params)
        return m.init_state((lam.astype(F32) @ S.T) / 50.0)

    n1 = _compiled(jax.jit(neural_init), params, lams[0])
    nb = _compiled(jax.jit(jax.vmap(neural_init, in_axes=(None, 0))), params, lams)
    t_n1 = _time(lambda l: n1(params, l), lams[0], repeats=20)
    t_nb = _time(lambda l: nb(params, l), lams, repeats=5)
    yield _rec("new_lam_neural_single_seconds", t_n1, "s",
               note="branch+embedding+gates, paper size")
    yield _rec("new_lam_neural_batch1000_seconds", t_nb, "s")

    kc = KernelOperatorConfig()
    kop = KernelDeepONet(kc, rngs=nnx.Rngs(params=0))
    kgd, kparams = nnx.split(kop, nnx.Param)
    kfn = lambda p, lam: nnx.merge(kgd, p)(lam.astype(F32) / 50.0)
    k1 = _compiled(jax.jit(kfn), kparams, lams[0])
    kb = _compiled(jax.jit(jax.vmap(kfn, in_axes=(None, 0))), kparams, lams)
    yield _rec("new_lam_kernel_operator_single_seconds",
               _time(lambda l: k1(kparams, l), lams[0], repeats=20), "s")
    yield _rec("new_lam_kernel_operator_batch1000_seconds",
               _time(lambda l: kb(kparams, l), lams, repeats=5), "s")

    sim = SimConfig()
    g1 = _compiled(jax.jit(lambda lam: gains(lam, sim.kernel)), lams[0])
    gb = _compiled(jax.jit(jax.vmap(lambda lam: gains(lam, sim.kernel))), lams)
    t_g1 = _time(g1, lams[0], repeats=10)
    t_gb = _time(gb, lams, repeats=3)
    yield _rec("new_lam_kernel_solve_single_seconds", t_g1, "s", note="k1 and g1, <= 4e-8 error")
    yield _rec("new_lam_kernel_solve_batch1000_seconds", t_gb, "s")

    def full(lam):
        k, g = gains(lam, sim.kernel)
        return build_propagator(lam, k, g, cfg=sim, feedback=Feedback.OBSERVER).Phi

    f1 = _compiled(jax.jit(full), lams[0])
    fb = _compiled(jax.jit(jax.vmap(full)), lams[:100])
    yield _rec("new_lam_kernels_and_propagator_single_seconds", _time(f1, lams[0], repeats=10),
               "s")
    yield _rec("new_lam_kernels_and_propagator_batch1000_seconds",
               10.0 * _time(fb, lams[:100], repeats=3), "s", note="10 x a batch of 100")
    yield _rec("new_lam_speedup_neural_vs_kernel_solve_single", t_g1 / t_n1, "x",
               note="published claim ~1e3x was against a Python-loop solver")
    yield _rec("new_lam_speedup_neural_vs_kernel_solve_batch1000", t_gb / t_nb, "x")

    # --- one control step
    n_steps = 2000
    state0 = n1(params, lams[0])
    p_seq = jnp.asarray(np.sin(np.linspace(0, 20, n_steps)), F32)

    def step_seconds(graphdef, params, state, ps):
        """Seconds per control step of a model's one-sample path inside a jitted scan."""

        def run(params, state, ps):
            m = nnx.merge(graphdef, params)
            return jax.lax.scan(lambda s, p: m.step(s, p), state, ps)[1]

        f = _compiled(jax.jit(run), params, state, ps)
        return _time(lambda q: f(params, state, q), ps, repeats=5) / ps.shape[0]

    t_lstm = step_seconds(gd, params, state0, p_seq)
    yield _rec("control_step_lstm_in_scan_us", 1e6 * t_lstm, "us",
               note=f"hidden {mc.lstm_hidden}, Q width {mc.q_width}, float32")
    ls = _compiled(jax.jit(lambda params, s, p: nnx.merge(gd, params).step(s, p)), params,
                   state0, p_seq[0])
    yield _rec("control_step_lstm_single_call_us",
               1e6 * _time(lambda p: ls(params, state0, p), p_seq[0], repeats=50), "us")

    lti = build_model(mc, ModelKind.DEEPONET_LTI, key=jax.random.key(0))
    lgd, lparams = nnx.split(lti, nnx.Param)
    lstate0 = jax.jit(lambda p, lam: nnx.merge(lgd, p).init_state((lam.astype(F32) @ S.T) / 50.0))(
        lparams, lams[0])
    t_lti = step_seconds(lgd, lparams, lstate0, p_seq)
    yield _rec("control_step_lti_in_scan_us", 1e6 * t_lti, "us",
               note=f"DeepONet-LTI, {mc.lstm_hidden} complex modes, float32")

    lam = lams[0]
    kk, gg = gains(lam, sim.kernel)
    P = build_propagator(lam, kk, gg, cfg=sim, feedback=Feedback.OBSERVER)
    m = sim.n_cheb - 1
    Phi_o = P.Phi[m:, m:]  # observer block: uhat dynamics under the observer-based law
    L_o = P.Phi[m:, 0]  # injection column (stands in for the p-dependent input)
    K_o = P.Kc[m:]
    ps64 = jnp.asarray(p_seq, jnp.float64)

    def obs_run(z, ps):
        def step(z, p):
            U = K_o @ z
            return Phi_o @ z + L_o * p, U

        return jax.lax.scan(step, z, ps)[1]

    z0 = jnp.zeros((m,), jnp.float64)
    orun = _compiled(jax.jit(obs_run), z0, ps64)
    t_obs = _time(lambda ps: orun(z0, ps), ps64, repeats=5) / n_steps
    yield _rec("control_step_observer_in_scan_us", 1e6 * t_obs, "us",
               note=f"{m} states, float64 exact discretisation")
    os1 = _compiled(jax.jit(lambda z, p: (Phi_o @ z + L_o * p, K_o @ z)), z0, ps64[0])
    yield _rec("control_step_observer_single_call_us",
               1e6 * _time(lambda p: os1(z0, p), ps64[0], repeats=50), "us")
    yield _rec("control_step_ratio_lstm_over_observer", t_lstm / t_obs, "x")
