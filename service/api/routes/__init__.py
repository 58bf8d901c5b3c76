"""The API's routes, one module per resource; :func:`install_routes` adds them all to an app.

Each route module reads top to bottom as: limits -> auth -> parse -> submit -> convert; shared plumbing
(problem answers, auth, limits) lives once, outside the routes. A new resource is a new module here plus one
line in :func:`install_routes`.
"""

from __future__ import annotations

from fastapi import FastAPI

from . import console, docs, health, imports, localize, operations, oscp, references, registration


def install_routes(app: FastAPI) -> None:
    """Add every route module's routes to ``app``."""
    app.include_router(health.router)
    app.include_router(localize.router)
    app.include_router(oscp.router)
    app.include_router(references.router)
    app.include_router(imports.router)
    app.include_router(registration.router)
    app.include_router(operations.router)
    app.include_router(console.router)
    app.include_router(docs.router)
