"""Replay recorded positions to recompute psi, phi and J: run directories, PX4 ULog and MAVLink tlogs.

Only valid fixes are kept: lat = lon = 0 (before GPS lock) and out-of-range
values are dropped, and in a tlog every position while GPS_RAW_INT reports
no 3-D fix. A reboot (time_boot_ms falling back) is reported (event
``reboot``) and never interleaves two segments: the new boot's times continue
after the old one's, the pause measured on the tlog's own clock (the UTC
stamp before every message). Altitude is the height above home as a flight
takes it (LOCAL_POSITION_NED z against HOME_POSITION z where the tlog has
both, else ``relative_alt``: on PX4 the latter jumps by up to 2 m), the
field origin is HOME_POSITION when the log has one, else the first valid fix.
A fix implying more than ``max_speed`` is reported (event ``position_jump``)
and cut out, never interpolated through.

Tracks are resampled onto the mission rate (linear interpolation inside a
report gap of at most MAX_GAP seconds). Longer gaps are reported in
events.jsonl and the vehicle counts as absent for them: nothing is
interpolated across silently. psi integrates exactly as in a flight: the view
of each tick's positions decays psi until the next tick. Photos the log
holds (CAMERA_IMAGE_CAPTURED; ULog camera_capture; DataFlash CAM) go into
images.csv. DataFlash .bin logs give POS (or GPS with a 3-D fix) positions.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from mission.camera.sensing import ALTITUDE_BAND, exposure, lowest_for
from mission.config import Mission, load_mission
from mission.errors import FleetBridgeError
from mission.frames import FieldFrame
from mission.sources import scenario_for

from .link import AIRBORNE, FEEDBACK_NOT_PHOTO, euler_deg, mavlink_text
from .rundir import RunRecorder, read_timeseries

MAX_GAP = 1.0
MAX_SPEED = 30.0        # m/s: faster than any multirotor this product flies; a fix implying more is cut
REBOOT_BACK_S = 1.0     # time_boot_ms falling back by more than this is a reboot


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
    rel: np.ndarray | None = None   # altitude above home where the log says (relative_alt)
    home: tuple[float, float, float] | None = None
    photos: list = field(default_factory=list)     # dicts: t, lat, lon, alt, q, index, file
    notes: list = field(default_factory=list)      # (event, fields) to report

    def cut_jumps(self, max_speed: float) -> None:
        """Drop fixes that imply more than max_speed from the last kept one (a glitch, a spoofer)."""
        if len(self.t) < 2:
            return
        from pyproj import Geod

        wgs84 = Geod(ellps="WGS84")
        keep = np.ones(len(self.t), bool)
        last = 0
        cut = 0
        for i in range(1, len(self.t)):
            dist = wgs84.inv(self.lon[last], self.lat[last], self.lon[i], self.lat[i])[2]
            dt = max(self.t[i] - self.t[last], 1e-3)
            if dist / dt > max_speed and dt < 5.0:
                keep[i] = False
                cut += 1
            else:
                last = i
        if cut:
            self.notes.append(("position_jump", {"track": self.name, "cut": int(cut), "max_speed": max_speed,
                                                 "detail": "fixes implying more than max_speed were cut out"}))
            self._keep(keep)

    def _keep(self, keep: np.ndarray) -> None:
        self.t, self.lat, self.lon, self.alt = self.t[keep], self.lat[keep], self.lon[keep], self.alt[keep]
        if self.rel is not None:
            self.rel = self.rel[keep]


def valid_fix(lat: ArrayLike, lon: ArrayLike) -> np.ndarray:
    """Not the (0, 0) of no lock, inside the globe, finite."""
    lat, lon = np.asarray(lat, float), np.asarray(lon, float)
    return np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180) & \
        ~((np.abs(lat) < 1e-7) & (np.abs(lon) < 1e-7))


def _pick(data: dict, names: tuple[str, ...], path: Path, what: str) -> np.ndarray:
    for n in names:
        if n in data:
            return np.asarray(data[n], float)
    raise ReplayError(f"{path}: no {what} field in vehicle_global_position (looked for {', '.join(names)})")


def read_ulog(path: Path) -> list[Track]:
    from pyulog import ULog

    try:
        ulog = ULog(str(path), ["vehicle_global_position", "home_position", "camera_capture"])
    except Exception as e:
        raise ReplayError(f"{path}: not a readable ULog file: {e}") from None
    pos = [d for d in ulog.data_list if d.name == "vehicle_global_position"]
    if not pos or len(pos[0].data["timestamp"]) < 2:
        raise ReplayError(f"{path}: no position data (vehicle_global_position)")
    d = pos[0].data
    home = [h for h in ulog.data_list if h.name == "home_position"]
    home_alt = float(home[0].data["alt"][0]) if home and "alt" in home[0].data else None
    lat = _pick(d, ("lat", "latitude", "latitude_deg"), path, "latitude")
    lon = _pick(d, ("lon", "longitude", "longitude_deg"), path, "longitude")
    ok = valid_fix(lat, lon)
    if ok.sum() < 2:
        raise ReplayError(f"{path}: no valid position fix (all at 0, 0 or out of range)")
    alt = _pick(d, ("alt", "altitude", "alt_amsl", "altitude_msl_m"), path, "altitude")
    tr = Track(path.stem, d["timestamp"][ok] / 1e6, lat[ok], lon[ok], alt[ok], home_alt)
    if home and {"lat", "lon", "alt"} <= set(home[0].data):
        h = home[0].data
        tr.home = (float(h["lat"][0]), float(h["lon"][0]), float(h["alt"][0]))
    for c in (c for c in ulog.data_list if c.name == "camera_capture"):
        q = [c.data.get(f"q[{i}]", np.full(len(c.data["timestamp"]), np.nan)) for i in range(4)]
        for i in range(len(c.data["timestamp"])):
            if c.data.get("result", [1] * (i + 1))[i] and valid_fix([c.data["lat"][i]], [c.data["lon"][i]])[0]:
                tr.photos.append({"t": c.data["timestamp"][i] / 1e6, "lat": float(c.data["lat"][i]),
                                  "lon": float(c.data["lon"][i]), "alt": float(c.data["alt"][i]),
                                  "q": [float(a[i]) for a in q], "index": int(c.data["seq"][i]) + 1, "file": ""})
    return [tr]


class _TlogReader:
    """The per-system state of one tlog pass: fixes, home, photos, the reboot-continued clock."""

    def __init__(self, path: Path):
        self.path = path
        self.rows: dict[int, list] = {}
        self.home: dict[int, tuple[float, float, float]] = {}
        self.fix: dict[int, int] = {}
        self.no_fix: dict[int, int] = {}
        self.photos: dict[int, list] = {}
        self.boot: dict[int, float] = {}           # last time_boot_ms seen, s
        self.offset: dict[int, float] = {}         # added to time_boot_ms: 0 until a reboot
        self.last_log: dict[int, float] = {}       # the log's clock at that message
        self.reboots: dict[int, list] = {}
        self.local_z: dict[int, list] = {}         # (t, LOCAL_POSITION_NED z)
        self.home_z: dict[int, float] = {}         # HOME_POSITION z, the same local frame
        self.flown: set[int] = set()               # said to be airborne (EXTENDED_SYS_STATE) since the log began

    def take(self, m: Any) -> None:
        sid, kind = m.get_srcSystem(), m.get_type()
        if kind == "HOME_POSITION":
            # home as it was when the vehicle took off, as a flight keeps it (fleet_bridge.link: PX4 moves its
            # altitude for 120 s after take-off, and sets a new home where it lands)
            if valid_fix([m.latitude * 1e-7], [m.longitude * 1e-7])[0] and \
                    (sid not in self.home or sid not in self.flown):
                self.home[sid] = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude / 1000.0)
                self.home_z[sid] = float(m.z)
        elif kind == "EXTENDED_SYS_STATE":
            if m.landed_state in AIRBORNE:
                self.flown.add(sid)
        elif kind == "LOCAL_POSITION_NED":
            self.local_z.setdefault(sid, []).append((m.time_boot_ms / 1000.0 + self.offset.get(sid, 0.0), m.z))
        elif kind == "GPS_RAW_INT":
            self.fix[sid] = m.fix_type
        elif kind == "CAMERA_IMAGE_CAPTURED":
            self._photo(sid, m)
        elif kind == "CAMERA_FEEDBACK":
            self._feedback(sid, m)
        else:
            self._position(sid, m, float(getattr(m, "_timestamp", 0.0) or 0.0))

    def _photo(self, sid: int, m: Any) -> None:
        if m.capture_result != 1 or not valid_fix([m.lat * 1e-7], [m.lon * 1e-7])[0]:
            return
        self.photos.setdefault(sid, []).append({
            "t": m.time_boot_ms / 1000.0 + self.offset.get(sid, 0.0), "lat": m.lat * 1e-7, "lon": m.lon * 1e-7,
            "alt": m.alt / 1000.0, "q": list(m.q), "index": m.image_index + 1, "file": mavlink_text(m.file_url)})

    def _feedback(self, sid: int, m: Any) -> None:
        """ArduPilot's photo: at the last position's time (it has no boot time), the vehicle's attitude."""
        if m.flags in FEEDBACK_NOT_PHOTO or sid not in self.boot or not valid_fix([m.lat * 1e-7], [m.lng * 1e-7])[0]:
            return
        self.photos.setdefault(sid, []).append({
            "t": self.boot[sid] + self.offset.get(sid, 0.0), "lat": m.lat * 1e-7, "lon": m.lng * 1e-7,
            "alt": float(m.alt_msl), "q": [np.nan] * 4, "euler": (float(m.yaw) % 360, float(m.pitch) - 90.0,
                                                                 float(m.roll)), "index": int(m.img_idx), "file": ""})

    def _position(self, sid: int, m: Any, t_log: float) -> None:
        tb = m.time_boot_ms / 1000.0
        if sid in self.boot and tb < self.boot[sid] - REBOOT_BACK_S:
            # a reboot: the new boot's clock continues after the old one, bridged by the log's own clock
            before = self.boot[sid] + self.offset.get(sid, 0.0)
            self.offset[sid] = before + max(t_log - self.last_log[sid], 0.0) - tb
            self.reboots.setdefault(sid, []).append({"log_t": t_log, "boot_before_s": self.boot[sid],
                                                     "boot_after_s": tb})
        self.boot[sid], self.last_log[sid] = tb, t_log
        if self.fix.get(sid, 3) < 3 or not valid_fix([m.lat * 1e-7], [m.lon * 1e-7])[0]:
            self.no_fix[sid] = self.no_fix.get(sid, 0) + 1
            return
        self.rows.setdefault(sid, []).append((tb + self.offset.get(sid, 0.0), m.lat * 1e-7, m.lon * 1e-7,
                                              m.alt / 1000.0, m.relative_alt / 1000.0))

    def _height(self, sid: int, t: np.ndarray, rel: np.ndarray) -> np.ndarray:
        """The height above home at times t: the local z against home's where the log has them (within
        MAX_GAP of a local report), else relative_alt."""
        if sid not in self.home_z or not self.local_z.get(sid):
            return rel
        lz = np.array(self.local_z[sid])
        lz = lz[np.argsort(lz[:, 0], kind="stable")]
        near = np.abs(lz[np.clip(np.searchsorted(lz[:, 0], t), 0, len(lz) - 1), 0] - t) <= MAX_GAP
        return np.where(near, self.home_z[sid] - np.interp(t, lz[:, 0], lz[:, 1]), rel)

    def tracks(self) -> list[Track]:
        if not self.rows:
            why = f" ({sum(self.no_fix.values())} without a valid fix)" if self.no_fix else ""
            raise ReplayError(f"{self.path}: no position data (GLOBAL_POSITION_INT){why}")
        out = []
        for sid in sorted(self.rows):
            a = np.array(self.rows[sid])
            a = a[np.argsort(a[:, 0], kind="stable")]
            a = a[np.concatenate([[True], np.diff(a[:, 0]) > 0])]   # repeated reports dropped
            home = self.home.get(sid)
            rel, alt = self._height(sid, a[:, 0], a[:, 4]), a[:, 3]
            if rel is not a[:, 4]:      # the altitude the replay flies: the ground under home plus the height
                alt = (home[2] if home else float(np.median(a[:, 3] - a[:, 4]))) + rel
            tr = Track(f"{self.path.stem}#{sid}", a[:, 0], a[:, 1], a[:, 2], alt, home[2] if home else None,
                       rel=rel, home=home, photos=self.photos.get(sid, []))
            if self.no_fix.get(sid):
                tr.notes.append(("no_fix_dropped", {"track": tr.name, "reports": self.no_fix[sid],
                                                    "detail": "positions without a 3-D fix or at lat = lon = 0"}))
            for r in self.reboots.get(sid, []):
                tr.notes.append(("reboot", {"track": tr.name, **r,
                                            "detail": "time_boot_ms fell back: the autopilot rebooted; its new "
                                                      "times continue after the old ones"}))
            out.append(tr)
        return out


def read_tlog(path: Path) -> list[Track]:
    """GLOBAL_POSITION_INT per system id (several ids in one file, or one file per vehicle).

    Times are the vehicle's time_boot_ms (right for an emulator running faster than real time); after a
    reboot the new boot's times continue from the old ones, the pause measured on the log's own clock."""
    from pymavlink import mavutil

    try:
        log = mavutil.mavlink_connection(str(path), robust_parsing=True)
    except Exception as e:
        raise ReplayError(f"{path}: not a readable tlog: {e}") from None
    reader = _TlogReader(path)
    while True:
        try:
            m = log.recv_match(type=["GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HOME_POSITION", "GPS_RAW_INT",
                                     "EXTENDED_SYS_STATE", "CAMERA_IMAGE_CAPTURED", "CAMERA_FEEDBACK"])
        except Exception:
            break
        if m is None:
            break
        reader.take(m)
    return reader.tracks()


def read_dataflash(path: Path) -> list[Track]:
    """An ArduPilot DataFlash .bin log (pymavlink's DFReader): POS (or GPS with a 3-D fix) and CAM."""
    from pymavlink import DFReader

    try:
        log = DFReader.DFReader_binary(str(path), zero_time_base=True)
    except Exception as e:
        raise ReplayError(f"{path}: not a readable DataFlash log: {e}") from None
    pos: list[tuple] = []
    gps: list[tuple] = []
    photos: list[dict] = []
    status = -1                      # the last GPS status; -1: no GPS message yet
    last = None
    offset = 0.0
    reboots = 0
    dropped = 0
    while True:
        try:
            m = log.recv_match(type=["POS", "GPS", "CAM"])
        except Exception:
            break
        if m is None:
            break
        t = m.TimeUS / 1e6
        if last is not None and t + offset < last - REBOOT_BACK_S:        # a new boot in the same file
            offset = last - t
            reboots += 1
        t += offset
        last = t
        kind = m.get_type()
        if kind == "GPS":
            status = int(m.Status)
            if status >= 3 and valid_fix([m.Lat], [m.Lng])[0]:
                gps.append((t, m.Lat, m.Lng, m.Alt, np.nan))
            else:
                dropped += 1
        elif kind == "POS":
            if status in (-1, 3, 4, 5, 6) and valid_fix([m.Lat], [m.Lng])[0]:
                pos.append((t, m.Lat, m.Lng, m.Alt, getattr(m, "RelHomeAlt", np.nan)))
            else:
                dropped += 1
        elif valid_fix([m.Lat], [m.Lng])[0]:
            photos.append({"t": t, "lat": m.Lat, "lon": m.Lng, "alt": m.Alt, "q": [np.nan] * 4,
                           "euler": (float(m.Yaw) % 360, float(m.Pitch) - 90.0, float(m.Roll)),
                           "index": int(m.Img), "file": ""})
    rows = pos or gps
    if len(rows) < 2:
        raise ReplayError(f"{path}: no position data (POS or GPS with a 3-D fix)")
    a = np.array(rows, float)
    a = a[np.concatenate([[True], np.diff(a[:, 0]) > 0])]
    rel = a[:, 4] if np.all(np.isfinite(a[:, 4])) else None
    tr = Track(path.stem, a[:, 0], a[:, 1], a[:, 2], a[:, 3], rel=rel, photos=photos)
    if dropped:
        tr.notes.append(("no_fix_dropped", {"track": tr.name, "reports": dropped,
                                            "detail": "positions before a 3-D fix or at lat = lon = 0"}))
    if reboots:
        tr.notes.append(("reboot", {"track": tr.name, "count": reboots,
                                    "detail": "TimeUS fell back: times continue after the earlier boot"}))
    return [tr]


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
        elif p.suffix.lower() == ".bin":
            tracks += read_dataflash(p)
        elif p.suffix.lower() in (".tlog", ".mavlink"):
            tracks += read_tlog(p)
        else:
            raise ReplayError(f"{p}: replay takes run directories, .ulg, .tlog and DataFlash .bin files")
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
           gated: bool = True, max_speed: float = MAX_SPEED) -> dict:
    """Recompute coverage; ``gated``: each vehicle's exposure as its height gives it (mission.camera.sensing.exposure),
    else all of it."""
    logs = [Path(p) for p in paths]
    if mission is None and logs[0].is_dir() and (logs[0] / "mission.toml").exists():
        mission = load_mission(path=logs[0] / "mission.toml")      # a run directory brings its own
    tracks = read_logs(logs, mission)
    for tr in tracks:
        tr.cut_jumps(max_speed)
    tracks = [tr for tr in tracks if len(tr.t) >= 2]
    if not tracks:
        raise ReplayError(f"{logs[0]}: no track with two valid fixes")
    if mission is None:
        first = tracks[0]
        if first.home is not None:      # the autopilot's home; else the first valid fix at the ground
            origin = first.home
        else:
            g0 = float(first.alt[0] - first.rel[0]) if first.rel is not None else float(first.alt[0])
            origin = (float(first.lat[0]), float(first.lon[0]), g0)
        mission = load_mission(preset="ifac2022", overrides={
            "name": "replay", "field": {"origin": [float(v) for v in origin]}})
    m = mission
    dt = m.run.dt
    t, geo = resample(tracks, dt)
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    xyz = frame.to_field(geo[..., 0], geo[..., 1], geo[..., 2])       # NaN stays NaN
    n = len(tracks)
    starts = [xyz[np.flatnonzero(np.isfinite(xyz[:, k, 0]))[0], k, :2].tolist() for k in range(n)]
    m = m.model_copy(update={"fleet": m.fleet.model_copy(update={"start": [tuple(s) for s in starts]})})
    sc = scenario_for(m)
    # the ground under each vehicle: AMSL minus relative_alt where the log has it, else home, else the first fix
    home_alt = [float(np.median(tr.alt - tr.rel)) if tr.rel is not None else
                (tr.home_alt if tr.home_alt is not None else float(tr.alt[0])) for tr in tracks]
    rec = RunRecorder(out, sc, altitude=True, virtual_camera=False)
    rec.event("replay", gated=gated, altitude_band=ALTITUDE_BAND, max_gap=MAX_GAP,
              max_speed=max_speed)
    t_first = min(tr.t[0] for tr in tracks)
    for k, tr in enumerate(tracks):
        rec.event("track", name=tr.name, reports=len(tr.t), span_s=float(tr.t[-1] - tr.t[0]), gaps=tr.gaps)
        for kind, fields in tr.notes:
            rec.event(kind, **fields)
        for ph in tr.photos:
            if "euler" in ph:        # ArduPilot's CAM, CAMERA_FEEDBACK: the vehicle's attitude; a nadir camera's pitch
                                     # is -90 from it
                yaw, pitch, roll = ph["euler"]
            else:
                yaw, pitch, roll = euler_deg(ph["q"]) if np.all(np.isfinite(ph["q"])) else (0.0, -90.0, 0.0)
            rec.capture(k + 1, ph["index"], ph["t"] - t_first, ph["lat"], ph["lon"], ph["alt"], yaw, pitch, roll,
                        ph["file"] or f"vehicle{k + 1}_{ph['index']:05d}.jpg")
    step = sc.step()
    lowest = lowest_for(m)
    vel = np.gradient(xyz, dt, axis=0) if len(t) > 1 else np.zeros_like(xyz)
    for k, tk in enumerate(t):
        P = xyz[k, :, :2]
        z = geo[k, :, 2] - np.array(home_alt)
        present = np.flatnonzero(np.isfinite(P[:, 0]))
        obs = exposure(z[present], m.fleet.z_c, m.sensing.sigma, lowest) if gated else None
        r = step(float(tk), dt, P[present], vel[k, present, :2], observing=obs, command=False)
        rec.record(r.expanded(present, n), z=z, sent=np.full((n, 2), np.nan))     # a log holds no commands
    return rec.close(completed=True, replayed=[str(p) for p in logs])
