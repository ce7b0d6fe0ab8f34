"""A plan made once (fleet-bridge plan) and flown later (fly --plan): read back as made, refused when made for
another mission (naming what changed), flown without planning again; each vehicle's QGroundControl plan."""
import json
import subprocess
import sys

import pytest

from fleet_bridge import planfile
from fleet_bridge.flight import FlyRequest, fly, plan_for_flight, start_homes
from fleet_bridge.memory_link import MemoryFleet
from mission.config import load_mission
from mission.errors import InputError
from mission.sources import scenario_for

from .test_bridge import events
from .test_planning import SMALL, mission

VELOCITY = {"flight": {"setpoint": "velocity"}}     # the plan is made for velocity setpoints (the default)


def vmission(**over):
    return mission(**VELOCITY, **over)


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The small orchard planned for a flight, written as fleet-bridge plan writes it."""
    out = tmp_path_factory.mktemp("plan")
    m = vmission()
    sc = scenario_for(m)
    choice = plan_for_flight(sc, m.flight)
    assert choice is not None and choice.plan is not None
    planfile.write(out / "plan.json", choice, sc, m.flight)
    return out / "plan.json", choice


def test_a_plan_reads_back_as_it_was_made(made):
    path, choice = made
    m = vmission()
    back = planfile.read(path, scenario_for(m), m.flight)
    assert back.label == choice.label and back.t_target == pytest.approx(choice.t_target)
    assert back.plan.pattern == choice.plan.pattern and back.plan.then == choice.plan.then
    assert (back.plan.edges, back.plan.area) == (choice.plan.edges, choice.plan.area)
    assert all(abs(a - b).max() < 1e-4 for a, b in zip(back.plan.paths, choice.plan.paths))


@pytest.mark.parametrize(("change", "named"), [
    ({"fleet": {"start": [[4.0, 2.0], [8.0, 2.0], [13.0, 2.0]]}}, "fleet"),
    ({"sensing": {"sigma": 1.2}}, "sensing"),
    ({"field": {"x": [0.0, 26.0], "y": [0.0, 24.0]}}, "field"),
    ({"flight": {"setpoint": "trajectory"}}, "vehicle model"),
    ({"flight": {"setpoint": "velocity", "lookahead": 0.5}}, "vehicle model"),
])
def test_a_stale_plan_is_refused_naming_what_changed(made, change, named):
    path, _ = made
    m = load_mission(preset="orchard", overrides={**SMALL, **VELOCITY, **change})
    flight = m.flight
    with pytest.raises(InputError, match=f"made for another mission: .*{named}.* changed") as e:
        planfile.read(path, scenario_for(m), flight)
    assert str(path) in str(e.value)


def test_a_file_that_is_no_plan_is_refused(tmp_path, made):
    m = vmission()
    sc = scenario_for(m)
    for name, text in (("junk.json", "{not json"), ("list.json", "[1, 2]"), ("old.json", '{"chosen": "aacc"}')):
        (tmp_path / name).write_text(text)
        with pytest.raises(InputError, match=f"--plan {tmp_path / name}: not a"):
            planfile.read(tmp_path / name, sc, m.flight)
    doc = json.loads(made[0].read_text())
    doc["plan"]["paths"] = doc["plan"]["paths"][:1]          # a vehicle's lanes missing
    (tmp_path / "cut.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="lane plan is malformed"):
        planfile.read(tmp_path / "cut.json", sc, m.flight)
    doc = json.loads(made[0].read_text())
    doc["plan"]["area"] = "the sky"                           # a placement the planner does not make
    (tmp_path / "area.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="lane plan is malformed"):
        planfile.read(tmp_path / "area.json", sc, m.flight)
    for key in ("edges", "area"):                             # a plan written before lanes were placed otherwise
        del doc["plan"][key]
    (tmp_path / "older.json").write_text(json.dumps(doc))
    older = planfile.read(tmp_path / "older.json", sc, m.flight).plan
    assert older is not None and (older.edges, older.area) == (False, "field")


@pytest.mark.looptime
async def test_fly_with_a_plan_does_not_plan_again(made, tmp_path, caplog):
    caplog.set_level("INFO", logger="fleet_bridge")
    path, choice = made
    m = vmission()
    async with MemoryFleet(start_homes(m)) as mem:
        s = await fly(FlyRequest(m, [], tmp_path, "memory", settings=m.flight.model_copy(
            update={"end_fraction": 0.1, "time_limit": 150}), plan_file=path, accept_risk=True), links=list(mem.links()))
    said = caplog.text
    assert "planning: screening" not in said and f"plan: {choice.label} (from {path}" in said
    plan = next(e for e in events(tmp_path) if e["event"] == "plan")
    assert plan["chosen"] == choice.label and s["plan"] == choice.label and s["outcome"] == "completed"


def test_the_plan_command_writes_the_plan_and_qgroundcontrol_files(tmp_path):
    mf = tmp_path / "m.toml"
    mf.write_text('preset = "orchard"\n[field]\nx = [0.0, 24.0]\ny = [0.0, 24.0]\n'
                  '[fleet]\nstart = [[4.0, 2.0], [8.0, 2.0], [12.0, 2.0]]\n[run]\nduration = 60.0\n'
                  '[flight]\nsetpoint = "velocity"\n')
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "plan", str(mf), "--out", str(tmp_path / "p")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((tmp_path / "p" / "plan.json").read_text())
    assert set(doc["made_for"]) >= {"field", "fleet", "sensing", "vehicle model"} and doc["plan"] is not None
    qgc = json.loads((tmp_path / "p" / "vehicle_2.plan").read_text())
    items = qgc["mission"]["items"]
    assert qgc["fileType"] == "Plan" and qgc["mission"]["firmwareType"] == 12
    assert items[0]["command"] == 22 and items[1]["command"] == 178 and items[1]["params"][1] == 5.0
    wps = [it for it in items if it["command"] == 16]
    assert len(wps) == len(doc["plan"]["paths"][1]) and all(it["params"][6] == 10.0 for it in wps)
    assert [it["doJumpId"] for it in items] == list(range(1, len(items) + 1))
    lat = [it["params"][4] for it in wps]
    assert all(44.5 < v < 44.7 for v in lat)                        # the orchard preset's origin, not 0
    assert len(qgc["geoFence"]["polygons"][0]["polygon"]) == 4
    # a stale plan is refused before any vehicle is reached: exit 2, one line naming what changed
    mf.write_text(mf.read_text().replace("[12.0, 2.0]", "[13.0, 2.0]"))
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "fly", str(mf), "--plan",
                        str(tmp_path / "p" / "plan.json"), "--vehicle", "udpin://127.0.0.1:9", "--dry-run",
                        "--out", str(tmp_path / "f")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "fleet changed" in r.stderr, r.stderr[-2000:]


@pytest.mark.looptime
async def test_a_preflight_refusal_comes_before_the_planning(tmp_path, caplog):
    """The gate judges the vehicles first: a refusal does not wait for the plan (the orchard's plan takes
    seconds), and the run directory keeps the refused report, no plan."""
    caplog.set_level("INFO", logger="fleet_bridge")
    from fleet_bridge.flight import demo
    from fleet_bridge.manager import PreflightError

    with pytest.raises(PreflightError, match="duplicated: \\[2\\]"):
        await demo(3, tmp_path, "memory", mission=mission(), fleet_options={"sysids": [1, 2, 2]})
    assert "planning: screening" not in caplog.text
    assert not (tmp_path / "plan.json").exists() and "plan" not in [e["event"] for e in events(tmp_path)]
    assert json.loads((tmp_path / "summary.json").read_text())["preflight"]


@pytest.mark.looptime
async def test_a_flight_is_planned_after_its_preflight_with_the_links_open(tmp_path):
    from fleet_bridge.flight import demo

    m = vmission()
    s = await demo(3, tmp_path, "memory", mission=m, settings=m.flight.model_copy(
        update={"end_fraction": 0.1, "time_limit": 150}))
    kinds = [e["event"] for e in events(tmp_path)]
    assert kinds.index("preflight") < kinds.index("plan") < kinds.index("fence") < kinds.index("arming")
    assert s["plan"] != "aacc" and (tmp_path / "plan.json").exists()
