"""Single images through ``POST /scrs/geopose`` as the OSCP Python reference client sends them (file bytes labelled
RGBA32, one GNSS fix, ``accuracy`` 0), against a scene's references registered over ``/v1/admin/references/batch``:
recall within (0.25 m, 2 deg), precision (> 0.5 m or 5 deg wrong), seconds per request, the first (cold) apart.

    python bench/single_image_oscp.py --scene kitti02-street --limit 20 [--config FILE] [--out bench/results/x.json]

In process (``tests._api_server.live_server``, one worker, ``--config``); the fix is the true camera centre
plus N(0, ``--sigma``) per horizontal axis (seeded per frame).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service import geodesy  # noqa: E402
from service.geometry import Rigid3, rotation_angle_deg  # noqa: E402
from service.localization.io.scene import load_groundtruth, load_scene  # noqa: E402
from tests._api_server import ANCHOR, SHARED_DATA, live_server  # noqa: E402
from tests.test_oscp import ecef_from_body_answer, ingest, post, python_client_request, ref_uploads  # noqa: E402


def _fix(truth: Rigid3, offset_en: np.ndarray) -> tuple[float, float, float]:
    """A GNSS-like fix: the camera centre moved by ``offset_en`` (east, north; metres)."""
    g = geodesy.geodetic_from_ecef(truth.t)
    enu = geodesy.enu_from_geodetic(np.array([g[0], g[1], g[2]]), g) + [offset_en[0], offset_en[1], 0.0]
    out = geodesy.geodetic_from_ecef(geodesy.ecef_from_enu_transform(g).transform(enu[None])[0])
    return float(out[0]), float(out[1]), float(out[2])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default="kitti02-street")
    ap.add_argument("--limit", type=int, default=20, help="frames, evenly spread (0 = all)")
    ap.add_argument("--sigma", type=float, default=5.0)
    ap.add_argument("--config", default="default", help="pipeline config name or JSON file")
    ap.add_argument("--out", type=Path)
    a = ap.parse_args(argv)
    root = SHARED_DATA / a.scene
    scene = load_scene(root)
    gt = load_groundtruth(root)
    assert gt is not None, f"{root} has no ground truth"
    frames = [fr["image"] for seq in scene.sequences for fr in seq.frames]
    if a.limit:
        frames = [frames[int(i)] for i in np.linspace(0, len(frames) - 1, min(a.limit, len(frames)))]
    rows = []
    with (
        tempfile.TemporaryDirectory() as tmp,
        live_server(cache_dir=Path(tmp), workers=1, pipeline_config=a.config) as srv,
    ):
        t0 = time.perf_counter()
        ingest(srv.url, ref_uploads(root, ANCHOR, a.scene), None)
        ingest_s = time.perf_counter() - t0
        for i, name in enumerate(frames):
            truth = geodesy.ecef_from_cam_of_enu_pose(gt[name].inverse(), ANCHOR)
            cam = scene.cameras[name].to_dict()
            off = np.random.default_rng(i).normal(0.0, a.sigma, 2)
            body = python_client_request(
                (root / name).read_bytes(), (cam["width"], cam["height"]), cam, _fix(truth, off)
            )
            t = time.perf_counter()
            r = post(srv.url, body)
            row = {"image": name, "status": r.status_code, "s": round(time.perf_counter() - t, 3)}
            if r.status_code == 200:
                est, _ = ecef_from_body_answer(r.json())
                row["t_err"] = round(float(np.linalg.norm(est.t - truth.t)), 4)
                row["r_err"] = round(float(rotation_angle_deg(est.R @ truth.R.T)), 4)
                row["accuracy_m"] = r.json()["accuracy"]["position"]
            rows.append(row)
            print(json.dumps(row), flush=True)
    claims = [r for r in rows if "t_err" in r]
    good = sum(r["t_err"] <= 0.25 and r["r_err"] <= 2.0 for r in claims)
    wrong = sum(r["t_err"] > 0.5 or r["r_err"] > 5.0 for r in claims)
    secs = [r["s"] for r in rows[1:]]
    summary = {
        "scene": a.scene,
        "config": a.config,
        "frames": len(rows),
        "claims": len(claims),
        "recall_25cm_2deg": good / len(rows),
        "precision_50cm_5deg": None if not claims else 1 - wrong / len(claims),
        "wrong": wrong,
        "first_request_s": rows[0]["s"],
        "later_s_median": float(np.median(secs)) if secs else None,
        "ingest_s": round(ingest_s, 1),
    }
    print(json.dumps(summary))
    if a.out:
        a.out.write_text(json.dumps({"summary": summary, "frames": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
