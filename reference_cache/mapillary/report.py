"""What an import is asked (:class:`BBox`, a lon/lat box) and what it reports (:class:`ImportReport`)."""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from ..errors import ReferenceValidationError
from ..records import validate_position
from .config import safe_reason

log = logging.getLogger("marloc.reference_cache.mapillary")


@dataclass(frozen=True)
class BBox:
    """A lon/lat box in Mapillary's order (degrees): ``min_lon, min_lat, max_lon, max_lat``."""

    min_lon: float
    min_lat: float
    max_lon: float
    max_lat: float

    def __post_init__(self) -> None:
        validate_position(self.min_lat, self.min_lon, 0.0, "bbox.min")
        validate_position(self.max_lat, self.max_lon, 0.0, "bbox.max")
        if self.min_lon >= self.max_lon or self.min_lat >= self.max_lat:
            raise ReferenceValidationError(
                "bbox", f"empty box {self.param()} (need min < max; no antimeridian)"
            )

    @staticmethod
    def parse(text: str) -> BBox:
        """``"minLon,minLat,maxLon,maxLat"``."""
        parts = str(text).split(",")
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise ReferenceValidationError(
                "bbox", f"expected minLon,minLat,maxLon,maxLat, got {text!r}"
            ) from exc
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise ReferenceValidationError(
                "bbox", f"expected four finite numbers minLon,minLat,maxLon,maxLat: {text!r}"
            )
        return BBox(*vals)

    @property
    def area_deg2(self) -> float:
        return (self.max_lon - self.min_lon) * (self.max_lat - self.min_lat)

    def param(self) -> str:
        return f"{self.min_lon!r},{self.min_lat!r},{self.max_lon!r},{self.max_lat!r}"

    def split(self) -> list[BBox]:
        mx, my = (self.min_lon + self.max_lon) / 2, (self.min_lat + self.max_lat) / 2
        return [
            BBox(self.min_lon, self.min_lat, mx, my),
            BBox(mx, self.min_lat, self.max_lon, my),
            BBox(self.min_lon, my, mx, self.max_lat),
            BBox(mx, my, self.max_lon, self.max_lat),
        ]


@dataclass
class ImportReport:
    """Progress and outcome of an import (``to_dict`` is what the progress callback receives).

    Attributes:
        done: images stored by this run. skipped: already cached. failed: refused or not downloadable.
        failures: up to 1000 ``{"id", "code", "reason"}``; ``failure_counts``: count per code.
        boxes_searched / boxes_split / boxes_failed: search bookkeeping; requests / retries: HTTP calls.
    """

    done: int = 0
    skipped: int = 0
    failed: int = 0
    failures: list[dict[str, str]] = field(default_factory=list)
    failure_counts: Counter = field(default_factory=Counter)
    boxes_searched: int = 0
    boxes_split: int = 0
    boxes_failed: list[dict[str, str]] = field(default_factory=list)
    requests: int = 0
    retries: int = 0
    warnings: list[str] = field(default_factory=list)
    cancelled: bool = False
    finished: bool = False
    started_at: float = field(default_factory=time.time)
    elapsed_s: float = 0.0
    imported_ids: list[str] = field(default_factory=list)

    def fail(self, image_id: str, code: str, reason: str) -> None:
        self.failed += 1
        self.failure_counts[code] += 1
        if len(self.failures) < 1000:
            self.failures.append({"id": safe_reason(image_id, 40), "code": code, "reason": safe_reason(reason)})
        log.info(
            "mapillary image refused", extra={"event": "mapillary.fail", "image_id": image_id, "code": code}
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "done": self.done,
            "skipped": self.skipped,
            "failed": self.failed,
            "failure_counts": dict(self.failure_counts),
            "failures": list(self.failures),
            "boxes_searched": self.boxes_searched,
            "boxes_split": self.boxes_split,
            "boxes_failed": list(self.boxes_failed),
            "requests": self.requests,
            "retries": self.retries,
            "warnings": list(self.warnings),
            "cancelled": self.cancelled,
            "finished": self.finished,
            "elapsed_s": round(self.elapsed_s, 3),
        }
