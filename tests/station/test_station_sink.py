"""The station's sink and server without a browser or a simulation: websocket clients in this
process, snapshots made up, the pilot queue read directly."""

from __future__ import annotations

import asyncio
import json
import math

import numpy as np
import pytest

from cosim.pilot import PilotQueue, Release, SelectLeader, TakeManual
from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, ROLE_PILOT, RunInfo, Snapshot, VehicleSample

pytest.importorskip("aiohttp")


class Line:
    """A straight mission path east at 20 m/s."""

    def position(self, t):
        t = np.asarray(t, dtype=float)
        return np.stack([20.0 * t, 0.0 * t], axis=-1)


def run_info() -> RunInfo:
    return RunInfo(name="test", out_dir=None, vehicle_ids=(1, 2, 3), origin_lat_deg=0.0,
                   origin_lon_deg=0.0, origin_alt_m=0.0, path=Line(), spacing_m=60.0,
                   duration_s=30.0, fdm="planar", realtime=True,
                   areas_of_interest=(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)),))


def snap(t: float, leader: int = 1, pf: bool = False) -> Snapshot:
    lead = ROLE_PILOT if pf else ROLE_LEADER
    vs = tuple(VehicleSample(i, lead if i == leader else ROLE_FOLLOWER, 10.0 * i, 0.0, 100.0,
                             0, 0, 0, 20.0, 0, 0, 0, 0, math.pi / 2, 20, 20, math.nan,
                             math.nan, math.nan) for i in (1, 2, 3))
    return Snapshot(t, vs, leader, pf, 5.0, 20.0 * t, 0.0)


@pytest.fixture
def station():
    from cosim.station import StationSink

    q = PilotQueue()
    sink = StationSink("127.0.0.1", 0, manual_timeout_s=1.5, token="secret",
                       announce=lambda line: None)
    sink.start(run_info(), q)
    sink.on_tick(snap(0.0))
    yield sink, q
    sink.close({"status": "completed", "message": "done"})


async def _talk(port: int, token: str | None, steps):
    """Connect a page; ``steps`` is a list of (message to send or None, how many replies to
    collect); returns the non-frame replies."""
    import aiohttp

    url = f"ws://127.0.0.1:{port}/ws" + (f"?token={token}" if token is not None else "")
    got = []
    async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
        for out, n in steps:
            if out is not None:
                await ws.send_str(out if isinstance(out, str) else json.dumps(out))
            while n > 0:
                m = json.loads((await asyncio.wait_for(ws.receive(), 30)).data)
                if m["type"] != "frame":
                    got.append(m)
                    n -= 1
    return got


def talk(sink, token, steps):
    return asyncio.run(_talk(sink.port, token, steps))


def test_the_page_is_served(station):
    import urllib.request

    sink, _ = station
    with urllib.request.urlopen(f"http://127.0.0.1:{sink.port}/", timeout=30) as r:
        assert b"station.js" in r.read()
    with urllib.request.urlopen(f"http://127.0.0.1:{sink.port}/static/station.js",
                                timeout=30) as r:
        assert b"window.station" in r.read()
    assert sink.url == f"http://127.0.0.1:{sink.port}/?token=secret"


def test_commands_reach_the_pilot_queue_with_the_token_only(station):
    sink, q = station
    got = talk(sink, "wrong", [(None, 1), ({"type": "select", "vehicle": 2}, 1)])
    assert got[0]["type"] == "init" and got[0]["control"] is False
    assert "no control token" in got[1]["message"] and q.drain() == []
    got = talk(sink, None, [(None, 1), ({"type": "take"}, 1)])
    assert "no control token" in got[1]["message"] and q.drain() == []
    got = talk(sink, "secret", [(None, 1), ({"type": "select", "vehicle": 9}, 1),
                                ("{bad", 1)])
    assert got[0]["control"] is True and got[0]["ids"] == [1, 2, 3]
    assert "no UAV 9" in got[1]["message"] and "malformed" in got[2]["message"]
    assert q.drain() == []
    # a command without a reply: the next (refused) one shows the first was handled
    talk(sink, "secret", [(None, 1), ({"type": "select", "vehicle": 2}, 0),
                          ({"type": "release"}, 1)])
    assert q.drain() == [SelectLeader(2, source="station")]


def test_control_times_out_when_the_stick_goes_silent(station):
    sink, q = station
    talk(sink, "secret", [(None, 1), ({"type": "take"}, 0), ({"type": "ping"}, 0),
                          ({"type": "release"}, 0), ({"type": "select", "vehicle": 9}, 1)])
    assert q.drain() == [TakeManual(source="station"), Release(source="station")]
    # hold control from a page that then goes away: 1.5 s later, released
    got = talk(sink, "secret", [(None, 1), ({"type": "take"}, 0), ({"type": "take"}, 1)])
    assert "already" in got[1]["message"]
    assert q.drain() == [TakeManual(source="station")]
    for k in range(1, 40):      # 0.05 .. 1.95 s; the runner shows the leader pilot-flown
        t = 0.05 * k
        if k == 10:   # a stick sample applied at 0.5 s keeps control until 2.0 s
            sink.on_command(t, 0, {"command": "ManualVelocity", "source": "station"})
        sink.on_tick(snap(t, pf=True))
    assert q.drain() == []
    sink.on_tick(snap(2.05, pf=True))
    assert q.drain() == [Release(source="station-timeout")]


def test_one_page_holds_control(station):
    sink, q = station

    async def two_pages():
        import aiohttp

        url = f"ws://127.0.0.1:{sink.port}/ws?token=secret"
        async def error(ws):
            while True:
                m = json.loads((await asyncio.wait_for(ws.receive(), 30)).data)
                if m["type"] == "error":
                    return m["message"]

        async with aiohttp.ClientSession() as s, s.ws_connect(url) as a, \
                s.ws_connect(url) as b:
            # page a takes control and moves the stick; a refusal after each says it is done
            for msg in ({"type": "take"}, {"type": "stick", "x": 1, "y": 0}):
                await a.send_str(json.dumps(msg))
                await a.send_str(json.dumps({"type": "select", "vehicle": 9}))
                assert "no UAV 9" in await error(a)
            for msg in ({"type": "take"}, {"type": "stick", "x": 0, "y": 1},
                        {"type": "select", "vehicle": 3}):
                await b.send_str(json.dumps(msg))
            return [await error(b) for _ in range(3)]

    replies = asyncio.run(two_pages())
    assert "another page" in replies[0] and "take manual control" in replies[1]
    assert "another page" in replies[2]
    cmds = q.drain()
    assert cmds[0] == TakeManual(source="station")
    assert [type(c).__name__ for c in cmds[1:]] == ["ManualVelocity"]
    assert cmds[1].east_mps == 25.0


def test_frames_and_the_end_reach_the_pages(station):
    sink, _ = station

    class Sug:
        leader, best, switch_in, switch_now, merits = 1, 3, 2.0, False, {1: 0.0, 3: 7.0}

    async def page():
        import aiohttp

        url = f"ws://127.0.0.1:{sink.port}/ws"
        async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
            sink.on_advice(0.9, Sug())
            sink.on_tick(snap(1.0))
            while True:
                m = json.loads((await asyncio.wait_for(ws.receive(), 30)).data)
                if m["type"] == "frame" and m["t"] == 1.0:
                    return m

    f = asyncio.run(page())
    assert f["advice"]["best"] == 3 and f["leader"] == 1 and len(f["v"]) == 3
    assert f["v"][0][4] == 1 and f["v"][1][4] == 0
