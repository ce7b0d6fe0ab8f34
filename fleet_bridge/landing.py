"""The end of a flight: stop everyone in offboard, hold if the operator said so, then land or return; wait until
each is down and disarmed, taken by a pilot, or silent. Nothing here commands a vehicle a pilot or its
failsafe holds."""
from __future__ import annotations

import asyncio

import numpy as np

from .autopilots import Role
from .crew import Crew, Member
from .lifecycle import Phase
from .link import clock
from .steering import Steering

STOP_SPEED = 0.5        # m/s: at the end, vehicles slow below this in offboard before they land ...
STOP_WAIT_S = 5.0       # ... waiting at most this long
HOLD_WAIT_S = 24 * 3600.0   # s: an operator's hold lasts until they land or return the fleet (or a pilot does)


class Ending:
    """The operator's say on how the flight ends: ``action`` (hold, return, land; None: flight.on_end) and an
    event set whenever they speak again (after a hold)."""

    def __init__(self) -> None:
        self.action: str | None = None
        self.spoke = asyncio.Event()


async def come_home(crew: Crew, steering: Steering, ending: Ending) -> None:
    """Stop everyone, hold if the operator said so, then land or return (configurable); wait until landed and
    disarmed. A pilot may take any of them on the way: from then on it is theirs."""
    for mb in crew.fleet:                  # never armed, or down already since it was given up on
        if mb.life.phase in (Phase.CONNECTED, Phase.READY, Phase.OUT) and not mb.st.armed:
            mb.life.to(Phase.LANDED, "never armed" if mb.life.phase is not Phase.OUT else "")
    crew.returned()
    report_lost(crew)
    # a silent one was told to land when it fell silent; a pilot's or a failsafe's is not commanded
    flying = [mb for mb in crew.fleet if (mb.st.armed or not mb.st.landed) and mb.life.commanded]
    if not flying:
        return
    action = await _stop_and_hold(crew, steering, ending, flying)
    flying = [mb for mb in flying if mb.life.commanded]
    crew.event("ending", action=action, vehicles=[mb.sysid for mb in flying])
    await asyncio.gather(*(crew.attempt(mb.link.return_home() if action == "return" else mb.link.land())
                           for mb in flying))
    for mb in flying:
        mb.asked()
        mb.life.to(Phase.LANDING, action)
    await _landed(crew, flying, (Role.RETURN, Role.HOLD) if action == "return" else (Role.LAND, Role.HOLD))


def report_lost(crew: Crew) -> None:
    lost = [mb for mb in crew.fleet if mb.life.phase is Phase.LOST]
    if lost:                               # what the operator must go and find: as last seen
        now = clock()
        crew.event("lost", vehicles={mb.sysid: {
            "armed": mb.st.armed, "alt": round(mb.st.height, 2), "lat": mb.st.lat, "lon": mb.st.lon,
            "silent_s": round(now - mb.st.position_wall, 1)} for mb in lost})


def _all_down(flying: list[Member]) -> bool:
    return not any(mb.st.armed for mb in flying if mb.life.commanded)


async def _stop_and_hold(crew: Crew, steering: Steering, ending: Ending, flying: list[Member]) -> str:
    """Stop in offboard first, then (the operator's hold) hover until told to land or return; the action
    to end with. PX4's Land at speed runs on (6 m from 4.4 m/s, measured), towards the fence; a zero
    velocity setpoint stops it in about 2 m."""
    stopping = [mb for mb in flying if mb.active]
    for mb in flying:
        if mb.active:
            mb.life.to(Phase.ENDING)
        steering.stop(mb)
    missions = [mb for mb in flying if mb.flies is Role.MISSION]     # its autopilot stops flying its lanes
    await asyncio.gather(*(crew.attempt(mb.link.hold()) for mb in missions))
    for mb in missions:
        mb.asked()

    def taken() -> bool:
        for mb in crew.taken((Role.OFFBOARD, Role.HOLD), stopping):
            crew.hand_over(mb)
        return False
    await crew.until(lambda: taken() or all(float(np.hypot(*mb.st.vel_ned[:2])) < STOP_SPEED
                                            for mb in flying if mb.link.streaming), STOP_WAIT_S)
    action = ending.action or crew.s.on_end
    while action == "hold":       # the operator's hold: hover until told to land or return
        held = [mb for mb in flying if mb.life.commanded]
        crew.event("ending", action=action, vehicles=[mb.sysid for mb in held])
        ending.spoke.clear()
        await asyncio.gather(*(crew.attempt(mb.link.hold()) for mb in held))
        await crew.until(lambda: taken() or ending.spoke.is_set() or _all_down(flying), HOLD_WAIT_S)
        if _all_down(flying):
            break
        action = ending.action or crew.s.on_end
    return action


async def _landed(crew: Crew, flying: list[Member], home_modes: tuple[Role, ...]) -> None:
    """Wait until every vehicle sent down is disarmed, taken by a pilot, or silent (lost)."""
    def waiting() -> list[Member]:   # a vehicle that stopped reporting cannot be watched any longer
        now = clock()
        for mb in crew.taken(home_modes, flying):    # a pilot took it on its way down: theirs
            crew.hand_over(mb)
        for mb in flying:
            if not mb.st.armed:
                mb.life.to(Phase.LANDED)
        return [mb for mb in flying if mb.life.phase is Phase.LANDING
                and now - mb.st.position_wall < crew.s.silent_after]
    await crew.until(lambda: not waiting(), crew.s.land_timeout)
    watched = waiting()
    for mb in flying:       # armed, and stopped reporting on its way down: lost (what is still watched and
        if mb.life.phase is Phase.LANDING and mb not in watched:     # armed stays landing: not seen down)
            mb.life.to(Phase.LOST, "silent while landing")
    crew.event("landed", vehicles={mb.sysid: {"armed": mb.st.armed, "alt": round(
        mb.st.height if mb.st.landed_height is None else mb.st.landed_height, 2)} for mb in flying})
