"""DeepONet-LSTM, DeepONet-LTI and memoryless DeepONet: shapes, dtypes, gradients, the
sequence and one-sample paths, the LTI model's linearity and stability."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from rdjax.cli import main
from rdjax.config import ModelConfig, get_config
from rdjax.errors import UserError
from rdjax.models.layers import sensor_matrix
from rdjax.models.registry import ModelKind, build_model, model_kind, param_counts, split

SMALL = ModelConfig(n_sensors=11, width=12, depth=2, m=6, embed_depth=1, d_lam=5,
                    lstm_hidden=7, q_width=9, q_depth=1, zero_preserving=False)
ZP = ModelConfig(**{**SMALL.__dict__, "zero_preserving": True})
HOM = ModelConfig(**{**ZP.__dict__, "homogeneous": True})
# the presets' zero-preserving form in the default tier, the paper's unconstrained one in slow
VARIANTS = [
    pytest.param(k, c, id=f"{k.value}{'-zp' if c.zero_preserving else ''}",
                 marks=() if c.zero_preserving else pytest.mark.slow)
    for k in ModelKind for c in (SMALL, ZP)
] + [pytest.param(ModelKind.DEEPONET_LSTM, HOM, id="deeponet-lstm-homogeneous")]


def _inputs(B=3, T=17, n_s=11, seed=0):
    r = np.random.default_rng(seed)
    return r.normal(size=(B, n_s)), r.normal(size=(B, T))  # float64 on purpose


@pytest.mark.parametrize("kind", list(ModelKind))
def test_shapes_and_float32(kind):
    m = build_model(SMALL, kind, key=jax.random.key(0))
    lam, p = _inputs()
    U = m(lam, p)
    assert U.shape == (3, 17) and U.dtype == jnp.float32
    state = m.init_state(lam)
    state, u0 = m.step(state, p[:, 0])
    assert u0.shape == (3,) and u0.dtype == jnp.float32
    # unbatched (the closed-loop controller's case)
    s1 = m.init_state(lam[0])
    _, u1 = m.step(s1, p[0, 0])
    assert u1.shape == () and u1.dtype == jnp.float32
    assert all(a.dtype == jnp.float32 for a in jax.tree.leaves(nnx.state(m, nnx.Param)))


def test_embedding_shape():
    m = build_model(SMALL, "deeponet-lstm", key=jax.random.key(0))
    lam, _ = _inputs()
    assert m.encoder(lam).shape == (3, SMALL.n_sensors)
    assert m.encode(lam).shape == (3, SMALL.d_lam)


@pytest.mark.parametrize(("kind", "cfg"), VARIANTS)
def test_sequence_and_step_paths_agree(kind, cfg):
    m = build_model(cfg, kind, key=jax.random.key(1))
    lam, p = _inputs(B=2, T=40)
    U_seq = np.asarray(m(lam, p))
    state = m.init_state(lam)
    outs = []
    for j in range(p.shape[1]):
        state, u = m.step(state, p[:, j])
        outs.append(np.asarray(u))
    U_step = np.stack(outs, axis=1)
    np.testing.assert_allclose(U_step, U_seq, rtol=1e-5, atol=1e-6)


def test_lstm_is_causal_and_uses_memory():
    m = build_model(SMALL, "deeponet-lstm", key=jax.random.key(2))
    lam, p = _inputs(B=1, T=30)
    p2 = p.copy()
    p2[0, 20] += 1.0
    U1, U2 = np.asarray(m(lam, p)), np.asarray(m(lam, p2))
    np.testing.assert_array_equal(U1[:, :20], U2[:, :20])  # causal
    assert np.all(np.abs(U1[:, 21:] - U2[:, 21:]) > 0)  # memory carries the change forward


@pytest.mark.parametrize(("kind", "cfg"), VARIANTS)
def test_every_parameter_gets_a_gradient(kind, cfg):
    m = build_model(cfg, kind, key=jax.random.key(3))
    g, params = split(m)
    lam, p = _inputs(B=4, T=12)
    target = np.random.default_rng(5).normal(size=p.shape)

    def loss(params):
        return jnp.mean((nnx.merge(g, params)(lam, p) - target) ** 2)

    grads = jax.grad(loss)(params)
    for path, leaf in nnx.to_flat_state(grads):
        a = np.asarray(leaf.value if hasattr(leaf, "value") else leaf)
        assert np.all(np.isfinite(a)), path
        assert np.any(a != 0), f"parameter {path} gets no gradient"
        if a.ndim == 2 and path[-1] != "w_z":
            # every column of every weight matrix matters
            assert np.all(np.any(a != 0, axis=0)), f"dead outputs in {path}"


@pytest.mark.parametrize("kind", list(ModelKind))
def test_zero_preserving_maps_zero_history_to_zero(kind):
    m = build_model(ZP, kind, key=jax.random.key(4))
    lam, p = _inputs(B=3, T=25)
    np.testing.assert_array_equal(np.asarray(m(lam, np.zeros_like(p))), 0.0)
    state = m.init_state(lam)
    for _ in range(3):
        state, u = m.step(state, np.zeros(3))
        np.testing.assert_array_equal(np.asarray(u), 0.0)
    assert np.all(np.asarray(m(lam, p))[:, 1:] != 0)  # ... and still responds to p
    if kind is ModelKind.DEEPONET_LSTM:  # the paper's form is driven by z_lam alone
        plain = build_model(SMALL, kind, key=jax.random.key(4))
        assert np.all(np.asarray(plain(lam, np.zeros_like(p))) != 0)
    n_zp = param_counts(ZP, kind)["total"]
    n = param_counts(SMALL, kind)["total"]
    drop = {ModelKind.DEEPONET_LSTM: (ZP.d_lam + 1) * ZP.lstm_hidden + 1,
            ModelKind.DEEPONET: 1 + ZP.m,
            ModelKind.DEEPONET_LTI: 0}[kind]  # the LTI model is linear in p in both forms
    assert n - n_zp == drop


def test_paper_size_is_about_238k():
    cfg = get_config("paper").model
    c = param_counts(cfg, "deeponet-lstm")
    assert abs(c["total"] - 2.38e5) <= 0.05 * 2.38e5
    assert sum(c["parts"].values()) == c["total"]
    H, d = cfg.lstm_hidden, cfg.d_lam
    full = 4 * ((d + 1) * H + H * H + H)  # i, f, g, o on [z, p, h] + biases
    assert c["parts"]["lstm"] == (full - (d + 1) * H if cfg.zero_preserving else full)
    assert set(c["parts"]) == {"encoder.branch", "encoder.trunk", "encoder.bias", "embed",
                               "lstm", "q"}
    # counting the built model agrees with the abstract count
    small = param_counts(build_model(SMALL, "deeponet-lstm", key=jax.random.key(0)))
    assert small == param_counts(SMALL, "deeponet-lstm")


def test_sizes_are_configurable():
    a = param_counts(SMALL, "deeponet-lstm")["total"]
    b = param_counts(ModelConfig(**{**SMALL.__dict__, "lstm_hidden": 8}), "deeponet-lstm")["total"]
    assert b > a
    with pytest.raises(UserError, match="lstm_hidden"):
        build_model(ModelConfig(**{**SMALL.__dict__, "lstm_hidden": 0}), "deeponet-lstm",
                    key=jax.random.key(0))
    with pytest.raises(UserError, match="unknown model"):
        model_kind("transformer")


def test_sensor_matrix_subsamples_or_interpolates():
    S = sensor_matrix(101, 21)
    x = np.linspace(0, 1, 101)
    np.testing.assert_array_equal(S @ x, x[::5])
    assert np.count_nonzero(S) == 21  # pure selection where the grids nest
    S2 = sensor_matrix(101, 30)  # not nested: linear interpolation, exact on lines
    xs = np.linspace(0, 1, 30)
    np.testing.assert_allclose(S2 @ (2 * x + 1), 2 * xs + 1, atol=1e-12)
    np.testing.assert_allclose(S2.sum(axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("model", ["deeponet-lstm", "deeponet-lti", "deeponet"])
def test_model_info_cli(capsys, model):
    assert main(["model-info", "--config", "paper", "--model", model]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out == param_counts(get_config("paper").model, model)
    assert out["total"] == sum(out["parts"].values())


def test_model_info_bad_config(capsys):
    assert main(["model-info", "--config", "huge"]) == 2
    err = capsys.readouterr().err
    assert "unknown config" in err and err.count("\n") == 1


def test_lti_model_is_a_stable_linear_time_invariant_filter_of_p():
    m = build_model(ZP, "deeponet-lti", key=jax.random.key(6))
    lam, p = _inputs(B=2, T=60, seed=1)
    q = np.random.default_rng(2).normal(size=p.shape)
    U = lambda x: np.asarray(m(lam, x), np.float64)
    scale = np.max(np.abs(U(p))) + np.max(np.abs(U(q)))
    # linear in p for each lam (superposition), with the impulse response as its kernel
    np.testing.assert_allclose(U(2.0 * p - 3.0 * q), 2.0 * U(p) - 3.0 * U(q), atol=1e-5 * scale)
    kern = np.asarray(m.impulse_response(lam, 60), np.float64)
    conv = np.stack([np.convolve(kern[b], p[b])[:60] for b in range(2)])
    np.testing.assert_allclose(U(p), conv, atol=1e-5 * scale)
    # time invariant: delaying p by 7 samples delays U by 7 samples
    shifted = np.concatenate([np.zeros((2, 7)), p[:, :-7]], axis=1)
    np.testing.assert_allclose(U(shifted)[:, 7:], U(p)[:, :-7], atol=1e-5 * scale)
    # the one-sample path gives the same impulse response
    state = m.init_state(lam)
    imp = []
    for j in range(60):
        state, u = m.step(state, np.full(2, 1.0 if j == 0 else 0.0))
        imp.append(np.asarray(u))
    np.testing.assert_allclose(np.stack(imp, 1), kern, rtol=1e-5, atol=1e-6)
    # stable whatever the parameters: |lam_k| < 1 for any decay and frequency parameters
    m.bank.log_decay[...] = jnp.asarray(np.linspace(-30.0, 5.0, ZP.lstm_hidden), jnp.float32)
    m.bank.theta[...] = jnp.asarray(np.linspace(-50.0, 50.0, ZP.lstm_hidden), jnp.float32)
    log_l, gain = m.bank.poles()
    assert np.all(np.abs(np.exp(np.asarray(log_l))) < 1.0) and np.all(np.asarray(gain) > 0)
    assert np.all(np.isfinite(np.asarray(m(lam, 1e3 * p))))


def test_lti_decay_floor_bounds_every_mode_and_is_checked():
    """model.lti_min_decay m: |mu_k| <= exp(-m) for any parameters, and the same weights under
    another floor have every mode's decay moved by the difference (what --init-from does)."""
    from dataclasses import replace

    cfg = replace(ZP, lti_min_decay=4e-3)
    a = build_model(ZP, "deeponet-lti", key=jax.random.key(8))
    b = build_model(cfg, "deeponet-lti", key=jax.random.key(8))
    for m in (a, b):
        m.bank.log_decay[...] = jnp.linspace(-40.0, 2.0, ZP.lstm_hidden, dtype=jnp.float32)
    la, lb = (np.asarray(m.bank.poles()[0], np.complex128) for m in (a, b))
    assert np.max(np.real(lb)) <= -4e-3 * (1 - 1e-6) and np.max(np.real(la)) < -0.9e-4
    np.testing.assert_allclose(np.real(la - lb), 4e-3 - 1e-4, rtol=1e-3)
    np.testing.assert_array_equal(np.imag(la), np.imag(lb))
    for bad in (0.0, 1.0, -1e-3, float("nan")):
        with pytest.raises(UserError, match="lti_min_decay must be a number in"):
            build_model(replace(ZP, lti_min_decay=bad), "deeponet-lti", key=jax.random.key(0))


@pytest.mark.parametrize("kind,w", [("deeponet-lti", 0.5), ("deeponet-lstm", 0.75)])
def test_first_weight_scales_p0_in_both_paths(kind, w):
    """model.first_weight w: the same weights give U(p) = U_1(p with p_0 times w), on the
    whole-sequence path (the LTI's FFT, the LSTM's scan) and the one-sample path alike."""
    from dataclasses import replace

    a = build_model(ZP, kind, key=jax.random.key(9))
    b = build_model(replace(ZP, first_weight=w), kind, key=jax.random.key(9))
    lam, p = _inputs(B=2, T=50, seed=4)
    q = np.array(p, np.float32)
    q[:, 0] *= w
    Ub = np.asarray(b(lam, p), np.float64)
    np.testing.assert_allclose(Ub, np.asarray(a(lam, q), np.float64), rtol=1e-5, atol=1e-6)
    assert np.max(np.abs(Ub - np.asarray(a(lam, p)))) > 1e-3 * np.max(np.abs(Ub))
    state, steps = b.init_state(lam), []
    for j in range(50):
        state, u = b.step(state, p[:, j])
        steps.append(np.asarray(u))
    np.testing.assert_allclose(np.stack(steps, 1), Ub, atol=1e-5 * np.max(np.abs(Ub)))
    with pytest.raises(UserError, match="first_weight must be a number in"):
        build_model(replace(ZP, first_weight=1.5), kind, key=jax.random.key(0))


def test_lti_paths_agree_over_a_paper_length_horizon():
    """4001 samples (the 0.5 ms data): the FFT convolution and the recursion stay within
    float32 tolerance of each other along the whole horizon."""
    m = build_model(ZP, "deeponet-lti", key=jax.random.key(7))
    m.bank.log_decay[...] = jnp.linspace(np.log(2e-3), 0.0, ZP.lstm_hidden, dtype=jnp.float32)
    lam, _ = _inputs(B=2, T=1, seed=3)
    t = np.arange(4001) * 5e-4
    p = np.stack([np.exp(-3 * t) * np.sin(40 * t + k) for k in range(2)])
    U_seq = np.asarray(m(lam, p), np.float64)
    g, params = split(m)

    @jax.jit
    def run(params, ps):
        mm = nnx.merge(g, params)
        return jax.lax.scan(lambda s, q: mm.step(s, q), mm.init_state(lam), ps)[1]

    U_step = np.asarray(run(params, jnp.asarray(p.T, jnp.float32)), np.float64).T
    np.testing.assert_allclose(U_step, U_seq, atol=1e-5 * np.max(np.abs(U_seq)))


def _f64_mlp(mlp, x):
    """The MLP in float64 (numpy), from its float32 weights."""
    x = np.asarray(x, np.float64)
    for layer in mlp.layers[:-1]:
        a = x @ np.asarray(layer.kernel[...], np.float64) + np.asarray(layer.bias[...], np.float64)
        x = a / (1.0 + np.exp(-a))
    return x @ np.asarray(mlp.layers[-1].kernel[...], np.float64)


@pytest.mark.parametrize("amp", [1.0, 1e-6])
def test_mlp_delta_keeps_the_relative_precision_of_a_small_input(amp):
    """MLP.delta(x) = MLP(x) - MLP(0) without subtracting nearly equal numbers: for an input
    of 1e-6 the float32 difference of two evaluations is rounding noise (relative error > 1),
    the delta stays at float32 rounding (the float64 reference is exact to ~1e-10 here)."""
    from rdjax.models.layers import MLP

    mlp = MLP(16, 24, 2, 1, rngs=nnx.Rngs(0), out_bias=False)
    for i, layer in enumerate(mlp.layers[:-1]):  # biases of O(1): where the subtraction fails
        layer.bias[...] = jax.random.normal(jax.random.key(10 + i), layer.bias[...].shape)
    x = amp * jax.random.normal(jax.random.key(1), (6, 16), jnp.float32)
    ref = _f64_mlp(mlp, x) - _f64_mlp(mlp, np.zeros((1, 16)))
    err = lambda got: float(np.max(np.abs(np.asarray(got, np.float64) - ref) / np.abs(ref)))
    assert err(mlp.delta(x)) < 2e-5
    naive = mlp(x) - mlp(jnp.zeros((1, 16), jnp.float32))
    assert (err(naive) > 1.0) == (amp < 1e-3)


def test_the_forget_ceiling_bounds_the_lstms_memory_and_1_is_the_paper_cell():
    """model.lstm_min_decay = d caps the forget gate at exp(-d): with p = 0 after a pulse, every
    cell state decays at least by exp(-d) per sample once the input gate sees nothing; d = 0
    gives the same numbers as the uncapped cell."""
    from rdjax.models.layers import LSTMCell

    lam, p = _inputs(B=2, T=40)
    m0 = build_model(ZP, ModelKind.DEEPONET_LSTM, key=jax.random.key(3))
    cap = ModelConfig(**{**ZP.__dict__, "lstm_min_decay": 0.05})
    m1 = build_model(cap, ModelKind.DEEPONET_LSTM, key=jax.random.key(3))
    assert m0.lstm.forget_max == 1.0
    assert m1.lstm.forget_max == pytest.approx(np.exp(-0.05))
    u0, u1 = np.asarray(m0(lam, p)), np.asarray(m1(lam, p))
    assert not np.allclose(u0, u1)
    # the paper's cell: the ceiling at 1 changes nothing, to the bit
    plain = LSTMCell(5, 7, zero_preserving=True, rngs=nnx.Rngs(0))
    capped1 = LSTMCell(5, 7, zero_preserving=True, min_decay=0.0, rngs=nnx.Rngs(0))
    gz = plain.const_gates(jnp.ones((2, 5)))
    np.testing.assert_array_equal(np.asarray(plain.scan(gz, p)), np.asarray(capped1.scan(gz, p)))
    # one step of the cell with saturated forget gates and no candidate: c shrinks by the cap
    c, h = jnp.ones((2, 7)), jnp.zeros((2, 7))
    big = jnp.zeros_like(gz).at[..., 7:14].set(50.0)  # sigma(f) = 1 to float32
    capped = LSTMCell(5, 7, zero_preserving=True, min_decay=0.05, rngs=nnx.Rngs(0))
    (c1, _), _ = capped.step(big, (c, h), jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(c1), np.exp(-0.05), rtol=1e-6)
    with pytest.raises(UserError, match="lstm_min_decay"):
        ModelConfig(lstm_min_decay=1.5)


def _both_paths(m, lam, p):
    """U over whole sequences and sample by sample (the closed loop's path)."""
    state, outs = m.init_state(lam), []
    for j in range(p.shape[1]):
        state, u = m.step(state, p[:, j])
        outs.append(np.asarray(u))
    return np.asarray(m(lam, p)), np.stack(outs, axis=1)


def test_homogeneous_lstm_is_linear_in_the_amplitude_of_p():
    """model.homogeneous: a history times a gives U times a on both paths, for a from 1e-3 to
    1e3 and negative a, where the same cell without it is far from linear; a zero history
    gives U = 0 and the first sample's weight still applies; other kinds refuse the field."""
    lam, p = _inputs(B=3, T=30, seed=7)
    p[:, 5] *= 4.0  # the running peak jumps inside the horizon
    for cfg, linear in ((HOM, True), (ZP, False)):
        m = build_model(cfg, ModelKind.DEEPONET_LSTM, key=jax.random.key(8))
        U_seq, U_step = _both_paths(m, lam, p)
        for a in (1e-3, 0.1, 10.0, 1e3, -2.5):
            Ua_seq, Ua_step = _both_paths(m, lam, a * p)
            dev = np.max(np.abs(Ua_seq - a * U_seq)) / np.max(np.abs(a * U_seq))
            if linear:
                assert dev < 1e-5, (a, dev)
                np.testing.assert_allclose(Ua_step, a * U_step, rtol=1e-4,
                                           atol=1e-5 * np.max(np.abs(a * U_step)))
            else:
                assert dev > 1e-2, (a, dev)
    m = build_model(HOM, ModelKind.DEEPONET_LSTM, key=jax.random.key(8))
    np.testing.assert_array_equal(np.asarray(m(lam, np.zeros_like(p))), 0.0)
    w = build_model(ModelConfig(**{**HOM.__dict__, "first_weight": 0.5}),
                    ModelKind.DEEPONET_LSTM, key=jax.random.key(8))
    p_half = p.copy()
    p_half[:, 0] *= 0.5
    np.testing.assert_allclose(np.asarray(w(lam, p)), np.asarray(m(lam, p_half)), rtol=1e-6,
                               atol=1e-7)
    with pytest.raises(UserError, match="model.homogeneous applies to a deeponet-lstm"):
        build_model(HOM, ModelKind.DEEPONET_LTI, key=jax.random.key(0))
