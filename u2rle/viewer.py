"""Rooms in the browser: one self-contained HTML page per panorama, and an index for a folder.

    u2rle predict panos/ --model models:/u2rle-debug@champion --out pred/ --export html
    # then open pred/index.html (or pred/NAME.html) in a browser, from the disk

    from u2rle.viewer import write_room_page, write_index
    write_room_page("pred/", "room", plan, image)   # reads pred/room.json, writes pred/room.html
    write_index("pred/")                            # pred/index.html: every NAME.html with its NAME.json

A page ``NAME.html`` shows, from ``NAME.json`` and the panorama:

- the textured room of :mod:`u2rle.export` (the same GLB, embedded as base64) in a WebGL
  canvas to orbit (three.js; from outside, where the near walls and the ceiling face away
  and are not drawn, or from the capture point);
- the floor plan as SVG on a 1 m grid: each wall's length, and where ``floor_plan.walls``
  carries them, ``length_sigma_m`` as ``+-`` and ``distance_m +- distance_sigma_m`` (drawn as a
  band around the wall); the area, with ``area_interval_m2`` when the floor plan has it;
  anything absent is left out, not guessed;
- the panorama with its overlay: ``NAME_overlay.png`` when ``u2rle predict`` wrote one,
  else the panorama with the floor and ceiling boundaries and the floor plan's corners
  drawn from the JSON.

No request leaves the page: three.js (``u2rle/vendor/three``, see its README for the
version and the MIT licence) is inlined as ``data:`` modules behind an import map, the
GLB and images are inline, and a Content-Security-Policy forbids every other source, so
a stray request would be blocked and reported on the console. Once the room is drawn the
page sets ``<body data-viewer="rendered">`` and ``data-viewer-triangles`` (how many the frame
drew); ``"no-room"`` without a 3D room, ``"error"`` when it fails.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import math
import posixpath
import re
from collections.abc import Iterable, Sequence
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from u2rle import export, geometry
from u2rle.export import EXPORT_FORMATS, MAX_TEXTURE_WIDTH, room_scene
from u2rle.floorplan import FloorPlan

__all__ = ["HTML_FORMAT", "PREDICT_FORMATS", "THREE_VERSION", "check_formats", "file_formats", "room_page",
           "write_room_page", "write_index", "three_import_map"]

log = logging.getLogger(__name__)

HTML_FORMAT = "html"
PREDICT_FORMATS = (*EXPORT_FORMATS, HTML_FORMAT)
THREE_VERSION = "0.185.1"
THREE_DIR = "vendor/three"  # under the u2rle package
# import-map name -> file under THREE_DIR; every module the page's script reaches
THREE_FILES = {
    "three": "three.module.min.js",
    "three/three.core.min.js": "three.core.min.js",
    "three/examples/jsm/loaders/GLTFLoader.js": "examples/jsm/loaders/GLTFLoader.js",
    "three/examples/jsm/controls/OrbitControls.js": "examples/jsm/controls/OrbitControls.js",
    "three/examples/jsm/utils/BufferGeometryUtils.js": "examples/jsm/utils/BufferGeometryUtils.js",
    "three/examples/jsm/utils/SkeletonUtils.js": "examples/jsm/utils/SkeletonUtils.js",
}
# static `import ... from "./x.js"`, `export ... from "../x.js"`, `import "./x.js"`
_RELATIVE_IMPORT = re.compile(r"""(\b(?:from|import)\s*)(["'])(\.{1,2}/[^"'\s]+)\2""")
PAGE_CSP = ("default-src 'none'; script-src 'unsafe-inline' data:; style-src 'unsafe-inline'; "
            "img-src data: blob:; connect-src data: blob:")
PLAN_MARGIN_M = 0.9  # floor-plan SVG: space around the room for the wall labels
PLAN_LABEL_FIT = 1.5  # a wall is labelled when its label's estimated width is at most this times its length
THUMBNAIL_WIDTH_PX = 480  # index.html's panorama thumbnails
PANORAMA_JPEG_QUALITY = 90


# --------------------------------------------------------------------------------------
# Formats
# --------------------------------------------------------------------------------------
def check_formats(formats: str | Iterable[str] | None) -> tuple[str, ...]:
    """``"glb,html"`` -> the formats ``u2rle predict --export`` knows (order kept, no repeats):
    those of :func:`u2rle.export.check_formats` and ``html``.

    Raises ``ValueError`` naming an unknown format and the known ones.
    """
    return export.check_formats(formats, PREDICT_FORMATS)


def file_formats(formats: Sequence[str]) -> tuple[str, ...]:
    """The formats of ``formats`` that :func:`u2rle.export.write_exports` writes (all but ``html``)."""
    return tuple(f for f in formats if f in EXPORT_FORMATS)


# --------------------------------------------------------------------------------------
# three.js, inline
# --------------------------------------------------------------------------------------
@cache
def _three_sources() -> dict[str, str]:
    """``{import-map name: module source}``, relative specifiers rewritten to import-map names."""
    root = resources.files("u2rle").joinpath(THREE_DIR)
    by_file = {path: name for name, path in THREE_FILES.items()}
    out = {}
    for name, path in THREE_FILES.items():
        src = root.joinpath(path).read_text(encoding="utf-8")

        def to_name(m: re.Match, path: str = path) -> str:
            target = posixpath.normpath(posixpath.join(posixpath.dirname(path), m.group(3)))
            if target not in by_file:
                raise RuntimeError(f"{THREE_DIR}/{path} imports {m.group(3)!r}, which is not vendored "
                                   f"(add it to THREE_FILES)")
            return f"{m.group(1)}{m.group(2)}{by_file[target]}{m.group(2)}"

        out[name] = _RELATIVE_IMPORT.sub(to_name, src)
    return out


@cache
def three_import_map() -> str:
    """The import map (JSON) of the vendored three.js modules as base64 ``data:`` URLs."""
    imports = {name: "data:text/javascript;base64," + base64.b64encode(src.encode()).decode("ascii")
               for name, src in _three_sources().items()}
    return json.dumps({"imports": imports})


# --------------------------------------------------------------------------------------
# The page's content
# --------------------------------------------------------------------------------------
def _num(v: Any) -> float | None:
    """A finite float, or ``None`` (absent, null, NaN)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _interval(v: Any) -> tuple[float, float] | None:
    """``[lo, hi]`` or ``{"lo"/"low": .., "hi"/"high": ..}`` -> ``(lo, hi)``, else ``None``."""
    if isinstance(v, dict):
        v = (v.get("lo", v.get("low")), v.get("hi", v.get("high")))
    if isinstance(v, (list, tuple)) and len(v) == 2:
        lo, hi = _num(v[0]), _num(v[1])
        if lo is not None and hi is not None:
            return lo, hi
    return None


def _pm(value: float | None, sigma: float | None, unit: str = "m", digits: int = 2) -> str:
    """``"3.42 ± 0.12 m"``, ``"3.42 m"`` without a sigma, ``"–"`` without a value."""
    if value is None:
        return "–"
    return f"{value:.{digits}f} ± {sigma:.{digits}f} {unit}" if sigma is not None else f"{value:.{digits}f} {unit}"


def _walls(fp: dict[str, Any]) -> list[dict[str, Any]]:
    """The floor plan's walls with their measurements (``None`` where absent) and display strings."""
    verts = np.asarray(fp.get("vertices_m") or np.zeros((0, 2)), dtype=np.float64).reshape(-1, 2)
    k = len(verts)
    walls = fp.get("walls") if isinstance(fp.get("walls"), list) else []
    out = []
    for i in range(k):
        w = walls[i] if i < len(walls) and isinstance(walls[i], dict) else {}
        a, b = verts[i], verts[(i + 1) % k]
        length = _num(w.get("length_m"))
        if length is None:
            length = float(np.linalg.norm(b - a))
        row = {
            "index": i, "kind": str(w.get("kind", "wall")), "a": a, "b": b,
            "length_m": length, "length_sigma_m": _num(w.get("length_sigma_m")),
            "distance_m": _num(w.get("distance_m")), "distance_sigma_m": _num(w.get("distance_sigma_m")),
            "manhattan": bool(w.get("manhattan", False)),
        }
        row["length_text"] = _pm(row["length_m"], row["length_sigma_m"])
        row["distance_text"] = _pm(row["distance_m"], row["distance_sigma_m"])
        out.append(row)
    return out


def _plan_svg(fp: dict[str, Any], walls: list[dict[str, Any]]) -> dict[str, Any] | None:
    """What the template draws of the floor plan, in metres with SVG's y down (``y_svg = -y``)."""
    if not walls:
        return None
    verts = np.array([w["a"] for w in walls])
    pts = np.vstack([verts, np.zeros((1, 2))])  # the camera at the origin
    lo, hi = pts.min(0) - PLAN_MARGIN_M, pts.max(0) + PLAN_MARGIN_M
    size = hi - lo
    font = max(0.14, 0.028 * float(max(size)))  # metres

    def fits(w: dict[str, Any]) -> bool:  # the table lists every wall; the drawing labels those with room
        return 0.55 * font * len(w["length_text"]) <= PLAN_LABEL_FIT * w["length_m"]

    area = np.sign(geometry.polygon_area(verts)) or 1.0  # counter-clockwise: +1; outward normal (dy, -dx) * sign
    items = []
    for w in walls:
        a, b = w["a"], w["b"]
        d = b - a
        n = np.array([d[1], -d[0]]) * area / max(float(np.linalg.norm(d)), 1e-9)  # outward unit normal
        mid = (a + b) / 2 + n * 0.3
        angle = math.degrees(math.atan2(-d[1], d[0]))  # along the wall on screen, kept upright
        if angle > 90:
            angle -= 180
        elif angle < -90:
            angle += 180
        band = None
        if w["distance_sigma_m"] is not None and w["kind"] == "wall":
            s = w["distance_sigma_m"]
            q = [a + n * s, b + n * s, b - n * s, a - n * s]
            band = " ".join(f"{p[0]:.3f},{-p[1]:.3f}" for p in q)
        items.append({**w, "x1": a[0], "y1": -a[1], "x2": b[0], "y2": -b[1], "lx": mid[0], "ly": -mid[1],
                      "angle": angle, "band": band,
                      "label": w["length_text"] if w["kind"] == "wall" and fits(w) else ""})
    grid_x = list(range(math.ceil(lo[0]), math.floor(hi[0]) + 1))
    grid_y = list(range(math.ceil(lo[1]), math.floor(hi[1]) + 1))
    return {"view_box": f"{lo[0]:.3f} {-hi[1]:.3f} {size[0]:.3f} {size[1]:.3f}", "x0": lo[0], "x1": hi[0],
            "y0": -hi[1], "y1": -lo[1], "grid_x": grid_x, "grid_y": [-y for y in grid_y],
            "polygon": " ".join(f"{x:.3f},{-y:.3f}" for x, y in verts), "walls": items,
            "font": font, "height_px": 420}


def _panorama_lines(record: dict[str, Any]) -> dict[str, Any] | None:
    """SVG polylines (pixel-centre coordinates of a ``W x W/2`` image) of the floor and ceiling
    boundaries, and the floor plan's corner columns, from the JSON."""
    width = int(record.get("width") or 0)
    if width <= 0:
        return None
    height = width // 2
    cols = np.arange(width) + 0.5
    lines = {}
    for key in ("floor_lat", "ceil_lat"):
        lat = np.array([np.nan if v is None else v for v in record.get(key) or []], dtype=np.float64)
        if len(lat) != width:
            continue
        rows = geometry.lat_to_row(lat, height) + 0.5
        ok = np.isfinite(rows)
        breaks = np.flatnonzero(np.abs(np.diff(rows)) > height / 4) + 1  # wraps and jumps
        segs = []
        for seg in np.split(np.arange(width), breaks):
            seg = seg[ok[seg]]
            if len(seg) > 1:
                segs.append(" ".join(f"{cols[i]:.1f},{rows[i]:.2f}" for i in seg))
        lines[key] = segs
    corners = [float(c) + 0.5 for c in (record.get("floor_plan") or {}).get("vertex_columns") or []
               if _num(c) is not None]
    return {"width": width, "height": height, "floor": lines.get("floor_lat", []),
            "ceil": lines.get("ceil_lat", []), "corners": corners}


def _summary(record: dict[str, Any]) -> dict[str, Any]:
    """The room's headline numbers (``None`` where absent) with display strings."""
    fp = record.get("floor_plan") or {}
    area = _num(fp.get("area_m2"))
    if area is None:
        area = _num(record.get("area_m2"))
    interval = _interval(fp.get("area_interval_m2", record.get("area_interval_m2")))
    area_text = "–" if area is None else f"{area:.2f} m²"
    if interval is not None:
        area_text += f" (68 % interval {interval[0]:.2f}–{interval[1]:.2f} m²)"
    calibration = fp.get("calibration", record.get("calibration"))
    return {
        "area_m2": area, "area_interval_m2": interval, "area_text": area_text,
        "perimeter_m": _num(fp.get("perimeter_m")), "n_corners": fp.get("n_corners"),
        "ceiling_height_m": _num(fp.get("ceiling_height_m", record.get("ceiling_height_m"))),
        "camera_height_m": _num(fp.get("camera_height_m", record.get("camera_height_m"))),
        "stages": ", ".join(record.get("stages") or []),
        "merged": sum(bool(m) for m in record.get("merged") or []), "width": record.get("width"),
        "method": fp.get("method"), "manhattan": fp.get("manhattan"),
        "calibration": calibration if isinstance(calibration, dict) else None,
        "calibration_text": calibration if isinstance(calibration, str) else None,
    }


def _data_url(data: bytes, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def _jpeg(image: np.ndarray, max_width: int | None = None, quality: int = PANORAMA_JPEG_QUALITY) -> bytes:
    """A uint8 RGB image as JPEG bytes, downscaled to ``max_width`` when wider."""
    from PIL import Image

    pil = Image.fromarray(np.ascontiguousarray(image))
    if max_width and pil.width > max_width:
        pil = pil.resize((max_width, max(1, round(pil.height * max_width / pil.width))), Image.Resampling.LANCZOS)
    buf = io.BytesIO()
    pil.convert("RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _script_json(obj: Any) -> str:
    """JSON safe inside ``<script type="application/json">`` (no ``</script>`` can close it)."""
    return json.dumps(obj).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


@cache
def _env():
    from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape

    return Environment(loader=PackageLoader("u2rle", "templates"), autoescape=select_autoescape(["j2", "html"]),
                       undefined=StrictUndefined, trim_blocks=True, lstrip_blocks=True)


def room_page(record: dict[str, Any], name: str, glb: bytes | None = None, picture_jpeg: bytes | None = None,
              picture_is_overlay: bool = False, no_room_reason: str = "") -> str:
    """One room's self-contained page (HTML text).

    Args:
        record: the panorama's ``NAME.json`` (as ``u2rle predict`` writes it).
        name: the page's title.
        glb: the textured room (:func:`u2rle.export.room_scene` as GLB); ``None``: no 3D view,
            ``no_room_reason`` says why.
        picture_jpeg: the panorama (JPEG), shown with the boundaries and the floor plan's
            corners drawn over it from ``record``, or, with ``picture_is_overlay``, the overlay
            picture of ``u2rle predict``, shown as it is.
    """
    from markupsafe import Markup

    fp = record.get("floor_plan") or {}
    walls = _walls(fp)
    room = {"name": name, "camera_height_m": _num(fp.get("camera_height_m", record.get("camera_height_m"))),
            "ceiling_height_m": _num(fp.get("ceiling_height_m")), "vertices_m": fp.get("vertices_m") or []}
    pano = None
    if picture_jpeg is not None:
        pano = {"src": _data_url(picture_jpeg, "image/jpeg"), "kind": "overlay" if picture_is_overlay else "panorama",
                "lines": None if picture_is_overlay else _panorama_lines(record)}
    return _env().get_template("room.html.j2").render(
        name=name, image=str(record.get("image", "")), csp=PAGE_CSP, three_version=THREE_VERSION,
        import_map=Markup(three_import_map()) if glb is not None else None,
        glb_b64=base64.b64encode(glb).decode("ascii") if glb is not None else None,
        room_json=Markup(_script_json(room)), no_room_reason=no_room_reason,
        summary=_summary(record), walls=walls, plan=_plan_svg(fp, walls),
        has_length_sigma=any(w["length_sigma_m"] is not None for w in walls),
        has_distance=any(w["distance_m"] is not None for w in walls), pano=pano,
    )


def room_glb(plan: FloorPlan, image: np.ndarray, name: str = "room") -> tuple[bytes | None, str]:
    """``(GLB bytes, "")`` of the textured room, or ``(None, why not)`` (e.g. no ceiling estimate)."""
    try:
        return room_scene(plan, image, name=name).export(file_type="glb"), ""
    except ValueError as exc:
        return None, str(exc)


def write_room_page(out_dir: str | Path, name: str, plan: FloorPlan | None, image: np.ndarray | None,
                    overlay_png: str | Path | None = None) -> Path:
    """``out_dir/NAME.html`` from ``out_dir/NAME.json``, the floor plan and the panorama.

    Args:
        plan: the floor plan the 3D room is built from (``None``: no 3D view).
        image: the panorama, uint8 RGB ``(H, 2H, 3)``: the room's texture, and the picture
            shown when there is no ``overlay_png``.
        overlay_png: ``NAME_overlay.png`` to show (if that file exists), as a JPEG at most
            :data:`u2rle.export.MAX_TEXTURE_WIDTH` wide (a PNG at the panorama's resolution
            would make the page many times larger).
    """
    out = Path(out_dir)
    record = json.loads((out / f"{name}.json").read_text())
    glb, why = (None, "no floor plan or panorama") if plan is None or image is None else room_glb(plan, image, name)
    overlay = Path(overlay_png) if overlay_png is not None else None
    picture, is_overlay = None, False
    if overlay is not None and overlay.is_file():
        picture, is_overlay = _jpeg(_read_rgb(overlay), MAX_TEXTURE_WIDTH), True
    elif image is not None:
        picture = _jpeg(image, MAX_TEXTURE_WIDTH)
    path = out / f"{name}.html"
    path.write_text(room_page(record, name, glb, picture, is_overlay, why), encoding="utf-8")
    return path


def _read_rgb(path: Path) -> np.ndarray:
    """An image file as uint8 RGB ``(H, W, 3)``."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _thumbnail(out: Path, name: str) -> str | None:
    """A small JPEG data URL of ``NAME_overlay.png``, if there is one."""
    path = out / f"{name}_overlay.png"
    return _data_url(_jpeg(_read_rgb(path), THUMBNAIL_WIDTH_PX, 80), "image/jpeg") if path.is_file() else None


def write_index(out_dir: str | Path) -> Path:
    """``out_dir/index.html``: a table of the rooms whose ``NAME.html`` and ``NAME.json`` are in ``out_dir``."""
    out = Path(out_dir)
    rooms = []
    for page in sorted(out.glob("*.html")):
        name = page.stem
        js = out / f"{name}.json"
        if name == "index" or not js.is_file():
            continue
        try:
            record = json.loads(js.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            log.warning("index: %s: %s", js, exc)
            continue
        fp = record.get("floor_plan") or {}
        walls = _walls(fp)
        rooms.append({"name": name, "href": page.name, "image": str(record.get("image", "")),
                      "summary": _summary(record), "thumbnail": _thumbnail(out, name),
                      "n_walls": sum(w["kind"] == "wall" for w in walls)})
    path = out / "index.html"
    path.write_text(_env().get_template("index.html.j2").render(rooms=rooms, csp=PAGE_CSP, folder=str(out)),
                    encoding="utf-8")
    return path
