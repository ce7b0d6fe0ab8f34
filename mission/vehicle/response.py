"""How a PX4 multirotor's horizontal velocity answers an offboard setpoint: the model flights are planned with.

Fitted to the real PX4 SITL (SIH) in the same scripted session (tests/conformance.py) and used by the
emulated vehicle (sim.vehicle), the planner's rollouts and a lane plan's compiled flight (``fly_lanes``).
No I/O: a real flight's planner imports it as the emulator does.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numba import njit

from mission.coverage.paths import steer

TAU = 0.35            # s, velocity response where a trajectory leads it (missions, position-controlled modes)
# To velocity-only offboard setpoints PX4 answers with its velocity PID alone (PositionControl::_velocityControl:
# acceleration = MPC_XY_VEL_P_ACC 1.8 x the error, damped by MPC_XY_VEL_D_ACC 0.2, against SIH's drag), limited
# by tilt only: MPC_ACC_HOR bounds its trajectory generators, not offboard setpoints. Fitted on PX4 SIH
# (tests/bench/response_fit.py, 2026-12-25): this lag and no acceleration limit that binds halve the model's
# error over 18 whole probe flights (0.49 against 0.91 m/s RMS) and over the conformance step and stop (0.13
# against 0.21 m/s)
TAU_VELOCITY = 0.7    # s
ACC_TILT = 9.81       # m/s2: g tan(MPC_TILTMAX_AIR 45 deg)
# Measured on the PX4 SITL (SIH) build with the same scripted session (tests/conformance.py):
VEL_FF = 0.75         # a horizontal velocity target is first reached to this fraction (2.3 of 3 m/s in 2 s) ...
VEL_TI = 15.0         # s ... and the rest is closed slowly (2.43 m/s after 5 s)
OBSERVE_S = 2.0       # s: VelocityInverse's integral pulled towards the reported velocity's (PX4 SIH's closes
                      # faster than VEL_TI on 97 m lanes: 4.6 m/s mid-lane, the model 4.3) ...
OVERSHOOT = 0.02      # ... and its push beyond u gone once the vehicle reports this much more speed along u
ACC_HOR = 3.0         # m/s2: PX4's MPC_ACC_HOR default (mission.vehicle.px4.PARAMS)
XY_VEL_MAX = 12.0     # m/s: PX4's MPC_XY_VEL_MAX default
# PX4 SIH's horizontal position estimate wanders off the integral of its velocity: a low-passed OU error, std
# WANDER_PER_MS per m/s of speed, time constant WANDER_TAU_S (fitted on the orchard's lanes: sim.estimate).
# A flight steers and covers on the reported positions, so a flight's prediction flies it too.
WANDER_PER_MS, WANDER_TAU_S = 0.29, 5.0
WANDER_SEED = 26      # one draw for every plan the planner compares (common random numbers)


class LowPassedOU:
    """An Ornstein-Uhlenbeck error low-passed once, both with time constant ``tau``: smooth from message to
    message, wandering over a few tau. ``step`` takes its std (scalar, or per row)."""

    def __init__(self, tau: float, shape: tuple[int, ...]):
        self.tau = tau
        self.drive = np.zeros(shape)
        self.value = np.zeros(shape)

    def step(self, dt: float, std: float | np.ndarray, noise: np.ndarray) -> None:
        """One step with standard normal ``noise`` of the value's shape."""
        a = math.exp(-dt / self.tau)
        # the low-pass halves the OU's variance: its std is sqrt(2) times the wander's
        self.drive = a * self.drive + math.sqrt(2.0) * np.asarray(std) * math.sqrt(1 - a * a) * noise
        self.value += (self.drive - self.value) * (1 - a)


@njit("void(f8[:, ::1], f8[:, ::1], f8[:, ::1], f8, f8, f8, b1, f8)", cache=True, nogil=True)
def horizontal_step(vel: np.ndarray, vint: np.ndarray, target: np.ndarray, dt: float, acc_max: float,
                    vel_max: float, velocity_only: bool, tau: float) -> None:
    """One step of the horizontal velocity response of n vehicles, in place on vel and vint (n, 2): the
    target cut to vel_max, first-order (time constant tau) towards it with the acceleration limit. To
    velocity-only setpoints PX4 SIH (measured) first reaches VEL_FF of the target and closes the rest slowly
    (the integral ``vint``, the same slowing down as speeding up); position-controlled modes close their own
    error (vint is reset). Compiled: every emulated vehicle takes this step 50 times a simulated second."""
    lim = acc_max * dt
    gain = min(1.0, dt / tau)
    for i in range(vel.shape[0]):
        hx, hy = target[i, 0], target[i, 1]
        hs = math.hypot(hx, hy)
        if hs > vel_max:
            hx, hy = hx * vel_max / hs, hy * vel_max / hs
        if velocity_only:
            vint[i, 0] += (hx - vel[i, 0]) * dt / VEL_TI
            vint[i, 1] += (hy - vel[i, 1]) * dt / VEL_TI
            hx, hy = VEL_FF * hx + vint[i, 0], VEL_FF * hy + vint[i, 1]
        else:
            vint[i, 0] = vint[i, 1] = 0.0
        dx, dy = (hx - vel[i, 0]) * gain, (hy - vel[i, 1]) * gain
        ah = math.hypot(dx, dy)
        if ah > lim:
            dx, dy = dx * lim / ah, dy * lim / ah
        vel[i, 0] += dx
        vel[i, 1] += dy


def velocity_loop(offboard_velocity: bool, acc_hor: float = ACC_HOR) -> tuple[float, float]:
    """(lag s, acceleration limit m/s2) of PX4's velocity loop: velocity-only offboard setpoints meet it alone,
    limited by tilt; anything else follows a trajectory at MPC_ACC_HOR (``acc_hor``)."""
    return (TAU_VELOCITY, ACC_TILT) if offboard_velocity else (TAU, acc_hor)


class OffboardResponse:
    """N vehicles' horizontal response to offboard setpoints: ``v = response(v, u, dt)``. Velocity-only
    setpoints go through PX4's velocity loop alone (TAU_VELOCITY, ACC_TILT): as they are, it first reaches VEL_FF
    of u; sent through the loop inverted (VelocityInverse: a plan's lanes, and with ``corrected`` everything
    else), it reaches u. Trajectory setpoints (position with u fed forward) reach u, the position loop closing
    the lag. ``on_lanes``: whether the vehicles fly a plan's lanes now (the flight's rollout says so)."""

    def __init__(self, n: int, velocity_only: bool = True, acc: float | None = None, vmax: float = XY_VEL_MAX,
                 wander: float = WANDER_PER_MS, seed: int = WANDER_SEED, corrected: bool = False):
        """``acc``: the acceleration limit (None: the setpoint kind's); ``wander``: the reported position's
        wander, m per m/s of speed (0: reported where it is); ``seed`` its draw (the planner's one draw for
        every plan, unless another is asked for); ``corrected``: velocity setpoints inverted off the lanes too
        (flight.velocity_correction)."""
        self.tau, limit = velocity_loop(velocity_only)
        self.acc = float(limit if acc is None else acc)
        self.vmax = float(vmax)
        self.vint = np.zeros((n, 2))
        self.velocity_only = velocity_only
        self.corrected = corrected
        self.on_lanes = True
        self.wander_per_ms = float(wander)
        self._ou = LowPassedOU(WANDER_TAU_S, (n, 2))
        self.seed = seed
        self._rng = np.random.default_rng(seed)

    @property
    def short(self) -> bool:
        """Whether the vehicles fall short of u as PX4's velocity loop does (velocity setpoints not inverted)."""
        return self.velocity_only and not (self.on_lanes or self.corrected)

    def reported(self, p: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """Where the vehicles at ``p`` flying ``v`` say they are, one tick on."""
        if self.wander_per_ms == 0.0:
            return p
        speed = np.hypot(v[:, 0], v[:, 1])[:, None]
        self._ou.step(dt, self.wander_per_ms * speed, self._rng.standard_normal(self._ou.value.shape))
        return p + self._ou.value

    def redraw(self, draw: int) -> None:
        """Another draw of the wander (``draw`` 0 is the seed's own): the planner's AACC is rolled under several."""
        self.seed = self.seed if draw == 0 else int(np.random.SeedSequence([self.seed, draw]).generate_state(1)[0])
        self._rng = np.random.default_rng(self.seed)

    def noise(self, n_ticks: int) -> np.ndarray:
        """The standard normals ``reported`` would draw over n_ticks (for the compiled fly_lanes)."""
        return np.random.default_rng(self.seed).standard_normal((n_ticks, *self._ou.value.shape))

    def __call__(self, v: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        v = np.array(v, dtype=float)
        horizontal_step(v, self.vint, np.ascontiguousarray(u, dtype=float), dt, self.acc, self.vmax,
                        self.short, self.tau)
        return v


class VelocityInverse:
    """PX4's velocity loop inverted, for one vehicle's velocity-only setpoints: PX4 (SIH, measured) reaches
    VEL_FF of a velocity setpoint at once and closes the rest with an integral, the same slowly when told to
    stop, so a vehicle the safety filter brakes runs on for seconds. The integral is followed as the model keeps
    it (the setpoint sent less the velocity reported, over VEL_TI), pulled over OBSERVE_S towards what the
    reported velocity says it is (an observer: PX4's own integral closes faster than VEL_TI, and followed open
    loop it had PX4 SIH fly 5 m/s lanes at 5.2-5.3 m/s), and the setpoint sent is the one the loop turns into
    the wanted velocity: (u - integral) / VEL_FF, its push held to u (``_held_to``). (A disturbance observer
    that took the whole shortfall as independent of the setpoint kept pushing a vehicle on for a second after
    the filter stopped it at the box's edge: the shortfall falls with the setpoint at once; here only the
    integral is observed.)"""

    def __init__(self) -> None:
        self.integral = np.zeros(2)
        self.sent = np.zeros(2)
        self.expected: np.ndarray | None = None     # the velocity the model expects the vehicle to report

    def correct(self, u: np.ndarray, v: np.ndarray, dt: float, cap: float, invert: bool = True) -> np.ndarray:
        """The setpoint to send for a wanted ``u`` with the vehicle reporting ``v``, a tick of ``dt`` after the
        last; its length at most ``cap``. ``invert`` False: ``u`` as it is, the integral still followed (it winds
        up over a long leg, and the vehicle runs on with it after)."""
        v = np.asarray(v, dtype=float)
        if self.expected is None:
            self.expected = v.copy()
        self.integral += (self.sent - v) * (dt / VEL_TI)
        self.expected += (VEL_FF * self.sent + self.integral - self.expected) * min(1.0, dt / TAU_VELOCITY)
        self.integral += (v - self.expected) * (dt / OBSERVE_S)
        sent = np.array(u, dtype=float)
        if invert:
            sent = _held_to(u, v, (sent - self.integral) / VEL_FF)
            speed = float(np.hypot(*sent))
            if speed > cap:
                sent = sent * (cap / speed)
        self.sent = sent
        return sent


def _held_to(u: np.ndarray, v: np.ndarray, sent: np.ndarray) -> np.ndarray:
    """``sent`` with its push beyond ``u`` along u tapered off as the reported ``v`` along u goes from u to
    (1 + OVERSHOOT) u: observed, PX4's faster integral still carried SIH 2-4 % past u mid-lane (5.1-5.2 m/s
    at 5). A push that brakes, or one across u (a turn), is kept whole."""
    u = np.asarray(u, dtype=float)
    speed = float(np.hypot(*u))
    if speed == 0.0:
        return sent
    along = u / speed
    push = float((sent - u) @ along)
    if push <= 0.0:
        return sent
    keep = min(1.0, max(0.0, (speed * (1.0 + OVERSHOOT) - float(v @ along)) / (OVERSHOOT * speed)))
    return sent - along * push * (1.0 - keep)


class Lanes(NamedTuple):
    """A lane plan as the follower reads it: waypoints (N, W, 2), padded, and each path's length (N,)."""

    way: np.ndarray
    lengths: np.ndarray


class Steering(NamedTuple):
    """How a flight steers: the speed limit, the tick and the look-ahead on the reported velocity."""

    u_max: float
    dt: float
    lookahead: float


class Airframe(NamedTuple):
    """OffboardResponse's parameters and its velocity integral (N, 2), advanced in place."""

    acc: float
    vmax: float
    short: bool             # OffboardResponse.short
    vint: np.ndarray
    wander: float
    tau: float


_FLY_LANES = numba.types.int64(*(numba.typeof(e) for e in (
    Lanes(np.zeros((1, 1, 2)), np.zeros(1, np.int64)), np.zeros((1, 2)), Steering(0.0, 0.0, 0.0),
    Airframe(0.0, 0.0, False, np.zeros((1, 2)), 0.0, 0.0), np.zeros((1, 1, 2)), np.zeros((1, 1, 2)))))


@njit(_FLY_LANES, cache=True, nogil=True)
def _fly_lanes(lanes: Lanes, start: np.ndarray, steering: Steering, airframe: Airframe, noise: np.ndarray,
               track: np.ndarray) -> int:
    """The flight of a lane plan by vehicles with this response, steered on p + v lookahead, written into
    ``track`` (n_ticks, N, 2) as they report it (their position wandering ``airframe.wander`` m per m/s,
    driven by the standard normals ``noise`` (n_ticks, N, 2), as OffboardResponse.reported); returns the tick
    after which every drone is done (n_ticks if not). The flight's own follower (mission.coverage.paths.steer) and
    OffboardResponse tick by tick, compiled (the planner screens dozens of plans this way before take-off)."""
    way, lengths = lanes.way, lanes.lengths
    u_max, dt, lookahead = steering.u_max, steering.dt, steering.lookahead
    n = way.shape[0]
    p = start.copy()
    seen = start.copy()
    v = np.zeros((n, 2))
    u = np.zeros((n, 2))
    q = np.zeros((n, 2))
    drive = np.zeros((n, 2))
    err = np.zeros((n, 2))
    a = math.exp(-dt / WANDER_TAU_S)
    gain = math.sqrt(2.0) * math.sqrt(1 - a * a)
    frm = start.copy()
    nxt = np.zeros(n, np.int64)
    for k in range(track.shape[0]):
        track[k] = seen
        for i in range(n):
            q[i, 0], q[i, 1] = seen[i, 0] + lookahead * v[i, 0], seen[i, 1] + lookahead * v[i, 1]
        steer(way, lengths, frm, nxt, q, u_max, dt, u)
        if np.all(nxt >= lengths):
            return k + 1
        horizontal_step(v, airframe.vint, u, dt, airframe.acc, airframe.vmax, airframe.short, airframe.tau)
        for i in range(n):
            p[i, 0] += v[i, 0] * dt
            p[i, 1] += v[i, 1] * dt
            std = airframe.wander * math.hypot(v[i, 0], v[i, 1])
            for d in range(2):
                drive[i, d] = a * drive[i, d] + std * gain * noise[k, i, d]
                err[i, d] += (drive[i, d] - err[i, d]) * (1 - a)
                seen[i, d] = p[i, d] + err[i, d]
    return track.shape[0]


def fly_lanes(lanes: Lanes, start: np.ndarray, steering: Steering, response: OffboardResponse,
              n_ticks: int) -> tuple[np.ndarray, int]:
    """The reported track (n_ticks, N, 2) of ``response``'s vehicles flying the lanes from ``start``, and the
    tick after which every one is done (n_ticks if not); response.vint is advanced."""
    track = np.empty((n_ticks, len(start), 2))
    airframe = Airframe(response.acc, response.vmax, response.short, response.vint, response.wander_per_ms,
                        response.tau)
    last = _fly_lanes(lanes, np.ascontiguousarray(start, dtype=float), steering, airframe,
                      response.noise(n_ticks), track)
    return track, int(last)
