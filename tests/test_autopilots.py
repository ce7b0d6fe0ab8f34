"""What each autopilot family says as a failsafe acts, named from its STATUSTEXTs (the strings of the ArduCopter
SITL build beside the project; PX4 SIH's geofence warning as measured)."""
from fleet_bridge.autopilots import ARDUCOPTER, PX4


def test_arducopter_failsafes_named_from_its_warnings():
    assert ARDUCOPTER.failsafe(["EKF3 IMU0 MAG0 in-flight yaw alignment complete", "GCS Failsafe"]) == "gcs"
    assert ARDUCOPTER.failsafe(["GCS Failsafe - Landing"]) == "gcs"
    assert ARDUCOPTER.failsafe(["Battery 1 is low 10.52V used 1200 mAh"]) == "battery"
    assert ARDUCOPTER.failsafe(["EKF Failsafe: changed to LAND Mode"]) == "ekf"
    assert ARDUCOPTER.failsafe(["Radio Failsafe", "Geofence Breach"]) == "fence"      # the latest names it
    assert ARDUCOPTER.failsafe(["Radio Failsafe Cleared", "GCS Failsafe Cleared"]) is None
    assert ARDUCOPTER.failsafe(["Crash: Disarming: AngErr=31>30, Accel=0.2<3.0"]) == "crash"
    assert ARDUCOPTER.failsafe([]) is None


def test_px4_names_its_geofence_only():
    assert PX4.failsafe(["Geofence: approaching or outside geofence", "Failsafe activated"]) == "fence"
    assert PX4.failsafe(["Failsafe activated"]) is None
    assert PX4.failsafe(["GCS Failsafe"]) is None          # ArduCopter's words mean nothing from PX4
