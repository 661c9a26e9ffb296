"""Outputs of the localizer: per-scan smoothed states, IMU-rate propagated states, and a whole run's result.

Frames and conventions: ``T_world_body`` maps body points into the gravity-aligned world frame (ENU axes, heading
and origin fixed by the body at initialisation, since nothing observes absolute yaw without GNSS or a compass).
Covariances are 9x9 over ``[rotation (body, rad), position (world, m), velocity (world, m/s)]``; the rotation block
is GTSAM's right perturbation ``R_true = R_est Exp(dtheta)``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from hw.errors import SaaError

__all__ = ["Health", "LocalizationResult", "NavError", "NavStateEstimate"]


class NavError(SaaError):
    """The localizer was driven wrongly (e.g. records from two clocks) or cannot continue."""


class Health(enum.Enum):
    """How far the estimate can be trusted right now.

    ok: LIDAR and IMU both contribute. degraded: LIDAR recently missing, rejected or degenerate, or an IMU gap.
    stale: no accepted LIDAR for longer than ``health.stale_after_s`` (IMU dead reckoning) or no IMU.
    diverged: the estimate is implausible; the localizer re-initialises (keeping the world frame).
    initializing: (re-)initialising: the pose comes from LIDAR odometry alone and has no covariance yet.
    """

    OK = "ok"
    DEGRADED = "degraded"
    STALE = "stale"
    DIVERGED = "diverged"
    INITIALIZING = "initializing"


@dataclass(frozen=True, slots=True)
class NavStateEstimate:
    """One navigation state.

    t_ns: time of the state (for per-scan states: the scan END, KISS-ICP's convention).
    T_world_body: 4x4. v_world_mps: (3,). covariance: 9x9 (see module docstring), or ``None`` in LIDAR-only mode and
    for ``initializing`` and ``diverged`` states (pose from LIDAR odometry or the IMU prediction alone).
    kind: "scan" (smoothed at a scan), "imu" (IMU-rate propagation) or "keyframe" (IMU-only smoother state).
    """

    t_ns: int
    T_world_body: np.ndarray
    v_world_mps: np.ndarray
    covariance: np.ndarray | None
    health: Health
    kind: str = "scan"
    accel_bias_mps2: np.ndarray | None = None
    gyro_bias_radps: np.ndarray | None = None

    @property
    def position_m(self) -> np.ndarray:
        return self.T_world_body[:3, 3]

    @property
    def position_std_m(self) -> np.ndarray | None:
        if self.covariance is None:
            return None
        return np.sqrt(np.clip(np.diag(self.covariance)[3:6], 0.0, None))


@dataclass
class LocalizationResult:
    """A whole run: per-scan states, IMU-rate states, IMU-only keyframe states (LIDAR outages), counters.

    Per-scan states are the smoother's estimate of the newest state when its scan was processed (causal, what
    guidance receives); the smoother keeps refining states inside its lag afterwards, but those refinements are not
    written back here.
    """

    mode: str
    scan_states: list[NavStateEstimate] = field(default_factory=list)
    imu_states: list[NavStateEstimate] = field(default_factory=list)
    keyframe_states: list[NavStateEstimate] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    reinitializations: int = 0

    def states(self, kind: str = "scan") -> list[NavStateEstimate]:
        """The states of one kind: "scan", "imu" or "keyframe"."""
        # Any other kind used to give the IMU-rate states silently (a typo, or "keyframe", read the wrong list).
        lists = {"scan": self.scan_states, "imu": self.imu_states, "keyframe": self.keyframe_states}
        if kind not in lists:
            raise ValueError(f"LocalizationResult: kind must be one of {', '.join(lists)}, got {kind!r}")
        return lists[kind]

    def positions_m(self, kind: str = "scan") -> np.ndarray:
        """(N, 3) positions (m, world) of the per-scan (``kind="scan"``), IMU-rate (``"imu"``) or IMU-only keyframe
        (``"keyframe"``) states."""
        return np.array([s.position_m for s in self.states(kind)]).reshape(-1, 3)

    def times_ns(self, kind: str = "scan") -> np.ndarray:
        """(N,) int64 times (ns) of the states of ``kind`` (as :meth:`positions_m`)."""
        return np.array([s.t_ns for s in self.states(kind)], dtype=np.int64)
