"""Emulator and bridge benchmarks with the emulator in its own process, so each side's CPU is its own.

    python tests/bench/fleet.py emulator   # 50 vehicles, physics 50 Hz, setpoints streamed at 20 Hz
    python tests/bench/fleet.py bridge     # 20 vehicles flown by one bridge process at 20 Hz
Each prints one JSON object.
"""
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.mavlink_link import MavlinkLink  # noqa: E402
from tests.conftest import free_udp_base  # noqa: E402


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def pct(xs, q):
    return round(float(np.percentile(xs, q)) * 1e3, 2) if len(xs) else None


def start_emulator(n: int, base: int, stats: Path, homes: str | None = None):
    cmd = [sys.executable, "-m", "fleet_bridge.cli", "emulate", "--vehicles", str(n), "--base-port", str(base),
           "--listen-base", "0", "--stats-json", str(stats)]
    if homes:
        cmd += ["--home", homes, "--spacing", "3"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    for _ in range(n + 1):
        p.stdout.readline()
    return p


def stop_emulator(p, stats: Path) -> dict:
    p.send_signal(signal.SIGINT)
    p.wait(timeout=30)
    return json.loads(stats.read_text())


async def emulator_bench(n: int = 50, seconds: float = 20.0) -> dict:
    base = free_udp_base(n)
    stats = Path(tempfile.mkdtemp()) / "stats.json"
    p = start_emulator(n, base, stats)
    links = [MavlinkLink(f"udpin://0.0.0.0:{base + i}") for i in range(n)]
    try:
        await asyncio.gather(*(ln.connect() for ln in links))
    except Exception:
        p.kill()                     # never leave 50 vehicles running behind a failed benchmark
        raise
    for ln in links:
        ln.streaming = True          # stream setpoints at 20 Hz (vehicles stay on the ground: disarmed)
    c0, w0 = cpu_seconds(p.pid), time.monotonic()
    end = w0 + seconds
    k = 0
    while time.monotonic() < end:
        for ln in links:
            ln.set_velocity(np.sin(k / 10), np.cos(k / 10), 0.0)
        k += 1
        await asyncio.sleep(0.05)
    cpu = (cpu_seconds(p.pid) - c0) / (time.monotonic() - w0)
    await asyncio.gather(*(ln.close() for ln in links))
    rep = stop_emulator(p, stats)
    lat = [x for v in rep["vehicles"] for x in v["motion_latency"]]
    return {"bench": "emulator", "vehicles": n, "physics_hz": 50, "seconds": seconds,
            "emulator_cpu_fraction_of_one_core": round(cpu, 3), "setpoints": sum(v["setpoints"] for v in rep["vehicles"]),
            "setpoint_to_motion_ms_p50": pct(lat, 50), "setpoint_to_motion_ms_p99": pct(lat, 99),
            "setpoint_to_motion_ms_max": pct(lat, 100)}


async def bridge_bench(n: int = 20, seconds: float = 30.0) -> dict:
    from fleet_bridge.flight import FlyRequest, fly
    from mission.config import FlightConfig, load_mission
    from mission.frames import FieldFrame

    start = [[5.0 + 3.0 * i, 1.0] for i in range(n)]
    m = load_mission(preset="ifac2022", overrides={"fleet": {"start": start}, "field": {"x": [0.0, 80.0]}})
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    lat, lon, alt = frame.to_geodetic(5.0, 1.0, 0.0)
    base = free_udp_base(n)
    stats = Path(tempfile.mkdtemp()) / "stats.json"
    # the emulator puts homes 3 m apart eastwards from vehicle 1: the mission's start positions
    p = start_emulator(n, base, stats, f"{float(lat)},{float(lon)},{float(alt)}")
    out = Path(tempfile.mkdtemp()) / "run"
    c0, w0 = time.process_time(), time.monotonic()
    try:
        s = await fly(FlyRequest(m, [f"udpin://0.0.0.0:{base + i}" for i in range(n)], out, "pymavlink",
                                 settings=FlightConfig(end_fraction=0.0, time_limit=seconds), accept_risk=True))
    except Exception:
        p.kill()
        raise
    cpu = (time.process_time() - c0) / (time.monotonic() - w0)
    rep = stop_emulator(p, stats)
    gaps = [x for v in rep["vehicles"] for x in v["setpoint_gaps_offboard"]]
    resp = [x for v in rep["vehicles"] for x in v["response_latency"]]
    return {"bench": "bridge", "vehicles": n, "coverage_s": seconds, "ticks": s["ticks"],
            "bridge_cpu_fraction_of_one_core": round(cpu, 3),
            "setpoint_interval_ms_p50": pct(gaps, 50), "setpoint_interval_ms_p99": pct(gaps, 99),
            "position_to_setpoint_ms_p50": pct(resp, 50), "position_to_setpoint_ms_p99": pct(resp, 99),
            "J_final_fraction": round(s["J_final_fraction"], 3)}


if __name__ == "__main__":
    which = sys.argv[1:] or ["emulator", "bridge"]
    for w in which:
        res = asyncio.run(emulator_bench() if w == "emulator" else bridge_bench())
        print(json.dumps(res), flush=True)
