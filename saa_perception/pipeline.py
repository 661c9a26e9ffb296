"""Per-scan perception chain: intruder detection against a delayed static map, then world-frame tracking.

The static map is built here from the scans themselves, placed in the world with the localizer's poses. It learns
only what the detector judged static in each scan (``DetectionDiagnostics.static_world``: ground, large planes,
clusters too large or too low for a drone, candidates the memory or the map already explain), never a drone-sized
cluster clear of the ground, reported or not: a map of every point held a hovering intruder from the sweeps before
it came within the reporting range, and the detector then called it static (see :mod:`saa_perception.detection`).
The map is also held back by ``map_delay_scans``, against a slow intruder merging for a scan with static
structure. One point per ``map_voxel_m`` voxel, within ``map_radius_m`` of the ownship, keeps the map bounded.

With a camera (``camera=`` a :class:`~saa_perception.camera_confirm.CameraConfirmer`), frames fed through
:meth:`IntruderPipeline.add_camera_frame` judge each detection once the nearest frame is known (see
:mod:`saa_perception.camera_confirm`); the verdicts come back, with the updated detections, in ``camera`` of the
step or frame call that decided them. The tracker gets each detection with its verdict when the verdict is known at
its scan's step (the usual case: a 30 Hz frame within 17 ms of the mid-sweep stamp has arrived by the sweep's end),
and a later confirming verdict through ``Tracker.camera_confirm``. With ``TrackerConfig.camera_confirms`` (the
default), a camera-confirmed detection confirms its young track at once; otherwise tracking is the same with and
without a camera. With ``camera_skip_confirmed`` (the live mode's choice) a detection that a confirmed or coasting
track takes (:meth:`Tracker.takers`, the association the step is about to make) is not judged: its verdict would
change nothing in tracking, and judging one on every scan added about two thirds to the perception CPU per scan
(``saa bench live --camera``).

Pure: numpy only, no I/O. Used by the demo and the live mode.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hw.errors import ConfigError
from hw.records import CameraFrame, LidarScan
from saa_perception.camera_confirm import CameraConfirmation, CameraConfirmer
from saa_perception.config import PerceptionConfig
from saa_perception.detection import IntruderDetector
from saa_perception.tracking import TrackerConfig, TrackingError, build_tracker
from saa_perception.types import Detection, TrackEstimate

__all__ = ["DelayedStaticMap", "IntruderPipeline", "PerceptionStep"]


class DelayedStaticMap:
    """World points of past scans, ``delay_scans`` (>= 0) behind the newest, one per ``voxel_m`` voxel, within
    ``radius_m`` of the ownship (m, > 0, inf: no bound); a bad one is a :class:`hw.errors.ConfigError`."""

    def __init__(self, delay_scans: int = 10, voxel_m: float = 0.2, radius_m: float = 40.0) -> None:
        # Checked: a voxel of 0 or NaN collapsed the map to one point (numpy divide and cast warnings), a negative
        # radius kept it empty, a fractional delay was truncated; each silently let static clutter through.
        if isinstance(delay_scans, bool) or not isinstance(delay_scans, int | np.integer) or delay_scans < 0:
            raise ConfigError(f"DelayedStaticMap: delay_scans must be an integer >= 0 (scans), got {delay_scans!r}")
        for name, v, inf_ok in (("voxel_m", voxel_m, False), ("radius_m", radius_m, True)):  # radius inf: no bound
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating) or not (
                v > 0 and (math.isfinite(v) or (inf_ok and v == math.inf))
            ):
                what = "a number of metres > 0 (inf: no bound)" if inf_ok else "a finite number of metres > 0"
                raise ConfigError(f"DelayedStaticMap: {name} must be {what}, got {v!r}")
        self.delay_scans = int(delay_scans)
        self.voxel_m = float(voxel_m)
        self.radius_m = float(radius_m)
        self._pending: deque[np.ndarray] = deque()
        self._keys = np.zeros((0, 3), dtype=np.int64)
        self.points = np.zeros((0, 3))

    def add(self, points_world: np.ndarray, center_world: np.ndarray) -> None:
        """Queue one scan (world points); the scan ``delay_scans`` older enters the map now."""
        c = np.asarray(center_world, dtype=float)
        near = points_world[np.sum((points_world - c) ** 2, axis=1) < self.radius_m**2]
        self._pending.append(near)
        if len(self._pending) <= self.delay_scans:
            return
        old = self._pending.popleft()
        keep = np.sum((self.points - c) ** 2, axis=1) < self.radius_m**2
        pts = np.vstack([self.points[keep], old])
        self.points = pts[_first_per_voxel(np.floor(pts / self.voxel_m).astype(np.int64))]


_HALF = 1 << 20  # packed voxel keys: 21 bits per axis, +-2^20 voxels (+-210 km at 0.2 m)


def _first_per_voxel(ijk: np.ndarray) -> np.ndarray:
    """Sorted indices of the first row of each distinct (N, 3) int64 voxel index: what
    ``np.unique(ijk, axis=0, return_index=True)`` gives, through one packed int64 key per row (a 1-D sort instead
    of a structured row sort, about 10x faster on a map of 1e5 points)."""
    if ijk.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    if ijk.min() < -_HALF or ijk.max() >= _HALF:
        _, first = np.unique(ijk, axis=0, return_index=True)
    else:
        i = ijk + _HALF
        _, first = np.unique((i[:, 0] << 42) | (i[:, 1] << 21) | i[:, 2], return_index=True)
    return np.sort(first)


@dataclass(frozen=True)
class PerceptionStep:
    """One scan's detections (as the LIDAR made them) and tracks; ``camera``: camera verdicts decided during this
    call, each with its detection updated (``camera_confirmed``, ``camera_score``), possibly of earlier scans."""

    t_ns: int
    detections: list[Detection]
    tracks: list[TrackEstimate]
    camera: list[tuple[Detection, CameraConfirmation]] = field(default_factory=list)


class IntruderPipeline:
    """Detector + delayed static map + tracker. ``step`` once per LIDAR scan with the localizer's pose."""

    def __init__(
        self,
        perception: PerceptionConfig | None = None,
        tracker: TrackerConfig | None = None,
        T_body_lidar: np.ndarray | None = None,
        map_delay_scans: int = 10,
        map_voxel_m: float = 0.2,
        map_radius_m: float = 40.0,
        camera: CameraConfirmer | None = None,
        camera_skip_confirmed: bool = False,
    ) -> None:
        self.detector = IntruderDetector(perception, T_body_lidar=T_body_lidar)
        # Judge only detections that no confirmed or coasting track takes (their verdict changes nothing in
        # tracking); skipped ones are counted in camera_skipped and keep camera_score NaN.
        self.camera_skip_confirmed = camera_skip_confirmed
        self.camera_skipped = 0
        self.tracker = build_tracker(tracker)
        self.map = DelayedStaticMap(map_delay_scans, map_voxel_m, map_radius_m)
        self.camera = camera
        self._n_emitted = 0  # running index of the detections handed out
        self._pending: deque[tuple[int, Detection]] = deque()
        self._stream_ns: int | None = None
        self._last_end_ns: int | None = None  # end of the last scan stepped

    def add_camera_frame(
        self, frame: CameraFrame, T_world_body: np.ndarray
    ) -> list[tuple[Detection, CameraConfirmation]]:
        """Feed one camera frame (body pose at its stamp, 4x4); returns the verdicts it made decidable."""
        if self.camera is None:
            return []
        self.camera.add_frame(frame, T_world_body)
        self._advance(frame.t_ns)
        decided = self._decide(final=False)
        self._late_verdicts(decided)
        return decided

    def flush_camera(self) -> list[tuple[Detection, CameraConfirmation]]:
        """At the end of a recording: judge every pending detection with the frames there are."""
        if self.camera is None:
            return []
        decided = self._decide(final=True)
        self._late_verdicts(decided)
        return decided

    def _advance(self, t_ns: int) -> None:
        self._stream_ns = t_ns if self._stream_ns is None else max(self._stream_ns, int(t_ns))

    def _decide(self, final: bool) -> list[tuple[Detection, CameraConfirmation]]:
        out = []
        while self._pending and (final or self.camera.decidable(self._pending[0][1].t_ns, self._stream_ns)):
            i, d = self._pending.popleft()
            out.append(self.camera.confirm(d, index=i))
        return out

    def step(self, scan: LidarScan, T_world_lidar: np.ndarray, pose_cov: np.ndarray | None = None) -> PerceptionStep:
        """Detect in ``scan`` (pose of the lidar at the scan, 4x4) and update the tracks; the scan then feeds the map.

        Detections keep their own stamps (the median firing time of their points); the tracker steps at the scan's
        end. An empty scan only advances the tracker (coasting). A scan that is not a LidarScan, or does not end after
        the previous one, is refused before the detector, the map or the tracker changes.
        """
        if not isinstance(scan, LidarScan):
            raise TrackingError(f"IntruderPipeline.step: expected a LidarScan, got {type(scan).__name__}")
        # checked (and made an array) here: the map took T_world_lidar[:3, 3] of a nested list ('list indices must
        # be integers or slices, not tuple') after the detector had converted its own copy
        T_world_lidar = self.detector._transform("T_world_lidar", T_world_lidar)
        t = scan.t_end_ns
        if self._last_end_ns is not None and t <= self._last_end_ns:
            # the tracker refused it too, but only after the detector's memory and the static map had taken it
            raise TrackingError(
                f"IntruderPipeline.step: scans out of time order: scan ending at t_ns={t} is not after the previous "
                f"scan's end at t_ns={self._last_end_ns}"
            )
        dets: list[Detection] = []
        if scan.n_points:
            smap = self.map.points if self.map.points.shape[0] else None
            dets = self.detector.detect(scan, T_world_lidar, static_map_world=smap, pose_cov=pose_cov)
            self.map.add(self.detector.last.static_world, T_world_lidar[:3, 3])
        decided: list[tuple[Detection, CameraConfirmation]] = []
        to_track = dets
        if self.camera is not None:
            # Detections are stamped mid-sweep: the nearest frame may still come after the sweep's end. (Deciding is
            # monotone in time, so a queue head that is not yet decidable only delays the ones behind it.) This
            # scan's detections decided now reach the tracker with their verdict; earlier scans' go in through
            # Tracker.camera_confirm first, so the estimates of this step already count them.
            first = self._n_emitted
            judge = range(len(dets))
            if self.camera_skip_confirmed and dets:
                takers = self.tracker.takers(t, dets)
                judge = [k for k, st in enumerate(takers) if st not in ("confirmed", "coasting")]
                self.camera_skipped += len(dets) - len(judge)
            self._pending.extend((first + k, dets[k]) for k in judge)
            self._advance(scan.t_ns)
            decided = self._decide(final=False)
            now = {v.index - first: d for d, v in decided if v.index >= first}
            self._late_verdicts([(d, v) for d, v in decided if v.index < first])
            to_track = [now.get(k, d) for k, d in enumerate(dets)]
        tracks = self.tracker.step(t, to_track)
        self._last_end_ns = t
        self._n_emitted += len(dets)
        return PerceptionStep(t, dets, tracks, decided)

    def _late_verdicts(self, decided: list[tuple[Detection, CameraConfirmation]]) -> None:
        """Camera verdicts on detections the tracker already has: confirmed ones count for their tracks."""
        for d, v in decided:
            if v.confirmed:
                self.tracker.camera_confirm(d)
