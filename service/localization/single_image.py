"""Single-image localization against posed references (no VIO, no neighbours): structure from the known poses.

A one-frame request (an OSCP GeoPose request, a ``/v1/localize`` batch of one frame) has nothing to triangulate
its own keypoints with. The classic answer for posed references without a map:

1. candidates: the query's K best references (the pipeline's candidate stage: prior radius, then VLAD);
2. structure: each candidate's keypoints triangulated with its nearest overlapping *references*, from the
   references' **known** poses (matching guided by the exact epipolar geometry of the two posed views, the same
   DLT + gates as the intra-batch triangulation, widest angle per keypoint). It is computed on demand and kept in
   memory per reference (LRU), so a warm area pays nothing (bench/single_image.py measures cold vs warm);
3. 2D-3D: query keypoints matched to the candidates' triangulated keypoints, then LO-RANSAC P3P + refinement
   (pycolmap, through ``adapters/colmap.py``);
4. gates: inliers, inlier ratio, the pose's own uncertainty and, with a prior, its distance to the prior: a
   pose that fails any of them is reported as a failure with the reason, never as a pose.

Frames: the references' world frame throughout (``cam_from_world`` / ``world_from_cam``, metres, OpenCV camera
axes). Covariances: (6, 6), right perturbation of ``world_from_cam`` ([rotation (rad), translation (m)]).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from threading import Lock
from typing import Any

import numpy as np
from pydantic import Field

from .adapters import colmap
from .camera import Camera, project
from .config import StageConfig
from .epipolar import epipolar_band
from .features.base import FeatureBackend, Features
from .geometry import Rigid3
from .pnp import Correspondences, PnPConfig, alignment_covariance, reprojection_residuals
from .refinement import adjoint
from .retrieval_select import CandidateStage
from .structure import Observations, bundle_adjust_batch
from .triangulation import TriangulatedPoints, TriangulationConfig, frame_points_from_pairs, triangulate_pairs
from .types import BatchResult, FrameResult, FrameStatus, PositionPrior, QueryBatch, QueryFrame, ReferenceView
from .uncertainty import UncertaintyConfig, accuracy_radii


class SingleImageConfig(StageConfig):
    """Single-image localization (one-frame batches).

    Attributes:
        enabled: localize one-frame batches this way (else they fail with ``no_neighbour``).
        k: candidate references the query is matched with (their 2D-3D correspondences are pooled).
        structure_neighbours: other references each candidate is triangulated with (nearest centres first).
        max_neighbour_distance_m: a structure neighbour's centre is at most this far (0 = no limit).
        max_neighbour_angle_deg: ... and its optical axis at most this far from the candidate's.
        min_baseline_m: ... and its centre at least this far (no parallax below).
        epipolar_px: guided reference-reference matching: band around the exact epipolar line (pixels).
        bridge_tracks: also triangulate two-reference tracks through the query (a query keypoint matched in two
            candidates links their keypoints; triangulated from the two known reference poses).
        guided_radius_px: after a first pose, every structure point of the candidates is projected into the
            query and matched to its keypoints within this radius (0 = off).
        guided_min_inliers: ... when the first pose has at least this many inliers.
        triangulation: gates of the reference-reference triangulation.
        pnp: the 2D-3D LO-RANSAC (threshold in query pixels) and its ``min_inliers``.
        min_inlier_ratio: inliers / 2D-3D correspondences.
        max_position_sigma_m: the pose's own 1-sigma position uncertainty (the joint refinement's marginal, the
            structure's uncertainty included). The defaults (15 inliers, 0.05 m, 1 deg) were chosen on the dev
            scenes for precision first (bench/README.md, "Single image").
        max_rotation_sigma_deg: same for the rotation.
        joint_refinement: refine the pose and its inlier points together against the fixed references (else
            the RANSAC pose and a covariance that treats the points as exact).
        huber_px: Huber threshold of that refinement (pixels).
        ba_iterations: its Levenberg-Marquardt iterations.
        prior_sigmas: with a prior, the answer's centre must lie within ``prior_sigmas * radius + prior_margin_m``
            of the prior position (a GPS fix is no proof, but a pose far from it is more likely wrong than right).
        prior_margin_m: see above.
        cache_size: references whose structure is kept in memory.
    """

    enabled: bool = True
    k: int = Field(3, ge=1)
    structure_neighbours: int = Field(2, ge=1)
    max_neighbour_distance_m: float = Field(60.0, ge=0)
    max_neighbour_angle_deg: float = Field(70.0, gt=0, le=180)
    min_baseline_m: float = Field(0.05, ge=0)
    epipolar_px: float = Field(4.0, gt=0)
    bridge_tracks: bool = True
    guided_radius_px: float = Field(0.0, ge=0)
    guided_min_inliers: int = Field(8, ge=4)
    triangulation: TriangulationConfig = TriangulationConfig(min_points=0)
    pnp: PnPConfig = PnPConfig(min_inliers=15)
    min_inlier_ratio: float = Field(0.15, ge=0, le=1)
    max_position_sigma_m: float = Field(0.05, gt=0)
    max_rotation_sigma_deg: float = Field(1.0, gt=0)
    joint_refinement: bool = True
    huber_px: float = Field(1.0, gt=0)
    ba_iterations: int = Field(15, ge=1)
    prior_sigmas: float = Field(3.0, gt=0)
    prior_margin_m: float = Field(10.0, ge=0)
    cache_size: int = Field(512, ge=0)


@dataclass
class ReferenceStructure:
    """A reference's keypoints triangulated from the known reference poses.

    Attributes:
        kp_idx: (P,) keypoint indices of the reference with a point.
        points_world: (P, 3) their points in the reference world (metres).
        angle_deg: (P,) triangulation angle.
        neighbours: ids of the references it was triangulated with.
        neighbour: (P,) index into ``neighbours`` of the other view of each point.
        neighbour_uv: (P, 2) the point's keypoint (pixels) in that view.
    """

    kp_idx: np.ndarray
    points_world: np.ndarray
    angle_deg: np.ndarray
    neighbours: list[str]
    neighbour: np.ndarray
    neighbour_uv: np.ndarray

    def __len__(self) -> int:
        return int(len(self.kp_idx))


@dataclass
class SingleImageEstimate:
    """The outcome for one image: a pose that passed every gate, or the reason there is none.

    Attributes:
        result: the frame's result (``localized`` with ``cam_from_world`` or a failure status + reason).
        timings: seconds per stage (``candidates``, ``structure``, ``matching``, ``pnp``).
        diagnostics: candidates, structure sizes, correspondences, gate values (JSON-compatible).
    """

    result: FrameResult
    timings: dict[str, float]
    diagnostics: dict[str, Any]


def _structure_key(backend_key: str, ref: ReferenceView, neighbours: Sequence[ReferenceView]) -> str:
    """Identity of a reference's structure: backend, its id and pose, its neighbours' ids and poses."""
    parts = [backend_key]
    for r in (ref, *neighbours):
        parts.append(r.ref_id + ":" + ",".join(f"{v:.6f}" for v in r.cam_from_world.to_qt7()))
    return "|".join(parts)


def structure_neighbours(
    c: int, references: Sequence[ReferenceView], config: SingleImageConfig
) -> list[int]:
    """Indices of the references reference ``c`` is triangulated with: nearest centres first, within
    ``max_neighbour_distance_m``, beyond ``min_baseline_m``, optical axes within ``max_neighbour_angle_deg``."""
    W = references[c].world_from_cam
    axis_c = W.R[:, 2]
    out: list[tuple[float, int]] = []
    for j, r in enumerate(references):
        if j == c:
            continue
        Wj = r.world_from_cam
        d = float(np.linalg.norm(Wj.t - W.t))
        if d < config.min_baseline_m or (config.max_neighbour_distance_m > 0 and d > config.max_neighbour_distance_m):
            continue
        ang = float(np.degrees(np.arccos(np.clip(axis_c @ Wj.R[:, 2], -1.0, 1.0))))
        if ang > config.max_neighbour_angle_deg:
            continue
        out.append((d, j))
    return [j for _, j in sorted(out)[: config.structure_neighbours]]


def triangulate_reference(
    backend: FeatureBackend,
    feats: Sequence[Features],
    cameras: Sequence[Camera],
    world_from_cams: Sequence[Rigid3],
    config: SingleImageConfig,
) -> TriangulatedPoints:
    """Triangulate view 0's keypoints with views 1.. from their known poses (widest valid angle per keypoint).

    Args:
        backend: matches the views (guided by the exact epipolar band of each posed pair).
        feats: view 0 (the reference) then its neighbours.
        cameras: their intrinsics.
        world_from_cams: their known poses (metres).
        config: epipolar band and triangulation gates.

    Returns:
        view 0's triangulated keypoints (``points_device`` = world points; ``neighbour`` = the view 1.. each
        point was triangulated with).
    """
    pair_matches: dict[tuple[int, int], np.ndarray] = {}
    for j in range(1, len(feats)):
        cam_j_from_cam_0 = world_from_cams[j].inverse() @ world_from_cams[0]
        allowed = epipolar_band(
            feats[0].keypoints, feats[j].keypoints, cameras[0], cameras[j], cam_j_from_cam_0, config.epipolar_px, 0.0
        )
        m = backend.match_guided(feats[0], feats[j], allowed) if allowed is not None else backend.match(
            feats[0], feats[j]
        )
        pair_matches[(0, j)] = m.indices
    kps = [f.keypoints.astype(np.float64) for f in feats]
    pairs = triangulate_pairs(pair_matches, kps, cameras, world_from_cams, config.triangulation)
    return frame_points_from_pairs(0, len(kps[0]), list(range(1, len(feats))), pairs)


def _one_per_query_keypoint(tracks: np.ndarray) -> np.ndarray:
    """One 2D-3D correspondence per query keypoint (column 0): the widest-angle (column 4) point wins."""
    order = np.lexsort((-tracks[:, 4], tracks[:, 0]))
    first = np.ones(len(order), bool)
    first[1:] = tracks[order[1:], 0] != tracks[order[:-1], 0]
    return tracks[order[first]]


class SingleImageLocalizer:
    """Localizes one image against posed references. Holds the in-memory structure cache (thread-safe).

    Args:
        config: the stage config.
        backend: the feature backend (the pipeline's: query and reference features must be of one kind).
        reference_features: ``ReferenceView -> Features`` of this backend (the pipeline's lazy loader).
        uncertainty: the pipeline's uncertainty model: the stated ``accuracy_m`` / ``accuracy_deg`` are its
            68 % radii of the pose covariance (the gates use the marginal sigma, see :class:`SingleImageConfig`).
    """

    def __init__(
        self,
        config: SingleImageConfig,
        backend: FeatureBackend,
        reference_features: Callable[[ReferenceView], Features],
        uncertainty: UncertaintyConfig | None = None,
    ) -> None:
        self.config = config
        self.uncertainty = uncertainty or UncertaintyConfig()
        self.backend = backend
        self.reference_features = reference_features
        self._cache: OrderedDict[str, ReferenceStructure] = OrderedDict()
        self._lock = Lock()

    def clear_cache(self) -> None:
        """Forget every cached structure (the next query pays the on-demand triangulation again)."""
        with self._lock:
            self._cache.clear()

    def structure(self, c: int, references: Sequence[ReferenceView]) -> ReferenceStructure:
        """Reference ``c``'s structure (cached per reference, its neighbours and their poses)."""
        nbs = structure_neighbours(c, references, self.config)
        key = _structure_key(self.backend.key, references[c], [references[j] for j in nbs])
        with self._lock:
            hit = self._cache.get(key)
            if hit is not None:
                self._cache.move_to_end(key)
                return hit
        views = [references[c], *(references[j] for j in nbs)]
        if nbs:
            feats = [self.reference_features(v) for v in views]
            tp = triangulate_reference(
                self.backend, feats, [v.camera for v in views], [v.world_from_cam for v in views], self.config
            )
            nb_uv = np.zeros((len(tp), 2))
            for k in range(1, len(views)):
                sel = tp.neighbour == k
                nb_uv[sel] = feats[k].keypoints[tp.neighbour_kp_idx[sel]]
            st = ReferenceStructure(tp.kp_idx, tp.points_device, tp.angle_deg, [references[j].ref_id for j in nbs],
                                    tp.neighbour - 1, nb_uv)
        else:
            st = ReferenceStructure(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0), [],
                                    np.zeros(0, np.int64), np.zeros((0, 2)))
        if self.config.cache_size > 0:
            with self._lock:
                self._cache[key] = st
                while len(self._cache) > self.config.cache_size:
                    self._cache.popitem(last=False)
        return st

    def localize_batch(
        self,
        batch: QueryBatch,
        references: Sequence[ReferenceView],
        candidates: CandidateStage,
        map_fn: Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]] | None = None,
    ) -> BatchResult:
        """A one-frame batch end to end: features, K candidates, :meth:`localize`; the batch alignment follows as
        ``world_from_cam @ device_from_cam⁻¹``. Timings per stage and ``total`` (seconds) are filled in.

        Args:
            batch: exactly one frame.
            references: the posed references.
            candidates: the pipeline's candidate stage (its index of this reference set is reused), asked for
                this stage's ``k`` candidates.
            map_fn: see :meth:`localize`.
        """
        if len(batch.frames) != 1:
            raise ValueError(f"single-image localization takes one frame, got {len(batch.frames)}")
        t_start = time.perf_counter()
        frame = batch.frames[0]
        t: dict[str, float] = {}
        t0 = time.perf_counter()
        qf = self.backend.extract(frame.image)
        t["features"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        rfeats = candidates.lazy_features(references, self.reference_features)
        cands, _, cdiag = candidates.select([qf], references, rfeats, batch.prior, k=self.config.k)
        t["retrieval"] = time.perf_counter() - t0
        est = self.localize(frame, qf, references, cands[0], batch.prior, map_fn)
        t.update(est.timings)
        fr = est.result
        diag = {"single_image": est.diagnostics, "candidate_selection": [cdiag[0].get("reason")]}
        ok = fr.status == FrameStatus.LOCALIZED and fr.cam_from_world is not None
        world_from_device = fr.cam_from_world.inverse() @ frame.device_from_cam.inverse() if ok else None
        refs_used: dict[str, int] = {}
        if ok:
            refs_used = dict(est.diagnostics.get("inliers_per_reference", {}))
        t["total"] = time.perf_counter() - t_start
        return BatchResult(
            frames=[fr],
            world_from_device=world_from_device,
            status="localized" if ok else "not_localized",
            reason=fr.reason,
            timings={k: round(v, 6) for k, v in t.items()},
            references_used=refs_used,
            diagnostics=diag,
            query_id=batch.query_id,
        )

    def localize(
        self,
        frame: QueryFrame,
        query_feats: Features,
        references: Sequence[ReferenceView],
        candidates: Sequence[int],
        prior: PositionPrior | None = None,
        map_fn: Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]] | None = None,
    ) -> SingleImageEstimate:
        """Localize one image.

        Args:
            frame: the query (its camera; its ``device_from_cam`` is not used here).
            query_feats: its features (this backend).
            references: the posed references.
            candidates: indices into ``references`` of the query's candidates, best first (at most ``k`` used).
            prior: optional position prior (world frame), used by the prior gate.
            map_fn: ``map(fn, items)`` to run per-candidate work concurrently (default: serial).

        Returns:
            The estimate (a localized result or a failure with its reason), timings and diagnostics.
        """
        cfg = self.config
        mapper = map_fn or (lambda fn, items: [fn(x) for x in items])
        t: dict[str, float] = {}
        diag: dict[str, Any] = {}
        cands = list(candidates)[: cfg.k]
        diag["candidates"] = [references[c].ref_id for c in cands]

        def fail(status: FrameStatus, reason: str) -> SingleImageEstimate:
            return SingleImageEstimate(FrameResult(frame.image_id, status, reason), t, diag)

        if not cands:
            return fail(FrameStatus.NO_CANDIDATES, "no candidate reference")
        t0 = time.perf_counter()
        structs = mapper(lambda c: self.structure(c, references), cands)
        t["structure"] = time.perf_counter() - t0
        diag["structure_points"] = {references[c].ref_id: len(s) for c, s in zip(cands, structs, strict=True)}
        t0 = time.perf_counter()
        rfeats = [self.reference_features(references[c]) for c in cands]
        matches = mapper(lambda k: self.backend.match(query_feats, rfeats[k]), list(range(len(cands))))
        t["matching"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ref_pos = {r.ref_id: i for i, r in enumerate(references)}
        parts: list[np.ndarray] = []  # rows: q, X(3), angle, ref_a, u_a, v_a, ref_b, u_b, v_b
        n_stored = 0
        for k, (c, st, m) in enumerate(zip(cands, structs, matches, strict=True)):
            if len(m) == 0 or len(st) == 0:
                continue
            pos = -np.ones(len(rfeats[k].keypoints), np.int64)
            pos[st.kp_idx] = np.arange(len(st))
            rows = pos[m.indices[:, 1]]
            ok = rows >= 0
            if not ok.any():
                continue
            r = rows[ok]
            nb_global = np.array([ref_pos.get(st.neighbours[j], -1) for j in st.neighbour[r]], np.float64)
            n_stored += int(ok.sum())
            parts.append(np.column_stack([
                m.indices[ok, 0], st.points_world[r], st.angle_deg[r], np.full(len(r), c),
                rfeats[k].keypoints[st.kp_idx[r]], nb_global, st.neighbour_uv[r],
            ]))
        n_bridged = 0
        if cfg.bridge_tracks:
            for rows_b in self._bridged_points(query_feats, cands, rfeats, matches, references):
                n_bridged += len(rows_b)
                parts.append(rows_b)
        t["tracks"] = time.perf_counter() - t0
        diag["correspondences_stored_structure"] = n_stored
        diag["correspondences_bridged"] = n_bridged
        if not parts:
            diag["correspondences"] = 0
            return fail(FrameStatus.TOO_FEW_MATCHES, "no query match to triangulated reference keypoints")
        tr = np.concatenate(parts)
        tr = tr[tr[:, 8] >= 0]  # a neighbour no longer among the references cannot observe its point
        tr = _one_per_query_keypoint(tr)
        diag["correspondences"] = int(len(tr))
        if len(tr) < cfg.pnp.min_inliers:
            return fail(
                FrameStatus.TOO_FEW_MATCHES,
                f"{len(tr)} 2D-3D correspondences to triangulated reference keypoints (< {cfg.pnp.min_inliers})",
            )
        q_uv = query_feats.keypoints[tr[:, 0].astype(np.int64)].astype(np.float64)
        t0 = time.perf_counter()
        res = colmap.estimate_absolute_pose(
            q_uv, tr[:, 1:4], frame.camera, max_error_px=cfg.pnp.max_error_px, seed=cfg.pnp.seed,
            max_trials=cfg.pnp.max_trials, refine=cfg.pnp.refine,
        )
        if res is not None and cfg.guided_radius_px > 0 and res.num_inliers >= cfg.guided_min_inliers:
            # Guided re-matching: every structure point of the candidates projected with the first pose, matched
            # to the query keypoints near its projection (the ratio test among neighbours only keeps far more).
            extra = self._guided_tracks(frame, query_feats, res.target_from_source, cands, structs, rfeats,
                                        ref_pos)
            diag["correspondences_guided"] = int(len(extra))
            if len(extra):
                tr = _one_per_query_keypoint(np.concatenate([tr, extra]))
                q_uv = query_feats.keypoints[tr[:, 0].astype(np.int64)].astype(np.float64)
                res2 = colmap.estimate_absolute_pose(
                    q_uv, tr[:, 1:4], frame.camera, max_error_px=cfg.pnp.max_error_px, seed=cfg.pnp.seed,
                    max_trials=cfg.pnp.max_trials, refine=cfg.pnp.refine,
                )
                if res2 is not None and res2.num_inliers >= res.num_inliers:
                    res = res2
        t["pnp"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = self._refine_and_gate(frame, res, tr, q_uv, references, prior, diag)
        t["refinement"] = time.perf_counter() - t0
        return SingleImageEstimate(out, t, diag)

    def _bridged_points(
        self,
        query_feats: Features,
        cands: Sequence[int],
        rfeats: Sequence[Features],
        matches: Sequence[Any],
        references: Sequence[ReferenceView],
    ) -> list[np.ndarray]:
        """Two-reference tracks through the query: a query keypoint matched in candidates A and B makes the
        A-B correspondence, triangulated from A's and B's known poses (same DLT and gates).

        Returns:
            per candidate pair, (P, 11) rows: query keypoint, world point (3), angle, A's index (into
            ``references``), its pixel (2), B's index, its pixel (2).
        """
        cfg = self.config
        q_to_r = []
        for m in matches:
            a = -np.ones(len(query_feats.keypoints), np.int64)
            if len(m):
                a[m.indices[:, 0]] = m.indices[:, 1]
            q_to_r.append(a)
        out = []
        for i in range(len(cands)):
            for j in range(i + 1, len(cands)):
                A, B = references[cands[i]], references[cands[j]]
                if float(np.linalg.norm(A.world_from_cam.t - B.world_from_cam.t)) < cfg.min_baseline_m:
                    continue
                q = np.flatnonzero((q_to_r[i] >= 0) & (q_to_r[j] >= 0))
                if len(q) == 0:
                    continue
                pm = {(0, 1): np.stack([q_to_r[i][q], q_to_r[j][q]], axis=1)}
                kps = [rfeats[i].keypoints.astype(np.float64), rfeats[j].keypoints.astype(np.float64)]
                tri = triangulate_pairs(pm, kps, [A.camera, B.camera], [A.world_from_cam, B.world_from_cam],
                                        cfg.triangulation)
                if (0, 1) not in tri:
                    continue
                ka, kb, Xw, angle, valid = tri[(0, 1)]
                n = int(valid.sum())
                out.append(np.column_stack([
                    q[valid], Xw[valid], angle[valid], np.full(n, cands[i]), kps[0][ka[valid]],
                    np.full(n, cands[j]), kps[1][kb[valid]],
                ]))
        return out

    def _guided_tracks(
        self,
        frame: QueryFrame,
        query_feats: Features,
        cam_from_world: Rigid3,
        cands: Sequence[int],
        structs: Sequence[ReferenceStructure],
        rfeats: Sequence[Features],
        ref_pos: dict[str, int],
    ) -> np.ndarray:
        """Tracks (rows as in :meth:`_bridged_points`) from matching each candidate's structure points to the
        query keypoints within ``guided_radius_px`` of their projection under ``cam_from_world``."""
        cfg = self.config
        cam = frame.camera
        q_kp = query_feats.keypoints.astype(np.float64)
        out = []
        for c, st, f in zip(cands, structs, rfeats, strict=True):
            if len(st) == 0:
                continue
            uv, front = project(cam, cam_from_world.transform(st.points_world))
            vis = front & (uv[:, 0] >= -0.5) & (uv[:, 1] >= -0.5) & (uv[:, 0] < cam.width - 0.5) & (
                uv[:, 1] < cam.height - 0.5
            )
            idx = np.flatnonzero(vis)
            if len(idx) == 0:
                continue
            d2 = ((q_kp[:, None, :] - uv[None, idx, :]) ** 2).sum(axis=2)
            allowed = d2 <= cfg.guided_radius_px**2
            if not allowed.any():
                continue
            sub = f.subset(st.kp_idx[idx])
            m = self.backend.match_guided(query_feats, sub, allowed)
            if len(m) == 0:
                continue
            r = idx[m.indices[:, 1]]
            nb_global = np.array([ref_pos.get(st.neighbours[j], -1) for j in st.neighbour[r]], np.float64)
            out.append(np.column_stack([
                m.indices[:, 0], st.points_world[r], st.angle_deg[r], np.full(len(r), c),
                f.keypoints[st.kp_idx[r]], nb_global, st.neighbour_uv[r],
            ]))
        if not out:
            return np.zeros((0, 11))
        tr = np.concatenate(out)
        return tr[tr[:, 8] >= 0]

    def _refine_and_gate(
        self,
        frame: QueryFrame,
        res: colmap.AbsolutePoseResult | None,
        tr: np.ndarray,
        q_uv: np.ndarray,
        references: Sequence[ReferenceView],
        prior: PositionPrior | None,
        diag: dict[str, Any],
    ) -> FrameResult:
        """Joint refinement of the RANSAC pose and its inlier points against the fixed references (each point is
        seen by the query and two references), then the gates of :class:`SingleImageConfig`.

        The refinement removes the bias of treating triangulated points as exact and gives the pose's marginal
        covariance with the structure's uncertainty included (``structure.bundle_adjust_batch``).
        """
        cfg = self.config
        fid = frame.image_id
        if res is None:
            return FrameResult(fid, FrameStatus.TOO_FEW_INLIERS, "PnP found no pose")
        thr = cfg.pnp.max_error_px
        X = tr[:, 1:4]
        corr = Correspondences(X, q_uv, np.zeros(len(tr), np.int64), np.zeros(len(tr), np.int64),
                               tr[:, 0].astype(np.int64))
        err = np.linalg.norm(
            reprojection_residuals(res.target_from_source, corr, [Rigid3.identity()], [frame.camera]), axis=1
        )
        inl = err <= thr
        gates: dict[str, Any] = {"ransac_inliers": int(inl.sum()), "correspondences": int(len(tr))}
        diag["gates"] = gates
        if inl.sum() < cfg.pnp.min_inliers:
            return FrameResult(
                fid, FrameStatus.TOO_FEW_INLIERS, f"{int(inl.sum())} PnP inliers < {cfg.pnp.min_inliers}"
            )
        sub = tr[inl]
        P = len(sub)
        pts = np.arange(P)
        q_obs = Observations(pts, np.zeros(P, np.int64), q_uv[inl])
        r_obs = Observations(
            np.concatenate([pts, pts]),
            np.concatenate([sub[:, 5], sub[:, 8]]).astype(np.int64),
            np.concatenate([sub[:, 6:8], sub[:, 9:11]]),
        )
        ref_cfw = [r.cam_from_world for r in references]
        ref_cams = [r.camera for r in references]
        world_from_cam = res.target_from_source.inverse()
        cov = None
        if cfg.joint_refinement:
            ba = bundle_adjust_batch(
                [world_from_cam], sub[:, 1:4], q_obs, [frame.camera], r_obs, ref_cfw, ref_cams, [],
                np.zeros((0, 6)), cfg.huber_px, cfg.ba_iterations,
            )
            q_ok = ba.query_residual_px <= thr
            r_ok = (ba.ref_residual_px[:P] <= thr) & (ba.ref_residual_px[P:] <= thr)
            n_in = int((q_ok & r_ok).sum())
            world_from_cam, cov = ba.world_from_cams[0], ba.covariances[0]
            gates["refined_ref_rms_px"] = round(float(np.sqrt(np.mean(ba.ref_residual_px ** 2))), 3)
        else:
            n_in = int(inl.sum())
            cam_from_world = res.target_from_source
            cov_xi, _ = alignment_covariance(cam_from_world, corr.subset(inl), [Rigid3.identity()], [frame.camera])
            if cov_xi is not None:
                # Right perturbation of cam_from_world (ξ) -> of world_from_cam: η = -Ad(cam_from_world) ξ.
                A = adjoint(cam_from_world)
                cov = A @ cov_xi @ A.T
        ratio = n_in / max(len(tr), 1)
        gates.update({"inliers": n_in, "inlier_ratio": round(ratio, 4)})
        if n_in < cfg.pnp.min_inliers:
            return FrameResult(
                fid, FrameStatus.TOO_FEW_INLIERS, f"{n_in} inliers after refinement < {cfg.pnp.min_inliers}"
            )
        if ratio < cfg.min_inlier_ratio:
            return FrameResult(fid, FrameStatus.TOO_FEW_INLIERS, f"inlier ratio {ratio:.2f} < {cfg.min_inlier_ratio}")
        if cov is None or not np.all(np.isfinite(cov)):
            return FrameResult(fid, FrameStatus.TOO_UNCERTAIN, "pose covariance is degenerate")
        sig_m = float(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0)))
        sig_deg = float(np.degrees(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))))
        acc_m, acc_deg = accuracy_radii(cov, self.uncertainty)
        gates["position_sigma_m"] = round(sig_m, 4)
        gates["rotation_sigma_deg"] = round(sig_deg, 4)
        if sig_m > cfg.max_position_sigma_m or sig_deg > cfg.max_rotation_sigma_deg:
            return FrameResult(
                fid, FrameStatus.TOO_UNCERTAIN,
                f"estimated uncertainty (1 sigma) {sig_m:.2f} m / {sig_deg:.2f} deg exceeds the claim limits "
                f"({cfg.max_position_sigma_m} m / {cfg.max_rotation_sigma_deg} deg)",
                accuracy_m=acc_m, accuracy_deg=acc_deg,
            )
        if prior is not None and np.isfinite(prior.radius_m) and prior.radius_m > 0:
            d = float(np.linalg.norm(world_from_cam.t - np.asarray(prior.world_position, float)))
            limit = cfg.prior_sigmas * prior.radius_m + cfg.prior_margin_m
            gates["distance_to_prior_m"] = round(d, 3)
            if d > limit:
                return FrameResult(
                    fid, FrameStatus.REJECTED_INCONSISTENT,
                    f"pose is {d:.1f} m from the position prior (> {limit:.1f} m)",
                )
        ids, counts = np.unique(sub[:, 5].astype(np.int64), return_counts=True)
        diag["inliers_per_reference"] = {references[int(r)].ref_id: int(c) for r, c in zip(ids, counts, strict=True)}
        return FrameResult(
            fid,
            FrameStatus.LOCALIZED,
            f"single image: {n_in} inliers to the structure of {len(ids)} reference(s)",
            cam_from_world=world_from_cam.inverse(),
            num_inliers=n_in,
            covariance=cov,
            accuracy_m=acc_m,
            accuracy_deg=acc_deg,
            reference_ids=sorted(diag["inliers_per_reference"]),
        )


__all__ = [
    "ReferenceStructure",
    "SingleImageConfig",
    "SingleImageEstimate",
    "SingleImageLocalizer",
    "structure_neighbours",
    "triangulate_reference",
]
