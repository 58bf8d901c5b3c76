"""A full disk, for real: the store lives on a 2 MB tmpfs this test mounts (as root; skipped with the reason where
mounting is not permitted), and references are uploaded through a real server until the disk is full.

Checked: the answer that hits the full disk is 507 with an ``insufficient-storage`` problem body that names no
path; nothing of it was stored (no row, no partial file under ``blobs/tmp``); every reference answered 201 is
complete (deep verify); the server stays ready; a delete on the full disk is 204 or 507, never a 500; once space is
freed the same server, without a restart, stores and deletes again. Backends: ``sqlite`` (database and blobs on
the tmpfs) and ``postgres-files`` (PostgreSQL metadata, blob folder on the tmpfs). Nothing is patched: the kernel
says ENOSPC, SQLite says SQLITE_FULL.
"""

from __future__ import annotations

import base64
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest
import requests
from _api_server import LiveServer
from _cache_helpers import encode, upload_meta
from _store_backends import new_database

from reference_cache.stores import open_store
from service.api.settings import Settings


@pytest.fixture()
def tmpfs(tmp_path):
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN): {r.stderr.strip()[:200]}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _noise_jpeg(seed: int) -> bytes:
    """A 320x240 JPEG of noise (~60 KB: fills 2 MB in a few dozen uploads)."""
    rng = np.random.default_rng(seed)
    return encode(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8))


def _body(i: int) -> dict:
    meta = upload_meta(f"full-{i}", lat=47.0 + i * 1e-5, width=320, height=240)
    return {**meta, "image_base64": base64.b64encode(_noise_jpeg(i)).decode()}


@pytest.mark.parametrize("kind", ["sqlite", "postgres-files"])
def test_full_disk_gives_507_and_leaves_nothing_half_written(tmpfs: Path, kind: str):
    drop = None
    if kind == "sqlite":
        settings = Settings(cache_dir=tmpfs / "cache", workers=1)
        blobs_root = tmpfs / "cache" / "blobs"
    else:
        url, drop = new_database()
        settings = Settings(store_url=url, blobs_dir=tmpfs / "blobs", workers=1)
        blobs_root = tmpfs / "blobs"
    ballast = tmpfs / "ballast"  # what the operator will delete to free space
    ballast.write_bytes(b"\0" * 300_000)
    srv = LiveServer(settings).start()
    try:
        stored: list[str] = []
        full = None
        for i in range(200):
            r = requests.post(srv.url + "/v1/admin/references", json=_body(i), timeout=60)
            if r.status_code == 201:
                stored.append(r.json()["id"])
                continue
            full = (i, r)
            break
        assert full is not None, "the 2 MB disk never filled up"
        i_full, r = full
        assert r.status_code == 507, r.text
        body = r.json()
        assert r.headers["content-type"].startswith("application/problem+json")
        assert body["type"].endswith("/insufficient-storage") and body["status"] == 507
        assert str(tmpfs) not in body["detail"]  # no path in the detail (only an admin sees "internal")
        assert len(stored) >= 3
        # nothing half-written: no partial file, no row of the refused upload, every stored record complete
        assert list((blobs_root / "tmp").iterdir()) == []
        assert requests.get(srv.url + "/readyz", timeout=10).status_code == 200
        st = open_store(settings.store_location, blobs=settings.blobs_dir)
        try:
            assert st.get_by_source("upload", f"full-{i_full}") is None
            assert st.count() == len(stored)
            rep = st.verify(deep=True)
            assert rep.ok, rep.errors
            assert rep.garbage["partial_writes"] == 0
            for ref_id in stored:
                rec = st.get(ref_id)
                assert rec is not None and st.load_image(rec).shape == (240, 320, 3)
            # the full disk keeps refusing, cleanly: uploads 507; a delete may need space too (SQLite's WAL): 507
            # then, never a 500, and nothing changes
            r2 = requests.post(srv.url + "/v1/admin/references", json=_body(10_000), timeout=60)
            assert r2.status_code == 507, r2.text
            r_del = requests.delete(srv.url + f"/v1/admin/references/{stored[0]}", timeout=30)
            assert r_del.status_code in (204, 507), r_del.text
            if r_del.status_code == 204:
                stored.pop(0)
            assert st.count() == len(stored) and st.verify(deep=True).ok
            # the operator frees space: the same server (no restart) stores again, and deletes work
            ballast.unlink()
            r3 = requests.post(srv.url + "/v1/admin/references", json=_body(20_000), timeout=60)
            assert r3.status_code == 201, r3.text
            for ref_id in stored[: len(stored) // 2]:
                assert requests.delete(srv.url + f"/v1/admin/references/{ref_id}", timeout=30).status_code == 204
            st.gc()
            r4 = requests.post(srv.url + "/v1/admin/references", json=_body(30_000), timeout=60)
            assert r4.status_code == 201, r4.text
            rep = st.verify(deep=True)
            assert rep.ok and rep.garbage == {"unreferenced_files": 0, "partial_writes": 0}, rep.to_dict()
        finally:
            st.close()
    finally:
        srv.stop()
        if drop is not None:
            drop()


def test_full_disk_leaves_no_partial_file_in_the_blob_store(tmpfs: Path):
    """The blob layer alone: a blob larger than the free space raises StorageFullError and removes its temporary
    file; smaller blobs still fit afterwards."""
    from reference_cache.backends.blobs import LocalBlobStore
    from reference_cache.errors import StorageFullError

    blobs = LocalBlobStore(tmpfs / "b")
    small = blobs.put(uuid.uuid4().bytes * 1000)
    with pytest.raises(StorageFullError):
        blobs.put(np.random.default_rng(0).bytes(3 * 2**20))
    assert list(blobs.iter_temporaries()) == []
    assert list(blobs.iter_digests()) == [small]
    assert blobs.get(blobs.put(b"still fits"), verify=True) == b"still fits"
