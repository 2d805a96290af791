"""End to end: the co-simulation with a pymavlink ground station as pilot, fast and realtime."""

from __future__ import annotations

import json
import threading
import time

import pyarrow.parquet as pq
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from cosim.runner import run
from cosim.scenario import load_scenario
from cosim.sinks.mavlink import MODE_AUTO, MODE_FBWA, MavlinkBridge


def test_fast_time_run_scripted_client(tmp_path):
    """Fast time: a scripted client designates UAV 2 on its first heartbeat."""
    sc = load_scenario("fig4-leader-switch", ["fdm=planar", "advisor.enabled=false",
                                              "pilot.actions=[]"])
    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255,
                                        source_component=190, dialect="ardupilotmega")
    bridge = MavlinkBridge([f"udpout:127.0.0.1:{client.port.getsockname()[1]}"])

    def pilot():
        while (m := client.recv_match(type="HEARTBEAT", blocking=True, timeout=20)) is not None:
            if m.get_srcSystem() == 2:
                client.mav.set_mode_send(2, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
                return

    th = threading.Thread(target=pilot, daemon=True)
    th.start()
    try:
        res = run(sc, out_dir=tmp_path, sinks=[bridge], plot=False)
    finally:
        th.join(timeout=5)
        client.close()
    assert res.success
    ev = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines() if x]
    changes = [e for e in ev if e["kind"] == "leader_change"]
    assert changes and changes[0]["vehicle"] == 2
    assert changes[0]["data"]["source"] == "mavlink:255"


class Pilot(threading.Thread):
    """Designate UAV 2, take it in FBWA, fly it north for a second, hand it back."""

    def __init__(self, client):
        super().__init__(daemon=True)
        self.c = client
        self.got: list = []
        self.steps: list[str] = []
        self.error: str | None = None

    def mode(self, sysid):
        hb = [m for m in self.got if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == sysid]
        return hb[-1].custom_mode if hb else None

    def wait(self, pred, what, timeout=6.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is not None:
                self.got.append(m)
            if pred():
                return True
        self.error = f"timed out waiting for {what}"
        return False

    def run(self):
        c = self.c
        if not self.wait(lambda: all(self.mode(i) is not None for i in (1, 2, 3)), "heartbeats"):
            return
        c.mav.set_mode_send(2, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
        if not self.wait(lambda: self.mode(2) == MODE_AUTO, "UAV 2 in AUTO"):
            return
        self.steps.append("designated")
        c.mav.set_mode_send(2, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_FBWA)
        if not self.wait(lambda: self.mode(2) == MODE_FBWA, "UAV 2 in FBWA"):
            return
        self.steps.append("manual")
        for _ in range(20):
            c.mav.manual_control_send(2, 1000, 0, 500, 0, 0)
            self.wait(lambda: False, "", timeout=0.05)
        self.error = None
        c.mav.set_mode_send(2, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_AUTO)
        if not self.wait(lambda: self.mode(2) == MODE_AUTO, "UAV 2 back in AUTO"):
            return
        self.steps.append("released")
        self.wait(lambda: False, "", timeout=0.5)
        self.error = None


@pytest.mark.slow
def test_realtime_run_flown_from_a_ground_station(tmp_path):
    sc = load_scenario("fig4-leader-switch", ["fdm=planar", "duration=9", "advisor.enabled=false",
                                              "pilot.actions=[]"])
    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255,
                                        source_component=190, dialect="ardupilotmega")
    port = client.port.getsockname()[1]
    bridge = MavlinkBridge([f"udpout:127.0.0.1:{port}"])
    pilot = Pilot(client)
    pilot.start()
    try:
        res = run(sc, out_dir=tmp_path, sinks=[bridge], realtime=True, plot=False)
    finally:
        pilot.join(timeout=10)
        client.close()
    assert pilot.error is None, pilot.error
    assert pilot.steps == ["designated", "manual", "released"]
    assert res.success
    ev = [json.loads(x) for x in (tmp_path / "events.jsonl").read_text().splitlines() if x]
    pilot_ev = [e for e in ev if e["kind"] == "pilot" and "mavlink:255" in e["message"]]
    kinds = [e["message"].split(" ")[0] for e in pilot_ev if e["data"].get("applied")]
    assert kinds[0] == "SelectLeader" and kinds[1] == "TakeManual" and kinds[-1] == "Release"
    # stick input is a span: the first sample's event, then one for the span
    assert kinds.count("ManualVelocity") == 1
    spans = [e["data"]["stick_span"] for e in pilot_ev if "stick_span" in e["data"]]
    assert len(spans) == 1 and 10 <= spans[0]["n"] <= 20
    cmds = [json.loads(x) for x in (tmp_path / "pilot_commands.jsonl").read_text().splitlines()]
    assert sum(c["command"] == "ManualVelocity" for c in cmds) == spans[0]["n"]
    # positions the ground station saw are the run's telemetry
    tel = pq.read_table(tmp_path / "telemetry.parquet").to_pydict()
    rows = {(round(t * 1000), i): (la, lo) for t, i, la, lo in
            zip(tel["t_s"], tel["id"], tel["lat_deg"], tel["lon_deg"])}
    checked = 0
    for m in pilot.got:
        if m.get_type() == "GLOBAL_POSITION_INT" and (m.time_boot_ms, m.get_srcSystem()) in rows:
            la, lo = rows[(m.time_boot_ms, m.get_srcSystem())]
            assert abs(m.lat * 1e-7 - la) <= 1e-7 and abs(m.lon * 1e-7 - lo) <= 1e-7
            checked += 1
    assert checked >= 3 * 10
