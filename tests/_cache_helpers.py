"""Shared helpers of the reference-cache tests: synthetic textured images and upload metadata."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np


def textured_image(width: int = 160, height: int = 120, seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 RGB image with blobs and edges SIFT can find."""
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), 127, np.uint8)
    for _ in range(40):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        r = int(rng.integers(3, max(4, min(width, height) // 6)))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), r, c, -1)
        else:
            cv2.rectangle(img, (x, y), (x + r, y + r), c, -1)
    noise = rng.normal(0, 6, img.shape)
    return np.clip(img + noise, 0, 255).astype(np.uint8)


def encode(img: np.ndarray, ext: str = ".jpg") -> bytes:
    bgr = img[:, :, ::-1] if img.ndim == 3 else img
    ok, buf = cv2.imencode(ext, bgr)
    assert ok
    return buf.tobytes()


def upload_meta(
    source_id: str = "a",
    lat: float = 47.3769,
    lon: float = 8.5417,
    h: float = 430.0,
    width: int = 160,
    height: int = 120,
    **over: Any,
) -> dict[str, Any]:
    """Valid upload metadata of a ``width`` x ``height`` PINHOLE image looking north, level."""
    # camera x (right) = east, y (down) = -up, z (forward) = north
    R = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    from service.geometry import matrix_to_quat_wxyz

    meta: dict[str, Any] = {
        "source_id": source_id,
        "captured_at": "2024-05-01T12:00:00Z",
        "position": {"lat": lat, "lon": lon, "h": h, "height_datum": "ellipsoid"},
        "orientation": {"q_enu_from_cam": matrix_to_quat_wxyz(R).tolist()},
        "camera": {
            "model": "PINHOLE",
            "width": width,
            "height": height,
            "params": [0.8 * width, 0.8 * width, width / 2 - 0.5, height / 2 - 0.5],
        },
        "attribution": {"creator": "test", "license": "CC0-1.0"},
    }
    meta.update(over)
    return meta
