"""Stated reference sigmas and noisy-reference variants of the scene layout (service.localization.io.scene)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from service.localization.io.scene import load_scene, read_sigma_file, reference_files

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _tiny_scene(tmp_path: Path) -> Path:
    (tmp_path / "intrinsics.txt").write_text("a.png 500 500 320 240 640 480\nb.png 500 500 320 240 640 480\n")
    (tmp_path / "references.txt").write_text("a.png 1 0 0 0 0 0 0\nb.png 1 0 0 0 1 0 0\n")
    (tmp_path / "references.noisy.txt").write_text("a.png 1 0 0 0 0.1 0 0\nb.png 1 0 0 0 1.2 0 0\n")
    (tmp_path / "reference_sigmas.noisy.txt").write_text("# name pos rot capture\na.png 0.5 1 drive1\nb.png 0.25 2\n")
    (tmp_path / "queries.json").write_text('{"format": "marloc-queries/1", "queries": []}')
    return tmp_path


def test_default_references_have_no_sigma_unless_stated(tmp_path: Path) -> None:
    scene = load_scene(_tiny_scene(tmp_path))
    views = scene.reference_views()
    assert scene.references_variant is None
    assert all(v.position_sigma_m is None and v.capture_id is None for v in views)
    shutil.copy(tmp_path / "reference_sigmas.noisy.txt", tmp_path / "reference_sigmas.txt")
    views = load_scene(tmp_path).reference_views()
    assert np.allclose(views[0].position_sigma_m, [0.5, 0.5, 0.5]) and views[0].capture_id == "drive1"


def test_variant_reads_its_own_poses_and_sigmas(tmp_path: Path) -> None:
    scene = load_scene(_tiny_scene(tmp_path), references="noisy")
    a, b = scene.reference_views()
    assert scene.references_variant == "noisy"
    assert np.allclose(a.cam_from_world.t, [0.1, 0, 0]) and np.allclose(b.cam_from_world.t, [1.2, 0, 0])
    assert np.allclose(b.orientation_sigma_deg, [2, 2, 2]) and b.capture_id is None


def test_bad_variants_and_sigmas_are_refused(tmp_path: Path) -> None:
    root = _tiny_scene(tmp_path)
    with pytest.raises(FileNotFoundError):
        reference_files(root, "missing")
    with pytest.raises(ValueError):
        reference_files(root, "../etc")
    (root / "bad.txt").write_text("a.png -1 1\n")
    with pytest.raises(ValueError):
        read_sigma_file(root / "bad.txt")


@pytest.mark.shared_data("kitti02-street")
def test_shared_variant_perturbs_poses_within_its_stated_sigma() -> None:
    exact = load_scene(DATA / "kitti02-street")
    noisy = load_scene(DATA / "kitti02-street", references="noisy-sfm")
    assert set(exact.references) == set(noisy.references)
    d = [np.linalg.norm(noisy.references[n].inverse().t - exact.references[n].inverse().t) for n in exact.references]
    sig = noisy.reference_sigmas[next(iter(noisy.references))].position_sigma_m
    assert 0.3 * sig * np.sqrt(3) < np.median(d) < 2.0 * sig * np.sqrt(3)
