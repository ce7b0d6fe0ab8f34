"""The preflight gate's verdicts: pure functions from what the vehicles reported to report rows.

The manager gathers (waits for telemetry, reads and with ``fly --set-params`` writes parameters); what is
judged, and why, is here, testable without a link. A row is ``{"check", "ok", "detail"}``.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mission.coverage.geometry import closest_pair
from mission.coverage.grid import Box
from mission.errors import FleetBridgeError
from mission.plans.sorties import SortiePlan, overhead_s, plan

from .autopilots import ARDUCOPTER, Family
from .link import VehicleState


class PreflightError(FleetBridgeError):
    """The gate refused: nobody is armed; the report says why."""

    def __init__(self, report: list[dict]):
        self.report = report
        bad = [r for r in report if not r["ok"]]
        super().__init__("preflight refused: " + "; ".join(f"{r['check']}: {r['detail']}" for r in bad))


RETURN_EXTRA_S = 30.0    # s a sortie ending in Return adds to the landing (PX4 climbs to RTL_RETURN_ALT first)


def _loss_to_rc(v: float, _u: float) -> str | None:
    return ("a lost offboard link hands the vehicle to Position/Altitude/Manual (hovering where it is while an RC "
            "link holds); over people set 3 (Return) or 4 (Land)") if int(v) in (0, 1, 2) else None


@dataclass(frozen=True)
class Setting:
    """An autopilot parameter every preflight reads: what makes a value risky, and the value ``fly
    --set-params`` writes instead. ``key``: the name the sortie estimate knows it by, in SI units (the value
    times ``scale``)."""

    name: str
    integer: bool
    risk: Callable[[float, float], str | None] | None = None     # (value, u_max) -> why it is risky
    fix: Callable[[float, float], float] | None = None           # (value, u_max) -> the recommended value
    why_fix: str = ""
    key: str | None = None
    scale: float = 1.0


PX4_SETTINGS: tuple[Setting, ...] = (
    Setting("COM_OBL_RC_ACT", True, _loss_to_rc, lambda _v, _u: 4.0,
            "Land: each vehicle descends where it is, so no two vehicles' paths home cross"),
    Setting("COM_OF_LOSS_T", False, lambda v, _u: f"offboard loss is noticed only after {v:g} s" if v > 2.0 else None,
            lambda _v, _u: 1.0, "PX4's default: a second without setpoints is a lost offboard link"),
    Setting("NAV_DLL_ACT", True),
    Setting("GF_ACTION", True, lambda v, _u: {0: "no action on a geofence breach",
                                              1: "a geofence breach only warns"}.get(int(v)),
            lambda _v, _u: 2.0, "Hold at the fence (PX4 SIH stops about 3 m past it from 3 m/s)"),
    Setting("MPC_XY_VEL_MAX", False, lambda v, u: f"the autopilot caps speed at {v:g} m/s, below the mission's "
                                                  f"u_max {u:g} m/s" if v < u else None,
            lambda _v, u: u, "the mission's u_max"),
    Setting("COM_LOW_BAT_ACT", True, lambda v, _u: "a low battery only warns" if int(v) == 0 else None,
            lambda _v, _u: 3.0, "Return at the critical level, land at the emergency level"),
    Setting("BAT_LOW_THR", False),
    Setting("BAT_CRIT_THR", False),
    Setting("MPC_ACC_HOR", False, key="brake_accel"),        # the safety filter brakes no harder (braking)
    Setting("MPC_TKO_SPEED", False, key="climb_speed"),      # the sortie estimate's climb ...
    Setting("MPC_LAND_SPEED", False, key="land_speed"),      # ... and landing speeds
)

# ArduCopter's (its docs; defaults read off its SITL): the ground-station failsafe is off by default
ARDUCOPTER_SETTINGS: tuple[Setting, ...] = (
    Setting("FS_GCS_ENABLE", True, lambda v, _u: "a lost ground-station link does nothing: GUIDED drops the last "
                                                 "velocity after GUID_TIMEOUT and the vehicle hovers until its "
                                                 "battery fails" if int(v) == 0 else None,
            lambda _v, _u: 5.0, "Land: each vehicle descends where it is, so no two vehicles' paths home cross"),
    Setting("FS_GCS_TIMEOUT", False, lambda v, _u: f"a lost link is noticed only after {v:g} s" if v > 5.0 else None,
            lambda _v, _u: 5.0, "ArduCopter's default"),
    Setting("GUID_TIMEOUT", False),
    Setting("FENCE_ACTION", True, lambda v, _u: "a geofence breach only reports" if int(v) == 0 else None,
            lambda _v, _u: 4.0, "Brake at the fence (Land where braking cannot)"),
    Setting("WPNAV_SPEED", False, lambda v, u: f"GUIDED caps speed at {v / 100:g} m/s, below the mission's u_max "
                                               f"{u:g} m/s" if v < 100 * u else None,
            lambda _v, u: 100 * u, "the mission's u_max (cm/s)"),
    Setting("BATT_FS_LOW_ACT", True, lambda v, _u: "a low battery only warns" if int(v) == 0 else None,
            lambda _v, _u: 2.0, "Return (RTL) at the low level"),
    Setting("WPNAV_ACCEL", False, key="brake_accel", scale=0.01),   # GUIDED's acceleration limit ...
    Setting("PSC_JERK_XY", False, key="brake_jerk"),                 # ... reached at this jerk (braking)
    Setting("WPNAV_SPEED_UP", False, key="climb_speed", scale=0.01),
    Setting("LAND_SPEED", False, key="land_speed", scale=0.01),
)


def settings(family: Family) -> tuple[Setting, ...]:
    """The settings the preflight reads on a vehicle of this autopilot family."""
    return ARDUCOPTER_SETTINGS if family is ARDUCOPTER else PX4_SETTINGS


def braking(params: dict[str, float], speed: float, run_on: float = 0.0) -> tuple[float, float] | None:
    """(m/s2, s): how hard a vehicle brakes from ``speed`` and how long it runs on before that, from its
    autopilot's acceleration limit and the jerk that ramps it up (ArduCopter); None if not read. Stopping from
    v at acceleration a reached at jerk j takes v^2/2a + v a/2j: the deceleration that stops in that distance,
    and a run-on of a/j on top, as measured on ArduCopter's SITL (its velocity vector turns within one
    acceleration budget, so the braking part gets less of it than the model's). ``run_on``: the least run-on,
    the autopilot's own beyond its parameters (Family.stop_run_on_s: PX4's velocity loop)."""
    a, j = params.get("brake_accel"), params.get("brake_jerk")
    if not a or a <= 0:
        return None
    if not j or j <= 0 or speed <= 0:
        return float(a), float(run_on)
    return 1.0 / (1.0 / a + a / (j * speed)), max(float(a / j), run_on)


def row(check: str, ok: bool, detail: str) -> dict:
    return {"check": check, "ok": bool(ok), "detail": detail}


def heard(st: VehicleState, resuming: bool) -> bool:
    """Everything the gate judges has been heard (the landed state too: EXTENDED_SYS_STATE may come seconds
    after the positions, and judging without it blamed the vehicle)."""
    ready = st.prearm_ok or (resuming and st.armed)
    return st.t is not None and st.home is not None and st.battery == st.battery and st.gps_fix > 0 \
        and st.landed_state != mav.MAV_LANDED_STATE_UNDEFINED and ready


def vehicle_rows(st: VehicleState, p: np.ndarray, box: Box, battery_min: float, resuming: bool,
                 waited_s: float) -> list[dict]:
    """One vehicle's own state: GPS, home, battery, on the ground (or, resuming, in the air), pre-arm checks,
    over the field (``p``: its field position)."""
    s = st.sysid
    rows = [row(f"vehicle {s} GPS", st.gps_ok and st.t is not None,
                f"fix type {st.gps_fix}" + ("" if st.t is not None else ", no position reports")),
            row(f"vehicle {s} home", st.home is not None, f"home {st.home}"),
            row(f"vehicle {s} battery", st.battery >= battery_min,
                f"{100 * st.battery:.0f} % (need {100 * battery_min:.0f} %)")]
    if resuming and st.armed and not st.landed:
        rows.append(row(f"vehicle {s} in flight (resuming)", True, f"at {st.height:.1f} m, mode {st.mode}"))
    else:
        known = st.landed_state != mav.MAV_LANDED_STATE_UNDEFINED
        rows.append(row(f"vehicle {s} landed", st.landed and not st.armed,
                        f"landed state {st.landed_state}, armed {st.armed}" if known else
                        f"no landed state (EXTENDED_SYS_STATE) heard in {waited_s:g} s"))
        why = st.last_warning()
        rows.append(row(f"vehicle {s} pre-arm checks", st.prearm_ok,
                        "pass" if st.prearm_ok else f"the autopilot reports them failing in mode {st.mode}"
                        + (f" (it says: {why})" if why else "")))
    inside = bool(box.contains(p))
    rows.append(row(f"vehicle {s} inside the flight box", inside,
                    f"at ({p[0]:.1f}, {p[1]:.1f}) m, box x [{box.x0:.1f}, {box.x1:.1f}] y [{box.y0:.1f}, "
                    f"{box.y1:.1f}]" + ("" if inside else "; put the vehicles over the field (field.origin is its "
                                        "corner; emulate --mission FILE starts emulated ones at the mission's "
                                        "starts)")))
    return rows


def setting_row(sysid: int, setting: Setting, value: float, u_max: float, accept_risk: bool,
                was: float | None = None) -> dict:
    """A setting as read (``was``: the value before fly --set-params wrote it)."""
    why = setting.risk(value, u_max) if setting.risk else None
    detail = f"{value:g}" + (f" (set by --set-params, was {was:g}: {setting.why_fix})" if was is not None else "")
    if why:
        detail += f"; RISK: {why}" + (" (accepted with --accept-risk)" if accept_risk
                                      else " (fix it: fly --set-params, or fly --accept-risk)")
    return row(f"vehicle {sysid} {setting.name}", not why or accept_risk, detail)


def fleet_rows(n_mission: int, sysids: list[int], positions: np.ndarray, need_m: float, why_need: str) -> list[dict]:
    """The fleet as a whole: its size, its system ids, its start separation (``need_m``: what the flight's
    safety filter keeps)."""
    dup = sorted({i for i in sysids if sysids.count(i) > 1})
    rows = [row("fleet size", len(sysids) == n_mission, f"{len(sysids)} vehicles for a mission of {n_mission}"),
            row("unique system ids", not dup, f"ids {sysids}" + (f"; duplicated: {dup} (set MAV_SYS_ID)" if dup
                                                                  else ""))]
    if len(sysids) > 1:
        d = closest_pair(positions)[2]
        rows.append(row("start separation", d > need_m, f"closest pair {d:.2f} m ({why_need} = {need_m:g} m)"))
    return rows


def sortie_plan(states: list[VehicleState], params: dict[str, float], battery_minutes: float | None,
                battery_home: float, box: Box, u_max: float, z_c: float, returns: bool,
                time_left: float) -> SortiePlan | None:
    """Coverage per battery from each vehicle's charge (and [fleet] battery_minutes, or the autopilot's own
    estimate of its flight time), down to the battery_home reserve; None when no endurance is known."""
    endurance = {}
    for st in states:
        if not math.isfinite(st.battery):
            continue
        if battery_minutes is not None:
            endurance[st.sysid] = 60.0 * battery_minutes * (st.battery - battery_home)
        elif math.isfinite(st.battery_time_s) and st.battery > 0:
            endurance[st.sysid] = st.battery_time_s * (st.battery - battery_home) / st.battery
    extra = RETURN_EXTRA_S + float(np.hypot(box.x1 - box.x0, box.y1 - box.y0)) / u_max
    over = overhead_s(z_c, params.get("climb_speed", 1.5) or 1.5, params.get("land_speed", 0.7) or 0.7) \
        + (extra if returns else 0.0)
    return plan(max(0.0, time_left), endurance, over)


def sortie_row(p: SortiePlan | None, battery_home: float) -> dict:
    if p is None:
        return row("sorties", True, "battery endurance unknown (set [fleet] battery_minutes): one sortie, the "
                                    f"in-flight battery check (below {100 * battery_home:.0f} %) sends a vehicle home")
    return row("sorties", p.sorties > 0, p.describe())
