"""The ``marloc`` command. Each subcommand lives in its own module, which exposes ``register(subparsers)``.

- ``marloc bench``  -> :mod:`service.localization.bench.cli`
- ``marloc cache``  -> :mod:`reference_cache.cli`
- ``marloc serve``  -> :mod:`service.api.cli`
- ``marloc demo``   -> :mod:`service.demo`
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMAND_MODULES = (
    "service.localization.bench.cli",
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
