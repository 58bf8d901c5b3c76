"""Single-image localization against posed references (no VIO, no neighbours): structure from the known poses.

A one-frame request (an OSCP GeoPose request, a ``/v1/localize`` batch of one frame) has nothing to triangulate
its own keypoints with. The classic answer for posed references without a map:

1. candidates: the query's K best references (the pipeline's candidate stage: prior radius, then VLAD);
2. structure: each candidate's keypoints triangulated with its nearest overlapping *references*, from the
   references' **known** poses (matching guided by the exact epipolar geometry of the two posed views, the same
   DLT + gates as the intra-batch triangulation, widest angle per keypoint). It is computed on demand and kept in
   memory per reference (LRU), so a warm area pays nothing (bench/single_image.py measures cold vs warm);
3. 2D-3D: query keypoints matched to the candidates' keypoints and to their triangulated keypoints alone
   (fewer distractors in the ratio test), plus tracks through the query (a query keypoint matched in two
   candidates, triangulated from their known poses); then LO-RANSAC P3P + refinement (pycolmap, through
   ``adapters/colmap.py``) and a joint refinement of the pose and its points against the fixed references;
4. gates: inliers, inlier ratio, the pipeline's one claim gate
   (:func:`service.localization.gates.claim.claim_single_image`, the batch path's, plus its epipolar-rotation
   test: P(error > ``gates.wrong_position_m`` or ``wrong_rotation_deg``) < ``gates.max_wrong_probability``
   under :mod:`service.localization.uncertainty`, which also states the 68 % accuracy, on the pose's covariance
   plus what the references' own pose errors carry to it: ``uncertainty.carried_reference_covariance``) and,
   with a prior, its distance to the prior: a pose that fails any of them is reported as a failure with the
   reason, never as a pose.

Structure (points, tracks through the query, the cache): :mod:`.structure`; step 3's refinement: :mod:`.refine`.

Frames: the references' world frame throughout (``cam_from_world`` / ``world_from_cam``, metres, OpenCV camera
axes). Covariances: (6, 6), right perturbation of ``world_from_cam`` ([rotation (rad), translation (m)]).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import Field

from ...geometry import Rigid3, rotation_angle_deg
from ..adapters import colmap
from ..config import StageConfig
from ..features.base import FeatureBackend, Features
from ..gates.claim import claim_single_image
from ..pnp import Correspondences, PnPConfig, reprojection_residuals
from ..retrieval.stage import RetrievalStage
from ..triangulation import TriangulationConfig
from ..types import BatchResult, FrameResult, FrameStatus, PositionPrior, QueryBatch, QueryFrame, ReferenceView
from ..uncertainty import UncertaintyConfig, carried_reference_covariance
from .pairs import epipolar_rotation
from .refine import Pairs, claim_sigma_scale, joint_refinement, pnp_covariance
from .structure import (
    ReferenceStructure,
    StructureCache,
    bridged_tracks,
    guided_tracks,
    one_per_query_keypoint,
    structure_neighbours,
    structure_tracks,
    triangulate_reference,
)

if TYPE_CHECKING:
    from ..gates.config import GateConfig


class SingleImageConfig(StageConfig):
    """Single-image localization (one-frame batches).

    Attributes:
        enabled: localize one-frame batches this way (else they fail with ``no_neighbour``).
        k: candidate references the query is matched with (their 2D-3D correspondences are pooled). 5 rather than 3:
            at street density (kitti02-street, references ~5 m apart) the 3 references nearest the true centre
            are among the candidates 2.85 of 3 times instead of 2.15, and with 4 structure neighbours the share of
            frames with a right pose at all (ungated) rises from 0.65 to 0.85 (bench/README.md, "the structure
            ceiling raised").
        structure_neighbours: other references each candidate is triangulated with (nearest centres first); 4
            rather than 2, see ``k``.
        max_neighbour_distance_m: a structure neighbour's centre is at most this far (0 = no limit).
        max_neighbour_angle_deg: ... and its optical axis at most this far from the candidate's.
        min_baseline_m: ... and its centre at least this far (no parallax below).
        epipolar_px: guided reference-reference matching: band around the exact epipolar line (pixels).
        bridge_tracks: also triangulate two-reference tracks through the query (a query keypoint matched in two
            candidates links their keypoints; triangulated from the two known reference poses).
        structure_matching: also match the query against each candidate's triangulated keypoints alone (the
            ratio test then competes among the points only): more 2D-3D correspondences where the structure is
            sparse (bench/README.md, "Single image").
        guided_radius_px: after a first pose, every structure point of the candidates is projected into the
            query and matched to its keypoints within this radius (0 = off).
        guided_min_inliers: ... when the first pose has at least this many inliers.
        triangulation: gates of the reference-reference triangulation.
        pnp: the 2D-3D LO-RANSAC (threshold in query pixels) and its ``min_inliers``.
        min_inlier_ratio: inliers / 2D-3D correspondences.
        sigma_scale: the joint refinement's covariance is scaled by ``sigma_scale²`` before the pipeline's
            calibrated model turns it into the stated 68 % radii and the claim gate (the answer carries the
            scaled covariance). The refinement treats the reference-reference matches as independent, but a
            wrong match along an epipolar line triangulates consistently, so single-image poses are more often
            off than their covariance says. Fitted on the dev scenes (bench/README.md, "Single image"); what
            matters is the product with ``uncertainty.position_scale`` / ``rotation_scale`` (2.8 / 2.4; 2.2 for
            both when fitted): at a product of 1.8 kitti00's claims had precision 0.82 (their 68 % radius held
            73 % of them), at 2.3 / 2.5 still 0.86 / 0.83, from 2.7 to 3.1 precision 1.00 on every scene; 1.1
            (products 3.08 / 2.64, geometric mean 2.85 as 1.3 × 2.2 was; precision 1.00 on a subset of every
            dev scene, bench/README.md, "Refit after the finer poses"). 1.6 since the pipeline's factors became
            2.0 / 1.8 (issue 18): products 3.2 / 2.9, in the range that gave precision 1.00 (the references'
            own errors are added after it, unscaled). The agreement of independent sources is ~1 on every dev
            scene; below 1.5 kitti00 claims poses 0.5-2 m off along the road resting on two-view points only
            (bench/README.md, "§1 (h20si)"; "Session 9 — si"). ``verified_min_views``: see below.
        verified_sigma_scale: ``sigma_scale`` where a third reference checks the structure (``verified_min_views``
            ``more_views`` observations within ``pnp.max_error_px``): a chance match consistent along one pair's
            epipolar line (what ``sigma_scale`` covers) is not so in a third view. None: ``sigma_scale`` always.
        joint_refinement: refine the pose and its inlier points together against the fixed references (else
            the RANSAC pose and a covariance that treats the points as exact).
        huber_px: Huber threshold of that refinement (pixels).
        ba_iterations: its Levenberg-Marquardt iterations.
        prior_sigmas: with a prior, the answer's centre must lie within ``prior_sigmas * radius + prior_margin_m``
            of the prior position (a GPS fix is no proof, but a pose far from it is more likely wrong than right).
        prior_margin_m: see above.
        cache_size: references whose structure is kept in memory.
        pair_constraints: add the query-candidate 2D-2D matches whose query keypoint has no 2D-3D correspondence
            to the joint refinement as two-view points (the query + one fixed reference; 3 unknowns for 4
            observations: one epipolar constraint each on the rotation and the baseline direction, none on the
            distance along the baseline), selected by ``pair_triangulation`` under the RANSAC pose
            (:mod:`service.localization.single_image.pairs`). The pose covariance then gives each kind of point
            its own a-posteriori pixel sigma. Measured on every dev scene: bench/README.md, "Single image".
        pair_triangulation: their gates (reprojection in the query and the reference under the RANSAC pose,
            i.e. an epipolar test; angle; depth).
        max_pair_points: at most this many pair points per query (first candidate first).
        pair_sigma_min_ratio: the pair points' pixel sigma is at least this times the 2D-3D points' (1: pair
            matches are trusted no more than a 2D-3D match; their own residuals, one degree of freedom per
            point, do not see a reference's pose error, which moves the query's rotation with it).
        more_views: in the joint refinement, a point (2D-3D or pair) is also observed by every other candidate
            where its query keypoint was matched and it reprojects within ``pnp.max_error_px`` (the reference's
            known pose): a two-view point gains baselines (:func:`single_image.structure.more_reference_views`).
        agreement: widen the covariance by the measured agreement of independent sources of points (each
            reference pair's structure, each reference's pair points: the pose moved by leaving one out, against
            the move the covariance predicts; :func:`single_image.pairs.pose_covariance_and_agreement`) when it
            exceeds 1: a source whose errors are consistent (wrong reference-reference matches along an epipolar
            line triangulate consistently; no residual of its own shows them) pulls the pose away from the
            others. Never below the model (a factor < 1 from a few sources is noise). Needs two sources.
        agreement_min_points: a source with fewer points is not left out on its own.
        cluster_gap_ratio: set: the agreement's sources are reference clusters, not pairs (measured, not taken).
        epipolar_rotation_check: refuse a pose whose rotation lies farther from the rotation the
            query-reference epipolar geometry alone gives (:func:`single_image.pairs.epipolar_rotation`: no
            structure, so no consistent wrong reference-reference match can bend it) than the claim gate's own
            ``1 - max_wrong_probability`` rotation radius: the structure then contradicts the structure-free
            evidence (measured: kitti00's and kitti02-street's wrong poses are 0.3-1.8 deg from it while that
            rotation is 0.04-0.5 deg from the truth; bench/README.md, "§1 (h20si)"). Off: that rotation's own
            error is systematic elsewhere (strecha-fountain: 0.2-1.7 deg from the truth, accurate poses
            0.24-1.69 deg from it; neither a homography test nor its own covariance flags it), so on it refuses
            right poses.
    """

    enabled: bool = True
    k: int = Field(5, ge=1)
    structure_neighbours: int = Field(4, ge=1)
    max_neighbour_distance_m: float = Field(60.0, ge=0)
    max_neighbour_angle_deg: float = Field(70.0, gt=0, le=180)
    min_baseline_m: float = Field(0.05, ge=0)
    epipolar_px: float = Field(4.0, gt=0)
    bridge_tracks: bool = True
    structure_matching: bool = True
    guided_radius_px: float = Field(0.0, ge=0)
    guided_min_inliers: int = Field(8, ge=4)
    triangulation: TriangulationConfig = TriangulationConfig(min_points=0)
    pnp: PnPConfig = PnPConfig(min_inliers=15)
    min_inlier_ratio: float = Field(0.15, ge=0, le=1)
    sigma_scale: float = Field(1.6, gt=0)
    verified_sigma_scale: float | None = Field(1.0, gt=0)
    verified_min_views: int = Field(3, ge=1)
    joint_refinement: bool = True
    huber_px: float = Field(1.0, gt=0)
    ba_iterations: int = Field(15, ge=1)
    prior_sigmas: float = Field(3.0, gt=0)
    prior_margin_m: float = Field(10.0, ge=0)
    cache_size: int = Field(512, ge=0)
    pair_constraints: bool = True
    pair_triangulation: TriangulationConfig = TriangulationConfig(min_points=0, max_reproj_px=2.0, min_angle_deg=1.0)
    max_pair_points: int = Field(400, ge=0)
    pair_sigma_min_ratio: float = Field(1.0, ge=0)
    more_views: bool = True
    agreement: bool = True
    epipolar_rotation_check: bool = False
    agreement_min_points: int = Field(5, ge=2)
    cluster_gap_ratio: float | None = Field(None, gt=0)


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


class SingleImageLocalizer:
    """Localizes one image against posed references. Holds the in-memory structure cache (thread-safe).

    Args:
        config: the stage config.
        backend: the feature backend (the pipeline's: query and reference features must be of one kind).
        reference_features: ``ReferenceView -> Features`` of this backend (the pipeline's lazy loader).
        uncertainty: the pipeline's uncertainty model: the stated ``accuracy_m`` / ``accuracy_deg`` are its
            68 % radii of the pose covariance.
        gates: the pipeline's gate config: a pose is claimed only when its ``1 - max_wrong_probability`` radii
            (same model) are within ``wrong_position_m`` / ``wrong_rotation_deg``.
    """

    def __init__(
        self,
        config: SingleImageConfig,
        backend: FeatureBackend,
        reference_features: Callable[[ReferenceView], Features],
        uncertainty: UncertaintyConfig | None,
        gates: GateConfig,
    ) -> None:
        self.config = config
        self.uncertainty = uncertainty or UncertaintyConfig()
        self.gates = gates
        self.backend = backend
        self.reference_features = reference_features
        self.structures = StructureCache(config, backend, reference_features)

    def clear_cache(self) -> None:
        """Forget every cached structure (the next query pays the on-demand triangulation again)."""
        self.structures.clear()

    def structure(self, c: int, references: Sequence[ReferenceView]) -> ReferenceStructure:
        """Reference ``c``'s structure (see :class:`StructureCache`)."""
        return self.structures.get(c, references)

    def localize_batch(
        self,
        batch: QueryBatch,
        references: Sequence[ReferenceView],
        candidates: RetrievalStage,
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
        cm = self._match_candidates(query_feats, references, cands, mapper, t, diag)
        t0 = time.perf_counter()
        parts = self._track_parts(query_feats, references, cm, diag)
        t["tracks"] = time.perf_counter() - t0
        if not parts:
            diag["correspondences"] = 0
            return fail(FrameStatus.TOO_FEW_MATCHES, "no query match to triangulated reference keypoints")
        tr = np.concatenate(parts)
        tr = tr[tr[:, 8] >= 0]  # a neighbour no longer among the references cannot observe its point
        tr = one_per_query_keypoint(tr)
        diag["correspondences"] = int(len(tr))
        if len(tr) < cfg.pnp.min_inliers:
            return fail(
                FrameStatus.TOO_FEW_MATCHES,
                f"{len(tr)} 2D-3D correspondences to triangulated reference keypoints (< {cfg.pnp.min_inliers})",
            )
        t0 = time.perf_counter()
        res, tr, q_uv = self._absolute_pose(frame, query_feats, tr, cm, diag)
        t["pnp"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        pairs = (query_feats, cands, cm.features, cm.matches) if cfg.pair_constraints else None
        out = self._refine_and_gate(frame, res, tr, q_uv, references, prior, diag, pairs)
        t["refinement"] = time.perf_counter() - t0
        return SingleImageEstimate(out, t, diag)

    def _match_candidates(
        self,
        query_feats: Features,
        references: Sequence[ReferenceView],
        cands: list[int],
        mapper: Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]],
        t: dict[str, float],
        diag: dict[str, Any],
    ) -> _CandidateMatches:
        """The candidates' structures (timing ``structure``) and the query's matches to them (``matching``)."""
        t0 = time.perf_counter()
        structs = mapper(lambda c: self.structure(c, references), cands)
        t["structure"] = time.perf_counter() - t0
        diag["structure_points"] = {references[c].ref_id: len(s) for c, s in zip(cands, structs, strict=True)}
        t0 = time.perf_counter()
        rfeats = [self.reference_features(references[c]) for c in cands]
        matches = mapper(lambda k: self.backend.match(query_feats, rfeats[k]), list(range(len(cands))))
        smatches = None
        if self.config.structure_matching:
            # The query matched against each candidate's triangulated keypoints alone: fewer distractors compete
            # in the ratio test than among all its keypoints.
            smatches = mapper(
                lambda k: self.backend.match(query_feats, rfeats[k].subset(structs[k].kp_idx))
                if len(structs[k]) >= 2 else None,
                list(range(len(cands))),
            )
        t["matching"] = time.perf_counter() - t0
        diag["matches"] = [int(len(m)) for m in matches]
        ref_pos = {r.ref_id: i for i, r in enumerate(references)}
        return _CandidateMatches(cands, structs, rfeats, matches, smatches, ref_pos)

    def _track_parts(
        self, query_feats: Features, references: Sequence[ReferenceView], cm: _CandidateMatches, diag: dict[str, Any]
    ) -> list[np.ndarray]:
        """The 2D-3D rows through the stored structure and, when enabled, the bridged two-reference tracks."""
        parts, n_stored = structure_tracks(cm.candidates, cm.structures, cm.features, cm.matches, cm.ref_pos,
                                           cm.structure_matches)
        n_bridged = 0
        if self.config.bridge_tracks:
            for rows_b in bridged_tracks(query_feats, cm.candidates, cm.features, cm.matches, references,
                                         self.config):
                n_bridged += len(rows_b)
                parts.append(rows_b)
        diag["correspondences_stored_structure"] = n_stored
        diag["correspondences_bridged"] = n_bridged
        return parts

    def _absolute_pose(
        self, frame: QueryFrame, query_feats: Features, tr: np.ndarray, cm: _CandidateMatches, diag: dict[str, Any]
    ) -> tuple[colmap.AbsolutePoseResult | None, np.ndarray, np.ndarray]:
        """LO-RANSAC P3P on the 2D-3D rows ``tr``, then, when enabled and the first pose is good enough, guided
        re-matching under it and a second RANSAC kept when it has at least as many inliers.

        Returns:
            The pose (``target_from_source`` = cam_from_world) or None, the rows it was found on and their
            (M, 2) query pixels.
        """
        cfg = self.config
        q_uv = query_feats.keypoints[tr[:, 0].astype(np.int64)].astype(np.float64)
        res = colmap.estimate_absolute_pose(
            q_uv, tr[:, 1:4], frame.camera, max_error_px=cfg.pnp.max_error_px, seed=cfg.pnp.seed,
            max_trials=cfg.pnp.max_trials, refine=cfg.pnp.refine,
        )
        if res is not None and cfg.guided_radius_px > 0 and res.num_inliers >= cfg.guided_min_inliers:
            # Guided re-matching: every structure point of the candidates projected with the first pose, matched
            # to the query keypoints near its projection (the ratio test among neighbours only keeps far more).
            extra = guided_tracks(self.backend, frame.camera, query_feats, res.target_from_source, cm.candidates,
                                  cm.structures, cm.features, cm.ref_pos, cfg.guided_radius_px)
            diag["correspondences_guided"] = int(len(extra))
            if len(extra):
                tr = one_per_query_keypoint(np.concatenate([tr, extra]))
                q_uv = query_feats.keypoints[tr[:, 0].astype(np.int64)].astype(np.float64)
                res2 = colmap.estimate_absolute_pose(
                    q_uv, tr[:, 1:4], frame.camera, max_error_px=cfg.pnp.max_error_px, seed=cfg.pnp.seed,
                    max_trials=cfg.pnp.max_trials, refine=cfg.pnp.refine,
                )
                if res2 is not None and res2.num_inliers >= res.num_inliers:
                    res = res2
        return res, tr, q_uv

    def _refine_and_gate(
        self,
        frame: QueryFrame,
        res: colmap.AbsolutePoseResult | None,
        tr: np.ndarray,
        q_uv: np.ndarray,
        references: Sequence[ReferenceView],
        prior: PositionPrior | None,
        diag: dict[str, Any],
        pairs: Pairs | None = None,
    ) -> FrameResult:
        """The RANSAC pose's inliers, the refinement (:func:`.refine.joint_refinement`, or the RANSAC pose with
        :func:`.refine.pnp_covariance`), then the gates of :class:`SingleImageConfig` (:meth:`_claim`)."""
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
        world_from_cam = res.target_from_source.inverse()
        if cfg.joint_refinement:
            world_from_cam, cov, n_in = joint_refinement(cfg, frame, world_from_cam, sub, q_uv[inl], tr, references,
                                                         pairs, gates)
        else:
            n_in = int(inl.sum())
            cov = pnp_covariance(frame, res.target_from_source, corr.subset(inl))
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
        return self._claim(frame, world_from_cam, cov, sub, n_in, references, prior, diag, pairs)

    def _claim(
        self,
        frame: QueryFrame,
        world_from_cam: Rigid3,
        cov: np.ndarray,
        sub: np.ndarray,
        n_in: int,
        references: Sequence[ReferenceView],
        prior: PositionPrior | None,
        diag: dict[str, Any],
        pairs: Pairs | None,
    ) -> FrameResult:
        """The claim gate on the refined pose (covariance scaled by ``sigma_scale²`` and the sources' agreement,
        plus what the references' own pose errors carry to it), then the prior gate: a localized result or the
        failure with its reason."""
        cfg = self.config
        fid = frame.image_id
        gates = diag["gates"]
        cov = cov * claim_sigma_scale(cfg, gates) ** 2
        lam = gates.get("agreement_variance_factor")
        if cfg.agreement and lam is not None and lam > 1.0:
            cov = cov * lam  # the sources disagree beyond the covariance: it is widened by their measured factor
        sig_m = float(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0)))
        sig_deg = float(np.degrees(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))))
        # What the references' own pose errors carry to a pose on the structure they fixed (their share of the
        # inlier observations as weights).
        r_ids, r_counts = np.unique(np.concatenate([sub[:, 5], sub[:, 8]]).astype(np.int64), return_counts=True)
        cov_ref = carried_reference_covariance(
            world_from_cam, [references[int(r)] for r in r_ids], r_counts.astype(np.float64), self.uncertainty
        )
        d_epi = self._epipolar_rotation(frame, world_from_cam, references, gates, pairs)
        decision = claim_single_image(cov, self.uncertainty, self.gates, cov_ref, d_epi)
        acc_m, acc_deg = decision.position_m68, decision.rotation_deg68
        gates["position_sigma_m"] = round(sig_m, 4)
        gates["rotation_sigma_deg"] = round(sig_deg, 4)
        gates.update({k: round(v, 4) if isinstance(v, float) else v for k, v in decision.info().items()})
        if not decision.claimed:
            return FrameResult(fid, FrameStatus.TOO_UNCERTAIN, decision.reason, accuracy_m=acc_m, accuracy_deg=acc_deg)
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
            reference_covariance=cov_ref,
        )

    def _epipolar_rotation(
        self,
        frame: QueryFrame,
        world_from_cam: Rigid3,
        references: Sequence[ReferenceView],
        gates: dict[str, Any],
        pairs: Pairs | None,
    ) -> float | None:
        """When enabled (``epipolar_rotation_check``), the pose's rotation (deg) from the one the query-reference
        epipolar geometry alone gives, recorded in ``gates``; the claim gate compares it
        (:func:`service.localization.gates.claim.claim_single_image`). None: not enabled or not measured."""
        if not (self.config.epipolar_rotation_check and pairs is not None):
            return None
        qf_, cands_, rfeats_, matches_ = pairs
        R_epi, n_epi = epipolar_rotation(frame.camera, qf_.keypoints, cands_, rfeats_, matches_, references)
        if R_epi is None:
            return None
        d_epi = rotation_angle_deg(world_from_cam.inverse().R @ R_epi.T)
        gates["epipolar_rotation_deg"] = round(d_epi, 3)
        gates["epipolar_inliers"] = n_epi
        return d_epi


@dataclass
class _CandidateMatches:
    """The query's candidates with what it was matched against (per candidate, in order).

    Attributes:
        candidates: indices into the references.
        structures: their structures.
        features: their features.
        matches: the query's matches to all their keypoints.
        structure_matches: ... to their triangulated keypoints alone (``structure_matching``), else None.
        ref_pos: ``ref_id -> index`` into the references.
    """

    candidates: list[int]
    structures: list[ReferenceStructure]
    features: list[Features]
    matches: list[Any]
    structure_matches: list[Any] | None
    ref_pos: dict[str, int]


__all__ = [
    "ReferenceStructure",
    "SingleImageConfig",
    "SingleImageEstimate",
    "SingleImageLocalizer",
    "structure_neighbours",
    "triangulate_reference",
]
