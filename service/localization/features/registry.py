"""Feature backends by name. ``get_backend(name, overrides)`` builds one with its strict config.

A backend registers itself: its module calls :func:`register_backend` at import. The backends of this package
are its modules named after them (``features/<name>.py`` registers ``<name>``); the registry knows their names
without importing them (:func:`backend_names`, what ``FeaturesConfig.backend`` accepts) and imports one when it
is first asked for, so ``onnxruntime`` and the shipped models are loaded only for the backends that use them. A
backend whose module fails to import is never dropped in silence: asking for it raises
:class:`BackendUnavailable` naming it and the cause. A backend defined elsewhere (a test, a plugin) is known once
its module has called :func:`register_backend`.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from typing import Any

from .base import FeatureBackend

Factory = Callable[[dict[str, Any] | None], FeatureBackend]

_FACTORIES: dict[str, Factory] = {}
# Modules of this package that are not backends (the shared code backends build on).
_NOT_BACKENDS = frozenset({"base", "onnx_common", "registry"})


class BackendUnavailable(RuntimeError):
    """A known feature backend that cannot be built here (its module failed to import, or did not register)."""


def register_backend(name: str, factory: Factory) -> None:
    """Make backend ``name`` available: ``factory(overrides)`` builds it (called by the backend's own module)."""
    _FACTORIES[name] = factory


def _package_backends() -> list[str]:
    """Names of this package's backend modules (found on the package's ``__path__``, not imported)."""
    path = importlib.import_module(__package__ or "").__path__
    return [m.name for m in pkgutil.iter_modules(path) if m.name not in _NOT_BACKENDS and not m.ispkg]


def backend_names() -> list[str]:
    """Every known backend name: this package's backend modules and every registered backend (nothing imported)."""
    return sorted(set(_package_backends()) | set(_FACTORIES))


def _load(name: str) -> Factory:
    """The factory of backend ``name``, importing its module of this package first if it is not registered yet."""
    if name in _FACTORIES:
        return _FACTORIES[name]
    if name not in _package_backends():
        raise ValueError(f"unknown feature backend {name!r}; known: {backend_names()}")
    try:
        importlib.import_module(f"{__package__}.{name}")
    except ImportError as e:
        raise BackendUnavailable(f"feature backend {name!r} failed to import ({type(e).__name__}: {e})") from e
    if name not in _FACTORIES:
        raise BackendUnavailable(f"feature backend module {__package__}.{name} did not register {name!r}")
    return _FACTORIES[name]


def available_backends() -> list[str]:
    """The known backends that can be built here (their modules import); :func:`get_backend` says why another
    cannot."""
    out = []
    for name in backend_names():
        try:
            _load(name)
        except BackendUnavailable:
            continue
        out.append(name)
    return out


def get_backend(name: str, overrides: dict[str, Any] | None = None) -> FeatureBackend:
    """Backend ``name`` (``sift``, ``xfeat``, ``aliked``, or one registered elsewhere) with its config merged with
    ``overrides``. Raises ``ValueError`` for an unknown name, :class:`BackendUnavailable` for a known one whose
    module fails to import."""
    return _load(name)(overrides)
