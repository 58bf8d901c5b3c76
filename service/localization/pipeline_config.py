"""The pipeline's configuration: one strict config per stage, the whole ``PipelineConfig``, the named configs.

``load_config("default")`` (or a name of ``CONFIGS``, a JSON file of overrides, or a dict of overrides) is what
the service, the benches and the tests build a :class:`~service.localization.pipeline.Localizer` from.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator

from .config import StageConfig
from .epipolar import NeighbourMatchingConfig
from .features.registry import backend_names
from .gates.config import GateConfig
from .gates.degeneracy import DegeneracyConfig
from .neighbours import NeighbourConfig
from .pnp import PnPConfig
from .refinement import RefinementConfig
from .retrieval.config import RetrievalConfig
from .single_image.localizer import SingleImageConfig
from .triangulation import TriangulationConfig
from .uncertainty import UncertaintyConfig


class FeaturesConfig(StageConfig):
    """Which feature backend, with overrides of its own strict config (validated when the backend is built).

    Attributes:
        backend: a name the feature registry knows (:func:`~service.localization.features.registry.backend_names`:
            ``sift``, OpenCV, weight-free; ``xfeat`` or ``aliked``, ONNX; or one registered elsewhere).
        options: the backend's own config overrides.
        threads: frames of a batch extracted concurrently (OpenCV and onnxruntime release the GIL); 1 = serial.
        max_frames: process at most this many frames of a batch, spread evenly (0 = all). The others get no
            features; they are placed by the batch alignment, their VIO poses and the joint refinement's VIO
            factors (status ``propagated``, reason "not processed").
    """

    backend: str = "sift"
    options: dict[str, Any] = Field(default_factory=dict)
    threads: int = Field(2, ge=1)
    max_frames: int = Field(5, ge=0)

    @field_validator("backend")
    @classmethod
    def _known_backend(cls, name: str) -> str:
        if name not in backend_names():
            raise ValueError(f"unknown feature backend {name!r}; known: {backend_names()}")
        return name


class PairRotationConfig(StageConfig):
    """Relative rotation of each neighbour pair re-estimated from its matches before triangulation.

    VIO rotation noise over the few steps between neighbours (~0.1° per step) is several pixels at a long focal
    length, which pushes correct matches past the triangulation gates and biases the depths of the rest. The
    pair's rotation is refined on its Sampson errors with the VIO baseline held
    (:func:`service.localization.batch.structure.refine_pair_rotation`); the triangulation then uses it.

    Attributes:
        enabled: refine (``False``: the VIO relative pose as is).
        huber_px: Huber threshold of the Sampson errors (original pixels).
        max_correction_deg: a correction larger than this is not trusted (the VIO rotation is kept).
        min_matches: matches within ``huber_px`` needed to use the refined rotation.
        pixel_sigma_px: keypoint noise (1 sigma, detector pixels) that weighs the matches against the VIO
            rotation prior; a backend whose measured noise is larger (its ``keypoint_sigma_px``) uses its own.
    """

    enabled: bool = True
    huber_px: float = Field(1.0, gt=0)
    max_correction_deg: float = Field(1.0, gt=0)
    min_matches: int = Field(50, ge=5)
    pixel_sigma_px: float = Field(0.5, gt=0)


class RetryConfig(StageConfig):
    """Adaptive candidate count.

    Attributes:
        k: a batch whose first pass (``candidates.k`` references per frame) is refused or leaves a processed
            frame unclaimed is localized again with this many candidates per frame (the better answer is kept:
            more claimed frames, then more with own support, then the smaller stated accuracy); no retry when
            ``k <= candidates.k``.
    """

    k: int = Field(3, ge=1)


class PipelineConfig(StageConfig):
    """The whole pipeline. ``name`` is informational (``default``, ``reference``, ...)."""

    name: str = "default"
    features: FeaturesConfig = FeaturesConfig()
    candidates: RetrievalConfig = RetrievalConfig(k=1, rerank=False)  # the retrieval stage: its candidates
    neighbours: NeighbourConfig = NeighbourConfig()
    neighbour_matching: NeighbourMatchingConfig = NeighbourMatchingConfig()
    triangulation: TriangulationConfig = TriangulationConfig()
    pnp: PnPConfig = PnPConfig()
    refinement: RefinementConfig = RefinementConfig()
    gates: GateConfig = GateConfig()
    uncertainty: UncertaintyConfig = UncertaintyConfig()
    retry: RetryConfig = RetryConfig()
    pair_rotation: PairRotationConfig = PairRotationConfig()
    single_image: SingleImageConfig = SingleImageConfig()
    degeneracy: DegeneracyConfig = DegeneracyConfig()


CONFIGS: dict[str, dict[str, Any]] = {
    "default": {"name": "default"},
    "sift": {"name": "sift", "features": {"backend": "sift"}},
    "xfeat": {"name": "xfeat", "features": {"backend": "xfeat"}},
    "aliked": {"name": "aliked", "features": {"backend": "aliked"}},
    # The slow baseline others are compared with: ALIKED + static LightGlue.
    "reference": {
        "name": "reference",
        "features": {"backend": "aliked", "max_frames": 0, "options": {"matcher": "lightglue"}},
        "triangulation": {"max_reproj_px": 3.0},
        "pnp": {"max_error_px": 3.0},
    },
    # The paper's method as written: Algorithm 1 neighbours, per-frame PnP, VIO-only pose graph.
    "paper": {
        "name": "paper",
        "features": {"max_frames": 0},
        "neighbours": {"method": "paper"},
        "pnp": {"max_error_px": 3.0},
        "refinement": {"method": "paper"},
    },
    # Slower and fuller than the default: full-resolution SIFT, K = 3 candidates, every frame, 3 px gates.
    "accurate": {
        "name": "accurate",
        "features": {
            "max_frames": 0,
            "options": {"max_keypoints": 4096, "max_edge": 0, "max_pixels": 0, "octave_layers": 3},
        },
        "candidates": {"k": 3},
        "triangulation": {"max_reproj_px": 3.0},
        "pnp": {"max_error_px": 3.0},
    },
}


def load_config(name_or_path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> PipelineConfig:
    """A named config (see ``CONFIGS``), a JSON file of overrides on ``default``, or ``default``; then overrides."""
    base = PipelineConfig()
    if name_or_path is None:
        cfg = base
    elif str(name_or_path) in CONFIGS:
        cfg = base.merged(CONFIGS[str(name_or_path)])
    else:
        path = Path(name_or_path)
        if not path.exists():
            raise ValueError(f"unknown config {name_or_path!r}: not one of {sorted(CONFIGS)} and no such file")
        data = json.loads(path.read_text())
        parent = data.pop("base", None)
        if parent and str(parent) not in CONFIGS and not Path(parent).is_absolute():
            parent = path.parent / parent  # a relative base file is resolved next to this file
        cfg = load_config(parent) if parent else base
        cfg = cfg.merged(data)
    return cfg.merged(overrides)  # type: ignore[return-value]
