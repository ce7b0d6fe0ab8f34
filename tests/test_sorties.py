"""Sorties: the coverage a battery flies, the mission split to fit, and `fly --continue` with fresh batteries."""
import csv
import json

import numpy as np
import pytest

from fleet_bridge.flight import FlyRequest, fly, start_homes
from fleet_bridge.link import LinkError
from fleet_bridge.memory_link import MemoryFleet
from mission.config import FlightConfig
from mission.plans.sorties import overhead_s, plan

from .test_bridge import events, read_ts
from .test_manager import small_mission


def test_a_plan_splits_the_coverage_by_the_weakest_battery():
    over = overhead_s(10.0, 1.5, 0.7)
    assert over == pytest.approx(5 + 10 / 1.5 + 10 / 0.7 + 5)
    p = plan(240.0, {1: 300.0, 2: 150.0 + over, 3: 400.0}, over)
    assert p.weakest == 2 and p.per_sortie_s == pytest.approx(150.0) and p.sorties == 2
    assert "2 sortie(s) of up to 150 s" in p.describe()
    assert plan(240.0, {1: 240.0 + over}, over).sorties == 1           # exactly fits: one
    assert plan(240.0, {1: over - 1.0}, over).sorties == 0            # cannot even take off and land
    assert "less than" in plan(240.0, {1: over - 1.0}, over).describe()
    assert plan(240.0, {}, over) is None


def _mission(battery_minutes: float):
    m = small_mission()
    return m.model_copy(update={"fleet": m.fleet.model_copy(update={"battery_minutes": battery_minutes})})


async def _sortie(m, out, settings, **kw):
    async with MemoryFleet(start_homes(m)) as fleet:        # a new fleet: every battery full
        s = await fly(FlyRequest(m, [], out, "memory", settings=settings, accept_risk=True, **kw), links=fleet.links())
        return s, fleet


@pytest.mark.looptime
async def test_two_sorties_cover_the_mission_with_a_battery_swap_between(tmp_path):
    """1.4 min batteries, 20 % reserve: 67 s of flight, 31 s of it take-off and landing, so 36 s of coverage per
    sortie and two sorties for 60 s. The second goes on from the first's psi and mission time."""
    m = _mission(1.4)
    settings = FlightConfig(end_fraction=0.0, time_limit=60.0)
    s1, fleet1 = await _sortie(m, tmp_path, settings)
    ev1 = events(tmp_path)
    rows = {r["check"]: r for r in next(e for e in ev1 if e["event"] == "preflight")["report"]}
    assert rows["sorties"]["ok"] and "2 sortie(s) of up to 36 s" in rows["sorties"]["detail"]
    end = next(e for e in ev1 if e["event"] == "sortie_end")
    assert end["sortie"] == 1 and end["sorties"] == 2 and 35.5 <= end["t"] <= 36.5
    assert s1["outcome"] == "sortie_done" and s1["completed"] is False and s1["sortie"] == 1
    assert s1["sorties_planned"] == 2
    for v in fleet1.vehicles:                    # everyone down, above the reserve
        assert v.model.landed and not v.model.armed and v.model.battery > settings.battery_home
    _, a1 = read_ts(tmp_path)
    latest = json.loads((tmp_path / "psi" / "latest.json").read_text())
    assert latest["sortie"] == 1

    s2, fleet2 = await _sortie(m, tmp_path, settings, resume=True, next_sortie=True)
    ev2 = events(tmp_path)[len(ev1):]
    start = next(e for e in ev2 if e["event"] == "sortie_start")
    assert start["sortie"] == 2 and start["t"] == pytest.approx(latest["t"])
    assert start["J"] == pytest.approx(latest["J"])           # the same psi
    kinds = [e["event"] for e in ev2]
    assert "arming" in kinds and "takeoff" in kinds and "time_limit" in kinds and "sortie_end" not in kinds
    assert s2["outcome"] == "completed" and s2["sortie"] == 2 and s2["sorties_planned"] == 2
    _, a = read_ts(tmp_path)
    second = a[len(a1):]
    assert second[0, 0] >= a1[-1, 0] and second[-1, 0] == pytest.approx(60.0, abs=0.2)   # mission time goes on
    assert second[0, 1] <= a1[-1, 1] * (1 + 1e-5) and second[-1, 1] < second[0, 1]    # J goes on falling
    assert all(v.model.landed and not v.model.armed for v in fleet2.vehicles)
    photos = list(csv.DictReader((tmp_path / "images.csv").read_text().splitlines()))
    names = [p["file"] for p in photos]
    t = np.array([float(p["t"]) for p in photos])
    assert len(set(names)) == len(names) and t.min() < 36.0 < t.max()    # both sorties' photos, none renamed
    with pytest.raises(LinkError, match="nothing to continue"):
        await _sortie(m, tmp_path, settings, resume=True, next_sortie=True)


@pytest.mark.looptime
async def test_a_battery_too_small_for_one_sortie_is_refused(tmp_path):
    from fleet_bridge.manager import PreflightError
    with pytest.raises(PreflightError, match="sorties: vehicle 1's battery flies"):
        await _sortie(_mission(0.5), tmp_path, FlightConfig(end_fraction=0.0, time_limit=60.0))


@pytest.mark.looptime
async def test_a_battery_that_holds_the_mission_flies_one_sortie(tmp_path):
    s, _ = await _sortie(_mission(20.0), tmp_path, FlightConfig(end_fraction=0.0, time_limit=30.0))
    assert s["outcome"] == "completed" and s["sorties_planned"] == 1
    assert "sortie_end" not in [e["event"] for e in events(tmp_path)]
