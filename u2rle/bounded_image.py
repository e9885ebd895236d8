"""Panoramas read with a pixel limit: the size comes from the header, before any decoding.

    from u2rle.bounded_image import read_panorama_bounded, decode_panorama_bounded
    img = read_panorama_bounded("room.jpg", max_pixels=100_000_000)   # (H, 2H, 3) uint8 RGB

A small file can describe a huge image (a 1.3 MB PNG of 30000x15000 pixels decodes to
1.35 GB). :func:`image_size` reads the width and height from the header (Pillow, lazily,
or the few bytes of a WebP header) and decodes nothing; an image within ``max_pixels`` is
then decoded as :func:`u2rle.data.sample.read_panorama` does. Beyond the limit, a JPEG is
decoded reduced by 2, 4 or 8 (libjpeg scales while it decodes, so the full-size pixels
never exist) when that brings it within the limit; any other image is refused with
:class:`ImageTooLarge`, whose message names the image, its size and the limit. Peak memory
for one image is thus bounded by the limit: about ``max_pixels x`` (bytes per decoded
pixel + 3 for the RGB copy), 0.6 GB for 8-bit RGB at the default.

The limit: the ``max_pixels`` argument, else ``$U2RLE_MAX_PIXELS``, else
:data:`DEFAULT_MAX_PIXELS` (100 MP: the largest 360-degree cameras give about 12000x6000,
72 MP).
"""

from __future__ import annotations

import io
import logging
import os
import struct
from pathlib import Path

import cv2
import numpy as np

from u2rle.data.sample import decode_panorama, read_panorama

__all__ = ["DEFAULT_MAX_PIXELS", "MAX_PIXELS_ENV", "ImageTooLarge", "image_size", "max_pixels_setting",
           "parse_pixel_count", "read_panorama_bounded", "decode_panorama_bounded"]

log = logging.getLogger(__name__)

DEFAULT_MAX_PIXELS = 100_000_000  # pixels (width x height); 12000x6000 cameras (72 MP) fit
MAX_PIXELS_ENV = "U2RLE_MAX_PIXELS"
JPEG_REDUCTIONS = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}
# how to set the limit, appended to the refusal; callers with other settings pass their own
DEFAULT_HINT = f"--max-pixels N or ${MAX_PIXELS_ENV} raises it"


class ImageTooLarge(ValueError):
    """An image beyond the pixel limit (a ``ValueError``: callers report it like a bad file)."""

    def __init__(self, where: str, width: int, height: int, max_pixels: int, hint: str = DEFAULT_HINT) -> None:
        self.width, self.height, self.max_pixels = width, height, max_pixels
        super().__init__(f"{where}: image of {width}x{height} pixels ({width * height / 1e6:.1f} MP) is beyond "
                         f"the limit of {max_pixels} pixels ({max_pixels / 1e6:.1f} MP); {hint}")


def parse_pixel_count(text: str | int) -> int:
    """A positive pixel count from ``100000000``, ``1e8`` or ``100_000_000``."""
    try:
        value = float(str(text).replace("_", ""))
    except ValueError:
        raise ValueError(f"pixel limit must be a number of pixels, got {text!r}") from None
    if not (value >= 1 and value == int(value)):
        raise ValueError(f"pixel limit must be a positive whole number of pixels, got {text!r}")
    return int(value)


def max_pixels_setting(max_pixels: int | str | None = None) -> int:
    """The pixel limit: ``max_pixels``, else ``$U2RLE_MAX_PIXELS``, else :data:`DEFAULT_MAX_PIXELS`."""
    if max_pixels is not None:
        return parse_pixel_count(max_pixels)
    env = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if env:
        try:
            return parse_pixel_count(env)
        except ValueError as exc:
            raise ValueError(f"${MAX_PIXELS_ENV}: {exc}") from None
    return DEFAULT_MAX_PIXELS


# --------------------------------------------------------------------------------------
# Headers
# --------------------------------------------------------------------------------------
def _webp_size(head: bytes) -> tuple[int, int] | None:
    """Canvas size from a WebP file's first 30 bytes (VP8X, lossless VP8L or lossy VP8)."""
    if len(head) < 30 or head[:4] != b"RIFF" or head[8:12] != b"WEBP":
        return None
    chunk = head[12:16]
    if chunk == b"VP8X":  # 24-bit little-endian width-1, height-1
        return 1 + int.from_bytes(head[24:27], "little"), 1 + int.from_bytes(head[27:30], "little")
    if chunk == b"VP8L" and head[20] == 0x2F:  # 14 bits width-1, 14 bits height-1
        bits = int.from_bytes(head[21:25], "little")
        return 1 + (bits & 0x3FFF), 1 + ((bits >> 14) & 0x3FFF)
    if chunk == b"VP8 " and head[23:26] == b"\x9d\x01\x2a":  # key frame start code, then 14-bit sizes
        w, h = struct.unpack("<HH", head[26:30])
        return w & 0x3FFF, h & 0x3FFF
    return None


def _pillow_size(fp: io.BufferedIOBase | io.BytesIO, head: bytes) -> tuple[int, int, str]:
    """Size and format from Pillow's header parsers, decoding no pixel."""
    from PIL import BmpImagePlugin, Image, JpegImagePlugin, PngImagePlugin, TiffImagePlugin

    # The plugin classes parse the header only. ``Image.open`` would do the same, then refuse
    # anything beyond twice ``Image.MAX_IMAGE_PIXELS`` (179 MP) without telling its size, and
    # warn beyond 89 MP: the limit here is ours, so the common formats skip that check.
    for magic, cls, name in ((b"\x89PNG\r\n\x1a\n", PngImagePlugin.PngImageFile, "PNG"),
                             (b"\xff\xd8\xff", JpegImagePlugin.JpegImageFile, "JPEG"),
                             (b"II*\x00", TiffImagePlugin.TiffImageFile, "TIFF"),
                             (b"MM\x00*", TiffImagePlugin.TiffImageFile, "TIFF"),
                             (b"II+\x00", TiffImagePlugin.TiffImageFile, "TIFF"),
                             (b"MM\x00+", TiffImagePlugin.TiffImageFile, "TIFF"),
                             (b"BM", BmpImagePlugin.BmpImageFile, "BMP")):
        if head.startswith(magic):
            fp.seek(0)
            im = cls(fp)
            return im.size[0], im.size[1], name
    fp.seek(0)
    with Image.open(fp) as im:  # other formats Pillow knows (PPM, GIF, ...), with its own bomb check
        return im.size[0], im.size[1], str(im.format)


def image_size(source: str | Path | bytes, where: str | None = None) -> tuple[int, int, str]:
    """``(width, height, format)`` of an image file or encoded bytes, from its header alone.

    Raises ``ValueError`` naming ``where`` (default: the path, or ``"image"``) when the
    file does not exist or its header cannot be read.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        where = where or "image"
        fp: io.BufferedIOBase | io.BytesIO = io.BytesIO(source)
    else:
        path = Path(source)
        where = where or str(path)
        if not path.is_file():
            raise ValueError(f"{where}: no such image file")
        try:
            fp = open(path, "rb")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise ValueError(f"{where}: cannot open the image ({exc.strerror or exc})") from exc
    try:
        head = fp.read(32)
        if size := _webp_size(head):
            return size[0], size[1], "WEBP"
        return _pillow_size(fp, head)
    except Exception as exc:  # Pillow raises many kinds (SyntaxError, struct.error, its own errors...)
        raise ValueError(f"{where}: not a readable image (cannot read its size from the header: "
                         f"{type(exc).__name__}: {exc})") from exc
    finally:
        fp.close()


# --------------------------------------------------------------------------------------
# Decoding within the limit
# --------------------------------------------------------------------------------------
def _reduction(width: int, height: int, max_pixels: int) -> int | None:
    """The smallest JPEG reduction (2, 4, 8) that brings the image within ``max_pixels``."""
    for factor in JPEG_REDUCTIONS:
        if -(-width // factor) * -(-height // factor) <= max_pixels:
            return factor
    return None


def _reduced_jpeg(img: np.ndarray | None, where: str, factor: int) -> np.ndarray:
    """A reduced JPEG decode (BGR) as a 2:1 uint8 RGB panorama."""
    if img is None or img.size == 0:
        raise ValueError(f"{where}: not a readable image (corrupt or unsupported format)")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    h = img.shape[0]
    if img.shape[1] != 2 * h:  # ceil(W/f) and ceil(H/f) can miss 2:1 by a pixel
        img = cv2.resize(img, (2 * h, h), interpolation=cv2.INTER_AREA)
    log.info("%s: decoded at 1/%d (%dx%d) to stay within the pixel limit", where, factor, img.shape[1], h)
    return img


def _check(source: str | Path | bytes, where: str, max_pixels: int | None, hint: str) -> int | None:
    """``None`` to decode in full, or the JPEG reduction factor; raises beyond the limit."""
    limit = max_pixels_setting(max_pixels)
    width, height, fmt = image_size(source, where)
    if width * height <= limit:
        return None
    if width != 2 * height:  # the same refusal a full decode would give, without decoding
        raise ValueError(f"{where}: not an equirectangular panorama: {width}x{height} is not 2:1")
    factor = _reduction(width, height, limit) if fmt == "JPEG" else None
    if factor is None:
        raise ImageTooLarge(where, width, height, limit, hint)
    return factor


def read_panorama_bounded(path: str | Path, max_pixels: int | None = None, hint: str = DEFAULT_HINT) -> np.ndarray:
    """:func:`u2rle.data.sample.read_panorama` within a pixel limit (see the module docstring).

    Returns uint8 RGB ``(H, 2H, 3)``; raises ``ValueError`` naming the file (an
    :class:`ImageTooLarge` beyond the limit), ``hint`` ending that message.
    """
    factor = _check(path, str(path), max_pixels, hint)
    if factor is None:
        return read_panorama(path)
    flags = JPEG_REDUCTIONS[factor] | cv2.IMREAD_IGNORE_ORIENTATION  # as the full decode: pixels as stored
    return _reduced_jpeg(cv2.imread(str(path), flags), str(path), factor)


def decode_panorama_bounded(data: bytes, where: str = "image", max_pixels: int | None = None,
                            hint: str = DEFAULT_HINT) -> np.ndarray:
    """:func:`u2rle.data.sample.decode_panorama` of encoded bytes within a pixel limit."""
    factor = _check(data, where, max_pixels, hint)
    if factor is None:
        return decode_panorama(data, where)
    flags = JPEG_REDUCTIONS[factor] | cv2.IMREAD_IGNORE_ORIENTATION
    return _reduced_jpeg(cv2.imdecode(np.frombuffer(data, np.uint8), flags), where, factor)
