"""``marloc-client``: the marloc API from the command line.

    marloc-client --server URL --api-key KEY ingest-scene SCENE --anchor lat,lon,h [--references VARIANT]
    marloc-client --server URL --api-key KEY replay SCENE --anchor lat,lon,h --out DIR [--queries FILE]
        [--references VARIANT]
    marloc-client ... health | ready | list [--bbox ...|--near lat,lon,r] | get ID | delete ID
    marloc-client ... import-mapillary --bbox min_lon,min_lat,max_lon,max_lat --token T [--wait]
    marloc-client ... job ID

``replay`` plays the scene's query sequences like a headset: one synchronous ``POST /v1/localize`` per
sequence,
in time order, images sent as stored (never re-encoded), the file's ``device_id`` sent when present. It writes
``DIR/poses.txt`` (``query_id image qw qx qy qz tx ty tz num_inliers``, cam_from_world in the scene frame,
which
is declared ENU at the anchor) and ``DIR/requests.jsonl`` (``{"query_id", "seconds", "http_status"}`` per
POST,
client-measured round trip) and ``DIR/run.json`` (scene, reference variant, queries file).

``--references VARIANT``: ``ingest-scene`` uploads ``references.VARIANT.txt`` with the stated sigmas and captures
of ``reference_sigmas.VARIANT.txt`` (default ``references.txt`` and, if present, ``reference_sigmas.txt``), under
the same source ids (re-ingesting another variant updates the same references); ``replay`` checks the variant exists
and records it with its results (the queries and ground truth of a variant are the scene's own).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import requests

from . import geo
from .client import MarlocAPIError, MarlocClient
from .scene import read_intrinsics, read_poses, read_queries, read_sigmas, reference_files, scene_name

CLAIMS = ("localized", "propagated")


class Progress:
    """A small stderr progress bar (no dependency)."""

    def __init__(self, total: int, label: str) -> None:
        self.total, self.label, self.n, self.t0 = total, label, 0, time.monotonic()
        self.tty = sys.stderr.isatty()

    def update(self, note: str = "") -> None:
        self.n += 1
        width = 30
        done = int(width * self.n / max(1, self.total))
        el = time.monotonic() - self.t0
        line = f"{self.label} [{'#' * done}{'.' * (width - done)}] {self.n}/{self.total} {el:6.1f}s {note}"
        if self.tty:
            sys.stderr.write("\r" + line[:120].ljust(120))
            if self.n == self.total:
                sys.stderr.write("\n")
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()


def parse_anchor(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected lat,lon,h, got {text!r}")
    try:
        lat, lon, h = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three numbers lat,lon,h, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError(f"anchor {text!r} out of range")
    return lat, lon, h


def _floats(text: str, n: int) -> list[float]:
    vals = [float(v) for v in text.split(",")]
    if len(vals) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {text!r}")
    return vals


# ---------------------------------------------------------------------------------------------- ingest-scene


def scene_reference_items(
    scene: Path, anchor: tuple[float, float, float], references: str | None = None
) -> list[tuple[dict[str, Any], bytes]]:
    """Upload metadata + image bytes of every reference of a scene, geo-registered at ``anchor``.

    The cache's scene convention: the scene's world x/y/z are declared east/north/up at the anchor; source ids
    are ``<scene name>/<image name>``. ``references`` names a variant (``references.V.txt`` with the stated sigmas
    of ``reference_sigmas.V.txt``); default ``references.txt`` and, if present, ``reference_sigmas.txt``. A stated
    sigma travels as ``position_sigma_m`` / ``orientation_sigma_deg`` (one number: every axis) and ``capture_id``.
    """
    name = scene_name(scene)
    cams = read_intrinsics(scene / "intrinsics.txt")
    poses_path, sigma_path = reference_files(scene, references)
    sigmas = read_sigmas(sigma_path) if sigma_path is not None else {}
    items = []
    for img, qt in read_poses(poses_path).items():
        world_from_cam = geo.inverse((geo.quat_to_matrix(qt[:4]), qt[4:7]))
        (lat, lon, h), q = geo.geo_register(world_from_cam, anchor)
        meta = {
            "source_id": f"{name}/{img}",
            "position": {"lat": lat, "lon": lon, "h": h, "height_datum": "ellipsoid"},
            "orientation": {"q_enu_from_cam": q},
            "camera": cams[img].to_api(),
            "attribution": {"creator": f"{name} dataset", "notes": "see the scene's licence"},
            "extra": {
                "scene": name,
                "image_name": img,
                "anchor": list(anchor),
                "geo_registration": "scene world frame declared ENU at the anchor (x east, y north, z up)",
                **({"references_variant": references} if references not in (None, "", "default") else {}),
            },
        }
        sig = sigmas.get(img)
        if sig is not None:
            meta["position_sigma_m"] = sig.position_sigma_m
            meta["orientation_sigma_deg"] = sig.orientation_sigma_deg
            if sig.capture_id is not None:
                meta["capture_id"] = sig.capture_id
        items.append((meta, (scene / img).read_bytes()))
    return items


def cmd_ingest_scene(client: MarlocClient, args: argparse.Namespace) -> int:
    try:
        items = scene_reference_items(Path(args.scene), args.anchor, args.references)
    except (OSError, ValueError) as exc:
        print(f"marloc-client: {exc}", file=sys.stderr)
        return 2
    bar = Progress(len(items), "ingest")
    accepted = rejected = 0
    for i in range(0, len(items), args.chunk):
        chunk = items[i : i + args.chunk]
        res = client.upload_references(chunk)
        accepted += res["accepted"]
        rejected += res["rejected"]
        for it in res["items"]:
            if it.get("error"):
                print(f"refused {it.get('source_id')}: {it['error'].get('detail')}", file=sys.stderr)
            bar.update(it.get("source_id") or "")
    print(
        json.dumps(
            {
                "scene": scene_name(Path(args.scene)),
                "references_variant": args.references,
                "with_stated_sigma": sum("position_sigma_m" in m for m, _ in items),
                "accepted": accepted,
                "rejected": rejected,
            }
        )
    )
    return 0 if rejected == 0 else 1


# ---------------------------------------------------------------------------------------------- replay


def sequence_request(
    scene: Path, seq: dict[str, Any], cams: dict, meta: dict, send_device_id: bool = True
) -> tuple[dict[str, Any], dict[str, bytes]]:
    """A localize request (multipart: frames name their part) for one query sequence, images as stored."""
    frames, images = [], {}
    for i, fr in enumerate(seq["frames"]):
        name = fr["image"]
        cam = fr.get("camera") or cams[name].to_api()
        qt = fr["device_from_cam"]
        part = f"f{i}"
        images[part] = (scene / name).read_bytes()
        frames.append(
            {
                "image_id": name,
                "image_part": part,
                "camera": cam,
                "device_from_cam": {"rotation_wxyz": qt[:4], "translation": qt[4:7]},
                "timestamp": float(fr.get("timestamp", i)),
                **({"sensor_id": fr["sensor_id"]} if fr.get("sensor_id") else {}),
            }
        )
    req: dict[str, Any] = {"frames": frames, "query_id": seq["id"]}
    if seq.get("device_id") and send_device_id:
        req["device_id"] = seq["device_id"]
    vio = meta.get("vio_noise")
    if vio:
        req["vio_noise"] = {
            "trans_frac_per_step": float(vio.get("trans_frac_per_step", 0.01)),
            "rot_deg_per_step": float(vio.get("rot_deg_per_step", 0.1)),
        }
    return req, images


def result_lines(query_id: str, result: dict[str, Any], anchor: tuple[float, float, float]) -> list[str]:
    """``poses.txt`` lines (cam_from_world in the scene frame = ENU at the anchor) of the claimed frames."""
    lines = []
    for fr in result.get("frames", []):
        if fr.get("status") not in CLAIMS or not fr.get("ecef_from_cam"):
            continue
        R, t = geo.scene_cam_from_world(geo.pose_from_api(fr["ecef_from_cam"]), anchor)
        q = geo.matrix_to_quat(R)
        vals = " ".join(f"{v:.9f}" for v in (*q, *t))
        lines.append(f"{query_id} {fr['image_id']} {vals} {int(fr.get('num_inliers', 0))}")
    return lines


def _seq_time(seq: dict[str, Any], index: int) -> tuple[float, int]:
    frames = seq.get("frames") or [{}]
    ts = frames[0].get("timestamp")
    return (float(ts) if ts is not None else float(index), index)


def cmd_replay(client: MarlocClient, args: argparse.Namespace) -> int:
    scene = Path(args.scene)
    try:  # the variant the server's references came from: checked, and recorded with the results
        reference_files(scene, args.references)
    except (OSError, ValueError) as exc:
        print(f"marloc-client: {exc}", file=sys.stderr)
        return 2
    data = read_queries(scene, args.queries)
    meta = {k: v for k, v in data.items() if k != "queries"}
    cams = read_intrinsics(scene / "intrinsics.txt")
    seqs = [s for _, s in sorted(((_seq_time(s, i), s) for i, s in enumerate(data["queries"])), key=lambda x: x[0])]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_info = {"scene": scene_name(scene), "references_variant": args.references, "queries": args.queries}
    (out / "run.json").write_text(json.dumps(run_info, indent=1) + "\n")
    bar = Progress(len(seqs), "replay")
    n_claimed = n_frames = n_err = 0
    with open(out / "poses.txt", "w") as poses, open(out / "requests.jsonl", "w") as reqlog:
        for seq in seqs:
            req, images = sequence_request(scene, seq, cams, meta, send_device_id=not args.no_device_id)
            t0 = time.perf_counter()
            status, result = 0, None
            try:
                result = client.localize(req, images)
                status = client.last_response.status_code if client.last_response is not None else 200
            except MarlocAPIError as exc:
                status = exc.status
                n_err += 1
                print(f"\n{seq['id']}: {exc}", file=sys.stderr)
            except requests.RequestException as exc:  # the server went away: record it, go on
                status = 0
                n_err += 1
                print(f"\n{seq['id']}: {type(exc).__name__}: {exc}", file=sys.stderr)
            seconds = time.perf_counter() - t0
            reqlog.write(
                json.dumps({"query_id": seq["id"], "seconds": round(seconds, 6), "http_status": status}) + "\n"
            )
            n_frames += len(seq["frames"])
            if result is not None:
                lines = result_lines(seq["id"], result, args.anchor)
                n_claimed += len(lines)
                for line in lines:
                    poses.write(line + "\n")
            poses.flush()
            reqlog.flush()
            bar.update(f"{seq['id']} {status} {seconds:.2f}s")
    print(
        json.dumps(
            {
                "sequences": len(seqs),
                "frames": n_frames,
                "claimed": n_claimed,
                "errors": n_err,
                "references_variant": args.references,
                "poses": str(out / "poses.txt"),
            }
        )
    )
    return 0 if n_err == 0 else 1


# ---------------------------------------------------------------------------------------------- small commands


REFERENCES_HELP = (
    "reference variant: references.VARIANT.txt + reference_sigmas.VARIANT.txt (default: references.txt and, if "
    "present, reference_sigmas.txt)"
)


def _print(obj: Any) -> int:
    print(json.dumps(obj, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="marloc-client", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--server", default=os.environ.get("MARLOC_SERVER", "http://127.0.0.1:8080"))
    p.add_argument("--api-key", default=os.environ.get("MARLOC_API_KEY"))
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per request")
    p.add_argument(
        "--retries",
        type=int,
        default=3,
        help="retries of a 503/429 with Retry-After, and of a localize request whose connection was lost or got 502",
    )
    p.add_argument(
        "--device",
        default=os.environ.get("MARLOC_DEVICE"),
        help="X-Marloc-Device header of localize requests (balancer affinity; default: the request's device_id)",
    )
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("ingest-scene", help="upload a scene's references, geo-registered at an anchor (admin)")
    s.add_argument("scene")
    s.add_argument("--anchor", type=parse_anchor, required=True, help="lat,lon,h (h above the ellipsoid)")
    s.add_argument("--chunk", type=int, default=16, help="references per batch upload")
    s.add_argument("--references", default=None, metavar="VARIANT", help=REFERENCES_HELP)
    s.set_defaults(func=cmd_ingest_scene)

    s = sub.add_parser("replay", help="play a scene's query sequences like a headset, write poses.txt")
    s.add_argument("scene")
    s.add_argument("--anchor", type=parse_anchor, required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--queries", default=None, help="queries file (default SCENE/queries.json)")
    s.add_argument(
        "--no-device-id",
        action="store_true",
        help="do not send the file's device_id (independent batches, no continuity)",
    )
    s.add_argument(
        "--references",
        default=None,
        metavar="VARIANT",
        help="the reference variant the server holds (as ingest-scene --references): checked to exist and "
        "recorded in OUT/run.json and the summary",
    )
    s.set_defaults(func=cmd_replay)

    sub.add_parser("health").set_defaults(func=lambda c, a: _print(c.healthz()))
    sub.add_parser("ready").set_defaults(func=lambda c, a: _print(c.readyz()))

    s = sub.add_parser("list", help="list references (admin)")
    s.add_argument("--bbox", type=lambda t: _floats(t, 4), help="min_lon,min_lat,max_lon,max_lat")
    s.add_argument("--near", type=lambda t: _floats(t, 3), help="lat,lon,radius_m")
    s.add_argument("--limit", type=int, default=100)
    s.set_defaults(
        func=lambda c, a: _print(
            c.list_references(
                bbox=a.bbox,
                limit=a.limit,
                **({"lat": a.near[0], "lon": a.near[1], "radius_m": a.near[2]} if a.near else {}),
            )
        )
    )

    s = sub.add_parser("get", help="one reference (admin)")
    s.add_argument("ref_id")
    s.set_defaults(func=lambda c, a: _print(c.get_reference(a.ref_id)))

    s = sub.add_parser("delete", help="delete a reference (admin)")
    s.add_argument("ref_id")
    s.set_defaults(func=lambda c, a: (c.delete_reference(a.ref_id), 0)[1])

    s = sub.add_parser("import-mapillary", help="import Mapillary images of a bbox (admin)")
    s.add_argument("--bbox", type=lambda t: _floats(t, 4), required=True)
    s.add_argument("--token", default=os.environ.get("MAPILLARY_TOKEN"), required=False)
    s.add_argument("--limit", type=int, default=200)
    s.add_argument("--wait", action="store_true")
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("job", help="state of a localize job")
    s.add_argument("job_id")
    s.set_defaults(func=lambda c, a: _print(c.get_localize_job(a.job_id)))
    return p


def cmd_import(client: MarlocClient, args: argparse.Namespace) -> int:
    if not args.token:
        print("import-mapillary: give --token or set MAPILLARY_TOKEN", file=sys.stderr)
        return 2
    job = client.import_mapillary(args.bbox, args.token, args.limit)
    while args.wait and job.get("status") in ("queued", "running"):
        time.sleep(1.0)
        job = client.get_import(job["job_id"])
        pr = job.get("progress", {})
        print(f"{job['status']} {pr.get('done')}/{pr.get('total')} failed={pr.get('failed')}", file=sys.stderr)
    return _print(job)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    client = MarlocClient(args.server, args.api_key, timeout_s=args.timeout, retries=args.retries, device=args.device)
    try:
        return int(args.func(client, args) or 0)
    except MarlocAPIError as exc:
        print(f"marloc-client: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
