"""Live telemetry over MQTT (aiomqtt): a publisher that never stops or slows the mission.

Topic tree (payloads in fleet_bridge/schema/mqtt-v1.json):

    fleet-bridge/v1/<mission>/status                 retained, QoS 1; Last Will: offline
    fleet-bridge/v1/<mission>/vehicles/<id>/state    QoS 0
    fleet-bridge/v1/<mission>/coverage               QoS 0
    fleet-bridge/v1/<mission>/events                 QoS 1
    fleet-bridge/v1/<mission>/psi                    QoS 0, 1 Hz

publish() only puts a message on a bounded queue; a background task sends it.
While the broker is down the task reconnects with exponential backoff and
what cannot be sent is dropped and counted.
"""
from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import re
import ssl
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mission.coverage.step import TickRecord
from mission.errors import InputError

if TYPE_CHECKING:
    from mission.config import MqttConfig, ShareConfig
    from mission.coverage.grid import Grid
    from mission.scenario import Scenario

    from .rundir import RunRecorder

SCHEMA = Path(__file__).parent / "schema" / "mqtt-v1.json"
PREFIX = "fleet-bridge/v1"


PASSWORD_ENV = "FLEET_BRIDGE_MQTT_PASSWORD"
CLOSE_WAIT_S = 3.0     # s the publisher waits for its client to close, twice at most

log = logging.getLogger(__name__)
TOPIC_BAD = re.compile(r"[+#/\x00-\x1f\x7f]")


def check_mission_name(name: str, wildcard: bool = False) -> str:
    """A topic level: no MQTT wildcards, separators or control characters (``+`` alone when watching)."""
    if wildcard and name == "+":
        return name
    if name == "share":
        raise InputError("mission name 'share': reserved for bridges sharing a field (fleet-bridge/v1/share/...)")
    if not name or TOPIC_BAD.search(name) or len(name.encode()) > 200:
        raise InputError(f"mission name {name!r}: a topic level needs 1..200 bytes without + # / or control "
                         "characters")
    return name


def read_password(path: str | None) -> str | None:
    """The broker password: from --mqtt-password-file (first line), else $FLEET_BRIDGE_MQTT_PASSWORD; never argv."""
    if path:
        try:
            return Path(path).read_text().splitlines()[0]
        except (OSError, IndexError):
            raise InputError(f"--mqtt-password-file {path}: cannot read a password from it") from None
    return os.environ.get(PASSWORD_ENV) or None


@dataclass
class BrokerSettings:
    host: str
    port: int = 1883
    username: str | None = None
    password: str | None = field(default=None, repr=False)
    tls: bool = False
    ca_file: str | None = None

    def client_args(self) -> dict:
        """What aiomqtt.Client takes for this broker, TLS included (the publisher and watch alike)."""
        tls = ssl.create_default_context(cafile=self.ca_file) if self.tls else None
        return {"hostname": self.host, "port": self.port, "username": self.username, "password": self.password,
                "tls_context": tls}

    @classmethod
    def configured(cls, cfg: MqttConfig | ShareConfig) -> BrokerSettings:
        """A mission file's broker ([mqtt] or [share]) with its credentials: the password from its file, else
        the environment."""
        return cls.parse(cfg.broker, username=cfg.username, password=read_password(cfg.password_file), tls=cfg.tls,
                         ca_file=cfg.ca_file)

    @classmethod
    def parse(cls, spec: str, **kw: Any) -> BrokerSettings:
        host, _, port = spec.rpartition(":") if ":" in spec else (spec, "", "")
        if not host:
            raise InputError(f"--broker {spec!r}: expected HOST[:PORT]")
        try:
            return cls(host, int(port) if port else (8883 if kw.get("tls") else 1883), **kw)
        except ValueError:
            raise InputError(f"--broker {spec!r}: port must be a number") from None


_KINDS = {"status": "status", "coverage": "coverage", "events": "event", "psi": "psi", "vehicles": "state"}
_VALIDATORS: dict = {}


def valid_payload(topic: str, payload: object) -> bool:
    """A received message against fleet_bridge/schema/mqtt-v1.json (for its topic kind)."""
    import jsonschema

    parts = topic.split("/")
    kind = _KINDS.get(parts[3]) if len(parts) > 3 else None
    if kind is None or (kind == "state" and (len(parts) != 6 or parts[5] != "state")):
        return False
    if not _VALIDATORS:
        schema = json.loads(SCHEMA.read_text())
        for k in set(_KINDS.values()):
            _VALIDATORS[k] = jsonschema.Draft202012Validator({**schema["$defs"][k], "$defs": schema["$defs"]})
    return _VALIDATORS[kind].is_valid(payload)


def _clean(x: Any) -> Any:
    """JSON-safe: NaN/inf become null, numpy scalars become numbers."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


@dataclass
class PublisherStats:
    """What the publisher did, for the run's summary: a broker that is down costs messages, never the flight."""

    sent: int = 0                 # messages handed to the broker
    dropped: int = 0              # ... and dropped (the queue full while the broker was away)
    connects: int = 0
    failures: int = 0             # connection attempts that failed
    last_error: str = ""
    by_topic: dict = field(default_factory=dict)


class Publisher:
    def __init__(self, broker: BrokerSettings, mission: str, queue_size: int = 2000):
        check_mission_name(mission)
        self.b = broker
        self.base = f"{PREFIX}/{mission}"
        self.q: asyncio.Queue = asyncio.Queue(maxsize=queue_size)
        self.stats = PublisherStats()
        self.connected = False
        self._task: asyncio.Task | None = None
        self._stop = asyncio.Event()

    def topic(self, *parts: object) -> str:
        return "/".join([self.base, *map(str, parts)])

    def publish(self, topic: str, payload: dict, qos: int = 0, retain: bool = False) -> None:
        """Queue a message; never blocks. Dropped (and counted) when the queue is full or we are offline."""
        if not self.connected and qos == 0:
            self.stats.dropped += 1
            return
        try:
            self.q.put_nowait((topic, json.dumps(_clean({"v": 1, **payload})), qos, retain))
        except asyncio.QueueFull:
            self.stats.dropped += 1

    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def close(self, final_state: str = "done", timeout: float = 2.0) -> None:
        """Publish the final status, flush what is queued (briefly), stop."""
        self.publish(self.topic("status"), {"state": final_state, "wall": time.time()}, qos=1, retain=True)
        end = time.monotonic() + timeout
        while not self.q.empty() and self.connected and time.monotonic() < end:  # noqa: ASYNC110 - a bounded drain
            await asyncio.sleep(0.02)
        self._stop.set()
        if self._task:
            self._task.cancel()
            # aiomqtt (2.5) waits for the broker's end of the disconnect without a timeout: bounded here, and
            # cancelled once more if it is still waiting (a CI run's `simulate --broker` never exited)
            for _ in range(2):
                done, _pending = await asyncio.wait({self._task}, timeout=CLOSE_WAIT_S)
                if done:
                    break
                self._task.cancel()
            else:
                log.warning("MQTT: the broker did not confirm the disconnect within %.0f s", 2 * CLOSE_WAIT_S)

    def _client(self) -> Any:
        import aiomqtt

        will = aiomqtt.Will(self.topic("status"), json.dumps({"v": 1, "state": "offline"}), qos=1, retain=True)
        return aiomqtt.Client(**self.b.client_args(), will=will, keepalive=5, timeout=3)

    async def _run(self) -> None:
        import aiomqtt

        backoff = 0.2
        while not self._stop.is_set():
            try:
                async with self._client() as client:
                    self.connected = True
                    self.stats.connects += 1
                    backoff = 0.2
                    await client.publish(self.topic("status"), json.dumps({"v": 1, "state": "online",
                                                                           "wall": time.time()}),
                                         qos=1, retain=True)
                    while True:
                        topic, payload, qos, retain = await self.q.get()
                        await client.publish(topic, payload, qos=qos, retain=retain)
                        self.stats.sent += 1
                        self.stats.by_topic[topic] = self.stats.by_topic.get(topic, 0) + 1
            except (aiomqtt.MqttError, OSError) as e:
                self.stats.failures += 1
                self.stats.last_error = str(e)
            finally:
                self.connected = False
            # offline: what waits in the queue is stale; drop it (QoS 1 events are kept)
            kept = []
            while not self.q.empty():
                item = self.q.get_nowait()
                if item[2] >= 1:
                    kept.append(item)
                else:
                    self.stats.dropped += 1
            for item in kept[-200:]:
                self.q.put_nowait(item)
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, 5.0)


class Telemetry:
    """What the mission manager and the simulator publish, at the rates the topic tree promises."""

    def __init__(self, pub: Publisher, rate_hz: float = 5.0, psi_hz: float = 1.0, psi_side: int = 64):
        self.pub = pub
        self.period = 1.0 / rate_hz
        self.psi_period = 1.0 / psi_hz
        self.psi_side = psi_side
        self._last = -math.inf
        self._last_psi = -math.inf

    def event(self, rec: dict) -> None:
        self.pub.publish(self.pub.topic("events"), rec, qos=1)

    def tick(self, t: float, J: float, J0: float, vehicles: list[dict], I: np.ndarray, h: np.ndarray,
             slack: np.ndarray, speed: np.ndarray) -> None:
        if t - self._last < self.period:
            return
        self._last = t
        for v in vehicles:
            self.pub.publish(self.pub.topic("vehicles", v["sysid"], "state"), {"t": t, **v})
        self.pub.publish(self.pub.topic("coverage"), {"t": t, "J": J, "J_fraction": J / J0 if J0 else 0.0,
                                                      "I": list(I), "h": list(h), "slack": list(slack),
                                                      "speed": list(speed)})

    def psi(self, t: float, grid: Grid, psi: np.ndarray, psi0_max: float) -> None:
        if t - self._last_psi < self.psi_period:
            return
        self._last_psi = t
        a = psi.reshape(grid.shape)
        step = max(1, int(math.ceil(max(grid.shape) / self.psi_side)))
        nx, ny = -(-grid.nx // step), -(-grid.ny // step)
        pad = np.zeros((nx * step, ny * step))
        pad[:grid.nx, :grid.ny] = a
        small = pad.reshape(nx, step, ny, step).max(axis=(1, 3))
        data = np.clip(np.round(255 * small / max(psi0_max, 1e-12)), 0, 255).astype(int).ravel().tolist()
        self.pub.publish(self.pub.topic("psi"), {"t": t, "nx": nx, "ny": ny, "x0": grid.x0, "y0": grid.y0,
                                                 "cx": grid.cx * step, "cy": grid.cy * step, "data": data})


class _SimTelemetry:
    """Simulator observer that publishes like a flight (simulated time stamps)."""

    def __init__(self, tel: Telemetry, sc: Scenario, J0: float) -> None:
        self.tel, self.sc, self.J0 = tel, sc, J0

    def record(self, rec: TickRecord, psi: np.ndarray | None) -> None:
        p, v, cmd = rec.p, rec.v, rec.cmd
        vehicles = [{"sysid": i + 1, "lat": None, "lon": None, "alt_rel": self.sc.mission.fleet.z_c,
                     "x": p[i, 0], "y": p[i, 1], "vx": v[i, 0], "vy": v[i, 1], "mode": "SIMULATED", "armed": True,
                     "battery": None, "active": True, "phase": "in_coverage"} for i in range(len(p))]
        self.tel.tick(rec.t, rec.J, self.J0, vehicles, cmd.I, cmd.h, cmd.slack, np.hypot(v[:, 0], v[:, 1]))
        if psi is not None:
            self.tel.psi(rec.t, self.sc.grid, psi, float(self.sc.state.psi0.max()))


def live_simulation(sc: Scenario, rec: RunRecorder, broker: BrokerSettings, progress: bool = False) -> dict:
    """`simulate --broker`: the simulator in a worker thread, its telemetry published from the loop."""
    from sim.simulator import simulate

    async def run() -> dict:
        pub = Publisher(broker, sc.mission.name)
        pub.start()
        tel = Telemetry(pub)
        loop = asyncio.get_running_loop()
        def on_event(r: dict) -> None:
            loop.call_soon_threadsafe(tel.event, r)
        rec.on_event = on_event
        obs = _SimTelemetry(tel, sc, sc.state.J0)

        class Bridge:      # hands every record (and psi when a snapshot is due) over to the event loop
            def record(self, rec: TickRecord) -> None:
                loop.call_soon_threadsafe(obs.record, rec, sc.state.psi.copy() if rec.snapshot else None)

        for _ in range(20):                 # give the publisher a moment to connect
            if pub.connected:
                break
            await asyncio.sleep(0.05)
        await loop.run_in_executor(None, lambda: simulate(sc, [rec, Bridge()], progress=progress))
        s = rec.close(completed=True)
        await pub.close()
        return s

    return asyncio.run(run())
