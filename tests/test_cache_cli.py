"""``marloc cache ...``: every sub-command through the real ``marloc`` parser (service.cli), on every store backend
(``--store URL [--blobs DIR]``; ``--cache DIR`` and the environment variables as aliases), and ``migrate``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from _cache_helpers import encode, textured_image, upload_meta
from _store_backends import corrupt_blob

from service.cli import main

REPO = Path(__file__).resolve().parents[1]


def run(capsys, *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.fixture()
def scene(tmp_path):
    root = tmp_path / "scene"
    (root / "im").mkdir(parents=True)
    lines_i, lines_r = [], []
    for i in range(3):
        (root / f"im/{i}.jpg").write_bytes(encode(textured_image(160, 120, i)))
        lines_i.append(f"im/{i}.jpg 150 150 79.5 59.5 160 120")
        lines_r.append(f"im/{i}.jpg 1 0 0 0 {i * 2.0} 0 0")
    (root / "intrinsics.txt").write_text("\n".join(lines_i) + "\n")
    (root / "references.txt").write_text("\n".join(lines_r) + "\n")
    (root / "queries.json").write_text(
        json.dumps({"format": "marloc-queries/1", "scene": "tiny", "queries": []})
    )
    return root


def test_cli_end_to_end(capsys, tmp_path, scene, monkeypatch, store_spec):
    opts = store_spec.cli_args
    rc, out, _ = run(capsys, "cache", *opts, "ingest-scene", str(scene), "--anchor=-33.9,151.2,20")
    assert rc == 0, out
    assert json.loads(out)["total_references"] == 3

    # uploads: a list manifest with relative image paths, one bad item
    (tmp_path / "a.jpg").write_bytes(encode(textured_image(160, 120, 10)))
    good = {**upload_meta("up1", lat=-33.9001, lon=151.2001), "image": "a.jpg"}
    bad = {**upload_meta("up2", position={"lat": 120, "lon": 0, "h": 0}), "image": "a.jpg"}
    (tmp_path / "m.json").write_text(json.dumps([good, bad]))
    rc, out, _ = run(capsys, "cache", *opts, "ingest", str(tmp_path / "m.json"))
    res = json.loads(out)
    assert rc == 1 and len(res["stored"]) == 1
    assert res["errors"][0]["field"] == "position.lat" and res["errors"][0]["index"] == 1
    # single object + --image, the store from the environment (MARLOC_STORE_URL wins over MARLOC_CACHE_DIR)
    monkeypatch.setenv("MARLOC_STORE_URL", store_spec.url)
    monkeypatch.setenv("MARLOC_CACHE_DIR", str(tmp_path / "not-this-one"))
    if store_spec.blobs:
        monkeypatch.setenv("MARLOC_BLOBS_DIR", store_spec.blobs)
    (tmp_path / "one.json").write_text(json.dumps(upload_meta("up3", lat=-33.8, lon=151.3)))
    rc, out, _ = run(
        capsys, "cache", "ingest", str(tmp_path / "one.json"), "--image", str(tmp_path / "a.jpg")
    )
    assert rc == 0, out

    rc, out, _ = run(capsys, "cache", "stats")
    stats = json.loads(out)
    assert rc == 0 and stats["references"] == 5 and stats["by_source"] == {"upload": 5}

    rc, out, _ = run(capsys, "cache", "list", "--near=-33.9,151.2", "--radius", "50", "--json")
    listed = json.loads(out)
    assert listed["total"] == 4
    d = [r["distance_m"] for r in listed["references"]]
    assert d == sorted(d)
    rc, out, _ = run(capsys, "cache", "list", "--bbox", "151.0,-34.0,151.25,-33.85", "--limit", "2", "--json")
    assert json.loads(out)["total"] == 4 and len(json.loads(out)["references"]) == 2
    rc, out, err = run(capsys, "cache", "list")
    assert rc == 0 and "tiny/im/0.jpg" in out and "5 matching" in err

    rc, out, _ = run(capsys, "cache", "show", "tiny/im/1.jpg")
    rec = json.loads(out)
    assert rc == 0 and rec["source_id"] == "tiny/im/1.jpg" and rec["camera"]["model"] == "PINHOLE"
    rc, out, _ = run(capsys, "cache", "show", rec["id"])
    assert json.loads(out)["id"] == rec["id"]
    rc, _, err = run(capsys, "cache", "show", "nope")
    assert rc == 1 and "reference_not_found" in err

    rc, out, _ = run(capsys, "cache", "verify")
    assert rc == 0 and "OK" in out
    rc, out, _ = run(capsys, "cache", "delete", rec["id"], "missing-one")
    assert rc == 1 and json.loads(out)["deleted"] == [rec["id"]]
    rc, out, _ = run(capsys, "cache", "gc")
    assert rc == 0
    rc, out, _ = run(capsys, "cache", "verify", "--json")
    assert rc == 0 and json.loads(out)["ok"] is True

    assert not (tmp_path / "not-this-one").exists()
    # corrupt a blob: verify fails with a non-zero exit status
    store = store_spec.open()
    corrupt_blob(store, store.list(limit=1).records[0].image_sha256)
    rc, out, _ = run(capsys, "cache", "verify")
    assert rc == 1 and "ERROR" in out


def test_store_flag_wins_and_cache_is_its_alias(capsys, tmp_path, monkeypatch):
    """Precedence: --store / --cache (flag), then MARLOC_STORE_URL, then MARLOC_CACHE_DIR."""
    a, b, c = (str(tmp_path / n) for n in "abc")
    monkeypatch.setenv("MARLOC_STORE_URL", b)
    monkeypatch.setenv("MARLOC_CACHE_DIR", c)
    for argv, where in ((["--store", a], a), (["--cache", a], a), ([], b)):
        rc, out, _ = run(capsys, "cache", *argv, "stats")
        assert rc == 0 and json.loads(out)["root"] == where
    monkeypatch.delenv("MARLOC_STORE_URL")
    rc, out, _ = run(capsys, "cache", "stats")
    assert json.loads(out)["root"] == c


def _fill(store, n: int) -> None:
    from reference_cache.ingest import ingest_upload

    for i in range(n):
        rec = ingest_upload(
            store, encode(textured_image(160, 120, i)), upload_meta(f"m{i}", lat=47.0 + i * 1e-4), backends=["sift"]
        )
        if i % 3 == 0:
            store.put_global_descriptor(rec.id, "netvlad@test", textured_image(8, 8, i).astype("float32").ravel())


def test_migrate_round_trip_resumable(capsys, tmp_path, store_spec):
    """SQLite -> the backend under test -> a new SQLite: every record, blob and descriptor identical (ids, hashes,
    timestamps), verified; a migration killed with SIGKILL half way finishes when run again."""
    import os
    import signal
    import time

    src_dir = str(tmp_path / "src")
    from reference_cache.stores import open_store

    src = open_store(src_dir)
    _fill(src, 24)
    want = {h.record.id: h.record.to_dict() for h in src.list(limit=100).hits}
    dst = store_spec.open()
    # first attempt: killed after a few atomic batches of one reference
    cmd = [sys.executable, "-m", "service.cli", "cache", "migrate", "--from", src_dir, "--to", store_spec.url,
           "--batch", "1"] + (["--to-blobs", store_spec.blobs] if store_spec.blobs else [])  # fmt: skip
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 120
        while dst.count() < 4 and time.monotonic() < end and p.poll() is None:
            time.sleep(0.05)
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait(30)
    partial = dst.count()
    assert 0 < partial < 24 or p.returncode == 0
    assert dst.verify().ok  # whatever was copied is complete
    rc, out, _ = run(capsys, "cache", "migrate", "--from", src_dir, "--to", store_spec.url,
                     *(["--to-blobs", store_spec.blobs] if store_spec.blobs else []))  # fmt: skip
    rep = json.loads(out)
    assert rc == 0 and rep["verified"] is True, rep
    assert rep["skipped"] >= partial - 1 and rep["copied"] + rep["skipped"] == 24
    # and back into a fresh SQLite folder
    back = str(tmp_path / "back")
    rc, out, _ = run(capsys, "cache", "migrate", "--from", store_spec.url, "--to", back,
                     *(["--from-blobs", store_spec.blobs] if store_spec.blobs else []))  # fmt: skip
    assert rc == 0 and json.loads(out)["verified"] is True and json.loads(out)["copied"] == 24
    got = open_store(back)
    assert {h.record.id: h.record.to_dict() for h in got.list(limit=100).hits} == want
    for rec in got.list(limit=100).records:
        for key in src.global_descriptor_keys(rec.id):
            a = src.load_global_descriptor(src.get(rec.id), key)
            assert a.tobytes() == got.load_global_descriptor(rec, key).tobytes()
    assert sorted(got.stats()["features"]) == sorted(src.stats()["features"])
    # running it again copies nothing
    rc, out, _ = run(capsys, "cache", "migrate", "--from", store_spec.url, "--to", back,
                     *(["--from-blobs", store_spec.blobs] if store_spec.blobs else []))  # fmt: skip
    assert json.loads(out)["copied"] == 0 and json.loads(out)["skipped"] == 24


def test_cli_errors(capsys, tmp_path):
    cache = str(tmp_path / "cache")
    rc, _, err = run(capsys, "cache", "--cache", cache, "ingest-scene", str(tmp_path), "--anchor=1,2")
    assert rc == 1 and "anchor" in err
    rc, _, err = run(capsys, "cache", "--cache", cache, "ingest-scene", str(tmp_path), "--anchor=1,2,3")
    assert rc == 1 and "references.txt" in err
    rc, _, err = run(capsys, "cache", "--cache", cache, "list", "--near=1,2")
    assert rc == 1 and "radius" in err
    rc, _, err = run(capsys, "cache", "--cache", cache, "import-mapillary", "--bbox", "1,2,3")
    assert rc == 1 and "bbox" in err


def test_marloc_entry_point_subprocess(tmp_path):
    """The real console path: ``python -m service.cli cache ... stats``."""
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "cache", "--cache", str(tmp_path / "c"), "stats"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["references"] == 0
