"""Build the shipped sample ``examples/sample-office`` from ``../shared/data/tum-longoffice`` (a tool, run once).

    python tools/make_sample.py [--src ../shared/data/tum-longoffice] [--out examples/sample-office] [--quality 95]

What it does: the 16 PNG images (3 references + 7 + 6 query frames, 640x480) are re-encoded as baseline JPEG
(OpenCV, ``quality``, 4:2:0) so the sample stays well under 3 MB; ``intrinsics.txt``, ``references.txt``,
``queries.json`` and ``groundtruth.txt`` are copied with the image names changed from ``.png`` to ``.jpg`` and the
scene renamed ``sample-office`` (query ids ``sample-office/qNN``). Poses, intrinsics and VIO are unchanged. The
licence and attribution (TUM RGB-D, CC BY 4.0) are written beside it, with the anchor on Earth in
``sample.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2

SCENE = "sample-office"
SOURCE_SCENE = "tum-longoffice"
# The anchor the sample is given on Earth: the scene's world x/y/z are *declared* east/north/up there (the
# cache's scene convention), so the round trip is exact but headings and "up" mean nothing physically.
# Near the TUM main campus in Munich (where the TUM RGB-D sequences were recorded); h above the WGS84 ellipsoid.
ANCHOR = [48.14957, 11.56778, 566.0]


def _rename(text: str) -> str:
    return text.replace(".png", ".jpg").replace(f"{SOURCE_SCENE}/", f"{SCENE}/")


def main(argv: list[str] | None = None) -> int:
    root = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--src", default=str(root.parent / "shared" / "data" / SOURCE_SCENE))
    p.add_argument("--out", default=str(root / "examples" / SCENE))
    p.add_argument("--quality", type=int, default=95)
    args = p.parse_args(argv)
    src, out = Path(args.src), Path(args.out)
    (out / "rgb").mkdir(parents=True, exist_ok=True)
    total = 0
    for png in sorted((src / "rgb").glob("*.png")):
        img = cv2.imread(str(png), cv2.IMREAD_COLOR)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, args.quality])
        if not ok:
            raise SystemExit(f"cannot encode {png}")
        (out / "rgb" / (png.stem + ".jpg")).write_bytes(buf.tobytes())
        total += len(buf)
    for name in ("intrinsics.txt", "references.txt", "groundtruth.txt"):
        (out / name).write_text(_rename((src / name).read_text()))
    queries = json.loads(_rename((src / "queries.json").read_text()))
    queries["scene"] = SCENE
    (out / "queries.json").write_text(json.dumps(queries, indent=1) + "\n")
    manifest = {
        "format": "marloc-sample/1",
        "scene": SCENE,
        "anchor": ANCHOR,
        "anchor_note": (
            "lat, lon (deg, WGS84), h (m above the ellipsoid); the scene's x/y/z are declared east/north/up at the "
            "anchor, so positions round-trip exactly but headings and 'up' mean nothing physically"
        ),
        "source": f"{SOURCE_SCENE} (TUM RGB-D fr3/long_office_household at ~1 Hz, 640x480)",
        "jpeg_quality": args.quality,
        "claim_thresholds": {"translation_m": 0.25, "rotation_deg": 2.0},
        "min_claimed_frames": 10,
        "license": "CC-BY-4.0",
        "attribution": (
            "J. Sturm, N. Engelhard, F. Endres, W. Burgard, D. Cremers: A Benchmark for the Evaluation of RGB-D "
            "SLAM Systems. IROS 2012. TUM RGB-D dataset, https://cvg.cit.tum.de/data/datasets/rgbd-dataset"
        ),
    }
    (out / "sample.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(json.dumps({"out": str(out), "images": len(list((out / "rgb").glob("*.jpg"))), "jpeg_bytes": total}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
