"""``sensor_msgs/PointCloud2`` <-> :class:`hw.records.LidarScan`, vectorised with numpy structured arrays.

Reading accepts the layouts seen in the wild:

- the VLP-16 ROS driver layout (``velodyne_pointcloud`` PointXYZIRT): x, y, z, intensity float32, ring uint16,
  time float32 seconds *relative to header.stamp*. The ROS 1 driver stamps the cloud at the END of the sweep, so its
  relative times are negative; the ROS 2 driver stamps the start (times >= 0). Both are handled by moving the scan's
  ``t_ns`` to its earliest point;
- a per-point ``t`` (Ouster: uint32 ns relative), ``timestamp`` (Hesai: float64 absolute seconds; Livox: absolute ns),
  ``time``/``offset_time``, relative or absolute, float seconds or integer ns/us, detected by comparing the values
  with header.stamp (see :func:`point_times_ns`) unless the unit/mode is given;
- clouds with no time field: each point's time is computed from its azimuth over one scan period, starting at the
  azimuth of the cloud's first stored point (drivers store points in firing order) and turning clockwise seen from
  above (Velodyne, Ouster, Hesai all spin clockwise: atan2(y, x) decreases with time). This is an approximation
  (exact only for a sensor at rest that publishes whole revolutions) and is what deskew can do without timing data.

Points with a non-finite coordinate (or time) are dropped together with their times and counted; points are sorted
stably by time so that ``LidarScan.t_offset_ns`` is non-decreasing. Writing produces the VLP-16 driver layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hw.errors import DecodeError
from hw.records import LidarScan

__all__ = [
    "VLP16_FIELDS",
    "DecodedCloud",
    "azimuth_times_ns",
    "cloud_to_structured",
    "decode_cloud",
    "encode_vlp16_cloud",
    "point_times_ns",
]

# sensor_msgs/PointField datatypes.
_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_PF_CODES = {np.dtype(v).str[1:]: k for k, v in _PF_DTYPES.items()}

# (name, offset, datatype code) of the VLP-16 ROS driver's PointXYZIRT, point_step 22.
VLP16_FIELDS: tuple[tuple[str, int, int], ...] = (
    ("x", 0, 7),
    ("y", 4, 7),
    ("z", 8, 7),
    ("intensity", 12, 7),
    ("ring", 16, 4),
    ("time", 18, 7),
)
VLP16_POINT_STEP = 22
_VLP16_DTYPE = np.dtype(
    {
        "names": [f[0] for f in VLP16_FIELDS],
        "formats": ["<" + _PF_DTYPES[f[2]] for f in VLP16_FIELDS],
        "offsets": [f[1] for f in VLP16_FIELDS],
        "itemsize": VLP16_POINT_STEP,
    }
)

TIME_FIELD_NAMES = ("time", "t", "timestamp", "offset_time", "time_offset")
_UNIT_NS = {"s": 1e9, "ms": 1e6, "us": 1e3, "ns": 1.0}


def cloud_to_structured(
    fields, data, *, width: int, height: int, point_step: int, row_step: int, is_bigendian: bool
) -> np.ndarray:
    """View a PointCloud2 payload as a flat numpy structured array (one element per point, row padding removed).

    fields: sequence of objects with ``name``, ``offset``, ``datatype``, ``count`` (sensor_msgs/PointField).
    Raises :class:`DecodeError` on an unknown datatype, fields that overlap or run past ``point_step``, or a short
    payload.
    """
    names, formats, offsets = [], [], []
    order = ">" if is_bigendian else "<"
    for f in fields:
        code = _PF_DTYPES.get(int(f.datatype))
        if code is None:
            raise DecodeError(f"field '{f.name}': unknown PointField datatype {f.datatype}")
        count = max(int(f.count), 1)
        fmt = np.dtype(order + code) if count == 1 else np.dtype((order + code, (count,)))
        if int(f.offset) + fmt.itemsize > point_step:
            raise DecodeError(f"field '{f.name}' (offset {f.offset}) runs past point_step {point_step}")
        if f.name in names:  # some drivers repeat padding fields named ''; keep the first
            continue
        names.append(f.name or f"_pad{len(names)}")
        formats.append(fmt)
        offsets.append(int(f.offset))
    if point_step <= 0:
        raise DecodeError(f"point_step {point_step} must be positive")
    # each field is its own bytes: overlapping ones mean a wrong datatype or offset, and would decode as garbage
    spans = sorted((off, off + fmt.itemsize, name) for name, fmt, off in zip(names, formats, offsets, strict=True))
    for (a0, a1, an), (b0, _, bn) in zip(spans, spans[1:], strict=False):
        if b0 < a1:
            raise DecodeError(f"field '{an}' (offset {a0}, {a1 - a0} bytes) overlaps field '{bn}' (offset {b0})")
    buf = np.frombuffer(memoryview(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8)
    n_rows, n_cols = int(height), int(width)
    need_row = n_cols * point_step
    if row_step < need_row:
        raise DecodeError(f"row_step {row_step} < width {n_cols} * point_step {point_step}")
    if n_rows and buf.size < (n_rows - 1) * row_step + need_row:
        raise DecodeError(f"payload has {buf.size} bytes, expected {n_rows * row_step} ({n_rows}x{n_cols} points)")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    if n_rows == 0 or n_cols == 0:
        return np.zeros(0, dtype=dtype)
    if row_step == need_row:
        return np.frombuffer(buf[: n_rows * need_row].tobytes(), dtype=dtype)
    rows = np.lib.stride_tricks.as_strided(buf, shape=(n_rows, need_row), strides=(row_step, 1))
    return np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype)


def point_times_ns(
    values: np.ndarray, stamp_ns: int, *, unit: str | None = None, absolute: bool | None = None
) -> np.ndarray:
    """Absolute per-point times (int64 ns) from a time field's raw ``values``.

    unit: 's', 'ms', 'us' or 'ns'; None detects it. absolute: True if the values are absolute times, False if
    relative to ``stamp_ns``; None detects it.

    Detection: values are absolute when, for some unit, they lie within 1 s of the header stamp and closer to it
    than the relative reading would put them (a cloud is stamped at its start, end or middle). Relative values take
    the unit that makes the sweep last a plausible time: float values are seconds (ms/us/ns only if their span would
    exceed 2 s), integer values are ns unless their span is below 2e6 (then us: a 0.1 s sweep is 1e5 us).
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return np.zeros(0, dtype=np.int64)
    if unit is not None and unit not in _UNIT_NS:
        raise DecodeError(f"unknown point time unit '{unit}' (use s, ms, us or ns)")
    is_int = np.issubdtype(np.asarray(values).dtype, np.integer)
    vmin, vmax = float(v.min()), float(v.max())
    span = vmax - vmin
    med = float(np.median(v))
    units = [unit] if unit else ["s", "ms", "us", "ns"]

    if absolute is None:
        absolute = False
        best = None
        for u in units:
            scale = _UNIT_NS[u]
            # distance of the stamp from the cloud's time interval under each hypothesis (ns)
            d_abs = max(vmin * scale - stamp_ns, stamp_ns - vmax * scale, 0.0)
            d_rel = max(vmin * scale, -vmax * scale, 0.0)
            if d_abs < 1e9 and d_abs < d_rel and (best is None or d_abs < best[0]):
                best = (d_abs, u)
        if best is not None:
            absolute, units = True, [best[1]]
    if absolute:
        u = units[0] if unit or len(units) == 1 else min(units, key=lambda x: abs(med * _UNIT_NS[x] - stamp_ns))
        scale = _UNIT_NS[u]
        if u == "ns" and is_int:
            return np.asarray(values).astype(np.int64)
        # subtract the stamp before scaling so float64 keeps sub-microsecond precision for epoch-second values
        return np.int64(stamp_ns) + _ns_offsets(np.rint((v - stamp_ns / scale) * scale), values, u)
    if unit is None:
        if is_int:
            unit = "ns" if span >= 2e6 else "us"
        else:
            unit = next(u for u, lim in (("s", 2.0), ("ms", 2e3), ("us", 2e6), ("ns", np.inf)) if span <= lim)
    return np.int64(stamp_ns) + _ns_offsets(np.rint(v * _UNIT_NS[unit]), values, unit)


def _ns_offsets(offsets: np.ndarray, values: np.ndarray, unit: str) -> np.ndarray:
    """Float ns offsets from the stamp as int64; a damaged time value (1e30) that no int64 holds is a DecodeError
    (numpy's cast would give a RuntimeWarning and INT64_MIN)."""
    bad = ~(np.abs(offsets) < 2.0**62)
    if bad.any():
        raise DecodeError(f"point time field: {int(bad.sum())} value(s) beyond the int64 ns clock, e.g. "
                          f"{float(np.asarray(values)[bad][0]):g} {unit}")
    return offsets.astype(np.int64)


def azimuth_times_ns(
    xyz: np.ndarray, period_s: float, start_azimuth_rad: float | None = None, clockwise: bool = True
) -> np.ndarray:
    """Per-point time offsets (int64 ns, in [0, period)) from the azimuth of each point over one sweep.

    start_azimuth_rad: azimuth (atan2(y, x)) where the sweep starts; None uses the first point's azimuth.
    clockwise: the head turns clockwise seen from above (azimuth decreases with time), as Velodynes do.
    """
    if xyz.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    a0 = float(az[0]) if start_azimuth_rad is None else float(start_azimuth_rad)
    turned = (a0 - az) if clockwise else (az - a0)
    frac = np.mod(turned, 2.0 * np.pi) / (2.0 * np.pi)
    # a point exactly at the start azimuth after a full turn maps to 0; clip guards float round-off at 1.0
    return np.minimum(np.rint(frac * period_s * 1e9), np.rint(period_s * 1e9) - 1).astype(np.int64)


@dataclass(frozen=True)
class DecodedCloud:
    """Result of :func:`decode_cloud`: the scan (None when no point survived) and how many points were dropped."""

    scan: LidarScan | None
    n_nonfinite: int
    n_total: int
    time_source: str


def decode_cloud(
    msg,
    stamp_ns: int,
    *,
    scan_period_s: float = 0.1,
    time_unit: str | None = None,
    time_absolute: bool | None = None,
    frame_id: str = "lidar",
) -> DecodedCloud:
    """Turn a deserialised PointCloud2 ``msg`` stamped ``stamp_ns`` into a :class:`LidarScan`.

    scan_period_s: sweep duration used for clouds without a time field (s).
    The scan's ``t_ns`` is its earliest point's time; points are sorted stably by time.
    """
    arr = cloud_to_structured(
        msg.fields,
        msg.data,
        width=int(msg.width),
        height=int(msg.height),
        point_step=int(msg.point_step),
        row_step=int(msg.row_step),
        is_bigendian=bool(msg.is_bigendian),
    )
    names = arr.dtype.names or ()
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise DecodeError(f"PointCloud2 has no {'/'.join(missing)} field (fields: {', '.join(names)})")
    n_total = arr.shape[0]
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
    tname = next((t for t in TIME_FIELD_NAMES if t in names and arr.dtype[t].shape == ()), None)
    ok = np.all(np.isfinite(xyz), axis=1)
    if tname is not None and np.issubdtype(arr.dtype[tname], np.floating):
        ok &= np.isfinite(arr[tname])
    n_bad = int(n_total - np.count_nonzero(ok))
    if n_bad:
        arr, xyz = arr[ok], xyz[ok]
    if xyz.shape[0] == 0:
        return DecodedCloud(None, n_bad, n_total, tname or "azimuth")
    if tname is not None:
        t_abs = point_times_ns(arr[tname], stamp_ns, unit=time_unit, absolute=time_absolute)
        source = tname
    else:
        t_abs = np.int64(stamp_ns) + azimuth_times_ns(xyz, scan_period_s)
        source = "azimuth"
    order = np.argsort(t_abs, kind="stable")
    t_abs = t_abs[order]
    t0 = int(t_abs[0])
    intensity = (
        arr["intensity"][order].astype(np.float32)
        if "intensity" in names and arr.dtype["intensity"].shape == ()
        else np.zeros(order.size, np.float32)
    )
    if not np.all(np.isfinite(intensity)):
        # a valid point with an unset intensity keeps its geometry: only the intensity becomes 0
        intensity = np.where(np.isfinite(intensity), intensity, 0.0).astype(np.float32)
    ring = (
        arr["ring"][order].astype(np.uint16)
        if "ring" in names and arr.dtype["ring"].shape == ()
        else np.zeros(order.size, np.uint16)
    )
    scan = LidarScan(
        t_ns=t0,
        points_xyz=xyz[order],
        t_offset_ns=t_abs - np.int64(t0),
        intensity=intensity,
        ring=ring,
        frame_id=frame_id,
    )
    return DecodedCloud(scan, n_bad, n_total, source)


def encode_vlp16_cloud(scan: LidarScan) -> tuple[bytes, int]:
    """Serialise a scan's points in the VLP-16 ROS driver layout; returns (payload bytes, point count).

    time is float32 seconds relative to the scan start (the header stamp), as the ROS 2 velodyne driver writes it.
    """
    n = scan.n_points
    out = np.zeros(n, dtype=_VLP16_DTYPE)
    out["x"] = scan.points_xyz[:, 0]
    out["y"] = scan.points_xyz[:, 1]
    out["z"] = scan.points_xyz[:, 2]
    out["intensity"] = scan.intensity
    out["ring"] = scan.ring
    out["time"] = (scan.t_offset_ns.astype(np.float64) * 1e-9).astype(np.float32)
    return out.tobytes(), n


def pointfield_code(dtype: np.dtype) -> int:
    """sensor_msgs/PointField datatype code of a numpy scalar dtype."""
    try:
        return _PF_CODES[np.dtype(dtype).str[1:]]
    except KeyError as err:
        raise DecodeError(f"no PointField datatype for {dtype}") from err
