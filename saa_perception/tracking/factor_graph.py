"""The constant-jerk factor chain: a 12-D world-frame state per detection, smoothed over a fixed lag with
``gtsam.IncrementalFixedLagSmoother``.

Factors (all linear; wrapped as ``LinearContainerFactor`` around the zero linearisation point, so they are exact at
any estimate and never need relinearising):

* prior on the first state: ``s_0 ~ N([z_0, 0, 0, 0], P0)``;
* motion between consecutive states, ``T = t_{k+1} - t_k`` (see :mod:`.models`)::

      s_{k+1} - F_s(T) s_k ~ N(0, Q_s(T)),   F_s = D F(T) D^-1,  Q_s = D Q(T) D,  q = jerk-rate density (m^2/s^7)

* measurement from a detection: ``H s_k = z_k + N(0, R_k)``, ``H = [I3 0 0 0]``, ``R_k`` the detection's world
  covariance (it already carries the ownship pose uncertainty).

Conditioning. ``Q(T)`` at T = 0.1 s spans about 11 orders of magnitude (``T^7/252`` against ``T``), and GTSAM's
default Cholesky of the normal equations squares that: it reports an indeterminate system or converges wrong.
Two remedies, both used: the state is scaled, ``s = D x = [p, v T0, a T0^2, j T0^3]`` (T0 = nominal scan period),
which makes every block of ``Q_s`` of order ``q T0^7`` (spread about 1e4 instead of 1e11), and ISAM2 factorises with
QR (``ISAM2Params.setFactorization("QR")``) so the square-root information is never squared. A test matches the
chain to a Kalman filter and an RTS smoother to 1e-9.

Between detections (coasting) no node is added: estimates are the last state extrapolated with ``F`` and ``Q`` of the
elapsed time, so the covariance grows; the next detection joins the chain with one motion factor over the gap.
"""

from __future__ import annotations

import gtsam
import numpy as np

from saa_perception.tracking.base import TrackingError
from saa_perception.tracking.models import DEFAULT_P0_SIGMAS, StackedModel, cj_F, cj_Q, scale_matrix
from saa_perception.types import Detection

__all__ = ["DEFAULT_P0_SIGMAS", "ConstantJerkChain", "check_detection_covariance"]


_NS = 1e-9
_I3 = np.eye(3)
_UNIT12 = gtsam.noiseModel.Unit.Create(12)
_UNIT3 = gtsam.noiseModel.Unit.Create(3)


def _whitener(cov: np.ndarray) -> np.ndarray:
    """``W`` with ``W^T W = cov^-1`` (inverse Cholesky factor): a factor ``A x - b ~ N(0, cov)`` becomes the unit-noise
    ``W A x - W b``. The python JacobianFactor only takes diagonal noise models, so full covariances go in this way."""
    L = np.linalg.cholesky(cov)
    return np.linalg.solve(L, np.eye(cov.shape[0]))


def check_detection_covariance(det: Detection) -> None:
    """Raise :class:`TrackingError` unless ``det``'s covariance is positive definite: the chain whitens it by its
    Cholesky factor (a singular one, e.g. all zeros, is a valid :class:`Detection` but no measurement noise)."""
    try:
        np.linalg.cholesky(np.asarray(det.cov_world_m2))
    except np.linalg.LinAlgError as err:
        raise TrackingError(
            f"ConstantJerkChain: detection at t_ns={det.t_ns} has a covariance that is not positive definite "
            f"(eigenvalues {np.round(np.linalg.eigvalsh(det.cov_world_m2), 12).tolist()} m^2); the factor-graph "
            "tracker needs a non-zero measurement noise in every direction"
        ) from err


class ConstantJerkChain:
    """A :class:`.base.StateEstimator` backed by a GTSAM fixed-lag factor chain (see module docstring).

    q: jerk-rate noise density (m^2/s^7); lag_s: smoother window (s); dt0_s: scaling period T0 (s);
    p0_sigmas: prior sigmas of [v (m/s), a (m/s^2), j (m/s^3)] (the position prior is the detection covariance);
    factorization: "QR" (default) or "CHOLESKY" (kept selectable to demonstrate the failure it avoids).
    """

    def __init__(
        self,
        det: Detection,
        q: float = 1.0,
        lag_s: float = 2.0,
        dt0_s: float = 0.1,
        p0_sigmas: tuple[float, float, float] = DEFAULT_P0_SIGMAS,
        factorization: str = "QR",
    ) -> None:
        if q <= 0 or lag_s <= 0 or dt0_s <= 0:
            raise TrackingError(f"ConstantJerkChain: q, lag_s and dt0_s must be > 0 (got {q}, {lag_s}, {dt0_s})")
        check_detection_covariance(det)
        self.q = float(q)
        self._dt0 = float(dt0_s)
        self._D1 = scale_matrix(dt0_s, 4)
        self._D = np.kron(self._D1, _I3)
        self._Dinv = np.linalg.inv(self._D)
        params = gtsam.ISAM2Params()
        params.setFactorization(factorization)
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(0.0)  # linear problem: back-substitute everything, so smoothed values are exact
        params.setOptimizationParams(gn)
        params.enableRelinearization = False  # every factor is linear: one linearisation is exact
        self._smoother = gtsam.IncrementalFixedLagSmoother(float(lag_s), params)
        self._t0_ns = det.t_ns
        self._k = 0
        self.t_ns = det.t_ns
        self._cache: dict[int, tuple] = {}
        self._model = StackedModel(lambda dt: cj_F(dt, 4), lambda dt: cj_Q(dt, self.q, 4))

        P0 = np.zeros((12, 12))
        P0[:3, :3] = np.asarray(det.cov_world_m2)
        for i, s in enumerate(p0_sigmas, start=1):
            P0[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = (s**2) * _I3
        s0 = np.zeros(12)
        s0[:3] = det.position_world_m
        graph = gtsam.NonlinearFactorGraph()
        key = self._key(0)
        W0 = _whitener(self._D @ P0 @ self._D)
        graph.add(self._wrap(gtsam.JacobianFactor(key, W0, W0 @ s0, _UNIT12), [key]))
        self._update(graph, key, s0, det.t_ns)

    # ------------------------------------------------------------------ gtsam plumbing
    @staticmethod
    def _key(k: int) -> int:
        return gtsam.symbol("x", k)

    @staticmethod
    def _wrap(factor, keys) -> gtsam.LinearContainerFactor:
        zero = gtsam.Values()
        for k in keys:
            zero.insert(k, np.zeros(12))
        return gtsam.LinearContainerFactor(factor, zero)

    def _scaled_model(self, dt_s: float):
        """F_s (12, 12) and the whitened motion Jacobians (-W F_s, W), ``W^T W = Q_s^-1``; cached per ns step."""
        key = int(round(dt_s * 1e9))
        hit = self._cache.get(key)
        if hit is None:
            F = np.kron(self._D1 @ cj_F(dt_s, 4) @ np.linalg.inv(self._D1), _I3)
            W = _whitener(np.kron(self._D1 @ cj_Q(dt_s, self.q, 4) @ self._D1, _I3))
            hit = (F, -W @ F, W)
            if len(self._cache) < 64:
                self._cache[key] = hit
        return hit

    def _update(self, graph, key: int, guess_s: np.ndarray, t_ns: int) -> None:
        values = gtsam.Values()
        values.insert(key, guess_s)
        stamps = {key: (t_ns - self._t0_ns) * _NS}
        self._smoother.update(graph, values, stamps)
        self._s = self._smoother.calculateEstimateVector(key)
        self._Ps = self._smoother.marginalCovariance(key)
        self.t_ns = t_ns

    # ------------------------------------------------------------------ state access (unscaled)
    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        x = self._Dinv @ self._s
        P = self._Dinv @ self._Ps @ self._Dinv
        return x, 0.5 * (P + P.T)

    def _predicted(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        if t_ns < self.t_ns:
            raise TrackingError(f"filter asked for t_ns={t_ns} before its state time {self.t_ns}")
        x, P = self._state()
        dt = (t_ns - self.t_ns) * _NS
        if dt == 0.0:
            return x, P
        F, Q, _, _ = self._model.get(dt)
        return F @ x, F @ P @ F.T + Q

    def smoothed_window(self) -> tuple[np.ndarray, np.ndarray]:
        """(t_ns (K,), states (K, 12)) of every state still in the smoother window, oldest first, unscaled."""
        est = self._smoother.calculateEstimate()
        stamps = self._smoother.timestamps()
        ks = sorted(int(k) for k in est.keys())
        t = np.array([self._t0_ns + int(round(stamps[k] * 1e9)) for k in ks], dtype=np.int64)
        xs = np.array([self._Dinv @ est.atVector(k) for k in ks])
        return t, xs

    # ------------------------------------------------------------------ StateEstimator
    def predict_position(self, t_ns: int):
        x, P = self._predicted(t_ns)
        return x[:3].copy(), P[:3, :3].copy()

    def innovation_cov(self, t_ns: int, det: Detection):
        x, P = self._predicted(t_ns)
        return det.position_world_m - x[:3], P[:3, :3] + np.asarray(det.cov_world_m2)

    def update(self, det: Detection) -> float:
        if det.t_ns <= self.t_ns:
            raise TrackingError(f"ConstantJerkChain: detection at t_ns={det.t_ns} not after the chain's {self.t_ns}")
        check_detection_covariance(det)
        nu, S = self.innovation_cov(det.t_ns, det)
        nis = float(nu @ np.linalg.solve(S, nu))
        dt = (det.t_ns - self.t_ns) * _NS
        Fs, A_prev, A_next = self._scaled_model(dt)
        prev, key = self._key(self._k), self._key(self._k + 1)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(self._wrap(gtsam.JacobianFactor(prev, A_prev, key, A_next, np.zeros(12), _UNIT12), [prev, key]))
        Wr = _whitener(np.asarray(det.cov_world_m2))
        H = np.zeros((3, 12))
        H[:, :3] = Wr
        graph.add(self._wrap(gtsam.JacobianFactor(key, H, Wr @ det.position_world_m, _UNIT3), [key]))
        self._k += 1
        self._update(graph, key, Fs @ self._s, det.t_ns)
        return nis

    def estimate(self, t_ns: int):
        x, P = self._predicted(t_ns)
        return x[:3].copy(), x[3:6].copy(), x[6:9].copy(), P[:6, :6].copy()

    def predict_ahead(self, t_ns: int, dts_s: np.ndarray):
        """Full constant-jerk extrapolation with its exact covariance (the model's own view; the tracker's
        predictions for guidance come from :class:`.prediction.ModelBankPredictor`)."""
        x, P = self._predicted(t_ns)
        return self._model.predict_positions(x, P, np.asarray(dts_s, dtype=float))
