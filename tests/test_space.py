"""Search-space files: the shipped ones load; bad ones name the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipelines.space import PAPER_DEFAULTS, load_space
from u2rle.config import ConfigError

SPACES = Path(__file__).resolve().parent.parent / "search_spaces"


@pytest.mark.parametrize("name", sorted(p.stem for p in SPACES.glob("*.yaml")))
def test_shipped_spaces_load(name):
    space = load_space(SPACES / f"{name}.yaml")
    cfg = space.trial_config()
    init, ref = cfg.stage_config("initial"), cfg.stage_config("refine")
    assert init.stage == "initial" and ref.stage == "refine"
    assert init.width == ref.width


def test_lite0_recipe_warm_starts_a_far_rich_refinement_stage():
    cfg = load_space(SPACES / "real_pretrain_lite0.yaml").trial_config()
    init, ref = cfg.stage_config("initial"), cfg.stage_config("refine")
    assert cfg.refine_init == "initial"
    assert (init.model.backbone, init.model.pretrained) == ("efficientnet-lite0", "imagenet")
    assert ref.loss.floor_weight == "metric" and "far_frac=0.4" in ref.data and "far_frac" not in init.data


def test_paper_space_centre_is_the_paper():
    space = load_space(SPACES / "paper.yaml")
    (point,) = space.starting_points()
    cfg = space.trial_config(point)
    init, ref = cfg.stage_config("initial"), cfg.stage_config("refine")
    assert (init.width, init.model.backbone, init.model.compression) == (1024, "resnet50", "cphc")
    assert init.loss.lam == ref.loss.lam == 10.0 and ref.loss.nu == 5.0
    assert ref.augment.build("refine").stretch_max == 2.5 and ref.augment.build("refine").stretch == "outward"
    assert init.augment.build("initial").stretch == "both"
    assert (cfg.merge.u_threshold, cfg.merge.distance_threshold) == (0.2, 5.0)
    assert init.optim.batch_size == 40 and init.optim.epochs == 60
    assert all(point[k] == PAPER_DEFAULTS[k] for k in point)


def test_ablation_variants_resolve():
    space = load_space(SPACES / "ablation.yaml")
    variants = space.ablation["variants"]
    hcm = space.trial_config({}, [f"{k}={v}" for k, v in variants["hcm"].items()])
    assert hcm.stage_config("initial").model.compression == "hcm"
    assert hcm.stage_config("refine").model.compression == "hcm"
    l1 = space.trial_config({}, ["initial.loss.floor_loss=l1"])
    base = space.trial_config()
    # l1 changes only the initial stage: the refinement stage is shared (and cached)
    assert l1.stage_config("refine") == base.stage_config("refine")
    assert l1.stage_config("initial") != base.stage_config("initial")


def test_overrides_and_sampled_params_apply():
    space = load_space(SPACES / "debug.yaml")
    cfg = space.trial_config({"refine.loss.nu": 3.5, "merge.u_threshold": 0.1}, ["shared.optim.lr=0.002"])
    assert cfg.stage_config("refine").loss.nu == 3.5 and cfg.stage_config("initial").loss.nu == 5.0
    assert cfg.merge.u_threshold == 0.1
    assert cfg.stage_config("initial").optim.lr == 0.002


def _write(tmp_path, text):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, match",
    [
        ("trial: {}\nspaces: {}\n", r"bad\.yaml: unknown top-level key 'spaces'"),
        ("space:\n  refine.loss.nuu: {uniform: [1, 2]}\n", r"bad\.yaml: space\.refine\.loss\.nuu:.*unknown key 'nuu'"),
        ("space:\n  refine.loss.nu: {normal: [1, 2]}\n", r"bad\.yaml: space\.refine\.loss\.nu: unknown distribution"),
        ("space:\n  refine.loss.nu: {uniform: [2, 1]}\n", r"low must be below high"),
        ("space:\n  refine.loss.nu: {loguniform: [0, 1]}\n", r"loguniform needs low > 0"),
        ("space:\n  shared.width: {choice: [wide]}\n", r"space\.shared\.width:.*expected an integer"),
        ("search: {searcher: bayes}\n", r"bad\.yaml: search: searcher must be"),
        ("search: {num_sample: 3}\n", r"bad\.yaml: search: unknown key 'num_sample'"),
        ("trial: {shared: {optim: {lrr: 1}}}\n", r"bad\.yaml: initial.optim: unknown key 'lrr'"),
        ("trial: {merge: {objective: speed}}\n",
         r"merge\.objective: unknown objective .speed.; choose one of depth_err_mean, far_depth_err, "
         r"far_depth_err_safe, iou2d"),
        ("trial: {bogus: 1}\n", r"unknown key 'bogus'"),
        ("space: [1, 2\n", r"bad\.yaml: invalid YAML"),
        ("ablation: {variants: {x: {shared.model.compression: zip}}}\n", r"ablation\.variants\.x:.*compression"),
        ("ablation: {seeds: [a], variants: {x: {}}}\n", r"ablation\.seeds: expected a list of integers"),
    ],
)
def test_bad_space_names_file_and_key(tmp_path, text, match):
    with pytest.raises(ConfigError, match=match):
        load_space(_write(tmp_path, text))


def test_points_to_evaluate_must_name_sampled_keys(tmp_path):
    text = ("space:\n  refine.loss.nu: {uniform: [1, 9]}\n"
            "search: {points_to_evaluate: [{refine.loss.lam: 3}]}\n")
    with pytest.raises(ConfigError, match="not a sampled key"):
        load_space(_write(tmp_path, text))
