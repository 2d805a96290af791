"""MAVSDK (PyPI ``mavsdk``, which bundles its native library) reads every vehicle's position."""

from __future__ import annotations

import socket
import time

import pytest
from mavlink_testkit import make_snapshot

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
