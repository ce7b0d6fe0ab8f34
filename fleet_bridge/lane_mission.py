"""A vehicle's lanes as a mission its autopilot flies itself (plan.execution = "mission"), and the watch the
bridge keeps over such a flight: the same items go to the autopilot and into QGroundControl's .plan."""
from __future__ import annotations

import asyncio
import math

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mission.coverage.paths import PathFollower
from mission.coverage.rows import least_distance
from mission.frames import FieldFrame
from mission.vehicle.px4 import BRAKE_DELAY_S
from mission.vehicle.waypoints import SETTLE_S, acceptance

from .autopilots import Role
from .crew import Crew
from .link import MissionItem, clock
from .steering import Steering

# A pair on missions is taken into offboard while braking can still keep it SEPARATE_M beyond d_ca + margin,
# counting SWITCH_S on at its speed before the offboard setpoints count (a tick, the link's 0.1 s of setpoints
# before the mode switch, its acknowledgement). On the orchard PX4's vehicles 2 and 3 set off in line for
# their first waypoints, 2.0-2.5 m apart, for a moment the one behind a little faster: a fixed 1 m beyond need
# fired at 2.47 m, 0.5 m at 1.74 m (session 22), and both went on in offboard for the rest of their lanes.
SEPARATE_M = 0.25    # m
SWITCH_S = 0.3       # s


def lane_items(way: np.ndarray, frame: FieldFrame, z_c: float, speed: float,
               home: tuple[float, float, float] | None = None, ground_amsl: float | None = None) -> list[MissionItem]:
    """The speed (ground speed, m/s), then a waypoint at z_c above home for each of the lanes' waypoints (or,
    given ``ground_amsl``, z_c above that altitude, as altitudes above sea level: PX4); ``home`` first where
    the autopilot keeps its home as item 0 (ArduPilot)."""
    items = [] if home is None else [MissionItem(mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_FRAME_GLOBAL,
                                                 (0.0, 0.0, 0.0, 0.0), home[0], home[1], home[2])]
    items.append(MissionItem(mav.MAV_CMD_DO_CHANGE_SPEED, mav.MAV_FRAME_MISSION, (1.0, float(speed), -1.0, 0.0)))
    alt_frame, alt = (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, float(z_c)) if ground_amsl is None else \
        (mav.MAV_FRAME_GLOBAL, float(ground_amsl) + float(z_c))
    way = np.asarray(way, dtype=float).reshape(-1, 2)
    for (x, y), radius in zip(way, acceptance(way)):
        lat, lon, _ = frame.to_geodetic(float(x), float(y), 0.0)
        items.append(MissionItem(mav.MAV_CMD_NAV_WAYPOINT, alt_frame, (0.0, float(radius), 0.0, math.nan),
                                 float(lat), float(lon), alt))
    return items


def closing_in(p: np.ndarray, v: np.ndarray, q: np.ndarray, w: np.ndarray, need: float, brake: float) -> bool:
    """Two vehicles at p and q flying v and w close in and, taken into offboard now, would come within ``need``
    + SEPARATE_M of each other: each runs on SWITCH_S + BRAKE_DELAY_S (PX4's run-on into a new mode) at its
    speed, then brakes at ``brake`` m/s2 (both on straight lines: the nearest approach on that segment)."""
    if float((p - q) @ (v - w)) >= 0.0:
        return False

    def stop(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return x + u * (SWITCH_S + BRAKE_DELAY_S + float(np.hypot(*u)) / (2.0 * brake))
    return least_distance(*(p - q), *(stop(p, v) - stop(q, w))) < need + SEPARATE_M


async def watch(crew: Crew, steering: Steering, need: float, brake: float, follower: PathFollower | None) -> None:
    """One coverage tick's watch over the vehicles that fly their lanes as missions. Both of a pair closing in
    that would come within ``need`` + SEPARATE_M of each other braking (at ``brake`` m/s2, after SWITCH_S on)
    go on in offboard: the rest of their lanes flown by the bridge, through the safety filter that keeps them
    apart (PX4's Hold only stops a vehicle, and two held ones drifted to 0.2 m). Once every one still on its
    mission has flown it, they go on in offboard too (the controller's plan marked flown: AACC, or a survey's
    hold)."""
    flying = [mb for mb in crew.flying() if mb.flies is Role.MISSION]
    if not flying:
        return
    for mb in flying:
        if mb.flies is not Role.MISSION:
            continue                      # taken into offboard this tick, with the other of its pair
        for o in crew.flying():
            if o is mb or not closing_in(mb.p, mb.v, o.p, o.v, need, brake):
                continue
            d = float(np.hypot(*(mb.p - o.p)))
            pair = [v for v in (mb, o) if v.flies is Role.MISSION]
            for v in pair:
                steering.stop(v)
                v.switched(Role.OFFBOARD)
            await asyncio.gather(*(crew.attempt(v.link.start_offboard()) for v in pair))
            crew.event("separation_offboard", vehicles=[v.sysid for v in pair], distance=round(d, 2), need=need,
                       detail="closing in: their lanes go on in offboard, through the safety filter")
            break
    flying = [mb for mb in flying if mb.flies is Role.MISSION]
    if not flying:
        return
    for mb in flying:
        if mb.done_since is None and mb.mission_done():
            mb.done_since = clock()
    if not all(mb.done_since is not None and clock() - mb.done_since >= SETTLE_S for mb in flying):
        return                 # PX4 switches to Hold a moment after its last waypoint: offboard comes after
    crew.event("lanes_flown", vehicles=[mb.sysid for mb in flying],
               detail="every mission flown by its autopilot: the fleet goes on in offboard")
    if follower is not None:
        follower.finish()
    for mb in flying:
        steering.stop(mb)
        mb.switched(Role.OFFBOARD)
    await asyncio.gather(*(crew.attempt(mb.link.start_offboard()) for mb in flying))
