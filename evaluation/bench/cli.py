"""``marloc bench SCENE_DIR [--queries FILE] [--out DIR] [--config NAME|FILE]``."""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
from pathlib import Path

from service.localization.config import _deep_merge
from service.localization.pipeline import CONFIGS, load_config

from .runner import fix_threads, run_scene


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="localize every query sequence of a scene and score it",
        description="Runs every query sequence of a marloc-queries/1 (or Map-Free) scene; writes poses.txt, "
        "metrics.json (when groundtruth.txt exists) and recall.png.",
    )
    p.add_argument("scene_dir", type=Path, help="scene folder (marloc-queries/1 layout, or Map-Free sNNNNN)")
    p.add_argument("--queries", type=Path, default=None, help="queries file (default SCENE_DIR/queries.json)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default out/bench/<scene>-<config>)")
    p.add_argument("--config", default="default", help=f"named config ({', '.join(sorted(CONFIGS))}) or a JSON file")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="JSON",
        help='extra overrides as a JSON object, e.g. \'{"candidates": {"k": 1}}\' (repeatable)',
    )
    p.add_argument("--limit", type=int, default=None, help="only the first N sequences")
    p.add_argument("--threads", type=int, default=2, help="OpenCV threads (fixed for reproducibility)")
    p.add_argument("--mapfree-window", type=int, default=None, help="Map-Free: query windows of N frames")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING)
    fix_threads(args.threads)
    overrides: dict = {}
    for s in args.set:
        overrides = _deep_merge(overrides, json.loads(s))
    cfg = load_config(args.config, overrides or None)
    scene_dir = args.scene_dir
    if not scene_dir.is_dir():
        print(f"marloc bench: no such scene folder {scene_dir}", file=sys.stderr)
        return 2
    out = args.out or Path("out") / "bench" / f"{scene_dir.name}-{cfg.name}"
    run = run_scene(
        scene_dir, cfg, out, args.queries, args.limit, not args.no_progress, mapfree_window=args.mapfree_window
    )
    summary = {
        "out": str(run.out_dir),
        "seconds_per_sequence_median": float(statistics.median(run.seconds)) if run.seconds else None,
    }
    if run.metrics:
        keys = [
            "pct_localized",
            "median_t_cm_localized",
            "median_r_deg_localized",
            "precision_50cm_5deg",
            "recall_10cm_1deg",
            "recall_25cm_2deg",
            "recall_50cm_5deg",
            "recall_100cm_10deg",
        ]
        summary.update({k: run.metrics.get(k) for k in keys})
    print(json.dumps(summary, indent=1))
    return 0
