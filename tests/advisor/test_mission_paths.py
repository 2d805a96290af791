"""Mission paths: geometry, C1 continuity, constant speed, files and their errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.mission import MissionPath, geodetic_to_enu, lawnmower_waypoints
from cosim.resources import mission_paths_dir


def test_straight_path_matches_closed_form():
    p = MissionPath.from_waypoints([(0, 0), (5000, 0)], speed=22.0)
    np.testing.assert_allclose(p.position(0.0), [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(p.position(10.0), [220.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(p.velocity(10.0), [22.0, 0.0], atol=1e-12)
    # past the end the path holds its last point; before the start it extends the first leg
    np.testing.assert_allclose(p.position(1e4), [5000.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(p.velocity(1e4), [0.0, 0.0], atol=0)
    np.testing.assert_allclose(p.position(-2.0), [-44.0, 0.0], atol=1e-9)
    assert p.duration == pytest.approx(5000 / 22.0, rel=1e-12)


def test_fillet_geometry_right_angle():
    # one 90 degree left turn with r = 100: the arc is a quarter circle centred at (900, 100)
    p = MissionPath.from_waypoints([(0, 0), (1000, 0), (1000, 1000)], speed=20.0,
                                   turn_radius=100.0)
    assert p.length == pytest.approx(900 + 900 + math.pi * 50, rel=1e-12)
    t_mid = (900 + math.pi * 25) / 20.0  # halfway round the arc
    c = np.array([900.0, 100.0])
    q = p.position(t_mid)
    assert np.linalg.norm(q - c) == pytest.approx(100.0, rel=1e-12)
    np.testing.assert_allclose(q - c, 100 * np.array([math.cos(-math.pi / 4),
                                                      math.sin(-math.pi / 4)]), atol=1e-9)
    v = p.velocity(t_mid)
    np.testing.assert_allclose(v, 20 * np.array([1, 1]) / math.sqrt(2), atol=1e-9)


@pytest.mark.parametrize("name", ["survey", "racetrack", "figure_eight"])
def test_shipped_paths_are_c1_at_constant_speed(name):
    p = MissionPath.builtin(name)
    t = np.linspace(0.0, p.duration * (0.999 if not p.loop else 1.5), 40001)
    pos, vel = p.position(t), p.velocity(t)
    np.testing.assert_allclose(np.hypot(vel[:, 0], vel[:, 1]), p.speed, rtol=1e-12)
    # velocity continuous: no jumps beyond what curvature v^2/r over one sample allows
    dt = t[1] - t[0]
    max_accel = p.speed ** 2 / p.turn_radius
    assert np.max(np.linalg.norm(np.diff(vel, axis=0), axis=1)) <= 1.01 * max_accel * dt
    # position is the integral of velocity (trapezoid error bound ~ a dt^2 / 8 per step)
    fd = np.diff(pos, axis=0) / dt
    mid = 0.5 * (vel[1:] + vel[:-1])
    assert np.max(np.abs(fd - mid)) <= max_accel * dt
    if p.loop:
        np.testing.assert_allclose(p.position(p.duration + 7.0), p.position(7.0), atol=1e-6)


def test_lawnmower_generator():
    wp = lawnmower_waypoints(1000, 600, 200)
    np.testing.assert_allclose(wp, [[0, 0], [1000, 0], [1000, 200], [0, 200], [0, 400],
                                    [1000, 400], [1000, 600], [0, 600]])
    rot = lawnmower_waypoints(1000, 600, 200, corner=(10, 20), track_angle=math.pi / 2)
    np.testing.assert_allclose(rot[1], [10, 1020], atol=1e-9)
    np.testing.assert_allclose(rot[2], [-190, 1020], atol=1e-9)
    p = MissionPath.lawnmower(1000, 600, 200, speed=22.0)
    assert p.turn_radius == 100.0
    assert p.length == pytest.approx(4 * 1000 - 6 * 100 + 3 * math.pi * 100, rel=1e-12)
    with pytest.raises(ValueError, match="spacing"):
        lawnmower_waypoints(1000, 600, 0.0)


def test_survey_file_is_the_generator(tmp_path):
    p = MissionPath.builtin("survey")
    q = MissionPath.lawnmower(2000, 900, 300, speed=22.0, turn_radius=150.0)
    np.testing.assert_allclose(p.waypoints, q.waypoints)
    np.testing.assert_allclose(p.data, q.data)
    assert mission_paths_dir().is_dir()


def test_latlon_file(tmp_path):
    origin = (47.0, 8.0)
    # ~1000 m east and ~1000 m north of the origin
    dlat = 1000.0 / 111_195.0
    dlon = 1000.0 / (111_195.0 * math.cos(math.radians(47.0)))
    f = tmp_path / "ll.toml"
    wps = f"[[47.0, 8.0], [47.0, {8.0 + dlon}], [{47.0 + dlat}, {8.0 + dlon}]]"
    f.write_text(f'speed = 20.0\nturn_radius = 0.0\nframe = "latlon"\nwaypoints = {wps}\n')
    p = MissionPath.from_file(f, origin=origin)
    np.testing.assert_allclose(p.waypoints[0], [0, 0], atol=1e-6)
    np.testing.assert_allclose(p.waypoints[1:], [[1000, 0], [1000, 1000]], atol=6.0)
    with pytest.raises(ValueError, match=r"ll\.toml: .*needs an origin"):
        MissionPath.from_file(f)
    en = geodetic_to_enu(47.0 + dlat, 8.0, (47.0, 8.0, 500.0))
    assert en[1] == pytest.approx(1000.0, rel=5e-3) and abs(en[0]) < 1e-6


BAD = {
    "one_point": ('speed = 20.0\nturn_radius = 0.0\nwaypoints = [[0.0, 0.0]]\n',
                  r"bad\.toml: waypoints: .*at least 2"),
    "repeated": ('speed = 20.0\nturn_radius = 0.0\nwaypoints = [[0, 0], [100, 0], [100, 0]]\n',
                 r"bad\.toml: waypoints: points 2 and 3 are the same"),
    "neg_speed": ('speed = -3.0\nturn_radius = 0.0\nwaypoints = [[0, 0], [100, 0]]\n',
                  r"bad\.toml: speed must be"),
    "radius_too_big": ('speed = 20.0\nturn_radius = 500.0\n'
                       'waypoints = [[0, 0], [1000, 0], [1000, 300], [0, 300]]\n',
                       r"bad\.toml: turn_radius = 500 m does not fit: .*points 2 and 3"),
    "unknown_key": ('speed = 20.0\nturn_radius = 0.0\nwaypoint = [[0, 0], [1, 0]]\n',
                    r"bad\.toml: unknown key\(s\) waypoint"),
    "missing_speed": ('turn_radius = 0.0\nwaypoints = [[0, 0], [100, 0]]\n',
                      r"bad\.toml: missing required key 'speed'"),
    "bad_toml": ('speed = \n', r"bad\.toml: not valid TOML"),
    "reversal": ('speed = 20.0\nturn_radius = 10.0\nwaypoints = [[0, 0], [100, 0], [0, 0]]\n',
                 r"bad\.toml: waypoints: the path reverses at point 2"),
    "lawn_spacing": ('speed = 20.0\nturn_radius = 10.0\n[lawnmower]\nwidth = 100.0\n'
                     'height = 100.0\nspacing = 0.0\n', r"bad\.toml: lawnmower\.spacing"),
    "string_speed": ('speed = "fast"\nturn_radius = 0.0\nwaypoints = [[0, 0], [100, 0]]\n',
                     r"bad\.toml: speed must be"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_files_name_file_and_field(tmp_path, case):
    text, pattern = BAD[case]
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=pattern) as info:
        MissionPath.from_file(f)
    assert "\n" not in str(info.value)


def test_unknown_builtin_lists_shipped():
    with pytest.raises(ValueError, match=r"shipped: .*racetrack"):
        MissionPath.builtin("nope")


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(pts=st.lists(st.tuples(st.floats(-3000, 3000), st.floats(-3000, 3000)), min_size=2,
                    max_size=7),
       radius=st.floats(0.0, 300.0), loop=st.booleans())
def test_random_polylines_are_c1_or_rejected(pts, radius, loop):
    """Any polyline either gives a C1 constant-speed path or a one-line ValueError."""
    try:
        p = MissionPath.from_waypoints(pts, speed=20.0, turn_radius=radius, loop=loop)
    except ValueError as exc:
        assert "\n" not in str(exc)
        return
    t = np.linspace(0.0, p.duration * 0.999, 4001)
    vel = p.velocity(t)
    np.testing.assert_allclose(np.hypot(vel[:, 0], vel[:, 1]), 20.0, rtol=1e-9)
    if radius > 1.0:
        dt = t[1] - t[0]
        jump = np.max(np.linalg.norm(np.diff(vel, axis=0), axis=1))
        assert jump <= 1.01 * 20.0 ** 2 / radius * dt + 1e-9
    # the path passes through the fillet's tangent points, r tan(phi / 2) from each corner
    pos = p.position(np.linspace(0.0, p.duration, 20001))
    wp = p.waypoints
    m = len(wp)
    for c in range(0 if loop else 1, m if loop else m - 1):
        din = wp[c] - wp[c - 1]
        dout = wp[(c + 1) % m] - wp[c]
        cosphi = din @ dout / np.linalg.norm(din) / np.linalg.norm(dout)
        phi = np.arccos(np.clip(cosphi, -1.0, 1.0))
        reach = radius * np.tan(phi / 2.0)
        assert np.min(np.linalg.norm(pos - wp[c], axis=1)) <= reach + 1.0
