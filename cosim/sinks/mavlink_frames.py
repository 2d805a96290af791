"""MAVLink wire-level helpers that need no pymavlink: frame splitting, signing, rate limits.

Kept apart from :mod:`cosim.sinks.mavlink` (the one module that imports pymavlink) because these
are the security-relevant parts and are easiest to audit and test as plain byte manipulation.

Wire format (https://mavlink.io/en/guide/serialization.html):

* MAVLink 2: ``0xFD len incompat compat seq sysid compid msgid(3, LE) payload crc(2)
  [signature(13)]``; the signature block is present when ``incompat & 0x01``.
* MAVLink 1: ``0xFE len seq sysid compid msgid payload crc(2)``.

Signing (https://mavlink.io/en/guide/message_signing.html): the 13-byte block is
``link_id(1) timestamp(6, LE, 10 us units since 2015-01-01 00:00 UTC) signature(6)`` with
``signature = SHA-256(secret_key + frame[:-6])[:6]``. A receiver keeps the last timestamp per
stream ``(link_id, sysid, compid)`` and rejects anything not newer; a new stream is accepted if
its timestamp is at most one minute behind the receiver's own.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

STX_V1 = 0xFE
STX_V2 = 0xFD
IFLAG_SIGNED = 0x01           # the only incompat flag defined by MAVLink 2
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
KEY_LEN = 32                  # SETUP_SIGNING.secret_key is uint8_t[32]

# Signing timestamps: 10 us units since 2015-01-01 00:00:00 UTC (message_signing.html).
SIGNING_EPOCH_UNIX_S = 1420070400
SIGNING_UNITS_PER_S = 100_000
NEW_STREAM_WINDOW = 60 * SIGNING_UNITS_PER_S   # "not more than one minute behind"
MAX_STREAMS = 256


@dataclass(frozen=True)
class Frame:
    """One MAVLink frame cut out of a datagram (CRC not yet checked)."""

    raw: bytes
    version: int          # 1 or 2
    seq: int
    sysid: int
    compid: int
    msgid: int
    signed: bool          # carries a signature block (not: the signature is valid)
    link_id: int = 0
    timestamp: int = 0    # signing timestamp, 10 us units since 2015-01-01


def x25_crc(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX ("X.25") as MAVLink uses it (serialization.html#checksum)."""
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def frame_crc_ok(raw: bytes, header_len: int, payload_len: int, crc_extra: int) -> bool:
    """Check a frame's checksum: over header (without STX) and payload, then CRC_EXTRA."""
    end = header_len + payload_len
    crc = x25_crc(bytes([crc_extra]), x25_crc(raw[1:end]))
    return crc == (raw[end] | (raw[end + 1] << 8))


def split_datagram(data: bytes, crc_extras: Mapping[int, int] | None = None,
                   max_frames: int = 64) -> list[Frame]:
    """Cut one UDP datagram into frames, never looking beyond its end.

    pymavlink's stream parser carries a partial frame over to the next read, so one truncated
    frame swallows the valid frames behind it; parsing every datagram on its own avoids that.
    Bytes that cannot start a frame are skipped. A candidate that runs past the end of the
    datagram, has unknown incompatibility flags (MAVLink 2 requires dropping those) or, when
    ``crc_extras`` is given, an unknown message id or a wrong checksum, is dropped and the scan
    resumes one byte after its start marker: that marker may have been payload of a truncated
    frame, and the next valid frame may start inside the span the bad one claimed.

    Parameters
    ----------
    data : bytes
        One datagram.
    crc_extras : mapping, optional
        Message id -> CRC_EXTRA of the dialect; without it checksums are not checked.
    max_frames : int
        At most this many frames are returned (bounds the work per datagram).
    """
    out: list[Frame] = []
    n = len(data)
    i = 0
    while i < n and len(out) < max_frames:
        stx = data[i]
        if stx == STX_V2:
            if i + HEADER_LEN_V2 > n:
                break
            plen = data[i + 1]
            iflags = data[i + 2]
            total = HEADER_LEN_V2 + plen + CRC_LEN
            signed = bool(iflags & IFLAG_SIGNED)
            if signed:
                total += SIGNATURE_LEN
            if i + total > n or iflags & ~IFLAG_SIGNED:
                i += 1
                continue
            raw = bytes(data[i:i + total])
            msgid = raw[7] | (raw[8] << 8) | (raw[9] << 16)
            if crc_extras is not None and not (
                    msgid in crc_extras
                    and frame_crc_ok(raw, HEADER_LEN_V2, plen, crc_extras[msgid])):
                i += 1
                continue
            link_id = ts = 0
            if signed:
                link_id = raw[-SIGNATURE_LEN]
                ts = int.from_bytes(raw[-12:-6], "little")
            out.append(Frame(raw, 2, raw[4], raw[5], raw[6], msgid, signed, link_id, ts))
            i += total
        elif stx == STX_V1:
            if i + HEADER_LEN_V1 > n:
                break
            plen = data[i + 1]
            total = HEADER_LEN_V1 + plen + CRC_LEN
            if i + total > n:
                i += 1
                continue
            raw = bytes(data[i:i + total])
            if crc_extras is not None and not (
                    raw[5] in crc_extras
                    and frame_crc_ok(raw, HEADER_LEN_V1, plen, crc_extras[raw[5]])):
                i += 1
                continue
            out.append(Frame(raw, 1, raw[2], raw[3], raw[4], raw[5], False))
            i += total
        else:
            i += 1
    return out


def signature_of(key: bytes, frame_without_signature_bytes: bytes) -> bytes:
    """The 6-byte MAVLink 2 signature of everything before it (header .. timestamp)."""
    return hashlib.sha256(key + frame_without_signature_bytes).digest()[:6]


def unix_to_signing_timestamp(unix_s: float) -> int:
    """Wall-clock seconds since 1970 -> signing timestamp units (10 us since 2015)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * SIGNING_UNITS_PER_S))


class SigningState:
    """Receive-side MAVLink 2 signature check that verifies *before* it records a timestamp.

    pymavlink 2.4.50 (``MAVLink.check_signature``) stores a stream's timestamp before it
    compares the signature, so one forged frame with a far-future timestamp makes every later
    genuine frame of that stream "old" and locks the real ground station out. Here a
    timestamp is recorded only for a frame whose signature verified.

    Parameters
    ----------
    key : bytes
        The 32-byte secret key.
    clock : callable, optional
        Returns wall-clock seconds since 1970 (``time.time``); injectable for tests.
    """

    def __init__(self, key: bytes, clock: Callable[[], float] = time.time):
        if len(key) != KEY_LEN:
            raise ValueError(f"signing key: expected {KEY_LEN} bytes, got {len(key)}")
        self._key = bytes(key)
        self._clock = clock
        self._streams: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self._last_accepted = 0
        self._lock = threading.Lock()

    @property
    def key(self) -> bytes:
        return self._key

    def now(self) -> int:
        """Our current signing timestamp: wall clock, never behind the newest accepted frame."""
        return max(unix_to_signing_timestamp(self._clock()), self._last_accepted)

    def verify(self, frame: Frame) -> tuple[bool, str]:
        """Check ``frame``'s signature, then its timestamp; record it only if both pass.

        Returns ``(ok, reason)``; reason is ``""`` when ok, else a short word for counters.
        """
        if frame.version != 2 or not frame.signed:
            return False, "unsigned"
        raw = frame.raw
        expected = signature_of(self._key, raw[:-6])
        if not hmac.compare_digest(expected, raw[-6:]):
            return False, "bad_signature"
        stream = (frame.link_id, frame.sysid, frame.compid)
        with self._lock:
            last = self._streams.get(stream)
            if last is not None:
                if frame.timestamp <= last:
                    return False, "old_timestamp"
            elif frame.timestamp + NEW_STREAM_WINDOW < self.now():
                return False, "stale_stream"
            self._streams[stream] = frame.timestamp
            self._streams.move_to_end(stream)
            while len(self._streams) > MAX_STREAMS:
                self._streams.popitem(last=False)
            self._last_accepted = max(self._last_accepted, frame.timestamp)
        return True, ""

    def stream_timestamp(self, link_id: int, sysid: int, compid: int) -> int | None:
        """The last accepted timestamp of a stream (None if never seen); for tests and logs."""
        with self._lock:
            return self._streams.get((link_id, sysid, compid))


def load_signing_key(text_or_path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 signing key from a passphrase or a key file.

    A passphrase becomes ``SHA-256(passphrase as UTF-8)``, as MAVProxy's ``signing setup
    PASSPHRASE`` does, so the same words typed into MAVProxy give the same key. A path to an
    existing file is read: 32 raw bytes are the key itself, 64 hexadecimal characters are
    decoded, anything else is taken as a passphrase (trailing newline stripped).

    Text that looks like a path (contains ``/`` or the platform separator, or starts with
    ``~`` or ``.``) must name an existing file: a mistyped key file must not silently become
    a passphrase that no ground station shares.

    Raises
    ------
    ValueError
        On an empty or blank passphrase, an empty key file or a path that is not a file.
    """
    if isinstance(text_or_path, str) and text_or_path and not _is_file(text_or_path) and (
            "/" in text_or_path or os.sep in text_or_path or text_or_path[0] in "~."):
        raise ValueError(f"signing key file {text_or_path!r} not found (a passphrase must not "
                         "look like a path)")
    if isinstance(text_or_path, Path) or (
        isinstance(text_or_path, str) and text_or_path and _is_file(text_or_path)
    ):
        path = Path(text_or_path).expanduser()
        if not path.is_file():
            raise ValueError(f"signing key file {str(path)!r} not found")
        data = path.read_bytes()
        if len(data) == KEY_LEN:
            return data
        text = data.decode("utf-8", errors="strict").strip("\r\n")
        if len(text) == 2 * KEY_LEN and all(c in "0123456789abcdefABCDEF" for c in text):
            return bytes.fromhex(text)
        if not text.strip():
            raise ValueError(f"signing key file {path} is empty")
        return hashlib.sha256(text.encode("utf-8")).digest()
    if not isinstance(text_or_path, str) or not text_or_path.strip():
        raise ValueError("signing key: empty passphrase (only white space)"
                         if text_or_path else "signing key: empty passphrase")
    return hashlib.sha256(text_or_path.encode("utf-8")).digest()


def _is_file(text: str) -> bool:
    try:
        return Path(text).expanduser().is_file()
    except (OSError, ValueError):
        return False


class RateLimiter:
    """Token bucket per sender with a bounded table of senders.

    Parameters
    ----------
    rate : float
        Sustained datagrams per second allowed per sender.
    burst : float
        Bucket depth (datagrams).
    max_senders : int
        Senders remembered at once; the least recently seen is forgotten first, so spoofed
        source addresses cannot grow memory.
    clock : callable
        Monotonic seconds (``time.monotonic``); injectable for tests.
    """

    def __init__(self, rate: float = 400.0, burst: float = 800.0, max_senders: int = 64,
                 clock: Callable[[], float] = time.monotonic):
        if not (rate > 0 and burst >= 1 and max_senders >= 1):
            raise ValueError(f"RateLimiter: rate={rate}, burst={burst}, "
                             f"max_senders={max_senders} must be positive")
        self.rate = float(rate)
        self.burst = float(burst)
        self.max_senders = int(max_senders)
        self._clock = clock
        self._buckets: OrderedDict[object, list[float]] = OrderedDict()
        self._lock = threading.Lock()     # one receive thread per socket shares the table

    def allow(self, sender: object) -> bool:
        """Take one token from ``sender``'s bucket; False when it is empty. Thread-safe."""
        with self._lock:
            return self._allow(sender)

    def _allow(self, sender: object) -> bool:
        now = self._clock()
        b = self._buckets.get(sender)
        if b is None:
            b = [self.burst, now]
            self._buckets[sender] = b
            while len(self._buckets) > self.max_senders:
                self._buckets.popitem(last=False)
        else:
            self._buckets.move_to_end(sender)
            b[0] = min(self.burst, b[0] + (now - b[1]) * self.rate)
            b[1] = now
        if b[0] >= 1.0:
            b[0] -= 1.0
            return True
        return False

    def __len__(self) -> int:
        return len(self._buckets)
