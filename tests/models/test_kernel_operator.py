"""The kernel-operator baseline: a DeepONet lam -> (k1, g1) learns the solved gains, survives a
save/load round trip, and drives the exact law in closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.config import KernelOperatorConfig
from rdjax.errors import UserError
from rdjax.learn.kernel_operator import relative_errors, train_kernel_operator
from rdjax.models.checkpoint import CHECKPOINT_FORMAT, save_model
from rdjax.models.kernel_operator import load_checked, load_kernel_operator, save_kernel_operator
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains_batch
from rdjax.numerics.simulate import BACKSTEPPING, SimConfig, simulate_with_gains

X = np.linspace(0.0, 1.0, 101)


def _set(nus):
    lam = np.asarray(chebyshev_lam(jnp.asarray(nus), X))
    k1, g1 = gains_batch(jnp.asarray(lam), SimConfig().kernel)
    return lam, np.asarray(k1), np.asarray(g1)


@pytest.fixture(scope="module")
def trained():
    rng = np.random.default_rng(0)
    tr, va = _set(rng.uniform(4, 9, 48)), _set(rng.uniform(4.2, 8.8, 8))
    cfg = KernelOperatorConfig(width=64, depth=2, m=32, epochs=600, batch_size=16, lr=2e-3)
    op = train_kernel_operator(*tr, *va, cfg=cfg)
    return op, tr, va


def test_learns_the_gains(trained):
    op, tr, va = trained
    h = op.history
    assert h[-1]["val_loss"] < 0.05 * h[0]["val_loss"]
    pk, pg = jax.jit(op.gains)(va[0])
    ek, eg = relative_errors(np.asarray(pk), va[1]), relative_errors(np.asarray(pg), va[2])
    assert np.median(ek) < 0.1 and np.median(eg) < 0.1, (ek, eg)
    # float64 out, batch shape kept
    assert pk.dtype == jnp.float64 and pk.shape == va[1].shape


def test_round_trip_and_grid_check(trained, tmp_path):
    op, _, va = trained
    save_kernel_operator(tmp_path / "ko", op)
    back = load_checked(tmp_path / "ko", 101)
    assert back.n_params == op.n_params
    np.testing.assert_array_equal(np.asarray(back.gains(va[0])[0]), np.asarray(op.gains(va[0])[0]))
    with pytest.raises(UserError, match="nx=101"):
        load_checked(tmp_path / "ko", 51)
    with pytest.raises(UserError, match="not found"):
        load_checked(tmp_path / "nothing", 101)
    # the one checkpoint format: a network's checkpoint is not a kernel operator ...
    save_model(tmp_path / "net", 0, op.params, {"format": CHECKPOINT_FORMAT, "model": "deeponet"})
    with pytest.raises(UserError, match="not a kernel operator"):
        load_kernel_operator(tmp_path / "net")
    # ... and damaged weights are refused with one line
    for f in (tmp_path / "ko" / "checkpoints").rglob("*"):
        if f.is_file() and "params" in f.parts and f.stat().st_size > 1000:
            f.write_bytes(b"\0" * f.stat().st_size)
    with pytest.raises(UserError):
        load_kernel_operator(tmp_path / "ko")


def test_closed_loop_with_learned_gains_stabilises(trained):
    op, _, _ = trained
    cfg = SimConfig(T=1.0)
    lam = chebyshev_lam(6.5, cfg.x)
    u0 = jnp.sin(jnp.pi * jnp.asarray(cfg.x)).at[-1].set(0.0)
    k1, g1 = op.gains(lam)
    tr = simulate_with_gains(lam, k1, g1, u0, cfg=cfg, controller=BACKSTEPPING)
    assert float(tr.l2[-1]) < 1e-2 * float(tr.l2[0])
