"""Metrics: identical to the official ../shared/tools/score.py, per-sequence metrics, recall plot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _infra import shared_data, shared_file

from evaluation.metrics import (
    EXTRA_KEYS,
    SCORE_KEYS,
    FrameError,
    compute_metrics,
    frame_errors,
    per_sequence_metrics,
    plot_recall,
    round_like_score,
    score_files,
)
from evaluation.synthetic import SyntheticConfig, write_scene
from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.io.results import invalid_pose, read_results, write_results
from service.localization.io.scene import load_groundtruth, load_scene

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
OFFICIAL_SCORE_PY = SHARED / "tools" / "score.py"
# A verbatim copy of ../shared/tools/score.py, so the agreement tests also run without ../shared;
# test_snapshot_is_the_official_scorer fails when the official one changes (then refresh the copy).
SNAPSHOT = Path(__file__).resolve().parent / "fixtures" / "score.py.snapshot"
SCORE_PY = OFFICIAL_SCORE_PY if OFFICIAL_SCORE_PY.exists() else SNAPSHOT


def perturb(pose: Rigid3, t_err_m: float, r_err_deg: float, rng: np.random.Generator) -> Rigid3:
    """cam_from_world whose camera centre is ``t_err_m`` away and whose rotation is ``r_err_deg`` off."""
    wfc = pose.inverse()
    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    R = rotvec_to_matrix(axis / np.linalg.norm(axis) * np.radians(r_err_deg)) @ wfc.R
    return Rigid3(R, wfc.t + d / np.linalg.norm(d) * t_err_m).inverse()


def make_predictions(gt: dict[str, Rigid3], sequences, seed: int = 0) -> dict:
    """Claims with errors spread over all thresholds, a few missing frames, one unusable claim."""
    rng = np.random.default_rng(seed)
    frames = [(s.query_id, f["image"]) for s in sequences for f in s.frames]
    levels = [
        (0.0, 0.0),
        (0.05, 0.5),
        (0.2, 1.5),
        (0.4, 4.0),
        (0.8, 8.0),
        (3.0, 20.0),
        (0.05, 3.0),
        (0.6, 0.2),
    ]
    preds = {}
    for i, (qid, img) in enumerate(frames):
        if i % 7 == 3:
            continue  # not claimed
        te, re = levels[i % len(levels)]
        te *= rng.uniform(0.8, 1.2)
        re *= rng.uniform(0.8, 1.2)
        preds[(qid, img)] = (perturb(gt[img], te, re, rng), int(rng.integers(0, 3)) * 20)
    qid, img = frames[1]
    preds[(qid, img)] = (invalid_pose(), 12)  # claimed but unusable
    return preds


def run_score(pred: Path, gt: Path, queries: Path) -> dict:
    out = subprocess.run(
        [sys.executable, str(SCORE_PY), str(pred), str(gt), str(queries), "--json"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def assert_same(ours: dict, theirs: dict) -> None:
    assert list(theirs) == list(SCORE_KEYS)
    for k in SCORE_KEYS:
        assert ours[k] == theirs[k], (k, ours[k], theirs[k])


def assert_close(ours: dict, theirs: dict) -> None:
    unit = {"pct_localized": 0.01, "median_t_cm_localized": 0.01, "median_r_deg_localized": 0.001}
    for k in SCORE_KEYS:
        a, b = ours[k], theirs[k]
        if isinstance(b, (int, float)) and not isinstance(b, bool) and b is not None:
            assert abs(a - b) <= unit.get(k, 0.001) + 1e-12, (k, a, b)
        else:
            assert a == b, (k, a, b)


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("syn_metrics")
    write_scene(
        root,
        SyntheticConfig(
            num_references=2, num_sequences=3, frames_per_sequence=9, seed=11, texels_per_m=8.0, num_boxes=0
        ),
        images=False,
    )
    return root


def _check_against_score(root: Path, queries: Path, tmp_path: Path, seed: int) -> None:
    scene = load_scene(root, queries)
    gt = load_groundtruth(root)
    assert gt is not None
    preds = make_predictions(gt, scene.sequences, seed)
    pred_file = write_results(
        tmp_path / "pred.txt",
        preds,
        order=[(s.query_id, f["image"]) for s in scene.sequences for f in s.frames],
    )
    theirs = run_score(pred_file, root / "groundtruth.txt", queries)
    # from the file: the very same numbers -> identical after score.py's rounding
    ours = compute_metrics(
        read_results(pred_file), gt, scene.sequences, scene=scene.queries_meta.get("scene")
    )
    assert_same(round_like_score(ours), theirs)
    assert_same(score_files(pred_file, root / "groundtruth.txt", queries), theirs)
    # from memory (before the file's 10-decimal rounding): equal up to the last printed digit
    assert_close(round_like_score(compute_metrics(preds, gt, scene.sequences, scene=scene.name)), theirs)
    assert 0 < theirs["localized"] < theirs["frames"]


def test_snapshot_is_the_official_scorer() -> None:
    shared_file(OFFICIAL_SCORE_PY)  # without ../shared the other tests use the snapshot; in CI it must be there
    assert SNAPSHOT.read_bytes() == OFFICIAL_SCORE_PY.read_bytes(), (
        f"refresh {SNAPSHOT} from {OFFICIAL_SCORE_PY}"
    )


def test_agrees_with_score_py_on_synthetic_scene(synthetic_scene: Path, tmp_path: Path) -> None:
    _check_against_score(synthetic_scene, synthetic_scene / "queries.json", tmp_path, seed=0)


def test_agrees_with_score_py_when_nothing_or_everything_is_claimed(
    synthetic_scene: Path, tmp_path: Path
) -> None:
    scene = load_scene(synthetic_scene)
    gt = load_groundtruth(synthetic_scene)
    for preds in (
        {},
        {(s.query_id, f["image"]): (gt[f["image"]], 50) for s in scene.sequences for f in s.frames},
    ):
        p = write_results(tmp_path / "p.txt", preds)
        theirs = run_score(p, synthetic_scene / "groundtruth.txt", synthetic_scene / "queries.json")
        assert_same(
            round_like_score(compute_metrics(read_results(p), gt, scene.sequences, scene.name)), theirs
        )


@pytest.mark.parametrize("scene_name", ["kitti00", "strecha-herzjesus"])
def test_agrees_with_score_py_on_real_scene(scene_name: str, tmp_path: Path) -> None:
    root = shared_data(scene_name) / scene_name
    _check_against_score(root, root / "queries.json", tmp_path, seed=1)


def _toy() -> tuple[dict, list[dict]]:
    gt = {f"f{i}": Rigid3(rotvec_to_matrix([0, 0.1 * i, 0]), [i, 0.0, 1.0]) for i in range(6)}
    seqs = [
        {"id": "toy/q0", "frames": [{"image": f"f{i}"} for i in range(3)]},
        {"id": "toy/q1", "frames": [{"image": f"f{i}"} for i in range(3, 6)]},
    ]
    return gt, seqs


def test_definitions_on_a_toy_case() -> None:
    gt, seqs = _toy()
    rng = np.random.default_rng(0)
    preds = {
        ("toy/q0", "f0"): (gt["f0"], 100),  # perfect
        ("toy/q0", "f1"): (perturb(gt["f1"], 0.2, 1.5, rng), 0),  # within (0.25, 2) only, propagated
        ("toy/q1", "f3"): (perturb(gt["f3"], 2.0, 1.0, rng), 30),  # wrong
        ("toy/q1", "f4"): (invalid_pose(), 5),  # unusable claim
    }
    m = compute_metrics(preds, gt, seqs, scene="toy")
    assert m["frames"] == 6 and m["localized"] == 4
    assert m["pct_localized"] == pytest.approx(100 * 4 / 6)
    assert m["recall_10cm_1deg"] == pytest.approx(1 / 6)
    assert m["recall_25cm_2deg"] == pytest.approx(2 / 6)
    assert m["recall_100cm_10deg"] == pytest.approx(2 / 6)
    assert m["precision_50cm_5deg"] == pytest.approx(2 / 4)
    assert m["median_t_cm_localized"] == pytest.approx(100 * (0.2 + 2.0) / 2, rel=1e-6)
    assert m["localized_with_inliers"] == 3
    assert m["precision_50cm_5deg_with_inliers"] == pytest.approx(1 / 3)
    assert m["precision_50cm_5deg_propagated"] == pytest.approx(1.0)
    assert set(SCORE_KEYS + EXTRA_KEYS) <= set(m)
    errs = frame_errors(preds, gt, seqs)
    assert [e.claimed for e in errs] == [True, True, False, True, True, False]
    assert errs[4].t_err_m == 1e9 and errs[4].r_err_deg == 180.0
    assert errs[2].t_err_m == float("inf")

    per = per_sequence_metrics(preds, gt, seqs)
    assert list(per) == ["toy/q0", "toy/q1"]
    assert per["toy/q0"]["localized"] == 2 and per["toy/q0"]["precision_50cm_5deg"] == 1.0
    assert per["toy/q1"]["precision_50cm_5deg"] == 0.0


def test_nothing_claimed_leaves_precision_and_medians_undefined() -> None:
    gt, seqs = _toy()
    m = compute_metrics({}, gt, seqs)
    assert m["localized"] == 0 and m["pct_localized"] == 0.0
    assert m["precision_50cm_5deg"] is None and m["median_t_cm_localized"] is None
    assert m["median_r_deg_localized"] is None
    assert all(m[k] == 0.0 for k in SCORE_KEYS if k.startswith("recall_"))
    r = round_like_score(m)
    assert r["precision_50cm_5deg"] is None


def test_errors_on_unknown_frames_and_missing_groundtruth() -> None:
    gt, seqs = _toy()
    with pytest.raises(ValueError, match="name no query frame"):
        compute_metrics({("toy/q0", "f5"): (gt["f5"], 1)}, gt, seqs)  # right image, wrong sequence
    del gt["f2"]
    with pytest.raises(ValueError, match="no ground truth"):
        compute_metrics({}, gt, seqs)


def test_plot_recall_writes_png(tmp_path: Path) -> None:
    gt, seqs = _toy()
    rng = np.random.default_rng(0)
    run_a = frame_errors({("toy/q0", "f0"): (perturb(gt["f0"], 0.1, 1.0, rng), 10)}, gt, seqs)
    run_b = [FrameError("toy/q0", f"f{i}", True, 0.1 * i, 1.0 * i, 5) for i in range(6)]
    path = plot_recall({"a": run_a, "b": run_b}, tmp_path, title="toy")
    assert path == tmp_path / "recall.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000
    assert plot_recall({"a": run_a}, tmp_path / "x" / "r.png").exists()
