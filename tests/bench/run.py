"""Benchmarks (not tests): `python tests/bench/run.py` prints one JSON object per benchmark.

    python tests/bench/run.py                 # everything
    python tests/bench/run.py ifac2022 large  # the controller scenarios only
    python tests/bench/run.py emulator bridge # the MAVLink side (tests/bench/fleet.py)
"""
import asyncio
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from fleet_bridge.bench import SCENARIOS, run, stdout_to_stderr
from tests.bench.fleet import bridge_bench, emulator_bench

if __name__ == "__main__":
    for name in sys.argv[1:] or [*SCENARIOS, "emulator", "bridge"]:
        if name == "emulator":
            res = asyncio.run(emulator_bench())
        elif name == "bridge":
            res = asyncio.run(bridge_bench())
        else:
            with stdout_to_stderr():       # native code may print on stdout: one JSON object per line here
                res = run(name)
        print(json.dumps(res), flush=True)
