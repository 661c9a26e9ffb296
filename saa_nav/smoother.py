"""Back end: GTSAM ``IncrementalFixedLagSmoother`` over pose X, velocity V and IMU bias B at every state.

Graph per new state k (at a scan end, or an IMU-only keyframe during a LIDAR outage):
``CombinedImuFactor(X[k-1], V[k-1], X[k], V[k], B[k-1], B[k])`` (bias random walk included) and, when the scan was
registered and accepted, ``PriorFactorPose3(X[k], T_world_body_icp)`` with the covariance from the registration
quality (a degenerate direction has a huge variance and is carried by the IMU; roll and pitch get an extra
``lidar_noise.tilt_sigma_rad`` so that gravity, through the IMU, keeps the attitude level while the map's tilt
drifts: with a tight LIDAR tilt the fused estimate followed the map's pitch drift and leaked gravity into the
horizontal velocity, 0.91 m ATE against 0.036 m with 1 deg on a 30 s simulated flight). States older than the lag are
marginalised by the smoother, so memory and time per update stay bounded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from saa_nav.config import SmootherConfig

__all__ = ["FusionSmoother", "SmoothedState"]


@dataclass(frozen=True)
class SmoothedState:
    """The smoother's estimate of one state (GTSAM objects converted to numpy)."""

    index: int
    T_world_body: np.ndarray
    v_world_mps: np.ndarray
    accel_bias_mps2: np.ndarray
    gyro_bias_radps: np.ndarray
    covariance: np.ndarray  # 9x9 [rot body, pos world, vel world]


class FusionSmoother:
    """Fixed-lag smoothing of IMU preintegration and LIDAR pose factors."""

    def __init__(self, cfg: SmootherConfig) -> None:
        import gtsam

        self._g = gtsam
        self.cfg = cfg
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.relinearize_threshold)
        params.relinearizeSkip = cfg.relinearize_skip
        # Reuse the slots of marginalised factors, so that the factor index does not grow over a long flight.
        params.findUnusedFactorSlots = True
        params.setFactorization(cfg.factorization)
        self._smoother = gtsam.IncrementalFixedLagSmoother(cfg.lag_s, params)
        self.index = -1
        self._t0_ns: int | None = None
        self._last_bias = None

    def _keys(self, k: int) -> tuple[int, int, int]:
        from gtsam.symbol_shorthand import B, V, X

        return X(k), V(k), B(k)

    def _time(self, t_ns: int) -> float:
        return (t_ns - self._t0_ns) * 1e-9

    def initialize(
        self,
        t_ns: int,
        T_world_body: np.ndarray,
        v_world_mps: np.ndarray,
        accel_bias: np.ndarray,
        gyro_bias: np.ndarray,
        pose_sigmas: np.ndarray,
        vel_sigma_mps: float,
        accel_bias_sigma: float,
        gyro_bias_sigma: float,
    ) -> None:
        """Start the graph with priors on the first state. pose_sigmas: (6,) [rot rad (body), trans m (body)]."""
        g = self._g
        self._t0_ns = int(t_ns)
        self.index = 0
        x, v, b = self._keys(0)
        pose = g.Pose3(np.asarray(T_world_body, float))
        bias = g.imuBias.ConstantBias(np.asarray(accel_bias, float), np.asarray(gyro_bias, float))
        graph = g.NonlinearFactorGraph()
        graph.add(g.PriorFactorPose3(x, pose, g.noiseModel.Diagonal.Sigmas(np.asarray(pose_sigmas, float))))
        graph.add(
            g.PriorFactorVector(v, np.asarray(v_world_mps, float), g.noiseModel.Isotropic.Sigma(3, vel_sigma_mps))
        )
        bias_sig = np.array([accel_bias_sigma] * 3 + [gyro_bias_sigma] * 3, dtype=float)
        graph.add(g.PriorFactorConstantBias(b, bias, g.noiseModel.Diagonal.Sigmas(np.maximum(bias_sig, 1e-9))))
        values = g.Values()
        values.insert(x, pose)
        values.insert(v, np.asarray(v_world_mps, float))
        values.insert(b, bias)
        self._smoother.update(graph, values, {x: 0.0, v: 0.0, b: 0.0})
        self._last_bias = bias

    def add_state(
        self,
        t_ns: int,
        pim,
        predicted,
        lidar_T_world_body: np.ndarray | None = None,
        lidar_covariance: np.ndarray | None = None,
    ) -> None:
        """Add state k+1 at ``t_ns`` linked by ``pim``; ``predicted`` (NavState) seeds its value.

        lidar_covariance: 6x6 in GTSAM Pose3 tangent [rot, trans] (body frame).
        """
        g = self._g
        k = self.index + 1
        x0, v0, b0 = self._keys(k - 1)
        x1, v1, b1 = self._keys(k)
        graph = g.NonlinearFactorGraph()
        graph.add(g.CombinedImuFactor(x0, v0, x1, v1, b0, b1, pim))
        if lidar_T_world_body is not None:
            noise = g.noiseModel.Gaussian.Covariance(np.asarray(lidar_covariance, float))
            graph.add(g.PriorFactorPose3(x1, g.Pose3(np.asarray(lidar_T_world_body, float)), noise))
        values = g.Values()
        values.insert(x1, predicted.pose())
        values.insert(v1, np.asarray(predicted.velocity(), float))
        values.insert(b1, self._last_bias)
        t = self._time(t_ns)
        self._smoother.update(graph, values, {x1: t, v1: t, b1: t})
        self.index = k

    def state(self, with_covariance: bool = True) -> SmoothedState:
        """The current estimate of the newest state (and its 9x9 marginal covariance)."""
        k = self.index
        x, v, b = self._keys(k)
        s = self._smoother
        pose = s.calculateEstimatePose3(x)
        vel = np.asarray(s.calculateEstimateVector(v), float)
        bias = s.calculateEstimateConstantBias(b)
        self._last_bias = bias
        T = np.asarray(pose.matrix())
        cov = np.zeros((9, 9))
        if with_covariance:
            P6 = np.asarray(s.marginalCovariance(x))
            R = T[:3, :3]
            J = np.eye(6)
            J[3:6, 3:6] = R  # body translation perturbation -> world position
            cov[:6, :6] = J @ P6 @ J.T
            cov[6:9, 6:9] = np.asarray(s.marginalCovariance(v))
        return SmoothedState(
            k, T, vel, np.asarray(bias.accelerometer(), float), np.asarray(bias.gyroscope(), float), cov
        )

    @property
    def last_bias(self):
        return self._last_bias
