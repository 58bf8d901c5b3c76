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
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any

import numpy as np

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
from .epipolar import epipolar_band
from .features.base import FeatureBackend, Features, Matches
from .features.registry import get_backend
from .gates.batch import batch_failure, gate_alignment, reference_covariance, why_no_own
from .gates.claim import claim_gate
from .gates.config import GateConfig  # re-exported with the pipeline's config
from .gates.degeneracy import DegeneracyLimits, check_alignment
from .geometry import Rigid3, pose_errors, rotation_angle_deg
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
from .retrieval.stage import CandidateStage
from .single_image.localizer import SingleImageLocalizer
from .triangulation import TriangulatedPoints, frame_points_from_pairs, triangulate_pairs
from .types import BatchResult, FrameResult, FrameStatus, QueryBatch, ReferenceView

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


class _Timer:
    def __init__(self) -> None:
        self.t: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.t[name] = self.t.get(name, 0.0) + time.perf_counter() - t0


class Localizer:
    """Localizes query batches against posed references. Build once (loads models), call :meth:`localize`."""

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = config or PipelineConfig()
        self.backend: FeatureBackend = get_backend(self.config.features.backend, self.config.features.options)
        self.candidates = CandidateStage(self.config.candidates, self.backend)
        self.single_image = SingleImageLocalizer(
            self.config.single_image, self.backend, self.reference_features, self.config.uncertainty,
            self.config.gates,
        )
        self._pool: ThreadPoolExecutor | None = None
        self._refs: list[ReferenceView] = []
        self._processed: set[int] = set()
        self._refined_pairs: set[tuple[int, int]] = set()  # pairs whose rotation was refined (this batch)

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
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.config.features.threads, thread_name_prefix="marloc")
        return list(self._pool.map(fn, items))

    def _extract_all(self, images: Sequence[np.ndarray]) -> list[Features]:
        """Features of every image (see :meth:`_map`)."""
        return self._map(self.backend.extract, images)

    def _match_neighbours(
        self, i: int, j: int, qfeats: list[Features], cameras: list, device_from_cams: list[Rigid3]
    ) -> Matches:
        """Matches (i < j) between two frames of the batch, guided by their VIO relative pose if configured."""
        mcfg = self.config.neighbour_matching
        if mcfg.guided:
            cam_j_from_cam_i = device_from_cams[j].inverse() @ device_from_cams[i]
            allowed = epipolar_band(
                qfeats[i].keypoints, qfeats[j].keypoints, cameras[i], cameras[j], cam_j_from_cam_i,
                mcfg.epipolar_px, mcfg.min_depth_m,
            )
            if allowed is not None:
                return self.backend.match_guided(qfeats[i], qfeats[j], allowed)
        return self.backend.match(qfeats[i], qfeats[j])

    def localize(self, batch: QueryBatch, references: Sequence[ReferenceView]) -> BatchResult:
        """Localize one batch.

        Args:
            batch: frames in time order, in one device frame.
            references: the posed references to consider (candidates are selected among them).

        Returns:
            Per-frame results in query order, the batch alignment, timings and the config in force.
        """
        cfg = self.config
        timer = _Timer()
        t_start = time.perf_counter()
        frames = batch.frames
        n = len(frames)
        self._refs = list(references)
        diag: dict[str, Any] = {}
        if n == 1 and cfg.single_image.enabled:  # nothing to triangulate with: structure from the references
            result = self.single_image.localize_batch(batch, references, self.candidates, self._map)
            result.config, result.config_hash = cfg.to_dict(), cfg.config_hash()
            return result
        device_from_cams = [f.device_from_cam for f in frames]
        cameras = [f.camera for f in frames]
        # Frames that are processed (features, triangulation, matching); the others are placed through the batch
        # alignment and their VIO poses (they stay in the joint refinement, tied by the VIO factors).
        processed = processed_frames(n, cfg.features.max_frames)
        self._processed = set(processed)
        diag["processed_frames"] = processed
        with timer("features"):
            feats_p = self._extract_all([frames[i].image for i in processed])
        qfeats: list[Features] = [_no_features(frames[i].image, self.feature_key) for i in range(n)]
        for i, f in zip(processed, feats_p, strict=True):
            qfeats[i] = f
        with timer("reference_features"):
            # Read on first use (thread-safe): every reference's once per reference set when the retrieval index
            # is built, afterwards only the candidates' (matching) and a re-ranked shortlist's.
            rfeats = self.candidates.lazy_features(references, self.reference_features)

        with timer("retrieval"):
            cands_p, cache_p, diag_p = self.candidates.select(feats_p, references, rfeats, batch.prior)
        cands: list[list[int]] = [[] for _ in range(n)]
        cand_diag: list[dict] = [{"reason": "not processed"} for _ in range(n)]
        match_cache = {(processed[k], r): m for (k, r), m in cache_p.items()}
        for k, i in enumerate(processed):
            cands[i], cand_diag[i] = cands_p[k], diag_p[k]
        diag["candidates"] = [[references[r].ref_id for r in c] for c in cands]
        diag["candidate_selection"] = [d.get("reason") for d in cand_diag]

        with timer("neighbours"):
            nb_p = select_neighbours([device_from_cams[i] for i in processed], cfg.neighbours)
            neighbours: list[list[int]] = [[] for _ in range(n)]
            for k, i in enumerate(processed):
                neighbours[i] = [processed[j] for j in nb_p[k]]
        pair_matches: dict[tuple[int, int], Matches] = {}
        with timer("neighbour_matching"):
            keys = sorted({(min(i, j), max(i, j)) for i, nbs in enumerate(neighbours) for j in nbs})
            matched = self._map(lambda k: self._match_neighbours(k[0], k[1], qfeats, cameras, device_from_cams), keys)
            pair_matches = dict(zip(keys, matched, strict=True))
        tris: list[TriangulatedPoints] = []
        self._refined_pairs = set()
        with timer("triangulation"):
            kps = [f.keypoints.astype(np.float64) for f in qfeats]
            if cfg.pair_rotation.enabled:
                pair_tris = self._triangulate_refined_pairs(
                    pair_matches, kps, cameras, device_from_cams, diag, batch.vio_sigma
                )
            else:
                pair_tris = triangulate_pairs(
                    {k: m.indices for k, m in pair_matches.items()}, kps, cameras, device_from_cams,
                    cfg.triangulation,
                )
            for i, nbs in enumerate(neighbours):
                tris.append(frame_points_from_pairs(i, len(kps[i]), nbs, pair_tris))
        diag["triangulated"] = [len(t) for t in tris]

        ref_cfw = [r.cam_from_world for r in references]
        ref_cams = [r.camera for r in references]
        ref_matches: dict[tuple[int, int], Matches] = {}

        def match_and_estimate(cands: list[list[int]], diag_out: dict[str, Any]) -> BatchResult:
            """Reference matching (reusing ``match_cache`` / earlier passes) -> correspondences -> estimate."""
            corrs: list[Correspondences] = []
            with timer("matching"):
                todo = [(i, r) for i in range(n) if len(tris[i]) >= cfg.triangulation.min_points for r in cands[i]]
                for k in todo:
                    if k not in ref_matches and match_cache.get(k) is not None:
                        ref_matches[k] = match_cache[k]
                todo_new = [k for k in todo if k not in ref_matches]
                fresh = self._map(lambda k: self.backend.match(qfeats[k[0]], rfeats[k[1]]), todo_new)
                ref_matches.update(zip(todo_new, fresh, strict=True))
                for i in range(n):
                    if len(tris[i]) < cfg.triangulation.min_points:
                        corrs.append(Correspondences.concat([]))
                        continue
                    ref_m = [(r, ref_matches[(i, r)].indices, rfeats[r].keypoints) for r in cands[i]]
                    corrs.append(build_correspondences(i, tris[i].kp_idx, tris[i].points_device, ref_m))
            diag_out["correspondences"] = [len(c) for c in corrs]
            return self._estimate_and_refine(batch, corrs, tris, neighbours, ref_cfw, ref_cams, timer, diag_out, kps)

        result = match_and_estimate(cands, diag)
        retry_k = cfg.retry.k
        weak = _weak(result, processed) or more_references_help(diag)
        if retry_k > cfg.candidates.k and len(references) > cfg.candidates.k and weak:
            # Adaptive candidates: a batch that is refused or leaves processed frames unclaimed with the first
            # K tries the next-ranked references too (the first K's matches are reused); so does one whose
            # stated accuracy is mostly its references' errors, which more references average down.
            with timer("retrieval"):
                cands_p2, cache_p2, _ = self.candidates.select(feats_p, references, rfeats, batch.prior, k=retry_k)
            cands2: list[list[int]] = [[] for _ in range(n)]
            for k, i in enumerate(processed):
                cands2[i] = cands_p2[k]
            match_cache.update({(processed[k], r): m for (k, r), m in cache_p2.items()})
            if cands2 != cands:
                diag2: dict[str, Any] = {}
                result2 = match_and_estimate(cands2, diag2)
                better = _claim_score(result2) > _claim_score(result)
                diag["retry"] = {"k": retry_k, "first": {"status": result.status, "claimed": result.num_claimed},
                                 "kept": "retry" if better else "first"}
                if better:
                    result = result2
                    result.diagnostics.update(diag2)
                    diag.update({k: v for k, v in diag2.items() if k != "retry"})
                    diag["candidates"] = [[references[r].ref_id for r in c] for c in cands2]
        result.timings = {k: round(v, 6) for k, v in timer.t.items()}
        result.timings["total"] = round(time.perf_counter() - t_start, 6)
        result.config = cfg.to_dict()
        result.config_hash = cfg.config_hash()
        result.diagnostics.update(diag)
        result.query_id = batch.query_id
        for fr in result.frames:
            fr.reference_ids = sorted(set(fr.reference_ids))
        log.info(
            "batch localized",
            extra={
                "query_id": batch.query_id,
                "status": result.status,
                "claimed": result.num_claimed,
                "frames": n,
                "total_s": result.timings["total"],
            },
        )
        return result

    def _triangulate_refined_pairs(
        self,
        pair_matches: dict[tuple[int, int], Matches],
        kps: list[np.ndarray],
        cameras: list,
        device_from_cams: list[Rigid3],
        diag: dict[str, Any],
        vio_sigma: dict[str, float] | None,
    ) -> dict:
        """:func:`triangulate_pairs` with each pair's relative rotation refined from its matches (frame ``a``
        keeps its VIO pose, frame ``b`` is placed at the refined rotation and the VIO baseline; the VIO rotation
        noise over the pair's steps is the prior)."""
        pc = self.config.pair_rotation
        rot_deg = (vio_sigma or {}).get("rot_deg", self.config.refinement.vio_rot_deg)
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
        diag["pair_rotation_deg"] = corrections
        self._refined_pairs = {tuple(int(x) for x in k.split("-")) for k, v in corrections.items() if v is not None}
        return out

    # -- estimation ---------------------------------------------------------------------------------------------
    def _estimate_and_refine(
        self,
        batch: QueryBatch,
        corrs: list[Correspondences],
        tris: list[TriangulatedPoints],
        neighbours: list[list[int]],
        ref_cfw: list[Rigid3],
        ref_cams: list,
        timer: _Timer,
        diag: dict[str, Any],
        kps: list[np.ndarray],
    ) -> BatchResult:
        cfg = self.config
        n = len(batch.frames)
        dfc = [f.device_from_cam for f in batch.frames]
        own: dict[int, AlignmentEstimate] = {}
        own_support: dict[int, int] = {}  # joint: frames with >= pnp.min_inliers consensus inliers
        batch_est: AlignmentEstimate | None = None
        with timer("pnp"):
            if cfg.refinement.method in ("rigid", "joint"):
                allc = Correspondences.concat(corrs)
                batch_est = estimate_alignment(allc, ref_cfw, ref_cams, cfg.pnp, cfg.gates.min_batch_inliers)
                if batch_est is not None:
                    for i in range(n):
                        sel = (batch_est.correspondences.frame_idx == i) & batch_est.inlier_mask
                        if sel.sum() < cfg.pnp.min_inliers:
                            continue
                        if cfg.refinement.method == "joint":
                            # The bundle adjustment below re-estimates every frame; a frame's own support is its
                            # share of the consensus (a per-frame re-fit here would only be thrown away).
                            own_support[i] = int(sel.sum())
                            continue
                        sub = batch_est.correspondences.subset(sel)
                        est = refine_alignment(batch_est.world_from_device, sub, ref_cfw, ref_cams, cfg.pnp)
                        if est is not None and est.num_inliers >= cfg.pnp.min_inliers:
                            own[i] = est
            else:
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
        diag["own_inliers"] = {str(k): v.num_inliers for k, v in own.items()} or {
            str(k): v for k, v in own_support.items()
        }

        ref_cov, ref_amp = reference_covariance(cfg.uncertainty, batch_est, ref_cfw, ref_cams, self._refs)
        ok, reason, gate_info = gate_alignment(
            cfg.gates, cfg.uncertainty, batch_est, len(own) or len(own_support), n, dfc[n // 2], ref_cov,
            ref_amplified=ref_amp,
        )
        if (not ok and ref_amp is not None and batch_est is not None and "relative to the references" in reason
                and cfg.uncertainty.capture_correlation is None):
            # Refused on what the pooled geometry would amplify of its references' mutual disagreement, taken a
            # priori as independent within their capture: measure how much of it there is (batch.fusion).
            regated = regate_with_measured_correlation(cfg, batch_est, ref_cfw, ref_cams, self._refs, dfc[n // 2],
                                                       len(own) or len(own_support), n, ref_cov, diag)
            if regated is not None:
                ok, reason, gate_info, ref_amp = regated
        diag["gates"] = gate_info
        if ok and batch_est is not None:
            # Geometric causes of a confident wrong pose the gate's covariance does not carry (gates/degeneracy.py).
            # Their wrong-pose tests are on the estimate's own share, as the claim gate's (references exact:
            # ``ref_cov`` None), since a claim promises a pose determined by the data relative to the references.
            g, dg = cfg.gates, cfg.degeneracy
            why, diag["degeneracy"] = check_alignment(
                dg,
                DegeneracyLimits(g.wrong_position_m, g.wrong_rotation_deg, g.max_wrong_probability,
                                 dg.competing_support, dg.min_spread, dg.max_edge_share,
                                 dg.min_reference_parallax_deg),
                cfg.uncertainty, batch_est, None, tris, kps, [f.camera for f in batch.frames], dfc, ref_cfw,
                ref_cams, cfg.pnp, g.min_batch_inliers,
                (batch.vio_sigma or {}).get("rot_deg", cfg.refinement.vio_rot_deg),
                (batch.vio_sigma or {}).get("trans_frac", cfg.refinement.vio_trans_frac),
                self._refined_pairs,
                self.backend.keypoint_noise_px(cfg.pair_rotation.pixel_sigma_px,
                                               [(int(f.camera.width), int(f.camera.height)) for f in batch.frames]),
                [f.image if i in self._processed else None for i, f in enumerate(batch.frames)],
                structure_refined=cfg.refinement.method == "joint",
            )
            if why is not None:
                ok, reason = False, why
        if not ok or batch_est is None:
            return batch_failure(cfg, bool(self._refs), self._processed, batch, corrs, tris, neighbours, reason)

        joint_support: dict[int, tuple[int, list[int]]] | None = None
        with timer("refinement"):
            if cfg.refinement.method == "joint":
                joint = joint_refine(cfg, self.backend, batch, batch_est, tris, kps, ref_cfw, ref_cams, diag)
            else:
                joint = None
            if joint is not None:
                poses, covs, joint_support = joint
            else:
                estimates = {k: FrameEstimate(v.world_from_device, v.covariance, v.num_inliers) for k, v in own.items()}
                init = batch_est.world_from_device if cfg.refinement.method in ("rigid", "joint") else None
                poses, covs = refine_batch(dfc, estimates, cfg.refinement, init, batch.vio_sigma)
                diag["pose_graph"] = {"method": cfg.refinement.method, "unary_frames": sorted(estimates)}
        mid = n // 2
        fusion: FusedAlignment | None = None
        if cfg.uncertainty.fuse_references and cfg.refinement.method in ("rigid", "joint") and ref_cov is not None:
            ratio = reference_share_ratio(covs[mid], cam_covariance_from_device(ref_cov, dfc[mid]), cfg.uncertainty)
            diag["reference_share_ratio"] = None if ratio is None else round(ratio, 3)
            if ratio is not None and ratio >= MIN_SHARE_RATIO:
                # Every reference the batch sees, not only the pooled consensus's one (batch/fusion.py), where
                # the references' own errors are most of the answer's uncertainty.
                with timer("fusion"):
                    fusion, diag["fusion"] = fuse_references(cfg, batch_est, ref_cfw, ref_cams, self._refs, dfc[mid],
                                                             covs[mid])
        if fusion is not None:
            poses, covs = apply_fusion(fusion, poses, covs, dfc)
            ref_cov, ref_amp = fusion.reference_covariance, fusion.reference_amplified
            gate_est = dataclasses.replace(batch_est, covariance=fusion.estimate_covariance)
        else:
            gate_est = batch_est
        frames: list[FrameResult] = []
        refs_used: dict[str, int] = {}
        world_from_device = poses[mid] @ dfc[mid].inverse()
        for i, fr in enumerate(batch.frames):
            T_wc = poses[i]
            cov = covs[i]
            if cov is None and gate_est is not None and gate_est.covariance is not None:
                cov = cam_covariance_from_device(gate_est.covariance, dfc[i])
            # The references' own pose errors, through the batch alignment (shared by every frame of the batch).
            cov_ref = None if cov is None or ref_cov is None else cam_covariance_from_device(ref_cov, dfc[i])
            cov_amp = None if cov is None or ref_amp is None else cam_covariance_from_device(ref_amp, dfc[i])
            decision = claim_gate(cov, cfg.uncertainty, cfg.gates, cov_ref, "frame", shares=False,
                                  ref_amplified=cov_amp)
            acc_m, acc_deg = decision.position_m68, decision.rotation_deg68
            status, reason_i, n_in, ref_ids = FrameStatus.PROPAGATED, "", 0, []
            if joint_support is not None:
                n_sup, sup_refs = joint_support.get(i, (0, []))
                if n_sup >= cfg.pnp.min_inliers:
                    status, n_in = FrameStatus.LOCALIZED, n_sup
                    ref_ids = [self._ref_id(r) for r in sup_refs]
                    for r in sup_refs:
                        refs_used[self._ref_id(r)] = refs_used.get(self._ref_id(r), 0) + 1
                else:
                    reason_i = (
                        f"{n_sup} own inliers after joint refinement (< {cfg.pnp.min_inliers}); "
                        + why_no_own(cfg, bool(self._refs), self._processed, i, corrs, tris, neighbours)
                        + "; placed via the batch alignment and VIO"
                    )
            elif i in own:
                e = own[i]
                dt, dr = pose_errors((e.world_from_device @ dfc[i]).inverse(), T_wc.inverse())
                if dt <= cfg.refinement.max_frame_disagreement_m and dr <= cfg.refinement.max_frame_disagreement_deg:
                    status, n_in = FrameStatus.LOCALIZED, e.num_inliers
                    inl = e.correspondences.subset(e.inlier_mask)
                    ids, counts = np.unique(inl.ref_idx, return_counts=True)
                    ref_ids = [self._ref_id(int(r)) for r in ids]
                    for r, c in zip(ids, counts, strict=True):
                        refs_used[self._ref_id(int(r))] = refs_used.get(self._ref_id(int(r)), 0) + int(c)
                else:
                    reason_i = f"own PnP disagrees with the batch by {dt:.2f} m / {dr:.1f} deg; placed via VIO"
            else:
                why = why_no_own(cfg, bool(self._refs), self._processed, i, corrs, tris, neighbours)
                reason_i = why + "; placed via the batch alignment and VIO"
            if acc_m is not None and not decision.claimed:
                frames.append(
                    FrameResult(
                        image_id=fr.image_id,
                        status=FrameStatus.TOO_UNCERTAIN,
                        reason=f"{decision.reason}; {reason_i}",
                        accuracy_m=acc_m,
                        accuracy_deg=acc_deg,
                    )
                )
                continue
            frames.append(
                FrameResult(
                    image_id=fr.image_id,
                    status=status,
                    reason=reason_i,
                    cam_from_world=T_wc.inverse(),
                    num_inliers=n_in,
                    covariance=cov,
                    accuracy_m=acc_m,
                    accuracy_deg=acc_deg,
                    reference_ids=ref_ids,
                    reference_covariance=cov_ref,
                )
            )
        from .registration import constraints_of_alignment  # lazy: gtsam only once a batch is localized

        if not refs_used:
            inl = batch_est.correspondences.subset(batch_est.inlier_mask)
            ids, counts = np.unique(inl.ref_idx, return_counts=True)
            refs_used = {self._ref_id(int(r)): int(c) for r, c in zip(ids, counts, strict=True)}
        return BatchResult(
            frames=frames,
            world_from_device=world_from_device,
            status="localized",
            reason=f"{sum(f.status == FrameStatus.LOCALIZED for f in frames)} of {n} frames with own PnP support",
            references_used=refs_used,
            reference_constraints=constraints_of_alignment(batch_est, batch, self._refs, cfg.refinement.vio_rot_deg,
                                                           cfg.refinement.vio_trans_frac),
        )

    def _ref_id(self, r: int) -> str:
        return self._refs[r].ref_id
