"""The operator console: one static page and its assets at ``/console`` (no key needed to load them; every data
call the page makes goes to the documented ``/v1/admin`` endpoints with the admin key the operator types in).

Everything ships in the package (``service/api/console/``): no CDN, no external font. The answers carry a
Content-Security-Policy that lets the page talk to this origin only (plus the tile server when the operator
configured a map background with ``MARLOC_CONSOLE_TILE_URL``).
"""

from __future__ import annotations

from importlib import resources
from urllib.parse import urlsplit

from fastapi import APIRouter, Request
from fastapi.responses import Response

from ..problems import Problem

router = APIRouter(include_in_schema=False)

ASSETS = resources.files("service.api") / "console"
MEDIA_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
               ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}


def _asset_names() -> frozenset[str]:
    return frozenset(p.name for p in ASSETS.iterdir() if p.is_file() and p.name.rsplit(".", 1)[-1] in
                     {k.lstrip(".") for k in MEDIA_TYPES})


NAMES = _asset_names()


def _csp(request: Request) -> str:
    img = "'self' data:"
    tile = getattr(request.app.state.settings, "console_tile_url", None)
    if tile:
        u = urlsplit(tile)
        if u.scheme in ("http", "https") and u.netloc:
            img += f" {u.scheme}://{u.netloc}"
    return (f"default-src 'none'; script-src 'self'; style-src 'self'; img-src {img}; connect-src 'self'; "
            "form-action 'self'; base-uri 'none'; frame-ancestors 'none'")


def _serve(request: Request, name: str) -> Response:
    if name not in NAMES:
        raise Problem("not-found", f"no console asset {name!r}")
    data = (ASSETS / name).read_bytes()
    media = MEDIA_TYPES["." + name.rsplit(".", 1)[-1]]
    return Response(data, media_type=media, headers={
        "Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
        "Content-Security-Policy": _csp(request)})


@router.get("/console")
@router.get("/console/")
async def console_page(request: Request) -> Response:
    return _serve(request, "index.html")


@router.get("/console/{name}")
async def console_asset(request: Request, name: str) -> Response:
    return _serve(request, name)
