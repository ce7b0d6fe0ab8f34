"""PX4's velocity loop inverted (mission.vehicle.response.VelocityInverse), on the emulated PX4 vehicle (its
velocity loop fitted to PX4 SIH: 75 % of a velocity setpoint at once, the rest over 15 s)."""
import numpy as np
import pytest

from mission.vehicle.px4 import Mode
from mission.vehicle.response import VelocityInverse
from sim.vehicle import FRAME_LOCAL_NED, Vehicle

VELOCITY_ONLY = 0b110111000111      # vx, vy, vz; ignore position, acceleration, yaw rate
DT = 0.01                            # the emulated vehicle's step: 5 to a tick
TICK = 0.05                          # the bridge's 20 Hz


def _fly(corrected: bool, wanted, seconds: float, v: Vehicle | None = None,
         loop: VelocityInverse | None = None) -> tuple[Vehicle, list]:
    """A vehicle in offboard sent ``wanted(t)`` (north, east) at 20 Hz for ``seconds``: as wanted, or through
    its velocity loop inverted on the velocity it reports (``loop``: followed from before). Returns the vehicle
    and its (t, north, east, vn, ve) track."""
    if v is None:
        v = Vehicle(1)
        v.arm()
        v.takeoff(10.0)
        for _ in range(1600):
            v.step(DT)
        v.offboard_setpoint(FRAME_LOCAL_NED, VELOCITY_ONLY, (0, 0, 0), (0, 0, 0))
        v.request_mode(Mode.OFFBOARD)
        assert v.mode is Mode.OFFBOARD
    obs = VelocityInverse() if loop is None else loop
    rng = np.random.default_rng(3)
    track, sent = [], np.zeros(2)
    for k in range(int(round(seconds / DT))):
        t = k * DT
        if k % round(TICK / DT) == 0:
            u = np.asarray(wanted(t), dtype=float)
            reported = v.vel[:2] + rng.normal(0.0, 0.03, 2)        # SIH's velocity estimate's noise
            sent = obs.correct(u, reported, TICK, 6.0, corrected)
        v.offboard_setpoint(FRAME_LOCAL_NED, VELOCITY_ONLY, (0, 0, 0), (sent[0], sent[1], 0.0))
        v.step(DT)
        track.append((t, *v.pos[:2], *v.vel[:2]))
    return v, track


@pytest.mark.parametrize("corrected", [False, True])
def test_a_corrected_vehicle_flies_the_velocity_and_stops_where_told(corrected):
    """20 s north at 3 m/s, then 0: uncorrected, PX4's loop flies 2.3-2.7 m/s and runs on 5-7 m after the stop
    (its integral winds down over 15 s); corrected, it flies 3 m/s within 3 s and stops in the distance its
    braking takes (1.5 m from 3 m/s at 3 m/s2, and the response's lag)."""
    loop = VelocityInverse()
    v, track = _fly(corrected, lambda t: (3.0, 0.0), 20.0, loop=loop)
    a = np.array(track)
    speed_5_20 = a[a[:, 0] >= 5.0, 3].mean()
    stop_n = v.pos[0]
    v, after = _fly(corrected, lambda t: (0.0, 0.0), 20.0, v, loop)
    run_on = after[-1][1] - stop_n
    if corrected:
        assert abs(speed_5_20 - 3.0) < 0.05, speed_5_20
        assert 1.4 < run_on < 2.2 and abs(after[-1][3]) < 0.05, run_on
    else:
        assert speed_5_20 < 2.8 and run_on > 4.0, (speed_5_20, run_on)


def test_a_vehicle_carried_on_by_a_long_lane_stops_where_told():
    """20 s of a lane flown as planned (not inverted: PX4's integral winds up), then told to stop, inverted:
    the integral followed meanwhile is taken off at once, and the vehicle stops in its braking distance."""
    loop = VelocityInverse()
    v, _ = _fly(False, lambda t: (3.0, 0.0), 20.0, loop=loop)
    stop_n = v.pos[0]
    v, after = _fly(True, lambda t: (0.0, 0.0), 20.0, v, loop)
    assert 1.0 < after[-1][1] - stop_n < 2.2 and abs(after[-1][3]) < 0.05, after[-1][1] - stop_n


def test_a_correction_does_not_outrun_a_turn():
    """A 90 degree turn at 3 m/s (the acceleration limit takes 1.4 s of it): the corrected vehicle does not
    overshoot the new heading's speed."""
    _, track = _fly(True, lambda t: (3.0, 0.0) if t < 10.0 else (0.0, 3.0), 20.0)
    a = np.array(track)
    after = a[a[:, 0] >= 10.0]
    assert after[:, 4].max() < 3.15 and abs(after[-1, 3]) < 0.05 and abs(after[-1, 4] - 3.0) < 0.05
