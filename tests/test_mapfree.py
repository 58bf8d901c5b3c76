"""Map-Free layout: reader into a marloc Scene (references, sequences/windows, device frames), submission."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from evaluation.mapfree import (
    MapFreeFrame,
    format_submission_line,
    frame_number,
    load_mapfree_groundtruth,
    load_mapfree_scene,
    predictions_to_mapfree,
    read_mapfree_poses,
    read_mapfree_submission,
    write_mapfree_scene,
    write_mapfree_submission,
    write_mapfree_submission_zip,
    write_scoring_files,
)
from evaluation.metrics import compute_metrics, round_like_score
from evaluation.synthetic import SyntheticConfig, generate_scene
from service.geometry import Rigid3, rotation_angle_deg

_OFFICIAL = Path(__file__).resolve().parents[1].parent / "shared" / "tools" / "score.py"
SCORE_PY = (
    _OFFICIAL if _OFFICIAL.exists() else Path(__file__).resolve().parent / "fixtures" / "score.py.snapshot"
)
N_QUERIES = 20


@pytest.fixture(scope="module")
def mapfree(tmp_path_factory):
    """A 2-sequence synthetic scene written in the Map-Free layout (seq0: 2 references, seq1: 20 queries)."""
    cfg = SyntheticConfig(
        num_references=2,
        num_sequences=1,
        frames_per_sequence=N_QUERIES,
        step_m=0.4,
        width=320,
        height=240,
        texels_per_m=24.0,
        num_boxes=2,
        seed=7,
    )
    syn = generate_scene(cfg)
    seq = syn.sequences[0]
    refs = [MapFreeFrame(syn.camera, p, syn.image(n)) for n, p in syn.references.items()]
    queries = [
        MapFreeFrame(syn.camera, p, syn.image(n)) for n, p in zip(seq.images, seq.cam_from_world, strict=True)
    ]
    root = write_mapfree_scene(
        tmp_path_factory.mktemp("mf") / "s00042", refs, queries, device_from_cam=seq.device_from_cam
    )
    return root, syn


def _ref0_from_world(syn) -> Rigid3:
    return next(iter(syn.references.values()))


def test_layout_and_pose_convention(mapfree) -> None:
    root, syn = mapfree
    for f in (
        "poses.txt",
        "intrinsics.txt",
        "poses_device.txt",
        "seq0/frame_00000.jpg",
        "seq1/frame_00019.jpg",
    ):
        assert (root / f).exists(), f
    first = (root / "poses.txt").read_text().splitlines()[0].split()
    assert first[0] == "seq0/frame_00000.jpg" and [float(v) for v in first[1:]] == [1, 0, 0, 0, 0, 0, 0]
    assert all(len(ln.split()) == 7 for ln in (root / "intrinsics.txt").read_text().splitlines())
    # poses are cam_from_world with the world = the first reference camera
    gt = load_mapfree_groundtruth(root)
    assert gt is not None and len(gt) == N_QUERIES and all(n.startswith("seq1/") for n in gt)
    w_from_ref0 = _ref0_from_world(syn).inverse()
    for i, orig in enumerate(syn.sequences[0].cam_from_world):
        assert np.allclose(gt[f"seq1/frame_{i:05d}.jpg"].matrix(), (orig @ w_from_ref0).matrix(), atol=1e-9)


def test_reader_builds_a_scene_with_one_sequence_in_a_random_device_frame(mapfree) -> None:
    root, syn = mapfree
    scene = load_mapfree_scene(root)
    gt = load_mapfree_groundtruth(root)
    assert scene.name == "s00042" and scene.queries_meta["source"] == "mapfree"
    assert list(scene.references) == ["seq0/frame_00000.jpg", "seq0/frame_00001.jpg"]
    assert np.allclose(scene.references["seq0/frame_00000.jpg"].matrix(), np.eye(4))
    # reference-to-reference geometry is the original one
    (n0, p0), (n1, p1) = syn.references.items()
    assert np.allclose(
        scene.references["seq0/frame_00001.jpg"].matrix(), (p1 @ p0.inverse()).matrix(), atol=1e-9
    )
    assert [s.query_id for s in scene.sequences] == ["s00042/seq1"]
    frames = scene.sequences[0].frames
    assert [f["image"] for f in frames] == [f"seq1/frame_{i:05d}.jpg" for i in range(N_QUERIES)]
    wfd = [gt[f["image"]].inverse() @ Rigid3.from_qt7(f["device_from_cam"]).inverse() for f in frames]
    for w in wfd[1:]:
        assert np.allclose(w.matrix(), wfd[0].matrix(), atol=1e-6)  # exact relative motion
    assert np.linalg.norm(wfd[0].t) > 1e-3 and rotation_angle_deg(wfd[0].R) > 1.0  # no absolute pose leaks
    batch = scene.batch(scene.sequences[0])
    assert batch.frames[0].image.shape == (240, 320, 3) and batch.frames[0].camera.model == "PINHOLE"
    assert scene.reference_views()[1].load_image().shape == (240, 320, 3)


def test_windows(mapfree) -> None:
    root, _ = mapfree
    s5 = load_mapfree_scene(root, window=5)
    assert [s.query_id for s in s5.sequences] == [f"s00042/w{k:03d}" for k in range(4)]
    assert all(len(s.frames) == 5 for s in s5.sequences)
    d0 = [Rigid3.from_qt7(s.frames[0]["device_from_cam"]) for s in s5.sequences]
    assert not np.allclose(d0[0].matrix(), d0[1].matrix(), atol=1e-3)  # one device frame per window
    multi = load_mapfree_scene(root, window=9, stride=10, offset=1)  # the Map-Free multi-frame track
    assert [[frame_number(f["image"]) for f in s.frames] for s in multi.sequences] == [
        list(range(1, 10)),
        list(range(11, 20)),
    ]
    over = load_mapfree_scene(root, window=5, stride=3)
    assert len(over.sequences) == 6
    with pytest.raises(ValueError):
        load_mapfree_scene(root, window=0)


def test_device_poses_mode(mapfree) -> None:
    root, syn = mapfree
    scene = load_mapfree_scene(root, device_poses="device")
    assert [[frame_number(f["image"]) for f in s.frames] for s in scene.sequences] == [
        list(range(1, 10)),
        list(range(11, 20)),
    ]
    vio = syn.sequences[0].device_from_cam  # what was written as poses_device.txt
    for s in scene.sequences:
        d = [Rigid3.from_qt7(f["device_from_cam"]) for f in s.frames]
        idx = [frame_number(f["image"]) for f in s.frames]
        for a, b, ia, ib in zip(d[:-1], d[1:], idx[:-1], idx[1:], strict=True):
            rel, want = a.inverse() @ b, vio[ia].inverse() @ vio[ib]
            assert np.allclose(rel.matrix(), want.matrix(), atol=1e-6)
    dev = read_mapfree_poses(root / "poses_device.txt")
    assert "seq1/frame_00010.jpg" not in dev and np.allclose(dev["seq1/frame_00009.jpg"].matrix(), np.eye(4))


def test_test_split_without_ground_truth(mapfree, tmp_path: Path) -> None:
    root, _ = mapfree
    t = tmp_path / "s00043"
    t.mkdir()
    for f in ("intrinsics.txt", "poses_device.txt"):
        (t / f).write_text((root / f).read_text())
    lines = (root / "poses.txt").read_text().splitlines()
    zeroed = [ln if ln.startswith("seq0/") else ln.split()[0] + " 0 0 0 0 0 0 0" for ln in lines]
    (t / "poses.txt").write_text("# a comment line\n" + "\n".join(zeroed) + "\n")
    assert load_mapfree_groundtruth(t) is None
    with pytest.raises(ValueError, match="device_poses='device'"):
        load_mapfree_scene(t)
    assert len(load_mapfree_scene(t, device_poses="device").sequences) == 2


def _benchmark_load_poses(text: str) -> dict[int, tuple[np.ndarray, np.ndarray, float]]:
    """The Map-Free benchmark's reading rules for submissions (split on ' ', 9 fields, int(name[-9:-4]))."""
    out = {}
    for line in text.splitlines():
        parts = tuple(line.strip().split(" "))
        assert len(parts) == 9, line
        assert "#" not in parts[0]
        v = tuple(map(float, parts[1:]))
        out[int(parts[0][-9:-4])] = (np.array(v[:4]), np.array(v[4:7]), v[7])
    return out


def test_submission_from_predictions(mapfree, tmp_path: Path) -> None:
    root, _ = mapfree
    scene = load_mapfree_scene(root, window=5, stride=3)
    gt = load_mapfree_groundtruth(root)
    preds = {}
    for k, s in enumerate(scene.sequences):
        for f in s.frames:
            preds[(s.query_id, f["image"])] = (gt[f["image"]], 10 * k + 1)
    est = predictions_to_mapfree(preds)
    assert set(est) == {f["image"] for s in scene.sequences for f in s.frames}
    assert est["seq1/frame_00003.jpg"][1] == 11.0  # in windows 0 and 1: the one with more inliers
    path = write_mapfree_submission(tmp_path, scene.name, est)
    assert path.name == "pose_s00042.txt"
    parsed = _benchmark_load_poses(path.read_text())
    assert sorted(parsed) == sorted(frame_number(n) for n in est)
    back = read_mapfree_submission(path)
    for n, (pose, conf) in est.items():
        assert np.allclose(back[n][0].matrix(), pose.matrix(), atol=1e-6) and back[n][1] == conf
    z = write_mapfree_submission_zip(tmp_path / "submission.zip", {"s00042": est, "s00043": {}})
    with zipfile.ZipFile(z) as zf:
        assert sorted(zf.namelist()) == ["pose_s00042.txt", "pose_s00043.txt"]
        assert zf.read("pose_s00042.txt").decode() == path.read_text()
    with pytest.raises(ValueError):
        format_submission_line("seq1/frame_1.jpg", Rigid3.identity(), 1.0)
    with pytest.raises(ValueError):
        format_submission_line("seq1/frame_00001.jpg", Rigid3(np.eye(3), [np.nan, 0, 0]), 1.0)


def test_metrics_and_score_py_on_a_mapfree_scene(mapfree, tmp_path: Path) -> None:
    root, _ = mapfree
    scene = load_mapfree_scene(root, window=9, stride=10, offset=1)
    gt = load_mapfree_groundtruth(root)
    preds = {(s.query_id, f["image"]): (gt[f["image"]], 30) for s in scene.sequences for f in s.frames[:6]}
    m = compute_metrics(preds, gt, scene.sequences, scene.name)
    assert m["frames"] == 18 and m["localized"] == 12 and m["recall_10cm_1deg"] == pytest.approx(12 / 18)
    qp, gp = write_scoring_files(scene, gt, tmp_path)
    assert json.loads(qp.read_text())["queries"][0]["id"] == "s00042/w000"
    from service.localization.io.results import write_results

    pred = write_results(tmp_path / "pred.txt", preds)
    out = subprocess.run(
        [sys.executable, str(SCORE_PY), str(pred), str(gp), str(qp), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    theirs = json.loads(out.stdout)
    ours = round_like_score(m)
    for k in ("frames", "localized", "pct_localized", "recall_10cm_1deg", "precision_50cm_5deg"):
        assert ours[k] == theirs[k], k
