"""Kill the bridge mid-mission, resume: psi comes back from the last state and the mission completes."""
import csv
import functools
import json
import operator
import signal
import subprocess
import sys
import time

import numpy as np

from mission.config import dump_mission
from mission.frames import FieldFrame

from .conftest import emulate, free_udp_base
from .test_bridge import small_mission

# Real-time flights over UDP on a shared 2-core machine: a test that loses a race with the scheduler is
# run once more (the same assertions); a real defect fails both times.



def rows(path):
    with open(path / "timeseries.csv") as f:
        r = list(csv.reader(f))
    return r[0], np.array([[float(x) for x in row] for row in r[1:]])


def test_resume_after_a_bridge_crash(tmp_path):
    m = small_mission().model_copy()
    m = m.model_copy(update={"run": m.run.model_copy(update={"end_fraction": 0.1, "duration": 150.0})})
    (tmp_path / "mission.toml").write_text(dump_mission(m))
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    home = tuple(float(v) for v in frame.to_geodetic(4.0, 2.0, 0.0))
    base = free_udp_base(3)
    stats = tmp_path / "emu.json"
    emu = emulate(base, 3, "--stats-json", str(stats), home=home, spacing=4, speed_factor=2)
    out = tmp_path / "run"
    vehicles = functools.reduce(operator.iadd, (["--vehicle", f"udpin://0.0.0.0:{base + i}"] for i in range(3)), [])
    try:
        first = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "fly", str(tmp_path / "mission.toml"),
                                  *vehicles, "--backend", "pymavlink", "--out", str(out), "--accept-risk"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 90
        while time.time() < deadline:
            if (out / "psi" / "latest.json").exists() and json.loads((out / "psi" / "latest.json").read_text())["t"] > 6:
                break
            time.sleep(0.2)
        first.send_signal(signal.SIGKILL)            # a crash: nothing gets to land the vehicles
        first.wait()
        _, before = rows(out)
        saved = json.loads((out / "psi" / "latest.json").read_text())
        J0 = before[0, 1]
        assert saved["J"] < 0.95 * J0
        assert before[-1, 0] - saved["t"] <= 1.1      # at most a second of coverage not in the resume state
        time.sleep(1.0)
        second = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "fly", "--resume", str(out), *vehicles,
                                 "--backend", "pymavlink", "--accept-risk"], capture_output=True, text=True, timeout=240)
        assert second.returncode == 0, second.stderr[-3000:]
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(timeout=30)
    _head, after = rows(out)
    ev = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in ev]
    assert "resume" in kinds and "rejoin" in kinds and "coverage_done" in kinds
    res = next(e for e in ev if e["event"] == "resume")
    assert abs(res["J"] - saved["J"]) < 1e-6 * J0        # J continues from where it was, not from J0
    new = after[len(before):]
    assert new[0, 1] <= saved["J"] * (1 + 1e-5) and new[0, 0] >= saved["t"]   # csv keeps 6 digits
    assert new[-1, 1] <= 0.1 * J0
    assert np.all(np.diff(new[:, 1]) <= 0)
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] is True and s["J_final"] <= 0.1 * J0
    emu_report = json.loads(stats.read_text())
    assert all(not v["armed"] for v in emu_report["vehicles"])


def test_two_sorties_from_the_command_line_with_a_battery_swap(tmp_path):
    """A 60 s mission on 1.4-minute batteries: `fly` flies the first sortie and exits 5; the emulator restarts
    (the batteries swapped) and `fly --continue` flies the second from the same psi to the mission's end."""
    m = small_mission()
    m = m.model_copy(update={"fleet": m.fleet.model_copy(update={"battery_minutes": 1.4}),
                             "flight": m.flight.model_copy(update={"end_fraction": 0.0, "time_limit": 60.0})})
    (tmp_path / "mission.toml").write_text(dump_mission(m))
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    home = tuple(float(v) for v in frame.to_geodetic(4.0, 2.0, 0.0))
    base = free_udp_base(3)
    out = tmp_path / "run"
    vehicles = functools.reduce(operator.iadd, (["--vehicle", f"udpin://0.0.0.0:{base + i}"] for i in range(3)), [])
    runs = []
    for args in (["fly", str(tmp_path / "mission.toml"), "--out", str(out)], ["fly", "--continue", str(out)]):
        # 3x: at 4x the autopilots' 1 s offboard-loss window is 0.25 s of the bridge's wall time, and one
        # fresh-clone run lost all three to Return when the bridge was held up that long on a loaded machine
        emu = emulate(base, 3, "--stats-json", str(tmp_path / "emu.json"), home=home, spacing=4, speed_factor=3)
        try:
            runs.append(subprocess.run([sys.executable, "-m", "fleet_bridge.cli", *args, *vehicles, "--backend",
                                        "pymavlink", "--accept-risk", "--no-status"], capture_output=True, text=True,
                                       timeout=240))
        finally:
            emu.send_signal(signal.SIGINT)
            emu.wait(timeout=30)
        assert all(not v["armed"] for v in json.loads((tmp_path / "emu.json").read_text())["vehicles"])
        if len(runs) == 1:
            _, first = rows(out)
    assert runs[0].returncode == 5, runs[0].stderr[-2000:]
    assert "swap the batteries" in runs[0].stderr
    assert runs[1].returncode == 0, runs[1].stderr[-2000:]
    ev = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    end = next(e for e in ev if e["event"] == "sortie_end")
    start = next(e for e in ev if e["event"] == "sortie_start")
    assert end["sortie"] == 1 and start["sortie"] == 2 and start["t"] >= end["t"] - 1.1
    _, after = rows(out)
    second = after[len(first):]
    assert second[0, 1] <= first[-1, 1] * (1 + 1e-5) and second[-1, 0] >= 59.8      # same psi, to the end
    s = json.loads((out / "summary.json").read_text())
    assert s["outcome"] == "completed" and s["sortie"] == 2 and s["sorties_planned"] == 2
