"""The whole live app against the autopilot simulator, end to end over loopback: a simulated hover streamed as VLP-16
UDP packets and VN-200 binary over a pty (eval.replay, its own process), the real drivers, the localizer, detector
and tracker in their worker processes, guidance, the supervisor and MAVLink to the simulator (its own process).

One app serves several sessions (``LiveApp.run`` starts each with a fresh supervisor), so the worker start-up is
paid once. The failsafe limits are the issue's (LIDAR 0.5 s, IMU 0.1 s) except where a shared, loaded test machine
can stall a process for a few hundred milliseconds: there the test widens the limit and still checks that the right
failsafe fires for the right cause; the exact limits are tested on the pure state machine
(tests/test_live_supervisor.py) and measured by ``saa bench live``.
"""

from __future__ import annotations

import math
import os
import re
import time

import numpy as np
import pytest
from autopilot_sim import SimProcess, free_udp_port

from eval.config import LiveConfig, SaaConfig
from eval.live import LiveApp
from eval.replay import StreamerProcess
from hw.lidar_udp import LidarUdpConfig
from hw.mavlink import MavlinkConfig
from hw.vn_serial import VnSerialConfig
from saa_guidance.frames import HeadingAlignment
from saa_guidance.supervisor import SupervisorConfig

pytestmark = pytest.mark.slow

# the localizer marks itself stale after 1 s without LIDAR: the LIDAR limit must stay below that to be the cause seen
LOADED_MACHINE = dict(imu_timeout_s=0.6, lidar_timeout_s=0.75, startup_grace_s=60.0)


def _config(mport: int, lport: int, pport: int, vn_device: str, camera=None, pipeline=None, guidance=None,
            external_nav=None, **sup) -> SaaConfig:
    return SaaConfig(
        live=LiveConfig(
            mavlink=MavlinkConfig(url=f"udpin:127.0.0.1:{mport}"),
            lidar=LidarUdpConfig(bind_address="127.0.0.1", data_port=lport, position_port=pport),
            vn200=VnSerialConfig(port=vn_device, baud=921600, ack_timeout_s=0.05),
            supervisor=SupervisorConfig(**{**LOADED_MACHINE, **sup}),
            pipeline={"nav_max_age_s": 2.0, **(pipeline or {})},
            camera=camera,
            external_nav=external_nav or {},
        ),
        guidance={"nav_timeout_s": 2.0, **(guidance or {})},
    )


class Rig:
    """Streamer + app + simulator, and one session at a time."""

    def __init__(self, kind: str, camera=None, pipeline=None, sim_yaw_rad: float = 0.0, guidance=None,
                 external_nav=None, **sup) -> None:
        self.mport, lport, pport = free_udp_port(), free_udp_port(), free_udp_port()
        self.stream = StreamerProcess({"static_hover_s": 300.0}, lidar_port=lport, position_port=pport).start()
        self.app = LiveApp(_config(self.mport, lport, pport, self.stream.vn_device, camera, pipeline, guidance,
                                   external_nav, **sup)).open()
        self.sim = SimProcess(kind, self.mport, yaw_rad=sim_yaw_rad).start()

    def close(self) -> None:
        for f in (self.app.close, self.sim.stop, self.stream.finish):
            try:
                f()
            except Exception:  # noqa: BLE001 - tear everything down even if one part failed
                pass

    def session(self, fault=None, active_s: float = 1.5, after_s: float = 3.0, timeout_s: float = 40.0):
        """Run until commanding for ``active_s``, call ``fault()``, run ``after_s`` more; return (report, marks)."""
        marks: dict = {}

        def tick(app, now):
            d = app.last_decision
            if "t0" not in marks:
                marks["t0"] = now
            if "active" not in marks and d is not None and str(d.state) == "active":
                marks["active"] = now
            if "active" in marks and "fault" not in marks and now - marks["active"] > active_s * 1e9:
                marks["fault"] = now
                if fault is not None:
                    marks["fault_info"] = fault()
            if "fault" in marks and now - marks["fault"] > after_s * 1e9:
                app.stop()
            if now - marks["t0"] > timeout_s * 1e9:
                app.stop()

        self.app.on_tick = tick
        self.app._stop = False
        # (sessions follow each other here: the vehicle is left as the session ends; the hand-over at the end is
        # test_a_session_that_ends_while_commanding_hands_the_vehicle_over_in_hold)
        rep = self.app.run(duration_s=timeout_s, hand_over=False)
        assert "active" in marks, f"never engaged: {rep.events}"
        return rep, marks

    def restore(self) -> None:
        """Sensors and link back, pilot back in LOITER, navigation healthy again (restarted if it does not
        recover within 10 s: its recovery from blackouts is the localizer's own business, tested there)."""
        for s in ("lidar", "imu", "lidar_returns"):
            self.stream.resume(s)
        self.sim.set_link(True)
        self.sim.set_landed(2)  # MAV_LANDED_STATE_IN_AIR
        self.sim.pilot_set_mode("LOITER")
        t_end = time.monotonic() + 10.0
        while time.monotonic() < t_end:
            self.app.pump(0.2)
            if self.app.nav_healthy_now():
                return
        self.app.reset_navigation()


def _inet_sockets(pids) -> set[tuple[str, str, int]]:
    """(protocol, local address, local port) of every TCP socket listening and every bound UDP socket that the
    processes ``pids`` hold, from /proc (Linux)."""
    inodes = set()
    for pid in pids:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue  # closed meanwhile
            if target.startswith("socket:["):
                inodes.add(int(target[8:-1]))
    out = set()
    for proto in ("udp", "udp6", "tcp", "tcp6"):
        with open(f"/proc/net/{proto}") as fh:
            next(fh)
            for line in fh:
                f = line.split()
                addr, port = f[1].rsplit(":", 1)
                if int(f[9]) in inodes and (proto.startswith("udp") or f[3] == "0A"):  # 0A: LISTEN
                    out.add((proto, addr, int(port, 16)))
    return out


@pytest.fixture(scope="module")
def rig():
    before = _inet_sockets([os.getpid()])  # whatever earlier tests left in this process
    r = Rig("arducopter")
    r.sockets_before = before
    yield r
    r.close()


@pytest.fixture(autouse=True)
def _restore_after_each(rig):
    """Put sensors, link and pilot back even when a test failed half-way, so that a rerun starts clean."""
    yield
    try:
        rig.restore()
    except Exception:  # noqa: BLE001 - best-effort teardown, as Rig.close
        pass


# These sessions run the whole live app against real-time streams; on a machine loaded by other jobs a process
# can stall long enough to trip a different failsafe first. A rerun tells a stall from a real fault: the
# assertions themselves are unchanged.
pytestmark = [pytest.mark.slow, pytest.mark.flaky(reruns=2, reruns_delay=2)]


def _holds_after(rep, t_ns):
    return [t for t in rep.setpoint_t_ns if t > t_ns]


def test_engages_guided_and_streams_setpoints(rig):
    rep, m = rig.session(active_s=2.0, after_s=0.0)
    q = rig.sim.query()
    assert rep.mode_requests[0][1] == "GUIDED" and q["mode"] == "GUIDED", rep.events
    t = np.array(rep.setpoint_t_ns)
    iv = np.diff(t[t >= m["active"]]) * 1e-9
    assert iv.size >= 20 and np.median(iv) < 0.06  # 20 Hz (>= 10 Hz needed)
    arrived = [s for s in q["setpoints"] if s[1] == "GUIDED"]
    assert len(arrived) >= 20
    assert rep.n_nav_states > 0 and rep.n_tracks_updates > 0
    assert any("autopilot ardupilot system 1 component 1" in e for _, e in rep.events)
    rig.restore()


def test_guided_waits_for_the_vehicle_in_the_air_and_the_mission_starts_there(rig):
    """Before: GUIDED was asked for with the vehicle on the ground (ArduCopter ignores velocity setpoints there), and
    the mission was anchored at the session's first navigation state and its clock ran from then on."""
    rig.sim.set_landed(1)  # MAV_LANDED_STATE_ON_GROUND
    t_end = time.monotonic() + 5.0
    while rig.app.link.landed_state != "on_ground" and time.monotonic() < t_end:  # it reports at 1 Hz
        rig.app.pump(0.1)
    assert rig.app.link.landed_state == "on_ground"
    marks: dict = {}

    def tick(app, now):
        marks.setdefault("t0", now)
        if "air" not in marks and now - marks["t0"] > 4e9:
            marks["air"] = int(rig.sim.set_landed(2) * 1e9)  # the pilot has taken off
        d = app.last_decision
        if "active" not in marks and d is not None and str(d.state) == "active":
            marks["active"] = now
        if ("active" in marks and now - marks["active"] > 1.5e9) or now - marks["t0"] > 40e9:
            app.stop()

    rig.app.on_tick = tick
    rig.app._stop = False
    rep = rig.app.run(duration_s=40.0, hand_over=False)
    assert "active" in marks, rep.events
    guided = [t for t, m in rep.mode_requests if m == "GUIDED"]
    assert guided and guided[0] > marks["air"], (guided, marks)
    assert any(r == "vehicle on the ground; ArduCopter does not take off on GUIDED velocity setpoints: waiting for "
               "it to be in the air before asking for GUIDED" for _, _, r in rep.supervisor_history)
    starts = [t for t, e in rep.events if e.startswith("mission started at the position where the companion took")]
    assert len(starts) == 1 and starts[0] >= marks["active"]
    rig.restore()


def test_a_session_that_ends_while_commanding_hands_the_vehicle_over_in_hold(rig):
    """Before: a session that ended while commanding (saa live --duration, stop()) left the last setpoint standing:
    ArduCopter flew it on for GUID_TIMEOUT (3 s) and then hovered in GUIDED with nobody commanding. Now zero
    velocity goes out and LOITER is asked for."""
    marks: dict = {}

    def tick(app, now):
        marks.setdefault("t0", now)
        d = app.last_decision
        if "active" not in marks and d is not None and str(d.state) == "active":
            marks["active"] = now
        if ("active" in marks and now - marks["active"] > 1.5e9) or now - marks["t0"] > 40e9:
            app.stop()

    rig.app.on_tick = tick
    rep = rig.app.run(duration_s=40.0)
    assert "active" in marks, rep.events
    assert [e for _, e in rep.events if e.startswith("session ended")] == [
        "session ended while commanding (stopped): zero velocity sent, LOITER asked for; stopped commanding"]
    assert rep.mode_requests[-1][1] == "LOITER"
    t_end = time.monotonic() + 3.0
    while time.monotonic() < t_end and rig.sim.query()["mode"] != "LOITER":
        time.sleep(0.05)
    assert rig.sim.query()["mode"] == "LOITER"
    rig.restore()


def test_pilot_mode_change_stops_commanding_for_good(rig):
    rep, m = rig.session(fault=lambda: rig.sim.pilot_set_mode("LOITER"), after_s=3.0)
    t_switch = int(m["fault_info"] * 1e9)
    seen = [t for t, s, r in rep.supervisor_history if s == "stopped"]
    assert seen and "mode changed to LOITER by the pilot" in [r for _, s, r in rep.supervisor_history][-1]
    # nothing sent once the companion saw the change; it saw it within one heartbeat period (5 Hz requested)
    assert _holds_after(rep, seen[0]) == []
    assert seen[0] - t_switch < 0.6e9
    # the autopilot received at most the few sent before the heartbeat told (and ignored them in LOITER)
    q = rig.sim.query()
    late = [s for s in q["setpoints"] if s[0] + q["t0_monotonic"] > m["fault_info"]]
    assert len(late) <= 12 and all(mode == "LOITER" for _, mode in late)
    assert not any(mode == "GUIDED" for _, mode in rep.mode_requests if _ > t_switch)
    rig.restore()


def test_heartbeat_loss_stops_commanding_and_reports(rig):
    rep, m = rig.session(fault=lambda: rig.sim.set_link(False), after_s=3.5)
    t_cut = int(m["fault_info"] * 1e9)
    stops = [(t, r) for t, s, r in rep.supervisor_history if s == "stopped"]
    assert stops and "heartbeat lost" in stops[0][1]
    # 2 s after the last heartbeat, which left up to one 5 Hz period before the cut
    assert 1.75e9 <= stops[0][0] - t_cut <= 2.6e9
    # zero velocity for link_loss_hold_s (0.5 s) from the stop (an autopilot that still hears the companion holds
    # rather than fly the last setpoint on for GUID_TIMEOUT), then nothing
    held = _holds_after(rep, stops[0][0] - 1)
    assert held and max(held) - stops[0][0] <= 0.55e9
    assert any("heartbeat lost" in e for _, e in rep.events)
    # ArduCopter then stops by itself GUID_TIMEOUT (3 s) after that zero velocity, still in GUIDED
    rig.sim.set_link(True)
    rig.app.pump(max(0.5, 3.3 - (rig.app.clock_ns() - max(held)) * 1e-9))
    q = rig.sim.query()
    assert q["mode"] == "GUIDED" and not q["following"]
    rig.restore()


def test_lidar_silence_holds_then_asks_for_loiter(rig):
    rep, m = rig.session(fault=lambda: rig.stream.pause("lidar"), after_s=3.0)
    fs = [(t, r) for t, s, r in rep.supervisor_history if s == "failsafe"]
    assert fs and "LIDAR silent" in fs[0][1]
    assert rep.first_hold_ns is not None and rep.first_hold_ns >= fs[0][0]
    loiter = [t for t, mode in rep.mode_requests if mode == "LOITER"]
    assert loiter and loiter[0] - rep.first_hold_ns == pytest.approx(0.3e9, abs=0.15e9)
    assert rig.sim.query()["mode"] == "LOITER"
    assert rep.stopped_ns is not None and _holds_after(rep, rep.stopped_ns) == []
    rig.restore()


def test_navigation_unhealthy_holds_then_asks_for_loiter(rig):
    # the LIDAR keeps sending but sees nothing (blinded): sensor alive, navigation goes stale
    rep, m = rig.session(fault=lambda: rig.stream.pause("lidar_returns"), after_s=4.0)
    fs = [(t, r) for t, s, r in rep.supervisor_history if s == "failsafe"]
    assert fs and "navigation unhealthy" in fs[0][1], rep.supervisor_history
    assert [mode for _, mode in rep.mode_requests][-1] == "LOITER"
    assert rig.sim.query()["mode"] == "LOITER"
    rig.restore()


def test_imu_silence_holds_then_asks_for_loiter(rig):
    rep, m = rig.session(fault=lambda: rig.stream.pause("imu"), after_s=3.0)
    fs = [(t, r) for t, s, r in rep.supervisor_history if s == "failsafe"]
    assert fs and "IMU silent" in fs[0][1]
    assert rig.sim.query()["mode"] == "LOITER"
    assert rep.counters["vn200"]["rate_hz"] > 150  # it was a 200 Hz stream before
    rig.restore()


def _session_over_a_reboot(rig, in_session: bool):
    """A session in which the simulator reboots (1 s after commanding starts), or one started right after it
    rebooted; on until ATTITUDE has been back for 1.5 s. Returns (report, marks: reboot, back = the first ATTITUDE
    of the new boot, ns)."""
    link = rig.app.link
    marks: dict = {}
    if not in_session:
        marks["reboot"] = int(rig.sim.reboot() * 1e9)

    def tick(app, now):
        marks.setdefault("t0", now)
        d = app.last_decision
        if "active" not in marks and d is not None and str(d.state) == "active":
            marks["active"] = now
        if in_session and "reboot" not in marks and "active" in marks and now - marks["active"] > 1e9:
            marks["reboot"] = int(rig.sim.reboot() * 1e9)
        att = link.attitude
        if "reboot" in marks and "back" not in marks and att is not None and att.t_ns > marks["reboot"] + 100_000_000:
            marks["back"], marks["back_time_boot_ms"] = att.t_ns, att.time_boot_ms
        if ("back" in marks and now - marks["back"] > 1.5e9) or now - marks["t0"] > 40e9:
            app.stop()

    rig.app.on_tick = tick
    rig.app._stop = False
    rep = rig.app.run(duration_s=40.0, hand_over=False)
    return rep, marks


def test_telemetry_comes_back_after_the_autopilot_reboots_in_a_session_and_between_two(rig):
    """Before: the streams were asked for once, when the app first met the autopilot; a rebooted ArduCopter forgets
    SET_MESSAGE_INTERVAL, so ATTITUDE (the heading alignment's input), LOCAL_POSITION_NED and EXTENDED_SYS_STATE
    stopped for good, in that session and in every later one on the link, while its heartbeats went on. Now the
    link asks again (2 s of silence while heartbeats arrive), and the session's first time is an event."""
    for in_session in (True, False):
        rep, m = _session_over_a_reboot(rig, in_session)
        assert "back" in m, (in_session, m, rep.events)
        # asked again after 2 s of silence, answered at once; the stamps are the new boot's
        assert m["back"] - m["reboot"] < 3.5e9 and m["back_time_boot_ms"] < 3500, (in_session, m)
        asked = [e for _, e in rep.events if e.startswith("autopilot telemetry asked for again")]
        assert len(asked) == 1 and re.fullmatch(
            r"autopilot telemetry asked for again \(MAV_CMD_SET_MESSAGE_INTERVAL\): [A-Z_]+ (\(and [A-Z_, ]+\) )?"
            r"silent for \d\.\d s while the autopilot's heartbeats arrive; later ones are counted", asked[0]), asked
        assert rep.counters["stream_rerequests"] >= 1
        assert rig.app.link.landed_state == "in_air"  # EXTENDED_SYS_STATE is back too
        rig.restore()


def test_a_second_vehicle_with_the_autopilots_ids_is_an_event_and_gets_nothing(rig):
    """Before: the listening link answered every address that sent to it, so a second vehicle with system 1
    component 1 on the network flew the session's setpoints too (its mode mixed into ours)."""
    twin = SimProcess("arducopter", rig.mport, start_mode="STABILIZE").start()
    try:
        rep, m = rig.session(active_s=2.0, after_s=0.0)
        qt, q = twin.query(), rig.sim.query()
    finally:
        twin.stop()
    assert q["mode"] == "GUIDED" and len([s for s in q["setpoints"] if s[1] == "GUIDED"]) >= 20, rep.events
    assert qt["setpoints"] == [] and qt["commands"] == [] and qt["mode"] == "STABILIZE"
    told = [e for _, e in rep.events if e.startswith("another vehicle with system 1 component 1 sends from 127.0.0.1:")]
    assert len(told) == 1 and told[0].endswith(
        ": ignored, nothing is sent to it (give each vehicle its own SYSID_THISMAV / MAV_SYS_ID)"), rep.events
    assert rep.counters["mavlink_twin_datagrams"] > 0
    rig.restore()


def test_no_network_listener_but_the_configured_ones(rig):
    lc = rig.app.cfg.live
    pids = [os.getpid()] + [w.proc.pid for w in (rig.app.nav_worker, rig.app.perc_worker) if w is not None]
    mav_port = int(lc.mavlink.url.rsplit(":", 1)[1])
    lo = "0100007F"  # 127.0.0.1 as /proc/net writes it
    # the app runs in this test process: every inet socket it and its workers hold is one of the configured three
    assert _inet_sockets(pids) - rig.sockets_before == {("udp", lo, lc.lidar.data_port), ("udp", lo, lc.lidar.position_port),
                                   ("udp", lo, mav_port)}


def test_px4_offboard_after_a_setpoint_stream(rig):
    # the same app, now linked to a PX4 (a new session on a new link)
    port = free_udp_port()
    px4 = SimProcess("px4", port).start()
    rig.sim.stop()
    rig.sim = px4
    rig.app.reconnect(MavlinkConfig(url=f"udpin:127.0.0.1:{port}"))
    rep, m = rig.session(fault=lambda: px4.pilot_set_mode("POSCTL"), active_s=1.0, after_s=1.5)
    req = [t for t, mode in rep.mode_requests if mode == "OFFBOARD"]
    pre = [t for t in rep.setpoint_t_ns if t < req[0]]
    # zero-velocity setpoints for more than a second before asking, and PX4 accepted at the first request
    assert req and req[0] - pre[0] > 1.0e9 and len(pre) >= 20 and len(req) == 1
    assert any("autopilot px4" in e for _, e in rep.events)
    stops = [r_ for _, s, r_ in rep.supervisor_history if s == "stopped"]
    assert stops and "mode changed to POSCTL" in stops[0]
    assert px4.query()["mode"] == "POSCTL"


def test_setpoints_and_the_mission_are_turned_into_the_autopilots_frame():
    """The localizer's world x axis is the body's heading at its start; the autopilot's local frame is north-aligned
    (here the vehicle heads 60 deg from east in it). Before: world-frame setpoints were sent as if their x axis were
    east, so every manoeuvre flew turned by that difference; now the offset is measured from ATTITUDE, setpoints
    are turned by it, and mission offsets (east, north, up) are turned into the world frame."""
    # no yaw-rate commands: the replayed hover cannot turn with the simulated vehicle (open loop), so the two
    # headings would drift apart and the offset rightly be refused
    r = Rig("arducopter", pipeline={"mission_waypoints_m": [[10.0, 0.0, 0.0]]}, sim_yaw_rad=math.radians(60.0),
            guidance={"follower": {"min_speed_for_heading_mps": 100.0}})
    try:
        rep, m = r.session(active_s=2.5, after_s=0.0)
        off, why = r.app.alignment.offset(r.app.clock_ns())
        assert why == "" and math.degrees(off) == pytest.approx(60.0, abs=2.0)  # the replayed hover keeps yaw 0
        mission_end = r.app.guidance.mission.sample(1e6)[0] - r.app.nav_origin
        # (the offset as measured at the hand-over; it has moved by a few hundredths of a degree since)
        np.testing.assert_allclose(mission_end, HeadingAlignment.rotate([10.0, 0.0, 0.0], -off), atol=0.02)
        v_world = r.app.last_guidance.velocity_enu_mps  # towards the waypoint: -60 deg in the world frame
        assert math.degrees(math.atan2(v_world[1], v_world[0])) == pytest.approx(-60.0, abs=5.0)
        v_ap = r.sim.query()["velocity_enu_mps"]  # what the autopilot flies: east
        assert np.hypot(v_ap[0], v_ap[1]) > 0.5 and math.degrees(math.atan2(v_ap[1], v_ap[0])) == pytest.approx(
            0.0, abs=5.0)
    finally:
        r.close()


def test_the_localizer_feeds_the_autopilot_as_external_navigation():
    """live.external_nav: the localizer's healthy states reach the autopilot as ODOMETRY (LOCAL_FRD pose, BODY_FRD
    velocity) at the configured rate, so that its EKF can hold position without GPS."""
    r = Rig("arducopter", external_nav={"enabled": True, "rate_hz": 10.0})
    try:
        rep, m = r.session(active_s=2.5, after_s=0.0)
        q = r.sim.query()
        odo = q["odometry"]
        assert len(odo) >= 20 and q["odometry_refused"] == 0
        t = np.array([o[0] for o in odo])
        assert 7.0 <= (len(t) - 1) / (t[-1] - t[0]) <= 11.0  # 10 Hz, on a loaded machine
        last = odo[-1][1]
        p = r.app.nav_latest.position_m  # the hover barely moves: the last one sent is within centimetres
        assert (last["x"], last["y"], last["z"]) == pytest.approx((p[0], -p[1], -p[2]), abs=0.1)
        assert last["estimator_type"] == 7 and last["quality"] in (50, 100) and last["reset_counter"] == 0
        d = np.asarray(rep.odometry_delay_ns) * 1e-9
        assert d.size == r.app.link.n_odometry and 0.0 <= np.median(d) < 1.0
        # a fresh localizer: a new world frame, so the heading is measured again and the estimate's reset counted
        pairs = r.app.alignment.n_pairs
        r.app.reset_navigation()
        assert r.app.alignment.n_pairs == 0 and pairs > 0
        t_end = time.monotonic() + 20.0
        while time.monotonic() < t_end and not any(o[1]["reset_counter"] == 1 for o in r.sim.query()["odometry"]):
            r.app.pump(0.5)
        assert any(o[1]["reset_counter"] == 1 for o in r.sim.query()["odometry"])
    finally:
        r.close()


def test_camera_frames_reach_the_perception_worker_with_their_poses(tmp_path):
    """Live camera confirmation end to end: a 720p camera (a video file through OpenCV, 10 fps, handed over at 5 Hz)
    beside the streamed hover; its frames go to the perception worker, which uses them (none refused, none of the
    wrong size), and the session's report counts them."""
    import cv2

    video = tmp_path / "camera.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (1280, 720))
    img = np.tile(np.linspace(40, 200, 1280, dtype=np.uint8)[None, :, None], (720, 1, 3))
    for _ in range(400):
        w.write(img)
    w.release()
    r = Rig("arducopter", camera={"device": str(video), "rate_hz": 5.0})
    try:
        assert "camera_confirm" in r.app.report.parts
        rep, _ = r.session(active_s=3.0, after_s=0.0)
        c, skipped = rep.camera_counts, rep.camera_frames_skipped
        assert skipped["size"] == 0 and c.get("frame_errors", 0) == 0, (c, skipped, rep.events)
        assert c.get("frames", 0) >= 5, (c, skipped)
        assert c["judged"] >= c["confirmed"] >= 0
    finally:
        r.close()


def test_a_worker_that_dies_while_commanding_leaves_the_vehicle_holding():
    """Before: a perception worker that died (or any error out of the loop: the VN-200 unplugged, the recording's
    disk full) ended the session at once with the last setpoint standing, so ArduCopter flew it on for GUID_TIMEOUT
    (3 s) with nothing sensing for it, then hovered in GUIDED. Now zero velocity goes out and LOITER is asked for
    before the error ends the session."""
    from eval.live import LiveError

    r = Rig("arducopter", pipeline={"mission_waypoints_m": [[20.0, 0.0, 0.0]]},
            guidance={"follower": {"min_speed_for_heading_mps": 100.0}})
    marks: dict = {}

    def tick(app, now):
        marks.setdefault("t0", now)
        d = app.last_decision
        if "active" not in marks and d is not None and str(d.state) == "active":
            marks["active"] = now
        g = app.last_guidance
        if "active" in marks and "kill" not in marks and g is not None and np.linalg.norm(g.velocity_enu_mps) > 0.5:
            marks["speed"] = float(np.linalg.norm(g.velocity_enu_mps))  # flying the mission: killed now
            marks["kill"] = now
            app.perc_worker.proc.kill()  # our own child, by handle
        if now - marks["t0"] > 40e9:
            app.stop()

    try:
        r.app.on_tick = tick
        with pytest.raises(LiveError, match="perception worker died"):
            r.app.run(duration_s=40.0)
        assert "kill" in marks and marks["speed"] > 0.5, marks  # it was flying the mission
        ev = [e for _, e in r.app.report.events if e.startswith("session ended while commanding")]
        assert ev == ["session ended while commanding (LiveError: perception worker died (exit code -9)): zero "
                      "velocity sent, LOITER asked for; stopped commanding"], r.app.report.events
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and r.sim.query()["mode"] != "LOITER":
            time.sleep(0.05)
        q = r.sim.query()
        assert q["mode"] == "LOITER" and not q["following"], q["mode"]
    finally:
        r.close()


def test_a_tcp_link_lost_and_back_within_the_heartbeat_timeout_stops_commanding():
    """The autopilot's TCP server (mavlink-router, a telemetry bridge) closes the link and is back before the
    heartbeat timeout, the vehicle still in GUIDED. Before: the link reopened quietly and the supervisor, whose only
    link check was the heartbeat's age, went on commanding, where README says commanding stays stopped. Now the
    loss itself stops it for good. (The heartbeat timeout is widened here so that the gap cannot decide.)"""
    from autopilot_sim import free_tcp_port

    r = Rig("arducopter", heartbeat_timeout_s=8.0)
    tport = free_tcp_port()
    sims = [SimProcess("arducopter", 0, url=f"tcpin:127.0.0.1:{tport}").start()]
    try:
        r.sim.stop()
        time.sleep(1.0)  # listening before the companion connects
        r.app.reconnect(MavlinkConfig(url=f"tcp:127.0.0.1:{tport}"))

        def fault():
            sims[0].stop()  # the link closes; the same vehicle is back a moment later, still in GUIDED
            sims.append(SimProcess("arducopter", 0, url=f"tcpin:127.0.0.1:{tport}", start_mode="GUIDED").start())
            return time.monotonic()

        marks: dict = {}

        def tick(app, now):  # as Rig.session, but on until the link has been back for 2.5 s (a new simulator
            marks.setdefault("t0", now)  # process can take seconds to start on a loaded machine)
            d = app.last_decision
            if "active" not in marks and d is not None and str(d.state) == "active":
                marks["active"] = now
            if "active" in marks and "cut" not in marks and now - marks["active"] > 1.5e9:
                marks["cut"] = int(fault() * 1e9)
            if "cut" in marks and "back" not in marks and app.link.n_lost and app.link.lost is None:
                marks["back"] = now
            if ("back" in marks and now - marks["back"] > 2.5e9) or now - marks["t0"] > 60e9:
                app.stop()

        r.app.on_tick = tick
        rep = r.app.run(duration_s=60.0)
        assert "back" in marks, (marks, rep.events)
        t_cut = marks["cut"]
        stops = [(t, why) for t, s, why in rep.supervisor_history if s == "stopped"]
        assert stops and stops[0][1] in ("autopilot link closed by the other end: stopped commanding",
                                         "autopilot link reset by the other end: stopped commanding"), stops
        assert stops[0][0] - t_cut < 1.0e9 and _holds_after(rep, stops[0][0]) == []
        q = sims[-1].query()
        assert q["mode"] == "GUIDED" and q["setpoints"] == []  # the vehicle back on the link got nothing
    finally:
        for s in sims:
            s.stop()
        r.close()
