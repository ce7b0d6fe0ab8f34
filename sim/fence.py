"""The MAVLink mission protocol for geofences (MAV_MISSION_TYPE_FENCE), as a PX4 vehicle answers it.

A ground station uploads the fence item by item (MISSION_COUNT, then the
vehicle asks for each MISSION_ITEM_INT and acknowledges the whole) and can
download it back (MISSION_REQUEST_LIST); the accepted fence becomes the
vehicle model's inclusion polygon, which GF_ACTION enforces
(sim.vehicle). This emulator keeps one inclusion polygon, as the bridge
uploads; other fence items (exclusion polygons, circles) are refused with
MAV_MISSION_UNSUPPORTED rather than silently ignored. Other mission types
have no items here: their lists are empty and their uploads unsupported.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mission.frames import geodetic_to_enu

from .vehicle import Vehicle

FENCE = mav.MAV_MISSION_TYPE_FENCE
VERTEX = mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
REQUEST_RETRY_S = 1.0        # s (simulated) before the vehicle asks again for an item that did not come
REQUEST_RETRIES = 5          # ... this many times for one item, then the upload is cancelled, as PX4 does


def local_polygon(points: list[tuple[float, float]], home: tuple[float, float, float]) -> np.ndarray | None:
    """A fence's (lat, lon) vertices as the vehicle model keeps them: north/east metres from home (None: no fence)."""
    if not points:
        return None
    lat, lon = np.array(points, dtype=float).T
    e, n, _ = geodetic_to_enu(lat, lon, home[2], home)
    return np.column_stack([n, e])


@dataclass
class Upload:
    count: int
    peer: tuple[int, int]                # the ground station's (system, component)
    items: list[Any] = field(default_factory=list)
    asked_t: float = 0.0
    asks: int = 0


class FenceStore:
    """One vehicle's fence items and the transfer in progress; ``tx`` is its MAVLink encoder."""

    def __init__(self, tx: mav.MAVLink, model: Vehicle, home: tuple[float, float, float]):
        self.tx, self.model, self.home = tx, model, home
        self.items: list[Any] = []           # the accepted MISSION_ITEM_INTs, as uploaded
        self.upload: Upload | None = None
        self._ended: tuple[int, int] | None = None     # (last item's seq, result) of the last upload

    # -- upload ------------------------------------------------------------
    def count(self, m: Any) -> None:
        peer = (m.get_srcSystem(), m.get_srcComponent())
        if m.mission_type != FENCE:
            self._ack(peer, m.mission_type, mav.MAV_MISSION_UNSUPPORTED)
            return
        if m.count == 0:
            self._accept([], peer)
            return
        self.upload = Upload(m.count, peer)
        self._ask()

    def item(self, m: Any) -> None:
        up = self.upload
        if m.mission_type != FENCE:
            return
        if up is None:                       # the last item again: our acknowledgement was lost, say it again
            if self._ended is not None and m.seq == self._ended[0]:
                self._ack((m.get_srcSystem(), m.get_srcComponent()), FENCE, self._ended[1])
            return
        if m.seq != len(up.items):            # out of order (a lost item or a duplicate): ask again
            self._ask()
            return
        up.items.append(m)
        up.asks = 0                          # the retries count for each item anew
        if len(up.items) < up.count:
            self._ask()
            return
        self.upload = None
        why = self._invalid(up.items)
        self._ended = (up.count - 1, mav.MAV_MISSION_ACCEPTED if why is None else mav.MAV_MISSION_UNSUPPORTED)
        if why is not None:
            self.model.say(2, why)
            self._ack(up.peer, FENCE, mav.MAV_MISSION_UNSUPPORTED)
            return
        self._accept(up.items, up.peer)

    def tick(self) -> None:
        """Ask again for an item that did not arrive; give up after REQUEST_RETRIES."""
        up = self.upload
        if up is None or self.model.t - up.asked_t < REQUEST_RETRY_S:
            return
        if up.asks > REQUEST_RETRIES:
            self.upload = None
            self._ack(up.peer, FENCE, mav.MAV_MISSION_OPERATION_CANCELLED)
            return
        self._ask()

    def _ask(self) -> None:
        up = self.upload
        assert up is not None
        up.asked_t, up.asks = self.model.t, up.asks + 1
        self.tx.mission_request_int_send(up.peer[0], up.peer[1], len(up.items), FENCE)

    @staticmethod
    def _invalid(items: list[Any]) -> str | None:
        if len(items) < 3:
            return "Fence: too few vertices"
        if any(it.command != VERTEX or int(it.param1) != len(items) for it in items):
            return "Fence: only one inclusion polygon is supported"
        return None

    def _accept(self, items: list[Any], peer: tuple[int, int]) -> None:
        self.items = items
        self.model.fence = local_polygon([(it.x * 1e-7, it.y * 1e-7) for it in items], self.home)
        self._ack(peer, FENCE, mav.MAV_MISSION_ACCEPTED)

    def clear(self, m: Any) -> None:
        if m.mission_type in (FENCE, mav.MAV_MISSION_TYPE_ALL):
            self.items, self.model.fence = [], None
        self._ack((m.get_srcSystem(), m.get_srcComponent()), m.mission_type, mav.MAV_MISSION_ACCEPTED)

    # -- download ------------------------------------------------------------
    def request_list(self, m: Any) -> None:
        n = len(self.items) if m.mission_type == FENCE else 0
        self.tx.mission_count_send(m.get_srcSystem(), m.get_srcComponent(), n, m.mission_type)

    def request(self, m: Any) -> None:
        if m.mission_type != FENCE or not 0 <= m.seq < len(self.items):
            self._ack((m.get_srcSystem(), m.get_srcComponent()), m.mission_type, mav.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = self.items[m.seq]
        self.tx.mission_item_int_send(m.get_srcSystem(), m.get_srcComponent(), m.seq, it.frame, it.command, 0, 0,
                                      it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, FENCE)

    def _ack(self, peer: tuple[int, int], mission_type: int, result: int) -> None:
        self.tx.mission_ack_send(peer[0], peer[1], result, mission_type)
