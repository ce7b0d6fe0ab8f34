"""A vehicle's lanes as a mission its autopilot flies itself (plan.execution = "mission"), and the watch the
bridge keeps over such a flight: the same items go to the autopilot and into QGroundControl's .plan."""
from __future__ import annotations

import asyncio
import math

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mission.coverage.paths import PathFollower
from mission.frames import FieldFrame

from .autopilots import Role
from .crew import Crew, Member
from .link import MissionItem, clock
from .steering import Steering

ACCEPT_M = 1.0       # m: a waypoint's acceptance radius (param 2); a lane's end is a turn, reached close to it
LOOK_M = 8.0         # m: a held vehicle goes on once every other this near lies behind its way (or none is)
STUCK_S = 5.0        # s held with no way clear before the bridge flies a vehicle on in offboard
HOLD_DELAY_S = 0.6   # s: PX4 entering Hold at speed runs on this long before it brakes (measured, sim.vehicle)
HOLD_S = 2.0         # s a hold lasts at least, and a vehicle sent on is not held again on a prediction sooner
SETTLE_S = 1.5       # s after its last waypoint before a vehicle is taken into offboard (PX4 holds first)


def item_positions(way: np.ndarray, home: bool) -> list[np.ndarray | None]:
    """Where each of lane_items' items lies in the field frame (None: the speed change, the home)."""
    return [None] * (2 if home else 1) + [np.asarray(w, dtype=float) for w in np.asarray(way).reshape(-1, 2)]


def lane_items(way: np.ndarray, frame: FieldFrame, z_c: float, speed: float,
               home: tuple[float, float, float] | None = None) -> list[MissionItem]:
    """The speed (ground speed, m/s), then a waypoint at z_c above home for each of the lanes' waypoints;
    ``home`` first where the autopilot keeps its home as item 0 (ArduPilot)."""
    items = [] if home is None else [MissionItem(mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL,
                                                 (0.0, 0.0, 0.0, 0.0), home[0], home[1], home[2])]
    items.append(MissionItem(mav.MAV_CMD_DO_CHANGE_SPEED, mav.MAV_FRAME_MISSION, (1.0, float(speed), -1.0, 0.0)))
    for x, y in np.asarray(way, dtype=float).reshape(-1, 2):
        lat, lon, _ = frame.to_geodetic(float(x), float(y), 0.0)
        items.append(MissionItem(mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                 (0.0, ACCEPT_M, 0.0, math.nan), float(lat), float(lon), float(z_c)))
    return items


def _stop(mb: Member, brake: float) -> np.ndarray:
    """Where a vehicle told to hold now comes to rest: PX4 stops v (HOLD_DELAY_S + |v| / 2 brake) ahead."""
    return mb.p + mb.v * (HOLD_DELAY_S + float(np.hypot(*mb.v)) / (2.0 * brake))


def _least(r0: np.ndarray, r1: np.ndarray) -> float:
    """The least distance of two vehicles whose offset goes from r0 to r1 in a straight line."""
    e = r1 - r0
    ee = float(e @ e)
    k = min(max(-float(r0 @ e) / ee, 0.0), 1.0) if ee > 0.0 else 0.0
    return float(np.hypot(*(r0 + k * e)))


async def watch(crew: Crew, steering: Steering, need: float, brake: float, follower: PathFollower | None,
                ways: dict[int, list[np.ndarray | None]]) -> bool:
    """One coverage tick's watch over the vehicles that fly their lanes as missions (``ways``: each one's
    items' field-frame positions, None where an item has none). Both of a pair closing in that would come
    within ``need`` of each other braking (at ``brake`` m/s2, from now) are held in HOLD; a held one is sent
    on once the way to its current waypoint leads away from every other within LOOK_M, or none is near (at a
    crossing, the one past it goes first); one held STUCK_S with no way clear (head-on) goes on in offboard,
    the safety filter flying it round the other, if the others held near it are lower numbered. Once every one
    has flown its mission they go on in offboard (the controller's plan marked flown: AACC, or a survey's
    hold). True when that switch was made."""
    flying = [mb for mb in crew.flying() if mb.flies is Role.MISSION]
    if not flying:
        return False
    others = crew.flying()
    for mb in flying:
        near = [(o, float(np.hypot(*(mb.p - o.p)))) for o in others if o is not mb]
        if not mb.held:
            # just sent on: held again only if really too close (a hold at a mode switch a tick, no more)
            again = clock() - mb.offboard_wall > HOLD_S
            closing = [(o, d) for o, d in near if float((mb.p - o.p) @ (mb.v - o.v)) < 0.0
                       and (d < need or (again and _least(mb.p - o.p, _stop(mb, brake) - _stop(o, brake)) < need))]
            if closing and await crew.attempt(mb.link.hold()):
                mb.switched(Role.MISSION, held=True)
                crew.event("separation_hold", vehicle=mb.sysid, other=closing[0][0].sysid,
                           distance=round(closing[0][1], 2), need=need)
            continue
        if clock() - mb.offboard_wall < HOLD_S:
            continue                      # held a moment at least: it brakes, and the others' way shows
        close = [o for o, d in near if d <= LOOK_M]
        way = ways.get(mb.index, [])
        seq = max(mb.st.mission_seq, mb.st.mission_reached + 1)     # MISSION_CURRENT comes at 1 Hz only
        to = way[seq] if 0 <= seq < len(way) else None
        away = to is not None and all(float((to - mb.p) @ (mb.p - o.p)) > 0.0 for o in close)
        if (not close or away) and await crew.attempt(mb.link.start_mission()):
            mb.switched(Role.MISSION)
            crew.event("separation_resume", vehicle=mb.sysid, clear=not close)
        elif clock() - mb.offboard_wall > STUCK_S and all(o.index < mb.index for o in close if o.held):
            # head-on: neither can go on; the higher numbered one flies the rest of its lanes in offboard,
            # through the safety filter, around the other
            steering.stop(mb)
            mb.switched(Role.OFFBOARD)
            if await crew.attempt(mb.link.start_offboard()):
                crew.event("separation_offboard", vehicle=mb.sysid, others=[o.sysid for o in close],
                           detail=f"held {STUCK_S:g} s with no way clear: its lanes go on in offboard")
    for mb in flying:
        if mb.done_since is None and mb.mission_done():
            mb.done_since = clock()
    if not all(mb.done_since is not None and clock() - mb.done_since >= SETTLE_S for mb in flying):
        return False           # PX4 switches to Hold a moment after its last waypoint: offboard comes after
    crew.event("lanes_flown", vehicles=[mb.sysid for mb in flying],
               detail="every mission flown by its autopilot: the fleet goes on in offboard")
    if follower is not None:
        follower.finish()
    for mb in flying:
        steering.stop(mb)
        mb.switched(Role.OFFBOARD)
    await asyncio.gather(*(crew.attempt(mb.link.start_offboard()) for mb in flying))
    return True
