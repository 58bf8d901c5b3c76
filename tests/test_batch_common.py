"""The batch-common term (service/localization/batch/common.py): the sub-solutions' scatter beyond their own
covariances, as a method-of-moments between-groups covariance (geometry only, no data)."""

from __future__ import annotations

import numpy as np

from service.localization.batch.common import add_common, between_groups


def _draws(rng: np.random.Generator, K: int, E: np.ndarray, B: np.ndarray) -> list[np.ndarray]:
    """K offsets, each with its own noise ``E`` plus an unmodelled error ``B`` (both (6, 6))."""
    return list(rng.multivariate_normal(np.zeros(6), E + B, size=K))


def test_scatter_beyond_own_noise_is_recovered() -> None:
    """Sub-solutions scattering by E + B, stating E: the term recovers B (diagonal within 15 % at K = 4000)."""
    rng = np.random.default_rng(1)
    E = np.diag([1e-6] * 3 + [1e-4] * 3)
    B = np.diag([4e-6, 1e-6, 1e-6, 9e-4, 4e-4, 1e-4])
    got = between_groups(_draws(rng, 4000, E, B), [E] * 4000)
    assert got is not None
    np.testing.assert_allclose(np.diag(got), np.diag(B), rtol=0.15)


def test_scatter_explained_by_own_noise_adds_little() -> None:
    """Sub-solutions that scatter only by their stated noise: the excess is a small fraction of it."""
    rng = np.random.default_rng(2)
    E = np.diag([1e-6] * 3 + [1e-4] * 3)
    got = between_groups(_draws(rng, 4000, E, np.zeros((6, 6))), [E] * 4000)
    assert got is not None
    assert np.all(np.diag(got) <= 0.1 * np.diag(E))


def test_one_sub_solution_measures_nothing_and_leaves_covariances() -> None:
    """Fewer than two sub-solutions: no term, and add_common leaves the frames' covariances as they were."""
    assert between_groups([np.zeros(6)], [np.eye(6)]) is None
    covs = [np.eye(6), None]
    out = add_common(covs, {"frames": {"K": 1, "B": None, "cam": None}}, "frames", divide=False)
    assert out[0] is covs[0] and out[1] is None


def test_add_common_divides_by_the_number_of_sub_solutions() -> None:
    """The independent reading adds B / K, the common one B."""
    B = 4.0 * np.eye(6)
    measured = {"frames": {"K": 4, "B": B.tolist(), "cam": [B.tolist(), B.tolist()]}}
    covs = [np.eye(6), None]
    np.testing.assert_allclose(add_common(covs, measured, "frames", divide=True)[0], 2.0 * np.eye(6))
    np.testing.assert_allclose(add_common(covs, measured, "frames", divide=False)[0], 5.0 * np.eye(6))
    assert add_common(covs, measured, "frames", divide=True)[1] is None
