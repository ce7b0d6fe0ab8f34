"""The asyncio mission manager: the supervisor of one flight, from the preflight gate to everyone home.

It gathers what the preflight judges (fleet_bridge.preflight), has the take-off (takeoff) and the landing
(landing) done through the Crew (crew), and runs the coverage loop itself: paced by the reference
vehicle's position reports (requested at 20 Hz of vehicle time), psi integrating over the vehicles' own
timestamps, each drone's exposure following its true height (mission.camera.sensing.exposure), so the same code
is right for a real flight and for an emulator running faster than real time. Every decision and fault
goes to events.jsonl; where each vehicle is in its lifecycle decides the outcome.
"""
from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mission.camera.sensing import exposure, lowest_for
from mission.config import FlightConfig
from mission.coverage.controller import CoverageController, safety_filter
from mission.coverage.step import CoverageStep, TickRecord
from mission.frames import FieldFrame
from mission.plans.sorties import SortiePlan
from mission.scenario import Scenario

from . import coverage_faults, landing, lane_mission, preflight, takeoff
from .autopilots import Role
from .crew import Crew, Member
from .images import camera_name
from .lane_mission import lane_items
from .lifecycle import Outcome, Phase, outcome
from .link import LinkError, MissionItem, VehicleLink, clock
from .preflight import PreflightError
from .rundir import RunRecorder
from .steering import Steering

if TYPE_CHECKING:
    from .live import LiveState
    from .mqtt import Telemetry
    from .share import FieldShare, PeerVehicle

__all__ = ["MissionManager", "Outlets", "PreflightError"]

PARAM_TRIES = 3     # reads of one autopilot setting before the preflight reports it unreadable
REPORT_WAIT_S = 1.0  # s the coverage loop waits for the reference vehicle's next position



@dataclass(frozen=True)
class Outlets:
    """How a flight is run beyond its mission and settings, fixed when the manager is made."""

    telemetry: Telemetry | None = None      # live MQTT telemetry when a broker is set
    live: LiveState | None = None           # the operator's web view and status line
    accept_risk: bool = False               # risky autopilot settings refuse (True: they warn)
    set_params: bool = False                # risky settings are written with the recommended values
    t_offset: float = 0.0                   # mission time already flown (a resumed mission or a next sortie)
    resuming: bool = False                  # an interrupted flight resumed (its vehicles may be aloft)
    sortie: int = 1                         # which battery load of the mission this is (fly --continue)
    share: FieldShare | None = None         # the field shared with other bridges (fly --share)


class MissionManager:
    def __init__(self, sc: Scenario, links: list[VehicleLink], frame: FieldFrame, recorder: RunRecorder,
                 settings: FlightConfig | None = None, outlets: Outlets | None = None):
        self.sc = sc
        self.m = sc.mission
        self.frame = frame
        self.rec = recorder
        self.s = (settings or self.m.flight).model_copy()    # its own: the preflight may lower brake_decel
        self.crew = Crew(links, frame, self.s, recorder, self._event_time)
        self.fleet = self.crew.fleet
        self.steering = Steering(frame, self.s, self.m.fleet.z_c, self.m.fleet.u_max)
        self.ending = landing.Ending()
        self.time_limit = self.s.time_limit if self.s.time_limit is not None else self.m.run.duration
        self._controllers: dict[tuple[int, ...], CoverageController] = {}
        self._step: CoverageStep | None = None
        self._lowest = lowest_for(self.m)       # deg: the view that shifts most with a height error
        self._last_tick_wall: float | None = None
        self.t0: float | None = None            # the first reference's vehicle time at the coverage start
        self._t0s: dict[int, float] = {}        # every vehicle's own time then: PX4 instances' clocks differ
        self.ticks = 0
        o = outlets or Outlets()
        self.telemetry, self.live = o.telemetry, o.live
        self.accept_risk, self.set_params = o.accept_risk, o.set_params
        self.t_offset, self.resuming, self.sortie = o.t_offset, o.resuming, o.sortie
        self.share = o.share
        self._peer_slots = 0                          # obstacle rows kept for other bridges' vehicles
        # other bridges' vehicles this tick: those heard, and the silent ones with how long
        self._peers: tuple[list[PeerVehicle], list[tuple[PeerVehicle, float]]] = ([], [])
        self.plan: SortiePlan | None = None           # the sorties the batteries allow (preflight)
        self._sortie_over = False                     # this sortie's coverage time ran out before the mission's
        # why the coverage ended before its end test: no vehicle left to fly it, or the bridge's own fault
        self._cut_short: str | None = None
        self._missions: dict[int, list[MissionItem]] = {}     # each vehicle's lanes as its mission (execution)

    # -- events and time -------------------------------------------------------
    def event(self, kind: str, **f: object) -> None:
        self.crew.event(kind, **f)

    def _event_time(self) -> float | None:
        ref = self._reference()
        if ref is None or ref.st.t is None or not self._t0s:
            return None
        return round(self.t_offset + self._elapsed(ref), 3)

    def _elapsed(self, mb: Member, vehicle_t: float | None = None) -> float:
        """Coverage time of one of the vehicle's time stamps (its last report's by default), on its own clock:
        vehicles boot at different times, so the reference may change without the mission's time jumping."""
        t = mb.st.t if vehicle_t is None else vehicle_t
        assert t is not None and self.t0 is not None
        return t - self._t0s.get(mb.index, self.t0)

    def _reference(self) -> Member | None:
        return next((mb for mb in self.fleet if mb.active), None)

    # -- the operator ------------------------------------------------------------
    def abort(self, why: str = "operator abort") -> None:
        if not self.crew.aborted.is_set():
            self.event("abort", reason=why)
            self.crew.aborted.set()
            self.crew.changed.set()
        elif self.ending.action == "hold":      # a signal while the fleet holds: end as configured
            self.ending.action = self.s.on_end
            self.ending.spoke.set()

    async def operator(self, action: str) -> str:
        """The operator's fleet-wide command (web view): hold, rtl or land. The mission ends with it; after
        a hold the fleet hovers in HOLD until the operator lands or returns it (or a pilot takes over)."""
        end = {"hold": "hold", "rtl": "return", "land": "land"}[action]
        armed = sum(mb.st.armed for mb in self.fleet if not mb.handed_over)
        self.event("operator_command", action=action, vehicles=armed)
        self.ending.action = end
        self.ending.spoke.set()
        self.abort(f"operator: {action} all")
        return f"{action} all: {armed} armed vehicle(s)"

    def vehicle_reports(self) -> list[dict]:
        """Every vehicle as the operator sees it (field frame position, mode, phase, battery)."""
        out = []
        for mb in self.fleet:
            st = mb.st
            mb.read(self.frame)
            seen = st.t is not None
            out.append({"sysid": st.sysid, "lat": st.lat, "lon": st.lon, "alt_rel": st.height,
                        "x": mb.p[0] if seen else None, "y": mb.p[1] if seen else None,
                        "vx": mb.v[0], "vy": mb.v[1], "mode": st.mode, "armed": st.armed, "battery": st.battery,
                        "active": mb.active, "phase": mb.life.phase.value})
        return out

    def peer_reports(self) -> list[dict]:
        """The other bridges' vehicles on a shared field as last heard (none without one): the operator's page
        shows them beside ours. A lost bridge's are marked so, where they were last heard."""
        if self.share is None:
            return []
        live, silent = self.share.neighbours()
        out = []
        for v, lost in [(v, False) for v in live] + [(v, True) for v, _ in silent]:
            bridge, _, sysid = v.name.rpartition(":")
            out.append({"bridge": bridge, "sysid": int(sysid), "x": float(v.p[0]), "y": float(v.p[1]),
                        "vx": float(v.v[0]), "vy": float(v.v[1]), "alt_rel": v.z,
                        "mode": "lost" if lost else f"bridge {bridge}", "armed": True, "active": not lost})
        return out

    # -- preflight -------------------------------------------------------------
    async def preflight(self) -> list[dict]:
        """The gate's report (fleet_bridge.preflight judges; this gathers what it judges)."""
        # lossy or slow links: give every vehicle's telemetry a moment to arrive before judging it
        await self.crew.until(lambda: all(preflight.heard(mb.st, self.resuming) for mb in self.fleet),
                              self.s.preflight_wait)
        m = self.m
        for mb in self.fleet:
            mb.read(self.frame)
        need = m.controller.d_ca + self.s.collision_margin          # what the flight's safety filter keeps
        rep = preflight.fleet_rows(m.fleet.n, [mb.sysid for mb in self.fleet], np.array([mb.p for mb in self.fleet]),
                                   need, f"d_ca {m.controller.d_ca:g} m + collision_margin "
                                         f"{self.s.collision_margin:g} m")
        for mb in self.fleet:
            rep += preflight.vehicle_rows(mb.st, mb.p, self.sc.flight_box, self.s.battery_min, self.resuming,
                                          self.s.preflight_wait)
            rep += await self._settings(mb)
        self.plan = preflight.sortie_plan([mb.st for mb in self.fleet], self.fleet[0].params,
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
        sysid, u_max, rows = mb.sysid, self.m.fleet.u_max, []
        for st in preflight.settings(mb.st.family):
            try:
                val = await self._read_param(mb, st.name, st.integer)
                was = None
                if self.set_params and st.risk and st.fix and st.risk(val, u_max):
                    was, want = val, st.fix(val, u_max)
                    await mb.link.set_param(st.name, want, st.integer)
                    val = await mb.link.get_param(st.name, st.integer)
                    self.event("param_set", vehicle=sysid, name=st.name, was=was, value=val, wanted=want)
            except LinkError as e:
                rows.append(preflight.row(f"vehicle {sysid} {st.name}", False, str(e)))
                continue
            mb.params[st.key or st.name] = val * st.scale
            rows.append(preflight.setting_row(sysid, st, val, u_max, self.accept_risk, was))
        return rows

    async def _read_param(self, mb: Member, name: str, integer: bool) -> float:
        """One setting, asked again when the answer is lost: over a lossy radio (10 % each way) MAVSDK's own
        retries ran out on one of a fleet's thirty reads, and the preflight refused a flyable fleet."""
        for attempt in range(1, PARAM_TRIES + 1):
            try:
                return await mb.link.get_param(name, integer)
            except LinkError as e:
                if attempt == PARAM_TRIES:
                    raise
                self.event("retry", vehicle=mb.sysid, step=f"read {name}", attempt=attempt, error=str(e))
        raise AssertionError("unreachable")

    async def judge(self) -> list[dict]:
        """The preflight gate: its report, or PreflightError when a check fails."""
        rep = await self.preflight()
        if not all(r["ok"] for r in rep):
            raise PreflightError(rep)
        self._brake_as_the_vehicles_can()
        for mb in self.fleet:         # what the gate judged is heard and passed: ready
            mb.life.to(Phase.READY)
        return rep

    def _brake_as_the_vehicles_can(self) -> None:
        """The safety filter keeps pairs apart by braking at flight.brake_decel after flight.brake_delay: no
        harder, and no sooner, than the slowest vehicle's autopilot can from u_max (ArduCopter's GUIDED:
        WPNAV_ACCEL reached at PSC_JERK_XY, 2.0 m/s2 after 0.5 s by its defaults; PX4's MPC_ACC_HOR 3 after
        its velocity loop's run-on, Family.stop_run_on_s). Measured on ArduCopter's SITL, the probe mission's
        closest approach was 0.72-4.0 m without the run-on and 1.7-2.6 m with it (5 flights each; d_ca + margin
        1.0 m); PX4's: the README (the demo's closest approach)."""
        can = {mb.sysid: preflight.braking(mb.params, self.m.fleet.u_max, mb.st.family.stop_run_on_s)
               for mb in self.fleet}
        known = [b for b in can.values() if b is not None]
        if not known:
            return
        decel, delay = min(self.s.brake_decel, *(b[0] for b in known)), max(self.s.brake_delay, *(b[1] for b in known))
        if (decel, delay) != (self.s.brake_decel, self.s.brake_delay):
            was = (self.s.brake_decel, self.s.brake_delay)
            self.s.brake_decel, self.s.brake_delay = decel, delay
            self._controllers.clear()
            self.event("braking", was={"decel": was[0], "delay_s": was[1]},
                       value={"decel": round(decel, 3), "delay_s": round(delay, 3)},
                       vehicles={k: None if b is None else {"decel": round(b[0], 3), "delay_s": round(b[1], 3)}
                                 for k, b in can.items()},
                       detail="the safety filter brakes no harder and no sooner than the slowest vehicle's "
                              "autopilot")

    # -- the mission --------------------------------------------------------------
    async def run(self, judged: bool = False) -> dict:
        """Fly the mission; ``judged``: the preflight gate has passed already (judge)."""
        if not judged:
            await self.judge()
        rejoin = self.resuming and all(mb.st.armed and not mb.st.landed for mb in self.fleet)
        try:
            await takeoff.fences(self.crew, self.sc.flight_box, required=not rejoin)
            self._missions = {} if rejoin else self._lane_missions()
            if self._missions:
                await takeoff.upload_missions(self.crew, self._missions)
            if rejoin:              # resumed with the vehicles still in the air (their failsafe holds them)
                for mb in self.fleet:
                    mb.life.to(Phase.AT_ALTITUDE, "resuming in the air")
                self.event("rejoin", altitudes=[round(mb.st.height, 2) for mb in self.fleet],
                           modes=[mb.st.mode for mb in self.fleet])
                up = True
            else:
                up = await takeoff.take_off(self.crew, self.m.fleet.z_c)
            if up:
                if self._missions:
                    # the cameras first (one without costs 2 s): a mission flies off at once, and coverage is
                    # counted from then on (on PX4 SITL 2 s of lanes went uncounted when the cameras started alongside)
                    await takeoff.cameras_on(self.crew, self.m.camera, self.rec)
                    await takeoff.into_missions(self.crew)
                else:   # the cameras start while offboard is entered: the vehicles hover until the coverage
                    await asyncio.gather(takeoff.offboard(self.crew, self.steering),
                                         takeoff.cameras_on(self.crew, self.m.camera, self.rec))
                await self._cover()
        finally:
            if self.share is not None:
                self.share.ending()
            await self._cameras_off()
            await landing.come_home(self.crew, self.steering, self.ending)
            await self.crew.failsafes_named()
        result = self.outcome()
        more: dict[str, object] = {} if self.plan is None else {"sorties_planned": self._sorties_planned()}
        if self._cut_short is not None:
            more["cut_short"] = self._cut_short
        if self.share is not None:
            more["share"] = self.share.summary()
        # where each vehicle ended, and why: whose hands it is in (a pilot's, its failsafe's) or why it left
        vehicles = {str(mb.sysid): {"phase": mb.life.phase.value, "why": mb.life.why,
                                    **({"out": mb.life.out.value} if mb.life.out else {})} for mb in self.fleet}
        # in a thread: the figures take 1-2 s, and a second bridge in this process (the tests fly PX4 and the
        # emulator side by side) lost its vehicles to the stalled loop
        return await asyncio.to_thread(self.rec.close, completed=result is Outcome.COMPLETED, outcome=result.value,
                                       sortie=self.sortie, vehicles=vehicles, **more)

    def _lane_missions(self) -> dict[int, list[MissionItem]]:
        """plan.execution = "mission": each vehicle's lanes as the mission its autopilot flies (none: offboard)."""
        if self.m.plan.execution != "mission":
            return {}
        lp = self.sc.plan.plan if self.sc.plan is not None else None
        if lp is None:
            self.event("warning", text="plan.execution = \"mission\" but the plan is AACC alone: flown in offboard")
            return {}
        missions = {}
        for mb in self.fleet:
            fam, home = mb.st.family, mb.st.home
            missions[mb.index] = lane_items(lp.paths[mb.index], self.frame, self.m.fleet.z_c, self.m.fleet.u_max,
                                            home if fam.mission_home else None,
                                            mb.st.ground_amsl if fam.mission_amsl else None)
        return missions

    def _sorties_planned(self) -> int:
        """The run's sorties: those flown before this one and what this one's plan still needs."""
        assert self.plan is not None
        return self.sortie - 1 + self.plan.sorties

    def outcome(self) -> Outcome:
        """From the vehicles' final phases (lifecycle.outcome)."""
        return outcome([mb.life for mb in self.fleet], self.crew.aborted.is_set(), self._cut_short is None,
                       self._sortie_over)

    # -- photos ---------------------------------------------------------------------
    async def _cameras_off(self) -> None:
        by_distance = self.m.camera is not None and self.m.camera.distance_m is not None
        await asyncio.gather(*(self.crew.attempt(mb.link.trigger_distance(0.0) if by_distance
                                                 else mb.link.stop_capture())
                               for mb in self.fleet if mb.camera and mb.life.phase is not Phase.LOST))
        self._take_captures()

    def _take_captures(self) -> None:
        """Photos the cameras announced since the last tick: their poses into images.csv."""
        for mb in self.fleet:
            caps = mb.st.captures
            while caps:
                c = caps.popleft()
                if not self._t0s:
                    continue                    # before the coverage started: not the mission's photos
                # the vehicle's attitude only (ArduPilot): a camera fixed to it at the mission's pitch (as the
                # replay of its DataFlash CAM takes it)
                pitch = c.pitch_deg if c.camera_attitude or self.m.camera is None else \
                    c.pitch_deg + self.m.camera.pitch_deg - 90.0
                self.rec.capture(mb.index + 1, c.index + 1, self.t_offset + self._elapsed(mb, c.t_boot), c.lat,
                                 c.lon, c.alt_amsl, c.yaw_deg, pitch, c.roll_deg,
                                 c.file or camera_name(mb.index + 1, c.index + 1))

    # -- the coverage loop -----------------------------------------------------------
    def _controller(self, alive: tuple[int, ...]) -> CoverageController:
        """The controller for the vehicles still in the partition (rebuilt when one leaves); the others are
        its obstacles while they may be in the air."""
        if self.share is not None:
            live, silent = self._peers
            if len(live) + len(silent) > self._peer_slots:     # more vehicles on the field: room for them
                self._peer_slots = max(2 * self._peer_slots, len(live) + len(silent), 4)
                self._controllers.clear()
        if alive not in self._controllers:
            self._controllers[alive] = safety_filter(self.m, self.sc.flight_box, len(alive),
                                                     self.sc.controller.nominal, self.s,
                                                     obstacles=len(self.fleet) - len(alive) + self._peer_slots)
        c = self._controllers[alive]
        # the lane plan (this step's) is the whole fleet's: with a vehicle gone the others go on with AACC
        whole = len(alive) == len(self.fleet)
        c.plan = self.sc.controller.plan if whole else None
        c.hold_after_plan = whole and self.sc.controller.hold_after_plan
        if c.n_obstacles:
            c.set_obstacles(*self._obstacles())
        return c

    def _obstacles(self) -> tuple[np.ndarray, ...]:
        """Vehicles out of the partition that may be airborne: where they are (or were last seen) and how far
        to keep from them. A silent one's clearance grows with the drift it may have had since. Other bridges'
        vehicles (fly --share) are kept clear of as this bridge's own drones are, braking shared; theirs
        that fell silent (their bridge lost) as this bridge's lost ones."""
        base = self.m.controller.d_ca + self.s.collision_margin
        cap = max(base, self.s.obstacle_radius_max)
        pos, rad, rate, ahead, peer = [], [], [], [], []

        def obstacle(p: np.ndarray, age: float) -> None:     # kept clear of, its clearance grown by its silence
            grow = self.s.obstacle_drift * age
            pos.append(p)
            ahead.append(p)
            rad.append(min(base + grow, cap))
            rate.append(self.s.obstacle_drift if grow and base + grow < cap else 0.0)
            peer.append(False)
        now = clock()
        for mb in self.fleet:
            st = mb.st
            if mb.active or st.t is None or (st.landed and not st.armed):
                continue
            age = now - st.position_wall
            if age < self.s.silent_after:
                mb.read(self.frame)             # still reporting (a pilot flies it, it returns home): live
                age = 0.0
            obstacle(mb.p.copy(), age)
        if self.share is not None:
            live, lost = self._peers
            for v in live:
                if v.silent_s > 0:              # lost by its own bridge
                    obstacle(v.p, v.silent_s)
                    continue
                pos.append(v.p)
                ahead.append(v.p + self.s.lookahead * v.v)
                rad.append(base)
                rate.append(0.0)
                peer.append(True)
            for v, age in lost:
                obstacle(v.p, age + v.silent_s)
        return (np.array(pos).reshape(-1, 2), np.array(rad), np.array(rate), np.array(ahead).reshape(-1, 2),
                np.array(peer, bool))

    def _hold_all(self, why: str) -> None:
        for mb in self.crew.flying():
            self.steering.stop(mb)
        self.event("hold", reason=why)

    async def _cover(self) -> None:
        """The coverage loop: one step per position report of the reference vehicle, until an end test."""
        if self.crew.aborted.is_set():
            return
        ref = self._reference()
        if ref is None or ref.st.t is None:
            return
        self.t0 = ref.st.t
        self._t0s = {mb.index: mb.st.t for mb in self.fleet if mb.st.t is not None}
        self.event("coverage_start", vehicle_time=self.t0, reference=ref.sysid)
        if self.s.setpoint == "trajectory":
            for mb in self.fleet:
                if not mb.st.family.trajectory_setpoints:
                    self.event("setpoint_velocity", vehicle=mb.sysid, autopilot=mb.st.family.name,
                               detail="flown with velocity setpoints: its autopilot's trajectory tracking came "
                                      "closer than d_ca (README)")
        self._step = self.sc.step()
        t_prev = 0.0
        while not self.crew.aborted.is_set():
            t_now = await self._next_report()
            if t_now is None:
                self.event("no_vehicles")
                self._cut_short = "no vehicles"
                return
            if t_now <= t_prev:
                continue
            members = self.crew.flying()
            now = clock()
            gap = 0.0 if self._last_tick_wall is None else now - self._last_tick_wall
            if gap > self.s.own_stall_s:
                self.crew.stall = (gap, now)
            self._last_tick_wall = now
            rec = self._tick(members, self.t_offset + t_now, t_now - t_prev)
            t_prev = t_now
            if rec is None:
                return
            self.ticks += 1
            await coverage_faults.check(self.crew, members)
            if self._missions:
                await lane_mission.watch(self.crew, self.steering, self.m.controller.d_ca + self.s.collision_margin,
                                         self.s.brake_decel, self.sc.controller.plan)
            if self._finished(t_now):
                return

    async def _next_report(self) -> float | None:
        """Wait (at most REPORT_WAIT_S) for the reference vehicle's next position; drop the silent ones.

        Returns the coverage time of the reference's last report, or None when no vehicle is left.
        """
        ref = self._reference()
        if ref is None:
            return None
        asked = clock()
        await ref.st.next_position(REPORT_WAIT_S)
        now = clock()
        # a wait that overran by a stall was the bridge's own: the others' reports are still queued, so their
        # silence is judged on the next report, not now (the loop held 3 s once dropped all three as lost)
        held = now - asked > REPORT_WAIT_S + self.s.own_stall_s
        silent = [] if held else [mb for mb in self.crew.flying() if now - mb.st.position_wall > self.s.silent_after]
        for mb in silent:
            self.crew.drop(mb, None, "silent: no position reports")
        # told to land all at once: a lost fleet ends in one command timeout, not one per vehicle in turn
        await asyncio.gather(*(self.crew.attempt(mb.link.land()) for mb in silent))
        ref = self._reference()
        return None if ref is None or ref.st.t is None else self._elapsed(ref)

    def _tick(self, members: list[Member], t: float, dt: float) -> TickRecord | None:
        """One coverage step on the members' reported positions; setpoints out; recorded. None: stop."""
        assert self._step is not None
        box = self.sc.flight_box
        for mb in members:
            mb.read(self.frame)
        P = np.array([mb.p for mb in members])
        V = np.array([mb.v for mb in members])
        # the command takes effect after the link latency and the vehicle's velocity lag; the look-ahead stays in
        # the box, or no further out than the vehicle is: one outside (PX4's velocity loop carries a vehicle on
        # at a lane's end, its integral winding down over seconds) is steered back by the box rows, where a
        # look-ahead put on the edge let it creep on to the geofence (the orchard on PX4, session 21)
        lo, hi = np.array([box.x0, box.y0]), np.array([box.x1, box.y1])
        ahead = np.clip(P + self.s.lookahead * V, np.minimum(lo, P), np.maximum(hi, P))
        obs = exposure(np.array([mb.z for mb in members]), self.m.fleet.z_c, self.m.sensing.sigma, self._lowest)
        others = others_ahead = None
        if self.share is not None:
            for kind, f in self.share.merge():
                self.event(kind, **f)
            self._peers = self.share.neighbours()     # once a tick: the partition's and the obstacles'
            theirs = [v for v in self._peers[0] if v.observing and not v.silent_s]
            others = np.array([v.p for v in theirs]).reshape(-1, 2)
            others_ahead = others + self.s.lookahead * np.array([v.v for v in theirs]).reshape(-1, 2)
        c0 = time.perf_counter()
        try:
            ctrl = self._controller(tuple(mb.index for mb in members))
            rec = self._step(t, dt, P, V, steer=ahead, observing=obs, others=others, others_steer=others_ahead,
                             planner=ctrl)
        except Exception as e:
            self._hold_all(f"controller fault: {e!r}")
            self.event("controller_fault", error=repr(e))
            self._cut_short = "controller fault"
            return None
        compute = time.perf_counter() - c0
        if compute > self.s.tick_budget:
            self._hold_all("tick overrun")
            self.event("tick_overrun", compute_s=compute)
            self._cut_short = "tick overrun"
            return None
        streamed = [k for k, mb in enumerate(members) if mb.flies is Role.OFFBOARD]    # not missions flown
        # lanes the bridge sends itself: with missions, a vehicle streamed while its lanes are flown holds or
        # covers after its own mission, as the planner's rollout flies it
        self.steering.send([members[k] for k in streamed], rec.cmd.u[streamed], dt,
                           lanes=ctrl.on_plan and not self._missions)
        z = np.full(len(self.fleet), np.nan)
        index = [mb.index for mb in members]
        z[index] = [mb.z for mb in members]
        # vehicles out of the partition are NaN: they no longer take part in the mission
        full = rec.expanded(index, len(self.fleet))
        sent = np.full((len(self.fleet), 2), np.nan)
        sent[[index[k] for k in streamed]] = rec.cmd.u[streamed]
        self.rec.record(full, z=z, sent=sent)
        self._take_captures()
        if self.share is not None:
            self.share.tick(self._shared_vehicles(members, obs), t)
        if self.telemetry is not None:
            self._publish(full)
        if self.live is not None:
            imp = self.sc.state
            self.live.coverage(full.t, imp.J, imp.J0)
            self.live.psi(full.t, self.sc.grid, imp.psi, float(imp.psi0.max()))
        return rec

    def _shared_vehicles(self, members: list[Member], obs: np.ndarray) -> list[dict]:
        """Every vehicle of ours that may be airborne, as the other bridges need it: where, how fast, whether it
        observes (it takes its Voronoi share there), and how long it has been silent (they keep clear of it)."""
        seeing = {mb.index: bool(o > 0) for mb, o in zip(members, obs)}
        now, out = clock(), []
        for mb in self.fleet:
            st = mb.st
            if st.t is None or (st.landed and not st.armed):
                continue
            if not mb.active:
                mb.read(self.frame)
            age = now - st.position_wall
            out.append({"sysid": st.sysid, "x": float(mb.p[0]), "y": float(mb.p[1]), "vx": float(mb.v[0]),
                        "vy": float(mb.v[1]), "z": float(mb.z), "observing": seeing.get(mb.index, False),
                        "airborne": True, "silent_s": round(age, 2) if age > self.s.silent_after else 0.0})
        return out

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
