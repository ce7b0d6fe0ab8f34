"""What the bridge does, each coverage tick, about what a vehicle reports: messages it does not believe,
setpoints it could not send, a GPS lost, a low battery, OFFBOARD confirmed, left or never shown."""
from __future__ import annotations

from .autopilots import Role
from .crew import Crew, Member
from .lifecycle import Out, Phase
from .link import TIME_JUMP_S, clock

TRUST_REPORT_S = 5.0   # s between reports of dropped or disbelieved messages, per vehicle
OFFBOARD_CONFIRM_S = 3.0   # s for a vehicle to report OFFBOARD after the request (heartbeats are 1 Hz) ...
OFFBOARD_TRIES = 3         # ... requests before it is given up (PX4 SITL left one in HOLD after the first, 1 in 3)
GPS_LOST_S = 1.0   # s without a 3-D fix before a vehicle's positions are no longer flown on


def trust(crew: Crew, mb: Member) -> None:
    """Report, at most every TRUST_REPORT_S per vehicle, messages and positions that were not believed and
    setpoints that could not be sent."""
    ln, st = mb.link, mb.st
    new = (ln.untrusted - mb.seen_untrusted, st.rejected_positions - mb.seen_rejected,
           ln.stream_faults - mb.seen_stream_faults)
    if not any(new) or clock() - mb.trust_wall < TRUST_REPORT_S:
        return
    if new[0]:
        crew.event("untrusted_sender", vehicle=st.sysid, dropped=new[0], total=ln.untrusted,
                   detail="messages claiming this vehicle from another address")
    if new[1]:
        crew.event("position_rejected", vehicle=st.sysid, rejected=new[1], total=st.rejected_positions,
                   detail=f"vehicle time jumped more than {TIME_JUMP_S} s")
    if new[2]:
        crew.event("stream_fault", vehicle=st.sysid, faults=ln.stream_faults, error=ln.stream_error,
                   detail="a setpoint could not be sent; the stream goes on (the autopilot's offboard-loss "
                          "failsafe takes the vehicle if it stays silent)")
    mb.seen_untrusted, mb.seen_rejected, mb.seen_stream_faults = ln.untrusted, st.rejected_positions, \
        ln.stream_faults
    mb.trust_wall = clock()


async def check(crew: Crew, members: list[Member]) -> None:
    """Each member's reports judged, in this order: a lost vehicle back, then per member its trust, a GPS lost
    (out, landed), a low battery (out, sent home), and OFFBOARD seen, left (handed over), or never shown
    (asked again up to OFFBOARD_TRIES times, then out and landed); the same for a mission flown by the
    autopilot (plan.execution = "mission")."""
    crew.returned()
    for mb in members:
        trust(crew, mb)
        st = mb.st
        if st.gps_fix < 3 and clock() - st.gps_wall > GPS_LOST_S:
            # PX4 dead-reckons on and lands by itself once its estimate times out (SIH: 5.6 s, measured)
            crew.drop(mb, Out.GPS_LOST, f"GPS lost (fix type {st.gps_fix} for {GPS_LOST_S:g} s): landing")
            await crew.attempt(mb.link.land())
        elif st.battery < crew.s.battery_home:
            crew.drop(mb, Out.LOW_BATTERY, f"low battery {100 * st.battery:.0f} %: returning home")
            await crew.attempt(mb.link.return_home())
        elif st.heartbeat_wall <= mb.offboard_wall:
            continue                      # no heartbeat since offboard (or its mission) was requested
        elif mb.covering():
            mb.life.to(Phase.IN_COVERAGE)
        elif mb.life.phase is Phase.IN_COVERAGE:   # it covered, and left that mode without the bridge asking
            crew.hand_over(mb)
        elif clock() - mb.offboard_wall > OFFBOARD_CONFIRM_S and st.in_role(Role.PILOT):
            crew.hand_over(mb)            # a pilot took it before it ever showed OFFBOARD
        elif clock() - mb.offboard_wall > OFFBOARD_CONFIRM_S and mb.offboard_tries < OFFBOARD_TRIES:
            mb.offboard_tries += 1        # accepted but not shown (PX4 SITL left one in HOLD): ask again
            crew.event("retry", vehicle=st.sysid, step="offboard", attempt=mb.offboard_tries,
                       error=f"still in {st.mode} {OFFBOARD_CONFIRM_S:g} s after the request")
            mb.offboard_wall = clock()
            await crew.attempt(mb.link.start_offboard() if mb.flies is Role.OFFBOARD else mb.link.start_mission())
        elif clock() - mb.offboard_wall > OFFBOARD_CONFIRM_S:
            crew.drop(mb, Out.NO_OFFBOARD, f"never confirmed {mb.flies.name} (mode {st.mode}, {mb.offboard_tries} "
                                           "requests)")
            await crew.attempt(mb.link.land())
