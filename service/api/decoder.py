"""Image decoding in processes that can be stopped: the API process's decoders.

``cv2.imdecode`` cannot be interrupted from another thread, and some files cost far more to decode than their
size or header says (a progressive JPEG whose scans are repeated, ...). So the API process never decodes query
images itself: each of :data:`DECODE_PROCESSES` child processes (one per decode thread and a spare, forked at
start-up from a ``forkserver`` that has the image module loaded) decodes one image at a time; the parent sends
the encoded bytes down a pipe and reads the 8-bit pixels back into an array. An image not decoded within its
time limit (``Settings.decode_timeout_s``, counted once its child is ready) has its child killed and a fresh
one forked: the image is refused (413) and the decoding slot is free again after at most that long, whatever
the file; other images meanwhile use the spare. A crash of libjpeg / libpng (a memory-safety bug) kills only
the child: that image is refused (422), the API process lives on.

Memory: a child holds one image's encoded bytes and its decoded pixels while it decodes; the parent holds the
pixels it receives (at most ``DECODING_BATCHES x max_batch_pixels x 3`` bytes). Cost: the
pixels cross a socket pair (about 20-30 ms per 6 MB frame here; bench/README.md, "Hardening round 2").
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import socket
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from reference_cache.errors import ImageRejectedError
from reference_cache.images import ImageLimits

log = logging.getLogger("marloc.api")

DECODE_PROCESSES = 3
"""Decoder child processes of the API process (one image each at a time): one per decode thread
(:data:`service.api.decode.DECODE_THREADS`, 2) and a spare, so that while children stopped for running past
their time are being replaced, the next images find a ready one."""
START_TIMEOUT_S = 120.0
"""How long a decoder process may take to start (import OpenCV) before it is replaced."""
READ_TIMEOUT_S = 30.0
"""How long reading a decoded image's pixels (already decoded, being written by the child) may stall."""
PIPE_BUFFER_BYTES = 8 * 1024 * 1024
"""Socket buffer asked for each end of a decoder's pipe (the kernel may grant less)."""


def _child_main(conn: Connection) -> None:
    """The decoder child: (limits, then the encoded bytes) in, ("ok", shape, dtype) + pixels or ("rejected",
    message, code) out, until the pipe closes."""
    from reference_cache.images import decode_image  # lazy: OpenCV is loaded in the decoder child only

    raw = socket.socket(fileno=os.dup(conn.fileno()))  # the pixels go as raw bytes after their framed header
    conn.send(("ready",))
    while True:
        try:
            limits = conn.recv()
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            img = np.ascontiguousarray(decode_image(data, limits))
        except ImageRejectedError as exc:
            conn.send(("rejected", exc.message, exc.code))
            continue
        except Exception as exc:  # an unexpected decoder error is the image's problem, never the service's
            conn.send(("rejected", f"the image could not be decoded ({type(exc).__name__})", "corrupt_image"))
            continue
        del data
        conn.send(("ok", img.shape, img.dtype.str))
        raw.sendall(memoryview(img.reshape(-1)))


@dataclass
class _Child:
    process: Any
    conn: Connection
    ready: bool = False
    raw: socket.socket | None = None

    def recv_into(self, out: np.ndarray) -> None:
        """Read ``out.nbytes`` raw bytes straight into ``out`` (no intermediate copy of the pixels)."""
        if self.raw is None:
            self.raw = socket.socket(fileno=os.dup(self.conn.fileno()))
            self.raw.settimeout(READ_TIMEOUT_S)
        view = memoryview(out.reshape(-1)).cast("B")
        got = 0
        while got < len(view):
            n = self.raw.recv_into(view[got:])
            if n == 0:
                raise EOFError("the decoder closed its pipe")
            got += n

    def wait_ready(self) -> None:
        """Wait for the child to have loaded (its time limit counts from then on)."""
        if self.ready:
            return
        if not self.conn.poll(START_TIMEOUT_S):
            raise OSError(f"a decoder process did not start within {START_TIMEOUT_S} s")
        self.conn.recv()
        self.ready = True

    def stop(self, wait: bool = True) -> None:
        """Kill the child (and close its pipe); ``wait``: also reap it (up to 5 s)."""
        for c in (self.conn, self.raw):
            try:
                if c is not None:
                    c.close()
            except OSError:
                pass
        if self.process.is_alive():
            self.process.kill()
        if wait:
            self.process.join(5.0)


class DecoderProcesses:
    """At most ``size`` decoder children, each used by one caller at a time (:meth:`decode`)."""

    def __init__(self, size: int = DECODE_PROCESSES) -> None:
        self.size = size
        # forkserver with the image module preloaded: a child (a first one, or one replacing a child that was
        # stopped) forks from a process that has already imported OpenCV, so it is ready in milliseconds
        self._ctx = mp.get_context("forkserver")
        self._ctx.set_forkserver_preload(["reference_cache.images"])
        self._idle: queue.Queue[_Child] = queue.Queue()
        self._lock = threading.Lock()
        self._count = 0
        self.killed = 0  # children stopped for running past their time (or dying)

    def _spawn(self) -> _Child:
        parent, child = self._ctx.Pipe(duplex=True)  # a Unix socket pair: larger buffers, fewer round trips
        for conn in (parent, child):
            sock = socket.socket(fileno=conn.fileno())
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PIPE_BUFFER_BYTES)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, PIPE_BUFFER_BYTES)
            except OSError:
                pass
            finally:
                sock.detach()
        proc = self._ctx.Process(target=_child_main, args=(child,), name="marloc-decoder", daemon=True)
        proc.start()
        child.close()
        return _Child(proc, parent)

    def _take(self) -> _Child:
        with self._lock:
            if self._idle.empty() and self._count < self.size:
                self._count += 1
                try:
                    return self._spawn()
                except BaseException:
                    self._count -= 1
                    raise
        return self._idle.get()

    def _replace(self, child: _Child) -> None:
        """Stop ``child`` now and put a fresh one in its place once it is ready, in a background thread: the
        caller (and its decoding slot) goes on at once, the next images use the spare meanwhile."""
        child.stop(wait=False)
        self.killed += 1
        threading.Thread(target=self._refill, args=(child,), name="marloc-decoder-refill", daemon=True).start()

    def _refill(self, dead: _Child) -> None:
        dead.stop()  # reap it
        fresh: _Child | None = None
        try:
            fresh = self._spawn()
            fresh.wait_ready()
            self._idle.put(fresh)
        except Exception:  # could not start one: the next caller tries again
            if fresh is not None:
                fresh.stop()
            with self._lock:
                self._count -= 1
            log.exception("could not start a decoder process")

    def warm(self) -> None:
        """Start every child now, in a background thread (the first images then need not wait for the
        forkserver and the children to load)."""

        def run() -> None:
            try:
                children = [self._take() for _ in range(self.size)]
                for c in children:
                    try:
                        c.wait_ready()
                    finally:
                        self._idle.put(c)
            except Exception:
                log.exception("could not start the decoder processes (they start with the first image)")

        if self._count == 0:
            threading.Thread(target=run, name="marloc-decoder-warm", daemon=True).start()

    def pids(self) -> list[int]:
        """The idle children's process ids (tests read their memory)."""
        return [c.process.pid for c in list(self._idle.queue) if c.process.pid is not None]

    def decode(self, data: bytes, limits: ImageLimits, timeout_s: float) -> np.ndarray:
        """Decode ``data`` in a child (see :func:`reference_cache.images.decode_image` for what comes back).

        Raises:
            ImageRejectedError: the image's own rejection; ``image_too_large`` when it was not decoded within
                ``timeout_s`` seconds (the child is killed); ``corrupt_image`` when the child died on it.
        """
        child = self._take()
        healthy = False
        try:
            child.wait_ready()
            t0 = time.monotonic()
            child.conn.send(limits)
            child.conn.send_bytes(data)
            if not child.conn.poll(max(0.0, timeout_s - (time.monotonic() - t0))):
                log.warning("image decoding ran past its time limit: decoder stopped", extra={"limit_s": timeout_s})
                raise ImageRejectedError(
                    f"the image was not decoded within {timeout_s:g} s (decode_timeout_s): it costs more to "
                    "decode than its size allows",
                    "image_too_large",
                )
            msg = child.conn.recv()
            if msg[0] == "rejected":
                healthy = True
                raise ImageRejectedError(msg[1], msg[2])
            _, shape, dtype = msg
            out = np.empty(shape, np.dtype(dtype))
            child.recv_into(out)
            healthy = True
            return out
        except (EOFError, OSError, BrokenPipeError):
            log.error("an image decoder process died while decoding")
            raise ImageRejectedError("the image could not be decoded (the decoder died on it)", "corrupt_image") \
                from None
        finally:
            if healthy:
                self._idle.put(child)
            else:
                self._replace(child)


DECODERS = DecoderProcesses()
"""The API process's decoders (all requests, /v1 and OSCP, share them)."""
