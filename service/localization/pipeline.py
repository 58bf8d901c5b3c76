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

import json
import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from .camera import image_to_normalized
from .config import StageConfig
from .epipolar import NeighbourMatchingConfig, epipolar_band
from .features.base import FeatureBackend, Features, Matches
from .features.registry import get_backend
from .geometry import Rigid3, pose_errors, rotation_angle_deg
from .neighbours import NeighbourConfig, select_neighbours
from .pnp import (
    AlignmentEstimate,
    Correspondences,
    PnPConfig,
    build_correspondences,
    estimate_alignment,
    reference_pose_covariance,
    refine_alignment,
)
from .refinement import FrameEstimate, RefinementConfig, cam_covariance_from_device, refine_batch
from .retrieval_select import CandidateConfig, CandidateStage
from .single_image import SingleImageConfig, SingleImageLocalizer
from .structure import Observations, bundle_adjust_batch, merge_tracks, refine_pair_rotation
from .triangulation import TriangulatedPoints, TriangulationConfig, frame_points_from_pairs, triangulate_pairs
from .types import BatchResult, FrameResult, FrameStatus, QueryBatch, ReferenceView
from .uncertainty import UncertaintyConfig, accuracy_radii

log = logging.getLogger("marloc.pipeline")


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


class GateConfig(StageConfig):
    """When is a batch alignment trusted (honest failures: a wrong pose is worse than none).

    Attributes:
        min_batch_inliers: inliers of the batch alignment.
        min_inlier_ratio: inliers / correspondences of the batch alignment (chance consensus on garbage is low).
        min_supporting_frames: frames contributing at least ``min_frame_support`` inliers (a pooled estimate
            carried by a single frame's points is only accepted if that frame alone passes ``pnp.min_inliers``).
        min_frame_support: see above.
        wrong_position_m: a pose farther than this from the truth counts as wrong (the precision definition).
        wrong_rotation_deg: same for the rotation angle.
        max_wrong_probability: the batch alignment (its uncertainty evaluated at the batch's middle camera) and
            then every frame (its own marginal from the refinement) are claimed only when, under the calibrated
            uncertainty model of :mod:`service.localization.uncertainty` (the one that states the accuracy), the
            probability of an error beyond ``wrong_position_m`` / ``wrong_rotation_deg`` is below this; e.g. a
            frame placed through a long, noisy VIO step far from any support is reported ``too_uncertain``.
        reference_rotation_sigma_deg: what the gates assume of the references' own pose errors (1 sigma per
            axis, each reference independent; the covariances of the estimates treat references as exact). Their
            effect on the batch alignment (:func:`~service.localization.pnp.reference_pose_covariance`, first
            order) is added to the uncertainty both gates evaluate: negligible where the alignment is well
            conditioned, degrees where a small near-planar patch leaves rotation and sideways shift traded
            against each other (bas-relief), which inlier counts and residuals do not reveal.
        reference_position_sigma_m: same for the reference camera centres.
    """

    min_batch_inliers: int = Field(25, ge=4)
    min_inlier_ratio: float = Field(0.15, ge=0, le=1)
    min_supporting_frames: int = Field(2, ge=1)
    min_frame_support: int = Field(8, ge=1)
    wrong_position_m: float = Field(0.5, gt=0)
    wrong_rotation_deg: float = Field(5.0, gt=0)
    max_wrong_probability: float = Field(0.01, gt=0, lt=0.5)
    reference_rotation_sigma_deg: float = Field(0.05, ge=0)
    reference_position_sigma_m: float = Field(0.002, ge=0)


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
            rotation prior.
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
        if retry_k > cfg.candidates.k and len(references) > cfg.candidates.k and _weak(result, processed):
            # Adaptive candidates: a batch that is refused or leaves processed frames unclaimed with the first
            # K tries the next-ranked references too (the first K's matches are reused).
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
        # keypoint noise in original pixels (constant in the detector's pixels)
        px_sigma = pc.pixel_sigma_px / min(
            self.backend.processing_scale((int(c.width), int(c.height))) for c in cameras
        )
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

        ref_cov = self._reference_covariance(batch_est, ref_cfw, ref_cams)
        ok, reason, gate_info = self._gate(batch_est, len(own) or len(own_support), n, dfc[n // 2], ref_cov)
        diag["gates"] = gate_info
        if not ok or batch_est is None:
            return self._failure(batch, corrs, tris, neighbours, reason)

        joint_support: dict[int, tuple[int, list[int]]] | None = None
        with timer("refinement"):
            if cfg.refinement.method == "joint":
                joint = self._joint_refine(batch, batch_est, tris, kps, ref_cfw, ref_cams, diag)
            else:
                joint = None
            if joint is not None:
                poses, covs, joint_support = joint
            else:
                estimates = {k: FrameEstimate(v.world_from_device, v.covariance, v.num_inliers) for k, v in own.items()}
                init = batch_est.world_from_device if cfg.refinement.method in ("rigid", "joint") else None
                poses, covs = refine_batch(dfc, estimates, cfg.refinement, init, batch.vio_sigma)
                diag["pose_graph"] = {"method": cfg.refinement.method, "unary_frames": sorted(estimates)}
        frames: list[FrameResult] = []
        refs_used: dict[str, int] = {}
        mid = n // 2
        world_from_device = poses[mid] @ dfc[mid].inverse()
        for i, fr in enumerate(batch.frames):
            T_wc = poses[i]
            cov = covs[i]
            if cov is None and batch_est.covariance is not None:
                cov = cam_covariance_from_device(batch_est.covariance, dfc[i])
            acc_m, acc_deg = accuracy_radii(cov, cfg.uncertainty)
            # The gate also allows for the references' own pose errors (shared by every frame of the batch).
            cov_gate = cov if cov is None or ref_cov is None else cov + cam_covariance_from_device(ref_cov, dfc[i])
            lim_m, lim_deg = accuracy_radii(cov_gate, cfg.uncertainty, 1.0 - cfg.gates.max_wrong_probability)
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
                        + self._why_no_own(i, corrs, tris, neighbours)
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
                reason_i = self._why_no_own(i, corrs, tris, neighbours) + "; placed via the batch alignment and VIO"
            g = cfg.gates
            if lim_m is not None and lim_deg is not None and (
                lim_m > g.wrong_position_m or lim_deg > g.wrong_rotation_deg
            ):
                frames.append(
                    FrameResult(
                        image_id=fr.image_id,
                        status=FrameStatus.TOO_UNCERTAIN,
                        reason=f"P(error > {g.wrong_position_m} m / {g.wrong_rotation_deg} deg) >= "
                        f"{g.max_wrong_probability} (68 % accuracy {acc_m:.2f} m / {acc_deg:.2f} deg); {reason_i}",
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
                )
            )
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
        )

    def _joint_refine(
        self,
        batch: QueryBatch,
        est: AlignmentEstimate,
        tris: list[TriangulatedPoints],
        kps: list[np.ndarray],
        ref_cfw: list[Rigid3],
        ref_cams: list,
        diag: dict[str, Any],
    ) -> tuple[list[Rigid3], list[np.ndarray | None], dict[int, tuple[int, list[int]]]] | None:
        """Bundle adjustment of all query poses + the consensus points against the fixed references.

        Returns per-frame poses, covariances and own support {frame: (inlier ref observations, ref idx list)}.
        """
        cfg = self.config
        dfc = [f.device_from_cam for f in batch.frames]
        n = len(dfc)
        corr = est.correspondences.subset(est.inlier_mask)
        if len(corr) == 0:
            return None
        # One point per (frame, keypoint); its query observations are the keypoint and its neighbour's.
        keys = corr.frame_idx * 1_000_000 + corr.kp_idx
        uniq, point_of_corr = np.unique(keys, return_inverse=True)
        P = len(uniq)
        p_frame = uniq // 1_000_000
        p_kp = uniq % 1_000_000
        X_dev = np.zeros((P, 3))
        X_dev[point_of_corr] = corr.points_device
        q_point, q_view, q_uv = [], [], []
        for f in np.unique(p_frame):
            sel = np.flatnonzero(p_frame == f)
            t = tris[int(f)]
            pos = {int(k): m for m, k in enumerate(t.kp_idx)}
            rows = np.array([pos[int(k)] for k in p_kp[sel]])
            nb = t.neighbour[rows]
            nbkp = t.neighbour_kp_idx[rows]
            q_point += [sel, sel]
            q_view += [np.full(len(sel), f), nb]
            q_uv += [kps[int(f)][p_kp[sel]], np.stack([kps[int(j)][k] for j, k in zip(nb, nbkp, strict=True)])]
        q_obs = Observations(np.concatenate(q_point), np.concatenate(q_view).astype(np.int64), np.concatenate(q_uv))
        r_obs = Observations(point_of_corr.astype(np.int64), corr.ref_idx.astype(np.int64), corr.points2D)
        # Which frame's correspondence each reference observation came from (a frame's own support).
        r_src = Observations(np.arange(len(corr), dtype=np.int64), corr.frame_idx.astype(np.int64), corr.points2D)
        W0 = est.world_from_device
        X_w = W0.transform(X_dev)
        if cfg.refinement.ba_tracks:
            q_obs, r_obs, r_src, X_w = merge_tracks(q_obs, r_obs, r_src, X_w)
            P = len(X_w)
        rc = cfg.refinement
        tf = (batch.vio_sigma or {}).get("trans_frac", rc.vio_trans_frac)
        rd = (batch.vio_sigma or {}).get("rot_deg", rc.vio_rot_deg)
        meas = [dfc[f].inverse() @ dfc[f + 1] for f in range(n - 1)]
        sig = np.array(
            [[np.radians(rd)] * 3 + [max(tf * float(np.linalg.norm(m.t)), rc.min_vio_trans_sigma_m)] * 3 for m in meas]
        ).reshape(-1, 6)
        cams = [f.camera for f in batch.frames]
        # Keypoint noise floor in original pixels: constant in the pixels the detector saw.
        px_floor = cfg.uncertainty.pixel_sigma_floor_px / min(
            self.backend.processing_scale((int(c.width), int(c.height))) for c in cams
        )
        init = [W0 @ D for D in dfc]
        res = None
        for _pass in range(2):
            res = bundle_adjust_batch(
                init, X_w, q_obs, cams, r_obs, ref_cfw, ref_cams, meas, sig, rc.ba_huber_px, rc.ba_iterations,
                pixel_sigma_floor_px=px_floor, sigma_inlier_px=rc.ba_sigma_inlier_px,
                robust_pixel_sigma=cfg.uncertainty.robust_pixel_sigma,
                vio_aware_redundancy=cfg.uncertainty.vio_aware_redundancy,
            )
            thr = cfg.pnp.max_error_px
            q_ok = res.query_residual_px <= thr
            if cfg.refinement.ba_tracks:
                # A track loses its outlying observations; it stays while two query views and one reference
                # view are left.
                n_q = np.bincount(q_obs.point[q_ok], minlength=P)
                r_ok = (res.ref_residual_px <= thr) & (n_q[r_obs.point] >= 2)
            else:
                q_bad = np.zeros(P, bool)
                np.logical_or.at(q_bad, q_obs.point, ~q_ok)
                r_ok = (res.ref_residual_px <= thr) & ~q_bad[r_obs.point]
            if (r_ok.all() and q_ok.all()) or _pass == 1:
                break
            # Second pass on the inliers only (points keep at least one reference observation).
            keep_pts = np.zeros(P, bool)
            keep_pts[r_obs.point[r_ok]] = True
            remap = -np.ones(P, np.int64)
            remap[keep_pts] = np.arange(int(keep_pts.sum()))
            qm = keep_pts[q_obs.point] & q_ok
            q_obs = Observations(remap[q_obs.point[qm]], q_obs.view[qm], q_obs.uv[qm])
            r_src = r_src.subset(r_ok[r_src.point])
            r_src = Observations(np.cumsum(r_ok)[r_src.point] - 1, r_src.view, r_src.uv)
            r_obs = Observations(remap[r_obs.point[r_ok]], r_obs.view[r_ok], r_obs.uv[r_ok])
            X_w = res.points_world[keep_pts]
            init = res.world_from_cams
            P = int(keep_pts.sum())
            if P < cfg.gates.min_batch_inliers:
                return None
        assert res is not None
        thr = cfg.pnp.max_error_px
        r_ok = res.ref_residual_px <= thr
        support: dict[int, tuple[int, list[int]]] = {}
        src_ok = r_ok[r_src.point]
        for f in range(n):
            m = src_ok & (r_src.view == f)
            support[f] = (int(m.sum()), [int(r) for r in r_obs.view[r_src.point[m]]])
        diag["joint"] = {
            "points": int(P),
            "ref_inliers": int(r_ok.sum()),
            "iterations": res.iterations,
            "pixel_sigma_px": round(res.pixel_sigma_px, 3),
            "ref_rms_px": round(float(np.sqrt(np.mean(res.ref_residual_px[r_ok] ** 2))) if r_ok.any() else -1, 3),
        }
        return res.world_from_cams, res.covariances, support

    def _ref_id(self, r: int) -> str:
        return self._refs[r].ref_id

    def _reference_covariance(
        self, est: AlignmentEstimate | None, ref_cfw: list[Rigid3], ref_cams: list
    ) -> np.ndarray | None:
        """(6, 6) covariance of the batch alignment (device frame) due to the references' own pose errors
        (``gates.reference_*_sigma``), from its inliers; None when not computed."""
        g = self.config.gates
        if est is None or (g.reference_rotation_sigma_deg <= 0 and g.reference_position_sigma_m <= 0):
            return None
        return reference_pose_covariance(
            est.world_from_device, est.correspondences.subset(est.inlier_mask), ref_cfw, ref_cams,
            float(np.radians(g.reference_rotation_sigma_deg)), g.reference_position_sigma_m,
        )

    def _gate(
        self, est: AlignmentEstimate | None, n_own: int, n: int, mid_device_from_cam: Rigid3,
        ref_cov: np.ndarray | None = None,
    ) -> tuple[bool, str, dict[str, Any]]:
        """Is the batch alignment trusted? ``n_own``: frames whose own support passes ``pnp.min_inliers``;
        ``mid_device_from_cam``: the batch's middle frame, where the alignment's uncertainty is evaluated;
        ``ref_cov``: the alignment's covariance due to reference pose errors, added for the 99 % limits."""
        g = self.config.gates
        if est is None:
            return False, "no alignment with enough inliers", {}
        inl = est.correspondences.subset(est.inlier_mask)
        frames, counts = np.unique(inl.frame_idx, return_counts=True)
        supporting = int(np.sum(counts >= g.min_frame_support))
        ratio = est.num_inliers / max(len(est.correspondences), 1)
        info: dict[str, Any] = {
            "batch_inliers": est.num_inliers,
            "correspondences": len(est.correspondences),
            "inlier_ratio": round(ratio, 4),
            "supporting_frames": supporting,
            "frames_with_own_pnp": n_own,
            "residual_rms_px": round(est.residual_rms_px, 3),
        }
        if est.covariance is not None:
            info["device_origin_position_sigma_m"] = float(np.sqrt(max(np.trace(est.covariance[3:, 3:]), 0)))
            # At the batch's middle camera, not at the device frame's origin: that origin is arbitrary (VIO
            # frames start anywhere), and a rotation uncertainty moves it by its lever arm.
            cov_c = cam_covariance_from_device(est.covariance, mid_device_from_cam)
            pos68, rot68 = accuracy_radii(cov_c, self.config.uncertainty)
            if ref_cov is not None:
                cov_r = cam_covariance_from_device(ref_cov, mid_device_from_cam)
                info["reference_position_m68"], info["reference_rotation_deg68"] = accuracy_radii(
                    cov_r, self.config.uncertainty
                )
                cov_c = cov_c + cov_r
            lim_m, lim_deg = accuracy_radii(cov_c, self.config.uncertainty, 1.0 - g.max_wrong_probability)
            if pos68 is not None and rot68 is not None and lim_m is not None and lim_deg is not None:
                info["position_m68"], info["rotation_deg68"] = pos68, rot68
                info["position_m_limit"], info["rotation_deg_limit"] = lim_m, lim_deg
        if est.num_inliers < g.min_batch_inliers:
            return False, f"batch alignment has {est.num_inliers} inliers < {g.min_batch_inliers}", info
        if ratio < g.min_inlier_ratio:
            return False, f"inlier ratio {ratio:.2f} < {g.min_inlier_ratio}", info
        if supporting < min(g.min_supporting_frames, n) and not n_own:
            return False, f"{supporting} frames support the alignment, need {g.min_supporting_frames}", info
        if "position_m68" not in info:
            return False, "alignment covariance is degenerate", info
        p = 100 * (1 - g.max_wrong_probability)
        if info["position_m_limit"] > g.wrong_position_m:
            return False, (f"alignment too uncertain: {p:.0f} % position radius {info['position_m_limit']:.2f} m > "
                           f"{g.wrong_position_m} m (68 %: {info['position_m68']:.2f} m)"), info
        if info["rotation_deg_limit"] > g.wrong_rotation_deg:
            return False, (f"alignment too uncertain: {p:.0f} % rotation radius {info['rotation_deg_limit']:.2f} deg "
                           f"> {g.wrong_rotation_deg} deg (68 %: {info['rotation_deg68']:.2f} deg)"), info
        return True, "", info

    def _why_no_own(
        self, i: int, corrs: list[Correspondences], tris: list[TriangulatedPoints], neighbours: list[list[int]]
    ) -> str:
        if not self._refs:
            return FrameStatus.NO_CANDIDATES.value
        if i not in self._processed:
            return f"not processed (features.max_frames={self.config.features.max_frames})"
        if not neighbours[i]:
            return FrameStatus.NO_NEIGHBOUR.value
        if len(tris[i]) < self.config.triangulation.min_points:
            return f"{FrameStatus.TOO_FEW_TRIANGULATED.value} ({len(tris[i])})"
        if len(corrs[i]) < self.config.pnp.min_inliers:
            return f"{FrameStatus.TOO_FEW_MATCHES.value} ({len(corrs[i])} correspondences)"
        return FrameStatus.TOO_FEW_INLIERS.value

    def _failure(
        self,
        batch: QueryBatch,
        corrs: list[Correspondences],
        tris: list[TriangulatedPoints],
        neighbours: list[list[int]],
        reason: str,
    ) -> BatchResult:
        frames = []
        for i, fr in enumerate(batch.frames):
            why = self._why_no_own(i, corrs, tris, neighbours)
            status = FrameStatus(why.split(" ")[0]) if why.split(" ")[0] in FrameStatus._value2member_map_ else None
            if status is None or status == FrameStatus.TOO_FEW_INLIERS:
                status = FrameStatus.BATCH_NOT_LOCALIZED
            frames.append(FrameResult(fr.image_id, status, f"{why}; batch: {reason}"))
        return BatchResult(frames=frames, world_from_device=None, status="not_localized", reason=reason)
