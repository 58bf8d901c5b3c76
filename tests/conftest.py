"""Shared fixtures and marks: ``store_spec`` -- the store contract suite's backends (see tests/_store_backends.py);
``default_runs`` -- the default config's run of each dev scene, shared by the session;
``@pytest.mark.shared_data[(scene, ...)]`` -- the test needs ``../shared/data`` (skip on a laptop, fail in CI:
tests/_infra.py)."""

import pytest
from _infra import shared_data
from _store_backends import store_spec  # noqa: F401


@pytest.fixture(scope="session")
def default_runs(tmp_path_factory):
    """The default config's run of each dev scene, once per session (tests/_scene_runs.py)."""
    from _scene_runs import DefaultRuns  # the pipeline is imported only by the sessions that use it

    return DefaultRuns(tmp_path_factory)


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("shared_data"):
        shared_data(*mark.args)
