"""Procedural texture patterns for the synthetic renderer.

Every pattern is a small, periodic, grey-level ``float32`` image made once per process
from a fixed seed (so every process gets the same pixels) and cached. The renderer
colours, scales and tiles them into a per-room texture atlas; nothing here touches a
panorama pixel.

Densities: floor and wall patterns are drawn at :data:`PATTERN_PX_PER_M` texels per
metre, so a pattern of ``S`` texels covers ``S / PATTERN_PX_PER_M`` metres.
"""

from __future__ import annotations

from functools import cache

import cv2
import numpy as np

__all__ = [
    "PATTERN_PX_PER_M",
    "pattern",
    "PATTERNS",
    "fft_noise",
    "door_image",
    "window_image",
    "tile_to",
]

PATTERN_PX_PER_M = 128.0
_SEED = 20240611  # fixed: the patterns are part of the renderer, not of a sample


def fft_noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    beta: float = 1.5,
    aniso: tuple[float, float] = (1.0, 1.0),
    cutoff: float | None = None,
) -> np.ndarray:
    """Periodic ``1/f^beta`` noise of ``shape`` (rows, cols), zero mean, unit std, float32.

    ``aniso = (ay, ax)`` scales the frequencies per axis (``ax > ay`` stretches the noise
    along x, like wood grain); ``cutoff`` (cycles per texel) applies a Gaussian low-pass.
    """
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None] * aniso[0]
    fx = np.fft.rfftfreq(w)[None, :] * aniso[1]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    amp = f ** (-beta)
    if cutoff is not None:
        amp = amp * np.exp(-((f / cutoff) ** 2))
    amp[0, 0] = 0.0
    spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
    n = np.fft.irfft2(spec, s=shape)
    n = (n - n.mean()) / max(float(n.std()), 1e-12)
    return n.astype(np.float32)


def _wrap_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur of a periodic image (wrap-around borders)."""
    p = int(np.ceil(3 * sigma)) + 1
    big = cv2.copyMakeBorder(img, p, p, p, p, cv2.BORDER_WRAP)
    return cv2.GaussianBlur(big, (0, 0), sigma)[p:-p, p:-p]


def _wood_planks(rng: np.random.Generator, size: int = 512, plank_px: int = 16) -> np.ndarray:
    """Staggered planks along x (4 m tile, 12.5 cm planks), grain, seams; values ~[0, 1]."""
    grain = fft_noise(rng, (size, size), beta=1.2, aniso=(1.0, 12.0), cutoff=0.25)
    fine = fft_noise(rng, (size, size), beta=0.6, aniso=(1.0, 6.0), cutoff=0.45)
    rows = size // plank_px
    out = np.empty((size, size), np.float32)
    xs = np.arange(size)
    for j in range(rows):  # one loop per plank row of the tile (precomputation, not per pixel)
        # random plank lengths (0.6 to 1.8 m) that sum to the tile width: periodic
        cuts = [0]
        while cuts[-1] < size:
            cuts.append(cuts[-1] + int(rng.integers(77, 230)))
        cuts = np.array(cuts[:-1] + [size]) if size - cuts[-2] > 40 else np.array(cuts[:-2] + [size])
        shift = int(rng.integers(0, size))
        pid = np.searchsorted(cuts, (xs + shift) % size, side="right") - 1  # plank id per column
        n_planks = len(cuts)
        bright = rng.normal(0.0, 0.05, n_planks).astype(np.float32)
        gshift = rng.integers(0, size, (n_planks, 2))
        y0, y1 = j * plank_px, (j + 1) * plank_px
        yy = np.arange(y0, y1)[:, None]
        gy = (yy + gshift[pid, 0][None, :]) % size
        gx = (xs[None, :] + gshift[pid, 1][None, :]) % size
        band = 0.5 + bright[pid][None, :] + 0.13 * grain[gy, gx] + 0.05 * fine[gy, gx]
        # seams: a dark line at the plank row edge and at the plank ends
        band[0, :] -= 0.22
        band[-1, :] -= 0.06
        ends = np.flatnonzero(np.diff(pid) != 0) + 1
        band[:, ends] -= 0.2
        band[:, (ends - 1) % size] -= 0.06
        out[y0:y1] = band
    return _wrap_blur(out, 0.5)


def _carpet(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Carpet pile: fine speckle plus soft mottling (2 m tile)."""
    speckle = _wrap_blur(rng.standard_normal((size, size)).astype(np.float32), 0.7)
    mottle = fft_noise(rng, (size, size), beta=1.8)
    out = 0.5 + 0.08 * speckle / speckle.std() + 0.05 * mottle
    return out.astype(np.float32)


def _tiles(rng: np.random.Generator, size: int = 512, n_tiles: int = 8) -> np.ndarray:
    """Square tiles with grout lines and per-tile tone (4 m tile, 50 cm tiles)."""
    t = size // n_tiles
    marble = fft_noise(rng, (size, size), beta=1.6)
    tone = rng.normal(0.0, 0.04, (n_tiles, n_tiles)).astype(np.float32)
    idx = np.arange(size) // t
    out = 0.55 + tone[idx[:, None], idx[None, :]] + 0.05 * marble
    grout = np.zeros(size, bool)
    grout[(np.arange(size) % t) < 2] = True
    out[grout, :] = 0.25
    out[:, grout] = 0.25
    return _wrap_blur(out.astype(np.float32), 0.6)


def _plaster(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Painted plaster: slight unevenness and orange-peel grain, zero mean."""
    low = fft_noise(rng, (size, size), beta=2.0)
    peel = _wrap_blur(rng.standard_normal((size, size)).astype(np.float32), 0.8)
    return (0.6 * low + 0.4 * peel / peel.std()).astype(np.float32)


def _grain(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Wood grain for doors and furniture, along x, zero mean."""
    return fft_noise(rng, (size, size), beta=1.3, aniso=(1.0, 14.0), cutoff=0.3)


def _outdoor(rng: np.random.Generator, size: tuple[int, int] = (128, 256)) -> np.ndarray:
    """A bright, blurred view out of a window: sky, greenery, a lawn; ``(H, W, 3)`` RGB in [0, 1]."""
    h, w = size
    v = np.linspace(0.0, 1.0, h, dtype=np.float32)[:, None]
    sky = np.stack([0.86 + 0.1 * v, 0.9 + 0.07 * v, 0.97 + 0.0 * v], -1) * np.ones((1, w, 1), np.float32)
    tree = fft_noise(rng, (h, w), beta=1.7)
    horizon = 0.45 + 0.12 * fft_noise(rng, (1, w), beta=1.5)
    tree_mask = np.clip((v - horizon + 0.15 * tree) * 8.0, 0, 1)[..., None]
    green = np.stack([0.42 + 0.1 * tree, 0.55 + 0.1 * tree, 0.35 + 0.05 * tree], -1)
    lawn_mask = np.clip((v - 0.8) * 12.0, 0, 1)[..., None]
    lawn = np.array([0.55, 0.68, 0.4], np.float32)
    img = sky * (1 - tree_mask) + green * tree_mask
    img = img * (1 - lawn_mask) + lawn * lawn_mask
    return np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 1).astype(np.float32)


_MAKERS = {
    "wood": _wood_planks,
    "carpet": _carpet,
    "tile": _tiles,
    "plaster": _plaster,
    "grain": _grain,
    "outdoor": _outdoor,
}
PATTERNS = tuple(_MAKERS)


@cache
def pattern(name: str) -> np.ndarray:
    """The cached grey-level pattern ``name`` (one of :data:`PATTERNS`); read-only."""
    if name not in _MAKERS:
        raise ValueError(f"unknown pattern {name!r}; choose one of {', '.join(PATTERNS)}")
    rng = np.random.default_rng([_SEED, PATTERNS.index(name)])
    img = _MAKERS[name](rng)
    img.setflags(write=False)
    return img


def tile_to(tile: np.ndarray, shape: tuple[int, int], offset: tuple[int, int] = (0, 0)) -> np.ndarray:
    """Repeat a periodic ``tile`` to cover ``shape`` (rows, cols), starting at ``offset``."""
    th, tw = tile.shape[:2]
    oy, ox = offset[0] % th, offset[1] % tw
    ny = -(-(shape[0] + oy) // th)
    nx = -(-(shape[1] + ox) // tw)
    return cv2.repeat(np.ascontiguousarray(tile), ny, nx)[oy : oy + shape[0], ox : ox + shape[1]]


def door_image(h: int, w: int, panels: int, rng_values: np.ndarray) -> np.ndarray:
    """Grey-level shading of a panel door with its casing, ``(h, w)`` float32 around 1.

    ``panels``: 0 (flat), 2 or 4 (rows of raised panels, two columns when 4).
    ``rng_values``: 4 numbers in [0, 1) that place the handle and vary the bevels.
    """
    img = np.ones((h, w), np.float32)
    casing = max(2, int(round(0.07 * w)))
    # casing (the frame): slightly brighter, with a dark gap line inside it
    img[:, :casing] = 1.06
    img[:, w - casing :] = 1.06
    img[:casing, :] = 1.08
    img[:, casing : casing + 1] = 0.7
    img[:, w - casing - 1 : w - casing] = 0.7
    img[casing : casing + 1, casing : w - casing] = 0.7
    iw = w - 2 * casing
    ih = h - casing
    if panels and iw > 12 and ih > 30:
        cols = 2 if panels >= 4 else 1
        rows = 2
        mx = max(2, iw // 7)
        my = max(2, ih // 12)
        pw = (iw - (cols + 1) * mx) // cols
        ph_top = int((ih - (rows + 1) * my) * (0.42 + 0.08 * rng_values[2]))
        ph_bot = ih - (rows + 1) * my - ph_top
        y = casing + my
        for ph in (ph_top, ph_bot):
            x = casing + mx
            for _ in range(cols):
                if pw > 2 and ph > 2:
                    img[y : y + ph, x : x + pw] *= 0.93
                    img[y : y + 1, x : x + pw] *= 0.72  # top bevel in shadow
                    img[y : y + ph, x : x + 1] *= 0.8
                    img[y + ph - 1 : y + ph, x : x + pw] *= 1.12  # lit bottom bevel
                    img[y : y + ph, x + pw - 1 : x + pw] *= 1.06
                x += pw + mx
            y += ph + my
    # handle
    hx = casing + int(iw * (0.84 if rng_values[0] < 0.5 else 0.1))
    hy = casing + int(ih * 0.5)
    r = max(1, int(round(w * 0.025)))
    cv2.circle(img, (hx, hy), r, 0.45, -1)
    return img


def window_image(
    h: int,
    w: int,
    frame_px: int,
    mullions: tuple[int, int],
    offset: tuple[int, int],
    frame_rgb: np.ndarray,
    brightness: float,
    haze: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A bright window with frame and mullions: ``(h, w, 3)`` RGB float32 and a frame mask.

    ``mullions = (n_vertical, n_horizontal)`` inner bars; ``offset`` picks the view;
    ``haze`` in [0, 1] washes the view out towards white (indoor exposure blows windows
    out). The ``(h, w)`` bool mask marks the frame and bars (lit by the room, not the sky).
    """
    view = pattern("outdoor")
    vy = offset[0] % max(1, view.shape[0] // 3)
    vx = offset[1] % view.shape[1]
    src = np.roll(view, -vx, axis=1)[vy:]
    img = cv2.resize(np.ascontiguousarray(src), (w, h), interpolation=cv2.INTER_LINEAR)
    img = (img * (1.0 - haze) + haze) * brightness
    f = max(1, frame_px)
    bar = max(1, f // 2)
    mask = np.zeros((h, w), bool)
    mask[:f, :] = mask[h - f :, :] = True
    mask[:, :f] = mask[:, w - f :] = True
    nv, nh = mullions
    for k in range(1, nv + 1):
        x = int(round(k * w / (nv + 1)))
        mask[:, max(0, x - bar // 2) : x + (bar + 1) // 2] = True
    for k in range(1, nh + 1):
        y = int(round(k * h / (nh + 1)))
        mask[max(0, y - bar // 2) : y + (bar + 1) // 2, :] = True
    img[mask] = frame_rgb.astype(np.float32)
    # the inner reveal: a darker line inside the frame, top and left
    img[f : f + 1, f : w - f] *= 0.8
    img[f : h - f, f : f + 1] *= 0.85
    return img, mask
