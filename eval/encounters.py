"""Closed-loop encounter battery: the ownship flies a waypoint mission through an intruder encounter under each guidance
policy (none, potential field, predictive), sensing the intruder through the VLP-16 detection model and a tracker
(or, ``EncounterConfig.sensing="lidar"``, the full simulation: each sweep ray-cast, the perception chain on the points),
and answering its setpoints like an ArduCopter in GUIDED (``eval.autopilot_model``, fitted to the ArduCopter SITL
recording: lag, acceleration and jerk limits, the 3 s GUID_TIMEOUT).

Per encounter and policy: minimum 3-D separation, NMAC and loss of well clear, maximum cross-track deviation from the
nominal path, extra path length, time to return within 0.5 m of the path (the longest excursion beyond 0.5 m,
excursions less than ``return_settle_s`` apart counting as one; ``returned`` False when the ownship is still beyond
it at the end, and the p95 then counts that encounter as never returned), peak jerk.

Latency. The simulated sensing-to-actuation latency is GuidanceConfig.latency_s (0.5 s): a scan's tracker output
reaches guidance ``sensing_delay_s`` (0.2 s) after the scan, the setpoint reaches the autopilot ``actuation_delay_s``
later (by default the rest, 0.25 s) and the autopilot model adds its own fitted 0.05 s transport delay before the
vehicle responds. (Until session 3 the setpoint went straight to the autopilot: 0.25 s in all.) Aggregates (see
:func:`aggregate`): rates, risk ratios (equipped / unequipped), split by closing speed, and the kinematic feasibility
envelope (issue 7):

    feasible  <=>  R_det >= v_c t_latency + v_c^2 / (2 a_max) + NMAC_h

with R_det the range at which the intruder first becomes detectable and v_c the closing speed (minus the range rate)
at that moment. "Detectable" is a property of the sensor geometry, not of the run's random draws: the detection
model's expected number of returns from the target at the true relative position (nominal attitude, mid azimuth phase)
reaches its ``min_points`` on ``detect_run_scans`` consecutive scans (a tracker needs a few scans to confirm), taken
along the unequipped flight (before any reaction all policies fly the same path).

Every encounter stays in the unequipped and potential-field statistics; the envelope only splits them.

Two diagnoses of the predictive policy's NMACs are reported beside the envelope, never instead of it: "hindsight"
(could some candidate of one of the policy's own probes have cleared the true intruder path) and, inside the envelope,
:func:`resolvable_margin` (could any constant setpoint, commanded from the first detectable scan with perfect
knowledge of the intruder's path, have cleared it on this vehicle at all).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from hw.config_base import StrictConfig
from hw.errors import ConfigError, ReaderError
from saa_guidance.config import GuidanceConfig
from saa_guidance.guidance import Guidance, NavState
from saa_guidance.spline import CubicSplineTrajectory
from saa_perception.detection_model import DEFAULT_TARGETS, CameraModelConfig
from saa_perception.tracking.config import VLP16_CONFIRM_M_OF_N
from saa_perception.types import Detection, PredictedState, TrackEstimate

__all__ = [
    "KINDS",
    "POLICIES",
    "EncounterConfig",
    "EncounterSpec",
    "SimpleCVTracker",
    "aggregate",
    "feasibility",
    "generate_encounters",
    "load_uav_tracks",
    "write_encounter_table",
    "write_plots",
    "plot_example",
    "resolvable_margin",
    "run_all_policies",
    "run_battery",
    "run_encounter",
]

POLICIES = ("none", "potential_field", "predictive")
KINDS = ("head_on", "crossing", "overtaking", "vertical", "manoeuvring", "real_track")
CLOSING_BINS_MPS = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 100.0)


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


class EncounterConfig(_Strict):
    """How encounters are drawn and simulated."""

    dt_s: float = Field(0.1, gt=0, le=0.2, description="scan, guidance and logging period (VLP-16 at 10 Hz), s")
    altitude_m: float = Field(10.0, gt=0, description="mission altitude (above the ground at z = 0), m")
    own_speed_mps: tuple[float, float] = Field((1.0, 3.0), description="cruise speed drawn from [low, high], m/s")
    intruder_speed_mps: tuple[float, float] = Field(
        (0.3, 4.0), description="intruder speed drawn from [low, high] (0: hovering), m/s"
    )
    miss_h_max_m: float = Field(1.5, ge=0, description="nominal horizontal miss distance drawn from [0, this], m")
    miss_v_max_m: float = Field(0.5, ge=0, description="nominal vertical miss drawn from [-this, this], m")
    crossing_angles_deg: tuple[float, ...] = (30.0, 60.0, 90.0, 120.0, 150.0)
    kind_weights: dict[str, float] = Field(
        default_factory=lambda: {
            "head_on": 0.2, "crossing": 0.3, "overtaking": 0.12, "vertical": 0.1, "manoeuvring": 0.13,
            "real_track": 0.15,
        }
    )
    target_weights: dict[str, float] = Field(default_factory=lambda: {"phantom4": 0.65, "mavic": 0.3, "tello": 0.05})
    start_range_m: float = Field(16.0, gt=0, description="nominal range at the start, m (CPA time follows)")
    min_cpa_time_s: float = Field(6.0, gt=0, description="earliest nominal CPA time, s")
    after_cpa_s: float = Field(14.0, gt=0, description="simulated time after the nominal CPA (return), s")
    sensing_delay_s: float = Field(0.2, ge=0, description="scan integration + perception + tracking, s")
    actuation_delay_s: float | None = Field(
        None, ge=0,
        description="guidance setpoint to autopilot arrival (companion computer + MAVLink link), s. None: whatever "
        "makes sensing_delay_s + this + the autopilot model's own delay equal GuidanceConfig.latency_s, so the "
        "simulated sensing-to-actuation latency is the one the guidance and the feasibility envelope assume",
    )
    detect_run_scans: int = Field(3, ge=1, description="consecutive detectable scans that make an intruder detectable")
    return_tolerance_m: float = Field(0.5, gt=0)
    return_settle_s: float = Field(
        2.0, ge=0,
        description="excursions beyond return_tolerance_m separated by less than this on the path count as one "
        "return (the time to return is the longest one), s",
    )
    autopilot_substep_s: float = Field(0.02, gt=0, le=0.05, description="autopilot model integration step, s")
    clutter: bool = True
    camera: CameraModelConfig | None = Field(
        None,
        description="the thesis rig's forward webcam judging each detection (saa_perception.detection_model."
        "CameraModelConfig: in view, confirmed at its rates; {} for the defaults), and the tracker confirming a young "
        "track on a camera-confirmed detection (TrackerConfig.camera_confirms). With sensing 'detection_model' only "
        "(the full LIDAR simulation renders no frames). None (no camera) by default: the confirmation measured on the "
        "real LIDAR-camera pair's image (saa bench camera) confirmed 2-4 % of the drones with the former ring test, "
        "42-78 % with the local-background test, and the battery at such rates is not better (below). "
        "Predictive policy, against no camera, by the camera's rate on intruder detections in view (clutter 0.01, "
        "0.02 at 0.8): seed 7, the 691 envelope encounters (15 NMACs, LoWC 174, return p95 11.85 s, dev p95 7.88 m): "
        "0.2: 14 NMACs (17 fixed), LoWC 174, return p95 12.15 s; 0.5: 12 (17, 211, 535 fixed, none new), LoWC 164, "
        "12.05 s, 7.83 m; 0.8: 11 (292 fixed too), LoWC 154, 12.35 s, 7.93 m. Seed 11, all 400 at 0.5: envelope "
        "NMACs 11 -> 11 (119, 350 new; 23, 196 fixed), LoWC 172 -> 167, return p95 12.0 -> 12.4 s (the field's: "
        "11.5), dev p95 7.68 -> 7.56 m. Acting on the first detection clears fast head-ons but hands a track with no "
        "measured velocity to guidance, and the returns grow. At the measured defaults ({}: 0.6, clutter 0.012; "
        "session 18, whole batteries, against no camera): seed 7, 1000: predictive envelope NMACs 15 -> 12 (17, 211, "
        "535 fixed, none new), all NMACs 213 -> 194, LoWC 412 -> 394, return p95 11.3 -> 11.8 s (the field's: 11.8), "
        "dev p95 7.57 -> 7.67 m (8.03); seed 11, 400: envelope NMACs 11 -> 11 (119, 350 new; 23, 196 fixed), all 97 "
        "-> 93, LoWC 172 -> 167, return p95 12.0 -> 12.5 s (11.5), dev p95 7.68 -> 7.59 m (7.78). Part of the longer "
        "return tail is encounters that were NMACs without any avoidance (return 0) and are now avoided (seed 7: "
        "882, 66, 130, 648); part is the camera's false confirmations of clutter",
    )
    sensing: Literal["detection_model", "lidar"] = Field(
        "detection_model",
        description="detection_model: the VLP-16 detection model's per-scan draws (saa_perception.detection_model); "
        "lidar: the full simulation, every 10 Hz sweep ray-cast (eval.sim.lidar: 28 800 firings, the ownship moving "
        "through the sweep, tilted along its thrust, with the detection model's attitude wobble) against the ground "
        "and the intruder as a box of its size, and the project's perception chain "
        "(saa_perception.pipeline.IntruderPipeline: segmentation against the delayed static map, then the tracker) "
        "on the points; about 6x slower (100 encounters, seed 7, 2 processes: 448 s, against 694 s for 1000 with "
        "the detection model). On those 100 (session 10): predictive envelope NMACs 8 of 70 through the full chain "
        "against 5 with the detection model (LoWC rate 0.51 against 0.42), the potential field's 51 against 56",
    )
    tracker: Literal["factor_graph", "cv_kf", "thesis_kf", "simple_cv"] = Field(
        "factor_graph", description="the tracking issue's tracker kinds, or the fallback CV filter in this module"
    )
    tracker_confirm_m_of_n: tuple[int, int] = Field(
        VLP16_CONFIRM_M_OF_N,
        description="the project tracker's M-of-N track confirmation (TrackerConfig.confirm_m / confirm_n): 2 of 15 "
        "scans, a window as long as the tracker's 1.5 s coasting time, not the tracker's 3 of 4 default. At 6-11 m a "
        "small drone falls between the VLP-16's 2 deg beams on most scans: 3 of 4 deleted most young tracks there, "
        "and 2 of 5 still deleted a lone detection before the next one came (seed-7 encounter 576: detections at "
        "12.8 and 9.4 m, first tracked at 5.6 m). 1000 encounters, seed 7, predictive, against 2 of 5: envelope "
        "NMACs 25 -> 15 (10 fixed, none new), LoWC 452 -> 411, return p95 11.4 -> 11.3 s, dev p95 7.65 -> 7.60 m; "
        "2 of 10: 18 / 421; 2 of 25: 15 (1 new) / 400, dev p95 7.71 m",
    )

    # The draw (_draw_one) feeds these straight to rng.uniform / rng.choice, which take a reversed range or an empty
    # list without a word (or fail deep inside numpy): each is checked here, by name, before anything is written.
    @field_validator("own_speed_mps", "intruder_speed_mps")
    @classmethod
    def _speed_range(cls, v: tuple[float, float], info) -> tuple[float, float]:
        lo, hi = v
        own = info.field_name == "own_speed_mps"  # the mission needs the ownship moving; an intruder may hover
        if not ((0 < lo) if own else (0 <= lo)) or not lo <= hi:
            raise ValueError(f"expected (low, high) with {'0 <' if own else '0 <='} low <= high, m/s, got {v}")
        return v

    @field_validator("kind_weights", "target_weights")
    @classmethod
    def _weights(cls, v: dict[str, float], info) -> dict[str, float]:
        # an unknown kind is generate_encounters' error; an unknown target would only fail inside the workers
        unknown = sorted(set(v) - set(DEFAULT_TARGETS))
        if info.field_name == "target_weights" and unknown:
            raise ValueError(f"unknown target(s) {unknown} (known: {', '.join(DEFAULT_TARGETS)})")
        if any(w < 0 for w in v.values()) or sum(v.values()) <= 0:
            raise ValueError(f"weights must be >= 0 with a positive sum, got {v}")
        return v

    @field_validator("tracker_confirm_m_of_n")
    @classmethod
    def _m_of_n(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not 1 <= v[0] <= v[1]:
            raise ValueError(f"expected (M, N) with 1 <= M <= N, got {v}")
        return v

    @model_validator(mode="after")
    def _drawable(self):
        if not self.crossing_angles_deg and self.kind_weights.get("crossing", 0.0) > 0:
            raise ValueError(f"crossing_angles_deg is empty but kind_weights gives crossing the weight "
                             f"{self.kind_weights['crossing']:g}: list at least one angle, or weight crossing 0")
        return self


@dataclass
class EncounterSpec:
    """One drawn encounter: the ownship mission, the intruder's truth path (one row per dt_s) and its labels."""

    index: int
    kind: str
    target: str
    seed: int
    own_speed_mps: float
    waypoints_m: np.ndarray
    intruder_m: np.ndarray  # (K, 3) truth positions at t = k dt
    t_cpa_s: float
    closing_speed_nominal_mps: float
    detail: str = ""


# ------------------------------------------------------------------------------------------------------ real tracks
def load_uav_tracks(folder: str | Path, dt_s: float = 0.1, skipped=None) -> dict[str, np.ndarray]:
    """Real drone trajectories (motion capture, world frame, m) resampled to ``dt_s``: ``{file stem: (K, 3)}``.

    Reads every ``*.csv`` with columns ``secs,nsecs,x,y,z`` through :func:`eval.track_eval.read_track_csv`;
    samples at the same time are kept once. What is left out is counted in ``skipped`` (a
    :class:`hw.recording.SkipCounter`, stream: the file name): damaged stamps, and motion-capture glitch samples
    (faster than track-eval's ``max_speed_mps`` against both neighbours), as track-eval leaves them out.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"uav_tracks folder not found: {folder}")
    from eval.track_eval import EvalConfig, glitch_free, read_track_csv
    from hw.recording import SkipCounter

    skipped = SkipCounter() if skipped is None else skipped
    max_speed = EvalConfig().max_speed_mps
    out: dict[str, np.ndarray] = {}
    for path in sorted(folder.glob("*.csv")):
        # the track reader of track-eval: bad fields name line and column, damaged stamps are left out
        t_ns, xyz = read_track_csv(path, skipped)
        keep = glitch_free(t_ns, xyz, max_speed)
        if not keep.all():  # a sample 1e30 m away would put the intruder there
            skipped.skip(path.name, f"motion-capture glitch samples (faster than {max_speed:g} m/s against their "
                         "neighbours)", int((~keep).sum()))
            t_ns, xyz = t_ns[keep], xyz[keep]
        if len(t_ns) < 10:
            raise ReaderError(f"{path}: only {len(t_ns)} samples")
        secs, nsecs = np.divmod(t_ns, 1_000_000_000)
        a = np.column_stack([secs, nsecs, xyz]).astype(np.float64)
        t = (a[:, 0] - a[0, 0]) + a[:, 1] * 1e-9
        keep = np.concatenate([[True], np.diff(t) > 0])  # sorted: drops repeated stamps only
        t, xyz = t[keep], a[keep, 2:5]
        tg = np.arange(t[0], t[-1], dt_s)
        out[path.stem] = np.stack([np.interp(tg, t, xyz[:, i]) for i in range(3)], axis=1)
    if not out:
        raise ReaderError(f"{folder}: no *.csv track files")
    return out


# ------------------------------------------------------------------------------------------------------ generation
def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    w = np.array([weights[n] for n in names], dtype=float)
    if np.any(w < 0) or w.sum() <= 0:
        raise ConfigError(f"EncounterConfig: weights must be >= 0 with a positive sum, got {weights}")
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def generate_encounters(
    n: int, seed: int, cfg: EncounterConfig | None = None, real_tracks: dict[str, np.ndarray] | None = None
) -> list[EncounterSpec]:
    """Draw ``n`` encounters reproducibly from ``seed`` (each gets its own child seed for sensing noise).

    real_tracks: from :func:`load_uav_tracks`; without them the "real_track" kind is redrawn as another kind.
    """
    cfg = cfg or EncounterConfig()
    if n < 1:
        raise ConfigError(f"generate_encounters: need n >= 1, got {n}")
    unknown = set(cfg.kind_weights) - set(KINDS)
    if unknown:
        raise ConfigError(f"EncounterConfig.kind_weights: unknown kind(s) {sorted(unknown)} (known: {KINDS})")
    kinds = dict(cfg.kind_weights)
    if not real_tracks:
        kinds.pop("real_track", None)
    rng = np.random.default_rng(seed)
    child_seeds = rng.integers(0, 2**31 - 1, size=n)
    return [_draw_one(i, int(child_seeds[i]), cfg, kinds, real_tracks) for i in range(n)]


def _draw_one(i: int, seed: int, cfg: EncounterConfig, kinds: dict[str, float], real_tracks) -> EncounterSpec:
    rng = np.random.default_rng(seed)
    kind = _pick(rng, kinds)
    target = _pick(rng, cfg.target_weights)
    v_own = float(rng.uniform(*cfg.own_speed_mps))
    v_int = float(rng.uniform(*cfg.intruder_speed_mps))
    dt = cfg.dt_s
    # Intruder velocity at CPA in the ownship's along/cross/up frame, and any manoeuvre.
    vz = 0.0
    turn_rate = 0.0
    detail = ""
    if kind == "head_on":
        ang = math.pi + rng.uniform(-0.1, 0.1)
    elif kind == "crossing":
        ang = math.radians(float(rng.choice(cfg.crossing_angles_deg))) * (1 if rng.uniform() < 0.5 else -1)
        detail = f"{math.degrees(ang):.0f} deg"
    elif kind == "overtaking":
        ang = rng.uniform(-0.17, 0.17)
        if rng.uniform() < 0.5:  # a faster intruder from behind
            v_int = v_own + float(rng.uniform(0.5, 2.0))
            detail = "intruder overtakes"
        else:  # the ownship catches a slower intruder
            v_int = float(rng.uniform(0.1, max(0.2, v_own - 0.5)))
            detail = "ownship overtakes"
    elif kind == "vertical":
        ang = rng.uniform(-math.pi, math.pi)
        v_int = float(rng.uniform(0.0, 1.5))
        vz = float(rng.uniform(0.5, 2.0)) * (1 if rng.uniform() < 0.5 else -1)
        detail = "climbing" if vz > 0 else "descending"
    elif kind == "manoeuvring":
        ang = rng.uniform(-math.pi, math.pi)
        turn_rate = float(rng.uniform(0.1, 0.4)) * (1 if rng.uniform() < 0.5 else -1)
        detail = f"turn {turn_rate:+.2f} rad/s"
    else:
        ang = 0.0
    v_rel_nom = np.array([v_int * math.cos(ang) - v_own, v_int * math.sin(ang), vz])
    closing_nom = float(np.linalg.norm(v_rel_nom))
    t_cpa = max(cfg.min_cpa_time_s, cfg.start_range_m / max(closing_nom, 0.3))
    duration = t_cpa + cfg.after_cpa_s
    K = int(round(duration / dt)) + 1
    t = np.arange(K) * dt
    # Mission: east along x at cruise, a corner after the encounter, then a second leg; starts at cruise speed.
    turn = float(rng.uniform(-0.5, 0.5))
    leg1 = v_own * (t_cpa + 4.0)
    corner = np.array([leg1, 0.0, cfg.altitude_m])
    end = corner + _rot(turn) @ np.array([v_own * (cfg.after_cpa_s + 4.0), 0.0, 0.0])
    waypoints = np.stack([np.array([0.0, 0.0, cfg.altitude_m]), corner, end])
    cpa_point = np.array([v_own * t_cpa, 0.0, cfg.altitude_m])
    miss = np.array([0.0, float(rng.uniform(-cfg.miss_h_max_m, cfg.miss_h_max_m)),
                     float(rng.uniform(-cfg.miss_v_max_m, cfg.miss_v_max_m))])
    s = t - t_cpa
    if kind == "real_track" and real_tracks:
        name = sorted(real_tracks)[int(rng.integers(len(real_tracks)))]
        path = _real_track_window(real_tracks[name], K, int(round(t_cpa / dt)), rng)
        yaw = float(rng.uniform(-math.pi, math.pi))
        intr = (path - path[int(round(t_cpa / dt))]) @ _rot(yaw).T + cpa_point + miss
        v_at = (intr[min(int(round(t_cpa / dt)) + 1, K - 1)] - intr[int(round(t_cpa / dt))]) / dt
        closing_nom = float(np.linalg.norm(v_at - np.array([v_own, 0.0, 0.0])))
        detail = name
    elif turn_rate != 0.0:
        # Constant-speed turn through the CPA point, integrated exactly: heading psi(s) = ang + w s.
        psi = ang + turn_rate * s
        x = v_int * (np.sin(psi) - math.sin(ang)) / turn_rate
        y = -v_int * (np.cos(psi) - math.cos(ang)) / turn_rate
        intr = cpa_point + miss + np.stack([x, y, np.zeros_like(s)], axis=1)
    else:
        v_vec = np.array([v_int * math.cos(ang), v_int * math.sin(ang), vz])
        intr = cpa_point + miss + s[:, None] * v_vec
    return EncounterSpec(
        index=i, kind=kind, target=target, seed=seed, own_speed_mps=v_own, waypoints_m=waypoints,
        intruder_m=intr, t_cpa_s=float(t_cpa), closing_speed_nominal_mps=closing_nom, detail=detail,
    )


def _real_track_window(track: np.ndarray, K: int, k_cpa: int, rng: np.random.Generator) -> np.ndarray:
    """K consecutive samples of a real track whose sample k_cpa is moving (>= 0.3 m/s); padded by holding the ends."""
    n = len(track)
    speed = np.r_[np.linalg.norm(np.diff(track, axis=0), axis=1) / 0.1, 0.0]
    moving = np.flatnonzero(speed > 0.3)
    centre = int(rng.choice(moving)) if moving.size else int(rng.integers(n))
    idx = np.clip(np.arange(K) - k_cpa + centre, 0, n - 1)
    return track[idx]


# ------------------------------------------------------------------------------------------------------ tracker
class SimpleCVTracker:
    """Fallback tracker, written before ``saa_perception.tracking`` existed; kept as a cross-check (``tracker="simple_cv"``).

    Constant-velocity Kalman filter per track (white acceleration of density ``q``), nearest-neighbour association
    inside a chi-square(3) 99 % gate, confirmation after 3 hits in the last 4 scans, coasting through misses with
    growing covariance, deletion after ``max_coast_s`` without a detection (tentative tracks after 2 misses).
    """

    def __init__(self, q_m2ps3: float = 2.0, max_coast_s: float = 1.5, horizons_s=(0.5, 1.0, 2.0, 3.0)) -> None:
        self.q = q_m2ps3
        self.max_coast_s = max_coast_s
        self.horizons = tuple(horizons_s)
        self._tracks: list[dict] = []
        self._next_id = 1
        self._t_ns: int | None = None

    @staticmethod
    def _FQ(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        Q = np.zeros((6, 6))
        Q[:3, :3] = np.eye(3) * q * dt**3 / 3
        Q[:3, 3:] = Q[3:, :3] = np.eye(3) * q * dt**2 / 2
        Q[3:, 3:] = np.eye(3) * q * dt
        return F, Q

    def update(self, t_ns: int, detections: Sequence[Detection]) -> list[TrackEstimate]:
        """Process one scan's detections at ``t_ns``; return the current tracks."""
        if self._t_ns is not None and t_ns <= self._t_ns:
            raise ConfigError(f"SimpleCVTracker.update: time must increase ({t_ns} after {self._t_ns})")
        dt = 0.1 if self._t_ns is None else (t_ns - self._t_ns) * 1e-9
        self._t_ns = t_ns
        F, Q = self._FQ(dt, self.q)
        for tr in self._tracks:
            tr["x"] = F @ tr["x"]
            tr["P"] = F @ tr["P"] @ F.T + Q
        used = set()
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        for tr in sorted(self._tracks, key=lambda x: -x["hits"]):
            best, best_d2 = None, 11.34
            for j, det in enumerate(detections):
                if j in used:
                    continue
                S = H @ tr["P"] @ H.T + det.cov_world_m2
                r = det.position_world_m - tr["x"][:3]
                d2 = float(r @ np.linalg.solve(S, r))
                if d2 < best_d2:
                    best, best_d2 = j, d2
            tr["hist"] = (tr["hist"] + [best is not None])[-4:]
            if best is not None:
                used.add(best)
                det = detections[best]
                S = H @ tr["P"] @ H.T + det.cov_world_m2
                K = tr["P"] @ H.T @ np.linalg.inv(S)
                tr["x"] = tr["x"] + K @ (det.position_world_m - tr["x"][:3])
                tr["P"] = (np.eye(6) - K @ H) @ tr["P"]
                tr["P"] = 0.5 * (tr["P"] + tr["P"].T)
                tr["hits"] += 1
                tr["t_last"] = t_ns
                if sum(tr["hist"]) >= 3:
                    tr["status"] = "confirmed"
            elif tr["status"] == "confirmed":
                tr["status"] = "coasting"
        for j, det in enumerate(detections):
            if j not in used:
                P = np.zeros((6, 6))
                P[:3, :3] = det.cov_world_m2
                P[3:, 3:] = np.eye(3) * 2.0**2  # unknown velocity: a small drone's speed range
                self._tracks.append(dict(id=self._next_id, x=np.r_[det.position_world_m, np.zeros(3)], P=P, hits=1,
                                         hist=[True], status="tentative", t_last=t_ns))
                self._next_id += 1
        keep = []
        for tr in self._tracks:
            age = (t_ns - tr["t_last"]) * 1e-9
            if tr["status"] == "tentative" and tr["hist"][-2:] == [False, False]:
                continue
            if age > self.max_coast_s:
                continue
            keep.append(tr)
        self._tracks = keep
        return [self._estimate(tr, t_ns) for tr in self._tracks]

    def _estimate(self, tr: dict, t_ns: int) -> TrackEstimate:
        preds = []
        for h in self.horizons:
            F, Q = self._FQ(h, self.q)
            x = F @ tr["x"]
            P = F @ tr["P"] @ F.T + Q
            P = 0.5 * (P + P.T)
            preds.append(PredictedState(dt_s=h, position_m=x[:3], cov_pos_m2=P[:3, :3], velocity_mps=x[3:]))
        status = tr["status"]
        if status == "coasting" and tr["t_last"] == t_ns:
            status = "confirmed"
        return TrackEstimate(
            track_id=tr["id"], t_ns=t_ns, position_m=tr["x"][:3], velocity_mps=tr["x"][3:], cov_pv=tr["P"],
            predictions=tuple(preds), status=status, t_last_detection_ns=tr["t_last"],
        )


class _ProjectTracker:
    """Adapter: the tracking issue's :class:`saa_perception.tracking.Tracker` behind ``update(t_ns, detections)``."""

    def __init__(self, kind: str, confirm_m_of_n: tuple[int, int] = (3, 4)) -> None:
        from saa_perception.tracking import TrackerConfig, build_tracker

        # Predictions at the horizons only (no sampled path): guidance interpolates between them, and building a
        # dozen checked PredictedState records per track per scan would dominate the battery's run time.
        m, n = confirm_m_of_n
        self._tracker = build_tracker(TrackerConfig(kind=kind, path_step_s=0.0, confirm_m=m, confirm_n=n))

    def update(self, t_ns: int, detections: Sequence[Detection]) -> list[TrackEstimate]:
        return self._tracker.step(int(t_ns), detections)


class _LidarSensing:
    """The full LIDAR simulation of one encounter: each sweep ray-cast from the ownship against the ground (z = 0)
    and the intruder (a box of the target's span and height flying its truth path), then the perception chain."""

    def __init__(self, spec: EncounterSpec, cfg: EncounterConfig, rng: np.random.Generator) -> None:
        from eval.sim.lidar import sweep_pattern
        from eval.sim.raycast import FlatGround, MovingBox
        from eval.sim.scene import SceneBuilder
        from hw.rig import LidarModel
        from saa_perception.pipeline import IntruderPipeline
        from saa_perception.tracking import TrackerConfig

        if cfg.tracker == "simple_cv":
            raise ConfigError("encounters: sensing 'lidar' runs the project's perception chain, whose tracker kinds "
                              "are factor_graph, cv_kf and thesis_kf (not simple_cv)")
        t_truth = np.arange(len(spec.intruder_m)) * cfg.dt_s
        path = spec.intruder_m

        def intruder_pose(ts):
            ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
            p = np.stack([np.interp(ts, t_truth, path[:, i]) for i in range(3)], axis=1)
            return np.tile(np.eye(3), (len(ts), 1, 1)), p

        det_model = _detection_model(False)  # the target sizes and the attitude wobble of the detection model
        tgt = det_model.target(spec.target)
        half = np.array([tgt.span_m / 2.0, tgt.span_m / 2.0, tgt.height_m / 2.0])
        self.scene = SceneBuilder().build(FlatGround(0.0), seed=spec.seed, intruder=MovingBox(half, intruder_pose))
        self.model = LidarModel()
        self.pattern = sweep_pattern(self.model)
        m, n = cfg.tracker_confirm_m_of_n
        self.pipe = IntruderPipeline(None, TrackerConfig(kind=cfg.tracker, path_step_s=0.0, confirm_m=m, confirm_n=n))
        self.rng = rng
        self.truth = path
        self.jitter_deg = det_model.config.attitude_jitter_deg

    def attitude(self, a_mps2: np.ndarray, yaw_rad: float) -> np.ndarray:
        """R_world_lidar of a multirotor (LIDAR mounted level on the body): the body z along the thrust (a + g),
        heading ``yaw_rad``, plus the detection model's per-scan attitude wobble (``attitude_jitter_deg``, roll and
        pitch). A level, rigid sensor would freeze the beam geometry: an intruder trailed at constant range and
        height between two beams stayed invisible for ever."""
        from scipy.spatial.transform import Rotation

        z = np.asarray(a_mps2, dtype=np.float64) + np.array([0.0, 0.0, 9.81])
        z = z / np.linalg.norm(z)
        h = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
        x = h - (h @ z) * z
        x = x / np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z], axis=1)
        jitter = self.rng.normal(0.0, math.radians(self.jitter_deg), 2)
        return R @ Rotation.from_rotvec([jitter[0], jitter[1], 0.0]).as_matrix()

    def step(self, k: int, t_ns: int, p_m: np.ndarray, v_mps: np.ndarray, a_mps2: np.ndarray,
             yaw_rad: float) -> tuple[list[TrackEstimate], int]:
        """The sweep ending at ``t_ns`` (the ownship at ``p_m`` then, flying ``v_mps`` through it, accelerating at
        ``a_mps2`` (tilted accordingly), heading ``yaw_rad``): (tracks, number of detections within 1 m of the
        intruder)."""
        from eval.sim.lidar import simulate_sweep

        period_ns = self.pattern.period_ns
        t_end_s = t_ns * 1e-9
        p = np.asarray(p_m, dtype=np.float64)
        v = np.asarray(v_mps, dtype=np.float64)
        R = self.attitude(a_mps2, yaw_rad)

        def pose(ts):
            ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
            T = np.tile(np.eye(4), (len(ts), 1, 1))
            T[:, :3, :3] = R
            T[:, :3, 3] = p + (ts - t_end_s)[:, None] * v
            return T

        scan = simulate_sweep(self.scene, self.pattern, self.model, t_end_s - period_ns * 1e-9, int(t_ns) - period_ns,
                              pose, self.rng)
        T_wl = np.eye(4)
        T_wl[:3, :3], T_wl[:3, 3] = R, p
        st = self.pipe.step(scan, T_wl)
        hits = sum(float(np.linalg.norm(d.position_world_m - self.truth[k])) < 1.0 for d in st.detections)
        return list(st.tracks), int(hits)


def _make_tracker(cfg: EncounterConfig):
    """The configured tracker; returns (tracker with ``update(t_ns, detections)``, its name)."""
    if cfg.tracker == "simple_cv":
        return SimpleCVTracker(), "simple_cv"
    return _ProjectTracker(cfg.tracker, cfg.tracker_confirm_m_of_n), cfg.tracker


# ------------------------------------------------------------------------------------------------------ sensing
_DET_CACHE: dict = {}


def _detection_model(clutter: bool, camera: CameraModelConfig | None = None):
    from saa_perception.detection_model import DetectionModel, DetectionModelConfig

    key = (bool(clutter), camera)
    if key not in _DET_CACHE:
        over = {} if clutter else {"clutter_rate": 0.0}
        _DET_CACHE[key] = DetectionModel(DetectionModelConfig(camera=camera, **over))
    return _DET_CACHE[key]


def detection_probability(model, target: str, rel_m: np.ndarray, rng: np.random.Generator, samples: int = 64):
    """Per-scan probability (K,) that the detection model reports ``target`` at relative positions ``rel_m`` (K, 3) m.

    Monte Carlo over the model's own random parts (attitude jitter, azimuth phase, per-return dropout) with its beam
    geometry (``DetectionModel._possible_returns``; the model has no public per-geometry call yet).
    """
    cfg = model.config
    spec = model.target(target)
    rel = np.repeat(np.atleast_2d(rel_m), samples, axis=0)
    k = len(rel)
    d = np.maximum(np.linalg.norm(rel[:, :2], axis=1), 1e-6)
    pitch = rng.normal(0.0, math.radians(cfg.attitude_jitter_deg), k)
    possible = model._possible_returns(spec, d, rel[:, 2], pitch, rng.uniform(0.0, 1.0, k))
    hits = model._draw_hits(spec, possible, rng)
    r = np.linalg.norm(rel, axis=1)
    ok = (hits >= cfg.min_points) & (r >= cfg.lidar.min_range_m) & (r <= cfg.lidar.max_range_m)
    return ok.reshape(-1, samples).mean(axis=1)


def feasibility(
    own_m: np.ndarray, intruder_m: np.ndarray, target: str, dt_s: float, gcfg: GuidanceConfig, run_scans: int,
    clutter: bool = True, gap_s: float = 1.5, seed: int = 0,
) -> dict:
    """Kinematic feasibility of one encounter (module docstring); own_m, intruder_m: (K, 3) m at dt_s steps.

    Detectable scan: detection probability >= 0.5. The intruder "first becomes detectable" at the start of the first
    run of ``run_scans`` detectable scans after the last undetectable gap longer than ``gap_s`` (the tracker's coasting
    time) before the NMAC, or before the closest approach when the unequipped flight has no NMAC (a detection flicker
    far out, followed by a blind stretch longer than a track survives, does not give a usable track).
    Returns ``{"feasible", "reason", "detect_range_m", "closing_speed_mps", "required_range_m", "feasible_jerk",
    "required_range_jerk_m", "detect_step"}`` (detect_step: that scan's index in the paths, -1 if none); reason is
    ``"ok"``, ``"never detectable"`` or ``"detected too late for the closing speed"``. ``feasible`` /
    ``required_range_m`` are the issue's definition, unchanged. ``feasible_jerk`` / ``required_range_jerk_m`` are a
    second, jerk-aware envelope reported beside it: a jerk-limited vehicle reaches a_max only a_max / j_max after
    the command acts, which costs about v_c a_max / (2 j_max) more range (the ramp's mean lag), so
    R_det >= v_c (t_latency + a_max / (2 j_max)) + v_c^2 / (2 a_max) + NMAC_h.
    """
    model = _detection_model(clutter)
    rel = intruder_m - own_m
    r = np.linalg.norm(rel, axis=1)
    # Only detection before the NMAC (or, if the unequipped flight has none, before the closest approach) counts.
    vol = gcfg.volumes
    inside = np.flatnonzero((np.hypot(rel[:, 0], rel[:, 1]) < vol.nmac_h_m) & (np.abs(rel[:, 2]) < vol.nmac_v_m))
    k_end = int(inside[0]) if inside.size else int(np.argmin(r))
    pdet = detection_probability(model, target, rel[: k_end + 1], np.random.default_rng(seed))
    det = pdet >= 0.5
    gap_n = int(round(gap_s / dt_s))
    # start after the last long blind stretch before the closest approach
    start = 0
    run_len = 0
    for k in range(len(det)):  # one pass over ~100-300 scans: bookkeeping, not a hot path
        run_len = 0 if det[k] else run_len + 1
        if run_len > gap_n:
            start = k + 1
    cand = det[start:].astype(int)
    if cand.size:  # runs[i] = detectable scans in the window starting at i
        runs = np.convolve(cand, np.ones(run_scans, dtype=int), mode="full")[run_scans - 1:][: len(cand)]
        hits = np.flatnonzero(runs >= run_scans)
    else:
        hits = np.zeros(0, dtype=int)
    lat, a_max, nmac = gcfg.latency_s, gcfg.limits.max_accel_mps2, gcfg.volumes.nmac_h_m
    if hits.size == 0:
        return dict(feasible=False, reason="never detectable", detect_range_m=float("nan"),
                    closing_speed_mps=float("nan"), required_range_m=float("nan"), feasible_jerk=False,
                    required_range_jerk_m=float("nan"), detect_step=-1)
    k = start + int(hits[0])
    k2 = min(k + 1, len(r) - 1)
    k1 = max(k2 - 1, 0)
    v_c = float(-(r[k2] - r[k1]) / ((k2 - k1) * dt_s)) if k2 > k1 else 0.0
    vc = max(v_c, 0.0)  # an opening intruder needs no braking distance
    need = vc * lat + vc**2 / (2 * a_max) + nmac  # the formula: never change it
    need_j = need + vc * a_max / (2.0 * gcfg.limits.max_jerk_mps3)  # jerk-aware (docstring), reported beside it
    ok = bool(r[k] >= need)
    return dict(feasible=ok, reason="ok" if ok else "detected too late for the closing speed",
                detect_range_m=float(r[k]), closing_speed_mps=v_c, required_range_m=float(need),
                feasible_jerk=bool(r[k] >= need_j), required_range_jerk_m=float(need_j), detect_step=int(k))


# ------------------------------------------------------------------------------------------------------ one run
def _guidance_config(policy: str, base: GuidanceConfig | None) -> GuidanceConfig:
    base = base or GuidanceConfig()
    return base.model_copy(update={"policy": policy})


def _start_flight(spec: EncounterSpec, cfg: EncounterConfig, g: GuidanceConfig):
    """(mission spline, autopilot model cruising at the start, actuation delay s) of one encounter's flight."""
    from eval.autopilot_model import AutopilotModel, VelocitySetpoint, arducopter_params

    v0 = np.array([spec.own_speed_mps, 0.0, 0.0])
    mission = CubicSplineTrajectory.from_waypoints(
        spec.waypoints_m, spec.own_speed_mps, start_velocity_mps=v0, max_accel_mps2=0.8 * g.limits.max_accel_mps2
    )
    # The ownship is already cruising when the encounter starts: the autopilot has been flying the cruise setpoint
    # for longer than the setpoint pipeline's delay, so nothing it receives in the first scans makes it brake.
    ap = AutopilotModel("arducopter", arducopter_params(substep_s=cfg.autopilot_substep_s), t0_s=-1.0,
                        position_enu_m=spec.waypoints_m[0] - v0, velocity_enu_mps=v0)
    ap.step(1.0, VelocitySetpoint(v0))
    # End-to-end latency: scan -> tracker output (sensing_delay_s, on the scan grid) -> setpoint -> link
    # (act_delay) -> the autopilot's own transport delay (its fitted delay_s) -> the vehicle moves.
    act_delay = (cfg.actuation_delay_s if cfg.actuation_delay_s is not None
                 else max(g.latency_s - cfg.sensing_delay_s - ap.params.delay_s, 0.0))
    return mission, ap, act_delay


def run_encounter(
    spec: EncounterSpec,
    policy: str,
    cfg: EncounterConfig | None = None,
    gcfg: GuidanceConfig | None = None,
    keep_series: bool = False,
) -> dict:
    """Fly one encounter under one policy; returns its metrics (and the time series when ``keep_series``)."""
    from eval.autopilot_model import VelocitySetpoint

    if policy not in POLICIES:
        raise ConfigError(f"run_encounter: unknown policy {policy!r} (known: {POLICIES})")
    cfg = cfg or EncounterConfig()
    g = _guidance_config(policy, gcfg)
    dt = cfg.dt_s
    mission, ap, act_delay = _start_flight(spec, cfg, g)
    guid = Guidance(mission, g)
    model = _detection_model(cfg.clutter, cfg.camera)
    rng = np.random.default_rng(spec.seed)  # same sensing draws for every policy
    cam_rng = np.random.default_rng([spec.seed, 0xCA])  # the camera's own: LIDAR draws the same with and without
    lidar = _LidarSensing(spec, cfg, rng) if (cfg.sensing == "lidar" and policy != "none") else None
    tracker, tracker_name = _make_tracker(cfg) if lidar is None else (None, cfg.tracker)
    K = len(spec.intruder_m)
    own = np.zeros((K, 3))
    vel = np.zeros((K, 3))
    acc = np.zeros((K, 3))
    cmd = np.zeros((K, 3))
    reasons = []
    pending: list[tuple[int, int, list]] = []  # (available t_ns, scan t_ns, tracks)
    latest_tracks, latest_t = None, None
    delay_ns = int(round(cfg.sensing_delay_s * 1e9))
    dt_ns = int(round(dt * 1e9))
    state = ap.state()
    n_det = 0
    hindsight: list[tuple[int, float]] = []  # (step, best hindsight NMAC margin) of the probes with an intruder track
    for k in range(K):
        t_ns = k * dt_ns
        own[k], vel[k], acc[k] = state.position_enu_m, state.velocity_enu_mps, state.accel_enu_mps2
        if lidar is not None:
            tracks_k, hits = lidar.step(k, t_ns, own[k], vel[k], acc[k], state.yaw_rad)
            n_det += hits
            pending.append((t_ns + delay_ns, t_ns, tracks_k))
        elif policy != "none":
            dets = model.simulate(spec.intruder_m[k:k + 1], np.array([t_ns], dtype=np.int64), own[k:k + 1], rng,
                                  target=spec.target, ownship_yaw_rad=np.array([state.yaw_rad]),
                                  camera_rng=cam_rng)[0]
            n_det += sum(d.source != "clutter-sim" for d in dets)
            pending.append((t_ns + delay_ns, t_ns, tracker.update(t_ns, dets)))
        while pending and pending[0][0] <= t_ns:
            _, latest_t, latest_tracks = pending.pop(0)
            latest_t = t_ns  # the tracker output reached guidance now (its tracks keep their scan time)
        nav = NavState(t_ns, state.position_enu_m, state.velocity_enu_mps, state.yaw_rad)
        # Before the first tracker output arrives guidance has no track data; give it an empty, fresh picture at
        # start-up only (the sensing pipeline is running, nothing seen yet), not later.
        tr, tr_t = (latest_tracks, latest_t) if latest_tracks is not None else ([], t_ns)
        out = guid.step(t_ns, nav, tr, tr_t)
        if policy == "predictive" and guid.last_probe is not None and guid.last_probe[0] == t_ns and any(
                float(np.linalg.norm(t.position_m - spec.intruder_m[k])) < 2.0 for t in guid.last_tracks):
            # a probe with a track of the intruder: could any candidate have avoided the NMAC from here (hindsight)?
            hindsight.append((k, hindsight_best_margin(g, guid.last_probe, spec.intruder_m, dt)))
        cmd[k] = out.velocity_enu_mps
        reasons.append(str(out.reason))
        ap.receive(VelocitySetpoint(out.velocity_enu_mps, out.yaw_rate_radps), ap.t_s + act_delay)
        state = ap.step(dt)
    res = _metrics(spec, own, vel, acc, cmd, reasons, mission, g, cfg)
    res.update(policy=policy, index=spec.index, tracker=tracker_name, n_detections=n_det)
    if policy == "predictive":
        # Hindsight diagnosis of an NMAC (not part of the envelope, which stays kinematic): "avoidable" when
        # some probe before the NMAC, holding a track of the intruder, had a candidate that would have kept the true
        # intruder outside NMAC; "unavoidable" when the first such probe already came too late; "never tracked".
        rel = spec.intruder_m - own
        hit = np.flatnonzero((np.hypot(rel[:, 0], rel[:, 1]) < g.volumes.nmac_h_m) & (np.abs(rel[:, 2]) < g.volumes.nmac_v_m))
        if not res["nmac"]:
            res["hindsight"] = ""
        else:
            before = [m for kk, m in hindsight if kk < hit[0]]
            res["hindsight"] = ("never tracked" if not before else
                                "avoidable" if max(before) >= 0.0 else "unavoidable")
    else:
        res["hindsight"] = ""
    if keep_series:
        res["series"] = dict(own_m=own, vel_mps=vel, intruder_m=spec.intruder_m, cmd_mps=cmd, reasons=reasons,
                             nominal_m=mission.dense(0.1)[1])
    return res


def hindsight_best_margin(g: GuidanceConfig, probe: tuple, intruder_m: np.ndarray, dt_s: float) -> float:
    """Hindsight check of one predictive probe: the best NMAC-cylinder margin over the probe's own candidate
    velocities and ownship motion model (latency, acceleration limits) against the intruder's TRUE future path.

    probe: ``Guidance.last_probe`` (t_ns, p m, v m/s, nominal m/s, previous command m/s, actuation latency s);
    intruder_m: the truth path (K, 3) at ``dt_s`` steps. Margin = min over the look-ahead of
    max(d_h / NMAC_h, d_v / NMAC_v) - 1; < 0 for every candidate means that from this probe on no velocity the
    guidance could pick would have avoided the NMAC even with perfect knowledge of the intruder.
    """
    from saa_guidance.predictive import candidate_velocities, ownship_positions

    t_ns, p, v, v_nom, prev, lat = probe
    pc, vol = g.predictive, g.volumes
    taus = np.arange(0.0, pc.lookahead_s + 1e-9, pc.probe_dt_s)
    a_h, j_h, a_z, _ = g.limits.channel_limits()
    cand = candidate_velocities(v_nom, prev, g.limits, pc)
    own = ownship_positions(p, v, cand, taus, lat + 0.5 * a_h / j_h, a_h, a_z)
    k = np.clip(int(round(t_ns * 1e-9 / dt_s)) + np.round(taus / dt_s).astype(int), 0, len(intruder_m) - 1)
    rel = own - intruder_m[k][None]
    m = np.maximum(np.hypot(rel[..., 0], rel[..., 1]) / vol.nmac_h_m, np.abs(rel[..., 2]) / vol.nmac_v_m) - 1.0
    return float(m.min(axis=1).max())


def resolvable_margin(
    spec: EncounterSpec,
    cfg: EncounterConfig,
    gcfg: GuidanceConfig | None,
    detect_step: int,
    window_s: float = 6.0,
    n_headings: int = 36,
    speed_fractions: Sequence[float] = (0.25, 0.5, 0.75, 1.0),
) -> float:
    """Perfect-knowledge check of one encounter: could any constant velocity setpoint have avoided its NMAC?

    The ownship flies the nominal (the unequipped flight) up to the first guidance step that can hold the scan
    ``detect_step`` (the envelope's "first becomes detectable", :func:`feasibility`: that scan plus
    ``sensing_delay_s``). From there each setpoint of a grid (``n_headings`` directions x ``speed_fractions`` of
    the speed limit x level, +-1 m/s and +-the vertical limit, plus a stop) is commanded every step, through the
    actuation delay and the fitted autopilot model, for ``window_s``; the intruder is its TRUE path. Returns the
    best over the grid of the NMAC-cylinder margin min over [detect_step, end of window] of
    max(d_h / NMAC_h, d_v / NMAC_v) - 1. Negative: no constant setpoint avoids the NMAC even knowing where the
    intruder will be, so the encounter is unresolvable for this vehicle with this latency whatever the kinematic
    envelope says (its formula brakes the closing speed away, which a head-on or crossing intruder's own speed does
    not allow). Not a bound over every command sequence, but full authority from the first usable scan is close to
    the best a velocity-setpoint interface can do: re-planning the best constant setpoint every 0.5 s for 3 s, and
    refining it by a pattern search down to 1.25 deg, raised the four negative seed-7 margins by at most 0.005 (none
    above -0.03; session 16, not kept: 2.5x the cost). A closed loop can still beat it when its detections start
    before the envelope's first detectable scan (probability >= 0.5), as one variant did on seed-7 encounter 394.
    """
    import copy

    from eval.autopilot_model import VelocitySetpoint

    g = _guidance_config("none", gcfg)
    dt = cfg.dt_s
    dt_ns = int(round(dt * 1e9))
    intruder = spec.intruder_m
    K = len(intruder)
    if not 0 <= detect_step < K:
        raise ValueError(f"resolvable_margin: detect_step {detect_step} outside the encounter's {K} steps")
    vol = g.volumes

    def margin(p: np.ndarray, k: int) -> float:
        rel = intruder[k] - p
        return max(math.hypot(rel[0], rel[1]) / vol.nmac_h_m, abs(rel[2]) / vol.nmac_v_m) - 1.0

    mission, ap, act_delay = _start_flight(spec, cfg, g)
    guid = Guidance(mission, g)
    k0 = min(detect_step + int(round(cfg.sensing_delay_s / dt)), K - 1)
    state = ap.state()
    m_before = math.inf  # on the nominal between the detectable scan and the first setpoint that can act on it
    for k in range(k0):
        if k >= detect_step:
            m_before = min(m_before, margin(state.position_enu_m, k))
        out = guid.step(k * dt_ns, NavState(k * dt_ns, state.position_enu_m, state.velocity_enu_mps, state.yaw_rad),
                        [], k * dt_ns)
        ap.receive(VelocitySetpoint(out.velocity_enu_mps, out.yaw_rate_radps), ap.t_s + act_delay)
        state = ap.step(dt)
    vmax, vz_max = g.limits.max_speed_mps, g.limits.max_vertical_speed_mps
    climbs = sorted({0.0, -min(1.0, vz_max), min(1.0, vz_max), -vz_max, vz_max})
    cands = [np.zeros(3)] + [np.array([f * vmax * math.cos(h), f * vmax * math.sin(h), vz])
                             for h in np.linspace(0.0, 2.0 * math.pi, n_headings, endpoint=False)
                             for f in speed_fractions for vz in climbs]
    k_end = min(K, k0 + int(round(window_s / dt)) + 1)
    best = -math.inf
    for c in cands:
        a = copy.deepcopy(ap)
        st, m = a.state(), m_before
        sp = VelocitySetpoint(c, 0.0)
        for k in range(k0, k_end):
            m = min(m, margin(st.position_enu_m, k))
            if m <= best:  # cannot beat the best so far
                break
            a.receive(sp, a.t_s + act_delay)
            st = a.step(dt)
        best = max(best, m)
    return float(best)


def _path_distance(points: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (K,) from points (K, 3) to the polyline ``path`` (M, 3), and the arc length (K,) of the foot point."""
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab**2, axis=1), 1e-12)
    seg_len = np.sqrt(L2)
    s0 = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    ap = points[:, None, :] - a[None]
    u = np.clip(np.sum(ap * ab[None], axis=2) / L2[None], 0.0, 1.0)
    foot = a[None] + u[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, :] - foot, axis=2)
    j = np.argmin(d, axis=1)
    rows = np.arange(len(points))
    return d[rows, j], s0[j] + u[rows, j] * seg_len[j]


def _metrics(spec, own, vel, acc, cmd, reasons, mission, g: GuidanceConfig, cfg: EncounterConfig) -> dict:
    dt = cfg.dt_s
    rel = spec.intruder_m - own
    h = np.hypot(rel[:, 0], rel[:, 1])
    v = np.abs(rel[:, 2])
    sep = np.linalg.norm(rel, axis=1)
    vol = g.volumes
    # The nominal polyline every 0.2 s (<= 0.6 m chords; the sagitta on the mission's corner is ~1 cm).
    path = mission.dense(0.2)[1]
    dev, arc = _path_distance(own, path)
    out_idx = np.flatnonzero(dev > cfg.return_tolerance_m)
    if out_idx.size == 0:
        t_ret, returned = 0.0, True
    else:
        # Time to return = the longest excursion beyond the tolerance, excursions less than return_settle_s apart
        # counting as one (settling around the tolerance after a rejoin is part of the same return). Until session 3
        # it was first-exit to last-exit over the whole flight, which added the on-path time between a 0.55 m clutter
        # swerve at 11 s and the real avoidance at 46 s to the "return" (52 s for a 15 s excursion).
        gap = int(round(cfg.return_settle_s / dt))
        breaks = np.flatnonzero(np.diff(out_idx) > gap + 1)
        starts = np.r_[out_idx[0], out_idx[breaks + 1]]
        ends = np.r_[out_idx[breaks], out_idx[-1]]
        returned = out_idx[-1] < len(dev) - 1
        t_ret = float((ends - starts + 1).max() * dt)
    flown = float(np.sum(np.linalg.norm(np.diff(own, axis=0), axis=1)))
    # Vehicle jerk from the sampled velocity (second difference at the 10 Hz log rate), horizontal and vertical
    # together; the setpoint stream's own jerk beside it.
    jerk = np.linalg.norm(np.diff(vel, n=2, axis=0), axis=1) / dt**2
    cmd_jerk = np.linalg.norm(np.diff(cmd, n=2, axis=0), axis=1) / dt**2
    return dict(
        min_sep_m=float(sep.min()),
        min_sep_h_m=float(h.min()),
        nmac=bool(np.any((h < vol.nmac_h_m) & (v < vol.nmac_v_m))),
        lowc=bool(np.any((h < vol.well_clear_h_m) & (v < vol.well_clear_v_m))),
        contact=bool(np.any(sep < vol.contact_m)),
        max_dev_m=float(dev.max()),
        extra_path_m=float(flown - arc[-1]),
        return_time_s=float(t_ret),
        returned=bool(returned),
        peak_jerk_mps3=float(jerk.max()) if jerk.size else 0.0,
        peak_cmd_jerk_mps3=float(cmd_jerk.max()) if cmd_jerk.size else 0.0,
        peak_accel_mps2=float(np.linalg.norm(acc, axis=1).max()),
        frac_avoiding=float(np.mean([r == "avoiding" for r in reasons])),
        frac_holding=float(np.mean([r == "holding" for r in reasons])),
    )


def run_all_policies(spec: EncounterSpec, cfg: EncounterConfig, gcfg: GuidanceConfig | None = None) -> dict:
    """All three policies on one encounter, plus its feasibility (from the unequipped flight)."""
    res = {}
    own_none = None
    for p in POLICIES:
        r = run_encounter(spec, p, cfg, gcfg, keep_series=(p == "none"))
        if p == "none":
            own_none = r.pop("series")["own_m"]
        res[p] = r
    feas = feasibility(own_none, spec.intruder_m, spec.target, cfg.dt_s, gcfg or GuidanceConfig(),
                       cfg.detect_run_scans, cfg.clutter, seed=spec.seed)
    if feas["feasible"] and res["predictive"]["nmac"]:
        # An NMAC inside the envelope: was it resolvable at all (perfect knowledge, full authority)? Only for these
        # few (~1.3 s of CPU each, measured on seed 7), not for the potential field's hundreds.
        res["predictive"]["resolvable_margin"] = resolvable_margin(spec, cfg, gcfg, feas["detect_step"])
    return dict(index=spec.index, kind=spec.kind, target=spec.target, detail=spec.detail,
                own_speed_mps=spec.own_speed_mps, closing_speed_nominal_mps=spec.closing_speed_nominal_mps,
                feasibility=feas, results=res)


# ------------------------------------------------------------------------------------------------------ battery
def _task(args) -> dict:
    spec, cfg, gcfg = args
    return run_all_policies(spec, cfg, gcfg)


def run_battery(
    specs: Sequence[EncounterSpec],
    cfg: EncounterConfig | None = None,
    gcfg: GuidanceConfig | None = None,
    workers: int = 1,
    ray_address: str | None = None,
    progress=None,
) -> list[dict]:
    """Run every encounter under every policy; parallel over processes (``workers``) or on Ray (``ray_address``).

    progress: optional callable invoked once per finished encounter. Results come back in encounter order.
    """
    cfg = cfg or EncounterConfig()
    tasks = [(s, cfg, gcfg) for s in specs]
    out: list[dict] = []
    if ray_address is not None:
        try:
            import ray
        except ImportError as err:
            raise ConfigError(
                "--ray needs the optional 'ray' package, which is not installed here (pip install 'saa[ray]')"
            ) from err
        ray.init(address=None if ray_address in ("", "local") else ray_address, ignore_reinit_error=True)
        remote = ray.remote(_task)
        refs = [remote.remote(t) for t in tasks]
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            if progress:
                progress()
        out = ray.get(refs)
    elif workers <= 1:
        for t in tasks:
            out.append(_task(t))
            if progress:
                progress()
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers) as ex:
            for r in ex.map(_task, tasks, chunksize=max(1, min(4, len(tasks) // (workers * 8)))):
                out.append(r)
                if progress:
                    progress()
    return sorted(out, key=lambda r: r["index"])


def _p(x: Sequence[float], q: float) -> float:
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else float("nan")


def _p_censored(x: Sequence[float], censored: Sequence[bool], q: float) -> float:
    """Percentile ``q`` of durations of which the ``censored`` ones only have a lower bound (still running when the
    record ended), counted as never ending: an upper bound on the true percentile, infinite when the censored ones
    reach it (NaN for no data). The linear interpolation of ``np.percentile``."""
    a = np.where(np.asarray(censored, dtype=bool), np.inf, np.asarray(x, dtype=float))
    a = np.sort(a[~np.isnan(a)])
    if not a.size:
        return float("nan")
    pos = q / 100.0 * (a.size - 1)
    lo, hi = int(np.floor(pos)), int(np.ceil(pos))
    if not np.isfinite(a[hi]):
        return float("inf")
    return float(a[lo] + (pos - lo) * (a[hi] - a[lo]))


def _policy_stats(rows: list[dict], policy: str, ref_nmac_rate: float | None) -> dict:
    """The issue's figures of one policy over ``rows``. ``return_time_p95_s`` counts an encounter whose ownship was
    not back on the path when the simulation ended as never returned (see :func:`_p_censored`): its excursion so
    far is only a lower bound, and counting it at that (as until session 26) understated the p95 of the policy
    that is still away most often (seed 7: predictive 11.3 s with 38 still away, against 13.5 s)."""
    rs = [r["results"][policy] for r in rows]
    n = len(rs)
    nmac = sum(r["nmac"] for r in rs) / n if n else float("nan")
    lowc = sum(r["lowc"] for r in rs) / n if n else float("nan")
    return dict(
        nmac_rate=nmac,
        lowc_rate=lowc,
        risk_ratio_nmac=(nmac / ref_nmac_rate) if ref_nmac_rate else float("nan"),
        min_sep_p5_m=_p([r["min_sep_m"] for r in rs], 5),
        max_dev_p95_m=_p([r["max_dev_m"] for r in rs], 95),
        return_time_p95_s=_p_censored([r["return_time_s"] for r in rs], [not r["returned"] for r in rs], 95),
        peak_jerk_p95_mps3=_p([r["peak_jerk_mps3"] for r in rs], 95),
    )


def aggregate(rows: list[dict]) -> tuple[dict, dict]:
    """(metrics.json content with exactly the issue's keys, a detailed report: envelope, closing-speed bins, kinds)."""
    n = len(rows)
    feas = [r for r in rows if r["feasibility"]["feasible"]]
    pol = {}
    ref = sum(r["results"]["none"]["nmac"] for r in rows) / n
    for p in POLICIES:
        pol[p] = _policy_stats(rows, p, ref)
    # The keys, plus the count inside the jerk-aware envelope (see :func:`feasibility`; an extra key).
    feas_j = [r for r in rows if r["feasibility"].get("feasible_jerk", r["feasibility"]["feasible"])]
    metrics = {"policies": pol, "encounters": n, "feasible": len(feas), "feasible_jerk_aware": len(feas_j)}

    def block(sub: list[dict]) -> dict:
        if not sub:
            return {"encounters": 0}
        r0 = sum(r["results"]["none"]["nmac"] for r in sub) / len(sub)
        d = {"encounters": len(sub)}
        for p in POLICIES:
            s = _policy_stats(sub, p, r0)
            s["nmac_count"] = int(sum(r["results"][p]["nmac"] for r in sub))
            # Not back within the return tolerance when the encounter ended: return_time_p95_s counts them as never
            # returned (an upper bound); the p95 of the excursions as observed (a lower bound) beside it.
            s["not_returned_count"] = int(sum(not r["results"][p]["returned"] for r in sub))
            s["return_time_p95_observed_s"] = _p([r["results"][p]["return_time_s"] for r in sub], 95)
            s["lowc_count"] = int(sum(r["results"][p]["lowc"] for r in sub))
            s["lowc_risk_ratio"] = (s["lowc_rate"] / _policy_stats(sub, "none", None)["lowc_rate"]
                                    if _policy_stats(sub, "none", None)["lowc_rate"] else float("nan"))
            d[p] = s
        # Hindsight split of the predictive NMACs (see run_encounter): could a candidate have avoided it at all?
        hs = [r["results"]["predictive"].get("hindsight", "") for r in sub if r["results"]["predictive"]["nmac"]]
        d["predictive"]["nmac_hindsight"] = {k: hs.count(k) for k in ("avoidable", "unavoidable", "never tracked")}
        # Perfect-knowledge split of the envelope's predictive NMACs (resolvable_margin; checked inside it only).
        rm = [r["results"]["predictive"].get("resolvable_margin") for r in sub if r["results"]["predictive"]["nmac"]]
        d["predictive"]["nmac_resolvable"] = {
            "resolvable": sum(m is not None and m >= 0.0 for m in rm),
            "unresolvable": sum(m is not None and m < 0.0 for m in rm),
            "not checked": sum(m is None for m in rm),
        }
        return d

    def vc(r):
        f = r["feasibility"]
        return f["closing_speed_mps"] if math.isfinite(f["closing_speed_mps"]) else r["closing_speed_nominal_mps"]

    bins = {}
    for lo, hi in zip(CLOSING_BINS_MPS[:-1], CLOSING_BINS_MPS[1:], strict=True):
        name = f"{lo:g}-{hi:g}" if hi < 100 else f">={lo:g}"
        sub = [r for r in rows if lo <= vc(r) < hi]
        bins[name] = {"all": block(sub), "feasible": block([r for r in sub if r["feasibility"]["feasible"]])}
    reasons: dict[str, int] = {}
    for r in rows:
        reasons[r["feasibility"]["reason"]] = reasons.get(r["feasibility"]["reason"], 0) + 1
    kinds = {k: block([r for r in rows if r["kind"] == k]) for k in KINDS}
    report = {
        "all": block(rows),
        "feasible": block(feas),
        "infeasible": block([r for r in rows if not r["feasibility"]["feasible"]]),
        # A second envelope, labelled: the formula plus the jerk ramp (v_c a_max / (2 j_max)); "feasible"
        # above is the issue's own definition.
        "feasible_jerk_aware": block(feas_j),
        "envelope_definitions": {
            "feasible": "issue 7: R_det >= v_c t_latency + v_c^2 / (2 a_max) + NMAC_h",
            "feasible_jerk_aware": "R_det >= v_c (t_latency + a_max / (2 j_max)) + v_c^2 / (2 a_max) + NMAC_h",
        },
        "feasibility_reasons": reasons,
        "by_closing_speed_mps": bins,
        "by_kind": kinds,
        "targets": {t: sum(r["target"] == t for r in rows) for t in sorted({r["target"] for r in rows})},
        "trackers": sorted({r["results"]["predictive"]["tracker"] for r in rows}),
    }
    return metrics, report


# ------------------------------------------------------------------------------------------------------ plots
def plot_example(ax, spec: EncounterSpec, series_by_policy: dict[str, dict], title: str = "") -> None:
    """Top-down view of one encounter: nominal path, the ownship under each policy, the intruder (m, world ENU)."""
    colors = {"none": "0.5", "potential_field": "tab:orange", "predictive": "tab:blue"}
    nominal = next(iter(series_by_policy.values()))["nominal_m"]
    ax.plot(nominal[:, 0], nominal[:, 1], ":", color="k", lw=1, label="nominal")
    ax.plot(spec.intruder_m[:, 0], spec.intruder_m[:, 1], "-", color="tab:red", lw=1.2, label=f"intruder ({spec.target})")
    for p, s in series_by_policy.items():
        own = s["own_m"]
        ax.plot(own[:, 0], own[:, 1], "-", color=colors.get(p, "k"), lw=1.4, label=p)
        rel = spec.intruder_m - own
        k = int(np.argmin(np.linalg.norm(rel, axis=1)))
        ax.plot([own[k, 0], spec.intruder_m[k, 0]], [own[k, 1], spec.intruder_m[k, 1]], "--", color=colors.get(p, "k"),
                lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or f"#{spec.index} {spec.kind} {spec.detail}", fontsize=8)
    ax.grid(alpha=0.3)


def write_encounter_table(rows: list[dict], path: Path) -> None:
    """One CSV row per encounter and policy: labels, feasibility and every per-encounter metric."""
    metric_keys = ["min_sep_m", "min_sep_h_m", "nmac", "lowc", "contact", "max_dev_m", "extra_path_m",
                   "return_time_s", "returned", "peak_jerk_mps3", "peak_cmd_jerk_mps3", "peak_accel_mps2",
                   "frac_avoiding", "frac_holding", "n_detections", "tracker", "hindsight", "resolvable_margin"]
    feas_keys = ["feasible", "reason", "detect_range_m", "closing_speed_mps", "required_range_m", "feasible_jerk",
                 "required_range_jerk_m"]
    with Path(path).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["index", "kind", "detail", "target", "own_speed_mps", "closing_speed_nominal_mps", "policy",
                    *feas_keys, *metric_keys])
        for r in rows:
            for p in POLICIES:
                m = r["results"][p]
                w.writerow([r["index"], r["kind"], r["detail"], r["target"], f"{r['own_speed_mps']:.3f}",
                            f"{r['closing_speed_nominal_mps']:.3f}", p, *[r["feasibility"].get(k, "") for k in feas_keys],
                            *[m.get(k, "") for k in metric_keys]])


def write_plots(rows: list[dict], specs: Sequence[EncounterSpec], out: Path, cfg: EncounterConfig,
                gcfg: GuidanceConfig | None = None, n_examples: int = 6) -> None:
    """separation_hist.png, examples.png (top-down, one encounter per kind) and feasibility_envelope.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = gcfg or GuidanceConfig()
    vol = g.volumes
    colors = {"none": "0.5", "potential_field": "tab:orange", "predictive": "tab:blue"}
    # Separation histograms: all encounters and the feasible ones.
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    for ax, sub, title in ((axs[0], rows, "all encounters"),
                           (axs[1], [r for r in rows if r["feasibility"]["feasible"]], "feasible envelope")):
        bins = np.linspace(0, 10, 41)
        for p in POLICIES:
            x = [min(r["results"][p]["min_sep_m"], 9.99) for r in sub]
            ax.hist(x, bins=bins, histtype="step", lw=1.5, color=colors[p], label=p)
        ax.axvline(vol.nmac_h_m, color="r", ls="--", lw=1, label=f"NMAC {vol.nmac_h_m:g} m")
        ax.axvline(vol.well_clear_h_m, color="g", ls="--", lw=1, label=f"well clear {vol.well_clear_h_m:g} m")
        ax.set_xlabel("minimum 3-D separation (m)")
        ax.set_ylabel("encounters")
        ax.set_title(f"{title} ({len(sub)})")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(out) / "separation_hist.png", dpi=110)
    plt.close(fig)

    # Examples: the first encounter of each kind (then more), re-flown with their time series.
    chosen, seen = [], set()
    for s in specs:
        if s.kind not in seen:
            chosen.append(s)
            seen.add(s.kind)
    chosen = (chosen + [s for s in specs if s not in chosen])[:n_examples]
    if chosen:
        ncol = min(3, len(chosen))
        nrow = int(math.ceil(len(chosen) / ncol))
        fig, axs = plt.subplots(nrow, ncol, figsize=(5.5 * ncol, 4.5 * nrow), squeeze=False)
        for ax, s in zip(axs.ravel(), chosen, strict=False):
            ser = {p: run_encounter(s, p, cfg, gcfg, keep_series=True)["series"] for p in POLICIES}
            f = next(r["feasibility"] for r in rows if r["index"] == s.index)
            plot_example(ax, s, ser, f"#{s.index} {s.kind} {s.detail} {s.target}, "
                                     f"{'feasible' if f['feasible'] else 'infeasible'}")
        for ax in axs.ravel()[len(chosen):]:
            ax.axis("off")
        axs[0, 0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(Path(out) / "examples.png", dpi=110)
        plt.close(fig)

    # Feasibility envelope: range at first detectability against closing speed, the kinematic boundary on top.
    fig, ax = plt.subplots(figsize=(7, 5))
    vc = np.linspace(0, 8, 200)
    need = vc * g.latency_s + vc**2 / (2 * g.limits.max_accel_mps2) + vol.nmac_h_m
    ax.plot(vc, need, "k-", lw=1.5, label="issue: v t_lat + v^2/(2 a_max) + NMAC_h")
    ax.plot(vc, need + vc * g.limits.max_accel_mps2 / (2 * g.limits.max_jerk_mps3), "k--", lw=1,
            label="jerk-aware: + v a_max/(2 j_max)")
    det = [r for r in rows if math.isfinite(r["feasibility"]["detect_range_m"])]
    for ok, mk in ((False, "o"), (True, "x")):
        sub = [r for r in det if r["results"]["predictive"]["nmac"] == (not ok)]
        if sub:
            ax.scatter([r["feasibility"]["closing_speed_mps"] for r in sub],
                       [r["feasibility"]["detect_range_m"] for r in sub], s=10, marker=mk,
                       c=["tab:blue" if r["feasibility"]["feasible"] else "tab:red" for r in sub],
                       label=("predictive: no NMAC" if ok else "predictive: NMAC") + " (blue feasible, red not)")
    never = len(rows) - len(det)
    ax.set_xlabel("closing speed at first detectability (m/s)")
    ax.set_ylabel("range at first detectability (m)")
    ax.set_title(f"feasibility envelope ({never} encounters never detectable, not shown)")
    ax.set_xlim(-1, 8)
    ax.set_ylim(0, 25)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(Path(out) / "feasibility_envelope.png", dpi=110)
    plt.close(fig)
