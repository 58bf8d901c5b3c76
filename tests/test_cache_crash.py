"""Crash safety and concurrency of every store backend (``store_spec``: sqlite | postgres | postgres-files): a
worker killed with SIGKILL at random moments during ingest never leaves a half record, a served blob that is
missing or wrong, or a store that fails its integrity check; two processes ingesting (and deleting) at once leave a
consistent store; several replicas opening one empty PostgreSQL database at once create its schema once."""

from __future__ import annotations

import contextlib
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
from _store_backends import new_database

from reference_cache.ingest import ingest_upload
from reference_cache.records import reference_id
from reference_cache.stores import open_store
from service.localization.features.registry import get_backend

REPO = Path(__file__).resolve().parents[1]
KILLS = int(os.environ.get("MARLOC_CRASH_KILLS", "20"))

# One process imports everything once and forks a fresh writer per kill: each writer is a process of its own that
# opens the store itself (no connection is inherited: the parent never opens one) and is killed with SIGKILL while
# it writes, as a new interpreter per kill was (that cost ~1 s of imports per kill, ~60 % of the test).
WORKER = textwrap.dedent(
    """
    import os, sys, traceback
    sys.path[:0] = [{repo!r}, {tests!r}]
    from _cache_helpers import encode, textured_image, upload_meta
    from reference_cache.ingest import ingest_upload, resolve_backends
    from reference_cache.records import reference_id
    from reference_cache.stores import open_store


    def write(seed):
        store = open_store({url!r}, blobs={blobs!r})
        resolve_backends(["sift"])[0].extract(textured_image(160, 120, 0))  # warm up before the kill window
        print("ready", os.getpid(), flush=True)
        i = 0
        while True:
            k = seed * 1000 + i
            sid = "w%d" % (k % 30)
            img = encode(textured_image(160, 120, k), ".jpg" if k % 3 else ".png")
            print("begin", flush=True)  # the store writes of this step start (the parent counts kills in between)
            ingest_upload(store, img, upload_meta(sid, lat=47.0 + (k % 30) * 1e-5), backends=["sift"])
            if k % 5 == 0:
                store.delete(reference_id("upload", "w%d" % ((k * 7) % 30)))
            if k % 9 == 0:
                store.gc()
            print("end", flush=True)
            i += 1


    print("forking", flush=True)
    for line in sys.stdin:
        pid = os.fork()
        if pid == 0:
            try:
                write(int(line))
            except BaseException:
                traceback.print_exc()
                sys.stderr.flush()
            finally:
                os._exit(3)  # a writer that stops by itself (an error: its traceback is on stderr)
        _, status = os.waitpid(pid, 0)
        how = "killed %d" % os.WTERMSIG(status) if os.WIFSIGNALED(status) else "exited %d" % os.WEXITSTATUS(status)
        print("writer", how, flush=True)
    """
)


def _check(spec, key: str, garbage: list[dict[str, int]]) -> int:
    store = open_store(spec.url, blobs=spec.blobs)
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


def _read(f) -> str:
    """What a file object opened for writing and reading holds (the writers' stderr)."""
    f.flush()
    f.seek(0)
    return f.read()[-4000:]


def _script(tmp_path: Path, spec, body: str, name: str) -> Path:
    script = tmp_path / name
    script.write_text(body.format(repo=str(REPO), tests=str(REPO / "tests"), url=spec.url, blobs=spec.blobs))
    return script


def test_sigkill_during_ingest_never_corrupts(tmp_path, store_spec):
    spec = store_spec
    spec.open().close()
    script = _script(tmp_path, spec, WORKER, "worker.py")
    key = get_backend("sift").key
    rng = random.Random(1234)
    stored_counts: list[int] = []
    garbage: list[dict[str, int]] = []
    mid_write = 0  # kills that landed while the writer was writing (its last line was "begin")
    stderr = (tmp_path / "writers.err").open("w+")
    forker = subprocess.Popen(
        [sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, text=True
    )
    try:
        assert forker.stdout.readline().strip() == "forking", _read(stderr)
        for k in range(KILLS):
            forker.stdin.write(f"{k}\n")
            forker.stdin.flush()
            ready = forker.stdout.readline().split()
            assert ready[:1] == ["ready"], (ready, _read(stderr))
            time.sleep(rng.uniform(0.0, 0.45))
            with contextlib.suppress(ProcessLookupError):  # gone already: the assertion below says how
                os.kill(int(ready[1]), signal.SIGKILL)
            lines = []
            while not (line := forker.stdout.readline()).startswith("writer") and line:
                lines.append(line.strip())
            # the writer was alive until the kill (a writer that failed by itself exits 3, or forker died)
            assert line.split() == ["writer", "killed", str(int(signal.SIGKILL))], (line, _read(stderr))
            mid_write += bool(lines) and lines[-1] == "begin"
            stored_counts.append(_check(spec, key, garbage))
    finally:
        forker.kill()
        forker.wait(timeout=30)
        for f in (forker.stdin, forker.stdout, stderr):
            f.close()
    assert max(stored_counts) > 0, "the worker never got to store anything; kills came too early"
    interrupted = sum(1 for g in garbage if g["unreferenced_files"] or g["partial_writes"])
    print(f"references after each kill: {stored_counts}; kills mid-write: {mid_write}/{KILLS}; "
          f"that left unreferenced files: {interrupted}")
    # the test means something only if kills hit the write window: most of a worker's time is spent writing, so
    # at least a quarter of the kills must (a build where writes never start, or the kill lands elsewhere, fails)
    assert mid_write >= max(1, KILLS // 4), f"only {mid_write} of {KILLS} kills landed mid-write"
    store = spec.open()
    store.gc()
    rep = store.verify()
    assert rep.ok and rep.garbage == {"unreferenced_files": 0, "partial_writes": 0}
    # the cache is still writable and re-ingest is still idempotent
    img = encode(textured_image(160, 120, 99))
    a = ingest_upload(store, img, upload_meta("w1"))
    b = ingest_upload(store, img, upload_meta("w1"))
    assert a.id == b.id and store.verify().ok


def test_failure_between_file_write_and_commit_leaves_nothing(store_spec, monkeypatch):
    """Deterministic version of one crash window: the image blob is written, then the process 'dies'."""
    store = store_spec.open()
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
    left = 0 if store.blobs.transactional else 1  # blobs in PostgreSQL roll back with the rows
    assert rep.ok and rep.garbage["unreferenced_files"] == left
    assert store.gc()["removed_files"] == left
    if not store.blobs.transactional:  # a leftover partial write is never served and is collected too
        (store.blobs.tmp / ("0" * 64 + ".dead.part")).write_bytes(b"partial")
        assert store.verify().ok and store.gc()["removed_partial_writes"] == 1


# What the forking scripts below share (text: it is pasted into each; no braces, as they are str.format-ted).
RUN_TOGETHER = textwrap.dedent(
    """
    import os, sys, traceback


    def run_together(jobs):
        \"\"\"Fork one process per job; in each, ``job()`` prepares (e.g. opens the store) and returns what to run,
        which every process starts at one moment (a pipe they wait on). Prints ``exit`` and each exit status.\"\"\"
        start, go = os.pipe()
        pids = []
        for job in jobs:
            pid = os.fork()
            if pid == 0:
                code = 0
                try:
                    run = job()
                    os.read(start, 1)
                    run()
                except BaseException:
                    traceback.print_exc()
                    code = 1
                sys.stderr.flush()
                os._exit(code)
            pids.append(pid)
        os.write(go, b"g" * len(jobs))
        codes = [os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1]) for pid in pids]
        print("exit", *codes, flush=True)
    """
)


# Two writer processes forked from one that imported everything once (a new interpreter each cost ~1-2 s of
# imports); each opens the store itself after the fork, and both start writing at one moment.
CONCURRENT = RUN_TOGETHER + textwrap.dedent(
    """
    sys.path[:0] = [{repo!r}, {tests!r}]
    from _cache_helpers import encode, textured_image, upload_meta
    from reference_cache.ingest import ingest_upload
    from reference_cache.records import reference_id
    from reference_cache.stores import open_store, url_backends

    url_backends()  # a URL backend's driver is imported before the fork, not by each writer


    def writer(me):
        store = open_store({url!r}, blobs={blobs!r})  # before the start: the writes start together
        return lambda: write(me, store)


    def write(me, store):
        for i in range(12):
            img = encode(textured_image(160, 120, 100 * me + i))
            # ids 0..5 are shared by both processes (same reference re-ingested with different images), 6.. own
            sid = "s%d" % i if i < 6 else "p%d-%d" % (me, i)
            ingest_upload(store, img, upload_meta(sid, lat=47.0 + i * 1e-5), backends=["sift"])
            if i % 4 == 3:
                store.delete(reference_id("upload", "s%d" % (i - 3)))
            if i % 5 == 4:
                store.gc()


    run_together([lambda me=me: writer(me) for me in (1, 2)])
    """
)


def test_concurrent_ingest_from_two_processes(tmp_path, store_spec):
    """Two processes write at once (shared and own references, deletes, gc): no error, no lost write, and the
    store verifies with every record complete."""
    spec = store_spec
    spec.open().close()
    script = _script(tmp_path, spec, CONCURRENT, "two_writers.py")  # not concurrent.py: it would shadow the stdlib
    p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0 and p.stdout.split() == ["exit", "0", "0"], (p.stdout, p.stderr[-4000:])
    store = spec.open()
    key = get_backend("sift").key
    garbage: list[dict[str, int]] = []
    _check(spec, key, garbage)
    # no write was lost: every reference only one process wrote (and nobody deleted) is there
    own = {f"p{me}-{i}" for me in (1, 2) for i in range(6, 12)}
    assert own <= {h.record.source_id for h in store.list(limit=1000).hits}
    for sid in own:
        assert store.get(reference_id("upload", sid)) is not None
    store.gc()
    assert store.verify().garbage == {"unreferenced_files": 0, "partial_writes": 0}


# Four processes forked from one that imported everything (the PostgreSQL driver included) once; they open the
# store at one moment (a pipe they all wait on), each with its own connections.
OPENER = RUN_TOGETHER + textwrap.dedent(
    """
    sys.path[:0] = [{repo!r}]
    from reference_cache.stores import open_store, url_backends

    url_backends()
    run_together([lambda: lambda: print(open_store({url!r}).count(), flush=True)] * 4)
    """
)


def test_replicas_create_the_schema_on_an_empty_database_at_once(tmp_path):
    """Four processes open one empty PostgreSQL database at the same moment: each gets a working store (one of
    them created the postgis extension and the tables under the advisory lock; none failed on a race)."""
    url, drop = new_database(empty=True)
    try:
        from _store_backends import StoreSpec

        script = _script(tmp_path, StoreSpec("postgres", url, None), OPENER, "opener.py")
        p = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0 and p.stdout.split() == ["0"] * 4 + ["exit", "0", "0", "0", "0"], (
            p.stdout,
            p.stderr[-4000:],
        )
        s = open_store(url)
        try:
            assert s.verify().ok
            row = s._conn().execute("SELECT extversion FROM pg_extension WHERE extname = 'postgis'").fetchone()
            assert row is not None
        finally:
            s.close()
    finally:
        drop()
