"""``marloc serve``: run the API with uvicorn on the embedded default (SQLite cache + local worker pool), or as one
stateless replica of a scale-out (``--store postgresql://... [--blobs DIR] --redis URL``).

Keys come from ``MARLOC_ADMIN_API_KEYS`` / ``MARLOC_CLIENT_API_KEYS``. Without keys the service runs
unauthenticated only on a loopback address (and says so); on any other address it refuses to start.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from reference_cache.stores import safe_location
from service.localization.config import _deep_merge

from .logs import setup_logging
from .settings import DEFAULT_CACHE_DIR, Settings, check_bind_allowed


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve",
        help="serve the localization API (uvicorn)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument(
        "--store",
        default=None,
        metavar="URL",
        help="reference store: a folder (SQLite) or postgresql://... (PostGIS; libpq defaults for what the URL "
        f"leaves out); default $MARLOC_STORE_URL, else $MARLOC_CACHE_DIR, else {DEFAULT_CACHE_DIR}",
    )
    p.add_argument("--cache", type=Path, default=None, metavar="DIR", help="alias of --store for a folder")
    p.add_argument(
        "--blobs",
        type=Path,
        default=None,
        metavar="DIR",
        help="image/feature blob folder shared by every replica (default $MARLOC_BLOBS_DIR, else inside the store)",
    )
    p.add_argument(
        "--redis",
        default=None,
        metavar="URL",
        help="redis://host:port/db for shared state and the async-job queue (scale-out; default "
        "$MARLOC_REDIS_URL, else in memory)",
    )
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    p.add_argument("--queue-size", type=int, default=None, help="batches that may wait (default 2 x workers)")
    p.add_argument("--deadline", type=float, default=None, help="seconds a batch may take, queue included (120)")
    p.add_argument("--config", default="default", help="pipeline config name or JSON file (default: default)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="JSON",
        help='pipeline overrides as JSON, e.g. \'{"candidates": {"k": 5}}\' (repeatable)',
    )
    p.add_argument("--log-level", default="INFO")
    p.set_defaults(func=run)


def _overrides(items: list[str]) -> dict | None:
    out: dict = {}
    for s in items:
        out = _deep_merge(out, json.loads(s))
    return out or None


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The settings ``marloc serve ARGS`` runs with: each flag given wins over its environment variable, which
    wins over the default (:meth:`Settings.from_env`; e.g. ``--store`` > ``MARLOC_STORE_URL`` >
    ``MARLOC_CACHE_DIR``). Reads ``os.environ``; raises ValueError for a bad key entry or ``--set`` JSON.
    tests/test_deploy_compose.py resolves the shipped containers' settings through this function."""
    return Settings.from_env(
        host=args.host,
        port=args.port,
        cache_dir=args.cache,
        store_url=args.store,
        blobs_dir=args.blobs,
        redis_url=args.redis,
        workers=args.workers,
        queue_size=args.queue_size,
        deadline_s=args.deadline,
        pipeline_config=args.config,
        pipeline_overrides=_overrides(args.set),
    )


def run(args: argparse.Namespace) -> int:
    import uvicorn  # lazy: every `marloc` command imports this module for its parser; uvicorn only for serve

    from .app import create_app  # lazy: the FastAPI app (~0.8 s to import) only for `marloc serve`
    from .server import uvicorn_config  # lazy: imports uvicorn, which only `marloc serve` needs

    setup_logging(args.log_level)
    log = logging.getLogger("marloc.api")
    from service.localization.pipeline import load_config  # lazy: the pipeline (~1 s) only for serve

    try:  # a bad config fails here, not in every worker
        overrides = _overrides(args.set)
        load_config(args.config, overrides)
    except Exception as exc:
        print(f"marloc serve: invalid pipeline config: {exc}", file=sys.stderr)
        return 2
    try:
        settings = settings_from_args(args)
    except ValueError as exc:  # e.g. a bad key entry: the message names it by identity, never by the key
        print(f"marloc serve: invalid settings: {exc}", file=sys.stderr)
        return 2
    why = check_bind_allowed(settings)
    if why:
        print(f"marloc serve: {why}", file=sys.stderr)
        return 2
    if not settings.auth_enabled:
        msg = (
            f"no API keys configured: serving UNAUTHENTICATED on {settings.host} (development mode, loopback "
            "only); set MARLOC_ADMIN_API_KEYS / MARLOC_CLIENT_API_KEYS to require keys"
        )
        print(f"marloc serve: WARNING: {msg}", file=sys.stderr)
        log.warning(msg)
    print(
        f"marloc serve: http://{settings.host}:{settings.port} store={safe_location(settings.store_location)} "
        f"workers={settings.workers} queue={settings.queue_size} "
        f"state={'redis ' + settings.redis_prefix if settings.redis_url else 'memory'}",
        file=sys.stderr,
    )
    app = create_app(settings)
    # the header timeout and connection limit of service/api/server.py (uvicorn has neither by default)
    uvicorn.Server(uvicorn_config(app, settings, log_level=args.log_level.lower())).run()
    return 0
