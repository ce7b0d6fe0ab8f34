"""Live MQTT telemetry against a real Mosquitto broker started by the tests."""
import asyncio
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest

from fleet_bridge.flight import demo
from fleet_bridge.mqtt import SCHEMA, BrokerSettings
from mission.config import FlightConfig

from .conftest import SITL_WORKER, free_udp_base
from .test_bridge import small_mission

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None)
pytestmark = pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto is not installed (.ci/run installs it)")
SCHEMAS = json.loads(SCHEMA.read_text())


COLD_START_S = 180.0      # s a simulate subprocess may take to publish: its first run compiles the kernels


def simulate_live(tmp_path: Path, port: int) -> subprocess.Popen:
    """`simulate --broker` in a process of its own, which dumps its threads' stacks on SIGABRT."""
    return subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "simulate", "--duration", "60", "--quiet",
                             "--out", str(tmp_path / "run"), "--broker", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONFAULTHANDLER": "1"})


def finish(p: subprocess.Popen) -> str:
    """Its stderr once it has exited; if it hangs, where (its stacks) in the failure."""
    try:
        return p.communicate(timeout=COLD_START_S)[1]
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGABRT)
        pytest.fail(f"simulate --broker did not exit:\n{p.communicate(timeout=30)[1][-6000:]}")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Broker:
    def __init__(self, tmp: Path):
        self.port = free_tcp_port()
        self.conf = tmp / "mosquitto.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
        self.proc = None

    def start(self):
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.2).close()
                return self
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start")

    def stop(self):
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def broker(tmp_path):
    b = Broker(tmp_path).start()
    yield b
    b.stop()


def kind_of(topic: str) -> str:
    parts = topic.split("/")
    return {"status": "status", "coverage": "coverage", "events": "event", "psi": "psi"}.get(parts[3], "state")


async def collect(port: int, into: list, stop: asyncio.Event, pattern="fleet-bridge/v1/#"):
    import aiomqtt

    while not stop.is_set():
        try:
            async with aiomqtt.Client("127.0.0.1", port) as c:
                await c.subscribe(pattern, qos=1)
                while not stop.is_set():
                    try:
                        msg = await asyncio.wait_for(anext(c.messages), 0.2)
                    except TimeoutError:
                        continue
                    into.append((str(msg.topic), json.loads(msg.payload), msg.retain))
        except aiomqtt.MqttError:
            await asyncio.sleep(0.2)


def validate(msgs):
    for topic, payload, _ in msgs:
        jsonschema.validate(payload, {**SCHEMAS["$defs"][kind_of(topic)], "$defs": SCHEMAS["$defs"]})


@SITL_WORKER
async def test_demo_publishes_valid_telemetry(tmp_path, broker):
    msgs, stop = [], asyncio.Event()
    sub = asyncio.create_task(collect(broker.port, msgs, stop))
    await asyncio.sleep(0.3)
    # at 2x: in a loaded full run (3 workers beside PX4 SITL) the first ticks of coverage once took 0.6 s of wall
    # time, 1.8 s of vehicle time at 3x and past PX4's 1 s offboard-loss timeout: all three took RTL at 1.36 s
    await demo(3, tmp_path / "run", "pymavlink", free_udp_base(3), speed_factor=2.0, mission=small_mission(),
               settings=FlightConfig(end_fraction=0.5, time_limit=60),
               broker=BrokerSettings("127.0.0.1", broker.port))
    await asyncio.sleep(0.5)
    stop.set()
    await sub
    kinds = {kind_of(t) for t, _, _ in msgs}
    assert {"status", "state", "coverage", "event", "psi"} <= kinds, kinds
    validate(msgs)
    states = [p["state"] for t, p, _ in msgs if t.endswith("/status")]
    assert states[0] == "online" and states[-1] == "done"
    sids = {p["sysid"] for t, p, _ in msgs if t.endswith("/state")}
    assert sids == {1, 2, 3}
    events = [p["event"] for t, p, _ in msgs if t.endswith("/events")]
    assert "coverage_done" in events and "landed" in events
    cov = [p["J_fraction"] for t, p, _ in msgs if t.endswith("/coverage")]
    assert cov[-1] < cov[0]


async def test_last_will_marks_a_killed_bridge_offline(tmp_path, broker):
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "demo", "--out", str(out), "--base-port",
                          str(free_udp_base(3)), "--backend", "pymavlink", "--broker", f"127.0.0.1:{broker.port}"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    import aiomqtt
    try:
        async with aiomqtt.Client("127.0.0.1", broker.port) as c:
            await c.subscribe("fleet-bridge/v1/ifac2022/status", qos=1)
            seen = []
            end = time.monotonic() + 60
            async for msg in c.messages:
                seen.append(json.loads(msg.payload)["state"])
                if seen[-1] == "online":
                    break
                assert time.monotonic() < end
            await asyncio.sleep(1.0)
            p.send_signal(signal.SIGKILL)
            async for msg in c.messages:
                seen.append(json.loads(msg.payload)["state"])
                if seen[-1] == "offline":
                    break
        # a client that comes later still reads the retained offline status
        async with aiomqtt.Client("127.0.0.1", broker.port) as c:
            await c.subscribe("fleet-bridge/v1/ifac2022/status", qos=1)
            msg = await asyncio.wait_for(anext(c.messages), 5)
            assert msg.retain and json.loads(msg.payload)["state"] == "offline"
    finally:
        if p.poll() is None:
            p.kill()
        p.wait()


async def test_broker_down_mid_mission_never_stops_it(tmp_path, broker):
    mgrs = []

    async def outage():
        # off the event loop: a broker slow to start on a loaded machine blocked the bridge's loop here, its
        # setpoints stopped and the emulated PX4s took their offboard-loss failsafe (a 3 s block hands over all
        # three, a shorter one some: a CI run ended at 15.7 % of J0)
        await asyncio.sleep(6.0)
        await asyncio.to_thread(broker.stop)
        await asyncio.sleep(3.0)
        await asyncio.to_thread(broker.start)

    task = asyncio.create_task(outage())
    s = await demo(3, tmp_path / "run", "pymavlink", free_udp_base(3), speed_factor=2.0, mission=small_mission(),
                   settings=FlightConfig(end_fraction=0.1, time_limit=90),
                   broker=BrokerSettings("127.0.0.1", broker.port), on_manager=mgrs.append)
    await task
    pub = mgrs[0].telemetry.pub
    assert s["J_final_fraction"] <= 0.1
    assert pub.stats.connects >= 2 and pub.stats.failures >= 1      # it reconnected after the outage
    assert pub.stats.dropped > 0                                      # and dropped what it could not send
    events = [json.loads(line)["event"] for line in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert "coverage_done" in events


async def test_simulate_publishes_and_watch_shows_it(tmp_path, broker):
    from fleet_bridge.watch import watch

    p = simulate_live(tmp_path, broker.port)
    screen = io.StringIO()
    # watched a few seconds at a time until coverage shows: in a fresh clone the simulator first compiles its
    # kernels (16 s on an idle machine; a loaded CI once took over a minute)
    end = time.monotonic() + COLD_START_S
    while True:
        missions = await watch(BrokerSettings("127.0.0.1", broker.port), "+", seconds=4.0, out=screen)
        seen = missions.get("ifac2022", {}).get("coverage")
        if (seen and seen["J_fraction"] < 1.0) or p.poll() is not None or time.monotonic() > end:
            break
    err = finish(p)
    assert p.returncode == 0, err
    m = missions["ifac2022"]
    assert set(m["vehicles"]) == {1, 2, 3} and m["coverage"]["J_fraction"] < 1.0
    assert m["status"] in ("online", "done")
    text = screen.getvalue()
    assert "mission ifac2022" in text and "J/J0" in text and "SIMULATED" in text


async def test_watch_web_serves_the_page_fed_from_mqtt(tmp_path, broker):
    import aiohttp

    from fleet_bridge.watch import watch

    port = free_tcp_port()
    p = simulate_live(tmp_path, broker.port)
    seen = {}

    async def poll():
        async with aiohttp.ClientSession() as s:
            for _ in range(int(COLD_START_S / 0.1)):        # however long the simulator's cold start takes
                await asyncio.sleep(0.1)
                try:
                    st = await (await s.get(f"http://127.0.0.1:{port}/api/state")).json()
                except aiohttp.ClientError:
                    continue
                # the first coverage message may be the start's, J = J0 exactly: wait until J has fallen
                if len(st["vehicles"]) == 3 and st["J_fraction"] is not None and st["J_fraction"] < 1.0 \
                        and st["psi_extent"]:
                    seen["state"] = st
                    seen["psi"] = (await s.get(f"http://127.0.0.1:{port}/api/psi.png")).status
                    r = await s.post(f"http://127.0.0.1:{port}/api/command", json={"action": "land"},
                                     headers={"Authorization": "Bearer whatever-token-0123456789"})
                    seen["command"] = r.status
                    return

    view = asyncio.create_task(watch(BrokerSettings("127.0.0.1", broker.port), "+", seconds=COLD_START_S,
                                     out=io.StringIO(), web=("127.0.0.1", port)))
    await poll()
    view.cancel()
    await asyncio.gather(view, return_exceptions=True)
    finish(p)
    st = seen["state"]
    assert st["mission"] == "ifac2022" and 0 < st["J_fraction"] < 1.0
    assert [v["id"] for v in st["vehicles"]] == [1, 2, 3] and all(v["mode"] == "SIMULATED" for v in st["vehicles"])
    assert seen["psi"] == 200
    assert seen["command"] == 501          # read-only: commands go through the flight's own view


async def test_watch_skips_what_the_schema_refuses_and_keeps_escapes_off_the_terminal(broker):
    import aiomqtt

    from fleet_bridge.watch import watch

    evil = "\x1b[2J\x1b]0;pwned\x07OFFBOARD"

    async def send():
        await asyncio.sleep(1.0)
        async with aiomqtt.Client("127.0.0.1", broker.port) as c:
            for _ in range(3):
                await c.publish("fleet-bridge/v1/m1/vehicles/1/state", b"{not json")
                await c.publish("fleet-bridge/v1/m1/coverage", json.dumps({"v": 1, "t": "soon"}))   # wrong type
                await c.publish("fleet-bridge/v1/m1/vehicles/1/state", json.dumps(
                    {"v": 1, "t": 1.0, "sysid": 1, "lat": 44.0, "lon": 7.0, "alt_rel": 10.0, "x": 1.0, "y": 2.0,
                     "vx": 0.0, "vy": 0.0, "mode": evil, "armed": True, "battery": 0.9, "active": True}))
                await asyncio.sleep(0.5)

    screen = io.StringIO()
    task = asyncio.create_task(send())
    missions = await watch(BrokerSettings("127.0.0.1", broker.port), "+", seconds=4.0, out=screen)
    await task
    text = screen.getvalue()
    assert missions["_invalid"] == 6 and "invalid message(s) skipped" in text
    assert "OFFBOARD" in text and "\x1b]0" not in text and "\x07" not in text
    assert text.count("\x1b[2J") == text.count("\x1b[2J\x1b[H")     # only watch's own screen clears


async def test_watch_shows_what_came_in_its_last_second(broker):
    """The screen is redrawn at most once a second; what arrives after the last frame, before --seconds runs out,
    is drawn once more at the end (a coverage report 0.3 s after the status was missing from the screen)."""
    import aiomqtt

    from fleet_bridge.watch import watch

    async def send():
        await asyncio.sleep(1.0)
        async with aiomqtt.Client("127.0.0.1", broker.port) as c:
            await c.publish("fleet-bridge/v1/m1/status", json.dumps({"v": 1, "state": "online"}))
            await asyncio.sleep(0.3)
            await c.publish("fleet-bridge/v1/m1/coverage", json.dumps(
                {"v": 1, "t": 12.5, "J": 40.0, "J_fraction": 0.4, "I": [0.0], "h": [0.0], "slack": [0.0], "speed": [1.0]}))

    screen = io.StringIO()
    task = asyncio.create_task(send())
    missions = await watch(BrokerSettings("127.0.0.1", broker.port), "m1", seconds=2.5, out=screen)
    await task
    assert missions["m1"]["coverage"]["J_fraction"] == 0.4
    frames = screen.getvalue().split("\x1b[2J\x1b[H")[1:]
    assert len(frames) == 2 and "J/J0" not in frames[0], frames
    assert "mission m1: online   t =    12.5 s   J/J0 = 0.400" in frames[-1], frames
