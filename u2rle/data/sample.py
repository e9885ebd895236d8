"""The one sample type every dataset yields, and panorama image I/O.

A :class:`LayoutSample` is a room seen from one panorama: the image (on disk or made on
demand) and its exact layout in metres. Per-column training targets come from the
layout through :mod:`u2rle.geometry`, so every dataset shares one definition of them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from u2rle import geometry

__all__ = ["LayoutSample", "read_panorama", "decode_panorama", "resize_panorama", "check_width"]


def check_width(width: int) -> int:
    """Validate a panorama width: a positive multiple of 32 (height = width / 2)."""
    if not isinstance(width, (int, np.integer)) or width <= 0 or width % 32:
        raise ValueError(f"panorama width must be a positive multiple of 32, got {width!r}")
    return int(width)


def read_panorama(path: str | Path) -> np.ndarray:
    """Read a 2:1 equirectangular panorama as uint8 RGB ``(H, 2H, 3)``.

    Accepts JPEG/PNG (anything OpenCV reads), 8- or 16-bit, grey, RGB or RGBA (alpha is
    dropped). Raises ``ValueError`` naming the file when it cannot be read or is not 2:1.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such image file")
    return _panorama_rgb(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), str(path))


def decode_panorama(data: bytes, where: str = "image") -> np.ndarray:
    """:func:`read_panorama` of encoded image bytes (JPEG/PNG...); errors name ``where``."""
    buf = np.frombuffer(data, np.uint8)
    return _panorama_rgb(cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None, where)


def _panorama_rgb(img: np.ndarray | None, where: str) -> np.ndarray:
    if img is None or img.size == 0:
        raise ValueError(f"{where}: not a readable image (corrupt or unsupported format)")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif img.dtype in (np.float32, np.float64):
        img = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ValueError(f"{where}: unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 1:
        img = cv2.cvtColor(img[..., 0], cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h, w = img.shape[:2]
    if w != 2 * h:
        raise ValueError(f"{where}: not an equirectangular panorama: {w}x{h} is not 2:1")
    return img


def resize_panorama(img: np.ndarray, width: int) -> np.ndarray:
    """Resize a ``(H, 2H, C)`` panorama to ``(width/2, width, C)`` (area filter down, linear up)."""
    width = check_width(width)
    if img.shape[1] == width:
        return img
    interp = cv2.INTER_AREA if img.shape[1] > width else cv2.INTER_LINEAR
    return cv2.resize(img, (width, width // 2), interpolation=interp)


@dataclass(frozen=True, eq=False)
class LayoutSample:
    """A panorama and its room layout.

    Attributes:
        image_path: the image file, or ``None`` when ``render`` makes it on demand.
        camera_height_m: camera height above the floor (metres).
        ceiling_height_m: floor-to-ceiling height (metres).
        polygon_m: ``(N, 2)`` floor polygon in metres, camera at the origin, in the frame
            of :mod:`u2rle.geometry` (the image centre looks along +y).
        occluders_m: extra closed polygons that hide walls behind them (ZInD ``internal``).
        name: a stable identifier (used for caching and reports).
        render: for in-memory datasets, a picklable callable ``width -> uint8 image``.
        meta: free-form provenance (home, room, pano id, room type, ...).
    """

    image_path: Path | None
    camera_height_m: float
    ceiling_height_m: float
    polygon_m: np.ndarray
    occluders_m: tuple[np.ndarray, ...] = ()
    name: str = ""
    render: Callable[[int], np.ndarray] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def load_image(self, width: int) -> np.ndarray:
        """The panorama as uint8 RGB ``(width/2, width, 3)``."""
        width = check_width(width)
        if self.render is not None:
            img = self.render(width)
        elif self.image_path is not None:
            img = read_panorama(self.image_path)
        else:
            raise ValueError(f"sample {self.name!r} has neither an image file nor a renderer")
        return resize_panorama(img, width)

    def columns(self, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-column ``(floor_lat, ceil_lat, depth_m)``, each ``(width,)`` float64.

        Latitudes in radians, positive up, at the column centres of
        :func:`u2rle.geometry.column_lons`; depth is the horizontal wall distance (m).
        """
        return geometry.polygon_columns(
            self.polygon_m, check_width(width), self.camera_height_m, self.ceiling_height_m, self.occluders_m
        )

    def corner_columns(self, width: int) -> np.ndarray:
        """Continuous column coordinates of the visible wall-wall corners, ``(K,)``."""
        return geometry.visible_corner_columns(self.polygon_m, check_width(width), self.occluders_m)

    @property
    def area_m2(self) -> float:
        """Floor area of the polygon in square metres."""
        return abs(geometry.polygon_area(self.polygon_m))


def describe(samples: Sequence[LayoutSample]) -> str:
    """One line summarising a dataset: count and skip statistics when known."""
    skipped = getattr(samples, "skipped", None)
    text = f"{len(samples)} samples"
    if skipped:
        text += " (skipped: " + ", ".join(f"{k}={v}" for k, v in sorted(skipped.items())) + ")"
    return text
