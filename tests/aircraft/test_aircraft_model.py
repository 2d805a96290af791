"""JSBSim-in-the-loop tests of the Aerosonde model, its autopilot and cosim.aircraft."""

import math
import os

import numpy as np
import pytest
from _aircraft_helpers import ORIGIN, fly, make_uav, wrap_deg

from cosim.aircraft import (
    UAV,
    AirStart,
    Atmosphere,
    GeoOrigin,
    available_models,
    model_envelope,
)

ENV = model_envelope("aerosonde")


def test_models_listed():
    assert "aerosonde" in available_models()


def test_inertia_cross_product_matches_beard_mclain():
    """Roll/yaw accelerations of a pure aileron moment follow B&M's Gamma coefficients.

    Guards the ixz sign (JSBSim negates the cross product) against regressions.
    """
    uav = make_uav(v=22.0)
    uav.set_property("ap/enabled", 0)
    uav.set_property("fcs/aileron-cmd-norm", 0.2)
    uav._fdm.set_trim_status(True)  # actuators pass their input at run_ic
    uav._fdm.run_ic()
    da = uav.get_property("fcs/aileron-pos-rad")
    qbar = uav.get_property("aero/qbar-psf") * 47.880259
    beta = uav.get_property("aero/beta-rad")
    assert abs(beta) < 1e-9
    qsb = qbar * 0.55 * 2.8956
    roll, yaw = qsb * 0.17 * da, qsb * -0.011 * da
    jx, jz, jxz = 0.824, 1.759, 0.120
    gam = jx * jz - jxz**2
    pdot = (jz * roll + jxz * yaw) / gam
    rdot = (jxz * roll + jx * yaw) / gam
    assert uav.get_property("accelerations/pdot-rad_sec2") == pytest.approx(pdot, rel=1e-3)
    assert uav.get_property("accelerations/rdot-rad_sec2") == pytest.approx(rdot, rel=1e-3)


@pytest.mark.parametrize("v", [ENV.v_min_mps, 22.0, ENV.v_max_mps])
def test_trim_then_straight_and_level_60s(v):
    uav = make_uav(v=v, heading=math.radians(30.0))
    assert uav.trim.success and uav.trim.nfev < 60
    assert max(abs(r) for r in uav.trim.residual) < 1e-6
    states = fly(uav, 60.0)
    alt = np.array([s.alt_m for s in states])
    spd = np.array([s.airspeed_mps for s in states])
    hdg = np.array([wrap_deg(s.heading_rad - math.radians(30.0)) for s in states])
    assert np.max(np.abs(alt - 150.0)) < 2.0
    assert np.max(np.abs(spd - v)) < 1.0
    assert np.max(np.abs(hdg)) < 2.0
    # it really flew: 60 s at v along 30 deg
    s = states[-1]
    assert math.hypot(s.east_m, s.north_m) == pytest.approx(60.0 * v, rel=0.01)
    assert math.degrees(math.atan2(s.east_m, s.north_m)) == pytest.approx(30.0, abs=0.5)
    assert uav.failures() == []


def test_heading_step_90deg():
    uav = make_uav(v=22.0)
    fly(uav, 1.0)
    t0 = uav.t
    uav.set_setpoints(heading_rad=math.radians(90.0))
    states = fly(uav, 25.0)
    t = np.array([s.t - t0 for s in states])
    err = np.array([wrap_deg(s.heading_rad - math.radians(90.0)) for s in states])
    bank = np.array([abs(s.roll_rad) for s in states])
    alt = np.array([s.alt_m for s in states])
    outside = np.nonzero(np.abs(err) > 3.0)[0]
    assert t[outside[-1]] < 20.0                       # settled within 3 deg in < 20 s
    assert np.max(err) < 10.0                          # overshoot past 90 deg
    assert np.max(bank) <= ENV.bank_limit_rad          # never beyond the bank limit
    assert np.max(bank) > ENV.bank_limit_rad - math.radians(3.0)  # and it used it
    assert np.max(np.abs(alt - 150.0)) < 5.0


def _settles_monotonically(y, target, tol):
    """No oscillation: overshoot below 10 % and at most one crossing of the target."""
    e = (np.asarray(y) - target) / abs(target - y[0])
    crossings = np.count_nonzero(np.diff(np.sign(e[np.abs(e) > 0.02])) != 0)
    return abs(y[-1] - target) < tol and np.max(-e * np.sign(e[0])) < 0.10 and crossings <= 1


def test_altitude_step_plus_20m():
    uav = make_uav(v=22.0)
    fly(uav, 1.0)
    uav.set_setpoints(altitude_m=170.0)
    states = fly(uav, 35.0)
    alt = [s.alt_m for s in states]
    assert _settles_monotonically(alt, 170.0, tol=0.5)
    assert max(abs(s.airspeed_mps - 22.0) for s in states) < 1.0


def test_airspeed_step_plus_3mps():
    uav = make_uav(v=22.0)
    fly(uav, 1.0)
    uav.set_setpoints(airspeed_mps=25.0)
    states = fly(uav, 20.0)
    spd = [s.airspeed_mps for s in states]
    assert _settles_monotonically(spd, 25.0, tol=0.1)
    assert max(abs(s.alt_m - 150.0) for s in states) < 2.0


def test_combined_climb_and_slowdown():
    """+60 m and -3 m/s at once (energy exchange) settles without stall or overspeed."""
    uav = make_uav(v=24.0)
    uav.set_setpoints(altitude_m=210.0, airspeed_mps=21.0)
    states = fly(uav, 50.0)
    assert abs(states[-1].alt_m - 210.0) < 1.0
    assert abs(states[-1].airspeed_mps - 21.0) < 0.3
    assert min(s.airspeed_mps for s in states) > ENV.v_stall_mps + 1.0
    assert uav.failures() == []


def test_steady_crosswind_wind_triangle():
    wind_e = 5.0
    uav = make_uav(v=22.0, atmosphere=Atmosphere(wind_east_mps=wind_e))
    s0 = uav.state()
    assert s0.airspeed_mps == pytest.approx(22.0, abs=1e-6)
    states = fly(uav, 40.0)
    late = states[len(states) // 2:]
    for s in late:
        assert abs(wrap_deg(s.heading_rad)) < 2.0
    ve = np.mean([s.ve_mps for s in late])
    vn = np.mean([s.vn_mps for s in late])
    # air velocity 22 m/s along the heading (north) plus the wind (east)
    assert ve == pytest.approx(wind_e, abs=0.1)
    assert vn == pytest.approx(22.0, abs=0.1)
    track = math.degrees(math.atan2(ve, vn))
    assert track == pytest.approx(math.degrees(math.atan2(wind_e, 22.0)), abs=0.3)


def test_turbulence_is_seeded_and_deterministic():
    def history(seed):
        uav = make_uav(atmosphere=Atmosphere(turbulence="moderate", seed=seed))
        return np.array([[s.east_m, s.north_m, s.up_m, s.roll_rad, s.airspeed_mps]
                         for s in fly(uav, 15.0)])

    a, b, c = history(7), history(7), history(8)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a[:, 3] - c[:, 3])) > 1e-3   # the seed matters
    assert np.std(a[:, 3]) > 1e-3                      # and there is turbulence


def test_instances_are_independent_of_stepping_order():
    # The runner steps its aircraft one after the other between two guidance ticks
    # (cosim.runner.truth.JsbsimTruth.step_fdm), not one step of each in turn: that is only the
    # same flight if no JSBSim instance shares state (a random generator, say) with another.
    def fleet():
        return [make_uav(vehicle_id=i, heading=0.5 * i,
                         atmosphere=Atmosphere(turbulence="moderate", seed=10 + i))
                for i in (1, 2, 3)]

    a, b = fleet(), fleet()
    for _ in range(40):
        for _ in range(6):
            for u in a:
                u.step()
        for u in b:
            for _ in range(6):
                u.step()
        assert [u.state() for u in a] == [u.state() for u in b]
    assert np.std([u.state().roll_rad for u in a]) > 1e-3   # they fly differently


def test_calm_runs_identical():
    h1 = [(s.east_m, s.north_m, s.up_m) for s in fly(make_uav(), 5.0)]
    h2 = [(s.east_m, s.north_m, s.up_m) for s in fly(make_uav(), 5.0)]
    assert h1 == h2


def test_start_position_and_enu_roundtrip():
    uav = UAV(2, origin=ORIGIN, start=AirStart(-1200.0, 800.0, 120.0, math.radians(200), 22.0))
    s = uav.state()
    assert s.vehicle == 2
    assert (s.east_m, s.north_m) == pytest.approx((-1200.0, 800.0), abs=0.01)
    assert s.alt_m == pytest.approx(120.0, abs=0.01)
    assert s.up_m == pytest.approx(120.0 - (1200**2 + 800**2) / (2 * 6.37e6), abs=0.05)
    assert math.degrees(s.heading_rad) == pytest.approx(200.0, abs=1e-6)
    lat, lon, h = ORIGIN.enu_to_geodetic(300.0, -400.0, 50.0)
    assert ORIGIN.geodetic_to_enu(lat, lon, h) == pytest.approx((300.0, -400.0, 50.0), abs=1e-6)


def test_silent_and_independent_of_cwd(tmp_path, capfd, monkeypatch):
    monkeypatch.chdir(tmp_path)
    uav = make_uav()
    fly(uav, 1.0)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert os.listdir(tmp_path) == []


def test_fresh_process_prints_nothing(tmp_path):
    """JSBSim's banner and model echo are silenced from the very first executive on."""
    import subprocess
    import sys

    code = ("from cosim.aircraft import UAV, AirStart, GeoOrigin\n"
            "u = UAV(1, origin=GeoOrigin(47, 8, 400), start=AirStart(0, 0, 100, 0, 22))\n"
            "u.run(1.0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, check=True)
    assert r.stdout == "" and r.stderr == ""


def test_model_loads_from_any_folder(tmp_path, monkeypatch):
    """As from an installed wheel: the models folder elsewhere, another working directory."""
    import shutil

    import cosim.aircraft as aircraft_mod

    shutil.copytree(aircraft_mod.aircraft_dir(), tmp_path / "data" / "aircraft")
    monkeypatch.setattr(aircraft_mod, "aircraft_dir", lambda: tmp_path / "data" / "aircraft")
    monkeypatch.chdir(tmp_path)
    uav = make_uav()
    assert uav.trim.success and uav.run(2.0)


def test_numeric_turbulence_maps_to_milspec_levels():
    assert Atmosphere(turbulence=0.0).turbulence_params() == (0.0, 0)
    assert Atmosphere(turbulence=3.0).turbulence_params() == (3.0, 3)
    assert Atmosphere(turbulence=20.0).turbulence_params() == (20.0, 4)
    assert Atmosphere(turbulence="severe").turbulence_params()[1] == 6


# --- failures -------------------------------------------------------------------------------

def test_ground_contact_terminates():
    uav = make_uav(v=22.0, alt=60.0, vehicle_id=3)
    uav.set_property("ap/enabled", 0)
    uav.set_property("fcs/elevator-cmd-norm", 0.3)   # nose down
    uav.set_property("fcs/throttle-cmd-norm", 0.5)
    flying = uav.run(30.0)
    assert not flying
    events = uav.failures()
    assert [f.kind for f in events][-1] == "ground"
    assert events[-1].vehicle == 3 and 0.0 < events[-1].t < 30.0
    assert uav.terminated is events[-1]
    t_end = uav.t
    assert uav.step() is False and uav.t == t_end      # not flown through
    assert uav.failures() == []                        # reported once


def test_overspeed_in_a_dive():
    uav = make_uav(v=24.0, alt=800.0)
    uav.set_property("ap/enabled", 0)
    uav.set_property("fcs/elevator-cmd-norm", 0.15)
    uav.set_property("fcs/throttle-cmd-norm", 1.0)
    uav.run(25.0)
    kinds = [f.kind for f in uav.failures()]
    assert "overspeed" in kinds
    assert kinds.count("overspeed") == 1 or kinds[0] == "overspeed"


def test_stall_in_a_sharp_updraft():
    """A 12 m/s updraft raises alpha past the stall limit: reported, once, flight goes on."""
    uav = make_uav(v=20.0, alt=300.0)
    fly(uav, 0.5)
    uav.set_property("atmosphere/wind-down-fps", -12.0 / 0.3048)
    uav.run(0.5)
    events = uav.failures()
    assert [f.kind for f in events] == ["stall"]
    assert "alpha" in events[0].message
    assert uav.terminated is None


def test_nan_state_is_a_failure():
    uav = make_uav()
    uav._fdm["atmosphere/wind-north-fps"] = float("nan")   # white-box: poison the FDM
    results = [uav.step() for _ in range(3)]
    assert results[-2:] == [False, False]                  # detected within 2 FDM steps
    assert [f.kind for f in uav.failures()] == ["nan"]
    assert uav.terminated.kind == "nan"


# --- bad input ------------------------------------------------------------------------------

def test_unknown_model_lists_available():
    with pytest.raises(ValueError, match=r"unknown aircraft model 'cessna'.*aerosonde"):
        UAV(1, "cessna", origin=ORIGIN, start=AirStart(0, 0, 100, 0, 22))


@pytest.mark.parametrize("alt", [-10.0, 0.0, 2.0])
def test_start_below_ground_refused(alt):
    with pytest.raises(ValueError, match="below ground"):
        UAV(1, origin=ORIGIN, start=AirStart(0, 0, alt, 0, 22))


def test_start_below_stall_speed_refused():
    with pytest.raises(ValueError, match=r"airspeed 10 m/s outside.*stall speed"):
        UAV(1, origin=ORIGIN, start=AirStart(0, 0, 100, 0, 10.0))


@pytest.mark.parametrize("bad", [
    dict(origin=GeoOrigin(47, 8), fdm_rate_hz=10),
    dict(origin=GeoOrigin(47, 8), fdm_rate_hz=float("nan")),
])
def test_bad_rates_refused(bad):
    with pytest.raises(ValueError, match="fdm_rate_hz"):
        UAV(1, start=AirStart(0, 0, 100, 0, 22), **bad)


def test_bad_records_refused():
    with pytest.raises(ValueError, match="lat_deg"):
        GeoOrigin(95.0, 0.0)
    with pytest.raises(ValueError, match="turbulence"):
        Atmosphere(turbulence="stormy")
    with pytest.raises(ValueError, match="airspeed_mps"):
        AirStart(0, 0, 100, 0, float("inf"))
    with pytest.raises(TypeError):
        Atmosphere(gusts=3.0)
    uav = make_uav()
    with pytest.raises(ValueError, match="altitude setpoint"):
        uav.set_setpoints(altitude_m=-5.0)
    with pytest.raises(ValueError, match="heading_rad"):
        uav.set_setpoints(heading_rad=float("nan"))
    with pytest.raises(RuntimeError, match="lacks JSBSim property"):
        uav.set_property("ap/altitude-setpoint-ft", 100.0)   # a typo is not created


def test_fleet_reads_every_uav_as_uav_state_does_bit_for_bit():
    """UAVFleet.read (one compiled JSBSim -> SI conversion for all UAVs) gives exactly the
    numbers of UAV.state, at every step and over a turn, its partial reads the same
    columns of their parts, and a terminated UAV keeps its last valid row."""
    from cosim.aircraft import FLEET_FIELDS, MOTION_FIELDS, TRACK_FIELDS, UAVFleet

    origin = GeoOrigin(47.4, 8.5, 400.0)
    uavs = [UAV(i + 1, origin=origin, start=AirStart(60.0 * i, -30.0 * i, 100.0 + 15 * i,
                                                      math.radians(40.0 * i), 22.0))
            for i in range(3)]
    fleet = UAVFleet(uavs)
    uavs[1].set_setpoints(heading_rad=math.radians(200.0), airspeed_mps=25.0)
    for _ in range(40):
        for u in uavs:
            u.run(0.05)
        track = fleet.read("track").copy()
        motion = fleet.read("motion").copy()
        with pytest.raises(RuntimeError, match="'motion'"):
            fleet.state(0)
        full = fleet.read()
        for i, u in enumerate(uavs):
            s = u.state()
            assert fleet.state(i) == s
            assert full[i].tolist() == [getattr(s, f) for f in FLEET_FIELDS]
            for part, fields in ((motion, MOTION_FIELDS), (track, TRACK_FIELDS)):
                assert [part[i, FLEET_FIELDS.index(f)] for f in fields] == [
                    getattr(s, f) for f in fields]
    before = fleet.read().copy()
    uavs[2]._terminated = "crashed"   # as UAV._fail(terminate=True) leaves it
    uavs[0].run(0.5)
    uavs[2]._fdm.run()
    for part in ("track", "motion"):
        after = fleet.read(part).copy()
        np.testing.assert_array_equal(after[2], before[2])
        assert after[0, 1] != before[0, 1]
    track = fleet.read("track").copy()
    uavs[1]._terminated = "crashed"   # after a read of the track only
    uavs[1]._fdm.run()
    for part in ("motion", "all"):
        after = fleet.read(part)
        np.testing.assert_array_equal(after[2], before[2])   # still its full last read
        for f in TRACK_FIELDS:   # one instant: the last read's columns, the rest unknown
            j = FLEET_FIELDS.index(f)
            assert after[1, j] == track[1, j]
        assert np.isnan(after[1, FLEET_FIELDS.index("roll_rad")])
        assert np.isnan(after[1, FLEET_FIELDS.index("t")])
    after = fleet.read()
    assert after[0, 0] > before[0, 0]
    with pytest.raises(ValueError, match="UAVFleet"):
        UAVFleet([])
