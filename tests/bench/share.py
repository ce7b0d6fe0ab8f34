"""Several bridges on one field (fly --share), over a real Mosquitto. Each prints one JSON object.

    python tests/bench/share.py merge    # bytes on the wire and merge time per message
    python tests/bench/share.py flight   # 1 bridge x 6 emulated vehicles against 2 x 3, real time (~3 min);
                                         # --orchard: the ifac2022 field for 240 s (~10 min)
                                         # FLEET_BRIDGE_BENCH_KEEP=DIR keeps the run directories in DIR
    python tests/bench/share.py sim      # 100 drones over 5 bridges in virtual time, 10 % of the messages lost
                                         # and a broker restart, against 1 bridge x 100 (~3 min)
"""
import asyncio
import dataclasses
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from fleet_bridge.mqtt import BrokerSettings  # noqa: E402
from fleet_bridge.share import FieldShare, pack  # noqa: E402
from mission.config import FlightConfig, ShareConfig, dump_mission, load_mission  # noqa: E402
from mission.coverage.controller import safety_filter  # noqa: E402
from mission.sources import scenario_for  # noqa: E402
from tests.test_mqtt import Broker  # noqa: E402  (the tests' Mosquitto on a free loopback port)


def field(starts, x=40.0, y=40.0, duration=60.0, dt=0.05):
    return load_mission(preset="ifac2022", overrides={"name": "field", "field": {"x": [0.0, x], "y": [0.0, y]},
                                                       "fleet": {"start": starts},
                                                       "run": {"duration": duration, "dt": dt}})


def cfg(port, bridge, **kw):
    return ShareConfig(broker=f"127.0.0.1:{port}", mission_id="bench", bridge=bridge, **kw)


# -- merge: what a message costs ------------------------------------------------------------------------------
def bench_merge() -> dict:
    """A bridge of 3 drones at 5 m/s: the exposure it adds in 0.2 s (one delta at the default 5 Hz), sent and
    merged by another bridge; a snapshot after 60 s of lanes."""
    m = field([[5.0, 5.0], [15.0, 5.0], [25.0, 5.0]])
    sc = scenario_for(m, None)
    peer_sc = scenario_for(m, None)
    share = FieldShare(cfg(1, "a"), BrokerSettings("127.0.0.1"), sc.state, sc.grid)
    rx = FieldShare(cfg(1, "b"), BrokerSettings("127.0.0.1"), peer_sc.state, peer_sc.grid)
    rx.connected = share.connected = True
    step = sc.step()
    p = np.array(m.fleet.start, float)
    vehicles = [{"sysid": i + 1, "x": 0.0, "y": 0.0, "vx": 0.0, "vy": 5.0, "z": 10.0, "observing": True,
                 "airborne": True, "silent_s": 0.0} for i in range(3)]
    sizes, merge_s, pos_only = [], [], []
    for k in range(1200):             # 60 s at 20 Hz
        step(k * 0.05, 0.05, p, np.tile([0.0, 5.0], (3, 1)), command=False)
        p[:, 1] = 5.0 + (k * 0.25) % 80.0
        for i, v in enumerate(vehicles):
            v["x"], v["y"] = float(p[i, 0]), float(p[i, 1])
        share.tick(vehicles, k * 0.05, now=k * 0.05)
        while not share.outbox.empty():
            topic, body, _, _ = share.outbox.get_nowait()
            c0 = time.perf_counter()
            rx.receive(topic, body.encode())
            rx.merge()
            dt = time.perf_counter() - c0
            kind = topic.rsplit("/", 1)[1]
            if kind == "tick" and '"exposure"' in body:
                sizes.append(len(body))
                merge_s.append(dt)
            elif kind == "tick":
                pos_only.append((len(body), dt))
    cum = share.own.snapshot()[2]
    nc = np.flatnonzero(cum)
    snap = len(json.dumps(pack(nc, cum[nc], np.float64)))
    per_s = (np.mean(sizes) * 5 + np.mean([b for b, _ in pos_only]) * 15) / 3
    return {"bench": "share.merge", "vehicles": 3, "grid_cells": sc.grid.size,
            "tick_with_exposure_bytes_mean": round(float(np.mean(sizes))),
            "tick_positions_bytes_mean": round(float(np.mean([b for b, _ in pos_only]))),
            "bytes_per_vehicle_per_s": round(float(per_s)),
            "merge_ms_per_tick_with_exposure_median": round(float(np.median(merge_s)) * 1e3, 3),
            "merge_ms_per_tick_positions_median": round(float(np.median([d for _, d in pos_only])) * 1e3, 3),
            "snapshot_bytes_after_60s": snap,
            "psi_agrees": bool(np.allclose(rx.state.psi, sc.state.psi, rtol=1e-5))}


# -- flight: emulated vehicles in real time ---------------------------------------------------------------------
def _j_at(run: Path, times) -> dict:
    from fleet_bridge.rundir import read_timeseries
    ts = read_timeseries(run)
    return {f"J({t:g})": round(float(np.interp(t, ts["t"], ts["J"]) / ts["J"][0]), 4) for t in times}


async def _crew(tmp: Path, name: str, m, broker_port: int | None) -> dict:
    """One crew as it runs: `fleet-bridge emulate` for its vehicles and `fleet-bridge fly` (with --share when
    a broker is given), each its own process. Two bridges in one process shared one event loop and fell
    behind their vehicles on 2 cores (0.29 m across bridges at 1.5x)."""
    from tests.conftest import free_udp_base
    from tests.test_shared_field import _emulator

    (tmp / f"{name}.toml").write_text(dump_mission(m))
    base = free_udp_base(m.fleet.n)
    emu = _emulator(base, m.fleet.start, m, 1.0)
    cmd = [sys.executable, "-m", "fleet_bridge.cli", "fly", str(tmp / f"{name}.toml"), "--out", str(tmp / name),
           "--backend", "pymavlink", "--accept-risk", "--no-status"]
    for i in range(m.fleet.n):
        cmd += ["--vehicle", f"udpin://0.0.0.0:{base + i}"]
    if broker_port is not None:
        cmd += ["--share", f"127.0.0.1:{broker_port}", "--mission-id", "bench", "--bridge", name]
    try:
        fly = await asyncio.create_subprocess_exec(*cmd, stdout=asyncio.subprocess.DEVNULL,
                                                   stderr=asyncio.subprocess.PIPE)
        _, err = await fly.communicate()
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(timeout=30)
    if fly.returncode != 0:
        raise RuntimeError(f"crew {name}: fly exited {fly.returncode}: {err.decode()[-2000:]}")
    return json.loads((tmp / name / "summary.json").read_text())


async def _flight(tmp: Path, orchard: bool) -> dict:
    """``orchard``: the ifac2022 field (60 x 97.5 m) for 240 s, the vehicles along its edge 2.5 m apart;
    else the test's 40 x 40 m for 60 s. Every crew in real time, its bridge and its emulator each a process."""
    from tests.test_shared_field import across

    if orchard:
        starts, size, duration = [[5.0 + 2.5 * i, 0.5] for i in range(6)], (60.0, 97.5), 240.0
    else:
        starts, size, duration = [[3.0 + 4.0 * i, 2.0] for i in range(6)], (40.0, 40.0), 60.0
    times = [duration * q / 6 for q in range(1, 7)]

    def mission(s):
        m = field(s, *size, duration=duration)
        return m.model_copy(update={"flight": m.flight.model_copy(update={"end_fraction": 0.0,
                                                                           "time_limit": duration})})
    broker = Broker(tmp).start()
    out: dict = {"bench": "share.flight", "field": f"{size[0]:g} x {size[1]:g} m", "speed_factor": 1.0,
                 "duration_s": duration, "processes": "one bridge and one emulator per crew"}
    try:
        one = await _crew(tmp, "one", mission(starts), None)
        t0 = time.monotonic()
        a, b = await asyncio.gather(_crew(tmp, "a", mission(starts[:3]), broker.port),
                                    _crew(tmp, "b", mission(starts[3:]), broker.port))
        wall = time.monotonic() - t0
    finally:
        broker.stop()
    out["1x6"] = {**_j_at(tmp / "one", times), "t_10pct": one["t_10pct"],
                  "min_separation": round(one["min_separation"], 2)}
    for name, s in (("2x3 bridge a", a), ("2x3 bridge b", b)):
        sh = s["share"]
        out[name] = {**_j_at(tmp / name[-1], times), "t_10pct": s["t_10pct"],
                     "min_separation_own": round(s["min_separation"], 2),
                     "messages_sent_per_s": round(sh["sent"] / wall, 1),
                     "bytes_per_vehicle_per_s": round(sh["sent_bytes"] / wall / 3),
                     "merge_ms_per_message": round(1e3 * sh["merge_s"] / max(sh["received"], 1), 3),
                     "invalid": sh["invalid"], "dropped": sh["dropped"]}
    out["min_separation_across_bridges"] = round(float(across(tmp / "a", tmp / "b")), 2)
    return out


def bench_flight() -> dict:
    keep = os.environ.get("FLEET_BRIDGE_BENCH_KEEP")      # a directory: the run directories are kept there
    with tempfile.TemporaryDirectory() as d:
        return asyncio.run(_flight(Path(keep or d), "--orchard" in sys.argv))


# -- sim: 5 x 20 drones in virtual time -------------------------------------------------------------------------
class Sim:
    """One simulated bridge: its drones (single integrators with a velocity lag), its controller, its share."""

    def __init__(self, name, m, others, port, loss, rng):
        self.name, self.m = name, m
        self.sc = scenario_for(m, None)
        fs = FlightConfig()
        self.ctrl = safety_filter(m, self.sc.flight_box, m.fleet.n, None, fs, obstacles=others)
        self.step = self.sc.step()
        self.p = np.array(m.fleet.start, float)
        self.v = np.zeros_like(self.p)
        self.share = FieldShare(cfg(port, name, exposure_hz=50.0) if port else cfg(1, name),
                                BrokerSettings("127.0.0.1", port or 1), self.sc.state, self.sc.grid) if others \
            else None
        self.seen: dict = {}        # (peer, tick) -> arrived (dropped or not): the lockstep
        if self.share is not None:
            receive = self.share.receive

            def lossy(topic, raw):
                parts = topic.split("/")
                if parts[-1] == "tick":
                    self.seen[(parts[-2], json.loads(raw)["tick"])] = True
                    if rng.random() < loss:
                        return
                receive(topic, raw)
            self.share.receive = lossy

    def tick(self, k, dt, lookahead=0.3):
        others = ahead = None
        if self.share is not None:
            self.share.merge()
            live, silent = self.share.neighbours()
            # their reports are a tick old (lockstep): carried on to now, as a flight's by their age
            live = [dataclasses.replace(v, p=v.p + v.v * dt) for v in live]
            pos = [v.p for v in live] + [v.p for v, _ in silent]
            if pos:
                self.ctrl.set_obstacles(np.array(pos), np.full(len(pos), 1.0), np.zeros(len(pos)),
                                        np.array([v.p + lookahead * v.v for v in live] + [v.p for v, _ in silent]),
                                        np.array([True] * len(live) + [False] * len(silent)))
            obs = [v for v in live if v.observing]
            others = np.array([v.p for v in obs]).reshape(-1, 2)
            ahead = others + lookahead * np.array([v.v for v in obs]).reshape(-1, 2)
        rec = self.step(k * dt, dt, self.p, self.v, steer=self.p + lookahead * self.v, planner=self.ctrl,
                        others=others, others_steer=ahead)
        self.v += (1 - np.exp(-dt / 0.3)) * (rec.cmd.u - self.v)
        self.p += self.v * dt
        if self.share is not None:
            self.share.tick([{"sysid": i + 1, "x": float(x), "y": float(y), "vx": float(vx), "vy": float(vy),
                              "z": 10.0, "observing": True, "airborne": True, "silent_s": 0.0}
                             for i, ((x, y), (vx, vy)) in enumerate(zip(self.p, self.v))], k * dt, now=k * dt)
        return rec


async def _sim(tmp: Path, bridges=5, per=20, duration=90.0, dt=0.1, loss=0.1, restart_at=45.0) -> dict:
    """The drones start on a 10 m grid over a 150 x 150 m field, each bridge's in two rows of it (a crew's
    own corner)."""
    rng = np.random.default_rng(7)
    size = 150.0
    n = bridges * per
    side = int(np.ceil(np.sqrt(n)))
    starts = [[10.0 + 10.0 * (i % side), 10.0 + 10.0 * (i // side)] for i in range(n)]
    times = [t for t in (15, 30, 45, 60, 75, 90) if t <= duration]

    def mission(s):
        return field(s, size, size, duration, dt)

    # one bridge, 100 drones
    one = Sim("one", mission(starts), 0, 0, 0.0, rng)
    J1, sep1 = [], np.inf
    c0 = time.perf_counter()
    for k in range(int(duration / dt)):
        rec = one.tick(k, dt)
        J1.append(rec.J / one.sc.state.J0)
        d = np.hypot(*(one.p[:, None] - one.p[None]).transpose(2, 0, 1)) + np.eye(len(one.p)) * 1e9
        sep1 = min(sep1, float(d.min()))
    one_s = time.perf_counter() - c0
    broker = Broker(tmp).start()
    sims = [Sim(f"b{j}", mission(starts[j * per:(j + 1) * per]), per * (bridges - 1), broker.port, loss, rng)
            for j in range(bridges)]
    for s in sims:
        s.share.start()
    while not all(s.share.connected for s in sims):
        await asyncio.sleep(0.05)
    J, sep, waits, restarted = [], np.inf, 0, False
    c0 = time.perf_counter()
    for k in range(int(duration / dt)):
        if not restarted and k * dt >= restart_at:
            broker.stop()                       # a broker restart: retained snapshots and sessions gone
            await asyncio.sleep(0.5)
            broker.start()
            while not all(s.share.connected for s in sims):
                await asyncio.sleep(0.05)
            restarted = True
        recs = [s.tick(k, dt) for s in sims]
        J.append([r.J / s.sc.state.J0 for r, s in zip(recs, sims)])
        P = np.vstack([s.p for s in sims])
        d = np.hypot(*(P[:, None] - P[None]).transpose(2, 0, 1)) + np.eye(len(P)) * 1e9
        sep = min(sep, float(d.min()))
        end = time.monotonic() + 1.0            # lockstep: every bridge has its peers' tick k (or lost it)
        while time.monotonic() < end and not all(
                all((o.name, k) in s.seen for o in sims if o is not s) for s in sims):
            await asyncio.sleep(0.001)
        waits += time.monotonic() >= end
    sim_s = time.perf_counter() - c0
    for s in sims:                              # the last snapshots: what every lost delta held
        s.share.snapshot()
    await asyncio.sleep(1.0)
    for s in sims:
        s.share.merge()
    # the field's psi from every bridge's own exposure, against each bridge's merged psi
    total = sum(s.share.own.exposed for s in sims)
    truth = sims[0].sc.state.psi0 * np.exp(-total)
    err = max(float(np.abs(s.sc.state.psi - truth).sum() / truth.sum()) for s in sims)
    for s in sims:
        await s.share.close()
    broker.stop()
    J = np.array(J)
    idx = [int(round(t / dt)) - 1 for t in times]
    return {"bench": "share.sim", "field": f"{size:g} x {size:g} m", "drones": bridges * per, "bridges": bridges,
            "dt": dt, "message_loss": loss, "broker_restart_at_s": restart_at,
            "1x100": {f"J({t})": round(J1[i], 4) for t, i in zip(times, idx)} | {"min_separation": round(sep1, 2),
                                                                                 "compute_s": round(one_s, 1)},
            f"{bridges}x{per}": {f"J({t})": round(float(J[i].mean()), 4) for t, i in zip(times, idx)}
            | {"J_spread_across_bridges_max": round(float((J.max(axis=1) - J.min(axis=1)).max()), 4),
               "min_separation": round(sep, 2), "wall_s": round(sim_s, 1), "lockstep_timeouts": int(waits),
               "duplicates": sum(p.ledger.duplicates for s in sims for p in s.share.peers.values()),
               "psi_error_vs_all_exposure": err,
               "messages_per_bridge": round(float(np.mean([s.share.stats.sent for s in sims]))),
               "bytes_per_vehicle_per_s_virtual": round(float(np.mean([s.share.stats.sent_bytes for s in sims]))
                                                        / per / duration)}}


def bench_sim() -> dict:
    with tempfile.TemporaryDirectory() as d:
        return asyncio.run(_sim(Path(d)))


if __name__ == "__main__":
    which = sys.argv[1] if len(sys.argv) > 1 else "merge"
    print(json.dumps({"merge": bench_merge, "flight": bench_flight, "sim": bench_sim}[which]()))
