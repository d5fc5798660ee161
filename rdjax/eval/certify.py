"""Closed-loop eigenvalues of a DeepONet-LTI controller: a stability certificate per lam.

For a fixed lam the DeepONet-LTI (``rdjax.models.networks.DeepONetLTI``) is a linear time-invariant
system from the samples p_j to the held inputs U_j, and the plant under a held input is
propagated exactly over a sample period (``rdjax.numerics.simulate``).  The sampled-data closed loop
is therefore one matrix M(lam),

    X_{j+1} = M X_j,    X_j = [u_j (interior collocation nodes), U_{j-1}, Re h_{j-1}, Im h_{j-1}]

with, at the control instant t_j,

    p_j = c u_j + c_N U_{j-1}                 (boundary value held from the previous period)
    h_j = Lam h_{j-1} + g p~_j,   p~ = p / p_scale
    U_j = U_scale (Re(r . h_j) + d p~_j)
    u_{j+1} = Phi u_j + Gamma U_j             (exact propagator, Feedback.NONE)

built in float64 from the network's float32 weights.  The spectral radius rho(M) < 1 is
exponential stability of the closed loop; log(rho) / dt is its decay rate (s^-1), a bound
for the whole state, the controller's filter states included.  ``plant_rate`` is the rate of
the slowest mode in which the plant takes part (modal participation), which can be faster
when a filter mode the loop barely drives sets rho.  For a zero-preserving DeepONet-LSTM,
whose memory is nonlinear, the same matrix is built for its linearisation about the equilibrium
c = h = 0 (``lstm_linearisation``): a statement of local exponential stability only, and the
place where saturated forget gates show as a zero rate (issue #24).  The same matrix
iterated from X_0 = [u0, 0, 0] reproduces ``simulate_with_gains`` with the neural controller
(tested), so the certificate is about the very loop the evaluation runs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from rdjax.errors import UserError
from rdjax.models.registry import ModelKind
from rdjax.numerics.propagator import Feedback, build_propagator, operators
from rdjax.numerics.simulate import SimConfig

_propagator = jax.jit(build_propagator, static_argnames=("cfg", "feedback"))


def closed_loop_matrix(loaded, lam, k1, g1, *, sim: SimConfig, first: bool = False) -> np.ndarray:
    """M(lam) (float64, (m + 1 + 2K) square) of a loaded DeepONet-LTI controller
    (``rdjax.models.controller.LoadedController``) on the simulator ``sim``, whose sample
    period must be the controller's (control_every = 1).  ``first=True`` gives the matrix of
    the first step instead, where the controller weighs p_0 by ``model.first_weight``
    (equal to M when that is 1); the spectrum of M alone decides stability."""
    if loaded.kind is ModelKind.DEEPONET_LSTM:
        return _lstm_matrix(loaded, lam, k1, g1, sim=sim, first=first)
    if loaded.kind is not ModelKind.DEEPONET_LTI:
        raise UserError(f"{loaded.path}: closed-loop eigenvalues need a deeponet-lti or a "
                        f"zero-preserving deeponet-lstm model, not {loaded.kind.value}")
    _check_sim(loaded, lam, sim)
    nrm = loaded.params["norm"]
    if bool(jnp.any(nrm.log_w != 0)):
        raise UserError("closed-loop eigenvalues need the plain scalar normalisation "
                        "(train.norm_floor = 1): a time weight makes the loop time varying")
    lam = jnp.asarray(lam, jnp.float64)
    model = nnx.merge(loaded.controller.graphdef, loaded.params["net"])
    r, d = model.residues(nrm.lam(lam))
    log_l, gain = model.bank.poles()
    r = np.asarray(r, np.complex128)
    d = float(d)
    lam_k = np.exp(np.asarray(log_l, np.complex128))
    gain = np.asarray(gain, np.float64)
    p_scale, U_scale = float(nrm.p_scale), float(nrm.U_scale)

    Phi, Gam, c, c_N = _plant(lam, k1, g1, sim)
    m = sim.n_cheb - 1

    K = lam_k.shape[0]
    n = m + 1 + 2 * K
    # p_j and h_j as rows over X_j = [u, U_prev, hr, hi]
    P = np.zeros(n)
    P[:m], P[m] = c, c_N
    if first:
        P *= model.first_weight  # the controller's input p_0, weighted
    Lr, Li = np.diag(lam_k.real), np.diag(lam_k.imag)
    Hc = np.zeros((K, n), complex)  # h_j = Lam h_{j-1} + g p_j / p_scale, over X_j
    Hc[:, m + 1:m + 1 + K] = Lr + 1j * Li
    Hc[:, m + 1 + K:] = 1j * (Lr + 1j * Li)
    Hc += np.outer(gain / p_scale, P)
    H = np.concatenate([Hc.real, Hc.imag])  # rows of [Re h_j, Im h_j]
    Urow = U_scale * ((r.real @ H[:K] - r.imag @ H[K:]) + d * P / p_scale)  # U_j
    M = np.zeros((n, n))
    M[:m, :m] = Phi
    M[:m] += np.outer(Gam, Urow)  # u_{j+1} = Phi u_j + Gamma U_j
    M[m] = Urow
    M[m + 1:] = H
    return M


def _check_sim(loaded, lam, sim: SimConfig) -> None:
    if sim.control_every != 1 or abs(sim.dt_sample - loaded.dt_sample) > 1e-12:
        raise UserError(f"the simulator must sample at the controller's period "
                        f"{loaded.dt_sample:g} s with control_every = 1")
    if np.shape(lam)[-1] != sim.nx or sim.nx != loaded.nx:
        raise UserError(f"lam on {np.shape(lam)[-1]} points, the simulator grid has {sim.nx} "
                        f"and the controller expects {loaded.nx}")


def _plant(lam, k1, g1, sim: SimConfig):
    """(Phi, Gamma, c, c_N): the plant over one held period, u_{j+1} = Phi u_j + Gamma U_j,
    and the simulator's own measurement row p = c u + c_N U (float64)."""
    lam = jnp.asarray(lam, jnp.float64)
    prop = _propagator(lam, jnp.asarray(k1), jnp.asarray(g1), cfg=sim, feedback=Feedback.NONE)
    m = sim.n_cheb - 1
    o = operators(sim)
    # the plant block (its input does not see uhat)
    return (np.asarray(prop.Phi)[:m, :m], np.asarray(prop.Gamma)[:m], np.asarray(o.cp_int),
            float(o.cp_N))


def _silu_slope(a):
    s = 1.0 / (1.0 + np.exp(-a))
    return s * (1.0 + a * (1.0 - s))


def lstm_linearisation(loaded, lam) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, b, q) of a zero-preserving DeepONet-LSTM linearised about its equilibrium c = h = 0
    (float64 from the float32 weights), in normalised units:

        c_j = A c_{j-1} + b p~_j,    U~_j = q . c_j.

    At c = h = 0 and p = 0 the candidate g is 0, so the gates i, f, o sit at their constant
    parts sigma(W_z z + b) and only g and tanh(c) move to first order:
    A = diag(sigma_f) + diag(sigma_i) W_hg^T diag(sigma_o), b = sigma_i w_pg and
    q = diag(sigma_o) grad Q(0)."""
    model = nnx.merge(loaded.controller.graphdef, loaded.params["net"])
    if not getattr(model, "zero_preserving", False):
        raise UserError(f"{loaded.path}: the linearisation about the origin needs a "
                        f"zero-preserving LSTM (model.zero_preserving); this one has no "
                        f"equilibrium at zero")
    if getattr(model, "homogeneous", False):
        raise UserError(f"{loaded.path}: a homogeneous LSTM (model.homogeneous) reads p over "
                        f"its running peak, so it has no linearisation about c = h = 0")
    nrm = loaded.params["norm"]
    H = model.lstm.hidden
    gz = np.asarray(model.lstm.const_gates(model.encode(nrm.lam(jnp.asarray(lam)))), np.float64)
    sig = lambda v: 1.0 / (1.0 + np.exp(-v))
    si, sf, so = sig(gz[:H]), sig(gz[H:2 * H]), sig(gz[3 * H:])
    w_p = np.asarray(model.lstm.w_p[...], np.float64)
    w_h = np.asarray(model.lstm.w_h[...], np.float64)
    sf = model.lstm.forget_max * sf  # the forget gate's ceiling (model.lstm_min_decay)
    A = np.diag(sf) + si[:, None] * w_h[:, 2 * H:3 * H].T * so[None, :]
    b = si * w_p[2 * H:3 * H]
    J = np.eye(H)  # d(layer input)/dh, carried through Q at h = 0
    a0 = None
    for layer in model.q.layers[:-1]:
        w = np.asarray(layer.kernel[...], np.float64)
        bias = np.asarray(layer.bias[...], np.float64)
        a0 = bias if a0 is None else (a0 / (1.0 + np.exp(-a0))) @ w + bias
        J = (J @ w) * _silu_slope(a0)[None, :]
    q = so * (J @ np.asarray(model.q.layers[-1].kernel[...], np.float64))[:, 0]
    return A, b, q


def _lstm_matrix(loaded, lam, k1, g1, *, sim: SimConfig, first: bool = False) -> np.ndarray:
    """M(lam) of the linearised DeepONet-LSTM loop, X_j = [u_j, U_{j-1}, c_{j-1}]; with a time
    weight in the normaliser, the loop after its window (the weight held at its last value)."""
    _check_sim(loaded, lam, sim)
    nrm = loaded.params["norm"]
    w = float(np.exp(np.asarray(nrm.log_w, np.float64)[-1]))
    A, b, q = lstm_linearisation(loaded, lam)
    Phi, Gam, c, c_N = _plant(lam, k1, g1, sim)
    m, H = Phi.shape[0], A.shape[0]
    n = m + 1 + H
    P = np.zeros(n)  # p~_j over X_j
    P[:m], P[m] = c, c_N
    P *= w / float(nrm.p_scale)
    if first:  # the cell reads p_0 weighted
        P *= nnx.merge(loaded.controller.graphdef, loaded.params["net"]).first_weight
    C = np.outer(b, P)  # c_j over X_j
    C[:, m + 1:] += A
    Urow = (float(nrm.U_scale) / w) * (q @ C)
    M = np.zeros((n, n))
    M[:m, :m] = Phi
    M[:m] += np.outer(Gam, Urow)
    M[m] = Urow
    M[m + 1:] = C
    return M


def decay_rate(M: np.ndarray, dt: float) -> float:
    """log(spectral radius) / dt in s^-1: negative is exponentially stable."""
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    return float(np.log(rho) / dt) if rho > 0 else -np.inf


def plant_rate(M: np.ndarray, n_plant: int, dt: float, *, share: float = 0.01) -> float:
    """The decay rate (s^-1) of the slowest closed-loop mode in which the plant states take
    part: modal participation factors |v_ik w_ik| / |w_i . v_i| (right and left eigenvectors;
    invariant to the scaling of each state) summed over the first ``n_plant`` states, modes
    with a plant share >= ``share`` only.  ``decay_rate`` bounds the whole state, controller
    memory included; a filter mode that the loop barely drives or sees can set it while the
    plant decays faster, which this rate shows."""
    ev, V = np.linalg.eig(M)
    W = np.linalg.inv(V).T  # left eigenvectors as columns, normalised so that W^T V = I
    part = np.abs(V * W)  # (state, mode): participation of state k in mode i
    plant = part[:n_plant].sum(axis=0) / part.sum(axis=0)
    keep = plant >= share
    return float(np.max(np.log(np.abs(ev[keep]))) / dt)


def iterate(M: np.ndarray, u0_grid, *, sim: SimConfig, n_steps: int,
            M_first: np.ndarray | None = None) -> np.ndarray:
    """U_j for j = 0..n_steps-1 from u(., 0) = u0 (equispaced grid), zero controller memory:
    the closed loop run by the matrix (the first step by ``M_first`` when given), for
    comparison with the simulator."""
    m = sim.n_cheb - 1
    to = operators(sim).to_cheb  # the simulator's equispaced -> Chebyshev interpolation
    X = np.zeros(M.shape[0])
    X[:m] = (to @ np.asarray(u0_grid, np.float64))[1:-1]
    out = []
    for j in range(n_steps):
        X = (M if j or M_first is None else M_first) @ X
        out.append(X[m])
    return np.asarray(out)


