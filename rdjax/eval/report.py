"""Table 1, test-split statistics, figures and report.md (paper section V): ``run_eval``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from rdjax.data.sampling import initial_condition
from rdjax.data.store import load_split
from rdjax.eval import plots
from rdjax.eval.cases import CHUNK, ORDER, eval_sim, evaluate_cases, table1_cases
from rdjax.eval.controllers import build_controllers
from rdjax.eval.horizon import long_horizon
from rdjax.eval.horizon import markdown as horizon_markdown
from rdjax.eval.horizon import summary as horizon_summary
from rdjax.eval.metrics import band_edges, band_stats, summary_stats
from rdjax.io import atomic_write_json, atomic_write_text, staged_files

PAPER_TABLE1 = {  # DESIGN.md s.3 / paper Table 1: (l2T, E_u, E_U)
    (4.3, "backstepping"): (7.828e-07, None, None),
    (4.3, "mse"): (4.447e-02, 2.533e-02, 2.535e-02),
    (4.3, "mod"): (1.521e-03, 2.027e-02, 2.040e-02),
    (6.5, "backstepping"): (3.779e-08, None, None),
    (6.5, "mse"): (1.014e-04, 8.736e-02, 8.430e-02),
    (6.5, "mod"): (8.233e-04, 6.181e-02, 6.107e-02),
    (8.8, "backstepping"): (1.041e-08, None, None),
    (8.8, "mse"): (3.823e-04, 4.083e-02, 1.023e-01),
    (8.8, "mod"): (1.495e-04, 1.018e-02, 4.738e-02),
}


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3e}"


def table_markdown(rows: list[dict]) -> str:
    lines = [
        "| nu | controller | norm u(T) | E_u | E_U | paper norm u(T) | paper E_u | paper E_U |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        p = PAPER_TABLE1.get((r["nu"], r["controller"]), (None, None, None))
        bs = r["controller"] == "backstepping"
        lines.append(
            f"| {r['nu']} | {r['controller']} | {_fmt(r['l2T'])} | "
            f"{'-' if bs else _fmt(r['E_u'])} | {'-' if bs else _fmt(r['E_U'])} | "
            f"{_fmt(p[0])} | {_fmt(p[1])} | {_fmt(p[2])} |"
        )
    return "\n".join(lines) + "\n"


def stats_markdown(stats: dict) -> str:
    lines = [
        "| controller | n | E_U median | E_U p90 | E_U max | E_u median | E_u p90 | E_u max | "
        "norm u(T) median | norm u(T) max | stabilised (<=1e-2) | norm u(T) <= 1e-4 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ORDER:
        if name not in stats:
            continue
        s = stats[name]
        lines.append(
            f"| {name} | {s['n']} | {s['E_U_median']:.3e} | {s['E_U_p90']:.3e} | "
            f"{s['E_U_max']:.3e} | {s['E_u_median']:.3e} | {s['E_u_p90']:.3e} | "
            f"{s['E_u_max']:.3e} | {s['l2T_median']:.3e} | {s['l2T_max']:.3e} | "
            f"{s['frac_stabilised']:.3f} | {s['frac_l2T_le_1e-4']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def bands_markdown(bands: list[dict]) -> str:
    """One row per band of nu, one column per controller (backstepping, whose E_U is 0 by
    definition, left out): E_U median / norm u(T) median."""
    names = [n for n in ORDER if n != "backstepping" and any(b["controller"] == n for b in bands)]
    names += sorted({b["controller"] for b in bands} - set(names) - {"backstepping"})
    keys = sorted({(b["nu_lo"], b["nu_hi"]) for b in bands})
    cell = {(b["controller"], b["nu_lo"], b["nu_hi"]): b for b in bands}
    lines = ["| nu | n | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]
    for lo, hi in keys:
        n = next(b["n"] for b in bands if (b["nu_lo"], b["nu_hi"]) == (lo, hi))
        vals = []
        for name in names:
            b = cell.get((name, lo, hi))
            vals.append("-" if b is None else f"{b['E_U_median']:.2e} / {b['l2T_median']:.1e}")
        lines.append(f"| {lo:g}-{hi:g} | {n} | " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


EVAL_FILES = ("table1.json", "table1.md", "test_stats.json", "test_stats.md", "test_bands.json",
              "test_bands.md", "long_horizon.json", "long_horizon.md", "surfaces.png",
              "control.png", "l2.png", "open_loop.png", "loss.png")


# issue #5's Table 1 targets: every nu at norm u(T) <= 1e-4 and E_u, E_U <= 1e-2
TARGETS = {"l2T": 1e-4, "E_u": 1e-2, "E_U": 1e-2}
REFERENCES = ("backstepping", "sampled-backstepping", "digital-backstepping", "open-loop")


def targets_summary(rows: list[dict]) -> str:
    """One line: which learned controllers meet the Table 1 targets at every nu, and where
    each of the others misses (the first cell per nu)."""
    met, missed = [], []
    for name in dict.fromkeys(r["controller"] for r in rows):
        if name in REFERENCES:
            continue
        miss = []
        for r in (r for r in rows if r["controller"] == name):
            bad = [k for k, lim in TARGETS.items() if not (r[k] is not None and r[k] <= lim)]
            if bad:
                miss.append(f"{'norm u(T)' if bad[0] == 'l2T' else bad[0]} at nu {r['nu']:g}")
        (missed.append(f"{name} ({', '.join(miss)})") if miss else met.append(name))
    return (f"Table 1 targets (norm u(T) <= 1e-4, E_u and E_U <= 1e-2 at every nu): met by "
            f"{', '.join(met) or 'none'}; missed by {', '.join(missed) or 'none'}.")


def run_eval(cfg, workdir: Path, specs: list[str] | None, *, test_split: bool, log,
             progress=None) -> dict:
    """Table 1 (nu in cfg.eval.nus, u0 = sin(pi x)) and the held-out test split for every
    controller ``build_controllers`` finds; writes ``<workdir>/eval`` (tables, figures) and
    ``<workdir>/report.md``.  Returns {"rows": Table 1 rows, "stats": test-split stats}.
    ``progress(k, total)``: k more of the total closed loops are done."""
    sim = eval_sim(cfg)  # the simulator the data config implies, on eval.plant
    controllers, params, sources = build_controllers(cfg, sim, workdir, specs, log)
    nus = tuple(float(v) for v in cfg.eval.nus)
    lams, u0s, nu_test = _cases(cfg, workdir, sim, nus, test_split=test_split, log=log)
    t0 = time.perf_counter()
    total = len(lams) * (len(controllers) + 1)
    tick = (lambda k: progress(k, total)) if progress is not None else None
    m, tr, m_test = _run_cases(lams, u0s, len(nus), sim=sim, controllers=controllers,
                               params=params, progress=tick)
    log(f"table 1 ({len(nus)} cases) and test split ({len(lams) - len(nus)} trajectories) x "
        f"{len(controllers) + 1} controllers in {time.perf_counter() - t0:.1f} s")
    rows = _table_rows(nus, m)
    long = None
    if cfg.eval.long_T > 0:  # does each loop keep decaying after T? (rdjax.eval.horizon)
        t0 = time.perf_counter()
        closed = {k: v for k, v in controllers.items() if k != "open-loop"}
        long = long_horizon(sim, closed, params, nus, T=cfg.eval.long_T)
        log(f"long horizon (T = {cfg.eval.long_T:g} s, {len(nus)} cases x {len(closed) + 1} "
            f"controllers) in {time.perf_counter() - t0:.1f} s")
    stats = bands = None
    # every output of this run is built in a staging folder and moved into eval/ at the
    # end; an output this run does not make (no test split, no fields) is removed there
    with staged_files(workdir / "eval", EVAL_FILES) as out:
        atomic_write_json(out / "table1.json", rows)
        atomic_write_text(out / "table1.md", table_markdown(rows))
        figs = _figures(out, sim, nus, tr, sources)
        if long is not None:
            atomic_write_json(out / "long_horizon.json", long)
            atomic_write_text(out / "long_horizon.md", horizon_markdown(long))
        if nu_test is not None and len(nu_test):
            stats = summary_stats(m_test)
            atomic_write_json(out / "test_stats.json", stats)
            atomic_write_text(out / "test_stats.md", stats_markdown(stats))
            bands = band_stats(m_test, nu_test, band_edges(cfg.data.nu_min, cfg.data.nu_max))
            atomic_write_json(out / "test_bands.json", bands)
            atomic_write_text(out / "test_bands.md", bands_markdown(bands))
    atomic_write_text(workdir / "report.md",
                      _report(cfg, sources, rows, stats, bands, figs, long))
    return {"rows": rows, "stats": stats, "long": long}


def _cases(cfg, workdir: Path, sim, nus, *, test_split: bool, log):
    """(lams, u0s, nu of the test cases or None): Table 1's cases first, then up to
    cfg.eval.max_test trajectories of the test split where there is a data set."""
    lams, u0s = table1_cases(sim.x, nus)
    if not test_split:
        return lams, u0s, None
    data_dir = workdir / "data"
    if not (data_dir / "meta.json").exists():
        log(f"note: no data set in {data_dir}; skipping the test-split statistics "
            f"(run `rdjax data --config {cfg.name}` first)")
        return lams, u0s, None
    ts = load_split(workdir, cfg, "test")
    n = min(len(ts.lam), cfg.eval.max_test)
    return (np.concatenate([lams, np.asarray(ts.lam[:n])]),
            np.concatenate([u0s, np.asarray(initial_condition(ts.u0_coeffs[:n], sim.x))]),
            np.asarray(ts.nu[:n]))


def _run_cases(lams, u0s, n_t1: int, *, sim, controllers, params, progress=None):
    """(Table 1 metrics, Table 1 trajectories with fields, test metrics).  When all cases fit
    one batch they run as one (each controller compiled once: the tiny and quick presets);
    otherwise Table 1 runs as its own batch of n_t1, as the committed pretrained tables were
    made: a float32 network's closed loop moves by a few ulps with the batch size, which shows
    in norm u(T) near 1e-8."""
    run = lambda a, b, **kw: evaluate_cases(a, b, cfg=sim, controllers=controllers,
                                            params=params, progress=progress, **kw)
    if len(lams) <= CHUNK:
        m_all, tr = run(lams, u0s, chunk=len(lams), fields_for=n_t1)
        return (jax.tree.map(lambda a: a[:n_t1], m_all), tr,
                jax.tree.map(lambda a: a[n_t1:], m_all))
    m, tr = run(lams[:n_t1], u0s[:n_t1], chunk=n_t1, keep_fields=True)
    m_test, _ = run(lams[n_t1:], u0s[n_t1:], chunk=CHUNK)
    return m, tr, m_test


def _table_rows(nus, m) -> list[dict]:
    rows = []
    for i, nu in enumerate(nus):
        for name in (n for n in ORDER if n in m):
            bs = name == "backstepping"
            rows.append(dict(nu=nu, ic="sin(pi x)", controller=name, l2T=float(m[name].l2T[i]),
                             E_u=None if bs else float(m[name].E_u[i]),
                             E_U=None if bs else float(m[name].E_U[i])))
    return rows


def _figures(out: Path, sim, nus, tr, sources) -> list[tuple[str, str]]:
    """The report's figures at nu = 6.5 (or the middle nu); returns (caption, file) pairs."""
    t, x = sim.t, sim.x
    figs = []
    k = nus.index(6.5) if 6.5 in nus else len(nus) // 2
    nu_f = nus[k]
    fields = {n: tr[n].u_xt[k] for n in ("backstepping", "mse", "mod") if n in tr}
    if len(fields) > 1:
        plots.surfaces(t, x, fields, out / "surfaces.png",
                       title=f"Closed-loop responses, nu = {nu_f}, u0 = sin(pi x)")
        figs.append(("Closed-loop responses and differences", "surfaces.png"))
    closed = [n for n in ORDER if n in tr and n != "open-loop"]
    plots.control_inputs(t, {n: tr[n].U[k] for n in closed}, out / "control.png",
                         title=f"Boundary control, nu = {nu_f}")
    figs.append(("Boundary control input", "control.png"))
    plots.l2_norms(t, {n: tr[n].l2[k] for n in closed}, out / "l2.png",
                   title=f"Closed-loop L2 norm, nu = {nu_f}")
    figs.append(("L2 norm of the closed-loop state", "l2.png"))
    plots.open_loop(t, {nu: tr["open-loop"].l2[i] for i, nu in enumerate(nus)},
                    out / "open_loop.png")
    figs.append(("Open-loop divergence", "open_loop.png"))
    histories = {role: h for role, path in sources.items() if (h := _find_history(Path(path)))}
    if histories:
        plots.training_losses(histories, out / "loss.png")
        figs.append(("Training and validation loss", "loss.png"))
    return figs


def _report(cfg, sources, rows, stats, bands, figs, long=None) -> str:
    report = [f"# rdjax evaluation: config `{cfg.name}`\n"]
    report.append("Models: " + (", ".join(f"{r} = `{p}`" for r, p in sources.items()) or "none")
                  + "\n")
    report.append("## Table 1 (u0 = sin(pi x)), beside the paper's numbers\n")
    report.append(table_markdown(rows))
    report.append("\n" + targets_summary(rows) + "\n")
    if long is not None:
        report.append(f"\n## Long horizon (T = {cfg.eval.long_T:g} s, Table 1's cases)\n")
        report.append(horizon_text(long))
    if stats is not None:
        report.append(f"\n## Held-out test split ({stats['backstepping']['n']} trajectories)\n")
        report.append(stats_markdown(stats))
        report.append("\n### By band of nu: E_U median / norm u(T) median (n per band)\n")
        report.append(bands_markdown(bands))
    report.append("\n## Figures\n")
    for cap, f in figs:
        report.append(f"### {cap}\n\n![{cap}](eval/{f})\n")
    return "\n".join(report)


def horizon_text(long: list[dict]) -> str:
    """The long-horizon table with the criterion it applies and its one-line summary."""
    return ("A loop passes (decays) when norm u at the end is 10x below its value at the "
            "first mark, or below 1e-6, and, where above 1e-6, has not grown over the last "
            "window; it stalls when neither, it grows when it is larger at the end. The last "
            "column says how far norm u climbs back after Table 1's horizon (its largest value "
            "from then on over its value then; - where it is below 1e-6); the verdict does not "
            "use it.\n\n"
            + horizon_markdown(long) + "\n" + horizon_summary(long) + "\n")


def _find_history(path: Path) -> list[dict] | None:
    for p in (path / "history.jsonl", path.parent / "history.jsonl"):
        if p.is_file():
            try:
                return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
            except ValueError:
                return None
    return None
