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

A loop can pass and still climb back after Table 1's horizon before it decays: the rows also
say how far (:func:`climb`: the largest norm u from T = 2 s on over norm u(2)), and
:func:`summary` names every climb of :data:`CLIMB` or more.  The verdict does not use it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from rdjax.eval.cases import ORDER, evaluate_cases, table1_cases

FLOOR = 1e-6  # below this norm u the loop has decayed, whatever it does next
CLIMB = 2.0  # summary() names a loop whose norm u climbs back to this x its value at Table 1's T


def marks(T: float) -> tuple[float, float]:
    """(t_mid, window) for a horizon T: (5, 10) at T = 30 s, at most T / 3 each."""
    return min(5.0, T / 3), min(10.0, T / 3)


def climb(t: np.ndarray, l2: np.ndarray, t_ref: float, *, floor: float = FLOOR) -> dict:
    """How far norm u climbs back after ``t_ref`` (Table 1's horizon): its largest value from
    t_ref on (l2_peak, at t_peak) over its value at t_ref (``climb``, 1 where it only falls).
    ``climb`` is None where that largest value is below ``floor`` (a loop that has decayed,
    whose ratios are float noise) or not finite (one that blew up: its verdict says so)."""
    i = int(np.argmin(np.abs(t - t_ref)))
    j = i + int(np.argmax(l2[i:]))
    ref, peak = float(l2[i]), float(l2[j])
    ratio = peak / ref if np.isfinite(peak) and peak > floor and ref > 0 else None
    return dict(t_ref=float(t[i]), l2_ref=ref, t_peak=float(t[j]), l2_peak=peak, climb=ratio)


def verdict(t: np.ndarray, l2: np.ndarray, *, floor: float = FLOOR,
            window: float | None = None, t_ref: float | None = None) -> dict:
    """The check on one trajectory of norm u (times t, increasing, from 0); ``window`` (s)
    replaces the look-back of ``marks`` (the robustness study asks of the last 5 s); with
    ``t_ref``, the row also holds :func:`climb`'s fields."""
    T = float(t[-1])
    t_mid, w = marks(T)
    window = w if window is None else window
    at = lambda s: float(l2[int(np.argmin(np.abs(t - s)))])
    mid, before, end = at(t_mid), at(T - window), float(l2[-1])
    grows = not np.isfinite(end) or (end > floor and end > before)  # inf / NaN: blew up
    down = end <= mid / 10 or end < floor
    v = "grows" if grows else ("decays" if down else "stalls")
    row = dict(t_mid=t_mid, l2_mid=mid, t_before=T - window, l2_before=before, T=T,
               l2_end=end, verdict=v)
    return row if t_ref is None else {**row, **climb(t, l2, t_ref, floor=floor)}


def verdicts(sim, controllers: dict, params: dict, lams, u0s, *, T: float) -> dict:
    """{controller: [the verdict dict of case i]} for the cases (lams, u0s) (arrays
    (N, nx)) run to ``T``: every controller given, and backstepping; controllers in
    :data:`rdjax.eval.cases.ORDER`'s order, others after them.  Each row also says how far
    the loop climbs after ``sim.T``, Table 1's horizon (:func:`climb`)."""
    long = replace(sim, T=T)
    _, tr = evaluate_cases(lams, u0s, cfg=long, controllers=controllers, params=params,
                           chunk=len(lams))
    t = np.asarray(long.t)
    names = [n for n in ORDER if n in tr] + [n for n in tr if n not in ORDER]
    return {name: [verdict(t, l2, t_ref=sim.T) for l2 in tr[name].l2] for name in names}


def long_horizon(sim, controllers: dict, params: dict, nus, *, T: float) -> list[dict]:
    """One row per (nu, controller) on Table 1's cases, backstepping and open loop included:
    the verdict and the norms it read."""
    lams, u0s = table1_cases(sim.x, nus)
    by = verdicts(sim, controllers, params, lams, u0s, T=T)
    return [dict(nu=float(nu), controller=name, **by[name][i])
            for i, nu in enumerate(nus) for name in by]


def climbing(rows: list[dict]) -> list[dict]:
    """The rows whose norm u climbs back to :data:`CLIMB` x its value at t_ref or more."""
    return [r for r in rows if r["climb"] is not None and r["climb"] >= CLIMB]


def climb_text(row: dict) -> str:
    """A row's climb as a table cell: "5.0x at 6.5 s", "1" where norm u only falls after
    t_ref, "-" where it has decayed below the floor (or blew up)."""
    c = row["climb"]
    if c is None:
        return "-"
    return "1" if row["t_peak"] == row["t_ref"] else f"{c:.1f}x at {row['t_peak']:g} s"


def markdown(rows: list[dict]) -> str:
    if not rows:
        return ""
    r0 = rows[0]
    lines = [f"| nu | controller | norm u({r0['t_mid']:g}) | norm u({r0['t_before']:g}) | "
             f"norm u({r0['T']:g}) | verdict | largest norm u after {r0['t_ref']:g} s / "
             f"norm u({r0['t_ref']:g}) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['nu']:g} | {r['controller']} | {r['l2_mid']:.2e} | "
                     f"{r['l2_before']:.2e} | {r['l2_end']:.2e} | {r['verdict']} | "
                     f"{climb_text(r)} |")
    return "\n".join(lines) + "\n"


def summary(rows: list[dict]) -> str:
    """One line: which controllers fail the check, where."""
    bad = {}
    for r in rows:
        if r["verdict"] != "decays":
            bad.setdefault(r["controller"], []).append(f"{r['verdict']} at nu {r['nu']:g}")
    T = rows[0]["T"] if rows else 0
    if not bad:
        line = f"long horizon (T = {T:g} s): every controller decays"
    else:
        line = f"long horizon (T = {T:g} s): " + "; ".join(
            f"{k} {', '.join(v)}" for k, v in bad.items()) + "; the others decay"
    climbs = [f"{r['controller']} {r['climb']:.1f}x at nu {r['nu']:g}" for r in climbing(rows)]
    if climbs:
        line += (f"; climbing back after T = {rows[0]['t_ref']:g} s to {CLIMB:g}x or more: "
                 + ", ".join(climbs))
    return line
