"""Cross-stage warm start (``init_scope: shared``): what is loaded, what is left fresh, its identity."""

from __future__ import annotations

import dataclasses
import logging

import pytest
import torch

from pipelines.stage_cache import stage_key
from u2rle.model import build_model
from u2rle.train import _init_from, save_checkpoint

from .conftest import tiny_train_config


def _saved(tmp_path, stage: str, seed: int):
    cfg = tiny_train_config(stage=stage, width=128)
    torch.manual_seed(seed)
    model = build_model(cfg.model)
    with torch.no_grad():  # make every tensor distinguishable from a fresh initialisation
        for p in model.parameters():
            p.add_(torch.randn_like(p))
    path = save_checkpoint(tmp_path / f"{stage}.pt", model, cfg)
    return cfg, model, path


def test_initial_into_refine_loads_shared_parts_and_head_rows(tmp_path, caplog):
    init_cfg, init_model, path = _saved(tmp_path, "initial", 0)
    ref_cfg = dataclasses.replace(tiny_train_config(stage="refine", width=128), init_checkpoint=str(path),
                                  init_scope="shared")
    torch.manual_seed(1)
    ref = build_model(ref_cfg.model)
    with caplog.at_level(logging.INFO, logger="u2rle.train"):
        info = _init_from(ref, ref_cfg)
    theirs, mine = init_model.state_dict(), ref.state_dict()
    for name in mine:
        if name.startswith(("encoder.", "compression.", "rnn.")):
            assert torch.equal(mine[name], theirs[name]), name
    sc = ref_cfg.model.step_cols
    # refine outputs (floor, ceil, depth, corner) are the initial stage's first four; sigma is dropped
    assert init_model.outputs[:4] == ref.outputs
    assert torch.equal(mine["heads.weight"], theirs["heads.weight"][: 4 * sc])
    assert torch.equal(mine["heads.bias"], theirs["heads.bias"][: 4 * sc])
    assert "heads.weight" in info["loaded"] and info["skipped"] == []
    assert "initialised" in caplog.text and "stage initial" in caplog.text
    # the network gives the initial stage's floor boundary exactly
    x = torch.rand(1, 3, 64, 128)
    init_model.eval(), ref.eval()
    with torch.no_grad():
        assert torch.allclose(ref(x)["floor"], init_model(x)["floor"])


def test_refine_into_initial_leaves_sigma_fresh(tmp_path):
    _, ref_model, path = _saved(tmp_path, "refine", 2)
    cfg = dataclasses.replace(tiny_train_config(stage="initial", width=128), init_checkpoint=str(path),
                              init_scope="shared")
    torch.manual_seed(3)
    model = build_model(cfg.model)
    fresh = model.state_dict()["heads.weight"].clone()
    info = _init_from(model, cfg)
    sc = cfg.model.step_cols
    w = model.state_dict()["heads.weight"]
    assert torch.equal(w[: 4 * sc], ref_model.state_dict()["heads.weight"])
    assert torch.equal(w[4 * sc:], fresh[4 * sc:])  # the sigma rows keep their initialisation
    assert any("sigma" in s for s in info["skipped"])


def test_scope_all_still_refuses_the_other_stage_and_shared_refuses_nothing_in_common(tmp_path):
    _, _, path = _saved(tmp_path, "initial", 0)
    cfg = dataclasses.replace(tiny_train_config(stage="refine", width=128), init_checkpoint=str(path))
    with pytest.raises(ValueError, match="architecture differs"):
        _init_from(build_model(cfg.model), cfg)
    # a different backbone: encoder shapes differ, the rest is loaded by name and shape
    other = dataclasses.replace(cfg, init_scope="shared", model=dataclasses.replace(cfg.model, backbone="resnet34"))
    info = _init_from(build_model(other.model), other)
    assert any(s.startswith("encoder.") for s in info["skipped"]) or any("not in checkpoint" in s
                                                                          for s in info["skipped"])
    assert any(n.startswith("rnn.") for n in info["loaded"])
    with pytest.raises(ValueError, match="init_scope"):
        dataclasses.replace(cfg, init_scope="encoder")


def test_init_scope_is_part_of_the_stage_identity(tmp_path):
    _, _, path = _saved(tmp_path, "initial", 0)
    base = dataclasses.replace(tiny_train_config(stage="refine", width=128), init_checkpoint=str(path))
    shared = dataclasses.replace(base, init_scope="shared")
    assert stage_key(base)[0] != stage_key(shared)[0]
    assert stage_key(shared)[1]["train"]["init_scope"] == "shared"
    assert "init_checkpoint_sha256" in stage_key(shared)[1]
