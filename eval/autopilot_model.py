"""How a multirotor autopilot answers companion velocity setpoints: ArduCopter GUIDED and PX4 OFFBOARD.

The pure model works in the project's ``world`` frame (gravity-aligned ENU, origin where the model starts) with ENU
yaw (angle of the body x axis from East, counter-clockwise, so a positive yaw rate turns left seen from above); the
NED conversion belongs to the MAVLink boundary (``hw.mavlink``), not here.

Velocity response (both autopilots, horizontal and vertical separately)::

    setpoint --(transport + loop delay  delay_s)--> v_target
    a_cmd = sqrt_controller(v_target - v_ref, k = jerk/accel, jerk)       ArduPilot's AP_Math shape_vel_accel
    |a_cmd| <= accel_max ; |d a_ref / dt| <= jerk_max ; v_ref += a_ref dt  (jerk- and acceleration-limited reference)
    tau dv/dt = v_ref - v                                                 the vehicle tracking its reference

The horizontal limits act on the 2-D vector (as ArduCopter's xy position controller does), the vertical ones on z.
Yaw rate follows its target through an acceleration limit and a first-order lag.

Setpoint timeouts:
- ArduCopter GUIDED keeps the last velocity for ``setpoint_timeout_s`` (``GUID_TIMEOUT`` 3 s) after the last setpoint
  arrives, then brakes to zero and hovers, staying in GUIDED. Setpoints are ignored in any other mode.
- PX4 OFFBOARD needs a setpoint stream (>= 2 Hz) for more than 1 s before it accepts the switch; when no setpoint
  arrives for ``COM_OF_LOSS_T`` (1 s) it leaves OFFBOARD for its failsafe mode (position hold) and brakes.

The ArduCopter parameters are fitted to the ArduCopter firmware's own answers (SITL, hexa, default parameters,
``shared/data/mavlink/arducopter_sitl_guided``): see :func:`fit_arducopter` and ``tests/test_autopilot_model.py``.
The PX4 parameters are PX4's documented defaults (no PX4 recording exists to fit them against).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from hw.config_base import StrictConfig
from hw.errors import ConfigError, ReaderError, SaaError

__all__ = [
    "ARDUCOPTER_COMMAND_MODES",
    "AutopilotModel",
    "AutopilotModelError",
    "AutopilotParams",
    "AutopilotState",
    "FitReport",
    "PX4_COMMAND_MODES",
    "SitlGuidedRecording",
    "VelocitySetpoint",
    "arducopter_params",
    "compare_to_recording",
    "fit_arducopter",
    "load_sitl_guided",
    "px4_params",
]

# Modes in which each autopilot follows companion setpoints.
ARDUCOPTER_COMMAND_MODES = frozenset({"GUIDED"})
PX4_COMMAND_MODES = frozenset({"OFFBOARD"})
# Modes the model knows; anything else is refused by request_mode.
ARDUCOPTER_MODES = frozenset({"GUIDED", "LOITER", "BRAKE", "POSHOLD", "ALT_HOLD", "LAND", "RTL", "STABILIZE"})
PX4_MODES = frozenset({"OFFBOARD", "POSCTL", "AUTO.LOITER", "ALTCTL", "AUTO.LAND", "AUTO.RTL", "MANUAL"})


class AutopilotModelError(SaaError):
    """Bad use of the autopilot model (time going backwards, a malformed setpoint)."""


@dataclass(frozen=True, slots=True)
class VelocitySetpoint:
    """A companion velocity + yaw-rate setpoint in world ENU.

    velocity_enu_mps: (3,) east, north, up (m/s). yaw_rate_radps: about up, counter-clockwise positive (rad/s).
    """

    velocity_enu_mps: np.ndarray
    yaw_rate_radps: float = 0.0

    def __post_init__(self) -> None:
        v = np.array(self.velocity_enu_mps, dtype=np.float64)
        if v.shape != (3,):
            raise AutopilotModelError(f"VelocitySetpoint.velocity_enu_mps: expected shape (3,), got {v.shape}")
        yr = float(self.yaw_rate_radps)
        if not (np.all(np.isfinite(v)) and math.isfinite(yr)):
            raise AutopilotModelError("VelocitySetpoint: non-finite velocity or yaw rate")
        v.flags.writeable = False
        object.__setattr__(self, "velocity_enu_mps", v)
        object.__setattr__(self, "yaw_rate_radps", yr)


class AutopilotParams(StrictConfig):
    """Response limits and timeouts of one autopilot (SI units)."""

    kind: Literal["arducopter", "px4"]
    delay_s: float = Field(ge=0.0, le=1.0, description="setpoint to first response (transport + control loop), s")
    accel_max_xy_mps2: float = Field(gt=0.0)
    jerk_max_xy_mps3: float = Field(gt=0.0)
    tau_xy_s: float = Field(ge=0.0, description="vehicle lag behind its horizontal reference, s")
    accel_max_z_mps2: float = Field(gt=0.0)
    jerk_max_z_mps3: float = Field(gt=0.0)
    tau_z_s: float = Field(ge=0.0)
    yaw_accel_max_radps2: float = Field(gt=0.0)
    tau_yaw_s: float = Field(ge=0.0)
    speed_max_xy_mps: float = Field(gt=0.0)
    climb_max_mps: float = Field(gt=0.0)
    descent_max_mps: float = Field(gt=0.0)
    yaw_rate_max_radps: float = Field(gt=0.0)
    setpoint_timeout_s: float = Field(gt=0.0, description="ArduCopter GUID_TIMEOUT / PX4 COM_OF_LOSS_T, s")
    # PX4 only: the stream must have run this long before OFFBOARD is accepted, with no gap above offboard_gap_s.
    offboard_prestream_s: float = Field(1.0, ge=0.0)
    offboard_gap_s: float = Field(0.5, gt=0.0, description="largest setpoint gap of a valid stream (2 Hz)")
    failsafe_mode: str = Field("AUTO.LOITER", description="PX4 mode after offboard loss (COM_OBL_RC_ACT)")
    substep_s: float = Field(0.01, gt=0.0, le=0.05, description="internal integration step, s")


def arducopter_params(**overrides) -> AutopilotParams:
    """ArduCopter GUIDED, fitted to the ArduCopter SITL recording (see :func:`fit_arducopter`).

    The fit lands near the firmware defaults it stands for: horizontal 2.72 m/s^2 and 5.3 m/s^3 (WPNAV_ACCEL
    2.5 m/s^2, PSC_JERK_XY 5 m/s^3), vertical 1.05 m/s^2 (WPNAV_ACCEL_Z 1 m/s^2); on the recording the horizontal
    velocity RMS error is 0.08 m/s, vertical 0.015 m/s, yaw rate 0.013 rad/s. Speed limits are the defaults WPNAV_SPEED 10 m/s,
    WPNAV_SPEED_UP 2.5 m/s, WPNAV_SPEED_DN 1.5 m/s; yaw rate ATC_RATE_Y_MAX is unlimited by default, 3 rad/s here.
    """
    values = dict(
        kind="arducopter",
        delay_s=ARDUCOPTER_FIT["delay_s"],
        accel_max_xy_mps2=ARDUCOPTER_FIT["accel_max_xy_mps2"],
        jerk_max_xy_mps3=ARDUCOPTER_FIT["jerk_max_xy_mps3"],
        tau_xy_s=ARDUCOPTER_FIT["tau_xy_s"],
        accel_max_z_mps2=ARDUCOPTER_FIT["accel_max_z_mps2"],
        jerk_max_z_mps3=ARDUCOPTER_FIT["jerk_max_z_mps3"],
        tau_z_s=ARDUCOPTER_FIT["tau_z_s"],
        yaw_accel_max_radps2=ARDUCOPTER_FIT["yaw_accel_max_radps2"],
        tau_yaw_s=ARDUCOPTER_FIT["tau_yaw_s"],
        speed_max_xy_mps=10.0,
        climb_max_mps=2.5,
        descent_max_mps=1.5,
        yaw_rate_max_radps=3.0,
        setpoint_timeout_s=3.0,
        failsafe_mode="GUIDED",  # GUID_TIMEOUT does not change the mode
    )
    values.update(overrides)
    return AutopilotParams(**values)


def px4_params(**overrides) -> AutopilotParams:
    """PX4 OFFBOARD with PX4's default parameters (not fitted: there is no PX4 recording to fit against).

    Offboard velocity setpoints go to the velocity controller unsmoothed; its response is bounded by MPC_ACC_HOR_MAX
    5 m/s^2 and MPC_JERK_MAX 8 m/s^3 horizontally, MPC_ACC_UP_MAX 4 m/s^2 vertically; MPC_XY_VEL_MAX 12 m/s,
    MPC_Z_VEL_MAX_UP 3 m/s, MPC_Z_VEL_MAX_DN 1.5 m/s, MPC_YAWRAUTO_MAX 45 deg/s; COM_OF_LOSS_T 1 s, then
    COM_OBL_RC_ACT 0 = position hold.
    """
    values = dict(
        kind="px4",
        delay_s=0.05,
        accel_max_xy_mps2=5.0,
        jerk_max_xy_mps3=8.0,
        tau_xy_s=0.15,
        accel_max_z_mps2=4.0,
        jerk_max_z_mps3=8.0,
        tau_z_s=0.15,
        yaw_accel_max_radps2=3.0,
        tau_yaw_s=0.1,
        speed_max_xy_mps=12.0,
        climb_max_mps=3.0,
        descent_max_mps=1.5,
        yaw_rate_max_radps=math.radians(45.0),
        setpoint_timeout_s=1.0,
        failsafe_mode="AUTO.LOITER",
    )
    values.update(overrides)
    return AutopilotParams(**values)


# Least-squares fit of the model to the ArduCopter SITL recording (fit_arducopter(), 2026-12-12); kept as numbers so
# that building a model needs no data file. tests/test_autopilot_model.py re-checks them against the recording.
ARDUCOPTER_FIT = {
    "delay_s": 0.05,  # scanned on a 10 ms grid (0 .. 0.15 s), not part of the gradient fit: it moves in substeps
    "accel_max_xy_mps2": 2.72,
    "jerk_max_xy_mps3": 5.26,
    "tau_xy_s": 0.007,
    "accel_max_z_mps2": 1.05,
    "jerk_max_z_mps3": 25.3,
    "tau_z_s": 0.083,
    "yaw_accel_max_radps2": 1.78,
    "tau_yaw_s": 0.027,
}


@dataclass(frozen=True, slots=True)
class AutopilotState:
    """The modelled vehicle at ``t_s`` (model time, s): world ENU position/velocity/acceleration, ENU yaw.

    following: True when the autopilot is in a companion-command mode and a setpoint is in force (not timed out).
    """

    t_s: float
    position_enu_m: np.ndarray
    velocity_enu_mps: np.ndarray
    accel_enu_mps2: np.ndarray
    yaw_rad: float
    yaw_rate_radps: float
    mode: str
    armed: bool
    following: bool


def _sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """ArduPilot AP_Math ``sqrt_controller``: linear near zero, square-root (constant deceleration) beyond."""
    linear_dist = second_ord_lim / (p * p)
    if error > linear_dist:
        out = math.sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0))
    elif error < -linear_dist:
        out = -math.sqrt(2.0 * second_ord_lim * (-error - linear_dist / 2.0))
    else:
        out = error * p
    # never overshoot the error within one step
    lim = abs(error) / dt
    return max(-lim, min(lim, out))


class _Axis:
    """Jerk/acceleration-limited reference of one vector channel (2-D horizontal or 1-D vertical) plus lag.

    The state (reference velocity and acceleration, velocity, acceleration) is kept in plain float lists: this runs
    5 x per setpoint per policy per encounter, and numpy's per-call overhead on 1- and 2-vectors was most of the
    battery's autopilot time. Same maths as the vector form in the module docstring.
    """

    __slots__ = ("accel_max", "jerk_max", "tau", "v_ref", "a_ref", "v", "a")

    def __init__(self, accel_max: float, jerk_max: float, tau: float, v_ref, a_ref, v) -> None:
        self.accel_max, self.jerk_max, self.tau = float(accel_max), float(jerk_max), float(tau)
        self.v_ref = [float(x) for x in v_ref]
        self.a_ref = [float(x) for x in a_ref]
        self.v = [float(x) for x in v]
        self.a = [0.0] * len(self.v)

    def _step1(self, vt: float, dt: float) -> None:
        a_max, j_max = self.accel_max, self.jerk_max
        vr, ar, v = self.v_ref[0], self.a_ref[0], self.v[0]
        err = vt - vr
        n = abs(err)
        a_cmd = math.copysign(_sqrt_controller(n, j_max / a_max, j_max, dt), err) if n > 1e-12 else 0.0
        a_cmd = max(-a_max, min(a_max, a_cmd))
        da = max(-j_max * dt, min(j_max * dt, a_cmd - ar))
        ar += da
        vr += ar * dt
        v_new = vr + (v - vr) * math.exp(-dt / self.tau) if self.tau > 0.0 else vr
        self.a = [(v_new - v) / dt]
        self.v_ref, self.a_ref, self.v = [vr], [ar], [v_new]

    def _step2(self, tx: float, ty: float, dt: float) -> None:
        a_max, j_max = self.accel_max, self.jerk_max
        vrx, vry = self.v_ref
        arx, ary = self.a_ref
        vx, vy = self.v
        ex, ey = tx - vrx, ty - vry
        n = math.hypot(ex, ey)
        if n > 1e-12:
            g = _sqrt_controller(n, j_max / a_max, j_max, dt) / n
            ax, ay = ex * g, ey * g
        else:
            ax = ay = 0.0
        nt = math.hypot(tx, ty)
        if nt > 1e-9:
            # ArduCopter's shape_vel_accel_xy: the acceleration across the commanded direction has priority, the
            # along-track part gets what the limit leaves (seen in the SITL diagonal step: it first kills the
            # cross-track velocity)
            ux, uy = tx / nt, ty / nt
            a_along = ax * ux + ay * uy
            cx, cy = ax - a_along * ux, ay - a_along * uy
            nc = math.hypot(cx, cy)
            if nc >= a_max:
                ax, ay = cx * (a_max / nc), cy * (a_max / nc)
            else:
                lim = math.sqrt(a_max * a_max - nc * nc)
                al = max(-lim, min(lim, a_along))
                ax, ay = cx + al * ux, cy + al * uy
        else:
            na = math.hypot(ax, ay)
            if na > a_max:
                ax, ay = ax * (a_max / na), ay * (a_max / na)
        dx, dy = ax - arx, ay - ary
        nd = math.hypot(dx, dy)
        if nd > j_max * dt:
            f = j_max * dt / nd
            dx, dy = dx * f, dy * f
        arx, ary = arx + dx, ary + dy
        vrx, vry = vrx + arx * dt, vry + ary * dt
        if self.tau > 0.0:
            # exact discretisation of the first-order lag keeps it stable for any dt
            e = math.exp(-dt / self.tau)
            nx, ny = vrx + (vx - vrx) * e, vry + (vy - vry) * e
        else:
            nx, ny = vrx, vry
        self.a = [(nx - vx) / dt, (ny - vy) / dt]
        self.v_ref, self.a_ref, self.v = [vrx, vry], [arx, ary], [nx, ny]


class AutopilotModel:
    """The velocity response and mode logic of one autopilot, stepped in model time.

    ``step(dt_s, setpoint, t_s)``: if ``t_s`` is later than the model's time, the model first advances to ``t_s`` with
    no new setpoint; the setpoint (if not None) then arrives at ``t_s`` and the model advances ``dt_s`` and returns the
    state at ``t_s + dt_s``. ``setpoint=None`` means nothing arrived: the last setpoint stays in force until the
    autopilot's timeout.
    """

    def __init__(
        self,
        kind: Literal["arducopter", "px4"] = "arducopter",
        params: AutopilotParams | None = None,
        *,
        t0_s: float = 0.0,
        position_enu_m: Sequence[float] = (0.0, 0.0, 10.0),
        velocity_enu_mps: Sequence[float] = (0.0, 0.0, 0.0),
        yaw_rad: float = 0.0,
        mode: str | None = None,
        armed: bool = True,
    ) -> None:
        if params is None:
            params = arducopter_params() if kind == "arducopter" else px4_params()
        if params.kind != kind:
            raise ConfigError(f"AutopilotModel: kind {kind!r} does not match params.kind {params.kind!r}")
        if kind not in ("arducopter", "px4"):
            raise ConfigError(f"AutopilotModel: unknown autopilot kind {kind!r} (expected 'arducopter' or 'px4')")
        self.kind = kind
        self.params = params
        self.command_modes = ARDUCOPTER_COMMAND_MODES if kind == "arducopter" else PX4_COMMAND_MODES
        self.known_modes = ARDUCOPTER_MODES if kind == "arducopter" else PX4_MODES
        default_mode = "GUIDED" if kind == "arducopter" else "POSCTL"
        self.mode = mode or default_mode
        if self.mode not in self.known_modes:
            raise ConfigError(f"AutopilotModel: unknown {kind} mode {self.mode!r}")
        self.armed = bool(armed)
        self.t_s = float(t0_s)
        v0 = np.asarray(velocity_enu_mps, dtype=np.float64)
        self._pos = np.asarray(position_enu_m, dtype=np.float64).copy()
        if self._pos.shape != (3,) or v0.shape != (3,):
            raise ConfigError("AutopilotModel: position_enu_m and velocity_enu_mps must have 3 components")
        p = params
        self._xy = _Axis(p.accel_max_xy_mps2, p.jerk_max_xy_mps3, p.tau_xy_s, v0[:2].copy(), np.zeros(2), v0[:2].copy())
        self._z = _Axis(p.accel_max_z_mps2, p.jerk_max_z_mps3, p.tau_z_s, v0[2:].copy(), np.zeros(1), v0[2:].copy())
        self._yaw = float(yaw_rad)
        self._yr_ref = 0.0
        self._yr = 0.0
        # setpoints in transit (arrival time + delay, setpoint), the one in force and when it took effect
        self._pending: deque[tuple[float, VelocitySetpoint]] = deque()
        self._active: VelocitySetpoint | None = None
        self._t_active_s = -math.inf
        # PX4 setpoint-stream bookkeeping: start of the current gap-free stream and the last arrival
        self._stream_start_s: float | None = None
        self._last_arrival_s: float | None = None
        self._last_sp: VelocitySetpoint | None = None
        self.events: list[tuple[float, str]] = []

    # ----------------------------------------------------------------- inputs
    def receive(self, setpoint: VelocitySetpoint, t_s: float) -> None:
        """A setpoint arrives at ``t_s`` (s, model time, not before the model's current time)."""
        if not isinstance(setpoint, VelocitySetpoint):
            raise AutopilotModelError(f"AutopilotModel.receive: expected VelocitySetpoint, got {type(setpoint).__name__}")
        if t_s < self.t_s - 1e-6:
            raise AutopilotModelError(f"AutopilotModel.receive: time {t_s:.6f} s is before model time {self.t_s:.6f} s")
        if self._last_arrival_s is None or t_s - self._last_arrival_s > self.params.offboard_gap_s:
            self._stream_start_s = t_s
        self._last_arrival_s = t_s
        self._last_sp = setpoint
        if self.mode in self.command_modes:
            self._pending.append((t_s + self.params.delay_s, setpoint))

    def setpoint_stream_s(self, t_s: float) -> float:
        """How long a gap-free (>= 2 Hz) setpoint stream has been arriving at ``t_s`` (0 when none), s."""
        if self._last_arrival_s is None or self._stream_start_s is None:
            return 0.0
        if t_s - self._last_arrival_s > self.params.offboard_gap_s:
            return 0.0
        return t_s - self._stream_start_s

    def request_mode(self, mode: str, t_s: float | None = None) -> bool:
        """Ask for a mode change (from the companion, a pilot or a ground station); return whether it is accepted.

        PX4 refuses OFFBOARD unless a setpoint stream has run for more than ``offboard_prestream_s``.
        """
        t = self.t_s if t_s is None else float(t_s)
        if mode not in self.known_modes:
            return False
        if self.kind == "px4" and mode == "OFFBOARD" and self.mode != "OFFBOARD":
            if self.setpoint_stream_s(t) <= self.params.offboard_prestream_s:
                self.events.append((t, "OFFBOARD refused: no setpoint stream"))
                return False
            # PX4 takes the latest streamed setpoint as the first offboard target
        if mode != self.mode:
            self.events.append((t, f"mode {self.mode} -> {mode}"))
        entering_command = mode in self.command_modes and self.mode not in self.command_modes
        self.mode = mode
        if mode not in self.command_modes:
            self._pending.clear()
            self._active = None
        elif entering_command and self.kind == "px4" and self._last_arrival_s is not None:
            # PX4 flies the newest streamed setpoint from the moment OFFBOARD engages
            self._active, self._t_active_s = self._last_sp, self._last_arrival_s
        return True

    # ------------------------------------------------------------- dynamics
    def step(self, dt_s: float, setpoint: VelocitySetpoint | None = None, t_s: float | None = None) -> AutopilotState:
        """Advance the model; see the class docstring for the timing of ``t_s`` and ``setpoint``. Returns the state."""
        if not (dt_s >= 0.0 and math.isfinite(dt_s)):
            raise AutopilotModelError(f"AutopilotModel.step: dt_s must be finite and >= 0, got {dt_s}")
        if t_s is not None:
            if t_s < self.t_s - 1e-6:
                raise AutopilotModelError(f"AutopilotModel.step: t_s {t_s:.6f} s is before model time {self.t_s:.6f} s")
            self._advance(t_s - self.t_s)
        if setpoint is not None:
            self.receive(setpoint, self.t_s)
        self._advance(dt_s)
        return self.state()

    def state(self) -> AutopilotState:
        """The current state (copies)."""
        vel = np.array(self._xy.v + self._z.v)
        acc = np.array(self._xy.a + self._z.a)
        return AutopilotState(
            t_s=self.t_s,
            position_enu_m=self._pos.copy(),
            velocity_enu_mps=vel,
            accel_enu_mps2=acc,
            yaw_rad=self._yaw,
            yaw_rate_radps=self._yr,
            mode=self.mode,
            armed=self.armed,
            following=self._following(self.t_s),
        )

    def _following(self, t: float) -> bool:
        return (
            self.mode in self.command_modes
            and self._active is not None
            and t - self._t_active_s <= self.params.setpoint_timeout_s
        )

    def _advance(self, dt_total: float) -> None:
        if dt_total <= 0.0:
            return
        n = max(1, math.ceil(dt_total / self.params.substep_s - 1e-9))
        dt = dt_total / n
        p = self.params
        for _ in range(n):
            t_next = self.t_s + dt
            while self._pending and self._pending[0][0] <= t_next + 1e-12:
                t_eff, sp = self._pending.popleft()
                self._active, self._t_active_s = sp, t_eff
            if self.mode in self.command_modes and self._active is not None:
                if t_next - self._t_active_s > p.setpoint_timeout_s:
                    self._on_timeout(t_next)
            if self._following(t_next):
                v_t = self._active.velocity_enu_mps
                tx, ty, tz = float(v_t[0]), float(v_t[1]), float(v_t[2])
                yr_t = self._active.yaw_rate_radps
            else:
                tx = ty = tz = 0.0
                yr_t = 0.0
            sxy = math.hypot(tx, ty)
            if sxy > p.speed_max_xy_mps:
                f = p.speed_max_xy_mps / sxy
                tx, ty = tx * f, ty * f
            yr_t = min(max(yr_t, -p.yaw_rate_max_radps), p.yaw_rate_max_radps)
            (bx, by), bz = self._xy.v, self._z.v[0]
            self._xy._step2(tx, ty, dt)
            self._z._step1(min(max(tz, -p.descent_max_mps), p.climb_max_mps), dt)
            (ax_, ay_), az_ = self._xy.v, self._z.v[0]
            pos = self._pos
            pos[0] += 0.5 * (bx + ax_) * dt
            pos[1] += 0.5 * (by + ay_) * dt
            pos[2] += 0.5 * (bz + az_) * dt
            dyr = max(-p.yaw_accel_max_radps2 * dt, min(p.yaw_accel_max_radps2 * dt, yr_t - self._yr_ref))
            self._yr_ref += dyr
            yr_old = self._yr
            self._yr = self._yr_ref + (self._yr - self._yr_ref) * (math.exp(-dt / p.tau_yaw_s) if p.tau_yaw_s > 0 else 0.0)
            self._yaw = (self._yaw + 0.5 * (yr_old + self._yr) * dt + math.pi) % (2.0 * math.pi) - math.pi
            self.t_s = t_next

    def _on_timeout(self, t: float) -> None:
        if self._active is None:
            return
        self.events.append((t, f"setpoint timeout after {self.params.setpoint_timeout_s:g} s"))
        self._active = None
        if self.kind == "px4":
            # offboard loss: PX4 leaves OFFBOARD for its failsafe mode (position hold by default)
            self.events.append((t, f"mode {self.mode} -> {self.params.failsafe_mode}"))
            self.mode = self.params.failsafe_mode
            self._pending.clear()


# --------------------------------------------------------------------------------------------- the SITL recording
@dataclass(frozen=True)
class SitlGuidedRecording:
    """The ArduCopter SITL GUIDED session on the autopilot's clock mapped to unix seconds.

    setpoints: (t_s, VelocitySetpoint in ENU) in send order; modes: (t_s, mode name) sent by the client;
    lp_t_s / lp_vel_enu_mps / lp_pos_enu_m: LOCAL_POSITION_NED samples converted to ENU;
    att_t_s / yaw_rate_enu_radps: ATTITUDE yaw rate converted to ENU (counter-clockwise positive);
    heartbeat_t_s / heartbeat_mode: the autopilot's reported mode.
    """

    setpoints: list[tuple[float, VelocitySetpoint]]
    modes: list[tuple[float, str]]
    lp_t_s: np.ndarray
    lp_vel_enu_mps: np.ndarray
    lp_pos_enu_m: np.ndarray
    att_t_s: np.ndarray
    yaw_rate_enu_radps: np.ndarray
    heartbeat_t_s: np.ndarray
    heartbeat_mode: list[str]
    silence_t_s: float | None


def load_sitl_guided(folder: str | Path) -> SitlGuidedRecording:
    """Read ``arducopter_sitl_guided/`` (``flight.tlog`` + ``setpoints.csv``).

    The autopilot stamps (``time_boot_ms``) are mapped to unix time with the smallest (receive - boot) offset seen,
    which removes the logger's receive jitter (tens of ms) from the response timing.
    """
    import csv

    from hw.mavlink import AttitudeTelemetry, HeartbeatTelemetry, LocalPositionTelemetry, TlogReader

    folder = Path(folder)
    tlog, csv_path = folder / "flight.tlog", folder / "setpoints.csv"
    for f in (tlog, csv_path):
        if not f.is_file():
            raise FileNotFoundError(f"SITL recording file not found: {f}")
    lp, att, hb = [], [], []
    for r in TlogReader(tlog, autopilot_sysid=1, autopilot_compid=1):
        t = r.t_ns * 1e-9
        if isinstance(r, LocalPositionTelemetry):
            lp.append((t, r.time_boot_ms * 1e-3, *r.position_enu_m, *r.velocity_enu_mps))
        elif isinstance(r, AttitudeTelemetry):
            att.append((t, r.time_boot_ms * 1e-3, r.yaw_rate_enu_radps))
        elif isinstance(r, HeartbeatTelemetry):
            hb.append((t, r.mode))
    if not lp:
        raise ReaderError(f"{tlog}: no LOCAL_POSITION_NED from system 1 component 1")
    lp_a = np.array(lp)
    att_a = np.array(att)
    # unix = boot + offset; the smallest receive-minus-boot difference is the least delayed message
    offset = float(np.min(np.concatenate([lp_a[:, 0] - lp_a[:, 1], att_a[:, 0] - att_a[:, 1]])))
    lp_t = lp_a[:, 1] + offset
    order = np.argsort(lp_t, kind="stable")
    lp_a, lp_t = lp_a[order], lp_t[order]
    keep = np.concatenate([[True], np.diff(lp_t) > 0])
    lp_a, lp_t = lp_a[keep], lp_t[keep]
    pos, vel = lp_a[:, 2:5], lp_a[:, 5:8]  # already ENU (hw.mavlink converts)
    att_t = att_a[:, 1] + offset
    setpoints: list[tuple[float, VelocitySetpoint]] = []
    modes: list[tuple[float, str]] = []
    silence = None
    with csv_path.open(newline="") as fh:
        for i, row in enumerate(csv.DictReader(fh), start=2):
            try:
                t = float(row["t_unix_s"])
                if row["kind"] == "velocity":
                    vn, ve, vd, yr = (float(row[k]) for k in ("vx_n", "vy_e", "vz_d", "yaw_rate"))
                    setpoints.append((t, VelocitySetpoint(np.array([ve, vn, -vd]), -yr)))
                elif row["kind"] == "mode":
                    modes.append((t, row["note"]))
                elif row["kind"] == "silence":
                    silence = t
            except (KeyError, ValueError) as err:
                raise ReaderError(f"{csv_path}: line {i}: {err}") from err
    return SitlGuidedRecording(
        setpoints=setpoints,
        modes=modes,
        lp_t_s=lp_t,
        lp_vel_enu_mps=vel,
        lp_pos_enu_m=pos,
        att_t_s=att_t,
        yaw_rate_enu_radps=att_a[:, 2],
        heartbeat_t_s=np.array([h[0] for h in hb]),
        heartbeat_mode=[h[1] for h in hb],
        silence_t_s=silence,
    )


@dataclass(frozen=True)
class FitReport:
    """Model against recording over ``[t0_s, t1_s]`` (unix s).

    rms_xy_mps / rms_z_mps: RMS velocity error, horizontal vector norm and vertical (z only while GUIDED: in LOITER
    the SITL's throttle stick, not the companion, sets the climb rate).
    rms_yaw_rate_radps: RMS yaw-rate error; t_s / model_vel_enu_mps / rec_vel_enu_mps: the compared samples.
    """

    t0_s: float
    t1_s: float
    rms_xy_mps: float
    rms_z_mps: float
    rms_yaw_rate_radps: float
    max_xy_err_mps: float
    yaw_rate_err_radps: np.ndarray
    t_s: np.ndarray
    model_vel_enu_mps: np.ndarray
    rec_vel_enu_mps: np.ndarray
    model_modes: list[str]


def compare_to_recording(
    rec: SitlGuidedRecording,
    params: AutopilotParams | None = None,
    *,
    t_end_s: float | None = None,
    include_pilot_change: bool = True,
) -> FitReport:
    """Drive the model with the recorded setpoints and mode changes; compare its velocity with the vehicle's.

    Starts at the first velocity setpoint from the recorded velocity. Ends at the LAND command (or ``t_end_s``);
    with ``include_pilot_change`` the LOITER switch is applied, so the setpoints after it must be ignored.
    """
    params = params or arducopter_params()
    t0 = rec.setpoints[0][0] - 0.5
    land = [t for t, m in rec.modes if m == "LAND"]
    t1 = t_end_s if t_end_s is not None else (land[0] if land else float(rec.lp_t_s[-1]))
    if not include_pilot_change:
        loiter = [t for t, m in rec.modes if m == "LOITER"]
        if loiter:
            t1 = min(t1, loiter[0])
    i0 = int(np.searchsorted(rec.lp_t_s, t0))
    v0 = rec.lp_vel_enu_mps[i0]
    # model time counts from the first compared sample: unix seconds would eat the float resolution
    base = float(rec.lp_t_s[i0])
    model = AutopilotModel("arducopter", params, t0_s=0.0, position_enu_m=rec.lp_pos_enu_m[i0], velocity_enu_mps=v0,
                           mode="GUIDED")
    events = [(t - base, 0, sp) for t, sp in rec.setpoints if t >= base] + [
        (t - base, 1, m) for t, m in rec.modes if m != "LAND" and base <= t <= t1
    ]
    events.sort(key=lambda e: (e[0], e[1]))
    ei = 0
    ts, mv, rv, modes, yr_m, yr_i = [], [], [], [], [], []
    att_i = 0
    for k in range(i0 + 1, len(rec.lp_t_s)):
        t = float(rec.lp_t_s[k]) - base
        if t + base > t1:
            break
        while ei < len(events) and events[ei][0] <= t:
            te, kind, what = events[ei]
            model.step(0.0, None, te)
            if kind == 0:
                model.receive(what, te)
            else:
                model.request_mode(what, te)
            ei += 1
        st = model.step(0.0, None, t)
        ts.append(t + base)
        mv.append(st.velocity_enu_mps)
        rv.append(rec.lp_vel_enu_mps[k])
        modes.append(st.mode)
        while att_i < len(rec.att_t_s) and rec.att_t_s[att_i] <= t + base:
            att_i += 1
        if att_i:
            yr_m.append(st.yaw_rate_radps)
            yr_i.append(att_i - 1)
    ts_a, mv_a, rv_a = np.array(ts), np.array(mv), np.array(rv)
    err = mv_a - rv_a
    exy = np.hypot(err[:, 0], err[:, 1])
    guided = np.array([m == "GUIDED" for m in modes])
    yr_err = np.array(yr_m) - rec.yaw_rate_enu_radps[np.array(yr_i, dtype=int)]
    return FitReport(
        t0_s=float(ts_a[0]),
        t1_s=float(ts_a[-1]),
        rms_xy_mps=float(np.sqrt(np.mean(exy**2))),
        rms_z_mps=float(np.sqrt(np.mean(err[guided, 2] ** 2))),
        rms_yaw_rate_radps=float(np.sqrt(np.mean(yr_err**2))),
        max_xy_err_mps=float(exy.max()),
        yaw_rate_err_radps=yr_err,
        t_s=ts_a,
        model_vel_enu_mps=mv_a,
        rec_vel_enu_mps=rv_a,
        model_modes=modes,
    )


FIT_NAMES = tuple(n for n in ARDUCOPTER_FIT if n != "delay_s")


def fit_arducopter(rec: SitlGuidedRecording, start: AutopilotParams | None = None) -> tuple[AutopilotParams, FitReport]:
    """Least-squares fit of the ArduCopter parameters in ``ARDUCOPTER_FIT`` to the recording (tens of seconds).

    Residuals: horizontal and vertical velocity errors (m/s) and yaw-rate errors (rad/s) at every LOCAL_POSITION_NED
    sample of the GUIDED part.
    """
    from scipy.optimize import least_squares

    start = start or arducopter_params()
    x0 = np.array([getattr(start, n) for n in FIT_NAMES])
    lo = np.array([0.3, 0.3, 0.0, 0.2, 0.3, 0.0, 0.5, 0.0])
    hi = np.array([10.0, 50.0, 1.0, 5.0, 50.0, 1.0, 50.0, 1.0])

    def residuals(x: np.ndarray) -> np.ndarray:
        p = start.model_copy(update=dict(zip(FIT_NAMES, (float(v) for v in x), strict=True)))
        r = compare_to_recording(rec, p, include_pilot_change=False)
        e = r.model_vel_enu_mps - r.rec_vel_enu_mps
        return np.concatenate([e.ravel(), r.yaw_rate_err_radps])

    sol = least_squares(residuals, np.clip(x0, lo, hi), bounds=(lo, hi), x_scale="jac", diff_step=1e-2, max_nfev=200)
    best = start.model_copy(update=dict(zip(FIT_NAMES, (float(v) for v in sol.x), strict=True)))
    return best, compare_to_recording(rec, best)
