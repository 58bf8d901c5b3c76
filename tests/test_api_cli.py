"""``marloc serve`` refuses a non-loopback address without API keys (and says why); settings from the env."""

from __future__ import annotations

import os
import subprocess
import sys

from service.api.settings import Settings, check_bind_allowed, is_loopback


def test_refuses_public_bind_without_keys(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
    r = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--host", "0.0.0.0", "--cache",
                        str(tmp_path)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2
    assert "refusing to serve on 0.0.0.0 without API keys" in r.stderr


def test_bind_rules_and_keys_from_env(monkeypatch):
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost") and is_loopback("127.8.0.1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.2")
    assert check_bind_allowed(Settings(host="127.0.0.1")) is None
    assert check_bind_allowed(Settings(host="0.0.0.0")) is not None
    monkeypatch.setenv("MARLOC_ADMIN_API_KEYS", "admin-key-000001, admin-key-000002 ,")
    monkeypatch.setenv("MARLOC_CLIENT_API_KEYS", "client-key-00001")
    s = Settings.from_env(host="0.0.0.0", workers=3)
    assert s.admin_keys == {"admin-key-000001", "admin-key-000002"} and s.client_keys == {"client-key-00001"}
    assert s.queue_size == 6
    assert check_bind_allowed(s) is None


def test_refuses_a_bad_pipeline_config(tmp_path):
    r = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--cache", str(tmp_path), "--set",
                        '{"candidates": {"kk": 1}}'], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "invalid pipeline config" in r.stderr


# Every variable the service read before it moved to pydantic-settings, with a valid value and the field it sets.
_ENV_FIELDS = {
    "MARLOC_BLOBS_DIR": ("blobs_dir", "/tmp/b", "/tmp/b"),
    "MARLOC_WORKER_FEATURE_CACHE_MB": ("worker_feature_cache_mb", "64", 64),
    "MARLOC_REDIS_URL": ("redis_url", "redis://127.0.0.1:6399/3", "redis://127.0.0.1:6399/3"),
    "MARLOC_REDIS_PREFIX": ("redis_prefix", "dep1:", "dep1:"),
    "MARLOC_JOB_RUN_TIMEOUT_S": ("job_run_timeout_s", "12.5", 12.5),
    "MARLOC_MAX_CONCURRENT_IMPORTS": ("max_concurrent_imports", "5", 5),
    "MARLOC_MAX_BODY_BYTES": ("max_body_bytes", "1000000", 1_000_000),
    "MARLOC_BODY_MEMORY_BYTES": ("body_memory_bytes", "3000000", 3_000_000),
    "MARLOC_LINGER_BYTES": ("linger_bytes", "1234", 1234),
    "MARLOC_BODY_MIN_RATE": ("body_min_rate", "100.5", 100.5),
    "MARLOC_BODY_GRACE_S": ("body_grace_s", "3", 3.0),
    "MARLOC_LINGER_S": ("linger_s", "2.5", 2.5),
    "MARLOC_MAX_BATCH_PIXELS": ("max_batch_pixels", "999", 999),
    "MARLOC_REFERENCE_SIGMA_DEFAULTS": ("reference_sigma_defaults", '{"upload": {"position_sigma_m": 3}}',
                                        '{"upload": {"position_sigma_m": 3}}'),
    "MARLOC_MAX_JPEG_SCANS": ("max_jpeg_scans", "7", 7),
    "MARLOC_HEADER_TIMEOUT_S": ("header_timeout_s", "4", 4.0),
    "MARLOC_AUTH_FAIL_BURST": ("auth_fail_burst", "9", 9),
    "MARLOC_PRIOR_MAX_RADIUS_M": ("prior_max_radius_m", "700", 700.0),
    "MARLOC_CONTINUITY_DEVICES_PER_IDENTITY": ("continuity_devices_per_identity", "17", 17),
    "MARLOC_AUTH_FAIL_PER_S": ("auth_fail_per_s", "0.5", 0.5),
    "MARLOC_MAX_CONNECTIONS": ("max_connections", "33", 33),
    "MARLOC_FORWARDED_ALLOW_IPS": ("forwarded_allow_ips", "10.0.0.2", "10.0.0.2"),
    "MARLOC_DECODE_TIMEOUT_S": ("decode_timeout_s", "1.5", 1.5),
    "MARLOC_USE_REFINED_POSES": ("use_refined_poses", "no", False),
    "MARLOC_REGISTER_ON_INGEST": ("register_on_ingest", "1", True),
    "MARLOC_STORE_QUERIES_DIR": ("store_queries_dir", "/tmp/q", "/tmp/q"),
    "MARLOC_RECENT_BATCHES": ("recent_batches", "42", 42),
    "MARLOC_CONSOLE_TILE_URL": ("console_tile_url", "https://t.example/{z}/{x}/{y}.png",
                                "https://t.example/{z}/{x}/{y}.png"),
    "MARLOC_CONSOLE_TILE_ATTRIBUTION": ("console_tile_attribution", "(c) someone", "(c) someone"),
    "MARLOC_RATE_LIMIT_PER_S": ("rate_limit_per_s", "2.5", 2.5),
    "MARLOC_RATE_LIMIT_BURST": ("rate_limit_burst", "7", 7),
    "MARLOC_MAX_CONCURRENT": ("max_concurrent", "3", 3),
    "MARLOC_CRASH_BACKOFF_MAX_S": ("crash_backoff_max_s", "60", 60.0),
    "MARLOC_MAPILLARY_API_BASE": ("mapillary_api_base", "https://graph.example", "https://graph.example"),
    "MARLOC_MAPILLARY_IMAGE_HOSTS": ("mapillary_image_hosts", "a.example, b.example", ["a.example", "b.example"]),
    "MARLOC_MAPILLARY_ALLOW_HTTP_LOOPBACK": ("mapillary_allow_http_loopback", "1", True),
    "MARLOC_LOG_LEVEL": ("log_level", "DEBUG", "DEBUG"),
}


def _clean_env(monkeypatch) -> None:
    for k in list(os.environ):
        if k.startswith("MARLOC_"):
            monkeypatch.delenv(k)


def test_every_variable_sets_its_field_and_a_flag_wins(monkeypatch):
    _clean_env(monkeypatch)
    default = Settings.from_env()
    for env, (field, raw, _) in _ENV_FIELDS.items():
        assert Settings.env_name(field) == env
        monkeypatch.setenv(env, raw)
    s = Settings.from_env()
    for env, (field, _, want) in _ENV_FIELDS.items():
        got = getattr(s, field)
        assert (str(got) if field.endswith("_dir") else got) == want, env
        assert getattr(default, field) != got, f"{env}: the test value must differ from the default"
    assert Settings.from_env(redis_url="redis://flag:6379/0").redis_url == "redis://flag:6379/0"
    monkeypatch.setenv("MARLOC_MAPILLARY_TOKEN", "tok-0123456789")
    assert Settings.from_env().mapillary_token.get_secret_value() == "tok-0123456789"
    monkeypatch.setenv("MARLOC_RATE_LIMIT_BURST", "")  # empty = unset
    assert Settings.from_env().rate_limit_burst == default.rate_limit_burst


def test_a_bad_value_names_its_variable_and_never_a_key(monkeypatch):
    import pytest

    _clean_env(monkeypatch)
    monkeypatch.setenv("MARLOC_RATE_LIMIT_PER_S", "fast")
    with pytest.raises(ValueError, match="MARLOC_RATE_LIMIT_PER_S='fast'"):
        Settings.from_env()
    monkeypatch.delenv("MARLOC_RATE_LIMIT_PER_S")
    monkeypatch.setenv("MARLOC_USE_REFINED_POSES", "maybe")
    with pytest.raises(ValueError, match="MARLOC_USE_REFINED_POSES"):
        Settings.from_env()
    monkeypatch.delenv("MARLOC_USE_REFINED_POSES")
    with pytest.raises(ValueError, match="^port='x'"):  # a flag's value is named by its field, not a variable
        Settings.from_env(port="x")
    monkeypatch.setenv("MARLOC_CLIENT_API_KEYS", "alice:short-secret")
    with pytest.raises(ValueError, match="MARLOC_CLIENT_API_KEYS") as err:
        Settings.from_env()
    assert "short-secret" not in str(err.value)
