"""The independent plant (SimConfig(plant="fd")): second-order finite differences on a uniform
grid, the Dirichlet node as the actuation and the one-sided difference for p = u_x(0).  Known
answers, second-order convergence to the Chebyshev plant, the exact exponential against a stiff
ODE solver, and refusal of bad settings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rdjax.numerics.families import chebyshev_lam
from rdjax.numerics.grid import Grid
from rdjax.numerics.kernels import gains
from rdjax.numerics.propagator import collocate, fd_operators, operators
from rdjax.numerics.simulate import BACKSTEPPING, OPEN_LOOP, SimConfig, simulate_jit

X = np.linspace(0.0, 1.0, 101)
SIN = np.sin(np.pi * X)
SIN[-1] = 0.0


def rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(np.asarray(b))))


def test_constant_lam_discrete_mode_is_exact():
    """sin(pi x_i) is an eigenvector of the second difference with eigenvalue
    -(4/h^2) sin^2(pi h/2): for constant lam the FD open loop is exactly that mode decaying, and
    p is the one-sided difference (4 sin(pi h) - sin(2 pi h)) / (2h) of it."""
    N, lam0 = 51, 12.0
    h = 1.0 / (N - 1)
    tr = simulate_jit(jnp.full(101, lam0), jnp.asarray(SIN), controller=OPEN_LOOP,
                      cfg=SimConfig(T=0.5, plant="fd", n_fd=N))
    mu = lam0 - 4.0 / h**2 * np.sin(np.pi * h / 2) ** 2
    t = np.asarray(tr.t)
    assert rel(tr.l2, np.exp(mu * t) / np.sqrt(2.0)) < 1e-10  # trapezoid of sin^2 = 1/2
    p_mode = (4 * np.sin(np.pi * h) - np.sin(2 * np.pi * h)) / (2 * h)
    assert rel(tr.p, p_mode * np.exp(mu * t)) < 1e-10
    assert abs(mu - (lam0 - np.pi**2)) > 1e-3  # ... which is not the continuous rate


@pytest.mark.parametrize("nodes", [
    (101, 201),
    pytest.param((51, 101, 201, 401), marks=pytest.mark.slow, id="51-401"),
])
def test_converges_to_the_chebyshev_plant_at_second_order(nodes):
    """Backstepping closed loop at nu = 6.5 on the FD plant against the same loop on the
    Chebyshev plant (converged to ~1e-6), T = 0.2 s: the errors in p(t) (max over t, relative)
    and in norm u(T) (relative to norm u0) fall 4x per halving of h (measured: norm u(T)
    7.5e-2, 1.7e-2, 4.2e-3, 1.0e-3 at N = 51, 101, 201, 401; p 2.7e-2 ... 3.7e-4)."""
    lam = chebyshev_lam(6.5, X)
    u0 = jnp.asarray(SIN)
    ref = simulate_jit(lam, u0, cfg=SimConfig(T=0.2), controller=BACKSTEPPING)
    e_p, e_u = [], []
    for N in nodes:
        tr = simulate_jit(lam, u0, cfg=SimConfig(T=0.2, plant="fd", n_fd=N),
                          controller=BACKSTEPPING, save_fields=N == 201)
        e_p.append(rel(tr.p, ref.p))
        e_u.append(abs(float(tr.l2[-1] - ref.l2[-1])) / float(ref.l2[0]))
        if N == 201:
            fine = tr
    for e in (e_p, e_u):
        slopes = np.log2(np.asarray(e[:-1]) / np.asarray(e[1:]))
        assert np.all(np.abs(slopes - 2.0) < 0.2), (e, slopes)
    assert 3e-3 < e_u[nodes.index(201)] < 6e-3, e_u
    # N = 201 and the 101-point data grid nest: the field there is the FD solution at every
    # other node (u(0) = 0, u(1) = U), and the trapezoid rule on it is within O(h^2) of norm u
    np.testing.assert_allclose(fine.u_xt[-1], fine.uT, atol=1e-14)
    assert float(fine.uT[0]) == 0.0 and abs(float(fine.uT[-1] - fine.U[-1])) < 1e-12
    n101 = float(jnp.sqrt(jnp.asarray(Grid(101).weights) @ fine.uT**2))
    assert abs(n101 / float(fine.l2[-1]) - 1) < 1e-3


@pytest.mark.slow  # diffrax's compile alone is ~15 s here
def test_exact_exponential_equals_a_stiff_ode_solve():
    """The FD plant and the observer it drives, written as the textbook right-hand side (no
    block matrices), integrated by diffrax (Kvaerno5, tight tolerances): the simulator's exact
    one-period exponential gives the same U and p."""
    import diffrax

    N = 41
    cfg = SimConfig(T=0.1, plant="fd", n_fd=N)
    lam = chebyshev_lam(6.5, X)
    k1, g1 = gains(lam)
    tr = simulate_jit(lam, jnp.asarray(SIN), cfg=cfg, controller=BACKSTEPPING)

    o, fo = operators(cfg), fd_operators(N, 101, cfg.n_cheb, cfg.interp_order)
    c = collocate(lam, k1, g1, o)
    h = 1.0 / (N - 1)
    lam_f = jnp.asarray(fo.from_grid) @ lam
    D2ii, D2iN, cp = (jnp.asarray(a) for a in (o.D2ii, o.D2iN, o.cp_int))
    m = cfg.n_cheb - 1

    def law(uh):
        return c.row @ uh

    def p_of(u):  # (-3 u_0 + 4 u_1 - u_2) / (2h), u_0 = 0
        return (4 * u[0] - u[1]) / (2 * h)

    def rhs(t, z, args):
        u, uh = z[: N - 2], z[N - 2:]
        U = law(uh)
        full = jnp.concatenate([jnp.zeros(1), u, U[None]])
        u_t = (full[:-2] - 2 * full[1:-1] + full[2:]) / h**2 + lam_f[1:-1] * u
        innov = p_of(u) - (cp @ uh + o.cp_N * U)
        uh_t = D2ii @ uh + D2iN * U + c.Ap.diagonal() * uh - D2ii.diagonal() * uh + c.g * innov
        return jnp.concatenate([u_t, uh_t])

    z0 = jnp.concatenate([(jnp.asarray(fo.from_grid) @ jnp.asarray(SIN))[1:-1], jnp.zeros(m)])
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(rhs), diffrax.Kvaerno5(), t0=0.0, t1=cfg.T, dt0=1e-6, y0=z0,
        saveat=diffrax.SaveAt(ts=jnp.asarray(cfg.t)),
        stepsize_controller=diffrax.PIDController(rtol=1e-11, atol=1e-13), max_steps=100000)
    U_ref = jax.vmap(lambda z: law(z[N - 2:]))(sol.ys)
    p_ref = jax.vmap(lambda z: p_of(z[: N - 2]))(sol.ys)
    assert rel(tr.U, U_ref) < 1e-8
    assert rel(tr.p, p_ref) < 1e-8


def test_bad_plant_settings_refused():
    with pytest.raises(ValueError, match="plant must be one of chebyshev, fd"):
        SimConfig(plant="spectral")
    with pytest.raises(ValueError, match="n_fd"):
        SimConfig(plant="fd", n_fd=3)
    with pytest.raises(ValueError, match="input_delay"):
        SimConfig(input_delay=-1)
    with pytest.raises(ValueError, match="control periods"):
        SimConfig(control_every=2, input_delay=3)
