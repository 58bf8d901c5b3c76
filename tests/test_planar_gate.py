"""Issue 13 §3: no confident wrong pose on a near-planar, low-texture view (the bas-relief ambiguity).

The held-out failure (a texture-poor office, one textured cabinet front, ``aliked`` claiming frames ~8° / ~14 cm
off) has the shape of the rotation/translation ambiguity of a small planar patch: a sideways shift ``t`` with a
rotation ``t / d`` leaves the projections of points at depth ``d`` almost unchanged (8° × 1 m ≈ 14 cm). This file
builds that geometry synthetically (no held-out data) and runs the real pipeline over it:

- a textured cabinet front (a near-planar patch: two door panels a few cm apart) covering a small part of the
  image, 1–2 m away, in a room whose walls and floor are textureless (uniform grey, image noise only);
- a TUM-like hand-held trajectory (3–7 cm, 0.5–2.4° per frame, the patch moving across the image), references
  from another pass (0.1–0.4 m from the trajectory, looking at the patch), VIO as in the dev data (1 %/step,
  0.1°/step random walk, random device frame);
- systematic errors the covariance does not model: wrong intrinsics (focal ±0.5 %, principal point ±2 px, drawn
  per camera) and reference pose errors (1 cm, 0.2° per axis).

``python tests/test_planar_gate.py --seeds 40 --configs default,xfeat,aliked`` is the measurement reported in
bench/README.md (claims within / beyond (0.5 m, 5°), stated 99 % radius vs true error); the tests below are a
small, fast subset of it.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from evaluation.synthetic import (
    MIP_LEVELS,
    SyntheticWorld,
    TexturedPlane,
    cam_from_world_look,
    make_plane,
    random_rigid,
    render,
    vio_device_from_cam,
)
from service.geometry import Rigid3, pose_errors, rotvec_to_matrix
from service.localization.camera import Camera
from service.localization.pipeline import Localizer, PipelineConfig, load_config
from service.localization.types import BatchResult, QueryBatch, QueryFrame, ReferenceView
from service.localization.uncertainty import accuracy_radii

WRONG_M, WRONG_DEG = 0.5, 5.0  # the precision definition (claims beyond this are wrong)


# ----------------------------------------------------------------------------------------------- scene


@dataclass(frozen=True)
class PlanarScene:
    """Parameters of a near-planar scene (metres, degrees; world: z up, the cabinet front faces -y).

    Attributes:
        width, height, focal_px: query and reference images (TUM-like 640×480, f 535 px).
        patch_m: (width, height) of the textured cabinet front.
        relief_m: the second door panel stands this far in front of the first (points within a few cm of a
            plane).
        distance_m: range of the camera's distance to the cabinet front.
        contrast: texture contrast of the cabinet front (1 = the synthetic default; lower = less texture).
        textured_room: texture on the walls and floor too (a well-spread 3D view: the control case).
        frames, references: batch size, reference count.
        step_m, rot_step_deg: per-frame motion ranges (uniform).
        focal_error, pp_error_px: 1-sigma intrinsics errors given to the pipeline (per camera).
        ref_trans_error_m, ref_rot_error_deg: 1-sigma per-axis reference pose errors given to the pipeline.
        vio_trans_frac, vio_rot_deg: VIO noise per step.
        pixel_noise: image noise (grey levels).
    """

    width: int = 640
    height: int = 480
    focal_px: float = 535.0
    patch_m: tuple[float, float] = (0.5, 0.7)
    relief_m: float = 0.02
    distance_m: tuple[float, float] = (1.2, 2.0)
    contrast: float = 1.0
    textured_room: bool = False
    frames: int = 10
    references: int = 4
    step_m: tuple[float, float] = (0.03, 0.07)
    rot_step_deg: tuple[float, float] = (0.5, 2.4)
    focal_error: float = 0.005
    pp_error_px: float = 2.0
    ref_trans_error_m: float = 0.01
    ref_rot_error_deg: float = 0.2
    vio_trans_frac: float = 0.01
    vio_rot_deg: float = 0.1
    pixel_noise: float = 1.0


def _flat_plane(name: str, center, normal, up, w: float, h: float, grey: float, color: bool) -> TexturedPlane:
    """A textureless rectangle (uniform grey; the image noise is all a detector sees there)."""
    m = 2 ** (MIP_LEVELS - 1)
    shape = (m, m, 3) if color else (m, m)
    rng = np.random.default_rng(0)
    pl = make_plane(rng, name, np.asarray(center, float), np.asarray(normal, float), np.asarray(up, float),
                    w, h, m / max(w, h), color)
    pl.levels = [np.full((shape[0] >> k, shape[1] >> k, *shape[2:]), grey, np.uint8) for k in range(MIP_LEVELS)]
    return pl


def build_world(cfg: PlanarScene, rng: np.random.Generator) -> tuple[SyntheticWorld, np.ndarray]:
    """The room (walls, floor: textureless unless ``textured_room``) and the cabinet front; returns the world and
    the cabinet front's centre (world)."""
    ex, ey, ez = np.eye(3)
    W, H = cfg.patch_m
    center = np.array([0.0, 0.0, 0.4 + H / 2])
    tpm = 1.2 * cfg.focal_px / cfg.distance_m[0]  # ~1 texel per pixel at the nearest distance
    planes: list[TexturedPlane] = []
    # Two doors side by side, the right one ``relief_m`` in front of the left one.
    for k, (dx, dy) in enumerate(((-W / 4, 0.0), (W / 4, -cfg.relief_m))):
        door = make_plane(rng, f"door{k}", center + np.array([dx, dy, 0.0]), -ey, ez, W / 2, H, tpm, True)
        if cfg.contrast != 1.0:
            door.levels = [np.clip(128 + cfg.contrast * (lv.astype(np.float32) - 128), 0, 255).astype(np.uint8)
                           for lv in door.levels]
        planes.append(door)
    room = [("wall", np.array([0.0, 0.4, 1.5]), -ey, ez, 8.0, 3.0), ("floor", np.zeros(3), ez, ey, 8.0, 8.0),
            ("cabinet-top", center + np.array([0, 0.2, H / 2]), ez, ey, W, 0.4)]
    for name, c, nrm, up, w, h in room:
        if cfg.textured_room:
            planes.append(make_plane(rng, name, c, nrm, up, w, h, 0.25 * tpm, True))
        else:
            planes.append(_flat_plane(name, c, nrm, up, w, h, float(rng.uniform(150, 215)), True))
    if cfg.textured_room:  # 3D structure at other depths: boxes beside the cabinet
        for k, x in enumerate((-1.0, 1.0)):
            planes.append(make_plane(rng, f"box{k}", np.array([x, -0.5, 0.5]), -ey, ez, 0.6, 1.0, 0.5 * tpm, True))
    return SyntheticWorld(planes, (4.0, 4.0), [], True), center


def _look(center: np.ndarray, target: np.ndarray, yaw_off: float, pitch_off: float, roll: float) -> Rigid3:
    d = target - center
    yaw = math.atan2(d[1], d[0])
    pitch = math.atan2(d[2], math.hypot(d[0], d[1]))
    return cam_from_world_look(center, yaw + yaw_off, pitch + pitch_off, roll)


def trajectory(cfg: PlanarScene, target: np.ndarray, rng: np.random.Generator) -> list[Rigid3]:
    """A hand-held pass in front of the cabinet: mostly sideways, the patch drifting across the image (up to
    ~15° off the optical axis)."""
    dist = rng.uniform(*cfg.distance_m)
    az = rng.uniform(-0.5, 0.5)  # viewing direction off the cabinet's normal (rad)
    c = target + dist * np.array([math.sin(az), -math.cos(az), 0.0]) + np.array([0, 0, rng.uniform(0.1, 0.5)])
    heading = rng.uniform(0, 2 * np.pi)
    off = rng.normal(0, math.radians(6), 2)
    roll = rng.normal(0, 0.05)
    poses = []
    for _ in range(cfg.frames):
        poses.append(_look(c, target, off[0], off[1], roll))
        heading += rng.normal(0, 0.15)
        step = rng.uniform(*cfg.step_m)
        c = c + step * np.array([math.cos(heading), 0.3 * rng.normal(), 0.6 * math.sin(heading)])
        rot = math.radians(rng.uniform(*cfg.rot_step_deg))
        d = rng.normal(0, 1, 2)
        off = np.clip(off + rot * d / max(np.linalg.norm(d), 1e-9), -0.26, 0.26)
        roll += rng.normal(0, 0.005)
    return poses


def _camera(cfg: PlanarScene) -> Camera:
    return Camera.pinhole(cfg.focal_px, cfg.focal_px, (cfg.width - 1) / 2, (cfg.height - 1) / 2, cfg.width,
                          cfg.height)


def _given_camera(cam: Camera, cfg: PlanarScene, rng: np.random.Generator) -> Camera:
    """The intrinsics the pipeline is told: the true ones with a focal and principal-point error."""
    fx, fy, cx, cy = cam.params
    s = 1.0 + rng.normal(0, cfg.focal_error)
    dc = rng.normal(0, cfg.pp_error_px, 2)
    return Camera.pinhole(fx * s, fy * s, cx + dc[0], cy + dc[1], cam.width, cam.height)


@dataclass
class PlanarBatch:
    batch: QueryBatch
    references: list[ReferenceView]
    gt_cam_from_world: dict[str, Rigid3]
    meta: dict = field(default_factory=dict)


def make_planar_batch(seed: int, cfg: PlanarScene | None = None) -> PlanarBatch:
    """One batch of the near-planar scene (deterministic in ``seed``)."""
    cfg = cfg or PlanarScene()
    rng = np.random.default_rng([13, 3, seed])
    world, target = build_world(cfg, rng)
    cam = _camera(cfg)
    poses = trajectory(cfg, target, rng)
    dfc = vio_device_from_cam(poses, random_rigid(rng), rng, cfg.vio_trans_frac, cfg.vio_rot_deg)
    qcam = _given_camera(cam, cfg, rng)
    frames = []
    gt: dict[str, Rigid3] = {}
    for i, (p, d) in enumerate(zip(poses, dfc, strict=True)):
        name = f"q{seed}/f{i:02d}"
        img = render(world, cam, p, np.random.default_rng([seed, i]), cfg.pixel_noise)[0]
        frames.append(QueryFrame(name, img, qcam, d, float(i)))
        gt[name] = p
    refs = []
    true_refs: list[Rigid3] = []  # the references' true cam_from_world (scoring and diagnosis only)
    for k in range(cfg.references):
        near = poses[int(round((k + 0.5) / cfg.references * (cfg.frames - 1)))].inverse().t
        for _ in range(100):
            off = rng.normal(0, 1, 3) * np.array([1.0, 0.5, 0.5])
            c = near + rng.uniform(0.1, 0.4) * off / np.linalg.norm(off)
            if c[1] < target[1] - 0.8:
                break
        true = _look(c, target, *rng.normal(0, math.radians(5), 2), rng.normal(0, 0.03))
        img = render(world, cam, true, np.random.default_rng([seed, 100 + k]), cfg.pixel_noise)[0]
        err = Rigid3(rotvec_to_matrix(rng.normal(0, math.radians(cfg.ref_rot_error_deg), 3)),
                     rng.normal(0, cfg.ref_trans_error_m, 3))
        given = err @ true  # cam_from_world as posed (a small error in the reference's own camera frame)
        true_refs.append(true)
        # stated as a provider would: the error's size per axis (the centre also moves by the rotation error
        # times the camera's distance from the world origin, as the error is applied to cam_from_world)
        pos_sigma = math.hypot(cfg.ref_trans_error_m, math.radians(cfg.ref_rot_error_deg) * np.linalg.norm(c))
        refs.append(ReferenceView(f"r{seed}/{k}", _given_camera(cam, cfg, rng), given,
                                  load_image=(lambda img=img: img), position_sigma_m=np.full(3, pos_sigma),
                                  orientation_sigma_deg=np.full(3, cfg.ref_rot_error_deg)))
    # How much of the image the textured patch covers (mean over the query frames).
    batch = QueryBatch(frames, vio_sigma={"trans_frac": cfg.vio_trans_frac, "rot_deg": cfg.vio_rot_deg},
                       query_id=f"planar/{seed}")
    dists = [float(np.linalg.norm(p.inverse().t - target)) for p in poses]
    return PlanarBatch(batch, refs, gt, {"distance_m": float(np.mean(dists)), "_true_references": true_refs})


# ----------------------------------------------------------------------------------------------- scoring


def score(result: BatchResult, pb: PlanarBatch, cfg: PipelineConfig) -> list[dict]:
    """Per claimed frame: true errors, the stated 68 % and 99 % radii (the gate's) and whether it is wrong."""
    out = []
    p_lim = 1.0 - cfg.gates.max_wrong_probability
    for fr in result.frames:
        if not fr.status.is_claim:
            continue
        dt, dr = pose_errors(fr.cam_from_world, pb.gt_cam_from_world[fr.image_id])
        lim_m, lim_deg = accuracy_radii(fr.covariance, cfg.uncertainty, p_lim, fr.reference_covariance)
        out.append({"frame": fr.image_id, "err_m": dt, "err_deg": dr, "acc_m": fr.accuracy_m,
                    "acc_deg": fr.accuracy_deg, "r99_m": lim_m, "r99_deg": lim_deg,
                    "wrong": bool(dt > WRONG_M or dr > WRONG_DEG), "status": fr.status.value})
    return out


def run_seeds(config: PipelineConfig, seeds: list[int], scene: PlanarScene | None = None,
              log: bool = False) -> dict:
    """Localize one planar batch per seed; claims, wrong claims and how the stated radii cover the errors."""
    loc = Localizer(config)
    rows, batches = [], []
    for s in seeds:
        pb = make_planar_batch(s, scene)
        t0 = time.perf_counter()
        res = loc.localize(pb.batch, pb.references)
        claims = score(res, pb, config)
        g = res.diagnostics.get("gates", {})
        batches.append({"seed": s, "status": res.status, "reason": res.reason, "claimed": len(claims),
                        "wrong": sum(c["wrong"] for c in claims), "s": round(time.perf_counter() - t0, 2),
                        "gate": {k: g.get(k) for k in ("batch_inliers", "correspondences", "position_m_limit",
                                                       "rotation_deg_limit", "reference_rotation_deg68")},
                        "degeneracy": res.diagnostics.get("degeneracy"),
                        **{k: v for k, v in pb.meta.items() if not k.startswith("_")}})
        rows += claims
        if log:
            e = [(round(c["err_m"], 3), round(c["err_deg"], 2), round(c["r99_deg"] or -1, 2)) for c in claims]
            print(s, res.status, g.get("batch_inliers"), g.get("rotation_deg_limit"), e[:3],
                  "" if claims else res.reason[:90], flush=True)
    n_frames = sum(len(make_planar_batch_frames(scene)) for _ in seeds)
    wrong = sum(r["wrong"] for r in rows)
    within99 = [r["err_m"] <= r["r99_m"] and r["err_deg"] <= r["r99_deg"] for r in rows if r["r99_m"] is not None]
    within68_rot = [r["err_deg"] <= r["acc_deg"] for r in rows if r["acc_deg"] is not None]
    within68_pos = [r["err_m"] <= r["acc_m"] for r in rows if r["acc_m"] is not None]
    return {
        "seeds": len(seeds), "frames": n_frames, "claimed": len(rows), "wrong": wrong,
        "precision": (len(rows) - wrong) / len(rows) if rows else None,
        "batches_localized": sum(b["status"] == "localized" for b in batches),
        "coverage99": float(np.mean(within99)) if within99 else None,
        "coverage68_pos": float(np.mean(within68_pos)) if within68_pos else None,
        "coverage68_rot": float(np.mean(within68_rot)) if within68_rot else None,
        "median_err_deg": float(np.median([r["err_deg"] for r in rows])) if rows else None,
        "max_err_deg": float(max(r["err_deg"] for r in rows)) if rows else None,
        "max_err_m": float(max(r["err_m"] for r in rows)) if rows else None,
        "batches": batches, "claims": rows,
    }


def make_planar_batch_frames(scene: PlanarScene | None) -> range:
    return range((scene or PlanarScene()).frames)


# ----------------------------------------------------------------------------------------------- tests

# Seeds whose batches fool the gates unless they allow for the references' own pose errors (seed 12: claimed
# 11.4° / 0.33 m off with a stated 99 % radius of 3.2°; seed 6: 5.0° off, at the limit; see bench/README.md),
# and one that is right.
FOOLING_SEEDS = (12, 6)
GOOD_SEED = 1


@pytest.fixture(scope="module")
def default_localizer() -> Localizer:
    return Localizer(load_config("default"))


@pytest.fixture(scope="module")
def planar_runs(default_localizer) -> dict[int, tuple[PlanarBatch, BatchResult]]:
    out = {}
    for s in (*FOOLING_SEEDS, GOOD_SEED):
        pb = make_planar_batch(s)
        out[s] = (pb, default_localizer.localize(pb.batch, pb.references))
    return out


def test_near_planar_views_refuse_or_are_right(planar_runs, default_localizer) -> None:
    """A small textured near-planar patch in a textureless room: every claimed frame is within (0.5 m, 5°) and
    within the gate's stated 99 % radius; the pipeline may refuse, but a good batch is still claimed."""
    cfg = default_localizer.config
    claims = {s: score(res, pb, cfg) for s, (pb, res) in planar_runs.items()}
    for s, rows in claims.items():
        for r in rows:
            assert not r["wrong"], f"seed {s}: confident wrong pose {r}"
            assert r["err_deg"] <= WRONG_DEG and r["err_m"] <= WRONG_M
    assert claims[GOOD_SEED], "the well-conditioned planar batch should still be localized"
    for r in claims[GOOD_SEED]:
        assert r["err_deg"] < 1.5 and r["err_m"] < 0.05


def test_gate_allows_for_reference_errors_in_planar_geometry(planar_runs) -> None:
    """Where it matters, the gate's 99 % radius is dominated by what reference pose errors do through the
    ill-conditioned alignment (bas-relief), not by the keypoint noise."""
    pb, res = planar_runs[FOOLING_SEEDS[0]]
    g = res.diagnostics["gates"]
    assert g["reference_rotation_deg68"] > g["estimate_rotation_deg68"]
    assert g["rotation_deg_limit"] > WRONG_DEG, g


def test_stated_radius_grows_in_near_planar_geometry(planar_runs, default_localizer) -> None:
    """Same trajectory, references and errors: the covariance-based rotation radius of the batch alignment (the
    gate's) is much larger when only a small planar patch is textured than when the whole room is (a view spread
    over the image and in depth)."""
    s = FOOLING_SEEDS[0]
    _, planar = planar_runs[s]
    pb3d = make_planar_batch(s, PlanarScene(textured_room=True))
    spread = default_localizer.localize(pb3d.batch, pb3d.references)
    gp, g3 = planar.diagnostics["gates"], spread.diagnostics["gates"]
    print("planar", {k: gp.get(k) for k in ("batch_inliers", "rotation_deg68", "reference_rotation_deg68")})
    print("spread", {k: g3.get(k) for k in ("batch_inliers", "rotation_deg68", "reference_rotation_deg68")})
    assert gp["estimate_rotation_deg68"] > 5 * g3["estimate_rotation_deg68"]
    assert gp["reference_rotation_deg68"] > 5 * g3["reference_rotation_deg68"]
    assert g3["rotation_deg_limit"] < WRONG_DEG < gp["rotation_deg_limit"]
    assert spread.status == "localized"
    for r in score(spread, pb3d, default_localizer.config):
        assert not r["wrong"]


# xfeat's seed 3: all 589 inliers in one reference, the PnP 17° off with a stated 99 % radius of 1.4°, the joint
# bundle adjustment 24° off (bench/README.md, session 9); seed 4: right (< 1°).
XFEAT_WRONG_SEED, XFEAT_GOOD_SEED = 3, 4


@pytest.fixture(scope="module")
def xfeat_wrong_batch() -> PlanarBatch:
    """xfeat's wrong seed, rendered once for the module; its references' xfeat features, extracted by the first
    test that localizes it, stay on the views (``ReferenceView.features``) for the other."""
    return make_planar_batch(XFEAT_WRONG_SEED)


def test_inconsistent_pooled_structure_is_refused_with_xfeat(xfeat_wrong_batch) -> None:
    """Each frame's own points put xfeat's seed-3 batch 1.8–2.4° from the truth, pooled they force an alignment
    17° off (the joint adjustment then 24°): refused for that disagreement; a right batch of the same scene is
    still claimed and right."""
    cfg = load_config("xfeat")
    loc = Localizer(cfg)
    wrong = xfeat_wrong_batch
    res = loc.localize(wrong.batch, wrong.references)
    assert not score(res, wrong, cfg)
    assert res.status == "not_localized" and "inconsistent pooled structure" in res.reason, res.reason
    good = make_planar_batch(XFEAT_GOOD_SEED)
    res = loc.localize(good.batch, good.references)
    rows = score(res, good, cfg)
    assert rows, res.reason
    assert all(r["err_deg"] < 1.5 and r["err_m"] < 0.05 for r in rows)


def test_drift_check_refuses_the_wrong_xfeat_batch(xfeat_wrong_batch) -> None:
    """With the drift check on (``degeneracy.drift``, off by default: it refuses right batches of other configs
    too) the same batch is refused for the VIO drift its single-reference near-planar alignment amplifies."""
    cfg = load_config("xfeat", {"degeneracy": {"drift": True}})
    wrong = xfeat_wrong_batch
    res = Localizer(cfg).localize(wrong.batch, wrong.references)
    assert res.status == "not_localized" and "non-rigid pooled structure" in res.reason, res.reason


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--configs", default="default")
    ap.add_argument("--scene", default="{}", help="PlanarScene overrides as JSON")
    ap.add_argument("--overrides", default="{}", help="pipeline config overrides as JSON")
    ap.add_argument("--out", default="bench/out/planar")
    args = ap.parse_args()
    scene = PlanarScene(**{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(args.scene).items()})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.first, args.first + args.seeds))
    for name in args.configs.split(","):
        cfg = load_config(name, json.loads(args.overrides))
        r = run_seeds(cfg, seeds, scene, log=True)
        (out / f"{name}.json").write_text(json.dumps(r, indent=1))
        print(name, {k: v for k, v in r.items() if k not in ("batches", "claims")}, flush=True)


if __name__ == "__main__":
    main()
