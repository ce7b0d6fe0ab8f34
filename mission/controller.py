"""The angle-aware CBF-QP coverage controller (seed section 2.3, DESIGN section 3).

Per drone i, inside its Voronoi cell V_i:

    I_i     = delta * sum l_ik psi_k
    g_i     = dI_i/dp_i = -(delta / sigma^2) * sum l_ik psi_k (p_i - X_k)
    drift_i = -delta^2 * sum l_ik^2 psi_k
    QP:  min eps ||u - u_nom||^2 + rho w^2        (eps: nominal_weight with the centroid input)
         s.t. g.u + drift + a (I - gamma) >= -w       (coverage, soft)
              box, collision and speed-polygon rows    (hard)

All N QPs form one block-diagonal OSQP problem with fixed sparsity, updated
in place each tick (values only) and warm-started.

Numerical trap: far from unobserved cells ||g|| is exponentially small while
b = -drift - a (I - gamma) is ~ a * gamma, so the coverage row spans 20+
orders of magnitude. We solve an exactly equivalent, well-scaled problem:
with s = ||g||, g_hat = g / s, c = b / s (the speed along g_hat the barrier
asks for) and w = s (c - t),

    min eps ||u - u_nom||^2 + rho s^2 (c - t)^2   s.t.  g_hat.u - t >= 0,

in which every variable is a speed (m/s). c is clipped below at -u_max,
which changes nothing (then g_hat.u >= c holds for every admissible u).

The speed polygon (inscribed, so ||u|| <= u_max always holds) is turned each
tick so that an edge faces g_hat: a saturated drone then flies along the
gradient at u_max cos(pi/M) instead of snapping to a vertex direction, and
ADMM never meets the degenerate vertex optimum it converges on slowly.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import osqp
import scipy.sparse as sp

from .config import ControllerConfig, SensingConfig
from .geometry import pairwise
from .grid import Box
from .importance import ImportanceState
from .neighbourhood import LocalView
from .nominal import CentroidNominal
from .paths import PathFollower

if TYPE_CHECKING:
    from .planning import LanePlan

_BIG = 1e30                # OSQP's infinity
_SOLVED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)

# Per drone block: rows (constraint index inside the block) and matrix entries (in _vals order).
# rows: coverage | box x, box y | speed polygon (m) | collisions (k)
_ROW_COVER, _ROW_BOX, _ROW_POLY = 0, 1, 3
# entries: coverage (g_hat_x, g_hat_y, -t) | box (1, 1) | polygon (cos, sin) x m | collisions (n_x, n_y) x k
_VAL_COVER, _VAL_T, _VAL_BOX, _VAL_POLY = 0, 2, 3, 5
_COLLISION_MARGIN = 1e-3
_CONDITION = 1e3          # cap on the per-block curvature ratio (see command())
_OBSTACLE_GAIN = 1.0      # 1/s: class-K gain of the rows for obstacles (vehicles out of the partition)
_CLIP_CAP = 100.0         # speed_limit = "clip": the barrier's demand c capped at this many u_max


@dataclass
class Command:
    u: np.ndarray       # (N, 2) velocity, field frame, m/s
    I: np.ndarray       # (N,) coverage rate I_i
    h: np.ndarray       # (N,) barrier I_i - gamma
    slack: np.ndarray   # (N,) w_i
    u_nom: np.ndarray   # (N, 2)
    solved: bool        # False: some drone's block failed and that drone holds (u = 0)


def coverage_terms(view: LocalView, psi: np.ndarray, sigma: float, delta: float):
    """I_i, g_i (N, 2) and drift_i from the drones' local views."""
    w = view.l * psi[view.idx]
    I = delta * w.sum(axis=1)
    g = -(delta / sigma ** 2) * np.stack([(w * view.dx).sum(axis=1), (w * view.dy).sum(axis=1)], axis=1)
    drift = -delta ** 2 * (w * view.l).sum(axis=1)
    return I, g, drift


class CoverageController:
    """One object drives the offline simulator, the emulated mission and a real flight."""

    def __init__(self, ctrl: ControllerConfig, sensing: SensingConfig, u_max: float,
                 flight_box: Box, n: int, nominal: CentroidNominal | None = None, obstacles: int = 0):
        self.c = ctrl
        self.sigma = sensing.sigma
        self.delta = sensing.delta
        self.u_max = u_max
        self.box = flight_box
        self.n = n
        self.nominal = nominal if ctrl.nominal == "centroid" else None
        # a lane plan (mission/planning.py): while it lasts it is the nominal input, the barrier level is 0
        # and the QP is the safety filter (box, collisions, speed); then AACC goes on, or a survey holds
        self.plan: PathFollower | None = None
        self.hold_after_plan = False
        if ctrl.nominal == "centroid" and nominal is None:
            raise ValueError("nominal = 'centroid' needs a CentroidNominal")
        # weight of |u - u_nom|^2: the seed's eps with u_nom = 0; with the centroid input the QP is a
        # safety filter on it, or gradients of numerical dust (|g| ~ 1e-5, still pushed by the slack
        # at a * gamma) would outweigh a nominal weighted 1e-4
        self.weight = ctrl.eps if ctrl.nominal == "zero" else ctrl.nominal_weight
        # collision rows: the nearest of the other drones and of the obstacles (vehicles that left the
        # partition but may still be in the air), each with its own clearance
        self.n_obstacles = obstacles
        self.k = min(n - 1 + obstacles, ctrl.max_neighbours)
        self.obstacles = np.zeros((0, 2))
        self.obstacle_radius = np.zeros(0)
        self.obstacle_growth = np.zeros(0)
        m = ctrl.polygon_sides
        self._poly_angles = 2 * np.pi * np.arange(m) / m
        self._poly_b = u_max * np.cos(np.pi / m)   # inscribed: vertices on the disc
        self.rows = _ROW_POLY + m + self.k
        self._build()

    # -- problem structure -------------------------------------------------
    def _build(self):
        n, m, k, R = self.n, self.c.polygon_sides, self.k, self.rows
        rows, cols = [], []
        for i in range(n):
            r, v = i * R, 3 * i
            rows += [r + _ROW_COVER] * 3 + [r + _ROW_BOX, r + _ROW_BOX + 1]
            cols += [v, v + 1, v + 2, v, v + 1]
            for j in range(m + k):
                rows += [r + _ROW_POLY + j] * 2
                cols += [v, v + 1]
        nnz = len(rows)
        tag = sp.coo_matrix((np.arange(1, nnz + 1, dtype=float), (rows, cols)), shape=(n * R, 3 * n)).tocsc()
        self._perm = tag.data.astype(np.int64) - 1   # CSC slot -> our entry order
        self._A = sp.csc_matrix((np.ones(nnz), tag.indices, tag.indptr), shape=tag.shape)
        self._vals = np.zeros((n, nnz // n))
        self._vals[:, _VAL_T] = -1.0                      # -t in the coverage row
        self._vals[:, _VAL_BOX:_VAL_POLY] = 1.0           # box rows
        self._pv = self._vals[:, _VAL_POLY:_VAL_POLY + 2 * m]
        self._lo = np.full((n, R), -_BIG)
        self._hi = np.full((n, R), _BIG)
        self._lo[:, _ROW_COVER] = 0.0
        # "clip" (the authors' code): the QP has no speed bound and the result is scaled to u_max afterwards
        self._hi[:, _ROW_POLY:_ROW_POLY + m] = self._poly_b if self.c.speed_limit == "polygon" else _BIG
        self._Px = np.ones((n, 3))
        self._q = np.zeros((n, 3))
        self._zero = np.zeros((n, 2))
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
        self._box_lo = np.array([self.box.x0, self.box.y0])
        self._box_hi = np.array([self.box.x1, self.box.y1])
        self._inner = self._poly_b / np.sqrt(2)
        P = sp.diags(np.ones(3 * n), format="csc")
        self._prob = osqp.OSQP()
        self._prob.setup(P, np.zeros(3 * n), self._A, self._lo.ravel(), self._hi.ravel(),
                         verbose=False, eps_abs=1e-5, eps_rel=1e-5, polishing=True, max_iter=4000,
                         warm_starting=True)

    # -- one tick ----------------------------------------------------------
    def command(self, positions: np.ndarray, state: ImportanceState, view: LocalView) -> Command:
        p = np.asarray(positions, dtype=float)
        n, c = self.n, self.c
        I, g, drift = coverage_terms(view, state.psi, self.sigma, self.delta)
        planned = self.plan is not None and not self.plan.done()
        if self.plan is not None and not planned and self.hold_after_plan:       # a survey's end: hold
            return Command(u=self._zero.copy(), I=I, h=I, slack=np.zeros(n), u_nom=self._zero.copy(), solved=True)
        h = I - (0.0 if planned else self.gamma(state))
        b = -drift - c.a * h
        s = np.hypot(g[:, 0], g[:, 1])
        pos = s > 0
        inv = np.divide(1.0, s, out=np.zeros(n), where=pos)
        if planned:
            assert self.plan is not None
            u_nom = self.plan.command(p)
        else:
            u_nom = self.nominal.command(p, state) if self.nominal is not None else self._zero
        # c = b / s, the speed along g_hat the barrier asks for; where s = 0 it has no weight below
        cclip = np.maximum(b * inv, -self.u_max)
        if self.c.speed_limit == "clip":      # unbounded QP: the scale of u is cut after it, keep ADMM in range
            cclip = np.minimum(cclip, _CLIP_CAP * self.u_max)
        if planned:                           # on a plan the coverage row asks nothing
            cclip = np.full(n, -self.u_max)

        self._vals[:, _VAL_COVER:_VAL_T] = g * inv[:, None]
        # speed polygon turned so an edge faces g_hat (or u_nom; always u_nom on a plan): a saturated drone
        # moves along the gradient, not towards the nearest vertex, and the solver meets no degenerate vertex
        d = np.where(pos[:, None] & (not planned), g, u_nom)
        ang = np.arctan2(d[:, 1], d[:, 0])[:, None] + self._poly_angles[None, :]
        self._pv[:, 0::2] = np.cos(ang)
        self._pv[:, 1::2] = np.sin(ang)
        # field box: u_x + a_b (x - x0) >= 0 and -u_x + a_b (x1 - x) >= 0; demands kept inside the polygon
        box = slice(_ROW_BOX, _ROW_POLY)
        self._lo[:, box] = np.minimum(-c.box_gain * (p - self._box_lo), self._inner)
        self._hi[:, box] = np.maximum(c.box_gain * (self._box_hi - p), -self._inner)
        if self.k:
            self._collision_rows(p)
        if planned and self._admissible(u_nom):
            # a safety filter passes an admissible nominal unchanged: the plan is flown as planned
            return Command(u=u_nom, I=I, h=h, slack=np.zeros(n), u_nom=u_nom, solved=True)
        # cost: eps |u - u_nom|^2 + rho s^2 (c - t)^2, each block divided by its own (eps + rho s^2):
        # the blocks are independent, so no argmin changes, and every coefficient is <= 2 whatever
        # the scale of g. Where rho s^2 / eps exceeds _CONDITION the u-curvature is raised to keep
        # the first-order solver converging; that shortens u by a relative 1 / _CONDITION (3 mm/s
        # at 3 m/s).
        s2 = c.slack_weight * s * s
        weight = c.nominal_weight if planned else self.weight
        kappa = 1.0 / (weight + s2)
        ps = s2 * kappa
        pe = np.maximum(weight * kappa, ps / _CONDITION)
        Px, q = self._Px, self._q
        Px[:, 0] = Px[:, 1] = 2 * pe
        Px[:, 2] = 2 * ps + 1e-9
        q[:, 0:2] = -2 * pe[:, None] * u_nom
        q[:, 2] = -2 * ps * cclip
        self._A.data[:] = self._vals.ravel()[self._perm]
        self._prob.update(q=q.ravel(), l=self._lo.ravel(), u=self._hi.ravel(), Px=Px.ravel(), Ax=self._A.data)
        res = self._prob.solve(raise_error=False)
        ok = self._usable(res)
        if not ok.all():    # a warm start from a distant optimum can stall ADMM: retry cold
            self._prob.warm_start(x=np.zeros(3 * n), y=np.zeros(n * self.rows))
            res = self._prob.solve(raise_error=False)
            ok = self._usable(res)
        x = res.x.reshape(n, 3) if res.x is not None else np.zeros((n, 3))
        x = np.where(ok[:, None], x, 0.0)               # a drone whose block failed holds (u = 0 is safe)
        u = x[:, :2].copy()
        speed = np.hypot(u[:, 0], u[:, 1])
        over = speed > self.u_max
        u[over] *= (self.u_max / speed[over])[:, None]
        slack = np.zeros(n) if planned else np.maximum(b - s * x[:, 2], 0.0)        # w = s (c - t)
        return Command(u=u, I=I, h=h, slack=slack, u_nom=u_nom, solved=bool(ok.all()))

    def follow(self, plan: LanePlan | None, dt: float) -> None:
        """Fly ``plan`` (a planning.LanePlan: paths and what comes after them) from its first waypoint; None: AACC."""
        self.plan = None if plan is None else PathFollower(plan.paths, self.u_max, dt)
        self.hold_after_plan = plan is not None and plan.then == "hold"

    def gamma(self, state: ImportanceState) -> float:
        """The barrier level: the configured gamma, or the automatic rule.

        gamma = "auto" asks each drone for ``auto_gamma_factor`` times the coverage rate a
        hovering drone gets over the field's average importance density at the start:
        delta * 2 pi sigma^2 * J0 / A (A the flight box). It is in units of the field's own
        importance, so it needs no tuning per field whatever the priority map's scale. With
        the default factor 2 a drone slows down only over ground twice as rich as average:
        on the synthetic orchard that reaches 10 % of J0 in 195 s against 228 s with the
        seed's gamma = 5000 (a level that falls with J measured worse: 211 s).
        """
        if self.c.gamma != "auto":
            return float(self.c.gamma)
        return self.c.auto_gamma_factor * self.delta * 2 * np.pi * self.sigma ** 2 * state.J0 / self.box.area

    def _admissible(self, u: np.ndarray) -> bool:
        """u meets this tick's hard rows (box, collisions) and the speed limit, for every drone."""
        if np.any(np.hypot(u[:, 0], u[:, 1]) > self.u_max * (1 + 1e-9)):
            return False
        box = slice(_ROW_BOX, _ROW_POLY)
        if np.any(u < self._lo[:, box]) or np.any(u > self._hi[:, box]):
            return False
        if not self.k:
            return True
        m = self.c.polygon_sides
        base = _VAL_POLY + 2 * m
        unit = self._vals[:, base:base + 2 * self.k].reshape(self.n, self.k, 2)
        row = _ROW_POLY + m
        return bool(np.all(np.einsum("nkd,nd->nk", unit, u) >= self._lo[:, row:row + self.k]))

    def _usable(self, res, tol: float = 1e-4) -> np.ndarray:
        """Per drone: solved, or stopped by the iteration limit at an iterate meeting its rows."""
        x = res.x
        if x is None or not np.all(np.isfinite(x)):
            return np.zeros(self.n, dtype=bool)
        if res.info.status_val in _SOLVED:
            return np.ones(self.n, dtype=bool)
        ax = (self._A @ x).reshape(self.n, self.rows)
        return np.all((ax >= self._lo - tol) & (ax <= self._hi + tol), axis=1)

    def set_obstacles(self, positions: np.ndarray, radii: np.ndarray, growth: np.ndarray | None = None) -> None:
        """Vehicles out of the partition (silent, handed over) to keep ``radii`` away from, the radii growing at
        ``growth`` m/s (a silent vehicle's possible drift); at most n_obstacles."""
        positions = np.asarray(positions, float).reshape(-1, 2)[:self.n_obstacles]
        self.obstacles = positions
        self.obstacle_radius = np.asarray(radii, float).reshape(-1)[:len(positions)]
        g = np.zeros(len(positions)) if growth is None else np.asarray(growth, float).reshape(-1)[:len(positions)]
        self.obstacle_growth = g

    def _nearest_rows(self, p):
        """The k nearest of the other drones and the obstacles: unit normals, distances, clearances, their
        growth and the rows' gains, (N, k) each."""
        n = self.n
        diff, dist = pairwise(p)
        clear = np.full((n, n), self.c.d_ca)
        grow = np.zeros((n, n))
        gain = np.full((n, n), self.c.collision_gain)
        if self.n_obstacles:
            far = np.full((self.n_obstacles, 2), 1e6)            # unused obstacle slots: out of reach
            obs = np.vstack([self.obstacles, far[len(self.obstacles):]])
            pad = np.zeros(self.n_obstacles - len(self.obstacles))
            r = np.concatenate([self.obstacle_radius, pad])
            od = p[:, None, :] - obs[None, :, :]
            diff = np.concatenate([diff, od], axis=1)
            dist = np.concatenate([dist, np.hypot(od[..., 0], od[..., 1])], axis=1)
            clear = np.concatenate([clear, np.broadcast_to(r, (n, self.n_obstacles))], axis=1)
            grow = np.concatenate([grow, np.broadcast_to(np.concatenate([self.obstacle_growth, pad]),
                                                         (n, self.n_obstacles))], axis=1)
            # an obstacle does not brake for us (a drone pair shares the braking): approach it gently
            gain = np.concatenate([gain, np.full((n, self.n_obstacles), min(self.c.collision_gain, _OBSTACLE_GAIN))],
                                  axis=1)
        nb = np.argsort(dist, axis=1)[:, :self.k]
        d = np.maximum(np.take_along_axis(dist, nb, axis=1), 1e-9)
        D = np.take_along_axis(clear, nb, axis=1)
        Ddot = np.take_along_axis(grow, nb, axis=1)
        a_c = np.take_along_axis(gain, nb, axis=1)
        unit = diff[np.arange(n)[:, None], nb] / d[..., None]      # (N, k, 2) (p_i - p_j) / |.|
        return unit, d, D, Ddot, a_c

    def _collision_rows(self, p):
        """For the k nearest neighbours j (drones and obstacles):
        n_ij . u_i >= -a_c (|p_i - p_j|^2 - D_j^2) / (2 |p_i - p_j|), D_j = d_ca for a drone, an obstacle's own."""
        n, m = self.n, self.c.polygon_sides
        if self.n_obstacles or self.k < n - 1:
            unit, d, D, Ddot, a_c = self._nearest_rows(p)
        else:                            # every other drone, one clearance: no sorting, no per-pair tables
            rel = p[:, None, :] - p[self._others]                  # (N, N-1, 2) p_i - p_j
            d = np.maximum(np.hypot(rel[..., 0], rel[..., 1]), 1e-9)
            unit = rel / d[..., None]
            D, Ddot, a_c = self.c.d_ca, 0.0, self.c.collision_gain
        base = _VAL_POLY + 2 * m
        self._vals[:, base:base + 2 * self.k] = unit.reshape(n, 2 * self.k)
        hij = d ** 2 - (D ** 2) * (1 + _COLLISION_MARGIN)
        row = _ROW_POLY + m
        # inside a clearance (an obstacle's grows with its possible drift) the row asks to back out, at a
        # speed the polygon allows, so the block stays feasible
        # a growing clearance moves its boundary outwards at Ddot: the row keeps pace (d h / dt of D^2)
        need = -a_c * hij / (2 * d) + D * Ddot * (1 + _COLLISION_MARGIN) / d
        self._lo[:, row:row + self.k] = np.minimum(need, self._inner)
