"""`rdjax reproduce`: every recipe parses into valid rdjax commands, the targets are checked
as written, and (slow tier) every recipe runs end to end at the tiny scale and resumes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rdjax.cli import build_parser, main
from rdjax.cli.recipe import load_recipe, parse_from, recipe_names
from rdjax.cli.reproduce import check_targets
from rdjax.models.checkpoint import pretrained_index

BLESSED = {m["name"] for m in pretrained_index() if m.get("blessed")}
COMMITTED = {m["name"] for m in pretrained_index()}


def test_every_recipe_is_a_committed_model_and_every_blessed_model_has_one():
    names = set(recipe_names())
    assert names <= COMMITTED  # paper-mod keeps its recipe, unblessed since issue #24
    assert BLESSED <= names


@pytest.mark.parametrize("name", recipe_names())
def test_recipe_stages_are_valid_commands(name, tmp_path):
    rec = load_recipe(name, tmp_path)
    ap = build_parser()
    assert rec.stages[0].name == "data" and rec.stages[-1].argv[0] == "eval"
    assert len({s.name for s in rec.stages}) == len(rec.stages)
    for tiny in (False, True):
        sets = list(rec.tiny_sets) if tiny else []
        for s in rec.stages:
            argv = s.command("tiny" if tiny else rec.config, tmp_path / s.name, sets)
            assert not any("{" in a for a in argv), argv  # every placeholder filled
            args = ap.parse_args(argv)  # SystemExit on an unknown flag
            assert args.command == s.argv[0]
    # the model it rebuilds is an output of one of its stages
    assert str(tmp_path) in rec.result and rec.targets["role"]


def _rows(role, vals):
    return [{"controller": role, "nu": nu, "l2T": a, "E_u": b, "E_U": c}
            for nu, (a, b, c) in vals.items()]


def test_check_targets_counts_each_cell():
    rows = _rows("x", {4.3: (1e-5, 5e-3, 5e-3), 6.5: (2e-4, 5e-3, 2e-2)})
    rows += _rows("ref", {4.3: (1e-3, 0, 4e-3), 6.5: (1e-4, 0, 1e-2)})
    stats = {"x": {"E_U_median": 0.015, "frac_stabilised": 0.99}}
    t = {"role": "x", "norm_uT": 1e-4, "E_U": 1e-2, "test_E_U_median": 2e-2,
         "test_stabilised": 1.0, "versus": {"role": "ref", "norm_uT_ratio": 0.1, "E_U_ratio": 2}}
    got = [ok for _, ok in check_targets(rows, stats, t)]
    # 4.3: norm ok, E ok; 6.5: norm no, E no; median ok, stabilised no;
    # versus 4.3: 1e-5 <= 1e-4 ok, 5e-3 <= 8e-3 ok; 6.5: 2e-4 <= 1e-5 no, 2e-2 <= 2e-2 ok
    assert got == [True, True, False, False, True, False, True, True, False, True]
    committed = (_rows("x", {4.3: (5e-7, 0, 4e-3), 6.5: (1e-4, 0, 1e-2)}), None)
    t = {"role": "x", "committed": {"E_U_factor": 1.5, "norm_uT_factor": 10}}
    got = [ok for _, ok in check_targets(rows, stats, t, committed)]
    assert got == [False, True, True, False]


def test_unknown_recipe_is_one_line(capsys):
    assert main(["reproduce", "paper-nope"]) == 2
    err = capsys.readouterr().err
    assert f"no recipe 'paper-nope'; recipes: {', '.join(recipe_names())}" in err
    assert "paper-05ms-lti-floor-finetuned" in recipe_names()


@pytest.mark.slow
@pytest.mark.parametrize("name", recipe_names())
def test_recipe_runs_at_tiny_scale_and_resumes(name, tmp_path, capsys):
    wd = tmp_path / "r"
    assert main(["reproduce", name, "--tiny", "--workdir", str(wd)]) == 0
    out = capsys.readouterr().out
    rec = load_recipe(name, wd)
    assert Path(rec.result).is_dir()
    state = json.loads((wd / "reproduce.json").read_text())
    assert set(state["stages"]) == {s.name for s in rec.stages}
    assert "targets met" in out and (wd / "reproduce.md").is_file()
    # a second run finds every stage done and only re-checks
    assert main(["reproduce", name, "--tiny", "--workdir", str(wd)]) == 0
    assert capsys.readouterr().err.count("done before") == len(rec.stages)
    # --from the latest training stage but the last that the stages after it allow (none
    # of them reads an earlier one's output), with the first run's model: only what follows
    from rdjax.errors import UserError

    steps = [s.name for s in rec.stages if s.argv[0] not in ("data", "eval")][:-1]
    for k in reversed(steps):
        try:
            _, _, made = parse_from(rec, f"{k}={rec.result}", wd)
            break
        except UserError:
            continue
    else:
        return
    wd2 = tmp_path / "from"
    assert main(["reproduce", name, "--tiny", "--workdir", str(wd2), "--from", f"{k}={made}"]) == 0
    err = capsys.readouterr().err
    names = [s.name for s in rec.stages]
    data_after = {s.data for s in rec.stages[names.index(k) + 1:]}
    assert err.count("not run (--from") == sum(n not in data_after for n in names[:names.index(k)])
    assert err.count(": rdjax ") == len(names) - names.index(k) - 1 + len(data_after)
    assert Path(load_recipe(name, wd2).result).is_dir()
    assert "taken from" in (wd2 / "reproduce.md").read_text()


def test_a_stage_whose_command_changed_runs_again_with_every_later_one(tmp_path):
    """run_recipe skips a recorded stage only while its command is the recipe's (a field
    under its old name counts as the same); a changed one runs again, and so do those after,
    as plan_recipe says beforehand."""
    from rdjax.cli.reproduce import plan_recipe, run_recipe

    rec = load_recipe("paper-05ms-lti-floor-finetuned", tmp_path)
    (tmp_path / "data").mkdir()  # what the stages link to
    ran = []
    state = run_recipe(rec, tmp_path, tiny=False, run=lambda a: ran.append(a[0]) or 0,
                       log=lambda s: None)
    assert len(ran) == len(rec.stages)
    # the record of an older recipe: the "first" stage under the old field name, the "floor"
    # stage with another setting
    for st in state["stages"].values():
        st["argv"] = [a.replace("model.first_weight", "model.lti_first_weight") for a in st["argv"]]
    state["stages"]["floor"]["argv"] = [a.replace("w_tail=", "w_tail=9") for a in
                                        state["stages"]["floor"]["argv"]]
    (tmp_path / "reproduce.json").write_text(json.dumps(state))
    names = [s.name for s in rec.stages]
    k = names.index("floor")
    steps = plan_recipe(rec, state, tiny=False, workdir=tmp_path)
    assert [st.action for st in steps] == ["done"] * k + ["changed"] + ["after"] * (
        len(names) - k - 1)
    ran.clear()
    run_recipe(rec, tmp_path, tiny=False, run=lambda a: ran.append(a[a.index("--workdir") + 1])
               or 0, log=lambda s: None)
    assert ran == [str(st.folder) for st in steps if st.runs]  # floor and eval, not first
    assert ran == [str(tmp_path / n) for n in names[k:]]


def test_a_stage_runs_under_its_own_preset_on_its_own_data(tmp_path):
    """The LSTM recipe's 1 ms stages: --config paper-1ms, data/ linked to the 1 ms data stage's
    set; the 0.5 ms stages: the recipe's preset and the main data set.  A stage that names a
    data stage that is not an earlier one is refused when the recipe is read."""
    import os

    from rdjax.cli.reproduce import run_recipe
    from rdjax.errors import UserError

    rec = load_recipe("paper-05ms-lstm-lead", tmp_path)
    (tmp_path / "data").mkdir()
    seen = {}

    def run(argv):
        seen[argv[argv.index("--workdir") + 1]] = argv[argv.index("--config") + 1]
        return 0

    run_recipe(rec, tmp_path, tiny=False, run=run, log=lambda s: None)
    assert seen[str(tmp_path / "data1ms")] == "paper-1ms"
    assert seen[str(tmp_path / "mod1ms")] == seen[str(tmp_path / "eu2")] == "paper-1ms"
    assert seen[str(tmp_path / "mod")] == "paper-05ms" and seen[str(tmp_path)] == "paper-05ms"
    assert os.readlink(tmp_path / "mod1ms" / "data") == os.path.join("..", "data1ms", "data")
    assert os.readlink(tmp_path / "mod" / "data") == os.path.join("..", "data")
    assert not (tmp_path / "data1ms" / "data").is_symlink()  # a data stage writes its own
    from rdjax.cli import recipe as rp

    text = rp.resources.files(rp.RECIPES).joinpath("paper-05ms-lstm-lead.toml").read_text()
    bad = tmp_path / "recipes"
    bad.mkdir()
    (bad / "bad.toml").write_text(text.replace('data = "data1ms"', 'data = "eu"', 1))
    with pytest.raises(UserError, match="no earlier data stage"):
        _load_from(bad / "bad.toml", tmp_path)


def test_a_recipe_that_extends_another_continues_its_run(tmp_path):
    """extends = "base": base's stages but its eval, then the recipe's own, under base's
    preset; a workdir where base has run is continued (its stages done), and a cycle of
    extends or a missing base is refused in one line."""
    from rdjax.cli.reproduce import run_recipe
    from rdjax.errors import UserError

    d = tmp_path / "recipes"
    d.mkdir()
    (d / "base.toml").write_text(
        'about = "b"\nconfig = "paper"\nresult = "{ft}/model"\n'
        '[[stage]]\nname = "data"\nrun = "data"\n'
        '[[stage]]\nname = "ft"\nrun = "train"\n'
        '[[stage]]\nname = "eval"\nrun = "eval --checkpoint finetuned={ft}/model"\n'
        '[tiny]\ntrain = {epochs = 1}\n')
    (d / "child.toml").write_text(
        'about = "c"\nextends = "base"\nresult = "{avg}/model"\n'
        '[[stage]]\nname = "avg"\nrun = "average {ft}/model {ft}/model --out {avg}/model"\n'
        '[[stage]]\nname = "eval"\nrun = "eval --checkpoint finetuned={avg}/model"\n')
    wd = tmp_path / "wd"
    base, child = _load_from(d / "base.toml", wd), _load_from(d / "child.toml", wd)
    assert [s.name for s in child.stages] == ["data", "ft", "avg", "eval"]
    assert child.stages[-1].argv[-1] == f"finetuned={wd / 'avg'}/model"
    assert (child.config, child.tiny_sets, child.extends) == ("paper", ("train.epochs=1",),
                                                              ("base",))
    (wd / "data").mkdir(parents=True)
    ran = []
    run_recipe(base, wd, tiny=False, run=lambda a: ran.append(a[0]) or 0, log=lambda s: None)
    assert ran == ["data", "train", "eval"]
    ran.clear()
    run_recipe(child, wd, tiny=False, run=lambda a: ran.append(a[0]) or 0, log=lambda s: None)
    assert ran == ["average", "eval"]
    assert json.loads((wd / "reproduce.json").read_text())["recipe"] == "child"
    (d / "base.toml").write_text('extends = "child"\n' + (d / "base.toml").read_text())
    with pytest.raises(UserError, match="extends itself"):
        _load_from(d / "child.toml", wd)
    (d / "base.toml").unlink()
    with pytest.raises(UserError, match="recipe child extends 'base'"):
        _load_from(d / "child.toml", wd)


def _load_from(path, workdir):
    """load_recipe on a recipe file outside the package (its name checked against it)."""
    from unittest import mock

    from rdjax.cli import recipe as rp

    class Files:
        def __init__(self, d):
            self.d = d

        def iterdir(self):
            return self.d.iterdir()

        def joinpath(self, n):
            return self.d / n

    with mock.patch.object(rp.resources, "files", lambda _pkg: Files(path.parent)):
        return rp.load_recipe(path.stem, workdir)


def test_floor_config_file_is_the_recipes_floor_stage(tmp_path):
    """experiments/configs/paper-05ms-floor-finetune.toml (make finetune-floor) and the
    recipe's fine-tuning stage set the same finetune fields."""
    from rdjax.overrides import apply_overrides, load_config, parse_set

    root = Path(__file__).resolve().parents[2]
    from_file = load_config(str(root / "experiments/configs/paper-05ms-floor-finetune.toml"))
    stage = {s.name: s for s in load_recipe("paper-05ms-lti-floor-finetuned", tmp_path).stages}
    argv = list(stage["floor"].argv)
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    from_recipe = apply_overrides(load_config("paper-05ms"), parse_set(sets))
    assert from_file.finetune == from_recipe.finetune
    assert from_file.finetune.steps == 1500 and from_file.name == "paper-05ms"


def test_from_a_stage_takes_its_model_and_runs_only_what_follows(tmp_path):
    """--from sm2=MODEL: MODEL is copied to where the next stage reads sm2's output, the
    stages before it are not run (but the data set the later ones read is), and the record
    and reproduce.md say what was taken; a run without --from runs the taken stage again."""
    from rdjax.cli.reproduce import (
        comparison_markdown,
        open_state,
        plan_recipe,
        plan_text,
        run_recipe,
    )
    from rdjax.errors import UserError

    wd = tmp_path / "wd"
    rec = load_recipe("paper-05ms-lstm-swa", wd)
    model = tmp_path / "m"
    (model / "checkpoints" / "best").mkdir(parents=True)
    (model / "config.json").write_text("{}")
    start = parse_from(rec, f"sm2={model}", wd)
    assert start == ("sm2", model, wd / "sm2" / "model")
    (wd / "data").mkdir(parents=True)
    names = [s.name for s in rec.stages]
    plan = lambda **kw: [st.action for st in plan_recipe(  # noqa: E731
        rec, open_state(rec, wd, False)[1], tiny=False, workdir=wd, **kw)]
    k = names.index("sm2")
    assert plan(start=start) == ["run"] + ["left out"] * (k - 1) + ["take"] + ["run"] * (
        len(names) - k - 1)
    text = plan_text(rec, plan_recipe(rec, open_state(rec, wd, False)[1], tiny=False,
                                      workdir=wd, start=start), wd)
    assert f"[{k + 1}/{len(names)}] sm2: taken from --from's model\n" in text
    assert text.endswith(f"0 of {len(names)} stages done (0.0 h recorded); sm2 taken from "
                         f"--from's model first; {len(names) - k} to run, from data\n")
    ran = []
    state = run_recipe(rec, wd, tiny=False, run=lambda a: ran.append(a) or 0,
                       log=lambda s: None, start=start)
    after = names[names.index("sm2") + 1:]
    assert [a[a.index("--workdir") + 1] for a in ran] == [str(wd)] + [str(wd / n) for n in after]
    assert (wd / "sm2" / "model" / "config.json").read_text() == "{}"
    assert ran[1][:3] == ["finetune", "--from", str(wd / "sm2" / "model")]
    assert state["taken"] == {"stage": "sm2", "model": str(model)}
    rows = _rows("finetuned", {4.3: (1e-5, 5e-3, 5e-3)})
    stats = {"finetuned": {k: 0.01 for k in ("E_U_median", "E_U_p90", "E_U_max",
                                              "l2T_median", "l2T_max", "frac_stabilised")}}
    text = comparison_markdown(rec, rows, stats, state, [])
    assert f"- sm2: taken from `{model}`" in text and "- mod1ms" not in text
    assert "- data:" in text and "- ceiling:" in text
    # the same --from again: every stage done; without it, sm2 and all after it run again
    assert plan(start=start) == ["done"] + ["left out"] * (k - 1) + ["taken"] + ["done"] * (
        len(names) - k - 1)
    assert plan() == ["done"] + ["run"] * (k - 1) + ["after"] * (len(names) - k)
    other = tmp_path / "m2"  # another model for the same stage: copied, and all after it run
    (other / "checkpoints" / "best").mkdir(parents=True)
    assert plan(start=parse_from(rec, f"sm2={other}", wd)) == ["done"] + ["left out"] * (
        k - 1) + ["take"] + ["after"] * (len(names) - k - 1)
    ran.clear()
    run_recipe(rec, wd, tiny=False, run=lambda a: ran.append(a) or 0, log=lambda s: None,
               start=start)
    assert ran == []
    run_recipe(rec, wd, tiny=False, run=lambda a: ran.append(a[0]) or 0, log=lambda s: None)
    assert len(ran) == len(names) - 1  # every stage but the data set
    for bad, msg in ((f"c4={model}", "also read the output of c1, c2, c3, which would not"),
                     (f"nope={model}", "has no training stage 'nope'"),
                     (f"eval={model}", "has no training stage 'eval'"),
                     ("sm2", "takes STAGE=MODEL"),
                     (f"sm2={tmp_path}", "holds no rdjax checkpoints")):
        with pytest.raises(UserError, match=msg):
            parse_from(rec, bad, wd)


def test_plan_says_what_a_run_would_do_and_runs_nothing(tmp_path, capsys):
    """--plan: one line per stage and a summary, without running or writing anything."""
    from rdjax.cli.reproduce import STATE, run_recipe

    wd = tmp_path / "wd"
    name = "paper-05ms-lti-floor-finetuned"
    n = len(load_recipe(name, wd).stages)
    main(["reproduce", name, "--workdir", str(wd), "--plan"])
    out = capsys.readouterr().out
    assert not wd.exists()
    assert f"[1/{n}] data: to run" in out and f"0 of {n} stages done" in out
    assert f"{n} to run, from data" in out
    (wd / "data").mkdir(parents=True)
    run_recipe(load_recipe(name, wd), wd, tiny=False, run=lambda a: 0, log=lambda s: None)
    state = json.loads((wd / STATE).read_text())
    state["stages"]["eval"]["argv"].append("--set=x")
    (wd / STATE).write_text(json.dumps(state))
    main(["reproduce", name, "--workdir", str(wd), "--plan"])
    out = capsys.readouterr().out
    assert f"[{n}/{n}] eval: to run again: its command changed since it ran" in out
    assert f"{n - 1} of {n} stages done" in out and "1 to run, from eval" in out
    assert json.loads((wd / STATE).read_text()) == state
    for bad, msg in (("{not", "cannot read"), ("[]", "is not a reproduce run's record")):
        (wd / STATE).write_text(bad)  # a damaged record: one line, exit 2, for a run too
        for extra in (["--plan"], []):
            assert main(["reproduce", name, "--workdir", str(wd), *extra]) == 2
            err = capsys.readouterr().err
            assert msg in err and len(err.strip().splitlines()) == 1, err
