"""The field frame's geodesy (PROJ's topocentric conversion) against pymap3d, an independent implementation."""
import numpy as np
import pymap3d
import pytest

from mission.frames import FieldFrame, enu_to_geodetic, geodetic_to_enu


@pytest.mark.parametrize("origin", [(44.5906, 7.4917, 590.0), (-33.9, 151.2, 12.0), (69.6, 18.9, 0.0)])
def test_topocentric_equals_pymap3d_both_ways(origin):
    rng = np.random.default_rng(5)
    e, n, u = rng.uniform(-1500, 1500, 200), rng.uniform(-1500, 1500, 200), rng.uniform(-20, 150, 200)
    lat, lon, alt = enu_to_geodetic(e, n, u, origin)
    lat2, lon2, alt2 = pymap3d.enu2geodetic(e, n, u, *origin)
    assert np.abs(lat - lat2).max() < 1e-11 and np.abs(lon - lon2).max() < 1e-11 and np.abs(alt - alt2).max() < 1e-6
    back = np.array(geodetic_to_enu(lat, lon, alt, origin))
    assert np.abs(back - np.array([e, n, u])).max() < 1e-6


def test_scalars_broadcasting_and_nan_as_the_callers_pass_them():
    o = (44.5906, 7.4917, 590.0)
    e, n, u = geodetic_to_enu(44.5910, 7.4920, 600.0, o)
    assert isinstance(e, float) and np.allclose((e, n, u), pymap3d.geodetic2enu(44.5910, 7.4920, 600.0, *o))
    e, n = np.array([1.0, 2.0]), np.array([3.0, 4.0])
    ours, theirs = enu_to_geodetic(e, n, 0.0, o), pymap3d.enu2geodetic(e, n, 0.0, *o)     # a scalar height
    assert ours[0].shape == (2,) and np.allclose(ours[:2], theirs[:2], rtol=0, atol=1e-11)
    assert np.allclose(ours[2], theirs[2], rtol=0, atol=1e-6)
    xyz = FieldFrame(o, 30.0).to_field(np.array([[44.5910, np.nan]]), np.array([[7.4920, 7.5]]),
                                       np.array([[600.0, 600.0]]))
    assert xyz.shape == (1, 2, 3) and np.isfinite(xyz[0, 0]).all() and np.isnan(xyz[0, 1]).all()
