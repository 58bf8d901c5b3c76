"""Safe image intake: format sniffing, header-only size checks before decoding (no decompression bombs).

Only JPEG and PNG are accepted. The width and height are read from the file header (PNG ``IHDR``,
JPEG ``SOFn``) and checked against :class:`ImageLimits` *before* any pixel is decoded; the decoded array
must then have exactly those dimensions. Pixels are returned in file order (EXIF orientation is **not**
applied: intrinsics describe the stored pixel grid).

Decoding cost is bounded from the header too: a JPEG's scans (``SOS`` markers, counted by walking the marker
segments and skipping the entropy-coded data between them) are at most ``ImageLimits.max_scans`` (a progressive
JPEG's decode time grows with pixels x scans: libjpeg's standard progression has 10 scans, a "scan bomb" repeats
one refinement scan thousands of times), and 16-bit PNGs are reduced to 8 bits by libpng row by row while they
are decoded (``IMREAD_COLOR`` / ``IMREAD_GRAYSCALE`` without ``IMREAD_ANYDEPTH``), never held at full depth.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ImageRejectedError

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_SOS = 0xDA
# The next marker after entropy-coded data: 0xFF followed by anything but 0x00 (a stuffed 0xFF byte), 0xFF (fill)
# or RST0-7 (restart markers sit inside a scan's data).
_JPEG_NEXT_MARKER = re.compile(rb"\xff[^\x00\xff\xd0-\xd7]")
_PNG_GREY_TYPES = {0, 4}  # IHDR colour types without colour (grey, grey + alpha)


@dataclass(frozen=True)
class ImageLimits:
    """What an accepted image may be.

    Attributes:
        max_bytes: largest encoded file.
        max_pixels: largest width * height.
        max_side: largest width or height.
        formats: accepted formats (subset of ``("jpeg", "png")``).
        max_scans: most scans (``SOS`` markers) of a JPEG file: 100 = ten times libjpeg's standard progressive
            script (a baseline JPEG has one scan per component group, a progressive one about 10).
    """

    max_bytes: int = 40 * 1024 * 1024
    max_pixels: int = 40_000_000
    max_side: int = 16384
    formats: tuple[str, ...] = ("jpeg", "png")
    max_scans: int = 100

    def __post_init__(self) -> None:
        bad = set(self.formats) - {"jpeg", "png"}
        if bad:
            raise ValueError(f"unsupported formats in ImageLimits: {sorted(bad)}")
        if self.max_bytes <= 0 or self.max_pixels <= 0 or self.max_side <= 0 or self.max_scans <= 0:
            raise ValueError("ImageLimits must be positive")


@dataclass(frozen=True)
class ImageInfo:
    """Header facts of an encoded image: ``format`` (``jpeg``|``png``), ``width``, ``height`` in pixels, whether
    it has colour (``grey`` False for PNG colour types 2/3/6 and JPEGs of 3-4 components), ``bit_depth`` per
    sample (PNG: 1-16; JPEG: 8 or 12) and ``scans`` (JPEG ``SOS`` markers; 1 for PNG)."""

    format: str
    width: int
    height: int
    grey: bool = False
    bit_depth: int = 8
    scans: int = 1


def sniff_format(data: bytes) -> str | None:
    """``"jpeg"``, ``"png"`` or None from the magic bytes."""
    if data[:8] == _PNG_SIG:
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    return None


def _png_header(data: bytes) -> ImageInfo:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise ImageRejectedError("PNG without a valid IHDR header", "corrupt_image")
    w, h = struct.unpack(">II", data[16:24])
    return ImageInfo("png", int(w), int(h), grey=data[25] in _PNG_GREY_TYPES, bit_depth=int(data[24]))


def _jpeg_header(data: bytes, max_scans: int) -> ImageInfo:
    """Size, components and scan count of a JPEG, walking its marker segments (and skipping each scan's
    entropy-coded data up to the next marker); raises ``image_too_large`` as soon as the scans pass
    ``max_scans``, ``corrupt_image`` without a frame header before the first scan."""
    i, n = 2, len(data)
    sof: tuple[int, int, int, int] | None = None  # (width, height, components, precision)
    scans = 0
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
        if marker in _JPEG_SOF and sof is None:
            if i + 10 > n:
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            sof = (int(w), int(h), int(data[i + 9]), int(data[i + 4]))
        if marker == 0xD9:
            break
        i += 2 + seg_len
        if marker == _JPEG_SOS:
            if sof is None:
                break  # a scan before any frame header
            scans += 1
            if scans > max_scans:
                raise ImageRejectedError(
                    f"JPEG with more than {max_scans} scans (SOS markers): decoding cost grows with every scan",
                    "image_too_large",
                )
            m = _JPEG_NEXT_MARKER.search(data, i)  # the scan's entropy-coded data ends at the next marker
            if m is None:
                break  # truncated after its last scan: the decoder decides what it can read
            i = m.start()
    if sof is None:
        raise ImageRejectedError("JPEG without a frame header (SOF)", "corrupt_image")
    w, h, comps, precision = sof
    return ImageInfo("jpeg", w, h, grey=comps == 1, bit_depth=precision, scans=max(1, scans))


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
    info = _png_header(data) if fmt == "png" else _jpeg_header(data, limits.max_scans)
    w, h = info.width, info.height
    if w <= 0 or h <= 0:
        raise ImageRejectedError(f"image header says {w}x{h}", "corrupt_image")
    if w > limits.max_side or h > limits.max_side:
        raise ImageRejectedError(f"image is {w}x{h}, limit {limits.max_side} px per side", "image_too_large")
    if w * h > limits.max_pixels:
        raise ImageRejectedError(f"image has {w * h} pixels, limit {limits.max_pixels}", "image_too_large")
    return info


def decode_image(data: bytes, limits: ImageLimits | None = None) -> np.ndarray:
    """Decode after :func:`inspect_image`.

    Returns:
        (H, W) uint8 grey or (H, W, 3) uint8 RGB (alpha dropped, 16-bit reduced to its high 8 bits while decoding:
        the decoder never holds more than the 8-bit result).
    """
    info = inspect_image(data, limits)
    buf = np.frombuffer(bytes(data), dtype=np.uint8)
    mode = cv2.IMREAD_GRAYSCALE if info.grey else cv2.IMREAD_COLOR  # 8-bit output, no alpha, no ANYDEPTH
    img = cv2.imdecode(buf, mode | cv2.IMREAD_IGNORE_ORIENTATION)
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
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB, dst=img)  # in place: no second copy of the pixels
        else:
            raise ImageRejectedError(f"unsupported channel count {img.shape[2]}", "unsupported_image_format")
    return img
