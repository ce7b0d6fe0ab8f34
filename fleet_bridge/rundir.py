"""The run-directory contract shared by simulate, fly, demo and replay.

    mission.toml      the mission as used (every value resolved)
    timeseries.csv    t,J,J_near,x1,y1,vx1,vy1,...,xN,yN,vxN,vyN  (one row per tick)
    controller.csv    t, I_i, h_i, slack_i, speed_i, J_near_i per drone, solver status, then ux_i, uy_i per
                      drone: the velocity sent (field frame; empty where none was)
    summary.json      J0, final J, times to 10 % / 1 % of J0, max speed, min separation, dropped mass
    psi/              psi0.npy, one psi_NNNNNN.npy per snapshot, index.csv (k, t), latest.npy/.json
                      (the resume state, rewritten every second)
    field.npz         drone grid, ground grid and phi(0) for phi on demand
    events.jsonl      structured log: every decision and fault, one JSON object per line
    plan.json         the lane plan flown and (plan.planner = "auto") every candidate's figures
    tlogs/            one MAVLink tlog per vehicle (flights only)
    figures/          written by `fleet-bridge report`

Rows are flushed at least once a second of wall time and every snapshot is
its own file, so a crash loses at most the last second.
"""
from __future__ import annotations

import csv
import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mission.camera.photos import Photos, VirtualCamera
from mission.camera.sensing import exposure, lowest_for
from mission.config import dump_mission
from mission.coverage.metrics import RunningSummary
from mission.coverage.step import TickRecord
from mission.errors import FleetBridgeError
from mission.frames import FieldFrame
from mission.plans.planner import Choice
from mission.scenario import Scenario

from .images import QUALITY_KEYS, quality, read_rows, virtual_name, write_images

FLUSH_S = 1.0
LATEST_S = 1.0      # s of mission time between resume states: a crash loses at most this much coverage
_CLOSING = threading.Lock()   # one run directory finished at a time: its figures use pyplot's global state


class RunDirError(FleetBridgeError, ValueError):
    """A folder that is not a readable run directory; the message names it."""


def read_timeseries(run_dir: str | Path) -> dict[str, np.ndarray]:
    """timeseries.csv as columns by name; a row a crash left half-written is skipped."""
    return read_table(run_dir, "timeseries.csv")


def read_table(run_dir: str | Path, name: str) -> dict[str, np.ndarray]:
    """One of the run's CSV files as columns by name, an empty cell NaN (controller.csv's velocity where none
    was sent); a row a crash left half-written is skipped."""
    path = Path(run_dir) / name
    if not path.exists():
        raise RunDirError(f"{Path(run_dir)}: not a run directory ({name} missing)")
    with open(path) as f:
        rows = list(csv.reader(f))
    if not rows:
        raise RunDirError(f"{path}: empty")
    head = rows[0]
    body = np.array([[float(x or "nan") for x in r] for r in rows[1:] if len(r) == len(head)]).reshape(-1, len(head))
    return {h: body[:, i] for i, h in enumerate(head)}


def _trim_partial_line(path: Path) -> None:
    """Cut a line a crash left half-written, so appended rows stay rows."""
    if not path.exists():
        return
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with open(path, "r+b") as f:
            f.truncate(end)


def timeseries_header(n: int, altitude: bool = False) -> list[str]:
    cols = ["t", "J", "J_near"]
    for i in range(1, n + 1):
        cols += [f"x{i}", f"y{i}", f"vx{i}", f"vy{i}"]
    if altitude:
        cols += [f"z{i}" for i in range(1, n + 1)]
    return cols


class RunRecorder:
    """Observer that writes a run directory incrementally."""

    def __init__(self, out: str | Path, sc: Scenario, altitude: bool = False, resume: bool = False,
                 virtual_camera: bool = True):
        """A new run directory, or (``resume``) the one a crashed bridge left, appended to.

        ``virtual_camera``: trigger the mission's camera from the recorded positions where no real camera
        reports (a replay keeps only the photos its log holds)."""
        self.dir = Path(out)
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "psi").mkdir(exist_ok=True)
        self.sc = sc
        self.n = sc.mission.fleet.n
        self.altitude = altitude
        self.summary = RunningSummary(sc.state.J0)
        self.qp_failures = 0
        self._started = time.perf_counter()
        self._last_flush = self._started
        self._last_latest = -math.inf
        self.before_latest: Callable[[], None] | None = None    # state saved with psi (fly --share's ledgers)
        self.on_event: Callable[[dict], None] | None = None   # e.g. live telemetry: called with every event
        self._last_t: float | None = None
        self._snapped = False
        m = sc.mission
        self.frame = FieldFrame(m.field.origin, m.field.heading_deg)
        # photos: the virtual camera for every vehicle whose own camera reports nothing
        self.camera = VirtualCamera(m.camera, self.n, m.field.heading_deg) if m.camera is not None else None
        self.virtual_camera = virtual_camera
        self.captures: list[tuple[tuple, str, tuple[float, float, float]]] = []   # real ones: row, file, geo
        self.real_camera: set[int] = set()         # vehicle ids whose camera reports captures
        self.sortie = 1                            # the battery load being flown (in the resume state)
        self.earlier: list[tuple[tuple, str, tuple[float, float, float]]] = []   # photos of the run so far
        mode = "a" if resume else "w"
        if resume:
            for name in ("timeseries.csv", "controller.csv", "psi/index.csv"):
                _trim_partial_line(self.dir / name)
            self.summary.resume_from(self.dir / "summary.json")
            self.earlier = read_rows(self.dir)
            if self.camera is not None:            # its numbering goes on where the earlier photos stopped
                for (vehicle, index, *_), name, _geo in self.earlier:
                    if name == virtual_name(vehicle, index) and 1 <= vehicle <= self.n:
                        self.camera.count[vehicle - 1] = max(self.camera.count[vehicle - 1], index)
        self._snap = len(list((self.dir / "psi").glob("psi_*.npy"))) if resume else 0
        if not resume:
            (self.dir / "mission.toml").write_text(dump_mission(sc.mission))
            self._write_field()
            np.save(self.dir / "psi" / "psi0.npy", sc.state.psi0.reshape(sc.grid.shape))
        self._log = open(self.dir / "events.jsonl", "a", buffering=1)
        self._ts_f = open(self.dir / "timeseries.csv", mode, newline="")
        self._ts = csv.writer(self._ts_f)
        self._ctl_f = open(self.dir / "controller.csv", mode, newline="")
        self._ctl = csv.writer(self._ctl_f)
        self._idx_f = open(self.dir / "psi" / "index.csv", mode, newline="")
        self._idx = csv.writer(self._idx_f)
        if not resume:
            self._ts.writerow(timeseries_header(self.n, altitude))
            self._ctl.writerow(["t"] + [f"{k}{i}" for k in ("I", "h", "slack", "speed", "J_near")
                                        for i in range(1, self.n + 1)] + ["solved"]
                               + [f"u{a}{i}" for i in range(1, self.n + 1) for a in "xy"])
            self._idx.writerow(["k", "t", "J"])
        comp = sc.compression
        self.event("start", mission=sc.mission.name, drones=self.n, grid=list(sc.grid.shape),
                   J0=sc.state.J0, dropped_fraction=comp.dropped_fraction)
        if sc.plan is not None and not resume:
            self.planned(sc.plan)
        if comp.dropped_fraction > 0.005:
            self.event("warning", message=f"{100 * comp.dropped_fraction:.2f} % of the importance is seen from "
                                          "outside the drone grid and cannot be covered")

    def _write_field(self) -> None:
        sc = self.sc
        g = sc.grid
        data: dict[str, Any] = {"grid": np.array([g.x0, g.y0, g.cx, g.cy, g.nx, g.ny], float),
                "flight_box": np.array([sc.flight_box.x0, sc.flight_box.x1, sc.flight_box.y0, sc.flight_box.y1])}
        if sc.vfield is not None:
            gg = sc.vfield.ground
            data["ground"] = np.array([gg.x0, gg.y0, gg.cx, gg.cy, gg.nx, gg.ny], float)
            data["phi0"] = sc.vfield.phi0.astype(np.float32)
        np.savez_compressed(self.dir / "field.npz", **data)

    def planned(self, plan: Choice) -> None:
        """The flight's plan: plan.json (every candidate's figures) and a plan event."""
        (self.dir / "plan.json").write_text(json.dumps(plan.summary(), indent=2))
        self.event("plan", chosen=plan.label, t_target_s=plan.t_target, wall_s=round(plan.wall_s, 2))

    def event(self, kind: str, t: float | None = None, **fields: object) -> None:
        rec = {"wall": time.time(), "event": kind}
        if t is not None:
            rec["t"] = t
        rec.update(fields)
        self._log.write(json.dumps(rec, default=float) + "\n")
        if self.on_event is not None:
            self.on_event(rec)

    def record(self, rec: TickRecord, z: np.ndarray | None = None, sent: np.ndarray | None = None) -> None:
        """One tick's row in timeseries.csv and controller.csv, and its psi snapshot when one is due. ``sent``:
        the velocity each vehicle was sent (N, 2; NaN: none), a flight's commands against what it flew; by
        default the command itself (a simulation flies it as it is)."""
        t, p, v, cmd = rec.t, rec.p, rec.v, rec.cmd
        row = [f"{t:.3f}", f"{rec.J:.6g}", f"{rec.j_near[0]:.6g}"]
        for i in range(self.n):
            row += [f"{p[i, 0]:.4f}", f"{p[i, 1]:.4f}", f"{v[i, 0]:.4f}", f"{v[i, 1]:.4f}"]
        if self.altitude:
            row += [f"{zi:.3f}" for zi in (z if z is not None else np.full(self.n, np.nan))]
        self._ts.writerow(row)
        speed = np.hypot(v[:, 0], v[:, 1])
        u = cmd.u if sent is None else sent
        self._ctl.writerow([f"{t:.3f}"] + [f"{x:.6g}" for arr in (cmd.I, cmd.h, cmd.slack, speed, rec.j_near)
                                           for x in arr] + [int(cmd.solved)]
                           + ["" if not math.isfinite(x) else f"{x:.4f}" for x in u.ravel()])
        self.summary.tick(t, rec.J, p, v)
        self.qp_failures += not cmd.solved
        if self.camera is not None and self.virtual_camera:
            z_c = self.sc.mission.fleet.z_c
            zz = np.full(self.n, z_c) if z is None else np.asarray(z, float)
            # near z_c (its exposure counts), and no camera of its own
            m = self.sc.mission
            obs = np.isfinite(p[:, 0]) & (exposure(zz, z_c, m.sensing.sigma, lowest_for(m)) > 0) \
                & np.array([i not in self.real_camera for i in range(1, self.n + 1)])
            self.camera.update(t, np.nan_to_num(p), np.nan_to_num(v), zz, obs)
        self._last_t, self._snapped = t, rec.snapshot
        if rec.snapshot:
            self.snapshot(t, self.sc.state.psi)
        now = time.perf_counter()
        if now - self._last_flush >= FLUSH_S:
            self.flush()
            self._last_flush = now
        if t - self._last_latest >= LATEST_S:
            self.save_latest(t)

    def save_latest(self, t: float) -> None:
        """The resume state (psi and the mission time), replaced atomically at least every LATEST_S."""
        if self.before_latest is not None:
            self.before_latest()
        tmp = self.dir / "psi" / "latest.tmp.npy"
        np.save(tmp, self.sc.state.psi.reshape(self.sc.grid.shape))
        tmp.replace(self.dir / "psi" / "latest.npy")
        (self.dir / "psi" / "latest.json.tmp").write_text(json.dumps({"t": t, "J": self.sc.state.J,
                                                                             "sortie": self.sortie}))
        (self.dir / "psi" / "latest.json.tmp").replace(self.dir / "psi" / "latest.json")
        self._last_latest = t

    def snapshot(self, t: float, psi: np.ndarray) -> None:
        np.save(self.dir / "psi" / f"psi_{self._snap:06d}.npy", psi.reshape(self.sc.grid.shape).astype(np.float32))
        self._idx.writerow([self._snap, f"{t:.3f}", f"{float(psi.sum()):.6g}"])
        self._idx_f.flush()
        self._snap += 1

    def flush(self) -> None:
        for f in (self._ts_f, self._ctl_f):
            f.flush()
        self.write_summary()

    def write_summary(self, **extra: object) -> dict:
        comp = self.sc.compression
        s = self.summary.as_dict()
        s.update(dropped_mass=comp.dropped, dropped_fraction=comp.dropped_fraction, mass_total=comp.total,
                 qp_failures=self.qp_failures, drones=self.n, grid=list(self.sc.grid.shape),
                 gamma_used=self.sc.controller.gamma(self.sc.state),
                 plan=self.sc.plan.label if self.sc.plan is not None else "aacc",
                 flight_box=[self.sc.flight_box.x0, self.sc.flight_box.x1, self.sc.flight_box.y0,
                             self.sc.flight_box.y1],
                 wall_s=time.perf_counter() - self._started)
        s.update(extra)
        tmp = self.dir / "summary.json.tmp"
        tmp.write_text(json.dumps(s, indent=2))
        tmp.replace(self.dir / "summary.json")
        return s

    def capture(self, vehicle: int, index: int, t: float, lat: float, lon: float, alt: float, yaw_deg: float,
                pitch_deg: float, roll_deg: float, file: str) -> None:
        """A photo the vehicle's camera reported (CAMERA_IMAGE_CAPTURED): its pose goes into images.csv."""
        x, y, z = self.frame.to_field(lat, lon, alt)
        self.real_camera.add(vehicle)
        self.captures.append(((vehicle, index, t, float(x), float(y), float(z), yaw_deg, pitch_deg, roll_deg),
                              file, (lat, lon, alt)))

    def _photos(self) -> dict:
        """images.csv, geo.txt and the coverage quality, when the mission has a camera."""
        if self.camera is None:
            return {}
        rows = self.earlier + [(r, virtual_name(r[0], r[1]), None) for r in self.camera.rows] + self.captures
        rows.sort(key=lambda e: (e[0][0], e[0][2]))
        ph = Photos.from_rows([r for r, _, _ in rows])
        lat, lon, alt = self.frame.to_geodetic(ph.x, ph.y, ph.z) if len(ph) else ([], [], [])
        geo = [g if g is not None else (float(a), float(b), float(c))
               for (_r, _f, g), a, b, c in zip(rows, np.atleast_1d(lat), np.atleast_1d(lon), np.atleast_1d(alt))]
        write_images(self.dir, ph, [f for _, f, _ in rows], geo)
        q = quality(self.dir)
        return {"photos": len(ph), "photos_virtual": len(self.camera.rows), "photos_captured": len(self.captures),
                "coverage_quality": {k: q[k] for k in QUALITY_KEYS}}

    def close(self, **extra: object) -> dict:
        """The run's last files: the final psi, images.csv and the coverage quality, summary.json, the end event.

        Safe in a worker thread (`Manager.run` finishes there, so that the 1-2 s of figures do not stall
        the event loop that other links, the web view or another bridge in the process still use)."""
        with _CLOSING:
            return self._close(**extra)

    def _close(self, **extra: object) -> dict:
        if self._last_t is not None:
            self.save_latest(self._last_t)     # the next sortie (fly --continue) starts from the last tick
            if not self._snapped:              # the final psi is always on disk
                self.snapshot(self._last_t, self.sc.state.psi)
        photos = self._photos()
        s = self.write_summary(**extra, **photos)
        self.event("end", t=s["t_final"], J_final_fraction=s["J_final_fraction"],
                   **{k: v for k, v in photos.items() if k.startswith("photos")})
        for f in (self._ts_f, self._ctl_f, self._idx_f, self._log):
            f.close()
        return s

    @property
    def closed(self) -> bool:
        return self._log.closed

    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        if not self.closed:
            if exc[0] is not None:
                self.event("error", message=repr(exc[1]))
            self.close(completed=exc[0] is None)
