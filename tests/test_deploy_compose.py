"""The shipped deployment as shipped: each compose service's effective command and environment, resolved from
``docker/compose*.yaml`` and ``docker/Dockerfile`` with compose's override rules (tests/_compose.py; there is no
Docker daemon here), then the settings ``marloc serve`` would run with (``service.api.cli.settings_from_args``).

- scale-out: every replica opens the shared PostGIS store and Redis (same URLs, credentials the database and
  Redis services are configured with), requires keys, and the balancer lists every replica, terminates TLS
  from a mounted certificate and publishes nothing else;
- passwords come from the environment (docker/.env): compose refuses to start without them, none is in a file;
- single service: the store is the image's MARLOC_CACHE_DIR on the named volume, published on loopback only.
"""

from __future__ import annotations

import ipaddress
import os
import secrets
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

from service.api.cli import settings_from_args
from service.api.settings import Settings, check_bind_allowed
from service.cli import build_parser
from tests._compose import InterpolationError, Service, interpolate, load_compose, published

DOCKER = Path(__file__).resolve().parents[1] / "docker"
SCALE = DOCKER / "compose.scale.yaml"
SINGLE = DOCKER / "compose.yaml"
MARLOC_DOCKERFILE = (DOCKER / "Dockerfile").resolve()


@pytest.fixture
def dotenv() -> dict[str, str]:
    """What an operator's docker/.env holds (fresh random values, so nothing can match by accident)."""
    return {
        "MARLOC_ADMIN_API_KEYS": f"ops:{secrets.token_hex(16)}",
        "MARLOC_CLIENT_API_KEYS": f"headsets:{secrets.token_hex(16)}",
        "POSTGRES_PASSWORD": secrets.token_hex(12),
        "REDIS_PASSWORD": secrets.token_hex(12),
    }


def _settings(svc: Service, monkeypatch: pytest.MonkeyPatch) -> Settings:
    """The settings ``svc``'s container would serve with: its argv parsed by ``marloc``'s own parser, its
    environment (image ENV + compose) as the only MARLOC_* / PG* variables."""
    assert svc.argv[:2] == ["marloc", "serve"], f"{svc.name} does not run marloc serve: {svc.argv}"
    args = build_parser().parse_args(svc.argv[1:])
    for k in list(os.environ):
        if k.startswith(("MARLOC_", "PG")):
            monkeypatch.delenv(k)
    for k, v in svc.env.items():
        monkeypatch.setenv(k, v)
    return settings_from_args(args)


def _marloc_services(services: dict[str, Service]) -> list[Service]:
    return [s for s in services.values() if s.dockerfile == MARLOC_DOCKERFILE]


def test_interpolation_follows_compose():
    env = {"A": "x", "E": ""}
    assert interpolate("$A ${A} $$A ${B:-d} ${E:-d} ${E-d} ${A:+r} ${B+r}", env) == "x x $A d d  r "
    with pytest.raises(InterpolationError, match="B: say"):
        interpolate("${B:?say}", env)
    with pytest.raises(InterpolationError):
        interpolate("${E:?empty}", env)


def test_no_override_file_changes_what_ships():
    """`docker compose -f X.yaml` also reads X.override.yaml beside it; none may silently change the files tested."""
    for name in ("compose.override.yaml", "compose.override.yml", "docker-compose.override.yml",
                 "compose.scale.override.yaml"):
        assert not (DOCKER / name).exists(), name


def test_replicas_use_the_shared_store_and_redis_with_their_credentials(dotenv, monkeypatch):
    doc, services = load_compose(SCALE, dotenv)
    replicas = _marloc_services(services)
    assert len(replicas) >= 2
    resolved = {r.name: _settings(r, monkeypatch) for r in replicas}
    for name, st in resolved.items():
        assert st.store_url is not None, f"{name} opens a local store {st.cache_dir}, not the shared one"
        assert st.redis_url is not None, f"{name} keeps state in memory"
        assert st.auth_enabled and check_bind_allowed(st) is None
        assert (st.host, st.port) == ("0.0.0.0", 8080)
    # one store, one Redis, one key prefix, one set of keys for all of them
    for attr in ("store_url", "blobs_dir", "redis_url", "redis_prefix", "admin_keys", "client_keys"):
        assert len({getattr(st, attr) for st in resolved.values()}) == 1, attr
    st = next(iter(resolved.values()))
    assert st.admin_keys == frozenset({dotenv["MARLOC_ADMIN_API_KEYS"]})

    db = urlsplit(st.store_url)
    pg = services[db.hostname]
    assert pg.spec["image"].startswith("postgis/postgis:")
    assert (unquote(db.username), unquote(db.password), db.path.lstrip("/")) == (
        pg.env["POSTGRES_USER"], pg.env["POSTGRES_PASSWORD"], pg.env["POSTGRES_DB"])
    assert pg.env["POSTGRES_PASSWORD"] == dotenv["POSTGRES_PASSWORD"]

    rd = urlsplit(st.redis_url)
    redis = services[rd.hostname]
    assert redis.spec["image"].startswith("redis:")
    assert unquote(rd.password) == redis.env["REDISCLI_AUTH"] == dotenv["REDIS_PASSWORD"]
    # redis-server is configured with that password (on stdin, so not on its command line)
    script = redis.argv[-1]
    assert redis.argv[:2] == ["sh", "-c"] and "exec redis-server -" in script
    assert "requirepass $REDISCLI_AUTH" in script and dotenv["REDIS_PASSWORD"] not in " ".join(redis.argv)
    assert "noeviction" in script  # a queued job's key must never be evicted
    for dep in (pg.name, redis.name):
        assert all(dep in r.spec.get("depends_on", {}) for r in replicas)


def test_passwords_and_keys_are_required_not_defaulted(dotenv):
    for missing in ("POSTGRES_PASSWORD", "REDIS_PASSWORD", "MARLOC_ADMIN_API_KEYS"):
        env = {k: v for k, v in dotenv.items() if k != missing}
        with pytest.raises(InterpolationError, match=missing):
            load_compose(SCALE, env)
        env[missing] = ""  # an empty password is no password
        with pytest.raises(InterpolationError, match=missing):
            load_compose(SCALE, env)


def test_balancer_lists_every_replica_and_only_publishes_tls_and_its_redirect(dotenv):
    doc, services = load_compose(SCALE, dotenv)
    replicas = _marloc_services(services)
    lb = [s for s in services.values() if str(s.spec.get("image", "")).startswith("haproxy:")]
    assert len(lb) == 1
    lb = lb[0]
    listed = {v for k, v in lb.env.items() if k.startswith("MARLOC_REPLICA_")}
    assert listed == {f"{r.name}:8080" for r in replicas}
    assert len(listed) <= 8  # docker/haproxy.cfg has 8 server slots
    mounts = {m.split(":")[1]: m.split(":")[0] for m in lb.spec["volumes"]}
    assert mounts["/usr/local/etc/haproxy/haproxy.cfg"] == "./haproxy.cfg"
    cert = lb.env["MARLOC_LB_CERT"]
    assert any(cert.startswith(target + "/") for target in mounts), "the certificate is not on a mounted path"
    tls_port = int(lb.env["MARLOC_LB_TLS_BIND"].rsplit(":", 1)[1])
    http_port = int(lb.env["MARLOC_LB_BIND"].rsplit(":", 1)[1])
    assert sorted(p for _, p in published(lb.spec)) == sorted([http_port, tls_port])
    assert lb.env["MARLOC_LB_HTTPS_PORT"] == "443"
    # the replicas trust X-Forwarded-For from the balancer's fixed address only (it sets the header itself)
    lb_ip = lb.spec["networks"]["default"]["ipv4_address"]
    subnet = doc["networks"]["default"]["ipam"]["config"][0]["subnet"]
    assert ipaddress.ip_address(lb_ip) in ipaddress.ip_network(subnet)
    for r in replicas:
        assert r.env["FORWARDED_ALLOW_IPS"] == lb_ip, r.name
        assert not r.spec.get("networks"), f"{r.name} must share the balancer's default network"
    # nothing else is published: replicas, PostgreSQL and Redis are reached only inside the compose network
    for s in services.values():
        if s is not lb:
            assert not published(s.spec), f"{s.name} publishes {s.spec['ports']}"


def test_single_service_store_is_the_volume_and_it_listens_on_loopback(dotenv, monkeypatch):
    doc, services = load_compose(SINGLE, dotenv)
    (svc,) = _marloc_services(services)
    st = _settings(svc, monkeypatch)
    assert st.store_url is None
    mounts = {m.split(":")[1]: m.split(":")[0] for m in svc.spec["volumes"]}
    assert str(st.cache_dir) in mounts and mounts[str(st.cache_dir)] in doc["volumes"]  # a named volume
    assert st.auth_enabled and check_bind_allowed(st) is None
    assert published(svc.spec) == [("127.0.0.1", 8080)]  # plain HTTP: this host only


def test_a_store_flag_in_the_image_would_beat_the_environment(dotenv, monkeypatch, tmp_path):
    """Why the image's CMD names no store: the precedence is flag > MARLOC_STORE_URL > MARLOC_CACHE_DIR."""
    _, services = load_compose(SCALE, dotenv)
    svc = _marloc_services(services)[0]
    with_flag = Service(svc.name, svc.spec, svc.image, svc.dockerfile, svc.env,
                        [*svc.argv, "--cache", str(tmp_path / "local")])
    st = _settings(with_flag, monkeypatch)
    assert st.store_url is None and st.cache_dir == tmp_path / "local"


def test_redis_service_command_runs_and_requires_the_replicas_password(dotenv, tmp_path):
    """The redis service's effective command, run for real (redis-server from the host) in a private network
    namespace (it listens on its default port): it serves the password the replicas' URL carries, refuses
    clients without it, and its argv does not show it."""
    import shutil
    import subprocess
    import sys

    for tool in ("redis-server", "redis-cli", "unshare", "ip"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed")
    _, services = load_compose(SCALE, dotenv)
    redis = services["redis"]
    url = _marloc_services(services)[0].env["MARLOC_REDIS_URL"].replace("@redis:", "@127.0.0.1:")
    script = "\n".join([
        "ip link set lo up",
        'sh -c "$REDIS_CMD" > redis.log 2>&1 &',
        "for i in $(seq 50); do redis-cli ping 2>/dev/null | grep -q PONG && break; sleep 0.1; done",
        # the replicas' client (redis-py) with the replicas' URL; redis-cli without the password
        'echo "with: $("$PY" -c "import os, redis; print(redis.Redis.from_url(os.environ[\'URL\']).ping())")"',
        'echo "without: $(env -u REDISCLI_AUTH redis-cli ping 2>&1)"',
        'echo "argv: $(cat /proc/$(pgrep -n redis-server)/cmdline | tr "\\0" " ")"',
        "redis-cli shutdown nosave >/dev/null 2>&1",
    ])
    assert redis.argv[:2] == ["sh", "-c"]
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("REDIS")}, **redis.env,
           "REDIS_CMD": redis.argv[2], "URL": url, "PY": sys.executable}
    r = subprocess.run(["unshare", "-n", "sh", "-c", script], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=60)
    if r.returncode != 0 and "unshare" in r.stderr:
        pytest.skip(f"no private network namespace here: {r.stderr.strip()[:200]}")
    out = r.stdout
    assert "with: True" in out, (out, r.stderr, (tmp_path / "redis.log").read_text()[-500:])
    assert "without: NOAUTH" in out, out
    argv = out.split("argv:", 1)[1]
    assert "redis-server" in argv and dotenv["REDIS_PASSWORD"] not in argv, argv
