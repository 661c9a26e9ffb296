"""Path following: desired position/velocity/acceleration -> a velocity setpoint within speed, acceleration and jerk
limits.

Law (feed-forward plus position correction)::

    v_target = v_d(t) + t_ff a_d(t) + k_p (p_d(t) - p)

clipped to the speed limits, then passed through :class:`CommandShaper`, a jerk- and acceleration-limited filter, so
the setpoint stream itself never asks the autopilot for more than ``max_accel_mps2`` / ``max_jerk_mps3``.
The ``t_ff a_d`` term leads the command by roughly the autopilot's velocity lag so the vehicle does not fall behind
in curves and speed changes.
"""

from __future__ import annotations

import numpy as np

from saa_guidance.config import FollowerConfig, VehicleLimits

__all__ = ["CommandShaper", "PathFollower", "clip_velocity"]


def clip_velocity(v_mps: np.ndarray, limits: VehicleLimits) -> np.ndarray:
    """Scale a velocity (m/s) into the vertical and total speed limits, keeping its direction where possible."""
    v = np.array(v_mps, dtype=np.float64)
    vz_max = limits.max_vertical_speed_mps
    v[2] = np.clip(v[2], -vz_max, vz_max)
    n = float(np.linalg.norm(v))
    if n > limits.max_speed_mps:
        v *= limits.max_speed_mps / n
    return v


class CommandShaper:
    """Jerk- and acceleration-limited velocity command (vector form, norms limited).

    Each step the command acceleration moves towards ``a_des = dv/|dv| min(a_max, sqrt(2 j_max |dv|), |dv|/dt)`` by at
    most ``j_max dt``: the square-root term lets the acceleration wind down in time to arrive without overshoot (the
    same shaping idea as ArduCopter's sqrt controller).
    """

    def __init__(self, limits: VehicleLimits) -> None:
        self.limits = limits
        self.v = np.zeros(3)
        self.a = np.zeros(3)

    def reset(self, v_mps, a_mps2=None) -> None:
        """Restart from the vehicle's velocity (m/s) and acceleration (m/s^2), e.g. after holding."""
        self.v = np.array(v_mps, dtype=np.float64).reshape(3)
        self.a = np.zeros(3) if a_mps2 is None else np.array(a_mps2, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(self.a))
        if n > self.limits.max_accel_mps2:
            self.a *= self.limits.max_accel_mps2 / n

    def step(self, v_target_mps, dt_s: float, lead_s: float = 0.0) -> np.ndarray:
        """Advance one period ``dt_s`` (s) towards ``v_target_mps``; returns the shaped velocity command (m/s).

        ``lead_s`` (s) > 0 returns ``v + lead_s a`` (horizontal only) instead: a setpoint that leads the shaped
        reference so that an autopilot which itself lags a velocity ramp by about ``lead_s`` (its own
        acceleration / jerk shaping) flies the reference; the reference ``self.v`` keeps every limit.

        With ``limits.max_vertical_accel_mps2`` set, the vertical channel gets its own lower acceleration limit
        (ArduCopter's vertical acceleration limit is far below the horizontal one: a climb command ramped at the
        horizontal limit saturates it and the vehicle's vertical jerk spikes when the saturation ends) and the
        horizontal one what the 3-D limit leaves of it, ``sqrt(a^2 - a_z^2)`` with ``a_z`` the vertical acceleration
        asked for now (the full 2.5 m/s^2 when the height is held: a fixed split would cost an escape in the
        horizontal plane 9 % of its acceleration); the jerk limit holds on the 3-D vector. The braking (wind-down)
        of each channel assumes only its share of the jerk (:meth:`VehicleLimits.channel_limits`), so both can
        wind down together without overshoot.
        """
        # Limit the target first: clipping the shaped output instead would cut its acceleration (a jerk spike).
        target = clip_velocity(v_target_mps, self.limits)
        a_h, j_h, a_z, j_z = self.limits.channel_limits()
        if a_z is None:
            self.v, self.a = _shape(self.v, self.a, target, a_h, j_h, dt_s)
        else:
            self.v, self.a = _shape_channels(self.v, self.a, target, self.limits.max_accel_mps2,
                                             self.limits.max_jerk_mps3, j_h, a_z, j_z, dt_s)
        if lead_s > 0.0:
            return self.v + lead_s * np.array([self.a[0], self.a[1], 0.0])
        return self.v.copy()


def _shape(v: np.ndarray, a: np.ndarray, target: np.ndarray, a_max: float, j_max: float, dt_s: float):
    """One step of the braking-aware jerk/acceleration-limited filter on one channel (vector norms limited)."""
    dv = target - v
    n = float(np.linalg.norm(dv))
    if n < 1e-9:
        a_des = np.zeros_like(v)
    else:
        # Braking-aware target acceleration, aimed at where the velocity will be after the jerk ramp.
        # (the half step of the present acceleration is discounted: without it the discrete profile overshoots)
        n_eff = max(n - 0.5 * float(np.linalg.norm(a)) * dt_s, 0.0)
        a_des = dv / n * min(a_max, np.sqrt(2.0 * j_max * n_eff), n / dt_s)
    da = a_des - a
    dn = float(np.linalg.norm(da))
    if dn > j_max * dt_s:
        da *= j_max * dt_s / dn
    a = a + da
    an = float(np.linalg.norm(a))
    if an > a_max:
        a *= a_max / an
    # No clip of the output: the target is inside the limits and the braking-aware acceleration arrives
    # without overshoot, so a clip here would only ever cut the acceleration abruptly (a jerk spike).
    return v + a * dt_s, a


def _shape_channels(v: np.ndarray, a: np.ndarray, target: np.ndarray, a_max: float, j_max: float, j_h: float,
                    a_z: float, j_z: float, dt_s: float):
    """One step of the braking-aware filter with a vertical acceleration limit ``a_z`` and the 3-D limits ``a_max``,
    ``j_max`` shared between the channels (see :meth:`CommandShaper.step`); ``j_h`` / ``j_z``: the jerk shares the
    braking of each channel is planned with."""
    dvz = float(target[2] - v[2])
    nz = abs(dvz)
    nz_eff = max(nz - 0.5 * abs(float(a[2])) * dt_s, 0.0)
    az_des = float(np.copysign(min(a_z, np.sqrt(2.0 * j_z * nz_eff), nz / dt_s), dvz)) if nz > 1e-9 else 0.0
    dvh = target[:2] - v[:2]
    nh = float(np.hypot(dvh[0], dvh[1]))
    if nh < 1e-9:
        ah_des = np.zeros(2)
    else:
        nh_eff = max(nh - 0.5 * float(np.hypot(a[0], a[1])) * dt_s, 0.0)
        ah_max = np.sqrt(max(a_max * a_max - az_des * az_des, 0.0))
        ah_des = dvh / nh * min(ah_max, np.sqrt(2.0 * j_h * nh_eff), nh / dt_s)
    a_des = np.r_[ah_des, az_des]
    # A step towards a_des of at most j_max dt: the new acceleration is a convex combination of the present one and
    # a_des, both inside the limits, so it is too (no clip, no jerk spike).
    da = a_des - a
    # The vertical jerk keeps its share j_z: the autopilot's vertical loop (jerk limit ~25 m/s^3, 0.08 s lag) passes
    # a 5 m/s^3 vertical reversal on to the vehicle with overshoot (5.2 m/s^3 measured).
    if abs(float(da[2])) > j_z * dt_s:
        da = da * (j_z * dt_s / abs(float(da[2])))
    # The 3-D jerk limit cuts the horizontal part first: the vertical braking was planned with its share j_z, and
    # a proportional cut left the climb rate overshooting its target (and the 1.5 m/s limit, which the autopilot
    # then stops at abruptly: 6 m/s^3 on the vehicle). The horizontal gets what is left, never less than the j_h
    # its own braking is planned with.
    dn = float(np.linalg.norm(da))
    if dn > j_max * dt_s:
        h_room = np.sqrt(max((j_max * dt_s) ** 2 - float(da[2]) ** 2, 0.0))
        nh_da = float(np.hypot(da[0], da[1]))
        if nh_da > h_room:
            da[:2] *= h_room / nh_da
    a = a + da
    return v + a * dt_s, a


class PathFollower:
    """Feed-forward + position-correction law onto a desired state (see module docstring)."""

    def __init__(self, cfg: FollowerConfig, limits: VehicleLimits, feedforward_lead_s: float | None = None) -> None:
        self.cfg = cfg
        self.limits = limits
        self.feedforward_lead_s = float(cfg.feedforward_lead_s if feedforward_lead_s is None else feedforward_lead_s)

    def target(self, p_d, v_d, a_d, p) -> np.ndarray:
        """Unshaped velocity target (m/s) from the desired state (m, m/s, m/s^2) and the vehicle position (m)."""
        v = (
            np.asarray(v_d, dtype=np.float64)
            + self.feedforward_lead_s * np.asarray(a_d, dtype=np.float64)
            + self.cfg.position_gain_per_s * (np.asarray(p_d, dtype=np.float64) - np.asarray(p, dtype=np.float64))
        )
        return clip_velocity(v, self.limits)

    def yaw_rate(self, v_d, yaw_rad: float | None) -> float:
        """Yaw rate (rad/s, ENU: counter-clockwise positive) turning the nose towards the path direction."""
        v_d = np.asarray(v_d, dtype=np.float64)
        if yaw_rad is None or float(np.hypot(v_d[0], v_d[1])) < self.cfg.min_speed_for_heading_mps:
            return 0.0
        err = np.arctan2(v_d[1], v_d[0]) - yaw_rad
        err = (err + np.pi) % (2 * np.pi) - np.pi
        r = self.limits.max_yaw_rate_radps
        return float(np.clip(self.cfg.yaw_gain_per_s * err, -r, r))
