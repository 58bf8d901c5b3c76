"""Latency of one batch through the HTTP API on the dev scenes, and how the cost grows (issue "Speed: a 10-frame
batch in under a second on two CPU cores").

    python bench/latency.py                                       # default config, all dev scenes, 2 workers
    python bench/latency.py --configs default,reference --subset reference=3
    python bench/latency.py --configs default,xfeat --k 1 --scenes kitti00,tum-rpy --limit 4
    python bench/latency.py --sweep                               # synthetic N x K grid + cache-size scaling
    python bench/latency.py --quick                               # smoke test: 1 scene, 1 sequence, tiny sweep

**API part** (default). For every ``--configs`` entry (a name of ``service.localization.pipeline.CONFIGS`` or a
JSON config file) it starts ``marloc serve`` (keyless, 127.0.0.1, a free port, a fresh temporary cache,
``--workers W``, ``--config NAME`` plus ``--set '{"candidates": {"k": K}}'`` with ``--k``, a long
``--deadline``). For every scene, in turn: the scene's references are ingested with the client library
(geo-registered at an anchor, exactly like ``marloc-client ingest-scene``); one warm-up request per worker is sent
concurrently and not counted (so every worker has fitted its per-reference-set state and the reference features
are in the cache); then every query sequence (up to the config's limit) is POSTed to ``/v1/localize`` one at a
time, sequentially like one headset, as ``marloc-client replay`` sends it (multipart, images as stored, no prior),
timing each request wall-clock at the client. Then the scene's references are deleted, so the next scene's
requests (without a prior the service uses every reference of the cache) see only their own references.
Answers are converted back to the scene frame like ``marloc-client replay`` (``result_lines``) and scored with
``evaluation.metrics`` against the scene's ``groundtruth.txt``. The peak resident memory (VmHWM) of each
worker process of the server is read from ``/proc`` after every request.

Per config it prints a table and writes (``--out``, JSON) the median / p95 seconds per batch (client-measured,
overall and per scene), the medians of the per-stage ``timings`` of the answers, recall@(0.25 m, 2°) and the
fraction of localized frames per scene, the peak RSS of each worker, the config name / hash the server reported
and the machine. ``--subset NAME=N`` runs config NAME on the first N sequences of each scene only; every config
is also summarised on the sequences all configs ran (the *common subset*), with the ratio of its median seconds
per batch to the baseline's (``reference`` when measured, else the slowest config).

**Sweep** (``--sweep``, no shared data needed). In process, with synthetic scenes rendered by
``evaluation.synthetic``: seconds per batch (and per stage, from ``BatchResult.timings``) for N = 5,
10, 20 frames at K = 3 and K = 1, 3, 10 candidates at N = 10 (``--sweep-grid full``: all nine; one batch of max N
frames and 10 references, the first N frames; warm reference features and candidate index, as in a running
worker); and candidate-selection time with 10^3, 10^4, 10^5 references in an SQLite reference cache filled like
``bench/cache_query.py`` (constant density, so the area around a prior always holds about the same number of
references; the records an area query returns get a real pose and features): the service's own path, i.e.
``service.api.localize_flow.choose_references`` (radius query around the prior's snapped area centre), the worker's lazy
``to_reference_views`` plus the reads of the features the batch uses, the candidates' (from the cache through the
worker's feature LRU: "views"), and the pipeline's ``RetrievalStage.select`` (spatial filter by the prior, then
VLAD; on the first prior of an area it builds the index, reading every area reference's features: "cold"), with
the log-log slope of each against the cache size (< 1: sublinear; ~0: flat).

Everything runs on 127.0.0.1 and in temporary folders; ``--quick`` is a few minutes at most on 2 cores.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import requests

REPO = Path(__file__).resolve().parents[1]
for _p in (REPO, REPO / "clients" / "python", REPO / "bench"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _serve import proc_status_kb, serve, worker_pids  # noqa: E402
from marloc_client import MarlocAPIError, MarlocClient  # noqa: E402
from marloc_client.cli import result_lines, scene_reference_items, sequence_request  # noqa: E402
from marloc_client.scene import read_intrinsics, read_queries, scene_name  # noqa: E402

DATA = REPO.parent / "shared" / "data"
SCENES = ("kitti00", "strecha-fountain", "strecha-herzjesus", "tum-longoffice", "tum-rpy")
ANCHOR = (47.37, 8.54, 400.0)  # the e2e test's anchor: far from the origin, so answers go through ECEF / ENU
DEFAULT_OUT = REPO / "out" / "bench" / "latency.json"
DEFAULT_SWEEP_OUT = REPO / "out" / "bench" / "latency_sweep.json"
RECALL_KEY = "recall_25cm_2deg"
QUICK_SCENE = "tum-longoffice"  # the cheapest dev scene per sequence (3 references, 640x480, 6-7 frames)


# ---------------------------------------------------------------------------------------------- small helpers


def percentile(values: Sequence[float], q: float) -> float | None:
    """The ``q``-th percentile (0..100, linear interpolation) or None when empty."""
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else None


def summary(values: Sequence[float]) -> dict[str, Any]:
    """n, median, p95, mean, min, max of ``values`` (seconds); None entries when empty."""
    v = [float(x) for x in values]
    return {
        "n": len(v),
        "median": percentile(v, 50),
        "p95": percentile(v, 95),
        "mean": float(np.mean(v)) if v else None,
        "min": min(v) if v else None,
        "max": max(v) if v else None,
    }


def loglog_slope(xs: Sequence[float], ys: Sequence[float | None]) -> float | None:
    """Slope of log(y) against log(x) (least squares); None with fewer than two positive points."""
    pts = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None and x > 0 and y > 0]
    if len(pts) < 2 or len({x for x, _ in pts}) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return round(float(np.polyfit(x, y, 1)[0]), 3)


def code_version() -> dict[str, Any]:
    """The commit measured and whether the tree had uncommitted changes (others may be editing the pipeline)."""
    import subprocess

    out: dict[str, Any] = {}
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        run = {"cwd": REPO, "capture_output": True, "text": True, "timeout": 30}
        out["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], **run).stdout.strip() or None
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], **run).stdout
        out["modified_files"] = sorted(line[3:] for line in status.splitlines() if line.strip())
    return out


def machine_info() -> dict[str, Any]:
    """The machine the numbers come from."""
    info: dict[str, Any] = {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
    }
    with contextlib.suppress(OSError, AttributeError):
        info["load_avg"] = [round(v, 2) for v in os.getloadavg()]
    with contextlib.suppress(OSError, StopIteration):
        info["cpu_model"] = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    return info


def fmt(v: float | None, digits: int = 2) -> str:
    """A number for the tables ("-" for None)."""
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


# ---------------------------------------------------------------------------------------------- API part


@dataclasses.dataclass
class SceneData:
    """One dev scene as the client sees it."""

    name: str
    root: Path
    sequences: list[dict[str, Any]]  # in the order marloc-client replay sends them
    cams: dict[str, Any]
    meta: dict[str, Any]

    @property
    def groundtruth(self) -> Path:
        return self.root / "groundtruth.txt"


def load_scene(root: Path, queries_file: str) -> SceneData:
    """Read a marloc-queries/1 scene (queries ``queries_file``) with the client library."""
    data = read_queries(root, queries_file)
    seqs = list(data["queries"])

    def first_time(i: int) -> tuple[float, int]:  # marloc-client replay's order: first frame's timestamp
        ts = (seqs[i].get("frames") or [{}])[0].get("timestamp")
        return (float(ts) if ts is not None else float(i), i)

    order = sorted(range(len(seqs)), key=first_time)
    return SceneData(
        name=scene_name(root),
        root=root,
        sequences=[seqs[i] for i in order],
        cams=read_intrinsics(root / "intrinsics.txt"),
        meta={k: v for k, v in data.items() if k != "queries"},
    )


@dataclasses.dataclass
class ConfigRun:
    """A configuration to measure through the API."""

    label: str  # the CONFIGS name or the JSON file's stem
    spec: str  # what ``marloc serve --config`` gets
    overrides: dict[str, Any] | None
    max_sequences: int | None  # sequences per scene (None: all)


def parse_configs(text: str, k: int | None, subsets: dict[str, int], limit: int | None) -> list[ConfigRun]:
    """``--configs`` (comma-separated names or JSON files) -> runs with their overrides and sequence limits."""
    from service.localization.pipeline import CONFIGS

    runs: list[ConfigRun] = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        if item in CONFIGS:
            label = item
        elif Path(item).is_file():
            label = Path(item).stem
            item = str(Path(item).resolve())
        else:
            raise SystemExit(f"--configs: {item!r} is neither one of {sorted(CONFIGS)} nor a JSON file")
        if any(r.label == label for r in runs):
            label = f"{label}-{len(runs)}"
        caps = [c for c in (subsets.get(label), limit) if c is not None]
        runs.append(
            ConfigRun(label, item, {"candidates": {"k": k}} if k is not None else None, min(caps) if caps else None)
        )
    unknown = set(subsets) - {r.label for r in runs}
    if unknown:
        raise SystemExit(f"--subset names configs that are not measured: {sorted(unknown)}")
    return runs


def parse_subsets(items: Sequence[str]) -> dict[str, int]:
    """``--subset reference=3`` (repeatable, or comma-separated) -> {config label: sequences per scene}."""
    out: dict[str, int] = {}
    for item in items:
        for part in (p.strip() for p in item.split(",")):
            if not part:
                continue
            name, sep, n = part.partition("=")
            if not sep or not n.strip().isdigit() or int(n) < 1:
                raise SystemExit(f"--subset: expected NAME=N with N >= 1, got {part!r}")
            out[name.strip()] = int(n)
    return out


def _post(
    client: MarlocClient, scene: SceneData, seq: dict[str, Any], send_device_id: bool = True
) -> tuple[float, int, dict | None, str]:
    """POST one sequence like ``marloc-client replay``; (client seconds, HTTP status (0: no answer), result or
    None, error text). ``send_device_id=False`` for warm-ups, so they leave no continuity state behind."""
    # the request is built (images read) before the clock starts
    req, images = sequence_request(scene.root, seq, scene.cams, scene.meta, send_device_id=send_device_id)
    t0 = time.perf_counter()
    try:
        result = client.localize(req, images)
        return time.perf_counter() - t0, 200, dict(result), ""
    except MarlocAPIError as exc:
        return time.perf_counter() - t0, exc.status, None, str(exc)
    except requests.RequestException as exc:
        return time.perf_counter() - t0, 0, None, f"{type(exc).__name__}: {exc}"


def _sample_rss(server_pid: int, peaks: dict[int, int]) -> None:
    """Update {worker pid: peak resident kB} from VmHWM of the server's current worker processes."""
    for pid in worker_pids(server_pid):
        hwm = proc_status_kb(pid, "VmHWM")
        if hwm is not None:
            peaks[pid] = max(peaks.get(pid, 0), hwm)


def score_scene(scene: SceneData, poses: Path, n_sequences: int) -> dict[str, Any]:
    """score.py's metrics (``evaluation.metrics``) of the first ``n_sequences`` sequences of a scene,
    from a ``poses.txt`` written with ``marloc-client replay``'s ``result_lines``."""
    from evaluation.metrics import compute_metrics, round_like_score
    from service.localization.io.results import read_results
    from service.localization.io.scene import read_pose_file

    seqs = scene.sequences[:n_sequences]
    ids = {str(s["id"]) for s in seqs}
    preds = {key: v for key, v in read_results(poses).items() if key[0] in ids}
    m = compute_metrics(preds, read_pose_file(scene.groundtruth), seqs, scene.name)
    out = round_like_score(m)
    out["fraction_localized"] = round(m["localized"] / m["frames"], 4) if m["frames"] else None
    out["localized_with_inliers"] = m["localized_with_inliers"]
    return out


def stage_medians(records: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Median over the answered requests of every ``timings`` key, plus ``client_overhead`` (client seconds -
    server ``total``: HTTP, multipart, JSON) and ``queue_and_ipc`` (``queue_and_run`` - ``pipeline``)."""
    per_key: dict[str, list[float]] = {}
    for r in records:
        t = r.get("timings") or {}
        for k, v in t.items():
            if isinstance(v, (int, float)):
                per_key.setdefault(k, []).append(float(v))
        if "total" in t:
            per_key.setdefault("client_overhead", []).append(r["seconds"] - float(t["total"]))
        if "queue_and_run" in t and "pipeline" in t:
            per_key.setdefault("queue_and_ipc", []).append(float(t["queue_and_run"]) - float(t["pipeline"]))
    return {k: round(float(np.median(v)), 6) for k, v in per_key.items()}


def run_config(run: ConfigRun, scenes: Sequence[SceneData], args: argparse.Namespace, work: Path) -> dict[str, Any]:
    """Serve one configuration, play every scene through it; the config's section of the report."""
    poses_dir = work / run.label
    records: list[dict[str, Any]] = []
    warmups: list[dict[str, Any]] = []
    peaks: dict[int, int] = {}
    ingest: dict[str, dict[str, Any]] = {}
    server_hwm_kb: int | None = None
    versions: dict[str, str] = {}
    t_start = time.monotonic()
    print(
        f"\n== config {run.label}: marloc serve --config {run.spec}"
        + (f" --set '{json.dumps(run.overrides)}'" if run.overrides else "")
        + f" --workers {args.workers}",
        flush=True,
    )
    with (
        tempfile.TemporaryDirectory(prefix=f"marloc-latency-{run.label}-") as tmp,
        serve(
            Path(tmp) / "cache",
            poses_dir / "serve.log",
            workers=args.workers,
            config=run.spec,
            overrides=run.overrides,
            deadline_s=args.deadline,
            ready_timeout_s=args.ready_timeout,
        ) as srv,
    ):
        client = MarlocClient(srv.url, timeout_s=args.deadline + 60)
        t_ready = time.monotonic() - t_start
        _sample_rss(srv.process.pid, peaks)
        for scene in scenes:
            n = len(scene.sequences) if run.max_sequences is None else min(run.max_sequences, len(scene.sequences))
            t0 = time.perf_counter()
            items = scene_reference_items(scene.root, ANCHOR)
            ids: list[str] = []
            rejected = 0
            for i in range(0, len(items), 16):
                res = client.upload_references(items[i : i + 16])
                rejected += int(res["rejected"])
                ids += [it["id"] for it in res["items"] if it.get("id")]
            ingest[scene.name] = {"references": len(ids), "rejected": rejected, "seconds": time.perf_counter() - t0}
            if rejected:
                print(f"{scene.name}: {rejected} reference(s) refused at ingest", file=sys.stderr)
            # warm-up: one request per worker at once (each worker fits its own per-reference-set state)
            with concurrent.futures.ThreadPoolExecutor(args.workers) as ex:
                futs = [
                    ex.submit(
                        _post,
                        MarlocClient(srv.url, timeout_s=args.deadline + 60),
                        scene,
                        scene.sequences[i % len(scene.sequences)],
                        False,
                    )
                    for i in range(args.workers)
                ]
                for f in futs:
                    sec, status, _, err = f.result()
                    warmups.append({"scene": scene.name, "seconds": sec, "http_status": status, "error": err})
            lines: list[str] = []
            for idx, seq in enumerate(scene.sequences[:n]):
                sec, status, result, err = _post(client, scene, seq)
                rec: dict[str, Any] = {
                    "scene": scene.name,
                    "index": idx,
                    "query_id": seq["id"],
                    "frames": len(seq["frames"]),
                    "seconds": round(sec, 6),
                    "http_status": status,
                }
                if result is not None:
                    lines += result_lines(str(seq["id"]), result, ANCHOR)
                    rec.update(
                        status=result.get("status"),
                        num_localized=result.get("num_localized"),
                        timings=result.get("timings") or {},
                        config_hash=result.get("config_hash"),
                        config_name=(result.get("config") or {}).get("name"),
                    )
                    versions = versions or dict(result.get("versions") or {})
                else:
                    rec["error"] = err
                    print(f"  {seq['id']}: HTTP {status} {err}", file=sys.stderr)
                records.append(rec)
                _sample_rss(srv.process.pid, peaks)
                print(
                    f"  {run.label} {seq['id']:<24} {status} {sec:7.2f} s "
                    f"{rec.get('num_localized', 0)}/{rec['frames']} localized",
                    flush=True,
                )
            poses = poses_dir / scene.name / "poses.txt"
            poses.parent.mkdir(parents=True, exist_ok=True)
            poses.write_text("".join(line + "\n" for line in lines))
            for rid in ids:
                client.delete_reference(rid)
        _sample_rss(srv.process.pid, peaks)
        server_hwm_kb = proc_status_kb(srv.process.pid, "VmHWM")
        server_log = srv.log_path
    ok = [r for r in records if r["http_status"] == 200]
    hashes = sorted({r["config_hash"] for r in ok if r.get("config_hash")})
    names = sorted({r["config_name"] for r in ok if r.get("config_name")})
    per_scene: dict[str, Any] = {}
    for scene in scenes:
        recs = [r for r in records if r["scene"] == scene.name]
        good = [r for r in recs if r["http_status"] == 200]
        per_scene[scene.name] = {
            "sequences": len(recs),
            "frames": sum(r["frames"] for r in recs),
            "errors": len(recs) - len(good),
            "seconds_per_batch": summary([r["seconds"] for r in good]),
            "stage_medians": stage_medians(good),
            "metrics": score_scene(scene, poses_dir / scene.name / "poses.txt", len(recs)),
            "poses": str(poses_dir / scene.name / "poses.txt"),
        }
        per_scene[scene.name][RECALL_KEY] = per_scene[scene.name]["metrics"][RECALL_KEY]
        per_scene[scene.name]["fraction_localized"] = per_scene[scene.name]["metrics"]["fraction_localized"]
    return {
        "label": run.label,
        "config": run.spec,
        "overrides": run.overrides,
        "max_sequences_per_scene": run.max_sequences,
        "config_name": names[0] if len(names) == 1 else names,
        "config_hash": hashes[0] if len(hashes) == 1 else hashes,
        "versions": versions,
        "workers": args.workers,
        "server_ready_s": round(t_ready, 3),
        "wall_s": round(time.monotonic() - t_start, 1),
        "requests": len(records),
        "errors": len(records) - len(ok),
        "seconds_per_batch": summary([r["seconds"] for r in ok]),
        "stage_medians": stage_medians(ok),
        "per_scene": per_scene,
        "worker_peak_rss_mb": {str(pid): round(kb / 1024.0, 1) for pid, kb in sorted(peaks.items())},
        "worker_peak_rss_mb_max": round(max(peaks.values()) / 1024.0, 1) if peaks else None,
        "server_peak_rss_mb": round(server_hwm_kb / 1024.0, 1) if server_hwm_kb is not None else None,
        "ingest": ingest,
        "warmup": warmups,
        "server_log": str(server_log),
        "records": records,
    }


def compare(results: dict[str, dict[str, Any]], scenes: Sequence[SceneData]) -> dict[str, Any]:
    """Every config on the common subset (the first n sequences of each scene that every config ran), and the
    ratio of its median seconds per batch to the baseline's (``reference`` when measured, else the slowest)."""
    common = {s.name: min(r["per_scene"][s.name]["sequences"] for r in results.values()) for s in scenes}
    rows: dict[str, Any] = {}
    for label, r in results.items():
        recs = [x for x in r["records"] if x["http_status"] == 200 and x["index"] < common[x["scene"]]]
        per_scene = {}
        for s in scenes:
            sr = [x["seconds"] for x in recs if x["scene"] == s.name]
            met = score_scene(s, Path(r["per_scene"][s.name]["poses"]), common[s.name]) if common[s.name] else {}
            per_scene[s.name] = {
                "sequences": common[s.name],
                "median_s": percentile(sr, 50),
                "p95_s": percentile(sr, 95),
                RECALL_KEY: met.get(RECALL_KEY),
                "fraction_localized": met.get("fraction_localized"),
            }
        secs = [x["seconds"] for x in recs]
        rows[label] = {
            "median_s": percentile(secs, 50),
            "p95_s": percentile(secs, 95),
            "n": len(secs),
            "per_scene": per_scene,
        }
    measured = {k: v for k, v in rows.items() if v["median_s"] is not None}
    if "reference" in measured:
        baseline = "reference"
    elif measured:
        baseline = max(measured, key=lambda k: measured[k]["median_s"])
    else:
        baseline = None
    for row in rows.values():
        b = rows[baseline]["median_s"] if baseline else None
        row["ratio_to_baseline"] = round(row["median_s"] / b, 4) if row["median_s"] is not None and b else None
        row["speedup_vs_baseline"] = round(b / row["median_s"], 3) if row["median_s"] and b else None
    return {"baseline": baseline, "common_sequences_per_scene": common, "configs": rows}


def print_config(r: dict[str, Any]) -> None:
    """The per-config table."""
    print(
        f"\nconfig {r['label']} (server: name {r['config_name']}, hash {r['config_hash']}), "
        f"{r['workers']} worker(s), {r['requests']} requests, {r['errors']} errors, wall {r['wall_s']} s"
    )
    print(f"{'scene':<18} {'seqs':>4} {'frames':>6} {'median s':>9} {'p95 s':>7} {'R@25cm,2°':>10} {'localized':>9}")
    for name, s in r["per_scene"].items():
        sp = s["seconds_per_batch"]
        print(
            f"{name:<18} {s['sequences']:>4} {s['frames']:>6} {fmt(sp['median']):>9} {fmt(sp['p95']):>7} "
            f"{fmt(s[RECALL_KEY], 3):>10} {fmt(s['fraction_localized'], 3):>9}"
        )
    sp = r["seconds_per_batch"]
    print(f"{'all':<18} {r['requests']:>4} {'':>6} {fmt(sp['median']):>9} {fmt(sp['p95']):>7}")
    st = r["stage_medians"]
    print("stage medians (s): " + ", ".join(f"{k} {v:.3f}" for k, v in st.items()))
    rss = ", ".join(f"pid {p}: {mb:.0f}" for p, mb in r["worker_peak_rss_mb"].items()) or "-"
    print(f"peak RSS (MB, VmHWM): workers {rss}; server {fmt(r['server_peak_rss_mb'], 0)}")


def print_comparison(c: dict[str, Any]) -> None:
    """The summary on the common subset."""
    common = c["common_sequences_per_scene"]
    scenes = list(common)
    print("\ncommon subset (sequences per scene): " + ", ".join(f"{k} {v}" for k, v in common.items()))
    head = f"{'config':<14} {'median s':>9} {'p95 s':>7} {'ratio':>7} {'speed-up':>9}  "
    print(head + "  ".join(f"{s[:12]:>12}" for s in scenes) + "   (median s / R@25cm,2°)")
    for label, row in c["configs"].items():
        cells = "  ".join(
            f"{fmt(row['per_scene'][s]['median_s'], 1):>5}/{fmt(row['per_scene'][s][RECALL_KEY], 2):>6}" for s in scenes
        )
        print(
            f"{label:<14} {fmt(row['median_s']):>9} {fmt(row['p95_s']):>7} {fmt(row['ratio_to_baseline'], 3):>7} "
            f"{fmt(row['speedup_vs_baseline'], 1):>8}x  {cells}"
        )
    print(f"ratio = median seconds per batch / {c['baseline']}'s on the common subset")


def resolve_scenes(text: str | None, data: Path) -> list[Path]:
    """``--scenes`` (names under ``data`` or paths, comma-separated; default: the five dev scenes)."""
    names = [s.strip() for s in text.split(",") if s.strip()] if text else list(SCENES)
    out = []
    for n in names:
        p = Path(n) if (Path(n) / "references.txt").exists() else data / n
        if not (p / "references.txt").exists():
            raise SystemExit(f"scene {n!r}: no references.txt in {p} (give a name under {data} or a scene folder)")
        out.append(p)
    return out


def run_api(args: argparse.Namespace) -> dict[str, Any]:
    """The API part of the report."""
    scenes = [load_scene(p, args.queries_file) for p in resolve_scenes(args.scenes, args.data)]
    runs = parse_configs(args.configs, args.k, parse_subsets(args.subset), args.limit)
    work = args.out.with_suffix("")  # poses of every config / scene next to the JSON
    results: dict[str, dict[str, Any]] = {}
    for run in runs:
        results[run.label] = run_config(run, scenes, args, work)
        print_config(results[run.label])
    comparison = compare(results, scenes)
    print_comparison(comparison)
    return {
        "scenes": {s.name: str(s.root) for s in scenes},
        "queries_file": args.queries_file,
        "anchor": list(ANCHOR),
        "workers": args.workers,
        "limit": args.limit,
        "k": args.k,
        "subsets": parse_subsets(args.subset),
        "deadline_s": args.deadline,
        "configs": results,
        "comparison": comparison,
    }


# ---------------------------------------------------------------------------------------------- sweep


@dataclasses.dataclass
class SweepSettings:
    """What the sweep measures (``--quick`` shrinks it)."""

    frames: list[int]
    ks: list[int]
    grid: str  # "cross": every N at the centre K and every K at the centre N; "full": every N x K
    references: int
    width: int
    height: int
    reps: int
    cache_sizes: list[int]
    density_per_km2: float
    cache_queries: int
    prior_accuracy_m: float
    feature_cache_mb: int
    config: str
    overrides: dict[str, Any] | None
    seed: int
    threads: int


def centre(values: Sequence[int], preferred: int) -> int:
    """``preferred`` when among ``values``, else the middle value."""
    return preferred if preferred in values else sorted(values)[len(values) // 2]


def sweep_pairs(s: SweepSettings) -> list[tuple[int, int]]:
    """(N, K) pairs to measure, grouped by K: the full grid, or the cross through N = 10, K = 3 (the issue's
    batch size and the default K)."""
    n0, k0 = centre(s.frames, 10), centre(s.ks, 3)
    if s.grid == "full":
        wanted = {(n, k) for n in s.frames for k in s.ks}
    else:
        wanted = {(n, k0) for n in s.frames} | {(n0, k) for k in s.ks}
    return sorted(wanted, key=lambda nk: (nk[1], nk[0]))


def sweep_batches(s: SweepSettings) -> tuple[dict[str, Any], Any, Any]:
    """Seconds per batch (in-process ``Localizer``) for N frames x K candidates, warm references.

    Returns:
        the report section, the synthetic batch and the ``Localizer`` of the centre K (reused by
        :func:`sweep_cache`).
    """
    import cv2

    from evaluation.synthetic import SyntheticConfig, make_batch
    from service.localization.config import _deep_merge
    from service.localization.pipeline import Localizer, load_config

    cv2.setNumThreads(max(1, s.threads))
    t0 = time.perf_counter()
    syn = SyntheticConfig(width=s.width, height=s.height, seed=s.seed, scene_name="latency-sweep")
    sb = make_batch(num_frames=max(s.frames), num_references=max(s.references, max(s.ks)), config=syn)
    render_s = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []
    print(f"\n{'N':>4} {'K':>4} {'s/batch':>9} {'claimed':>8}  stages (s)")
    pairs = sweep_pairs(s)
    locs: dict[int, Any] = {}
    for n, k in pairs:
        if k not in locs:
            loc = Localizer(load_config(s.config, _deep_merge(s.overrides or {}, {"candidates": {"k": k}})))
            # a running worker has the reference features and the candidate index of its reference set already
            rfeats = [loc.reference_features(v) for v in sb.references]
            loc.retrieval.prepare(sb.references, rfeats)
            locs[k] = loc
        loc = locs[k]
        batch = dataclasses.replace(sb.batch, frames=sb.batch.frames[:n], query_id=f"N{n}-K{k}")
        secs, timings, claimed = [], [], 0
        for _ in range(s.reps):
            t = time.perf_counter()
            res = loc.localize(batch, sb.references)
            secs.append(time.perf_counter() - t)
            timings.append(res.timings)
            claimed = res.num_claimed
        stages = {
            key: round(float(np.median([t[key] for t in timings if key in t])), 6)
            for key in dict.fromkeys(k2 for t in timings for k2 in t)
        }
        row = {
            "frames": n,
            "k": k,
            "seconds": summary(secs),
            "stage_medians": stages,
            "claimed": claimed,
            "config_hash": loc.config.config_hash(),
        }
        rows.append(row)
        top = sorted(((v, key) for key, v in stages.items() if key != "total"), reverse=True)[:4]
        print(
            f"{n:>4} {k:>4} {row['seconds']['median']:>9.2f} {claimed:>4}/{n:<3}  "
            + ", ".join(f"{key} {v:.2f}" for v, key in top),
            flush=True,
        )
    vs_n = {
        f"k={k}": loglog_slope(
            [r["frames"] for r in rows if r["k"] == k], [r["seconds"]["median"] for r in rows if r["k"] == k]
        )
        for k in s.ks
    }
    vs_k = {
        f"n={n}": loglog_slope(
            [r["k"] for r in rows if r["frames"] == n], [r["seconds"]["median"] for r in rows if r["frames"] == n]
        )
        for n in s.frames
    }
    return (
        {
            "references": len(sb.references),
            "image_size": [s.width, s.height],
            "render_s": round(render_s, 2),
            "rows": rows,
            "grid": s.grid,
            "seconds_vs_frames_loglog_slope": {k: v for k, v in vs_n.items() if v is not None},
            "seconds_vs_k_loglog_slope": {k: v for k, v in vs_k.items() if v is not None},
            "note": "one noisy-VIO synthetic batch of max(N) frames; N = its first N frames; reference features and "
            "the candidate index prepared before timing (as in a warm worker); 'claimed' = frames localized",
        },
        sb,
        locs[centre(s.ks, 3)] if centre(s.ks, 3) in locs else next(iter(locs.values())),
    )


def sweep_cache(s: SweepSettings, sb: Any, loc: Any) -> dict[str, Any]:
    """Candidate selection as the service does it, with 10^3..10^5 references in an SQLite cache."""
    import cache_query

    from reference_cache.feature_lru import FeatureLRU
    from reference_cache.ingest import to_reference_views
    from service.api import schemas
    from service.api.localize_flow import AREA_SNAP_DEG, choose_references
    from service.api.service import Service
    from service.api.settings import Settings
    from service.localization.features.base import Features

    frames = sb.batch.frames[: min(10, len(sb.batch.frames))]
    qfeats = [loc.backend.extract(f.image) for f in frames]  # the pipeline's "features" stage: not timed here
    # Features for the cache's records: the synthetic references' own, with keypoints scaled to the bulk records'
    # placeholder 640x480 camera (blobs are content-addressed: stored once, decoded once per record and request)
    pool = []
    for v in sb.references:
        f = loc.reference_features(v)
        sx, sy = 640.0 / f.image_size[0], 480.0 / f.image_size[1]
        pool.append(
            Features(f.keypoints * np.array([sx, sy], dtype=np.float32), f.descriptors, f.scores, (640, 480), f.backend)
        )
    # priors around one snapped area centre (so the service's area set, and the pipeline's index, stay warm)
    lat_c = round(cache_query.LAT0 / AREA_SNAP_DEG) * AREA_SNAP_DEG
    lon_c = round(cache_query.LON0 / AREA_SNAP_DEG) * AREA_SNAP_DEG
    rng = np.random.default_rng(s.seed)
    m_lon = cache_query.M_PER_DEG_LAT * math.cos(math.radians(lat_c))
    priors = [
        (lat_c + rng.uniform(-50, 50) / cache_query.M_PER_DEG_LAT, lon_c + rng.uniform(-50, 50) / m_lon)
        for _ in range(s.cache_queries)
    ]
    rows = []
    print(
        f"\n{'records':>8} {'area refs':>9} {'prior refs':>10} {'refs ms':>8} {'views ms':>9} {'select ms':>10} "
        f"{'total ms':>9} {'cold ms':>8} {'fill s':>7} {'LRU hits':>8}"
    )
    with tempfile.TemporaryDirectory(prefix="marloc-latency-cache-") as tmp:
        for n in s.cache_sizes:
            side = math.sqrt(n / s.density_per_km2) * 1000.0
            root = Path(tmp) / f"cache-{n}"
            t0 = time.perf_counter()
            cache_query._fill(root, n, side, s.seed).close()
            fill_s = time.perf_counter() - t0
            svc = Service(Settings(cache_dir=root, workers=1), start_pool=False)
            lru = FeatureLRU(s.feature_cache_mb * 2**20)  # the worker's warm reference features (fresh worker)
            try:
                t0 = time.perf_counter()
                with_features = 0
                for lat, lon in priors:  # complete every record a prior's area query returns (pose + features)
                    req = _prior_request(schemas, lat, lon, s.prior_accuracy_m)
                    recs, _, _, _ = choose_references(svc, req, dataclasses.replace(sb.batch, frames=frames), "bench")
                    with_features += _complete_records(svc.store, recs, pool, loc.feature_key, rng)
                setup_s = time.perf_counter() - t0
                times: list[dict[str, float]] = []
                for lat, lon in priors:
                    req = _prior_request(schemas, lat, lon, s.prior_accuracy_m)
                    batch = dataclasses.replace(sb.batch, frames=frames, prior=None)
                    t0 = time.perf_counter()
                    recs, origin, _, _ = choose_references(svc, req, batch, "bench")  # sets batch.prior
                    t1 = time.perf_counter()
                    recs = sorted(recs, key=lambda r: (r.source, r.source_id))  # the worker's canonical order
                    # as the worker: lazy views, features read when the pipeline uses them (Localizer.localize)
                    views = to_reference_views(
                        svc.store, recs, origin, loc.backend, compute_missing=True, feature_cache=lru, eager=False
                    )
                    rfeats = loc.retrieval.lazy_features(views, loc.reference_features)
                    t2 = time.perf_counter()
                    cands, _, diags = loc.retrieval.select(qfeats, views, rfeats, batch.prior)
                    t3 = time.perf_counter()
                    for r in sorted({r for c in cands for r in c}):  # what the matching stage reads
                        rfeats[r]
                    t4 = time.perf_counter()
                    times.append(
                        {
                            "references": t1 - t0,
                            "views": (t2 - t1) + (t4 - t3),
                            "select": t3 - t2,
                            "total": t4 - t0,
                            "area_refs": len(recs),
                            "prior_refs": float(diags[0].get("num_pool") or 0) if diags else 0.0,
                        }
                    )
            finally:
                svc.close()
            warm = times[1:] or times
            row = {
                "records": n,
                "side_m": round(side, 1),
                "area_refs": int(np.median([t["area_refs"] for t in times])),
                "prior_refs": float(np.median([t["prior_refs"] for t in times])),
                "fill_s": round(fill_s, 3),
                "features_setup_s": round(setup_s, 3),
                "records_given_features": with_features,
                "queries": len(times),
                "cold_ms": round(1000 * times[0]["total"], 3),
                **{
                    f"{k}_ms": round(1000 * float(np.median([t[k] for t in warm])), 3)
                    for k in ("references", "views", "select", "total")
                },
                "total_p95_ms": round(1000 * float(np.percentile([t["total"] for t in warm], 95)), 3),
                "feature_cache": lru.stats(),
            }
            rows.append(row)
            print(
                f"{n:>8} {row['area_refs']:>9} {row['prior_refs']:>10.1f} {row['references_ms']:>8.1f} "
                f"{row['views_ms']:>9.1f} {row['select_ms']:>10.1f} {row['total_ms']:>9.1f} "
                f"{row['cold_ms']:>8.1f} {fill_s:>7.2f} {_hit_rate(row['feature_cache']):>8}",
                flush=True,
            )
    sizes = [r["records"] for r in rows]
    slopes = {k: loglog_slope(sizes, [r[f"{k}_ms"] for r in rows]) for k in ("references", "views", "select", "total")}
    print("log-log slope vs cache size: " + ", ".join(f"{k} {fmt(v, 3)}" for k, v in slopes.items()))
    st = Settings()
    return {
        "density_per_km2": s.density_per_km2,
        "prior_accuracy_m": s.prior_accuracy_m,
        "worker_feature_cache_mb": s.feature_cache_mb,
        "service_settings": {
            "reference_area_m": st.reference_area_m,
            "prior_min_radius_m": st.prior_min_radius_m,
            "max_references_without_prior": st.max_references_without_prior,
        },
        "query_frames": len(frames),
        "feature_key": loc.feature_key,
        "rows": rows,
        "loglog_slope_vs_records": slopes,
        "note": "per prior: choose_references (area radius query) -> to_reference_views (lazy, as the worker) "
        "-> RetrievalStage.select (spatial filter by the prior, then VLAD) -> the candidates' features (what "
        "matching reads; from the cache through the worker's feature LRU, counted in views); warm = every query "
        "after the first (same snapped area: the pipeline's per-set index is reused, no other reference's features "
        "are read); cold = the first (reads every area reference's features, fits the vocabulary and describes "
        "them)",
    }


def _hit_rate(stats: dict[str, int]) -> str:
    """ "hits %" of a FeatureLRU's stats."""
    n = stats.get("hits", 0) + stats.get("misses", 0)
    return f"{100 * stats.get('hits', 0) / n:.0f} %" if n else "-"


def _complete_records(store: Any, records: Sequence[Any], pool: Sequence[Any], feature_key: str, rng: Any) -> int:
    """Make bench-filled (index-only) records usable by the worker path: a real pose (``_bulk_insert_index_only``
    leaves the ECEF pose columns at the Earth's centre; here: a level camera at the record's position with a
    random heading, through the cache's own ``pose_from_enu_quaternion``) and features (from ``pool``).
    Returns how many records were completed (those without features of ``feature_key``)."""
    from reference_cache.records import pose_from_enu_quaternion
    from service.geometry import matrix_to_quat_wxyz

    done = 0
    for i, rec in enumerate(records):
        if feature_key in rec.features:
            continue
        th = rng.uniform(0, 2 * np.pi)  # heading from north; camera x right, y down, z forward (ENU columns)
        R = np.array([[np.cos(th), 0.0, np.sin(th)], [-np.sin(th), 0.0, np.cos(th)], [0.0, -1.0, 0.0]])
        q, ecef = pose_from_enu_quaternion(rec.lat, rec.lon, rec.h, matrix_to_quat_wxyz(R))
        with store._write() as c:
            c.execute(
                "UPDATE refs SET qw=?, qx=?, qy=?, qz=?, ecef_qw=?, ecef_qx=?, ecef_qy=?, ecef_qz=?, ecef_tx=?, "
                "ecef_ty=?, ecef_tz=? WHERE id=?",
                (*q, *(float(v) for v in ecef.q_wxyz), *(float(v) for v in ecef.t), rec.id),
            )
        store.put_features(rec.id, pool[i % len(pool)])
        done += 1
    return done


def _prior_request(schemas: Any, lat: float, lon: float, accuracy_m: float) -> Any:
    """A LocalizeRequest carrying only a prior (what ``choose_references`` reads; frames are not needed)."""
    return schemas.LocalizeRequest.model_construct(
        frames=[],
        prior=schemas.GeolocationPrior(lat=lat, lon=lon, horizontal_accuracy_m=accuracy_m),
        device_id=None,
    )


def run_sweep(s: SweepSettings) -> dict[str, Any]:
    """The sweep part of the report."""
    t0 = time.perf_counter()
    batches, sb, loc = sweep_batches(s)
    cache = sweep_cache(s, sb, loc)
    return {
        "settings": dataclasses.asdict(s),
        "batches": batches,
        "candidate_selection": cache,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


# ---------------------------------------------------------------------------------------------- main


def _ints(text: str) -> list[int]:
    return [int(float(v)) for v in text.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="default", help="comma-separated CONFIGS names or JSON files (default)")
    ap.add_argument(
        "--scenes",
        default=None,
        help=f"comma-separated names under --data or scene folders (default: {','.join(SCENES)})",
    )
    ap.add_argument("--data", type=Path, default=DATA, help=f"dev scenes folder (default {DATA})")
    ap.add_argument(
        "--subset",
        action="append",
        default=[],
        metavar="NAME=N",
        help="run config NAME on the first N sequences of each scene only (repeatable)",
    )
    ap.add_argument("--limit", type=int, default=None, help="at most this many sequences per scene, every config")
    ap.add_argument("--workers", type=int, default=None, help="marloc serve --workers (default 2; 1 with --quick)")
    ap.add_argument("--k", type=int, default=None, help="override candidates.k of every config")
    ap.add_argument("--queries-file", default="queries.json", help="queries file of each scene (queries.json)")
    ap.add_argument("--deadline", type=float, default=3600.0, help="marloc serve --deadline (s)")
    ap.add_argument("--ready-timeout", type=float, default=600.0, help="seconds to wait for the workers to load")
    ap.add_argument(
        "--out",
        type=Path,
        default=None,
        help=f"JSON report (default {DEFAULT_OUT.relative_to(REPO)}, with --sweep "
        f"{DEFAULT_SWEEP_OUT.relative_to(REPO)}); poses go to the same path without .json",
    )
    ap.add_argument("--sweep", action="store_true", help="run the synthetic sweep instead of the API part")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="smoke test: one scene, 1 sequence, default config, 1 worker, then a tiny sweep "
        "(with --sweep: the tiny sweep only)",
    )
    g = ap.add_argument_group("sweep")
    g.add_argument("--sweep-frames", type=_ints, default=None, help="N frames per batch (5,10,20)")
    g.add_argument("--sweep-k", type=_ints, default=None, help="K candidates (1,3,10)")
    g.add_argument("--sweep-sizes", type=_ints, default=None, help="references in the cache (1000,10000,100000)")
    g.add_argument(
        "--sweep-density",
        type=float,
        default=50.0,
        help="cache records per km² (50: ~157 references in the service's 1 km area)",
    )
    g.add_argument(
        "--sweep-grid",
        choices=("cross", "full"),
        default="cross",
        help="cross (default): every N at K=3 and every K at N=10; full: every N x K (about twice as long)",
    )
    g.add_argument("--sweep-queries", type=int, default=None, help="priors timed per cache size (10)")
    g.add_argument(
        "--sweep-feature-cache-mb",
        type=int,
        default=None,
        help="the worker's reference-feature LRU (default: the service's worker_feature_cache_mb)",
    )
    g.add_argument("--sweep-reps", type=int, default=1, help="repetitions of each N x K batch")
    g.add_argument("--sweep-size", default=None, help="synthetic image size WxH (640x480)")
    g.add_argument("--sweep-config", default="default", help="pipeline config of the sweep (default)")
    return ap


def _service_feature_cache_mb() -> int:
    """The service's per-worker reference-feature LRU size (MB), as ``marloc serve`` would use it."""
    from service.api.settings import Settings

    return int(Settings.from_env().worker_feature_cache_mb)


def sweep_settings(args: argparse.Namespace) -> SweepSettings:
    """The sweep's settings from the command line (``--quick``: tiny)."""
    q = args.quick
    size = args.sweep_size or ("320x240" if q else "640x480")
    w, h = (int(v) for v in size.lower().split("x"))
    return SweepSettings(
        frames=args.sweep_frames or ([4] if q else [5, 10, 20]),
        ks=args.sweep_k or ([1] if q else [1, 3, 10]),
        grid=args.sweep_grid,
        references=3 if q else 10,
        width=w,
        height=h,
        reps=max(1, args.sweep_reps),
        cache_sizes=args.sweep_sizes or ([300, 1000] if q else [1000, 10_000, 100_000]),
        density_per_km2=args.sweep_density,
        cache_queries=args.sweep_queries or (3 if q else 10),
        prior_accuracy_m=10.0,
        feature_cache_mb=args.sweep_feature_cache_mb
        if args.sweep_feature_cache_mb is not None
        else _service_feature_cache_mb(),
        config=args.sweep_config,
        overrides={"features": {"options": {"max_keypoints": 512}}} if q else None,
        seed=7,
        threads=max(1, (os.cpu_count() or 1) // (args.workers or 2)),
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.quick and not args.sweep:
        args.scenes = args.scenes or QUICK_SCENE
        args.limit = 1
        args.configs = "default"
        args.subset = []
    if args.workers is None:
        args.workers = 1 if args.quick else 2
    if args.out is None:
        args.out = DEFAULT_SWEEP_OUT if args.sweep else DEFAULT_OUT
    args.out = args.out.resolve()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "benchmark": "latency",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "quick": args.quick,
        "machine": machine_info(),
        "code": code_version(),
        "api": None,
        "sweep": None,
    }
    t0 = time.perf_counter()
    if not args.sweep:
        report["api"] = run_api(args)
    if args.sweep or args.quick:
        report["sweep"] = run_sweep(sweep_settings(args))
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    with contextlib.suppress(OSError, AttributeError):
        report["machine"]["load_avg_end"] = [round(v, 2) for v in os.getloadavg()]
    args.out.write_text(json.dumps(report, indent=1, default=str))
    print(f"\nwrote {args.out} ({report['wall_s']} s)")
    api = report["api"]
    return 0 if api is None or all(c["errors"] == 0 for c in api["configs"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
