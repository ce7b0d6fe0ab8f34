"""Auto gamma against a plain survey, and the compare command."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from mission.config import load_mission
from mission.grid import Box
from mission.survey import SurveyPlanner, lanes
from sim.simulator import Trace, simulate
from sim.sources import scenario_for


def t10(m, survey_spacing=None):
    sc = scenario_for(m)
    if survey_spacing is not None:
        sc = dataclasses.replace(sc, planner=SurveyPlanner(sc.flight_box, m.fleet.n, m.fleet.u_max, survey_spacing,
                                                              m.sensing.sigma, m.sensing.delta))
    tr = Trace()
    simulate(sc, [tr])
    a = tr.arrays()
    J = a["J"] / a["J"][0]
    assert np.all(np.diff(J) <= 1e-12) and np.isfinite(J).all()
    return float(a["t"][np.argmax(J <= 0.1)]) if (J <= 0.1).any() else np.inf


def test_lanes_split_the_box_into_strips():
    paths = lanes(Box(0, 12, 0, 20), 3, 2.0)
    assert len(paths) == 3
    xs = [sorted(set(np.round(p[:, 0], 6))) for p in paths]
    assert xs[0] == [1.0, 3.0] and xs[2] == [9.0, 11.0]        # 2 lanes of 2 m in each 4 m strip
    assert all(set(p[:, 1]) == {0.0, 20.0} for p in paths)       # along y, end to end


@pytest.mark.parametrize("size", [(20.0, 30.0), (40.0, 50.0)])
@pytest.mark.parametrize("n", [1, 3, 6])
def test_auto_gamma_beats_the_best_survey(size, n):
    start = [[2.0 + 1.5 * i, 1.0] for i in range(n)]
    base = {"field": {"x": [0.0, size[0]], "y": [0.0, size[1]]}, "fleet": {"start": start},
            "run": {"duration": 900.0, "end_fraction": 0.1}, "importance": {"seed": n}}
    auto = load_mission(preset="orchard", overrides=base)
    assert auto.controller.gamma == "auto"
    t_auto = t10(auto)
    sigma = auto.sensing.sigma
    best = min(t10(auto, k * sigma) for k in (0.5, 1.0, 2.0, 4.0))
    assert t_auto < best, (t_auto, best)


def test_compare_writes_curves_and_table(tmp_path):
    m = tmp_path / "m.toml"
    m.write_text('preset = "ifac2022"\n[field]\nx = [0.0, 16.0]\ny = [0.0, 20.0]\n'
                 '[fleet]\nstart = [[2.0, 1.0], [5.0, 1.0]]\n')
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "compare", "--mission", str(m), "--duration", "60",
                        "--out", str(tmp_path / "cmp")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    names = [row["planner"] for row in rows]
    assert names[:2] == ["aacc gamma=5000.0", "aacc gamma=auto"] and sum(n.startswith("survey") for n in names) == 4
    assert all(row["J_60s"] is not None and 0 <= row["J_60s"] <= 1 and row["distance_m"] > 0 for row in rows)
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 10_000
    assert "| aacc gamma=auto |" in r.stdout
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "simulate", "--mission", str(m), "--planner",
                        "survey", "--lane-spacing", "1.5", "--duration", "30", "--quiet", "--out", str(tmp_path / "s")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
