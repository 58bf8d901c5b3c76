"""What a registration takes and gives: its config, the prior model, batch constraints, pair geometry, results.

Frames: poses are ``cam_from_world`` (OpenCV camera axes); a refined reference's covariance is (6, 6) over
[rotation vector d in world axes (rad), camera centre in the world (m)] (the package docstring). The frame helpers
convert it to and from gtsam's right perturbation of ``world_from_cam`` (body axes).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import Field

from ...geometry import Rigid3, matrix_to_rotvec, rotvec_to_matrix
from ..config import StageConfig
from ..features.base import Features
from ..refinement import adjoint
from ..types import ReferenceView

REGISTRATION_VERSION = "marloc-registration/1"


class RegistrationConfig(StageConfig):
    """How references are paired, matched and registered.

    Attributes:
        neighbours: each reference is paired with this many nearest references (stated camera centres).
        max_distance_m: no pair farther apart than this (stated centres).
        max_axis_angle_deg: no pair whose optical axes differ by more than this (they cannot see the same side).
        min_inliers: a pair needs this many essential-matrix inliers.
        ransac_px: essential-matrix RANSAC threshold (pixels, mean focal length).
        max_points_per_pair: at most this many of a pair's inliers enter the bundle adjustment (bounds its cost;
            the best-scored matches are kept).
        gate_sigma: a pair's relative rotation (and, where the baseline is long enough to tell, its translation
            direction) may differ from the stated poses' by at most this many combined stated sigmas.
        gate_floor_deg: ... and always by this much (the essential matrix's own error).
        pixel_sigma: 1-sigma of a keypoint (pixels) in the first bundle adjustment and the least used after it
            (later solves use the a-posteriori sigma of the previous one's residuals when larger).
        projection_loss_k: Huber threshold of the reprojection factors (in sigmas).
        outlier_px: an observation whose reprojection error exceeds this (or 3.5 a-posteriori sigmas, if more)
            after a solve is dropped.
        min_pair_fit: a pair of which less than this share of observations fits after the solve is rejected.
        min_track_angle_deg: a point needs at least this triangulation angle between two of its views.
        max_iterations: Levenberg-Marquardt iterations per solve.
        solves: at most this many bundle adjustments (the next one only if observations or pairs were dropped).
        guided_sigmas: match inside the stated relative pose's epipolar band this many stated sigmas wide
            (0: free matching only, the default); see :func:`_match_pair`. Measured on kitti02-street noisy-sfm
            at 3 sigmas: 118 accepted pairs instead of 109 and the same refined errors, for ~25x the matching
            time (a dense band per pair at 2048 keypoints) — off.
        threads: pairs matched concurrently (numpy and OpenCV release the GIL).
        max_pair_variance_factor: upper bound of the pairs' a-posteriori variance factor
            (:func:`_pair_variance_factor`), which divides the images' information in the final covariance.
        constraint_rotation_sigma_deg: 1-sigma per axis added to every batch constraint's relative rotation when
            it joins a registration: what a batch's resections of two references disagree by beyond their
            reprojection and VIO-drift covariance (the batch's triangulated structure's own errors, which neither
            models). Measured against the truth (bench/README.md, "Session 9 — anchor"): 9 constraints of kitti00
            noisy-sfm and tum-longoffice noisy-ar off by 0.14–2.25° (rms 1.24°, 0.72° per axis) where they stated
            0.24–0.39° per axis, rotation NEES median 13; with 0.6° added, ~3. The a-posteriori constraint factor
            cannot see it where the constraints alone link their references (the solve then fits them exactly).
    """

    neighbours: int = Field(5, ge=1)
    max_distance_m: float = Field(60.0, gt=0)
    max_axis_angle_deg: float = Field(100.0, gt=0, le=180)
    min_inliers: int = Field(20, ge=8)
    ransac_px: float = Field(3.0, gt=0)
    max_points_per_pair: int = Field(150, ge=8)
    gate_sigma: float = Field(4.0, gt=0)
    gate_floor_deg: float = Field(2.0, ge=0)
    pixel_sigma: float = Field(1.0, gt=0)
    projection_loss_k: float = Field(2.0, gt=0)
    outlier_px: float = Field(4.0, gt=0)
    min_pair_fit: float = Field(0.5, ge=0, le=1)
    min_track_angle_deg: float = Field(1.0, ge=0)
    max_iterations: int = Field(30, ge=1)
    solves: int = Field(2, ge=1)
    guided_sigmas: float = Field(0.0, ge=0)
    threads: int = Field(2, ge=1)
    max_pair_variance_factor: float = Field(100.0, ge=1)
    constraint_rotation_sigma_deg: float = Field(0.6, ge=0)


@dataclass
class PriorModel:
    """What a stated pose is worth where a reference states nothing (per-source defaults are the caller's).

    Attributes:
        default_position_sigma_m: 1-sigma per axis of a camera centre with no stated sigma.
        default_orientation_sigma_deg: 1-sigma per axis of an orientation with no stated sigma.
    """

    default_position_sigma_m: float = 1.0
    default_orientation_sigma_deg: float = 2.0

    def sigmas(self, view: ReferenceView) -> tuple[np.ndarray, np.ndarray]:
        """(3,) position sigma (m) and (3,) orientation sigma (rad), world axes."""
        p = view.position_sigma_m
        o = view.orientation_sigma_deg
        pos = np.full(3, self.default_position_sigma_m) if p is None else np.asarray(p, float).reshape(3)
        rot = np.full(3, self.default_orientation_sigma_deg) if o is None else np.asarray(o, float).reshape(3)
        return np.maximum(pos, 1e-4), np.radians(np.maximum(rot, 1e-4))

    def covariance(self, view: ReferenceView) -> np.ndarray:
        """(6, 6) stated covariance, [rotation vector world axes (rad), camera centre world (m)]."""
        pos, rot = self.sigmas(view)
        return np.diag(np.concatenate([rot**2, pos**2]))


@dataclass
class BatchConstraint:
    """A metric relative pose of two references measured by a localized batch (the VIO has scale).

    A batch whose frames matched references ``a`` and ``b`` places each of them in its device frame (e.g. PnP of
    the batch's metric, device-frame points in the reference's image); their relative pose is then metric and
    independent of the references' stated poses.

    Attributes:
        ref_a, ref_b: reference ids.
        cam_a_from_cam_b: ``world_from_cam_a⁻¹ ∘ world_from_cam_b`` (metres).
        covariance: (6, 6), gtsam tangent of ``cam_a_from_cam_b`` ([rotation (rad), translation (m)], right
            perturbation, i.e. in camera b's axes).
        source: provenance (e.g. the batch's query id).
    """

    ref_a: str
    ref_b: str
    cam_a_from_cam_b: Rigid3
    covariance: np.ndarray
    source: str = ""

    @staticmethod
    def from_device_poses(
        ref_a: str,
        device_from_cam_a: Rigid3,
        cov_a: np.ndarray,
        ref_b: str,
        device_from_cam_b: Rigid3,
        cov_b: np.ndarray,
        source: str = "",
    ) -> BatchConstraint:
        """From both references' poses in one batch's device frame, each with its (6, 6) right-perturbation
        covariance (gtsam order), taken as independent."""
        a_from_b = device_from_cam_a.inverse() @ device_from_cam_b
        A = adjoint(a_from_b.inverse())
        cov = A @ np.asarray(cov_a) @ A.T + np.asarray(cov_b)
        return BatchConstraint(ref_a, ref_b, a_from_b, cov, source)


BATCH_CONSTRAINT_VERSION = "marloc-batch-constraint/1"


@dataclass
class PairGeometry:
    """One reference pair's two-view geometry.

    Attributes:
        i, j: indices into the views.
        status: ``accepted`` or why not.
        num_matches: descriptor matches.
        num_inliers: essential-matrix inliers (cheirality checked).
        cam_j_from_cam_i_R: (3, 3) measured relative rotation (None when not estimated).
        direction_j: (3,) unit translation of cam_j_from_cam_i (camera j axes).
        inliers: (K, 2) keypoint indices (view i, view j) of the inliers kept for the bundle adjustment.
        rotation_disagreement_deg / direction_disagreement_deg: against the stated poses.
        fit: share of its observations that fit the final solve.
    """

    i: int
    j: int
    status: str
    num_matches: int = 0
    num_inliers: int = 0
    cam_j_from_cam_i_R: np.ndarray | None = None
    direction_j: np.ndarray | None = None
    inliers: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    rotation_disagreement_deg: float | None = None
    direction_disagreement_deg: float | None = None
    fit: float | None = None
    two_view_cov: np.ndarray | None = None
    residual: np.ndarray | None = None
    two_view_sigma_px: float | None = None
    chi2: float | None = None

    def summary(self, ids: Sequence[str]) -> dict[str, Any]:
        out: dict[str, Any] = {"a": ids[self.i], "b": ids[self.j], "status": self.status,
                               "matches": self.num_matches, "inliers": self.num_inliers}
        for k in ("rotation_disagreement_deg", "direction_disagreement_deg", "fit", "chi2", "two_view_sigma_px"):
            v = getattr(self, k)
            if v is not None:
                out[k] = round(float(v), 4)
        if self.residual is not None and self.two_view_cov is not None:
            out["rotation_residual_deg"] = round(math.degrees(float(np.linalg.norm(self.residual[:3]))), 4)
            out["direction_residual_deg"] = round(math.degrees(float(np.linalg.norm(self.residual[3:]))), 4)
            out["two_view_rotation_sigma_deg"] = round(
                math.degrees(math.sqrt(max(float(np.trace(self.two_view_cov[:3, :3])) / 3, 0.0))), 4)
        return out


@dataclass
class RegisteredReference:
    """One refined reference pose.

    Attributes:
        ref_id: the reference.
        cam_from_world: refined pose.
        covariance: (6, 6) over [rotation vector world axes (rad), camera centre world (m)] (module docstring),
            including the capture-common part the images cannot see.
        common_covariance: (6, 6) the capture-common part of ``covariance`` (same parametrization): fully
            correlated between the references of one capture.
        provenance: pairs and points that moved it, solver version, time, variance components.
    """

    ref_id: str
    cam_from_world: Rigid3
    covariance: np.ndarray
    common_covariance: np.ndarray
    provenance: dict[str, Any]

    @property
    def position_sigma_m(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance)[3:])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``cam_from_world_qt7`` = [qw, qx, qy, qz, tx, ty, tz]; covariances as 6 rows of 6 over
        [rotation vector world axes (rad), camera centre world (m)]; the provenance as is."""
        return {
            "ref_id": self.ref_id,
            "cam_from_world_qt7": [float(x) for x in self.cam_from_world.to_qt7()],
            "covariance": np.asarray(self.covariance, float).tolist(),
            "common_covariance": np.asarray(self.common_covariance, float).tolist(),
            "covariance_parametrization": "rotvec_world_rad,centre_world_m",
            "provenance": self.provenance,
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> RegisteredReference:
        """Inverse of :meth:`to_dict`."""
        return RegisteredReference(
            d["ref_id"], Rigid3.from_qt7(d["cam_from_world_qt7"]), np.asarray(d["covariance"], float),
            np.asarray(d["common_covariance"], float), dict(d["provenance"]),
        )

    @property
    def orientation_sigma_deg(self) -> np.ndarray:
        return np.degrees(np.sqrt(np.diag(self.covariance)[:3]))


@dataclass
class RegistrationResult:
    """Output of :func:`register_references` / :func:`register_incremental`.

    Attributes:
        references: ref_id -> refined pose (only references that took part in at least one accepted pair or
            batch constraint; the others keep their stated pose and are listed in ``unregistered``).
        unregistered: ref ids without any accepted geometry.
        pairs: every pair tried (:meth:`PairGeometry.summary`).
        variance_components: capture -> {"position": λ, "orientation": λ, "dof_*": ...}: the share of the
            stated variance that the scatter about the registered geometry shows (1: independent errors as
            stated; 0: all capture-common).
        timings: seconds per stage.
        version: solver version.
    """

    references: dict[str, RegisteredReference]
    unregistered: list[str]
    pairs: list[dict[str, Any]]
    variance_components: dict[str, dict[str, float]]
    timings: dict[str, float]
    version: str = REGISTRATION_VERSION


FeaturesFn = Callable[[ReferenceView], Features]


def _centre(T_cfw: Rigid3) -> np.ndarray:
    return -T_cfw.R.T @ T_cfw.t


def _body_from_world_cov(cov_world: np.ndarray, R_wc: np.ndarray) -> np.ndarray:
    """[rotvec world, centre world] covariance -> gtsam right perturbation of world_from_cam (body axes)."""
    J = np.zeros((6, 6))
    J[:3, :3] = R_wc.T
    J[3:, 3:] = R_wc.T
    return J @ cov_world @ J.T


def _world_from_body_cov(cov_body: np.ndarray, R_wc: np.ndarray) -> np.ndarray:
    """gtsam right perturbation of world_from_cam -> [rotvec world, centre world] covariance."""
    J = np.zeros((6, 6))
    J[:3, :3] = R_wc
    J[3:, 3:] = R_wc
    return J @ cov_body @ J.T


def perturb_pose(cam_from_world: Rigid3, d_rot_world: np.ndarray, d_centre_world: np.ndarray) -> Rigid3:
    """``cam_from_world`` of the pose with ``world_from_cam`` moved by Exp(d_rot_world) (left, world axes) and
    its centre by ``d_centre_world`` — the error model of the covariance parametrization above."""
    wfc = cam_from_world.inverse()
    return Rigid3(rotvec_to_matrix(d_rot_world) @ wfc.R, wfc.t + d_centre_world).inverse()


def pose_error_world(est: Rigid3, truth: Rigid3) -> np.ndarray:
    """(6,) error [rotation vector world axes (rad), centre (m)] of ``est`` against ``truth`` (cam_from_world):
    ``world_from_cam_est = Exp(e_rot) ∘ world_from_cam_true`` rotation-wise, ``c_est = c_true + e_pos``."""
    e_rot = matrix_to_rotvec(est.R.T @ truth.R)
    return np.concatenate([e_rot, _centre(est) - _centre(truth)])
