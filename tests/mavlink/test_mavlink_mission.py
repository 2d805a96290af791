"""The mission protocol: the scenario's path, areas and (empty) rally list, download only."""

from __future__ import annotations

import numpy as np
import pytest
from mavlink_testkit import ORIGIN, Gcs, make_run, make_snapshot
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.mission import MissionPath, geodetic_to_enu
from cosim.pilot import PilotQueue
from cosim.sinks import mavlink_mission as mm
from cosim.sinks.mavlink import CRC_EXTRAS, Inbound, MavlinkBridge, TeamView, decode
from cosim.sinks.mavlink_frames import split_datagram
from cosim.sinks.mavlink_mission import Missions, build_missions, mission_reply

WAYPOINTS = [(0.0, 0.0), (2000.0, 0.0), (2000.0, 300.0), (0.0, 300.0)]
AREA = [(150.0, 750.0), (500.0, 750.0), (500.0, 1050.0), (150.0, 1050.0)]
TRIANGLE = [(-100.0, -100.0), (-300.0, -100.0), (-200.0, -300.0)]


def run_with(loop=False, areas=(AREA, TRIANGLE)):
    path = MissionPath.from_waypoints(WAYPOINTS, speed=22.0, turn_radius=100.0, loop=loop)
    return make_run(path=path, areas=areas)


def inbound(data: bytes) -> Inbound:
    fr = split_datagram(data)[0]
    return Inbound(M.MAVLink(None).decode(bytearray(fr.raw)), fr.sysid, fr.compid)


def enu(items):
    """East/north (m) of global items, by the mission module's independent inverse."""
    lat = np.array([it.x for it in items])
    lon = np.array([it.y for it in items])
    return geodetic_to_enu(lat, lon, ORIGIN)


def test_numbers_are_the_dialects():
    assert mm.MISSION_TYPE_MISSION == M.MAV_MISSION_TYPE_MISSION
    assert mm.MISSION_TYPE_FENCE == M.MAV_MISSION_TYPE_FENCE
    assert mm.MISSION_TYPE_RALLY == M.MAV_MISSION_TYPE_RALLY
    assert mm.MISSION_TYPE_ALL == M.MAV_MISSION_TYPE_ALL
    assert mm.FRAME_GLOBAL == M.MAV_FRAME_GLOBAL and mm.FRAME_MISSION == M.MAV_FRAME_MISSION
    assert mm.FRAME_GLOBAL_RELATIVE_ALT == M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert mm.CMD_NAV_WAYPOINT == M.MAV_CMD_NAV_WAYPOINT and mm.CMD_DO_JUMP == M.MAV_CMD_DO_JUMP
    assert mm.CMD_FENCE_POLYGON_VERTEX_INCLUSION == \
        M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    assert mm.RESULT_ACCEPTED == M.MAV_MISSION_ACCEPTED
    assert mm.RESULT_UNSUPPORTED == M.MAV_MISSION_UNSUPPORTED
    assert mm.RESULT_INVALID_SEQUENCE == M.MAV_MISSION_INVALID_SEQUENCE
    assert mm.RESULT_DENIED == M.MAV_MISSION_DENIED


def test_mission_is_home_then_the_waypoints_at_each_layer():
    run = run_with()
    lists = build_missions(run)
    assert set(lists) == {1, 2, 3}
    for vid, ms in lists.items():
        home, *wps = ms.mission
        assert (home.frame, home.command) == (M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT)
        assert (home.x, home.y, home.z) == ORIGIN
        assert len(wps) == len(WAYPOINTS)
        assert {(w.frame, w.command) for w in wps} == {(M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                                       M.MAV_CMD_NAV_WAYPOINT)}
        assert {w.z for w in wps} == {run.altitude_layers_m[vid]}
        # back to ENU by cosim.mission's own WGS84 inverse: the scenario's waypoints (to a mm;
        # the conversion goes through the tangent plane, the inverse along the ellipsoid)
        np.testing.assert_allclose(enu(wps), WAYPOINTS, rtol=0, atol=1e-3)
    assert lists[1].mission[1:] != lists[2].mission[1:]      # layers differ


def test_a_looping_path_closes_and_jumps_back():
    (ms, *_) = build_missions(run_with(loop=True)).values()
    _home, *wps, jump = ms.mission
    np.testing.assert_allclose(enu(wps), [*WAYPOINTS, WAYPOINTS[0]], rtol=0, atol=1e-3)
    assert (jump.frame, jump.command, jump.param1, jump.param2) == (
        M.MAV_FRAME_MISSION, M.MAV_CMD_DO_JUMP, 2.0, -1.0)


def test_fence_is_the_areas_as_inclusion_polygons():
    ms = build_missions(run_with())[2]
    assert len(ms.fence) == len(AREA) + len(TRIANGLE)
    assert [it.param1 for it in ms.fence] == [4.0] * 4 + [3.0] * 3
    assert {(it.frame, it.command) for it in ms.fence} == {
        (M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION)}
    np.testing.assert_allclose(enu(ms.fence), [*AREA, *TRIANGLE], rtol=0, atol=1e-3)
    assert ms.rally == ()


def test_no_path_no_areas_serves_empty_lists():
    ms = build_missions(make_run())[1]
    assert ms == Missions()


def test_reply_protocol():
    ms = build_missions(run_with())[1]
    n = len(ms.mission)
    r = mission_reply("request_list", ms, mm.MISSION_TYPE_MISSION)
    assert (r.kind, r.count, r.mission_type) == ("count", n, 0)
    assert mission_reply("request_list", ms, mm.MISSION_TYPE_FENCE).count == 7
    assert mission_reply("request_list", ms, mm.MISSION_TYPE_RALLY).count == 0
    r = mission_reply("request_int", ms, mm.MISSION_TYPE_MISSION, seq=2)
    assert (r.kind, r.seq, r.item) == ("item_int", 2, ms.mission[2])
    r = mission_reply("request", ms, mm.MISSION_TYPE_FENCE, seq=6)
    assert (r.kind, r.item) == ("item", ms.fence[6])
    for seq in (n, -1, 65535):
        r = mission_reply("request_int", ms, mm.MISSION_TYPE_MISSION, seq=seq)
        assert (r.kind, r.result) == ("ack", mm.RESULT_INVALID_SEQUENCE)
    assert mission_reply("request_list", ms, 7).result == mm.RESULT_UNSUPPORTED
    assert mission_reply("ack", ms, mm.MISSION_TYPE_MISSION) is None
    with pytest.raises(ValueError, match="unknown request"):
        mission_reply("download", ms, 0)


def test_uploads_are_refused_unless_they_change_nothing():
    ms = build_missions(run_with())[1]
    denied = mm.RESULT_DENIED
    for req, mtype, count in [("count", 0, 3), ("count", 0, 0), ("count", 1, 2),
                              ("clear_all", 0, 0), ("clear_all", 1, 0), ("clear_all", 255, 0),
                              ("item", 0, 0), ("write_partial_list", 0, 0), ("count", 2, 1)]:
        assert mission_reply(req, ms, mtype, count=count).result == denied, (req, mtype)
    # the rally list is empty: clearing it, or uploading nothing, changes nothing
    assert mission_reply("clear_all", ms, 2).result == mm.RESULT_ACCEPTED
    assert mission_reply("count", ms, 2, count=0).result == mm.RESULT_ACCEPTED
    assert mission_reply("clear_all", Missions(), 255).result == mm.RESULT_ACCEPTED


def view_with(run):
    return TeamView(t=1.0, vehicle_ids=run.vehicle_ids, leader=1, pilot_flown=False,
                    missions=build_missions(run))


def test_decode_answers_with_messages_to_the_requester():
    run = run_with()
    v = view_with(run)
    g = Gcs(sysid=200)
    d = decode(inbound(g.pack(M.MAVLink_mission_request_list_message(2, 1, 1))), v)
    ((vid, cnt),) = d.replies
    assert vid == 2 and cnt.get_type() == "MISSION_COUNT" and cnt.count == 7
    assert (cnt.target_system, cnt.target_component, cnt.mission_type) == (200, 190, 1)
    d = decode(inbound(g.pack(M.MAVLink_mission_request_int_message(3, 1, 1, 0))), v)
    ((vid, it),) = d.replies
    lat, lon = mm.enu_to_latlon(ORIGIN, *WAYPOINTS[0])
    assert vid == 3 and it.get_type() == "MISSION_ITEM_INT" and it.seq == 1
    assert (it.x, it.y) == (round(lat * 1e7), round(lon * 1e7)) and it.z == 130.0
    assert (it.frame, it.command, it.autocontinue) == (3, 16, 1)
    d = decode(inbound(g.pack(M.MAVLink_mission_request_message(1, 1, 0, 1))), v)
    ((_, it),) = d.replies
    assert it.get_type() == "MISSION_ITEM" and it.param1 == 4.0
    # a broadcast request is answered by every vehicle
    d = decode(inbound(g.pack(M.MAVLink_mission_request_list_message(0, 0, 0))), v)
    assert [vid for vid, _ in d.replies] == [1, 2, 3]
    d = decode(inbound(g.pack(M.MAVLink_mission_request_list_message(9, 1, 0))), v)
    assert d.replies == () and d.drop == "unknown_target"
    d = decode(inbound(g.pack(M.MAVLink_mission_ack_message(1, 1, 0, 0))), v)
    assert d.replies == () and d.drop == ""


def test_decode_refuses_uploads_even_from_the_pilot():
    v = view_with(run_with())
    g = Gcs()
    for msg in (M.MAVLink_mission_count_message(1, 1, 5, 0),
                M.MAVLink_mission_clear_all_message(1, 1, 1),
                M.MAVLink_mission_item_int_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, 1, 2, 3, 0)):
        d = decode(inbound(g.pack(msg)), v)
        ((_, ack),) = d.replies
        assert ack.get_type() == "MISSION_ACK" and ack.type == M.MAV_MISSION_DENIED
        assert d.drop == "mission_write_refused"


def test_bridge_serves_its_run():
    """The bridge builds the lists from its RunInfo and the fence shows in SYS_STATUS."""
    sent = []
    b = MavlinkBridge(urls=[], tlog=False)
    b.add_listener(lambda vid, msg, data: sent.append((vid, msg, data)))
    b.start(run_with(), PilotQueue())
    try:
        g = Gcs()
        b.feed_datagram(g.pack(M.MAVLink_mission_request_list_message(1, 1, 0)))
        b.feed_datagram(g.pack(M.MAVLink_mission_request_int_message(1, 1, 4, 0)))
        b.on_tick(make_snapshot(0.0))
    finally:
        b.close({})
    got = {m.get_type(): m for v, m, _ in sent if v == 1}
    assert got["MISSION_COUNT"].count == 1 + len(WAYPOINTS)
    lat, lon = mm.enu_to_latlon(ORIGIN, *WAYPOINTS[3])
    assert (got["MISSION_ITEM_INT"].x, got["MISSION_ITEM_INT"].y) == (round(lat * 1e7),
                                                                      round(lon * 1e7))
    assert got["SYS_STATUS"].onboard_control_sensors_present & M.MAV_SYS_STATUS_GEOFENCE
    # the frames on the wire check (the new messages' CRC seeds are the dialect's)
    for _, m, data in sent:
        if m.get_type().startswith("MISSION"):
            (fr,) = split_datagram(data, CRC_EXTRAS)
            assert fr.msgid == m.get_msgId()
