"""The health flag: ok / degraded / stale / diverged, from the age of the last accepted LIDAR factor, IMU gaps, the
LIDAR-IMU consistency of the accepted scans and plausibility limits on the estimate (speed, biases, position
uncertainty, finiteness)."""

from __future__ import annotations

from collections import deque

import numpy as np

from saa_nav.config import HealthConfig
from saa_nav.states import Health

__all__ = ["HealthMonitor"]


class HealthMonitor:
    """Tracks the events that decide the health flag; ``assess`` gives the flag for a state at ``t_ns``."""

    def __init__(self, cfg: HealthConfig) -> None:
        self.cfg = cfg
        self.last_lidar_ok_ns: int | None = None
        self.last_imu_ns: int | None = None
        self.last_imu_gap_ns: int | None = None
        self.last_scan_degenerate = False
        self.rejected_in_a_row = 0
        self.gate_d2: deque[float] = deque(maxlen=cfg.consistency_scans)

    def lidar_accepted(self, t_ns: int, degenerate: bool, gate_d2: float = 0.0) -> None:
        """An accepted LIDAR factor; gate_d2 = its Mahalanobis^2 against the IMU prediction."""
        self.last_lidar_ok_ns = t_ns
        self.last_scan_degenerate = degenerate
        self.rejected_in_a_row = 0
        self.gate_d2.append(float(gate_d2))

    @property
    def inconsistent(self) -> bool:
        """LIDAR and IMU agree scan by scan, but only just, for a whole window: one of them is wrong."""
        d = self.gate_d2
        return len(d) == d.maxlen and float(np.mean(d)) > self.cfg.max_mean_gate_d2

    def lidar_rejected(self) -> None:
        self.rejected_in_a_row += 1

    def imu(self, t_ns: int, dt_s: float) -> None:
        if dt_s > self.cfg.imu_gap_s:
            self.last_imu_gap_ns = t_ns
        self.last_imu_ns = t_ns

    def reset(self, t_ns: int) -> None:
        """After a (re-)initialisation: the LIDAR just fixed the pose."""
        self.last_lidar_ok_ns = t_ns
        self.rejected_in_a_row = 0
        self.last_scan_degenerate = False
        self.gate_d2.clear()

    def divergence(
        self, v_world_mps: np.ndarray, accel_bias: np.ndarray, gyro_bias: np.ndarray, cov: np.ndarray
    ) -> str:
        """The reason the estimate is implausible, or '' if it is plausible."""
        c = self.cfg
        if not (np.all(np.isfinite(v_world_mps)) and np.all(np.isfinite(cov))):
            return "non-finite estimate"
        speed = float(np.linalg.norm(v_world_mps))
        if speed > c.max_speed_mps:
            return f"speed {speed:.1f} m/s > {c.max_speed_mps}"
        if float(np.max(np.abs(accel_bias))) > c.max_accel_bias_mps2:
            return "accelerometer bias out of range"
        if float(np.max(np.abs(gyro_bias))) > c.max_gyro_bias_radps:
            return "gyro bias out of range"
        pos_std = float(np.sqrt(max(np.max(np.diag(cov)[3:6]), 0.0)))
        if pos_std > c.max_position_std_m:
            return f"position sigma {pos_std:.1f} m > {c.max_position_std_m}"
        if self.rejected_in_a_row >= c.max_rejected_scans:
            return f"{self.rejected_in_a_row} scans in a row disagree with the IMU"
        return ""

    def assess(self, t_ns: int) -> Health:
        """Health of a plausible state at ``t_ns`` (divergence is checked separately)."""
        c = self.cfg
        lidar_age = float("inf") if self.last_lidar_ok_ns is None else (t_ns - self.last_lidar_ok_ns) * 1e-9
        imu_age = float("inf") if self.last_imu_ns is None else (t_ns - self.last_imu_ns) * 1e-9
        if lidar_age > c.stale_after_s or imu_age > c.imu_stale_s:
            return Health.STALE
        gap_recent = self.last_imu_gap_ns is not None and (t_ns - self.last_imu_gap_ns) * 1e-9 < c.degraded_after_s
        if (
            lidar_age > c.degraded_after_s
            or self.last_scan_degenerate
            or self.rejected_in_a_row
            or gap_recent
            or self.inconsistent
        ):
            return Health.DEGRADED
        return Health.OK
