"""Flying a sweep: one run on a worker, the executors, and the driver :func:`run_sweep`.

Every run is a pure function of its resolved scenario, so the executor (a local process pool, a
Dask ``LocalCluster`` or a running Dask scheduler) does not change the results table. A run whose
worker process dies is resubmitted up to ``max_retries`` times, then recorded with status
``lost``. Rerunning the same sweep into the same folder skips every run already in the journal
(:mod:`cosim.sweep.journal`); a sweep with more samples extends it.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import tomllib
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cosim.sweep.journal import (
    journal_row,
    locked,
    prepare_dir,
    read_journal,
    repair_journal,
    to_table,
    write_table,
)
from cosim.sweep.report import write_report
from cosim.sweep.spec import (
    Sweep,
    SweepError,
    flatten_keys,
    load_sweep,
    plan_digest,
    plan_runs,
)

__all__ = ["RunTask", "SweepResult", "fly", "run_sweep", "warm_up"]


# ------------------------------------------------------------------------------------------
# Flying one run (executes on a worker)


@dataclass(frozen=True)
class RunTask:
    """What a worker needs to fly one run: self-contained, picklable.

    The scenario travels resolved, as TOML text (:func:`cosim.scenario.dump_toml`, which
    loads back to the identical scenario), so a remote worker needs neither the sweep file
    nor the base scenario file; only a mission path given as a file must exist there.

    Attributes
    ----------
    index : int
        Row index.
    scenario_toml : str
        The run's resolved scenario.
    out_dir : str or None
        Per-run output folder (``keep_runs``), else None: nothing is written by the run.
    """

    index: int
    scenario_toml: str
    out_dir: str | None = None


def _flatten_summary(summary: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in flatten_keys(summary).items():
        if isinstance(v, list | tuple):
            # Lists (e.g. per-vehicle figures) become JSON text: one cell per run.
            out[k] = json.dumps(v)
        elif v is None or isinstance(v, bool | int | float | str):
            out[k] = v
        else:
            out[k] = str(v)
    return out


def _one_line_msg(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return (text[:497] + "...") if len(text) > 500 else text


def fly(task: RunTask) -> dict[str, Any]:
    """Fly one run and return its table row (without the plan columns).

    A Python exception inside the run is a result (status ``error``, its type in
    ``failure_kind``), so it neither kills the worker nor triggers executor retries; only a
    dying process does.
    """
    import platform

    t0, c0 = time.perf_counter(), time.process_time()
    row: dict[str, Any] = {}
    try:
        from cosim.runner import run
        from cosim.scenario import parse_scenario

        sc = parse_scenario(tomllib.loads(task.scenario_toml), where=f"run {task.index}")
        out = Path(task.out_dir) if task.out_dir else None
        result = run(sc, out_dir=out, plot=out is not None)
        head, summary = _classify(result)
        row.update(_flatten_summary(summary))
        row.update(head)
    except Exception as exc:
        row.update(status="error", failure_kind=type(exc).__name__, message=_one_line_msg(exc))
    # CPU time of the whole worker process (the advisor thread included): what the run
    # cost, whatever else shared the cores.
    row.update(exec_wall_s=time.perf_counter() - t0, exec_cpu_s=time.process_time() - c0,
               exec_host=platform.node(), exec_pid=os.getpid())
    return row


def _classify(result: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    # (status columns, summary figures) of a cosim.runner.RunResult.
    summary = dict(result.summary)
    status = summary.pop("status", result.status)
    message = summary.pop("message", result.message)
    summary.pop("seed", None)  # the row has it already
    if status == "completed":
        return {"status": "ok", "failure_kind": None, "message": None}, summary
    if status == "degraded":     # flown, with advisor updates failed
        return {"status": "failed", "failure_kind": "advice_missing",
                "message": message}, summary
    if status == "failed":
        fails = summary.get("failures") or [{}]
        kind = str(fails[0].get("kind") or "failure")
        return {"status": "failed", "failure_kind": kind, "message": message}, summary
    # "error" (an exception inside the runner, which it reports as "Type: text") or
    # "interrupted" (the run saw a KeyboardInterrupt): not a flight result; --retry-failed
    # flies it again.
    kind = "interrupted" if status == "interrupted" else message.partition(":")[0] or "error"
    return {"status": "error", "failure_kind": kind, "message": message}, summary


#: Simulated seconds of the warm-up flight (:func:`warm_up`): long enough for every kernel a
#: run loads (the runner's warm-up before the clock, the first telemetry rows, the advisor's
#: first updates), short enough to take seconds once the kernels are cached.
WARM_UP_S = 1.0


def warm_up(task: RunTask) -> None:
    """Fly ``task``'s scenario for at most :data:`WARM_UP_S` simulated seconds, writing
    nothing: numba compiles the kernels the sweep's runs load (or loads them, when cached)
    into its on-disk cache, which every worker then loads from instead of compiling the same
    kernels at the same time. Runs whose scenario needs other kernels (another backend, say)
    still compile those on their worker. Any failure is the runs' to report: ignored here."""
    try:
        from cosim.runner import run
        from cosim.scenario import parse_scenario

        raw = tomllib.loads(task.scenario_toml)
        raw["duration"] = min(float(raw.get("duration", WARM_UP_S)), WARM_UP_S)
        run(parse_scenario(raw, where=f"run {task.index} (warm-up)"), out_dir=None, plot=False)
    except Exception:
        pass


def _warm_up_child(warm: Callable[[RunTask], None], task: RunTask) -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as _pool_init: the driver ends it
    warm(task)


# ------------------------------------------------------------------------------------------
# Executors: each yields (index, row) as runs finish


def _pool_init() -> None:
    import signal

    # Ctrl-C (sent to the whole process group by a terminal) belongs to the driver, which
    # stops the pool; a worker must not record a run cut short by it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _lost_row(why: str) -> dict[str, Any]:
    return {"status": "lost", "failure_kind": "worker_lost", "message": why}


def _drive_pool(tasks: list[RunTask], task_fn, workers: int, max_retries: int,
                attempts: Counter, warm: Callable[[RunTask], None] | None = None
                ) -> Iterator[tuple[int, dict]]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    if "forkserver" in mp.get_all_start_methods():
        # Fork-safe (no threads of this process are copied) and cheap: workers fork from a
        # server that has imported the runner once, instead of importing it each.
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["cosim.sweep.execute", "cosim.runner", "cosim.formation"])
    else:
        ctx = mp.get_context("spawn")
    if warm is not None:
        # one process compiles the kernels into numba's cache before the pool fans out
        proc = ctx.Process(target=_warm_up_child, args=(warm, tasks[0]))
        proc.start()
        try:
            proc.join()
        finally:
            if proc.is_alive():   # interrupted while it was warming up
                proc.terminate()
                proc.join()
    pending = deque(tasks)
    # A dead worker breaks the whole pool and fails every in-flight run with it, so the
    # pool cannot say whose run killed it. Those runs become suspects and are flown again
    # one at a time: a run that kills its worker then only charges attempts to itself.
    suspects: set[int] = set()
    idle_breaks = 0  # pools that broke before flying anything: workers cannot start
    while pending:
        if idle_breaks > 3:
            raise RuntimeError("the local process pool breaks before running anything "
                               "(its workers cannot start)")
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_pool_init)
        inflight: dict[Any, RunTask] = {}
        broken = False
        try:
            while (pending and not broken) or inflight:
                # At most `workers` submitted: each in-flight run is really running, so a
                # broken pool charges an attempt only to runs that were on a worker.
                while pending and not broken and len(inflight) < workers:
                    if inflight and (pending[0].index in suspects or
                                     any(t.index in suspects for t in inflight.values())):
                        break
                    t = pending[0]
                    try:
                        fut = pool.submit(task_fn, t)
                    except BrokenProcessPool:
                        broken = True  # a worker died since the last wait(); t never ran
                        idle_breaks += not inflight
                        break
                    pending.popleft()
                    attempts[t.index] += 1
                    inflight[fut] = t
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for f in done:
                    t = inflight.pop(f)
                    try:
                        row = f.result()
                    except BrokenProcessPool:
                        broken = True
                        suspects.add(t.index)
                        idle_breaks = 0
                        if attempts[t.index] > max_retries:
                            yield t.index, _lost_row(
                                f"its worker process died on all {attempts[t.index]} attempts")
                        else:
                            pending.appendleft(t)
                        continue
                    except Exception as exc:  # e.g. an unpicklable result
                        row = {"status": "error", "failure_kind": type(exc).__name__,
                               "message": _one_line_msg(exc)}
                    yield t.index, row
        except BaseException:
            # Interrupted (Ctrl-C, or the driver stopped reading): do not wait minutes for
            # the runs in flight; they are not journaled and will be flown on resume.
            # (ProcessPoolExecutor has no public terminate before Python 3.14.)
            for proc in list(getattr(pool, "_processes", {}).values()):
                with contextlib.suppress(Exception):
                    proc.terminate()
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _drive_dask(tasks: list[RunTask], task_fn, address: str, workers: int, max_retries: int,
                attempts: Counter, tag: str, warm: Callable[[RunTask], None] | None = None
                ) -> Iterator[tuple[int, dict]]:
    import logging

    import dask
    from distributed import Client, KilledWorker, LocalCluster, as_completed

    with contextlib.ExitStack() as stack:
        if address == "local":
            # The scheduler of a LocalCluster lives in this process: its allowed-failures is
            # the retry bound (a remote scheduler applies its own settings). A dying worker
            # charges a failure to every task assigned to it; worker-saturation 1.0 assigns
            # a single-threaded worker one task at a time, so only the run that was flying
            # is charged (no prefetch lost: runs take seconds, dispatch milliseconds).
            stack.enter_context(dask.config.set({
                "distributed.scheduler.allowed-failures": max_retries,
                "distributed.scheduler.worker-saturation": 1.0}))
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                # Connection timeout: dask's `distributed.comm.timeouts.connect` (30 s).
                client = stack.enter_context(Client(address))
            except (OSError, TimeoutError) as exc:
                raise SweepError(f"--dask {address}: cannot reach the scheduler: "
                                 f"{_one_line_msg(exc)}") from None
        if warm is not None:
            # one worker compiles the kernels into numba's cache before the others fly (on
            # a remote cluster: the cache of that worker's machine)
            with contextlib.suppress(Exception):
                client.submit(warm, tasks[0], key=f"cosim-sweep-{tag}-warm-up",
                              pure=False).result()
        by_key = {}
        futures = []
        for t in tasks:
            attempts[t.index] += 1
            key = f"cosim-sweep-{tag}-{t.index:07d}"
            fut = client.submit(task_fn, t, key=key, pure=False)
            by_key[fut.key] = t
            futures.append(fut)
        try:
            for fut in as_completed(futures):
                t = by_key[fut.key]
                try:
                    row = fut.result()
                except KilledWorker as exc:
                    row = _lost_row(f"dask: {_one_line_msg(exc)}")
                except Exception as exc:
                    row = {"status": "error", "failure_kind": type(exc).__name__,
                           "message": _one_line_msg(exc)}
                fut.release()
                yield t.index, row
        finally:
            client.cancel(futures)


# ------------------------------------------------------------------------------------------
# The driver


@dataclass(frozen=True)
class SweepResult:
    """Outcome of :func:`run_sweep` (shaped like SciPy's results).

    Attributes
    ----------
    success : bool
        Every run has a row and none is ``error`` or ``lost`` (flight failures are results).
    message : str
        One line for people.
    out_dir : Path
        The sweep folder.
    table : pyarrow.Table
        results.parquet, sorted by index.
    n_runs, n_new, n_skipped : int
        Planned runs, runs flown now, runs already done before (resume).
    counts : dict
        Rows per status (ok, failed, error, lost).
    failures : dict
        Rows per failure kind.
    """

    success: bool
    message: str
    out_dir: Path
    table: Any
    n_runs: int
    n_new: int
    n_skipped: int
    counts: dict[str, int] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)


class _Progress:
    """Runs done, failures and an ETA on a terminal; silent otherwise."""

    def __init__(self, total: int, done: int, enabled: bool, failed: int = 0):
        self._p = None
        self.failed = failed
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._p = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("{task.fields[fail]} failed"), TimeElapsedColumn(),
                           TextColumn("ETA"), TimeRemainingColumn(), transient=False,
                           console=Console(stderr=True))  # stdout stays for the results
        self._task = self._p.add_task("sweep", total=total, completed=done, fail=failed)
        self._p.start()

    def advance(self, failed: bool) -> None:
        self.failed += failed
        if self._p is not None:
            self._p.update(self._task, advance=1, fail=self.failed)

    def close(self) -> None:
        if self._p is not None:
            self._p.stop()


def run_sweep(sweep: Sweep | str | Path, out_dir: str | Path, *, dask: str | None = None,
              workers: int | None = None, keep_runs: bool = False,
              max_retries: int | None = None,
              retry_failed: bool = False, progress: bool = False, report: bool = True,
              task: Callable[[RunTask], dict] | None = None,
              warm: Callable[[RunTask], None] | None = warm_up) -> SweepResult:
    """Fly every run of a sweep that is not yet in ``out_dir``, then write the table.

    Parameters
    ----------
    sweep : Sweep or str or Path
        A loaded sweep, a sweep file or a built-in sweep name.
    out_dir : str or Path
        The sweep folder; rerunning into the same folder resumes.
    dask : str or None
        None: a local process pool. ``"local"``: a Dask ``LocalCluster``. ``"tcp://HOST:PORT"``
        (or any address ``distributed.Client`` accepts): a running scheduler, whose workers
        must have cosim installed.
    workers : int or None
        Worker processes for the pool or the LocalCluster (default: all cores). Not used
        with a remote scheduler (giving it is an error).
    keep_runs : bool
        Write a full run folder per run under ``out_dir/runs/``.
    max_retries : int or None
        How many times a run whose worker died is resubmitted before it is ``lost``
        (default 2). Not with a remote scheduler, whose ``allowed-failures`` setting rules
        (giving it is an error).
    retry_failed : bool
        On resume, fly again the runs recorded as ``error`` or ``lost``.
    progress : bool
        Show a progress bar (runs done, failures, ETA).
    report : bool
        Write report.md and plots/ when the sweep is complete.
    task : callable or None
        The function that flies one :class:`RunTask` and returns its row (default
        :func:`fly`); it must be importable by the workers.
    warm : callable or None
        Run once, on one worker process, with the first run to fly, before the other runs
        start, when more than one worker will fly (default :func:`warm_up`: numba's cache
        warmed, so the workers load the kernels instead of each compiling them at once);
        None: no warm-up. It must be importable by the workers.

    Raises
    ------
    SweepError
        Bad sweep file, folder holding another sweep, unreachable scheduler, bad options.
    """
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    if max_retries is not None and dask not in (None, "local"):
        raise SweepError("--max-retries applies to the local pool and --dask local; a remote "
                         "scheduler retries as its distributed.scheduler.allowed-failures "
                         "says")
    max_retries = 2 if max_retries is None else max_retries
    if max_retries < 0:
        raise SweepError(f"max_retries must be >= 0 (got {max_retries})")
    if workers is not None and workers < 1:
        raise SweepError(f"workers must be >= 1 (got {workers})")
    if workers is not None and dask not in (None, "local"):
        raise SweepError("--workers applies to the local pool and --dask local; a remote "
                         "scheduler has the workers it has")
    workers = workers or os.cpu_count() or 1
    out_dir = Path(out_dir)
    specs = plan_runs(sweep)
    prepare_dir(sweep, specs, out_dir)
    task_fn = task or fly
    with locked(out_dir):
        journal = out_dir / "runs.jsonl"
        repair_journal(journal)
        done = read_journal(journal)
        if retry_failed:
            done = {i: r for i, r in done.items() if r.get("status") not in ("error", "lost")}
        todo = [s for s in specs if s.index not in done]
        n_skipped = len(specs) - len(todo)
        by_index = {s.index: s for s in specs}
        tasks = [s.task(str((out_dir / "runs" / f"{s.index:06d}").resolve())
                        if keep_runs else None) for s in todo]
        attempts: Counter = Counter()
        bar = _Progress(len(specs), n_skipped, progress,
                        failed=sum(r.get("status") != "ok" for r in done.values()))
        n_new = 0
        try:
            if tasks:
                fan_out = min(workers, len(tasks))
                # one worker alone compiles as it flies: nothing to share
                first = warm if fan_out > 1 else None
                if dask is None:
                    stream = _drive_pool(tasks, task_fn, fan_out, max_retries, attempts,
                                         first)
                else:
                    tag = plan_digest(sweep, specs)[:10]
                    stream = _drive_dask(tasks, task_fn, dask, fan_out, max_retries,
                                         attempts, tag, first)
                # closing(): an interrupt here stops the executor at once, not at GC.
                with contextlib.closing(stream), journal.open("a", encoding="utf-8") as fh:
                    for index, result in stream:
                        if index in done:
                            continue  # a duplicate completion: the first one stands
                        if index not in by_index:
                            continue  # not a run of this plan (cannot happen; be safe)
                        row = journal_row(by_index[index], result, attempts[index])
                        fh.write(json.dumps(row) + "\n")
                        fh.flush()
                        os.fsync(fh.fileno())
                        done[index] = row
                        n_new += 1
                        bar.advance(row["status"] != "ok")
        finally:
            bar.close()
            rows = [r for i, r in sorted(read_journal(journal).items()) if i in by_index]
            table = to_table(rows, sweep)
            if rows:
                write_table(table, out_dir)
    counts = Counter(r["status"] for r in rows)
    failures = Counter(r["failure_kind"] for r in rows if r["status"] != "ok")
    if report and rows:
        write_report(table, sweep, out_dir)
    bad = counts.get("error", 0) + counts.get("lost", 0)
    complete = len(rows) == len(specs)
    success = complete and bad == 0
    msg = (f"{len(rows)}/{len(specs)} runs: {counts.get('ok', 0)} ok, "
           f"{counts.get('failed', 0)} flight failures, {counts.get('error', 0)} errors, "
           f"{counts.get('lost', 0)} lost; {n_new} flown now, {n_skipped} already done")
    return SweepResult(success=success, message=msg, out_dir=out_dir, table=table,
                       n_runs=len(specs), n_new=n_new, n_skipped=n_skipped,
                       counts=dict(counts), failures=dict(failures))
