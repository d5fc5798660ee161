"""Closed-loop simulator: known answers, convergence in space, exactness in time,
decay rates, jit/vmap/grad behaviour, refusal of bad settings."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.numerics.families import chebyshev_lam, sine_series
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback, build_propagator
from rdjax.numerics.simulate import (
    BACKSTEPPING,
    OPEN_LOOP,
    STATE_FEEDBACK,
    SimConfig,
    simulate,
    simulate_batch_jit,
    simulate_jit,
)

X = np.linspace(0.0, 1.0, 101)
NUS = (4.3, 6.5, 8.8)


def initial_conditions():
    poly = 4 * X * (1 - X) * np.exp(X)
    poly[-1] = 0.0
    mix = np.asarray(sine_series(np.array([1.0, 0.5, -0.3, 0.0, 0.2]), X))
    return np.stack([np.sin(np.pi * X), poly, mix])


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


@pytest.fixture(scope="module")
def cases():
    """Backstepping closed loop for 3 nu x 3 u0 at default settings and at n_cheb = 80."""
    lams = chebyshev_lam(jnp.asarray(NUS), X)
    u0s = jnp.broadcast_to(jnp.asarray(initial_conditions()), (3, 3, 101))
    default, _, _ = simulate_batch_jit(lams, u0s, cfg=SimConfig())
    ref, _, _ = simulate_batch_jit(lams, u0s, cfg=SimConfig(n_cheb=80))
    return default, ref


def test_accuracy_against_converged_solution(cases):
    tr, ref = cases
    for a in range(3):
        for b in range(3):
            for name in ("U", "p", "l2", "l2err"):
                err = rel(getattr(tr, name)[a, b], getattr(ref, name)[a, b])
                assert err < 1e-5, (NUS[a], b, name, err)  # requirement: 1e-3
            assert abs(tr.l2[a, b, -1] / ref.l2[a, b, -1] - 1) < 1e-3  # requirement: 5%


def test_backstepping_decay_and_observer_rate(cases):
    tr, _ = cases
    t = np.asarray(tr.t[0, 0])
    i1, i2 = np.searchsorted(t, 1.0), np.searchsorted(t, 1.5)
    for a in range(3):
        for b in range(3):
            l2 = np.asarray(tr.l2[a, b])
            assert l2[-1] < 1e-4 * l2.max()
            err = np.asarray(tr.l2err[a, b])
            rate = math.log(err[i1] / err[i2]) / (t[i2] - t[i1])
            assert abs(rate - np.pi**2) < 0.02 * np.pi**2, rate


def test_spatial_convergence_is_spectral():
    lam = chebyshev_lam(6.5, X)
    u0 = jnp.asarray(initial_conditions()[2])
    cfgs = [SimConfig(n_cheb=n, T=0.5) for n in (16, 20, 24)]
    ref = simulate_jit(lam, u0, cfg=SimConfig(n_cheb=64, T=0.5), controller=BACKSTEPPING)
    errs = [rel(simulate_jit(lam, u0, cfg=c, controller=BACKSTEPPING).p, ref.p) for c in cfgs]
    # geometric (exponential) convergence: every 4 more nodes gain at least a factor 10, down
    # to the ~1e-6 floor set by the degree-7 interpolation of lam from the 101-point grid
    assert all(e2 < e1 / 10 for e1, e2 in zip(errs, errs[1:])), errs
    assert errs[-1] < 1e-5


def test_time_propagation_is_exact_against_stiff_ode_solver():
    """The exact exponential step against diffrax (Kvaerno5, tight tolerances) on the same
    semi-discrete closed loop, and against halving the sample period."""
    import diffrax

    cfg = SimConfig(T=0.2, dt_sample=1e-3)
    lam = chebyshev_lam(6.5, X)
    k1, g1 = gains(lam)
    u0 = jnp.asarray(initial_conditions()[0])
    tr = simulate_jit(lam, u0, cfg=cfg, controller=BACKSTEPPING)
    # continuous generator from the propagator's building blocks: log of Phi is awkward, so
    # rebuild A_cl with a tiny dt and differentiate: A = (Phi(dt) - I)/dt is first order...
    # instead integrate the ODE whose exact flow the propagator claims to be.
    from rdjax.numerics.propagator import operators

    o = operators(cfg)
    m = cfg.n_cheb - 1
    to_c = jnp.asarray(o.to_cheb)
    lam_c, k1_c, g1_c = to_c @ lam, to_c @ k1, to_c @ g1
    Ap = jnp.asarray(o.D2ii) + jnp.diag(lam_c[1:-1])
    inj = jnp.outer(g1_c[1:-1], jnp.asarray(o.cp_int))
    A = jnp.block([[Ap, jnp.zeros((m, m))], [inj, Ap - inj]])
    B = jnp.concatenate([jnp.asarray(o.D2iN)] * 2)
    row = jnp.asarray(o.w_int) * k1_c[1:-1] / (1 - o.w_N * k1_c[-1])
    Kc = jnp.concatenate([jnp.zeros(m), row])
    Acl = A + jnp.outer(B, Kc)
    z0 = jnp.concatenate([(to_c @ u0)[1:-1], jnp.zeros(m)])
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, z, a: Acl @ z),
        diffrax.Kvaerno5(),
        t0=0.0,
        t1=cfg.T,
        dt0=1e-5,
        y0=z0,
        saveat=diffrax.SaveAt(ts=jnp.asarray(cfg.t)),
        stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-13),
        max_steps=100000,
    )
    U_ref = sol.ys @ Kc
    assert rel(tr.U, U_ref) < 1e-7
    half = simulate_jit(lam, u0, cfg=SimConfig(T=0.2, dt_sample=5e-4), controller=BACKSTEPPING)
    assert rel(half.U[::2], tr.U) < 1e-10
    assert rel(half.p[::2], tr.p) < 1e-10


def test_open_loop_known_answers():
    u0 = jnp.asarray(np.sin(np.pi * X))
    tr = simulate_jit(chebyshev_lam(6.5, X), u0, cfg=SimConfig(), controller=OPEN_LOOP)
    t = np.asarray(tr.t)
    rate = math.log(tr.l2[-1] / tr.l2[1500]) / (t[-1] - t[1500])
    assert abs(rate - 14.3) < 0.05, rate
    assert abs(float(tr.l2[-1]) / 1.8e12 - 1) < 0.05
    assert np.all(np.asarray(tr.U) == 0.0)
    stable = simulate_jit(chebyshev_lam(8.8, X), u0, cfg=SimConfig(), controller=OPEN_LOOP)
    assert float(stable.l2[-1]) < 1e-3 * float(stable.l2[0])


def test_constant_lam_mode_is_exact():
    """u = sin(pi x) exp((lam - pi^2) t) solves the open-loop plant for constant lam."""
    lam0 = 12.0
    tr = simulate_jit(
        jnp.full(101, lam0), jnp.asarray(np.sin(np.pi * X)), cfg=SimConfig(T=1.0),
        controller=OPEN_LOOP,
    )
    exact = np.exp((lam0 - np.pi**2) * np.asarray(tr.t)) / np.sqrt(2.0)
    assert rel(tr.l2, exact) < 1e-9
    p_exact = np.pi * np.exp((lam0 - np.pi**2) * np.asarray(tr.t))
    assert rel(tr.p, p_exact) < 1e-9


def test_state_feedback_reaches_target_rate():
    tr = simulate_jit(
        chebyshev_lam(6.5, X), jnp.asarray(np.sin(np.pi * X)), cfg=SimConfig(),
        controller=STATE_FEEDBACK,
    )
    rate = math.log(tr.l2[1000] / tr.l2[1500]) / 0.5
    assert abs(rate - np.pi**2) < 0.05 * np.pi**2, rate


def test_vmap_equals_loop_and_jit_equals_eager():
    cfg = SimConfig(T=0.1)
    lams = chebyshev_lam(jnp.array([4.5, 7.0]), X)
    u0s = jnp.asarray(initial_conditions()[:2])
    batched = jax.jit(
        jax.vmap(lambda l, u: simulate(l, u, cfg=cfg, controller=BACKSTEPPING))
    )(lams, u0s)
    for b in range(2):
        eager = simulate(lams[b], u0s[b], cfg=cfg, controller=BACKSTEPPING)
        np.testing.assert_allclose(batched.U[b], eager.U, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(batched.l2[b], eager.l2, rtol=1e-10, atol=1e-12)


def test_new_lam_does_not_recompile():
    traces = []
    cfg = SimConfig(T=0.05)

    def f(lam, u0):
        traces.append(1)
        return simulate(lam, u0, cfg=cfg, controller=BACKSTEPPING).l2

    fj = jax.jit(f)
    u0 = jnp.asarray(np.sin(np.pi * X))
    for nu in (4.0, 5.5, 8.0):
        jax.block_until_ready(fj(chebyshev_lam(nu, X), u0))
    assert len(traces) == 1


def test_gradient_through_scan_matches_finite_difference():
    cfg = SimConfig(T=0.2)
    u0 = jnp.asarray(np.sin(np.pi * X))
    direction = jnp.asarray(np.cos(2 * X))

    def J(lam):
        tr = simulate(lam, u0, cfg=cfg, controller=BACKSTEPPING)
        return jnp.sum(tr.l2**2) * cfg.dt_sample + jnp.sum(tr.U**2) * cfg.dt_sample

    lam = chebyshev_lam(6.5, X)
    g = jax.jit(jax.grad(J))(lam)
    eps = 1e-4
    fd = (J(lam + eps * direction) - J(lam - eps * direction)) / (2 * eps)
    assert abs(float(jnp.dot(g, direction)) - float(fd)) < 1e-6 * abs(float(fd))


def test_bad_settings_refused_when_built():
    with pytest.raises(ValueError, match="n_cheb"):
        SimConfig(n_cheb=8)
    with pytest.raises(ValueError, match="whole number"):
        SimConfig(T=1.0, dt_sample=0.3)
    with pytest.raises(ValueError, match="positive"):
        SimConfig(dt_sample=0.0)
    with pytest.raises(ValueError, match="positive"):
        SimConfig(T=-1.0)
    with pytest.raises(ValueError, match="nx=101"):
        simulate(jnp.ones(50), jnp.zeros(101), cfg=SimConfig())


def test_propagator_is_stable_across_training_range():
    """The backstepping closed loop's one-step map contracts for nu in [3, 10] (spectral
    radius about exp(-pi^2 dt)), with no tuning."""
    cfg = SimConfig()
    for nu in np.linspace(3.0, 10.0, 8):
        lam = chebyshev_lam(float(nu), X)
        k1, g1 = gains(lam)
        P = build_propagator(lam, k1, g1, cfg=cfg, feedback=Feedback.OBSERVER)
        rho = np.max(np.abs(np.linalg.eigvals(np.asarray(P.Phi))))
        assert rho < 1.0
        assert abs(math.log(rho) / cfg.dt_sample + np.pi**2) < 0.1


class _Proportional:
    """A sampled output-feedback law U_k = gain * p_k, counting its steps: the protocol's
    carried state at work."""

    feedback = Feedback.NONE

    def __init__(self, gain):
        self.gain = gain

    def init(self, params, lam):
        return jnp.zeros((), jnp.int64)

    def step(self, params, state, p):
        return state + 1, self.gain * p


def test_sampled_controller_zero_order_hold_and_control_every():
    lam = chebyshev_lam(8.8, X)
    u0 = jnp.asarray(np.sin(np.pi * X))
    ctrl = _Proportional(-0.02)
    coarse = simulate(lam, u0, cfg=SimConfig(T=0.2, dt_sample=5e-3), controller=ctrl)
    fine = simulate(lam, u0, cfg=SimConfig(T=0.2, dt_sample=1e-3, control_every=5),
                    controller=ctrl)
    np.testing.assert_allclose(fine.U[::5], coarse.U, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fine.l2[::5], coarse.l2, rtol=1e-10)
    # zero-order hold: U is constant over each control period
    U = np.asarray(fine.U[:-1]).reshape(-1, 5)
    assert np.all(U == U[:, :1])
    assert np.any(np.abs(np.diff(U[:, 0])) > 0)
    # the law is what the controller computed from the measurement at the control instants
    np.testing.assert_allclose(fine.U[::5], -0.02 * fine.p[::5], rtol=1e-12)
    with pytest.raises(ValueError, match="control periods"):
        SimConfig(T=0.2, dt_sample=1e-3, control_every=3)


def test_sampled_backstepping_converges_to_continuous_at_first_order():
    """Sample-and-hold of the exact law: E_U vs the continuous law is O(dt) (1.4e-2 at
    dt = 1 ms, nu = 6.5: the floor any controller held at 1 ms starts from)."""
    from rdjax.numerics.simulate import SAMPLED_BACKSTEPPING

    lam = chebyshev_lam(6.5, X)
    u0 = jnp.asarray(np.sin(np.pi * X))
    cfg = SimConfig(T=1.0, dt_sample=2.5e-4)
    bs = simulate_jit(lam, u0, cfg=cfg, controller=BACKSTEPPING)
    errs = []
    for every in (8, 4, 2):  # hold 2 ms, 1 ms, 0.5 ms
        c = SimConfig(T=1.0, dt_sample=2.5e-4, control_every=every)
        tr = simulate_jit(lam, u0, cfg=c, controller=SAMPLED_BACKSTEPPING)
        errs.append(float(jnp.linalg.norm(tr.U - bs.U) / jnp.linalg.norm(bs.U)))
        assert float(tr.l2[-1]) < 1e-2 * float(tr.l2[0])
    slopes = np.log(np.asarray(errs[:-1]) / np.asarray(errs[1:])) / np.log(2.0)
    assert np.all(np.abs(slopes - 1.0) < 0.25), (errs, slopes)
    assert 0.8e-2 < errs[1] < 2.0e-2, errs



def test_U_obs_is_the_backstepping_law_on_the_observer_state():
    """Trajectory.U_obs = int k1 uhat: equal to U under backstepping at every sample, equal to
    the held value at the control instants of sampled backstepping, and the observer's law
    (not zero) under open loop, where U = 0."""
    from rdjax.numerics.simulate import SAMPLED_BACKSTEPPING

    lam = chebyshev_lam(6.5, X)
    u0 = jnp.asarray(np.sin(np.pi * X))
    cfg = SimConfig(T=0.3, dt_sample=1e-3)
    bs = simulate_jit(lam, u0, cfg=cfg, controller=BACKSTEPPING)
    atol = 1e-12 * float(jnp.max(jnp.abs(bs.U)))
    np.testing.assert_allclose(bs.U_obs, bs.U, rtol=1e-10, atol=atol)
    c = SimConfig(T=0.3, dt_sample=1e-3, control_every=4)
    sb = simulate_jit(lam, u0, cfg=c, controller=SAMPLED_BACKSTEPPING)
    scale = float(jnp.max(jnp.abs(sb.U)))
    np.testing.assert_allclose(sb.U_obs[::4], sb.U[::4], rtol=1e-10, atol=1e-12 * scale)
    assert float(jnp.max(jnp.abs(sb.U_obs[1::4] - sb.U[1::4]))) > 1e-4 * scale  # held between
    ol = simulate_jit(lam, u0, cfg=cfg, controller=OPEN_LOOP)
    assert float(jnp.max(jnp.abs(ol.U))) == 0.0 and float(jnp.max(jnp.abs(ol.U_obs))) > 1.0


_TWO_SCANS = """
import rdjax, jax, jax.numpy as jnp, numpy as np
from rdjax.numerics.kernels import gains
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.simulate import BACKSTEPPING, OPEN_LOOP, SimConfig, simulate_with_gains
cfg = SimConfig(T=0.05)
lams = chebyshev_lam(jnp.asarray([4.3, 6.5]), cfg.x)
u0 = jnp.asarray(np.repeat(np.sin(np.pi * cfg.x)[None], 2, 0)).at[:, -1].set(0.0)
def one(lam, u0):
    k1, g1 = gains(lam, cfg.kernel)
    return [simulate_with_gains(lam, k1, g1, u0, cfg=cfg, controller=c, save_fields=True).l2
            for c in (BACKSTEPPING, OPEN_LOOP)]
r = jax.jit(jax.vmap(one))(lams, u0)
print(float(r[0][0, -1]), float(r[1][1, -1]))
"""


def test_two_field_saving_scans_in_one_vmapped_program_do_not_deadlock():
    """jaxlib 0.10.2 CPU: this program could sleep forever, intermittently (rdjax/__init__.py
    sets the XLA flag that removed it; the evaluator also runs one scan per program)."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    try:
        r = subprocess.run([sys.executable, "-c", _TWO_SCANS], capture_output=True, text=True,
                           timeout=120, env=env)
    except subprocess.TimeoutExpired:
        pytest.fail("two vmapped field-saving scans deadlocked")
    assert r.returncode == 0, r.stderr[-2000:]
    bs, ol = map(float, r.stdout.split())
    assert np.isfinite(bs) and np.isfinite(ol) and ol > 1.0  # open loop nu=6.5 grows
