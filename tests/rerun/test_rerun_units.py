"""Pieces of the Rerun sink with known answers: attitude, geodetic conversion, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from rerun_fakes import run_info
from scipy.spatial.transform import Rotation

from cosim.geo import enu_to_geodetic_tangent
from cosim.sinks import Snapshot, VehicleSample
from cosim.sinks.rerun import RerunSink, _quat_xyzw, build_blueprint, enu_to_geodetic, view


def _body_to_enu(heading, pitch, roll, v):
    return Rotation.from_quat(_quat_xyzw(heading, pitch, roll)).apply(v)


@pytest.mark.parametrize(("heading", "nose"), [(0.0, (0, 1, 0)), (math.pi / 2, (1, 0, 0)),
                                               (math.pi, (0, -1, 0)), (-math.pi / 2, (-1, 0, 0))])
def test_heading_points_the_nose(heading, nose):
    np.testing.assert_allclose(_body_to_enu(heading, 0.0, 0.0, [1, 0, 0]), nose, atol=1e-12)


def test_pitch_up_and_right_bank():
    # Heading north, nose 10 deg up: the nose climbs.
    nose = _body_to_enu(0.0, math.radians(10), 0.0, [1, 0, 0])
    np.testing.assert_allclose(nose, [0, math.cos(math.radians(10)), math.sin(math.radians(10))],
                               atol=1e-12)
    # Heading north, 30 deg right bank: the right wing (body -y, pointing east) goes down.
    right_wing = _body_to_enu(0.0, 0.0, math.radians(30), [0, -1, 0])
    np.testing.assert_allclose(right_wing, [math.cos(math.radians(30)), 0,
                                            -math.sin(math.radians(30))], atol=1e-12)
    # Unit quaternion for any attitude.
    q = _quat_xyzw(1.1, -0.3, 0.7)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12


def test_enu_to_geodetic_against_wgs84_radii():
    # At 45 deg N the WGS-84 meridian radius is 6 367 381.8 m and the normal radius
    # 6 388 838.3 m, so 1 km north is 0.0089983 deg and 1 km east 0.0126829 deg of longitude.
    lat, lon = enu_to_geodetic([0.0, 1000.0], [1000.0, 0.0], 45.0, 7.0)
    np.testing.assert_allclose(lat, [45.0 + 0.0089983, 45.0], atol=2e-7)
    np.testing.assert_allclose(lon, [7.0, 7.0 + 0.0126829], atol=2e-7)


def test_enu_to_geodetic_is_the_planar_backends_tangent_plane():
    # the map's static geometry sits where the planar backend's vehicles would: same origin
    # altitude in the radii, same arithmetic
    e, n = np.array([-4000.0, 0.0, 2500.0]), np.array([3000.0, -1500.0, 0.0])
    lat, lon = enu_to_geodetic(e, n, 47.4, 8.5, 488.0)
    want = [enu_to_geodetic_tangent(a, b, 0.0, (47.4, 8.5, 488.0))[:2] for a, b in zip(e, n)]
    assert np.array_equal(np.column_stack([lat, lon]), want)
    assert not np.array_equal(enu_to_geodetic(e, n, 47.4, 8.5)[0], lat)  # the altitude counts


def test_constructor_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="nothing to write"):
        RerunSink(None)
    with pytest.raises(ValueError, match="rate_hz"):
        RerunSink(tmp_path / "a.rrd", rate_hz=0.0)
    with pytest.raises(ValueError, match="connect_url"):
        RerunSink(None, connect_url="localhost:9876")
    with pytest.raises(ValueError, match="is a directory"):
        RerunSink(tmp_path)
    with pytest.raises(TypeError):
        RerunSink(tmp_path / "a.rrd", colour="red")


def test_start_and_ticks_reject_bad_input(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="cannot create the folder"):
        RerunSink(tmp_path / "file" / "a.rrd").start(run_info(None, 10.0), None)
    fresh = RerunSink(tmp_path / "new" / "a.rrd")
    fresh.start(run_info(None, 10.0), None)
    fresh.close({})
    assert (tmp_path / "new" / "a.rrd").is_file()
    sink = RerunSink(tmp_path / "a.rrd")
    snap = Snapshot(t=0.0, vehicles=(), leader=1, pilot_flown=False, cost=0.0,
                    path_east_m=0.0, path_north_m=0.0)
    with pytest.raises(ValueError, match="start"):
        sink.on_tick(snap)
    sink.start(run_info(tmp_path, 10.0, n=2), None)
    stray = VehicleSample(id=3, role="follower", east_m=0.0, north_m=0.0, up_m=100.0,
                          lat_deg=47.0, lon_deg=8.0, alt_m=600.0, ve_mps=20.0, vn_mps=0.0,
                          vu_mps=0.0, roll_rad=0.0, pitch_rad=0.0, heading_rad=0.0,
                          airspeed_mps=20.0, groundspeed_mps=20.0, cmd_heading_rad=0.0,
                          cmd_airspeed_mps=20.0, cmd_altitude_m=100.0)
    with pytest.raises(ValueError, match="vehicle 3 is not in"):
        sink.on_tick(Snapshot(t=0.0, vehicles=(stray,), leader=1, pilot_flown=False, cost=0.0,
                              path_east_m=0.0, path_north_m=0.0))
    with pytest.raises(ValueError, match="unknown role"):
        sink.on_tick(Snapshot(t=0.0, vehicles=(stray._replace(id=1, role="boss"),), leader=1,
                              pilot_flown=False, cost=0.0, path_east_m=0.0, path_north_m=0.0))
    sink.close({})
    sink.close({})        # closing twice is harmless
    assert sink.close_error is None
    with pytest.raises(ValueError, match="closed"):
        sink.on_tick(snap)


def _origins(node) -> list[str]:
    out = [str(node.origin)] if getattr(node, "origin", None) is not None else []
    for child in getattr(node, "contents", None) or []:
        out += _origins(child)
    return out


def test_blueprint_has_a_view_per_quantity():
    bp = build_blueprint(run_info(None, 300.0))
    origins = _origins(bp.root_container)
    for origin in ("plots/cost", "plots/merit", "plots/time_to_switch", "plots/spacing",
                   "plots/airspeed", "plots/altitude", "plots/advisor", "world", "map",
                   "events"):
        assert origin in origins, (origin, origins)


def test_view_rejects_missing_recording(tmp_path):
    with pytest.raises(ValueError, match="no recording"):
        view(tmp_path)
    with pytest.raises(ValueError, match="no recording"):
        view(tmp_path / "x.rrd")


def test_view_opens_run_folder(tmp_path, monkeypatch):
    (tmp_path / "recording.rrd").write_bytes(b"")
    calls = []
    monkeypatch.setattr("subprocess.call", lambda cmd: calls.append(cmd) or 0)
    assert view(tmp_path) == 0
    assert view(tmp_path / "recording.rrd", web=True) == 0
    assert calls[0][-1] == str(tmp_path / "recording.rrd")
    assert "--web-viewer" in calls[1]


def test_served_ports_move_up_when_taken():
    import socket

    from cosim.sinks.rerun import _free_port

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        busy = held.getsockname()[1]
        held.listen()
        port = _free_port("127.0.0.1", busy, tries=50)
        assert busy < port < busy + 50
        with pytest.raises(ValueError, match="in use"):
            _free_port("127.0.0.1", busy, tries=1)
