"""The bridge as a sink, driven by synthetic snapshots, without sockets."""

from __future__ import annotations

import math
from collections import Counter

import pytest
from mavlink_testkit import FakeSuggestion, Gcs, make_snapshot
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.pilot import ManualVelocity, Release, SelectLeader, TakeManual
from cosim.sinks import Event
from cosim.sinks.mavlink import MODE_AUTO, MODE_FBWA, MavlinkBridge


def fly(bridge, t0, t1, leader=1, pilot_flown=False, rate=20.0):
    n = round((t1 - t0) * rate)
    for k in range(n):
        bridge.on_tick(make_snapshot(t0 + k / rate, leader=leader, pilot_flown=pilot_flown))
    return t0 + n / rate


def by_type(sent, vid=None):
    c = Counter()
    for v, m in sent:
        if vid is None or v == vid:
            c[m.get_type()] += 1
    return c


def test_telemetry_rates_follow_simulation_time(bridge_factory, sent):
    b = bridge_factory()
    fly(b, 0.0, 10.0)
    c = by_type(sent, vid=2)
    # 10 s of simulation time at the documented default rates
    assert c["HEARTBEAT"] == 10 and c["GLOBAL_POSITION_INT"] == 50 and c["ATTITUDE"] == 100
    assert c["VFR_HUD"] == 40 and c["SYS_STATUS"] == 10 and c["GPS_RAW_INT"] == 10
    assert c["EXTENDED_SYS_STATE"] == 10 and c["HOME_POSITION"] == 2
    assert {v for v, _ in sent} == {1, 2, 3}


def test_set_message_interval_is_clamped_and_honoured(bridge_factory, sent):
    b = bridge_factory()
    t = fly(b, 0.0, 1.0)
    g = Gcs()
    b.feed_datagram(g.command(2, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 1000))
    b.feed_datagram(g.command(2, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1))
    sent.clear()
    fly(b, t, t + 2.0)
    c = by_type(sent, vid=2)
    assert c["HEARTBEAT"] == 40          # 1 ms asked, clamped to the 20 Hz tick
    assert c["ATTITUDE"] == 0 and by_type(sent, vid=1)["ATTITUDE"] == 20
    acks = [m for _, m in sent if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks] == [M.MAV_RESULT_ACCEPTED] * 2


def test_request_data_stream_all(bridge_factory, sent):
    b = bridge_factory()
    t = fly(b, 0.0, 1.0)
    b.feed_datagram(Gcs().pack(M.MAVLink_request_data_stream_message(1, 1, 0, 2, 1)))
    sent.clear()
    fly(b, t, t + 2.0)
    c = by_type(sent, vid=1)
    assert c["GLOBAL_POSITION_INT"] == 4 and c["ATTITUDE"] == 4 and c["HEARTBEAT"] == 2


def test_designate_fly_release_and_timeout(bridge_factory, pilot_queue, sent):
    b = bridge_factory(manual_timeout_s=1.0)
    g = Gcs()
    t = fly(b, 0.0, 0.5)
    b.feed_datagram(g.set_mode(2, MODE_AUTO))
    t = fly(b, t, t + 0.1)
    assert pilot_queue.drain() == [SelectLeader(2, source="mavlink:255")]
    # the runner makes 2 the leader; the pilot takes it in FBWA and flies north-east
    t = fly(b, t, t + 0.1, leader=2)
    b.feed_datagram(g.set_mode(2, MODE_FBWA))
    t = fly(b, t, t + 0.1, leader=2)
    assert pilot_queue.drain() == [TakeManual(source="mavlink:255")]
    for _ in range(10):
        b.feed_datagram(g.manual(2, 600, 800))
        t = fly(b, t, t + 0.1, leader=2, pilot_flown=True)
    cmds = pilot_queue.drain()
    assert len(cmds) == 10 and all(isinstance(c, ManualVelocity) for c in cmds)
    assert math.isclose(cmds[0].east_mps, 20.0) and math.isclose(cmds[0].north_mps, 15.0)
    hb = [m for v, m in sent if v == 2 and m.get_type() == "HEARTBEAT"][-1]
    assert hb.custom_mode == MODE_FBWA
    # the stick goes quiet: after 1 s of simulation time the leader is handed back
    t = fly(b, t, t + 0.9, leader=2, pilot_flown=True)
    assert pilot_queue.drain() == []
    t = fly(b, t, t + 0.3, leader=2, pilot_flown=True)
    assert pilot_queue.drain() == [Release(source="mavlink-timeout")]
    texts = [m.text for _, m in sent if m.get_type() == "STATUSTEXT"]
    assert any("back to AUTO" in s for s in texts)
    # an explicit release: AUTO on the pilot-flown leader
    b.feed_datagram(g.set_mode(2, M.PLANE_MODE_MANUAL))
    t = fly(b, t, t + 0.1, leader=2)
    b.feed_datagram(g.set_mode(2, MODE_AUTO))
    fly(b, t, t + 0.1, leader=2, pilot_flown=True)
    assert pilot_queue.drain() == [TakeManual(source="mavlink:255"), Release(source="mavlink:255")]


def test_suggestion_statustext_and_values(bridge_factory, sent):
    b = bridge_factory()
    t = fly(b, 0.0, 1.0)
    sent.clear()
    merits = {1: 0.0, 2: 12.5, 3: 3.0}
    b.on_advice(t, FakeSuggestion(t, 1, 2, 4.2, False, merits))
    # the countdown proceeding as announced is not announced again
    for k in range(1, 4):
        b.on_advice(t + k, FakeSuggestion(t + k, 1, 2, 4.2 - k, False, merits))
    b.on_advice(t + 4, FakeSuggestion(t + 4, 1, 2, 0.0, True, merits))
    b.on_advice(t + 5, FakeSuggestion(t + 5, 1, 3, 30.0, False, merits))
    texts = [(v, m.text, m.severity) for v, m in sent if m.get_type() == "STATUSTEXT"]
    assert texts == [(1, "switch to UAV 2 in 4 s", M.MAV_SEVERITY_NOTICE),
                     (1, "switch to UAV 2 now", M.MAV_SEVERITY_NOTICE),
                     (1, "switch to UAV 3 in 30 s", M.MAV_SEVERITY_NOTICE)]
    vals = {m.name: m.value for v, m in sent if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert vals["SUGG_UAV"] == 3 and vals["SUGG_IN"] == 30.0 and vals["MERIT_2"] == 12.5
    sent.clear()
    fly(b, t + 5, t + 8)
    # ticks t+5 .. t+8 (exclusive); sent at t+5 by on_advice, then at 1 Hz: t+6, t+7
    assert by_type(sent)["NAMED_VALUE_FLOAT"] == 2 * 6


def test_statustext_once_per_advice_change(bridge_factory, sent):
    """An advice that stays the same for seconds (a due switch the pilot has not made, the
    pilot-flown leader suggested for itself) is one STATUSTEXT, from the leader's system."""
    b = bridge_factory()
    t = fly(b, 0.0, 1.0, leader=3)
    sent.clear()
    # (best, switch_in, switch_now) at 10 Hz: a 6 s countdown, then due for 10 s, then the
    # leader suggested for itself for 10 s, no suggestion, a blip, no suggestion
    advice = [(2, max(0.0, 6.0 - 0.1 * k), False) for k in range(60)]
    advice += [(2, 0.0, True)] * 100 + [(3, 0.0, False)] * 100 + [(None, None, False)] * 20
    advice += [(1, 0.0, False), (None, None, False)]
    for k, (best, switch_in, now) in enumerate(advice):
        tk = t + 0.1 * k
        b.on_advice(tk, FakeSuggestion(tk, 3, best, switch_in, now))
    texts = [(v, m.text) for v, m in sent if m.get_type() == "STATUSTEXT"]
    assert texts == [(3, "switch to UAV 2 in 6 s"), (3, "switch to UAV 2 now"),
                     (3, "keep UAV 3 as leader"), (3, "switch to UAV 1 in <1 s"),
                     (3, "keep UAV 3 as leader")]


def test_leader_change_pushes_params_and_event_text(bridge_factory, sent):
    b = bridge_factory()
    t = fly(b, 0.0, 0.5)
    sent.clear()
    fly(b, t, t + 0.1, leader=3)
    foll = {(v, m.param_value) for v, m in sent
            if m.get_type() == "PARAM_VALUE" and m.param_id == "FOLL_SYSID"}
    assert foll == {(1, 3.0), (2, 3.0), (3, 0.0)}
    b.on_event(Event(t=1.0, kind="failure", message="UAV 2 engine out", vehicle=2))
    assert (2, "UAV 2 engine out") in {(v, m.text) for v, m in sent
                                       if m.get_type() == "STATUSTEXT"}


def test_connect_sequence_answers(bridge_factory, sent):
    """What QGroundControl and MAVProxy ask on connect gets an answer, never silence."""
    b = bridge_factory()
    t = fly(b, 0.0, 0.2)
    g = Gcs()
    sent.clear()
    b.feed_datagram(g.command(1, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1))
    b.feed_datagram(g.command(1, M.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1))
    b.feed_datagram(g.pack(M.MAVLink_param_request_list_message(1, 1)))
    b.feed_datagram(g.pack(M.MAVLink_mission_request_list_message(1, 1, 0)))
    b.feed_datagram(g.command(1, M.MAV_CMD_GET_HOME_POSITION))
    fly(b, t, t + 0.05)
    c = by_type(sent, vid=1)
    assert c["AUTOPILOT_VERSION"] == 1 and c["MISSION_COUNT"] == 1 and c["PARAM_VALUE"] == 8
    assert c["HOME_POSITION"] >= 1
    acks = {m.command: m.result for _, m in sent if m.get_type() == "COMMAND_ACK"}
    assert acks[M.MAV_CMD_REQUEST_PROTOCOL_VERSION] == M.MAV_RESULT_UNSUPPORTED
    assert acks[M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES] == M.MAV_RESULT_ACCEPTED


def test_constructor_rejects_bad_input():
    with pytest.raises(ValueError, match="gcs_sysid"):
        MavlinkBridge(urls=[], gcs_sysid=0)
    with pytest.raises(ValueError, match="signing_key"):
        MavlinkBridge(urls=[], signing_key=b"short")
    with pytest.raises(ValueError, match="mode 'tcp'"):
        MavlinkBridge(urls=["tcp:127.0.0.1:5760"])
    with pytest.raises(ValueError, match="port"):
        MavlinkBridge(urls=["udpout:127.0.0.1:x"])
    with pytest.raises(ValueError, match="manual_timeout_s"):
        MavlinkBridge(urls=[], manual_timeout_s=math.nan)


def test_gcs_sysid_colliding_with_vehicle_rejected(run_info, pilot_queue):
    b = MavlinkBridge(urls=[], gcs_sysid=2)
    with pytest.raises(ValueError, match="collides"):
        b.start(run_info, pilot_queue)


def test_reply_budget_bounds_work_per_tick(bridge_factory, sent):
    """200 parameter-list requests (8 replies each) are served over several ticks, each tick
    sending at most the budget (plus one message's replies and the due telemetry)."""
    b = bridge_factory(max_replies_per_tick=64, rx_queue_size=1000, max_per_tick=1000,
                       sender_rate_hz=1e9, sender_burst=1e9, max_datagrams_per_tick=1000)
    req = Gcs(sysid=17).pack(M.MAVLink_param_request_list_message(1, 1))
    for _ in range(200):
        b.feed_datagram(req)
    per_tick = []
    t = 0.0
    while b._rx.qsize() and len(per_tick) < 100:
        sent.clear()
        b.on_tick(make_snapshot(t))
        per_tick.append(sum(1 for _, m in sent if m.get_type() == "PARAM_VALUE"))
        t += 0.05
    assert sum(per_tick) == 200 * 8
    assert max(per_tick) <= 64 + 8


def test_refused_mavlink_command_is_explained_to_the_pilot(bridge_factory, sent):
    b = bridge_factory()
    fly(b, 0.0, 0.1)
    b.on_event(Event(t=0.1, kind="pilot", vehicle=1, message="TakeManual from mavlink:255 "
                     "ignored: already flying the leader",
                     data={"applied": False, "command": {"command": "TakeManual",
                                                         "source": "mavlink:255"}}))
    b.on_event(Event(t=0.1, kind="pilot", vehicle=1, message="Release from script ignored",
                     data={"applied": False, "command": {"command": "Release",
                                                         "source": "script"}}))
    texts = [m.text for _, m in sent if m.get_type() == "STATUSTEXT"]
    assert texts == ["TakeManual from mavlink:255 ignored: already flying the leader"[:50],
                     "TakeManual from mavlink:255 ignored: already flying the leader"[50:]]


def test_unknown_message_id_is_dropped(bridge_factory, pilot_queue):
    from cosim.sinks.mavlink_frames import x25_crc
    b = bridge_factory()
    hdr = bytes([0xFD, 2, 0, 0, 0, 255, 190]) + (0xABCDE).to_bytes(3, "little")
    body = hdr[1:] + b"\x01\x02"
    frame = hdr[:1] + body + x25_crc(body).to_bytes(2, "little")
    b.feed_datagram(frame)
    fly(b, 0.0, 0.1)
    assert b.stats["no_valid_frame"] == 1 and b._rx.qsize() == 0 and pilot_queue.drain() == []
