"""Fakes for the Rerun sink tests: a circular mission path, a synthetic flight, advice.

The sink is tested on its own (STYLE.md: fix a component's inputs, check its outputs); the
flight below has the shape of a runner's output at the runner's rates without simulating one.
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.advisor import Prediction, Suggestion
from cosim.sinks import (
    ROLE_FOLLOWER,
    ROLE_LEADER,
    ROLE_PILOT,
    Event,
    RunInfo,
    Snapshot,
    VehicleSample,
)


class CirclePath:
    """p(t) on a circle of radius ``r`` (m) flown at ``v`` (m/s) counter-clockwise."""

    def __init__(self, r: float = 600.0, v: float = 20.0):
        self.r, self.w = r, v / r

    def position(self, t):
        t = np.asarray(t, dtype=float)
        p = np.stack([self.r * np.cos(self.w * t), self.r * np.sin(self.w * t)], axis=-1)
        return p

    def velocity(self, t):
        t = np.asarray(t, dtype=float)
        return self.r * self.w * np.stack([-np.sin(self.w * t), np.cos(self.w * t)], axis=-1)


def run_info(out_dir: Path | None, duration: float, n: int = 3, **kw) -> RunInfo:
    return RunInfo(name="synthetic", out_dir=out_dir, vehicle_ids=tuple(range(1, n + 1)),
                   origin_lat_deg=47.397742, origin_lon_deg=8.545594, origin_alt_m=488.0,
                   path=CirclePath(), spacing_m=60.0, duration_s=duration, fdm="planar",
                   realtime=False, altitude_layers_m={i: 100.0 + 10 * i for i in range(1, n + 1)},
                   areas_of_interest=(((-300.0, 300.0), (-100.0, 300.0), (-100.0, 500.0)),), **kw)


@dataclass
class Script:
    """Who leads when, and what the advisor suggests when (all times in s)."""

    leaders: tuple = ((0.0, 1, False), (20.0, 2, False), (30.0, 2, True), (40.0, 2, False))
    suggest: tuple = ((10.0, 20.0, 2), (45.0, 50.0, 3))   # [start, end) -> best
    switch_now_at: tuple = (19.0,)


def _state(script: Script, t: float):
    leader, pilot = 1, False
    for t0, lid, p in script.leaders:
        if t >= t0 - 1e-9:
            leader, pilot = lid, p
    return leader, pilot


def fly(sink, run: RunInfo, script: Script | None = None, rate_hz: float = 10.0,
        advisor_hz: float = 10.0, K: int = 300, stop_at: float | None = None):
    """Drive ``sink`` through a synthetic flight; returns what was sent (for the checks)."""
    script = script or Script()
    n = len(run.vehicle_ids)
    path = run.path
    sink.start(run, None)
    dt = 1.0 / rate_hz
    ticks = round(run.duration_s * rate_hz)
    adv_every = round(rate_hz / advisor_hz)
    sent = {"suggestions": [], "roles": [], "ticks": []}
    prev = None
    lat0, lon0 = run.origin_lat_deg, run.origin_lon_deg
    for k in range(ticks + 1):
        t = k * dt
        if stop_at is not None and t > stop_at:
            break
        leader, pilot = _state(script, t)
        p = path.position(t)
        vel = path.velocity(t)
        hdg = math.atan2(vel[0], vel[1])
        vs = []
        for i, vid in enumerate(run.vehicle_ids):
            off = 0.0 if vid == leader else run.spacing_m * (1 + (i % 2))
            ang = path.w * t - off / path.r
            e, nn = path.r * math.cos(ang), path.r * math.sin(ang)
            role = (ROLE_PILOT if pilot else ROLE_LEADER) if vid == leader else ROLE_FOLLOWER
            up = run.altitude_layers_m[vid]
            vs.append(VehicleSample(
                id=vid, role=role, east_m=e, north_m=nn, up_m=up,
                lat_deg=lat0 + nn / 111_000.0, lon_deg=lon0 + e / 75_000.0, alt_m=up + 488.0,
                ve_mps=vel[0], vn_mps=vel[1], vu_mps=0.0, roll_rad=0.35, pitch_rad=0.02,
                heading_rad=hdg, airspeed_mps=20.0 + 0.1 * vid, groundspeed_mps=20.0,
                cmd_heading_rad=hdg, cmd_airspeed_mps=20.0, cmd_altitude_m=up))
        pos = np.array([[v.east_m, v.north_m] for v in vs])
        cost = 0.5 * float(np.sum((pos.mean(axis=0) - p) ** 2))
        snap = Snapshot(t=t, vehicles=tuple(vs), leader=leader, pilot_flown=pilot, cost=cost,
                        path_east_m=float(p[0]), path_north_m=float(p[1]))
        sink.on_tick(snap)
        sent["ticks"].append(t)
        roles = tuple(v.role for v in vs)
        if roles != prev:
            sent["roles"].append((t, roles))
            if prev is not None:
                sink.on_event(Event(t=t, kind="leader_change", message=f"leader {leader}",
                                    vehicle=leader))
            prev = roles
        if k % adv_every == 0:
            best = None
            for t0, t1, j in script.suggest:
                if t0 - 1e-9 <= t < t1 - 1e-9 and j != leader:
                    best = j
            now = any(abs(t - s) < 1e-9 for s in script.switch_now_at) and best is not None
            times = t + np.linspace(0.0, 30.0, K)
            preds = {}
            for key in run.vehicle_ids:     # the leader's entry is "stay" (advisor contract)
                shift = 0.0 if key == leader else 5.0 * key
                base = path.position(times)
                preds[key] = Prediction(times, np.repeat(base[:, None, :], n, axis=1)
                                        + shift + np.arange(n)[None, :, None] * 20.0)
            others = [j for j in run.vehicle_ids if j != leader]
            s = Suggestion(t=t, leader=leader, pilot_flown=pilot, best=best,
                           switch_in=None if best is None else 0.0 if now else 4.0,
                           switch_now=now,
                           merits={j: (5.0 if j == best else 0.5) for j in run.vehicle_ids},
                           tau={j: t + 4.0 for j in others}, stay_cost=100.0 + t,
                           candidate_costs={j: 95.0 + t for j in others},
                           phase=2, iterations=1, compute_time=1e-3, predictions=preds)
            sink.on_advice(t, s)
            sent["suggestions"].append((t, best))
            if best is not None:
                sink.on_event(Event(t=t, kind="switch_now" if now else "suggestion",
                                    message=f"switch to {best}", vehicle=best))
    return sent


def rerun_rrd(*args: str | Path) -> subprocess.CompletedProcess:
    """``rerun rrd ARGS...`` with the rerun CLI next to this Python (the SDK's own version)."""
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "rerun"]
    return subprocess.run([*cmd, "rrd", *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    return rerun_rrd("verify", path)


def optimization_check(path: Path) -> tuple[int, int, str]:
    """(lower bound, effective) temporal chunk counts from ``rerun rrd stats`` of ``path``,
    and its whole output (where Rerun warns about an unoptimized recording)."""
    import re

    res = rerun_rrd("stats", path)
    assert res.returncode == 0, res.stderr[-3000:]
    out = res.stdout + res.stderr
    low = re.search(r"theoretical lower bound:\s*([\d\s]+?) chunks", out)
    eff = re.search(r"effective:\s*([\d\s]+?) chunks", out)
    assert low and eff, out[-3000:]
    return int(re.sub(r"\s", "", low[1])), int(re.sub(r"\s", "", eff[1])), out


def read_chunks(path: Path) -> dict[str, list]:
    """entity path -> list of (is_static, {column: values}) per chunk, via Rerun's reader."""
    from rerun.chunk import RrdReader

    out: dict[str, list] = {}
    reader = RrdReader(str(path))
    try:
        chunks = reader.store().stream()
    except RuntimeError:     # a stream saved by `rerun --save` has no footer: scan it whole
        chunks = reader.stream()
    for c in chunks:
        out.setdefault(c.entity_path, []).append((c.is_static, c.to_record_batch().to_pydict()))
    return out
