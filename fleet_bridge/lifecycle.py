"""One vehicle's lifecycle in a mission, as a table of phases and the reports that move it.

The manager moves each vehicle along FLOW on what its autopilot reports (HEARTBEAT mode and armed
state, heights, landed state), and the mission's outcome is computed from where every vehicle ended
(``outcome``), never from the wording of an event. From any phase that is not final a vehicle may
leave the bridge's hands (ESCAPES): a pilot or a ground station takes it, the autopilot's own failsafe
does, its link falls silent, or the bridge gives up on it. A vehicle in a pilot's or a failsafe's
hands is never commanded again.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum, StrEnum

from .link import clock


class Phase(StrEnum):
    CONNECTED = "connected"       # its telemetry arrives
    READY = "ready"               # pre-arm checks pass and every state the preflight judges is heard
    ARMED = "armed"
    TAKING_OFF = "taking_off"
    AT_ALTITUDE = "at_altitude"   # within climb_tolerance of z_c
    IN_COVERAGE = "in_coverage"   # OFFBOARD, flown by the coverage controller
    ENDING = "ending"             # stopping in offboard, or holding for the operator, before it is sent down
    LANDING = "landing"           # told to land or return
    LANDED = "landed"             # on the ground and disarmed (or never armed)
    PILOT = "pilot"               # a pilot or a ground station switched its mode
    FAILSAFE = "failsafe"         # the autopilot's own failsafe switched its mode
    LOST = "lost"                 # no position reports for silent_after
    OUT = "out"                   # the bridge gave up on it (Out says why) and sent it down


class Out(Enum):
    """Why the bridge gave up on a vehicle (Phase.OUT)."""

    LOW_BATTERY = "low_battery"         # sent home: out, but in safe hands
    GPS_LOST = "gps_lost"               # landed where it is (PX4 does the same seconds later): safe hands too
    NOT_AT_ALTITUDE = "not_at_altitude"
    NO_OFFBOARD = "no_offboard"
    REFUSED = "refused"                 # a step it did not take (arm, take-off, offboard)


P = Phase
# (from, to, the report that moves it): the whole main flow, read top to bottom
FLOW: tuple[tuple[Phase, Phase, str], ...] = (
    (P.CONNECTED, P.READY, "the preflight gate passes: pre-arm checks, GPS, home, battery, landed state"),
    (P.READY, P.ARMED, "HEARTBEAT armed"),
    (P.READY, P.AT_ALTITUDE, "resuming: it reports armed and airborne"),
    (P.ARMED, P.TAKING_OFF, "mode TAKEOFF, or climbing above 0.5 m"),
    (P.TAKING_OFF, P.AT_ALTITUDE, "height within climb_tolerance of z_c"),
    (P.AT_ALTITUDE, P.IN_COVERAGE, "HEARTBEAT mode OFFBOARD after the request"),
    (P.IN_COVERAGE, P.ENDING, "the coverage ended (done, time limit, operator, no vehicles)"),
    (P.AT_ALTITUDE, P.ENDING, "the mission ended before its coverage started"),
    (P.READY, P.ENDING, "the mission ended while it armed"),
    (P.ARMED, P.ENDING, "the mission ended before its take-off"),
    (P.TAKING_OFF, P.ENDING, "the mission ended during its take-off"),
    (P.ENDING, P.LANDING, "told to land or return"),
    (P.OUT, P.LANDING, "told to land or return"),
    (P.OUT, P.LANDED, "HEARTBEAT disarmed (sent down when it was given up on)"),
    (P.LANDING, P.LANDED, "HEARTBEAT disarmed"),
    (P.READY, P.LANDED, "the mission ended before it armed"),
    (P.CONNECTED, P.LANDED, "the mission ended before it was ready"),
    (P.LOST, P.FAILSAFE, "it reports again, armed: its autopilot's failsafe flew it meanwhile"),
    (P.LOST, P.PILOT, "it reports again, armed, in a pilot's mode"),
    (P.LOST, P.LANDED, "it reports again, disarmed"),
)
ESCAPES = (P.PILOT, P.FAILSAFE, P.LOST, P.OUT)        # reachable from any phase that is not final
FINAL = (P.LANDED, P.PILOT, P.FAILSAFE)       # nothing moves a vehicle out of these
FLYING = (P.CONNECTED, P.READY, P.ARMED, P.TAKING_OFF, P.AT_ALTITUDE, P.IN_COVERAGE, P.ENDING)   # the bridge's
_NEXT: dict[Phase, set[Phase]] = {}
for _a, _b, _ in FLOW:
    _NEXT.setdefault(_a, set()).add(_b)


SAFE_OUT = (Out.LOW_BATTERY, Out.GPS_LOST)     # given up on, but brought down as its autopilot would


class LifecycleError(RuntimeError):
    """A transition the table does not have: a bug in the manager, not a vehicle's fault."""


@dataclass
class Lifecycle:
    """Where one vehicle is, how it got there and, once out, why."""

    phase: Phase = P.CONNECTED
    out: Out | None = None
    why: str = ""
    history: list[tuple[Phase, float]] = field(default_factory=lambda: [(P.CONNECTED, clock())])
    on_change: Callable[[Phase, Phase, str], None] | None = None

    def to(self, phase: Phase, why: str = "", out: Out | None = None) -> bool:
        """Move to ``phase``; False (and nothing changes) once the vehicle is in a final phase or already
        there. An escape is allowed from any phase that is not final; a move FLOW lacks raises."""
        if self.phase in FINAL or self.phase is phase:
            return False
        if self.phase is P.LOST and phase not in _NEXT[P.LOST]:
            return False                  # silent: nothing but its own reports moves it
        if phase not in ESCAPES and phase not in _NEXT.get(self.phase, ()):
            raise LifecycleError(f"no transition {self.phase} -> {phase}")
        old, self.phase = self.phase, phase
        if phase is P.OUT:
            self.out = out or Out.REFUSED
        if why:
            self.why = why
        self.history.append((phase, clock()))
        if self.on_change is not None:
            self.on_change(old, phase, why)
        return True

    @property
    def commanded(self) -> bool:
        """The bridge still commands it (an OUT vehicle only to come down)."""
        return self.phase in FLYING or self.phase in (P.OUT, P.LANDING)

    @property
    def active(self) -> bool:
        """Flown by the mission: in the coverage partition (or on its way into it)."""
        return self.phase in FLYING

    @property
    def handed_over(self) -> bool:
        return self.phase in (P.PILOT, P.FAILSAFE)

    @property
    def reached(self) -> set[Phase]:
        return {p for p, _ in self.history}


class Outcome(StrEnum):
    """summary.json's outcome."""

    COMPLETED = "completed"
    ABORTED = "aborted"
    VEHICLES_LOST = "vehicles_lost"
    INCOMPLETE = "incomplete"
    SORTIE_DONE = "sortie_done"


def outcome(lives: list[Lifecycle], aborted: bool, covered: bool, sortie_over: bool) -> Outcome:
    """The mission's outcome from where its vehicles ended.

    aborted: the operator or a signal ended it. vehicles_lost: a vehicle fell silent. incomplete: a
    vehicle the bridge gave up on (but for SAFE_OUT), one not seen landed, or the coverage cut short
    (``covered`` False: no vehicle left to fly it to its end, a controller fault, a tick overrun).
    completed: every vehicle landed and disarmed, or in safe hands (a pilot, the autopilot's failsafe, a
    low-battery return or GPS-loss landing); sortie_done: the same, with this battery load's coverage flown
    and the mission going on after a battery swap.
    """
    if aborted:
        return Outcome.ABORTED
    if any(lf.phase is P.LOST for lf in lives):
        return Outcome.VEHICLES_LOST
    def safe(lf: Lifecycle) -> bool:
        return lf.out in (None, *SAFE_OUT) and (lf.phase in (P.LANDED, P.PILOT, P.FAILSAFE)
                                                      or lf.phase is P.OUT)   # a low-battery return, on its way
    if not covered or not all(safe(lf) for lf in lives):
        return Outcome.INCOMPLETE
    return Outcome.SORTIE_DONE if sortie_over else Outcome.COMPLETED


def table() -> str:
    """FLOW as markdown (the README's lifecycle table)."""
    rows = ["| from | to | on |", "|---|---|---|"]
    rows += [f"| {a} | {b} | {why} |" for a, b, why in FLOW]
    rows.append(f"| any but {', '.join(FINAL)} | {', '.join(ESCAPES)} | a mode the bridge did not ask for "
                "(pilot or failsafe), silence, or the bridge giving up |")
    return "\n".join(rows)
