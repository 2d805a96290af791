"""cosim.geo against an independent oracle (pymap3d), round trips, the tangent plane's error
bound, and the one origin rule shared by GeoOrigin and the scenario."""

from __future__ import annotations

import math

import numpy as np
import pymap3d as pm
import pytest

from cosim import geo
from cosim.cli import main
from cosim.scenario import ScenarioError, load_scenario

RNG = np.random.default_rng(20240518)
# geodetic points: latitudes within the origin limit, any longitude, aircraft to airliner heights
POINTS = np.column_stack([RNG.uniform(-89.0, 89.0, 200), RNG.uniform(-180.0, 180.0, 200),
                          RNG.uniform(-500.0, 12000.0, 200)])
ORIGINS = [geo.GeoOrigin(33.7756, -84.3963, 300.0), geo.GeoOrigin(47.0, 8.0, 400.0),
           geo.GeoOrigin(-60.0, 170.0, 0.0), geo.GeoOrigin(0.0, -180.0, -500.0),
           geo.GeoOrigin(89.0, 45.0, 9000.0)]


def close(got, want, atol, rtol=0.0):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert np.all(np.abs(got - want) <= atol + rtol * np.abs(want)), np.abs(got - want).max()


def local_points(origin, n=50, radius=20_000.0):
    """(n, 3) ENU points within radius of the origin, up to 3 km above or 500 m below it."""
    rng = np.random.default_rng(int(origin.lat_deg * 1000) % 2**31)
    return np.column_stack([rng.uniform(-radius, radius, (n, 2)), rng.uniform(-500, 3000, n)])


def test_constants_are_wgs84():
    ell = pm.Ellipsoid.from_name("wgs84")
    assert geo.WGS84_A == ell.semimajor_axis == 6378137.0
    assert geo.WGS84_F == pytest.approx(ell.flattening, rel=1e-12)
    assert geo.WGS84_E2 == pytest.approx(ell.eccentricity**2, rel=1e-12)
    assert geo.WGS84_E2 == geo.WGS84_F * (2.0 - geo.WGS84_F)
    assert geo.WGS84_E2_TR8350 == pytest.approx(geo.WGS84_E2, rel=1e-13)


def test_geodetic_to_ecef_matches_pymap3d():
    for lat, lon, h in POINTS:
        close(geo.geodetic_to_ecef(lat, lon, h), pm.geodetic2ecef(lat, lon, h), atol=1e-6)


def test_ecef_to_geodetic_matches_pymap3d():
    for lat, lon, h in POINTS:
        x, y, z = pm.geodetic2ecef(lat, lon, h)
        got = geo.ecef_to_geodetic(x, y, z)
        want = pm.ecef2geodetic(x, y, z)
        close(got[:2], want[:2], atol=1e-10)   # deg; 1e-10 deg is 11 um on the ground
        close(got[2], want[2], atol=1e-6)
        close(got[:2], (lat, lon), atol=1e-11)
        close(got[2], h, atol=1e-8)           # 1e-9 m is about one ulp of an ECEF coordinate


@pytest.mark.parametrize("origin", ORIGINS, ids=lambda o: f"{o.lat_deg:g},{o.lon_deg:g}")
def test_enu_matches_pymap3d(origin):
    o = (origin.lat_deg, origin.lon_deg, origin.alt_m)
    for e, n, u in local_points(origin):
        lat, lon, h = pm.enu2geodetic(e, n, u, *o)
        close(geo.enu_to_geodetic(origin, e, n, u)[:2], (lat, lon), atol=1e-10)
        close(geo.enu_to_geodetic(origin, e, n, u)[2], h, atol=1e-6)
        close(geo.geodetic_to_enu(origin, lat, lon, h), (e, n, u), atol=1e-6)
        close(geo.ecef_to_enu(origin, *pm.geodetic2ecef(lat, lon, h)), (e, n, u), atol=1e-6)
        close(geo.enu_to_ecef(origin, e, n, u), pm.enu2ecef(e, n, u, *o), atol=1e-6)


@pytest.mark.parametrize("origin", ORIGINS, ids=lambda o: f"{o.lat_deg:g},{o.lon_deg:g}")
def test_round_trips(origin):
    for e, n, u in local_points(origin):
        lat, lon, h = origin.enu_to_geodetic(e, n, u)
        close(origin.geodetic_to_enu(lat, lon, h), (e, n, u), atol=1e-6)
        close(geo.ecef_to_enu(origin, *geo.enu_to_ecef(origin, e, n, u)), (e, n, u), atol=1e-6)
    for lat, lon, h in POINTS:
        back = geo.ecef_to_geodetic(*geo.geodetic_to_ecef(lat, lon, h))
        close(back[:2], (lat, lon), atol=1e-11)
        close(back[2], h, atol=1e-8)
    close(geo.geodetic_to_enu(origin, origin.lat_deg, origin.lon_deg, origin.alt_m), (0, 0, 0),
          atol=1e-8)


def test_basis_is_orthonormal_and_up_is_the_ellipsoid_normal():
    for origin in ORIGINS:
        (x0, y0, z0), e, n, u = geo.enu_basis(origin)
        m = np.array([e, n, u])
        close(m @ m.T, np.eye(3), atol=1e-15)
        close(np.cross(e, n), u, atol=1e-15)   # right-handed
        close((x0, y0, z0), pm.geodetic2ecef(origin.lat_deg, origin.lon_deg, origin.alt_m),
              atol=1e-6)


def test_one_step_form_is_the_composition_bit_for_bit():
    # basis_geodetic_to_enu (the aircraft's state read) is geodetic_to_ecef then ecef_to_enu
    for origin in ORIGINS:
        basis = geo.enu_basis(origin)
        for e, n, u in local_points(origin, n=20):
            lat, lon, h = origin.enu_to_geodetic(e, n, u)
            want = geo.ecef_to_enu(origin, *geo.geodetic_to_ecef(lat, lon, h))
            assert geo.basis_geodetic_to_enu(basis, lat, lon, h) == want
            assert geo.geodetic_to_enu(origin, lat, lon, h) == want


def test_compiled_form_is_the_python_form_bit_for_bit():
    compiled = geo.compiled_basis_geodetic_to_enu()
    for origin in ORIGINS:
        basis = geo.enu_basis(origin)
        flat = tuple(tuple(axis) for axis in basis)
        for e, n, u in local_points(origin, n=20):
            lat, lon, h = origin.enu_to_geodetic(e, n, u)
            assert compiled(flat, lat, lon, h) == geo.basis_geodetic_to_enu(basis, lat, lon, h)


# --- the tangent plane ---------------------------------------------------------------------------

def test_tangent_plane_uses_the_radii_of_curvature_at_the_origin():
    # At 45 deg the WGS84 meridian radius is 6 367 381.816 m and the prime-vertical radius
    # 6 388 838.290 m; the origin's altitude raises both.
    lat, lon, alt = geo.enu_to_geodetic_tangent(1000.0, 1000.0, 25.0, (45.0, 7.0, 300.0))
    close(lat, 45.0 + math.degrees(1000.0 / (6_367_381.816 + 300.0)), atol=1e-12)
    close(lon, 7.0 + math.degrees(1000.0 / ((6_388_838.290 + 300.0) * math.cos(math.pi / 4))),
          atol=1e-12)
    assert alt == 325.0
    assert geo.enu_to_geodetic_tangent(0.0, 0.0, 0.0, (45.0, 7.0, 300.0)) == (45.0, 7.0, 300.0)


@pytest.mark.parametrize("lat0", [-45.0, 0.0, 33.7756, 47.0])
def test_tangent_plane_error_bound_over_a_few_km(lat0):
    # The horizontal departure from the exact ENU frame grows as d^2 tan(lat0) / (2 R): within
    # 5 km of origins at |lat0| <= 47 deg it stays below 6e-4 d (measured 4.9e-4 d at 47 deg,
    # 5 km). Altitude is the origin's plus up by design, so only the horizontal is bounded.
    origin = (lat0, 8.0, 300.0)
    for d in (100.0, 1000.0, 2500.0, 5000.0):
        for az in np.linspace(0.0, 2.0 * math.pi, 36, endpoint=False):
            for up in (0.0, 150.0):
                y = np.array([d * math.sin(az), d * math.cos(az)])
                lat, lon, alt = geo.enu_to_geodetic_tangent(y[0], y[1], up, origin)
                e, n, _ = pm.geodetic2enu(lat, lon, alt, *origin)
                err = math.hypot(e - y[0], n - y[1])
                assert err <= 1e-3 + 6e-4 * d, (d, az, up, err)


# --- the origin rule -----------------------------------------------------------------------------

@pytest.mark.parametrize("kw, match", [
    (dict(lat_deg=89.5, lon_deg=0.0), r"lat_deg=89.5 outside \[-89, 89\]"),
    (dict(lat_deg=-95.0, lon_deg=0.0), r"lat_deg=-95.0 outside"),
    (dict(lat_deg=0.0, lon_deg=180.5), r"lon_deg=180.5 outside \[-180, 180\]"),
    (dict(lat_deg=0.0, lon_deg=0.0, alt_m=9001.0), r"alt_m=9001.0 outside \[-500, 9000\] m"),
    (dict(lat_deg=math.nan, lon_deg=0.0), r"lat_deg must be a finite number"),
    (dict(lat_deg=0.0, lon_deg="8"), r"lon_deg must be a finite number"),
    (dict(lat_deg=True, lon_deg=0.0), r"lat_deg must be a finite number"),
])
def test_geo_origin_refuses_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        geo.GeoOrigin(**kw)


def test_geo_origin_is_re_exported_by_cosim_aircraft():
    from cosim.aircraft import GeoOrigin
    assert GeoOrigin is geo.GeoOrigin


def test_as_geo_origin_forms():
    want = geo.GeoOrigin(47.0, 8.0, 0.0)
    assert geo.as_geo_origin((47.0, 8.0)) == want
    assert geo.as_geo_origin([47, 8, 0]) == want
    assert geo.as_geo_origin(want) is want
    assert geo.as_geo_origin(load_scenario("survey").origin) == geo.GeoOrigin(33.7756, -84.3963,
                                                                                 300.0)
    with pytest.raises(ValueError, match=r"origin must be \(lat_deg, lon_deg\[, alt_m\]\)"):
        geo.as_geo_origin((1.0,))
    with pytest.raises(ValueError, match="outside"):
        geo.as_geo_origin((91.0, 0.0))


BOUNDS = [("lat_deg", -geo.ORIGIN_LAT_MAX_DEG, -1.0), ("lat_deg", geo.ORIGIN_LAT_MAX_DEG, 1.0),
          ("lon_deg", -geo.ORIGIN_LON_MAX_DEG, -1.0), ("lon_deg", geo.ORIGIN_LON_MAX_DEG, 1.0),
          ("alt_m", geo.ORIGIN_ALT_MIN_M, -1.0), ("alt_m", geo.ORIGIN_ALT_MAX_M, 1.0)]


@pytest.mark.parametrize("key, bound, outward", BOUNDS)
def test_scenario_origin_and_geo_origin_share_one_rule(key, bound, outward):
    base = {"lat_deg": 10.0, "lon_deg": 20.0, "alt_m": 100.0}
    for value, ok in ((bound, True), (bound + outward * 1e-6, False)):
        vals = {**base, key: value}
        if ok:
            sc = load_scenario("survey", [f"origin.{key}={value!r}"])
            assert getattr(sc.origin, key) == value
            geo.GeoOrigin(**vals)
        else:
            with pytest.raises(ScenarioError, match=rf"origin\.{key}"):
                load_scenario("survey", [f"origin.{key}={value!r}"])
            with pytest.raises(ValueError, match=key):
                geo.GeoOrigin(**vals)


@pytest.mark.parametrize("lat", ["95", "89.5", "-89.000001"])
def test_cli_validate_refuses_a_bad_origin_latitude(lat, capsys):
    code = main(["validate", "survey", "--set", f"origin.lat_deg={lat}"])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "origin.lat_deg: Input should be" in lines[0]
    assert f"{geo.ORIGIN_LAT_MAX_DEG:g}" in lines[0]
    assert "Traceback" not in err
