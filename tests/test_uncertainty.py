"""The floor plan's ± (u2rle.uncertainty), the sigma's calibration (u2rle.calibration), and
what ``u2rle predict`` writes of them (JSON contract, GeoJSON, full-resolution overlay)."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from u2rle import geometry as g
from u2rle.calibration import Calibration, calibrate, coverage, coverage_curve, fit_scale, load_calibration
from u2rle.floorplan import floor_plan
from u2rle.predictions import synthetic_prediction_set
from u2rle.uncertainty import depth_sigma_m, edge_lines, plan_uncertainty

from .conftest import untrained_checkpoints

CAM_H = 1.5
A = 2.0  # half-side of the square room (metres), camera at its centre
SQUARE = np.array([[-A, -A], [A, -A], [A, A], [-A, A]])
WIDTH = 512


def _square(sigma: float = 0.01):
    floor, ceil, _ = g.polygon_columns(SQUARE, WIDTH, CAM_H, 2.7)
    sig = np.full(WIDTH, sigma)
    return floor, sig, floor_plan(floor, CAM_H, ceil_lat=ceil, sigma=sig)


# --------------------------------------------------------------------------------------
# Propagation
# --------------------------------------------------------------------------------------
def test_column_depth_sigma_is_the_derivative():
    # at 45 degrees below the horizon d = h and dd/dlat = (d^2 + h^2) / h = 2 h
    assert depth_sigma_m(np.array([-math.pi / 4]), np.array([0.01]), CAM_H)[0] == pytest.approx(2 * CAM_H * 0.01)
    lat = np.array([-0.2, -0.5, -1.0])
    eps = 1e-6
    fd = (g.floor_lat_to_depth(lat - eps, CAM_H) - g.floor_lat_to_depth(lat + eps, CAM_H)) / (2 * eps)
    np.testing.assert_allclose(depth_sigma_m(lat, np.ones(3), CAM_H), np.abs(fd), rtol=1e-6)
    assert np.all(np.isfinite(depth_sigma_m(np.array([0.1, np.nan]), np.array([0.01, np.nan]), CAM_H)))


def test_square_room_wall_sigmas_by_hand():
    sigma = 0.01
    floor, _, plan = _square(sigma)
    assert plan.n_corners == 4 and set(plan.edge_kinds) == {"wall"}
    unc = plan.uncertainty
    np.testing.assert_allclose(unc.distance_m, A, atol=1e-3)
    # one wall's columns: angle alpha off its normal within +-45 deg, d = A / cos(alpha),
    # normal component cos(alpha), depth sigma sigma (d^2 + h^2) / h, weights 1 / (d^2 + h^2)^2
    lons = g.column_lons(WIDTH)
    alpha = np.angle(np.exp(1j * lons))  # the wall at +y (the image centre): alpha = lon
    on = np.abs(alpha) <= math.pi / 4
    d = A / np.cos(alpha[on])
    w = 1 / (d**2 + CAM_H**2) ** 2
    expected = float((w * np.cos(alpha[on]) * sigma * (d**2 + CAM_H**2) / CAM_H).sum() / w.sum())
    np.testing.assert_allclose(unc.distance_sigma_m, expected, rtol=0.02)
    # the facing column alone would give sigma (A^2 + h^2) / h: the wall's is larger (oblique columns)
    assert expected > sigma * (A**2 + CAM_H**2) / CAM_H
    # a wall's length moves with the offsets of its two neighbours: sqrt(2) sigma_o
    np.testing.assert_allclose(unc.length_sigma_m, math.sqrt(2) * unc.distance_sigma_m, rtol=1e-6)
    # the area moves by (wall length) x (offset) per wall: sqrt(4 (2A sigma_o)^2) = 4 A sigma_o
    assert unc.area_sigma_m2 == pytest.approx(4 * A * unc.distance_sigma_m[0], rel=1e-6)
    lo, hi = unc.area_interval_m2()
    assert (lo, hi) == pytest.approx((16 - unc.area_sigma_m2, 16 + unc.area_sigma_m2), abs=1e-3)
    assert unc.area_interval_m2(2.0)[1] - 16 == pytest.approx(2 * unc.area_sigma_m2, abs=1e-3)


def test_propagation_matches_monte_carlo_over_wall_offsets():
    _, _, plan = _square(0.02)
    unc = plan.uncertainty
    _, n, o, _ = edge_lines(plan.vertices_m)
    rng = np.random.default_rng(0)
    offs = o[None] + rng.normal(size=(20000, 4)) * unc.distance_sigma_m[None]
    verts = []
    for k in range(4):  # vertex k: lines k-1 and k
        m = np.stack([n[k - 1], n[k]])
        verts.append(np.linalg.solve(m[None], np.stack([offs[:, k - 1], offs[:, k]], 1)[..., None])[..., 0])
    v = np.stack(verts, 1)  # (S, 4, 2)
    area = 0.5 * np.abs((v[..., 0] * np.roll(v[..., 1], -1, 1) - np.roll(v[..., 0], -1, 1) * v[..., 1]).sum(1))
    length0 = np.linalg.norm(v[:, 1] - v[:, 0], axis=1)
    assert area.std() == pytest.approx(unc.area_sigma_m2, rel=0.03)
    assert length0.std() == pytest.approx(unc.length_sigma_m[0], rel=0.03)


def test_zero_sigma_gives_zero_intervals():
    floor, sig, plan = _square(0.0)
    unc = plan.uncertainty
    assert np.all(unc.distance_sigma_m == 0) and np.all(unc.length_sigma_m == 0) and unc.area_sigma_m2 == 0
    lo, hi = unc.area_interval_m2()
    assert lo == hi == pytest.approx(plan.area_m2)
    # and a calibration scale of 0 does the same to a non-zero sigma
    zero = plan_uncertainty(plan, floor, np.full(WIDTH, 0.05), CAM_H, scale=0.0)
    assert zero.area_sigma_m2 == 0 and np.all(zero.distance_sigma_m == 0)


def test_sigmas_scale_linearly_and_occlusion_edges_have_no_offset_error():
    floor, sig, plan = _square(0.01)
    double = plan_uncertainty(plan, floor, sig, CAM_H, scale=2.0)
    np.testing.assert_allclose(double.distance_sigma_m, 2 * plan.uncertainty.distance_sigma_m)
    assert double.area_sigma_m2 == pytest.approx(2 * plan.uncertainty.area_sigma_m2)
    # the L-shaped room hides part of its arm: the radial occlusion edge has no distance sigma
    room = np.array([[-1.0, -1.0], [3.0, -1.0], [3.0, 4.0], [2.0, 4.0], [2.0, 1.0], [-1.0, 1.0]])
    lfloor, lceil, _ = g.polygon_columns(room, 1024, CAM_H, 2.7)
    lplan = floor_plan(lfloor, CAM_H, sigma=np.full(1024, 0.01))
    occl = [i for i, k in enumerate(lplan.edge_kinds) if k == "occlusion"]
    assert occl and all(lplan.uncertainty.distance_sigma_m[i] == 0 for i in occl)
    walls = [i for i, k in enumerate(lplan.edge_kinds) if k == "wall"]
    assert all(lplan.uncertainty.distance_sigma_m[i] > 0 for i in walls)
    assert np.all(np.isfinite(lplan.uncertainty.length_sigma_m)) and lplan.uncertainty.area_sigma_m2 > 0


# --------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------
def test_coverage_of_gaussian_errors_is_nominal():
    rng = np.random.default_rng(0)
    sigma = rng.uniform(0.5, 2.0, 200_000)
    err = rng.normal(size=sigma.size) * sigma
    assert coverage(err, sigma, 1.0) == pytest.approx(0.6827, abs=0.005)
    assert coverage(err, sigma, 2.0) == pytest.approx(0.9545, abs=0.003)
    nominal, observed = coverage_curve(err, sigma, np.array([0.5, 1.0, 2.0, 3.0]))
    np.testing.assert_allclose(observed, nominal, atol=0.005)
    assert fit_scale(err, sigma) == pytest.approx(1.0, abs=0.02)
    assert math.isnan(coverage(np.array([np.nan]), np.array([1.0])))


def test_the_scale_fixes_a_mis_scaled_sigma():
    rng = np.random.default_rng(1)
    sigma = rng.uniform(0.5, 2.0, 100_000)
    err = rng.normal(size=sigma.size) * 2.5 * sigma  # the model claims 2.5 x too little
    assert coverage(err, sigma, 1.0) < 0.35
    s = fit_scale(err, sigma)
    assert s == pytest.approx(2.5, rel=0.02)
    assert coverage(err, s * sigma, 1.0) == pytest.approx(0.6827, abs=0.005)
    assert coverage(err, s * sigma, 2.0) == pytest.approx(0.9545, abs=0.005)
    over = fit_scale(0.5 * err / 2.5, sigma)  # over-cautious: half the errors it claims
    assert over == pytest.approx(0.5, rel=0.03)


def _pset_with_errors(factor_small: float, factor_large: float, n: int = 24, seed: int = 0):
    """A prediction set whose floor errors are Gaussian with factor x the claimed sigma, by room size."""
    pset = synthetic_prediction_set(n=n, width=256, seed=seed, refinement=False)
    rng = np.random.default_rng(seed)
    med = np.median(np.where(pset.valid, pset.gt_depth_m, np.nan), axis=1)
    factor = np.where(med < 2.5, factor_small, factor_large)[:, None]
    sigma = np.full_like(pset.gt_floor_lat, 0.01)
    pset.init_sigma_lat = sigma
    pset.init_floor_lat = pset.gt_floor_lat + rng.normal(size=sigma.shape) * factor * sigma
    return pset


def test_calibrate_measures_coverage_scale_profiles_and_walls():
    pset = _pset_with_errors(2.0, 2.0)
    cal = calibrate(pset, rooms="synthetic test rooms")
    assert cal.scale == pytest.approx(2.0, rel=0.05)
    assert cal.coverage_raw["68"] == pytest.approx(0.383, abs=0.02)  # P(|z| < 0.5)
    assert cal.coverage_calibrated["68"] == pytest.approx(0.683, abs=0.01)
    assert cal.coverage_calibrated["95"] == pytest.approx(0.954, abs=0.01)
    assert cal.n_panos == len(pset) and cal.rooms == "synthetic test rooms"
    assert not any(p["used"] for p in cal.profiles.values())  # the profiles agree: one scale
    assert cal.walls["n"] > 0 and cal.area["n"] > 0
    # independent column errors average out along a wall: the fully correlated ± covers them
    assert cal.walls["calibrated"]["68"] >= 0.68
    back = Calibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back == cal
    with pytest.raises(ValueError, match="unknown calibration keys"):
        Calibration.from_dict({**cal.to_dict(), "bogus": 1})


def test_calibration_profiles_where_rooms_differ(tmp_path):
    pset = _pset_with_errors(1.0, 3.0, n=40, seed=3)
    cal = calibrate(pset, walls=False)
    used = {k: p for k, p in cal.profiles.items() if p["used"]}
    assert set(used) == {"small", "large"}
    assert used["small"]["scale"] == pytest.approx(1.0, rel=0.1)
    assert used["large"]["scale"] == pytest.approx(3.0, rel=0.1)
    assert cal.scale_for(1.5) == (used["small"]["scale"], "small")
    assert cal.scale_for(6.0) == (used["large"]["scale"], "large")
    assert cal.scale_for(None) == (cal.scale, "all")
    # stored with a policy, read back from the file
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"policy": {"u_threshold": 0.2}, "calibration": cal.to_dict()}))
    assert load_calibration(path) == cal
    (tmp_path / "plain.json").write_text(json.dumps({"u_threshold": 0.2}))
    assert load_calibration(tmp_path / "plain.json") is None


# --------------------------------------------------------------------------------------
# What u2rle predict writes
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    return untrained_checkpoints(tmp_path_factory.mktemp("ckpt"), width=256)


def test_predict_json_contract_geojson_and_full_size_overlay(checkpoints, zind_root, tmp_path):
    from u2rle.cli import main

    image = next((zind_root / "000" / "panos").glob("*.jpg"))
    cal = Calibration(scale=1.7, coverage_raw={"68": 0.5, "95": 0.8}, coverage_calibrated={"68": 0.68, "95": 0.93},
                      n_columns=100, n_panos=3, rooms="zind sample, split=train (real rooms)")
    cal_file = tmp_path / "calibration.json"
    cal_file.write_text(json.dumps({"calibration": cal.to_dict()}))
    small = tmp_path / "small.png"  # a 512-wide panorama: its overlay is drawn 1024 wide
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(image)), (512, 256)))
    out = tmp_path / "pred"
    rc = main(["predict", str(image), str(small), "--initial", str(checkpoints["initial"]), "--out", str(out),
               "--calibration", str(cal_file), "--export", "geojson"])
    assert rc == 0
    data = json.loads((out / f"{image.stem}.json").read_text())
    fp = data["floor_plan"]
    for wall in fp["walls"]:
        for key in ("distance_m", "distance_sigma_m", "length_m", "length_sigma_m"):
            assert isinstance(wall[key], float) and wall[key] >= 0, key
    lo, hi = fp["area_interval_m2"]
    assert lo <= fp["area_m2"] <= hi and hi > lo
    assert fp["uncertainty"]["calibration_scale"] == 1.7 and fp["uncertainty"]["calibrated"]
    assert fp["uncertainty"]["calibration"]["rooms"] == cal.rooms
    geo = json.loads((out / f"{image.stem}.geojson").read_text())
    floor = next(f for f in geo["features"] if f["id"] == "floor")["properties"]
    assert floor["area_interval_m2"] == fp["area_interval_m2"]
    wall0 = next(f for f in geo["features"] if f["id"] == "wall-0")["properties"]
    assert wall0["distance_sigma_m"] == fp["walls"][0]["distance_sigma_m"]
    assert wall0["length_sigma_m"] == fp["walls"][0]["length_sigma_m"]
    full = cv2.imread(str(image))
    assert cv2.imread(str(out / f"{image.stem}_overlay.png")).shape == full.shape  # 2048 x 1024 input
    assert cv2.imread(str(out / "small_overlay.png")).shape == (512, 1024, 3)
    assert cv2.imread(str(out / f"{image.stem}_topdown.png")) is not None


def test_model_package_carries_the_calibration(checkpoints, tmp_path):
    from u2rle.model_package import load_predictor, write_package

    cal = Calibration(scale=1.3, coverage_raw={"68": 0.6, "95": 0.9}, rooms="real rooms")
    pkg = write_package(tmp_path / "model", checkpoints["initial"], checkpoints["refine"],
                        {"u_threshold": 0.2, "distance_threshold": 5.0}, calibration=cal.to_dict())
    predictor = load_predictor(pkg)
    assert predictor.calibration == cal
    pred = predictor.predict_image(np.zeros((128, 256, 3), np.uint8), 1.5)
    assert pred.to_json()["floor_plan"]["uncertainty"]["calibration_scale"] == 1.3
    with pytest.raises(ValueError, match="calibration"):
        write_package(tmp_path / "bad", checkpoints["initial"], None, {"mode": "initial"},
                      calibration={"scale": -1.0})


def test_a_trials_calibration_goes_into_its_model_package(checkpoints, tmp_path):
    from pipelines.model_registry import package_trial
    from u2rle.model_package import read_package

    cal = Calibration(scale=0.8, coverage_raw={"68": 0.8, "95": 0.99}, rooms="synthetic:n=8, split=val")
    trial = tmp_path / "trial"
    trial.mkdir()
    (trial / "result.json").write_text(json.dumps({
        "metrics": {"calib/sigma_scale": 0.8}, "policy": {"u_threshold": 0.2, "distance_threshold": 5.0},
        "stages": {"initial": str(checkpoints["initial"]), "refine": str(checkpoints["refine"])},
        "calibration": cal.to_dict()}))
    pkg = read_package(package_trial(trial, tmp_path / "model"))
    assert Calibration.from_dict(pkg.meta["calibration"]) == cal
    assert pkg.meta["source"]["metrics"]["calib/sigma_scale"] == 0.8
