"""The exact planar QP against CVXOPT on random problems, and the cases an iterative solver got wrong."""
import numpy as np
import pytest
from cvxopt import matrix, solvers

from mission.coverage.planar_qp import solve


def _random_problems(rng, n=300, rows=12):
    a = rng.normal(size=(n, rows, 2))
    a /= np.linalg.norm(a, axis=2, keepdims=True)
    inside = rng.normal(size=(n, 2))
    b = np.einsum("nrd,nd->nr", a, inside) - rng.exponential(1.0, size=(n, rows))
    b[: n // 10] += 3.0                                   # some whose rows cannot all be met
    a[n // 10: n // 5, 1] = -a[n // 10: n // 5, 0]        # parallel and opposite rows
    b[n // 10: n // 5, 1] = -b[n // 10: n // 5, 0] - 0.5
    ghat = rng.normal(size=(n, 2))
    ghat /= np.linalg.norm(ghat, axis=1, keepdims=True)
    pe = 10 ** rng.uniform(-4, 0, n)
    ps = 1 - pe
    ps[::7], ghat[::7] = 0.0, 0.0                         # no gradient: B = A
    return pe, ps, rng.normal(size=(n, 2)) * 2, ghat, rng.normal(size=n) * 3, a, b


def _cvxopt(pe, ps, u_nom, ghat, c, a, b):
    """The QP in (u, t): min pe |u - u_nom|^2 + ps (c - t)^2 s.t. g_hat.u >= t, a.u >= b."""
    solvers.options.update(show_progress=False, abstol=1e-10, reltol=1e-10, feastol=1e-10)
    P = matrix(np.diag([2 * pe, 2 * pe, 2 * ps + 1e-12]))
    q = matrix(np.array([-2 * pe * u_nom[0], -2 * pe * u_nom[1], -2 * ps * c]))
    G = np.vstack([[-ghat[0], -ghat[1], 1.0], np.c_[-a, np.zeros(len(a))]])
    try:
        sol = solvers.qp(P, q, matrix(G), matrix(np.r_[0.0, -b]))
    except (ValueError, ArithmeticError):                 # CVXOPT's own failure on some infeasible ones
        return None
    return np.array(sol["x"]).ravel()[:2] if sol["status"] == "optimal" else None


def test_the_planar_qp_is_the_qp_cvxopt_solves(rng):
    pe, ps, u_nom, ghat, c, a, b = _random_problems(rng)
    u, ok = solve(pe, ps, u_nom, ghat, c, a, b)
    compared = refused = close = 0
    for i in range(len(b)):
        ref = _cvxopt(pe[i], ps[i], u_nom[i], ghat[i], c[i], a[i], b[i])
        if ref is None:
            assert not ok[i] and np.all(u[i] == 0.0), i    # rows that cannot be met: the drone holds
            refused += 1
        else:
            assert ok[i], i
            # where the cost is nearly flat CVXOPT stops short: ours meets the rows and costs no more
            assert np.min(a[i] @ u[i] - b[i]) >= -1e-9
            f = [pe[i] * np.sum((x - u_nom[i]) ** 2) + ps[i] * max(0.0, c[i] - ghat[i] @ x) ** 2 for x in (u[i], ref)]
            assert f[0] <= f[1] * (1 + 1e-9) + 1e-12, i
            np.testing.assert_allclose(u[i], ref, atol=1e-3)
            close += bool(np.allclose(u[i], ref, atol=1e-6))
            compared += 1
    assert compared >= 200 and refused >= 20 and close >= 0.9 * compared


def test_rows_the_speed_bound_implies_change_nothing(rng):
    pe, ps, u_nom, ghat, c, a, b = _random_problems(rng, n=100)
    m = 16                                                # a speed polygon of radius 1 among the rows
    ang = np.linspace(0, 2 * np.pi, m, endpoint=False)
    poly = -np.stack([np.cos(ang), np.sin(ang)], axis=1)
    a = np.concatenate([np.broadcast_to(poly, (100, m, 2)), a, np.zeros((100, 2, 2))], axis=1)
    b = np.concatenate([np.full((100, m), -np.cos(np.pi / m)), b - 2.0, np.full((100, 2), -1.0)], axis=1)
    full, ok_full = solve(pe, ps, u_nom, ghat, c, a, b)
    pruned, ok_pruned = solve(pe, ps, u_nom, ghat, c, a, b, bound=1.0)
    np.testing.assert_array_equal(ok_full, ok_pruned)
    np.testing.assert_allclose(pruned, full, atol=1e-12)
    assert np.all(np.hypot(*full.T) <= 1.0 + 1e-12)


@pytest.mark.parametrize("heading", [0.0, 0.131, 1.0, 2.5, -2.9])
def test_a_saturated_drone_flies_along_the_gradient_at_the_polygon_edge(heading):
    """The barrier asks 77 m/s along g_hat; the polygon (5 m/s, 16 sides) has an edge facing g_hat, on which
    g_hat.u is the same everywhere: the least |u| there is its midpoint, along g_hat. OSQP stopped up to 8
    degrees off it, near a vertex."""
    m, u_max = 16, 5.0
    g = np.array([[np.cos(heading), np.sin(heading)]])
    ang = heading + 2 * np.pi * np.arange(m) / m
    a = -np.stack([np.cos(ang), np.sin(ang)], axis=1)[None]
    b = np.full((1, m), -u_max * np.cos(np.pi / m))
    u, ok = solve(np.array([1e-3]), np.array([1.0]), np.zeros((1, 2)), g, np.array([77.0]), a, b, bound=u_max)
    assert ok[0]
    np.testing.assert_allclose(u[0], u_max * np.cos(np.pi / m) * g[0], atol=1e-12)
