"""End to end: a ground station downloads the mission and fence of a real (planar, realtime)
run with pymavlink over loopback UDP, is refused an upload, and the run's mavlink.tlog reads
back with mavutil.mavlink_connection."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.mission import geodetic_to_enu
from cosim.runner import build_mission, run
from cosim.scenario import load_scenario
from cosim.sinks.mavlink import MavlinkBridge
from cosim.sinks.mavlink_tlog import TLOG_NAME

pytestmark = pytest.mark.slow

TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)


class GroundStation(threading.Thread):
    """Downloads every list of every vehicle (MISSION_REQUEST_LIST, then MISSION_REQUEST_INT
    for each item, re-requesting what is missing, then MISSION_ACK), then tries an upload."""

    def __init__(self, conn, vehicles=(1, 2, 3)):
        super().__init__(daemon=True)
        self.c = conn
        self.vehicles = vehicles
        self.lists: dict[tuple[int, int], list] = {}
        self.upload_ack = None
        self.got: list = []
        self.error: str | None = None

    def recv(self, pred, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            self.got.append(m)
            if pred(m):
                return m
        return None

    def download(self, vid, mtype):
        def mine(m, kind):
            return (m.get_type() == kind and m.get_srcSystem() == vid
                    and m.mission_type == mtype)
        cnt = None
        for _ in range(5):
            self.c.mav.mission_request_list_send(vid, 1, mtype)
            cnt = self.recv(lambda m: mine(m, "MISSION_COUNT"), 1.0)
            if cnt is not None:
                break
        if cnt is None:
            raise TimeoutError(f"no MISSION_COUNT from {vid}, type {mtype}")
        items: dict[int, object] = {}
        for _ in range(5):
            missing = [s for s in range(cnt.count) if s not in items]
            if not missing:
                break
            for s in missing:
                self.c.mav.mission_request_int_send(vid, 1, s, mtype)
            end = time.monotonic() + 1.0
            while len(items) < cnt.count and time.monotonic() < end:
                m = self.recv(lambda m: mine(m, "MISSION_ITEM_INT"), end - time.monotonic())
                if m is not None:
                    items[m.seq] = m
        if len(items) != cnt.count:
            raise TimeoutError(f"items {sorted(items)} of {cnt.count} from {vid}, type {mtype}")
        self.c.mav.mission_ack_send(vid, 1, M.MAV_MISSION_ACCEPTED, mtype)
        return [items[s] for s in range(cnt.count)]

    def run(self):
        try:
            hb = set()
            while hb != set(self.vehicles):
                m = self.recv(lambda m: m.get_type() == "HEARTBEAT", 30.0)
                if m is None:
                    raise TimeoutError(f"heartbeats from {sorted(hb)} only")
                hb.add(m.get_srcSystem())
            for vid in self.vehicles:
                for mtype in TYPES:
                    self.lists[vid, mtype] = self.download(vid, mtype)
            self.c.mav.mission_count_send(1, 1, 3, M.MAV_MISSION_TYPE_MISSION)
            self.upload_ack = self.recv(lambda m: m.get_type() == "MISSION_ACK"
                                        and m.get_srcSystem() == 1, 3.0)
            self.recv(lambda m: False, 1.5)          # a SYS_STATUS of every vehicle, at 1 Hz
        except TimeoutError as exc:
            self.error = str(exc)


def test_ground_station_downloads_the_scenarios_mission_and_fence(tmp_path):
    sc = load_scenario("survey", ["fdm=planar", "duration=12", "advisor.enabled=false",
                                  "pilot.actions=[]"])
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255,
                                      source_component=190, dialect="ardupilotmega")
    gcs = GroundStation(conn)
    bridge = MavlinkBridge([f"udpout:127.0.0.1:{conn.port.getsockname()[1]}"])
    gcs.start()
    try:
        res = run(sc, out_dir=tmp_path, sinks=[bridge], realtime=True, plot=False)
    finally:
        gcs.join(timeout=20)
        conn.close()
    assert res.success
    assert gcs.error is None, gcs.error
    origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    waypoints = build_mission(sc).waypoints

    def enu(items):
        return geodetic_to_enu(np.array([m.x for m in items]) * 1e-7,
                               np.array([m.y for m in items]) * 1e-7, origin)

    for a in sc.aircraft:
        home, *wps = gcs.lists[a.id, M.MAV_MISSION_TYPE_MISSION]
        assert (home.frame, home.command) == (M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT)
        assert abs(home.x - origin[0] * 1e7) <= 0.5 and abs(home.y - origin[1] * 1e7) <= 0.5
        assert home.z == pytest.approx(origin[2])
        assert all((m.frame, m.command) == (M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                            M.MAV_CMD_NAV_WAYPOINT) for m in wps)
        assert {m.z for m in wps} == {a.altitude_m}
        # degE7 rounding: within 1.2 cm
        np.testing.assert_allclose(enu(wps), waypoints, rtol=0, atol=0.012)
        fence = gcs.lists[a.id, M.MAV_MISSION_TYPE_FENCE]
        vertices = [v for ar in sc.areas_of_interest for v in ar.vertices]
        counts = [float(len(ar.vertices)) for ar in sc.areas_of_interest
                  for _ in ar.vertices]
        assert [m.command for m in fence] == [
            M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION] * len(vertices)
        assert [m.param1 for m in fence] == counts
        np.testing.assert_allclose(enu(fence), vertices, rtol=0, atol=0.012)
        assert gcs.lists[a.id, M.MAV_MISSION_TYPE_RALLY] == []
    assert gcs.upload_ack is not None and gcs.upload_ack.type == M.MAV_MISSION_DENIED
    status = [m for m in gcs.got if m.get_type() == "SYS_STATUS"]
    assert {m.get_srcSystem() for m in status} == {1, 2, 3}
    fence_bit = M.MAV_SYS_STATUS_GEOFENCE
    assert all(m.onboard_control_sensors_health & fence_bit
               and m.onboard_control_sensors_present & fence_bit for m in status)

    # the link's log: every vehicle's heartbeats, the ground station's requests, in time order
    log = mavutil.mavlink_connection(str(tmp_path / TLOG_NAME), dialect="ardupilotmega")
    seen, times = {}, []
    while (m := log.recv_match()) is not None:
        seen.setdefault((m.get_type(), m.get_srcSystem()), 0)
        seen[m.get_type(), m.get_srcSystem()] += 1
        times.append(m._timestamp)
    log.close()
    assert all(seen.get(("HEARTBEAT", i), 0) >= 10 for i in (1, 2, 3))
    assert seen.get(("MISSION_REQUEST_INT", 255), 0) >= sum(
        len(v) for v in gcs.lists.values())
    assert seen.get(("MISSION_ITEM_INT", 2), 0) >= len(gcs.lists[2, 0]) + len(gcs.lists[2, 1])
    assert times == sorted(times) and times[-1] - times[0] <= sc.duration
