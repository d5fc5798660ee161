"""Training: loss formulas, normaliser, data handling, learning, checkpoints, resume, NaN guard,
mismatch refusal, data parallelism, CLI."""

import functools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rdjax.learn.supervised as supervised
from rdjax.cli import main
from rdjax.config import get_config, replace, to_dict
from rdjax.data.excitation import excitation_sequences
from rdjax.data.sequences import ClosedLoopCases, lam_groups, subsample
from rdjax.errors import UserError
from rdjax.eval.validation import make_closed_loop_eval
from rdjax.learn.augment import mix_batch, scale_batch
from rdjax.learn.losses import early_weight, late_weight, loss_terms, loss_weights, seq_weights
from rdjax.learn.optim import for_training
from rdjax.learn.sharding import data_mesh
from rdjax.learn.steps import make_steps
from rdjax.learn.supervised import train_model
from rdjax.models.checkpoint import (
    CHECKPOINT_FORMAT,
    check_config,
    checkpoint_manager,
    find_checkpoint_root,
    model_dir,
    read_meta,
    restore_checkpoint,
    save_checkpoint,
    stored_config,
)
from rdjax.models.normaliser import Normaliser, NormSeq, fit_normaliser, normalise, time_weight
from rdjax.models.registry import LossKind, ModelKind, init_params, loss_kind
from rdjax.numerics.compensator import apply_operator, observer_operator
from rdjax.numerics.families import chebyshev_lam, sine_series
from rdjax.numerics.kernels import gains
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_batch_jit, simulate_with_gains

REPO = Path(__file__).resolve().parents[2]


def tiny_cfg(**train):
    cfg = get_config("tiny")
    return replace(cfg, train=replace(cfg.train, **train)) if train else cfg


@functools.lru_cache(maxsize=4)
def _simulated(cfg, n_lam, n_ic, seed):
    d = cfg.data
    rng = np.random.default_rng(seed)
    x = np.linspace(0, 1, d.nx)
    lams = np.asarray(chebyshev_lam(rng.uniform(4, 9, n_lam), x))
    a = rng.normal(size=(n_lam, n_ic, 4)) / np.arange(1, 5) ** 1.5
    u0 = np.array(sine_series(a, x))
    u0[..., 0] = u0[..., -1] = 0.0
    sim = SimConfig(nx=d.nx, n_cheb=d.n_cheb, T=d.T, dt_sample=d.dt_sample)
    tr, k1, g1 = simulate_batch_jit(jnp.asarray(lams), jnp.asarray(u0), cfg=sim,
                                    controller=BACKSTEPPING)
    rep = lambda a: np.repeat(np.asarray(a)[:, None], n_ic, 1).reshape(n_lam * n_ic, -1)
    flat = lambda a: np.asarray(a).reshape(n_lam * n_ic, -1)
    return rep(lams), flat(tr.p), flat(tr.U), flat(u0), rep(k1), rep(g1)


def make_sequences(cfg, n_lam=6, n_ic=2, seed=0):
    """Closed-loop backstepping data (lam, p, U) on cfg's grid (cached: treat as read-only)."""
    return _simulated(cfg, n_lam, n_ic, seed)[:3]


def closed_loop_cases(cfg, sel, n_lam=8, n_ic=2, seed=0):
    lam, _, U, u0, k1, g1 = _simulated(cfg, n_lam, n_ic, seed)
    return ClosedLoopCases(lam[sel], k1[sel], g1[sel], u0[sel], U[sel])


@pytest.fixture(scope="module")
def tiny_data():
    cfg = tiny_cfg()
    lam, p, U = make_sequences(cfg, n_lam=8, n_ic=2)
    s, h = cfg.train.stride, cfg.train.hold_mean
    return {
        "train": subsample(lam[:12], p[:12], U[:12], stride=s, hold_mean=h),
        "val": subsample(lam[12:], p[12:], U[12:], stride=s, hold_mean=h),
    }


# ----------------------------------------------------------------------------- losses


def test_loss_terms_against_hand_values():
    pred = np.array([[1.0, 2.0, 4.0], [9.0, 9.0, 9.0]])
    target = np.array([[0.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
    w = np.array([1.0, 0.0])  # the second sequence is padding
    t = loss_terms(pred, target, w, alpha=0.5, beta=0.1)
    mse = (1 + 0 + 4) / 3
    du = (1**2 + 2**2) / 2
    amp = (1 + 4 + 16) / 3
    assert float(t["mse"]) == pytest.approx(mse)
    assert float(t["du"]) == pytest.approx(du)
    assert float(t["amp"]) == pytest.approx(amp)
    assert float(t["total"]) == pytest.approx(mse + 0.5 * du + 0.1 * amp)
    # unweighted over two sequences: plain means over sequences and samples
    t2 = loss_terms(pred, target)
    assert float(t2["mse"]) == pytest.approx((5 / 3 + 81) / 2)
    assert float(t2["du"]) == pytest.approx(du / 2)
    assert float(t2["total"]) == float(t2["mse"])  # MSE model: alpha = beta = 0


def test_relative_sequence_weights():
    U = np.array([[1.0, -1.0], [10.0, 10.0]])
    np.testing.assert_array_equal(seq_weights(U, 0.0), [1.0, 1.0])
    w = seq_weights(U, 1.0, eps=0.0)
    np.testing.assert_allclose(w, [1.0, 0.01])
    pred = U * 1.1  # 10% relative error on both: equal weighted contributions
    per = np.mean((pred - U) ** 2, axis=1) * w
    assert per[0] == pytest.approx(per[1])


def test_late_weight_grows_as_exp_2rt_to_its_cap_with_mean_1():
    w = late_weight(2001, 1e-3, rate=5.0, cap=1e3)
    assert abs(float(np.mean(w)) - 1.0) < 1e-6
    assert w[500] / w[0] == pytest.approx(np.exp(5.0), rel=1e-5)  # t = 0.5 s
    assert w[-1] / w[0] == pytest.approx(1e3, rel=1e-5) and np.all(np.diff(w) >= 0)
    np.testing.assert_array_equal(late_weight(5, 0.01, rate=0.0, cap=1e3), 1.0)


def test_early_weight():
    w = early_weight(101, 0.01, a=9.0, tau=0.1)
    assert w.mean() == pytest.approx(1.0, rel=1e-6)
    assert w[0] / w[-1] == pytest.approx((1 + 9) / (1 + 9 * np.exp(-10)), rel=1e-5)
    np.testing.assert_array_equal(early_weight(5, 0.01, a=0.0, tau=0.1), 1.0)


def test_loss_weights_by_kind():
    cfg = get_config("paper")
    assert loss_weights(cfg, LossKind.MSE) == (0.0, 0.0)
    assert loss_weights(cfg, LossKind.MOD) == (5e-3, 1e-7)
    with pytest.raises(UserError, match="unknown loss"):
        loss_kind("l1")


# ----------------------------------------------------------------------------- normaliser


def test_normaliser_statistics_and_round_trip(tiny_data):
    tr = tiny_data["train"]
    nrm = fit_normaliser(tr.lam, tr.p, tr.U, n_sensors=21, dt=0.01, floor=1e-3)
    n = normalise(nrm, tr)
    assert n.lam.dtype == n.p.dtype == n.U.dtype == np.float32
    assert np.sqrt(np.mean(n.p.astype(np.float64) ** 2)) == pytest.approx(1.0, rel=1e-5)
    assert np.sqrt(np.mean(n.U.astype(np.float64) ** 2)) == pytest.approx(1.0, rel=1e-5)
    assert np.mean(n.lam, axis=0) == pytest.approx(0.0, abs=1e-5)
    j = np.arange(tr.U.shape[1])
    back = np.asarray(nrm.U_inv(nrm.U(tr.U, j), j))
    np.testing.assert_allclose(back, tr.U, rtol=1e-6, atol=1e-12)
    again = Normaliser.from_json(json.loads(json.dumps(nrm.to_json())))
    for a, b in zip(again, nrm, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(UserError, match="incomplete"):
        Normaliser.from_json({"lam_mean": [0.0]})


def test_time_weight():
    t = np.arange(101) * 0.01
    p = np.exp(-10 * t)[None] * np.array([[1.0], [-2.0]])
    np.testing.assert_array_equal(time_weight(p, floor=1.0), 0.0)  # paper: plain scalar
    lw = time_weight(p, floor=1e-3)
    assert lw[0] == 0.0
    np.testing.assert_allclose(lw[:60], 10 * t[:60], atol=1e-12)  # undoes the decay ...
    np.testing.assert_allclose(lw[-1], np.log(1e3), rtol=1e-12)  # ... down to the floor
    with pytest.raises(UserError, match="norm_floor"):
        time_weight(p, floor=0.0)


# ----------------------------------------------------------------------------- data


def test_subsample_and_hold_mean():
    lam = np.zeros((1, 5))
    p = np.arange(7.0)[None]
    U = np.array([[0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0]])
    s = subsample(lam, p, U, stride=3)
    np.testing.assert_array_equal(s.p, [[0.0, 3.0, 6.0]])
    np.testing.assert_array_equal(s.U, [[0.0, 6.0, 12.0]])
    h = subsample(lam, p, U, stride=3, hold_mean=True)
    np.testing.assert_array_equal(h.U, [[2.0, 8.0, 12.0]])  # means over [t_j, t_j+1)
    with pytest.raises(UserError, match="does not divide"):
        subsample(lam, p, U, stride=4)
    U2 = U.copy()
    U2[0, 3] = np.nan
    with pytest.raises(UserError, match="non-finite U"):
        subsample(lam, p, U2, stride=3)


def test_subsample_lead_targets_ahead_of_the_sample():
    """lead=f targets U(t_j + f dt): exact for U linear in t, linear interpolation between the
    data's samples (error h^2 U''/8 at mid-interval), U(T) past the end; it takes precedence
    over hold_mean."""
    lam = np.zeros((1, 5))
    t = np.arange(7.0)
    for stride, lead in ((1, 0.5), (3, 0.5), (2, 0.25)):
        s = subsample(lam, t[None], 2.0 * t[None], stride=stride, lead=lead, hold_mean=True)
        tj = t[::stride]
        want = 2.0 * np.minimum(tj + lead * stride, t[-1])
        np.testing.assert_allclose(s.U[0], want, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(s.p[0], tj)  # measurements stay at the samples
    q = subsample(lam, t[None], (t**2)[None], stride=1, lead=0.5)
    np.testing.assert_allclose(q.U[0, :-1] - (t[:-1] + 0.5) ** 2, 0.25, atol=1e-12)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(UserError, match="train.lead must be in"):
            subsample(lam, t[None], t[None], stride=1, lead=bad)


def test_check_config_reads_a_missing_field_as_its_default():
    """A checkpoint written before train.lead existed has lead 0 (its targets were U(t_j))."""
    from rdjax.config import to_dict

    cfg = get_config("tiny")
    stored = to_dict(cfg)
    del stored["train"]["lead"]
    check_config(stored, cfg, what="m")
    with pytest.raises(UserError, match="lead"):
        check_config(stored, replace(cfg, train=replace(cfg.train, lead=0.5)), what="m")


def test_mixing_is_exact_superposition():
    rng = np.random.default_rng(0)
    lam = np.repeat(rng.normal(size=(3, 4)), 2, axis=0)  # 3 lam x 2 sequences each
    groups = lam_groups(lam)
    assert [list(g) for g in groups] == [[0, 1], [0, 1], [2, 3], [2, 3], [4, 5], [4, 5]]
    data = NormSeq(lam.astype(np.float32), rng.normal(size=(6, 9)).astype(np.float32),
                     rng.normal(size=(6, 9)).astype(np.float32))
    r1, r2 = np.random.default_rng(7), np.random.default_rng(7)
    lb, pb, Ub = mix_batch(r1, np.array([2, 5]), data, groups, prob=1.0)
    for b, i in enumerate([2, 5]):
        m = groups[i]
        r2.random()
        c = r2.normal(size=len(m)) / np.sqrt(len(m))
        np.testing.assert_allclose(pb[b], c @ data.p[m], rtol=1e-6)
        np.testing.assert_allclose(Ub[b], c @ data.U[m], rtol=1e-6)
        np.testing.assert_array_equal(lb[b], data.lam[i])
    _, p0, U0 = mix_batch(r1, np.array([2, 5]), data, groups, prob=0.0)
    np.testing.assert_array_equal(p0, data.p[[2, 5]])


def test_scale_batch_scales_each_pair_by_one_factor_in_range():
    """Amplitude augmentation: (c p_b, c U_b) with one c per sequence, log-uniform in
    [1/s, s]; s = 1 leaves the batch (and the random stream) untouched."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(400, 7)).astype(np.float32) + 3.0
    U = rng.normal(size=(400, 7)).astype(np.float32) - 2.0
    ps, Us = scale_batch(np.random.default_rng(1), p, U, 4.0)
    c_p, c_U = ps / p, Us / U
    np.testing.assert_allclose(c_p, c_p[:, :1] * np.ones((1, 7)), rtol=1e-5)
    np.testing.assert_allclose(c_U, c_p, rtol=1e-5)
    c = c_p[:, 0]
    assert c.min() >= 0.25 - 1e-6 and c.max() <= 4.0 + 1e-6
    # log-uniform: a quarter of the mass on each of [1/4,1/2], [1/2,1], [1,2], [2,4]
    counts = np.histogram(np.log2(c), bins=[-2, -1, 0, 1, 2])[0]
    assert np.all(np.abs(counts - 100) < 40), counts
    r = np.random.default_rng(3)
    p1, U1 = scale_batch(r, p, U, 1.0)
    assert p1 is p and U1 is U and r.random() == np.random.default_rng(3).random()


def test_scale_max_below_one_is_refused(tmp_path):
    with pytest.raises(UserError, match="scale_max"):
        train_model(tiny_cfg(scale_max=0.5), workdir=tmp_path, kind="deeponet-lstm", loss="mod")


# ----------------------------------------------------------------------------- excitation data


@pytest.mark.slow
def test_observer_operator_reproduces_backstepping():
    """T[lam, p] evaluated on a backstepping loop's own p gives back its U."""
    cfg = tiny_cfg()
    d = cfg.data
    x = np.linspace(0, 1, d.nx)
    lam = chebyshev_lam(6.5, x)
    k1, g1 = gains(lam)
    sim = SimConfig(nx=d.nx, n_cheb=d.n_cheb, T=d.T, dt_sample=d.dt_sample)
    tr = simulate_with_gains(lam, k1, g1, jnp.asarray(np.sin(np.pi * x)), cfg=sim,
                             controller=BACKSTEPPING)
    op = observer_operator(lam, k1, g1, nx=d.nx, n_cheb=d.n_cheb, dt=d.dt_sample)
    U = np.asarray(apply_operator(op, tr.p))
    assert np.linalg.norm(U - tr.U) / np.linalg.norm(tr.U) < 1e-3
    # linear in p
    U2 = np.asarray(apply_operator(op, 2.0 * tr.p - 0.5 * tr.U))
    U3 = np.asarray(apply_operator(op, tr.U))
    np.testing.assert_allclose(U2, 2 * U - 0.5 * U3, rtol=1e-9, atol=1e-9)


@pytest.mark.slow
def test_excitation_sequences(tiny_data):
    cfg = tiny_cfg(excite_per_lam=2, excite_sigma=(1.0, 1.0))
    lams = np.unique(tiny_data["train"].lam, axis=0)[:2]
    ex = excitation_sequences(cfg, np.repeat(lams, 3, axis=0), key=jax.random.key(1),
                                per_lam=2)
    n_t = int(round(cfg.data.T / cfg.data.dt_sample)) + 1
    assert ex.p.shape == ex.U.shape == (4, n_t) and ex.lam.shape == (4, cfg.data.nx)
    assert np.all(np.isfinite(ex.p)) and np.all(np.isfinite(ex.U))
    again = excitation_sequences(cfg, lams, key=jax.random.key(1), per_lam=2)
    np.testing.assert_array_equal(again.p, ex.p)  # deterministic in the key
    # labels are the operator applied to the disturbed loop's own measurements
    d = cfg.data
    k1, g1 = gains(jnp.asarray(ex.lam[0]))
    op = observer_operator(jnp.asarray(ex.lam[0]), k1, g1, nx=d.nx, n_cheb=d.n_cheb,
                             dt=d.dt_sample)
    np.testing.assert_allclose(np.asarray(apply_operator(op, jnp.asarray(ex.p[0]))), ex.U[0])


# ----------------------------------------------------------------------------- learning


def test_a_few_hundred_steps_lower_the_loss(tiny_data):
    cfg = tiny_cfg()
    tr = tiny_data["train"]
    nrm = fit_normaliser(tr.lam, tr.p, tr.U, n_sensors=cfg.model.n_sensors, dt=0.01,
                           floor=cfg.train.norm_floor)
    n = normalise(nrm, tr)
    g, params = init_params(cfg.model, "deeponet-lstm", key=jax.random.key(0))
    tx, _ = for_training(replace(cfg.train, lr=3e-3), 200, 1)
    opt = jax.jit(tx.init)(params)
    mesh = data_mesh()
    step, ev = make_steps(g, tx, alpha=0.0, beta=0.0, mesh=mesh)
    w = np.ones(n.p.shape[0], np.float32)
    before = float(ev(params, n.lam, n.p, n.U, w)["mse"])
    for _ in range(200):
        params, opt, terms = step(params, opt, n.lam, n.p, n.U, w)
    after = float(ev(params, n.lam, n.p, n.U, w)["mse"])
    assert after < 0.1 * before, (before, after)


# ----------------------------------------------------------------------------- checkpoints


def _params_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


def test_checkpoint_round_trip(tmp_path):
    cfg = tiny_cfg()
    g, params = init_params(cfg.model, "deeponet-lstm", key=jax.random.key(3))
    tx, _ = for_training(cfg.train, 4, 2)

    @jax.jit
    def opt_after_one_update(params):
        opt = tx.init(params)
        return tx.update(jax.tree.map(jnp.ones_like, params), opt, params)[1]

    opt = opt_after_one_update(params)  # a non-trivial optimiser state
    nrm = Normaliser(*(jnp.asarray(v, jnp.float64) for v in
                         (np.arange(21.0), 2.0, 3.0, 4.0, np.linspace(0, 1, 6), 0.01)))
    meta = {"format": CHECKPOINT_FORMAT, "model": "deeponet-lstm", "loss": "mse", "epoch": 5,
            "step": 17, "normaliser": nrm.to_json(), "config": to_dict(cfg)}
    root = tmp_path / "checkpoints"
    mngr = checkpoint_manager(root / "best", create=True)
    save_checkpoint(mngr, 5, params, opt, meta)
    mngr.close()
    r = restore_checkpoint(root, "best", opt_template=opt)
    assert _params_equal(r.params, params)
    assert jax.tree.structure(r.opt_state) == jax.tree.structure(opt)
    assert _params_equal(r.opt_state, opt)
    assert r.meta["epoch"] == 5 and r.step == 5
    back = Normaliser.from_json(r.meta["normaliser"])
    np.testing.assert_array_equal(np.asarray(back.log_w), np.linspace(0, 1, 6))


def test_stored_config_of_an_older_checkpoint():
    d = to_dict(tiny_cfg())
    del d["model"]["zero_preserving"]  # written before the option existed
    assert stored_config({"config": d}).model.zero_preserving is False
    assert stored_config({"config": to_dict(tiny_cfg())}) == tiny_cfg()


def test_train_writes_layout_and_resumes_like_uninterrupted(tmp_path, tiny_data):
    cfg = tiny_cfg(epochs=4, full_every=2, prefix_frac=0.5)  # prefix steps included
    full = train_model(cfg, workdir=tmp_path / "a", loss="mod", data=tiny_data)
    mdir = full.model_dir
    assert mdir == tmp_path / "a" / "models" / "deeponet-lstm-mod"
    assert (mdir / "checkpoints" / "best").is_dir() and (mdir / "checkpoints" / "latest").is_dir()
    hist = [json.loads(s) for s in (mdir / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in hist] == [1, 2, 3, 4]
    assert {"train_loss", "val_loss", "lr", "seconds"} <= set(hist[0])

    class Kill(Exception):
        pass

    def kill_after_2(event, info):
        if event == "epoch" and info["epoch"] == 2:
            raise Kill

    with pytest.raises(Kill):
        train_model(cfg, workdir=tmp_path / "b", loss="mod", data=tiny_data,
                      callback=kill_after_2)
    res = train_model(cfg, workdir=tmp_path / "b", loss="mod", data=tiny_data)
    assert res.resumed_from == 2 and res.epochs_done == 4
    hist_b = [json.loads(s) for s in (res.model_dir / "history.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in hist_b] == [1, 2, 3, 4]
    for ha, hb in zip(hist, hist_b, strict=True):
        assert ha["train_loss"] == pytest.approx(hb["train_loss"], rel=1e-6)
        assert ha["val_loss"] == pytest.approx(hb["val_loss"], rel=1e-6)
    ra = restore_checkpoint(mdir / "checkpoints", "latest")
    rb = restore_checkpoint(res.model_dir / "checkpoints", "latest")
    la, lb = jax.tree.leaves(ra.params), jax.tree.leaves(rb.params)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    best = restore_checkpoint(mdir / "checkpoints", "best")
    assert best.meta["epoch"] == full.best_epoch
    assert best.meta["val_loss"] == pytest.approx(min(h["val_loss"] for h in hist))
    # a finished run reruns as a no-op
    again = train_model(cfg, workdir=tmp_path / "a", loss="mod", data=tiny_data)
    assert again.resumed_from == 4 and len(again.history) == 4


@pytest.mark.slow
def test_closed_loop_validation_selects_the_best_checkpoint(tmp_path, tiny_data):
    cfg = tiny_cfg(epochs=3, cl_val_every=1)
    data = dict(tiny_data, closed_loop=closed_loop_cases(tiny_cfg(), slice(12, 16)))
    res = train_model(cfg, workdir=tmp_path, data=data)
    scores = [h["cl_score"] for h in res.history]
    assert len(scores) == 3 and all(np.isfinite(scores))
    assert res.best_epoch == 1 + int(np.argmin(scores))
    best = restore_checkpoint(res.model_dir / "checkpoints", "best")
    assert best.meta["epoch"] == res.best_epoch
    # the score is the evaluation stage's E_U: check one case by hand
    from rdjax.models.controller import load_neural_controller

    ld = load_neural_controller(res.model_dir, which="latest")
    c = data["closed_loop"]
    d = cfg.data
    sim = SimConfig(nx=d.nx, n_cheb=d.n_cheb, T=d.T, dt_sample=d.dt_sample,
                    control_every=cfg.train.stride)
    tr = simulate_with_gains(*(jnp.asarray(a[0]) for a in c[:4]), cfg=sim,
                             controller=ld.controller, params=ld.params)
    # the evaluation's E_U: the trapezoid rule in t (rdjax.eval.metrics), here by numpy
    U, U_ref = np.asarray(tr.U), np.asarray(c.U[0])
    E_U = float(np.sqrt(np.trapezoid((U - U_ref) ** 2) / np.trapezoid(U_ref**2)))
    ev = make_closed_loop_eval(ld.controller.graphdef, cfg, ld.params["norm"],
                                 ModelKind.DEEPONET_LSTM)
    got, _ = ev(ld.params["net"], ClosedLoopCases(*(jnp.asarray(a) for a in c)))
    assert float(got[0]) == pytest.approx(E_U, rel=1e-6)


@pytest.fixture(scope="module")
def trained_mse(tmp_path_factory, tiny_data):
    """A 2-epoch tiny MSE model (copy it before changing it)."""
    wd = tmp_path_factory.mktemp("trained")
    train_model(tiny_cfg(epochs=2), workdir=wd, data=tiny_data)
    return wd


def _copy_of(src, dst):
    import shutil

    shutil.copytree(src, dst, dirs_exist_ok=True)
    return dst


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, tiny_data, monkeypatch,
                                                        trained_mse):
    _copy_of(trained_mse, tmp_path)
    good = restore_checkpoint(model_dir(tmp_path, "deeponet-lstm", "mse") / "checkpoints",
                                "latest")
    real = loss_terms

    def poisoned(pred, target, w=None, **kw):
        out = real(pred, target, w, **kw)
        return {k: v * jnp.nan for k, v in out.items()}

    monkeypatch.setattr(supervised, "loss_terms", poisoned)
    with pytest.raises(UserError, match=r"loss became nan in epoch 3.*epoch 2"):
        train_model(tiny_cfg(epochs=4), workdir=tmp_path, data=tiny_data)
    monkeypatch.undo()
    root = model_dir(tmp_path, "deeponet-lstm", "mse") / "checkpoints"
    after = restore_checkpoint(root, "latest")
    assert after.meta["epoch"] == 2
    assert _params_equal(after.params, good.params)
    hist = (root.parent / "history.jsonl").read_text().splitlines()
    assert len(hist) == 2


def test_mismatched_or_corrupt_checkpoint_is_refused(tmp_path, tiny_data, trained_mse):
    cfg = tiny_cfg(epochs=2)
    _copy_of(trained_mse, tmp_path)
    bigger = replace(cfg, model=replace(cfg.model, lstm_hidden=cfg.model.lstm_hidden + 1))
    with pytest.raises(UserError, match="lstm_hidden"):
        train_model(bigger, workdir=tmp_path, data=tiny_data)
    other_stride = replace(cfg, train=replace(cfg.train, stride=5))
    with pytest.raises(UserError, match="do not fit the config"):  # data at stride 10
        train_model(other_stride, workdir=tmp_path, data=tiny_data)
    lam, p, U = make_sequences(tiny_cfg(), n_lam=8, n_ic=2)
    at5 = {"train": subsample(lam[:12], p[:12], U[:12], stride=5),
           "val": subsample(lam[12:], p[12:], U[12:], stride=5)}
    with pytest.raises(UserError, match="stride"):  # data fit, the checkpoint does not
        train_model(other_stride, workdir=tmp_path, data=at5)
    root = model_dir(tmp_path, "deeponet-lstm", "mse") / "checkpoints"
    # damage every stored array file of the best checkpoint
    step_dir = next((root / "best").iterdir())
    for f in (step_dir / "params").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and f.parent.name == "d":
            f.write_bytes(b"garbage" * 10)
    with pytest.raises(UserError, match="corrupt"):
        restore_checkpoint(root, "best")
    (step_dir / "_CHECKPOINT_METADATA").unlink(missing_ok=True)
    (step_dir / "meta" / "metadata").write_text("{not json")
    with pytest.raises(UserError, match="corrupt|unreadable|not an rdjax"):
        read_meta(root, "best")
    with pytest.raises(UserError, match="no rdjax checkpoints"):
        find_checkpoint_root(tmp_path)


# ----------------------------------------------------------------------------- devices


@pytest.mark.slow
def test_data_parallel_two_devices_matches_one(tmp_path, tiny_data):
    """Batch sharded over 2 forced host devices: the same losses as on one device."""
    np.savez(tmp_path / "d.npz", **{f"{s}_{k}": getattr(tiny_data[s], k)
                                    for s in ("train", "val") for k in ("lam", "p", "U")})
    script = textwrap.dedent(
        """
        import json, sys, numpy as np, jax
        from rdjax.data.sequences import Sequences
        from rdjax.learn.supervised import train_model
        from rdjax.config import get_config, replace
        assert len(jax.devices()) == 2, jax.devices()
        z = np.load(sys.argv[1] + "/d.npz")
        data = {s: Sequences(z[s + "_lam"], z[s + "_p"], z[s + "_U"]) for s in ("train", "val")}
        cfg = get_config("tiny")
        cfg = replace(cfg, train=replace(cfg.train, epochs=2, batch_size=4))
        out = {}
        for n in (1, 2):
            r = train_model(cfg, workdir=sys.argv[1] + f"/d{n}", data=data,
                            devices=jax.devices()[:n])
            out[n] = [(h["train_loss"], h["val_loss"]) for h in r.history]
        print(json.dumps(out))
        """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu", PJRT_NPROC=str((os.cpu_count() or 1) + 2))
    r = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True,
                       text=True, env=env, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(np.array(out["2"]), np.array(out["1"]), rtol=2e-5)


# ----------------------------------------------------------------------------- CLI


def test_cli_train_writes_history_plot_and_resumes(tmp_path, tiny_data, monkeypatch, capsys):
    (tmp_path / "data").mkdir()
    monkeypatch.setattr(supervised, "load_sequences", lambda workdir, cfg, s: tiny_data[s])
    args = ["train", "--config", "tiny", "--loss", "mse", "--workdir", str(tmp_path),
            "--epochs", "2", "--no-progress"]
    assert main(args) == 0
    mdir = tmp_path / "models" / "deeponet-lstm-mse"
    assert (mdir / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len((mdir / "history.jsonl").read_text().splitlines()) == 2
    assert "best validation loss" in capsys.readouterr().out
    assert main(args) == 0  # rerun: resumes from the latest checkpoint, nothing left to do
    assert "already trained to epoch 2" in capsys.readouterr().out
    assert len((mdir / "history.jsonl").read_text().splitlines()) == 2


def test_cli_train_bad_input(tmp_path, capsys):
    assert main(["train", "--config", "tiny", "--workdir", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no data set" in err and err.count("\n") == 1
    with pytest.raises(SystemExit):
        main(["train", "--config", "tiny", "--loss", "l1"])
    (tmp_path / "data").mkdir()
    assert main(["train", "--config", "tiny", "--workdir", str(tmp_path), "--epochs", "0"]) == 2
