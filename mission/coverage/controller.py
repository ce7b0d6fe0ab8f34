"""The angle-aware CBF-QP coverage controller (Mammarella et al. 2022, eqs. 7-9; docs/model.md, The controller).

Per drone i, inside its Voronoi cell V_i:

    I_i     = delta * sum l_ik psi_k
    g_i     = dI_i/dp_i = -(delta / sigma^2) * sum l_ik psi_k (p_i - X_k)
    drift_i = -delta^2 * sum l_ik^2 psi_k
    QP:  min eps ||u - u_nom||^2 + rho w^2        (eps: nominal_weight with the centroid input)
         s.t. g.u + drift + a (I - gamma) >= -w       (coverage, soft)
              box, collision and speed-polygon rows    (hard)

The N QPs are solved exactly, all at once (mission/coverage/planar_qp.py): each has
one velocity in the plane once t below is eliminated.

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
gradient at u_max cos(pi/M) instead of snapping to a vertex direction.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from mission.config import ControllerConfig, FlightConfig, Mission, SensingConfig
from mission.coverage import planar_qp
from mission.coverage.geometry import pairwise
from mission.coverage.grid import Box
from mission.coverage.importance import ImportanceState
from mission.coverage.neighbourhood import LocalView
from mission.coverage.nominal import CentroidNominal
from mission.coverage.paths import PathFollower
from mission.coverage.rows import (
    Rows,
    Setting,
    Walls,
    barrier_rows,
    coverage_terms,
    limit_speed,
    neighbour_demands,
    pair_rows,
)

_ROWS_BOX = 4              # u_x >= .., -u_x >= .., u_y >= .., -u_y >= ..: the first rows of every drone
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


class Followed(Protocol):
    """A lane plan as the controller flies it (mission.plans.survey.LanePlan): each drone's waypoints, and
    what comes after them ("hold", or AACC)."""

    @property
    def paths(self) -> Sequence[np.ndarray]: ...

    @property
    def then(self) -> str: ...


class CoverageController:
    """One object drives the offline simulator, the emulated mission and a real flight."""

    def __init__(self, ctrl: ControllerConfig, sensing: SensingConfig, u_max: float,
                 flight_box: Box, n: int, nominal: CentroidNominal | None = None, obstacles: int = 0):
        self.config = ctrl
        self.sigma = sensing.sigma
        self.delta = sensing.delta
        self.u_max = u_max
        self.box = flight_box
        self.n = n
        self.nominal = nominal if ctrl.nominal == "centroid" else None
        # a lane plan (mission/plans/planner.py): while it lasts it is the nominal input, the barrier level is 0
        # and the QP is the safety filter (box, collisions, speed); then AACC goes on, or a survey holds
        self.plan: PathFollower | None = None
        self.hold_after_plan = False
        if ctrl.nominal == "centroid" and nominal is None:
            raise ValueError("nominal = 'centroid' needs a CentroidNominal")
        # weight of |u - u_nom|^2: the paper's eps with u_nom = 0; with the centroid input the QP is a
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
        self.obstacle_ahead = np.zeros((0, 2))
        self.obstacle_peer = np.zeros(0, bool)
        m = ctrl.polygon_sides
        self._cos, self._sin = np.cos(2 * np.pi * np.arange(m) / m), np.sin(2 * np.pi * np.arange(m) / m)
        self._poly_b = u_max * np.cos(np.pi / m)   # inscribed: vertices on the disc
        self._build()

    # -- problem structure -------------------------------------------------
    def _build(self) -> None:
        """Each drone's rows normal . u >= bound: box (x0, x1, y0, y1) | speed polygon (m, "polygon" only) |
        collisions (k). "clip" (the authors' code): the QP has no speed bound and the result is scaled to u_max
        afterwards."""
        n, k = self.n, self.k
        m = self.config.polygon_sides if self.config.speed_limit == "polygon" else 0
        self._poly = slice(_ROWS_BOX, _ROWS_BOX + m)
        self._coll = slice(_ROWS_BOX + m, _ROWS_BOX + m + k)
        self._rows = Rows(np.zeros((n, _ROWS_BOX + m + k, 2)), np.zeros((n, _ROWS_BOX + m + k)))
        self._rows.normal[:, :_ROWS_BOX] = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]
        self._rows.bound[:, self._poly] = -self._poly_b
        self._zero = np.zeros((n, 2))
        self._brake = math.inf if self.config.brake_decel is None else float(self.config.brake_decel)
        self._delay = float(self.config.brake_delay)
        self._inner = self._poly_b / np.sqrt(2)
        self._walls = Walls(np.array([self.box.x0, self.box.x1, self.box.y0, self.box.y1], dtype=float),
                            float(self.config.box_gain), float(self._inner), self._poly.start if m else -1,
                            self._cos, self._sin)

    @property
    def on_plan(self) -> bool:
        """Whether a plan's lanes are being flown (followed and not yet done)."""
        return self.plan is not None and not self.plan.done()

    # -- one tick ----------------------------------------------------------
    def command(self, positions: np.ndarray, state: ImportanceState, view: LocalView,
                now: np.ndarray | None = None, others: np.ndarray | None = None) -> Command:
        """Velocities for drones steered on ``positions`` (a flight's look-ahead) and, when it differs,
        reported at ``now``: the collision rows keep the drones apart from where they are to there.
        ``others``: other bridges' drones on the field (where they will be), which take their share of the
        centroid input's cells as they do of ``view``'s."""
        p = np.ascontiguousarray(positions, dtype=float)
        n, cfg = self.n, self.config
        terms = coverage_terms(view, state.psi, self.sigma, self.delta)
        on_plan = self.on_plan
        # a survey's end: hold, through the filter as the plan was (a real vehicle told 0 may run on: PX4's
        # velocity loop carries one on for seconds; the box and collision rows bring it back)
        holding = self.plan is not None and not on_plan and self.hold_after_plan
        planned = on_plan or holding
        level = 0.0 if planned else self.gamma(state)
        if on_plan:
            assert self.plan is not None
            u_nom = self.plan.command(p)
        elif holding:
            u_nom = self._zero
        else:
            u_nom = self.nominal.command(p, state, others) if self.nominal is not None else self._zero
        u_nom = np.ascontiguousarray(u_nom, dtype=float)
        setting = Setting(float(level), bool(planned), float(cfg.a), float(self.u_max),
                          _CLIP_CAP * self.u_max if cfg.speed_limit == "clip" else math.inf)
        barrier = barrier_rows(p, u_nom, terms, setting, self._walls, self._rows)
        if self.k:
            self._collision_rows(p, p if now is None else np.ascontiguousarray(now, dtype=float))
        h = terms.rate - level
        if planned and self._admissible(u_nom):
            # a safety filter passes an admissible nominal unchanged: the plan is flown as planned
            return Command(u=u_nom, I=terms.rate, h=h, slack=np.zeros(n), u_nom=u_nom, solved=True)
        # cost: eps |u - u_nom|^2 + rho s^2 (c - t)^2, each block divided by its own (eps + rho s^2).
        # Where rho s^2 / eps exceeds _CONDITION the u-curvature is raised, which shortens u by a
        # relative 1 / _CONDITION (3 mm/s at 3 m/s): it bounds the condition of the 2x2 problem, which
        # the barrier's slack weight would otherwise make as stiff as 1e20 far from unobserved cells
        s2 = cfg.slack_weight * barrier.s * barrier.s
        weight = cfg.nominal_weight if planned else self.weight
        kappa = 1.0 / (weight + s2)
        ps = s2 * kappa
        pe = np.maximum(weight * kappa, ps / _CONDITION)
        # with the speed polygon |u| <= u_max holds, and rows every such u meets are left out
        poly = self._walls.first_polygon_row >= 0
        u, ok = planar_qp.solve(pe, ps, u_nom, barrier.ghat, barrier.c, self._rows.normal, self._rows.bound,
                                self.u_max if poly else math.inf)
        slack = limit_speed(u, ok, barrier, self.u_max, planned)
        return Command(u=u, I=terms.rate, h=h, slack=slack, u_nom=u_nom, solved=bool(ok.all()))

    def follow(self, plan: Followed | None, dt: float) -> None:
        """Fly ``plan`` (paths and what comes after them) from its first waypoint; None: AACC."""
        self.plan = None if plan is None else PathFollower(plan.paths, self.u_max, dt)
        self.hold_after_plan = plan is not None and plan.then == "hold"

    def gamma(self, state: ImportanceState) -> float:
        """The barrier level: the configured gamma, or the automatic rule.

        gamma = "auto" asks each drone for ``auto_gamma_factor`` times the coverage rate a
        hovering drone gets over the field's average importance density at the start:
        delta * 2 pi sigma^2 * J0 / A (A the flight box). It is in units of the field's own
        importance, so it needs no tuning per field whatever the priority map's scale. With
        the default factor 2 a drone slows down only over ground twice as rich as average;
        the README's efficiency section has the measurements against the paper's gamma = 5000
        and against a level that falls with J.
        """
        if self.config.gamma != "auto":
            return float(self.config.gamma)
        return self.config.auto_gamma_factor * self.delta * 2 * np.pi * self.sigma ** 2 * state.J0 / self.box.area

    def _admissible(self, u: np.ndarray) -> bool:
        """u meets this tick's hard rows (box, collisions) and the speed limit, for every drone."""
        if np.any(np.hypot(u[:, 0], u[:, 1]) > self.u_max * (1 + 1e-9)):
            return False
        hard = np.r_[0:_ROWS_BOX, self._coll]
        return bool(np.all(np.einsum("nrd,nd->nr", self._rows.normal[:, hard], u) >= self._rows.bound[:, hard]))

    def set_obstacles(self, positions: np.ndarray, radii: np.ndarray, growth: np.ndarray | None = None,
                      ahead: np.ndarray | None = None, peer: np.ndarray | None = None) -> None:
        """Vehicles out of the partition (silent, handed over) to keep ``radii`` away from, the radii growing at
        ``growth`` m/s (a silent vehicle's possible drift); at most n_obstacles. ``peer``: drones another
        bridge flies through its own filter, which brake for ours as ours do for them (a pair's rows), seen
        at ``ahead`` at the look-ahead."""
        positions = np.asarray(positions, float).reshape(-1, 2)[:self.n_obstacles]
        k = len(positions)
        self.obstacles = positions
        self.obstacle_radius = np.asarray(radii, float).reshape(-1)[:k]
        self.obstacle_growth = np.zeros(k) if growth is None else np.asarray(growth, float).reshape(-1)[:k]
        self.obstacle_ahead = positions if ahead is None else np.asarray(ahead, float).reshape(-1, 2)[:k]
        self.obstacle_peer = np.zeros(k, bool) if peer is None else np.asarray(peer, bool).reshape(-1)[:k]

    def _nearest_rows(self, p: np.ndarray, now: np.ndarray) -> tuple[np.ndarray, ...]:
        """The k nearest of the other drones and the obstacles where they are (``now``): unit normals, p_i - p_j
        there and at the look-ahead ``p`` (N, k, 2), clearances, their growth, the rows' gains and whose the
        gap is to brake in (1: shared with a drone, 2: ours alone), (N, k) each."""
        n = self.n
        diff, dist = pairwise(now)
        ahead = pairwise(p)[0]
        clear = np.full((n, n), self.config.d_ca)
        grow = np.zeros((n, n))
        gain = np.full((n, n), self.config.collision_gain)
        alone = np.ones((n, n))          # 2 where the other does not brake: the whole gap is ours to stop in
        if self.n_obstacles:
            far = np.full((self.n_obstacles, 2), 1e6)            # unused obstacle slots: out of reach
            obs = np.vstack([self.obstacles, far[len(self.obstacles):]])
            obs_ahead = np.vstack([self.obstacle_ahead, far[len(self.obstacles):]])
            pad = np.zeros(self.n_obstacles - len(self.obstacles))
            peer = np.concatenate([self.obstacle_peer, np.zeros(len(pad), bool)])
            r = np.concatenate([self.obstacle_radius, pad])
            od = now[:, None, :] - obs[None, :, :]
            diff = np.concatenate([diff, od], axis=1)
            ahead = np.concatenate([ahead, p[:, None, :] - obs_ahead[None, :, :]], axis=1)
            dist = np.concatenate([dist, np.hypot(od[..., 0], od[..., 1])], axis=1)
            clear = np.concatenate([clear, np.broadcast_to(r, (n, self.n_obstacles))], axis=1)
            grow = np.concatenate([grow, np.broadcast_to(np.concatenate([self.obstacle_growth, pad]),
                                                         (n, self.n_obstacles))], axis=1)
            # an obstacle does not brake for us (a drone pair shares the braking): approach it gently; another
            # bridge's drone does, as ours
            gentle = min(self.config.collision_gain, _OBSTACLE_GAIN)
            gain = np.concatenate([gain, np.broadcast_to(np.where(peer, self.config.collision_gain, gentle),
                                                         (n, self.n_obstacles))], axis=1)
            alone = np.concatenate([alone, np.broadcast_to(np.where(peer, 1.0, 2.0), (n, self.n_obstacles))], axis=1)
        nb = np.argsort(dist, axis=1)[:, :self.k]
        rows = np.arange(n)[:, None]
        r = np.maximum(np.take_along_axis(dist, nb, axis=1), 1e-9)
        D = np.take_along_axis(clear, nb, axis=1)
        Ddot = np.take_along_axis(grow, nb, axis=1)
        a_c = np.take_along_axis(gain, nb, axis=1)
        rel = diff[rows, nb]                                       # (N, k, 2) p_i - p_j
        return rel / r[..., None], rel, ahead[rows, nb], D, Ddot, a_c, np.take_along_axis(alone, nb, axis=1)

    def _collision_rows(self, p: np.ndarray, now: np.ndarray) -> None:
        """For the k nearest neighbours j (drones and obstacles):
        n_ij . u_i >= -a_c (d_ij^2 - D_j^2) / (2 d_ij), D_j = d_ca for a drone, an obstacle's own, d_ij the
        least distance from ``now`` to ``p`` (rows.pair_rows)."""
        if not self.n_obstacles and self.k == self.n - 1:    # every other drone, one clearance
            pair_rows(p, now, self.config.d_ca, self.config.collision_gain, self._brake, self._delay, self._inner,
                      self._rows, self._coll.start)
            return
        unit, rel, ahead, D, Ddot, a_c, alone = self._nearest_rows(p, now)
        self._rows.normal[:, self._coll] = unit
        rel, ahead, D, Ddot, a_c, alone = (np.ascontiguousarray(x, dtype=float)
                                           for x in (rel, ahead, D, Ddot, a_c, alone))
        self._rows.bound[:, self._coll] = neighbour_demands(rel, ahead, D, Ddot, a_c, alone, self._brake,
                                                            self._delay, self._inner)


def safety_filter(m: Mission, flight_box: Box, n: int, nominal: CentroidNominal | None = None,
                  flight: FlightConfig | None = None, obstacles: int = 0) -> CoverageController:
    """The one way a run builds its controller and safety filter (box, collisions, speed limit): the mission's
    for simulate, and for a flight (and the planner's rollouts of one) with the flight's collision margin
    added to d_ca and its braking limit, since real vehicles lag their setpoints and brake at a bounded rate.
    The dense reference (sim/reference.py) builds its own on purpose: it is the independent check."""
    mc = m.controller
    if flight is not None:
        mc = mc.model_copy(update={"d_ca": mc.d_ca + flight.collision_margin,
                                   "brake_decel": mc.brake_decel or flight.brake_decel,
                                   "brake_delay": max(mc.brake_delay, flight.brake_delay)})
    return CoverageController(mc, m.sensing, m.fleet.u_max, flight_box, n, nominal, obstacles=obstacles)
