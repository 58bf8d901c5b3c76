"""Data types the localization core takes and returns (numpy + our own types, no HTTP, no heavy deps).

Frames in names: ``device_from_cam`` (what VIO gives per frame), ``world_from_device`` (the one alignment a batch
solves for), ``cam_from_world`` / ``world_from_cam`` (each frame's answer in the reference world). Quaternions are
[qw, qx, qy, qz]. Camera axes are OpenCV's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from ..geometry import Rigid3
from .camera import Camera
from .features.base import Features


@dataclass
class QueryFrame:
    """One posed query image of a batch.

    Attributes:
        image_id: the frame's name (unique within the batch).
        image: (H, W) uint8 grey or (H, W, 3) uint8 RGB; H, W must match ``camera``.
        camera: intrinsics of this image.
        device_from_cam: camera-to-device pose from VIO (t = camera centre in the device frame).
        timestamp: seconds, optional; frames sharing a timestamp are rig frames of one instant.
        sensor_id: optional camera id within a rig.
    """

    image_id: str
    image: np.ndarray
    camera: Camera
    device_from_cam: Rigid3
    timestamp: float | None = None
    sensor_id: str | None = None


@dataclass
class PositionPrior:
    """A position prior in the reference world frame (e.g. from device geolocation or a previous batch).

    Attributes:
        world_position: (3,) metres in the reference world.
        radius_m: horizontal accuracy / search radius in metres.
    """

    world_position: np.ndarray
    radius_m: float


@dataclass
class QueryBatch:
    """A batch of query frames in time order, all in one device frame.

    Attributes:
        frames: the frames.
        prior: optional position prior for candidate selection.
        vio_sigma: optional VIO noise per step: {"trans_frac": fraction of the step length, "rot_deg": degrees}.
        query_id: optional name of the batch (kept verbatim in results).
    """

    frames: list[QueryFrame]
    prior: PositionPrior | None = None
    vio_sigma: dict[str, float] | None = None
    query_id: str | None = None


@dataclass
class ReferenceView:
    """A posed reference image in the reference world frame.

    Attributes:
        ref_id: stable id of the reference.
        camera: intrinsics.
        cam_from_world: world-to-camera pose.
        load_image: callable returning the (H, W[, 3]) uint8 image (only used when features are missing).
        features: features per backend key already in memory; the pipeline fills missing ones on first use
            (from ``load_features``, else extracted from ``load_image``).
        global_descriptor: optional cached global descriptors per retrieval key.
        attribution: free-form attribution/licence info (passed through to results).
        load_features: optional callable: backend key -> the stored features of that backend (keypoints in this
            view's image pixels), or None when there are none; lets a caller (the reference cache) hand over
            references whose features are only read when the pipeline needs them.
        position_sigma_m: (3,) stated 1-sigma of the camera centre along the world frame's x, y, z axes (m),
            or None when the provider stated nothing (the pipeline then applies its per-source default).
        orientation_sigma_deg: (3,) stated 1-sigma of the orientation error per world axis (degrees): the error
            is a small rotation vector ``d`` (world axes) with ``world_from_cam_true = Exp(d) * world_from_cam``.
        capture_id: the capture session (one receiver, one drive); references of one capture may share
            correlated pose errors. None: unknown (treated as a capture of its own).
        pose_covariance: optional (6, 6) covariance of the pose over [rotation vector ``d`` in world axes (rad),
            camera centre in the world (m)] (the same error model as the two sigma fields, with correlations);
            set by reference registration (``registration.refined_views``) for a refined pose, where it includes
            the capture-common part the images cannot see. None: the sigma fields (diagonal) are all there is.
    """

    ref_id: str
    camera: Camera
    cam_from_world: Rigid3
    load_image: Callable[[], np.ndarray] | None = None
    features: dict[str, Features] = field(default_factory=dict)
    global_descriptor: dict[str, np.ndarray] = field(default_factory=dict)
    attribution: dict[str, Any] = field(default_factory=dict)
    load_features: Callable[[str], Features | None] | None = None
    position_sigma_m: np.ndarray | None = None
    orientation_sigma_deg: np.ndarray | None = None
    capture_id: str | None = None
    pose_covariance: np.ndarray | None = None

    @property
    def world_from_cam(self) -> Rigid3:
        return self.cam_from_world.inverse()


class FrameStatus(str, Enum):
    """Per-frame outcome. ``localized`` and ``propagated`` are claims; everything else is a failure reason."""

    LOCALIZED = "localized"  # the frame has its own PnP support
    PROPAGATED = "propagated"  # no support of its own, placed via the batch's world_from_device + its VIO pose
    NO_NEIGHBOUR = "no_neighbour"  # no frame in the batch with enough baseline to triangulate
    TOO_FEW_TRIANGULATED = "too_few_triangulated"
    NO_CANDIDATES = "no_candidates"
    TOO_FEW_MATCHES = "too_few_matches"
    TOO_FEW_INLIERS = "too_few_inliers"
    REJECTED_INCONSISTENT = "rejected_inconsistent"  # own PnP disagreed with the batch alignment
    TOO_UNCERTAIN = "too_uncertain"  # placed, but its estimated uncertainty is above the claim limits
    BATCH_NOT_LOCALIZED = "batch_not_localized"  # the batch as a whole has no trustworthy alignment

    @property
    def is_claim(self) -> bool:
        return self in (FrameStatus.LOCALIZED, FrameStatus.PROPAGATED)


@dataclass
class FrameResult:
    """The answer for one frame.

    Attributes:
        image_id: as in the query.
        status: outcome (see :class:`FrameStatus`).
        reason: human-readable detail of the status.
        cam_from_world: world-to-camera pose in the reference world, None unless claimed.
        num_inliers: this frame's own PnP inliers (0 if propagated).
        covariance: (6, 6) covariance of world_from_cam, tangent order [rotation (rad), translation (m)],
            perturbation on the right in the camera frame (``world_from_cam ∘ Exp(ξ)``, gtsam's convention, as
            the bundle adjustment, the pose graph and ``cam_covariance_from_device`` produce it); None when
            unknown. The estimate's own covariance (the references' poses taken as exact, uncalibrated).
        accuracy_m: the stated 68 % position radius (metres) of ``uncertainty.stated_covariance(covariance,
            cfg, reference_covariance)``, None when unknown.
        accuracy_deg: same for the orientation (degrees).
        reference_ids: references that supported this frame's PnP inliers.
        reference_covariance: (6, 6), same tangent space as ``covariance``: what the references' own pose errors
            add to it (stated sigmas, refined covariances or the default, through the alignment); None: none.
    """

    image_id: str
    status: FrameStatus
    reason: str = ""
    cam_from_world: Rigid3 | None = None
    num_inliers: int = 0
    covariance: np.ndarray | None = None
    accuracy_m: float | None = None
    accuracy_deg: float | None = None
    reference_ids: list[str] = field(default_factory=list)
    reference_covariance: np.ndarray | None = None

    @property
    def world_from_cam(self) -> Rigid3 | None:
        return None if self.cam_from_world is None else self.cam_from_world.inverse()


@dataclass
class BatchResult:
    """The answer for one batch.

    Attributes:
        frames: one result per query frame, in query order.
        world_from_device: the batch alignment (reference world from device frame), None when not localized.
        status: ``localized`` or a failure reason for the batch.
        reason: detail.
        timings: seconds per stage (keys: ``features``, ``retrieval``, ``neighbours``, ``triangulation``,
            ``matching``, ``pnp``, ``refinement``, ``total``, ...).
        config: the config in force (JSON-compatible dict) and ``config_hash``.
        references_used: ids of the references with inliers, with their inlier counts.
        reference_constraints: metric relative poses of the references this (localized) batch matched, measured
            in its device frame (``registration.BatchConstraint``; the VIO has scale): what later registrations
            of their area may use (docs/registration.md, "Batches as metric constraints"). Empty unless two or
            more references had enough inliers.
        diagnostics: extra numbers (gate values, candidates per frame, ...), JSON-compatible.
    """

    frames: list[FrameResult]
    world_from_device: Rigid3 | None
    status: str
    reason: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    config_hash: str = ""
    references_used: dict[str, int] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    query_id: str | None = None
    reference_constraints: list[Any] = field(default_factory=list)

    @property
    def num_claimed(self) -> int:
        return sum(1 for f in self.frames if f.status.is_claim)
