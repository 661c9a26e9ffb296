"""Records that cross from perception to tracking and from tracking to guidance.

All positions are in the ``world`` frame (gravity-aligned ENU, origin at the start) unless the name says ``body``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hw.errors import RecordError

__all__ = ["Detection", "PredictedState", "TrackEstimate"]


def _vec(name: str, v, n: int) -> np.ndarray:
    a = np.array(v, dtype=np.float64)
    if a.shape != (n,):
        raise RecordError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.isfinite(a).all():
        raise RecordError(f"{name}: non-finite value(s)")
    a.flags.writeable = False
    return a


def _t_ns(name: str, t) -> int:
    if isinstance(t, bool) or not isinstance(t, int | np.integer):
        raise RecordError(f"{name} must be integer ns, got {type(t).__name__}")
    return int(t)


def _cov(name: str, c, n: int) -> np.ndarray:
    a = np.array(c, dtype=np.float64)
    if a.shape != (n, n):
        raise RecordError(f"{name}: expected shape ({n}, {n}), got {a.shape}")
    if not np.isfinite(a).all():
        raise RecordError(f"{name}: non-finite value(s)")
    # np.allclose(a, a.T, rtol=1e-6, atol=1e-12) written out: through np.allclose / np.all this check took ~100 us a
    # record, 12 % of the encounter battery's CPU (every track output carries a covariance per prediction); ~45 us now.
    if (np.abs(a - a.T) > 1e-12 + 1e-6 * np.abs(a.T)).any():
        raise RecordError(f"{name}: not symmetric")
    if (np.linalg.eigvalsh(0.5 * (a + a.T)) < -1e-9).any():
        raise RecordError(f"{name}: not positive semi-definite")
    a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class Detection:
    """One intruder detection from one LIDAR scan (or camera-confirmed cluster).

    position_world_m / cov_world_m2: cluster centre and its covariance in world (ownship pose uncertainty included).
    position_body_m: the same centre in the ownship body frame (FLU).
    extent_m: axis-aligned size of the cluster in world (x, y, z).
    camera_confirmed / camera_score: set by :mod:`saa_perception.camera_confirm` (score: the CIELAB contrast of the
    compact blob found in the detection's image box, 0 when none; NaN when no camera frame judged it).
    """

    t_ns: int
    position_world_m: np.ndarray
    cov_world_m2: np.ndarray
    position_body_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    extent_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    n_points: int = 0
    range_m: float = float("nan")
    camera_confirmed: bool = False
    source: str = "lidar"
    camera_score: float = float("nan")

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", _t_ns("Detection.t_ns", self.t_ns))
        object.__setattr__(self, "position_world_m", _vec("Detection.position_world_m", self.position_world_m, 3))
        object.__setattr__(self, "cov_world_m2", _cov("Detection.cov_world_m2", self.cov_world_m2, 3))
        object.__setattr__(self, "position_body_m", _vec("Detection.position_body_m", self.position_body_m, 3))
        object.__setattr__(self, "extent_m", _vec("Detection.extent_m", self.extent_m, 3))
        # camera_confirmed="no" was truthy: a camera-confirmed detection, which confirms its track at once
        if not isinstance(self.camera_confirmed, bool | np.bool_):
            raise RecordError(f"Detection.camera_confirmed: expected a bool, got {type(self.camera_confirmed).__name__}")
        object.__setattr__(self, "camera_confirmed", bool(self.camera_confirmed))
        if isinstance(self.n_points, bool) or not isinstance(self.n_points, int | np.integer) or self.n_points < 0:
            raise RecordError(f"Detection.n_points: expected a point count (integer >= 0), got {self.n_points!r}")
        object.__setattr__(self, "n_points", int(self.n_points))
        for name in ("range_m", "camera_score"):  # NaN: not known
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
                raise RecordError(f"Detection.{name}: expected a number (NaN: unknown), got {v!r}")
            object.__setattr__(self, name, float(v))


@dataclass(frozen=True, slots=True)
class PredictedState:
    """The intruder's predicted position ``dt_s`` (>= 0) after the track time, with its covariance (world, m / m^2)."""

    dt_s: float
    position_m: np.ndarray
    cov_pos_m2: np.ndarray
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        dt = float(self.dt_s)
        if not (np.isfinite(dt) and dt >= 0.0):  # NaN passed the sort check of TrackEstimate.predictions
            raise RecordError(f"PredictedState.dt_s: must be a finite time >= 0 s after the track's, got {self.dt_s}")
        object.__setattr__(self, "dt_s", dt)
        object.__setattr__(self, "position_m", _vec("PredictedState.position_m", self.position_m, 3))
        object.__setattr__(self, "cov_pos_m2", _cov("PredictedState.cov_pos_m2", self.cov_pos_m2, 3))
        object.__setattr__(self, "velocity_mps", _vec("PredictedState.velocity_mps", self.velocity_mps, 3))


@dataclass(frozen=True, slots=True)
class TrackEstimate:
    """What the tracker hands to guidance for one intruder at time ``t_ns``.

    position_m, velocity_mps, acceleration_mps2: filtered (latest) world-frame state.
    cov_pv: (6, 6) covariance of [position, velocity].
    predictions: predicted states at the configured horizons (0.5, 1, 2, 3 s by default) and along a sampled path,
    sorted by ``dt_s``.
    status: "tentative", "confirmed" or "coasting".
    """

    track_id: int
    t_ns: int
    position_m: np.ndarray
    velocity_mps: np.ndarray
    cov_pv: np.ndarray
    acceleration_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))
    predictions: tuple[PredictedState, ...] = ()
    status: str = "tentative"
    t_last_detection_ns: int = 0

    def __post_init__(self) -> None:
        # int() truncated a float stamp silently (1.7 -> 1) and failed on NaN with Python's own message
        object.__setattr__(self, "t_ns", _t_ns("TrackEstimate.t_ns", self.t_ns))
        object.__setattr__(
            self, "t_last_detection_ns", _t_ns("TrackEstimate.t_last_detection_ns", self.t_last_detection_ns)
        )
        object.__setattr__(self, "position_m", _vec("TrackEstimate.position_m", self.position_m, 3))
        object.__setattr__(self, "velocity_mps", _vec("TrackEstimate.velocity_mps", self.velocity_mps, 3))
        object.__setattr__(self, "acceleration_mps2", _vec("TrackEstimate.acceleration_mps2", self.acceleration_mps2, 3))
        object.__setattr__(self, "cov_pv", _cov("TrackEstimate.cov_pv", self.cov_pv, 6))
        if self.status not in ("tentative", "confirmed", "coasting"):
            raise RecordError(f"TrackEstimate.status: unknown status {self.status!r}")
        for k, p in enumerate(self.predictions):
            if not isinstance(p, PredictedState):
                raise RecordError(f"TrackEstimate.predictions[{k}]: expected a PredictedState, got {type(p).__name__}")
        dts = [p.dt_s for p in self.predictions]
        if dts != sorted(dts):
            raise RecordError("TrackEstimate.predictions: not sorted by dt_s")
        object.__setattr__(self, "predictions", tuple(self.predictions))

    @property
    def confirmed(self) -> bool:
        return self.status in ("confirmed", "coasting")

    def predict_position(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and covariance at ``dt_s`` (s, finite, >= 0) ahead, interpolated linearly between the sampled
        predictions."""
        # NaN gave NaN positions; a negative dt_s was clipped to the track time (the present position, not the past)
        if isinstance(dt_s, bool) or not isinstance(dt_s, int | float | np.integer | np.floating) or not (
            math.isfinite(dt_s) and dt_s >= 0.0
        ):
            raise RecordError(f"TrackEstimate.predict_position: dt_s must be a finite time >= 0 s ahead, got {dt_s!r}")
        if not self.predictions:
            cov = self.cov_pv[:3, :3] + (dt_s**2) * self.cov_pv[3:, 3:]
            return self.position_m + dt_s * self.velocity_mps, cov
        dts = np.array([0.0] + [p.dt_s for p in self.predictions])
        pos = np.vstack([self.position_m] + [p.position_m for p in self.predictions])
        covs = np.stack([self.cov_pv[:3, :3]] + [p.cov_pos_m2 for p in self.predictions])
        d = float(np.clip(dt_s, 0.0, dts[-1]))
        i = int(np.clip(np.searchsorted(dts, d, side="right") - 1, 0, len(dts) - 2))
        w = (d - dts[i]) / max(dts[i + 1] - dts[i], 1e-12)
        p = (1 - w) * pos[i] + w * pos[i + 1]
        c = (1 - w) * covs[i] + w * covs[i + 1]
        if dt_s > dts[-1]:  # beyond the sampled path: continue at the last predicted velocity
            extra = dt_s - dts[-1]
            p = p + extra * self.predictions[-1].velocity_mps
            c = c + (extra**2) * self.cov_pv[3:, 3:]
        return p, c
