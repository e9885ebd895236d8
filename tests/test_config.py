"""Typed YAML configs: unknown keys, wrong types, dotted overrides, round trip."""

from __future__ import annotations

import pytest

from u2rle.config import ConfigError, apply_overrides, from_dict, load_config, save_config, to_dict
from u2rle.train import TrainConfig


def test_defaults_are_the_papers():
    cfg = TrainConfig()
    assert (cfg.loss.lam, cfg.loss.nu) == (10.0, 5.0)
    assert cfg.optim.betas == (0.9, 0.999) and cfg.optim.batch_size == 40 and cfg.optim.epochs == 60
    assert cfg.width == 1024 and cfg.model.backbone == "resnet50" and cfg.model.compression == "cphc"


def test_yaml_and_overrides(tmp_path):
    p = tmp_path / "t.yaml"
    p.write_text("stage: refine\noptim: {lr: 0.001, epochs: 3}\nmodel: {backbone: resnet18}\n")
    cfg = load_config(TrainConfig, p, ["optim.lr=1e-4", "loss.nu=2", "augment.stretch_max=3"])
    assert cfg.stage == "refine" and cfg.model.stage == "refine"
    assert cfg.optim.lr == 1e-4 and cfg.optim.epochs == 3 and cfg.loss.nu == 2.0
    assert cfg.augment.build("refine").stretch_max == 3.0
    assert cfg.augment.build("refine").stretch == "outward"
    save_config(cfg, tmp_path / "out.yaml")
    assert load_config(TrainConfig, tmp_path / "out.yaml") == cfg


@pytest.mark.parametrize(
    "text, match",
    [
        ("optim: {lrr: 0.1}\n", r"t\.yaml: optim: unknown key 'lrr'"),
        ("width: wide\n", r"t\.yaml: width: expected an integer"),
        ("optim: {betas: [0.9]}\n", r"betas: expected 2 items"),
        ("stage: middle\n", r"stage must be 'initial' or 'refine'"),
        ("precision: fp8\n", r"precision"),
        ("- a list\n", r"top level must be a mapping"),
        ("optim: {lr: [\n", r"invalid YAML"),
    ],
)
def test_bad_config_names_file_and_key(tmp_path, text, match):
    p = tmp_path / "t.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(TrainConfig, p)


def test_bool_is_not_an_int_and_ints_become_floats():
    with pytest.raises(ConfigError, match="expected an integer"):
        from_dict(TrainConfig, {"width": True})
    assert from_dict(TrainConfig, {"optim": {"lr": 1}}).optim.lr == 1.0


def test_override_parsing():
    d = apply_overrides({"a": {"b": 1}}, ["a.b=2", "a.c=[1, 2]", "x.y=hello", "z=1e-4", "n=null"])
    assert d == {"a": {"b": 2, "c": [1, 2]}, "x": {"y": "hello"}, "z": 1e-4, "n": None}
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides({}, ["novalue"])
    with pytest.raises(ConfigError, match="not a section"):
        apply_overrides({"a": 1}, ["a.b=2"])


def test_identity_ignores_where_it_runs():
    a, b = TrainConfig(), TrainConfig(device="cpu", workers=7)
    assert a.identity() == b.identity()
    assert to_dict(a) != to_dict(b)
