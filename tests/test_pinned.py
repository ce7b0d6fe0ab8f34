"""The coverage a 4-minute ifac2022 mission achieves, pinned against a recorded curve (tests/data/ifac2022_J.json).

The closed loop is chaotic: moving the start positions by 1e-9 m changes J(t) by up to 14 % later on, so
any change in the order of floating-point operations (a faster kernel, another numpy) gives another
trajectory. What is pinned is therefore the mean J(t) / J0 of a small seeded ensemble of start positions
moved by about a micrometre: a faster implementation of the same controller keeps it, a changed
controller (the solver's polishing off: J(240 s) 0.105 instead of 0.09) does not.

The reference is the mean of 12 runs; the test flies 4 of them. On another CPU the floating-point work
differs and so do the trajectories: the 4-run mean moved by up to 0.008 between two machines (runs spread
by sd 0.005 at 240 s), hence the tolerance. ``python -m tests.test_pinned`` records the reference anew.
"""
import json
from pathlib import Path

import numpy as np

from mission.config import load_mission
from sim.simulator import Trace, simulate
from sim.sources import scenario_for

DATA = Path(__file__).parent / "data" / "ifac2022_J.json"
RUNS = 4
RECORDED = 12               # runs behind the reference
EVERY = 100                 # ticks: J every 5 s
TOL = 0.012                 # of J0, on the 4-run mean


def ensemble(runs: int = RUNS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m0 = load_mission(preset="ifac2022")
    out, t = [], None
    for seed in range(runs):
        d = np.random.default_rng(seed).normal(0.0, 1e-6, (m0.fleet.n, 2))
        m = load_mission(preset="ifac2022", overrides={"fleet": {"start": (np.array(m0.fleet.start) + d).tolist()}})
        sc = scenario_for(m)
        tr = Trace()
        simulate(sc, [tr])
        t = np.array(tr.t)[::EVERY]
        out.append(np.array(tr.J)[::EVERY] / sc.state.J0)
    return t, np.array(out).mean(0), np.array(out)


def test_the_missions_coverage_curve_is_the_pinned_one():
    ref = json.loads(DATA.read_text())
    t, mean, runs = ensemble()
    assert np.allclose(t, ref["t"])
    dev = np.abs(mean - np.array(ref["mean"]))
    assert dev.max() <= TOL, f"J/J0 off the pinned mean by {dev.max():.4f} at t = {t[dev.argmax()]:.0f} s"
    assert mean[-1] < 0.12 and np.all(np.diff(mean) <= 0)
    # and no run strays far from the recorded ones
    assert np.all(runs >= np.array(ref["min"]) - 0.02) and np.all(runs <= np.array(ref["max"]) + 0.02)


if __name__ == "__main__":
    t, mean, runs = ensemble(RECORDED)
    DATA.write_text(json.dumps({
        "what": "ifac2022 preset, sim.simulator.simulate 240 s at 20 Hz; J/J0 every 5 s; mean, min and max over "
                f"the runs of tests/test_pinned.ensemble (start positions moved by N(0, 1 um), seeds 0..{RECORDED - 1})",
        "t": t.round(3).tolist(), "mean": mean.round(6).tolist(), "min": runs.min(0).round(6).tolist(),
        "max": runs.max(0).round(6).tolist()}, indent=1))
