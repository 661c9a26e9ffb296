"""Intruder detection in one LIDAR scan: remove what the static world explains, cluster the rest, keep the
drone-sized clusters that are not part of the static structure, and emit :class:`~saa_perception.types.Detection`.

Per scan (world frame = gravity-aligned, z up; the scan's pose ``T_world_lidar`` comes from the localizer):

1. points nearer than ``min_range_m`` (own airframe) are dropped, the rest moved to world;
2. the thesis voxel segmentation (:mod:`saa_perception.segmentation`) finds planes; the ground is its largest
   near-horizontal planar region (or, if it finds none, a low percentile of the scan's heights, when a flat
   population of points sits there), and points less than ``ground_clearance_m`` above it are ground;
3. planar regions larger than a drone (walls, roofs: ``static_plane_min_extent_m``) are static structure;
4. the remaining points are clustered by voxel connectivity (``cluster_radius_m`` voxels, 26-neighbours, and
   vertical links that grow with range so that the beams of a pole at 20 m, 0.7 m apart, still join);
5. a cluster is a candidate when it is drone-sized (points, horizontal and vertical size), within ``max_range_m``,
   and clear of the ground;
6. persistence across scans: a memory of world voxels that earlier scans saw as static structure (large planes,
   clusters too big to be a drone) rejects a candidate that lies in it (a piece of a tree that looks drone-sized
   from here but was part of the crown from elsewhere); the localizer's world-frame map, when given, rejects a
   candidate whose points it explains;
7. with ``confirm_scans = 2`` (default) a candidate is reported only when one of the previous
   ``confirm_window_scans`` (3) scans had one within ``confirm_gate_m`` per scan elapsed: one-scan clutter goes, a
   real intruder costs one scan of latency, and one crossed by a beam only every other sweep (at range, between the
   VLP-16's beams) is still reported;
8. the survivors become detections with a range-dependent covariance (see :meth:`IntruderDetector.covariance`).

Limitation, by design: anything the static map holds is static to this detector. A map of every point (KISS-ICP
adds every scan to its map) also holds a slow or hovering intruder, which then disappears. Build the map from what
this detector judged static, ``DetectionDiagnostics.static_world`` of each scan (never a drone-sized cluster clear
of the ground), and pass it as it was about a second ago: ``saa_perception.pipeline.IntruderPipeline`` and
``eval.cli_perception`` do. The memory of step 6 only holds what was seen as *large* structure, so it cannot
absorb a drone.

Pure: numpy / scipy, no I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from hw.config_base import require_config
from hw.records import LidarScan, RecordError, check_transform
from saa_perception.config import PerceptionConfig, PerceptionError
from saa_perception.segmentation import Segmentation, VoxelSegmenter
from saa_perception.types import Detection

__all__ = ["DetectionDiagnostics", "DetectionError", "IntruderDetector", "voxel_clusters"]

_OFF = 1 << 20  # voxel index offset for the packed world keys (+-2^20 voxels per axis)


class DetectionError(PerceptionError):
    """Bad input to the intruder detector (empty scan, bad pose or covariance, bad static map)."""


def _pack(ijk: np.ndarray) -> np.ndarray:
    """Pack (N, 3) int64 voxel indices in +-2^20 into one int64 key per row."""
    i = ijk + _OFF
    return (i[:, 0] << 42) | (i[:, 1] << 21) | i[:, 2]


_FORWARD = np.array(
    [o for o in ((dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)) if o > (0, 0, 0)],
    dtype=np.int64,
)


def voxel_clusters(
    points: np.ndarray, voxel_m: float, sensor_m: np.ndarray, vertical_gap_per_m: float = 0.0
) -> np.ndarray:
    """Connected components of occupied voxels; returns the cluster label (0..C-1) of every point (N,).

    Voxels of edge ``voxel_m`` are linked to their 26 neighbours; a voxel at range r from ``sensor_m`` is also
    linked up to ``ceil(r * vertical_gap_per_m / voxel_m)`` voxels straight above (and diagonally above), which
    bridges the vertical gap between two beams of a spinning LIDAR on a vertical object.
    """
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    ijk = np.floor(points / voxel_m).astype(np.int64)
    key = _pack(ijk)
    ukey, first, inv = np.unique(key, return_index=True, return_inverse=True)
    U = ukey.size
    uijk = ijk[first]
    strides = np.array([1 << 42, 1 << 21, 1], dtype=np.int64)
    src, dst = [], []

    def link(mask: np.ndarray, off: np.ndarray) -> None:
        s = np.flatnonzero(mask) if mask is not None else np.arange(U)
        if s.size == 0:
            return
        nk = ukey[s] + off @ strides
        j = np.minimum(np.searchsorted(ukey, nk), U - 1)
        hit = ukey[j] == nk
        src.append(s[hit])
        dst.append(j[hit])

    for off in _FORWARD:
        link(None, off)
    if vertical_gap_per_m > 0:
        centre = (uijk + 0.5) * voxel_m - sensor_m
        r = np.sqrt(centre[:, 0] ** 2 + centre[:, 1] ** 2 + centre[:, 2] ** 2)
        reach = np.ceil(r * vertical_gap_per_m / voxel_m).astype(np.int64)
        for dz in range(2, int(reach.max(initial=1)) + 1):
            m = reach >= dz
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    link(m, np.array([dx, dy, dz], dtype=np.int64))
    s = np.concatenate(src) if src else np.zeros(0, dtype=np.int64)
    d = np.concatenate(dst) if dst else np.zeros(0, dtype=np.int64)
    _, comp = connected_components(coo_matrix((np.ones(s.size), (s, d)), shape=(U, U)), directed=False)
    return comp[inv]


@dataclass
class DetectionDiagnostics:
    """What happened to one scan's points and clusters (for tests, benchmarks and the CLI)."""

    n_points: int = 0
    n_near: int = 0
    n_ground: int = 0
    n_static_plane: int = 0
    n_candidate_points: int = 0
    n_clusters: int = 0
    ground_source: str = "none"
    rejected: dict[str, int] = field(default_factory=dict)
    n_detections: int = 0
    segmentation: Segmentation | None = None
    cluster_points_lidar: list[np.ndarray] = field(default_factory=list)
    # World points (M, 3) of this scan the detector judged static: ground, large planes, clusters too large or too
    # low for a drone, clusters the memory or the map explain. What a static map may learn from the scan (not the
    # drone-sized clusters clear of the ground, reported or not, nor what was not classified, beyond max_range_m).
    static_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


class IntruderDetector:
    """Stateful per-scan detector (the state is the memory of static structure across scans).

    ``T_body_lidar``: mounting of the LIDAR in the body frame (default: the thesis rig's, see ``hw.rig``).
    """

    def __init__(self, config: PerceptionConfig | None = None, T_body_lidar: np.ndarray | None = None):
        self.config = require_config("IntruderDetector: config", config, PerceptionConfig)
        self.segmenter = VoxelSegmenter(self.config.segmentation)
        if T_body_lidar is None:
            from hw.rig import RigConfig

            T_body_lidar = RigConfig().T_body_lidar
        self.T_body_lidar = self._transform("T_body_lidar", T_body_lidar)
        self.reset()

    def reset(self) -> None:
        """Forget the memory of static structure (a new flight)."""
        self._mem_keys = np.zeros(0, dtype=np.int64)
        self._mem_seen = np.zeros(0, dtype=np.int64)
        self._scan_index = 0
        # candidate centres of the last confirm_window_scans scans, newest last (an empty array: none that scan)
        self._prev_candidates: deque[np.ndarray] = deque(maxlen=self.config.detection.confirm_window_scans)
        self.last = DetectionDiagnostics()

    @staticmethod
    def _transform(name: str, T) -> np.ndarray:
        try:
            return check_transform(name, T)
        except RecordError as err:
            raise DetectionError(f"intruder detection: {err}") from err

    # ------------------------------------------------------------------ covariance
    def covariance(
        self,
        centroid_lidar: np.ndarray,
        n_points: int,
        R_world_lidar: np.ndarray,
        centroid_body: np.ndarray,
        R_world_body: np.ndarray,
        pose_cov: np.ndarray | None,
    ) -> np.ndarray:
        """World covariance (m^2) of a cluster centre seen at ``centroid_lidar`` (m) with ``n_points`` returns.

        Sensor part in the ray frame (unit range direction u, horizontal azimuth direction a, e = u x a):
        ``range_sigma^2 / n`` along u (range noise averages over the points), ``(r azimuth_sigma)^2`` along a and
        ``(r elevation_sigma)^2`` along e (quantisation by the azimuth step and the beam spacing: systematic, it does
        not average), plus ``centroid_sigma^2`` isotropic (the visible points' centroid is not the target's centre).
        Ownship part: a 3x3 ``pose_cov`` is the world position covariance, added as is; a 6x6 one is the covariance
        of ``T_world_body`` in GTSAM's Pose3 convention (rotation rad then translation m, perturbation in the body
        frame), mapped with ``J = R_world_body [-[p_body]x, I]``.
        """
        cfg = self.config.detection
        r = float(np.linalg.norm(centroid_lidar))
        u = centroid_lidar / max(r, 1e-9)
        a = np.cross([0.0, 0.0, 1.0], u)
        if np.linalg.norm(a) < 1e-6:  # straight above or below: any horizontal axis will do
            a = np.array([0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        e = np.cross(u, a)
        B = np.stack([u, a, e], axis=1)
        s2 = np.array(
            [cfg.range_sigma_m**2 / max(n_points, 1), (r * cfg.azimuth_sigma_rad) ** 2, (r * cfg.elevation_sigma_rad) ** 2]
        )
        C_l = (B * s2) @ B.T
        C = R_world_lidar @ C_l @ R_world_lidar.T + np.eye(3) * cfg.centroid_sigma_m**2
        if pose_cov is not None:
            if pose_cov.shape == (3, 3):
                C = C + pose_cov
            else:
                px, py, pz = centroid_body
                skew = np.array([[0.0, -pz, py], [pz, 0.0, -px], [-py, px, 0.0]])
                J = R_world_body @ np.hstack([-skew, np.eye(3)])
                C = C + J @ pose_cov @ J.T
        return 0.5 * (C + C.T)

    @staticmethod
    def _check_pose_cov(pose_cov) -> np.ndarray | None:
        if pose_cov is None:
            return None
        c = np.asarray(pose_cov, dtype=np.float64)
        if c.shape not in ((3, 3), (6, 6)):
            raise DetectionError(
                f"intruder detection: pose_cov must be 3x3 (world position, m^2) or 6x6 (Pose3 rot+trans), got {c.shape}"
            )
        if not np.all(np.isfinite(c)) or not np.allclose(c, c.T, atol=1e-12, rtol=1e-6):
            raise DetectionError("intruder detection: pose_cov must be finite and symmetric")
        if np.linalg.eigvalsh(c).min() < -1e-12:
            raise DetectionError("intruder detection: pose_cov is not positive semi-definite")
        return c

    @staticmethod
    def _check_map(static_map_world) -> np.ndarray | None:
        if static_map_world is None:
            return None
        m = np.asarray(static_map_world, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3:
            raise DetectionError(f"intruder detection: static_map_world must be (M, 3) world metres, got {m.shape}")
        if m.shape[0] and not np.isfinite(m).all():
            raise DetectionError("intruder detection: static_map_world has non-finite points")
        return m

    # ------------------------------------------------------------------ the pipeline
    def detect(
        self,
        scan: LidarScan,
        T_world_lidar: np.ndarray,
        static_map_world: np.ndarray | None = None,
        pose_cov: np.ndarray | None = None,
    ) -> list[Detection]:
        """Detections of intruders in ``scan`` (lidar frame) taken at pose ``T_world_lidar`` (4x4).

        static_map_world: (M, 3) world points of the localizer's map (optional; see the module's limitation: pass
        it as it was about a second ago). pose_cov: ownship pose covariance,
        3x3 or 6x6 (see :meth:`covariance`). From a localizer state (:class:`saa_nav.states.NavStateEstimate`) pass
        its position block ``covariance[3:6, 3:6]`` (world frame) as the live mode does: its ``[:6, :6]`` block has the
        position in the world frame, not in the body frame of the 6x6 Pose3 convention. An empty scan raises :class:`DetectionError`; what happened to the
        points is in ``self.last`` (:class:`DetectionDiagnostics`).
        """
        if not isinstance(scan, LidarScan):
            raise DetectionError(f"intruder detection: expected a LidarScan, got {type(scan).__name__}")
        if scan.n_points == 0:
            raise DetectionError(f"intruder detection: empty scan (0 points) at t_ns={scan.t_ns}")
        T = self._transform("T_world_lidar", T_world_lidar)
        pose_cov = self._check_pose_cov(pose_cov)
        smap = self._check_map(static_map_world)
        cfg = self.config.detection
        diag = DetectionDiagnostics(n_points=scan.n_points)
        self.last = diag
        scan_index = self._scan_index
        self._scan_index += 1

        # 1. own airframe out, world frame in.
        pl = scan.points_xyz
        rng_l = np.sqrt(pl[:, 0] ** 2 + pl[:, 1] ** 2 + pl[:, 2] ** 2)
        far = rng_l >= cfg.min_range_m
        diag.n_near = int(pl.shape[0] - far.sum())
        if not far.any():
            self._prev_candidates.append(np.zeros((0, 3)))  # nothing seen: nothing to confirm against next scan
            return []
        idx_scan = np.flatnonzero(far)
        pl, rng_l = pl[idx_scan], rng_l[idx_scan]
        R, t = T[:3, :3], T[:3, 3]
        pw = pl @ R.T + t

        # 2-3. what the static world explains: ground and large planes. Only the points within segment_range_m are
        # segmented: a plane further out cannot touch a cluster within max_range_m.
        in_seg = rng_l <= cfg.segment_range_m
        seg_idx = np.flatnonzero(in_seg)
        if seg_idx.size == 0:
            self._prev_candidates.append(np.zeros((0, 3)))
            return []
        seg = self.segmenter.segment(pw[seg_idx], viewpoint_m=t)
        diag.segmentation = seg
        # The ground is larger than a drone: a drone's flat top seen by two beams is a small horizontal plane too.
        g = seg.ground_region(max_tilt_deg=cfg.ground_tilt_deg, min_length_m=cfg.static_plane_min_extent_m)
        height = None
        if g is not None:
            n = seg.normal[g] if seg.normal[g][2] > 0 else -seg.normal[g]
            height = (pw - seg.centroid_m[g]) @ n
            diag.ground_source = "segmentation"
        else:
            horiz = np.sqrt((pw[:, 0] - t[0]) ** 2 + (pw[:, 1] - t[1]) ** 2) <= cfg.segment_range_m
            if horiz.any():
                zg = float(np.percentile(pw[horiz, 2], cfg.fallback_ground_percentile))
                flat = pw[horiz][np.abs(pw[horiz, 2] - zg) < cfg.ground_clearance_m]
                # Only a real flat population counts (many points, wider than a drone): otherwise the lowest points
                # are a roof edge, a car or the intruder itself.
                spread = max(np.ptp(flat[:, 0]), np.ptp(flat[:, 1])) if flat.shape[0] else 0.0
                if flat.shape[0] >= max(50, 0.05 * horiz.sum()) and spread > cfg.static_plane_min_extent_m:
                    height = pw[:, 2] - zg
                    diag.ground_source = "percentile"
        ground = height < cfg.ground_clearance_m if height is not None else np.zeros(pw.shape[0], dtype=bool)
        big = seg.planar & (seg.length_m >= cfg.static_plane_min_extent_m)
        lab = np.full(pw.shape[0], -1, dtype=np.int64)
        lab[seg_idx] = seg.labels
        in_big = np.zeros(pw.shape[0], dtype=bool)
        has = lab >= 0
        in_big[has] = big[lab[has]]
        static = ground | in_big
        diag.n_ground = int(ground.sum())
        diag.n_static_plane = int((in_big & ~ground).sum())
        cand = ~ground & ~in_big & (rng_l <= cfg.max_range_m + cfg.max_extent_m)
        ci = np.flatnonzero(cand)
        diag.n_candidate_points = int(ci.size)

        static_keys = [self._keys(pw[in_big & (rng_l <= cfg.max_range_m + 2.0)])]
        detections: list[Detection] = []
        rejected = {"small": 0, "large": 0, "far": 0, "low": 0, "memory": 0, "map": 0, "unconfirmed": 0}
        candidates_now = np.zeros((0, 3))
        if ci.size:
            pc = pw[ci]
            lab_c = voxel_clusters(pc, cfg.cluster_radius_m, t, cfg.cluster_radius_per_m)
            C = int(lab_c.max()) + 1
            diag.n_clusters = C
            order = np.argsort(lab_c, kind="stable")
            ls = lab_c[order]
            starts = np.flatnonzero(np.r_[True, ls[1:] != ls[:-1]])
            counts = np.diff(np.r_[starts, ls.size])
            ps = pc[order]
            mn = np.stack([np.minimum.reduceat(ps[:, k], starts) for k in range(3)], axis=1)
            mx = np.stack([np.maximum.reduceat(ps[:, k], starts) for k in range(3)], axis=1)
            ext = mx - mn
            cen = np.stack([np.add.reduceat(ps[:, k], starts) for k in range(3)], axis=1) / counts[:, None]
            rc = np.linalg.norm(cen - t, axis=1)
            small = counts < cfg.min_cluster_points
            large = (np.maximum(ext[:, 0], ext[:, 1]) > cfg.max_extent_m) | (ext[:, 2] > cfg.max_height_m)
            farc = rc > cfg.max_range_m
            if height is not None:
                low = np.minimum.reduceat(height[ci][order], starts) < cfg.min_height_above_ground_m
            else:
                low = np.zeros(C, dtype=bool)
            rejected["small"] = int(small.sum())
            rejected["large"] = int((large & ~small).sum())
            rejected["far"] = int((farc & ~small & ~large).sum())
            ok = ~small & ~large & ~farc
            rejected["low"] = int((low & ok).sum())
            ok &= ~low
            # Large clusters are static structure to remember (trees, cars, poles seen whole).
            static_keys.append(self._keys(ps[large[ls]]))
            cand_ids = np.flatnonzero(ok)
            keep_ids = []
            explained = np.zeros(C, dtype=bool)
            for k in cand_ids:  # a handful of candidates per scan, each checked as a whole
                sl = slice(starts[k], starts[k] + counts[k])
                kp = ps[sl]
                if self._mem_keys.size and np.mean(self._in_memory(kp, scan_index)) >= cfg.memory_overlap_fraction:
                    rejected["memory"] += 1
                    explained[k] = True
                    continue
                if smap is not None and self._map_explained(kp, smap) >= cfg.map_explained_fraction:
                    rejected["map"] += 1
                    explained[k] = True
                    continue
                keep_ids.append(k)
            # Static for a map: too large or too low for a drone, or explained by what is known to be static. A
            # drone-sized cluster clear of the ground stays out even when it is too small or too far to report: a
            # hovering intruder first seen at 14 m would otherwise be in the map, hence "static", from then on.
            static[ci[order]] = (large | low | explained)[ls]
            candidates_now = cen[keep_ids] if keep_ids else candidates_now
            if cfg.confirm_scans == 2:
                # a candidate within confirm_gate_m per scan elapsed of one in the previous confirm_window_scans scans
                hist = list(self._prev_candidates)[::-1]  # the previous scan first
                confirmed = [
                    k for k in keep_ids
                    if any(prev.shape[0] and np.min(np.linalg.norm(prev - cen[k], axis=1)) <= cfg.confirm_gate_m * (j + 1)
                           for j, prev in enumerate(hist))
                ]
                rejected["unconfirmed"] = len(keep_ids) - len(confirmed)
                keep_ids = confirmed
            R_wb = R @ self.T_body_lidar[:3, :3].T
            for k in keep_ids:
                sl = slice(starts[k], starts[k] + counts[k])
                pts_idx = idx_scan[ci[order[sl]]]
                c_l = R.T @ (cen[k] - t)
                c_b = self.T_body_lidar[:3, :3] @ c_l + self.T_body_lidar[:3, 3]
                cov = self.covariance(c_l, int(counts[k]), R, c_b, R_wb, pose_cov)
                t_det = scan.t_ns + int(np.median(scan.t_offset_ns[pts_idx]))
                detections.append(
                    Detection(
                        t_ns=t_det,
                        position_world_m=cen[k],
                        cov_world_m2=cov,
                        position_body_m=c_b,
                        extent_m=ext[k],
                        n_points=int(counts[k]),
                        range_m=float(np.linalg.norm(c_l)),
                        source="lidar",
                    )
                )
                diag.cluster_points_lidar.append(scan.points_xyz[pts_idx])
        diag.rejected = rejected
        diag.n_detections = len(detections)
        diag.static_world = pw[static]
        self._prev_candidates.append(candidates_now)
        self._remember(np.concatenate(static_keys), scan_index)
        return detections

    # ------------------------------------------------------------------ static memory and map
    def _keys(self, pw: np.ndarray) -> np.ndarray:
        return _pack(np.floor(pw / self.config.detection.memory_voxel_m).astype(np.int64))

    def _in_memory(self, pw: np.ndarray, scan_index: int) -> np.ndarray:
        k = self._keys(pw)
        j = np.minimum(np.searchsorted(self._mem_keys, k), self._mem_keys.size - 1)
        return (self._mem_keys[j] == k) & (scan_index - self._mem_seen[j] <= self.config.detection.memory_scans)

    def _remember(self, keys: np.ndarray, scan_index: int) -> None:
        cfg = self.config.detection
        if cfg.memory_scans == 0:
            return
        alive = scan_index - self._mem_seen < cfg.memory_scans
        all_k = np.concatenate([self._mem_keys[alive], keys])
        all_s = np.concatenate([self._mem_seen[alive], np.full(keys.size, scan_index, dtype=np.int64)])
        # Keep the latest sighting of each voxel: sort by (key, seen) and take the last of each key.
        o = np.lexsort((all_s, all_k))
        all_k, all_s = all_k[o], all_s[o]
        last = np.r_[all_k[1:] != all_k[:-1], True] if all_k.size else np.zeros(0, dtype=bool)
        self._mem_keys, self._mem_seen = all_k[last], all_s[last]

    def _map_explained(self, kp: np.ndarray, smap: np.ndarray) -> float:
        """Fraction of the cluster points ``kp`` within ``map_radius_m`` of a static-map point."""
        r = self.config.detection.map_radius_m
        lo, hi = kp.min(axis=0) - r, kp.max(axis=0) + r
        sel = np.ones(smap.shape[0], dtype=bool)
        for k in range(3):
            sel &= (smap[:, k] >= lo[k]) & (smap[:, k] <= hi[k])
        near = smap[sel]
        if near.shape[0] == 0:
            return 0.0
        d, _ = cKDTree(near).query(kp, k=1, distance_upper_bound=r)
        return float(np.mean(np.isfinite(d)))

