"""The drones' QPs solved exactly: each is a convex function of one velocity in the plane.

Per drone, with the barrier's speed t eliminated at its optimum t = min(c, g_hat . u):

    f(u) = pe |u - u_nom|^2 + ps max(0, c - g_hat . u)^2      s.t.  a_r . u >= b_r,  r = 1..R

f is C^1 and strictly convex (pe > 0). On either side of the line g_hat . u = c it is a quadratic,
A = pe |u - u_nom|^2 or B = A + ps (c - g_hat . u)^2, and at that line A and B have the same
gradient. Its minimiser over the polygon lies inside it, on one edge or at a vertex, and is there
the stationary point of A or of B on that face's line. So the candidates are the unconstrained
minimisers of A and B, their minimisers on each row's line, and the intersection of every pair of
rows; the feasible one with the least f is the solution, to rounding, with no iteration, tolerance
or warm start. An iterative solver (OSQP, before) took most of a tick, set its worst case, and
stopped up to 8 degrees off the optimum where the speed polygon makes it flat.

The enumeration is compiled (numba): in numpy its few thousand candidates per tick cost more in
array calls than the arithmetic.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_PARALLEL = 1e-12      # |a_r x a_s| below this: the two rows' lines do not meet in a vertex
_FEASIBLE = 1e-9       # a candidate may miss a row by this much (relative to 1 + |b_r|): rounding
_IMPLIED = 1e-9        # a row a . u >= b with b < -(1 + this) bound |a| is met by every |u| <= bound


@njit(cache=True, nogil=True)
def _cost(x: float, y: float, pe: float, ps: float, ux: float, uy: float, gx: float, gy: float, c: float,
          ra: np.ndarray, rb: np.ndarray, m: int) -> float:
    """f at (x, y) if it meets the first m rows, else inf (NaN candidates fail every row)."""
    for r in range(m):
        if not ra[r, 0] * x + ra[r, 1] * y - rb[r] >= -_FEASIBLE * (1.0 + abs(rb[r])):
            return math.inf
    dx, dy = x - ux, y - uy
    miss = max(c - gx * x - gy * y, 0.0)
    return pe * (dx * dx + dy * dy) + ps * miss * miss


@njit("void(f8[::1], f8[::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[:, :, ::1], f8[:, ::1], f8, f8[:, ::1], b1[::1])",
      cache=True, nogil=True)
def _solve(pe: np.ndarray, ps: np.ndarray, u_nom: np.ndarray, ghat: np.ndarray, c: np.ndarray, a: np.ndarray,
           b: np.ndarray, bound: float, u: np.ndarray, ok: np.ndarray) -> None:
    n, rows = b.shape
    ra = np.empty((rows, 2))
    rb = np.empty(rows)
    for i in range(n):
        m = 0
        for r in range(rows):           # rows the speed bound already implies cannot bind: left out
            norm = math.hypot(a[i, r, 0], a[i, r, 1])
            if norm == 0.0 and b[i, r] <= 0.0:
                continue
            if b[i, r] < -(1.0 + _IMPLIED) * bound * norm:
                continue
            ra[m, 0], ra[m, 1], rb[m] = a[i, r, 0], a[i, r, 1], b[i, r]
            m += 1
        ux, uy, c_i, pe_i, ps_i = u_nom[i, 0], u_nom[i, 1], c[i], pe[i], ps[i]
        gx, gy = (ghat[i, 0], ghat[i, 1]) if ps_i > 0.0 else (1.0, 0.0)     # any unit vector where B = A
        theta = pe_i / (pe_i + ps_i)
        gu = gx * ux + gy * uy
        k = ps_i * (c_i - gu) / (pe_i + ps_i)
        bx, by = ux + gx * k, uy + gy * k               # B's minimiser: along g_hat, c and g.u_nom averaged
        x, y = (ux, uy) if gu >= c_i or ps_i == 0.0 else (bx, by)     # where f itself is least
        if _cost(x, y, pe_i, ps_i, ux, uy, gx, gy, c_i, ra, rb, m) < math.inf:
            u[i, 0], u[i, 1], ok[i] = x, y, True
            continue
        best, sx, sy = math.inf, 0.0, 0.0
        for r in range(m):
            ax, ay, br = ra[r, 0], ra[r, 1], rb[r]
            # minimisers on the row's line: x0 + M a (b - a.x0) / (a.M a), M proportional to the inverse
            # Hessian (A: identity; B: g_perp g_perp^T + theta g g^T, no difference of near-equal terms)
            den = ax * ax + ay * ay
            if den > 0.0:
                s = (br - ax * ux - ay * uy) / den
                f = _cost(ux + ax * s, uy + ay * s, pe_i, ps_i, ux, uy, gx, gy, c_i, ra, rb, m)
                if f < best:
                    best, sx, sy = f, ux + ax * s, uy + ay * s
            ag, ap = ax * gx + ay * gy, -ax * gy + ay * gx
            mx, my = -gy * ap + theta * ag * gx, gx * ap + theta * ag * gy
            den = ax * mx + ay * my
            if den > 0.0 and ps_i > 0.0:
                s = (br - ax * bx - ay * by) / den
                f = _cost(bx + mx * s, by + my * s, pe_i, ps_i, ux, uy, gx, gy, c_i, ra, rb, m)
                if f < best:
                    best, sx, sy = f, bx + mx * s, by + my * s
            for q in range(r + 1, m):
                det = ax * ra[q, 1] - ay * ra[q, 0]
                if abs(det) <= _PARALLEL:
                    continue
                x = (br * ra[q, 1] - rb[q] * ay) / det
                y = (ax * rb[q] - ra[q, 0] * br) / det
                f = _cost(x, y, pe_i, ps_i, ux, uy, gx, gy, c_i, ra, rb, m)
                if f < best:
                    best, sx, sy = f, x, y
        ok[i] = best < math.inf
        u[i, 0], u[i, 1] = (sx, sy) if ok[i] else (0.0, 0.0)


def solve(pe: np.ndarray, ps: np.ndarray, u_nom: np.ndarray, ghat: np.ndarray, c: np.ndarray,
          a: np.ndarray, b: np.ndarray, bound: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """Minimisers (N, 2) of f over each drone's rows a (N, R, 2) . u >= b (N, R), and which drones' rows can
    be met at all (N,); a drone whose rows cannot be met gets u = 0. pe > 0 and ps >= 0 (N,), u_nom and g_hat
    (N, 2) with |g_hat| 1 or 0 (then ps = 0), c (N,). ``bound``: the rows keep |u| <= bound (a speed polygon
    among them), so rows every such u meets are left out of the enumeration."""
    n = len(b)
    u = np.empty((n, 2))
    ok = np.empty(n, dtype=np.bool_)
    _solve(np.ascontiguousarray(pe, float), np.ascontiguousarray(ps, float), np.ascontiguousarray(u_nom, float),
           np.ascontiguousarray(ghat, float), np.ascontiguousarray(c, float), np.ascontiguousarray(a, float),
           np.ascontiguousarray(b, float), float(bound), u, ok)
    return u, ok
