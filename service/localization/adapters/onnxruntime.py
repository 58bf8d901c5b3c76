"""The one module that talks to onnxruntime: model lookup, integrity check, sessions with explicit options.

Model files live in ``models/`` at the repository root (``Path(__file__).parents[3] / "models"``) or in
the folder named by the environment variable ``MARLOC_MODELS_DIR``. ``models/manifest.json`` lists every
file with its sha256; a file whose hash does not match is refused (:class:`ModelIntegrityError`) before
onnxruntime ever parses it.

Example::

    model = load_model("xfeat.onnx", OrtOptions(intra_op_threads=2))
    out = model.run({"image": img, "image_size": size, "top_k": np.array(2048), ...})
    out["keypoints"]  # (1, K, 2) float32
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

__all__ = [
    "MODELS_ENV",
    "ModelIntegrityError",
    "OnnxModel",
    "OrtOptions",
    "available_providers",
    "load_manifest",
    "load_model",
    "models_dir",
    "sha256_file",
]

log = logging.getLogger(__name__)

MODELS_ENV = "MARLOC_MODELS_DIR"
MANIFEST_NAME = "manifest.json"

_GRAPH_OPT = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}


class ModelIntegrityError(RuntimeError):
    """A model file is missing from the manifest, or its sha256 differs from the manifest's."""


@dataclass(frozen=True)
class OrtOptions:
    """Session options, all explicit.

    Attributes:
        intra_op_threads: threads inside one operator (the service default is small: the CPU is shared).
        inter_op_threads: threads across independent operators (only used by the parallel executor; 1 =
            sequential).
        graph_optimization: ``"disable"``, ``"basic"``, ``"extended"`` or ``"all"``.
        providers: execution providers in order of preference, e.g. ``("CUDAExecutionProvider",
            "CPUExecutionProvider")``. Unavailable ones are dropped with a warning; none available raises.
        deterministic: ask onnxruntime for deterministic kernels.
    """

    intra_op_threads: int = 2
    inter_op_threads: int = 1
    graph_optimization: str = "all"
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    deterministic: bool = True

    def __post_init__(self) -> None:
        if self.intra_op_threads < 0 or self.inter_op_threads < 0:
            raise ValueError("thread counts must be >= 0 (0 = onnxruntime's default)")
        if self.graph_optimization not in _GRAPH_OPT:
            raise ValueError(f"graph_optimization must be one of {sorted(_GRAPH_OPT)}, got {self.graph_optimization!r}")
        if not self.providers:
            raise ValueError("providers must name at least one execution provider")


def available_providers() -> list[str]:
    """Execution providers this onnxruntime build offers."""
    return list(ort.get_available_providers())


def models_dir() -> Path:
    """Folder of the model files: ``$MARLOC_MODELS_DIR`` if set, else ``<repo>/models``."""
    env = os.environ.get(MODELS_ENV)
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "models"


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_manifest(directory: Path | None = None) -> dict[str, Any]:
    """The parsed ``manifest.json`` of ``directory`` (default :func:`models_dir`)."""
    directory = Path(directory) if directory is not None else models_dir()
    path = directory / MANIFEST_NAME
    if not path.is_file():
        raise ModelIntegrityError(
            f"no model manifest at {path} (set {MODELS_ENV} or re-export with tools/export_models.py)"
        )
    manifest = json.loads(path.read_text())
    if not isinstance(manifest.get("files"), dict):
        raise ModelIntegrityError(f"{path}: manifest has no 'files' table")
    return manifest


class OnnxModel:
    """An onnxruntime session over one verified model file.

    Attributes:
        name: file name inside the models folder, e.g. ``"xfeat.onnx"``.
        path: resolved file path.
        sha256: verified hex digest (equal to the manifest's).
        entry: this file's manifest entry (source, licence, inputs/outputs, preprocessing notes).
        input_names, output_names: graph input/output names, in graph order.
        providers: providers the session actually uses.
    """

    def __init__(self, name: str, path: Path, sha256: str, entry: dict[str, Any], options: OrtOptions) -> None:
        self.name = name
        self.path = path
        self.sha256 = sha256
        self.entry = entry
        self.options = options
        so = ort.SessionOptions()
        so.intra_op_num_threads = options.intra_op_threads
        so.inter_op_num_threads = options.inter_op_threads
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = _GRAPH_OPT[options.graph_optimization]
        so.log_severity_level = 3
        if options.deterministic and hasattr(so, "use_deterministic_compute"):
            so.use_deterministic_compute = True
        have = set(available_providers())
        providers = [p for p in options.providers if p in have]
        dropped = [p for p in options.providers if p not in have]
        if not providers:
            raise ValueError(
                f"none of the execution providers {list(options.providers)} is available "
                f"(this onnxruntime has {sorted(have)})"
            )
        if dropped:
            log.warning("execution providers %s unavailable, using %s", dropped, providers)
        self._session = ort.InferenceSession(str(path), sess_options=so, providers=providers)
        self.providers = list(self._session.get_providers())
        self.input_names = [i.name for i in self._session.get_inputs()]
        self.output_names = [o.name for o in self._session.get_outputs()]

    def inputs_meta(self) -> list[tuple[str, list[Any], str]]:
        """(name, shape with symbolic dims as str, onnx type) of each graph input."""
        return [(i.name, list(i.shape), i.type) for i in self._session.get_inputs()]

    def outputs_meta(self) -> list[tuple[str, list[Any], str]]:
        """(name, shape with symbolic dims as str, onnx type) of each graph output."""
        return [(o.name, list(o.shape), o.type) for o in self._session.get_outputs()]

    def run(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run the graph.

        Args:
            inputs: every graph input by name (numpy arrays of the declared dtypes).

        Returns:
            every graph output by name.
        """
        missing = [n for n in self.input_names if n not in inputs]
        extra = [n for n in inputs if n not in self.input_names]
        if missing or extra:
            raise ValueError(f"{self.name}: missing inputs {missing}, unknown inputs {extra}")
        outs = self._session.run(self.output_names, {k: np.asarray(v) for k, v in inputs.items()})
        return dict(zip(self.output_names, outs, strict=True))

    def __repr__(self) -> str:
        return f"OnnxModel({self.name!r}, sha256={self.sha256[:12]}, providers={self.providers})"


_CACHE: dict[tuple[Any, ...], OnnxModel] = {}
_LOCK = threading.Lock()


def verify_model_file(name: str, directory: Path | None = None) -> tuple[Path, str, dict[str, Any]]:
    """Check ``name`` against the manifest of ``directory``.

    Returns:
        (path, sha256, manifest entry).

    Raises:
        ModelIntegrityError: not in the manifest, missing, or sha256 mismatch.
    """
    directory = Path(directory) if directory is not None else models_dir()
    manifest = load_manifest(directory)
    entry = manifest["files"].get(name)
    if entry is None:
        raise ModelIntegrityError(f"{name} is not listed in {directory / MANIFEST_NAME}")
    path = (directory / name).resolve()
    if not path.is_file():
        raise ModelIntegrityError(f"model file {path} is missing (listed in the manifest)")
    digest = sha256_file(path)
    if digest != entry.get("sha256"):
        raise ModelIntegrityError(
            f"model file {path} does not match the manifest: sha256 {digest} != expected "
            f"{entry.get('sha256')} "
            "(corrupt or replaced file; restore it from git or re-export with tools/export_models.py)"
        )
    return path, digest, entry


def load_model(name: str, options: OrtOptions | None = None, directory: Path | None = None) -> OnnxModel:
    """A session over model ``name`` after verifying its sha256 (sessions are cached per file + options).

    Args:
        name: file name in the models folder, e.g. ``"aliked_lightglue.onnx"``.
        options: session options (default :class:`OrtOptions`).
        directory: models folder (default :func:`models_dir`).
    """
    options = options or OrtOptions()
    directory = Path(directory) if directory is not None else models_dir()
    path = (directory / name).resolve()
    try:
        st = path.stat()
        stamp: tuple[Any, ...] = (st.st_size, st.st_mtime_ns)
    except OSError:
        stamp = ()
    key = (str(path), stamp, options)
    with _LOCK:
        cached = _CACHE.get(key)
    if cached is not None:
        return cached
    path, digest, entry = verify_model_file(name, directory)
    model = OnnxModel(name, path, digest, entry, options)
    with _LOCK:
        _CACHE[key] = model
    return model


def clear_cache() -> None:
    """Forget cached sessions (tests)."""
    with _LOCK:
        _CACHE.clear()
