"""``marloc cache [--store URL] [--blobs DIR] COMMAND``: the operators' tool for the reference cache.

Commands::

    ingest META.json [...] [--image IMG]     upload references (JSON object or list; "image": path per item)
    ingest-scene SCENE [...] --anchor=LAT,LON,H [--references VARIANT]   a marloc-queries/1 scene, world = ENU
                                             at the anchor (VARIANT: references.V.txt + reference_sigmas.V.txt)
    import-mapillary --bbox=MINLON,MINLAT,MAXLON,MAXLAT   Graph API v4 (token: MARLOC_MAPILLARY_TOKEN)
    list [--source S] [--bbox=...] [--near=LAT,LON --radius M] [--limit N --offset K] [--json]
    show REF                                 one record as JSON (REF: id or source id)
    delete REF [...]
    stats                                    JSON; key "references" = number of references
    verify [--quick] [--json]                exit 0 only when every row, file and index entry is consistent
    gc                                       remove files no row references (left by interrupted writes)
    prune-features --keep KEY [...]          drop stored features of other backend keys
    migrate --from URL --to URL              copy every reference between stores (verified, resumable)
    register --near=LAT,LON --radius M       refine the area's reference poses from their mutual geometry
                                             (stored beside the stated poses; --clear drops them, --dry-run)

The store is ``--store URL`` (or its alias ``--cache DIR``), else ``$MARLOC_STORE_URL``, else
``$MARLOC_CACHE_DIR``, else ``./marloc-cache``. URL: a folder (SQLite) or ``postgresql://...`` (PostgreSQL/PostGIS;
libpq defaults for what it leaves out). Blobs: ``--blobs DIR`` (else ``$MARLOC_BLOBS_DIR``): a folder for image
and feature blobs (default: inside the SQLite folder, or in the PostgreSQL database). Use the ``--opt=value`` form
for values that start with a minus sign (``--anchor=-33.9,151.2,20``).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from .errors import ReferenceCacheError, ReferenceValidationError
from .ingest import ingest_batch, ingest_scene, parse_anchor
from .mapillary import BBox, MapillaryImporter
from .migrate import migrate
from .stores import open_store

DEFAULT_CACHE_DIR = "./marloc-cache"


def store_url(args: argparse.Namespace) -> str:
    """``--store`` / ``--cache``, else ``$MARLOC_STORE_URL``, else ``$MARLOC_CACHE_DIR``, else ``./marloc-cache``."""
    return str(
        getattr(args, "store", None)
        or getattr(args, "cache", None)
        or os.environ.get("MARLOC_STORE_URL")
        or os.environ.get("MARLOC_CACHE_DIR")
        or DEFAULT_CACHE_DIR
    )


def blobs_dir(args: argparse.Namespace) -> str | None:
    """``--blobs``, else ``$MARLOC_BLOBS_DIR``, else None (the store's default place)."""
    return getattr(args, "blobs", None) or os.environ.get("MARLOC_BLOBS_DIR") or None


def cache_dir(args: argparse.Namespace) -> Path:
    """The store location as a path (kept for callers of the folder-only days)."""
    return Path(store_url(args))


def _open(args: argparse.Namespace):
    return open_store(store_url(args), blobs=blobs_dir(args))


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False, default=str))


def _progress(total: int | None, desc: str):
    try:
        return tqdm(total=total, desc=desc, unit="img", file=sys.stderr, disable=None)
    except ImportError:  # pragma: no cover
        return None


def _error(exc: Exception) -> int:
    body = exc.to_dict() if isinstance(exc, ReferenceCacheError) else {"code": "error", "message": str(exc)}
    print(json.dumps({"error": body}), file=sys.stderr)
    return 1


# ----------------------------------------------------------------------------------------------- commands


def _load_manifest(path: Path, image_override: str | None) -> list[tuple[Path, dict[str, Any]]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ReferenceValidationError("", f"{path}: cannot read JSON metadata: {exc}") from exc
    items = data if isinstance(data, list) else [data]
    if image_override is not None and len(items) != 1:
        raise ReferenceValidationError("image", "--image needs exactly one metadata object")
    out = []
    for i, it in enumerate(items):
        if not isinstance(it, dict):
            raise ReferenceValidationError(f"[{i}]", f"{path}: item {i} is not a JSON object")
        it = dict(it)
        img = image_override if image_override is not None else it.pop("image", None)
        it.pop("image", None)
        if not isinstance(img, str):
            raise ReferenceValidationError(f"[{i}].image", f"{path}: item {i} has no 'image' path")
        p = Path(img)
        out.append((p if p.is_absolute() or image_override else path.parent / p, it))
    return out


def cmd_ingest(args: argparse.Namespace) -> int:
    items: list[tuple[bytes, dict[str, Any]]] = []
    names: list[str] = []
    try:
        for f in args.metadata:
            for img_path, meta in _load_manifest(Path(f), args.image):
                try:
                    items.append((img_path.read_bytes(), meta))
                except OSError as exc:
                    raise ReferenceValidationError("image", f"cannot read {img_path}: {exc}") from exc
                names.append(str(img_path))
    except ReferenceCacheError as exc:
        return _error(exc)
    store = _open(args)
    bar = _progress(len(items), "ingest")
    res = ingest_batch(
        store,
        items,
        backends=args.backend or None,
        atomic=args.atomic,
        on_progress=(lambda p: bar.update(1)) if bar is not None else None,
    )
    if bar is not None:
        bar.close()
    out = res.to_dict()
    for e in out["errors"]:
        if 0 <= e["index"] < len(names):
            e["image"] = names[e["index"]]
    _print_json(out)
    return 1 if res.errors else 0


def cmd_ingest_scene(args: argparse.Namespace) -> int:
    try:
        anchor = parse_anchor(args.anchor)
    except ReferenceCacheError as exc:
        return _error(exc)
    store = _open(args)
    summary = []
    for scene in args.scene:
        bar = _progress(None, Path(scene).name)
        try:

            def tick(p: dict[str, Any], bar=bar) -> None:
                if bar is not None:
                    bar.total = p.get("total")
                    bar.update(1)

            recs = ingest_scene(
                store, scene, anchor, backends=args.backend or None, on_progress=tick, references=args.references
            )
        except (ReferenceCacheError, OSError) as exc:
            return _error(exc)
        finally:
            if bar is not None:
                bar.close()
        summary.append(
            {
                "scene": str(scene),
                "name": recs[0].extra.get("scene") if recs else None,
                "references": len(recs),
                "references_variant": args.references,
                "with_stated_sigma": sum(r.position_sigma_m is not None for r in recs),
                "ids": [r.id for r in recs],
            }
        )
    _print_json({"anchor": list(anchor), "scenes": summary, "total_references": store.count()})
    return 0


def cmd_import_mapillary(args: argparse.Namespace) -> int:
    overrides: dict[str, Any] = json.loads(args.config) if args.config else {}
    for key in ("base_url", "thumbnail", "limit", "max_images", "max_compass_diff_deg"):
        v = getattr(args, key)
        if v is not None:
            overrides[key] = v
    if args.refresh:
        overrides["refresh"] = True
    try:
        box = BBox.parse(args.bbox)
        importer = MapillaryImporter(_open(args), overrides, backends=args.backend or None)
    except (ReferenceCacheError, ValueError) as exc:
        return _error(exc)
    bar = _progress(None, "mapillary")
    last = {"n": 0}

    def tick(p: dict[str, Any]) -> None:
        n = p["done"] + p["skipped"] + p["failed"]
        if bar is not None:
            bar.update(n - last["n"])
            bar.set_postfix(done=p["done"], skipped=p["skipped"], failed=p["failed"])
        last["n"] = n

    rep = importer.run(box, on_progress=tick)
    if bar is not None:
        bar.close()
    _print_json(rep.to_dict())
    return 0 if not rep.boxes_failed else 1


def _parse_pair(text: str, what: str) -> tuple[float, float]:
    parts = text.split(",")
    if len(parts) != 2:
        raise ReferenceValidationError(what, f"expected 'lat,lon', got {text!r}")
    try:
        return float(parts[0]), float(parts[1])
    except ValueError as exc:
        raise ReferenceValidationError(what, f"expected two numbers 'lat,lon', got {text!r}") from exc


def cmd_list(args: argparse.Namespace) -> int:
    store = _open(args)
    try:
        if args.source is not None and (args.near is not None or args.bbox is not None):
            raise ReferenceValidationError("source", "--source cannot be combined with --near or --bbox")
        if args.near is not None:
            if args.radius is None:
                raise ReferenceValidationError("radius", "--near needs --radius (metres)")
            lat, lon = _parse_pair(args.near, "near")
            page = store.query_radius(lat, lon, args.radius, limit=args.limit, offset=args.offset)
        elif args.bbox is not None:
            try:
                vals = [float(v) for v in args.bbox.split(",")]
            except ValueError:
                vals = []
            if len(vals) != 4:
                raise ReferenceValidationError("bbox", f"expected minLon,minLat,maxLon,maxLat, got {args.bbox!r}")
            page = store.query_bbox(vals[1], vals[0], vals[3], vals[2], limit=args.limit, offset=args.offset)
        else:
            page = store.list(source=args.source, limit=args.limit, offset=args.offset)
    except (ReferenceCacheError, ValueError) as exc:
        return _error(exc)
    hits = page.hits
    if args.json:
        _print_json(
            {
                "total": page.total,
                "offset": page.offset,
                "limit": page.limit,
                "references": [{**h.record.to_dict(), "distance_m": h.distance_m} for h in hits],
            }
        )
        return 0
    print(
        f"{'id':<28} {'source':<9} {'lat':>12} {'lon':>13} {'h':>8} {'dist_m':>9} {'sigma_m/deg':>13}  source_id"
    )
    for h in hits:
        r = h.record
        print(
            f"{r.id:<28} {r.source:<9} {r.lat:12.7f} {r.lon:13.7f} {r.h:8.2f} {h.distance_m:9.1f} "
            f"{_sigma_cell(r):>13}  {r.source_id}"
        )
    print(f"# {len(hits)} shown, {page.total} matching, offset {page.offset}", file=sys.stderr)
    return 0


def _sigma_cell(r: Any) -> str:
    """``pos/rot`` stated 1-sigma (largest axis, m / degrees) of a record, ``-`` where not stated."""
    pos = "-" if r.position_sigma_m is None else f"{max(r.position_sigma_m):.3g}"
    rot = "-" if r.orientation_sigma_deg is None else f"{max(r.orientation_sigma_deg):.3g}"
    return f"{pos}/{rot}"


def cmd_register(args: argparse.Namespace) -> int:
    from service.localization.io.reference_sigmas import ReferenceSigmaDefaults  # lazy: a command's own modules

    from .register import area_records, register_area  # lazy: the matcher and solver only when this command runs

    store = _open(args)
    try:
        lat, lon = _parse_pair(args.near, "near")
        if args.clear:
            ids = [r.id for r in area_records(store, lat, lon, args.radius, args.limit)]
            _print_json({"cleared": store.clear_refined(ids), "references": len(ids)})
            return 0
        defaults = ReferenceSigmaDefaults.parse(os.environ.get("MARLOC_REFERENCE_SIGMA_DEFAULTS"))
        out = register_area(
            store, lat, lon, args.radius, backend=args.backend, sigma_defaults=defaults, limit=args.limit,
            dry_run=args.dry_run,
        )
    except (ReferenceCacheError, ValueError) as exc:
        return _error(exc)
    _print_json(out)
    return 0


def _find(store, ref: str):
    rec = store.get(ref)
    if rec is None:
        for src in ("upload", "mapillary"):
            rec = store.get_by_source(src, ref)
            if rec is not None:
                break
    return rec


def cmd_show(args: argparse.Namespace) -> int:
    store = _open(args)
    rec = _find(store, args.ref)
    if rec is None:
        print(
            json.dumps({"error": {"code": "reference_not_found", "message": f"no reference {args.ref!r}"}}),
            file=sys.stderr,
        )
        return 1
    _print_json(rec.to_dict())
    return 0


def cmd_delete(args: argparse.Namespace) -> int:
    store = _open(args)
    missing = []
    deleted = []
    for ref in args.ref:
        rec = _find(store, ref)
        if rec is None or not store.delete(rec.id):
            missing.append(ref)
        else:
            deleted.append(rec.id)
    _print_json({"deleted": deleted, "not_found": missing})
    return 1 if missing else 0


def cmd_stats(args: argparse.Namespace) -> int:
    _print_json(_open(args).stats())
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    rep = _open(args).verify(deep=not args.quick)
    if args.json:
        _print_json(rep.to_dict())
    else:
        print(f"checked: {json.dumps(rep.checked)}")
        print(f"garbage (not served, `gc` removes): {json.dumps(rep.garbage)}")
        for w in rep.warnings:
            print(f"warning: {w}")
        for e in rep.errors:
            print(f"ERROR: {e}")
        print("OK: cache is consistent" if rep.ok else f"FAILED: {len(rep.errors)} problems")
    return 0 if rep.ok else 1


def cmd_gc(args: argparse.Namespace) -> int:
    _print_json(_open(args).gc())
    return 0


def cmd_prune_features(args: argparse.Namespace) -> int:
    n = _open(args).delete_features(keep=args.keep)
    _print_json({"removed_feature_sets": n, "kept_keys": args.keep})
    return 0


def cmd_migrate(args: argparse.Namespace) -> int:
    src = open_store(args.src, blobs=args.from_blobs)
    dst = open_store(args.dst, blobs=args.to_blobs)
    bar = _progress(src.count(), "migrate")
    last = {"n": 0}

    def tick(p: dict[str, int]) -> None:
        if bar is not None:
            bar.update(p["done"] - last["n"])
        last["n"] = p["done"]

    try:
        rep = migrate(src, dst, batch=args.batch, deep_verify=not args.quick, on_progress=tick)
    finally:
        if bar is not None:
            bar.close()
    _print_json(rep.to_dict())
    return 0 if rep.verified else 1


# ----------------------------------------------------------------------------------------------- parser


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``cache`` with its sub-commands to the ``marloc`` parser (each sets ``func``)."""
    p = sub.add_parser(
        "cache",
        help="reference cache: ingest, import from Mapillary, list, verify",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--store",
        default=None,
        metavar="URL",
        help="store: a folder (SQLite) or postgresql://... (default: $MARLOC_STORE_URL, $MARLOC_CACHE_DIR, "
        "./marloc-cache)",
    )
    p.add_argument("--cache", default=None, metavar="DIR", help="alias of --store for a folder")
    p.add_argument(
        "--blobs", default=None, metavar="DIR", help="blob folder (default: $MARLOC_BLOBS_DIR or inside the store)"
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log progress (INFO) to stderr")
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    cs = p.add_subparsers(dest="cache_command", metavar="COMMAND")

    def add(name: str, func: Callable[[argparse.Namespace], int], help_: str) -> argparse.ArgumentParser:
        sp = cs.add_parser(name, help=help_, description=help_)
        for opt in ("--store", "--cache", "--blobs"):  # also accepted after the command
            sp.add_argument(opt, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        sp.set_defaults(func=_wrap(func))
        return sp

    _add_ingest_commands(add)
    _add_store_commands(add)
    _add_copy_and_register_commands(add)


AddCommand = Callable[[str, Callable[[argparse.Namespace], int], str], argparse.ArgumentParser]


def _add_ingest_commands(add: AddCommand) -> None:
    """``ingest``, ``ingest-scene``, ``import-mapillary``: what fills the store."""
    sp = add("ingest", cmd_ingest, "ingest uploaded references from JSON metadata files")
    sp.add_argument("metadata", nargs="+", help="JSON file: a metadata object or a list; 'image' = image path")
    sp.add_argument("--image", default=None, help="the image of a single metadata object")
    sp.add_argument("--backend", action="append", help="feature backend(s) to extract (default: sift)")
    sp.add_argument("--atomic", action="store_true", help="all or nothing")

    sp = add("ingest-scene", cmd_ingest_scene, "ingest a marloc-queries/1 scene's references, geo-registered")
    sp.add_argument("scene", nargs="+", help="scene folder(s)")
    sp.add_argument(
        "--anchor",
        required=True,
        help="lat,lon,h of the scene origin (h above the WGS84 ellipsoid); ENU axes",
    )
    sp.add_argument(
        "--references",
        default=None,
        metavar="VARIANT",
        help="reference variant: references.VARIANT.txt + reference_sigmas.VARIANT.txt (default: references.txt "
        "and, if present, reference_sigmas.txt)",
    )
    sp.add_argument("--backend", action="append", help="feature backend(s) to extract (default: sift)")

    sp = add("import-mapillary", cmd_import_mapillary, "import Mapillary images of a bounding box")
    sp.add_argument("--bbox", required=True, help="minLon,minLat,maxLon,maxLat (degrees)")
    sp.add_argument("--base-url", default=None, help="Graph API root (default https://graph.mapillary.com)")
    sp.add_argument(
        "--thumbnail",
        default=None,
        choices=["thumb_256_url", "thumb_1024_url", "thumb_2048_url", "thumb_original_url"],
    )
    sp.add_argument("--limit", type=int, default=None, help="results per search request (<= 2000)")
    sp.add_argument("--max-images", type=int, default=None)
    sp.add_argument("--max-compass-diff-deg", type=float, default=None)
    sp.add_argument("--refresh", action="store_true", help="re-import images already cached")
    sp.add_argument("--config", default=None, help="JSON object of MapillaryConfig overrides")
    sp.add_argument("--backend", action="append", help="feature backend(s) to extract (default: sift)")


def _add_store_commands(add: AddCommand) -> None:
    """``list``, ``show``, ``delete``, ``stats``, ``verify``, ``gc``, ``prune-features``: reading and upkeep."""
    sp = add("list", cmd_list, "list references (nearest first for spatial queries)")
    sp.add_argument("--source", choices=["upload", "mapillary"], default=None)
    sp.add_argument("--bbox", default=None, help="minLon,minLat,maxLon,maxLat")
    sp.add_argument("--near", default=None, help="lat,lon (use --near=-33.9,151.2 for negative values)")
    sp.add_argument("--radius", type=float, default=None, help="metres, with --near")
    sp.add_argument("--limit", type=int, default=50)
    sp.add_argument("--offset", type=int, default=0)
    sp.add_argument("--json", action="store_true")

    sp = add("show", cmd_show, "print one reference as JSON")
    sp.add_argument("ref", help="reference id or source id")

    sp = add("delete", cmd_delete, "delete references (and files only they use)")
    sp.add_argument("ref", nargs="+")

    add("stats", cmd_stats, "print a JSON summary")

    sp = add("verify", cmd_verify, "check every row, file and index entry; exit 0 only when consistent")
    sp.add_argument("--quick", action="store_true", help="skip re-hashing and decoding files")
    sp.add_argument("--json", action="store_true")

    add("gc", cmd_gc, "remove unreferenced files and partial writes")

    sp = add("prune-features", cmd_prune_features, "drop features of backend keys not listed")
    sp.add_argument("--keep", action="append", required=True, help="backend key to keep (repeatable)")


def _add_copy_and_register_commands(add: AddCommand) -> None:
    """``migrate`` (copy to another store) and ``register`` (refine an area's poses)."""
    sp = add("migrate", cmd_migrate, "copy every reference to another store; verified, resumable (run it again)")
    sp.add_argument("--from", dest="src", required=True, metavar="URL", help="source store (folder or postgresql://)")
    sp.add_argument("--to", dest="dst", required=True, metavar="URL", help="target store (folder or postgresql://)")
    sp.add_argument("--from-blobs", default=None, metavar="DIR", help="the source's blob folder, if not the default")
    sp.add_argument("--to-blobs", default=None, metavar="DIR", help="the target's blob folder, if not the default")
    sp.add_argument("--batch", type=int, default=50, help="references per atomic write")
    sp.add_argument("--quick", action="store_true", help="verify the target without re-hashing every blob")

    sp = add(
        "register",
        cmd_register,
        "refine the poses of an area's references from their mutual geometry (stored beside the stated poses)",
    )
    sp.add_argument("--near", required=True, help="lat,lon of the area centre (--near=-33.9,151.2 for negatives)")
    sp.add_argument("--radius", type=float, required=True, help="metres")
    sp.add_argument("--backend", default="sift", help="feature backend that matches the references (default: sift)")
    sp.add_argument("--limit", type=int, default=500, help="refuse areas with more references than this")
    sp.add_argument("--dry-run", action="store_true", help="register and report, store nothing")
    sp.add_argument("--clear", action="store_true", help="drop the area's refined poses (the stated ones stay)")


def _wrap(func):
    def run(args: argparse.Namespace) -> int:
        logging.basicConfig(
            level=logging.INFO if getattr(args, "verbose", False) else logging.WARNING,
            format="%(asctime)s %(levelname)s %(name)s %(message)s",
            stream=sys.stderr,
        )
        try:
            return func(args)
        except ReferenceCacheError as exc:
            return _error(exc)
        except BrokenPipeError:  # e.g. piped into `head`
            return 0

    return run


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m reference_cache.cli ...`` behaves like ``marloc cache ...``)."""
    parser = argparse.ArgumentParser(prog="marloc")
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(["cache", *(argv if argv is not None else sys.argv[1:])])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
