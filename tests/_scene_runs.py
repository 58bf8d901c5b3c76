"""The default config's run of each dev scene, made once per test session and shared by every test that needs it
(tests/test_real_scenes.py's floors, tests/test_api_e2e.py's comparison with the API): no scene is benched twice.

A run is :func:`evaluation.bench.runner.run_scene` -- what ``marloc bench SCENE`` runs -- with the default config,
its outputs (``poses.txt``, ``metrics.json``, ``frames.jsonl``) in a session temporary folder."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from _infra import shared_data

from evaluation.bench.runner import SceneRun, run_scene
from service.localization.pipeline import Localizer, load_config


class DefaultRuns:
    """``runs[scene]``: the default config's :class:`SceneRun` of a dev scene, run on first use."""

    def __init__(self, tmp_path_factory: pytest.TempPathFactory) -> None:
        self._tmp = tmp_path_factory
        self._runs: dict[str, SceneRun] = {}
        self._localizer: Localizer | None = None

    @property
    def localizer(self) -> Localizer:
        if self._localizer is None:
            self._localizer = Localizer(load_config("default"))
        return self._localizer

    def __getitem__(self, scene: str) -> SceneRun:
        if scene not in self._runs:
            self._runs[scene] = timed_run(self.localizer, scene, self._tmp.mktemp(f"default-{scene}"))
        return self._runs[scene]


def timed_run(localizer: Localizer, scene: str, out: Path, limit: int | None = None) -> SceneRun:
    """Run ``localizer`` over every sequence (or the first ``limit``) of dev scene ``scene``; prints a summary."""
    data = shared_data(scene)
    t0 = time.perf_counter()
    run = run_scene(data / scene, localizer.config, out, limit=limit, progress=False, localizer=localizer)
    m = run.metrics or {}
    keys = ("recall_10cm_1deg", "recall_25cm_2deg", "precision_50cm_5deg", "median_t_cm_localized")
    print(f"{scene} [{localizer.config.name}]: {time.perf_counter() - t0:.1f} s, {len(run.results)} sequences, "
          + ", ".join(f"{k} {m.get(k)}" for k in keys))
    return run
