"""The pure authority / failsafe state machine (saa_guidance.supervisor), stepped at 20 Hz in simulated time."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hw.errors import RecordError
from saa_guidance.supervisor import (
    Action,
    Supervisor,
    SupervisorConfig,
    SupervisorError,
    SupervisorInputs,
    SupervisorState,
)

MS = 1_000_000
V = np.array([1.0, 0.5, 0.0])


class World:
    """Sensors, navigation and an autopilot that grants the requested mode one step later."""

    def __init__(self, kind: str = "ardupilot", mode: str = "LOITER", armed: bool = True) -> None:
        self.t = 1_000 * MS
        self.kind, self.mode, self.armed = kind, mode, armed
        self.lidar = self.imu = self.hb = self.t
        self.nav_ok = True
        self.sensors_on = {"lidar": True, "imu": True, "hb": True}
        self.grant_modes = True
        self.landed: str | None = None  # EXTENDED_SYS_STATE's landed state (None: never reported)
        self.requests: list[tuple[int, str]] = []
        self._pending_mode: str | None = None

    def inputs(self, setpoint=V) -> SupervisorInputs:
        return SupervisorInputs(self.t, self.lidar, self.imu, self.nav_ok, self.kind, self.mode, self.armed, self.hb,
                                setpoint, 0.1 if setpoint is not None else 0.0, "" if self.nav_ok else "stale",
                                self.landed)

    def run(self, sup: Supervisor, seconds: float, dt_ms: int = 50) -> list:
        out = []
        for _ in range(int(round(seconds * 1000 / dt_ms))):
            self.t += dt_ms * MS
            if self._pending_mode is not None and self.grant_modes:
                self.mode, self._pending_mode = self._pending_mode, None
            for k, attr in (("lidar", "lidar"), ("imu", "imu"), ("hb", "hb")):
                if self.sensors_on[k]:
                    setattr(self, attr, self.t)
            d = sup.step(self.inputs())
            if d.request_mode is not None:
                self.requests.append((self.t, d.request_mode))
                self._pending_mode = d.request_mode
            out.append(d)
        return out


def active(kind: str = "ardupilot", **cfg) -> tuple[World, Supervisor]:
    w = World(kind, "LOITER" if kind == "ardupilot" else "POSCTL")
    sup = Supervisor(SupervisorConfig(**cfg))
    w.run(sup, 3.0)
    assert sup.state == SupervisorState.ACTIVE, sup.history
    return w, sup


def test_ardupilot_engages_guided_and_passes_guidance_through():
    w, sup = active()
    assert w.requests[0][1] == "GUIDED"
    d = w.run(sup, 0.5)[-1]
    assert d.action == Action.COMMAND
    np.testing.assert_allclose(d.velocity_enu_mps, V)
    assert d.yaw_rate_radps == pytest.approx(0.1)


def test_px4_streams_more_than_1s_before_asking_offboard():
    w = World("px4", "POSCTL")
    sup = Supervisor()
    ds = w.run(sup, 3.0)
    t_req = [t for t, m in w.requests if m == "OFFBOARD"][0]
    holds_before = [d for d in ds if d.t_ns < t_req and d.action == Action.HOLD]
    # zero-velocity setpoints streamed at 20 Hz for more than 1 s before the request
    assert (t_req - holds_before[0].t_ns) > 1.0e9 and len(holds_before) >= 20
    assert all(np.all(d.velocity_enu_mps == 0.0) for d in holds_before)
    assert sup.state == SupervisorState.ACTIVE and ds[-1].action == Action.COMMAND


@pytest.mark.parametrize("sensor,limit_s", [("lidar", 0.5), ("imu", 0.1)])
def test_silent_sensor_holds_then_requests_position_hold(sensor, limit_s):
    w, sup = active()
    w.sensors_on[sensor] = False
    t_silent = w.t
    ds = w.run(sup, 2.0)
    holds = [d for d in ds if d.action == Action.HOLD]
    assert holds, "no hold after the sensor went silent"
    first = holds[0]
    # detected on the first step past the limit (20 Hz steps), zero velocity commanded
    assert limit_s * 1e9 < first.t_ns - t_silent <= limit_s * 1e9 + 50 * MS
    assert np.all(first.velocity_enu_mps == 0.0) and first.yaw_rate_radps == 0.0
    assert f"{sensor.upper()} silent" in first.reason
    # then LOITER is asked for, after hold_before_mode_s, and once it shows the companion stops for good
    t_loiter = [t for t, m in w.requests if m == "LOITER"][0]
    assert t_loiter - first.t_ns == pytest.approx(0.3e9, abs=60 * MS)
    assert sup.state == SupervisorState.STOPPED
    assert ds[-1].action == Action.NONE and "hold mode LOITER engaged after failsafe" in sup.reason
    # sensors come back: nothing is taken back
    w.sensors_on[sensor] = True
    ds = w.run(sup, 3.0)
    assert all(d.action == Action.NONE for d in ds) and not any(m == "GUIDED" for t, m in w.requests if t > t_loiter)


def test_navigation_unhealthy_holds_and_px4_asks_auto_loiter():
    w, sup = active("px4")
    w.nav_ok = False
    ds = w.run(sup, 1.0)
    assert ds[0].action == Action.HOLD and "navigation unhealthy: stale" in ds[0].reason
    assert [m for _, m in w.requests][-1] == "AUTO.LOITER"
    assert sup.state == SupervisorState.STOPPED


def test_brake_and_posctl_can_be_the_hold_modes():
    w, sup = active(hold_mode_ardupilot="BRAKE")
    w.nav_ok = False
    w.run(sup, 1.0)
    assert w.requests[-1][1] == "BRAKE"
    w, sup = active("px4", hold_mode_px4="POSCTL")
    w.sensors_on["imu"] = False
    w.run(sup, 1.0)
    assert w.requests[-1][1] == "POSCTL"


def test_a_pilots_mode_during_a_failsafe_is_the_pilots_in_the_log():
    # before: once the hold mode had been asked for, any mode that showed was logged as "hold mode RTL engaged after
    # failsafe", so the session's record put the pilot's own switch down to the companion
    w, sup = active()
    w.grant_modes = False  # LOITER is not granted (yet) ...
    w.nav_ok = False
    w.run(sup, 0.5)
    assert [m for _, m in w.requests][-1] == "LOITER" and sup.state == SupervisorState.FAILSAFE
    w.mode = "RTL"  # ... and the pilot chooses RTL
    d = sup.step(w.inputs())
    assert d.action == Action.NONE and sup.reason == ("mode changed to RTL by the pilot or a ground station: stopped "
                                                      "commanding, not taking control back")


def test_hold_mode_request_is_repeated_until_it_shows():
    w, sup = active()
    w.grant_modes = False
    w.sensors_on["lidar"] = False
    ds = w.run(sup, 3.5)
    loiters = [t for t, m in w.requests if m == "LOITER"]
    assert len(loiters) >= 2 and np.diff(loiters).min() >= 1.0e9 - 1
    assert all(d.action == Action.HOLD for d in ds if d.t_ns > loiters[0])  # zero velocity until it takes over


def test_heartbeat_lost_stops_commanding_and_reports():
    w, sup = active()
    w.sensors_on["hb"] = False
    t_lost = w.t
    ds = w.run(sup, 3.0)
    stop = [d for d in ds if d.state == SupervisorState.STOPPED][0]
    assert 2.0e9 < stop.t_ns - t_lost <= 2.0e9 + 50 * MS
    assert "heartbeat lost" in stop.reason and any("heartbeat lost" in e for e in stop.events)
    # before: nothing was sent from the stop on, and an autopilot that still heard the companion (a link lost one
    # way) flew the last guidance setpoint on until its own timeout (ArduCopter GUID_TIMEOUT: 3 s). Now zero
    # velocity for link_loss_hold_s, never a mode request
    assert all(d.action == Action.COMMAND for d in ds if d.t_ns < stop.t_ns)
    after = [d for d in ds if d.t_ns >= stop.t_ns]
    held = [d for d in after if d.action == Action.HOLD]
    assert held and held[0] is stop and np.all(stop.velocity_enu_mps == 0.0) and stop.yaw_rate_radps == 0.0
    assert held[-1].t_ns - stop.t_ns == pytest.approx(0.5e9, abs=50 * MS)
    assert all(d.action == Action.NONE for d in after if d.t_ns > stop.t_ns + 0.5e9)
    assert not any(d.request_mode for d in after)
    w.sensors_on["hb"] = True  # the link comes back: still not commanding
    assert all(d.action == Action.NONE for d in w.run(sup, 2.0))
    # a heartbeat lost while not commanding (asking for GUIDED) stops with nothing more sent
    w = World()
    w.grant_modes = False
    sup = Supervisor()
    w.run(sup, 0.2)
    w.sensors_on["hb"] = False
    ds = w.run(sup, 3.0)
    assert sup.state == SupervisorState.STOPPED
    assert all(d.action == Action.NONE for d in ds if d.state == SupervisorState.STOPPED)


def test_a_lost_link_stops_commanding_even_when_back_within_the_heartbeat_timeout():
    # before: only the heartbeat's age was looked at, so a tcp link closed and reopened within 2 s went unnoticed
    w, sup = active()
    d = sup.step(replace(w.inputs(), link_lost="closed by the other end (reconnected)"))
    assert d.action == Action.NONE and sup.state == SupervisorState.STOPPED
    assert sup.reason == "autopilot link closed by the other end (reconnected): stopped commanding"
    assert all(d.action == Action.NONE for d in w.run(sup, 3.0)) and [m for _, m in w.requests] == ["GUIDED"]
    with pytest.raises(RecordError, match="SupervisorInputs.link_lost: expected why"):
        replace(w.inputs(), link_lost=True)


def test_pilot_mode_change_stops_at_once_and_never_takes_control_back():
    w, sup = active()
    w.mode = "LOITER"  # the pilot flips the switch
    d = sup.step(w.inputs())
    assert d.action == Action.NONE and d.state == SupervisorState.STOPPED
    assert "mode changed to LOITER by the pilot" in d.reason
    n_req = len(w.requests)
    # even when the pilot goes back to GUIDED, the companion waits for a new session
    w.mode = "GUIDED"
    ds = w.run(sup, 5.0)
    assert all(d.action == Action.NONE for d in ds)
    assert len(w.requests) == n_req


def test_a_mode_left_and_back_or_a_disarm_between_two_steps_still_stops():
    # before: the supervisor saw only the newest heartbeat; a switch to LOITER and back to GUIDED (or a disarm and
    # re-arm) whose heartbeats arrived between two of its steps (a loop stall, a switch flicked) went unseen and the
    # companion went on commanding, where the same switch seen at a step stops it for good
    w, sup = active()
    d = sup.step(replace(w.inputs(), heartbeats_seen=(("LOITER", True), ("GUIDED", True))))
    assert d.action == Action.NONE and sup.state == SupervisorState.STOPPED
    assert sup.reason == ("mode changed to LOITER (and back to GUIDED) by the pilot or a ground station: stopped "
                          "commanding, not taking control back")
    assert all(d.action == Action.NONE for d in w.run(sup, 2.0))
    w, sup = active()
    d = sup.step(replace(w.inputs(), heartbeats_seen=(("GUIDED", False), ("GUIDED", True))))
    assert d.action == Action.NONE and sup.reason == "vehicle disarmed: stopped commanding"
    # GUIDED granted and left again before a step saw it: the next request would take the vehicle back
    w = World()
    w.grant_modes = False
    sup = Supervisor()
    w.run(sup, 0.2)
    assert sup.state == SupervisorState.ENGAGING and [m for _, m in w.requests] == ["GUIDED"]
    d = sup.step(replace(w.inputs(), heartbeats_seen=(("GUIDED", True), ("LOITER", True))))
    assert d.action == Action.NONE and sup.state == SupervisorState.STOPPED
    assert "mode changed to LOITER by the pilot or a ground station" in sup.reason
    w.run(sup, 3.0)
    assert [m for _, m in w.requests] == ["GUIDED"]
    # heartbeats that only repeat OFFBOARD/GUIDED change nothing
    w, sup = active()
    assert sup.step(replace(w.inputs(), heartbeats_seen=(("GUIDED", True),) * 3)).action == Action.COMMAND
    with pytest.raises(RecordError, match=r"SupervisorInputs.heartbeats_seen: expected a tuple of \(mode, armed\)"):
        replace(w.inputs(), heartbeats_seen=[("GUIDED", True)])


def test_wait_for_pilot_mode_when_not_engaging():
    w = World("ardupilot", "LOITER")
    sup = Supervisor(SupervisorConfig(engage=False))
    ds = w.run(sup, 2.0)
    assert not w.requests and all(d.action == Action.NONE for d in ds)
    w.mode = "GUIDED"  # the pilot hands over
    d = w.run(sup, 0.1)[-1]
    assert sup.state == SupervisorState.ACTIVE and d.action == Action.COMMAND


def test_guided_refused_stops_after_timeout():
    w = World()
    w.grant_modes = False
    sup = Supervisor(SupervisorConfig(engage_timeout_s=2.0))
    w.run(sup, 3.0)
    assert sup.state == SupervisorState.STOPPED and "GUIDED refused" in sup.reason


def test_a_mode_chosen_while_guided_is_being_asked_for_wins():
    # before: GUIDED, denied (e.g. the EKF not ready yet), was asked for again every second for engage_timeout_s
    # after the pilot had switched to ALT_HOLD, so a later grant took the vehicle from the pilot
    w = World()
    w.grant_modes = False
    sup = Supervisor()
    w.run(sup, 0.2)
    assert [m for _, m in w.requests] == ["GUIDED"] and sup.state == SupervisorState.ENGAGING
    w.mode = "ALT_HOLD"  # the pilot flies it
    d = w.run(sup, 0.05)[-1]
    assert sup.state == SupervisorState.STOPPED and d.action == Action.NONE
    assert sup.reason == ("mode changed to ALT_HOLD by the pilot or a ground station while asking for GUIDED: "
                          "stopped, not asking again")
    w.grant_modes = True
    ds = w.run(sup, 6.0)
    assert [m for _, m in w.requests] == ["GUIDED"] and all(d.action == Action.NONE for d in ds)
    # the same when the pilot's mode shows only between two steps (and the vehicle is back in the first one)
    w = World()
    w.grant_modes = False
    sup = Supervisor()
    w.run(sup, 0.2)
    d = sup.step(replace(w.inputs(), heartbeats_seen=(("ALT_HOLD", True), ("LOITER", True))))
    assert sup.state == SupervisorState.STOPPED and sup.reason.startswith("mode changed to ALT_HOLD by the pilot")
    # a mode change before anything was asked (waiting for the pilot to arm) is no reason to stop
    w = World(armed=False)
    sup = Supervisor()
    w.run(sup, 1.0)
    w.mode, w.armed = "ALT_HOLD", True
    w.run(sup, 1.0)
    assert [m for _, m in w.requests] == ["GUIDED"] and sup.state == SupervisorState.ACTIVE


def test_never_arms_unless_allowed():
    w = World(armed=False)
    sup = Supervisor()
    ds = w.run(sup, 3.0)
    assert not any(d.request_arm for d in ds)
    w = World(armed=False)
    sup = Supervisor(SupervisorConfig(allow_arm=True))
    ds = w.run(sup, 3.0)
    assert sum(d.request_arm for d in ds) == 1


def test_disarm_while_active_stops():
    w, sup = active()
    w.armed = False
    assert sup.step(w.inputs()).action == Action.NONE and "disarmed" in sup.reason


def test_does_not_engage_with_a_faulty_sensor():
    w = World()
    w.sensors_on["lidar"] = False
    w.lidar = None
    sup = Supervisor(SupervisorConfig(startup_grace_s=1.0))
    w.run(sup, 2.0)
    assert not w.requests and sup.state == SupervisorState.STOPPED and "LIDAR never seen" in sup.reason


def test_bad_input():
    sup = Supervisor()
    w = World()
    sup.step(w.inputs())
    w.t -= 1
    with pytest.raises(SupervisorError, match="time went backwards"):
        sup.step(w.inputs())
    w.t += 10
    w.kind = "betaflight"
    with pytest.raises(SupervisorError, match="unknown autopilot kind 'betaflight'"):
        sup.step(w.inputs())
    with pytest.raises(ValueError, match="hold_before_mode_s must be shorter than heartbeat_timeout_s"):
        SupervisorConfig(hold_before_mode_s=3.0)


def test_allow_arm_holds_until_the_arm_shows_then_commands():
    # before: the tick after the arm request saw "disarmed" and stopped for good (the vehicle armed in GUIDED with
    # nothing commanding it), and the request tick sent a 1 m/s setpoint to the disarmed vehicle
    w = World(armed=False)
    sup = Supervisor(SupervisorConfig(allow_arm=True))
    ds = w.run(sup, 2.0)
    assert sup.state == SupervisorState.ACTIVE and sum(d.request_arm for d in ds) == 1
    assert all(d.action != Action.COMMAND for d in ds)  # nothing but zero velocity while disarmed
    assert all(not d.velocity_enu_mps.any() for d in ds)
    w.armed = True  # the arm shows in the heartbeat
    ds = w.run(sup, 0.5)
    assert sup.state == SupervisorState.ACTIVE and ds[-1].action == Action.COMMAND
    np.testing.assert_array_equal(ds[-1].velocity_enu_mps, V)
    w.armed = False  # a disarm after having been armed stops, as before
    assert sup.step(w.inputs()).action == Action.NONE and "disarmed" in sup.reason


def test_allow_arm_stops_when_the_arm_never_shows():
    w = World(armed=False)
    sup = Supervisor(SupervisorConfig(allow_arm=True, arm_timeout_s=2.0))
    ds = w.run(sup, 6.0)
    assert sup.state == SupervisorState.STOPPED and "arming refused" in sup.reason
    assert sum(d.request_arm for d in ds) == 1 and all(d.action != Action.COMMAND for d in ds)


def test_a_disarmed_vehicle_is_not_taken_into_guided_without_allow_arm():
    w = World(armed=False)
    sup = Supervisor()
    ds = w.run(sup, 3.0)
    assert w.requests == [] and sup.state == SupervisorState.ENGAGING and "waiting for the pilot to arm" in sup.reason
    assert all(d.action != Action.COMMAND for d in ds) and not any(d.request_arm for d in ds)
    w.armed = True  # the pilot arms: now GUIDED is asked for and granted
    w.run(sup, 1.0)
    assert [m for _, m in w.requests] == ["GUIDED"] and sup.state == SupervisorState.ACTIVE


def test_engaging_says_what_it_waits_for():
    w = World()
    w.sensors_on["lidar"] = False
    w.lidar = None
    sup = Supervisor()
    w.run(sup, 1.0)  # within the start-up grace: not asking, and saying why
    assert w.requests == [] and sup.reason == "waiting for the sensors before asking for GUIDED: LIDAR never seen"
    w.sensors_on["lidar"] = True
    w.run(sup, 0.1)
    assert [m for _, m in w.requests] == ["GUIDED"]


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_take_off_is_the_pilots_guided_is_asked_for_once_in_the_air(kind):
    # before: GUIDED was asked for as soon as the pilot armed on the ground, where ArduCopter ignores velocity
    # setpoints; the pilot then had to switch away to take off, which ends the session for good
    w = World(kind, "LOITER" if kind == "ardupilot" else "POSCTL")
    w.landed = "on_ground"
    sup = Supervisor()
    ds = w.run(sup, 4.0)
    assert w.requests == [] and sup.state == SupervisorState.ENGAGING
    mode = "GUIDED" if kind == "ardupilot" else "OFFBOARD"
    assert sup.reason == ("vehicle on the ground; ArduCopter does not take off on GUIDED velocity setpoints: waiting "
                          "for it to be in the air before asking for GUIDED" if kind == "ardupilot" else
                          "vehicle on the ground: waiting for it to be in the air before asking for OFFBOARD")
    assert all(d.action != Action.COMMAND and not d.velocity_enu_mps.any() for d in ds)
    w.landed = "takeoff"
    w.run(sup, 0.5)
    assert w.requests == [] and sup.reason.startswith("vehicle taking off: waiting")
    w.landed = "stale"  # it reported and stopped (hw.mavlink: older than landed_state_max_age_s): not known, wait
    w.run(sup, 0.5)
    assert w.requests == [] and sup.reason == ("vehicle landed state no longer reported: waiting for it to be in the "
                                               f"air before asking for {mode}")
    w.landed = "in_air"
    w.run(sup, 1.0)
    assert [m for _, m in w.requests] == [mode] and sup.state == SupervisorState.ACTIVE
    assert w.run(sup, 0.2)[-1].action == Action.COMMAND


def test_a_landing_under_command_stops_for_good():
    w = World()
    w.landed = "in_air"
    sup = Supervisor()
    w.run(sup, 2.0)
    assert sup.state == SupervisorState.ACTIVE
    w.landed = "landing"  # the mission descends: still commanding
    assert w.run(sup, 0.5)[-1].action == Action.COMMAND
    w.landed = "on_ground"
    d = w.run(sup, 0.1)[-1]
    assert sup.state == SupervisorState.STOPPED and sup.reason == "vehicle landed: stopped commanding"
    assert d.action == Action.NONE
    w.landed = "in_air"  # taking off again does not give control back
    w.run(sup, 2.0)
    assert sup.state == SupervisorState.STOPPED and [m for _, m in w.requests] == ["GUIDED"]


def test_px4_with_allow_arm_may_fly_from_the_ground_and_an_unknown_landed_state_does_not_wait():
    w = World("px4", "POSCTL", armed=False)
    w.landed = "on_ground"
    sup = Supervisor(SupervisorConfig(allow_arm=True))
    w.run(sup, 3.0)
    assert [m for _, m in w.requests] == ["OFFBOARD"] and sup.state == SupervisorState.ACTIVE
    w.armed = True
    assert w.run(sup, 0.2)[-1].action == Action.COMMAND  # on the ground, never in the air yet: not "landed"
    for landed in (None, "undefined"):  # an autopilot that does not say: engaged as before
        w = World()
        w.landed = landed
        sup = Supervisor()
        w.run(sup, 2.0)
        assert sup.state == SupervisorState.ACTIVE, landed


def test_supervisor_inputs_refuse_a_setpoint_it_must_not_send_and_stamps_or_flags_of_the_wrong_type():
    w = World()
    ok = w.inputs()
    # before: a NaN or two-component setpoint reached the COMMAND action as it was
    for bad in (np.array([np.nan, 0.0, 0.0]), np.array([1.0, 0.0])):
        with pytest.raises(RecordError, match=r"SupervisorInputs.setpoint_enu_mps: expected 3 finite m/s or None"):
            replace(ok, setpoint_enu_mps=bad)
    with pytest.raises(RecordError, match="SupervisorInputs.yaw_rate_radps: expected a finite rad/s, got nan"):
        replace(ok, yaw_rate_radps=float("nan"))
    with pytest.raises(RecordError, match="SupervisorInputs.t_ns must be integer ns, got float"):
        replace(ok, t_ns=1.5e9)  # before: int() truncated it
    with pytest.raises(RecordError, match="SupervisorInputs.heartbeat_last_ns must be integer ns or None, got float"):
        replace(ok, heartbeat_last_ns=1.0e9)
    with pytest.raises(RecordError, match="SupervisorInputs.nav_healthy: expected a bool, got str"):
        replace(ok, nav_healthy="no")  # before: truthy, so navigation counted as healthy
    with pytest.raises(RecordError, match="SupervisorInputs.armed: expected a bool or None, got int"):
        replace(ok, armed=1)
    assert replace(ok, setpoint_enu_mps=None, armed=None, heartbeat_last_ns=None).setpoint_enu_mps is None


@pytest.mark.parametrize("kind", ["ardupilot", "px4"])
def test_a_vehicle_switched_to_offboard_or_guided_on_the_ground_is_held_until_it_is_in_the_air(kind):
    # before: the pilot's OFFBOARD/GUIDED switch on the ground (or a start with the vehicle so) passed the guidance
    # setpoint through at once: PX4 took off on the mission's velocity without allow_arm, and an ArduCopter taking off
    # in GUIDED (a ground station's take-off) had its take-off replaced by the setpoint at whatever height it had
    mode = "GUIDED" if kind == "ardupilot" else "OFFBOARD"
    w = World(kind, "LOITER" if kind == "ardupilot" else "POSCTL")
    w.landed = "on_ground"
    sup = Supervisor(SupervisorConfig(engage=False))
    w.run(sup, 1.0)
    w.mode = mode  # the pilot's switch, on the ground
    ds = w.run(sup, 2.0)
    assert sup.state == SupervisorState.ACTIVE and all(d.action == Action.HOLD for d in ds)
    assert all(not d.velocity_enu_mps.any() and d.yaw_rate_radps == 0.0 for d in ds)
    assert sup.ground == "on_ground" and ds[-1].reason == ("vehicle on the ground: hold until it is in the air "
                                                           "(take-off is the pilot's)")
    w.landed = "takeoff"  # the autopilot's own take-off: not interrupted
    ds = w.run(sup, 1.0)
    assert all(d.action == Action.NONE for d in ds) and ds[-1].reason.startswith("vehicle taking off: nothing sent")
    w.landed = "in_air"
    d = w.run(sup, 0.1)[-1]
    assert d.action == Action.COMMAND and sup.ground is None
    np.testing.assert_array_equal(d.velocity_enu_mps, V)
    # the same when the vehicle is in OFFBOARD/GUIDED on the ground at start (a companion restarted)
    w = World(kind, mode)
    w.landed = "on_ground"
    sup = Supervisor()
    ds = w.run(sup, 1.0)
    assert sup.state == SupervisorState.ACTIVE and all(d.action in (Action.HOLD, Action.NONE) for d in ds)
    assert not any(d.velocity_enu_mps.any() for d in ds)
    # PX4 with allow_arm may fly its mission from the ground, as before
    w = World("px4", "OFFBOARD")
    w.landed = "on_ground"
    sup = Supervisor(SupervisorConfig(allow_arm=True))
    assert w.run(sup, 0.5)[-1].action == Action.COMMAND and sup.ground is None
    w.landed = "takeoff"  # ... and through its lift-off: nothing sent there would drop OFFBOARD mid-climb
    assert all(d.action == Action.COMMAND for d in w.run(sup, 0.5)) and sup.ground is None


def test_guided_granted_after_the_pilots_own_switch_is_not_taken():
    # before: GUIDED asked for, the pilot switched to ALT_HOLD, and our request reached the autopilot after that
    # switch: the heartbeats between two steps showed ALT_HOLD then GUIDED, and the supervisor took command
    w = World()
    w.grant_modes = False
    sup = Supervisor()
    w.run(sup, 0.2)
    assert [m for _, m in w.requests] == ["GUIDED"] and sup.state == SupervisorState.ENGAGING
    w.mode = "GUIDED"
    d = sup.step(replace(w.inputs(), t_ns=w.t + 50 * MS, heartbeats_seen=(("ALT_HOLD", True), ("GUIDED", True))))
    assert sup.state == SupervisorState.STOPPED and d.action == Action.NONE and d.request_mode is None
    assert sup.reason == ("mode changed to ALT_HOLD by the pilot or a ground station while asking for GUIDED (GUIDED "
                          "showed after it): stopped, not commanding")
    # GUIDED showing after heartbeats of the mode it was asked from is ours, as before
    w = World()
    w.grant_modes = False
    sup = Supervisor()
    w.run(sup, 0.2)
    w.mode = "GUIDED"
    d = sup.step(replace(w.inputs(), t_ns=w.t + 50 * MS, heartbeats_seen=(("LOITER", True), ("GUIDED", True))))
    assert sup.state == SupervisorState.ACTIVE
    # and a pilot's own GUIDED while the supervisor waits to ask (nothing asked yet) is handed over
    w = World(armed=False)
    sup = Supervisor()
    w.run(sup, 0.5)
    w.mode, w.armed = "GUIDED", True
    sup.step(replace(w.inputs(), t_ns=w.t + 50 * MS, heartbeats_seen=(("ALT_HOLD", True), ("GUIDED", True))))
    assert sup.state == SupervisorState.ACTIVE
