"""The telemetry log: every frame of the link, both directions, readable by pymavlink."""

from __future__ import annotations

import struct

from mavlink_testkit import Gcs, make_run, make_snapshot
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.pilot import PilotQueue
from cosim.sinks.mavlink import MavlinkBridge
from cosim.sinks.mavlink_tlog import TLOG_EPOCH_S, TLOG_NAME, TlogWriter, tlog_usec


def read_tlog(path):
    """Every message of a .tlog as pymavlink reads it: (timestamp s, message)."""
    c = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while (m := c.recv_match()) is not None:
        out.append((m._timestamp, m))
    c.close()
    return out


def test_timestamps_are_simulation_time_on_a_fixed_epoch():
    assert tlog_usec(0.0) == TLOG_EPOCH_S * 10**6
    assert tlog_usec(12.5) == TLOG_EPOCH_S * 10**6 + 12_500_000
    assert tlog_usec(1e-6) & 3 == 0            # the link bits stay clear
    assert tlog_usec(-1.0) == tlog_usec(0.0)


def test_writer_keeps_time_monotonic(tmp_path):
    w = TlogWriter(tmp_path / "x.tlog")
    w.write(2.0, b"ab")
    w.write(1.0, b"c")
    w.close()
    w.write(3.0, b"d")                          # after close: ignored, no error
    raw = (tmp_path / "x.tlog").read_bytes()
    t0, = struct.unpack(">Q", raw[:8])
    t1, = struct.unpack(">Q", raw[10:18])
    assert raw[8:10] == b"ab" and raw[18:] == b"c" and t1 == t0 == tlog_usec(2.0)
    assert w.frames == 2


def test_bridge_logs_both_directions_in_the_run_folder(tmp_path):
    out = tmp_path / "run"                      # not there yet: the bridge starts first
    b = MavlinkBridge(urls=[])
    b.start(make_run(out_dir=out), PilotQueue())
    g = Gcs()
    try:
        for k in range(40):                     # 2 s at 20 Hz
            t = k / 20
            if k == 10:
                b.feed_datagram(g.pack(M.MAVLink_heartbeat_message(
                    M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)))
                b.feed_datagram(g.pack(M.MAVLink_mission_request_list_message(2, 1, 0)))
            b.on_tick(make_snapshot(t))
    finally:
        b.close({})
    assert b.tlog_path == out / TLOG_NAME
    msgs = read_tlog(out / TLOG_NAME)
    hb = {m.get_srcSystem() for _, m in msgs if m.get_type() == "HEARTBEAT"}
    assert hb == {1, 2, 3, 255}
    ts = [t - TLOG_EPOCH_S for t, _ in msgs]
    assert ts == sorted(ts) and ts[0] == 0.0 and abs(ts[-1] - 1.9) < 1e-6   # ATTITUDE at 10 Hz
    # the ground station's request at the tick it was taken up, then the vehicle's answer
    (req,) = [(t, m) for t, m in msgs if m.get_type() == "MISSION_REQUEST_LIST"]
    (cnt,) = [(t, m) for t, m in msgs if m.get_type() == "MISSION_COUNT"]
    assert req[0] == cnt[0] and abs(req[0] - TLOG_EPOCH_S - 0.5) < 1e-6
    assert req[1].get_srcSystem() == 255
    assert cnt[1].get_srcSystem() == 2
    sent = b.stats["tx"]
    assert len(msgs) == sent + 2


def test_no_log_without_a_run_folder_or_when_off(tmp_path):
    b = MavlinkBridge(urls=[])
    b.start(make_run(), PilotQueue())
    b.close({})
    assert b.tlog_path is None
    b = MavlinkBridge(urls=[], tlog=False)
    b.start(make_run(out_dir=tmp_path), PilotQueue())
    b.on_tick(make_snapshot(0.0))
    b.close({})
    assert b.tlog_path is None and not (tmp_path / TLOG_NAME).exists()
