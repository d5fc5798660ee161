# %% [markdown]
# # Training a small policy against the environment: imitation of backstepping (DAgger)
#
# A short, honest run of what ``rdjax.env`` is for: a policy trained against the plant
# from outside the simulator, then run in closed loop beside digital backstepping and a
# committed network (``paper-mod``, the paper's DeepONet-LSTM recipe at the same 2 ms period).
#
# The policy (``ModalPolicy``, 2,793 fitted weights) is a sampled controller of the
# simulator's ``Controller`` protocol, so the environment runs it like any rdjax controller:
# U_k = w(lam) . f_k, f_k = [p_k, p_{k-1}, p_{k-2}, 30 first-order modes of p on a fixed grid
# of poles (decay 4 to 200 1/s, 0 to 60 rad/s: the compensator's lightly damped pair lies in
# it)], the weights linear in 48 fixed random features of lam (11 sensors).  It is fitted to
# the label the environment observes, U_bs (the backstepping law on its observer state), by
# exact weighted least squares (weight 1 / ||u(t_k)||^2: the law is linear, and its relative
# error late in an episode decides stability as much as early on).  Round 0 collects
# episodes under digital backstepping; each later round (DAgger) runs the current policy,
# adds its episodes labelled by the same U_bs, and refits on everything.
#
#     python experiments/env_imitation.py --out runs/env_imitation
#
# prints one JSON line per round and per evaluated controller, writes ``results.json`` and
# ``closed_loop.png`` into ``--out``.  About 100 s on the shared 2-core CPU with the
# defaults (docs/results/environment.md has what it reached).
#
# From Python, ``main(argv)`` returns the rows (controller, nu or "test", norm_uT,
# E_U against digital backstepping, stabilised fraction on the test plants).

# %%
import argparse
import dataclasses
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import rdjax  # noqa: F401  (float64 for the numerics)
from rdjax.cli.common import run_experiment
from rdjax.env import EnvConfig, Environment, digital_backstepping, model_policy, rollout_batch
from rdjax.env.policy import ControllerPolicy
from rdjax.errors import UserError
from rdjax.eval.cases import table1_cases
from rdjax.io import atomic_write_json
from rdjax.numerics.propagator import Feedback

NUS = (4.3, 6.5, 8.8)  # Table 1's cases


def parse_args(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True, metavar="DIR", help="results.json, closed_loop.png")
    ap.add_argument("--dt", type=float, default=2e-3, help="control period (paper-mod: 2 ms)")
    ap.add_argument("--episodes", type=int, default=96, help="episodes per DAgger round")
    ap.add_argument("--rounds", type=int, default=4, help="DAgger rounds (0: expert only)")
    ap.add_argument("--features", type=int, default=48, help="random features of lam")
    ap.add_argument("--test", type=int, default=64, help="held-out random plants")
    ap.add_argument("--model", default="paper-mod", help="the committed network beside it")
    ap.add_argument("--seed", type=int, default=0)
    return ap.parse_args(argv)


# %% the policy: a sampled controller of the simulator's protocol
SIGMAS = (-4.0, -10.0, -20.0, -40.0, -80.0, -200.0)  # decay rates of the modes (1/s)
OMEGAS = (0.0, 15.0, 30.0, 45.0, 60.0)  # their angular frequencies (rad/s)


@dataclasses.dataclass(frozen=True)
class ModalPolicy:
    """U_k = w(lam) . f_k: a linear law of the measured history, f_k = [p_k, p_{k-1},
    p_{k-2}, the modes x_j(t_k)], x_j <- exp(s_j dt) x_j + dt p_k on a fixed grid of poles
    s_j = sigma + i omega (real and imaginary parts), spanning the compensator's own (a
    lightly damped pair, -10 to -36 1/s, 15 to 52 rad/s across the family).  The weights
    depend on lam through fixed random features: w(lam) = [tanh(s(lam) R + c), 1] Theta,
    s = lam at ``n_sensors`` points / 50.  Only Theta is fitted."""

    dt: float
    n_sensors: int = 11
    n_features: int = 48
    feedback: Feedback = Feedback.NONE

    @property
    def poles(self):
        return np.array([complex(sg, om) for sg in SIGMAS for om in OMEGAS])

    @property
    def n_taps(self) -> int:
        real = sum(1 for z in self.poles if z.imag == 0)
        return 3 + real + 2 * (len(self.poles) - real)

    def features_of(self, params, lam):
        idx = np.linspace(0, lam.shape[-1] - 1, self.n_sensors).round().astype(int)
        h = jnp.tanh((lam[..., idx] / 50.0) @ params["R"] + params["c"])
        return jnp.concatenate([h, jnp.ones(h.shape[:-1] + (1,), h.dtype)], axis=-1)

    def _advance(self, state, p):
        x, p1, p2 = state
        x = jnp.asarray(np.exp(self.poles * self.dt)) * x + self.dt * p[..., None]
        cplx = self.poles.imag != 0
        f = jnp.concatenate([jnp.stack([p, p1, p2], -1), x.real,
                             x.imag[..., np.nonzero(cplx)[0]]], -1)
        return (x, p, p1), f

    def init(self, params, lam):
        w = self.features_of(params, lam) @ params["Theta"]
        zero = jnp.zeros((), lam.dtype)
        return (jnp.zeros(len(self.poles), jnp.complex128), zero, zero), w

    def step(self, params, state, p):
        mem, w = state
        mem, f = self._advance(mem, p)
        return (mem, w), w @ f

    def windows(self, p):
        """The features f_k along sequences p (B, N) -> (B, N, n_taps)."""
        B = p.shape[0]
        zero = jnp.zeros((B,), p.dtype)
        mem0 = (jnp.zeros((B, len(self.poles)), jnp.complex128), zero, zero)
        _, f = jax.lax.scan(lambda m, pk: self._advance(m, pk), mem0, p.T)
        return jnp.moveaxis(f, 0, 1)


def init_params(key, pol: ModalPolicy):
    k1, k2 = jax.random.split(key)
    return {"R": 2.0 * jax.random.normal(k1, (pol.n_sensors, pol.n_features))
                 / np.sqrt(pol.n_sensors),
            "c": jax.random.uniform(k2, (pol.n_features,), minval=-1.0, maxval=1.0),
            "Theta": jnp.zeros((pol.n_features + 1, pol.n_taps))}


# %% data and fit
def collect(env, policy, params, keys):
    """(lam (B, nx), p (B, N), label U_bs (B, N), weight (B, N)) of a batch of episodes: the
    weight 1 / ||u(t_k)||^2 makes the fit scale-free (the law is linear; its relative error
    late in the episode decides stability as much as early on), and 0 after a blow-up."""
    ro = jax.jit(rollout_batch, static_argnums=(0, 1))(env, policy, params, keys)
    sl = env.config.obs_slices()
    p = ro.obs[:, :-1, 0]
    label = ro.obs[:, :-1, sl["U_bs"].start]
    alive = jnp.cumsum(ro.info["terminated"], axis=1) == 0
    alive = jnp.concatenate([jnp.ones_like(alive[:, :1]), alive[:, :-1]], 1)
    l2 = jnp.concatenate([ro.info["l2"][:, :1], ro.info["l2"][:, :-1]], 1)  # ||u(t_k)||
    return ro.final.lam, p, label, jnp.where(alive, 1.0 / jnp.maximum(l2, 1e-12) ** 2, 0.0)


@functools.partial(jax.jit, static_argnums=0)
def normal_equations(pol, params, lam, p, y, wgt):
    """One batch's share of the weighted least-squares problem for Theta (U = h Theta f)."""
    h = pol.features_of(params, lam)  # (B, F)
    X = pol.windows(p)  # (B, N, taps)
    WX = wgt[..., None] * X
    G = jnp.einsum("bni,bnj->bij", WX, X)
    g = jnp.einsum("bni,bn->bi", WX, y)
    A = jnp.einsum("bfh,bij->fihj", h[:, :, None] * h[:, None, :], G)
    rhs = jnp.einsum("bf,bi->fi", h, g)
    yy = jnp.sum(wgt * y * y)
    return A, rhs, yy


def fit(pol, params, eqs, ridge=1e-8):
    """Theta minimising sum w (U - U_bs)^2 over every batch so far (exact, ridge-regularised);
    returns (params, the weighted relative squared error)."""
    A, rhs, yy = (sum(e[i] for e in eqs) for i in range(3))
    F, H = A.shape[0], A.shape[1]
    A2 = A.reshape(F * H, F * H)
    A2 = A2 + ridge * jnp.trace(A2) / (F * H) * jnp.eye(F * H)
    theta = jnp.linalg.solve(A2, rhs.reshape(-1))
    rel = (yy - 2 * theta @ rhs.reshape(-1) + theta @ A.reshape(F * H, F * H) @ theta) / yy
    return {**params, "Theta": theta.reshape(F, H)}, float(rel)


def evaluate(env, controllers, test_keys):
    """Rows: each controller on Table 1's cases and on held-out random plants."""
    lams, u0s = table1_cases(env.x, NUS)
    lams, u0s = jnp.asarray(lams), jnp.asarray(u0s)
    keys = jax.random.split(jax.random.key(0), len(NUS))
    runs, rows = {}, []
    for name, (pol, prm) in controllers.items():
        run = jax.jit(rollout_batch, static_argnums=(0, 1))
        ro = run(env, pol, prm, keys, lams, u0s)
        te = run(env, pol, prm, test_keys)
        runs[name] = ro
        n0 = te.info["l2"][:, 0]  # near ||u0||: after one period
        ratio = np.asarray(te.info["l2"][:, -1] / n0)
        rows.append({"controller": name, "nu": "test", "n": len(ratio),
                     "stabilised": float(np.mean(ratio < 0.1)),
                     "median_norm_uT_over_u0": float(np.median(ratio))})
        runs[name + "/test"] = te
    ref = runs["digital-backstepping"]
    for name in controllers:
        ro = runs[name]
        for i, nu in enumerate(NUS):
            E_U = float(jnp.linalg.norm(ro.U[i] - ref.U[i]) / jnp.linalg.norm(ref.U[i]))
            rows.append({"controller": name, "nu": nu, "norm_uT": float(ro.info["l2"][i, -1]),
                         "E_U_vs_digital": E_U})
    return rows, runs


def plot(env, runs, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(1, env.config.n_steps + 1) * env.config.dt
    fig, ax = plt.subplots(2, len(NUS), figsize=(4 * len(NUS), 6), sharex=True)
    styles = {"digital-backstepping": ("k", "-"), "imitation": ("C1", "--")}
    for name, ro in runs.items():
        if name.endswith("/test"):
            continue
        c, ls = styles.get(name, ("C0", ":"))
        for i, nu in enumerate(NUS):
            ax[0, i].semilogy(t, np.asarray(ro.info["l2"][i]), color=c, ls=ls, label=name)
            ax[1, i].plot(t, np.asarray(ro.U[i]), color=c, ls=ls, label=name)
            ax[0, i].set_title(f"nu = {nu}")
    ax[0, 0].set_ylabel("||u(t)||")
    ax[1, 0].set_ylabel("U(t)")
    for a in ax[1]:
        a.set_xlabel("t (s)")
    ax[0, 0].legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)  # atomic
    plt.close(fig)


def main(argv=None):
    a = parse_args(argv)
    if a.rounds < 0 or a.episodes < 1 or a.features < 1 or a.test < 1:
        raise UserError("need --rounds >= 0 and --episodes, --features, --test >= 1")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    env = Environment(EnvConfig(T=2.0, dt=a.dt, observe_backstepping=True))
    pol = ModalPolicy(dt=a.dt, n_features=a.features)
    learner = ControllerPolicy(pol)
    expert = digital_backstepping(env)
    key = jax.random.key(a.seed)
    key, k_init, k_test = jax.random.split(key, 3)
    params = init_params(k_init, pol)
    eqs, log = [], []
    for r in range(a.rounds + 1):
        key, k = jax.random.split(key)
        keys = jax.random.split(k, a.episodes)
        lam, p, y, wgt = (collect(env, expert, None, keys) if r == 0 else
                          collect(env, learner, params, keys))
        if r:  # how the policy fitted so far did on its own episodes
            stab = float(jnp.mean(wgt[:, -1] > 0))
            log[-1]["own_episodes_not_blown_up"] = stab
        eqs.append(normal_equations(pol, params, lam, p, y, wgt))
        params, rel = fit(pol, params, eqs)
        log.append({"round": r, "episodes": a.episodes * (r + 1), "weighted_rel_sq_err": rel,
                    "seconds": round(time.perf_counter() - t0, 1)})
    controllers = {"digital-backstepping": (expert, None), "imitation": (learner, params)}
    try:
        controllers[a.model] = model_policy(a.model, env)
    except UserError as e:  # another period: evaluate without it
        log.append({"note": f"{a.model} left out: {e}"})
    test_keys = jax.random.split(k_test, a.test)
    rows, runs = evaluate(env, controllers, test_keys)
    plot(env, runs, out / "closed_loop.png")
    n_w = int(params["Theta"].size)
    atomic_write_json(out / "results.json", {
        "command": "python experiments/env_imitation.py "
                   + " ".join(sys.argv[1:] if argv is None else argv),
        "args": vars(a), "policy_weights": n_w, "training": log, "rows": rows,
        "seconds": round(time.perf_counter() - t0, 1)})
    return log + rows


if __name__ == "__main__":
    run_experiment(main)
