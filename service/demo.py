"""``marloc demo``: a first localization against a running service, with the sample shipped in ``examples/``.

    marloc demo [--server http://127.0.0.1:8080] [--api-key KEY] [--sample DIR]

It speaks only the HTTP API, through the light client (:mod:`marloc_client`): it uploads the sample's three
references (``POST /v1/admin/references/batch``, geo-registered at the sample's anchor), then sends each query
sequence as one batch (``POST /v1/localize``), prints every frame's status, position (lat, lon, h above the
ellipsoid) and the accuracy the service estimated, compares every claim with the sample's ground truth (camera
centre distance; angle of R_est R_gt^T) and ends with a one-line summary. Exit 0 only when at least
``min_claimed_frames`` frames are claimed and every claim lies within the sample's thresholds (0.25 m, 2 deg).

The sample (``examples/sample-office``, TUM RGB-D, CC BY 4.0) is a marloc-queries/1 scene folder plus
``sample.json`` (anchor, thresholds, licence); it ships with the repository, so the demo needs no ``../shared``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import requests
from marloc_client import MarlocAPIError, MarlocClient, geo
from marloc_client.cli import scene_reference_items, sequence_request
from marloc_client.scene import read_intrinsics, read_poses, read_queries

SAMPLE_NAME = "sample-office"
CLAIMS = ("localized", "propagated")


def default_sample_dir() -> Path:
    """The shipped sample: ``examples/sample-office`` at the top of the source tree this package runs from."""
    return Path(__file__).resolve().parents[1] / "examples" / SAMPLE_NAME


def load_sample(root: Path) -> dict[str, Any]:
    """``sample.json`` of a sample folder (anchor [lat, lon, h], thresholds, licence)."""
    path = root / "sample.json"
    if not path.exists():
        raise FileNotFoundError(f"{root}: no sample.json (expected the sample folder, e.g. {default_sample_dir()})")
    return json.loads(path.read_text())


def pose_errors(cam_from_world_est: Any, cam_from_world_gt: list[float]) -> tuple[float, float]:
    """(translation error m, rotation error deg) of an estimate ``(R, t)`` against ``[qw,qx,qy,qz,tx,ty,tz]``.

    Both are cam_from_world in the scene frame; translation error = distance of camera centres C = -R^T t.
    """
    R_e, t_e = cam_from_world_est
    R_g = geo.quat_to_matrix(cam_from_world_gt[:4])
    t_g = cam_from_world_gt[4:7]
    c_e = [-v for v in geo.matvec(geo.transpose(R_e), t_e)]
    c_g = [-v for v in geo.matvec(geo.transpose(R_g), t_g)]
    dt = math.dist(c_e, c_g)
    R_d = geo.matmul(R_e, geo.transpose(R_g))
    cos = max(-1.0, min(1.0, (R_d[0][0] + R_d[1][1] + R_d[2][2] - 1.0) / 2.0))
    return dt, math.degrees(math.acos(cos))


def sample_reference_items(root: Path, sample: dict[str, Any]) -> list[tuple[dict[str, Any], bytes]]:
    """The references as upload items (metadata + JPEG bytes), with the sample's licence and attribution."""
    items = scene_reference_items(root, tuple(sample["anchor"]))
    for meta, _ in items:
        meta["attribution"] = {
            "creator": "TUM RGB-D benchmark (Sturm et al. 2012)",
            "license": sample.get("license", "CC-BY-4.0"),
            "notes": "marloc sample-office, re-encoded as JPEG; see examples/sample-office/LICENSE.md",
        }
    return items


def _metres(v: float) -> str:
    return f"{v * 100:.1f} cm" if abs(v) < 1.0 else f"{v:.2f} m"


def _fmt_frame(fr: dict[str, Any], err: tuple[float, float] | None, ok: bool | None) -> str:
    status = fr.get("status", "?")
    name = Path(str(fr.get("image_id", "?"))).name
    if status not in CLAIMS or not fr.get("geopose"):
        reason = fr.get("reason") or status
        return f"  {name:<22} {'not localized':<11} reason: {reason}"
    pos = fr["geopose"]["position"]
    acc = fr.get("accuracy") or {}
    acc_txt = (
        f"accuracy ±{_metres(acc['position_m'])} ±{acc['orientation_deg']:.2f}°"
        if acc.get("position_m") is not None and acc.get("orientation_deg") is not None
        else "accuracy unknown"
    )
    line = f"  {name:<22} {status:<11} lat {pos['lat']:.7f} lon {pos['lon']:.7f} h {pos['h']:.2f} m  {acc_txt}"
    if err is not None:
        line += f"  | vs ground truth {_metres(err[0])} {err[1]:.2f}° {'ok' if ok else 'TOO FAR'}"
    return line


def run_demo(server: str, api_key: str | None, sample_dir: Path, out=sys.stdout) -> int:
    """Ingest the sample, localize its batches, print the frames and the summary; the exit code (0 = success)."""

    def say(text: str = "") -> None:
        print(text, file=out, flush=True)

    sample = load_sample(sample_dir)
    anchor = tuple(float(v) for v in sample["anchor"])
    max_t = float(sample["claim_thresholds"]["translation_m"])
    max_r = float(sample["claim_thresholds"]["rotation_deg"])
    min_claimed = int(sample["min_claimed_frames"])
    client = MarlocClient(server, api_key, timeout_s=300.0, retries=5)
    try:
        client.wait_ready(timeout_s=60.0)
    except (MarlocAPIError, requests.RequestException) as exc:
        say(f"marloc demo: the service at {server} is not ready ({exc}).")
        say("Start it first, e.g. `bash scripts/dev serve` (or `marloc serve`), then run `marloc demo` again.")
        return 2

    items = sample_reference_items(sample_dir, sample)
    say(f"marloc demo: sample {sample['scene']} ({sample_dir}), anchor lat {anchor[0]}, lon {anchor[1]}, h {anchor[2]}")
    try:
        res = client.upload_references(items)
    except MarlocAPIError as exc:
        say(f"marloc demo: uploading the references failed: {exc}")
        if exc.status in (401, 403):
            say("The demo uploads references: pass an admin key with --api-key (or MARLOC_API_KEY).")
        return 1
    say(f"references: {res['accepted']} accepted, {res['rejected']} refused (POST /v1/admin/references/batch)")
    if res["rejected"]:
        for it in res["items"]:
            if it.get("error"):
                say(f"  refused {it.get('source_id')}: {it['error'].get('detail')}")
        return 1

    data = read_queries(sample_dir)
    meta = {k: v for k, v in data.items() if k != "queries"}
    cams = read_intrinsics(sample_dir / "intrinsics.txt")
    gt = read_poses(sample_dir / "groundtruth.txt")
    n_frames = n_claimed = n_ok = 0
    worst_t = worst_r = 0.0
    failed = False
    for seq in data["queries"]:
        req, images = sequence_request(sample_dir, seq, cams, meta)
        req["device_id"] = f"marloc-demo/{seq['id'].rsplit('/', 1)[-1]}"  # each sequence has its own VIO frame
        n_frames += len(seq["frames"])
        try:
            result = client.localize(req, images)
        except MarlocAPIError as exc:
            say(f"{seq['id']}: the service answered {exc}")
            failed = True
            continue
        timing = (result.get("timings") or {}).get("total")
        say(
            f"{seq['id']}: {result.get('num_localized', 0)}/{len(seq['frames'])} frames localized or propagated, "
            f"batch status {result.get('status')}" + (f", {timing:.2f} s" if isinstance(timing, (int, float)) else "")
        )
        for fr in result.get("frames", []):
            err = ok = None
            if fr.get("status") in CLAIMS and fr.get("ecef_from_cam"):
                n_claimed += 1
                est = geo.scene_cam_from_world(geo.pose_from_api(fr["ecef_from_cam"]), anchor)
                err = pose_errors(est, gt[fr["image_id"]])
                ok = err[0] <= max_t and err[1] <= max_r
                n_ok += int(ok)
                worst_t, worst_r = max(worst_t, err[0]), max(worst_r, err[1])
            say(_fmt_frame(fr, err, ok))
    success = not failed and n_claimed >= min_claimed and n_ok == n_claimed
    say(
        f"summary: {n_claimed}/{n_frames} frames claimed, {n_ok} within ({max_t} m, {max_r}°) of the ground truth "
        f"(worst {worst_t:.3f} m, {worst_r:.2f}°): {'PASS' if success else 'FAIL'}"
        + ("" if success else f" (needs >= {min_claimed} claims, all within the thresholds)")
    )
    say(
        f"Now open {client.server}/console in a browser, log in with the admin key: Coverage shows the "
        f"{res['accepted']} references, Traffic the {len(data['queries'])} batches just sent (click one to see its "
        "frames on the plot)."
    )
    return 0 if success else 1


def cmd_demo(args: argparse.Namespace) -> int:
    sample_dir = Path(args.sample) if args.sample else default_sample_dir()
    try:
        return run_demo(args.server, args.api_key, sample_dir)
    except FileNotFoundError as exc:
        print(f"marloc demo: {exc}", file=sys.stderr)
        return 2


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="ingest the shipped sample into a running service and localize its batches (HTTP API)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--server", default=os.environ.get("MARLOC_SERVER", "http://127.0.0.1:8080"))
    p.add_argument("--api-key", default=os.environ.get("MARLOC_API_KEY"), help="an admin key (MARLOC_API_KEY)")
    p.add_argument("--sample", default=None, help=f"sample folder (default {default_sample_dir()})")
    p.set_defaults(func=cmd_demo)
