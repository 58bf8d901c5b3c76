"""Neighbour selection: the paper's Algorithm 1 (half vs full angle, earlier fallback) and ``multi``."""

from __future__ import annotations

import numpy as np
import pytest

from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.neighbours import NeighbourConfig, relative_rotation_deg, select_neighbours

STEP = 0.125  # exact in binary: baselines compare exactly with thresholds
PAPER = NeighbourConfig(method="paper", t_min_m=0.3, theta_min_deg=10.0)


def pose(x: float, yaw_deg: float = 0.0, y: float = 0.0) -> Rigid3:
    """device_from_cam with the camera centre at (x, y, 0) rotated by yaw about the camera's y axis."""
    return Rigid3(rotvec_to_matrix([0.0, np.radians(yaw_deg), 0.0]), [x, y, 0.0])


def in_random_device_frame(poses: list[Rigid3], seed: int = 0) -> list[Rigid3]:
    """The same relative motion expressed in another device frame (selection must not depend on it)."""
    rng = np.random.default_rng(seed)
    D = Rigid3(rotvec_to_matrix(rng.normal(size=3)), rng.normal(0, 10, 3))
    return [D @ p for p in poses]


def test_relative_rotation_definitions() -> None:
    rel = pose(0.0, 15.0)
    assert abs(relative_rotation_deg(rel, "full") - 15.0) < 1e-9
    assert abs(relative_rotation_deg(rel, "paper_half") - 7.5) < 1e-9
    assert relative_rotation_deg(Rigid3.identity(), "paper_half") == pytest.approx(0.0, abs=1e-9)


def test_paper_first_later_frame_by_translation() -> None:
    poses = [pose(0.0), pose(0.1), pose(0.35), pose(0.7), pose(1.1)]
    nb = select_neighbours(poses, PAPER)
    # the *first* later qualifying frame, not the widest
    assert nb[0] == [2]
    assert nb[1] == [3]  # 0.25 m to frame 2 is not enough, 0.6 m to frame 3 is
    assert nb[2] == [3]
    assert nb[3] == [4]
    assert select_neighbours(in_random_device_frame(poses), PAPER) == nb


def test_paper_threshold_is_inclusive() -> None:
    poses = [pose(0.0), pose(0.5)]
    assert select_neighbours(poses, NeighbourConfig(method="paper", t_min_m=0.5))[0] == [1]
    assert select_neighbours(poses, NeighbourConfig(method="paper", t_min_m=0.5000001, fallback_earlier=False))[
        0
    ] == []


def test_paper_rotation_half_vs_full_angle() -> None:
    # frame 1: 15 degrees of rotation, 5 cm of translation; frame 2: enough translation
    poses = [pose(0.0), pose(0.05, 15.0), pose(0.5, 15.0)]
    half = select_neighbours(poses, NeighbourConfig(method="paper", angle_definition="paper_half"))
    full = select_neighbours(poses, NeighbourConfig(method="paper", angle_definition="full"))
    assert half[0] == [2]  # atan2(|q_xyz|, |q_w|) = 7.5 deg < 10: frame 1 does not qualify
    assert full[0] == [1]  # the real angle, 15 deg >= 10: frame 1 qualifies
    # 25 degrees qualifies in both definitions (half = 12.5)
    poses[1] = pose(0.05, 25.0)
    assert select_neighbours(poses, NeighbourConfig(method="paper", angle_definition="paper_half"))[0] == [1]
    # OR: rotation alone qualifies even with no translation at all
    rot_only = [pose(0.0), pose(0.0, 12.0)]
    assert select_neighbours(rot_only, NeighbourConfig(method="paper", angle_definition="full"))[0] == [1]
    assert select_neighbours(in_random_device_frame(poses), NeighbourConfig(method="paper")) == select_neighbours(
        poses, NeighbourConfig(method="paper")
    )


def test_paper_fallback_to_nearest_earlier_frame_at_the_end() -> None:
    poses = [pose(0.0), pose(0.5), pose(0.6), pose(0.7)]
    nb = select_neighbours(poses, PAPER)
    assert nb[0] == [1]
    assert nb[1] == [0]  # 0.1 and 0.2 m to the later frames: back to frame 0
    # frame 2: nothing later qualifies (0.1 m), earlier: frame 1 (0.1 m) no, frame 0 (0.6 m) yes
    assert nb[2] == [0]
    # the last frame: nearest earlier *qualifying* frame
    assert nb[3] == [0]
    poses2 = [pose(0.0), pose(0.5), pose(1.0), pose(1.1)]
    assert select_neighbours(poses2, PAPER)[3] == [1]  # 1.0 m back to frame 1 is nearer than frame 0
    no_fb = select_neighbours(poses, PAPER.merged({"fallback_earlier": False}))
    assert no_fb[1] == [] and no_fb[2] == [] and no_fb[3] == []
    assert no_fb[0] == [1]


def test_single_frame_and_static_batch() -> None:
    assert select_neighbours([pose(0.0)], PAPER) == [[]]
    assert select_neighbours([pose(0.0)], NeighbourConfig()) == [[]]
    static = [pose(0.0)] * 4
    assert select_neighbours(static, PAPER) == [[]] * 4


def test_multi_is_the_default_and_picks_spread_baselines() -> None:
    assert NeighbourConfig().method == "multi"
    poses = [pose(STEP * i) for i in range(11)]  # 0 .. 1.25 m in exact 12.5 cm steps
    cfg = NeighbourConfig(t_min_m=3 * STEP, max_neighbours=3)
    nb = select_neighbours(poses, cfg)
    centres = np.array([p.t for p in poses])
    for i, js in enumerate(nb):
        base = [np.linalg.norm(centres[j] - centres[i]) for j in js]
        assert 1 <= len(js) <= 3 and i not in js and len(set(js)) == len(js)
        assert min(base) >= 3 * STEP
        # widest first
        assert base == sorted(base, reverse=True)
        cands = [j for j in range(11) if abs(j - i) >= 3]
        assert base[0] == pytest.approx(max(np.linalg.norm(centres[j] - centres[i]) for j in cands))
        assert len(js) == min(3, len(cands))
    assert nb[0] == [10, 6, 3]  # widest, middle, narrowest of the 8 qualifying frames
    # earlier frames count as well as later ones
    assert nb[10] == [0, 4, 7]
    assert any(j < 5 for j in nb[5]) and all(abs(j - 5) >= 3 for j in nb[5])
    # the same in another device frame (threshold off the grid, frames without baseline ties)
    off = cfg.merged({"t_min_m": 2.5 * STEP})
    moved = select_neighbours(in_random_device_frame(poses, 3), off)
    assert [moved[i] for i in (0, 1, 9, 10)] == [nb[i] for i in (0, 1, 9, 10)]


def test_multi_limits() -> None:
    poses = [pose(STEP * i) for i in range(11)]
    one = select_neighbours(poses, NeighbourConfig(t_min_m=3 * STEP, max_neighbours=1))
    assert one[0] == [10] and one[10] == [0]
    capped = select_neighbours(
        poses, NeighbourConfig(t_min_m=3 * STEP, max_neighbours=5, max_baseline_m=5.5 * STEP)
    )
    assert capped[0] == [5, 4, 3]  # only 3 .. 5 steps qualify
    assert all(all(abs(i - j) <= 5 for j in js) for i, js in enumerate(capped))
    few = select_neighbours([pose(0.0), pose(0.4), pose(0.45)], NeighbourConfig(t_min_m=0.3, max_neighbours=3))
    assert few == [[2, 1], [0], [0]]


def test_multi_gives_nothing_for_pure_rotation() -> None:
    # large rotations, (almost) no translation: no parallax, no neighbour (rotation does not qualify in multi)
    rng = np.random.default_rng(1)
    poses = [
        Rigid3(rotvec_to_matrix(rng.normal(0, 0.3, 3)), rng.normal(0, 0.003, 3)) for _ in range(10)
    ]
    assert select_neighbours(poses, NeighbourConfig()) == [[]] * 10
    assert select_neighbours(poses, NeighbourConfig(max_neighbours=5)) == [[]] * 10
    # whereas the paper's OR rule takes the rotation as a neighbour
    paper = select_neighbours(poses, NeighbourConfig(method="paper", angle_definition="full"))
    assert sum(len(x) for x in paper) > 0
