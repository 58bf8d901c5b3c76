"""Result file (query_id image qw qx qy qz tx ty tz num_inliers): write, read, score.py's rules."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.io.results import (
    HEADER,
    format_line,
    invalid_pose,
    predictions_from_batches,
    read_results,
    write_results,
)
from service.localization.types import BatchResult, FrameResult, FrameStatus


def _pose(i: int) -> Rigid3:
    return Rigid3(rotvec_to_matrix([0.1 * i, -0.2, 0.3 * i]), [i * 1.5, -2.25, 100.0 + i])


def test_roundtrip_keeps_query_id_verbatim_and_poses(tmp_path: Path) -> None:
    preds = {
        ("kitti00/q00", "image_0/000003.png"): (_pose(1), 120),
        ("kitti00/q00", "image_0/000004.png"): (_pose(2), 0),
        ("kitti00/q01", "image_0/000013.png"): (_pose(3), 7),
    }
    order = [
        ("kitti00/q01", "image_0/000013.png"),
        ("kitti00/q00", "image_0/000003.png"),
        ("x", "not-claimed"),
    ]
    p = write_results(tmp_path / "sub" / "pred.txt", preds, order=order)
    lines = p.read_text().splitlines()
    assert lines[0] == HEADER and lines[0].startswith("#")
    assert [ln.split()[:2] for ln in lines[1:]] == [
        ["kitti00/q01", "image_0/000013.png"],
        ["kitti00/q00", "image_0/000003.png"],
        ["kitti00/q00", "image_0/000004.png"],
    ]
    assert all(len(ln.split()) == 10 for ln in lines[1:])
    back = read_results(p)
    assert set(back) == set(preds)
    for k, (pose, n) in preds.items():
        got, m = back[k]
        assert m == n
        assert np.allclose(got.R, pose.R, atol=1e-9) and np.allclose(got.t, pose.t, atol=1e-6)
    # no header
    p2 = write_results(tmp_path / "p2.txt", preds, header=False)
    assert not p2.read_text().startswith("#") and read_results(p2).keys() == preds.keys()


def test_line_format_is_cam_from_world_wxyz() -> None:
    pose = Rigid3(rotvec_to_matrix([0, 0, np.pi / 2]), [1.0, 2.0, 3.0])
    s = format_line("s/q0", "a.png", pose, 42).split()
    q = np.array([float(v) for v in s[2:6]])
    assert np.allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-9)  # qw first, qw >= 0
    assert [float(v) for v in s[6:9]] == [1.0, 2.0, 3.0] and s[9] == "42"


def test_invalid_names_and_unusable_poses(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="whitespace"):
        format_line("q 0", "a.png", _pose(0), 1)
    with pytest.raises(ValueError):
        format_line("q0", "", _pose(0), 1)
    line = format_line("q0", "a.png", invalid_pose(), 3)
    assert "nan" in line
    p = tmp_path / "r.txt"
    p.write_text(line + "\nq0 b.png 0 0 0 0 1 2 3 4\n\n# comment\nq0 c.png 1 0 0 0 1 2 3\n")
    back = read_results(p)
    assert not np.isfinite(back[("q0", "a.png")][0].R).any() and back[("q0", "a.png")][1] == 3
    assert not np.isfinite(back[("q0", "b.png")][0].t).any()  # zero quaternion: a claim with no usable pose
    assert back[("q0", "c.png")][1] == 0  # 9 fields: num_inliers defaults to 0, like score.py ignores it


@pytest.mark.parametrize(
    "text, match",
    [
        ("q0 a.png 1 0 0 0 1 2 3 4\nq0 a.png 1 0 0 0 1 2 3 4\n", "duplicate"),
        ("q0 a.png 1 0 0 0 1 2\n", "at least 9"),
        ("q0 a.png 1 0 0 x 1 2 3 4\n", ":1:"),
    ],
)
def test_malformed_files_raise_with_line_number(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.txt"
    p.write_text(text)
    with pytest.raises(ValueError, match=match):
        read_results(p)


def test_predictions_from_batches_keeps_claims_only() -> None:
    frames = [
        FrameResult("a.png", FrameStatus.LOCALIZED, cam_from_world=_pose(1), num_inliers=55),
        FrameResult("b.png", FrameStatus.PROPAGATED, cam_from_world=_pose(2), num_inliers=0),
        FrameResult("c.png", FrameStatus.TOO_FEW_INLIERS, reason="3 < 12"),
    ]
    br = BatchResult(frames=frames, world_from_device=Rigid3.identity(), status="localized", query_id="s/q00")
    preds = predictions_from_batches([br])
    assert set(preds) == {("s/q00", "a.png"), ("s/q00", "b.png")}
    assert preds[("s/q00", "a.png")][1] == 55
    with pytest.raises(ValueError, match="query_id"):
        predictions_from_batches([BatchResult(frames=frames, world_from_device=None, status="x")])
    with pytest.raises(ValueError, match="twice"):
        predictions_from_batches([br, br])
