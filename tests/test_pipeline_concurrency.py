"""Two batches localized at once on ONE ``Localizer`` (threads) get the answers each gets alone.

The localizer is built once (it loads models) and a service calls it from several threads; what belongs to one
batch (its references, its processed frames, its refined pairs) lives in a per-call context, never on the shared
instance. Synthetic scenes rendered here (no ../shared needed); the second batch's references carry ids of their
own, so a batch that read the other's references would name them; a third call repeats the first batch on the
same reference views, so two calls also build one reference set's retrieval index at once, and a fourth is one
frame of it (the single-image path, which shares the localizer's retrieval stage and thread pool).

Statuses, reasons, inlier counts, reference ids and candidates must be equal; floats (poses, covariances, stated
accuracies) within 1e-9 relative: calls that overlap may have a threaded solver reduce in another order (seen
once in ~40 rounds: poses 1e-14 apart, accuracies 6e-11 relative), which a wrong reference set or another
batch's state never is.
"""

from __future__ import annotations

import math
import threading
from dataclasses import replace
from typing import Any

import numpy as np

from evaluation.synthetic import SyntheticBatch, SyntheticConfig, make_batch
from service.localization.pipeline import Localizer, load_config
from service.localization.types import BatchResult, QueryBatch, ReferenceView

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
        "constraints": [
            (c.ref_a, c.ref_b, c.cam_a_from_cam_b.matrix(), c.covariance, c.source)
            for c in result.reference_constraints
        ],
        "frames": [
            (f.image_id, f.status, f.reason, f.num_inliers, f.reference_ids, f.accuracy_m, f.accuracy_deg,
             None if f.cam_from_world is None else f.cam_from_world.matrix(), f.covariance)
            for f in result.frames
        ],
        "candidates": result.diagnostics.get("candidates"),
    }


def _same(x: Any, y: Any, rel: float = 1e-9) -> bool:
    """Equal, floats within ``rel`` (of the value; of the array's largest entry for arrays)."""
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray) and x.shape == y.shape):
            return False
        scale = float(np.max(np.abs(y))) if y.size else 0.0
        return bool(np.allclose(x, y, rtol=0.0, atol=rel * scale))
    if isinstance(x, float) and isinstance(y, float):
        return math.isclose(x, y, rel_tol=rel, abs_tol=0.0)
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(_same(x[k], y[k]) for k in x)
    if isinstance(x, list | tuple):
        return isinstance(y, list | tuple) and len(x) == len(y) and all(_same(a, b) for a, b in zip(x, y, strict=True))
    return x == y


def test_two_batches_at_once_on_one_localizer_answer_as_each_alone() -> None:
    a, b = _batches()
    one = replace(a.batch, frames=a.batch.frames[1:2], query_id="one frame")
    calls = [(a.batch, a.references), (b.batch, b.references), (a.batch, a.references), (one, a.references)]
    alone = [_answer(Localizer(CONFIG).localize(batch, refs)) for batch, refs in calls]
    assert all(x["status"] == "localized" for x in alone), [x["reason"] for x in alone]
    assert set(alone[1]["references_used"]) <= {r.ref_id for r in b.references}

    shared = Localizer(CONFIG)
    start = threading.Barrier(len(calls))
    out: dict[int, Any] = {}

    def run(k: int, batch: QueryBatch, refs: list[ReferenceView]) -> None:
        start.wait()
        try:
            out[k] = _answer(shared.localize(batch, refs))
        except Exception as e:  # noqa: BLE001 - a collision may raise; the assertion below reports it
            out[k] = e

    threads = [threading.Thread(target=run, args=(k, *call)) for k, call in enumerate(calls)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    for k, want in enumerate(alone):
        assert not isinstance(out.get(k), Exception), f"call {k} raised {out.get(k)!r}"
        assert _same(out[k], want), f"call {k} at once differs from alone:\n{out[k]}\n!=\n{want}"
