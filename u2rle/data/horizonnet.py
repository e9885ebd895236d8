"""HorizonNet / LayoutNet corner format: ``img/NAME.{png,jpg}`` beside ``label_cor/NAME.txt``.

Used for PanoContext, Stanford 2D-3D, MatterportLayout and converted Structured3D or
ZInD. Each line of a label file is ``x y`` in image pixels, two lines per wall-wall
corner: the ceiling corner then the floor corner (same ``x`` within ``W / 100``, ceiling
``y`` above floor ``y``). Coordinates are centre based (pixel ``c`` is centred on ``c``),
the convention of :mod:`u2rle.geometry`.

The format carries no scale: metric depth needs an assumed camera height (``1.6`` m by
default, HorizonNet's evaluation value); the ceiling height follows from the ceiling
corners. A split folder holds ``img/`` and ``label_cor/``; ``root`` may be one such folder
or contain ``train/``, ``valid/`` (or ``val/``) and ``test/``.
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from u2rle import geometry
from u2rle.data import SampleList
from u2rle.data.sample import LayoutSample, check_width

__all__ = ["open_horizonnet", "read_label_cor", "write_horizonnet", "image_size", "corners_to_layout"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SPLIT_DIRS = {"train": ("train",), "val": ("valid", "val"), "test": ("test",)}


def image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` of a PNG or JPEG from its header (no decoding); other formats decode."""
    with open(path, "rb") as fh:
        head = fh.read(26)
        if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
            w, h = struct.unpack(">II", head[16:24])
            return int(w), int(h)
        if head[:2] == b"\xff\xd8":
            fh.seek(2)
            while True:
                marker = fh.read(2)
                if len(marker) < 2 or marker[0] != 0xFF:
                    break
                while marker[1] == 0xFF:  # fill bytes
                    marker = marker[:1] + fh.read(1)
                code = marker[1]
                if code in (0xD8, 0x01) or 0xD0 <= code <= 0xD7:
                    continue
                length = struct.unpack(">H", fh.read(2))[0]
                if 0xC0 <= code <= 0xCF and code not in (0xC4, 0xC8, 0xCC):
                    _, h, w = struct.unpack(">BHH", fh.read(5))
                    return int(w), int(h)
                fh.seek(length - 2, 1)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return int(img.shape[1]), int(img.shape[0])


def read_label_cor(path: str | Path, width: int | None = None) -> np.ndarray:
    """Read a ``label_cor`` file into an ``(N, 2, 2)`` array ``[corner, (ceil, floor), (x, y)]``.

    Raises ``ValueError`` naming the file for an odd number of lines, a non-numeric line,
    a ceiling/floor pair with different ``x`` (beyond ``width / 100`` when ``width`` is
    given) or a ceiling below its floor, and fewer than 3 corners.
    """
    path = Path(path)
    rows = []
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip():
                continue
            parts = line.split()
            try:
                if len(parts) != 2:
                    raise ValueError
                rows.append((float(parts[0]), float(parts[1])))
            except ValueError:
                raise ValueError(f"{path}:{lineno}: expected 'x y', got {line.strip()!r}") from None
    if len(rows) % 2:
        raise ValueError(f"{path}: odd number of corner lines ({len(rows)}); corners come in ceiling/floor pairs")
    cor = np.asarray(rows, dtype=np.float64).reshape(-1, 2, 2)  # (N, [ceil, floor], [x, y])
    if len(cor) < 3:
        raise ValueError(f"{path}: a layout needs at least 3 wall-wall corners, got {len(cor)}")
    if not np.all(np.isfinite(cor)):
        raise ValueError(f"{path}: non-finite coordinates")
    if width is not None:
        dx = np.abs(cor[:, 0, 0] - cor[:, 1, 0])
        dx = np.minimum(dx, width - dx)
        if np.any(dx > width / 100):
            bad = int(np.argmax(dx))
            raise ValueError(f"{path}: corner {bad}: ceiling x and floor x differ by {dx[bad]:.1f} px (> W/100)")
    if np.any(cor[:, 0, 1] >= cor[:, 1, 1]):
        bad = int(np.argmax(cor[:, 0, 1] >= cor[:, 1, 1]))
        raise ValueError(f"{path}: corner {bad}: ceiling y is not above floor y")
    return cor


def corners_to_layout(cor: np.ndarray, width: int, camera_height_m: float, where: str = "label"
                      ) -> tuple[np.ndarray, float]:
    """``(N, 2, 2)`` corner pixels -> ``(floor polygon (N, 2) in metres, ceiling height m)``.

    Floor corners give the polygon through ``d = h_cam / tan(-phi)``; each ceiling corner
    gives ``h_ceil - h_cam = d tan(phi_ceil)`` at its floor corner's distance, and the
    median is used.
    """
    height = width // 2
    floor_lon = geometry.col_to_lon(cor[:, 1, 0], width)
    floor_lat = geometry.row_to_lat(cor[:, 1, 1], height)
    if np.any(floor_lat >= 0):
        raise ValueError(f"{where}: a floor corner is at or above the horizon")
    dist = geometry.floor_lat_to_depth(floor_lat, camera_height_m)
    polygon = dist[:, None] * geometry.lon_to_dir(floor_lon)
    ceil_lat = geometry.row_to_lat(cor[:, 0, 1], height)
    if np.any(ceil_lat <= 0):
        raise ValueError(f"{where}: a ceiling corner is at or below the horizon")
    ceiling = camera_height_m + float(np.median(dist * np.tan(ceil_lat)))
    return polygon, ceiling


def _split_dirs(root: Path, split: str | None) -> list[Path]:
    if (root / "label_cor").is_dir():
        if split is not None:
            raise ValueError(f"{root}: a single split folder (img/, label_cor/) has no {split!r} split")
        return [root]
    names = SPLIT_DIRS[split] if split else tuple(n for v in SPLIT_DIRS.values() for n in v)
    found = [root / n for n in names if (root / n / "label_cor").is_dir()]
    if split and not found:
        raise FileNotFoundError(f"{root}: no {'/'.join(names)}/label_cor folder for split {split!r}")
    if not found:
        raise FileNotFoundError(f"{root}: neither label_cor/ nor train|valid|test/label_cor/ found")
    return found[:1] if split else found


def open_horizonnet(root: str | Path, split: str | None = None, camera_height: float = 1.6) -> SampleList:
    """Open a HorizonNet-format folder; unusable samples are skipped, logged and counted.

    Args:
        root: a split folder (``img/``, ``label_cor/``) or a folder of split folders.
        split: ``None``, ``"train"``, ``"val"`` (folder ``valid`` or ``val``) or ``"test"``.
        camera_height: assumed camera height in metres (the format has no scale).
    """
    root = Path(root)
    if split not in (None, "train", "val", "test"):
        raise ValueError(f"split must be None, 'train', 'val' or 'test', got {split!r}")
    if not camera_height > 0:
        raise ValueError(f"camera_height must be positive, got {camera_height}")
    samples: list[LayoutSample] = []
    skipped: list[tuple[str, str]] = []
    for folder in _split_dirs(root, split):
        for label in sorted((folder / "label_cor").glob("*.txt")):
            stem = label.stem
            image = next((folder / "img" / f"{stem}{s}" for s in IMAGE_SUFFIXES
                          if (folder / "img" / f"{stem}{s}").is_file()), None)
            try:
                if image is None:
                    raise ValueError(f"missing image: no img/{stem}.png|jpg")
                w, h = image_size(image)
                if w != 2 * h:
                    raise ValueError(f"not 2:1: {image} is {w}x{h}")
                cor = read_label_cor(label, w)
                polygon, ceiling = corners_to_layout(cor, w, camera_height, str(label))
                polygon = geometry.validate_polygon(polygon, str(label))
            except ValueError as exc:
                reason = str(exc)
                log.warning("HorizonNet: skip %s: %s", label, reason)
                kind = reason if reason.startswith(("missing", "not 2:1")) else f"bad label: {reason}"
                skipped.append((str(label), kind))
                continue
            samples.append(LayoutSample(image_path=image, camera_height_m=camera_height, ceiling_height_m=ceiling,
                                        polygon_m=polygon, name=stem,
                                        meta={"label": str(label), "split_dir": folder.name}))
    return SampleList(samples, skipped, f"horizonnet {root} (split={split})")


def write_horizonnet(samples: Sequence[LayoutSample], out_dir: str | Path, width: int, ext: str = ".png") -> int:
    """Write samples in HorizonNet format (``out_dir/img``, ``out_dir/label_cor``); returns the count.

    The corners written are those of the visible floor
    (:func:`u2rle.geometry.visibility_polygon`), sorted left to right, so rooms with
    occluded walls are represented as the camera sees them. Coordinates carry three
    decimals; heights are implied by each sample's camera height, which the reader
    must be given (``camera_height`` option).
    """
    width = check_width(width)
    height = width // 2
    out = Path(out_dir)
    (out / "img").mkdir(parents=True, exist_ok=True)
    (out / "label_cor").mkdir(parents=True, exist_ok=True)
    count = 0
    for s in samples:
        vis = geometry.visibility_polygon(s.polygon_m, s.occluders_m)
        lon = geometry.xy_to_lon(vis)
        dist = np.linalg.norm(vis, axis=1)
        x = np.mod(geometry.lon_to_col(lon, width) + 0.5, width) - 0.5
        y_floor = geometry.lat_to_row(geometry.depth_to_floor_lat(dist, s.camera_height_m), height)
        y_ceil = geometry.lat_to_row(geometry.depth_to_ceil_lat(dist, s.camera_height_m, s.ceiling_height_m), height)
        order = np.argsort(x, kind="stable")
        lines = []
        for i in order:
            lines.append(f"{x[i]:.3f} {y_ceil[i]:.3f}")
            lines.append(f"{x[i]:.3f} {y_floor[i]:.3f}")
        name = s.name or f"sample_{count:06d}"
        img = s.load_image(width)
        if not cv2.imwrite(str(out / "img" / f"{name}{ext}"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{out / 'img' / (name + ext)}: could not write image")
        (out / "label_cor" / f"{name}.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        count += 1
    return count
