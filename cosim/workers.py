"""Where the advisor's updates run: inline, in a worker thread, or in a child process.

Why one long file: the three workers and the fallback share one interface and one hand-over
protocol (sequence numbers, tickets, at most two uncollected), which reads best beside each
other.

Every worker has one interface: ``submit(t, positions, leader, pilot_velocity, wind)`` returns a
ticket whose ``result()`` is the update's Suggestion (or raises the update's exception), in the
order submitted, at most two uncollected; ``close()`` ends the worker. The runner publishes a
result one advisor period after its snapshot whichever worker computed it, so runs are
deterministic and the same with any worker.

* :class:`InlineWorker` runs the update at submit time, in the simulation's thread.
* :class:`AdvisorThread` runs it in a thread; only the update's compiled (nogil) parts overlap
  the FDMs, since JSBSim holds the GIL while it steps.
* :class:`AdvisorProcess` runs it in a child process beside the aircraft, handed over in shared
  memory (the flags of :mod:`cosim._atomics`).
"""

from __future__ import annotations

import marshal
import math
import os
import pickle
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit

from cosim._atomics import flag_get, poll, polls_per_s, set_then_get

__all__ = ["AdvisorFailure", "AdvisorGone", "AdvisorProcess", "AdvisorThread", "FallbackWorker",
           "InlineWorker", "auto_worker", "start_method", "warm_advisor"]

#: Wait, after handing an update to the advisor thread, until that thread has started it.
#: The simulation thread holds the GIL nearly all the time (JSBSim's run() does not release
#: it), and a thread that wants the GIL gets it only after CPython's switch interval (5 ms)
#: or when the holder blocks: without this wait the worker would begin an update only when
#: the simulation blocks on its result, a whole advisor period later. Waiting hands the GIL
#: over at once; the worker keeps it until its first compiled (nogil) part, which then runs
#: beside the FDMs. tools/bench_runner.py switches it off to compare.
_START_HANDSHAKE = True

#: Longest wait for the worker to start an update, s (it starts within microseconds unless
#: the machine is overloaded; the wait only moves the hand-over, never the result).
_START_TIMEOUT_S = 0.05

#: How long each side of a hand-over polls a flag, GIL released, before it sleeps on an
#: Event, s: the worker for its next update, the simulation for the worker to start one and
#: for its result (why polls: cosim._atomics). Bounded, so a real-time run, whose updates
#: end long before they are due, wastes at most a millisecond of the second core per
#: period. (0, 0, 0): sleep at once, the hand-over of a plain Event (bench_runner compares).
_POLL_S = {"next": 1e-3, "start": 0.2e-3, "result": 1e-3}


# flags of AdvisorThread: the sequence number of the last update the simulation has handed
# over, the worker has started, the worker has finished, and after which the worker has
# released the GIL (it is back to waiting)
_REQ, _ACK, _DONE, _IDLE = range(4)


@dataclass(frozen=True)
class AdvisorFailure:
    """An update's exception, carried to its publication instead of raised in the worker."""

    error: Exception


class AdvisorGone(RuntimeError):
    """The advisor's child process is gone (it died, was killed, or hung past its deadline):
    this update and every later one of that worker fail."""


class Ticket:
    """An update handed to a worker; ``result()`` waits for it (each once, in the order
    submitted)."""

    __slots__ = ("_seq", "_worker")

    def __init__(self, worker: Any, seq: int):
        self._worker, self._seq = worker, seq

    def result(self) -> Any:
        return self._worker._result(self._seq)


class _Done:
    """The ticket of an update that has already run (InlineWorker)."""

    __slots__ = ("_value",)

    def __init__(self, value: Any):
        self._value = value

    def result(self) -> Any:
        v = self._value
        if isinstance(v, AdvisorFailure):
            raise v.error
        return v


class InlineWorker:
    """Runs each update at submit time, in the caller's thread; the worker interface of
    :class:`AdvisorThread` (an update's exception is raised by its ticket's ``result()``)."""

    def __init__(self, update: Callable[..., Any]):
        self._update = update

    def submit(self, t: float, positions: np.ndarray, leader: int,
               pilot_velocity: np.ndarray | None, wind: np.ndarray | None = None) -> _Done:
        try:
            return _Done(self._update(t, positions, leader, pilot_velocity=pilot_velocity,
                                      wind=wind))
        except Exception as exc:   # reported at publication, as from the other workers
            return _Done(AdvisorFailure(exc))

    def close(self) -> None:
        pass


class AdvisorThread:
    """One worker thread running ``update`` calls one at a time, handed over by flags that
    both sides poll (:data:`_POLL_S`) and, past the poll, by Events.

    :meth:`submit` hands over an update and (with ``_START_HANDSHAKE``) waits until the
    worker has started it; the ticket's ``result()`` waits for its result (and raises the
    update's exception, which the thread survives). The simulation submits the next update before
    it collects the last one's result (the order of :class:`AdvisorProcess`, whose child
    then goes on without waiting); here that update is handed over when the result has been
    collected, so one is in flight and the GIL changes hands as few times as possible.
    """

    def __init__(self, update: Callable[..., Any]):
        self._update = update
        rate = polls_per_s()
        self._n = {k: int(v * rate) for k, v in _POLL_S.items()}
        self._flags = np.zeros(4, dtype=np.int64)
        self._req, self._ack, self._done = (threading.Event() for _ in range(3))
        self._seq = 0
        self._job: tuple = ()
        self._value: Any = None
        self._deferred: tuple | None = None   # submitted while the last is uncollected
        self._collected = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="cosim-advisor", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        flags, n_next = self._flags, self._n["next"]
        seq = 0
        while True:
            seq += 1
            # the worker is idle from here on (GIL released in _poll): the simulation's
            # result() may return
            if not poll(flags, _REQ, seq, n_next, _IDLE, seq - 1):
                while flags[_REQ] < seq:   # cleared before the check: no wake-up is lost
                    self._req.wait()
                    self._req.clear()
            if self._stop:
                return
            job = self._job
            flags[_ACK] = seq
            self._ack.set()
            try:
                t, positions, leader, pv, wind = job
                result = self._update(t, positions, leader, pilot_velocity=pv, wind=wind)
            except BaseException as exc:   # reported at publication, the thread lives on
                result = AdvisorFailure(exc)
            self._value = result
            flags[_DONE] = seq
            self._done.set()

    def submit(self, t: float, positions: np.ndarray, leader: int,
               pilot_velocity: np.ndarray | None, wind: np.ndarray | None = None) -> Ticket:
        """Hand over an update (at most two uncollected); returns its ticket."""
        job = (t, positions, leader, pilot_velocity, wind)
        if self._collected == self._seq:
            self._hand_over(job)
            return Ticket(self, self._seq)
        if self._deferred is not None:
            raise RuntimeError("advisor worker: more than two updates uncollected")
        self._deferred = job   # handed over once the one in flight is collected
        return Ticket(self, self._seq + 1)

    def _hand_over(self, job: tuple) -> None:
        self._seq += 1
        seq = self._seq
        self._ack.clear()
        self._done.clear()
        self._job = job
        # The request flag is raised inside the poll, once the GIL is released: the worker,
        # polling, then finds the GIL free (raised before, it would sleep until the release).
        # The Event only when the worker does not answer the flag (it is asleep), and always
        # after the flag, which the worker checks after each wake-up.
        if not _START_HANDSHAKE:
            self._flags[_REQ] = seq
            self._req.set()
        elif not poll(self._flags, _ACK, seq, self._n["start"], _REQ, seq):
            self._req.set()
            self._ack.wait(_START_TIMEOUT_S)

    def _result(self, seq: int) -> Any:
        """The result of update ``seq``, the oldest uncollected (blocks until it is there);
        then hands over the update submitted meanwhile."""
        if seq != self._collected + 1:
            raise RuntimeError(f"advisor worker: result {seq} collected out of turn")
        if not poll(self._flags, _IDLE, seq, self._n["result"], -1, 0):
            while self._flags[_DONE] < seq:
                self._done.wait()
        result = self._value
        self._collected = seq
        if self._deferred is not None:
            job, self._deferred = self._deferred, None
            self._hand_over(job)
        if isinstance(result, AdvisorFailure):
            raise result.error
        return result

    def close(self) -> None:
        """End the thread after the update it may be in."""
        self._stop = True
        self._flags[_REQ] = self._seq + 1
        self._req.set()
        self._thread.join()


# ------------------------------------------------------------------------------------------
# The advisor in a child process (advisor.threaded = "process"). In a thread, each return of
# an update to Python waits for the GIL until the simulation blocks, so only the update's
# compiled parts overlap the FDMs; a child has its own interpreter and runs all of it beside
# them. The hand-over is the thread's, in shared memory: the request (t, leader, pilot
# velocity, wind, positions) as float64 and then its flag, the reply pickled into a shared buffer
# and then its flag; each side polls (_POLL_S) and then sleeps on a pipe, re-checking the
# flag every _PROCESS_NAP_S, so a wake-up byte lost to a race costs at most that. Requests
# and replies have two slots each (update seq uses slot seq % 2): the simulation submits the
# next update before it collects the last one's reply, so the child goes on from one update
# to the next without waiting for the simulation's work in between.

#: A sleeping side re-checks its flag (and whether the other side is alive) this often, s.
_PROCESS_NAP_S = 0.01
#: Shared reply buffer, bytes (a Suggestion with its predictions for three vehicles takes
#: about a hundredth of it); a larger reply goes through a pipe.
_PROCESS_REPLY_BYTES = 1 << 20

# flags of AdvisorProcess: the last update handed over and finished (sequence numbers; a
# negative request ends the child), the child / the simulation sleeps on its pipe, the child
# is ready, the length of the reply in slot 0 and 1 (-1: in the pipe)
_P_REQ, _P_DONE, _P_CHILD_SLEEPS, _P_MAIN_SLEEPS, _P_READY, _P_LEN = range(6)   # _P_LEN + 2
_P_COMPILING = 7   # compilations under way in the child: its deadline waits for them
_P_HEAD = 8   # request: t, leader, has a pilot velocity, pilot velocity (2), has a wind,
#               wind (2), positions (2N)


@njit(cache=True, nogil=True)
def _put_request(reqs, slot, t, leader, has_pv, pve, pvn, has_wind, we, wn, positions, flags,
                 seq):
    """Write a request into ``reqs[slot]`` (t, leader, whether a pilot velocity (pve, pvn)
    follows, whether a wind (we, wn) follows, the positions (N, 2)), publish it
    (flags[_P_REQ] = seq, release) and return whether the child sleeps:
    AdvisorProcess.submit's stores in one call."""
    req = reqs[slot]
    req[0] = t
    req[1] = leader
    req[2] = 1.0 if has_pv else 0.0
    if has_pv:
        req[3] = pve
        req[4] = pvn
    req[5] = 1.0 if has_wind else 0.0
    if has_wind:
        req[6] = we
        req[7] = wn
    for i in range(positions.shape[0]):
        req[_P_HEAD + 2 * i] = positions[i, 0]
        req[_P_HEAD + 2 * i + 1] = positions[i, 1]
    return set_then_get(flags, _P_REQ, seq, _P_CHILD_SLEEPS) != 0


def auto_worker() -> str:
    """advisor.threaded = "auto": a child process when this process may start one and two or
    more cores are usable, else inline (one core: nothing would overlap; a pool's daemonic
    worker may not start children). The process beats the thread because all of an update
    runs beside the FDMs, its Python too (tools/bench_runner.py compares all three)."""
    import multiprocessing

    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on every platform
        cores = os.cpu_count() or 1
    if cores >= 2 and not multiprocessing.current_process().daemon:
        return "process"
    return "inline"


def start_method() -> str:
    """How the advisor's child starts: forked (a copy of this process, its compiled kernels
    already loaded: milliseconds) while this process runs no other thread, else spawned (a
    new interpreter that imports cosim and loads the kernels: about 0.7 s). A fork copies
    only the forking thread, and the locks other threads hold stay locked in the child.
    Threads started outside Python (a Rerun recording's) are not counted: the child uses
    none of their libraries, and the C library's malloc is fork-safe."""
    import multiprocessing

    if threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods():
        return "fork"
    return "spawn"


def _nap(fd: int, timeout: float) -> bool:
    """Sleep until a wake-up byte arrives on ``fd`` (and read all there are) or ``timeout``
    s pass; False when the other end has closed."""
    import os
    import select

    if select.select([fd], [], [], timeout)[0]:
        return os.read(fd, 4096) != b""
    return True


def warm_advisor(advisor: Any, t: float, positions: np.ndarray, leader: int) -> None:
    """Three updates 0.1 s apart on a throwaway advisor: the first (phase 1) and the later
    ones (phase 2: the coarse costate's derivatives) load different compiled kernels, which
    would otherwise load inside the run's first updates."""
    for k in range(3):
        advisor.update(t + 0.1 * k, positions.copy(), leader)


def _encode_reply(out: tuple, to_plain: Callable[[Any], tuple | None]) -> bytes:
    """The child's reply ``("ok", suggestion)`` or ``("err", exception)`` as bytes: b"M" and
    marshal's format of the suggestion's wire form ``to_plain(suggestion)``
    (cosim.advice._to_plain) when it has one, else b"P" and a pickle."""
    kind, value = out
    if kind == "ok":
        try:
            plain = to_plain(value)
        except Exception:   # a malformed suggestion of the caller's: the pickle says it all
            plain = None
        if plain is not None:
            return b"M" + marshal.dumps(plain)
    try:
        return b"P" + pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as exc:   # an unpicklable suggestion or exception
        return b"P" + pickle.dumps(("err", RuntimeError(
            f"advisor reply not picklable: {type(exc).__name__}: {exc}")))


def _decode_reply(data, from_plain: Callable[[tuple], Any]) -> tuple:
    """``(kind, value)`` from _encode_reply's bytes (or a buffer holding them);
    ``from_plain`` is cosim.advice._from_plain."""
    mv = memoryview(data)
    if mv[0] == 77:   # b"M"
        return "ok", from_plain(marshal.loads(mv[1:]))
    return pickle.loads(mv[1:])


def _count_compilations(flags: np.ndarray) -> None:
    """Keep ``flags[_P_COMPILING]`` at the number of numba compilations under way in this
    process: a kernel first reached mid-flight (a fresh cache) compiles for seconds to
    minutes on a busy machine, and the simulation's deadline must not take that for a hang."""
    from numba.core import event

    class _Compiling(event.Listener):
        def on_start(self, ev):
            flags[_P_COMPILING] += 1

        def on_end(self, ev):
            flags[_P_COMPILING] -= 1

    event.register("numba:compile", _Compiling())


def _advisor_process(blob, flags_raw, req_raw, reply_raw, wake_rx, wake_tx, data_tx,
                     warm, parent) -> None:
    """The child: warm up on a throwaway copy of the advisor (loads the compiled kernels),
    then run updates until the request flag goes negative or the simulation is gone."""
    import os
    import signal

    from cosim.advice import _to_plain

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the simulation's to handle
    flags = np.frombuffer(flags_raw, dtype=np.int64)
    reqs = np.frombuffer(req_raw, dtype=np.float64).reshape(2, -1)
    replies = np.frombuffer(reply_raw, dtype=np.uint8).reshape(2, -1)
    _count_compilations(flags)
    try:
        advisor = pickle.loads(blob)
        warm_advisor(pickle.loads(blob), *warm)
    except Exception as exc:   # reported by every update
        advisor = AdvisorFailure(exc)
    n_next = int(_POLL_S["next"] * polls_per_s())
    rx, tx = wake_rx.fileno(), wake_tx.fileno()
    flags[_P_READY] = 1
    seq = 0
    try:
        while True:
            seq += 1
            if not poll(flags, _P_REQ, seq, n_next, -1, 0):
                while 0 <= flag_get(flags, _P_REQ) < seq:
                    if (0 <= set_then_get(flags, _P_CHILD_SLEEPS, 1, _P_REQ) < seq
                            and not _nap(rx, _PROCESS_NAP_S)):
                        return
                    flags[_P_CHILD_SLEEPS] = 0
                    if os.getppid() != parent:   # the simulation was killed (a forked
                        return   # child holds its own copy of the wake pipe's other end)
            if flag_get(flags, _P_REQ) < 0:
                return
            req, reply = reqs[seq % 2], replies[seq % 2]
            pv = req[3:5].copy() if req[2] != 0.0 else None
            wind = req[6:8].copy() if req[5] != 0.0 else None
            try:
                if isinstance(advisor, AdvisorFailure):
                    raise advisor.error
                out = ("ok", advisor.update(float(req[0]), req[_P_HEAD:].reshape(-1, 2).copy(),
                                            int(req[1]), pilot_velocity=pv, wind=wind))
            except BaseException as exc:   # reported at publication, the child lives on
                out = ("err", exc)
            data = _encode_reply(out, _to_plain)
            big = len(data) > reply.size
            if big:
                flags[_P_LEN + seq % 2] = -1
            else:
                reply[:len(data)] = np.frombuffer(data, dtype=np.uint8)
                flags[_P_LEN + seq % 2] = len(data)
            # publishes the reply and its length; wakes a sleeping simulation
            if set_then_get(flags, _P_DONE, seq, _P_MAIN_SLEEPS):
                os.write(tx, b"!")
            if big:   # after the flag: a pipe holds far less than this, and the simulation
                # reads it only once it sees the flag (replies are read in order)
                data_tx.send_bytes(data)
    except (OSError, EOFError):   # the simulation is gone
        return


class AdvisorProcess:
    """A child process running ``advisor``'s updates one at a time, with the interface of
    :class:`AdvisorThread`; at most two are uncollected (the one running and the next).

    Parameters
    ----------
    advisor
        Picklable, with ``update(t, positions, leader, pilot_velocity=None, wind=None)``; the
        child gets
        a copy in its current state, the original is never called.
    n_vehicles : int
    warm : tuple
        (t, positions (N, 2), leader) of the child's warm-up updates (warm_advisor), on a
        throwaway copy.
    deadline_s : float or None
        Longest wall-clock wait for a reply, s: a child that has not answered by then is
        taken for hung, killed, and the update fails with :class:`AdvisorGone` (None: wait
        while the child lives). A child compiling numba kernels is slow, not hung: the
        deadline starts again while it compiles.
    """

    def __init__(self, advisor: Any, n_vehicles: int, warm: tuple,
                 deadline_s: float | None = None):
        import multiprocessing
        import signal

        from cosim.advice import _from_plain

        self._rebuild = _from_plain
        try:
            blob = pickle.dumps(advisor, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            raise ValueError(f"advisor.threaded = 'process' needs a picklable advisor: "
                             f"{type(exc).__name__}: {exc}") from None
        ctx = multiprocessing.get_context(start_method())
        flags_raw = ctx.RawArray("q", 8)
        req_raw = ctx.RawArray("d", 2 * (_P_HEAD + 2 * n_vehicles))
        reply_raw = ctx.RawArray("B", 2 * _PROCESS_REPLY_BYTES)
        self._flags = np.frombuffer(flags_raw, dtype=np.int64)
        self._reqs = np.frombuffer(req_raw, dtype=np.float64).reshape(2, -1)
        self._replies = np.frombuffer(reply_raw, dtype=np.uint8).reshape(2, -1)
        c_rx, self._c_tx = ctx.Pipe(duplex=False)   # wakes the child
        self._m_rx, m_tx = ctx.Pipe(duplex=False)   # wakes the simulation
        self._d_rx, d_tx = ctx.Pipe(duplex=False)   # replies too large for the buffer
        self._proc = ctx.Process(
            target=_advisor_process, name="cosim-advisor", daemon=True,
            args=(blob, flags_raw, req_raw, reply_raw, c_rx, m_tx, d_tx, warm, os.getpid()))
        # The hand-over's kernels load here (on scratch arrays), not in the run; a forked
        # child inherits them loaded.
        _put_request(np.zeros((1, _P_HEAD + 2 * n_vehicles)), 0, 0.0, 1, True, 0.0, 0.0, True,
                     0.0, 0.0, np.zeros((n_vehicles, 2)), np.zeros(8, dtype=np.int64), 0)
        set_then_get(np.zeros(8, dtype=np.int64), 0, 1, 1)
        self._n = n_vehicles
        # The child inherits an ignored SIGINT (CPython then installs no handler of its own),
        # so a Ctrl-C during its start-up prints no traceback from it.
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            self._proc.start()
        except AssertionError as exc:   # "daemonic processes are not allowed to have
            # children": this process is itself a pool's worker
            raise ValueError(f"advisor.threaded = 'process': cannot start the advisor's "
                             f"process from here ({exc})") from None
        finally:
            if main:
                signal.signal(signal.SIGINT, old)
        for end in (c_rx, m_tx, d_tx):
            end.close()
        self._n_result = int(_POLL_S["result"] * polls_per_s())
        self._seq = 0
        self._collected = 0
        self._dead: Exception | None = None
        self._deadline_s = deadline_s

    def wait_ready(self) -> None:
        """Wait until the child has warmed up, for as long as it lives (it may be loading or
        compiling kernels: never killed for being slow), or until it has failed to start
        (every update then fails, and says why). Ctrl-C ends the wait."""
        while not self._flags[_P_READY]:
            if not self._proc.is_alive():
                self._gone()
                return
            time.sleep(1e-3)

    def _gone(self, why: str = "") -> None:
        if self._proc.is_alive():   # hung: SIGKILL reaches a stopped process too
            self._proc.kill()
            self._proc.join(1.0)
        self._dead = AdvisorGone(f"advisor process gone ({why or 'exit code'} "
                                 f"{self._proc.exitcode})")

    def submit(self, t: float, positions: np.ndarray, leader: int,
               pilot_velocity: np.ndarray | None, wind: np.ndarray | None = None) -> Ticket:
        """Hand over an update (at most two uncollected: its slot's last one has been
        collected, so the child has read that request and the simulation that reply)."""
        if self._seq - self._collected >= 2:
            raise RuntimeError("advisor worker: more than two updates uncollected")
        if positions.shape != (self._n, 2):   # the compiled copy does not check
            raise ValueError(f"advisor worker: positions of shape {positions.shape}, "
                             f"expected ({self._n}, 2)")
        seq = self._seq = self._seq + 1
        pv = pilot_velocity
        if _put_request(self._reqs, seq % 2, t, leader, pv is not None,
                        0.0 if pv is None else pv[0], 0.0 if pv is None else pv[1],
                        wind is not None, 0.0 if wind is None else wind[0],
                        0.0 if wind is None else wind[1], positions, self._flags,
                        seq) and self._dead is None:
            self._write_wake()
        return Ticket(self, seq)

    def _write_wake(self) -> None:
        import os

        try:
            os.write(self._c_tx.fileno(), b"!")
        except OSError:
            pass   # the child is gone; result() says so

    def _result(self, seq: int) -> Any:
        """The reply to update ``seq``, the oldest uncollected: its Suggestion, or its
        exception raised; a RuntimeError when the child is gone."""
        if seq != self._collected + 1:
            raise RuntimeError(f"advisor worker: result {seq} collected out of turn")
        self._collected = seq
        flags = self._flags
        if self._dead is None and not poll(flags, _P_DONE, seq, self._n_result, -1, 0):
            t_end = (math.inf if self._deadline_s is None
                     else time.perf_counter() + self._deadline_s)
            while flag_get(flags, _P_DONE) < seq:
                if set_then_get(flags, _P_MAIN_SLEEPS, 1, _P_DONE) < seq and (
                        not _nap(self._m_rx.fileno(), _PROCESS_NAP_S)
                        or not self._proc.is_alive()):
                    if flag_get(flags, _P_DONE) < seq:
                        self._gone()
                        break
                flags[_P_MAIN_SLEEPS] = 0
                if time.perf_counter() > t_end and flag_get(flags, _P_DONE) < seq:
                    if flag_get(flags, _P_COMPILING) > 0:   # slow, not hung: compiling
                        t_end = time.perf_counter() + self._deadline_s
                        continue
                    self._gone(f"no reply in {self._deadline_s:g} s: killed, exit code")
                    break
        flags[_P_MAIN_SLEEPS] = 0
        if self._dead is not None:
            raise self._dead

        n = int(flags[_P_LEN + seq % 2])
        kind, value = _decode_reply(self._replies[seq % 2, :n] if n >= 0
                                    else self._d_rx.recv_bytes(), self._rebuild)
        if kind == "err":
            raise value
        return value

    def close(self) -> None:
        """End the child (after the update it may be in) and reap it."""
        self._flags[_P_REQ] = -1
        self._write_wake()
        self._proc.join(1.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(1.0)
        if self._proc.is_alive():   # stopped (SIGSTOP) or deaf to SIGTERM
            self._proc.kill()
            self._proc.join(1.0)
        for end in (self._c_tx, self._m_rx, self._d_rx):
            end.close()


class FallbackWorker:
    """A worker that survives its process: while the child lives, its updates; once it is
    gone (:class:`AdvisorGone`: died, killed, hung past its deadline), the updates then
    uncollected fail, and every later one runs in an :class:`InlineWorker` on ``fallback``,
    a fresh advisor (its tracking restarts with phase 1). Deterministic for a given moment of
    loss; ``lost_at`` tells whether and when it happened (the tick's t, s).

    Parameters
    ----------
    primary : AdvisorProcess
    fallback : callable
        The update of the advisor that takes over (``Advisor.update``).
    """

    def __init__(self, primary: Any, fallback: Callable[..., Any]):
        self._primary = primary
        self._fallback_update = fallback
        self._inline: InlineWorker | None = None
        self.lost_at: float | None = None

    def submit(self, t: float, positions: np.ndarray, leader: int,
               pilot_velocity: np.ndarray | None, wind: np.ndarray | None = None) -> Any:
        if self._inline is not None:
            # run at collection, so that an update submitted while a ticket of the process
            # was still out runs after it: results (and the advisor's clock) keep their order
            return _Late(self._inline, (t, positions, leader, pilot_velocity, wind))
        return _Guarded(self, self._primary.submit(t, positions, leader, pilot_velocity, wind),
                        t)

    def _lost(self, t: float) -> None:
        if self._inline is None:
            self.lost_at = t
            self._inline = InlineWorker(self._fallback_update)

    def close(self) -> None:
        self._primary.close()


class _Guarded:
    """A ticket of FallbackWorker's process: on AdvisorGone the worker falls back."""

    __slots__ = ("_inner", "_owner", "_t")

    def __init__(self, owner: FallbackWorker, inner: Any, t: float):
        self._owner, self._inner, self._t = owner, inner, t

    def result(self) -> Any:
        try:
            return self._inner.result()
        except AdvisorGone:
            self._owner._lost(self._t)
            raise


class _Late:
    """An update of FallbackWorker after the loss: runs inline when collected."""

    __slots__ = ("_inline", "_job")

    def __init__(self, inline: InlineWorker, job: tuple):
        self._inline, self._job = inline, job

    def result(self) -> Any:
        return self._inline.submit(*self._job).result()
