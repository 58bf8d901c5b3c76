"""Service settings: where the cache lives, how many workers, limits, keys (from the environment).

:class:`Settings` (pydantic-settings) is the one place the service reads its environment: every field ``name`` is
read from ``MARLOC_<NAME>`` (upper case; the keys from ``MARLOC_ADMIN_API_KEYS`` / ``MARLOC_CLIENT_API_KEYS``), an
empty variable counts as unset, a value that does not validate fails at start-up with the variable's name
(:meth:`Settings.from_env`), and a value passed in (a ``marloc serve`` flag) wins over the environment.

API keys come from ``MARLOC_ADMIN_API_KEYS`` and ``MARLOC_CLIENT_API_KEYS`` (comma-separated). An entry is
``name:key`` (split at the first ``:``; the name is the key's identity in logs, metrics and ownership of jobs and
device state) or a bare key (its identity is ``key-`` + the first 12 hex digits of its SHA-256: the same on every
replica and after restarts). With neither set the service runs unauthenticated (development mode), which
:func:`check_bind_allowed` only allows on loopback.

Per-identity limits of the localize routes come from ``MARLOC_RATE_LIMIT_PER_S``, ``MARLOC_RATE_LIMIT_BURST``,
``MARLOC_MAX_CONCURRENT`` and ``MARLOC_CRASH_BACKOFF_MAX_S`` (see :class:`Settings`).
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path
from typing import Annotated, Any

from pydantic import AliasChoices, Field, PrivateAttr, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from reference_cache.mapillary.config import is_loopback
from reference_cache.stores import backend_of, is_url
from service.localization.io.reference_sigmas import ReferenceSigmaDefaults

DEFAULT_CACHE_DIR = Path("marloc-cache")  # the same default as `marloc cache` (reference_cache/cli.py)


MIN_KEY_CHARS = 16
"""Shortest API key accepted at start-up (a short key can be guessed; a generated one has 32 characters)."""
IDENTITY_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def identity_of_key(key: str) -> str:
    """The identity name of a bare key: derived from its SHA-256 (the same on every replica and after restarts;
    12 hex digits, so the key cannot be recovered from it)."""
    return "key-" + hashlib.sha256(key.encode()).hexdigest()[:12]


def parse_key_entries(entries: frozenset[str] | set[str] | list[str], env: str) -> dict[str, str]:
    """``{key: identity name}`` of configured key entries (``name:key``, split at the first ``:``, or a bare
    key).

    Raises:
        ValueError: an empty key or name, a key shorter than :data:`MIN_KEY_CHARS`, a name outside
            ``[A-Za-z0-9._-]`` (1-64 characters, starting with a
            letter or digit: it becomes a log field and a metric label), or one key given two names. The message
            names the entry by its position and its name, never by the key.
    """
    out: dict[str, str] = {}
    for i, entry in enumerate(sorted(entries)):
        name, sep, key = entry.partition(":")
        if not sep:
            name, key = identity_of_key(entry), entry
        name, key = name.strip(), key.strip()
        if not key:
            raise ValueError(f"{env}: entry {name!r} has an empty key")
        if not IDENTITY_NAME.match(name):
            raise ValueError(
                f"{env}: entry #{i + 1} names identity {name[:64]!r}; a name is 1-64 of [A-Za-z0-9._-], "
                "starting with a letter or digit (write name:key)"
            )
        if len(key) < MIN_KEY_CHARS:
            raise ValueError(
                f"{env}: entry {name!r} has a key of {len(key)} characters; keys are at least {MIN_KEY_CHARS} "
                'characters (generate one: python -c "import secrets; print(secrets.token_urlsafe(24))")'
            )
        if out.get(key, name) != name:
            raise ValueError(f"{env}: one key is given two names ({out[key]!r} and {name!r})")
        out[key] = name
    return out


class Settings(BaseSettings):
    """Everything the app and its worker pool are configured with.

    Attributes:
        host, port: where ``marloc serve`` binds.
        cache_dir: reference cache folder (SQLite + image files); an alias of a folder ``store_url``.
        store_url: the reference store: a folder (SQLite) or ``postgresql://...`` (PostgreSQL/PostGIS); None = the
            ``cache_dir`` folder. Precedence (``from_env``): flag, then ``MARLOC_STORE_URL``, then ``MARLOC_CACHE_DIR``.
        blobs_dir: a folder for image/feature blobs shared by every replica (``MARLOC_BLOBS_DIR``); None = inside
            the SQLite folder, or in the PostgreSQL database.
        workers: worker processes (each loads the models once); default one per core.
        queue_size: batches allowed to wait for a worker; beyond it requests get 503 + Retry-After.
        deadline_s: a request's deadline from arrival (queue + run); past it: 503 ``deadline-exceeded``.
        job_ttl_s: how long an asynchronous job's result is kept (in memory: jobs do not survive a restart).
        pipeline_config: ``load_config`` name or path (``default``, ``reference``, or a JSON file).
        pipeline_overrides: overrides merged into the pipeline config.
        admin_keys, client_keys: bearer API key entries, each ``name:key`` or a bare key (module docstring);
            both empty = unauthenticated development mode. Several keys may share one name (key rotation: they
            are one identity); a key both admin and client is admin.
        store_queries_dir: when set, query images are stored there (off by default: they are never stored).
        max_frames: frames per batch (at most 32, :data:`service.api.schemas.MAX_FRAMES`, which the schema
            enforces; a lower value is checked after validation).
        max_image_bytes: encoded size of one image.
        max_body_bytes: size of one request body (``MARLOC_MAX_BODY_BYTES``, default 64 MiB), counted while it is
            read (chunked bodies included) by :mod:`service.api.limits`; beyond it 413.
        body_memory_bytes: request bodies held in memory at once, all requests together
            (``MARLOC_BODY_MEMORY_BYTES``, default 2 x max_body_bytes); a request waits for its share (its
            Content-Length, or max_body_bytes while a chunked body is read) up to ``body_wait_s``, then 503;
            bodies up to 1 MB have a lane of their own (an eighth more), so large ones never delay them.
        body_wait_s: how long a request may wait for its share of ``body_memory_bytes``.
        body_min_rate, body_grace_s: a request body must arrive at ``body_min_rate`` bytes per second on average
            once ``body_grace_s`` seconds have passed since its first byte was awaited (``MARLOC_BODY_MIN_RATE``,
            default 16 KiB/s: a 3 MB batch may take 3 minutes, a slow mobile uplink is 10x faster;
            ``MARLOC_BODY_GRACE_S``, default 10 s), else 408 ``request-timeout``.
        linger_bytes, linger_s: an answer given before the body was read whole (401, 429, a 503 while Redis is
            gone, ...) first reads and discards the rest of the body, at most this many bytes within this many
            seconds (``MARLOC_LINGER_BYTES``, default 16 MiB: a large batch; ``MARLOC_LINGER_S``, default 5 s), so
            that clients which write their whole body before reading see the answer instead of a reset
            connection (:mod:`service.api.limits`).
        header_timeout_s: a request's line and headers must arrive within this many seconds of its first byte
            (``MARLOC_HEADER_TIMEOUT_S``, default 10), else the connection is closed (:mod:`service.api.server`).
        max_connections: connections served at once (``MARLOC_MAX_CONNECTIONS``, default 512; uvicorn's
            ``limit_concurrency``): a request arriving beyond it is answered 503 at once.
        forwarded_allow_ips: the proxies whose ``X-Forwarded-For`` / ``X-Forwarded-Proto`` are believed
            (``MARLOC_FORWARDED_ALLOW_IPS``, comma-separated addresses / networks; None = uvicorn's default:
            ``$FORWARDED_ALLOW_IPS``, else 127.0.0.1 and ::1): a request from one of them is the forwarded
            client's for the per-source limits (the wrong-key throttle). Set it to the balancer's address, or
            every client behind the balancer is one source.
        max_image_pixels: decoded width x height of one image.
        max_jpeg_scans: most scans (``SOS`` markers) of one JPEG (``MARLOC_MAX_JPEG_SCANS``, default 100: ten
            times libjpeg's progressive script), counted from its marker segments before decoding; beyond it 413.
        decode_timeout_s: how long one image may take to decode (``MARLOC_DECODE_TIMEOUT_S``, default 5 s; a
            20 MP JPEG takes well under 1 s on one core); past it its decoder process is killed, the image
            refused (413) and the decoding slot free again (:mod:`service.api.decoder`).
        max_batch_pixels: decoded width x height of all images of one localize batch (``MARLOC_MAX_BATCH_PIXELS``,
            default 20 MP: about 10 frames of a 1920x1080 headset camera, 65 VGA frames; 60 MB as RGB), checked
            from the image headers before any pixel is decoded; beyond it 413.
        max_references_without_prior: a request without prior (own or from continuity) uses every reference of
            the cache when the cache holds at most this many, otherwise it gets 422 ``prior-required``.
        prior_min_radius_m: smallest search radius around a position prior.
        prior_max_radius_m: largest search radius around a position prior (``MARLOC_PRIOR_MAX_RADIUS_M``,
            default 5000 m: a coarse network fix; the radius is 3 x the prior's stated accuracy, so accuracies
            above ~1.7 km are searched as 5 km), which bounds the store query of a request.
        continuity_ttl_s: how long a device's last answer is remembered for continuity.
        continuity_devices_per_identity: devices remembered per key identity in the in-memory continuity state
            (``MARLOC_CONTINUITY_DEVICES_PER_IDENTITY``, default 1000; 10 000 in all): a new device beyond it
            forgets that identity's least recently used device, never another identity's. (With Redis each
            device state expires on its own after ``continuity_ttl_s``; none evicts another's.)
        continuity_radius_m: search radius around the position predicted from a device's previous answer (plus
            10 % of the distance moved since, for VIO drift).
        reference_area_m: with a prior, the candidate set is every reference within this distance of the prior
            (centre snapped to a grid, so successive batches share a set); the prior's own radius then filters
            inside the pipeline.
        worker_feature_cache_mb: per worker, reference features kept in memory between requests (LRU).
        redis_url: when set, shared state (jobs, continuity, rate limits, recent batches) lives in that Redis
            server (scale-out); otherwise in this process's memory (the embedded default).
        redis_prefix: prefix of every Redis key of this deployment (state and queue); replicas of one deployment
            share it.
        job_run_timeout_s: with ``redis_url``, how long one try of a queued job may run; a job whose replica died
            mid-try is run again by another replica this + 10 s after that try started (the queue library's
            in-progress lease).
        rate_limit_per_s, rate_limit_burst: per key identity, localize batches per second (token bucket,
            ``MARLOC_RATE_LIMIT_PER_S``, default 5: a headset sends a few per second) and the burst allowed above
            it (``MARLOC_RATE_LIMIT_BURST``, default 10). Over it: 429 ``rate-limited`` with Retry-After.
        auth_fail_burst, auth_fail_per_s: wrong API keys allowed per source address before it is refused
            (``MARLOC_AUTH_FAIL_BURST``, default 20) and how fast that allowance comes back
            (``MARLOC_AUTH_FAIL_PER_S``, default 0.2: one guess per 5 s); beyond it 429 ``auth-throttled``
            (:class:`service.api.limits.FailedAuthThrottle`).
        max_concurrent: per key identity, localize batches in flight at once (sync and async together;
            ``MARLOC_MAX_CONCURRENT``, default 4).
        crash_backoff_max_s: a batch whose worker died strikes its identity; from the second consecutive strike
            on it is refused (429) for 1, 2, 4, ... seconds, at most this long (``MARLOC_CRASH_BACKOFF_MAX_S``,
            default 300); a batch that runs to completion forgives the strikes.
        recent_batches: how many recent batches' metadata (never images) the traffic ring buffer keeps
            (``MARLOC_RECENT_BATCHES``).
        max_concurrent_imports: Mapillary import jobs running at once in this process (beyond: 503
            ``imports-saturated``); env ``MARLOC_MAX_CONCURRENT_IMPORTS``.
        mapillary_api_base, mapillary_image_hosts, mapillary_allow_http_loopback: where the Mapillary importer
            may connect (operator configuration only, never a request body); None = the importer's own
            defaults and environment (``MARLOC_MAPILLARY_API_BASE``, ``MARLOC_MAPILLARY_IMAGE_HOSTS``,
            ``MARLOC_MAPILLARY_ALLOW_HTTP_LOOPBACK``; see :class:`reference_cache.mapillary.MapillaryConfig`).
        console_tile_url: optional slippy-map tile URL template (``{z}/{x}/{y}``) drawn under the console's
            coverage plot (``MARLOC_CONSOLE_TILE_URL``); none by default, so the console talks to no other host.
        console_tile_attribution: the attribution text the tile provider requires
            (``MARLOC_CONSOLE_TILE_ATTRIBUTION``).
        reference_sigma_defaults: the 1-sigma a reference that states none takes, per source kind (``upload``,
            ``scene``, ``mapillary``), as JSON (``MARLOC_REFERENCE_SIGMA_DEFAULTS``, e.g. ``{"upload":
            {"position_sigma_m": 3, "orientation_sigma_deg": 5}}``); None = the built-in defaults (upload and scene:
            exact, mapillary: 0.5 m / 1 degree; see :mod:`service.localization.io.reference_sigmas`). Checked at
            start-up.
        log_level: the worker processes' log level (``MARLOC_LOG_LEVEL``, default INFO; ``marloc serve
            --log-level`` sets the serving process's own).
        mapillary_token: the Mapillary client token of operator-started imports (``MARLOC_MAPILLARY_TOKEN``); a
            request's own ``access_token`` wins. None = the importer's own default (its environment).
        use_refined_poses: hand the localizer a reference's registered (refined) pose and covariance where one is
            stored (``MARLOC_USE_REFINED_POSES``, default on; ``0`` for the stated poses and sigmas). On because the
            refined covariances hold the registration's residuals and the capture-common share (kitti02-street
            noisy-sfm NEES 27 -> 6.3): on the noisy-reference variants the answers on refined references are
            nearer the truth (kitti02-street noisy-sfm 0.63 -> 0.43 m, 1.89 -> 0.59 deg) with no claim beyond 3x
            its stated radius (bench/README.md, "Reference registration", the localizer table).
        register_on_ingest: register references as they arrive (``MARLOC_REGISTER_ON_INGEST=1``): every uploaded
            reference is queued for :func:`reference_cache.register.register_new` (its nearest stored neighbours
            at their refined poses, bounded cost per reference), run by one background thread of the serving
            process, off the request path (:class:`reference_cache.register.IngestRegistrar`); the same thread
            stores the metric relative poses of the references every localized batch matched (batch
            constraints), which later registrations use. Off by default: registration then runs on demand
            (``marloc cache register``, ``POST /v1/admin/registration``) only.
    """

    model_config = SettingsConfigDict(
        env_prefix="MARLOC_",
        env_ignore_empty=True,  # MARLOC_X= (empty) counts as unset
        extra="ignore",  # other MARLOC_* variables belong to other programs (balancer, tests, client)
        hide_input_in_errors=True,  # a validation error never prints a key
        validate_by_name=True,
    )

    host: str = "127.0.0.1"
    port: int = 8080
    cache_dir: Path = DEFAULT_CACHE_DIR
    store_url: str | None = None
    blobs_dir: Path | None = None
    workers: int = Field(default_factory=lambda: max(1, os.cpu_count() or 1))
    queue_size: int | None = None
    deadline_s: float = 120.0
    job_ttl_s: float = 3600.0
    pipeline_config: str | None = "default"
    pipeline_overrides: dict[str, Any] | None = None
    admin_keys: Annotated[frozenset[str], NoDecode] = Field(
        frozenset(), validation_alias=AliasChoices("admin_keys", "MARLOC_ADMIN_API_KEYS")
    )
    client_keys: Annotated[frozenset[str], NoDecode] = Field(
        frozenset(), validation_alias=AliasChoices("client_keys", "MARLOC_CLIENT_API_KEYS")
    )
    store_queries_dir: Path | None = None
    max_frames: int = 32
    max_image_bytes: int = 16 * 1024 * 1024
    max_body_bytes: int = 64 * 1024 * 1024
    body_memory_bytes: int | None = None
    body_wait_s: float = 60.0
    body_min_rate: float = 16 * 1024.0
    body_grace_s: float = 10.0
    linger_bytes: int = 16 * 1024 * 1024
    linger_s: float = 5.0
    header_timeout_s: float = 10.0
    max_connections: int = 512
    forwarded_allow_ips: str | None = None
    max_image_pixels: int = 40_000_000
    max_jpeg_scans: int = 100
    decode_timeout_s: float = 5.0
    max_batch_pixels: int = 20_000_000
    max_references_without_prior: int = 2000
    prior_min_radius_m: float = 100.0
    prior_max_radius_m: float = 5000.0
    continuity_ttl_s: float = 600.0
    continuity_radius_m: float = 50.0
    continuity_devices_per_identity: int = 1_000
    reference_area_m: float = 1000.0
    worker_feature_cache_mb: int = 256
    redis_url: str | None = None
    redis_prefix: str = "marloc:"
    job_run_timeout_s: float = 40.0
    rate_limit_per_s: float = 5.0
    rate_limit_burst: int = 10
    max_concurrent: int = 4
    auth_fail_burst: int = 20
    auth_fail_per_s: float = 0.2
    crash_backoff_max_s: float = 300.0
    recent_batches: int = 500
    max_concurrent_imports: int = 2
    mapillary_api_base: str | None = None
    mapillary_image_hosts: Annotated[list[str] | None, NoDecode] = None
    mapillary_allow_http_loopback: bool | None = None
    mapillary_token: SecretStr | None = None
    console_tile_url: str | None = None
    console_tile_attribution: str = ""
    reference_sigma_defaults: str | None = None
    use_refined_poses: bool = True
    register_on_ingest: bool = False
    log_level: str = "INFO"

    _key_cache: tuple[Any, Any] | None = PrivateAttr(default=None)

    @field_validator("admin_keys", "client_keys", mode="before")
    @classmethod
    def _comma_separated_keys(cls, v: Any) -> Any:
        """A string (the environment's form) is a comma-separated list; blanks around entries are dropped."""
        if isinstance(v, str):
            return frozenset(k.strip() for k in v.split(",") if k.strip())
        return v

    @field_validator("mapillary_image_hosts", mode="before")
    @classmethod
    def _comma_separated_hosts(cls, v: Any) -> Any:
        if isinstance(v, str):
            return [h.strip() for h in v.split(",") if h.strip()]
        return v

    @model_validator(mode="after")
    def _derive_and_check(self) -> Settings:
        if self.store_url is not None and not is_url(self.store_url):  # a folder: the same as cache_dir
            self.cache_dir, self.store_url = Path(self.store_url), None
        if self.store_url is not None:
            backend_of(self.store_url)  # a URL no backend opens fails here, at start-up
        if self.queue_size is None:
            self.queue_size = 2 * self.workers
        if self.body_memory_bytes is None:
            self.body_memory_bytes = 2 * self.max_body_bytes
        if not (self.body_min_rate > 0 and self.body_grace_s >= 0):
            raise ValueError("body_min_rate must be > 0 and body_grace_s >= 0")
        self.key_identities()  # a bad key entry fails here, at start-up
        ReferenceSigmaDefaults.parse(self.reference_sigma_defaults)  # so does a bad sigma default
        return self

    @property
    def store_location(self) -> str:
        """What the store is opened from: ``store_url`` or the ``cache_dir`` folder."""
        return self.store_url or str(self.cache_dir)

    @property
    def auth_enabled(self) -> bool:
        return bool(self.admin_keys or self.client_keys)

    def key_identities(self) -> tuple[dict[str, str], dict[str, str]]:
        """``({admin key: name}, {client key: name})``, from :attr:`admin_keys` / :attr:`client_keys`; a key in
        both lists is only an admin key. Raises ValueError for a bad entry (:func:`parse_key_entries`)."""
        cached = self._key_cache
        if cached is not None and cached[0] == (self.admin_keys, self.client_keys):
            return cached[1]
        admin = parse_key_entries(self.admin_keys, "MARLOC_ADMIN_API_KEYS")
        client = {
            k: v for k, v in parse_key_entries(self.client_keys, "MARLOC_CLIENT_API_KEYS").items() if k not in admin
        }
        both = sorted(set(admin.values()) & set(client.values()))
        if both:
            raise ValueError(f"identity {both[0]!r} is named by an admin key and by a client key; use two names")
        self._key_cache = ((self.admin_keys, self.client_keys), (admin, client))
        return admin, client

    def identity_names(self) -> frozenset[str]:
        """Every configured identity name (the bounded label set of per-key metrics)."""
        admin, client = self.key_identities()
        return frozenset(admin.values()) | frozenset(client.values())

    @classmethod
    def env_name(cls, field: str) -> str:
        """The environment variable of a field (``MARLOC_`` + its name upper-cased, or its alias)."""
        alias = cls.model_fields[field].validation_alias
        if isinstance(alias, AliasChoices):
            return str(alias.choices[-1])
        return "MARLOC_" + field.upper()

    @classmethod
    def from_env(cls, **overrides: Any) -> Settings:
        """Settings from the environment, with ``overrides`` (a ``marloc serve`` flag; None = not given) winning
        over it. ``--cache`` (``cache_dir``) also beats ``MARLOC_STORE_URL``, which beats ``MARLOC_CACHE_DIR``.

        Raises:
            ValueError: a value that does not validate; the message names its variable (or flag) and never
                shows a key or token.
        """
        kw = {k: v for k, v in overrides.items() if v is not None}
        if "cache_dir" in kw and "store_url" not in kw:
            kw["store_url"] = None  # the --cache flag beats MARLOC_STORE_URL
        try:
            return cls(**kw)
        except ValidationError as exc:
            raise ValueError(cls._explain(exc, given=set(kw))) from None

    @classmethod
    def _explain(cls, exc: ValidationError, given: set[str]) -> str:
        """One line per error: ``MARLOC_X: why`` (``--flag`` fields by their name), the value only where it is
        no secret."""
        lines = []
        for err in exc.errors(include_url=False):
            msg = str(err["msg"]).removeprefix("Value error, ")
            field = str(err["loc"][0]) if err["loc"] else ""
            if field not in cls.model_fields:
                lines.append(msg)
                continue
            where = field if field in given else cls.env_name(field)
            if not any(w in field for w in ("key", "token")):
                where += f"={err.get('input')!r}"
            lines.append(f"{where}: {msg}")
        return "; ".join(lines)


def check_bind_allowed(settings: Settings) -> str | None:
    """None when ``settings`` may serve; else why not (no API keys on a non-loopback address)."""
    if not settings.auth_enabled and not is_loopback(settings.host):
        return (
            f"refusing to serve on {settings.host} without API keys: set MARLOC_ADMIN_API_KEYS / "
            "MARLOC_CLIENT_API_KEYS, or bind to 127.0.0.1 for keyless development mode"
        )
    return None
