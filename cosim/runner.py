"""The co-simulation: one lockstep clock, every component at a declared rate.

:func:`build` turns a :class:`~cosim.scenario.Scenario` into a :class:`CoSimulation`; its
:meth:`~CoSimulation.run` flies it and returns a :class:`RunResult`. The runner owns an integer
tick count, ``t = tick / fdm_hz``; every other rate divides the FDM rate, and the advisor
and sink rates divide the guidance rate (checked when the scenario is validated and again
here). The loop runs once per guidance tick, in this order:

1. pilot sources put due commands into the one :class:`PilotQueue`; the queue is drained,
   each command applied, stamped with ``t`` and recorded; planar positions -> formation law
   (the pilot's velocity for a pilot-flown leader) -> guidance -> autopilot setpoints
   (jsbsim) or one step of the planar model (planar); failures are checked. With JSBSim
   aircraft the law sees the team 0.8 s ahead (lag compensation), followers add 0.6 x the
   leader's velocity to their command, an autonomous leader slows while followers lag behind
   it, and followers hold the leader's heading when their command is small or slow and
   backwards (cosim.guidance; docs/runner.md, "Formation flight");
2. at advisor rate: a new advisor update starts on a snapshot (positions, leader, pilot
   velocity) at ``t``;
3. at each sink's rate: sinks get a :class:`~cosim.sinks.Snapshot`, or a row of their
   :class:`~cosim.sinks.TelemetryLog` (``telemetry_log``);
4. the FDMs step ``fdm_hz / guidance_hz`` times, to the next guidance tick (jsbsim), vehicle
   by vehicle;
5. at advisor rate: the suggestion computed from the previous advisor snapshot is published
   at ``t`` (a fixed latency of one advisor period, whether the update ran inline, in a
   worker thread or in a child process, so runs are deterministic): events for it, the sinks,
   and the advice-following pilot sees it. Nothing of it can act before the next tick.

Ctrl-C (KeyboardInterrupt) or a failure ends the loop; sinks are always closed, so the files
written so far are complete, and the summary says how the run ended.
"""

from __future__ import annotations

import hashlib
import marshal
import math
import os
import pickle
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import cache
from operator import itemgetter
from pathlib import Path
from typing import Any

import numpy as np
from llvmlite import ir
from numba import njit
from numba import types as nb_types
from numba.core import cgutils
from numba.extending import intrinsic

from cosim.guidance import WAIT_GAIN, WAIT_SLACK
from cosim.pilot import (
    AdviceFollowingPilot,
    ManualHeadingSpeed,
    ManualVelocity,
    PilotCommand,
    PilotQueue,
    Release,
    ScriptedPilot,
    SelectLeader,
    TakeManual,
)
from cosim.scenario import (
    HeadingSpeedAction,
    ReleaseAction,
    Scenario,
    SelectLeaderAction,
    TakeManualAction,
    VelocityAction,
    mission_file,
)
from cosim.sinks import (
    ROLE_FOLLOWER,
    ROLE_LEADER,
    ROLE_PILOT,
    Event,
    RunInfo,
    Snapshot,
    TelemetryLog,
    VehicleSample,
)

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "CoSimulation",
    "Progress",
    "RunResult",
    "build",
    "build_mission",
    "feed_forward_of",
    "run",
    "scripted_timeline",
]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130   # 128 + SIGINT, the shell convention

#: Followers' backward commands slower than this are flown as "slow down", m/s (half the
#: aerosonde's V_min; docs/runner.md, formation section, compares 0, 5, 10 and 15 m/s).
_SLOW_DOWN_SPEED = 10.0

#: Share of the leader's ground velocity added to each follower's command with fdm = jsbsim
#: when the scenario leaves ``formation.feed_forward`` unset. The law's followers move only
#: when their spacing is off, so a fixed-wing follower that must keep pace at 22 m/s sits far
#: from its slot and cuts inside the leader's turns (loops at the survey's U-turns); with
#: this feed-forward the law supplies only the remaining 40 %. docs/runner.md, formation
#: section, compares 0, 0.3, 0.6 and 1.
_LEADER_FEED_FORWARD = 0.6


def feed_forward_of(sc: Scenario) -> tuple[float, float]:
    """The leader feed-forward c of a run: (truth, advisor's model).

    The advisor predicts with the law the vehicles are commanded with, so both are the same:
    ``formation.feed_forward`` when set; unset, 0.6 on JSBSim (the runner's follower
    feed-forward, ``_LEADER_FEED_FORWARD``) and 0 (the paper's model) on the planar backend.
    An advisor on the paper's law (c = 0) while the aircraft fly c = 0.6 mispredicts them by
    28.6 m RMS over 10 s against 11.4 m and its advice costs more than ignoring it
    (docs/runner.md, "The advice pair").
    """
    c = sc.formation.feed_forward
    if c is None:
        c = _LEADER_FEED_FORWARD if sc.fdm == "jsbsim" else 0.0
    return float(c), float(c)


_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True)
class Progress:
    """What a progress display is told, a few times per wall-clock second."""

    t: float                 # simulation time, s
    duration: float          # planned duration, s
    realtime_factor: float   # simulated s per wall s so far
    leader: int
    pilot_flown: bool
    suggestion: str          # "switch to 2 in 4.1 s", "switch to 2 now", "stay", ""


@dataclass(frozen=True)
class RunResult:
    """How a run ended (SciPy-like: ``success``, ``status``, ``message``) and its summary.

    Attributes
    ----------
    status : str
        "completed", "failed" (a flight failure), "interrupted" (Ctrl-C) or "error".
    exit_code : int
        0, 1 (failed or error), 130 (interrupted).
    summary : dict
        The content of summary.json.
    out_dir : Path or None
    """

    status: str
    exit_code: int
    message: str
    summary: dict[str, Any]
    out_dir: Path | None

    @property
    def success(self) -> bool:
        return self.status == "completed"


def _enu_to_geodetic(east: float, north: float, up: float,
                     origin: tuple[float, float, float]) -> tuple[float, float, float]:
    # Local tangent-plane inverse with the WGS84 radii of curvature at the origin; over the few
    # km of a mission the error is far below a metre (used by the planar backend only).
    lat0, lon0, alt0 = origin
    la = math.radians(lat0)
    s = math.sin(la)
    w = math.sqrt(1.0 - _WGS84_E2 * s * s)
    r_n = _WGS84_A / w                              # prime vertical
    r_m = _WGS84_A * (1.0 - _WGS84_E2) / w ** 3     # meridian
    lat = lat0 + math.degrees(north / (r_m + alt0))
    lon = lon0 + math.degrees(east / ((r_n + alt0) * math.cos(la)))
    return lat, lon, alt0 + up


def build_mission(sc: Scenario):
    """The scenario's :class:`cosim.mission.MissionPath` (speed, turn radius and loop
    overrides applied)."""
    from cosim.mission import MissionPath

    origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    m = sc.mission
    try:
        if m.waypoints is not None:
            return MissionPath.from_waypoints(
                [list(p) for p in m.waypoints], speed=m.speed_mps,
                turn_radius=m.turn_radius_m if m.turn_radius_m is not None else 0.0,
                loop=bool(m.loop), name=sc.name)
        f = mission_file(sc)
        if f is None:
            raise ValueError(f"no mission path {m.path!r}")
        path = MissionPath.from_file(f, origin=origin)
        override = {"speed": m.speed_mps, "turn_radius": m.turn_radius_m, "loop": m.loop}
        if any(v is not None and v != getattr(path, k) for k, v in override.items()):
            kw = {k: (getattr(path, k) if v is None else v) for k, v in override.items()}
            path = MissionPath.from_waypoints(path.waypoints, name=path.name, **kw)
    except ValueError as exc:
        raise ValueError(f"mission: {exc}") from None
    return path


def scripted_timeline(sc: Scenario) -> list[tuple[float, PilotCommand]]:
    """The scenario's pilot actions as (t, command) pairs."""
    out: list[tuple[float, PilotCommand]] = []
    for a in sc.pilot.actions:
        if isinstance(a, SelectLeaderAction):
            out.append((a.t, SelectLeader(a.vehicle)))
        elif isinstance(a, TakeManualAction):
            out.append((a.t, TakeManual()))
        elif isinstance(a, VelocityAction):
            out.append((a.t, ManualVelocity(a.east_mps, a.north_mps)))
        elif isinstance(a, HeadingSpeedAction):
            out.append((a.t, ManualHeadingSpeed(math.radians(a.heading_deg), a.speed_mps)))
        elif isinstance(a, ReleaseAction):
            out.append((a.t, Release()))
    return out


def _ratio(base_hz: float, rate: float, what: str, base: str = "the FDM rate") -> int:
    r = base_hz / rate
    n = round(r)
    if n < 1 or abs(r - n) > 1e-9 * r:
        raise ValueError(f"{what} = {rate:g} Hz must divide {base} {base_hz:g} Hz")
    return n



#: Wait, after handing an update to the advisor thread, until that thread has started it.
#: The simulation thread holds the GIL nearly all the time (JSBSim's run() does not release
#: it), and a thread that wants the GIL gets it only after CPython's switch interval (5 ms)
#: or when the holder blocks: without this wait the worker began an update only when the
#: simulation blocked on its result, a whole advisor period later, and nothing overlapped.
#: Waiting hands the GIL over at once; the worker keeps it until its first compiled
#: (nogil) part, which then runs beside the FDMs. A shorter switch interval instead makes
#: every run slower here (docs/runner.md, "Performance"). bench_runner switches it off to
#: compare.
_START_HANDSHAKE = True

#: Longest wait for the worker to start an update, s (it starts within microseconds unless
#: the machine is overloaded; the wait only moves the hand-over, never the result).
_START_TIMEOUT_S = 0.05

#: How long each side of a hand-over polls a flag, GIL released, before it sleeps on an
#: Event, s: the worker for its next update, the simulation for the worker to start one and
#: for its result. Waking a sleeping thread cost 50-200 us on this machine (a futex wake
#: and a vCPU that went idle), two or three times per advisor period and on the critical
#: path; a poll sees the flag within nanoseconds (docs/runner.md, "Performance"). The
#: polls are bounded so a real-time run, whose updates end long before they are due,
#: wastes at most a millisecond of the second core per period. (0, 0, 0): sleep at once,
#: the hand-over of a plain Event (bench_runner compares).
_POLL_S = {"next": 1e-3, "start": 0.2e-3, "result": 1e-3}


@intrinsic
def _load_acquire(typingctx, arr, idx):
    # arr[idx] as an atomic load (acquire): LLVM may not hoist it out of a polling loop, as
    # it could a plain load that nothing in the loop stores to
    sig = arr.dtype(arr, nb_types.intp)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        return builder.load_atomic(ptr, "acquire", 8)

    return sig, codegen


@intrinsic
def _store_release(typingctx, arr, idx, value):
    # arr[idx] = value as an atomic store (release): every store before it (a request, a
    # pickled reply) is visible to a process that sees the value with an acquire load, on
    # weakly ordered CPUs (ARM) too
    sig = nb_types.void(arr, nb_types.intp, arr.dtype)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        builder.store_atomic(args[2], ptr, "release", 8)

    return sig, codegen


@njit(cache=True, nogil=True)
def _flag_get(flags, i):
    """flags[i] with acquire semantics (what was published before it is visible)."""
    return _load_acquire(flags, i)


@njit(cache=True, nogil=True)
def _flag_set(flags, i, value):
    """flags[i] = value with release semantics (publishes every earlier store)."""
    _store_release(flags, i, value)


@intrinsic
def _full_fence(typingctx):
    # a sequentially consistent fence: no load after it is performed before a store before it
    def codegen(context, builder, signature, args):
        builder.fence("seq_cst")
        return context.get_dummy_value()

    return nb_types.void(), codegen


@njit(cache=True, nogil=True)
def _set_then_get(flags, set_i, value, get_i):
    """flags[set_i] = value (release), a full fence, then flags[get_i] (acquire): one side of a
    sleep/wake hand-over, where each side stores its own flag and then reads the other's.
    Without the fence a load may be performed before an earlier store to another location
    (on x86 too), both sides can miss each other's store, and the sleeper naps until its
    timeout instead of being woken: a lost wake-up."""
    _store_release(flags, set_i, value)
    _full_fence()
    return _load_acquire(flags, get_i)


@intrinsic
def _sched_yield(typingctx):
    # the C library's sched_yield(): a poll gives its core away when another thread (the
    # advisor's, on a machine with one free core) is waiting for it
    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(32), []),
                                            "sched_yield")
        return builder.call(fn, [])

    return nb_types.int32(), codegen


@njit(cache=True, nogil=True)
def _poll(flags, i, value, n_polls, set_i, set_value):
    """Store ``set_value`` in ``flags[set_i]`` (when ``set_i >= 0``), then poll until
    ``flags[i] >= value``, at most ``n_polls`` times, yielding the core between polls; True
    when seen. The GIL is released throughout, so the other thread can take it."""
    if set_i >= 0:
        flags[set_i] = set_value
    for _ in range(n_polls):
        if _load_acquire(flags, i) >= value:
            return True
        _sched_yield()
    return False


_POLLS_PER_S = None


def _polls_per_s() -> float:
    """Polls of :func:`_poll` per second on this machine (measured once per process)."""
    global _POLLS_PER_S
    if _POLLS_PER_S is None:
        flags = np.zeros(1, dtype=np.int64)
        _poll(flags, 0, 1, 10, -1, 0)
        _flag_set(flags, 0, _flag_get(flags, 0))   # loaded (or compiled) here, not mid-run
        n = 10_000
        t0 = time.perf_counter()
        _poll(flags, 0, 1, n, -1, 0)
        _POLLS_PER_S = n / max(time.perf_counter() - t0, 1e-6)
    return _POLLS_PER_S


# flags of _AdvisorThread: the sequence number of the last update the simulation has handed
# over, the worker has started, the worker has finished, and after which the worker has
# released the GIL (it is back to waiting)
_REQ, _ACK, _DONE, _IDLE = range(4)


class _Ticket:
    """An update handed to a worker; ``result()`` waits for it (each once, in the order
    submitted)."""

    __slots__ = ("_seq", "_worker")

    def __init__(self, worker: Any, seq: int):
        self._worker, self._seq = worker, seq

    def result(self) -> Any:
        return self._worker._result(self._seq)


class _AdvisorThread:
    """One worker thread running ``update`` calls one at a time, handed over by flags that
    both sides poll (:data:`_POLL_S`) and, past the poll, by Events.

    :meth:`submit` hands over an update and (with ``_START_HANDSHAKE``) waits until the
    worker has started it; the ticket's ``result()`` waits for its result (an
    :class:`_AdvisorFailure` when it raised). The simulation submits the next update before
    it collects the last one's result (the order of :class:`_AdvisorProcess`, whose child
    then goes on without waiting); here that update is handed over when the result has been
    collected, so one is in flight, and the worker's GIL hand-overs stay those measured
    (docs/runner.md, "Performance").
    """

    def __init__(self, update: Callable[..., Any]):
        self._update = update
        rate = _polls_per_s()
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
            if not _poll(flags, _REQ, seq, n_next, _IDLE, seq - 1):
                while flags[_REQ] < seq:   # cleared before the check: no wake-up is lost
                    self._req.wait()
                    self._req.clear()
            if self._stop:
                return
            job = self._job
            flags[_ACK] = seq
            self._ack.set()
            try:
                t, positions, leader, pv = job
                result = self._update(t, positions, leader, pilot_velocity=pv)
            except BaseException as exc:   # reported at publication, the thread lives on
                result = _AdvisorFailure(exc)
            self._value = result
            flags[_DONE] = seq
            self._done.set()

    def submit(self, t: float, positions: np.ndarray, leader: int,
               pilot_velocity: np.ndarray | None) -> _Ticket:
        """Hand over an update (at most two uncollected); returns its ticket."""
        job = (t, positions, leader, pilot_velocity)
        if self._collected == self._seq:
            self._hand_over(job)
            return _Ticket(self, self._seq)
        if self._deferred is not None:
            raise RuntimeError("advisor worker: more than two updates uncollected")
        self._deferred = job   # handed over once the one in flight is collected
        return _Ticket(self, self._seq + 1)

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
        elif not _poll(self._flags, _ACK, seq, self._n["start"], _REQ, seq):
            self._req.set()
            self._ack.wait(_START_TIMEOUT_S)

    def _result(self, seq: int) -> Any:
        """The result of update ``seq``, the oldest uncollected (blocks until it is there);
        then hands over the update submitted meanwhile."""
        if seq != self._collected + 1:
            raise RuntimeError(f"advisor worker: result {seq} collected out of turn")
        if not _poll(self._flags, _IDLE, seq, self._n["result"], -1, 0):
            while self._flags[_DONE] < seq:
                self._done.wait()
        result = self._value
        self._collected = seq
        if self._deferred is not None:
            job, self._deferred = self._deferred, None
            self._hand_over(job)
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
# velocity, positions) as float64 and then its flag, the reply pickled into a shared buffer
# and then its flag; each side polls (_POLL_S) and then sleeps on a pipe, re-checking the
# flag every _PROCESS_NAP_S, so a wake-up byte lost to a race costs at most that. Requests
# and replies have two slots each (update seq uses slot seq % 2): the simulation submits the
# next update before it collects the last one's reply, so the child goes on from one update
# to the next without waiting for the simulation's work in between (0.06-0.1 ms per period,
# measured: docs/runner.md, "Performance").

#: Longest wait for the child to start (interpreter, imports, compiled kernels), s.
_PROCESS_START_TIMEOUT_S = 120.0
#: A sleeping side re-checks its flag (and whether the other side is alive) this often, s.
_PROCESS_NAP_S = 0.01
#: Shared reply buffer, bytes (a Suggestion with its predictions takes about 11 kB for
#: three vehicles); a larger reply goes through a pipe.
_PROCESS_REPLY_BYTES = 1 << 20

# flags of _AdvisorProcess: the last update handed over and finished (sequence numbers; a
# negative request ends the child), the child / the simulation sleeps on its pipe, the child
# is ready, the length of the reply in slot 0 and 1 (-1: in the pipe)
_P_REQ, _P_DONE, _P_CHILD_SLEEPS, _P_MAIN_SLEEPS, _P_READY, _P_LEN = range(6)   # _P_LEN + 2
_P_HEAD = 5   # request: t, leader, has a pilot velocity, pilot velocity (2), positions (2N)


@njit(cache=True, nogil=True)
def _put_request(reqs, slot, t, leader, has_pv, pve, pvn, positions, flags, seq):
    """Write a request into ``reqs[slot]`` (t, leader, whether a pilot velocity (pve, pvn)
    follows, the positions (N, 2)), publish it (flags[_P_REQ] = seq, release) and return
    whether the child sleeps: _AdvisorProcess.submit's stores in one call."""
    req = reqs[slot]
    req[0] = t
    req[1] = leader
    req[2] = 1.0 if has_pv else 0.0
    if has_pv:
        req[3] = pve
        req[4] = pvn
    for i in range(positions.shape[0]):
        req[_P_HEAD + 2 * i] = positions[i, 0]
        req[_P_HEAD + 2 * i + 1] = positions[i, 1]
    return _set_then_get(flags, _P_REQ, seq, _P_CHILD_SLEEPS) != 0


def _auto_worker() -> str:
    """advisor.threaded = "auto": a child process when this process may start one and two or
    more cores are usable, else inline (one core: nothing would overlap; a pool's daemonic
    worker may not start children). Measured on the survey (docs/runner.md, Performance):
    process 2.15-2.18x the models alone, thread 2.22-2.23x, inline 3.48-3.52x; the process
    keeps its lead where an update's Python share grows (before the advisor's Python was cut
    the thread was 4.9-5.3x against the process's 3.4-4.1x)."""
    import multiprocessing

    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on every platform
        cores = os.cpu_count() or 1
    if cores >= 2 and not multiprocessing.current_process().daemon:
        return "process"
    return "inline"


def _start_method() -> str:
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


def _warm_advisor(advisor: Any, t: float, positions: np.ndarray, leader: int) -> None:
    """Three updates 0.1 s apart on a throwaway advisor: the first (phase 1) and the later
    ones (phase 2: the coarse costate's derivatives) load different compiled kernels, some
    tens of ms each; a single warm-up update left 50-80 ms of loading in the run's second
    update (measured)."""
    for k in range(3):
        advisor.update(t + 0.1 * k, positions.copy(), leader)


def _encode_reply(out: tuple, to_plain: Callable[[Any], tuple | None]) -> bytes:
    """The child's reply ``("ok", suggestion)`` or ``("err", exception)`` as bytes: b"M" and
    marshal's format of the suggestion's wire form ``to_plain(suggestion)``
    (cosim.advisor._to_plain) when it has one, else b"P" and a pickle."""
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
    ``from_plain`` is cosim.advisor._from_plain."""
    mv = memoryview(data)
    if mv[0] == 77:   # b"M"
        return "ok", from_plain(marshal.loads(mv[1:]))
    return pickle.loads(mv[1:])


def _advisor_process(blob, flags_raw, req_raw, reply_raw, wake_rx, wake_tx, data_tx,
                     warm, parent) -> None:
    """The child: warm up on a throwaway copy of the advisor (loads the compiled kernels),
    then run updates until the request flag goes negative or the simulation is gone."""
    import os
    import signal

    from cosim.advisor import _to_plain

    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the simulation's to handle
    flags = np.frombuffer(flags_raw, dtype=np.int64)
    reqs = np.frombuffer(req_raw, dtype=np.float64).reshape(2, -1)
    replies = np.frombuffer(reply_raw, dtype=np.uint8).reshape(2, -1)
    try:
        advisor = pickle.loads(blob)
        _warm_advisor(pickle.loads(blob), *warm)
    except Exception as exc:   # reported by every update
        advisor = _AdvisorFailure(exc)
    n_next = int(_POLL_S["next"] * _polls_per_s())
    rx, tx = wake_rx.fileno(), wake_tx.fileno()
    flags[_P_READY] = 1
    seq = 0
    try:
        while True:
            seq += 1
            if not _poll(flags, _P_REQ, seq, n_next, -1, 0):
                while 0 <= _flag_get(flags, _P_REQ) < seq:
                    if (0 <= _set_then_get(flags, _P_CHILD_SLEEPS, 1, _P_REQ) < seq
                            and not _nap(rx, _PROCESS_NAP_S)):
                        return
                    flags[_P_CHILD_SLEEPS] = 0
                    if os.getppid() != parent:   # the simulation was killed (a forked
                        return   # child holds its own copy of the wake pipe's other end)
            if _flag_get(flags, _P_REQ) < 0:
                return
            req, reply = reqs[seq % 2], replies[seq % 2]
            pv = req[3:5].copy() if req[2] != 0.0 else None
            try:
                if isinstance(advisor, _AdvisorFailure):
                    raise advisor.error
                out = ("ok", advisor.update(float(req[0]), req[_P_HEAD:].reshape(-1, 2).copy(),
                                            int(req[1]), pilot_velocity=pv))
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
            if _set_then_get(flags, _P_DONE, seq, _P_MAIN_SLEEPS):
                os.write(tx, b"!")
            if big:   # after the flag: a pipe holds far less than this, and the simulation
                # reads it only once it sees the flag (replies are read in order)
                data_tx.send_bytes(data)
    except (OSError, EOFError):   # the simulation is gone
        return


class _AdvisorProcess:
    """A child process running ``advisor``'s updates one at a time, with the interface of
    :class:`_AdvisorThread`; at most two are uncollected (the one running and the next).

    Parameters
    ----------
    advisor
        Picklable, with ``update(t, positions, leader, pilot_velocity=None)``; the child gets
        a copy in its current state, the original is never called.
    n_vehicles : int
    warm : tuple
        (t, positions (N, 2), leader) of the child's warm-up updates (_warm_advisor), on a
        throwaway copy.
    """

    def __init__(self, advisor: Any, n_vehicles: int, warm: tuple):
        import multiprocessing
        import signal

        from cosim.advisor import _from_plain

        self._rebuild = _from_plain
        try:
            blob = pickle.dumps(advisor, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:
            raise ValueError(f"advisor.threaded = 'process' needs a picklable advisor: "
                             f"{type(exc).__name__}: {exc}") from None
        ctx = multiprocessing.get_context(_start_method())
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
        _put_request(np.zeros((1, _P_HEAD + 2 * n_vehicles)), 0, 0.0, 1, True, 0.0, 0.0,
                     np.zeros((n_vehicles, 2)), np.zeros(8, dtype=np.int64), 0)
        _set_then_get(np.zeros(8, dtype=np.int64), 0, 1, 1)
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
        self._n_result = int(_POLL_S["result"] * _polls_per_s())
        self._seq = 0
        self._collected = 0
        self._dead: Exception | None = None

    def wait_ready(self, timeout: float = _PROCESS_START_TIMEOUT_S) -> None:
        """Wait until the child has warmed up (or has failed to start: every update then
        fails, and says why)."""
        t_end = time.perf_counter() + timeout
        while not self._flags[_P_READY]:
            if not self._proc.is_alive() or time.perf_counter() > t_end:
                self._gone()
                return
            time.sleep(1e-3)

    def _gone(self) -> None:
        if self._proc.is_alive():   # too slow to start: it would answer out of turn
            self._proc.terminate()
            self._proc.join(1.0)
        self._dead = RuntimeError(f"advisor process gone (exit code {self._proc.exitcode})")

    def submit(self, t: float, positions: np.ndarray, leader: int,
               pilot_velocity: np.ndarray | None) -> _Ticket:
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
                        positions, self._flags, seq) and self._dead is None:
            self._write_wake()
        return _Ticket(self, seq)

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
        if self._dead is None and not _poll(flags, _P_DONE, seq, self._n_result, -1, 0):
            while _flag_get(flags, _P_DONE) < seq:
                if _set_then_get(flags, _P_MAIN_SLEEPS, 1, _P_DONE) < seq and (
                        not _nap(self._m_rx.fileno(), _PROCESS_NAP_S)
                        or not self._proc.is_alive()):
                    if _flag_get(flags, _P_DONE) < seq:
                        self._gone()
                        break
                flags[_P_MAIN_SLEEPS] = 0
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
        for end in (self._c_tx, self._m_rx, self._d_rx):
            end.close()


# ------------------------------------------------------------------------------------------
# Compiled per-tick work. At every guidance tick the runner's own Python used to cost about
# half of the aircraft's JSBSim time (docs/runner.md, "Performance"), mostly in many small
# calls whose code and data the 18 JSBSim steps between two ticks evict from the caches. These
# kernels do the same arithmetic in the same order as the Python they replace, so runs are
# bit-identical (tests/aircraft/test_guidance_unit.py compares them with cosim.guidance).

#: Guidance ticks whose path point p(t) the loop evaluates in one call.
_PATH_BLOCK = 256

_TWO_PI = 2.0 * math.pi
_HUGE = 134217729.0   # 2**27 + 1, Veltkamp's splitter


@njit(cache=True, nogil=True, inline="always")
def _dl_mul(x, y):
    # x * y = hi + lo exactly (Dekker's product, no fma needed)
    hi = x * y
    c = _HUGE * x
    xh = c - (c - x)
    xl = x - xh
    c = _HUGE * y
    yh = c - (c - y)
    yl = y - yh
    return hi, ((xh * yh - hi) + xh * yl + xl * yh) + xl * yl


@njit(cache=True, nogil=True)
def _hypot(a, b):
    """CPython 3.11's math.hypot(a, b) bit for bit (its vector_norm: lossless scaling and
    squaring, one correction step); numba's hypot (the C library's) differs in the last bit
    for about 1 in 500 arguments, and guidance feeds back into the flight."""
    x = abs(a)
    y = abs(b)
    mx = max(x, y)
    if mx == math.inf:
        return mx
    if x != x or y != y:
        return math.nan
    if mx == 0.0:
        return mx
    e = math.frexp(mx)[1]
    if e < -1021:
        return math.hypot(a, b)   # subnormal arguments: never a velocity or a distance
    scale = math.ldexp(1.0, -e)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    for v in (x * scale, y * scale):
        phi, plo = _dl_mul(v, v)
        s = csum + phi
        frac2 += phi - (s - csum)
        csum = s
        frac1 += plo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    phi, plo = _dl_mul(-h, h)
    s = csum + phi
    frac2 += phi - (s - csum)
    csum = s
    frac1 += plo
    h += (csum - 1.0 + (frac1 + frac2)) / (2.0 * h)
    return h / scale


@njit(cache=True, nogil=True, inline="always")
def _wrap_pi(a):
    # math.remainder(a, 2 pi) (exact), as cosim.guidance._wrap_pi
    ax = abs(a)
    m = np.fmod(ax, _TWO_PI)
    c = _TWO_PI - m
    if m < c:
        r = m
    elif m > c:
        r = -c
    else:
        r = m - 2.0 * np.fmod(0.5 * (ax - m), _TWO_PI)
    return math.copysign(1.0, a) * r


@njit(cache=True, nogil=True)
def _cost_and_spacing(pos, pe, pn, k):
    """L = 1/2 ||centroid - p||^2 (m^2), and the mean and max over vehicles of
    |distance to the nearest neighbour - k| (m); ``pos`` (N, 2) m."""
    n = pos.shape[0]
    ce = 0.0
    cn = 0.0
    for i in range(n):
        ce += pos[i, 0]
        cn += pos[i, 1]
    ce /= n
    cn /= n
    # x * x is the correctly rounded square; Python's x ** 2 (the C library's pow) is one
    # bit off for about 1 in 1300 arguments, so cost_m2 differs from the Python version there
    cost = 0.5 * ((ce - pe) * (ce - pe) + (cn - pn) * (cn - pn))
    dmin = np.full(n, np.inf)
    for i in range(n):   # each pair once
        for j in range(i + 1, n):
            d = _hypot(pos[i, 0] - pos[j, 0], pos[i, 1] - pos[j, 1])
            if d < dmin[i]:
                dmin[i] = d
            if d < dmin[j]:
                dmin[j] = d
    total = 0.0
    worst = abs(dmin[0] - k)
    for i in range(n):
        err = abs(dmin[i] - k)
        total += err
        if err > worst:
            worst = err
    return cost, total / n, worst


#: Columns of _guide_fleet's ``cfg`` (one row per vehicle, from its GuidanceConfig).
_CFG_FIELDS = ("v_min", "v_max", "v_small", "behind_rad", "latch_rad", "max_lead_rad",
               "slow_down_speed", "wind_compensation")
#: Columns of the state array ``st`` of _JsbsimTruth (from AircraftState).
_ST_FIELDS = ("east_m", "north_m", "ve_mps", "vn_mps", "heading_rad", "airspeed_mps")
#: VehicleSample's fields from east_m to airspeed_mps, as AircraftState names them.
_SAMPLE_FIELDS = ("east_m", "north_m", "up_m", "lat_deg", "lon_deg", "alt_msl_m", "ve_mps",
                  "vn_mps", "vu_mps", "roll_rad", "pitch_rad", "heading_rad", "airspeed_mps")
_new_tuple = tuple.__new__
_F64 = np.dtype(np.float64)


@njit(cache=True, nogil=True)
def _planar_columns(full, lead_s, st, lp):
    """st (N, 6) per _ST_FIELDS from cosim.aircraft.UAVFleet.read's ``full`` (columns
    FLEET_FIELDS: t, east, north, up, lat, lon, alt_msl, alt, ve, vn, ...), and the law's
    positions ``lead_s`` ahead, lp (2N,) = (east + lead_s ve, north + lead_s vn) per vehicle."""
    for i in range(full.shape[0]):
        st[i, 0] = full[i, 1]
        st[i, 1] = full[i, 2]
        st[i, 2] = full[i, 8]
        st[i, 3] = full[i, 9]
        st[i, 4] = full[i, 13]
        st[i, 5] = full[i, 14]
        lp[2 * i] = full[i, 1] + lead_s * full[i, 8]
        lp[2 * i + 1] = full[i, 2] + lead_s * full[i, 9]


@njit(cache=True, nogil=True)
def _log_row(full, cols, ve_at, vn_at, sp, ticks, vehicles, row, t, leader, flown, cost, pe,
             pn):
    """Row ``row`` of a cosim.sinks.TelemetryLog (its arrays ``ticks``, ``vehicles``) from
    the fleet's read ``full``: per vehicle the columns ``cols`` of it (VehicleSample's fields
    up to airspeed), the ground speed math.hypot(ve, vn) of its columns ``ve_at``, ``vn_at``
    (as UAVFleet.state computes it), then the setpoints ``sp`` (N, 3) heading, airspeed,
    altitude: the numbers of _JsbsimTruth.samples."""
    tk = ticks[row]
    tk[0] = t
    tk[1] = leader
    tk[2] = flown
    tk[3] = cost
    tk[4] = pe
    tk[5] = pn
    m = cols.shape[0]
    for i in range(full.shape[0]):
        v = vehicles[row, i]
        for j in range(m):
            v[j] = full[i, cols[j]]
        v[m] = _hypot(full[i, ve_at], full[i, vn_at])
        v[m + 1] = sp[i, 0]
        v[m + 2] = sp[i, 1]
        v[m + 3] = sp[i, 2]


@njit(cache=True, nogil=True)
def _guide_fleet(st, vel, leader0, governor, v_min_l, v_max_l, k, ff, cfg, layers, has_hint,
                 hint, held, turn, out):
    """One guidance tick for all N vehicles, in place: the leader's speed governor
    (cosim.guidance.wait_for_followers, when ``governor``), the followers' feed-forward
    ``ff`` times the leader's ground velocity, then
    cosim.guidance.Guidance.command for every vehicle, with ``hint`` as the heading hint
    when ``has_hint``.

    st (N, 6) per _ST_FIELDS; vel (N, 2) m/s, the law's commands (modified); cfg (N, 8) per
    _CFG_FIELDS; layers (N,) m; held (N,) held headings (NaN: none) and turn (N,) latched
    turn signs, the guidance state (updated); out (N, 3) heading, airspeed, altitude
    setpoints. Returns False, with nothing changed, when a command or altitude is not a
    finite number (or the altitude not positive, or the hint not finite): Guidance.command
    raises then.
    """
    n = st.shape[0]
    if governor:
        ve = vel[leader0, 0]
        vn = vel[leader0, 1]
        speed = _hypot(ve, vn)
        if speed > v_min_l:
            ue = ve / speed
            un = vn / speed
            el = st[leader0, 0]
            nl = st[leader0, 1]
            behind = -math.inf
            for i in range(n):
                if i != leader0:
                    b = -((st[i, 0] - el) * ue + (st[i, 1] - nl) * un)
                    if b > behind:
                        behind = b
            cap = max(v_min_l, v_max_l - WAIT_GAIN * max(0.0, behind - WAIT_SLACK * k))
            if speed > cap:
                vel[leader0, 0] = ve * cap / speed
                vel[leader0, 1] = vn * cap / speed
    if ff != 0.0:
        fe = ff * st[leader0, 2]
        fn = ff * st[leader0, 3]
        for i in range(n):
            if i != leader0:
                vel[i, 0] += fe
                vel[i, 1] += fn
    if has_hint and hint - hint != 0.0:
        return False
    for i in range(n):
        alt = layers[i]
        if not (vel[i, 0] - vel[i, 0] == 0.0 and vel[i, 1] - vel[i, 1] == 0.0 and alt > 0.0
                and alt - alt == 0.0):
            return False
    for i in range(n):
        c_vmin = cfg[i, 0]
        c_vmax = cfg[i, 1]
        c_small = cfg[i, 2]
        c_behind = cfg[i, 3]
        c_latch = cfg[i, 4]
        c_lead = cfg[i, 5]
        c_slow = cfg[i, 6]
        ve = vel[i, 0]
        vn = vel[i, 1]
        psi = st[i, 4]
        if cfg[i, 7] != 0.0:
            we = st[i, 2] - st[i, 5] * math.sin(psi)
            wn = st[i, 3] - st[i, 5] * math.cos(psi)
            ae = ve - we
            an = vn - wn
        else:
            ae = ve
            an = vn
        speed = _hypot(ae, an)
        if has_hint:
            hold = hint
        elif held[i] == held[i]:
            hold = held[i]
        else:
            hold = psi
        small = c_small
        if speed >= small and c_slow > small:
            direction = math.atan2(ae, an)
            if abs(_wrap_pi(direction - psi)) > c_behind:
                small = c_slow
        if speed < small:
            target = hold
            heading_held = True
        else:
            direction = math.atan2(ae, an)
            w = min(1.0, speed / small - 1.0)
            target = hold + w * _wrap_pi(direction - hold)
            heading_held = False
            if w >= 1.0:
                held[i] = direction % _TWO_PI
        err = _wrap_pi(target - psi)
        if abs(err) > c_latch and turn[i] != 0.0:
            if math.copysign(1.0, err) != turn[i]:
                err += turn[i] * _TWO_PI
        elif abs(err) > c_behind:
            turn[i] = math.copysign(1.0, err)
        else:
            turn[i] = 0.0
        turning_back = abs(err) > c_behind
        lead = max(-c_lead, min(c_lead, err))
        heading_sp = (psi + lead) if turning_back else target
        if turning_back or heading_held or speed <= c_vmin:
            airspeed = c_vmin
        elif speed > c_vmax:
            airspeed = c_vmax
        else:
            airspeed = speed
        out[i, 0] = heading_sp % _TWO_PI
        out[i, 1] = airspeed
        out[i, 2] = layers[i]
    return True


#: The formation law's right-hand side in _guidance_tick: a placeholder that _tick_kernel
#: binds to cosim.formation.formation_rhs or formation_rhs_sat.
_RHS = None


def _guidance_tick(full, lead_s, st, lp, pe, pn, k, guiding, mode, t_law, data, law_out,
                   leader0, governor, ff, cfg, layers, held, turn, out):
    """A JSBSim run's guidance tick in one compiled call (a template: _tick_kernel compiles
    it with _RHS bound): the planar columns of the fleet's read ``full`` (_planar_columns),
    the cost and spacing of the positions against the path point (pe, pn) and spacing ``k``
    (_cost_and_spacing), then, when ``guiding``, the formation law in mode ``mode`` at the
    positions ``lead_s`` ahead and time ``t_law`` (data: the law's FormationModel.data;
    law_out (2N,): its commands, modified by the guidance) and _guide_fleet, the leader's
    heading as the hint. Returns (ok, cost, spacing mean, spacing max); ok False as
    _guide_fleet's."""
    _planar_columns(full, lead_s, st, lp)
    cost, nn_mean, nn_max = _cost_and_spacing(st[:, :2], pe, pn, k)
    ok = True
    if guiding:
        _RHS(mode, lp, t_law, data, law_out)
        ok = _guide_fleet(st, law_out.reshape(st.shape[0], 2), leader0, governor,
                          cfg[leader0, 0], cfg[leader0, 1], k, ff, cfg, layers, True,
                          st[leader0, 4], held, turn, out)
    return ok, cost, nn_mean, nn_max


@cache
def _tick_kernel(rhs):
    """_guidance_tick compiled with ``rhs`` as _RHS (cache=True). Numba's cache follows only
    the file of the function it compiles, so the copy's name carries a digest of the source
    stamps of the other files it takes code or constants from (cosim.timing._engine's way):
    an edit of the law or of cosim.guidance recompiles it."""
    from cosim.guidance import wait_for_followers
    from cosim.timing._engine import _copy, _stamp, _stamp_deep

    # _guide_fleet compiles cosim.guidance's WAIT_GAIN and WAIT_SLACK in: that file's stamp
    tag = hashlib.sha256(repr((_stamp_deep(rhs), _stamp(_guidance_tick),
                               _stamp(wait_for_followers))).encode())
    g = dict(globals())
    g["_RHS"] = rhs
    return njit(cache=True, nogil=True)(
        _copy(_guidance_tick, g, f"_guidance_tick_{tag.hexdigest()[:16]}"))

# ------------------------------------------------------------------------------------------
# Truth backends: both give planar positions and full vehicle samples on the runner's clock


class _PlanarTruth:
    """The paper's planar model as truth (cosim.formation.PlanarFleet), stepped at the
    guidance rate; aircraft attitude is not modelled (roll and pitch are 0)."""

    name = "planar"

    def __init__(self, sc: Scenario, params, path, dt_guidance: float):
        from cosim.formation import PlanarFleet

        pos0 = np.array([[a.east_m, a.north_m] for a in sorted(sc.aircraft, key=lambda a: a.id)])
        self._fleet = PlanarFleet(params, path, pos0)
        self._dt = dt_guidance
        self._vel = np.zeros_like(pos0)
        for i, a in enumerate(sorted(sc.aircraft, key=lambda a: a.id)):
            h = math.radians(a.heading_deg)
            self._vel[i] = (a.airspeed_mps * math.sin(h), a.airspeed_mps * math.cos(h))
        self._layers = [a.altitude_m for a in sorted(sc.aircraft, key=lambda a: a.id)]
        self._origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
        self._k = float(sc.formation.k)

    lead_s = 0.0   # the planar model has no lag to compensate

    def positions(self) -> np.ndarray:
        return np.array(self._fleet.positions, dtype=np.float64).reshape(-1, 2)

    def tick(self, t: float, law: _FormationLaw, leader: int, pilot_velocity,
             pe: float, pn: float, guiding: bool = True) -> tuple[float, float, float]:
        """As _JsbsimTruth.tick: the cost and spacing error at ``t``, then, when ``guiding``,
        one guidance period of the planar model under its own formation law (``law`` is
        not used)."""
        before = self.positions()
        out = _cost_and_spacing(before, pe, pn, self._k)
        if guiding:
            self._fleet.step(self._dt, leader, pilot_velocity=pilot_velocity)
            self._vel = (self.positions() - before) / self._dt
        return out

    def step_fdm(self, n: int) -> None:
        pass  # the planar model advances in tick()

    def failures(self) -> list:
        return []

    def terminated(self) -> bool:
        return False

    def log(self, log, snapshot: Callable[[], Snapshot], t: float, leader: int,
            pilot_flown: bool, cost: float, pe: float, pn: float) -> None:
        """Append the tick's Snapshot, ``snapshot()``, to ``log`` (cosim.sinks.TelemetryLog)."""
        log.append(snapshot())

    def samples(self, roles: Sequence[str]) -> tuple[VehicleSample, ...]:
        pos = self.positions()
        out = []
        for i in range(pos.shape[0]):
            ve, vn = float(self._vel[i, 0]), float(self._vel[i, 1])
            lat, lon, alt = _enu_to_geodetic(pos[i, 0], pos[i, 1], self._layers[i], self._origin)
            speed = math.hypot(ve, vn)
            out.append(VehicleSample(
                id=i + 1, role=roles[i], east_m=float(pos[i, 0]), north_m=float(pos[i, 1]),
                up_m=self._layers[i], lat_deg=lat, lon_deg=lon, alt_m=alt, ve_mps=ve,
                vn_mps=vn, vu_mps=0.0, roll_rad=0.0, pitch_rad=0.0,
                heading_rad=math.atan2(ve, vn) % (2 * math.pi), airspeed_mps=speed,
                groundspeed_mps=speed, cmd_heading_rad=math.nan, cmd_airspeed_mps=math.nan,
                cmd_altitude_m=math.nan))
        return tuple(out)


class _JsbsimTruth:
    """JSBSim aircraft (cosim.aircraft.UAV) flown by cosim.guidance from the formation law."""

    name = "jsbsim"

    def __init__(self, sc: Scenario, fdm_hz: float, feed_forward: float):
        from cosim.aircraft import (
            FLEET_FIELDS,
            MOTION_FIELDS,
            UAV,
            AirStart,
            Atmosphere,
            GeoOrigin,
            UAVFleet,
        )
        from cosim.guidance import (
            DEFAULT_LEAD_S,
            Guidance,
            GuidanceConfig,
        )

        origin = GeoOrigin(sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
        w = sc.wind
        self._uavs = []
        self._guidance = []
        # A follower a little ahead of its slot slows down instead of flying a loop
        # (cosim.guidance.GuidanceConfig.slow_down_speed; measured in docs/runner.md).
        self.slow_down_speed = _SLOW_DOWN_SPEED
        #: Share c of the leader's ground velocity added to every follower's command.
        self.feed_forward_gain = float(feed_forward)
        self._layers = []
        self._cmd = []
        for a in sorted(sc.aircraft, key=lambda a: a.id):
            atmosphere = Atmosphere(
                wind_east_mps=w.east_mps, wind_north_mps=w.north_mps,
                turbulence=w.turbulence,
                seed=int(sc.seed + (a.id if w.per_vehicle else 0)) % 2**32)
            start = AirStart(east_m=a.east_m, north_m=a.north_m, alt_m=a.altitude_m,
                             heading_rad=math.radians(a.heading_deg),
                             airspeed_mps=a.airspeed_mps)
            try:
                self._uavs.append(UAV(a.id, a.model, origin=origin, start=start,
                                      fdm_rate_hz=fdm_hz, atmosphere=atmosphere))
            except ValueError as exc:  # name the scenario keys, not the library's arguments
                raise ValueError(f"aircraft.{a.id - 1} (with rates.fdm_hz = {fdm_hz:g}, "
                                 f"[wind]): {exc}") from None
            self._guidance.append(Guidance(GuidanceConfig(
                model=a.model, slow_down_speed=self.slow_down_speed)))
            self._layers.append(a.altitude_m)
            self._cmd.append((math.radians(a.heading_deg), a.airspeed_mps, a.altitude_m))
        #: The slowest aircraft's top airspeed, m/s (its guidance's v_max).
        self.v_max = min(g.config.v_max for g in self._guidance)
        #: Lag compensation: the law sees the team this far ahead, s (cosim.guidance).
        self.lead_s = DEFAULT_LEAD_S
        self._k = float(sc.formation.k)
        # The compiled guidance tick (_guide_fleet) works on arrays: the guidance
        # parameters, the layers, and the guidance state of every vehicle (held heading,
        # NaN while none, and latched turn sign), as cosim.guidance.Guidance keeps them.
        self._cfg = np.array([[float(getattr(g.config, f)) for f in _CFG_FIELDS]
                              for g in self._guidance])
        self._layers_a = np.array(self._layers, dtype=np.float64)
        self._held = np.full(len(self._uavs), np.nan)
        self._turn = np.zeros(len(self._uavs))
        self._sp = np.array(self._cmd, dtype=np.float64)   # setpoints before the first tick
        self._fleet = UAVFleet(self._uavs)
        # samples() converts only the motion columns of the fleet's rows to Python floats
        m0 = FLEET_FIELDS.index(MOTION_FIELDS[0])
        self._motion = slice(m0, m0 + len(MOTION_FIELDS))
        self._sample_cols = itemgetter(*(MOTION_FIELDS.index(f) for f in _SAMPLE_FIELDS))
        self._log_cols = np.array([FLEET_FIELDS.index(f) for f in _SAMPLE_FIELDS])
        self._ve_at, self._vn_at = FLEET_FIELDS.index("ve_mps"), FLEET_FIELDS.index("vn_mps")
        self._st = np.empty((len(self._uavs), len(_ST_FIELDS)))
        self._lp = np.empty(2 * len(self._uavs))
        self.refresh()
        _planar_columns(self._full, self.lead_s, self._st, self._lp)   # positions() at 0

    def positions(self) -> np.ndarray:
        """Planar positions (N, 2) m as of the last :meth:`tick` (a copy)."""
        return self._st[:, :2].copy()

    def law_positions(self) -> np.ndarray:
        """Where the last :meth:`tick` evaluated the formation law, (2N,) m: the positions
        ``lead_s`` ahead (cosim.guidance.lead_positions, flattened); the truth's own buffer,
        overwritten by the next tick."""
        return self._lp

    def tick(self, t: float, law: _FormationLaw, leader: int, pilot_velocity,
             pe: float, pn: float, guiding: bool = True) -> tuple[float, float, float]:
        """The guidance tick at ``t`` on the last :meth:`refresh`, in one compiled call
        (_guidance_tick): the planar positions; the cost L against the path point (pe, pn)
        and the spacing error against k; when ``guiding``, the formation ``law`` at the
        positions ``lead_s`` ahead (time ``t + lead_s``, ``leader`` 1..N, pilot-flown at
        ``pilot_velocity`` when given), an autonomous leader's speed governor
        (cosim.guidance.wait_for_followers), the followers' feed-forward
        (``feed_forward_gain`` times the leader's ground velocity), each vehicle's guidance
        (cosim.guidance.Guidance, the leader's heading as the hint: a follower near its
        equilibrium gets a tiny, directionless command and then holds it rather than its
        own last heading) and its autopilot setpoints. Returns (cost m^2, mean and max
        spacing error m), as _cost_and_spacing."""
        lead = leader - 1
        mode = law.mode(leader, pilot_velocity) if guiding else 0
        ok, cost, nn_mean, nn_max = _tick_kernel(law.rhs)(
            self._full, self.lead_s, self._st, self._lp, pe, pn, self._k, guiding, mode,
            t + self.lead_s, law.data, law.out, lead, pilot_velocity is None,
            self.feed_forward_gain, self._cfg, self._layers_a, self._held, self._turn,
            self._sp)
        if not ok:  # a non-finite command: the Python guidance says which, and raises
            vel = law.out.reshape(-1, 2)
            hint = float(self._st[lead, 4])
            for i, g in enumerate(self._guidance):
                g.command(vel[i], self._states[i], self._layers[i], heading_hint_rad=hint)
            raise RuntimeError("compiled guidance refused a command that Guidance accepts")
        if guiding:
            self._cmd = cmd = self._sp.tolist()   # per vehicle: heading, airspeed, altitude
            for uav, sp in zip(self._uavs, cmd):
                uav.set_setpoints(sp[0], sp[2], sp[1])
        return cost, nn_mean, nn_max

    def warm(self, law: _FormationLaw, leader: int) -> None:
        """Load the guidance tick's and the telemetry log's compiled kernels (calls on copies
        of the truth's and the law's state: nothing of the flight changes), so the run's
        first tick does not."""
        _tick_kernel(law.rhs)(
            self._full.copy(), self.lead_s, self._st.copy(), self._lp.copy(), 0.0, 0.0,
            self._k, True, leader - 1, 0.0, law.data.copy(), law.out.copy(), leader - 1, True,
            self.feed_forward_gain, self._cfg, self._layers_a, self._held.copy(),
            self._turn.copy(), self._sp.copy())
        scratch = TelemetryLog(1.0, range(1, len(self._uavs) + 1), capacity=1)
        _log_row(self._full, self._log_cols, self._ve_at, self._vn_at, self._sp,
                 scratch._ticks, scratch._vehicles, 0, 0.0, leader, False, 0.0, 0.0, 0.0)

    def step_fdm(self, n: int) -> None:
        # Vehicle by vehicle, n steps each: between two guidance ticks the aircraft do not
        # interact (their setpoints are held, each JSBSim instance has its own atmosphere and
        # random generator), so the order leaves every result the same, bit for bit (tested),
        # and each instance's working set stays in the caches for its n steps: 10-13 % faster
        # than one step of each in turn (measured; docs/runner.md, "Performance").
        for u in self._uavs:
            step = u.step
            for _ in range(n):
                step()

    def refresh(self, sample: bool = True) -> None:
        """Read every aircraft (cosim.aircraft.UAVFleet: one compiled conversion) for the
        next :meth:`tick`: its motion when this tick's outputs take samples (``sample``),
        else only its track (7 of the 20 properties of a full state: what guidance uses).
        :meth:`samples` and the full AircraftState records (:attr:`_states`) read what they
        need on top, at the same instant."""
        self._full = self._fleet.read("motion" if sample else "track")
        self._states_cache = None

    def _read_motion(self) -> None:
        # the motion columns too when refresh() read only the track: the same instant,
        # nothing has stepped since
        if self._fleet.part == "track":
            self._fleet.read("motion")

    @property
    def _states(self) -> list:
        if self._states_cache is None:
            self._fleet.read()   # the same instant: nothing has stepped since refresh()
            self._states_cache = [self._fleet.state(i) for i in range(len(self._uavs))]
        return self._states_cache

    def terminated(self) -> bool:
        for u in self._uavs:
            if u.terminated is not None:
                return True
        return False

    def failures(self) -> list:
        # UAV.failures() returns only the failures since its previous call
        out = []
        for u in self._uavs:
            out.extend(u.failures())
        return out

    def log(self, log, snapshot: Callable[[], Snapshot], t: float, leader: int,
            pilot_flown: bool, cost: float, pe: float, pn: float) -> None:
        """Append the tick's Snapshot to ``log`` (cosim.sinks.TelemetryLog) without building
        it (``snapshot`` is not called): one compiled call, _log_row."""
        self._read_motion()
        row = log._free_row()
        _log_row(self._full, self._log_cols, self._ve_at, self._vn_at, self._sp, log._ticks,
                 log._vehicles, row, t, leader, pilot_flown, cost, pe, pn)
        log._n = row + 1

    def samples(self, roles: Sequence[str]) -> tuple[VehicleSample, ...]:
        # Straight from the last read's rows (no AircraftState in between): VehicleSample's
        # fields up to airspeed are the row's _SAMPLE_FIELDS, then the ground speed as
        # UAVFleet.state computes it, then the setpoints.
        self._read_motion()
        out = []
        pick = self._sample_cols
        for i, row in enumerate(self._full[:, self._motion].tolist()):
            s = pick(row)
            out.append(_new_tuple(VehicleSample, (i + 1, roles[i], *s, math.hypot(s[6], s[7]),
                                                  *self._cmd[i])))
        return tuple(out)


class _FormationLaw:
    """``cosim.formation.formation_velocity`` with its FormationModel built once: the runner
    evaluates the law at every guidance tick, where building the model (a copy of the path
    data) and its argument checks cost more than the compiled law itself."""

    def __init__(self, params, path, n: int):
        from cosim.formation import FormationModel, formation_rhs, formation_rhs_sat

        self._model = FormationModel(params, path, n)
        #: The compiled law (formation_rhs, or formation_rhs_sat with a speed limit), its
        #: model's data, and its output buffer (2N,): what a compiled caller passes it.
        self.rhs = formation_rhs if params.speed_limit is None else formation_rhs_sat
        self.data = self._model.data
        self.out = np.empty(2 * n)
        self._n = n
        self._vel = self.out.reshape(n, 2)   # a view: what __call__ returns
        self._pilot = None

    def mode(self, leader: int, pilot_velocity: np.ndarray | None = None) -> int:
        """The law's mode for ``leader`` 1..N, pilot-flown at ``pilot_velocity`` (2,) m/s when
        given; sets that velocity in :attr:`data`."""
        if pilot_velocity is not None or self._pilot is not None:
            self._model.set_pilot_velocity(pilot_velocity)
            self._pilot = pilot_velocity
        return leader - 1 + (self._n if pilot_velocity is not None else 0)

    def __call__(self, positions: np.ndarray, t: float, leader: int,
                 pilot_velocity: np.ndarray | None = None) -> np.ndarray:
        """Commanded velocities (N, 2) m/s at ``positions`` (N, 2) or (2N,) m and time ``t``
        s; ``leader`` is 1..N, pilot-flown at ``pilot_velocity`` (2,) m/s when given. The
        result is the law's own buffer, overwritten by the next call. (A run's guidance tick
        calls the compiled law itself, :attr:`rhs` in :meth:`mode`; this is its callable
        form, which the tests check the tick against.)"""
        x = positions
        if x.ndim != 1 or x.dtype is not _F64:
            x = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1)
        self.rhs(self.mode(leader, pilot_velocity), x, float(t), self.data, self.out)
        return self._vel


# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _AdvisorFailure:
    error: Exception


@dataclass
class _Stats:
    cost_integral: float = 0.0
    cost_max: float = 0.0
    spacing_sum: float = 0.0
    spacing_max: float = 0.0
    spacing_n: int = 0
    leader_changes: int = 0
    manual_takes: int = 0
    compute: list[float] = field(default_factory=list)
    episodes: list[dict] = field(default_factory=list)   # "switch now" suggestions
    changes: list[tuple[float, int, str]] = field(default_factory=list)
    timing: dict[str, float] = field(default_factory=lambda: {
        "fdm_s": 0.0, "guidance_s": 0.0, "advisor_main_thread_s": 0.0, "outputs_s": 0.0})
    behind_s: float = 0.0
    failures: list[dict] = field(default_factory=list)
    advisor_errors: list[str] = field(default_factory=list)


def _num(x: Any) -> float:
    return math.nan if x is None else float(x)


def _suggestion_text(s: Any) -> str:
    if s is None:
        return ""
    best = getattr(s, "best", None)
    if best is None:
        return "stay"
    if getattr(s, "switch_now", False):
        return f"switch to {best} now"
    return f"switch to {best} in {_num(getattr(s, 'switch_in', None)):.1f} s"


class CoSimulation:
    """A built co-simulation; call :meth:`run` once. Build with :func:`build`."""

    def __init__(self, sc: Scenario, *, out_dir: Path | None, sinks: Sequence[Any],
                 realtime: bool, pilot_commands: Sequence[tuple[float, PilotCommand]] | None,
                 progress: Callable[[Progress], None] | None):
        from cosim.formation import FormationParams

        self.scenario = sc
        self.out_dir = out_dir
        self.realtime = bool(realtime)
        self.fdm_hz = float(sc.rates.fdm_hz)
        self.dt = 1.0 / self.fdm_hz
        self.n_guid = _ratio(self.fdm_hz, sc.rates.guidance_hz, "rates.guidance_hz")
        self.n_adv = _ratio(self.fdm_hz, sc.rates.advisor_hz, "rates.advisor_hz")
        self.n_out = _ratio(self.fdm_hz, sc.rates.output_hz, "rates.output_hz")
        # Sinks read guidance-rate state, so their rates divide the guidance rate; the loop
        # then runs at guidance ticks and steps the FDMs in a tight inner loop between them.
        g_hz = float(sc.rates.guidance_hz)
        self._out_periods = sorted({self.n_out} | {
            self.n_guid * _ratio(g_hz, float(s.rate_hz), f"{type(s).__name__}.rate_hz",
                                 "the guidance rate")
            for s in sinks})
        self.error: BaseException | None = None  # the exception of an "error" ending
        # duration rounded to whole guidance periods
        self.n_ticks = round(sc.duration * g_hz) * self.n_guid
        self.n_vehicles = sc.n_vehicles
        self.path = build_mission(sc)
        # The leader feed-forward of the truth and of the advisor's model (feed_forward_of)
        c_truth, c_advisor = feed_forward_of(sc)
        self.params = FormationParams(k=sc.formation.k, k_p=sc.formation.k_p,
                                      k_c=sc.formation.k_c,
                                      speed_limit=sc.formation.speed_limit_mps,
                                      feed_forward=c_truth)
        # The JSBSim followers get c times the leader's measured ground velocity
        # (in _JsbsimTruth.tick), so the law they are commanded from has none of its own.
        self._law = _FormationLaw(replace(self.params, feed_forward=0.0), self.path,
                                  self.n_vehicles)
        self.sinks = list(sinks)
        self.queue = PilotQueue()
        replay = pilot_commands is not None
        # In a replay the recorded commands are the only pilot: the scenario's timeline and
        # advice policy already produced them.
        timeline = list(pilot_commands) if replay else scripted_timeline(sc)
        self.script = ScriptedPilot(timeline)
        self.advice_pilot = (AdviceFollowingPilot(sc.pilot.advice.reaction_delay_s)
                             if (sc.pilot.advice is not None and not replay) else None)
        self.progress = progress
        self.leader = sc.formation.initial_leader
        self.pilot_flown = False
        self.pilot_velocity = np.zeros(2)
        self.advisor = None
        if sc.advisor.enabled:
            from cosim.advisor import Advisor, AdvisorConfig

            a = sc.advisor
            try:
                # predicted trajectories only for a sink that draws them (Rerun): they
                # cost about 0.1 ms per update (sampling, and pickling in a child process)
                preds = any(getattr(s, "uses_predictions", False) for s in sinks)
                cfg = AdvisorConfig(window=a.window_s, step=a.step_s, rate=sc.rates.advisor_hz,
                                    threshold=a.merit_threshold, hysteresis=a.hysteresis,
                                    max_switches=a.switches, min_window=a.min_window_s,
                                    far_step=a.far_step_s, near=a.near_s,
                                    prediction_step=AdvisorConfig.prediction_step if preds
                                    else None)
            except ValueError as exc:
                raise ValueError(f"advisor: {exc}") from None
        self.info = RunInfo(
            name=sc.name, out_dir=out_dir, vehicle_ids=tuple(range(1, self.n_vehicles + 1)),
            origin_lat_deg=sc.origin.lat_deg, origin_lon_deg=sc.origin.lon_deg,
            origin_alt_m=sc.origin.alt_m, path=self.path, spacing_m=sc.formation.k,
            duration_s=sc.duration, fdm=sc.fdm, realtime=self.realtime,
            altitude_layers_m={a.id: a.altitude_m for a in sc.aircraft},
            areas_of_interest=tuple(tuple(ar.vertices) for ar in sc.areas_of_interest),
            scenario=sc)
        if sc.fdm == "planar":
            self.truth: Any = _PlanarTruth(sc, self.params, self.path,
                                           self.n_guid / self.fdm_hz)
        else:
            self.truth = _JsbsimTruth(sc, self.fdm_hz, self.params.feed_forward)
        #: The advisor's model: the truth's law with the advisor's feed-forward; on JSBSim
        #: with a feed-forward and without a scenario speed limit, saturated at the
        #: aircraft's top airspeed. The paper's law lets a leader far behind p(t) fly
        #: arbitrarily fast and the feed-forward carries every follower along, so the
        #: unsaturated model favours the laggard as leader (docs/runner.md, "The advice
        #: pair"); the aircraft cannot go faster than v_max.
        self.advisor_params = replace(self.params, feed_forward=c_advisor)
        if sc.fdm == "jsbsim" and c_advisor > 0.0 and self.params.speed_limit is None:
            self.advisor_params = replace(self.advisor_params, speed_limit=self.truth.v_max)
        if sc.advisor.enabled:
            p = self.advisor_params
            self.advisor = Advisor(p, self.path, cfg)
            self._advisor_factory = lambda: Advisor(p, self.path, cfg)
        #: Where the advisor's updates run (advisor.threaded): "thread", "process", "inline".
        self._auto_worker = sc.advisor.threaded == "auto"
        self.worker = {True: "thread", False: "inline", "auto": None}.get(
            sc.advisor.threaded, sc.advisor.threaded) or _auto_worker()
        self._ran = False

    # -- events ------------------------------------------------------------------------------
    def _emit(self, t: float, kind: str, message: str, vehicle: int | None = None,
              **data: Any) -> None:
        ev = Event(t=float(t), kind=kind, message=message, vehicle=vehicle, data=data)
        for s in self.sinks:
            s.on_event(ev)

    def _roles(self) -> list[str]:
        lead_role = ROLE_PILOT if self.pilot_flown else ROLE_LEADER
        return [lead_role if i + 1 == self.leader else ROLE_FOLLOWER
                for i in range(self.n_vehicles)]

    # -- pilot commands ----------------------------------------------------------------------
    def _apply(self, t: float, tick: int, cmd: PilotCommand, stats: _Stats) -> None:
        from cosim.pilot import command_to_dict

        rec = command_to_dict(cmd)
        applied = True
        note = ""
        if isinstance(cmd, SelectLeader):
            if not 1 <= cmd.vehicle <= self.n_vehicles:
                applied, note = False, f"no vehicle {cmd.vehicle}"
            elif cmd.vehicle == self.leader and not self.pilot_flown:
                applied, note = False, f"vehicle {cmd.vehicle} already leads"
            else:
                old = self.leader
                self.leader = cmd.vehicle
                self.pilot_flown = False
                if old != cmd.vehicle:
                    stats.leader_changes += 1
                    stats.changes.append((t, cmd.vehicle, cmd.source))
                    self._emit(t, "leader_change", f"vehicle {cmd.vehicle} leads (was {old}; "
                               f"{cmd.source})", vehicle=cmd.vehicle, previous=old,
                               source=cmd.source)
        elif isinstance(cmd, TakeManual):
            if self.pilot_flown:
                applied, note = False, "already flying the leader"
            else:
                self.pilot_flown = True
                stats.manual_takes += 1
                # Until the first stick input the leader holds its current velocity.
                samples = self.truth.samples(self._roles())
                s = samples[self.leader - 1]
                self.pilot_velocity = np.array([s.ve_mps, s.vn_mps])
        elif isinstance(cmd, ManualVelocity | ManualHeadingSpeed):
            if not self.pilot_flown:
                applied, note = False, "the pilot is not flying the leader (take_manual first)"
            elif isinstance(cmd, ManualVelocity):
                self.pilot_velocity = np.array([cmd.east_mps, cmd.north_mps], dtype=float)
            else:
                self.pilot_velocity = cmd.speed_mps * np.array(
                    [math.sin(cmd.heading_rad), math.cos(cmd.heading_rad)])
            if not np.all(np.isfinite(self.pilot_velocity)):
                self.pilot_velocity = np.zeros(2)
                applied, note = False, "non-finite velocity"
        elif isinstance(cmd, Release):
            if not self.pilot_flown:
                applied, note = False, "the pilot is not flying the leader"
            else:
                self.pilot_flown = False
        msg = f"{type(cmd).__name__} from {cmd.source}" + ("" if applied else f" ignored: {note}")
        self._emit(t, "pilot", msg, vehicle=self.leader, tick=tick, applied=applied,
                   command=rec)

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> RunResult:
        """Fly the scenario; always closes the sinks. Call once.

        Raises
        ------
        ValueError
            A sink could not start (nothing was flown; the sinks already started are closed),
            or with ``advisor.threaded = "process"`` the advisor does not pickle or its
            process cannot be started from here (nothing was flown).
        """
        if self._ran:
            raise RuntimeError("a CoSimulation runs once; build another")
        self._ran = True
        sc = self.scenario
        stats = _Stats()
        status, message = "completed", f"flew {sc.duration:g} s"
        worker = None
        tick = 0
        t = 0.0
        pending = None          # the update started one advisor period ago (as nxt below)
        due = None              # the update whose result is published at t (publish())
        published = None
        last_best: Any = ("init",)
        last_now = False
        proc = None
        fork = False
        if self.advisor is not None and self.worker == "process" and self._auto_worker:
            try:
                pickle.dumps(self.advisor, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception:
                self.worker = "inline"  # "auto" with an advisor of the caller's that does
                # not pickle: the next best on any machine (the thread is slower for ours)
        if self.advisor is not None and self.worker == "process":
            # A forked child gets this process's compiled kernels, so they are loaded first;
            # a spawned one loads its own while this process warms up. The clock starts when
            # the child is ready.
            a0 = time.perf_counter()
            fork = _start_method() == "fork"
            if fork:
                self._warm_up()
            proc = _AdvisorProcess(self.advisor, self.n_vehicles,
                                   (0.0, self.truth.positions(), self.leader))
        try:
            if not fork:
                self._warm_up(advisor=proc is None)
            if proc is not None:
                proc.wait_ready()
                stats.timing["advisor_start_s"] = time.perf_counter() - a0
        except BaseException:
            if proc is not None:
                proc.close()
            raise
        wall0 = time.perf_counter()
        last_progress = -1.0
        last_behind_warn = -math.inf
        started = []
        for s in self.sinks:
            try:
                s.start(self.info, self.queue)
            except Exception as exc:
                # e.g. a port in use or no viewer to spawn: nothing has flown yet
                if proc is not None:
                    proc.close()
                for done in started:
                    try:
                        done.close({"status": "error", "message": f"{exc}"})
                    except Exception:
                        pass
                raise ValueError(f"{type(s).__name__} could not start: {exc}") from exc
            started.append(s)
        try:
            if self.advisor is not None and self.worker == "thread":
                worker = _AdvisorThread(self.advisor.update)
            elif proc is not None:
                worker = proc
            where = {"process": ", advisor in a child process", "thread":
                     ", advisor in a thread", "inline": ""}[self.worker]
            self._emit(0.0, "run", f"start {sc.name}: {self.n_vehicles} UAVs, fdm {sc.fdm}, "
                                   f"{sc.duration:g} s"
                                   f"{where if self.advisor is not None else ''}",
                       fdm=sc.fdm, seed=sc.seed,
                       advisor_worker=self.worker if self.advisor is not None else None)
            for i, act in enumerate(sc.pilot.actions):
                if act.t > sc.duration:
                    self._emit(0.0, "warning", f"pilot.actions.{i} ({act.action} at "
                               f"{act.t:g} s) is after the end ({sc.duration:g} s): never "
                               f"happens")
            prev_cost = None
            dt_g = self.n_guid * self.dt
            jsbsim = isinstance(self.truth, _JsbsimTruth)
            path_j0, path_block = 0, []
            out_periods = self._out_periods
            self._sink_every, self._logs = self._sink_outputs()

            def publish(t: float) -> None:
                """Publish the advisor result ``due`` (as ``nxt`` below; None: nothing to
                publish), started one advisor period before ``t``, at ``t``: after the pilot's
                commands at ``t`` (a result for a leader replaced at ``t`` is stale), after
                the next update is under way (a child process goes on with it at once) and
                after the physics up to the next guidance tick, which nothing of it can
                change: its earliest effect, an advice-following pilot's command, is applied
                at that tick. So the simulation has the outputs and one guidance period of
                physics to do before it needs the result."""
                nonlocal published, last_best, last_now, due
                if due is None:
                    return
                w0 = time.perf_counter()
                (fut, t_snap, snap_leader, snap_flown), due = due, None
                try:
                    sug = fut.result() if worker is not None else fut
                    if isinstance(sug, _AdvisorFailure):
                        raise sug.error
                except Exception as exc:
                    # The advisor is a decision aid: its failure is logged and counted,
                    # the flight goes on and the next update tries again.
                    sug = None
                    stats.advisor_errors.append(f"t = {t_snap:g} s: "
                                                f"{type(exc).__name__}: {exc}")
                    self._emit(t, "warning", f"advisor update on the state at "
                               f"{t_snap:g} s failed: {type(exc).__name__}: {exc}",
                               advisor_error=type(exc).__name__)
                stats.timing["advisor_main_thread_s"] += time.perf_counter() - w0
                if sug is not None:
                    published = sug
                    stats.compute.append(_num(getattr(sug, "compute_time", None)))
                    for s in self.sinks:
                        s.on_advice(t, sug)
                    # stale: computed for another leader or pilot state than now's (a
                    # pilot action since its snapshot); recorded, but no events, not
                    # followed
                    fresh = (snap_leader, snap_flown) == (self.leader, self.pilot_flown)
                    best = getattr(sug, "best", None)
                    now = bool(getattr(sug, "switch_now", False)) and best is not None
                    if fresh and best != last_best:
                        self._emit(t, "suggestion", _suggestion_text(sug), vehicle=best,
                                   merits={str(kk): float(v) for kk, v in
                                           getattr(sug, "merits", {}).items()},
                                   switch_in=_num(getattr(sug, "switch_in", None)))
                        last_best = best
                    if fresh and now and not last_now:
                        stats.episodes.append({"t": t, "vehicle": best, "leader": self.leader})
                        self._emit(t, "switch_now", f"switch to {best} now", vehicle=best,
                                   leader=self.leader)
                    last_now = now and fresh
                    if self.advice_pilot is not None and fresh:
                        self.advice_pilot.observe(t, sug, self.leader, self.pilot_flown)

            while True:
                t = tick / self.fdm_hz  # exact multiples of the rate print as such
                # 1. pilot commands and guidance
                g0 = time.perf_counter()
                self.script.poll(t, self.queue)
                if self.advice_pilot is not None:
                    self.advice_pilot.poll(t, self.queue, self.leader, self.pilot_flown)
                out_now = False   # an output tick (of any sink)
                for n in out_periods:
                    if tick % n == 0:
                        out_now = True
                        break
                if jsbsim:
                    self.truth.refresh(sample=out_now)
                leader_before, manual_before = self.leader, self.pilot_flown
                for cmd in self.queue.drain():
                    self._apply(t, tick, cmd, stats)
                if (self.leader, self.pilot_flown) != (leader_before, manual_before):
                    last_best, last_now = ("init",), False
                j = tick // self.n_guid - path_j0
                if j >= len(path_block):   # p(t) for the next guidance ticks, in one call
                    path_j0 += j
                    j = 0
                    path_block = self.path.position(
                        (path_j0 + np.arange(_PATH_BLOCK)) * self.n_guid / self.fdm_hz).tolist()
                pe, pn = path_block[j]
                self._p_now = (t, pe, pn)
                guiding = tick < self.n_ticks
                pv = self.pilot_velocity.copy() if guiding and self.pilot_flown else None
                cost, nn_mean, nn_max = self.truth.tick(t, self._law, self.leader, pv, pe, pn,
                                                        guiding)
                if prev_cost is not None:
                    stats.cost_integral += 0.5 * (prev_cost + cost) * dt_g
                prev_cost = cost
                stats.cost_max = max(stats.cost_max, cost)
                stats.spacing_sum += nn_mean
                stats.spacing_max = max(stats.spacing_max, nn_max)
                stats.spacing_n += 1
                fails = self.truth.failures()
                stats.timing["guidance_s"] += time.perf_counter() - g0
                if fails:
                    for f in fails:
                        rec = {"t": float(getattr(f, "t", t)),
                               "vehicle": getattr(f, "vehicle", None),
                               "kind": str(getattr(f, "kind", "failure")),
                               "message": str(getattr(f, "message", f))}
                        stats.failures.append(rec)
                        self._emit(rec["t"], "failure", rec["message"],
                                   vehicle=rec["vehicle"], failure=rec["kind"])
                    first = stats.failures[0]
                    status = "failed"
                    message = (f"flight failed: vehicle {first['vehicle']} "
                               f"{first['kind']} at t = {first['t']:.2f} s: "
                               f"{first['message']}")
                # 2. start the next advisor update on a snapshot at t
                nxt = None   # (future or result, t, leader and pilot_flown of its snapshot)
                terminated = self.truth.terminated()
                if (self.advisor is not None and tick % self.n_adv == 0
                        and tick < self.n_ticks and not terminated):
                    w0 = time.perf_counter()
                    snap = self.truth.positions()   # a copy
                    # pv: the pilot's velocity at t, as the guidance tick took it (a copy)
                    if worker is not None:
                        fut = worker.submit(t, snap, self.leader, pv)
                    else:
                        try:
                            fut = self.advisor.update(t, snap, self.leader,
                                                      pilot_velocity=pv)
                        except Exception as exc:  # reported at publication, as if threaded
                            fut = _AdvisorFailure(exc)
                    nxt = (fut, t, self.leader, self.pilot_flown)
                    stats.timing["advisor_main_thread_s"] += time.perf_counter() - w0
                due = None
                if tick % self.n_adv == 0:
                    due, pending = pending, nxt
                if terminated:
                    # A crash or NaN state ends the flight; a stall or overspeed is
                    # logged (the run ends "failed") but the aircraft fly on.
                    publish(t)
                    self._output(t, cost, stats)
                    break
                if self.realtime:
                    lag = (time.perf_counter() - wall0) - t
                    if lag < 0:
                        time.sleep(-lag)
                    elif lag > 0.25:
                        stats.behind_s = max(stats.behind_s, lag)
                        if t - last_behind_warn >= 10.0:
                            last_behind_warn = t
                            self._emit(t, "warning", f"cannot keep up with real time: "
                                                     f"{lag:.2f} s behind", lag_s=lag)
                if self.progress is not None:
                    wall = time.perf_counter() - wall0
                    if wall - last_progress >= 0.2 or tick >= self.n_ticks:
                        last_progress = wall
                        self.progress(Progress(
                            t=t, duration=sc.duration,
                            realtime_factor=t / wall if wall > 0 else math.inf,
                            leader=self.leader, pilot_flown=self.pilot_flown,
                            suggestion=_suggestion_text(published)))
                # 3. outputs
                if out_now:
                    self._output(t, prev_cost if prev_cost is not None else math.nan, stats)
                if tick >= self.n_ticks:
                    publish(t)
                    break
                # 4. physics, up to the next guidance tick; 5. publish (at advisor rate)
                f0 = time.perf_counter()
                self.truth.step_fdm(self.n_guid)
                stats.timing["fdm_s"] += time.perf_counter() - f0
                publish(t)
                tick += self.n_guid
        except KeyboardInterrupt:
            status = "interrupted"
            message = f"interrupted by the user at t = {tick / self.fdm_hz:.2f} s"
        except Exception as exc:  # a bug or an unexpected library error: end cleanly, say so
            status = "error"
            message = f"{type(exc).__name__}: {exc}"
            self.error = exc
        finally:
            if due is not None and status != "error":
                # ended between taking the result due at t and publishing it after the
                # physics: it was due before the ending, as in a run that goes on
                try:
                    publish(t)
                except BaseException:
                    pass
            wall = time.perf_counter() - wall0
            if worker is not None or proc is not None:
                # after the flight, as the start is before it (a child process takes about
                # 0.1 s to end)
                c0 = time.perf_counter()
                (worker or proc).close()
                stats.timing["advisor_stop_s"] = time.perf_counter() - c0
            t_end = tick / self.fdm_hz
            summary = self._summary(status, message, t_end, wall, stats, published)
            try:
                self._emit(t_end, "run", f"end: {status}: {message}", status=status)
            except Exception:
                pass
            for s in self.sinks:
                try:
                    s.close(summary)
                except Exception as exc:
                    summary.setdefault("sink_errors", []).append(
                        f"{type(s).__name__}: {type(exc).__name__}: {exc}")
        code = {"completed": EXIT_OK, "failed": EXIT_FAILED, "interrupted": EXIT_INTERRUPTED,
                "error": EXIT_FAILED}[status]
        return RunResult(status=status, exit_code=code, message=message, summary=summary,
                         out_dir=self.out_dir)

    def _warm_up(self, advisor: bool = True) -> None:
        # Load the compiled kernels before the wall clock starts, so a real-time run does not
        # begin a second behind and the advisor's compute-time statistics and the real-time
        # factor do not count the loading. A throwaway advisor: the real one's state is
        # untouched, so the run is the same as without the warm-up.
        pos = self.truth.positions()
        t0 = 0.0
        if isinstance(self.truth, _JsbsimTruth):
            self.truth.warm(self._law, self.leader)
        else:
            _cost_and_spacing(pos, 0.0, 0.0, self.scenario.formation.k)
        if self.advisor is not None and advisor:
            try:
                _warm_advisor(self._advisor_factory(), t0, pos, self.leader)
            except Exception:
                pass  # a failing update is reported by the run itself

    def _sink_outputs(self) -> tuple[list, list]:
        """(sink, FDM steps between its ticks) of the sinks taking Snapshots, and (log, FDM
        steps between its rows) of the TelemetryLogs, one per rate, handed to the sinks
        that read one (``telemetry_log``, cosim.sinks.Sink)."""
        ticks, logs = [], {}
        for s in self.sinks:
            every = round(self.fdm_hz / s.rate_hz)
            if getattr(s, "telemetry_log", False) is True:
                log = logs.get(every)
                if log is None:
                    log = logs[every] = TelemetryLog(s.rate_hz, range(1, self.n_vehicles + 1),
                                                     capacity=self.n_ticks // every + 1)
                s.on_log(log)
            else:
                ticks.append((s, every))
        return ticks, [(log, every) for every, log in logs.items()]

    def _output(self, t: float, cost: float, stats: _Stats) -> None:
        o0 = time.perf_counter()
        pt = getattr(self, "_p_now", None)
        if pt is None or pt[0] != t:
            p = self.path.position(t)
            pt = (t, float(p[0]), float(p[1]))
        tick = round(t * self.fdm_hz)
        snap = None

        def snapshot() -> Snapshot:   # built once, when a sink or a log needs it
            nonlocal snap
            if snap is None:
                # Snapshot(t, vehicles, leader, pilot_flown, cost, path_east_m, path_north_m)
                snap = _new_tuple(Snapshot, (t, self.truth.samples(self._roles()),
                                             self.leader, self.pilot_flown, float(cost),
                                             pt[1], pt[2]))
            return snap

        for log, every in self._logs:
            if tick % every == 0:
                self.truth.log(log, snapshot, t, self.leader, self.pilot_flown, float(cost),
                               pt[1], pt[2])
        for s, every in self._sink_every:
            if tick % every == 0:
                s.on_tick(snapshot())
        stats.timing["outputs_s"] += time.perf_counter() - o0

    def _summary(self, status: str, message: str, t_end: float, wall: float, stats: _Stats,
                 published: Any) -> dict[str, Any]:
        sc = self.scenario
        comp = np.array([c for c in stats.compute if math.isfinite(c)])
        # A "switch now" episode is accepted when the next leader change after it goes to the
        # suggested vehicle (before the next episode starts).
        accepted = []
        for i, ep in enumerate(stats.episodes):
            t_next = stats.episodes[i + 1]["t"] if i + 1 < len(stats.episodes) else math.inf
            for t_c, v, _src in stats.changes:
                if ep["t"] <= t_c < t_next + 1e-9:
                    if v == ep["vehicle"]:
                        accepted.append(t_c - ep["t"])
                    break
        from cosim import __version__

        return {
            "scenario": sc.name,
            "cosim_version": __version__,
            "status": status,
            "message": message,
            "exit_code": {"completed": 0, "failed": 1, "interrupted": 130, "error": 1}[status],
            "fdm": sc.fdm,
            "seed": sc.seed,
            "vehicles": self.n_vehicles,
            "duration_planned_s": sc.duration,
            "duration_flown_s": t_end,
            "wall_time_s": wall,
            "realtime_factor": t_end / wall if wall > 0 else None,
            "realtime": self.realtime,
            "max_behind_realtime_s": stats.behind_s,
            "cost_integral_m2s": stats.cost_integral,
            "cost_max_m2": stats.cost_max,
            "spacing_k_m": sc.formation.k,
            "spacing_error_mean_m": (stats.spacing_sum / stats.spacing_n
                                     if stats.spacing_n else None),
            "spacing_error_max_m": stats.spacing_max if stats.spacing_n else None,
            "suggestions": len(stats.episodes),
            "suggestions_accepted": len(accepted),
            "acceptance_delay_s": {
                "mean": float(np.mean(accepted)) if accepted else None,
                "max": float(np.max(accepted)) if accepted else None},
            "leader_changes": stats.leader_changes,
            "manual_control_periods": stats.manual_takes,
            "final_leader": self.leader,
            "advisor_updates": len(stats.compute),
            "advisor_errors": len(stats.advisor_errors),
            "advisor_first_error": stats.advisor_errors[0] if stats.advisor_errors else None,
            "advisor_compute_s": {
                "median": float(np.median(comp)) if comp.size else None,
                "p99": float(np.percentile(comp, 99)) if comp.size else None,
                "max": float(comp.max()) if comp.size else None},
            "wall_breakdown_s": dict(stats.timing),
            "failures": stats.failures,
            "failure_kind": stats.failures[0]["kind"] if stats.failures else None,
            "pilot_commands_dropped": self.queue.dropped,
            "final_suggestion": _suggestion_text(published),
        }


def build(sc: Scenario, *, out_dir: Path | None = None, sinks: Sequence[Any] | None = None,
          tables: bool = True, plot: bool = True, realtime: bool = False,
          pilot_commands: Sequence[tuple[float, PilotCommand]] | None = None,
          progress: Callable[[Progress], None] | None = None) -> CoSimulation:
    """Build the whole co-simulation from a scenario.

    Parameters
    ----------
    sc : Scenario
    out_dir : Path, optional
        Run folder; created if missing. None: nothing is written (``tables`` is then off).
    sinks : sequence of Sink, optional
        Extra sinks (Rerun, MAVLink); they are called before the tables sink.
    tables : bool
        Write telemetry.parquet, advisor.parquet, events.jsonl, pilot_commands.jsonl,
        scenario.toml and summary.json into ``out_dir``.
    plot : bool
        Also write summary.png (needs ``tables``).
    realtime : bool
        Pace the loop to the wall clock.
    pilot_commands : sequence of (t, PilotCommand), optional
        Replay: these recorded commands replace the scenario's pilot (timeline and advice).
    progress : callable, optional
        Called with a :class:`Progress` a few times per second.

    Raises
    ------
    ValueError
        Bad input (rates that do not divide the FDM rate, unknown models, bad mission path).
    """
    all_sinks = list(sinks or [])
    if out_dir is not None and tables:
        from cosim.sinks.tables import TablesSink

        all_sinks.append(TablesSink(Path(out_dir), rate_hz=sc.rates.output_hz, plot=plot))
    return CoSimulation(sc, out_dir=Path(out_dir) if out_dir is not None else None,
                        sinks=all_sinks, realtime=realtime, pilot_commands=pilot_commands,
                        progress=progress)


def run(scenario: Scenario, **kwargs: Any) -> RunResult:
    """``build(scenario, **kwargs).run()``."""
    return build(scenario, **kwargs).run()
