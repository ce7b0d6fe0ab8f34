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
from .crew import Crew
from .link import MissionItem
from .steering import Steering

ACCEPT_M = 1.0       # m: a waypoint's acceptance radius (param 2); a lane's end is a turn, reached close to it
SEPARATE_M = 1.0     # m beyond the separation a held vehicle needs before its mission goes on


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


async def watch(crew: Crew, steering: Steering, need: float, follower: PathFollower | None) -> bool:
    """One coverage tick's watch over the vehicles that fly their lanes as missions: one closing in within
    ``need`` of another (the lower numbered keeps going) is held in HOLD until it is ``need`` + SEPARATE_M
    clear, then sent on; once every one has flown its mission they go on in offboard (the controller's plan
    marked flown: AACC, or a survey's hold). True when that switch was made."""
    flying = [mb for mb in crew.flying() if mb.flies is Role.MISSION]
    if not flying:
        return False
    others = crew.flying()
    for mb in flying:
        near = [(o, float(np.hypot(*(mb.p - o.p)))) for o in others if o is not mb]
        if not mb.held:
            closing = [(o, d) for o, d in near if d < need and o.index < mb.index
                       and float((mb.p - o.p) @ (mb.v - o.v)) < 0.0]
            if closing and await crew.attempt(mb.link.hold()):
                mb.switched(Role.MISSION, held=True)
                crew.event("separation_hold", vehicle=mb.sysid, other=closing[0][0].sysid,
                           distance=round(closing[0][1], 2), need=need)
        elif all(d > need + SEPARATE_M for _, d in near) and await crew.attempt(mb.link.start_mission()):
            mb.switched(Role.MISSION)
            crew.event("separation_resume", vehicle=mb.sysid)
    if not all(mb.mission_done() for mb in flying):
        return False
    crew.event("lanes_flown", vehicles=[mb.sysid for mb in flying],
               detail="every mission flown by its autopilot: the fleet goes on in offboard")
    if follower is not None:
        follower.finish()
    for mb in flying:
        steering.stop(mb)
        mb.switched(Role.OFFBOARD)
    await asyncio.gather(*(crew.attempt(mb.link.start_offboard()) for mb in flying))
    return True
