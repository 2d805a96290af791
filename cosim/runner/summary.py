"""The run's statistics as it flies, and the summary (summary.json) they end in."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cosim.runner.result import EXIT_CODE_OF
from cosim.scenario import Scenario

__all__ = ["Stats", "suggestion_text", "summarize"]

@dataclass
class Stats:
    """What the loop counts and sums while it flies."""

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
    advisor_errors: int = 0                  # failed advisor updates
    advisor_first_error: str | None = None
    advice_missing_s: float = 0.0            # simulated time without fresh advice, s

    def add_cost(self, prev_cost: float | None, cost: float, nn_mean: float, nn_max: float,
                 dt: float) -> None:
        """One guidance tick's cost (trapezoid rule from the previous tick's) and spacing."""
        if prev_cost is not None:
            self.cost_integral += 0.5 * (prev_cost + cost) * dt
        self.cost_max = max(self.cost_max, cost)
        self.spacing_sum += nn_mean
        self.spacing_max = max(self.spacing_max, nn_max)
        self.spacing_n += 1


def num(x: Any) -> float:
    """``x`` as a float, NaN for None."""
    return math.nan if x is None else float(x)


def suggestion_text(s: Any) -> str:
    """A suggestion in a few words: "switch to 2 in 4.1 s", "switch to 2 now", "stay", ""."""
    if s is None:
        return ""
    best = getattr(s, "best", None)
    if best is None:
        return getattr(s, "withheld", None) or "stay"
    if getattr(s, "switch_now", False):
        return f"switch to {best} now"
    return f"switch to {best} in {num(getattr(s, 'switch_in', None)):.1f} s"


#: A change up to this long after a "switch now" stood down still answers it (a pilot's
#: reaction time), s.
ACCEPT_GRACE_S = 2.0


def _accepted(stats: Stats) -> list[float]:
    # A "switch now" episode is accepted when the first leader change after it goes to the
    # suggested vehicle while the suggestion stands (or within ACCEPT_GRACE_S after it stood
    # down); the advice pilot's changes answer the suggestion by construction. A matching
    # change long after the suggestion was withdrawn is the pilot's own: its delays, s.
    accepted = []
    for ep in stats.episodes:
        end = ep.get("end", math.inf) + ACCEPT_GRACE_S
        for t_c, v, src in stats.changes:
            if t_c >= ep["t"]:
                if v == ep["vehicle"] and (t_c <= end or src == "advice"):
                    accepted.append(t_c - ep["t"])
                break
    return accepted


def summarize(sc: Scenario, stats: Stats, *, status: str, message: str, t_end: float,
              wall: float, realtime: bool, final_leader: int, published: Any,
              commands_dropped: int) -> dict[str, Any]:
    """summary.json's content."""
    from cosim import __version__

    comp = np.array([c for c in stats.compute if math.isfinite(c)])
    accepted = _accepted(stats)
    return {
        "scenario": sc.name,
        "cosim_version": __version__,
        "status": status,
        "message": message,
        "exit_code": EXIT_CODE_OF[status],
        "fdm": sc.fdm,
        "seed": sc.seed,
        "vehicles": sc.n_vehicles,
        "duration_planned_s": sc.duration,
        "duration_flown_s": t_end,
        "wall_time_s": wall,
        "realtime_factor": t_end / wall if wall > 0 else None,
        "realtime": realtime,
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
        "final_leader": final_leader,
        "advisor_updates": len(stats.compute),
        "advisor_errors": stats.advisor_errors,
        "advisor_first_error": stats.advisor_first_error,
        "advice_missing_s": stats.advice_missing_s,
        "advisor_compute_s": {
            "median": float(np.median(comp)) if comp.size else None,
            "p99": float(np.percentile(comp, 99)) if comp.size else None,
            "max": float(comp.max()) if comp.size else None},
        "wall_breakdown_s": dict(stats.timing),
        "failures": stats.failures,
        "failure_kind": stats.failures[0]["kind"] if stats.failures else None,
        "pilot_commands_dropped": commands_dropped,
        "final_suggestion": suggestion_text(published),
    }
