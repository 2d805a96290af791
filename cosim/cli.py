"""The `cosim` command. Thin: it parses arguments, loads a scenario (or a sweep file) and calls
the runner (or the sweep).

Why one long file: it is the command line alone (every subcommand's flags, help and
one-line errors), kept together so that the flags and their help read as one interface.

Exit codes (:mod:`cosim.exitcodes`): 0 the run completed, 1 the flight failed (crash, stall)
or the run hit an error, 2 bad input (scenario, overrides, flags), 130 interrupted by Ctrl-C,
141 stdout's reader went away.
"""

from __future__ import annotations

import argparse
import re
import sys
from datetime import datetime
from pathlib import Path

from cosim import __version__
from cosim.exitcodes import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_HANGUP,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PIPE,
    EXIT_TERMINATED,
)

DEFAULT_MAVLINK_URL = "udpout:127.0.0.1:14550"
STATION_PORT = 8750   # cosim.station.DEFAULT_PORT (not imported: it would load the station)


class _BadInput(Exception):
    """A problem with what the user gave us: printed as one line, exit code 2.

    ``prog`` starts the line (``cosim sweep: error: ...``, as argparse writes a subcommand's).
    """

    def __init__(self, msg: str, prog: str = "cosim"):
        super().__init__(msg)
        self.prog = prog


def _add_run_flags(p: argparse.ArgumentParser, replay: bool = False) -> None:
    p.add_argument("--out", metavar="DIR",
                   help=("replay folder (default: RUN_DIR/replay-<timestamp>/)" if replay else
                         "run folder (default: runs/<scenario>-<timestamp>/)")
                        + "; refused when it holds a run's files, unless --force")
    p.add_argument("--force", action="store_true",
                   help="replace the files of a previous run in --out (they are deleted "
                        "first, so the folder holds one run) and an existing --rrd FILE")
    p.add_argument("--realtime", action="store_true",
                   help="pace the simulation to the wall clock (live ground stations, a "
                        "human pilot); reports when it cannot keep up")
    p.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bar, and the result line only when the run did not "
                        "complete")
    p.add_argument("--no-png", action="store_true", help="do not draw summary.png")
    rr = p.add_argument_group("Rerun recording and viewer")
    rr.add_argument("--rrd", metavar="FILE", type=Path,
                    help="write the Rerun recording here (default: recording.rrd in the run "
                         "folder); refused when FILE exists, unless --force")
    rr.add_argument("--no-rrd", action="store_true", help="do not write a Rerun recording")
    rr.add_argument("--spawn", action="store_true", help="open a local Rerun viewer, live")
    rr.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer")
    rr.add_argument("--serve", action="store_true",
                    help="serve a Rerun web viewer on localhost and print its address; it "
                         "stays up after the run until Ctrl-C")
    if replay:
        return
    mv = p.add_argument_group("MAVLink ground stations")
    mv.add_argument("--mavlink", metavar="URL", nargs="?", action="append",
                    const=DEFAULT_MAVLINK_URL,
                    help=f"show the team to ground stations over MAVLink and take pilot "
                         f"commands from them (repeatable; default URL {DEFAULT_MAVLINK_URL}; "
                         f"the next word is the URL only when it reads MODE:HOST:PORT, so "
                         f"`--mavlink SCENARIO` keeps the scenario)")
    mv.add_argument("--mavlink-key", metavar="PASSPHRASE|FILE",
                    help="MAVLink 2 signing: only signed control messages are accepted (an "
                         "empty key is refused)")
    mv.add_argument("--gcs-sysid", metavar="N", type=int, default=None,
                    help="system id of the pilot's ground station (default 255)")
    st = p.add_argument_group("pilot station in a web browser (docs/station.md)")
    st.add_argument("--station", metavar="[HOST:]PORT", nargs="?", const=str(STATION_PORT),
                    help=f"serve the pilot station (needs --realtime); it prints its address "
                         f"with the control token (default 127.0.0.1:{STATION_PORT}; PORT 0: "
                         f"a free port; the next word is the address only when it reads "
                         f"[HOST:]PORT)")
    st.add_argument("--station-hz", metavar="HZ", type=float, default=20.0,
                    help="the station's display rate, frames per simulated second (divides "
                         "the guidance rate; default 20)")


def _add_scenario_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="overrides", metavar="KEY=VALUE", action="append",
                   default=[], help="override a scenario key, e.g. --set duration=60 "
                                    "--set aircraft.0.model=aerosonde (repeatable)")
    p.add_argument("--duration", metavar="S", type=float,
                   help="simulated duration, s (short for --set duration=S)")
    p.add_argument("--seed", metavar="N", type=int, help="seed (short for --set seed=N)")
    p.add_argument("--fdm", choices=("jsbsim", "planar"),
                   help="truth model (short for --set fdm=...)")


def _overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` overrides, then the shortcuts' (which therefore win)."""
    out = list(args.overrides)
    if args.duration is not None:
        out.append(f"duration={args.duration!r}")
    if args.seed is not None:
        out.append(f"seed={args.seed}")
    if args.fdm:
        out.append(f"fdm={args.fdm}")
    return out


_EPILOG = (f"Exit codes: {EXIT_OK} ok, {EXIT_FAILED} the flight failed (or a replay differs), "
           f"{EXIT_BAD_INPUT} bad input, {EXIT_INTERRUPTED} interrupted by Ctrl-C (SIGINT), "
           f"{EXIT_TERMINATED} by SIGTERM, {EXIT_HANGUP} by SIGHUP (the run's folder is "
           f"complete in each case), {EXIT_PIPE} stdout's reader went away.")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cosim",
        description="Fly a team of JSBSim UAVs with a switching-time leader-selection advisor.",
        epilog=_EPILOG)
    parser.add_argument("--version", action="version", version=f"cosim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # each subcommand's parser, to report an error with that subcommand's usage (main)
    parser.subcommands = sub.choices

    p = sub.add_parser("run", help="fly a scenario end to end and write a run folder",
                       epilog=_EPILOG,
                       description="Fly SCENARIO (a built-in name or a TOML file; default "
                                   "survey) and write telemetry, advisor tables, events, "
                                   "the resolved scenario, summary.json and summary.png.")
    p.add_argument("scenario", nargs="?", default="survey", metavar="SCENARIO",
                   help="built-in scenario name (see `cosim list`) or a scenario file")
    _add_scenario_flags(p)
    _add_run_flags(p)

    sub.add_parser("list", help="list built-in scenarios, mission paths and aircraft",
                   description="List the built-in scenarios, mission paths and aircraft.")

    p = sub.add_parser("show", help="print a built-in scenario's TOML (to copy and edit)",
                       description="Print a built-in scenario's TOML file.")
    p.add_argument("name", metavar="NAME")

    p = sub.add_parser("validate", help="check a scenario file without flying it",
                       description="Validate a scenario file (and overrides); prints OK or "
                                   "one line naming the problem (exit 2).")
    p.add_argument("file", metavar="FILE")
    _add_scenario_flags(p)

    p = sub.add_parser("replay", help="fly a run again from its folder, exactly",
                       epilog=_EPILOG,
                       description="Re-fly RUN_DIR from its scenario.toml and recorded pilot "
                                   "commands and check that the telemetry is identical "
                                   "(exit 1 if it is not).")
    p.add_argument("run_dir", metavar="RUN_DIR", type=Path)
    _add_run_flags(p, replay=True)

    p = sub.add_parser("view", help="open a run's Rerun recording",
                       description="Open RUN_DIR/recording.rrd (or an .rrd file) in the Rerun "
                                   "viewer.")
    p.add_argument("target", metavar="RUN_DIR_OR_RRD", type=Path)
    p.add_argument("--web", action="store_true",
                   help="serve the web viewer (on 127.0.0.1 unless --host)")
    p.add_argument("--host", metavar="IP", default="127.0.0.1",
                   help="address the web viewer listens on (default 127.0.0.1, this machine "
                        "only; 0.0.0.0 opens it to the network)")

    p = sub.add_parser("report", help="redraw a run folder's summary.png",
                       description="Redraw summary.png from RUN_DIR's tables.")
    p.add_argument("run_dir", metavar="RUN_DIR", type=Path)

    p = sub.add_parser(
        "sweep", help="Monte-Carlo sweep of a scenario (local pool or Dask)", epilog=_EPILOG,
        description="Fly every run of a sweep file (or a built-in sweep) and write "
                    "results.parquet, report.md and plots. Rerunning into the same folder "
                    "resumes.")
    p.add_argument("sweep", nargs="?", help="sweep file (TOML) or built-in sweep name")
    p.add_argument("--out", metavar="DIR", help="sweep folder (default sweeps/<name>)")
    p.add_argument("--runs", type=int, metavar="N",
                   help="number of samples instead of the file's `runs` (try a sweep small "
                        "first; a larger N later extends the same folder)")
    p.add_argument("--dask", metavar="ADDRESS", help="'local' for a Dask LocalCluster, or the "
                   "address of a running scheduler (tcp://HOST:PORT)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes for the local pool or --dask local (default: all "
                        "cores)")
    p.add_argument("--keep-runs", action="store_true",
                   help="write a full run folder per run under DIR/runs/")
    p.add_argument("--max-retries", type=int, default=None, metavar="N",
                   help="resubmit a run whose worker died at most N times (default 2; local "
                        "pool and --dask local)")
    p.add_argument("--retry-failed", action="store_true",
                   help="on resume, fly again the runs recorded as error or lost")
    p.add_argument("--no-report", action="store_true", help="skip report.md and plots")
    p.add_argument("--list", action="store_true", help="list the built-in sweeps and exit")
    p.add_argument("--show", action="store_true",
                   help="print the sweep file (built-in or not) and its plan size, and exit")
    return parser


# ------------------------------------------------------------------------------------------


def _err(msg: str, prog: str = "cosim") -> None:
    print(f"{prog}: error: {msg}", file=sys.stderr)


def _default_out(parent: Path, name: str) -> Path:
    """``parent/<name>-<timestamp>``, with ``-2``, ``-3``... when that exists already."""
    base = parent / f"{name}-{datetime.now():%Y%m%d-%H%M%S}"
    out, i = base, 1
    while out.exists():
        i += 1
        out = base.with_name(f"{base.name}-{i}")
    return out


def _out_arg(args: argparse.Namespace) -> Path | None:
    """``--out`` as a Path (None when not given); an empty name is refused (it would write
    the run's files loose into the current folder)."""
    if args.out is None:
        return None
    if not args.out.strip():
        raise _BadInput("--out: empty folder name")
    return Path(args.out)


def _run_files() -> tuple[str, ...]:
    """The names of every file a run writes into its folder."""
    from cosim.sinks.mavlink_tlog import TLOG_NAME
    from cosim.sinks.tables import TablesSink

    return (*TablesSink.FILES, "recording.rrd", TLOG_NAME)


def _check_out(out: Path, rrd: Path | None, force: bool) -> None:
    """Refuse to overwrite: a folder holding a previous run's files, an existing ``--rrd``
    file, or an ``--rrd`` that names one of the run's own files. With ``force`` the previous
    run's files are deleted (the folder then holds one run, not a mix of two)."""
    if out.exists() and not out.is_dir():
        raise _BadInput(f"--out {out}: exists and is not a folder")
    names = _run_files()
    if rrd is not None:
        if rrd.is_dir():
            raise _BadInput(f"--rrd {rrd}: is a folder")
        if rrd.resolve().parent == out.resolve() and rrd.name in names and \
                rrd.name != "recording.rrd":
            raise _BadInput(f"--rrd {rrd}: is one of the run's own files")
        if rrd.exists() and not force:
            raise _BadInput(f"--rrd {rrd}: exists; choose another name or add --force")
    held = [f for f in names if (out / f).exists()] if out.is_dir() else []
    if held and not force:
        raise _BadInput(f"--out {out}: holds a previous run's files ({', '.join(held)}); "
                        f"choose another folder or add --force")
    for f in held:
        try:
            (out / f).unlink()
        except OSError as exc:
            raise _BadInput(f"--out {out}: cannot replace {f}: {exc.strerror}") from None


def _where_line(args: argparse.Namespace, out: Path) -> str:
    """One line: where MAVLink goes and where the Rerun viewer is ("" with neither)."""
    parts = []
    for url in getattr(args, "mavlink", None) or []:
        mode, _, addr = url.partition(":")
        parts.append(f"MAVLink {url} (sends to a ground station listening at {addr})"
                     if mode.lower() == "udpout" else
                     f"MAVLink {url} (listens at {addr}; ground stations send there first)")
    if args.spawn:
        parts.append("Rerun viewer: a native window, spawned")
    if args.connect:
        parts.append(f"Rerun viewer: streaming to {args.connect}")
    if args.serve:
        parts.append("Rerun web viewer: its address printed as it starts")
    if not parts:
        return ""
    rrd = None if args.no_rrd else (args.rrd or out / "recording.rrd")
    return "cosim: " + "; ".join(parts) + (f"; recording -> {rrd}" if rrd else "")


def _check_display() -> None:
    """``--spawn`` needs a display to open the viewer's window on: without one (no DISPLAY
    or WAYLAND_DISPLAY on Linux) it is refused before anything starts, instead of a viewer
    that fails with log lines while the run streams to nobody."""
    import os

    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        raise _BadInput("--spawn: no display to open the Rerun viewer on (DISPLAY and "
                        "WAYLAND_DISPLAY are unset); use --serve for a web viewer, or "
                        "`cosim view RUN_DIR` later on a machine with a display")


def _sinks(args: argparse.Namespace, out: Path, rate_hz: float,
           guidance_hz: float) -> tuple[list, list]:
    """Rerun and MAVLink sinks from the flags; modules are imported only when needed."""
    sinks: list = []
    notes: list[str] = []
    explicit_rr = bool(args.rrd or args.spawn or args.connect or args.serve)
    if args.no_rrd and args.rrd:
        raise _BadInput("--rrd and --no-rrd contradict each other")
    if not args.no_rrd or explicit_rr:
        try:
            from cosim.sinks.rerun import RerunSink
        except ImportError as exc:
            if explicit_rr:
                raise _BadInput(f"Rerun output is not available: {exc}") from None
            notes.append(f"no Rerun recording (cosim.sinks.rerun unavailable: {exc})")
        else:
            if args.spawn:
                _check_display()
            rrd = None if args.no_rrd else (args.rrd if args.rrd else out / "recording.rrd")
            if rrd is not None and args.rrd is not None:
                args.rrd.parent.mkdir(parents=True, exist_ok=True)
            try:
                sinks.append(RerunSink(rrd, spawn=args.spawn, connect_url=args.connect,
                                       serve=args.serve, rate_hz=rate_hz))
            except ValueError as exc:
                raise _BadInput(str(exc)) from None
    urls = getattr(args, "mavlink", None)
    key_text = getattr(args, "mavlink_key", None)   # "" too: an unset $MAVLINK_KEY
    if urls or key_text is not None or getattr(args, "gcs_sysid", None) is not None:
        if not urls:
            raise _BadInput("--mavlink-key and --gcs-sysid need --mavlink")
        try:
            from cosim.sinks.mavlink import MavlinkBridge
        except ImportError as exc:
            raise _BadInput(f"MAVLink output is not available: {exc}") from None
        key = None
        if key_text is not None:   # an empty key is refused, never taken as "no signing"
            try:
                from cosim.sinks.mavlink_frames import load_signing_key

                key = load_signing_key(key_text)
            except ImportError as exc:
                raise _BadInput(f"MAVLink signing is not available: {exc}") from None
            except (ValueError, OSError) as exc:
                raise _BadInput(f"--mavlink-key: {exc}") from None
        sysid = 255 if args.gcs_sysid is None else args.gcs_sysid
        if not 1 <= sysid <= 255:
            raise _BadInput(f"--gcs-sysid {sysid}: expected 1..255")
        try:
            # at the guidance rate: the bridge paces each message itself on simulation time
            sinks.append(MavlinkBridge(list(urls), signing_key=key, gcs_sysid=sysid,
                                       rate_hz=guidance_hz))
        except ValueError as exc:
            raise _BadInput(f"--mavlink: {exc}") from None
    if getattr(args, "station", None) is not None:
        sinks.append(_station(args))
    return sinks, notes


def _station(args: argparse.Namespace):
    """The pilot station's sink from ``--station [HOST:]PORT`` and ``--station-hz``."""
    if not args.realtime:
        raise _BadInput("--station needs --realtime (a pilot flies in real time)")
    try:
        import aiohttp  # noqa: F401  (the station's server)

        from cosim.station import StationSink, parse_address
    except ImportError as exc:
        raise _BadInput(f"the pilot station is not available: {exc}") from None
    try:
        host, port = parse_address(args.station)
        return StationSink(host, port, rate_hz=args.station_hz)
    except ValueError as exc:
        raise _BadInput(f"--station: {exc}" if not str(exc).startswith("--") else str(exc)
                        ) from None


#: Wall seconds before the first tick after which the terminal is told that kernels compile.
_COMPILE_NOTICE_S = 3.0


class _ProgressBar:
    """A rich progress bar on stderr when it is a terminal; nothing otherwise. Unless quiet,
    a line says so when the flight has not started after _COMPILE_NOTICE_S (the compiled
    kernels load before the first tick, and a first run compiles them)."""

    def __init__(self, enabled: bool, duration: float):
        self.enabled = enabled and sys.stderr.isatty()
        self._notice = None
        if enabled:
            import threading

            self._notice = threading.Timer(_COMPILE_NOTICE_S, self._compiling)
            self._notice.daemon = True
        self._p = None
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._p = Progress(TextColumn("[bold]t = {task.completed:7.1f} s"), BarColumn(),
                               TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
                               console=Console(stderr=True), transient=True)
            self._task = self._p.add_task("run", total=duration, info="")

    def _compiling(self) -> None:
        self.say("cosim: loading the compiled numba kernels; the first run after an install "
                 "compiles them (a few minutes on 2 cores), later runs load them in seconds")

    def __enter__(self):
        if self._p is not None:
            self._p.start()
        if self._notice is not None:
            self._notice.start()
        return self

    def __exit__(self, *exc):
        if self._notice is not None:
            self._notice.cancel()
        if self._p is not None:
            self._p.stop()

    def __call__(self, pr) -> None:
        if self._notice is not None:
            self._notice.cancel()   # flying: the kernels are loaded
        if self._p is None:
            return
        self._p.update(self._task, completed=pr.t, info=_progress_text(pr))

    def say(self, line: str) -> None:
        """``line`` on stderr, above the bar when there is one."""
        if self._p is not None:
            self._p.console.print(line, markup=False, highlight=False)
        else:
            print(line, file=sys.stderr, flush=True)


def _progress_text(pr) -> str:
    """The progress line's text after the bar: real-time factor, ETA, leader, suggestion;
    the stage once the flight is over ("writing outputs")."""
    if pr.stage != "flying":
        return f"{pr.stage}..."
    lead = f"leader {pr.leader}{' (pilot)' if pr.pilot_flown else ''}"
    return (f"x{pr.realtime_factor:5.1f} real time  ETA {_eta(pr)}  {lead}  "
            f"{pr.suggestion}").rstrip()


def _eta(pr) -> str:
    """Wall time left at the run's pace so far, as [h:]mm:ss; "--:--" before it is known."""
    import math

    rf = pr.realtime_factor
    if not (math.isfinite(rf) and rf > 0):
        return "--:--"
    left = round(max(pr.duration - pr.t, 0.0) / rf)
    h, rest = divmod(left, 3600)
    return (f"{h}:" if h else "") + f"{rest // 60:02d}:{rest % 60:02d}"


class _TerminalWarnings:
    """A sink showing the first ``warning`` event of each topic (``data.topic``: advisor,
    pilot_actions, realtime; else the message) on the terminal as it happens; the rest are
    in events.jsonl only, so a warning repeated every tick is one line."""

    #: Takes no ticks: a sink that sets ``telemetry_log`` is handed the run's log at its rate
    #: (the tables' own, at the same rate) instead of a Snapshot per tick, and ignores it.
    telemetry_log = True

    def __init__(self, rate_hz: float, say):
        self.rate_hz = float(rate_hz)
        self._say = say
        self._seen: set[str] = set()

    def start(self, run, queue) -> None:
        pass

    def on_log(self, log) -> None:
        pass

    def on_advice(self, t, suggestion) -> None:
        pass

    def on_event(self, ev) -> None:
        if ev.kind != "warning":
            return
        topic = str(ev.data.get("topic", ev.message))
        if topic in self._seen:
            return
        self._seen.add(topic)
        self._say(f"cosim: warning: t = {ev.t:.1f} s: {ev.message} (shown once; every one "
                  f"is in events.jsonl)")

    def close(self, summary) -> None:
        pass


def _fly(args: argparse.Namespace, sc, out: Path, pilot_commands=None,
         stop_at_s: float | None = None) -> tuple[int, list]:
    """Fly ``sc`` into ``out``; returns the exit code and the sinks (closed)."""
    from cosim.interrupts import held
    from cosim.runner import build

    _check_out(out, args.rrd, args.force)
    sinks, notes = _sinks(args, out, sc.rates.output_hz, sc.rates.guidance_hz)
    if not args.quiet:
        for n in notes:
            print(f"cosim: note: {n}", file=sys.stderr)
        where = _where_line(args, out)
        if where:
            print(where, file=sys.stderr)
    bar = _ProgressBar(not args.quiet, sc.duration)
    shown = [] if args.quiet else [_TerminalWarnings(sc.rates.output_hz, bar.say)]
    try:
        sim = build(sc, out_dir=out, sinks=[*sinks, *shown], realtime=args.realtime,
                    plot=not args.no_png, pilot_commands=pilot_commands,
                    progress=None, stop_at_s=stop_at_s)
    except ValueError as exc:
        raise _BadInput(str(exc)) from None
    sim.progress = None if args.quiet else bar
    with bar:
        try:
            result = sim.run()
        except ValueError as exc:        # a sink could not start: nothing was flown
            raise _BadInput(str(exc)) from None
    # reported whole: a signal repeated now is dropped after an interrupted run, and takes
    # effect after the report otherwise (cosim.interrupts)
    with held(deliver=result.status != "interrupted"):
        if result.status == "error" and sim.error is not None:
            import traceback

            traceback.print_exception(sim.error, file=sys.stderr)
        s = result.summary
        behind = s.get("max_behind_realtime_s") or 0.0
        if not args.quiet or result.exit_code:
            n_sw, n_lc = s["suggestions"], s["leader_changes"]
            line = (f"{result.status}: {result.message}; cost integral "
                    f"{s['cost_integral_m2s']:.4g} m^2 s, {n_sw} \"switch now\" "
                    f"suggestion{'' if n_sw == 1 else 's'} ({s['suggestions_accepted']} accepted), "
                    f"{n_lc} leader change{'' if n_lc == 1 else 's'}, "
                    f"x{(s['realtime_factor'] or 0):.1f} real time"
                    + (f" (up to {behind:.2f} s behind it)" if args.realtime and behind > 0.25
                       else "") + f" -> {out}")
            print(line, file=sys.stderr if result.exit_code else sys.stdout)
    return result.exit_code, sim.sinks


def _keep_serving(sinks: list, code: int) -> None:
    """With --serve, keep the web viewer up after the run until Ctrl-C (else it would vanish
    with the process); then finish the served recording. Not after an interrupted run."""
    import time

    served = [s for s in sinks if getattr(s, "web_url", None) and hasattr(s, "stop_serving")]
    if not served:
        return
    if code in (EXIT_INTERRUPTED, EXIT_TERMINATED, EXIT_HANGUP):
        for s in served:
            s.stop_serving()
        return
    try:
        print(f"cosim: the run has ended; serving the Rerun web viewer at {served[0].web_url} "
              f"until Ctrl-C", file=sys.stderr, flush=True)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        for s in served:
            s.stop_serving()


def _cmd_run(args: argparse.Namespace) -> int:
    from cosim.scenario import ScenarioError, load_scenario

    out = _out_arg(args)
    try:
        sc = load_scenario(args.scenario, _overrides(args))
    except ScenarioError as exc:
        raise _BadInput(str(exc)) from None
    out = out or _default_out(Path("runs"), sc.name)
    code, sinks = _fly(args, sc, out)
    _keep_serving(sinks, code)
    return code


def _cmd_replay(args: argparse.Namespace) -> int:
    from cosim.scenario import ScenarioError, load_scenario
    from cosim.sinks.tables import read_pilot_commands

    run_dir = args.run_dir
    out = _out_arg(args)
    if not (run_dir / "scenario.toml").is_file():
        raise _BadInput(f"{run_dir}: not a cosim run folder (no scenario.toml)")
    ref = _reference_telemetry(run_dir)    # before flying: a replay needs something to check
    cut = _interrupted_at(run_dir)
    try:
        sc = load_scenario(run_dir / "scenario.toml")
        commands = read_pilot_commands(run_dir)
    except (ScenarioError, ValueError) as exc:
        raise _BadInput(str(exc)) from None
    if cut is not None and not args.quiet:
        print(f"replay: {run_dir} was interrupted at t = {cut:g} s; replaying up to there",
              file=sys.stderr)
    out = out or _default_out(run_dir, "replay")
    # an interrupted run is replayed up to the tick where it stopped, that tick flown as it
    # was (the scenario's duration unchanged: its last tick would not be guided)
    code, sinks = _fly(args, sc, out, pilot_commands=commands, stop_at_s=cut)
    try:
        return _compare_replay(run_dir, ref, out, code, interrupted=cut is not None)
    finally:
        _keep_serving(sinks, code)


def _interrupted_at(run_dir: Path) -> float | None:
    """Simulation time at which the run in ``run_dir`` was interrupted, or None."""
    import json

    try:
        s = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        flown = float(s["duration_flown_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return flown if s.get("status") == "interrupted" else None


def _read_telemetry(f: Path):
    """The table in ``f``; ValueError (one line) when it is missing or unreadable."""
    import pyarrow.parquet as pq

    if not f.is_file():
        raise ValueError(f"{f}: missing")
    try:
        return pq.read_table(f)
    except Exception as exc:     # pyarrow's errors (ArrowInvalid, OSError) on a cut file
        raise ValueError(f"{f}: unreadable ({str(exc).splitlines()[0]})") from None


def _reference_telemetry(run_dir: Path):
    """The telemetry a replay of ``run_dir`` is compared with; bad input when there is none
    (nothing would be checked) or it cannot be read (a truncated file)."""
    if not (run_dir / "telemetry.parquet").is_file():
        raise _BadInput(f"{run_dir}: no telemetry.parquet to compare a replay with")
    try:
        ref = _read_telemetry(run_dir / "telemetry.parquet")
    except ValueError as exc:
        raise _BadInput(str(exc)) from None
    if ref.num_rows == 0:    # a run interrupted before its first output tick
        raise _BadInput(f"{run_dir / 'telemetry.parquet'}: no rows to compare a replay with")
    return ref


def _compare_replay(run_dir: Path, ref, out: Path, code: int, interrupted: bool = False) -> int:
    from cosim.sinks.tables import tables_identical

    try:
        new = _read_telemetry(out / "telemetry.parquet")
    except ValueError as exc:
        print(f"replay: no telemetry to compare: {exc}", file=sys.stderr)
        return code or EXIT_FAILED
    if new.num_rows < ref.num_rows and code:
        ref = ref.slice(0, new.num_rows)  # the replay stopped early: compare what it flew
    if new.num_rows > ref.num_rows and interrupted:
        new = new.slice(0, ref.num_rows)  # the original stopped between output ticks
    same, why = tables_identical(ref, new)
    if same:
        print(f"replay: telemetry identical to {run_dir} ({new.num_rows} rows) -> {out}")
        return code
    print(f"replay: telemetry DIFFERS from {run_dir}: {why}", file=sys.stderr)
    return code or EXIT_FAILED


def _cmd_list(args: argparse.Namespace) -> int:
    import tomllib

    from cosim.resources import aircraft_dir, mission_paths_dir
    from cosim.scenario import builtin_scenarios

    print("Scenarios (cosim run NAME; cosim show NAME):")
    for name, f in builtin_scenarios().items():
        try:
            desc = tomllib.loads(f.read_text(encoding="utf-8")).get("description", "")
        except (OSError, tomllib.TOMLDecodeError):
            desc = "(unreadable)"
        print(f"  {name:22s} {desc}")
    print("Mission paths (mission.path = NAME):")
    try:
        for f in sorted(mission_paths_dir().glob("*.toml")):
            try:
                desc = tomllib.loads(f.read_text(encoding="utf-8")).get("description", "")
            except (OSError, tomllib.TOMLDecodeError):
                desc = "(unreadable)"
            print(f"  {f.stem:22s} {desc}")
    except FileNotFoundError as exc:
        print(f"  ({exc})")
    print("Aircraft (aircraft.N.model = NAME):")
    try:
        for d in sorted(p for p in aircraft_dir().iterdir() if p.is_dir()):
            print(f"  {d.name}")
    except FileNotFoundError as exc:
        print(f"  ({exc})")
    return EXIT_OK


def _cmd_show(args: argparse.Namespace) -> int:
    from cosim.scenario import builtin_scenarios

    b = builtin_scenarios()
    if args.name not in b:
        raise _BadInput(f"show: no built-in scenario {args.name!r} (built-in: "
                        f"{', '.join(b)})")
    sys.stdout.write(b[args.name].read_text(encoding="utf-8"))
    return EXIT_OK


def _cmd_validate(args: argparse.Namespace) -> int:
    from cosim.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(args.file, _overrides(args))
    except ScenarioError as exc:
        raise _BadInput(str(exc)) from None
    from cosim.assemble import assemble

    try:  # what a run builds before it flies: the path's geometry (fillets that fit, no
        # reversals), the rates, the advisor's settings, the aircraft models' envelopes
        assemble(sc)
    except ValueError as exc:
        raise _BadInput(f"{args.file}: {exc}") from None
    print(f"OK: {sc.name}: {sc.n_vehicles} UAVs, {sc.duration:g} s, fdm {sc.fdm}, "
          f"{len(sc.pilot.actions)} pilot actions"
          + (", advice-following pilot" if sc.pilot.advice else ""))
    return EXIT_OK


def _cmd_view(args: argparse.Namespace) -> int:
    try:
        from cosim.sinks.rerun import view
    except ImportError as exc:
        raise _BadInput(f"the Rerun viewer is not available: {exc}") from None
    try:
        return view(args.target, web=args.web, host=args.host)
    except ValueError as exc:
        raise _BadInput(str(exc)) from None


def _cmd_report(args: argparse.Namespace) -> int:
    from cosim.report import summary_png

    if not (args.run_dir / "telemetry.parquet").is_file():
        raise _BadInput(f"{args.run_dir}: no telemetry.parquet")
    try:
        print(summary_png(args.run_dir))
    except ValueError as exc:          # unreadable or empty tables (pyarrow errors included)
        raise _BadInput(str(exc)) from None
    return EXIT_OK


def _cmd_sweep(args: argparse.Namespace) -> int:
    """``cosim sweep``: 0 every run has a row (flight failures are results, counted in the
    report), 1 some runs ended in an error or were lost, 2 bad input, 130 interrupted (rerun
    the same command to resume)."""
    import contextlib
    import tomllib

    from cosim.sweep import builtin_sweeps, load_sweep, run_sweep

    prog = "cosim sweep"
    if args.list:
        for name, path in builtin_sweeps().items():
            desc = ""
            with contextlib.suppress(Exception):
                desc = tomllib.loads(path.read_text(encoding="utf-8")).get("description", "")
            print(f"{name:24s} {desc}")
        return EXIT_OK
    if not args.sweep:
        raise _BadInput("give a sweep file or a built-in sweep name (--list)", prog)
    if args.out is not None and not args.out.strip():
        raise _BadInput("--out: empty folder name", prog)
    try:
        sweep = load_sweep(args.sweep, runs=args.runs)
        if args.show:
            print(sweep.text, end="" if sweep.text.endswith("\n") else "\n")
            print(f"# {sweep.n_runs} runs = {sweep.runs} samples x {sweep.n_cells} grid "
                  f"cells x {sweep.n_pairs} pair members")
            return EXIT_OK
        out = Path(args.out) if args.out is not None else Path("sweeps") / sweep.name
        res = run_sweep(sweep, out, dask=args.dask, workers=args.workers,
                        keep_runs=args.keep_runs, max_retries=args.max_retries,
                        retry_failed=args.retry_failed, progress=sys.stderr.isatty(),
                        report=not args.no_report)
    except ValueError as exc:       # SweepError (a ValueError) included
        raise _BadInput(str(exc), prog) from None
    except OSError as exc:          # e.g. an --out that cannot be created or written
        where = f"{exc.filename}: " if exc.filename else ""
        raise _BadInput(f"{where}{exc.strerror or exc}", prog) from None
    except KeyboardInterrupt as exc:
        from cosim.interrupts import exit_code_of, signal_name

        print(f"{prog}: interrupted ({signal_name(exc)}); rerun the same command to resume",
              file=sys.stderr)
        return exit_code_of(exc)
    print(res.message)
    print(f"results: {res.out_dir / 'results.parquet'}")
    if not args.no_report:
        print(f"report:  {res.out_dir / 'report.md'}")
    return EXIT_OK if res.success else EXIT_FAILED


def _mavlink_url_attached(argv: list[str]) -> list[str]:
    """``--mavlink [URL]``: the next word is its URL only when it reads ``MODE:...`` (every
    MAVLink URL does); else the default URL is attached, so ``cosim run --mavlink survey``
    keeps ``survey`` as the scenario instead of taking it as the URL."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            out.extend(argv[i:])
            break
        if a == "--mavlink":
            nxt = argv[i + 1] if i + 1 < len(argv) else ""
            if re.match(r"^[A-Za-z]+:", nxt):
                out.append(f"--mavlink={nxt}")
                i += 2
                continue
            a = f"--mavlink={DEFAULT_MAVLINK_URL}"
        out.append(a)
        i += 1
    return out


def _station_address_attached(argv: list[str]) -> list[str]:
    """``--station [ADDRESS]``: the next word is its address only when it reads
    ``[HOST:]PORT``, so ``cosim run --station survey`` keeps ``survey`` as the scenario."""
    out: list[str] = []
    for i, a in enumerate(argv):
        if a == "--":
            return out + argv[i:]
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if a == "--station" and not re.match(r"^(\S*:)?\d+$", nxt):
            a = f"--station={STATION_PORT}"
        out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = _station_address_attached(
        _mavlink_url_attached(list(sys.argv[1:] if argv is None else argv)))
    args, extra = parser.parse_known_args(argv)
    if extra:   # reported by the subcommand's parser, with its usage (exits 2)
        parser.subcommands.get(args.command, parser).error(
            f"unrecognized arguments: {' '.join(extra)}")
    if args.command is None:
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    handlers = {"run": _cmd_run, "list": _cmd_list, "show": _cmd_show,
                "validate": _cmd_validate, "replay": _cmd_replay, "view": _cmd_view,
                "report": _cmd_report, "sweep": _cmd_sweep}
    handler = handlers[args.command]
    from cosim.interrupts import ending_signals, exit_code_of, signal_name

    try:
        with ending_signals():   # SIGTERM and SIGHUP end a run as Ctrl-C does
            return _quiet_on_broken_pipe(lambda: handler(args))
    except _BadInput as exc:
        _err(str(exc), exc.prog)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as exc:
        _err(f"interrupted ({signal_name(exc)})")
        return exit_code_of(exc)


def _quiet_on_broken_pipe(call) -> int:
    """``call()``; when the reader of stdout has gone (``cosim list | head``), exit quietly
    with 141, the status of a process ended by SIGPIPE, as the shell's own tools do: no
    traceback, and nothing more is written to the closed pipe (Python would try again when
    it flushes stdout at exit)."""
    try:
        return call()
    except BrokenPipeError:
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return EXIT_PIPE
