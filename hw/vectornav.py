"""VectorNav VN-100/VN-200/VN-310 serial protocols: binary output packets and ASCII sentences, to records.

Binary packet (VN-200 / VN-310 user manuals, "Binary Output"): sync byte 0xFA, a group byte (bit i = group i+1:
Common, Time, IMU, GNSS1, Attitude, INS, GNSS2), one little-endian uint16 field mask per selected group, the payload
(fields of each group in bit order, little-endian), and a CRC-16 (CCITT polynomial 0x1021, initial value 0, as
VectorNav computes it) over everything after the sync byte, appended big-endian; the CRC over the whole packet after
the sync byte, CRC included, is zero.

ASCII sentences: ``$VNYMR,...*XX`` with an 8-bit XOR checksum of the characters between '$' and '*', or
``*XXXX`` with the same CRC-16 over those characters.

Conventions for records (see hw.records):
- VectorNav's body frame is x forward, y right, z down (FRD). The project's body frame is FLU, a 180 deg rotation
  about x away, so vectors convert as (x, -y, -z). At rest the VN accelerometer reads about -9.8 on z (the
  reaction to gravity points up, i.e. along -z_FRD); in FLU that is +9.8, as ImuSample expects.
- VN attitude (yaw/pitch/roll and the quaternion) is the body (FRD) orientation in the local NED frame: the wire
  quaternion (x, y, z, w) is the rotation R_ned_frd (checked against the yaw-pitch-roll of the same packets). The
  record orientation is R_enu_flu = R_enu_ned R_ned_frd R_frd_flu, as ``q_wxyz``: world ENU (heading referenced to
  north as the sensor's filter has it), body FLU.
- Time: ``t_ns`` is TimeStartup (ns since the sensor powered up, a monotonic clock that never jumps) when the packet
  has it, else GPS time (ns since the GPS epoch 1980-01-06, no leap seconds) from TimeGps or GpsWeek/GpsTow. A GNSS
  fix is stamped with the packet's time, so IMU and GNSS share one clock. Packets with neither are skipped.
"""

from __future__ import annotations

import binascii
import math
import re
import struct
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hw.errors import ConfigError, DecodeError, ReaderError
from hw.recording import Recording, SkipCounter, StreamInfo, merge_in_time
from hw.records import GnssFix, GnssStatus, ImuSample, Record

__all__ = [
    "GROUPS",
    "VectorNavRecording",
    "VnAsciiMessage",
    "VnBinaryParser",
    "VnPacket",
    "ascii_checksum",
    "binary_output_command",
    "crc16",
    "encode_binary_packet",
    "looks_like_vn_ascii",
    "packet_to_records",
    "parse_ascii",
]

SYNC = 0xFA
GPS_WEEK_NS = 604_800 * 1_000_000_000

# --------------------------------------------------------------------------------------------------------------
# CRC and checksums


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """VectorNav's CRC-16 (CCITT polynomial 0x1021, initial value 0, no reflection, no final xor: CRC-16/XMODEM,
    which is what ``binascii.crc_hqx`` computes in C)."""
    return binascii.crc_hqx(data, crc)


def ascii_checksum(body: str) -> int:
    """8-bit XOR of the characters of a sentence between '$' and '*' (exclusive)."""
    x = 0
    for b in body.encode("ascii"):
        x ^= b
    return x


# --------------------------------------------------------------------------------------------------------------
# Binary field tables


@dataclass(frozen=True)
class _Field:
    name: str
    fmt: str  # struct format (little-endian implied); "" for variable-length fields
    unit: str
    parts: tuple[tuple[str, int, str], ...] = ()  # compound: (name, count, unit) splitting the values in order

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.fmt)


def _f(name, fmt, unit="", parts=()):
    return _Field(name, fmt, unit, parts)


_UTC_PARTS = (("UTC", 7, "year-2000, month, day, hour, min, sec, ms"),)
GROUPS: tuple[tuple[str, dict[int, _Field]], ...] = (
    (
        "common",
        {
            0: _f("TimeStartup", "Q", "ns"),
            1: _f("TimeGps", "Q", "ns"),
            2: _f("TimeSyncIn", "Q", "ns"),
            3: _f("YawPitchRoll", "3f", "deg"),
            4: _f("Quaternion", "4f", "x,y,z,w"),
            5: _f("AngularRate", "3f", "rad/s"),
            6: _f("Position", "3d", "deg,deg,m"),
            7: _f("Velocity", "3f", "m/s NED"),
            8: _f("Accel", "3f", "m/s^2"),
            9: _f("Imu", "6f", "", (("UncompAccel", 3, "m/s^2"), ("UncompGyro", 3, "rad/s"))),
            10: _f("MagPres", "5f", "", (("Mag", 3, "Gauss"), ("Temp", 1, "degC"), ("Pres", 1, "kPa"))),
            11: _f("DeltaTheta", "7f", "", (("DeltaTime", 1, "s"), ("DeltaTheta", 3, "deg"), ("DeltaVel", 3, "m/s"))),
            12: _f("InsStatus", "H", "bits"),
            13: _f("SyncInCnt", "I", ""),
            14: _f("TimeGpsPps", "Q", "ns"),
        },
    ),
    (
        "time",
        {
            0: _f("TimeStartup", "Q", "ns"),
            1: _f("TimeGps", "Q", "ns"),
            2: _f("GpsTow", "Q", "ns"),
            3: _f("GpsWeek", "H", "week"),
            4: _f("TimeSyncIn", "Q", "ns"),
            5: _f("TimeGpsPps", "Q", "ns"),
            6: _f("TimeUTC", "bBBBBBH", "", _UTC_PARTS),
            7: _f("SyncInCnt", "I", ""),
            8: _f("SyncOutCnt", "I", ""),
            9: _f("TimeStatus", "B", "bits: timeOk, dateOk, utcTimeValid"),
        },
    ),
    (
        "imu",
        {
            0: _f("ImuStatus", "H", "bits"),
            1: _f("UncompMag", "3f", "Gauss"),
            2: _f("UncompAccel", "3f", "m/s^2"),
            3: _f("UncompGyro", "3f", "rad/s"),
            4: _f("Temp", "f", "degC"),
            5: _f("Pres", "f", "kPa"),
            6: _f("DeltaTheta", "4f", "", (("DeltaTime", 1, "s"), ("DeltaTheta", 3, "deg"))),
            7: _f("DeltaVel", "3f", "m/s"),
            8: _f("Mag", "3f", "Gauss"),
            9: _f("Accel", "3f", "m/s^2"),
            10: _f("AngularRate", "3f", "rad/s"),
            11: _f("SensSat", "H", "bits"),
        },
    ),
    (
        "gnss1",
        gnss := {
            0: _f("UTC", "bBBBBBH", "", _UTC_PARTS),
            1: _f("Tow", "Q", "ns"),
            2: _f("Week", "H", "week"),
            3: _f("NumSats", "B", ""),
            4: _f("Fix", "B", "0 none, 1 time, 2 2D, 3 3D, 4 SBAS, 7 RTK float, 8 RTK fixed"),
            5: _f("PosLla", "3d", "deg,deg,m"),
            6: _f("PosEcef", "3d", "m"),
            7: _f("VelNed", "3f", "m/s"),
            8: _f("VelEcef", "3f", "m/s"),
            9: _f("PosU", "3f", "m NED 1-sigma"),
            10: _f("VelU", "f", "m/s"),
            11: _f("TimeU", "f", "s"),
            12: _f("TimeInfo", "Bb", "", (("TimeStatus", 1, "bits"), ("LeapSeconds", 1, "s"))),
            13: _f("DOP", "7f", "g,p,t,v,h,n,e"),
            14: _f("SatInfo", "", "variable: numSats, resv, numSats x 8 bytes"),
        },
    ),
    (
        "attitude",
        {
            0: _f("VpeStatus", "H", "bits"),
            1: _f("YawPitchRoll", "3f", "deg"),
            2: _f("Quaternion", "4f", "x,y,z,w"),
            3: _f("DCM", "9f", ""),
            4: _f("MagNed", "3f", "Gauss"),
            5: _f("AccelNed", "3f", "m/s^2"),
            6: _f("LinearAccelBody", "3f", "m/s^2"),
            7: _f("LinearAccelNed", "3f", "m/s^2"),
            8: _f("YprU", "3f", "deg 1-sigma"),
        },
    ),
    (
        "ins",
        {
            0: _f("InsStatus", "H", "bits"),
            1: _f("PosLla", "3d", "deg,deg,m"),
            2: _f("PosEcef", "3d", "m"),
            3: _f("VelBody", "3f", "m/s"),
            4: _f("VelNed", "3f", "m/s"),
            5: _f("VelEcef", "3f", "m/s"),
            6: _f("MagEcef", "3f", "Gauss"),
            7: _f("AccelEcef", "3f", "m/s^2"),
            8: _f("LinearAccelEcef", "3f", "m/s^2"),
            9: _f("PosU", "f", "m"),
            10: _f("VelU", "f", "m/s"),
        },
    ),
    ("gnss2", dict(gnss)),
)
_GROUP_INDEX = {name: i for i, (name, _) in enumerate(GROUPS)}


def _key_table() -> dict[str, tuple[int, int, int, str]]:
    """'group.Name' -> (group index, field bit, value offset, unit) for every decoded name (compound parts too)."""
    out = {}
    for g, (gname, fields) in enumerate(GROUPS):
        for bit, fd in fields.items():
            if fd.parts:
                off = 0
                for pname, cnt, unit in fd.parts:
                    out[f"{gname}.{pname}"] = (g, bit, off, unit)
                    off += cnt
            else:
                out[f"{gname}.{fd.name}"] = (g, bit, -1, fd.unit)
    return out


_KEYS = _key_table()


TIME_KEYS = ("time.TimeStartup", "common.TimeStartup", "time.TimeGps", "common.TimeGps")  # a packet's time, in order


@dataclass(frozen=True)
class VnPacket:
    """One decoded binary packet. ``fields`` maps 'group.Name' (e.g. 'imu.Accel', 'time.TimeStartup') to a number
    or a float64/int array in the sensor's units (``unit(name)``); ``offset`` is the packet's byte offset in the
    stream."""

    fields: dict[str, object]
    groups: int
    masks: tuple[int, ...]
    offset: int = 0

    def __getitem__(self, name: str):
        return self.fields[name]

    def __contains__(self, name: str) -> bool:
        return name in self.fields

    def get(self, name: str, default=None):
        return self.fields.get(name, default)

    @staticmethod
    def unit(name: str) -> str:
        """Unit of a field name ('m/s^2', 'ns', ...); KeyError for an unknown name."""
        return _KEYS[name][3]

    @property
    def t_ns(self) -> int | None:
        """The packet time (module docstring): TimeStartup, else GPS time, else None."""
        for k in TIME_KEYS:
            if k in self.fields:
                return int(self.fields[k])
        if "time.GpsTow" in self.fields and "time.GpsWeek" in self.fields:
            return int(self.fields["time.GpsWeek"]) * GPS_WEEK_NS + int(self.fields["time.GpsTow"])
        return None


def _payload_length(groups: list[int], masks: list[int], buf, start: int) -> int | None:
    """Payload length in bytes, or -1 when ``buf`` does not yet hold the variable-length fields; None if invalid."""
    n = 0
    for g, mask in zip(groups, masks, strict=True):
        if mask == 0 or mask & 0x8000:  # no fields, or a field-mask extension word this decoder cannot size
            return None
        fields = GROUPS[g][1]
        for bit in range(15):
            if not mask >> bit & 1:
                continue
            fd = fields.get(bit)
            if fd is None:
                return None
            if fd.fmt:
                n += fd.size
            else:  # SatInfo: count byte, reserved byte, count x 8 bytes
                if start + n + 2 > len(buf):
                    return -1
                n += 2 + 8 * buf[start + n]
    return n


def _decode_payload(groups: list[int], masks: list[int], payload: bytes, offset: int) -> dict[str, object]:
    out: dict[str, object] = {}
    pos = 0
    for g, mask in zip(groups, masks, strict=True):
        gname, fields = GROUPS[g]
        for bit in range(15):
            if not mask >> bit & 1:
                continue
            fd = fields[bit]
            key = f"{gname}.{fd.name}"
            if not fd.fmt:
                cnt = payload[pos]
                out[f"{key}.NumSats"] = int(cnt)
                pos += 2 + 8 * cnt
                continue
            vals = struct.unpack_from("<" + fd.fmt, payload, pos)
            pos += fd.size
            if any(isinstance(v, float) and not math.isfinite(v) for v in vals):
                raise DecodeError(f"vectornav packet at byte {offset}: non-finite value in {key}")
            if fd.parts:
                i = 0
                for pname, cnt, _unit in fd.parts:
                    chunk = vals[i : i + cnt]
                    i += cnt
                    k = f"{gname}.{pname}"
                    out[k] = chunk[0] if cnt == 1 else np.asarray(chunk, dtype=float if fd.fmt[-1] == "f" else int)
            elif len(vals) == 1:
                out[key] = vals[0]
            else:
                out[key] = np.asarray(vals, dtype=np.float64)
    return out


class VnBinaryParser:
    """Streaming parser of VectorNav binary packets.

    ``feed(data)`` returns the complete, CRC-valid packets found so far and keeps a trailing partial frame for the
    next call. A bad CRC, an impossible header or a stray byte makes it skip one byte and search for the next sync
    byte. Counters: ``packets``, ``crc_errors``, ``resyncs`` (times it had to search again), ``bytes_skipped``,
    ``bad_values`` (CRC-valid packets with non-finite floats, dropped).
    """

    MAX_PACKET = 4096

    def __init__(self) -> None:
        self._buf = bytearray()
        self._offset = 0  # stream offset of _buf[0]
        self.packets = 0
        self.crc_errors = 0
        self.resyncs = 0
        self.bytes_skipped = 0
        self.bad_values = 0
        self.errors: list[str] = []  # the first few problems, with offsets, for reports

    def _note(self, msg: str) -> None:
        if len(self.errors) < 20:
            self.errors.append(msg)

    @property
    def pending_bytes(self) -> int:
        """Bytes held waiting for the rest of a frame (a truncated frame at the end of a file)."""
        return len(self._buf)

    @property
    def pending_offset(self) -> int:
        return self._offset

    def _drop(self, n: int) -> None:
        del self._buf[:n]
        self._offset += n

    def feed(self, data: bytes) -> list[VnPacket]:
        """Add bytes; return the packets completed by them."""
        self._buf += data
        buf = self._buf
        out: list[VnPacket] = []
        while True:
            i = buf.find(SYNC)
            if i < 0:
                self.bytes_skipped += len(buf)
                self._drop(len(buf))
                return out
            if i:
                self.bytes_skipped += i
                self._drop(i)
            status, groups, masks, hdr, total = self._header(buf, 0)
            if status == "short":
                return out
            if status == "bad group":
                self._resync(f"impossible group byte 0x{buf[1]:02x}")
                continue
            if status == "bad mask":
                self._resync("unsupported field mask")
                continue
            gbyte = buf[1]
            if total > self.MAX_PACKET:
                self._resync("packet too long")
                continue
            if len(buf) < total:
                if self._valid_frame_inside(buf):
                    # A damaged header claims more bytes than the stream has, yet a whole packet with a good CRC
                    # follows: waiting would hold every later packet hostage (at the end of a file: lose them all).
                    self._resync("header length overruns a later valid packet")
                    continue
                return out
            if crc16(memoryview(buf)[1:total]) != 0:
                self.crc_errors += 1
                self._note(f"bad CRC at byte {self._offset}")
                self._resync(None)
                continue
            frame = bytes(buf[hdr : total - 2])
            try:
                fields = _decode_payload(groups, masks, frame, self._offset)
            except DecodeError as err:
                self.bad_values += 1
                self._note(str(err))
                self._drop(total)
                continue
            out.append(VnPacket(fields, gbyte, tuple(masks), self._offset))
            self.packets += 1
            self._drop(total)

    @staticmethod
    def _header(buf, j: int) -> tuple[str, list[int], list[int], int, int]:
        """Parse the header of a frame whose sync byte is ``buf[j]``: (status, groups, masks, header length, total
        frame length). status: "ok", "short" (more bytes needed), "bad group" (no group, or a group extension byte:
        groups 8+ are not supported) or "bad mask" (a field this decoder cannot size)."""
        if len(buf) < j + 2:
            return "short", [], [], 0, 0
        gbyte = buf[j + 1]
        if gbyte == 0 or gbyte & 0x80:
            return "bad group", [], [], 0, 0
        groups = [g for g in range(7) if gbyte >> g & 1]
        hdr = 2 + 2 * len(groups)
        if len(buf) < j + hdr:
            return "short", groups, [], hdr, 0
        masks = [buf[j + 2 + 2 * k] | (buf[j + 3 + 2 * k] << 8) for k in range(len(groups))]
        plen = _payload_length(groups, masks, buf, j + hdr)
        if plen is None:
            return "bad mask", groups, masks, hdr, 0
        if plen == -1:
            return "short", groups, masks, hdr, 0
        return "ok", groups, masks, hdr, hdr + plen + 2

    def _valid_frame_inside(self, buf) -> bool:
        """A complete frame with a good CRC starts after ``buf[0]`` within the bytes already held (a later sync)."""
        j = buf.find(SYNC, 1)
        while j > 0:
            status, _, _, _, total = self._header(buf, j)
            if status == "ok" and j + total <= len(buf) and total <= self.MAX_PACKET:
                if crc16(memoryview(buf)[j + 1 : j + total]) == 0:
                    return True
            j = buf.find(SYNC, j + 1)
        return False

    def _resync(self, why: str | None) -> None:
        if why:
            self._note(f"{why} at byte {self._offset}")
        self.resyncs += 1
        self.bytes_skipped += 1
        self._drop(1)


def encode_binary_packet(fields: Mapping[str, object]) -> bytes:
    """Build a binary packet from 'group.Name' values (the inverse of :class:`VnBinaryParser`).

    Compound fields need all their parts (e.g. 'imu.DeltaTime' and 'imu.DeltaTheta'). Raises ConfigError for an
    unknown name, a missing part or a value of the wrong length.
    """
    per_field: dict[tuple[int, int], dict[str, object]] = {}
    for name, value in fields.items():
        if name not in _KEYS:
            raise ConfigError(f"encode_binary_packet: unknown field {name!r}")
        g, bit, _off, _unit = _KEYS[name]
        if not GROUPS[g][1][bit].fmt:
            raise ConfigError(f"encode_binary_packet: variable-length field {name!r} is not supported")
        per_field.setdefault((g, bit), {})[name] = value
    gbyte = 0
    masks = [0] * len(GROUPS)
    for g, bit in per_field:
        gbyte |= 1 << g
        masks[g] |= 1 << bit
    out = bytearray([SYNC, gbyte])
    for g in range(len(GROUPS)):
        if gbyte >> g & 1:
            out += struct.pack("<H", masks[g])
    for g in range(len(GROUPS)):
        gname, table = GROUPS[g]
        for bit in range(15):
            if not masks[g] >> bit & 1:
                continue
            fd = table[bit]
            given = per_field[(g, bit)]
            names = [f"{gname}.{p[0]}" for p in fd.parts] if fd.parts else [f"{gname}.{fd.name}"]
            missing = [n for n in names if n not in given]
            if missing:
                raise ConfigError(f"encode_binary_packet: {gname}.{fd.name} also needs {', '.join(missing)}")
            vals: list = []
            for n in names:
                vals.extend(np.atleast_1d(np.asarray(given[n])).tolist())
            try:
                out += struct.pack("<" + fd.fmt, *vals)
            except struct.error as err:
                raise ConfigError(f"encode_binary_packet: {', '.join(names)}: {err}") from err
    out += struct.pack(">H", crc16(out[1:]))
    return bytes(out)


def binary_output_command(
    groups: Mapping[str, Sequence[str]],
    rate_hz: float = 200.0,
    imu_rate_hz: float = 800.0,
    serial_port: int = 1,
    register: int = 75,
) -> bytes:
    """The ``$VNWRG,75,...*XX\\r\\n`` command that configures binary output register 75 (76, 77 for outputs 2, 3).

    groups: group name -> field names, e.g. ``{"time": ["TimeStartup"], "imu": ["Accel", "AngularRate"]}``.
    rate_hz: output rate; must divide the IMU rate (800 Hz on a VN-200/VN-310) into an integer divisor.
    serial_port: 1 or 2 (AsyncMode 1 or 2), 3 for both.
    """
    if register not in (75, 76, 77):
        raise ConfigError(f"binary_output_command: register must be 75, 76 or 77, got {register}")
    if serial_port not in (1, 2, 3):
        raise ConfigError(f"binary_output_command: serial_port must be 1, 2 or 3, got {serial_port}")
    if rate_hz <= 0:
        raise ConfigError(f"binary_output_command: rate_hz must be positive, got {rate_hz}")
    div = imu_rate_hz / rate_hz
    if abs(div - round(div)) > 1e-9 or round(div) < 1 or round(div) > 65535:
        raise ConfigError(f"binary_output_command: {rate_hz} Hz does not divide the {imu_rate_hz} Hz IMU rate")
    gbyte = 0
    masks: dict[int, int] = {}
    for gname, names in groups.items():
        if gname not in _GROUP_INDEX:
            raise ConfigError(f"binary_output_command: unknown group {gname!r}; known: {', '.join(_GROUP_INDEX)}")
        g = _GROUP_INDEX[gname]
        by_name = {fd.name: bit for bit, fd in GROUPS[g][1].items()}
        m = 0
        for n in names:
            if n not in by_name:
                raise ConfigError(f"binary_output_command: unknown field {gname}.{n}; known: {', '.join(by_name)}")
            m |= 1 << by_name[n]
        if m:
            gbyte |= 1 << g
            masks[g] = m
    if not gbyte:
        raise ConfigError("binary_output_command: no fields selected")
    body = f"VNWRG,{register},{serial_port},{round(div)},{gbyte:02X}," + ",".join(
        f"{masks[g]:04X}" for g in sorted(masks)
    )
    return f"${body}*{ascii_checksum(body):02X}\r\n".encode("ascii")


# --------------------------------------------------------------------------------------------------------------
# Frames and conversions to records

_R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_R_FRD_FLU = np.diag([1.0, -1.0, -1.0])


def frd_to_flu(v) -> np.ndarray:
    """A vector in VectorNav's body frame (x fwd, y right, z down) in the project's body frame (FLU)."""
    v = np.asarray(v, dtype=np.float64)
    return np.array([v[0], -v[1], -v[2]])


def _quat_xyzw_to_R(q) -> np.ndarray:
    v = np.asarray(q, dtype=np.float64)
    n = float(np.linalg.norm(v))  # scaled internally: no overflow for float32-max components
    if not (math.isfinite(n) and abs(n - 1.0) < 0.1):
        # The sensor sends unit quaternions; anything far from that is corrupt data, not an attitude.
        raise DecodeError(f"quaternion of norm {n:.3g} is not a rotation")
    x, y, z, w = (float(c) / n for c in v)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _R_to_q_wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) with w >= 0 of a rotation matrix (Shepperd's method, stable for all angles)."""
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def ypr_to_R_ned_frd(ypr_deg) -> np.ndarray:
    """Body (FRD) to NED rotation from VectorNav yaw, pitch, roll (deg, aerospace 3-2-1 sequence)."""
    y, p, r = (math.radians(float(a)) for a in ypr_deg)
    cy, sy, cp, sp, cr, sr = math.cos(y), math.sin(y), math.cos(p), math.sin(p), math.cos(r), math.sin(r)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def q_wxyz_enu_flu(R_ned_frd: np.ndarray) -> np.ndarray:
    """World-ENU / body-FLU orientation quaternion (w, x, y, z) from VectorNav's NED / FRD rotation."""
    return _R_to_q_wxyz(_R_ENU_NED @ R_ned_frd @ _R_FRD_FLU)


_GNSS_STATUS = {2: GnssStatus.FIX, 3: GnssStatus.FIX, 4: GnssStatus.SBAS_FIX, 7: GnssStatus.GBAS_FIX,
                8: GnssStatus.GBAS_FIX}  # fmt: skip


def imu_pairs(imu_source: str) -> tuple[tuple[str, str], ...]:
    """The (accelerometer, gyro) field keys an IMU sample is made of, in order of preference, for ``imu_source``."""
    comp = (("imu.Accel", "imu.AngularRate"), ("common.Accel", "common.AngularRate"))
    uncomp = (("imu.UncompAccel", "imu.UncompGyro"), ("common.UncompAccel", "common.UncompGyro"))
    if imu_source == "compensated":
        return comp + uncomp
    if imu_source == "uncompensated":
        return uncomp
    raise ConfigError(f"imu_source must be 'compensated' or 'uncompensated', got {imu_source!r}")


def packet_to_records(
    pkt: VnPacket, imu_source: str = "compensated", skipped: SkipCounter | None = None
) -> list[tuple[str, Record]]:
    """Records carried by a binary packet, as (stream, record): "imu" ImuSample, "gnss1"/"gnss2" GnssFix.

    imu_source: "compensated" (imu.Accel/AngularRate, else common.Accel/AngularRate, else the uncompensated
    values) or "uncompensated" (imu.UncompAccel/UncompGyro, else common.UncompAccel/UncompGyro). GNSS positions
    without a 2D/3D/SBAS/RTK fix are counted in ``skipped`` and not returned.
    """
    t = pkt.t_ns
    if t is None:
        if skipped is not None:
            skipped.skip("vectornav", "packets without a time field")
        return []
    f = pkt.fields
    out: list[tuple[str, Record]] = []
    order = imu_pairs(imu_source)
    for ka, kg in order:
        if ka in f and kg in f:
            q = None
            for kq in ("attitude.Quaternion", "common.Quaternion"):
                if kq in f:
                    q = q_wxyz_enu_flu(_quat_xyzw_to_R(f[kq]))
                    break
            else:
                for ky in ("attitude.YawPitchRoll", "common.YawPitchRoll"):
                    if ky in f:
                        q = q_wxyz_enu_flu(ypr_to_R_ned_frd(f[ky]))
                        break
            if ky_used := next((k for k in ("attitude.YawPitchRoll", "common.YawPitchRoll") if k in f), None):
                _check_ranges(f[ka], f[kg], f[ky_used])
            else:
                _check_ranges(f[ka], f[kg])
            out.append(("imu", ImuSample(t, frd_to_flu(f[ka]), frd_to_flu(f[kg]), q)))
            break
    for g in ("gnss1", "gnss2"):
        lla = f.get(f"{g}.PosLla")
        if lla is None:
            continue
        fix = f.get(f"{g}.Fix")
        status = GnssStatus.FIX if fix is None else _GNSS_STATUS.get(int(fix), GnssStatus.NO_FIX)
        if status == GnssStatus.NO_FIX:
            if skipped is not None:
                skipped.skip(g, "GNSS positions without a fix")
            continue
        pos_u = f.get(f"{g}.PosU")
        if pos_u is not None:
            n_, e_, d_ = (float(v) for v in pos_u)
            cov = np.diag([e_ * e_, n_ * n_, d_ * d_])
        else:
            cov = np.diag([4.0, 4.0, 9.0])
        try:
            out.append((g, GnssFix(t, float(lla[0]), float(lla[1]), float(lla[2]), cov, status, frame_id=g)))
        except ValueError as err:  # RecordError: latitude out of range and the like
            if skipped is None:
                raise DecodeError(f"vectornav packet at byte {pkt.offset}: {err}") from err
            skipped.skip(g, "GNSS positions out of range")
    return out


# --------------------------------------------------------------------------------------------------------------
# ASCII sentences

_ASCII_FIELDS = {
    "VNYMR": ("Yaw", "Pitch", "Roll", "MagX", "MagY", "MagZ", "AccelX", "AccelY", "AccelZ", "GyroX", "GyroY",
              "GyroZ"),
    "VNQMR": ("Qx", "Qy", "Qz", "Qw", "MagX", "MagY", "MagZ", "AccelX", "AccelY", "AccelZ", "GyroX", "GyroY",
              "GyroZ"),
    "VNIMU": ("MagX", "MagY", "MagZ", "AccelX", "AccelY", "AccelZ", "GyroX", "GyroY", "GyroZ", "Temp", "Pressure"),
    "VNINS": ("GpsTow", "GpsWeek", "InsStatus", "Yaw", "Pitch", "Roll", "Latitude", "Longitude", "Altitude",
              "VelN", "VelE", "VelD", "AttUncertainty", "PosUncertainty", "VelUncertainty"),
}  # fmt: skip
_ASCII_HEX = {("VNINS", "InsStatus")}
_SENTENCE_RE = re.compile(r"\$VN[A-Z]{3},[^$*\r\n]*\*[0-9A-Fa-f]{2,4}")


@dataclass(frozen=True)
class VnAsciiMessage:
    """A parsed ASCII sentence: ``kind`` ('VNYMR', ...) and ``values`` by name (deg, Gauss, m/s^2, rad/s, degC,
    kPa, deg/deg/m for lat/lon/alt, s for GpsTow)."""

    kind: str
    values: dict[str, float] = field(default_factory=dict)

    def vec(self, prefix: str) -> np.ndarray:
        """(x, y, z) of 'Accel', 'Gyro' or 'Mag' in the sensor frame."""
        return np.array([self.values[prefix + a] for a in "XYZ"])


def parse_ascii(sentence: str) -> VnAsciiMessage:
    """Parse one ``$VN...*XX`` / ``*XXXX`` sentence (trailing CR/LF allowed). Raises DecodeError naming the
    problem: a bad checksum, an unknown sentence, a wrong number of fields or a non-numeric / non-finite value."""
    s = sentence.strip()
    star = s.rfind("*")
    if not s.startswith("$") or star < 0:
        raise DecodeError(f"not a VectorNav sentence (need $...*checksum): {s[:60]!r}")
    body, given = s[1:star], s[star + 1 :]
    try:
        body.encode("ascii")
        value = int(given, 16)
    except (UnicodeEncodeError, ValueError) as err:
        raise DecodeError(f"bad checksum field {given!r} in {s[:60]!r}") from err
    if len(given) == 2:
        want = ascii_checksum(body)
        if value != want:
            raise DecodeError(f"bad checksum *{given} (computed {want:02X}) in {s[:60]!r}")
    elif len(given) == 4:
        want = crc16(body.encode("ascii"))
        if value != want:
            raise DecodeError(f"bad CRC *{given} (computed {want:04X}) in {s[:60]!r}")
    else:
        raise DecodeError(f"checksum must be 2 (XOR) or 4 (CRC16) hex digits, got {given!r} in {s[:60]!r}")
    parts = body.split(",")
    kind = parts[0]
    names = _ASCII_FIELDS.get(kind)
    if names is None:
        raise DecodeError(f"unsupported VectorNav sentence ${kind} (supported: {', '.join(_ASCII_FIELDS)})")
    if len(parts) - 1 != len(names):
        raise DecodeError(f"${kind}: {len(parts) - 1} fields, expected {len(names)} in {s[:60]!r}")
    values: dict[str, float] = {}
    for name, txt in zip(names, parts[1:], strict=True):
        try:
            v = float(int(txt, 16)) if (kind, name) in _ASCII_HEX else float(txt)
        except ValueError as err:
            raise DecodeError(f"${kind}: field {name} is not a number: {txt!r}") from err
        if not math.isfinite(v):
            raise DecodeError(f"${kind}: field {name} is not finite: {txt!r}")
        values[name] = v
    return VnAsciiMessage(kind, values)


# Beyond what a VN-100/200/300 can report (accelerometer +-16 g, gyro +-2000 deg/s, with a margin; angles in their
# ranges): a sentence or packet with a checksum that passes but a value beyond these is damage, not a measurement.
MAX_ACCEL_MPS2 = 20.0 * 9.80665
MAX_GYRO_RADPS = float(np.deg2rad(2200.0))


def _check_ranges(accel, gyro, ypr_deg=None) -> None:
    """DecodeError when an accelerometer, gyro or yaw/pitch/roll value is beyond the sensor's range."""
    a, w = np.abs(np.asarray(accel, dtype=np.float64)), np.abs(np.asarray(gyro, dtype=np.float64))
    if a.max() > MAX_ACCEL_MPS2:
        raise DecodeError(f"acceleration {a.max():.6g} m/s^2 beyond the sensor's range (+-16 g)")
    if w.max() > MAX_GYRO_RADPS:
        raise DecodeError(f"angular rate {w.max():.6g} rad/s beyond the sensor's range (+-2000 deg/s)")
    if ypr_deg is not None:
        y, p, r = (abs(float(x)) for x in ypr_deg)
        if y > 180.0 + 1e-3 or p > 90.0 + 1e-3 or r > 180.0 + 1e-3:
            raise DecodeError(f"yaw/pitch/roll {tuple(float(x) for x in ypr_deg)} deg out of range")


def ascii_to_record(msg: VnAsciiMessage, t_ns: int) -> ImuSample | None:
    """The ImuSample of a $VNYMR / $VNQMR / $VNIMU sentence (None for $VNINS), converted to body FLU; DecodeError
    when a value is beyond the sensor's range."""
    if msg.kind not in ("VNYMR", "VNQMR", "VNIMU"):
        return None
    q = None
    v = msg.values
    _check_ranges(msg.vec("Accel"), msg.vec("Gyro"), (v["Yaw"], v["Pitch"], v["Roll"]) if msg.kind == "VNYMR" else None)
    if msg.kind == "VNYMR":
        q = q_wxyz_enu_flu(ypr_to_R_ned_frd((v["Yaw"], v["Pitch"], v["Roll"])))
    elif msg.kind == "VNQMR":
        q = q_wxyz_enu_flu(_quat_xyzw_to_R((v["Qx"], v["Qy"], v["Qz"], v["Qw"])))
    return ImuSample(t_ns, frd_to_flu(msg.vec("Accel")), frd_to_flu(msg.vec("Gyro")), q)


def looks_like_vn_ascii(path: str | Path) -> bool:
    """True when the first 64 KiB of a text file hold at least one ``$VNxxx,...*cs`` sentence."""
    try:
        with Path(path).open("rb") as f:
            head = f.read(65536)
    except OSError:
        return False
    return _SENTENCE_RE.search(head.decode("ascii", "replace")) is not None


_LEADING_TIME_RE = re.compile(r"^\s*\"?([0-9]+(?:\.[0-9]*)?)\"?\s*[,;\t ]")


def _line_time_ns(line: str) -> int | None:
    """A host timestamp at the start of a log line: float seconds, or an integer in s, ms, us or ns, since the
    epoch; None when the line does not start with one."""
    m = _LEADING_TIME_RE.match(line)
    if not m:
        return None
    txt = m.group(1)
    if "." in txt:
        sec, frac = txt.split(".")
        return int(sec) * 1_000_000_000 + int((frac + "000000000")[:9])
    v = int(txt)
    # An integer epoch stamp's unit from its size (any date from 1973 to 5138): s, ms, us or ns.
    for lo, scale in ((10**17, 1), (10**14, 1_000), (10**11, 1_000_000), (10**8, 1_000_000_000)):
        if v >= lo:
            return v * scale
    return None


# --------------------------------------------------------------------------------------------------------------
# Recordings


class VectorNavRecording(Recording):
    """A VectorNav recording: binary output (``.vnbin``/``.vn``) or text with ASCII sentences (``.txt``, ``.log``,
    ``.csv``: one sentence per line, optionally after a host timestamp and other columns).

    kinds: keep only these record kinds ("imu", "gnss").
    imu_source: see :func:`packet_to_records`.
    ascii_rate_hz: for ASCII files whose lines carry no timestamp, the output rate to stamp them with
        (t = line number / rate, from 0); without it such a file raises ReaderError.
    Damaged frames and sentences are skipped and counted (``skipped``); the binary parser's first errors, with
    byte offsets, are kept in ``errors``.
    """

    def __init__(
        self,
        path: str | Path,
        kinds: Sequence[str] | None = None,
        imu_source: str = "compensated",
        ascii_rate_hz: float | None = None,
    ) -> None:
        super().__init__(Path(path))
        if not self.path.is_file():
            raise FileNotFoundError(f"VectorNav recording not found: {self.path}")
        if imu_source not in ("compensated", "uncompensated"):
            raise ConfigError(f"imu_source must be 'compensated' or 'uncompensated', got {imu_source!r}")
        if ascii_rate_hz is not None and not ascii_rate_hz > 0:
            raise ConfigError(f"ascii_rate_hz must be positive, got {ascii_rate_hz}")
        self.kinds_wanted = None if kinds is None else set(kinds)
        self.imu_source = imu_source
        self.ascii_rate_hz = ascii_rate_hz
        self.binary = self.path.suffix.lower() in (".vnbin", ".vn") or not looks_like_vn_ascii(self.path)
        self.errors: list[str] = []
        self._counts: Counter | None = None

    def _want(self, kind: str) -> bool:
        return self.kinds_wanted is None or kind in self.kinds_wanted

    def _records(self, skipped: SkipCounter) -> Iterator[tuple[str, Record]]:
        if self.binary:
            yield from self._binary_records(skipped)
        else:
            yield from self._ascii_records(skipped)

    def _binary_records(self, skipped: SkipCounter) -> Iterator[tuple[str, Record]]:
        parser = VnBinaryParser()
        name = self.path.name
        counted = {"crc_errors": 0, "bad_values": 0, "bytes_skipped": 0}
        reasons = {"crc_errors": "frames with a bad CRC", "bad_values": "frames with non-finite values",
                   "bytes_skipped": "bytes skipped resynchronising"}

        def count() -> None:
            # as the file is read, not at its end: a reader left early (replay --duration, a consumer that stops)
            # still says what it skipped in what it read
            for attr, done in counted.items():
                if (n := getattr(parser, attr) - done) > 0:
                    skipped.skip(name, reasons[attr], n)
                    counted[attr] += n

        with self.path.open("rb") as f:
            while chunk := f.read(4096):  # about a second of 200 Hz IMU packets: counts follow the read closely
                packets = parser.feed(chunk)
                count()
                for pkt in packets:
                    try:
                        yield from packet_to_records(pkt, self.imu_source, skipped)
                    except (DecodeError, ValueError) as err:
                        skipped.skip(name, "packets with invalid values")
                        self.errors.append(f"{self.path}: byte {pkt.offset}: {err}")
        count()
        if parser.pending_bytes:
            skipped.skip(name, f"truncated frame at the end (byte {parser.pending_offset})")
        self.errors.extend(f"{self.path}: {e}" for e in parser.errors)
        if parser.packets == 0:
            raise ReaderError(
                f"{self.path}: no valid VectorNav binary packet (0xFA sync, group masks, CRC-16) in the file"
                + (f"; first problem: {parser.errors[0]}" if parser.errors else "")
            )

    def _ascii_records(self, skipped: SkipCounter) -> Iterator[tuple[str, Record]]:
        name = self.path.name
        n_sent = n_timed = 0
        first_untimed: tuple[int, str] | None = None
        with self.path.open("r", encoding="ascii", errors="replace", newline="") as f:
            for lineno, line in enumerate(f, start=1):
                m = _SENTENCE_RE.search(line)
                if m is None:
                    if "$VN" in line:
                        skipped.skip(name, "malformed sentences")
                    continue
                try:
                    msg = parse_ascii(m.group(0))
                except DecodeError as err:
                    skipped.skip(name, "sentences with bad checksums or fields")
                    if len(self.errors) < 20:
                        self.errors.append(f"{self.path}: line {lineno}: {err}")
                    continue
                t = _line_time_ns(line[: m.start()])
                if t is None:
                    if self.ascii_rate_hz is None:
                        # One damaged stamp costs its sentence; a log with no stamps at all is an error (below).
                        skipped.skip(name, "sentences without a line timestamp")
                        first_untimed = first_untimed or (lineno, msg.kind)
                        continue
                    t = round(n_sent * 1e9 / self.ascii_rate_hz)
                n_timed += 1
                n_sent += 1
                try:
                    rec = ascii_to_record(msg, t)
                except (DecodeError, ValueError) as err:  # e.g. a $VNQMR quaternion far from unit norm
                    skipped.skip(name, "sentences with invalid values")
                    if len(self.errors) < 20:
                        self.errors.append(f"{self.path}: line {lineno}: {err}")
                    continue
                if rec is None:
                    skipped.skip(name, f"${msg.kind} sentences (no record kind)")
                    continue
                yield "imu", rec
        if first_untimed is not None and n_timed == 0:
            lineno, kind = first_untimed
            raise ReaderError(
                f"{self.path}: no $VN sentence has a host timestamp at the start of its line (unix seconds, then a "
                f"separator; the first, line {lineno}, a ${kind}); a log without stamps needs the sensor's output "
                "rate (VectorNavRecording ascii_rate_hz)"
            )

    def streams(self) -> list[StreamInfo]:
        if self._counts is None:
            c: Counter = Counter()
            for stream, _rec in self._records(SkipCounter()):
                c[stream] += 1
            self._counts = c
        kinds = {"imu": "imu", "gnss1": "gnss", "gnss2": "gnss"}
        mtype = "vectornav binary" if self.binary else "vectornav ascii"
        out = [StreamInfo(s, kinds[s], mtype, n) for s, n in sorted(self._counts.items()) if self._want(kinds[s])]
        return out

    def __iter__(self) -> Iterator[Record]:
        self._check_open()
        return self._iter_records()

    def _iter_records(self) -> Iterator[Record]:
        # Each stream re-reads the file (lazily, so memory stays flat for long logs); the first one counts the
        # damage for all, since every pass meets the same frames.
        self.errors = []
        names = [s.name for s in self.streams()]

        def stream(name: str, counter: SkipCounter) -> Iterator[Record]:
            for s, r in self._records(counter):
                if s == name:
                    yield r

        streams = {n: stream(n, self.skipped if i == 0 else SkipCounter()) for i, n in enumerate(names)}
        if not streams:  # nothing selected: still read once so that damage is reported
            for _ in self._records(self.skipped):
                pass
        yield from merge_in_time(streams, self.skipped, where=str(self.path))
