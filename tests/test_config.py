"""The config tree: every stage's options in one frozen tree, checked at construction, and
round-tripped through the JSON written beside every artefact."""

import dataclasses
import json
import re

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


def test_a_field_under_its_old_name_is_read_as_the_new_one():
    """model.lti_first_weight (stored configs and recorded commands before the LSTM had a
    first-sample weight) is model.first_weight, in a stored dict and in --set alike."""
    from rdjax.overrides import apply_overrides

    d = to_dict(get_config("tiny"))
    d["model"]["lti_first_weight"] = d["model"].pop("first_weight") * 0.5
    assert from_dict(d).model.first_weight == 0.5
    cfg = apply_overrides(get_config("tiny"), {"model.lti_first_weight": "0.25"})
    assert cfg.model.first_weight == 0.25


@pytest.mark.parametrize("cls, field, bad, match", [
    (DataConfig, "n_lam", 0, "data.n_lam"),
    (DataConfig, "nu_max", 3.0, "nu_min=4.0 exceeds"),
    (DataConfig, "split", (0.5, 0.2, 0.2), "sum to 1"),
    (DataConfig, "ic_norm_min", -1.0, "ic_norm_min"),
    (ModelConfig, "lstm_hidden", 0, "model.lstm_hidden"),
    (ModelConfig, "first_weight", 1.5, "model.first_weight"),
    (TrainConfig, "lr", float("nan"), "train.lr"),
    (TrainConfig, "lead", 2.0, "train.lead"),
    (TrainConfig, "scale_max", 0.5, "train.scale_max"),
    (TrainConfig, "stride", 0, "train.stride"),
    (FinetuneConfig, "w_sup", -1.0, "finetune.w_sup"),
    (FinetuneConfig, "imit", "l1", "imit must be one of"),
    (FinetuneConfig, "select", "mean", "finetune.select must be one of"),
    (FinetuneConfig, "lr_end_frac", 1.5, "finetune.lr_end_frac"),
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


def test_overrides_are_typed_by_the_field_and_checked_by_the_section():
    from rdjax.config import get_config
    from rdjax.overrides import apply_overrides, parse_set

    cfg = apply_overrides(get_config("quick"), parse_set([
        "train.epochs=7", "train.lr=3e-4", "train.hold_mean=false", "eval.nus=4,6.5",
        "data.split=0.7,0.2,0.1", "finetune.T=0.5", "finetune.nu_range=4,6", "seed=3",
        "name=mine"]))
    assert (cfg.train.epochs, cfg.train.lr, cfg.train.hold_mean) == (7, 3e-4, False)
    assert cfg.eval.nus == (4.0, 6.5) and cfg.data.split == (0.7, 0.2, 0.1)
    assert cfg.finetune.T == 0.5 and cfg.finetune.nu_range == (4.0, 6.0)
    assert (cfg.seed, cfg.name) == (3, "mine")
    assert apply_overrides(cfg, {"finetune.T": "none"}).finetune.T is None
    assert cfg.model == get_config("quick").model  # nothing else moved
    for item, msg in [("train.epochs=1.5", "train.epochs must be an integer, got '1.5'"),
                      ("train.lr=-1", "train.lr must be a positive number"),
                      ("data.split=0.5,0.5", "data.split must be a list of 3 values"),
                      ("model.widht=3", "did you mean model.width?"),
                      ("modle.width=3", "unknown section 'modle'"),
                      ("train.hold_mean=maybe", "train.hold_mean must be true or false"),
                      ("train.lr", "--set expects SECTION.FIELD=VALUE")]:
        with pytest.raises(UserError, match=re.escape(msg)):
            apply_overrides(get_config("quick"), parse_set([item]))


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_config_file_names_its_base_and_changes(tmp_path, suffix):
    from rdjax.config import get_config
    from rdjax.overrides import load_config

    body = {"base": "paper-05ms", "name": "mine", "data": {"nu_min": 3.0, "n_lam": 50},
            "train": {"lr": 3e-4}, "seed": 2}
    path = tmp_path / f"c{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps(body))
    else:
        path.write_text('base = "paper-05ms"\nname = "mine"\nseed = 2\n[data]\nnu_min = 3.0\n'
                        'n_lam = 50\n[train]\nlr = 3e-4\n')
    cfg = load_config(str(path))
    base = get_config("paper-05ms")
    assert (cfg.name, cfg.seed, cfg.data.nu_min, cfg.data.n_lam, cfg.train.lr) == \
        ("mine", 2, 3.0, 50, 3e-4)
    assert cfg.data.dt_sample == base.data.dt_sample and cfg.model == base.model
    bad = tmp_path / f"b{suffix}"
    bad.write_text("[data\n" if suffix == ".toml" else "{")
    with pytest.raises(UserError, match=f"config file {bad} is not valid"):
        load_config(str(bad))
    bad.write_text('[dta]\nnu_min = 1\n' if suffix == ".toml" else '{"dta": {"nu_min": 1}}')
    with pytest.raises(UserError, match="unknown section 'dta'"):
        load_config(str(bad))
    with pytest.raises(UserError, match="does not exist"):
        load_config(str(tmp_path / f"none{suffix}"))
