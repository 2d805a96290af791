"""End to end with JSBSim aircraft: every built-in scenario, determinism, the paper's demos.

The smoke runs are a few seconds of simulated time each; the full demonstrations are marked
slow (CI runs them too).
"""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest
from runner_helpers import advisor_rows, cli, events, summary, telemetry, track

from cosim.scenario import builtin_scenarios
from cosim.sinks.tables import tables_identical


@pytest.mark.parametrize("name", sorted(builtin_scenarios()))
def test_builtin_scenario_flies_without_failure(name, tmp_path, capsys):
    out = tmp_path / name
    code, _, err = cli(capsys, "run", name, "--set", "duration=4", "--out", out, "--no-rrd",
                       "--no-png", "-q")
    assert code == 0, err
    s = summary(out)
    assert s["status"] == "completed" and s["fdm"] == "jsbsim"
    assert s["failures"] == [] and not [e for e in events(out) if e["kind"] == "failure"]
    assert s["advisor_errors"] == 0
    tel = telemetry(out)
    # the autopilots hold the layers and the airspeed of the air start
    for vid in range(1, s["vehicles"] + 1):
        idx = [i for i, v in enumerate(tel["id"]) if v == vid]
        up = np.array([tel["up_m"][i] for i in idx])
        cmd = np.array([tel["cmd_altitude_m"][i] for i in idx])
        assert np.all(np.abs(up - cmd) < 15.0)
        assert np.all(np.array([tel["airspeed_mps"][i] for i in idx]) > 12.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["windy", "team-of-5"])
def test_full_flight_without_failure(name, tmp_path, capsys):
    # survey, the advice pair, fig4 and fig5 fly in full in the tests below
    out = tmp_path / name
    code, _, err = cli(capsys, "run", name, "--out", out, "--no-rrd", "--no-png", "-q")
    assert code == 0, err
    s = summary(out)
    assert s["status"] == "completed" and s["failures"] == [] and s["advisor_errors"] == 0


@pytest.mark.slow
def test_same_seed_same_telemetry_with_turbulence(tmp_path, capsys):
    for d in ("a", "b"):
        code, _, err = cli(capsys, "run", "windy", "--set", "duration=6", "--set",
                           "advisor.enabled=false", "--out", tmp_path / d, "--no-rrd",
                           "--no-png", "-q")
        assert code == 0, err
    a = pq.read_table(tmp_path / "a" / "telemetry.parquet")
    b = pq.read_table(tmp_path / "b" / "telemetry.parquet")
    same, why = tables_identical(a, b)
    assert same, why
    # and a different seed gives different gusts
    code, _, _ = cli(capsys, "run", "windy", "--set", "duration=6", "--set", "seed=99", "--set",
                     "advisor.enabled=false", "--out", tmp_path / "c", "--no-rrd", "--no-png",
                     "-q")
    c = pq.read_table(tmp_path / "c" / "telemetry.parquet")
    assert not tables_identical(a, c)[0]


@pytest.mark.slow
def test_fig4_with_jsbsim(tmp_path, capsys):
    """Paper Fig. 4 on the aircraft: the pilot designates vehicle 3 from behind at 30 s.

    The advisor predicts with the law the aircraft fly (the runner's leader feed-forward):
    switching back to vehicle 1 in front pays at once, and it suggests leaving vehicle 3;
    ignored, the formation reorganises with vehicle 3 in front; followed, the advice costs
    less than ignoring it. (It ranks handing over to vehicle 2, the rearmost by then, above
    vehicle 1: docs/runner.md, "The advice pair".)
    """
    out = tmp_path / "fig4"
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--set", "duration=110", "--out",
                       out, "--no-rrd", "--no-png", "-q")
    assert code == 0, err
    tel = telemetry(out)
    t, e1, _ = track(tel, 1)
    _, e3, _ = track(tel, 3)
    i30 = t.index(30.0)
    assert e3[i30] < e1[i30] - 20.0          # vehicle 3 is behind when designated
    assert e3[-1] > e1[-1] + 20.0            # ... and in front at the end
    adv = advisor_rows(out)
    first = [i for i, tt in enumerate(adv["t_s"]) if 30.0 < tt <= 31.0 and adv["leader"][i] == 3]
    assert first, "no advisor update in the second after the designation"
    for i in first:
        assert adv["merit_1"][i] > 0.0                   # switching back to 1 pays ...
        assert adv["tau_1"][i] - adv["t_s"][i] < 0.2     # ... at once
        assert adv["best"][i] in (1, 2)                  # leave vehicle 3
    assert summary(out)["failures"] == []
    followed = tmp_path / "fig4-followed"
    code, _, err = cli(capsys, "run", "fig4-leader-switch", "--set", "duration=110", "--set",
                       "pilot.advice.reaction_delay_s=2", "--out", followed, "--no-rrd",
                       "--no-png", "-q")
    assert code == 0, err
    s = summary(followed)
    assert s["failures"] == [] and s["suggestions_accepted"] >= 1
    assert s["cost_integral_m2s"] < 0.9 * summary(out)["cost_integral_m2s"]


@pytest.mark.slow
def test_fig5_with_jsbsim(tmp_path, capsys):
    out = tmp_path / "fig5"
    code, _, err = cli(capsys, "run", "fig5-manual-explore", "--out", out, "--no-rrd", "-q")
    assert code == 0, err
    tel = telemetry(out)
    roles = {(round(tel["t_s"][i], 3), tel["id"][i]): tel["role"][i]
             for i in range(len(tel["t_s"]))}
    assert roles[(50.0, 1)] == "pilot"
    assert roles[(50.0, 2)] == roles[(50.0, 3)] == "follower"
    t, e1, n1 = track(tel, 1)
    i70 = t.index(70.0)
    # flown north-west, off the route (the route is the east axis)
    assert n1[i70] > 350.0 and e1[i70] < e1[t.index(30.0)] + 200.0
    for vid in (2, 3):                        # the followers came along
        _, _, nf = track(tel, vid)
        assert nf[i70] > 250.0
    # released: the formation heads back to the route (the east axis). p(t) itself has run
    # on at 22 m/s and the aircraft are only 3.5 m/s faster (v_max 25.5 m/s), so closing on
    # p(t) takes minutes; the cross-track distance is what shows the return.
    cen_n = np.mean([np.array(track(tel, v)[2]) for v in (1, 2, 3)], axis=0)
    peak = int(np.argmax(cen_n))
    assert t[peak] > 70.0                        # the followers overshoot the release a bit
    assert cen_n[-1] < 0.35 * cen_n[peak]         # ... then the team comes back
    assert np.all(np.diff(cen_n[t.index(110.0):]) < 0.0)
    adv = advisor_rows(out)
    way_back = [i for i, tt in enumerate(adv["t_s"]) if tt > 70.0 and adv["best"][i] not in
                (0, adv["leader"][i])]
    assert way_back, "no follower suggested as leader on the way back"
    assert summary(out)["failures"] == []


@pytest.mark.slow
def test_advice_followed_acts_on_the_advice(tmp_path, capsys):
    """The survey pair: the advice-following pilot accepts "switch now" after 2 s and the
    leader changes by advice; the pilot who ignores it never accepts. Whether following pays
    is the campaigns' question (one seed is an example: docs/runner.md, "The advice pair")."""
    for name in ("advice-followed", "advice-ignored"):
        code, _, err = cli(capsys, "run", name, "--out", tmp_path / name, "--no-rrd",
                           "--no-png", "-q")
        assert code == 0, err
    followed, ignored = (summary(tmp_path / n) for n in ("advice-followed", "advice-ignored"))
    for s in (followed, ignored):
        assert s["failures"] == [] and s["advisor_errors"] == 0
    assert followed["suggestions_accepted"] >= 1 and ignored["suggestions_accepted"] == 0
    assert followed["acceptance_delay_s"]["mean"] == pytest.approx(2.0, abs=0.051)
    sources = [e["data"]["source"] for e in events(tmp_path / "advice-followed")
               if e["kind"] == "leader_change"]
    assert sources.count("advice") == followed["suggestions_accepted"]
    assert followed["cost_integral_m2s"] != ignored["cost_integral_m2s"]


def test_replay_of_a_jsbsim_run_is_exact(tmp_path, capsys):
    out = tmp_path / "orig"
    code, _, err = cli(capsys, "run", "fig5-manual-explore", "--set", "duration=34", "--set",
                       "advisor.enabled=false", "--set", "wind.turbulence=\"light\"",
                       "--out", out, "--no-rrd", "--no-png", "-q")
    assert code == 0, err
    code, stdout, err = cli(capsys, "replay", out, "--out", tmp_path / "rep", "--no-rrd",
                            "--no-png", "-q")
    assert code == 0 and "identical" in stdout, err
