"""The config files in ``bench/configs/``: each loads through the strict loader, is named after its file, and
changes from ``default`` exactly the settings it lists (so a file's name says what it sets)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from service.localization.pipeline import load_config

CONFIG_DIR = Path(__file__).resolve().parents[1] / "bench" / "configs"
FILES = sorted(CONFIG_DIR.glob("*.json"))


def _leaves(d: dict[str, Any], prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    """Flatten nested dicts into {key path: leaf value}."""
    out: dict[tuple[str, ...], Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, (*prefix, k)))
        else:
            out[(*prefix, k)] = v
    return out


def test_there_are_bench_configs() -> None:
    assert FILES, f"no bench configs in {CONFIG_DIR}"


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_bench_config_is_named_after_its_file_and_sets_what_it_lists(path: Path) -> None:
    data = json.loads(path.read_text())
    cfg = load_config(path).to_dict()
    assert cfg["name"] == path.stem.replace("_", "-"), "the config's name is its file name"
    default = load_config("default").to_dict()
    assert data.get("base", "default") == "default"
    changed = {k: v for k, v in _leaves(cfg).items() if k != ("name",) and _leaves(default).get(k) != v}
    listed = {k: v for k, v in _leaves(data).items() if k not in (("name",), ("base",))}
    assert changed == listed, "the file changes exactly the settings it lists, each away from the default"
