"""One field, several bridges (fly --share): positions and coverage exchanged over MQTT.

Topic tree, per mission id and bridge (payloads in fleet_bridge/schema/share-v1.json):

    fleet-bridge/v1/share/<id>/<bridge>/status     retained, QoS 1; Last Will: offline
    fleet-bridge/v1/share/<id>/<bridge>/tick       QoS 0, every tick: the bridge's vehicles, and at
                                                   share.exposure_hz the exposure its drones added since
                                                   its last delta (numbered)
    fleet-bridge/v1/share/<id>/<bridge>/snapshot   retained, QoS 1, every share.snapshot_s: its whole exposure

Exposure merges multiplicatively (mission.coverage.shared), so lost, duplicated or reordered messages, a
broker restart (the snapshots are sent again on every connection), a late joiner (it reads the retained
snapshots) and a bridge that resumes from its run directory (a new epoch) neither lose nor double-count
coverage. Every message is checked against the schema, its bridge against its topic, its cells against the
grid; what fails is dropped and counted.
"""
from __future__ import annotations

import asyncio
import base64
import dataclasses
import hashlib
import json
import math
import os
import socket
import time
import zlib
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission.config import ShareConfig
from mission.coverage.grid import Grid
from mission.coverage.importance import ImportanceState
from mission.coverage.shared import OwnExposure, PeerLedger
from mission.errors import InputError

from .mqtt import PREFIX, BrokerSettings, check_mission_name

SCHEMA = Path(__file__).parent / "schema" / "share-v1.json"
MAX_PAYLOAD = 4 << 20          # bytes: a snapshot of a large field compresses far below this
MAX_EXPOSURE = 1e4             # per cell and message: far beyond what a drone adds in seconds
INBOX = 5000                   # received messages waiting for the next tick
KINDS = ("tick", "snapshot", "status")


def default_bridge() -> str:
    return check_mission_name(f"{socket.gethostname()}-{os.getpid()}".replace(".", "-"))


def grid_key(grid: Grid) -> str:
    """Bridges share a field only on the same drone grid."""
    return hashlib.sha256(json.dumps([round(float(v), 6) for v in grid]).encode()).hexdigest()[:16]


def pack(cells: np.ndarray, values: np.ndarray, dtype: type = np.float32) -> dict:
    """Sparse cells on the wire: sorted flat indices as increments, then the values, zlib and base64."""
    order = np.argsort(cells, kind="stable")
    cells, values = np.asarray(cells, np.int64)[order], np.asarray(values)[order]
    steps = np.diff(cells, prepend=0).astype("<u4")
    raw = steps.tobytes() + values.astype(np.dtype(dtype).newbyteorder("<")).tobytes()
    return {"n": int(len(cells)), "dtype": np.dtype(dtype).name, "data": base64.b64encode(zlib.compress(raw)).decode()}


def unpack(d: dict, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of pack, refusing what does not fit the grid (ValueError)."""
    n = int(d["n"])
    width = {"float32": 4, "float64": 8}[d["dtype"]]
    raw = zlib.decompressobj().decompress(base64.b64decode(d["data"], validate=True), n * (4 + width) + 1)
    if len(raw) != n * (4 + width):
        raise ValueError(f"cells: {len(raw)} bytes for {n} cells")
    cells = np.cumsum(np.frombuffer(raw[:4 * n], "<u4").astype(np.int64))
    values = np.frombuffer(raw[4 * n:], "<f4" if width == 4 else "<f8").astype(float)
    if n and (cells[-1] >= size or (n > 1 and np.any(np.diff(cells) <= 0))):
        raise ValueError("cells outside the grid or repeated")
    if not np.all(np.isfinite(values)) or np.any(values < 0) or np.any(values > MAX_EXPOSURE):
        raise ValueError("exposure not finite, negative or too large")
    return cells, values


@dataclass
class PeerVehicle:
    """Another bridge's vehicle as last reported."""

    name: str                           # "<bridge>:<sysid>": two crews may both use system ids 1-3
    p: np.ndarray
    v: np.ndarray
    z: float
    observing: bool
    airborne: bool
    silent_s: float = 0.0               # its own bridge has not heard it this long (lost there)


@dataclass
class Peer:
    bridge: str
    ledger: PeerLedger
    vehicles: list[PeerVehicle] = field(default_factory=list)
    heard_wall: float = -math.inf       # time.monotonic() of its last tick
    tick: int = -1                      # its last tick number (older positions are dropped) ...
    tick_epoch: int = -1                # ... in this epoch of it (a resumed bridge counts its ticks afresh)
    state: str = "online"              # online, ending (its coverage is over, its vehicles land), done, offline
    lost: bool = False                  # reported lost (silent, or its last will)


@dataclass
class ShareStats:
    sent: int = 0
    sent_bytes: int = 0
    received: int = 0
    received_bytes: int = 0
    invalid: int = 0
    dropped: int = 0                    # to send while the broker was away, or the inbox full
    connects: int = 0
    last_error: str = ""
    merged_cells: int = 0
    merge_s: float = 0.0                # time spent merging, s
    by_kind: dict = field(default_factory=dict)


class FieldShare:
    """This bridge's side of a shared field: the ledgers of its peers, its own exposure, the MQTT client."""

    def __init__(self, cfg: ShareConfig, broker: BrokerSettings, state: ImportanceState, grid: Grid,
                 bridge: str | None = None, epoch: int | None = None, base: np.ndarray | None = None):
        self.cfg = cfg
        self.id = check_mission_name(cfg.mission_id)
        self.bridge = check_mission_name(bridge or cfg.bridge or default_bridge())
        self.broker = broker
        self.state = state
        self.size = grid.size
        self.key = grid_key(grid)
        self.epoch = epoch if epoch is not None else time.time_ns()
        self.own = OwnExposure(state.track_exposure(base), np.zeros(grid.size) if base is None else
                               np.asarray(base, float).ravel().copy())
        self.peers: dict[str, Peer] = {}
        self.stats = ShareStats()
        self.inbox: deque = deque()
        self.outbox: asyncio.Queue = asyncio.Queue(maxsize=2000)
        self.connected = False
        self._tick = 0
        self._last_delta = -math.inf
        self._last_snapshot = -math.inf
        self._task: asyncio.Task | None = None
        self._stop = asyncio.Event()
        self._validator: Any = None

    # -- topics ----------------------------------------------------------------------
    def topic(self, bridge: str, kind: str) -> str:
        return f"{PREFIX}/share/{self.id}/{bridge}/{kind}"

    # -- what this bridge sends ----------------------------------------------------------
    def _send(self, kind: str, payload: dict, qos: int = 0, retain: bool = False) -> None:
        if not self.connected and qos == 0:
            self.stats.dropped += 1
            return
        body = json.dumps({"v": 1, "bridge": self.bridge, "epoch": self.epoch, "grid": self.key, **payload})
        try:
            self.outbox.put_nowait((self.topic(self.bridge, kind), body, qos, retain))
        except asyncio.QueueFull:
            self.stats.dropped += 1

    def tick(self, vehicles: list[dict], t: float, now: float | None = None) -> None:
        """Our vehicles (sysid, x, y, vx, vy, z, observing, airborne) at every tick; our exposure deltas at
        exposure_hz; the snapshot every snapshot_s (of ``now``: the wall clock, or a simulation's time)."""
        now = time.monotonic() if now is None else now
        payload: dict = {"tick": self._tick, "t": t, "vehicles": vehicles}
        self._tick += 1
        if now - self._last_delta >= 1.0 / self.cfg.exposure_hz:
            self._last_delta = now
            seq, cells, values = self.own.delta()
            payload["exposure"] = {"seq": seq, **pack(cells, values)}
        self._send("tick", payload)
        if now - self._last_snapshot >= self.cfg.snapshot_s:
            self._last_snapshot = now
            self.snapshot()

    def snapshot(self) -> None:
        seq, base, cum = self.own.snapshot()
        nb, nc = np.flatnonzero(base), np.flatnonzero(cum)
        self._send("snapshot", {"seq": seq, "base": pack(nb, base[nb], np.float64),
                                "cumulative": pack(nc, cum[nc], np.float64)}, qos=1, retain=True)

    # -- what the others send --------------------------------------------------------------
    def _valid(self, payload: object) -> bool:
        if self._validator is None:
            import jsonschema
            self._validator = jsonschema.Draft202012Validator(json.loads(SCHEMA.read_text()))
        return bool(self._validator.is_valid(payload))

    def receive(self, topic: str, raw: bytes) -> None:
        """One message from the broker, checked, onto the inbox (merged at the next tick)."""
        self.stats.received += 1
        self.stats.received_bytes += len(raw)
        parts = topic.split("/")
        if len(parts) != 6 or parts[5] not in KINDS:
            self.stats.invalid += 1
            return
        if parts[4] == self.bridge:
            return                      # our own, echoed
        try:
            payload = json.loads(raw) if len(raw) <= MAX_PAYLOAD else None
        except ValueError:
            payload = None
        if not isinstance(payload, dict) or payload.get("bridge") != parts[4] or \
                payload.get("kind", parts[5]) != parts[5] or not self._valid({"kind": parts[5], **payload}):
            self.stats.invalid += 1
            return
        if payload["grid"] != self.key:
            self.stats.invalid += 1
            return
        if len(self.inbox) >= INBOX:
            self.stats.dropped += 1
            return
        self.inbox.append((parts[5], payload))

    def _peer(self, bridge: str) -> Peer:
        if bridge not in self.peers:
            self.peers[bridge] = Peer(bridge, PeerLedger(self.size))
        return self.peers[bridge]

    def merge(self) -> list[tuple[str, dict]]:
        """The inbox into psi and the peers' vehicles; the events it gives (a peer joined, lost, back, done)."""
        c0 = time.perf_counter()
        events: list[tuple[str, dict]] = []
        while self.inbox:
            kind, m = self.inbox.popleft()
            fresh = m["bridge"] not in self.peers
            peer = self._peer(m["bridge"])
            if fresh:
                events.append(("share_peer_joined", {"bridge": peer.bridge, "epoch": m["epoch"]}))
            try:
                if kind == "tick":
                    self._tick_from(peer, m)
                elif kind == "snapshot":
                    base, cum = unpack(m["base"], self.size), unpack(m["cumulative"], self.size)
                    b, c = np.zeros(self.size), np.zeros(self.size)
                    b[base[0]], c[cum[0]] = base[1], cum[1]
                    self._apply(peer.ledger.snapshot(m["epoch"], m["seq"], b, c))
                elif m["epoch"] >= peer.ledger.epoch:       # status
                    peer.state = m["state"]
                    if m["state"] != "online":
                        peer.heard_wall = -math.inf     # its last will, or its end: not waited for
            except (ValueError, KeyError) as e:
                self.stats.invalid += 1
                events.append(("share_invalid", {"bridge": peer.bridge, "error": str(e)}))
        events += self._watch_peers()
        self.stats.merge_s += time.perf_counter() - c0
        return events

    def _tick_from(self, peer: Peer, m: dict) -> None:
        if "exposure" in m:
            e = m["exposure"]
            cells, values = unpack(e, self.size)
            self._apply(peer.ledger.delta(m["epoch"], e["seq"], cells, values))
        if (m["epoch"], m["tick"]) <= (peer.tick_epoch, peer.tick):
            return                      # older positions than what we have
        peer.tick_epoch, peer.tick = m["epoch"], m["tick"]
        peer.heard_wall = time.monotonic()
        peer.state = "online"
        peer.vehicles = [PeerVehicle(f"{peer.bridge}:{v['sysid']}", np.array([v["x"], v["y"]], float),
                                     np.array([v["vx"], v["vy"]], float), float(v["z"]), bool(v["observing"]),
                                     bool(v["airborne"]), float(v.get("silent_s", 0.0))) for v in m["vehicles"]]

    def _apply(self, merge: Any) -> None:
        if not merge.empty:
            self.state.expose(merge.cells, merge.exposure)
            self.stats.merged_cells += int(merge.cells.size)

    def _watch_peers(self) -> list[tuple[str, dict]]:
        out: list[tuple[str, dict]] = []
        now = time.monotonic()
        for peer in self.peers.values():
            if peer.tick < 0:
                continue                # not flying yet (or only its retained messages, from an earlier run)
            silent = now - peer.heard_wall > self.cfg.peer_silent_s and peer.state not in ("ending", "done")
            if silent and not peer.lost:
                peer.lost = True
                out.append(("share_peer_lost", {"bridge": peer.bridge, "state": peer.state,
                                                "vehicles": [v.name for v in peer.vehicles if v.airborne],
                                                "detail": "its vehicles are kept clear of as lost vehicles"}))
            elif not silent and peer.lost:
                peer.lost = False
                out.append(("share_peer_back", {"bridge": peer.bridge, "epoch": peer.ledger.epoch}))
        return out

    def neighbours(self) -> tuple[list[PeerVehicle], list[tuple[PeerVehicle, float]]]:
        """The other bridges' airborne vehicles: those heard now, and the silent ones with how long (s): a lost
        bridge's, and those of a bridge whose coverage is over (they land or return unreported)."""
        now = time.monotonic()
        live, silent = [], []
        for peer in self.peers.values():
            if peer.state == "done":
                continue
            age = now - peer.heard_wall
            for v in peer.vehicles:
                if not v.airborne:
                    continue
                if peer.lost or peer.state == "ending":
                    silent.append((v, age))
                else:       # carried on over the message's age, as a vehicle's own late report would be
                    live.append(dataclasses.replace(v, p=v.p + v.v * min(age, self.cfg.peer_silent_s)))
        return live, silent

    def summary(self) -> dict:
        """For summary.json: this bridge, its peers and what the exchange cost."""
        return {"mission_id": self.id, "bridge": self.bridge, "epoch": self.epoch,
                "peers": {b: {"epoch": p.ledger.epoch, "state": p.state, "lost": p.lost,
                              "duplicates": p.ledger.duplicates, "stale": p.ledger.stale,
                              "exposure_merged": float(p.ledger.applied.sum())} for b, p in self.peers.items()},
                "exposure_own": float(self.own.exposed.sum()), **dataclasses.asdict(self.stats)}

    def ending(self) -> None:
        """Our coverage is over: the others keep clear of our vehicles as unreported while they come home."""
        self.snapshot()
        self._send("status", {"state": "ending"}, qos=1, retain=True)

    # -- resume ----------------------------------------------------------------------
    def save(self, path: Path) -> None:
        """What a resumed bridge needs to go on without counting twice (written before psi/latest.npy): its
        own exposure, and each peer's ledger whole (its epoch's snapshot and the deltas since)."""
        tmp = path.with_suffix(".tmp.npz")
        arrays: dict[str, Any] = {"bridge": np.array(self.bridge), "exposed": self.own.exposed,
                                         "peers": np.array(sorted(self.peers), dtype=str)}
        for i, b in enumerate(sorted(self.peers)):
            led = self.peers[b].ledger
            seqs = sorted(led.pending)
            arrays |= {f"p{i}_{k}": v for k, v in {
                "applied": led.applied, "floor": led.floor, "snap": led.snap,
                "head": np.array([led.epoch, led.snap_seq], np.int64), "pending_seq": np.array(seqs, np.int64),
                "pending_len": np.array([len(led.pending[q][0]) for q in seqs], np.int64),
                "pending_cells": np.concatenate([led.pending[q][0] for q in seqs] or [np.zeros(0, np.int64)]),
                "pending_exposure": np.concatenate([led.pending[q][1] for q in seqs] or [np.zeros(0)])}.items()}
        np.savez(tmp, **arrays)
        tmp.replace(path)

    def restore(self, path: Path) -> None:
        """A resumed run: each peer's ledger as it was when psi was saved, so that the peer's next snapshot
        brings only what came after."""
        with np.load(path) as d:
            for i, b in enumerate(d["peers"]):
                led = self._peer(str(b)).ledger
                led.applied, led.floor, led.snap = (d[f"p{i}_{k}"].copy() for k in ("applied", "floor", "snap"))
                led.epoch, led.snap_seq = (int(v) for v in d[f"p{i}_head"])
                ends = np.cumsum(d[f"p{i}_pending_len"])
                cells = np.split(d[f"p{i}_pending_cells"], ends[:-1]) if len(ends) else []
                values = np.split(d[f"p{i}_pending_exposure"], ends[:-1]) if len(ends) else []
                led.pending = {int(q): (c, v) for q, c, v in zip(d[f"p{i}_pending_seq"], cells, values)}

    # -- the connection ----------------------------------------------------------------
    def start(self) -> None:
        self._task = asyncio.create_task(self._run())

    async def close(self, state: str = "done", timeout: float = 2.0) -> None:
        """The last snapshot and status, sent, then a clean disconnect (the last will is for a crash)."""
        self.snapshot()
        self._send("status", {"state": state}, qos=1, retain=True)
        self._stop.set()
        try:
            self.outbox.put_nowait(None)        # the writer sends what is queued, then ends the connection
        except asyncio.QueueFull:
            pass
        if self._task:
            if not self.connected or not (await asyncio.wait({self._task}, timeout=timeout))[0]:
                self._task.cancel()     # offline (nothing to flush), or the broker too slow
            await asyncio.gather(self._task, return_exceptions=True)

    def _client(self) -> Any:
        import aiomqtt

        will = aiomqtt.Will(self.topic(self.bridge, "status"),
                            json.dumps({"v": 1, "bridge": self.bridge, "epoch": self.epoch, "grid": self.key,
                                        "state": "offline"}), qos=1, retain=True)
        # MQTT 5, so that the broker does not echo our own messages back (no local)
        return aiomqtt.Client(**self.broker.client_args(), will=will, keepalive=5, timeout=3,
                              protocol=aiomqtt.ProtocolVersion.V5,
                              identifier=f"fleet-bridge-{self.id}-{self.bridge}"[:200])

    async def _run(self) -> None:
        import aiomqtt

        backoff = 0.2
        while not self._stop.is_set():
            try:
                async with self._client() as client:
                    from paho.mqtt.subscribeoptions import SubscribeOptions
                    await client.subscribe(f"{PREFIX}/share/{self.id}/+/+",
                                           options=SubscribeOptions(qos=1, noLocal=True))
                    self.connected = True
                    self.stats.connects += 1
                    backoff = 0.2
                    self._send("status", {"state": "online"}, qos=1, retain=True)
                    self.snapshot()         # a restarted broker has lost the retained one
                    reader = asyncio.create_task(self._read(client))
                    writer = asyncio.create_task(self._write(client))
                    done, _ = await asyncio.wait((reader, writer), return_when=asyncio.FIRST_COMPLETED)
                    for t in (reader, writer):
                        t.cancel()
                    await asyncio.gather(reader, writer, return_exceptions=True)
                    for t in done:
                        t.result()          # the connection's error, if any
                if self._stop.is_set():
                    return                  # closed: the client has disconnected cleanly
            except (aiomqtt.MqttError, OSError) as e:
                self.stats.last_error = str(e)
            finally:
                self.connected = False
            while not self.outbox.empty():      # stale while offline; the next snapshot carries the exposure
                item = self.outbox.get_nowait()
                if item is not None and item[2] == 0:
                    self.stats.dropped += 1
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, 5.0)

    async def _read(self, client: Any) -> None:
        async for msg in client.messages:
            self.receive(str(msg.topic), bytes(msg.payload))

    async def _write(self, client: Any) -> None:
        while True:
            item = await self.outbox.get()
            if item is None:
                return
            topic, body, qos, retain = item
            await client.publish(topic, body, qos=qos, retain=retain)
            self.stats.sent += 1
            self.stats.sent_bytes += len(body)
            kind = topic.rsplit("/", 1)[1]
            self.stats.by_kind[kind] = self.stats.by_kind.get(kind, 0) + 1


def broker_for(cfg: ShareConfig) -> BrokerSettings:
    """[share]'s broker with its credentials, refused when they would cross the network in the clear."""
    b = BrokerSettings.configured(cfg)
    if b.password and not b.tls and b.host not in ("127.0.0.1", "localhost", "::1"):
        raise InputError(f"[share] broker {cfg.broker}: a password over plain TCP to another host; set tls = true")
    return b
