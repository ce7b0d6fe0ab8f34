"""A drone's exposure from the height it really flies: the share the model counts, and how a tick applies it."""
import numpy as np
import pytest

from mission.camera.sensing import ALTITUDE_BAND, exposure, lowest_for
from mission.config import load_mission
from mission.sources import scenario_for


def test_the_share_falls_with_the_height_error_and_stops_at_the_band():
    z = np.array([10.0, 9.0, 11.0, 8.0, 10.0 + ALTITUDE_BAND + 0.01, 0.0, np.nan])
    w = exposure(z, 10.0, 1.0, 60.0)
    assert w[0] == 1.0
    assert w[1] == pytest.approx(np.exp(-(1 / np.tan(np.radians(60))) ** 2 / 4)) == pytest.approx(w[2])
    assert w[1] == pytest.approx(0.92, abs=0.005) and w[3] == pytest.approx(0.72, abs=0.005)
    assert list(w[4:]) == [0.0, 0.0, 0.0]            # past the band, on the ground, never reported
    assert exposure(np.array([9.0]), 10.0, 2.0, 60.0)[0] > w[1]          # a wider footprint forgives more
    assert exposure(np.array([9.0]), 10.0, 1.0, 80.0)[0] > w[1]          # steeper views shift less


def test_the_presets_lowest_view_is_60_degrees():
    assert lowest_for(load_mission(preset="ifac2022")) == pytest.approx(60.0)


def test_a_tick_removes_importance_in_proportion_to_the_share():
    """One drone observing from one place: weight 0.5 takes half the decay rate (a bit more than half the
    importance, psi decaying exponentially), weight 0 nothing."""
    removed = []
    for w in (1.0, 0.5, 0.0):
        sc = scenario_for(load_mission(preset="ifac2022", overrides={"fleet": {"start": [[10.0, 10.0]]}}))
        step = sc.step()
        p = np.array([[10.0, 10.0]])
        J0 = sc.state.J
        step(0.0, 0.05, p, np.zeros((1, 2)), observing=np.array([w]), command=False)
        step(0.05, 0.05, p, np.zeros((1, 2)), observing=np.array([w]), command=False)
        removed.append(J0 - sc.state.J)
    assert removed[0] > 0 and removed[0] / 2 < removed[1] < 0.55 * removed[0] and removed[2] == 0.0
