"""The robot's WGS-84 conversions (``firmware_py.kernel.geodesy``) against pymap3d's."""

import numpy as np
import pymap3d
import pytest

from firmware_py.kernel import geodesy


def test_conversions_equal_pymap3ds_over_the_globe():
    rng = np.random.default_rng(5)
    for _ in range(500):
        lat0, lon0, alt0 = rng.uniform(-89.0, 89.0), rng.uniform(-180.0, 180.0), rng.uniform(-100.0, 3000.0)
        e, n, u = rng.uniform(-5000.0, 5000.0), rng.uniform(-5000.0, 5000.0), rng.uniform(-50.0, 50.0)
        ours = geodesy.enu2geodetic(e, n, u, lat0, lon0, alt0)
        ref = pymap3d.enu2geodetic(e, n, u, lat0, lon0, alt0)
        assert ours[0] == pytest.approx(float(ref[0]), abs=1e-9)
        assert (ours[1] - float(ref[1]) + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-9)
        assert ours[2] == pytest.approx(float(ref[2]), abs=1e-6)
        back = geodesy.geodetic2enu(*ours, lat0, lon0, alt0)
        ref_back = pymap3d.geodetic2enu(*ref, lat0, lon0, alt0)
        np.testing.assert_allclose(back, (e, n, u), atol=1e-6)
        np.testing.assert_allclose(back, np.array(ref_back, dtype=float), atol=1e-6)


def test_the_poles_and_the_equator():
    for lat in (90.0, -90.0, 0.0, 89.9999):
        x, y, z = geodesy.geodetic2ecef(lat, 10.0, 100.0)
        back = geodesy.ecef2geodetic(x, y, z)
        assert back[0] == pytest.approx(lat, abs=1e-9) and back[2] == pytest.approx(100.0, abs=1e-6)
