"""The fleet as a mission commands it: its members, the waits on what they report, and the rules every phase
shares (retrying a step, giving a vehicle up, handing it to whoever took it).

The mission manager, the take-off and the landing all act through one Crew, so that a vehicle is given up
or handed over the same way whichever phase it is in.
"""
from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import numpy as np

from mission.config import FlightConfig
from mission.frames import FieldFrame
from mission.vehicle.response import VelocityInverse

from .autopilots import Role
from .lifecycle import ESCAPES, Lifecycle, Out, Phase
from .link import LinkError, VehicleLink, VehicleState, clock
from .rundir import RunRecorder

WAKE_S = 0.5       # s: waits on vehicle messages also wake this often (a silent fleet sends none)
STEP_DEADLINE_S = 15.0     # s per vehicle for arming, take-off or offboard to be accepted, tried again meanwhile:
RETRY_BACKOFF_S = (0.5, 1.0, 2.0, 4.0)   # PX4 answers TEMPORARILY_REJECTED until its checks pass
ACK_GRACE = 3.0    # s: how long a command without acknowledgement may take to show in telemetry
FAILSAFE_TEXT_S = 5.0    # s: the autopilot's warnings this recent name the failsafe that took a vehicle
# s: how long an autopilot failsafe's report waits for the warning that names it. ArduCopter's heartbeat in the
# new mode comes before its "GCS Failsafe" (its tlogs, 2026-12-22), and a loaded bridge judged in between
FAILSAFE_NAMED_S = 1.0
MISSION_END_S = 2.0    # s a mission's Hold may come before the report of its last item (Member.covering)


@dataclass
class Member:
    """One vehicle of the fleet, as the mission sees it."""

    index: int
    link: VehicleLink
    life: Lifecycle = field(default_factory=Lifecycle)
    offboard_wall: float = 0.0          # clock() when offboard was last (re)started: older heartbeats say nothing
    offboard_tries: int = 0             # offboard requests so far
    flies: Role = Role.OFFBOARD         # how it covers: the bridge's setpoints, or its autopilot's mission
    was: tuple[Role, ...] = ()          # the parts its mode played before the bridge's last switch ...
    was_until: float = 0.0              # ... which still count until then (PX4 shows the old mode a while)
    done_since: float | None = None     # clock() when its mission was first seen flown
    hold_wall: float | None = None      # clock() when, flying its mission, it was first seen in Hold short of its end
    mission_count: int = 0              # items of the mission uploaded to it
    mode_wall: float = 0.0              # clock() of the bridge's last mode request (take-off, land, return) ...
    mode_asked_from: str = ""           # ... and the mode the vehicle showed then
    seen_untrusted: int = 0             # dropped messages already reported ...
    seen_rejected: int = 0              # ... and positions not believed
    seen_stream_faults: int = 0         # ... and setpoint sends that failed
    trust_wall: float = -1e9            # when those were last reported (rate limit)
    camera: bool = False                # its camera component shoots (else the virtual camera stands in)
    params: dict[str, float] = field(default_factory=dict)   # the settings preflight read
    p: np.ndarray = field(default_factory=lambda: np.zeros(2))   # field frame, as of ``read``
    z: float = 0.0
    v: np.ndarray = field(default_factory=lambda: np.zeros(2))
    ref: np.ndarray | None = None       # field xy of its trajectory reference (trajectory setpoints)
    to_local: tuple | None = None       # (home it was made for, offset, matrix): field xy -> its local NE
    velocity_loop: VelocityInverse | None = None   # its autopilot's velocity loop, followed ...
    sent_wall: float = 0.0              # ... as of the last velocity setpoint

    @property
    def st(self) -> VehicleState:
        return self.link.state

    @property
    def sysid(self) -> int:
        return self.link.state.sysid

    def asked(self) -> None:
        """The bridge has just had a mode request accepted: later heartbeats are judged against it."""
        self.mode_wall, self.mode_asked_from = clock(), self.link.state.mode

    def switched(self, flies: Role) -> None:
        """The bridge moves it, in coverage, to ``flies``; the part it played counts for ACK_GRACE more (from a
        mission Hold too: PX4 switches to it by itself at a mission's end)."""
        self.was = (Role.HOLD, self.flies) if self.flies is Role.MISSION else (self.flies,)
        self.was_until = clock() + ACK_GRACE
        self.flies, self.offboard_wall = flies, clock()
        self.asked()

    def mission_done(self) -> bool:
        """Its autopilot has flown its mission to the last item: reported reached, or the mission reported
        complete there (PX4 SIH also reports it complete before it starts, at item 0: not believed)."""
        st, last = self.link.state, self.mission_count - 1
        return self.mission_count > 0 and (st.mission_reached >= last
                                           or (st.mission_complete and st.mission_seq >= last))

    def covering(self) -> bool:
        """Its mode is the one the bridge has it cover in (or just had it in); a mission flown to its end holds
        (PX4: "Mission finished, loitering", then Hold). A Hold heard before the mission's end is reported
        counts for MISSION_END_S: the heartbeat (1 Hz) and MISSION_ITEM_REACHED (sent once) may come in
        either order, or the latter not at all, and MISSION_CURRENT then says it within a second."""
        st = self.link.state
        if st.in_role(self.flies):
            self.hold_wall = None
            return True
        if self.flies is Role.MISSION and st.in_role(Role.HOLD):
            if self.mission_done():
                return True
            if self.hold_wall is None:
                self.hold_wall = clock()
            if clock() - self.hold_wall < MISSION_END_S:
                return True
        return clock() < self.was_until and st.in_role(*self.was)

    @property
    def active(self) -> bool:
        """Flown by the mission (lifecycle.FLYING)."""
        return self.life.active

    @property
    def handed_over(self) -> bool:
        """A pilot or the autopilot's failsafe has it: never commanded again."""
        return self.life.handed_over

    def read(self, frame: FieldFrame) -> None:
        """Its last report into the field frame: the one place p, z and v are refreshed."""
        st = self.link.state
        if st.t is None:
            return
        mb_xyz = frame.to_field(st.lat, st.lon, st.alt_amsl)
        self.p = mb_xyz[:2].copy()
        self.z = st.height
        self.v = frame.velocity_from_ned(np.array([st.vel_ned[:2]]))[0]


class Crew:
    """The members, the flight settings, the run's events and the waits on what the vehicles report."""

    def __init__(self, links: list[VehicleLink], frame: FieldFrame, settings: FlightConfig, rec: RunRecorder,
                 mission_time: Callable[[], float | None]):
        self.fleet = [Member(i, link) for i, link in enumerate(links)]
        self.frame = frame
        self.s = settings
        self.rec = rec
        self.mission_time = mission_time
        self.aborted = asyncio.Event()
        self.changed = asyncio.Event()         # any vehicle reported anything
        self.stall: tuple[float, float] = (0.0, -math.inf)   # the bridge's last own stall: its length, when it ended
        self.unnamed: dict[int, Callable[[], None]] = {}   # failsafes not yet reported: waiting for their name
        for mb in self.fleet:
            mb.link.state.listeners.add(self.changed.set)
            mb.life.on_change = self._phase_event(mb)

    def event(self, kind: str, **f: object) -> None:
        self.rec.event(kind, t=self.mission_time(), **f)

    def _phase_event(self, mb: Member) -> Callable[[Phase, Phase, str], None]:
        def said(old: Phase, new: Phase, why: str) -> None:
            extra = {"reason": why} if why else {}
            self.event("phase", vehicle=mb.sysid, phase=new.value, was=old.value, **extra)
            if new in ESCAPES:
                self.event("vehicle_out", vehicle=mb.sysid, phase=new.value, reason=why)
        return said

    def flying(self) -> list[Member]:
        return [mb for mb in self.fleet if mb.active]

    async def until(self, cond: Callable[[], bool], timeout: float) -> bool:
        """Wait until cond() holds, re-checked at every vehicle message (and every WAKE_S); False on timeout."""
        try:
            async with asyncio.timeout(timeout):
                while not cond():
                    self.changed.clear()
                    try:
                        async with asyncio.timeout(WAKE_S):
                            await self.changed.wait()
                    except TimeoutError:
                        pass
            return True
        except TimeoutError:
            return cond()

    async def all(self, fn: Callable[[Member], Awaitable[None]], what: str) -> None:
        """``fn`` on every vehicle the mission flies, at once; one that raises is given up (refused)."""
        members = self.flying()
        res = await asyncio.gather(*(fn(mb) for mb in members), return_exceptions=True)
        for mb, r in zip(members, res):
            if isinstance(r, Exception):
                self.drop(mb, Out.REFUSED, f"{what}: {r}")
            elif isinstance(r, BaseException):
                raise r

    async def confirmed(self, mb: Member, what: str, command: Awaitable[None],
                        done: Callable[[VehicleState], bool]) -> None:
        """A command whose acknowledgement may be lost on a lossy link: believe the vehicle's own telemetry."""
        try:
            await command
        except LinkError:
            if not await self.until(lambda: done(mb.st), ACK_GRACE):
                raise
            self.event("ack_lost", vehicle=mb.sysid, command=what,
                       detail="no acknowledgement, but the vehicle reports it done")

    async def retrying(self, mb: Member, what: str, command: Callable[[], Awaitable[None]],
                       done: Callable[[VehicleState], bool]) -> None:
        """A step tried again with backoff until the vehicle takes it or STEP_DEADLINE_S runs out (an autopilot
        that is not ready yet refuses for a while); never once a pilot or the operator's abort has it. Events
        say how many tries it took."""
        end = clock() + STEP_DEADLINE_S
        for tries in range(1, 1000):
            try:
                await self.confirmed(mb, what, command(), done)
            except LinkError as e:
                wait = RETRY_BACKOFF_S[min(tries, len(RETRY_BACKOFF_S)) - 1]
                if mb.handed_over or self.aborted.is_set() or clock() + wait > end:
                    raise
                self.event("retry", vehicle=mb.sysid, step=what, attempt=tries, error=str(e))
                await asyncio.sleep(wait)
                continue
            if tries > 1:
                self.event("step_done", vehicle=mb.sysid, step=what, tries=tries)
            return

    async def attempt(self, coro: Awaitable[None]) -> bool:
        """A command whose failure is reported, not raised (the end of a flight goes on regardless)."""
        try:
            await coro
            return True
        except LinkError as e:
            self.event("link_error", error=str(e))
            return False

    def drop(self, mb: Member, out: Out | None, why: str) -> None:
        """The bridge gives up on a vehicle it flies (``out`` None: it fell silent)."""
        if mb.active:
            mb.life.to(Phase.LOST if out is None else Phase.OUT, why, out)

    def taken(self, expected: tuple[Role, ...], members: list[Member] | None = None) -> list[Member]:
        """Armed vehicles still the bridge's in a mode it did not ask for (a pilot's switch, a ground station,
        the autopilot's failsafe), judged on a heartbeat newer than the bridge's last request. For ACK_GRACE
        after the request the mode it was asked from still counts: PX4 acknowledges and may show the old
        mode for a heartbeat more (seen leaving OFFBOARD for Land with its GPS lost)."""
        now = clock()

        def unasked(mb: Member) -> bool:
            mode = mb.st.mode
            return not mb.st.in_role(*expected) and not (mode == mb.mode_asked_from and now - mb.mode_wall < ACK_GRACE)
        return [mb for mb in (self.fleet if members is None else members) if mb.life.commanded
                and mb.st.armed and mb.st.heartbeat_wall > mb.mode_wall and unasked(mb)]

    def hand_over(self, mb: Member) -> None:
        """A mode change the bridge did not command: the pilot (RC) or the autopilot's own failsafe has the
        vehicle. PX4's rule for companion computers: never switch back, never command it again. The
        bridge stops streaming to it (commanding no mode) and goes on with the others."""
        st = mb.st
        kind = "pilot_takeover" if st.in_role(Role.PILOT) else "autopilot_failsafe"
        # the failsafe shows a heartbeat or more after the stall that caused it, by when the ticks run again
        gap, ended = self.stall
        stall = gap > self.s.own_stall_s and clock() - ended < FAILSAFE_TEXT_S
        mb.link.streaming = False
        detail = (f"after a bridge stall of {gap:.2f} s without setpoints: the autopilot's "
                  "offboard-loss failsafe, caused by the bridge") if stall else \
            "the vehicle left OFFBOARD without the bridge asking: it is no longer commanded"
        report = {"vehicle": st.sysid, "mode": st.mode, "bridge_stall": stall, "detail": detail}
        if kind == "pilot_takeover":
            self.event(kind, **report, autopilot_says=st.warnings(since=clock() - FAILSAFE_TEXT_S))
        else:
            self._report_failsafe(mb, report)
        mb.life.to(Phase.PILOT if kind == "pilot_takeover" else Phase.FAILSAFE, f"handed over: {kind} ({st.mode})")

    def _report_failsafe(self, mb: Member, report: dict) -> None:
        """The autopilot_failsafe event, with the failsafe its warnings name (e.g. "Geofence: approaching or
        outside geofence"): at once if they name one, else at the first message that does or FAILSAFE_NAMED_S on."""
        st, since = mb.st, clock() - FAILSAFE_TEXT_S

        def reported(final: bool = False) -> bool:
            said = st.warnings(since=since)
            cause = st.family.failsafe(said)
            if cause is None and not final:
                return False
            self.event("autopilot_failsafe", **report, autopilot_says=said, cause=cause)
            return True

        def settle(final: bool = False) -> None:
            if reported(final):
                st.listeners.discard(settle)
                self.unnamed.pop(st.sysid, None)
                timer.cancel()

        if not reported():
            timer = asyncio.get_running_loop().call_later(FAILSAFE_NAMED_S, settle, True)
            st.listeners.add(settle)
            self.unnamed[st.sysid] = lambda: settle(final=True)

    async def failsafes_named(self) -> None:
        """The failsafe reports still waiting for their warning are written (before the run ends)."""
        await self.until(lambda: not self.unnamed, FAILSAFE_NAMED_S)
        for final in list(self.unnamed.values()):
            final()

    def returned(self) -> None:
        """A lost vehicle reporting again (a link that faded out and came back) is in the hands of whoever flew
        it meanwhile: its autopilot's failsafe or a pilot; or it is down. Never the bridge's again. Judged on a
        heartbeat heard since it was declared lost: positions come back first (10 Hz and more, the heartbeat
        at 1 Hz), and the mode held until then is the one it had before the silence."""
        now = clock()
        for mb in self.fleet:
            st = mb.st
            lost_at = mb.life.history[-1][1]
            if mb.life.phase is not Phase.LOST or now - st.position_wall > self.s.silent_after \
                    or st.heartbeat_wall <= lost_at:
                continue
            whose = Phase.LANDED if not st.armed else Phase.PILOT if st.in_role(Role.PILOT) else Phase.FAILSAFE
            said = st.warnings(since=lost_at)
            self.event("vehicle_back", vehicle=st.sysid, mode=st.mode, armed=st.armed, height=round(st.height, 2),
                       detail="it reports again: no longer commanded", autopilot_says=said,
                       **({"cause": st.family.failsafe(said)} if whose is Phase.FAILSAFE else {}))
            mb.life.to(whose, f"back in {st.mode}" + ("" if st.armed else ", disarmed"))
