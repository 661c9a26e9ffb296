"""KITTI replay: the REAL KITTI 00 IMU, GPS and ground-truth motion, with VLP-16 sweeps ray-cast from a procedural
street scene built along the real path. The project's long real-motion benchmark (3.7 km, 471 s, ~4700 sweeps).

Sources and assumptions (each one checked or stated):

- Reading: :class:`hw.kitti.KittiRecording` (the project's KITTI reader) gives the IMU, GPS and truth records and the
  extrinsics, so the replay and the real folder share one clock and one set of frames. Clock: OXTS time of day,
  ``t_ns = round(time_of_day_s * 1e9)``; truth t = 0 (first camera frame) at 46535.00 s. Verified here by
  :func:`clock_offset_check` (truth yaw rate against the gyro z axis over the whole drive): the RMS residual is
  smallest within +-10 ms of 46535.00 s (see the test and the run notes).
- IMU: ``KittiEquivBiasedImu.txt`` rows as recorded, but for its dropouts (below): OXTS RT3003 at 100 Hz; its first
  row is isolated, followed by a 1.9 s gap, both kept. IMU frame = body frame = OXTS (x forward, y left, z up), as
  GTSAM's KITTI example uses it (BodyP identity); specific force (+9.8 on z at rest), rad/s. Its biases are whatever the real sensor had.
- IMU dropouts: in 8 stretches of 1.5-1.7 s (12.6 s of the 471 s: 35.9, 198.2, 202.6, 219.2, 235.8, 278.5, 305.1,
  307.3 s after truth t = 0) the IMU file's rows are a straight line drawn across a dropout of the unit (found by
  :func:`interpolated_imu_spans`), and KITTI's poses hold a constant twist through the same stretches. Neither is a
  measurement, and across a dropout they disagree with each other and with the measured poses after it by up to
  11 deg of yaw and 4 deg of pitch; replaying them made the fused localizer's gyro contradict the sweeps by degrees
  four times within 40 s (198-237 s), which is where its drift on the full replay came from. The replay bridges each
  dropout with a smooth motion between the refined states on either side and re-synthesises the IMU rows inside
  from that motion (:func:`refine_truth_with_imu`), so that the IMU measures what the LIDAR sees there too; the
  other 97 % of the rows are replayed as recorded. ``keep_interpolated_imu=True`` restores the old behaviour.
- GPS: ``KittiGps_converted.txt`` (1 Hz, local metres taken as ENU) turned into WGS-84 by hw.kitti around its
  documented nominal origin ``hw.kitti.KITTI_NOMINAL_ORIGIN_LLA`` (Karlsruhe); the replay does not re-project it.
  It lives in the reader's local frame, not the replay's gravity-aligned world: GPS is evaluation-only anyway.
- Truth: KITTI's camera-0 poses, mapped by hw.kitti to ``T_world_body`` with world = body at the first pose
  (camera-0 <-> IMU via ``Tr`` (velodyne -> camera 0) and ``calib_imu_to_velo``). That frame is NOT level: the car's
  first attitude is tilted, so world z would drift by ~20 m over the drive. The replay rotates the world about its
  origin so that gravity is -z: the gravity direction is estimated as the time average of ``R_world_body f_imu`` over
  the drive (the mean kinematic acceleration of a 471 s drive is ~0.01 m/s^2; accelerometer bias adds ~0.1 deg),
  and the smallest rotation taking it to +z is applied (yaw untouched). World = ENU-like, origin = IMU at truth t=0.
- LIDAR: a VLP-16 Puck LITE model (``hw.rig.LidarModel`` defaults) mounted where KITTI's HDL-64E is, i.e.
  ``T_body_lidar = inv(T_velo_imu)`` from ``calib_imu_to_velo`` (1.73 m above the road, 0.80 m above the IMU).
  Sweeps free-run at 10 Hz from the first truth time, back to back; every firing's ray starts at the lidar pose at
  its firing time, from geodesic SE(3) interpolation ``T_k exp(s log(T_k^-1 T_k+1))`` between the ~10 Hz truth
  poses (so the motion distortion follows the real motion, piecewise-constant twist between truth poses).
- Scene: the ground is a smooth heightfield following the road under the truth path (IMU height minus its height
  above the road, 1.73 - 0.80 = 0.93 m, nearest-path values on a 2 m grid, Gaussian-smoothed). Where the drive
  revisits a street, KITTI's truth disagrees with itself in height (0.34 m median, up to 1.1 m between passes, checked
  here), so the one static ground sits up to ~0.8 m off the road under some passes (median 0.0 m); buildings of varied
  size on both sides, set back 7-13 m from the path centre and rejected if any part of the path (from any pass of
  the drive: KITTI 00 revisits streets) comes within 5 m of them; poles and trees 5-7 m from the path (3 m
  clearance). Deterministic per seed.
- Truth records: the real truth poses at their own times (no resampling); stamps of the sweeps are sweep starts.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field

from eval.sim.lidar import simulate_sweep, sweep_pattern
from eval.sim.raycast import HeightfieldGround
from eval.sim.scene import Scene, SceneBuilder
from eval.sim.trajectory import se3_exp, se3_log
from hw.config_base import StrictConfig
from hw.errors import ConfigError, ReaderError
from hw.records import GnssFix, ImuSample, PoseStamped, Record
from hw.rig import LidarModel
from saa_nav.initialization import rotation_between

__all__ = ["KittiReplayConfig", "KittiReplayPlan", "TruthInterpolator", "clock_offset_check", "interpolated_imu_spans",
           "plan_kitti_replay", "refine_truth_with_imu", "simulate_kitti_replay"]

LIDAR_HEIGHT_ABOVE_ROAD_M = 1.73  # KITTI setup: the Velodyne's height above the road
# KITTI's held twist runs one pose past the IMU's interpolated rows (e.g. rows to 199.78 s, held poses to 199.87 s).
_DROPOUT_POSE_MARGIN_S = 0.15


class KittiReplayConfig(StrictConfig):
    """Options of the KITTI replay."""

    seed: int = Field(0, ge=0, description="numpy seeds are non-negative")
    duration_s: float | None = Field(None, gt=0, description="replay only the first S seconds of the truth")
    lidar: LidarModel = LidarModel()
    lidar_noise: bool = True
    truth_t0_s: float = 46535.00
    gravity_align: bool = True
    building_setback_m: tuple[float, float] = (7.0, 13.0)
    building_clearance_m: float = Field(5.0, gt=0)
    building_height_m: tuple[float, float] = (5.0, 22.0)
    building_gap_m: tuple[float, float] = (3.0, 14.0)
    refine_truth: bool = Field(True, description="make the motion consistent with the real IMU (see the module doc)")
    truth_sigma_m: float = Field(0.15, gt=0, description="KITTI pose accuracy assumed by the refinement")
    truth_sigma_deg: float = Field(0.3, gt=0)
    keep_interpolated_imu: bool = Field(
        False,
        description="replay the IMU rows the dataset interpolated across the unit's dropouts as they are (they "
        "contradict the motion by degrees); default: bridge the dropouts (see refine_truth_with_imu)",
    )


class TruthInterpolator:
    """Geodesic SE(3) interpolation of truth poses (K, 4, 4) at times (K,) s; twists precomputed per segment."""

    def __init__(self, t_s: np.ndarray, T: np.ndarray) -> None:
        if t_s.ndim != 1 or t_s.size < 2 or np.any(np.diff(t_s) <= 0):
            raise ConfigError("TruthInterpolator: need >= 2 strictly increasing truth times")
        self.t_s = t_s
        self.T = T
        self.xi = se3_log(np.linalg.inv(T[:-1]) @ T[1:])

    def __call__(self, q_s: np.ndarray) -> np.ndarray:
        q = np.clip(np.asarray(q_s, float), self.t_s[0], self.t_s[-1])
        k = np.clip(np.searchsorted(self.t_s, q, side="right") - 1, 0, self.t_s.size - 2)
        s = (q - self.t_s[k]) / (self.t_s[k + 1] - self.t_s[k])
        return self.T[k] @ se3_exp(s[:, None] * self.xi[k])


@dataclass
class KittiReplayPlan:
    """The loaded recording, the aligned truth, the scene and the sweep schedule."""

    cfg: KittiReplayConfig
    scene: Scene
    truth: TruthInterpolator  # sim time (s of the OXTS clock) -> T_world_body
    T_body_lidar: np.ndarray
    imu: list[ImuSample]
    gnss: list[GnssFix]
    truth_records: list[PoseStamped]
    sweep_t_ns: np.ndarray
    t0_ns: int
    duration_s: float
    path_length_m: float
    R_align: np.ndarray
    clock_offsets_s: np.ndarray  # candidate offsets to truth t0 checked by clock_offset_check
    clock_rms_radps: np.ndarray  # yaw-rate residual at each
    notes: dict[str, str] = field(default_factory=dict)
    imu_noise: object = None  # hw.rig.ImuNoise of the real IMU (the KITTI metadata), for the localizer

    def R_align_T(self) -> np.ndarray:
        """4x4 of the gravity alignment applied to KITTI's world (rotation about the origin)."""
        A = np.eye(4)
        A[:3, :3] = self.R_align
        return A


def clock_offset_check(t_truth_s, T_truth, t_imu_s, gyro, offsets_s) -> np.ndarray:
    """RMS residual (rad/s) between the truth yaw rate (body z, from successive truth rotations) and the gyro z
    axis, for each candidate clock offset (s) added to the truth times."""
    from eval.sim.trajectory import so3_log

    dR = np.swapaxes(T_truth[:-1, :3, :3], 1, 2) @ T_truth[1:, :3, :3]
    w = so3_log(dR)[:, 2] / np.diff(t_truth_s)
    tm = 0.5 * (t_truth_s[1:] + t_truth_s[:-1])
    out = []
    for off in offsets_s:
        # Average the gyro over each truth interval (the truth rate is a mean rate over that interval).
        c = np.concatenate([[0.0], np.cumsum(gyro[:-1, 2] * np.diff(t_imu_s))])
        a = np.interp(t_truth_s[:-1] + off, t_imu_s, c)
        b = np.interp(t_truth_s[1:] + off, t_imu_s, c)
        g = (b - a) / np.diff(t_truth_s)
        ok = (t_truth_s[:-1] + off > t_imu_s[0] + 2.5) & (t_truth_s[1:] + off < t_imu_s[-1]) & np.isfinite(tm)
        out.append(float(np.sqrt(np.mean((g[ok] - w[ok]) ** 2))))
    return np.array(out)


def interpolated_imu_spans(t_s: np.ndarray, accel: np.ndarray, gyro: np.ndarray, min_samples: int = 10,
                           gyro_tol_radps2: float = 1e-3, accel_tol_mps3: float = 1e-2) -> np.ndarray:
    """(K, 2) start/end times (s) of stretches where the IMU rows are a straight line in time on all six axes:
    samples made up by linear interpolation across a dropout of the unit, not measured.

    KITTI 00's ``KittiEquivBiasedImu.txt`` has 8 such stretches of 1.5-1.7 s (12.6 s in all: 35.9, 198.2, 202.6,
    219.2, 235.8, 278.5, 305.1, 307.3 s after truth t = 0); KITTI's poses hold a constant twist through the same
    dropouts. A measured row's slope changes by more than 0.07 rad/s^2 from one sample to the next in 95 % of the
    drive (OXTS noise alone does that); an interpolated one by < 1e-9. t_s (N,) s, accel (N, 3), gyro (N, 3)."""
    if t_s.size < min_samples + 2:
        return np.zeros((0, 2))
    dt = np.diff(t_s)[:, None]
    bend_g = np.abs(np.diff(np.diff(gyro, axis=0) / dt, axis=0)).max(axis=1)
    bend_a = np.abs(np.diff(np.diff(accel, axis=0) / dt, axis=0)).max(axis=1)
    straight = np.r_[False, (bend_g < gyro_tol_radps2) & (bend_a < accel_tol_mps3), False]
    # straight[i + 1] is True when sample i + 1 lies on the line through samples i and i + 2.
    edges = np.diff(straight.astype(np.int8))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    keep = ends - starts >= min_samples
    return np.column_stack([t_s[starts[keep]], t_s[ends[keep] + 1]]) if keep.any() else np.zeros((0, 2))


def refine_truth_with_imu(ts: np.ndarray, T: np.ndarray, ti: np.ndarray, acc: np.ndarray, gyr: np.ndarray,
                          noise, gravity_mps2: float, sigma_m: float, sigma_rad: float,
                          dropout_spans_s: np.ndarray | None = None, rng: np.random.Generator | None = None):
    """KITTI's poses made consistent with the real IMU: a GTSAM batch smoother with a state (pose, velocity,
    bias) at every truth time, a CombinedImuFactor between consecutive states (the IMU's own noise model) and the
    KITTI pose as a prior (``sigma_m``, ``sigma_rad``). Only truth times inside continuous IMU coverage are kept.

    Why: KITTI's 10 Hz poses come from an offline GPS/INS solution and move in steps at places (speed constant to
    the mm/s for 1.5 s, then a 0.25 m/s step, 36-38 s into sequence 00), which no vehicle does; the real IMU
    disagrees with them there by 0.3-0.6 m/s over a second. Sweeps ray-cast along such steps and the real IMU then
    contradict each other, and a benchmark of IMU + LIDAR fusion would measure that contradiction.

    IMU dropouts (``dropout_spans_s`` (M, 2) s, from :func:`interpolated_imu_spans`): there the IMU rows are a
    straight line drawn across the dropout and KITTI's poses a held twist, neither measured; across the 1.5 s the
    two disagree with each other and with the measured poses after the dropout by up to 11 deg of yaw and 4 deg of
    pitch (KITTI 00 at 278 s and 219 s). The smoother then has no IMU factor and no KITTI prior over the dropout
    (states from its start to ``_DROPOUT_POSE_MARGIN_S`` after its end are left out); the motion across it is a
    cubic Hermite curve between the refined states on either side (position, velocity; rotation in the tangent
    space with the measured body rates at the ends), and the IMU rows inside are re-synthesised from that curve
    (specific force and rate, plus the refined bias before the dropout and white noise at the IMU's densities),
    so that the replayed IMU measures the motion the sweeps are cast along. ``rng`` draws that noise (None: none).

    Returns (t_s (K,), T (K, 4, 4) refined poses at the kept truth times (on the curve inside dropouts),
    dense_t_s (M,), dense_T (M, 4, 4) at every IMU sample in between (the IMU integrated from each refined state,
    the curve inside dropouts), first kept truth index, the re-synthesised IMU rows (row indices (R,), accel (R, 3),
    gyro (R, 3)))."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    dt_imu = np.diff(ti)
    gap = np.nonzero(dt_imu > 0.05)[0]
    t_first = ti[gap[-1] + 1] if gap.size else ti[0]  # continuous IMU from here (KITTI 00: after its 1.9 s gap)
    if gap.size and ti[gap[-1] + 1] > ts[-1] - 10.0:
        raise ConfigError("refine_truth_with_imu: the IMU is not continuous over the drive")
    keep = np.nonzero((ts >= t_first) & (ts <= ti[-1]))[0]
    ts_k, T_k = ts[keep], T[keep]
    spans = np.zeros((0, 2)) if dropout_spans_s is None else np.asarray(dropout_spans_s, float).reshape(-1, 2)
    inside = np.zeros(len(ts_k), bool)
    for a, b in spans:
        inside |= (ts_k > a) & (ts_k < b + _DROPOUT_POSE_MARGIN_S)
    inside[0] = inside[-1] = False  # the drive's first and last truth poses always anchor it
    node = np.nonzero(~inside)[0]  # truth states in the graph
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity_mps2)
    I3 = np.eye(3)
    p.setAccelerometerCovariance(I3 * noise.accel_noise_density**2)
    p.setGyroscopeCovariance(I3 * noise.gyro_noise_density**2)
    p.setIntegrationCovariance(I3 * 1e-8)
    p.setBiasAccCovariance(I3 * noise.accel_bias_random_walk**2)
    p.setBiasOmegaCovariance(I3 * noise.gyro_bias_random_walk**2)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rad] * 3 + [sigma_m] * 3))
    P = T_k[:, :3, 3]
    v0 = np.gradient(P, ts_k, axis=0)
    bias0 = gtsam.imuBias.ConstantBias()

    def bridged(i: int, j: int) -> bool:
        """True when the interval between truth states i < j overlaps a dropout (no IMU factor across it)."""
        return bool(np.any((spans[:, 0] < ts_k[j]) & (spans[:, 1] > ts_k[i])))

    for n, k in enumerate(node):
        graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(T_k[k]), pose_noise))
        values.insert(X(k), gtsam.Pose3(T_k[k]))
        values.insert(V(k), v0[k])
        values.insert(B(k), bias0)
        if n == 0:
            graph.add(gtsam.PriorFactorConstantBias(B(k), bias0, gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
            graph.add(gtsam.PriorFactorVector(V(k), v0[k], gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
            continue
        if bridged(node[n - 1], k):
            # After a dropout: the bias walks on as the IMU model says (a fresh bias prior on a stretch as short as
            # the 0.3 s between KITTI's dropouts at 306.7 and 307.3 s leaves GTSAM an indeterminate system), and
            # the velocity gets a weak prior (the poses and the IMU fix it within a few states).
            dts = math.sqrt(ts_k[k] - ts_k[node[n - 1]])
            walk = np.array([noise.accel_bias_random_walk] * 3 + [noise.gyro_bias_random_walk] * 3) * dts
            graph.add(gtsam.BetweenFactorConstantBias(B(node[n - 1]), B(k), bias0,
                                                      gtsam.noiseModel.Diagonal.Sigmas(walk)))
            graph.add(gtsam.PriorFactorVector(V(k), v0[k], gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
            continue
        pim = _integrate(p, bias0, ti, acc, gyr, ts_k[node[n - 1]], ts_k[k])
        graph.add(gtsam.CombinedImuFactor(X(node[n - 1]), V(node[n - 1]), X(k), V(k), B(node[n - 1]), B(k), pim))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(50)
    res = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()
    T_out = np.array(T_k, float)
    for k in node:
        T_out[k] = res.atPose3(X(k)).matrix()
    dense_t, dense_T = [], []
    rows, rows_acc, rows_gyr = [], [], []
    g_world = np.array([0.0, 0.0, -gravity_mps2])
    for n in range(len(node) - 1):
        i, j = node[n], node[n + 1]
        bias = res.atConstantBias(B(i))
        q = np.nonzero((ti > ts_k[i]) & (ti < ts_k[j]))[0]
        dense_t.append(ts_k[i])
        dense_T.append(T_out[i])
        if not bridged(i, j):
            nav = gtsam.NavState(res.atPose3(X(i)), res.atVector(V(i)))
            for r in q:
                pim = _integrate(p, bias, ti, acc, gyr, ts_k[i], ti[r])
                dense_t.append(ti[r])
                dense_T.append(pim.predict(nav, bias).pose().matrix())
            continue
        # A dropout: the Hermite curve from state i to state j, and the IMU re-synthesised along it.
        w_i = gyr[max(int(np.searchsorted(ti, ts_k[i], side="right")) - 1, 0)] - bias.gyroscope()
        w_j = gyr[max(int(np.searchsorted(ti, ts_k[j], side="right")) - 1, 0)] - res.atConstantBias(B(j)).gyroscope()
        curve = _HermiteBridge(ts_k[i], T_out[i], res.atVector(V(i)), w_i, ts_k[j], T_out[j], res.atVector(V(j)), w_j)
        for k in range(i + 1, j):
            T_out[k] = curve.pose(np.array([ts_k[k]]))[0]
        if q.size:
            Tq = curve.pose(ti[q])
            dense_t.extend(ti[q])
            dense_T.extend(Tq)
            R = Tq[:, :3, :3]
            f = np.einsum("nji,nj->ni", R, curve.accel(ti[q]) - g_world) + bias.accelerometer()
            w = curve.body_rate(ti[q]) + bias.gyroscope()
            if rng is not None:
                rate = 1.0 / float(np.median(np.diff(ti)))
                f = f + rng.normal(0.0, noise.accel_noise_density * math.sqrt(rate), f.shape)
                w = w + rng.normal(0.0, noise.gyro_noise_density * math.sqrt(rate), w.shape)
            rows.append(q)
            rows_acc.append(f)
            rows_gyr.append(w)
    dense_t.append(ts_k[-1])
    dense_T.append(T_out[-1])
    patch = (
        np.concatenate(rows) if rows else np.zeros(0, np.int64),
        np.concatenate(rows_acc) if rows else np.zeros((0, 3)),
        np.concatenate(rows_gyr) if rows else np.zeros((0, 3)),
    )
    return ts_k, T_out, np.array(dense_t), np.array(dense_T), int(keep[0]), patch


class _HermiteBridge:
    """A smooth motion over [t0, t1] s between two states: cubic Hermite position (end positions and velocities,
    world) and rotation ``R0 Exp(r(s))`` with r a cubic Hermite in the tangent space (r(0) = 0,
    r(1) = Log(R0^T R1), end slopes from the body rates w0, w1 rad/s; the right Jacobian at the far end is ignored,
    a kink of a fraction of the rate where the measured IMU resumes)."""

    def __init__(self, t0, T0, v0, w0, t1, T1, v1, w1) -> None:
        from eval.sim.trajectory import so3_log

        self.t0, self.D = float(t0), float(t1 - t0)
        self.R0 = np.asarray(T0[:3, :3], float)
        self.p = (np.asarray(T0[:3, 3], float), np.asarray(T1[:3, 3], float),
                  np.asarray(v0, float) * self.D, np.asarray(v1, float) * self.D)
        self.r = (np.zeros(3), so3_log((self.R0.T @ T1[:3, :3])[None])[0],
                  np.asarray(w0, float) * self.D, np.asarray(w1, float) * self.D)

    @staticmethod
    def _herm(c, s, deriv: int = 0):
        y0, y1, m0, m1 = c
        s = s[:, None]
        if deriv == 0:
            h = (2 * s**3 - 3 * s**2 + 1, -2 * s**3 + 3 * s**2, s**3 - 2 * s**2 + s, s**3 - s**2)
        else:  # second derivative in s
            h = (12 * s - 6, -12 * s + 6, 6 * s - 4, 6 * s - 2)
        return h[0] * y0 + h[1] * y1 + h[2] * m0 + h[3] * m1

    def _rot(self, t):
        from eval.sim.trajectory import so3_exp

        return self.R0 @ so3_exp(self._herm(self.r, (np.asarray(t) - self.t0) / self.D))

    def pose(self, t) -> np.ndarray:
        s = (np.asarray(t, float) - self.t0) / self.D
        out = np.tile(np.eye(4), (s.size, 1, 1))
        out[:, :3, :3] = self._rot(t)
        out[:, :3, 3] = self._herm(self.p, s)
        return out

    def accel(self, t) -> np.ndarray:
        """World acceleration (m/s^2) at times t (N,) s."""
        return self._herm(self.p, (np.asarray(t, float) - self.t0) / self.D, 2) / self.D**2

    def body_rate(self, t, h: float = 1e-4) -> np.ndarray:
        """Body angular rate (rad/s) at times t (N,) s (central difference of the rotation)."""
        from eval.sim.trajectory import so3_log

        t = np.asarray(t, float)
        Ra, Rb = self._rot(t - h), self._rot(t + h)
        return so3_log(np.swapaxes(Ra, 1, 2) @ Rb) / (2 * h)


def _integrate(params, bias, ti, acc, gyr, a: float, b: float):
    """Preintegration of the (piecewise constant, held) IMU samples over [a, b] s."""
    import gtsam

    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    j0 = max(int(np.searchsorted(ti, a, side="right")) - 1, 0)
    j = j0
    t = a
    while t < b - 1e-12 and j < len(ti):
        t_next = min(ti[j + 1] if j + 1 < len(ti) else b, b)
        if t_next > t:
            pim.integrateMeasurement(acc[j], gyr[j], t_next - t)
        t = t_next
        j += 1
    return pim


def _load(kitti_dir: Path):
    from hw.kitti import KittiRecording

    rec = KittiRecording(kitti_dir, kinds=["imu", "gnss", "truth"])
    imu: list[ImuSample] = []
    gnss: list[GnssFix] = []
    truth: list[PoseStamped] = []
    for r in rec:
        if isinstance(r, ImuSample):
            imu.append(r)
        elif isinstance(r, GnssFix):
            gnss.append(r)
        elif isinstance(r, PoseStamped):
            truth.append(r)
    if not imu or len(truth) < 2:
        raise ReaderError(f"{kitti_dir}: the KITTI folder has no IMU or no ground-truth poses")
    return rec, imu, gnss, truth


def _path_scene(cfg: KittiReplayConfig, p: np.ndarray, lidar_z_body: float, rng: np.random.Generator) -> Scene:
    """Street scene along the path p (N, 3) world (IMU positions)."""
    from scipy.ndimage import gaussian_filter
    from scipy.spatial import cKDTree

    # Resample the path every metre.
    seg = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    p, s = p[keep], s[keep]
    sq = np.arange(0.0, s[-1], 1.0)
    path = np.column_stack([np.interp(sq, s, p[:, k]) for k in range(3)])
    ground_z = path[:, 2] - (LIDAR_HEIGHT_ABOVE_ROAD_M - lidar_z_body)
    tree = cKDTree(path[:, :2])
    # Ground: nearest-path road height on a 2 m grid, smoothed.
    cell, margin = 2.0, 130.0
    x0, y0 = path[:, 0].min() - margin, path[:, 1].min() - margin
    nx = int((path[:, 0].max() + margin - x0) / cell) + 1
    ny = int((path[:, 1].max() + margin - y0) / cell) + 1
    gx, gy = np.meshgrid(x0 + cell * np.arange(nx), y0 + cell * np.arange(ny), indexing="ij")
    _, nn = tree.query(np.column_stack([gx.ravel(), gy.ravel()]))
    H = gaussian_filter(ground_z[nn].reshape(nx, ny), sigma=3.0, mode="nearest")
    ground = HeightfieldGround(float(x0), float(y0), cell, H)

    heading = np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0]))
    sb = SceneBuilder()

    def clear(cx, cy, hx, hy, yaw, clearance):
        """No path point within ``clearance`` of the yawed rectangle (centre, half sizes)."""
        idx = tree.query_ball_point((cx, cy), math.hypot(hx, hy) + clearance)
        if not idx:
            return True
        q = path[idx, :2] - (cx, cy)
        c, s_ = math.cos(yaw), math.sin(yaw)
        lx = np.abs(c * q[:, 0] + s_ * q[:, 1]) - hx
        ly = np.abs(-s_ * q[:, 0] + c * q[:, 1]) - hy
        dist = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
        return bool(np.all(dist > clearance))

    H_at = ground.height
    for side in (-1.0, 1.0):
        k = int(rng.uniform(0, 10))
        while k < len(path):
            L, D = rng.uniform(8.0, 25.0), rng.uniform(8.0, 18.0)
            setback = rng.uniform(*cfg.building_setback_m)
            yaw = float(heading[k])
            nrm = np.array([-math.sin(yaw), math.cos(yaw)]) * side
            c = path[k, :2] + nrm * (setback + D / 2)
            if clear(c[0], c[1], L / 2, D / 2, yaw, cfg.building_clearance_m):
                zg = float(H_at(c[None])[0])
                h = rng.uniform(*cfg.building_height_m)
                sb.building(c[0], c[1], L / 2, D / 2, yaw, zg - 1.0, h + 1.0, rng)
            k += int(L + rng.uniform(*cfg.building_gap_m))
        for spacing, kind in ((30.0, "pole"), (18.0, "tree")):
            k = int(rng.uniform(0, spacing))
            while k < len(path):
                yaw = float(heading[k])
                off = rng.uniform(5.0, 7.0)
                c = path[k, :2] + np.array([-math.sin(yaw), math.cos(yaw)]) * side * off
                if clear(c[0], c[1], 0.3, 0.3, 0.0, 3.0):
                    zg = float(H_at(c[None])[0])
                    if kind == "pole":
                        sb.cylinder(c[0], c[1], zg, zg + rng.uniform(5.0, 8.0), rng.uniform(0.08, 0.15), "pole")
                    elif rng.random() < 0.6:
                        sb.tree(c[0], c[1], zg, rng)
                k += int(spacing * rng.uniform(0.7, 1.3))
    return sb.build(ground, seed=int(rng.integers(1 << 31)))


def plan_kitti_replay(kitti_dir: str | Path, cfg: KittiReplayConfig | None = None) -> KittiReplayPlan:
    """Load the KITTI folder, align the truth to gravity, build the street scene and the sweep schedule."""
    cfg = cfg or KittiReplayConfig()
    kitti_dir = Path(kitti_dir)
    if kitti_dir.exists() and not kitti_dir.is_dir():
        raise NotADirectoryError(f"{kitti_dir}: a file, not a KITTI folder (expected a folder with "
                                 f"KittiEquivBiasedImu.txt, the ground-truth poses and the calibration)")
    if not kitti_dir.is_dir():
        raise FileNotFoundError(f"KITTI folder not found: {kitti_dir}")
    rec, imu, gnss, truth = _load(kitti_dir)
    t_truth = np.array([r.t_ns for r in truth], np.int64)
    t0_ns = int(t_truth[0])
    if abs(t0_ns * 1e-9 - cfg.truth_t0_s) > 1e-3:
        raise ConfigError(f"{kitti_dir}: truth starts at {t0_ns * 1e-9:.3f} s, expected {cfg.truth_t0_s:.3f} s")
    T = np.array([r.T_world_body for r in truth])
    ts = t_truth * 1e-9
    ti = np.array([r.t_ns for r in imu], np.int64) * 1e-9
    acc = np.array([r.accel_mps2 for r in imu])
    gyr = np.array([r.gyro_radps for r in imu])
    notes: dict[str, str] = {}
    if rec.skipped:  # damaged rows the reader left out: the replay is built from the rest, and says so
        notes["skipped in the KITTI folder"] = rec.skipped.summary()
    R_align = np.eye(3)
    if cfg.gravity_align:
        interp0 = TruthInterpolator(ts, T)
        m = (ti > ts[0]) & (ti < ts[-1])
        Ti = interp0(ti[m])
        g_dir = np.einsum("nij,nj->ni", Ti[:, :3, :3], acc[m]).mean(0)
        R_align = rotation_between(g_dir, np.array([0.0, 0.0, 1.0]))
        notes["gravity alignment"] = (
            f"first-pose frame tilted {math.degrees(math.acos(g_dir[2] / np.linalg.norm(g_dir))):.2f} deg from "
            f"level (|mean R f| = {np.linalg.norm(g_dir):.4f} m/s^2); rotated level"
        )
    A = np.eye(4)
    A[:3, :3] = R_align
    T = A @ T
    offs = np.round(np.arange(-0.1, 0.1001, 0.005), 6)
    rms = clock_offset_check(ts, T, ti, gyr, offs)
    notes["clock check"] = (
        f"yaw-rate residual minimal at truth t0 {offs[int(np.argmin(rms))] * 1e3:+.0f} ms "
        f"({rms.min():.4f} rad/s RMS; at 0 ms {rms[np.argmin(np.abs(offs))]:.4f})"
    )
    truth_interp = None
    if cfg.refine_truth:
        # The refinement models the sensor exactly as the dataset describes it (no localizer-side bias-walk floor).
        from hw.kitti import kitti_imu_noise
        from hw.rig import ImuNoise, RigConfig

        meta = getattr(rec, "imu_metadata", None)
        noise = kitti_imu_noise(meta, bias_walk_floor=False) if meta else ImuNoise()
        spans = interpolated_imu_spans(ti, acc, gyr)
        notes["IMU dropouts"] = (
            f"{len(spans)} stretches of interpolated IMU rows ({float(np.sum(np.diff(spans, axis=1))):.1f} s: "
            + ", ".join(f"{a - ts[0]:.1f}" for a, _ in spans) + " s after truth t = 0); "
            + ("kept as recorded" if cfg.keep_interpolated_imu else "bridged, IMU rows re-synthesised")
        )
        ts_r, T_r, dense_t, dense_T, k0, patch = refine_truth_with_imu(
            ts, T, ti, acc, gyr, noise, RigConfig().gravity_mps2, cfg.truth_sigma_m, math.radians(cfg.truth_sigma_deg),
            None if cfg.keep_interpolated_imu else spans,
            np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(3)[2]),
        )
        rows, f_new, w_new = patch
        for r, f, w in zip(rows, f_new, w_new, strict=True):
            imu[r] = ImuSample(imu[r].t_ns, f, w, frame_id=imu[r].frame_id)
        dp = np.linalg.norm(T_r[:, :3, 3] - T[k0:, :3, 3], axis=1)
        dR = np.einsum("nji,njk->nik", T_r[:, :3, :3], T[k0:, :3, :3])
        dang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
        notes["truth refinement"] = (
            f"KITTI poses smoothed with the real IMU ({len(ts_r)} states, from {ts_r[0] - ts[0]:.2f} s: the IMU is "
            f"continuous from there); refined - KITTI: position RMS {np.sqrt(np.mean(dp**2)):.3f} m (max "
            f"{dp.max():.2f}), rotation RMS {np.sqrt(np.mean(dang**2)):.3f} deg (max {dang.max():.2f})"
        )
        ts, T, t_truth = ts_r, T_r, t_truth[k0:]
        t0_ns = int(t_truth[0])
        truth_interp = TruthInterpolator(dense_t, dense_T)
    t_end = ts[-1]
    if cfg.duration_s is not None:
        t_end = min(t_end, ts[0] + cfg.duration_s)
    T_body_lidar = np.asarray(rec.T_body_lidar, float)
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(2)[0])
    # The scene covers the whole drive even for a shortened replay, so that it does not depend on duration_s.
    scene = _path_scene(cfg, T[:, :3, 3], float(T_body_lidar[2, 3]), rng)
    period = cfg.lidar.scan_period_s
    n_sweeps = int(math.floor((t_end - ts[0]) / period + 1e-9))
    sweep_t_ns = t0_ns + np.round(np.arange(n_sweeps) * period * 1e9).astype(np.int64)
    sweep_t_ns = sweep_t_ns[(sweep_t_ns * 1e-9 + period) <= ts[-1]]
    keep_truth = [PoseStamped(int(t), M, "body") for t, M in zip(t_truth, T, strict=True) if t * 1e-9 <= t_end]
    p = np.array([r.T_world_body[:3, 3] for r in keep_truth])
    path_len = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    t_lo_ns = t0_ns - 2_000_000_000
    t_hi_ns = int(round(t_end * 1e9))
    imu_k = [r for r in imu if t_lo_ns <= r.t_ns <= t_hi_ns]
    gnss_k = [r for r in gnss if t_lo_ns <= r.t_ns <= t_hi_ns]
    notes["scene"] = (
        f"{len(scene.boxes)} building blocks, {len(scene.cylinders)} poles/trunks, {len(scene.spheres)} crowns along "
        f"{path_len:.0f} m; truth z range {p[:, 2].min():.1f}..{p[:, 2].max():.1f} m after alignment"
    )
    return KittiReplayPlan(cfg, scene, truth_interp or TruthInterpolator(ts, T), T_body_lidar, imu_k, gnss_k, keep_truth,
                           sweep_t_ns, t0_ns, float(t_end - ts[0]), path_len, R_align, offs, rms, notes,
                           rec.imu_noise)


def simulate_kitti_replay(plan: KittiReplayPlan) -> Iterator[Record]:
    """Yield the replay's records in time order: real IMU (from 2 s before truth t = 0), real GPS, truth poses,
    and the ray-cast VLP-16 sweeps."""
    import heapq

    cfg = plan.cfg
    pattern = sweep_pattern(cfg.lidar)
    rng = np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(2)[1]) if cfg.lidar_noise else None
    Tbl = plan.T_body_lidar

    def sweeps():
        for t_ns in plan.sweep_t_ns:
            yield simulate_sweep(plan.scene, pattern, cfg.lidar, int(t_ns) * 1e-9, int(t_ns),
                                 lambda q: plan.truth(q) @ Tbl, rng)

    order = {"imu": 0, "truth": 1, "gnss": 2, "lidar": 3}
    streams = [
        ((r.t_ns, order["imu"], r) for r in plan.imu),
        ((r.t_ns, order["truth"], r) for r in plan.truth_records),
        ((r.t_ns, order["gnss"], r) for r in plan.gnss),
        ((s.t_ns, order["lidar"], s) for s in sweeps()),
    ]
    for _, _, r in heapq.merge(*streams, key=lambda x: (x[0], x[1])):
        yield r
