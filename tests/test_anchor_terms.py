"""What the anchor error is made of (``evaluation/bench/with_use.anchor_terms``): the references' relative error as
two batches use it, and the localizations' own part, on poses whose errors are known by construction."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from evaluation.bench.reference_variants import anchor_repeatability
from evaluation.bench.with_use import anchor_terms
from service.geometry import Rigid3, rotvec_to_matrix
from service.localization.types import BatchResult, FrameResult, FrameStatus


@dataclass
class _Seq:
    query_id: str


def _qt7_line(name: str, T: Rigid3) -> str:
    return name + " " + " ".join(f"{x:.12f}" for x in T.to_qt7())


def _look(centre: np.ndarray) -> Rigid3:
    """cam_from_world of a camera at ``centre`` (world), axes along the world's."""
    return Rigid3(np.eye(3), -centre)


def _err(rotvec_deg: list[float], t: list[float]) -> Rigid3:
    """A world-frame error D (world_est_from_world_true)."""
    return Rigid3(rotvec_to_matrix(np.radians(rotvec_deg)), np.array(t, float))


def _case(tmp_path: Path, d_ref_a: Rigid3, d_ref_b: Rigid3, own_a: Rigid3, own_b: Rigid3):
    """Two sequences, one claimed frame each, 20 m apart; sequence a localized on reference ra only, b on rb; each
    frame's world error is its reference's error composed with its own (D = own · D_ref)."""
    c_fa, c_fb = np.array([0.0, 0, 0]), np.array([20.0, 0, 0])
    gt = {"fa": _look(c_fa), "fb": _look(c_fb)}
    truth = {"ra": _look(np.array([-5.0, 0, 0])), "rb": _look(np.array([25.0, 0, 0]))}
    (tmp_path / "groundtruth.txt").write_text("\n".join(_qt7_line(k, v) for k, v in gt.items()) + "\n")
    (tmp_path / "references.txt").write_text("\n".join(_qt7_line(k, v) for k, v in truth.items()) + "\n")
    used = {"ra": d_ref_a @ truth["ra"].inverse(), "rb": d_ref_b @ truth["rb"].inverse()}  # world_from_cam used
    results, frames = [], []
    for q, f, r, D in (("a", "fa", "ra", own_a @ d_ref_a), ("b", "fb", "rb", own_b @ d_ref_b)):
        W_est = D @ gt[f].inverse()
        results.append(
            BatchResult(
                frames=[FrameResult(f, FrameStatus.LOCALIZED, cam_from_world=W_est.inverse())],
                world_from_device=None,
                status="localized",
                references_used={r: 50},
            )
        )
        frames.append({"query_id": q, "W_est": W_est, "W_gt": gt[f].inverse()})
    terms = anchor_terms([_Seq("a"), _Seq("b")], results, {"a": used, "b": used}, tmp_path)
    return terms, float(anchor_repeatability(frames)[0])


def test_a_rigid_carry_is_all_references(tmp_path: Path) -> None:
    """Frames carried rigidly by their references' errors: the move is the references' relative error."""
    terms, move = _case(
        tmp_path, _err([0, 0, 0.5], [0.3, 0, 0]), _err([0, 0, -0.5], [0, 0.2, 0]), Rigid3.identity(), Rigid3.identity()
    )
    assert terms["pairs"] == 1
    assert terms["move_median_m"] == pytest.approx(move, abs=1e-9)
    assert terms["own_median_m"] < 1e-9
    assert terms["references_relative_median_m"] == pytest.approx(move, rel=1e-3)  # first order in the errors
    assert terms["share_references_dominate"] == 1.0


def test_exact_references_leave_the_localizations_own(tmp_path: Path) -> None:
    """Exact references: the move is the localizations' own error, none of it the references'."""
    terms, move = _case(
        tmp_path,
        Rigid3.identity(),
        Rigid3.identity(),
        _err([0.1, 0, 0], [0.05, 0, 0]),
        _err([0, 0.2, 0], [0, 0, -0.04]),
    )
    assert terms["references_relative_median_m"] < 1e-9
    assert terms["own_median_m"] == pytest.approx(move, rel=1e-3)
    assert terms["share_references_dominate"] == 0.0


def test_a_common_reference_error_does_not_move_content(tmp_path: Path) -> None:
    """Both references off by the same rigid error (one capture's common offset): content stays put."""
    d = _err([0.3, -0.2, 0.4], [0.5, -0.4, 0.2])
    terms, move = _case(tmp_path, d, d, Rigid3.identity(), Rigid3.identity())
    assert move < 1e-9 and terms["references_relative_median_m"] < 1e-9 and terms["own_median_m"] < 1e-9
