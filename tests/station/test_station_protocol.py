"""The station's messages without sockets or a browser: decode, frames, the CLI's flag."""

from __future__ import annotations

import json
import math

import pytest

from cosim.cli import _station_address_attached, main
from cosim.pilot import ManualVelocity, Release, SelectLeader, TakeManual
from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, Snapshot, VehicleSample
from cosim.station.protocol import (
    DEFAULT_HOST,
    MAX_MESSAGE_CHARS,
    PageView,
    advice_record,
    decode,
    frame_message,
    parse_address,
)


def view(**kw) -> PageView:
    base = dict(vehicle_ids=(1, 2, 3), leader=1, pilot_flown=False, authorized=True,
                holds_control=False, other_holds=False, speed_max_mps=25.0)
    return PageView(**{**base, **kw})


def msg(**kw) -> str:
    return json.dumps(kw)


@pytest.mark.parametrize("text, want", [
    ("8750", (DEFAULT_HOST, 8750)), ("0", (DEFAULT_HOST, 0)),
    ("0.0.0.0:9000", ("0.0.0.0", 9000)), ("[::1]:9000", ("::1", 9000)),
])
def test_parse_address(text, want):
    assert parse_address(text) == want


@pytest.mark.parametrize("text", ["", "survey", "host:", "host:70000", ":80", "1.2.3.4:-1"])
def test_parse_address_refuses(text):
    with pytest.raises(ValueError, match="--station"):
        parse_address(text)


@pytest.mark.parametrize("text", ["not json", "[1]", '{"type": 3}', None, b"{}",
                                  msg(type="select", vehicle="2"),
                                  msg(type="select", vehicle=True),
                                  msg(type="stick", x=2, y=0), msg(type="stick", x=0),
                                  '{"type": "stick", "x": NaN, "y": 0}',
                                  " " * (MAX_MESSAGE_CHARS + 1)])
def test_malformed_messages_are_dropped(text):
    d = decode(text, view(holds_control=True, pilot_flown=True))
    assert d.drop == "malformed" and not d.commands


def test_unknown_and_keepalive():
    assert decode(msg(type="launch"), view()).drop == "unknown"
    d = decode(msg(type="ping"), view(authorized=False))
    assert not d.commands and not d.error and not d.drop


@pytest.mark.parametrize("m", [msg(type="select", vehicle=2), msg(type="take"),
                               msg(type="release"), msg(type="stick", x=0, y=1)])
def test_without_the_token_nothing_is_commanded(m):
    d = decode(m, view(authorized=False, holds_control=True, pilot_flown=True))
    assert not d.commands and "no control token" in d.error


def test_select():
    d = decode(msg(type="select", vehicle=2), view())
    assert d.commands == (SelectLeader(2, source="station"),) and not d.release
    assert "no UAV 7" in decode(msg(type="select", vehicle=7), view()).error
    assert "leads already" in decode(msg(type="select", vehicle=1), view()).error
    assert "another page" in decode(msg(type="select", vehicle=2), view(other_holds=True)).error
    # the page that flies the leader may designate another, and so gives up control
    d = decode(msg(type="select", vehicle=1), view(holds_control=True, pilot_flown=True))
    assert d.commands == (SelectLeader(1, source="station"),) and d.release


def test_take_and_release():
    d = decode(msg(type="take"), view())
    assert d.commands == (TakeManual(source="station"),) and d.take
    d = decode(msg(type="take"), view(pilot_flown=True))   # flown by a script: taken over
    assert d.commands == () and d.take
    assert "another page" in decode(msg(type="take"), view(other_holds=True)).error
    assert "already" in decode(msg(type="take"), view(holds_control=True)).error
    d = decode(msg(type="release"), view(holds_control=True, pilot_flown=True))
    assert d.commands == (Release(source="station"),) and d.release
    assert "does not fly" in decode(msg(type="release"), view(other_holds=True)).error


def test_stick_is_the_papers_velocity():
    hold = view(holds_control=True, pilot_flown=True)
    (c,) = decode(msg(type="stick", x=0.5, y=0), hold).commands
    assert c == ManualVelocity(12.5, 0.0, source="station")
    (c,) = decode(msg(type="stick", x=1, y=1), hold).commands   # a corner: clipped to 25
    assert math.isclose(math.hypot(c.east_mps, c.north_mps), 25.0)
    assert math.isclose(c.east_mps, c.north_mps)
    assert "take manual control" in decode(msg(type="stick", x=0, y=0), view()).error


def test_frame_and_advice():
    v = VehicleSample(1, ROLE_LEADER, 1.234, 5.678, 100, 0, 0, 0, 1, 2, 0, 0, 0, 1.5, 22, 22,
                      math.nan, math.nan, math.nan)
    w = v._replace(id=2, role=ROLE_FOLLOWER)
    snap = Snapshot(3.0, (v, w), 1, False, math.nan, 10.0, 0.0)

    class Sug:
        leader, best, switch_in, switch_now, merits = 1, 2, 1.234, False, {1: 0.0, 2: 9.87,
                                                                           5: 1.0}

    a = advice_record(2.9, Sug(), (1, 2))
    assert a == {"t": 2.9, "leader": 1, "best": 2, "switch_in": 1.23, "switch_now": False,
                 "merits": {"1": 0.0, "2": 9.9}}
    f = frame_message(snap, a, None, -0.3)
    json.dumps(f, allow_nan=False)      # the page's JSON has no NaN
    assert f["v"] == [[1, 1.23, 5.68, 1.5, 1], [2, 1.23, 5.68, 1.5, 0]]
    assert f["cost"] is None and f["behind"] == 0.0 and f["advice"] is a


def test_cli_default_port_is_the_stations():
    from cosim.cli import STATION_PORT
    from cosim.station import DEFAULT_PORT

    assert STATION_PORT == DEFAULT_PORT


def test_cli_keeps_the_scenario_after_a_bare_station():
    assert _station_address_attached(["run", "--station", "survey"]) == [
        "run", "--station=8750", "survey"]
    assert _station_address_attached(["run", "--station", "0.0.0.0:9000"]) == [
        "run", "--station", "0.0.0.0:9000"]


@pytest.mark.parametrize("argv, why", [
    (["run", "survey", "--station"], "--station needs --realtime"),
    (["run", "survey", "--realtime", "--station", "host:99999"], "expected [HOST:]PORT"),
])
def test_cli_refuses(argv, why, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-rrd"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0], err
