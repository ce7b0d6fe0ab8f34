"""The coverage a 4-minute ifac2022 mission achieves, pinned against a recorded curve (tests/data/ifac2022_J.json).

What is pinned is the median J(t) / J0 of a small seeded ensemble of start positions moved by about a
micrometre. With the QPs solved exactly (mission/coverage/planar_qp.py) those runs agree to 1e-4 of J0 until
about 220 s; then the loop branches between two paths 0.0044 of J0 apart, which a run takes depends on
the last bits of its arithmetic. So the median of 5 runs must stay within 0.1 % of J0 of the recorded
median up to 220 s, and within 0.6 % to the end. A changed controller (the polygon faced another way,
the curvature floor dropped: 0.02 off at 185 s) fails it; a faster implementation of the same one keeps it.

(With OSQP the runs spread by sd 0.005 at 240 s and the 4-run mean moved by 0.008 between two machines:
its stopping tolerance left up to 8 degrees of the optimum's direction open on the speed polygon. The
curve recorded then is not this one: the two branch apart at 185 s, by 0.02.)

The reference is the median of 12 runs. ``python -m tests.test_pinned`` records it anew.
"""
import json
from pathlib import Path

import numpy as np

from mission.config import load_mission
from mission.sources import scenario_for
from sim.simulator import Trace, simulate

DATA = Path(__file__).parent / "data" / "ifac2022_J.json"
RUNS = 5
RECORDED = 12               # runs behind the reference
EVERY = 100                 # ticks: J every 5 s
TOL = 0.001                 # of J0, on the 5-run median, up to BRANCH
BRANCH = 220.0              # s: where the runs may take either of two paths
TOL_LATE = 0.006            # of J0, after it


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
    return t, np.median(out, axis=0), np.array(out)


def test_the_missions_coverage_curve_is_the_pinned_one():
    ref = json.loads(DATA.read_text())
    t, median, runs = ensemble()
    assert np.allclose(t, ref["t"])
    dev = np.abs(median - np.array(ref["median"]))
    early = t <= BRANCH
    assert dev[early].max() <= TOL, f"J/J0 off the pinned median by {dev[early].max():.5f} at t = " \
                                    f"{t[early][dev[early].argmax()]:.0f} s"
    assert dev.max() <= TOL_LATE, f"J/J0 off the pinned median by {dev.max():.5f} at t = {t[dev.argmax()]:.0f} s"
    assert median[-1] < 0.12 and np.all(np.diff(median) <= 0)
    # and no run strays from the recorded ones
    assert np.all(runs >= np.array(ref["min"]) - TOL) and np.all(runs <= np.array(ref["max"]) + TOL)


if __name__ == "__main__":
    t, median, runs = ensemble(RECORDED)
    DATA.write_text(json.dumps({
        "what": "ifac2022 preset, sim.simulator.simulate 240 s at 20 Hz; J/J0 every 5 s; median, min and max over "
                f"the runs of tests/test_pinned.ensemble (start positions moved by N(0, 1 um), seeds 0..{RECORDED - 1})",
        "t": t.round(3).tolist(), "median": median.round(6).tolist(), "min": runs.min(0).round(6).tolist(),
        "max": runs.max(0).round(6).tolist()}, indent=1))
