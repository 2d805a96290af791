"""Shared helpers of the runner tests (a plain module, imported by the test files)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import ClassVar

import pyarrow.parquet as pq

from cosim.advisor import Suggestion
from cosim.cli import main


def cli(capsys, *argv: str) -> tuple[int, str, str]:
    """Run ``cosim ARGV`` in-process; returns (exit code, stdout, stderr)."""
    code = main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def events(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in
            (Path(run_dir) / "events.jsonl").read_text(encoding="utf-8").splitlines() if line]


def summary(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "summary.json").read_text(encoding="utf-8"))


def telemetry(run_dir: Path) -> dict[str, list]:
    return pq.read_table(Path(run_dir) / "telemetry.parquet").to_pydict()


def advisor_rows(run_dir: Path) -> dict[str, list]:
    return pq.read_table(Path(run_dir) / "advisor.parquet").to_pydict()


def track(tel: dict[str, list], vid: int) -> tuple[list[float], list[float], list[float]]:
    """(t, east, north) of vehicle ``vid``."""
    idx = [i for i, v in enumerate(tel["id"]) if v == vid]
    return ([tel["t_s"][i] for i in idx], [tel["east_m"][i] for i in idx],
            [tel["north_m"][i] for i in idx])


def make_suggestion(t, leader, pilot_flown, best, switch_in, switch_now, merits, tau, *,
                   stay_cost=1.0, phase=2, compute_time=1e-4):
    """A real :class:`cosim.advisor.Suggestion` with the fields plumbing tests do not use
    filled in."""
    return Suggestion(t=t, leader=leader, pilot_flown=pilot_flown, best=best,
                      switch_in=switch_in, switch_now=switch_now, merits=merits, tau=tau,
                      stay_cost=stay_cost, candidate_costs={}, phase=phase, iterations=1,
                      compute_time=compute_time)


class FakeAdvisor:
    """Stands in for cosim.advisor.Advisor in plumbing tests: a fixed, known policy.

    From ``t_on`` on it says "switch now" to ``target`` (unless ``target`` leads); before,
    it names ``target`` with switch_in = t_on - t. Each instance records its calls; the class
    keeps its instances in creation order (the run's advisor first; the runner's warm-up
    makes a throwaway one).
    """

    instances: ClassVar[list] = []
    target = 2
    t_on = 10.0

    def __init__(self, params, path, config):
        self.config = config
        self.calls = []
        FakeAdvisor.instances.append(self)

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        self.calls.append((t, positions.copy(), leader, pilot_velocity))
        n = positions.shape[0]
        tgt = FakeAdvisor.target
        if leader == tgt:
            return make_suggestion(t, leader, pilot_velocity is not None, None, None, False,
                                  {v: 0.0 for v in range(1, n + 1)}, {})
        now = t >= FakeAdvisor.t_on
        merits = {v: (5.0 if v == tgt else 0.0) for v in range(1, n + 1)}
        return make_suggestion(t, leader, pilot_velocity is not None, tgt,
                              0.0 if now else FakeAdvisor.t_on - t, now, merits,
                              {tgt: max(t, FakeAdvisor.t_on)},
                              phase=2, compute_time=1e-4 * (1 + math.sin(t)) )


class FlakyAdvisor(FakeAdvisor):
    """A :class:`FakeAdvisor` whose updates on the states at 5.0, 5.1 and 5.2 s raise (a
    module-level class: an advisor in a child process is pickled by reference)."""

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        if 5.0 <= t < 5.25:
            raise ValueError("non-finite state during integration")
        return super().update(t, positions, leader, pilot_velocity)


class SlowAdvisor(FakeAdvisor):
    """A :class:`FakeAdvisor` that takes ``delay_s`` (2 ms) per update, and 20 ms from
    ``slow_from`` s on: its results are not there when the runner first looks."""

    delay_s = 2e-3
    slow_from = math.inf

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        import time

        time.sleep(0.02 if t >= self.slow_from else self.delay_s)
        return super().update(t, positions, leader, pilot_velocity)


class StampAdvisor:
    """An advisor of ``delay_s`` (20 ms) per update that answers (t, leader, pilot velocity
    or None, sum of the positions, time.perf_counter() at its start, wind or None)."""

    delay_s = 0.02

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        import time

        start = time.perf_counter()
        time.sleep(self.delay_s)
        pv = None if pilot_velocity is None else [float(v) for v in pilot_velocity]
        w = None if wind is None else [float(v) for v in wind]
        return t, leader, pv, float(positions.sum()), start, w


class BigReplyAdvisor:
    """An advisor whose answer pickles to more than the child's reply slot (2 MB of bytes,
    which then go through a pipe)."""

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        return t, bytes(range(256)) * 8192


class DyingAdvisor(FakeAdvisor):
    """A :class:`FakeAdvisor` whose child process exits (as on a crash) at its update at 3 s;
    in the process that made it (the fallback), it lives on."""

    def __init__(self, params, path, config):
        import os

        super().__init__(params, path, config)
        self.home = os.getpid()

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        import os

        if t >= 3.0 and os.getpid() != self.home:
            os._exit(7)
        return super().update(t, positions, leader, pilot_velocity)


class CompilingAdvisor(FakeAdvisor):
    """A :class:`FakeAdvisor` whose child process, at its update at 3 s, spends ``seconds``
    inside a numba compile event (as a kernel first reached mid-flight on a fresh cache
    does), longer than the simulation's deadline; in the process that made it, it does not."""

    seconds = 4.0

    def __init__(self, params, path, config):
        import os

        super().__init__(params, path, config)
        self.home = os.getpid()
        self.slowed = False

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        import os
        import time

        from numba.core import event

        if t >= 3.0 and os.getpid() != self.home and not self.slowed:
            self.slowed = True
            with event.trigger_event("numba:compile", data={"dispatcher": None, "args": ()}):
                time.sleep(self.seconds)
        return super().update(t, positions, leader, pilot_velocity, wind)


class HangingAdvisor(FakeAdvisor):
    """A :class:`FakeAdvisor` whose child process stops itself (SIGSTOP, as a hung process)
    at its update at 3 s; in the process that made it (the fallback), it lives on."""

    def __init__(self, params, path, config):
        import os

        super().__init__(params, path, config)
        self.home = os.getpid()

    def update(self, t, positions, leader, pilot_velocity=None, wind=None):
        import os
        import signal

        if t >= 3.0 and os.getpid() != self.home:
            os.kill(os.getpid(), signal.SIGSTOP)
        return super().update(t, positions, leader, pilot_velocity, wind)
