"""The runner's TelemetryLog: what the run's tables read instead of a Snapshot per tick.

A log row must hold the tick's Snapshot, the same numbers bit for bit, whatever the truth
(JSBSim aircraft: one compiled append; planar: from the Snapshot), the rate and the ending.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.runner import build
from cosim.scenario import load_scenario
from cosim.sinks import SAMPLE_FIELDS, Sink, Snapshot, TelemetryLog, VehicleSample


class _Snapshots(Sink):
    """Takes a Snapshot at every tick."""

    def __init__(self, rate_hz):
        self.rate_hz = rate_hz
        self.snaps = []

    def on_tick(self, snap):
        self.snaps.append(snap)


class _Log(Sink):
    """Reads the log; fails the test if it is handed a Snapshot."""

    telemetry_log = True

    def __init__(self, rate_hz):
        self.rate_hz = rate_hz
        self.log = None

    def on_log(self, log):
        self.log = log

    def on_tick(self, snap):
        raise AssertionError("a telemetry_log sink got a Snapshot")


def _same(a, b) -> bool:
    """Equal field by field, NaN equal to NaN (the planar truth's setpoints)."""
    if type(a) is not type(b) or len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if isinstance(x, tuple):
            if not _same(x, y):
                return False
        elif not (x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))):
            return False
        elif type(x) is not type(y):
            return False
    return True


@pytest.mark.parametrize("fdm", ["jsbsim", "planar"])
def test_every_log_row_is_the_ticks_snapshot(fdm):
    # fig5: the pilot flies the leader for a while (the pilot role), a leader change
    sc = load_scenario("fig5-manual-explore", ["duration=60", f"fdm={fdm}",
                                               "advisor.enabled=false"])
    snaps, fast, slow = _Snapshots(10.0), _Log(10.0), _Log(5.0)
    twin = _Log(10.0)
    res = build(sc, sinks=[snaps, fast, slow, twin]).run()
    assert res.success, res.message
    assert fast.log is twin.log   # one log per rate
    assert len(fast.log) == len(snaps.snaps) == 601 and len(slow.log) == 301
    for i, snap in enumerate(snaps.snaps):
        assert _same(fast.log.snapshot(i), snap), (i, fast.log.snapshot(i), snap)
    for i in range(len(slow.log)):
        assert _same(slow.log.snapshot(i), snaps.snaps[2 * i])
    roles = {v.role for s in snaps.snaps for v in s.vehicles}
    assert roles == {"leader", "pilot", "follower"}
    np.testing.assert_array_equal(
        fast.log.roles(), [[v.role for v in s.vehicles] for s in snaps.snaps])
    np.testing.assert_array_equal(fast.log.vehicles("east_m"),
                                  [[v.east_m for v in s.vehicles] for s in snaps.snaps])
    np.testing.assert_array_equal(fast.log.ticks("t"), [s.t for s in snaps.snaps])


def test_the_log_grows_and_refuses_other_vehicles():
    log = TelemetryLog(10.0, (1, 2), capacity=1)

    def snap(t):
        vs = tuple(VehicleSample(i, "follower", *(t + i + j for j in range(len(SAMPLE_FIELDS))))
                   for i in (1, 2))
        return Snapshot(t, vs, 2, False, 0.5 * t, 1.0, 2.0)

    for k in range(5):
        log.append(snap(float(k)))
    assert len(log) == 5 and log._ticks.shape[0] >= 5
    got = log.snapshot(3)
    want = snap(3.0)
    assert got == want._replace(vehicles=(want.vehicles[0],
                                          want.vehicles[1]._replace(role="leader")))
    assert log.snapshot(-1).t == 4.0
    with pytest.raises(IndexError, match="row 5 of 5"):
        log.snapshot(5)
    with pytest.raises(ValueError, match=r"vehicles \(1,\), expected \(1, 2\)"):
        log.append(Snapshot(0.0, snap(0.0).vehicles[:1], 1, False, 0.0, 0.0, 0.0))
    assert len(log) == 5


def test_an_interrupted_run_keeps_its_ticks_up_to_the_interruption(tmp_path):
    import pyarrow.parquet as pq

    class _Stop(Sink):
        rate_hz = 10.0

        def on_tick(self, snap):
            if snap.t >= 3.0:
                raise KeyboardInterrupt

    res = build(load_scenario("survey", ["duration=20", "advisor.enabled=false"]),
                out_dir=tmp_path, plot=False, sinks=[_Stop()]).run()
    assert res.status == "interrupted"
    tel = pq.read_table(tmp_path / "telemetry.parquet").to_pydict()
    assert tel["t_s"][-1] == 3.0 and len(tel["t_s"]) == 3 * 31
    assert tel["id"][:3] == [1, 2, 3] and tel["role"][:3] == ["leader", "follower", "follower"]


def test_a_run_without_a_guided_tick_logs_the_first_setpoints():
    # shorter than half a guidance period: the tick at 0 is the last, nothing is guided, and
    # the output then carries the scenario's setpoints (as its Snapshot does)
    snaps, log = _Snapshots(10.0), _Log(10.0)
    res = build(load_scenario("survey", ["duration=0.01", "advisor.enabled=false"]),
                sinks=[snaps, log]).run()
    assert res.success and len(log.log) == len(snaps.snaps) == 1
    assert _same(log.log.snapshot(0), snaps.snaps[0])
    assert log.log.vehicles("cmd_heading_rad").tolist() == [[math.pi / 2] * 3]   # east
    with pytest.raises(ValueError, match="read-only"):
        log.log.ticks("t")[0] = 1.0


def _sample(vid, x):
    return VehicleSample(vid, "follower", *([float(x)] * len(SAMPLE_FIELDS)))


def test_a_full_log_hands_its_rows_to_its_readers_and_forgets_them():
    log = TelemetryLog(10.0, (1, 2), capacity=3)
    taken = []
    log.on_full(lambda lg: taken.append(lg.ticks("t").tolist()))
    for k in range(8):
        log.append(Snapshot(k / 10, (_sample(1, k), _sample(2, -k)), 1, False, 0.0, 0.0, 0.0))
    assert taken == [[0.0, 0.1, 0.2], [0.3, 0.4, 0.5]]   # each row once, in order
    assert len(log) == 2 and log.ticks("t").tolist() == [0.6, 0.7]
    assert log.vehicles("east_m").tolist() == [[6.0, -6.0], [7.0, -7.0]]
    plain = TelemetryLog(10.0, (1,), capacity=2)   # without readers it grows
    for k in range(5):
        plain.append(Snapshot(k / 10, (_sample(1, k),), 1, False, 0.0, 0.0, 0.0))
    assert len(plain) == 5
