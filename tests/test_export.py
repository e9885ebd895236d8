"""Exports reopened with their own libraries: GeoJSON (json), GLB and OBJ (trimesh)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
import torch
import trimesh

from u2rle import geometry as g
from u2rle.export import EXPORT_FORMATS, check_formats, gltf_to_plan, panorama_uv, write_exports
from u2rle.floorplan import floor_plan

from .conftest import tiny_train_config

CAM_H, CEIL_H = 1.5, 2.6
# a non-Manhattan room around the camera (metres, counter-clockwise)
ROOM = np.array([[-2.0, -1.5], [2.5, -1.5], [2.5, 1.0], [0.5, 2.8], [-2.0, 2.0]])


@pytest.fixture(scope="module")
def plan():
    width = 512
    floor, ceil, _ = g.polygon_columns(ROOM, width, CAM_H, CEIL_H)
    corner = g.corner_target(g.visible_corner_columns(ROOM, width), width)
    return floor_plan(floor, CAM_H, corner=corner, ceil_lat=ceil)


@pytest.fixture(scope="module")
def panorama():
    """A 256 x 512 texture whose red channel encodes the column and green the row."""
    h, w = 256, 512
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = (np.arange(w) * 255 // (w - 1))[None, :]
    img[..., 1] = (np.arange(h) * 255 // (h - 1))[:, None]
    img[..., 2] = 128
    return img


@pytest.fixture(scope="module")
def exported(tmp_path_factory, plan, panorama):
    out = tmp_path_factory.mktemp("export")
    return out, write_exports(plan, panorama, out, "room", "geojson,glb,obj")


def _face_areas_by_normal(mesh: trimesh.Trimesh) -> dict[str, float]:
    n = mesh.face_normals
    return {"up": float(mesh.area_faces[n[:, 1] > 0.99].sum()), "down": float(mesh.area_faces[n[:, 1] < -0.99].sum()),
            "side": float(mesh.area_faces[np.abs(n[:, 1]) < 0.01].sum())}


def test_formats():
    assert check_formats("geojson, GLB,glb") == ("geojson", "glb")
    assert check_formats(None) == () and check_formats("") == ()
    assert set(EXPORT_FORMATS) == {"geojson", "glb", "obj"}
    with pytest.raises(ValueError, match="unknown export format 'stl'.*geojson, glb, obj"):
        check_formats("glb,stl")


def test_geojson_matches_the_plan(exported, plan):
    out, files = exported
    data = json.loads(files["geojson"][0].read_text())
    assert data["type"] == "FeatureCollection"
    floor = next(f for f in data["features"] if f["id"] == "floor")
    ring = np.array(floor["geometry"]["coordinates"][0])
    assert floor["geometry"]["type"] == "Polygon"
    np.testing.assert_array_equal(ring[0], ring[-1])  # closed
    np.testing.assert_allclose(ring[:-1], plan.vertices_m, atol=1e-4)
    assert g.polygon_area(ring[:-1]) > 0  # counter-clockwise, as RFC 7946 asks of exterior rings
    props = floor["properties"]
    assert props["area_m2"] == pytest.approx(shapely.Polygon(ring).area, rel=1e-4)
    assert props["area_m2"] == pytest.approx(abs(g.polygon_area(ROOM)), rel=3e-3)
    assert props["ceiling_height_m"] == pytest.approx(CEIL_H, abs=1e-4)
    assert props["camera_height_m"] == CAM_H and props["camera_height_assumed"] is True
    walls = [f for f in data["features"] if f["id"].startswith("wall-")]
    assert len(walls) == plan.n_corners == len(props["wall_lengths_m"])
    assert sum(w["properties"]["length_m"] for w in walls) == pytest.approx(props["perimeter_m"], abs=1e-3)
    camera = next(f for f in data["features"] if f["id"] == "camera")
    assert camera["geometry"] == {"type": "Point", "coordinates": [0.0, 0.0]}


def test_glb_matches_the_plan(exported, plan):
    _, files = exported
    scene = trimesh.load(files["glb"][0])
    assert isinstance(scene, trimesh.Scene)
    assert set(scene.geometry) == {"floor", "ceiling", "walls"}
    floor, ceiling, walls = (scene.geometry[k] for k in ("floor", "ceiling", "walls"))
    area = plan.area_m2
    np.testing.assert_allclose(floor.vertices[:, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(ceiling.vertices[:, 1], CEIL_H, atol=1e-4)
    # the floor faces up, the ceiling down, the walls sideways; each covers the plan exactly
    assert _face_areas_by_normal(floor)["up"] == pytest.approx(area, rel=1e-6)
    assert _face_areas_by_normal(ceiling)["down"] == pytest.approx(area, rel=1e-6)
    assert _face_areas_by_normal(walls)["side"] == pytest.approx(plan.perimeter_m * CEIL_H, rel=1e-4)
    # the floor's outline is the plan's polygon (glTF Z = -plan y)
    xy = gltf_to_plan(floor.vertices)[:, :2]
    poly = shapely.Polygon(plan.vertices_m)
    assert max(poly.exterior.distance(shapely.Point(p)) for p in xy[~poly.buffer(-1e-6).contains(
        shapely.points(xy))]) < 1e-6
    for v in plan.vertices_m:
        assert np.linalg.norm(xy - v, axis=1).min() < 1e-6
    # the walls face the camera side of each edge (into the counter-clockwise room)
    plan_n = gltf_to_plan(walls.face_normals)
    centres = gltf_to_plan(walls.triangles_center)[:, :2]
    nearest = np.array([_nearest_edge(c, plan.vertices_m) for c in centres])
    edges = np.roll(plan.vertices_m, -1, 0) - plan.vertices_m
    left = np.stack([-edges[:, 1], edges[:, 0]], 1)
    assert np.all(np.einsum("ij,ij->i", plan_n[:, :2], left[nearest]) > 0.99 * np.linalg.norm(left[nearest], axis=1))
    # UVs: each vertex's direction from the camera (u modulo the texture's repeat)
    for mesh in (floor, ceiling, walls):
        p = gltf_to_plan(mesh.vertices)
        uv = mesh.visual.uv
        want = panorama_uv(p, CAM_H)
        du = (uv[:, 0] - want[:, 0] + 0.5) % 1.0 - 0.5
        ok = np.hypot(p[:, 0], p[:, 1]) > 1e-6  # the nadir has no longitude
        assert np.abs(du[ok]).max() < 1e-5
        np.testing.assert_allclose(uv[:, 1], want[:, 1], atol=1e-5)
        span = uv[mesh.faces, 0].max(1) - uv[mesh.faces, 0].min(1)
        assert span.max() < 0.25  # no face stretched across the seam
    assert scene.metadata["u2rle"]["camera_position"] == pytest.approx([0.0, CAM_H, 0.0])


def _nearest_edge(p: np.ndarray, poly: np.ndarray) -> int:
    a, b = poly, np.roll(poly, -1, 0)
    e = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, e) / np.einsum("ij,ij->i", e, e), 0, 1)
    return int(np.argmin(np.linalg.norm(a + t[:, None] * e - p, axis=1)))


def test_glb_texture_is_the_panorama(exported, panorama):
    _, files = exported
    scene = trimesh.load(files["glb"][0])
    walls = scene.geometry["walls"]
    image = np.asarray(walls.visual.material.baseColorTexture.convert("RGB"))
    assert image.shape == panorama.shape
    # colours looked up at the UVs, in the texture's own convention, give each vertex's
    # panorama column (red) and row (green)
    h, w = panorama.shape[:2]
    uv = walls.visual.uv
    col = np.clip(np.floor((uv[:, 0] % 1.0) * w), 0, w - 1).astype(int)
    row = np.clip(np.floor((1.0 - uv[:, 1]) * h), 0, h - 1).astype(int)
    red = image[row, col, 0].astype(float)
    green = image[row, col, 1].astype(float)
    want_col = (np.arctan2(-gltf_to_plan(walls.vertices)[:, 0], gltf_to_plan(walls.vertices)[:, 1]) / (2 * np.pi)
                + 0.5) * w
    assert np.median(np.abs(red - np.clip(want_col, 0, w - 1) * 255 / (w - 1))) < 3  # JPEG, seam columns aside
    assert np.corrcoef(green, row)[0, 1] > 0.99


def test_obj_matches_the_plan(exported, plan, panorama):
    out, files = exported
    names = sorted(p.name for p in files["obj"])
    assert names == ["room.mtl", "room.obj", "room_texture.jpeg"]
    mesh = trimesh.load(files["obj"][0], process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    areas = _face_areas_by_normal(mesh)
    assert areas["up"] == pytest.approx(plan.area_m2, rel=1e-5)
    assert areas["down"] == pytest.approx(plan.area_m2, rel=1e-5)
    assert areas["side"] == pytest.approx(plan.perimeter_m * CEIL_H, rel=1e-4)
    assert mesh.vertices[:, 1].min() == pytest.approx(0.0, abs=1e-6)
    assert mesh.vertices[:, 1].max() == pytest.approx(CEIL_H, abs=1e-4)
    image = mesh.visual.material.image
    assert (image.width, image.height) == (panorama.shape[1], panorama.shape[0])
    uv = mesh.visual.uv
    want = panorama_uv(gltf_to_plan(mesh.vertices), CAM_H)
    np.testing.assert_allclose(uv[:, 1], want[:, 1], atol=1e-5)


def test_3d_export_needs_a_ceiling_and_an_image(plan, tmp_path):
    import dataclasses

    with pytest.raises(ValueError, match="needs the panorama"):
        write_exports(plan, None, tmp_path, "x", "glb")
    flat = dataclasses.replace(plan, ceiling_height_m=float("nan"))
    with pytest.raises(ValueError, match="no ceiling height"):
        write_exports(flat, np.zeros((64, 128, 3), np.uint8), tmp_path, "x", "obj")
    assert write_exports(flat, None, tmp_path, "x", "geojson")["geojson"][0].is_file()


def test_predict_export_end_to_end(zind_root, tmp_path):
    """``u2rle predict --export`` on a real panorama: the files agree with the JSON's floor plan."""
    from u2rle.cli import main
    from u2rle.model import build_model
    from u2rle.train import save_checkpoint

    torch.manual_seed(0)
    cfg = tiny_train_config("synthetic:n=6,seed=5,val_size=3,test_size=3", stage="initial", width=256)
    ckpt = save_checkpoint(tmp_path / "initial.pt", build_model(cfg.model), cfg)
    image = next((zind_root / "000" / "panos").glob("*.jpg"))
    out = tmp_path / "pred"
    rc = main(["predict", str(image), "--initial", str(ckpt), "--out", str(out), "--camera-height", "1.5",
               "--export", "geojson,glb,obj"])
    assert rc == 0
    name = image.stem
    data = json.loads((out / f"{name}.json").read_text())
    fp = data["floor_plan"]
    assert len(data["corner"]) == data["width"] == 256
    assert fp["camera_height_m"] == 1.5 and fp["n_corners"] == len(fp["vertices_m"]) >= 3
    gj = json.loads((out / f"{name}.geojson").read_text())
    ring = np.array(gj["features"][0]["geometry"]["coordinates"][0])[:-1]
    np.testing.assert_allclose(ring, np.array(fp["vertices_m"]), atol=1e-4)
    scene = trimesh.load(out / f"{name}.glb")
    floor = scene.geometry["floor"]
    assert _face_areas_by_normal(floor)["up"] == pytest.approx(fp["area_m2"], rel=1e-3)
    assert scene.geometry["ceiling"].vertices[:, 1].max() == pytest.approx(fp["ceiling_height_m"], abs=1e-3)
    assert (out / f"{name}.obj").is_file() and (out / f"{name}.mtl").is_file()
    assert (out / f"{name}_texture.jpeg").is_file()
    assert main(["predict", str(image), "--initial", str(ckpt), "--out", str(out), "--export", "stl"]) == 2
