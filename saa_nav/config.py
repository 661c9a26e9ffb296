"""Configuration of the localizer: one validated pydantic tree, defaults for the thesis rig (VN200 + VLP-16).

Sensor noise, gravity and extrinsics come from :class:`hw.rig.RigConfig` (the one place every estimator and the
simulator read them from). Recordings with their own calibration (KITTI) override the extrinsics with
:meth:`NavConfig.with_extrinsics`.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from hw.config_base import StrictConfig
from hw.errors import ConfigError
from hw.records import check_transform
from hw.rig import RigConfig

__all__ = [
    "HealthConfig",
    "InitConfig",
    "KissSettings",
    "LidarNoiseConfig",
    "NavConfig",
    "SmootherConfig",
]

Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


class KissSettings(_Strict):
    """KISS-ICP front-end settings (same meaning as KISS-ICP's own config; used by both modes)."""

    voxel_size_m: float = Field(1.0, gt=0, description="map voxel; source is 1.5x, map input 0.5x this")
    max_range_m: float = Field(100.0, gt=0)
    min_range_m: float = Field(1.0, ge=0, description="drops returns from the airframe itself")
    deskew: bool = True
    max_points_per_voxel: int = Field(20, gt=0)
    initial_threshold_m: float = Field(2.0, gt=0)
    min_motion_th_m: float = Field(0.1, gt=0)
    max_num_iterations: int = Field(500, gt=0)
    convergence_criterion: float = Field(1e-4, gt=0)
    max_num_threads: int = Field(0, ge=0, description="0 = all cores (TBB; fixed once per process)")
    # Fused mode only. KISS-ICP's adaptive threshold learns from the deviation of its constant-velocity guess; an
    # IMU guess deviates less than its min_motion_th, so it would stay at initial_threshold (slow, loose). The fused
    # front end uses sigma = clip(pos_std + rot_std * guided_lever_m, guided_min_threshold_m, initial_threshold_m)
    # from the IMU prediction's covariance instead.
    guided_min_threshold_m: float = Field(0.3, gt=0)
    guided_lever_m: float = Field(20.0, gt=0, description="typical range at which a rotation error is felt")
    # Fused mode only, when the IMU guess is confident (threshold at guided_min_threshold_m, no widening): the guess
    # is within a few cm, so ICP only polishes it and the IMU carries the motion between scans. Such a scan is
    # registered with a sparser source (voxel guided_source_voxel_factor x voxel_size_m instead of KISS-ICP's 1.5x)
    # and to a 1 mm / 1 mrad step (KISS-ICP: 0.1 mm), both far below the LIDAR factor's 5 cm sigma (bench nav on a
    # 120 s flight: same ATE at about half the ICP time). Re-acquisition (blackout, re-initialisation, uncertain
    # guess) uses KISS-ICP's own settings. Capping the iteration count instead was rejected: a capped ICP stops
    # short of the map and biases every LIDAR factor toward the IMU guess (after an IMU fault the error grew).
    guided_convergence_criterion: float = Field(1e-3, gt=0)
    guided_source_voxel_factor: float = Field(3.0, ge=1.5, description="source voxel / map voxel, confident guess")
    # Fused mode only. KISS-ICP bounds its map by distance (max_range_m around the sensor), which bounds memory only
    # while the poses are right: an estimate drifting along a featureless street lays the same facades into new
    # voxels scan after scan (seed-11 city flight: 1.2 M points against 0.15-0.23 M with the true poses, and +105 MB
    # of resident memory over 30 minutes). The fused map is therefore also bounded by a point count: when it would
    # exceed map_max_points it is trimmed to the map_trim_fraction share of it nearest to the sensor (the part the
    # next scans register against; a smeared map's near part is also the recent, self-consistent one). Same 30-minute
    # flight (peak RSS growth over the first minute's): 500k points +55 MB, 350k points +40 MB. The 120 s seed-3
    # flight's map peaks just above 280k (2 trims at 350k, ATE 0.548 m against 0.556 m unbounded).
    map_max_points: int | None = Field(
        350_000, gt=0, description="fused map point budget (1.5-2x a city map at 100 m; None: distance bound only)"
    )
    map_trim_fraction: float = Field(0.6, gt=0, lt=0.8, description="share of map_max_points kept by a trim")

    @model_validator(mode="after")
    def _ranges(self):
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m ({self.min_range_m}) must be below max_range_m ({self.max_range_m})")
        return self


class LidarNoiseConfig(_Strict):
    """How the registration quality becomes the LIDAR factor's covariance.

    The factor is a prior on the absolute body pose from the scan-to-map registration (LIO-SAM style). The normal
    matrix ``H = J^T J / N`` of the point-to-plane matches is made unit-consistent by measuring rotation at the lever
    ``L = sigma_trans_m / sigma_rot_rad`` (so ``L * dtheta`` is metres). Along each eigenvector of the scaled ``H``
    the 1-sigma is ``sigma_trans_m * sqrt((1/3) / lambda) * max(1, residual / residual_ref_m)`` (1/3 is the
    eigenvalue of a scene with normals in every direction); a direction whose eigenvalue falls below
    ``degeneracy_ratio / 3`` gets ``degenerate_sigma_m``, so that the IMU carries it.
    """

    sigma_trans_m: float = Field(0.05, gt=0)
    sigma_rot_rad: float = Field(math.radians(0.3), gt=0)
    residual_ref_m: float = Field(0.10, gt=0, description="point-to-plane RMS considered nominal")
    degeneracy_ratio: float = Field(0.05, gt=0, lt=1, description="eigenvalue relative to a full box")
    degenerate_sigma_m: float = Field(100.0, gt=0, description="sigma of a degenerate direction (scaled units)")
    feature_voxel_m: float = Field(2.0, gt=0, description="voxel of the planar features used for the quality")
    feature_levels: int = Field(
        3,
        ge=1,
        description="voxel sizes feature_voxel_m * 2**k (k < feature_levels) tried in turn while there are too few "
        "planar matches (far facades: no fine voxel spans two beams)",
    )
    min_matches: int = Field(30, gt=0, description="fewer planar matches than this: no LIDAR factor")
    gate_chi2: float = Field(40.0, gt=0, description="Mahalanobis^2 (6 dof) of ICP vs IMU prediction to accept")
    # Extra variance on roll and pitch (body x, y rotations) of the LIDAR factor: the map's tilt drifts slowly
    # (VLP-16 z / pitch drift), while the IMU observes the tilt through gravity; a tight LIDAR tilt would lock the
    # attitude to the drifting map and leak gravity into horizontal acceleration. 0 disables it.
    tilt_sigma_rad: float = Field(0.0175, ge=0)

    @property
    def lever_m(self) -> float:
        return self.sigma_trans_m / self.sigma_rot_rad


class SmootherConfig(_Strict):
    """The fixed-lag smoother (ISAM2 inside)."""

    lag_s: float = Field(3.0, gt=0)
    relinearize_threshold: float = Field(0.1, gt=0)
    relinearize_skip: int = Field(1, gt=0)
    max_keyframe_interval_s: float = Field(0.5, gt=0, description="IMU-only states are added this often without LIDAR")
    factorization: Literal["QR", "CHOLESKY"] = Field(
        "QR",
        description="ISAM2's elimination. Cholesky squares the condition number: the bias random walk over one scan "
        "(information ~1e11) beside a re-initialisation's loose pose prior (~1e1) made it report an indeterminate "
        "system on a well-posed graph, and every restart failed again (a re-initialisation cascade)",
    )


class InitConfig(_Strict):
    """Initialisation: static window (roll/pitch from gravity, gyro bias) or in motion (velocity from LIDAR)."""

    static_window_s: float = Field(0.5, gt=0, description="IMU needed before the first scan for a static start")
    static_gyro_std_radps: float = Field(0.01, gt=0)
    static_accel_std_mps2: float = Field(0.05, gt=0)
    static_gyro_mean_radps: float = Field(0.02, gt=0, description="larger mean rate is motion, not bias")
    motion_scans: int = Field(3, ge=2, description="LIDAR odometry steps used for the in-motion velocity")
    gravity_scans: int = Field(
        20,
        ge=0,
        description="first in-motion start: LIDAR odometry steps (with the IMU) over which gravity is estimated and "
        "the world re-levelled (0: trust the accelerometer's mean, which includes the motion's own acceleration)",
    )
    gravity_tolerance: float = Field(
        0.05, gt=0, lt=1, description="the estimated gravity's magnitude must be within this fraction of g"
    )
    sigma_rollpitch_static_rad: float = Field(math.radians(0.5), gt=0)
    sigma_rollpitch_motion_rad: float = Field(math.radians(3.0), gt=0)
    sigma_yaw_rad: float = Field(1e-3, gt=0, description="yaw 0 defines the world heading: held tight")
    sigma_position_m: float = Field(1e-3, gt=0)
    sigma_velocity_static_mps: float = Field(0.05, gt=0)
    sigma_velocity_motion_mps: float = Field(0.5, gt=0)


class HealthConfig(_Strict):
    """Thresholds of the health flag (ok / degraded / stale / diverged)."""

    degraded_after_s: float = Field(0.35, gt=0, description="no accepted LIDAR factor for this long: degraded")
    stale_after_s: float = Field(1.0, gt=0, description="no accepted LIDAR factor for this long: stale")
    imu_gap_s: float = Field(0.05, gt=0, description="an IMU gap longer than this is counted and degrades")
    imu_stale_s: float = Field(0.5, gt=0, description="no IMU for this long: stale")
    max_speed_mps: float = Field(40.0, gt=0, description="faster than this is divergence (an ALTA does < 20)")
    max_accel_bias_mps2: float = Field(1.0, gt=0)
    max_gyro_bias_radps: float = Field(0.2, gt=0)
    max_position_std_m: float = Field(50.0, gt=0)
    max_rejected_scans: int = Field(5, gt=0, description="consecutive gated-out scans before re-initialising")
    consistency_scans: int = Field(20, gt=0, description="accepted scans over which the gate's distance is averaged")
    max_mean_gate_d2: float = Field(
        10.0,
        gt=0,
        description="mean Mahalanobis^2 (6 dof) of accepted scans against the IMU prediction above which the "
        "estimate is degraded: accepted one by one, yet persistently at the edge of the gate (simulated city "
        "flight: mean 1.0, 2 s mean at most 3.1; KITTI's interpolated IMU dropouts: 16-29 for 8 s with the tilt "
        "5 deg wrong)",
    )

    @model_validator(mode="after")
    def _order(self):
        if self.degraded_after_s >= self.stale_after_s:
            raise ValueError("degraded_after_s must be below stale_after_s")
        return self


class NavConfig(_Strict):
    """Everything the :class:`saa_nav.Localizer` needs.

    rig: gravity, VN200 noise (``rig.imu``) and the default extrinsics.
    T_body_lidar / T_body_imu: optional 4x4 overrides (row-major nested tuples) of the rig's extrinsics, e.g.
    KITTI's calibration; use :meth:`with_extrinsics` to set them from numpy arrays.
    imu_output_every: emit an IMU-rate state every n-th IMU sample (1 = every sample).
    """

    rig: RigConfig = RigConfig()
    T_body_lidar: Matrix4 | None = None
    T_body_imu: Matrix4 | None = None
    kiss: KissSettings = KissSettings()
    lidar_noise: LidarNoiseConfig = LidarNoiseConfig()
    smoother: SmootherConfig = SmootherConfig()
    init: InitConfig = InitConfig()
    health: HealthConfig = HealthConfig()
    imu_output_every: int = Field(1, gt=0)
    integration_sigma: float = Field(1e-4, gt=0, description="GTSAM integration covariance sqrt (m/s^2 s)")

    @model_validator(mode="after")
    def _check_extrinsics(self):
        for name in ("T_body_lidar", "T_body_imu"):
            value = getattr(self, name)
            if value is not None:
                try:
                    check_transform(f"NavConfig.{name}", np.asarray(value, dtype=float))
                except Exception as err:  # RecordError -> a config error naming the field
                    raise ValueError(str(err)) from err
        return self

    def body_from_lidar(self) -> np.ndarray:
        """T_body_lidar (4x4): the override if set, else the rig's."""
        if self.T_body_lidar is not None:
            return np.array(self.T_body_lidar, dtype=float)
        return np.array(self.rig.T_body_lidar)

    def body_from_imu(self) -> np.ndarray:
        """T_body_imu (4x4): the override if set, else the rig's."""
        if self.T_body_imu is not None:
            return np.array(self.T_body_imu, dtype=float)
        return np.array(self.rig.T_body_imu)

    def with_extrinsics(self, T_body_lidar=None, T_body_imu=None) -> NavConfig:
        """A copy with the given 4x4 extrinsics (numpy or nested lists); ``None`` keeps the current one."""
        update = {}
        for name, value in (("T_body_lidar", T_body_lidar), ("T_body_imu", T_body_imu)):
            if value is None:
                continue
            try:
                arr = check_transform(f"NavConfig.{name}", np.asarray(value, dtype=float))
            except Exception as err:
                raise ConfigError(str(err)) from err
            update[name] = tuple(tuple(float(v) for v in row) for row in arr)
        # Values were validated just above; model_copy keeps the frozen model otherwise identical.
        return self.model_copy(update=update)

    @classmethod
    def from_yaml_dict(cls, data: dict) -> NavConfig:
        """Validate a mapping (e.g. loaded from YAML); raise :class:`hw.errors.ConfigError` naming the bad fields."""
        from pydantic import ValidationError

        try:
            return cls.model_validate(data or {})
        except ValidationError as err:
            raise ConfigError(f"invalid nav config: {err}") from err
