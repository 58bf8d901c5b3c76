"""Shared machinery of the ONNX feature backends (XFeat + LighterGlue, ALIKED + LightGlue).

The graphs (``models/*.onnx``, exported by ``tools/export_models.py``) take images whose height and width are
multiples of 32 and return a fixed number K of keypoint slots. Everything else happens here, in numpy:

* resize so that the longer edge is at most ``max_edge`` (``cv2.INTER_AREA``), pad bottom/right by edge
  replication to a multiple of 32, and tell the graph the valid size so that no keypoint lands in the padding;
* drop padding slots (marked by their score) and map keypoints back to the original image with the
  pixel-centre
  convention ``x = (x' + 0.5) / s - 0.5`` (pixel centres at integers, top-left pixel centre at (0, 0));
* LightGlue keypoint normalisation ``(kp - size/2) / (max(size)/2)`` and the final match threshold.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import Field

from ..adapters.onnxruntime import OnnxModel, OrtOptions, load_model
from ..config import StageConfig
from .base import FeatureBackend, Features, Matches, mutual_nearest_neighbours

SIZE_MULTIPLE = 32
# Bump when prepare()/to_original_pixels() change what features come out: it is part of every backend key.
PREPROCESS_VERSION = 1


class OnnxFeatureConfig(StageConfig):
    """Options common to the ONNX backends (each backend overrides the defaults).

    Attributes:
        max_keypoints: number of keypoint slots K asked from the graph (at most; fewer survive the threshold).
        max_edge: downscale so that the longer image edge is at most this many pixels (0: never resize).
        detection_threshold: detector score threshold (XFeat: heatmap > t inside the graph; ALIKED: NMS score
            > t).
        matcher: ``"lightglue"`` (LighterGlue for XFeat, LightGlue for ALIKED, static ONNX) or ``"mnn"``
            (mutual nearest neighbours on descriptors).
        match_threshold: LightGlue match probability threshold (LightGlue's ``filter_threshold``).
        mnn_ratio: optional Lowe ratio for ``"mnn"`` (best / second best distance < ratio, both directions).
        mnn_min_similarity: optional minimum descriptor dot product for ``"mnn"``.
        threads: onnxruntime intra-op threads.
        providers: onnxruntime execution providers, e.g. ``["CUDAExecutionProvider",
            "CPUExecutionProvider"]``.
        graph_optimization: onnxruntime graph optimisation level (``disable``/``basic``/``extended``/``all``).
        keypoint_sigma_px: keypoint localisation noise (1 sigma per axis, in the pixels the detector saw),
            measured per backend by ``bench/keypoint_noise.py`` (each backend states its own default).
    """

    max_keypoints: int = Field(2048, gt=0, le=65536)
    max_edge: int = Field(1024, ge=0)
    detection_threshold: float = 0.0
    matcher: Literal["lightglue", "mnn"] = "lightglue"
    match_threshold: float = Field(0.1, ge=0.0, le=1.0)
    mnn_ratio: float | None = Field(None, gt=0.0, le=1.0)
    mnn_min_similarity: float | None = Field(None, ge=-1.0, le=1.0)
    threads: int = Field(2, ge=0, le=64)
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    graph_optimization: Literal["disable", "basic", "extended", "all"] = "all"
    keypoint_sigma_px: float = Field(1.0, gt=0)

    def feature_fields(self) -> dict[str, Any]:
        """The fields that change extracted features (they go into the backend key)."""
        return {
            "max_keypoints": self.max_keypoints,
            "max_edge": self.max_edge,
            "detection_threshold": self.detection_threshold,
        }

    def ort_options(self) -> OrtOptions:
        return OrtOptions(
            intra_op_threads=self.threads,
            graph_optimization=self.graph_optimization,
            providers=tuple(self.providers),
        )


@dataclass(frozen=True)
class Prepared:
    """A network input made from one image.

    Attributes:
        tensor: (1, C, Hp, Wp) float32 in [0, 1], Hp and Wp multiples of 32.
        valid_size: (2,) float32 (width, height) of the resized image inside the padded tensor.
        scale: (sx, sy) resized / original size per axis.
        image_size: (width, height) of the original image.
    """

    tensor: np.ndarray
    valid_size: np.ndarray
    scale: tuple[float, float]
    image_size: tuple[int, int]


def as_uint8_image(image: np.ndarray) -> np.ndarray:
    """Check an (H, W) or (H, W, 3) (or (H, W, 1)) uint8 image; returns (H, W) or (H, W, 3)."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"expected (H, W) or (H, W, 3) image, got shape {img.shape}")
    if img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"empty image of shape {img.shape}")
    return img


def prepare(image: np.ndarray, max_edge: int, channels: Literal[1, 3]) -> Prepared:
    """Resize, pad to a multiple of 32 and lay out an image for the graphs.

    Args:
        image: (H, W) or (H, W, 3) uint8 (RGB).
        max_edge: longer edge limit in pixels (0: keep the size).
        channels: 1 = grey (mean of RGB, as XFeat does), 3 = RGB (grey replicated, as ALIKED expects).

    Returns:
        :class:`Prepared` network input.
    """
    img = as_uint8_image(image)
    h, w = img.shape[:2]
    if channels == 1:
        img = img if img.ndim == 2 else img.astype(np.float32).mean(axis=2)
    elif img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img.astype(np.float32) * np.float32(1.0 / 255.0)
    nw, nh = w, h
    if max_edge and max(h, w) > max_edge:
        s = max_edge / max(h, w)
        nw, nh = max(1, int(round(w * s))), max(1, int(round(h * s)))
        img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    pw, ph = (-nw) % SIZE_MULTIPLE, (-nh) % SIZE_MULTIPLE
    if nw + pw < SIZE_MULTIPLE:
        pw = SIZE_MULTIPLE - nw
    if nh + ph < SIZE_MULTIPLE:
        ph = SIZE_MULTIPLE - nh
    if pw or ph:
        img = cv2.copyMakeBorder(img, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    if img.ndim == 2:
        tensor = img[None, None]
    else:
        tensor = np.ascontiguousarray(img.transpose(2, 0, 1))[None]
    return Prepared(
        np.ascontiguousarray(tensor, dtype=np.float32),
        np.array([nw, nh], np.float32),
        (nw / w, nh / h),
        (w, h),
    )


def to_original_pixels(kpts: np.ndarray, scale: tuple[float, float], image_size: tuple[int, int]) -> np.ndarray:
    """Map (N, 2) network-input pixel coordinates back to the original image (pixel-centre convention).

    Args:
        kpts: (N, 2) float32 (x', y') in the resized image (padding is bottom/right, so no offset).
        scale: (sx, sy) resized / original.
        image_size: (width, height) of the original image, used to clip to [-0.5, size - 0.5].

    Returns:
        (N, 2) float32 (x, y) in the original image.
    """
    sx, sy = scale
    out = np.empty_like(kpts, dtype=np.float32)
    out[:, 0] = (kpts[:, 0] + 0.5) / sx - 0.5
    out[:, 1] = (kpts[:, 1] + 0.5) / sy - 0.5
    w, h = image_size
    np.clip(out[:, 0], -0.5, w - 0.5, out=out[:, 0])
    np.clip(out[:, 1], -0.5, h - 0.5, out=out[:, 1])
    return out


def normalize_keypoints(kpts: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """LightGlue's keypoint normalisation.

    Args:
        kpts: (N, 2) pixel coordinates.
        image_size: (width, height).

    Returns:
        (N, 2) float32 ``(kp - size/2) / (max(size)/2)``.
    """
    size = np.asarray(image_size, np.float32)
    return ((np.asarray(kpts, np.float32) - size / 2) / (size.max() / 2)).astype(np.float32)


def model_key(name: str, models: list[OnnxModel], fields: dict[str, Any]) -> str:
    """``f"{name}@{12 hex}"``: sha256 of the model files' sha256, the feature-changing config fields and
    :data:`PREPROCESS_VERSION`."""
    blob = json.dumps(
        {"models": [m.sha256 for m in models], "config": fields, "preprocess": PREPROCESS_VERSION}, sort_keys=True
    ).encode()
    return f"{name}@{hashlib.sha256(blob).hexdigest()[:12]}"


class OnnxFeatureBackend(FeatureBackend):
    """Base of the ONNX backends: subclasses set the model file names and decode the extractor outputs.

    Subclass attributes:
        name: backend name (``"xfeat"``, ``"aliked"``).
        extractor_file, matcher_file: model files in the models folder.
        channels: 1 (grey) or 3 (RGB) network input.
        descriptor_dim: D.
    """

    name = "onnx"
    extractor_file = ""
    matcher_file = ""
    channels: Literal[1, 3] = 1
    descriptor_dim = 0

    def __init__(self, config: OnnxFeatureConfig) -> None:
        super().__init__(config)
        self.config: OnnxFeatureConfig = config
        opts = config.ort_options()
        self.extractor = load_model(self.extractor_file, opts)
        self._matcher: OnnxModel | None = None
        if config.matcher == "lightglue":
            self._matcher = load_model(self.matcher_file, opts)
        self._key = model_key(self.name, [self.extractor], config.feature_fields())

    @property
    def key(self) -> str:
        """``"<name>@<12 hex>"`` of the extractor model sha256 + max_keypoints, max_edge, detection_threshold.

        The matcher is not part of the key: features of one extractor can be matched by LightGlue or by MNN.
        """
        return self._key

    @property
    def matcher(self) -> OnnxModel | None:
        """The LightGlue session; ``None`` with ``matcher="mnn"`` until :meth:`match_lightglue` is first used."""
        return self._matcher

    # -- extraction ------------------------------------------------------------------------------------------
    def run_extractor(self, prep: Prepared, top_k: int) -> dict[str, np.ndarray]:
        """Feed the graph; subclasses add their own inputs."""
        raise NotImplementedError

    def decode(self, out: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keypoints (N, 2) network pixels, scores (N,), descriptors (N, D)) of the valid slots."""
        raise NotImplementedError

    def processing_scale(self, image_size: tuple[int, int]) -> float:
        """The resize factor of :func:`prepare` (longer edge at most ``max_edge``)."""
        w, h = image_size
        e = self.config.max_edge
        return e / max(h, w) if e and max(h, w) > e else 1.0

    def extract(self, image: np.ndarray) -> Features:
        """Detect and describe.

        Args:
            image: (H, W) uint8 grey or (H, W, 3) uint8 RGB.

        Returns:
            Features with (N, 2) keypoints in ``image`` pixels, (N, D) unit descriptors, (N,) scores, N <= K.
        """
        prep = prepare(image, self.config.max_edge, self.channels)
        hp, wp = prep.tensor.shape[-2:]
        top_k = int(min(self.config.max_keypoints, hp * wp))
        out = self.run_extractor(prep, top_k)
        kpts, scores, desc = self.decode(out)
        kpts = to_original_pixels(kpts, prep.scale, prep.image_size)
        return Features(
            kpts.astype(np.float32),
            np.ascontiguousarray(desc, np.float32),
            scores.astype(np.float32),
            prep.image_size,
            self.key,
        )

    # -- matching --------------------------------------------------------------------------------------------
    def match(self, feats0: Features, feats1: Features) -> Matches:
        """Match two feature sets of this backend with the configured matcher.

        Returns:
            Matches (M, 2) indices and (M,) scores (LightGlue probability, or MNN dot product).
        """
        self.check_compatible(feats0, feats1)
        if self.config.matcher == "mnn":
            return self.match_mnn(feats0, feats1)
        return self.match_lightglue(feats0, feats1)

    def match_guided(self, feats0: Features, feats1: Features, allowed: np.ndarray) -> Matches:
        """MNN searches only the allowed pairs; LightGlue matches freely and keeps the allowed matches."""
        self.check_compatible(feats0, feats1)
        if self.config.matcher == "mnn":
            return mutual_nearest_neighbours(
                feats0.descriptors,
                feats1.descriptors,
                ratio=self.config.mnn_ratio,
                min_similarity=self.config.mnn_min_similarity,
                allowed=allowed,
            )
        return super().match_guided(feats0, feats1, allowed)

    def match_mnn(self, feats0: Features, feats1: Features) -> Matches:
        return mutual_nearest_neighbours(
            feats0.descriptors,
            feats1.descriptors,
            ratio=self.config.mnn_ratio,
            min_similarity=self.config.mnn_min_similarity,
        )

    def match_lightglue(self, feats0: Features, feats1: Features) -> Matches:
        """Static LightGlue on all keypoints, then ``mscores0 > match_threshold``."""
        if len(feats0) < 2 or len(feats1) < 2:
            return Matches.empty()
        if self._matcher is None:
            self._matcher = load_model(self.matcher_file, self.config.ort_options())
        out = self._matcher.run(
            {
                "kpts0": normalize_keypoints(feats0.keypoints, feats0.image_size)[None],
                "kpts1": normalize_keypoints(feats1.keypoints, feats1.image_size)[None],
                "desc0": np.ascontiguousarray(feats0.descriptors, np.float32)[None],
                "desc1": np.ascontiguousarray(feats1.descriptors, np.float32)[None],
            }
        )
        m0 = out["matches0"][0]
        s0 = out["mscores0"][0]
        keep = (m0 > -1) & (s0 > self.config.match_threshold)
        i0 = np.nonzero(keep)[0]
        return Matches(np.stack([i0, m0[i0]], axis=1).astype(np.int64), s0[i0].astype(np.float32))
