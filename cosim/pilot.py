"""Pilot commands: the only way anything downstream changes who leads or how the leader flies.

Every source of pilot input (a scripted timeline, the advice-following pilot, a MAVLink ground
station) puts commands into one :class:`PilotQueue`. The runner drains the queue on its own clock,
stamps each command with the simulation time at which it takes effect and records it, so any
run, a human-flown one included, replays exactly from its output folder.

Commands are frozen dataclasses; vehicle ids are 1..N as users see them.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass


@dataclass(frozen=True)
class SelectLeader:
    """Designate ``vehicle`` as the autonomous leader (paper §IV: the pilot clicks a UAV)."""

    vehicle: int
    source: str = "script"


@dataclass(frozen=True)
class TakeManual:
    """The pilot takes direct control of the current leader (it becomes pilot-flown)."""

    source: str = "script"


@dataclass(frozen=True)
class ManualVelocity:
    """Pilot input while flying the leader: the paper's planar velocity v(t), ENU m/s."""

    east_mps: float
    north_mps: float
    source: str = "script"


def stick_velocity(east: float, north: float, speed_max_mps: float,
                   source: str) -> ManualVelocity:
    """A stick's deflections east and north (each in [-1, 1]) -> the paper's v(t), ENU m/s,
    its norm at most ``speed_max_mps`` (a diagonal stick is not faster)."""
    e, n = east * speed_max_mps, north * speed_max_mps
    norm = math.hypot(e, n)
    if norm > speed_max_mps:
        e, n = e * speed_max_mps / norm, n * speed_max_mps / norm
    return ManualVelocity(east_mps=e, north_mps=n, source=source)


@dataclass(frozen=True)
class ManualHeadingSpeed:
    """Pilot input while flying the leader: true heading (rad, clockwise from north) and speed."""

    heading_rad: float
    speed_mps: float
    source: str = "script"


@dataclass(frozen=True)
class Release:
    """The pilot hands the leader back to autonomous flight along the mission path."""

    source: str = "script"


PilotCommand = SelectLeader | TakeManual | ManualVelocity | ManualHeadingSpeed | Release


class PilotQueue:
    """Thread-safe, bounded queue of pilot commands (producers may live on other threads).

    Parameters
    ----------
    maxsize : int
        Commands beyond this many waiting are dropped and counted in :attr:`dropped`, so a
        flooding source cannot grow memory without bound.
    """

    def __init__(self, maxsize: int = 1024):
        self._items: deque[PilotCommand] = deque()
        self._lock = threading.Lock()   # one lock for the bound check, the append, the count
        self._maxsize = maxsize
        self.dropped = 0

    def put(self, command: PilotCommand) -> bool:
        """Queue ``command``; returns False (and counts it) when the queue is full."""
        with self._lock:
            if len(self._items) >= self._maxsize:
                self.dropped += 1
                return False
            self._items.append(command)
        return True

    def drain(self) -> list[PilotCommand]:
        """Remove and return every waiting command, oldest first."""
        if not self._items:  # the usual tick: nothing waiting, no lock taken
            return []
        with self._lock:
            out = list(self._items)
            self._items.clear()
        return out


# ------------------------------------------------------------------------------------------
# Command records (for pilot_commands.jsonl and replay)

_COMMAND_TYPES: dict[str, type] = {
    c.__name__: c for c in (SelectLeader, TakeManual, ManualVelocity, ManualHeadingSpeed, Release)
}


def command_to_dict(command: PilotCommand) -> dict:
    """A JSON-ready record of ``command``: ``{"command": type name, **fields}``."""
    from dataclasses import asdict

    if type(command) not in _COMMAND_TYPES.values():
        raise ValueError(f"not a pilot command: {command!r}")
    return {"command": type(command).__name__, **asdict(command)}


def command_from_dict(record: dict) -> PilotCommand:
    """Inverse of :func:`command_to_dict`.

    Raises
    ------
    ValueError
        Unknown command name or fields.
    """
    rec = dict(record)
    name = rec.pop("command", None)
    cls = _COMMAND_TYPES.get(name)  # type: ignore[arg-type]
    if cls is None:
        raise ValueError(f"unknown pilot command {name!r} (known: {', '.join(_COMMAND_TYPES)})")
    try:
        cmd = cls(**rec)
    except TypeError as exc:
        raise ValueError(f"pilot command {name}: {exc}") from None
    from dataclasses import fields

    for f in fields(cmd):
        v = getattr(cmd, f.name)
        ok = {"int": isinstance(v, int) and not isinstance(v, bool),
              "float": isinstance(v, int | float) and not isinstance(v, bool)
              and math.isfinite(v),
              "str": isinstance(v, str)}.get(str(f.type), True)
        if not ok:
            what = {"int": "an integer", "float": "a finite number"}.get(str(f.type), "a string")
            raise ValueError(f"pilot command {name}: {f.name} = {v!r} is not {what}")
    return cmd


# ------------------------------------------------------------------------------------------
# Scripted sources: both only put commands into the runner's PilotQueue


class ScriptedPilot:
    """A timeline of pilot commands, released into the queue when simulation time reaches them.

    Parameters
    ----------
    timeline : sequence of (t, PilotCommand)
        Times in s since scenario start, non-decreasing.

    The runner calls :meth:`poll` on its clock; a command at ``t`` goes in at the first poll
    with simulation time >= t (times are compared with a 1e-9 s tolerance so that a time that
    equals a tick, such as one recorded by a previous run, fires on exactly that tick).
    """

    _EPS = 1e-9

    def __init__(self, timeline):
        items = [(float(t), c) for t, c in timeline]
        times = [t for t, _ in items]
        if times != sorted(times):
            raise ValueError("ScriptedPilot: timeline times must be non-decreasing")
        for t, c in items:
            if not t >= 0.0:
                raise ValueError(f"ScriptedPilot: time {t!r} must be >= 0")
            if type(c) not in _COMMAND_TYPES.values():
                raise ValueError(f"ScriptedPilot: not a pilot command: {c!r}")
        self._items = items
        self._next = 0

    def poll(self, t: float, pilot_queue: PilotQueue) -> int:
        """Queue every command due at simulation time ``t``; returns how many."""
        n = 0
        while self._next < len(self._items) and self._items[self._next][0] <= t + self._EPS:
            pilot_queue.put(self._items[self._next][1])
            self._next += 1
            n += 1
        return n

    @property
    def pending(self) -> int:
        """Commands not yet released."""
        return len(self._items) - self._next


class AdviceFollowingPilot:
    """A pilot who accepts every "switch now" suggestion after a reaction delay.

    Parameters
    ----------
    reaction_delay_s : float
        Time between the suggestion becoming "switch now" and the pilot's SelectLeader, s.
    dwell_s : float
        The pilot lets a leader lead at least this long, s: a "switch now" seen earlier after
        the last leader change (or the start) is ignored (0: none).

    The pilot does not second-guess: the decision is taken when the suggestion is seen and
    carried out ``reaction_delay_s`` later, unless the leader has meanwhile changed or the
    pilot is flying the leader by hand (then advice is ignored, as a busy pilot would).
    Suggestions that refer to a leader other than the current one (stale results of an update
    started before a leader change) are ignored.
    """

    source = "advice"

    def __init__(self, reaction_delay_s: float = 2.0, dwell_s: float = 0.0):
        for name, v in (("reaction_delay_s", reaction_delay_s), ("dwell_s", dwell_s)):
            if isinstance(v, bool) or not (isinstance(v, int | float) and 0.0 <= v < math.inf):
                raise ValueError(f"{name} must be a finite number >= 0 s, got {v!r}")
        self.reaction_delay_s = float(reaction_delay_s)
        self.dwell_s = float(dwell_s)
        self._pending: tuple[float, int, int] | None = None  # (due t, vehicle, leader then)
        self._led: tuple[int, float] | None = None   # (leader, since when), s

    def _dwelt(self, t: float, leader: int) -> bool:
        """Has ``leader`` led for dwell_s at ``t``? (Tracks leader changes as it is asked.)"""
        if self._led is None or self._led[0] != leader:
            self._led = (leader, 0.0 if self._led is None else t)
        return t + 1e-9 >= self._led[1] + self.dwell_s

    def observe(self, t: float, suggestion, leader: int, pilot_flown: bool) -> None:
        """See the advisor's published ``suggestion`` at simulation time ``t``."""
        if pilot_flown or self._pending is not None or not self._dwelt(t, leader):
            return
        if getattr(suggestion, "leader", leader) != leader:
            return
        best = getattr(suggestion, "best", None)
        if getattr(suggestion, "switch_now", False) and best is not None and best != leader:
            self._pending = (t + self.reaction_delay_s, int(best), leader)

    def poll(self, t: float, pilot_queue: PilotQueue, leader: int, pilot_flown: bool) -> int:
        """Queue the decided switch once its reaction delay has passed; returns 0 or 1."""
        self._dwelt(t, leader)
        if self._pending is None or t + 1e-9 < self._pending[0]:
            return 0
        _, vehicle, leader_then = self._pending
        self._pending = None
        if pilot_flown or leader != leader_then or vehicle == leader:
            return 0
        pilot_queue.put(SelectLeader(vehicle, source=self.source))
        return 1


class GreedyPilot(AdviceFollowingPilot):
    """A baseline pilot without the advisor: the vehicle nearest p(t) should lead.

    Whenever the autonomous leader has led for ``dwell_s`` and another vehicle is nearer the
    path point p(t), the pilot designates that vehicle, ``reaction_delay_s`` after seeing it
    (the same delay and dwell as :class:`AdviceFollowingPilot`, so the two compare).

    Parameters
    ----------
    reaction_delay_s, dwell_s : float
        As for :class:`AdviceFollowingPilot`, s.
    positions : callable
        () -> (N, 2) planar positions of the vehicles now, m (row i = vehicle i + 1).
    target : callable
        t -> (east, north) of p(t), m.
    """

    source = "greedy"

    def __init__(self, reaction_delay_s: float, dwell_s: float, positions, target):
        super().__init__(reaction_delay_s, dwell_s)
        self._positions = positions
        self._target = target

    def observe(self, t: float, suggestion, leader: int, pilot_flown: bool) -> None:
        """The advisor's suggestions do not matter to this pilot."""

    def poll(self, t: float, pilot_queue: PilotQueue, leader: int, pilot_flown: bool) -> int:
        """Decide on the nearest vehicle (once dwelt), queue it after the reaction delay."""
        if self._pending is None and not pilot_flown and self._dwelt(t, leader):
            pos = self._positions()
            pe, pn = self._target(t)
            d2 = [(float(e) - pe) ** 2 + (float(n) - pn) ** 2 for e, n in pos]
            nearest = min(range(len(d2)), key=d2.__getitem__) + 1
            if nearest != leader:
                self._pending = (t + self.reaction_delay_s, nearest, leader)
        return super().poll(t, pilot_queue, leader, pilot_flown)
