"""A real pymavlink ground-station client over UDP on loopback, against the bridge."""

from __future__ import annotations

import time

import pytest
from mavlink_testkit import make_snapshot
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.pilot import ManualVelocity, Release, SelectLeader, TakeManual
from cosim.sinks.mavlink import MODE_AUTO, MODE_FBWA, MODE_GUIDED, MavlinkBridge


class Harness:
    """Bridge (udpout to the client) + a pymavlink client (udpin), stepped together."""

    def __init__(self, run_info, pilot_queue):
        self.client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255,
                                                 source_component=190, dialect="ardupilotmega")
        port = self.client.port.getsockname()[1]
        self.bridge = MavlinkBridge([f"udpout:127.0.0.1:{port}"])
        self.bridge.start(run_info, pilot_queue)
        self.queue = pilot_queue
        self.t = 0.0
        self.leader, self.pilot_flown = 1, False
        self.snapshots = {}
        self.received = []

    def step(self, n=1):
        for _ in range(n):
            snap = make_snapshot(self.t, leader=self.leader, pilot_flown=self.pilot_flown)
            self.snapshots[round(self.t * 1000)] = snap
            self.bridge.on_tick(snap)
            self.t += 1.0 / self.bridge.rate_hz
            self.pump()

    def pump(self):
        while True:
            m = self.client.recv_match(blocking=False)
            if m is None:
                return
            self.received.append(m)

    def until(self, pred, what, wall_s=5.0):
        """Step the simulation until ``pred()`` (the bridge's rx thread runs meanwhile)."""
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            self.step()
            r = pred()
            if r:
                return r
            time.sleep(0.002)
        pytest.fail(f"timed out waiting for {what}")

    def commands(self):
        out = self.queue.drain()
        for c in out:       # play the runner: apply leader and manual state
            if isinstance(c, SelectLeader):
                self.leader, self.pilot_flown = c.vehicle, False
            elif isinstance(c, TakeManual):
                self.pilot_flown = True
            elif isinstance(c, Release):
                self.pilot_flown = False
        return out

    def heartbeat_mode(self, sysid):
        hbs = [m for m in self.received
               if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid]
        return hbs[-1].custom_mode if hbs else None

    def close(self):
        self.bridge.close({})
        self.client.close()


@pytest.fixture
def harness(run_info, pilot_queue):
    h = Harness(run_info, pilot_queue)
    yield h
    h.close()


def test_client_sees_team_and_positions_match(harness):
    h = harness
    h.until(lambda: {m.get_srcSystem() for m in h.received if m.get_type() == "HEARTBEAT"}
            == {1, 2, 3}, "heartbeats of vehicles 1-3")
    h.step(20)
    pos = [m for m in h.received if m.get_type() == "GLOBAL_POSITION_INT"]
    assert {m.get_srcSystem() for m in pos} == {1, 2, 3}
    for m in pos:
        snap = h.snapshots[m.time_boot_ms]
        v = snap.vehicles[m.get_srcSystem() - 1]
        assert abs(m.lat * 1e-7 - v.lat_deg) <= 1e-7 and abs(m.lon * 1e-7 - v.lon_deg) <= 1e-7
        assert abs(m.alt * 1e-3 - v.alt_m) <= 1e-3
    assert h.heartbeat_mode(1) == MODE_AUTO and h.heartbeat_mode(2) == MODE_GUIDED


def test_client_designates_flies_and_releases(harness):
    h = harness
    c = h.client
    h.until(lambda: h.heartbeat_mode(2) is not None, "a heartbeat of vehicle 2")
    # designate: mode AUTO on vehicle 2 (what MAVProxy's "mode AUTO" sends)
    c.mav.set_mode_send(2, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
    got = h.until(h.commands, "SelectLeader")
    assert got == [SelectLeader(2, source="mavlink:255")]
    h.until(lambda: h.heartbeat_mode(2) == MODE_AUTO, "vehicle 2 reporting AUTO")
    # fly: FBWA by COMMAND_LONG, then the stick
    c.mav.command_long_send(2, 1, M.MAV_CMD_DO_SET_MODE, 0,
                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_FBWA, 0, 0, 0, 0, 0)
    assert h.until(h.commands, "TakeManual") == [TakeManual(source="mavlink:255")]
    h.until(lambda: h.heartbeat_mode(2) == MODE_FBWA, "vehicle 2 reporting FBWA")
    c.mav.manual_control_send(2, -1000, 0, 500, 0, 0)
    (v,) = h.until(h.commands, "ManualVelocity")
    assert isinstance(v, ManualVelocity) and v.north_mps == -25.0
    # release: AUTO on the pilot-flown leader
    c.mav.set_mode_send(2, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
    assert h.until(h.commands, "Release") == [Release(source="mavlink:255")]
    acks = [m for m in h.received if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks] == [M.MAV_RESULT_ACCEPTED] * 3


def test_client_reads_parameters_with_mavutil(harness):
    h = harness
    h.until(lambda: h.heartbeat_mode(3) is not None, "a heartbeat of vehicle 3")
    h.client.target_system, h.client.target_component = 3, 1
    h.client.param_fetch_all()
    h.until(lambda: len([m for m in h.received if m.get_type() == "PARAM_VALUE"
                         and m.get_srcSystem() == 3]) == 8, "8 parameters of vehicle 3")
    p = {m.param_id: m.param_value for m in h.received
         if m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 3}
    assert p["SYSID_THISMAV"] == 3 and p["FOLL_SYSID"] == 1 and p["COSIM_SPACING"] == 40.0


def test_server_mode_udpin(run_info, pilot_queue):
    """``udpin:`` for clients that connect to us: the bridge answers whoever sent to it."""
    bridge = MavlinkBridge(["udpin:127.0.0.1:0"])
    bridge.start(run_info, pilot_queue)
    port = bridge.endpoints[0].local_address[1]
    client = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                        dialect="ardupilotmega")
    try:
        t, seen = 0.0, set()
        deadline = time.monotonic() + 5.0
        while seen != {1, 2, 3} and time.monotonic() < deadline:
            client.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            bridge.on_tick(make_snapshot(t))
            t += 0.05
            time.sleep(0.01)
            while (m := client.recv_match(blocking=False)) is not None:
                if m.get_type() == "HEARTBEAT":
                    seen.add(m.get_srcSystem())
        assert seen == {1, 2, 3}
    finally:
        bridge.close({})
        client.close()


def _consecutive_udp_ports(n: int, step: int) -> list:
    """Bound sockets on base, base+step, ... (retrying bases): the clients' listening ports."""
    import random
    import socket
    rng = random.Random(7)
    for _ in range(50):
        base = rng.randrange(20000, 60000)
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i * step))
            return socks
        except OSError:
            for s in socks:
                s.close()
    pytest.skip("no free consecutive UDP ports")


def test_one_port_per_vehicle(run_info, pilot_queue):
    socks = _consecutive_udp_ports(3, 10)
    base = socks[0].getsockname()[1]
    for s in socks:
        s.settimeout(0.0)
    bridge = MavlinkBridge([f"udpout:127.0.0.1:{base}+10"])
    bridge.start(run_info, pilot_queue)
    try:
        assert len(bridge.endpoints) == 3
        seen = {i: set() for i in range(3)}
        parser = M.MAVLink(None)
        for k in range(25):
            bridge.on_tick(make_snapshot(k * 0.05))
            time.sleep(0.002)
            for i, s in enumerate(socks):
                while True:
                    try:
                        data = s.recv(4096)
                    except BlockingIOError:
                        break
                    seen[i].add(parser.decode(bytearray(data)).get_srcSystem())
        assert seen == {0: {1}, 1: {2}, 2: {3}}
    finally:
        bridge.close({})
        for s in socks:
            s.close()
