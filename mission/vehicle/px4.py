"""PX4 facts the emulator honours: custom modes, parameters and their defaults (docs/model.md, PX4 facts)."""
from __future__ import annotations

from enum import Enum

# s: entering Hold, Land or Return at speed, PX4 runs on this long before it brakes, so it comes to rest
# v (this + |v| / 2 MPC_ACC_HOR) ahead (measured on PX4 SIH: Hold 3.3 m past a geofence crossed at 3 m/s;
# Land from 4.4 m/s lands 6.2 m on). The emulator brakes so, and the lane-mission watch predicts it.
BRAKE_DELAY_S = 0.6

# custom_mode = (main << 16) | (sub << 24)
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6


class Mode(Enum):
    """The PX4 navigation modes the emulator flies, with their (main, sub) custom mode."""

    POSCTL = (MAIN_POSCTL, 0)
    ALTCTL = (MAIN_ALTCTL, 0)
    OFFBOARD = (MAIN_OFFBOARD, 0)
    READY = (MAIN_AUTO, SUB_READY)
    TAKEOFF = (MAIN_AUTO, SUB_TAKEOFF)
    HOLD = (MAIN_AUTO, SUB_LOITER)
    MISSION = (MAIN_AUTO, SUB_MISSION)
    RTL = (MAIN_AUTO, SUB_RTL)
    LAND = (MAIN_AUTO, SUB_LAND)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_custom(cls, main: int, sub: int) -> Mode | None:
        """The mode a DO_SET_MODE asks for; sub-modes only matter under AUTO."""
        for m in cls:
            if m.value[0] == main and (main != MAIN_AUTO or m.value[1] == sub):
                return m
        return None


NAMES = {MAIN_MANUAL: "MANUAL", MAIN_ACRO: "ACRO", MAIN_STABILIZED: "STABILIZED"}


def mode_name(custom_mode: int) -> str:
    """The name of a PX4 custom_mode as HEARTBEAT carries it (MAIN.SUB for one this table lacks)."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    m = Mode.from_custom(main, sub)
    if m is not None:
        return m.name
    return NAMES.get(main, f"{main}.{sub}") if main != MAIN_AUTO else f"{main}.{sub}"


# COM_OBL_RC_ACT: what PX4 does after COM_OF_LOSS_T without offboard setpoints
OFFBOARD_LOSS_ACTIONS = {0: Mode.POSCTL, 1: Mode.ALTCTL, 2: Mode.POSCTL, 3: Mode.RTL, 4: Mode.LAND, 5: Mode.HOLD}

# GF_ACTION: what PX4 does on a geofence breach (1 only warns, 4 is flight termination)
FENCE_ACTIONS = {2: Mode.HOLD, 3: Mode.RTL, 5: Mode.LAND}

INT, REAL = "INT32", "REAL32"

# allowed ranges (PX4 rejects a PARAM_SET outside them); unlisted parameters take any value >= 0
RANGES: dict[str, tuple[float, float]] = {"COM_OBL_RC_ACT": (0, 7), "MAV_SYS_ID": (1, 255), "GF_ACTION": (0, 5),
                                         "NAV_DLL_ACT": (0, 6), "COM_LOW_BAT_ACT": (0, 3),
                                         "COM_OF_LOSS_T": (0, 60), "MIS_TAKEOFF_ALT": (0, 500)}

# name: (default, type) -- a small realistic set; every one of them governs the emulator's behaviour
PARAMS: dict[str, tuple[float, str]] = {
    "MAV_SYS_ID": (1, INT),
    "MIS_TAKEOFF_ALT": (2.5, REAL),
    "COM_OF_LOSS_T": (1.0, REAL),
    "COM_OBL_RC_ACT": (0, INT),
    "COM_DISARM_LAND": (2.0, REAL),
    "COM_DISARM_PRFLT": (10.0, REAL),
    "MPC_XY_VEL_MAX": (12.0, REAL),
    "MPC_XY_CRUISE": (5.0, REAL),
    "MPC_ACC_HOR_MAX": (5.0, REAL),
    "MPC_ACC_HOR": (3.0, REAL),
    "MPC_JERK_AUTO": (4.0, REAL),     # a mission's trajectory (sim.mission_flight) ...
    "MPC_XY_TRAJ_P": (0.5, REAL),     # ... the share of MPC_ACC_HOR it turns with ...
    "MPC_XY_ERR_MAX": (2.0, REAL),    # ... the lag at which its clock stops ...
    "MPC_XY_P": (0.95, REAL),         # ... and the position loop that follows it
    "MPC_Z_VEL_MAX_UP": (3.0, REAL),
    "MPC_Z_VEL_MAX_DN": (1.5, REAL),
    "MPC_TKO_SPEED": (1.5, REAL),
    "MPC_LAND_SPEED": (0.7, REAL),
    "RTL_RETURN_ALT": (30.0, REAL),
    "RTL_MIN_DIST": (10.0, REAL),
    "BAT_LOW_THR": (0.15, REAL),
    "BAT_CRIT_THR": (0.07, REAL),
    "BAT_EMERGEN_THR": (0.05, REAL),
    "COM_LOW_BAT_ACT": (3, INT),      # the PX4 defaults of the SITL build (read from it)
    "NAV_DLL_ACT": (0, INT),
    "NAV_RCL_ACT": (2, INT),
    "GF_ACTION": (2, INT),
    "NAV_ACC_RAD": (10.0, REAL),      # a mission waypoint's acceptance radius where its item gives none
    "NAV_MC_ALT_RAD": (0.8, REAL),    # ... and a multicopter's in altitude
}


def defaults() -> dict[str, float]:
    """Every parameter of PARAMS at its default: a fresh dict, for a vehicle to set its own."""
    return {k: v for k, (v, _) in PARAMS.items()}
