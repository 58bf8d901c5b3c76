"""What the service remembers of each device's last answer (continuity across a device's batches).

Per ``device_id``: the last ``ecef_from_device`` and when it was answered. A later batch of the same device
gets a
position prior for reference selection from it (the predicted camera centre of its first frame, with a radius
that grows with the time since); the batch is still localized on its own evidence only. Kept in memory, for
``ttl_s`` seconds, at most ``max_devices`` devices (least recently updated dropped first).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from service.localization.geometry import Rigid3


@dataclass(frozen=True)
class DeviceState:
    ecef_from_device: Rigid3
    updated_at: float  # time.monotonic()
    accuracy_m: float | None = None


class ContinuityStore:
    def __init__(self, ttl_s: float = 600.0, max_devices: int = 10_000) -> None:
        self.ttl_s = ttl_s
        self.max_devices = max_devices
        self._states: OrderedDict[str, DeviceState] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, device_id: str) -> DeviceState | None:
        with self._lock:
            st = self._states.get(device_id)
            if st is not None and time.monotonic() - st.updated_at > self.ttl_s:
                del self._states[device_id]
                return None
            return st

    def put(self, device_id: str, ecef_from_device: Rigid3, accuracy_m: float | None = None) -> None:
        with self._lock:
            self._states[device_id] = DeviceState(ecef_from_device, time.monotonic(), accuracy_m)
            self._states.move_to_end(device_id)
            while len(self._states) > self.max_devices:
                self._states.popitem(last=False)
