"""WGS-84 geodetic coordinates and a local east-north-up (ENU) frame, for the robot.

The same conversions as pymap3d's ``geodetic2enu`` and ``enu2geodetic`` (degrees, metres, the
WGS-84 ellipsoid), on scalars: geodetic -> ECEF in closed form, ECEF -> ENU by the rotation
at the origin, and ECEF -> geodetic by the fixed-point iteration on the latitude
(lat = atan2(z + e^2 N sin lat, p), each step shrinking the error by about e^2 = 0.0067:
six steps reach 1e-13 rad near the surface). Written by hand because importing pymap3d
costs a robot process 3.3 MiB (its every module, dateutil among them) of a 48 MiB budget and
its general array path ~100 us a conversion; a test compares both over the globe to 1e-9 deg
and 1e-6 m. The simulator's world keeps pymap3d.
"""

from __future__ import annotations

import math

A_M = 6378137.0                         # WGS-84 semi-major axis
F = 1.0 / 298.257223563                 # flattening
E2 = F * (2.0 - F)                      # first eccentricity squared
LAT_ITERATIONS = 6


def geodetic2ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = A_M / math.sqrt(1.0 - E2 * s * s)
    return (n + alt_m) * c * math.cos(lon), (n + alt_m) * c * math.sin(lon), (n * (1.0 - E2) + alt_m) * s


def ecef2geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - E2))
    for _ in range(LAT_ITERATIONS):
        s = math.sin(lat)
        n = A_M / math.sqrt(1.0 - E2 * s * s)
        lat = math.atan2(z + E2 * n * s, p)
    s, c = math.sin(lat), math.cos(lat)
    n = A_M / math.sqrt(1.0 - E2 * s * s)
    # the height along the normal: from p where the latitude is low, from z near the poles
    alt = p / c - n if abs(c) > 0.5 else z / s - n * (1.0 - E2)
    return math.degrees(lat), math.degrees(math.atan2(y, x)), alt


def geodetic2enu(lat_deg: float, lon_deg: float, alt_m: float, lat0_deg: float, lon0_deg: float,
                 alt0_m: float) -> tuple[float, float, float]:
    """The point's (east, north, up) in metres in the tangent plane at the origin."""
    x, y, z = geodetic2ecef(lat_deg, lon_deg, alt_m)
    x0, y0, z0 = geodetic2ecef(lat0_deg, lon0_deg, alt0_m)
    dx, dy, dz = x - x0, y - y0, z - z0
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    t = co * dx + so * dy
    return -so * dx + co * dy, -sl * t + cl * dz, cl * t + sl * dz


def enu2geodetic(east_m: float, north_m: float, up_m: float, lat0_deg: float, lon0_deg: float,
                 alt0_m: float) -> tuple[float, float, float]:
    """The (latitude, longitude in degrees, altitude in metres) of a point of the tangent plane."""
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    t = cl * up_m - sl * north_m
    x0, y0, z0 = geodetic2ecef(lat0_deg, lon0_deg, alt0_m)
    return ecef2geodetic(x0 + co * t - so * east_m, y0 + so * t + co * east_m, z0 + sl * up_m + cl * north_m)
