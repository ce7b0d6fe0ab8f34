"""Replay recorded positions to recompute psi, phi and J: run directories, PX4 ULog and MAVLink tlogs.

Tracks are resampled onto the mission rate with the logs' own timestamps
(linear interpolation inside a report gap of at most MAX_GAP seconds). Longer
gaps are reported in events.jsonl and the vehicle counts as absent for them:
nothing is interpolated across silently. psi integrates exactly as in a
flight: the view of each tick's positions decays psi until the next tick.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mission.config import Mission, load_mission
from mission.errors import FleetBridgeError
from mission.frames import FieldFrame
from mission.sensing import ALTITUDE_GATE, CLIMB_GATE, observing
from sim.sources import scenario_for

from .rundir import RunRecorder, read_timeseries

MAX_GAP = 1.0


class ReplayError(FleetBridgeError, ValueError):
    """A log that cannot be replayed; the message names the file."""


@dataclass
class Track:
    """One vehicle's recorded positions (WGS84) on its own clock (s)."""

    name: str
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray                 # AMSL
    home_alt: float | None = None
    gaps: list = field(default_factory=list)


def _pick(data: dict, names: tuple[str, ...], path: Path, what: str) -> np.ndarray:
    for n in names:
        if n in data:
            return np.asarray(data[n], float)
    raise ReplayError(f"{path}: no {what} field in vehicle_global_position (looked for {', '.join(names)})")


def read_ulog(path: Path) -> list[Track]:
    from pyulog import ULog

    try:
        ulog = ULog(str(path), ["vehicle_global_position", "home_position"])
    except Exception as e:
        raise ReplayError(f"{path}: not a readable ULog file: {e}") from None
    pos = [d for d in ulog.data_list if d.name == "vehicle_global_position"]
    if not pos or len(pos[0].data["timestamp"]) < 2:
        raise ReplayError(f"{path}: no position data (vehicle_global_position)")
    d = pos[0].data
    home = [h for h in ulog.data_list if h.name == "home_position"]
    home_alt = float(home[0].data["alt"][0]) if home and "alt" in home[0].data else None
    return [Track(path.stem, d["timestamp"] / 1e6, _pick(d, ("lat", "latitude", "latitude_deg"), path, "latitude"),
                  _pick(d, ("lon", "longitude", "longitude_deg"), path, "longitude"),
                  _pick(d, ("alt", "altitude", "alt_amsl", "altitude_msl_m"), path, "altitude"), home_alt)]


def read_tlog(path: Path) -> list[Track]:
    """GLOBAL_POSITION_INT per system id (several ids in one file, or one file per vehicle)."""
    from pymavlink import mavutil

    try:
        log = mavutil.mavlink_connection(str(path), robust_parsing=True)
    except Exception as e:
        raise ReplayError(f"{path}: not a readable tlog: {e}") from None
    rows: dict[int, list] = {}
    home: dict[int, float] = {}
    while True:
        try:
            m = log.recv_match(type=["GLOBAL_POSITION_INT", "HOME_POSITION"])
        except Exception:
            break
        if m is None:
            break
        sid = m.get_srcSystem()
        if m.get_type() == "HOME_POSITION":
            home[sid] = m.altitude / 1000.0
        else:
            rows.setdefault(sid, []).append((m.time_boot_ms / 1000.0, m.lat * 1e-7, m.lon * 1e-7, m.alt / 1000.0))
    if not rows:
        raise ReplayError(f"{path}: no position data (GLOBAL_POSITION_INT)")
    out = []
    for sid in sorted(rows):
        a = np.array(rows[sid])
        a = a[np.concatenate([[True], np.diff(a[:, 0]) > 0])]   # repeated or reordered reports dropped
        out.append(Track(f"{path.stem}#{sid}", a[:, 0], a[:, 1], a[:, 2], a[:, 3], home.get(sid)))
    return out


def read_rundir(path: Path, m: Mission) -> list[Track]:
    """A run directory's own positions (field frame) turned back into WGS84 tracks."""
    ts = read_timeseries(path)
    if len(ts["t"]) < 2:
        raise ReplayError(f"{path}: no ticks recorded")
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    out = []
    i = 1
    while f"x{i}" in ts:
        z = ts.get(f"z{i}", np.full(len(ts["t"]), m.fleet.z_c))
        lat, lon, alt = frame.to_geodetic(ts[f"x{i}"], ts[f"y{i}"], z)
        ok = np.isfinite(lat)
        out.append(Track(f"{path.name}#{i}", ts["t"][ok], np.asarray(lat)[ok], np.asarray(lon)[ok],
                         np.asarray(alt)[ok], m.field.origin[2]))
        i += 1
    return out


def read_logs(paths: list[Path], m: Mission | None) -> list[Track]:
    tracks: list[Track] = []
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise ReplayError(f"{p}: not found")
        if p.is_dir():
            if not (p / "timeseries.csv").exists():
                raise ReplayError(f"{p}: not a run directory (timeseries.csv missing)")
            tracks += read_rundir(p, m or load_mission(path=p / "mission.toml"))
        elif p.suffix.lower() == ".ulg":
            tracks += read_ulog(p)
        elif p.suffix.lower() in (".tlog", ".bin", ".mavlink"):
            tracks += read_tlog(p)
        else:
            raise ReplayError(f"{p}: replay takes run directories, .ulg and .tlog files")
    return tracks


def resample(tracks: list[Track], dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(T,) common time from 0 and (T, N, 3) lat/lon/alt, NaN where a vehicle has no report within MAX_GAP."""
    t0 = min(tr.t[0] for tr in tracks)
    t1 = max(tr.t[-1] for tr in tracks)
    t = np.arange(0.0, t1 - t0 + 1e-9, dt)
    out = np.full((len(t), len(tracks), 3), np.nan)
    for k, tr in enumerate(tracks):
        tt = tr.t - t0
        for j, v in enumerate((tr.lat, tr.lon, tr.alt)):
            out[:, k, j] = np.interp(t, tt, v, left=np.nan, right=np.nan)
        nxt = np.searchsorted(tt, t, side="right")
        prev = np.clip(nxt - 1, 0, len(tt) - 1)
        span = tt[np.clip(nxt, 0, len(tt) - 1)] - tt[prev]
        bad = (span > MAX_GAP) & (nxt < len(tt))
        out[bad, k] = np.nan
        big = np.flatnonzero(np.diff(tt) > MAX_GAP)
        tr.gaps = [(float(tt[i]), float(tt[i + 1])) for i in big]
    return t, out


def replay(paths: list[str | Path], out: str | Path, mission: Mission | None = None,
           gated: bool = True) -> dict:
    """Recompute coverage; ``gated``: count observations only as mission.sensing.observing says."""
    logs = [Path(p) for p in paths]
    if mission is None and logs[0].is_dir() and (logs[0] / "mission.toml").exists():
        mission = load_mission(path=logs[0] / "mission.toml")      # a run directory brings its own
    tracks = read_logs(logs, mission)
    if mission is None:
        first = tracks[0]
        alt0 = first.home_alt if first.home_alt is not None else first.alt[0]
        mission = load_mission(preset="ifac2022", overrides={
            "name": "replay", "field": {"origin": [float(first.lat[0]), float(first.lon[0]), float(alt0)]}})
    m = mission
    dt = m.run.dt
    t, geo = resample(tracks, dt)
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    xyz = frame.to_field(geo[..., 0], geo[..., 1], geo[..., 2])       # NaN stays NaN
    n = len(tracks)
    starts = [xyz[np.flatnonzero(np.isfinite(xyz[:, k, 0]))[0], k, :2].tolist() for k in range(n)]
    m = m.model_copy(update={"fleet": m.fleet.model_copy(update={"start": [tuple(s) for s in starts]})})
    sc = scenario_for(m)
    home_alt = [tr.home_alt if tr.home_alt is not None else float(tr.alt[0]) for tr in tracks]
    rec = RunRecorder(out, sc, altitude=True, virtual_camera=False)
    rec.event("replay", gated=gated, altitude_gate=ALTITUDE_GATE, climb_gate=CLIMB_GATE, max_gap=MAX_GAP)
    for tr in tracks:
        rec.event("track", name=tr.name, reports=len(tr.t), span_s=float(tr.t[-1] - tr.t[0]), gaps=tr.gaps)
    step = sc.step()
    vel = np.gradient(xyz, dt, axis=0) if len(t) > 1 else np.zeros_like(xyz)
    for k, tk in enumerate(t):
        P = xyz[k, :, :2]
        z = geo[k, :, 2] - np.array(home_alt)
        present = np.flatnonzero(np.isfinite(P[:, 0]))
        obs = observing(z[present], vel[k, present, 2], m.fleet.z_c) if gated else np.ones(len(present), bool)
        r = step(float(tk), dt, P[present], vel[k, present, :2], observing=obs, command=False)
        rec.record(r.expanded(present, n), z=z)
    return rec.close(completed=True, replayed=[str(p) for p in logs])
