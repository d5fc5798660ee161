"""The config tree: every stage's options in one frozen tree, checked at construction, and
round-tripped through the JSON written beside every artefact."""

import dataclasses
import json

import pytest

from rdjax.config import (
    PRESETS,
    SECTIONS,
    Config,
    DaggerConfig,
    DataConfig,
    FinetuneConfig,
    KernelOperatorConfig,
    ModelConfig,
    TrainConfig,
    default_workdir,
    from_dict,
    get_config,
    replace,
    to_dict,
)
from rdjax.errors import UserError


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_json(name):
    cfg = get_config(name)
    again = from_dict(json.loads(json.dumps(to_dict(cfg))))
    assert again == cfg
    assert hash(again) == hash(cfg)  # frozen and hashable: a static argument of jit


def test_every_stage_is_a_section_of_the_tree():
    fields = {f.name for f in dataclasses.fields(Config)}
    assert set(SECTIONS) <= fields
    cfg = Config()
    for name, cls in SECTIONS.items():
        assert isinstance(getattr(cfg, name), cls)


def test_a_stored_config_missing_a_section_or_field_takes_the_defaults():
    d = to_dict(get_config("tiny"))
    del d["finetune"]
    del d["train"]["late_rate"]
    cfg = from_dict(d)
    assert cfg.finetune == FinetuneConfig()
    assert cfg.train.late_rate == TrainConfig().late_rate
    assert cfg.data == get_config("tiny").data


@pytest.mark.parametrize("cls, field, bad, match", [
    (DataConfig, "n_lam", 0, "data.n_lam"),
    (DataConfig, "nu_max", 3.0, "nu_min=4.0 exceeds"),
    (DataConfig, "split", (0.5, 0.2, 0.2), "sum to 1"),
    (DataConfig, "ic_norm_min", -1.0, "ic_norm_min"),
    (ModelConfig, "lstm_hidden", 0, "model.lstm_hidden"),
    (ModelConfig, "lti_first_weight", 1.5, "model.lti_first_weight"),
    (TrainConfig, "lr", float("nan"), "train.lr"),
    (TrainConfig, "lead", 2.0, "train.lead"),
    (TrainConfig, "scale_max", 0.5, "train.scale_max"),
    (TrainConfig, "stride", 0, "train.stride"),
    (FinetuneConfig, "w_sup", -1.0, "finetune.w_sup"),
    (FinetuneConfig, "imit", "l1", "imit must be one of"),
    (FinetuneConfig, "tail_from", 1.0, "tail_from"),
    (DaggerConfig, "rounds", 0, "dagger.rounds"),
    (KernelOperatorConfig, "lr", 0.0, "kernel_op.lr"),
])
def test_bad_values_are_refused_at_construction(cls, field, bad, match):
    with pytest.raises(UserError, match=match):
        cls(**{field: bad})
    with pytest.raises(UserError, match=match):  # replace() checks again
        replace(cls(), **{field: bad})


def test_unknown_preset_and_the_default_workdir():
    with pytest.raises(UserError, match="unknown config 'nope'"):
        get_config("nope")
    assert str(default_workdir(get_config("quick"))) == "runs/quick"
