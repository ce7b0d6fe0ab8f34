"""zeta convention, phi -> psi compression and phi on demand."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission.coverage.grid import Grid
from mission.coverage.importance import ImportanceState
from mission.coverage.neighbourhood import Stencil
from mission.coverage.viewpoints import AngleBins, VirtualField, zeta


def test_target_seen_from_its_east_maps_east():
    x, y = zeta(3.0, 4.0, 0.0, 0.0, math.radians(45), z_c=10.0)
    assert x > 3.0 and abs(y - 4.0) < 1e-12
    assert abs(x - 13.0) < 1e-9          # 10 m up at 45 deg: 10 m away
    x, y = zeta(3.0, 4.0, 0.0, math.pi / 2, math.radians(60), z_c=10.0)
    assert y > 4.0 and abs(x - 3.0) < 1e-9


def test_seen_from_straight_above_maps_onto_itself():
    x, y = zeta(3.0, 4.0, 1.5, 1.234, math.pi / 2, z_c=10.0)
    assert abs(x - 3.0) < 1e-9 and abs(y - 4.0) < 1e-9


def test_taller_targets_map_closer():
    far = zeta(0.0, 0.0, 0.0, 0.0, 1.0, 10.0)[0]
    near = zeta(0.0, 0.0, 4.0, 0.0, 1.0, 10.0)[0]
    assert 0 < near < far


def _brute_compress(vf: VirtualField, grid: Grid):
    psi = np.zeros(grid.shape)
    dropped = 0.0
    g = vf.ground
    for ix in range(g.nx):
        for iy in range(g.ny):
            for th in vf.bins.azimuth:
                for tv in vf.bins.elevation:
                    m = vf.phi0[ix, iy] * vf.cell_volume
                    z = vf.target_z if np.ndim(vf.target_z) == 0 else vf.target_z[ix, iy]
                    zx, zy = zeta(g.xc[ix], g.yc[iy], z, th, tv, vf.z_c)
                    kx = math.floor((zx - grid.x0) / grid.cx)
                    ky = math.floor((zy - grid.y0) / grid.cy)
                    if 0 <= kx < grid.nx and 0 <= ky < grid.ny:
                        psi[kx, ky] += m
                    else:
                        dropped += m
    return psi.ravel(), dropped


@pytest.mark.parametrize("cell, heights", [
    ((0.7, 0.8), False),     # drone cells a little larger than the ground's: runs of one or two ground cells
    ((0.2, 0.3), False),     # smaller: drone cells no ground cell lands in (not consecutive)
    ((1.6, 1.1), False),     # much larger: long runs
    ((0.7, 0.8), True),      # a height per target: the general path, in tiny chunks
])
def test_compression_equals_brute_force(rng, cell, heights):
    ground = Grid(0, 0, 0.5, 0.5, 6, 5)
    z = rng.random((6, 5)) * 2.0 if heights else 0.0
    vf = VirtualField(ground, rng.random((6, 5)) * 255, AngleBins(8, 3, math.radians(10)), z_c=4.0, target_z=z)
    cx, cy = cell
    grid = Grid(-1.0, -0.5, cx, cy, int(4.9 / cx), int(4.4 / cy))     # too small on purpose: some mass drops
    comp = vf.compress(grid, chunk=37)
    psi, dropped = _brute_compress(vf, grid)
    np.testing.assert_allclose(comp.psi0, psi, rtol=1e-12, atol=1e-12)
    assert dropped > 0
    assert abs(comp.dropped - dropped) < 1e-9 * comp.total


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), pad=st.floats(0.0, 6.0), z_c=st.floats(2.0, 20.0))
def test_compression_conserves_mass(seed, pad, z_c):
    r = np.random.default_rng(seed)
    nx, ny = r.integers(2, 15, size=2)
    ground = Grid(0, 0, 0.3, 0.3, int(nx), int(ny))
    phi0 = r.random((nx, ny)) * 255 * (r.random((nx, ny)) > 0.3)
    vf = VirtualField(ground, phi0, AngleBins(12, 4, math.radians(8)), z_c=z_c)
    grid = Grid.covering(ground.box.expanded(pad), 0.75, 0.77)
    comp = vf.compress(grid)
    kept = comp.psi0.sum()
    assert np.all(comp.psi0 >= 0)
    assert math.isclose(kept + comp.dropped, comp.total, rel_tol=1e-9, abs_tol=1e-9)
    assert math.isclose(comp.total, phi0.sum() * vf.cell_volume * vf.bins.count, rel_tol=1e-9, abs_tol=1e-9)
    if pad >= vf.reach + 0.3:
        assert comp.dropped <= 1e-9 * max(comp.total, 1)


def test_default_padding_drops_nothing_on_the_preset():
    from mission.config import load_mission
    from mission.sources import scenario_for

    sc = scenario_for(load_mission(preset="ifac2022"))
    assert sc.vfield.size == 325 * 200 * 300            # m = 1.95e7 as in the seed
    assert sc.compression.dropped_fraction <= 0.005


def test_phi_on_demand_equals_full_5d_integration(rng):
    """Integrate every virtual cell on its own and compare with phi rebuilt from psi."""
    ground = Grid(0, 0, 0.5, 0.5, 8, 8)
    bins = AngleBins(10, 3, math.radians(10))
    vf = VirtualField(ground, rng.random((8, 8)) * 255, bins, z_c=3.0)
    grid = Grid.covering(ground.box.expanded(vf.reach + 0.5), 0.6, 0.6)
    comp = vf.compress(grid)
    state = ImportanceState(grid, comp.psi0, delta=2.0)
    stencil = Stencil(grid, sigma=0.8)
    # the full field: every virtual cell with its own value, decayed at its own drone cell
    g = ground
    xs, ys, th, tv = np.meshgrid(g.xc, g.yc, bins.azimuth, bins.elevation, indexing="ij")
    zx, zy = zeta(xs, ys, 0.0, th, tv, vf.z_c)
    kx, ky, inside = grid.cell_of(zx, zy)
    assert inside.all()
    X = grid.centres()[kx * grid.ny + ky]
    full = np.broadcast_to(vf.phi0[:, :, None, None], xs.shape).copy()
    p = np.array([[1.0, 1.0], [3.0, 2.5]])
    for _step in range(60):
        view = stencil.view(p)
        state.decay(view, 0.05)
        d2 = np.stack([((X - q) ** 2).sum(-1) for q in p])
        lmax = np.exp(-d2 / (2 * 0.8 ** 2)).max(axis=0)
        lmax[lmax < 1e-12] = 0.0   # the stencil's cut-off
        full *= np.exp(-2.0 * lmax * 0.05)
        p = p + np.array([[0.04, 0.03], [-0.02, 0.01]])
    pts = np.array([[g.xc[i], g.yc[j], 0.0] for i in range(0, 8, 3) for j in range(0, 8, 3)])
    phi = vf.phi(pts, grid, comp.psi0, state.psi)
    expect = np.array([full[i, j] for i in range(0, 8, 3) for j in range(0, 8, 3)])
    np.testing.assert_allclose(phi, expect, rtol=1e-9, atol=1e-12)
    # and psi is the compressed full field
    assert math.isclose(state.J, (full * vf.cell_volume).sum(), rel_tol=1e-9)
    assert not np.allclose(phi, vf.phi0[0, 0])   # something was observed
