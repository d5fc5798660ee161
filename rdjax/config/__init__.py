"""Frozen, typed configuration trees with named presets (``quick``, ``paper``, ...).

The resolved config is written beside every artefact (data set, checkpoint, metrics) as JSON
and checked by whatever reads the artefact back (see ``check_matches``).  Every stage's options
live here: data, model, train, eval (``rdjax.config.sections``), finetune, dagger and the
kernel operator (``rdjax.config.stages``); this module holds the tree, its presets and its
(de)serialisation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rdjax.config.sections import DataConfig, EvalConfig, ModelConfig, TrainConfig, check_families
from rdjax.config.stages import (
    IMIT,
    SELECT,
    TAIL_REF,
    DaggerConfig,
    FinetuneConfig,
    KernelOperatorConfig,
)
from rdjax.errors import UserError

__all__ = ["IMIT", "PRESETS", "RENAMED", "SECTIONS", "SELECT", "TAIL_REF", "Config",
           "DaggerConfig", "DataConfig", "EvalConfig", "FinetuneConfig", "KernelOperatorConfig",
           "ModelConfig", "TrainConfig", "check_families", "check_matches", "current_field",
           "default_workdir", "from_dict", "get_config", "replace", "to_dict"]


@dataclass(frozen=True)
class Config:
    name: str = "paper"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)
    dagger: DaggerConfig = field(default_factory=DaggerConfig)
    kernel_op: KernelOperatorConfig = field(default_factory=KernelOperatorConfig)


PRESETS: dict[str, Config] = {
    "paper": Config(name="paper"),
    # the paper's data and network with the controller at the data rate (1 ms, 2000 samples):
    # half the zero-order-hold floor of the 2 ms "paper" controller, at twice the training cost
    "paper-1ms": Config(name="paper-1ms", train=TrainConfig(stride=1)),
    # data and controller at 0.5 ms (4000 samples): the exact law sampled and held at 0.5 ms
    # is E_U 6.8e-3 / E_u 9.1e-3 from the continuous law at nu = 6.5, under the 1e-2 targets
    # that the 1 ms hold alone (1.39e-2 / 1.91e-2) already misses; twice the 1 ms cost
    "paper-05ms": Config(name="paper-05ms", data=DataConfig(dt_sample=5e-4),
                         train=TrainConfig(stride=1)),
    # 200 lam x 2 u0 (not 100 x 4): the same trajectories, so the same training cost, but
    # twice the training lam; the kernel operator, which learns from lam alone, meets every
    # Table 1 target on them (docs/results/default-configuration.md)
    "quick": Config(
        name="quick",
        data=DataConfig(n_lam=200, n_ic=2, chunk_lam=100),
        model=ModelConfig(width=64, m=32, d_lam=16, lstm_hidden=64, q_width=64),
        train=TrainConfig(epochs=200, batch_size=16, lr=3e-3, warmup_epochs=5, cl_val_every=10),
        eval=EvalConfig(max_test=40),
    ),
    # a few seconds end to end: for tests and smoke runs
    "tiny": Config(
        name="tiny",
        data=DataConfig(n_lam=10, n_ic=2, chunk_lam=5, T=0.5, dt_sample=1e-3),
        model=ModelConfig(n_sensors=21, width=16, m=8, d_lam=4, lstm_hidden=16, q_width=16,
                          q_depth=1),
        # full_every=1: one compiled step shape (the prefix steps are tested on their own)
        train=TrainConfig(epochs=3, batch_size=4, stride=10, cl_val_every=0, full_every=1),
        eval=EvalConfig(max_test=2, long_T=3.0),
    ),
}


def default_workdir(cfg: Config) -> Path:
    """Where a stage of ``cfg`` reads and writes when no workdir is given: runs/<config name>."""
    return Path("runs") / cfg.name


def get_config(name: str) -> Config:
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(f"unknown config {name!r}; choose one of {sorted(PRESETS)}") from None


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


SECTIONS = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "eval": EvalConfig,
            "finetune": FinetuneConfig, "dagger": DaggerConfig, "kernel_op": KernelOperatorConfig}


# fields renamed since a stored config could have been written: (section, old) -> new
RENAMED = {("model", "lti_first_weight"): "first_weight"}


def current_field(section: str, field: str) -> str:
    """The name a config field has now (``RENAMED``): stored configs, --set, config files and
    recorded commands all read an old name as the field it became."""
    return RENAMED.get((section, field), field)


def from_dict(d: dict) -> Config:
    """The Config of a stored dict (a section or field missing there takes its default; a
    field under its old name (RENAMED) is read under its new one)."""
    sub = SECTIONS
    kw = {k: v for k, v in d.items() if k not in sub}
    for k, cls in sub.items():
        if k in d:
            vals = {current_field(k, kk): tuple(vv) if isinstance(vv, list) else vv
                    for kk, vv in d[k].items()}
            kw[k] = cls(**vals)
    return Config(**kw)


def replace(cfg, **changes):
    return dataclasses.replace(cfg, **changes)


def check_matches(stored: dict, expected: dict, *, what: str, keys: tuple[str, ...] | None = None):
    """Raise UserError naming the first field where a stored artefact's config differs."""
    names = keys if keys is not None else tuple(sorted(set(stored) | set(expected)))
    for k in names:
        a, b = stored.get(k), expected.get(k)
        if isinstance(a, list):
            a = tuple(a)
        if isinstance(b, list):
            b = tuple(b)
        if a != b:
            raise UserError(
                f"{what} was made with {k}={a!r} but the config asks for {k}={b!r}; "
                f"regenerate it or use the matching config"
            )
