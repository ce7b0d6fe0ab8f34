"""One scripted session against a PX4-like vehicle, to hold the emulator to the real PX4 (SITL, SIH).

The same script runs through the bridge's raw pymavlink link against either:
connect, message rates, parameters, offboard entry without a setpoint stream,
arm and take off, offboard entry with one, a velocity step, offboard loss
(the autopilot's own failsafe), return to launch until disarmed. It returns
what an operator or the bridge would see: mode sequence, command results,
timings and the velocity response. ``compare`` states the tolerances.
"""
from __future__ import annotations

import asyncio
import contextlib

import numpy as np
from pymavlink.dialects.v20 import common as mav

from fleet_bridge.link import LinkError, clock
from fleet_bridge.mavlink_link import MavlinkLink

STEP_SPEED = 3.0       # m/s north
STEP_S = 5.0
TAKEOFF_ALT = 5.0


async def _sample(link: MavlinkLink, seconds: float, out: list, modes: list) -> None:
    """Record (t, vn, ve, alt, mode) at every position report for a while; modes as they change."""
    end = clock() + seconds
    while clock() < end:
        await link.state.next_position(0.5)
        st = link.state
        out.append((clock(), st.vel_ned[0], st.vel_ned[1], st.height, st.mode))
        if not modes or modes[-1] != st.mode:
            modes.append(st.mode)


async def _until(link: MavlinkLink, cond, timeout: float, samples: list, modes: list) -> float | None:
    """Seconds until cond() holds (sampling meanwhile), None on timeout."""
    t0 = clock()
    while clock() - t0 < timeout:
        if cond():
            return round(clock() - t0, 2)
        await _sample(link, 0.1, samples, modes)
    return None


async def _result(coro) -> str:
    try:
        await coro
        return "ACCEPTED"
    except LinkError as e:
        return str(e).rsplit(": ", 1)[-1]


def step_response(samples: list, t0: float, target: float) -> dict:
    """Time to 63 % of the target (the response's time constant), overshoot and top speed after a step at t0.

    (PX4 SIH reaches about 80 % of a 3 m/s step within the 5 s: a 10-90 % rise time is undefined there.)
    """
    a = np.array([(t - t0, vn) for t, vn, *_ in samples if t >= t0])
    if len(a) < 3:
        return {"t63_s": None, "overshoot": None, "top_speed": None}
    t, v = a[:, 0], a[:, 1]
    idx = np.flatnonzero(v >= 0.63 * target)
    return {"t63_s": round(float(t[idx[0]]), 2) if idx.size else None,
            "overshoot": round(float(v.max()) / target - 1, 3), "top_speed": round(float(v.max()), 2)}


async def _arm(link: MavlinkLink, samples: list, modes: list) -> tuple[str, float]:
    """ARM, asked again for up to 15 s (PX4 settles its heading after start): the last answer and the wait."""
    t_arm = clock()
    result = await _result(link.arm())
    while result != "ACCEPTED" and clock() - t_arm < 15:
        await _sample(link, 0.5, samples, modes)
        result = await _result(link.arm())
    return result, round(clock() - t_arm, 1)


async def _offboard(link: MavlinkLink, samples: list, modes: list) -> str:
    """OFFBOARD from a hover, a zero velocity streaming, and a second more once a heartbeat shows it (they are
    1 Hz and late on a loaded machine: a fixed wait read a stale HOLD once (CI, 2026-12-25), ended the fence
    session's breach before it began and left PX4 in offboard without setpoints); the autopilot's answer."""
    link.set_velocity(0.0, 0.0, 0.0)
    result = await _result(link.start_offboard())
    await _until(link, lambda: link.state.mode == "OFFBOARD", 5, samples, modes)
    await _sample(link, 1.0, samples, modes)
    return result


@contextlib.asynccontextmanager
async def _vehicle(url: str):
    """The session's link to the vehicle, connected; whatever happens, the vehicle ends landed."""
    link = MavlinkLink(url)
    await link.connect(timeout=20)
    try:
        yield link
    finally:
        if link.state.armed:
            try:
                await link.land()
            except LinkError:
                pass
        await link.close()


def _north(link: MavlinkLink) -> float:
    """Metres north of home (a flat-earth approximation, fine over a few tens of metres)."""
    return (link.state.lat - link.state.home[0]) * 111_320.0


async def session(url: str) -> dict:
    """The scripted session against the vehicle on ``url`` (pymavlink backend); the vehicle ends landed."""
    samples: list = []
    modes: list = []
    out: dict = {}
    async with _vehicle(url) as link:
        if link.state.mode != "HOLD":      # a vehicle used before (PX4 restores the last chosen mode)
            await _result(link.hold())
            await _sample(link, 1.5, samples, [])
        modes.append(link.state.mode)
        # the bridge asks for 20 Hz positions at connect; count what arrives
        p0, t0 = link.state.positions, clock()
        beats = 0
        end = t0 + 3.0
        while clock() < end:
            hb = link.state.heartbeat_wall
            await asyncio.sleep(0.05)
            beats += link.state.heartbeat_wall != hb
        out["position_hz"] = round((link.state.positions - p0) / (clock() - t0), 1)
        out["heartbeat_hz"] = round(beats / (clock() - t0), 1)
        out["COM_OF_LOSS_T"] = await link.get_param("COM_OF_LOSS_T", False)
        out["COM_OBL_RC_ACT"] = await link.get_param("COM_OBL_RC_ACT", True)
        out["ready_s"] = await _until(link, lambda: link.state.prearm_ok, 20, samples, modes)
        out["offboard_without_stream"] = await _result(link.command(
            mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, retries=1))
        await _sample(link, 1.0, samples, modes)
        out["mode_after_offboard_without_stream"] = link.state.mode
        if link.state.mode != "HOLD":
            await _result(link.hold())
            await _sample(link, 1.2, samples, modes)      # heartbeats are 1 Hz: let the mode show
        out["arm"], out["arm_wait_s"] = await _arm(link, samples, modes)
        out["takeoff"] = await _result(link.takeoff(TAKEOFF_ALT))
        t_climb = clock()
        out["climb_s"] = await _until(link, lambda: link.state.height >= TAKEOFF_ALT - 0.3, 40, samples, modes)
        await _sample(link, 2.0, samples, modes)
        out["hover_alt"] = round(link.state.height, 2)
        out["climb_trace"] = [(round(t - t_climb, 2), round(a, 2)) for t, _, _, a, _ in samples if t >= t_climb][::5]
        out["offboard_with_stream"] = await _offboard(link, samples, modes)
        t_step = clock()
        while clock() - t_step < STEP_S:
            link.set_velocity(STEP_SPEED, 0.0, 0.0)
            await _sample(link, 0.05, samples, modes)
        out.update(step_response(samples, t_step, STEP_SPEED))
        out["step_trace"] = [(round(t - t_step, 3), round(vn, 2)) for t, vn, *_ in samples if t >= t_step]
        n0, north = _north(link), []
        while clock() - t_step < STEP_S + 3.0:
            link.set_velocity(0.0, 0.0, 0.0)
            await _sample(link, 0.05, samples, modes)
            north.append(_north(link))
        out["stop_m"] = round(max(north) - n0, 1)       # how far a zero velocity setpoint lets it run on
        out["stop_trace"] = [(round(t - t_step - STEP_S, 2), round(vn, 2)) for t, vn, *_ in samples
                             if t >= t_step + STEP_S][::2]
        link.streaming = False                     # the companion stops: the autopilot's own failsafe
        out["failsafe_s"] = await _until(link, lambda: link.state.mode != "OFFBOARD", 10, samples, modes)
        out["failsafe_mode"] = link.state.mode
        await _sample(link, 2.0, samples, modes)
        out["rtl"] = await _result(link.return_home())
        top = [link.state.height]
        out["rtl_disarmed_s"] = await _until(link, lambda: (top.append(link.state.height) or not link.state.armed),
                                             90, samples, modes)
        out["rtl_max_alt"] = round(max(top), 1)
        seen = [m for m in modes if m != "UNKNOWN"]
        # up to the first RTL: after landing PX4 restores the mode the operator last chose, the emulator HOLD
        out["modes"] = seen[:seen.index("RTL") + 1] if "RTL" in seen else seen
    return out


# name: (how the two must agree, tolerance) -- "same" compares values, "abs"/"rel" numbers
TOLERANCES = {
    "offboard_without_stream": ("same", None),
    "mode_after_offboard_without_stream": ("same", None),
    "arm": ("same", None),
    "takeoff": ("same", None),
    "offboard_with_stream": ("same", None),
    "failsafe_mode": ("same", None),
    "rtl": ("same", None),
    "modes": ("same", None),
    "heartbeat_hz": ("abs", 0.5),
    "position_hz": ("rel", 0.3),
    # the height 2 s after a 5 m take-off: PX4 SIH 4.92 and 4.78 m, the emulator 5.02 (2026-12-24). It was 6.27-6.75
    # m (3 runs, 2026-12-18) while the AMSL target came from PX4's first home, which it sets from the GNSS
    # (VehicleState.ground_amsl)
    "hover_alt": ("abs", 0.5),
    "failsafe_s": ("abs", 1.1),       # both seen through 1 Hz heartbeats
    "top_speed": ("rel", 0.1),
    # PX4 runs on longer: it holds 2.6 m/s for 0.25 s before braking and keeps a tail of 0.46-0.31 m/s from
    # 1.5 s to 3 s, the emulator 0.2-0.17 (stop_trace). 2.9 vs 1.9 m, 3.0 vs 1.8 alone (2026-12-22), 3.1 vs
    # 1.7 in a loaded CI; 3.1 vs 2.2 m with the velocity loop's fitted lag (TAU_VELOCITY, 2026-12-25): a known
    # deviation of the velocity-only response (docs/model.md), not a margin
    "stop_m": ("abs", 1.6),
    "t63_s": ("abs", 0.4),
    "overshoot": ("abs", 0.1),
    "rtl_max_alt": ("abs", 3.0),
    "rtl_disarmed_s": ("abs", 30.0),    # PX4 lands slower (descent slow-down below 10 m, land detector);
                                        # 48-52 s alone, 63 s once in CI beside other tests
}


def compare(emulator: dict, px4: dict, tolerances: dict | None = None) -> list[dict]:
    """One row per measured item: both values, the tolerance and whether the emulator is within it."""
    rows = []
    for key, (how, tol) in (tolerances or TOLERANCES).items():
        e, p = emulator.get(key), px4.get(key)
        if how == "same":
            ok = e == p
        elif e is None or p is None:
            ok = e is None and p is None
        elif how == "abs":
            ok = abs(e - p) <= tol
        else:
            ok = abs(e - p) <= tol * max(abs(p), 1e-9)
        rows.append({"item": key, "px4": p, "emulator": e, "tolerance": f"{how} {tol}" if tol else "equal",
                     "ok": bool(ok)})
    return rows


def table(rows: list[dict]) -> str:
    head = "| item | PX4 SITL (SIH) | emulator | tolerance | ok |\n|---|---|---|---|---|"
    body = [f"| {r['item']} | {r['px4']} | {r['emulator']} | {r['tolerance']} | {'yes' if r['ok'] else 'NO'} |"
            for r in rows]
    return "\n".join([head, *body])


FENCE_HALF_M = 8.0     # m: the fence session's square around the vehicle's home


async def fence_session(url: str) -> dict:
    """Upload a square geofence around the vehicle, read it back, fly east out of it in offboard, and see what
    the autopilot does (GF_ACTION, the PX4 default 2: Hold); the vehicle ends landed."""
    import pymap3d

    samples: list = []
    modes: list = []
    out: dict = {}
    async with _vehicle(url) as link:
        lat0, lon0, alt0 = link.state.home
        corners = [(-FENCE_HALF_M, -FENCE_HALF_M), (-FENCE_HALF_M, FENCE_HALF_M), (FENCE_HALF_M, FENCE_HALF_M),
                   (FENCE_HALF_M, -FENCE_HALF_M)]
        poly = [tuple(float(v) for v in pymap3d.ned2geodetic(n, e, 0.0, lat0, lon0, alt0)[:2]) for n, e in corners]
        out["fence_upload"] = await _result(link.upload_fence(poly))
        back = await link.download_fence()
        out["fence_read_back"] = len(back) == 4 and bool(np.abs(np.array(back) - np.array(poly)).max() < 2e-7)
        out["GF_ACTION"] = await link.get_param("GF_ACTION", True)
        await _until(link, lambda: link.state.prearm_ok, 20, samples, modes)
        out["arm"], _ = await _arm(link, samples, modes)
        await _result(link.takeoff(TAKEOFF_ALT))
        await _until(link, lambda: link.state.height >= TAKEOFF_ALT - 0.3, 40, samples, modes)
        await _sample(link, 2.0, samples, modes)
        out["offboard"] = await _offboard(link, samples, modes)
        east = []

        def east_m() -> float:
            e = float(pymap3d.geodetic2ned(link.state.lat, link.state.lon, alt0, lat0, lon0, alt0)[1])
            east.append(e)
            return e
        t0 = clock()
        while clock() - t0 < 15 and link.state.mode == "OFFBOARD":
            link.set_velocity(0.0, STEP_SPEED, 0.0)
            await _sample(link, 0.05, samples, modes)
            east_m()
        out["breach_mode"] = link.state.mode
        link.streaming = False
        await _sample(link, 4.0, samples, modes)        # it stops where the failsafe holds it
        out["stopped_past_fence_m"] = round(east_m() - FENCE_HALF_M, 1)
        out["geofence_said"] = any("Geofence" in t for _, t, _ in link.state.texts)
        out["modes"] = list(modes)
        out["texts"] = [t for _, t, _ in link.state.texts]
        out["land"] = await _result(link.land())
        await _until(link, lambda: not link.state.armed, 60, samples, modes)
    return out


FENCE_TOLERANCES = {
    "fence_upload": ("same", None),
    "fence_read_back": ("same", None),
    "GF_ACTION": ("same", None),
    "arm": ("same", None),
    "offboard": ("same", None),
    "breach_mode": ("same", None),
    "geofence_said": ("same", None),
    # PX4 SIH's own spread from the same 3 m/s breach (tests/bench/px4.py fence): 11 runs on 2026-12-17/18, 1.9,
    # 1.9, 1.9, 2.0, 2.1, 2.1, 3.3, 4.0, 4.9, 5.1, 5.2 m (two modes: about 2 m, and 4-5 m); 6 on 2026-12-24
    # beside a busy core, 1.2, 1.6, 1.7, 2.0, 2.2, 3.5 m; and 6.8 m once in a fresh-clone CI run (its geofence
    # check late on a loaded machine). The emulator stops 2.5 m past, inside it. The tolerance is that spread
    # (2.5 m to 6.8 m, 4.3 m), so PX4's far mode is not a failure; an emulator that does not hold fails it
    "stopped_past_fence_m": ("abs", 4.5),
    "land": ("same", None),
}
