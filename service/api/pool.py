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

No request is ever lost: every submitted task is resolved, with its answer or a :class:`PoolError` (each names
the problem type the API answers with, ``slug``):

- a watchdog thread fails every task whose deadline passes, wherever it is (queued, waiting for a worker that
  restarts or keeps failing to start, running): the wait of a request is bounded by its deadline, whatever the
  pool does; it also restarts a driver thread that died;
- a task that cannot be serialized (pickling error, ``MemoryError``) fails alone (:class:`TaskNotDelivered`)
  and the worker stays; a pipe that breaks while a message is written or read fails the task as
  :class:`WorkerCrashed` and the worker is replaced; an answer that cannot be read fails the task and the
  worker stays; any other exception in a slot's driver fails that task and the slot goes on;
- when every worker keeps failing to start, :meth:`WorkerPool.submit` refuses at once
  (:class:`PoolUnavailable`, 503 ``not-ready``) and :attr:`WorkerPool.ready` is False (``/readyz`` 503).

Faults that only a fault can cause are triggered in tests through :attr:`WorkerPool.faults`: the pool asks its
:class:`FaultHook` at each point a fault can strike; the product's hook (:class:`NoFaults`) never fires, and only
the evaluation package (``evaluation/pool_faults.py``) installs one that does.
"""

from __future__ import annotations

import concurrent.futures
import heapq
import itertools
import logging
import multiprocessing as mp
import os
import pickle
import queue
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.reduction import ForkingPickler
from typing import Any, Protocol

from .pool_process import TEST_EXIT, WorkerSpec, worker_main

__all__ = [
    "FaultHook",
    "NoFaults",
    "DeadlineExceeded",
    "PoolError",
    "PoolSaturated",
    "PoolUnavailable",
    "TaskFailed",
    "TaskNotDelivered",
    "WorkerCrashed",
    "WorkerPool",
    "WorkerSpec",
]


class FaultHook(Protocol):
    """Where the pool asks whether a test fault strikes now (the fault names: ``evaluation/pool_faults.py``)."""

    send_delay_s: float  # how long the ``send_delay`` fault holds a task on its slot (s)

    def take(self, name: str) -> bool:
        """True when fault ``name`` fires now (one of its occasions is used up)."""
        ...

    def enabled(self) -> bool:
        """True when new workers should obey the test exit message."""
        ...


class NoFaults:
    """The product's :class:`FaultHook`: no fault ever fires."""

    send_delay_s = 0.0

    def take(self, name: str) -> bool:
        return False

    def enabled(self) -> bool:
        return False


log = logging.getLogger("marloc.api.pool")


class PoolError(Exception):
    """Base of the pool's failures; ``slug`` is the problem type the API answers with, ``transient`` whether
    a retry may succeed (the API then sets Retry-After)."""

    slug = "internal-error"
    transient = True


class PoolSaturated(PoolError):
    """Every worker is busy and the queue is full."""

    slug = "overloaded"


class DeadlineExceeded(PoolError):
    """The task did not finish within its deadline."""

    slug = "deadline-exceeded"


class WorkerCrashed(PoolError):
    """The worker running the task died (or its pipe broke)."""

    slug = "worker-crashed"


class PoolUnavailable(PoolError):
    """No worker can start (each keeps failing to load): the pool cannot serve now."""

    slug = "not-ready"


class TaskNotDelivered(PoolError):
    """The task could not be handed to a worker, or its answer could not be read (serialization failed); the
    worker was not affected. ``transient`` for a ``MemoryError`` (503), not for a pickling error (500)."""

    def __init__(self, message: str, transient: bool) -> None:
        super().__init__(message)
        self.transient = transient
        self.slug = "overloaded" if transient else "internal-error"


class TaskFailed(PoolError):
    """The handler raised; ``exc_type`` and ``message`` describe it (``remote_traceback`` for logs only)."""

    transient = False

    def __init__(self, exc_type: str, message: str, remote_traceback: str = "", payload: Any = None) -> None:
        super().__init__(f"{exc_type}: {message}")
        self.exc_type = exc_type
        self.message = message
        self.remote_traceback = remote_traceback
        self.payload = payload


@dataclass
class _Slot:
    index: int
    process: mp.process.BaseProcess | None = None
    conn: Connection | None = None
    ready: bool = False
    busy_since: float | None = None
    info: dict[str, Any] = field(default_factory=dict)
    last_error: str | None = None
    failed_starts: int = 0  # consecutive failed starts (0 once a start succeeded)


@dataclass
class _Task:
    fut: concurrent.futures.Future
    payload: Any
    deadline: float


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
        self._queue: queue.Queue[_Task] = queue.Queue(maxsize=self.queue_size)
        self._slots = [_Slot(i) for i in range(n_workers)]
        self._threads: list[threading.Thread | None] = [None] * n_workers
        self._watchdog: threading.Thread | None = None
        self._closing = threading.Event()
        self._wake = threading.Event()
        self._lock = threading.Lock()  # future state changes (drivers vs the watchdog)
        self._deadlines: list[tuple[float, int, concurrent.futures.Future]] = []
        self._ids = itertools.count(1)
        self._durations: deque[float] = deque(maxlen=50)
        self.faults: FaultHook = NoFaults()  # the evaluation package may install a firing hook before start()
        self.restarts = 0
        self.crashes = 0
        self.driver_restarts = 0
        self.watchdog_restarts = 0
        self.watchdog_errors = 0
        self.undelivered = 0

    # -- lifecycle -------------------------------------------------------------------------------------------
    def start(self) -> None:
        for slot in self._slots:
            self._start_driver(slot)
        self._start_watchdog()

    def _start_watchdog(self) -> None:
        self._watchdog = threading.Thread(target=self._watch, name="marloc-pool-watchdog", daemon=True)
        self._watchdog.start()

    def ensure_watchdog(self) -> bool:
        """Restart the watchdog thread if it died (it guards itself against its own errors, so only something
        outside them stops it); True when it had to be restarted. Called on every submit."""
        with self._lock:
            w = self._watchdog
            if w is None or w.is_alive() or self._closing.is_set():
                return False
            log.error("pool watchdog thread died; restarting it")
            self.watchdog_restarts += 1
            self._start_watchdog()
            return True

    def _start_driver(self, slot: _Slot) -> None:
        t = threading.Thread(target=self._drive, args=(slot,), name=f"marloc-pool-{slot.index}", daemon=True)
        self._threads[slot.index] = t
        t.start()

    def wait_ready(self, timeout_s: float) -> bool:
        """Block until every worker has loaded (True) or ``timeout_s`` passed (False)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.ready:
                return True
            time.sleep(0.05)
        return self.ready

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the drivers, ask workers to exit, kill the ones that do not; fail what still waits."""
        self._closing.set()  # drivers poll it between tasks
        self._wake.set()
        while True:
            try:
                task = self._queue.get_nowait()
            except queue.Empty:
                break
            self._resolve(task.fut, exc=PoolSaturated("the service is shutting down"))
        for slot in self._slots:
            self._stop_worker(slot, graceful=True)
        for t in [*self._threads, self._watchdog]:
            if t is not None:
                t.join(timeout_s)
        with self._lock:
            pending = [f for _, _, f in self._deadlines]
        for fut in pending:
            self._resolve(fut, exc=PoolSaturated("the service is shutting down"))

    # -- state -----------------------------------------------------------------------------------------------
    @property
    def ready(self) -> bool:
        """Every worker loaded and every driver thread (and the watchdog) alive (a dead watchdog is restarted
        first: :meth:`ensure_watchdog`)."""
        self.ensure_watchdog()
        threads_ok = all(t is not None and t.is_alive() for t in self._threads)
        watch_ok = self._watchdog is not None and self._watchdog.is_alive()
        return threads_ok and watch_ok and all(s.ready for s in self._slots)

    @property
    def broken(self) -> bool:
        """No worker is loaded and every slot failed to start at least twice in a row: the pool cannot serve."""
        return all(not s.ready and s.failed_starts >= 2 for s in self._slots)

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
        return [
            {
                "ready": s.ready,
                "busy": s.busy_since is not None,
                "failed_starts": s.failed_starts,
                "driver_alive": bool(t is not None and t.is_alive()),
                "last_error": s.last_error,
            }
            for s, t in zip(self._slots, self._threads, strict=True)
        ]

    def loaded_info(self) -> dict[str, Any]:
        """The ``info()`` of the first worker that has loaded ({} when none has)."""
        return next((s.info for s in self._slots if s.info), {})

    def retry_after_s(self) -> int:
        """Seconds a rejected client should wait: the expected time to drain the queue (at least 1)."""
        mean = (sum(self._durations) / len(self._durations)) if self._durations else 1.0
        return max(1, int(round(mean * (self.queue_depth + self.busy) / self.n_workers)))

    # -- work ------------------------------------------------------------------------------------------------
    def submit(self, payload: Any, deadline: float) -> concurrent.futures.Future:
        """Queue ``payload`` for a worker; ``deadline`` is a ``time.monotonic()`` instant. The future is resolved
        by the deadline at the latest (:class:`DeadlineExceeded`), whatever happens to the workers.

        Raises:
            PoolSaturated: every worker busy and the queue full (or the pool closing).
            PoolUnavailable: every worker keeps failing to start.
        """
        if self._closing.is_set():
            raise PoolSaturated("the service is shutting down")
        if self.broken:
            raise PoolUnavailable(f"no worker can start ({self._slots[0].failed_starts} failed starts in a row)")
        self.ensure_watchdog()  # the deadline below is only kept while the watchdog runs
        fut: concurrent.futures.Future = concurrent.futures.Future()
        try:
            self._queue.put_nowait(_Task(fut, payload, deadline))
        except queue.Full:
            raise PoolSaturated(f"all {self.n_workers} workers busy and {self.queue_size} batches waiting") from None
        with self._lock:
            heapq.heappush(self._deadlines, (deadline, next(self._ids), fut))
        self._wake.set()
        return fut

    # -- internals: futures ------------------------------------------------------------------------------------
    def _resolve(self, fut: concurrent.futures.Future, result: Any = None, exc: BaseException | None = None) -> bool:
        """Set the outcome unless the future is already resolved (by the watchdog, say); True when set."""
        with self._lock:
            if fut.done():
                return False
            if exc is not None:
                fut.set_exception(exc)
            else:
                fut.set_result(result)
            return True

    def _claim(self, task: _Task) -> bool:
        """Mark a task taken from the queue as running; False when it was resolved or cancelled meanwhile."""
        with self._lock:
            return not task.fut.done() and task.fut.set_running_or_notify_cancel()

    def _watch(self) -> None:
        """The watchdog: fail tasks past their deadline wherever they are; restart dead driver threads. An error
        in one round is logged and counted (``watchdog_errors``) and the next round runs 0.1 s later: the
        watchdog never dies of its own errors (and :meth:`ensure_watchdog` restarts it if anything else
        stops it)."""
        try:
            while not self._closing.is_set():
                try:
                    self._watch_once()
                except Exception:
                    self.watchdog_errors += 1
                    log.exception("pool watchdog round failed; it goes on")
                    self._closing.wait(0.1)
        finally:
            if not self._closing.is_set():  # only a BaseException gets here: never silently
                log.error("pool watchdog thread stopped; the next submit or readiness check restarts it")

    def _watch_once(self) -> None:
        """One round of the watchdog (see :meth:`_watch`)."""
        if self.faults.take("watch_error"):
            raise RuntimeError("test fault: watch_error")
        if self.faults.take("watch_exit"):
            raise SystemExit("test fault: watch_exit")  # what no ``except Exception`` catches: the thread ends
        now = time.monotonic()
        expired = []
        with self._lock:
            while self._deadlines and (self._deadlines[0][0] <= now or self._deadlines[0][2].done()):
                expired.append(heapq.heappop(self._deadlines)[2])
            wait_s = (self._deadlines[0][0] - now) if self._deadlines else 0.5
        for fut in expired:
            if self._resolve(fut, exc=DeadlineExceeded("the batch did not finish within its deadline")):
                log.warning("deadline exceeded before a worker answered")
        for slot, t in zip(self._slots, self._threads, strict=True):
            if (t is None or not t.is_alive()) and not self._closing.is_set():
                log.error("pool driver thread died; restarting it", extra={"slot": slot.index})
                self.driver_restarts += 1
                self._start_driver(slot)
        self._wake.wait(min(0.5, max(0.002, wait_s)))
        self._wake.clear()

    # -- internals: workers ----------------------------------------------------------------------------------
    def _spawn(self, slot: _Slot) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        fail = not self.faults.take("start_ok") and self.faults.take("start_fail")
        proc = self._ctx.Process(
            target=worker_main,
            args=(self.spec, child, fail, self.faults.enabled()),
            name=f"marloc-worker-{slot.index}",
            daemon=True,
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
            try:
                conn.close()
            except OSError as exc:  # its descriptor already gone: stopping must still finish for every slot
                log.warning("worker pipe already closed", extra={"error": repr(exc)})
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
                    slot.ready, slot.info, slot.last_error, slot.failed_starts = True, msg[2], None, 0
                    log.info("worker ready", extra={"slot": slot.index, "pid": msg[1]})
                    return True
                slot.last_error = msg[2]
                log.error("worker failed to load", extra={"slot": slot.index, "error": msg[2]})
            else:
                slot.last_error = "worker did not load in time" if not got else "worker exited while loading"
            slot.failed_starts += 1
            self._stop_worker(slot, graceful=False)
            self._closing.wait(backoff)
            backoff = min(backoff * 2, 30.0)
        return False

    def _drive(self, slot: _Slot) -> None:
        """One slot's driver: take a task, hand it to the worker, resolve it. Never ends on an exception."""
        while not self._closing.is_set():
            task: _Task | None = None
            try:
                if not self._ensure_ready(slot):  # (re)load before taking work, so a replaced worker is ready early
                    return
                try:
                    task = self._queue.get(timeout=0.5)
                except queue.Empty:
                    continue
                if not self._claim(task):
                    continue
                if not self._ensure_ready(slot):
                    self._resolve(task.fut, exc=PoolSaturated("the service is shutting down"))
                    return
                remaining = task.deadline - time.monotonic()
                if remaining <= 0:
                    self._resolve(task.fut, exc=DeadlineExceeded("the batch waited in the queue past its deadline"))
                    continue
                self._run_one(slot, task, remaining)
            except Exception as exc:  # a bug or a fault in the pool itself: fail this task, keep the slot
                log.exception("pool driver error", extra={"slot": slot.index})
                if task is not None:
                    self._resolve(task.fut, exc=PoolError(f"the pool failed to run the batch: {type(exc).__name__}"))
                try:
                    self._stop_worker(slot, graceful=False)
                except Exception:
                    log.exception("could not stop the worker", extra={"slot": slot.index})
                self._closing.wait(0.2)

    def _serialize(self, task_id: int, payload: Any) -> bytes:
        if self.faults.take("send_pickle"):
            raise pickle.PicklingError("test fault send_pickle: the task cannot be pickled")
        if self.faults.take("send_memory"):
            raise MemoryError("test fault send_memory")
        return bytes(ForkingPickler.dumps((task_id, payload)))

    def _send(self, conn: Connection, data: bytes) -> None:
        if self.faults.take("send_truncated"):  # write a frame header and half the message, then "break"
            os.write(conn.fileno(), struct.pack("!i", len(data)) + data[: len(data) // 2])
            raise BrokenPipeError("test fault send_truncated: the pipe broke half-way through the message")
        conn.send_bytes(data)

    def _deserialize(self, buf: bytes) -> Any:
        if self.faults.take("recv_memory"):
            raise MemoryError("test fault recv_memory")
        if self.faults.take("recv_unpickle"):
            raise pickle.UnpicklingError("test fault recv_unpickle: the answer cannot be unpickled")
        return ForkingPickler.loads(buf)

    def _run_one(self, slot: _Slot, task: _Task, remaining: float) -> None:
        assert slot.conn is not None and slot.process is not None
        fut = task.fut
        task_id = next(self._ids)
        try:
            data = self._serialize(task_id, task.payload)
        except Exception as exc:  # nothing was written: the worker is untouched
            self.undelivered += 1
            transient = isinstance(exc, MemoryError)
            log.error("task not serializable", extra={"slot": slot.index, "exc_type": type(exc).__name__})
            why = f"the batch could not be handed to a worker ({type(exc).__name__})"
            self._resolve(fut, exc=TaskNotDelivered(why, transient))
            return
        t0 = time.monotonic()
        slot.busy_since = t0
        try:
            if self.faults.take("send_delay"):
                time.sleep(self.faults.send_delay_s)
            if self.faults.take("task_exit"):
                data = bytes(ForkingPickler.dumps(TEST_EXIT))
            self._send(slot.conn, data)
            got = wait([slot.conn, slot.process.sentinel], timeout=remaining)
            buf = None
            if slot.conn in got:
                try:
                    buf = slot.conn.recv_bytes()
                except (EOFError, OSError):  # the pipe closed (mid-message): the worker is gone
                    buf = None
            if buf is not None:
                try:
                    _, kind, body = self._deserialize(buf)
                except Exception as exc:  # the whole message was read: the worker is fine
                    self.undelivered += 1
                    log.error("answer not readable", extra={"slot": slot.index, "exc_type": type(exc).__name__})
                    self._resolve(
                        fut,
                        exc=TaskNotDelivered(
                            f"the worker's answer could not be read ({type(exc).__name__})",
                            isinstance(exc, MemoryError),
                        ),
                    )
                    return
                if kind == "ok":
                    self._resolve(fut, result=body)
                else:
                    self._resolve(fut, exc=TaskFailed(*body))
                self._durations.append(time.monotonic() - t0)
                return
            if got:  # sentinel (or a closed pipe): the worker died
                self.crashes += 1
                code = slot.process.exitcode
                log.error("worker crashed", extra={"slot": slot.index, "exitcode": code})
                self._resolve(fut, exc=WorkerCrashed(f"the worker died (exit code {code}) while processing the batch"))
            else:
                log.warning("deadline exceeded; killing worker", extra={"slot": slot.index})
                self._resolve(
                    fut,
                    exc=DeadlineExceeded(
                        f"the batch did not finish within its deadline ({remaining:.1f} s left when it started)"
                    ),
                )
            self._stop_worker(slot, graceful=False)
            self.restarts += 1
        except OSError as exc:  # the pipe broke while the batch was written: replace the worker
            self.crashes += 1
            log.error("pipe to the worker broke", extra={"slot": slot.index, "exc_type": type(exc).__name__})
            why = f"the worker died or its pipe broke while receiving the batch ({type(exc).__name__})"
            self._resolve(fut, exc=WorkerCrashed(why))
            self._stop_worker(slot, graceful=False)
            self.restarts += 1
        finally:
            slot.busy_since = None
