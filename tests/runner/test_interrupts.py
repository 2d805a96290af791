"""cosim.interrupts: the signals that end a run, held while the run's folder is finished."""

from __future__ import annotations

import os
import signal
import time

import pytest
from runner_helpers import events, summary, telemetry

from cosim.exitcodes import EXIT_HANGUP, EXIT_INTERRUPTED, EXIT_TERMINATED
from cosim.interrupts import Interrupted, ending_signals, exit_code_of, held, signal_name
from cosim.runner import build
from cosim.scenario import load_scenario
from cosim.sinks import Sink


def _arrive(signum):
    """Send ``signum`` to this process and give the interpreter time to run its handler."""
    os.kill(os.getpid(), signum)
    for _ in range(50):
        time.sleep(0.001)


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, EXIT_INTERRUPTED),
                                          (signal.SIGTERM, EXIT_TERMINATED),
                                          (signal.SIGHUP, EXIT_HANGUP)])
def test_ending_signals_raise_interrupted(signum, code):
    before = signal.getsignal(signum)
    with pytest.raises(Interrupted) as info, ending_signals():
        _arrive(signum)
    assert info.value.signum == signum and isinstance(info.value, KeyboardInterrupt)
    assert exit_code_of(info.value) == code
    assert signal_name(info.value) == signal.Signals(signum).name
    assert signal.getsignal(signum) == before          # restored


def test_a_plain_keyboard_interrupt_is_sigint():
    assert exit_code_of(KeyboardInterrupt()) == EXIT_INTERRUPTED
    assert signal_name(KeyboardInterrupt()) == "SIGINT"


def test_held_signals_are_delivered_once_the_block_is_over():
    done = []
    with pytest.raises(Interrupted) as info, ending_signals():
        with held() as caught:
            _arrive(signal.SIGTERM)
            _arrive(signal.SIGINT)      # a second one while held: only the first is raised
            done.append(list(caught))
    assert done == [[signal.SIGTERM, signal.SIGINT]]
    assert info.value.signum == signal.SIGTERM


def test_held_without_delivery_drops_them():
    with ending_signals(), held(deliver=False):
        _arrive(signal.SIGHUP)
    # no exception: the block's caller was already ending


def test_held_nests_and_hands_the_signal_outwards():
    seen = []
    with pytest.raises(KeyboardInterrupt), held() as outer:
        with held():
            _arrive(signal.SIGINT)
        seen.append(list(outer))
    assert seen == [[signal.SIGINT]]


def test_an_ignored_signal_stays_ignored():
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)   # as under nohup
    try:
        with ending_signals(), held():
            assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
            _arrive(signal.SIGHUP)
        assert signal.getsignal(signal.SIGHUP) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, old)


# -- the runner's finishing step ----------------------------------------------------------------

class _SignalAtClose(Sink):
    """Receives a signal while the run's outputs are being written (in its close)."""

    rate_hz = 10.0

    def __init__(self, signum, interrupt_at=None):
        self.signum, self.interrupt_at = signum, interrupt_at
        self.closed = False

    def on_tick(self, snap):
        if self.interrupt_at is not None and snap.t >= self.interrupt_at:
            raise Interrupted(signal.SIGTERM)

    def close(self, summary):
        _arrive(self.signum)
        self.closed = True      # not cut short


def _sc():
    return load_scenario("fig4-leader-switch", ["fdm=planar", "duration=6",
                                                "advisor.enabled=false"])


def test_a_second_signal_while_an_interrupted_run_finishes_is_dropped(tmp_path):
    sink = _SignalAtClose(signal.SIGINT, interrupt_at=3.0)
    with ending_signals():
        res = build(_sc(), out_dir=tmp_path, sinks=[sink], plot=False).run()
    assert sink.closed
    assert res.status == "interrupted" and res.exit_code == EXIT_TERMINATED
    s = summary(tmp_path)         # written after the sink that got the signal
    assert s["status"] == "interrupted" and s["signal"] == "SIGTERM"
    assert s["exit_code"] == EXIT_TERMINATED
    assert "interrupted by SIGTERM at t = 3.00 s" in s["message"]
    assert max(telemetry(tmp_path)["t_s"]) == 3.0
    assert events(tmp_path)[-1]["data"]["status"] == "interrupted"


def test_a_signal_while_a_completed_run_finishes_waits_for_the_folder(tmp_path):
    sink = _SignalAtClose(signal.SIGHUP)
    with pytest.raises(Interrupted) as info, ending_signals():
        build(_sc(), out_dir=tmp_path, sinks=[sink], plot=False).run()
    assert info.value.signum == signal.SIGHUP
    assert sink.closed
    s = summary(tmp_path)         # the folder was finished before the signal took effect
    assert s["status"] == "completed" and s["exit_code"] == 0
    assert (tmp_path / "telemetry.parquet").is_file()
    assert (tmp_path / "advisor.parquet").is_file()


def test_a_signal_while_the_sinks_start_ends_the_run_at_t0_with_a_folder(tmp_path):
    class SignalAtStart(Sink):
        rate_hz = 10.0

        def start(self, run, queue):
            _arrive(signal.SIGTERM)

    with ending_signals():
        res = build(_sc(), out_dir=tmp_path, sinks=[SignalAtStart()], plot=False).run()
    assert res.status == "interrupted" and res.exit_code == EXIT_TERMINATED
    s = summary(tmp_path)
    assert s["status"] == "interrupted" and s["duration_flown_s"] == 0.0
    assert events(tmp_path)[-1]["data"]["status"] == "interrupted"
