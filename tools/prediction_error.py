"""How well the advisor's model predicts the JSBSim fleet: open-loop error and stay-cost ratio.

Flies held-out flights of the built-in ``advice-ignored`` scenario on JSBSim (advisor off: the
pilot ignores the advice, so the flight is the same) for every wind speed x turbulence
condition, the wind's direction drawn per flight, then, from each flight's telemetry.parquet,
for every window without a leader change or manual flight, started every ``--every`` s:

(a) the open-loop prediction of the advisor's model (cosim.assemble's advisor_params, in the
    fleet's wind estimate at the window's start, cosim.formation.wind_estimate, as the
    advisor takes it) over ``--horizon`` s from the logged state (positions, leader): the RMS
    over the window's output ticks and vehicles of the planar position error, m;
(b) the stay cost then flown over ``--window`` s (the telemetry's L, trapezoids at the output
    rate) divided by the model's predicted stay cost over that window (eq. (11), the
    advisor's own objective, on its RK4 grid ``advisor.step_s``).

Prints one row per condition: the windows counted, the pooled RMS of (a) with its 50th/90th
percentile over windows, and the 10th/50th/90th percentiles of (b).

    python tools/prediction_error.py                   # 8 flights of 150 s per condition
    python tools/prediction_error.py --runs 5 --out /tmp/pe   # keep the flights; a second
                                                       # call with the same --out reads them
    python tools/prediction_error.py --calm            # the model without the wind estimate
    python tools/prediction_error.py --min-airspeed 0  # the model without its minimum airspeed
    python tools/prediction_error.py --lead 0.8        # what-if: the model evaluated 0.8 s
                                                       # ahead, as the guidance (_predict_lead)
    python tools/prediction_error.py --winds 8 --turbulence none --runs 2 --every 5 --verbose
                                                       # every window's (b), by flight

Flights are deterministic (scenario seed = ``--seed`` + run index, the same for every
condition; wind direction from that seed), so the numbers are reproducible.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

SCENARIO = "advice-ignored"
TURBULENCE = ("none", "light", "moderate")


def wind_of(speed: float, seed: int) -> tuple[float, float]:
    """(east, north) m/s: ``speed`` towards a direction drawn from ``seed``."""
    th = np.random.default_rng([seed, 19]).uniform(0.0, 2.0 * math.pi)
    return speed * math.sin(th), speed * math.cos(th)


def overrides(speed: float, turbulence: str, seed: int, duration: float) -> list[str]:
    we, wn = wind_of(speed, seed)
    return [f"duration={duration:g}", f"seed={seed}", f"wind.east_mps={we!r}",
            f"wind.north_mps={wn!r}", f"wind.turbulence={turbulence}", "advisor.enabled=false",
            "fdm=jsbsim"]


def fly(run_dir: Path, over: list[str]) -> Path:
    """The flight's telemetry.parquet, flown into ``run_dir`` unless it is there already."""
    from cosim.runner import build
    from cosim.scenario import load_scenario

    tel = run_dir / "telemetry.parquet"
    if not tel.exists():
        run_dir.mkdir(parents=True, exist_ok=True)
        result = build(load_scenario(SCENARIO, over), out_dir=run_dir, plot=False).run()
        if result.status not in ("ok", "completed"):
            print(f"  {run_dir.name}: {result.status}", file=sys.stderr)
    return tel


def read(tel: Path):
    """(t (T,), leader (T,), pilot_flown (T,), cost (T,), x (T, 2N), wind (T, 2)), vehicles
    by id; wind: the fleet's estimate at each row."""
    import pyarrow.parquet as pq

    from cosim.formation import wind_estimate

    tb = pq.read_table(tel).to_pydict()
    ids = np.array(tb["id"])
    n = int(ids.max())
    t = np.array(tb["t_s"]).reshape(-1, n)[:, 0]
    leader = np.array(tb["leader"]).reshape(-1, n)[:, 0]
    flown = np.array(tb["pilot_flown"]).reshape(-1, n)[:, 0]
    cost = np.array(tb["cost_m2"]).reshape(-1, n)[:, 0]
    e = np.array(tb["east_m"]).reshape(-1, n)
    nn = np.array(tb["north_m"]).reshape(-1, n)
    x = np.stack([e, nn], axis=2).reshape(len(t), 2 * n)
    cols = [np.array(tb[c]).reshape(-1, n) for c in ("ve_mps", "vn_mps", "heading_rad",
                                                      "airspeed_mps")]
    wind = np.array([wind_estimate(*(c[i] for c in cols)) for i in range(len(t))])
    return t, leader, flown, cost, x, wind


def windows(t, leader, flown, span: float, every: float):
    """Start rows i0 of windows [t[i0], t[i0] + span] with one leader, never pilot-flown, and
    the rows up to its end, i1 (inclusive)."""
    dt = float(np.median(np.diff(t)))
    k = round(span / dt)
    step = max(1, round(every / dt))
    out = []
    for i0 in range(0, len(t) - k, step):
        i1 = i0 + k
        seg_l = leader[i0:i1 + 1]
        if np.all(seg_l == seg_l[0]) and not np.any(flown[i0:i1 + 1]):
            out.append((i0, i1))
    return out


def _predict_lead(model, mode: int, x0, t0: float, h: float, nsteps: int, lead: float, path):
    """What-if, not the advisor's model: RK4 at ``h`` of the model's f evaluated, as the
    guidance evaluates the law (cosim.guidance, lag compensation), at the positions ``lead``
    s ahead along the velocities and at time t + ``lead``: f(x + lead f(x, t), t + lead).
    Returns the states at the nodes (nsteps + 1, 2N) and the stay cost (trapezoids of L at the
    nodes), m^2 s."""
    def f(x, t):
        return model.f(mode, x + lead * model.f(mode, x, t), t + lead)

    xs = np.empty((nsteps + 1, x0.size))
    xs[0] = x = np.array(x0, dtype=np.float64)
    t = t0
    for k in range(nsteps):
        k1 = f(x, t)
        k2 = f(x + 0.5 * h * k1, t + 0.5 * h)
        k3 = f(x + 0.5 * h * k2, t + 0.5 * h)
        k4 = f(x + h * k3, t + h)
        x = x + h * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
        t = t0 + (k + 1) * h
        xs[k + 1] = x
    times = t0 + h * np.arange(nsteps + 1)
    c = xs.reshape(nsteps + 1, -1, 2).mean(axis=1) - path.position(times)
    lv = 0.5 * np.sum(c * c, axis=1)
    return xs, float(np.sum(0.5 * (lv[1:] + lv[:-1])) * h)


def measure(tel: Path, sc, horizon: float, window: float, every: float, calm: bool,
            speed_limit: float | None = None, verbose: bool = False,
            min_airspeed: float | None = None, lead: float | None = None):
    """Per-window RMS position errors (m) and flown / predicted stay-cost ratios; ``calm``:
    the model without the wind estimate; ``speed_limit``, ``min_airspeed``: the model's V
    and V_min (0: none) instead of the advisor's; ``verbose``: print every window of (b);
    ``lead``: the what-if model of :func:`_predict_lead` instead of the advisor's."""
    from dataclasses import replace

    from cosim.assemble import assemble
    from cosim.formation import FormationModel

    comp = assemble(sc)
    t, leader, flown, cost, x, wind = read(tel)
    n = x.shape[1] // 2
    params = comp.advisor_params
    if speed_limit is not None:
        params = replace(params, speed_limit=speed_limit)
    if min_airspeed is not None:
        params = replace(params, min_airspeed=min_airspeed or None)
    model = FormationModel(params, comp.path, n)
    system = model.system()
    h = float(sc.advisor.step_s)
    dt = float(np.median(np.diff(t)))
    stride = round(h / dt) if h >= dt else 1
    rms, ratio = [], []

    def predict(i0: int, i1: int):
        """(states, stay cost) of the model's open-loop prediction from row i0 to row i1."""
        mode = model.mode(int(leader[i0]))
        w = np.zeros(2) if calm else wind[i0]
        model.set_wind(w)
        if lead is None:
            ev = system.evaluate([mode], [], x[i0], float(t[i0]), float(t[i1]), h, order=0)
            return ev.states, ev.cost
        return _predict_lead(model, mode, x[i0], float(t[i0]), h, (i1 - i0) // stride, lead,
                             comp.path)

    for i0, i1 in windows(t, leader, flown, horizon, every):
        states, _ = predict(i0, i1)
        # telemetry rows at the model's nodes (the output period divides the RK4 step)
        rows = i0 + stride * np.arange(1, states.shape[0])
        d = states[1:].reshape(-1, n, 2) - x[rows].reshape(-1, n, 2)
        rms.append(math.sqrt(float(np.mean(np.sum(d * d, axis=2)))))
    for i0, i1 in windows(t, leader, flown, window, every):
        _, predicted = predict(i0, i1)
        c = cost[i0:i1 + 1]
        flown_cost = float(np.sum(0.5 * (c[1:] + c[:-1]) * np.diff(t[i0:i1 + 1])))
        ratio.append(flown_cost / predicted)
        if verbose:
            print(f"  {tel.parent.name} t0 {t[i0]:6.1f} s leader {int(leader[i0])} wind "
                  f"estimate ({wind[i0, 0]:+.3f}, {wind[i0, 1]:+.3f}) m/s flown "
                  f"{flown_cost:10.4g} predicted {predicted:10.4g} ratio {ratio[-1]:.3f}")
    return rms, ratio


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--winds", default="0,4,8", help="wind speeds, m/s (comma-separated)")
    ap.add_argument("--turbulence", default=",".join(TURBULENCE),
                    help="turbulence levels (comma-separated)")
    ap.add_argument("--runs", type=int, default=8, help="flights per condition")
    ap.add_argument("--duration", type=float, default=150.0, help="flight length, s")
    ap.add_argument("--seed", type=int, default=100, help="first flight's scenario seed")
    ap.add_argument("--horizon", type=float, default=10.0, help="(a)'s horizon, s")
    ap.add_argument("--window", type=float, default=30.0, help="(b)'s window, s")
    ap.add_argument("--every", type=float, default=1.0, help="window starts, s apart")
    ap.add_argument("--calm", action="store_true",
                    help="predict without the fleet's wind estimate (the model before it)")
    ap.add_argument("--speed-limit", type=float, default=None,
                    help="the model's speed limit V, m/s, instead of the advisor's")
    ap.add_argument("--verbose", action="store_true", help="print every window of (b)")
    ap.add_argument("--min-airspeed", type=float, default=None, metavar="V",
                    help="the model's minimum airspeed V_min, m/s, instead of the advisor's "
                         "(0: none)")
    ap.add_argument("--lead", type=float, default=None, metavar="S",
                    help="what-if: the model evaluated S s ahead, as the guidance's lag "
                         "compensation does (slow: Python)")
    ap.add_argument("--out", type=Path, default=None,
                    help="keep the flights here (read back when present)")
    args = ap.parse_args(argv)
    from cosim.scenario import ScenarioError, load_scenario

    try:
        winds = [float(v) for v in args.winds.split(",")]
    except ValueError:
        print(f"prediction_error: --winds {args.winds!r} is not a list of numbers",
              file=sys.stderr)
        return 2
    turbs = args.turbulence.split(",")
    bad = [v for v in turbs if v not in (*TURBULENCE, "severe")]
    if bad or args.runs < 1 or args.duration <= args.window or min(winds) < 0 or any(
            v is not None and not v > 0 for v in (args.speed_limit, args.lead)) or (
            args.min_airspeed is not None and args.min_airspeed < 0):
        print("prediction_error: need turbulence in none/light/moderate/severe, --runs >= 1, "
              "--duration > --window, wind speeds >= 0, --speed-limit and --lead > 0, "
              "--min-airspeed >= 0", file=sys.stderr)
        return 2
    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="cosim-prediction-")
        out = Path(tmp.name)
    else:
        out = args.out
    print(f"{SCENARIO} on JSBSim, {args.runs} x {args.duration:g} s per condition, seeds "
          f"{args.seed}..{args.seed + args.runs - 1}; (a) {args.horizon:g} s open loop, "
          f"(b) {args.window:g} s stay cost, windows every {args.every:g} s; model "
          f"{'without' if args.calm else 'in'} the fleet's wind estimate"
          + ("" if args.speed_limit is None else f", V = {args.speed_limit:g} m/s")
          + ("" if args.min_airspeed is None else f", V_min = {args.min_airspeed:g} m/s")
          + ("" if args.lead is None else f", what-if lead {args.lead:g} s"))
    print(f"{'wind m/s':>8} {'turb':>8} {'windows':>8} {'RMS m':>7} {'p50':>6} {'p90':>6} "
          f"{'ratio p10':>9} {'p50':>6} {'p90':>6}")
    try:
        for speed in winds:
            for turb in turbs:
                rms, ratio = [], []
                for r in range(args.runs):
                    seed = args.seed + r
                    over = overrides(speed, turb, seed, args.duration)
                    try:
                        sc = load_scenario(SCENARIO, over)
                    except ScenarioError as exc:
                        print(f"prediction_error: {exc}", file=sys.stderr)
                        return 2
                    tel = fly(out / f"w{speed:g}-{turb}-s{seed}", over)
                    a, b = measure(tel, sc, args.horizon, args.window, args.every,
                                   args.calm, args.speed_limit, args.verbose,
                                   args.min_airspeed, args.lead)
                    rms += a
                    ratio += b
                ra = np.array(rms)
                rb = np.array(ratio)
                print(f"{speed:8g} {turb:>8} {ra.size:8d} {math.sqrt(np.mean(ra ** 2)):7.2f} "
                      f"{np.percentile(ra, 50):6.2f} {np.percentile(ra, 90):6.2f} "
                      f"{np.percentile(rb, 10):9.3f} {np.percentile(rb, 50):6.3f} "
                      f"{np.percentile(rb, 90):6.3f}", flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
