"""Camera and photometric realism for panoramas (image only: the layout never changes).

:func:`photometric` draws, from one generator, what real 360° capture does to a picture:

- exposure (``2^EV``, EV uniform in ``exposure``) and white balance (per-channel gains,
  log-normal with ``white_balance`` std), applied in linear light (gamma 2.2) through one
  lookup table per channel, so bright windows clip as they do in real captures;
- stitching: the panorama is ``shots`` lens images side by side (2, 3, 4 or 6); each
  has its own small gain (``seam_gain`` std), so a brightness step shows at every seam,
  and its own vignetting (a quadratic fall-off towards the shot's left and right edges,
  strength uniform in ``vignetting``);
- the tripod seen at the nadir: a dark, soft disc over the bottom rows (latitude below
  ``-90 + r`` degrees, ``r`` in ``nadir_deg``), drawn with probability ``nadir``;
- lens blur (Gaussian, sigma in ``blur`` pixels at 1024 wide), sensor noise (std in
  ``noise`` 8-bit levels, from a cached noise image at a random offset) and JPEG
  compression (quality in ``jpeg``, probability ``p_jpeg``).

Camera tilt is **not** simulated: ZInD and HorizonNet panoramas are gravity-aligned
(upright-rectified) before annotation, and every per-column target of this project
assumes vertical walls are image columns. A tilted render would need targets that are
no longer one latitude per column; the upright convention is kept instead.

All in uint8 RGB ``(H, 2H, 3)``; a few milliseconds at 512x1024 on one core.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from u2rle import geometry

__all__ = ["PhotometricConfig", "photometric", "REAL_IMAGES"]


@dataclass(frozen=True)
class PhotometricConfig:
    """Ranges of the photometric model (see the module docstring). ``p``: chance to apply at all."""

    p: float = 1.0
    exposure: tuple[float, float] = (-0.6, 0.5)
    white_balance: float = 0.05
    shots: tuple[int, ...] = (2, 3, 4, 6)
    seam_gain: float = 0.03
    vignetting: tuple[float, float] = (0.0, 0.25)
    nadir: float = 0.6
    nadir_deg: tuple[float, float] = (6.0, 14.0)
    blur: tuple[float, float] = (0.0, 1.0)
    noise: tuple[float, float] = (0.5, 4.0)
    jpeg: tuple[int, int] = (55, 95)
    p_jpeg: float = 0.8

    def __post_init__(self) -> None:
        for name in ("exposure", "vignetting", "nadir_deg", "blur", "noise", "jpeg"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"photometric {name}: low {lo} above high {hi}")
        for name in ("p", "nadir", "p_jpeg"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"photometric {name} must be a probability, got {getattr(self, name)}")


# Real training images already went through a camera: a milder draw, no second tripod.
REAL_IMAGES = PhotometricConfig(p=0.8, exposure=(-0.4, 0.4), white_balance=0.03, seam_gain=0.02,
                                vignetting=(0.0, 0.15), nadir=0.0, blur=(0.0, 0.7), noise=(0.0, 3.0),
                                jpeg=(60, 95), p_jpeg=0.5)

_NOISE_STD = 32.0


@lru_cache(maxsize=4)
def _noise(width: int) -> np.ndarray:
    rng = np.random.default_rng([4242, width])
    h = width // 2
    n = rng.standard_normal((h + 32, width + 32, 3), dtype=np.float32) * _NOISE_STD + 128.0
    out = np.clip(n, 0, 255).astype(np.uint8)
    out.setflags(write=False)
    return out


def _lut(gain: float) -> np.ndarray:
    x = np.arange(256, dtype=np.float64) / 255.0
    return np.clip(255.0 * np.clip(x**2.2 * gain, 0.0, 1.0) ** (1 / 2.2) + 0.5, 0, 255).astype(np.uint8)


def photometric(image: np.ndarray, rng: np.random.Generator, cfg: PhotometricConfig = PhotometricConfig()
                ) -> np.ndarray:
    """A random draw of the camera model on a uint8 RGB panorama ``(H, 2H, 3)``; same shape and dtype.

    The draws are taken from ``rng`` in a fixed order (one seed, one result).
    """
    h, w = image.shape[:2]
    if image.dtype != np.uint8 or image.ndim != 3 or w != 2 * h:
        raise ValueError(f"photometric: expected a uint8 (H, 2H, 3) panorama, got {image.dtype} {image.shape}")
    apply = rng.random() < cfg.p
    ev = rng.uniform(*cfg.exposure)
    wb = np.exp(rng.normal(0.0, cfg.white_balance, 3))
    shots = int(rng.choice(cfg.shots))
    phase = rng.random()
    gains = 1.0 + rng.normal(0.0, cfg.seam_gain, shots)
    vig = rng.uniform(*cfg.vignetting)
    nadir = rng.random() < cfg.nadir
    nadir_r = rng.uniform(*cfg.nadir_deg)
    nadir_grey = rng.uniform(15.0, 60.0)
    blur = rng.uniform(*cfg.blur) * w / 1024.0
    noise = rng.uniform(*cfg.noise)
    noise_off = rng.integers(0, 32, 2)
    jpeg = int(rng.integers(cfg.jpeg[0], cfg.jpeg[1] + 1)) if rng.random() < cfg.p_jpeg else 0
    if not apply:
        return image.copy()

    # exposure and white balance in linear light, one table per channel (saturates like a sensor)
    g = 2.0**ev * wb
    img = cv2.merge([cv2.LUT(image[..., c], _lut(float(g[c]))) for c in range(3)])
    # stitching: per-shot gain and vignetting, as one per-column factor
    t = (np.arange(w) + 0.5) / w * shots + phase * shots
    shot = np.floor(t).astype(int) % shots
    x = (t - np.floor(t)) * 2.0 - 1.0  # -1..1 across each shot
    col = (gains[shot] * (1.0 - vig * x**2)).astype(np.float32)
    if np.any(np.abs(col - 1.0) > 1e-3):
        img = cv2.multiply(img, np.broadcast_to(col[None, :, None], img.shape).astype(np.float32),
                           dtype=cv2.CV_8U)
    if nadir:
        lat = np.degrees(geometry.row_to_lat(np.arange(h), h))
        edge = -90.0 + nadir_r
        r0 = int(np.searchsorted(-lat, -(edge + 1.5)))
        if r0 < h:
            a = np.clip((edge + 1.5 - lat[r0:]) / 3.0, 0.0, 1.0).astype(np.float32)[:, None, None]
            img[r0:] = (img[r0:] * (1.0 - 0.9 * a) + nadir_grey * 0.9 * a).astype(np.uint8)
    if blur >= 0.25:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    if noise > 0.05:
        n = _noise(w)
        alpha = noise / _NOISE_STD
        oy, ox = int(noise_off[0]), int(noise_off[1])
        img = cv2.addWeighted(img, 1.0, n[oy:oy + h, ox:ox + w], alpha, -128.0 * alpha)
    if jpeg:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg])
        if ok:
            img = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return img
