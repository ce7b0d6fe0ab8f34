"""The probe mission (3 drones, 24 x 24 m, 40 s) on the real ArduCopter SITL, beside the emulator and, where
its package is set, PX4 SITL (SIH), in the same run; pymavlink (MAVSDK's ArduPilot support is partial). Or the
orchard preset (300 s) on 3 ArduCopter vehicles against the planner's prediction, per execution.

    FLEET_BRIDGE_ARDUPILOT_SITL=PACKAGE [FLEET_BRIDGE_PX4_SITL=PACKAGE] python tests/bench/ardupilot.py [--speedup 2]
    FLEET_BRIDGE_ARDUPILOT_SITL=PACKAGE python tests/bench/ardupilot.py --orchard [--speedup 4]   # (about 4 min)

Prints one JSON object per run (the columns of tests/bench/px4.py).
"""
import argparse
import asyncio
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.bench import stdout_to_stderr  # noqa: E402
from fleet_bridge.flight import demo, demo_ardupilot, demo_px4  # noqa: E402
from mission.config import FlightConfig, load_mission  # noqa: E402
from tests.bench.px4 import FIELD, SECONDS, orchard_row, summary_row  # noqa: E402
from tests.conftest import free_udp_base  # noqa: E402


async def runs(ardupilot: str, px4: str | None, speedup: float) -> list[dict]:
    m = load_mission(preset="ifac2022", overrides=FIELD)
    flight = FlightConfig(end_fraction=0.0, time_limit=SECONDS, setpoint="velocity")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        await demo_ardupilot(3, out / "ap", ardupilot, speedup=speedup, mission=m, settings=flight)
        rows.append(summary_row(f"ArduCopter SITL (pymavlink, {speedup:g}x)", out / "ap"))
        await demo(3, out / "emu", "pymavlink", free_udp_base(3), speed_factor=speedup, mission=m, settings=flight)
        rows.append(summary_row(f"emulator (pymavlink, {speedup:g}x)", out / "emu"))
        if px4:
            await demo_px4(3, out / "px4", px4, "pymavlink", mission=m, settings=flight)
            rows.append(summary_row("PX4 SITL SIH (pymavlink)", out / "px4"))
    return rows


async def orchard(ardupilot: str, speedup: float) -> list[dict]:
    """The orchard preset on 3 ArduCopter vehicles, flown in GUIDED (velocity setpoints) and as AUTO missions."""
    m = load_mission(preset="orchard", overrides={"run": {"duration": 300.0}})
    flight = m.flight.model_copy(update={"end_fraction": 0.0, "setpoint": "velocity"})
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for execution in ("offboard", "mission"):
            mm = m.model_copy(update={"plan": m.plan.model_copy(update={"execution": execution})})
            out = Path(tmp) / execution
            await demo_ardupilot(3, out, ardupilot, speedup=speedup, mission=mm, settings=flight)
            rows.append({"execution": execution, **orchard_row(f"ArduCopter SITL (pymavlink, {speedup:g}x)", out)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speedup", type=float, help="ArduCopter's speed-up (default 2; 4 for --orchard)")
    ap.add_argument("--orchard", action="store_true", help="the orchard preset against its plan instead")
    args = ap.parse_args()
    package = os.environ.get("FLEET_BRIDGE_ARDUPILOT_SITL")
    if not package:
        sys.exit("set FLEET_BRIDGE_ARDUPILOT_SITL to an ArduCopter SITL tree or its .tar.gz")
    with stdout_to_stderr():
        if args.orchard:
            rows = asyncio.run(orchard(package, args.speedup or 4.0))
        else:
            rows = asyncio.run(runs(package, os.environ.get("FLEET_BRIDGE_PX4_SITL"), args.speedup or 2.0))
    for r in rows:
        print(json.dumps({"bench": "ardupilot-orchard" if args.orchard else "ardupilot-probe", **r}))


if __name__ == "__main__":
    main()
