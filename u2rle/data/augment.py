"""Augmentation that keeps image and layout exactly consistent.

Every geometric augmentation acts on the panorama *and* on the floor polygon, and the
per-column targets are then recomputed from the transformed polygon by ray casting, so
they stay exact (no resampling of targets). Frame and angles: :mod:`u2rle.geometry`.

- flip: left-right mirror; longitude ``theta -> -theta``, polygon ``x -> -x``.
- roll: horizontal rotation by ``s`` columns; polygon rotated counter-clockwise by
  ``2 pi s / W``.
- luminance: gamma ``p ~ U(1, 2)``, inverted half of the time (HorizonNet); image only.
- photometric (off by default): the camera model of :mod:`u2rle.data.photometric`
  (exposure, white balance, seams, vignetting, blur, noise, JPEG), with the milder ranges
  for real images (:data:`u2rle.data.photometric.REAL_IMAGES`); image only.
- pano stretch: the room scaled by ``kx`` along the front/back axis (through the image
  centre, world ``y``) and ``kz`` along the left/right axis (world ``x``); camera height
  and ceiling fixed. The initial stage stretches both ways (``k ~ U(1, 2)``, inverted
  half of the time), the refinement stage outwards only (``k ~ U(1, 2.5)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from u2rle import geometry

__all__ = [
    "pano_stretch",
    "stretch_polygon",
    "flip_image",
    "flip_polygon",
    "roll_image",
    "roll_polygon",
    "gamma_image",
    "AugmentConfig",
    "augment",
]


def pano_stretch(image: np.ndarray, kx: float, kz: float, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Resample a panorama as if the room were scaled by ``kx`` and ``kz`` horizontally.

    Args:
        image: ``(H, W, C)`` or ``(H, W)`` panorama (uint8 RGB usually), ``W = 2H``.
        kx: scale along the front/back axis, the direction of the image centre
            (longitude 0, world ``+y``); the ``cos(u)`` component of METHOD.md's formula.
        kz: scale along the left/right axis (longitudes +-90 deg, world ``x``); the
            ``sin(u)`` component.
        interpolation: OpenCV interpolation flag (``cv2.INTER_NEAREST`` for label maps).

    Returns:
        The stretched panorama, same shape and dtype. A wall point at longitude ``u`` and
        latitude ``v`` moves to ``u' = atan2(kz sin u, kx cos u)``,
        ``tan v' = tan v / sqrt((kz sin u)^2 + (kx cos u)^2)``; the image is sampled with
        the inverse map. The matching layout is :func:`stretch_polygon`.
    """
    if kx <= 0 or kz <= 0:
        raise ValueError(f"stretch factors must be positive, got kx={kx}, kz={kz}")
    h, w = image.shape[:2]
    if w != 2 * h:
        raise ValueError(f"pano_stretch: image {w}x{h} is not a 2:1 panorama")
    if kx == 1 and kz == 1:
        return image.copy()
    u_out = geometry.column_lons(w)  # (W,)
    v_out = geometry.row_to_lat(np.arange(h), h)  # (H,)
    cos_u, sin_u = np.cos(u_out), np.sin(u_out)
    # inverse stretch: source longitude and the horizontal scale factor at that column
    u_src = np.arctan2(sin_u / kz, cos_u / kx)  # (W,)
    s = 1.0 / np.sqrt((cos_u / kx) ** 2 + (sin_u / kz) ** 2)  # (W,) == |(kx cos u, kz sin u)|
    v_src = np.arctan(np.tan(v_out)[:, None] * s[None, :])  # (H, W)
    pad = 2
    map_x = np.broadcast_to(np.mod(geometry.lon_to_col(u_src, w) + 0.5, w) - 0.5 + pad, (h, w))
    map_y = geometry.lat_to_row(v_src, h)
    padded = cv2.copyMakeBorder(image, 0, 0, pad, pad, cv2.BORDER_WRAP)
    out = cv2.remap(
        padded, map_x.astype(np.float32), map_y.astype(np.float32), interpolation, borderMode=cv2.BORDER_REPLICATE
    )
    return out.reshape(image.shape)


def stretch_polygon(polygon: np.ndarray, kx: float, kz: float) -> np.ndarray:
    """The layout matching :func:`pano_stretch`: ``(x, y) -> (kz x, kx y)``."""
    p = np.asarray(polygon, dtype=np.float64)
    return p * np.array([kz, kx])


def flip_image(image: np.ndarray) -> np.ndarray:
    """Left-right mirror. Column ``c`` goes to ``W - 1 - c`` (longitude negated)."""
    return np.ascontiguousarray(image[:, ::-1])


def flip_polygon(polygon: np.ndarray) -> np.ndarray:
    """Layout of :func:`flip_image`: ``x -> -x``, order reversed to stay counter-clockwise."""
    p = np.asarray(polygon, dtype=np.float64) * np.array([-1.0, 1.0])
    return p[::-1].copy()


def roll_image(image: np.ndarray, shift: int) -> np.ndarray:
    """Horizontal rotation: the content of column ``c`` moves to ``(c + shift) % W``."""
    return np.roll(image, int(shift), axis=1)


def roll_polygon(polygon: np.ndarray, shift: int, width: int) -> np.ndarray:
    """Layout of :func:`roll_image`: rotate counter-clockwise by ``2 pi shift / width``."""
    a = 2.0 * np.pi * shift / width
    c, s = np.cos(a), np.sin(a)
    rot = np.array([[c, -s], [s, c]])
    return np.asarray(polygon, dtype=np.float64) @ rot.T


def gamma_image(image: np.ndarray, gamma: float) -> np.ndarray:
    """Luminance change ``out = 255 * (in / 255) ** gamma`` on uint8 images (a lookup table)."""
    lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(image, lut)


@dataclass(frozen=True)
class AugmentConfig:
    """Which augmentations to draw and from which ranges.

    ``stretch``: ``"both"`` draws ``k ~ U(stretch_min, stretch_max)`` per axis and inverts
    it with probability 0.5 (the initial stage, HorizonNet's ``U(1, 2)``); ``"outward"``
    draws ``k ~ U(stretch_min, stretch_max)`` only (the refinement stage, ``U(1, 2.5)``);
    ``"none"`` disables it.
    """

    flip: bool = True
    roll: bool = True
    gamma: bool = True
    gamma_max: float = 2.0
    stretch: str = "both"
    stretch_min: float = 1.0
    stretch_max: float = 2.0
    photometric: bool = False

    def __post_init__(self) -> None:
        if self.stretch not in ("both", "outward", "none"):
            raise ValueError(f"stretch must be 'both', 'outward' or 'none', got {self.stretch!r}")
        if not (0 < self.stretch_min <= self.stretch_max):
            raise ValueError(
                "stretch range must satisfy 0 < stretch_min <= stretch_max, "
                f"got [{self.stretch_min}, {self.stretch_max}]"
            )
        if self.gamma_max < 1:
            raise ValueError(f"gamma_max must be >= 1, got {self.gamma_max}")

    @classmethod
    def for_stage(cls, stage: str, stretch_range: tuple[float, float] | None = None) -> AugmentConfig:
        """The paper's defaults: initial two-way ``U(1, 2)``, refinement outward ``U(1, 2.5)``."""
        if stage == "initial":
            lo, hi = stretch_range or (1.0, 2.0)
            return cls(stretch="both", stretch_min=lo, stretch_max=hi)
        if stage == "refine":
            lo, hi = stretch_range or (1.0, 2.5)
            return cls(stretch="outward", stretch_min=lo, stretch_max=hi)
        raise ValueError(f"unknown stage {stage!r}")


def augment(
    image: np.ndarray, polygon: np.ndarray, occluders: tuple[np.ndarray, ...], cfg: AugmentConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...], dict]:
    """Apply a random draw of ``cfg`` to an image and its layout.

    Returns ``(image, polygon, occluders, params)``; ``params`` records what was drawn.
    The draws are taken from ``rng`` in a fixed order, so one seed gives one result.
    """
    h, w = image.shape[:2]
    params: dict = {}
    polys = [np.asarray(polygon, dtype=np.float64), *[np.asarray(o, dtype=np.float64) for o in occluders]]

    draw_stretch = rng.uniform(cfg.stretch_min, cfg.stretch_max, size=2)
    invert = rng.random(2) < 0.5
    flip = bool(rng.random() < 0.5)
    shift = int(rng.integers(0, w))
    gamma = float(rng.uniform(1.0, cfg.gamma_max))
    gamma_invert = bool(rng.random() < 0.5)

    if cfg.stretch != "none":
        k = np.where(invert, 1.0 / draw_stretch, draw_stretch) if cfg.stretch == "both" else draw_stretch
        kx, kz = float(k[0]), float(k[1])
        image = pano_stretch(image, kx, kz)
        polys = [stretch_polygon(p, kx, kz) for p in polys]
        params.update(kx=kx, kz=kz)
    if cfg.flip and flip:
        image = flip_image(image)
        polys = [flip_polygon(p) for p in polys]
        params["flip"] = True
    if cfg.roll:
        image = roll_image(image, shift)
        polys = [roll_polygon(p, shift, w) for p in polys]
        params["roll"] = shift
    if cfg.gamma:
        g = 1.0 / gamma if gamma_invert else gamma
        image = gamma_image(image, g)
        params["gamma"] = g
    if cfg.photometric:  # drawn last, so the other draws do not depend on this switch
        from u2rle.data.photometric import REAL_IMAGES, photometric

        image = photometric(np.ascontiguousarray(image), rng, REAL_IMAGES)
        params["photometric"] = True
    return image, polys[0], tuple(polys[1:]), params
