"""Tiny worker handlers for the pool's own unit tests (the pool is generic; its HTTP tests use the pipeline)."""

from __future__ import annotations

import os
import time
from typing import Any


class Sleeper:
    """``payload`` = seconds to sleep, or ``"crash"`` to die with exit code 3, or ``"raise"``."""

    def __call__(self, payload: Any) -> Any:
        if payload == "crash":
            os._exit(3)
        if payload == "raise":
            raise ValueError("bad payload")
        time.sleep(float(payload))
        return {"slept": float(payload), "pid": os.getpid()}

    def info(self) -> dict[str, Any]:
        return {"pid": os.getpid()}


def make() -> Sleeper:
    return Sleeper()
