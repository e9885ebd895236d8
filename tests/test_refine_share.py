"""benchmarks/refine_share.py: the share of columns and panoramas a merge policy hands to
the refinement stage, from the initial stage's own outputs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import torch

from u2rle.inference import forward_images
from u2rle.merge import MergePolicy
from u2rle.train import model_from_checkpoint

from .conftest import load_benchmark, untrained_checkpoints


def test_shares_are_the_policys_own_masks_counted(tmp_path):
    rs = load_benchmark("refine_share")
    ck = untrained_checkpoints(tmp_path, width=256)["initial"]
    panos = tmp_path / "panos"
    panos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(panos / f"p{i}.png"), rng.integers(0, 255, (128, 256, 3), dtype=np.uint8))
    model, _ = model_from_checkpoint(ck, torch.device("cpu"))
    model.eval()
    paths = sorted(panos.iterdir())
    # every column, none, and a distance gate set at the median predicted distance
    assert rs.shares(model, 256, MergePolicy(mode="refine"), paths, 1.6)["columns"] == 1.0
    none = rs.shares(model, 256, MergePolicy(mode="initial"), paths, 1.6)
    assert none["columns"] == 0.0 and none["panoramas"] == 0.0
    from u2rle import geometry

    outs = [forward_images(model, torch.from_numpy(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
                                                   .transpose(2, 0, 1).copy())[None], "cpu", "fp32", False)
            for p in paths]
    depth = np.stack([geometry.floor_lat_to_depth(o["floor"][0], 1.6) for o in outs])
    gate = float(np.median(depth))
    got = rs.shares(model, 256, MergePolicy(distance_threshold=gate, mode="distance"), paths, 1.6)
    assert got["columns"] == float((depth > gate).mean())  # brute force: the same columns
    assert got["panoramas"] == float((depth > gate).any(axis=1).mean()) and got["n_panoramas"] == 3
    # the command writes both records with the policy it used
    out = tmp_path / "rec.json"
    policy = tmp_path / "policy.json"
    policy.write_text(json.dumps(MergePolicy(mode="refine").to_dict()))
    assert rs.main(["--initial", str(ck), "--panos", str(panos), "--policy", str(policy), "--out", str(out)]) == 0
    recs = {r["name"]: r for r in json.loads(out.read_text())}
    assert recs["refine_share/columns"]["value"] == 1.0 == recs["refine_share/panoramas"]["value"]
    assert recs["refine_share/columns"]["config"]["policy"]["mode"] == "refine"
