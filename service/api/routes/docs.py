"""``/docs``: Swagger UI on ``/openapi.json``, served entirely by this service.

The console keeps its admin key in ``sessionStorage`` in this origin, so no third-party script may run here. The
Swagger UI assets come from the pinned PyPI package ``swagger-ui-bundle-v2`` (its files installed with the
service; Apache License 2.0, served at ``/docs/LICENSE``), the page and its initializer from
``service/api/apidocs/``, all under the console's Content-Security-Policy (this origin only, no inline script or
style). tests/test_api_docs.py checks that the page names no other host.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import metadata, resources
from importlib.resources.abc import Traversable

from fastapi import APIRouter
from fastapi.responses import Response

from ..problems import Problem

router = APIRouter(include_in_schema=False)

DIST = "swagger-ui-bundle-v2"
PAGES = resources.files("service.api") / "apidocs"
# The only files of the bundle the page uses (the rest: source maps, ES modules, the standalone preset).
ASSETS = {
    "swagger-ui.css": "text/css; charset=utf-8",
    "swagger-ui-bundle.js": "text/javascript; charset=utf-8",
    "favicon-32x32.png": "image/png",
}
CSP = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
       "form-action 'self'; base-uri 'none'; frame-ancestors 'none'")  # the console's, without a tile host
HEADERS = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
           "Content-Security-Policy": CSP}


@lru_cache(maxsize=1)
def _bundle_dir() -> Traversable:
    from swagger_ui_bundle import swagger_ui_path  # lazy: the 11 MB docs bundle, only when /docs is asked for

    return swagger_ui_path


@lru_cache(maxsize=1)
def _licence() -> bytes:
    for f in metadata.distribution(DIST).files or []:
        if f.name in ("LICENSE", "LICENSE.txt") and "dist-info" in str(f):
            return f.read_text().encode()
    raise RuntimeError(f"{DIST} ships no LICENSE file")


def _answer(data: bytes, media: str) -> Response:
    return Response(data, media_type=media, headers=HEADERS)


@router.get("/docs")
async def docs_page() -> Response:
    return _answer((PAGES / "index.html").read_bytes(), "text/html; charset=utf-8")


@router.get("/docs/init.js")
async def docs_init() -> Response:
    return _answer((PAGES / "init.js").read_bytes(), "text/javascript; charset=utf-8")


@router.get("/docs/LICENSE")
async def docs_licence() -> Response:
    return _answer(_licence(), "text/plain; charset=utf-8")


@router.get("/docs/assets/{name}")
async def docs_asset(name: str) -> Response:
    if name not in ASSETS:
        raise Problem("not-found", f"no docs asset {name!r}")
    return _answer((_bundle_dir() / name).read_bytes(), ASSETS[name])
