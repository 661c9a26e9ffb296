"""The one configuration tree of the product: every section with defaults for the thesis rig, loadable from YAML,
written into every run folder. One file drives ``saa eval-traj``, ``saa saa-eval`` and ``saa live``.

The rig (gravity, extrinsics, sensor models) is given once, at the top. Sections that need it (``nav``, ``sim``)
take it from there; a section that names a different rig of its own is an error, never silently overridden.

The ``live`` section holds what only the companion-computer mode needs (MAVLink link, live sensor drivers,
supervisor, recording, which pipeline parts run); the live pipeline itself is configured by the same ``nav``,
``perception``, ``tracker`` and ``guidance`` sections the offline commands use, so a flight replayed offline runs
the estimator that flew.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

from hw.camera_live import CameraLiveConfig
from hw.config_base import StrictConfig
from hw.errors import ConfigError
from hw.lidar_udp import LidarUdpConfig
from hw.mavlink import MavlinkConfig
from hw.rig import RigConfig
from hw.vn_serial import VnSerialConfig
from saa_guidance.config import GuidanceConfig
from saa_guidance.frames import HeadingAlignmentConfig
from saa_guidance.supervisor import SupervisorConfig
from saa_nav.config import NavConfig
from saa_perception.config import PerceptionConfig
from saa_perception.tracking.config import VLP16_CONFIRM_M_OF_N, TrackerConfig

__all__ = [
    "LIVE_KEYS", "LiveConfig", "PipelineConfig", "RecordConfig", "SaaConfig", "config_from_mapping", "load_config",
]

_RIG_SECTIONS = ("nav",)


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


class RecordConfig(_Strict):
    """Where and how a live session is recorded (``dir`` None: no recording)."""

    dir: Path | None = None
    storage: Literal["mcap", "sqlite3"] = "mcap"
    durable_every_s: float = Field(1.0, gt=0.0, le=1.0, description="at most this much is lost on a crash")
    camera_jpeg: bool = True


class PipelineConfig(_Strict):
    """Which live pipeline parts run. nav_mode: the localizer mode. perception: the perception chain (detector,
    delayed static map, tracker; saa_perception.pipeline) on every scan."""

    nav_mode: Literal["fused", "lidar_only"] = "fused"
    perception: bool = True
    mission_waypoints_m: list[tuple[float, float, float]] | None = Field(
        None, description="waypoints as offsets east, north, up (the autopilot's local ENU, m) from where the "
        "companion takes control, flown from then; None: hold station there"
    )
    nav_max_age_s: float = Field(0.5, gt=0.0, description="an older navigation estimate is unhealthy")
    nav_frozen_s: float = Field(
        1.0, gt=0.0,
        description="a navigation pose repeated exactly (every element of T_world_body) this long while its stamps "
        "advance is a frozen localizer, unhealthy until the pose moves: a real estimate never repeats to the last bit "
        "(sensor noise), and a frozen one with fresh stamps looked healthy, its position fed to the autopilot",
    )
    nav_max_speed_mps: float = Field(
        30.0, gt=0.0, description="an estimate faster than this (m/s) is unhealthy, whatever the localizer says of it"
    )
    nav_max_distance_m: float = Field(
        50_000.0, gt=0.0,
        description="an estimate farther than this (m) from the localizer's origin is unhealthy: a multirotor "
        "sortie stays within a few km, and a finite but absurd position (1e9 m) was taken as healthy",
    )
    imu_output_hz: float = Field(50.0, gt=0.0, description="IMU-rate states sent back by the localizer")
    max_nav_backlog: int = Field(2, ge=1, description="scans waiting in the localizer before new ones are skipped")
    max_perception_backlog: int = Field(1, ge=1, description="scans waiting in perception before new ones are skipped")
    camera_confirm: bool = Field(
        True,
        description="with a camera (live.camera) and perception on, camera frames go to the perception worker, which "
        "judges each detection against the nearest one (saa_perception.camera_confirm); a confirmed detection "
        "confirms its young track at once (tracker.camera_confirms). Frames must be of rig.camera's calibrated size",
    )
    camera_judge_confirmed: bool = Field(
        False,
        description="camera_confirm: also judge the detections a confirmed or coasting track takes (their verdict "
        "changes nothing in tracking). Off: saa bench live --camera, a drone hovering 8 m ahead judged on every scan, "
        "measured perception CPU p95 1.57-1.66x and scan -> setpoint p95 1.32-1.39x with every detection judged (81-85 "
        "ms), 0.94x and 0.93x (64 ms) with only the young track's 2 of 130 judged",
    )
    max_camera_backlog: int = Field(
        8, ge=1, description="camera frames waiting in perception before new ones are skipped"
    )


class ExternalNavConfig(_Strict):
    """The localizer's estimate sent to the autopilot as MAVLink ODOMETRY (``live.external_nav``), so that its EKF
    holds position without GPS. The autopilot must be set to use it (README, "GPS-denied flight")."""

    enabled: bool = Field(False, description="send ODOMETRY from each healthy localizer state, at most rate_hz")
    rate_hz: float = Field(
        8.0, ge=4.0, le=50.0,
        description="ArduPilot wants 4 Hz or more; a 245-byte ODOMETRY at 8 Hz with 20 Hz setpoints uses about 57 % "
        "of a 57600-baud serial link (checked against the link's baud rate)",
    )


# bytes on the wire (MAVLink 2, unsigned; signing adds 13): ODOMETRY, SET_POSITION_TARGET_LOCAL_NED, HEARTBEAT
_WIRE_BYTES = {"odometry": 245, "setpoint": 65, "heartbeat": 21}
_SIGNATURE_BYTES = 13


class LiveConfig(_Strict):
    """The ``live`` section: the companion-computer mode's I/O and timing (``saa live``). The pipeline it runs is
    configured by the root's ``nav`` / ``perception`` / ``tracker`` / ``guidance`` sections."""

    mavlink: MavlinkConfig = MavlinkConfig()
    supervisor: SupervisorConfig = SupervisorConfig(startup_grace_s=20.0)
    lidar: LidarUdpConfig | None = LidarUdpConfig()
    vn200: VnSerialConfig | None = VnSerialConfig()
    camera: CameraLiveConfig | None = None
    record: RecordConfig = RecordConfig()
    pipeline: PipelineConfig = PipelineConfig()
    alignment: HeadingAlignmentConfig = HeadingAlignmentConfig()
    external_nav: ExternalNavConfig = ExternalNavConfig()
    setpoint_rate_hz: float = Field(20.0, ge=10.0, le=50.0, description="PX4/ArduPilot want >= 10 Hz")
    connect_timeout_s: float = Field(10.0, gt=0.0)
    imu_hold_max_s: float = Field(0.03, ge=0.0, description="longest an IMU sample waits for the LIDAR watermark")

    @model_validator(mode="after")
    def _check(self) -> LiveConfig:
        if self.lidar is None or self.vn200 is None:
            raise ValueError("live mode needs both lidar and vn200 (the localizer fuses them; failsafes watch both)")
        if self.supervisor.allow_arm != self.mavlink.allow_arm:
            raise ValueError("supervisor.allow_arm and mavlink.allow_arm must agree (saa live --allow-arm sets both)")
        url = self.mavlink.url
        if self.external_nav.enabled and (url.startswith("/dev/") or url.startswith("COM")):
            # a serial link has a budget: what the companion sends must leave room (80 % of 8N1's baud / 10)
            sig = _SIGNATURE_BYTES if self.mavlink.signing_key_file is not None else 0
            need = (self.external_nav.rate_hz * (_WIRE_BYTES["odometry"] + sig)
                    + self.setpoint_rate_hz * (_WIRE_BYTES["setpoint"] + sig) + _WIRE_BYTES["heartbeat"] + sig)
            budget = 0.8 * self.mavlink.baud / 10.0
            if need > budget:
                raise ValueError(
                    f"external_nav.rate_hz {self.external_nav.rate_hz:g} with setpoint_rate_hz "
                    f"{self.setpoint_rate_hz:g} sends {need:.0f} bytes/s, over 80 % of the {self.mavlink.baud}-baud "
                    f"serial link ({budget:.0f} bytes/s): lower a rate or raise the baud rate")
        # (with nav_mode lidar_only the IMU is still watched: a silent IMU is a failed sensor all the same)
        return self


# the keys of the live section: at the top level they mark a file in the old live-only layout
LIVE_KEYS = tuple(LiveConfig.model_fields)


class SaaConfig(StrictConfig):
    """Root configuration. Sections: rig (sensors and mountings), nav (localizer), perception (segmentation and
    intruder detection), tracker (intruder tracking), guidance (trajectory and avoidance), live (the
    companion-computer mode's links, drivers, supervisor and recording)."""

    rig: RigConfig = RigConfig()
    nav: NavConfig = NavConfig()
    perception: PerceptionConfig = PerceptionConfig()
    # The live app's tracker confirms as the encounter battery that proved the avoidance does (2 of 15 scans; the
    # validator below fills it into the default and into any tracker section that leaves it out).
    tracker: TrackerConfig = Field(default_factory=dict, validate_default=True)
    guidance: GuidanceConfig = GuidanceConfig()
    live: LiveConfig = LiveConfig()

    @field_validator("tracker", mode="before")
    @classmethod
    def _vlp16_confirmation(cls, v):
        # The default, or a tracker section that leaves the confirmation out: VLP16_CONFIRM_M_OF_N, not 3 of 4.
        if isinstance(v, dict):
            v = {"confirm_m": VLP16_CONFIRM_M_OF_N[0], "confirm_n": VLP16_CONFIRM_M_OF_N[1], **v}
        return v

    @model_validator(mode="before")
    @classmethod
    def _one_rig(cls, data):
        if not isinstance(data, dict):
            return data
        data = dict(data)
        rig = data.get("rig", {})
        try:
            rig_obj = rig if isinstance(rig, RigConfig) else RigConfig.model_validate(rig or {})
        except ValidationError:
            return data  # the rig field's own validation reports it, under "rig."
        for name in _RIG_SECTIONS:
            sec = data.get(name)
            if sec is None:
                data[name] = {"rig": rig_obj}
                continue
            if isinstance(sec, BaseModel):
                if sec.rig != rig_obj:
                    raise ValueError(f"{name}.rig differs from the top-level rig: give the rig once, at the top")
                continue
            if not isinstance(sec, dict):
                continue  # the section's own validation names it: "nav: Input should be a valid dictionary ..."
            sec = dict(sec)
            if "rig" in sec:
                try:
                    sec_rig = RigConfig.model_validate(sec["rig"])
                except ValidationError:
                    continue  # reported by the section's own validation, under "nav.rig."
                if sec_rig != rig_obj:
                    raise ValueError(f"{name}.rig differs from the top-level rig: give the rig once, at the top")
            sec["rig"] = rig_obj
            data[name] = sec
        return data

    @model_validator(mode="after")
    def _live_pipeline(self) -> SaaConfig:
        if not self.live.pipeline.perception and self.guidance.policy != "none":
            raise ValueError(f"guidance.policy {self.guidance.policy!r} avoids intruders: it needs "
                             "live.pipeline.perception (or set guidance.policy none)")
        return self

    def to_yaml(self, section: str | None = None) -> str:
        """The full configuration (every default spelled out) as YAML; ``section``: only that top-level section."""
        import yaml

        data = self.model_dump(mode="json")
        for name in _RIG_SECTIONS:  # the rig is written once, at the top
            data.get(name, {}).pop("rig", None)
        if section is not None:
            if section not in data:
                raise ConfigError(f"no config section {section!r}: the sections are {', '.join(data)}")
            data = {section: data[section]}
        return yaml.safe_dump(data, sort_keys=False)


def _live_only_layout(data: dict, source: str) -> None:
    """Refuse a file in the old live-only layout (live keys at the top level) with one line saying how to convert it.

    (Not loaded with a guessed meaning: the old layout's nav section carried its own rig, which the root config
    gives once at the top, so a silent conversion could change the extrinsics a flight uses.)"""
    top = [k for k in LIVE_KEYS if k in data]
    if not top:
        return
    if "live" in data:
        raise ConfigError(f"{source}: {', '.join(top)} belong in the live section: move them under live:")
    nav = data.get("nav")
    rig_hint = "; move nav.rig to a top-level rig:" if isinstance(nav, dict) and "rig" in nav else ""
    raise ConfigError(f"{source}: a live-only config (the old layout, with {', '.join(top)} at the top level); "
                      f"convert it to the root layout: indent {', '.join(top)} under a new top-level live: "
                      f"(nav, perception, tracker, guidance stay at the top){rig_hint}")


def config_from_mapping(data: dict, source: str) -> SaaConfig:
    """A :class:`SaaConfig` from a YAML mapping; errors are one :class:`ConfigError` line starting with ``source``."""
    from eval.config_files import validation_text

    _live_only_layout(data, source)
    if "encounters" in data:
        # saa-eval's own section may sit in the root file too: checked here, used by saa-eval only
        from eval.encounters import EncounterConfig

        try:
            EncounterConfig.model_validate(data["encounters"] or {})
        except ValidationError as err:
            raise ConfigError(f"{source}: invalid configuration: encounters: {validation_text(err)}") from err
        data = {k: v for k, v in data.items() if k != "encounters"}
    try:
        return SaaConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source}: invalid configuration: {validation_text(err)}") from err


def load_config(path: str | Path | None) -> SaaConfig:
    """Load and validate a YAML config (None = all defaults); errors name the file and the bad fields, on one line."""
    from eval.config_files import read_yaml_mapping

    if path is None:
        return SaaConfig()
    return config_from_mapping(read_yaml_mapping(path, "config"), str(path))
