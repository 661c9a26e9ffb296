"""How often camera confirmation (:mod:`saa_perception.camera_confirm`) says yes, on a real image: the false rate
(a drone-sized LIDAR box where there is no drone) and the true rate (a box around a drone drawn into the image), per
range and per scan-to-frame offset. The figures parametrise the encounter simulator's camera model.

**The background is real, the target is synthetic.** Every box is judged on the real photo of the LIDAR-camera pair
(an urban street: sky, buildings, poles, traffic lights, trees, asphalt); the "true" target is a Phantom 4 silhouette
*drawn* into a copy of that photo (:func:`draw_drone`), not a photographed drone. So the true rate measures the test's
geometry and contrast against real backgrounds, not a real drone's look (specular white plastic, spinning props,
motion blur, the camera's noise and compression on the target are not modelled beyond a little noise and blur).

One trial at range ``r`` (m, from the camera) and offset ``dt`` (s, ``t_frame - t_scan``), world = the LIDAR frame
(the camera at its calibrated pose ``T_world_cam``; the LIDAR on a car is close to level, so world z is up):

1. a pixel uniform over the image; the drone's true centre at the scan time is on its (undistorted) ray at ``r``;
2. the detection: that centre plus noise drawn from the detection model's covariance for it as seen from the
   LIDAR at the world origin (:meth:`saa_perception.detection_model.DetectionModel.position_cov` with its
   ``min_points`` returns, the model's widest), drone-sized extent (span x span x height of ``DEFAULT_TARGETS["phantom4"]``), stamped ``dt`` before the
   frame. A placement whose grown box (:func:`saa_perception.camera_confirm.grown_box`) does not lie wholly inside the
   image is drawn again: the rates are *given the target in view*, which the simulator decides by its own geometry;
3. false trial: ``confirm_in_image`` on the unaltered image;
4. true trials: the drone, moved by ``v * dt`` (horizontal heading uniform, speed uniform up to the confirmation's
   ``max_target_speed_mps``), yaw uniform, pitch and roll uniform within ``max_tilt_deg``, drawn dark and light
   grey into the image, then the same confirmation of the same detection.

The dt values share their placements (the same random stream, redrawn only where a grown box leaves the image), and
the three trials of one placement share the box, so differences between columns are not sampling noise of the
placement. Verdicts other than "confirmed" and "no_compact_blob" (no background ring, not in view) are not judged
and are counted apart. Pure: numpy and OpenCV arithmetic; the optional ``timer`` is the only clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from hw.errors import SaaError
from saa_perception.camera_confirm import confirm_in_image, grown_box
from saa_perception.config import CameraConfirmConfig, FusionConfig
from saa_perception.detection_model import DEFAULT_TARGETS, DetectionModel
from saa_perception.fusion import CameraIntrinsics
from saa_perception.types import Detection

__all__ = [
    "DARK_BGR",
    "LIGHT_BGR",
    "PHANTOM4_EXTENT_M",
    "CameraRatesError",
    "confirm_rates",
    "draw_drone",
    "phantom4_parts",
    "scale_camera",
    "trim_dead_border",
    "wilson_interval",
]

_P4 = DEFAULT_TARGETS["phantom4"]
PHANTOM4_EXTENT_M = (_P4.span_m, _P4.span_m, _P4.height_m)  # (x, y, z) m: what a LIDAR box of a Phantom 4 spans
DARK_BGR = (40, 40, 40)  # a dark grey airframe
LIGHT_BGR = (190, 190, 190)  # white plastic in daylight shade (the Phantom 4's own colour)
_JUDGED = ("confirmed", "no_compact_blob")
_FRAME_T_NS = 1_000_000_000
_SUPERSAMPLE = 4  # sub-pixel coverage of the drawn silhouette (anti-aliased edges)


class CameraRatesError(SaaError):
    """Bad input to the camera confirmation rate measurement."""


# ------------------------------------------------------------------------------------------------- the target
def _box_pts(p0, p1, width_m: float, height_m: float) -> np.ndarray:
    """8 corners of a bar from ``p0`` to ``p1`` (m) with a horizontal width and a vertical height (m)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    d = p1 - p0
    side = np.cross([0.0, 0.0, 1.0], d)
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-9 else np.array([0.0, 1.0, 0.0])
    up = np.cross(d, side)
    up = up / np.linalg.norm(up)
    offs = [sw * width_m / 2 * side + sh * height_m / 2 * up for sw in (-1, 1) for sh in (-1, 1)]
    return np.array([p + o for p in (p0, p1) for o in offs])


def _ellipsoid_pts(centre, semi_m, n: int = 12) -> np.ndarray:
    """Points on an ellipsoid's surface (m): the convex hull of their projection is its silhouette."""
    th, ph = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    unit = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1).reshape(-1, 3)
    return np.asarray(centre, float) + unit * np.asarray(semi_m, float)


def _cylinder_pts(centre_xy, radius_m: float, z0: float, z1: float, n: int = 16) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.c_[centre_xy[0] + radius_m * np.cos(a), centre_xy[1] + radius_m * np.sin(a)]
    return np.vstack([np.c_[ring, np.full(n, z0)], np.c_[ring, np.full(n, z1)]])


def phantom4_parts() -> tuple[np.ndarray, ...]:
    """A DJI Phantom 4 as convex parts, each an (N, 3) vertex set in its body frame (FLU, m; origin at the middle of
    its 0.196 m height): shell, four arms and motors on a 0.35 m diagonal, gimbal camera, four gear legs, two skids.

    Propellers are left out (spinning, they are a faint blur): the silhouette is on the small side. Side-on it covers
    about 0.025-0.03 m^2, which matches the fill of the detection model's Phantom 4 slabs (0.09 m x 0.35 m at 70 % +
    0.105 m x 0.30 m at 15 % = 0.027 m^2)."""
    r = _P4.span_m / 2 / math.sqrt(2)  # motor x and y on the 0.35 m diagonal
    motors = [(sx * r, sy * r) for sx in (-1, 1) for sy in (-1, 1)]
    parts = [_ellipsoid_pts((0.0, 0.0, 0.045), (0.10, 0.085, 0.04))]  # shell, z 0.005 .. 0.085
    parts += [_box_pts((0.0, 0.0, 0.05), (mx, my, 0.05), 0.035, 0.03) for mx, my in motors]  # arms
    parts += [_cylinder_pts((mx, my), 0.014, 0.04, 0.098) for mx, my in motors]  # motors with prop hubs
    parts.append(_ellipsoid_pts((0.07, 0.0, -0.01), (0.03, 0.03, 0.03)))  # gimbal camera under the nose
    for sy in (-1, 1):
        parts += [_box_pts((sx * 0.05, sy * 0.07, 0.01), (sx * 0.06, sy * 0.105, -0.092), 0.012, 0.012)
                  for sx in (-1, 1)]  # legs, splayed outwards
        parts.append(_box_pts((-0.09, sy * 0.105, -0.092), (0.09, sy * 0.105, -0.092), 0.012, 0.012))  # skid
    return tuple(parts)


_PARTS = phantom4_parts()


def _rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    cy, sy, cp, sp, cr, sr = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def _project(pc: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    obj = np.ascontiguousarray(pc.reshape(-1, 1, 3))
    if intr.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(obj, np.zeros((3, 1)), np.zeros((3, 1)), intr.K, intr.dist)
    else:
        uv, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), intr.K, intr.dist)
    return uv.reshape(-1, 2)


def _silhouette(
    T_cam_world: np.ndarray, intr: CameraIntrinsics, position_world_m, R_world_drone: np.ndarray, blur_px: float
) -> tuple[int, int, np.ndarray] | None:
    """(u0, v0, alpha): the drone's pixel coverage in [0, 1] on the patch at column u0, row v0; None when not in
    front of the camera or wholly outside the image."""
    c = np.asarray(position_world_m, float)
    pcs = [(c + p @ R_world_drone.T) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3] for p in _PARTS]
    if min(float(p[:, 2].min()) for p in pcs) <= 0.05:
        return None
    uvs = [_project(p, intr) for p in pcs]
    allp = np.vstack(uvs)
    pad = 2 + int(math.ceil(3 * blur_px))
    u0, v0 = (np.floor(allp.min(axis=0)).astype(int) - pad).tolist()
    u1, v1 = (np.ceil(allp.max(axis=0)).astype(int) + pad).tolist()
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, intr.width_px - 1), min(v1, intr.height_px - 1)
    if u1 < u0 or v1 < v0:
        return None
    s = _SUPERSAMPLE
    mask = np.zeros(((v1 - v0 + 1) * s, (u1 - u0 + 1) * s), np.uint8)
    for uv in uvs:
        # pixel centres of the supersampled grid: full-resolution pixel k spans [k - 0.5, k + 0.5)
        ss = (uv - (u0, v0) + 0.5) * s - 0.5
        hull = cv2.convexHull(np.round(ss).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 255)
    alpha = cv2.resize(mask, (u1 - u0 + 1, v1 - v0 + 1), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    if blur_px > 0:
        alpha = cv2.GaussianBlur(alpha, (0, 0), blur_px)
    return u0, v0, alpha


def _paint(image: np.ndarray, sil, bgr, noise_sigma: float, rng: np.random.Generator) -> None:
    """Composite the silhouette ``sil`` in ``bgr`` with per-pixel grey noise into ``image`` (in place)."""
    u0, v0, alpha = sil
    h, w = alpha.shape
    patch = image[v0 : v0 + h, u0 : u0 + w].astype(np.float32)
    colour = np.asarray(bgr, np.float32) + rng.normal(0.0, noise_sigma, (h, w, 1)).astype(np.float32)
    a = alpha[..., None] if patch.ndim == 3 else alpha
    col = colour if patch.ndim == 3 else colour.mean(axis=2)
    image[v0 : v0 + h, u0 : u0 + w] = np.clip(patch * (1 - a) + col * a + 0.5, 0, 255).astype(np.uint8)


def draw_drone(
    image: np.ndarray,
    T_world_cam: np.ndarray,
    intr: CameraIntrinsics,
    position_world_m,
    R_world_drone: np.ndarray | None = None,
    bgr: tuple[int, int, int] = DARK_BGR,
    noise_sigma: float = 6.0,
    blur_px: float = 0.5,
    seed: int = 0,
) -> np.ndarray:
    """A copy of ``image`` (uint8, BGR or mono, the camera's size) with the Phantom 4 silhouette of
    :func:`phantom4_parts` drawn at ``position_world_m`` (m) with attitude ``R_world_drone`` (3x3, default level, yaw
    0): every part projected through the calibrated lens (distortion included), filled at 4x supersampling, blurred
    by ``blur_px`` (px, 1 sigma: optics and focus), coloured ``bgr`` with per-pixel grey noise ``noise_sigma``."""
    intr.check_image(image, "draw_drone")
    out = np.array(image, dtype=np.uint8, copy=True)
    R = np.eye(3) if R_world_drone is None else np.asarray(R_world_drone, float)
    sil = _silhouette(np.linalg.inv(np.asarray(T_world_cam, float)), intr, position_world_m, R, blur_px)
    if sil is not None:
        _paint(out, sil, bgr, noise_sigma, np.random.default_rng(seed))
    return out


# ------------------------------------------------------------------------------------------------ the camera
def scale_camera(image: np.ndarray, intr: CameraIntrinsics, scale: float) -> tuple[np.ndarray, CameraIntrinsics]:
    """The image resampled by ``scale`` (area averaging) and the matching intrinsics: focal lengths and principal
    point scaled (pixel-centre convention), distortion unchanged (it acts on normalised coordinates). Emulates a
    camera of the same lens with fewer pixels (e.g. ``914 / fx`` for the rig's 720p webcam). The resampled image is
    cleaner than a real low-resolution sensor's (its noise is averaged away)."""
    if not (0 < scale <= 1):
        raise CameraRatesError(f"scale_camera: scale must be in (0, 1], got {scale}")
    intr.check_image(image, "scale_camera")
    if scale == 1:
        return image, intr
    w, h = max(1, round(intr.width_px * scale)), max(1, round(intr.height_px * scale))
    sx, sy = w / intr.width_px, h / intr.height_px
    K = np.array(intr.K, dtype=float)
    K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    small = cv2.resize(np.asarray(image), (w, h), interpolation=cv2.INTER_AREA)
    return small, CameraIntrinsics(K=K, dist=intr.dist, width_px=w, height_px=h, model=intr.model)


def trim_dead_border(
    image: np.ndarray, intr: CameraIntrinsics, dark_level: float = 20.0, max_lines: int = 8
) -> tuple[np.ndarray, CameraIntrinsics, dict[str, int]]:
    """Strip dead (black) rows and columns at the image's edges: the outermost line of a side goes while its mean
    grey level is below ``dark_level`` and the line inside it is brighter than twice that. Returns the trimmed image,
    the intrinsics of the trimmed image (principal point shifted by what went from the top and left) and the lines
    stripped per side. The real pair's ``0.png`` has a black last row and last column (mean grey 10 and 8, the lines
    inside 71 and 106). The former confirmation test took them as a dark background sample in its ring, and no
    dark drone near the bottom or right edge could differ from it; the present one drops thin lines from its
    background (measured on 0.png at fx 914: the same rates within sampling noise, trimmed or not), so trimming
    keeps the measurement about the scene rather than about one sensor's border."""
    intr.check_image(image, "trim_dead_border")
    g = np.asarray(image, np.float32)
    g = g.mean(axis=2) if g.ndim == 3 else g
    cut = {"top": 0, "bottom": 0, "left": 0, "right": 0}

    def line(side: str, k: int) -> float:
        h, w = g.shape
        r0, r1, c0, c1 = cut["top"], h - cut["bottom"], cut["left"], w - cut["right"]
        if side in ("top", "bottom"):
            row = r0 + k if side == "top" else r1 - 1 - k
            return float(g[row, c0:c1].mean())
        col = c0 + k if side == "left" else c1 - 1 - k
        return float(g[r0:r1, col].mean())

    for side in cut:
        while cut[side] < max_lines and line(side, 0) < dark_level and line(side, 1) > 2 * dark_level:
            cut[side] += 1
    h, w = g.shape
    out = np.ascontiguousarray(np.asarray(image)[cut["top"] : h - cut["bottom"], cut["left"] : w - cut["right"]])
    K = np.array(intr.K, dtype=float)
    K[0, 2] -= cut["left"]
    K[1, 2] -= cut["top"]
    trimmed = CameraIntrinsics(K=K, dist=intr.dist, width_px=out.shape[1], height_px=out.shape[0], model=intr.model)
    return out, trimmed, cut


def _ray_cam(u: float, v: float, intr: CameraIntrinsics) -> np.ndarray:
    """Unit ray (camera frame) through pixel (u, v) of the distorted image."""
    pt = np.array([[[u, v]]], dtype=np.float64)
    if intr.model == "fisheye":
        xy = cv2.fisheye.undistortPoints(pt, intr.K, intr.dist).reshape(2)
    else:
        xy = cv2.undistortPoints(pt, intr.K, intr.dist).reshape(2)
    ray = np.array([xy[0], xy[1], 1.0])
    return ray / np.linalg.norm(ray)


# --------------------------------------------------------------------------------------------- the statistics
def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate k / n (95 % for z = 1.96); (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, mid - half)), (1.0 if k == n else min(1.0, mid + half))


class _Tally:
    """Verdicts of one kind of trial: judged / confirmed, split above and below the camera's horizon."""

    def __init__(self) -> None:
        self.n = {"above": [0, 0], "below": [0, 0]}  # side -> [judged, confirmed]
        self.other: dict[str, int] = {}

    def add(self, reason: str, above: bool) -> None:
        if reason not in _JUDGED:
            self.other[reason] = self.other.get(reason, 0) + 1
            return
        c = self.n["above" if above else "below"]
        c[0] += 1
        c[1] += reason == "confirmed"

    def merge(self, other: _Tally) -> None:
        for side in self.n:
            self.n[side][0] += other.n[side][0]
            self.n[side][1] += other.n[side][1]
        for k, v in other.other.items():
            self.other[k] = self.other.get(k, 0) + v

    def as_dict(self) -> dict:
        judged = self.n["above"][0] + self.n["below"][0]
        conf = self.n["above"][1] + self.n["below"][1]
        lo, hi = wilson_interval(conf, judged)
        sides = {s: {"judged": j, "confirmed": c, "rate": c / j if j else float("nan")} for s, (j, c) in self.n.items()}
        return {"judged": judged, "confirmed": conf, "rate": conf / judged if judged else float("nan"),
                "ci95": (lo, hi), "by_side": sides, "not_judged": dict(sorted(self.other.items()))}


# --------------------------------------------------------------------------------------------- the measurement
def _judge(frame, det, T_wc, intr, dt, cfg, fcfg, timer, times: list) -> str:
    """The verdict's reason for ``det`` in ``frame`` (taken ``dt`` s after it); its time appended to ``times``."""
    t0 = timer() if timer is not None else 0.0
    res = confirm_in_image(det, frame, T_wc, intr, dt, cfg, fcfg, frame_t_ns=_FRAME_T_NS)
    if timer is not None:
        times.append(timer() - t0)
    return res.reason


def confirm_rates(
    image: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_world_cam: np.ndarray | None = None,
    ranges_m: Sequence[float] = (4.0, 6.0, 8.0, 10.0, 12.0, 15.0),
    dts_s: Sequence[float] = (0.0, 0.017),
    trials: int = 300,
    seed: int = 0,
    extent_m: Sequence[float] = PHANTOM4_EXTENT_M,
    colours: Sequence[tuple[str, tuple[int, int, int]]] = (("dark", DARK_BGR), ("light", LIGHT_BGR)),
    config: CameraConfirmConfig | None = None,
    fusion: FusionConfig | None = None,
    max_tilt_deg: float = 15.0,
    noise_sigma: float = 6.0,
    blur_px: float = 0.5,
    detection_noise: bool = True,
    timer: Callable[[], float] | None = None,
    progress: Callable[[], None] | None = None,
) -> dict:
    """False- and true-confirmation rates of :func:`confirm_in_image` on ``image`` (see the module docstring).

    image: uint8 BGR or mono of the camera's size. T_world_cam: the camera pose (4x4, default identity) in the
    frame of the LIDAR that made the detections (its origin; z up, as the detection covariance assumes). ranges_m: target ranges from the camera (m). dts_s: scan-to-
    frame offsets (s). trials: boxes placed wholly in the image per (range, dt). extent_m: the detection's world
    extent (m). colours: (name, BGR) of the drawn drone. max_tilt_deg: the drone's pitch and roll are uniform within
    it. detection_noise: the detection's offset from the drone is drawn from its covariance; False: the detection
    is at the drone (its box still grown by the covariance), which isolates the image test. timer: a clock in
    seconds (e.g. ``time.perf_counter``) to time each confirmation; none: no timing. progress: called after each
    (range, dt) cell.

    Returns ``{"cells": [...], "totals": [...], ...}``: per cell ``range_m, dt_s, span_px`` (nominal projected span),
    ``placed, redrawn`` (placements drawn again because their box left the image), ``false`` and ``true[colour]``
    tallies (``judged, confirmed, rate, ci95`` (Wilson 95 %), ``by_side`` above / below the camera's horizon,
    ``not_judged`` by reason) and ``s_per_confirmation`` (NaN without a timer); per dt the same tallies over all
    ranges. Same inputs and seed, same result (but the times).
    """
    cfg = config or CameraConfirmConfig()
    fcfg = fusion or FusionConfig()
    intrinsics.check_image(image, "confirm_rates")
    if isinstance(trials, bool) or not isinstance(trials, int | np.integer) or trials < 1:
        raise CameraRatesError(f"confirm_rates: trials must be a positive integer, got {trials!r}")
    ranges = [float(r) for r in ranges_m]
    if not ranges or not all(math.isfinite(r) and r > fcfg.min_depth_m for r in ranges):
        raise CameraRatesError(f"confirm_rates: ranges_m must be finite and beyond min_depth_m {fcfg.min_depth_m} m, "
                               f"got {list(ranges_m)}")
    dts = [float(d) for d in dts_s]
    if not dts or not all(math.isfinite(d) and abs(d) <= cfg.max_time_offset_s for d in dts):
        raise CameraRatesError(f"confirm_rates: dts_s must be finite and within max_time_offset_s "
                               f"{cfg.max_time_offset_s} s (else no frame judges the detection), got {list(dts_s)}")
    ext = np.asarray(extent_m, float)
    if ext.shape != (3,) or not np.all(np.isfinite(ext)) or np.any(ext <= 0):
        raise CameraRatesError(f"confirm_rates: extent_m must be 3 positive sizes (m), got {list(extent_m)}")
    names = [n for n, _ in colours]
    if len(set(names)) != len(names):
        raise CameraRatesError(f"confirm_rates: colour names must differ, got {names}")
    T_wc = np.eye(4) if T_world_cam is None else np.asarray(T_world_cam, float)
    T_cw = np.linalg.inv(T_wc)
    cam_w = T_wc[:3, 3]
    dm = DetectionModel()
    n_pts = dm.config.min_points
    img = np.array(image, dtype=np.uint8, copy=True)  # painted in place and restored after each trial
    W, H = intrinsics.width_px, intrinsics.height_px
    tilt = math.radians(max_tilt_deg)
    vmax = cfg.max_target_speed_mps

    cells = []
    totals = {d: {"false": _Tally(), **{n: _Tally() for n in names}} for d in dts}
    for r in ranges:
        for dt in dts:
            # The same stream for every dt of this range (and independent of the other ranges listed): paired.
            rng = np.random.default_rng([int(seed), int(round(r * 1000))])
            false_t = _Tally()
            true_t = {n: _Tally() for n in names}
            redrawn = placed = 0
            times = []
            while placed < trials:
                u, v = rng.uniform(-0.5, W - 0.5), rng.uniform(-0.5, H - 0.5)
                z = rng.standard_normal(3)
                speed, heading = rng.uniform(0.0, vmax), rng.uniform(0.0, 2 * np.pi)
                yaw, pitch, roll = rng.uniform(0.0, 2 * np.pi), rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt)
                paint_seed = int(rng.integers(2**31))
                if redrawn > 200 * trials:
                    raise CameraRatesError(f"confirm_rates: a {r:g} m box grown for dt {dt:g} s almost never fits "
                                           f"in the {W}x{H} image; use longer ranges")
                truth = T_wc[:3, :3] @ (_ray_cam(u, v, intrinsics) * r) + cam_w
                rel = truth - cam_w
                cov = dm.position_cov(truth, np.array([n_pts]), _P4)[0]  # as the LIDAR at the origin sees it
                pos = truth + np.linalg.cholesky(cov + 1e-12 * np.eye(3)) @ z if detection_noise else truth
                det = Detection(_FRAME_T_NS - int(round(dt * 1e9)), pos, cov, position_body_m=pos, extent_m=ext,
                                n_points=n_pts, range_m=float(np.linalg.norm(pos)))
                box = grown_box(det, T_cw, intrinsics, dt, cfg, fcfg)
                if box is None or box[0] <= 0 or box[1] <= 0 or box[2] >= W - 1 or box[3] >= H - 1:
                    redrawn += 1
                    continue
                placed += 1
                above = bool(rel[2] > 0)  # judged against what lies above or below the camera's horizon

                args = (det, T_wc, intrinsics, dt, cfg, fcfg, timer, times)
                false_t.add(_judge(img, *args), above)
                moved = truth + dt * speed * np.array([math.cos(heading), math.sin(heading), 0.0])
                sil = _silhouette(T_cw, intrinsics, moved, _rotation_zyx(yaw, pitch, roll), blur_px)
                for k, (name, bgr) in enumerate(colours):
                    if sil is None:  # cannot happen for a box wholly in view; counted, not hidden
                        true_t[name].add("not_drawn", above)
                        continue
                    u0, v0, alpha = sil
                    h, w = alpha.shape
                    saved = img[v0 : v0 + h, u0 : u0 + w].copy()
                    _paint(img, sil, bgr, noise_sigma, np.random.default_rng([paint_seed, k]))
                    true_t[name].add(_judge(img, *args), above)
                    img[v0 : v0 + h, u0 : u0 + w] = saved
            totals[dt]["false"].merge(false_t)
            for n in names:
                totals[dt][n].merge(true_t[n])
            cells.append({
                "range_m": r, "dt_s": dt, "span_px": float(intrinsics.K[0, 0] * max(ext[0], ext[1]) / r),
                "placed": placed, "redrawn": redrawn, "false": false_t.as_dict(),
                "true": {n: true_t[n].as_dict() for n in names},
                "s_per_confirmation": float(np.mean(times)) if times else float("nan"),
            })
            if progress is not None:
                progress()
    return {
        "seed": int(seed), "trials": int(trials), "extent_m": ext.tolist(), "image_wh": (W, H),
        "fx_px": float(intrinsics.K[0, 0]), "colours": {n: list(b) for n, b in colours}, "cells": cells,
        "totals": [{"dt_s": d, "false": t["false"].as_dict(), "true": {n: t[n].as_dict() for n in names}}
                   for d, t in totals.items()],
    }
