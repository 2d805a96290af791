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
