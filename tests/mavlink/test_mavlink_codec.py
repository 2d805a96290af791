"""Pure encode/decode of the MAVLink bridge, without sockets."""

from __future__ import annotations

import hashlib
import math

import pytest
from mavlink_testkit import Gcs, make_sample
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.pilot import ManualVelocity, Release, SelectLeader, TakeManual
from cosim.sinks.mavlink import (
    CRC_EXTRAS,
    MODE_AUTO,
    MODE_FBWA,
    MODE_GUIDED,
    MODE_MANUAL,
    Inbound,
    TeamView,
    TelemetryContext,
    announcement,
    decode,
    encode,
    param_table,
    statustext_messages,
    suggestion_text,
)
from cosim.sinks.mavlink_frames import load_signing_key, split_datagram, x25_crc

CTX = TelemetryContext(origin_lat_deg=47.0, origin_lon_deg=8.0, origin_alt_m=488.0, leader=1,
                       pilot_flown=False)


def roundtrip(msg, sysid=1):
    """Pack with pymavlink and decode again: what a ground station reads."""
    packer = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
    return M.MAVLink(None).decode(bytearray(msg.pack(packer)))


def view(**kw):
    base = dict(t=10.0, vehicle_ids=(1, 2, 3), leader=1, pilot_flown=False, gcs_sysid=255)
    base.update(kw)
    return TeamView(**base)


def inbound(data: bytes, signed_ok=False):
    fr = split_datagram(data)[0]
    return Inbound(M.MAVLink(None).decode(bytearray(fr.raw)), fr.sysid, fr.compid, signed_ok)


def test_global_position_units_and_frame():
    v = make_sample(2, 3.0, leader=1)
    m = roundtrip(encode(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, v, 3.0, CTX))
    assert m.time_boot_ms == 3000
    assert abs(m.lat - v.lat_deg * 1e7) <= 0.5 and abs(m.lon - v.lon_deg * 1e7) <= 0.5
    assert abs(m.alt - v.alt_m * 1e3) <= 0.5
    assert abs(m.relative_alt - (v.alt_m - 488.0) * 1e3) <= 0.5
    # ENU -> NED, cm/s
    assert abs(m.vx - 100 * v.vn_mps) <= 0.5 and abs(m.vy - 100 * v.ve_mps) <= 0.5
    assert m.vz == round(-100 * v.vu_mps)
    assert abs(m.hdg - math.degrees(v.heading_rad) * 100) <= 0.5


def test_attitude_and_hud():
    v = make_sample(1, 0.0, leader=1)
    a = roundtrip(encode(M.MAVLINK_MSG_ID_ATTITUDE, v, 0.5, CTX))
    assert math.isclose(a.roll, v.roll_rad, abs_tol=1e-6)
    assert -math.pi <= a.yaw <= math.pi
    assert math.isclose(math.cos(a.yaw), math.cos(v.heading_rad), abs_tol=1e-6)
    h = roundtrip(encode(M.MAVLINK_MSG_ID_VFR_HUD, v, 0.5, CTX))
    assert math.isclose(h.airspeed, 16.0, rel_tol=1e-6) and 0 <= h.heading < 360


def test_nan_sample_does_not_break_encoding():
    v = make_sample(1, 0.0, leader=1)
    bad = v._replace(heading_rad=math.nan, vn_mps=math.inf)
    m = roundtrip(encode(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, bad, 0.0, CTX))
    assert m.hdg == 65535 and m.vx == 0


@pytest.mark.parametrize("leader,pilot,vid,mode", [
    (1, False, 1, MODE_AUTO), (1, False, 2, MODE_GUIDED), (1, True, 1, MODE_FBWA),
])
def test_heartbeat_mode_mapping(leader, pilot, vid, mode):
    ctx = TelemetryContext(47.0, 8.0, 488.0, leader=leader, pilot_flown=pilot)
    hb = roundtrip(encode(M.MAVLINK_MSG_ID_HEARTBEAT, make_sample(vid, 0, leader, pilot), 0, ctx))
    assert hb.type == M.MAV_TYPE_FIXED_WING and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert hb.custom_mode == mode and hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def test_unknown_message_id_refused_by_encode():
    with pytest.raises(ValueError, match="not produced"):
        encode(M.MAVLINK_MSG_ID_SCALED_IMU, make_sample(1, 0, 1), 0.0, CTX)


def test_statustext_short_and_chunked():
    (one,) = statustext_messages("switch to UAV 2 in 4 s", M.MAV_SEVERITY_NOTICE)
    assert roundtrip(one).text == "switch to UAV 2 in 4 s" and one.id == 0
    text = "x" * 120
    parts = statustext_messages(text, M.MAV_SEVERITY_NOTICE, chunk_id=7)
    got = [roundtrip(p) for p in parts]
    assert [p.chunk_seq for p in got] == [0, 1, 2] and {p.id for p in got} == {7}
    assert "".join(p.text for p in got) == text
    exact = statustext_messages("y" * 100, M.MAV_SEVERITY_NOTICE)
    assert len(exact) == 3 and exact[-1].text == ""   # terminator chunk


def test_suggestion_text():
    assert suggestion_text(1, 2, 4.2, False) == "switch to UAV 2 in 4 s"
    assert suggestion_text(1, 2, 0.0, True) == "switch to UAV 2 now"
    assert suggestion_text(1, 2, 0.2, False) == "switch to UAV 2 in <1 s"
    assert suggestion_text(1, None, None, False) == "keep UAV 1 as leader"
    assert len(suggestion_text(99, 98, 1e9, False)) <= 50


def test_mode_auto_on_follower_designates_it():
    d = decode(inbound(Gcs().set_mode(2, MODE_AUTO)), view())
    assert d.commands == (SelectLeader(2, source="mavlink:255"),)
    (vid, ack), = d.replies
    assert vid == 2 and ack.command == M.MAVLINK_MSG_ID_SET_MODE
    assert ack.result == M.MAV_RESULT_ACCEPTED


def test_do_set_mode_manual_and_release():
    g = Gcs()
    d = decode(inbound(g.command(1, M.MAV_CMD_DO_SET_MODE, 1, MODE_MANUAL)), view())
    assert d.commands == (TakeManual(source="mavlink:255"),) and d.manual_mode == MODE_MANUAL
    d = decode(inbound(g.command(1, M.MAV_CMD_DO_SET_MODE, 1, MODE_AUTO)),
               view(pilot_flown=True))
    assert d.commands == (Release(source="mavlink:255"),)
    d = decode(inbound(g.command(3, M.MAV_CMD_DO_SET_MODE, 1, MODE_FBWA)), view())
    assert d.commands == (SelectLeader(3, source="mavlink:255"), TakeManual(source="mavlink:255"))
    d = decode(inbound(g.command(1, M.MAV_CMD_DO_SET_MODE, 1, M.PLANE_MODE_RTL)), view())
    assert d.commands == () and d.replies[0][1].result == M.MAV_RESULT_UNSUPPORTED


def test_do_follow_designates_leader():
    d = decode(inbound(Gcs().command(3, M.MAV_CMD_DO_FOLLOW, 2)), view())
    assert d.commands == (SelectLeader(2, source="mavlink:255"),)
    assert d.replies[0][1].result == M.MAV_RESULT_ACCEPTED
    d = decode(inbound(Gcs().command(3, M.MAV_CMD_DO_FOLLOW, 9)), view())
    assert d.commands == () and d.replies[0][1].result == M.MAV_RESULT_DENIED


def test_control_from_other_sysid_refused():
    d = decode(inbound(Gcs(sysid=200).set_mode(2, MODE_AUTO)), view())
    assert d.commands == () and d.drop == "unauthorized"
    assert d.replies[0][1].result == M.MAV_RESULT_DENIED
    # with signing required, an unsigned message from the right id is refused too
    d = decode(inbound(Gcs().set_mode(2, MODE_AUTO)), view(signing=True))
    assert d.commands == () and d.drop == "unauthorized"


def test_manual_control_maps_to_velocity():
    g = Gcs()
    d = decode(inbound(g.manual(1, 1000, 0)), view(pilot_flown=True))
    (cmd,) = d.commands
    assert isinstance(cmd, ManualVelocity) and d.manual_input
    assert math.isclose(cmd.north_mps, 25.0) and math.isclose(cmd.east_mps, 0.0, abs_tol=1e-12)
    d = decode(inbound(g.manual(1, 1000, 1000)), view(pilot_flown=True))
    assert math.isclose(math.hypot(d.commands[0].east_mps, d.commands[0].north_mps), 25.0)
    # not pilot-flown, a follower as target, or out-of-range axes: nothing
    assert decode(inbound(g.manual(1, 500, 0)), view()).commands == ()
    assert decode(inbound(g.manual(2, 500, 0)), view(pilot_flown=True)).commands == ()
    d = decode(inbound(g.manual(1, 32767, 0)), view(pilot_flown=True))
    assert d.commands == () and d.drop == "invalid_value"


def test_rc_override_maps_like_manual_control():
    msg = M.MAVLink_rc_channels_override_message(1, 1, 2000, 1000, *([65535] * 6))
    d = decode(inbound(Gcs().pack(msg)), view(pilot_flown=True))
    (cmd,) = d.commands
    assert math.isclose(cmd.east_mps, 25 / math.sqrt(2)) and math.isclose(cmd.north_mps,
                                                                          25 / math.sqrt(2))


def test_non_finite_command_params_refused():
    d = decode(inbound(Gcs().command(2, M.MAV_CMD_DO_SET_MODE, 1, math.nan)), view())
    assert d.commands == () and d.drop == "invalid_value"
    assert d.replies[0][1].result == M.MAV_RESULT_DENIED


def test_unknown_target_dropped():
    d = decode(inbound(Gcs().set_mode(7, MODE_AUTO)), view())
    assert d.commands == () and d.replies == () and d.drop == "unknown_target"


def test_unsupported_command_acked():
    d = decode(inbound(Gcs().command(1, M.MAV_CMD_NAV_LAND)), view())
    assert d.replies[0][1].result == M.MAV_RESULT_UNSUPPORTED


def test_parameter_protocol():
    g = Gcs(sysid=17)   # reads are open to anyone
    d = decode(inbound(g.pack(M.MAVLink_param_request_list_message(2, 1))), view())
    values = {m.param_id: m.param_value for _, m in d.replies}
    assert len(d.replies) == len(param_table(view(), 2))
    assert {m.param_count for _, m in d.replies} == {len(d.replies)}
    assert sorted(m.param_index for _, m in d.replies) == list(range(len(d.replies)))
    assert values["FOLL_SYSID"] == 1 and values["SYSID_THISMAV"] == 2
    d = decode(inbound(g.pack(M.MAVLink_param_request_read_message(1, 1, b"FOLL_SYSID", -1))),
               view())
    assert d.replies[0][1].param_value == 0          # the leader follows nobody
    # writes: unknown refused without reply, read-only echoed, writable applied and range-checked
    g = Gcs()
    d = decode(inbound(g.pack(M.MAVLink_param_set_message(1, 1, b"NO_SUCH", 1.0, 9))), view())
    assert d.replies == () and d.settings is None and d.drop == "unknown_param"
    d = decode(inbound(g.pack(M.MAVLink_param_set_message(1, 1, b"FOLL_SYSID", 3, 6))), view())
    assert d.settings is None and d.replies[0][1].param_value == 0
    d = decode(inbound(g.pack(M.MAVLink_param_set_message(1, 1, b"MAN_TIMEOUT", 3.0, 9))), view())
    assert d.settings.manual_timeout_s == 3.0 and d.replies[0][1].param_value == 3.0
    d = decode(inbound(g.pack(M.MAVLink_param_set_message(1, 1, b"MAN_TIMEOUT", math.inf, 9))),
               view())
    assert d.settings is None and d.drop == "invalid_value"


def test_mission_ftp_and_setup_signing():
    g = Gcs()
    d = decode(inbound(g.pack(M.MAVLink_mission_request_list_message(1, 1, 0))), view())
    assert d.replies[0][1].count == 0 and d.replies[0][1].target_system == 255
    req = [0] * 251
    req[0], req[3] = 41, 4         # seq 41, OpenFileRO
    d = decode(inbound(g.pack(M.MAVLink_file_transfer_protocol_message(0, 1, 1, req))), view())
    nak = bytes(d.replies[0][1].payload)
    assert int.from_bytes(nak[:2], "little") == 42 and nak[3] == 129 and nak[5] == 4
    d = decode(inbound(g.pack(M.MAVLink_setup_signing_message(1, 1, [1] * 32, 1))), view())
    assert d.drop == "setup_signing_refused" and d.replies == ()


def test_message_requests_and_intervals():
    g = Gcs()
    d = decode(inbound(g.command(2, M.MAV_CMD_REQUEST_MESSAGE,
                                 M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)), view())
    assert d.send_now == ((2, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION),)
    d = decode(inbound(g.command(2, M.MAV_CMD_SET_MESSAGE_INTERVAL,
                                 M.MAVLINK_MSG_ID_ATTITUDE, 50000)), view())
    assert d.intervals == ((2, M.MAVLINK_MSG_ID_ATTITUDE, 0.05),)
    d = decode(inbound(g.command(2, M.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 50000)), view())
    assert d.intervals == () and d.replies[0][1].result == M.MAV_RESULT_UNSUPPORTED


def test_autopilot_version_claims_missions_not_ftp():
    m = roundtrip(encode(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, make_sample(1, 0, 1), 0.0, CTX))
    assert m.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert not m.capabilities & M.MAV_PROTOCOL_CAPABILITY_FTP
    # QGroundControl downloads fences and rally points only from vehicles that claim them
    for cap in (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT, M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
                M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY):
        assert m.capabilities & cap


def test_autopilot_version_of_pre_release_and_dev_versions(monkeypatch):
    import cosim

    for version, want in (("0.2.0rc1", (0, 2, 0)), ("1.4.dev3", (1, 4, 0)), ("2", (2, 0, 0))):
        monkeypatch.setattr(cosim, "__version__", version)
        m = roundtrip(encode(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, make_sample(1, 0, 1), 0.0, CTX))
        sw = m.flight_sw_version
        assert ((sw >> 24) & 255, (sw >> 16) & 255, (sw >> 8) & 255) == want, version


def test_split_datagram_recovers_after_truncated_frame():
    g = Gcs()
    a, b = g.set_mode(2, MODE_AUTO), g.set_mode(3, MODE_AUTO)
    # a truncated frame whose declared length reaches into the next, valid one
    frames = split_datagram(a[:-3] + b, CRC_EXTRAS)
    assert [f.raw for f in frames] == [b]
    assert [f.raw for f in split_datagram(b"junk" + a + b, CRC_EXTRAS)] == [a, b]
    assert split_datagram(b"\xfd\x09", CRC_EXTRAS) == []
    corrupt = bytearray(a)
    corrupt[12] ^= 0x40
    assert split_datagram(bytes(corrupt), CRC_EXTRAS) == []


def test_x25_crc_matches_pymavlink():
    from pymavlink.generator.mavcrc import x25crc
    for data in (b"", b"123456789", bytes(range(256))):
        assert x25_crc(data) == x25crc(data).crc


def test_load_signing_key(tmp_path):
    assert load_signing_key("hunter2") == hashlib.sha256(b"hunter2").digest()
    raw = bytes(range(32))
    (tmp_path / "k.bin").write_bytes(raw)
    assert load_signing_key(str(tmp_path / "k.bin")) == raw
    (tmp_path / "k.hex").write_text(raw.hex() + "\n")
    assert load_signing_key(tmp_path / "k.hex") == raw
    (tmp_path / "k.txt").write_text("hunter2\n")
    assert load_signing_key(tmp_path / "k.txt") == hashlib.sha256(b"hunter2").digest()
    with pytest.raises(ValueError, match="empty"):
        load_signing_key("")
    with pytest.raises(ValueError, match="not found"):
        load_signing_key(str(tmp_path / "typo.key"))


def test_url_parsing():
    from cosim.sinks.mavlink_transport import parse_url
    assert str(parse_url("udpout:127.0.0.1:14550")) == "udpout:127.0.0.1:14550"
    assert parse_url("udp:0.0.0.0:14550").mode == "udpin"
    u = parse_url("udpout:127.0.0.1:14550+10")
    assert u.step == 10 and u.for_vehicle(2).port == 14570
    assert parse_url("udpin:0.0.0.0:14550+").step == 1
    for bad, why in [("udpout:127.0.0.1", "MODE:HOST:PORT"), ("tcp:h:1", "mode"),
                     ("udpout:h:0", "out of range"), ("udpout:h:1+x", "step"),
                     ("udpin:h:0+1", "out of range"), ("udpout::1", "empty host")]:
        with pytest.raises(ValueError, match=why):
            parse_url(bad)
    with pytest.raises(ValueError, match="port 65540"):
        parse_url("udpout:h:65530+5").for_vehicle(2)
    from cosim.sinks.mavlink_transport import UdpEndpoint
    ep = UdpEndpoint(parse_url("udpout:no-such-host.invalid:14550"), lambda data, sender: None)
    with pytest.raises(ValueError, match=r"udpout:no-such-host.invalid:14550: cannot resolve"):
        ep.open()       # names the URL (was a bare socket.gaierror)


def test_rate_limiter_buckets_and_bound():
    from cosim.sinks.mavlink_frames import RateLimiter
    now = [0.0]
    rl = RateLimiter(rate=10.0, burst=5.0, max_senders=3, clock=lambda: now[0])
    assert [rl.allow("a") for _ in range(7)] == [True] * 5 + [False] * 2
    now[0] += 0.25                    # 2.5 tokens back
    assert [rl.allow("a") for _ in range(3)] == [True, True, False]
    assert rl.allow("b")              # another sender has its own bucket
    for s in "cdefg":
        rl.allow(s)
    assert len(rl) == 3               # bounded table
    with pytest.raises(ValueError, match="positive"):
        RateLimiter(rate=0)


def test_sys_status_never_reports_a_fence_breach():
    """MAVProxy says "fence breach" when the GEOFENCE health bit is clear."""
    fence = M.MAV_SYS_STATUS_GEOFENCE
    for present in (False, True):
        ctx = TelemetryContext(origin_lat_deg=47.0, origin_lon_deg=8.0, origin_alt_m=488.0,
                               leader=1, pilot_flown=False, fence_present=present)
        m = roundtrip(encode(M.MAVLINK_MSG_ID_SYS_STATUS, make_sample(1, 0, 1), 0.0, ctx))
        assert m.onboard_control_sensors_health & fence
        assert bool(m.onboard_control_sensors_present & fence) == present
        assert not m.onboard_control_sensors_enabled & fence     # nothing enforces it
        # every other sensor: present, enabled and healthy alike
        others = m.onboard_control_sensors_present & ~fence
        assert others and m.onboard_control_sensors_enabled == others
        assert m.onboard_control_sensors_health & ~fence == others


def test_announcement_only_on_news():
    a = announcement(None, 10.0, 1, 2, 8.0, False)
    assert a.text == "switch to UAV 2 in 8 s"
    # the countdown running as announced, then due and still advised: no news
    for t, left in ((11.0, 7.1), (15.0, 3.0), (18.0, 0.0), (25.0, 0.0), (40.0, 0.0)):
        assert announcement(a, t, 1, 2, left, False) is None
    # a moved switching time is
    assert announcement(a, 12.0, 1, 2, 12.0, False).text == "switch to UAV 2 in 12 s"
    now = announcement(a, 18.0, 1, 2, 0.0, True)
    assert now.text == "switch to UAV 2 now"
    assert announcement(now, 30.0, 1, 2, 0.0, True) is None
    # "keep" in either form (no suggestion, or the leader itself) is one announcement
    keep = announcement(now, 31.0, 1, None, None, False)
    assert keep.text == "keep UAV 1 as leader"
    assert announcement(keep, 32.0, 1, 1, 0.0, False) is None
    assert announcement(keep, 33.0, 1, 1, 0.0, True) is None
    assert announcement(keep, 34.0, 3, None, None, False).text == "keep UAV 3 as leader"
