"""Typed configuration of a simulated flight (pydantic, ``extra="forbid"``, validated on construction)."""

from __future__ import annotations

from pydantic import Field, FiniteFloat, model_validator

from hw.config_base import StrictConfig
from hw.rig import CameraModel, RigConfig

__all__ = ["CityConfig", "FlightConfig", "GnssConfig", "IntruderConfig", "StressConfig", "sim_rig"]


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


def sim_rig() -> RigConfig:
    """The thesis rig with the camera rendered at half resolution and 5 Hz (640x360, same field of view).

    Everything else (IMU noise, LIDAR model, extrinsics, gravity) is the rig's default, i.e. what the localizer uses.
    """
    base = RigConfig()
    cam = base.camera
    s = 0.5
    half = CameraModel(
        width_px=int(cam.width_px * s),
        height_px=int(cam.height_px * s),
        fx=cam.fx * s,
        fy=cam.fy * s,
        cx=cam.cx * s,
        cy=cam.cy * s,
        dist=cam.dist,
        rate_hz=5.0,
    )
    return base.model_copy(update={"camera": half})


class StressConfig(_Strict):
    """Optional stress segments. Times are seconds after the start of the flight."""

    spins: bool = False
    spin_start_s: float = Field(20.0, ge=0)
    spin_rate_dps: float = Field(200.0, gt=0, le=720.0, description="yaw rate during the spins, deg/s")
    spin_turns: float = Field(2.0, gt=0, description="number of full turns")
    blackout: bool = False
    blackout_start_s: float = Field(30.0, ge=0)
    blackout_duration_s: float = Field(2.0, gt=0)
    feature_poor: bool = False
    feature_poor_start_s: float = Field(
        40.0, ge=0, description="the ownship is 80 m out over the field from about here (+-2 s; the exact window, "
        "from leaving to re-entering the 80 m band, is in FlightPlan.segments['feature_poor'])"
    )
    feature_poor_duration_s: float = Field(10.0, gt=0, description="out-and-back time beyond the 80 m band")
    feature_poor_altitude_m: float = Field(22.0, ge=5, le=60, description="height above the field")


class CityConfig(_Strict):
    """The procedural city: a grid of blocks separated by streets, an open field to the south."""

    blocks_x: int = Field(8, ge=2, le=40)
    blocks_y: int = Field(8, ge=2, le=40)
    block_size_m: float = Field(60.0, ge=20)
    street_width_m: float = Field(24.0, ge=12)
    building_height_m: tuple[float, float] = (6.0, 45.0)
    park_fraction: float = Field(0.12, ge=0, le=1, description="share of blocks that are parks (trees only)")
    pole_spacing_m: float = Field(30.0, gt=5)
    tree_spacing_m: float = Field(22.0, gt=5)


class IntruderConfig(_Strict):
    """The intruder drone (DJI Phantom 4 size) flying the ownship's route shifted in time and offset sideways."""

    span_m: float = Field(0.35, gt=0)
    height_m: float = Field(0.09, gt=0)
    max_time_shift_s: float = Field(8.0, gt=0, description="how far ahead/behind on the route it wanders")
    min_miss_m: float = Field(2.0, ge=0.5, description="lower bound of its lateral/vertical offset from the route")
    max_offset_m: float = Field(5.0, gt=0)
    truth_rate_hz: float = Field(100.0, gt=0)
    hover_at_lidar_m: tuple[FiniteFloat, FiniteFloat, FiniteFloat] | None = Field(
        None,
        description="instead of flying the route: hover still at this position in the LIDAR frame at t = 0, m "
        "(benchmarks: an intruder the detector sees on every sweep of a static hover)",
    )

    @model_validator(mode="after")
    def _offsets(self):
        if self.max_offset_m <= self.min_miss_m:
            raise ValueError("intruder max_offset_m must exceed min_miss_m")
        return self


class GnssConfig(_Strict):
    """GNSS truth stream: WGS-84 around ``origin`` (the world origin = body position at t = 0)."""

    rate_hz: float = Field(5.0, gt=0, le=50)
    # Default origin: an open area north of Stuttgart, Germany (ellipsoidal height incl. ~48 m geoid undulation).
    origin_lat_deg: float = Field(48.8350, ge=-90, le=90)
    origin_lon_deg: float = Field(9.1550, ge=-180, le=180)
    origin_alt_m: float = Field(330.0)
    sigma_horizontal_m: float = Field(1.0, ge=0)
    sigma_vertical_m: float = Field(1.5, ge=0)


class FlightConfig(_Strict):
    """A simulated hexacopter flight over a generated city.

    The world frame is ENU with its origin at the body (IMU) position at t = 0 (the start of the hover); the ground of
    the city is therefore at ``z = -start_altitude_m``. ``start_time_ns`` is the stamp of t = 0.
    """

    seed: int = Field(0, ge=0, description="numpy seeds are non-negative")
    duration_s: float = Field(60.0, gt=0, le=7200)
    start_time_ns: int = Field(1_767_225_600_000_000_000, ge=0, description="2026-01-01T00:00:00Z by default")
    intruder: bool = True
    camera: bool = False
    lidar: bool = Field(True, description="simulate LIDAR sweeps (off: IMU/GNSS/truth only, for inertial studies)")
    imu_rate_hz: float = Field(200.0, gt=0, le=800, description="overrides rig.imu.rate_hz")
    truth_rate_hz: float = Field(100.0, gt=0, le=1000)
    hover_s: float = Field(2.0, ge=0, description="static hover at the start (IMU initialisation window)")
    start_altitude_m: float = Field(10.0, ge=5, le=60)
    altitude_range_m: tuple[float, float] = (8.0, 30.0)
    speed_range_mps: tuple[float, float] = (3.0, 8.0)
    corner_speed_mps: float = Field(2.0, ge=0.5)
    max_accel_mps2: float = Field(1.5, gt=0, le=5)
    max_yaw_rate_dps: float = Field(80.0, gt=0, le=90, description="yaw rate limit outside spins")
    imu_noise: bool = True
    lidar_noise: bool = True
    stress: StressConfig = StressConfig()
    city: CityConfig = CityConfig()
    intruder_cfg: IntruderConfig = IntruderConfig()
    gnss: GnssConfig = GnssConfig()
    rig: RigConfig = Field(default_factory=sim_rig)

    @model_validator(mode="after")
    def _check(self):
        lo, hi = self.altitude_range_m
        if not 5.0 <= lo < hi <= 60.0:
            raise ValueError(f"altitude_range_m must satisfy 5 <= low < high <= 60, got {self.altitude_range_m}")
        vlo, vhi = self.speed_range_mps
        if not 0.5 <= vlo <= vhi <= 8.0:
            raise ValueError(f"speed_range_mps must satisfy 0.5 <= low <= high <= 8, got {self.speed_range_mps}")
        if self.corner_speed_mps > vlo:
            raise ValueError("corner_speed_mps must not exceed the lower cruise speed")
        if self.rig.body_from_imu.xyz_m != (0.0, 0.0, 0.0):
            raise ValueError("the body frame is at the IMU: rig.body_from_imu must have zero translation")
        return self
