"""The command line as users run it: simulate -> run directory -> report; bench prints JSON."""
import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from .conftest import SITL_WORKER, free_udp_base


def fb(*args, check=True):
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise AssertionError(f"fleet-bridge {' '.join(args)} failed:\n{r.stdout}\n{r.stderr}")
    return r


def test_simulate_writes_the_run_directory_contract_and_report_draws_it(tmp_path):
    out = tmp_path / "run"
    r = fb("simulate", "--preset", "ifac2022", "--duration", "30", "--out", str(out), "--quiet")
    assert "run directory" in r.stdout
    with open(out / "timeseries.csv") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    assert head[:3] == ["t", "J", "J_near"]
    assert head[3:] == [f"{k}{i}" for i in (1, 2, 3) for k in ("x", "y", "vx", "vy")]
    assert len(rows) - 1 == 30 * 20 + 1                      # one row per tick, t = 0 .. 30 s
    t = np.array([float(r[0]) for r in rows[1:]])
    np.testing.assert_allclose(np.diff(t), 0.05, atol=1e-3)
    assert float(rows[1][3]) == 5.0 and float(rows[1][4]) == 0.5  # drone 1 starts at the seed's p1
    s = json.loads((out / "summary.json").read_text())
    for key in ("J0", "J_final", "t_10pct", "t_1pct", "max_speed", "min_separation", "dropped_mass"):
        assert key in s
    assert s["J_final"] < s["J0"] and s["max_speed"] <= 5.0 + 1e-9 and s["min_separation"] >= 0.5
    assert s["gamma_used"] == 5000.0                          # the seed's, kept by the ifac2022 preset
    assert (out / "mission.toml").exists() and (out / "psi" / "psi_000000.npy").exists()
    assert len(list((out / "psi").glob("psi_*.npy"))) == 30 // 5 + 1
    r = fb("report", str(out))
    for name in ("J.png", "speed_jnear.png", "psi_snapshots.png", "phi_polar.png", "psi.gif"):
        assert (out / "figures" / name).stat().st_size > 1000


def test_orchard_preset_contract_and_the_gamma_it_used(tmp_path):
    out = tmp_path / "orchard"
    fb("simulate", "--preset", "orchard", "--duration", "5", "--out", str(out), "--quiet")
    s = json.loads((out / "summary.json").read_text())
    sigma, delta = 1.0, 5.0
    fb_box = s["flight_box"]
    area = (fb_box[1] - fb_box[0]) * (fb_box[3] - fb_box[2])
    assert s["gamma_used"] == pytest.approx(2 * delta * 2 * np.pi * sigma ** 2 * s["J0"] / area)   # gamma = "auto"
    grid = np.load(out / "field.npz")["grid"]
    assert grid.shape == (6,) and np.load(out / "psi" / "psi0.npy").shape == (int(grid[4]), int(grid[5]))
    assert 'gamma = "auto"' in (out / "mission.toml").read_text()
    plan = json.loads((out / "plan.json").read_text())                     # planned before take-off
    assert s["plan"] == plan["chosen"] and len(plan["candidates"]) > 10
    assert 'planner = "auto"' in (out / "mission.toml").read_text()


def test_simulate_reports_bad_input_clearly(tmp_path):
    r = fb("simulate", "--preset", "nope", "--out", str(tmp_path / "x"), check=False)
    assert r.returncode == 2 and "preset 'nope' not found" in r.stderr
    r = fb("simulate", "--priority", str(tmp_path / "missing.tif"), "--out", str(tmp_path / "x"), check=False)
    assert r.returncode == 2 and "missing.tif: priority raster not found" in r.stderr
    r = fb("report", str(tmp_path), check=False)
    assert r.returncode == 2 and "not a run directory" in r.stderr


def test_bench_prints_one_json_object():
    r = fb("bench", "--json", "--scenario", "ifac2022")
    res = json.loads(r.stdout)            # exactly one JSON object, whatever the solver prints
    for key in ("tick_ms_median", "compression_s", "compression_peak_mb", "sim_wall_s", "build_peak_mb"):
        assert isinstance(res[key], (int, float)) and res[key] > 0
    assert res["virtual_cells"] == 19_500_000
    assert res["reference_grid"] == [94, 140] and "CVXOPT" in res["reference"]


@SITL_WORKER
def test_a_20_vehicle_demo_completes_and_exits_0(tmp_path):
    """20 vehicles: MAVSDK 4.1 fails with 20 or more links (a corrupted fence upload, an abort on exit: rc 134),
    so the demo says so and flies them with pymavlink, to the end: all 20 to the coverage goal, none lost or
    handed to a failsafe, apart. (With the vehicles in the bridge's process they fell behind real time on one
    saturated core: lost at once, or all in Return after an offboard loss, which was reported as completed.)"""
    r = fb("demo", "--vehicles", "20", "--out", str(tmp_path / "d20"), "--no-status", "--base-port",
           str(free_udp_base(20)), check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "flying them with --backend pymavlink" in r.stderr
    s = json.loads((tmp_path / "d20" / "summary.json").read_text())
    assert s["outcome"] == "completed" and s["drones"] == 20
    ev = [json.loads(line) for line in (tmp_path / "d20" / "events.jsonl").read_text().splitlines()]
    names = [e["event"] for e in ev]
    assert "coverage_done" in names and "vehicle_out" not in names, [e for e in ev if e["event"] == "vehicle_out"]
    assert s["min_separation"] >= 0.5                   # d_ca of the ifac2022 preset
