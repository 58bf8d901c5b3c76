"""Response schemas of the admin endpoints behind the operator console (``/v1/admin/coverage``, ``traffic``,
``operations``). Everything the console shows comes from these documented answers, so scripts can read it too.
Frames: positions are WGS84 (lat, lon in degrees; h metres above the ellipsoid); ``enu`` / ``view_enu`` are in
the ENU frame (x east, y north, z up; metres / unit vector) at the answer's ``origin`` (coverage) or the batch's
``enu_origin`` (traffic)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LatLonH(_Out):
    lat: float
    lon: float
    h: float


class CoverageArea(_Out):
    lat: float = Field(description="Mean latitude of the area's references (deg).")
    lon: float
    h: float
    count: int


class SourceCount(_Out):
    source: str
    count: int


class CoverageReference(_Out):
    id: str
    source: str = Field(description="Import source: ``upload`` | ``mapillary``.")
    source_id: str
    lat: float
    lon: float
    h: float
    enu: list[float] = Field(description="[e, n, u] metres in the ENU frame at ``origin``.")
    view_enu: list[float] = Field(description="Viewing direction (camera +z) as a unit [e, n, u] vector.")
    captured_at: float | None = Field(default=None, description="Capture time, Unix seconds.")
    attribution: dict[str, Any] = Field(description="creator, license, url, ... as stored.")
    position_sigma_m: list[float] | None = Field(
        default=None, description="Stated 1-sigma [east, north, up] of the camera centre (m); null: not stated."
    )
    orientation_sigma_deg: list[float] | None = Field(
        default=None, description="Stated 1-sigma [east, north, up] of the orientation (degrees); null: not stated."
    )
    capture_id: str | None = Field(default=None, description="Capture session (correlated errors).")
    refined_position_sigma_m: list[float] | None = Field(
        default=None,
        description="Registered references: the refined pose's 1-sigma [east, north, up] (m); null: not registered.",
    )


class Tiles(_Out):
    template: str = Field(description="Slippy-map URL template with {z}, {x}, {y} (MARLOC_CONSOLE_TILE_URL).")
    attribution: str = ""
    max_zoom: int = 19


class Coverage(_Out):
    """References grouped into areas (grid cells about ``MARLOC`` reference-area wide) and the references within
    ``radius_m`` of ``origin`` (the chosen centre, else the area with most references)."""

    origin: LatLonH
    radius_m: float
    total: int = Field(description="References in the cache.")
    scanned: int = Field(description="References read to build the areas.")
    scan_truncated: bool
    areas: list[CoverageArea]
    sources: list[SourceCount]
    references: list[CoverageReference]
    truncated: bool = Field(description="More references lie within radius_m than ``limit``.")
    tiles: Tiles | None = Field(default=None, description="Map background, only when the operator configured one.")


class BatchCounts(_Out):
    localized: int
    propagated: int
    failed: int


class BatchFrame(_Out):
    image_id: str | None
    status: str
    reason: str = ""
    num_inliers: int = 0
    position: LatLonH | None = None
    accuracy: dict[str, Any] | None = None
    view_enu: list[float] | None = Field(default=None, description="Camera +z in the batch's ENU frame.")


class BatchReference(_Out):
    id: str | None
    source_id: str | None = None
    source: str | None = None
    num_inliers: int | None = None
    position: dict[str, Any] | None = None


class BatchSummary(_Out):
    """One recent batch (metadata only, never images)."""

    batch_id: str
    time: float = Field(description="Arrival, Unix seconds.")
    identity: str = Field(description="The key identity (never the key).")
    device_id: str | None = None
    query_id: str | None = None
    http_status: int
    status: str | None = None
    reason: str = ""
    num_frames: int
    counts: BatchCounts
    failed_reasons: dict[str, int]
    latency_s: float | None = Field(default=None, description="Arrival to answer (the answer's timings.total).")
    timings: dict[str, float] = Field(description="Per-stage seconds, as in the answer.")
    enu_origin: dict[str, Any] | None = None
    config_hash: str = ""


class BatchDetail(BatchSummary):
    frames: list[BatchFrame]
    references_used: list[BatchReference]


class TrafficList(_Out):
    maxlen: int = Field(description="Capacity of the ring buffer (MARLOC_RECENT_BATCHES).")
    count: int
    batches: list[BatchSummary]


class Workers(_Out):
    configured: int
    alive: int = Field(description="Workers that have loaded their models and are ready.")
    busy: int
    restarts: int = 0


class Queue(_Out):
    depth: int = Field(description="Batches waiting for a worker.")
    capacity: int


class ImportSummary(_Out):
    job_id: str
    status: str
    created_at: float
    finished_at: float | None = None
    owner: str = ""
    progress: dict[str, Any]


class LatencyPercentiles(_Out):
    p50: float | None = None
    p90: float | None = None
    p99: float | None = None


class HourBin(_Out):
    start: float
    batches: int
    frames: int
    localized_ratio: float | None = None
    p50_s: float | None = None
    p90_s: float | None = None
    p99_s: float | None = None


class LastHour(_Out):
    window_s: float
    batches: int
    frames: int
    localized_ratio: float | None = Field(default=None, description="Claimed frames / frames.")
    latency_s: LatencyPercentiles
    bins: list[HourBin] = Field(description="Equal time bins, oldest first.")
    source: str = Field(description="Where the numbers come from (the recent-batches ring buffer).")


class RecentBuffer(_Out):
    count: int
    maxlen: int


class Operations(_Out):
    workers: Workers
    queue: Queue
    imports: list[ImportSummary] = Field(description="Import jobs held (newest first).")
    config: dict[str, Any] = Field(description="The pipeline config in force (as the workers report it).")
    config_hash: str
    service: dict[str, Any] = Field(description="Service settings in force (no keys, no secrets).")
    state_backend: str
    recent_batches: RecentBuffer
    last_hour: LastHour
