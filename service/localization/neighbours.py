"""Neighbour selection inside a batch: which frames frame i is triangulated with.

Options (``NeighbourConfig.method``):

- ``paper``: the MARLoc paper's Algorithm 1 — the *first later* frame whose relative translation is at least
  ``t_min_m`` **or** whose relative rotation is at least ``theta_min_deg``. The paper computes the rotation as
  ``atan2(‖q_xyz‖, |q_w|)``, which is *half* the rotation angle; ``angle_definition="paper_half"`` reproduces that,
  ``"full"`` uses the real rotation angle. When no later frame qualifies (the end of a batch) and
  ``fallback_earlier`` is set, the *nearest earlier* qualifying frame is used instead (documented deviation; the
  paper leaves such frames without an estimate).
- ``multi`` (default): up to ``max_neighbours`` frames, earlier or later, whose *baseline* is at least
  ``t_min_m`` (rotation alone gives no parallax, so it does not qualify a neighbour here), spread over the range of
  available baselines (widest first). Triangulating against several frames and keeping the widest-angle
  triangulation per keypoint is what makes forward motion (driving) work.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
from pydantic import Field

from ..geometry import Rigid3, matrix_to_quat_wxyz, rotation_angle_deg
from .config import StageConfig


class NeighbourConfig(StageConfig):
    """Neighbour selection.

    Attributes:
        method: ``paper`` (Algorithm 1) or ``multi`` (several frames with enough baseline).
        t_min_m: minimum relative translation (metres).
        theta_min_deg: minimum relative rotation (degrees) — only used by ``paper``.
        angle_definition: ``paper_half`` = atan2(‖q_xyz‖, |q_w|) (half the rotation angle, as in the paper)
            or ``full`` = the rotation angle.
        fallback_earlier: ``paper`` only: use the nearest earlier qualifying frame at the end of a batch.
        max_neighbours: ``multi`` only: at most this many neighbours per frame.
        max_baseline_m: ``multi`` only: ignore frames farther than this (0 = no limit).
    """

    method: Literal["paper", "multi"] = "multi"
    t_min_m: float = Field(0.3, ge=0)
    theta_min_deg: float = Field(10.0, ge=0)
    angle_definition: Literal["paper_half", "full"] = "paper_half"
    fallback_earlier: bool = True
    max_neighbours: int = Field(3, ge=1)
    max_baseline_m: float = Field(0.0, ge=0)


def relative_rotation_deg(a_from_b: Rigid3, definition: str) -> float:
    """Relative rotation of a transform: the full angle, or the paper's atan2(‖q_xyz‖, |q_w|) (half angle)."""
    if definition == "full":
        return rotation_angle_deg(a_from_b.R)
    q = matrix_to_quat_wxyz(a_from_b.R)
    return float(np.degrees(np.arctan2(np.linalg.norm(q[1:]), abs(q[0]))))


def select_neighbours(device_from_cams: Sequence[Rigid3], config: NeighbourConfig) -> list[list[int]]:
    """Neighbours of every frame.

    Args:
        device_from_cams: per frame (in batch order), its camera-to-device pose.
        config: the selection rule.

    Returns:
        For each frame, the indices of its neighbours (empty: no neighbour), best first.
    """
    n = len(device_from_cams)
    centres = np.array([T.t for T in device_from_cams]).reshape(n, 3)
    out: list[list[int]] = []
    for i in range(n):
        if config.method == "paper":
            out.append(_paper_neighbour(i, device_from_cams, centres, config))
        else:
            out.append(_multi_neighbours(i, centres, config))
    return out


def _qualifies(i: int, j: int, poses: Sequence[Rigid3], centres: np.ndarray, cfg: NeighbourConfig) -> bool:
    t = float(np.linalg.norm(centres[j] - centres[i]))
    if t >= cfg.t_min_m:
        return True
    rel = poses[i].inverse() @ poses[j]
    return relative_rotation_deg(rel, cfg.angle_definition) >= cfg.theta_min_deg


def _paper_neighbour(i: int, poses: Sequence[Rigid3], centres: np.ndarray, cfg: NeighbourConfig) -> list[int]:
    for j in range(i + 1, len(poses)):
        if _qualifies(i, j, poses, centres, cfg):
            return [j]
    if cfg.fallback_earlier:
        for j in range(i - 1, -1, -1):
            if _qualifies(i, j, poses, centres, cfg):
                return [j]
    return []


def _multi_neighbours(i: int, centres: np.ndarray, cfg: NeighbourConfig) -> list[int]:
    base = np.linalg.norm(centres - centres[i], axis=1)
    ok = base >= max(cfg.t_min_m, 1e-9)
    ok[i] = False
    if cfg.max_baseline_m > 0:
        ok &= base <= cfg.max_baseline_m
    cand = np.flatnonzero(ok)
    if len(cand) == 0:
        return []
    cand = cand[np.argsort(-base[cand], kind="stable")]  # widest first
    m = min(cfg.max_neighbours, len(cand))
    picks = np.unique(np.round(np.linspace(0, len(cand) - 1, m)).astype(int))
    return [int(j) for j in cand[picks]]
