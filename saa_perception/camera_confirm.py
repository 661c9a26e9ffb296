"""Camera confirmation of LIDAR detections: does the camera frame nearest in time show a compact object, distinct
from its own surroundings, inside the detection's projected box?

Per detection (world frame; camera pose ``T_world_cam`` at the frame's time, from the localizer):

1. the camera frame nearest to the detection's stamp, if within ``max_time_offset_s``;
2. the detection's world box (centre +- extent / 2, at least 0.1 m) grown on every side by where the target can
   have moved in the time offset (``max_target_speed_mps * |dt|``) and by ``box_sigma`` standard deviations of the
   detection's covariance; its 8 corners are projected with the calibrated pinhole (``cv2.projectPoints``, the same
   model as :mod:`saa_perception.fusion`) and the pixel box around them is the search window. A box with a corner
   behind the camera, beyond the lens's calibrated field or wholly outside the image is not judged;
3. length unit ``s`` (px): what the detection's *ungrown* extent spans at its depth (the larger of its diagonal
   width and its height), at least ``min_drone_size_m``. Every local scale below is a multiple of ``s``, so none
   grows with the motion allowance;
4. candidates (a local background): a box pixel is a candidate when its CIELAB colour is farther than
   ``contrast_threshold`` from each of 8 pixels ``local_offset * s`` away in the compass directions (taken from the
   crop median-filtered over ``candidate_median * s``) and from the 2 pixels that far along the local structure
   direction (structure tensor of lightness, unfiltered). One drone size away is outside the drone from any of its
   pixels; a pole, an edge or a road line at any angle finds its own colour along itself and drops out, and so
   does texture that repeats within a drone size;
5. the object must be compact, drone-shaped and wholly inside the box: an 8-connected blob of candidates that does
   not touch the box's edge, of at least ``max(min_blob_px, min_blob_fraction * width x height)`` pixels, not wider
   or taller than ``max_object_m``, not taller than ``max_height_ratio`` times its width, and not elongated beyond
   ``max_elongation`` (principal second moments: a cut piece of a line or pole is not a drone);
6. verification against the blob's own surroundings: an annulus ``annulus_gap * s`` to ``(annulus_gap +
   annulus_width) * s`` outside the blob's box, median-filtered over ``annulus_median * s`` (a pole, a wire or a
   dead image line passing the drone goes; the crop's edges are mirrored, not replicated), candidates excluded
   (a drone cut in two does not verify one half against the other). At least the blob's minimum size of its
   pixels must be farther than the verification threshold from *every* annulus sample (nearest-sample distance,
   ``cKDTree``): ``contrast_threshold + window_penalty * log2(positions / window_reference)`` when the window
   holds more than ``window_reference`` drone-sized positions (grown box area / extent area), else
   ``contrast_threshold``. A larger window holds more chances of some distinct compact thing (a distant tree crown,
   a traffic light), so it needs more contrast.

The largest blob that passes confirms; its score is the median Lab distance of its pixels to the annulus (0 when
none passes; NaN when no frame judged the detection). The test uses no colour prior: it works on a grey or dark
drone as on the simulator's red one, and on mono images (Lab of grey = lightness only).

The former test took the background from a ring half the *grown* box wide around it and called a pixel foreground
when it was far from every ring pixel. On a real street almost every such ring (metres wide) held a pixel of the
drone's colour (a pole, a traffic light, a road marking, a dead image line), and it widened with the time offset.

Measured (``saa bench camera``: the real LIDAR-camera pair's street image, a Phantom 4 silhouette drawn in, 300
boxes per range 4, 6, 8, 10, 12, 15 m, seed 0; false = the same boxes on the unaltered image; rates over all
ranges, former -> this test):

=========================  ==========  ==============  ==============  ==============
camera, scan-to-frame dt   false       true dark grey  true light      ms / judgement
=========================  ==========  ==============  ==============  ==============
fx 2110 (1920 px), 0       0 -> 1.3 %  2.6 -> 79 %     8.1 -> 44 %     7-20 -> 8-14
fx 2110 (1920 px), 17 ms   0 -> 2.9 %  1.1 -> 82 %     1.9 -> 45 %
fx 914 (720p), 0           0 -> 1.0 %  1.5 -> 78 %     2.9 -> 44 %     6-18 -> 5-12
fx 914 (720p), 17 ms       0 -> 1.5 %  0.3 -> 74 %     0.4 -> 42 %
=========================  ==========  ==============  ==============  ==============

What it does not see: a light drone against the sky (about 15 Lab units from it: no colour test can; about a
quarter of the placements, so the light rate above the horizon is 4-9 %), or in front of a band of facades with the
sky within one drone size, or over white road markings and the white car (below the horizon 82-84 %). Most false
boxes are a few real compact things near the vanishing point, each counted in many boxes: the car's shadow and body,
a tree crown, traffic lights. The simulated-city false rate (tests/test_camera_confirm.py, 10 seeds x 20 frames x 20
boxes, dt 0-0.09 s) went from 1.5 % (58/3797) to 0.3 % (12/3797).

Frames arrive with their camera pose; a detection is decided once the nearest frame cannot change any more (a frame
at or after its stamp has arrived, or the stream has moved ``max_time_offset_s`` past it). Pure: numpy, scipy and
OpenCV arithmetic, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.spatial import cKDTree

from hw.records import CameraFrame, RecordError, check_transform
from saa_perception.config import CameraConfirmConfig, FusionConfig
from saa_perception.fusion import CameraIntrinsics, ProjectionError
from saa_perception.types import Detection

__all__ = ["CameraConfirmation", "CameraConfirmer", "confirm_in_image", "grown_box"]

_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
_TENSOR_SIGMA_PX = 1.5  # smoothing of the structure tensor (crop pixels): the direction of a line a few px wide
_MAX_BOX_PX = 40_000  # larger boxes (a detection a metre away) are judged on a strided subsample of their pixels


@dataclass(frozen=True, slots=True)
class CameraConfirmation:
    """The camera's verdict on one detection.

    index: the detection's running number in the pipeline's output (0-based), -1 outside a pipeline.
    frame_t_ns / dt_s: stamp of the frame used and ``t_frame - t_detection`` (s); -1 / NaN when no frame was close.
    box / blob_box: (u0, v0, u1, v1) inclusive pixel boxes (search window, chosen blob), None when absent.
    blob_px: pixels of the chosen blob (full-resolution count). score: the median Lab distance of its pixels to its
    annulus (the verification's contrast), 0 when none.
    reason: "confirmed", "no_frame", "not_in_view", "no_background", "no_compact_blob".
    """

    index: int
    t_ns: int
    confirmed: bool
    score: float
    reason: str
    frame_t_ns: int = -1
    dt_s: float = float("nan")
    box: tuple[int, int, int, int] | None = None
    blob_box: tuple[int, int, int, int] | None = None
    blob_px: int = 0


def grown_box(
    det: Detection,
    T_cam_world: np.ndarray,
    intr: CameraIntrinsics,
    dt_s: float = 0.0,
    config: CameraConfirmConfig | None = None,
    fusion: FusionConfig | None = None,
) -> tuple[int, int, int, int] | None:
    """Pixel box (inclusive, clipped to the image) of the detection's world box grown by the motion allowance
    over ``dt_s`` (s) and ``box_sigma`` of its covariance (m), or None when it cannot be judged (a corner behind the
    camera or beyond the lens's monotonic field, or the box wholly outside the image)."""
    cfg = config or CameraConfirmConfig()
    fcfg = fusion or FusionConfig()
    sigma = np.sqrt(np.clip(np.diag(det.cov_world_m2), 0.0, None))
    half = np.maximum(det.extent_m, 0.1) / 2 + cfg.max_target_speed_mps * abs(dt_s) + cfg.box_sigma * sigma
    corners_w = det.position_world_m + _SIGNS * half
    pc = corners_w @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    if np.any(pc[:, 2] < fcfg.min_depth_m):
        return None
    if np.any(np.hypot(pc[:, 0], pc[:, 1]) / pc[:, 2] > intr.max_radius(fcfg.max_incidence_deg)):
        return None
    obj = np.ascontiguousarray(pc.reshape(-1, 1, 3))
    if intr.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(obj, np.zeros((3, 1)), np.zeros((3, 1)), intr.K, intr.dist)
    else:
        uv, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), intr.K, intr.dist)
    uv = uv.reshape(-1, 2)
    u0, v0 = np.floor(uv.min(axis=0)).astype(int) - fcfg.box_margin_px
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + fcfg.box_margin_px
    u0, v0 = max(int(u0), 0), max(int(v0), 0)
    u1, v1 = min(int(u1), intr.width_px - 1), min(int(v1), intr.height_px - 1)
    if u1 < u0 or v1 < v0:
        return None
    return u0, v0, u1, v1


@dataclass(frozen=True, slots=True)
class _Scale:
    """What the detection's (ungrown) extent spans in the image at its depth (px, full resolution)."""

    width_px: float  # horizontal extent (its diagonal: the camera sees it across whatever its yaw)
    height_px: float  # vertical extent
    size_px: float  # the test's length unit: the larger of the two, at least min_drone_size_m
    need_px: float  # fewest blob pixels: min_blob_fraction of width x height, at least min_blob_px
    max_w_px: float  # widest and tallest blob: max_object_m at this depth, + 2 px of blur
    max_h_px: float


def _scale(det: Detection, T_cam_world: np.ndarray, intr: CameraIntrinsics, cfg: CameraConfirmConfig) -> _Scale:
    depth = max(float(det.position_world_m @ T_cam_world[2, :3] + T_cam_world[2, 3]), 1e-3)
    e = np.maximum(det.extent_m, 0.1)
    w = intr.K[0, 0] * float(np.hypot(e[0], e[1])) / depth
    h = intr.K[1, 1] * float(e[2]) / depth
    return _Scale(w, h, max(w, h, intr.K[0, 0] * cfg.min_drone_size_m / depth),
                  max(float(cfg.min_blob_px), cfg.min_blob_fraction * w * h),
                  intr.K[0, 0] * cfg.max_object_m / depth + 2.0, intr.K[1, 1] * cfg.max_object_m / depth + 2.0)


def _local_contrast(lab: np.ndarray, ref: np.ndarray, rows: np.ndarray, cols: np.ndarray, offset: int) -> np.ndarray:
    """Per box pixel (``rows`` x ``cols`` of the crop ``lab``, float32): the smallest Lab distance to the pixel of
    ``ref`` (the crop, median-filtered) ``offset`` away in the 8 compass directions (offsets off the crop are left
    out, +inf when all are)."""
    h, w = lab.shape[:2]
    box = lab[np.ix_(rows, cols)]
    out = np.full(box.shape[:2], np.inf, np.float32)
    for dy in (-offset, 0, offset):
        for dx in (-offset, 0, offset):
            if dx == 0 and dy == 0:
                continue
            r, c = rows + dy, cols + dx
            ok = ((r >= 0) & (r < h))[:, None] & ((c >= 0) & (c < w))[None, :]
            d = np.linalg.norm(box - ref[np.ix_(np.clip(r, 0, h - 1), np.clip(c, 0, w - 1))], axis=2)
            np.minimum(out, np.where(ok, d, np.inf), out=out)
    return out


def _along_structure(lab: np.ndarray, rows: np.ndarray, cols: np.ndarray, offset: int) -> np.ndarray:
    """Per box pixel: the smaller Lab distance to the two crop pixels ``offset`` away along the local structure
    direction (perpendicular to the dominant gradient of the structure tensor of lightness): a line or an edge at
    any angle matches itself there."""
    L = lab[..., 0]
    gx = cv2.Sobel(L, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(L, cv2.CV_32F, 0, 1, ksize=3)
    jxx = cv2.GaussianBlur(gx * gx, (0, 0), _TENSOR_SIGMA_PX)
    jyy = cv2.GaussianBlur(gy * gy, (0, 0), _TENSOR_SIGMA_PX)
    jxy = cv2.GaussianBlur(gx * gy, (0, 0), _TENSOR_SIGMA_PX)
    sub = np.ix_(rows, cols)
    theta = 0.5 * np.arctan2(2 * jxy[sub], jxx[sub] - jyy[sub]) + np.pi / 2  # along the structure
    dr = np.rint(offset * np.sin(theta)).astype(np.int64)
    dc = np.rint(offset * np.cos(theta)).astype(np.int64)
    h, w = lab.shape[:2]
    rr, cc = np.broadcast_to(rows[:, None], dr.shape), np.broadcast_to(cols[None, :], dr.shape)
    box = lab[sub]
    out = np.full(dr.shape, np.inf, np.float32)
    for sgn in (-1, 1):
        r, c = rr + sgn * dr, cc + sgn * dc
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        d = np.linalg.norm(box - lab[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)], axis=2)
        np.minimum(out, np.where(ok, d, np.inf), out=out)
    return out


def _elongation(mask: np.ndarray) -> float:
    """sqrt of the ratio of the principal second moments of a binary mask (1 for a disc, ~w/h for a w x h bar)."""
    m = cv2.moments(mask, binaryImage=True)
    half_tr = (m["mu20"] + m["mu02"]) / 2
    disc = math.sqrt(max(half_tr * half_tr - (m["mu20"] * m["mu02"] - m["mu11"] ** 2), 0.0))
    return math.sqrt((half_tr + disc) / max(half_tr - disc, 1e-9))


def _median(lab8: np.ndarray, k: int) -> np.ndarray:
    """Median filter of the uint8 crop with a k x k window, the crop's edges mirrored (BORDER_REFLECT_101): a
    replicated edge line (a dead image border) would otherwise fill half a window and survive the median."""
    if k < 3:
        return lab8.astype(np.float32)
    p = k // 2
    padded = cv2.copyMakeBorder(lab8, p, p, p, p, cv2.BORDER_REFLECT_101)
    return cv2.medianBlur(padded, k)[p:-p, p:-p].astype(np.float32)


def confirm_in_image(
    det: Detection,
    image: np.ndarray,
    T_world_cam: np.ndarray,
    intr: CameraIntrinsics,
    dt_s: float = 0.0,
    config: CameraConfirmConfig | None = None,
    fusion: FusionConfig | None = None,
    index: int = -1,
    frame_t_ns: int = -1,
) -> CameraConfirmation:
    """Judge ``det`` in one image taken ``dt_s`` (s) after the detection from camera pose ``T_world_cam`` (4x4).

    Raises :class:`ProjectionError` when the image does not have the camera model's size or the pose is not a
    rigid transform. See the module docstring for the test.
    """
    cfg = config or CameraConfirmConfig()
    intr.check_image(image, "camera confirmation")
    try:
        T_wc = check_transform("T_world_cam", T_world_cam)
    except RecordError as err:
        raise ProjectionError(f"camera confirmation: {err}") from err
    T_cw = np.linalg.inv(T_wc)
    base = dict(index=index, t_ns=det.t_ns, frame_t_ns=frame_t_ns, dt_s=float(dt_s))
    box = grown_box(det, T_cw, intr, dt_s, cfg, fusion)
    if box is None:
        return CameraConfirmation(confirmed=False, score=0.0, reason="not_in_view", **base)
    u0, v0, u1, v1 = box
    sc = _scale(det, T_cw, intr, cfg)
    size = sc.size_px
    # Crop: the box and a margin wide enough for the local offsets and for the annulus around any blob in it.
    margin = int(math.ceil(max(cfg.local_offset, cfg.annulus_gap + cfg.annulus_width) * size
                           + cfg.annulus_median * size / 2)) + 2
    U0, V0 = max(u0 - margin, 0), max(v0 - margin, 0)
    U1, V1 = min(u1 + margin, intr.width_px - 1), min(v1 + margin, intr.height_px - 1)
    step = max(1, int(math.ceil(math.sqrt((U1 - U0 + 1) * (V1 - V0 + 1) / _MAX_BOX_PX))))
    crop = np.ascontiguousarray(np.asarray(image)[V0 : V1 + 1 : step, U0 : U1 + 1 : step])
    if crop.ndim == 2:
        crop = cv2.cvtColor(crop, cv2.COLOR_GRAY2BGR)
    lab8 = cv2.cvtColor(crop, cv2.COLOR_BGR2LAB)
    lab = lab8.astype(np.float32)
    rows = np.arange(V0, V1 + 1, step)
    cols = np.arange(U0, U1 + 1, step)
    in_r = np.nonzero((rows >= v0) & (rows <= v1))[0]
    in_c = np.nonzero((cols >= u0) & (cols <= u1))[0]
    outside = lab.shape[0] * lab.shape[1] - in_r.size * in_c.size
    if outside * step * step < cfg.min_ring_pixels or in_r.size == 0 or in_c.size == 0:
        return CameraConfirmation(confirmed=False, score=0.0, reason="no_background", box=box, **base)

    # 1. Candidates: box pixels unlike the image one drone size away in all 8 directions.
    offset = max(1, int(round(cfg.local_offset * size / step)))
    compass = _median(lab8, int(round(cfg.candidate_median * size / step)) | 1)
    local = np.minimum(_local_contrast(lab, compass, in_r, in_c, offset), _along_structure(lab, in_r, in_c, offset))
    fg = (local > cfg.contrast_threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    hb, wb = fg.shape
    # 2. Verification against the blob's own surroundings; the threshold rises with the window's drone-sized
    # positions (a larger window holds more chances of a distinct compact thing).
    med = _median(lab8, int(round(cfg.annulus_median * size / step)) | 1)
    positions = (u1 - u0 + 1) * (v1 - v0 + 1) / max(sc.width_px * sc.height_px, 1.0)
    thr_v = cfg.contrast_threshold + cfg.window_penalty * max(0.0, math.log2(positions / cfg.window_reference))
    gap = max(1, int(round(cfg.annulus_gap * size / step)))
    ann = max(2, int(round(cfg.annulus_width * size / step)))
    r_box, c_box = int(in_r[0]), int(in_c[0])
    # Candidates (grown by a pixel) are nobody's background: a drone cut in two by a pole at the offset
    # distance must not verify one half against the other.
    cand = np.zeros(lab.shape[:2], bool)
    cand[r_box : r_box + hb, c_box : c_box + wb] = cv2.dilate(fg, np.ones((3, 3), np.uint8)) > 0
    order = sorted(range(1, n), key=lambda k: -int(stats[k, 4]))
    for k in order:  # one iteration per blob (a handful), not per pixel
        x, y, w, h, area = (int(a) for a in stats[k])
        if area * step * step < sc.need_px:
            break  # sorted by area: no smaller blob qualifies
        if x == 0 or y == 0 or x + w == wb or y + h == hb or w * step > sc.max_w_px or h * step > sc.max_h_px:
            continue
        if h > cfg.max_height_ratio * w:
            continue
        blob = labels[y : y + h, x : x + w] == k
        if _elongation(blob.astype(np.uint8)) > cfg.max_elongation:
            continue
        R0, C0 = r_box + y, c_box + x  # the blob's bounding box in crop pixels
        ya, yb = max(R0 - gap - ann, 0), min(R0 + h + gap + ann, lab.shape[0])
        xa, xb = max(C0 - gap - ann, 0), min(C0 + w + gap + ann, lab.shape[1])
        ring = np.ones((yb - ya, xb - xa), bool)
        ring[max(R0 - gap - ya, 0) : R0 + h + gap - ya, max(C0 - gap - xa, 0) : C0 + w + gap - xa] = False
        ring &= ~cand[ya:yb, xa:xb]
        samples = med[ya:yb, xa:xb][ring]
        if samples.shape[0] * step * step < cfg.min_ring_pixels:
            continue
        if samples.shape[0] > cfg.background_samples:
            samples = samples[np.linspace(0, samples.shape[0] - 1, cfg.background_samples).astype(np.int64)]
        dist, _ = cKDTree(samples).query(lab[R0 : R0 + h, C0 : C0 + w][blob], k=1)
        if np.count_nonzero(dist > thr_v) * step * step < sc.need_px:
            continue
        c0, r0 = int(cols[C0]), int(rows[R0])
        blob_box = (c0, r0, c0 + (w - 1) * step, r0 + (h - 1) * step)
        return CameraConfirmation(confirmed=True, score=float(np.median(dist)), reason="confirmed", box=box,
                                  blob_box=blob_box, blob_px=area * step * step, **base)
    return CameraConfirmation(confirmed=False, score=0.0, reason="no_compact_blob", box=box, **base)


@dataclass(frozen=True, slots=True)
class _Frame:
    t_ns: int
    image: np.ndarray
    T_world_cam: np.ndarray


class CameraConfirmer:
    """Buffers recent camera frames with their poses and judges detections against the nearest one.

    intrinsics: the calibrated camera (its size must match every frame). T_body_cam: the camera's mounting (4x4,
    ``p_body = T_body_cam @ p_cam``). Frames older than ``buffer_s`` (s) behind the newest are dropped.
    """

    def __init__(
        self,
        intrinsics: CameraIntrinsics | None,
        T_body_cam: np.ndarray | None,
        config: CameraConfirmConfig | None = None,
        fusion: FusionConfig | None = None,
        buffer_s: float = 1.0,
    ) -> None:
        if intrinsics is None:
            raise ProjectionError("camera confirmation: missing camera calibration (intrinsics)")
        if not isinstance(intrinsics, CameraIntrinsics):
            raise ProjectionError(
                f"camera confirmation: intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}"
            )
        if T_body_cam is None:
            raise ProjectionError("camera confirmation: missing camera extrinsic T_body_cam")
        try:
            self.T_body_cam = check_transform("T_body_cam", T_body_cam)
        except RecordError as err:
            raise ProjectionError(f"camera confirmation: {err}") from err
        self.intrinsics = intrinsics
        self.config = config or CameraConfirmConfig()
        self.fusion = fusion or FusionConfig()
        if buffer_s < 2 * self.config.max_time_offset_s:
            raise ProjectionError(
                f"camera confirmation: buffer_s {buffer_s} s must hold 2 x max_time_offset_s "
                f"({self.config.max_time_offset_s} s)"
            )
        self._buffer_ns = int(round(buffer_s * 1e9))
        self._max_off_ns = int(round(self.config.max_time_offset_s * 1e9))
        self._frames: deque[_Frame] = deque()
        self.frames_seen = 0

    @property
    def max_offset_ns(self) -> int:
        return self._max_off_ns

    @property
    def newest_frame_ns(self) -> int | None:
        return self._frames[-1].t_ns if self._frames else None

    def add_frame(self, frame: CameraFrame, T_world_body: np.ndarray) -> None:
        """Buffer ``frame`` taken with the body at ``T_world_body`` (4x4, at the frame's stamp).

        Frames must come in time order; one of the wrong size raises :class:`ProjectionError` at once."""
        self.intrinsics.check_image(frame.image, f"camera frame at t_ns={frame.t_ns}")
        if self._frames and frame.t_ns < self._frames[-1].t_ns:
            raise ProjectionError(
                f"camera confirmation: frame at t_ns={frame.t_ns} is older than the previous one "
                f"({self._frames[-1].t_ns}); frames must come in time order"
            )
        try:
            T_wb = check_transform("T_world_body", T_world_body)
        except RecordError as err:
            raise ProjectionError(f"camera confirmation: {err}") from err
        self._frames.append(_Frame(int(frame.t_ns), frame.image, T_wb @ self.T_body_cam))
        self.frames_seen += 1
        while self._frames and self._frames[0].t_ns < frame.t_ns - self._buffer_ns:
            self._frames.popleft()

    def nearest(self, t_ns: int) -> _Frame | None:
        """The buffered frame nearest to ``t_ns`` within ``max_time_offset_s``, or None."""
        if not self._frames:
            return None
        best = min(self._frames, key=lambda f: abs(f.t_ns - t_ns))
        return best if abs(best.t_ns - t_ns) <= self._max_off_ns else None

    def decidable(self, t_ns: int, stream_ns: int) -> bool:
        """Can no later frame be nearer to ``t_ns``? True once a frame at or after it is buffered, or the record
        stream (time order) has reached ``t_ns + max_time_offset_s``."""
        newest = self.newest_frame_ns
        return (newest is not None and newest >= t_ns) or stream_ns >= t_ns + self._max_off_ns

    def confirm(self, det: Detection, index: int = -1) -> tuple[Detection, CameraConfirmation]:
        """``det`` with ``camera_confirmed`` / ``camera_score`` set from the nearest frame, and the verdict."""
        f = self.nearest(det.t_ns)
        if f is None:
            res = CameraConfirmation(index=index, t_ns=det.t_ns, confirmed=False, score=float("nan"), reason="no_frame")
        else:
            res = confirm_in_image(
                det, f.image, f.T_world_cam, self.intrinsics, (f.t_ns - det.t_ns) * 1e-9, self.config, self.fusion,
                index=index, frame_t_ns=f.t_ns,
            )
        return replace(det, camera_confirmed=res.confirmed, camera_score=res.score), res
