"""How the coverage tick scales: with the fleet size N (the `large` field, 1 km x 1 km at 0.75 m cells) and with
the cells in each drone's reach (ifac2022, N = 3, finer drone grids). One JSON object on stdout.

    python tests/bench/scaling.py
"""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from fleet_bridge.bench import bench_mission, fresh, stdout_to_stderr, time_ticks
from mission.coverage.controller import CoverageController
from mission.coverage.importance import ImportanceState
from mission.coverage.nominal import CentroidNominal
from mission.sources import scenario_for

TICKS = 300


def lattice(n: int, size: float = 1000.0) -> list[list[float]]:
    """n start positions on a near-square lattice over the field, well apart."""
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    xs, ys = np.meshgrid(np.linspace(50, size - 50, cols), np.linspace(50, size - 50, rows))
    return np.stack([xs.ravel(), ys.ravel()], axis=1)[:n].round(2).tolist()


def with_fleet(sc, n: int):
    """The same field and psi0 flown by n drones (the compression is not redone)."""
    m = sc.mission.model_copy(update={"fleet": sc.mission.fleet.model_copy(update={"start": lattice(n)})})
    nominal = CentroidNominal(sc.grid, m.controller.nominal_max) if m.controller.nominal == "centroid" else None
    ctrl = CoverageController(m.controller, m.sensing, m.fleet.u_max, sc.flight_box, n, nominal)
    state = ImportanceState(sc.grid, sc.compression.psi0, m.sensing.delta, m.importance.update)
    return dataclasses.replace(sc, mission=m, controller=ctrl, state=state)


def figures(tk: np.ndarray) -> dict:
    return {"tick_ms_median": round(float(np.median(tk)), 4), "tick_ms_p99": round(float(np.percentile(tk, 99)), 4)}


def main() -> dict:
    out: dict = {"bench": "tick scaling", "ticks": TICKS, "by_drones": [], "by_reach": []}
    with stdout_to_stderr():
        large = scenario_for(bench_mission("large"))
        for n in (3, 10, 50, 100):
            tk = time_ticks(with_fleet(large, n), TICKS)
            out["by_drones"].append({"drones": n, "cells": large.grid.size, "cells_in_reach": large.stencil.size,
                                     **figures(tk)})
        base = bench_mission("ifac2022")
        for cell in (0.75, 0.5, 0.35):
            m = base.model_copy(update={"grid": base.grid.model_copy(update={"cell": (cell, cell)})})
            sc = scenario_for(m)
            tk = time_ticks(fresh(sc), 1000)
            out["by_reach"].append({"drones": 3, "cell_m": cell, "cells": sc.grid.size,
                                    "cells_in_reach": sc.stencil.size, **figures(tk)})
    return out


if __name__ == "__main__":
    print(json.dumps(main()))
