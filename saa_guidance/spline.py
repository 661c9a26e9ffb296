"""The thesis's cubic-spline waypoint trajectory (its equations 4.1-4.2).

Each segment i between waypoints P_i and P_{i+1} is a cubic in the local time tau = t - t_i (eq. 4.1)::

    p_i(tau) = a_i0 + a_i1 tau + a_i2 tau^2 + a_i3 tau^3,      0 <= tau <= T_i

whose four coefficients per axis follow from the position and velocity boundary conditions
p_i(0) = P_i, p_i'(0) = V_i, p_i(T_i) = P_{i+1}, p_i'(T_i) = V_{i+1} (eq. 4.2)::

    a_i0 = P_i
    a_i1 = V_i
    a_i2 = (3 (P_{i+1} - P_i) - (2 V_i + V_{i+1}) T_i) / T_i^2
    a_i3 = (2 (P_i - P_{i+1}) + (V_i + V_{i+1}) T_i) / T_i^3

Neighbouring segments share a waypoint's position and velocity, so position and velocity are continuous.
Segment times come from an average speed, T_i = |P_{i+1} - P_i| / v_avg (stretched where the acceleration limit
needs it). Intermediate points are inserted along long legs, with the leg's velocity, so the curve keeps to the
straight leg between corners instead of bulging; corner velocities are the average speed times the mean of the
incoming and outgoing unit directions (slower in sharp turns, zero in a reversal). The trajectory starts and ends at rest.

Pure maths: no I/O. Positions in m (world ENU), times in s relative to the trajectory's own ``t0_s``.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from hw.errors import ConfigError

__all__ = ["CubicSplineTrajectory", "hermite_coefficients"]


def hermite_coefficients(p0, v0, p1, v1, duration_s: float) -> np.ndarray:
    """Coefficients (4, 3) [a0, a1, a2, a3] of eq. 4.1 from the boundary conditions of eq. 4.2.

    p0, p1: positions (m); v0, v1: velocities (m/s) at the segment's start and end; duration_s > 0 (s).
    """
    T = float(duration_s)
    if not np.isfinite(T) or T <= 0.0:
        raise ConfigError(f"hermite_coefficients: duration_s must be > 0, got {duration_s}")
    p0, v0, p1, v1 = (np.asarray(x, dtype=np.float64).reshape(3) for x in (p0, v0, p1, v1))
    a2 = (3.0 * (p1 - p0) - (2.0 * v0 + v1) * T) / T**2
    a3 = (2.0 * (p0 - p1) + (v0 + v1) * T) / T**3
    return np.stack([p0, v0, a2, a3])


class CubicSplineTrajectory:
    """Piecewise-cubic trajectory through knots with given positions and velocities (eqs. 4.1-4.2).

    knots_m (N, 3) and knot_velocities_mps (N, 3) are met exactly at knot_times_s (N,), strictly increasing, s.
    """

    def __init__(self, knot_times_s, knots_m, knot_velocities_mps) -> None:
        t = np.asarray(knot_times_s, dtype=np.float64)
        P = np.asarray(knots_m, dtype=np.float64)
        V = np.asarray(knot_velocities_mps, dtype=np.float64)
        if t.ndim != 1 or t.size < 2:
            raise ConfigError(f"CubicSplineTrajectory: need >= 2 knot times, got shape {t.shape}")
        if P.shape != (t.size, 3) or V.shape != (t.size, 3):
            raise ConfigError(
                f"CubicSplineTrajectory: knots {P.shape} and velocities {V.shape} must both be ({t.size}, 3)"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(P)) and np.all(np.isfinite(V))):
            raise ConfigError("CubicSplineTrajectory: non-finite knot time, position or velocity")
        if np.any(np.diff(t) <= 0):
            raise ConfigError("CubicSplineTrajectory: knot times must be strictly increasing")
        self.knot_times_s = t
        self.knots_m = P
        self.knot_velocities_mps = V
        self._knot_list = [float(x) for x in t]  # for the scalar sample path (bisect)
        self.coeffs = np.stack(
            [hermite_coefficients(P[i], V[i], P[i + 1], V[i + 1], t[i + 1] - t[i]) for i in range(t.size - 1)]
        )  # (N-1, 4, 3)

    # ----------------------------------------------------------------------------------------------- builders
    @classmethod
    def from_waypoints(
        cls,
        waypoints_m,
        avg_speed_mps: float,
        *,
        t0_s: float = 0.0,
        max_segment_m: float | None = 10.0,
        max_accel_mps2: float | None = None,
        start_velocity_mps=None,
    ) -> CubicSplineTrajectory:
        """Mission trajectory through ``waypoints_m`` (M, 3) at ``avg_speed_mps``, at rest at the end.

        max_segment_m: legs longer than this get intermediate points (None: none). max_accel_mps2: segment times are
        stretched until the spline's acceleration stays within it (None: times purely from the average speed).
        start_velocity_mps: initial velocity (default rest).
        """
        try:
            W = np.asarray(waypoints_m, dtype=np.float64)
        except (TypeError, ValueError) as err:  # ragged rows, text
            raise ConfigError(f"from_waypoints: waypoints must be (M>=2, 3) metres: {err}") from err
        if W.ndim != 2 or W.shape[1] != 3 or W.shape[0] < 2:
            raise ConfigError(f"from_waypoints: waypoints must be (M>=2, 3), got shape {W.shape}")
        if not np.all(np.isfinite(W)):
            raise ConfigError("from_waypoints: non-finite waypoint")
        avg_speed_mps = _positive("from_waypoints: avg_speed_mps", avg_speed_mps)
        if max_segment_m is not None:
            max_segment_m = _positive("from_waypoints: max_segment_m", max_segment_m)  # 0 / NaN: OverflowError, < 0: ignored
        if max_accel_mps2 is not None:
            # <= 0 or NaN: segments were stretched 60 times by 10 % (a 25 s mission took 51 min)
            max_accel_mps2 = _positive("from_waypoints: max_accel_mps2", max_accel_mps2)
        legs = np.diff(W, axis=0)
        leg_len = np.linalg.norm(legs, axis=1)
        if np.any(leg_len < 1e-6):
            i = int(np.argmin(leg_len))
            raise ConfigError(f"from_waypoints: waypoints {i} and {i + 1} coincide")
        u = legs / leg_len[:, None]
        # Corner velocities: mean of the unit directions (continuity of the velocity through the corner).
        V = np.zeros_like(W)
        V[1:-1] = avg_speed_mps * 0.5 * (u[:-1] + u[1:])
        if start_velocity_mps is not None:
            v0 = np.asarray(start_velocity_mps, dtype=np.float64)
            if v0.shape != (3,):
                raise ConfigError(f"from_waypoints: start_velocity_mps must have shape (3,), got {v0.shape}")
            V[0] = v0
        P_list, V_list = [W[0]], [V[0]]
        for i in range(len(legs)):
            n_sub = 1 if max_segment_m is None else max(1, int(np.ceil(leg_len[i] / max_segment_m)))
            for k in range(1, n_sub):  # intermediate points keep the curve on the straight leg
                P_list.append(W[i] + legs[i] * (k / n_sub))
                V_list.append(avg_speed_mps * u[i])
            P_list.append(W[i + 1])
            V_list.append(V[i + 1])
        P = np.array(P_list)
        Vk = np.array(V_list)
        T = np.linalg.norm(np.diff(P, axis=0), axis=1) / avg_speed_mps
        if max_accel_mps2 is not None:
            T = _stretch_for_accel(P, Vk, T, float(max_accel_mps2))
        times = t0_s + np.concatenate([[0.0], np.cumsum(T)])
        return cls(times, P, Vk)

    @classmethod
    def from_boundary(cls, p0, v0, p1, v1, duration_s: float, *, t0_s: float = 0.0) -> CubicSplineTrajectory:
        """One segment from (p0, v0) at t0_s to (p1, v1) at t0_s + duration_s (eq. 4.2), e.g. a return re-plan."""
        try:
            P, V = np.stack([p0, p1]), np.stack([v0, v1])
        except ValueError as err:  # numpy's 'all input arrays must have the same shape'
            raise ConfigError(f"from_boundary: p0, v0, p1, v1 must each be 3 numbers: {err}") from err
        return cls([t0_s, t0_s + _positive("from_boundary: duration_s", duration_s)], P, V)

    # ----------------------------------------------------------------------------------------------- queries
    @property
    def t_start_s(self) -> float:
        return float(self.knot_times_s[0])

    @property
    def t_end_s(self) -> float:
        return float(self.knot_times_s[-1])

    def _segment(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(t_s, self.t_start_s, self.t_end_s)
        i = np.clip(np.searchsorted(self.knot_times_s, t, side="right") - 1, 0, len(self.coeffs) - 1)
        return i, t - self.knot_times_s[i]

    def sample(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Desired position (m), velocity (m/s), acceleration (m/s^2) at time(s) ``t_s``; shape (..., 3).

        Before the start the trajectory is at its first knot; after the end it rests at the last (held, v = a = 0
        unless the last knot velocity is non-zero, in which case it continues at that constant velocity).
        """
        if isinstance(t_s, float | int) and not isinstance(t_s, bool):
            if not math.isfinite(t_s):  # NaN sampled as NaN; inf past the end as inf * 0 = NaN
                raise ConfigError(f"sample: t_s must be a finite time in s, got {t_s}")
            return self._sample_scalar(float(t_s))
        t = _times("sample", t_s)
        i, tau = self._segment(t)
        c = self.coeffs[i]  # (..., 4, 3)
        tau3 = tau[..., None]
        p = c[..., 0, :] + tau3 * (c[..., 1, :] + tau3 * (c[..., 2, :] + tau3 * c[..., 3, :]))
        v = c[..., 1, :] + tau3 * (2.0 * c[..., 2, :] + 3.0 * tau3 * c[..., 3, :])
        a = 2.0 * c[..., 2, :] + 6.0 * tau3 * c[..., 3, :]
        after = (t > self.t_end_s)[..., None]
        if np.any(after):  # past the end: constant velocity from the last knot (rest for a mission)
            extra = (t - self.t_end_s)[..., None]
            p = np.where(after, self.knots_m[-1] + extra * self.knot_velocities_mps[-1], p)
            v = np.where(after, self.knot_velocities_mps[-1], v)
            a = np.where(after, 0.0, a)
        before = (t < self.t_start_s)[..., None]
        if np.any(before):
            v = np.where(before, self.knot_velocities_mps[0], v)
            a = np.where(before, 0.0, a)
        return p, v, a

    def _sample_scalar(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`sample` at one time (guidance calls it several times per step; the array path's masks cost more
        than the cubic)."""
        t0, t1 = self.t_start_s, self.t_end_s
        if t > t1:  # past the end: constant velocity from the last knot (rest for a mission)
            v = self.knot_velocities_mps[-1].copy()
            return self.knots_m[-1] + (t - t1) * v, v, np.zeros(3)
        tc = max(t, t0)
        i = min(max(bisect.bisect_right(self._knot_list, tc) - 1, 0), len(self.coeffs) - 1)
        tau = tc - self._knot_list[i]
        c0, c1, c2, c3 = self.coeffs[i]
        p = c0 + tau * (c1 + tau * (c2 + tau * c3))
        if t < t0:
            return p, self.knot_velocities_mps[0].copy(), np.zeros(3)
        return p, c1 + tau * (2.0 * c2 + 3.0 * tau * c3), 2.0 * c2 + 6.0 * tau * c3

    def jerk(self, t_s) -> np.ndarray:
        """Jerk (m/s^3) at time(s) ``t_s`` (piecewise constant: 6 a_i3)."""
        i, _ = self._segment(_times("jerk", t_s))
        return 6.0 * self.coeffs[i][..., 3, :]

    def dense(self, step_s: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
        """Times (K,) and positions (K, 3) sampled every ``step_s`` (> 0) from start to end (for path distances)."""
        _positive("dense: step_s", step_s)
        n = max(2, int(np.ceil((self.t_end_s - self.t_start_s) / step_s)) + 1)
        t = np.linspace(self.t_start_s, self.t_end_s, n)
        return t, self.sample(t)[0]

    def closest_time(self, point_m, t_lo_s: float, t_hi_s: float, step_s: float = 0.05) -> float:
        """Time in [t_lo_s, t_hi_s] whose position is closest to ``point_m`` (grid search, resolution step_s > 0)."""
        if not step_s > 0:  # one comparison: guidance calls this every step
            _positive("closest_time: step_s", step_s)
        if not (math.isfinite(t_lo_s) and math.isfinite(t_hi_s)):  # NaN: 'cannot convert float NaN to integer'
            raise ConfigError(f"closest_time: t_lo_s and t_hi_s must be finite times in s, got {t_lo_s}, {t_hi_s}")
        point = np.asarray(point_m, dtype=np.float64)
        if point.shape != (3,):  # a 2-D point: numpy's 'operands could not be broadcast together'
            raise ConfigError(f"closest_time: point_m must be 3 coordinates (m), got shape {point.shape}")
        lo, hi = max(t_lo_s, self.t_start_s), min(t_hi_s, self.t_end_s)
        if hi <= lo:
            return float(np.clip(t_lo_s, self.t_start_s, self.t_end_s))
        t = np.linspace(lo, hi, max(2, int(np.ceil((hi - lo) / step_s)) + 1))
        d2 = np.sum((self.sample(t)[0] - point) ** 2, axis=1)
        return float(t[int(np.argmin(d2))])


def _times(name: str, t_s) -> np.ndarray:
    """``t_s`` as a float64 array of finite times (s), or :class:`ConfigError` naming the query."""
    try:
        if isinstance(t_s, str | bytes | bool):
            raise TypeError(type(t_s).__name__)
        t = np.asarray(t_s, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name}: t_s must be times in s, got {t_s!r}") from err
    if not np.isfinite(t).all():
        raise ConfigError(f"{name}: t_s must be finite times in s, got {np.size(t) - np.isfinite(t).sum()} non-finite")
    return t


def _positive(name: str, value) -> float:
    """``value`` as a finite float > 0, or :class:`ConfigError` naming it."""
    try:
        if isinstance(value, str | bytes | bool):
            raise TypeError(type(value).__name__)
        v = float(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{name} must be a number > 0, got {value!r}") from err
    if not np.isfinite(v):
        raise ConfigError(f"{name} must be finite, got {value}")
    if not v > 0.0:
        raise ConfigError(f"{name} must be > 0, got {value}")
    return v


def _stretch_for_accel(P: np.ndarray, V: np.ndarray, T: np.ndarray, a_max: float) -> np.ndarray:
    """Lengthen each segment's time by 10 % steps until its peak acceleration is within a_max (m/s^2).

    The acceleration of a cubic is linear in tau, so its peak is at one of the two ends: 2 a2 or 2 a2 + 6 a3 T.
    """
    T = T.copy()
    for i in range(len(T)):
        for _ in range(60):
            c = hermite_coefficients(P[i], V[i], P[i + 1], V[i + 1], T[i])
            peak = max(np.linalg.norm(2 * c[2]), np.linalg.norm(2 * c[2] + 6 * c[3] * T[i]))
            if peak <= a_max:
                break
            T[i] *= 1.1
    return T
