"""Two batches localized at once on ONE ``Localizer`` (threads) get the answers each gets alone.

The localizer is built once (it loads models) and a service calls it from several threads; what belongs to one
batch (its references, its processed frames, its refined pairs) lives in a per-call context, never on the shared
instance. Synthetic scenes rendered here (no ../shared needed); the second batch's references carry ids of their
own, so a batch that read the other's references would name them; a third call repeats the first batch on the
same reference views, so two calls also build one reference set's retrieval index at once.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from typing import Any

import numpy as np

from evaluation.synthetic import SyntheticBatch, SyntheticConfig, make_batch
from service.localization.pipeline import Localizer, load_config
from service.localization.types import BatchResult

CONFIG = load_config("sift", {"features": {"options": {"max_keypoints": 512}}})
SCENE = SyntheticConfig(motion="lateral", width=320, height=240, texels_per_m=24.0, num_boxes=2, seed=0)


def _batches() -> tuple[SyntheticBatch, SyntheticBatch]:
    """Two batches of different scenes and reference sets (3 and 4 references, ids ``b/...`` on the second)."""
    a = make_batch(num_frames=4, num_references=3, config=SCENE)
    b = make_batch(num_frames=5, num_references=4, config=replace(SCENE, seed=3))
    b.references = [replace(r, ref_id=f"b/{r.ref_id}", features={}) for r in b.references]
    return a, b


def _answer(result: BatchResult) -> dict[str, Any]:
    """What a caller reads of a result, timings aside: statuses, reasons, poses, covariances, references."""
    return {
        "status": result.status,
        "reason": result.reason,
        "world_from_device": None if result.world_from_device is None else result.world_from_device.matrix(),
        "references_used": result.references_used,
        "constraints": [repr(c) for c in result.reference_constraints],
        "frames": [
            (f.image_id, f.status, f.reason, f.num_inliers, f.reference_ids, f.accuracy_m, f.accuracy_deg,
             None if f.cam_from_world is None else f.cam_from_world.matrix(), f.covariance)
            for f in result.frames
        ],
        "candidates": result.diagnostics.get("candidates"),
    }


def _same(x: Any, y: Any) -> bool:
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and np.array_equal(x, y)
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    if isinstance(x, list | tuple):
        return isinstance(y, list | tuple) and len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y, strict=True))
    return x == y


def test_two_batches_at_once_on_one_localizer_answer_as_each_alone() -> None:
    a, b = _batches()
    alone = [_answer(Localizer(CONFIG).localize(s.batch, s.references)) for s in (a, b)]
    assert alone[0]["status"] == "localized" and alone[1]["status"] == "localized"
    assert set(alone[1]["references_used"]) <= {r.ref_id for r in b.references}

    shared = Localizer(CONFIG)
    calls = (a, b, a)
    start = threading.Barrier(len(calls))
    out: dict[int, Any] = {}

    def run(k: int, s: SyntheticBatch) -> None:
        start.wait()
        try:
            out[k] = _answer(shared.localize(s.batch, s.references))
        except Exception as e:  # noqa: BLE001 - a collision may raise; the assertion below reports it
            out[k] = e

    threads = [threading.Thread(target=run, args=(k, s)) for k, s in enumerate(calls)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    for k, want in enumerate((alone[0], alone[1], alone[0])):
        assert not isinstance(out.get(k), Exception), f"call {k} raised {out.get(k)!r}"
        assert _same(out[k], want), f"call {k} at once differs from alone:\n{out[k]}\n!=\n{want}"
