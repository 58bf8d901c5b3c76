"""The local-feature interface: one extractor + matcher pair per backend.

Every backend (ONNX XFeat + LighterGlue, ONNX ALIKED + LightGlue, OpenCV SIFT) implements
:class:`FeatureBackend`. Keypoints are always returned in the pixel coordinates of the *original* image given
to :meth:`FeatureBackend.extract` (top-left pixel centre at (0, 0)), whatever resizing happens inside.
"""

from __future__ import annotations

import abc
import io
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..config import StageConfig


@dataclass
class Features:
    """Local features of one image.

    Attributes:
        keypoints: (N, 2) float32 pixel coordinates (x, y) in the original image.
        descriptors: (N, D) float32 descriptors (L2-normalised for learned backends and RootSIFT).
        scores: (N,) float32 detection scores (higher is better).
        image_size: (width, height) of the original image.
        backend: key of the backend that produced them (``FeatureBackend.key``), e.g. ``"xfeat-lighterglue@<hash>"``.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]
    backend: str
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(len(self.keypoints))

    def subset(self, idx: np.ndarray) -> Features:
        return Features(
            self.keypoints[idx],
            self.descriptors[idx],
            self.scores[idx],
            self.image_size,
            self.backend,
            {k: v[idx] for k, v in self.extra.items()},
        )

    def to_bytes(self) -> bytes:
        """Serialise to an ``.npz`` blob (no pickle)."""
        buf = io.BytesIO()
        arrays = {
            "keypoints": np.asarray(self.keypoints, np.float32),
            "descriptors": np.asarray(self.descriptors, np.float32),
            "scores": np.asarray(self.scores, np.float32),
            "image_size": np.asarray(self.image_size, np.int64),
            "backend": np.frombuffer(self.backend.encode(), dtype=np.uint8),
        }
        for k, v in self.extra.items():
            arrays["extra__" + k] = np.asarray(v)
        np.savez(buf, **arrays)
        return buf.getvalue()

    @staticmethod
    def from_bytes(blob: bytes) -> Features:
        with np.load(io.BytesIO(blob), allow_pickle=False) as z:
            extra = {k[len("extra__") :]: z[k] for k in z.files if k.startswith("extra__")}
            w, h = (int(v) for v in z["image_size"])
            return Features(
                z["keypoints"],
                z["descriptors"],
                z["scores"],
                (w, h),
                bytes(z["backend"]).decode(),
                extra,
            )


@dataclass
class Matches:
    """Correspondences between two feature sets.

    Attributes:
        indices: (M, 2) int64 pairs (index into features 0, index into features 1).
        scores: (M,) float32 match confidence in [0, 1] (1 for backends without a confidence).
    """

    indices: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(len(self.indices))

    @staticmethod
    def empty() -> Matches:
        return Matches(np.zeros((0, 2), np.int64), np.zeros((0,), np.float32))


class FeatureBackend(abc.ABC):
    """Extractor + matcher of one kind of local feature.

    Subclasses set ``name`` and a config class; ``key`` identifies the exact model (name + model file hashes +
    the config fields that change features), so that stored features of another model are never mixed in.
    """

    name: str = "base"

    def __init__(self, config: StageConfig) -> None:
        self.config = config

    @property
    @abc.abstractmethod
    def key(self) -> str:
        """Identity of the features this backend produces, e.g. ``"xfeat@1a2b3c4d"``."""

    @abc.abstractmethod
    def extract(self, image: np.ndarray) -> Features:
        """Detect and describe.

        Args:
            image: (H, W) uint8 grey or (H, W, 3) uint8 RGB image.

        Returns:
            Features with keypoints in the pixel frame of ``image``.
        """

    @abc.abstractmethod
    def match(self, feats0: Features, feats1: Features) -> Matches:
        """Match two feature sets of this backend (raises ``ValueError`` for features of another backend)."""

    def match_guided(self, feats0: Features, feats1: Features, allowed: np.ndarray) -> Matches:
        """Match with a prior on which pairs may correspond (e.g. an epipolar band from known relative poses).

        The default matches freely and keeps the allowed matches; nearest-neighbour backends override this to
        search only among the allowed pairs (more matches pass the ratio test: fewer distractors compete).

        Args:
            feats0: (N0,) features.
            feats1: (N1,) features.
            allowed: (N0, N1) bool, True where keypoint i of ``feats0`` may match keypoint j of ``feats1``.

        Returns:
            Matches whose pairs are all allowed.
        """
        m = self.match(feats0, feats1)
        if len(m) == 0:
            return m
        keep = allowed[m.indices[:, 0], m.indices[:, 1]]
        return Matches(m.indices[keep], m.scores[keep])

    def processing_scale(self, image_size: tuple[int, int]) -> float:
        """Processing pixels per original pixel for an image of ``(width, height)`` (1.0: full resolution).

        Keypoints are always returned in original pixels; their localisation noise is about constant in the
        pixels the detector saw, so a noise floor in original pixels is ``floor / processing_scale``.
        """
        return 1.0

    @property
    def keypoint_sigma_px(self) -> float:
        """This backend's keypoint localisation noise (1 sigma per axis, in the pixels the detector saw), as its
        config states it (``keypoint_sigma_px``: measured by ``bench/keypoint_noise.py``)."""
        return float(self.config.keypoint_sigma_px)  # type: ignore[attr-defined]

    def keypoint_noise_px(self, floor_px: float, image_sizes: list[tuple[int, int]]) -> float:
        """Keypoint noise in original pixels for images of ``image_sizes`` ((width, height) each): the larger
        of ``floor_px`` (a pipeline constant, detector pixels) and this backend's measured
        :attr:`keypoint_sigma_px`, over the smallest :meth:`processing_scale` (the coarsest image)."""
        return max(float(floor_px), self.keypoint_sigma_px) / min(self.processing_scale(sz) for sz in image_sizes)

    def check_compatible(self, *feats: Features) -> None:
        for f in feats:
            if f.backend != self.key:
                raise ValueError(f"features from backend {f.backend!r} cannot be matched by {self.key!r}")


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey image of a (H, W) or (H, W, 3) RGB uint8 image."""
    img = np.asarray(image)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 3:
        # ITU-R BT.601 weights (0.299, 0.587, 0.114), OpenCV's fixed-point version: ~12x faster than float numpy.
        return cv2.cvtColor(np.ascontiguousarray(img, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    if img.ndim == 3 and img.shape[2] == 1:
        return img[:, :, 0]
    raise ValueError(f"expected (H, W) or (H, W, 3) image, got shape {img.shape}")


def mutual_nearest_neighbours(
    desc0: np.ndarray,
    desc1: np.ndarray,
    ratio: float | None = None,
    min_similarity: float | None = None,
    allowed: np.ndarray | None = None,
) -> Matches:
    """Mutual nearest neighbours of two L2-normalised descriptor sets by dot product.

    Args:
        desc0: (N0, D) descriptors.
        desc1: (N1, D) descriptors.
        ratio: optional Lowe ratio on distances (best / second best < ratio), applied in both directions.
        min_similarity: optional minimum dot product.
        allowed: optional (N0, N1) bool: only these pairs are candidates (nearest, second nearest and mutuality
            are all taken among the allowed pairs).

    Returns:
        Matches with scores = dot-product similarity.
    """
    if len(desc0) == 0 or len(desc1) == 0:
        return Matches.empty()
    sim = desc0.astype(np.float32) @ desc1.astype(np.float32).T
    if allowed is not None:
        if allowed.shape != sim.shape:
            raise ValueError(f"allowed mask {allowed.shape} does not match descriptors {sim.shape}")
        sim[~allowed] = -np.inf
    idx0 = np.arange(len(desc0))
    nn01 = np.argmax(sim, axis=1)
    best = sim[idx0, nn01]
    colmax = sim.max(axis=0)  # (argmax along axis 0 is slow in numpy; max is not)
    keep = best >= colmax[nn01]  # mutual: i's best column has i as its best row
    s = best
    if ratio is not None and sim.shape[1] >= 2 and sim.shape[0] >= 2:
        cand = np.flatnonzero(keep)
        sim[cand, nn01[cand]] = -np.inf  # mask the best entries: row and column maxima become second bests
        second01 = sim.max(axis=1)[cand]
        second10 = sim.max(axis=0)[nn01[cand]]
        d_best = np.sqrt(np.clip(2.0 - 2.0 * best[cand], 0, None))
        ok = (d_best < ratio * np.sqrt(np.clip(2.0 - 2.0 * second01, 0, None))) & (
            d_best < ratio * np.sqrt(np.clip(2.0 - 2.0 * second10, 0, None))
        )
        keep[cand[~ok]] = False
    if min_similarity is not None:
        keep &= s >= min_similarity
    if allowed is not None:
        keep &= np.isfinite(s)  # a row without any allowed pair has no match
    i0 = idx0[keep]
    return Matches(np.stack([i0, nn01[keep]], axis=1).astype(np.int64), s[keep].astype(np.float32))
