"""Helpers for the pilot station's browser tests and tools/bench_station.py: a ``cosim run
--station`` in a child process, and Debian's Chromium driven by Playwright.

A uniquely named module (not conftest) so that tests and the benchmark import it."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
#: Headless, and nothing that reaches the network (updates, sync, QUIC probes).
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
#: Safety net for the first start of a run: a fresh copy compiles the numba kernels first.
START_TIMEOUT_S = 900.0
#: Safety net for waiting on a condition in the page (never a speed assertion).
WAIT_MS = 60_000

#: The paper's role colours as the page draws them (rgb).
RED, GREEN, BLUE = (214, 39, 40), (44, 160, 44), (31, 119, 180)
ROLE_RGB = {"leader": RED, "follower": GREEN, "pilot": BLUE}


def missing() -> str | None:
    """Why the browser tests cannot run here, or None."""
    if not Path(CHROMIUM).is_file():
        return f"{CHROMIUM} missing (apt-get install chromium; .ci/run installs it)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright missing (pip install -e '.[test]')"
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        return "aiohttp missing"
    return None


def launch(playwright):
    """Debian's Chromium (never a downloaded one), headless."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


class StationRun:
    """``cosim run ... --realtime --station 127.0.0.1:0`` in a child process.

    :attr:`url` is the address with the token the run printed; :meth:`interrupt` ends the run
    as Ctrl-C does (the folder is complete) and returns its exit code.
    """

    def __init__(self, scenario: str, out: Path, *extra: str):
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get(
            "PYTHONPATH", ""))
        cmd = [sys.executable, "-m", "cosim", "run", scenario, "--realtime", "--station",
               "127.0.0.1:0", "--out", str(out), "--no-rrd", "--no-png", "--quiet", *extra]
        self.out = out
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._url = threading.Event()
        self.url = ""
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while not self._url.wait(1.0):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise RuntimeError("the run did not print the station's address:\n"
                                   + "".join(self.lines))

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)
            m = re.search(r"pilot station at (http://\S+)", line)
            if m and not self.url:
                self.url = m.group(1)
                self._url.set()

    @property
    def watch_url(self) -> str:
        """The address without the token."""
        return self.url.split("?", 1)[0]

    def interrupt(self, timeout: float = 120.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)


def cosim(*args: str, timeout: float = 600.0) -> subprocess.CompletedProcess:
    """``cosim ARGS`` from this tree, output captured."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get(
        "PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "cosim", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)
