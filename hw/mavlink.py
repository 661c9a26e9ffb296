"""MAVLink: the companion computer's link to a PX4 or ArduPilot autopilot, and a reader for real traffic (.tlog).

The link (pymavlink; serial, UDP or TCP):
- identifies as an onboard controller (``MAV_TYPE_ONBOARD_CONTROLLER``, ``MAV_AUTOPILOT_INVALID``, component 191)
  with a 1 Hz heartbeat;
- waits for the autopilot's heartbeat and pins its system and component ids (pymavlink's ``wait_heartbeat`` leaves
  ``target_component`` 0, so it is set from the heartbeat's source); traffic from any other system id is ignored
  and counted;
- tells PX4 from ArduPilot by the heartbeat's ``autopilot`` field and decodes its mode and armed state (an ArduPilot
  heartbeat whose ``type`` is not a copter's, an ArduPlane or an AntennaTracker with mode numbers of its own, is never
  pinned);
- asks for its telemetry with ``MAV_CMD_SET_MESSAGE_INTERVAL`` (ArduCopter streams nothing to a new link before),
  and asks again when a stream asked for goes silent while the heartbeats go on, or the autopilot's boot clock steps
  back: a rebooted ArduPilot has forgotten the intervals and streams nothing again (:meth:`MavlinkLink.tick`);
- sends velocity + yaw-rate setpoints as ``SET_POSITION_TARGET_LOCAL_NED`` (``MAV_FRAME_LOCAL_NED``, type_mask 1479).
  Guidance works in world ENU; :func:`velocity_enu_to_ned` here is the one and only place where it becomes NED;
- asks for modes with ``MAV_CMD_DO_SET_MODE`` and arms only when the link was configured with ``allow_arm``;
- signs every message with MAVLink 2 signing when a key file is configured, and then drops every unsigned or
  badly signed message it receives.

Incoming telemetry is decoded by :class:`TelemetryDecoder` into small records in ENU (the same decoder reads a
``.tlog`` through :class:`TlogReader`, so live and recorded traffic decode the same way).
"""

from __future__ import annotations

import math
import os
import struct
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from hw.config_base import StrictConfig
from hw.errors import ConfigError, ReaderError, SaaError
from hw.recording import SkipCounter, with_next

__all__ = [
    "ARDUCOPTER_MAV_TYPES",
    "ARDUCOPTER_MODES",
    "COMPANION_COMPONENT_ID",
    "PX4_MODES",
    "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_YAW_RATE",
    "AttitudeTelemetry",
    "BootClockMap",
    "CommandAck",
    "GlobalPositionTelemetry",
    "HeartbeatTelemetry",
    "LandedStateTelemetry",
    "LocalPositionTelemetry",
    "MavlinkConfig",
    "MavlinkError",
    "MavlinkLink",
    "SetpointSent",
    "TelemetryDecoder",
    "TlogMessage",
    "TlogReader",
    "autopilot_kind",
    "decode_mode",
    "load_signing_key",
    "odometry_frd",
    "message_to_json",
    "mode_command_params",
    "read_tlog",
    "velocity_enu_to_ned",
]

COMPANION_COMPONENT_ID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
TYPE_MASK_VELOCITY_YAW_RATE = 1479  # ignore position, acceleration and yaw: velocity + yaw rate
TYPE_MASK_VELOCITY = 3527  # velocity only
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_FRD = 20
MAV_FRAME_BODY_FRD = 12
MAV_ESTIMATOR_TYPE_LIDAR = 7
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_ACTIVE = 4
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511

# ArduCopter custom_mode numbers (ArduCopter/mode.h).
ARDUCOPTER_MODES = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
    "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16, "BRAKE": 17, "THROW": 18,
    "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21, "FLOWHOLD": 22, "FOLLOW": 23, "ZIGZAG": 24,
    "SYSTEMID": 25, "AUTOROTATE": 26, "AUTO_RTL": 27, "TURTLE": 28,
}
_ARDUCOPTER_BY_NUMBER = {v: k for k, v in ARDUCOPTER_MODES.items()}
# The MAV_TYPEs an ArduCopter reports (its frame class; pymavlink's AP_MAV_TYPE_MODE_MAP, and GENERIC for a frame it
# does not name). ArduPilot's mode numbers are per vehicle: ArduPlane's 4 is ACRO, Rover's 4 HOLD, AntennaTracker's 4
# its GUIDED, so an ArduPilot heartbeat of any other type is not decoded with ArduCopter's table, nor pinned.
ARDUCOPTER_MAV_TYPES = frozenset({0, 2, 3, 4, 13, 14, 15, 29, 35})  # GENERIC, QUAD, COAX, HELI, HEXA, OCTO, TRI,
# DODECA, DECA
# PX4 (main mode, sub mode) as in px4_custom_mode.h; the heartbeat's custom_mode carries main in bits 16-23 and sub in
# bits 24-31.
PX4_MODES = {
    "MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.READY": (4, 1), "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5), "AUTO.LAND": (4, 6),
    "AUTO.FOLLOW_TARGET": (4, 8), "AUTO.PRECLAND": (4, 9), "ACRO": (5, 0), "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
_PX4_BY_NUMBER = {v: k for k, v in PX4_MODES.items()}
# PX4's DO_SET_MODE base mode: custom mode enabled + the flags QGroundControl sends (29 = 1 | 4 | 8 | 16).
_PX4_BASE_MODE = 29

# Telemetry a companion needs, with the rates asked for (Hz).
DEFAULT_STREAMS_HZ = {
    "ATTITUDE": 20.0,
    "LOCAL_POSITION_NED": 20.0,
    "GLOBAL_POSITION_INT": 5.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    # a faster heartbeat shows a pilot's mode change sooner (ArduPilot honours it; an autopilot that does not keeps
    # its 1 Hz, and the mode change is then seen up to 1 s late)
    "HEARTBEAT": 5.0,
}


# Keeping the streams asked for alive (MavlinkLink.tick). A stream is silent when nothing of it arrived for
# max(STREAM_SILENCE_PERIODS periods, STREAM_SILENCE_MIN_S) since it last arrived or was last asked for; it is asked
# for again only while the autopilot's heartbeat is at most STREAM_HEARTBEAT_FRESH_S old (otherwise the autopilot or
# the link is gone, which is the heartbeat timeout's business, and a request would be lost anyway). Requests go out
# at most once every STREAM_REREQUEST_MIN_S; a stream that stays silent after being asked for again waits twice as
# long each time, up to STREAM_REREQUEST_MAX_S (a message the autopilot cannot send never comes, and every request
# is answered with a COMMAND_ACK).
STREAM_SILENCE_PERIODS = 3.0
STREAM_SILENCE_MIN_S = 2.0
STREAM_HEARTBEAT_FRESH_S = 2.0
STREAM_REREQUEST_MIN_S = 2.0
STREAM_REREQUEST_MAX_S = 30.0
# the autopilot's time_boot_ms going back by more than this is a reboot (messages of different types may be stamped
# a little out of order, each with the time of its own sample)
BOOT_CLOCK_STEP_BACK_S = 1.0

_retry_sleep = time.sleep  # between refused tcp connects (a test replaces it)


class MavlinkError(SaaError):
    """The MAVLink link could not be opened, the autopilot did not answer, or a command was refused here."""


def _mavutil():
    """pymavlink's mavutil with the MAVLink 2 dialect (signing needs MAVLink 2; it still parses MAVLink 1)."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
        mavutil.set_dialect("ardupilotmega")
    return mavutil


# ------------------------------------------------------------------------------------------------ pure helpers
# world (x forward at the localizer's start, y left, z up) and body FLU <-> local / body FRD: flip y and z
_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
# upper-triangle row-major index of the diagonal of a 6x6 covariance (MAVLink ODOMETRY's pose/velocity_covariance)
_COV6_DIAG = (0, 6, 11, 15, 18, 20)


def _header_ids(data: bytes) -> tuple[int, int] | None:
    """(system id, component id) of the MAVLink message a datagram starts with; None when it starts with none."""
    if len(data) >= 10 and data[0] == 0xFD:  # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid
        return data[5], data[6]
    if len(data) >= 8 and data[0] == 0xFE:  # MAVLink 1: magic, len, seq, sysid, compid
        return data[3], data[4]
    return None


def odometry_frd(T_world_body, v_world_mps) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The localizer's pose and velocity as MAVLink ODOMETRY carries them for ArduPilot and PX4: position in a
    local FRD frame (the world frame with y and z flipped: x forward at the localizer's start, y right, z down),
    attitude as the quaternion (w, x, y, z) of body FRD in that frame, velocity in body FRD (child frame). Returns
    (xyz m, q_wxyz, v_body_frd m/s)."""
    T = np.asarray(T_world_body, dtype=np.float64)
    D = _FLU_TO_FRD
    R = D @ T[:3, :3] @ D
    p = D @ T[:3, 3]
    v_body = D @ (T[:3, :3].T @ np.asarray(v_world_mps, dtype=np.float64))
    # rotation matrix -> quaternion (Shepperd), w >= 0
    tr = np.trace(R)
    if tr > 0.0:
        w = math.sqrt(1.0 + tr) / 2.0
        q = np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        r = math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / (2 * r)
        q[1 + i] = r / 2.0
        q[1 + j] = (R[j, i] + R[i, j]) / (2 * r)
        q[1 + k] = (R[k, i] + R[i, k]) / (2 * r)
        if q[0] < 0:
            q = -q
    return p, q / np.linalg.norm(q), v_body


def velocity_enu_to_ned(velocity_enu_mps, yaw_rate_enu_radps: float) -> tuple[float, float, float, float]:
    """World ENU velocity (east, north, up; m/s) and yaw rate about up (rad/s, counter-clockwise) to NED.

    Returns (vn, ve, vd, yaw_rate_ned): north, east, down (m/s) and yaw rate about down (rad/s, clockwise seen
    from above). This is the only ENU-to-NED conversion of a command in the project.
    """
    ve, vn, vu = (float(v) for v in velocity_enu_mps)
    yr = float(yaw_rate_enu_radps)
    if not all(math.isfinite(x) for x in (ve, vn, vu, yr)):
        raise MavlinkError(f"setpoint is not finite: velocity {ve, vn, vu}, yaw rate {yr}")
    return vn, ve, -vu, -yr


def autopilot_kind(heartbeat) -> Literal["px4", "ardupilot"] | None:
    """'px4' or 'ardupilot' from a HEARTBEAT's ``autopilot`` field; None for anything else (GCS, companions)."""
    if heartbeat.autopilot == MAV_AUTOPILOT_PX4:
        return "px4"
    if heartbeat.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return None


def decode_mode(kind: str, custom_mode: int, base_mode: int = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) -> str:
    """The mode name of a heartbeat: PX4 names as in its shell (``OFFBOARD``, ``POSCTL``, ``AUTO.LOITER``),
    ArduCopter names as in its parameter list (``GUIDED``, ``LOITER``, ``BRAKE``); ``Mode(n)`` when unknown."""
    if kind == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = _PX4_BY_NUMBER.get((main, sub if main == 4 else 0))
        return name or f"Mode(main={main},sub={sub})"
    if kind == "ardupilot":
        if not base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return f"Mode(base=0x{base_mode:02x})"
        return _ARDUCOPTER_BY_NUMBER.get(custom_mode, f"Mode({custom_mode})")
    raise MavlinkError(f"decode_mode: unknown autopilot kind {kind!r}")


def mode_command_params(kind: str, mode: str) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE params 1-3 (base mode, custom/main mode, sub mode) for a mode name of ``kind``."""
    if kind == "px4":
        if mode not in PX4_MODES:
            raise MavlinkError(f"unknown PX4 mode {mode!r}; known: {', '.join(PX4_MODES)}")
        main, sub = PX4_MODES[mode]
        return float(_PX4_BASE_MODE), float(main), float(sub)
    if kind == "ardupilot":
        if mode not in ARDUCOPTER_MODES:
            raise MavlinkError(f"unknown ArduCopter mode {mode!r}; known: {', '.join(ARDUCOPTER_MODES)}")
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUCOPTER_MODES[mode]), 0.0
    raise MavlinkError(f"mode_command_params: unknown autopilot kind {kind!r}")


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 signing key from a file: 64 hex digits (whitespace ignored) or 32 raw bytes."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"signing key file not found: {p}")
    data = p.read_bytes()
    text = data.decode("ascii", errors="replace").strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if len(data) == 32:
        return data
    raise ConfigError(f"{p}: a signing key must be 64 hex digits or 32 raw bytes, got {len(data)} bytes")


def message_to_json(msg) -> dict:
    """A pymavlink message as a JSON-safe dict (NaN/inf -> None, bytes -> hex) with its type and source ids."""
    d = msg.to_dict()
    out: dict = {"src": [msg.get_srcSystem(), msg.get_srcComponent()]}
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        elif isinstance(v, bytes | bytearray):
            v = v.hex()
        elif isinstance(v, list):
            v = [None if isinstance(x, float) and not math.isfinite(x) else x for x in v]
        out[k] = v
    return out


# ------------------------------------------------------------------------------------------- telemetry records
@dataclass(frozen=True, slots=True)
class HeartbeatTelemetry:
    """An autopilot heartbeat: kind 'px4'/'ardupilot', decoded mode name, armed flag (base_mode bit 7)."""

    t_ns: int
    sysid: int
    compid: int
    kind: str
    mode: str
    armed: bool
    custom_mode: int
    base_mode: int
    system_status: int


@dataclass(frozen=True, slots=True)
class AttitudeTelemetry:
    """ATTITUDE in the autopilot's NED/FRD convention (rad, rad/s) and the ENU yaw derived from it.

    yaw_enu_rad = pi/2 - yaw_ned (angle from East, counter-clockwise); yaw_rate_enu_radps = -yawspeed.
    """

    t_ns: int
    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_ned_rad: float
    rollspeed_radps: float
    pitchspeed_radps: float
    yawspeed_radps: float

    @property
    def yaw_enu_rad(self) -> float:
        return (math.pi / 2.0 - self.yaw_ned_rad + math.pi) % (2.0 * math.pi) - math.pi

    @property
    def yaw_rate_enu_radps(self) -> float:
        return -self.yawspeed_radps


@dataclass(frozen=True, slots=True)
class LocalPositionTelemetry:
    """LOCAL_POSITION_NED converted to the autopilot's local ENU (m, m/s): x east, y north, z up."""

    t_ns: int
    time_boot_ms: int
    position_enu_m: tuple[float, float, float]
    velocity_enu_mps: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class GlobalPositionTelemetry:
    """GLOBAL_POSITION_INT: WGS-84 degrees, MSL and relative altitude (m), ENU ground velocity (m/s)."""

    t_ns: int
    time_boot_ms: int
    lat_deg: float
    lon_deg: float
    alt_msl_m: float
    relative_alt_m: float
    velocity_enu_mps: tuple[float, float, float]
    heading_deg: float | None


@dataclass(frozen=True, slots=True)
class CommandAck:
    """COMMAND_ACK: the command id and MAV_RESULT (0 accepted)."""

    t_ns: int
    command: int
    result: int

    @property
    def accepted(self) -> bool:
        return self.result == 0


# MAV_LANDED_STATE, as EXTENDED_SYS_STATE.landed_state reports it
LANDED_STATES = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "takeoff", 4: "landing"}


@dataclass(frozen=True, slots=True)
class LandedStateTelemetry:
    """EXTENDED_SYS_STATE's landed state: "on_ground", "in_air", "takeoff", "landing" or "undefined"."""

    t_ns: int
    landed_state: str


Telemetry = (HeartbeatTelemetry | AttitudeTelemetry | LocalPositionTelemetry | GlobalPositionTelemetry | CommandAck
             | LandedStateTelemetry)


class TelemetryDecoder:
    """Decode autopilot messages into telemetry records, accepting only the pinned autopilot.

    autopilot_sysid / autopilot_compid: the autopilot to accept (None: pin the first autopilot heartbeat seen).
    Messages from any other system id are ignored and counted in ``ignored`` by (sysid, type); messages of the
    pinned system from another component (a gimbal, a radio) are ignored too, except the radio's RADIO_STATUS.

    Of the pinned autopilot's messages (all of them, decoded into a record or not) it keeps ``last_ns``, the arrival
    of the latest of each type, and ``time_boot_ms``, the latest boot stamp of those that carry one (arrived at
    ``time_boot_ns``); ``reboots`` counts that stamp going back by more than ``BOOT_CLOCK_STEP_BACK_S`` (the
    autopilot rebooted; a wrap after 49.7 days counts too), and ``last_reboot`` is (stamp before ms, stamp after ms,
    arrival of the stamp before ns) of the last one.
    """

    def __init__(self, autopilot_sysid: int | None = None, autopilot_compid: int | None = None) -> None:
        self.sysid = autopilot_sysid
        self.compid = autopilot_compid
        self.kind: str | None = None
        self.ignored: Counter = Counter()
        self.decoded: Counter = Counter()
        self.last_ns: dict[str, int] = {}
        self.time_boot_ms: int | None = None
        self.time_boot_ns: int | None = None
        self.reboots = 0
        self.last_reboot: tuple[int, int, int] | None = None

    @property
    def pinned(self) -> bool:
        return self.sysid is not None and self.compid is not None and self.kind is not None

    def decode(self, msg, t_ns: int) -> Telemetry | None:
        """One message received at ``t_ns`` -> a telemetry record, or None (ignored or not a decoded type)."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.ignored[("bad", mtype)] += 1
            return None
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype == "HEARTBEAT" and not self.pinned:
            kind = autopilot_kind(msg)
            if kind == "ardupilot" and msg.type not in ARDUCOPTER_MAV_TYPES:
                # an ArduPlane, Rover, AntennaTracker ... (its own mode numbers): never taken for the copter
                self.ignored[(src_sys, f"HEARTBEAT of an ArduPilot that is not a copter (MAV_TYPE {msg.type})")] += 1
                return None
            if kind is not None and msg.type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER):
                if (self.sysid is None or self.sysid == src_sys) and (self.compid is None or self.compid == src_comp):
                    self.sysid, self.compid, self.kind = src_sys, src_comp, kind
        if not self.pinned or src_sys != self.sysid or src_comp != self.compid:
            self.ignored[(src_sys, mtype)] += 1
            return None
        self.decoded[mtype] += 1
        self.last_ns[mtype] = t_ns
        tb = getattr(msg, "time_boot_ms", None)
        if tb is not None:
            tb = int(tb)
            if self.time_boot_ms is not None and self.time_boot_ms - tb > BOOT_CLOCK_STEP_BACK_S * 1000:
                self.reboots += 1
                self.last_reboot = (self.time_boot_ms, tb, self.time_boot_ns)
            self.time_boot_ms, self.time_boot_ns = tb, t_ns
        if mtype == "HEARTBEAT":
            if autopilot_kind(msg) != self.kind:
                self.ignored[(src_sys, "HEARTBEAT of another autopilot kind")] += 1
                return None
            return HeartbeatTelemetry(
                t_ns=t_ns, sysid=src_sys, compid=src_comp, kind=self.kind,
                mode=decode_mode(self.kind, msg.custom_mode, msg.base_mode),
                armed=bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED), custom_mode=int(msg.custom_mode),
                base_mode=int(msg.base_mode), system_status=int(msg.system_status),
            )
        if mtype == "ATTITUDE":
            return AttitudeTelemetry(
                t_ns, int(msg.time_boot_ms), float(msg.roll), float(msg.pitch), float(msg.yaw),
                float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed),
            )
        if mtype == "LOCAL_POSITION_NED":
            return LocalPositionTelemetry(
                t_ns, int(msg.time_boot_ms), (float(msg.y), float(msg.x), -float(msg.z)),
                (float(msg.vy), float(msg.vx), -float(msg.vz)),
            )
        if mtype == "GLOBAL_POSITION_INT":
            return GlobalPositionTelemetry(
                t_ns, int(msg.time_boot_ms), msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                msg.relative_alt * 1e-3, (msg.vy * 0.01, msg.vx * 0.01, -msg.vz * 0.01),
                None if msg.hdg == 65535 else msg.hdg * 0.01,
            )
        if mtype == "COMMAND_ACK":
            return CommandAck(t_ns, int(msg.command), int(msg.result))
        if mtype == "EXTENDED_SYS_STATE":
            return LandedStateTelemetry(t_ns, LANDED_STATES.get(int(msg.landed_state), "undefined"))
        return None


class BootClockMap:
    """The local time (ns, this host's clock) at which the autopilot stamped a message ``time_boot_ms``.

    A message arrives after its stamp by the link and loop latency, which varies; the smallest arrival-minus-stamp
    offset over the last ``window`` messages is the latency floor, and stamp + that offset is the best estimate of
    when the sample was taken here (it removes the jitter of arrival, e.g. a message waiting in the socket for one
    loop iteration). A stamp that goes backwards (the autopilot rebooted) or wraps starts the map afresh.
    """

    def __init__(self, window: int = 200) -> None:
        self.window = int(window)
        self._offsets: deque[tuple[int, int]] = deque()  # (index, offset ns), increasing offsets: a sliding min
        self._n = 0
        self._last_ms: int | None = None

    def update(self, arrival_ns: int, time_boot_ms: int) -> int:
        """Add one message that arrived at ``arrival_ns`` stamped ``time_boot_ms``; returns its sample time here."""
        ms = int(time_boot_ms)
        if self._last_ms is not None and ms < self._last_ms:
            self._offsets.clear()
        self._last_ms = ms
        off = int(arrival_ns) - ms * 1_000_000
        while self._offsets and self._offsets[-1][1] >= off:
            self._offsets.pop()
        self._offsets.append((self._n, off))
        while self._offsets[0][0] <= self._n - self.window:
            self._offsets.popleft()
        self._n += 1
        return ms * 1_000_000 + self._offsets[0][1]


# ------------------------------------------------------------------------------------------------------ tlogs
@dataclass(frozen=True, slots=True)
class TlogMessage:
    """One message of a telemetry log: ``t_ns`` is the logger's receive time (unix ns), ``msg`` the pymavlink message."""

    t_ns: int
    msg: object

    @property
    def type(self) -> str:
        return self.msg.get_type()

    @property
    def src(self) -> tuple[int, int]:
        return (self.msg.get_srcSystem(), self.msg.get_srcComponent())


TLOG_STAMP_GAP_S = 5.0  # the longest step of the first and last logger stamps that needs no confirmation
TLOG_STAMP_VOTES = 4  # messages after each one that vote on its stamp
_TLOG_RESYNC_S = 3 * 86400.0  # pymavlink's window for a logger stamp after bad bytes


def read_tlog(path: str | Path, types: list[str] | None = None, skipped: SkipCounter | None = None
              ) -> Iterator[TlogMessage]:
    """Yield the messages of a MAVLink ``.tlog`` (each preceded by 8-byte big-endian unix microseconds).

    Damage is skipped and counted in ``skipped`` (stream ``tlog``): bytes that do not frame a message with a good
    checksum, messages of an id pymavlink does not know (their checksum cannot be checked), and messages whose logger
    stamp is out of sequence. The 8-byte stamp carries no checksum, so a damaged one is told by its neighbours (the
    last kept stamp and the next ``TLOG_STAMP_VOTES``): a stamp is kept when it is not before the last kept one and
    most of the next ones are not before it (so a gap in the logging is kept, and a stamp thrown ahead is not); the
    first one when the next ones follow it with no gap of more than ``TLOG_STAMP_GAP_S`` beyond their own span; the
    last one when its step is at most that or three times the step before it. A logger clock that steps back for
    good (most of the next stamps confirm it) cannot be put in order and raises :class:`ReaderError` naming the
    message. Yielded stamps never decrease. After bytes that frame nothing, the next stamp is searched for near the
    stamps most of the last ``TLOG_STAMP_VOTES + 1`` messages agree on, so one damaged stamp (the first one too)
    does not send that search through the rest of the file. A file without any MAVLink message, or without one of
    the asked ``types``, raises :class:`ReaderError` when it has been read (the latter listing the types it has).
    """
    mavutil = _mavutil()
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"tlog not found: {p}")
    size = p.stat().st_size
    if size == 0:
        raise ReaderError(f"{p}: empty file (0 bytes), not a MAVLink tlog")
    if size < 8 + 8:
        raise ReaderError(f"{p}: too short for a MAVLink tlog ({size} bytes)")
    skipped = SkipCounter() if skipped is None else skipped
    try:
        # The sequential parser (mavlink_connection would pick the mmap indexer, which fails on some damage).
        conn = mavutil.mavlogfile(str(p), robust_parsing=True)
    except Exception as err:  # pymavlink raises bare exceptions for unreadable files
        raise ReaderError(f"{p}: cannot open as a MAVLink tlog: {err}") from err
    gap_ns = int(TLOG_STAMP_GAP_S * 1e9)
    step = 0  # the last step between two kept stamps, ns
    recent: list[float] = []  # the logger stamps (s) of the last messages read, for finding a stamp after bad bytes
    present: set[str] = set()  # the message types found (all of them, whatever ``types`` asks for)

    def scan_timestamp(tbuf: bytes) -> float:
        # pymavlink's own search, after bytes that framed nothing, slides byte by byte to the first 8 bytes that read
        # as a stamp within 3 days of the last message's. A damaged last stamp (zeros, 0xff, the first one of the
        # file) would send it through the rest of the file; here a stamp near any that most recent messages agree
        # on is taken, and with fewer than two messages read (no majority to tell) the stamp at hand.
        sane = [s for s in recent if 2 * sum(abs(s - r) <= _TLOG_RESYNC_S for r in recent) >= len(recent)]
        while True:
            t = struct.unpack(">Q", tbuf)[0] * 1e-6
            if len(recent) < 2 or any(abs(t - s) <= _TLOG_RESYNC_S for s in sane):
                return t
            c = conn.f.read(1)
            if len(c) != 1:
                return t
            tbuf = tbuf[1:] + c

    conn.scan_timestamp = scan_timestamp

    def messages() -> Iterator[TlogMessage]:
        end = 0  # the file offset after the last message (or damage) pymavlink framed
        while True:
            msg = conn.recv_match()  # every type: damage is counted, and the types present known, whatever is asked
            if msg is None:
                if 0 < end < size:  # a log cut short inside its last record (a logger killed, a copy cut off)
                    skipped.skip("tlog", f"truncated record at the end (byte {end}, {size - end} bytes)")
                return
            end = conn.f.tell()
            kind = msg.get_type()
            if kind == "BAD_DATA":
                skipped.skip("tlog", "bad checksum or framing")
                continue
            if kind.startswith("UNKNOWN_"):
                skipped.skip("tlog", "unknown message ids (checksum not checkable)")
                continue
            recent.append(msg._timestamp)
            del recent[: -(TLOG_STAMP_VOTES + 1)]
            present.add(kind)
            if types is not None and kind not in types:
                continue
            yield TlogMessage(int(round(msg._timestamp * 1e9)), msg)

    def follows(t: int, nxt: list[TlogMessage]) -> bool:
        return nxt[0].t_ns - t <= gap_ns + (nxt[-1].t_ns - nxt[0].t_ns)

    try:
        last: int | None = None
        n = 0  # messages decided so far
        for m, after in with_next(messages(), TLOG_STAMP_VOTES):
            n += 1
            t = m.t_ns
            in_order = 2 * sum(a.t_ns >= t for a in after) >= len(after)  # most of the next ones are not before it
            if last is None:  # the first message: the next ones follow it, and not after a gap of their own making
                # (judged without the next one as well: a damaged second stamp must not take a good first one along)
                keep = not after or (in_order and (follows(t, after) or (len(after) > 2 and follows(t, after[1:]))))
            elif t >= last:  # in order; the file's last message: a step no longer than the one before it allows
                keep = in_order if after else t - last <= max(gap_ns, 3 * step)
            else:
                if after and 2 * sum(t <= a.t_ns < last for a in after) > len(after):
                    raise ReaderError(f"{p}: the logger clock steps back by {(last - t) * 1e-9:.3f} s at message {n} "
                                      "(the following stamps agree with it), so the rest cannot be put in time order")
                keep = False
            if keep:
                step = 0 if last is None else t - last
                last = t
                yield m
            else:
                skipped.skip("tlog", "logger stamps out of sequence")
    finally:
        conn.close()
    if not present:
        raise ReaderError(f"{p}: no MAVLink messages found in {size} bytes (not a MAVLink telemetry log?)")
    missing = [k for k in dict.fromkeys(types or ()) if k not in present]
    if missing:
        raise ReaderError(f"{p}: message type(s) {', '.join(missing)} not in tlog; it has: {', '.join(sorted(present))}")


class TlogReader:
    """Decoded telemetry of a ``.tlog`` through the same :class:`TelemetryDecoder` the live link uses.

    Iterating yields telemetry records (t_ns = the logger's unix receive time, ns); ``decoder.ignored`` counts the
    traffic of other systems (the ground station, the radio) and undecoded types are simply not yielded.
    """

    def __init__(self, path: str | Path, autopilot_sysid: int | None = None, autopilot_compid: int | None = None):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"tlog not found: {self.path}")
        self.decoder = TelemetryDecoder(autopilot_sysid, autopilot_compid)
        self.n_messages = 0
        self.skipped = SkipCounter()  # damaged messages (read_tlog)

    def __iter__(self) -> Iterator[Telemetry]:
        for m in read_tlog(self.path, skipped=self.skipped):
            self.n_messages += 1
            rec = self.decoder.decode(m.msg, m.t_ns)
            if rec is not None:
                yield rec


# --------------------------------------------------------------------------------------------------- the link
class MavlinkConfig(StrictConfig):
    """How to reach the autopilot and how to behave on the link.

    url: pymavlink connection string: ``udpin:127.0.0.1:14540`` (listen), ``udpout:127.0.0.1:14550`` (send to),
        ``tcp:127.0.0.1:5760`` (connect), or a serial device ``/dev/ttyS1`` (with ``baud``; Freefly ALTA X
        expansion UART: 57600 8N1).
    source_system: our system id (a companion shares the vehicle's, 1 by default); component 191.
    autopilot_sysid / autopilot_compid: pin these ids (None: pin the first autopilot heartbeat).
    signing_key_file: MAVLink 2 signing key (64 hex digits or 32 bytes); when set every message sent is signed and
        every unsigned or badly signed message received is dropped.
    allow_arm: the link may send an arm command (never otherwise).
    landed_state_max_age_s: how long EXTENDED_SYS_STATE's landed state holds; older, it is "stale".
    """

    url: str = "udpin:127.0.0.1:14540"
    baud: int = Field(57600, gt=0)
    source_system: int = Field(1, ge=1, le=255)
    source_component: int = Field(COMPANION_COMPONENT_ID, ge=1, le=255)
    autopilot_sysid: int | None = Field(None, ge=1, le=255)
    autopilot_compid: int | None = Field(None, ge=1, le=255)
    heartbeat_period_s: float = Field(1.0, gt=0.0, le=5.0)
    streams_hz: dict[str, float] = Field(default_factory=lambda: dict(DEFAULT_STREAMS_HZ))
    signing_key_file: Path | None = None
    signing_link_id: int = Field(1, ge=0, le=255)
    allow_arm: bool = False
    landed_state_max_age_s: float = Field(
        3.0, gt=0.0, description="the landed state is 'stale' (the engagement waits) when the last EXTENDED_SYS_STATE "
        "is older than this (s): an autopilot that stopped reporting it must not leave an old in_air / on_ground "
        "deciding; 3 s is three periods of its default 1 Hz stream")

    @field_validator("url")
    @classmethod
    def _url(cls, v: str) -> str:
        ok = ("udpin:", "udpout:", "udp:", "tcp:", "tcpin:", "/dev/", "COM")
        if not v.startswith(ok):
            raise ValueError(f"unsupported MAVLink url {v!r}: use udpin:/udpout:/tcp:/tcpin:HOST:PORT or a serial device")
        if v.startswith(("udpin:", "udpout:", "udp:", "tcp:", "tcpin:")):
            scheme, rest = v.split(":", 1)
            host, sep, port = rest.rpartition(":")
            if not sep or not port.isdigit() or not 1 <= int(port) <= 65535 or (
                    not host and scheme in ("udpout", "tcp")):  # listening may leave the host out (all interfaces)
                raise ValueError(f"MAVLink url {v!r}: expected HOST:PORT with a port in 1..65535")
        return v

    @field_validator("streams_hz")
    @classmethod
    def _streams(cls, v: dict[str, float]) -> dict[str, float]:
        for name, hz in v.items():
            if not hz > 0.0:
                raise ValueError(f"stream {name}: rate must be positive, got {hz}")
        return v

    @model_validator(mode="after")
    def _landed_state_age(self) -> MavlinkConfig:
        hz = self.streams_hz.get("EXTENDED_SYS_STATE")
        if hz is not None and 1.0 / hz >= self.landed_state_max_age_s:
            raise ValueError(f"landed_state_max_age_s ({self.landed_state_max_age_s:g} s) must be longer than the "
                             f"period of the EXTENDED_SYS_STATE stream asked for ({1.0 / hz:g} s at {hz:g} Hz), or "
                             "the landed state is unknown between two reports")
        return self


@dataclass(frozen=True, slots=True)
class SetpointSent:
    """What went out in one SET_POSITION_TARGET_LOCAL_NED (NED, as on the wire) and from which ENU command."""

    t_ns: int
    time_boot_ms: int
    vn_mps: float
    ve_mps: float
    vd_mps: float
    yaw_rate_ned_radps: float
    velocity_enu_mps: tuple[float, float, float]
    yaw_rate_enu_radps: float
    type_mask: int = TYPE_MASK_VELOCITY_YAW_RATE
    frame: int = MAV_FRAME_LOCAL_NED

    def to_json(self) -> dict:
        return {
            "t_ns": self.t_ns, "time_boot_ms": self.time_boot_ms, "frame": self.frame, "type_mask": self.type_mask,
            "vn": self.vn_mps, "ve": self.ve_mps, "vd": self.vd_mps, "yaw_rate_ned": self.yaw_rate_ned_radps,
            "velocity_enu": list(self.velocity_enu_mps), "yaw_rate_enu": self.yaw_rate_enu_radps,
        }


class MavlinkLink:
    """A live link to one autopilot. Single-threaded: call :meth:`poll` often (it never blocks) and :meth:`tick`
    to keep the heartbeat going; every time is on ``clock_ns`` (monotonic by default).

    State after polling: ``kind`` ('px4'/'ardupilot'), ``mode``, ``armed``, ``last_heartbeat_ns`` and the latest
    ``attitude``, ``local_position``, ``global_position``; ``landed_state`` (None when not reported, "stale");
    ``acks`` maps command id -> the latest CommandAck. ``on_message(t_ns, msg)`` is called for every accepted
    message (the recorder uses it). Once :meth:`request_streams` has been called, :meth:`tick` keeps those streams
    alive; ``stream_rerequests`` counts the times it asked again and ``last_rerequest`` says why it did last.
    """

    def __init__(
        self,
        config: MavlinkConfig,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_message: Callable[[int, object], None] | None = None,
    ) -> None:
        self.config = config
        self.clock_ns = clock_ns
        self.on_message = on_message
        self.decoder = TelemetryDecoder(config.autopilot_sysid, config.autopilot_compid)
        self._conn = None
        self._t_start_ns = clock_ns()
        self._next_heartbeat_ns = 0
        self.mode: str | None = None
        self.armed: bool | None = None
        self.last_heartbeat_ns: int | None = None
        self.heartbeat: HeartbeatTelemetry | None = None
        self.attitude: AttitudeTelemetry | None = None
        self.local_position: LocalPositionTelemetry | None = None
        self.global_position: GlobalPositionTelemetry | None = None
        # EXTENDED_SYS_STATE: "on_ground", "in_air", "takeoff" or "landing" and its arrival (landed_state)
        self._landed_state: str | None = None
        self._landed_state_ns: int | None = None
        self.acks: dict[int, CommandAck] = {}
        self.mode_changes: list[tuple[int, str | None, str]] = []
        # (mode, armed) of every heartbeat not yet taken (take_heartbeats): a mode shown between two looks is kept
        self._heartbeats_since: deque[tuple[str, bool]] = deque(maxlen=1000)
        self.n_setpoints = 0
        self.n_odometry = 0
        self.rejected_signatures = 0
        # a tcp link the autopilot side closed: why, while it is down (reconnected quietly, once a second)
        self.lost: str | None = None
        self.n_lost = 0  # times it was lost (a reconnect within one look of the loop leaves this behind)
        self.last_lost: str | None = None  # why it was lost the last time
        self._reconnect_at_ns = 0
        # the streams asked for (request_streams) and kept alive (tick): when each was last asked for, how many times
        # in a row it was asked for again without arriving, when they were last asked for again and why
        self._streams_asked_ns: dict[str, int] = {}
        self._stream_misses: dict[str, int] = {}
        self._rerequest_ns: int | None = None
        self._reboots_seen = 0
        self.stream_rerequests = 0
        self.last_rerequest: str | None = None
        # a listening UDP link (_watch_udp): the pinned autopilot's address, the last address each (sysid, compid)
        # came from before it, datagrams dropped from other addresses, and those of them with the autopilot's ids
        self._peer: tuple | None = None
        self._addr_of_ids: dict[tuple[int, int], tuple] = {}
        self.foreign_datagrams: Counter = Counter()
        self.twin_datagrams = 0
        self.twin_address: tuple | None = None

    # ------------------------------------------------------------------ life cycle
    def open(self) -> MavlinkLink:
        """Open the connection (and set up signing). Raises MavlinkError when the device/address cannot be used."""
        mavutil = _mavutil()
        c = self.config
        key = load_signing_key(c.signing_key_file) if c.signing_key_file is not None else None
        scheme, _, rest = c.url.partition(":")
        if scheme in ("udpout", "tcp"):
            # a name that does not resolve otherwise shows only as "no autopilot heartbeat (no traffic at all)"
            import socket

            host = rest.rpartition(":")[0]
            try:
                socket.getaddrinfo(host, None)
            except OSError as err:
                raise MavlinkError(f"cannot open MAVLink link {c.url}: cannot resolve host {host!r} ({err})") from err
        # tcp: pymavlink would retry a refused connect 3 times itself, printing "... sleeping" each time; one
        # attempt a call, and the same 3 retries 1 s apart here, quietly (an autopilot or SITL still starting)
        attempts = 4 if scheme == "tcp" else 1
        for attempt in range(attempts):
            try:
                conn = mavutil.mavlink_connection(
                    c.url, baud=c.baud, source_system=c.source_system, source_component=c.source_component,
                    autoreconnect=False, robust_parsing=True, dialect="ardupilotmega", retries=0,
                )
                break
            except Exception as err:  # serial.SerialException, OSError, socket errors: all mean "cannot open"
                if attempt + 1 < attempts and isinstance(err, ConnectionRefusedError):
                    _retry_sleep(1.0)
                    continue
                tried = f" ({attempts} attempts 1 s apart)" if attempts > 1 else ""
                raise MavlinkError(f"cannot open MAVLink link {c.url}: {err}{tried}") from err
        # MAVLink 2 on the wire from the first byte (pymavlink would otherwise start with MAVLink 1 framing)
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        if key is not None:

            def _refuse_unsigned(_mav, _msg_id) -> bool:
                self.rejected_signatures += 1
                return False

            conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=_refuse_unsigned,
                               link_id=c.signing_link_id)
        if scheme == "tcp":
            self._watch_tcp(conn)
        if isinstance(conn, mavutil.mavudp) and conn.udp_server:
            self._watch_udp(conn)
        self._conn = conn
        return self

    def _pin_peer(self, conn) -> None:
        """A listening UDP link, the autopilot just pinned: its address is where its ids came from (_watch_udp);
        nothing is read from or sent to any other from now on."""
        self._peer = self._addr_of_ids.get((self.decoder.sysid, self.decoder.compid))
        if self._peer is not None:
            conn.clients = {self._peer}
            conn.clients_last_alive = {self._peer: conn.clients_last_alive.get(self._peer, time.time())}

    def _watch_udp(self, conn) -> None:
        """A listening UDP link answers every address that sent to it (pymavlink's ``mavudp`` in server mode): two
        vehicles with one system and component id on the network would both have flown our setpoints, and their
        telemetry would have been mixed into one. So each datagram's first message header is read for its ids; the
        pinned autopilot's address is the one its ids came from when it was pinned (:meth:`poll`), and from then on
        datagrams from any other address are dropped unparsed (counted in ``foreign_datagrams`` by address;
        ``twin_datagrams`` those that carry the pinned ids) and nothing is sent to it. A vehicle that comes back at
        another address is not taken: reopen the link (``LiveApp.reconnect``)."""
        import errno

        mavutil = _mavutil()

        def recv(n=None) -> bytes:
            while True:
                try:
                    data, addr = conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
                except OSError as err:
                    if err.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                        return b""
                    raise
                ids = _header_ids(data)
                if self._peer is not None and addr != self._peer:
                    self.foreign_datagrams[addr] += 1
                    if ids is not None and ids == self.target:
                        self.twin_datagrams += 1
                        self.twin_address = addr
                    continue
                if ids is not None:
                    self._addr_of_ids[ids] = addr
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
                return data

        conn.recv = recv

    def _watch_tcp(self, conn) -> None:
        """pymavlink prints "EOF on TCP socket" / "Connection reset ..." on every read of a closed tcp link, and its
        socket then stays readable (the live loop's select() would spin). Instead: close the socket, note why, and
        let :meth:`poll` reconnect once a second. The live loop tells the supervisor (``n_lost``), which stops
        commanding for good, also when the link is back before the heartbeat timeout."""

        def lost(why: str) -> None:
            if self.lost is None:
                self.n_lost += 1
            self.lost = self.last_lost = why
            if conn.port is not None:
                conn.port.close()
                conn.port = None
            self._reconnect_at_ns = self.clock_ns() + 1_000_000_000

        conn.handle_eof = lambda: lost("closed by the other end")
        conn.handle_disconnect = lambda: lost("reset by the other end")

    def _reconnect(self) -> bool:
        """One quiet attempt to reopen a lost tcp link, at most once a second; True when it is up again."""
        now = self.clock_ns()
        if now < self._reconnect_at_ns:
            return False
        self._reconnect_at_ns = now + 1_000_000_000
        try:
            self._conn.do_connect()
        except OSError:
            self._conn.port = None
            return False
        self.lost = None
        return True

    def close(self) -> None:
        if self._conn is not None:
            try:
                self._conn.close()
            finally:
                self._conn = None

    def __enter__(self) -> MavlinkLink:
        return self.open() if self._conn is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def conn(self):
        if self._conn is None:
            raise MavlinkError("MAVLink link is not open")
        return self._conn

    @property
    def kind(self) -> str | None:
        return self.decoder.kind

    @property
    def target(self) -> tuple[int, int] | None:
        return (self.decoder.sysid, self.decoder.compid) if self.decoder.pinned else None

    def fileno(self) -> int | None:
        """The socket/serial descriptor for select(), when there is one."""
        port = getattr(self.conn, "port", None)
        try:
            return port.fileno() if port is not None else None
        except (AttributeError, OSError, ValueError):
            return None

    def time_boot_ms(self) -> int:
        return ((self.clock_ns() - self._t_start_ns) // 1_000_000) & 0xFFFFFFFF

    # -------------------------------------------------------------------- receive
    def poll(self, max_messages: int = 500) -> list[Telemetry]:
        """Read every message waiting (at most ``max_messages``), update the state, return the decoded records."""
        out: list[Telemetry] = []
        conn = self.conn
        if self.lost is not None and not self._reconnect():
            return out
        was_pinned = self.decoder.pinned
        for _ in range(max_messages):
            try:
                msg = conn.recv_msg()
            except (OSError, ConnectionError) as err:
                if self.lost is not None:  # a tcp reset, noted: reconnecting
                    break
                raise MavlinkError(f"MAVLink link {self.config.url}: receive failed: {err}") from err
            if msg is None or self.lost is not None:
                break
            t_ns = self.clock_ns()
            rec = self.decoder.decode(msg, t_ns)
            if self._addr_of_ids and self._peer is None and self.decoder.pinned:
                self._pin_peer(conn)
            if rec is None:
                continue
            if self.on_message is not None:
                self.on_message(t_ns, msg)
            self._update(rec)
            out.append(rec)
        if self.decoder.pinned:
            # reply to the pinned autopilot only: pymavlink's udpin follows whoever sent last
            conn.target_system, conn.target_component = self.decoder.sysid, self.decoder.compid
            if not was_pinned:
                # announce ourselves at once: a udpin link could not send before it knew the peer's address
                self._next_heartbeat_ns = 0
        return out

    def _update(self, rec: Telemetry) -> None:
        if isinstance(rec, HeartbeatTelemetry):
            if rec.mode != self.mode:
                self.mode_changes.append((rec.t_ns, self.mode, rec.mode))
            self.mode, self.armed = rec.mode, rec.armed
            self.last_heartbeat_ns, self.heartbeat = rec.t_ns, rec
            self._heartbeats_since.append((rec.mode, rec.armed))
        elif isinstance(rec, AttitudeTelemetry):
            self.attitude = rec
        elif isinstance(rec, LocalPositionTelemetry):
            self.local_position = rec
        elif isinstance(rec, GlobalPositionTelemetry):
            self.global_position = rec
        elif isinstance(rec, CommandAck):
            self.acks[rec.command] = rec
        elif isinstance(rec, LandedStateTelemetry):
            self._landed_state = None if rec.landed_state == "undefined" else rec.landed_state
            self._landed_state_ns = rec.t_ns

    @property
    def landed_state(self) -> str | None:
        """The landed state of the last EXTENDED_SYS_STATE ("on_ground", "in_air", "takeoff", "landing"); None
        until the autopilot says and when it says "undefined" (an autopilot that does not report it); "stale" when
        the last report is older than ``config.landed_state_max_age_s``: it did report and stopped, so the state is
        not known, and the supervisor waits for it rather than act on an old one or on none."""
        if self._landed_state_ns is None or self._landed_state is None:
            return None
        if self.clock_ns() - self._landed_state_ns > self.config.landed_state_max_age_s * 1e9:
            return "stale"
        return self._landed_state

    def take_heartbeats(self) -> tuple[tuple[str, bool], ...]:
        """(mode, armed) of every heartbeat received since the last call, oldest first: the supervisor sees a mode
        switched to and back, or a disarm and re-arm, that arrived between two of its steps."""
        out = tuple(self._heartbeats_since)
        self._heartbeats_since.clear()
        return out

    def wait_autopilot(self, timeout_s: float = 10.0, sleep: Callable[[float], None] = time.sleep) -> HeartbeatTelemetry:
        """Heartbeat and poll until the autopilot's first heartbeat pins its ids; raise MavlinkError on timeout."""
        t_end = self.clock_ns() + int(timeout_s * 1e9)
        while self.clock_ns() < t_end:
            self.tick()
            self.poll()
            if self.heartbeat is not None:
                return self.heartbeat
            sleep(0.01)
        seen = sorted({k[0] for k in self.decoder.ignored})
        not_copter = sorted({k[1] for k in self.decoder.ignored if "not a copter" in str(k[1])})
        raise MavlinkError(
            f"no autopilot heartbeat on {self.config.url} within {timeout_s:g} s"
            + (f" (traffic seen from system ids {seen})" if seen else " (no traffic at all)")
            + (f"; ignored: {', '.join(not_copter)}: live mode flies ArduCopter or PX4" if not_copter else "")
        )

    # ----------------------------------------------------------------------- send
    def tick(self) -> bool:
        """Send our heartbeat when due (1 Hz) and keep the streams asked for alive (:meth:`_keep_streams`); return
        whether a heartbeat was sent."""
        now = self.clock_ns()
        self._keep_streams(now)
        if now < self._next_heartbeat_ns:
            return False
        self.conn.mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
        self._next_heartbeat_ns = now + int(self.config.heartbeat_period_s * 1e9)
        return True

    def _keep_streams(self, now: int) -> None:
        """Ask for every configured stream again when the autopilot has rebooted (its boot clock stepped back) or
        one of them is silent while its heartbeats arrive (the limits: ``STREAM_*`` above). An ArduPilot that
        rebooted forgets SET_MESSAGE_INTERVAL and streams nothing to the link again (a reboot in a session or between
        two); PX4 streams by default, and asking again does no harm there. Nothing before :meth:`request_streams`
        (the link does not ask for streams nobody wanted)."""
        if not self._streams_asked_ns or self.lost is not None:
            return
        if self._rerequest_ns is not None and now - self._rerequest_ns < STREAM_REREQUEST_MIN_S * 1e9:
            return
        why = self._why_ask_again(now)
        if why is None:
            return
        self._rerequest_ns = now
        self.stream_rerequests += 1
        self.last_rerequest = why
        self.request_streams()

    def _why_ask_again(self, now: int) -> str | None:
        """Why the streams should be asked for again now (:meth:`_keep_streams`), or None."""
        dec = self.decoder
        if dec.reboots != self._reboots_seen:
            before, after, before_ns = dec.last_reboot
            self._reboots_seen = dec.reboots
            self._stream_misses.clear()
            # asked for after the old boot's last stamped message (it was silent): what comes now is the new boot's
            # answer to that request, not a sign that it needs one
            if before_ns >= max(self._streams_asked_ns.values()):
                return f"the autopilot rebooted (time_boot_ms went back from {before} to {after} ms)"
        if self.last_heartbeat_ns is None or now - self.last_heartbeat_ns > STREAM_HEARTBEAT_FRESH_S * 1e9:
            return None
        silent = []
        for name, hz in self.config.streams_hz.items():
            asked, last = self._streams_asked_ns[name], dec.last_ns.get(name)
            if last is not None and last >= asked:
                self._stream_misses[name] = 0  # it came after the last request
            misses = self._stream_misses.get(name, 0)
            timeout_s = min(max(STREAM_SILENCE_PERIODS / hz, STREAM_SILENCE_MIN_S) * 2.0**misses,
                            STREAM_REREQUEST_MAX_S)
            if now - max(asked, last or asked) > timeout_s * 1e9:
                silent.append((name, asked, last))
                self._stream_misses[name] = min(misses + 1, 16)
        if not silent:
            return None
        name, asked, last = silent[0]
        more = f" (and {', '.join(n for n, _, _ in silent[1:])})" if len(silent) > 1 else ""
        since = (f"silent for {(now - last) * 1e-9:.1f} s" if last is not None
                 else f"not received {(now - asked) * 1e-9:.1f} s after asking")
        return f"{name}{more} {since} while the autopilot's heartbeats arrive"

    def _target_or_raise(self) -> tuple[int, int]:
        if self.target is None:
            raise MavlinkError("no autopilot pinned yet: wait_autopilot() first")
        return self.target

    def command_long(self, command: int, *params: float) -> None:
        sysid, compid = self._target_or_raise()
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(sysid, compid, command, 0, *p)

    def request_streams(self) -> None:
        """Ask for each configured message at its rate with MAV_CMD_SET_MESSAGE_INTERVAL (and from now on keep
        them alive: :meth:`tick`)."""
        mavlink = _mavutil().mavlink
        now = self.clock_ns()
        for name, hz in self.config.streams_hz.items():
            msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id is None:
                raise ConfigError(f"MavlinkConfig.streams_hz: unknown message {name!r}")
            self.command_long(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
            self._streams_asked_ns[name] = now

    def send_velocity(self, velocity_enu_mps, yaw_rate_enu_radps: float = 0.0) -> SetpointSent:
        """Send one velocity + yaw-rate setpoint given in world ENU (converted to NED here, once)."""
        sysid, compid = self._target_or_raise()
        vn, ve, vd, yr = velocity_enu_to_ned(velocity_enu_mps, yaw_rate_enu_radps)
        t_ns, tb = self.clock_ns(), self.time_boot_ms()
        self.conn.mav.set_position_target_local_ned_send(
            tb, sysid, compid, MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW_RATE,
            0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, yr,
        )
        self.n_setpoints += 1
        venu = tuple(float(v) for v in velocity_enu_mps)
        return SetpointSent(t_ns, tb, vn, ve, vd, yr, venu, float(yaw_rate_enu_radps))

    def send_odometry(self, t_ns: int, T_world_body, v_world_mps, position_var_m2=None, velocity_var_m2ps2=None,
                      reset_counter: int = 0, quality: int = 100) -> None:
        """Send the localizer's estimate to the autopilot as MAVLink ODOMETRY (frames: :func:`odometry_frd`), for
        its EKF's external navigation source (ArduPilot EK3_SRC1_POSXY = 6, PX4 EKF2_EV_CTRL). ``t_ns`` (this
        host's clock) goes as time_usec, which both autopilots map to their own clock. position_var_m2 /
        velocity_var_m2ps2: (3,) variances in the world frame (a flip of axes keeps them); None: unknown (NaN).
        Angular rates are NaN (not estimated here; both autopilots use their own gyros)."""
        p, q, v = odometry_frd(T_world_body, v_world_mps)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise MavlinkError(f"odometry is not finite: position {p.tolist()}, velocity {v.tolist()}")

        def cov(var) -> list[float]:
            c = [0.0] * 21
            if var is None:
                c[0] = float("nan")
                return c
            for idx, x in zip(_COV6_DIAG[:3], var, strict=True):
                c[idx] = float(x)
            return c  # attitude / angular-rate variances 0: both autopilots then use their own noise parameters

        nan = float("nan")
        self.conn.mav.odometry_send(
            int(t_ns) // 1000, MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD, *(float(x) for x in p), [float(x) for x in q],
            *(float(x) for x in v), nan, nan, nan, cov(position_var_m2), cov(velocity_var_m2ps2),
            int(reset_counter) & 0xFF, MAV_ESTIMATOR_TYPE_LIDAR, int(quality),
        )
        self.n_odometry += 1

    def request_mode(self, mode: str) -> None:
        """Ask the autopilot for ``mode`` (PX4 or ArduCopter name) with MAV_CMD_DO_SET_MODE."""
        if self.kind is None:
            raise MavlinkError("no autopilot pinned yet: wait_autopilot() first")
        self.command_long(MAV_CMD_DO_SET_MODE, *mode_command_params(self.kind, mode))

    def arm(self) -> None:
        """Arm the vehicle: refused unless the link was configured with ``allow_arm``."""
        if not self.config.allow_arm:
            raise MavlinkError("arming refused: the companion arms only when started with allow_arm (--allow-arm)")
        self.command_long(MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
