"""The MAVLink bridge's telemetry log: every frame of the link, both directions, as a .tlog.

The format is the one MAVProxy and QGroundControl write and pymavlink's
``mavutil.mavlink_connection(path)`` (so MAVExplorer) reads: each frame exactly as on the wire,
prefixed by its time as a big-endian uint64 of microseconds since the Unix epoch. pymavlink
reads the two low bits of that number as a link index, so they are kept 0 here.

Times are simulation time on a fixed epoch, :data:`TLOG_EPOCH_S` + t: the same run gives the
same log whatever the wall clock did, and a log viewer's clock reads simulation time as a time
of day (00:01:40 is t = 100 s). The epoch is 2015-01-01T00:00:00Z, MAVLink 2's signing epoch.
"""

from __future__ import annotations

import logging
import struct
from pathlib import Path

__all__ = ["TLOG_EPOCH_S", "TLOG_NAME", "TlogWriter", "tlog_usec"]

log = logging.getLogger(__name__)

TLOG_EPOCH_S = 1420070400          # 2015-01-01T00:00:00Z
TLOG_NAME = "mavlink.tlog"         # in the run folder
_STAMP = struct.Struct(">Q")


def tlog_usec(t: float) -> int:
    """The .tlog timestamp of simulation time ``t`` (s): microseconds since the Unix epoch,
    the two low (link index) bits cleared."""
    return (TLOG_EPOCH_S * 1_000_000 + max(0, round(t * 1e6))) & ~3


class TlogWriter:
    """Appends timestamped frames to one .tlog file. Not thread-safe: one thread writes.

    Parameters
    ----------
    path : Path
        The file, created (or truncated) by the constructor.

    Raises
    ------
    OSError
        When the file cannot be created.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self._f = open(self.path, "wb")
        self._last = 0
        self.frames = 0

    def write(self, t: float, frame: bytes) -> None:
        """Log one frame at simulation time ``t`` (s); times never go backwards in the file.

        Never raises: a failing disk ends the log (with one error logged), not the run.
        """
        f = self._f
        if f is None:
            return
        self._last = max(self._last, tlog_usec(t))
        try:
            f.write(_STAMP.pack(self._last))
            f.write(frame)
        except (OSError, ValueError) as exc:
            log.error("MAVLink: telemetry log %s stopped: %s", self.path, exc)
            self._close_quietly()
            return
        self.frames += 1

    def close(self) -> None:
        """Flush and close (idempotent, never raises)."""
        self._close_quietly()

    def _close_quietly(self) -> None:
        f, self._f = self._f, None
        if f is not None:
            try:
                f.close()
            except OSError as exc:
                log.error("MAVLink: closing telemetry log %s: %s", self.path, exc)
