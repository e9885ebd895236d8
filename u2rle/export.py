"""Floor plans as files other tools open: GeoJSON, and a textured 3D room as glTF (GLB) and OBJ.

    u2rle predict room.jpg --initial ... --out pred/ --export geojson,glb,obj

    from u2rle.export import write_exports
    write_exports(plan, image, "pred/", "room", ("geojson", "glb", "obj"))

Files, for a panorama ``NAME``:

- ``NAME.geojson``: a FeatureCollection in metres, camera at the origin (the frame of
  :mod:`u2rle.geometry`: the image centre looks along +y): the floor ``Polygon`` (closed,
  counter-clockwise, with area, perimeter, heights and the camera height assumed as
  properties), one ``LineString`` per wall (length, kind) and the camera ``Point``. The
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


def check_formats(formats: str | Iterable[str] | None) -> tuple[str, ...]:
    """``"geojson,glb"`` or ``["glb"]`` -> a tuple of known formats (order kept, no repeats).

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
        if f not in EXPORT_FORMATS:
            raise ValueError(f"unknown export format {item!r}; known formats: {', '.join(EXPORT_FORMATS)}")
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
    floor_props = {
        "kind": "floor",
        "area_m2": _r(plan.area_m2),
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


def _floor_triangles(polygon: np.ndarray) -> np.ndarray:
    """Triangles ``(T, 3, 2)`` covering a simple polygon, each counter-clockwise."""
    tris = shapely.constrained_delaunay_triangles(shapely.Polygon(polygon))
    out = np.array([np.asarray(t.exterior.coords)[:3] for t in tris.geoms], dtype=np.float64)
    ab, ac = out[:, 1] - out[:, 0], out[:, 2] - out[:, 0]
    cw = ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0] < 0
    out[cw] = out[cw][:, ::-1]
    return out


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


def _unwrap_seam(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces crossing the panorama's seam (``u`` spanning more than 1/2) get copies of their
    ``u < 1/2`` corners with ``u + 1``, so no face stretches across the whole texture."""
    fu = uv[faces, 0]
    bad = np.flatnonzero(fu.max(1) - fu.min(1) > 0.5)
    if not len(bad):
        return vertices, faces, uv
    faces = faces.copy()
    low = fu[bad] < 0.5
    src = np.unique(faces[bad][low])
    new_index = {int(s): len(vertices) + i for i, s in enumerate(src)}
    sub = faces[bad]
    sub[low] = [new_index[int(s)] for s in sub[low]]
    faces[bad] = sub
    extra_uv = uv[src].copy()
    extra_uv[:, 0] += 1.0
    return np.vstack([vertices, vertices[src]]), faces, np.vstack([uv, extra_uv])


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
    eye = np.array([0.0, 0.0, h])
    v2 = plan.vertices_m
    nxt = np.roll(v2, -1, axis=0)
    tri2 = _floor_triangles(v2)  # (T, 3, 2) counter-clockwise: normal up
    pad = lambda t, z: np.concatenate([t, np.full(t.shape[:-1] + (1,), z)], axis=-1)  # noqa: E731
    soups = {
        "floor": pad(tri2, 0.0),
        "ceiling": pad(tri2[:, ::-1], hc),  # reversed: normal down, into the room
    }
    a, b = pad(v2, 0.0), pad(nxt, 0.0)
    c, d = pad(nxt, hc), pad(v2, hc)
    # wall quads a-b-c-d; (a, c, b) and (a, d, c) face left of the edge, into a CCW room
    soups["walls"] = np.concatenate([np.stack([a, c, b], 1), np.stack([a, d, c], 1)])
    out = {}
    for part, soup in soups.items():
        verts, faces = _indexed(soup)
        verts, faces = _refine(verts, faces, eye, math.radians(max_angle_deg))
        uv = panorama_uv(verts, h)
        out[part] = _unwrap_seam(verts, faces, uv)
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
