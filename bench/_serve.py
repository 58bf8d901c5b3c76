"""Helpers shared by the API benchmarks (``bench/load_test.py``, ``bench/latency.py``).

Start ``marloc serve`` on loopback (keyless development mode, a fresh cache folder, chosen pipeline config and
worker count), wait until it is ready, stop it; find its worker processes and read their memory from ``/proc``
(Linux only; the readers return ``None`` / 0 elsewhere).

    with serve(tmp / "cache", tmp / "serve.log", workers=2, config="default") as srv:
        client = MarlocClient(srv.url)
        ...
        peaks = {pid: proc_status_kb(pid, "VmHWM") for pid in worker_pids(srv.process.pid)}
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import requests

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port that is free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def server_env() -> dict[str, str]:
    """This process's environment without any ``MARLOC_*`` variable (no keys: keyless loopback mode)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}


def serve_command(
    port: int,
    cache_dir: Path,
    *,
    workers: int,
    config: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    queue_size: int | None = None,
    deadline_s: float | None = None,
) -> list[str]:
    """The ``marloc serve`` command line (run as ``python -m service.cli`` with this interpreter)."""
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--cache",
        str(cache_dir),
        "--workers",
        str(workers),
    ]
    if config is not None:
        cmd += ["--config", str(config)]
    if overrides:
        cmd += ["--set", json.dumps(dict(overrides))]
    if queue_size is not None:
        cmd += ["--queue-size", str(queue_size)]
    if deadline_s is not None:
        cmd += ["--deadline", str(deadline_s)]
    return cmd


def start_server(
    cache_dir: Path,
    log_path: Path,
    *,
    workers: int,
    port: int | None = None,
    config: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    queue_size: int | None = None,
    deadline_s: float | None = None,
    extra_env: Mapping[str, str] | None = None,
) -> tuple[subprocess.Popen, str]:
    """Start ``marloc serve`` (stdout and stderr to ``log_path``); returns the process and its base URL.

    ``extra_env`` (e.g. ``MARLOC_CLIENT_API_KEYS``) is added to the environment, which otherwise has no
    ``MARLOC_*`` variable (keyless). Does not wait for readiness (see :func:`wait_ready`).
    """
    port = port or free_port()
    cmd = serve_command(
        port,
        cache_dir,
        workers=workers,
        config=config,
        overrides=overrides,
        queue_size=queue_size,
        deadline_s=deadline_s,
    )
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("w") as log:
        env = {**server_env(), **(extra_env or {})}
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    return proc, f"http://127.0.0.1:{port}"


def wait_ready(proc: subprocess.Popen, url: str, log_path: Path, timeout_s: float = 300.0) -> None:
    """Wait until ``GET /readyz`` answers 200 (every worker loaded, cache open).

    Raises:
        RuntimeError: the server exited (with the end of its log) or was not ready in time.
    """
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"marloc serve exited ({proc.returncode}): {log_path.read_text()[-3000:]}")
        try:
            if requests.get(url + "/readyz", timeout=5).status_code == 200:
                return
        except requests.RequestException:
            pass
        time.sleep(0.3)
    raise RuntimeError(f"marloc serve on {url} not ready after {timeout_s:.0f} s: {log_path.read_text()[-3000:]}")


def stop_server(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """SIGTERM, then SIGKILL if it has not exited after ``timeout_s``."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


@dataclass
class ServedAPI:
    """A running ``marloc serve``: its process, base URL and log file."""

    process: subprocess.Popen
    url: str
    log_path: Path


@contextlib.contextmanager
def serve(
    cache_dir: Path,
    log_path: Path,
    *,
    workers: int,
    config: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    queue_size: int | None = None,
    deadline_s: float | None = None,
    ready_timeout_s: float = 300.0,
) -> Iterator[ServedAPI]:
    """``marloc serve`` on a free loopback port for the ``with`` block; stopped on exit (also on errors)."""
    proc, url = start_server(
        cache_dir,
        log_path,
        workers=workers,
        config=config,
        overrides=overrides,
        queue_size=queue_size,
        deadline_s=deadline_s,
    )
    try:
        wait_ready(proc, url, log_path, ready_timeout_s)
        yield ServedAPI(proc, url, log_path)
    finally:
        stop_server(proc)


# ---------------------------------------------------------------------------------------------- /proc readers


def _children_map() -> dict[int, list[int]]:
    """{ppid: [pid, ...]} of every process, from /proc/<pid>/stat."""
    children: dict[int, list[int]] = {}
    proc = Path("/proc")
    if not proc.is_dir():
        return children
    for d in proc.iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    return children


def descendants(pid: int) -> list[int]:
    """Every descendant process of ``pid`` (not ``pid`` itself)."""
    children = _children_map()
    out: list[int] = []
    todo = list(children.get(pid, []))
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, []))
    return sorted(out)


def cmdline(pid: int) -> str:
    """The command line of ``pid`` (arguments joined by spaces; "" when unreadable)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def worker_pids(server_pid: int) -> list[int]:
    """The pool's worker processes of a ``marloc serve``: its children started by multiprocessing's ``spawn``
    (``spawn_main`` in their command line), i.e. not the resource tracker."""
    return [p for p in _children_map().get(server_pid, []) if "spawn_main" in cmdline(p)]


def proc_status_kb(pid: int, field: str) -> int | None:
    """A ``/proc/<pid>/status`` memory field in kB (``VmRSS``: resident now, ``VmHWM``: peak resident), or None
    when the process is gone or the field is absent."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return None


def rss_tree_mb(pid: int) -> float:
    """Resident memory (MB) of ``pid`` and all its descendants, from /proc."""
    total = 0
    for p in [pid, *descendants(pid)]:
        total += proc_status_kb(p, "VmRSS") or 0
    return total / 1024.0
