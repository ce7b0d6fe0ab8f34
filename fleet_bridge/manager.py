"""The asyncio mission manager: preflight, take off, hold z_c, fly the coverage QP, bring everyone home.

The loop is paced by the reference vehicle's position reports (requested at
20 Hz of vehicle time), psi integrates over the vehicles' own timestamps, and
each drone's exposure follows its true height (mission.sensing.exposure),
so the same code is right for a real flight and for an emulator running
faster than real time. Every decision and fault goes to events.jsonl.
"""
from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mission.config import FlightConfig
from mission.controller import CoverageController, safety_filter
from mission.errors import FleetBridgeError
from mission.frames import FieldFrame, geodetic_to_enu
from mission.scenario import Scenario
from mission.sensing import exposure, lowest_for
from mission.sorties import SortiePlan
from mission.step import CoverageStep, TickRecord

from . import preflight
from .lifecycle import ESCAPES, Lifecycle, Out, Outcome, Phase, outcome
from .link import TIME_JUMP_S, LinkError, Target, VehicleLink, VehicleState, clock, euler_deg, mavlink_text
from .rundir import RunRecorder

if TYPE_CHECKING:
    from .live import LiveState
    from .mqtt import Telemetry

WAKE_S = 0.5       # s: waits on vehicle messages also wake this often (a silent fleet sends none)
TRUST_REPORT_S = 5.0   # s between reports of dropped or disbelieved messages, per vehicle
PILOT_MODES = ("POSCTL", "ALTCTL", "MANUAL", "STABILIZED", "ACRO")   # modes only an RC pilot flies
TAKEOFF_MODES = ("TAKEOFF", "HOLD", "READY")   # what PX4 shows from arming to hovering at the take-off altitude
OFFBOARD_CONFIRM_S = 3.0   # s for a vehicle to report OFFBOARD after the request (heartbeats are 1 Hz) ...
OFFBOARD_TRIES = 3         # ... requests before it is given up (PX4 SITL left one in HOLD after the first, 1 in 3)
STEP_DEADLINE_S = 15.0     # s per vehicle for arming, take-off or offboard to be accepted, tried again meanwhile:
RETRY_BACKOFF_S = (0.5, 1.0, 2.0, 4.0)   # PX4 answers TEMPORARILY_REJECTED until its checks pass
GPS_LOST_S = 1.0   # s without a 3-D fix before a vehicle's positions are no longer flown on
ACK_GRACE = 3.0    # s: how long a command without acknowledgement may take to show in telemetry


STOP_SPEED = 0.5        # m/s: at the end, vehicles slow below this in offboard before they land ...
STOP_WAIT_S = 5.0       # ... waiting at most this long
FENCE_ATTEMPTS = 3      # uploads (and read-backs) tried per vehicle
FENCE_TOL_DEG = 2e-7     # deg: a fence vertex read back may differ by MISSION_ITEM_INT's rounding (1e-7)
FAILSAFE_TEXT_S = 5.0    # s: the autopilot's warnings this recent name the failsafe that took a vehicle
POSITION_GAIN = 1.0      # 1/s: the autopilot's position loop on a trajectory setpoint (PX4 MPC_XY_P 0.95, the
                         # emulator 1.0; the larger bounds the speed for both)
HOLD_WAIT_S = 24 * 3600.0   # s: an operator's hold lasts until they land or return the fleet (or a pilot does)


class PreflightError(FleetBridgeError):
    def __init__(self, report: list[dict]):
        self.report = report
        bad = [r for r in report if not r["ok"]]
        super().__init__("preflight refused: " + "; ".join(f"{r['check']}: {r['detail']}" for r in bad))


@dataclass
class Member:
    """One vehicle of the fleet, as the mission sees it."""

    index: int
    link: VehicleLink
    life: Lifecycle = field(default_factory=Lifecycle)
    offboard_wall: float = 0.0          # clock() when offboard was last (re)started: older heartbeats say nothing
    offboard_tries: int = 0             # offboard requests so far
    mode_wall: float = 0.0              # clock() of the bridge's last mode request (take-off, land, return)
    seen_untrusted: int = 0             # dropped messages already reported ...
    seen_rejected: int = 0              # ... and positions not believed
    seen_stream_faults: int = 0         # ... and setpoint sends that failed
    trust_wall: float = -1e9            # when those were last reported (rate limit)
    camera: bool = False                # its camera component shoots (else the virtual camera stands in)
    params: dict[str, float] = field(default_factory=dict)   # the settings preflight read
    p: np.ndarray = field(default_factory=lambda: np.zeros(2))
    z: float = 0.0
    v: np.ndarray = field(default_factory=lambda: np.zeros(2))
    ref: np.ndarray | None = None       # field xy of its trajectory reference (trajectory setpoints)
    to_local: tuple | None = None       # (home it was made for, offset, matrix): field xy -> its local NE

    @property
    def active(self) -> bool:
        """Flown by the mission (lifecycle.FLYING)."""
        return self.life.active

    @property
    def handed_over(self) -> bool:
        """A pilot or the autopilot's failsafe has it: never commanded again."""
        return self.life.handed_over


class MissionManager:
    def __init__(self, sc: Scenario, links: list[VehicleLink], frame: FieldFrame, recorder: RunRecorder,
                 settings: FlightConfig | None = None):
        self.sc = sc
        self.m = sc.mission
        self.fleet = [Member(i, link) for i, link in enumerate(links)]
        for mb in self.fleet:
            mb.life.on_change = self._phase_event(mb)
        self.frame = frame
        self.rec = recorder
        self.s = settings or self.m.flight
        self.time_limit = self.s.time_limit if self.s.time_limit is not None else self.m.run.duration
        self._abort = asyncio.Event()
        self._changed = asyncio.Event()       # any vehicle reported anything
        for mb in self.fleet:
            mb.link.state.listeners.add(self._changed.set)
        self._controllers: dict[tuple[int, ...], CoverageController] = {}
        self._step: CoverageStep | None = None
        self._last_tick_wall: float | None = None
        self._last_tick_gap = 0.0               # clock() between the last two ticks: the bridge's own stalls
        self.t0: float | None = None            # the first reference's vehicle time at the coverage start
        self._t0s: dict[int, float] = {}        # every vehicle's own time then: PX4 instances' clocks differ
        self.inject_fault_at: float | None = None     # tests: a controller fault at this mission time
        self.ticks = 0
        self.telemetry: Telemetry | None = None       # live MQTT telemetry when a broker is set
        self.live: LiveState | None = None            # the operator's web view and status line
        self._end_action: str | None = None           # the operator's hold / return / land, over flight.on_end
        self._next_action = asyncio.Event()           # the operator spoke again (after a hold)
        self.accept_risk = True                       # risky autopilot settings warn (the fly command refuses)
        self.set_params = False                       # risky settings are written with the recommended values
        self.t_offset = 0.0                           # mission time already flown (a resumed mission)
        self.resuming = False
        self.sortie = 1                               # which battery load of the mission this is (fly --continue)
        self.plan: SortiePlan | None = None           # the sorties the batteries allow (preflight)
        self._sortie_over = False                     # this sortie's coverage time ran out before the mission's
        self._no_vehicles = False                     # the coverage ended because no vehicle was left to fly it

    # -- events --------------------------------------------------------------
    def _phase_event(self, mb: Member) -> Callable[[Phase, Phase, str], None]:
        def said(old: Phase, new: Phase, why: str) -> None:
            extra = {"reason": why} if why else {}
            self.event("phase", vehicle=mb.link.state.sysid, phase=new.value, was=old.value, **extra)
            if new in ESCAPES:
                self.event("vehicle_out", vehicle=mb.link.state.sysid, phase=new.value, reason=why)
        return said

    def event(self, kind: str, **f) -> None:
        t = None
        ref = self._reference()
        if ref is not None and ref.link.state.t is not None and self._t0s:
            t = round(self.t_offset + self._elapsed(ref), 3)
        self.rec.event(kind, t=t, **f)

    def _elapsed(self, mb: Member, vehicle_t: float | None = None) -> float:
        """Coverage time of one of the vehicle's time stamps (its last report's by default), on its own clock:
        vehicles boot at different times, so the reference may change without the mission's time jumping."""
        t = mb.link.state.t if vehicle_t is None else vehicle_t
        assert t is not None and self.t0 is not None
        return t - self._t0s.get(mb.index, self.t0)

    def abort(self, why: str = "operator abort") -> None:
        if not self._abort.is_set():
            self.event("abort", reason=why)
            self._abort.set()
            self._changed.set()
        elif self._end_action == "hold":      # a signal while the fleet holds: end as configured
            self._end_action = self.s.on_end
            self._next_action.set()

    async def operator(self, action: str) -> str:
        """The operator's fleet-wide command (web view): hold, rtl or land. The mission ends with it; after
        a hold the fleet hovers in HOLD until the operator lands or returns it (or a pilot takes over)."""
        end = {"hold": "hold", "rtl": "return", "land": "land"}[action]
        armed = sum(mb.link.state.armed for mb in self.fleet if not mb.handed_over)
        self.event("operator_command", action=action, vehicles=armed)
        self._end_action = end
        self._next_action.set()
        self.abort(f"operator: {action} all")
        return f"{action} all: {armed} armed vehicle(s)"

    def vehicle_reports(self) -> list[dict]:
        """Every vehicle as the operator sees it (field frame position, mode, battery)."""
        out = []
        for mb in self.fleet:
            st = mb.link.state
            if st.lat is not None:
                self._read(mb)
            out.append({"sysid": st.sysid, "lat": st.lat, "lon": st.lon, "alt_rel": st.height,
                        "x": mb.p[0] if st.lat is not None else None, "y": mb.p[1] if st.lat is not None else None,
                        "vx": mb.v[0], "vy": mb.v[1], "mode": st.mode, "armed": st.armed, "battery": st.battery,
                        "active": mb.active, "phase": mb.life.phase.value})
        return out

    async def _until(self, cond: Callable[[], bool], timeout: float) -> bool:
        """Wait until cond() holds, re-checked at every vehicle message (and every WAKE_S); False on timeout."""
        try:
            async with asyncio.timeout(timeout):
                while not cond():
                    self._changed.clear()
                    try:
                        async with asyncio.timeout(WAKE_S):
                            await self._changed.wait()
                    except TimeoutError:
                        pass
            return True
        except TimeoutError:
            return cond()

    # -- positions -------------------------------------------------------------
    def _read(self, mb: Member) -> None:
        st = mb.link.state
        xyz = self.frame.to_field(st.lat, st.lon, st.alt_amsl)
        mb.p = xyz[:2].copy()
        mb.z = st.height
        mb.v = self.frame.velocity_from_ned(np.array([st.vel_ned[:2]]))[0]

    def _reference(self) -> Member | None:
        return next((mb for mb in self.fleet if mb.active), None)

    # -- preflight -------------------------------------------------------------
    async def preflight(self) -> list[dict]:
        """The gate's report (fleet_bridge.preflight judges; this gathers what it judges)."""
        # lossy or slow links: give every vehicle's telemetry a moment to arrive before judging it
        await self._until(lambda: all(preflight.heard(mb.link.state, self.resuming) for mb in self.fleet),
                          self.s.preflight_wait)
        m = self.m
        for mb in self.fleet:
            if mb.link.state.t is not None:
                self._read(mb)
        need = m.controller.d_ca + self.s.collision_margin          # what the flight's safety filter keeps
        rep = preflight.fleet_rows(m.fleet.n, [mb.link.state.sysid for mb in self.fleet],
                                   np.array([mb.p for mb in self.fleet]), need,
                                   f"d_ca {m.controller.d_ca:g} m + collision_margin {self.s.collision_margin:g} m")
        for mb in self.fleet:
            rep += preflight.vehicle_rows(mb.link.state, mb.p, self.sc.flight_box, self.s.battery_min, self.resuming,
                                          self.s.preflight_wait)
            rep += await self._settings(mb)
        self.plan = preflight.sortie_plan([mb.link.state for mb in self.fleet], self.fleet[0].params,
                                          m.fleet.battery_minutes, self.s.battery_home, self.sc.flight_box,
                                          m.fleet.u_max, m.fleet.z_c, self.s.on_end == "return",
                                          self.time_limit - self.t_offset)
        rep.append(preflight.sortie_row(self.plan, self.s.battery_home))
        self.rec.event("preflight", report=rep)
        return rep

    async def _settings(self, mb: Member) -> list[dict]:
        """The autopilot settings that decide what a lost or fleeing vehicle does, read (and with set_params a
        risky one written with the recommended value and read back). A risky value fails its check unless the
        operator accepted the risk (fly --accept-risk); it is reported either way."""
        sysid, u_max, rows = mb.link.state.sysid, self.m.fleet.u_max, []
        for st in preflight.SETTINGS:
            try:
                val = await mb.link.get_param(st.name, st.integer)
                was = None
                if self.set_params and st.risk and st.fix and st.risk(val, u_max):
                    was, want = val, st.fix(val, u_max)
                    await mb.link.set_param(st.name, want, st.integer)
                    val = await mb.link.get_param(st.name, st.integer)
                    self.event("param_set", vehicle=sysid, name=st.name, was=was, value=val, wanted=want)
            except LinkError as e:
                rows.append(preflight.row(f"vehicle {sysid} {st.name}", False, str(e)))
                continue
            mb.params[st.name] = val
            rows.append(preflight.setting_row(sysid, st, val, u_max, self.accept_risk, was))
        return rows

    # -- the mission --------------------------------------------------------------
    async def judge(self) -> list[dict]:
        """The preflight gate: its report, or PreflightError when a check fails."""
        rep = await self.preflight()
        if not all(r["ok"] for r in rep):
            raise PreflightError(rep)
        for mb in self.fleet:         # what the gate judged is heard and passed: ready
            mb.life.to(Phase.READY)
        return rep

    async def run(self, judged: bool = False) -> dict:
        """Fly the mission; ``judged``: the preflight gate has passed already (judge)."""
        if not judged:
            await self.judge()
        rejoin = self.resuming and all(mb.link.state.armed and not mb.link.state.landed for mb in self.fleet)
        try:
            await self._fences(required=not rejoin)
            if rejoin:
                for mb in self.fleet:
                    mb.life.to(Phase.AT_ALTITUDE, "resuming in the air")
                await self._rejoin()
            else:
                await self._take_off()
            await self._cover()
        finally:
            await self._come_home()
        outcome = self.outcome()
        sorties = {} if self.plan is None else {"sorties_planned": self._sorties_planned()}
        # where each vehicle ended, and why: whose hands it is in (a pilot's, its failsafe's) or why it left
        vehicles = {str(mb.link.state.sysid): {"phase": mb.life.phase.value, "why": mb.life.why,
                                               **({"out": mb.life.out.value} if mb.life.out else {})}
                    for mb in self.fleet}
        return self.rec.close(completed=outcome is Outcome.COMPLETED, outcome=outcome.value, sortie=self.sortie,
                              vehicles=vehicles,
                              **sorties)

    def _sorties_planned(self) -> int:
        """The run's sorties: those flown before this one and what this one's plan still needs."""
        assert self.plan is not None
        return self.sortie - 1 + self.plan.sorties

    def outcome(self) -> Outcome:
        """From the vehicles' final phases (lifecycle.outcome)."""
        return outcome([mb.life for mb in self.fleet], self._abort.is_set(), not self._no_vehicles,
                       self._sortie_over)

    async def _all(self, fn: Callable[[Member], Awaitable[None]], members: list[Member] | None = None,
                   what: str = "") -> None:
        members = [mb for mb in (members or self.fleet) if mb.active]
        res = await asyncio.gather(*(fn(mb) for mb in members), return_exceptions=True)
        for mb, r in zip(members, res):
            if isinstance(r, Exception):
                self._drop(mb, Out.REFUSED, f"{what}: {r}")

    async def _confirmed(self, mb: Member, what: str, command: Awaitable[None],
                         done: Callable[[VehicleState], bool]) -> None:
        """A command whose acknowledgement may be lost on a lossy link: believe the vehicle's own telemetry."""
        try:
            await command
        except LinkError:
            if not await self._until(lambda: done(mb.link.state), ACK_GRACE):
                raise
            self.event("ack_lost", vehicle=mb.link.state.sysid, command=what,
                       detail="no acknowledgement, but the vehicle reports it done")

    async def _retrying(self, mb: Member, what: str, command: Callable[[], Awaitable[None]],
                        done: Callable[[VehicleState], bool]) -> None:
        """A step tried again with backoff until the vehicle takes it or STEP_DEADLINE_S runs out (an autopilot
        that is not ready yet refuses for a while); never once a pilot or the operator's abort has it. Events
        say how many tries it took."""
        end = clock() + STEP_DEADLINE_S
        for tries in range(1, 1000):
            try:
                await self._confirmed(mb, what, command(), done)
            except LinkError as e:
                wait = RETRY_BACKOFF_S[min(tries, len(RETRY_BACKOFF_S)) - 1]
                if mb.handed_over or self._abort.is_set() or clock() + wait > end:
                    raise
                self.event("retry", vehicle=mb.link.state.sysid, step=what, attempt=tries, error=str(e))
                await asyncio.sleep(wait)
                continue
            if tries > 1:
                self.event("step_done", vehicle=mb.link.state.sysid, step=what, tries=tries)
            return

    @staticmethod
    def _lost(mb: Member) -> bool:
        return mb.life.phase is Phase.LOST

    def _drop(self, mb: Member, out: Out | None, why: str) -> None:
        """The bridge gives up on a vehicle it flies (``out`` None: it fell silent)."""
        if mb.active:
            mb.life.to(Phase.LOST if out is None else Phase.OUT, why, out)

    async def _fences(self, required: bool = True) -> None:
        """The flight box (plus fence_margin) as every vehicle's own geofence, uploaded and read back before
        it flies: if the bridge or its link dies, the autopilot still keeps it over the field (GF_ACTION).
        Not ``required`` (rejoining vehicles in the air, whose fence from take-off stays on board), a failure
        is reported and the mission goes on."""
        if not self.s.fence:
            self.event("warning", text="no autopilot geofence (--no-fence): only the bridge keeps the vehicles "
                                       "inside the field")
            return
        box = self.sc.flight_box.expanded(self.s.fence_margin)
        corners = [(box.x0, box.y0), (box.x1, box.y0), (box.x1, box.y1), (box.x0, box.y1)]
        poly = [(float(lat), float(lon)) for lat, lon, _ in (self.frame.to_geodetic(x, y, 0.0) for x, y in corners)]
        rep: list[dict] = []

        async def one(mb: Member) -> None:
            name = f"vehicle {mb.link.state.sysid} geofence"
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
                        "detail": f"{len(poly)} vertices, flight box + {self.s.fence_margin:g} m; read back "
                                  + ("identical" if err <= FENCE_TOL_DEG else f"different: {back}")})
        await asyncio.gather(*(one(mb) for mb in self.fleet))
        self.event("fence", polygon=poly, margin=self.s.fence_margin, report=rep)
        if not all(r["ok"] for r in rep) and required:
            raise PreflightError(rep)

    async def _take_off(self) -> None:
        z_c = self.m.fleet.z_c
        self.event("arming")
        async def up(mb: Member) -> None:
            """Each vehicle on its own: armed, then told to take off at once (PX4 disarms an armed vehicle
            that has not taken off within COM_DISARM_PRFLT), whatever the others are doing."""
            await self._retrying(mb, "arm", mb.link.arm, lambda st: st.armed)
            mb.life.to(Phase.ARMED)
            await self._retrying(mb, "takeoff", lambda: mb.link.takeoff(z_c),
                                 lambda st: st.mode == "TAKEOFF" or st.height > 0.5)
            mb.mode_wall = clock()
            mb.life.to(Phase.TAKING_OFF)
        await self._all(up, what="arm and take off")
        self.event("takeoff", altitude=z_c)

        def climbing(mb: Member) -> bool:
            """Still on its way up, within its own deadline from its take-off (one slow vehicle does not
            hold the others' verdicts); those that arrive are at altitude."""
            if mb.life.phase is not Phase.TAKING_OFF:
                return False
            if abs(mb.link.state.height - z_c) <= self.s.climb_tolerance:
                mb.life.to(Phase.AT_ALTITUDE)
                return False
            if clock() - mb.mode_wall > self.s.takeoff_timeout:
                self._drop(mb, Out.NOT_AT_ALTITUDE, f"did not reach z_c in {self.s.takeoff_timeout:g} s (at "
                                                    f"{mb.link.state.height:.1f} m)")
                return False
            return True

        def up_or_over() -> bool:
            return self._abort.is_set() or not any([climbing(mb) for mb in self.fleet])
        while not up_or_over():
            # a pilot may take a climbing vehicle: it is theirs at once, not "did not reach z_c"
            await self._until(lambda: up_or_over() or bool(self._taken(TAKEOFF_MODES)), self.s.takeoff_timeout)
            for mb in self._taken(TAKEOFF_MODES):
                self._hand_over(mb)
        if self._abort.is_set():
            return
        self.event("at_altitude", altitudes=[round(mb.link.state.height, 2) for mb in self.fleet])
        await self._offboard()

    async def _offboard(self) -> None:
        for mb in self.fleet:
            self._stop(mb)
            mb.offboard_wall = clock()
        await self._all(lambda mb: self._retrying(mb, "offboard", mb.link.start_offboard,
                                                  lambda st: st.mode == "OFFBOARD"), what="offboard start")
        for mb in self.fleet:
            mb.offboard_tries = 1
        self.event("offboard")
        await self._cameras_on()

    async def _cameras_on(self) -> None:
        """Each vehicle's camera shoots at the mission's interval; one without a camera gets the virtual one."""
        cam = self.m.camera
        if cam is None:
            return
        async def start(mb: Member) -> None:
            try:
                if cam.distance_m is not None:       # the autopilot triggers its camera by distance, as PX4 does
                    await mb.link.trigger_distance(cam.distance_m)
                else:
                    await mb.link.start_capture(cam.interval_s or 1.0)
                mb.camera = True
                self.rec.real_camera.add(mb.index + 1)     # its photos come from the camera, not the virtual one
                self.event("camera_start", vehicle=mb.link.state.sysid, interval_s=cam.interval_s,
                           distance_m=cam.distance_m)
            except LinkError as e:
                self.event("camera_virtual", vehicle=mb.link.state.sysid,
                           reason=f"{e}: photos from the virtual camera at the reported positions")
        await asyncio.gather(*(start(mb) for mb in self.fleet if mb.active))

    async def _cameras_off(self) -> None:
        by_distance = self.m.camera is not None and self.m.camera.distance_m is not None
        await asyncio.gather(*(self._try(mb.link.trigger_distance(0.0) if by_distance else mb.link.stop_capture())
                               for mb in self.fleet if mb.camera and not self._lost(mb)))
        self._take_captures()

    def _take_captures(self) -> None:
        """Photos the cameras announced since the last tick: their poses into images.csv."""
        for mb in self.fleet:
            caps = mb.link.state.captures
            while caps:
                f = caps.popleft()
                if not self._t0s:
                    continue                    # before the coverage started: not the mission's photos
                yaw, pitch, roll = euler_deg(f["q"])
                self.rec.capture(mb.index + 1, int(f["image_index"]) + 1,
                                 self.t_offset + self._elapsed(mb, f["time_boot_ms"] / 1000.0), f["lat"] * 1e-7,
                                 f["lon"] * 1e-7, f["alt"] / 1000.0, yaw, pitch, roll, mavlink_text(f["file_url"]))

    async def _rejoin(self) -> None:
        """Resume with the vehicles still in the air (their failsafe holds them): back to z_c, offboard."""
        self.event("rejoin", altitudes=[round(mb.link.state.height, 2) for mb in self.fleet],
                   modes=[mb.link.state.mode for mb in self.fleet])
        await self._offboard()

    def _controller(self, alive: tuple[int, ...]) -> CoverageController:
        """The controller for the vehicles still in the partition (rebuilt when one leaves); the others are
        its obstacles while they may be in the air."""
        if alive not in self._controllers:
            self._controllers[alive] = safety_filter(self.m, self.sc.flight_box, len(alive),
                                                     self.sc.controller.nominal, self.s,
                                                     obstacles=len(self.fleet) - len(alive))
        c = self._controllers[alive]
        # the lane plan (this step's) is the whole fleet's: with a vehicle gone the others go on with AACC
        whole = len(alive) == len(self.fleet)
        c.plan = self.sc.controller.plan if whole else None
        c.hold_after_plan = whole and self.sc.controller.hold_after_plan
        if c.n_obstacles:
            c.set_obstacles(*self._obstacles())
        return c

    def _obstacles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vehicles out of the partition that may be airborne: where they are (or were last seen) and how far
        to keep from them. A silent one's clearance grows with the drift it may have had since."""
        base = self.m.controller.d_ca + self.s.collision_margin
        cap = max(base, self.s.obstacle_radius_max)
        pos, rad, rate = [], [], []
        now = clock()
        for mb in self.fleet:
            st = mb.link.state
            if mb.active or st.lat is None or (st.landed and not st.armed):
                continue
            age = now - st.position_wall
            if age < self.s.silent_after:
                self._read(mb)                  # still reporting (a pilot flies it, it returns home): live
                grow = 0.0
            else:
                grow = self.s.obstacle_drift * age
            pos.append(mb.p.copy())
            rad.append(min(base + grow, cap))
            rate.append(self.s.obstacle_drift if grow and base + grow < cap else 0.0)
        return np.array(pos).reshape(-1, 2), np.array(rad), np.array(rate)

    def _setpoints(self, members: list[Member], u: np.ndarray, dt: float) -> None:
        """The filtered velocities out. Trajectory setpoints carry each vehicle's reference forward by its
        velocity, so the reference only ever goes where the safety filter sent it, kept within ``leash`` of
        where the vehicle will be; the autopilot's position loop closes the lag and holds z_c itself."""
        ne = self.frame.velocity_to_ned(u)
        for mb, uf, (vn, ve) in zip(members, u, ne):
            local = self._local(mb)
            if local is None:
                vd = -float(np.clip(self.s.z_gain * (self.m.fleet.z_c - mb.link.state.height), -self.s.vz_max,
                                    self.s.vz_max))
                mb.link.set_velocity(vn, ve, vd)
                continue
            # where the vehicle is now: its report carried on over the report's age
            anchor = mb.p + mb.v * max(0.0, clock() - mb.link.state.position_wall)
            mb.ref = anchor + self._lead((anchor if mb.ref is None else mb.ref) + uf * dt - anchor, uf)
            mb.link.set_target(Target((float(vn), float(ve), 0.0), local(mb.ref)))

    def _lead(self, lead: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The reference's lead on the vehicle, cut to ``leash`` and so that the autopilot's velocity setpoint
        (u fed forward plus POSITION_GAIN times the lead) stays within u_max."""
        d = float(np.hypot(*lead))
        if d > self.s.leash:
            lead = lead * (self.s.leash / d)
        k = POSITION_GAIN * lead
        kk, uk, room = float(k @ k), float(u @ k), self.m.fleet.u_max ** 2 - float(u @ u)
        if kk > 0.0 and float((u + k) @ (u + k)) > self.m.fleet.u_max ** 2:
            lead = lead * max(0.0, (-uk + np.sqrt(max(uk * uk + kk * room, 0.0))) / kk)
        return lead

    def _local(self, mb: Member) -> Callable[[np.ndarray], tuple[float, float, float]] | None:
        """Field xy -> the vehicle's own local NED position at z_c, for trajectory setpoints (None: velocity
        setpoints, by choice or while the vehicle has not said where home is in its local frame)."""
        st = mb.link.state
        if self.s.setpoint != "trajectory" or st.home is None or st.home_local is None:
            return None
        if mb.to_local is None or mb.to_local[0] != (st.home, st.home_local):
            # the field and the vehicle's local frame are tangent planes metres apart: one affine map (mm over
            # a kilometre), from three points through the geodetic frame
            pts = np.array([(0.0, 0.0), (100.0, 0.0), (0.0, 100.0)])
            geo = [self.frame.to_geodetic(x, y, 0.0) for x, y in pts]
            en = np.array([geodetic_to_enu(lat, lon, alt, st.home)[:2] for lat, lon, alt in geo])
            ne = en[:, ::-1] + np.array(st.home_local[:2])
            mb.to_local = ((st.home, st.home_local), ne[0], (ne[1:] - ne[0]).T / 100.0)
        _, b, A = mb.to_local
        z_sp = st.home_local[2] + st.z_resets - self.m.fleet.z_c

        def to_local(xy: np.ndarray) -> tuple[float, float, float]:
            n, e = b + A @ xy
            return float(n), float(e), z_sp
        return to_local

    def _stop(self, mb: Member) -> None:
        """Brake to a stop: at the point where braking at brake_decel ends (trajectory), or zero velocity."""
        local = self._local(mb)
        if local is None:
            mb.link.set_velocity(0.0, 0.0, 0.0)
            return
        self._read(mb)
        speed = float(np.hypot(*mb.v))
        mb.ref = mb.p + mb.v * speed / (2.0 * self.s.brake_decel)
        mb.link.set_target(Target((0.0, 0.0, 0.0), local(mb.ref)))

    def _hold_all(self, why: str) -> None:
        for mb in self.fleet:
            if mb.active:
                self._stop(mb)
        self.event("hold", reason=why)

    async def _cover(self) -> None:
        """The coverage loop: one step per position report of the reference vehicle, until an end test."""
        if self._abort.is_set():
            return
        ref = self._reference()
        if ref is None or ref.link.state.t is None:
            return
        self.t0 = ref.link.state.t
        self._t0s = {mb.index: mb.link.state.t for mb in self.fleet if mb.link.state.t is not None}
        self.event("coverage_start", vehicle_time=self.t0, reference=ref.link.state.sysid)
        self._step = self.sc.step()
        t_prev = 0.0
        while not self._abort.is_set():
            t_now = await self._next_report()
            if t_now is None:
                self.event("no_vehicles")
                self._no_vehicles = True
                return
            if t_now <= t_prev:
                continue
            members = [mb for mb in self.fleet if mb.active]
            now = clock()
            self._last_tick_gap = 0.0 if self._last_tick_wall is None else now - self._last_tick_wall
            self._last_tick_wall = now
            rec = self._tick(members, self.t_offset + t_now, t_now - t_prev)
            t_prev = t_now
            if rec is None:
                return
            self.ticks += 1
            await self._faults(members)
            if self._finished(t_now):
                return

    async def _next_report(self) -> float | None:
        """Wait (at most a second) for the reference vehicle's next position; drop the silent ones.

        Returns the coverage time of the reference's last report, or None when no vehicle is left.
        """
        ref = self._reference()
        if ref is None:
            return None
        ref.link.state.updated.clear()
        try:
            async with asyncio.timeout(1.0):
                await ref.link.state.updated.wait()
        except TimeoutError:
            pass
        now = clock()
        silent = [mb for mb in self.fleet if mb.active and now - mb.link.state.position_wall > self.s.silent_after]
        for mb in silent:
            self._drop(mb, None, "silent: no position reports")
        # told to land all at once: a lost fleet ends in one command timeout, not one per vehicle in turn
        await asyncio.gather(*(self._try(mb.link.land()) for mb in silent))
        ref = self._reference()
        return None if ref is None or ref.link.state.t is None else self._elapsed(ref)

    def _tick(self, members: list[Member], t: float, dt: float) -> TickRecord | None:
        """One coverage step on the members' reported positions; setpoints out; recorded. None: stop."""
        assert self._step is not None
        box = self.sc.flight_box
        for mb in members:
            self._read(mb)
        P = np.array([mb.p for mb in members])
        V = np.array([mb.v for mb in members])
        # the command takes effect after the link latency and the vehicle's velocity lag
        ahead = np.clip(P + self.s.lookahead * V, [box.x0, box.y0], [box.x1, box.y1])
        obs = exposure(np.array([mb.z for mb in members]), self.m.fleet.z_c, self.m.sensing.sigma,
                       lowest_for(self.m))
        c0 = time.perf_counter()
        try:
            if self.inject_fault_at is not None and t - self.t_offset >= self.inject_fault_at:
                self.inject_fault_at = None
                raise RuntimeError("injected controller fault")
            rec = self._step(t, dt, P, V, steer=ahead, observing=obs,
                             planner=self._controller(tuple(mb.index for mb in members)))
        except Exception as e:
            self._hold_all(f"controller fault: {e!r}")
            self.event("controller_fault", error=repr(e))
            return None
        compute = time.perf_counter() - c0
        if compute > self.s.tick_budget:
            self._hold_all("tick overrun")
            self.event("tick_overrun", compute_s=compute)
            return None
        self._setpoints(members, rec.cmd.u, dt)
        z = np.full(len(self.fleet), np.nan)
        index = [mb.index for mb in members]
        z[index] = [mb.z for mb in members]
        # vehicles out of the partition are NaN: they no longer take part in the mission
        full = rec.expanded(index, len(self.fleet))
        self.rec.record(full, z=z)
        self._take_captures()
        if self.telemetry is not None:
            self._publish(full)
        if self.live is not None:
            imp = self.sc.state
            self.live.coverage(full.t, imp.J, imp.J0)
            self.live.psi(full.t, self.sc.grid, imp.psi, float(imp.psi0.max()))
        return rec

    def _finished(self, t_now: float) -> bool:
        st = self.sc.state
        if self.s.end_fraction * st.J0 >= st.J:
            self.event("coverage_done", J_fraction=st.J / st.J0)
            return True
        if self.t_offset + t_now >= self.time_limit:
            self.event("time_limit", J_fraction=st.J / st.J0)
            return True
        if self.plan is not None and self.plan.sorties > 1 and t_now >= self.plan.per_sortie_s:
            self._sortie_over = True
            self.event("sortie_end", sortie=self.sortie, sorties=self._sorties_planned(),
                       J_fraction=st.J / st.J0, detail="the batteries' coverage time is flown: everyone lands; swap "
                       "the batteries, then fleet-bridge fly --continue RUN_DIR")
            return True
        return False

    def _publish(self, rec: TickRecord) -> None:
        vehicles = self.vehicle_reports()
        imp, cmd, v = self.sc.state, rec.cmd, rec.v
        assert self.telemetry is not None
        self.telemetry.tick(rec.t, imp.J, imp.J0, vehicles, cmd.I, cmd.h, cmd.slack, np.hypot(v[:, 0], v[:, 1]))
        self.telemetry.psi(rec.t, self.sc.grid, imp.psi, float(imp.psi0.max()))

    def _trust(self, mb: Member) -> None:
        """Report, at most every TRUST_REPORT_S per vehicle, messages and positions that were not believed and
        setpoints that could not be sent."""
        ln, st = mb.link, mb.link.state
        new = (ln.untrusted - mb.seen_untrusted, st.rejected_positions - mb.seen_rejected,
               ln.stream_faults - mb.seen_stream_faults)
        if any(new) and clock() - mb.trust_wall >= TRUST_REPORT_S:
            if new[0]:
                self.event("untrusted_sender", vehicle=st.sysid, dropped=new[0], total=ln.untrusted,
                           detail="messages claiming this vehicle from another address")
            if new[1]:
                self.event("position_rejected", vehicle=st.sysid, rejected=new[1], total=st.rejected_positions,
                           detail=f"vehicle time jumped more than {TIME_JUMP_S} s")
            if new[2]:
                self.event("stream_fault", vehicle=st.sysid, faults=ln.stream_faults, error=ln.stream_error,
                           detail="a setpoint could not be sent; the stream goes on (the autopilot's offboard-loss "
                                  "failsafe takes the vehicle if it stays silent)")
            mb.seen_untrusted, mb.seen_rejected, mb.seen_stream_faults = ln.untrusted, st.rejected_positions, \
                ln.stream_faults
            mb.trust_wall = clock()

    def _returned(self) -> None:
        """A lost vehicle reporting again (a link that faded out and came back) is in the hands of whoever flew
        it meanwhile: its autopilot's failsafe or a pilot; or it is down. Never the bridge's again."""
        now = clock()
        for mb in self.fleet:
            st = mb.link.state
            if mb.life.phase is not Phase.LOST or now - st.position_wall > self.s.silent_after:
                continue
            whose = Phase.LANDED if not st.armed else Phase.PILOT if st.mode in PILOT_MODES else Phase.FAILSAFE
            self.event("vehicle_back", vehicle=st.sysid, mode=st.mode, armed=st.armed, height=round(st.height, 2),
                       detail="it reports again: no longer commanded")
            mb.life.to(whose, f"back in {st.mode}" + ("" if st.armed else ", disarmed"))

    async def _faults(self, members: list[Member]) -> None:
        self._returned()
        for mb in members:
            self._trust(mb)
            st = mb.link.state
            if st.gps_fix < 3 and clock() - st.gps_wall > GPS_LOST_S:
                # PX4 dead-reckons on and lands by itself once its estimate times out (SIH: 5.5 s, measured)
                self._drop(mb, Out.GPS_LOST, f"GPS lost (fix type {st.gps_fix} for {GPS_LOST_S:g} s): landing")
                await self._try(mb.link.land())
            elif st.battery < self.s.battery_home:
                self._drop(mb, Out.LOW_BATTERY, f"low battery {100 * st.battery:.0f} %: returning home")
                await self._try(mb.link.return_home())
            elif st.heartbeat_wall <= mb.offboard_wall:
                continue                      # no heartbeat since offboard was requested: nothing to judge
            elif st.mode == "OFFBOARD":
                mb.life.to(Phase.IN_COVERAGE)
            elif mb.life.phase is Phase.IN_COVERAGE:   # it was in OFFBOARD and left it without the bridge asking
                self._hand_over(mb)
            elif clock() - mb.offboard_wall > OFFBOARD_CONFIRM_S and st.mode in PILOT_MODES:
                self._hand_over(mb)           # a pilot took it before it ever showed OFFBOARD
            elif clock() - mb.offboard_wall > OFFBOARD_CONFIRM_S and mb.offboard_tries < OFFBOARD_TRIES:
                mb.offboard_tries += 1        # accepted but not shown (PX4 SITL left one in HOLD): ask again
                self.event("retry", vehicle=st.sysid, step="offboard", attempt=mb.offboard_tries,
                           error=f"still in {st.mode} {OFFBOARD_CONFIRM_S:g} s after the request")
                mb.offboard_wall = clock()
                await self._try(mb.link.start_offboard())
            elif clock() - mb.offboard_wall > OFFBOARD_CONFIRM_S:
                self._drop(mb, Out.NO_OFFBOARD, f"never confirmed OFFBOARD (mode {st.mode}, {mb.offboard_tries} "
                                                "requests)")
                await self._try(mb.link.land())

    def _taken(self, expected: tuple[str, ...], members: list[Member] | None = None) -> list[Member]:
        """Armed vehicles still the bridge's in a mode it did not ask for (a pilot's switch, a ground station,
        the autopilot's failsafe), judged on a heartbeat newer than the bridge's last request."""
        return [mb for mb in (self.fleet if members is None else members) if mb.life.commanded
                and mb.link.state.armed
                and mb.link.state.heartbeat_wall > mb.mode_wall and mb.link.state.mode not in expected]

    def _hand_over(self, mb: Member) -> None:
        """A mode change the bridge did not command: the pilot (RC) or the autopilot's own failsafe has the
        vehicle. PX4's rule for companion computers: never switch back, never command it again. The
        bridge stops streaming to it (commanding no mode) and goes on with the others."""
        st = mb.link.state
        kind = "pilot_takeover" if st.mode in PILOT_MODES else "autopilot_failsafe"
        stall = self._last_tick_gap > self.s.own_stall_s
        said = st.warnings(since=clock() - FAILSAFE_TEXT_S)    # e.g. "Geofence: approaching or outside geofence"
        mb.link.streaming = False
        detail = (f"after a bridge stall of {self._last_tick_gap:.2f} s without setpoints: the autopilot's "
                  "offboard-loss failsafe, caused by the bridge") if stall else \
            "the vehicle left OFFBOARD without the bridge asking: it is no longer commanded"
        self.event(kind, vehicle=st.sysid, mode=st.mode, bridge_stall=stall, detail=detail, autopilot_says=said)
        mb.life.to(Phase.PILOT if kind == "pilot_takeover" else Phase.FAILSAFE, f"handed over: {kind} ({st.mode})")

    async def _try(self, coro: Awaitable[None]) -> bool:
        try:
            await coro
            return True
        except LinkError as e:
            self.event("link_error", error=str(e))
            return False

    async def _come_home(self) -> None:
        """Stop everyone, hold if the operator said so, then land or return (configurable); wait until landed
        and disarmed. A pilot may take any of them on the way: from then on it is theirs."""
        await self._cameras_off()
        for mb in self.fleet:                  # never armed, or down already since it was given up on
            if mb.life.phase in (Phase.CONNECTED, Phase.READY, Phase.OUT) and not mb.link.state.armed:
                mb.life.to(Phase.LANDED, "never armed" if mb.life.phase is not Phase.OUT else "")
        self._returned()
        self._report_lost()
        # a silent one was told to land when it fell silent; a pilot's or a failsafe's is not commanded
        flying = [mb for mb in self.fleet if (mb.link.state.armed or not mb.link.state.landed) and mb.life.commanded]
        if not flying:
            return
        action = await self._ending(flying)
        flying = [mb for mb in flying if mb.life.commanded]
        self.event("ending", action=action, vehicles=[mb.link.state.sysid for mb in flying])
        await asyncio.gather(*(self._try(mb.link.return_home() if action == "return" else mb.link.land())
                               for mb in flying))
        for mb in flying:
            mb.mode_wall = clock()
            mb.life.to(Phase.LANDING, action)
        await self._landing(flying, ("RTL", "HOLD") if action == "return" else ("LAND", "HOLD"))

    def _report_lost(self) -> None:
        lost = [mb for mb in self.fleet if self._lost(mb)]
        if lost:                               # what the operator must go and find: as last seen
            now = clock()
            self.event("lost", vehicles={mb.link.state.sysid: {
                "armed": mb.link.state.armed, "alt": round(mb.link.state.height, 2), "lat": mb.link.state.lat,
                "lon": mb.link.state.lon, "silent_s": round(now - mb.link.state.position_wall, 1)} for mb in lost})

    async def _ending(self, flying: list[Member]) -> str:
        """Stop in offboard first, then (the operator's hold) hover until told to land or return; the action
        to end with. PX4's Land at speed runs on (6 m from 4.4 m/s, measured), towards the fence; a zero
        velocity setpoint stops it in about 2 m."""
        ending = [mb for mb in flying if mb.active]
        for mb in flying:
            if mb.active:
                mb.life.to(Phase.ENDING)
            self._stop(mb)

        def taken() -> bool:
            for mb in self._taken(("OFFBOARD", "HOLD"), ending):
                self._hand_over(mb)
            return False
        await self._until(lambda: taken() or all(float(np.hypot(*mb.link.state.vel_ned[:2])) < STOP_SPEED
                                                 for mb in flying if mb.link.streaming), STOP_WAIT_S)
        action = self._end_action or self.s.on_end
        while action == "hold":       # the operator's hold: hover until told to land or return
            held = [mb for mb in flying if mb.life.commanded]
            self.event("ending", action=action, vehicles=[mb.link.state.sysid for mb in held])
            self._next_action.clear()
            await asyncio.gather(*(self._try(mb.link.hold()) for mb in held))
            await self._until(lambda: taken() or self._next_action.is_set() or self._all_down(flying),
                              HOLD_WAIT_S)
            if self._all_down(flying):
                break
            action = self._end_action or self.s.on_end
        return action

    @staticmethod
    def _all_down(flying: list[Member]) -> bool:
        return not any(mb.link.state.armed for mb in flying if mb.life.commanded)

    async def _landing(self, flying: list[Member], home_modes: tuple[str, ...]) -> None:
        """Wait until every vehicle sent down is disarmed, taken by a pilot, or silent (lost)."""
        sent = clock()

        def waiting() -> list[Member]:   # a vehicle that stopped reporting cannot be watched any longer
            now = clock()
            # PX4 acknowledges Land and may show OFFBOARD for a heartbeat more (seen with its GPS lost)
            expected = home_modes + (("OFFBOARD",) if now - sent < ACK_GRACE else ())
            for mb in self._taken(expected, flying):      # a pilot took it on its way down: theirs
                self._hand_over(mb)
            for mb in flying:
                if not mb.link.state.armed:
                    mb.life.to(Phase.LANDED)
            return [mb for mb in flying if mb.life.phase is Phase.LANDING
                    and now - mb.link.state.position_wall < self.s.silent_after]
        await self._until(lambda: not waiting(), self.s.land_timeout)
        watched = waiting()
        for mb in flying:       # armed, and stopped reporting on its way down: lost (what is still watched and
            if mb.life.phase is Phase.LANDING and mb not in watched:     # armed stays landing: not seen down)
                mb.life.to(Phase.LOST, "silent while landing")
        self.event("landed", vehicles={mb.link.state.sysid: {"armed": mb.link.state.armed,
                                                             "alt": round(mb.link.state.height, 2)}
                                       for mb in flying})
