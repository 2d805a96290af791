"""What summary.png draws, read from a run folder: tables as arrays, per vehicle and per tick.

The run folder's files are described in docs/runner.md ("The run folder"). Telemetry rows are
one per output tick and vehicle; here they are reshaped to ``(ticks, vehicles)`` arrays, so
every panel indexes a vehicle's column instead of masking rows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Envelope", "RunData", "read_run"]

# Columns every panel needs, and the flight-state columns of a JSBSim run.
_RUN_COLUMNS = ("t_s", "id", "role", "leader", "pilot_flown", "east_m", "north_m", "cost_m2",
                "path_east_m", "path_north_m")
_FLIGHT_COLUMNS = ("up_m", "airspeed_mps", "roll_rad", "cmd_altitude_m")


@dataclass(frozen=True)
class Envelope:
    """The limits a vehicle flew within (its aircraft model's, read through cosim's code).

    Attributes
    ----------
    model : str
        Aircraft model name.
    v_min_mps, v_max_mps : float
        Airspeed band guidance commands (``cosim.guidance.GuidanceConfig``), m/s.
    v_stall_mps, v_ne_mps : float
        Stall speed and never-exceed speed (``cosim.aircraft.model_envelope``), m/s.
    bank_limit_rad : float
        The autopilot's bank limit, rad.
    """

    model: str
    v_min_mps: float
    v_max_mps: float
    v_stall_mps: float
    v_ne_mps: float
    bank_limit_rad: float


@dataclass(frozen=True)
class RunData:
    """A run folder's tables, shaped for plotting.

    Attributes
    ----------
    name : str
        Scenario name (the folder's name without a scenario.toml).
    vids : list of int
        Vehicle ids, ascending; column ``j`` of every per-vehicle array is ``vids[j]``.
    t : ndarray, (T,)
        Output tick times, s.
    east, north : ndarray, (T, N)
        ENU positions, m.
    role : ndarray of str, (T, N)
        ``leader``, ``pilot`` or ``follower``.
    leader : ndarray of int, (T,)
        The leading vehicle's id.
    pilot_flown : ndarray of bool, (T,)
    cost : ndarray, (T,)
        L(t), m^2.
    path_east, path_north : ndarray, (T,)
        p(t), m.
    flight : dict of str to ndarray (T, N), or None
        ``up_m``, ``airspeed_mps``, ``roll_rad``, ``cmd_altitude_m`` of a JSBSim run; None for
        the planar backend (it has no attitude, no airspeed of its own, no autopilot).
    adv : dict of str to ndarray (U,), or None
        advisor.parquet's columns; None without advisor rows.
    events : list of dict
        events.jsonl's objects.
    areas : list of list of (east, north)
        Areas of interest.
    k : float or None
        Formation spacing, m.
    envelopes : dict of int to Envelope
        Per vehicle id, for a JSBSim run; empty otherwise.
    status : str or None
        summary.json's status (absent while the run is still being written).
    """

    name: str
    vids: list[int]
    t: np.ndarray
    east: np.ndarray
    north: np.ndarray
    role: np.ndarray
    leader: np.ndarray
    pilot_flown: np.ndarray
    cost: np.ndarray
    path_east: np.ndarray
    path_north: np.ndarray
    flight: dict[str, np.ndarray] | None
    adv: dict[str, np.ndarray] | None
    events: list[dict[str, Any]]
    areas: list[list[tuple[float, float]]]
    k: float | None
    envelopes: dict[int, Envelope]
    status: str | None


def read_run(run_dir: str | Path) -> RunData:
    """Read the run folder ``run_dir`` for summary.png.

    Raises
    ------
    FileNotFoundError
        telemetry.parquet is missing.
    ValueError
        A table is unreadable, lacks a column, has no rows or not one row per vehicle and
        tick; scenario.toml is invalid (cosim.scenario.ScenarioError).
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    run_dir = Path(run_dir)
    tel_file = run_dir / "telemetry.parquet"
    try:
        tel = pq.read_table(tel_file).to_pydict()
    except pa.ArrowException as exc:      # pyarrow's errors are ValueError or OSError
        raise ValueError(f"{tel_file}: unreadable: {exc}") from None
    missing = [c for c in _RUN_COLUMNS if c not in tel]
    if missing:
        raise ValueError(f"{tel_file}: not a cosim telemetry table "
                         f"(no column {', '.join(missing)})")
    if not tel["t_s"]:
        raise ValueError(f"{tel_file}: no rows to draw")

    sc = None
    if (run_dir / "scenario.toml").is_file():
        from cosim.scenario import load_scenario

        sc = load_scenario(run_dir)
    jsbsim = sc is not None and sc.fdm == "jsbsim"
    if jsbsim:
        missing = [c for c in _FLIGHT_COLUMNS if c not in tel]
        if missing:
            raise ValueError(f"{tel_file}: a JSBSim run's table without column "
                             f"{', '.join(missing)}")

    t_rows = np.asarray(tel["t_s"], dtype=float)
    ids = np.asarray(tel["id"], dtype=int)
    vids = sorted(set(ids.tolist()))
    n = len(vids)
    order = np.lexsort((ids, t_rows))
    if ids.size % n or not np.array_equal(ids[order].reshape(-1, n),
                                          np.broadcast_to(vids, (ids.size // n, n))):
        raise ValueError(f"{tel_file}: not one row per vehicle and tick")

    def grid(name: str, dtype: Any = float) -> np.ndarray:
        return np.asarray(tel[name], dtype=dtype)[order].reshape(-1, n)

    adv_file = run_dir / "advisor.parquet"
    adv = None
    if adv_file.is_file():
        try:
            cols = pq.read_table(adv_file).to_pydict()
        except pa.ArrowException as exc:
            raise ValueError(f"{adv_file}: unreadable: {exc}") from None
        if cols.get("t_s"):
            adv = {c: np.asarray(v) for c, v in cols.items()}
    events = []
    ev_file = run_dir / "events.jsonl"
    if ev_file.is_file():
        for i, line in enumerate(ev_file.read_text(encoding="utf-8").splitlines(), 1):
            if line.strip():
                try:
                    events.append(json.loads(line))
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{ev_file}:{i}: not JSON: {exc}") from None
    status = None
    summary_file = run_dir / "summary.json"
    if summary_file.is_file():   # drawn again later (cosim report): say how the run ended
        try:
            status = json.loads(summary_file.read_text(encoding="utf-8")).get("status")
        except (json.JSONDecodeError, AttributeError) as exc:
            raise ValueError(f"{summary_file}: not a JSON object: {exc}") from None

    return RunData(
        name=sc.name if sc is not None else run_dir.name, vids=vids,
        t=grid("t_s")[:, 0], east=grid("east_m"), north=grid("north_m"),
        role=grid("role", object).astype(str), leader=grid("leader", int)[:, 0],
        pilot_flown=grid("pilot_flown", bool)[:, 0], cost=grid("cost_m2")[:, 0],
        path_east=grid("path_east_m")[:, 0], path_north=grid("path_north_m")[:, 0],
        flight={c: grid(c) for c in _FLIGHT_COLUMNS} if jsbsim else None,
        adv=adv, events=events,
        areas=[list(a.vertices) for a in sc.areas_of_interest] if sc is not None else [],
        k=sc.formation.k if sc is not None else None,
        envelopes=_envelopes(sc) if jsbsim else {}, status=status)


def _envelopes(sc: Any) -> dict[int, Envelope]:
    from cosim.aircraft import model_envelope
    from cosim.guidance import GuidanceConfig

    out = {}
    for a in sc.aircraft:
        g = GuidanceConfig(model=a.model)       # its v_min, v_max: the band guidance flies
        env = model_envelope(a.model)
        out[a.id] = Envelope(model=a.model, v_min_mps=g.v_min, v_max_mps=g.v_max,
                             v_stall_mps=env.v_stall_mps, v_ne_mps=env.v_ne_mps,
                             bank_limit_rad=env.bank_limit_rad)
    return out
