"""The ``marloc`` command. Each subcommand lives in its own module, which exposes ``register(subparsers)``.

- ``marloc cache``  -> :mod:`reference_cache.cli`
- ``marloc serve``  -> :mod:`service.api.cli`
- ``marloc demo``   -> :mod:`service.demo`
- ``marloc bench``  -> ``evaluation/bench/cli.py``, a plugin: an installed package adds subcommands under the
  entry-point group :data:`PLUGIN_GROUP` (``pyproject.toml``), so the product never imports the evaluation code and
  an image built without it (``docker/Dockerfile`` copies no ``evaluation/``) simply has no ``marloc bench``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import entry_points

PLUGIN_GROUP = "marloc.commands"
SUBCOMMAND_MODULES = (
    "reference_cache.cli",
    "service.api.cli",
    "service.demo",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="marloc", description="marloc: map-free visual positioning for AR")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a subcommand whose module is not part of this build
            if exc.name is not None and name.startswith(exc.name):
                continue
            raise
        module.register(sub)
    for ep in sorted(entry_points(group=PLUGIN_GROUP), key=lambda e: e.name):
        try:
            register = ep.load()
        except ModuleNotFoundError as exc:  # registered by the distribution, but its package is not in this build
            if exc.name is not None and ep.module.startswith(exc.name):
                continue
            raise
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
