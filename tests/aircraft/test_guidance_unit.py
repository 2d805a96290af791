"""Guidance without JSBSim: fixed states in, setpoints out."""

import math

import numpy as np
import pytest

from cosim.aircraft import AircraftState, model_envelope
from cosim.guidance import Guidance, GuidanceConfig, Setpoints

ENV = model_envelope("aerosonde")


def state(heading_deg=0.0, airspeed=22.0, wind=(0.0, 0.0)):
    psi = math.radians(heading_deg)
    ve = airspeed * math.sin(psi) + wind[0]
    vn = airspeed * math.cos(psi) + wind[1]
    zero = dict.fromkeys(
        ["east_m", "north_m", "up_m", "lat_deg", "lon_deg", "alt_msl_m", "vu_mps", "roll_rad",
         "pitch_rad", "alpha_rad", "beta_rad", "p_radps", "q_radps", "r_radps",
         "elevator_rad", "aileron_rad", "rudder_rad"], 0.0)
    return AircraftState(t=0.0, vehicle=1, alt_m=100.0, ve_mps=ve, vn_mps=vn, heading_rad=psi,
                         airspeed_mps=airspeed, groundspeed_mps=math.hypot(ve, vn), throttle=0.7,
                         **zero)


def deg(sp):
    return math.degrees(sp.heading_rad)


def test_defaults_come_from_the_measured_envelope():
    cfg = GuidanceConfig()
    assert (cfg.v_min, cfg.v_max) == (ENV.v_min_mps, ENV.v_max_mps)
    assert GuidanceConfig(v_min=18.0).v_max == ENV.v_max_mps


def test_in_band_command_is_flown_as_is():
    g = Guidance()
    sp = g.command((15.0, 15.0), state(45.0), altitude_m=120.0)
    assert isinstance(sp, Setpoints)
    assert deg(sp) == pytest.approx(45.0, abs=1e-9)
    assert sp.airspeed_mps == pytest.approx(math.hypot(15, 15), rel=1e-12)
    assert sp.altitude_m == 120.0 and sp.limited == "" and not sp.turning_back


def test_below_vmin_gives_vmin_and_above_vmax_gives_vmax():
    g = Guidance()
    slow = g.command((0.0, 5.0), state(0.0), altitude_m=100.0)
    assert slow.airspeed_mps == ENV.v_min_mps and slow.limited == "v_min"
    assert deg(slow) == pytest.approx(0.0, abs=1e-9)
    fast = g.command((0.0, 60.0), state(0.0), altitude_m=100.0)
    assert fast.airspeed_mps == ENV.v_max_mps and fast.limited == "v_max"


def test_tiny_noisy_commands_hold_the_last_defined_heading():
    g = Guidance()
    g.command((22.0, 0.0), state(90.0), altitude_m=100.0)     # defines heading 90 deg
    rng = np.random.default_rng(1)
    for _ in range(200):
        v = rng.normal(scale=0.3, size=2)                        # |v| mostly < v_small
        sp = g.command(tuple(v), state(90.0), altitude_m=100.0)
        if math.hypot(*v) < g.config.v_small:
            assert sp.heading_held
            assert deg(sp) == pytest.approx(90.0, abs=1e-9)
            assert sp.airspeed_mps == ENV.v_min_mps
        else:
            assert not sp.heading_held


def test_tiny_command_uses_the_hint_then_own_heading():
    sp = Guidance().command((0.0, 0.0), state(30.0), altitude_m=100.0, heading_hint_rad=1.0)
    assert sp.heading_rad == pytest.approx(1.0) and sp.heading_held
    sp = Guidance().command((0.0, 0.0), state(30.0), altitude_m=100.0)
    assert deg(sp) == pytest.approx(30.0)


def test_heading_blends_continuously_out_of_the_noise():
    g = Guidance()
    g.command((0.0, 22.0), state(0.0), altitude_m=100.0)        # held heading: north
    vs = g.config.v_small
    heads = [deg(g.command((s, 0.0), state(0.0), altitude_m=100.0))
             for s in np.linspace(0.5 * vs, 2.0 * vs, 61)]
    assert max(np.abs(np.diff(heads))) < 5.0                     # no jump
    assert heads[0] == pytest.approx(0.0) and heads[-1] == pytest.approx(90.0)


def test_command_behind_turns_back_at_vmin_one_way():
    g = Guidance()
    rng = np.random.default_rng(2)
    signs = set()
    psi = 0.0
    for _ in range(50):
        # command due south +- 10 deg while the aircraft still points (almost) north
        a = math.radians(180.0 + rng.uniform(-10, 10))
        sp = g.command((22 * math.sin(a), 22 * math.cos(a)), state(psi), altitude_m=100.0)
        assert sp.turning_back and sp.airspeed_mps == ENV.v_min_mps
        lead = math.degrees(math.atan2(math.sin(sp.heading_rad - math.radians(psi)),
                                       math.cos(sp.heading_rad - math.radians(psi))))
        assert abs(lead) <= math.degrees(g.config.max_lead_rad) + 1e-9
        signs.add(math.copysign(1, lead))
        psi += 0.5 * math.copysign(1, lead)    # the aircraft starts turning that way
    assert len(signs) == 1                     # never flip-flops


def test_wind_triangle_heading():
    wind = (0.0, -5.0)   # air moves south
    g = Guidance()
    sp = g.command((20.0, 0.0), state(90.0, wind=wind), altitude_m=100.0, wind_en=wind)
    # air velocity = (20, 5): heading atan2(20, 5), airspeed sqrt(425)
    assert deg(sp) == pytest.approx(math.degrees(math.atan2(20, 5)), abs=1e-9)
    assert sp.airspeed_mps == pytest.approx(math.sqrt(425.0))
    # wind estimated from the state gives the same answer
    sp2 = g.command((20.0, 0.0), state(90.0, wind=wind), altitude_m=100.0)
    assert deg(sp2) == pytest.approx(deg(sp), abs=1e-9)
    calm = Guidance(GuidanceConfig(wind_compensation=False))
    assert deg(calm.command((20.0, 0.0), state(90.0, wind=wind), altitude_m=100.0)) == 90.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(velocity_en=(float("nan"), 1.0), altitude_m=100.0), "velocity_en"),
    (dict(velocity_en=(1.0,), altitude_m=100.0), "pair"),
    (dict(velocity_en=(1.0, 2.0), altitude_m=0.0), "altitude_m"),
])
def test_bad_commands(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Guidance().command(state=state(), **kwargs)


def test_bad_config():
    with pytest.raises(ValueError, match="v_min < v_max"):
        GuidanceConfig(v_min=25.0, v_max=20.0)
    with pytest.raises(ValueError, match="unknown aircraft model"):
        GuidanceConfig(model="glider9")
    with pytest.raises(TypeError):
        GuidanceConfig(vmin=3.0)


def test_imports_are_cheap():
    """Importing the aircraft and guidance modules loads neither JSBSim nor numpy."""
    import subprocess
    import sys

    code = ("import sys, cosim.aircraft, cosim.guidance; "
            "print(sorted(m for m in ('jsbsim', 'numpy', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"


def test_wait_for_followers_slows_the_leader_only_for_followers_behind():
    from cosim.guidance import wait_for_followers

    pos = [(0.0, 0.0), (-60.0, 10.0), (-60.0, -10.0)]   # leader 1 in front, heading east
    v = (25.0, 0.0)
    # followers within slack * k behind: the command is untouched
    assert wait_for_followers(v, pos, 1, 60.0, 19.0, 25.5) == v
    # the last follower 190 m behind: 100 m beyond 1.5 k -> cap 25.5 - 0.1 * 100 < v_min
    far = [(0.0, 0.0), (-60.0, 10.0), (-190.0, 0.0)]
    ve, vn = wait_for_followers(v, far, 1, 60.0, 19.0, 25.5)
    assert (ve, vn) == pytest.approx((19.0, 0.0))
    mid = [(0.0, 0.0), (-60.0, 10.0), (-120.0, 0.0)]   # 30 m beyond: cap 22.5 m/s
    assert wait_for_followers(v, mid, 1, 60.0, 19.0, 25.5) == pytest.approx((22.5, 0.0))
    # the same followers ahead of the leader (designated from behind) do not slow it
    ahead = [(0.0, 0.0), (60.0, 10.0), (190.0, 0.0)]
    assert wait_for_followers(v, ahead, 1, 60.0, 19.0, 25.5) == v


def test_slow_backward_command_slows_down_instead_of_turning_back():
    slow = Guidance(GuidanceConfig(slow_down_speed=10.0))
    # 5 m/s backwards (a follower just ahead of its slot): keep the leader's heading at V_min
    sp = slow.command((0.0, -5.0), state(0.0), altitude_m=100.0, heading_hint_rad=0.0)
    assert not sp.turning_back and sp.heading_held
    assert deg(sp) == pytest.approx(0.0, abs=1e-9) and sp.airspeed_mps == ENV.v_min_mps
    # the leader has turned round: the held heading is its heading, so the follower turns too
    sp = slow.command((0.0, -5.0), state(0.0), altitude_m=100.0,
                      heading_hint_rad=math.radians(180.0))
    assert sp.turning_back
    # a fast backward command is a real turn back
    sp = Guidance(GuidanceConfig(slow_down_speed=10.0)).command(
        (0.0, -22.0), state(0.0), altitude_m=100.0, heading_hint_rad=0.0)
    assert sp.turning_back and sp.airspeed_mps == ENV.v_min_mps
    # off (the default): the slow backward command turns back
    sp = Guidance().command((0.0, -5.0), state(0.0), altitude_m=100.0, heading_hint_rad=0.0)
    assert sp.turning_back
    with pytest.raises(ValueError, match="slow_down_speed"):
        GuidanceConfig(slow_down_speed=-1.0)


def _python_tick(guid, states, vel, pos, leader, governor, k, ff, layers, hint):
    """The guidance tick as cosim.guidance's Python does it (the reference)."""
    from cosim.guidance import wait_for_followers

    vel = vel.copy()
    if governor:
        cfg = guid[leader - 1].config
        vel[leader - 1] = wait_for_followers(vel[leader - 1], pos, leader, k, cfg.v_min,
                                             cfg.v_max)
    if ff != 0.0:
        s = states[leader - 1]
        for i in range(len(states)):
            if i != leader - 1:
                vel[i, 0] += ff * s.ve_mps
                vel[i, 1] += ff * s.vn_mps
    out = [g.command(vel[i], states[i], layers[i], heading_hint_rad=hint)
           for i, g in enumerate(guid)]
    return vel, out


@pytest.mark.parametrize("slow_down, wind_comp, with_hint",
                         [(0.0, True, True), (10.0, True, True), (10.0, False, False),
                          (0.0, True, False)])
def test_the_fleet_guidance_is_each_vehicles_guidance_in_one_call(slow_down, wind_comp,
                                                                   with_hint):
    """cosim.guidance.guide_fleet (one compiled call per tick for all vehicles, with the
    speed governor and the feed-forward) gives exactly Guidance.command's setpoints, after
    wait_for_followers and the feed-forward, and carries the same held heading and latched
    turn, over a long random sequence that visits small, slow, behind and latched
    commands."""
    from cosim.guidance import WAIT_GAIN, WAIT_SLACK
    from cosim.guidance.fleet import guide_fleet as _guide_fleet

    rng = np.random.default_rng(7)
    n = 3
    guid = [Guidance(GuidanceConfig(slow_down_speed=slow_down, wind_compensation=wind_comp))
            for _ in range(n)]
    cfg = np.array([g.config.row() for g in guid])
    held, turn = np.full(n, np.nan), np.zeros(n)
    layers = np.array([100.0, 115.0, 130.0])
    out, info = np.empty((n, 3)), np.empty((n, 3))
    seen = set()
    for _ in range(3000):
        states = [state(rng.uniform(0, 360), rng.uniform(16, 28),
                        tuple(rng.normal(scale=4.0, size=2))) for _ in range(n)]
        pos = rng.normal(scale=150.0, size=(n, 2))
        states = [s._replace(east_m=float(p[0]), north_m=float(p[1]))
                  for s, p in zip(states, pos)]
        scale = rng.choice([0.3, 3.0, 12.0, 30.0])
        vel = rng.normal(scale=scale, size=(n, 2))
        leader = int(rng.integers(1, n + 1))
        governor = bool(rng.random() < 0.8)
        ff = float(rng.choice([0.0, 0.6]))
        hint = states[leader - 1].heading_rad if with_hint else None
        ref_vel, ref = _python_tick(guid, states, vel, pos, leader, governor, 60.0, ff,
                                    layers, hint)
        st = np.array([(s.east_m, s.north_m, s.ve_mps, s.vn_mps, s.heading_rad,
                        s.airspeed_mps) for s in states])
        lcfg = guid[leader - 1].config
        assert _guide_fleet(st, vel, leader - 1, governor, lcfg.v_min, lcfg.v_max, 60.0,
                            WAIT_GAIN, WAIT_SLACK, ff,
                            cfg, layers, with_hint, 0.0 if hint is None else hint, held,
                            turn, out, info)
        np.testing.assert_array_equal(vel, ref_vel)
        np.testing.assert_array_equal(out, [(sp.heading_rad, sp.airspeed_mps, sp.altitude_m)
                                            for sp in ref])
        for i, g in enumerate(guid):
            assert g._turn[0] == turn[i]
            np.testing.assert_array_equal(g._held, held[i:i + 1])
        seen.update((sp.limited, sp.heading_held, sp.turning_back) for sp in ref)
    # the sequence exercised every branch: in band, clamped, held, turning back
    assert {("", False, False), ("v_max", False, False), ("v_min", True, False),
            ("v_min", False, True)} <= seen


def test_the_fleet_guidance_refuses_what_guidance_command_refuses():
    from cosim.guidance.fleet import guide_fleet as _guide_fleet

    g = Guidance()
    cfg = np.array([g.config.row()] * 2)
    st = np.array([(0.0, 0.0, 0.0, 22.0, 0.0, 22.0), (50.0, 0.0, 0.0, 22.0, 0.0, 22.0)])
    args = (np.full(2, np.nan), np.zeros(2), np.empty((2, 3)), np.empty((2, 3)))
    vel = np.array([[0.0, 22.0], [np.nan, 1.0]])
    assert not _guide_fleet(st, vel, 0, False, 19.0, 25.5, 60.0, 0.1, 1.5, 0.0, cfg,
                            np.array([100.0, 100.0]), True, 0.0, *args)
    with pytest.raises(ValueError, match="velocity_en"):
        g.command(vel[1], state(), 100.0)
    assert not _guide_fleet(st, np.ones((2, 2)), 0, False, 19.0, 25.5, 60.0, 0.1, 1.5, 0.0,
                            cfg,
                            np.array([100.0, -5.0]), True, 0.0, *args)
