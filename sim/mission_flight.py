"""A mission flown by the emulated vehicle itself (AUTO.MISSION), as PX4 flies a multicopter's waypoints.

Items are kept as uploaded (their seq is MISSION_CURRENT's). DO_CHANGE_SPEED sets the ground speed (PX4's
MPC_XY_CRUISE until then). Between waypoints the vehicle follows PX4's own trajectory
(mission.vehicle.waypoints, which the planner's prediction flies too). A waypoint is reached within its
acceptance radius (param 2, else NAV_ACC_RAD) and NAV_MC_ALT_RAD of its altitude. Every item is reported
reached (the speed change too), as PX4 does; after the last one PX4 says "Mission finished, loitering" and
switches to Hold (measured on SIH), and so does the vehicle (sim.vehicle).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mission.vehicle.waypoints import Trajectory


@dataclass
class Step:
    """One uploaded item as the vehicle flies it: its command, params 1-4, north/east from home and the
    altitude above home (``relative``: above home as the autopilot moves it, else above where home was)."""

    command: int
    params: tuple[float, float, float, float]
    ne: np.ndarray
    alt: float
    relative: bool = True


@dataclass
class MissionFlight:
    steps: list[Step] = field(default_factory=list)
    seq: int = 0
    speed: float | None = None            # m/s set by DO_CHANGE_SPEED (None: MPC_XY_CRUISE)
    reached: deque = field(default_factory=deque)     # seqs reached, for MISSION_ITEM_REACHED
    complete: bool = False
    traj: Trajectory = field(default_factory=Trajectory)   # what PX4 generates and the vehicle follows

    def load(self, steps: list[Step]) -> None:
        self.steps, self.seq, self.speed, self.complete = steps, 0, None, False
        self.reached.clear()

    def enter(self, here: np.ndarray, vel: np.ndarray) -> None:
        """The vehicle switches into the mission at ``here`` (north, east) flying ``vel``: the trajectory
        starts from its state."""
        self.traj.enter(here, vel)

    @property
    def state(self) -> int:
        """MISSION_CURRENT's mission_state."""
        if not self.steps:
            return mav.MISSION_STATE_NO_MISSION
        return mav.MISSION_STATE_COMPLETE if self.complete else mav.MISSION_STATE_ACTIVE

    def velocity(self, here: np.ndarray, alt: float, params: dict[str, float], dt: float,
                 home_shift: float = 0.0) -> np.ndarray | None:
        """The NED velocity target from ``here`` (north, east) at ``alt``, one step of ``dt`` on: the
        trajectory's velocity and the position loop's pull onto it; the items done on the way are passed.
        ``home_shift``: m the autopilot has moved home's altitude up (relative items move with it). None:
        nothing left to fly (the caller holds)."""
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
        accept = wp.params[1] if wp.params[1] > 0 else params["NAV_ACC_RAD"]
        wp_alt = wp.alt + (home_shift if wp.relative else 0.0)
        if float(np.hypot(*(wp.ne - here))) <= accept and abs(alt - wp_alt) <= params["NAV_MC_ALT_RAD"]:
            self.reached.append(self.seq)
            self.seq += 1
            self.traj.leg_from = wp.ne.copy()
            return self.velocity(here, alt, params, dt, home_shift)
        self.traj.advance(wp.ne, self._next(self.seq), accept, self.speed or params["MPC_XY_CRUISE"], here, params, dt)
        v = np.zeros(3)
        v[:2] = self.traj.target(here, params)
        v[2] = -(wp_alt - alt)              # NED down: a 1/s loop on the altitude
        return v

    def last_waypoint(self) -> Step | None:
        return next((s for s in reversed(self.steps) if s.command == mav.MAV_CMD_NAV_WAYPOINT), None)

    def _next(self, seq: int) -> np.ndarray | None:
        nxt = next((s for s in self.steps[seq + 1:] if s.command == mav.MAV_CMD_NAV_WAYPOINT), None)
        return None if nxt is None else nxt.ne

