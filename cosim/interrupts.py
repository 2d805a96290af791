"""The signals that end a run, and holding them while a run's folder is finished.

SIGINT (Ctrl-C), SIGTERM (what ``timeout``, systemd, ``docker stop`` and SLURM send) and
SIGHUP (a closed terminal) end a run the same way:

* :func:`ending_signals` (installed by the ``cosim`` command, not by the library) makes each
  raise :class:`Interrupted`, a :class:`KeyboardInterrupt`, so every ``except
  KeyboardInterrupt`` of the runner handles all three as it handles Ctrl-C;
* :func:`held` defers them while something that must not be cut short runs (the runner's
  finishing step: the advisor stopped, every sink closed), then delivers the first one.

A signal the process ignores (``nohup``'s SIGHUP, a sweep worker's SIGINT) stays ignored.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

from cosim.exitcodes import EXIT_HANGUP, EXIT_INTERRUPTED, EXIT_TERMINATED

__all__ = ["ENDING_SIGNALS", "Interrupted", "ending_signals", "exit_code_of", "held",
           "signal_name"]

#: The signals that end a run like Ctrl-C, and the exit status of a run each ended.
_EXIT_OF = {signal.SIGINT: EXIT_INTERRUPTED, signal.SIGTERM: EXIT_TERMINATED,
            signal.SIGHUP: EXIT_HANGUP}
ENDING_SIGNALS = tuple(_EXIT_OF)


class Interrupted(KeyboardInterrupt):
    """Raised by :func:`ending_signals`'s handler; ``signum`` is the signal received."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


def signal_name(exc: BaseException) -> str:
    """"SIGTERM" of an :class:`Interrupted`; "SIGINT" of any other KeyboardInterrupt."""
    return signal.Signals(getattr(exc, "signum", signal.SIGINT)).name


def exit_code_of(exc: BaseException) -> int:
    """The exit status of a run ended by ``exc`` (a KeyboardInterrupt): 128 + the signal's
    number, the shell's convention (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP), so a supervisor
    reads the cause as it would from a process its signal had killed."""
    return _EXIT_OF[signal.Signals(getattr(exc, "signum", signal.SIGINT))]


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def ending_signals() -> Iterator[None]:
    """Within the block, SIGINT, SIGTERM and SIGHUP raise :class:`Interrupted` in the main
    thread (elsewhere: a no-op). Handlers are restored after it."""
    if not _in_main_thread():
        yield
        return
    pid = os.getpid()

    def handler(signum, frame):
        if os.getpid() != pid:
            # a forked child (the advisor's) inherited the handler: the default action, as
            # for a child that never had it
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        raise Interrupted(signum)

    previous = {}
    for s in ENDING_SIGNALS:
        if signal.getsignal(s) not in (signal.SIG_IGN, None):
            previous[s] = signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextlib.contextmanager
def held(deliver: bool = True) -> Iterator[list[int]]:
    """Defer SIGINT, SIGTERM and SIGHUP for the duration of the block (main thread only).

    Yields the list of signals caught so far. After the block the previous handlers are back,
    and with ``deliver`` the first signal caught is raised again, so it takes effect as it
    would have (an exception, or the default action) once the block has done its work;
    without, it is dropped (the caller was already ending for the same reason). Nests: an
    inner block hands its signal to the outer one.
    """
    caught: list[int] = []
    if not _in_main_thread():
        yield caught         # signals are only delivered to the main thread anyway
        return
    previous = {}
    for s in ENDING_SIGNALS:
        if signal.getsignal(s) not in (signal.SIG_IGN, None):
            previous[s] = signal.signal(s, lambda signum, frame: caught.append(signum))
    try:
        yield caught
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if caught and deliver:
            signal.raise_signal(caught[0])
