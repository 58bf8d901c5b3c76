"""``marloc bench`` on tiny synthetic scenes written here: outputs, score.py agreement, ground truth last, Map-Free."""

from __future__ import annotations

import builtins
import contextlib
import io
import json
import pathlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evaluation.mapfree import (
    MapFreeFrame,
    load_mapfree_groundtruth,
    read_mapfree_submission,
    write_mapfree_scene,
)
from evaluation.metrics import SCORE_KEYS, round_like_score
from evaluation.synthetic import SyntheticConfig, generate_scene, write_scene
from service.cli import main
from service.geometry import pose_errors
from service.localization.io.results import read_results
from service.localization.pipeline import Localizer, load_config

_OFFICIAL = Path(__file__).resolve().parents[1].parent / "shared" / "tools" / "score.py"
SCORE_PY = _OFFICIAL if _OFFICIAL.exists() else Path(__file__).resolve().parent / "fixtures" / "score.py.snapshot"
MARLOC = Path(sys.executable).with_name("marloc")
SMALL = '{"features": {"options": {"max_keypoints": 512}}}'
SCENE = SyntheticConfig(
    motion="lateral",
    num_references=3,
    num_sequences=3,  # three, so that the median and the mean of the per-sequence times differ
    frames_per_sequence=3,
    width=320,
    height=240,
    texels_per_m=24.0,
    num_boxes=2,
    seed=5,
    scene_name="tiny",
)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bench_scene")
    write_scene(root, SCENE)
    return root


class GroundTruthWatch:
    """Records, for every opening of a file named groundtruth.txt, how many batches had been localized."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.localized = 0
        self.reads: list[int] = []
        real_localize = Localizer.localize
        real_open, real_path_open = builtins.open, pathlib.Path.open

        def localize(loc, batch, refs):
            out = real_localize(loc, batch, refs)
            self.localized += 1
            return out

        def watch(path) -> None:
            if Path(str(path)).name == "groundtruth.txt":
                self.reads.append(self.localized)

        def open_(file, *a, **k):
            if isinstance(file, (str, Path)):
                watch(file)
            return real_open(file, *a, **k)

        def path_open(self_path, *a, **k):
            watch(self_path)
            return real_path_open(self_path, *a, **k)

        monkeypatch.setattr(Localizer, "localize", localize)
        monkeypatch.setattr(builtins, "open", open_)
        monkeypatch.setattr(pathlib.Path, "open", path_open)  # read_text goes through Path.open


@pytest.fixture(scope="module")
def bench_run(scene_dir, tmp_path_factory) -> tuple[Path, list[int], int, dict]:
    """One in-process ``marloc bench`` run: (out dir, localized-batch counts at each ground-truth read,
    batches localized, the summary printed on stdout)."""
    out = tmp_path_factory.mktemp("bench_out")
    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(stdout):
        watch = GroundTruthWatch(mp)
        rc = main(["bench", str(scene_dir), "--out", str(out), "--config", "sift", "--set", SMALL, "--no-progress"])
        reads, localized = list(watch.reads), watch.localized
    assert rc == 0
    return out, reads, localized, json.loads(stdout.getvalue())


def test_bench_writes_poses_metrics_and_plot(bench_run, scene_dir) -> None:
    out, _, localized, _ = bench_run
    assert localized == SCENE.num_sequences
    for name in ("poses.txt", "metrics.json", "recall.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert (out / "recall.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = json.loads((out / "metrics.json").read_text())
    for k in SCORE_KEYS:
        assert k in m, k
    assert m["scene"] == "tiny" and m["frames"] == SCENE.num_sequences * SCENE.frames_per_sequence
    cfg = load_config("sift", json.loads(SMALL))
    assert m["config_hash"] == cfg.config_hash() and m["config"] == cfg.to_dict() and m["config_name"] == "sift"
    assert set(m["seconds_per_sequence"]) == {"tiny/q00", "tiny/q01", "tiny/q02"}
    assert "total" in m["seconds_per_stage_median"] and "pnp" in m["seconds_per_stage_median"]
    assert len(m["per_sequence"]) == SCENE.num_sequences
    # the synthetic lateral scene is easy: most frames within (10 cm, 1 deg)
    assert m["pct_localized"] >= 75.0 and m["recall_10cm_1deg"] >= 0.75, m
    # poses.txt: the documented result format, claimed frames only, in query order
    preds = read_results(out / "poses.txt")
    assert len(preds) == m["localized"]
    lines = [ln.split() for ln in (out / "poses.txt").read_text().splitlines() if not ln.startswith("#")]
    assert all(len(s) == 10 for s in lines)
    queries = json.loads((scene_dir / "queries.json").read_text())
    order = [(q["id"], f["image"]) for q in queries["queries"] for f in q["frames"]]
    assert [tuple(s[:2]) for s in lines] == [k for k in order if k in preds]


def test_bench_writes_frames_jsonl(bench_run, scene_dir) -> None:
    """frames.jsonl: one object per query frame (claimed or not), in query order, with the stated 68 % radii of
    the claimed frames (null for the others) and the same status / inliers as poses.txt."""
    out = bench_run[0]
    recs = [json.loads(ln) for ln in (out / "frames.jsonl").read_text().splitlines()]
    queries = json.loads((scene_dir / "queries.json").read_text())
    order = [(q["id"], f["image"]) for q in queries["queries"] for f in q["frames"]]
    assert [(r["query_id"], r["image"]) for r in recs] == order
    keys = {"query_id", "image", "status", "num_inliers", "accuracy_position_m", "accuracy_orientation_deg"}
    assert all(set(r) == keys for r in recs)
    preds = read_results(out / "poses.txt")
    claimed = [r for r in recs if r["status"] in ("localized", "propagated")]
    assert {(r["query_id"], r["image"]) for r in claimed} == set(preds) and claimed
    for r in recs:
        if r["status"] in ("localized", "propagated"):
            assert r["accuracy_position_m"] > 0 and r["accuracy_orientation_deg"] > 0, r
            assert r["num_inliers"] == preds[(r["query_id"], r["image"])][1]
        else:
            assert r["accuracy_position_m"] is None and r["accuracy_orientation_deg"] is None, r


def test_score_py_accepts_poses_and_agrees_with_metrics(bench_run, scene_dir) -> None:
    out, _, _, _ = bench_run
    proc = subprocess.run(
        [sys.executable, str(SCORE_PY), str(out / "poses.txt"), str(scene_dir / "groundtruth.txt"),
         str(scene_dir / "queries.json"), "--json"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    theirs = json.loads(proc.stdout)
    assert list(theirs) == list(SCORE_KEYS)
    ours = round_like_score(json.loads((out / "metrics.json").read_text()))
    # metrics.json is computed from full-precision poses, score.py from the 6-decimal file
    unit = {"pct_localized": 0.01, "median_t_cm_localized": 0.01, "median_r_deg_localized": 0.001}
    for k in SCORE_KEYS:
        a, b = ours[k], theirs[k]
        if isinstance(b, float):
            assert abs(a - b) <= unit.get(k, 0.001) + 1e-12, (k, a, b)
        else:
            assert a == b, (k, a, b)


def test_ground_truth_is_read_only_after_all_sequences_ran(bench_run) -> None:
    _, reads, localized, _ = bench_run
    assert reads, "metrics need groundtruth.txt: it must have been read"
    assert all(n == localized for n in reads), reads


def test_printed_summary_matches_metrics(bench_run) -> None:
    out, _, _, summary = bench_run
    m = json.loads((out / "metrics.json").read_text())
    assert summary["out"] == str(out)
    # the median over sequences, as in metrics.json (it used to print the mean under this name)
    assert summary["seconds_per_sequence_median"] == pytest.approx(m["seconds_per_sequence_median"], rel=1e-9)
    assert summary["seconds_per_sequence_median"] == pytest.approx(
        float(np.median(list(m["seconds_per_sequence"].values()))), abs=1e-3
    )
    for k in ("pct_localized", "median_t_cm_localized", "recall_10cm_1deg", "precision_50cm_5deg"):
        assert summary[k] == m[k], k


def test_bench_without_ground_truth(scene_dir, tmp_path) -> None:
    scene = tmp_path / "nogt"
    # the same scene without groundtruth.txt (everything else linked)
    scene.mkdir()
    for p in scene_dir.iterdir():
        if p.name == "groundtruth.txt":
            continue
        (scene / p.name).symlink_to(p, target_is_directory=p.is_dir())
    out = tmp_path / "out"
    rc = main(["bench", str(scene), "--out", str(out), "--config", "sift", "--set", SMALL, "--limit", "1",
               "--no-progress"])
    assert rc == 0
    assert (out / "poses.txt").is_file()
    preds = read_results(out / "poses.txt")
    assert preds and all(qid == "tiny/q00" for qid, _ in preds)
    m = json.loads((out / "metrics.json").read_text())
    assert not (set(SCORE_KEYS) - {"scene"}) & set(m), sorted(m)  # no score keys without ground truth
    assert m["sequences"] == 1 and m["config_hash"]
    assert not (out / "recall.png").exists()


def test_bench_reference_variant(scene_dir, tmp_path, monkeypatch) -> None:
    """``--references V``: the localizer gets references.V.txt's poses with reference_sigmas.V.txt's sigmas (and
    references.txt is never opened); a missing variant is refused; without it a scene's references state nothing
    unless the scene's reference_sigmas.txt does."""
    from service.geometry import Rigid3
    from service.localization.io.scene import read_pose_file

    scene = tmp_path / "variant"
    scene.mkdir()
    for p in scene_dir.iterdir():
        (scene / p.name).symlink_to(p, target_is_directory=p.is_dir())
    exact = read_pose_file(scene_dir / "references.txt")
    shift = Rigid3.from_qt([1.0, 0.0, 0.0, 0.0], [0.2, 0.0, 0.0])  # every camera 0.2 m along its own x
    (scene / "references.moved.txt").write_text(
        "".join(f"{n} {' '.join(f'{v:.12g}' for v in (shift @ T).to_qt7())}\n" for n, T in exact.items())
    )
    (scene / "reference_sigmas.moved.txt").write_text("".join(f"{n} 0.25 1.5 cap{i}\n" for i, n in enumerate(exact)))
    seen: list[list] = []
    opened: list[str] = []
    real_localize, real_path_open = Localizer.localize, pathlib.Path.open

    def localize(loc, batch, refs):
        seen.append(list(refs))
        return real_localize(loc, batch, refs)

    def path_open(self_path, *a, **k):
        opened.append(Path(str(self_path)).name)
        return real_path_open(self_path, *a, **k)

    monkeypatch.setattr(Localizer, "localize", localize)
    monkeypatch.setattr(pathlib.Path, "open", path_open)
    out = tmp_path / "out"
    argv = ["bench", str(scene), "--out", str(out), "--config", "sift", "--set", SMALL, "--limit", "1", "--no-progress"]
    assert main([*argv, "--references", "moved"]) == 0
    assert "references.txt" not in opened and "references.moved.txt" in opened
    refs = {v.ref_id: v for v in seen[-1]}
    assert set(refs) == set(exact)
    for n, v in refs.items():
        assert np.allclose(v.cam_from_world.t, (shift @ exact[n]).t, atol=1e-9)
        assert np.allclose(v.position_sigma_m, 0.25) and np.allclose(v.orientation_sigma_deg, 1.5)
    assert sorted(v.capture_id for v in refs.values()) == [f"cap{i}" for i in range(len(exact))]
    m = json.loads((out / "metrics.json").read_text())
    assert m["references_variant"] == "moved" and m["references_with_stated_sigma"] == len(exact)
    assert main([*argv]) == 0
    assert all(v.position_sigma_m is None for v in seen[-1])  # the scene states nothing: exact, as before
    defaults = '{"scene": {"position_sigma_m": 0.05, "orientation_sigma_deg": null}}'
    assert main([*argv, "--reference-sigma-defaults", defaults]) == 0
    assert all(np.allclose(v.position_sigma_m, 0.05) and v.orientation_sigma_deg is None for v in seen[-1])
    assert main([*argv, "--references", "absent"]) == 2


def test_console_script_is_installed() -> None:
    assert MARLOC.exists()
    proc = subprocess.run([str(MARLOC), "bench", "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "scene_dir" in proc.stdout and "--config" in proc.stdout


def test_bench_rejects_missing_scene(tmp_path, capsys) -> None:
    assert main(["bench", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "no such scene folder" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ Map-Free


def test_mapfree_scene_writes_submission(tmp_path) -> None:
    cfg = SyntheticConfig(
        motion="lateral", num_references=2, num_sequences=1, frames_per_sequence=4, width=320, height=240,
        texels_per_m=24.0, num_boxes=2, seed=6,
    )
    syn = generate_scene(cfg)
    seq = syn.sequences[0]
    refs = [MapFreeFrame(syn.camera, p, syn.image(n)) for n, p in syn.references.items()]
    queries = [MapFreeFrame(syn.camera, p, syn.image(n)) for n, p in zip(seq.images, seq.cam_from_world, strict=True)]
    root = write_mapfree_scene(tmp_path / "s00007", refs, queries)
    out = tmp_path / "out"
    rc = main(["bench", str(root), "--out", str(out), "--config", "sift", "--set", SMALL, "--no-progress"])
    assert rc == 0
    sub = out / "pose_s00007.txt"
    assert sub.is_file()
    for line in sub.read_text().splitlines():
        assert len(line.split(" ")) == 9 and line.startswith("seq1/frame_")
    est = read_mapfree_submission(sub)
    gt = load_mapfree_groundtruth(root)
    assert gt is not None and est and set(est) <= set(gt)
    for name, (pose, conf) in est.items():
        dt, dr = pose_errors(pose, gt[name])
        assert dt < 0.10 and dr < 1.0, (name, dt, dr)  # in the Map-Free world (the first reference camera)
        assert conf >= 0 and np.isfinite(conf)
    assert len(est) >= 3
    m = json.loads((out / "metrics.json").read_text())
    assert m["frames"] == 4 and m["recall_10cm_1deg"] >= 0.75
    assert (out / "poses.txt").is_file() and (out / "recall.png").is_file()
