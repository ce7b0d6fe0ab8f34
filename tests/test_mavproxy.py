"""A ground station nobody here wrote: one scripted MAVProxy session (headless, commands on stdin) flown against
the emulator and, where the PX4 SITL package is present, against the real PX4. Both must end the same way and
tell the operator the same things (STATUSTEXT as PX4 words them; numbers may differ).

The session: connect and fetch the parameters (under 10 s), arm, `takeoff 10` (param7 is AMSL for PX4: a
target below the vehicle, no climb), disarm, arm, AUTO.TAKEOFF through `long DO_SET_MODE 1 4 2` (the default
takeoff altitude), RTL through `long DO_SET_MODE 1 4 5`, landed and disarmed.
"""
import asyncio
import os
import re
import shutil
import sys
import time
from pathlib import Path

import pytest

from fleet_bridge.px4_sitl import Px4Fleet
from sim.emulator import EmulatedFleet

from .conftest import SITL_WORKER, free_udp_base

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
PACKAGE = os.environ.get("FLEET_BRIDGE_PX4_SITL", "")
pytestmark = pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy is not installed (test extras)")

# what the operator reads, in order (PX4 SIH, measured with this session); "#" stands for any number
EXPECTED_TEXTS = [
    "Armed by external command",
    "Already higher than takeoff altitude",
    "Disarmed by external command",
    "Armed by external command",
    "Using default takeoff altitude: #.# m",
    "Takeoff detected",
    "RTL: start return at # m (# m above destination)",
    "RTL: land at destination",
    "Landing detected",
    "Disarmed by landing",
]
HOME = (47.397742, 8.545594, 488.0)
ARM_AFTER_S = 12.0     # s after MAVProxy starts (PX4 SIH: "Preflight Fail: heading estimate not stable" before)


class Session:
    """MAVProxy in a subprocess; each step sends a command and waits for what it should bring."""

    def __init__(self, master: str, state: Path):
        self.master, self.state = master, state
        self.lines: list[tuple[float, str]] = []
        self.proc: asyncio.subprocess.Process | None = None

    async def start(self) -> None:
        self.state.mkdir(parents=True, exist_ok=True)
        self.t0 = time.monotonic()
        self.proc = await asyncio.create_subprocess_exec(
            MAVPROXY, f"--master={self.master}", "--nowait", f"--state-basedir={self.state}", "--show-errors",
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
        self._reader = asyncio.create_task(self._read())

    async def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        while line := await self.proc.stdout.readline():
            self.lines.append((time.monotonic() - self.t0, line.decode(errors="replace").replace("\t", "").strip()))

    def seen(self, pattern: str, after: int = 0) -> int | None:
        for i, (_t, text) in enumerate(self.lines[after:], start=after):
            if re.search(pattern, text):
                return i
        return None

    async def wait(self, pattern: str, timeout: float, after: int = 0) -> int:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            i = self.seen(pattern, after)
            if i is not None:
                return i
            await asyncio.sleep(0.1)
        raise AssertionError(f"{self.master}: no {pattern!r} within {timeout} s; got:\n" +
                             "\n".join(t for _, t in self.lines[-40:]))

    async def send(self, command: str) -> int:
        assert self.proc is not None and self.proc.stdin is not None
        mark = len(self.lines)
        self.proc.stdin.write((command + "\n").encode())
        await self.proc.stdin.drain()
        return mark

    async def close(self) -> None:
        if self.proc is not None and self.proc.returncode is None:
            self.proc.kill()
            await self.proc.wait()
        self._reader.cancel()

    async def run(self) -> dict:
        """The scripted session; returns what the operator saw."""
        await self.start()
        try:
            params = await self.wait(r"Received \d+ parameters", 10.0)
            params_s = self.lines[params][0]
            # PX4 SIH refuses to arm until its heading estimate settles (about 5-8 s after start)
            await asyncio.sleep(max(0.0, ARM_AFTER_S - (time.monotonic() - self.t0)))
            first = await self.send("arm throttle")
            await self.wait(r"^ARMED$", 10.0, first)
            mark = await self.send("takeoff 10")
            await self.wait("Already higher than takeoff altitude|Takeoff detected", 10.0, mark)
            await asyncio.sleep(1.0)
            await self.wait(r"^DISARMED$", 10.0, await self.send("disarm"))
            await asyncio.sleep(1.0)
            await self.wait(r"^ARMED$", 10.0, await self.send("arm throttle"))
            mark = await self.send("long DO_SET_MODE 1 4 2")
            mark = await self.wait("Takeoff detected", 20.0, mark)
            await self.wait(r"Mode LOITER", 20.0, mark)
            await asyncio.sleep(2.0)
            mark = await self.send("long DO_SET_MODE 1 4 5")
            done = await self.wait(r"^DISARMED$", 60.0, mark)
            rtl_s = self.lines[done][0] - self.lines[mark][0] if mark < len(self.lines) else None
            await asyncio.sleep(1.0)
        finally:
            await self.close()
        # what the commands brought (start-up health chatter before the first one is PX4's own business)
        texts = [re.sub(r"\d+", "#", t.split("AP: ", 1)[1]) for _, t in self.lines[first:] if "AP: " in t]
        texts = [t for t in texts if t and not t.startswith("[logger]")]
        modes = [t.split("Mode ", 1)[1] for _, t in self.lines if re.search(r"Mode [A-Z]+$", t)]
        return {"params_s": params_s, "texts": texts, "modes": modes, "rtl_s": rtl_s,
                "last": [t for _, t in self.lines if t in ("ARMED", "DISARMED")][-1]}


def check(result: dict) -> None:
    assert result["params_s"] < 10.0
    assert result["texts"] == EXPECTED_TEXTS, result["texts"]
    # TAKEOFF (no climb), back to LOITER after the disarm, TAKEOFF again, LOITER, RTL, LOITER when disarmed
    modes = [m for i, m in enumerate(result["modes"]) if i == 0 or m != result["modes"][i - 1]]
    assert modes[-6:] == ["TAKEOFF", "LOITER", "TAKEOFF", "LOITER", "RTL", "LOITER"], modes
    assert result["last"] == "DISARMED"
    assert result["rtl_s"] < 30.0                # from a 2.5 m hover at home: no climb to RTL_RETURN_ALT


async def test_mavproxy_session_on_the_emulator(tmp_path):
    base = free_udp_base(1)        # off PX4's ports: it runs beside the SITL tests (32 s off their worker)
    async with EmulatedFleet(1, base_port=base, homes=[HOME]):
        result = await Session(f"udpin:0.0.0.0:{base}", tmp_path / "mavproxy").run()
    check(result)


@SITL_WORKER
@pytest.mark.skipif(not PACKAGE or not Path(PACKAGE).exists(),
                    reason="no PX4 SITL package: set FLEET_BRIDGE_PX4_SITL to a PX4 SITL tree or its .tar.gz")
async def test_mavproxy_session_on_px4_ends_the_same_way(tmp_path):
    with Px4Fleet(PACKAGE, [HOME], tmp_path / "px4"):
        result = await Session("udpin:0.0.0.0:14550", tmp_path / "mavproxy").run()   # PX4's GCS link
    check(result)
