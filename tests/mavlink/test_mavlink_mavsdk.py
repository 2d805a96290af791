"""MAVSDK (PyPI ``mavsdk``, which bundles its native library) reads every vehicle's position
and downloads the mission, fence and rally lists with its own mission-protocol client."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from mavlink_testkit import ORIGIN, make_run, make_snapshot

from cosim.mission import MissionPath, geodetic_to_enu
from cosim.sinks.mavlink import MavlinkBridge

mavsdk = pytest.importorskip("mavsdk", reason="MAVSDK-Python is not installed (pip install mavsdk)")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mavsdk_sees_each_vehicle_position(run_info, pilot_queue):
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry import Telemetry

    port = _free_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0   # SUCCESS
    bridge = MavlinkBridge([f"udpout:127.0.0.1:{port}"])
    bridge.start(run_info, pilot_queue)
    t, history = 0.0, []

    def tick(n):
        nonlocal t
        for _ in range(n):
            snap = make_snapshot(t)
            history.append(snap)
            bridge.on_tick(snap)
            t += 0.05
            time.sleep(0.01)

    try:
        deadline = time.monotonic() + 10.0
        while sdk.system_count() < 3 and time.monotonic() < deadline:
            tick(5)
        systems = {s.get_system_id(): s for s in sdk.get_systems()}
        assert set(systems) == {1, 2, 3}
        for vid, system in sorted(systems.items()):
            tel = Telemetry(system)
            tick(12)                      # > two GLOBAL_POSITION_INT periods
            p = tel.position()
            # the position is one of those we sent (GLOBAL_POSITION_INT at 5 Hz: recent ones)
            recent = [s.vehicles[vid - 1] for s in history[-40:]]
            assert any(abs(p.latitude_deg - v.lat_deg) <= 1.5e-7
                       and abs(p.longitude_deg - v.lon_deg) <= 1.5e-7
                       and abs(p.absolute_altitude_m - v.alt_m) <= 2e-3 for v in recent), (
                vid, p.latitude_deg, p.longitude_deg)
    finally:
        bridge.close({})
        sdk.destroy()


def test_mavsdk_downloads_mission_fence_and_rally(pilot_queue):
    """MAVSDK's own mission-protocol client (MissionRaw) gets the lists a run serves."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission_raw import MissionRaw

    wps = [(0.0, 0.0), (1500.0, 0.0), (1500.0, 400.0)]
    area = [(100.0, 100.0), (400.0, 100.0), (250.0, 300.0)]
    run = make_run(path=MissionPath.from_waypoints(wps, speed=20.0), areas=[area])
    port = _free_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0
    bridge = MavlinkBridge([f"udpout:127.0.0.1:{port}"])
    bridge.start(run, pilot_queue)
    stop = threading.Event()

    def ticks():
        t = 0.0
        while not stop.is_set():
            bridge.on_tick(make_snapshot(t))
            t += 0.05
            time.sleep(0.01)

    th = threading.Thread(target=ticks, daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 10.0
        while sdk.system_count() < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        system = {s.get_system_id(): s for s in sdk.get_systems()}[2]
        mr = MissionRaw(system)
        mission = mr.download_mission()
        fence = mr.download_geofence()
        rally = mr.download_rallypoints()
    finally:
        stop.set()
        th.join(timeout=5)
        bridge.close({})
        sdk.destroy()

    def enu(items):
        return geodetic_to_enu(np.array([i.x for i in items]) * 1e-7,
                               np.array([i.y for i in items]) * 1e-7, ORIGIN)

    assert [i.seq for i in mission] == list(range(1 + len(wps)))
    np.testing.assert_allclose(enu(mission[1:]), wps, rtol=0, atol=0.012)
    assert {i.z for i in mission[1:]} == {run.altitude_layers_m[2]}
    assert [i.command for i in fence] == [5001] * 3 and {i.param1 for i in fence} == {3.0}
    np.testing.assert_allclose(enu(fence), area, rtol=0, atol=0.012)
    assert list(rally) == []
