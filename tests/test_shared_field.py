"""Several bridges on one field over a real Mosquitto: the shared J, the separation across bridges, a bridge
killed and resumed."""
import asyncio
import functools
import json
import operator
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fleet_bridge.flight import demo
from fleet_bridge.rundir import read_timeseries
from mission.config import FlightConfig, ShareConfig, dump_mission, load_mission
from mission.frames import FieldFrame

from .conftest import emulate, free_udp_base
from .test_mqtt import MOSQUITTO, Broker

pytestmark = [pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto is not installed (.ci/run installs it)"),
              pytest.mark.xdist_group("shared-field")]

STARTS = [[3.0 + 4.0 * i, 2.0] for i in range(6)]
# real time: at 1.5x two bridges in one process with their emulators on 2 cores fell behind their vehicles
# (closest approach 0.29 m across bridges, 0.79 m within one; 1.30 and 2.08 m in real time)
SPEED = 1.0
NEED = 0.5 + 0.5   # d_ca + the flight's collision margin


def field(starts, duration=20.0):
    """A 40 x 40 m field that six vehicles do not finish in a minute, flown at 5 m (a quicker take-off and
    landing than the preset's 10 m)."""
    return load_mission(preset="ifac2022", overrides={"name": "field", "field": {"x": [0.0, 40.0], "y": [0.0, 40.0]},
                                                       "fleet": {"start": starts, "z_c": 5.0},
                                                       "run": {"duration": duration}})


def share(broker, bridge):
    return ShareConfig(broker=f"127.0.0.1:{broker.port}", mission_id="orchard-7", bridge=bridge)


def track(run, split=None):
    """Mission time, positions (T, N, 2), J / J0, the wall clock of each row and the events. ``split``: rows
    from then on were written by the resumed run (its own coverage start)."""
    ts = read_timeseries(run)
    n = sum(1 for k in ts if k.startswith("x"))
    P = np.stack([np.stack([ts[f"x{i + 1}"], ts[f"y{i + 1}"]], -1) for i in range(n)], 1)
    ev = [json.loads(line) for line in (run / "events.jsonl").read_text().splitlines()]
    starts = [e["wall"] - e["t"] for e in ev if e["event"] == "coverage_start"]
    wall = ts["t"] + starts[0]
    if split is not None:
        wall[split:] = ts["t"][split:] + starts[1]
    return ts["t"], P, ts["J"] / ts["J"][0], wall, ev


def ledger(run, peer=None):
    """The exposure a run's share.npz holds: its own (peer None) or what it merged from a peer."""
    with np.load(run / "share.npz") as d:
        if peer is None:
            return d["exposed"].copy()
        return d[f"p{list(d['peers']).index(peer)}_applied"].copy()


def across(a, b, split_b=None):
    """The least distance between a vehicle of run a and one of run b at the same wall time (b's positions
    carried across a gap in its record: its vehicles held there)."""
    _, Pa, _, wa, _ = track(a)
    _, Pb, _, wb, _ = track(b, split_b)
    best = np.inf
    for j in range(Pb.shape[1]):
        ok = np.isfinite(Pb[:, j, 0])
        xb = np.interp(wa, wb[ok], Pb[ok, j, 0], left=np.nan, right=np.nan)
        yb = np.interp(wa, wb[ok], Pb[ok, j, 1], left=np.nan, right=np.nan)
        d = np.hypot(Pa[:, :, 0] - xb[:, None], Pa[:, :, 1] - yb[:, None])
        best = min(best, np.nanmin(d))
    return best


async def _page_shows(consoles, names, seen):
    """Bridge a's operator page (fly --web): poll its state until it lists ``names`` (the other bridge's
    vehicles) beside its own, and keep what it showed."""
    import aiohttp

    while not any(c.url for c in consoles):       # bridge b's console (no page) is made too
        await asyncio.sleep(0.1)
    async with aiohttp.ClientSession(next(c.url for c in consoles if c.url)) as c:
        while True:
            s = await (await c.get("/api/state")).json()
            shown = {v["name"]: v for v in s["vehicles"]}
            if names <= shown.keys() and all(shown[n]["x"] is not None for n in names):
                seen.update(shown)
                return
            await asyncio.sleep(0.5)


async def test_two_bridges_of_three_fly_one_field_as_one_bridge_of_six(tmp_path, monkeypatch):
    from fleet_bridge.operator import OperatorConsole, OperatorOptions

    broker = Broker(tmp_path).start()
    fs = FlightConfig(end_fraction=0.0, time_limit=20.0)
    consoles: list = []
    real_enter = OperatorConsole.__aenter__

    async def spy(self):
        consoles.append(self)
        return await real_enter(self)
    seen: dict = {}
    try:     # one bridge keeps up at 2x (J is compared in mission time)
        await demo(6, tmp_path / "one", "pymavlink", free_udp_base(6), speed_factor=2.0, mission=field(STARTS),
                   settings=fs)
        monkeypatch.setattr(OperatorConsole, "__aenter__", spy)
        page = asyncio.create_task(_page_shows(consoles, {"1", "2", "3", "b:1", "b:2", "b:3"}, seen))
        a, b = await asyncio.gather(
            demo(3, tmp_path / "a", "pymavlink", free_udp_base(3), speed_factor=SPEED, mission=field(STARTS[:3]),
                 settings=fs, share=share(broker, "a"),
                 console=OperatorOptions(web=("127.0.0.1", 0), token="t" * 16, status=False)),
            demo(3, tmp_path / "b", "pymavlink", free_udp_base(3) + 7, speed_factor=SPEED, mission=field(STARTS[3:]),
                 settings=fs, share=share(broker, "b")))
        await asyncio.wait_for(page, 5)
    finally:
        broker.stop()
    # bridge a's own page showed b's vehicles, numbered apart from its own and named by bridge
    assert {seen[f"b:{i}"]["id"] for i in (1, 2, 3)} == {101, 102, 103} and seen["b:1"]["mode"] == "bridge b"
    t1, _, J1, _, _ = track(tmp_path / "one")
    for run, s in (("a", a), ("b", b)):
        t, _, J, _, ev = track(tmp_path / run)
        other = "b" if run == "a" else "a"
        assert s["share"]["peers"][other]["duplicates"] == 0 and s["share"]["invalid"] == 0
        assert any(e["event"] == "share_peer_joined" and e["bridge"] == other for e in ev)
        assert not any(e["event"] == "share_peer_lost" for e in ev)
        # every bridge's J is the field's: the other's exposure merged (about as much as its own)
        merged, own = s["share"]["peers"][other]["exposure_merged"], s["share"]["exposure_own"]
        assert 0.6 < merged / own < 1.6
        # within 0.04 of one bridge's J: the other bridge's drones, seen late over the broker with a growing
        # clearance, are braked for after PX4's 0.7 s run-on (autopilots.PX4.stop_run_on_s), which keeps the
        # split fleet apart sooner: at 20 s 0.020-0.023 behind (0.031 on a loaded full run; 0.004-0.009
        # braking at once; the bound was 0.03)
        for x in (5.0, 10.0, 15.0, 20.0):
            assert abs(np.interp(x, t, J) - np.interp(x, t1, J1)) <= 0.04, (run, x)
    assert across(tmp_path / "a", tmp_path / "b") >= NEED


async def test_a_killed_bridge_is_kept_clear_of_reported_lost_and_resumes_where_the_field_is(tmp_path):
    broker = Broker(tmp_path).start()
    mb = field(STARTS[3:], duration=25.0)
    (tmp_path / "b.toml").write_text(dump_mission(mb))
    base = free_udp_base(3)
    frame = FieldFrame(mb.field.origin, mb.field.heading_deg)
    home = tuple(float(v) for v in frame.to_geodetic(*STARTS[3], 0.0))
    emu = emulate(base, 3, home=home, spacing=STARTS[4][0] - STARTS[3][0], speed_factor=SPEED)
    vehicles = functools.reduce(operator.iadd, (["--vehicle", f"udpin://0.0.0.0:{base + i}"] for i in range(3)), [])
    run_b = tmp_path / "b"
    fly_b = [sys.executable, "-m", "fleet_bridge.cli", "fly", *vehicles, "--backend", "pymavlink", "--accept-risk",
             "--no-status", "--share", f"127.0.0.1:{broker.port}", "--mission-id", "orchard-7"]

    split = []

    async def bridge_b():
        first = subprocess.Popen([*fly_b, str(tmp_path / "b.toml"), "--out", str(run_b), "--bridge", "b"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        latest = run_b / "psi" / "latest.json"
        end = time.monotonic() + 120
        while not (latest.exists() and json.loads(latest.read_text())["t"] > 7) and time.monotonic() < end:
            await asyncio.sleep(0.2)
        first.send_signal(signal.SIGKILL)           # a crash: its vehicles hold in their failsafe
        first.wait()
        split.append(len(read_timeseries(run_b)["t"]))
        await asyncio.sleep(3.0)
        second = await asyncio.create_subprocess_exec(*fly_b, "--resume", str(run_b), stdout=subprocess.DEVNULL,
                                                      stderr=subprocess.PIPE)
        _, err = await asyncio.wait_for(second.communicate(), 200)
        return second.returncode, err.decode()[-3000:]

    try:
        a, (rc_b, err_b) = await asyncio.gather(
            demo(3, tmp_path / "a", "pymavlink", free_udp_base(3) + 7, speed_factor=SPEED, mission=field(STARTS[:3], 25.0),
                 settings=FlightConfig(end_fraction=0.0, time_limit=25.0), share=share(broker, "a")),
            bridge_b())
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(timeout=30)
        broker.stop()
    assert rc_b == 0, err_b
    _, _, Ja, wa, ev_a = track(tmp_path / "a")
    kinds = [(e["event"], e.get("bridge")) for e in ev_a]
    # the other went on, said it lost b and got it back
    assert ("share_peer_lost", "b") in kinds and ("share_peer_back", "b") in kinds
    assert kinds.index(("share_peer_lost", "b")) < kinds.index(("share_peer_back", "b"))
    assert a["outcome"] == "completed" and a["share"]["peers"]["b"]["epoch"] > 0
    lost = next(e for e in ev_a if e["event"] == "share_peer_lost")
    assert sorted(lost["vehicles"]) == ["b:1", "b:2", "b:3"]     # system ids 1-3 on both crews: named by bridge
    # kept clear of b's vehicles while they were its bridge's, and while it was lost (they held where they were)
    assert across(tmp_path / "a", run_b, split[0]) >= NEED
    tb, _, Jb, wb, ev_b = track(run_b, split[0])
    assert [e["event"] for e in ev_b].count("rejoin") == 1
    # resumed, b's J is the field's again at once: what a covered meanwhile is merged from its snapshot
    # 2 s after b's coverage went on. Without the merge b would be off by a's whole share (about 0.2 here); b
    # stays 0.008-0.011 above a from its resume on, idle (not understood yet: not the snapshot's age, it does not
    # shrink over 7 s), and was 0.022 above in a loaded CI run
    after = np.arange(len(tb)) >= split[0] + 40
    assert abs(Jb[after][0] - np.interp(wb[after][0], wa, Ja)) < 0.04
    # and nothing is counted twice or lost: b, resumed and flying on after a's end, holds a's whole exposure,
    # cell by cell, as a counted it (a's last snapshot; float64 on the wire)
    got = ledger(run_b, "a")
    assert got == pytest.approx(ledger(tmp_path / "a"), rel=1e-9, abs=1e-12) and got.sum() > 0
