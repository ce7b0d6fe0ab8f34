"""The bridge's event loop while the flight's planner runs in its thread before take-off (as ``fly`` does):
the longest the loop waited for its turn. The compiled kernels release the GIL (numba ``nogil``); before
they did, the loop was held up to 0.85 s at a time, and PX4's positions arrived in bursts that the link
took for time jumps.

    python tests/bench/planner_loop.py [PRESET]      # orchard by default, about 10 s

Prints one JSON object.
"""
import asyncio
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.flight import plan_for_flight  # noqa: E402
from mission.config import FlightConfig, load_mission  # noqa: E402
from mission.sources import scenario_for  # noqa: E402

TICK_S = 0.01


async def measure(preset: str) -> dict:
    sc = scenario_for(load_mission(preset=preset))
    gaps: list[float] = []
    planning = True

    async def ticker() -> None:
        last = time.monotonic()
        while planning:
            await asyncio.sleep(TICK_S)
            now = time.monotonic()
            gaps.append(now - last)
            last = now
    task = asyncio.create_task(ticker())
    t0 = time.monotonic()
    choice = await asyncio.to_thread(plan_for_flight, sc, FlightConfig(), True)
    planning = False
    await task
    return {"bench": "planner-loop", "preset": preset, "plan_s": round(time.monotonic() - t0, 2),
            "chosen": None if choice is None else choice.label, "ticks": len(gaps),
            "worst_loop_gap_s": round(max(gaps), 3), "p99_loop_gap_s": round(sorted(gaps)[int(0.99 * len(gaps))], 3)}


if __name__ == "__main__":
    print(json.dumps(asyncio.run(measure(sys.argv[1] if len(sys.argv) > 1 else "orchard"))))
