"""The sensor rig: extrinsics and sensor models, with defaults for the thesis rig (Freefly ALTA + VLP-16 Puck LITE
+ VN200 + 720p webcam). Every estimator and the simulator read the same values from here.

Frames (see README): ``body`` is FLU at the IMU, so ``T_body_imu`` is the identity unless the VN200 is mounted
rotated; ``lidar`` is the Velodyne frame (x forward, y left, z up); ``cam`` is OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field, field_validator, model_validator

from hw.config_base import StrictConfig
from hw.records import check_transform

__all__ = ["CameraModel", "ImuNoise", "LidarModel", "RigConfig", "transform_from_xyz_rpy"]


def transform_from_xyz_rpy(xyz_m, rpy_rad) -> np.ndarray:
    """4x4 transform from a translation (m) and roll-pitch-yaw (rad, applied as R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = (float(v) for v in rpy_rad)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    R = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(xyz_m, dtype=float)
    return T


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


class Extrinsic(_Strict):
    """A mounting: translation (m) and roll-pitch-yaw (rad) of the child frame in the parent frame."""

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        return transform_from_xyz_rpy(self.xyz_m, self.rpy_rad)


class ImuNoise(_Strict):
    """Continuous-time IMU noise (VN200 datasheet by default).

    VN200: gyro noise density 0.0035 deg/s/sqrt(Hz), in-run bias stability 10 deg/h; accelerometer noise density
    0.14 mg/sqrt(Hz), bias stability 0.04 mg. The bias random walks are the stabilities spread over a 100 s
    correlation time (sigma_rw = sigma_bias / sqrt(100 s)), a common way to turn a datasheet into a random walk.
    """

    accel_noise_density: float = Field(0.14e-3 * 9.80665, gt=0, description="m/s^2/sqrt(Hz)")
    gyro_noise_density: float = Field(math.radians(0.0035), gt=0, description="rad/s/sqrt(Hz)")
    accel_bias_random_walk: float = Field(0.04e-3 * 9.80665 / 10.0, gt=0, description="m/s^3/sqrt(Hz)")
    gyro_bias_random_walk: float = Field(math.radians(10.0 / 3600.0) / 10.0, gt=0, description="rad/s^2/sqrt(Hz)")
    accel_bias_sigma: float = Field(0.04e-3 * 9.80665 * 5, ge=0, description="turn-on bias sigma, m/s^2")
    gyro_bias_sigma: float = Field(math.radians(10.0 / 3600.0) * 5, ge=0, description="turn-on bias sigma, rad/s")
    rate_hz: float = Field(200.0, gt=0, le=1000.0)


class LidarModel(_Strict):
    """A spinning multi-beam LIDAR (VLP-16 Puck LITE by default)."""

    name: str = "VLP16"
    elevations_deg: tuple[float, ...] = tuple(float(e) for e in range(-15, 16, 2))
    rpm: float = Field(600.0, gt=0)
    azimuth_step_deg: float = Field(0.2, gt=0)
    min_range_m: float = Field(1.0, ge=0)
    max_range_m: float = Field(100.0, gt=0)
    range_noise_m: float = Field(0.03, ge=0, description="1-sigma range noise (datasheet: +/-3 cm typical)")
    dropout_prob: float = Field(0.01, ge=0, le=1)

    @field_validator("elevations_deg")
    @classmethod
    def _sorted(cls, v):
        if list(v) != sorted(v) or len(v) == 0:
            raise ValueError("elevations_deg must be non-empty and sorted from lowest to highest beam")
        return v

    @model_validator(mode="after")
    def _ranges(self):
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        return self

    @property
    def scan_period_s(self) -> float:
        return 60.0 / self.rpm


class CameraModel(_Strict):
    """A pinhole camera with OpenCV distortion (k1, k2, p1, p2, k3); defaults: a 720p webcam, about 70 deg HFOV."""

    width_px: int = Field(1280, gt=0)
    height_px: int = Field(720, gt=0)
    fx: float = Field(914.0, gt=0)
    fy: float = Field(914.0, gt=0)
    cx: float = 640.0
    cy: float = 360.0
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rate_hz: float = Field(30.0, gt=0)

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


class RigConfig(_Strict):
    """Mountings and sensor models of the rig. ``T_body_x`` maps points of sensor frame x into the body frame."""

    gravity_mps2: float = Field(9.80665, gt=9.7, lt=9.9)
    imu: ImuNoise = ImuNoise()
    lidar: LidarModel = LidarModel()
    camera: CameraModel = CameraModel()
    # VLP-16 on a mast 0.15 m above the VN200, axes aligned with the body (thesis rig, measured by hand).
    body_from_lidar: Extrinsic = Extrinsic(xyz_m=(0.0, 0.0, 0.15))
    body_from_imu: Extrinsic = Extrinsic()
    # Webcam 0.10 m ahead of the IMU looking forward: cam z = body x, cam x = -body y, cam y = -body z.
    body_from_cam: Extrinsic = Extrinsic(xyz_m=(0.10, 0.0, 0.05), rpy_rad=(-math.pi / 2, 0.0, -math.pi / 2))
    # GNSS antenna (truth only) 0.2 m above the IMU.
    gnss_lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.2)

    @property
    def T_body_lidar(self) -> np.ndarray:
        return check_transform("rig.T_body_lidar", self.body_from_lidar.matrix())

    @property
    def T_body_imu(self) -> np.ndarray:
        return check_transform("rig.T_body_imu", self.body_from_imu.matrix())

    @property
    def T_body_cam(self) -> np.ndarray:
        return check_transform("rig.T_body_cam", self.body_from_cam.matrix())
