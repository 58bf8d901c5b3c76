"""Crash safety: a worker killed with SIGKILL at random moments during ingest never leaves a half record, a
served file that is missing or wrong, or a cache that fails its integrity check."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from _cache_helpers import encode, textured_image, upload_meta

from reference_cache.ingest import ingest_upload
from reference_cache.store import open_store
from service.localization.features.registry import get_backend

REPO = Path(__file__).resolve().parents[1]
KILLS = int(os.environ.get("MARLOC_CRASH_KILLS", "20"))

WORKER = textwrap.dedent(
    """
    import sys
    sys.path[:0] = [{repo!r}, {tests!r}]
    from _cache_helpers import encode, textured_image, upload_meta
    from reference_cache.ingest import ingest_upload
    from reference_cache.records import reference_id
    from reference_cache.store import open_store

    from reference_cache.ingest import resolve_backends

    store = open_store({cache!r})
    seed = int(sys.argv[1])
    resolve_backends(["sift"])[0].extract(textured_image(160, 120, 0))  # warm up before the kill window
    print("ready", flush=True)
    i = 0
    while True:
        k = seed * 1000 + i
        sid = "w%d" % (k % 30)
        img = encode(textured_image(160, 120, k), ".jpg" if k % 3 else ".png")
        ingest_upload(store, img, upload_meta(sid, lat=47.0 + (k % 30) * 1e-5), backends=["sift"])
        if k % 5 == 0:
            store.delete(reference_id("upload", "w%d" % ((k * 7) % 30)))
        if k % 9 == 0:
            store.gc()
        i += 1
    """
)


def _check(cache: Path, key: str, garbage: list[dict[str, int]]) -> int:
    store = open_store(cache)
    try:
        rep = store.verify(deep=True)
        assert rep.ok, rep.errors
        garbage.append(rep.garbage)
        page = store.list(limit=10_000)
        for hit in page.hits:
            rec = hit.record
            assert key in rec.features, f"{rec.id} stored without its features"
            assert store.load_features(rec, key) is not None
            assert store.load_image(rec).shape[:2] == (120, 160)
        return page.total
    finally:
        store.close()


def test_sigkill_during_ingest_never_corrupts(tmp_path):
    cache = tmp_path / "cache"
    open_store(cache).close()
    script = tmp_path / "worker.py"
    script.write_text(WORKER.format(repo=str(REPO), tests=str(REPO / "tests"), cache=str(cache)))
    key = get_backend("sift").key
    rng = random.Random(1234)
    stored_counts: list[int] = []
    garbage: list[dict[str, int]] = []
    for k in range(KILLS):
        proc = subprocess.Popen(
            [sys.executable, str(script), str(k)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            line = proc.stdout.readline()
            assert line.strip() == "ready", proc.stderr.read()
            time.sleep(rng.uniform(0.0, 0.45))
            assert proc.poll() is None, proc.stderr.read()
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            proc.stdout.close()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        stored_counts.append(_check(cache, key, garbage))
    assert max(stored_counts) > 0, "the worker never got to store anything; kills came too early"
    interrupted = sum(1 for g in garbage if g["unreferenced_files"] or g["partial_writes"])
    print(f"references after each kill: {stored_counts}; kills that left unreferenced files: {interrupted}")
    store = open_store(cache)
    store.gc()
    rep = store.verify()
    assert rep.ok and rep.garbage == {"unreferenced_files": 0, "partial_writes": 0}
    # the cache is still writable and re-ingest is still idempotent
    img = encode(textured_image(160, 120, 99))
    a = ingest_upload(store, img, upload_meta("w1"))
    b = ingest_upload(store, img, upload_meta("w1"))
    assert a.id == b.id and store.verify().ok


def test_failure_between_file_write_and_commit_leaves_nothing(tmp_path, monkeypatch):
    """Deterministic version of one crash window: the image file is written, then the process 'dies'."""
    store = open_store(tmp_path / "cache")
    calls = {"n": 0}
    real_put = store.blobs.put

    def dying_put(data: bytes) -> str:
        calls["n"] += 1
        if calls["n"] == 2:  # after the image, before the features and the rows
            raise KeyboardInterrupt("simulated crash")
        return real_put(data)

    monkeypatch.setattr(store.blobs, "put", dying_put)
    with pytest.raises(KeyboardInterrupt):
        ingest_upload(store, encode(textured_image(160, 120, 7)), upload_meta("x"))
    monkeypatch.setattr(store.blobs, "put", real_put)
    assert store.count() == 0
    rep = store.verify()
    assert rep.ok and rep.garbage["unreferenced_files"] == 1
    assert store.gc()["removed_files"] == 1
    # a leftover partial write is never served and is collected too
    (store.blobs.tmp / ("0" * 64 + ".dead.part")).write_bytes(b"partial")
    assert store.verify().ok and store.gc()["removed_partial_writes"] == 1
