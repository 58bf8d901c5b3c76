"""Fault injection for the worker pool, for tests and benchmarks (the product never imports it).

Some failures of the pool can only be caused by a fault: a task that cannot be pickled, a ``MemoryError``
while a message is serialized or read, a pipe that breaks half-way through a message, a worker that crashes
on every task or cannot start. The pool asks its hook (``WorkerPool.faults``, :class:`service.api.pool.FaultHook`)
at each point a fault can strike; the product's hook never fires. A test installs :class:`Faults` on a pool
before it starts (:func:`install`), and it then does nothing unless BOTH are set in the process's environment:

- ``MARLOC_ENABLE_TEST_FAULTS=1`` (the explicit test switch), and
- ``MARLOC_TEST_FAULTS=name[:count],...``: each ``name`` fires on its next ``count`` occasions (default 1;
  ``*`` = every time). The variable is re-read when its value changes, so a test can arm a fault while the
  server runs; text after ``@`` is ignored (change it to re-arm the same faults: ``send_pickle@2``).

Names (:data:`FAULTS`): ``send_pickle`` (serializing the task raises ``PicklingError``), ``send_memory``
(serializing raises ``MemoryError``), ``send_truncated`` (half of the task's message is written, then the
pipe "breaks"), ``recv_memory`` (reading the answer raises ``MemoryError``), ``recv_unpickle`` (the answer
cannot be unpickled), ``task_exit`` (the worker exits with code 70 instead of running the task),
``start_fail`` (a worker start fails while loading, the real ``init_error`` path), ``start_ok`` (the next
``count`` starts succeed even when ``start_fail`` is armed: ``start_ok:1,start_fail:*`` = the first start
works, every restart fails), ``send_delay`` (the task waits :data:`SEND_DELAY_S` seconds on its slot, marked
busy, before it is sent: a test changes the cache meanwhile), ``watch_error`` (a round of the pool's watchdog raises),
``watch_exit`` (the watchdog thread ends, as if by a ``BaseException``).
"""

from __future__ import annotations

import logging
import os
import threading

from service.api.pool import WorkerPool
from service.api.pool_process import EXIT_CODE

log = logging.getLogger("marloc.api.pool")

ENABLE_ENV = "MARLOC_ENABLE_TEST_FAULTS"
FAULTS_ENV = "MARLOC_TEST_FAULTS"
FAULTS = frozenset(
    {
        "send_pickle",
        "send_memory",
        "send_truncated",
        "recv_memory",
        "recv_unpickle",
        "task_exit",
        "start_fail",
        "start_ok",
        "send_delay",
        "watch_error",
        "watch_exit",
    }
)
SEND_DELAY_S = 1.5
__all__ = ["EXIT_CODE", "FAULTS", "Faults", "install"]


class Faults:
    """The armed faults of one pool (read from the environment; nothing unless the switch is set)."""

    send_delay_s = SEND_DELAY_S

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._spec: str | None = None
        self._left: dict[str, float] = {}

    @staticmethod
    def enabled() -> bool:
        return os.environ.get(ENABLE_ENV) == "1"

    def take(self, name: str) -> bool:
        """True when fault ``name`` fires now (and one of its occasions is used up)."""
        if not self.enabled():
            return False
        spec = os.environ.get(FAULTS_ENV, "")
        with self._lock:
            if spec != self._spec:
                self._spec, self._left = spec, _parse(spec)
                if self._left:
                    log.warning("TEST FAULTS ARMED (never in production)", extra={"faults": spec})
            left = self._left.get(name, 0)
            if left <= 0:
                return False
            self._left[name] = left - 1
            return True


def install(pool: WorkerPool) -> WorkerPool:
    """Give ``pool`` the environment-armed :class:`Faults` (before ``start()``, so its first workers obey them)."""
    pool.faults = Faults()
    return pool


def _parse(spec: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in spec.split("@", 1)[0].split(","):
        name, _, count = item.strip().partition(":")
        if not name:
            continue
        if name not in FAULTS:
            raise ValueError(f"{FAULTS_ENV}: unknown fault {name!r} (known: {', '.join(sorted(FAULTS))})")
        out[name] = float("inf") if count.strip() == "*" else float(int(count or 1))
    return out
