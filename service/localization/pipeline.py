"""The MARLoc pipeline: a batch of VIO-posed frames + posed references -> every frame's pose or a reason.

Stages (each its own module with a strict config): features -> candidate selection -> neighbour selection ->
intra-batch triangulation -> 3D-2D correspondences -> PnP (LO-RANSAC, pycolmap) -> refinement (gtsam).

Usage::

    cfg = load_config("default")            # or "reference", a JSON file, or a dict of overrides
    loc = Localizer(cfg)                    # loads models once
    result = loc.localize(batch, references)

The pipeline works in whatever metric world frame the references are given in (a service uses a local ENU frame).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from ..geometry import Rigid3, rotation_angle_deg
from .answer import localized_result
from .batch.common import add_common, batch_common
from .batch.fusion import (
    MIN_SHARE_RATIO,
    FusedAlignment,
    apply_fusion,
    fuse_references,
    more_references_help,
    reference_share_ratio,
    regate_with_measured_correlation,
)
from .batch.joint import joint_refine
from .batch.structure import refine_pair_rotation
from .camera import image_to_normalized
from .context import BatchContext, Support
from .epipolar import epipolar_band
from .features.base import FeatureBackend, Features, Matches
from .features.registry import get_backend
from .gates.batch import batch_failure, gate_batch
from .gates.config import GateConfig  # re-exported with the pipeline's config
from .gates.degeneracy import DegeneracyLimits, check_alignment
from .neighbours import select_neighbours
from .pipeline_config import (  # re-exported: the pipeline's config is imported from here
    CONFIGS,
    FeaturesConfig,
    PairRotationConfig,
    PipelineConfig,
    RetryConfig,
    load_config,
)
from .pnp import (
    AlignmentEstimate,
    Correspondences,
    build_correspondences,
    estimate_alignment,
    refine_alignment,
)
from .refinement import FrameEstimate, cam_covariance_from_device, refine_batch
from .retrieval.stage import RetrievalStage
from .single_image.localizer import SingleImageLocalizer
from .triangulation import frame_points_from_pairs, triangulate_pairs
from .types import BatchResult, FrameStatus, QueryBatch, ReferenceView

__all__ = [
    "CONFIGS",
    "FeaturesConfig",
    "GateConfig",
    "Localizer",
    "PairRotationConfig",
    "PipelineConfig",
    "RetryConfig",
    "load_config",
    "processed_frames",
]

log = logging.getLogger("marloc.pipeline")


def processed_frames(n: int, max_frames: int) -> list[int]:
    """Indices of the frames of an ``n``-frame batch to process: all, or ``max_frames`` spread evenly over the
    batch (first and last included)."""
    if max_frames <= 0 or max_frames >= n:
        return list(range(n))
    if max_frames == 1:
        return [n // 2]
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, max_frames)})


def _no_features(image: np.ndarray, key: str) -> Features:
    """Empty features for a frame that is not processed."""
    h, w = np.asarray(image).shape[:2]
    return Features(np.zeros((0, 2), np.float32), np.zeros((0, 0), np.float32), np.zeros(0, np.float32), (w, h), key)


def _weak(result: BatchResult, processed: Sequence[int]) -> bool:
    """A first pass worth retrying with more candidates: refused, or a processed frame left unclaimed."""
    if result.status != "localized":
        return True
    return any(not result.frames[i].status.is_claim for i in processed)


def _claim_score(result: BatchResult) -> tuple[int, int, float]:
    """Order of two answers for one batch: more claimed frames, then more with own support, then the smaller
    median stated position accuracy."""
    acc = [f.accuracy_m for f in result.frames if f.status.is_claim and f.accuracy_m is not None]
    own = sum(f.status == FrameStatus.LOCALIZED for f in result.frames)
    return result.num_claimed, own, -float(np.median(acc)) if acc else float("-inf")


class Localizer:
    """Localizes query batches against posed references. Build once (loads models), call :meth:`localize`.

    The instance holds the config and the long-lived stages (feature backend, retrieval indices, a thread pool);
    each call's state is a :class:`BatchContext`, so one instance serves several threads at once."""

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = config or PipelineConfig()
        self.backend: FeatureBackend = get_backend(self.config.features.backend, self.config.features.options)
        self.retrieval = RetrievalStage(self.config.candidates, self.backend)
        self.single_image = SingleImageLocalizer(
            self.config.single_image, self.backend, self.reference_features, self.config.uncertainty,
            self.config.gates,
        )
        self._pool: ThreadPoolExecutor | None = None
        self._pool_lock = threading.Lock()

    @property
    def feature_key(self) -> str:
        return self.backend.key

    def reference_features(self, ref: ReferenceView) -> Features:
        """The reference's features for this backend (keypoints in its image pixels): the view's own, else
        ``ref.load_features(key)`` (e.g. the reference cache), else extracted from ``ref.load_image()``; kept on
        the view (``ref.features[key]``)."""
        key = self.feature_key
        feats = ref.features.get(key)
        if feats is None and ref.load_features is not None:
            feats = ref.load_features(key)
        if feats is None:
            if ref.load_image is None:
                raise ValueError(f"reference {ref.ref_id} has no {key} features and no image")
            feats = self.backend.extract(ref.load_image())
        ref.features[key] = feats
        return feats

    def _map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
        """``[fn(x) for x in items]``, ``features.threads`` at a time (order kept). For extraction and matching:
        OpenCV, onnxruntime and numpy's large array operations release the GIL."""
        threads = min(self.config.features.threads, len(items))
        if threads <= 1:
            return [fn(x) for x in items]
        with self._pool_lock:  # one pool however many calls start at once
            if self._pool is None:
                self._pool = ThreadPoolExecutor(max_workers=self.config.features.threads, thread_name_prefix="marloc")
        return list(self._pool.map(fn, items))

    def localize(self, batch: QueryBatch, references: Sequence[ReferenceView]) -> BatchResult:
        """Localize one batch: features, retrieve, triangulate, match, align, gate, refine, fuse, answer (and a
        retry with more candidates when the first answer is weak). One call's state is its :class:`BatchContext`.

        Args:
            batch: frames in time order, in one device frame.
            references: the posed references to consider (candidates are selected among them).

        Returns:
            Per-frame results in query order, the batch alignment, timings and the config in force.
        """
        cfg = self.config
        t_start = time.perf_counter()
        if len(batch.frames) == 1 and cfg.single_image.enabled:
            # Nothing to triangulate with: the structure comes from the references (single_image).
            result = self.single_image.localize_batch(batch, references, self.retrieval, self._map)
            result.config, result.config_hash = cfg.to_dict(), cfg.config_hash()
            return result
        # Frames that are processed (features, triangulation, matching); the others are placed through the batch
        # alignment and their VIO poses (they stay in the joint refinement, tied by the VIO factors).
        ctx = BatchContext(batch, list(references), processed_frames(len(batch.frames), cfg.features.max_frames))
        ctx.diag["processed_frames"] = ctx.processed
        self._extract(ctx)
        cands = self._retrieve(ctx)
        self._triangulate(ctx)
        result = self._match_and_estimate(ctx, cands, ctx.diag)
        result = self._retry(ctx, cands, result)
        return self._finish(ctx, result, t_start)

    # -- the stages, in the order localize runs them ------------------------------------------------------------
    def _extract(self, ctx: BatchContext) -> None:
        """Features of the processed frames (``ctx.qfeats``); the references' (``ctx.rfeats``) read lazily."""
        frames = ctx.batch.frames
        with ctx.timer("features"):
            ctx.processed_feats = self._map(self.backend.extract, [frames[i].image for i in ctx.processed])
        ctx.qfeats = [_no_features(frames[i].image, self.feature_key) for i in range(ctx.n)]
        for i, f in zip(ctx.processed, ctx.processed_feats, strict=True):
            ctx.qfeats[i] = f
        with ctx.timer("reference_features"):
            # Read on first use (thread-safe): every reference's once per reference set when the retrieval index
            # is built, afterwards only the candidates' (matching) and a re-ranked shortlist's.
            ctx.rfeats = self.retrieval.lazy_features(ctx.references, self.reference_features)

    def _retrieve(self, ctx: BatchContext, k: int | None = None) -> list[list[int]]:
        """Candidates per frame (indices into ``ctx.references``; ``k`` per frame, default ``candidates.k``);
        their re-ranking matches go to ``ctx.match_cache``. The first pass (no ``k``) records the candidates and
        how they were chosen in ``ctx.diag``; a retry's are recorded only when its answer is kept."""
        with ctx.timer("retrieval"):
            cands_p, cache_p, diag_p = self.retrieval.select(
                ctx.processed_feats, ctx.references, ctx.rfeats, ctx.batch.prior, k=k
            )
        cands: list[list[int]] = ctx.per_frame(cands_p, list)
        ctx.match_cache.update({(ctx.processed[j], r): m for (j, r), m in cache_p.items()})
        if k is None:
            cand_diag: list[dict] = ctx.per_frame(diag_p, lambda: {"reason": "not processed"})
            ctx.diag["candidates"] = [[ctx.ref_id(r) for r in c] for c in cands]
            ctx.diag["candidate_selection"] = [d.get("reason") for d in cand_diag]
        return cands

    def _triangulate(self, ctx: BatchContext) -> None:
        """Neighbours, their matches and the intra-batch points per frame (``ctx.neighbours``, ``ctx.tris``)."""
        cfg = self.config
        dfc = ctx.device_from_cams
        with ctx.timer("neighbours"):
            nb_p = select_neighbours([dfc[i] for i in ctx.processed], cfg.neighbours)
            ctx.neighbours = ctx.per_frame([[ctx.processed[j] for j in nb] for nb in nb_p], list)
        with ctx.timer("neighbour_matching"):
            keys = sorted({(min(i, j), max(i, j)) for i, nbs in enumerate(ctx.neighbours) for j in nbs})
            pair_matches = dict(zip(keys, self._map(lambda k: self._match_neighbours(ctx, *k), keys), strict=True))
        with ctx.timer("triangulation"):
            ctx.kps = [f.keypoints.astype(np.float64) for f in ctx.qfeats]
            if cfg.pair_rotation.enabled:
                pair_tris = self._triangulate_refined_pairs(ctx, pair_matches)
            else:
                pair_tris = triangulate_pairs(
                    {k: m.indices for k, m in pair_matches.items()}, ctx.kps, ctx.cameras, dfc, cfg.triangulation
                )
            ctx.tris = [frame_points_from_pairs(i, len(ctx.kps[i]), nbs, pair_tris) for i, nbs in
                        enumerate(ctx.neighbours)]
        ctx.diag["triangulated"] = [len(t) for t in ctx.tris]

    def _match_neighbours(self, ctx: BatchContext, i: int, j: int) -> Matches:
        """Matches (i < j) between two frames of the batch, guided by their VIO relative pose if configured."""
        mcfg = self.config.neighbour_matching
        qfeats, cameras, device_from_cams = ctx.qfeats, ctx.cameras, ctx.device_from_cams
        if mcfg.guided:
            cam_j_from_cam_i = device_from_cams[j].inverse() @ device_from_cams[i]
            allowed = epipolar_band(
                qfeats[i].keypoints, qfeats[j].keypoints, cameras[i], cameras[j], cam_j_from_cam_i,
                mcfg.epipolar_px, mcfg.min_depth_m,
            )
            if allowed is not None:
                return self.backend.match_guided(qfeats[i], qfeats[j], allowed)
        return self.backend.match(qfeats[i], qfeats[j])

    def _triangulate_refined_pairs(self, ctx: BatchContext, pair_matches: dict[tuple[int, int], Matches]) -> dict:
        """:func:`triangulate_pairs` with each pair's relative rotation refined from its matches (frame ``a``
        keeps its VIO pose, frame ``b`` is placed at the refined rotation and the VIO baseline; the VIO rotation
        noise over the pair's steps is the prior). Sets ``ctx.refined_pairs``."""
        pc = self.config.pair_rotation
        kps, cameras, device_from_cams = ctx.kps, ctx.cameras, ctx.device_from_cams
        rot_deg = (ctx.batch.vio_sigma or {}).get("rot_deg", self.config.refinement.vio_rot_deg)
        # keypoint noise in original pixels (constant in the detector's pixels; at least the backend's measured)
        px_sigma = self.backend.keypoint_noise_px(pc.pixel_sigma_px, [(int(c.width), int(c.height)) for c in cameras])
        xy: dict[int, np.ndarray] = {}
        out: dict = {}
        corrections: dict[str, float | None] = {}
        for (a, b), m in pair_matches.items():
            idx = m.indices
            poses = device_from_cams
            if len(idx) >= pc.min_matches:
                for f in (a, b):
                    if f not in xy:
                        xy[f] = image_to_normalized(cameras[f], kps[f])
                b_from_a = device_from_cams[b].inverse() @ device_from_cams[a]
                focal = float(np.mean(cameras[a].focal_xy))
                R, inl = refine_pair_rotation(
                    xy[a][idx[:, 0]], xy[b][idx[:, 1]], b_from_a, focal, pc.huber_px,
                    pixel_sigma_px=px_sigma, prior_sigma_rad=np.radians(rot_deg) * np.sqrt(abs(b - a)),
                )
                corr_deg = rotation_angle_deg(R @ b_from_a.R.T)
                if inl >= pc.min_matches and corr_deg <= pc.max_correction_deg:
                    centre_b = -b_from_a.R.T @ b_from_a.t  # VIO baseline, in camera a
                    b_from_a_refined = Rigid3(R, -R @ centre_b)
                    poses = list(device_from_cams)
                    poses[b] = device_from_cams[a] @ b_from_a_refined.inverse()
                    corrections[f"{a}-{b}"] = round(corr_deg, 4)
                else:
                    corrections[f"{a}-{b}"] = None
            out.update(triangulate_pairs({(a, b): idx}, kps, cameras, poses, self.config.triangulation))
        ctx.diag["pair_rotation_deg"] = corrections
        ctx.refined_pairs = {tuple(int(x) for x in k.split("-")) for k, v in corrections.items() if v is not None}
        return out

    def _match_and_estimate(self, ctx: BatchContext, cands: list[list[int]], diag: dict[str, Any]) -> BatchResult:
        """Reference matching (reusing ``ctx.match_cache`` / earlier passes) -> correspondences -> estimate
        (this pass's diagnostics into ``diag``)."""
        min_points = self.config.triangulation.min_points
        tris, rfeats, qfeats, ref_matches = ctx.tris, ctx.rfeats, ctx.qfeats, ctx.ref_matches
        corrs: list[Correspondences] = []
        with ctx.timer("matching"):
            todo = [(i, r) for i in range(ctx.n) if len(tris[i]) >= min_points for r in cands[i]]
            for k in todo:
                if k not in ref_matches and ctx.match_cache.get(k) is not None:
                    ref_matches[k] = ctx.match_cache[k]
            todo_new = [k for k in todo if k not in ref_matches]
            fresh = self._map(lambda k: self.backend.match(qfeats[k[0]], rfeats[k[1]]), todo_new)
            ref_matches.update(zip(todo_new, fresh, strict=True))
            for i in range(ctx.n):
                if len(tris[i]) < min_points:
                    corrs.append(Correspondences.concat([]))
                    continue
                ref_m = [(r, ref_matches[(i, r)].indices, rfeats[r].keypoints) for r in cands[i]]
                corrs.append(build_correspondences(i, tris[i].kp_idx, tris[i].points_device, ref_m))
        diag["correspondences"] = [len(c) for c in corrs]
        return self._estimate_and_refine(ctx, corrs, diag)

    def _retry(self, ctx: BatchContext, cands: list[list[int]], result: BatchResult) -> BatchResult:
        """Adaptive candidates: a batch that is refused or leaves processed frames unclaimed with the first K
        tries the next-ranked references too (the first K's matches are reused); so does one whose stated
        accuracy is mostly its references' errors, which more references average down. The better answer."""
        cfg, diag = self.config, ctx.diag
        retry_k = cfg.retry.k
        weak = _weak(result, ctx.processed) or more_references_help(diag)
        if not (retry_k > cfg.candidates.k and len(ctx.references) > cfg.candidates.k and weak):
            return result
        cands2 = self._retrieve(ctx, retry_k)
        if cands2 == cands:
            return result
        diag2: dict[str, Any] = {}
        result2 = self._match_and_estimate(ctx, cands2, diag2)
        better = _claim_score(result2) > _claim_score(result)
        diag["retry"] = {"k": retry_k, "first": {"status": result.status, "claimed": result.num_claimed},
                         "kept": "retry" if better else "first"}
        if not better:
            return result
        result2.diagnostics.update(diag2)
        diag.update({k: v for k, v in diag2.items() if k != "retry"})
        diag["candidates"] = [[ctx.ref_id(r) for r in c] for c in cands2]
        return result2

    def _finish(self, ctx: BatchContext, result: BatchResult, t_start: float) -> BatchResult:
        """The answer as returned: timings, the config in force, the call's diagnostics, the query id."""
        cfg = self.config
        result.timings = {k: round(v, 6) for k, v in ctx.timer.t.items()}
        result.timings["total"] = round(time.perf_counter() - t_start, 6)
        result.config = cfg.to_dict()
        result.config_hash = cfg.config_hash()
        result.diagnostics.update(ctx.diag)
        result.query_id = ctx.batch.query_id
        for fr in result.frames:
            fr.reference_ids = sorted(set(fr.reference_ids))
        log.info(
            "batch localized",
            extra={
                "query_id": ctx.batch.query_id,
                "status": result.status,
                "claimed": result.num_claimed,
                "frames": ctx.n,
                "total_s": result.timings["total"],
            },
        )
        return result

    # -- estimation: align -> gate -> refine -> fuse -> answer --------------------------------------------------
    def _estimate_and_refine(
        self, ctx: BatchContext, corrs: list[Correspondences], diag: dict[str, Any]
    ) -> BatchResult:
        """One pass's estimate from its N frames' correspondences (diagnostics into ``diag``)."""
        cfg = self.config
        with ctx.timer("pnp"):
            own, own_support, batch_est = self._align(ctx, corrs)
        diag["own_inliers"] = {str(k): v.num_inliers for k, v in own.items()} or {
            str(k): v for k, v in own_support.items()
        }
        ok, reason, ref_cov, ref_amp = self._gate(ctx, batch_est, len(own) or len(own_support), diag)
        if not ok or batch_est is None:
            return batch_failure(cfg, bool(ctx.references), ctx.processed_set, ctx.batch, corrs, ctx.tris,
                                 ctx.neighbours, reason)
        with ctx.timer("refinement"):
            poses, covs, joint_support = self._refine(ctx, batch_est, own, diag)
        if cfg.uncertainty.batch_common != "off":  # batch/common.py: the sub-solutions' scatter, measured
            diag["batch_common"] = batch_common(batch_est, ctx.ref_cam_from_worlds, ctx.ref_cameras, cfg.pnp,
                                                ctx.device_from_cams)
            src, _, per = cfg.uncertainty.batch_common.partition("/")
            covs = covs if src == "measure" else add_common(covs, diag["batch_common"], src, per == "K")
        fusion = self._fuse(ctx, batch_est, covs, ref_cov, diag)
        if fusion is not None:
            poses, covs = apply_fusion(fusion, poses, covs, ctx.device_from_cams)
            ref_cov, ref_amp = fusion.reference_covariance, fusion.reference_amplified
            gate_est = dataclasses.replace(batch_est, covariance=fusion.estimate_covariance)
        else:
            gate_est = batch_est
        support = Support(corrs, own, joint_support)
        return localized_result(cfg, ctx, batch_est, gate_est, support, poses, covs, ref_cov, ref_amp)

    def _align(
        self, ctx: BatchContext, corrs: list[Correspondences]
    ) -> tuple[dict[int, AlignmentEstimate], dict[int, int], AlignmentEstimate | None]:
        """The batch alignment (PnP, LO-RANSAC) and each frame's own support: ``(own, own_support, batch_est)``,
        ``own`` the frames' own estimates (rigid, paper), ``own_support`` their consensus inliers (joint)."""
        cfg, n = self.config, ctx.n
        ref_cfw, ref_cams = ctx.ref_cam_from_worlds, ctx.ref_cameras
        own: dict[int, AlignmentEstimate] = {}
        own_support: dict[int, int] = {}  # joint: frames with >= pnp.min_inliers consensus inliers
        batch_est: AlignmentEstimate | None = None
        if cfg.refinement.method in ("rigid", "joint"):
            allc = Correspondences.concat(corrs)
            batch_est = estimate_alignment(allc, ref_cfw, ref_cams, cfg.pnp, cfg.gates.min_batch_inliers)
            if batch_est is not None:
                for i in range(n):
                    sel = (batch_est.correspondences.frame_idx == i) & batch_est.inlier_mask
                    if sel.sum() < cfg.pnp.min_inliers:
                        continue
                    if cfg.refinement.method == "joint":
                        # The bundle adjustment re-estimates every frame; a frame's own support is its share of
                        # the consensus (a per-frame re-fit here would only be thrown away).
                        own_support[i] = int(sel.sum())
                        continue
                    sub = batch_est.correspondences.subset(sel)
                    est = refine_alignment(batch_est.world_from_device, sub, ref_cfw, ref_cams, cfg.pnp)
                    if est is not None and est.num_inliers >= cfg.pnp.min_inliers:
                        own[i] = est
            return own, own_support, batch_est
        for i in range(n):
            est = estimate_alignment(corrs[i], ref_cfw, ref_cams, cfg.pnp)
            if est is not None:
                own[i] = est
        if own:
            # The batch-level view used by the gates: the best frame's estimate on all correspondences.
            best = max(own, key=lambda k: own[k].num_inliers)
            allc = Correspondences.concat(corrs)
            batch_est = refine_alignment(own[best].world_from_device, allc, ref_cfw, ref_cams, cfg.pnp)
            if batch_est is None:
                batch_est = own[best]
        return own, own_support, batch_est

    def _gate(
        self, ctx: BatchContext, batch_est: AlignmentEstimate | None, n_own: int, diag: dict[str, Any]
    ) -> tuple[bool, str, np.ndarray | None, np.ndarray | None]:
        """Is the batch alignment trusted: ``(ok, reason, ref_cov, ref_amp)``, the latter two the alignment's
        (6, 6) covariances (device frame) due to the references' pose errors and their amplified part."""
        cfg, n, dfc = self.config, ctx.n, ctx.device_from_cams
        ref_cfw, ref_cams = ctx.ref_cam_from_worlds, ctx.ref_cameras
        ok, reason, gate_info, ref_cov, ref_amp = gate_batch(
            cfg, batch_est, n_own, n, dfc[n // 2], ref_cfw, ref_cams, ctx.references,
            lambda rc: regate_with_measured_correlation(cfg, batch_est, ref_cfw, ref_cams, ctx.references,
                                                        dfc[n // 2], n_own, n, rc, diag),
        )
        diag["gates"] = gate_info
        if ok and batch_est is not None:
            why, diag["degeneracy"] = self._degeneracy(ctx, batch_est)
            if why is not None:
                ok, reason = False, why
        return ok, reason, ref_cov, ref_amp

    def _degeneracy(self, ctx: BatchContext, batch_est: AlignmentEstimate) -> tuple[str | None, dict[str, Any]]:
        """Geometric causes of a confident wrong pose the gate's covariance does not carry (gates/degeneracy.py):
        ``(why refused or None, diagnostics)``. Their wrong-pose tests are on the estimate's own share, as the
        claim gate's (references exact: ``ref_cov`` None), since a claim promises a pose determined by the data
        relative to the references."""
        cfg, batch = self.config, ctx.batch
        g, dg = cfg.gates, cfg.degeneracy
        vio_sigma = batch.vio_sigma or {}
        processed = ctx.processed_set
        return check_alignment(
            dg,
            DegeneracyLimits.of(cfg.gates, dg),
            cfg.uncertainty, batch_est, None, ctx.tris, ctx.kps, ctx.cameras, ctx.device_from_cams,
            ctx.ref_cam_from_worlds, ctx.ref_cameras, cfg.pnp, g.min_batch_inliers,
            vio_sigma.get("rot_deg", cfg.refinement.vio_rot_deg),
            vio_sigma.get("trans_frac", cfg.refinement.vio_trans_frac),
            ctx.refined_pairs,
            self.backend.keypoint_noise_px(cfg.pair_rotation.pixel_sigma_px,
                                           [(int(c.width), int(c.height)) for c in ctx.cameras]),
            [f.image if i in processed else None for i, f in enumerate(batch.frames)],
            structure_refined=cfg.refinement.method == "joint",
        )

    def _refine(
        self, ctx: BatchContext, batch_est: AlignmentEstimate, own: dict[int, AlignmentEstimate],
        diag: dict[str, Any],
    ) -> tuple[list[Rigid3], list[np.ndarray | None], dict[int, tuple[int, list[int]]] | None]:
        """Every frame's ``world_from_cam`` and (6, 6) covariance (camera frame), and with the joint refinement
        each frame's support after it ``{frame: (inliers, reference indices)}`` (else None)."""
        cfg = self.config
        if cfg.refinement.method == "joint":
            joint = joint_refine(cfg, self.backend, ctx.batch, batch_est, ctx.tris, ctx.kps,
                                 ctx.ref_cam_from_worlds, ctx.ref_cameras, diag)
            if joint is not None:
                return joint
        estimates = {k: FrameEstimate(v.world_from_device, v.covariance, v.num_inliers) for k, v in own.items()}
        init = batch_est.world_from_device if cfg.refinement.method in ("rigid", "joint") else None
        poses, covs = refine_batch(ctx.device_from_cams, estimates, cfg.refinement, init, ctx.batch.vio_sigma)
        diag["pose_graph"] = {"method": cfg.refinement.method, "unary_frames": sorted(estimates)}
        return poses, covs, None

    def _fuse(
        self, ctx: BatchContext, batch_est: AlignmentEstimate, covs: list[np.ndarray | None],
        ref_cov: np.ndarray | None, diag: dict[str, Any],
    ) -> FusedAlignment | None:
        """Every reference the batch sees, not only the pooled consensus's one (batch/fusion.py), where the
        references' own errors are most of the answer's uncertainty; None when not fused."""
        cfg, mid, dfc = self.config, ctx.n // 2, ctx.device_from_cams
        if not (cfg.uncertainty.fuse_references and cfg.refinement.method in ("rigid", "joint")
                and ref_cov is not None):
            return None
        ratio = reference_share_ratio(covs[mid], cam_covariance_from_device(ref_cov, dfc[mid]), cfg.uncertainty)
        diag["reference_share_ratio"] = None if ratio is None else round(ratio, 3)
        if ratio is None or not ratio >= MIN_SHARE_RATIO:
            return None
        with ctx.timer("fusion"):
            fusion, diag["fusion"] = fuse_references(cfg, batch_est, ctx.ref_cam_from_worlds, ctx.ref_cameras,
                                                     ctx.references, dfc[mid], covs[mid])
        return fusion
