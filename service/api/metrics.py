"""Prometheus metrics in the text exposition format (0.0.4), without a client library.

Exposed at ``GET /metrics``: request counts by route/method/status, request latency, per-stage pipeline
latency,
queue depth, busy workers, worker restarts, frames localized / total (the localized ratio is their quotient).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable

MAX_SERIES = 1000
"""Most label sets one metric keeps; any further label set is counted under labels all ``other`` (a bug or an
attacker cannot grow the scrape or the memory without bound)."""

DEFAULT_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0)


def _fmt_labels(names: tuple[str, ...], values: tuple[str, ...], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _escape(v: str) -> str:
    return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _num(v: float) -> str:
    v = float(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)


def _bounded(series: dict[tuple[str, ...], object], label_values: tuple[str, ...]) -> tuple[str, ...]:
    """``label_values``, or all ``other`` when the metric already holds MAX_SERIES other label sets."""
    if label_values in series or len(series) < MAX_SERIES:
        return label_values
    return ("other",) * len(label_values)


class Counter:
    def __init__(self, name: str, help_: str, labels: tuple[str, ...] = ()) -> None:
        self.name, self.help, self.labels = name, help_, labels
        self._values: dict[tuple[str, ...], float] = {}
        self._lock = threading.Lock()

    def inc(self, *label_values: str, amount: float = 1.0) -> None:
        with self._lock:
            label_values = _bounded(self._values, label_values)
            self._values[label_values] = self._values.get(label_values, 0.0) + amount

    def value(self, *label_values: str) -> float:
        return self._values.get(label_values, 0.0)

    def render(self, drop: tuple[str, ...] = ()) -> Iterable[str]:
        """The counter's lines; labels in ``drop`` are summed over (their values are not shown)."""
        yield f"# HELP {self.name} {self.help}"
        yield f"# TYPE {self.name} counter"
        keep = [i for i, n in enumerate(self.labels) if n not in drop]
        with self._lock:
            summed: dict[tuple[str, ...], float] = {}
            for lv, v in self._values.items():
                k = tuple(lv[i] for i in keep)
                summed[k] = summed.get(k, 0.0) + v
        items = sorted(summed.items())
        names = tuple(self.labels[i] for i in keep)
        if not items and not names:
            items = [((), 0.0)]
        for lv, v in items:
            yield f"{self.name}{_fmt_labels(names, lv)} {_num(v)}"


class Histogram:
    def __init__(
        self,
        name: str,
        help_: str,
        labels: tuple[str, ...] = (),
        buckets: tuple[float, ...] = DEFAULT_BUCKETS,
    ) -> None:
        self.name, self.help, self.labels, self.buckets = name, help_, labels, tuple(sorted(buckets))
        self._data: dict[tuple[str, ...], list[float]] = {}  # counts per bucket + [sum, count]
        self._lock = threading.Lock()

    def observe(self, value: float, *label_values: str) -> None:
        with self._lock:
            label_values = _bounded(self._data, label_values)
            d = self._data.setdefault(label_values, [0.0] * (len(self.buckets) + 2))
            for i, b in enumerate(self.buckets):
                if value <= b:
                    d[i] += 1
            d[-2] += value
            d[-1] += 1

    def render(self) -> Iterable[str]:
        yield f"# HELP {self.name} {self.help}"
        yield f"# TYPE {self.name} histogram"
        with self._lock:
            items = sorted((k, list(v)) for k, v in self._data.items())
        for lv, d in items:
            for i, b in enumerate(self.buckets):
                le = 'le="' + _num(b) + '"'
                yield f"{self.name}_bucket{_fmt_labels(self.labels, lv, le)} {_num(d[i])}"
            inf = 'le="+Inf"'
            yield f"{self.name}_bucket{_fmt_labels(self.labels, lv, inf)} {_num(d[-1])}"
            yield f"{self.name}_sum{_fmt_labels(self.labels, lv)} {_num(d[-2])}"
            yield f"{self.name}_count{_fmt_labels(self.labels, lv)} {_num(d[-1])}"


class Gauge:
    """A gauge read from a callable at scrape time."""

    def __init__(self, name: str, help_: str, fn: Callable[[], float]) -> None:
        self.name, self.help, self.fn = name, help_, fn

    def render(self) -> Iterable[str]:
        yield f"# HELP {self.name} {self.help}"
        yield f"# TYPE {self.name} gauge"
        try:
            v = float(self.fn())
        except Exception:  # a gauge must never break the scrape
            v = float("nan")
        yield f"{self.name} {_num(v)}"


class Metrics:
    """The service's metrics (one instance per app)."""

    def __init__(self) -> None:
        self.requests = Counter(
            "marloc_http_requests_total",
            "HTTP requests by route, method and status",
            ("route", "method", "status"),
        )
        self.latency = Histogram(
            "marloc_http_request_duration_seconds", "HTTP request latency by route", ("route", "method")
        )
        self.stage = Histogram("marloc_stage_duration_seconds", "Localization latency per stage", ("stage",))
        self.frames = Counter("marloc_frames_total", "Query frames answered, by status", ("status",))
        self.batches = Counter("marloc_batches_total", "Query batches answered, by status", ("status",))
        self.rejected = Counter("marloc_rejected_total", "Requests refused by the pool, by reason", ("reason",))
        self.feature_cache = Counter(
            "marloc_feature_cache_lookups_total",
            "Reference-feature lookups in the workers' warm LRU, by result (hit | miss)",
            ("result",),
        )
        # Per key identity (label values: configured identities only, service.api.admission.identity_label)
        self.key_batches = Counter(
            "marloc_key_batches_total", "Localize batches by key identity and outcome", ("identity", "outcome")
        )
        self.key_refused = Counter(
            "marloc_key_rate_limited_total",
            "Localize batches refused by key identity and reason",
            ("identity", "reason"),
        )
        self.gauges: list[Gauge] = []

    def add_gauge(self, name: str, help_: str, fn: Callable[[], float]) -> None:
        self.gauges.append(Gauge(name, help_, fn))

    def localized_ratio(self) -> float:
        total = sum(self.frames._values.values())
        claimed = self.frames.value("localized") + self.frames.value("propagated")
        return claimed / total if total else 0.0

    def render(self, identities: bool = True) -> str:
        """The exposition text; ``identities=False`` (an anonymous scrape) sums the per-identity counters over
        their ``identity`` label, so that no key identity's name or traffic is shown."""
        lines: list[str] = []
        for m in (
            self.requests,
            self.latency,
            self.stage,
            self.frames,
            self.batches,
            self.rejected,
            self.feature_cache,
            *self.gauges,
        ):
            lines.extend(m.render())
        for c in (self.key_batches, self.key_refused):
            lines.extend(c.render(drop=() if identities else ("identity",)))
        lines.extend(
            Gauge("marloc_localized_ratio", "Claimed frames / all frames answered", self.localized_ratio).render()
        )
        return "\n".join(lines) + "\n"
