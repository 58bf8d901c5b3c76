"""Batch constraints: metric relative poses of two references, measured by a localized batch (the VIO has scale).

Each reference a batch matched is resected in the batch's device frame from the batch's own structure; two such
resections give ``cam_a_from_cam_b`` (metres) with a (6, 6) covariance (gtsam right perturbation, camera b's
axes) that adds the VIO's drift over the batch. Stated reference poses are only used to drop a wrong match.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from ...geometry import Rigid3, rotation_angle_deg, rotvec_to_matrix
from ..camera import image_to_normalized
from ..types import ReferenceView
from .model import BatchConstraint, PriorModel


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
