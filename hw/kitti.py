"""KITTI recordings: the odometry layout, the raw layout, and the project's shared ``kitti00`` folder.

Every stream is put on ONE clock (int ns) and every pose on the project's frames:

- ``body`` is the IMU (OXTS RT3003: x forward, y left, z up = FLU), ``lidar`` the Velodyne HDL-64E (x forward,
  y left, z up), ``cam0`` the (rectified) left grey camera (x right, y down, z forward).
- Truth is ``PoseStamped(T_world_body)``, world = the body frame at the first truth pose (so the first truth pose
  is the identity). KITTI's camera poses ``P_i = T_cam0first_cam0i`` become
  ``T_world_body_i = X_0^-1 X_i`` with ``X_i = T_body_cam0 P_i T_cam0_body`` and
  ``T_cam0_body = Tr (velo->cam0) @ T_velo_imu``. ``T_body_lidar`` and ``T_lidar_cam0`` are exposed.
- Scans (float32 x, y, z, reflectance .bin files) carry no per-point time: each point's time is computed from its
  azimuth over the sweep. KITTI's HDL-64E turns clockwise seen from above and a sweep runs from facing backwards
  to facing backwards; the cameras (and so the odometry times/poses) fire when it faces forward, half a sweep in
  (KITTI raw ``velodyne_points/timestamps{_start,,_end}.txt`` show the same 0.05 s / 0.05 s split). So
  ``LidarScan.t_ns = t_frame - period/2`` and a point at azimuth a (atan2(y, x)) fires at
  ``t_ns + (pi - a) / (2 pi) * period``. Points are sorted by that time (KITTI stores them laser by laser), which
  also keeps KISS-ICP's deskew alive (all-equal point times abort it). ``ring`` is rebuilt from the storage order
  (each laser's points form one run starting near azimuth 0), ranked by elevation, 0 = lowest; reflectance 0-1 is
  scaled to the Velodyne 0-255 intensity range.

Clock of the shared ``kitti00`` folder (KITTI odometry 00 = raw 2011_10_03_drive_0027): the IMU and GPS files use
the OXTS time of day in seconds; records use ``t_ns = round(time_of_day_s * 1e9)``. Truth t = 0 (the first camera
frame) is at ``truth_t0_s = 46535.00`` s of that clock. Checked here: the body-frame angular rate of the truth
(log of successive rotations over the frame interval) against the gyro, scanning the offset in 5 ms steps: the z
axis (yaw rate, correlation 0.9967) has its RMS residual minimum, 0.0165 rad/s, at 46534.995-46535.000 s; the x and
y axes (correlation 0.982 / 0.984) put it at 46534.985 / 46534.990 s. The gyro axes match the composed body axes
one to one, which also confirms ``body`` = the OXTS frame.

The shared ``calib_odometry_seq00.txt`` holds P0-P3 but no ``Tr`` line; when a calib file lacks it, the published
KITTI odometry value for sequences 00-02 (2011_10_03 drives) :data:`KITTI_TR_SEQ00_02` is used and said in
``calib_notes``. GPS in ``KittiGps_converted.txt`` is local metres (taken as ENU, X east, Y north, Z up) with an
unpublished origin: it is turned into WGS-84 with ``pymap3d.enu2geodetic`` around :data:`KITTI_NOMINAL_ORIGIN_LLA`
(a documented nominal point in Karlsruhe, not the drive's true first fix, which is not in the folder); pass
``gnss_origin_lla`` to change it. ``pymap3d.geodetic2enu`` with the same origin gives the metres back exactly.
"""

from __future__ import annotations

import datetime as _dt
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from hw.errors import ConfigError, ReaderError
from hw.recording import Recording, StreamInfo, merge_in_time
from hw.records import (
    MAX_IMU_ACCEL_MPS2,
    MAX_IMU_GYRO_RADPS,
    GnssFix,
    GnssStatus,
    ImuSample,
    LidarScan,
    PoseStamped,
    Record,
)

__all__ = [
    "KITTI_NOMINAL_ORIGIN_LLA",
    "KITTI_TR_SEQ00_02",
    "KittiRecording",
    "is_kitti_folder",
    "kitti_scan_to_lidar_scan",
    "read_kitti_bin",
    "read_kitti_poses",
]

# KITTI odometry calib.txt "Tr" (velodyne -> rectified cam0) of sequences 00, 01, 02 (all 2011_10_03 drives).
KITTI_TR_SEQ00_02 = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
# Nominal local-to-geodetic origin for KittiGps_converted.txt (lat deg, lon deg, ellipsoid height m): Karlsruhe.
KITTI_NOMINAL_ORIGIN_LLA = (49.0, 8.4, 115.0)
SHARED_IMU = "KittiEquivBiasedImu.txt"
SHARED_GPS = "KittiGps_converted.txt"
SHARED_IMU_METADATA = "KittiEquivBiasedImu_metadata.txt"
SCAN_PERIOD_S = 0.1
# A .bin point farther than this (the HDL-64E reaches 120 m) or with a reflectance outside KITTI's 0-1 is damage,
# e.g. a float whose exponent byte was flipped: 1e37 m, or a reflectance that overflows the 0-255 intensity scale.
KITTI_MAX_POINT_RANGE_M = 1000.0
KITTI_ACCEL_BIAS_WALK_FLOOR = 0.01  # m/s^2/sqrt(s); see kitti_imu_noise


def kitti_imu_noise(meta: dict[str, float], bias_walk_floor: bool = True):
    """:class:`hw.rig.ImuNoise` from :func:`read_imu_metadata` (same continuous-time convention as GTSAM's example).
    The metadata has no turn-on bias sigma: 5 mm/s^2 and 0.05 mrad/s are assumed (x10 for an in-motion start). Larger
    ones (0.05 m/s^2) put the bias prior 1e8 below the random walk's information and GTSAM's Cholesky then fails
    ("indeterminate linear system near b0") on every start.

    The accelerometer bias walk is at least ``KITTI_ACCEL_BIAS_WALK_FLOOR``: the "equivalent biased IMU" is the OXTS
    unit's output, which carries its mounting misalignment (0.15 deg measured against the refined truth: 0.026 m/s^2
    of apparent bias from gravity alone, changing with the car's attitude and acceleration). The metadata's
    1.67e-4 m/s^2/sqrt(s) lets the bias move 0.01 m/s^2 in an hour, so a smoother cannot follow it and explains it as
    1-1.7 deg of tilt instead, while reporting 0.04 deg (KITTI replay, 150 s: fused ATE 5.8 m with the metadata's
    walk, 0.93 m with the floor, KISS-ICP alone 3.5 m). ``bias_walk_floor=False``: the metadata's values as they
    are (the KITTI replay's truth refinement keeps using those, so its truth does not depend on this choice)."""
    from hw.rig import ImuNoise

    try:
        return ImuNoise(
            accel_noise_density=meta["AccelerometerSigma"],
            gyro_noise_density=meta["GyroscopeSigma"],
            accel_bias_random_walk=max(
                meta["AccelerometerBiasSigma"], KITTI_ACCEL_BIAS_WALK_FLOOR if bias_walk_floor else 0.0
            ),
            gyro_bias_random_walk=meta["GyroscopeBiasSigma"],
            accel_bias_sigma=0.005,
            gyro_bias_sigma=5e-5,
            rate_hz=round(1.0 / meta["AverageDeltaT"], 3),
        )
    except KeyError as err:
        raise ReaderError(f"{SHARED_IMU_METADATA}: missing column {err}") from None


def read_imu_metadata(folder: str | Path) -> dict[str, float] | None:
    """The IMU noise that ships with ``KittiEquivBiasedImu.txt`` (GTSAM's KITTI example): a dict of its columns
    (AccelerometerSigma m/s^2/sqrt(Hz), GyroscopeSigma rad/s/sqrt(Hz), AccelerometerBiasSigma, GyroscopeBiasSigma,
    IntegrationSigma, AverageDeltaT s, BodyP*), or None when the folder has no metadata file."""
    path = Path(folder) / SHARED_IMU_METADATA
    if not path.is_file():
        return None
    lines = [ln.split() for ln in _read_text(path, "IMU metadata").splitlines() if ln.strip()]
    if len(lines) < 2 or len(lines[0]) != len(lines[1]):
        raise ReaderError(f"{path}: expected a header line and one line of values")
    try:
        return {k: float(v) for k, v in zip(lines[0], lines[1], strict=True)}
    except ValueError as err:
        raise ReaderError(f"{path}: not a number: {err}") from None


def is_kitti_folder(path: str | Path) -> bool:
    """True for a folder in one of the KITTI layouts this module reads (see :class:`KittiRecording`)."""
    p = Path(path)
    if not p.is_dir():
        return False
    return _layout(p) is not None


def _layout(p: Path) -> str | None:
    if (p / SHARED_IMU).exists():
        return "shared"
    if (p / "velodyne").is_dir() or ((p / "times.txt").exists() and (p / "calib.txt").exists()):
        return "odometry"
    if (p / "sequences").is_dir():
        return "odometry"
    if (p / "oxts").is_dir() or (p / "velodyne_points").is_dir():
        return "raw"
    return None


# ------------------------------------------------------------------------------------------------ small parsers


def _need(path: Path, what: str) -> Path:
    if not path.exists():
        raise ReaderError(f"{path}: missing KITTI file ({what})")
    return path


def _read_text(path: Path, what: str) -> str:
    """A KITTI text file's contents; binary bytes in it are an error naming the line and byte offset."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise ReaderError(f"{path}: cannot parse {what}: line {line} (byte {err.start}) is not UTF-8 text") from None


def _loadtxt(path: Path, what: str, n_cols: int | None = None, skipped=None, stream: str = "", **kw) -> np.ndarray:
    """A whitespace- (or ``delimiter``-) separated table of numbers. A row that is not ``n_cols`` numbers (a line
    cut short, a damaged field, NaN or inf) is counted in ``skipped`` under ``stream`` and dropped when ``skipped``
    is given (sample streams: IMU, GPS); otherwise (tables whose rows must line up: poses, times) it is an error
    naming the line."""
    _need(path, what)
    try:
        with warnings.catch_warnings():  # "input contained no data": the slow path below says so in one line
            warnings.simplefilter("ignore", UserWarning)
            arr = np.loadtxt(path, dtype=np.float64, ndmin=2, **kw)
        if arr.size and (n_cols is None or arr.shape[1] == n_cols) and np.isfinite(arr).all():
            return arr
    except ValueError:
        pass
    # The slow path, only for a file with a bad row: find it, and drop (count) it where that is allowed.
    skip, delim = int(kw.get("skiprows", 0)), kw.get("delimiter")
    lines = _read_text(path, what).splitlines()
    rows, width = [], n_cols
    for no, line in enumerate(lines[skip:], start=skip + 1):
        if not line.strip():
            continue
        try:
            row = [float(v) for v in line.split(delim)]
        except ValueError:
            row = None
        if row is not None and width is None:
            width = len(row)
        if row is None or len(row) != width or not all(np.isfinite(row)):
            if skipped is None:
                bad = ("has a non-finite value" if row is not None and len(row) == width
                       else f"is not {width} numbers" if width else "is not a row of numbers")
                raise ReaderError(f"{path}: cannot parse {what}: line {no} {bad}: {line[:60]!r}")
            skipped.skip(stream, "malformed rows")
            continue
        rows.append(row)
    if not rows:
        empty = "" if any(ln.strip() for ln in lines[skip:]) else " (the file has no data lines)"
        raise ReaderError(f"{path}: cannot parse {what}: no row of {f'{width} ' if width else ''}numbers{empty}")
    return np.asarray(rows, dtype=np.float64)


def _imu_in_range(acc: np.ndarray, gyr: np.ndarray, skipped, stream: str) -> np.ndarray:
    """Mask of the (N, 3) accelerometer / gyro rows within any IMU's range (a damaged field reads 1e30 as readily
    as a number); the others are counted in ``skipped`` under ``stream``."""
    with np.errstate(invalid="ignore"):
        ok = (np.abs(acc) <= MAX_IMU_ACCEL_MPS2).all(axis=1) & (np.abs(gyr) <= MAX_IMU_GYRO_RADPS).all(axis=1)
    if not ok.all():
        skipped.skip(stream, "rows beyond any IMU's range", int(np.count_nonzero(~ok)))
    return ok


def _line_of_row(path: Path, row: int) -> int:
    """The 1-based line number of table row ``row`` (0-based) as np.loadtxt counts rows (blank and # lines skipped)."""
    n = -1
    for no, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            n += 1
            if n == row:
                return no
    return n + 1


def _frame_times(path: Path, what: str) -> np.ndarray:
    """The one-column times (s) of a table whose rows line up with poses or scans: they must increase."""
    t = _loadtxt(path, what)[:, 0]
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise ReaderError(
            f"{path}: {what} do not increase: line {_line_of_row(path, i)} ({t[i]:.6f} s) is not after "
            f"line {_line_of_row(path, i - 1)} ({t[i - 1]:.6f} s)"
        )
    return t


def _read_calib(path: Path) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """KITTI ``key: v v v`` calibration file into arrays (non-numeric values skipped), and the line of each key."""
    out: dict[str, np.ndarray] = {}
    where: dict[str, int] = {}
    for lineno, line in enumerate(_read_text(_need(path, "calibration"), "calibration").splitlines(), 1):
        if ":" not in line or line.lstrip().startswith("#"):
            continue
        key, val = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(v) for v in val.split()])
            where[key.strip()] = lineno
        except ValueError:
            if key.strip() not in ("calib_time",):
                raise ReaderError(f"{path}: line {lineno}: '{key.strip()}' is not a list of numbers") from None
    return out, where


def _rt_to_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


# A rotation block printed with few digits is put back on SO(3) (_orthonormalise); one further off than this (max
# |R^T R - I|) or with det < 0 is not a rotation. KITTI's files print 7 digits: the real ones are off by < 3e-7.
ROTATION_TOL = 1e-3


def _not_rotations(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For (N, 3, 3) finite blocks: (indices of those that are not rotations, their |R^T R - I| max, their det)."""
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > ROTATION_TOL) | (det <= 0))
    return bad, err[bad], det[bad]


def _calib_transform(path: Path, c: dict[str, np.ndarray], where: dict[str, int], T: np.ndarray,
                     keys: tuple[str, ...]) -> np.ndarray:
    """``T`` built from the calibration lines ``keys`` (the rotation's key first), checked and orthonormalised."""
    for k in keys:
        if not np.isfinite(c[k]).all():
            i = int(np.flatnonzero(~np.isfinite(c[k]))[0])
            raise ReaderError(f"{path}: line {where[k]}: '{k}' has a non-finite value ({c[k][i]} at number {i + 1})")
    bad, err, det = _not_rotations(T[None, :3, :3])
    if bad.size:
        raise ReaderError(f"{path}: line {where[keys[0]]}: '{keys[0]}' is not a rotation "
                          f"(max |R^T R - I| = {err[0]:.3g}, det = {det[0]:.3g})")
    return _orthonormalise(T[None])[0]


def _orthonormalise(T: np.ndarray) -> np.ndarray:
    """Project the rotation blocks of (N, 4, 4) transforms onto SO(3) (KITTI prints 7 digits)."""
    U, _, Vt = np.linalg.svd(T[:, :3, :3])
    R = U @ Vt
    neg = np.linalg.det(R) < 0
    if np.any(neg):
        U[neg, :, -1] *= -1
        R = U @ Vt
    out = T.copy()
    out[:, :3, :3] = R
    out[:, 3] = [0.0, 0.0, 0.0, 1.0]
    return out


def _T_velo_imu(path: Path) -> np.ndarray:
    c, where = _read_calib(path)
    if "R" not in c or "T" not in c or c["R"].size != 9 or c["T"].size != 3:
        raise ReaderError(f"{path}: expected 'R:' (9 numbers) and 'T:' (3 numbers) lines (IMU to velodyne)")
    return _calib_transform(path, c, where, _rt_to_T(c["R"], c["T"]), ("R", "T"))


def _T_cam0_velo(path: Path, notes: list[str]) -> np.ndarray:
    c, where = _read_calib(path)
    if "Tr" in c:
        if c["Tr"].size != 12:
            raise ReaderError(f"{path}: 'Tr' has {c['Tr'].size} numbers, expected 12")
        T = np.eye(4)
        T[:3] = c["Tr"].reshape(3, 4)
        return _calib_transform(path, c, where, T, ("Tr",))
    if "R" in c and "T" in c:  # raw calib_velo_to_cam.txt (unrectified cam0; R_rect is ~1e-3 rad from identity)
        notes.append(f"{path.name}: raw velo_to_cam used without R_rect")
        return _calib_transform(path, c, where, _rt_to_T(c["R"], c["T"]), ("R", "T"))
    notes.append(f"{path.name} has no 'Tr' line: used the published KITTI odometry Tr of sequences 00-02")
    return KITTI_TR_SEQ00_02.copy()


def _frame_indices(files: list[Path], example: str) -> np.ndarray:
    """The frame index of each scan file from its name (``example``); a file named otherwise is an error."""
    bad = [f.name for f in files if not f.stem.isdigit()]
    if bad:
        raise ReaderError(f"{files[0].parent}: scan file {bad[0]} is not named by its frame index ({example})")
    return np.array([int(f.stem) for f in files])


def _parse_kitti_stamps(path: Path) -> np.ndarray:
    """KITTI raw ``YYYY-MM-DD HH:MM:SS.fffffffff`` lines -> int64 ns since the epoch (taken as UTC), exact."""
    out = []
    for lineno, line in enumerate(_read_text(_need(path, "timestamps"), "timestamps").splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        try:
            day, clock = line.split()
            hms, _, frac = clock.partition(".")
            base = _dt.datetime.strptime(f"{day} {hms}", "%Y-%m-%d %H:%M:%S").replace(tzinfo=_dt.UTC)
            ns = int((frac + "000000000")[:9]) if frac else 0
        except ValueError as err:
            raise ReaderError(f"{path}: line {lineno}: bad timestamp '{line}': {err}") from err
        out.append(int(base.timestamp()) * 1_000_000_000 + ns)
    return np.asarray(out, dtype=np.int64)


def _in_sequence(t: np.ndarray) -> np.ndarray:
    """Mask of the stamps that are in time order: the longest strictly increasing subsequence of ``t`` (of those,
    the one spanning the least time), so that a stamp set back, or thrown ahead of the ones after it, is the one
    dropped, not every stamp after it."""
    if np.all(np.diff(t) > 0):
        return np.ones(len(t), bool)
    n = len(t)
    length = np.ones(n, np.int64)  # of the best increasing run ending at each stamp
    first = t.copy()  # its first stamp
    prev = np.full(n, -1)
    for i in range(1, n):
        j = np.flatnonzero(t[:i] < t[i])
        if j.size:
            longest = j[length[j] == length[j].max()]
            b = longest[np.argmax(first[longest])]
            length[i], first[i], prev[i] = length[b] + 1, first[b], b
    ends = np.flatnonzero(length == length.max())
    i = int(ends[np.argmin(t[ends] - first[ends])])
    keep = np.zeros(n, bool)
    while i >= 0:
        keep[i] = True
        i = int(prev[i])
    return keep


def _good_points(pts: np.ndarray) -> np.ndarray:
    """Mask of the (N, 4) x, y, z, reflectance points that are not damaged: finite, reflectance in 0-1 and within
    ``KITTI_MAX_POINT_RANGE_M``."""
    with np.errstate(over="ignore", invalid="ignore"):  # a damaged float squares to inf: judged here
        ok = np.all(np.isfinite(pts), axis=1) & (pts[:, 3] >= 0.0) & (pts[:, 3] <= 1.0)
        xyz = pts[:, :3].astype(np.float64)
        ok &= np.einsum("ij,ij->i", xyz, xyz) <= KITTI_MAX_POINT_RANGE_M**2
    return ok


def read_kitti_bin(path: str | Path) -> tuple[np.ndarray, int]:
    """A KITTI ``.bin`` scan as (N, 4) float32 x, y, z, reflectance in storage order, its damaged points (see
    :func:`kitti_scan_to_lidar_scan`) left out, and how many were. A file whose size is not a whole number of
    16-byte points (cut short) is a :class:`ReaderError` naming it."""
    p = Path(path)
    raw = p.read_bytes()
    if len(raw) % 16:
        raise ReaderError(f"{p}: truncated .bin scan: {len(raw)} bytes is not a whole number of 16-byte points "
                          "(float32 x, y, z, reflectance)")
    pts = np.frombuffer(raw, np.float32).reshape(-1, 4)
    ok = _good_points(pts)
    return pts[ok], int(pts.shape[0] - np.count_nonzero(ok))


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) KITTI poses from a file of row-major 3x4 matrices (12 numbers a line), rotations checked and put
    back on SO(3); a line that is not 12 finite numbers, or whose rotation is not one, is an error naming it."""
    path = Path(path)
    arr = _loadtxt(path, "ground-truth poses")
    if arr.shape[1] != 12:
        raise ReaderError(f"{path}: expected 12 numbers (3x4 row-major) per pose, got {arr.shape[1]}")
    P = np.tile(np.eye(4), (arr.shape[0], 1, 1))
    P[:, :3, :] = arr.reshape(-1, 3, 4)
    bad, err, det = _not_rotations(P[:, :3, :3])
    if bad.size:
        raise ReaderError(f"{path}: ground-truth poses: line {_line_of_row(path, int(bad[0]))}: the 3x3 block is "
                          f"not a rotation (max |R^T R - I| = {err[0]:.3g}, det = {det[0]:.3g})")
    return _orthonormalise(P)


def kitti_scan_to_lidar_scan(
    points: np.ndarray, t_start_ns: int, period_s: float = SCAN_PERIOD_S
) -> tuple[LidarScan | None, int]:
    """Turn a KITTI (N, 4) float32 x, y, z, reflectance array into a time-sorted LidarScan starting at t_start_ns.

    Returns (scan or None when no good point is left, number of damaged points dropped: non-finite, reflectance
    outside 0-1 or farther than ``KITTI_MAX_POINT_RANGE_M``). See the module doc for the per-point time (from
    azimuth, sweep starting facing backwards, clockwise) and the rebuilt ring.
    """
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 4)
    ok = _good_points(pts)
    n_bad = int(pts.shape[0] - np.count_nonzero(ok))
    pts = pts[ok]
    if pts.shape[0] == 0:
        return None, n_bad
    xyz = pts[:, :3].astype(np.float64)
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    frac = np.mod(np.pi - az, 2.0 * np.pi) / (2.0 * np.pi)
    period_ns = int(round(period_s * 1e9))
    off = np.minimum(np.rint(frac * period_ns), period_ns - 1).astype(np.int64)
    # Rings: KITTI stores one laser after another, each starting near azimuth 0 and turning towards +-180;
    # a new laser starts where the azimuth steps from just below 0 to just above it.
    step = np.diff(az)
    start = np.flatnonzero((az[:-1] < 0) & (az[1:] >= 0) & (np.abs(step) < np.radians(20))) + 1
    run = np.zeros(xyz.shape[0], np.int64)
    run[start] = 1
    run = np.cumsum(run)
    elev = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    n_runs = int(run[-1]) + 1
    sums = np.bincount(run, weights=elev, minlength=n_runs)
    cnt = np.bincount(run, minlength=n_runs)
    mean_el = sums / np.maximum(cnt, 1)
    rank = np.empty(n_runs, np.int64)
    rank[np.argsort(mean_el, kind="stable")] = np.arange(n_runs)
    ring = rank[run].astype(np.uint16)
    order = np.argsort(off, kind="stable")
    scan = LidarScan(
        t_ns=int(t_start_ns),
        points_xyz=xyz[order],
        t_offset_ns=off[order],
        intensity=(pts[order, 3] * 255.0).astype(np.float32),
        ring=ring[order],
        frame_id="lidar",
    )
    return scan, n_bad


# ------------------------------------------------------------------------------------------------ the reader


MAX_SCAN_PERIOD_S = 1.0  # a spinning LIDAR turns at 5-20 Hz; a longer "period" is a unit slip (ms, ns)
_MAX_OPTION_S = (2**63 - 1) / 1e9  # the largest time whose ns fit an int64 (292 years)


def _option_s(name: str, value, max_s: float | None = None) -> float:
    """A KittiRecording option in seconds as a float: finite, within the int64 ns range, and in (0, max_s] when
    ``max_s`` is given; else :class:`ConfigError` naming it."""
    if isinstance(value, str | bytes | bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"KittiRecording: {name} must be a number of seconds, got {value!r}")
    v = float(value)
    if not np.isfinite(v):
        raise ConfigError(f"KittiRecording: {name} must be a finite time in seconds, got {value!r}")
    if abs(v) >= _MAX_OPTION_S:
        raise ConfigError(f"KittiRecording: {name} is {value!r} s, beyond the int64 ns clock (a time in ns?)")
    if max_s is not None and not 0.0 < v <= max_s:
        raise ConfigError(f"KittiRecording: {name} must be in (0, {max_s:g}] s, got {value!r} (a value in ms or ns?)")
    return v


def _origin_lla(value) -> tuple[float, float, float]:
    """``gnss_origin_lla`` as (lat deg, lon deg, height m): three finite numbers, lat/lon in range."""
    try:
        if isinstance(value, str | bytes):
            raise TypeError("a string")
        lla = tuple(float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"KittiRecording: gnss_origin_lla must be (lat deg, lon deg, height m), got {value!r}") from err
    if len(lla) != 3 or not all(np.isfinite(lla)) or not (-90.0 <= lla[0] <= 90.0 and -180.0 <= lla[1] <= 180.0):
        raise ConfigError(
            f"KittiRecording: gnss_origin_lla must be three finite numbers (lat -90..90 deg, lon -180..180 deg, "
            f"height m), got {value!r}"
        )
    return lla


class KittiRecording(Recording):
    """Records of a KITTI folder on one clock (see the module docstring for frames, clock and calibration).

    Layouts:
      shared:   the project's ``kitti00`` folder (KittiEquivBiasedImu.txt, KittiGps_converted.txt,
                KITTI_*_gt_poses_evo.txt + KITTI_*_gt_times_evo.txt, calib_odometry_seq*.txt,
                calib_imu_to_velo_*.txt, velodyne_first10/*.bin);
      odometry: a sequence folder (velodyne/*.bin, times.txt, calib.txt; poses from ../../poses/NN.txt or
                poses.txt; body = IMU if calib_imu_to_velo.txt is beside, else body = lidar), or the dataset
                root holding sequences/ (option ``sequence="00"`` unless there is only one). Clock:
                ``t_ns = round((time_offset_s + times) * 1e9)``;
      raw:      a drive folder (oxts/data/*.txt + oxts/timestamps.txt, velodyne_points/data/*.bin +
                timestamps(_start/_end).txt; calib_imu_to_velo.txt, calib_velo_to_cam.txt in it or its parent).
                Clock: the timestamps as written, taken as UTC, ns since the epoch. Truth is the OXTS pose
                (ENU about the first fix, R = Rz(yaw) Ry(pitch) Rx(roll)), IMU is its ax..az / wx..wz.

    options: truth_t0_s (46535.00, shared layout), gnss_origin_lla (shared layout), time_offset_s (0.0,
    odometry layout), scan_period_s (0.1), sequence (odometry root). Times are float seconds (scan_period_s in
    (0, 1]); a bad option is a :class:`ConfigError` naming it.

    Bad input: a damaged sample (an IMU/GPS row, an oxts/data file, an oxts stamp out of sequence, a truncated
    scan) is counted in ``skipped`` and dropped from the streams made from it; a raw scan whose end stamp is not
    within half to two revolutions of its start is counted and timed by ``scan_period_s``. What the rest lines up
    with (poses, truth/frame times, which must be finite and increase; calibration, which must be finite and a
    rotation to ``ROTATION_TOL``; timestamp files; file names) raises :class:`ReaderError` naming file and line.
    """

    def __init__(
        self,
        path: str | Path,
        kinds: Sequence[str] | None = None,
        *,
        truth_t0_s: float = 46535.00,
        gnss_origin_lla: tuple[float, float, float] | None = None,
        time_offset_s: float = 0.0,
        scan_period_s: float = SCAN_PERIOD_S,
        sequence: str | None = None,
    ) -> None:
        super().__init__(Path(path))
        layout = _layout(self.path) if self.path.is_dir() else None
        if layout is None:
            raise ReaderError(
                f"{self.path}: not a KITTI folder (expected {SHARED_IMU}, velodyne/ + times.txt, or oxts/)"
            )
        self.layout = layout
        self.kinds_wanted = set(kinds) if kinds is not None else None
        # Checked up front: a NaN or a time in ns (46535e9) became INT64_MIN stamps (truth dropped as duplicates), a
        # NaN period 'cannot convert float NaN to integer', an origin of two numbers an unpacking ValueError.
        self.truth_t0_s = _option_s("truth_t0_s", truth_t0_s)
        self.gnss_origin_lla = _origin_lla(gnss_origin_lla) if gnss_origin_lla is not None else KITTI_NOMINAL_ORIGIN_LLA
        self.time_offset_s = _option_s("time_offset_s", time_offset_s)
        self.scan_period_s = _option_s("scan_period_s", scan_period_s, max_s=MAX_SCAN_PERIOD_S)
        self.sequence = sequence
        self.calib_notes: list[str] = []
        self.T_body_lidar = np.eye(4)
        self.T_lidar_cam0 = np.eye(4)
        self.imu_noise = None  # hw.rig.ImuNoise of the IMU when the folder says (shared layout's metadata)
        self.imu_metadata = None  # that metadata as read (see read_imu_metadata)
        # Loaded streams: name -> (kind, count, factory of an iterator of records)
        self._streams: dict[str, tuple[str, int, object]] = {}
        {"shared": self._open_shared, "odometry": self._open_odometry, "raw": self._open_raw}[layout]()
        if self.kinds_wanted is not None:
            self._streams = {k: v for k, v in self._streams.items() if v[0] in self.kinds_wanted}

    def _want(self, kind: str) -> bool:
        return self.kinds_wanted is None or kind in self.kinds_wanted

    # -- common pieces ---------------------------------------------------------------------------------------

    def _set_calib(self, T_velo_imu: np.ndarray | None, T_cam0_velo: np.ndarray) -> np.ndarray:
        """Store the extrinsics and return T_cam0_body."""
        T_body_lidar = np.linalg.inv(T_velo_imu) if T_velo_imu is not None else np.eye(4)
        self.T_body_lidar = _orthonormalise(T_body_lidar[None])[0]
        self.T_lidar_cam0 = _orthonormalise(np.linalg.inv(T_cam0_velo)[None])[0]
        return T_cam0_velo @ (T_velo_imu if T_velo_imu is not None else np.eye(4))

    @staticmethod
    def _truth_from_cam_poses(P: np.ndarray, T_cam0_body: np.ndarray) -> np.ndarray:
        """(N, 4, 4) T_world_body from KITTI camera poses, world = body at the first pose."""
        X = np.linalg.inv(T_cam0_body)[None] @ P @ T_cam0_body[None]
        X = np.linalg.inv(X[0])[None] @ X
        X = _orthonormalise(X)
        X[0] = np.eye(4)
        return X

    @staticmethod
    def _read_poses(path: Path) -> np.ndarray:
        return read_kitti_poses(path)

    def _add_truth(self, name: str, t_ns: np.ndarray, T: np.ndarray) -> None:
        def gen() -> Iterator[Record]:
            for t, M in zip(t_ns, T, strict=True):
                yield PoseStamped(t_ns=int(t), T_world_body=M, child_frame="body")

        self._streams[name] = ("truth", len(t_ns), gen)

    def _add_imu(self, name: str, t_ns: np.ndarray, acc: np.ndarray, gyr: np.ndarray, q=None) -> None:
        def gen() -> Iterator[Record]:
            for i in range(len(t_ns)):
                yield ImuSample(
                    t_ns=int(t_ns[i]),
                    accel_mps2=acc[i],
                    gyro_radps=gyr[i],
                    q_wxyz_world_imu=None if q is None else q[i],
                    frame_id="imu",
                )

        self._streams[name] = ("imu", len(t_ns), gen)

    def _add_scans(self, name: str, files: list[Path], t_start_ns: np.ndarray, period_s: np.ndarray) -> None:
        def gen() -> Iterator[Record]:
            for f, t0, per in zip(files, t_start_ns, period_s, strict=True):
                raw = f.read_bytes()
                if len(raw) % 16:
                    self.skipped.skip(name, "truncated .bin scans (size not a multiple of 16 bytes)")
                    continue
                scan, n_bad = kitti_scan_to_lidar_scan(np.frombuffer(raw, np.float32), int(t0), float(per))
                if n_bad:
                    self.skipped.skip(name, "non-finite or out-of-range points", n_bad)
                if scan is None:
                    self.skipped.skip(name, "empty scans")
                    continue
                yield scan

        self._streams[name] = ("lidar", len(files), gen)

    # -- layouts ---------------------------------------------------------------------------------------------

    def _open_shared(self) -> None:
        p = self.path
        meta = read_imu_metadata(p)
        if meta is not None:
            self.imu_noise = kitti_imu_noise(meta)
            self.imu_metadata = meta
        imu = _loadtxt(p / SHARED_IMU, "IMU", 8, self.skipped, SHARED_IMU, skiprows=1)  # time dt ax ay az wx wy wz
        imu = imu[_imu_in_range(imu[:, 2:5], imu[:, 5:8], self.skipped, SHARED_IMU)]
        if self._want("imu"):
            t = np.rint(imu[:, 0] * 1e9).astype(np.int64)
            self._add_imu(SHARED_IMU, t, imu[:, 2:5].copy(), imu[:, 5:8].copy())

        gps_path = p / SHARED_GPS
        if gps_path.exists() and self._want("gnss"):
            gps = _loadtxt(gps_path, "GPS", 4, self.skipped, SHARED_GPS, skiprows=1, delimiter=",")  # Time,X,Y,Z
            import pymap3d

            lat0, lon0, h0 = self.gnss_origin_lla
            lat, lon, alt = pymap3d.enu2geodetic(gps[:, 1], gps[:, 2], gps[:, 3], lat0, lon0, h0)
            t = np.rint(gps[:, 0] * 1e9).astype(np.int64)
            lat, lon, alt = (np.asarray(v, dtype=np.float64) for v in (lat, lon, alt))

            def gen_gps() -> Iterator[Record]:
                for i in range(len(t)):
                    yield GnssFix(t_ns=int(t[i]), lat_deg=lat[i], lon_deg=lon[i], alt_m=alt[i], status=GnssStatus.FIX)

            self._streams[SHARED_GPS] = ("gnss", len(t), gen_gps)

        poses = sorted(p.glob("KITTI_*_gt_poses*.txt"))
        times = sorted(p.glob("KITTI_*_gt_times*.txt"))
        scans = sorted((p / "velodyne_first10").glob("*.bin")) if (p / "velodyne_first10").is_dir() else []
        calib_cam = sorted(p.glob("calib_odometry*.txt"))
        calib_imu = sorted(p.glob("calib_imu_to_velo*.txt"))
        if poses or times or scans:
            if not times:
                raise ReaderError(f"{p / 'KITTI_00_gt_times_evo.txt'}: missing KITTI file (ground-truth times)")
            t_rel = _frame_times(times[0], "ground-truth times")
            t_frame = np.rint((self.truth_t0_s + t_rel) * 1e9).astype(np.int64)
        if poses:
            if not calib_cam:
                raise ReaderError(f"{p / 'calib_odometry_seq00.txt'}: missing KITTI file (velodyne-to-camera Tr)")
            if not calib_imu:
                raise ReaderError(f"{p / 'calib_imu_to_velo_2011_10_03.txt'}: missing KITTI file (IMU to velodyne)")
            T_cam0_body = self._set_calib(_T_velo_imu(calib_imu[0]), _T_cam0_velo(calib_cam[0], self.calib_notes))
            P = self._read_poses(poses[0])
            if P.shape[0] != t_rel.shape[0]:
                raise ReaderError(f"{poses[0]}: {P.shape[0]} poses but {times[0].name} has {t_rel.shape[0]} times")
            if self._want("truth"):
                self._add_truth(poses[0].name, t_frame, self._truth_from_cam_poses(P, T_cam0_body))
        elif calib_cam and calib_imu:
            self._set_calib(_T_velo_imu(calib_imu[0]), _T_cam0_velo(calib_cam[0], self.calib_notes))
        if scans and self._want("lidar"):
            self._add_frame_scans("velodyne_first10", scans, t_frame, times[0].name)

    def _add_frame_scans(self, stream: str, scans: list[Path], t_frame: np.ndarray, times_name: str) -> None:
        """Scans named by frame index (``000042.bin``), centred on their frame time (``t_frame`` ns)."""
        idx = _frame_indices(scans, "000042.bin")
        if idx.max() >= t_frame.shape[0]:
            raise ReaderError(f"{scans[-1]}: scan index {idx.max()} has no time in {times_name}")
        half = np.int64(round(self.scan_period_s * 0.5e9))
        self._add_scans(stream, scans, t_frame[idx] - half, np.full(len(scans), self.scan_period_s))

    def _open_odometry(self) -> None:
        p = self.path
        if (p / "sequences").is_dir() and not (p / "times.txt").exists():
            # the dataset root: pick the sequence (the only one, or the ``sequence`` option)
            seqs = sorted(d.name for d in (p / "sequences").iterdir() if d.is_dir())
            if self.sequence is None and len(seqs) != 1:
                raise ReaderError(f"{p}: pass sequence=... to choose one of the sequences: {', '.join(seqs) or 'none'}")
            name = self.sequence if self.sequence is not None else seqs[0]
            if name not in seqs:
                raise ReaderError(f"{p}: no sequence '{name}' in sequences/ (have: {', '.join(seqs) or 'none'})")
            p = p / "sequences" / name
        t_rel = _frame_times(p / "times.txt", "frame times")
        t_frame = np.rint((self.time_offset_s + t_rel) * 1e9).astype(np.int64)
        imu_calib = p / "calib_imu_to_velo.txt"
        T_velo_imu = _T_velo_imu(imu_calib) if imu_calib.exists() else None
        if T_velo_imu is None:
            self.calib_notes.append("no calib_imu_to_velo.txt: body = lidar frame")
        T_cam0_body = self._set_calib(T_velo_imu, _T_cam0_velo(p / "calib.txt", self.calib_notes))
        seq = p.name
        pose_file = next((f for f in (p.parent.parent / "poses" / f"{seq}.txt", p / "poses.txt") if f.exists()), None)
        if pose_file is not None and self._want("truth"):
            P = self._read_poses(pose_file)
            if P.shape[0] != t_frame.shape[0]:
                raise ReaderError(f"{pose_file}: {P.shape[0]} poses but times.txt has {t_frame.shape[0]} times")
            self._add_truth(pose_file.name, t_frame, self._truth_from_cam_poses(P, T_cam0_body))
        scans = sorted((p / "velodyne").glob("*.bin")) if (p / "velodyne").is_dir() else []
        if scans and self._want("lidar"):
            self._add_frame_scans("velodyne", scans, t_frame, "times.txt")

    def _open_raw(self) -> None:
        p = self.path
        calib_dir = next((d for d in (p, p.parent) if (d / "calib_imu_to_velo.txt").exists()), None)
        if calib_dir is not None:
            T_velo_imu = _T_velo_imu(calib_dir / "calib_imu_to_velo.txt")
            cam = calib_dir / "calib_velo_to_cam.txt"
            T_cam0_velo = _T_cam0_velo(cam, self.calib_notes) if cam.exists() else KITTI_TR_SEQ00_02.copy()
            self._set_calib(T_velo_imu, T_cam0_velo)
        else:
            self.calib_notes.append("no calib_imu_to_velo.txt in the drive folder or its parent: identity extrinsics")
        oxts_dir = p / "oxts"
        if oxts_dir.is_dir():
            files = sorted((oxts_dir / "data").glob("*.txt"))
            t = _parse_kitti_stamps(oxts_dir / "timestamps.txt")
            if len(files) != len(t):
                raise ReaderError(f"{oxts_dir / 'timestamps.txt'}: {len(t)} stamps but {len(files)} files in oxts/data")
            if files:
                # One file is one OXTS sample: one that is not (at least the 25 used) numbers is counted and dropped.
                rows = np.full((len(files), 30), np.nan)
                parsed = np.zeros(len(files), bool)
                for i, f in enumerate(files):
                    try:
                        vals = [float(v) for v in f.read_bytes().decode("utf-8").split()[:30]]
                    except (UnicodeDecodeError, ValueError):
                        continue
                    if len(vals) >= 25:  # the last 5 (navstat .. orimode) are not used
                        rows[i, : len(vals)] = vals
                        parsed[i] = True
                if not parsed.any():
                    raise ReaderError(f"{oxts_dir / 'data'}: no file of 30 numbers (see oxts/dataformat.txt)")
                self._add_oxts(rows, t, parsed, _in_sequence(t))
        velo_dir = p / "velodyne_points"
        if velo_dir.is_dir() and self._want("lidar"):
            files = sorted((velo_dir / "data").glob("*.bin"))
            if files:
                start_f, end_f, mid_f = (velo_dir / f"timestamps{s}.txt" for s in ("_start", "_end", ""))
                if start_f.exists() and end_f.exists():
                    t0, t1 = _parse_kitti_stamps(start_f), _parse_kitti_stamps(end_f)
                    if t1.shape != t0.shape:
                        raise ReaderError(f"{end_f}: {len(t1)} stamps but {start_f.name} has {len(t0)}")
                    sweep = (t1 - t0) * 1e-9
                    # A spinning lidar's sweep is about one revolution (KITTI: 0.103 s at 10 Hz): an end stamp
                    # outside half to two revolutions after the start is damaged, and the nominal period is used.
                    plausible = (sweep >= 0.5 * self.scan_period_s) & (sweep <= 2.0 * self.scan_period_s)
                    period = np.where(plausible, sweep, self.scan_period_s)
                else:
                    t0 = _parse_kitti_stamps(mid_f) - np.int64(round(self.scan_period_s * 0.5e9))
                    period = np.full(t0.shape, self.scan_period_s)
                    plausible = np.ones(t0.shape, bool)
                idx = _frame_indices(files, "0000000042.bin")
                if idx.max() >= t0.shape[0]:
                    raise ReaderError(f"{files[-1]}: scan index {idx.max()} has no timestamp in {velo_dir}")
                n_bad = int(np.count_nonzero(~plausible[idx]))
                if n_bad:
                    self.skipped.skip("velodyne_points", "scans with an implausible start-to-end time "
                                      "(point times from the nominal period)", n_bad)
                self._add_scans("velodyne_points", files, t0[idx], period[idx])

    def _oxts_rows(self, stream: str, in_seq: np.ndarray, parsed: np.ndarray, rows: np.ndarray, cols: list[int],
                   geo: bool) -> np.ndarray:
        """Indices of the rows ``stream`` can use: stamped in sequence, parsed, ``cols`` finite and (``geo``) lat/lon
        in range; the others are counted by reason (a bad value loses only the records made from it)."""
        parsed = in_seq & parsed
        finite = parsed & np.isfinite(rows[:, cols]).all(axis=1)
        ok = finite & (np.abs(rows[:, 0]) <= 90.0) & (np.abs(rows[:, 1]) <= 180.0) if geo else finite
        for n, reason in ((~in_seq, "out-of-order stamps"), (in_seq & ~parsed, "malformed rows"),
                          (parsed & ~finite, "rows with non-finite values"),
                          (finite & ~ok, "rows with latitude/longitude out of range")):
            if n.any():
                self.skipped.skip(stream, reason, int(n.sum()))
        return np.flatnonzero(ok)

    def _add_oxts(self, rows: np.ndarray, t: np.ndarray, parsed: np.ndarray, in_seq: np.ndarray) -> None:
        """IMU, GPS and OXTS-pose streams from the (N, 30) oxts rows at ``t`` (ns); ``parsed``: rows that read,
        ``in_seq``: rows whose stamp is in sequence (see _in_sequence)."""
        import pymap3d

        lat, lon, alt = rows[:, 0], rows[:, 1], rows[:, 2]
        roll, pitch, yaw = rows[:, 3], rows[:, 4], rows[:, 5]
        cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
        R = np.empty((len(t), 3, 3))
        R[:, 0] = np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=1)
        R[:, 1] = np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=1)
        R[:, 2] = np.stack([-sp, cp * sr, cp * cr], axis=1)
        if self._want("imu"):
            from hw.bag_writer import quat_wxyz_from_rotation

            i = self._oxts_rows("oxts", in_seq, parsed, rows, [3, 4, 5, 11, 12, 13, 17, 18, 19], geo=False)
            i = i[_imu_in_range(rows[i, 11:14], rows[i, 17:20], self.skipped, "oxts")]
            q = np.array([quat_wxyz_from_rotation(r) for r in R[i]])
            self._add_imu("oxts", t[i], rows[i, 11:14], rows[i, 17:20], q)
        if self._want("gnss"):
            g = self._oxts_rows("oxts_gps", in_seq, parsed, rows, [0, 1, 2], geo=True)
            acc = rows[:, 23]

            def gen_gps() -> Iterator[Record]:
                for i in g:
                    s2 = float(acc[i]) ** 2 if np.isfinite(acc[i]) and acc[i] > 0 else 4.0
                    yield GnssFix(
                        t_ns=int(t[i]),
                        lat_deg=lat[i],
                        lon_deg=lon[i],
                        alt_m=alt[i],
                        position_covariance_m2=np.diag([s2, s2, 4.0 * s2]),
                    )

            self._streams["oxts_gps"] = ("gnss", len(g), gen_gps)
        if self._want("truth"):
            k = self._oxts_rows("oxts_pose", in_seq, parsed, rows, [0, 1, 2, 3, 4, 5], geo=True)
            if k.size:  # world = the first usable pose
                e, n, u = pymap3d.geodetic2enu(lat[k], lon[k], alt[k], lat[k[0]], lon[k[0]], alt[k[0]])
                X = np.tile(np.eye(4), (k.size, 1, 1))
                X[:, :3, :3] = R[k]
                X[:, :3, 3] = np.stack([e, n, u], axis=1)
                X = np.linalg.inv(X[0])[None] @ X
                X = _orthonormalise(X)
                X[0] = np.eye(4)
                self._add_truth("oxts_pose", t[k], X)

    # -- API -------------------------------------------------------------------------------------------------

    def streams(self) -> list[StreamInfo]:
        return [StreamInfo(name=n, kind=k, msgtype="kitti", count=c) for n, (k, c, _) in self._streams.items()]

    def __iter__(self) -> Iterator[Record]:
        self._check_open()
        return merge_in_time({n: gen() for n, (_, _, gen) in self._streams.items()}, self.skipped,
                            where=str(self.path))
