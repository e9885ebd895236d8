"""Floor plans as files other tools open: GeoJSON, and a textured 3D room as glTF (GLB) and OBJ.

    u2rle predict room.jpg --initial ... --out pred/ --export geojson,glb,obj

    from u2rle.export import write_exports
    write_exports(plan, image, "pred/", "room", ("geojson", "glb", "obj"))

Files, for a panorama ``NAME``:

- ``NAME.geojson``: a FeatureCollection in metres, camera at the origin (the frame of
  :mod:`u2rle.geometry`: the image centre looks along +y): the floor ``Polygon`` (closed,
  counter-clockwise, with area and its 68 % / 95 % intervals, perimeter, heights and the
  camera height assumed as properties), one ``LineString`` per wall (length and distance
  from the camera, each with its sigma, kind) and the camera ``Point``. The
  coordinates are local metres, not longitude / latitude.
- ``NAME.glb``: the room as glTF binary: three meshes ``floor``, ``ceiling`` and
  ``walls`` sharing one material whose texture is the panorama (JPEG, as given). Every
  vertex's UV is the equirectangular position of its direction from the camera, so the
  panorama is projected onto the layout; faces are subdivided until each spans at most
  ``max_angle_deg`` as seen from the camera, and faces across the panorama's seam use
  ``u > 1`` (the texture repeats). glTF's frame is Y-up: ``X = x``, ``Y`` = height above the
  floor, ``Z = -y``; the camera is at ``(0, camera_height, 0)``. Faces look into the room
  and the material is double-sided.
- ``NAME.obj`` + ``NAME.mtl`` + ``NAME_texture.jpeg``: the same faces and UVs as one OBJ mesh.

All files are written through trimesh (and ``json`` for GeoJSON).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import shapely

from u2rle.floorplan import FloorPlan

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

__all__ = ["EXPORT_FORMATS", "check_formats", "floor_plan_geojson", "room_parts", "room_scene", "room_mesh",
           "panorama_uv", "plan_to_gltf", "gltf_to_plan", "write_exports"]

EXPORT_FORMATS = ("geojson", "glb", "obj")
MAX_ANGLE_DEG = 4.0  # largest angle a mesh face spans seen from the camera (UV error ~ angle^2 / 8)
MAX_FACES = 400_000  # subdivision stops before a mesh grows past this
MAX_TEXTURE_WIDTH = 4096
TEXTURE_JPEG_QUALITY = 92
PARTS = ("floor", "ceiling", "walls")


def check_formats(formats: str | Iterable[str] | None, known: Iterable[str] = EXPORT_FORMATS) -> tuple[str, ...]:
    """``"geojson,glb"`` or ``["glb"]`` -> a tuple of ``known`` formats (order kept, no repeats).

    Raises ``ValueError`` naming an unknown format and the known ones.
    """
    if formats is None:
        return ()
    items = formats.split(",") if isinstance(formats, str) else list(formats)
    out: list[str] = []
    for item in items:
        f = str(item).strip().lower()
        if not f:
            continue
        if f not in known:
            raise ValueError(f"unknown export format {item!r}; known formats: {', '.join(known)}")
        if f not in out:
            out.append(f)
    return tuple(out)


# --------------------------------------------------------------------------------------
# GeoJSON
# --------------------------------------------------------------------------------------
def _r(v: float, digits: int = 4) -> float | None:
    return round(float(v), digits) if math.isfinite(v) else None


def floor_plan_geojson(plan: FloorPlan, name: str | None = None, camera_height_assumed: bool = True) -> dict[str, Any]:
    """The floor plan as a GeoJSON FeatureCollection (a dict; metres, camera at the origin)."""
    v = plan.vertices_m
    ring = [[_r(x), _r(y)] for x, y in v] + [[_r(v[0, 0]), _r(v[0, 1])]]
    lengths = plan.edge_lengths_m
    fp = plan.to_json()  # the walls' and the area's ± (null without sigma), as in NAME.json
    floor_props = {
        "kind": "floor",
        "area_m2": _r(plan.area_m2),
        "area_sigma_m2": fp["area_sigma_m2"],
        "area_interval_m2": fp["area_interval_m2"],
        "area_interval_95_m2": fp["area_interval_95_m2"],
        "uncertainty": fp["uncertainty"],
        "perimeter_m": _r(plan.perimeter_m),
        "n_corners": plan.n_corners,
        "ceiling_height_m": _r(plan.ceiling_height_m),
        "camera_height_m": _r(plan.camera_height_m),
        "camera_height_assumed": bool(camera_height_assumed),
        "wall_lengths_m": [_r(x) for x in lengths],
        "method": plan.method,
        "manhattan": plan.manhattan,
        "units": "m",
        "coordinates": "local metres, camera at the origin, +y towards the panorama's centre; "
                       "not longitude/latitude",
    }
    features: list[dict[str, Any]] = [
        {"type": "Feature", "id": "floor", "geometry": {"type": "Polygon", "coordinates": [ring]},
         "properties": floor_props},
    ]
    k = len(v)
    for i in range(k):
        a, b = v[i], v[(i + 1) % k]
        features.append({
            "type": "Feature", "id": f"wall-{i}",
            "geometry": {"type": "LineString", "coordinates": [[_r(a[0]), _r(a[1])], [_r(b[0]), _r(b[1])]]},
            "properties": {"kind": plan.edge_kinds[i], "index": i, "length_m": _r(lengths[i]),
                           "length_sigma_m": fp["walls"][i]["length_sigma_m"],
                           "distance_m": fp["walls"][i]["distance_m"],
                           "distance_sigma_m": fp["walls"][i]["distance_sigma_m"],
                           "manhattan": bool(plan.edge_manhattan[i])},
        })
    features.append({"type": "Feature", "id": "camera", "geometry": {"type": "Point", "coordinates": [0.0, 0.0]},
                     "properties": {"kind": "camera", "camera_height_m": _r(plan.camera_height_m),
                                    "camera_height_assumed": bool(camera_height_assumed)}})
    out: dict[str, Any] = {"type": "FeatureCollection", "features": features}
    if name:
        out["name"] = name
    return out


# --------------------------------------------------------------------------------------
# Meshes
# --------------------------------------------------------------------------------------
def plan_to_gltf(xyz: np.ndarray) -> np.ndarray:
    """Floor frame ``(x, y, z up)`` ``(N, 3)`` -> glTF's Y-up frame ``(x, z, -y)``."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return np.stack([xyz[:, 0], xyz[:, 2], -xyz[:, 1]], axis=1)


def gltf_to_plan(xyz: np.ndarray) -> np.ndarray:
    """Inverse of :func:`plan_to_gltf`: glTF ``(X, Y up, Z)`` -> floor frame ``(X, -Z, Y)``."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return np.stack([xyz[:, 0], -xyz[:, 2], xyz[:, 1]], axis=1)


def panorama_uv(xyz: np.ndarray, camera_height_m: float) -> np.ndarray:
    """Texture coordinates ``(N, 2)`` of floor-frame points ``(N, 3)`` (z above the floor).

    ``u = lon / 2 pi + 0.5`` (so column ``c`` of ``W`` has ``u = (c + 0.5) / W``) and
    ``v = 0.5 + lat / pi`` (OpenGL / OBJ convention: ``v = 1`` is the image's top row),
    with the longitude and latitude of the direction from the camera at
    ``(0, 0, camera_height_m)``.
    """
    p = np.asarray(xyz, dtype=np.float64)
    lon = np.arctan2(-p[:, 0], p[:, 1])
    lat = np.arctan2(p[:, 2] - camera_height_m, np.hypot(p[:, 0], p[:, 1]))
    return np.stack([lon / (2 * np.pi) + 0.5, 0.5 + lat / np.pi], axis=1)


def _edge_points(a: np.ndarray, b: np.ndarray, max_angle: float) -> np.ndarray:
    """Points ``(k + 1, 2)`` along the segment ``ab`` at equal angles seen from the origin, at most
    ``max_angle`` apart (a radial segment, seen edge-on, keeps its two ends)."""
    cross = float(a[0] * b[1] - a[1] * b[0])
    alpha = math.atan2(abs(cross), float(a @ b))
    k = max(1, math.ceil(alpha / max_angle))
    if alpha < 1e-9:
        return np.stack([a, b])
    phi = np.linspace(0.0, alpha, k + 1)
    # the point seen at angle phi from a divides ab as |a| sin(phi) : |b| sin(alpha - phi)
    ra, rb = np.linalg.norm(a) * np.sin(phi), np.linalg.norm(b) * np.sin(alpha - phi)
    t = ra / (ra + rb)
    return a + t[:, None] * (b - a)


def _star_shaped(polygon: np.ndarray) -> bool:
    """Whether every edge of the counter-clockwise polygon turns counter-clockwise around the origin."""
    p, q = polygon, np.roll(polygon, -1, axis=0)
    cross = p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]
    return bool(np.all(cross > -1e-9 * np.linalg.norm(p, axis=1) * np.linalg.norm(q, axis=1)))


def _grid_faces(rows: int, cols: int) -> np.ndarray:
    """Faces ``(2 rows cols, 3)`` of a ``(rows + 1) x (cols + 1)`` vertex grid (row-major), each
    cell as ``(v00, v11, v01)`` and ``(v00, v10, v11)``."""
    r, c = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    v00 = (r * (cols + 1) + c).ravel()
    v01, v10 = v00 + 1, v00 + cols + 1
    v11 = v10 + 1
    return np.concatenate([np.stack([v00, v11, v01], 1), np.stack([v00, v10, v11], 1)])


def _levels(near: float, rise: float, max_angle: float) -> np.ndarray:
    """``(m + 1,)`` offsets ``0 .. rise`` seen at equal angles from a point ``near`` away (``m`` steps of at
    most ``max_angle``)."""
    top = math.atan2(rise, near)
    m = max(1, math.ceil(top / max_angle))
    out = near * np.tan(np.linspace(0.0, top, m + 1))
    out[-1] = rise
    return out


def _wall_part(polygon: np.ndarray, cam_h: float, ceil_h: float, max_angle: float) -> tuple[np.ndarray, np.ndarray]:
    """Walls as grids: columns at equal angles along each edge, rows at equal angles up and down
    from the camera's height; faces look left of each edge (into a counter-clockwise room)."""
    verts, faces, base = [], [], 0
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        pts = _edge_points(a, b, max_angle)
        e = b - a
        t = np.clip(-float(a @ e) / max(float(e @ e), 1e-12), 0.0, 1.0)
        near = max(float(np.linalg.norm(a + t * e)), 1e-3)
        z = np.concatenate([cam_h - _levels(near, cam_h, max_angle)[::-1], cam_h + _levels(near, ceil_h - cam_h,
                                                                                          max_angle)[1:]])
        grid = np.concatenate([np.repeat(pts[None], len(z), 0), np.broadcast_to(z[:, None, None],
                                                                                (len(z), len(pts), 1))], axis=2)
        verts.append(grid.reshape(-1, 3))
        faces.append(_grid_faces(len(z) - 1, len(pts) - 1) + base)
        base += grid.shape[0] * grid.shape[1]
    return np.concatenate(verts), np.concatenate(faces)


def _flat_part(polygon: np.ndarray, z: float, drop: float, max_angle: float, up: bool) -> tuple[np.ndarray, np.ndarray]:
    """Floor (``up``) or ceiling at height ``z``, ``drop`` from the camera: sectors around the point
    under (over) the camera, cut in rings at equal angles; any polygon not star-shaped around the
    camera is cut by constrained Delaunay and subdivided."""
    if not _star_shaped(polygon):
        tris = shapely.constrained_delaunay_triangles(shapely.Polygon(polygon))
        t2 = np.array([np.asarray(t.exterior.coords)[:3] for t in tris.geoms], dtype=np.float64)
        ab, ac = t2[:, 1] - t2[:, 0], t2[:, 2] - t2[:, 0]
        cw = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0] < 0
        t2[cw] = t2[cw][:, ::-1]
        soup = np.concatenate([t2 if up else t2[:, ::-1], np.full(t2.shape[:2] + (1,), z)], axis=2)
        verts, faces = _indexed(soup)
        return _refine(verts, faces, np.array([0.0, 0.0, z + (drop if up else -drop)]), max_angle)
    verts, faces, base = [], [], 0
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
        pts = _edge_points(a, b, max_angle)
        if len(pts) == 2 and abs(a[0] * b[1] - a[1] * b[0]) < 1e-9 * np.linalg.norm(a) * np.linalg.norm(b):
            continue  # a radial edge bounds an empty sector
        for p, q in zip(pts[:-1], pts[1:], strict=True):
            far = max(float(np.linalg.norm(p)), float(np.linalg.norm(q)))
            # rings at equal angles from straight down (up) to the far corner, as fractions of it
            depress = np.linspace(math.pi / 2, math.atan2(drop, far), max(2, math.ceil(
                (math.pi / 2 - math.atan2(drop, far)) / max_angle) + 1))
            s = np.concatenate([[0.0], drop / np.tan(depress[1:]) / far])
            s[-1] = 1.0
            ring = np.concatenate([[np.zeros(2)], (s[1:, None, None] * np.stack([p, q])[None]).reshape(-1, 2)])
            n = len(s) - 1  # rings 1..n, each (p_k, q_k) at index 1 + 2 (k - 1) and 2 + 2 (k - 1)
            pk, qk = 1 + 2 * np.arange(n), 2 + 2 * np.arange(n)
            tri = [np.array([[0, pk[0], qk[0]]])]
            if n > 1:
                tri += [np.stack([pk[:-1], pk[1:], qk[1:]], 1), np.stack([pk[:-1], qk[1:], qk[:-1]], 1)]
            f = np.concatenate(tri)
            verts.append(np.concatenate([ring, np.full((len(ring), 1), z)], axis=1))
            faces.append((f if up else f[:, ::-1]) + base)
            base += len(ring)
    return np.concatenate(verts), np.concatenate(faces)


def _indexed(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle soup ``(T, 3, 3)`` -> shared vertices ``(V, 3)`` and faces ``(T, 3)``."""
    flat = tris.reshape(-1, 3)
    verts, inverse = np.unique(np.round(flat, 9), axis=0, return_inverse=True)
    return verts, inverse.reshape(-1, 3)


def _face_angles(vertices: np.ndarray, faces: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """``(F,)`` the largest angle (radians) between two corners of each face seen from ``eye``."""
    d = vertices - eye
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    f = d[faces]  # (F, 3, 3)
    dots = np.stack([(f[:, 0] * f[:, 1]).sum(1), (f[:, 1] * f[:, 2]).sum(1), (f[:, 2] * f[:, 0]).sum(1)], 1)
    return np.arccos(np.clip(dots.min(1), -1.0, 1.0))


def _refine(vertices: np.ndarray, faces: np.ndarray, eye: np.ndarray, max_angle: float,
            max_faces: int = MAX_FACES) -> tuple[np.ndarray, np.ndarray]:
    """Split the faces that span more than ``max_angle`` from ``eye`` (1 -> 4) until none do."""
    from trimesh.remesh import subdivide

    for _ in range(16):
        big = np.flatnonzero(_face_angles(vertices, faces, eye) > max_angle)
        if not len(big) or len(faces) + 3 * len(big) > max_faces:
            break
        vertices, faces = subdivide(vertices, faces, face_index=big)
    return vertices, faces


def _unwrap(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mend the two singularities of the equirectangular texture.

    The seam: faces whose ``u`` spans more than 1/2 get copies of their ``u < 1/2`` corners
    with ``u + 1`` (the texture repeats), so no face stretches across the whole image. The
    poles (the points straight below and above the camera, which have no longitude):
    each face touching one gets its own copy of it, with the mean ``u`` of its two other
    corners.
    """
    pole = np.hypot(vertices[:, 0], vertices[:, 1]) < 1e-9
    fu = np.where(pole[faces], np.nan, uv[faces, 0])
    with np.errstate(invalid="ignore"):
        span = np.nanmax(np.where(np.isnan(fu), -np.inf, fu), 1) - np.nanmin(np.where(np.isnan(fu), np.inf, fu), 1)
    faces = faces.copy()
    new_v, new_uv = [vertices], [uv]
    n = len(vertices)
    bad = np.flatnonzero(span > 0.5)
    if len(bad):
        low = (fu[bad] < 0.5) & ~pole[faces[bad]]
        src = np.unique(faces[bad][low])
        new_index = np.full(n, -1)
        new_index[src] = n + np.arange(len(src))
        sub = faces[bad]
        sub[low] = new_index[sub[low]]
        faces[bad] = sub
        extra = uv[src].copy()
        extra[:, 0] += 1.0
        new_v.append(vertices[src])
        new_uv.append(extra)
        n += len(src)
    uv_all = np.vstack(new_uv)
    n0 = len(vertices)
    at_pole = (faces < n0) & pole[np.minimum(faces, n0 - 1)]  # (F, 3); seam copies are never poles
    for f in np.flatnonzero(at_pole.any(1) & ~at_pole.all(1)):
        u_mean = float(uv_all[faces[f][~at_pole[f]], 0].mean())
        for j in np.flatnonzero(at_pole[f]):
            new_v.append(vertices[faces[f, j]][None])
            new_uv.append(np.array([[u_mean, uv_all[faces[f, j], 1]]]))
            faces[f, j] = n
            n += 1
    return np.vstack(new_v), faces, np.vstack(new_uv)


def _texture(image: np.ndarray, max_width: int = MAX_TEXTURE_WIDTH):
    """The panorama as a PIL JPEG image (JPEG so that glTF keeps it compact), at most ``max_width`` wide."""
    from PIL import Image

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"texture: expected a uint8 RGB panorama (H, W, 3), got {img.dtype} {img.shape}")
    pil = Image.fromarray(img)
    if pil.width > max_width:
        pil = pil.resize((max_width, max_width // 2), Image.Resampling.LANCZOS)
    buf = io.BytesIO()
    pil.save(buf, format="JPEG", quality=TEXTURE_JPEG_QUALITY)
    buf.seek(0)
    out = Image.open(buf)
    out.load()
    return out


def room_parts(plan: FloorPlan, ceiling_height_m: float | None = None,
               max_angle_deg: float = MAX_ANGLE_DEG) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``{part: (vertices (V, 3) floor frame, faces (F, 3), uv (V, 2))}`` for floor, ceiling and walls.

    Heights: the floor at ``z = 0``, the ceiling at ``ceiling_height_m`` (default the
    plan's estimate), the camera at ``z = plan.camera_height_m``.

    Raises:
        ValueError: no ceiling height (neither given nor estimated), or one not above
            the camera.
    """
    hc = plan.ceiling_height_m if ceiling_height_m is None else float(ceiling_height_m)
    h = plan.camera_height_m
    if not math.isfinite(hc):
        raise ValueError("the floor plan has no ceiling height estimate; pass ceiling_height_m")
    if not hc > h:
        raise ValueError(f"ceiling height {hc:.3f} m is not above the camera ({h:.3f} m)")
    v2 = plan.vertices_m
    ang = math.radians(max_angle_deg)
    parts = {
        "floor": _flat_part(v2, 0.0, h, ang, up=True),
        "ceiling": _flat_part(v2, hc, hc - h, ang, up=False),
        "walls": _wall_part(v2, h, hc, ang),
    }
    out = {}
    for part, (verts, faces) in parts.items():
        out[part] = _unwrap(verts, faces, panorama_uv(verts, h))
    return out


def room_scene(plan: FloorPlan, image: np.ndarray, ceiling_height_m: float | None = None,
               max_angle_deg: float = MAX_ANGLE_DEG, name: str = "room",
               max_texture_width: int = MAX_TEXTURE_WIDTH,
               parts: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None) -> trimesh.Scene:
    """The textured room as a trimesh Scene (glTF frame, Y up), meshes ``floor``, ``ceiling``, ``walls``.

    Args:
        plan: the floor plan.
        image: the panorama, uint8 RGB ``(H, 2H, 3)``, used as the texture.
        ceiling_height_m: default: the plan's estimate.
        max_angle_deg: faces are subdivided until each spans at most this angle from the camera.
        name: the material is ``{name}_texture``.
        parts: the output of :func:`room_parts`, when already made.
    """
    import trimesh
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import PBRMaterial

    material = PBRMaterial(name=f"{name}_texture", baseColorTexture=_texture(image, max_texture_width),
                           metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)
    hc = plan.ceiling_height_m if ceiling_height_m is None else float(ceiling_height_m)
    scene = trimesh.Scene()
    for part, (verts, faces, uv) in (parts or room_parts(plan, hc, max_angle_deg)).items():
        mesh = trimesh.Trimesh(plan_to_gltf(verts), faces, process=False,
                               visual=TextureVisuals(uv=uv, material=material))
        mesh.metadata["name"] = part
        scene.add_geometry(mesh, geom_name=part, node_name=part)
    scene.metadata.update({
        "u2rle": {
            "frame": "Y up; X = plan x, Y = height above the floor, Z = -plan y; metres",
            "camera_position": [0.0, float(plan.camera_height_m), 0.0],
            "camera_height_m": float(plan.camera_height_m),
            "ceiling_height_m": float(hc),
            "area_m2": float(plan.area_m2),
            "n_corners": int(plan.n_corners),
        }
    })
    return scene


def room_mesh(parts: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], image: np.ndarray,
              name: str = "room", max_texture_width: int = MAX_TEXTURE_WIDTH) -> trimesh.Trimesh:
    """The parts of :func:`room_parts` as one textured mesh (glTF frame), for OBJ.

    One mesh with one material keeps the panorama as the texture file as it is (trimesh
    would pack the textures of a multi-mesh scene into a new atlas).
    """
    import trimesh
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import SimpleMaterial

    verts, faces, uvs, base = [], [], [], 0
    for part in PARTS:
        v, f, uv = parts[part]
        verts.append(v)
        faces.append(f + base)
        uvs.append(uv)
        base += len(v)
    material = SimpleMaterial(image=_texture(image, max_texture_width), name=f"{name}_texture",
                              diffuse=(255, 255, 255, 255))
    return trimesh.Trimesh(plan_to_gltf(np.vstack(verts)), np.vstack(faces), process=False,
                           visual=TextureVisuals(uv=np.vstack(uvs), material=material))


def write_exports(plan: FloorPlan, image: np.ndarray | None, out_dir: str | Path, name: str,
                  formats: str | Sequence[str], camera_height_assumed: bool = True,
                  max_angle_deg: float = MAX_ANGLE_DEG) -> dict[str, list[Path]]:
    """Write the chosen formats for one panorama; returns ``{format: [paths written]}``.

    ``image`` (the panorama, uint8 RGB) is needed for ``glb`` and ``obj``.

    Raises:
        ValueError: an unknown format, or a 3D format without an image or a ceiling height.
    """
    formats = check_formats(formats)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, list[Path]] = {}
    if "geojson" in formats:
        path = out / f"{name}.geojson"
        path.write_text(json.dumps(floor_plan_geojson(plan, name, camera_height_assumed), indent=1))
        written["geojson"] = [path]
    three_d = [f for f in formats if f in ("glb", "obj")]
    if three_d:
        if image is None:
            raise ValueError(f"{name}: the {'/'.join(three_d)} export needs the panorama as its texture")
        parts = room_parts(plan, max_angle_deg=max_angle_deg)
        if "glb" in three_d:
            path = out / f"{name}.glb"
            path.write_bytes(room_scene(plan, image, name=name, parts=parts).export(file_type="glb"))
            written["glb"] = [path]
        if "obj" in three_d:
            from trimesh.exchange.obj import export_obj

            text, files = export_obj(room_mesh(parts, image, name), include_normals=False, include_texture=True,
                                     return_texture=True, mtl_name=f"{name}.mtl", header=f"u2rle room {name}")
            path = out / f"{name}.obj"
            path.write_text(text)
            paths = [path]
            for fname, data in files.items():
                target = out / Path(fname).name
                target.write_bytes(data)
                paths.append(target)
            written["obj"] = paths
    return written
