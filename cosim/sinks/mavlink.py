"""MAVLink bridge: every simulated UAV a MAVLink vehicle, the ground station the pilot's interface.

The only module of cosim that imports pymavlink, and long for that reason: every message the
bridge builds or reads is written here, while the jobs that need no pymavlink live beside it
(framing and signing, transport, mission lists, telemetry log). Two pure halves and one
stateful shell:

* :func:`encode` — one telemetry message of one vehicle from a :class:`VehicleSample` and the
  simulation time (no sockets, no clocks);
* :func:`decode` — one received message, with what the bridge knows (:class:`TeamView`), to a
  :class:`Decoded` record of effects: pilot commands, replies, stream-rate changes;
* :class:`MavlinkBridge` — the :class:`cosim.sinks.Sink`: receive threads, signing, rate
  limits, the telemetry schedule on simulation time, the manual-control timeout, the
  announcements of the advice (:func:`announcement`, pure) and the telemetry log.

The mission, fence and rally lists and the mission protocol's answers are in
:mod:`cosim.sinks.mavlink_mission` (pure, without pymavlink), the .tlog format in
:mod:`cosim.sinks.mavlink_tlog`; see docs/mavlink.md for what a ground station sees.

Mode mapping (ArduPlane custom modes, ``PLANE_MODE`` in ardupilotmega.xml, so ground stations
print familiar names): the autonomous leader reports AUTO (10), a pilot-flown leader FBWA (5)
(or MANUAL (0) etc. if that is what the pilot selected), followers GUIDED (15).
Pilot commands in: mode AUTO on vehicle j designates j as leader (or releases a pilot-flown
leader j); a manual mode (MANUAL, STABILIZE, FBWA, FBWB, CRUISE) on the leader takes manual
control (on a follower: designates it, then takes manual control); MAV_CMD_DO_FOLLOW(param1=l)
sent to a follower designates l. While pilot-flown, MANUAL_CONTROL x/y (or RC override
channels 2/1) are the paper's planar velocity v(t): x forward = north, y right = east, full
deflection = ``MAN_SPD_MAX`` m/s. No input for ``MAN_TIMEOUT`` s of simulation time hands the
leader back to autonomous flight (a ``Release(source="mavlink-timeout")``, which the runner logs).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

import cosim
from cosim.pilot import (
    PilotCommand,
    Release,
    SelectLeader,
    TakeManual,
    stick_velocity,
)
from cosim.sinks import (
    ROLE_FOLLOWER,
    ROLE_LEADER,
    ROLE_PILOT,
    Event,
    RunInfo,
    Snapshot,
    VehicleSample,
)
from cosim.sinks.mavlink_frames import (
    RateLimiter,
    SigningState,
    load_signing_key,
    split_datagram,
    unix_to_signing_timestamp,
)
from cosim.sinks.mavlink_mission import (
    MissionReply,
    Missions,
    build_missions,
    location_ints,
    mission_reply,
)
from cosim.sinks.mavlink_tlog import TLOG_NAME, TlogWriter
from cosim.sinks.mavlink_transport import UdpEndpoint, parse_url

__all__ = [
    "DEFAULT_INTERVALS_S",
    "BridgeSettings",
    "Decoded",
    "Inbound",
    "MavlinkBridge",
    "TeamView",
    "announcement",
    "decode",
    "encode",
    "load_signing_key",
    "param_table",
    "statustext_messages",
    "suggestion_text",
]

log = logging.getLogger(__name__)

COMP_ID = mav2.MAV_COMP_ID_AUTOPILOT1      # component 1 of every vehicle

# ArduPlane custom modes (ardupilotmega.xml, enum PLANE_MODE).
MODE_MANUAL = mav2.PLANE_MODE_MANUAL               # 0
MODE_STABILIZE = mav2.PLANE_MODE_STABILIZE         # 2
MODE_FBWA = mav2.PLANE_MODE_FLY_BY_WIRE_A          # 5
MODE_FBWB = mav2.PLANE_MODE_FLY_BY_WIRE_B          # 6
MODE_CRUISE = mav2.PLANE_MODE_CRUISE               # 7
MODE_AUTO = mav2.PLANE_MODE_AUTO                   # 10
MODE_GUIDED = mav2.PLANE_MODE_GUIDED               # 15
MANUAL_MODES = frozenset({MODE_MANUAL, MODE_STABILIZE, MODE_FBWA, MODE_FBWB, MODE_CRUISE})

# Telemetry streamed by default, interval in seconds (issue 7; ArduPilot sends HOME_POSITION
# on request and on change; a slow stream keeps late-joining ground stations informed).
M = mav2
DEFAULT_INTERVALS_S: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    M.MAVLINK_MSG_ID_VFR_HUD: 0.25,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 5.0,
}
# REQUEST_MESSAGE may also ask for these once.
REQUESTABLE = frozenset(DEFAULT_INTERVALS_S) | {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
MAX_INTERVAL_S = 3600.0        # SET_MESSAGE_INTERVAL clamps to [1/rate_hz, this]

# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM, common.xml; grouping as ArduPilot's
# GCS_MAVLINK stream lists for the messages we have).
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                                        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
}
DATA_STREAMS[M.MAV_DATA_STREAM_ALL] = tuple(m for g in list(DATA_STREAMS.values()) for m in g)

# Capabilities we implement (MAV_PROTOCOL_CAPABILITY, common.xml): MAVLink 2, float params
# encoded by C cast (as ArduPilot), COMMAND_INT, the mission protocol (float and int items)
# with fence and rally lists: QGroundControl asks for fences and rally points only when
# these bits are set. Not FTP, not offboard setpoints.
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)

# MAVLink FTP (https://mavlink.io/en/services/ftp.html): NAK opcode and error code.
FTP_OPCODE_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7

STATUSTEXT_LEN = 50
SEV_NOTICE = M.MAV_SEVERITY_NOTICE
SEV_WARNING = M.MAV_SEVERITY_WARNING
SEV_INFO = M.MAV_SEVERITY_INFO

UINT16_MAX = 65535
INT16_MAX = 32767

# Messages the bridge acts on; everything else is dropped in the receive thread.
HANDLED = frozenset({
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SET_MODE, M.MAVLINK_MSG_ID_COMMAND_LONG,
    M.MAVLINK_MSG_ID_COMMAND_INT, M.MAVLINK_MSG_ID_MANUAL_CONTROL,
    M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE, M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
    M.MAVLINK_MSG_ID_PARAM_REQUEST_READ, M.MAVLINK_MSG_ID_PARAM_SET,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, M.MAVLINK_MSG_ID_MISSION_COUNT,
    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
    M.MAVLINK_MSG_ID_MISSION_REQUEST, M.MAVLINK_MSG_ID_MISSION_ACK,
    M.MAVLINK_MSG_ID_MISSION_ITEM, M.MAVLINK_MSG_ID_MISSION_ITEM_INT,
    M.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST, M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL,
    M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM, M.MAVLINK_MSG_ID_SETUP_SIGNING,
    M.MAVLINK_MSG_ID_TIMESYNC,
})


# Checksum seeds of the dialect: frames of unknown ids (no CRC_EXTRA) cannot be checked and are
# dropped as "unknown message ids".
CRC_EXTRAS: dict[int, int] = {mid: cls.crc_extra for mid, cls in M.mavlink_map.items()}

# Mission-protocol messages, by the request name cosim.sinks.mavlink_mission answers.
MISSION_REQUESTS: dict[int, str] = {
    M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: "request_list",
    M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: "request_int",
    M.MAVLINK_MSG_ID_MISSION_REQUEST: "request",
    M.MAVLINK_MSG_ID_MISSION_COUNT: "count",
    M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: "clear_all",
    M.MAVLINK_MSG_ID_MISSION_ITEM: "item",
    M.MAVLINK_MSG_ID_MISSION_ITEM_INT: "item",
    M.MAVLINK_MSG_ID_MISSION_WRITE_PARTIAL_LIST: "write_partial_list",
    M.MAVLINK_MSG_ID_MISSION_ACK: "ack",
}

# Received frames held for the telemetry log between two ticks; more are counted, not logged.
TLOG_RX_MAX = 4096


# --------------------------------------------------------------------------------------------
# Settings and parameters
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BridgeSettings:
    """Team-wide values a ground station may read and set as parameters."""

    manual_timeout_s: float = 1.5     # MAN_TIMEOUT; ArduPlane's FS_SHORT_TIMEOUT default 1.5 s
    manual_speed_max_mps: float = 25.0  # MAN_SPD_MAX: full stick deflection, m/s

    def __post_init__(self):
        for name, (lo, hi) in _SETTING_RANGES.items():
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"MAVLink bridge: {name}={v!r} must be in [{lo}, {hi}]")


_SETTING_RANGES = {"manual_timeout_s": (0.1, 60.0), "manual_speed_max_mps": (1.0, 100.0)}

PARAM_INT = M.MAV_PARAM_TYPE_INT32
PARAM_REAL = M.MAV_PARAM_TYPE_REAL32
# name -> (type, writable setting field or None). Order fixes param_index.
_PARAMS: tuple[tuple[str, int, str | None], ...] = (
    ("SYSID_THISMAV", PARAM_INT, None),   # ArduPilot's name for the vehicle's system id
    ("FOLL_SYSID", PARAM_INT, None),      # ArduPilot AP_Follow's name: whom this one follows
    ("COSIM_ROLE", PARAM_INT, None),      # 0 follower, 1 autonomous leader, 2 pilot-flown leader
    ("COSIM_NUM_UAV", PARAM_INT, None),
    ("COSIM_SPACING", PARAM_REAL, None),  # formation spacing k, m
    ("COSIM_ALT_LAYER", PARAM_REAL, None),  # this vehicle's altitude layer, m above origin
    ("MAN_TIMEOUT", PARAM_REAL, "manual_timeout_s"),
    ("MAN_SPD_MAX", PARAM_REAL, "manual_speed_max_mps"),
)
PARAM_NAMES = tuple(p[0] for p in _PARAMS)
ROLE_CODE = {ROLE_FOLLOWER: 0, ROLE_LEADER: 1, ROLE_PILOT: 2}


@dataclass(frozen=True)
class TeamView:
    """What :func:`decode` may know: the team as the bridge last saw it."""

    t: float
    vehicle_ids: tuple[int, ...]
    leader: int
    pilot_flown: bool
    gcs_sysid: int = 255
    signing: bool = False
    settings: BridgeSettings = field(default_factory=BridgeSettings)
    spacing_m: float = 0.0
    altitude_layers_m: Mapping[int, float] = field(default_factory=dict)
    intervals_s: Mapping[tuple[int, int], float] = field(default_factory=dict)  # inf = off
    missions: Mapping[int, Missions] = field(default_factory=dict)  # what each vehicle serves

    def role(self, vid: int) -> str:
        if vid != self.leader:
            return ROLE_FOLLOWER
        return ROLE_PILOT if self.pilot_flown else ROLE_LEADER


def param_table(view: TeamView, vid: int) -> list[tuple[str, float, int]]:
    """Vehicle ``vid``'s parameters as ``(name, value, MAV_PARAM_TYPE)``, in index order."""
    role = view.role(vid)
    values = {
        "SYSID_THISMAV": vid,
        "FOLL_SYSID": view.leader if role == ROLE_FOLLOWER else 0,
        "COSIM_ROLE": ROLE_CODE[role],
        "COSIM_NUM_UAV": len(view.vehicle_ids),
        "COSIM_SPACING": view.spacing_m,
        "COSIM_ALT_LAYER": float(view.altitude_layers_m.get(vid, 0.0)),
        "MAN_TIMEOUT": view.settings.manual_timeout_s,
        "MAN_SPD_MAX": view.settings.manual_speed_max_mps,
    }
    return [(name, float(values[name]), ptype) for name, ptype, _ in _PARAMS]


def _param_value_msg(view: TeamView, vid: int, index: int) -> Any:
    name, value, ptype = param_table(view, vid)[index]
    return M.MAVLink_param_value_message(
        param_id=name.encode("ascii"), param_value=value, param_type=ptype,
        param_count=len(_PARAMS), param_index=index)


# --------------------------------------------------------------------------------------------
# Encode (pure)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TelemetryContext:
    """Run-wide facts :func:`encode` needs beyond one vehicle sample."""

    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float
    leader: int
    pilot_flown: bool
    manual_mode: int = MODE_FBWA          # custom mode shown for a pilot-flown leader
    body_rates_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fence_present: bool = False           # the vehicle serves a fence (areas of interest)


def _int(x: float, lo: int, hi: int, nan: int = 0) -> int:
    """Round and clamp to the field's integer range; NaN/inf becomes ``nan``."""
    if not math.isfinite(x):
        return nan
    return int(min(hi, max(lo, round(x))))


def _f(x: float, nan: float = 0.0) -> float:
    return float(x) if math.isfinite(x) else nan


def _cdeg(rad: float) -> int:
    """Angle -> centidegrees 0..35999, UINT16_MAX if unknown (GLOBAL_POSITION_INT.hdg)."""
    if not math.isfinite(rad):
        return UINT16_MAX
    return round(math.degrees(rad) * 100.0) % 36000


def mode_of(sample_role: str, manual_mode: int = MODE_FBWA) -> tuple[int, int]:
    """``(base_mode, custom_mode)`` for a role (MAV_MODE_FLAG bits as ArduPlane sets them)."""
    flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
    if sample_role == ROLE_LEADER:
        return flags | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED \
            | M.MAV_MODE_FLAG_AUTO_ENABLED, MODE_AUTO
    if sample_role == ROLE_PILOT:
        f = flags | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if manual_mode != MODE_MANUAL:
            f |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
        return f, manual_mode
    return flags | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED, MODE_GUIDED


def encode(msgid: int, v: VehicleSample, t: float, ctx: TelemetryContext) -> Any:
    """One telemetry message of vehicle ``v`` at simulation time ``t`` (s).

    Units follow the MAVLink definitions (common.xml): degE7, mm, cm/s, cdeg, rad. The local
    ENU velocity becomes NED (vx north, vy east, vz down). ``time_boot_ms`` is simulation time.

    Raises
    ------
    ValueError
        For a message id this bridge does not produce.
    """
    t_ms = _int(t * 1e3, 0, 2**32 - 1)
    if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
        role = v.role if v.id != ctx.leader else (ROLE_PILOT if ctx.pilot_flown else ROLE_LEADER)
        base, custom = mode_of(role, ctx.manual_mode)
        return M.MAVLink_heartbeat_message(
            type=M.MAV_TYPE_FIXED_WING, autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode=base, custom_mode=custom, system_status=M.MAV_STATE_ACTIVE,
            mavlink_version=3)
    if msgid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        return M.MAVLink_global_position_int_message(
            time_boot_ms=t_ms, lat=_int(v.lat_deg * 1e7, -900000000, 900000000),
            lon=_int(v.lon_deg * 1e7, -1800000000, 1800000000),
            alt=_int(v.alt_m * 1e3, -2**31, 2**31 - 1),
            relative_alt=_int((v.alt_m - ctx.origin_alt_m) * 1e3, -2**31, 2**31 - 1),
            vx=_int(v.vn_mps * 100, -INT16_MAX, INT16_MAX),
            vy=_int(v.ve_mps * 100, -INT16_MAX, INT16_MAX),
            vz=_int(-v.vu_mps * 100, -INT16_MAX, INT16_MAX), hdg=_cdeg(v.heading_rad))
    if msgid == M.MAVLINK_MSG_ID_ATTITUDE:
        yaw = math.remainder(v.heading_rad, 2 * math.pi) if math.isfinite(v.heading_rad) else 0.0
        p, q, r = ctx.body_rates_radps
        return M.MAVLink_attitude_message(
            time_boot_ms=t_ms, roll=_f(v.roll_rad), pitch=_f(v.pitch_rad), yaw=yaw,
            rollspeed=_f(p), pitchspeed=_f(q), yawspeed=_f(r))
    if msgid == M.MAVLINK_MSG_ID_VFR_HUD:
        hdg = _cdeg(v.heading_rad)
        return M.MAVLink_vfr_hud_message(
            airspeed=_f(v.airspeed_mps), groundspeed=_f(v.groundspeed_mps),
            heading=0 if hdg == UINT16_MAX else hdg // 100, throttle=0,
            alt=_f(v.alt_m), climb=_f(v.vu_mps))
    if msgid == M.MAVLINK_MSG_ID_SYS_STATUS:
        sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                   | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                   | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
                   | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                   | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                   | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
        # Geofence, as ArduPilot reports it: present when a fence is served, not enabled
        # (nothing enforces the areas of interest), and healthy always, since a cleared
        # health bit is what ground stations read as a breach (MAVProxy: "fence breach").
        fence = M.MAV_SYS_STATUS_GEOFENCE
        return M.MAVLink_sys_status_message(
            onboard_control_sensors_present=sensors | (fence if ctx.fence_present else 0),
            onboard_control_sensors_enabled=sensors,
            onboard_control_sensors_health=sensors | fence, load=0, voltage_battery=UINT16_MAX,
            current_battery=-1, battery_remaining=-1, drop_rate_comm=0, errors_comm=0,
            errors_count1=0, errors_count2=0, errors_count3=0, errors_count4=0)
    if msgid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
        cog = math.atan2(v.ve_mps, v.vn_mps) if math.isfinite(v.ve_mps + v.vn_mps) else math.nan
        return M.MAVLink_gps_raw_int_message(
            time_usec=_int(t * 1e6, 0, 2**63 - 1), fix_type=M.GPS_FIX_TYPE_3D_FIX,
            lat=_int(v.lat_deg * 1e7, -900000000, 900000000),
            lon=_int(v.lon_deg * 1e7, -1800000000, 1800000000),
            alt=_int(v.alt_m * 1e3, -2**31, 2**31 - 1), eph=100, epv=100,
            vel=_int(v.groundspeed_mps * 100, 0, UINT16_MAX - 1, UINT16_MAX),
            cog=_cdeg(cog), satellites_visible=12)
    if msgid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        return M.MAVLink_extended_sys_state_message(
            vtol_state=M.MAV_VTOL_STATE_UNDEFINED, landed_state=M.MAV_LANDED_STATE_IN_AIR)
    if msgid == M.MAVLINK_MSG_ID_HOME_POSITION:
        return M.MAVLink_home_position_message(
            latitude=_int(ctx.origin_lat_deg * 1e7, -900000000, 900000000),
            longitude=_int(ctx.origin_lon_deg * 1e7, -1800000000, 1800000000),
            altitude=_int(ctx.origin_alt_m * 1e3, -2**31, 2**31 - 1), x=0.0, y=0.0, z=0.0,
            q=[1.0, 0.0, 0.0, 0.0], approach_x=0.0, approach_y=0.0, approach_z=0.0,
            time_usec=_int(t * 1e6, 0, 2**63 - 1))
    if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        major, minor, patch = _version_triple(cosim.__version__)
        # flight_sw_version: major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE (common.xml)
        sw = (major << 24) | (minor << 16) | (patch << 8) | M.FIRMWARE_VERSION_TYPE_DEV
        return M.MAVLink_autopilot_version_message(
            capabilities=CAPABILITIES, flight_sw_version=sw, middleware_sw_version=0,
            os_sw_version=0, board_version=0, flight_custom_version=b"cosim\0\0\0",
            middleware_custom_version=b"\0" * 8, os_custom_version=b"\0" * 8, vendor_id=0,
            product_id=0, uid=v.id)
    raise ValueError(f"encode: message id {msgid} is not produced by the MAVLink bridge")


def _version_triple(version: str) -> tuple[int, int, int]:
    """(major, minor, patch) of a PEP 440 version, e.g. '0.2.0rc1' -> (0, 2, 0); each
    clamped to the byte it gets in flight_sw_version."""
    import re

    nums = [int(m.group()) if (m := re.match(r"\d+", x)) else 0 for x in version.split(".")[:3]]
    nums += [0] * (3 - len(nums))
    return tuple(min(n, 255) for n in nums)  # type: ignore[return-value]


def statustext_messages(text: str, severity: int, chunk_id: int = 1) -> list[Any]:
    """STATUSTEXT message(s) for ``text``: one if it fits 50 characters, else chunks.

    Chunks share a nonzero ``id`` and count ``chunk_seq`` from 0; a text that fills the last
    chunk exactly gets an empty terminating chunk (common.xml, STATUSTEXT).
    """
    data = text.encode("ascii", errors="replace")
    if len(data) <= STATUSTEXT_LEN:
        return [M.MAVLink_statustext_message(severity=severity, text=data, id=0, chunk_seq=0)]
    chunks = [data[i:i + STATUSTEXT_LEN] for i in range(0, len(data), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    cid = 1 + (chunk_id - 1) % UINT16_MAX
    return [M.MAVLink_statustext_message(severity=severity, text=c, id=cid, chunk_seq=i)
            for i, c in enumerate(chunks[:256])]


def suggestion_text(leader: int, best: int | None, switch_in: float | None,
                    switch_now: bool) -> str:
    """The pilot-facing sentence for an advisor suggestion."""
    if best is None or best == leader:
        return f"keep UAV {leader} as leader"
    if switch_now:
        return f"switch to UAV {best} now"
    if switch_in is None or not math.isfinite(switch_in):
        return f"UAV {best} would lead better"
    if switch_in < 0.5:
        return f"switch to UAV {best} in <1 s"
    return f"switch to UAV {best} in {switch_in:.0f} s"


@dataclass(frozen=True)
class Announcement:
    """An advisor suggestion as announced to the pilot (STATUSTEXT)."""

    key: tuple[int, int | None, bool]   # (leader, suggested vehicle or None = keep, now)
    text: str
    switch_in: float | None             # s to the suggested switch, when announced
    t: float                            # simulation time of the announcement, s


def announcement(prev: Announcement | None, t: float, leader: int, best: int | None,
                 switch_in: float | None, switch_now: bool) -> Announcement | None:
    """What to announce for the advice at simulation time ``t`` (s), or None: no news. Pure.

    News is another leader, suggested vehicle or "now" (a suggestion of the leader itself
    means keep it), or a suggested switching time that moved by more than max(2 s, 25 %) from
    where the last announcement's countdown has got to. The countdown stops at zero: a switch
    that is due and still advised is not news again. Never the same text twice in a row.
    """
    if best == leader:
        best = None
    key = (leader, best, bool(switch_now) and best is not None)
    text = suggestion_text(leader, best, switch_in, switch_now)
    if prev is not None:
        if text == prev.text:
            return None
        if key == prev.key:
            if switch_in is None or prev.switch_in is None:
                return None
            predicted = max(0.0, prev.switch_in - (t - prev.t))
            if abs(switch_in - predicted) <= max(2.0, 0.25 * predicted):
                return None
    return Announcement(key, text, switch_in, t)


def suggestion_values(t: float, leader: int, best: int | None, switch_in: float | None,
                      switch_now: bool, merits: Mapping[int, float]) -> list[Any]:
    """NAMED_VALUE_FLOATs for machines: SUGG_UAV (0 = none), SUGG_IN (s, -1 = none),
    SUGG_NOW (0/1), MERIT_<id> (cost saved by switching to id, m^2 s)."""
    t_ms = _int(t * 1e3, 0, 2**32 - 1)
    vals = [("SUGG_UAV", float(best or 0)),
            ("SUGG_IN", float(switch_in) if switch_in is not None else -1.0),
            ("SUGG_NOW", 1.0 if switch_now else 0.0)]
    vals += [(f"MERIT_{vid}", float(m)) for vid, m in sorted(merits.items())]
    return [M.MAVLink_named_value_float_message(time_boot_ms=t_ms, name=n.encode(), value=x)
            for n, x in vals]


# --------------------------------------------------------------------------------------------
# Decode (pure)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Inbound:
    """One received, CRC-checked message and who sent it."""

    msg: Any                 # a pymavlink MAVLink_message
    sysid: int
    compid: int
    signed_ok: bool = False  # carried a signature that verified (timestamp included)
    sender: tuple = ()       # (host, port) of the datagram


@dataclass(frozen=True)
class Decoded:
    """Effects of one message; the bridge applies them in this order."""

    commands: tuple[PilotCommand, ...] = ()
    replies: tuple[tuple[int, Any], ...] = ()       # (from vehicle id, message)
    send_now: tuple[tuple[int, int], ...] = ()      # (vehicle id, message id) telemetry now
    intervals: tuple[tuple[int, int, float | None], ...] = ()  # (vid, msgid, s | None=default)
    settings: BridgeSettings | None = None
    manual_input: bool = False                      # a valid stick input (resets the timeout)
    manual_mode: int | None = None                  # custom mode the pilot asked for
    drop: str = ""                                  # why nothing (more) was done, for counters


def _authorized(inb: Inbound, view: TeamView) -> bool:
    """Control is accepted from the configured ground station only, and signed if so set."""
    return inb.sysid == view.gcs_sysid and (inb.signed_ok or not view.signing)


def _targets(target_system: int, target_component: int, view: TeamView) -> tuple[int, ...]:
    if target_component not in (0, COMP_ID):
        return ()
    if target_system == 0:
        return view.vehicle_ids
    return (target_system,) if target_system in view.vehicle_ids else ()


def _ack(inb: Inbound, vid: int, command: int, result: int) -> tuple[int, Any]:
    return vid, M.MAVLink_command_ack_message(
        command=command, result=result, progress=0, result_param2=0,
        target_system=inb.sysid, target_component=inb.compid)


def _finite(*xs: float) -> bool:
    return all(isinstance(x, int | float) and math.isfinite(x) for x in xs)


def _mode_change(vid: int, custom: int, view: TeamView, source: str
                 ) -> tuple[int, tuple[PilotCommand, ...], int | None]:
    """Map a mode request on vehicle ``vid`` to pilot commands: (MAV_RESULT, commands, mode)."""
    leader, pf = view.leader, view.pilot_flown
    if custom == MODE_AUTO:
        if vid != leader:
            return M.MAV_RESULT_ACCEPTED, (SelectLeader(vid, source=source),), None
        if pf:
            return M.MAV_RESULT_ACCEPTED, (Release(source=source),), None
        return M.MAV_RESULT_ACCEPTED, (), None
    if custom in MANUAL_MODES:
        if vid != leader:
            return (M.MAV_RESULT_ACCEPTED,
                    (SelectLeader(vid, source=source), TakeManual(source=source)), custom)
        if pf:
            return M.MAV_RESULT_ACCEPTED, (), custom
        return M.MAV_RESULT_ACCEPTED, (TakeManual(source=source),), custom
    if custom == MODE_GUIDED:
        # Followers are GUIDED already; the leader stops leading only when another is chosen.
        return (M.MAV_RESULT_ACCEPTED if vid != leader else M.MAV_RESULT_DENIED), (), None
    return M.MAV_RESULT_UNSUPPORTED, (), None


def _interval_for(rate_hz: float, start: bool) -> float:
    return math.inf if (not start or rate_hz <= 0) else 1.0 / rate_hz


def decode(inb: Inbound, view: TeamView) -> Decoded:
    """Turn one received message into effects. Pure: reads ``view``, changes nothing.

    Values are checked (finite, in range); commands for unknown system ids are dropped; control
    (mode changes, follow, manual input, stream rates, parameter writes) is honoured only from
    the configured ground-station system id and, with a signing key, only when signed.
    Requests that only read (parameters, mission list, messages) are answered for anyone.
    """
    msg = inb.msg
    mid = msg.get_msgId()
    auth = _authorized(inb, view)
    src = f"mavlink:{inb.sysid}"

    if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
        return Decoded()
    if mid == M.MAVLINK_MSG_ID_SETUP_SIGNING:
        # Keys are configured out of band (--mavlink-key); a link must never change them.
        return Decoded(drop="setup_signing_refused")
    if mid == M.MAVLINK_MSG_ID_TIMESYNC:
        if msg.tc1 != 0:
            return Decoded()
        ts = _int(view.t * 1e9, 0, 2**63 - 1)
        return Decoded(replies=tuple(
            (vid, M.MAVLink_timesync_message(tc1=ts, ts1=msg.ts1))
            for vid in view.vehicle_ids[:1]))

    if mid == M.MAVLINK_MSG_ID_SET_MODE:
        tg = _targets(msg.target_system, 0, view)
        if len(tg) != 1:
            return Decoded(drop="unknown_target")
        vid = tg[0]
        if not auth:
            return Decoded(replies=(_ack(inb, vid, mid, M.MAV_RESULT_DENIED),),
                           drop="unauthorized")
        if not msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or msg.custom_mode > 255:
            return Decoded(replies=(_ack(inb, vid, mid, M.MAV_RESULT_UNSUPPORTED),),
                           drop="invalid_value")
        result, cmds, mode = _mode_change(vid, msg.custom_mode, view, src)
        # ArduPilot acknowledges SET_MODE with COMMAND_ACK whose command is the message id 11.
        return Decoded(commands=cmds, replies=(_ack(inb, vid, mid, result),), manual_mode=mode)

    if mid in (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT):
        return _decode_command(inb, view, auth, src)

    if mid in (M.MAVLINK_MSG_ID_MANUAL_CONTROL, M.MAVLINK_MSG_ID_RC_CHANNELS_OVERRIDE):
        if mid == M.MAVLINK_MSG_ID_MANUAL_CONTROL:
            target = msg.target
            if not (-1000 <= msg.x <= 1000 and -1000 <= msg.y <= 1000):
                return Decoded(drop="invalid_value")   # also INT16_MAX = "axis not used"
            x, y = msg.x / 1000.0, msg.y / 1000.0
        else:
            if msg.target_system not in view.vehicle_ids or msg.target_component not in (0, 1):
                return Decoded(drop="unknown_target")
            target = msg.target_system
            ch1, ch2 = msg.chan1_raw, msg.chan2_raw
            if ch1 in (0, UINT16_MAX) and ch2 in (0, UINT16_MAX):
                return Decoded()        # "no override" on both axes
            if not all(c in (0, UINT16_MAX) or 800 <= c <= 2200 for c in (ch1, ch2)):
                return Decoded(drop="invalid_value")
            # RC convention (ArduCopter): channel 1 roll, high = right; channel 2 pitch,
            # low = stick forward. "No override" counts as centred.
            y = 0.0 if ch1 in (0, UINT16_MAX) else max(-1.0, min(1.0, (ch1 - 1500) / 500))
            x = 0.0 if ch2 in (0, UINT16_MAX) else max(-1.0, min(1.0, (1500 - ch2) / 500))
        if target not in view.vehicle_ids:
            return Decoded(drop="unknown_target")
        if not auth:
            return Decoded(drop="unauthorized")
        if target != view.leader or not view.pilot_flown:
            return Decoded(drop="not_pilot_flown")
        # MANUAL_CONTROL's x is forward (north), its y right (east)
        vel = stick_velocity(y, x, view.settings.manual_speed_max_mps, src)
        return Decoded(commands=(vel,), manual_input=True)

    if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
        tg = _targets(msg.target_system, msg.target_component, view)
        if not tg:
            return Decoded(drop="unknown_target")
        return Decoded(replies=tuple((vid, _param_value_msg(view, vid, i))
                                     for vid in tg for i in range(len(_PARAMS))))
    if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
        tg = _targets(msg.target_system, msg.target_component, view)
        if not tg:
            return Decoded(drop="unknown_target")
        idx = _param_index(msg.param_id) if msg.param_index == -1 else msg.param_index
        if idx is None or not 0 <= idx < len(_PARAMS):
            return Decoded(drop="unknown_param")
        return Decoded(replies=tuple((vid, _param_value_msg(view, vid, idx)) for vid in tg))
    if mid == M.MAVLINK_MSG_ID_PARAM_SET:
        tg = _targets(msg.target_system, msg.target_component, view)
        if not tg:
            return Decoded(drop="unknown_target")
        idx = _param_index(msg.param_id)
        if idx is None:
            return Decoded(drop="unknown_param")     # no reply: the set is refused
        _, _, setting = _PARAMS[idx]
        if not auth or setting is None:
            # The param protocol's refusal: answer with the value that stays in force.
            return Decoded(replies=tuple((vid, _param_value_msg(view, vid, idx)) for vid in tg),
                           drop="unauthorized" if not auth else "read_only_param")
        lo, hi = _SETTING_RANGES[setting]
        if not (_finite(msg.param_value) and lo <= msg.param_value <= hi):
            return Decoded(replies=tuple((vid, _param_value_msg(view, vid, idx)) for vid in tg),
                           drop="invalid_value")
        new = replace(view.settings, **{setting: float(msg.param_value)})
        view2 = replace(view, settings=new)
        return Decoded(replies=tuple((vid, _param_value_msg(view2, vid, idx))
                                     for vid in view.vehicle_ids), settings=new)

    if mid in MISSION_REQUESTS:
        return _decode_mission(inb, view, MISSION_REQUESTS[mid])

    if mid == M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
        tg = _targets(msg.target_system, msg.target_component, view)
        if len(tg) != 1:
            return Decoded(drop="unknown_target")
        req = bytes(msg.payload)
        if len(req) < 12:
            return Decoded(drop="invalid_value")
        seq = (int.from_bytes(req[0:2], "little") + 1) & 0xFFFF
        # FTP payload header: seq(2) session(1) opcode(1) size(1) req_opcode(1)
        # burst_complete(1) padding(1) offset(4) data; a NAK carries the error in data[0].
        nak = bytearray(251)
        nak[0:2] = seq.to_bytes(2, "little")
        nak[2] = req[2]
        nak[3] = FTP_OPCODE_NAK
        nak[4] = 1
        nak[5] = req[3]
        nak[12] = FTP_ERR_UNKNOWN_COMMAND
        return Decoded(replies=((tg[0], M.MAVLink_file_transfer_protocol_message(
            target_network=0, target_system=inb.sysid, target_component=inb.compid,
            payload=list(nak))),))

    if mid == M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
        tg = _targets(msg.target_system, msg.target_component, view)
        if not tg:
            return Decoded(drop="unknown_target")
        if not auth:
            return Decoded(drop="unauthorized")
        ids = DATA_STREAMS.get(msg.req_stream_id)
        if ids is None:
            return Decoded(drop="unsupported")
        iv = _interval_for(msg.req_message_rate, msg.start_stop != 0)
        return Decoded(intervals=tuple((vid, m, iv) for vid in tg for m in ids))

    return Decoded(drop="unhandled")


_NO_MISSIONS = Missions()


def _decode_mission(inb: Inbound, view: TeamView, request: str) -> Decoded:
    """The mission protocol (cosim.sinks.mavlink_mission): downloads are open to anyone (they
    only read), uploads are refused to everyone."""
    msg = inb.msg
    tg = _targets(msg.target_system, msg.target_component, view)
    if not tg:
        return Decoded(drop="unknown_target")
    mtype = msg.mission_type
    replies = []
    for vid in tg:
        r = mission_reply(request, view.missions.get(vid, _NO_MISSIONS), mtype,
                          seq=getattr(msg, "seq", 0), count=getattr(msg, "count", 0))
        if r is not None:
            replies.append((vid, _mission_message(r, inb)))
    refused = any(r.get_type() == "MISSION_ACK" and r.type == M.MAV_MISSION_DENIED
                  for _, r in replies)
    return Decoded(replies=tuple(replies), drop="mission_write_refused" if refused else "")


def _mission_message(r: MissionReply, inb: Inbound) -> Any:
    """The MAVLink message of a mission reply, addressed to the requester."""
    to = dict(target_system=inb.sysid, target_component=inb.compid, mission_type=r.mission_type)
    if r.kind == "count":
        return M.MAVLink_mission_count_message(count=r.count, **to)
    if r.kind == "ack":
        return M.MAVLink_mission_ack_message(type=r.result, **to)
    it = r.item
    assert it is not None
    common = dict(seq=r.seq, frame=it.frame, command=it.command, current=0, autocontinue=1,
                  param1=it.param1, param2=it.param2, param3=it.param3, param4=it.param4,
                  z=it.z, **to)
    if r.kind == "item_int":
        x, y = location_ints(it)
        return M.MAVLink_mission_item_int_message(x=x, y=y, **common)
    return M.MAVLink_mission_item_message(x=it.x, y=it.y, **common)


def _param_index(param_id: bytes | str) -> int | None:
    name = param_id.decode("ascii", errors="replace") if isinstance(param_id, bytes) else param_id
    name = name.rstrip("\0")
    try:
        return PARAM_NAMES.index(name)
    except ValueError:
        return None


# Commands that change the flight or the shared link need authority; reads do not.
_CONTROL_COMMANDS = frozenset({M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_DO_FOLLOW,
                               M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_COMPONENT_ARM_DISARM})


def _decode_command(inb: Inbound, view: TeamView, auth: bool, src: str) -> Decoded:
    msg = inb.msg
    cmd = msg.command
    if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_LONG:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    else:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
    tg = _targets(msg.target_system, msg.target_component, view)
    if not tg:
        return Decoded(drop="unknown_target")
    if len(tg) > 1 and cmd in _CONTROL_COMMANDS:
        return Decoded(drop="broadcast_control")     # control needs one addressed vehicle
    if cmd in _CONTROL_COMMANDS and not auth:
        return Decoded(replies=tuple(_ack(inb, v, cmd, M.MAV_RESULT_DENIED) for v in tg),
                       drop="unauthorized")

    def acks(result: int) -> tuple[tuple[int, Any], ...]:
        return tuple(_ack(inb, v, cmd, result) for v in tg)

    def bad() -> Decoded:
        return Decoded(replies=acks(M.MAV_RESULT_DENIED), drop="invalid_value")

    vid = tg[0]
    if cmd == M.MAV_CMD_DO_SET_MODE:
        if not _finite(p[0], p[1]) or p[1] != int(p[1]) or not 0 <= p[1] <= 255:
            return bad()
        if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Decoded(replies=acks(M.MAV_RESULT_UNSUPPORTED), drop="unsupported")
        result, cmds, mode = _mode_change(vid, int(p[1]), view, src)
        return Decoded(commands=cmds, replies=acks(result), manual_mode=mode)
    if cmd == M.MAV_CMD_DO_FOLLOW:
        if not _finite(p[0]) or p[0] != int(p[0]):
            return bad()
        lead = int(p[0])
        if lead not in view.vehicle_ids or lead == vid:
            return Decoded(replies=acks(M.MAV_RESULT_DENIED), drop="invalid_value")
        cmds = (SelectLeader(lead, source=src),) if lead != view.leader else ()
        return Decoded(commands=cmds, replies=acks(M.MAV_RESULT_ACCEPTED))
    if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
        if not _finite(p[0]):
            return bad()
        # Airborne and simulated: always armed; a disarm would drop an aircraft out of the sky.
        return Decoded(replies=acks(M.MAV_RESULT_ACCEPTED if p[0] == 1 else M.MAV_RESULT_DENIED))
    if cmd in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
               M.MAV_CMD_GET_HOME_POSITION):
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            if not _finite(p[0]) or p[0] != int(p[0]):
                return bad()
            want = int(p[0])
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            want = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        else:
            want = M.MAVLINK_MSG_ID_HOME_POSITION
        if want not in REQUESTABLE:
            return Decoded(replies=acks(M.MAV_RESULT_UNSUPPORTED), drop="unsupported")
        return Decoded(replies=acks(M.MAV_RESULT_ACCEPTED),
                       send_now=tuple((v, want) for v in tg))
    if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
        if not _finite(p[0], p[1]) or p[0] != int(p[0]):
            return bad()
        want, us = int(p[0]), p[1]
        if want not in DEFAULT_INTERVALS_S:
            return Decoded(replies=acks(M.MAV_RESULT_UNSUPPORTED), drop="unsupported")
        if us == -1:
            iv: float | None = math.inf
        elif us == 0:
            iv = None
        elif us > 0:
            iv = us / 1e6
        else:
            return bad()
        return Decoded(replies=acks(M.MAV_RESULT_ACCEPTED), intervals=((vid, want, iv),))
    if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
        if not _finite(p[0]) or p[0] != int(p[0]) or not 0 <= p[0] <= UINT16_MAX:
            return bad()      # MESSAGE_INTERVAL.message_id is uint16_t
        want = int(p[0])
        iv = view.intervals_s.get((vid, want))
        us = 0 if iv is None else (-1 if math.isinf(iv) else _int(iv * 1e6, 1, 2**31 - 1))
        return Decoded(replies=(*acks(M.MAV_RESULT_ACCEPTED),
                                (vid, M.MAVLink_message_interval_message(message_id=want,
                                                                        interval_us=us))))
    return Decoded(replies=acks(M.MAV_RESULT_UNSUPPORTED), drop="unsupported")


# --------------------------------------------------------------------------------------------
# The bridge (the Sink)
# --------------------------------------------------------------------------------------------

def _euler_rates(prev: VehicleSample | None, cur: VehicleSample, dt: float
                 ) -> tuple[float, float, float]:
    """Roll, pitch, yaw rates (rad/s) by differencing two samples; the samples carry no body
    rates, and at the small attitudes of formation flight Euler rates approximate p, q, r."""
    if prev is None or not dt > 0:
        return 0.0, 0.0, 0.0
    return ((cur.roll_rad - prev.roll_rad) / dt, (cur.pitch_rad - prev.pitch_rad) / dt,
            math.remainder(cur.heading_rad - prev.heading_rad, 2 * math.pi) / dt)


class MavlinkBridge:
    """The MAVLink sink: telemetry out, pilot commands in.

    Parameters
    ----------
    urls : sequence of str
        Transports, ``udpout:HOST:PORT`` (default ``udpout:127.0.0.1:14550``, where ground
        stations listen) or ``udpin:HOST:PORT``; ``...:PORT+STEP`` for one port per vehicle
        (vehicle i on PORT + (i-1)*STEP). An empty sequence runs without sockets
        (datagrams can then be fed with :meth:`feed_datagram`, sent ones seen with
        :meth:`add_listener`).
    signing_key : bytes, optional
        32-byte MAVLink 2 key (see :func:`load_signing_key`). When set, outgoing messages are
        signed and control is accepted only in validly signed messages; telemetry requests
        stay open to unsigned clients.
    gcs_sysid : int
        The pilot's ground-station system id (1..255); control from any other id is refused.
    rate_hz : float
        Tick rate of the sink (simulation time); telemetry rates are clamped to it.
    manual_timeout_s : float
        Simulation seconds without stick input after which a pilot-flown leader is released.
    manual_speed_max_mps : float
        Speed at full stick deflection, m/s.
    rx_queue_size, max_per_tick : int
        Bound of the receive queue and of the messages handled per tick.
    max_replies_per_tick : int
        Replies (parameter lists, acks, ...) sent per tick before the rest of the queue waits
        for the next tick: one PARAM_REQUEST_LIST asks for many replies, so a flood of them
        must not turn into a long tick. Counted in datagrams when a reply goes to several
        peers (an ``udpin`` port sends to every sender heard from).
    sender_rate_hz, sender_burst : float
        Per-sender (host, port) token bucket of datagrams.
    max_datagrams_per_tick : int
        Datagrams the receive threads parse (frames, CRC, decode, signature) between two
        ticks, from all senders together, once the token bucket has let them through.
        Beyond it a receive thread drops the datagram (counted, ``stats["rx_over_budget"]``;
        one warning logged) and sleeps until the next tick (at most one tick period of wall
        time), while the kernel holds or drops what else arrives: a flood from many senders
        cannot take the interpreter from the simulation's thread for more than this much
        work per tick.
    tlog : bool
        Write every frame sent and received to ``mavlink.tlog`` in the run folder
        (:attr:`RunInfo.out_dir`; none when the run has no folder): see
        :mod:`cosim.sinks.mavlink_tlog`.
    """

    def __init__(self, urls: Sequence[str] = ("udpout:127.0.0.1:14550",),
                 signing_key: bytes | None = None, gcs_sysid: int = 255, rate_hz: float = 20.0,
                 manual_timeout_s: float = 1.5, *, manual_speed_max_mps: float = 25.0,
                 rx_queue_size: int = 1024, max_per_tick: int = 64,
                 max_replies_per_tick: int = 128,
                 sender_rate_hz: float = 400.0, sender_burst: float = 800.0,
                 max_datagrams_per_tick: int = 128,
                 tlog: bool = True, wall_clock: Callable[[], float] = time.time):
        if isinstance(urls, str):
            urls = [urls]
        self._urls = tuple(str(parse_url(u)) for u in urls)
        if signing_key is not None and (not isinstance(signing_key, bytes | bytearray)
                                        or len(signing_key) != 32):
            raise ValueError("MavlinkBridge: signing_key must be 32 bytes "
                             "(use load_signing_key(passphrase or file))")
        if not (isinstance(gcs_sysid, int) and 1 <= gcs_sysid <= 255):
            raise ValueError(f"MavlinkBridge: gcs_sysid={gcs_sysid!r} must be an integer 1..255")
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
            raise ValueError(f"MavlinkBridge: rate_hz={rate_hz!r} must be in (0, 1000]")
        if not (rx_queue_size >= 1 and max_per_tick >= 1 and max_replies_per_tick >= 1
                and max_datagrams_per_tick >= 1):
            raise ValueError("MavlinkBridge: rx_queue_size, max_per_tick, "
                             "max_replies_per_tick and max_datagrams_per_tick must be >= 1")
        self.rate_hz = float(rate_hz)
        self.gcs_sysid = gcs_sysid
        self.settings = BridgeSettings(manual_timeout_s=manual_timeout_s,
                                       manual_speed_max_mps=manual_speed_max_mps)
        self._key = bytes(signing_key) if signing_key is not None else None
        self._signing = SigningState(self._key, wall_clock) if self._key else None
        self._wall_clock = wall_clock
        self._limiter = RateLimiter(sender_rate_hz, sender_burst)
        self._rx: queue.Queue[Inbound] = queue.Queue(maxsize=rx_queue_size)
        self._max_per_tick = max_per_tick
        self._max_replies = max_replies_per_tick
        # datagrams the receive threads may still parse before the next tick (feed_datagram)
        self._rx_budget_per_tick = self._rx_budget = int(max_datagrams_per_tick)
        self._rx_budget_lock = threading.Lock()
        self._rx_renewed = threading.Event()    # set by each tick (and at close)
        self._rx_wait_s = min(0.1, 1.0 / self.rate_hz)
        self._flood_warned = False
        self._decoder = M.MAVLink(None)          # no key: signatures are ours to check
        self._decoder.robust_parsing = True
        self._decode_lock = threading.Lock()
        self.stats: Counter[str] = Counter()
        self._listeners: list[Callable[[int, Any, bytes], None]] = []
        self._endpoints: list[UdpEndpoint] = []
        self._tlog_wanted = bool(tlog)
        self._tlog: TlogWriter | None = None
        self._tlog_rx: list[bytes] = []      # received frames, logged at the next tick
        self._tlog_lock = threading.Lock()
        self._t = 0.0                        # simulation time of what is sent now, s
        self._started = False
        self._closed = False

    # ---- public helpers --------------------------------------------------------------------

    def add_listener(self, fn: Callable[[int, Any, bytes], None]) -> None:
        """Call ``fn(vehicle_id, message, wire_bytes)`` for every message sent (tests, logs)."""
        self._listeners.append(fn)

    @property
    def endpoints(self) -> tuple[UdpEndpoint, ...]:
        return tuple(self._endpoints)

    @property
    def tlog_path(self) -> Path | None:
        """The telemetry log being written, or None."""
        return self._tlog.path if self._tlog is not None else None

    def feed_datagram(self, data: bytes, sender: tuple = ("local", 0)) -> None:
        """Receive one datagram (what each transport's thread calls). Thread-safe.

        Rate limit, take one of the tick's datagrams (``max_datagrams_per_tick``), split into
        frames, check the CRC, verify the signature (before any timestamp is recorded), drop
        what the bridge does not handle, queue the rest for the simulation thread. A full
        queue drops and counts; over the tick's budget the datagram is dropped and counted,
        and the call waits for the next tick (at most one tick period), so a flooded receive
        thread sleeps instead of competing with the simulation.
        """
        self.stats["rx_datagrams"] += 1
        if not self._limiter.allow(tuple(sender[:2])):
            self.stats["rate_limited"] += 1
            return
        with self._rx_budget_lock:
            over = self._rx_budget <= 0
            if over:
                self._rx_renewed.clear()
            else:
                self._rx_budget -= 1
        if over:
            self.stats["rx_over_budget"] += 1
            if not self._flood_warned:
                self._flood_warned = True
                log.warning("MAVLink: more than %d datagrams between two ticks at the "
                            "bridge; the excess is dropped (counted as rx_over_budget)",
                            self._rx_budget_per_tick)
            self._rx_renewed.wait(self._rx_wait_s)
            return
        frames = split_datagram(data, CRC_EXTRAS)
        if not frames:
            self.stats["no_valid_frame"] += 1
        if self._tlog is not None and frames:
            with self._tlog_lock:
                if len(self._tlog_rx) + len(frames) <= TLOG_RX_MAX:
                    self._tlog_rx.extend(fr.raw for fr in frames)
                else:
                    self.stats["tlog_rx_dropped"] += len(frames)
        for fr in frames:
            self.stats["rx_frames"] += 1
            if fr.msgid not in HANDLED:
                self.stats["unhandled"] += 1
                continue
            try:
                with self._decode_lock:
                    msg = self._decoder.decode(bytearray(fr.raw))
            except Exception:
                self.stats["bad_frame"] += 1
                continue
            if msg.get_type() == "UNKNOWN" or msg.get_msgId() != fr.msgid:
                self.stats["unknown_msg"] += 1
                continue
            signed_ok = False
            if self._signing is not None and fr.signed:
                ok, why = self._signing.verify(fr)
                if not ok:
                    # A bad signature is never treated as "unsigned": drop the frame whole.
                    self.stats[why] += 1
                    continue
                signed_ok = True
            try:
                self._rx.put_nowait(Inbound(msg, fr.sysid, fr.compid, signed_ok, tuple(sender)))
            except queue.Full:
                self.stats["queue_full"] += 1

    # ---- Sink protocol ---------------------------------------------------------------------

    def start(self, run: RunInfo, pilot_queue: Any) -> None:
        """Open the transports and prepare per-vehicle encoders."""
        if self._started:
            raise ValueError("MavlinkBridge.start: already started")
        if not run.vehicle_ids or any(not 1 <= v <= 255 for v in run.vehicle_ids):
            raise ValueError(f"MavlinkBridge.start: vehicle ids {run.vehicle_ids} must be 1..255")
        if self.gcs_sysid in run.vehicle_ids:
            raise ValueError(f"MavlinkBridge.start: gcs_sysid {self.gcs_sysid} collides with a "
                             "vehicle id")
        self._run = run
        self._queue = pilot_queue
        self._ids = tuple(run.vehicle_ids)
        self._missions = build_missions(run)
        self._packers: dict[int, Any] = {}
        for vid in self._ids:
            mav = M.MAVLink(None, srcSystem=vid, srcComponent=COMP_ID)
            if self._key is not None:
                mav.signing.secret_key = self._key
                mav.signing.sign_outgoing = True
                mav.signing.link_id = 0
                mav.signing.timestamp = unix_to_signing_timestamp(self._wall_clock())
            self._packers[vid] = mav
        self._intervals: dict[tuple[int, int], float] = {
            (vid, m): iv for vid in self._ids for m, iv in DEFAULT_INTERVALS_S.items()}
        self._next_due: dict[tuple[int, int], float] = {}
        self._snap: Snapshot | None = None
        self._prev: dict[int, tuple[float, VehicleSample]] = {}
        self._pending_leader: tuple[int, float] | None = None
        self._manual_active = False        # we put TakeManual and it has not ended
        self._manual_seen = False          # ... and the runner has shown it pilot-flown
        self._manual_last_t = 0.0
        self._manual_mode = MODE_FBWA
        self._suggestion: tuple | None = None
        self._announced: Announcement | None = None
        self._last_values_t = -math.inf
        self._last_leader: int | None = None
        self._chunk_id = 0
        if self._tlog_wanted and run.out_dir is not None:
            out = Path(run.out_dir)
            out.mkdir(parents=True, exist_ok=True)
            self._tlog = TlogWriter(out / TLOG_NAME)
        self._started = True
        try:
            for u in self._urls:
                lu = parse_url(u)
                if lu.step:
                    for i, vid in enumerate(self._ids):
                        ep = UdpEndpoint(lu.for_vehicle(i), self.feed_datagram, vehicle=vid)
                        ep.open()
                        self._endpoints.append(ep)
                else:
                    ep = UdpEndpoint(lu, self.feed_datagram)
                    ep.open()
                    self._endpoints.append(ep)
        except Exception:
            self._close_endpoints()
            self._close_tlog()
            raise

    def on_tick(self, snapshot: Snapshot) -> None:
        """Handle what arrived, run the manual timeout, send the telemetry that is due."""
        with self._rx_budget_lock:      # the receive threads may parse a tick's worth again
            self._rx_budget = self._rx_budget_per_tick
            self._rx_renewed.set()
        t = snapshot.t
        self._snap = snapshot
        self._t = t
        self._log_received(t)
        if self._pending_leader is not None:
            vid, t0 = self._pending_leader
            if snapshot.leader == vid or t - t0 > 1.0:
                self._pending_leader = None
        if snapshot.pilot_flown:
            self._manual_seen = self._manual_active
        elif self._manual_active and self._manual_seen:
            self._manual_active = self._manual_seen = False   # ended elsewhere (runner)
        if self._last_leader is not None and snapshot.leader != self._last_leader:
            self._on_leader_change(snapshot)
        self._last_leader = snapshot.leader

        tx0, dg0 = self.stats["tx"], self.stats["tx_datagrams"]
        for _ in range(self._max_per_tick):
            # replies counted as messages, or as datagrams when each goes to many peers (an
            # udpin port sends to every sender heard: a flood from many makes many peers)
            if max(self.stats["tx"] - tx0, self.stats["tx_datagrams"] - dg0) >= \
                    self._max_replies:
                break       # the rest waits in the (bounded) queue for the next tick
            try:
                inb = self._rx.get_nowait()
            except queue.Empty:
                break
            try:
                self._apply(decode(inb, self._view(t)), t, inb)
            except Exception:       # a handler bug must never stop the simulation
                self.stats["handler_error"] += 1
                log.exception("MAVLink: error handling %s", inb.msg.get_type())

        if self._manual_active and t - self._manual_last_t > self.settings.manual_timeout_s:
            self._manual_active = self._manual_seen = False
            self._put(Release(source="mavlink-timeout"))
            text = (f"no stick input for {self.settings.manual_timeout_s:g} s: "
                    f"UAV {snapshot.leader} back to AUTO")
            log.warning("MAVLink: %s (t=%.2f s)", text, t)
            self._send_text(snapshot.leader, text, SEV_WARNING)

        by_id = {v.id: v for v in snapshot.vehicles}
        for vid in self._ids:
            v = by_id.get(vid)
            if v is None:
                continue
            for m in DEFAULT_INTERVALS_S:
                key = (vid, m)
                iv = self._intervals[key]
                if math.isinf(iv):
                    continue
                due = self._next_due.get(key, t)
                if t + 1e-9 >= due:
                    self._send_telemetry(vid, m, v, t)
                    due += iv
                    self._next_due[key] = due if due > t else t + iv
            self._prev[vid] = (t, v)

        if self._suggestion is not None and t - self._last_values_t >= 1.0 - 1e-9:
            self._send_values(t)

    def on_advice(self, t: float, suggestion: Any) -> None:
        """Announce a changed suggestion (STATUSTEXT) and publish its values."""
        if not self._started:
            return
        self._t = max(self._t, t)
        best = getattr(suggestion, "best", None)
        switch_in = getattr(suggestion, "switch_in", None)
        switch_now = bool(getattr(suggestion, "switch_now", False))
        merits = dict(getattr(suggestion, "merits", {}) or {})
        leader = getattr(suggestion, "leader", None)
        if leader not in self._ids:
            leader = self._snap.leader if self._snap is not None else self._ids[0]
        if best is not None and best not in self._ids:
            best = None
        if switch_in is not None and not math.isfinite(switch_in):
            switch_in = None
        merits = {k: float(v) for k, v in merits.items()
                  if k in self._ids and isinstance(v, int | float) and math.isfinite(v)}
        new = (leader, best, switch_in, switch_now, merits)
        changed = self._suggestion is None or new[:2] + new[3:4] != \
            self._suggestion[:2] + self._suggestion[3:4]
        self._suggestion = new
        ann = announcement(self._announced, t, leader, best, switch_in, switch_now)
        if ann is not None:
            self._announced = ann
            self._send_text(leader, ann.text, SEV_NOTICE)
        if ann is not None or changed:
            self._send_values(t)

    def on_event(self, event: Event) -> None:
        """Forward failures, warnings and refused MAVLink pilot commands as STATUSTEXT."""
        if not self._started:
            return
        self._t = max(self._t, event.t)
        vid = event.vehicle if event.vehicle in self._ids else (
            self._snap.leader if self._snap is not None else self._ids[0])
        if event.kind in ("failure", "warning"):
            sev = M.MAV_SEVERITY_CRITICAL if event.kind == "failure" else SEV_WARNING
            self._send_text(vid, event.message, sev)
        elif event.kind == "pilot" and event.data.get("applied") is False:
            # The runner ignored a command (e.g. stick input while not pilot-flown): a pilot
            # at a ground station must hear why, as ArduPilot says why it refuses a mode.
            cmd = event.data.get("command") or {}
            if str(cmd.get("source", "")).startswith("mavlink"):
                self._send_text(vid, event.message, SEV_WARNING)

    def close(self, summary: dict[str, Any]) -> None:
        """Stop the receive threads and close the sockets; never raises."""
        if self._closed:
            return
        self._closed = True
        with self._rx_budget_lock:      # a receive thread waiting for a tick goes on
            self._rx_budget = self._rx_budget_per_tick
            self._rx_renewed.set()
        try:
            self._close_endpoints()
            self._close_tlog()
            if any(self.stats.values()):
                log.info("MAVLink bridge: %s", dict(self.stats))
        except Exception:
            log.exception("MAVLink: error while closing")

    # ---- internals -------------------------------------------------------------------------

    def _close_endpoints(self) -> None:
        for ep in self._endpoints:
            ep.close()
        self._endpoints = []

    def _log_received(self, t: float) -> None:
        """Write the frames received since the last tick to the telemetry log, at ``t``."""
        if self._tlog is None:
            return
        with self._tlog_lock:
            frames, self._tlog_rx = self._tlog_rx, []
        for raw in frames:
            self._tlog.write(t, raw)

    def _close_tlog(self) -> None:
        if self._tlog is not None:
            self._log_received(self._t)
            self._tlog.close()

    def _view(self, t: float) -> TeamView:
        snap = self._snap
        leader = snap.leader if snap is not None else self._ids[0]
        if self._pending_leader is not None:
            leader = self._pending_leader[0]
        pf = (snap.pilot_flown if snap is not None else False) or self._manual_active
        return TeamView(t=t, vehicle_ids=self._ids, leader=leader, pilot_flown=pf,
                        gcs_sysid=self.gcs_sysid, signing=self._key is not None,
                        settings=self.settings, spacing_m=float(self._run.spacing_m),
                        altitude_layers_m=self._run.altitude_layers_m,
                        intervals_s=self._intervals, missions=self._missions)

    def _put(self, cmd: PilotCommand) -> None:
        self.stats["commands"] += 1
        if not self._queue.put(cmd):
            self.stats["pilot_queue_full"] += 1

    def _apply(self, d: Decoded, t: float, inb: Inbound) -> None:
        if d.drop:
            self.stats[d.drop] += 1
            n = self.stats[d.drop]
            # Log refusals, but only the 1st, 2nd, 4th, 8th, ... of a kind: a flood of
            # unauthorised commands must not flood the log as well.
            if d.drop in ("setup_signing_refused", "unauthorized") and n & (n - 1) == 0:
                log.warning("MAVLink: refused %s from system %d (%s; %d so far)",
                            inb.msg.get_type(), inb.sysid, d.drop, n)
        for cmd in d.commands:
            self._put(cmd)
            if isinstance(cmd, SelectLeader):
                self._pending_leader = (cmd.vehicle, t)
                self._manual_active = self._manual_seen = False
            elif isinstance(cmd, TakeManual):
                self._manual_active, self._manual_seen, self._manual_last_t = True, False, t
            elif isinstance(cmd, Release):
                self._manual_active = self._manual_seen = False
        if d.manual_mode is not None:
            self._manual_mode = d.manual_mode
        if d.manual_input:
            self._manual_last_t = t
        if d.settings is not None:
            self.settings = d.settings
        for vid, m, iv in d.intervals:
            if iv is None:
                iv = DEFAULT_INTERVALS_S[m]
            elif not math.isinf(iv):
                iv = min(MAX_INTERVAL_S, max(1.0 / self.rate_hz, iv))
            self._intervals[(vid, m)] = iv
            self._next_due[(vid, m)] = t
        for vid, msg in d.replies:
            self._send(vid, msg)
        snap = self._snap
        if d.send_now and snap is not None:
            by_id = {v.id: v for v in snap.vehicles}
            for vid, m in d.send_now:
                if vid in by_id:
                    self._send_telemetry(vid, m, by_id[vid], t)

    def _ctx(self, vid: int, v: VehicleSample, t: float) -> TelemetryContext:
        snap = self._snap
        prev = self._prev.get(vid)
        rates = _euler_rates(prev[1] if prev else None, v, t - prev[0] if prev else 0.0)
        return TelemetryContext(
            origin_lat_deg=self._run.origin_lat_deg, origin_lon_deg=self._run.origin_lon_deg,
            origin_alt_m=self._run.origin_alt_m,
            leader=snap.leader if snap is not None else self._ids[0],
            pilot_flown=snap.pilot_flown if snap is not None else False,
            manual_mode=self._manual_mode, body_rates_radps=rates,
            fence_present=bool(self._missions[vid].fence))

    def _send_telemetry(self, vid: int, msgid: int, v: VehicleSample, t: float) -> None:
        self._send(vid, encode(msgid, v, t, self._ctx(vid, v, t)))

    def _send(self, vid: int, msg: Any) -> None:
        data = msg.pack(self._packers[vid])
        for ep in self._endpoints:
            if ep.vehicle is None or ep.vehicle == vid:
                n0 = ep.sent
                ep.send(data)
                self.stats["tx_datagrams"] += ep.sent - n0
        if self._tlog is not None:
            self._tlog.write(self._t, data)
        for fn in self._listeners:
            fn(vid, msg, data)
        self.stats["tx"] += 1

    def _send_text(self, vid: int, text: str, severity: int) -> None:
        self._chunk_id += 1
        for msg in statustext_messages(text, severity, self._chunk_id):
            self._send(vid, msg)

    def _send_values(self, t: float) -> None:
        assert self._suggestion is not None
        leader, best, switch_in, switch_now, merits = self._suggestion
        self._last_values_t = t
        for msg in suggestion_values(t, leader, best, switch_in, switch_now, merits):
            self._send(leader, msg)

    def _on_leader_change(self, snap: Snapshot) -> None:
        # Parameters that depend on the leader changed: push them, as an autopilot does.
        view = self._view(snap.t)
        for vid in self._ids:
            for idx in (PARAM_NAMES.index("FOLL_SYSID"), PARAM_NAMES.index("COSIM_ROLE")):
                self._send(vid, _param_value_msg(view, vid, idx))
        self._send_text(snap.leader, f"UAV {snap.leader} leads", SEV_INFO)

