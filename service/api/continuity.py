"""What the service remembers of each device's last answer (continuity across a device's batches).

Per ``device_id``: the last ``ecef_from_device`` and when it was answered. A later batch of the same device
gets a position prior for reference selection from it (the predicted camera centre of its first frame; the
radius is ``continuity_radius_m`` plus 10 % of the distance the device moved since, in its own frame, for VIO
drift); the batch is still localized on its own evidence only. Kept in memory for ``ttl_s`` seconds, at most
``max_devices`` devices (least recently updated dropped first).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from service.localization.geometry import Rigid3


@dataclass(frozen=True)
class DeviceState:
    """A device's last answer: ``ecef_from_device``, when (monotonic s), and where its batch's first camera
    was
    in the device frame (metres), to size the next search radius by the distance travelled since."""

    ecef_from_device: Rigid3
    updated_at: float  # time.monotonic()
    first_cam_device: tuple[float, float, float] = (0.0, 0.0, 0.0)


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

    def put(self, device_id: str, ecef_from_device: Rigid3, first_cam_device: tuple[float, float, float]) -> None:
        with self._lock:
            self._states[device_id] = DeviceState(ecef_from_device, time.monotonic(), first_cam_device)
            self._states.move_to_end(device_id)
            while len(self._states) > self.max_devices:
                self._states.popitem(last=False)
