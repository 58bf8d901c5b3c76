"""How the API is served: the uvicorn configuration ``marloc serve`` (and the tests' live servers) use.

What uvicorn does not bound by itself, bounded here:

- **request headers must arrive within ``Settings.header_timeout_s``** (default 10 s) from the first byte of a
  request (a new connection's, or the next request's on a kept-alive connection); a connection that has not
  completed its request line and headers by then is closed (:class:`HeaderTimeoutH11Protocol`). uvicorn has no
  such timeout: a client that drips one header line every few seconds held its connection (a file descriptor
  and a connection slot) for as long as it dripped;
- **connections at once: ``Settings.max_connections``** (uvicorn's ``limit_concurrency``, default 512): a
  request arriving while that many connections are open is answered 503 at once;
- header size stays h11's bound (``h11_max_incomplete_event_size``, 16 KiB: longer heads are a 400), idle
  kept-alive connections close after uvicorn's ``timeout_keep_alive`` (5 s).

The protocol is always h11 (the pure-Python parser uvicorn ships with), whatever else is installed, so that
the header timeout is the one tested.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from .settings import Settings

log = logging.getLogger("marloc.api")


class HeaderTimeoutH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request's head (request line and headers).

    The deadline (``config.header_timeout_s`` seconds) starts when a connection opens and again when the first
    byte of a later request arrives on it; it is cancelled once h11 has parsed the whole head (the request is
    then the app's, with the body limits of :mod:`service.api.limits`). At the deadline the connection is closed
    without an answer (the client has not said what it asks for).
    """

    def __init__(self, config: Any, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        self.header_timeout_s = float(getattr(config, "header_timeout_s", 10.0))
        self._head_timer: asyncio.TimerHandle | None = None

    def _arm_head_timer(self) -> None:
        if self._head_timer is None and self.header_timeout_s > 0:
            self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timed_out)

    def _disarm_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:
            self._arm_head_timer()  # a head begins (or goes on): it has until the timer
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._disarm_head_timer()  # the whole head has arrived

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_timer()
        super().connection_lost(exc)

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            log.info("request headers not complete in time: connection closed",
                     extra={"limit_s": self.header_timeout_s})
            self.transport.close()


def uvicorn_config(
    app: Any, settings: Settings, log_level: str = "info", port: int | None = None
) -> uvicorn.Config:
    """The uvicorn configuration of ``app`` as ``settings`` say (address, connection limit, header timeout);
    ``port`` overrides ``settings.port``."""
    cfg = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port if port is None else port,
        log_level=log_level,
        access_log=False,
        http=HeaderTimeoutH11Protocol,
        limit_concurrency=settings.max_connections,
    )
    cfg.header_timeout_s = settings.header_timeout_s  # type: ignore[attr-defined]  # read by the protocol
    return cfg
