"""Replay: PX4 ULog, MAVLink tlogs and run directories back into the run-directory contract."""
import csv
import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from fleet_bridge.flight import demo
from fleet_bridge.link import Tlog
from fleet_bridge.replay import ReplayError, read_tlog, read_ulog, replay
from fleet_bridge.report import report
from mission.config import FlightConfig, load_mission

from .conftest import DATA, free_udp_base

# Real-time flights over UDP on a shared 2-core machine: a test that loses a race with the scheduler is
# run once more (the same assertions); a real defect fails both times.


ULG = DATA / "px4_sitl_takeoff_rtl.ulg"


def ts(path):
    with open(path / "timeseries.csv") as f:
        rows = list(csv.reader(f))
    return rows[0], np.array([[float(x) for x in r] for r in rows[1:]])


def test_ulog_track_takes_off_and_returns_home(tmp_path):
    tr = read_ulog(ULG)[0]
    assert abs(tr.lat[0] - 47.3977) < 1e-3 and abs(tr.lon[0] - 8.5456) < 1e-3
    s = replay([ULG], tmp_path, gated=False)
    head, a = ts(tmp_path)
    assert head == ["t", "J", "J_near", "x1", "y1", "vx1", "vy1", "z1"]
    x, y, z = a[:, 3], a[:, 4], a[:, 7]
    assert np.hypot(x[0], y[0]) < 0.5                     # starts at home (the field origin)
    assert 1.8 < np.nanmax(z) < 2.8                        # takes off to about 2.2 m
    assert np.hypot(x[-1], y[-1]) < 1.0 and z[-1] < 0.5    # back home, landed
    assert 20 < a[-1, 0] < 32 and np.allclose(np.diff(a[:, 0]), 0.05, atol=1e-3)
    assert s["J_final"] < s["J0"]                          # seen from 2 m it still observes (gate off)
    assert "J.png" in [p.name for p in report(tmp_path)]


async def test_replay_of_a_flights_tlogs_reproduces_its_J(tmp_path):
    m = load_mission(preset="ifac2022")     # the seed's field: J0 large against the start-up transients
    flight = tmp_path / "flight"
    await demo(3, flight, "mavsdk", free_udp_base(3), speed_factor=3.0, mission=m,
               settings=FlightConfig(end_fraction=0.0, time_limit=45))
    tlogs = sorted((flight / "tlogs").glob("*.tlog"))
    assert len(tlogs) == 3
    s = replay(tlogs, tmp_path / "replay", load_mission(path=flight / "mission.toml"))
    _, f = ts(flight)
    _, r = ts(tmp_path / "replay")
    J0 = f[0, 1]
    assert abs(r[0, 1] - J0) < 1e-6 * J0
    # the tlogs hold the whole flight: the replay also counts what the cameras saw from the take-off's last
    # metres, the hover before the coverage began and the landing's first (its J falls from 11 s into a 79 s
    # log; the flight covered for 45 s), so it ends below the flight's J, by 0.97-0.98 % of J0 on an idle
    # machine and up to 1.01 % in a loaded test run; never above it
    covered_more = f[-1, 1] - s["J_final"]
    assert 0.0 <= covered_more <= 0.02 * J0, (s["J_final"] / J0, f[-1, 1] / J0)
    # the camera captures the flight recorded are in its tlogs: the replay finds them (and the few taken
    # between offboard and the start of coverage, which the flight leaves out)
    fs = json.loads((flight / "summary.json").read_text())
    assert fs["photos_captured"] > 100 and fs["photos_captured"] <= s["photos_captured"] <= fs["photos_captured"] + 15
    # and replaying the run directory itself gives its own J back
    s2 = replay([flight], tmp_path / "again")
    assert abs(s2["J_final"] - f[-1, 1]) <= 0.01 * J0


def test_bad_logs_get_clear_errors(tmp_path):
    trunc = tmp_path / "trunc.ulg"
    trunc.write_bytes(ULG.read_bytes()[:600])
    with pytest.raises(ReplayError, match="trunc.ulg"):
        replay([trunc], tmp_path / "a")
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(np.random.default_rng(1).bytes(5000))
    with pytest.raises(ReplayError, match="junk.tlog: no position data"):
        replay([junk], tmp_path / "b")
    hb = tmp_path / "heartbeats.tlog"
    log = Tlog(hb)
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    for k in range(20):
        log.write_packet(mav.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(enc), wall=1000.0 + k)
    log.close()
    with pytest.raises(ReplayError, match="heartbeats.tlog: no position data"):
        replay([hb], tmp_path / "c")
    with pytest.raises(ReplayError, match="nothere.ulg: not found"):
        replay([tmp_path / "nothere.ulg"], tmp_path / "d")
    with pytest.raises(ReplayError, match="takes run directories"):
        replay([tmp_path / "trunc.ulg".replace("ulg", "txt")] if False else [junk.with_suffix(".csv").touch() or
                                                                              junk.with_suffix(".csv")], tmp_path / "e")


def ugly_tlog(path, sysid=1):
    """A tlog as real ones are: 150 fixes at 0, 0 before GPS lock, no HOME_POSITION, AMSL 600 m at 10 m above
    ground, a reboot mid-flight (time_boot_ms 279 s -> 19 s, 2 s of silence on the log's clock), one GPS spike,
    and camera captures from the camera component. Written with pymavlink's encoder and the bridge's tlog writer."""
    import pymap3d

    log = Tlog(path)
    ap = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
    camera = mav.MAVLink(None, srcSystem=sysid, srcComponent=100)
    lat0, lon0, ground = 44.5906, 7.4917, 590.0
    wall = 1.7e9
    boot = 189.2                                                  # so that it reboots at 279 s

    def send(enc, msg):
        log.write_packet(msg.pack(enc), wall=wall)

    for _ in range(150):                                          # before lock: 0, 0 at 5 Hz
        send(ap, mav.MAVLink_gps_raw_int_message(int(boot * 1e6), 0, 0, 0, 0, 9999, 9999, 0, 0, 0))
        send(ap, mav.MAVLink_global_position_int_message(int(boot * 1000), 0, 0, 0, 0, 0, 0, 0, 65535))
        boot += 0.2
        wall += 0.2
    send(ap, mav.MAVLink_gps_raw_int_message(int(boot * 1e6), 3, 0, 0, 0, 100, 100, 0, 0, 12))
    photo = 0
    for k in range(600):                                          # 120 s at 5 Hz flying north at 1.5 m/s
        if k == 300:                                              # the reboot: 2 s of silence, then a new boot
            wall += 2.0
            boot = 19.0
        n = 1.5 * k * 0.2
        lat, lon, _ = pymap3d.enu2geodetic(20.0, 5.0 + n, 0.0, lat0, lon0, 0.0)
        if k == 420:                                              # a 2 km GPS spike
            lat += 0.018
        send(ap, mav.MAVLink_global_position_int_message(int(boot * 1000), int(lat * 1e7), int(lon * 1e7),
                                                          int((ground + 10.0) * 1000), 10_000, 0, 150, 0, 0))
        if k % 5 == 0 and k != 420:
            q = [math.cos(-math.pi / 4), 0.0, math.sin(-math.pi / 4), 0.0]       # nadir
            send(camera, mav.MAVLink_camera_image_captured_message(
                int(boot * 1000), 0, 0, int(lat * 1e7), int(lon * 1e7), int((ground + 10.0) * 1000), 10_000, q,
                photo, 1, f"DSC{photo:05d}.JPG".encode()))
            photo += 1
        boot += 0.2
        wall += 0.2
    log.close()
    return photo


def test_an_ugly_tlog_replays_to_the_real_track(tmp_path):
    path = tmp_path / "arducopter.tlog"
    photos = ugly_tlog(path)
    s = replay([path], tmp_path / "run")
    ev = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in ev]
    assert "reboot" in kinds and "no_fix_dropped" in kinds and "position_jump" in kinds
    reboot = next(e for e in ev if e["event"] == "reboot")
    assert reboot["boot_before_s"] == pytest.approx(279.0, abs=0.3) and reboot["boot_after_s"] == pytest.approx(19.0)
    assert next(e for e in ev if e["event"] == "no_fix_dropped")["reports"] == 150
    assert next(e for e in ev if e["event"] == "position_jump")["cut"] == 1
    _head, a = ts(tmp_path / "run")
    x, y, z = a[:, 3], a[:, 4], a[:, 7]
    ok = np.isfinite(x)
    # the real track: a 180 m line north from the first valid fix, never the 5,967 km of (0, 0)
    assert np.nanmax(np.hypot(x, y)) < 200 and np.nanmax(y) - np.nanmin(y) == pytest.approx(179.7, abs=1.0)
    assert np.nanmax(np.abs(x - x[ok][0])) < 0.5
    # never interleaved: through the reboot the vehicle moves on at its 1.5 m/s
    v = np.hypot(np.diff(x[ok]), np.diff(y[ok])) / np.diff(a[ok, 0])
    assert v.max() < 3.0
    # altitude from relative_alt (10 m), not AMSL minus the first report: the flight observed
    assert np.nanmedian(z) == pytest.approx(10.0, abs=0.01) and s["J_final"] < 0.99 * s["J0"]
    # the photos the log holds, and only those
    rows = list(csv.DictReader((tmp_path / "run" / "images.csv").read_text().splitlines()))
    assert len(rows) == photos and rows[0]["file"] == "DSC00000.JPG"
    assert float(rows[0]["pitch_deg"]) == pytest.approx(-90.0, abs=0.1)
    assert all(abs(float(r["x"]) - x[ok][0]) < 0.5 for r in rows)


def dataflash(path, messages):
    """A DataFlash .bin as ArduPilot writes them: FMT records, then messages (HEAD 0xA3 0x95, type, payload).

    ``messages``: (name, values) in the formats below, ArduPilot's field names (Lat/Lng in 1e-7 deg, Alt in
    cm for 'e', RelHomeAlt in m)."""
    import struct

    formats = {"GPS": (130, "QBBLLe", "TimeUS,I,Status,Lat,Lng,Alt"),
               "POS": (131, "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt"),
               "CAM": (132, "QBHLLeeeccC", "TimeUS,I,Img,Lat,Lng,Alt,RelAlt,GPSAlt,Roll,Pitch,Yaw")}
    codes = {"Q": "Q", "B": "B", "H": "H", "L": "i", "e": "i", "f": "f", "c": "h", "C": "H"}
    out = bytearray()

    def fmt_record(t, length, name, fmt, cols):
        return struct.pack("<BBBBB4s16s64s", 0xA3, 0x95, 128, t, length, name.encode(), fmt.encode(), cols.encode())

    out += fmt_record(128, 89, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns")
    for name, (t, fmt, cols) in formats.items():
        out += fmt_record(t, 3 + struct.calcsize("<" + "".join(codes[c] for c in fmt)), name, fmt, cols)
    for name, values in messages:
        t, fmt, _ = formats[name]
        out += struct.pack("<BBB", 0xA3, 0x95, t) + struct.pack("<" + "".join(codes[c] for c in fmt), *values)
    path.write_bytes(bytes(out))
    return path


def test_a_dataflash_log_with_a_no_fix_start_and_camera_replays(tmp_path):
    import pymap3d

    lat0, lon0, ground = 44.5906, 7.4917, 590.0
    msgs = []
    for k in range(50):                                  # 10 s before the fix: status 1, 0/0
        msgs.append(("GPS", (int(k * 0.2e6), 0, 1, 0, 0, 0)))
        msgs.append(("POS", (int(k * 0.2e6), 0, 0, 0.0, 0.0, 0.0)))
    photos = 0
    for k in range(50, 450):                             # 80 s at 5 Hz, 10 m up, flying east at 1 m/s
        t = int(k * 0.2e6)
        lat, lon, _ = pymap3d.enu2geodetic((k - 50) * 0.2, 8.0, 0.0, lat0, lon0, 0.0)
        la, lo = int(round(lat * 1e7)), int(round(lon * 1e7))
        msgs.append(("GPS", (t, 0, 3, la, lo, int((ground + 10) * 100))))
        msgs.append(("POS", (t, la, lo, ground + 10.0, 10.0, 10.0)))
        if k % 10 == 0:
            photos += 1
            msgs.append(("CAM", (t, 0, photos, la, lo, int((ground + 10) * 100), 1000, int((ground + 10) * 100),
                                 0, 0, 9000)))
    path = dataflash(tmp_path / "00000042.BIN", msgs)
    s = replay([path], tmp_path / "run")
    ev = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert next(e for e in ev if e["event"] == "no_fix_dropped")["reports"] == 100
    _head, a = ts(tmp_path / "run")
    x, y, z = a[:, 3], a[:, 4], a[:, 7]
    assert np.nanmax(x) - np.nanmin(x) == pytest.approx(79.8, abs=0.5) and np.nanmax(np.abs(y - y[0])) < 0.3
    assert np.nanmedian(z) == pytest.approx(10.0, abs=0.05) and s["J_final"] < s["J0"]
    rows = list(csv.DictReader((tmp_path / "run" / "images.csv").read_text().splitlines()))
    assert len(rows) == photos and float(rows[0]["yaw_deg"]) == pytest.approx(90.0)
    assert float(rows[0]["pitch_deg"]) == pytest.approx(-90.0)


def test_a_tlog_replays_heights_against_the_home_the_vehicle_took_off_from(tmp_path):
    """As PX4 logs it: home set on the ground, then moved in the air (its altitude corrections after take-off,
    HOME_POSITION's altitude and z together) and set afresh 75 m away where the vehicle lands. The replay takes
    the height against the home of the take-off, as a flight does: 10 m all along (9.65 m against the last
    home); and that home is the field's origin."""
    path = tmp_path / "px4.tlog"
    log = Tlog(path)
    ap = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    lat0, lon0, ground = 44.5905605, 7.4917301, 300.0
    wall, boot = 1.7e9, 30.0

    def send(msg):
        log.write_packet(msg.pack(ap), wall=wall)

    def home(lat, lon, z):
        send(mav.MAVLink_home_position_message(int(lat * 1e7), int(lon * 1e7), int((ground - z) * 1000), 0.0, 0.0, z,
                                                [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0))

    send(mav.MAVLink_gps_raw_int_message(int(boot * 1e6), 3, int(lat0 * 1e7), int(lon0 * 1e7), 0, 100, 100, 0, 0, 12))
    send(mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_ON_GROUND))
    home(lat0, lon0, -0.17)
    send(mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_IN_AIR))
    for k in range(300):                                          # 60 s at 5 Hz, 10 m above the ground
        if k % 10 == 5:
            home(lat0, lon0, -0.17 - (0.86 if k % 20 == 5 else 0.35))   # PX4 moving home's altitude up
        if k == 290:
            send(mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_ON_GROUND))
            home(lat0 + 0.0006, lon0 + 0.0006, -0.40)
        z = -10.17
        send(mav.MAVLink_local_position_ned_message(int(boot * 1000), 0.0, 0.0, z, 0.0, 0.0, 0.0))
        send(mav.MAVLink_global_position_int_message(int(boot * 1000), int(lat0 * 1e7), int(lon0 * 1e7),
                                                      int((ground + 10.0) * 1000), 10_000, 0, 0, 0, 0))
        boot += 0.2
        wall += 0.2
    log.close()
    (tr,) = read_tlog(path)
    assert tr.rel is not None and np.allclose(tr.rel, 10.0, atol=1e-6), (tr.rel.min(), tr.rel.max())
    assert tr.home is not None and tr.home[:2] == pytest.approx((lat0, lon0), abs=1e-7)
