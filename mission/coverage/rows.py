"""The CBF-QP's rows, compiled: the coverage terms and the barrier row scaled to speeds, the box and speed
polygon rows, the collision rows and the final speed cut (mission.coverage.controller's docstring has the
problem). Each kernel takes named groups of arrays and is called through the typed function after it.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np
from numba import njit

from mission.coverage.neighbourhood import LocalView

_COLLISION_MARGIN = 1e-3


class Terms(NamedTuple):
    """Each drone's coverage terms (the module's docstring): the rate I_i, its gradient g_i and the drift."""

    rate: np.ndarray     # (N,) I_i
    grad: np.ndarray     # (N, 2) g_i
    drift: np.ndarray    # (N,)


class Rows(NamedTuple):
    """Each drone's hard rows normal . u >= bound: box (4), speed polygon (m), collisions (k)."""

    normal: np.ndarray   # (N, R, 2)
    bound: np.ndarray    # (N, R)


class Barrier(NamedTuple):
    """The coverage row scaled to speeds: g_hat, s = |g|, b = -drift - a (I - level) and the speed c = b / s
    it asks along g_hat, clipped to [-u_max, c_cap]."""

    ghat: np.ndarray     # (N, 2)
    c: np.ndarray        # (N,)
    s: np.ndarray        # (N,)
    b: np.ndarray        # (N,)


class Setting(NamedTuple):
    """This tick's barrier: its level, whether a plan's nominal is filtered (then no coverage demand), the
    class-K gain a, the speed limit and the cap on c."""

    level: float
    planned: bool
    a: float
    u_max: float
    c_cap: float


class Walls(NamedTuple):
    """The flight box's rows: the box (x0, x1, y0, y1), their gain and the most they may ask (inside the
    polygon); the polygon's first row (-1: none) and its normals' turn (cos, sin of 2 pi j / m)."""

    box: np.ndarray
    gain: float
    inner: float
    first_polygon_row: int
    cos_m: np.ndarray
    sin_m: np.ndarray


def _signature(*examples: object) -> tuple:
    """numba types of example arguments: a kernel taking named groups is compiled for exactly these."""
    return tuple(numba.typeof(e) for e in examples)


_F1, _F2, _F3 = np.zeros(1), np.zeros((1, 2)), np.zeros((1, 1, 2))
_I2, _B2 = np.zeros((1, 1), np.int64), np.zeros((1, 1), np.bool_)
_COVERAGE_TERMS = numba.types.void(*_signature(LocalView(_I2, _B2, _F2, _F2, _F2, _B2), _F1, 0.0, 0.0,
                                               Terms(_F1, _F2, _F1)))


@njit(_COVERAGE_TERMS, cache=True, nogil=True)
def _coverage_terms(view: LocalView, psi: np.ndarray, sigma: float, delta: float, out: Terms) -> None:
    n, size = view.idx.shape
    for i in range(n):
        sw = swx = swy = swl = 0.0
        for s in range(size):
            li = view.l[i, s]
            if li != 0.0:
                w = li * psi[view.idx[i, s]]
                sw += w
                swx += w * view.dx[i, s]
                swy += w * view.dy[i, s]
                swl += w * li
        out.rate[i] = delta * sw
        out.grad[i, 0] = -(delta / sigma ** 2) * swx
        out.grad[i, 1] = -(delta / sigma ** 2) * swy
        out.drift[i] = -delta ** 2 * swl


def coverage_terms(view: LocalView, psi: np.ndarray, sigma: float, delta: float) -> Terms:
    """I_i, g_i (N, 2) and drift_i from the drones' local views."""
    n = len(view.idx)
    out = Terms(np.empty(n), np.empty((n, 2)), np.empty(n))
    _coverage_terms(view, np.ascontiguousarray(psi, dtype=float), float(sigma), float(delta), out)
    return out

_BARRIER_ROWS = numba.types.void(*_signature(
    _F2, _F2, Terms(_F1, _F2, _F1), Setting(0.0, False, 0.0, 0.0, 0.0), Walls(_F1, 0.0, 0.0, 0, _F1, _F1),
    Rows(_F3, _F2), Barrier(_F2, _F1, _F1, _F1)))


@njit(_BARRIER_ROWS, cache=True, nogil=True)
def _barrier_rows(p: np.ndarray, u_nom: np.ndarray, terms: Terms, setting: Setting, walls: Walls, rows: Rows,
                  out: Barrier) -> None:
    """Per drone: the scaled coverage row ``out`` (Barrier); the speed polygon's rows, turned so that an edge
    faces g_hat (u_nom on a plan, or where g = 0): a saturated drone then moves along the gradient, not
    towards the nearest vertex; the box rows u_x + a_b (x - x0) >= 0, -u_x + a_b (x1 - x) >= 0 (and y),
    their demands kept inside the polygon."""
    first = walls.first_polygon_row
    for i in range(len(p)):
        gx, gy = terms.grad[i, 0], terms.grad[i, 1]
        out.s[i] = math.hypot(gx, gy)
        out.b[i] = -terms.drift[i] - setting.a * (terms.rate[i] - setting.level)
        inv = 1.0 / out.s[i] if out.s[i] > 0.0 else 0.0
        out.ghat[i, 0], out.ghat[i, 1] = gx * inv, gy * inv
        out.c[i] = -setting.u_max if setting.planned else min(max(out.b[i] * inv, -setting.u_max), setting.c_cap)
        if first >= 0:
            dx, dy = (gx, gy) if out.s[i] > 0.0 and not setting.planned else (u_nom[i, 0], u_nom[i, 1])
            r = math.hypot(dx, dy)
            cx, cy = (dx / r, dy / r) if r > 0.0 else (1.0, 0.0)
            for j in range(len(walls.cos_m)):          # the normal at angle(d) + 2 pi j / m, outwards
                rows.normal[i, first + j, 0] = -(cx * walls.cos_m[j] - cy * walls.sin_m[j])
                rows.normal[i, first + j, 1] = -(cy * walls.cos_m[j] + cx * walls.sin_m[j])
        for k in range(2):
            rows.bound[i, 2 * k] = min(-walls.gain * (p[i, k] - walls.box[2 * k]), walls.inner)
            rows.bound[i, 2 * k + 1] = min(-walls.gain * (walls.box[2 * k + 1] - p[i, k]), walls.inner)


def barrier_rows(p: np.ndarray, u_nom: np.ndarray, terms: Terms, setting: Setting, walls: Walls,
                 rows: Rows) -> Barrier:
    """The coverage row of each drone at ``p``, and its box and polygon rows written into ``rows``."""
    n = len(p)
    out = Barrier(np.empty((n, 2)), np.empty(n), np.empty(n), np.empty(n))
    _barrier_rows(p, u_nom, terms, setting, walls, rows, out)
    return out


@njit("f8(f8, f8, f8, f8)", cache=True, nogil=True)      # typed: the lane-mission watch calls it from Python too
def least_distance(rx: float, ry: float, ax: float, ay: float) -> float:
    """The least |r| on the segment from r to a (at least 1e-9)."""
    ex, ey = ax - rx, ay - ry
    ee = ex * ex + ey * ey
    s = min(max(-(rx * ex + ry * ey) / ee, 0.0), 1.0) if ee > 0.0 else 0.0
    return max(math.hypot(rx + s * ex, ry + s * ey), 1e-9)


@njit(cache=True, nogil=True)
def _demand(d: float, D: float, Ddot: float, gain: float, alone: float, brake: float, delay: float,
            inner: float) -> float:
    """What a collision row asks of n . u_i at least distance d: -a_c (d^2 - D^2 (1 + margin)) / (2 d), inside
    the clearance D a speed to back out; a clearance growing at Ddot is kept pace with (d h / dt of D^2);
    with a finite ``brake`` (m/s2) no faster approach than stops in the drone's share of the gap (``alone``
    2: the other does not brake, 1: it does), after running on for ``delay`` s before braking starts:
    v delay + v^2 / 2 brake <= alone (d - D) / 2; kept inside the polygon (``inner``), so the block stays
    feasible."""
    need = -gain * (d * d - D * D * (1 + _COLLISION_MARGIN)) / (2 * d) + D * Ddot * (1 + _COLLISION_MARGIN) / d
    if brake < math.inf:
        run_on = brake * delay
        need = max(need, run_on - math.sqrt(run_on * run_on + alone * brake * max(d - D, 0.0)))
    return min(need, inner)


@njit("void(f8[:, :, ::1], f8[:, :, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8, f8, f8, "
      "f8[:, ::1])", cache=True, nogil=True)
def _neighbour_demands(rel: np.ndarray, ahead: np.ndarray, D: np.ndarray, Ddot: np.ndarray, gain: np.ndarray,
                       alone: np.ndarray, brake: float, delay: float, inner: float, out: np.ndarray) -> None:
    """_demand for each drone's chosen neighbours (N, k): rel = p_i - p_j where they are, ahead the same at
    the look-ahead."""
    n, k = D.shape
    for i in range(n):
        for q in range(k):
            d = least_distance(rel[i, q, 0], rel[i, q, 1], ahead[i, q, 0], ahead[i, q, 1])
            out[i, q] = _demand(d, D[i, q], Ddot[i, q], gain[i, q], alone[i, q], brake, delay, inner)


@njit("void(f8[:, ::1], f8[:, ::1], f8, f8, f8, f8, f8, f8[:, :, ::1], f8[:, ::1], i8)", cache=True, nogil=True)
def _pair_rows(p: np.ndarray, now: np.ndarray, d_ca: float, gain: float, brake: float, delay: float, inner: float,
               normal: np.ndarray, bound: np.ndarray, start: int) -> None:
    """The collision rows against every other drone j, from column ``start``: n_ij . u_i >= _demand(d_ij). n_ij
    is the direction from j to i where they are (``now``); d_ij the least distance on the way to where the
    command is aimed (``p``, a look-ahead): two drones closing head-on brake for where they will be, and a
    look-ahead that has already passed them through each other cannot turn the row round."""
    n = len(p)
    for i in range(n):
        q = start
        for j in range(n):
            if j != i:
                rx, ry = now[i, 0] - now[j, 0], now[i, 1] - now[j, 1]
                d = least_distance(rx, ry, p[i, 0] - p[j, 0], p[i, 1] - p[j, 1])
                r = max(math.hypot(rx, ry), 1e-9)
                normal[i, q, 0], normal[i, q, 1] = rx / r, ry / r
                bound[i, q] = _demand(d, d_ca, 0.0, gain, 1.0, brake, delay, inner)
                q += 1


_LIMIT_SPEED = numba.types.void(*_signature(_F2, np.zeros(1, np.bool_), Barrier(_F2, _F1, _F1, _F1), 0.0, False,
                                             _F1))


@njit(_LIMIT_SPEED, cache=True, nogil=True)
def _limit_speed(u: np.ndarray, ok: np.ndarray, barrier: Barrier, u_max: float, planned: bool,
                 slack: np.ndarray) -> None:
    """|u| <= u_max (the "clip" mode's cut; the polygon keeps it already), and the slack w = s (c - t) with
    the barrier's speed t = min(c, g_hat . u) (a drone whose rows could not be met holds: t = 0)."""
    for i in range(len(u)):
        speed = math.hypot(u[i, 0], u[i, 1])
        if speed > u_max:
            u[i, 0] *= u_max / speed
            u[i, 1] *= u_max / speed
        if not planned:
            gu = barrier.ghat[i, 0] * u[i, 0] + barrier.ghat[i, 1] * u[i, 1]
            t = min(barrier.c[i], gu) if ok[i] else 0.0
            slack[i] = max(barrier.b[i] - barrier.s[i] * t, 0.0)


def pair_rows(p: np.ndarray, now: np.ndarray, d_ca: float, gain: float, brake: float, delay: float, inner: float,
              rows: Rows, start: int) -> None:
    """The collision rows against every other drone, written into ``rows`` from column ``start``."""
    _pair_rows(p, now, float(d_ca), float(gain), float(brake), float(delay), float(inner), rows.normal, rows.bound,
               int(start))


def neighbour_demands(rel: np.ndarray, ahead: np.ndarray, D: np.ndarray, Ddot: np.ndarray, gain: np.ndarray,
                      alone: np.ndarray, brake: float, delay: float, inner: float) -> np.ndarray:
    """What the collision rows against each drone's chosen neighbours ask (N, k)."""
    out = np.empty(D.shape)
    _neighbour_demands(rel, ahead, D, Ddot, gain, alone, float(brake), float(delay), float(inner), out)
    return out


def limit_speed(u: np.ndarray, ok: np.ndarray, barrier: Barrier, u_max: float, planned: bool) -> np.ndarray:
    """u cut to u_max in place; the slack of each drone's coverage row (0 on a plan)."""
    slack = np.zeros(len(u))
    _limit_speed(u, ok, barrier, float(u_max), bool(planned), slack)
    return slack
