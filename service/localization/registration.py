"""Reference registration: refine the references' poses of an area from their mutual geometry.

Reference poses are measurements (a provider's SfM, GPS + compass, AR tracking), stated with a 1-sigma per axis
and a capture. Overlapping references see the same scene, so their images measure the references' *relative*
poses far better than the stated poses do; the stated poses (priors) fix what images cannot see: the absolute
frame (position, orientation) and, along a chain, the scale. This module

1. pairs every reference with its nearest neighbours (stated camera centres), matches them with the pipeline's
   feature backend, and estimates each pair's essential matrix (relative rotation, translation direction);
   a pair whose geometry contradicts the stated priors beyond their sigmas, or with too few inliers, is rejected;
2. initialises the poses with a pose graph (priors + pair rotations and directions, robust kernel);
3. solves a bundle adjustment of the poses over the pairs' multi-view points (they give the relative scale along
   a chain; points exist only inside the solve, no map is kept), the stated priors and optional metric
   constraints from localized batches (:class:`BatchConstraint`, the VIO has scale); observations and pairs
   that do not fit are dropped and the problem solved again;
4. states each refined pose's covariance from the registration's own residuals: the keypoint sigma a posteriori;
   the pairs' variance factor (each pair's two-view fit against the registered relative pose, ≥ 1), which
   divides the images' information; and per capture the priors' variance components: the solve's marginal
   treats the stated errors as independent (they average down ~σ/√N), which a capture-common error does not
   do, so the share of the stated variance that the scatter of the stated poses about the registered geometry
   cannot show (its posterior mean, :func:`common_share`) is added as a capture-common term.

Frames and conventions: inputs and outputs are ``cam_from_world`` (OpenCV camera axes). A refined reference's
covariance is (6, 6) over **[rotation vector d in world axes (rad), camera centre in the world (m)]** with
``world_from_cam_true = Exp(d) ∘ world_from_cam`` (rotation) and ``c_true = c + δc`` — the parametrization of
``ReferenceView.orientation_sigma_deg`` / ``position_sigma_m``, carried by ``ReferenceView.pose_covariance``.
Quaternions (provenance only) are [qw, qx, qy, qz]. gtsam is used only through ``adapters.gtsam_graph``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import cv2
import numpy as np
from pydantic import Field

from .adapters.gtsam_graph import (
    BetweenFactor,
    ProjectionTracks,
    UnaryFactor,
    bundle_adjust_poses,
    optimize_pose_graph,
)
from .camera import image_to_normalized
from .config import StageConfig
from .epipolar import epipolar_band
from .features.base import FeatureBackend, Features, Matches
from .features.registry import get_backend
from .geometry import Rigid3, matrix_to_rotvec, rotation_angle_deg, rotvec_to_matrix, skew
from .refinement import adjoint
from .types import ReferenceView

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


def _resect(
    points_device: np.ndarray, xy: np.ndarray, focal: float, pixel_floor: float, ransac_px: float | None = None,
    min_inliers: int = 20,
) -> tuple[Rigid3, np.ndarray, float] | None:
    """``device_from_cam`` of a camera from (N, 3) device-frame points and their (N, 2) normalised image
    coordinates: SQPnP (inside RANSAC at ``ransac_px`` pixels, at least ``min_inliers``, when given), then
    Levenberg-Marquardt; its (6, 6) covariance (gtsam right perturbation [ω, v] in the
    camera's axes) from the reprojection Jacobian at the a-posteriori keypoint sigma (redundancy 2N − 6, never
    below ``pixel_floor`` pixels), and that sigma in pixels. None when the solve fails."""
    obj = np.ascontiguousarray(points_device, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 1, 2)
    K = np.eye(3)
    try:
        if ransac_px is not None:  # the batch's correspondences with this reference, not only the alignment's inliers
            ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, reprojectionError=ransac_px / focal,
                                                     iterationsCount=200, confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
            if not ok or inl is None or len(inl) < min_inliers:
                return None
            keep = inl.ravel()
            obj, img = obj[keep], img[keep]
            points_device, xy = np.asarray(points_device)[keep], np.asarray(xy)[keep]
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
            if not ok:
                return None
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    except cv2.error:
        return None
    cfd = Rigid3(rotvec_to_matrix(rvec.ravel()), tvec.ravel())  # cam_from_device
    dfc = cfd.inverse()

    def residuals(T_dfc: Rigid3) -> np.ndarray:
        Xc = T_dfc.inverse().transform(points_device)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (Xc[:, :2] / Xc[:, 2:3] - xy).ravel()

    r0 = residuals(dfc)
    if not np.all(np.isfinite(r0)):
        return None
    h = 1e-6
    J = np.zeros((len(r0), 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        up = residuals(dfc @ Rigid3(rotvec_to_matrix(d[:3]), d[3:]))
        d[k] = -h
        dn = residuals(dfc @ Rigid3(rotvec_to_matrix(d[:3]), d[3:]))
        J[:, k] = (up - dn) / (2 * h)
    dof = len(r0) - 6
    sigma = max(pixel_floor / focal, math.sqrt(float(np.sum(r0**2)) / max(dof, 1)))
    JtJ = J.T @ J
    if dof < 10 or np.linalg.cond(JtJ) > 1e12:
        return None
    return dfc, sigma**2 * np.linalg.inv(JtJ), sigma * focal


def batch_constraints_from_correspondences(
    points_device: np.ndarray,
    points2D: np.ndarray,
    ref_idx: np.ndarray,
    references: Sequence[ReferenceView],
    vio_rot_deg: float,
    vio_trans_frac: float,
    source: str = "",
    min_inliers: int = 20,
    max_references: int = 5,
    max_pixel_sigma: float = 3.0,
    ransac_px: float | None = None,
    steps: int = 1,
) -> list[BatchConstraint]:
    """Metric relative poses of the references a localized batch matched (the VIO has scale).

    Each reference with at least ``min_inliers`` of the batch's inlier correspondences (device-frame points of
    the batch's own structure ↔ the reference's keypoints) is resected in the device frame (:func:`_resect`; its
    stated pose is not used); every pair of the ``max_references`` best supported gives a
    :class:`BatchConstraint` (:meth:`BatchConstraint.from_device_poses`), its covariance the two resections'
    plus what the VIO's own errors add to the structure the resections stand on (the two references are mostly
    seen from different frames of the batch): its rotation drift over the batch, ``vio_rot_deg`` · √``steps`` per
    axis, on the rotation and, over the references' distance d, on the translation, plus ``vio_trans_frac`` · d
    per axis for the scale (one step's fraction: conservative, the scale comes from several steps).

    Args:
        points_device: (M, 3) inlier points in the device frame (m).
        points2D: (M, 2) their pixels in reference ``ref_idx[m]``.
        ref_idx: (M,) index into ``references``.
        references: the batch's candidate references (cameras, ids).
        vio_rot_deg, vio_trans_frac: the batch's VIO noise per step (degrees; fraction of the step).
        steps: the batch's VIO steps (frames − 1).
        source: provenance of the constraints (e.g. the batch's query id).
        max_pixel_sigma: a resection whose a-posteriori keypoint sigma exceeds this (pixels) is not used.
        ransac_px: resect each reference inside RANSAC at this threshold (pixels): for correspondences that are
            not all inliers (a batch's with every reference it matched); None: all are used.

    Returns:
        The constraints (``ref_a`` < ``ref_b`` by id), none when fewer than two references qualify.
    """
    ref_idx = np.asarray(ref_idx, dtype=np.int64)
    ids, counts = np.unique(ref_idx, return_counts=True)
    order = [int(r) for r, c in sorted(zip(ids, counts, strict=True), key=lambda rc: -rc[1]) if c >= min_inliers]
    resected: list[tuple[str, Rigid3, np.ndarray]] = []
    for r in order[:max_references]:
        sel = ref_idx == r
        v = references[r]
        xy = image_to_normalized(v.camera, np.asarray(points2D, dtype=np.float64)[sel])
        got = _resect(np.asarray(points_device, dtype=np.float64)[sel], xy, v.camera.mean_focal, 0.5, ransac_px,
                      min_inliers)  # fmt: skip
        if got is None or got[2] > max_pixel_sigma:
            continue
        resected.append((v.ref_id, got[0], got[1]))
    resected.sort(key=lambda x: x[0])
    out: list[BatchConstraint] = []
    vio_rot = math.radians(vio_rot_deg) ** 2 * max(steps, 1)  # the structure's rotation drift over the batch
    for a in range(len(resected)):
        for b in range(a + 1, len(resected)):
            ia, Ta, Ca = resected[a]
            ib, Tb, Cb = resected[b]
            c = BatchConstraint.from_device_poses(ia, Ta, Ca, ib, Tb, Cb, source)
            d = float(np.linalg.norm(c.cam_a_from_cam_b.t))
            var_t = (vio_trans_frac * d) ** 2 + vio_rot * d**2  # scale, and the drift's rotation over the distance
            c.covariance = c.covariance + np.diag([vio_rot] * 3 + [var_t] * 3)
            out.append(c)
    return out


def constraints_of_alignment(
    est: Any, batch: Any, references: Sequence[ReferenceView], vio_rot_deg: float, vio_trans_frac: float,
    gate_sigma: float = 4.0,
) -> list[BatchConstraint]:
    """``BatchResult.reference_constraints`` of a localized batch: :func:`batch_constraints_from_correspondences`
    on all its correspondences (``est``: ``pnp.AlignmentEstimate``; each reference resected inside its own RANSAC,
    so that references whose stated poses disagree — which the alignment's consensus keeps out — are measured
    too), with the batch's own VIO noise (``batch.vio_sigma``) or the given defaults. A constraint whose relative
    rotation contradicts the two references' stated poses beyond ``gate_sigma`` combined stated sigmas (a wrong
    match) is dropped. A failure here never fails the batch: no constraints."""
    corr = est.correspondences
    if len(np.unique(corr.ref_idx)) < 2:
        return []
    tf = (batch.vio_sigma or {}).get("trans_frac", vio_trans_frac)
    rd = (batch.vio_sigma or {}).get("rot_deg", vio_rot_deg)
    try:
        cons = batch_constraints_from_correspondences(
            corr.points_device, corr.points2D, corr.ref_idx, references, rd, tf, source=batch.query_id or "",
            ransac_px=4.0, steps=max(len(batch.frames) - 1, 1),
        )
    except (np.linalg.LinAlgError, ValueError):
        return []
    by_id = {v.ref_id: v for v in references}
    prior = PriorModel()
    out = []
    for c in cons:
        va, vb = by_id[c.ref_a], by_id[c.ref_b]
        stated = va.cam_from_world @ vb.cam_from_world.inverse()  # cam_a_from_cam_b
        sr = math.degrees(math.sqrt(float(np.mean(prior.sigmas(va)[1] ** 2) + np.mean(prior.sigmas(vb)[1] ** 2))))
        if rotation_angle_deg(stated.R.T @ c.cam_a_from_cam_b.R) <= max(2.0, gate_sigma * sr * math.sqrt(3.0)):
            out.append(c)
    return out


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


def select_pairs(
    views: Sequence[ReferenceView], conf: RegistrationConfig, only: set[int] | None = None,
    among: set[int] | None = None,
) -> list[tuple[int, int]]:
    """Candidate pairs (i < j): each view with its ``conf.neighbours`` nearest (stated centres) within
    ``max_distance_m`` whose optical axes differ by at most ``max_axis_angle_deg``. ``only``: pairs touching
    these views; ``among``: both views in this set."""
    n = len(views)
    idx = sorted(among) if among is not None else list(range(n))
    C = np.array([_centre(views[k].cam_from_world) for k in idx]).reshape(-1, 3)
    Z = np.array([views[k].cam_from_world.R[2] for k in idx]).reshape(-1, 3)  # optical axis in the world
    cos_max = math.cos(math.radians(conf.max_axis_angle_deg))
    out: set[tuple[int, int]] = set()
    for a, i in enumerate(idx):
        if only is not None and i not in only:
            continue
        d = np.linalg.norm(C - C[a], axis=1)
        ok = (d <= conf.max_distance_m) & (Z @ Z[a] >= cos_max)
        ok[a] = False
        cand = np.flatnonzero(ok)
        for b in cand[np.argsort(d[cand])][: conf.neighbours]:
            j = idx[int(b)]
            out.add((min(i, j), max(i, j)))
    return sorted(out)


def _match_pair(
    i: int, j: int, views: Sequence[ReferenceView], feats: Sequence[Features], backend: FeatureBackend,
    sig_pos: np.ndarray, sig_rot: np.ndarray, conf: RegistrationConfig,
) -> Matches:
    """Descriptor matches of a pair, searched inside the epipolar band of the stated relative pose widened by
    ``guided_sigmas`` of its stated uncertainty (fewer distractors for the ratio test), or freely when the band
    would say little (a baseline short against the position sigmas, or wider than a quarter of the image)."""
    if conf.guided_sigmas > 0:
        vi, vj = views[i], views[j]
        Ti, Tj = vi.cam_from_world, vj.cam_from_world
        base = float(np.linalg.norm(_centre(Ti) - _centre(Tj)))
        sp = math.sqrt(np.mean(sig_pos[i] ** 2) + np.mean(sig_pos[j] ** 2))
        sr = math.sqrt(np.mean(sig_rot[i] ** 2) + np.mean(sig_rot[j] ** 2))
        if base > 3.0 * sp:
            ang = math.hypot(sr, math.sqrt(2.0) * sp / base)
            f = max(vi.camera.mean_focal, vj.camera.mean_focal)
            band = conf.guided_sigmas * f * math.tan(min(ang, 1.0)) + conf.ransac_px
            if band < 0.25 * max(vi.camera.width, vj.camera.width):
                allowed = epipolar_band(feats[i].keypoints, feats[j].keypoints, vi.camera, vj.camera,
                                        Tj @ Ti.inverse(), band)
                if allowed is not None:
                    return backend.match_guided(feats[i], feats[j], allowed)
    return backend.match(feats[i], feats[j])


def _pair_geometry(
    i: int, j: int, views: Sequence[ReferenceView], feats: Sequence[Features], matches: Matches,
    sig_pos: np.ndarray, sig_rot: np.ndarray, conf: RegistrationConfig,
) -> PairGeometry:
    """Essential matrix of one matched pair, gated against the stated poses."""
    pg = PairGeometry(i, j, "accepted", num_matches=len(matches))
    if len(matches) < conf.min_inliers:
        pg.status = "too_few_matches"
        return pg
    vi, vj = views[i], views[j]
    xi = image_to_normalized(vi.camera, feats[i].keypoints[matches.indices[:, 0]].astype(np.float64))
    xj = image_to_normalized(vj.camera, feats[j].keypoints[matches.indices[:, 1]].astype(np.float64))
    f = 0.5 * (vi.camera.mean_focal + vj.camera.mean_focal)
    E, mask = cv2.findEssentialMat(xi, xj, np.eye(3), method=cv2.RANSAC, prob=0.9999,
                                   threshold=conf.ransac_px / f)
    if E is None or E.shape != (3, 3) or mask is None:
        pg.status = "no_essential_matrix"
        return pg
    _, R, t, mask2 = cv2.recoverPose(E, xi, xj, np.eye(3), mask=mask.copy())
    inl = np.flatnonzero(mask2.ravel() > 0)
    pg.num_inliers = len(inl)
    if len(inl) < conf.min_inliers:
        pg.status = "too_few_inliers"
        return pg
    pg.cam_j_from_cam_i_R = R
    pg.direction_j = t.ravel() / max(np.linalg.norm(t), 1e-12)
    # Against the stated poses: relative rotation and (long baselines) direction.
    Ti, Tj = vi.cam_from_world, vj.cam_from_world
    R_stated = Tj.R @ Ti.R.T
    pg.rotation_disagreement_deg = rotation_angle_deg(R @ R_stated.T)
    sr = math.degrees(math.sqrt(np.mean(sig_rot[i] ** 2) + np.mean(sig_rot[j] ** 2)))
    if pg.rotation_disagreement_deg > max(conf.gate_floor_deg, conf.gate_sigma * sr * math.sqrt(3.0)):
        pg.status = "rotation_disagrees_with_priors"
        return pg
    ci, cj = _centre(Ti), _centre(Tj)
    base = float(np.linalg.norm(ci - cj))
    sp = math.sqrt(np.mean(sig_pos[i] ** 2) + np.mean(sig_pos[j] ** 2))
    if base > 3.0 * conf.gate_sigma * sp:  # the stated direction means something
        d_stated = Tj.R @ (ci - cj) / base
        pg.direction_disagreement_deg = math.degrees(math.acos(float(np.clip(d_stated @ pg.direction_j, -1, 1))))
        s_dir = math.degrees(math.hypot(math.sqrt(2.0) * sp / base, math.radians(sr)))
        if pg.direction_disagreement_deg > max(conf.gate_floor_deg, conf.gate_sigma * s_dir * math.sqrt(2.0)):
            pg.status = "direction_disagrees_with_priors"
            return pg
    keep = inl
    if len(keep) > conf.max_points_per_pair:
        keep = keep[np.argsort(-matches.scores[keep], kind="stable")[: conf.max_points_per_pair]]
    pg.inliers = matches.indices[keep].astype(np.int64)
    return pg


def _sampson(R: np.ndarray, t: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(N,) signed Sampson distances (normalised units) of matches x1 (view i) ↔ x2 (view j), (N, 2) normalised
    coordinates, under ``cam_j_from_cam_i`` = (R, t) (t up to scale): first-order geometric distance in both
    images jointly, so its variance under isotropic keypoint noise σ in both images is σ²."""
    E = skew(t) @ R
    h1 = np.hstack([x1, np.ones((len(x1), 1))])
    h2 = np.hstack([x2, np.ones((len(x2), 1))])
    Ex1 = h1 @ E.T
    Etx2 = h2 @ E
    den = np.sqrt(Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2)
    return np.sum(h2 * Ex1, axis=1) / np.maximum(den, 1e-15)


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane perpendicular to the unit vector ``t``."""
    a = np.eye(3)[int(np.argmin(np.abs(t)))]
    b1 = np.cross(t, a)
    b1 /= np.linalg.norm(b1)
    return np.stack([b1, np.cross(t, b1)], axis=1)


def _two_view_fit(
    R0: np.ndarray, t0: np.ndarray, x1: np.ndarray, x2: np.ndarray, sigma_floor: float, iterations: int = 6,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Least-squares relative pose of one pair from its inlier matches alone (Gauss-Newton on the Sampson
    distances, starting at the essential matrix's R0, t0).

    Args:
        R0, t0: ``cam_j_from_cam_i`` rotation (3, 3) and unit translation (3,) (camera j axes).
        x1, x2: (N, 2) normalised coordinates of the matches in views i and j.
        sigma_floor: the least keypoint sigma (normalised units) used for the covariance.

    Returns:
        R (3, 3), unit t (3,), (5, 5) covariance over [ω (rad; ``R_true = Exp(ω) R``, camera j axes), β (the
        direction's perturbation in :func:`_tangent_basis` of t)], and the a-posteriori keypoint sigma
        (normalised units, its redundancy N − 5; never below ``sigma_floor``).
    """
    R, t = R0.copy(), t0 / np.linalg.norm(t0)
    h = 1e-6

    def jac(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        B = _tangent_basis(t)
        r0 = _sampson(R, t, x1, x2)
        J = np.zeros((len(x1), 5))
        for k in range(5):
            d = np.zeros(5)
            d[k] = h
            up = _sampson(rotvec_to_matrix(d[:3]) @ R, _unit(t + B @ d[3:]), x1, x2)
            d[k] = -h
            dn = _sampson(rotvec_to_matrix(d[:3]) @ R, _unit(t + B @ d[3:]), x1, x2)
            J[:, k] = (up - dn) / (2 * h)
        return r0, J

    for _ in range(iterations):
        r0, J = jac(R, t)
        try:
            step = -np.linalg.lstsq(J, r0, rcond=None)[0]
        except np.linalg.LinAlgError:
            break
        B = _tangent_basis(t)
        R = rotvec_to_matrix(step[:3]) @ R
        t = _unit(t + B @ step[3:])
        if np.linalg.norm(step) < 1e-10:
            break
    r0, J = jac(R, t)
    n = len(r0)
    sigma = max(sigma_floor, math.sqrt(float(np.sum(r0**2)) / max(n - 5, 1)))
    try:
        cov = sigma**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((5, 5), np.nan)
    return R, t, cov, sigma


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-15)


def _pair_residuals(
    pairs: Sequence[PairGeometry], views: Sequence[ReferenceView], feats: Sequence[Features],
    wfc: Sequence[Rigid3], sigma_floor_px: float,
) -> None:
    """Per accepted pair: its two-view least-squares relative pose (:func:`_two_view_fit`, its inliers alone),
    the keypoint-noise covariance of it, and its residual against the registered poses ``wfc``
    (``world_from_cam``): ``residual`` (5,) = [ω: R_registered = Exp(ω) R_two_view (camera j axes, rad),
    β: the registered direction in the two-view direction's tangent basis], ``chi2`` = residualᵀ cov⁻¹ residual
    (5 dof when the registration did not follow the pair)."""
    for p in pairs:
        if p.status != "accepted" or p.cam_j_from_cam_i_R is None or len(p.inliers) < 8:
            continue
        vi, vj = views[p.i], views[p.j]
        x1 = image_to_normalized(vi.camera, feats[p.i].keypoints[p.inliers[:, 0]].astype(np.float64))
        x2 = image_to_normalized(vj.camera, feats[p.j].keypoints[p.inliers[:, 1]].astype(np.float64))
        f = 0.5 * (vi.camera.mean_focal + vj.camera.mean_focal)
        R, t, cov, sig = _two_view_fit(p.cam_j_from_cam_i_R, p.direction_j, x1, x2, sigma_floor_px / f)
        cj, ci = wfc[p.j].inverse(), wfc[p.i]
        rel = cj @ ci  # cam_j_from_cam_i registered
        w = matrix_to_rotvec(rel.R @ R.T)
        b = _tangent_basis(t).T @ (_unit(rel.t) - t)
        p.two_view_cov = cov
        p.residual = np.concatenate([w, b])
        p.two_view_sigma_px = sig * f
        try:
            p.chi2 = float(p.residual @ np.linalg.solve(cov, p.residual))
        except np.linalg.LinAlgError:
            p.chi2 = None


def _pair_variance_factor(pairs: Sequence[PairGeometry], max_factor: float) -> float:
    """A-posteriori variance factor (≥ 1) of the images' relative-pose information, from the accepted pairs'
    two-view residuals against the registration (:func:`_pair_residuals`).

    Under the keypoint model each pair's χ² (5 dof) has expectation 5 r, r the pairs' redundancy share: the
    registration has 6 unknowns per linked view less the 7 (frame and scale) per connected group that pairs
    cannot fix, against 5 per pair: r = 1 − (6 V − 7 G) / (5 P). The factor is robust (the median χ² against
    the median of χ²₅ scaled by r, so one wrong pair that the robust solve kept does not inflate every
    reference) and never below 1; a tree of pairs (r ≤ 0.1) checks nothing and keeps 1. A factor above 1 says
    the pairs disagree with each other more than their keypoints explain (camera-model error, rolling shutter,
    a scene that moved): the images then carry less information on the poses than the keypoint sigma says."""
    acc = [p for p in pairs if p.status == "accepted" and p.chi2 is not None and math.isfinite(p.chi2)]
    if len(acc) < 3:
        return 1.0
    nodes = sorted({p.i for p in acc} | {p.j for p in acc})
    parent = {n: n for n in nodes}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for p in acc:
        parent[find(p.i)] = find(p.j)
    groups = len({find(n) for n in nodes})
    r = 1.0 - (6 * len(nodes) - 7 * groups) / (5 * len(acc))
    if r <= 0.1:
        return 1.0
    chi_median_5 = 4.3515  # median of χ² with 5 degrees of freedom
    k = float(np.median([p.chi2 for p in acc])) / (r * chi_median_5)
    return float(min(max(k, 1.0), max_factor))


def _pose_graph_init(
    views: Sequence[ReferenceView], pairs: Sequence[PairGeometry], prior_cov_world: Sequence[np.ndarray],
    constraints: Sequence[tuple[int, int, BatchConstraint]],
) -> list[Rigid3]:
    """world_from_cam initial poses: stated priors + pair rotations and directions (baseline length from the
    stated poses, loosely), robust."""
    wfc = [v.cam_from_world.inverse() for v in views]
    unary = [UnaryFactor(k, wfc[k], _body_from_world_cov(prior_cov_world[k], wfc[k].R)) for k in range(len(views))]
    between: list[BetweenFactor] = []
    for p in pairs:
        if p.status != "accepted":
            continue
        i, j = p.i, p.j
        R_ij = p.cam_j_from_cam_i_R.T  # cam_i_from_cam_j
        d_i = -R_ij @ p.direction_j  # centre of j in camera i axes (unit)
        base = float(np.linalg.norm(wfc[i].t - wfc[j].t))
        s_along = math.sqrt(prior_cov_world[i][3:, 3:].trace() / 3 + prior_cov_world[j][3:, 3:].trace() / 3)
        d_j = R_ij.T @ d_i
        s_perp = max(base, 1e-3) * math.radians(0.5)
        cov_t = s_perp**2 * (np.eye(3) - np.outer(d_j, d_j)) + (s_along**2 + s_perp**2) * np.outer(d_j, d_j)
        cov = np.zeros((6, 6))
        cov[:3, :3] = np.eye(3) * math.radians(0.2) ** 2
        cov[3:, 3:] = cov_t
        between.append(BetweenFactor(i, j, Rigid3(R_ij, d_i * base), cov))
    for i, j, c in constraints:
        between.append(BetweenFactor(i, j, c.cam_a_from_cam_b, c.covariance))
    poses, _, _ = optimize_pose_graph(wfc, unary, between, unary_loss="none", between_loss="cauchy",
                                      between_loss_k=2.0, compute_marginals=False)
    return poses


def _tracks(pairs: Sequence[PairGeometry], n_kp: Sequence[int]) -> list[list[tuple[int, int]]]:
    """Union of the pairs' inlier matches into multi-view tracks [(view, keypoint), ...]; a track that holds two
    keypoints of one view is dropped."""
    offs = np.concatenate([[0], np.cumsum(n_kp)]).astype(np.int64)
    parent: dict[int, int] = {}

    def find(a: int) -> int:
        root = a
        while parent[root] != root:
            root = parent[root]
        while parent[a] != root:
            parent[a], a = root, parent[a]
        return root

    for p in pairs:
        if p.status != "accepted":
            continue
        for ki, kj in p.inliers:
            a, b = int(offs[p.i] + ki), int(offs[p.j] + kj)
            parent.setdefault(a, a)
            parent.setdefault(b, b)
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for node in parent:
        groups.setdefault(find(node), []).append(node)
    out = []
    for nodes in groups.values():
        v = np.searchsorted(offs, np.asarray(nodes), side="right") - 1
        if len(nodes) < 2 or len(set(v.tolist())) != len(nodes):
            continue
        out.append([(int(a), int(nd - offs[a])) for a, nd in zip(v, nodes, strict=True)])
    return out


def _triangulate_tracks(
    tracks: list[list[tuple[int, int]]], xy: Sequence[np.ndarray], wfc: Sequence[Rigid3], conf: RegistrationConfig,
    focal: float,
) -> tuple[np.ndarray, list[int]]:
    """Multi-view DLT of each track at the given poses; (P, 3) points and the indices of the tracks kept
    (in front of every camera, wide enough, reprojecting within a loose gate)."""
    cfw = [T.inverse() for T in wfc]
    pts, kept = [], []
    min_sin = math.sin(math.radians(conf.min_track_angle_deg))
    gate = 4.0 * conf.outlier_px / focal
    for t, tr in enumerate(tracks):
        A = []
        for v, k in tr:
            P = np.hstack([cfw[v].R, cfw[v].t[:, None]])
            x, y = xy[v][k]
            A.append(x * P[2] - P[0])
            A.append(y * P[2] - P[1])
        _, _, vt = np.linalg.svd(np.asarray(A))
        Xh = vt[-1]
        if abs(Xh[3]) < 1e-12:
            continue
        X = Xh[:3] / Xh[3]
        rays, ok = [], True
        for v, k in tr:
            Xc = cfw[v].R @ X + cfw[v].t
            if Xc[2] <= 1e-6 or np.linalg.norm(Xc[:2] / Xc[2] - xy[v][k]) > gate:
                ok = False
                break
            rays.append((X - wfc[v].t) / np.linalg.norm(X - wfc[v].t))
        if not ok:
            continue
        R = np.asarray(rays)
        cross = np.linalg.norm(np.cross(R[:, None, :], R[None, :, :]), axis=2)
        if cross.max() < min_sin:
            continue
        pts.append(X)
        kept.append(t)
    return np.asarray(pts).reshape(-1, 3), kept


def _features_fn(backend: FeatureBackend) -> FeaturesFn:
    """Features of a view for ``backend``: the view's own, else its ``load_features``, else extracted (kept on
    the view, as the pipeline does)."""

    def get(view: ReferenceView) -> Features:
        key = backend.key
        f = view.features.get(key)
        if f is None and view.load_features is not None:
            f = view.load_features(key)
        if f is None:
            if view.load_image is None:
                raise ValueError(f"reference {view.ref_id} has no {key} features and no image")
            f = backend.extract(view.load_image())
        view.features[key] = f
        return f

    return get


def common_share(lam: float, dof: float) -> float:
    """Posterior mean of a capture's common share ρ ∈ [0, 1] of its stated variance, given its variance component
    ``lam`` (λ̂ ≈ 1 − ρ, standard error √(2 / dof)) and a flat prior on ρ: the mean of N(1 − λ̂, 2 / dof)
    truncated to [0, 1]. No degrees of freedom (nothing checks the priors): 0.5, the prior mean."""
    if not (dof > 1e-9 and math.isfinite(lam)):
        return 0.5
    s = math.sqrt(2.0 / dof)
    mu = 1.0 - lam
    a, b = (0.0 - mu) / s, (1.0 - mu) / s

    def phi(x: float) -> float:
        return math.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)

    def Phi(x: float) -> float:
        return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))

    z = Phi(b) - Phi(a)
    if z < 1e-12:  # far outside [0, 1]: the nearer end
        return 0.0 if mu < 0.5 else 1.0
    return float(min(max(mu + s * (phi(a) - phi(b)) / z, 0.0), 1.0))


def _variance_components(
    idx: Sequence[int], stated: Sequence[Rigid3], refined: Sequence[Rigid3], prior_cov: Sequence[np.ndarray],
    post_cov: Sequence[np.ndarray],
) -> dict[str, float]:
    """Share λ of the stated variance that the scatter of the stated poses about the refined ones shows
    (redundancy-weighted: E[e²] = σ²_prior − σ²_post per axis under the stated model)."""
    out: dict[str, float] = {}
    for name, sl in (("orientation", slice(0, 3)), ("position", slice(3, 6))):
        num = den = 0.0
        for k in idx:
            if name == "position":
                e = stated[k].inverse().t - refined[k].inverse().t
            else:
                e = matrix_to_rotvec(stated[k].R.T @ refined[k].R)  # R_wc_stated · R_wc_refinedᵀ, world axes
            pv = np.diag(prior_cov[k])[sl]
            qv = np.diag(post_cov[k])[sl]
            red = np.clip(1.0 - qv / pv, 0.0, 1.0)
            num += float(np.sum(e**2 / pv))
            den += float(np.sum(red))
        out[name] = num / den if den > 1e-9 else 1.0
        out[f"dof_{name}"] = den
    return out


def _constraint_variance_factor(
    constraints: Sequence[tuple[int, int, BatchConstraint]], wfc: Sequence[Rigid3], max_factor: float,
) -> float:
    """A-posteriori variance factor (≥ 1) of the batch constraints: the median of their χ² (6 dof) against the
    registered relative poses (``wfc``: ``world_from_cam``) over the median of χ²₆. The registration's relative
    poses come mostly from the images and priors, so the χ² is nearly against an independent estimate
    (redundancy ~1; where the constraints alone carry a pair, less, and the factor is a lower bound). A factor
    above 1 says the constraints' stated covariance (resection + VIO) under-states what they disagree by (the
    device-frame structure's own errors); the final solve and covariance use it."""
    chi = []
    for i, j, c in constraints:
        d = c.cam_a_from_cam_b.inverse() @ (wfc[i].inverse() @ wfc[j])
        e = np.concatenate([matrix_to_rotvec(d.R), d.t])
        try:
            chi.append(float(e @ np.linalg.solve(np.asarray(c.covariance, float), e)))
        except np.linalg.LinAlgError:
            continue
    if not chi:
        return 1.0
    chi_median_6 = 5.3481  # median of χ² with 6 degrees of freedom
    return float(min(max(float(np.median(chi)) / chi_median_6, 1.0), max_factor))


def _pair_fits(pairs: Sequence[PairGeometry], good_obs: set[tuple[int, int]], min_fit: float) -> bool:
    """Each accepted pair's fit: the share of its inliers whose both observations are kept and fit the solve; a
    pair below ``min_fit`` is rejected (``does_not_fit_registration``). True when one was."""
    changed = False
    for p in pairs:
        if p.status != "accepted":
            continue
        fit = [((p.i, int(a)) in good_obs) and ((p.j, int(b)) in good_obs) for a, b in p.inliers]
        p.fit = float(np.mean(fit)) if fit else 0.0
        if p.fit < min_fit:
            p.status = "does_not_fit_registration"
            changed = True
    return changed


def _pairs_check(
    pairs: Sequence[PairGeometry], views: Sequence[ReferenceView], feats: Sequence[Features],
    wfc: Sequence[Rigid3], conf: RegistrationConfig, timings: dict[str, float],
) -> float:
    """The pairs' own a-posteriori variance factor (:func:`_pair_variance_factor`): each pair's two-view
    relative pose against the registered one (:func:`_pair_residuals`)."""
    t0 = time.perf_counter()
    _pair_residuals(pairs, views, feats, wfc, conf.pixel_sigma)
    k = _pair_variance_factor(pairs, conf.max_pair_variance_factor)
    timings["pair_residuals"] = timings.get("pair_residuals", 0.0) + time.perf_counter() - t0
    timings["pair_variance_factor"] = k
    return k


def _solve(
    views: Sequence[ReferenceView], feats: Sequence[Features], pairs: list[PairGeometry],
    prior_cov: Sequence[np.ndarray], constraints: Sequence[tuple[int, int, BatchConstraint]],
    conf: RegistrationConfig, timings: dict[str, float],
) -> tuple[list[Rigid3], list[np.ndarray | None], int, list[int]]:
    """Pose graph initialisation + bundle adjustment(s); returns world_from_cam poses, their (6, 6) marginals
    (gtsam tangent), the number of points, and per view the number of observations."""
    t0 = time.perf_counter()
    init = _pose_graph_init(views, pairs, prior_cov, constraints)
    timings["pose_graph"] = timings.get("pose_graph", 0.0) + time.perf_counter() - t0
    wfc_stated = [v.cam_from_world.inverse() for v in views]
    unary = [UnaryFactor(k, wfc_stated[k], _body_from_world_cov(prior_cov[k], wfc_stated[k].R))
             for k in range(len(views))]
    between = [BetweenFactor(i, j, c.cam_a_from_cam_b, c.covariance) for i, j, c in constraints]
    xy = [image_to_normalized(v.camera, f.keypoints.astype(np.float64)) if len(f) else np.zeros((0, 2))
          for v, f in zip(views, feats, strict=True)]
    focal = float(np.mean([v.camera.mean_focal for v in views]))
    poses = init
    sigma_px = conf.pixel_sigma
    dropped: set[tuple[int, int]] = set()
    for solve in range(conf.solves):
        t0 = time.perf_counter()
        tracks = _tracks(pairs, [len(f) for f in feats])
        tracks = [[o for o in tr if o not in dropped] for tr in tracks]
        tracks = [tr for tr in tracks if len(tr) >= 2]
        pts, kept = _triangulate_tracks(tracks, xy, poses, conf, focal)
        tracks = [tracks[t] for t in kept]
        obs = [(v, p, k) for p, tr in enumerate(tracks) for v, k in tr]
        obs_v = np.array([o[0] for o in obs], np.int64)
        obs_p = np.array([o[1] for o in obs], np.int64)
        obs_xy = np.array([xy[v][k] for v, _, k in obs]).reshape(-1, 2)
        timings["tracks"] = timings.get("tracks", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        last = solve == conf.solves - 1
        res = bundle_adjust_poses(
            poses, unary, ProjectionTracks(pts, obs_v, obs_p, obs_xy, sigma_px / focal), between,
            projection_loss_k=conf.projection_loss_k, max_iterations=conf.max_iterations, compute_marginals=False,
        )
        timings["bundle_adjustment"] = timings.get("bundle_adjustment", 0.0) + time.perf_counter() - t0
        poses = res.poses
        r_px = res.residuals * focal
        sigma_px = max(conf.pixel_sigma, _pixel_sigma(r_px, len(pts), len(views), 3.0 * conf.outlier_px))
        bad = r_px > max(conf.outlier_px, 3.5 * sigma_px)
        new_drop = {(int(obs_v[m]), int(obs[m][2])) for m in np.flatnonzero(bad)}
        # pair fit: share of a pair's inliers whose both observations are kept and fit
        good_obs = {(int(obs_v[m]), int(obs[m][2])) for m in np.flatnonzero(~bad)}
        changed = _pair_fits(pairs, good_obs, conf.min_pair_fit) or bool(new_drop - dropped)
        dropped |= new_drop
        if not changed or last:
            break
    k_pairs = _pairs_check(pairs, views, feats, poses, conf, timings)
    k_cons = _constraint_variance_factor(constraints, poses, conf.max_pair_variance_factor)
    timings["constraint_variance_factor"] = k_cons
    between = [BetweenFactor(i, j, c.cam_a_from_cam_b, c.covariance * k_cons) for i, j, c in constraints]
    t0 = time.perf_counter()
    # Final solve at the converged poses with the marginals (points re-triangulated, fitting observations only);
    # the images' information divided by the pairs' variance factor (keypoint sigma × √k).
    timings["pixel_sigma_estimated"] = sigma_px
    sigma_px *= math.sqrt(k_pairs)
    tracks = _tracks(pairs, [len(f) for f in feats])
    tracks = [[o for o in tr if o not in dropped] for tr in tracks]
    tracks = [tr for tr in tracks if len(tr) >= 2]
    pts, kept = _triangulate_tracks(tracks, xy, poses, conf, focal)
    tracks = [tracks[t] for t in kept]
    obs = [(v, p, k) for p, tr in enumerate(tracks) for v, k in tr]
    obs_v = np.array([o[0] for o in obs], np.int64)
    res = bundle_adjust_poses(
        poses, unary,
        ProjectionTracks(pts, obs_v, np.array([o[1] for o in obs], np.int64),
                         np.array([xy[v][k] for v, _, k in obs]).reshape(-1, 2), sigma_px / focal),
        between, projection_loss_k=conf.projection_loss_k, max_iterations=conf.max_iterations,
        compute_marginals=True,
    )
    timings["bundle_adjustment"] = timings.get("bundle_adjustment", 0.0) + time.perf_counter() - t0
    obs_per_view = np.bincount(obs_v, minlength=len(views)).tolist() if len(obs_v) else [0] * len(views)
    return res.poses, res.covariances, len(pts), obs_per_view


def _pixel_sigma(r_px: np.ndarray, n_points: int, n_views: int, gate_px: float) -> float:
    """A-posteriori keypoint sigma (pixels) from a solve's reprojection residual norms: Σ r² over the
    observations within ``gate_px`` divided by their redundancy (2 per observation less 3 per point and 6 per
    view), so short tracks (few degrees of freedom left) are not mistaken for precise keypoints."""
    ok = np.isfinite(r_px) & (r_px <= gate_px)
    dof = 2 * int(ok.sum()) - 3 * n_points - 6 * n_views
    if dof < 20:
        return 0.0
    return float(math.sqrt(np.sum(r_px[ok] ** 2) / dof))


def _register(
    views: Sequence[ReferenceView], feats: Sequence[Features], pair_idx: Sequence[tuple[int, int]],
    backend: FeatureBackend, prior_cov: Sequence[np.ndarray],
    stated_cov: Sequence[np.ndarray], conf: RegistrationConfig, prior_model: PriorModel,
    batch_constraints: Sequence[BatchConstraint] | None, report: set[int] | None,
    fixed_components: dict[str, dict[str, float]] | None, timings: dict[str, float],
) -> RegistrationResult:
    ids = [v.ref_id for v in views]
    sig = [prior_model.sigmas(v) for v in views]
    sig_pos = np.array([s[0] for s in sig]).reshape(-1, 3)
    sig_rot = np.array([s[1] for s in sig]).reshape(-1, 3)
    t0 = time.perf_counter()

    def one(ij: tuple[int, int]) -> PairGeometry:
        i, j = ij
        return _pair_geometry(i, j, views, feats, _match_pair(i, j, views, feats, backend, sig_pos, sig_rot, conf),
                              sig_pos, sig_rot, conf)

    if conf.threads > 1 and len(pair_idx) > 1:
        with ThreadPoolExecutor(max_workers=conf.threads, thread_name_prefix="marloc-reg") as pool:
            pairs = list(pool.map(one, pair_idx))
    else:
        pairs = [one(ij) for ij in pair_idx]
    timings["pairs"] = timings.get("pairs", 0.0) + time.perf_counter() - t0
    index = {r: k for k, r in enumerate(ids)}
    grow = np.diag([math.radians(conf.constraint_rotation_sigma_deg) ** 2] * 3 + [0.0] * 3)
    cons = [(index[c.ref_a], index[c.ref_b], dataclasses.replace(c, covariance=np.asarray(c.covariance) + grow))
            for c in (batch_constraints or ()) if c.ref_a in index and c.ref_b in index and c.ref_a != c.ref_b]
    linked = {p.i for p in pairs if p.status == "accepted"} | {p.j for p in pairs if p.status == "accepted"}
    linked |= {i for i, _, _ in cons} | {j for _, j, _ in cons}
    if not linked:
        return RegistrationResult({}, sorted(ids if report is None else [ids[k] for k in report]),
                                  [p.summary(ids) for p in pairs], {}, timings)
    poses, covs, n_points, obs_per_view = _solve(views, feats, pairs, prior_cov, cons, conf, timings)
    linked = {p.i for p in pairs if p.status == "accepted"} | {p.j for p in pairs if p.status == "accepted"}
    linked |= {i for i, _, _ in cons} | {j for _, j, _ in cons}
    stated = [v.cam_from_world for v in views]
    refined = [T.inverse() for T in poses]
    post_world = [
        _world_from_body_cov(c, poses[k].R) if c is not None else np.asarray(prior_cov[k])
        for k, c in enumerate(covs)
    ]
    captures: dict[str, list[int]] = {}
    for k, v in enumerate(views):
        captures.setdefault(v.capture_id or f"reference:{v.ref_id}", []).append(k)
    components: dict[str, dict[str, float]] = {}
    for cap, members in captures.items():
        mem = [k for k in members if k in linked]
        if fixed_components and cap in fixed_components:
            components[cap] = dict(fixed_components[cap])
        elif mem:
            components[cap] = _variance_components(mem, stated, refined, prior_cov, post_world)
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    out: dict[str, RegisteredReference] = {}
    unreg: list[str] = []
    want = range(len(views)) if report is None else sorted(report)
    for k in want:
        if k not in linked or covs[k] is None:
            unreg.append(ids[k])
            continue
        cap = views[k].capture_id or f"reference:{views[k].ref_id}"
        comp = components.get(cap, {"position": 1.0, "orientation": 1.0})
        lam = np.array([comp["orientation"]] * 3 + [comp["position"]] * 3)
        # The common share ρ is the stated variance the scatter does not show, 1 - λ. λ is itself an estimate
        # (standard error sqrt(2 / dof)), and a common error the scatter cannot show at all (one offset of every
        # prior) is bounded by nothing else: the share is the posterior mean of ρ in [0, 1] given λ (flat prior),
        # so a capture whose independence the data cannot verify (few references, λ near 1 with a large
        # standard error) is not averaged down as if independent, and one with λ ≈ 0 keeps its whole variance.
        rho = np.array([common_share(comp["orientation"], comp.get("dof_orientation", 0.0))] * 3
                       + [common_share(comp["position"], comp.get("dof_position", 0.0))] * 3)
        common = np.diag(rho * np.diag(stated_cov[k]))
        cov = post_world[k] * np.maximum(lam, 1.0)[:, None] ** 0.5 * np.maximum(lam, 1.0)[None, :] ** 0.5 + common
        my_pairs = [p.summary(ids) for p in pairs if p.status == "accepted" and k in (p.i, p.j)]
        out[ids[k]] = RegisteredReference(
            ids[k], refined[k], cov, common,
            {
                "version": REGISTRATION_VERSION,
                "time": now,
                "config_hash": conf.config_hash(),
                "pairs": [{"with": q["b"] if q["a"] == ids[k] else q["a"], "inliers": q["inliers"]}
                          for q in my_pairs],
                "observations": int(obs_per_view[k]),
                "points": int(n_points),
                "batch_constraints": [c.source for i, j, c in cons if k in (i, j)],
                "variance_components": {kk: round(float(vv), 4) for kk, vv in comp.items()},
                "stated_qt7_cam_from_world": [round(float(x), 9) for x in stated[k].to_qt7()],
            },
        )
    return RegistrationResult(out, unreg, [p.summary(ids) for p in pairs], components, timings)


def register_references(
    views: Sequence[ReferenceView],
    conf: RegistrationConfig | None = None,
    prior_model: PriorModel | None = None,
    batch_constraints: Sequence[BatchConstraint] | None = None,
    *,
    backend: FeatureBackend | None = None,
    features: FeaturesFn | None = None,
) -> RegistrationResult:
    """Full registration of one area's references (on demand).

    Args:
        views: the area's references (stated ``cam_from_world``, sigmas, capture).
        conf: pairing, matching and solver settings.
        prior_model: defaults for references that state no sigma.
        batch_constraints: optional metric relative poses from localized batches.
        backend: the feature backend that matches (default: the pipeline's default, SIFT).
        features: optional callable view -> its features for ``backend`` (e.g. ``Localizer.reference_features``,
            which reads the reference cache); default: the view's own, its ``load_features``, else extracted.

    Returns:
        :class:`RegistrationResult` (refined poses, covariances, provenance; stated poses are not modified).
    """
    conf = conf or RegistrationConfig()
    prior_model = prior_model or PriorModel()
    if backend is None:
        backend = get_backend("sift")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    get = features or _features_fn(backend)
    feats = [get(v) for v in views]
    timings["features"] = time.perf_counter() - t0
    prior_cov = [prior_model.covariance(v) for v in views]
    pair_idx = select_pairs(views, conf)
    res = _register(views, feats, pair_idx, backend, prior_cov, prior_cov, conf, prior_model,
                    batch_constraints, None, None, timings)
    res.timings["total"] = time.perf_counter() - t0
    return res


def register_incremental(
    new_views: Sequence[ReferenceView],
    registered: Sequence[ReferenceView],
    previous: RegistrationResult,
    conf: RegistrationConfig | None = None,
    prior_model: PriorModel | None = None,
    batch_constraints: Sequence[BatchConstraint] | None = None,
    *,
    backend: FeatureBackend | None = None,
    features: FeaturesFn | None = None,
) -> RegistrationResult:
    """Register references that arrived after ``previous`` (bounded cost per new reference).

    Only the new references and their ``conf.neighbours`` nearest already-registered ones take part; the latter
    enter at their refined pose with their refined covariance as the prior (so they are not moved by
    information already used) and only pairs that touch a new reference are matched. The result lists the new
    references only; their capture's variance components are taken from ``previous`` where it has them. A full
    :func:`register_references` refreshes every reference.
    """
    conf = conf or RegistrationConfig()
    prior_model = prior_model or PriorModel()
    if backend is None:
        backend = get_backend("sift")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    get = features or _features_fn(backend)
    new_ids = {v.ref_id for v in new_views}
    old = [v for v in registered if v.ref_id not in new_ids]
    # Old references enter at their refined pose / covariance when they have one.
    old_local: list[ReferenceView] = []
    old_cov: list[np.ndarray] = []
    for v in old:
        r = previous.references.get(v.ref_id)
        if r is None:
            old_local.append(v)
            old_cov.append(prior_model.covariance(v))
        else:
            old_local.append(dataclasses.replace(v, cam_from_world=r.cam_from_world))
            old_cov.append(r.covariance)
    allv = list(new_views) + old_local
    cov_all = [prior_model.covariance(v) for v in new_views] + old_cov
    new_k = set(range(len(new_views)))
    pair_idx = select_pairs(allv, conf, only=new_k)
    local = sorted(new_k | {k for p in pair_idx for k in p})
    remap = {k: a for a, k in enumerate(local)}
    lv = [allv[k] for k in local]
    lcov = [cov_all[k] for k in local]
    lpairs = [(remap[i], remap[j]) for i, j in pair_idx]
    feats = [get(v) for v in lv]
    timings["features"] = time.perf_counter() - t0
    stated_cov = [prior_model.covariance(v) for v in lv]
    res = _register(lv, feats, lpairs, backend, lcov, stated_cov, conf, prior_model, batch_constraints,
                    {remap[k] for k in new_k}, previous.variance_components or None, timings)
    res.timings["total"] = time.perf_counter() - t0
    return res


def refined_views(views: Sequence[ReferenceView], result: RegistrationResult) -> list[ReferenceView]:
    """Copies of ``views`` with the refined pose and covariance where ``result`` has one (the stated pose is
    kept in ``attribution["stated_cam_from_world_qt7"]``, [qw, qx, qy, qz, tx, ty, tz]); others unchanged.
    The refined views' ``position_sigma_m`` / ``orientation_sigma_deg`` are the refined marginals' diagonals."""
    out = []
    for v in views:
        r = result.references.get(v.ref_id)
        if r is None:
            out.append(v)
            continue
        attribution = dict(v.attribution)
        attribution["stated_cam_from_world_qt7"] = [float(x) for x in v.cam_from_world.to_qt7()]
        attribution["registration"] = r.provenance
        out.append(dataclasses.replace(
            v, cam_from_world=r.cam_from_world, pose_covariance=r.covariance,
            position_sigma_m=r.position_sigma_m, orientation_sigma_deg=r.orientation_sigma_deg,
            attribution=attribution,
        ))
    return out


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
