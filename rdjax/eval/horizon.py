"""The long-horizon check: does a closed loop keep decaying after Table 1's horizon?

Table 1 and the "stabilised" fraction look at norm u at T = 2 s only.  A controller whose
closed loop leaves a residual (an LSTM whose memory does not forget, a bias through its
gates, the float32 floor of its state) passes there and then stalls, or creeps up.  Each
controller is run on Table 1's cases (lam = 50 cos(nu arccos x), u0 = sin(pi x)) to
``T_long`` and judged by :func:`verdict`:

    decays   norm u(T_long) <= norm u(t_mid) / 10, or below ``FLOOR``, and, where above
             FLOOR, not larger than at T_long - window
    grows    above FLOOR and larger at T_long than at T_long - window
    stalls   otherwise (neither 10x down nor growing)

with t_mid = 5 s and window = 10 s for T_long = 30 s (a third of T_long where that is
shorter, for short test horizons).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rdjax.eval.cases import ORDER, evaluate_cases, table1_cases

FLOOR = 1e-6  # below this norm u the loop has decayed, whatever it does next


def marks(T: float) -> tuple[float, float]:
    """(t_mid, window) for a horizon T: (5, 10) at T = 30 s, at most T / 3 each."""
    return min(5.0, T / 3), min(10.0, T / 3)


def verdict(t: np.ndarray, l2: np.ndarray, *, floor: float = FLOOR,
            window: float | None = None) -> dict:
    """The check on one trajectory of norm u (times t, increasing, from 0); ``window`` (s)
    replaces the look-back of ``marks`` (the robustness study asks of the last 5 s)."""
    T = float(t[-1])
    t_mid, w = marks(T)
    window = w if window is None else window
    at = lambda s: float(l2[int(np.argmin(np.abs(t - s)))])
    mid, before, end = at(t_mid), at(T - window), float(l2[-1])
    grows = not np.isfinite(end) or (end > floor and end > before)  # inf / NaN: blew up
    down = end <= mid / 10 or end < floor
    v = "grows" if grows else ("decays" if down else "stalls")
    return dict(t_mid=t_mid, l2_mid=mid, t_before=T - window, l2_before=before, T=T,
                l2_end=end, verdict=v)


def verdicts(sim, controllers: dict, params: dict, lams, u0s, *, T: float) -> dict:
    """{controller: [the verdict dict of case i]} for the cases (lams, u0s) (arrays
    (N, nx)) run to ``T``: every controller given, and backstepping; controllers in
    :data:`rdjax.eval.cases.ORDER`'s order, others after them."""
    long = replace(sim, T=T)
    _, tr = evaluate_cases(lams, u0s, cfg=long, controllers=controllers, params=params,
                           chunk=len(lams))
    t = np.asarray(long.t)
    names = [n for n in ORDER if n in tr] + [n for n in tr if n not in ORDER]
    return {name: [verdict(t, l2) for l2 in tr[name].l2] for name in names}


def long_horizon(sim, controllers: dict, params: dict, nus, *, T: float) -> list[dict]:
    """One row per (nu, controller) on Table 1's cases, backstepping and open loop included:
    the verdict and the norms it read."""
    lams, u0s = table1_cases(sim.x, nus)
    by = verdicts(sim, controllers, params, lams, u0s, T=T)
    return [dict(nu=float(nu), controller=name, **by[name][i])
            for i, nu in enumerate(nus) for name in by]


def markdown(rows: list[dict]) -> str:
    if not rows:
        return ""
    r0 = rows[0]
    lines = [f"| nu | controller | norm u({r0['t_mid']:g}) | norm u({r0['t_before']:g}) | "
             f"norm u({r0['T']:g}) | verdict |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['nu']:g} | {r['controller']} | {r['l2_mid']:.2e} | "
                     f"{r['l2_before']:.2e} | {r['l2_end']:.2e} | {r['verdict']} |")
    return "\n".join(lines) + "\n"


def summary(rows: list[dict]) -> str:
    """One line: which controllers fail the check, where."""
    bad = {}
    for r in rows:
        if r["verdict"] != "decays":
            bad.setdefault(r["controller"], []).append(f"{r['verdict']} at nu {r['nu']:g}")
    T = rows[0]["T"] if rows else 0
    if not bad:
        return f"long horizon (T = {T:g} s): every controller decays"
    return f"long horizon (T = {T:g} s): " + "; ".join(
        f"{k} {', '.join(v)}" for k, v in bad.items()) + "; the others decay"
