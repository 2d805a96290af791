"""Sweep files: validation (one-line errors, exit 2), draws and seeds."""

from __future__ import annotations

import json
import math
import shlex
from pathlib import Path

import numpy as np
import pytest

from cosim.cli import main as cosim_main
from cosim.scenario import load_scenario
from cosim.sweep import (
    SweepError,
    builtin_sweeps,
    load_sweep,
    plan_runs,
)

HERE = Path(__file__).resolve().parent
BASE = HERE / "planar_base.toml"


def write(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(f'base = "{BASE}"\n' + body)
    return p


def cli(argv: list[str]) -> int:
    return cosim_main(["sweep", *argv])


BAD = {
    "unknown key to vary": ('runs = 2\nseed = 1\n[vary."formation.kk"]\nvalues = [1.0]\n',
                            "vary.formation.kk", "unknown key"),
    "unknown distribution": ('runs = 2\nseed = 1\n[vary."formation.k"]\ndist = "gaussian"\n'
                             'mean = 1.0\n', "vary.formation.k.dist", "unknown distribution"),
    "runs = 0": ("runs = 0\nseed = 1\n", "runs", "greater than 0"),
    "runs < 0": ("runs = -3\nseed = 1\n", "runs", "greater than 0"),
    "runs a float": ("runs = 2.5\nseed = 1\n", "runs", "valid integer"),
    "missing seed": ("runs = 2\n", "seed", "required key is missing"),
    "unknown top-level key": ("runs = 2\nseed = 1\nrepeats = 3\n", "repeats", "unknown key"),
    "distribution parameter missing": (
        'runs = 2\nseed = 1\n[vary."formation.k"]\ndist = "uniform"\nlow = 1.0\n',
        "vary.formation.k: high", "required key is missing"),
    "distribution parameter unknown": (
        'runs = 2\nseed = 1\n[vary."formation.k"]\ndist = "uniform"\nlow = 1.0\n'
        'high = 2.0\nmode = 1.5\n', "vary.formation.k: mode", "unknown key"),
    "empty interval": ('runs = 2\nseed = 1\n[vary."formation.k"]\ndist = "uniform"\n'
                       'low = 3.0\nhigh = 2.0\n', "vary.formation.k", "must be > low"),
    "out of range for the scenario": (
        'runs = 2\nseed = 1\n[vary."formation.k"]\nvalues = [60.0, -5.0]\n',
        "vary.formation.k: formation.k", "greater than or equal to 1"),
    "draws out of range": (
        'runs = 20\nseed = 1\n[vary."formation.k_c"]\ndist = "normal"\nmean = 0.0\n'
        'std = 1.0\n', "run ", "formation.k_c"),
    "vary the seed": ('runs = 2\nseed = 1\n[vary.seed]\nvalues = [1, 2]\n', "vary.seed",
                      "set per run"),
    "key set twice": ('runs = 2\nseed = 1\n[set]\n"formation.k" = 50.0\n[vary."formation.k"]\n'
                      'values = [1.0]\n', "formation.k", "already set"),
    "one pair member": ('runs = 2\nseed = 1\n[pair.a]\n"formation.k" = 50.0\n', "pair",
                        "at least 2"),
    "unknown key in a pair": ('runs = 2\nseed = 1\n[pair.a]\n"formation.k" = 50.0\n'
                              '[pair.b]\n"formation.kay" = 1.0\n', "pair.b: formation.kay",
                              "unknown key"),
    "vary is not a table": ('runs = 2\nseed = 1\n[vary]\n"formation.k" = 3.0\n',
                            "vary.formation.k", "expected a table"),
    "not TOML": ("runs = = 2\n", "not valid TOML", ""),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_sweep_file_is_one_line_error_and_exit_2(tmp_path, case, capsys):
    body, where, what = BAD[case]
    path = write(tmp_path, body)
    with pytest.raises(SweepError) as exc:
        load_sweep(path)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(str(path))
    assert where in msg and what in msg, msg
    assert cli([str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and where in err
    assert not (tmp_path / "out").exists()


def test_missing_base_and_missing_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('base = "no-such-scenario"\nruns = 1\nseed = 0\n')
    with pytest.raises(SweepError, match="base: 'no-such-scenario' is neither"):
        load_sweep(p)
    with pytest.raises(SweepError, match="no such sweep file"):
        load_sweep(tmp_path / "absent.toml")
    assert cli([str(tmp_path / "absent.toml")]) == 2


def test_plan_shape_order_and_common_random_numbers(tmp_path):
    sw = load_sweep(HERE / "small.toml")
    specs = plan_runs(sw)
    assert sw.n_runs == len(specs) == 2 * 2 * 2
    assert [s.index for s in specs] == list(range(8))
    # index = (sample * cells + cell) * pairs + pair
    assert [(s.sample, s.cell, s.pair) for s in specs[:4]] == [
        (0, 0, "gentle"), (0, 0, "firm"), (0, 1, "gentle"), (0, 1, "firm")]
    # rows of one sample share the seed and the random draws; samples differ
    for s in specs:
        same = specs[s.sample * 4]
        assert s.seed == same.seed
        assert dict(s.values)["formation.k_c"] == dict(same.values)["formation.k_c"]
    assert specs[0].seed != specs[4].seed
    assert dict(specs[0].values)["formation.k"] == 50.0
    assert dict(specs[2].values)["formation.k"] == 70.0
    # a function of the file only
    assert plan_runs(load_sweep(HERE / "small.toml")) == specs


def test_adding_a_varied_key_keeps_the_other_draws(tmp_path):
    one = write(tmp_path, 'runs = 5\nseed = 3\n[vary."formation.k_c"]\ndist = "uniform"\n'
                'low = 0.01\nhigh = 0.05\n', "one.toml")
    two = write(tmp_path, 'runs = 5\nseed = 3\n[vary."formation.k"]\ndist = "uniform"\n'
                'low = 40.0\nhigh = 80.0\n[vary."formation.k_c"]\ndist = "uniform"\n'
                'low = 0.01\nhigh = 0.05\n', "two.toml")
    a = [dict(s.values)["formation.k_c"] for s in plan_runs(load_sweep(one))]
    b = [dict(s.values)["formation.k_c"] for s in plan_runs(load_sweep(two))]
    assert a == b
    other = write(tmp_path, 'runs = 5\nseed = 4\n[vary."formation.k_c"]\ndist = "uniform"\n'
                  'low = 0.01\nhigh = 0.05\n', "other.toml")
    assert [dict(s.values)["formation.k_c"] for s in plan_runs(load_sweep(other))] != a


def test_distributions_have_the_stated_support_and_moments(tmp_path):
    n = 400
    path = write(tmp_path, f"""runs = {n}
seed = 11
[vary."formation.k"]
dist = "normal"
mean = 60.0
std = 10.0
low = 45.0
high = 90.0
[vary."formation.k_c"]
dist = "loguniform"
low = 0.01
high = 0.1
[vary."formation.k_p"]
dist = "triangular"
low = 0.2
mode = 0.5
high = 0.6
[vary."formation.initial_leader"]
dist = "choice"
values = [1, 2, 3]
weights = [2.0, 1.0, 1.0]
[vary."aircraft.0.heading_deg"]
dist = "integers"
low = -2
high = 2
""")
    specs = plan_runs(load_sweep(path))
    col = {k: np.array([dict(s.values)[k] for s in specs]) for k in dict(specs[0].values)}
    k = col["formation.k"]
    assert k.min() >= 45.0 and k.max() <= 90.0
    # mean of N(60, 10) truncated to [45, 90]: 60 + 10 (phi(-1.5) - phi(3)) / (Phi(3) - Phi(-1.5))
    from scipy.stats import norm

    a, b = -1.5, 3.0
    mean_tn = 60 + 10 * (norm.pdf(a) - norm.pdf(b)) / (norm.cdf(b) - norm.cdf(a))
    assert abs(k.mean() - mean_tn) < 4 * 10 / math.sqrt(n)
    kc = np.log10(col["formation.k_c"])
    assert kc.min() >= -2 and kc.max() < -1
    assert abs(kc.mean() + 1.5) < 4 * (1 / math.sqrt(12)) / math.sqrt(n)
    kp = col["formation.k_p"]
    assert kp.min() >= 0.2 and kp.max() <= 0.6
    assert abs(kp.mean() - (0.2 + 0.5 + 0.6) / 3) < 0.02
    lead = col["formation.initial_leader"]
    assert set(lead) == {1, 2, 3} and abs((lead == 1).mean() - 0.5) < 0.1
    assert all(isinstance(s.values[3][1], int) for s in specs)
    hd = col["aircraft.0.heading_deg"]
    assert set(hd) == {-2, -1, 0, 1, 2}


def test_rerun_command_reproduces_the_run(tmp_path):
    from cosim.runner import run

    sw = load_sweep(HERE / "small.toml")
    spec = plan_runs(sw)[5]
    words = shlex.split(spec.rerun)
    assert words[:3] == ["cosim", "run", str(BASE)]
    overrides = [w for i, w in enumerate(words) if i > 0 and words[i - 1] == "--set"]
    sc = load_scenario(words[2], overrides)
    assert sc == spec.scenario()
    assert sc.seed == spec.seed and sc.formation.k == 50.0 and sc.formation.k_p == 0.8
    assert run(sc).status == "completed"


def test_builtin_sweeps_load(capsys):
    names = builtin_sweeps()
    assert names, "no built-in sweeps shipped in cosim/sweeps/"
    for name in names:
        sw = load_sweep(name)
        assert sw.n_runs >= 1
    assert cli(["--list"]) == 0
    out = capsys.readouterr().out
    assert all(n in out for n in names)


def test_main_needs_a_sweep(capsys):
    assert cli([]) == 2
    assert "give a sweep file" in capsys.readouterr().err


def test_cosim_cli_sweep_bad_file_exit_2_and_show(tmp_path, capsys):
    bad = write(tmp_path, 'runs = 2\nseed = 1\n[vary."formation.k"]\ndist = "poisson"\n')
    assert cosim_main(["sweep", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "unknown distribution 'poisson'" in err
    assert cosim_main(["sweep", str(HERE / "small.toml"), "--show"]) == 0
    assert "# 8 runs = 2 samples x 2 grid cells x 2 pair members" in capsys.readouterr().out


def test_unwritable_out_is_one_line_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")        # --out below a file: the folder cannot be created
    assert cosim_main(["sweep", str(HERE / "small.toml"), "--out", str(blocker / "s")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and str(blocker) in err


def test_pair_members_may_set_tables_and_arrays(tmp_path):
    path = write(tmp_path, """runs = 1
seed = 0
[pair.switch]
"pilot.actions" = [{t = 5.0, action = "select_leader", vehicle = 2}]
[pair.stay]
[set.formation]
k = 55.0
""")
    sw = load_sweep(path)
    a, b = (s.scenario() for s in plan_runs(sw))
    assert a.formation.k == b.formation.k == 55.0
    assert len(a.pilot.actions) == 1 and a.pilot.actions[0].vehicle == 2
    assert b.pilot.actions == ()


def test_run_outcomes_become_status_and_failure_kind():
    from cosim.runner import RunResult
    from cosim.sweep.execute import _classify

    def result(status, message, **summary):
        return RunResult(status=status, exit_code=0, message=message, out_dir=None,
                         summary={"status": status, "message": message, "seed": 3,
                                  "cost_integral_m2s": 1.5, **summary})

    head, summary = _classify(result("completed", "flew 10 s", failures=[]))
    assert head == {"status": "ok", "failure_kind": None, "message": None}
    assert summary["cost_integral_m2s"] == 1.5 and "status" not in summary
    assert "seed" not in summary  # the row's own seed column holds it
    head, _ = _classify(result("failed", "flight failed at t = 3 s: vehicle 2: stalled",
                               failures=[{"t": 3.0, "vehicle": 2, "kind": "stall",
                                          "message": "stalled"}]))
    assert head == {"status": "failed", "failure_kind": "stall",
                    "message": "flight failed at t = 3 s: vehicle 2: stalled"}
    head, _ = _classify(result("error", "ZeroDivisionError: division by zero"))
    assert head["status"] == "error" and head["failure_kind"] == "ZeroDivisionError"
    head, _ = _classify(result("interrupted", "interrupted by the user at t = 1.00 s"))
    assert head["status"] == "error" and head["failure_kind"] == "interrupted"


def test_progress_shows_runs_done_failures_and_eta(capsys):
    from cosim.sweep.execute import _Progress

    bar = _Progress(total=5, done=2, enabled=True, failed=1)  # resumed: 2 done, 1 failed
    bar.advance(failed=True)
    bar.advance(failed=False)
    bar.close()
    out = capsys.readouterr().err
    assert "4/5" in out and "2 failed" in out and "ETA" in out
    quiet = _Progress(total=5, done=0, enabled=False)
    quiet.advance(failed=True)
    quiet.close()
    assert capsys.readouterr().err == ""


@pytest.mark.slow
@pytest.mark.parametrize("name", ["advice-jsbsim-calm", "advice-jsbsim-wind"])
def test_the_advice_campaigns_fly_their_members(name):
    """A small version of the campaign (its first draw, 60 s): the five members fly, the
    greedy rule and the followed advice change the leader with their own sources, the
    paper member's advisor predicts with the paper's model and cost, and the ablation
    differs from the default advisor in its one setting."""
    from cosim.assemble import assemble
    from cosim.formation import FormationParams
    from cosim.runner import build

    sw = load_sweep(name)
    ablation = {"advice-jsbsim-calm": "no-min-airspeed", "advice-jsbsim-wind": "any-wind"}[name]
    assert [lab for lab, _ in sw.pairs] == ["followed", "ignored", "greedy", "paper", ablation]
    assert sw.runs >= 40
    specs = [s for s in plan_runs(sw) if s.sample == 0]
    got = {}
    for spec in specs:
        sc = load_scenario(spec.base, [*spec.overrides, "duration=60"])
        sim = build(sc)
        got[spec.pair] = (sc, sim.run())
        assert got[spec.pair][1].status == "completed", got[spec.pair][1].message
    paper_sc = got["paper"][0]
    assert assemble(paper_sc).advisor_params == FormationParams(
        k=paper_sc.formation.k, k_p=paper_sc.formation.k_p, k_c=paper_sc.formation.k_c)
    assert paper_sc.advisor.switch_cost_m2s == 0.0 and paper_sc.advisor.max_wind_mps is None
    assert got["greedy"][0].advisor.enabled is False
    followed_sc, other_sc = got["followed"][0], got[ablation][0]
    assert followed_sc.advisor.switch_cost_m2s > 0 and followed_sc.advisor.max_wind_mps
    if ablation == "no-min-airspeed":
        assert assemble(followed_sc).advisor_params.min_airspeed > 0
        assert not assemble(other_sc).advisor_params.min_airspeed
    else:
        assert other_sc.advisor.max_wind_mps is None
    sources = {pair: {json.loads(e["data"])["source"] for e in res.events.to_pylist()
                      if e["kind"] == "leader_change"}
               for pair, (_, res) in got.items()}
    assert sources["ignored"] <= {"script"} and sources["paper"] <= {"script", "advice"}
    assert sources["greedy"] <= {"script", "greedy"} and sources["followed"] <= {"script",
                                                                                 "advice"}
    assert sources[ablation] <= {"script", "advice"}
