"""The preflight's verdicts on hand-made vehicle states, without a link: what passes, what fails, and what
it says."""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from fleet_bridge import preflight
from fleet_bridge.link import VehicleState
from mission.coverage.grid import Box

BOX = Box(0.0, 20.0, 0.0, 20.0)
READY = dict(t=12.0, home=(44.59, 7.49, 0.0), battery=0.9, gps_fix=3, landed_state=mav.MAV_LANDED_STATE_ON_GROUND,
             sensors_healthy=mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_PREARM_CHECK,
             autopilot=mav.MAV_AUTOPILOT_PX4)


def state(**kw) -> VehicleState:
    return VehicleState(1, **(READY | kw))


def verdicts(rows: list[dict]) -> dict[str, bool]:
    return {r["check"]: r["ok"] for r in rows}


def test_a_ready_vehicle_passes_every_check():
    st = state()
    assert preflight.heard(st, resuming=False)
    rows = preflight.vehicle_rows(st, np.array([5.0, 5.0]), BOX, 0.5, False, 15.0)
    assert all(r["ok"] for r in rows), rows
    assert [r["check"] for r in rows] == ["vehicle 1 GPS", "vehicle 1 home", "vehicle 1 battery", "vehicle 1 landed",
                                          "vehicle 1 pre-arm checks", "vehicle 1 inside the flight box"]


@pytest.mark.parametrize("bad, failing", [
    ({"gps_fix": 2}, "vehicle 1 GPS"),
    ({"t": None}, "vehicle 1 GPS"),                           # no position reports at all
    ({"home": None}, "vehicle 1 home"),
    ({"battery": 0.3}, "vehicle 1 battery"),
    ({"battery": math.nan}, "vehicle 1 battery"),             # never reported: not judged full
    ({"armed": True}, "vehicle 1 landed"),
    ({"landed_state": mav.MAV_LANDED_STATE_IN_AIR}, "vehicle 1 landed"),
    ({"sensors_healthy": mav.MAV_SYS_STATUS_SENSOR_GPS}, "vehicle 1 pre-arm checks"),
])
def test_each_fault_fails_its_own_check_and_only_it(bad, failing):
    rows = preflight.vehicle_rows(state(**bad), np.array([5.0, 5.0]), BOX, 0.5, False, 15.0)
    assert [r["check"] for r in rows if not r["ok"]] == [failing], rows


def test_what_a_failing_check_says():
    st = state(landed_state=mav.MAV_LANDED_STATE_UNDEFINED, sensors_healthy=mav.MAV_SYS_STATUS_SENSOR_GPS,
               mode="HOLD")
    st.texts.append((mav.MAV_SEVERITY_CRITICAL, "Preflight Fail: heading estimate not stable", 0.0))
    assert not preflight.heard(st, resuming=False)
    d = {r["check"]: r["detail"] for r in preflight.vehicle_rows(st, np.array([-3.0, 5.0]), BOX, 0.5, False, 15.0)}
    assert d["vehicle 1 landed"] == "no landed state (EXTENDED_SYS_STATE) heard in 15 s"
    assert d["vehicle 1 pre-arm checks"].endswith("(it says: Preflight Fail: heading estimate not stable)")
    assert "emulate --mission FILE" in d["vehicle 1 inside the flight box"]


def test_a_resumed_vehicle_in_the_air_is_not_asked_to_be_landed():
    st = state(armed=True, landed_state=mav.MAV_LANDED_STATE_IN_AIR, sensors_healthy=mav.MAV_SYS_STATUS_SENSOR_GPS)
    assert preflight.heard(st, resuming=True) and not preflight.heard(st, resuming=False)
    rows = verdicts(preflight.vehicle_rows(st, np.array([5.0, 5.0]), BOX, 0.5, True, 15.0))
    assert rows["vehicle 1 in flight (resuming)"] and "vehicle 1 landed" not in rows


def test_the_fleet_size_ids_and_separation():
    rows = verdicts(preflight.fleet_rows(3, [1, 2, 2], np.array([[0.0, 0.0], [2.0, 0.0], [2.1, 0.0]]), 1.5, "d"))
    assert rows == {"fleet size": True, "unique system ids": False, "start separation": False}
    rows = verdicts(preflight.fleet_rows(3, [1, 2], np.array([[0.0, 0.0], [2.0, 0.0]]), 1.5, "d"))
    assert rows == {"fleet size": False, "unique system ids": True, "start separation": True}


def test_risky_settings_and_their_recommended_fixes():
    by = {s.name: s for s in preflight.PX4_SETTINGS}
    obl = by["COM_OBL_RC_ACT"]
    assert not preflight.setting_row(1, obl, 0, 5.0, accept_risk=False)["ok"]
    assert preflight.setting_row(1, obl, 0, 5.0, accept_risk=True)["ok"]          # reported, accepted
    fixed = preflight.setting_row(1, obl, obl.fix(0, 5.0), 5.0, accept_risk=False, was=0)
    assert fixed["ok"] and fixed["detail"].startswith("4 (set by --set-params, was 0: Land")
    vel = by["MPC_XY_VEL_MAX"]
    assert vel.risk(4.0, 5.0) and vel.fix(4.0, 5.0) == 5.0 and not vel.risk(vel.fix(4.0, 5.0), 5.0)
    for s in preflight.PX4_SETTINGS + preflight.ARDUCOPTER_SETTINGS:   # every fix removes its own risk
        if s.risk is not None and s.fix is not None:
            for v in (0.0, 1.0, 2.0, 10.0):
                if s.risk(v, 5.0):
                    assert not s.risk(s.fix(v, 5.0), 5.0), s.name


def test_sorties_from_the_batteries():
    states = [VehicleState(k + 1, **(READY | {"battery": b})) for k, b in enumerate((0.9, 0.5, math.nan))]
    p = preflight.sortie_plan(states, {}, 10.0, 0.25, BOX, 5.0, 10.0, False, 600.0)
    assert p is not None and p.weakest == 2 and p.endurance_s == pytest.approx(600.0 * 0.25)
    assert p.sorties >= 2 and preflight.sortie_row(p, 0.25)["ok"]
    home = preflight.sortie_plan(states, {}, 10.0, 0.25, BOX, 5.0, 10.0, True, 600.0)
    assert home.overhead_s > p.overhead_s + preflight.RETURN_EXTRA_S           # a Return at the end costs more
    assert preflight.sortie_plan(states[2:], {}, None, 0.25, BOX, 5.0, 10.0, False, 600.0) is None
    assert preflight.sortie_row(None, 0.25)["ok"]


def test_braking_from_the_autopilots_limits():
    """ArduCopter's GUIDED: WPNAV_ACCEL 2.5 m/s2 reached at PSC_JERK_XY 5 m/s3 stops from 5 m/s in 5.0 + 1.25 m:
    2.0 m/s2, after the 0.5 s ramp; PX4's MPC_ACC_HOR alone is its braking, at once; nothing read, nothing said."""
    from fleet_bridge.preflight import braking

    assert braking({"brake_accel": 2.5, "brake_jerk": 5.0}, 5.0) == pytest.approx((2.0, 0.5))
    assert braking({"brake_accel": 3.0}, 5.0) == (3.0, 0.0)
    assert braking({"brake_accel": 3.0}, 5.0, run_on=0.7) == (3.0, 0.7)          # PX4's velocity loop
    assert braking({"brake_accel": 2.5, "brake_jerk": 5.0}, 5.0, run_on=0.7) == pytest.approx((2.0, 0.7))
    assert braking({}, 5.0) is None and braking({"brake_accel": 0.0}, 5.0) is None
