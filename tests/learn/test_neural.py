"""The trained networks as closed-loop controllers: consistency with the sequence model,
differentiability through the simulator, loading from checkpoints, the CLI."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from rdjax.cli import main
from rdjax.config import get_config, replace
from rdjax.data.sequences import subsample
from rdjax.errors import UserError
from rdjax.learn.supervised import train_model
from rdjax.models.controller import (
    NeuralController,
    load_neural_controller,
    neural_controller,
    predict,
)
from rdjax.models.normaliser import Normaliser, fit_normaliser
from rdjax.models.registry import ModelKind, init_params
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import SimConfig, simulate_with_gains

CFG = get_config("tiny")
X = np.linspace(0, 1, CFG.data.nx)
DT = CFG.train.stride * CFG.data.dt_sample


def _normaliser(floor=1e-2):
    # synthetic decaying signals with the data's orders of magnitude
    rng = np.random.default_rng(0)
    t = np.arange(51) * DT
    p = rng.normal(size=(8, 1)) * np.exp(-10 * t) * 3
    U = rng.normal(size=(8, 1)) * np.exp(-10 * t) * 5
    lam = np.asarray(chebyshev_lam(rng.uniform(4, 9, 8), X))
    return fit_normaliser(lam, p, U, n_sensors=CFG.model.n_sensors, dt=DT, floor=floor)


def _controller(kind=ModelKind.DEEPONET_LSTM, seed=0):
    g, params = init_params(CFG.model, kind, key=jax.random.key(seed))
    return neural_controller(g, params, _normaliser(), kind)


@pytest.fixture(scope="module")
def case():
    lam = chebyshev_lam(6.5, X)
    k1, g1 = gains(lam)
    u0 = jnp.asarray(np.sin(np.pi * X))
    return lam, k1, g1, u0


SIM = SimConfig(nx=CFG.data.nx, n_cheb=CFG.data.n_cheb, T=0.3, dt_sample=DT)


def _sim(ctrl, params, case, cfg=SIM):
    lam, k1, g1, u0 = case
    return simulate_with_gains(lam, k1, g1, u0, cfg=cfg, controller=ctrl, params=params)


def test_controller_is_hashable_and_static():
    c1, _ = _controller()
    c2, _ = _controller(seed=1)
    assert isinstance(c1, NeuralController)
    assert hash(c1) == hash(c2) and c1 == c2  # same structure, weights live in params
    assert c1.feedback.value == "none"
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(_controller()[1]["net"]))


@pytest.mark.parametrize("kind", [
    ModelKind.DEEPONET_LSTM, ModelKind.DEEPONET_LTI,
    pytest.param(ModelKind.DEEPONET, marks=pytest.mark.slow)])
def test_closed_loop_matches_sequence_model_on_its_own_p(case, kind):
    ctrl, params = _controller(kind)
    run = jax.jit(_sim, static_argnums=(0,))
    tr = run(ctrl, params, case)
    assert tr.U.dtype == jnp.float64 and np.all(np.isfinite(np.asarray(tr.U)))
    g = ctrl.graphdef
    U_seq = predict(g, params["net"], params["norm"], case[0], tr.p)
    np.testing.assert_allclose(np.asarray(tr.U), np.asarray(U_seq), rtol=2e-5, atol=1e-6)
    # the same controller on the 1e-3 output grid, stepping every `stride` samples (ZOH)
    fine = SimConfig(nx=SIM.nx, n_cheb=SIM.n_cheb, T=SIM.T, dt_sample=CFG.data.dt_sample,
                     control_every=CFG.train.stride)
    trf = _sim(ctrl, params, case, fine)
    s = CFG.train.stride
    np.testing.assert_allclose(np.asarray(trf.U[::s]), np.asarray(tr.U), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(("kind", "weights"), [
    (ModelKind.DEEPONET_LSTM, ((("lstm", "w_p"), 3), (("q", "layers", 1, "kernel"), 0))),
    (ModelKind.DEEPONET_LTI, ((("bank", "theta"), 2), (("bank", "log_decay"), 5),
                              (("r", "layers", 1, "kernel"), 0))),
], ids=["lstm", "lti"])
def test_gradient_through_the_closed_loop_matches_finite_differences(kind, weights):
    ctrl, params = _controller(kind)
    lam = chebyshev_lam(8.8, X)  # a mild case: the loss is close to quadratic in a weight
    case = (lam, *gains(lam), jnp.asarray(np.sin(np.pi * X)))

    def loss(params):
        tr = _sim(ctrl, params, case)
        return jnp.sum(tr.U**2) * DT + tr.l2[-1] ** 2

    g = jax.jit(jax.grad(loss))(params)
    leaves = jax.tree.leaves(g["net"])
    assert all(np.all(np.isfinite(np.asarray(a))) for a in leaves)
    assert sum(float(jnp.sum(jnp.abs(a))) for a in leaves) > 0
    f = jax.jit(loss)
    for path, idx in weights:
        leaf = params["net"]
        gl = g["net"]
        for k in path:
            leaf, gl = leaf[k], gl[k]
        w0 = np.asarray(leaf[...]).copy()
        eps = 3e-3 * max(1.0, abs(float(w0.ravel()[idx])))

        def at(delta, leaf=leaf, w0=w0, idx=idx):
            w = w0.copy()
            w.ravel()[idx] += delta
            leaf[...] = jnp.asarray(w, jnp.float32)
            return float(f(params))

        fd = (at(eps) - at(-eps)) / (2 * eps)
        leaf[...] = jnp.asarray(w0)
        ad = float(np.asarray(gl[...]).ravel()[idx])
        assert ad == pytest.approx(fd, rel=2e-3), (path, ad, fd)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One-epoch tiny models of both kinds, written by the training stage."""
    from test_train import make_sequences

    # the same data and shapes as test_train's tiny model: its compiled steps are reused
    lam, p, U = make_sequences(CFG, n_lam=8, n_ic=2)
    s, h = CFG.train.stride, CFG.train.hold_mean
    data = {"train": subsample(lam[:12], p[:12], U[:12], stride=s, hold_mean=h),
            "val": subsample(lam[12:], p[12:], U[12:], stride=s, hold_mean=h)}
    wd = tmp_path_factory.mktemp("neural")
    cfg = replace(CFG, train=replace(CFG.train, epochs=2))
    return {k: train_model(cfg, workdir=wd, kind=k, data=data).model_dir
            for k in ("deeponet-lstm", "deeponet-lti", "deeponet")}


def test_load_neural_controller(trained, case):
    ld = load_neural_controller(trained["deeponet-lstm"], kind="neural")
    assert ld.dt_sample == pytest.approx(DT) and ld.nx == CFG.data.nx and ld.stride == 10
    assert ld.kind is ModelKind.DEEPONET_LSTM and ld.config.model == CFG.model
    assert ld.control_every(DT) == 1 and ld.control_every(DT / 10) == 10
    for dt in (DT / 2.5, 2 * DT, 0.0):  # not a divisor of the period
        with pytest.raises(UserError, match="does not divide"):
            ld.control_every(dt)
    tr = _sim(ld.controller, ld.params, case)
    assert np.all(np.isfinite(np.asarray(tr.U)))
    again = load_neural_controller(trained["deeponet-lstm"] / "checkpoints", kind=None)
    assert jax.tree.all(jax.tree.map(np.array_equal, again.params["net"], ld.params["net"]))
    ab = load_neural_controller(trained["deeponet"], kind="deeponet")
    assert ab.kind is ModelKind.DEEPONET
    with pytest.raises(UserError, match="holds a deeponet-lstm model"):
        load_neural_controller(trained["deeponet-lstm"], kind="deeponet")
    with pytest.raises(UserError, match="not found"):
        load_neural_controller(trained["deeponet"] / "nope")
    # "neural" takes either recurrent model; the kind names take only their own
    lti = load_neural_controller(trained["deeponet-lti"], kind="neural")
    assert lti.kind is ModelKind.DEEPONET_LTI and lti.controller.kind is ModelKind.DEEPONET_LTI
    assert np.all(np.isfinite(np.asarray(_sim(lti.controller, lti.params, case).U)))
    assert load_neural_controller(trained["deeponet-lti"], kind="deeponet-lti").kind is lti.kind
    for name, other in (("deeponet-lstm", "deeponet-lti"), ("deeponet-lti", "deeponet-lstm")):
        with pytest.raises(UserError, match=f"holds a {other} model, not a {name} one"):
            load_neural_controller(trained[other], kind=name)


def test_cli_simulate_with_a_neural_checkpoint(trained, tmp_path, capsys):
    out = tmp_path / "s.npz"
    args = ["simulate", "--nu", "6.5", "--u0-sine", "1", "--T", "0.3", "--controller", "neural",
            "--checkpoint", str(trained["deeponet-lstm"]), "--out", str(out)]
    assert main(args) == 0  # no period flag: the model's own 10 ms period
    coarse = np.load(out)["U"]
    assert coarse.shape == (31,)
    assert f"wrote {out}" in capsys.readouterr().out
    fine = args + ["--dt-sample", "1e-3"]  # a finer output grid on request
    assert main(fine) == 0
    z = np.load(out)
    assert z["U"].shape == (301,) and np.all(np.isfinite(z["U"]))  # 1e-3 output grid
    held = z["U"][:300].reshape(30, 10)  # the controller's value held for 10 output samples
    np.testing.assert_array_equal(held, np.repeat(held[:, :1], 10, axis=1))
    np.testing.assert_allclose(held[:, 0], coarse[:30], rtol=1e-5, atol=1e-7 * np.abs(coarse).max())
    out_line = capsys.readouterr().out.strip()
    assert out_line.startswith(f"wrote {out}") and "norm u(T) = " in out_line
    # --nx other than the model's grid is refused, not ignored
    assert main(args + ["--nx", "51"]) == 2
    assert "own grid of" in capsys.readouterr().err
    # wrong kind of model for the controller: one line, exit 2, no file
    bad = args.copy()
    bad[bad.index("neural")] = "deeponet"
    bad[bad.index(str(out))] = str(tmp_path / "bad.npz")
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a deeponet-lstm model" in err[0]
    assert not (tmp_path / "bad.npz").exists()


def test_params_are_a_pure_pytree():
    ctrl, params = _controller()
    leaves, tree = jax.tree.flatten(params)
    rebuilt = jax.tree.unflatten(tree, leaves)
    assert isinstance(rebuilt["norm"], Normaliser)
    assert isinstance(rebuilt["net"], nnx.State)


def _backstepping_sequences(lams, u0s, T=0.2):
    """(lam, p, U) of backstepping runs sampled at the controller's period DT."""
    from rdjax.numerics.simulate import BACKSTEPPING

    sim = SimConfig(nx=CFG.data.nx, n_cheb=CFG.data.n_cheb, T=T, dt_sample=DT)
    out = [simulate_with_gains(lam, *gains(lam), u0, cfg=sim, controller=BACKSTEPPING)
           for lam, u0 in zip(jnp.asarray(lams), jnp.asarray(u0s), strict=True)]
    return (np.asarray(lams), np.stack([np.asarray(o.p) for o in out]),
            np.stack([np.asarray(o.U) for o in out]))


def _loaded(ctrl, params):
    from pathlib import Path

    from rdjax.models.controller import LoadedController

    return LoadedController(ctrl, params, DT, CFG.data.nx, CFG, ctrl.kind, None,
                            CFG.train.stride, 0, Path("."))


def _finetune_untrained(sup=False, kind=ModelKind.DEEPONET_LSTM, **objective):
    """30 fine-tuning steps of an untrained tiny network on nu near 8.8 (open-loop stable);
    returns the validation history.  ``sup``: the recorded backstepping sequences of the same
    cases feed the supervised term."""
    from rdjax.config import FinetuneConfig
    from rdjax.learn.finetune import finetune

    ld = _loaded(*_controller(kind))
    sim = SimConfig(nx=CFG.data.nx, n_cheb=CFG.data.n_cheb, T=0.2, dt_sample=CFG.data.dt_sample)
    lams = np.asarray(chebyshev_lam(jnp.asarray([8.3, 8.8, 9.0, 8.6]), X))
    u0s = np.repeat(np.sin(np.pi * X)[None], 4, 0)
    u0s[:, -1] = 0.0
    fc = FinetuneConfig(steps=30, batch=2, lr=3e-3, val_every=10, n_val=2, **objective)
    seqs = None
    if sup:
        seqs = _backstepping_sequences(lams, u0s)
        seqs = (tuple(a[:2] for a in seqs), tuple(a[2:] for a in seqs))
    _, hist, _ = finetune(ld, (lams[:2], u0s[:2]), (lams[2:], u0s[2:]), sim=sim, fc=fc,
                          sup_data=seqs)
    return hist


@pytest.mark.slow  # default-tier budget: ~20-35 s of its own
def test_finetune_stops_on_a_non_finite_objective_and_hands_back_the_best_network(
        monkeypatch):
    """An update that makes the weights NaN: the validation after it is NaN (never the best),
    the next step's objective is NaN, and the run stops with the best network so far (here
    the starting one) and the history up to the stop, for the caller to keep."""
    import optax

    from rdjax.config import FinetuneConfig
    from rdjax.learn.finetune import NonFiniteObjective, finetune

    ctrl, params = _controller()
    ld = _loaded(ctrl, params)
    sim = SimConfig(nx=CFG.data.nx, n_cheb=CFG.data.n_cheb, T=0.05, dt_sample=CFG.data.dt_sample)
    lams = np.asarray(chebyshev_lam(jnp.asarray([8.3, 8.8]), X))
    u0s = np.repeat(np.sin(np.pi * X)[None], 2, 0)
    u0s[:, -1] = 0.0
    monkeypatch.setattr(optax, "apply_updates", lambda p, u: jax.tree.map(
        lambda a: a * jnp.nan, p))
    fc = FinetuneConfig(steps=5, batch=1, lr=1e-3, val_every=1, n_val=1, w_tail=0.0)
    with pytest.raises(NonFiniteObjective, match="at step 2") as e:
        finetune(ld, (lams[:1], u0s[:1]), (lams[1:], u0s[1:]), sim=sim, fc=fc)
    assert [h["step"] for h in e.value.history] == [0, 1]
    assert np.isfinite(e.value.history[0]["val"]) and np.isnan(e.value.history[1]["val"])
    for a, b in zip(jax.tree.leaves(e.value.best_net), jax.tree.leaves(params["net"]),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_decay_floor_projection_keeps_faster_poles_and_lifts_slower_ones():
    """project_decay_floor: the modes already faster than the new floor keep their poles, the
    slower ones sit on it, the config carries it, and lowering the floor changes no pole; an
    LSTM network is refused."""
    from rdjax.learn.finetune import FLOOR_EPS, project_decay_floor
    from rdjax.models.registry import merge

    ld = _loaded(*_controller(ModelKind.DEEPONET_LTI))
    poles = lambda l: np.asarray(merge(l.controller.graphdef, l.params["net"]).bank.poles()[0])
    before = poles(ld)
    rate = -np.real(before)  # per sample; initialised log-uniform in [1e-3, 1] + the floor
    floor = float(np.median(rate))
    up = project_decay_floor(ld, floor)
    after = poles(up)
    assert up.config.model.lti_min_decay == floor
    assert merge(up.controller.graphdef, up.params["net"]).bank.min_decay == floor
    fast = rate > floor
    assert 0 < fast.sum() < rate.size
    np.testing.assert_allclose(after[fast], before[fast], rtol=1e-5)
    np.testing.assert_allclose(-np.real(after[~fast]), floor + FLOOR_EPS, rtol=1e-4)
    np.testing.assert_array_equal(np.imag(after), np.imag(before))
    down = project_decay_floor(up, 1e-5)
    np.testing.assert_allclose(poles(down), after, rtol=1e-5)
    # the source is untouched, and the projected controller runs in closed loop
    np.testing.assert_array_equal(poles(ld), before)
    sim = SimConfig(nx=CFG.data.nx, n_cheb=CFG.data.n_cheb, T=0.05, dt_sample=DT)
    lam = chebyshev_lam(jnp.asarray(8.8), X)
    u0 = jnp.sin(jnp.pi * X).at[-1].set(0.0)
    tr = simulate_with_gains(lam, *gains(lam), u0, cfg=sim, controller=up.controller,
                             params=up.params)
    assert np.all(np.isfinite(np.asarray(tr.U)))
    with pytest.raises(UserError, match="applies to a deeponet-lti model"):
        project_decay_floor(_loaded(*_controller()), floor)


@pytest.mark.slow  # default-tier budget: ~20-35 s of its own
def test_decay_scale_multiplies_only_the_bank_log_decay_steps():
    """With lr_decay_scale = 10 the optimiser's updates of bank.log_decay are exactly 10 x
    those with 1 (same gradients, every step), and every other weight's are the same; an LSTM
    network (no bank) is untouched; a scale <= 0 is refused."""
    from rdjax.config import FinetuneConfig
    from rdjax.learn.optim import for_finetuning as make_optimizer

    net = _controller(ModelKind.DEEPONET_LTI)[1]["net"]
    grads = [jax.tree.map(lambda a, i=i: jnp.sin(jnp.arange(a.size, dtype=a.dtype) + i)
                          .reshape(a.shape), net) for i in range(3)]

    def updates(scale):
        tx = make_optimizer(net, FinetuneConfig(steps=30, lr=1e-3, lr_decay_scale=scale))
        opt, out = tx.init(net), []
        for g in grads:
            u, opt = tx.update(g, opt, net)
            out.append(u)
        return out

    n_decay = 0
    for u1, u10 in zip(updates(1.0), updates(10.0), strict=True):
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(u1), jax.tree.leaves(u10),
                                strict=True):
            if "log_decay" in jax.tree_util.keystr(path):
                n_decay += 1
                np.testing.assert_allclose(np.asarray(b), 10.0 * np.asarray(a), rtol=1e-6)
            else:
                np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
    assert n_decay == 3
    assert float(np.max(np.abs(np.asarray(updates(1.0)[2]["bank"]["log_decay"][...])))) > 0
    lstm = _controller()[1]["net"]
    tx = make_optimizer(lstm, FinetuneConfig(lr_decay_scale=10.0))
    g = jax.tree.map(jnp.ones_like, lstm)
    u10, _ = tx.update(g, tx.init(lstm), lstm)
    tx1 = make_optimizer(lstm, FinetuneConfig())
    u1, _ = tx1.update(g, tx1.init(lstm), lstm)
    for a, b in zip(jax.tree.leaves(u1), jax.tree.leaves(u10), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(UserError, match="lr_decay_scale"):
        FinetuneConfig(lr_decay_scale=0.0)


@pytest.mark.parametrize("kind", [
    ModelKind.DEEPONET_LSTM,
    # slow: 20 s; the LTI's closed-loop gradient is checked against finite differences above
    pytest.param(ModelKind.DEEPONET_LTI, marks=pytest.mark.slow)], ids=["lstm", "lti"])
def test_closed_loop_finetuning_lowers_its_objective(kind):
    """A few optimiser steps through the differentiable closed loop lower the closed-loop
    objective of an untrained network on held-out cases (nu = 8.8: open-loop stable)."""
    hist = _finetune_untrained(kind=kind, w_tail=0.0)
    vals = [h["val"] for h in hist]
    assert min(vals[1:]) < 0.5 * vals[0], vals


@pytest.mark.slow  # 14 s; the default objective is tested above
def test_on_policy_tracking_finetune_lowers_its_objective():
    """The on-policy expert term alone (U against the backstepping law on the network's own
    observer state) is minimised by the same loop."""
    hist = _finetune_untrained(w_imit=0.0, w_track=1.0, w_tail=0.0)
    vals = [h["val"] for h in hist]
    assert min(vals[1:]) < 0.5 * vals[0], vals
    assert min(h["val_track_median"] for h in hist[1:]) < 0.7 * hist[0]["val_track_median"]


def test_supervised_term_is_the_teacher_forced_relative_error():
    """w_sup I(E_tf) with E_tf = ||predict(lam, p) - U|| / ||U|| per recorded sequence, the
    network's sequence path in physical units; refused without sequences."""
    from rdjax.config import FinetuneConfig
    from rdjax.learn.finetune import finetune
    from rdjax.learn.finetune_objective import make_supervised_loss

    ctrl, params = _controller()
    lams = np.asarray(chebyshev_lam(jnp.asarray([4.5, 6.5, 8.8]), X))
    u0s = np.repeat(np.sin(np.pi * X)[None], 3, 0)
    lam, p, U = _backstepping_sequences(lams, u0s)
    pred = np.asarray(predict(ctrl.graphdef, params["net"], params["norm"], lam, p))
    E = np.sqrt(np.sum((pred - U) ** 2, -1) / np.sum(U**2, -1))
    for imit, f in (("sq", E**2), ("log", np.log10(E**2))):
        fc = FinetuneConfig(w_sup=2.5, imit=imit)
        v, e = make_supervised_loss(ctrl.graphdef, fc)(params["net"], params["norm"],
                                                       jnp.asarray(lam), jnp.asarray(p),
                                                       jnp.asarray(U))
        np.testing.assert_allclose(np.asarray(e), E, rtol=1e-5)
        assert float(v) == pytest.approx(2.5 * np.mean(f), rel=1e-5), imit
    with pytest.raises(UserError, match="sup_data"):
        finetune(_loaded(ctrl, params), (lams, u0s), (lams, u0s),
                 sim=SIM, fc=FinetuneConfig(steps=1, batch=1, w_sup=1.0))


def test_single_mode_cases_keep_the_norm_on_one_mode():
    """--single-mode F adds round(F N) cases: a training lam, u0 one sine mode carrying its
    case's L2 norm, mode 1 the most frequent (P(k) ~ k^-decay); F < 0 is refused."""
    from rdjax.data.sampling import initial_condition
    from rdjax.learn.finetune import single_mode_cases

    rng = np.random.default_rng(1)
    lams = rng.normal(size=(40, 11))
    coeffs = rng.normal(size=(40, 6)) / np.arange(1, 7) ** 1.5
    lam1, c1 = single_mode_cases(lams, coeffs, 2.5, decay=1.5, seed=0)
    assert lam1.shape == (100, 11) and c1.shape == (100, 6)
    assert np.all(np.count_nonzero(c1, axis=1) == 1)
    rows = [np.flatnonzero((lams == r).all(1)) for r in lam1]
    assert all(len(r) == 1 for r in rows)  # every lam is a training lam
    src = np.concatenate(rows)
    np.testing.assert_allclose(np.linalg.norm(c1, axis=1), np.linalg.norm(coeffs[src], axis=1))
    x = np.linspace(0, 1, 2001)
    l2 = lambda c: np.sqrt(np.trapezoid(initial_condition(c, x) ** 2, x, axis=-1))
    np.testing.assert_allclose(l2(c1), l2(coeffs[src]), rtol=1e-6)
    counts = np.bincount(np.argmax(np.abs(c1), 1), minlength=6)
    assert counts[0] == counts.max() and counts[0] > 30, counts  # P(k=1) = 0.46
    with pytest.raises(UserError, match="single-mode"):
        single_mode_cases(lams, coeffs, -0.1, decay=1.5)


def test_scaled_cases_are_the_same_cases_at_log_uniform_scales():
    """--scale-max S: one copy per case, the same lam and u0 times a factor in [1/S, S],
    log-uniform (the log factors' mean near 0, both ends reached), the same for the same seed;
    S < 1 is refused, and the config refuses it with the field's name."""
    from rdjax.config import FinetuneConfig
    from rdjax.learn.finetune import scaled_cases

    rng = np.random.default_rng(2)
    lams = rng.normal(size=(4000, 5))
    coeffs = rng.normal(size=(4000, 6))
    lam_s, c_s = scaled_cases(lams, coeffs, 10.0, seed=3)
    assert np.array_equal(lam_s, lams)
    f = c_s / coeffs
    assert np.allclose(f, f[:, :1], rtol=1e-12)  # one factor per case
    lf = np.log10(f[:, 0])
    assert lf.min() >= -1 and lf.max() <= 1 and lf.min() < -0.99 and lf.max() > 0.99
    assert abs(lf.mean()) < 0.05 and abs(np.mean(np.abs(lf)) - 0.5) < 0.03  # uniform in log
    assert np.array_equal(scaled_cases(lams, coeffs, 10.0, seed=3)[1], c_s)
    assert not np.array_equal(scaled_cases(lams, coeffs, 10.0, seed=4)[1], c_s)
    with pytest.raises(UserError, match="scale range"):
        scaled_cases(lams, coeffs, 0.5)
    with pytest.raises(UserError, match="finetune.scale_max"):
        FinetuneConfig(scale_max=0.9)


def test_blend_interpolates_every_weight_and_refuses_other_networks():
    """blend(a, b, alpha) = (1 - alpha) a + alpha b leaf by leaf, in the leaves' dtype; a
    network of another structure is refused."""
    from rdjax.learn.finetune import blend

    (_, pa), (_, pb) = _controller(seed=0), _controller(seed=1)
    a, b = pa["net"], pb["net"]
    for alpha in (0.0, 0.25, 1.0):
        m = blend(a, b, alpha)
        for x, y, z in zip(*(jax.tree.leaves(t) for t in (a, b, m)), strict=True):
            assert z.dtype == x.dtype
            np.testing.assert_allclose(np.asarray(z), (1 - alpha) * np.asarray(x)
                                       + alpha * np.asarray(y), rtol=1e-6, atol=1e-7)
    _, pd = _controller(kind=ModelKind.DEEPONET)
    with pytest.raises(UserError, match="cannot be blended"):
        blend(a, pd["net"], 0.5)


def test_average_is_the_leafwise_mean_and_refuses_other_networks():
    """average([a, b]) = blend(a, b, 1/2); average([a, b, c]) = (a + b + c) / 3 leaf by leaf
    in the leaves' dtype; a network of another structure is refused."""
    from rdjax.learn.finetune import average, blend

    a, b, c = (_controller(seed=s)[1]["net"] for s in (0, 1, 2))
    for x, y in zip(*(jax.tree.leaves(t) for t in (average([a, b]), blend(a, b, 0.5))),
                    strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    m = average([a, b, c])
    for x, y, z, w in zip(*(jax.tree.leaves(t) for t in (a, b, c, m)), strict=True):
        assert w.dtype == x.dtype
        np.testing.assert_allclose(np.asarray(w), (np.asarray(x, np.float64) + np.asarray(y)
                                                   + np.asarray(z)) / 3, rtol=1e-6, atol=1e-7)
    assert not all(np.allclose(np.asarray(w), np.asarray(x))
                   for w, x in zip(jax.tree.leaves(m), jax.tree.leaves(a), strict=True))
    _, pd = _controller(kind=ModelKind.DEEPONET)
    with pytest.raises(UserError, match="cannot be blended"):
        average([a, pd["net"]])


@pytest.mark.slow  # default-tier budget: ~20-35 s of its own
def test_supervised_finetune_lowers_the_teacher_forced_error():
    """With the supervised term alone, the fine-tuning loop fits the recorded sequences:
    the validation E_tf of an untrained network falls."""
    hist = _finetune_untrained(sup=True, w_imit=0.0, w_tail=0.0, w_sup=1.0)
    e = [h["val_E_tf_median"] for h in hist]
    assert min(e[1:]) < 0.5 * e[0], e


def test_finetune_imitation_terms_are_the_stated_functions_of_E_U():
    """I(E_U) is E_U^2, E_U or log10 E_U^2 of the same trapezoid E_U, and the tail term is
    added unchanged; an unknown choice is refused."""
    from rdjax.config import FinetuneConfig
    from rdjax.errors import UserError
    from rdjax.learn.finetune_objective import _objective

    t = np.linspace(0.0, 1.0, 101)
    U_bs = jnp.asarray(np.exp(-5 * t) * 3.0)
    U = U_bs * 1.1 + 0.01  # E_U = ||0.1 U_bs + 0.01|| / ||U_bs||
    l2 = jnp.asarray(np.exp(-2 * t))
    dt = t[1] - t[0]
    trap = lambda f: dt * (np.sum(f) - 0.5 * (f[0] + f[-1]))
    E = np.sqrt(trap(np.asarray(U - U_bs) ** 2) / trap(np.asarray(U_bs) ** 2))
    want = {"sq": E**2, "abs": E, "log": np.log10(E**2)}
    for imit, w in want.items():
        fc = FinetuneConfig(imit=imit, w_tail=0.0)
        tot, aux = _objective(U, l2, U, U_bs, l2, dt, fc)
        assert float(tot) == pytest.approx(w, rel=1e-9), imit
        assert float(aux["E_U"]) == pytest.approx(E, rel=1e-9)
        tot_tail, _ = _objective(U, l2, U, U_bs, l2, dt, FinetuneConfig(imit=imit, w_tail=0.5))
        tail = trap(np.asarray(l2[50:]) ** 2) / trap(np.asarray(l2) ** 2)  # l2 over t >= T/2
        assert float(tot_tail) - float(tot) == pytest.approx(0.5 * np.log10(tail), rel=1e-6)
    # tail_ref="bs": the late energy against backstepping's own late energy, log10(r + 1)
    l2_bs = 0.3 * l2**2
    fc = FinetuneConfig(w_tail=0.5, tail_ref="bs")
    tot_bs, aux = _objective(U, l2, U, U_bs, l2_bs, dt, fc)
    r = trap(np.asarray(l2[50:]) ** 2) / trap(np.asarray(l2_bs[50:]) ** 2)
    assert float(aux["tail"]) == pytest.approx(r, rel=1e-9)
    assert float(tot_bs) - E**2 == pytest.approx(0.5 * np.log10(r + 1), rel=1e-6)
    # tail_from: the window [tail_from T, T]
    fc = FinetuneConfig(imit="sq", w_tail=0.5, tail_from=0.75)
    tot_75, aux = _objective(U, l2, U, U_bs, l2, dt, fc)
    tail = trap(np.asarray(l2[75:]) ** 2) / trap(np.asarray(l2) ** 2)
    assert float(aux["tail"]) == pytest.approx(tail, rel=1e-9)
    assert float(tot_75) - E**2 == pytest.approx(0.5 * np.log10(tail), rel=1e-6)
    with pytest.raises(UserError, match="tail_from"):
        FinetuneConfig(tail_from=1.0)
    with pytest.raises(UserError, match="tail_ref"):
        FinetuneConfig(tail_ref="late")
    with pytest.raises(UserError, match="imit must be one of"):
        FinetuneConfig(imit="cube")


def test_eval_roles_take_only_their_kind_of_model(trained, tmp_path):
    """An LSTM given the role lti (or an LTI given mod) would be labelled as the other model in
    every table and figure: refused with the role to use instead."""
    from rdjax.eval.controllers import load_controllers

    with pytest.raises(UserError, match="holds a deeponet-lstm model, not a deeponet-lti one"):
        load_controllers(tmp_path, [f"lti={trained['deeponet-lstm']}"])
    with pytest.raises(UserError, match="evaluate it as lti=DIR or lti-finetuned=DIR"):
        load_controllers(tmp_path, [f"mod={trained['deeponet-lti']}"])
    found, _ = load_controllers(tmp_path, [f"lti={trained['deeponet-lti']}",
                                           f"mod={trained['deeponet-lstm']}"])
    assert found["lti"][1].kind is ModelKind.DEEPONET_LTI
    assert found["mod"][1].kind is ModelKind.DEEPONET_LSTM


@pytest.mark.parametrize("end_frac", [0.05, 0.0])
def test_finetuning_steps_follow_warmup_then_cosine_to_lr_end_frac(end_frac):
    """A constant gradient makes Adam's bias-corrected step exactly the schedule's lr_t: zero at
    step 0, lr at the end of the warm-up (steps // 10), lr_end_frac x lr at the last step and
    halfway between at the cosine's midpoint."""
    from rdjax.config import FinetuneConfig
    from rdjax.learn.optim import for_finetuning

    net = {"w": jnp.zeros((3,), jnp.float32)}
    fc = FinetuneConfig(steps=200, lr=1e-3, lr_end_frac=end_frac)
    tx = for_finetuning(net, fc)
    opt, g, steps = tx.init(net), {"w": jnp.full((3,), 0.1, jnp.float32)}, []
    for _ in range(fc.steps + 1):
        u, opt = tx.update(g, opt, net)
        steps.append(-float(u["w"][0]))
    warm = fc.steps // 10
    np.testing.assert_allclose(steps[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(steps[warm], fc.lr, rtol=1e-4)
    np.testing.assert_allclose(steps[(warm + fc.steps) // 2], fc.lr * (1 + end_frac) / 2,
                               rtol=1e-3)
    np.testing.assert_allclose(steps[fc.steps], fc.lr * end_frac, rtol=1e-3, atol=1e-9)
