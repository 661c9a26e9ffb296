"""Sensor records shared by every package: small frozen dataclasses with numpy fields, checked on construction.

Conventions (see README):
- time is integer nanoseconds ``t_ns`` on one clock per recording; float seconds only for durations (``dt_s``);
- ``world`` is gravity-aligned ENU with its origin at the start, ``body`` is FLU at the IMU, ``lidar`` is the
  sensor's own frame (x forward, y left, z up for a Velodyne), ``cam`` is OpenCV (x right, y down, z forward);
- ``T_a_b`` is a 4x4 homogeneous transform mapping points from frame b to frame a: ``p_a = T_a_b @ p_b``;
- quaternions carry their component order in the name (``q_wxyz``).

This module imports numpy only, so that any package (and the pure algorithm packages) can use it cheaply.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from hw.errors import RecordError

__all__ = [
    "CameraFrame",
    "GnssFix",
    "GnssStatus",
    "ImuSample",
    "LidarScan",
    "PoseStamped",
    "Record",
    "check_transform",
]


def _as_array(name: str, value, shape: tuple, dtype) -> np.ndarray:
    """Return ``value`` as a read-only array of ``dtype`` with ``shape`` (``-1`` = any length), or raise."""
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise RecordError(f"{name}: cannot convert to {np.dtype(dtype).name} array: {err}") from err
    if arr.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, arr.shape, strict=False)):
        want = "x".join("N" if s == -1 else str(s) for s in shape) or "scalar"
        raise RecordError(f"{name}: expected shape ({want}), got {arr.shape}")
    if arr.flags.writeable:
        # Records are values: freeze the array so that a consumer cannot change what another sees. Copy only
        # when the caller's array would otherwise be frozen under its feet.
        if arr is value:
            arr = arr.copy()
        arr.flags.writeable = False
    return arr


def _as_int_array(name: str, value, shape: tuple, dtype) -> np.ndarray:
    """:func:`_as_array` for an integer field, refusing what the cast would change: a float with a fraction, NaN/inf or
    a value outside ``dtype``'s range would otherwise be truncated or wrapped silently (offsets in seconds all became
    0, ring -1 became 65535). Values already of ``dtype`` are not inspected."""
    raw = value if isinstance(value, np.ndarray) else np.asarray(value)
    if raw.dtype != dtype and raw.dtype.kind in "fiu" and raw.size:
        info = np.iinfo(dtype)
        if raw.dtype.kind == "f":
            if not np.all(np.isfinite(raw)):
                raise RecordError(f"{name}: non-finite value(s); expected {np.dtype(dtype).name} integers")
            if not np.all(raw == np.trunc(raw)):
                bad = raw[raw != np.trunc(raw)].flat[0]
                raise RecordError(
                    f"{name}: expected {np.dtype(dtype).name} integers, got {raw.dtype} values with a fraction "
                    f"(e.g. {bad})"
                )
        lo, hi = raw.min(), raw.max()
        if lo < info.min or hi > info.max:
            raise RecordError(
                f"{name}: values {lo}..{hi} outside the {np.dtype(dtype).name} range {info.min}..{info.max}"
            )
    return _as_array(name, raw, shape, dtype)


def _check_finite(name: str, arr: np.ndarray) -> None:
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise RecordError(f"{name}: {bad} non-finite value(s)")


def _check_t_ns(t_ns) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        raise RecordError(f"t_ns must be an integer number of nanoseconds, got {type(t_ns).__name__}")
    return int(t_ns)


def check_transform(name: str, T, atol: float = 1e-6) -> np.ndarray:
    """Validate a 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1) and return it frozen."""
    arr = _as_array(name, T, (4, 4), np.float64)
    _check_finite(name, arr)
    R = arr[:3, :3]
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
        raise RecordError(f"{name}: last row must be [0 0 0 1], got {arr[3].tolist()}")
    if not np.allclose(R.T @ R, np.eye(3), atol=atol) or np.linalg.det(R) < 0:
        raise RecordError(f"{name}: rotation block is not a proper rotation")
    return arr


# Beyond any IMU a drone carries (MEMS and tactical units top out at 16-50 g and 2000-4000 deg/s): not a measurement.
# Readers drop (count) a sample beyond them; the record itself does not refuse one (a simulation may want it).
MAX_IMU_ACCEL_MPS2 = 100.0 * 9.80665
MAX_IMU_GYRO_RADPS = 100.0


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One inertial measurement in the IMU's own frame.

    accel_mps2: specific force (m/s^2, includes the reaction to gravity: about +9.8 on z at rest, z up).
    gyro_radps: angular rate (rad/s).
    q_wxyz_world_imu: optional orientation reported by the sensor's own filter (w, x, y, z), unit norm.
    """

    t_ns: int
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray
    q_wxyz_world_imu: np.ndarray | None = None
    frame_id: str = "imu"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _check_t_ns(self.t_ns))
        acc = _as_array("ImuSample.accel_mps2", self.accel_mps2, (3,), np.float64)
        gyr = _as_array("ImuSample.gyro_radps", self.gyro_radps, (3,), np.float64)
        _check_finite("ImuSample.accel_mps2", acc)
        _check_finite("ImuSample.gyro_radps", gyr)
        object.__setattr__(self, "accel_mps2", acc)
        object.__setattr__(self, "gyro_radps", gyr)
        if self.q_wxyz_world_imu is not None:
            q = _as_array("ImuSample.q_wxyz_world_imu", self.q_wxyz_world_imu, (4,), np.float64)
            _check_finite("ImuSample.q_wxyz_world_imu", q)
            if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                raise RecordError(f"ImuSample.q_wxyz_world_imu: not unit norm (|q| = {np.linalg.norm(q):.6f})")
            object.__setattr__(self, "q_wxyz_world_imu", q)


@dataclass(frozen=True, slots=True)
class LidarScan:
    """One LIDAR sweep in the lidar frame.

    t_ns: time of the first point of the sweep (scan start).
    points_xyz: (N, 3) float64 metres, all finite (readers drop NaN/inf points and count them).
    t_offset_ns: (N,) int64, time of each point after ``t_ns``; non-negative and non-decreasing (firing order).
    intensity: (N,) float32 (sensor units, 0-255 for Velodyne).
    ring: (N,) uint16 laser index ordered by elevation, 0 = lowest beam.
    """

    t_ns: int
    points_xyz: np.ndarray
    t_offset_ns: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    frame_id: str = "lidar"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _check_t_ns(self.t_ns))
        pts = _as_array("LidarScan.points_xyz", self.points_xyz, (-1, 3), np.float64)
        _check_finite("LidarScan.points_xyz", pts)
        n = pts.shape[0]
        off = _as_int_array("LidarScan.t_offset_ns", self.t_offset_ns, (-1,), np.int64)
        inten = _as_array("LidarScan.intensity", self.intensity, (-1,), np.float32)
        ring = _as_int_array("LidarScan.ring", self.ring, (-1,), np.uint16)
        for name, arr in (("t_offset_ns", off), ("intensity", inten), ("ring", ring)):
            if arr.shape[0] != n:
                raise RecordError(f"LidarScan.{name}: length {arr.shape[0]} != {n} points")
        _check_finite("LidarScan.intensity", inten)
        if n:
            if off[0] < 0:
                raise RecordError(f"LidarScan.t_offset_ns: negative offset {int(off[0])} ns")
            if np.any(np.diff(off) < 0):
                raise RecordError("LidarScan.t_offset_ns: per-point times are not monotonic (non-decreasing)")
        object.__setattr__(self, "points_xyz", pts)
        object.__setattr__(self, "t_offset_ns", off)
        object.__setattr__(self, "intensity", inten)
        object.__setattr__(self, "ring", ring)

    @property
    def n_points(self) -> int:
        return int(self.points_xyz.shape[0])

    @property
    def t_end_ns(self) -> int:
        """Time of the last point (equals ``t_ns`` for an empty scan)."""
        return self.t_ns + (int(self.t_offset_ns[-1]) if self.n_points else 0)

    @property
    def point_t_ns(self) -> np.ndarray:
        """Absolute time of each point (int64 ns)."""
        return self.t_offset_ns + np.int64(self.t_ns)


class GnssStatus(enum.IntEnum):
    """Fix status, numbered as ``sensor_msgs/NavSatStatus``."""

    NO_FIX = -1
    FIX = 0
    SBAS_FIX = 1
    GBAS_FIX = 2


@dataclass(frozen=True, slots=True)
class GnssFix:
    """A GNSS position fix (evaluation truth only: it never enters the estimate).

    lat_deg, lon_deg: WGS-84 geodetic degrees; alt_m: height above the WGS-84 ellipsoid (m).
    position_covariance_m2: (3, 3) in local ENU (m^2); NaN-free, symmetric.
    """

    t_ns: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    position_covariance_m2: np.ndarray = field(default_factory=lambda: np.diag([4.0, 4.0, 9.0]))
    status: GnssStatus = GnssStatus.FIX
    frame_id: str = "gnss"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _check_t_ns(self.t_ns))
        for name in ("lat_deg", "lon_deg", "alt_m"):
            raw = getattr(self, name)
            try:
                if isinstance(raw, str | bytes):  # float("48.1") would parse it: records take numbers
                    raise TypeError(f"a {type(raw).__name__}")
                v = float(raw)
            except (TypeError, ValueError) as err:
                raise RecordError(f"GnssFix.{name}: expected a number, got {raw!r} ({err})") from err
            if not np.isfinite(v):
                raise RecordError(f"GnssFix.{name}: non-finite value {v}")
            object.__setattr__(self, name, v)
        if not -90.0 <= self.lat_deg <= 90.0 or not -180.0 <= self.lon_deg <= 180.0:
            raise RecordError(f"GnssFix: latitude/longitude out of range ({self.lat_deg}, {self.lon_deg})")
        cov = _as_array("GnssFix.position_covariance_m2", self.position_covariance_m2, (3, 3), np.float64)
        _check_finite("GnssFix.position_covariance_m2", cov)
        if not np.allclose(cov, cov.T, atol=1e-9):
            raise RecordError("GnssFix.position_covariance_m2: not symmetric")
        object.__setattr__(self, "position_covariance_m2", cov)
        try:
            object.__setattr__(self, "status", GnssStatus(int(self.status)))
        except ValueError as err:
            raise RecordError(f"GnssFix.status: unknown status {self.status}") from err


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """One camera image: (H, W) mono8 or (H, W, 3) BGR8 uint8, as OpenCV uses."""

    t_ns: int
    image: np.ndarray
    camera_id: str = "cam0"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _check_t_ns(self.t_ns))
        img = np.asarray(self.image)
        if img.dtype != np.uint8:
            raise RecordError(f"CameraFrame.image: expected uint8, got {img.dtype}")
        if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)) or img.shape[0] == 0 or img.shape[1] == 0:
            raise RecordError(f"CameraFrame.image: expected (H, W) or (H, W, 3), got {img.shape}")
        if img.flags.writeable:
            img = img.copy() if img is self.image else img
            img.flags.writeable = False
        object.__setattr__(self, "image", img)

    @property
    def size_wh(self) -> tuple[int, int]:
        return int(self.image.shape[1]), int(self.image.shape[0])


@dataclass(frozen=True, slots=True)
class PoseStamped:
    """A truth pose: ``T_world_child`` maps points of the child frame (``body`` or ``intruder``) into world."""

    t_ns: int
    T_world_body: np.ndarray
    child_frame: str = "body"

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _check_t_ns(self.t_ns))
        object.__setattr__(self, "T_world_body", check_transform("PoseStamped.T_world_body", self.T_world_body))

    @property
    def position_m(self) -> np.ndarray:
        return self.T_world_body[:3, 3]


Record = ImuSample | LidarScan | GnssFix | CameraFrame | PoseStamped
