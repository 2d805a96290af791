"""Builders for the MAVLink bridge tests: a run, synthetic snapshots, a GCS packer.

A uniquely named module (not conftest) so that tests import it unambiguously."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mav2

from cosim.sinks import ROLE_FOLLOWER, ROLE_LEADER, ROLE_PILOT, RunInfo, Snapshot, VehicleSample

ORIGIN = (47.397742, 8.545594, 488.0)   # lat, lon, MSL alt of the ENU origin
R_EARTH = 6378137.0


def make_run(n: int = 3, path=None, areas=(), out_dir=None) -> RunInfo:
    """A run of ``n`` vehicles; ``path`` a cosim.mission.MissionPath (None: no mission),
    ``areas`` ENU polygons."""
    return RunInfo(name="test", out_dir=out_dir, vehicle_ids=tuple(range(1, n + 1)),
                   origin_lat_deg=ORIGIN[0], origin_lon_deg=ORIGIN[1], origin_alt_m=ORIGIN[2],
                   path=path, spacing_m=40.0, duration_s=60.0, fdm="planar", realtime=False,
                   altitude_layers_m={i: 100.0 + 10 * i for i in range(1, n + 1)},
                   areas_of_interest=tuple(tuple(map(tuple, a)) for a in areas))


def make_sample(vid: int, t: float, leader: int, pilot_flown: bool = False) -> VehicleSample:
    """A vehicle on a circle, distinct per id, with consistent geodetic coordinates."""
    w = 0.05
    ang = w * t + vid
    e, n, u = 300.0 * math.cos(ang) + 50 * vid, 300.0 * math.sin(ang), 100.0 + 10 * vid
    ve, vn = -300.0 * w * math.sin(ang), 300.0 * w * math.cos(ang)
    lat = ORIGIN[0] + math.degrees(n / R_EARTH)
    lon = ORIGIN[1] + math.degrees(e / (R_EARTH * math.cos(math.radians(ORIGIN[0]))))
    role = ROLE_FOLLOWER if vid != leader else (ROLE_PILOT if pilot_flown else ROLE_LEADER)
    return VehicleSample(
        id=vid, role=role, east_m=e, north_m=n, up_m=u, lat_deg=lat, lon_deg=lon,
        alt_m=ORIGIN[2] + u, ve_mps=ve, vn_mps=vn, vu_mps=0.5, roll_rad=0.2, pitch_rad=0.05,
        heading_rad=math.atan2(ve, vn) % (2 * math.pi), airspeed_mps=16.0, groundspeed_mps=15.0,
        cmd_heading_rad=math.nan, cmd_airspeed_mps=16.0, cmd_altitude_m=u)


def make_snapshot(t: float, leader: int = 1, pilot_flown: bool = False, n: int = 3) -> Snapshot:
    return Snapshot(t=t, vehicles=tuple(make_sample(i, t, leader, pilot_flown)
                                        for i in range(1, n + 1)),
                    leader=leader, pilot_flown=pilot_flown, cost=1.0, path_east_m=0.0,
                    path_north_m=0.0)


@dataclass(frozen=True)
class FakeSuggestion:
    t: float
    leader: int
    best: int | None
    switch_in: float | None
    switch_now: bool
    merits: dict = field(default_factory=dict)
    pilot_flown: bool = False


class Gcs:
    """A ground station's packer: builds wire frames as system ``sysid`` would send them."""

    def __init__(self, sysid: int = 255, key: bytes | None = None, timestamp: int | None = None):
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=mav2.MAV_COMP_ID_MISSIONPLANNER)
        if key is not None:
            import time

            from cosim.sinks.mavlink_frames import unix_to_signing_timestamp
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = (timestamp if timestamp is not None
                                          else unix_to_signing_timestamp(time.time()))

    def pack(self, msg) -> bytes:
        return msg.pack(self.mav)

    def set_mode(self, vid: int, mode: int) -> bytes:
        return self.pack(mav2.MAVLink_set_mode_message(
            target_system=vid, base_mode=mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode=mode))

    def command(self, vid: int, cmd: int, *params: float) -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        return self.pack(mav2.MAVLink_command_long_message(
            target_system=vid, target_component=1, command=cmd, confirmation=0,
            param1=p[0], param2=p[1], param3=p[2], param4=p[3], param5=p[4], param6=p[5],
            param7=p[6]))

    def manual(self, vid: int, x: int, y: int) -> bytes:
        return self.pack(mav2.MAVLink_manual_control_message(
            target=vid, x=x, y=y, z=500, r=0, buttons=0))


