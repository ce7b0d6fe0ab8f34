"""From the ground into coverage: every vehicle's geofence, then each one armed and taken off on its own,
brought to z_c, into offboard, its camera started. A pilot may take any of them on the way."""
from __future__ import annotations

import asyncio

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mission.config import CameraConfig
from mission.coverage.grid import Box

from .autopilots import Role
from .crew import Crew, Member
from .lifecycle import Out, Phase
from .link import LinkError, MissionItem, VehicleState, clock
from .preflight import PreflightError
from .rundir import RunRecorder
from .steering import Steering

FENCE_ATTEMPTS = 3      # uploads (and read-backs) tried per vehicle
FENCE_TOL_DEG = 2e-7     # deg: a fence vertex read back may differ by MISSION_ITEM_INT's rounding (1e-7)


async def fences(crew: Crew, flight_box: Box, required: bool = True) -> None:
    """The flight box (plus fence_margin) as every vehicle's own geofence, uploaded and read back before
    it flies: if the bridge or its link dies, the autopilot still keeps it over the field (GF_ACTION).
    Not ``required`` (rejoining vehicles in the air, whose fence from take-off stays on board), a failure
    is reported and the mission goes on."""
    s = crew.s
    if not s.fence:
        crew.event("warning", text="no autopilot geofence (--no-fence): only the bridge keeps the vehicles "
                                   "inside the field")
        return
    box = flight_box.expanded(s.fence_margin)
    corners = [(box.x0, box.y0), (box.x1, box.y0), (box.x1, box.y1), (box.x0, box.y1)]
    poly = [(float(lat), float(lon)) for lat, lon, _ in (crew.frame.to_geodetic(x, y, 0.0) for x, y in corners)]
    rep: list[dict] = []

    async def one(mb: Member) -> None:
        name = f"vehicle {mb.sysid} geofence"
        for attempt in range(FENCE_ATTEMPTS):       # a transfer lost on a lossy link is tried again
            try:
                await mb.link.upload_fence(poly)
                back = await mb.link.download_fence()
                break
            except LinkError as e:
                if attempt == FENCE_ATTEMPTS - 1:
                    rep.append({"check": name, "ok": False, "detail": f"{e} (fly --no-fence to fly without one)"})
                    return
        err = np.abs(np.array(back) - np.array(poly)).max() if len(back) == len(poly) else np.inf
        rep.append({"check": name, "ok": bool(err <= FENCE_TOL_DEG),
                    "detail": f"{len(poly)} vertices, flight box + {s.fence_margin:g} m; read back "
                              + ("identical" if err <= FENCE_TOL_DEG else f"different: {back}")})
    await asyncio.gather(*(one(mb) for mb in crew.fleet))
    crew.event("fence", polygon=poly, margin=s.fence_margin, report=rep)
    if not all(r["ok"] for r in rep) and required:
        raise PreflightError(rep)


def started(st: VehicleState) -> bool:
    """A take-off under way: PX4 shows its Takeoff mode; ArduCopter stays in GUIDED, its landed state says it."""
    return st.mode == "TAKEOFF" or st.landed_state == mav.MAV_LANDED_STATE_TAKEOFF or st.height > 0.5


async def take_off(crew: Crew, z_c: float) -> bool:
    """Arm and take off each vehicle on its own; wait for each at z_c within its own deadline. False: the
    operator aborted meanwhile."""
    crew.event("arming")

    async def up(mb: Member) -> None:
        """Each vehicle on its own: armed, then told to take off at once (PX4 disarms an armed vehicle
        that has not taken off within COM_DISARM_PRFLT), whatever the others are doing."""
        await crew.retrying(mb, "arm", mb.link.arm, lambda st: st.armed)
        mb.life.to(Phase.ARMED)
        await crew.retrying(mb, "takeoff", lambda: mb.link.takeoff(z_c),
                            started)
        mb.asked()
        mb.life.to(Phase.TAKING_OFF)
    await crew.all(up, what="arm and take off")
    crew.event("takeoff", altitude=z_c)
    timeout = crew.s.takeoff_timeout

    def climbing(mb: Member) -> bool:
        """Still on its way up, within its own deadline from its take-off (one slow vehicle does not
        hold the others' verdicts); those that arrive are at altitude."""
        if mb.life.phase is not Phase.TAKING_OFF:
            return False
        if abs(mb.st.height - z_c) <= crew.s.climb_tolerance:
            mb.life.to(Phase.AT_ALTITUDE)
            return False
        if clock() - mb.mode_wall > timeout:
            crew.drop(mb, Out.NOT_AT_ALTITUDE, f"did not reach z_c in {timeout:g} s (at {mb.st.height:.1f} m)")
            return False
        return True

    def up_or_over() -> bool:
        return crew.aborted.is_set() or not any([climbing(mb) for mb in crew.fleet])
    while not up_or_over():
        # a pilot may take a climbing vehicle: it is theirs at once, not "did not reach z_c"
        await crew.until(lambda: up_or_over() or bool(crew.taken((Role.TAKEOFF,))), timeout)
        for mb in crew.taken((Role.TAKEOFF,)):
            crew.hand_over(mb)
    if crew.aborted.is_set():
        return False
    crew.event("at_altitude", altitudes=[round(mb.st.height, 2) for mb in crew.fleet])
    return True


async def offboard(crew: Crew, steering: Steering) -> None:
    """Into offboard with a stop setpoint streaming (PX4 refuses OFFBOARD before setpoints arrive)."""
    for mb in crew.fleet:
        steering.stop(mb)
        mb.offboard_wall = clock()
    await crew.all(lambda mb: crew.retrying(mb, "offboard", mb.link.start_offboard,
                                            lambda st: st.in_role(Role.OFFBOARD)), what="offboard start")
    for mb in crew.fleet:
        mb.offboard_tries = 1
    crew.event("offboard")


async def upload_missions(crew: Crew, missions: dict[int, list[MissionItem]]) -> None:
    """Each vehicle's lanes as its own mission (plan.execution = "mission"), before it arms: a vehicle that
    will not take it is refused at the gate, not found out in the air."""
    rep: list[dict] = []

    async def one(mb: Member) -> None:
        items = missions[mb.index]
        for attempt in range(FENCE_ATTEMPTS):       # a transfer lost on a lossy link is tried again
            try:
                await mb.link.upload_mission(items)
                break
            except LinkError as e:
                if attempt == FENCE_ATTEMPTS - 1:
                    rep.append({"check": f"vehicle {mb.sysid} mission", "ok": False, "detail": str(e)})
                    return
        mb.mission_count = len(items)
        mb.st.mission_reached, mb.st.mission_complete = -1, False     # a former mission's progress says nothing
        rep.append({"check": f"vehicle {mb.sysid} mission", "ok": True,
                    "detail": f"{len(items)} items: its lanes, flown by its autopilot"})
    await asyncio.gather(*(one(mb) for mb in crew.fleet if mb.index in missions))
    crew.event("mission_upload", report=rep)
    if not all(r["ok"] for r in rep):
        raise PreflightError(rep)


async def into_missions(crew: Crew) -> None:
    """Each vehicle into its autopilot's mission mode: it flies its lanes itself; the bridge watches."""
    for mb in crew.fleet:
        mb.flies, mb.offboard_wall = Role.MISSION, clock()
    await crew.all(lambda mb: crew.retrying(mb, "mission", mb.link.start_mission,
                                            lambda st: st.in_role(Role.MISSION)), what="mission start")
    for mb in crew.fleet:
        mb.offboard_tries = 1
    crew.event("mission_start")


async def cameras_on(crew: Crew, cam: CameraConfig | None, rec: RunRecorder) -> None:
    """Each vehicle's camera shoots at the mission's interval; one without a camera gets the virtual one."""
    if cam is None:
        return

    async def start(mb: Member) -> None:
        try:
            if cam.distance_m is not None:       # the autopilot triggers its camera by distance, as PX4 does
                await mb.link.trigger_distance(cam.distance_m)
            else:
                await mb.link.start_capture(cam.interval_s or 1.0)
            mb.camera = True
            rec.real_camera.add(mb.index + 1)     # its photos come from the camera, not the virtual one
            crew.event("camera_start", vehicle=mb.sysid, interval_s=cam.interval_s, distance_m=cam.distance_m)
        except LinkError as e:
            crew.event("camera_virtual", vehicle=mb.sysid,
                       reason=f"{e}: photos from the virtual camera at the reported positions")
    await asyncio.gather(*(start(mb) for mb in crew.fleet if mb.active))
