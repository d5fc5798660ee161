"""Closed-loop eigenvalues of the DeepONet-LTI (rdjax.certify): the matrix is the loop the
simulator runs, and its spectrum is the plant's where the controller outputs nothing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.config import get_config, replace
from rdjax.errors import UserError
from rdjax.eval.certify import closed_loop_matrix, decay_rate, iterate
from rdjax.models.controller import LoadedController, neural_controller
from rdjax.models.normaliser import fit_normaliser
from rdjax.models.registry import ModelKind, init_params
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import SimConfig, simulate_with_gains

CFG = get_config("tiny")
DT = CFG.train.stride * CFG.data.dt_sample
SIM = SimConfig(nx=CFG.data.nx, n_cheb=CFG.data.n_cheb, T=0.3, dt_sample=DT)
X = np.asarray(SIM.x)


def _loaded(kind=ModelKind.DEEPONET_LTI, seed=0, floor=1.0, first=1.0):
    rng = np.random.default_rng(seed)
    t = np.arange(31) * DT
    p = rng.normal(size=(8, 1)) * np.exp(-5 * t) * 3
    U = rng.normal(size=(8, 1)) * np.exp(-5 * t) * 5
    lam = np.asarray(chebyshev_lam(rng.uniform(4, 9, 8), X))
    nrm = fit_normaliser(lam, p, U, n_sensors=CFG.model.n_sensors, dt=DT, floor=floor)
    mcfg = replace(CFG.model, first_weight=first)
    g, params = init_params(mcfg, kind, key=jax.random.key(seed))
    ctrl, pp = neural_controller(g, params, nrm, kind)
    return LoadedController(ctrl, pp, DT, CFG.data.nx, CFG, kind, None, CFG.train.stride, 0,
                            "test")


def _last_layer(ld):
    """The residue head's output layer (its parameters, to edit in place)."""
    layers = ld.params["net"]["r"]["layers"]
    return layers[max(layers.keys())]


def _case(nu):
    lam = chebyshev_lam(jnp.float64(nu), jnp.asarray(X))
    return (lam, *gains(lam))


@pytest.mark.parametrize("nu,first", [(4.3, 1.0), (4.3, 0.5),
                                      pytest.param(8.8, 1.0, marks=pytest.mark.slow)])
def test_the_matrix_runs_the_same_closed_loop_as_the_simulator(nu, first):
    """... also when the controller weighs its first sample by 1/2 (the first step's own
    matrix, M's spectrum unchanged)."""
    ld = _loaded(first=first)
    # make the untrained controller act strongly enough to change the loop
    last = _last_layer(ld)
    last["kernel"][...] = 30.0 * last["kernel"][...]
    lam, k1, g1 = _case(nu)
    u0 = np.sin(np.pi * X) + 0.3 * np.sin(3 * np.pi * X)
    u0[[0, -1]] = 0.0
    tr = simulate_with_gains(lam, k1, g1, jnp.asarray(u0), cfg=SIM, controller=ld.controller,
                             params=ld.params)
    M = closed_loop_matrix(ld, lam, k1, g1, sim=SIM)
    m, K = SIM.n_cheb - 1, CFG.model.lstm_hidden
    assert M.shape == (m + 1 + 2 * K,) * 2
    U = np.asarray(tr.U)[:-1]
    M0 = closed_loop_matrix(ld, lam, k1, g1, sim=SIM, first=True)
    assert (np.array_equal(M0, M)) == (first == 1.0)
    Ui = iterate(M, u0, sim=SIM, n_steps=SIM.n_samples, M_first=M0)
    assert np.max(np.abs(U)) > 1e-2
    np.testing.assert_allclose(Ui, U, atol=2e-5 * np.max(np.abs(U)))
    if first != 1.0:  # and without the first step's matrix the loop is another one
        assert np.max(np.abs(iterate(M, u0, sim=SIM, n_steps=SIM.n_samples) - U)) > 1e-3 * \
            np.max(np.abs(U))


@pytest.mark.parametrize("nu", [4.3, 8.8])
def test_a_silent_controller_leaves_the_plant_and_filter_spectra(nu):
    """With zero residues and feedthrough the loop is the open plant beside the filter bank:
    the spectrum of M is eig(Phi_plant), the bank's poles and their conjugates, and 0 (the
    held input).  At nu = 4.3 the plant grows and sets the rate; at 8.8 it decays (-4.49) and
    the slowest filter mode sets the whole state's rate, while the plant-mode rate stays the
    plant's."""
    from flax import nnx

    from rdjax.eval.certify import plant_rate
    from rdjax.numerics.grid import Chebyshev, lagrange_matrix

    ld = _loaded()
    last = _last_layer(ld)
    last["kernel"][...] = 0.0 * last["kernel"][...]
    last["bias"][...] = 0.0 * last["bias"][...]
    lam, k1, g1 = _case(nu)
    M = closed_loop_matrix(ld, lam, k1, g1, sim=SIM)
    ch = Chebyshev(SIM.n_cheb)
    n = SIM.n_cheb
    lam_c = lagrange_matrix(SIM.nx, ch.x, SIM.interp_order) @ np.asarray(lam)
    A = ch.D2[1:n, 1:n] + np.diag(lam_c[1:-1])
    plant = np.linalg.eigvals(A)
    log_l, _ = nnx.merge(ld.controller.graphdef, ld.params["net"]).bank.poles()
    mu = np.exp(np.asarray(log_l, np.complex128))
    want = np.concatenate([np.exp(plant * DT), mu, mu.conj(), [0.0]])
    got = np.linalg.eigvals(M)
    # every expected eigenvalue is found (the filter poles to float32 rounding of theta, a)
    dist = np.abs(want[:, None] - got[None, :]).min(axis=1)
    assert np.all(dist < 1e-6), dist.max()
    slowest = float(np.max(np.log(np.abs(mu)))) / DT
    top = float(np.max(plant.real))
    assert top == pytest.approx({4.3: 7.55, 8.8: -4.49}[nu], abs=0.01)  # compensator_poles.py
    assert decay_rate(M, DT) == pytest.approx(max(top, slowest), rel=1e-6, abs=1e-6)
    assert plant_rate(M, n - 1, DT) == pytest.approx(top, rel=1e-6)
    if nu == 8.8:
        assert slowest > top  # the whole state's rate is the filter's, not the plant's


def test_only_an_lti_model_at_its_own_period_with_a_scalar_normaliser_is_certified():
    lam, k1, g1 = _case(6.5)
    with pytest.raises(UserError, match="need a deeponet-lti or a zero-preserving"):
        closed_loop_matrix(_loaded(ModelKind.DEEPONET), lam, k1, g1, sim=SIM)
    for bad in (SimConfig(nx=SIM.nx, n_cheb=SIM.n_cheb, T=SIM.T, dt_sample=CFG.data.dt_sample,
                          control_every=CFG.train.stride),  # held by the simulator
                SimConfig(nx=SIM.nx, n_cheb=SIM.n_cheb, T=SIM.T, dt_sample=DT / 2)):
        with pytest.raises(UserError, match="controller's period"):
            closed_loop_matrix(_loaded(), lam, k1, g1, sim=bad)
    with pytest.raises(UserError, match="simulator grid has"):
        closed_loop_matrix(_loaded(), lam[::2], k1[::2], g1[::2], sim=SIM)
    with pytest.raises(UserError, match="scalar normalisation"):
        closed_loop_matrix(_loaded(floor=1e-2), lam, k1, g1, sim=SIM)


def _lstm_last_layer(ld):
    layers = ld.params["net"]["q"]["layers"]
    return layers[max(layers.keys())]


@pytest.mark.parametrize("amp,first", [(1e-6, 1.0), (1e-6, 0.5),
                                       pytest.param(1e-12, 1.0, marks=pytest.mark.slow)])
def test_the_lstm_linearisation_runs_the_simulators_loop_at_small_amplitude(amp, first):
    """A zero-preserving DeepONet-LSTM is, near its equilibrium c = h = 0, the linear system
    (A, b, q) of ``lstm_linearisation``: the matrix iterated from a small u0 gives the
    simulator's U to float32 rounding (the quadratic terms are amp times smaller), and, with
    MLP.delta's precise Q(h) - Q(0), this holds at 1e-12 as at 1e-6; with a first-sample
    weight, the first step's own matrix gives it."""
    ld = _loaded(ModelKind.DEEPONET_LSTM, first=first)
    last = _lstm_last_layer(ld)
    last["kernel"][...] = 30.0 * last["kernel"][...]
    net = ld.params["net"]  # give Q's hidden layer a bias, where Q(h) - Q(0) would cancel
    hidden = net["q"]["layers"][0]
    hidden["bias"][...] = hidden["bias"][...] + 1.0
    lam, k1, g1 = _case(4.3)
    u0 = amp * (np.sin(np.pi * X) + 0.3 * np.sin(3 * np.pi * X))
    u0[[0, -1]] = 0.0
    tr = simulate_with_gains(lam, k1, g1, jnp.asarray(u0), cfg=SIM, controller=ld.controller,
                             params=ld.params)
    M = closed_loop_matrix(ld, lam, k1, g1, sim=SIM)
    m, H = SIM.n_cheb - 1, CFG.model.lstm_hidden
    assert M.shape == (m + 1 + H,) * 2
    U = np.asarray(tr.U)[:-1]
    M0 = closed_loop_matrix(ld, lam, k1, g1, sim=SIM, first=True)
    assert np.array_equal(M0, M) == (first == 1.0)
    Ui = iterate(M, u0, sim=SIM, n_steps=SIM.n_samples, M_first=M0)
    assert np.max(np.abs(U)) > 1e-2 * amp
    np.testing.assert_allclose(Ui, U, atol=1e-4 * np.max(np.abs(U)))


def test_an_lstm_without_an_equilibrium_at_zero_has_no_linearisation():
    ld = _loaded(ModelKind.DEEPONET_LSTM)
    cfg = replace(CFG, model=replace(CFG.model, zero_preserving=False))
    g, params = init_params(cfg.model, ModelKind.DEEPONET_LSTM, key=jax.random.key(0))
    ctrl, pp = neural_controller(g, params, ld.params["norm"], ModelKind.DEEPONET_LSTM)
    bad = LoadedController(ctrl, pp, DT, CFG.data.nx, cfg, ModelKind.DEEPONET_LSTM, None,
                           CFG.train.stride, 0, "test")
    lam, k1, g1 = _case(6.5)
    with pytest.raises(UserError, match="zero-preserving"):
        closed_loop_matrix(bad, lam, k1, g1, sim=SIM)
