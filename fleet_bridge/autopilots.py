"""What differs between the autopilot families the bridge flies (PX4, ArduCopter), recognised from HEARTBEAT's
``autopilot``: mode names, which mode plays which part in a flight, how a mode is asked for, how integer
parameters travel, and the take-off. Everything else (MAVLink messages, setpoints, the fence's mission
protocol) is shared.

ArduCopter's facts are from its SITL beside the project (../shared/ardupilot, measured) and its docs: custom
modes are plain numbers, offboard control is GUIDED, which also takes off; integer parameters are sent as
float values (PX4 sends their bytes).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from enum import Enum

from pymavlink.dialects.v20 import common as mav

from mission.vehicle.px4 import MAIN_AUTO, MAIN_OFFBOARD, SUB_LOITER, SUB_MISSION
from mission.vehicle.px4 import mode_name as px4_mode_name


class Role(Enum):
    """The part a mode plays in a flight."""

    OFFBOARD = "offboard"      # the bridge's setpoints fly the vehicle
    TAKEOFF = "takeoff"        # from arming to hovering at the take-off height
    HOLD = "hold"              # hovering where it is, on the autopilot's own
    MISSION = "mission"        # the autopilot flies the mission uploaded to it
    RETURN = "return"
    LAND = "land"
    PILOT = "pilot"            # modes only an RC pilot flies


@dataclass(frozen=True)
class Family:
    name: str
    autopilot: int                                  # MAV_AUTOPILOT
    modes: dict[Role, tuple[str, ...]]
    asks: dict[Role, tuple[float, float]]           # DO_SET_MODE params 2 and 3 for the modes the bridge asks for
    bytewise_params: bool                           # integers travel as their bytes in PARAM_VALUE's float
    takeoff_needs_mode: bool                        # arm in the offboard mode, take off in it (ArduCopter)
    takeoff_alt_relative: bool                      # MAV_CMD_NAV_TAKEOFF param 7 above home (else AMSL)
    unused_param: float                             # what COMMAND_LONG's unused params carry (ArduPilot denies
                                                    # SET_MESSAGE_INTERVAL with NaN there; to PX4 NaN is "as is")
    names: dict[int, str] | None = None             # custom_mode -> name (None: PX4's main/sub encoding)
    mission_home: bool = False                      # a mission's item 0 is the home position (ArduPilot)
    failsafes: tuple[tuple[str, str], ...] = ()     # (STATUSTEXT pattern, the failsafe it names)
    camera_component: int = mav.MAV_COMP_ID_CAMERA  # who takes MAV_CMD_IMAGE_START_CAPTURE: a MAVLink camera
                                                    # (PX4), or the autopilot's own camera driver (ArduPilot)
    trajectory_setpoints: bool = True               # flown with flight.setpoint = "trajectory" (else velocity)
    mission_amsl: bool = True                       # a mission's altitudes above sea level, from home's at upload:
                                                    # PX4 moves home's altitude for 120 s after take-off and its
                                                    # relative ones with it (1.2 m too high on SIH, ULog truth)
    velocity_lags: bool = True                      # its velocity loop closes a velocity setpoint slowly (PX4: 75 %
                                                    # at once, the rest over 15 s on SIH): the bridge inverts it
    stop_run_on_s: float = 0.0                      # s a velocity setpoint of 0 runs on before braking counts,
                                                    # beyond what its parameters say (flight.brake_delay)

    def mode_name(self, custom_mode: int) -> str:
        if self.names is None:
            return px4_mode_name(custom_mode)
        return self.names.get(custom_mode, f"MODE_{custom_mode}")

    def failsafe(self, said: list[str]) -> str | None:
        """The failsafe the autopilot's recent warnings name (the latest that names one), or None."""
        for text in reversed(said):
            for pattern, cause in self.failsafes:
                if re.search(pattern, text):
                    return cause
        return None

    def is_(self, mode: str, *roles: Role) -> bool:
        """``mode`` plays one of ``roles``."""
        return any(mode in self.modes.get(r, ()) for r in roles)


PX4 = Family(
    "PX4", mav.MAV_AUTOPILOT_PX4,
    modes={Role.OFFBOARD: ("OFFBOARD",), Role.TAKEOFF: ("TAKEOFF", "HOLD", "READY"), Role.HOLD: ("HOLD",),
           Role.MISSION: ("MISSION",), Role.RETURN: ("RTL",), Role.LAND: ("LAND",),
           Role.PILOT: ("POSCTL", "ALTCTL", "MANUAL", "STABILIZED", "ACRO")},
    asks={Role.OFFBOARD: (MAIN_OFFBOARD, 0), Role.HOLD: (MAIN_AUTO, SUB_LOITER),
          Role.MISSION: (MAIN_AUTO, SUB_MISSION)},
    bytewise_params=True, takeoff_needs_mode=False, takeoff_alt_relative=False, unused_param=math.nan,
    failsafes=((r"^Geofence", "fence"),),     # PX4 SIH, measured; its other failsafes say "Failsafe activated"
    # SIH told 0 from 2.56 m/s ran on 2.7-3.1 m in 3 s (the conformance session), where braking at MPC_ACC_HOR
    # (3 m/s2) stops in 1.1 m: a run-on of 0.63-0.78 s before it
    stop_run_on_s=0.7)

ARDUCOPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
                    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
                    17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
                    22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL",
                    28: "TURTLE"}
AUTO, GUIDED, BRAKE = 3, 4, 17
# What ArduCopter says as a failsafe acts (the strings of the SITL build beside the project, 4.x: "%s Failsafe"
# for the GCS, radio and dead-reckoning ones, then the action; the "... Cleared" that ends one names nothing)
ARDUCOPTER_FAILSAFES = (
    (r"^GCS Failsafe(?! Cleared)", "gcs"), (r"^Radio Failsafe(?! Cleared)", "radio"),
    (r"^Dead Reckoning Failsafe", "dead_reckoning"), (r"^EKF Failsafe(?! Cleared)|^EKF variance", "ekf"),
    (r"^Battery failsafe|^Battery \d+ is (low|critical)", "battery"), (r"^Geofence Breach|^Vehicle breaching", "fence"),
    (r"^Failsafe: Terrain", "terrain"), (r"^Crash: Disarming", "crash"))

ARDUCOPTER = Family(
    "ArduCopter", mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={Role.OFFBOARD: ("GUIDED",), Role.TAKEOFF: ("GUIDED",), Role.HOLD: ("BRAKE",), Role.MISSION: ("AUTO",),
           Role.RETURN: ("RTL", "SMART_RTL", "AUTO_RTL"), Role.LAND: ("LAND",),
           Role.PILOT: ("STABILIZE", "ACRO", "ALT_HOLD", "LOITER", "POSHOLD", "SPORT", "DRIFT", "FLOWHOLD",
                        "ZIGZAG")},
    asks={Role.OFFBOARD: (GUIDED, 0), Role.HOLD: (BRAKE, 0), Role.MISSION: (AUTO, 0)},
    bytewise_params=False, takeoff_needs_mode=True, takeoff_alt_relative=True, unused_param=0.0,
    names=ARDUCOPTER_MODES, mission_home=True, failsafes=ARDUCOPTER_FAILSAFES,
    camera_component=mav.MAV_COMP_ID_AUTOPILOT1,      # AP_Camera (CAM1_TYPE): it answers and reports photos
    # trajectory setpoints on its SITL: the probe mission's closest approach 0.47 m (d_ca 0.5), 4.0 m with
    # velocity ones, and a J(40) of 0.20 against 0.09 (2026-12-18): velocity setpoints only
    trajectory_setpoints=False, mission_amsl=False, velocity_lags=False)

FAMILIES = {f.autopilot: f for f in (PX4, ARDUCOPTER)}


def family(autopilot: int) -> Family:
    """The family of a HEARTBEAT's ``autopilot``; an unknown one is flown as PX4 (the default before a
    heartbeat too)."""
    return FAMILIES.get(autopilot, PX4)
