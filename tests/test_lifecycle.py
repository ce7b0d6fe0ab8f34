"""The vehicle lifecycle's table: what moves a vehicle, what cannot, and the outcome its phases give."""
from pathlib import Path

import pytest

from fleet_bridge.lifecycle import ESCAPES, FINAL, FLOW, Lifecycle, LifecycleError, Out, Outcome, Phase, outcome, table

MAIN = [Phase.READY, Phase.ARMED, Phase.TAKING_OFF, Phase.AT_ALTITUDE, Phase.IN_COVERAGE, Phase.ENDING,
        Phase.LANDING, Phase.LANDED]


def flown(*phases: Phase, out: Out | None = None) -> Lifecycle:
    lf = Lifecycle()
    for p in phases:
        lf.to(p, out=out)
    return lf


def test_the_main_flow_goes_through_and_says_each_step():
    said = []
    lf = Lifecycle(on_change=lambda a, b, why: said.append((a, b)))
    for p in MAIN:
        assert lf.to(p)
    assert said == list(zip([Phase.CONNECTED, *MAIN[:-1]], MAIN))
    assert lf.reached == {Phase.CONNECTED, *MAIN}
    assert not lf.to(Phase.PILOT) and lf.phase is Phase.LANDED       # final: nothing moves it any more


def test_no_skipping_and_no_going_back():
    lf = flown(Phase.READY)
    with pytest.raises(LifecycleError):
        lf.to(Phase.IN_COVERAGE)                    # not armed, not airborne: not in coverage
    lf = flown(Phase.READY, Phase.ARMED, Phase.TAKING_OFF)
    with pytest.raises(LifecycleError):
        lf.to(Phase.READY)
    assert not lf.to(Phase.TAKING_OFF)              # where it is already: nothing to say


@pytest.mark.parametrize("where", [Phase.CONNECTED, *MAIN[:-1]])
@pytest.mark.parametrize("escape", [Phase.PILOT, Phase.FAILSAFE, Phase.LOST])
def test_a_pilot_a_failsafe_or_silence_take_it_from_any_phase_and_keep_it(where, escape):
    lf = Lifecycle()
    for p in MAIN[:MAIN.index(where) + 1] if where in MAIN else []:
        lf.to(p)
    assert lf.to(escape, "taken")
    assert not lf.commanded and not lf.active and lf.why == "taken"
    back = {Phase.FAILSAFE, Phase.PILOT, Phase.LANDED} if escape is Phase.LOST else set()
    for p in (*MAIN, *ESCAPES):                     # never commanded again, whatever the manager tries
        if p not in back:
            assert not lf.to(p) and lf.phase is escape


def test_a_lost_vehicle_that_reports_again_is_whoever_flew_it_meanwhile():
    lf = flown(Phase.READY, Phase.ARMED, Phase.TAKING_OFF, Phase.AT_ALTITUDE, Phase.IN_COVERAGE, Phase.LOST)
    assert not lf.to(Phase.ENDING) and not lf.to(Phase.OUT)      # silent: the bridge cannot move it
    assert lf.to(Phase.FAILSAFE, "back in RTL") and not lf.commanded
    assert outcome([lf], False, True, False) is Outcome.COMPLETED    # in its failsafe's hands, not lost


def test_a_vehicle_given_up_is_still_brought_down():
    lf = flown(Phase.READY, Phase.ARMED, Phase.TAKING_OFF)
    assert lf.to(Phase.OUT, "did not reach z_c", Out.NOT_AT_ALTITUDE)
    assert lf.commanded and not lf.active and lf.out is Out.NOT_AT_ALTITUDE
    with pytest.raises(LifecycleError):
        lf.to(Phase.IN_COVERAGE)
    assert lf.to(Phase.LANDING) and lf.to(Phase.LANDED)


def test_every_phase_is_in_the_table():
    named = {a for a, _, _ in FLOW} | {b for _, b, _ in FLOW} | set(ESCAPES) | set(FINAL)
    assert named == set(Phase)
    assert table().count("\n") == len(FLOW) + 2


def test_the_outcome_comes_from_the_phases():
    done = flown(*MAIN)
    pilot = flown(Phase.READY, Phase.ARMED, Phase.TAKING_OFF, Phase.PILOT)
    assert outcome([done, done], False, True, False) is Outcome.COMPLETED
    assert outcome([done, pilot], False, True, False) is Outcome.COMPLETED     # in a pilot's hands: safe
    assert outcome([done, pilot], False, True, True) is Outcome.SORTIE_DONE
    assert outcome([done, pilot], True, True, False) is Outcome.ABORTED
    assert outcome([done, flown(Phase.READY, Phase.LOST)], False, True, False) is Outcome.VEHICLES_LOST
    assert outcome([done, done], False, False, False) is Outcome.INCOMPLETE      # nobody flew it to its end
    still_landing = flown(*MAIN[:-1])
    assert outcome([done, still_landing], False, True, False) is Outcome.INCOMPLETE
    home = flown(Phase.READY, Phase.ARMED, Phase.TAKING_OFF, Phase.AT_ALTITUDE, Phase.IN_COVERAGE)
    home.to(Phase.OUT, "low battery", Out.LOW_BATTERY)
    assert outcome([done, home], False, True, False) is Outcome.COMPLETED       # a low-battery return
    refused = flown(Phase.READY)
    refused.to(Phase.OUT, "arm: denied", Out.REFUSED)
    refused.to(Phase.LANDING)
    refused.to(Phase.LANDED)
    assert outcome([done, refused], False, True, False) is Outcome.INCOMPLETE   # down, but it never flew


def test_the_readme_shows_this_table():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert table() in readme, "README's lifecycle table is stale: paste fleet_bridge.lifecycle.table()"
