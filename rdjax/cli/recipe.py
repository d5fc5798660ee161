"""Recipes: the named lists of rdjax commands that rebuild a model (``rdjax reproduce``).

A recipe is ``rdjax/cli/recipes/<NAME>.toml``: the config preset, the model it makes
(``result``), its stages (``[[stage]]``: a name, the rdjax command with ``{stage}``
placeholders for other stages' folders, optional ``[stage.set]`` fields, ``config`` and
``data``), the targets the rebuilt model is checked against and the ``[tiny]`` settings.
``extends = "BASE"`` makes it BASE's stages but its evaluation, then its own.  This module
reads and checks them; ``rdjax.cli.reproduce`` runs them.
"""

from __future__ import annotations

import os
import shlex
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from rdjax.errors import UserError
from rdjax.models.checkpoint import find_checkpoint_root, resolve_model

RECIPES = "rdjax.cli.recipes"


@dataclass(frozen=True)
class Stage:
    name: str
    argv: tuple[str, ...]  # the rdjax command, placeholders filled, without --config/--workdir
    config: str | None = None  # its own preset (None: the recipe's)
    data: str = "data"  # the data stage whose data set it reads

    def command(self, config: str, workdir: Path, sets: list[str]) -> list[str]:
        """The full argv: the stage's command in its own folder under ``config``, then
        ``sets`` (the tiny scale's settings) after the stage's own ``--set``s."""
        extra = [a for s in sets for a in ("--set", s)]
        return [*self.argv, "--config", config, "--workdir", str(workdir), *extra]


@dataclass(frozen=True)
class Recipe:
    name: str
    about: str
    config: str
    result: str  # the rebuilt model, relative to the workdir
    stages: tuple[Stage, ...]
    targets: dict
    tiny_sets: tuple[str, ...]
    extends: tuple[str, ...] = ()  # the recipes it continues, nearest first


def recipe_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files(RECIPES).iterdir()
                  if p.name.endswith(".toml"))


def _text(v) -> str:
    """A TOML value as the text of --set SECTION.FIELD=VALUE."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return ",".join(_text(x) for x in v)
    return str(v)


def _sets(table: dict) -> list[str]:
    """``{"finetune": {"steps": 1500}}`` -> ``["finetune.steps=1500"]``."""
    return [f"{sec}.{k}={_text(v)}" for sec, fields in table.items() for k, v in fields.items()]


def _read_toml(name: str, seen: tuple[str, ...] = ()) -> tuple[dict, tuple[str, ...]]:
    """A recipe's table with ``extends = "BASE"`` resolved: BASE's stages but its
    evaluation, then its own; the preset and the [tiny] settings BASE's where it sets none.
    Returns (table, the recipes it extends, nearest first)."""
    if name not in recipe_names():
        what = f"recipe {seen[-1]} extends" if seen else "no recipe"
        raise UserError(f"{what} {name!r}; recipes: {', '.join(recipe_names())}")
    if name in seen:
        raise UserError(f"recipe {name} extends itself (through {' -> '.join(seen)})")
    d = tomllib.loads(resources.files(RECIPES).joinpath(f"{name}.toml").read_text())
    if "extends" not in d:
        return d, ()
    base, chain = _read_toml(d["extends"], (*seen, name))
    own = d.get("stage", [])
    stages = [s for s in base["stage"] if shlex.split(s["run"])[:1] != ["eval"]] + own
    for key in ("config", "tiny"):
        if key not in d and key in base:
            d[key] = base[key]
    return {**d, "stage": stages}, (d["extends"], *chain)


def load_recipe(name: str, workdir: Path) -> Recipe:
    """The recipe ``name`` with its ``{stage}`` placeholders pointing into ``workdir``."""
    d, extends = _read_toml(name)
    names = [s["name"] for s in d["stage"]]
    if len(set(names)) != len(names):
        raise UserError(f"recipe {name}: stage names repeat ({', '.join(names)})")
    where = {n: str(workdir if n == "data" else workdir / n) for n in names}
    data_stages = {s["name"] for s in d["stage"] if shlex.split(s["run"])[:1] == ["data"]}
    stages = []
    for s in d["stage"]:
        argv = [a.format(**where) for a in shlex.split(s["run"])]
        argv += [a for item in _sets(s.get("set", {})) for a in ("--set", item)]
        data = s.get("data", "data")
        if data not in data_stages or names.index(data) > names.index(s["name"]):
            raise UserError(f"recipe {name}: stage {s['name']} reads data {data!r}, which is "
                            f"no earlier data stage")
        stages.append(Stage(s["name"], tuple(argv), config=s.get("config"), data=data))
    return Recipe(name=name, about=d["about"], config=d["config"],
                  result=d["result"].format(**where), stages=tuple(stages),
                  targets=d.get("targets", {}), tiny_sets=tuple(_sets(d.get("tiny", {}))),
                  extends=extends)


def parse_from(rec: Recipe, spec: str, workdir: Path) -> tuple[str, Path, Path]:
    """``STAGE=MODEL`` -> (stage, the model folder, where the later stages read the stage's
    output); a one-line error for an unknown stage, a folder with no model, or a stage whose
    output no later stage reads."""
    name, sep, model = spec.partition("=")
    names = [s.name for s in rec.stages]
    if not sep or not model:
        raise UserError(f"--from takes STAGE=MODEL, not {spec!r}")
    if name not in names or rec.stages[names.index(name)].argv[0] in ("data", "eval"):
        steps = [s.name for s in rec.stages if s.argv[0] not in ("data", "eval")]
        raise UserError(f"--from {spec}: recipe {rec.name} has no training stage {name!r}; "
                        f"its stages: {', '.join(steps)}")
    src = resolve_model(model)
    find_checkpoint_root(src)  # a one-line error where it holds no model
    k = names.index(name)
    later = [a for s in rec.stages[k + 1:] for a in s.argv] + [rec.result]

    def read(stage: str) -> set[str]:  # the paths of the stage's outputs that later stages read
        prefix = str(workdir / stage) + os.sep
        return {a[a.index(prefix):] for a in later if prefix in a}

    left_out = not_run(rec, name)
    skipped = [n for n in names[:k] if n in left_out and read(n)]
    if skipped:
        raise UserError(f"--from {spec}: the stages after {name} also read the output of "
                        f"{', '.join(skipped)}, which would not run; take a later stage")
    outs = read(name)
    if len(outs) != 1:
        raise UserError(f"--from {spec}: the stages after {name} read "
                        f"{'no output of it' if not outs else ', '.join(sorted(outs))}")
    return name, src, Path(outs.pop())


def not_run(rec: Recipe, stage: str) -> set[str]:
    """The stages a ``--from stage=...`` run leaves out: those before it, but the data stages
    that a later one reads."""
    names = [s.name for s in rec.stages]
    k = names.index(stage)
    read = {s.data for s in rec.stages[k + 1:]}
    return {n for n in names[:k] if n not in read}
