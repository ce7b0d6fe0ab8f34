"""Every compiled kernel against its own Python source (numba's ``py_func``) on the inputs a real run gives it.

A short simulation of the small mission (with the flight's safety filter, so the collision rows are written),
a tick with a vehicle out of the partition (an obstacle) and the planner's compiled flight of a lane plan
record the first call of each kernel; each call is then
run again in Python on copies of the same inputs, and the outputs and every array it writes must agree.
The whole product also runs without compiling (``NUMBA_DISABLE_JIT=1``), which is how to step through a
kernel in a debugger.
"""
import copy

import numpy as np
import pytest

import mission.coverage.importance
import mission.coverage.neighbourhood
import mission.coverage.planar_qp
import mission.coverage.rows
import mission.vehicle.response
from mission.config import FlightConfig, load_mission
from mission.coverage.controller import safety_filter
from mission.plans.planner import flown_track, lane_plans
from mission.sources import scenario_for
from mission.vehicle.response import OffboardResponse
from sim.simulator import simulate

from .test_bridge import SMALL

KERNELS = [(mission.coverage.rows, "_coverage_terms"), (mission.coverage.rows, "_barrier_rows"),
           (mission.coverage.rows, "_neighbour_demands"), (mission.coverage.rows, "_pair_rows"),
           (mission.coverage.rows, "_limit_speed"), (mission.coverage.neighbourhood, "_stencil_cells"),
           (mission.coverage.importance, "_decay"), (mission.coverage.importance, "_j_near"), (mission.coverage.planar_qp, "_solve"),
           (mission.vehicle.response, "_fly_lanes")]


class Recorder:
    def __init__(self):
        self.calls: dict[str, tuple] = {}

    def wrap(self, name: str, kernel):
        def recorded(*args):
            before = copy.deepcopy(args)
            out = kernel(*args)
            if name not in self.calls:
                self.calls[name] = (kernel, before, copy.deepcopy(args), out)
            return out
        return recorded


@pytest.fixture(scope="module")
def recorded():
    mp = pytest.MonkeyPatch()
    rec = Recorder()
    for mod, name in KERNELS:
        mp.setattr(mod, name, rec.wrap(name, getattr(mod, name)))
    try:
        m = load_mission(preset="ifac2022", overrides={**SMALL, "run": {"duration": 3.0}})
        sc = scenario_for(m)
        # the flight's filter: collisions with margin and braking, as fly builds it
        sc.controller = safety_filter(m, sc.flight_box, m.fleet.n, sc.controller.nominal, FlightConfig())
        simulate(sc, [])
        # a flight with one vehicle out of the partition: its collision rows against an obstacle
        c = safety_filter(m, sc.flight_box, 2, sc.controller.nominal, FlightConfig(), obstacles=1)
        c.set_obstacles(np.array([[12.0, 2.0]]), np.array([1.0]), np.array([0.0]))
        sc.step()(0.0, m.run.dt, sc.start[:2], np.zeros((2, 2)), planner=c)
        plan = lane_plans(sc.field, sc.footprint(), m.fleet.n, m.sensing.sigma)[0]
        flown_track(plan, sc.start, m.fleet.u_max, m.run.dt, 200, OffboardResponse(m.fleet.n, False), 0.3)
    finally:
        mp.undo()
    return rec.calls


def _arrays(args: tuple) -> list:
    """The arguments, a named group's fields in its place (the arrays a kernel may write are among them)."""
    return [x for a in args for x in (a if isinstance(a, tuple) else (a,))]


@pytest.mark.parametrize("name", [name for _, name in KERNELS])
def test_a_kernel_computes_what_its_python_source_says(recorded, name):
    assert name in recorded, f"{name} was not called by the run: the recording misses a path"
    kernel, before, after, out = recorded[name]
    args = copy.deepcopy(before)
    py_out = kernel.py_func(*args)
    if out is None:
        assert py_out is None
    else:
        np.testing.assert_allclose(py_out, out, rtol=1e-9, atol=1e-12)
    written = 0
    for a_py, a_jit, a0 in zip(_arrays(args), _arrays(after), _arrays(before)):
        if isinstance(a_jit, np.ndarray):
            np.testing.assert_allclose(a_py, a_jit, rtol=1e-9, atol=1e-12)
            written += not np.array_equal(a_jit, a0, equal_nan=True)
    assert written or out is not None, f"{name} wrote nothing and returned nothing on the recorded call"
