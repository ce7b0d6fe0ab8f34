"""An in-memory vehicle link: the bridge's VehicleLink driving sim.vehicle.Vehicle directly, no sockets.

It exists so the mission manager's logic (faults, timeouts, preflight,
take-over rules) can be tested deterministically in the event loop's own
time: the fleet steps its vehicles in loop time and hands each telemetry
message to the link's state exactly as a backend would after decoding it
(the same field dicts the UDP emulator packs, from sim.telemetry). Under a
virtual-time loop (looptime in the tests) a minute of flight takes well under
a second. The real backends over UDP stay covered by the end-to-end tests.
"""
from __future__ import annotations

import asyncio
import random
from collections.abc import Callable

from mission.vehicle.px4 import Mode
from sim.fence import FLOWN, local_polygon, mission_step
from sim.telemetry import Faults, Streams, message
from sim.vehicle import FRAME_LOCAL_NED, Refused, Vehicle

from .link import LinkError, MissionItem, Target, VehicleLink, clock
from .mavlink_link import POSITION_RATES, type_mask

PHYSICS_HZ = 50.0


class MemoryVehicle:
    """One simulated vehicle of the fleet with its stream rates and faults."""

    def __init__(self, sysid: int, home: tuple[float, float, float], faults: Faults, seed: int, index: int):
        """``seed``: the fleet's, as sim.emulator's: the draw of its link's losses and its estimator's errors."""
        self.sysid = sysid
        self.home = home
        self.model = Vehicle(sysid, seed=seed)
        self.faults = faults
        self.streams = Streams()
        self.link: MemoryLink | None = None
        self.rng = random.Random(seed * 1000 + index)
        self.dropped_in = 0
        self.fence: list[tuple[float, float]] = []     # as uploaded (lat, lon), for the download


class MemoryFleet:
    """N vehicles stepped at PHYSICS_HZ of loop time; ``async with MemoryFleet(homes)`` runs them."""

    def __init__(self, homes: list[tuple[float, float, float]], loss: float = 0.0, latency: float = 0.0,
                 sysids: list[int] | None = None, seed: int = 0):
        ids = sysids or list(range(1, len(homes) + 1))
        self.vehicles = [MemoryVehicle(s, h, Faults(loss_in=loss, loss_out=loss, latency=latency), seed, i)
                         for i, (s, h) in enumerate(zip(ids, homes))]
        self.n = len(self.vehicles)
        self.t = 0.0
        self._task: asyncio.Task | None = None

    async def __aenter__(self) -> MemoryFleet:
        self._task = asyncio.create_task(self._run())
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._task:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)

    def links(self) -> list[MemoryLink]:
        return [MemoryLink(self, i) for i in range(self.n)]

    async def _run(self) -> None:
        dt = 1.0 / PHYSICS_HZ
        loop = asyncio.get_running_loop()
        start = loop.time()
        k = 0
        while True:
            k += 1
            self.t = k * dt
            for mv in self.vehicles:
                v = mv.model
                v.step(dt)
                for severity, text in v.said():
                    self._say(mv, severity, text)
                while v.mission.reached:
                    seq = v.mission.reached.popleft()
                    if mv.link is not None and not mv.faults.silent(v.t):
                        mv.link.receive("MISSION_ITEM_REACHED", {"seq": seq})
                mv.faults.apply(v)
                for msg_id in mv.streams.due(v.t):
                    self._deliver(mv, msg_id)
            await asyncio.sleep(max(0.0, start + self.t - loop.time()))

    def _say(self, mv: MemoryVehicle, severity: int, text: str) -> None:
        """The vehicle's STATUSTEXT, as the UDP emulator sends it."""
        if mv.link is not None and not mv.faults.silent(mv.model.t):
            mv.link.receive("STATUSTEXT", {"severity": severity, "text": text[:50]})

    def _deliver(self, mv: MemoryVehicle, msg_id: int) -> None:
        link = mv.link
        if link is None or mv.faults.silent(mv.model.t):
            return
        msg = message(mv.model, mv.home, msg_id)
        if msg is None:
            return
        if mv.faults.loss_out and mv.rng.random() < mv.faults.loss_out:
            return
        name, fields = msg
        if mv.faults.latency > 0:
            asyncio.get_running_loop().call_later(mv.faults.latency, link.receive, name, fields)
        else:
            link.receive(name, fields)


class MemoryLink(VehicleLink):
    backend = "memory"
    in_loop_time = True

    def __init__(self, fleet: MemoryFleet, index: int):
        super().__init__(f"memory://{index}", fleet.vehicles[index].sysid)
        self.mv = fleet.vehicles[index]
        self.streaming = False
        self._task: asyncio.Task | None = None

    def receive(self, name: str, fields: dict) -> None:
        self.state.apply(name, fields, clock())

    async def connect(self, timeout: float = 15.0) -> None:
        self.mv.link = self
        self.state.sysid = self.mv.sysid
        # the stream rates the real links ask for (mavlink_link.connect): positions at 20 Hz
        for msg_id, interval_us in POSITION_RATES:
            self.mv.streams.set_interval(msg_id, interval_us, self.mv.model.t)
        self._task = asyncio.create_task(self._stream())
        await self.wait_for(lambda: self.state.heartbeat_wall > 0, timeout, "a heartbeat")
        try:    # a vehicle without GPS has no position: the preflight gate reports it
            await self.wait_for(lambda: self.state.t is not None and self.state.home is not None, 3.0, "position")
        except LinkError:
            pass

    async def close(self) -> None:
        self.mv.link = None
        if self._task:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)

    def _reachable(self) -> None:
        if self.mv.faults.silent(self.mv.model.t):
            raise LinkError(f"{self}: command not acknowledged")

    def _do(self, what: str, fn: Callable[..., object], *args: object) -> None:
        self._reachable()
        try:
            fn(*args)
        except Refused as r:
            raise LinkError(f"{self}: {what} refused: {r}") from None

    def _send(self, target: Target) -> None:
        f = self.mv.faults
        if f.silent(self.mv.model.t) or (f.loss_in and self.mv.rng.random() < f.loss_in):
            self.mv.dropped_in += 1
            return
        mask, pos = type_mask(target)
        self.mv.model.offboard_setpoint(FRAME_LOCAL_NED, mask, pos, target.vel)

    async def arm(self) -> None:
        self._do("arming", self.mv.model.arm)

    async def disarm(self) -> None:
        self._do("disarming", self.mv.model.disarm)

    async def takeoff(self, alt_rel: float) -> None:
        self._do("takeoff", self.mv.model.takeoff, alt_rel)

    async def land(self) -> None:
        self.streaming = False
        self._do("land", self.mv.model.land)

    async def return_home(self) -> None:
        self.streaming = False
        self._do("return", self.mv.model.return_home)

    async def hold(self) -> None:
        self._do("hold", self.mv.model.request_mode, Mode.HOLD)
        self.streaming = False

    async def start_offboard(self) -> None:
        self.streaming = True
        self._send(self.current_setpoint())
        await asyncio.sleep(0.1)
        self._do("offboard", self.mv.model.request_mode, Mode.OFFBOARD)

    async def upload_fence(self, polygon: list[tuple[float, float]]) -> None:
        self._reachable()
        mv = self.mv
        mv.fence = [(round(lat, 7), round(lon, 7)) for lat, lon in polygon]    # MISSION_ITEM_INT's 1e-7 degrees
        mv.model.fence = local_polygon(mv.fence, mv.home)

    async def download_fence(self) -> list[tuple[float, float]]:
        self._reachable()
        return list(self.mv.fence)

    async def upload_mission(self, items: list[MissionItem]) -> None:
        self._reachable()
        bad = [it.command for it in items if it.command not in FLOWN]
        if bad:
            raise LinkError(f"{self}: mission refused: MAV_MISSION_UNSUPPORTED (item {bad[0]})")
        mv = self.mv
        mv.model.mission.load([mission_step(it.command, it.frame, it.params, round(it.lat, 7), round(it.lon, 7),
                                            it.alt, mv.home) for it in items])

    async def start_mission(self) -> None:
        self.streaming = False
        self._do("mission", self.mv.model.request_mode, Mode.MISSION)

    async def get_param(self, name: str, integer: bool) -> float:
        self._reachable()
        if name not in self.mv.model.params:
            raise LinkError(f"{self}: parameter {name} not answered")
        value = self.mv.model.params[name]
        return int(value) if integer else float(value)

    async def set_param(self, name: str, value: float, integer: bool) -> None:
        self._reachable()
        self.mv.model.params[name] = int(value) if integer else float(value)
