"""The localizer: records in, navigation states out. Two modes through one API.

``mode="fused"``: IMU preintegration + KISS-ICP scan-to-map registration (guided by the IMU prediction) in a GTSAM
fixed-lag smoother. ``mode="lidar_only"``: KISS-ICP's own ``KissICP`` pipeline on the same scans with the same
settings, its poses expressed as ``T_world_body`` through the extrinsic (world = body at the first scan, not
gravity-aligned), the baseline every comparison runs beside the fused mode.

Timing. A state belongs to the END of its scan (``LidarScan.t_end_ns``, KISS-ICP's pose time). Records arrive in
time order of their stamps and a scan is stamped with its start, so a scan waits in a queue until the IMU reaches
its end; the IMU sample that crosses the end is split there (the measurement is the mean of the two samples around
the interval, held over it). Without LIDAR for ``smoother.max_keyframe_interval_s`` the smoother gets IMU-only
states, so a blackout is bridged by the IMU with a growing covariance.

Robustness. Duplicated and out-of-order IMU samples and scans are skipped and counted (``Localizer.skipped``); an
IMU gap is integrated with the held measurement (and flagged degraded); a scan that disagrees with the IMU prediction
beyond ``lidar_noise.gate_chi2`` is not used as a factor; an implausible estimate (speed, bias, covariance, many
rejected scans, a smoother failure) sets health ``diverged`` and starts a controlled re-initialisation: the next
scans are registered against the existing map from the last good state (constant velocity), the velocity is
re-estimated from those LIDAR steps, and the smoother restarts there, in the same world frame and with the same map.

GNSS records are ignored without a trace: the estimate is identical with or without them.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable

import numpy as np

from hw.config_base import require_config
from hw.recording import SkipCounter
from hw.records import CameraFrame, GnssFix, ImuSample, LidarScan, PoseStamped
from saa_nav.config import NavConfig
from saa_nav.health import HealthMonitor
from saa_nav.initialization import analyse_window, rotation_between, rotation_from_gravity
from saa_nav.lidar_odometry import (
    GuidedKissICP,
    PlaneReference,
    kiss_config,
    registration_quality,
    relative_timestamps,
)
from saa_nav.preintegration import make_pim_params, new_pim, propagate_covariance
from saa_nav.smoother import FusionSmoother
from saa_nav.states import Health, LocalizationResult, NavError, NavStateEstimate

__all__ = ["MODES", "Localizer"]

MODES = ("fused", "lidar_only")
_MAX_SCANS_WITHOUT_IMU = 3


def _se3_exp_scaled(T: np.ndarray, s: float) -> np.ndarray:
    """``Exp(s * Log(T))`` for a 4x4 rigid motion (constant-twist interpolation)."""
    import gtsam

    xi = gtsam.Pose3.Logmap(gtsam.Pose3(T))
    return np.asarray(gtsam.Pose3.Expmap(s * xi).matrix())


class Localizer:
    """GPS-independent localizer. Feed records with :meth:`process` (or a whole stream with :meth:`run`).

    config: :class:`saa_nav.NavConfig` (defaults: thesis rig). mode: "fused" or "lidar_only".
    """

    def __init__(self, config: NavConfig | None = None, mode: str = "fused") -> None:
        if mode not in MODES:
            raise NavError(f"Localizer: mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.cfg = require_config("Localizer: config", config, NavConfig)
        self.mode = mode
        self.T_body_lidar = self.cfg.body_from_lidar()
        self.T_lidar_body = np.linalg.inv(self.T_body_lidar)
        R_bi = self.cfg.body_from_imu()[:3, :3]
        self._R_body_imu = R_bi
        self.skipped = SkipCounter()
        self.reinitializations = 0
        # A fused scan's map maintenance (map update, plane features), run after its state is out: (registration,
        # T_world_lidar, T_world_body). Done at the start of the next call, always before the next registration.
        self._deferred_map: tuple | None = None
        self.health_monitor = HealthMonitor(self.cfg.health)
        self._last_scan_end_ns: int | None = None
        if mode == "lidar_only":
            from kiss_icp.kiss_icp import KissICP

            self._kiss = KissICP(kiss_config(self.cfg.kiss))
            self._prev_lo: tuple[int, np.ndarray] | None = None
            return
        self._params = make_pim_params(self.cfg)
        self.front = GuidedKissICP(self.cfg.kiss)
        self._pending: deque[LidarScan] = deque()
        self._last_imu: tuple[int, np.ndarray, np.ndarray] | None = None
        self._last_real_imu_ns: int | None = None
        self._init_buf: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._n_imu = 0
        self._phase = "collect"  # collect -> (motion_init) -> running; diverged -> motion_init
        self._pim = new_pim(self._params, np.zeros(3), np.zeros(3))
        self._smoother: FusionSmoother | None = None
        self._nav = None  # gtsam.NavState of the newest smoother state
        self._bias = None
        self._cov = np.zeros((9, 9))
        self._state_t_ns: int | None = None
        self._features = PlaneReference(np.zeros((0, 3)), self.cfg.lidar_noise.feature_voxel_m)
        self._mi: list[tuple[int, np.ndarray]] = []  # in-motion init: (t_ns, T_world_body) from LIDAR odometry
        self._mi_bias = (np.zeros(3), np.zeros(3))
        self._mi_threshold_scale = 1.0
        # first in-motion start: LIDAR steps with their IMU preintegration, to estimate gravity and level the world
        self._mi_steps: list[tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]] = []
        self._mi_level = False
        self.levelling: dict | None = None  # what the in-motion levelling found (None: not done)
        self._mi_seed_only = False
        self._mi_imu_ok = 0
        self._last_good: tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._imu_count_since_out = 0

    # ------------------------------------------------------------------ public API
    def process(self, record) -> list[NavStateEstimate]:
        """Consume one record; return the states it completed (per-scan, IMU-rate and keyframe states)."""
        if self._deferred_map is not None:
            self._flush_map()
        if isinstance(record, LidarScan):
            return self._on_scan_lidar_only(record) if self.mode == "lidar_only" else self._on_scan(record)
        if isinstance(record, ImuSample):
            return [] if self.mode == "lidar_only" else self._on_imu(record)
        if isinstance(record, GnssFix | CameraFrame | PoseStamped):
            return []  # GNSS never enters the estimate; camera and truth are not used here
        raise NavError(f"Localizer.process: not a record: {type(record).__name__}")

    def finish(self) -> list[NavStateEstimate]:
        """End of input: process scans still waiting for IMU (with the last IMU measurement held)."""
        if self.mode == "lidar_only":
            return []
        self._flush_map()
        out: list[NavStateEstimate] = []
        while self._pending:
            scan = self._pending.popleft()
            if self._last_imu is None:
                self.skipped.skip("lidar", "scans without IMU")
                continue
            t_last, acc, gyr = self._last_imu
            if (scan.t_end_ns - self._last_real_imu_ns) * 1e-9 > self.cfg.health.imu_stale_s:
                out.extend(self._scan_without_imu(scan))
                continue
            self._integrate(acc, gyr, scan.t_end_ns - t_last)
            self._last_imu = (scan.t_end_ns, acc, gyr)
            out.extend(self._handle_scan(scan))
        return out

    def run(self, records: Iterable) -> LocalizationResult:
        """Process a whole time-ordered stream (e.g. a :class:`hw.recording.Recording`) and collect the states."""
        result = LocalizationResult(mode=self.mode)
        for rec in records:
            self._collect(result, self.process(rec))
        self._collect(result, self.finish())
        result.skipped = {f"{stream}: {reason}": n for (stream, reason), n in sorted(self.skipped.items())}
        result.reinitializations = self.reinitializations
        return result

    @staticmethod
    def _collect(result: LocalizationResult, states: list[NavStateEstimate]) -> None:
        for s in states:
            if s.kind == "scan":
                result.scan_states.append(s)
            elif s.kind == "imu":
                result.imu_states.append(s)
            else:
                result.keyframe_states.append(s)

    # ------------------------------------------------------------------ LIDAR-only baseline
    def _on_scan_lidar_only(self, scan: LidarScan) -> list[NavStateEstimate]:
        if not self._scan_in_order(scan):
            return []
        ts = relative_timestamps(scan.t_offset_ns, self.cfg.kiss.deskew)
        # Records hold read-only arrays; KISS-ICP's pybind conversion needs writeable ones.
        self._kiss.register_frame(np.array(scan.points_xyz, dtype=np.float64, order="C", copy=True), ts)
        T = self.T_body_lidar @ np.asarray(self._kiss.last_pose) @ self.T_lidar_body
        t = scan.t_end_ns
        v = np.zeros(3)
        if self._prev_lo is not None and t > self._prev_lo[0]:
            v = (T[:3, 3] - self._prev_lo[1][:3, 3]) / ((t - self._prev_lo[0]) * 1e-9)
        self._prev_lo = (t, T)
        return [NavStateEstimate(t, T, v, None, Health.OK, "scan")]

    def _scan_in_order(self, scan: LidarScan) -> bool:
        if scan.n_points == 0:
            self.skipped.skip("lidar", "empty scans")
            return False
        if self._last_scan_end_ns is not None and scan.t_end_ns <= self._last_scan_end_ns:
            what = "duplicate scans" if scan.t_end_ns == self._last_scan_end_ns else "out-of-order scans"
            self.skipped.skip("lidar", what)
            return False
        self._last_scan_end_ns = scan.t_end_ns
        return True

    # ------------------------------------------------------------------ fused: input handling
    def _on_scan(self, scan: LidarScan) -> list[NavStateEstimate]:
        if self._state_t_ns is not None and scan.t_end_ns <= self._state_t_ns:
            self.skipped.skip("lidar", "scans older than the newest state")
            return []
        if scan.n_points and not self._any_point_in_range(scan):
            # Nothing for KISS-ICP to register (a covered window, every return inside the airframe radius): skipped
            # like an empty scan. Registering it raised NavError and ended the run (lidar_only carries on).
            self.skipped.skip("lidar", "scans with no point inside the range limits")
            return []
        if not self._scan_in_order(scan):
            return []
        self._pending.append(scan)
        out: list[NavStateEstimate] = []
        if self._last_imu is None and len(self._pending) >= _MAX_SCANS_WITHOUT_IMU:
            raise NavError(
                f"Localizer(mode='fused'): {len(self._pending)} LIDAR scans (up to t_ns={scan.t_ns}) and no IMU "
                "sample: the fused mode needs the IMU; use mode='lidar_only' for LIDAR-only recordings"
            )
        # The IMU stalled while scans keep coming: bridge the older scans with the held measurement.
        while len(self._pending) > 2 and self._last_imu is not None:
            old = self._pending.popleft()
            t_last, acc, gyr = self._last_imu
            # Staleness counts from the last REAL sample: bridging moves _last_imu forward, it must not extend itself.
            if (old.t_end_ns - self._last_real_imu_ns) * 1e-9 > self.cfg.health.imu_stale_s:
                out.extend(self._scan_without_imu(old))
                continue
            if old.t_end_ns > t_last:
                self._integrate(acc, gyr, old.t_end_ns - t_last)
                self._last_imu = (old.t_end_ns, acc, gyr)
            self.skipped.skip("imu", "scans bridged without IMU")
            out.extend(self._handle_scan(old))
        return out

    def _any_point_in_range(self, scan: LidarScan) -> bool:
        """Whether a point lies strictly inside (kiss.min_range_m, kiss.max_range_m), KISS-ICP's own range filter (it
        filters after deskewing, which moves points by the motion within the sweep: a scan whose points all sit
        within that of a limit can still end empty, and then registration raises NavError as before)."""
        k = self.cfg.kiss
        lo, hi = k.min_range_m**2, k.max_range_m**2
        p = scan.points_xyz
        for part in (p[:1024], p[1024:]):  # a usual scan answers on its first points
            d2 = np.einsum("ij,ij->i", part, part)
            if np.any((d2 > lo) & (d2 < hi)):
                return True
        return False

    def _integrate(self, acc: np.ndarray, gyr: np.ndarray, dt_ns: int) -> None:
        if dt_ns > 0:
            self._pim.integrateMeasurement(acc, gyr, dt_ns * 1e-9)

    def _on_imu(self, s: ImuSample) -> list[NavStateEstimate]:
        t = s.t_ns
        acc, gyr = s.accel_mps2, s.gyro_radps
        if self._last_imu is not None and t <= self._last_imu[0]:
            self.skipped.skip("imu", "duplicate stamps" if t == self._last_imu[0] else "out-of-order stamps")
            return []
        out: list[NavStateEstimate] = []
        if self._last_imu is None:
            self._last_imu = (t, acc, gyr)
            self._last_real_imu_ns = t
            self._buffer_for_init(t, acc, gyr)
            return out
        t0, acc0, gyr0 = self._last_imu
        real_gap_s = (t - self._last_real_imu_ns) * 1e-9
        self._last_real_imu_ns = t
        self.health_monitor.imu(t, real_gap_s)
        if real_gap_s > self.cfg.health.imu_stale_s:
            # An IMU outage: integrating a held sample over it would be fiction. Scans inside it are LIDAR-only
            # odometry (re-initialisation), and the smoother restarts once the IMU is back.
            self.skipped.skip("imu", "outages (not integrated)")
            while self._pending and self._pending[0].t_end_ns <= t:
                out.extend(self._scan_without_imu(self._pending.popleft()))
            if self._phase == "running":
                self._begin_reinit(t, "IMU outage")
            self._pim = new_pim(self._params, *self._mi_bias)
            self._last_imu = (t, acc, gyr)
            self._buffer_for_init(t, acc, gyr)
            return out
        if real_gap_s > self.cfg.health.imu_gap_s:
            self.skipped.skip("imu", "gaps bridged")
        am, gm = 0.5 * (acc0 + acc), 0.5 * (gyr0 + gyr)
        while self._pending and self._pending[0].t_end_ns <= t:
            scan = self._pending.popleft()
            te = scan.t_end_ns
            if te > t0:
                self._integrate(am, gm, te - t0)
                t0 = te
            out.extend(self._handle_scan(scan))
        self._integrate(am, gm, t - t0)
        self._last_imu = (t, acc, gyr)
        self._buffer_for_init(t, acc, gyr)
        if self._phase == "running":
            if not self._pending and (t - self._state_t_ns) * 1e-9 >= self.cfg.smoother.max_keyframe_interval_s:
                out.extend(self._add_state(t, None, kind="keyframe"))
            self._imu_count_since_out += 1
            if self._phase == "running" and self._imu_count_since_out >= self.cfg.imu_output_every:
                self._imu_count_since_out = 0
                out.append(self._imu_rate_state(t))
        return out

    def _buffer_for_init(self, t: int, acc: np.ndarray, gyr: np.ndarray) -> None:
        if self._phase != "collect":
            return
        self._init_buf.append((t, acc, gyr))
        horizon = int(4 * self.cfg.init.static_window_s * 1e9)
        while self._init_buf and self._init_buf[0][0] < t - horizon:
            self._init_buf.popleft()

    # ------------------------------------------------------------------ fused: states
    def _imu_rate_state(self, t: int) -> NavStateEstimate:
        pred = self._pim.predict(self._nav, self._bias)
        cov = propagate_covariance(self._cov, np.asarray(self._nav.attitude().matrix()), self._pim)
        T = np.asarray(pred.pose().matrix())
        v = np.asarray(pred.velocity(), float)
        health = self.health_monitor.assess(t)
        return NavStateEstimate(t, T, v, cov, health, "imu")

    def _scan_without_imu(self, scan: LidarScan) -> list[NavStateEstimate]:
        """A scan the IMU does not cover: LIDAR-only odometry inside the (re-)initialisation."""
        self._flush_map()
        self.skipped.skip("lidar", "scans without IMU (LIDAR-only odometry)")
        self._pim = new_pim(self._params, *self._mi_bias)
        if self._phase == "collect":
            return self._initialize(scan, force_motion=True)
        if self._phase == "running":
            self._begin_reinit(scan.t_end_ns, "IMU outage")
        return self._motion_init_step(scan)

    def _handle_scan(self, scan: LidarScan) -> list[NavStateEstimate]:
        self._flush_map()  # two scans completed by one IMU sample: the first one's map first
        if self._phase == "collect":
            return self._initialize(scan)
        if self._phase == "motion_init":
            return self._motion_init_step(scan)
        return self._fused_step(scan)

    def _scan_motion_lidar(self, T_wb_from: np.ndarray, t_from: int, T_wb_to: np.ndarray, scan: LidarScan):
        """LIDAR motion over the scan itself (start -> end), scaled from the motion between two states."""
        span = scan.t_end_ns - t_from
        if span <= 0 or scan.t_end_ns == scan.t_ns:
            return np.eye(4)
        delta_body = np.linalg.inv(T_wb_from) @ T_wb_to
        frac = (scan.t_end_ns - scan.t_ns) / span
        return self.T_lidar_body @ _se3_exp_scaled(delta_body, frac) @ self.T_body_lidar

    def _register(
        self,
        scan: LidarScan,
        T_wb_guess: np.ndarray,
        motion_lidar: np.ndarray,
        scale: float = 1.0,
        cov_guess: np.ndarray | None = None,
    ):
        ts = relative_timestamps(scan.t_offset_ns, self.cfg.kiss.deskew)
        thr = None
        confident = False
        if cov_guess is not None:
            k = self.cfg.kiss
            d = np.sqrt(np.clip(np.diag(cov_guess), 0.0, None))
            spread = float(d[3:6].max() + d[0:3].max() * k.guided_lever_m)
            thr = float(np.clip(spread, k.guided_min_threshold_m, k.initial_threshold_m))
            confident = scale == 1.0 and spread <= k.guided_min_threshold_m
        reg = self.front.register(
            scan.points_xyz, ts, T_wb_guess @ self.T_body_lidar, motion_lidar, scale, thr, confident=confident
        )
        return reg, reg.T_world_lidar @ self.T_lidar_body

    def _update_features(self, reg, T_wb: np.ndarray) -> None:
        T_wl = T_wb @ self.T_body_lidar
        pts = reg.frame_downsample @ T_wl[:3, :3].T + T_wl[:3, 3]
        n = self.cfg.lidar_noise
        self._features = PlaneReference(pts, n.feature_voxel_m, n.feature_levels)

    def _initialize(self, scan: LidarScan, force_motion: bool = False) -> list[NavStateEstimate]:
        """First scan: static start (gravity + gyro bias, v = 0) or the start of the in-motion initialisation."""
        te = scan.t_end_ns
        buf = [b for b in self._init_buf if b[0] <= te]
        t_arr = np.array([b[0] for b in buf], dtype=np.int64)
        acc = np.array([b[1] for b in buf]).reshape(-1, 3) @ self._R_body_imu.T
        gyr = np.array([b[2] for b in buf]).reshape(-1, 3) @ self._R_body_imu.T
        win = analyse_window(t_arr, acc, gyr, self.cfg.init)
        ic = self.cfg.init
        still_so_far = (
            win.n >= 2
            and win.accel_std_mps2 < ic.static_accel_std_mps2
            and win.gyro_std_radps < ic.static_gyro_std_radps
            and float(np.linalg.norm(win.gyro_mean_radps)) < ic.static_gyro_mean_radps
        )
        if still_so_far and not win.is_static and not force_motion:
            # Looks static but the window is still short: wait for it rather than start in-motion.
            self.skipped.skip("lidar", "scans before the static window completed")
            return []
        self._init_buf.clear()
        T_wb0 = np.eye(4)
        T_wb0[:3, :3] = rotation_from_gravity(win.accel_mean_mps2)
        if win.is_static and not force_motion:
            # The static window gives the gyro bias in the body frame; GTSAM wants it in the IMU frame.
            bg = self._R_body_imu.T @ win.gyro_mean_radps
            reg, _ = self._register(scan, T_wb0, np.eye(4))
            self._start_smoother(te, T_wb0, np.zeros(3), np.zeros(3), bg, static=True)
            self.front.integrate(reg, T_wb0 @ self.T_body_lidar, update_threshold=False)
            self._update_features(reg, T_wb0)
            return [self._scan_state(te)]
        self._phase = "motion_init"
        self._mi_bias = (np.zeros(3), np.zeros(3))
        reg, _ = self._register(scan, T_wb0, np.eye(4))
        self.front.integrate(reg, T_wb0 @ self.T_body_lidar, update_threshold=False)
        self._update_features(reg, T_wb0)
        self._mi = [(te, T_wb0)]
        self._mi_seed_only = False
        # The accelerometer's mean in motion includes the motion's own acceleration (a car's 0.5 m/s^2 is 3 deg of
        # tilt, one stale sample can be 10 deg): the first start re-levels the world from LIDAR + IMU (below).
        self._mi_level = self.cfg.init.gravity_scans > 0 and self._last_good is None and self.reinitializations == 0
        self._mi_steps = []
        self._pim = new_pim(self._params, *self._mi_bias)
        return [NavStateEstimate(te, T_wb0, np.zeros(3), None, Health.INITIALIZING, "scan")]

    def _motion_init_step(self, scan: LidarScan) -> list[NavStateEstimate]:
        """In-motion (re-)initialisation: LIDAR odometry with the gyro's rotation and a constant-velocity guess."""
        te = scan.t_end_ns
        t_prev, T_prev = self._mi[-1]
        dt_s = (te - t_prev) * 1e-9
        imu_ok = float(self._pim.deltaTij()) >= 0.5 * dt_s
        v = np.zeros(3)
        delta = np.eye(4)
        if len(self._mi) >= 2:
            (ta, Ta), (tb, Tb) = self._mi[-2], self._mi[-1]
            v = (Tb[:3, 3] - Ta[:3, 3]) / ((tb - ta) * 1e-9)
            delta = _se3_exp_scaled(np.linalg.inv(Ta) @ Tb, dt_s / ((tb - ta) * 1e-9))
        elif self._last_good is not None:
            v = self._last_good[2]
        T_guess = np.eye(4)
        # Rotation from the gyro when it covers the step, else KISS-ICP's constant-velocity model.
        T_guess[:3, :3] = T_prev[:3, :3] @ (np.asarray(self._pim.deltaRij().matrix()) if imu_ok else delta[:3, :3])
        T_guess[:3, 3] = T_prev[:3, 3] + v * dt_s
        motion = self._scan_motion_lidar(T_prev, t_prev, T_guess, scan)
        reg, T_wb = self._register(scan, T_guess, motion, self._mi_threshold_scale)
        if self._mi_level:
            if float(self._pim.deltaTij()) >= 0.95 * dt_s and not self._mi_seed_only:
                self._mi_steps.append((T_prev.copy(), T_wb.copy(), dt_s, np.asarray(self._pim.deltaPij(), float),
                                       np.asarray(self._pim.deltaVij(), float),
                                       np.asarray(self._pim.deltaRij().matrix(), float)))
                self._mi_steps = self._mi_steps[-self.cfg.init.gravity_scans :]
            else:
                self._mi_steps = []  # the IMU does not cover this step: the chain restarts
        self._pim = new_pim(self._params, *self._mi_bias)
        # As plain KISS-ICP does, the registration is trusted here even when the quality cannot be judged (too
        # few planar matches): there is no other source of position yet.
        self.front.integrate(reg, reg.T_world_lidar)
        self._update_features(reg, T_wb)
        if self._mi_seed_only:
            # The seed was a guess (re-initialisation); the odometry starts at the first registered scan.
            self._mi = []
            self._mi_seed_only = False
        self._mi.append((te, T_wb))
        self._mi = self._mi[-(self.cfg.init.motion_scans + 1) :]
        self._mi_threshold_scale = 1.0
        self._mi_imu_ok = self._mi_imu_ok + 1 if imu_ok else 0
        if len(self._mi) <= self.cfg.init.motion_scans or self._mi_imu_ok < self.cfg.init.motion_scans:
            return [NavStateEstimate(te, T_wb, v, None, Health.INITIALIZING, "scan")]
        if self._mi_level:
            if len(self._mi_steps) < self.cfg.init.gravity_scans:
                return [NavStateEstimate(te, T_wb, v, None, Health.INITIALIZING, "scan")]
            levelled = self._level_world(reg)
            if levelled is not None:
                T_wb, v_level = levelled
                self._mi = [(t, self._apply_level(T)) for t, T in self._mi]
                self._mi[-1] = (te, T_wb)
        t_s = np.array([(t - te) * 1e-9 for t, _ in self._mi])
        P = np.array([T[:3, 3] for _, T in self._mi])
        # Quadratic fit through the LIDAR positions, slope at the newest scan = its velocity.
        cols = [np.ones_like(t_s), t_s] + ([t_s**2] if len(t_s) >= 3 else [])
        A = np.stack(cols, axis=1)
        coef, *_ = np.linalg.lstsq(A, P, rcond=None)
        v0 = coef[1]
        if self._mi_level:
            self._mi_level = False
            if self.levelling is not None and self.levelling["applied"]:
                v0 = v_level  # the levelling's joint solution uses the IMU too: better than the LIDAR-only fit
        self._start_smoother(te, T_wb, v0, *self._mi_bias, static=False)
        self._mi = []
        return [self._scan_state(te)]

    def _apply_level(self, T: np.ndarray) -> np.ndarray:
        out = T.copy()
        out[:3, :] = self._level_R @ T[:3, :]
        return out

    def _level_world(self, reg) -> tuple[np.ndarray, np.ndarray] | None:
        """Estimate gravity in the provisional world of the in-motion start and rotate that world (poses, map,
        features) so that gravity is -z. Returns (levelled newest T_world_body, its velocity), or None (rejected).

        For each LIDAR step i -> j (poses from LIDAR odometry, dt) with the IMU preintegration (dp, dv, body frame i):
        ``p_j - p_i - R_i dp = v_i dt + g dt^2 / 2`` and ``v_j - v_i - g dt = R_i dv``; the velocities and g are
        solved jointly by least squares (LIDAR positions ~2 cm, preintegrated velocity ~1 cm/s). The attitudes
        ``R_i`` are the gyro's chain (drift ~ bias x 1 s, a tenth of a degree), anchored to the LIDAR attitudes by
        their chordal mean: LIDAR odometry alone drifts about a degree per second in rotation early on, and every
        degree of attitude error is a degree of tilt in the estimated gravity."""
        steps = self._mi_steps
        n = len(steps)
        chain = [np.eye(3)]
        for st in steps[:-1]:
            chain.append(chain[-1] @ st[5])
        M = sum(st[0][:3, :3] @ C.T for st, C in zip(steps, chain, strict=True))
        U, _, Vt = np.linalg.svd(M)
        R0 = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        R_att = [R0 @ C for C in chain]
        nv = 3 * (n + 1)
        rows, rhs, w = [], [], []
        sig_p, sig_v = 0.02, 0.01
        for k, (Ti, Tj, dt, dp, dv, _dR) in enumerate(steps):
            Ri = R_att[k]
            for ax in range(3):
                a = np.zeros(nv + 3)
                a[3 * k + ax] = dt
                a[nv + ax] = 0.5 * dt * dt
                rows.append(a)
                rhs.append((Tj[:3, 3] - Ti[:3, 3] - Ri @ dp)[ax])
                w.append(1.0 / sig_p)
                b = np.zeros(nv + 3)
                b[3 * (k + 1) + ax] = 1.0
                b[3 * k + ax] = -1.0
                b[nv + ax] = -dt
                rows.append(b)
                rhs.append((Ri @ dv)[ax])
                w.append(1.0 / sig_v)
        W = np.array(w)
        sol, *_ = np.linalg.lstsq(np.array(rows) * W[:, None], np.array(rhs) * W, rcond=None)
        g_est = sol[nv:]
        g_ref = self.cfg.rig.gravity_mps2
        mag = float(np.linalg.norm(g_est))
        tilt = float(np.degrees(np.arccos(np.clip(-g_est[2] / max(mag, 1e-9), -1.0, 1.0))))
        ok = abs(mag - g_ref) <= self.cfg.init.gravity_tolerance * g_ref
        self.levelling = {"applied": bool(ok), "gravity_mps2": mag, "tilt_deg": tilt, "steps": n}
        if not ok:
            self.skipped.skip("nav", "in-motion levelling rejected (gravity magnitude off)")
            return None
        self._level_R = rotation_between(g_est / mag, np.array([0.0, 0.0, -1.0]))
        Rc = self._level_R
        pts = np.asarray(self.front.local_map.point_cloud(), dtype=np.float64)
        self.front.replace_map(pts @ Rc.T)
        T_wb = self._apply_level(steps[-1][1])
        self._update_features(reg, T_wb)
        return T_wb, Rc @ sol[3 * n : 3 * n + 3]

    def _start_smoother(self, t_ns: int, T_wb: np.ndarray, v: np.ndarray, ba, bg, static: bool) -> None:
        ic = self.cfg.init
        imu = self.cfg.rig.imu
        rp = ic.sigma_rollpitch_static_rad if static else ic.sigma_rollpitch_motion_rad
        sv = ic.sigma_velocity_static_mps if static else ic.sigma_velocity_motion_mps
        first = self._last_good is None and self.reinitializations == 0
        # The very first state defines the world frame (tight); a re-initialisation inherits the map's frame,
        # so it gets the LIDAR's own uncertainty instead.
        if first:
            pose_sig = np.array([rp, rp, ic.sigma_yaw_rad] + [ic.sigma_position_m] * 3)
        else:
            n = self.cfg.lidar_noise
            pose_sig = np.array([n.sigma_rot_rad * 3] * 3 + [n.sigma_trans_m * 3] * 3)
        self._smoother = FusionSmoother(self.cfg.smoother)
        self._smoother.initialize(
            t_ns,
            T_wb,
            v,
            ba,
            bg,
            pose_sig,
            sv,
            max(imu.accel_bias_sigma, 1e-6) if static else max(imu.accel_bias_sigma, 1e-6) * 10,
            max(imu.gyro_bias_sigma, 1e-7) * (1 if static else 10),
        )
        self._state_t_ns = t_ns
        self._read_state()
        self._phase = "running"
        self.health_monitor.reset(t_ns)

    def _read_state(self) -> None:
        import gtsam

        st = self._smoother.state()
        self._nav = gtsam.NavState(gtsam.Rot3(st.T_world_body[:3, :3]), st.T_world_body[:3, 3], st.v_world_mps)
        self._bias = gtsam.imuBias.ConstantBias(st.accel_bias_mps2, st.gyro_bias_radps)
        self._cov = st.covariance
        self._T_wb = st.T_world_body
        self._pim = new_pim(self._params, st.accel_bias_mps2, st.gyro_bias_radps)
        self._imu_count_since_out = 0

    def _scan_state(self, t_ns: int, kind: str = "scan") -> NavStateEstimate:
        health = self.health_monitor.assess(t_ns)
        return NavStateEstimate(
            t_ns,
            self._T_wb.copy(),
            np.asarray(self._nav.velocity(), float),
            self._cov.copy(),
            health,
            kind,
            np.asarray(self._bias.accelerometer(), float),
            np.asarray(self._bias.gyroscope(), float),
        )

    def _fused_step(self, scan: LidarScan) -> list[NavStateEstimate]:
        te = scan.t_end_ns
        pred = self._pim.predict(self._nav, self._bias)
        T_pred = np.asarray(pred.pose().matrix())
        cov_pred = propagate_covariance(self._cov, self._T_wb[:3, :3], self._pim)
        motion = self._scan_motion_lidar(self._T_wb, self._state_t_ns, T_pred, scan)
        reg, T_icp = self._register(scan, T_pred, motion, cov_guess=cov_pred)
        noise = self.cfg.lidar_noise
        q = registration_quality(reg.source_lidar, reg.T_world_lidar, self.T_body_lidar, self._features, noise)
        factor = None
        if q.covariance is not None:
            cov_l = q.covariance
            if noise.tilt_sigma_rad > 0:
                cov_l = cov_l + np.diag([noise.tilt_sigma_rad**2] * 2 + [0.0] * 4)
            d2 = self._gate(T_pred, cov_pred, T_icp, cov_l)
            if d2 < noise.gate_chi2:
                factor = (T_icp, cov_l)
                self.health_monitor.lidar_accepted(te, q.n_degenerate > 0, d2)
            else:
                self.skipped.skip("lidar", "scans gated out (disagree with IMU)")
                self.health_monitor.lidar_rejected()
        else:
            # No data is not disagreement: the scan is just not used (health ages to degraded, then stale).
            self.skipped.skip("lidar", "scans with too few planar matches")
        out = self._add_state(te, factor, kind="scan")
        if self._phase != "running":  # diverged inside _add_state
            return out
        if factor is not None:
            # Only accepted scans enter the map: a rejected one may carry a wrong pose (bad IMU or bad ICP), and a
            # map corrupted once would mislead every later registration, the re-initialisation's included.
            # The state is returned first and the map maintenance (~3 ms) runs at the start of the next call, as a
            # real-time LIDAR-inertial odometry publishes before it updates its map: the next scan needs the map
            # 100 ms later, the guidance needs the state now.
            self._deferred_map = (reg, self._T_wb @ self.T_body_lidar, self._T_wb.copy())
        return out

    def _flush_map(self) -> None:
        """Run the deferred map maintenance of the last accepted scan (no-op when there is none)."""
        if self._deferred_map is None:
            return
        reg, T_wl, T_wb = self._deferred_map
        self._deferred_map = None
        self.front.integrate(reg, T_wl)
        self._update_features(reg, T_wb)

    def _gate(self, T_pred: np.ndarray, cov_pred: np.ndarray, T_icp: np.ndarray, cov_lidar: np.ndarray) -> float:
        """Mahalanobis^2 of the ICP pose against the IMU prediction (both in the body tangent at the prediction),
        to be tested against ``lidar_noise.gate_chi2`` (inf when the combined covariance is singular)."""
        import gtsam

        xi = np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(T_pred) @ T_icp)))
        J = np.eye(6)
        J[3:6, 3:6] = T_pred[:3, :3].T  # world position error -> body translation
        P = J @ cov_pred[:6, :6] @ J.T
        S = P + cov_lidar
        try:
            return float(xi @ np.linalg.solve(S, xi))
        except np.linalg.LinAlgError:
            return float("inf")

    def _add_state(self, t_ns: int, factor, kind: str) -> list[NavStateEstimate]:
        pred = self._pim.predict(self._nav, self._bias)
        try:
            if factor is None:
                self._smoother.add_state(t_ns, self._pim, pred)
            else:
                self._smoother.add_state(t_ns, self._pim, pred, factor[0], factor[1])
            self._state_t_ns = t_ns
            self._read_state()
            reason = self.health_monitor.divergence(
                np.asarray(self._nav.velocity()),
                np.asarray(self._bias.accelerometer()),
                np.asarray(self._bias.gyroscope()),
                self._cov,
            )
        except RuntimeError as err:  # GTSAM: indeterminant system, key errors after a broken update
            reason = f"smoother failure: {err}"
        if reason:
            state = NavStateEstimate(
                t_ns,
                np.asarray(pred.pose().matrix()),
                np.asarray(pred.velocity(), float),
                None,
                Health.DIVERGED,
                kind,
            )
            self._begin_reinit(t_ns, reason)
            return [state]
        state = self._scan_state(t_ns, kind)
        if state.health in (Health.OK, Health.DEGRADED) and factor is not None:
            self._last_good = (
                t_ns,
                state.T_world_body,
                state.v_world_mps,
                state.accel_bias_mps2,
                state.gyro_bias_radps,
            )
        return [state]

    def _begin_reinit(self, t_ns: int, reason: str) -> None:
        """Controlled re-initialisation: restart from the last good state in the same world frame and map."""
        self.reinitializations += 1
        self.skipped.skip("nav", f"re-initialisations ({reason.split(':')[0]})")
        self._phase = "motion_init"
        self._smoother = None
        if self._last_good is not None:
            t_g, T_g, v_g, ba, bg = self._last_good
            T0 = T_g.copy()
            T0[:3, 3] = T_g[:3, 3] + v_g * (t_ns - t_g) * 1e-9  # constant velocity since the last good state
            self._mi = [(t_ns, T0)]
            self._mi_bias = (ba, bg) if np.all(np.abs(ba) < 0.2) else (np.zeros(3), bg)
        else:
            self._mi = [(t_ns, self._T_wb.copy())]
            self._mi_bias = (np.zeros(3), np.zeros(3))
        self._mi_seed_only = True
        self._mi_imu_ok = 0
        self._mi_threshold_scale = 3.0
        self.front.reset_threshold()
        self._pim = new_pim(self._params, *self._mi_bias)
        self._state_t_ns = t_ns
