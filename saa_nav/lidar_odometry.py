"""LIDAR front end: KISS-ICP 1.3.0's own components driven with an external (IMU-predicted) motion.

KISS-ICP's ``KissICP.register_frame`` always predicts with ``last_pose @ last_delta`` and deskews with the same
``last_delta``; it takes no initial guess. :class:`GuidedKissICP` combines KISS-ICP's public Python classes
(``Preprocessor``, ``voxel_down_sample``, ``Registration``, ``VoxelHashMap``, the adaptive threshold) exactly as
``KissICP`` does, but takes the predicted pose and the scan's own motion from the caller. Nothing of the C++ is forked.

Time convention (KISS-ICP's): KISS-ICP's deskew moves every point into the sensor frame at the END of the scan
(``p' = Exp((s - 1) * Log(delta)) p`` with ``s`` the point time normalised to [0, 1] over the scan), so the registered
pose is the LIDAR pose at the time of the scan's last point, ``LidarScan.t_end_ns``. The smoother puts its state
exactly there, so no interpolation is needed between the scan pose and the state time.

The map lives in the localizer's gravity-aligned world frame (poses ``T_world_lidar``), so scan-to-map registration
yields an absolute pose in that frame.

:func:`registration_quality` computes what KISS-ICP does not expose: the point-to-plane residual of the registered
scan and the eigen-structure of the registration's normal matrix ``J^T J`` (vectorised numpy, on KISS-ICP's
voxel-downsampled source), and turns both into the covariance of the LIDAR factor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from saa_nav.config import KissSettings, LidarNoiseConfig
from saa_nav.states import NavError

__all__ = [
    "GuidedKissICP",
    "PlaneFeatures",
    "RegistrationQuality",
    "RegistrationResult",
    "kiss_config",
    "plane_features",
    "registration_quality",
    "relative_timestamps",
]

_OFF = np.int64(1 << 20)  # voxel index offset so that 3 x 21 bits pack into one non-negative int64


def kiss_config(settings: KissSettings):
    """KISS-ICP's own ``KISSConfig`` for these settings (used by both modes, so they share every parameter)."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.config.config import AdaptiveThresholdConfig, DataConfig, MappingConfig, RegistrationConfig

    return KISSConfig(
        data=DataConfig(max_range=settings.max_range_m, min_range=settings.min_range_m, deskew=settings.deskew),
        mapping=MappingConfig(voxel_size=settings.voxel_size_m, max_points_per_voxel=settings.max_points_per_voxel),
        registration=RegistrationConfig(
            max_num_iterations=settings.max_num_iterations,
            convergence_criterion=settings.convergence_criterion,
            max_num_threads=settings.max_num_threads,
        ),
        adaptive_threshold=AdaptiveThresholdConfig(
            initial_threshold=settings.initial_threshold_m, min_motion_th=settings.min_motion_th_m
        ),
    )


def relative_timestamps(t_offset_ns: np.ndarray, deskew: bool) -> np.ndarray:
    """Per-point times for KISS-ICP's deskew (s from scan start), or an empty array to disable deskew.

    KISS-ICP normalises by (max - min); if all times are equal that is 0/0 and Sophus aborts the whole process
    (``SO3::exp failed``) instead of raising, so such a scan is registered without deskew.
    """
    if not deskew or t_offset_ns.size == 0 or int(t_offset_ns[-1]) == int(t_offset_ns[0]):
        return np.zeros(0, dtype=np.float64)
    return t_offset_ns.astype(np.float64) * 1e-9


def _voxel_keys(points: np.ndarray, voxel_m: float) -> np.ndarray:
    idx = np.floor(points / voxel_m).astype(np.int64) + _OFF
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


@dataclass(frozen=True)
class PlaneFeatures:
    """Planar patches of one registered scan in the world frame, one per occupied voxel (sorted by voxel key)."""

    keys: np.ndarray  # (M,) int64
    centroids: np.ndarray  # (M, 3) m, world
    normals: np.ndarray  # (M, 3) unit, world
    voxel_m: float

    @property
    def size(self) -> int:
        return int(self.keys.shape[0])


def plane_features(
    points_world: np.ndarray, voxel_m: float, min_points: int = 5, min_spread: float = 0.0
) -> PlaneFeatures:
    """Fit a plane in every voxel of ``voxel_m`` holding at least ``min_points`` points; keep the flat ones.

    A voxel is flat when its smallest covariance eigenvalue is below (0.1 voxel)^2 and below 10 % of the middle one,
    and (``min_spread`` > 0) the middle one is above (min_spread voxel)^2, i.e. the points span two dimensions. One
    beam line in a voxel is a thin tube whose "normal" is set by the range noise: along the ray, so it comes out
    right for ground seen at a grazing angle but vertical for a facade seen head-on, a confident constraint on a
    direction the scan does not observe.
    Vectorised: one sort, bincount sums and a batched 3x3 ``eigh``.
    """
    empty = PlaneFeatures(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), voxel_m)
    if points_world.shape[0] < min_points:
        return empty
    keys = _voxel_keys(points_world, voxel_m)
    uniq, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    m = uniq.shape[0]
    w = counts.astype(np.float64)
    mean = np.stack([np.bincount(inv, points_world[:, i], minlength=m) for i in range(3)], axis=1) / w[:, None]
    d = points_world - mean[inv]
    cov = np.empty((m, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[:, i, j] = cov[:, j, i] = np.bincount(inv, d[:, i] * d[:, j], minlength=m) / w
    good = counts >= min_points
    if not np.any(good):
        return empty
    evals, evecs = np.linalg.eigh(cov[good])
    flat = (
        (evals[:, 0] < (0.1 * voxel_m) ** 2)
        & (evals[:, 0] < 0.1 * evals[:, 1])
        & (evals[:, 1] > (min_spread * voxel_m) ** 2)
    )
    return PlaneFeatures(uniq[good][flat], mean[good][flat], evecs[flat][:, :, 0], voxel_m)


class PlaneReference:
    """The reference scan's points (world) with :func:`plane_features` per voxel size, computed when first asked.

    Level ``k`` uses ``voxel_m * 2**k``. Far from everything (a drone at 15 m over an open area sees facades at
    40-100 m, where the VLP-16's 2 deg beam spacing is 1.4-3.5 m) no 2 m voxel holds two beams, so no plane
    can be fitted there; a coarser voxel spans two or more beams and finds the facades' planes again. The coarse
    levels, used only there, require two-dimensional support (``min_spread``; see :func:`plane_features`): at that
    range most single-beam voxels are facades seen head-on, whose tube "normal" would be vertical.
    """

    MIN_SPREAD = 0.05  # of the voxel: the points' second spread must exceed 0.2 m in a 4 m voxel, 0.4 m in 8 m

    def __init__(self, points_world: np.ndarray, voxel_m: float, levels: int = 1) -> None:
        self.points_world = np.asarray(points_world, dtype=np.float64)
        self.voxel_m = float(voxel_m)
        self.levels = max(1, int(levels))
        self._cache: dict[int, PlaneFeatures] = {}

    def features(self, level: int = 0) -> PlaneFeatures:
        """Planar features at ``voxel_m * 2**level``."""
        if level not in self._cache:
            spread = self.MIN_SPREAD if level > 0 else 0.0
            self._cache[level] = plane_features(self.points_world, self.voxel_m * 2**level, min_spread=spread)
        return self._cache[level]


@dataclass(frozen=True)
class RegistrationQuality:
    """Quality of one scan-to-map registration.

    n_matches: source points that found a planar feature of the previous scan within 3 residual_ref.
    residual_rms_m: robust RMS point-to-plane distance of those matches (m).
    eigenvalues: (6,) of the scaled normal matrix (ascending; 1/3 = a scene with normals in every direction).
    eigenvectors: (6, 6) columns in GTSAM Pose3 tangent order [rot * lever, trans] (body frame, right perturbation).
    degenerate: (6,) bool per eigenvector.
    covariance: (6, 6) of the LIDAR pose factor in GTSAM's Pose3 tangent [rot (rad), trans (m)], or None when
    there were too few matches to judge (no factor is then added).
    """

    n_matches: int
    residual_rms_m: float
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    degenerate: np.ndarray
    covariance: np.ndarray | None

    @property
    def n_degenerate(self) -> int:
        return int(np.count_nonzero(self.degenerate))


def registration_quality(
    source_lidar: np.ndarray,
    T_world_lidar: np.ndarray,
    T_body_lidar: np.ndarray,
    reference: PlaneFeatures | PlaneReference,
    noise: LidarNoiseConfig,
) -> RegistrationQuality:
    """Residual and normal-matrix degeneracy of a registered scan, and the resulting factor covariance.

    source_lidar: (N, 3) KISS-ICP's voxel-downsampled, deskewed source points in the LIDAR frame (m).
    T_world_lidar: the registered LIDAR pose; reference: planar features of the previous registered scan (world),
    or a :class:`PlaneReference`, whose coarser levels are tried in turn while there are too few planar matches.
    For a match of body point ``q`` with world plane ``(n_w, c)`` the residual is ``r = n_w . (T_world_body q - c)``
    and its Jacobian with respect to a right perturbation ``xi = [omega, v]`` of ``T_world_body`` is
    ``[(q x n_b)^T, n_b^T]`` with ``n_b = R_world_body^T n_w``.
    """
    nan6 = np.full(6, np.nan)
    none = RegistrationQuality(0, float("nan"), nan6, np.full((6, 6), np.nan), np.zeros(6, bool), None)
    if source_lidar.shape[0] == 0:
        return none
    # lazily: the coarse levels are only computed where the fine one has too few matches
    levels = (
        (reference.features(k) for k in range(reference.levels))
        if isinstance(reference, PlaneReference)
        else iter([reference])
    )
    p_all = source_lidar @ T_world_lidar[:3, :3].T + T_world_lidar[:3, 3]
    # The finest level that gives enough matches is used alone: matching each point at the finest level that
    # explains it weighed 8 m patches (0.3 m residual gate) like 2 m ones and cost accuracy on a city flight (ATE
    # 0.47 -> 0.53 m over 40 s; 0.76 m with two-dimensional support required at the fine level too).
    n_in = 0
    for f in levels:
        if f.size == 0:
            continue
        keys = _voxel_keys(p_all, f.voxel_m)
        pos = np.minimum(np.searchsorted(f.keys, keys), f.size - 1)
        hit = f.keys[pos] == keys
        n_w = f.normals[pos[hit]]
        r = np.einsum("ij,ij->i", n_w, p_all[hit] - f.centroids[pos[hit]])
        ok = np.abs(r) < 3.0 * noise.residual_ref_m
        n_in = int(np.count_nonzero(ok))
        if n_in >= noise.min_matches:
            p_world, n_w, r = p_all[hit][ok], n_w[ok], r[ok]
            break
    if n_in < noise.min_matches:
        return RegistrationQuality(n_in, float("nan"), nan6, none.eigenvectors, none.degenerate, None)
    residual = float(np.sqrt(np.mean(r**2)))
    # Body-frame points and normals: the Jacobian is then the right perturbation GTSAM uses for Pose3.
    T_world_body = T_world_lidar @ np.linalg.inv(T_body_lidar)
    R_wb = T_world_body[:3, :3]
    q = (p_world - T_world_body[:3, 3]) @ R_wb
    n_b = n_w @ R_wb
    lever = noise.lever_m
    J = np.concatenate([np.cross(q, n_b) / lever, n_b], axis=1)  # scaled: rotation measured as lever * angle
    H = J.T @ J / n_in
    evals, evecs = np.linalg.eigh(H)
    degenerate = evals < noise.degeneracy_ratio / 3.0
    scale = max(1.0, residual / noise.residual_ref_m)
    sig = noise.sigma_trans_m * scale * np.sqrt((1.0 / 3.0) / np.maximum(evals, 1e-12))
    sig = np.where(degenerate, noise.degenerate_sigma_m, np.minimum(sig, noise.degenerate_sigma_m))
    cov_scaled = (evecs * sig**2) @ evecs.T
    D_inv = np.diag([1.0 / lever] * 3 + [1.0] * 3)
    cov = D_inv @ cov_scaled @ D_inv
    cov = 0.5 * (cov + cov.T)
    return RegistrationQuality(n_in, residual, evals, evecs, degenerate, cov)


def _release_freed_heap() -> None:
    """Give the C heap's free pages back to the operating system (glibc ``malloc_trim``; no-op elsewhere).

    A map trim frees ~10^5 voxel blocks inside the heap, and the read-back arrays of a few MB land there too once
    glibc has raised its mmap threshold; glibc keeps all of it, so resident memory would only ever rise (seed-11
    city flight, 600 s, 500k-point budget: +58 MB peak RSS growth without this call, +28 MB with it; 30 minutes:
    +73 MB and +55 MB). Called only after a trim (a few per minute at most).
    """
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        import ctypes
        import ctypes.util

        try:
            _MALLOC_TRIM = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM = None


@dataclass(frozen=True)
class RegistrationResult:
    """One registered scan: the LIDAR pose at scan end, the guess it started from and the points for the map."""

    T_world_lidar: np.ndarray
    T_world_lidar_guess: np.ndarray
    source_lidar: np.ndarray  # deskewed, voxel-downsampled points used by ICP (lidar frame at scan end)
    frame_downsample: np.ndarray  # deskewed points at half the map voxel (what KISS-ICP adds to its map)
    n_points_in: int


class GuidedKissICP:
    """KISS-ICP's registration pipeline with an external initial guess and deskew motion.

    ``register`` deskews and registers one scan; ``integrate`` then adds it to the map at the pose the caller
    trusts (the fused estimate), so the map follows the smoother, not the raw ICP.
    """

    def __init__(self, settings: KissSettings) -> None:
        from kiss_icp.mapping import get_voxel_hash_map
        from kiss_icp.preprocess import get_preprocessor
        from kiss_icp.registration import Registration, get_registration
        from kiss_icp.threshold import get_threshold_estimator

        self.settings = settings
        self.config = kiss_config(settings)
        self.preprocessor = get_preprocessor(self.config)
        self.registration = get_registration(self.config)
        # Looser convergence for a confident IMU guess (see KissSettings.guided_convergence_criterion).
        self.registration_guided = Registration(
            max_num_iterations=settings.max_num_iterations,
            convergence_criterion=settings.guided_convergence_criterion,
            max_num_threads=settings.max_num_threads,
        )
        self.local_map = get_voxel_hash_map(self.config)
        self.adaptive_threshold = get_threshold_estimator(self.config)
        self._get_threshold_estimator = get_threshold_estimator
        # Upper bound on the map's point count: the last measured count plus every point offered since (KISS-ICP's
        # map has no size query; reading it back costs ~18 ms per 400k points, so it is read only when this bound
        # passes the budget).
        self._map_points_bound = 0
        self.map_trims = 0

    @property
    def map_empty(self) -> bool:
        return bool(self.local_map.empty())

    def voxelize(self, frame: np.ndarray, source_factor: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
        """KISS-ICP's double voxelisation: (source at ``source_factor`` (1.5) voxel, frame_downsample at 0.5 voxel)."""
        from kiss_icp.voxelization import voxel_down_sample

        frame_downsample = voxel_down_sample(frame, self.settings.voxel_size_m * 0.5)
        source = voxel_down_sample(frame_downsample, self.settings.voxel_size_m * source_factor)
        return source, frame_downsample

    def register(
        self,
        points_lidar: np.ndarray,
        timestamps: np.ndarray,
        T_world_lidar_guess: np.ndarray,
        scan_motion_lidar: np.ndarray,
        threshold_scale: float = 1.0,
        threshold_m: float | None = None,
        confident: bool = False,
    ) -> RegistrationResult:
        """Deskew with ``scan_motion_lidar`` and register to the map starting at ``T_world_lidar_guess``.

        points_lidar: (N, 3) m in the LIDAR frame. timestamps: from :func:`relative_timestamps` (empty: no deskew).
        scan_motion_lidar: 4x4 LIDAR motion from scan start to scan end, ``T_lidar(start)^-1 T_lidar(end)``.
        threshold_scale: widens the correspondence distance (used after a blackout or a re-initialisation).
        threshold_m: the kernel sigma to use instead of KISS-ICP's adaptive one (correspondences up to 3 sigma).
        confident: the guess is good to a few cm (IMU prediction, tight threshold): sparser source, looser
            convergence (see :class:`KissSettings`).
        Returns the LIDAR pose at scan end. An empty map returns the guess (the caller then seeds the map).
        A non-finite guess or motion raises :class:`NavError`.
        """
        if not (np.all(np.isfinite(T_world_lidar_guess)) and np.all(np.isfinite(scan_motion_lidar))):
            # Sophus (inside KISS-ICP) aborts the whole interpreter on a NaN rotation ("SO3: R is not orthogonal"):
            # an IMU prediction that overflowed (finite samples of 1e300 m/s^2) got there.
            raise NavError(
                "GuidedKissICP.register: the pose guess or the scan motion is not finite (an IMU prediction that "
                "overflowed: check the IMU samples' magnitudes)"
            )
        # Records hold read-only arrays; KISS-ICP's pybind conversion needs writeable ones.
        pts = np.array(points_lidar, dtype=np.float64, order="C", copy=True)
        ts = np.array(timestamps, dtype=np.float64, copy=True)
        finite = np.all(np.isfinite(pts), axis=1)
        if not np.all(finite):
            # Drop a NaN point together with its stamp (KISS-ICP's own reader drops only the point).
            pts = pts[finite]
            ts = ts[finite] if ts.size else ts
        if ts.size and ts.shape[0] != pts.shape[0]:
            raise NavError(f"GuidedKissICP.register: {ts.shape[0]} timestamps for {pts.shape[0]} points")
        if ts.size and float(ts.max()) == float(ts.min()):
            ts = np.zeros(0)
        frame = self.preprocessor.preprocess(pts, ts, np.asarray(scan_motion_lidar, dtype=np.float64))
        if frame.shape[0] == 0:
            raise NavError("GuidedKissICP.register: no points left after range filtering")
        source, frame_downsample = self.voxelize(
            frame, self.settings.guided_source_voxel_factor if confident else 1.5
        )
        guess = np.asarray(T_world_lidar_guess, dtype=np.float64)
        if self.local_map.empty():
            return RegistrationResult(guess.copy(), guess.copy(), source, frame_downsample, pts.shape[0])
        sigma = threshold_m if threshold_m is not None else float(self.adaptive_threshold.get_threshold())
        sigma *= threshold_scale
        new_pose = self._align(self.registration_guided if confident else self.registration, source, guess, sigma)
        return RegistrationResult(np.asarray(new_pose), guess.copy(), source, frame_downsample, pts.shape[0])

    def _align(self, registration, source: np.ndarray, guess: np.ndarray, sigma: float) -> np.ndarray:
        return np.asarray(
            registration.align_points_to_map(
                points=source,
                voxel_map=self.local_map,
                initial_guess=guess,
                max_correspondance_distance=3.0 * sigma,
                kernel=sigma,
            )
        )

    def integrate(self, result: RegistrationResult, T_world_lidar: np.ndarray, update_threshold: bool = True) -> None:
        """Add the scan to the map at ``T_world_lidar`` and feed the adaptive threshold with the model deviation."""
        if update_threshold:
            deviation = np.linalg.inv(result.T_world_lidar_guess) @ np.asarray(T_world_lidar)
            self.adaptive_threshold.update_model_deviation(deviation)
        T = np.asarray(T_world_lidar, dtype=np.float64)
        self.local_map.update(result.frame_downsample, T)
        self._map_points_bound += int(result.frame_downsample.shape[0])
        budget = self.settings.map_max_points
        if budget is not None and self._map_points_bound > budget:
            self._enforce_budget(T[:3, 3], budget)

    def _enforce_budget(self, origin_world: np.ndarray, budget: int) -> None:
        """Trim the map to ``map_trim_fraction * budget`` points nearest to ``origin_world`` (m) when it holds more
        than 0.8 budget (so after any check the next one is at least 0.2 budget of new points away)."""
        pts = np.asarray(self.local_map.point_cloud(), dtype=np.float64)
        n = pts.shape[0]
        if n > 0.8 * budget:
            keep = int(self.settings.map_trim_fraction * budget)
            d2 = np.sum((pts - origin_world) ** 2, axis=1)
            nearest = np.argpartition(d2, keep)[:keep]
            kept = np.ascontiguousarray(pts[nearest])
            del pts, d2, nearest
            self.local_map.clear()
            self.local_map.add_points(kept)
            self.map_trims += 1
            n = keep
            _release_freed_heap()
        self._map_points_bound = n

    def reset_threshold(self) -> None:
        """Forget the model-deviation statistics (after a re-initialisation the old ones mean nothing)."""
        self.adaptive_threshold = self._get_threshold_estimator(self.config)

    def clear_map(self) -> None:
        self.local_map.clear()
        self._map_points_bound = 0

    def replace_map(self, points_world: np.ndarray) -> None:
        """Replace the map's content with ``points_world`` (N, 3) m (e.g. the old map re-levelled)."""
        self.clear_map()
        if points_world.size:
            self.local_map.add_points(np.ascontiguousarray(points_world, dtype=np.float64))
        self._map_points_bound = int(points_world.shape[0])
