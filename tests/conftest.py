"""Shared fixtures: ``store_spec`` -- the store contract suite's backends (see tests/_store_backends.py)."""

from _store_backends import store_spec  # noqa: F401
