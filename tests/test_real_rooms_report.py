"""benchmarks/real_rooms.py's pieces that do not train: test-time averaging and the report."""

from __future__ import annotations

import pytest
import torch

from .conftest import load_benchmark


@pytest.fixture(scope="module")
def rr():
    return load_benchmark("real_rooms")


class _PerColumn(torch.nn.Module):
    """Each output column a function of its own image column only (as a per-column layout
    should be, up to the receptive field): averaging over mirrored and turned copies must
    give back exactly the plain outputs."""

    def forward(self, x):
        col = x.mean(dim=(1, 2))  # (B, W)
        return {"floor": -0.5 - col ** 2, "sigma": 0.1 + col}


class _Skewed(torch.nn.Module):
    """Depends on where a column is: the averaged output differs from the plain one."""

    def forward(self, x):
        w = x.shape[-1]
        return {"floor": x.mean(dim=(1, 2)) + torch.arange(w, dtype=x.dtype)}


def test_averaging_undoes_each_transform_exactly(rr):
    x = torch.rand(2, 3, 8, 16)
    plain = _PerColumn()(x)
    for modes in (("i",), ("i", "f"), ("i", "r"), ("i", "f", "r", "fr")):
        got = rr._Averaged(_PerColumn(), modes)(x)
        for k, v in plain.items():
            torch.testing.assert_close(got[k], v)
    skew = rr._Averaged(_Skewed(), ("i", "f"))(x)["floor"]
    # mirrored copy: column j sees position W-1-j; the mean of j and W-1-j is (W-1)/2
    torch.testing.assert_close(skew, x.mean(dim=(1, 2)) + 7.5)


def test_report_prints_the_hires_and_inference_rows(rr):
    point = {"arm": "real", "epoch": 5, "samples_seen": 5000, "iou2d": 0.5, "iou2d_initial": 0.5,
             "iou2d_refine": 0.524, "depth_err_1_4m": 0.4}
    anneal = {**point, "arm": "anneal", "epoch": 3, "from_real_epoch": 12, "samples_seen": 15000,
              "iou2d_refine": 0.594}
    results = {
        "protocol": {"test_rooms": ["r06"], "test_panos": 12, "train_rooms": ["r01"], "train_panos": 6,
                     "width": 512, "n": 500, "policy": {}},
        "points": [point, anneal],
        "hires": {"width": 1024, "epochs": 5, "samples_seen": 2500, "train_s": 2700.0, "iou2d": 0.613,
                  "depth_err_1_4m": 0.31, "anneal_refine": {"depth_err_1_4m": 0.37}},
        "inference_study": {"arm": "anneal", "tta": {"i+f": {"iou2d_merged": 0.594, "iou2d_initial": 0.541,
                                                             "iou2d_refine": 0.59}},
                            "polygon": {"merged: floor plan": 0.585}},
    }
    md = rr._markdown(results)
    assert "| 512x1024, cosine | 2500 | 61.3 | 0.310 |" in md
    assert "| 256x512 (real arm, constant rate), same rooms seen | 2500 | 52.4 | - |" in md
    assert "(the anneal arm) | 7500 | 59.4 | 0.370 |" in md
    assert "| mirror | 59.4 | 54.1 | 59.0 |" in md
    assert "| merged: floor plan | 58.5 |" in md


def test_compare_table_and_plot_of_two_encoders(rr, tmp_path):
    def point(arm, epoch, seen, i, r, m, **extra):
        return {"arm": arm, "epoch": epoch, "samples_seen": seen, "iou2d": m, "iou2d_initial": i,
                "iou2d_refine": r, "depth_err_1_4m": 0.5, **extra}

    def run(backbone, pretrained, points, **protocol):
        return {"protocol": {"backbone": backbone, "pretrained": pretrained, "seed": 1, **protocol},
                "points": [point("real", e, 600 * e, i, r, m) for e, (i, r, m) in enumerate(points, 1)]
                + [point("ft", 1, 9999, 0.9, 0.9, 0.9)]}

    lite = run("efficientnet-lite0", "imagenet", [(0.48, 0.45, 0.49), (0.60, 0.61, 0.62)], n=300, precision="bf16")
    # an anneal arm continues the real arm on its own rooms (kept); the mix arm's data holds real panoramas (not)
    lite["points"] += [point("mix", 1, 1900, 0.8, 0.8, 0.8, from_arm="real", from_real_epoch=2,
                             data="synthetic:n=300 + 17*zind:x"),
                       point("anneal", 1, 1800, 0.63, 0.655, 0.64, from_arm="real", from_real_epoch=2,
                             data="synthetic:n=300")]
    dirs = []
    for name, res in (("a", lite), ("b", run("resnet18", None, [(0.39, 0.41, 0.39)]))):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.json").write_text(__import__("json").dumps(res))
        dirs.append(str(tmp_path / name))
    assert rr.main(["--compare", *dirs, "--out", str(tmp_path / "cmp")]) == 0
    md = (tmp_path / "cmp" / "compare.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("| efficientnet") or ln.startswith("| ResNet")]
    # the real arm's epochs, then the anneal arm (neither the fine-tune nor the mix arm is synthetic
    # pre-training); differences by hand
    lite_label = "efficientnet-lite0 from imagenet weights, seed 1, 300 rooms an epoch, trained in bf16"
    assert rows == [
        f"| {lite_label} | real, constant rate | 1 | 600 | 48.0 | 45.0 | 49.0 | -3.0 | +1.0 | 0.500 |",
        f"| {lite_label} | real, constant rate | 2 | 1200 | 60.0 | 61.0 | 62.0 | +1.0 | +2.0 | 0.500 |",
        f"| {lite_label} | anneal, cosine to 0 from real epoch 2 | 1 | 1800 | 63.0 | 65.5 | 64.0 | +2.5 | +1.0 "
        "| 0.500 |",
        "| ResNet-18 from random init, seed 1 | real, constant rate | 1 | 600 | 39.0 | 41.0 | 39.0 | +2.0 | +0.0 "
        "| 0.500 |",
    ]
    assert (tmp_path / "cmp" / "compare_iou_vs_samples.png").stat().st_size > 10_000


def _fold(iou: float) -> dict[str, float]:
    return {"iou2d": iou, "depth_err_1_4m": 0.5, "n_panos": 1}


def test_ftcv_choice_is_the_best_mean_over_rooms_and_keeps_pretraining_unless_beaten(rr):
    rooms = ["h/f/room_a", "h/f/room_b"]
    # recipe "x" wins room a by a lot at epoch 2 but loses room b; "y" is best on the mean
    folds = {
        "h/f/room_a": {"pretrained": {"0": _fold(0.50)}, "x": {"1": _fold(0.55), "2": _fold(0.70)},
                       "y": {"1": _fold(0.56), "2": _fold(0.52)}},
        "h/f/room_b": {"pretrained": {"0": _fold(0.60)}, "x": {"1": _fold(0.58), "2": _fold(0.40)},
                       "y": {"1": _fold(0.66), "2": _fold(0.62)}},
    }
    cv, best = rr._ftcv_choice(folds, rooms, ["x", "y"], 2)
    assert cv == pytest.approx({"pretrained@0": 0.55, "x@1": 0.565, "x@2": 0.55, "y@1": 0.61, "y@2": 0.57})
    assert best == ("y", 1)
    # a fine-tune that only ties keeping the pre-trained models is not taken (fewer epochs win)
    for room, v in (("h/f/room_a", 0.50), ("h/f/room_b", 0.60)):
        folds[room]["y"]["1"] = _fold(v)
        folds[room]["y"]["2"] = _fold(v - 0.1)
        folds[room]["x"]["1"] = _fold(v - 0.01)
    folds["h/f/room_a"]["x"]["2"] = _fold(0.55)  # x@2: mean 0.475
    cv, best = rr._ftcv_choice(folds, rooms, ["x", "y"], 2)
    assert best == ("pretrained", 0) and cv["y@1"] == pytest.approx(cv["pretrained@0"])


def test_ftcv_markdown_marks_the_choice_and_prints_every_candidate(rr):
    rooms = ["h/f/room_a", "h/f/room_b"]
    held = {"iou2d": 0.5, "iou2d_initial": 0.49, "iou2d_refine": 0.51, "depth_err_1_4m": 0.4}
    st = {"rooms": rooms, "from_arm": "real", "recipes": {"x": {}}, "epochs": 1,
          "folds": {r: {"pretrained": {"0": _fold(0.5)}, "x": {"1": _fold(0.6)}} for r in rooms},
          "heldout": {"pretrained": {"0": held}, "x": {"1": {**held, "iou2d": 0.45}}}}
    st["cv_iou2d"], best = rr._ftcv_choice(st["folds"], rooms, ["x"], 1)
    st["choice"] = {"recipe": best[0], "epochs": best[1], "rule": rr.FTCV_RULE}
    text = "\n".join(rr._ftcv_markdown(st))
    assert "| x (chosen) | 1 | 60.0 | 60.0 | 60.0 | 45.0 |" in text
    assert "| pretrained | 0 | 50.0 | 50.0 | 50.0 | 50.0 |" in text


def test_diagnosis_of_a_room_drawn_a_quarter_too_big(rr):
    """A 4 m square, camera in the middle: the initial stage draws every wall 1.25x too far
    with the right ceiling line, the refinement stage is exact, the front wall is a doorway."""
    import math

    import numpy as np

    from u2rle import geometry
    from u2rle.merge import MergePolicy
    from u2rle.predictions import PredictionSet

    w, h, hc = 64, 1.5, 2.5
    square = np.array([[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]])
    gt_floor, gt_ceil, gt_depth = geometry.polygon_columns(square, w, h, hc)
    pset = PredictionSet(
        names=["p"], width=w, camera_height_m=[h], ceiling_height_m=[hc], gt_floor_lat=gt_floor[None],
        gt_ceil_lat=gt_ceil[None], gt_depth_m=gt_depth[None], valid=np.ones((1, w), bool), gt_polygons=[square],
        init_floor_lat=-np.arctan2(h, 1.25 * gt_depth)[None], init_sigma_lat=np.zeros((1, w)),
        init_ceil_lat=gt_ceil[None], ref_floor_lat=gt_floor[None])
    door = [(np.array([-2.0, 2.0]), np.array([2.0, 2.0]))]
    d = rr._diagnosis(pset, [door], MergePolicy())  # sigma 0: the paper's merge keeps the initial stage
    r = d["panoramas"][0]
    assert r["iou2d_merged"] == r["iou2d_initial"]
    assert abs(r["iou2d_initial"] - 1 / 1.25 ** 2) < 0.01  # a square 1.25x too big: IoU 16 / 25
    assert r["iou2d_refine"] > 0.99
    # the doorway columns set right: the front quarter of the room becomes exact
    assert r["iou2d_initial"] + 0.05 < r["iou2d_merged_doorways_right"] < r["iou2d_refine"]
    assert r["doorway_share"] == 0.25
    bias = np.degrees(np.mean(np.arctan2(h, gt_depth) - np.arctan2(h, 1.25 * gt_depth)))
    assert r["floor_bias_deg_initial"] == pytest.approx(bias) and bias > 0
    assert r["floor_abs_err_deg_initial"] == pytest.approx(bias) and r["floor_bias_deg_refine"] == 0
    front = np.zeros(w, bool)
    front[24:40] = True
    assert r["depth_err_merged_doorways"] == pytest.approx(0.25 * gt_depth[front].mean())
    assert r["depth_err_merged_other"] == pytest.approx(0.25 * gt_depth[~front].mean())
    assert r["ceil_bias_deg_initial"] == 0
    # floor 1.25x too far, ceiling line right: they agree on h + 1.25 (hc - h) = 2.75 m
    assert r["ceiling_height_ratio_initial"] == pytest.approx((h + 1.25 * (hc - h)) / hc)
    assert d["mean"]["doorway_share"] == 0.25
    md = "\n".join(rr._diagnosis_markdown({"arm": "real", **d}))
    row = (f"| p | {100 * r['iou2d_initial']:.1f} | {100 * r['iou2d_refine']:.1f} | {100 * r['iou2d_merged']:.1f} | "
           f"{100 * r['iou2d_merged_doorways_right']:.1f} | 25 | {bias:.1f} / 0.0 | {bias:.1f} / 0.0 | 0.0 |")
    assert row in md and "| **mean** | " in md
    # a set with no doorways (synthetic rooms) has no doorway error: printed as a dash
    none = rr._diagnosis(pset, [[]], MergePolicy())
    assert none["panoramas"][0]["doorway_share"] == 0 and math.isnan(none["mean"]["depth_err_merged_doorways"])
    md = "\n".join(rr._diagnosis_markdown({"arm": "real", **d, "synthetic_val": {"n_panoramas": 1, **none}}))
    assert "| mean, 1 synthetic validation rooms | " in md and "| – / " in md
