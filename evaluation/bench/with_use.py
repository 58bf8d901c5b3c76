"""The service as used (issue 18 §3): batches that localized add metric constraints to the references'
registration, and what that does to anchor repeatability; and what the anchor error is made of.

``run_with_use`` measures, on one scene × variant, with the default config and noisy ``queries.json``:

- **pass 1** — the references registered from their images and stated priors alone (``registered_views``, as
  ``bench/references.py --register``), every query sequence localized on them: the row that ``--register`` scores,
  and each localized batch's ``reference_constraints`` (metric relative poses of the references it matched,
  measured in its device frame; ``registration.batch_constraints_from_correspondences``);
- **pass 2** — the sequences split into ``folds`` (sequence i in fold i mod folds); for each fold the references
  are registered again from their *stated* poses with the constraints of the *other* folds' batches only, and the
  fold's sequences localized on them. No sequence's own constraints register the references it is scored on
  (``folds`` = the number of sequences is leave-one-sequence-out). Scored over all folds together; anchor pairs
  across folds compare frames localized on two registrations, as a deployment's refresh between two visits does.

``anchor_terms`` splits each anchor pair's move (``reference_variants.anchor_repeatability``) into the part
the references' own errors explain and the localization's own part: for a claimed frame a with world error
``D_a = W_est · W_gt⁻¹`` (W = world_from_cam) and its batch's references i (``BatchResult.references_used``, inlier
counts w_i; reference error ``D_i = W_i,used · W_i,true⁻¹``), the displacement at the pair's point p is
``u_a = D_a p − p``, the references' part ``r_a = Σ w_i (D_i p − p) / Σ w_i`` (a rigid carry of the references'
errors, inlier-weighted: first order), the own part ``u_a − r_a``. Per pair: ``|r_a − r_b|`` (the references'
*relative* error as two batches use it), ``|(u_a − r_a) − (u_b − r_b)|`` (the localizations' own), and the move.
Ground truth (``groundtruth.txt``, ``references.txt``) is read only for scoring, after the batches ran.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.bench.reference_variants import ANCHOR_RADIUS_M, registered_views, score
from service.geometry import Rigid3, rotation_angle_deg
from service.localization.io.scene import load_groundtruth, load_scene, read_pose_file
from service.localization.pipeline import Localizer, load_config
from service.localization.types import BatchResult, ReferenceView


def _median(x: list[float]) -> float | None:
    return float(np.median(x)) if x else None


def anchor_terms(
    sequences: list,
    results: list[BatchResult],
    refs_by_sequence: dict[str, dict[str, Rigid3]],
    scene_dir: Path,
    radius_m: float = ANCHOR_RADIUS_M,
) -> dict[str, Any]:
    """Median (and p90) over anchor pairs of the move, its references' part and its own part (module docstring).

    ``sequences``: with ``query_id``; ``results``: their batches' answers, in order; ``refs_by_sequence``: per
    ``query_id`` the ``world_from_cam`` by reference id that its batch localized on; ``scene_dir``: holds
    ``groundtruth.txt`` and ``references.txt`` (cam_from_world)."""
    gt = load_groundtruth(scene_dir)
    truth = read_pose_file(scene_dir / "references.txt")
    frames = []
    for seq, res in zip(sequences, results, strict=True):
        # D_i = W_i,used · W_i,true⁻¹ of each reference the batch used
        d_ref = {k: W @ truth[k] for k, W in refs_by_sequence[seq.query_id].items()}
        used = {k: (w, d_ref[k]) for k, w in res.references_used.items() if k in d_ref and w > 0}
        if not used:
            continue
        for fr in res.frames:
            if fr.status.is_claim and fr.cam_from_world is not None:
                W_gt = gt[fr.image_id].inverse()
                frames.append((seq.query_id, fr.cam_from_world.inverse() @ gt[fr.image_id], W_gt.t, used))
    move, rel, own = [], [], []
    for i, (qa, Da, ca, ua_refs) in enumerate(frames):
        for qb, Db, cb, ub_refs in frames[i + 1 :]:
            if qa == qb or np.linalg.norm(ca - cb) > radius_m:
                continue
            p = 0.5 * (ca + cb)

            def refs_part(used: dict, p: np.ndarray = p) -> np.ndarray:
                w = np.array([wd[0] for wd in used.values()], float)
                u = np.array([wd[1].transform(p[None])[0] - p for wd in used.values()])
                return (w[:, None] * u).sum(0) / w.sum()

            ra, rb = refs_part(ua_refs), refs_part(ub_refs)
            ua, ub = Da.transform(p[None])[0] - p, Db.transform(p[None])[0] - p
            move.append(float(np.linalg.norm((Db.inverse() @ Da).transform(p[None])[0] - p)))
            rel.append(float(np.linalg.norm(ra - rb)))
            own.append(float(np.linalg.norm((ua - ra) - (ub - rb))))
    p90 = lambda x: float(np.percentile(x, 90)) if x else None  # noqa: E731
    return {
        "pairs": len(move),
        "move_median_m": _median(move),
        "move_p90_m": p90(move),
        "references_relative_median_m": _median(rel),
        "references_relative_p90_m": p90(rel),
        "own_median_m": _median(own),
        "own_p90_m": p90(own),
        "share_references_dominate": float(np.mean(np.array(rel) > np.array(own))) if move else None,
    }


def _poses(refs: list[ReferenceView]) -> dict[str, Rigid3]:
    return {v.ref_id: v.world_from_cam for v in refs}


def _moved(before: list[ReferenceView], after: list[ReferenceView]) -> dict[str, float]:
    """How far a re-registration moved the references (median camera-centre distance, m, and rotation, deg): what
    content placed on the earlier registration moves by when it is drawn on the later one."""
    b = _poses(before)
    d = [float(np.linalg.norm(W.t - b[k].t)) for k, W in _poses(after).items()]
    r = [rotation_angle_deg(W.R @ b[k].R.T) for k, W in _poses(after).items()]
    return {"moved_median_m": float(np.median(d)), "moved_median_deg": float(np.median(r))}


def _localize(loc: Localizer, scene, sequences: list, refs: list[ReferenceView]) -> tuple[list, list[float]]:
    results, seconds = [], []
    for seq in sequences:
        t0 = time.perf_counter()
        results.append(loc.localize(scene.batch(seq), refs))
        seconds.append(time.perf_counter() - t0)
    return results, seconds


def _references_error(refs: list[ReferenceView], scene_dir: Path) -> dict[str, float]:
    truth = read_pose_file(scene_dir / "references.txt")
    d_pos = [float(np.linalg.norm(v.world_from_cam.t - truth[v.ref_id].inverse().t)) for v in refs]
    d_rot = [rotation_angle_deg((v.world_from_cam @ truth[v.ref_id]).R) for v in refs]
    return {"reference_error_median_m": float(np.median(d_pos)), "reference_error_median_deg": float(np.median(d_rot))}


def run_with_use(
    scene_dir: Path,
    variant: str,
    folds: int = 2,
    cfg_name: str = "default",
    overrides: dict | None = None,
    register_first: bool = True,
) -> dict[str, Any]:
    """Pass 1 and pass 2 of one scene × variant (module docstring); per pass the ``score`` keys, ``anchor_terms``
    and the references' error against ``references.txt``. ``register_first`` False: pass 1 on the stated poses."""
    cfg = load_config(cfg_name, overrides)
    scene = load_scene(scene_dir, scene_dir / "queries.json", None if variant == "exact" else variant)
    stated = scene.reference_views()
    seqs = list(scene.sequences)
    loc = Localizer(cfg)
    t0 = time.perf_counter()
    refs1 = registered_views(stated)[0] if register_first else stated
    reg_s = [time.perf_counter() - t0]
    res1, sec1 = _localize(loc, scene, seqs, refs1)
    out: dict[str, Any] = {"scene": scene_dir.name, "variant": variant, "references": len(stated), "folds": folds}
    out["pass1"] = {
        **score(scene_dir, seqs, res1, sec1),
        **_references_error(refs1, scene_dir),
        "anchor_terms": anchor_terms(seqs, res1, {s.query_id: _poses(refs1) for s in seqs}, scene_dir),
    }
    cons = {
        s.query_id: list(r.reference_constraints) if r.status == "localized" else []
        for s, r in zip(seqs, res1, strict=True)
    }
    out["constraints_per_sequence"] = {k: len(v) for k, v in cons.items()}
    by_seq: dict[str, tuple[BatchResult, float]] = {}
    fold_refs: dict[str, dict[str, Rigid3]] = {}
    fold_info = []
    for k in range(folds):
        mine = [s for i, s in enumerate(seqs) if i % folds == k]
        if not mine:
            continue
        others = [c for s in seqs if s not in mine for c in cons[s.query_id]]
        t0 = time.perf_counter()
        refs2 = registered_views(stated, others)[0]
        reg_s.append(time.perf_counter() - t0)
        res2, sec2 = _localize(loc, scene, mine, refs2)
        for s, r, t in zip(mine, res2, sec2, strict=True):
            by_seq[s.query_id] = (r, t)
            fold_refs[s.query_id] = _poses(refs2)
        fold_info.append(
            {
                "fold": k,
                "sequences": [s.query_id for s in mine],
                "constraints": len(others),
                **_references_error(refs2, scene_dir),
                **_moved(refs1, refs2),
            }
        )
    res2 = [by_seq[s.query_id][0] for s in seqs]
    out["pass2"] = {**score(scene_dir, seqs, res2, [by_seq[s.query_id][1] for s in seqs]), "folds": fold_info}
    out["pass2"]["anchor_terms"] = anchor_terms(seqs, res2, fold_refs, scene_dir)
    # like for like: the anchor over the sequences both passes localized (pass 2 may localize more)
    both = [i for i, (a, b) in enumerate(zip(res1, res2, strict=True)) if a.status == b.status == "localized"]
    for p, res in (("pass1", res1), ("pass2", res2)):
        sub = score(scene_dir, [seqs[i] for i in both], [res[i] for i in both], [])
        out[p]["anchor_common"] = {k: sub[k] for k in ("anchor_median_m", "anchor_p90_m", "anchor_pairs")}
    out["registration_seconds"] = reg_s
    for p in ("pass1", "pass2"):
        out[p].pop("records", None)
        out[p].pop("fusion", None)
    return out
