"""`fleet-bridge bench`: controller tick, compression and whole-mission timings as one JSON object."""
from __future__ import annotations

import contextlib
import dataclasses
import gc
import os
import sys
import time
import tracemalloc
from collections.abc import Iterator

import numpy as np

from mission.config import Mission, load_mission
from mission.coverage.importance import ImportanceState
from mission.coverage.viewpoints import VirtualField
from mission.errors import InputError
from mission.scenario import Scenario, angle_bins, build
from mission.sources import synthetic_map
from sim.simulator import simulate

SCENARIOS = ("ifac2022", "large")


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Native code (CVXOPT's, numba's) may print on file descriptor 1: send it to stderr meanwhile,
    so that a benchmark's stdout carries only its JSON."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def bench_mission(name: str) -> Mission:
    if name == "ifac2022":
        return load_mission(preset="ifac2022")
    if name == "large":
        # N = 50 over 1 km x 1 km, 0.75 m drone cells (about 1.8 M cells), drones on a 10 x 5 lattice
        xs, ys = np.meshgrid(np.linspace(50, 950, 10), np.linspace(100, 900, 5))
        start = np.stack([xs.ravel(), ys.ravel()], axis=1).round(2).tolist()
        return load_mission(preset="ifac2022", overrides={
            "name": "large", "field": {"x": [0.0, 1000.0], "y": [0.0, 1000.0]},
            "fleet": {"start": start}, "grid": {"cell": [0.75, 0.75]},
            "virtual_field": {"ground_cell": 0.75}})
    raise InputError(f"scenario {name!r}: allowed {SCENARIOS}")


def fresh(sc: Scenario) -> Scenario:
    """The same scenario with psi back at psi0 (the compression is not redone)."""
    m = sc.mission
    return dataclasses.replace(sc, state=ImportanceState(sc.grid, sc.compression.psi0, m.sensing.delta,
                                                         m.importance.update))


def time_ticks(sc: Scenario, ticks: int) -> np.ndarray:
    """Wall time of each coverage step (psi update + neighbourhoods + all QPs), ms."""
    p = sc.start.copy()
    dt = sc.mission.run.dt
    step = sc.step()
    out = np.empty(ticks)
    for k in range(ticks):
        t0 = time.perf_counter()
        rec = step(k * dt, dt, p, np.zeros_like(p))
        out[k] = (time.perf_counter() - t0) * 1e3
        p = p + rec.cmd.u * dt
    return out


def time_reference(sc: Scenario, ticks: int) -> np.ndarray:
    """Wall time of each tick of the straightforward method (sim.reference) on the same grid, ms: one dense
    pass over every cell (Voronoi owner, sensing, I, g, drift and the decay's max l), one CVXOPT QP per drone."""
    from sim.reference import dense_terms, reference_command

    X = sc.grid.centres()
    p = sc.start.copy()
    dt = sc.mission.run.dt
    out = np.empty(ticks)
    for k in range(ticks):
        t0 = time.perf_counter()
        terms = dense_terms(p, X, sc.state.psi, sc.mission.sensing.sigma, sc.mission.sensing.delta)
        u, _ = reference_command(sc.controller, p, sc.state, X, terms=terms)
        sc.state.psi *= np.exp(-sc.mission.sensing.delta * terms[3] * dt)
        out[k] = (time.perf_counter() - t0) * 1e3
        p = p + u * dt
    return out


def time_compression(sc: Scenario) -> tuple[float, float, int]:
    vf = sc.vfield
    assert vf is not None, "the compression benchmark needs a priority-map scenario"
    fresh = VirtualField(vf.ground, vf.phi0, angle_bins(sc.mission), vf.z_c, vf.target_z)
    gc.collect()
    tracemalloc.start()
    t0 = time.perf_counter()
    fresh.compress(sc.grid)
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return dt, peak / 2 ** 20, fresh.size


def run(name: str, ticks: int = 2000, reference_ticks: int = 40) -> dict:
    m = bench_mission(name)
    t0 = time.perf_counter()        # the input: the synthetic orchard's priority map (as reading a raster)
    pm = synthetic_map(m)
    input_s = time.perf_counter() - t0
    t0 = time.perf_counter()        # the mission: compression, grids, neighbourhood stencil, controller
    sc = build(m, priority=pm)
    build_s = time.perf_counter() - t0
    gc.collect()
    tracemalloc.start()             # again, traced (slower): the memory the build itself takes at its peak
    build(m, priority=pm)
    build_peak_mb = tracemalloc.get_traced_memory()[1] / 2 ** 20
    tracemalloc.stop()
    comp_s, comp_mb, m_cells = time_compression(sc)
    res = {"scenario": name, "drones": m.fleet.n, "cells": sc.grid.size, "virtual_cells": m_cells,
           "input_s": round(input_s, 3), "build_s": round(build_s, 3), "build_peak_mb": round(build_peak_mb, 1),
           "compression_s": round(comp_s, 3), "compression_peak_mb": round(comp_mb, 1)}
    ticks = ticks if name == "ifac2022" else 400
    tk = time_ticks(fresh(sc), ticks)
    res.update(tick_ms_median=round(float(np.median(tk)), 4), tick_ms_p99=round(float(np.percentile(tk, 99)), 4),
               ticks_timed=ticks)
    sc2 = fresh(sc)
    t0 = time.perf_counter()
    n = simulate(sc2, [], duration=m.run.duration)
    res.update(sim_wall_s=round(time.perf_counter() - t0, 3), sim_ticks=n, sim_duration_s=m.run.duration,
               sim_J_final_fraction=round(sc2.state.J / sc2.state.J0, 4))
    if name == "ifac2022":
        try:
            ref = time_reference(fresh(sc), reference_ticks)
            res.update(reference_tick_ms_median=round(float(np.median(ref)), 3),
                       speedup_vs_reference=round(float(np.median(ref) / np.median(tk)), 1),
                       reference="sim/reference.py: every cell's distance to every drone, Voronoi owner by argmin, "
                                 "sensing summed per owner (numpy), one CVXOPT QP per drone in (u, w) as the "
                                 "authors solved it", reference_grid=list(sc.grid.shape))
        except ImportError:
            res.update(reference_tick_ms_median=None, reference_note="cvxopt not installed")
    return res
