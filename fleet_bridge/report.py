"""The paper's figures drawn from a run directory (simulated, flown or replayed alike)."""
from __future__ import annotations

import csv
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.patches import Circle

from mission.config import Mission, parse_mission
from mission.coverage.grid import Grid
from mission.coverage.viewpoints import VirtualField
from mission.scenario import angle_bins

from .rundir import RunDirError, read_timeseries

CHECKPOINTS = [(10, 20, 0), (10, 40, 0), (21, 30, 0), (28, 60, 0), (46, 80, 0), (49, 10, 0)]


@dataclass
class Run:
    dir: Path
    mission: Mission
    ts: dict[str, np.ndarray]
    grid: Grid
    snap_t: np.ndarray
    snap_files: list[Path]
    psi0: np.ndarray
    vfield: VirtualField | None

    @property
    def n(self) -> int:
        return self.mission.fleet.n

    def positions(self) -> np.ndarray:
        return np.stack([np.stack([self.ts[f"x{i}"], self.ts[f"y{i}"]], axis=1) for i in range(1, self.n + 1)], 1)

    def speeds(self) -> np.ndarray:
        return np.stack([np.hypot(self.ts[f"vx{i}"], self.ts[f"vy{i}"]) for i in range(1, self.n + 1)], 1)

    def psi(self, k: int) -> np.ndarray:
        return np.load(self.snap_files[k]).astype(float)


def _grid(a: Any) -> Grid:
    return Grid(float(a[0]), float(a[1]), float(a[2]), float(a[3]), int(a[4]), int(a[5]))


def load_run(path: str | Path) -> Run:
    d = Path(path)
    for name in ("mission.toml", "timeseries.csv", "field.npz", "psi/index.csv"):
        if not (d / name).exists():
            raise RunDirError(f"{d}: not a run directory ({name} missing)")
    mission = parse_mission(tomllib.loads((d / "mission.toml").read_text()), str(d / "mission.toml"))
    ts = read_timeseries(d)
    if len(ts["t"]) < 1:
        raise RunDirError(f"{d / 'timeseries.csv'}: no ticks recorded")
    field = np.load(d / "field.npz")
    grid = _grid(field["grid"])
    with open(d / "psi" / "index.csv") as f:
        idx = [r for r in csv.DictReader(f)]
    snap_files = [d / "psi" / f"psi_{int(r['k']):06d}.npy" for r in idx]
    keep = [i for i, p in enumerate(snap_files) if p.exists()]
    vfield = None
    if "ground" in field:
        vfield = VirtualField(_grid(field["ground"]), field["phi0"].astype(float), angle_bins(mission),
                              mission.fleet.z_c, mission.virtual_field.target_z)
    return Run(d, mission, ts, grid, np.array([float(idx[i]["t"]) for i in keep]), [snap_files[i] for i in keep],
               np.load(d / "psi" / "psi0.npy").astype(float), vfield)


def _extent(g: Grid) -> tuple[float, float, float, float]:
    b = g.box
    return (b.x0, b.x1, b.y0, b.y1)


def fig_j(run: Run, out: Path) -> Path:
    t, J = run.ts["t"], run.ts["J"]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(t, J / J[0], color="k")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("J / J0")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(f"{run.mission.name}: J(t), J0 = {J[0]:.4g}")
    fig.tight_layout()
    p = out / "J.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def fig_speed(run: Run, out: Path) -> Path:
    t = run.ts["t"]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t, run.speeds()[:, 0], color="tab:red", lw=0.8, label="|p1'|")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("speed of drone 1 [m/s]", color="tab:red")
    ax2 = ax.twinx()
    ax2.plot(t, run.ts["J_near"], color="k", lw=0.8, label="J_near")
    ax2.set_ylabel("J_near (within 2 sigma of drone 1)")
    ax.set_title("speed of drone 1 and J_near")
    fig.tight_layout()
    p = out / "speed_jnear.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def _pick(n: int, k: int) -> list[int]:
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()))


def _draw_psi(ax: Any, run: Run, k: int, vmax: float, pos: np.ndarray) -> Any:
    g = run.grid
    im = ax.imshow(run.psi(k).T, origin="lower", extent=_extent(g), vmin=0, vmax=vmax, cmap="viridis")
    ti = int(np.argmin(np.abs(run.ts["t"] - run.snap_t[k])))
    sigma = run.mission.sensing.sigma
    for i in range(run.n):
        x, y = pos[ti, i]
        ax.plot(pos[max(0, ti - 200):ti + 1, i, 0], pos[max(0, ti - 200):ti + 1, i, 1], color="w", lw=0.5, alpha=0.6)
        ax.add_patch(Circle((x, y), 2 * sigma, fill=False, color="r", lw=1.0))
    ax.set_title(f"t = {run.snap_t[k]:.0f} s", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    return im


def fig_snapshots(run: Run, out: Path, count: int = 6) -> Path:
    ks = _pick(len(run.snap_files), count)
    vmax = float(run.psi0.max())
    pos = run.positions()
    fig, axes = plt.subplots(1, len(ks), figsize=(2.2 * len(ks), 3.8), squeeze=False)
    for ax, k in zip(axes[0], ks):
        im = _draw_psi(ax, run, k, vmax, pos)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="psi")
    fig.suptitle("psi with the drones (red: 2 sigma)")
    p = out / "psi_snapshots.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def fig_polar(run: Run, out: Path, times: int = 4) -> Path | None:
    """phi over (theta_h, theta_v) at the paper's checkpoints, reconstructed on demand from psi."""
    if run.vfield is None:
        return None
    vf = run.vfield
    # the paper's checkpoints that fall in a ground cell of this field (a 20 m field holds few, on its edge none)
    pts = [c for c in CHECKPOINTS if bool(vf.ground.cell_of(np.array([c[0]]), np.array([c[1]]))[2][0])]
    if not pts:
        return None
    ks = _pick(len(run.snap_files), times)
    bins = vf.bins
    th_edges = np.linspace(-math.pi, math.pi, bins.n_azimuth + 1)
    r_edges = np.degrees(math.pi / 2 - bins.elevation_top + np.arange(bins.n_elevation + 1) * bins.elevation_step)
    fig, axes = plt.subplots(len(ks), len(pts), subplot_kw={"projection": "polar"},
                             figsize=(1.9 * len(pts), 2.0 * len(ks) + 0.6), squeeze=False)
    P = np.array(pts, float)
    phi0 = vf.phi(P, run.grid, run.psi0.ravel(), run.psi0.ravel())
    scale = np.maximum(phi0.max(axis=(1, 2)), 1e-12)[:, None, None]
    for row, k in enumerate(ks):
        phi = vf.phi(P, run.grid, run.psi0.ravel(), run.psi(k).ravel()) / scale
        for col in range(len(pts)):
            ax = axes[row, col]
            mesh = ax.pcolormesh(th_edges, r_edges, phi[col].T, vmin=0, vmax=1, cmap="viridis", shading="flat")
            ax.set_yticklabels([])
            ax.set_xticklabels([])
            ax.grid(False)
            if row == 0:
                ax.set_title(f"[{pts[col][0]}, {pts[col][1]}, {pts[col][2]}]", fontsize=8)
            if col == 0:
                ax.set_ylabel(f"t = {run.snap_t[k]:.0f} s", labelpad=18, fontsize=8)
    fig.suptitle("phi / phi(0) over the viewing angles (theta_h: angle, 90 deg - theta_v: radius)", fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    cax = fig.add_axes((0.3, 0.03, 0.4, 0.015))
    fig.colorbar(mesh, cax=cax, orientation="horizontal")
    p = out / "phi_polar.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def animation(run: Run, out: Path, frames: int = 60) -> Path:
    ks = _pick(len(run.snap_files), frames)
    vmax = float(run.psi0.max())
    pos = run.positions()
    fig, ax = plt.subplots(figsize=(3.6, 5))

    def draw(j: int) -> None:
        ax.clear()
        _draw_psi(ax, run, ks[j], vmax, pos)

    anim = FuncAnimation(fig, draw, frames=len(ks))
    p = out / "psi.gif"
    anim.save(p, writer=PillowWriter(fps=8), dpi=70)
    plt.close(fig)
    return p


def report(path: str | Path) -> list[Path]:
    run = load_run(path)
    out = run.dir / "figures"
    out.mkdir(exist_ok=True)
    made = [fig_j(run, out), fig_speed(run, out)]
    if run.snap_files:
        made.append(fig_snapshots(run, out))
        polar = fig_polar(run, out)
        if polar:
            made.append(polar)
        made.append(animation(run, out))
    return made
