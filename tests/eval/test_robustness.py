"""Robustness study pieces: the noisy-measurement wrapper, the mismatch mechanics (a wrong lam,
a bias on p, a delayed input) and the report (the whole study on the tiny preset is in the
slow tier)."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.config import EvalConfig, get_config
from rdjax.errors import UserError
from rdjax.eval.cases import evaluate_cases
from rdjax.eval.robustness import NoisyController, Row
from rdjax.eval.robustness_report import amplitude_errors, breaks, margins, markdown
from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import Feedback
from rdjax.numerics.simulate import BACKSTEPPING, OPEN_LOOP, SimConfig, simulate_with_gains
from rdjax.overrides import apply_overrides

ROOT = Path(__file__).resolve().parents[2]


@dataclasses.dataclass(frozen=True)
class Proportional:
    """U_j = -gain * p_j (a sampled output feedback, enough to exercise the wrapper)."""

    gain: float = 0.5
    feedback: Feedback = Feedback.NONE

    def init(self, params, lam):
        return ()

    def step(self, params, state, p):
        return state, -self.gain * p


@dataclasses.dataclass(frozen=True)
class Sequence:
    """U_j = s_j, whatever p is (an open-loop input sequence)."""

    s: tuple
    feedback: Feedback = Feedback.NONE

    def init(self, params, lam):
        return jnp.zeros((), jnp.int32)

    def step(self, params, j, p):
        return j + 1, jnp.asarray(self.s, p.dtype)[jnp.minimum(j, len(self.s) - 1)]


_CFG = SimConfig(T=0.2, control_every=2)
# static controller: equal wrappers share one compilation
_sim = jax.jit(simulate_with_gains, static_argnames=("cfg", "controller"))
_gains = jax.jit(gains, static_argnums=1)


def _run(ctrl, cfg=_CFG, u0=None, **kw):
    lam = chebyshev_lam(8.8, cfg.x)
    k1, g1 = _gains(lam, cfg.kernel)
    if u0 is None:
        u0 = jnp.sin(jnp.pi * jnp.asarray(cfg.x)).at[-1].set(0.0)
    return _sim(lam, k1, g1, u0, cfg=cfg, controller=ctrl, **kw)


def test_noise_free_wrapper_is_the_base_controller_and_noise_is_reproducible():
    base = _run(Proportional())
    np.testing.assert_allclose(np.asarray(_run(NoisyController(Proportional(), 0.0)).U),
                               np.asarray(base.U), rtol=0, atol=1e-13)
    a, b = _run(NoisyController(Proportional(), 0.1)), _run(NoisyController(Proportional(), 0.1))
    np.testing.assert_array_equal(np.asarray(a.U), np.asarray(b.U))  # fixed seed
    dU = np.asarray(a.U) - np.asarray(base.U)
    # the first sample's U = -0.5 (p + n): its deviation is -0.5 n, of the size of 0.5 sigma
    assert 0 < np.max(np.abs(dU)) < 5 * 0.5 * 0.1 * 4
    assert np.std(dU[::2][:20]) > 0.005


def test_mismatch_at_zero_is_the_nominal_row_exactly():
    """evaluate_cases with the plant's lam equal to the told one and a zero bias (the mismatch
    program: the plant's own lam and a bias input) gives the nominal metrics bit for bit, for
    the continuous law (the observer's bias response folded in; the sampled laws' reading of
    the bias is tested below).  A zero delay is the default SimConfig itself."""
    cfg = SimConfig(T=0.1, control_every=2)
    x = cfg.x
    lams = np.asarray(chebyshev_lam(jnp.asarray([4.3, 8.8]), jnp.asarray(x)))
    u0s = np.repeat(np.sin(np.pi * x)[None], 2, 0)
    u0s[:, [0, -1]] = 0.0
    ctrls = {"bs": (BACKSTEPPING, 1)}
    nom, _ = evaluate_cases(lams, u0s, cfg=cfg, controllers=ctrls, params={}, chunk=2)
    mis, _ = evaluate_cases(lams, u0s, cfg=cfg, controllers=ctrls, params={}, chunk=2,
                            ref_cfg=cfg, lams_plant=(1 + 0.0) * lams, biases=np.zeros(2))
    for name in ("bs", "backstepping"):
        for k in ("l2T", "E_U", "E_u", "max_abs_U"):
            np.testing.assert_array_equal(getattr(mis[name], k), getattr(nom[name], k))
    assert dataclasses.replace(cfg, input_delay=0) == cfg
    with pytest.raises(ValueError, match="must match"):
        evaluate_cases(lams, u0s, cfg=cfg, controllers=ctrls, params={}, biases=np.zeros(3))


def test_delayed_input_is_the_shifted_sequence():
    """A delay of d control periods: the plant under an open-loop sequence delayed by d is the
    plant under the hand-shifted sequence (0, ..., 0, s_0, s_1, ...); under feedback, the
    applied U_j is the law's -g p_{j-d} (zero for j < d)."""
    d = 2
    s = tuple(float(v) for v in np.cos(np.arange(60) / 7.0))
    late = _run(Sequence(s), cfg=dataclasses.replace(_CFG, input_delay=2 * d))
    shifted = _run(Sequence((0.0,) * d + s))
    for k in ("U", "p", "l2", "l2err", "uT"):
        np.testing.assert_array_equal(np.asarray(getattr(late, k)),
                                      np.asarray(getattr(shifted, k)))
    fb = _run(Proportional(), cfg=dataclasses.replace(_CFG, input_delay=2 * d))
    U, p = np.asarray(fb.U)[::2], np.asarray(fb.p)[::2]  # at the control instants
    np.testing.assert_array_equal(U[:d], 0.0)
    np.testing.assert_allclose(U[d:], -0.5 * p[:-d], rtol=1e-14, atol=0)
    U_all = np.asarray(fb.U)[:-1].reshape(-1, 2)
    assert np.all(U_all == U_all[:, :1])  # still held over each period
    with pytest.raises(ValueError, match="continuous part"):
        _run(BACKSTEPPING, cfg=dataclasses.replace(_CFG, control_every=1, input_delay=2))


@pytest.mark.slow
def test_bias_and_wrong_lam():
    """A bias b on p: the sampled law reads p + b (U_j = -g (p_j + b)); from u0 = 0 the loop
    under backstepping (its continuous observer injects g1 b) is linear in b.  A wrong lam:
    the open loop on lam_plant is the nominal open loop of lam_plant."""
    b = 0.03
    pr = _run(Proportional(), p_bias=jnp.asarray(b))
    U, p = np.asarray(pr.U)[::2], np.asarray(pr.p)[::2]
    np.testing.assert_allclose(U, -0.5 * (p + b), rtol=1e-14, atol=1e-16)
    cfg = dataclasses.replace(_CFG, control_every=1)
    zero = jnp.zeros(cfg.nx)
    one, two = (_run(BACKSTEPPING, cfg=cfg, u0=zero, p_bias=jnp.asarray(v)) for v in (b, 2 * b))
    assert float(jnp.max(jnp.abs(one.U))) > 1e-3
    np.testing.assert_allclose(two.U, 2 * one.U, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(two.l2, 2 * one.l2, rtol=1e-12, atol=1e-15)
    lam2 = 1.2 * chebyshev_lam(8.8, cfg.x)
    wrong = _run(OPEN_LOOP, cfg=cfg, lam_plant=lam2)
    k1, g1 = _gains(lam2, cfg.kernel)
    u0 = jnp.sin(jnp.pi * jnp.asarray(cfg.x)).at[-1].set(0.0)
    right = _sim(lam2, k1, g1, u0, cfg=cfg, controller=OPEN_LOOP)
    np.testing.assert_allclose(wrong.p, right.p, rtol=1e-12)
    np.testing.assert_allclose(wrong.l2, right.l2, rtol=1e-12)


def test_margins_read_off_the_mismatch_rows():
    def row(scen, ctrl, l2T, param, nu=6.5, verdict=""):
        return Row(scen, nu, "sin(pi x)", ctrl, l2T, 0.1, 0.1, l2T, param, verdict)

    rows = [row("plant fd N=201", "mod", 1e-6, 201.0),
            row("plant lam x(1+eps), eps=-0.1", "mod", 1e-6, -0.1),
            row("plant lam x(1+eps), eps=-0.2", "mod", 0.5, -0.2),
            row("plant lam x(1+eps), eps=+0.1", "mod", 1e-6, 0.1),
            row("plant lam x(1+eps), eps=+0.2", "mod", 1e-6, 0.2),
            row("plant lam x(1+eps), eps=+0.2", "mod", 3e-2, 0.2, nu=8.8),  # fails at one nu
            row("plant nu+offset, offset=-0.25", "mod", 1e-6, -0.25),
            row("plant nu+offset, offset=+0.25", "mod", 1.0, 0.25),
            row("input delay 1 period (2 ms)", "mod", 1e-3, 1.0),
            row("input delay 2 periods (4 ms)", "mod", 1e2, 2.0),
            row("bias on p b=0.001", "mod", 1e-3, 1e-3),
            row("bias on p b=0.01", "mod", 2e-2, 1e-2),
            row("bias on p b=0.1", "mod", 1e-3, 1e-1),  # survived, but 0.01 was not
            row("long T=30", "mod", 1e-9, None, nu=4.0, verdict="decays"),
            row("long T=30", "mod", 1e-3, None, nu=10.0, verdict="grows")]
    mg = margins(rows)["mod"]
    assert mg["fd"] is True and mg["eps"] == (-0.1, 0.1)
    assert mg["nu_offsets"] == [-0.25] and mg["delay"] == 1.0 and mg["bias"] == 1e-3
    assert mg["long_decays"] == [4.0] and mg["long_nus"] == [4.0, 10.0]
    md = markdown(rows)
    assert "| mod | yes | -0.1 / +0.1 | -0.25 | 1 | 0.001 | 4 |" in md
    assert "| long T=30 | 10 | sin(pi x) | mod | 1.000e-03 | 1.000e-03 | 1.000e-01 | " \
           "1.000e-01 | yes | grows |" in md


def test_a_loop_that_blew_up_grows():
    from rdjax.eval.horizon import verdict

    t = np.linspace(0.0, 30.0, 31)
    assert verdict(t, np.full(31, np.inf), window=5.0)["verdict"] == "grows"
    assert verdict(t, np.exp(-t), window=5.0)["verdict"] == "decays"


def test_bad_plant_settings_are_one_line_user_errors():
    with pytest.raises(UserError, match="eval.plant must be chebyshev or fd, got 'spectral'"):
        apply_overrides(get_config("tiny"), {"eval.plant": "spectral"})
    with pytest.raises(UserError, match="eval.fd_nodes must be an integer >= 5"):
        EvalConfig(fd_nodes=3)
    assert apply_overrides(get_config("tiny"), {"eval.plant": "fd"}).eval.plant == "fd"


def test_the_sampled_laws_are_linear_in_u0_and_the_amplitude_table_reads_the_rows():
    """The amplitude scenario's premise: sampled and digital backstepping (and the plant) are
    linear in u0, so u0 = a sin(pi x) gives the same E_U and a times the norm u(T) at every a;
    amplitude_errors gives each controller's worst E_U over nu per a (a = 1: the nominal
    rows), the reference and the open loop left out."""
    from rdjax.numerics.digital import DigitalBackstepping
    from rdjax.numerics.simulate import SAMPLED_BACKSTEPPING

    cfg = SimConfig(nx=41, n_cheb=16, T=0.1, dt_sample=2e-3)
    x = np.asarray(cfg.x)
    sin1 = np.sin(np.pi * x)
    sin1[[0, -1]] = 0.0
    lams = np.repeat(np.asarray(chebyshev_lam(6.5, cfg.x))[None], 3, 0)
    a = np.array([1.0, 0.1, 10.0])
    ctrls = {"sampled-backstepping": (SAMPLED_BACKSTEPPING, 1),
             "digital-backstepping": (DigitalBackstepping(cfg.dt_sample, nx=cfg.nx,
                                                          n_cheb=cfg.n_cheb), 1)}
    m, _ = evaluate_cases(lams, a[:, None] * sin1, cfg=cfg, controllers=ctrls, params={},
                          chunk=3)
    for name in ctrls:
        E_U, l2T = np.asarray(m[name].E_U), np.asarray(m[name].l2T)
        assert E_U[0] > 1e-4 and E_U[1:] == pytest.approx([E_U[0]] * 2, rel=1e-9), name
        assert l2T / a == pytest.approx([l2T[0]] * 3, rel=1e-9), name
    rows = [Row("nominal", 4.3, "sin(pi x)", "mod", 1e-5, 0.01, 0.01, 1e-5),
            Row("nominal", 6.5, "sin(pi x)", "mod", 1e-5, 0.02, 0.01, 1e-5),
            Row("amplitude a=3", 4.3, "3 sin(pi x)", "mod", 1e-5, 0.05, 0.01, 1e-5, 3.0),
            Row("amplitude a=3", 6.5, "3 sin(pi x)", "mod", 1e-5, 0.04, 0.01, 1e-5, 3.0),
            Row("amplitude a=3", 6.5, "3 sin(pi x)", "open-loop", 1e3, 1.0, 9.0, 1e3, 3.0),
            Row("noise sigma=0.5", 6.5, "sin(pi x)", "mod", 3.0, 0.9, 0.8, 3.0)]
    assert amplitude_errors(rows) == {"mod": {1.0: 0.02, 3.0: 0.05}}
    assert "| mod | 2.00e-02 | 5.00e-02 |" in markdown(rows)


def test_breaks_and_markdown():
    rows = [Row("nominal", 6.5, "sin(pi x)", "mod", 1e-5, 0.03, 0.02, 1e-5),
            Row("noise sigma=0.5", 6.5, "sin(pi x)", "mod", 3.0, 0.9, 0.8, 3.0),
            Row("nominal", 6.5, "sin(pi x)", "kernel-operator", float("nan"), 1.0, 1.0, 1.0),
            Row("nominal", 6.5, "sin(pi x)", "backstepping", 1e-8, 0.0, 0.0, 1e-8)]
    b = breaks(rows)
    assert b == {"mod": ["noise sigma=0.5 (nu=6.5)"], "kernel-operator": ["nominal (nu=6.5)"],
                 "backstepping": []}
    md = markdown(rows)
    assert "| nominal | 6.5 | sin(pi x) | mod | 1.000e-05 |" in md
    assert "**backstepping**: stabilised in every case" in md


@pytest.mark.slow
def test_robustness_cli_on_tiny(tmp_path):
    def rdjax(*a):
        r = subprocess.run([sys.executable, "-m", "rdjax", *map(str, a)], capture_output=True,
                           text=True, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-3000:]

    rdjax("data", "--config", "tiny", "--workdir", tmp_path)
    rdjax("train", "--config", "tiny", "--loss", "mod", "--workdir", tmp_path, "--no-progress")
    rdjax("robustness", "--config", "tiny", "--workdir", tmp_path, "--T", "0.6")
    import json

    rows = json.loads((tmp_path / "eval" / "robustness.json").read_text())
    scen = {r["scenario"] for r in rows}
    assert {"nominal", "nu outside [4, 9]", "unseen u0", "noise sigma=0.1", "period x2",
            "T=0.6", "plant fd N=201", "plant lam x(1+eps), eps=-0.2", "plant nu+offset, "
            "offset=+0.25", "input delay 1 period (10 ms)", "input delay 2 periods (20 ms)",
            "bias on p b=0.01", "long T=3", "amplitude a=0.1", "amplitude a=10"} <= scen
    ctrls = {r["controller"] for r in rows if r["scenario"] == "input delay 1 period (10 ms)"}
    assert {"backstepping", "sampled-backstepping", "digital-backstepping", "mod"} <= ctrls
    long = [r for r in rows if r["scenario"] == "long T=3"]
    assert {r["verdict"] for r in long} <= {"decays", "stalls", "grows"} and len(long) >= 14
    assert (tmp_path / "eval" / "robustness_mismatch.png").stat().st_size > 10_000
    assert "Mismatch margins" in (tmp_path / "eval" / "robustness.md").read_text()
    assert (tmp_path / "eval" / "robustness_nu.png").stat().st_size > 10_000
    assert "## Robustness" in (tmp_path / "report.md").read_text()
