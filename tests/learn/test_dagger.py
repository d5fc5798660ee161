"""DAgger's expert: the backstepping law as a map p -> U = T[lam, p], applied to the measured
histories of a closed loop (rdjax.dagger)."""

from types import SimpleNamespace

import numpy as np
import pytest

from rdjax.config import DaggerConfig, get_config, replace
from rdjax.data.sequences import map_chunks, subsample
from rdjax.data.store import load_split
from rdjax.learn.dagger import make_labeller, on_policy_sequences
from rdjax.numerics.simulate import BACKSTEPPING, OPEN_LOOP

CFG = get_config("tiny")


@pytest.fixture(scope="module")
def split(tiny_dataset):
    return load_split(tiny_dataset[0], CFG, "train")


def test_labels_of_backstepping_histories_are_backstepping_U(split):
    U = map_chunks(make_labeller(CFG), (split.lam, split.k1, split.g1, split.p), 4)
    err = np.linalg.norm(U - split.U, axis=1) / np.linalg.norm(split.U, axis=1)
    assert err.max() < 5e-3, err  # first-order hold of p between the 1 ms samples
    assert np.median(err) < 1e-3, err


def test_on_policy_sequences_of_the_expert_reproduce_the_data(split):
    """Rolled out with backstepping itself, the aggregate is the data set's own sequences."""
    ld = SimpleNamespace(controller=BACKSTEPPING, params=None)
    seq, keep, p = on_policy_sequences(ld, split, CFG, DaggerConfig(chunk=4))
    assert keep.all()
    np.testing.assert_allclose(p, split.p, rtol=1e-9, atol=1e-9 * np.abs(split.p).max())
    ref = subsample(split.lam, split.p, split.U, stride=CFG.train.stride,
                    hold_mean=CFG.train.hold_mean)
    np.testing.assert_array_equal(seq.lam, ref.lam)
    scale = np.abs(ref.U).max(axis=1, keepdims=True)
    assert np.max(np.abs(seq.U - ref.U) / scale) < 5e-3


def test_runaway_rollouts_are_left_out(split):
    """Open loop over T = 0.5 grows for the unstable lam; those leave the aggregate."""
    ld = SimpleNamespace(controller=OPEN_LOOP, params=None)
    cfg = replace(CFG, train=replace(CFG.train, stride=1))
    seq, keep, p = on_policy_sequences(ld, split, cfg, DaggerConfig(chunk=4, max_growth=1.0))
    grew = np.max(np.abs(p), axis=1) > np.max(np.abs(split.p), axis=1)
    np.testing.assert_array_equal(keep, ~grew)
    assert grew.any()
    if seq is not None:
        assert seq.p.shape[0] == int(keep.sum())


@pytest.mark.slow  # default-tier budget: ~20-35 s of its own
def test_digital_backstepping_converges_to_backstepping_at_first_order():
    """The observer driven by samples of p (rdjax.digital): E_U against the continuous law
    halves with the period (nu = 6.5: 6.3e-2 at 2 ms, 3.0e-2 at 1 ms measured), and
    measurement noise reaches it, unlike backstepping's continuous observer."""
    import jax.numpy as jnp

    from rdjax.eval.robustness import NoisyController
    from rdjax.numerics.digital import DigitalBackstepping
    from rdjax.numerics.families import chebyshev_lam
    from rdjax.numerics.simulate import SimConfig, simulate_jit

    x = np.linspace(0, 1, 101)
    lam = chebyshev_lam(6.5, x)
    u0 = jnp.asarray(np.sin(np.pi * x)).at[-1].set(0.0)
    base = SimConfig(T=1.0, dt_sample=5e-4)
    bs = simulate_jit(lam, u0, cfg=base, controller=BACKSTEPPING)
    errs = []
    for every in (8, 4, 2):
        c = replace(base, control_every=every)
        tr = simulate_jit(lam, u0, cfg=c, controller=DigitalBackstepping(dt=c.dt_control))
        errs.append(float(jnp.linalg.norm(tr.U - bs.U) / jnp.linalg.norm(bs.U)))
        assert float(tr.l2[-1]) < 1e-2 * float(tr.l2[0])
    slopes = np.log2(np.asarray(errs[:-1]) / np.asarray(errs[1:]))
    assert np.all(np.abs(slopes - 1.0) < 0.3), (errs, slopes)
    assert 2e-2 < errs[2] < 4e-2, errs
    c = replace(base, control_every=2)
    clean = simulate_jit(lam, u0, cfg=c, controller=DigitalBackstepping(dt=c.dt_control))
    noisy = simulate_jit(lam, u0, cfg=c,
                         controller=NoisyController(DigitalBackstepping(dt=c.dt_control), 0.1))
    assert float(jnp.max(jnp.abs(noisy.U - clean.U))) > 1e-3
    # extrapolated half a period ahead (lead 0.5), the held input no longer lags the law:
    # its error is well under half (1 ms, nu = 6.5, T = 2: 2.76e-2 -> 1.12e-2)
    ahead = simulate_jit(lam, u0, cfg=c, controller=DigitalBackstepping(dt=c.dt_control,
                                                                        lead=0.5))
    e_ahead = float(jnp.linalg.norm(ahead.U - bs.U) / jnp.linalg.norm(bs.U))
    assert e_ahead < 0.5 * errs[2], (e_ahead, errs)


def test_a_dagger_model_can_seed_another_round_but_not_a_resume():
    """DAgger stores cl_val_every=1: how checkpoints were selected, not what was trained."""
    from rdjax.config import to_dict
    from rdjax.errors import UserError
    from rdjax.models.checkpoint import check_config

    stored = to_dict(replace(CFG, train=replace(CFG.train, cl_val_every=1, lr=3e-5)))
    check_config(stored, CFG, what="m", resume=False)
    with pytest.raises(UserError, match="cl_val_every"):
        check_config(stored, CFG, what="m")
    other = to_dict(replace(CFG, train=replace(CFG.train, stride=CFG.train.stride + 1)))
    with pytest.raises(UserError, match="stride"):
        check_config(other, CFG, what="m", resume=False)
