"""Pilot commands: the only way anything downstream changes who leads or how the leader flies.

Every source of pilot input (a scripted timeline, the advice-following pilot, a MAVLink ground
station) puts commands into one :class:`PilotQueue`. The runner drains the queue on its own clock,
stamps each command with the simulation time at which it takes effect and records it, so any
run, a human-flown one included, replays exactly from its output folder.

Commands are frozen dataclasses; vehicle ids are 1..N as users see them.
"""

from __future__ import annotations

import queue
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
        self._q: queue.Queue[PilotCommand] = queue.Queue(maxsize=maxsize)
        self.dropped = 0

    def put(self, command: PilotCommand) -> bool:
        """Queue ``command``; returns False (and counts it) when the queue is full."""
        try:
            self._q.put_nowait(command)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def drain(self) -> list[PilotCommand]:
        """Remove and return every waiting command, oldest first."""
        out: list[PilotCommand] = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out
