"""Contract of the onnxruntime adapter: sessions, outputs, options, and the sha256 check."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from service.localization.adapters import onnxruntime as ortad

MODELS = Path(__file__).resolve().parents[1] / "models"


def _xfeat_inputs(h: int = 64, w: int = 96, k: int = 16) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "image": rng.random((1, 1, h, w), dtype=np.float32),
        "image_size": np.array([w, h], np.float32),
        "top_k": np.array(k, np.int64),
        "detection_threshold": np.array(0.05, np.float32),
    }


def test_models_dir_default_and_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv(ortad.MODELS_ENV, raising=False)
    assert ortad.models_dir() == MODELS
    monkeypatch.setenv(ortad.MODELS_ENV, str(tmp_path))
    assert ortad.models_dir() == tmp_path


def test_extractor_outputs_shapes_and_dtypes() -> None:
    model = ortad.load_model("xfeat.onnx", ortad.OrtOptions(intra_op_threads=1))
    assert model.providers == ["CPUExecutionProvider"]
    out = model.run(_xfeat_inputs(k=16))
    assert set(out) == {"keypoints", "scores", "descriptors"}
    assert out["keypoints"].shape == (1, 16, 2) and out["keypoints"].dtype == np.float32
    assert out["scores"].shape == (1, 16) and out["scores"].dtype == np.float32
    assert out["descriptors"].shape == (1, 16, 64) and out["descriptors"].dtype == np.float32
    again = model.run(_xfeat_inputs(k=16))
    for k in out:  # deterministic
        np.testing.assert_array_equal(out[k], again[k])


def test_matcher_outputs_shapes_and_dtypes() -> None:
    model = ortad.load_model("xfeat_lighterglue.onnx", ortad.OrtOptions(intra_op_threads=1))
    rng = np.random.default_rng(1)
    d0 = rng.standard_normal((1, 5, 64)).astype(np.float32)
    d1 = rng.standard_normal((1, 7, 64)).astype(np.float32)
    out = model.run(
        {
            "kpts0": rng.uniform(-1, 1, (1, 5, 2)).astype(np.float32),
            "kpts1": rng.uniform(-1, 1, (1, 7, 2)).astype(np.float32),
            "desc0": d0 / np.linalg.norm(d0, axis=-1, keepdims=True),
            "desc1": d1 / np.linalg.norm(d1, axis=-1, keepdims=True),
        }
    )
    assert out["matches0"].shape == (1, 5) and out["matches0"].dtype == np.int64
    assert out["mscores0"].shape == (1, 5) and out["mscores0"].dtype == np.float32
    assert ((out["matches0"] >= -1) & (out["matches0"] < 7)).all()
    assert ((out["mscores0"] >= 0) & (out["mscores0"] <= 1)).all()


def test_run_rejects_missing_or_unknown_inputs() -> None:
    model = ortad.load_model("xfeat.onnx", ortad.OrtOptions(intra_op_threads=1))
    inputs = _xfeat_inputs()
    del inputs["top_k"]
    with pytest.raises(ValueError, match="missing inputs"):
        model.run(inputs)
    with pytest.raises(ValueError, match="unknown inputs"):
        model.run({**_xfeat_inputs(), "bogus": np.zeros(1)})


def _copy_models(tmp_path: Path, name: str) -> Path:
    shutil.copy(MODELS / name, tmp_path / name)
    manifest = json.loads((MODELS / "manifest.json").read_text())
    manifest["files"] = {name: manifest["files"][name]}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return tmp_path


def test_verified_copy_loads_from_env_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    d = _copy_models(tmp_path, "xfeat.onnx")
    monkeypatch.setenv(ortad.MODELS_ENV, str(d))
    model = ortad.load_model("xfeat.onnx", ortad.OrtOptions(intra_op_threads=1))
    assert model.path == (d / "xfeat.onnx").resolve()
    assert model.run(_xfeat_inputs())["keypoints"].shape == (1, 16, 2)


def test_tampered_model_is_refused(tmp_path: Path) -> None:
    d = _copy_models(tmp_path, "xfeat.onnx")
    path = d / "xfeat.onnx"
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0x01  # one flipped bit in the weights
    path.write_bytes(bytes(blob))
    with pytest.raises(ortad.ModelIntegrityError, match="does not match the manifest"):
        ortad.load_model("xfeat.onnx", directory=d)


def test_unlisted_or_missing_model_is_refused(tmp_path: Path) -> None:
    d = _copy_models(tmp_path, "xfeat.onnx")
    shutil.copy(MODELS / "xfeat_lighterglue.onnx", d / "xfeat_lighterglue.onnx")
    with pytest.raises(ortad.ModelIntegrityError, match="not listed"):
        ortad.load_model("xfeat_lighterglue.onnx", directory=d)
    (d / "xfeat.onnx").unlink()
    with pytest.raises(ortad.ModelIntegrityError, match="missing"):
        ortad.load_model("xfeat.onnx", directory=d)
    with pytest.raises(ortad.ModelIntegrityError, match="no model manifest"):
        ortad.load_model("xfeat.onnx", directory=tmp_path / "nowhere")


def test_session_options_validation_and_providers() -> None:
    with pytest.raises(ValueError):
        ortad.OrtOptions(graph_optimization="max")
    with pytest.raises(ValueError):
        ortad.OrtOptions(intra_op_threads=-1)
    with pytest.raises(ValueError):
        ortad.OrtOptions(providers=())
    if "CUDAExecutionProvider" not in ortad.available_providers():
        with pytest.raises(ValueError, match="none of the execution providers"):
            ortad.load_model("xfeat.onnx", ortad.OrtOptions(providers=("CUDAExecutionProvider",)))
    model = ortad.load_model(
        "xfeat.onnx", ortad.OrtOptions(providers=("CUDAExecutionProvider", "CPUExecutionProvider"))
    )
    assert model.providers[-1] == "CPUExecutionProvider"
