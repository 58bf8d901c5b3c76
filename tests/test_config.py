"""Strict stage configs, named configs, JSON config files with ``base`` and the config hash."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.localization.config import StageConfig
from service.localization.features.registry import available_backends, get_backend
from service.localization.features.sift import SiftConfig
from service.localization.neighbours import NeighbourConfig
from service.localization.pipeline import (
    CONFIGS,
    FeaturesConfig,
    GateConfig,
    PipelineConfig,
    load_config,
)
from service.localization.pnp import PnPConfig
from service.localization.refinement import RefinementConfig
from service.localization.retrieval.config import RetrievalConfig
from service.localization.triangulation import TriangulationConfig

STAGES: list[type[StageConfig]] = [
    NeighbourConfig,
    TriangulationConfig,
    PnPConfig,
    RefinementConfig,
    RetrievalConfig,
    FeaturesConfig,
    GateConfig,
    SiftConfig,
    PipelineConfig,
]
NESTED = {
    "features": FeaturesConfig,
    "candidates": RetrievalConfig,
    "neighbours": NeighbourConfig,
    "triangulation": TriangulationConfig,
    "pnp": PnPConfig,
    "refinement": RefinementConfig,
    "gates": GateConfig,
}


@pytest.mark.parametrize("cls", STAGES, ids=lambda c: c.__name__)
def test_stage_config_rejects_unknown_keys(cls: type[StageConfig]) -> None:
    cfg = cls()
    assert cls.model_validate(cfg.to_dict()) == cfg  # its own dump is valid
    with pytest.raises(ValidationError, match="bogus_key"):
        cls(bogus_key=1)
    with pytest.raises(ValidationError, match="bogus_key"):
        cls.model_validate({"bogus_key": 1})
    with pytest.raises(ValidationError):
        cfg.merged({"bogus_key": 1})
    with pytest.raises(ValidationError):  # frozen
        cfg.bogus = 1  # type: ignore[attr-defined]


@pytest.mark.parametrize("section", sorted(NESTED))
def test_pipeline_config_rejects_unknown_nested_keys(section: str) -> None:
    assert isinstance(getattr(PipelineConfig(), section), NESTED[section])
    with pytest.raises(ValidationError, match="typo_key"):
        PipelineConfig.model_validate({section: {"typo_key": 3}})
    with pytest.raises(ValidationError, match="typo_key"):
        PipelineConfig().merged({section: {"typo_key": 3}})
    with pytest.raises(ValidationError, match="typo_key"):
        load_config("default", {section: {"typo_key": 3}})


def _nested_paths(cfg: StageConfig, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Paths of every nested stage config inside ``cfg`` (at any depth), ``()`` for ``cfg`` itself."""
    out = [prefix]
    for name in type(cfg).model_fields:
        value = getattr(cfg, name)
        if isinstance(value, StageConfig):
            out += _nested_paths(value, (*prefix, name))
    return out


def test_unknown_keys_rejected_at_every_depth() -> None:
    # found by walking the model, so a stage config added later is covered too
    paths = _nested_paths(PipelineConfig())
    assert {p[0] for p in paths if p} >= set(NESTED)
    for path in paths:
        override: dict = {"zz_unknown": 1}
        for name in reversed(path):
            override = {name: override}
        with pytest.raises(ValidationError, match="zz_unknown"):
            PipelineConfig().merged(override)


def test_values_are_validated() -> None:
    with pytest.raises(ValidationError):
        PnPConfig(max_error_px=0)
    with pytest.raises(ValidationError):
        PnPConfig(min_inliers=3)
    with pytest.raises(ValidationError):
        NeighbourConfig(method="nearest")
    with pytest.raises(ValidationError):
        RefinementConfig(method="magic")
    with pytest.raises(ValidationError):
        GateConfig(min_inlier_ratio=1.5)
    with pytest.raises(ValidationError):
        load_config("default", {"features": {"backend": "orb"}})
    with pytest.raises(ValidationError):
        PipelineConfig().merged({"pnp": {"max_error_px": "three"}})


def test_feature_options_are_validated_by_the_backend() -> None:
    cfg = load_config("default", {"features": {"options": {"max_keypoints": 512}}})
    assert get_backend(cfg.features.backend, cfg.features.options).config.max_keypoints == 512
    bad = load_config("default", {"features": {"options": {"max_kepoints": 512}}})
    with pytest.raises(ValidationError, match="max_kepoints"):
        get_backend(bad.features.backend, bad.features.options)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_every_named_config_loads(name: str) -> None:
    cfg = load_config(name)
    assert isinstance(cfg, PipelineConfig)
    assert cfg.name == CONFIGS[name].get("name", "default")
    # what the named config says is in force, everything else is the default
    default = PipelineConfig().to_dict()
    got = cfg.to_dict()
    for section, values in CONFIGS[name].items():
        if isinstance(values, dict):
            for k, v in values.items():
                assert got[section][k] == v, (section, k)
    changed = {k for k in got if got[k] != default[k]}
    assert changed <= set(CONFIGS[name]), changed
    if cfg.features.backend not in available_backends():
        pytest.skip(f"feature backend {cfg.features.backend!r} is not available in this build")
    # the backend's own strict config accepts the named config's options (model files are not loaded here:
    # their integrity is tests/test_models_manifest.py's business)
    module = importlib.import_module(f"service.localization.features.{cfg.features.backend}")
    config_cls = {"sift": "SiftConfig", "xfeat": "XFeatConfig", "aliked": "AlikedConfig"}[cfg.features.backend]
    opts = getattr(module, config_cls)().merged(cfg.features.options)
    for k, v in cfg.features.options.items():
        assert getattr(opts, k) == v


def test_paper_config_is_the_paper_method() -> None:
    cfg = load_config("paper")
    assert cfg.neighbours.method == "paper" and cfg.refinement.method == "paper"
    assert load_config(None) == PipelineConfig() == load_config("default")
    assert load_config("default").neighbours.method == "multi"


def test_unknown_config_name() -> None:
    with pytest.raises(ValueError, match="unknown config"):
        load_config("no-such-config")


def test_json_file_with_base_and_overrides(tmp_path: Path) -> None:
    f = tmp_path / "mine.json"
    f.write_text(json.dumps({"base": "paper", "name": "mine", "pnp": {"max_error_px": 2.0}}))
    cfg = load_config(f)
    assert cfg.name == "mine"
    assert cfg.neighbours.method == "paper" and cfg.refinement.method == "paper"  # from the base
    assert cfg.pnp.max_error_px == 2.0 and cfg.pnp.min_inliers == PnPConfig().min_inliers
    # overrides apply last, nested keys merge into the file's sections
    cfg2 = load_config(str(f), {"pnp": {"min_inliers": 40}, "gates": {"min_batch_inliers": 30}})
    assert cfg2.pnp.max_error_px == 2.0 and cfg2.pnp.min_inliers == 40 and cfg2.gates.min_batch_inliers == 30
    assert cfg2.neighbours.method == "paper"
    # no base: on top of default
    g = tmp_path / "plain.json"
    g.write_text(json.dumps({"triangulation": {"min_angle_deg": 2.0}}))
    cfg3 = load_config(g)
    assert cfg3.triangulation.min_angle_deg == 2.0 and cfg3.neighbours.method == "multi"
    assert cfg3.name == "default"
    # a base that is itself a file
    h = tmp_path / "child.json"
    h.write_text(json.dumps({"base": str(f), "candidates": {"k": 1}}))
    cfg4 = load_config(h)
    assert cfg4.candidates.k == 1 and cfg4.pnp.max_error_px == 2.0 and cfg4.neighbours.method == "paper"


def test_json_file_with_unknown_key_fails(tmp_path: Path) -> None:
    f = tmp_path / "typo.json"
    f.write_text(json.dumps({"base": "default", "refinement": {"methdo": "paper"}}))
    with pytest.raises(ValidationError, match="methdo"):
        load_config(f)
    g = tmp_path / "typo_top.json"
    g.write_text(json.dumps({"pnpp": {}}))
    with pytest.raises(ValidationError, match="pnpp"):
        load_config(g)
    h = tmp_path / "bad_base.json"
    h.write_text(json.dumps({"base": "no-such-config"}))
    with pytest.raises(ValueError, match="unknown config"):
        load_config(h)


def test_config_hash_stable_and_sensitive() -> None:
    a, b = PipelineConfig(), load_config("default")
    h = a.config_hash()
    assert len(h) == 16 and all(c in "0123456789abcdef" for c in h)
    assert h == b.config_hash() == PipelineConfig.model_validate(a.to_dict()).config_hash()
    # the same values reached another way: same hash
    assert a.merged({"pnp": {"max_error_px": 4.0}}).config_hash() == h
    # any value change: another hash, nested or top-level
    changed = {
        a.merged({"pnp": {"max_error_px": 3.5}}).config_hash(),
        a.merged({"pnp": {"seed": 1}}).config_hash(),
        a.merged({"features": {"options": {"max_keypoints": 1000}}}).config_hash(),
        a.merged({"name": "other"}).config_hash(),
        load_config("paper").config_hash(),
    }
    assert h not in changed and len(changed) == 5
    assert PnPConfig().config_hash() != PnPConfig(seed=1).config_hash()


def test_config_hash_same_in_another_process() -> None:
    code = (
        "from service.localization.pipeline import load_config;"
        "print(load_config('paper', {'pnp': {'max_error_px': 2.5}}).config_hash())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == load_config("paper", {"pnp": {"max_error_px": 2.5}}).config_hash()
