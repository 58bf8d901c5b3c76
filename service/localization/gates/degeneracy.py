"""Cause-based checks of a batch alignment: geometric reasons a pose can be confidently wrong.

Each check is a pure function of measured quantities (the alignment's inliers, the batch's own structure, the
VIO's stated noise) and returns a reason (a string, for the answer) or None. None of them looks at a scene or a
backend name. They are evaluated where the batch alignment is claimed (:mod:`service.localization.pipeline`,
after :func:`~service.localization.gates.batch.gate_alignment`), in this order:

- **structure from too little parallax** (:func:`structure_pose_covariance`, :func:`parallax_reason`): the batch
  alignment is a PnP of the batch's *own* triangulated points, which it holds exact. Those points come from
  neighbour pairs a few centimetres apart; an error of the pair's relative pose (what the VIO states: 0.1° per
  step, 1 % of the baseline) moves all of a pair's points together, and the smaller the parallax the more: a
  relative rotation δ at triangulation angle α changes depths by about δ / α, coherently over the pair's points
  (a tilt or bend of the reconstructed surface, not noise). Such coherent errors leave the residuals small, so
  neither the inlier count nor the PnP covariance sees them, but the alignment rotates to fit the tilted surface.
  Their first-order effect ``A Σ Aᵀ`` (``A = (JᵀJ)⁻¹ Jᵀ B``, ``B`` the reprojections' Jacobian in each pair's
  relative pose, through re-triangulation) is added to the gate's covariance; when enabled
  (``DegeneracyConfig.structure``, off by default) the batch is refused when the 99 % radius then exceeds what
  counts as a wrong pose.
- **a competing alignment** (:func:`competing_alignment_reason`): repeated structure (two identical cabinet
  doors, a row of windows) gives a second consensus among the outliers of the first; if one with comparable
  support lies farther than a wrong pose from the first, which of the two is right is not decided by the
  data.
- **matches concentrated in a corner** (:func:`inlier_spread`, :func:`concentration_reason`): the share of an
  image grid that holds the inliers, in the reference image where they are most spread. A view whose inliers
  occupy a few cells is a narrow field of view, where rotation trades against a shift (bas-relief) and model
  errors the covariances do not carry (intrinsics, reference poses) decide the answer.

Covariances: (6, 6), right perturbation of ``world_from_device`` ([rotation (rad), translation (m)], device
frame) unless a name says ``cam``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from ...geometry import Rigid3, central_jacobian, pose_errors, rotvec_to_matrix
from ..camera import Camera, image_to_normalized
from ..config import StageConfig
from ..pnp import (
    AlignmentEstimate,
    Correspondences,
    PnPConfig,
    _alignment_jacobian,
    estimate_alignment,
    own_frame_disagreement,
    reprojection_residuals,
    vio_drift_covariance,
)
from ..refinement import cam_covariance_from_device
from ..triangulation import TriangulatedPoints, triangulate_dlt
from ..uncertainty import UncertaintyConfig, accuracy_radii
from .config import GateConfig


class DegeneracyConfig(StageConfig):
    """The cause-based checks of a batch alignment (physics, not scenes); the wrong-pose limits and the
    probability are the gates' own (``GateConfig``).

    Attributes:
        structure: add the batch's own structure errors (VIO relative poses of its triangulation pairs) to the
            batch gate's covariance (:func:`structure_pose_covariance`) where the answer keeps that structure
            (refinement methods other than ``joint``). Off by default: with ``paper`` it refuses
            strecha-herzjesus's right batches (0.38 → 0.14 recall; 1 % of multi-metre baselines) and no dev
            or synthetic pipeline run showed a wrong claim it would have stopped (bench/README.md, issue 20).
        drift: add what the VIO's drift between the batch's frames does to the pooled structure
            (:func:`~service.localization.pnp.vio_drift_covariance`) to the batch gate's covariance and refuse
            beyond a wrong pose, for every refinement method. Off by default: on the synthetic cabinet it
            refuses xfeat's seed 3 (claimed 24° off) but also right batches (aliked 50 → 10 claims, default
            20 → 10), and re-triangulating seed 3 without the drift leaves it 16.6° off: the drift is not what
            makes it wrong (bench/README.md, session 9).
        frames_agree: refuse when each frame's own points put the batch beyond a wrong pose from the pooled
            alignment (:func:`~service.localization.pnp.own_frame_disagreement`, the median over frames with an
            own estimate, at least two): the frames' structures are mutually inconsistent (each pair's own VIO
            baseline and rotation) and pooled they force an alignment none of them supports (the synthetic
            cabinet's xfeat seed 3: pooled 17° off, each frame's own 1.8–2.4°; bench/README.md, session 9).
        competing: look for a competing alignment among the outliers (:func:`competing_alignment_reason`).
        competing_support: a competing alignment needs at least this share of the first one's inliers.
        min_spread: least share of the 4 × 4 image grid holding inliers in the best-spread reference (0 = off).
        max_edge_share: most share of the inliers whose query keypoint sits on an edge (:func:`edge_share`;
            1 = off).
        min_reference_parallax_deg: least angle between the supporting references' centres seen from the
            inliers (:func:`reference_parallax`; one reference: 0°; 0 = off).
        measure_all: compute every check's quantity for the diagnostics, enabled or not (benches).
    """

    structure: bool = False
    drift: bool = False
    frames_agree: bool = True
    competing: bool = True
    competing_support: float = Field(0.7, gt=0, le=1)
    min_spread: float = Field(0.0, ge=0, le=1)
    max_edge_share: float = Field(1.0, gt=0, le=1)
    min_reference_parallax_deg: float = Field(0.0, ge=0)
    measure_all: bool = False


@dataclass(frozen=True)
class DegeneracyLimits:
    """What a check refuses: the wrong-pose limits and probability (the gates'), and the config's thresholds."""

    wrong_position_m: float = 0.5
    wrong_rotation_deg: float = 5.0
    max_wrong_probability: float = 0.01
    competing_support: float = 0.7
    min_spread: float = 0.0
    max_edge_share: float = 1.0
    min_reference_parallax_deg: float = 0.0

    @classmethod
    def of(cls, g: GateConfig, dg: DegeneracyConfig) -> DegeneracyLimits:
        """The limits of the gates' wrong-pose test ``g`` and the degeneracy config ``dg``."""
        return cls(g.wrong_position_m, g.wrong_rotation_deg, g.max_wrong_probability, dg.competing_support,
                   dg.min_spread, dg.max_edge_share, dg.min_reference_parallax_deg)


# ------------------------------------------------------------------------------------------------ parallax


def _pair_groups(inl: Correspondences, tris: Sequence[TriangulatedPoints]) -> dict[tuple[int, int], np.ndarray]:
    """Rows of ``inl`` grouped by the frame pair (frame, neighbour) that triangulated their point."""
    groups: dict[tuple[int, int], list[int]] = {}
    lookups: dict[int, dict[int, int]] = {}
    for m, (f, kp) in enumerate(zip(inl.frame_idx.tolist(), inl.kp_idx.tolist(), strict=True)):
        if f not in lookups:
            lookups[f] = {int(k): p for p, k in enumerate(tris[f].kp_idx)}
        p = lookups[f].get(int(kp))
        if p is None:
            continue
        groups.setdefault((f, int(tris[f].neighbour[p])), []).append(m)
    return {k: np.asarray(v, np.int64) for k, v in groups.items()}


def structure_pose_covariance(
    world_from_device: Rigid3,
    inl: Correspondences,
    tris: Sequence[TriangulatedPoints],
    keypoints: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    device_from_cams: Sequence[Rigid3],
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    vio_rot_deg: float,
    vio_trans_frac: float,
    refined_pairs: set[tuple[int, int]] | None = None,
    pixel_sigma_px: float = 1.0,
    eps: float = 1e-6,
) -> tuple[np.ndarray | None, dict[str, float]]:
    """Covariance the batch's *own structure* errors induce in ``world_from_device`` (first order).

    Each inlier's 3D point (device frame) was triangulated from frame ``f`` and a neighbour ``j``
    (``tris[f].neighbour``). An error of the pair's relative pose moves the pair's points together; the PnP holds
    them exact. For each pair, ``B`` is the (2M, 6) Jacobian of the inliers' reprojections in a right
    perturbation of ``device_from_cams[j]`` (points re-triangulated), and this returns ``Σ_pairs A Σ Aᵀ`` with
    ``A = (JᵀJ)⁻¹ Jᵀ B`` and ``Σ`` the VIO's stated relative-pose noise over the pair's ``s = |j − f|`` steps
    (rotation ``vio_rot_deg · √s`` per axis, translation ``vio_trans_frac`` × the baseline per axis).

    Args:
        world_from_device: the alignment.
        inl: its inliers.
        tris: per batch frame, its triangulated points (as the correspondences were built from).
        keypoints: per batch frame, (N_f, 2) pixels.
        cameras, device_from_cams: per batch frame.
        ref_cams_from_world, ref_cameras: per candidate reference.
        vio_rot_deg, vio_trans_frac: the VIO's stated noise per step.
        refined_pairs: pairs ``(a, b)``, ``a < b``, whose relative rotation was re-estimated from their matches
            before triangulation (``pair_rotation``): their rotation sigma is that estimate's posterior
            (:func:`pair_rotation_covariance` on the pair's inliers, ``pixel_sigma_px`` in original pixels, the
            VIO rotation as the prior) instead of the VIO's.

    Returns:
        (6, 6) covariance or None (singular normal matrix, no pair), and a summary: ``median_parallax_deg`` of
        the inliers' triangulation angles and ``pairs``.
    """
    info: dict[str, float] = {}
    if len(inl) < 6:
        return None, info
    res0 = reprojection_residuals(world_from_device, inl, ref_cams_from_world, ref_cameras)
    inl = inl.subset(np.all(np.isfinite(res0), axis=1))
    if len(inl) < 6:
        return None, info
    groups = _pair_groups(inl, tris)
    if not groups:
        return None, info
    info["median_parallax_deg"] = _median_parallax_deg(inl, tris)
    info["pairs"] = len(groups)
    J = _alignment_jacobian(world_from_device, inl, ref_cams_from_world, ref_cameras, eps)
    JtJ = J.T @ J
    if np.linalg.cond(JtJ) > 1e14:
        return None, info
    cov = np.zeros((6, 6))
    for (f, j), rows in groups.items():
        kp_f = inl.kp_idx[rows]
        lk = {int(k): p for p, k in enumerate(tris[f].kp_idx)}
        kp_j = np.array([tris[f].neighbour_kp_idx[lk[int(k)]] for k in kp_f], np.int64)
        xy_f = image_to_normalized(cameras[f], np.asarray(keypoints[f], np.float64)[kp_f])
        xy_j = image_to_normalized(cameras[j], np.asarray(keypoints[j], np.float64)[kp_j])
        B = _pair_pose_jacobian(world_from_device, inl.subset(rows), xy_f, xy_j, device_from_cams, f, j,
                                ref_cams_from_world, ref_cameras, eps)
        if not np.all(np.isfinite(B)):
            continue
        idx = np.stack([2 * rows, 2 * rows + 1], axis=1).reshape(-1)
        A = np.linalg.solve(JtJ, J[idx].T @ B)
        sigma = _pair_pose_sigma(xy_f, xy_j, device_from_cams, cameras, f, j, vio_rot_deg, vio_trans_frac,
                                 refined_pairs, pixel_sigma_px)
        cov += A @ sigma @ A.T
    return 0.5 * (cov + cov.T), info


def _median_parallax_deg(inl: Correspondences, tris: Sequence[TriangulatedPoints]) -> float:
    """Median triangulation angle (degrees, 3 decimals) of the inliers' points (NaN when none is found)."""
    angles = []
    for f in np.unique(inl.frame_idx):
        lk = {int(k): p for p, k in enumerate(tris[int(f)].kp_idx)}
        angles += [float(tris[int(f)].angle_deg[lk[int(k)]]) for k in inl.kp_idx[inl.frame_idx == f] if int(k) in lk]
    return round(float(np.median(angles)), 3) if angles else float("nan")


def _pair_pose_jacobian(
    world_from_device: Rigid3,
    sub: Correspondences,
    xy_f: np.ndarray,
    xy_j: np.ndarray,
    device_from_cams: Sequence[Rigid3],
    f: int,
    j: int,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    eps: float,
) -> np.ndarray:
    """(2M, 6) Jacobian of the reprojections of a pair's M inliers ``sub`` (triangulated from frames ``f`` and
    ``j``, normalised coordinates ``xy_f`` / ``xy_j``) in a right perturbation of ``device_from_cams[j]``, the
    points re-triangulated (central differences)."""
    f_from_dev = device_from_cams[f].inverse()

    def at(xi: np.ndarray) -> np.ndarray:
        d = Rigid3(rotvec_to_matrix(xi[:3]), xi[3:])
        X = triangulate_dlt(xy_f, xy_j, f_from_dev, (device_from_cams[j] @ d).inverse())
        moved = Correspondences(X, sub.points2D, sub.ref_idx, sub.frame_idx, sub.kp_idx)
        return reprojection_residuals(world_from_device, moved, ref_cams_from_world, ref_cameras)

    return central_jacobian(at, 6, eps)


def _pair_pose_sigma(
    xy_f: np.ndarray,
    xy_j: np.ndarray,
    device_from_cams: Sequence[Rigid3],
    cameras: Sequence[Camera],
    f: int,
    j: int,
    vio_rot_deg: float,
    vio_trans_frac: float,
    refined_pairs: set[tuple[int, int]] | None,
    pixel_sigma_px: float,
) -> np.ndarray:
    """(6, 6) covariance of the pair (f, j)'s relative pose: the VIO's stated noise over its ``|j − f|`` steps, or
    for a re-estimated pair (``refined_pairs``) the rotation's posterior (:func:`pair_rotation_covariance`)."""
    steps = max(abs(j - f), 1)
    baseline = float(np.linalg.norm(device_from_cams[j].t - device_from_cams[f].t))
    sr = np.radians(vio_rot_deg) * np.sqrt(steps)
    st = vio_trans_frac * baseline
    sigma = np.diag([sr**2] * 3 + [st**2] * 3)
    if refined_pairs and (min(f, j), max(f, j)) in refined_pairs:
        j_from_f = device_from_cams[j].inverse() @ device_from_cams[f]
        focal = float(np.mean(cameras[f].focal_xy))
        sigma[:3, :3] = pair_rotation_covariance(xy_f, xy_j, j_from_f, focal, pixel_sigma_px, sr)
    return sigma


def pair_rotation_covariance(
    xy0: np.ndarray, xy1: np.ndarray, cam1_from_cam0: Rigid3, focal_px: float, pixel_sigma_px: float,
    prior_sigma_rad: float,
) -> np.ndarray:
    """(3, 3) posterior covariance (rad², camera 1) of a pair's relative rotation re-estimated from its matches
    with the baseline held (the Gauss-Newton normal matrix of
    :func:`~service.localization.batch.structure.refine_pair_rotation` on the Sampson errors, plus its prior).

    Args:
        xy0, xy1: (M, 2) undistorted normalised coordinates of the matches in cameras 0 and 1.
        cam1_from_cam0: the pair's relative pose.
        focal_px, pixel_sigma_px: the keypoint noise in normalised units is ``pixel_sigma_px / focal_px``.
        prior_sigma_rad: the VIO relative rotation's sigma per axis.
    """
    x0 = np.c_[np.asarray(xy0, np.float64).reshape(-1, 2), np.ones(len(xy0))]
    x1 = np.c_[np.asarray(xy1, np.float64).reshape(-1, 2), np.ones(len(xy1))]
    b = -cam1_from_cam0.R.T @ cam1_from_cam0.t
    R = cam1_from_cam0.R
    y = np.cross(b, x0) @ R.T
    bx = np.array([[0, -b[2], b[1]], [b[2], 0, -b[0]], [-b[1], b[0], 0]])
    den = np.sqrt(np.sum(y[:, :2] ** 2, axis=1) + np.sum(((x1 @ R) @ bx)[:, :2] ** 2, axis=1)) + 1e-15
    J = np.cross(y, x1) / den[:, None]
    H = (focal_px / pixel_sigma_px) ** 2 * J.T @ J + np.eye(3) / prior_sigma_rad**2
    return np.linalg.inv(H)


def parallax_reason(
    cov_gate_cam: np.ndarray | None,
    cov_structure_cam: np.ndarray | None,
    uncertainty: UncertaintyConfig,
    limits: DegeneracyLimits,
    cause: str = "structure from too little parallax: with the batch's own structure errors (VIO relative poses "
    "of its pairs)",
    key: str = "structure",
) -> tuple[str | None, dict[str, float]]:
    """Refuse when the gate's covariance plus the structure term (both at the batch's middle camera, world from
    cam) puts the 99 % radius beyond a wrong pose; None otherwise. The sum is calibrated as the gate's
    covariance is (:func:`~service.localization.uncertainty.accuracy_radii`; the first-order term misses the
    nonlinearity of depth at low parallax: uncalibrated, a 5 cm pair at 1.5 m let a 5.7° error through in
    ``tests/test_degeneracy.py``)."""
    info: dict[str, float] = {}
    if cov_structure_cam is None or cov_gate_cam is None:
        return None, info
    s68_m, s68_deg = accuracy_radii(cov_structure_cam, uncertainty)
    lim_m, lim_deg = accuracy_radii(cov_gate_cam + cov_structure_cam, uncertainty, 1.0 - limits.max_wrong_probability)
    if s68_m is None or s68_deg is None or lim_m is None or lim_deg is None:
        return None, info
    info.update({f"{key}_position_m68": round(s68_m, 4), f"{key}_rotation_deg68": round(s68_deg, 3),
                 f"with_{key}_position_m_limit": round(lim_m, 4), f"with_{key}_rotation_deg_limit": round(lim_deg, 3)})
    p = 100 * (1 - limits.max_wrong_probability)
    if lim_deg > limits.wrong_rotation_deg:
        return (f"{cause} the {p:.0f} % rotation radius is {lim_deg:.2f} deg > {limits.wrong_rotation_deg} deg "
                f"({key} alone 68 %: {s68_deg:.2f} deg)"), info
    if lim_m > limits.wrong_position_m:
        return (f"{cause} the {p:.0f} % position radius is {lim_m:.2f} m > {limits.wrong_position_m} m ({key} "
                f"alone 68 %: {s68_m:.2f} m)"), info
    return None, info


def frames_agree_reason(
    offsets: Sequence[tuple[int, float, float, np.ndarray | None]], uncertainty: UncertaintyConfig,
    limits: DegeneracyLimits,
) -> tuple[str | None, dict[str, float]]:
    """Refuse when most frames' own estimates (:func:`~service.localization.pnp.own_frame_disagreement`, each
    covariance at its own camera; at least two) put the batch farther from the pooled alignment than a wrong
    pose *and* than their own calibrated 99 % radius (a frame of few points may disagree by its own noise);
    None otherwise."""
    info: dict[str, float] = {}
    if len(offsets) < 2:
        return None, info
    p = 1.0 - limits.max_wrong_probability
    apart = 0
    for _, dt, dr, cov in offsets:
        lim_m, lim_deg = accuracy_radii(cov, uncertainty, p)
        beyond_own = lim_m is not None and lim_deg is not None and (dt > lim_m or dr > lim_deg)
        apart += beyond_own and (dt > limits.wrong_position_m or dr > limits.wrong_rotation_deg)
    info.update(own_frames=len(offsets), own_frames_apart=apart,
                own_frame_offset_m=round(float(np.median([o[1] for o in offsets])), 3),
                own_frame_offset_deg=round(float(np.median([o[2] for o in offsets])), 2))
    if 2 * apart <= len(offsets):
        return None, info
    return (f"inconsistent pooled structure: {apart} of {len(offsets)} frames' own points put the batch beyond a "
            f"wrong pose and their own {100 * p:.0f} % radius from the pooled alignment (median "
            f"{info['own_frame_offset_m']:.2f} m / {info['own_frame_offset_deg']:.1f} deg)"), info


# ------------------------------------------------------------------------------------------------ repeated structure


def competing_alignment_reason(
    est: AlignmentEstimate,
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    pnp: PnPConfig,
    mid_device_from_cam: Rigid3,
    min_inliers: int,
    limits: DegeneracyLimits,
) -> tuple[str | None, dict[str, float]]:
    """A second consensus among the first alignment's outliers: refuse when it has at least
    ``limits.competing_support`` of the first one's inliers (and ``min_inliers``) and places the batch's middle
    camera farther than a wrong pose from the first. None otherwise."""
    info: dict[str, float] = {}
    rest = est.correspondences.subset(~est.inlier_mask)
    need = max(min_inliers, int(np.ceil(limits.competing_support * est.num_inliers)))
    if len(rest) < need:
        return None, info
    second = estimate_alignment(rest, ref_cams_from_world, ref_cameras, pnp, need)
    if second is None:
        return None, info
    a = (est.world_from_device @ mid_device_from_cam).inverse()
    b = (second.world_from_device @ mid_device_from_cam).inverse()
    dt, dr = pose_errors(a, b)
    info.update(competing_inliers=second.num_inliers, competing_offset_m=round(dt, 3),
                competing_offset_deg=round(dr, 2))
    if dt > limits.wrong_position_m or dr > limits.wrong_rotation_deg:
        return (f"ambiguous (repeated structure?): a second alignment with {second.num_inliers} inliers "
                f"({second.num_inliers / max(est.num_inliers, 1):.2f} of the first's {est.num_inliers}) lies "
                f"{dt:.2f} m / {dr:.1f} deg away"), info
    return None, info


# ------------------------------------------------------------------------------------------------ concentration


def inlier_spread(inl: Correspondences, ref_cameras: Sequence[Camera], grid: int = 4) -> float:
    """Largest share, over the references, of a ``grid`` × ``grid`` image grid whose cells hold an inlier
    (reference pixels); 0 without inliers."""
    best = 0.0
    for r in np.unique(inl.ref_idx):
        cam = ref_cameras[int(r)]
        uv = inl.points2D[inl.ref_idx == r]
        cx = np.clip((uv[:, 0] / float(cam.width) * grid).astype(int), 0, grid - 1)
        cy = np.clip((uv[:, 1] / float(cam.height) * grid).astype(int), 0, grid - 1)
        best = max(best, len(set(zip(cx.tolist(), cy.tolist(), strict=True))) / grid**2)
    return best


def concentration_reason(spread: float, limits: DegeneracyLimits) -> str | None:
    """Refuse inliers that cover less than ``limits.min_spread`` of the image grid (0 = check off)."""
    if spread < limits.min_spread:
        return (f"matches concentrated: inliers occupy {spread:.2f} of the image grid < {limits.min_spread} "
                "(a narrow view: rotation trades against a shift)")
    return None


def middle_cam(cov_device: np.ndarray | None, mid_device_from_cam: Rigid3) -> np.ndarray | None:
    """A device-frame alignment covariance at the batch's middle camera (None stays None)."""
    return None if cov_device is None else cam_covariance_from_device(cov_device, mid_device_from_cam)


def edge_share(
    inl: Correspondences, keypoints: Sequence[np.ndarray], images: Sequence[np.ndarray | None],
    max_ratio: float = 0.1, window: int = 7,
) -> float | None:
    """Share of the inliers whose query keypoint sits on an edge rather than a corner: the structure tensor's
    eigenvalue ratio ``λ_min / λ_max`` (gradients of the query image over a ``window`` × ``window`` patch) below
    ``max_ratio``. Along an edge a match can slide (the aperture problem): such matches agree with a wrong
    pose as well as with the right one, and on texture-poor views (a cabinet's outline) they can be most of
    the inliers. None without images.

    Args:
        inl: inliers (their ``frame_idx``, ``kp_idx`` name the query keypoints).
        keypoints: per batch frame, (N_f, 2) pixels.
        images: per batch frame, its image (grey or colour), None where absent.
    """
    flags: list[bool] = []
    h = window // 2
    for f in np.unique(inl.frame_idx):
        img = images[int(f)]
        if img is None:
            continue
        g = np.asarray(img, np.float32)
        if g.ndim == 3:
            g = g.mean(axis=2)
        gy, gx = np.gradient(g)
        uv = np.asarray(keypoints[int(f)], np.float64)[inl.kp_idx[inl.frame_idx == f]]
        H, W = g.shape
        for u, v in uv:
            x, y = int(round(u)), int(round(v))
            if x - h < 0 or y - h < 0 or x + h >= W or y + h >= H:
                continue
            px, py = gx[y - h:y + h + 1, x - h:x + h + 1], gy[y - h:y + h + 1, x - h:x + h + 1]
            a, b, c = float(np.sum(px * px)), float(np.sum(px * py)), float(np.sum(py * py))
            tr, det = a + c, a * c - b * b
            disc = np.sqrt(max(tr * tr / 4 - det, 0.0))
            lmax, lmin = tr / 2 + disc, tr / 2 - disc
            flags.append(bool(lmax <= 0 or lmin / lmax < max_ratio))
    return float(np.mean(flags)) if flags else None


def edge_reason(share: float | None, limits: DegeneracyLimits) -> str | None:
    """Refuse when more than ``limits.max_edge_share`` of the inliers sit on edges (1 = check off)."""
    if share is not None and share > limits.max_edge_share:
        return (f"matches on edges: {share:.2f} of the inliers sit on edges, not corners (> {limits.max_edge_share}; "
                "a match can slide along an edge)")
    return None


def reference_parallax(
    inl: Correspondences, world_from_device: Rigid3, ref_cams_from_world: Sequence[Rigid3], min_support: int = 8
) -> tuple[float, int]:
    """The references' own parallax on the inliers: the largest angle (degrees) between two supporting
    references' centres seen from the inliers' centroid (world), and how many references support the alignment
    with at least ``min_support`` inliers (0° with one).

    The batch's structure comes from its own frames, centimetres to metres apart; what fixes the orientation of
    that structure in the world beyond the pixel-noise model (a reference's pose error, an intrinsics error, a
    systematic offset of the matches) is the references seeing it from different directions. With one
    reference, the alignment is a resection of the batch's structure against a single view: where that
    structure is a small patch, its rotation about the patch trades against a shift (bas-relief) and any such
    error passes into the answer whole.
    """
    refs, counts = np.unique(inl.ref_idx, return_counts=True)
    sup = [int(r) for r, c in zip(refs, counts, strict=True) if c >= min_support]
    if len(sup) < 2:
        return 0.0, len(sup)
    centroid = world_from_device.transform(inl.points_device).mean(axis=0)
    dirs = []
    for r in sup:
        d = ref_cams_from_world[r].inverse().t - centroid
        dirs.append(d / max(np.linalg.norm(d), 1e-12))
    D = np.array(dirs)
    cos = np.clip(D @ D.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min()))), len(sup)


def reference_parallax_reason(angle_deg: float, n_refs: int, limits: DegeneracyLimits) -> str | None:
    """Refuse when the supporting references see the inliers within ``limits.min_reference_parallax_deg`` of
    one direction (0 = check off)."""
    if limits.min_reference_parallax_deg > 0 and angle_deg < limits.min_reference_parallax_deg:
        return (f"one viewpoint: the {n_refs} supporting reference(s) see the inliers within {angle_deg:.1f} deg "
                f"(< {limits.min_reference_parallax_deg} deg): nothing but that view fixes the structure's "
                "orientation")
    return None


def check_alignment(
    cfg: DegeneracyConfig,
    limits: DegeneracyLimits,
    uncertainty: UncertaintyConfig,
    est: AlignmentEstimate,
    ref_cov: np.ndarray | None,
    tris: Sequence[TriangulatedPoints],
    keypoints: Sequence[np.ndarray],
    cameras: Sequence[Camera],
    device_from_cams: Sequence[Rigid3],
    ref_cams_from_world: Sequence[Rigid3],
    ref_cameras: Sequence[Camera],
    pnp: PnPConfig,
    min_inliers: int,
    vio_rot_deg: float,
    vio_trans_frac: float,
    refined_pairs: set[tuple[int, int]] | None = None,
    pixel_sigma_px: float = 1.0,
    images: Sequence[np.ndarray | None] | None = None,
    structure_refined: bool = False,
) -> tuple[str | None, dict[str, float]]:
    """Every check on a batch alignment the gate has passed. Each measured quantity is computed and returned
    (diagnostics) when its check is enabled or ``cfg.measure_all``; the first reason of an enabled check, or
    None.

    ``structure_refined``: the answer re-estimates the batch's structure (the joint bundle adjustment, where the
    references' own views re-triangulate the points and the VIO factors carry the pairs' relative poses): the
    structure term then describes the PnP that only starts it, not the answer, and does not refuse (measured:
    kitti00 q15's structure term is 34° at 99 % where the adjusted frames are 0.5° off; bench/README.md)."""
    info: dict[str, float] = {}
    reasons: list[str] = []
    inl = est.correspondences.subset(est.inlier_mask)
    mid = device_from_cams[len(device_from_cams) // 2]
    info["inlier_spread"] = round(inlier_spread(inl, ref_cameras), 4)
    if (r := concentration_reason(info["inlier_spread"], limits)) is not None:
        reasons.append(r)
    angle, n_refs = reference_parallax(inl, est.world_from_device, ref_cams_from_world)
    info["reference_parallax_deg"], info["supporting_references"] = round(angle, 3), n_refs
    if (r := reference_parallax_reason(angle, n_refs, limits)) is not None:
        reasons.append(r)
    if images is not None and (cfg.measure_all or cfg.max_edge_share < 1):
        share = edge_share(inl, keypoints, images)
        info["edge_share"] = None if share is None else round(share, 4)
        if cfg.max_edge_share < 1 and (r := edge_reason(share, limits)) is not None:
            reasons.append(r)
    if ((cfg.structure and not structure_refined) or cfg.measure_all) and est.covariance is not None:
        cov_s, s_info = structure_pose_covariance(
            est.world_from_device, inl, tris, keypoints, cameras, device_from_cams, ref_cams_from_world,
            ref_cameras, vio_rot_deg, vio_trans_frac, refined_pairs, pixel_sigma_px,
        )
        info.update(s_info)
        gate = est.covariance if ref_cov is None else est.covariance + ref_cov
        r, p_info = parallax_reason(middle_cam(gate, mid), middle_cam(cov_s, mid), uncertainty, limits)
        info.update(p_info)
        if cfg.structure and not structure_refined and r is not None:
            reasons.append(r)
    if (cfg.drift or cfg.measure_all) and est.covariance is not None:
        cov_d = vio_drift_covariance(est.world_from_device, inl, device_from_cams, ref_cams_from_world, ref_cameras,
                                     vio_rot_deg, vio_trans_frac)
        gate = est.covariance if ref_cov is None else est.covariance + ref_cov
        r, d_info = parallax_reason(middle_cam(gate, mid), middle_cam(cov_d, mid), uncertainty, limits,
                                    "a non-rigid pooled structure: with the VIO's drift between the batch's frames",
                                    "drift")
        info.update(d_info)
        if cfg.drift and r is not None:
            reasons.append(r)
    if cfg.frames_agree or cfg.measure_all:
        offs = own_frame_disagreement(est, device_from_cams, ref_cams_from_world, ref_cameras, pnp)
        offs = [(i, dt, dr, middle_cam(c, device_from_cams[i])) for i, dt, dr, c in offs]  # at the frame's camera
        r, f_info = frames_agree_reason(offs, uncertainty, limits)
        info.update(f_info)
        if cfg.frames_agree and r is not None:
            reasons.append(r)
    if cfg.competing or cfg.measure_all:
        r, c_info = competing_alignment_reason(est, ref_cams_from_world, ref_cameras, pnp, mid, min_inliers, limits)
        info.update(c_info)
        if cfg.competing and r is not None:
            reasons.append(r)
    return (reasons[0] if reasons else None), info
