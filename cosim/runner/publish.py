"""The publication of advice: each advisor result one advisor period after its snapshot.

An update starts on a snapshot at an advisor tick; its result is published at the next
advisor tick, whichever worker computed it (a fixed latency, so runs are deterministic): to
the sinks, as events, and to the advice-following pilot. A result whose snapshot had another
leader or pilot state than now's (a pilot action since) is stale: recorded, not announced,
not followed.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

from cosim.runner.summary import Stats, num, suggestion_text

__all__ = ["AdvicePublisher"]

_NEVER = ("init",)   # no suggestion announced since the last pilot action


class AdvicePublisher:
    """Holds the update in flight and the one due, and publishes the due one.

    Parameters
    ----------
    emit : callable
        ``emit(t, kind, message, vehicle=None, **data)``: logs an event to every sink.
    sinks : sequence of Sink
        Told of every published suggestion (``on_advice``).
    stats : Stats
        The run's statistics (compute times, "switch now" episodes, advisor errors).
    advice_pilot : AdviceFollowingPilot or None
        Sees every fresh suggestion.
    period_s : float
        The advisor's period, s: each failed update leaves the pilot that long without
        fresh advice (Stats.advice_missing_s).

    Failed updates are counted; each run of consecutive failures (an episode) is one warning
    event when it starts and one when it ends, not one per update.
    """

    def __init__(self, emit: Callable[..., None], sinks: Sequence[Any], stats: Stats,
                 advice_pilot: Any = None, period_s: float = 0.0):
        self._emit = emit
        self._sinks = sinks
        self._stats = stats
        self._pilot = advice_pilot
        self._period = float(period_s)
        self._failing: list | None = None   # [t of the first failure, failures] of an episode
        #: The last suggestion published (None before the first).
        self.published: Any = None
        self._pending: tuple | None = None   # (ticket, t, leader, pilot_flown) in flight
        self._due: tuple | None = None       # the one to publish now
        self._last_best: Any = _NEVER
        self._last_now = False

    def advance(self, started: tuple | None) -> None:
        """At an advisor tick: the update in flight becomes due, ``started`` (its ticket and
        snapshot's t, leader, pilot_flown; None when none started) is in flight."""
        self._due, self._pending = self._pending, started

    @property
    def has_due(self) -> bool:
        return self._due is not None

    def pilot_acted(self) -> None:
        """The leader or the pilot's manual control changed: the next suggestion is
        announced even when it repeats the last."""
        self._last_best, self._last_now = _NEVER, False

    def publish(self, t: float, leader: int, pilot_flown: bool) -> None:
        """Publish the due result (if any) at ``t``, the team now led by ``leader``."""
        if self._due is None:
            return
        stats = self._stats
        w0 = time.perf_counter()
        (ticket, t_snap, snap_leader, snap_flown), self._due = self._due, None
        try:
            sug = ticket.result()
        except Exception as exc:
            # The advisor is a decision aid: its failure is logged and counted, the flight
            # goes on and the next update tries again (a lost process: in this thread).
            sug = None
            stats.advisor_errors += 1
            stats.advice_missing_s += self._period
            if stats.advisor_first_error is None:
                stats.advisor_first_error = f"t = {t_snap:g} s: {type(exc).__name__}: {exc}"
            if self._failing is None:
                self._failing = [t, 0]
                self._emit(t, "warning", f"advisor update on the state at {t_snap:g} s "
                           f"failed: {type(exc).__name__}: {exc}; no fresh advice until an "
                           f"update succeeds", topic="advisor",
                           advisor_error=type(exc).__name__)
            self._failing[1] += 1
        stats.timing["advisor_main_thread_s"] += time.perf_counter() - w0
        if sug is None:
            return
        if self._failing is not None:
            t0, n = self._failing
            self._failing = None
            self._emit(t, "warning", f"advisor back after {n} failed update"
                       f"{'' if n == 1 else 's'} ({t - t0:.1f} s without fresh advice)",
                       topic="advisor", advisor_failures=n)
        self.published = sug
        stats.compute.append(num(getattr(sug, "compute_time", None)))
        for s in self._sinks:
            s.on_advice(t, sug)
        fresh = (snap_leader, snap_flown) == (leader, pilot_flown)
        best = getattr(sug, "best", None)
        now = bool(getattr(sug, "switch_now", False)) and best is not None
        if fresh and best != self._last_best:
            self._emit(t, "suggestion", suggestion_text(sug), vehicle=best,
                       merits={str(kk): float(v) for kk, v in
                               getattr(sug, "merits", {}).items()},
                       switch_in=num(getattr(sug, "switch_in", None)))
            self._last_best = best
        if self._last_now and not (fresh and now and best == stats.episodes[-1]["vehicle"]):
            stats.episodes[-1]["end"] = t      # the standing "switch now" is withdrawn
            self._last_now = False
        if fresh and now and not self._last_now:
            stats.episodes.append({"t": t, "vehicle": best, "leader": leader})
            self._emit(t, "switch_now", f"switch to {best} now", vehicle=best, leader=leader)
        self._last_now = now and fresh
        if self._pilot is not None and fresh:
            self._pilot.observe(t, sug, leader, pilot_flown)
