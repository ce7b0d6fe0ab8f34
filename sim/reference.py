"""The straightforward controller, as the paper's reference code does it: for the benchmark and the tests.

Every tick: a dense Voronoi mask and sensing values over the whole grid, then
one CVXOPT QP per drone in the original variables (u, w). It solves the same
problem as ``mission.coverage.controller`` (same rows, the speed polygon turned the same
way), so the two can be compared value for value.
"""
from __future__ import annotations

import numpy as np

from mission.coverage.controller import CoverageController
from mission.coverage.importance import ImportanceState
from mission.coverage.nominal import CentroidNominal
from mission.scenario import Scenario


def dense_terms(p: np.ndarray, X: np.ndarray, psi: np.ndarray, sigma: float,
                delta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """I, g, drift and max_i l over all cells: the distance of every cell to every drone, its Voronoi owner
    by argmin, and the owner's sensing (the largest, all drones having one sigma) summed per owner."""
    dx = p[:, 0, None] - X[None, :, 0]
    dy = p[:, 1, None] - X[None, :, 1]
    d2 = dx * dx + dy * dy
    owner = np.argmin(d2, axis=0)
    cells = np.arange(len(X))
    l = np.exp(d2[owner, cells] / (-2 * sigma ** 2))
    w = l * psi
    n = len(p)
    I = delta * np.bincount(owner, w, n)
    g = -(delta / sigma ** 2) * np.stack([np.bincount(owner, w * dx[owner, cells], n),
                                          np.bincount(owner, w * dy[owner, cells], n)], axis=1)
    drift = -delta ** 2 * np.bincount(owner, w * l, n)
    return I, g, drift, l


def reference_command(ctrl: CoverageController, p: np.ndarray, state: ImportanceState, X: np.ndarray,
                      u_nom: np.ndarray | None = None, terms: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Velocities (N, 2) and slacks (N,) from per-drone CVXOPT QPs; ``terms``: this tick's dense_terms, when
    the caller has them (a tick needs them once, for the QPs and the decay)."""
    from cvxopt import matrix, solvers

    solvers.options["show_progress"] = False
    cfg, n, m = ctrl.config, ctrl.n, ctrl.config.polygon_sides
    I, g, drift, _ = terms if terms is not None else dense_terms(p, X, state.psi, ctrl.sigma, ctrl.delta)
    b = -drift - cfg.a * (I - ctrl.gamma(state))
    u_nom = np.zeros((n, 2)) if u_nom is None else u_nom
    out = np.zeros((n, 2))
    slack = np.zeros(n)
    box = ctrl.box
    inner = ctrl._poly_b / np.sqrt(2)
    for i in range(n):
        G, h = [], []
        G.append([-g[i, 0], -g[i, 1], -1.0])
        h.append(-b[i])
        lo_x = min(-cfg.box_gain * (p[i, 0] - box.x0), inner)
        hi_x = max(cfg.box_gain * (box.x1 - p[i, 0]), -inner)
        lo_y = min(-cfg.box_gain * (p[i, 1] - box.y0), inner)
        hi_y = max(cfg.box_gain * (box.y1 - p[i, 1]), -inner)
        G += [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]
        h += [hi_x, -lo_x, hi_y, -lo_y]
        s = np.hypot(*g[i])
        face = np.arctan2(g[i, 1], g[i, 0]) if s > 0 else np.arctan2(u_nom[i, 1], u_nom[i, 0])
        for k in range(m if cfg.speed_limit == "polygon" else 0):     # "clip": no speed rows, scaled after
            a = face + 2 * np.pi * k / m
            G.append([np.cos(a), np.sin(a), 0.0])
            h.append(ctrl._poly_b)
        for j in range(n):
            if j == i:
                continue
            dv = p[i] - p[j]
            hij = dv @ dv - cfg.d_ca ** 2 * (1 + 1e-3)
            G.append([-2 * dv[0], -2 * dv[1], 0.0])
            h.append(cfg.collision_gain * hij)
        e = ctrl.weight          # eps, or nominal_weight with the centroid input (as the product's QP)
        P = matrix(np.diag([2 * e, 2 * e, 2 * cfg.slack_weight]))
        q = matrix(np.array([-2 * e * u_nom[i, 0], -2 * e * u_nom[i, 1], 0.0]))
        sol = solvers.qp(P, q, matrix(np.array(G, float)), matrix(np.array(h, float)))
        x = np.array(sol["x"]).ravel()
        speed = float(np.hypot(*x[:2]))
        out[i] = x[:2] * (min(1.0, ctrl.u_max / speed) if speed > 0 else 1.0)
        slack[i] = max(x[2], 0.0)
    return out, slack


def reference_run(sc: Scenario, duration: float) -> tuple[np.ndarray, np.ndarray]:
    """(t, J) of the scenario flown by the straightforward method for ``duration`` s: dense terms, the
    centroid nominal over the full grid when the mission has it, one CVXOPT QP per drone, psi stepped
    with max_i l as the mission says (exact or Euler), single integrators. On a copy of psi."""
    m = sc.mission
    ctrl = CoverageController(m.controller, m.sensing, m.fleet.u_max, sc.flight_box, m.fleet.n,
                              CentroidNominal(sc.grid, m.controller.nominal_max, max_cells=sc.grid.size)
                              if m.controller.nominal == "centroid" else None)
    state = ImportanceState(sc.grid, sc.state.psi, m.sensing.delta, m.importance.update)
    X = sc.grid.centres()
    p = sc.start.copy()
    dt, delta = m.run.dt, m.sensing.delta
    ts, Js = [], []
    for k in range(int(round(duration / dt)) + 1):
        terms = dense_terms(p, X, state.psi, m.sensing.sigma, delta)
        ts.append(k * dt)
        Js.append(float(state.psi.sum()))
        u_nom = ctrl.nominal.command(p, state) if ctrl.nominal is not None else None
        u, _ = reference_command(ctrl, p, state, X, u_nom=u_nom, terms=terms)
        if m.importance.update == "euler":
            state.psi = np.maximum(state.psi * (1.0 - delta * terms[3] * dt), 0.0)
        else:
            state.psi = state.psi * np.exp(-delta * terms[3] * dt)
        p = p + u * dt
    return np.array(ts), np.array(Js)
