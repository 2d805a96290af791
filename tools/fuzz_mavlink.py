"""Fuzz the MAVLink bridge's receive path with mutated valid frames whose CRC is recomputed.

Random bytes almost never pass MAVLink's checksum, so they test nothing beyond the first check.
Here every frame starts as a valid message of a type the bridge handles (from the pilot's
ground station and from strangers, MAVLink 2 signed and unsigned, and MAVLink 1), is mutated
(bit flips, random bytes, fields set to extremes, NaN/inf floats, payload truncation or
extension, message id swaps, incompat flags, junk around it, two frames spliced), and then gets
a correct checksum again (most of the time; a share keeps the broken one). Each is fed to two
bridges through :meth:`MavlinkBridge.feed_datagram`, with simulation ticks in between:

* **signed**: the bridge requires MAVLink 2 signing. Mutation breaks every signature, so no
  frame may change anything: no pilot command, no setting, no stream rate.
* **open**: no key, control from system 255 accepted. Mutated frames may be valid commands;
  every pilot command must then be well-formed (a known vehicle, finite velocities within the
  speed limit), settings and stream intervals stay within their ranges.

Both: no exception escapes, no handler error is counted.

Usage: python tools/fuzz_mavlink.py [--frames 100000] [--seed 1]
"""

from __future__ import annotations

import argparse
import logging
import math
import random
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as M

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "mavlink"))
from mavlink_testkit import Gcs, make_run, make_snapshot  # noqa: E402

from cosim.mission import MissionPath  # noqa: E402
from cosim.pilot import ManualVelocity, PilotQueue, SelectLeader  # noqa: E402
from cosim.sinks.mavlink import (  # noqa: E402
    _SETTING_RANGES,
    HANDLED,
    MAX_INTERVAL_S,
    MavlinkBridge,
)
from cosim.sinks.mavlink_frames import x25_crc  # noqa: E402

KEY = bytes(range(32))


def seed_messages() -> list:
    """One or more valid messages of every type the bridge handles."""
    ca = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    msgs = [
        M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
        M.MAVLink_set_mode_message(2, ca, 10), M.MAVLink_set_mode_message(1, ca, 5),
        M.MAVLink_manual_control_message(1, 500, -300, 500, 0, 0),
        M.MAVLink_rc_channels_override_message(1, 1, 1700, 1300, 1500, 1500, 0, 0, 0, 0),
        M.MAVLink_param_request_list_message(1, 1),
        M.MAVLink_param_request_read_message(2, 1, b"FOLL_SYSID", -1),
        M.MAVLink_param_set_message(1, 1, b"MAN_TIMEOUT", 2.0, 9),
        M.MAVLink_param_set_message(1, 1, b"MAN_SPD_MAX", 20.0, 9),
        M.MAVLink_mission_request_list_message(1, 1, 0),
        M.MAVLink_mission_count_message(1, 1, 3, 0),
        M.MAVLink_mission_clear_all_message(1, 1, 0),
        M.MAVLink_mission_request_int_message(1, 1, 2, 0),
        M.MAVLink_mission_request_message(2, 1, 0, 1),
        M.MAVLink_mission_ack_message(1, 1, 0, 0),
        M.MAVLink_mission_item_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, 33.7, -84.4, 100, 0),
        M.MAVLink_mission_item_int_message(1, 1, 0, 3, 16, 0, 1, 0, 0, 0, 0, 337756000,
                                           -843963000, 100, 0),
        M.MAVLink_mission_write_partial_list_message(1, 1, 0, 2, 0),
        M.MAVLink_file_transfer_protocol_message(0, 1, 1, [0] * 251),
        M.MAVLink_request_data_stream_message(1, 1, 0, 4, 1),
        M.MAVLink_setup_signing_message(1, 1, [7] * 32, 1),
        M.MAVLink_timesync_message(0, 12345),
    ]
    for cmd, params in [
        (M.MAV_CMD_DO_SET_MODE, (ca, 10)), (M.MAV_CMD_DO_SET_MODE, (ca, 0)),
        (M.MAV_CMD_DO_FOLLOW, (3,)), (M.MAV_CMD_REQUEST_MESSAGE, (148,)),
        (M.MAV_CMD_SET_MESSAGE_INTERVAL, (30, 20000)), (M.MAV_CMD_GET_MESSAGE_INTERVAL, (33,)),
        (M.MAV_CMD_COMPONENT_ARM_DISARM, (0,)), (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,)),
    ]:
        p = list(params) + [0.0] * (7 - len(params))
        msgs.append(M.MAVLink_command_long_message(2, 1, cmd, 0, *p))
        msgs.append(M.MAVLink_command_int_message(2, 1, 0, cmd, 0, 0, *p[:4], 0, 0, 0.0))
    assert {m.get_msgId() for m in msgs} >= HANDLED - {M.MAVLINK_MSG_ID_HEARTBEAT} - set()
    return msgs


def _frame(header: bytes, payload: bytes, v2: bool, crc_extra: int | None, tail: bytes,
           fix_crc: bool, rng: random.Random) -> bytes:
    body = header[1:] + payload
    if fix_crc and crc_extra is not None:
        crc = x25_crc(bytes([crc_extra]), x25_crc(body))
    else:
        crc = rng.randrange(65536)
    return header[:1] + body + struct.pack("<H", crc) + tail


def mutate(frame: bytes, rng: random.Random, others: list[bytes]) -> bytes:
    """A mutated copy of one valid frame, usually with a recomputed checksum."""
    v2 = frame[0] == 0xFD
    hl = 10 if v2 else 6
    plen = frame[1]
    header = bytearray(frame[:hl])
    payload = bytearray(frame[hl:hl + plen])
    tail = frame[hl + plen + 2:]          # signature block (v2 signed) or b""
    for _ in range(rng.choice((1, 1, 1, 2, 3, 5))):
        op = rng.randrange(11)
        if op == 0 and payload:                         # flip a bit
            i = rng.randrange(len(payload))
            payload[i] ^= 1 << rng.randrange(8)
        elif op == 1 and payload:                       # random byte
            payload[rng.randrange(len(payload))] = rng.randrange(256)
        elif op == 2 and len(payload) >= 4:             # a float/int field to an extreme
            i = rng.randrange(0, len(payload) - 3)
            payload[i:i + 4] = rng.choice((struct.pack("<f", math.nan), struct.pack("<f", math.inf),
                                           struct.pack("<f", -math.inf), struct.pack("<f", 3e38),
                                           b"\xff\xff\xff\xff", b"\x00\x00\x00\x80",
                                           struct.pack("<i", 32767)))
        elif op == 3:                                   # truncate the payload
            del payload[rng.randrange(len(payload) + 1):]
        elif op == 4:                                   # extend the payload
            payload += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        elif op == 5:                                   # another handled message id
            mid = rng.choice(sorted(HANDLED))
            if v2:
                header[7:10] = mid.to_bytes(3, "little")
            elif mid < 256:
                header[5] = mid
        elif op == 6:                                   # sender / target ids
            header[hl - 5 if v2 else 3] = rng.choice((0, 1, 2, 3, 4, 200, 254, 255))
            if payload:
                payload[rng.randrange(len(payload))] = rng.choice((0, 1, 2, 3, 4, 255))
        elif op == 7 and v2:                            # incompat flags
            header[2] = rng.randrange(256)
        elif op == 8:                                   # payload all 0xFF / all zero
            payload = bytearray([rng.choice((0, 255))] * len(payload))
        elif op == 9 and v2:                            # sequence / link id / timestamp bytes
            header[4] = rng.randrange(256)
            if tail:
                t = bytearray(tail)
                t[rng.randrange(7)] ^= 1 << rng.randrange(8)
                tail = bytes(t)
        else:                                           # forged signature bytes
            if tail:
                tail = tail[:7] + bytes(rng.randrange(256) for _ in range(6))
    payload = payload[:255]
    header[1] = len(payload)
    if v2 and header[2] & 1 and not tail:
        tail = bytes(13)
    if v2 and not header[2] & 1:
        tail = b""
    mid = (header[7] | header[8] << 8 | header[9] << 16) if v2 else header[5]
    cls = M.mavlink_map.get(mid)
    out = _frame(bytes(header), bytes(payload), v2, cls.crc_extra if cls else None, tail,
                 fix_crc=rng.random() < 0.9, rng=rng)
    r = rng.random()
    if r < 0.05:                                        # junk around it
        out = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 8))) + out
    elif r < 0.10:
        out = out + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 8)))
    elif r < 0.15 and others:                           # truncated, then another valid frame
        out = out[:rng.randrange(1, len(out))] + rng.choice(others)
    return out


@dataclass
class FuzzReport:
    frames: int = 0
    wall_s: float = 0.0
    violations: list[str] = field(default_factory=list)
    stats: dict[str, dict[str, int]] = field(default_factory=dict)
    commands_open: int = 0

    @property
    def ok(self) -> bool:
        return not self.violations


def _check_open(bridge: MavlinkBridge, cmds: list, ids: tuple[int, ...], out: list[str]) -> None:
    vmax = bridge.settings.manual_speed_max_mps
    for c in cmds:
        if isinstance(c, SelectLeader) and c.vehicle not in ids:
            out.append(f"SelectLeader of unknown vehicle {c.vehicle}")
        if isinstance(c, ManualVelocity):
            if not (math.isfinite(c.east_mps) and math.isfinite(c.north_mps)):
                out.append(f"non-finite {c}")
            elif math.hypot(c.east_mps, c.north_mps) > vmax * (1 + 1e-9):
                out.append(f"over-speed {c} (max {vmax})")
    for name, (lo, hi) in _SETTING_RANGES.items():
        v = getattr(bridge.settings, name)
        if not (lo <= v <= hi):
            out.append(f"setting {name}={v} out of [{lo}, {hi}]")
    for key, iv in bridge._intervals.items():
        if not (math.isinf(iv) or 1.0 / bridge.rate_hz - 1e-12 <= iv <= MAX_INTERVAL_S):
            out.append(f"interval {key}={iv}")


def fuzz(n_frames: int = 100_000, seed: int = 1) -> FuzzReport:
    """Run the fuzzer; see the module docstring. Deterministic for a given seed."""
    rng = random.Random(seed)
    # a mission and an area, so that mission item requests are answered with items
    run = make_run(path=MissionPath.from_waypoints([(0.0, 0.0), (800.0, 0.0), (800.0, 300.0)],
                                                   speed=20.0, loop=True),
                   areas=[[(100.0, 100.0), (300.0, 100.0), (200.0, 250.0)]])
    msgs = seed_messages()
    senders = [Gcs(255), Gcs(255, key=KEY), Gcs(17), Gcs(255, key=bytes(32))]
    v1 = M.MAVLink(None, srcSystem=255, srcComponent=190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    corpus: list[bytes] = []
    for m in msgs:
        for g in senders:
            corpus.append(g.pack(m))
        if m.get_msgId() < 256:
            corpus.append(m.pack(v1, force_mavlink1=True))
    rep = FuzzReport()
    bridges = {}
    queues = {}
    for name, key in (("signed", KEY), ("open", None)):
        q = PilotQueue(maxsize=10**6)
        b = MavlinkBridge(urls=[], signing_key=key, sender_rate_hz=1e9, sender_burst=1e9,
                          rx_queue_size=4096, max_per_tick=4096)
        b.start(run, q)
        bridges[name], queues[name] = b, q
    signed_settings = bridges["signed"].settings
    signed_intervals = dict(bridges["signed"]._intervals)
    t = 0.0
    t0 = time.perf_counter()
    try:
        for i in range(n_frames):
            data = mutate(rng.choice(corpus), rng, corpus)
            # A datagram that still holds an intact corpus frame (junk around it, a splice)
            # carries a genuinely valid message: only the open bridge gets those.
            intact = any(c in data for c in corpus)
            for name, b in bridges.items():
                if intact and name == "signed":
                    continue
                try:
                    b.feed_datagram(data, ("fuzz", i % 7))
                except Exception as exc:      # the receive thread must never see one
                    rep.violations.append(f"feed_datagram raised {exc!r} on {data.hex()}")
            rep.frames += 1
            if i % 64 == 63 or i == n_frames - 1:
                snap = make_snapshot(t)
                for name, b in bridges.items():
                    try:
                        b.on_tick(snap)
                    except Exception as exc:
                        rep.violations.append(f"on_tick raised {exc!r} ({name})")
                t += 0.05
                sc = queues["signed"].drain()
                if sc:
                    rep.violations.append(f"signed bridge accepted commands {sc[:3]}")
                if bridges["signed"].settings != signed_settings:
                    rep.violations.append("signed bridge changed its settings")
                    signed_settings = bridges["signed"].settings
                if bridges["signed"]._intervals != signed_intervals:
                    rep.violations.append("signed bridge changed its stream rates")
                    signed_intervals = dict(bridges["signed"]._intervals)
                oc = queues["open"].drain()
                rep.commands_open += len(oc)
                _check_open(bridges["open"], oc, run.vehicle_ids, rep.violations)
            if len(rep.violations) > 20:
                break
    finally:
        for name, b in bridges.items():
            rep.stats[name] = dict(b.stats)
            if b.stats["handler_error"]:
                rep.violations.append(f"{name}: {b.stats['handler_error']} handler errors")
            b.close({})
    rep.wall_s = time.perf_counter() - t0
    return rep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    # Refusals are expected by the thousand here; handler errors are counted and reported.
    logging.getLogger("cosim.sinks.mavlink").setLevel(logging.CRITICAL)
    rep = fuzz(a.frames, a.seed)
    print(f"{rep.frames} mutated frames in {rep.wall_s:.1f} s "
          f"({1e6 * rep.wall_s / max(1, rep.frames):.0f} us per frame, two bridges)")
    for name, st in rep.stats.items():
        print(f"  {name}: " + ", ".join(f"{k}={v}" for k, v in sorted(st.items())))
    print(f"  open bridge queued {rep.commands_open} well-formed pilot commands")
    for v in rep.violations:
        print("VIOLATION", v)
    return 0 if rep.ok else 1


if __name__ == "__main__":
    sys.exit(main())
