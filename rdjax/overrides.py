"""A run's config from the command line or a file: ``--config NAME|FILE`` and ``--set
SECTION.FIELD=VALUE``, each value typed by its field and checked by the section's own
construction (``rdjax.config``)."""

from __future__ import annotations

import dataclasses
import difflib
import json
import typing
from pathlib import Path
from typing import Any

from rdjax.config import PRESETS, SECTIONS, Config, current_field
from rdjax.errors import UserError


def load_config(spec: str) -> Config:
    """A preset name, or a config file (``.toml`` or ``.json``) naming its ``base`` preset
    (default ``quick``) and the fields it changes::

        base = "paper-05ms"
        name = "my-run"          # optional; the default workdir is runs/<name>
        [data]
        nu_min = 3.0
        [train]
        lr = 3e-4
    """
    if spec in PRESETS:
        return PRESETS[spec]
    path = Path(spec)
    if path.suffix not in (".toml", ".json"):
        raise UserError(f"unknown config {spec!r}; choose one of {sorted(PRESETS)} or give a "
                        f".toml or .json config file")
    if not path.is_file():
        raise UserError(f"config file {spec} does not exist")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            import tomllib

            d = tomllib.loads(text)
        else:
            d = json.loads(text)
    except ValueError as e:
        raise UserError(f"config file {spec} is not valid {path.suffix[1:].upper()}: "
                        f"{str(e).splitlines()[0]}") from None
    if not isinstance(d, dict):
        raise UserError(f"config file {spec} must hold a table of sections")
    base = d.pop("base", "quick")
    if base not in PRESETS:
        raise UserError(f"config file {spec}: base {base!r} is not a preset; choose one of "
                        f"{sorted(PRESETS)}")
    cfg = PRESETS[base]
    if "name" in d:
        cfg = apply_overrides(cfg, {"name": d.pop("name")}, what=f"config file {spec}")
    flat = {"seed": d.pop("seed")} if "seed" in d else {}
    for sec, vals in d.items():
        if sec not in SECTIONS or not isinstance(vals, dict):
            raise UserError(f"config file {spec}: unknown section {sec!r}; sections are "
                            f"{', '.join(SECTIONS)} (and the keys base, name, seed)")
        flat.update({f"{sec}.{k}": v for k, v in vals.items()})
    return apply_overrides(cfg, flat, what=f"config file {spec}")


def parse_set(items: list[str]) -> dict[str, str]:
    """``["train.lr=3e-4", ...]`` -> ``{"train.lr": "3e-4", ...}`` (values still text)."""
    out = {}
    for item in items:
        key, eq, val = item.partition("=")
        if not eq or not key.strip():
            raise UserError(f"--set expects SECTION.FIELD=VALUE, got {item!r}")
        out[key.strip()] = val.strip()
    return out


def apply_overrides(cfg: Config, changes: dict[str, Any], *, what: str = "--set") -> Config:
    """``cfg`` with ``{"section.field": value}`` changed, each value (text, or a number from a
    file) converted to the field's type and checked by the section's own construction."""
    by_section: dict[str | None, dict[str, Any]] = {}
    for key, val in changes.items():
        sec, _, fld = key.rpartition(".")
        fld = current_field(sec, fld)  # a field under its old name is the same field
        cls = SECTIONS.get(sec) if sec else Config
        if cls is None:
            raise UserError(f"{what}: unknown section {sec!r} in {key!r}; sections are "
                            f"{', '.join(SECTIONS)}")
        hints = typing.get_type_hints(cls)
        if fld not in hints or (cls is Config and fld in SECTIONS):
            near = difflib.get_close_matches(fld, [h for h in hints if h not in SECTIONS], n=1)
            hint = f" (did you mean {(sec + '.') if sec else ''}{near[0]}?)" if near else ""
            raise UserError(f"{what}: {key!r} is not a config field{hint}")
        by_section.setdefault(sec or None, {})[fld] = _typed(hints[fld], val, key, what)
    top = by_section.pop(None, {})
    for sec, kw in by_section.items():
        top[sec] = dataclasses.replace(getattr(cfg, sec), **kw)
    return dataclasses.replace(cfg, **top)


def _typed(tp, val, key: str, what: str):
    """``val`` (text or a parsed TOML/JSON value) as a value of the annotation ``tp``."""
    def bad(kind):
        return UserError(f"{what}: {key} must be {kind}, got {val!r}")

    args = typing.get_args(tp)
    if type(None) in args:  # Optional[X]
        if val is None or (isinstance(val, str) and val.lower() in ("none", "null", "")):
            return None
        tp = next(a for a in args if a is not type(None))
        args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple:
        items = val.split(",") if isinstance(val, str) else val
        if not isinstance(items, (list, tuple)):
            raise bad("a comma-separated list")
        inner = args[0]
        vals = tuple(_typed(inner, v.strip() if isinstance(v, str) else v, key, what)
                     for v in items if not (isinstance(v, str) and not v.strip()))
        if args[-1] is not Ellipsis and len(vals) != len(args):
            raise bad(f"a list of {len(args)} values")
        return vals
    if tp is bool:
        if isinstance(val, bool):
            return val
        if isinstance(val, str) and val.lower() in ("true", "1", "yes", "false", "0", "no"):
            return val.lower() in ("true", "1", "yes")
        raise bad("true or false")
    if tp is int:
        if isinstance(val, int) and not isinstance(val, bool):
            return val
        try:
            return int(val) if isinstance(val, str) else _no()
        except (ValueError, TypeError):
            raise bad("an integer") from None
    if tp is float:
        if isinstance(val, (int, float)) and not isinstance(val, bool):
            return float(val)
        try:
            v = float(val) if isinstance(val, str) else _no()
        except (ValueError, TypeError):
            raise bad("a number") from None
        return v
    if tp is str:
        if not isinstance(val, str):
            raise bad("text")
        return val
    raise bad(f"a {tp}")  # pragma: no cover - every field has one of the types above


def _no():
    raise TypeError
