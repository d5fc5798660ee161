"""`rdjax reproduce NAME`: rebuild a blessed model from nothing by its recipe, and compare.

A recipe (``rdjax/cli/recipes/<NAME>.toml``) is the config preset and the list of rdjax
commands that made the model: data, every training and fine-tuning stage, the evaluation.
Each stage after ``data`` runs in its own folder ``<workdir>/<stage>`` (``data`` linked to the
shared data set), so a stage that continues another names it as ``{stage}``; its config
fields are set with ``--set`` (or a ``[stage.set]`` table), never with a hidden default.
A stage may run under its own preset (``config = "paper-1ms"``, the recipe's by default) on
its own data set: a stage ``run = "data"`` named other than ``data`` writes one in
``<workdir>/<name>``, and a stage with ``data = "<that name>"`` links to it.

The run records each finished stage in ``<workdir>/reproduce.json``; run again, it skips
them and resumes the unfinished one (training resumes from its latest checkpoint).  A
recorded stage whose command the recipe has changed since runs again (a field under its old
name, ``rdjax.config.RENAMED``, is the same field), and every stage after one that runs runs
again too.  At the
end the evaluation's Table 1 and test split are checked against the recipe's targets and set
beside the committed model's card (``pretrained/index.json``).

A recipe with ``extends = "BASE"`` is BASE's stages but its evaluation, then its own (the
preset and [tiny] BASE's unless it sets them): it continues a workdir where BASE has run,
whose finished stages count as its own.

``--tiny`` runs the same stages on the ``tiny`` config with the recipe's ``[tiny]`` settings
(a few epochs and steps): the check that the recipe runs, in the test suite.

``--from STAGE=MODEL`` rebuilds only the stages after STAGE: MODEL (a model folder, or a
committed model's index name) is copied to where they read STAGE's output, and the stages
before it are not run, except the data stages that the later ones read.  A full recipe that
takes hours can so be checked from a committed model of its lineage
(``--from sm2=paper-05ms-finetuned-sm2``); the record and reproduce.md say what was taken.

``--plan`` runs and writes nothing: it says what a run would do with each stage
(``plan_recipe``, the same decisions the run takes) and where it would start.
"""

from __future__ import annotations

import os
import shlex
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rdjax.cli.recipe import Recipe, Stage, load_recipe, not_run, parse_from, recipe_names
from rdjax.config import current_field
from rdjax.errors import UserError
from rdjax.io import atomic_dir, atomic_write_json, atomic_write_text, load_json, workdir_lock
from rdjax.models.checkpoint import PRETRAINED, pretrained_index

STATE = "reproduce.json"


def _read_state(path: Path, key: dict, bases: tuple[str, ...] = ()) -> dict:
    """The run's record in ``path`` (empty where there is none); refused unless it is a run of
    the same recipe and preset, or of a recipe in ``bases`` (which this one continues: its
    finished stages count, and the record becomes this recipe's)."""
    if not path.is_file():
        return {**key, "stages": {}}
    st = load_json(path)
    if not (isinstance(st, dict) and isinstance(st.get("stages"), dict)):
        raise UserError(f"{path} is not a reproduce run's record (an object with its "
                        f"stages); move it away or use another --workdir")
    if st.get("recipe") in bases:
        st["recipe"] = key["recipe"]
    for k, v in key.items():
        if st.get(k) != v:
            raise UserError(f"{path.parent} holds a reproduce run with {k}={st.get(k)!r}, not "
                            f"{v!r}; use another --workdir")
    return st


def canonical(argv) -> list[str]:
    """A stage's argv with every ``--set SECTION.OLD=V`` under the field's current name."""
    out, prev = [], None
    for a in argv:
        if prev == "--set" and "=" in a and "." in a.split("=", 1)[0]:
            key, val = a.split("=", 1)
            sec, field = key.split(".", 1)
            a = f"{sec}.{current_field(sec, field)}={val}"
        out.append(a)
        prev = a
    return out



@dataclass(frozen=True)
class Step:
    """What a run does with one stage: ``action`` is "done" (recorded with this command:
    skipped), "run" (never recorded), "changed" (recorded with another command), "after" (an
    earlier stage runs, so this one runs again), "left out" (before ``--from``'s stage),
    "take" / "taken" (``--from``'s stage: its model copied, or copied before)."""
    stage: Stage
    folder: Path  # where it runs
    argv: list[str]
    action: str
    seconds: float | None = None  # the recorded run's, where there is one

    @property
    def runs(self) -> bool:
        return self.action in ("run", "changed", "after")


def plan_recipe(rec: Recipe, state: dict, *, tiny: bool, workdir: Path,
                start: tuple[str, Path, Path] | None = None) -> list[Step]:
    """What ``run_recipe`` does with each stage of ``rec`` given the record ``state``: a
    stage whose recorded command is the recipe's is skipped until one runs; from then on every
    stage runs (it reads the outputs of one that ran)."""
    config = "tiny" if tiny else rec.config
    sets = list(rec.tiny_sets) if tiny else []
    skip = not_run(rec, start[0]) if start else set()
    steps, ran = [], False
    for stage in rec.stages:
        wd = workdir if stage.name == "data" else workdir / stage.name
        argv = stage.command(config if tiny else (stage.config or config), wd, sets)
        before = state["stages"].get(stage.name)
        seconds = before["seconds"] if before else None
        if stage.name in skip:
            action = "left out"
        elif start and stage.name == start[0]:
            argv = ["taken", str(start[1])]
            action = "taken" if before is not None and before["argv"] == argv else "take"
            ran = ran or action == "take"
        elif before is None:
            action = "run"
        elif ran:
            action = "after"
        else:
            action = "done" if canonical(before["argv"]) == canonical(argv) else "changed"
        ran = ran or action in ("run", "changed")
        steps.append(Step(stage, wd, argv, action, seconds))
    return steps


def open_state(rec: Recipe, workdir: Path, tiny: bool) -> tuple[Path, dict]:
    """The path of the run's record in ``workdir`` and the record (see ``_read_state``)."""
    path = workdir / STATE
    key = {"recipe": rec.name, "config": "tiny" if tiny else rec.config}
    return path, _read_state(path, key, rec.extends)


def run_recipe(rec: Recipe, workdir: Path, *, tiny: bool, run, log,
               start: tuple[str, Path, Path] | None = None) -> dict:
    """Run every unfinished stage of ``rec`` with ``run(argv) -> exit code``; return the state
    (per stage: argv and seconds).  ``start`` (``parse_from``): the stage whose output is
    taken from a model instead, and the stages before it not run but the data ones read
    after it.  Which stages run is ``plan_recipe``'s."""
    workdir.mkdir(parents=True, exist_ok=True)
    state_path, state = open_state(rec, workdir, tiny)
    state.pop("taken", None)
    n = len(rec.stages)
    for i, step in enumerate(plan_recipe(rec, state, tiny=tiny, workdir=workdir, start=start),
                             1):
        stage, wd, argv = step.stage, step.folder, step.argv
        if step.action == "left out":
            log(f"[{i}/{n}] {stage.name}: not run (--from {start[0]})")
            continue
        if step.action in ("take", "taken"):
            state["taken"] = {"stage": stage.name, "model": str(start[1])}
            if step.action == "take":
                with atomic_dir(start[2]) as tmp:
                    shutil.copytree(start[1], tmp, dirs_exist_ok=True)
                state["stages"][stage.name] = {"argv": argv, "seconds": 0.0}
                atomic_write_json(state_path, state)
            log(f"[{i}/{n}] {stage.name}: taken from {start[1]} ({start[2]})")
            continue
        if step.action == "done":
            log(f"[{i}/{n}] {stage.name}: done before ({step.seconds:.0f} s)")
            continue
        if step.action == "changed":
            log(f"[{i}/{n}] {stage.name}: the recipe changed this stage since it ran; running "
                f"it again")
        if stage.name != "data":
            wd.mkdir(parents=True, exist_ok=True)
        if stage.argv[0] != "data":
            link = wd / "data"
            src = workdir / "data" if stage.data == "data" else workdir / stage.data / "data"
            if not link.exists():
                os.symlink(os.path.relpath(src, wd), link)
        log(f"[{i}/{n}] {stage.name}: rdjax {shlex.join(argv)}")
        t0 = time.perf_counter()
        code = run(argv)
        if code != 0:
            raise UserError(f"stage {stage.name} failed (exit {code}); fix it and rerun: the "
                            f"finished stages are kept")
        state["stages"][stage.name] = {"argv": argv, "seconds": time.perf_counter() - t0}
        atomic_write_json(state_path, state)
    return state


PLAN_WORDS = {"done": "done ({s})", "run": "to run", "changed": "to run again: its command "
              "changed since it ran ({s})", "after": "to run again: an earlier stage runs",
              "left out": "not run (--from)", "take": "taken from --from's model",
              "taken": "taken from --from's model (before)"}


def plan_text(rec: Recipe, steps: list[Step], workdir: Path) -> str:
    """``--plan``: one line per stage, then what is done and what is left."""
    n = len(steps)
    lines = [f"{rec.name} in {workdir}:"]
    for i, st in enumerate(steps, 1):
        s = "" if st.seconds is None else f"{st.seconds:.0f} s"
        lines.append(f"[{i}/{n}] {st.stage.name}: {PLAN_WORDS[st.action].format(s=s)}")
    done = [st for st in steps if st.action == "done"]
    left = [st.stage.name for st in steps if st.runs]
    take = [f"{st.stage.name} taken from --from's model first; " for st in steps
            if st.action == "take"]
    lines.append(f"{len(done)} of {n} stages done ({sum(st.seconds for st in done) / 3600:.1f} h "
                 f"recorded); " + "".join(take) + (f"{len(left)} to run, from {left[0]}" if left
                                                   else "nothing to run"))
    return "\n".join(lines) + "\n"


def _row(rows, role, nu):
    for r in rows:
        if r["controller"] == role and abs(r["nu"] - nu) < 1e-9:
            return r
    raise UserError(f"the evaluation has no {role} row at nu = {nu}")


def committed_tables(name: str):
    """(Table 1 rows, test-split stats) on the committed model's card, or (None, None)."""
    entry = {m["name"]: m for m in pretrained_index()}.get(name)
    if entry is None:
        return None, None
    base = Path(entry["card"]).parent.parent
    if not base.is_absolute():
        base = PRETRAINED.parent / base
    return load_json(base / entry["table1"]), load_json(base / entry["test_stats"])


def check_targets(rows: list[dict], stats: dict, targets: dict,
                  committed=(None, None)) -> list[tuple[str, bool]]:
    """(what, met) for each target of the recipe, on the evaluation's Table 1 and test split
    (``committed``: the card's tables, for a ``committed`` target)."""
    role = targets["role"]
    out = []
    nus = sorted({r["nu"] for r in rows})
    for nu in nus:
        r = _row(rows, role, nu)
        if "norm_uT" in targets:
            out.append((f"nu {nu:g}: norm u(T) {r['l2T']:.3g} <= {targets['norm_uT']:g}",
                        r["l2T"] <= targets["norm_uT"]))
        if "E_U" in targets:
            out.append((f"nu {nu:g}: E_u {r['E_u']:.3g}, E_U {r['E_U']:.3g} <= "
                        f"{targets['E_U']:g}", max(r["E_u"], r["E_U"]) <= targets["E_U"]))
    cm = targets.get("committed")
    if cm and committed[0] is not None:
        for nu in nus:
            r, c = _row(rows, role, nu), _row(committed[0], role, nu)
            fu, fe = cm["norm_uT_factor"], cm["E_U_factor"]
            out.append((f"nu {nu:g}: norm u(T) {r['l2T']:.3g} <= {fu:g} x the committed "
                        f"{c['l2T']:.3g}", r["l2T"] <= fu * c["l2T"]))
            out.append((f"nu {nu:g}: E_U {r['E_U']:.3g} <= {fe:g} x the committed "
                        f"{c['E_U']:.3g}", r["E_U"] <= fe * c["E_U"]))
    elif cm:
        out.append(("the committed card's tables (none in pretrained/index.json)", False))
    s = stats[role]
    if "test_E_U_median" in targets:
        lim = targets["test_E_U_median"]
        out.append((f"test split: median E_U {s['E_U_median']:.3g} <= {lim:g}",
                    s["E_U_median"] <= lim))
    if "test_stabilised" in targets:
        out.append((f"test split: stabilised {100 * s['frac_stabilised']:.1f} % >= "
                    f"{100 * targets['test_stabilised']:g} %",
                    s["frac_stabilised"] >= targets["test_stabilised"]))
    vs = targets.get("versus")
    if vs:
        for nu in nus:
            r, b = _row(rows, role, nu), _row(rows, vs["role"], nu)
            k = vs["norm_uT_ratio"]
            out.append((f"nu {nu:g}: norm u(T) {r['l2T']:.3g} <= {k:g} x {vs['role']}'s "
                        f"{b['l2T']:.3g}", r["l2T"] <= k * b["l2T"]))
            out.append((f"nu {nu:g}: E_U {r['E_U']:.3g} <= {vs['E_U_ratio']:g} x {vs['role']}'s "
                        f"{b['E_U']:.3g}", r["E_U"] <= vs["E_U_ratio"] * b["E_U"]))
    return out


def comparison_markdown(rec: Recipe, rows, stats, state, checks) -> str:
    """The rebuilt model's Table 1 and test split beside the committed card's, the targets
    and every stage's wall time."""
    role = rec.targets["role"]
    ref_rows, ref_stats = committed_tables(rec.name)
    lines = [f"# rdjax reproduce {rec.name}", "", rec.about, "",
             "| nu | norm u(T) rebuilt / committed | E_u rebuilt / committed | "
             "E_U rebuilt / committed |", "|---|---|---|---|"]

    def pair(a, b, k):
        return f"{a[k]:.3e} / {b[k]:.3e}" if b is not None else f"{a[k]:.3e} / -"

    for nu in sorted({r["nu"] for r in rows}):
        r = _row(rows, role, nu)
        c = _row(ref_rows, role, nu) if ref_rows else None
        lines.append(f"| {nu:g} | {pair(r, c, 'l2T')} | {pair(r, c, 'E_u')} | "
                     f"{pair(r, c, 'E_U')} |")
    if stats and role in stats:
        s, c = stats[role], (ref_stats or {}).get(role)
        lines += ["", "| test split | rebuilt | committed |", "|---|---|---|"]
        for k in ("E_U_median", "E_U_p90", "E_U_max", "l2T_median", "l2T_max",
                  "frac_stabilised"):
            lines.append(f"| {k} | {s[k]:.3e} | {c[k]:.3e} |" if c else f"| {k} | {s[k]:.3e} | - |")
    lines += ["", "Targets:", ""] + [f"- [{'x' if ok else ' '}] {w}" for w, ok in checks]
    taken = state.get("taken")
    names = [s.name for s in rec.stages]
    skip = not_run(rec, taken["stage"]) if taken else set()
    done = {n: v for n, v in state["stages"].items()  # the stages this rebuild stands on
            if n in names and n not in skip}
    total = sum(v["seconds"] for v in done.values())
    if taken:
        lines += ["", f"Rebuilt from stage {taken['stage']} on: its output taken from "
                  f"`{taken['model']}`, the stages before it not run."]
    lines += ["", f"Stages (wall time, {total / 60:.1f} min in all):", ""]
    lines += [f"- {n}: taken from `{done[n]['argv'][1]}`" if done[n]["argv"][0] == "taken" else
              f"- {n}: {done[n]['seconds']:.0f} s: `rdjax {shlex.join(done[n]['argv'])}`"
              for n in names if n in done]  # in the recipe's order (the record sorts its keys)
    return "\n".join(lines) + "\n"


def cmd_reproduce(args) -> None:
    if args.list:
        for n in recipe_names():
            print(n)
        return
    if args.name is None:
        raise UserError(f"name a recipe: {', '.join(recipe_names())} (or --list)")
    workdir = Path(args.workdir or Path("runs") / "reproduce" / (
        args.name + ("-tiny" if args.tiny else "")))
    rec = load_recipe(args.name, workdir)
    start = parse_from(rec, args.from_stage, workdir) if args.from_stage else None
    if args.plan:
        _, state = open_state(rec, workdir, args.tiny)
        print(plan_text(rec, plan_recipe(rec, state, tiny=args.tiny, workdir=workdir,
                                         start=start), workdir), end="")
        return
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    with workdir_lock(workdir, f"rdjax reproduce {args.name}"):
        state = run_recipe(rec, workdir, tiny=args.tiny, run=args.run_command, log=log,
                           start=start)
    ev = workdir / rec.stages[-1].name / "eval"
    rows, stats = load_json(ev / "table1.json"), load_json(ev / "test_stats.json")
    checks = check_targets(rows, stats, rec.targets, committed_tables(rec.name))
    text = comparison_markdown(rec, rows, stats, state, checks)
    atomic_write_text(workdir / "reproduce.md", text)
    print(text, end="")
    met = sum(ok for _, ok in checks)
    print(f"{rec.name}: rebuilt model {rec.result}; {met} of {len(checks)} targets met; "
          f"wrote {workdir / 'reproduce.md'}")
    if met < len(checks) and not args.tiny:
        raise UserError(f"the rebuilt model misses {len(checks) - met} target(s)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "reproduce",
        help="rebuild a blessed model from nothing (data, training, fine-tuning, evaluation) "
        "and compare it with its card",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("name", nargs="?", help="the model's index name (--list: the recipes)")
    p.add_argument("--workdir", default=None,
                   help="run folder (default runs/reproduce/NAME, or NAME-tiny)")
    p.add_argument("--tiny", action="store_true",
                   help="the recipe's stages at the tiny scale (seconds to minutes): checks it "
                   "runs; the targets are reported, not required")
    p.add_argument("--from", dest="from_stage", metavar="STAGE=MODEL", default=None,
                   help="rebuild only the stages after STAGE, from MODEL (a model folder or a "
                   "committed model's name) as its output; the stages before it are not run")
    p.add_argument("--plan", action="store_true",
                   help="say which stages are done and which would run, and run nothing")
    p.add_argument("--list", action="store_true", help="list the recipes")
    p.set_defaults(func=cmd_reproduce)
