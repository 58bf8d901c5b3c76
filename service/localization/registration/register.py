"""The public entry points: a full registration of an area's references, an incremental one, the refined views.

Both registrations pair, match and solve (``pairs``, ``solve``) and then state each refined pose's covariance
(``variance``): the solve's marginal (gtsam right perturbation of ``world_from_cam``) in the world
parametrization [rotation vector world axes (rad), camera centre world (m)], scaled by the capture's variance
components where they exceed 1, plus the capture-common share of the stated covariance.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from typing import Any

import numpy as np

from ...geometry import Rigid3
from ..features.base import FeatureBackend, Features
from ..features.registry import get_backend
from ..types import ReferenceView
from .model import (
    REGISTRATION_VERSION,
    BatchConstraint,
    FeaturesFn,
    PairGeometry,
    PriorModel,
    RegisteredReference,
    RegistrationConfig,
    RegistrationResult,
    _world_from_body_cov,
)
from .pairs import _match_pair, _pair_geometry, select_pairs
from .solve import _solve
from .variance import _variance_components, common_share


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


def _pair_geometries(
    views: Sequence[ReferenceView], feats: Sequence[Features], pair_idx: Sequence[tuple[int, int]],
    backend: FeatureBackend, sig_pos: np.ndarray, sig_rot: np.ndarray, conf: RegistrationConfig,
) -> list[PairGeometry]:
    """Every candidate pair matched and given its gated essential matrix (``conf.threads`` at once); ``sig_pos``
    / ``sig_rot``: (N, 3) stated sigmas (m; rad, world axes)."""

    def one(ij: tuple[int, int]) -> PairGeometry:
        i, j = ij
        return _pair_geometry(i, j, views, feats, _match_pair(i, j, views, feats, backend, sig_pos, sig_rot, conf),
                              sig_pos, sig_rot, conf)

    if conf.threads > 1 and len(pair_idx) > 1:
        with ThreadPoolExecutor(max_workers=conf.threads, thread_name_prefix="marloc-reg") as pool:
            return list(pool.map(one, pair_idx))
    return [one(ij) for ij in pair_idx]


def _constraints_among(
    ids: Sequence[str], batch_constraints: Sequence[BatchConstraint] | None, conf: RegistrationConfig,
) -> list[tuple[int, int, BatchConstraint]]:
    """The batch constraints between two of ``ids``, as (index a, index b, constraint), each with
    ``conf.constraint_rotation_sigma_deg`` added to its relative rotation's variance."""
    index = {r: k for k, r in enumerate(ids)}
    grow = np.diag([math.radians(conf.constraint_rotation_sigma_deg) ** 2] * 3 + [0.0] * 3)
    return [(index[c.ref_a], index[c.ref_b], dataclasses.replace(c, covariance=np.asarray(c.covariance) + grow))
            for c in (batch_constraints or ()) if c.ref_a in index and c.ref_b in index and c.ref_a != c.ref_b]


def _linked(pairs: Sequence[PairGeometry], cons: Sequence[tuple[int, int, BatchConstraint]]) -> set[int]:
    """The views that take part in an accepted pair or a batch constraint."""
    linked = {p.i for p in pairs if p.status == "accepted"} | {p.j for p in pairs if p.status == "accepted"}
    linked |= {i for i, _, _ in cons} | {j for _, j, _ in cons}
    return linked


def _capture_of(view: ReferenceView) -> str:
    return view.capture_id or f"reference:{view.ref_id}"


def _components_by_capture(
    views: Sequence[ReferenceView], linked: set[int], stated: Sequence[Rigid3], refined: Sequence[Rigid3],
    prior_cov: Sequence[np.ndarray], post_world: Sequence[np.ndarray],
    fixed_components: dict[str, dict[str, float]] | None,
) -> dict[str, dict[str, float]]:
    """capture -> its variance components (:func:`_variance_components` over its linked references), or the
    ``fixed_components`` given for it; ``stated`` / ``refined``: ``cam_from_world``; covariances (6, 6) world."""
    captures: dict[str, list[int]] = {}
    for k, v in enumerate(views):
        captures.setdefault(_capture_of(v), []).append(k)
    components: dict[str, dict[str, float]] = {}
    for cap, members in captures.items():
        mem = [k for k in members if k in linked]
        if fixed_components and cap in fixed_components:
            components[cap] = dict(fixed_components[cap])
        elif mem:
            components[cap] = _variance_components(mem, stated, refined, prior_cov, post_world)
    return components


def _reference_covariance(
    comp: dict[str, float], post_world: np.ndarray, stated_cov: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(6, 6) covariance and its capture-common part (world parametrization) of one refined reference from its
    solve marginal ``post_world``, its stated covariance and its capture's variance components ``comp``."""
    lam = np.array([comp["orientation"]] * 3 + [comp["position"]] * 3)
    # The common share ρ is the stated variance the scatter does not show, 1 - λ. λ is itself an estimate
    # (standard error sqrt(2 / dof)), and a common error the scatter cannot show at all (one offset of every
    # prior) is bounded by nothing else: the share is the posterior mean of ρ in [0, 1] given λ (flat prior),
    # so a capture whose independence the data cannot verify (few references, λ near 1 with a large
    # standard error) is not averaged down as if independent, and one with λ ≈ 0 keeps its whole variance.
    rho = np.array([common_share(comp["orientation"], comp.get("dof_orientation", 0.0))] * 3
                   + [common_share(comp["position"], comp.get("dof_position", 0.0))] * 3)
    common = np.diag(rho * np.diag(stated_cov))
    cov = post_world * np.maximum(lam, 1.0)[:, None] ** 0.5 * np.maximum(lam, 1.0)[None, :] ** 0.5 + common
    return cov, common


def _provenance(
    k: int, ids: Sequence[str], pairs: Sequence[PairGeometry], cons: Sequence[tuple[int, int, BatchConstraint]],
    comp: dict[str, float], stated_k: Rigid3, n_obs: int, n_points: int, conf: RegistrationConfig, now: str,
) -> dict[str, Any]:
    """What moved reference ``k``: its accepted pairs, observations, points, batch constraints, variance
    components, the stated ``cam_from_world`` (qt7), version, time and config hash."""
    my_pairs = [p.summary(ids) for p in pairs if p.status == "accepted" and k in (p.i, p.j)]
    return {
        "version": REGISTRATION_VERSION,
        "time": now,
        "config_hash": conf.config_hash(),
        "pairs": [{"with": q["b"] if q["a"] == ids[k] else q["a"], "inliers": q["inliers"]} for q in my_pairs],
        "observations": int(n_obs),
        "points": int(n_points),
        "batch_constraints": [c.source for i, j, c in cons if k in (i, j)],
        "variance_components": {kk: round(float(vv), 4) for kk, vv in comp.items()},
        "stated_qt7_cam_from_world": [round(float(x), 9) for x in stated_k.to_qt7()],
    }


def _register(
    views: Sequence[ReferenceView], feats: Sequence[Features], pair_idx: Sequence[tuple[int, int]],
    backend: FeatureBackend, prior_cov: Sequence[np.ndarray],
    stated_cov: Sequence[np.ndarray], conf: RegistrationConfig, prior_model: PriorModel,
    batch_constraints: Sequence[BatchConstraint] | None, report: set[int] | None,
    fixed_components: dict[str, dict[str, float]] | None, timings: dict[str, float],
) -> RegistrationResult:
    """Pairs, solve and covariances of ``views`` (stated ``cam_from_world``) with (6, 6) world-parametrization
    priors ``prior_cov`` and ``stated_cov`` (the capture-common share's); ``report``: the views to list (None:
    all); ``fixed_components``: capture -> variance components to use instead of estimating them."""
    ids = [v.ref_id for v in views]
    sig = [prior_model.sigmas(v) for v in views]
    sig_pos = np.array([s[0] for s in sig]).reshape(-1, 3)
    sig_rot = np.array([s[1] for s in sig]).reshape(-1, 3)
    t0 = time.perf_counter()
    pairs = _pair_geometries(views, feats, pair_idx, backend, sig_pos, sig_rot, conf)
    timings["pairs"] = timings.get("pairs", 0.0) + time.perf_counter() - t0
    cons = _constraints_among(ids, batch_constraints, conf)
    if not _linked(pairs, cons):
        return RegistrationResult({}, sorted(ids if report is None else [ids[k] for k in report]),
                                  [p.summary(ids) for p in pairs], {}, timings)
    poses, covs, n_points, obs_per_view = _solve(views, feats, pairs, prior_cov, cons, conf, timings)
    linked = _linked(pairs, cons)
    stated = [v.cam_from_world for v in views]
    refined = [T.inverse() for T in poses]
    post_world = [
        _world_from_body_cov(c, poses[k].R) if c is not None else np.asarray(prior_cov[k])
        for k, c in enumerate(covs)
    ]
    components = _components_by_capture(views, linked, stated, refined, prior_cov, post_world, fixed_components)
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    out: dict[str, RegisteredReference] = {}
    unreg: list[str] = []
    want = range(len(views)) if report is None else sorted(report)
    for k in want:
        if k not in linked or covs[k] is None:
            unreg.append(ids[k])
            continue
        comp = components.get(_capture_of(views[k]), {"position": 1.0, "orientation": 1.0})
        cov, common = _reference_covariance(comp, post_world[k], stated_cov[k])
        out[ids[k]] = RegisteredReference(
            ids[k], refined[k], cov, common,
            _provenance(k, ids, pairs, cons, comp, stated[k], obs_per_view[k], n_points, conf, now),
        )
    return RegistrationResult(out, unreg, [p.summary(ids) for p in pairs], components, timings)



def _defaults(
    conf: RegistrationConfig | None, prior_model: PriorModel | None, backend: FeatureBackend | None,
    features: FeaturesFn | None,
) -> tuple[RegistrationConfig, PriorModel, FeatureBackend, FeaturesFn]:
    """The entry points' defaults: the config's and prior model's, SIFT, and the views' own features
    (:func:`_features_fn`)."""
    conf = conf or RegistrationConfig()
    prior_model = prior_model or PriorModel()
    if backend is None:
        backend = get_backend("sift")
    return conf, prior_model, backend, features or _features_fn(backend)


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
    conf, prior_model, backend, get = _defaults(conf, prior_model, backend, features)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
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
    conf, prior_model, backend, get = _defaults(conf, prior_model, backend, features)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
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
