"""Inference on panoramas (real ZInD images) and the cached evaluation."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from u2rle import geometry as g
from u2rle.cli import main
from u2rle.evaluate import evaluate_checkpoints

from .conftest import untrained_checkpoints


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Untrained initial and refinement checkpoints (architecture and plumbing only)."""
    return untrained_checkpoints(tmp_path_factory.mktemp("ckpt"), width=256)


def test_predict_real_panorama_end_to_end(checkpoints, zind_root, tmp_path):
    image = next((zind_root / "000" / "panos").glob("*.jpg"))
    out = tmp_path / "pred"
    rc = main(["predict", str(image), "--initial", str(checkpoints["initial"]), "--refine",
               str(checkpoints["refine"]), "--out", str(out), "--camera-height", "1.5", "--always-refine"])
    assert rc == 0
    data = json.loads((out / f"{image.stem}.json").read_text())
    w = data["width"]
    assert w == 256
    for key in ("floor_lat", "ceil_lat", "depth_m", "sigma", "uncertainty_m", "merged"):
        assert len(data[key]) == w, key
    floor = np.array(data["floor_lat"], float)
    assert np.all(floor < 0) and np.all(np.array(data["ceil_lat"], float) > 0)
    assert np.all(np.array(data["sigma"], float) > 0)
    poly = np.array(data["polygon_m"])
    assert poly.shape == (w, 2)
    # the polygon is the floor boundary projected with the given camera height
    np.testing.assert_allclose(np.linalg.norm(poly, axis=1), np.minimum(g.floor_lat_to_depth(floor, 1.5), 50),
                               rtol=1e-3, atol=1e-3)
    assert data["area_m2"] == pytest.approx(abs(g.polygon_area(poly)), rel=1e-3)
    assert data["camera_height_m"] == 1.5 and data["policy"]["u_threshold"] == 0.2
    assert data["stages"] == ["initial", "refine"]
    assert isinstance(data["merged"][0], bool)
    overlay = cv2.imread(str(out / f"{image.stem}_overlay.png"))
    assert overlay.shape == cv2.imread(str(image)).shape  # drawn on the input image, at its resolution
    assert cv2.imread(str(out / f"{image.stem}_topdown.png")) is not None


def test_skipping_the_refinement_forward_changes_nothing(checkpoints, zind_root):
    from u2rle.data.sample import read_panorama
    from u2rle.merge import MergePolicy
    from u2rle.predict import Predictor

    image = read_panorama(next((zind_root / "000" / "panos").glob("*.jpg")))
    for policy in (MergePolicy(), MergePolicy(u_threshold=0.0, distance_threshold=0.5)):
        lazy = Predictor(checkpoints["initial"], checkpoints["refine"], policy).predict_image(image)
        full = Predictor(checkpoints["initial"], checkpoints["refine"], policy,
                         always_refine=True).predict_image(image)
        np.testing.assert_array_equal(lazy.floor_lat, full.floor_lat)
        np.testing.assert_array_equal(lazy.merged, full.merged)
        assert lazy.area_m2 == full.area_m2
    # the paper's policy merges nothing for an untrained model (walls ~2.7 m away): skipped
    assert "skipped" in Predictor(checkpoints["initial"], checkpoints["refine"]).predict_image(image).stages[1]
    assert full.merged.any() and full.stages == ["initial", "refine"]


def test_predict_bad_inputs_are_reported_and_others_processed(checkpoints, tmp_path, capsys):
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), np.full((64, 128, 3), 120, np.uint8))
    square = tmp_path / "square.png"
    cv2.imwrite(str(square), np.zeros((64, 64, 3), np.uint8))
    junk = tmp_path / "junk.jpg"
    junk.write_bytes(b"\x00\x01 not an image")
    gray16 = tmp_path / "gray16.png"
    cv2.imwrite(str(gray16), (np.arange(128 * 64).reshape(64, 128) * 7 % 65535).astype(np.uint16))
    rc = main(["predict", str(good), str(square), str(junk), str(gray16), "--initial",
               str(checkpoints["initial"]), "--out", str(tmp_path / "o")])
    assert rc == 1
    err = capsys.readouterr().err
    assert "square.png: not an equirectangular panorama: 64x64 is not 2:1" in err
    assert "junk.jpg: not a readable image" in err
    assert (tmp_path / "o" / "good.json").is_file() and (tmp_path / "o" / "gray16.json").is_file()
    single = json.loads((tmp_path / "o" / "good.json").read_text())
    assert single["stages"] == ["initial"] and not any(single["merged"])


def test_predict_with_ground_truth_label(checkpoints, tmp_path):
    from u2rle.data import open_dataset
    from u2rle.data.horizonnet import write_horizonnet

    ds = open_dataset("synthetic", n=1, seed=4)
    write_horizonnet(ds, tmp_path / "hn", 256)
    img = next((tmp_path / "hn" / "img").iterdir())
    rc = main(["predict", str(img), "--initial", str(checkpoints["initial"]), "--out", str(tmp_path / "o"),
               "--gt", str(tmp_path / "hn" / "label_cor")])
    assert rc == 0 and (tmp_path / "o" / f"{img.stem}_topdown.png").is_file()


def test_evaluate_caches_predictions(checkpoints, tmp_path, monkeypatch):
    out = tmp_path / "eval"
    res = evaluate_checkpoints(checkpoints["initial"], "synthetic:n=6,seed=5,val_size=3,test_size=3", "test",
                               refine=checkpoints["refine"], out_dir=out, search="depth_err_mean")
    assert set(res.rows) == {"initial", "refine", "merged"}
    assert (out / "metrics.json").is_file() and (out / "depth_error.png").is_file()
    table = (out / "table.md").read_text()
    assert "| 1 | 2 | 3 |" in table and "2D IoU" in table
    assert (out / "policy_search.json").is_file() and (out / "policy_heatmap.png").is_file()
    # a second evaluation with another policy must not run a forward pass
    import u2rle.inference as inf

    def no_forward(*a, **k):
        raise AssertionError("forward pass despite the cache")

    monkeypatch.setattr(inf, "run_stage", no_forward)
    from u2rle.merge import MergePolicy

    again = evaluate_checkpoints(checkpoints["initial"], "synthetic:n=6,seed=5,val_size=3,test_size=3", "test",
                                 refine=checkpoints["refine"], out_dir=out,
                                 policy=MergePolicy(u_threshold=0.0, distance_threshold=0.0))
    assert again.rows["merged"]["merged_frac"] == pytest.approx(1.0)
    np.testing.assert_allclose(again.rows["merged"]["depth_err_mean"], again.rows["refine"]["depth_err_mean"])


def test_batched_folder_fp32_json_equals_single_image_json(checkpoints, zind_root, tmp_path):
    """A folder in batches of 2 (background decoding, refinement on a subset of a batch)
    writes byte for byte the JSON of one-image runs."""
    from u2rle.data.sample import read_panorama
    from u2rle.merge import MergePolicy
    from u2rle.predict import Predictor, predict_files

    panos = sorted((zind_root / "000" / "panos").glob("*.jpg"))[:5]  # 5: the last batch is partial
    folder = tmp_path / "panos"
    folder.mkdir()
    for p in panos:
        (folder / p.name).symlink_to(p)
    # a distance-only policy whose threshold sits between the panoramas' farthest walls:
    # some panoramas merge columns, others skip the refinement forward pass
    initial_only = Predictor(checkpoints["initial"], precision="fp32")
    farthest = [float(initial_only.predict_image(read_panorama(p)).depth_m.max()) for p in panos]
    threshold = float(np.median(farthest))
    policy = tmp_path / "policy.json"
    policy.write_text(json.dumps({"u_threshold": 0.0, "distance_threshold": threshold, "mode": "distance"}))
    common = ["--initial", str(checkpoints["initial"]), "--refine", str(checkpoints["refine"]), "--policy",
              str(policy), "--precision", "fp32", "--no-overlays"]
    assert main(["predict", str(folder), "--out", str(tmp_path / "batched"), "--batch-size", "2",
                 "--workers", "2", *common]) == 0
    one = Predictor(checkpoints["initial"], checkpoints["refine"], MergePolicy(0.0, threshold, "distance"),
                    precision="fp32")
    for p in panos:  # one image per call, as before batching
        assert predict_files(one, [p], tmp_path / "single", batch_size=1, workers=0, overlays=False) == {str(p): "ok"}
    stages = []
    for p in panos:
        batched = (tmp_path / "batched" / f"{p.stem}.json").read_text()
        single = (tmp_path / "single" / f"{p.stem}.json").read_text()
        assert batched.replace(str(folder / p.name), str(p)) == single, p.name
        stages.append(json.loads(single)["stages"][1])
        assert not (tmp_path / "batched" / f"{p.stem}_overlay.png").exists()
    assert "refine" in stages and any("skipped" in s for s in stages), stages


def test_collect_images_reads_folders_sorted_and_keeps_missing_files(tmp_path):
    from u2rle.predict import collect_images

    (tmp_path / "b.PNG").write_bytes(b"x")
    (tmp_path / "a.jpg").write_bytes(b"x")
    (tmp_path / "notes.txt").write_text("x")
    (tmp_path / "sub").mkdir()
    missing = tmp_path / "missing.jpg"
    assert collect_images([tmp_path, missing]) == [tmp_path / "a.jpg", tmp_path / "b.PNG", missing]


def test_auto_precision_follows_the_hardware(monkeypatch):
    from u2rle import runtime

    cpu = torch.device("cpu")
    monkeypatch.setattr(runtime, "cpu_flags", lambda: {"avx2", "avx512f"})
    assert runtime.bf16_support(cpu) is None and runtime.resolve_precision("auto", cpu) == "fp32"
    monkeypatch.setattr(runtime, "cpu_flags", lambda: {"avx2", "amx_bf16", "amx_tile"})
    assert "amx_bf16" in runtime.bf16_support(cpu) and runtime.resolve_precision("auto", cpu) == "bf16"
    assert runtime.resolve_precision("fp32", cpu) == "fp32"
    with pytest.raises(ValueError, match="precision"):
        runtime.resolve_precision("int8", cpu)


def test_bf16_predictor_fuses_and_stays_near_fp32(checkpoints, zind_root):
    """bf16 on the CPU: BN folded, ReLU/add fused into the convolutions; the boundaries stay
    within bf16 rounding of the fp32 model's on a real panorama."""
    from u2rle.data.sample import read_panorama
    from u2rle.model.fuse import FusedConv2d, pointwise_fusion_available
    from u2rle.predict import Predictor

    image = read_panorama(next((zind_root / "000" / "panos").glob("*.jpg")))
    ref = Predictor(checkpoints["initial"], checkpoints["refine"], precision="fp32", always_refine=True)
    fast = Predictor(checkpoints["initial"], checkpoints["refine"], precision="bf16", channels_last=True,
                     always_refine=True)
    n_fused = sum(isinstance(m, FusedConv2d) for m in fast.initial.modules())
    assert n_fused == (24 if pointwise_fusion_available(dtype=torch.bfloat16) else 0)  # ResNet-18: 20, CPHC: 4
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.initial.modules())
    a, b = ref.predict_image(image), fast.predict_image(image)
    for key in ("floor_lat", "ceil_lat"):
        err = np.abs(getattr(a, key) - getattr(b, key))
        assert err.max() < 5e-3, (key, err.max())  # ~0.3 degree (bf16: 8 bits of mantissa; ~1e-3 here)
    assert np.isfinite(b.depth_m).all()
