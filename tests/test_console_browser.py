"""The operator console in a real browser: Playwright for Python driving Debian's Chromium (``/usr/bin/chromium``,
headless), against a real ``marloc serve`` (subprocess on loopback, own cache, an admin and a client key) into
which ``marloc demo`` ingested the shipped sample and replayed its two batches, and a fake Mapillary Graph API on
127.0.0.1 (``MARLOC_MAPILLARY_API_BASE``, operator configuration; its CDN answers slowly, so an import can be
cancelled mid-way).

It logs in, sees the reference count and the batches, opens a batch and sees its frames on the plot, starts and
cancels an import, fails cleanly with a wrong key and with a client key, and records every request the page makes:
all must go to the service's own origin. Screenshots go to ``out/console-screenshots/`` (and the test's tmp dir).

Skipped with a reason when Chromium or Playwright is absent (a laptop); a failure when ``CI=true``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from http.server import ThreadingHTTPServer
from pathlib import Path
from urllib.parse import urlsplit

import pytest
import requests
from _infra import absent

from tests._api_server import installed, marloc_serve
from tests.test_cache_mapillary import LAT0, LON0, TOKEN, FakeGraph, make_handler, populate

CHROMIUM = Path(os.environ.get("MARLOC_CHROMIUM", "/usr/bin/chromium"))
ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "out" / "console-screenshots"
ADMIN, CLIENT = "console-admin-key-42", "console-client-key-42"
SLOW_THUMB_S = 0.4


def _need_browser() -> None:
    why = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        why = "playwright is not installed (pip install -e '.[test]')"
    if why is None and not CHROMIUM.exists():
        why = f"{CHROMIUM} absent (apt-get install chromium)"
    if why is not None:
        absent(why)


@pytest.fixture(scope="module")
def graph():
    """The fake Graph API with 24 importable images whose thumbnails take SLOW_THUMB_S each."""
    g = FakeGraph(max_limit=2000, page_size=50)
    populate(g, n_good=24)
    for i in range(24):  # a second place, for the import that gets cancelled
        g.add(str(2000000000000000 + i), LAT0 + 0.02 + 1e-5 * i, LON0 + 1e-5 * i, 15.0 * i, 200 + i)
    base = make_handler(g)

    class Slow(base):  # type: ignore[misc, valid-type]
        def do_GET(self) -> None:  # noqa: N802
            if self.path.startswith("/thumbs/"):
                time.sleep(SLOW_THUMB_S)
            super().do_GET()

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Slow)
    g.base = f"http://127.0.0.1:{srv.server_address[1]}"
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    yield g
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def server(graph, tmp_path_factory):
    """``marloc serve`` with the sample ingested and its two batches replayed by ``marloc demo``."""
    _need_browser()
    tmp = tmp_path_factory.mktemp("console")
    env = dict(MARLOC_ADMIN_API_KEYS=ADMIN, MARLOC_CLIENT_API_KEYS=CLIENT, MARLOC_MAPILLARY_API_BASE=graph.base,
               MARLOC_MAPILLARY_ALLOW_HTTP_LOOPBACK="1", MARLOC_MAPILLARY_IMAGE_HOSTS=graph.cdn_host)
    with marloc_serve(tmp, env) as url:
        demo_env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
        demo = subprocess.run([installed("marloc"), "demo", "--server", url, "--api-key", ADMIN], capture_output=True,
                              text=True, timeout=600, env=demo_env)
        assert demo.returncode == 0, demo.stdout + demo.stderr
        yield url


@pytest.fixture()
def page(server, tmp_path):
    """A fresh headless Chromium page; ``page.requests`` records every URL it asks for."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox"])
        ctx = browser.new_context(viewport={"width": 1400, "height": 900})
        pg = ctx.new_page()
        seen: list[str] = []
        pg.on("request", lambda r: seen.append(r.url))
        pg.requests = seen  # type: ignore[attr-defined]
        pg.shot = lambda name: _shot(pg, tmp_path, name)  # type: ignore[attr-defined]
        try:
            yield pg
        finally:
            origin = urlsplit(server)
            foreign = [u for u in seen if not u.startswith("data:")
                       and (urlsplit(u).scheme, urlsplit(u).netloc) != (origin.scheme, origin.netloc)]
            ctx.close()
            browser.close()
        assert not foreign, f"requests to other origins: {foreign}"


def _shot(pg, tmp_path: Path, name: str) -> Path:
    SHOTS.mkdir(parents=True, exist_ok=True)
    path = SHOTS / f"{name}.png"
    pg.screenshot(path=str(path), full_page=True)
    shutil.copy(path, tmp_path / path.name)
    return path


def _login(pg, url: str, key: str) -> None:
    pg.goto(url + "/console")
    pg.fill("#key", key)
    pg.click("#login-button")


def test_console_page_and_assets_need_no_key(server):
    for path in ("/console", "/console/console.js", "/console/console.css"):
        r = requests.get(server + path, timeout=10)
        assert r.status_code == 200, path
        assert "default-src 'none'" in r.headers["Content-Security-Policy"]
    assert requests.get(server + "/console/../settings.py", timeout=10).status_code == 404
    for path in ("/v1/admin/coverage", "/v1/admin/traffic", "/v1/admin/operations"):
        assert requests.get(server + path, timeout=10).status_code == 401
        assert requests.get(server + path, headers={"Authorization": f"Bearer {CLIENT}"}, timeout=10).status_code == 403


def test_wrong_key_and_client_key_fail_cleanly(server, page):
    _login(page, server, "not-a-key")
    err = page.locator("#login-error")
    err.wait_for(state="visible")
    assert "Wrong key" in err.inner_text()
    assert page.locator("#tabs").is_hidden() and page.locator("#coverage").is_hidden()
    assert page.evaluate("sessionStorage.getItem('marloc.adminKey')") is None
    page.shot("wrong-key")
    page.fill("#key", CLIENT)
    page.click("#login-button")
    page.wait_for_function("() => document.querySelector('#login-error').textContent.includes('403')")
    assert page.locator("#tabs").is_hidden()


def test_coverage_and_traffic(server, page):
    _login(page, server, ADMIN)
    hdr = {"Authorization": f"Bearer {ADMIN}"}
    total = requests.get(f"{server}/v1/admin/coverage", headers=hdr, timeout=10).json()["total"]
    page.wait_for_function(f"() => document.querySelector('#ref-count').textContent === '{total}'")
    assert page.evaluate("sessionStorage.getItem('marloc.adminKey')") == ADMIN
    assert page.evaluate("localStorage.length") == 0  # the key is kept for this tab only
    page.locator("#areas tbody tr", has_text="48.1495").click()  # the sample's area (an import may add others)
    page.wait_for_function("() => document.querySelector('#areas tbody tr.selected').textContent.includes('48.1495')")
    refs = page.locator("#plot circle.ref")
    assert refs.count() == 3
    refs.first.click()
    detail = page.locator("#ref-detail")
    assert "CC-BY-4.0" in detail.inner_text() and "sample-office/" in detail.inner_text()
    page.shot("coverage")

    page.click("nav button[data-tab=traffic]")
    rows = page.locator("#batches tbody tr[data-batch-id]")
    rows.first.wait_for()
    assert rows.count() == 2
    text = page.locator("#batches tbody").inner_text()
    assert "sample-office/q00" in text and "sample-office/q01" in text and "marloc-demo/q00" in text
    page.locator("#batches tbody tr", has_text="sample-office/q00").click()
    page.locator("#batch-detail").wait_for(state="visible")
    page.wait_for_selector("#batch-plot [data-frame]")
    batch_id = page.locator("#batches tbody tr.selected").get_attribute("data-batch-id")
    entry = requests.get(f"{server}/v1/admin/traffic/{batch_id}", headers={"Authorization": f"Bearer {ADMIN}"},
                         timeout=10).json()
    n_loc = sum(f["status"] == "localized" for f in entry["frames"])
    n_prop = sum(f["status"] == "propagated" for f in entry["frames"])
    assert n_loc >= 1
    assert page.locator("#batch-plot circle.frame-loc").count() == n_loc  # localized: filled circles
    assert page.locator("#batch-plot rect.frame-prop").count() == n_prop  # propagated: hollow squares
    assert page.locator("#batch-plot circle.ref.used").count() == len(entry["references_used"]) >= 1
    assert page.locator("#batch-frames tbody tr").count() == 7
    page.shot("traffic-batch")


def _start_import(page, lat: float, lon: float) -> object:
    """Open Operations, start a Mapillary import of a small bbox around (lat, lon) from the form; its table row."""
    page.click("nav button[data-tab=operations]")
    page.wait_for_function("() => document.querySelector('#hour-summary').textContent.includes('batches')")
    before = page.locator("#imports tbody tr[data-job-id]").count()
    page.fill("#imp-bbox", f"{lon - 1e-3},{lat - 1e-3},{lon + 1e-3},{lat + 1e-3}")
    page.fill("#imp-token", TOKEN)
    page.fill("#imp-limit", "100")
    page.click("#import-form button[type=submit]")
    page.wait_for_function(f"() => document.querySelectorAll('#imports tbody tr[data-job-id]').length > {before}")
    row = page.locator("#imports tbody tr[data-job-id]").first  # newest first
    page.wait_for_function(
        "() => { const r = document.querySelector('#imports tbody tr[data-job-id]');"
        " return r && r.querySelector('.job-status').textContent === 'running'"
        " && r.querySelector('button.cancel'); }",
        timeout=60_000,
    )
    return row


def _job(server: str, job_id: str) -> dict:
    return requests.get(f"{server}/v1/admin/imports/{job_id}", headers={"Authorization": f"Bearer {ADMIN}"},
                        timeout=10).json()


def test_operations_shows_the_service_and_an_import_to_its_end(server, page, graph):
    _login(page, server, ADMIN)
    page.wait_for_selector("#tabs:not([hidden])")
    row = _start_import(page, LAT0, LON0)
    assert "2 batches, 13 frames" in page.locator("#hour-summary").inner_text()
    assert '"features"' in page.locator("#config").inner_text()
    assert page.locator("#hour-chart rect.bar").count() >= 1
    page.wait_for_function(  # the progress bar moves while the (slow) import runs
        "() => { const b = document.querySelector('#imports tbody tr[data-job-id] .progress > div');"
        " return b && parseFloat(b.style.width) > 0; }",
        timeout=60_000,
    )
    page.shot("operations-import-running")
    page.wait_for_function(
        "() => document.querySelector('#imports tbody tr[data-job-id] .job-status').textContent === 'succeeded'",
        timeout=120_000,
    )
    job = _job(server, row.get_attribute("data-job-id"))
    assert job["status"] == "succeeded" and job["progress"]["done"] == 24
    assert TOKEN not in page.content()
    page.shot("operations")
    page.click("nav button[data-tab=coverage]")  # the imported area appears beside the sample's
    page.wait_for_function("() => document.querySelectorAll('#areas tbody tr').length >= 2")
    assert "mapillary" in page.locator("#sources").inner_text()


def test_operations_cancel_an_import(server, page, graph):
    _login(page, server, ADMIN)
    page.wait_for_selector("#tabs:not([hidden])")
    row = _start_import(page, LAT0 + 0.02, LON0)  # the second set of images: nothing of it is cached yet
    row.locator("button.cancel").click()
    page.wait_for_function(
        "() => document.querySelector('#imports tbody tr[data-job-id] .job-status').textContent === 'cancelled'",
        timeout=60_000,
    )
    job_id = row.get_attribute("data-job-id")
    assert _job(server, job_id)["status"] == "cancelled"
    hdr = {"Authorization": f"Bearer {ADMIN}"}
    time.sleep(3 * SLOW_THUMB_S)  # nothing more is imported once cancelled
    n1 = requests.get(f"{server}/v1/admin/coverage?lat={LAT0 + 0.02}&lon={LON0}", headers=hdr, timeout=10).json()
    time.sleep(3 * SLOW_THUMB_S)
    n2 = requests.get(f"{server}/v1/admin/coverage?lat={LAT0 + 0.02}&lon={LON0}", headers=hdr, timeout=10).json()
    assert len(n1["references"]) == len(n2["references"]) < 24
    page.shot("operations-import-cancelled")


def test_keyless_development_mode_takes_any_word(tmp_path):
    """Without any key configured (loopback only) the console logs in with any word, as the README says."""
    _need_browser()
    from playwright.sync_api import sync_playwright

    from tests._api_server import live_server

    with live_server(cache_dir=tmp_path / "cache", workers=1) as srv, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox"])
        try:
            pg = browser.new_page()
            seen: list[str] = []
            pg.on("request", lambda r: seen.append(r.url))
            _login(pg, srv.url, "anything")
            pg.wait_for_function("() => document.querySelector('#ref-count').textContent === '0'")
            assert "No references yet" in pg.locator("#coverage-title").inner_text()
            pg.click("nav button[data-tab=traffic]")
            pg.wait_for_function("() => document.querySelector('#batches tbody').textContent.includes('No batches')")
            assert all(u.startswith(srv.url + "/") for u in seen), seen
        finally:
            browser.close()


def test_map_background_only_when_the_operator_configures_tiles(tmp_path):
    """With ``console_tile_url`` set, the coverage plot draws slippy-map tiles from that server (here a tile
    server on another loopback port, which the page's CSP then allows) under the references; nothing else."""
    _need_browser()
    from http.server import BaseHTTPRequestHandler

    from marloc_client import MarlocClient
    from playwright.sync_api import sync_playwright

    from service.demo import default_sample_dir, load_sample, sample_reference_items
    from tests._api_server import live_server

    tile_paths: list[str] = []
    png = (ROOT / "docs" / "console.png").read_bytes()  # any PNG will do as a tile

    class Tiles(BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

        def do_GET(self) -> None:  # noqa: N802
            tile_paths.append(self.path)
            self.send_response(200)
            self.send_header("Content-Type", "image/png")
            self.send_header("Content-Length", str(len(png)))
            self.end_headers()
            self.wfile.write(png)

    tiles = ThreadingHTTPServer(("127.0.0.1", 0), Tiles)
    threading.Thread(target=tiles.serve_forever, daemon=True).start()
    template = f"http://127.0.0.1:{tiles.server_address[1]}/{{z}}/{{x}}/{{y}}.png"
    try:
        with live_server(cache_dir=tmp_path / "cache", workers=1, admin_keys=frozenset({ADMIN}),
                         console_tile_url=template, console_tile_attribution="© test tiles") as srv:
            sample = load_sample(default_sample_dir())
            MarlocClient(srv.url, ADMIN).upload_references(sample_reference_items(default_sample_dir(), sample))
            assert f"127.0.0.1:{tiles.server_address[1]}" in requests.get(
                srv.url + "/console", timeout=10).headers["Content-Security-Policy"]
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox"])
                try:
                    pg = browser.new_page()
                    _login(pg, srv.url, ADMIN)
                    pg.wait_for_selector("#plot g.tiles image")
                    hrefs = pg.eval_on_selector_all("#plot g.tiles image",
                                                    "els => els.map(e => e.getAttribute('href'))")
                    assert hrefs and all(h.startswith(template.split("{z}")[0]) and h.endswith(".png") for h in hrefs)
                    assert "© test tiles" in pg.locator("#plot").text_content()
                    pg.screenshot(path=str(tmp_path / "tiles.png"))
                    end = time.monotonic() + 10
                    while not tile_paths and time.monotonic() < end:
                        time.sleep(0.1)
                    z, x, y = tile_paths[0].strip("/").removesuffix(".png").split("/")
                    assert int(z) >= 15  # a few metres of office: the deepest zooms
                finally:
                    browser.close()
    finally:
        tiles.shutdown()
        tiles.server_close()
