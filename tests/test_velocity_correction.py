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


def _pid_loop(kp: float = 1.8, ki: float = 0.4, drag: float = 0.6):
    """A velocity PID against linear drag, the loop PX4 runs (MPC_XY_VEL_P_ACC 1.8, MPC_XY_VEL_I_ACC 0.4):
    its P part alone reaches kp / (kp + drag) = 75 % of a setpoint, as VEL_FF says, but its integral closes
    the rest in seconds, not over VEL_TI. Returns step(setpoint, dt) -> velocity (2,)."""
    state = {"i": np.zeros(2), "v": np.zeros(2)}

    def step(sp: np.ndarray, dt: float) -> np.ndarray:
        e = sp - state["v"]
        state["i"] = state["i"] + ki * e * dt
        state["v"] = state["v"] + (kp * e + state["i"] - drag * state["v"]) * dt
        return state["v"]
    return step


def test_the_inverse_observes_a_loop_whose_integral_is_faster_than_the_model():
    """Back and forth on 20 s lanes at 5 m/s through a loop whose integral closes much faster than the model's
    (PX4 SIH's does: it flew the orchard's lanes at 4.6 m/s mid-lane uncorrected, the model 4.3): the inverse
    follows that integral by the velocity reported and holds its push to u, so the lanes are flown at 5 m/s,
    not the 6.2 m/s an integral followed by the model alone pushes this loop to, nor the 5.3 m/s after a turn
    of the observer alone (PX4 SIH, observed: 5.1-5.2 m/s)."""
    loop, inverse, step = _pid_loop(ki=0.8), VelocityInverse(), 0.01
    sent, v, speeds = np.zeros(2), np.zeros(2), []
    for k in range(int(80 / step)):
        t = k * step
        heading = 1.0 if (t // 20) % 2 == 0 else -1.0
        if k % round(TICK / step) == 0:
            sent = inverse.correct(np.array([0.0, 5.0 * heading]), v.copy(), TICK, 10.0)
        v = loop(sent, step)
        speeds.append((t % 20, heading * v[1]))
    a = np.array(speeds)
    on_lane = a[a[:, 0] >= 3.0, 1]                  # up to speed 3 s into a lane ...
    assert abs(on_lane.mean() - 5.0) < 0.05 and on_lane.min() > 4.4, (on_lane.mean(), on_lane.min())
    assert a[:, 1].max() < 5.15, a[:, 1].max()      # ... and never past it, a turn's push included
