"""OpenCV SIFT (RootSIFT descriptors) with mutual nearest neighbours + Lowe ratio test. Weight-free fallback."""

from __future__ import annotations

import hashlib
from typing import Any

import cv2
import numpy as np
from pydantic import Field

from ..config import StageConfig
from .base import FeatureBackend, Features, Matches, mutual_nearest_neighbours, to_gray
from .registry import register_backend


class SiftConfig(StageConfig):
    """SIFT extraction and matching.

    Attributes:
        max_keypoints: keep the strongest N keypoints.
        max_edge: resize so that the longer image edge is at most this many pixels (0: never resize).
        max_pixels: and so that width x height is at most this (0: no limit); OpenCV's SIFT doubles the image
            internally, so its cost follows the pixel count.
        contrast_threshold: OpenCV SIFT contrast threshold.
        octave_layers: OpenCV SIFT layers per octave (more: more keypoints per scale range, slower).
        ratio: Lowe ratio threshold (on RootSIFT L2 distances), applied in both directions.
        mutual: require mutual nearest neighbours.
        keypoint_sigma_px: keypoint localisation noise (1 sigma per axis, in the pixels the detector saw),
            measured by ``bench/keypoint_noise.py`` (residuals of correct matches against their true projections
            on a rendered scene of known geometry; bench/README.md, "a measured keypoint noise per backend").
            The pipeline's noise floors (``uncertainty.pixel_sigma_floor_px``, ``pair_rotation.pixel_sigma_px``)
            are above it, so they, not this value, set SIFT's bundle adjustment and pair weighting; a noisier
            detector's own value replaces them.
    """

    max_keypoints: int = Field(2048, gt=0)
    max_edge: int = Field(640, ge=0)
    max_pixels: int = Field(160_000, ge=0)
    contrast_threshold: float = Field(0.01, gt=0)
    octave_layers: int = Field(5, ge=1, le=8)
    ratio: float = Field(0.85, gt=0, le=1.0)
    mutual: bool = True
    keypoint_sigma_px: float = Field(0.071, gt=0)  # measured: bench/keypoint_noise.py, 12 pairs


class SiftBackend(FeatureBackend):
    name = "sift"

    def __init__(self, config: SiftConfig) -> None:
        super().__init__(config)
        self.config: SiftConfig = config
        self._sift = cv2.SIFT_create(
            nfeatures=config.max_keypoints,
            nOctaveLayers=config.octave_layers,
            contrastThreshold=config.contrast_threshold,
        )
        cfg = f"{config.max_keypoints}:{config.max_edge}:{config.contrast_threshold}:cv{cv2.__version__}"
        if config.octave_layers != 3:  # (keys of earlier configs are unchanged: their stored features stay valid)
            cfg += f":layers{config.octave_layers}"
        if config.max_pixels:
            cfg += f":px{config.max_pixels}"
        self._key = f"sift@{hashlib.sha256(cfg.encode()).hexdigest()[:8]}"

    @staticmethod
    def create(overrides: dict[str, Any] | None = None) -> SiftBackend:
        return SiftBackend(SiftConfig().merged(overrides))  # type: ignore[arg-type]

    @property
    def key(self) -> str:
        return self._key

    def processing_scale(self, image_size: tuple[int, int]) -> float:
        """The resize factor of :meth:`extract` (``max_edge`` first, then ``max_pixels``)."""
        w, h = image_size
        scale = 1.0
        if self.config.max_edge and max(h, w) > self.config.max_edge:
            scale = self.config.max_edge / max(h, w)
        if self.config.max_pixels and h * w * scale * scale > self.config.max_pixels:
            scale = float(np.sqrt(self.config.max_pixels / (h * w)))
        return scale

    def extract(self, image: np.ndarray) -> Features:
        gray = to_gray(image)
        h, w = gray.shape
        scale = self.processing_scale((w, h))
        if scale != 1.0:
            gray = cv2.resize(gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
        kps, desc = self._sift.detectAndCompute(gray, None)
        if desc is None or len(kps) == 0:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32),
                            np.zeros(0, np.float32), (w, h), self.key)
        pts = np.array([k.pt for k in kps], np.float32)
        resp = np.array([k.response for k in kps], np.float32)
        order = np.argsort(-resp)[: self.config.max_keypoints]
        pts, resp, desc = pts[order], resp[order], desc[order].astype(np.float32)
        if scale != 1.0:
            pts = (pts + 0.5) / scale - 0.5
        # RootSIFT: L1-normalise, sqrt -> unit L2 norm, so dot products are Hellinger similarities.
        desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
        return Features(pts, desc.astype(np.float32), resp, (w, h), self.key)

    def match(self, feats0: Features, feats1: Features) -> Matches:
        self.check_compatible(feats0, feats1)
        return mutual_nearest_neighbours(feats0.descriptors, feats1.descriptors, ratio=self.config.ratio)

    def match_guided(self, feats0: Features, feats1: Features, allowed: np.ndarray) -> Matches:
        self.check_compatible(feats0, feats1)
        return mutual_nearest_neighbours(
            feats0.descriptors, feats1.descriptors, ratio=self.config.ratio, allowed=allowed
        )


register_backend("sift", SiftBackend.create)
