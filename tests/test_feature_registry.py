"""The feature-backend registry: a backend registers itself, the config reads the registry, a backend that fails
to import is an error naming it (never silently dropped).

The errand "add a feature backend" (docs/architecture.md) in one file: :class:`OrbBackend` below is a real backend
(OpenCV ORB, Hamming distances as dot products of ±1 bit vectors) defined and registered in this test module
only; the pipeline config accepts its name and the Localizer localizes a synthetic batch with it.
"""

from __future__ import annotations

import hashlib
import sys
from typing import Any

import cv2
import numpy as np
import pytest
from pydantic import Field, ValidationError

import service.localization.features as features_pkg
from evaluation.synthetic import SyntheticConfig, make_batch
from service.localization.config import StageConfig
from service.localization.features.base import FeatureBackend, Features, Matches, mutual_nearest_neighbours, to_gray
from service.localization.features.registry import (
    BackendUnavailable,
    available_backends,
    backend_names,
    get_backend,
    register_backend,
)
from service.localization.pipeline import Localizer, load_config

NAME = "orb-test"


class OrbConfig(StageConfig):
    """ORB extraction and matching.

    Attributes:
        max_keypoints: keep the strongest N keypoints.
        ratio: Lowe ratio threshold on the descriptor distances.
        keypoint_sigma_px: keypoint localisation noise (pixels), not measured: SIFT's order of magnitude.
    """

    max_keypoints: int = Field(1000, gt=0)
    ratio: float = Field(0.9, gt=0, le=1.0)
    keypoint_sigma_px: float = Field(0.3, gt=0)


class OrbBackend(FeatureBackend):
    """OpenCV ORB; its 256-bit descriptors as ±1/16 vectors (unit norm: dot product = 1 − 2 · Hamming / 256)."""

    name = NAME
    extracted = 0  # images extracted by any instance (what the pipeline test counts)

    def __init__(self, config: OrbConfig) -> None:
        super().__init__(config)
        self.config: OrbConfig = config
        self._orb = cv2.ORB_create(nfeatures=config.max_keypoints)
        self._key = f"{NAME}@{hashlib.sha256(str(config.max_keypoints).encode()).hexdigest()[:8]}"

    @staticmethod
    def create(overrides: dict[str, Any] | None = None) -> OrbBackend:
        return OrbBackend(OrbConfig().merged(overrides))  # type: ignore[arg-type]

    @property
    def key(self) -> str:
        return self._key

    def extract(self, image: np.ndarray) -> Features:
        gray = to_gray(image)
        h, w = gray.shape
        kps, desc = self._orb.detectAndCompute(gray, None)
        type(self).extracted += 1
        if desc is None or len(kps) == 0:
            return Features(
                np.zeros((0, 2), np.float32), np.zeros((0, 256), np.float32), np.zeros(0, np.float32), (w, h), self.key
            )
        bits = np.unpackbits(desc, axis=1).astype(np.float32)
        return Features(
            np.array([k.pt for k in kps], np.float32),
            (2.0 * bits - 1.0) / 16.0,
            np.array([k.response for k in kps], np.float32),
            (w, h),
            self.key,
        )

    def match(self, feats0: Features, feats1: Features) -> Matches:
        self.check_compatible(feats0, feats1)
        return mutual_nearest_neighbours(feats0.descriptors, feats1.descriptors, ratio=self.config.ratio)


register_backend(NAME, OrbBackend.create)


def test_a_backend_registered_in_a_test_module_is_known_to_the_config() -> None:
    assert NAME in backend_names() and NAME in available_backends()
    assert {"sift", "xfeat", "aliked"} <= set(backend_names())  # the package's own, found without importing them
    cfg = load_config("default", {"features": {"backend": NAME, "options": {"max_keypoints": 500}}})
    assert cfg.features.backend == NAME
    backend = get_backend(cfg.features.backend, cfg.features.options)
    assert isinstance(backend, OrbBackend) and backend.config.max_keypoints == 500
    with pytest.raises(ValidationError, match="unknown feature backend 'orb-unregistered'"):
        load_config("default", {"features": {"backend": "orb-unregistered"}})
    with pytest.raises(ValueError, match="unknown feature backend"):
        get_backend("orb-unregistered")


def test_the_pipeline_extracts_and_matches_with_the_registered_backend() -> None:
    sb = make_batch(
        num_frames=4,
        num_references=3,
        config=SyntheticConfig(motion="lateral", width=320, height=240, texels_per_m=24.0, num_boxes=2, seed=0),
    )
    loc = Localizer(load_config("default", {"features": {"backend": NAME}}))
    assert isinstance(loc.backend, OrbBackend)
    before = OrbBackend.extracted
    result = loc.localize(sb.batch, sb.references)
    # every query frame it processes and every candidate reference it reads features of went through ORB
    assert OrbBackend.extracted - before >= 2, OrbBackend.extracted - before
    print("orb-test on the lateral synthetic batch:", result.status, result.reason, result.num_claimed)
    assert result.status == "localized", result.reason


def test_a_backend_whose_import_fails_is_an_error_naming_it(tmp_path, monkeypatch) -> None:
    (tmp_path / "broken_backend.py").write_text("import marloc_no_such_module  # noqa: F401\n")
    monkeypatch.setattr(features_pkg, "__path__", [*features_pkg.__path__, str(tmp_path)])
    assert "broken_backend" in backend_names()  # known (a module of the package) ...
    assert "broken_backend" not in available_backends()  # ... but it cannot be built here ...
    cfg = load_config("default", {"features": {"backend": "broken_backend"}})  # ... so the config accepts it
    with pytest.raises(BackendUnavailable, match="'broken_backend' failed to import.*marloc_no_such_module"):
        get_backend(cfg.features.backend)
    with pytest.raises(BackendUnavailable, match="'broken_backend' failed to import"):
        Localizer(cfg)


def test_a_backend_module_that_does_not_register_is_an_error(tmp_path, monkeypatch) -> None:
    (tmp_path / "silent_backend.py").write_text('"""A module of the features package that registers nothing."""\n')
    monkeypatch.setattr(features_pkg, "__path__", [*features_pkg.__path__, str(tmp_path)])
    try:
        with pytest.raises(BackendUnavailable, match="did not register 'silent_backend'"):
            get_backend("silent_backend")
    finally:
        sys.modules.pop(f"{features_pkg.__name__}.silent_backend", None)
