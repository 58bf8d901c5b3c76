"""Feature backends by name. ``get_backend(name, overrides)`` builds one with its strict config."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .base import FeatureBackend

_FACTORIES: dict[str, Callable[[dict[str, Any] | None], FeatureBackend]] = {}


def register_backend(name: str, factory: Callable[[dict[str, Any] | None], FeatureBackend]) -> None:
    _FACTORIES[name] = factory


def available_backends() -> list[str]:
    _load_builtin()
    return sorted(_FACTORIES)


def get_backend(name: str, overrides: dict[str, Any] | None = None) -> FeatureBackend:
    """Backend ``name`` (``sift``, ``xfeat``, ``aliked``) with its config merged with ``overrides``."""
    _load_builtin()
    if name not in _FACTORIES:
        raise ValueError(f"unknown feature backend {name!r}; available: {sorted(_FACTORIES)}")
    return _FACTORIES[name](overrides)


def _load_builtin() -> None:
    if _FACTORIES:
        return
    from . import sift  # lazy: a backend's module is loaded when a backend is first asked for

    register_backend("sift", sift.SiftBackend.create)
    try:  # ONNX backends (need the shipped models/)
        from . import xfeat  # lazy: the ONNX backends load onnxruntime and need the shipped models/

        register_backend("xfeat", xfeat.XFeatBackend.create)
    except ImportError:
        pass
    try:
        from . import aliked  # lazy: the ONNX backends load onnxruntime and need the shipped models/

        register_backend("aliked", aliked.AlikedBackend.create)
    except ImportError:
        pass
