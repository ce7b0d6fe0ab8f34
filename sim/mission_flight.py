"""A mission flown by the emulated vehicle itself (AUTO.MISSION), as PX4 flies a multicopter's waypoints.

Items are kept as uploaded (their seq is MISSION_CURRENT's). DO_CHANGE_SPEED sets the ground speed (PX4's
MPC_XY_CRUISE until then); a waypoint is flown to in a straight line at that speed, slowing down ahead of it
(DECEL_SHARE) to the speed its turn allows (the speed held where the path goes straight on), and is reached
within its acceptance radius (param 2, else NAV_ACC_RAD) and NAV_MC_ALT_RAD of its altitude. Every item is
reported reached (the speed change too), as PX4 does; after the last one PX4 says "Mission finished,
loitering" and switches to Hold (measured on SIH), and so does the vehicle (sim.vehicle).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mav

# Measured on PX4 SIH (24 m lanes 2.5 m apart, 5 m/s asked, 1 m acceptance): it speeds up at about 1 m/s2 over
# a lane's first 8 m and slows down towards the next waypoint at about 0.75 m/s2 (4 m/s at most, 1.0-1.4 m/s at
# a 90 degree corner): a lane took 9.5 s, the 2.5 m hop between two 2.1 s.
ACC_SHARE = 1 / 3     # of MPC_ACC_HOR, speeding up
DECEL_SHARE = 0.25    # of MPC_ACC_HOR, slowing down


@dataclass
class Step:
    """One uploaded item as the vehicle flies it: its command, params 1-4, north/east from home and the
    altitude above home."""

    command: int
    params: tuple[float, float, float, float]
    ne: np.ndarray
    alt: float


@dataclass
class MissionFlight:
    steps: list[Step] = field(default_factory=list)
    seq: int = 0
    speed: float | None = None            # m/s set by DO_CHANGE_SPEED (None: MPC_XY_CRUISE)
    reached: deque = field(default_factory=deque)     # seqs reached, for MISSION_ITEM_REACHED
    complete: bool = False

    def load(self, steps: list[Step]) -> None:
        self.steps, self.seq, self.speed, self.complete = steps, 0, None, False
        self.reached.clear()

    @property
    def state(self) -> int:
        """MISSION_CURRENT's mission_state."""
        if not self.steps:
            return mav.MISSION_STATE_NO_MISSION
        return mav.MISSION_STATE_COMPLETE if self.complete else mav.MISSION_STATE_ACTIVE

    def velocity(self, here: np.ndarray, alt: float, params: dict[str, float]) -> np.ndarray | None:
        """The NED velocity target towards the current waypoint from ``here`` (north, east) at ``alt``; the
        items done on the way are passed. None: nothing left to fly (the caller holds)."""
        while self.seq < len(self.steps) and self.steps[self.seq].command != mav.MAV_CMD_NAV_WAYPOINT:
            st = self.steps[self.seq]
            if st.command == mav.MAV_CMD_DO_CHANGE_SPEED and st.params[1] > 0:
                self.speed = st.params[1]
            self.reached.append(self.seq)
            self.seq += 1
        if self.seq >= len(self.steps):
            self.complete = bool(self.steps)
            return None
        wp = self.steps[self.seq]
        d = wp.ne - here
        dist = float(np.hypot(*d))
        accept = wp.params[1] if wp.params[1] > 0 else params["NAV_ACC_RAD"]
        if dist <= accept and abs(alt - wp.alt) <= params["NAV_MC_ALT_RAD"]:
            self.reached.append(self.seq)
            self.seq += 1
            return self.velocity(here, alt, params)
        cruise = self.speed or params["MPC_XY_CRUISE"]
        exit_speed = cruise * self._straight_on(self.seq)
        decel = DECEL_SHARE * params["MPC_ACC_HOR"]
        speed = min(cruise, math.sqrt(exit_speed ** 2 + 2 * decel * dist))
        v = np.zeros(3)
        v[:2] = d / max(dist, 1e-9) * speed
        v[2] = -(wp.alt - alt)              # NED down: a 1/s loop on the altitude
        return v

    def last_waypoint(self) -> Step | None:
        return next((s for s in reversed(self.steps) if s.command == mav.MAV_CMD_NAV_WAYPOINT), None)

    def _straight_on(self, seq: int) -> float:
        """How much of the speed may be kept through waypoint ``seq``: cos of its turn, 0 from 90 degrees on
        and at the last one."""
        nxt = next((s for s in self.steps[seq + 1:] if s.command == mav.MAV_CMD_NAV_WAYPOINT), None)
        prev = next((s for s in reversed(self.steps[:seq]) if s.command == mav.MAV_CMD_NAV_WAYPOINT), None)
        if nxt is None or prev is None:
            return 0.0
        a, b = self.steps[seq].ne - prev.ne, nxt.ne - self.steps[seq].ne
        na, nb = float(np.hypot(*a)), float(np.hypot(*b))
        if na == 0.0 or nb == 0.0:
            return 0.0
        return max(0.0, float(a @ b) / (na * nb))
