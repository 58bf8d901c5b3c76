"""Safe image intake: format sniffing, header-only size checks before decoding (no decompression bombs).

Only JPEG and PNG are accepted. The width and height are read from the file header (PNG ``IHDR``,
JPEG ``SOFn``) and checked against :class:`ImageLimits` *before* any pixel is decoded; the decoded array
must then have exactly those dimensions. Pixels are returned in file order (EXIF orientation is **not**
applied: intrinsics describe the stored pixel grid).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ImageRejectedError

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@dataclass(frozen=True)
class ImageLimits:
    """What an accepted image may be.

    Attributes:
        max_bytes: largest encoded file.
        max_pixels: largest width * height.
        max_side: largest width or height.
        formats: accepted formats (subset of ``("jpeg", "png")``).
    """

    max_bytes: int = 40 * 1024 * 1024
    max_pixels: int = 40_000_000
    max_side: int = 16384
    formats: tuple[str, ...] = ("jpeg", "png")

    def __post_init__(self) -> None:
        bad = set(self.formats) - {"jpeg", "png"}
        if bad:
            raise ValueError(f"unsupported formats in ImageLimits: {sorted(bad)}")
        if self.max_bytes <= 0 or self.max_pixels <= 0 or self.max_side <= 0:
            raise ValueError("ImageLimits must be positive")


@dataclass(frozen=True)
class ImageInfo:
    """Header facts of an encoded image: ``format`` (``jpeg``|``png``), ``width``, ``height`` in pixels."""

    format: str
    width: int
    height: int


def sniff_format(data: bytes) -> str | None:
    """``"jpeg"``, ``"png"`` or None from the magic bytes."""
    if data[:8] == _PNG_SIG:
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    return None


def _png_size(data: bytes) -> tuple[int, int]:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ImageRejectedError("PNG without a valid IHDR header", "corrupt_image")
    w, h = struct.unpack(">II", data[16:24])
    return int(w), int(h)


def _jpeg_size(data: bytes) -> tuple[int, int]:
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ImageRejectedError(f"JPEG marker expected at byte {i}", "corrupt_image")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        seg_len = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if seg_len < 2:
            raise ImageRejectedError("JPEG segment with invalid length", "corrupt_image")
        if marker in _JPEG_SOF:
            if i + 9 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(w), int(h)
        if marker == 0xD9:
            break
        i += 2 + seg_len
    raise ImageRejectedError("JPEG without a frame header (SOF)", "corrupt_image")


def inspect_image(data: bytes, limits: ImageLimits | None = None) -> ImageInfo:
    """Format and size from the header only; raises :class:`ImageRejectedError` when outside ``limits``."""
    limits = limits or ImageLimits()
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ImageRejectedError(f"image must be bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) == 0:
        raise ImageRejectedError("image is empty", "empty_image")
    if len(data) > limits.max_bytes:
        raise ImageRejectedError(f"image is {len(data)} bytes, limit {limits.max_bytes}", "image_too_large")
    fmt = sniff_format(data)
    if fmt is None or fmt not in limits.formats:
        raise ImageRejectedError(
            f"unsupported image format (accepted: {', '.join(limits.formats)}; detected by magic bytes)",
            "unsupported_image_format",
        )
    w, h = _png_size(data) if fmt == "png" else _jpeg_size(data)
    if w <= 0 or h <= 0:
        raise ImageRejectedError(f"image header says {w}x{h}", "corrupt_image")
    if w > limits.max_side or h > limits.max_side:
        raise ImageRejectedError(f"image is {w}x{h}, limit {limits.max_side} px per side", "image_too_large")
    if w * h > limits.max_pixels:
        raise ImageRejectedError(f"image has {w * h} pixels, limit {limits.max_pixels}", "image_too_large")
    return ImageInfo(fmt, w, h)


def decode_image(data: bytes, limits: ImageLimits | None = None) -> np.ndarray:
    """Decode after :func:`inspect_image`.

    Returns:
        (H, W) uint8 grey or (H, W, 3) uint8 RGB (alpha dropped, 16-bit scaled to 8-bit).
    """
    info = inspect_image(data, limits)
    buf = np.frombuffer(bytes(data), dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise ImageRejectedError(f"{info.format} image could not be decoded", "corrupt_image")
    if img.shape[0] != info.height or img.shape[1] != info.width:
        raise ImageRejectedError(
            f"decoded size {img.shape[1]}x{img.shape[0]} differs from header {info.width}x{info.height}",
            "corrupt_image",
        )
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise ImageRejectedError(f"unsupported pixel type {img.dtype}", "unsupported_image_format")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 4:
            img = np.ascontiguousarray(img[:, :, 2::-1])
        elif img.shape[2] == 3:
            img = np.ascontiguousarray(img[:, :, ::-1])
        else:
            raise ImageRejectedError(f"unsupported channel count {img.shape[2]}", "unsupported_image_format")
    return img
