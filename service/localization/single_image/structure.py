"""Structure for single-image localization: 3D points from the KNOWN reference poses (no map).

Two sources, both triangulated with the intra-batch DLT and its gates (reprojection, depth, angle):

- reference-reference: a candidate's keypoints matched to its nearest overlapping references (guided by the
  exact epipolar band of the two posed views), widest valid angle per keypoint; computed on demand and kept in
  memory per reference (:class:`StructureCache`);
- tracks through the query (:func:`bridged_tracks`): a query keypoint matched in two candidates A and B links
  A's keypoint to B's; the pair is triangulated from A's and B's poses. A query between two references often
  matches both better than they match each other.

Frames: the references' world frame (``world_from_cam`` of each reference, metres, OpenCV camera axes).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from threading import Lock
from typing import TYPE_CHECKING, Any

import numpy as np

from ...geometry import Rigid3
from ..batch.structure import Observations
from ..camera import Camera, project
from ..epipolar import epipolar_band
from ..features.base import FeatureBackend, Features
from ..triangulation import TriangulatedPoints, frame_points_from_pairs, triangulate_pairs
from ..types import ReferenceView

if TYPE_CHECKING:
    from .localizer import SingleImageConfig

#: Columns of a track row (the 2D-3D correspondences of the PnP, one row per query keypoint and point):
#: query keypoint index, world point (3), triangulation angle (deg), reference A's index (into the references),
#: A's pixel (2), reference B's index, B's pixel (2).
TRACK_COLUMNS = 11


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



def structure_key(backend_key: str, ref: ReferenceView, neighbours: Sequence[ReferenceView]) -> str:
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


def one_per_query_keypoint(tracks: np.ndarray) -> np.ndarray:
    """One 2D-3D correspondence per query keypoint (column 0): the widest-angle (column 4) point wins."""
    order = np.lexsort((-tracks[:, 4], tracks[:, 0]))
    first = np.ones(len(order), bool)
    first[1:] = tracks[order[1:], 0] != tracks[order[:-1], 0]
    return tracks[order[first]]



def bridged_tracks(
    query_feats: Features,
    cands: Sequence[int],
    rfeats: Sequence[Features],
    matches: Sequence[Any],
    references: Sequence[ReferenceView],
    cfg: SingleImageConfig,
) -> list[np.ndarray]:
    """Two-reference tracks through the query: a query keypoint matched in candidates A and B makes the
    A-B correspondence, triangulated from A's and B's known poses (same DLT and gates).

    Args:
        query_feats: the query's features.
        cands: the candidates (indices into ``references``).
        rfeats: their features, in ``cands`` order.
        matches: query-candidate matches (query keypoint, candidate keypoint), in ``cands`` order.
        references: the posed references.
        cfg: ``min_baseline_m`` (pairs closer than this are skipped) and the triangulation gates.

    Returns:
        per candidate pair, (P, :data:`TRACK_COLUMNS`) rows: query keypoint, world point (3), angle, A's index
        (into ``references``), its pixel (2), B's index, its pixel (2).
    """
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


def more_reference_views(
    points_world: np.ndarray,
    point_query_kp: np.ndarray,
    observed: Observations,
    cands: Sequence[int],
    rfeats: Sequence[Features],
    matches: Sequence[Any],
    references: Sequence[ReferenceView],
    max_px: float,
) -> Observations:
    """Further reference observations of the query's points: where a point's query keypoint was also matched in
    another candidate and the point projects there within ``max_px`` of that keypoint (the reference's known
    pose), that keypoint observes the point too.

    A reference-reference point is a two-view point (its depth from one baseline); each further view that
    agrees adds a baseline, so its depth, and the query pose carried by it, rests on more than one match.

    Args:
        points_world: (P, 3) the points (world frame, metres).
        point_query_kp: (P,) each point's query keypoint index.
        observed: the reference observations the points already have (a view observes a point once).
        cands: the candidates (indices into ``references``).
        rfeats: their features, in ``cands`` order.
        matches: query-candidate matches (query keypoint, candidate keypoint), in ``cands`` order.
        references: the posed references.
        max_px: reprojection gate in the reference (pixels).

    Returns:
        the new observations (point, reference index, pixel), none of a (point, reference) already observed.
    """
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    qk = np.asarray(point_query_kp, np.int64)
    n_q = int(qk.max(initial=-1)) + 1
    seen = set(zip(observed.point.tolist(), observed.view.tolist(), strict=True))
    pts, views, uvs = [], [], []
    for c, f, m in zip(cands, rfeats, matches, strict=True):
        if len(m) == 0 or len(X) == 0:
            continue
        q_to_r = -np.ones(max(n_q, int(m.indices[:, 0].max()) + 1), np.int64)
        q_to_r[m.indices[:, 0]] = m.indices[:, 1]
        kp = q_to_r[qk]
        cand = np.flatnonzero(kp >= 0)
        cand = np.array([p for p in cand if (int(p), c) not in seen], np.int64)
        if len(cand) == 0:
            continue
        T = references[c].cam_from_world
        uv, front = project(references[c].camera, T.transform(X[cand]))
        obs_uv = f.keypoints[kp[cand]].astype(np.float64)
        ok = front & (np.linalg.norm(uv - obs_uv, axis=1) <= max_px)
        pts.append(cand[ok])
        views.append(np.full(int(ok.sum()), c, np.int64))
        uvs.append(obs_uv[ok])
    if not pts:
        return Observations(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    return Observations(np.concatenate(pts), np.concatenate(views), np.concatenate(uvs).reshape(-1, 2))


def structure_rows(
    query_kp: np.ndarray,
    rows: np.ndarray,
    c: int,
    st: ReferenceStructure,
    kp_c: np.ndarray,
    ref_pos: dict[str, int],
) -> np.ndarray:
    """Track rows (:data:`TRACK_COLUMNS`) of query keypoints matched to points of candidate ``c``'s structure.

    Args:
        query_kp: (M,) query keypoint indices.
        rows: (M,) their points (indices into ``st``).
        c: the candidate's index into the references.
        st: its structure.
        kp_c: (N, 2) its keypoints (pixels).
        ref_pos: reference id -> index into the references (a point's other view; -1 when it is gone).
    """
    nb_global = np.array([ref_pos.get(st.neighbours[j], -1) for j in st.neighbour[rows]], np.float64)
    return np.column_stack([
        query_kp, st.points_world[rows], st.angle_deg[rows], np.full(len(rows), c), kp_c[st.kp_idx[rows]],
        nb_global, st.neighbour_uv[rows],
    ]).reshape(len(rows), TRACK_COLUMNS)


def guided_tracks(
    backend: FeatureBackend,
    cam: Camera,
    query_feats: Features,
    cam_from_world: Rigid3,
    cands: Sequence[int],
    structs: Sequence[ReferenceStructure],
    rfeats: Sequence[Features],
    ref_pos: dict[str, int],
    radius_px: float,
) -> np.ndarray:
    """Tracks (rows as in :func:`bridged_tracks`) from matching each candidate's structure points to the query
    keypoints within ``radius_px`` of their projection under the query's ``cam_from_world`` (world frame).

    Args:
        backend: matches (``match_guided``: the ratio test among the allowed pairs only).
        cam: the query's intrinsics.
        query_feats: its features.
        cam_from_world: its first pose.
        cands: the candidates (indices into the references).
        structs: their structures, in ``cands`` order.
        rfeats: their features.
        ref_pos: reference id -> index into the references.
        radius_px: search radius around each projection (pixels).

    Returns:
        (P, :data:`TRACK_COLUMNS`) rows.
    """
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
        allowed = d2 <= radius_px**2
        if not allowed.any():
            continue
        m = backend.match_guided(query_feats, f.subset(st.kp_idx[idx]), allowed)
        if len(m) == 0:
            continue
        out.append(structure_rows(m.indices[:, 0], idx[m.indices[:, 1]], c, st, f.keypoints, ref_pos))
    if not out:
        return np.zeros((0, TRACK_COLUMNS))
    tr = np.concatenate(out)
    return tr[tr[:, 8] >= 0]


def structure_tracks(
    cands: Sequence[int],
    structs: Sequence[ReferenceStructure],
    rfeats: Sequence[Features],
    matches: Sequence[Any],
    ref_pos: dict[str, int],
    structure_matches: Sequence[Any] | None = None,
) -> tuple[list[np.ndarray], int]:
    """2D-3D tracks to the candidates' reference-reference structure.

    Args:
        cands: the candidates (indices into the references).
        structs: their structures, in ``cands`` order.
        rfeats: their features.
        matches: query-candidate matches (query keypoint, candidate keypoint): those landing on a triangulated
            keypoint become tracks.
        ref_pos: reference id -> index into the references.
        structure_matches: optional query-structure matches (query keypoint, index into the structure), e.g.
            the query matched against ``rfeats[k].subset(structs[k].kp_idx)``; ``None`` entries are skipped.

    Returns:
        (per source, (P, :data:`TRACK_COLUMNS`) rows; their total count).
    """
    parts: list[np.ndarray] = []
    for k, (c, st, m) in enumerate(zip(cands, structs, matches, strict=True)):
        if len(m) == 0 or len(st) == 0:
            continue
        pos = -np.ones(len(rfeats[k].keypoints), np.int64)
        pos[st.kp_idx] = np.arange(len(st))
        rows = pos[m.indices[:, 1]]
        ok = rows >= 0
        if ok.any():
            parts.append(structure_rows(m.indices[ok, 0], rows[ok], c, st, rfeats[k].keypoints, ref_pos))
    for k, m in enumerate(structure_matches or []):
        if m is None or len(m) == 0:
            continue
        parts.append(structure_rows(m.indices[:, 0], m.indices[:, 1], cands[k], structs[k], rfeats[k].keypoints,
                                    ref_pos))
    return parts, int(sum(len(p) for p in parts))


class StructureCache:
    """Reference structures computed on demand and kept in memory (LRU over ``config.cache_size`` references,
    thread-safe), keyed by the backend, the reference's id and pose and its neighbours' ids and poses (a moved
    reference is a new structure, never a stale one).

    Args:
        config: neighbour selection, epipolar band, triangulation gates, cache size.
        backend: matches the references (guided by the epipolar band of their known poses).
        reference_features: ``ReferenceView -> Features`` of this backend.
    """

    def __init__(
        self,
        config: SingleImageConfig,
        backend: FeatureBackend,
        reference_features: Callable[[ReferenceView], Features],
    ) -> None:
        self.config = config
        self.backend = backend
        self.reference_features = reference_features
        self._cache: OrderedDict[str, ReferenceStructure] = OrderedDict()
        self._lock = Lock()

    def clear(self) -> None:
        """Forget every cached structure (the next query pays the on-demand triangulation again)."""
        with self._lock:
            self._cache.clear()

    def get(self, c: int, references: Sequence[ReferenceView]) -> ReferenceStructure:
        """Reference ``c``'s structure (cached per reference, its neighbours and their poses)."""
        nbs = structure_neighbours(c, references, self.config)
        key = structure_key(self.backend.key, references[c], [references[j] for j in nbs])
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


__all__ = [
    "TRACK_COLUMNS",
    "ReferenceStructure",
    "StructureCache",
    "bridged_tracks",
    "guided_tracks",
    "more_reference_views",
    "one_per_query_keypoint",
    "structure_key",
    "structure_neighbours",
    "structure_rows",
    "structure_tracks",
    "triangulate_reference",
]
