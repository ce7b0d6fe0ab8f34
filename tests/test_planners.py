"""The survey baseline (over the field, lanes clipped to it, crosshatch) and the compare command.

Whether the recommended planner beats the best survey is measured in tests/bench/efficiency.py (a
benchmark, not a timed assert); these tests pin what makes that baseline fair.
"""
import json
import subprocess
import sys

import numpy as np

from fleet_bridge.compare import planner_scenario
from mission.config import load_mission
from mission.coverage.grid import Box, Grid
from mission.plans.survey import Footprint, lanes, survey_paths
from sim.simulator import Trace, simulate


def test_lanes_split_the_box_into_strips():
    paths = lanes(Box(0, 12, 0, 20), 3, 2.0)
    assert len(paths) == 3
    xs = [sorted(set(np.round(p[:, 0], 6))) for p in paths]
    assert xs[0] == [1.0, 3.0] and xs[2] == [9.0, 11.0]        # 2 lanes of 2 m in each 4 m strip
    assert all(set(p[:, 1]) == {0.0, 20.0} for p in paths)       # along y, end to end


def test_lanes_follow_the_field_not_the_box():
    # a triangle: valid where y <= 20 - 2 x on a 10 x 20 m ground grid of 0.5 m
    g = Grid(0.0, 0.0, 0.5, 0.5, 20, 40)
    X, Y = np.meshgrid(g.x0 + (np.arange(20) + 0.5) * 0.5, g.y0 + (np.arange(40) + 0.5) * 0.5, indexing="ij")
    fp = Footprint(g, Y <= 20 - 2 * X)
    (path,) = lanes(Box(0, 10, 0, 20), 1, 2.0, footprint=fp)
    for x, y in path:
        assert y <= 20 - 2 * (x - 1.0) + 0.5 + 1e-9            # no lane end beyond the field (half a lane, a cell)
    assert path[:, 1].max() >= 19.0 and path[-2:, 1].max() < 6.0   # the first lane long, the far one short
    assert all(abs(a - b) > 1 for a, b in zip(path[1::2, 1], path[::2, 1]))   # every lane flies a length


def test_lanes_skip_where_there_is_no_field():
    g = Grid(0.0, 0.0, 1.0, 1.0, 12, 10)
    valid = np.zeros((12, 10), bool)
    valid[:4] = True                                             # only x in [0, 4] has importance
    (path,) = lanes(Box(0, 12, 0, 10), 1, 2.0, footprint=Footprint(g, valid))
    assert sorted(set(path[:, 0])) == [1.0, 3.0]


def test_crosshatch_flies_both_directions():
    (lanes_y,) = survey_paths(Box(0, 10, 0, 10), 1, 2.5)
    (cross,) = survey_paths(Box(0, 10, 0, 10), 1, 2.5, "crosshatch")
    assert len(cross) == 2 * len(lanes_y)
    second = cross[len(lanes_y):]
    assert len(set(np.round(second[:, 1], 6))) == 4 and set(np.round(second[:, 0], 6)) == {0.0, 10.0}


def test_survey_flies_the_field_at_the_speed_limit():
    m = load_mission(preset="orchard", overrides={"field": {"x": [0.0, 20.0], "y": [0.0, 30.0]},
                                                  "fleet": {"start": [[2.0, 1.0], [6.0, 1.0]]},
                                                  "run": {"duration": 120.0}})
    sc = planner_scenario(m, "survey", spacing=2.0)
    tr = Trace()
    simulate(sc, [tr])
    a = tr.arrays()
    speed = np.hypot(a["v"][..., 0], a["v"][..., 1])
    assert speed.max() <= m.fleet.u_max + 1e-9 and np.median(speed[speed > 0.1]) > 0.95 * m.fleet.u_max
    inside = (a["p"][..., 0] >= -1e-6) & (a["p"][..., 0] <= 20 + 1e-6) & (a["p"][..., 1] <= 30 + 1e-6)
    assert inside[20:].all()                                      # over the field, not the padded flight box
    assert sc.controller.plan is not None and sc.controller.plan.done() and a["J"][-1] < 0.5 * a["J"][0]
    assert np.all(a["v"][-20:] == 0)                              # a survey holds at its end


def test_compare_sweeps_the_spacing_and_marks_the_best(tmp_path):
    m = tmp_path / "m.toml"
    m.write_text('preset = "ifac2022"\n[field]\nx = [0.0, 16.0]\ny = [0.0, 20.0]\n'
                 '[fleet]\nstart = [[2.0, 1.0], [5.0, 1.0]]\n')
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "compare", "--mission", str(m), "--duration", "60",
                        "--out", str(tmp_path / "cmp")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    names = [row["planner"] for row in rows]
    assert names[0].startswith("auto (plan: ") and names[1:3] == ["aacc gamma=5000.0", "aacc gamma=auto"]
    spacings = [float(n.split()[2]) for n in names if n.startswith("survey ")]
    assert len(spacings) >= 4 and min(spacings) >= 1.0 and max(spacings) <= 3.5     # sigma = 1
    assert sum(n.startswith("crosshatch ") for n in names) >= 4
    for kind in ("survey ", "crosshatch "):
        mine = [row for row in rows if row["planner"].startswith(kind)]
        best = [row for row in mine if row["best_of_sweep"]]
        assert len(best) == 1

        def key(row):
            return (row["t_10pct"] if row["t_10pct"] is not None else np.inf, row["J_final"])
        assert key(best[0]) == min(key(row) for row in mine)
        assert key(rows[0]) <= key(best[0])                     # the planned flight is at or ahead of it
    assert all(row["J_60s"] is not None and 0 <= row["J_60s"] <= 1 and row["distance_m"] > 0 for row in rows)
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000
    assert "| aacc gamma=auto |" in r.stdout and "**(best)**" in r.stdout
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "simulate", "--mission", str(m), "--planner",
                        "crosshatch", "--lane-spacing", "1.5", "--duration", "30", "--quiet", "--out",
                        str(tmp_path / "s")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
