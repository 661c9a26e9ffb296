"""TUM trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, timestamp in seconds (as ``evo_ape tum``)."""

from __future__ import annotations

import decimal
from pathlib import Path

import numpy as np

from eval.trajectory import Trajectory
from hw.errors import ReaderError

__all__ = ["read_tum", "write_tum"]


def write_tum(path: str | Path, traj: Trajectory) -> None:
    """Write a trajectory; without orientations the identity quaternion is written (position-only truth)."""
    q_wxyz = traj.orientations_quat_wxyz
    if q_wxyz is None:
        q_wxyz = np.tile([1.0, 0.0, 0.0, 0.0], (len(traj), 1))
    q_xyzw = np.roll(q_wxyz, -1, axis=1)
    # Seconds with 9 decimals keep the integer nanoseconds exact; %.17g keeps every bit of the positions. A negative
    # stamp is written as its sign and magnitude (-0.5 s is "-0.500000000", not floor division's "-1.500000000").
    t_ns = traj.t_ns.astype(np.int64)
    mag = np.abs(t_ns)
    sec, nsec = mag // 1_000_000_000, mag % 1_000_000_000
    with open(path, "w") as fh:
        for neg, s, ns, p, q in zip(t_ns < 0, sec, nsec, traj.positions_xyz, q_xyzw, strict=True):
            fh.write(f"{'-' if neg else ''}{s}.{ns:09d} " + " ".join(f"{v:.17g}" for v in (*p, *q)) + "\n")


def _stamp_ns(text: str) -> int:
    """A TUM timestamp (seconds: '1403636580.013555527', '-1.5', or NumPy's '1.403636580013555527e+09') as integer
    nanoseconds, exactly: decimal, not float (a float loses the nanoseconds of an epoch stamp)."""
    try:
        d = decimal.Decimal(text)
    except decimal.InvalidOperation:
        raise ValueError(f"timestamp {text!r} is not a number") from None
    if not d.is_finite():
        raise ValueError(f"timestamp {text!r} is not finite")
    # a stamp beyond a few dozen digits cannot be in range: judged before Decimal's context overflows on it (1e999999)
    ns = int((d * 1_000_000_000).to_integral_value(rounding=decimal.ROUND_HALF_EVEN)) if d.adjusted() < 30 else 2**63
    if not -(2**63) <= ns < 2**63:
        raise ValueError(f"timestamp {text!r} is out of the int64 nanosecond range")
    return ns


def read_tum(path: str | Path, name: str = "") -> Trajectory:
    """Read a TUM file (comments with '#'); stamps become integer nanoseconds."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"TUM file not found: {p}")
    t_ns, rows = [], []
    data = p.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise ReaderError(f"{p}:{line}: not a TUM text file (byte {err.start} is not UTF-8)") from None
    for lineno, line in enumerate(text.split("\n"), 1):  # numbered as an editor does (not splitlines)
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise ReaderError(f"{p}:{lineno}: expected 8 columns 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            t = _stamp_ns(parts[0])
        except ValueError as err:
            raise ReaderError(f"{p}:{lineno}: {err}") from None
        try:
            rows.append([float(v) for v in parts[1:]])
        except ValueError as err:
            raise ReaderError(f"{p}:{lineno}: not a number: {err}") from err
        t_ns.append(t)
    if not rows:
        raise ReaderError(f"{p}: no poses")
    a = np.array(rows)
    return Trajectory(np.array(t_ns, dtype=np.int64), a[:, :3], np.roll(a[:, 3:], 1, axis=1), name or p.stem)
