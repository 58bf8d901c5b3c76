"""What runs inside a worker process of :class:`~service.api.pool.WorkerPool`: build the handler once, then
answer tasks over the pipe until it closes.

Messages are pickled here explicitly (``send_bytes`` / ``recv_bytes``), so a task or an answer that cannot be
(un)pickled is answered as an error and the worker stays up.
"""

from __future__ import annotations

import importlib
import os
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.reduction import ForkingPickler
from typing import Any


@dataclass(frozen=True)
class WorkerSpec:
    """What each worker runs: ``module:callable`` building the handler, with keyword arguments (picklable)."""

    factory: str
    kwargs: dict[str, Any] = field(default_factory=dict)


TEST_EXIT = "__marloc_test_exit__"  # only obeyed by a worker started with test_faults=True
EXIT_CODE = 70  # how such a worker exits on TEST_EXIT


def _error_message(task_id: Any, exc: BaseException) -> bytes:
    """The pickled ``(task_id, "error", ...)`` answer; without the payload (plain strings) if that fails."""
    body = (type(exc).__name__, str(exc), traceback.format_exc(), getattr(exc, "payload", None))
    try:
        return bytes(ForkingPickler.dumps((task_id, "error", body)))
    except Exception:
        return bytes(ForkingPickler.dumps((task_id, "error", (body[0], body[1][:2000], body[2][:20000], None))))


def worker_main(spec: WorkerSpec, conn: Connection, fail_start: bool = False, test_faults: bool = False) -> None:
    """Entry point of a worker process: build the handler once, then serve tasks until the pipe closes.

    ``fail_start`` / ``test_faults``: set only by a test fault hook (``WorkerPool.faults``).
    """
    try:
        if fail_start:
            raise RuntimeError("test fault start_fail: this worker start fails")
        module_name, _, attr = spec.factory.partition(":")
        handler = getattr(importlib.import_module(module_name), attr)(**spec.kwargs)
        info = getattr(handler, "info", lambda: {})()
        conn.send(("ready", os.getpid(), info))
    except BaseException as exc:  # report and exit: the parent retries with back-off
        try:
            conn.send(("init_error", os.getpid(), f"{type(exc).__name__}: {exc}", traceback.format_exc()))
        except Exception:
            pass
        return
    while True:
        try:
            buf = conn.recv_bytes()
        except (EOFError, OSError):
            return
        try:
            msg = ForkingPickler.loads(buf)
        except Exception as exc:  # a message we cannot read: answer an error, stay up
            conn.send_bytes(_error_message(None, exc))
            continue
        if msg is None:
            return
        if test_faults and msg == TEST_EXIT:
            os._exit(EXIT_CODE)
        task_id, payload = msg
        try:
            data = bytes(ForkingPickler.dumps((task_id, "ok", handler(payload))))
        except Exception as exc:  # the handler's failure (or an unpicklable result) travels back; we stay up
            data = _error_message(task_id, exc)
        conn.send_bytes(data)
