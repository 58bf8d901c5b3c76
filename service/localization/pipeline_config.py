"""The pipeline's configuration: one strict config per stage, the whole ``PipelineConfig``, the named configs.

``load_config("default")`` (or a name of ``CONFIGS``, a JSON file of overrides, or a dict of overrides) is what
the service, the benches and the tests build a :class:`~service.localization.pipeline.Localizer` from.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from .config import StageConfig
from .degeneracy import DegeneracyConfig
from .epipolar import NeighbourMatchingConfig
from .neighbours import NeighbourConfig
from .pnp import PnPConfig
from .refinement import RefinementConfig
from .retrieval_select import CandidateConfig
from .single_image import SingleImageConfig
from .triangulation import TriangulationConfig
from .uncertainty import UncertaintyConfig


class FeaturesConfig(StageConfig):
    """Which feature backend, with overrides of its own strict config (validated when the backend is built).

    Attributes:
        backend: ``sift`` (OpenCV, weight-free), ``xfeat`` or ``aliked`` (ONNX).
        options: the backend's own config overrides.
        threads: frames of a batch extracted concurrently (OpenCV and onnxruntime release the GIL); 1 = serial.
        max_frames: process at most this many frames of a batch, spread evenly (0 = all). The others get no
            features; they are placed by the batch alignment, their VIO poses and the joint refinement's VIO
            factors (status ``propagated``, reason "not processed").
    """

    backend: Literal["sift", "xfeat", "aliked"] = "sift"
    options: dict[str, Any] = Field(default_factory=dict)
    threads: int = Field(2, ge=1)
    max_frames: int = Field(5, ge=0)


class GateConfig(StageConfig):
    """When is a batch alignment trusted (honest failures: a wrong pose is worse than none).

    Attributes:
        min_batch_inliers: inliers of the batch alignment.
        min_inlier_ratio: inliers / correspondences of the batch alignment (chance consensus on garbage is low).
        min_supporting_frames: frames contributing at least ``min_frame_support`` inliers (a pooled estimate
            carried by a single frame's points is only accepted if that frame alone passes ``pnp.min_inliers``).
        min_frame_support: see above.
        wrong_position_m: a pose farther than this from the truth *relative to its references* counts as wrong
            (the precision definition, on exact references).
        wrong_rotation_deg: same for the rotation angle.
        max_wrong_probability: the batch alignment (its uncertainty evaluated at the batch's middle camera) and
            then every frame (its own marginal from the refinement) are claimed only when, under the calibrated
            uncertainty model of :mod:`service.localization.uncertainty`, the probability that the *estimate's
            own* error (the references taken as exact) exceeds ``wrong_position_m`` / ``wrong_rotation_deg`` is
            below this; e.g. a frame placed through a long, noisy VIO step far from any support is reported
            ``too_uncertain``.
        max_stated_position_m: the usefulness ceiling on the *stated* 68 % position radius (estimate plus the
            references' own pose errors): 5 m, what a phone's GPS tells the device on its own (3-5 m horizontal
            at 68 % in the open, more in streets; the vertical ~1.5x). A visual fix that states less accuracy
            than that adds nothing the device does not have, and is refused naming the references' share.
        max_stated_rotation_deg: same for the orientation: 10°, a phone's compass heading (5-15° at 68 %, worse
            near steel and cars; the tilt from its accelerometer is better than a degree).

    The references' own pose errors (stated per reference, else ``uncertainty.default_reference_*``) enter the
    stated accuracy that every gate's ceiling evaluates; the wrong-pose test is on the estimate's share alone
    (:mod:`service.localization.claim_gate`: a claim says the pose is determined by the data relative to the
    references, and that its stated accuracy is honest).
    """

    min_batch_inliers: int = Field(25, ge=4)
    min_inlier_ratio: float = Field(0.15, ge=0, le=1)
    min_supporting_frames: int = Field(2, ge=1)
    min_frame_support: int = Field(8, ge=1)
    wrong_position_m: float = Field(0.5, gt=0)
    wrong_rotation_deg: float = Field(5.0, gt=0)
    max_wrong_probability: float = Field(0.01, gt=0, lt=0.5)
    max_stated_position_m: float = Field(5.0, gt=0)
    max_stated_rotation_deg: float = Field(10.0, gt=0)


class PairRotationConfig(StageConfig):
    """Relative rotation of each neighbour pair re-estimated from its matches before triangulation.

    VIO rotation noise over the few steps between neighbours (~0.1° per step) is several pixels at a long focal
    length, which pushes correct matches past the triangulation gates and biases the depths of the rest. The
    pair's rotation is refined on its Sampson errors with the VIO baseline held
    (:func:`service.localization.structure.refine_pair_rotation`); the triangulation then uses it.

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
    candidates: CandidateConfig = CandidateConfig(k=1, rerank=False)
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
    # The default before the speed work (issue 5): full-resolution SIFT, K = 3, every frame, 3 px gates.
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
