"""The MAVLink mission protocol as a PX4 vehicle answers it: geofences (MAV_MISSION_TYPE_FENCE) and missions
(MAV_MISSION_TYPE_MISSION).

A ground station uploads a plan item by item (MISSION_COUNT, then the
vehicle asks for each MISSION_ITEM_INT and acknowledges the whole) and can
download it back (MISSION_REQUEST_LIST). An accepted fence becomes the
vehicle model's inclusion polygon, which GF_ACTION enforces (sim.vehicle);
this emulator keeps one inclusion polygon, as the bridge uploads, and other
fence items (exclusion polygons, circles) are refused with
MAV_MISSION_UNSUPPORTED rather than silently ignored. An accepted mission
(waypoints and speed changes) is what the vehicle flies in mission mode
(sim.mission_flight); other mission items are refused the same way. Rally
points have no items here: their lists are empty and their uploads unsupported.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mission.frames import geodetic_to_enu

from .mission_flight import Step
from .vehicle import Vehicle

FENCE, MISSION = mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_MISSION
FLOWN = (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_DO_CHANGE_SPEED)     # the mission items the emulator flies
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


RELATIVE_FRAMES = (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


def mission_step(command: int, frame: int, params: tuple[float, float, float, float], lat: float, lon: float,
                 alt: float, home: tuple[float, float, float]) -> Step:
    """A mission item as the vehicle flies it: north/east metres from home, its altitude above home (``alt``
    above home in a relative frame, else above sea level)."""
    if command != mav.MAV_CMD_NAV_WAYPOINT:
        return Step(command, params, np.zeros(2), 0.0)
    e, n, _ = geodetic_to_enu(lat, lon, home[2], home)
    relative = frame in RELATIVE_FRAMES
    return Step(command, params, np.array([float(n), float(e)]), alt if relative else alt - home[2], relative)


@dataclass
class Upload:
    count: int
    peer: tuple[int, int]                # the ground station's (system, component)
    mission_type: int
    items: list[Any] = field(default_factory=list)
    asked_t: float = 0.0
    asks: int = 0


class FenceStore:
    """One vehicle's fence and mission items and the transfer in progress; ``tx`` is its MAVLink encoder."""

    def __init__(self, tx: mav.MAVLink, model: Vehicle, home: tuple[float, float, float]):
        self.tx, self.model, self.home = tx, model, home
        self.plans: dict[int, list[Any]] = {FENCE: [], MISSION: []}   # the accepted MISSION_ITEM_INTs, as uploaded
        self.upload: Upload | None = None
        self._ended: tuple[int, int, int] | None = None     # (type, last item's seq, result) of the last upload

    @property
    def items(self) -> list[Any]:
        """The fence's items."""
        return self.plans[FENCE]

    # -- upload ------------------------------------------------------------
    def count(self, m: Any) -> None:
        peer = (m.get_srcSystem(), m.get_srcComponent())
        if m.mission_type not in self.plans:
            self._ack(peer, m.mission_type, mav.MAV_MISSION_UNSUPPORTED)
            return
        if m.count == 0:
            self._accept(m.mission_type, [], peer)
            return
        self.upload = Upload(m.count, peer, m.mission_type)
        self._ask()

    def item(self, m: Any) -> None:
        up = self.upload
        if up is None:                       # the last item again: our acknowledgement was lost, say it again
            if self._ended is not None and (m.mission_type, m.seq) == self._ended[:2]:
                self._ack((m.get_srcSystem(), m.get_srcComponent()), m.mission_type, self._ended[2])
            return
        if m.mission_type != up.mission_type:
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
        why = self._invalid(up.mission_type, up.items)
        self._ended = (up.mission_type, up.count - 1,
                       mav.MAV_MISSION_ACCEPTED if why is None else mav.MAV_MISSION_UNSUPPORTED)
        if why is not None:
            self.model.say(2, why)
            self._ack(up.peer, up.mission_type, mav.MAV_MISSION_UNSUPPORTED)
            return
        self._accept(up.mission_type, up.items, up.peer)

    def tick(self) -> None:
        """Ask again for an item that did not arrive; give up after REQUEST_RETRIES."""
        up = self.upload
        if up is None or self.model.t - up.asked_t < REQUEST_RETRY_S:
            return
        if up.asks > REQUEST_RETRIES:
            self.upload = None
            self._ack(up.peer, up.mission_type, mav.MAV_MISSION_OPERATION_CANCELLED)
            return
        self._ask()

    def _ask(self) -> None:
        up = self.upload
        assert up is not None
        up.asked_t, up.asks = self.model.t, up.asks + 1
        self.tx.mission_request_int_send(up.peer[0], up.peer[1], len(up.items), up.mission_type)

    @staticmethod
    def _invalid(mission_type: int, items: list[Any]) -> str | None:
        if mission_type == MISSION:
            bad = [it.command for it in items if it.command not in FLOWN]
            return f"Mission rejected: unsupported item {bad[0]}" if bad else None
        if len(items) < 3:
            return "Fence: too few vertices"
        if any(it.command != VERTEX or int(it.param1) != len(items) for it in items):
            return "Fence: only one inclusion polygon is supported"
        return None

    def _accept(self, mission_type: int, items: list[Any], peer: tuple[int, int]) -> None:
        self.plans[mission_type] = items
        if mission_type == FENCE:
            self.model.fence = local_polygon([(it.x * 1e-7, it.y * 1e-7) for it in items], self.home)
        else:
            self.model.mission.load([self._step(it) for it in items])
        self._ack(peer, mission_type, mav.MAV_MISSION_ACCEPTED)

    def _step(self, it: Any) -> Step:
        return mission_step(it.command, it.frame, (it.param1, it.param2, it.param3, it.param4), it.x * 1e-7,
                            it.y * 1e-7, float(it.z), self.home)

    def clear(self, m: Any) -> None:
        if m.mission_type in (FENCE, mav.MAV_MISSION_TYPE_ALL):
            self.plans[FENCE], self.model.fence = [], None
        if m.mission_type in (MISSION, mav.MAV_MISSION_TYPE_ALL):
            self.plans[MISSION] = []
            self.model.mission.load([])
        self._ack((m.get_srcSystem(), m.get_srcComponent()), m.mission_type, mav.MAV_MISSION_ACCEPTED)

    # -- download ------------------------------------------------------------
    def request_list(self, m: Any) -> None:
        n = len(self.plans.get(m.mission_type, ()))
        self.tx.mission_count_send(m.get_srcSystem(), m.get_srcComponent(), n, m.mission_type)

    def request(self, m: Any) -> None:
        items = self.plans.get(m.mission_type, [])
        if not 0 <= m.seq < len(items):
            self._ack((m.get_srcSystem(), m.get_srcComponent()), m.mission_type, mav.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = items[m.seq]
        self.tx.mission_item_int_send(m.get_srcSystem(), m.get_srcComponent(), m.seq, it.frame, it.command, 0, 0,
                                      it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, m.mission_type)

    def _ack(self, peer: tuple[int, int], mission_type: int, result: int) -> None:
        self.tx.mission_ack_send(peer[0], peer[1], result, mission_type)
