"""``/docs`` loads nothing from another host: the page and every asset it names are served by the service itself
(the packaged Swagger UI, its licence at ``/docs/LICENSE``) under a Content-Security-Policy of this origin only;
in a real browser (Debian's Chromium, when installed) Swagger UI renders the service's own OpenAPI document and
every request the page makes goes to the service's origin, with no CSP violation."""

from __future__ import annotations

import os
import re
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urljoin, urlsplit

import pytest
import requests
from _infra import absent, module

from tests._api_server import live_server

CHROMIUM = Path(os.environ.get("MARLOC_CHROMIUM", "/usr/bin/chromium"))


class _Refs(HTMLParser):
    """Every URL an HTML page names (src, href, ...), and whether it has inline scripts or styles."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []
        self.inline: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        for name in ("src", "href", "action", "data", "poster", "srcset", "formaction"):
            if a.get(name):
                self.urls.append(a[name])  # type: ignore[arg-type]
        if "style" in a or any(k.startswith("on") for k in a):
            self.inline.append(f"<{tag} {a}>")
        if tag == "style":
            self.inline.append("<style>")
        self._in_script = tag == "script" and not a.get("src")

    def handle_data(self, data: str) -> None:
        if self._in_script and data.strip():
            self.inline.append(data[:80])

    def handle_endtag(self, tag: str) -> None:
        self._in_script = False


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with live_server(cache_dir=tmp_path_factory.mktemp("docs-cache"), workers=1) as srv:
        yield srv


def _same_origin(url: str, base: str) -> bool:
    u, b = urlsplit(urljoin(base + "/docs", url)), urlsplit(base)
    return (u.scheme, u.netloc) == (b.scheme, b.netloc)


def test_docs_page_names_only_this_origin(server):
    r = requests.get(server.url + "/docs", timeout=30)
    assert r.status_code == 200 and r.headers["Content-Type"].startswith("text/html")
    csp = r.headers["Content-Security-Policy"]
    assert "default-src 'none'" in csp and "script-src 'self';" in csp and "unsafe" not in csp
    refs = _Refs()
    refs.feed(r.text)
    assert refs.urls, "the page names no assets"
    assert not refs.inline, refs.inline  # the CSP would block inline code anyway: none is needed
    foreign = [u for u in refs.urls if not _same_origin(u, server.url)]
    assert not foreign, foreign
    # every asset it names is served here, under the same policy
    for u in refs.urls:
        a = requests.get(urljoin(server.url + "/docs", u), timeout=30)
        assert a.status_code == 200, u
        assert a.headers["Content-Security-Policy"] == csp and a.headers["X-Content-Type-Options"] == "nosniff"
        if u.endswith(".css"):  # a stylesheet's url(...) may name no other host either
            hosts = re.findall(r"url\(\s*['\"]?(https?:)?//", a.text)
            assert not hosts, (u, hosts[:3])
    init = requests.get(server.url + "/docs/init.js", timeout=30).text
    assert "validatorUrl: null" in init and not re.search(r"https?://", init)


def test_docs_licence_and_unknown_assets(server):
    lic = requests.get(server.url + "/docs/LICENSE", timeout=30)
    assert lic.status_code == 200 and "Apache License" in lic.text and "Version 2.0" in lic.text
    for name in ("swagger-initializer.js", "..%2Fapp.py", "swagger-ui-bundle.js.map", "index.html"):
        r = requests.get(server.url + "/docs/assets/" + name, timeout=30)
        assert r.status_code == 404, name


def test_docs_render_in_a_browser_without_leaving_the_origin(server):
    sync_playwright = module("playwright.sync_api", "the browser tests drive Chromium with it").sync_playwright
    if not CHROMIUM.exists():
        absent(f"{CHROMIUM} absent (apt-get install chromium)")  # the one guard: skip on a laptop, fail in CI
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page()
            seen: list[str] = []
            console: list[str] = []
            page.on("request", lambda r: seen.append(r.url))
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.goto(server.url + "/docs", wait_until="networkidle", timeout=60_000)
            page.wait_for_selector(".swagger-ui .information-container .title", timeout=30_000)
            assert "marloc" in page.inner_text(".swagger-ui .information-container .title")
            page.wait_for_selector(".opblock-summary-path", timeout=30_000)  # the operations are listed
            assert page.locator(".opblock-summary-path", has_text="/v1/localize").count() >= 1
        finally:
            browser.close()
    foreign = [u for u in seen if not u.startswith("data:") and not _same_origin(u, server.url)]
    assert not foreign, foreign
    assert server.url + "/openapi.json" in seen
    violations = [c for c in console if "Content Security Policy" in c or "Refused to" in c]
    assert not violations, violations
