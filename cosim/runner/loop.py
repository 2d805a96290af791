"""The co-simulation's clock and tick order.

Why one long file: the tick order is one sequence (pilot commands, guidance, advisor
hand-over, outputs, physics, publication) and the run's start and finishing steps that
bracket it; split, its order would no longer be read in one place.

:func:`build` turns a :class:`~cosim.scenario.Scenario` into a :class:`CoSimulation`; its
:meth:`~CoSimulation.run` flies it and returns a :class:`~cosim.runner.result.RunResult`. The
runner owns an integer tick count, ``t = tick / fdm_hz``; every other rate divides the FDM
rate, and the advisor and sink rates divide the guidance rate. The loop runs once per
guidance tick (in real time after waiting for the wall clock to reach ``t``), in this order:

1. pilot sources put due commands into the one :class:`~cosim.pilot.PilotQueue`; the queue is
   drained, each command applied, stamped with ``t`` and recorded; planar positions ->
   formation law (the pilot's velocity for a pilot-flown leader) -> guidance -> autopilot
   setpoints (the truth backend's tick, cosim.runner.truth); failures are checked;
2. at advisor rate: a new advisor update starts on a snapshot (positions, leader, pilot
   velocity, the fleet's wind estimate) at ``t`` (cosim.workers: inline, in a thread or in a
   child process);
3. at each sink's rate: sinks get a :class:`~cosim.sinks.Snapshot`, or a row of their
   :class:`~cosim.sinks.TelemetryLog` (``telemetry_log``);
4. the truth steps to the next guidance tick;
5. at advisor rate: the suggestion computed from the previous advisor snapshot is published
   at ``t`` (cosim.runner.publish: a fixed latency of one advisor period, so runs are
   deterministic). Nothing of it can act before the next tick, so the simulation does the
   outputs and one guidance period of physics before it needs the result.

Ctrl-C (KeyboardInterrupt; SIGTERM and SIGHUP too under the ``cosim`` command, see
cosim.interrupts) or a failure ends the loop. The finishing step (the advisor stopped, every
sink closed, so the files are complete and the summary says how the run ended) holds these
signals until it is done.
"""

from __future__ import annotations

import math
import pickle
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cosim.assemble import assemble, rate_ratio
from cosim.interrupts import Interrupted, exit_code_of, held, signal_name
from cosim.pilot import (
    AdviceFollowingPilot,
    GreedyPilot,
    ManualHeadingSpeed,
    ManualVelocity,
    PilotCommand,
    PilotQueue,
    Release,
    ScriptedPilot,
    SelectLeader,
    TakeManual,
)
from cosim.runner.law import FormationLaw
from cosim.runner.publish import AdvicePublisher
from cosim.runner.result import Progress, RunResult
from cosim.runner.summary import Stats, suggestion_text, summarize
from cosim.runner.truth import make_truth
from cosim.scenario import Scenario
from cosim.sinks import (
    ROLE_FOLLOWER,
    ROLE_LEADER,
    ROLE_PILOT,
    Event,
    RunInfo,
    Snapshot,
    TelemetryLog,
)

__all__ = ["CoSimulation", "build", "run"]

#: Guidance ticks whose path point p(t) the loop evaluates in one call.
_PATH_BLOCK = 256
#: Rows a TelemetryLog holds before its readers take them (TelemetryLog.on_full: the run's
#: tables write them as one Parquet row group), so its memory is flat in the flight's length.
LOG_ROWS = 2048
#: Longest wall-clock wait for the advisor's child to answer, s, in fast time and in real
#: time: a child silent that long is taken for hung, killed, and the advisor goes on in the
#: simulation's thread (an update takes milliseconds; the wait bounds a freeze).
ADVISOR_DEADLINE_S = {False: 10.0, True: 1.0}
#: Stick input (velocity or heading-speed commands) from one source with gaps up to this, s,
#: is one span: one event at its first sample, one at its last (pilot_commands.jsonl keeps
#: every sample).
STICK_SPAN_GAP_S = 1.0

_new_tuple = tuple.__new__


class CoSimulation:
    """A built co-simulation; call :meth:`run` once. Build with :func:`build`."""

    def __init__(self, sc: Scenario, *, out_dir: Path | None, sinks: Sequence[Any],
                 tables: Any, realtime: bool,
                 pilot_commands: Sequence[tuple[float, PilotCommand]] | None,
                 progress: Callable[[Progress], None] | None,
                 stop_at_s: float | None = None):
        from cosim.workers import auto_worker

        #: The run's tables (cosim.sinks.tables.TablesSink), the last sink: RunResult's tables
        self.tables = tables
        sinks = [*sinks, tables]
        self.scenario = sc
        self.out_dir = out_dir
        self.realtime = bool(realtime)
        # predicted trajectories only for a sink that draws them (Rerun): sampling and
        # shipping them costs the advisor's update time
        comp = assemble(sc, predictions=any(getattr(s, "uses_predictions", False)
                                             for s in sinks))
        self.components = comp
        self.fdm_hz = comp.fdm_hz
        self.dt = 1.0 / self.fdm_hz
        self.n_guid, self.n_adv, self.n_out = comp.n_guid, comp.n_adv, comp.n_out
        # Sinks read guidance-rate state, so their rates divide the guidance rate; the loop
        # then runs at guidance ticks and steps the FDMs in a tight inner loop between them.
        g_hz = float(sc.rates.guidance_hz)
        self._out_periods = sorted({self.n_out} | {
            self.n_guid * rate_ratio(g_hz, float(s.rate_hz), f"{type(s).__name__}.rate_hz",
                                     "the guidance rate")
            for s in sinks})
        self.error: BaseException | None = None  # the exception of an "error" ending
        self.n_ticks = comp.n_ticks
        #: The tick after whose outputs the flight ends short of its duration (a replay of an
        #: interrupted run: the interrupt's tick), or None. That tick is guided as it was in
        #: the recorded run, where the duration's last tick is not (nothing flies after it).
        self.stop_tick = _stop_tick(stop_at_s, self.fdm_hz, self.n_guid, self.n_ticks)
        self.n_vehicles = sc.n_vehicles
        self.path = comp.path
        self.params = comp.params
        self.advisor_params = comp.advisor_params
        self._law = FormationLaw(comp.law_params, self.path, self.n_vehicles)
        self.sinks = sinks
        self.queue = PilotQueue()
        replay = pilot_commands is not None
        # In a replay the recorded commands are the only pilot: the scenario's timeline and
        # advice policy already produced them.
        self.script = ScriptedPilot(list(pilot_commands) if replay else list(comp.timeline))
        self.progress = progress
        self.leader = sc.formation.initial_leader
        self.pilot_flown = False
        self.pilot_velocity = np.zeros(2)
        self._stick: dict | None = None   # the span of stick input going on (_apply)
        self.info = RunInfo(
            name=sc.name, out_dir=out_dir, vehicle_ids=tuple(range(1, self.n_vehicles + 1)),
            origin_lat_deg=sc.origin.lat_deg, origin_lon_deg=sc.origin.lon_deg,
            origin_alt_m=sc.origin.alt_m, path=self.path, spacing_m=sc.formation.k,
            duration_s=sc.duration, fdm=sc.fdm, realtime=self.realtime,
            altitude_layers_m={a.id: a.altitude_m for a in sc.aircraft},
            areas_of_interest=tuple(tuple(ar.vertices) for ar in sc.areas_of_interest),
            scenario=sc)
        self.truth = make_truth(sc, comp)
        self.advice_pilot = None if replay else _policy_pilot(sc, self.truth, self.path)
        self.advisor = None
        if comp.advisor_config is not None:
            from cosim.advisor import Advisor

            p, cfg = self.advisor_params, comp.advisor_config
            self.advisor = Advisor(p, self.path, cfg)
            self._advisor_factory = lambda: Advisor(p, self.path, cfg)
        #: Where the advisor's updates run (advisor.threaded): "thread", "process", "inline".
        self._auto_worker = sc.advisor.threaded == "auto"
        self.worker = {True: "thread", False: "inline", "auto": None}.get(
            sc.advisor.threaded, sc.advisor.threaded) or auto_worker()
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
    def _apply(self, t: float, tick: int, cmd: PilotCommand, stats: Stats) -> None:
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
        for s in self.sinks:   # every command, for pilot_commands.jsonl and replays
            on_command = getattr(s, "on_command", None)
            if on_command is not None:
                on_command(t, tick, rec)
        stick = applied and isinstance(cmd, ManualVelocity | ManualHeadingSpeed)
        span = self._stick
        if stick and span is not None and span["source"] == cmd.source and \
                t - span["t1"] <= STICK_SPAN_GAP_S:
            span["t1"], span["n"] = t, span["n"] + 1    # a sample inside a span: no event
            return
        self._end_stick_span(t)
        if stick:
            self._stick = {"source": cmd.source, "t0": t, "t1": t, "n": 1,
                           "vehicle": self.leader}
        msg = f"{type(cmd).__name__} from {cmd.source}" + ("" if applied else f" ignored: {note}")
        self._emit(t, "pilot", msg, vehicle=self.leader, tick=tick, applied=applied,
                   command=rec)

    def _end_stick_span(self, t: float) -> None:
        """The event, at ``t`` when the span is known to have ended, of a span of stick input
        (its first sample had its own), when it held more than one sample."""
        span, self._stick = self._stick, None
        if span is not None and span["n"] > 1:
            self._emit(t, "pilot", f"stick input from {span['source']}: "
                       f"{span['n']} samples over {span['t1'] - span['t0']:.1f} s",
                       vehicle=span["vehicle"], applied=True,
                       stick_span={k: span[k] for k in ("source", "t0", "t1", "n")})

    # -- the advisor's worker ----------------------------------------------------------------
    def _start_worker(self, stats: Stats):
        """Load the compiled kernels and start the advisor's worker (None without an
        advisor); the clock starts after this."""
        from cosim.workers import AdvisorProcess, AdvisorThread, FallbackWorker, InlineWorker

        if self.advisor is not None and self.worker == "process" and self._auto_worker:
            try:
                pickle.dumps(self.advisor, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception:
                self.worker = "inline"  # "auto" with an advisor of the caller's that does
                # not pickle: the next best on any machine (the thread is slower for ours)
        if self.advisor is None:
            self._warm_up(advisor=False)
            return None
        if self.worker != "process":
            self._warm_up()
            make = AdvisorThread if self.worker == "thread" else InlineWorker
            return make(self.advisor.update)
        # The kernels are compiled (or loaded) here first, so the child never compiles: a
        # forked child inherits them loaded, a spawned one loads them from numba's cache.
        # If the child dies or hangs, the advisor goes on in this thread (FallbackWorker).
        a0 = time.perf_counter()
        self._warm_up()
        proc = AdvisorProcess(self.advisor, self.n_vehicles,
                              (0.0, self.truth.positions(), self.leader),
                              deadline_s=ADVISOR_DEADLINE_S[self.realtime])
        try:
            proc.wait_ready()
        except BaseException:
            proc.close()
            raise
        stats.timing["advisor_start_s"] = time.perf_counter() - a0
        return FallbackWorker(proc, self.advisor.update)

    def _warm_up(self, advisor: bool = True) -> None:
        # Load the compiled kernels before the wall clock starts, so a real-time run does not
        # begin a second behind and the advisor's compute-time statistics and the real-time
        # factor do not count the loading. A throwaway advisor: the real one's state is
        # untouched, so the run is the same as without the warm-up.
        from cosim.workers import warm_advisor

        self.truth.warm(self._law, self.leader)
        if self.advisor is not None and advisor:
            try:
                warm_advisor(self._advisor_factory(), 0.0, self.truth.positions(), self.leader)
            except Exception:
                pass  # a failing update is reported by the run itself

    def _start_sinks(self, worker) -> None:
        started = []
        for s in self.sinks:
            try:
                s.start(self.info, self.queue)
            except Exception as exc:
                # e.g. a port in use or no viewer to spawn: nothing has flown yet
                if worker is not None:
                    worker.close()
                for done in started:
                    try:
                        done.close({"status": "error", "message": f"{exc}"})
                    except Exception:
                        pass
                raise ValueError(f"{type(s).__name__} could not start: {exc}") from exc
            started.append(s)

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
        stats = Stats()
        status, message = "completed", f"flew {sc.duration:g} s"
        self._tick, self._t = 0, 0.0   # the tick flown (for an ending by exception)
        tick = 0
        interrupt: BaseException | None = None
        worker = self._start_worker(stats)
        wall0 = time.perf_counter()
        with held(deliver=False) as early:   # an interrupt now is the run's, at t = 0 (below)
            self._start_sinks(worker)
            advice = AdvicePublisher(self._emit, self.sinks, stats, self.advice_pilot,
                                     period_s=self.n_adv / self.fdm_hz)
        try:
            if early:
                raise Interrupted(early[0])
            where = {"process": ", advisor in a child process", "thread":
                     ", advisor in a thread", "inline": ""}[self.worker]
            self._emit(0.0, "run", f"start {sc.name}: {self.n_vehicles} UAVs, fdm {sc.fdm}, "
                                   f"{sc.duration:g} s"
                                   f"{where if self.advisor is not None else ''}",
                       fdm=sc.fdm, seed=sc.seed,
                       advisor_worker=self.worker if self.advisor is not None else None)
            late = [f"pilot.actions.{i} ({act.action} at {act.t:g} s)"
                    for i, act in enumerate(sc.pilot.actions) if act.t > sc.duration]
            if late:   # one warning for all (a terminal shows the first of each topic)
                self._emit(0.0, "warning", f"{', '.join(late)} after the end "
                           f"({sc.duration:g} s): never happen{'s' if len(late) == 1 else ''}",
                           topic="pilot_actions", actions=len(late))
            status, message, tick = self._fly(worker, advice, stats, wall0)
            if status == "completed" and stats.advisor_errors:
                # flown, but the pilot was without fresh advice for part of it: not a success
                status = "degraded"
                message += (f", but without fresh advice for {stats.advice_missing_s:.1f} s "
                            f"({stats.advisor_errors} failed advisor update"
                            f"{'' if stats.advisor_errors == 1 else 's'}; first: "
                            f"{stats.advisor_first_error})")
                lost = getattr(worker, "lost_at", None)
                if lost is not None:
                    message += (f"; the advisor's process was lost at {lost:g} s and the "
                                f"advisor went on in the simulation's thread")
        except KeyboardInterrupt as exc:   # Ctrl-C, or SIGTERM / SIGHUP (cosim.interrupts)
            status = "interrupted"
            tick = self._tick
            interrupt = exc
            who = ("the user" if signal_name(exc) == "SIGINT" else signal_name(exc))
            message = f"interrupted by {who} at t = {tick / self.fdm_hz:.2f} s"
        except Exception as exc:  # a bug or an unexpected library error: end cleanly, say so
            status = "error"
            tick = self._tick
            message = f"{type(exc).__name__}: {exc}"
            self.error = exc
        finally:
            # The finishing step is not cut short: a second Ctrl-C (or any ending signal)
            # waits until every sink is closed; repeated while an interrupted run finishes
            # it is dropped, else delivered once the folder is complete.
            with held(deliver=status != "interrupted"):
                summary = self._finish(worker, advice, stats, status, message, tick,
                                       wall0, interrupt)
        tables = self.tables
        return RunResult(status=status, exit_code=summary["exit_code"], message=message,
                         summary=summary, out_dir=self.out_dir, telemetry=tables.telemetry,
                         advisor=tables.advisor, events=tables.events, scenario=sc)

    def _finish(self, worker, advice: AdvicePublisher, stats: Stats, status: str,
                message: str, tick: int, wall0: float,
                interrupt: BaseException | None) -> dict[str, Any]:
        """Stop the advisor, write the summary and close every sink; returns the summary."""
        sc = self.scenario
        try:
            self._end_stick_span(self._t)
        except Exception:
            pass
        if advice.has_due and status != "error":
            # ended between taking the result due at t and publishing it after the
            # physics: it was due before the ending, as in a run that goes on
            try:
                advice.publish(self._t, self.leader, self.pilot_flown)
            except BaseException:
                pass
        wall = time.perf_counter() - wall0
        if self.progress is not None:
            try:   # the files take seconds to write: a display says so
                self.progress(Progress(
                    t=self._t, duration=sc.duration, realtime_factor=self._t / wall
                    if wall > 0 else math.inf, leader=self.leader,
                    pilot_flown=self.pilot_flown, suggestion=suggestion_text(advice.published),
                    stage="writing outputs"))
            except Exception:
                pass
        if worker is not None:
            # after the flight, as the start is before it
            c0 = time.perf_counter()
            worker.close()
            stats.timing["advisor_stop_s"] = time.perf_counter() - c0
        t_end = tick / self.fdm_hz
        summary = summarize(sc, stats, status=status, message=message, t_end=t_end,
                            wall=wall, realtime=self.realtime, final_leader=self.leader,
                            published=advice.published,
                            commands_dropped=self.queue.dropped)
        if interrupt is not None:
            summary["exit_code"] = exit_code_of(interrupt)
            summary["signal"] = signal_name(interrupt)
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
        if self.tables.errors:   # as summary.json has them
            summary["output_errors"] = list(self.tables.errors)
        return summary

    def _fly(self, worker, advice: AdvicePublisher, stats: Stats,
             wall0: float) -> tuple[str, str, int]:
        """The loop over guidance ticks; returns (status, message, last tick). The tick and
        its t are also kept in ``_tick``, ``_t`` for an ending by exception."""
        sc = self.scenario
        status, message = "completed", f"flew {sc.duration:g} s"
        last_progress = -1.0
        last_behind_warn = -math.inf
        prev_cost = None
        dt_g = self.n_guid * self.dt
        path_j0, path_block = 0, []
        out_periods = self._out_periods
        self._sink_every, self._logs = self._sink_outputs()
        tick = 0
        while True:
            self._tick = tick
            t = self._t = tick / self.fdm_hz  # exact multiples of the rate print as such
            if self.realtime:
                # paced before the tick takes its pilot commands: one that arrives while
                # the loop waits acts at this tick, within one guidance period
                last_behind_warn = self._pace(t, wall0, stats, last_behind_warn)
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
            self.truth.refresh(sample=out_now)
            leader_before, manual_before = self.leader, self.pilot_flown
            for cmd in self.queue.drain():
                self._apply(t, tick, cmd, stats)
            if self._stick is not None and t - self._stick["t1"] > STICK_SPAN_GAP_S:
                self._end_stick_span(t)   # the stick has been still: the span is over
            if (self.leader, self.pilot_flown) != (leader_before, manual_before):
                advice.pilot_acted()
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
            stats.add_cost(prev_cost, cost, nn_mean, nn_max, dt_g)
            prev_cost = cost
            fails = self.truth.failures()
            stats.timing["guidance_s"] += time.perf_counter() - g0
            if fails:
                status, message = self._failed(fails, t, stats)
            # 2. start the next advisor update on a snapshot at t
            terminated = self.truth.terminated()
            if tick % self.n_adv == 0:
                started = None   # (ticket, t, leader and pilot_flown of its snapshot)
                if worker is not None and tick < self.n_ticks and not terminated:
                    w0 = time.perf_counter()
                    # pv: the pilot's velocity at t, as the guidance tick took it (a copy)
                    started = (worker.submit(t, self.truth.positions(), self.leader, pv,
                                             self.truth.wind_estimate()), t,
                               self.leader, self.pilot_flown)
                    stats.timing["advisor_main_thread_s"] += time.perf_counter() - w0
                advice.advance(started)
            if terminated:
                # A crash or NaN state ends the flight; a stall or overspeed is logged (the
                # run ends "failed") but the aircraft fly on.
                advice.publish(t, self.leader, self.pilot_flown)
                self._output(t, cost, stats)
                return status, message, tick
            if self.progress is not None:
                wall = time.perf_counter() - wall0
                if wall - last_progress >= 0.2 or tick >= self.n_ticks:
                    last_progress = wall
                    self.progress(Progress(
                        t=t, duration=sc.duration,
                        realtime_factor=t / wall if wall > 0 else math.inf,
                        leader=self.leader, pilot_flown=self.pilot_flown,
                        suggestion=suggestion_text(advice.published)))
            # 3. outputs
            if out_now:
                self._output(t, prev_cost if prev_cost is not None else math.nan, stats)
            if tick >= self.n_ticks:
                advice.publish(t, self.leader, self.pilot_flown)
                return status, message, tick
            if tick == self.stop_tick:
                advice.publish(t, self.leader, self.pilot_flown)
                if status == "completed":
                    message = f"flew {t:g} s of {sc.duration:g} s, stopped as asked (stop_at_s)"
                return status, message, tick
            # 4. physics, up to the next guidance tick; 5. publish (at advisor rate)
            f0 = time.perf_counter()
            self.truth.step_fdm(self.n_guid)
            stats.timing["fdm_s"] += time.perf_counter() - f0
            advice.publish(t, self.leader, self.pilot_flown)
            tick += self.n_guid

    def _failed(self, fails: list, t: float, stats: Stats) -> tuple[str, str]:
        """Record the tick's failures; the run's status and message from the first."""
        for f in fails:
            rec = {"t": float(getattr(f, "t", t)), "vehicle": getattr(f, "vehicle", None),
                   "kind": str(getattr(f, "kind", "failure")),
                   "message": str(getattr(f, "message", f))}
            stats.failures.append(rec)
            self._emit(rec["t"], "failure", rec["message"], vehicle=rec["vehicle"],
                       failure=rec["kind"])
        first = stats.failures[0]
        return "failed", (f"flight failed: vehicle {first['vehicle']} {first['kind']} at "
                          f"t = {first['t']:.2f} s: {first['message']}")

    def _pace(self, t: float, wall0: float, stats: Stats, last_warn: float) -> float:
        """Wait for the wall clock to reach ``t``; warn (every 10 s at most) when it is
        behind. Returns the time of the last warning."""
        lag = (time.perf_counter() - wall0) - t
        if lag < 0:
            time.sleep(-lag)
        elif lag > 0.25:
            stats.behind_s = max(stats.behind_s, lag)
            if t - last_warn >= 10.0:
                last_warn = t
                self._emit(t, "warning", f"cannot keep up with real time: {lag:.2f} s behind",
                           topic="realtime", lag_s=lag)
        return last_warn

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
                                                     capacity=min(self.n_ticks // every + 1,
                                                                  LOG_ROWS))
                s.on_log(log)
            else:
                ticks.append((s, every))
        return ticks, [(log, every) for every, log in logs.items()]

    def _output(self, t: float, cost: float, stats: Stats) -> None:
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


def build(sc: Scenario, *, overrides: Mapping[str, Any] | None = None,
          out_dir: Path | None = None, sinks: Sequence[Any] | None = None,
          tables: bool = True, plot: bool = True, realtime: bool = False,
          pilot_commands: Sequence[tuple[float, PilotCommand]] | None = None,
          progress: Callable[[Progress], None] | None = None,
          stop_at_s: float | None = None) -> CoSimulation:
    """Build the whole co-simulation from a scenario.

    Parameters
    ----------
    sc : Scenario
    overrides : mapping of str to value, optional
        Scenario keys set on top of ``sc``, as ``cosim run --set`` takes them but with typed
        values, e.g. ``{"duration": 60.0, "aircraft.0.east_m": 10.0, "fdm": "planar"}``:
        key paths with 0-based array indices, validated as ``--set`` is
        (:func:`cosim.scenario.apply_overrides`, then the scenario schema).
    out_dir : Path, optional
        Run folder; created if missing. None: no file is written (the result still holds
        the tables).
    sinks : sequence of Sink, optional
        Extra sinks (Rerun, MAVLink); they are called before the tables sink.
    tables : bool
        Write telemetry.parquet, advisor.parquet, events.jsonl, pilot_commands.jsonl,
        scenario.toml and summary.json into ``out_dir``. The result holds the tables either
        way (:class:`~cosim.runner.result.RunResult`).
    plot : bool
        Also write summary.png (needs ``tables``).
    realtime : bool
        Pace the loop to the wall clock.
    pilot_commands : sequence of (t, PilotCommand), optional
        Replay: these recorded commands replace the scenario's pilot (timeline and advice).
    progress : callable, optional
        Called with a :class:`Progress` a few times per second.
    stop_at_s : float, optional
        End the flight after the outputs of the guidance tick at this time (a multiple of
        the guidance period, within the duration), its status "completed": how a replay
        ends where its recorded run was interrupted. The tick is flown as in that run (its
        setpoints commanded), where the duration's last tick, with nothing after it, is not.

    Raises
    ------
    ValueError
        Bad input (rates that do not divide the FDM rate, unknown models, bad mission path,
        an override the schema refuses: :class:`cosim.scenario.ScenarioError`, one line
        naming the key).
    """
    from cosim.sinks.tables import TablesSink

    if overrides:
        sc = _overridden(sc, overrides)
    write = out_dir is not None and tables
    table_sink = TablesSink(Path(out_dir) if write else None, rate_hz=sc.rates.output_hz,
                            plot=plot)
    return CoSimulation(sc, out_dir=Path(out_dir) if out_dir is not None else None,
                        sinks=list(sinks or []), tables=table_sink, realtime=realtime,
                        pilot_commands=pilot_commands, progress=progress,
                        stop_at_s=stop_at_s)


def _stop_tick(stop_at_s: float | None, fdm_hz: float, n_guid: int, n_ticks: int) -> int | None:
    """The tick of ``build``'s ``stop_at_s`` (None: none); ValueError naming it when it is
    not a guidance tick within the duration."""
    if stop_at_s is None:
        return None
    try:
        t = float(stop_at_s)
    except (TypeError, ValueError):
        raise ValueError(f"stop_at_s: expected a number of seconds, got {stop_at_s!r}") from None
    tick = round(t * fdm_hz) if math.isfinite(t) else -1
    if not 0 <= tick <= n_ticks or tick % n_guid or not math.isclose(tick / fdm_hz, t,
                                                                     rel_tol=0, abs_tol=1e-9):
        raise ValueError(f"stop_at_s = {stop_at_s!r}: not a guidance tick of the flight (a "
                         f"multiple of {n_guid / fdm_hz:g} s from 0 to {n_ticks / fdm_hz:g} s)")
    return tick


def _overridden(sc: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """``sc`` with typed ``overrides``: written as the ``--set`` strings a sweep file's typed
    values become (cosim.sweep.spec), applied and validated by the scenario module."""
    from cosim.scenario import ScenarioError, apply_overrides, parse_scenario
    from cosim.sweep.spec import SweepError, _override_strings

    if not isinstance(overrides, Mapping):
        raise ScenarioError(f"overrides: expected a mapping of key paths to values, got "
                            f"{type(overrides).__name__}")
    try:
        strings = _override_strings(overrides.items())
    except SweepError as exc:
        raise ScenarioError(f"overrides: {exc}") from None
    # on the scenario as given, not resolved: a default that depends on another key (the
    # feed-forward on fdm) follows an override of that key
    data = apply_overrides(sc.model_dump(mode="json", exclude_none=True), strings)
    return parse_scenario(data, where=f"{sc.name} (with overrides {' '.join(strings)})")


def run(scenario: Scenario, **kwargs: Any) -> RunResult:
    """``build(scenario, **kwargs).run()``."""
    return build(scenario, **kwargs).run()


def _policy_pilot(sc: Scenario, truth, path) -> AdviceFollowingPilot | None:
    """The scenario's switching pilot (pilot.advice): one who follows the advisor's "switch
    now", or the greedy baseline (the vehicle nearest p(t) leads); None without one."""
    a = sc.pilot.advice
    if a is None:
        return None
    if a.policy == "greedy":
        def target(t: float) -> tuple[float, float]:
            e, n = path.position(t)
            return float(e), float(n)
        return GreedyPilot(a.reaction_delay_s, a.dwell_s, truth.positions, target)
    return AdviceFollowingPilot(a.reaction_delay_s, a.dwell_s)
