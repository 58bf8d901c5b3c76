"""Shared fixtures and marks: ``store_spec`` -- the store contract suite's backends (see tests/_store_backends.py);
``default_runs`` -- the default config's run of each dev scene, shared by the session;
``@pytest.mark.shared_data[(scene, ...)]`` -- the test needs ``../shared/data`` (skip on a laptop, fail in CI:
tests/_infra.py)."""

import ast
import sys
import threading

import pytest
from _infra import shared_data
from _store_backends import store_spec  # noqa: F401

if sys.version_info < (3, 11, 8) and not getattr(ast.parse, "_marloc_serialized", False):
    # CPython 3.11.0-3.11.7 keeps the AST constructor's recursion counter in interpreter-global state; a thread
    # switch inside ast.parse (the GIL is released when a collection runs during it) lets a second thread's
    # ast.parse corrupt the first one's count, which then fails with ``SystemError: AST constructor recursion
    # depth mismatch`` (python/cpython#106905, fixed in 3.11.8 by #113035). Here the threads that parse are
    # pytest rendering a failure (it parses the test's source) and a live server's threads logging a
    # traceback (3.11's traceback module parses each line for its carets): the race crashed a CI run with an
    # INTERNALERROR instead of reporting the failing test. One lock around ast.parse serialises them; it does
    # not change what any parse returns. (Re-entrant: a parse may run inside another on the same thread.)
    _parse, _parse_lock = ast.parse, threading.RLock()

    def _serialized_parse(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        with _parse_lock:
            return _parse(*args, **kwargs)

    _serialized_parse._marloc_serialized = True  # type: ignore[attr-defined]
    ast.parse = _serialized_parse


@pytest.fixture(scope="session")
def default_runs(tmp_path_factory):
    """The default config's run of each dev scene, once per session (tests/_scene_runs.py)."""
    from _scene_runs import DefaultRuns  # the pipeline is imported only by the sessions that use it

    return DefaultRuns(tmp_path_factory)


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("shared_data"):
        shared_data(*mark.args)
