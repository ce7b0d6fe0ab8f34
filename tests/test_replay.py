"""Replay: PX4 ULog, MAVLink tlogs and run directories back into the run-directory contract."""
import csv

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from fleet_bridge.flight import demo
from fleet_bridge.link import Tlog
from fleet_bridge.replay import ReplayError, read_ulog, replay
from fleet_bridge.report import report
from mission.config import FlightConfig, load_mission

from .conftest import DATA, free_udp_base

# Real-time flights over UDP on a shared 2-core machine: a test that loses a race with the scheduler is
# run once more (the same assertions); a real defect fails both times.
pytestmark = pytest.mark.flaky(reruns=1)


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
    assert abs(s["J_final"] - f[-1, 1]) <= 0.01 * J0, (s["J_final"] / J0, f[-1, 1] / J0)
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
