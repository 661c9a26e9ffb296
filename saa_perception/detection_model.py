"""A geometric VLP-16 detection model for small drones: how many beam returns a target of a given size gives at a
given range, whether that makes a detection, and how noisy the detected position is.

Geometry (``hw.rig.LidarModel``: 16 beams 2 deg apart at -15..+15 deg, 0.2 deg azimuth step, range noise). The target
is a stack of horizontal slabs (``Slab``: height, silhouette width, fill = fraction of the silhouette that returns
light, e.g. thin arms and legs). With the target centre at horizontal distance ``d`` and height ``dz`` above the sensor,

* beam ``i`` (elevation ``theta_i``, plus a per-scan attitude jitter) crosses a slab spanning heights
  ``[z_lo, z_hi]`` (relative to the target centre) when ``z_lo - b/2 <= d tan(theta_i) - dz <= z_hi + b/2``, with ``b``
  the vertical beam footprint ``b = d * divergence_v``;
* a crossing beam sweeps ``n = floor(w_ang / step + u)`` azimuth samples over the slab, ``w_ang = 2 atan(w / 2d) +
  divergence_h`` and ``u ~ U(0, 1)`` the scan's azimuth phase;
* each sample returns with probability ``fill * (1 - dropout)``; the detector needs ``>= min_points`` returns.

``pd(range_m, target)`` averages this over a relative elevation drawn uniformly inside the vertical field of view
(the random-elevation case of the perception issue) with a fixed-seed Monte Carlo, so the table is reproducible.

Position noise of a detected cluster centre (1 sigma, in the sensor's range / azimuth / vertical axes, rotated to world):

* along the range: the per-point range noise averaged over ``N`` points, plus the depth spread of the visible front
  half of the target (uniform over ``span/2``: ``span / (2 sqrt 12)``);
* across (azimuth): the azimuth quantisation ``d * step / sqrt 12``, plus the horizontal beam footprint;
* vertical: where the crossing beams sit on the target is unknown, uniform over the target height: ``h / sqrt 12``;
* plus the ownship pose uncertainty (position sigma and attitude sigma times range), folded in as the issue asks.

``noise_sigma_m`` replaces all of that by an isotropic sigma (the tracking issue's figures use 0.2 m).

Target sizes (manufacturer figures; silhouette widths are motor-to-motor spans seen side-on):

* ``phantom4``: DJI Phantom 4, 0.35 m diagonal span, 0.09 m body shell (fill 0.7 for arms and motors between shell
  and rotors) over 0.105 m of gimbal and landing legs (fill 0.15), overall height 0.196 m as in the datasheet;
* ``mavic``: DJI Mavic Pro, 0.335 m diagonal, 0.083 m tall unfolded; side-on silhouette 0.30 m, fill 0.6;
* ``tello``: Ryze Tello, 0.098 x 0.0925 x 0.041 m (with prop guards); fill 0.6.

The model is *not* tuned to the thesis figures (Phantom 4 consistently detected to 6.5 m, Mavic to 4.2 m, Tello not
at all), and it does not reproduce them. With ``min_points = 5`` and the relative elevation uniform in the field of
view, Pd >= 0.9 holds to 3.2 m (Phantom 4), 2.7 m (Mavic) and 1.3 m (Tello); Pd >= 0.5 to 5.8, 5.0 and 2.4 m. The
vertical gap between beams (``d tan 2 deg`` = 0.23 m at 6.5 m) decides almost everything: a single crossing beam
already gives more than 5 returns from a 0.3 m silhouette out to 15 m, so Pd(d) is roughly the fraction of the beam gap
covered by the target height. In a fixed geometry (a hovering target, as in the thesis's trials) detection is instead
all or nothing: a target centred on a beam is seen far beyond 6.5 m, one between two beams not even at 3 m. The
ordering of the three drones is reproduced; the thesis's Tello result (never seen) is not: the model sees it up to
about 1.3 m, where its 4 cm body still spans a 2 deg beam gap, so geometry alone does not explain the thesis's miss
(a larger minimum cluster size or the Tello's low reflectivity might; neither is modelled). ``saa bench detect`` prints both side by side.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from pydantic import Field, model_validator

from hw.config_base import StrictConfig
from hw.errors import SaaError
from hw.rig import LidarModel
from saa_perception.types import Detection

__all__ = [
    "DEFAULT_TARGETS",
    "CameraModelConfig",
    "DetectionModel",
    "DetectionModelConfig",
    "DetectionModelError",
    "Slab",
    "TargetSpec",
]


class DetectionModelError(SaaError, ValueError):
    """Bad input to the detection model (shapes, non-finite values, unknown target, times out of order)."""


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


class Slab(_Strict):
    """One horizontal layer of a target: vertical extent (m), side-on silhouette width (m), returning fraction."""

    height_m: float = Field(gt=0)
    width_m: float = Field(gt=0)
    fill: float = Field(1.0, gt=0, le=1)


class TargetSpec(_Strict):
    """A target as slabs stacked from the top down; the target centre is the middle of the whole stack."""

    name: str
    span_m: float = Field(gt=0, description="largest horizontal size, sets the depth spread of the returns")
    slabs: tuple[Slab, ...]

    @model_validator(mode="after")
    def _nonempty(self):
        if not self.slabs:
            raise ValueError(f"target {self.name!r}: needs at least one slab")
        return self

    @property
    def height_m(self) -> float:
        return float(sum(s.height_m for s in self.slabs))

    def slab_bounds(self) -> np.ndarray:
        """(S, 2) [z_lo, z_hi] of each slab relative to the target centre (m)."""
        h = np.array([s.height_m for s in self.slabs])
        top = 0.5 * h.sum() - np.concatenate([[0.0], np.cumsum(h)[:-1]])
        return np.stack([top - h, top], axis=1)


DEFAULT_TARGETS: dict[str, TargetSpec] = {
    "phantom4": TargetSpec(
        name="phantom4",
        span_m=0.35,
        slabs=(Slab(height_m=0.09, width_m=0.35, fill=0.7), Slab(height_m=0.105, width_m=0.30, fill=0.15)),
    ),
    "mavic": TargetSpec(name="mavic", span_m=0.335, slabs=(Slab(height_m=0.083, width_m=0.30, fill=0.6),)),
    "tello": TargetSpec(name="tello", span_m=0.098, slabs=(Slab(height_m=0.041, width_m=0.098, fill=0.6),)),
}


class CameraModelConfig(_Strict):
    """A forward camera that judges each LIDAR detection, as :mod:`saa_perception.camera_confirm` does on real frames:
    a detection whose true source is inside the field of view and spans enough pixels is camera-confirmed with
    ``p_confirm_true`` (the intruder) or ``p_confirm_false`` (clutter: the box then holds whatever is behind it).

    The camera looks along the ownship's heading, level (body tilt ignored). Defaults: the thesis rig's 720p webcam
    (about 70 x 40 deg field of view, 1280 px wide). The default rates are what ``saa bench camera`` measured for
    :mod:`saa_perception.camera_confirm` at this camera's scale (``--scale 0.4332``; drone silhouettes drawn into the
    real LIDAR-camera pair's image, 300 trials per range from 4 to 15 m, seed 0), with the local-background test:
    a dark and a light Phantom 4 confirmed 78 % and 44 % of the time at a 0 s scan-to-frame offset, 74 % and 42 % at
    17 ms (a 30 Hz webcam's worst; a light drone against the sky is confirmed only 6-7 % of the time), so 0.6 for a
    drone of either shade; boxes where no drone is: 1.0 % and 1.5 % confirmed. (The former ring test: 2-4 % true.)"""

    half_hfov_deg: float = Field(35.0, gt=0, lt=90, description="half the horizontal field of view, deg")
    half_vfov_deg: float = Field(20.0, gt=0, lt=90, description="half the vertical field of view, deg")
    width_px: int = Field(1280, ge=16, description="image width, px (with half_hfov_deg: the focal length)")
    min_span_px: float = Field(
        4.0, gt=0, description="fewest pixels the target's span must cover to be confirmable (camera_confirm's "
        "min_blob_px)"
    )
    p_confirm_true: float = Field(0.6, ge=0, le=1, description="confirmation rate of an intruder detection in view")
    p_confirm_false: float = Field(0.012, ge=0, le=1, description="confirmation rate of a clutter detection in view")

    @property
    def focal_px(self) -> float:
        return 0.5 * self.width_px / math.tan(math.radians(self.half_hfov_deg))


class DetectionModelConfig(_Strict):
    """Parameters of :class:`DetectionModel` (defaults: the thesis rig's VLP-16 Puck LITE)."""

    lidar: LidarModel = LidarModel()
    min_points: int = Field(5, ge=1, description="returns a cluster needs to be reported (k)")
    beam_divergence_h_rad: float = Field(3.0e-3, ge=0, description="VLP-16 datasheet, horizontal")
    beam_divergence_v_rad: float = Field(1.5e-3, ge=0, description="VLP-16 datasheet, vertical")
    attitude_jitter_deg: float = Field(0.3, ge=0, description="per-scan ownship pitch wobble (1 sigma)")
    ownship_pos_sigma_m: float = Field(0.05, ge=0, description="localisation uncertainty folded into R")
    ownship_att_sigma_rad: float = Field(math.radians(0.5), ge=0, description="attitude uncertainty folded into R")
    noise_sigma_m: float | None = Field(None, gt=0, description="isotropic override of the geometric noise model")
    clutter_rate: float = Field(0.02, ge=0, description="expected false detections per scan (Poisson)")
    clutter_radius_m: float = Field(8.0, gt=0, description="clutter appears uniformly within this range")
    clutter_sigma_m: float = Field(0.15, gt=0, description="reported position sigma of a clutter detection")
    camera: CameraModelConfig | None = Field(
        None, description="a forward camera confirming detections (None: no camera, no detection is confirmed)"
    )
    mc_samples: int = Field(4000, ge=100, description="Monte-Carlo samples per range in pd()")
    seed: int = Field(7, ge=0)
    targets: dict[str, TargetSpec] = Field(default_factory=lambda: dict(DEFAULT_TARGETS))


class DetectionModel:
    """VLP-16 detection of small drones: ``pd`` per range, ``simulate`` detections along a flight (see module doc)."""

    def __init__(self, config: DetectionModelConfig | None = None) -> None:
        self.config = config or DetectionModelConfig()
        self._tan_beams = np.tan(np.radians(np.asarray(self.config.lidar.elevations_deg, dtype=float)))

    # ------------------------------------------------------------------ geometry
    def target(self, target: str | TargetSpec) -> TargetSpec:
        """Resolve a target name (``phantom4``, ``mavic``, ``tello`` or a configured one)."""
        if isinstance(target, TargetSpec):
            return target
        try:
            return self.config.targets[target]
        except KeyError:
            known = ", ".join(sorted(self.config.targets))
            raise DetectionModelError(f"unknown target {target!r} (known: {known})") from None

    def _possible_returns(
        self, spec: TargetSpec, d_m: np.ndarray, dz_m: np.ndarray, pitch_rad: np.ndarray, phase: np.ndarray
    ) -> np.ndarray:
        """(M, S) azimuth samples falling on each slab, for M geometries (horizontal distance, relative height)."""
        cfg = self.config
        bounds = spec.slab_bounds()  # (S, 2)
        # beam heights at the target distance, relative to the target centre: (M, B)
        tan_b = np.tan(np.arctan(self._tan_beams)[None, :] + pitch_rad[:, None])
        zb = d_m[:, None] * tan_b - dz_m[:, None]
        half_fp = 0.5 * d_m * cfg.beam_divergence_v_rad
        lo = bounds[None, None, :, 0] - half_fp[:, None, None]
        hi = bounds[None, None, :, 1] + half_fp[:, None, None]
        crossing = (zb[:, :, None] >= lo) & (zb[:, :, None] <= hi)  # (M, B, S)
        widths = np.array([s.width_m for s in spec.slabs])
        ang = 2.0 * np.arctan(0.5 * widths[None, :] / d_m[:, None]) + cfg.beam_divergence_h_rad
        n_az = np.floor(ang / math.radians(cfg.lidar.azimuth_step_deg) + phase[:, None])  # (M, S)
        return crossing.sum(axis=1) * n_az

    def _draw_hits(self, spec: TargetSpec, possible: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        p_ret = np.array([s.fill for s in spec.slabs]) * (1.0 - self.config.lidar.dropout_prob)
        return rng.binomial(possible.astype(np.int64), p_ret[None, :]).sum(axis=1)

    def expected_points(self, range_m: float, target: str | TargetSpec) -> float:
        """Mean number of returns from ``target`` at ``range_m`` (m), over a random relative elevation in the FOV."""
        spec = self.target(target)
        d, dz, pitch, phase = self._mc_geometry(range_m)
        possible = self._possible_returns(spec, d, dz, pitch, phase)
        p_ret = np.array([s.fill for s in spec.slabs]) * (1.0 - self.config.lidar.dropout_prob)
        return float((possible * p_ret[None, :]).sum(axis=1).mean())

    def _mc_geometry(self, range_m: float):
        cfg = self.config
        if not (np.isfinite(range_m) and range_m > 0):
            raise DetectionModelError(f"pd: range_m must be a positive finite number, got {range_m!r}")
        rng = np.random.default_rng(cfg.seed)
        m = cfg.mc_samples
        el = np.radians(rng.uniform(cfg.lidar.elevations_deg[0], cfg.lidar.elevations_deg[-1], m))
        d = np.full(m, range_m) * np.cos(el)
        dz = range_m * np.sin(el)
        pitch = rng.normal(0.0, math.radians(cfg.attitude_jitter_deg), m)
        return d, dz, pitch, rng.uniform(0.0, 1.0, m)

    def pd(self, range_m: float, target: str | TargetSpec) -> float:
        """Probability (0..1) that ``target`` at ``range_m`` (m, slant) gives ``>= min_points`` returns in one scan.

        Averaged over a relative elevation uniform in the vertical field of view, the scan's azimuth phase and the
        attitude jitter (fixed-seed Monte Carlo, ``mc_samples`` draws). Outside [min_range, max_range]: 0.
        """
        cfg = self.config
        d, dz, pitch, phase = self._mc_geometry(range_m)
        if range_m < cfg.lidar.min_range_m or range_m > cfg.lidar.max_range_m:
            return 0.0
        spec = self.target(target)
        possible = self._possible_returns(spec, d, dz, pitch, phase)
        hits = self._draw_hits(spec, possible, np.random.default_rng(cfg.seed + 1))
        return float(np.mean(hits >= cfg.min_points))

    def pd_table(self, ranges_m: Sequence[float], targets: Sequence[str] = ("phantom4", "mavic", "tello")):
        """``{target: [pd at each range]}`` for a printed table."""
        return {t: [self.pd(float(r), t) for r in ranges_m] for t in targets}

    def consistent_range_m(self, target: str | TargetSpec, pd_min: float = 0.9, step_m: float = 0.1) -> float:
        """Largest range (m) up to which Pd stays >= ``pd_min`` on a ``step_m`` grid from the minimum range (the
        thesis's "consistently detected to"); 0 when not even the minimum range reaches it."""
        r = max(self.config.lidar.min_range_m, step_m)
        last = 0.0
        while r <= self.config.lidar.max_range_m and self.pd(r, target) >= pd_min:
            last = r
            r += step_m
        return float(round(last, 6))

    # ------------------------------------------------------------------ noise
    def position_cov(self, rel_world_m: np.ndarray, n_points: np.ndarray, spec: TargetSpec) -> np.ndarray:
        """(M, 3, 3) world covariance (m^2) of detected cluster centres at relative positions ``rel_world_m``."""
        cfg = self.config
        rel = np.atleast_2d(np.asarray(rel_world_m, dtype=float))
        m = rel.shape[0]
        if cfg.noise_sigma_m is not None:
            return np.broadcast_to(np.eye(3) * cfg.noise_sigma_m**2, (m, 3, 3)).copy()
        r = np.linalg.norm(rel, axis=1)
        d = np.maximum(np.linalg.norm(rel[:, :2], axis=1), 1e-6)
        n = np.maximum(np.asarray(n_points, dtype=float).reshape(-1), 1.0)
        att = (cfg.ownship_att_sigma_rad * r) ** 2
        var_r = cfg.lidar.range_noise_m**2 / n + (spec.span_m / (2.0 * math.sqrt(12.0))) ** 2
        var_a = (d * math.radians(cfg.lidar.azimuth_step_deg)) ** 2 / 12.0 + (d * cfg.beam_divergence_h_rad) ** 2 / 12.0
        var_v = spec.height_m**2 / 12.0
        # unit vectors: radial (horizontal), azimuthal, vertical; the small elevation tilt is ignored on purpose
        er = np.c_[rel[:, 0] / d, rel[:, 1] / d, np.zeros(m)]
        ea = np.c_[-er[:, 1], er[:, 0], np.zeros(m)]
        ez = np.tile([0.0, 0.0, 1.0], (m, 1))
        cov = (
            (var_r + att)[:, None, None] * er[:, :, None] * er[:, None, :]
            + (var_a + att)[:, None, None] * ea[:, :, None] * ea[:, None, :]
            + (var_v + att)[:, None, None] * ez[:, :, None] * ez[:, None, :]
        )
        return cov + np.eye(3)[None] * cfg.ownship_pos_sigma_m**2

    # ------------------------------------------------------------------ simulation
    def simulate(
        self,
        truth_positions_world: np.ndarray,
        t_ns: np.ndarray,
        ownship_positions_world: np.ndarray,
        rng: np.random.Generator,
        target: str | TargetSpec = "phantom4",
        pd_override: float | None = None,
        ownship_yaw_rad: np.ndarray | None = None,
        camera_rng: np.random.Generator | None = None,
    ) -> list[list[Detection]]:
        """Detections per scan (one list per time, clutter included) of a target flying ``truth_positions_world``.

        truth_positions_world, ownship_positions_world: (T, 3) world positions (m) of the target centre and of the
        LIDAR (level, body axes along world axes); t_ns: (T,) strictly increasing scan times (ns).
        pd_override: when given, the geometric detection test is replaced by a Bernoulli(pd_override) draw (the
        noise model and clutter stay), for runs that isolate the tracker from the sensor's blind spots.
        ownship_yaw_rad: (T,) heading (rad, ENU) the camera looks along; needed with ``config.camera``, which then
        sets ``camera_confirmed`` on each detection (drawn from ``camera_rng``, default ``rng``: a separate generator
        leaves the LIDAR draws the same with and without the camera).
        """
        truth = self._check_positions("truth_positions_world", truth_positions_world)
        own = self._check_positions("ownship_positions_world", ownship_positions_world)
        t = np.asarray(t_ns)
        if t.ndim != 1 or t.shape[0] != truth.shape[0] or own.shape != truth.shape:
            raise DetectionModelError(
                f"simulate: t_ns {t.shape}, truth {truth.shape} and ownship {own.shape} must agree in length"
            )
        if not np.issubdtype(t.dtype, np.integer):
            raise DetectionModelError(f"simulate: t_ns must be integer nanoseconds, got dtype {t.dtype}")
        if t.size > 1 and np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0)) + 1
            raise DetectionModelError(f"simulate: t_ns not strictly increasing at index {i} ({t[i - 1]} -> {t[i]})")
        if pd_override is not None and not 0.0 <= pd_override <= 1.0:
            raise DetectionModelError(f"simulate: pd_override must be in [0, 1], got {pd_override}")
        cfg = self.config
        yaw = None
        if cfg.camera is not None:
            if ownship_yaw_rad is None:
                raise DetectionModelError("simulate: the camera model needs ownship_yaw_rad (the heading it looks along)")
            yaw = np.asarray(ownship_yaw_rad, dtype=float).reshape(-1)
            if yaw.shape[0] != truth.shape[0] or not np.all(np.isfinite(yaw)):
                raise DetectionModelError(
                    f"simulate: ownship_yaw_rad must be {truth.shape[0]} finite headings, got shape {yaw.shape}"
                )
        spec = self.target(target)
        n = truth.shape[0]
        rel = truth - own
        r = np.linalg.norm(rel, axis=1)
        d = np.maximum(np.linalg.norm(rel[:, :2], axis=1), 1e-6)
        pitch = rng.normal(0.0, math.radians(cfg.attitude_jitter_deg), n)
        possible = self._possible_returns(spec, d, rel[:, 2], pitch, rng.uniform(0.0, 1.0, n))
        hits = self._draw_hits(spec, possible, rng)
        in_range = (r >= cfg.lidar.min_range_m) & (r <= cfg.lidar.max_range_m)
        if pd_override is None:
            detected = in_range & (hits >= cfg.min_points)
        else:
            detected = rng.uniform(size=n) < pd_override
            hits = np.maximum(hits, cfg.min_points)
        cov = self.position_cov(rel, hits, spec)
        chol = np.linalg.cholesky(cov)
        noisy = truth + np.einsum("nij,nj->ni", chol, rng.standard_normal((n, 3)))
        n_clutter = rng.poisson(cfg.clutter_rate, n)
        out: list[list[Detection]] = []
        ext = np.array([spec.span_m, spec.span_m, spec.height_m])
        for k in range(n):  # one loop per scan (10 Hz), not per point: building records is inherently per item
            scan: list[Detection] = []
            if detected[k]:
                scan.append(
                    Detection(
                        t_ns=int(t[k]),
                        position_world_m=noisy[k],
                        cov_world_m2=cov[k],
                        position_body_m=noisy[k] - own[k],
                        extent_m=ext,
                        n_points=int(hits[k]),
                        range_m=float(r[k]),
                        source="lidar-sim",
                    )
                )
            for _ in range(int(n_clutter[k])):
                scan.append(self._clutter(int(t[k]), own[k], rng))
            if yaw is not None and scan:
                scan = self._camera_verdicts(scan, rel[k], spec, float(yaw[k]), camera_rng or rng)
            out.append(scan)
        return out

    def _camera_verdicts(
        self, scan: list[Detection], rel_true: np.ndarray, spec: TargetSpec, yaw: float, rng: np.random.Generator
    ) -> list[Detection]:
        """``scan`` with ``camera_confirmed`` drawn per detection (see :class:`CameraModelConfig`): the intruder's
        detection is judged where the intruder truly is (``rel_true``, from the LIDAR), clutter where it was put."""
        cam = self.config.camera
        out = []
        for d in scan:
            real = d.source == "lidar-sim"
            rel = rel_true if real else d.position_body_m
            dist = float(np.linalg.norm(rel))
            az = (math.atan2(rel[1], rel[0]) - yaw + math.pi) % (2.0 * math.pi) - math.pi
            el = math.atan2(rel[2], math.hypot(rel[0], rel[1]))
            span_px = cam.focal_px * spec.span_m / max(dist, 1e-6)
            in_view = abs(az) <= math.radians(cam.half_hfov_deg) and abs(el) <= math.radians(cam.half_vfov_deg)
            p = cam.p_confirm_true if real else cam.p_confirm_false
            u = rng.uniform()  # one draw per detection whatever the geometry: the stream does not depend on it
            if in_view and (span_px >= cam.min_span_px or not real) and u < p:
                d = replace(d, camera_confirmed=True)
            out.append(d)
        return out

    def _clutter(self, t_ns: int, own: np.ndarray, rng: np.random.Generator) -> Detection:
        cfg = self.config
        # uniform in a horizontal disc around the ownship, within the vertical field of view
        rad = cfg.clutter_radius_m * math.sqrt(rng.uniform(cfg.lidar.min_range_m**2 / cfg.clutter_radius_m**2, 1.0))
        az = rng.uniform(-math.pi, math.pi)
        el = math.radians(rng.uniform(cfg.lidar.elevations_deg[0], cfg.lidar.elevations_deg[-1]))
        rel = np.array([rad * math.cos(az), rad * math.sin(az), rad * math.tan(el)])
        return Detection(
            t_ns=t_ns,
            position_world_m=own + rel,
            cov_world_m2=np.eye(3) * cfg.clutter_sigma_m**2,
            position_body_m=rel,
            extent_m=np.full(3, 0.2),
            n_points=cfg.min_points,
            range_m=float(np.linalg.norm(rel)),
            source="clutter-sim",
        )

    @staticmethod
    def _check_positions(name: str, a) -> np.ndarray:
        arr = np.asarray(a, dtype=float)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise DetectionModelError(f"simulate: {name} must have shape (T, 3), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            i = int(np.argmax(~np.all(np.isfinite(arr), axis=1)))
            raise DetectionModelError(f"simulate: {name} has a non-finite position at index {i}")
        return arr
