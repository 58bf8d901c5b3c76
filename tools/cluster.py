"""A scale-out deployment on one machine, for the tests and benchmarks (a tool, not part of the service): N real
``marloc serve --redis`` replicas on loopback behind HAProxy started with ``docker/haproxy.cfg`` (the file the
compose deployment uses), optionally on a private ``redis-server`` that a test may kill and restart.

    with RedisServer(tmp) as rs, Cluster(tmp, redis_url=rs.url, cache_dir=tmp / "cache", replicas=2) as c:
        client = MarlocClient(c.url, c.api_key)   # through the balancer, with the replicas' admin key
        c.kill(0)                             # kill -9 replica 0 (and its worker processes)
        c.restart(0)

The replicas require an API key (``api_key``, an admin key made per cluster): behind a balancer, which adds
forwarding headers, a key-less development server refuses requests. Every process is started in its own session
and stopped by its process group id; logs go to files in the work folder. Only 127.0.0.1 is used.
"""

from __future__ import annotations

import os
import random
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import requests

REPO = Path(__file__).resolve().parents[1]
HAPROXY_CFG = REPO / "docker" / "haproxy.cfg"
SERVED_BY = "X-Marloc-Served-By"  # set by docker/haproxy.cfg: the replica that answered


_GIVEN: set[int] = set()


def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = (int(v) for v in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now, for a server another process will bind.

    Not ``bind(0)``: the kernel hands that out of its ephemeral range, the very ports outgoing connections take,
    so one could grab the port between this call and the server's bind. The port is drawn at random below that
    range (ports 10000 up) and checked bindable; this process never hands the same port out twice."""
    lo, hi = _ephemeral_range()
    below, above = (10000, lo) if lo - 10000 >= 2000 else (hi + 1, 65535)
    rng = random.SystemRandom()
    for _ in range(500):
        port = rng.randrange(below, above)
        if port in _GIVEN:
            continue
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _GIVEN.add(port)
        return port
    raise RuntimeError(f"no free TCP port in [{below}, {above}) after 500 tries")


def _kill_group(proc: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(15)


class RedisServer:
    """A private ``redis-server`` on a free loopback port (no persistence), which can be killed and restarted
    on the same port."""

    def __init__(self, workdir: Path, binary: str = "redis-server") -> None:
        self.workdir = Path(workdir)
        self.binary = binary
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> RedisServer:
        self.workdir.mkdir(parents=True, exist_ok=True)
        log = open(self.workdir / f"redis-{self.port}.log", "a")
        self.proc = subprocess.Popen(
            [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
            cwd=self.workdir,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        import redis

        end = time.monotonic() + 20
        while time.monotonic() < end:
            try:
                redis.Redis(port=self.port, socket_connect_timeout=0.5).ping()
                return self
            except redis.ConnectionError:
                time.sleep(0.05)
        raise RuntimeError(f"redis-server on {self.port} did not start")

    def kill(self) -> None:
        if self.proc is not None:
            _kill_group(self.proc)

    def __enter__(self) -> RedisServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.kill()


@dataclass
class Replica:
    index: int
    port: int
    log_path: Path
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def name(self) -> str:
        return f"replica{self.index + 1}"  # the server name in docker/haproxy.cfg


@dataclass
class Cluster:
    """N replicas (``workers`` worker processes each) sharing a reference store (``store_url``, e.g. PostgreSQL,
    else the SQLite folder ``cache_dir`` on this machine) and a Redis server, behind HAProxy."""

    workdir: Path
    redis_url: str
    cache_dir: Path  # the SQLite store folder, unless store_url is given
    replicas: int = 2
    workers: int = 1
    redis_prefix: str = field(default_factory=lambda: f"marloc_test_{secrets.token_hex(6)}:")
    api_key: str = field(default_factory=lambda: secrets.token_hex(16))  # every replica's admin key
    env: dict[str, str] = field(default_factory=dict)
    serve_args: list[str] = field(default_factory=list)
    lb_timeout_s: int = 130
    store_url: str | None = None  # e.g. postgresql://... : every replica's --store
    nodes: list[Replica] = field(default_factory=list)
    haproxy: subprocess.Popen | None = None
    lb_port: int = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.lb_port}"

    @property
    def auth(self) -> dict[str, str]:
        """Request headers carrying :attr:`api_key`."""
        return {"Authorization": f"Bearer {self.api_key}"}

    # -- replicas ----------------------------------------------------------------------------------------------
    def _replica_env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
        env.update(MARLOC_REDIS_URL=self.redis_url, MARLOC_REDIS_PREFIX=self.redis_prefix,
                   MARLOC_ADMIN_API_KEYS=f"cluster:{self.api_key}", **self.env)
        return env

    def _spawn(self, node: Replica) -> None:
        cmd = [sys.executable, "-m", "service.cli", "serve", "--host", "127.0.0.1", "--port", str(node.port)]
        store = ["--store", self.store_url] if self.store_url else ["--cache", str(self.cache_dir)]
        cmd += [*store, "--workers", str(self.workers), *self.serve_args]
        log = open(node.log_path, "a")
        node.proc = subprocess.Popen(
            cmd, cwd=REPO, env=self._replica_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )

    def wait_ready(self, node: Replica, timeout_s: float = 300.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            assert node.proc is not None
            if node.proc.poll() is not None:
                raise RuntimeError(f"{node.name} exited: {node.log_path.read_text()[-3000:]}")
            try:
                if requests.get(node.url + "/readyz", timeout=5).status_code == 200:
                    return
            except requests.RequestException:
                pass
            time.sleep(0.3)
        raise RuntimeError(f"{node.name} not ready after {timeout_s} s")

    def kill(self, i: int) -> None:
        """``kill -9`` replica ``i`` and its worker processes (its process group)."""
        node = self.nodes[i]
        if node.proc is not None:
            _kill_group(node.proc)

    def restart(self, i: int) -> None:
        """Start replica ``i`` again on its port; returns once the balancer routes to it."""
        node = self.nodes[i]
        self._spawn(node)
        self.wait_ready(node)
        self.wait_balanced()

    # -- balancer ----------------------------------------------------------------------------------------------
    def _start_haproxy(self) -> None:
        import shutil

        exe = shutil.which("haproxy") or "/usr/sbin/haproxy"
        self.lb_port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
        env.update(MARLOC_LB_BIND=f"127.0.0.1:{self.lb_port}", MARLOC_LB_TIMEOUT_S=str(self.lb_timeout_s))
        for node in self.nodes:
            env[f"MARLOC_REPLICA_{node.index + 1}"] = f"127.0.0.1:{node.port}"
        log = open(self.workdir / "haproxy.log", "a")
        self.haproxy = subprocess.Popen(
            [exe, "-db", "-f", str(HAPROXY_CFG)], env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )

    def wait_balanced(self, timeout_s: float = 30.0) -> None:
        """Wait until round-robin requests through the balancer reach every live replica."""
        live = {n.name for n in self.nodes if n.proc is not None and n.proc.poll() is None}
        end = time.monotonic() + timeout_s
        seen: set[str] = set()
        while time.monotonic() < end:
            try:
                r = requests.get(self.url + "/readyz", timeout=5)
                if r.status_code == 200:
                    seen.add(r.headers.get(SERVED_BY, ""))
            except requests.RequestException:
                pass
            if live <= seen:
                return
            time.sleep(0.1)
        raise RuntimeError(f"the balancer reached {sorted(seen)} of {sorted(live)}")

    def start(self) -> Cluster:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.nodes = [Replica(i, free_port(), self.workdir / f"replica{i + 1}.log") for i in range(self.replicas)]
        for node in self.nodes:
            self._spawn(node)
        for node in self.nodes:
            self.wait_ready(node)
        self._start_haproxy()
        self.wait_balanced()
        return self

    def stop(self) -> None:
        for node in self.nodes:
            if node.proc is not None and node.proc.poll() is None:
                _kill_group(node.proc, signal.SIGTERM)
        if self.haproxy is not None:
            _kill_group(self.haproxy, signal.SIGTERM)

    def busy_replica(self) -> int | None:
        """The index of a replica whose workers are running a batch now (its ``/metrics``), else None."""
        for node in self.nodes:
            if node.proc is None or node.proc.poll() is not None:
                continue
            try:
                text = requests.get(node.url + "/metrics", headers=self.auth, timeout=2).text
            except requests.RequestException:
                continue
            for line in text.splitlines():
                if line.startswith("marloc_workers_busy ") and float(line.split()[1]) > 0:
                    return node.index
        return None

    def __enter__(self) -> Cluster:
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, *exc: Any) -> None:
        self.stop()
