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
