"""Write pretrained/index.json, pretrained/README.md and one model card (README.md) per
committed model, from the models' own files (config, checkpoint record, provenance.json) and
their committed tables; the index's groups are what tests/test_pretrained.py checks.

    python experiments/model_cards.py            # rewrites the index and every card
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import rdjax  # noqa: F401
from rdjax.cli.common import run_experiment
from rdjax.cli.recipe import recipe_names
from rdjax.eval.horizon import CLIMB, climb_text
from rdjax.eval.metrics import stabilised
from rdjax.eval.robustness import AMPLITUDE, Row
from rdjax.eval.robustness_report import amplitude_errors
from rdjax.io import atomic_write_json, atomic_write_text
from rdjax.models.checkpoint import model_role
from rdjax.models.controller import load_neural_controller
from rdjax.models.kernel_operator import load_kernel_operator
from rdjax.models.registry import param_counts

ROOT = Path(__file__).resolve().parents[1]
PRE = ROOT / "pretrained"

# (config, committed Table 1, models it holds); test_stats-*.json is its test split.  Only the
# blessed models are committed (issue #21), and the two LSTMs that issue #24 unblessed: this
# list is the source of truth of the index
TABLES = [
    ("paper", "table1.json", ["paper-mod", "paper-finetuned", "paper-mse", "paper-deeponet",
                              "paper-kernel-operator"]),
    ("paper-05ms", "table1-05ms-sm2.json", ["paper-05ms-finetuned-sm2"]),
    ("paper-05ms", "table1-05ms-lti-lead.json", ["paper-05ms-lti-lead"]),
    ("paper-05ms", "table1-05ms-lti-floor-finetuned.json", ["paper-05ms-lti-floor-finetuned"]),
    ("paper-05ms", "table1-05ms-lstm-lead.json", ["paper-05ms-lstm-lead"]),
    ("paper-05ms", "table1-05ms-lstm-swa.json", ["paper-05ms-lstm-swa"]),
    ("paper-05ms", "table1-05ms-lstm-swa2.json", ["paper-05ms-lstm-swa2"]),
]
# issue #24: a DeepONet-LSTM is blessed only where its loop decays on the whole long-horizon
# grid (pretrained/long_horizon_grid.json); paper-mod and paper-05ms-finetuned-sm2 do not
BLESSED = ("paper-mse", "paper-deeponet", "paper-finetuned", "paper-kernel-operator",
           "paper-05ms-lti-lead", "paper-05ms-lti-floor-finetuned", "paper-05ms-lstm-lead",
           "paper-05ms-lstm-swa", "paper-05ms-lstm-swa2")
GRID = PRE / "long_horizon_grid.json"
# the models of the studies that left HEAD (issue #21), their tables moved to docs/results/tables/;
# RETIRED_AT is the last commit that holds them: git checkout RETIRED_AT -- pretrained/<name>
RETIRED_AT = "66a5245e1b14fd91aa15414728b25da40b7c80ae"
RETIRED_TABLES = "docs/results/tables"
RETIRED = ("paper-dagger", "paper-1ms-mod", "paper-1ms-dagger", "paper-1ms-finetuned",
           "paper-1ms-scaled", "paper-1ms-scaled-finetuned", "paper-1ms-scaled-finetuned-eu",
           "paper-1ms-scaled-finetuned-eu2", "paper-1ms-scaled-finetuned-log", "paper-05ms-mod",
           "paper-05ms-mod-long", "paper-05ms-finetuned", "paper-05ms-finetuned-sm",
           "paper-05ms-lti", "paper-05ms-lti-long", "paper-05ms-lti-finetuned",
           "paper-05ms-lti-long-finetuned", "paper-05ms-lti-lead-finetuned")
# retired later, each from its own last commit: paper-05ms-lstm-lead's source, which that model
# beats on every E_U cell and the test split (issue #24)
RETIRED_LATER = {"paper-05ms-lstm-ceiling": "9787b70c940a1d8916ff7010323abab3da3f2488"}
STUDY = {  # the docs/results page that tells how each family of models was made
    "paper-mod": "paper-configuration.md", "paper-mse": "paper-configuration.md",
    "paper-deeponet": "paper-configuration.md", "paper-finetuned": "closed-loop-finetuning.md",
    "paper-kernel-operator": "paper-configuration.md",
    "paper-05ms-lti-floor": "decay-floor-finetuning.md", "paper-05ms-lti-lead":
    "lead-and-first-sample.md", "paper-05ms": "controller-05ms.md",
    "paper-05ms-lstm": "lstm-long-horizon.md",
}
KIND_TEXT = {
    "deeponet-lstm": "DeepONet-LSTM: a DeepONet encoder of lam (branch and trunk nets), an "
                     "embedding z_lam, an LSTM over [z_lam, p_j] and an output net (paper "
                     "section IV)",
    "deeponet-lti": "DeepONet-LTI: the same DeepONet encoder of lam, and in place of the LSTM a "
                    "bank of stable complex modes filtering p, with lam-dependent residues: "
                    "linear and time invariant in p for each lam",
    "deeponet": "memoryless DeepONet (the paper's ablation): U_j = DeepONet(lam, p_j)",
    "kernel-operator": "kernel operator (Krstic, Bhan & Shi 2024): a DeepONet lam -> (k1, g1) "
                       "inside the exact observer and backstepping law",
}


def retired_in(text: str) -> list[str]:
    """The retired models that `text` names (a name, not the prefix of a longer one)."""
    return [n for n in (*RETIRED, *RETIRED_LATER)
            if re.search(rf"(?<![\w-]){re.escape(n)}(?![\w-])", text)]


def restore_text(names) -> str:
    """Where the tables of these retired models are, and how to get one back."""
    early = [n for n in names if n in RETIRED]
    out = []
    if early:
        listed = ", ".join(f"`{n}`" for n in early)
        out.append(f"Named above and no longer in HEAD (issue #21): {listed}; the tables are "
                   f"in `{RETIRED_TABLES}/`, and `git checkout {RETIRED_AT} -- "
                   f"pretrained/<name>` restores one.\n")
    for n in names:
        if n in RETIRED_LATER:
            out.append(f"`{n}`, named above, is no longer in HEAD (issue #24); its tables are "
                       f"in `{RETIRED_TABLES}/`, and `git checkout {RETIRED_LATER[n]} -- "
                       f"pretrained/{n}` restores it.\n")
    return "\n".join(out)


def study_of(name: str) -> str:
    key = max((k for k in STUDY if name.startswith(k)), key=len)
    return STUDY[key]


def describe(name: str, config: str, table: str) -> dict:
    path = PRE / name
    role = model_role(path)
    if role == "kernel-operator":
        op = load_kernel_operator(path)
        kind, period, params, nx = "kernel-operator", None, op.n_params, op.cfg.nx
    else:
        ld = load_neural_controller(path, kind=None)
        kind, period, nx = ld.kind.value, ld.dt_sample, ld.nx
        params = param_counts(ld.config.model, ld.kind)["total"]
        if ld.config.name != config:
            raise SystemExit(f"{name}: stored config {ld.config.name}, table says {config}")
    stats = table.replace("table1", "test_stats")
    bands = table.replace("table1", "test_bands")
    return {"name": name, "config": config, "role": role, "kind": kind, "period_s": period,
            "nx": nx, "params": params, "blessed": name in BLESSED, "table1": table,
            "test_stats": stats if (PRE / stats).is_file() else None,
            "test_bands": bands if (PRE / bands).is_file() else None,
            "study": f"docs/results/{study_of(name)}", "card": f"pretrained/{name}/README.md",
            "long_horizon": (long_horizon_of(name, config) or (None, None))[1],
            "long_horizon_grid": (None if kind != "deeponet-lstm" or grid_of(name) is None
                                  else grid_of(name)["decays_everywhere"])}


def _e(v) -> str:
    return "-" if v is None else f"{v:.3e}"


def _targets(report: str) -> tuple[int, int, list[str]]:
    """(met, in all, the missed ones' text) of a reproduce.md's target checklist."""
    lines = report.splitlines()
    missed = [ln[6:] for ln in lines if ln.startswith("- [ ] ")]
    met = sum(ln.startswith("- [x] ") for ln in lines)
    return met, met + len(missed), missed


def reproduce_text(name: str) -> list[str]:
    """The card's lines on rebuilding the model from nothing: its recipe, and the measured
    run where one is committed (docs/results/reproduce/NAME.md, the run's reproduce.md)."""
    if name not in recipe_names():
        return []
    out = [f"From nothing, in one command: `rdjax reproduce {name}` (`make reproduce "
           f"MODEL={name}`; the recipe is `rdjax/cli/recipes/{name}.toml`).\n"]
    run = ROOT / "docs" / "results" / "reproduce" / f"{name}.md"
    if run.is_file():
        text = run.read_text()
        total = re.search(r"Stages \(wall time, ([\d.]+) min in all", text)
        met = _targets(text)[:2]
        out.append(f"Run here to the end: {total.group(1) if total else '?'} min on the 2-core "
                   f"CPU, {met[0]} of {met[1]} targets met (`docs/results/reproduce/{name}.md`, "
                   f"the command's report):\n")
        body = text.split("\n", 1)[1].strip()  # without its title
        out.append("\n".join("> " + line if line else ">" for line in body.splitlines()) + "\n")
    else:
        out.append("Not yet run to the end here: no rebuild of this model has been measured.\n")
    for part in sorted(run.parent.glob(f"{name}-from-*.md")):  # rdjax reproduce --from STAGE=
        text = part.read_text()
        met, n, missed = _targets(text)
        out.append(f"Its last stages rebuilt (`{text.splitlines()[0].lstrip('# ')}`): {met} "
                   f"of {n} targets met{'; missed: ' if missed else ''}{'; '.join(missed)} "
                   f"(`docs/results/reproduce/{part.name}`).\n")
    return out


def long_horizon_of(name: str, config: str) -> tuple[list[dict], str] | None:
    """The model's rows of pretrained/long_horizon-<config>.json (experiments/long_horizon.py)
    and its one-word result: "decays", or e.g. "grows at nu 8.8"."""
    for path in sorted(PRE.glob(f"long_horizon-{config}*.json")):
        rec = json.loads(path.read_text())
        role = next((r for r, n in rec["models"].items() if n == name), None)
        rows = [r for r in rec["rows"] if r["controller"] == role]
        if rows:
            bad = [f"{r['verdict']} at nu {r['nu']:g}" for r in rows if r["verdict"] != "decays"]
            return rows, ("decays" if not bad else ", ".join(bad)), path.name
    return None


# the committed robustness studies and the models in their roles (the commands in
# docs/results/robustness.md)
ROBUSTNESS = {
    "robustness-mismatch-paper.json": {"mse": "paper-mse", "mod": "paper-mod",
                                       "finetuned": "paper-finetuned",
                                       "deeponet": "paper-deeponet",
                                       "kernel-operator": "paper-kernel-operator"},
    "robustness-mismatch-05ms.json": {"lti": "paper-05ms-lti-lead",
                                      "lti-finetuned": "paper-05ms-lti-floor-finetuned",
                                      "finetuned": "paper-05ms-lstm-lead",
                                      "mod": "paper-05ms-finetuned-sm2"},
    "robustness-mismatch-05ms-swa.json": {"finetuned": "paper-05ms-lstm-swa"},
    "robustness-mismatch-05ms-swa2.json": {"finetuned": "paper-05ms-lstm-swa2"},
}


def amplitude_of(name: str) -> tuple[str, dict, list[str]] | None:
    """(study file, {a: worst E_U over nu}, ["a=10 at nu 4.3", ...] where not stabilised)
    of the model's rows in a committed robustness study's amplitude scenario."""
    for fname, roles in ROBUSTNESS.items():
        role = next((r for r, n in roles.items() if n == name), None)
        if role is None:
            continue
        rows = [Row(**r) for r in json.loads((PRE / fname).read_text())]
        mine = [r for r in rows if r.controller == role]
        worst = amplitude_errors(mine).get(role)
        if worst:
            lost = [f"a = {r.param:g} at nu {r.nu:g}" for r in mine
                    if r.scenario.startswith(AMPLITUDE) and not stabilised(r.l2T)]
            return fname, worst, lost
    return None


def grid_of(name: str) -> dict | None:
    """The model's record in pretrained/long_horizon_grid.json (11 nu x 4 u0 to T = 30 s)."""
    return json.loads(GRID.read_text()).get(name) if GRID.is_file() else None


# why a DeepONet-LSTM left the blessed list (docs/results/lstm-long-horizon.md)
UNBLESSED_WHY = {
    "paper-mod": "its output Q(h) - Q(0) is two float32 evaluations subtracted, a rounding "
                 "floor that holds norm u near 1.3e-6 at nu = 5 to 5.5, and at nu = 9 its "
                 "linearised loop decays at only 0.065 s^-1 (a forget gate near 1)",
    "paper-05ms-finetuned-sm2": "saturated forget gates (10 cells at sigma_f > 0.999 at "
                                "nu = 8.8) hold its linearised loop at a zero decay rate "
                                "at nu = 8.5 to 9; `paper-05ms-lstm-lead` (after a forget-gate "
                                "ceiling) is its fix",
}


def card(rec: dict) -> str:
    name, role = rec["name"], rec["role"]
    prov_path = PRE / name / "provenance.json"
    prov = json.loads(prov_path.read_text()) if prov_path.is_file() else None
    rows = [r for r in json.loads((PRE / rec["table1"]).read_text()) if r["controller"] == role]
    period = "held over each sample of p (the exact law)" if rec["period_s"] is None else \
        f"{rec['period_s'] * 1e3:g} ms (zero-order hold)"
    out = [f"# {name}\n"]
    out.append((prov or {}).get("what", KIND_TEXT[rec["kind"]]) + "\n")
    out += ["| | |", "|---|---|", f"| model | {KIND_TEXT[rec['kind']]} |",
            f"| parameters | {rec['params']:,} |", f"| control period | {period} |",
            f"| config | `{rec['config']}` (lam and u0 on {rec['nx']} points) |",
            f"| role in `rdjax eval` | `{role}` (read from the model's files) |",
            f"| blessed | {'yes' if rec['blessed'] else 'no'} |",
            ""]
    out.append(f"## Table 1 (`pretrained/{rec['table1']}`, checked by "
               f"`tests/test_pretrained.py`)\n")
    out += ["| nu | norm u(T) | E_u | E_U |", "|---|---|---|---|"]
    out += [f"| {r['nu']} | {_e(r['l2T'])} | {_e(r['E_u'])} | {_e(r['E_U'])} |" for r in rows]
    out.append("\nTargets: norm u(T) <= 1e-4, E_u and E_U <= 1e-2 (definitions: "
               "`docs/numerics.md`).\n")
    lh = long_horizon_of(name, rec["config"])
    if lh is not None:
        lrows, word, lfile = lh
        r0 = lrows[0]
        out.append(f"## Long horizon (T = {r0['T']:g} s, `pretrained/{lfile}`)\n")
        out.append(f"Result: **{word}**. A loop decays when norm u at {r0['T']:g} s is 10x "
                   f"below its value at {r0['t_mid']:g} s or below 1e-6, and, above 1e-6, has "
                   f"not grown since {r0['t_before']:g} s (`rdjax.eval.horizon`; `rdjax eval` "
                   f"reports it beside Table 1). The last column is how far norm u climbs "
                   f"back after {r0['t_ref']:g} s: its largest value from then on over its "
                   f"value then (1: it only falls; -: below 1e-6).\n")
        out += [f"| nu | norm u({r0['t_mid']:g}) | norm u({r0['t_before']:g}) | "
                f"norm u({r0['T']:g}) | verdict | climb after {r0['t_ref']:g} s |",
                "|---|---|---|---|---|---|"]
        out += [f"| {r['nu']:g} | {r['l2_mid']:.2e} | {r['l2_before']:.2e} | "
                f"{r['l2_end']:.2e} | {r['verdict']} | {climb_text(r)} |" for r in lrows]
        if word != "decays":
            out.append("\nThis model is not asymptotically stable in closed loop everywhere "
                       "on Table 1's cases, whatever norm u(T = 2 s) says.")
        grid = grid_of(name) if rec["kind"] == "deeponet-lstm" else None
        if grid is not None:
            out.append("\nOn issue #24's grid (11 nu in [4, 9] x 4 u0, to T = 30 s, "
                       "`pretrained/long_horizon_grid.json`): "
                       + ("**decays everywhere**." if grid["decays_everywhere"] else
                          f"**not everywhere** ({len(grid['fails'])} of {len(grid['rows'])} "
                          f"cases: " + "; ".join(grid["fails"]) + ").")
                       + (f" After T = 2 s, norm u climbs back to {CLIMB:g}x its value then "
                          f"or more in {len(grid['climbs'])} of {len(grid['rows'])} cases: "
                          + "; ".join(grid["climbs"]) + "." if grid["climbs"] else
                          f" Nowhere does norm u climb back to {CLIMB:g}x its value at T = 2 s."))
            if name in UNBLESSED_WHY:
                out.append(f"\nTaken off the blessed list for it (issue #24): "
                           f"{UNBLESSED_WHY[name]} (`docs/results/lstm-long-horizon.md`).")
        out.append("")
    amp = amplitude_of(name)
    if amp is not None:
        fname, worst, lost = amp
        out.append(f"## Amplitude (u0 = a sin(pi x) at Table 1's nu, `pretrained/{fname}`)\n")
        out.append("The plant and the law are linear in u0, so a controller that is too has "
                   "the same E_U at every a (`docs/results/robustness.md`).\n")
        out += ["| a | " + " | ".join(f"{a:g}" for a in worst) + " |",
                "|---|" + "---|" * len(worst),
                "| worst E_U over nu | " + " | ".join(_e(v) for v in worst.values()) + " |"]
        out.append("\nNot stabilised: " + ("; ".join(lost) if lost else "none") + ".\n")
    if rec["test_stats"]:
        s = json.loads((PRE / rec["test_stats"]).read_text()).get(role)
        if s:
            out.append(f"## Test split ({s['n']} held-out trajectories, "
                       f"`pretrained/{rec['test_stats']}`)\n")
            out += ["| E_U median / p90 / max | E_u median | norm u(T) median / max | "
                    "stabilised (<= 1e-2) | norm u(T) <= 1e-4 |", "|---|---|---|---|---|",
                    f"| {_e(s['E_U_median'])} / {_e(s['E_U_p90'])} / {_e(s['E_U_max'])} | "
                    f"{_e(s['E_u_median'])} | {_e(s['l2T_median'])} / {_e(s['l2T_max'])} | "
                    f"{100 * s['frac_stabilised']:.1f} % | {100 * s['frac_l2T_le_1e-4']:.1f} % |",
                    ""]
    out.append("## How it was made\n")
    if prov and prov.get("commands"):
        out.append("```bash\n" + "\n".join(prov["commands"]) + "\n```\n")
        if prov.get("wall_time_s"):
            walls = ", ".join(f"{w:.0f} s" for w in prov["wall_time_s"])
            out.append(f"Wall time: {walls}" + (f" ({prov['wall_time_note']})"
                                                if prov.get("wall_time_note") else "") + ".\n")
    else:
        out.append("Its commands were not recorded beside it (it predates `provenance.json`); "
                   "the study page below gives the recipe and the runs around it.\n")
    out += reproduce_text(name)
    out.append(f"The study, with every run that did not win: `{rec['study']}`.\n")
    gone = retired_in("\n".join(out))
    if gone:
        out.append(restore_text(gone))
    out.append("## Use\n")
    out.append("```bash")
    out.append(f"rdjax eval --config {rec['config']} --checkpoint {role}=pretrained/{name}")
    if rec["kind"] != "kernel-operator":
        ctl = "deeponet" if rec["kind"] == "deeponet" else "neural"
        out.append(f"rdjax simulate --controller {ctl} --checkpoint pretrained/{name} --nu 6.5 "
                   f"--u0-sine 1 --out o.npz")
    out.append("```\n")
    return "\n".join(out)


def index_markdown(recs: list[dict]) -> str:
    out = ["# Pretrained models\n",
           "Every model here was trained on the 2-core CPU this project is developed on; each "
           "folder has its card (`README.md`: what it is, the recipe, its Table 1 and test "
           f"split). `index.json` is the machine-readable list that the tests read. "
           f"{sum(r['blessed'] for r in recs)} of the {len(recs)} are **blessed**: the models "
           "to use. A DeepONet-LSTM is blessed only where its closed loop decays on the whole "
           "long-horizon grid (11 nu x 4 u0 to T = 30 s, `long_horizon_grid.json`, issue "
           "#24); `paper-mod` (the paper's recipe) and `paper-05ms-finetuned-sm2` stay at "
           "their paths, unblessed, and their cards say why.\n",
           f"The {len(RETIRED)} earlier models of the studies (" +
           ", ".join(f"`{n}`" for n in RETIRED) +
           f") were removed from HEAD (issue #21). Their tables (Table 1, test split, bands, "
           f"robustness) are in [`{RETIRED_TABLES}/`](../{RETIRED_TABLES}/), and the study "
           "pages in [`docs/results/`](../docs/results/README.md) tell how each was made. Any "
           f"of them comes back from the last commit that has them: `git checkout {RETIRED_AT} "
           "-- pretrained/<name>` (e.g. `pretrained/paper-05ms-lti`). " + " ".join(
               f"`{n}` left later (issue #24): its descendant `paper-05ms-lstm-lead` beats it "
               "on every E_U and E_u cell and on the test split; "
               f"its tables are there too, and `git checkout {c} -- pretrained/{n}` restores "
               "it." for n, c in RETIRED_LATER.items()) + "\n",
           "| model | role | period | config | Table 1 norm u(T) at nu = 4.3 / 6.5 / 8.8 | "
           "T = 30 s | blessed |",
           "|---|---|---|---|---|---|---|"]
    for r in recs:
        rows = [x for x in json.loads((PRE / r["table1"]).read_text())
                if x["controller"] == r["role"]]
        cells = " / ".join(f"{x['l2T']:.1e}" for x in rows)
        per = "-" if r["period_s"] is None else f"{r['period_s'] * 1e3:g} ms"
        out.append(f"| [`{r['name']}`]({r['name']}/README.md) | {r['role']} | {per} | "
                   f"`{r['config']}` | {cells} | {r.get('long_horizon') or '-'} | "
                   f"{'yes' if r['blessed'] else 'no'} |")
    bad = [f"`{r['name']}` ({r['long_horizon']})" for r in recs
           if r.get("long_horizon") not in (None, "decays")]
    out.append("\nT = 30 s: the long-horizon check of Table 1's cases "
               "(`experiments/long_horizon.py`, `pretrained/long_horizon-*.json`): whether norm "
               "u keeps decaying after Table 1's T = 2 s." + (
                   " Not decaying everywhere: " + ", ".join(bad) + "; their cards say where. "
                   "`paper-deeponet` is the paper's memoryless ablation, kept to show why the "
                   "memory is needed." if bad else ""))
    return "\n".join(out) + "\n"


def main(argv=None) -> list[dict]:
    recs = [describe(n, cfg, table) for cfg, table, names in TABLES for n in names]
    for r in recs:
        atomic_write_text(PRE / r["name"] / "README.md", card(r))
    atomic_write_json(PRE / "index.json", {"models": recs})
    atomic_write_text(PRE / "README.md", index_markdown(recs))
    return recs


if __name__ == "__main__":
    run_experiment(main, lines=lambda recs: [f"wrote pretrained/index.json, pretrained/README.md "
                                             f"and {len(recs)} model cards"])
