"""Summaries of the robustness study's rows (``rdjax.eval.robustness``): the mismatch margins
each controller survives, its E_U over the amplitude of u0, where it is not stabilised, and the
markdown tables `rdjax robustness` writes.  A controller counts as stabilised when
||u(T)|| <= 1e-2 (``rdjax.eval.metrics.stabilised``)."""

from __future__ import annotations

import numpy as np

from rdjax.eval.metrics import stabilised
from rdjax.eval.robustness import AMPLITUDE, BIAS, DELAY, FD, LAM, LONG, NU, Row

MISMATCH = (FD, LAM, NU, DELAY, BIAS, LONG)  # the scenarios run on a plant other than the told one


def margins(rows: list[Row]) -> dict[str, dict]:
    """Per controller, the mismatch each survives (stabilised at every nu of the scenario):
    {"eps": (most negative, most positive eps with every eps between it and 0 survived; 0
    where the first fails), "nu_offsets": the offsets survived, "delay": the largest number
    of periods with every smaller one survived, "bias": likewise the largest bias, "fd": the
    fd plant survived, "long_decays": the long rows' nu where norm u decays}."""
    out: dict[str, dict] = {}
    by: dict[tuple, list[Row]] = {}
    for r in rows:
        by.setdefault((r.controller, r.scenario), []).append(r)
    ok = {key: all(stabilised(r.l2T) for r in rs) for key, rs in by.items()}

    def upto(name, prefix, values):  # the largest |v| with every smaller one survived
        best = 0.0
        for v in sorted(values, key=abs):
            keys = [key for key in ok if key[0] == name and key[1].startswith(prefix)
                    and by[key][0].param == v]
            if not keys or not all(ok[key] for key in keys):
                break
            best = v
        return best

    for name in dict.fromkeys(r.controller for r in rows):
        mine = {key[1]: v for key, v in ok.items() if key[0] == name}
        if not any(s.startswith(MISMATCH) for s in mine):
            continue
        params = lambda prefix, name=name, mine=mine: sorted({by[(name, s)][0].param for s in mine
                                        if s.startswith(prefix)})
        eps = params(LAM)
        out[name] = {
            "eps": (upto(name, LAM, [e for e in eps if e < 0]),
                    upto(name, LAM, [e for e in eps if e > 0])),
            "nu_offsets": [by[(name, s)][0].param for s in mine if s.startswith(NU) and mine[s]],
            "delay": upto(name, DELAY, params(DELAY)),
            "bias": upto(name, BIAS, params(BIAS)),
            "fd": next((v for s, v in mine.items() if s.startswith(FD)), None),
            "long_decays": [r.nu for s in mine if s.startswith(LONG) for r in by[(name, s)]
                            if r.verdict == "decays"],
            "long_nus": [r.nu for s in mine if s.startswith(LONG) for r in by[(name, s)]],
        }
    return out


def amplitude_errors(rows: list[Row]) -> dict[str, dict[float, float]]:
    """controller -> {a: its largest E_U over nu at u0 = a sin(pi x)}, a = 1 read from the
    nominal rows (backstepping, the reference, and the open loop left out)."""
    out: dict[str, dict[float, float]] = {}
    for r in rows:
        if r.controller in ("backstepping", "open-loop"):  # the reference; E_U = 1
            continue
        if r.scenario.startswith(AMPLITUDE):
            a = r.param
        elif r.scenario == "nominal":
            a = 1.0
        else:
            continue
        d = out.setdefault(r.controller, {})
        d[a] = max(d.get(a, -np.inf), r.E_U) if np.isfinite(r.E_U) else np.inf
    return {n: dict(sorted(d.items())) for n, d in out.items() if len(d) > 1}


def amplitude_markdown(rows: list[Row]) -> str:
    amp = amplitude_errors(rows)
    if not amp:
        return ""
    a_s = sorted({a for d in amp.values() for a in d})
    lines = ["| controller | " + " | ".join(f"E_U at a = {a:g}" for a in a_s) + " |",
             "|---|" + "---|" * len(a_s)]
    for name, d in amp.items():
        lines.append(f"| {name} | " + " | ".join(
            f"{d[a]:.2e}" if a in d else "-" for a in a_s) + " |")
    return "\n".join(lines) + "\n"


def margins_markdown(rows: list[Row]) -> str:
    mg = margins(rows)
    if not mg:
        return ""
    g = lambda v: "none" if v == 0 else f"{v:+g}"
    lines = ["| controller | fd plant | eps survived (down / up) | nu offsets survived | "
             "delay survived (periods) | bias survived | long horizon: decays at nu |",
             "|---|---|---|---|---|---|---|"]
    for name, d in mg.items():
        long = ", ".join(f"{v:g}" for v in d["long_decays"]) if d["long_nus"] else "-"
        if d["long_nus"] and len(d["long_decays"]) == len(d["long_nus"]):
            long = "all (" + long + ")"
        lines.append(
            f"| {name} | {'-' if d['fd'] is None else ('yes' if d['fd'] else 'no')} | "
            f"{g(d['eps'][0])} / {g(d['eps'][1])} | "
            f"{', '.join(f'{v:+g}' for v in d['nu_offsets']) or 'none'} | "
            f"{d['delay']:g} | {d['bias']:g} | {long} |")
    return "\n".join(lines) + "\n"


def breaks(rows: list[Row]) -> dict[str, list[str]]:
    """controller -> the scenario cases where it is not stabilised (||u(T)|| > 1e-2)."""
    fails: dict[str, dict[str, list[str]]] = {}
    for r in rows:
        d = fails.setdefault(r.controller, {})
        if not stabilised(r.l2T):
            d.setdefault(r.scenario, []).append(
                f"nu={r.nu:g}" + ("" if r.ic == "sin(pi x)" else f" {r.ic}"))
    return {c: [f"{s} ({', '.join(v)})" for s, v in d.items()] for c, d in fails.items()}


def markdown(rows: list[Row]) -> str:
    f = lambda v: f"{v:.3e}" if np.isfinite(v) else str(v)
    yes = lambda r: "yes" if stabilised(r.l2T) else "**no**"
    lines = ["| scenario | nu | u0 | controller | norm u(T) | max norm u, tail | E_U | E_u | "
             "stabilised | last 5 s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        # backstepping's E_U is against itself but where it runs on a mismatched plant
        mine = r.controller != "backstepping" or r.scenario.startswith(MISMATCH)
        lines.append(f"| {r.scenario} | {r.nu:g} | {r.ic} | {r.controller} | {f(r.l2T)} | "
                     f"{f(r.tail_max)} | {f(r.E_U) if mine else '-'} | "
                     f"{f(r.E_u) if mine else '-'} | {yes(r)} | {r.verdict or '-'} |")
    lines.append("")
    lines.append("Where each controller is not stabilised (norm u(T) > 1e-2):")
    lines.append("")
    for name, where in breaks(rows).items():
        lines.append(f"- **{name}**: "
                     + ("; ".join(where) if where else "stabilised in every case"))
    amp = amplitude_markdown(rows)
    if amp:
        lines += ["", "Amplitude (u0 = a sin(pi x); the law is linear in u0, so a controller "
                  "that is too has the same E_U at every a):", "", amp.rstrip("\n")]
    mg = margins_markdown(rows)
    if mg:
        lines += ["", "Mismatch margins (stabilised at every nu of the scenario; E_U above is "
                  "against backstepping on the nominal plant):", "", mg.rstrip("\n")]
    return "\n".join(lines) + "\n"
