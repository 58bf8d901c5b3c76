"""A pool of worker processes with a bounded queue, deadlines and crash replacement.

Each worker process builds its handler once (``factory(**kwargs)``: loads the models, opens the cache) and
then
serves tasks one at a time over its own pipe. The parent keeps one driver thread per worker slot; the drivers
pull
from one bounded queue, so a full queue means every worker is busy and ``queue_size`` batches already wait:
:meth:`WorkerPool.submit` then raises :class:`PoolSaturated` (the API answers 503 + Retry-After).

A worker that dies mid-task (crash, OOM kill, ``kill -9``) fails that task with :class:`WorkerCrashed` and is
replaced; a task that runs past its deadline has its worker killed and replaced and fails with
:class:`DeadlineExceeded`. Processes are started with ``spawn`` (no fork of a threaded server).
"""

from __future__ import annotations

import concurrent.futures
import importlib
import itertools
import logging
import multiprocessing as mp
import os
import queue
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import Any

log = logging.getLogger("marloc.api.pool")


class PoolError(Exception):
    """Base of the pool's failures (each maps to a problem type)."""


class PoolSaturated(PoolError):
    """Every worker is busy and the queue is full."""


class DeadlineExceeded(PoolError):
    """The task did not finish within its deadline."""


class WorkerCrashed(PoolError):
    """The worker running the task died."""


class TaskFailed(PoolError):
    """The handler raised; ``exc_type`` and ``message`` describe it (``remote_traceback`` for logs only)."""

    def __init__(self, exc_type: str, message: str, remote_traceback: str = "", payload: Any = None) -> None:
        super().__init__(f"{exc_type}: {message}")
        self.exc_type = exc_type
        self.message = message
        self.remote_traceback = remote_traceback
        self.payload = payload


@dataclass(frozen=True)
class WorkerSpec:
    """What each worker runs: ``module:callable`` building the handler, with keyword arguments (picklable)."""

    factory: str
    kwargs: dict[str, Any] = field(default_factory=dict)


def _worker_main(spec: WorkerSpec, conn: Connection) -> None:
    """Entry point of a worker process: build the handler once, then serve tasks until the pipe closes."""
    try:
        module_name, _, attr = spec.factory.partition(":")
        handler = getattr(importlib.import_module(module_name), attr)(**spec.kwargs)
        info = getattr(handler, "info", lambda: {})()
        conn.send(("ready", os.getpid(), info))
    except BaseException as exc:  # report and exit: the parent retries with back-off
        conn.send(("init_error", os.getpid(), f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        task_id, payload = msg
        try:
            result = handler(payload)
            conn.send((task_id, "ok", result))
        except Exception as exc:  # the handler's failure travels back; the worker stays up
            conn.send(
                (
                    task_id,
                    "error",
                    (type(exc).__name__, str(exc), traceback.format_exc(), getattr(exc, "payload", None)),
                )
            )


@dataclass
class _Slot:
    index: int
    process: mp.process.BaseProcess | None = None
    conn: Connection | None = None
    ready: bool = False
    busy_since: float | None = None
    info: dict[str, Any] = field(default_factory=dict)
    last_error: str | None = None


class WorkerPool:
    """``n_workers`` processes behind one bounded queue.

    Args:
        spec: the handler each worker builds once.
        n_workers: worker processes.
        queue_size: tasks allowed to wait (beyond the ones running), at least 1.
        start_timeout_s: how long a worker may take to load.
    """

    def __init__(self, spec: WorkerSpec, n_workers: int, queue_size: int, start_timeout_s: float = 300.0) -> None:
        if n_workers < 1:
            raise ValueError("n_workers must be >= 1")
        self.spec = spec
        self.n_workers = n_workers
        self.queue_size = max(1, queue_size)
        self.start_timeout_s = start_timeout_s
        self._ctx = mp.get_context("spawn")
        self._queue: queue.Queue = queue.Queue(maxsize=self.queue_size)
        self._slots = [_Slot(i) for i in range(n_workers)]
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._ids = itertools.count(1)
        self._durations: deque[float] = deque(maxlen=50)
        self.restarts = 0
        self.crashes = 0

    # -- lifecycle -------------------------------------------------------------------------------------------
    def start(self) -> None:
        for slot in self._slots:
            t = threading.Thread(target=self._drive, args=(slot,), name=f"marloc-pool-{slot.index}", daemon=True)
            t.start()
            self._threads.append(t)

    def wait_ready(self, timeout_s: float) -> bool:
        """Block until every worker has loaded (True) or ``timeout_s`` passed (False)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if all(s.ready for s in self._slots):
                return True
            time.sleep(0.05)
        return all(s.ready for s in self._slots)

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the drivers, ask workers to exit, kill the ones that do not."""
        self._closing.set()  # drivers poll it between tasks
        while True:  # fail what still waits
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if not item[0].done():
                item[0].set_exception(PoolSaturated("the service is shutting down"))
        for slot in self._slots:
            self._stop_worker(slot, graceful=True)
        for t in self._threads:
            t.join(timeout_s)

    # -- state -----------------------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        return all(s.ready for s in self._slots)

    @property
    def queue_depth(self) -> int:
        """Tasks waiting for a worker (not counting running ones)."""
        return self._queue.qsize()

    @property
    def busy(self) -> int:
        return sum(1 for s in self._slots if s.busy_since is not None)

    def worker_pids(self, busy_only: bool = False) -> list[int]:
        return [
            s.process.pid
            for s in self._slots
            if s.process is not None and s.process.pid is not None and (not busy_only or s.busy_since is not None)
        ]

    def worker_info(self) -> list[dict[str, Any]]:
        return [{"ready": s.ready, "busy": s.busy_since is not None, "last_error": s.last_error} for s in self._slots]

    def loaded_info(self) -> dict[str, Any]:
        """The ``info()`` of the first worker that has loaded ({} when none has)."""
        return next((s.info for s in self._slots if s.info), {})

    def retry_after_s(self) -> int:
        """Seconds a rejected client should wait: the expected time to drain the queue (at least 1)."""
        mean = (sum(self._durations) / len(self._durations)) if self._durations else 1.0
        return max(1, int(round(mean * (self.queue_depth + self.busy) / self.n_workers)))

    # -- work ------------------------------------------------------------------------------------------------
    def submit(self, payload: Any, deadline: float) -> concurrent.futures.Future:
        """Queue ``payload`` for a worker; ``deadline`` is a ``time.monotonic()`` instant.

        Raises:
            PoolSaturated: every worker busy and the queue full (or the pool closing).
        """
        if self._closing.is_set():
            raise PoolSaturated("the service is shutting down")
        fut: concurrent.futures.Future = concurrent.futures.Future()
        try:
            self._queue.put_nowait((fut, payload, deadline))
        except queue.Full:
            raise PoolSaturated(f"all {self.n_workers} workers busy and {self.queue_size} batches waiting") from None
        return fut

    # -- internals -------------------------------------------------------------------------------------------
    def _spawn(self, slot: _Slot) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=_worker_main, args=(self.spec, child), name=f"marloc-worker-{slot.index}", daemon=True
        )
        proc.start()
        child.close()
        slot.process, slot.conn, slot.ready, slot.busy_since = proc, parent, False, None
        log.info("worker started", extra={"slot": slot.index, "pid": proc.pid})

    def _stop_worker(self, slot: _Slot, graceful: bool) -> None:
        proc, conn = slot.process, slot.conn
        slot.ready = False
        if conn is not None and graceful:
            try:
                conn.send(None)
            except (OSError, BrokenPipeError):
                pass
        if proc is not None:
            proc.join(1.0 if graceful else 0.0)
            if proc.is_alive():
                proc.kill()
                proc.join(2.0)
        if conn is not None:
            conn.close()
        slot.process = slot.conn = None

    def _ensure_ready(self, slot: _Slot) -> bool:
        """(Re)start the slot's worker if needed and wait for it to load; False if closing."""
        backoff = 0.5
        while not self._closing.is_set():
            if slot.process is None or not slot.process.is_alive():
                if slot.process is not None:
                    self._stop_worker(slot, graceful=False)
                    self.restarts += 1
                self._spawn(slot)
            if slot.ready:
                return True
            assert slot.conn is not None and slot.process is not None
            got = wait([slot.conn, slot.process.sentinel], timeout=self.start_timeout_s)
            if slot.conn in got:
                try:
                    msg = slot.conn.recv()
                except (EOFError, OSError):
                    msg = ("init_error", None, "worker exited while loading", "")
                if msg[0] == "ready":
                    slot.ready, slot.info, slot.last_error = True, msg[2], None
                    log.info("worker ready", extra={"slot": slot.index, "pid": msg[1]})
                    return True
                slot.last_error = msg[2]
                log.error("worker failed to load", extra={"slot": slot.index, "error": msg[2]})
            else:
                slot.last_error = "worker did not load in time" if not got else "worker exited while loading"
            self._stop_worker(slot, graceful=False)
            self._closing.wait(backoff)
            backoff = min(backoff * 2, 30.0)
        return False

    def _drive(self, slot: _Slot) -> None:
        while not self._closing.is_set():
            if not self._ensure_ready(slot):  # (re)load before taking work, so a replaced worker is ready early
                return
            try:
                item = self._queue.get(timeout=0.5)
            except queue.Empty:
                continue
            fut, payload, deadline = item
            if not fut.set_running_or_notify_cancel():
                continue
            if not self._ensure_ready(slot):
                fut.set_exception(PoolSaturated("the service is shutting down"))
                return
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                fut.set_exception(DeadlineExceeded("the batch waited in the queue past its deadline"))
                continue
            self._run_one(slot, fut, payload, remaining)

    def _run_one(self, slot: _Slot, fut: concurrent.futures.Future, payload: Any, remaining: float) -> None:
        assert slot.conn is not None and slot.process is not None
        task_id = next(self._ids)
        t0 = time.monotonic()
        slot.busy_since = t0
        try:
            slot.conn.send((task_id, payload))
            got = wait([slot.conn, slot.process.sentinel], timeout=remaining)
            msg = None
            if slot.conn in got:
                try:
                    msg = slot.conn.recv()
                except (EOFError, OSError):
                    msg = None
            if msg is not None:
                _, kind, body = msg
                if kind == "ok":
                    fut.set_result(body)
                else:
                    fut.set_exception(TaskFailed(*body))
                self._durations.append(time.monotonic() - t0)
                return
            if got:  # sentinel (or a closed pipe): the worker died
                self.crashes += 1
                code = slot.process.exitcode
                log.error("worker crashed", extra={"slot": slot.index, "exitcode": code})
                fut.set_exception(WorkerCrashed(f"the worker died (exit code {code}) while processing the batch"))
            else:
                log.warning("deadline exceeded; killing worker", extra={"slot": slot.index})
                fut.set_exception(
                    DeadlineExceeded(
                        f"the batch did not finish within its deadline ({remaining:.1f} s left when it started)"
                    )
                )
            self._stop_worker(slot, graceful=False)
            self.restarts += 1
        except (OSError, BrokenPipeError) as exc:
            self.crashes += 1
            if not fut.done():
                fut.set_exception(WorkerCrashed(f"the worker died while receiving the batch ({exc})"))
            self._stop_worker(slot, graceful=False)
            self.restarts += 1
        finally:
            slot.busy_since = None
