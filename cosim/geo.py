"""WGS84 geodesy, once: geodetic <-> ECEF <-> local ENU about an origin, and the tangent plane.

Latitudes and longitudes are degrees at every edge (arguments and results), radians inside;
heights are metres above the WGS84 ellipsoid (cosim takes it as mean sea level); ECEF and ENU
coordinates are metres. The scenario's local frame is ENU (east, north, up) about a
:class:`GeoOrigin`.

* Exact: :func:`geodetic_to_ecef`, :func:`ecef_to_geodetic`, :func:`enu_basis`,
  :func:`ecef_to_enu`, :func:`enu_to_ecef`, :func:`geodetic_to_enu`, :func:`enu_to_geodetic`
  and :func:`basis_geodetic_to_enu` (the aircraft's state read, with a precomputed basis).
* Approximate: :func:`enu_to_geodetic_tangent`, the planar backend's ENU -> geodetic with the
  radii of curvature at the origin.
* Compiled: :func:`compiled_basis_geodetic_to_enu`, :func:`basis_geodetic_to_enu` jitted by
  numba for compiled callers (``cosim.aircraft.UAVFleet.read``): one source for both.

Importing this module imports only the standard library; numba is imported by
:func:`compiled_basis_geodetic_to_enu`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, NamedTuple

__all__ = [
    "ORIGIN_ALT_MAX_M",
    "ORIGIN_ALT_MIN_M",
    "ORIGIN_LAT_MAX_DEG",
    "ORIGIN_LON_MAX_DEG",
    "WGS84_A",
    "WGS84_E2",
    "WGS84_E2_TR8350",
    "WGS84_F",
    "EnuBasis",
    "GeoOrigin",
    "as_geo_origin",
    "basis_geodetic_to_enu",
    "compiled_basis_geodetic_to_enu",
    "ecef_to_enu",
    "ecef_to_geodetic",
    "enu_basis",
    "enu_to_ecef",
    "enu_to_geodetic",
    "enu_to_geodetic_tangent",
    "geodetic_to_ecef",
    "geodetic_to_enu",
]

# --- WGS84 (NIMA TR8350.2, 3rd edition, 2000) ---------------------------------------------------
#: Semi-major axis a, m (TR8350.2 Table 3.1, a defining parameter).
WGS84_A = 6378137.0
#: Flattening f (TR8350.2 Table 3.1, a defining parameter).
WGS84_F = 1.0 / 298.257223563
#: First eccentricity squared, e^2 = f (2 - f), exact from the defining parameters.
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
#: e^2 as TR8350.2 Table 3.3 tabulates it (12 significant digits; 2e-14 relative from
#: WGS84_E2). The tangent plane keeps it: the planar backend's flights were made with it.
WGS84_E2_TR8350 = 6.69437999014e-3

# --- what an origin may be ----------------------------------------------------------------------
#: |latitude| limit of an ENU origin, deg: at a pole east and north are undefined and JSBSim's
#: longitude and heading degenerate.
ORIGIN_LAT_MAX_DEG = 89.0
#: |longitude| limit of an ENU origin, deg.
ORIGIN_LON_MAX_DEG = 180.0
#: Altitude range of an ENU origin (the flat terrain), m above mean sea level.
ORIGIN_ALT_MIN_M = -500.0
ORIGIN_ALT_MAX_M = 9000.0

_DEG = math.pi / 180.0


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic origin of the scenario's local ENU frame.

    The checks here are the one rule for an origin: the scenario's ``[origin]`` table has the
    same limits (``cosim.scenario.OriginSection``).

    Parameters
    ----------
    lat_deg : float
        Geodetic latitude, deg (WGS84), within +-ORIGIN_LAT_MAX_DEG.
    lon_deg : float
        Longitude, deg, within +-ORIGIN_LON_MAX_DEG.
    alt_m : float
        Altitude of ENU up = 0 above mean sea level, m, in [ORIGIN_ALT_MIN_M,
        ORIGIN_ALT_MAX_M]. The terrain is flat at this altitude.

    Raises
    ------
    ValueError
        A value that is not a finite number or lies outside its range; one line naming it.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self):
        for name in ("lat_deg", "lon_deg", "alt_m"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"GeoOrigin: {name} must be a finite number, got {v!r}")
        lat, lon = ORIGIN_LAT_MAX_DEG, ORIGIN_LON_MAX_DEG
        if not -lat <= self.lat_deg <= lat:
            raise ValueError(f"GeoOrigin: lat_deg={self.lat_deg} outside [{-lat:g}, {lat:g}]")
        if not -lon <= self.lon_deg <= lon:
            raise ValueError(f"GeoOrigin: lon_deg={self.lon_deg} outside [{-lon:g}, {lon:g}]")
        if not ORIGIN_ALT_MIN_M <= self.alt_m <= ORIGIN_ALT_MAX_M:
            raise ValueError(f"GeoOrigin: alt_m={self.alt_m} outside "
                             f"[{ORIGIN_ALT_MIN_M:g}, {ORIGIN_ALT_MAX_M:g}] m")

    def enu_to_geodetic(self, east_m: float, north_m: float, up_m: float
                        ) -> tuple[float, float, float]:
        """(east, north, up) m -> (lat_deg, lon_deg, alt_m above the ellipsoid), exact."""
        return enu_to_geodetic(self, east_m, north_m, up_m)

    def geodetic_to_enu(self, lat_deg: float, lon_deg: float, alt_m: float
                        ) -> tuple[float, float, float]:
        """(lat_deg, lon_deg, alt_m above the ellipsoid) -> (east, north, up) m, exact."""
        return geodetic_to_enu(self, lat_deg, lon_deg, alt_m)


def as_geo_origin(origin: Any) -> GeoOrigin:
    """A :class:`GeoOrigin` from a GeoOrigin, an object with ``lat_deg``, ``lon_deg`` (and
    optionally ``alt_m``) attributes such as the scenario's ``origin``, or a
    ``(lat_deg, lon_deg[, alt_m])`` sequence; ``alt_m`` defaults to 0.

    Raises
    ------
    ValueError
        Not of these forms, or out of GeoOrigin's ranges.
    """
    if isinstance(origin, GeoOrigin):
        return origin
    if hasattr(origin, "lat_deg") and hasattr(origin, "lon_deg"):
        vals = [origin.lat_deg, origin.lon_deg, getattr(origin, "alt_m", 0.0)]
    else:
        vals = list(origin) + ([0.0] if len(origin) == 2 else [])
        if len(vals) != 3:
            raise ValueError(f"origin must be (lat_deg, lon_deg[, alt_m]), got {origin!r}")
    return GeoOrigin(*(float(v) for v in vals))


# --- exact conversions --------------------------------------------------------------------------

class EnuBasis(NamedTuple):
    """An origin's ECEF position and its ENU axes as ECEF unit vectors (each a 3-tuple)."""

    ecef0: tuple[float, float, float]   # the origin in ECEF, m
    east: tuple[float, float, float]    # the third component is 0
    north: tuple[float, float, float]
    up: tuple[float, float, float]


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float
                     ) -> tuple[float, float, float]:
    """Geodetic (deg, deg, m above the ellipsoid) -> ECEF (x, y, z), m."""
    lat, lon = lat_deg * _DEG, lon_deg * _DEG
    s, c = math.sin(lat), math.cos(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)   # prime-vertical radius of curvature
    return ((n + alt_m) * c * math.cos(lon), (n + alt_m) * c * math.sin(lon),
            (n * (1.0 - WGS84_E2) + alt_m) * s)


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF (x, y, z), m -> geodetic (lat_deg, lon_deg, alt_m above the ellipsoid).

    Fixed-point iteration on the latitude from the spherical guess; near the Earth's surface
    (any height an aircraft flies at) it converges to below 1e-12 rad in three of its five
    iterations. Not for points within metres of the Earth's centre or of the polar axis.
    """
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    for _ in range(5):
        s = math.sin(lat)
        n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
        h = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - WGS84_E2 * n / (n + h)))
    s = math.sin(lat)
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
    h = p / math.cos(lat) - n
    return lat / _DEG, lon / _DEG, h


@cache
def enu_basis(origin: GeoOrigin) -> EnuBasis:
    """The origin's ECEF position and ENU axes (memoised per origin)."""
    lat, lon = origin.lat_deg * _DEG, origin.lon_deg * _DEG
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return EnuBasis(geodetic_to_ecef(origin.lat_deg, origin.lon_deg, origin.alt_m),
                    (-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl))


def ecef_to_enu(origin: GeoOrigin, x: float, y: float, z: float
                ) -> tuple[float, float, float]:
    """ECEF (x, y, z), m -> (east, north, up), m about ``origin``."""
    (x0, y0, z0), e, n, u = enu_basis(origin)
    dx, dy, dz = x - x0, y - y0, z - z0
    return (e[0] * dx + e[1] * dy,
            n[0] * dx + n[1] * dy + n[2] * dz,
            u[0] * dx + u[1] * dy + u[2] * dz)


def enu_to_ecef(origin: GeoOrigin, east: float, north: float, up: float
                ) -> tuple[float, float, float]:
    """(east, north, up), m about ``origin`` -> ECEF (x, y, z), m."""
    (x0, y0, z0), e, n, u = enu_basis(origin)
    return (x0 + e[0] * east + n[0] * north + u[0] * up,
            y0 + e[1] * east + n[1] * north + u[1] * up,
            z0 + n[2] * north + u[2] * up)


def basis_geodetic_to_enu(basis: EnuBasis, lat_deg: float, lon_deg: float, alt_m: float
                          ) -> tuple[float, float, float]:
    """Geodetic (deg, deg, m above the ellipsoid) -> (east, north, up), m, with the origin's
    :func:`enu_basis`.

    :func:`geodetic_to_ecef` then :func:`ecef_to_enu` with the same operations in the same
    order (bit-identical results), in one function for the aircraft's state read;
    :func:`compiled_basis_geodetic_to_enu` is this source compiled. ``basis`` may be any
    nested tuple of the EnuBasis layout.
    """
    (x0, y0, z0), e, n, u = basis
    lat, lon = lat_deg * _DEG, lon_deg * _DEG
    sl, cl = math.sin(lat), math.cos(lat)
    nn = WGS84_A / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    r = (nn + alt_m) * cl
    dx = r * math.cos(lon) - x0
    dy = r * math.sin(lon) - y0
    dz = (nn * (1.0 - WGS84_E2) + alt_m) * sl - z0
    return (e[0] * dx + e[1] * dy,
            n[0] * dx + n[1] * dy + n[2] * dz,
            u[0] * dx + u[1] * dy + u[2] * dz)


def geodetic_to_enu(origin: GeoOrigin, lat_deg: float, lon_deg: float, alt_m: float
                    ) -> tuple[float, float, float]:
    """Geodetic (deg, deg, m above the ellipsoid) -> (east, north, up), m about ``origin``."""
    return basis_geodetic_to_enu(enu_basis(origin), lat_deg, lon_deg, alt_m)


def enu_to_geodetic(origin: GeoOrigin, east: float, north: float, up: float
                    ) -> tuple[float, float, float]:
    """(east, north, up), m about ``origin`` -> geodetic (lat_deg, lon_deg, alt_m above the
    ellipsoid)."""
    return ecef_to_geodetic(*enu_to_ecef(origin, east, north, up))


@cache
def compiled_basis_geodetic_to_enu():
    """:func:`basis_geodetic_to_enu` compiled by numba (``cache=True, nogil=True``), for
    compiled callers; ``basis`` a nested tuple of floats in the EnuBasis layout.

    Numba's cache follows only the file of the function it compiles: a compiled caller in
    another file names this file's stamp in its cache key (``cosim.aircraft._fleet_kernel``).
    """
    from numba import njit

    return njit(cache=True, nogil=True)(basis_geodetic_to_enu)


# --- the tangent plane --------------------------------------------------------------------------

def enu_to_geodetic_tangent(east: float, north: float, up: float,
                            origin: Sequence[float]) -> tuple[float, float, float]:
    """(east, north, up), m -> (lat_deg, lon_deg, alt_m), local tangent-plane approximation.

    North and east are arc lengths on the meridian and the parallel through the origin, with
    the WGS84 radii of curvature at the origin (raised by its altitude); ``alt_m`` is the
    origin's altitude plus ``up``, the aircraft's convention (height above the flat terrain).
    The horizontal departure from the exact :func:`enu_to_geodetic` at distance d is about
    d^2 tan(lat0) / (2 R) (the east axis leaves the parallel), so this serves the few km of a
    mission on the planar backend and static map geometry; tests/geo bounds it.

    Parameters
    ----------
    east, north, up : float
        Local coordinates, m.
    origin : (lat_deg, lon_deg, alt_m) sequence
        The origin, deg, deg, m above mean sea level.

    Returns
    -------
    lat_deg, lon_deg, alt_m : float
    """
    lat0, lon0, alt0 = origin
    la = math.radians(lat0)
    s = math.sin(la)
    w = math.sqrt(1.0 - WGS84_E2_TR8350 * s * s)
    r_n = WGS84_A / w                                 # prime vertical
    r_m = WGS84_A * (1.0 - WGS84_E2_TR8350) / w ** 3  # meridian
    lat = lat0 + math.degrees(north / (r_m + alt0))
    lon = lon0 + math.degrees(east / ((r_n + alt0) * math.cos(la)))
    return lat, lon, alt0 + up
