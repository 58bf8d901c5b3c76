"""bench/calib_batch.py: the batch-common / per-frame split and the factors a scene alone accepts, on records whose
answers are known."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))
try:
    import calib_batch
finally:
    sys.path.pop(0)

from service.localization.uncertainty import radius  # noqa: E402


def _records(t: np.ndarray, r_deg: np.ndarray, sigma_m: float, sigma_rad: float) -> list[dict]:
    cov = np.diag([sigma_rad**2] * 3 + [sigma_m**2] * 3).tolist()
    return [
        {
            "query_id": f"s/q{i % 2}",
            "cov": cov,
            "ref_cov": None,
            "t_err_m": abs(float(a)),
            "r_err_deg": float(b),
            "status": "localized",
            "dt_world": [float(a), 0.0, 0.0],
            "dr_world": [0.0, 0.0, float(np.radians(b))],
        }
        for i, (a, b) in enumerate(zip(t, r_deg, strict=True))
    ]


def test_accepted_factors_are_those_with_coverage_and_sharpness_in_bounds() -> None:
    # Errors uniform on (0, 2 r68]: coverage at factor k is k / 2, sharpness k / 1.36 -> k in [1.2, 1.6].
    s_m, s_rad = 0.01, np.radians(0.1)
    u = (np.arange(100) + 0.5) / 100
    r0_m, r0_deg = radius(np.eye(3) * s_m**2), np.degrees(radius(np.eye(3) * s_rad**2))
    run = {"records": _records(2 * r0_m * u, 3 * r0_deg * u, s_m, s_rad)}
    got = calib_batch.accepted_range(calib_batch.scene_arrays(run))
    assert got["position"] == [1.2, 1.6]
    # rotation errors uniform on (0, 3 r68]: coverage k / 3 in [0.6, 0.8] -> k in [1.8, 2.4]; sharpness k / 2.04
    assert got["rotation"] == [1.8, 2.4]


def test_batch_split_separates_a_common_offset_from_the_scatter() -> None:
    # batch q0: every frame 5 cm off (no scatter); batch q1: +-1 cm about zero
    t = np.array([0.05, 0.01, 0.05, -0.01, 0.05, 0.01, 0.05, -0.01])
    recs = _records(t, np.zeros(len(t)), 0.01, 0.001)
    split = calib_batch.batch_split({"records": recs})
    assert split["batches"] == 2
    assert np.isclose(split["common_m"], 0.025)  # median of 0.05 and 0.0
    assert np.isclose(split["scatter_m"], 0.005)  # median of 0.0 and 0.01
