"""Controller terms against finite differences, the QP against CVXOPT, and the escape behaviour."""
import math

import numpy as np
import pytest

from mission.config import MissionError, load_mission
from mission.coverage.grid import Grid
from mission.coverage.importance import ImportanceState
from mission.coverage.neighbourhood import Stencil
from mission.coverage.rows import coverage_terms
from mission.scenario import build
from mission.sources import scenario_for
from sim.reference import reference_command

SIGMA, DELTA = 1.0, 5.0


def _field(rng, n=60):
    grid = Grid(0, 0, 0.5, 0.5, n, n)
    psi = rng.random(grid.size) * 300
    return grid, psi


def _I(stencil, psi, p):
    return coverage_terms(stencil.view(np.atleast_2d(p)), psi, SIGMA, DELTA)


def test_gradient_matches_finite_differences(rng):
    grid, psi = _field(rng)
    st = Stencil(grid, SIGMA)
    for p in rng.uniform(8, 22, size=(5, 2)):
        _, g, _ = _I(st, psi, p)
        h = 1e-5
        fd = [(_I(st, psi, p + e)[0][0] - _I(st, psi, p - e)[0][0]) / (2 * h) for e in (np.array([h, 0]), np.array([0, h]))]
        np.testing.assert_allclose(g[0], fd, rtol=1e-5, atol=1e-6)


def test_drift_matches_finite_differences(rng):
    grid, psi = _field(rng)
    st = Stencil(grid, SIGMA)
    p = np.array([[12.3, 14.1]])
    I0, _, drift = _I(st, psi, p)
    state = ImportanceState(grid, psi, DELTA)
    dt = 1e-7
    state.decay(st.view(p), dt)
    I1 = _I(st, state.psi, p)[0]
    assert drift[0] < 0
    np.testing.assert_allclose((I1 - I0) / dt, drift, rtol=1e-5)


def test_J_rate_is_minus_sum_of_I(rng):
    grid, psi = _field(rng)
    st = Stencil(grid, SIGMA)
    p = np.array([[10.0, 10.0], [11.2, 10.4], [20.0, 22.0]])   # two close drones: Voronoi matters
    view = st.view(p)
    I = coverage_terms(view, psi, SIGMA, DELTA)[0]
    # the Voronoi shares are disjoint and cover every cell within reach of some drone
    idx = view.idx[view.own]
    assert len(np.unique(idx)) == len(idx)
    state = ImportanceState(grid, psi, DELTA)
    dt = 1e-7
    J0 = state.J
    state.decay(view, dt)
    np.testing.assert_allclose((state.J - J0) / dt, -I.sum(), rtol=1e-5)
    # and J is the sum of psi
    assert math.isclose(state.J, state.psi.sum(), rel_tol=1e-12)


def test_qp_matches_cvxopt_reference():
    """Same QP solved per drone by CVXOPT in the original variables (u, w)."""
    m = load_mission(preset="ifac2022")
    sc = scenario_for(m)
    X = sc.grid.centres()
    p = sc.start.copy()
    compared = saturated = 0
    for k in range(600):
        view = sc.stencil.view(p)
        cmd = sc.controller.command(p, sc.state, view)
        assert cmd.solved
        if k % 30 == 0:
            u_ref, _ = reference_command(sc.controller, p, sc.state, X)
            _, g, _ = coverage_terms(view, sc.state.psi, m.sensing.sigma, m.sensing.delta)
            ghat = g / np.hypot(*g.T)[:, None]
            ref_speed = np.hypot(*u_ref.T)
            for i in range(3):
                if ref_speed[i] < 0.95 * sc.controller._poly_b:
                    # within the relative 1e-3 the conditioning cap allows (controller docstring)
                    np.testing.assert_allclose(cmd.u[i], u_ref[i], atol=1.5e-3 * ref_speed[i] + 1e-3)
                    compared += 1
                else:   # saturated: at least as much progress along the gradient as the reference
                    assert ghat[i] @ cmd.u[i] >= ghat[i] @ u_ref[i] - 1e-3
                    saturated += 1
        sc.state.decay(view, m.run.dt)
        p = p + cmd.u * m.run.dt
    assert compared >= 10 and saturated >= 3


def _escape_case(distance: tuple[float, float], nominal: str):
    """One drone in a depleted neighbourhood, unobserved importance east of it at ``distance`` m."""
    m = load_mission(preset="ifac2022", overrides={
        "field": {"x": [0.0, 80.0], "y": [0.0, 40.0]}, "fleet": {"start": [[20.0, 20.0]]},
        "controller": {"nominal": nominal}})
    grid = Grid(0, 0, 0.75, 0.77, 107, 52)
    X = grid.centres()
    d = X - np.array([20.0, 20.0])
    r = np.hypot(*d.T)
    ang = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    rng = np.random.default_rng(7)
    psi0 = rng.random(grid.size) * 1e-6                          # depleted: numerical dust everywhere
    patch = (r >= distance[0]) & (r <= distance[1]) & (np.abs(ang) <= 30)
    psi0[patch] = 480.0                                          # a fresh canopy cell on the 0..255 scale
    sc = build(m, psi0=(grid, psi0.reshape(grid.shape)))
    p = sc.start.copy()
    speeds, dirs = [], []
    for _k in range(20):                                          # one second at 20 Hz
        view = sc.stencil.view(p)
        cmd = sc.controller.command(p, sc.state, view)
        sc.state.decay(view, m.run.dt)
        p = p + cmd.u * m.run.dt
        speeds.append(np.hypot(*cmd.u[0]))
        dirs.append(cmd.u[0] / max(speeds[-1], 1e-12))
    return np.array(speeds), np.array(dirs), m.fleet.u_max


@pytest.mark.parametrize("distance", [(4.0, 4.5), (5.0, 5.5), (5.5, 6.0)])
def test_escape_with_zero_nominal(distance):
    speeds, dirs, u_max = _escape_case(distance, "zero")
    fast = np.flatnonzero(speeds >= 0.8 * u_max)
    assert fast.size and fast[0] < 20                            # at 0.8 u_max within a second
    assert np.all(dirs[fast[0]:fast[0] + 5, 0] > 0.95)           # heading east, to the importance


def test_escape_with_centroid_nominal_from_30_m():
    speeds, dirs, u_max = _escape_case((29.0, 31.0), "centroid")
    fast = np.flatnonzero(speeds >= 0.8 * u_max)
    assert fast.size and fast[0] < 20
    assert np.all(dirs[fast[0]:, 0] > 0.95)


def test_clip_speed_limit_follows_the_reference_with_clip():
    """speed_limit = "clip" (the authors' code): unbounded QP, then scaled to u_max keeping the direction."""
    m = load_mission(preset="ifac2022", overrides={"controller": {"speed_limit": "clip"}})
    sc = scenario_for(m)
    X = sc.grid.centres()
    p = sc.start.copy()
    for k in range(300):
        view = sc.stencil.view(p)
        cmd = sc.controller.command(p, sc.state, view)
        assert cmd.solved and np.all(np.hypot(*cmd.u.T) <= m.fleet.u_max + 1e-9)
        if k % 30 == 0:
            u_ref, _ = reference_command(sc.controller, p, sc.state, X)
            for i in range(3):
                a, b = cmd.u[i], u_ref[i]
                if np.hypot(*b) > 0.5:
                    assert a @ b / (np.hypot(*a) * np.hypot(*b)) > 0.999       # the same direction
                    assert abs(np.hypot(*a) - np.hypot(*b)) <= 0.02 * m.fleet.u_max
        sc.state.decay(view, m.run.dt)
        p = p + cmd.u * m.run.dt


def test_flight_box_is_set_explicitly_for_any_source():
    m = load_mission(preset="orchard", overrides={"field": {"flight_box": [-1.0, 61.0, -1.0, 98.5]}})
    assert scenario_for(m).flight_box.x0 == -1.0
    with pytest.raises(MissionError, match="field.flight_box"):
        load_mission(preset="orchard", overrides={"field": {"flight_box": [3.0, 1.0, 0.0, 5.0]}})


AUTHORS = {"sensing": {"sigma": 0.6, "delta": 10.0},
           "controller": {"a": 1.0, "slack_weight": 1.0, "box_gain": 0.5, "collision_gain": 0.5, "d_ca": 0.8,
                          "nominal": "centroid", "nominal_max": 1.0, "speed_limit": "clip"},
           "importance": {"update": "euler"}, "plan": {"planner": "aacc"}}


@pytest.mark.parametrize("gamma", [75.0, 300.0])
def test_the_published_method_follows_the_dense_reference_for_a_minute(gamma, tmp_path):
    """The authors' parameters (issue: sigma 0.6, delta 10, a 1, gains 0.5, d_ca 0.8, centroid nominal capped
    at 1 m/s, Euler step, clip) on a 133 x 213 psi0 grid of 0.5 m: the product's J(t) stays within 2 % of
    the straightforward method's (sim/reference.py: dense terms, full-grid centroid, one CVXOPT QP per
    drone) over the first 60 s."""
    from sim.reference import reference_run
    from sim.simulator import Trace, simulate
    from tests.bench.efficiency import with_source

    base = load_mission(preset="orchard", overrides={**AUTHORS, "controller": {**AUTHORS["controller"],
                                                                             "gamma": gamma}})
    m = with_source(base, "psi0", tmp_path)
    sc = scenario_for(m)
    assert sc.grid.shape == (133, 213) and sc.controller.nominal.block == 1      # the centroid at full resolution
    t_ref, J_ref = reference_run(sc, 60.0)
    tr = Trace()
    simulate(sc, [tr], duration=60.0)
    t, J = np.array(tr.t), np.array(tr.J)
    assert np.allclose(t, t_ref)
    rel = np.abs(J - J_ref) / J_ref
    assert rel.max() <= 0.02, f"J off the reference by {100 * rel.max():.2f} % at t = {t[rel.argmax()]:.1f} s"
    assert J_ref[-1] < 0.95 * J_ref[0]                                 # and it did cover something
