"""Helpers of the API tests: a real uvicorn server on 127.0.0.1 (own thread, free port) around
:func:`service.api.app.create_app`, a synthetic scene rendered once, and request builders."""

from __future__ import annotations

import base64
import contextlib
import os
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import requests
import uvicorn

from service.api.app import create_app
from service.api.server import uvicorn_config
from service.api.settings import Settings
from tools.cluster import free_port  # one implementation for every test server (ports outside the ephemeral range)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ANCHOR = (47.37, 8.54, 400.0)




class LiveServer:
    """uvicorn serving the app in a thread; ``url`` is its base URL; ``app`` gives access to the pool."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.app = create_app(settings)
        # bound here, handed to uvicorn: no window in which another process can take the port
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        # the same uvicorn configuration as `marloc serve` (header timeout, connection limit)
        cfg = uvicorn_config(self.app, settings, log_level="warning", port=self.port)
        cfg.host = "127.0.0.1"
        self.server = uvicorn.Server(cfg)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True)

    def start(self, ready_timeout_s: float = 180.0) -> LiveServer:
        self.thread.start()
        end = time.monotonic() + ready_timeout_s
        while time.monotonic() < end:
            try:
                if requests.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return self
            except (requests.ConnectionError, requests.Timeout):  # a loaded machine may answer late
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server on {self.url} not ready after {ready_timeout_s} s")

    @property
    def service(self) -> Any:
        return self.app.state.service

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)
        self.sock.close()


@contextlib.contextmanager
def live_server(**settings: Any) -> Iterator[LiveServer]:
    srv = LiveServer(Settings(**settings)).start()
    try:
        yield srv
    finally:
        srv.stop()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def auth(key: str | None) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"} if key else {}


def reference_uploads(
    scene_dir: Path, anchor: tuple[float, float, float] = ANCHOR, prefix: str = "synthetic",
    creator: str = "marloc synthetic",
) -> list[dict]:
    """Upload bodies (JSON, base64) of a marloc-queries/1 scene's references, geo-registered at ``anchor`` (the
    scene's x/y/z declared east/north/up there)."""
    import numpy as np

    from service import geodesy
    from service.geometry import Rigid3
    from service.localization.io.scene import load_scene

    scene = load_scene(scene_dir)
    out = []
    for name, cam_from_world in scene.references.items():
        ecef_from_cam = geodesy.ecef_from_cam_of_enu_pose(cam_from_world.inverse(), anchor)
        g, R = geodesy.geodetic_pose_from_ecef(ecef_from_cam)
        out.append(
            {
                "source_id": f"{prefix}/{name}",
                "position": {"lat": g[0], "lon": g[1], "h": g[2], "height_datum": "ellipsoid"},
                "orientation": {"q_enu_from_cam": Rigid3(R, np.zeros(3)).q_wxyz.tolist()},
                "camera": scene.cameras[name].to_dict(),
                "attribution": {"creator": creator, "license": "CC0-1.0"},
                "image_base64": b64((Path(scene_dir) / name).read_bytes()),
            }
        )
    return out


def installed(name: str) -> str:
    """Path of a console script of this environment (``marloc``, ``marloc-client``); skip (laptop) / fail (CI)."""
    from _infra import console_script

    return console_script(name)


@contextlib.contextmanager
def marloc_serve(tmp: Path, env: dict[str, str] | None = None, ready_timeout_s: float = 180.0) -> Iterator[str]:
    """A real ``marloc serve`` subprocess on 127.0.0.1 (free port, one worker, cache in ``tmp/cache``, log in
    ``tmp/serve.log``, the environment without MARLOC_* variables plus ``env``); yields its base URL."""
    exe = installed("marloc")
    port = free_port()
    full_env = {k: v for k, v in os.environ.items() if not k.startswith("MARLOC_")}
    full_env.update(env or {})
    log = tmp / "serve.log"
    proc = subprocess.Popen(
        [exe, "serve", "--host", "127.0.0.1", "--port", str(port), "--cache", str(tmp / "cache"),
         "--workers", "1"],
        stdout=log.open("w"), stderr=subprocess.STDOUT, env=full_env, cwd=tmp,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        end = time.monotonic() + ready_timeout_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"marloc serve exited: {log.read_text()[-2000:]}")
            try:
                if requests.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except requests.ConnectionError:
                pass
            if time.monotonic() > end:
                raise RuntimeError(f"marloc serve not ready after {ready_timeout_s} s")
            time.sleep(0.3)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
