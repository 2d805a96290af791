"""The scripted and advice-following pilots, and the pilot-command records used by replay."""

from __future__ import annotations

import json
import math

import pytest
from runner_helpers import make_suggestion

from cosim.pilot import (
    AdviceFollowingPilot,
    GreedyPilot,
    ManualHeadingSpeed,
    ManualVelocity,
    PilotQueue,
    Release,
    ScriptedPilot,
    SelectLeader,
    TakeManual,
    command_from_dict,
    command_to_dict,
)
from cosim.sinks.tables import read_pilot_commands


def _sug(t, leader, best, now):
    return make_suggestion(t, leader, False, best, 0.0 if now else 3.0, now, {}, {})


def test_scripted_pilot_releases_commands_on_the_tick_they_are_due():
    q = PilotQueue()
    dt = 1.0 / 120.0
    tick = 361
    sp = ScriptedPilot([(tick * dt, SelectLeader(2)), (tick * dt, TakeManual()),
                        (5.0, Release())])
    assert sp.poll((tick - 1) * dt, q) == 0 and q.drain() == []
    assert sp.poll(tick / 120.0, q) == 2       # the same instant computed differently
    assert q.drain() == [SelectLeader(2), TakeManual()]
    assert sp.pending == 1
    assert sp.poll(100.0, q) == 1 and q.drain() == [Release()] and sp.pending == 0


def test_scripted_pilot_rejects_bad_timelines():
    with pytest.raises(ValueError, match="non-decreasing"):
        ScriptedPilot([(2.0, Release()), (1.0, Release())])
    with pytest.raises(ValueError, match=">= 0"):
        ScriptedPilot([(-1.0, Release())])
    with pytest.raises(ValueError, match="not a pilot command"):
        ScriptedPilot([(1.0, "release")])


def test_advice_pilot_acts_after_its_delay_once():
    q = PilotQueue()
    p = AdviceFollowingPilot(2.0)
    p.observe(10.0, _sug(10.0, 1, 3, False), leader=1, pilot_flown=False)
    assert p.poll(20.0, q, 1, False) == 0          # "switch in 3 s" is not "switch now"
    p.observe(11.0, _sug(11.0, 1, 3, True), leader=1, pilot_flown=False)
    p.observe(11.5, _sug(11.5, 1, 2, True), leader=1, pilot_flown=False)   # already decided
    assert p.poll(12.9, q, 1, False) == 0
    assert p.poll(13.0, q, 1, False) == 1
    assert q.drain() == [SelectLeader(3, source="advice")]
    assert p.poll(20.0, q, 1, False) == 0


def test_advice_pilot_ignores_stale_and_busy_moments():
    q = PilotQueue()
    p = AdviceFollowingPilot(0.0)
    p.observe(1.0, _sug(1.0, 2, 3, True), leader=1, pilot_flown=False)   # stale: leader 2
    p.observe(1.0, _sug(1.0, 1, 3, True), leader=1, pilot_flown=True)    # flying by hand
    assert p.poll(5.0, q, 1, False) == 0
    p.observe(6.0, _sug(6.0, 1, 3, True), leader=1, pilot_flown=False)
    assert p.poll(6.0, q, 2, False) == 0      # the leader changed meanwhile: drop it
    assert q.drain() == []
    with pytest.raises(ValueError, match="reaction_delay_s"):
        AdviceFollowingPilot(-1.0)


def test_advice_pilot_lets_a_leader_dwell():
    q = PilotQueue()
    p = AdviceFollowingPilot(1.0, dwell_s=30.0)
    p.observe(10.0, _sug(10.0, 1, 3, True), leader=1, pilot_flown=False)   # 1 led since 0 s
    assert p.poll(11.0, q, 1, False) == 0 and q.drain() == []
    p.observe(31.0, _sug(31.0, 1, 3, True), leader=1, pilot_flown=False)
    assert p.poll(32.0, q, 1, False) == 1 and q.drain() == [SelectLeader(3, source="advice")]
    p.poll(32.05, q, 3, False)                                   # 3 leads from 32.05 s
    p.observe(50.0, _sug(50.0, 3, 2, True), leader=3, pilot_flown=False)
    assert p.poll(51.0, q, 3, False) == 0
    p.observe(62.1, _sug(62.1, 3, 2, True), leader=3, pilot_flown=False)
    assert p.poll(63.1, q, 3, False) == 1 and q.drain() == [SelectLeader(2, source="advice")]
    with pytest.raises(ValueError, match="dwell_s"):
        AdviceFollowingPilot(1.0, dwell_s=-1.0)


def test_greedy_pilot_designates_the_vehicle_nearest_the_path_point():
    q = PilotQueue()
    pos = [[0.0, 0.0], [50.0, 0.0], [-50.0, 0.0]]
    p = GreedyPilot(2.0, 20.0, lambda: pos, lambda t: (100.0, 0.0))
    p.observe(1.0, _sug(1.0, 1, 3, True), leader=1, pilot_flown=False)    # advice: no matter
    assert p.poll(10.0, q, 1, False) == 0                  # 1 has led only 10 of 20 s
    assert p.poll(20.0, q, 1, False) == 0                  # decided: 2 is nearest
    assert p.poll(22.0, q, 1, False) == 1 and q.drain() == [SelectLeader(2, source="greedy")]
    assert p.poll(22.05, q, 2, False) == 0                 # 2 nearest and leading: nothing
    pos[2] = [120.0, 0.0]
    assert p.poll(30.0, q, 2, False) == 0                  # 2 led only since 22.05 s
    assert p.poll(42.05, q, 2, True) == 0                  # flown by hand: the pilot is busy
    assert p.poll(43.0, q, 2, False) == 0 and p.poll(45.0, q, 2, False) == 1
    assert q.drain() == [SelectLeader(3, source="greedy")]


@pytest.mark.parametrize("cmd", [SelectLeader(3, source="mavlink"), TakeManual(), Release(),
                                 ManualVelocity(-3.5, 12.25), ManualHeadingSpeed(math.pi, 21.0)])
def test_command_records_round_trip_through_json(cmd):
    rec = json.loads(json.dumps(command_to_dict(cmd)))
    assert command_from_dict(rec) == cmd


def test_bad_command_records_are_named(tmp_path):
    with pytest.raises(ValueError, match="unknown pilot command 'Loop'"):
        command_from_dict({"command": "Loop"})
    with pytest.raises(ValueError, match="SelectLeader"):
        command_from_dict({"command": "SelectLeader", "vehicel": 2})
    f = tmp_path / "pilot_commands.jsonl"
    f.write_text('{"t": 1.0, "tick": 120, "command": "Release", "source": "script"}\n'
                 '{"t": 2.0, "command": "Nope"}\n')
    with pytest.raises(ValueError, match=r"pilot_commands.jsonl:2"):
        read_pilot_commands(tmp_path)
    for bad, why in (('[1, 2]', "expected a JSON object"),
                     ('{"t": NaN, "command": "Release"}', "finite time"),
                     ('{"t": 1.0, "command": "SelectLeader", "vehicle": "two"}',
                      "vehicle = 'two' is not an integer"),
                     ('{"t": 1.0, "command": "ManualVelocity", "east_mps": Infinity, '
                      '"north_mps": 0}', "east_mps = inf is not a finite number")):
        f.write_text(bad + "\n")
        with pytest.raises(ValueError, match=r"pilot_commands.jsonl:1: .*" + why):
            read_pilot_commands(tmp_path)
    f.write_text('{"t": 1.0, "tick": 120, "command": "Release", "source": "script"}\n')
    assert read_pilot_commands(tmp_path) == [(1.0, Release())]
