"""Signing, the ground-station allow-list, and floods (issue 7, robustness and security)."""

from __future__ import annotations

import hashlib
import socket
import subprocess
import sys
import time
import tracemalloc

import pytest
from mavlink_testkit import Gcs, make_snapshot
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.pilot import SelectLeader
from cosim.sinks.mavlink import MODE_AUTO
from cosim.sinks.mavlink_frames import SIGNING_UNITS_PER_S, unix_to_signing_timestamp

KEY = hashlib.sha256(b"correct horse battery staple").digest()
WRONG = hashlib.sha256(b"guess").digest()


FLOOD = """
import socket, sys
port, data = int(sys.argv[1]), bytes.fromhex(sys.argv[2])
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for _ in range(50_000):
    try:
        s.sendto(data, ("127.0.0.1", port))
    except OSError:
        pass
"""


def tick(bridge, t=1.0, leader=1):
    bridge.on_tick(make_snapshot(t, leader=leader))


def acks(sent):
    return [m for _, m in sent if m.get_type() == "COMMAND_ACK"]


def test_forged_future_timestamp_does_not_lock_out_the_pilot(bridge_factory, pilot_queue):
    """pymavlink 2.4.50 records a stream's timestamp before checking the signature; one forged
    frame dated ten years ahead would make every genuine frame of that stream "old"."""
    b = bridge_factory(signing_key=KEY)
    now = unix_to_signing_timestamp(time.time())
    forged = Gcs(key=WRONG, timestamp=now + 10 * 365 * 86400 * SIGNING_UNITS_PER_S)
    b.feed_datagram(forged.set_mode(3, MODE_AUTO))
    tick(b)
    assert pilot_queue.drain() == [] and b.stats["bad_signature"] == 1
    assert b._signing.stream_timestamp(0, 255, forged.mav.srcComponent) is None
    pilot = Gcs(key=KEY, timestamp=now)
    b.feed_datagram(pilot.set_mode(2, MODE_AUTO))
    tick(b, 1.05)
    assert pilot_queue.drain() == [SelectLeader(2, source="mavlink:255")]


def test_pymavlink_2_4_50_is_vulnerable_which_is_why_we_verify_first():
    """Documents the upstream bug the bridge guards against (skips once pymavlink fixes it)."""
    now = unix_to_signing_timestamp(time.time())
    rx = M.MAVLink(None)
    rx.signing.secret_key = KEY
    rx.signing.timestamp = now
    forged = Gcs(key=WRONG, timestamp=now + 10**12)
    with pytest.raises(M.MAVError):
        rx.decode(bytearray(forged.set_mode(3, MODE_AUTO)))
    try:
        rx.decode(bytearray(Gcs(key=KEY, timestamp=now).set_mode(2, MODE_AUTO)))
    except M.MAVError:
        return      # locked out: the upstream ordering bug is present
    pytest.skip("this pymavlink verifies before recording timestamps")


def test_replayed_frame_is_refused(bridge_factory, pilot_queue):
    b = bridge_factory(signing_key=KEY)
    frame = Gcs(key=KEY).set_mode(2, MODE_AUTO)
    b.feed_datagram(frame)
    b.feed_datagram(frame)
    tick(b)
    assert pilot_queue.drain() == [SelectLeader(2, source="mavlink:255")]
    assert b.stats["old_timestamp"] == 1


def test_stale_new_stream_is_refused(bridge_factory, pilot_queue):
    b = bridge_factory(signing_key=KEY)
    two_min_ago = unix_to_signing_timestamp(time.time() - 120)
    b.feed_datagram(Gcs(key=KEY, timestamp=two_min_ago).set_mode(2, MODE_AUTO))
    tick(b)
    assert pilot_queue.drain() == [] and b.stats["stale_stream"] == 1


def test_wrongly_signed_frame_does_not_pass_as_unsigned(bridge_factory, pilot_queue, sent):
    """Unsigned reads are allowed; a frame with a bad signature is dropped, not downgraded."""
    b = bridge_factory(signing_key=KEY)
    tick(b, 0.0)
    sent.clear()
    req = M.MAVLink_param_request_list_message(1, 1)
    b.feed_datagram(Gcs(sysid=255, key=WRONG).pack(req))
    tick(b, 0.05)
    assert [m for _, m in sent if m.get_type() == "PARAM_VALUE"] == []
    b.feed_datagram(Gcs(sysid=255).pack(req))                 # unsigned: telemetry stays open
    tick(b, 0.1)
    assert len([m for _, m in sent if m.get_type() == "PARAM_VALUE"]) == 8
    # control: unsigned is refused with DENIED, wrongly signed is dropped without an answer
    sent.clear()
    b.feed_datagram(Gcs(sysid=255, key=WRONG).set_mode(2, MODE_AUTO))
    tick(b, 0.15)
    assert acks(sent) == []
    b.feed_datagram(Gcs(sysid=255).set_mode(2, MODE_AUTO))
    tick(b, 0.2)
    assert [a.result for a in acks(sent)] == [M.MAV_RESULT_DENIED]
    # a correctly signed frame from another system id is not the pilot either
    b.feed_datagram(Gcs(sysid=200, key=KEY).set_mode(2, MODE_AUTO))
    tick(b, 0.25)
    assert pilot_queue.drain() == []
    b.feed_datagram(Gcs(sysid=255, key=KEY).set_mode(2, MODE_AUTO))
    tick(b, 0.3)
    assert pilot_queue.drain() == [SelectLeader(2, source="mavlink:255")]


def test_outgoing_frames_are_signed_and_readable_without_key(bridge_factory):
    b = bridge_factory(signing_key=KEY)
    frames = []
    b.add_listener(lambda vid, msg, data: frames.append(data))
    tick(b, 0.0)
    assert frames and all(f[2] & 0x01 for f in frames)          # IFLAG_SIGNED
    plain = M.MAVLink(None)                                      # a client without the key
    assert plain.decode(bytearray(frames[0])).get_type() == "HEARTBEAT"
    keyed = M.MAVLink(None)
    keyed.signing.secret_key = KEY
    assert keyed.decode(bytearray(frames[0]))._signed


def test_setup_signing_is_refused(bridge_factory, pilot_queue):
    b = bridge_factory(signing_key=KEY)
    b.feed_datagram(Gcs(key=KEY).pack(M.MAVLink_setup_signing_message(1, 1, list(WRONG), 1)))
    tick(b)
    assert b.stats["setup_signing_refused"] == 1
    assert b._signing.key == KEY


def test_flood_neither_stalls_nor_grows(run_info, pilot_queue):
    """50,000 datagrams from one sender over real UDP while the simulation ticks; the pilot's
    ground station (another sender) still gets a designation through."""
    from cosim.sinks.mavlink import MavlinkBridge
    b = MavlinkBridge(urls=["udpin:127.0.0.1:0"], rx_queue_size=256, max_per_tick=64,
                      sender_rate_hz=100.0, sender_burst=100.0)
    b.start(run_info, pilot_queue)
    try:
        port = b.endpoints[0].local_address[1]
        junk = Gcs(sysid=255).pack(M.MAVLink_param_request_list_message(1, 1))
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        # The attacker is another process, as it would be: no shared interpreter lock.
        def start_flood():
            return subprocess.Popen([sys.executable, "-c", FLOOD, str(port), junk.hex()])

        flood, floods = start_flood(), 1
        pilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t, got, ticks, qmax = 0.0, [], 0, 0
        while True:
            if flood.poll() is not None:
                # on a loaded machine the kernel drops most of a flood before the bridge's
                # thread reads it: flood again (up to 5 times) until a flood's worth arrived
                if b.stats["rx_datagrams"] <= 300 and floods < 5:
                    flood, floods = start_flood(), floods + 1
                elif got:
                    break
            qmax = max(qmax, b._rx.qsize())
            if ticks % 20 == 0 and not got:
                pilot.sendto(Gcs().set_mode(2, MODE_AUTO), ("127.0.0.1", port))
            b.on_tick(make_snapshot(t))
            got += [c for c in pilot_queue.drain() if isinstance(c, SelectLeader)]
            t += 0.05
            ticks += 1
            if ticks > 200_000:
                break
            time.sleep(0.0005)
        flood.wait(timeout=30)
        peak = tracemalloc.get_traced_memory()[1] - base
        tracemalloc.stop()
        pilot.close()
        assert got and got[0] == SelectLeader(2, source="mavlink:255")
        assert qmax <= 256
        assert b.stats["rx_datagrams"] > 300         # the flood did arrive (the kernel drops some)
        assert b.stats["rate_limited"] > 0
        assert len(b._limiter) <= b._limiter.max_senders
        assert peak < 16 * 2**20, f"memory grew by {peak / 2**20:.1f} MiB during the flood"
    finally:
        b.close({})


@pytest.mark.parametrize("key", ["", "   "])
def test_an_empty_signing_key_is_refused_not_taken_as_no_signing(tmp_path, capsys, key):
    # `--mavlink-key "$MAVLINK_KEY"` with the variable unset must not open the link
    from cosim.cli import main

    out = tmp_path / "r"
    code = main(["run", "fig4-leader-switch", "--fdm", "planar", "--mavlink",
                 "udpout:127.0.0.1:14559", "--mavlink-key", key, "--out", str(out),
                 "--no-rrd"])
    err = capsys.readouterr().err
    assert code == 2 and "--mavlink-key" in err and "empty" in err, err
    assert err.count("\n") == 1
    assert not out.exists()
    # and without --mavlink, an empty key is still an orphan flag, not ignored
    code = main(["run", "fig4-leader-switch", "--fdm", "planar", "--mavlink-key", "",
                 "--out", str(out), "--no-rrd"])
    assert code == 2 and "need --mavlink" in capsys.readouterr().err


def test_the_datagrams_parsed_between_two_ticks_are_capped(bridge_factory, pilot_queue,
                                                           caplog):
    # A flood from many senders (each within its token bucket) is parsed only up to the
    # tick's budget; the rest is dropped and counted, with one warning for the whole run.
    # rate_hz: a datagram over the budget waits for the next tick, at most one tick period
    b = bridge_factory(max_datagrams_per_tick=10, max_per_tick=1000, rx_queue_size=1000,
                       rate_hz=1000.0)
    hb = Gcs(sysid=255).pack(M.MAVLink_heartbeat_message(
        M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    with caplog.at_level("WARNING", logger="cosim.sinks.mavlink"):
        for k in range(1, 4):
            for s in range(50):
                b.feed_datagram(hb, sender=(f"10.0.0.{s}", 14550))
            assert b.stats["rx_frames"] == 10 * k           # parsed: the budget, no more
            assert b.stats["rx_over_budget"] == 40 * k
            assert b.stats["rate_limited"] == 0
            tick(b, 0.05 * k)                               # a tick renews the budget
    assert len([r for r in caplog.records if "rx_over_budget" in r.getMessage()]) == 1
    # under the budget nothing is dropped: the pilot's command is parsed and applied
    b.feed_datagram(Gcs().set_mode(2, MODE_AUTO), sender=("127.0.0.1", 14550))
    assert b.stats["rx_over_budget"] == 120
    tick(b, 0.2)
    assert b.stats["rx_frames"] == 31
    assert SelectLeader(2, source="mavlink:255") in pilot_queue.drain()


def test_a_bad_datagram_budget_is_refused():
    from cosim.sinks.mavlink import MavlinkBridge

    with pytest.raises(ValueError, match="max_datagrams_per_tick"):
        MavlinkBridge(urls=[], max_datagrams_per_tick=0)


def test_replies_to_many_peers_count_as_datagrams(run_info, pilot_queue):
    # An udpin port sends to every sender heard from: 8 senders make 8 peers, and each reply
    # is 8 datagrams. The tick's reply budget counts those, not the messages.
    from cosim.sinks.mavlink import MavlinkBridge

    b = MavlinkBridge(urls=["udpin:127.0.0.1:0"], max_replies_per_tick=128, tlog=False,
                      max_per_tick=1000, rx_queue_size=1000, max_datagrams_per_tick=1000)
    b.start(run_info, pilot_queue)
    clients = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(8)]
    try:
        ep = b.endpoints[0]
        port = ep.local_address[1]
        hb = Gcs(sysid=200).pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
        deadline = time.monotonic() + 60.0      # a safety net: the peers arrive at once
        while len(ep.peers()) < 8 and time.monotonic() < deadline:
            for c in clients:
                c.sendto(hb, ("127.0.0.1", port))
            time.sleep(0.01)
        assert len(ep.peers()) == 8
        req = Gcs(sysid=17).pack(M.MAVLink_param_request_list_message(1, 1))
        tick(b, 0.0)                            # the heartbeats handled
        for _ in range(50):
            b.feed_datagram(req, ("local", 1))
        values = []
        b.add_listener(lambda vid, msg, data: values.append(msg.get_type() == "PARAM_VALUE"))
        d0 = b.stats["tx_datagrams"]
        tick(b, 0.05)
        # two requests of 8 replies to 8 peers (128 datagrams) fill the budget: 16 replies
        assert sum(values) == 16
        assert b.stats["tx_datagrams"] - d0 <= 128 + 8 * 8 + 8 * 8   # + one tick's telemetry
    finally:
        for c in clients:
            c.close()
        b.close({})
