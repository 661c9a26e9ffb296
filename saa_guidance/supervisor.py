"""Who may command the vehicle, and what happens when something fails: the companion's authority state machine.

Pure: every input (sensor last-seen times, navigation health, the autopilot's mode / armed state / last heartbeat,
the guidance setpoint) arrives in :class:`SupervisorInputs` stamped on the caller's one monotonic clock; the output
:class:`SupervisorDecision` says what to send. No clock, socket or print here.

States::

    WAITING    no autopilot heartbeat yet                                   -> send nothing
    PRESTREAM  PX4 only: zero-velocity setpoints for ``px4_prestream_s``     -> hold setpoints (PX4 needs a stream
               (> 1 s) before it accepts OFFBOARD)
    ENGAGING   OFFBOARD/GUIDED requested, waiting for the heartbeat to show it -> hold setpoints
    ACTIVE     the autopilot is in OFFBOARD/GUIDED                          -> the guidance setpoint
    FAILSAFE   a sensor silent (LIDAR > 0.5 s, IMU > 0.1 s) or navigation    -> zero velocity (hold), then after
               unhealthy while ACTIVE                                          ``hold_before_mode_s`` ask for the
                                                                               position-hold mode (PX4 AUTO.LOITER or
                                                                               POSCTL, ArduCopter LOITER or BRAKE)
    STOPPED    terminal: the mode left OFFBOARD/GUIDED (a pilot, a ground   -> send nothing, ever again (the
               station, or our own hold request), the link was lost (a tcp     heartbeat lost while commanding:
               link closed, also when reopened) or the heartbeat for > 2 s,    zero velocity for
               the vehicle disarmed, OFFBOARD/GUIDED was refused, or another   ``link_loss_hold_s`` first, no mode
               mode was chosen while OFFBOARD/GUIDED was being asked for       request)

Pilot authority: once the vehicle has been in OFFBOARD/GUIDED, any mode other than those stops commanding at once
and for good, also one shown only by a heartbeat between two steps (``SupervisorInputs.heartbeats_seen``: a switch
flicked to LOITER and back, a disarm and re-arm): the supervisor never asks for OFFBOARD/GUIDED again by itself (a
new session is a restart). A mode change by anyone else after it first asked for OFFBOARD/GUIDED (and before that
showed) stops it too: its next request would take the vehicle from whoever chose that mode; so does OFFBOARD/GUIDED
showing after such a mode between two steps (the request reached the autopilot after the pilot's switch). It never asks to arm
unless ``allow_arm`` is set, and never for OFFBOARD/GUIDED on a disarmed vehicle without it. A vehicle that is not
armed is only ever sent zero velocity; with ``allow_arm`` the supervisor asks once to arm, holds until the heartbeat
shows it armed, and stops when it has not within ``arm_timeout_s``; a disarm after that stops it.

Take-off is the pilot's: while the autopilot reports the vehicle on the ground, taking off or landing
(EXTENDED_SYS_STATE), the supervisor does not ask for OFFBOARD/GUIDED (ArduCopter ignores GUIDED velocity setpoints
on the ground anyway). A vehicle already in OFFBOARD/GUIDED on the ground (the pilot's switch) is held at zero
velocity, and one taking off (the autopilot's own take-off) is sent nothing, until it is in the air. The one
exception is PX4 with ``allow_arm``, which may fly its mission from the ground in OFFBOARD. A vehicle that lands after having been in the air under command stops commanding for good. An autopilot
that does not report a landed state is engaged as before.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from hw.config_base import StrictConfig
from hw.errors import RecordError, SaaError

__all__ = [
    "Action",
    "SupervisorConfig",
    "SupervisorDecision",
    "SupervisorError",
    "SupervisorInputs",
    "SupervisorState",
    "Supervisor",
]

COMMAND_MODES = {"px4": frozenset({"OFFBOARD"}), "ardupilot": frozenset({"GUIDED"})}
ENGAGE_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
HOLD_MODES = {"px4": ("AUTO.LOITER", "POSCTL"), "ardupilot": ("LOITER", "BRAKE")}


class SupervisorError(SaaError):
    """The supervisor was driven wrongly (time going backwards, an unknown autopilot kind)."""


class SupervisorState(enum.StrEnum):
    WAITING = "waiting"
    PRESTREAM = "prestream"
    ENGAGING = "engaging"
    ACTIVE = "active"
    FAILSAFE = "failsafe"
    STOPPED = "stopped"


class Action(enum.StrEnum):
    NONE = "none"  # send no setpoint
    COMMAND = "command"  # send the guidance setpoint
    HOLD = "hold"  # send zero velocity and zero yaw rate


class SupervisorConfig(StrictConfig):
    """Limits and choices of the supervisor (seconds)."""

    lidar_timeout_s: float = Field(0.5, gt=0.0)
    imu_timeout_s: float = Field(0.1, gt=0.0)
    heartbeat_timeout_s: float = Field(2.0, gt=0.0)
    hold_before_mode_s: float = Field(0.3, ge=0.0, description="zero-velocity setpoints before the hold-mode request")
    mode_retry_s: float = Field(1.0, gt=0.0, description="re-ask for the hold mode this often until it shows")
    px4_prestream_s: float = Field(1.2, gt=1.0, description="PX4 needs > 1 s of setpoints before OFFBOARD")
    engage_timeout_s: float = Field(5.0, gt=0.0, description="give up when OFFBOARD/GUIDED has not shown this long "
                                    "after the first request")
    engage_retry_s: float = Field(1.0, gt=0.0)
    engage: bool = Field(True, description="ask for OFFBOARD/GUIDED ourselves (False: wait for the pilot to switch)")
    hold_mode_px4: Literal["AUTO.LOITER", "POSCTL"] = "AUTO.LOITER"
    hold_mode_ardupilot: Literal["LOITER", "BRAKE"] = "LOITER"
    allow_arm: bool = False
    arm_timeout_s: float = Field(5.0, gt=0.0, description="allow_arm: stop when the vehicle has not armed this long "
                                 "after the arm request (zero-velocity setpoints until it has)")
    startup_grace_s: float = Field(
        2.0, ge=0.0, description="sensors may be silent this long after start before engaging is refused"
    )
    link_loss_hold_s: float = Field(
        0.5, ge=0.0, description="commanding stopped because the autopilot's heartbeat was lost: zero-velocity "
        "setpoints this long after (an autopilot that still hears the companion holds instead of flying the last "
        "setpoint on until its own timeout, ArduCopter GUID_TIMEOUT 3 s; PX4 then leaves OFFBOARD after its "
        "COM_OF_LOSS_T as before)")

    @model_validator(mode="after")
    def _check(self) -> SupervisorConfig:
        if self.hold_before_mode_s >= self.heartbeat_timeout_s:
            raise ValueError("hold_before_mode_s must be shorter than heartbeat_timeout_s")
        return self

    def hold_mode(self, kind: str) -> str:
        return self.hold_mode_px4 if kind == "px4" else self.hold_mode_ardupilot


@dataclass(frozen=True, slots=True)
class SupervisorInputs:
    """Everything the supervisor looks at, at ``t_ns`` (all times on one monotonic clock, ns; None = never seen).

    autopilot_kind: 'px4' or 'ardupilot' (None before the first heartbeat). setpoint_enu_mps / yaw_rate_radps:
    the guidance output (world ENU), None when guidance has nothing. landed_state: what the autopilot says of the
    vehicle (None when it has not said, or says "undefined": the engagement then does not wait for it; "stale" when
    it said and stopped: the engagement waits).
    """

    t_ns: int
    lidar_last_ns: int | None
    imu_last_ns: int | None
    nav_healthy: bool
    autopilot_kind: str | None
    autopilot_mode: str | None
    armed: bool | None
    heartbeat_last_ns: int | None
    setpoint_enu_mps: np.ndarray | None = None
    yaw_rate_radps: float = 0.0
    nav_reason: str = ""
    # "on_ground", "in_air", "takeoff", "landing" (EXTENDED_SYS_STATE); None: not reported (the engagement does not
    # wait for it); "stale": reported, then no more (the engagement waits, as for the ground)
    landed_state: str | None = None
    # (mode, armed) of every autopilot heartbeat since the previous step, oldest first: several arrive between two
    # steps when the loop stalls or a switch is flicked and back, and the last one alone would hide the mode left
    heartbeats_seen: tuple[tuple[str, bool], ...] = ()
    # why the link to the autopilot is down, or was lost since the previous step (a tcp link closed by the other end
    # and reopened); None: it has not been
    link_lost: str | None = None

    def __post_init__(self) -> None:
        # The last gate before MAVLink: a NaN or mis-shaped setpoint was sent as it was, a float t_ns truncated, and
        # nav_healthy="no" (truthy) counted as healthy.
        for name in ("t_ns", "lidar_last_ns", "imu_last_ns", "heartbeat_last_ns"):
            v = getattr(self, name)
            if (v is not None or name == "t_ns") and (isinstance(v, bool) or not isinstance(v, int | np.integer)):
                raise RecordError(f"SupervisorInputs.{name} must be integer ns{'' if name == 't_ns' else ' or None'}, "
                                  f"got {type(v).__name__}")
        if not isinstance(self.nav_healthy, bool | np.bool_):
            raise RecordError(f"SupervisorInputs.nav_healthy: expected a bool, got {type(self.nav_healthy).__name__}")
        if self.armed is not None and not isinstance(self.armed, bool | np.bool_):
            raise RecordError(f"SupervisorInputs.armed: expected a bool or None, got {type(self.armed).__name__}")
        if self.setpoint_enu_mps is not None:
            sp = np.asarray(self.setpoint_enu_mps, dtype=np.float64)
            if sp.shape != (3,) or not np.all(np.isfinite(sp)):
                raise RecordError(f"SupervisorInputs.setpoint_enu_mps: expected 3 finite m/s or None, got {sp.tolist()}")
        if not isinstance(self.heartbeats_seen, tuple) or not all(
                isinstance(h, tuple) and len(h) == 2 and isinstance(h[0], str) and isinstance(h[1], bool | np.bool_)
                for h in self.heartbeats_seen):
            raise RecordError(f"SupervisorInputs.heartbeats_seen: expected a tuple of (mode, armed) pairs, got "
                              f"{self.heartbeats_seen!r}")
        if self.link_lost is not None and not isinstance(self.link_lost, str):
            raise RecordError(f"SupervisorInputs.link_lost: expected why (a str) or None, got "
                              f"{type(self.link_lost).__name__}")
        try:
            yaw_ok = np.isfinite(float(self.yaw_rate_radps))
        except (TypeError, ValueError):
            yaw_ok = False
        if not yaw_ok:
            raise RecordError(f"SupervisorInputs.yaw_rate_radps: expected a finite rad/s, got {self.yaw_rate_radps!r}")


@dataclass(frozen=True, slots=True)
class SupervisorDecision:
    """What to do now: ``action`` with the velocity to send (world ENU, m/s; zero for HOLD), a mode to request
    (or None), whether to request arming, the state and the reason for it; ``events`` are new log lines."""

    t_ns: int
    action: Action
    velocity_enu_mps: np.ndarray
    yaw_rate_radps: float
    request_mode: str | None
    request_arm: bool
    state: SupervisorState
    reason: str
    events: tuple[str, ...] = field(default_factory=tuple)


# landed states in which the supervisor does not ask for OFFBOARD/GUIDED, and how the reason says them
_NOT_IN_AIR = {"on_ground": "on the ground", "takeoff": "taking off", "landing": "landing",
               "stale": "landed state no longer reported"}


class Supervisor:
    """The authority and failsafe state machine; see the module docstring. Call :meth:`step` at the setpoint rate."""

    def __init__(self, cfg: SupervisorConfig | None = None) -> None:
        self.cfg = cfg or SupervisorConfig()
        self.state = SupervisorState.WAITING
        self.reason = "waiting for the autopilot heartbeat"
        self._t_last: int | None = None
        self._t_first: int | None = None
        self._t_state = 0
        self._t_mode_req: int | None = None
        self._t_engage_req: int | None = None
        self._mode_at_engage_req: str | None = None  # the mode the vehicle was in when OFFBOARD/GUIDED was first asked
        self._mode_requested: str | None = None
        self._hold_requested = False
        self._was_in_command = False
        self._arm_requested = False
        self._t_arm_req: int | None = None
        self._armed_seen = False  # armed while in OFFBOARD/GUIDED: a disarm after that ends commanding
        self._in_air_seen = False  # in the air while in OFFBOARD/GUIDED: a landing after that ends commanding
        self.ground: str | None = None  # ACTIVE, but the guidance setpoint kept from the vehicle on the ground
        self._link_loss_hold_until: int | None = None  # heartbeat lost while commanding: hold until then
        self.history: list[tuple[int, str, str]] = []  # (t_ns, state, reason)
        self.first_hold_ns: int | None = None
        self.stopped_ns: int | None = None

    def _go(self, t: int, state: SupervisorState, reason: str, events: list[str]) -> None:
        if state != self.state or reason != self.reason:
            events.append(f"{self.state} -> {state}: {reason}")
            self.history.append((t, str(state), reason))
        if state != self.state:
            self._t_state = t
        self.state, self.reason = state, reason
        if state == SupervisorState.STOPPED and self.stopped_ns is None:
            self.stopped_ns = t

    def on_the_ground(self, x: SupervisorInputs) -> str | None:
        """``x.landed_state`` when it keeps the guidance setpoint from the vehicle ("on_ground" or "takeoff") while
        it has not yet been in the air in OFFBOARD/GUIDED: take-off is the pilot's (the exception, as for engaging:
        PX4 with ``allow_arm`` from the ground); None otherwise."""
        if self._in_air_seen or x.landed_state not in ("on_ground", "takeoff"):
            return None
        if self.cfg.allow_arm and x.autopilot_kind == "px4":
            return None  # its own lift-off in OFFBOARD too: silence there would drop OFFBOARD mid-climb
        return x.landed_state

    def _sensor_fault(self, x: SupervisorInputs) -> str:
        t, c = x.t_ns, self.cfg
        for name, last, lim in (("LIDAR", x.lidar_last_ns, c.lidar_timeout_s), ("IMU", x.imu_last_ns, c.imu_timeout_s)):
            if last is None:
                return f"{name} never seen"
            if t - last > lim * 1e9:
                return f"{name} silent for {(t - last) / 1e9:.2f} s (limit {lim:g} s)"
        if not x.nav_healthy:
            return "navigation unhealthy" + (f": {x.nav_reason}" if x.nav_reason else "")
        return ""

    def step(self, x: SupervisorInputs) -> SupervisorDecision:
        """Advance the state machine to ``x.t_ns`` and decide what to send."""
        t, c = int(x.t_ns), self.cfg
        if self._t_last is not None and t < self._t_last:
            raise SupervisorError(f"Supervisor.step: time went backwards ({t} ns < {self._t_last} ns)")
        if x.autopilot_kind is not None and x.autopilot_kind not in COMMAND_MODES:
            raise SupervisorError(f"Supervisor.step: unknown autopilot kind {x.autopilot_kind!r}")
        self._t_last = t
        if self._t_first is None:
            self._t_first = t
        events: list[str] = []
        request_mode: str | None = None
        request_arm = False
        kind = x.autopilot_kind
        in_command = kind is not None and x.autopilot_mode in COMMAND_MODES[kind]

        left_mode = None  # a mode other than OFFBOARD/GUIDED shown since the last step after having been in it
        disarm_seen = False
        if self.state != SupervisorState.STOPPED and self.state != SupervisorState.WAITING and kind is not None:
            for mode, armed in x.heartbeats_seen:
                if mode in COMMAND_MODES[kind]:
                    self._was_in_command = True  # (an OFFBOARD/GUIDED shown only between two steps counts too)
                    self._armed_seen = self._armed_seen or bool(armed)
                elif self._was_in_command and left_mode is None:
                    left_mode = mode
                if self._was_in_command and not armed and (self._armed_seen or not c.allow_arm):
                    disarm_seen = True
        if left_mode is None and self._was_in_command and not in_command:
            left_mode = x.autopilot_mode

        if self.state != SupervisorState.STOPPED and self.state != SupervisorState.WAITING:
            # the link: lost (even when reopened within the heartbeat timeout), or a heartbeat older than the limit,
            # ends commanding for good
            if x.link_lost is not None:
                self._go(t, SupervisorState.STOPPED, f"autopilot link {x.link_lost}: stopped commanding", events)
            elif x.heartbeat_last_ns is None or t - x.heartbeat_last_ns > c.heartbeat_timeout_s * 1e9:
                if self.state in (SupervisorState.ACTIVE, SupervisorState.FAILSAFE):
                    # the autopilot may still hear us (a link lost one way): hold, rather than leave it flying the
                    # last setpoint on until its own timeout
                    self._link_loss_hold_until = t + int(c.link_loss_hold_s * 1e9)
                age = math.inf if x.heartbeat_last_ns is None else (t - x.heartbeat_last_ns) / 1e9
                self._go(t, SupervisorState.STOPPED, f"autopilot heartbeat lost ({age:.2f} s > "
                         f"{c.heartbeat_timeout_s:g} s): stopped commanding", events)
            # pilot authority: out of OFFBOARD/GUIDED after having been in it
            elif left_mode is not None:
                back = f" (and back to {x.autopilot_mode})" if in_command else ""
                why = (f"hold mode {left_mode} engaged after failsafe" if self._hold_requested
                       and left_mode == self._mode_requested
                       else f"mode changed to {left_mode}{back} by the pilot or a ground station")
                self._go(t, SupervisorState.STOPPED, why + ": stopped commanding, not taking control back", events)
            elif self._was_in_command and (disarm_seen or x.armed is False and (self._armed_seen or not c.allow_arm)):
                self._go(t, SupervisorState.STOPPED, "vehicle disarmed: stopped commanding", events)
            elif self._t_arm_req is not None and not self._armed_seen and t - self._t_arm_req > c.arm_timeout_s * 1e9:
                self._go(t, SupervisorState.STOPPED, f"arming refused: not armed {c.arm_timeout_s:g} s after asking",
                         events)
            elif self._in_air_seen and x.landed_state == "on_ground":
                self._go(t, SupervisorState.STOPPED, "vehicle landed: stopped commanding", events)
        if in_command and x.armed is True:
            self._armed_seen = True
        if in_command and x.landed_state == "in_air":
            self._in_air_seen = True

        fault = self._sensor_fault(x)
        if self.state == SupervisorState.WAITING:
            if kind is not None and x.heartbeat_last_ns is not None and t - x.heartbeat_last_ns <= c.heartbeat_timeout_s * 1e9:
                if in_command:
                    # already in OFFBOARD/GUIDED (switched by the pilot): it hands us control
                    self._was_in_command = True
                    self._go(t, SupervisorState.ACTIVE, f"autopilot already in {x.autopilot_mode}", events)
                elif not c.engage:
                    self._go(t, SupervisorState.ENGAGING, f"waiting for the pilot to select {ENGAGE_MODE[kind]}", events)
                elif kind == "px4":
                    self._go(t, SupervisorState.PRESTREAM, "streaming setpoints before asking for OFFBOARD", events)
                else:
                    self._go(t, SupervisorState.ENGAGING, "asking for GUIDED", events)

        if self.state == SupervisorState.PRESTREAM:
            if in_command:
                self._was_in_command = True
                self._go(t, SupervisorState.ACTIVE, f"autopilot in {x.autopilot_mode}", events)
            elif t - self._t_state >= c.px4_prestream_s * 1e9:
                self._go(t, SupervisorState.ENGAGING, "asking for OFFBOARD", events)

        if self.state == SupervisorState.ENGAGING:
            # A mode someone else chose after our request and before OFFBOARD/GUIDED showed (between two steps): our
            # request reached the autopilot after the pilot's switch and took the vehicle from them
            overridden = None if not (c.engage and in_command and self._t_engage_req is not None) else next(
                (m for m, _ in x.heartbeats_seen if m not in COMMAND_MODES[kind] and m != self._mode_at_engage_req),
                None)
            if overridden is not None:
                self._go(t, SupervisorState.STOPPED, f"mode changed to {overridden} by the pilot or a ground station "
                         f"while asking for {ENGAGE_MODE[kind]} ({x.autopilot_mode} showed after it): stopped, not "
                         "commanding", events)
            elif in_command:
                self._was_in_command = True
                self._go(t, SupervisorState.ACTIVE, f"autopilot in {x.autopilot_mode}", events)
            elif c.engage:
                chosen = None if self._t_engage_req is None else next(
                    (m for m in [*(m for m, _ in x.heartbeats_seen), x.autopilot_mode]
                     if m != self._mode_at_engage_req), None)
                if chosen is not None:
                    # Someone else chose a mode after we asked (and before ours showed; also one only between two
                    # steps): the pilot's choice wins, a retry of ours must not take the vehicle from them.
                    self._go(t, SupervisorState.STOPPED, f"mode changed to {chosen} by the pilot or a ground station "
                             f"while asking for {ENGAGE_MODE[kind]}: stopped, not asking again", events)
                elif fault and t - self._t_first > c.startup_grace_s * 1e9:
                    self._go(t, SupervisorState.STOPPED, f"not engaging: {fault}", events)
                elif self._t_engage_req is not None and t - self._t_engage_req > c.engage_timeout_s * 1e9:
                    self._go(t, SupervisorState.STOPPED, f"{ENGAGE_MODE[kind]} refused: not in it "
                             f"{c.engage_timeout_s:g} s after asking (mode {x.autopilot_mode})", events)
                elif fault:  # within the start-up grace: say what is awaited, not "asking"
                    self._go(t, SupervisorState.ENGAGING, f"waiting for the sensors before asking for "
                             f"{ENGAGE_MODE[kind]}: {fault}", events)
                elif x.armed is not True and not c.allow_arm:
                    # taking a disarmed vehicle into OFFBOARD/GUIDED would only end in "disarmed: stopped"
                    self._go(t, SupervisorState.ENGAGING, f"vehicle disarmed: waiting for the pilot to arm before "
                             f"asking for {ENGAGE_MODE[kind]}", events)
                elif x.landed_state in _NOT_IN_AIR and not (
                        c.allow_arm and kind == "px4" and x.landed_state == "on_ground"):
                    # the companion does not take off: the pilot does (PX4 with allow_arm: OFFBOARD from the ground)
                    why = ("; ArduCopter does not take off on GUIDED velocity setpoints" if kind == "ardupilot"
                           and x.landed_state == "on_ground" else "")
                    self._go(t, SupervisorState.ENGAGING, f"vehicle {_NOT_IN_AIR[x.landed_state]}{why}: waiting for "
                             f"it to be in the air before asking for {ENGAGE_MODE[kind]}", events)
                elif not fault and (self._t_mode_req is None or t - self._t_mode_req >= c.engage_retry_s * 1e9):
                    # sensors and navigation are good: ask (and ask again every engage_retry_s)
                    self._go(t, SupervisorState.ENGAGING, f"asking for {ENGAGE_MODE[kind]}", events)
                    request_mode = ENGAGE_MODE[kind]
                    if self._t_engage_req is None:
                        self._t_engage_req = t
                        self._mode_at_engage_req = x.autopilot_mode

        if self.state == SupervisorState.ACTIVE and fault:
            self._go(t, SupervisorState.FAILSAFE, f"failsafe: {fault}", events)

        if self.state == SupervisorState.FAILSAFE:
            if t - self._t_state >= c.hold_before_mode_s * 1e9 and (
                self._t_mode_req is None or not self._hold_requested or t - self._t_mode_req >= c.mode_retry_s * 1e9
            ):
                request_mode = c.hold_mode(kind)
                self._hold_requested = True

        if (
            c.allow_arm and self.state == SupervisorState.ACTIVE and x.armed is False and not self._arm_requested
        ):
            request_arm = True
            self._arm_requested = True
            self._t_arm_req = t
            events.append("requesting arm (allow_arm set)")

        if request_mode is not None:
            self._t_mode_req = t
            self._mode_requested = request_mode
            events.append(f"requesting mode {request_mode}")

        zero = np.zeros(3)
        ground = self.ground = self.on_the_ground(x) if self.state == SupervisorState.ACTIVE else None
        if self.state == SupervisorState.ACTIVE:
            if x.armed is not True:  # never a velocity to a vehicle that is not armed (allow_arm: until it is)
                action, vel, yr, why = Action.HOLD, zero, 0.0, "vehicle not armed: hold"
            elif ground == "takeoff":
                # the autopilot's own take-off (a ground station's in GUIDED): a setpoint would end it where it is
                action, vel, yr, why = Action.NONE, zero, 0.0, ("vehicle taking off: nothing sent until it is in "
                                                                "the air (take-off is the pilot's)")
            elif ground == "on_ground":
                # in OFFBOARD/GUIDED on the ground (the pilot's switch, or so at start): PX4 would take off on the
                # guidance setpoint; zero velocity keeps its OFFBOARD stream
                action, vel, yr, why = Action.HOLD, zero, 0.0, ("vehicle on the ground: hold until it is in the air "
                                                                "(take-off is the pilot's)")
            elif x.setpoint_enu_mps is None:
                action, vel, yr, why = Action.HOLD, zero, 0.0, "no guidance setpoint: hold"
            else:
                action, vel, yr, why = Action.COMMAND, np.asarray(x.setpoint_enu_mps, float), float(x.yaw_rate_radps), self.reason
        elif self.state in (SupervisorState.PRESTREAM, SupervisorState.FAILSAFE) or (
            # PX4 accepts a pilot's OFFBOARD switch only with a stream running, so keep it running while waiting
            self.state == SupervisorState.ENGAGING and (c.engage or kind == "px4")
        ):
            action, vel, yr, why = Action.HOLD, zero, 0.0, self.reason
        elif (self.state == SupervisorState.STOPPED and self._link_loss_hold_until is not None
              and t <= self._link_loss_hold_until):
            action, vel, yr, why = Action.HOLD, zero, 0.0, self.reason + " (zero velocity for a while: link_loss_hold_s)"
        else:
            action, vel, yr, why = Action.NONE, zero, 0.0, self.reason
        if action == Action.HOLD and self.state == SupervisorState.FAILSAFE and self.first_hold_ns is None:
            self.first_hold_ns = t
        return SupervisorDecision(
            t_ns=t, action=action, velocity_enu_mps=vel, yaw_rate_radps=yr, request_mode=request_mode,
            request_arm=request_arm, state=self.state, reason=why, events=tuple(events),
        )
