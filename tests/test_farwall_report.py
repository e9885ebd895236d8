"""The far-wall seed study's statistics and target checks, on hand-made results."""

from __future__ import annotations

import math

import pytest

from .conftest import load_benchmark


@pytest.fixture(scope="module")
def farwall():
    return load_benchmark("farwall")


def _row(errs, iou, count=10):
    r = {f"depth_err_{k}m": e for k, e in enumerate(errs, 1)}
    r.update({f"depth_count_{k}m": count for k in range(1, 11)})
    r["iou2d"] = iou
    return r


def _result(initial, refine, merged, iou=(0.7, 0.7, 0.72)):
    t = {"initial": _row(initial, iou[0]), "refine": _row(refine, iou[1]), "merged_paper": _row(merged, iou[2]),
         "merged_searched": _row(merged, iou[2])}
    return {"what": "x", "test": {"far": t, "default": t}}


def test_seed_summary_ratios_and_checks(farwall):
    ini = [0.1, 0.1, 0.2, 0.4, 0.5, 0.6, 0.8, 1.0, 1.2, 2.0]
    # seed 0: refinement stage half the initial error beyond 4 m, merge takes it, near unchanged
    ref0 = [0.3] * 4 + [e / 2 for e in ini[4:]]
    mer0 = ini[:4] + ref0[4:]
    # seed 1: the merge is 0.8x far, and 1.05x near
    mer1 = [e * 1.05 for e in ini[:4]] + [e * 0.8 for e in ini[4:]]
    ref1 = [0.3] * 4 + [e * 0.8 for e in ini[4:]]
    sm = farwall.seed_summary({0: _result(ini, ref0, mer0), 1: _result(ini, ref1, mer1)})
    c = sm["far"]["checks"]["merged_paper"]
    assert sm["seeds"] == [0, 1]
    assert c["far_ratio"][0] == pytest.approx((0.5 + 0.8) / 2)
    assert c["far_ratio"][1] == pytest.approx(math.sqrt(((0.5 - 0.65) ** 2 + (0.8 - 0.65) ** 2) / 1))
    assert c["near_ratio"][0] == pytest.approx((1.0 + 1.05) / 2)
    assert c["far_ok"] is True and c["near_ok"] is False  # 0.65 <= 0.75, 1.025 > 1.02
    # the initial stage has no spread over seeds (std 0): any mean loss counts as worse
    assert c["bins_worse_than_one_sd"] == [1, 2, 3, 4]
    assert sm["far"]["checks"]["refine_better_every_far_bin"] is True
    assert c["iou_better"] is True


def test_seed_summary_sees_a_refinement_stage_that_loses_a_bin(farwall):
    ini = [0.1] * 4 + [0.5, 0.6, 0.8, 1.0, 1.2, 2.0]
    ref = [0.3] * 4 + [0.4, 0.5, 0.9, 0.9, 1.0, 1.5]  # worse in bin 7
    sm = farwall.seed_summary({0: _result(ini, ref, ini, iou=(0.7, 0.7, 0.69))})
    ch = sm["far"]["checks"]
    assert ch["refine_wins"] == [5, 6, 8, 9, 10] and ch["refine_better_every_far_bin"] is False
    assert ch["merged_paper"]["iou_better"] is False and ch["merged_paper"]["far_ratio"] == (1.0, 0.0)


def test_seed_overview_prints_each_variants_checks(farwall):
    ini = [0.1] * 4 + [0.5, 0.6, 0.8, 1.0, 1.2, 2.0]
    ref = [0.3] * 4 + [0.4, 0.5, 0.9, 0.9, 1.0, 1.5]  # worse in bin 7
    mer = ini[:4] + [e * 0.5 for e in ini[4:]]
    sm = {"combo": farwall.seed_summary({3: _result(ini, ref, mer, iou=(0.70, 0.7, 0.75))})}
    header, rule, row = farwall.seed_overview(sm)
    assert header.count("|") == rule.count("|") == row.count("|") == 7
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "combo (3)" and cells[1] == "0.50 ± 0.00" and cells[2] == "1.000 ± 0.000"
    assert cells[3] == "5, 6, 8, 9, 10 (5/6)"
    assert cells[4] == "none" and cells[5] == "75.0 / 70.0"


def _result3(initial, refine, merged, safe, real=True):
    t = {"initial": _row(initial, 0.7), "refine": _row(refine, 0.7), "merged_paper": _row(merged, 0.72),
         "merged_searched": _row(merged, 0.72), "merged_safe": _row(safe, 0.73)}
    test = {"far": t, "default": t}
    if real:
        test["far_real"] = t
    return {"what": "x", "test": test}


def test_both_profiles_every_bin_and_the_safe_rows(farwall):
    ini = [0.1] * 4 + [0.5, 0.6, 0.8, 1.0, 1.2, 2.0]
    mer = [0.1, 0.1, 0.1, 0.2] + [0.4, 0.5, 0.9, 0.9, 1.0, 1.5]  # worse in bins 4 and 7
    safe = [0.1] * 4 + [0.4, 0.5, 0.7, 0.9, 1.0, 1.5]  # worse nowhere
    sm = {"combo_real": farwall.seed_summary({0: _result3(ini, mer, mer, safe), 1: _result3(ini, mer, mer, safe)})}
    assert set(sm["combo_real"]) == {"seeds", "far", "default", "far_real"}
    c = sm["combo_real"]["far_real"]["checks"]
    assert c["merged_paper"]["bins_worse_by_seed"] == [[4, 7], [4, 7]]
    assert c["merged_safe"]["bins_worse_by_seed"] == [[], []]
    lines = farwall.profiles_overview(sm)
    body = [ln for ln in lines[2:] if "far_real" in ln]
    assert len(body) == 2 and "s0: 4, 7; s1: 4, 7" in body[0] and "s0: none; s1: none" in body[1]
    assert "Merged, safe selection on val" in body[1]
    # older results (no far_real, no safe rows) are summarised on what they have
    old = farwall.seed_summary({0: _result(ini, mer, mer)})
    assert "far_real" not in old and "merged_safe" not in old["far"]["checks"]
    text, _ = farwall.seed_report({"combo_real": {0: _result3(ini, mer, mer, safe)},
                                   "baseline": {0: _result(ini, mer, mer)}}, names=("baseline", "combo_real"))
    assert "far_real test set" in text and "far_depth_err_safe" in text and "0-4 m" in text
    # combo_real: a bin table and a ratio table per test set (3 + 3), the overview's far and far_real rows
    assert text.count("| Merged, safe selection on val |") == 8


def test_summary_line_prints_the_safe_policy(farwall):
    ini = [0.1] * 4 + [0.5, 0.6, 0.8, 1.0, 1.2, 2.0]
    res = _result3(ini, ini, ini, ini)
    for t in res["test"].values():
        t["searched_policy"] = {"u_threshold": 0.3, "distance_threshold": 4.0, "mode": "u2rle"}
        t["safe_policy"], t["safe_fallback"] = {"u_threshold": 0.2, "distance_threshold": 5.0, "mode": "u2rle"}, None
    line = farwall._summary_line("v", res, "far_real")
    assert line.count("|") == 16 and line.rstrip(" |").endswith("0.2 / 5")
    res["test"]["far"]["safe_policy"], res["test"]["far"]["safe_fallback"] = {"mode": "initial"}, "merge nothing"
    assert "merge nothing (fallback)" in farwall._summary_line("v", res, "far")


def test_real_recipe_report_checks_each_target_and_the_held_out_rooms(farwall):
    ini = [0.1] * 4 + [0.5, 0.6, 0.8, 1.0, 1.2, 2.0]
    mer = [0.1, 0.1, 0.1, 0.2] + [0.4, 0.5, 0.9, 0.9, 1.0, 1.5]  # paper: worse in bins 4 and 7
    safe = [0.1] * 4 + [0.25, 0.3, 0.4, 0.5, 0.6, 1.0]  # exactly half the initial stage's far error
    by_seed = {}
    for s, (zi, zs) in enumerate(((0.50, 0.53), (0.60, 0.61))):
        res = _result3(ini, mer, mer, safe)
        res["what"] = "ours: combo_val on real appearance"
        z = {k: _row([0.3] * 10, iou) for k, iou in (("initial", zi), ("refine", zi), ("merged_paper", zi),
                                                      ("merged_safe", zs), ("merged_train_rooms", zi))}
        z.update({"safe_policy": {"u_threshold": 0.2, "distance_threshold": 4.0}, "n_panoramas": 12,
                  "train_rooms_policy": {"u_threshold": 0.5, "distance_threshold": 3.0}})
        res["test"]["zind"] = z
        by_seed[s] = res
    farwall.configure(0, recipe="real")
    try:
        text = farwall.real_report(by_seed)
    finally:
        farwall.configure(0)
    lines = text.splitlines()
    far = next(ln for ln in lines if ln.startswith("| merged / initial, 5–10 m") and "safe" in ln)
    assert "| 0.50 ± 0.00 | ≤ 0.55 |" in far  # (0.25+...+1.0) / (0.5+...+2.0) = 3.05 / 6.1
    paper_worse = next(ln for ln in lines if ln.startswith("| bins 5–10 m") and "paper" in ln)
    assert "s0: 1; s1: 1" in paper_worse  # bin 7 only (bin 4 is near)
    held = next(ln for ln in lines if "held-out real ZInD rooms (12 panoramas)" in ln and "own policy" in ln)
    assert "+2.0 ± 1.4 points" in held  # +3 and +1 points
    assert "--recipe real --seed 0,1 --only combo_real" in text and "s1: safe 0.2 / 4" in text


def test_sweep_report_prints_the_champion_on_the_held_out_real_rooms(farwall, tmp_path):
    import json

    sweep = tmp_path / "sweep"
    trial = sweep / "trials" / "t1"
    trial.mkdir(parents=True)
    (sweep / "summary.json").write_text(json.dumps({"best_trial_id": "t1", "n_trials": 1, "n_errored": 0,
                                                    "objective": "far_depth_err_safe"}))
    (trial / "params.json").write_text(json.dumps({"refine.loss.nu": 5.0}))
    (trial / "result.json").write_text(json.dumps({"metrics": {"objective": 0.3}, "policy": {}}))
    # the merge 2.5 points under the initial stage, the paper's +0.5
    z = {"initial": _row([0.3] * 10, 0.500), "refine": _row([0.4] * 10, 0.450),
         "merged": _row([0.35] * 10, 0.475), "merged_paper": _row([0.3] * 10, 0.505),
         "policy": {"u_threshold": 0.74, "distance_threshold": 0.57}}
    (trial / farwall.SWEEP_ZIND).write_text(json.dumps(z))
    text = farwall.sweep_report(sweep, "u2rle sweep X")
    assert "| Merged, the trial's policy (0.74 m / 0.57 m) | 0.35 | 0.35 | 0.35 | 0.35 | 0.35 | 47.5 | -2.5 |" in text
    assert "| Merged, paper 0.2 m / 5 m | 0.30 | 0.30 | 0.30 | 0.30 | 0.30 | 50.5 | +0.5 |" in text
    assert "`u2rle sweep X` (1 trials" in text
    (trial / farwall.SWEEP_ZIND).unlink()
    assert "held-out real ZInD rooms" not in farwall.sweep_report(sweep, "u2rle sweep X")


def test_depth_correction_fits_and_undoes_a_stage_that_draws_walls_a_quarter_too_far(farwall):
    import dataclasses

    import numpy as np

    from u2rle.geometry import depth_to_floor_lat, floor_lat_to_depth
    from u2rle.predictions import synthetic_prediction_set

    ps = synthetic_prediction_set(n=12, width=256, seed=3)
    h = ps.camera_height_m[:, None] * np.ones_like(ps.gt_floor_lat)
    ps = dataclasses.replace(ps, ref_floor_lat=depth_to_floor_lat(1.25 * ps.gt_depth_m, h))  # 1.25x too far
    scale = farwall.fit_depth_correction(ps, "scale")
    assert scale["ratios"] == [pytest.approx(0.8)]
    fixed = farwall.apply_depth_correction(ps, scale)
    np.testing.assert_allclose(floor_lat_to_depth(fixed.ref_floor_lat, h), ps.gt_depth_m, rtol=1e-9)
    np.testing.assert_array_equal(fixed.init_floor_lat, ps.init_floor_lat)  # the initial stage is left alone
    per = farwall.fit_depth_correction(ps, "per_depth")
    assert per["knots"] == list(farwall.CORRECTION_KNOTS_M)
    # a knot with enough columns near it gets 0.8; one with too few keeps 1
    counts = [np.sum(np.abs(np.log(1.25 * ps.gt_depth_m / k)) < np.log(1.15)) for k in per["knots"]]
    for r, c in zip(per["ratios"], counts, strict=True):
        assert r == (pytest.approx(0.8) if c >= farwall.CORRECTION_MIN_COLUMNS else 1.0)
    assert any(c >= farwall.CORRECTION_MIN_COLUMNS for c in counts)
    assert farwall.apply_depth_correction(ps, farwall.fit_depth_correction(ps, "none")) is ps
    with pytest.raises(ValueError, match="unknown correction"):
        farwall.fit_depth_correction(ps, "isotonic")


def test_correction_report_prints_every_correction_and_the_real_room_change(farwall):
    def row(far, near, worse, iou, zind):
        return {"correction": {"kind": "x", "knots": [1.0], "ratios": [0.9]}, "policy": {},
                "far_real": {"far_ratio": far, "near_ratio": near, "bins_worse": worse, "iou2d": iou},
                "zind_iou2d_merged": zind}

    study = {"variant": "v", "fit_on": "far_real val", "rule": "far_depth_err_safe", "seeds": {
        "0": {"none": row(0.6, 0.9, [], 0.78, 0.48), "scale": row(0.56, 0.82, [7], 0.79, 0.47),
              "per_depth": row(0.54, 0.84, [], 0.8, 0.475)},
        "1": {"none": row(0.62, 0.9, [], 0.78, 0.50), "scale": row(0.58, 0.82, [], 0.79, 0.50),
              "per_depth": row(0.56, 0.86, [], 0.8, 0.495)}}}
    md = farwall.correction_report(study)
    assert "| none | – | 0.610 ± 0.014 | 0.900 ± 0.000 | 0 / 0 | 78.0 ± 0.0 | 49.0 ± 1.4 (+0.0 ± 0.0) |" in md
    assert "| scale | 0.90 | 0.570 ± 0.014 | 0.820 ± 0.000 | 1 / 0 | 79.0 ± 0.0 | 48.5 ± 2.1 (-0.5 ± 0.7) |" in md
    assert "| per_depth | 0.90 | 0.550 ± 0.014 | 0.850 ± 0.014 | 0 / 0 | 80.0 ± 0.0 | 48.5 ± 1.4 (-0.5 ± 0.0) |" in md
