"""hw.mavlink: conversions, mode tables, real traffic (.tlog) through the reader, and the live link against the
autopilot simulator over UDP loopback."""

from __future__ import annotations

import math
import os
import re
import time
import tty

import numpy as np
import pytest
from autopilot_sim import AutopilotSim, free_tcp_port, free_udp_port
from conftest import data_file
from pymavlink import mavutil

from hw.errors import ConfigError
from hw.mavlink import (
    ARDUCOPTER_MODES,
    PX4_MODES,
    AttitudeTelemetry,
    GlobalPositionTelemetry,
    HeartbeatTelemetry,
    LocalPositionTelemetry,
    MavlinkConfig,
    MavlinkError,
    MavlinkLink,
    TelemetryDecoder,
    TlogReader,
    decode_mode,
    load_signing_key,
    mode_command_params,
    odometry_frd,
    read_tlog,
    velocity_enu_to_ned,
)

KEY_HEX = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff"


# ------------------------------------------------------------------------------------------------ pure helpers
def test_enu_to_ned_is_the_one_conversion():
    # east 1, north 2, up 3 -> north 2, east 1, down -3; counter-clockwise (left) yaw rate -> negative about down
    assert velocity_enu_to_ned([1.0, 2.0, 3.0], 0.5) == (2.0, 1.0, -3.0, -0.5)
    with pytest.raises(MavlinkError, match="setpoint is not finite"):
        velocity_enu_to_ned([math.nan, 0.0, 0.0], 0.0)


@pytest.mark.parametrize("mode", sorted(PX4_MODES))
def test_px4_mode_numbers_agree_with_pymavlink(mode):
    base, main, sub = mode_command_params("px4", mode)
    custom = (int(main) << 16) | (int(sub) << 24)
    assert decode_mode("px4", custom) == mode
    # pymavlink's own PX4 decoder names the same mode (its names drop the AUTO. prefix)
    theirs = mavutil.interpret_px4_mode(int(base), custom)
    assert theirs == mode.split(".")[-1] or (mode, theirs) in {("AUTO.MISSION", "MISSION"), ("AUTO.READY", "UNKNOWN"),
                                                             ("AUTO.PRECLAND", "UNKNOWN"), ("STABILIZED", "STABILIZED"),
                                                             ("AUTO.FOLLOW_TARGET", "FOLLOWME")}


def test_arducopter_mode_numbers_agree_with_pymavlink():
    for name, num in ARDUCOPTER_MODES.items():
        if num in mavutil.mode_mapping_acm:
            assert mavutil.mode_mapping_acm[num] == name
        assert decode_mode("ardupilot", num) == name
        assert mode_command_params("ardupilot", name) == (1.0, float(num), 0.0)
    assert decode_mode("ardupilot", 4, base_mode=0) == "Mode(base=0x00)"
    with pytest.raises(MavlinkError, match="unknown ArduCopter mode 'OFFBOARD'"):
        mode_command_params("ardupilot", "OFFBOARD")
    with pytest.raises(MavlinkError, match="unknown PX4 mode 'GUIDED'"):
        mode_command_params("px4", "GUIDED")


def test_signing_key_file(tmp_path):
    (tmp_path / "k.hex").write_text(KEY_HEX + "\n")
    assert load_signing_key(tmp_path / "k.hex") == bytes.fromhex(KEY_HEX)
    (tmp_path / "k.bin").write_bytes(bytes(range(32)))
    assert load_signing_key(tmp_path / "k.bin") == bytes(range(32))
    (tmp_path / "bad").write_text("abc")
    with pytest.raises(ConfigError, match="must be 64 hex digits or 32 raw bytes, got 3 bytes"):
        load_signing_key(tmp_path / "bad")
    with pytest.raises(FileNotFoundError, match="signing key file not found"):
        load_signing_key(tmp_path / "none")


def test_config_rejects_unknown_url():
    with pytest.raises(ValueError, match="unsupported MAVLink url 'http://x'"):
        MavlinkConfig(url="http://x")


# ------------------------------------------------------------------------------------------------ real traffic
def test_real_arducopter_flight_tlog(shared_data):
    path = data_file(shared_data, "mavlink/arducopter_flight.tlog")
    reader = TlogReader(path)
    recs = list(reader)
    hbs = [r for r in recs if isinstance(r, HeartbeatTelemetry)]
    att = [r for r in recs if isinstance(r, AttitudeTelemetry)]
    lp = [r for r in recs if isinstance(r, LocalPositionTelemetry)]
    gp = [r for r in recs if isinstance(r, GlobalPositionTelemetry)]
    # the quadrotor (system 1, component 1) is pinned; the ground station's heartbeats (255) and the 3DR radio
    # (51) are someone else's and are counted, not decoded
    assert len(hbs) == 1047 and {(h.sysid, h.compid, h.kind) for h in hbs} == {(1, 1, "ardupilot")}
    assert reader.decoder.ignored[(255, "HEARTBEAT")] == 1374
    assert reader.decoder.ignored[(51, "RADIO_STATUS")] == 1370
    assert len(att) == 2829 and len(lp) == 1161 and len(gp) == 2833
    # modes and arming as pymavlink's own decoder sees them, message for message
    peer = []
    for m in read_tlog(path, types=["HEARTBEAT"]):
        if m.src == (1, 1):
            peer.append((mavutil.mode_string_v10(m.msg), bool(m.msg.base_mode & 128)))
    assert [(h.mode, h.armed) for h in hbs] == peer
    modes = [h.mode for h in hbs]
    seq = [m for i, m in enumerate(modes) if i == 0 or m != modes[i - 1]]
    assert seq[:5] == ["STABILIZE", "LOITER", "AUTO", "LOITER", "STABILIZE"] and "RTL" in seq
    arms = sum(1 for a, b in zip(hbs, hbs[1:], strict=False) if b.armed and not a.armed)
    assert arms == 7
    # attitude in range, ENU yaw = 90 deg - NED yaw
    r = np.array([[a.roll_rad, a.pitch_rad, a.yaw_ned_rad] for a in att])
    assert np.all(np.abs(r[:, :2]) < math.radians(60)) and np.all(np.abs(r[:, 2]) <= math.pi + 1e-6)
    a = att[1000]
    assert math.cos(a.yaw_enu_rad) == pytest.approx(math.sin(a.yaw_ned_rad), abs=1e-9)
    assert math.sin(a.yaw_enu_rad) == pytest.approx(math.cos(a.yaw_ned_rad), abs=1e-9)
    # positions: the local frame's up (ENU z) follows the relative altitude of GLOBAL_POSITION_INT
    lat = np.array([g.lat_deg for g in gp if g.lat_deg != 0.0])
    assert -35.5 < np.median(lat) < -35.2 and lat.std() < 0.01  # the CMAC field near Canberra
    alt_gp = np.interp([p.t_ns for p in lp], [g.t_ns for g in gp], [g.relative_alt_m for g in gp])
    z = np.array([p.position_enu_m[2] for p in lp])
    assert z.max() > 5.0 and np.median(np.abs(z - alt_gp)) < 1.0


def test_reader_rejects_a_non_tlog(tmp_path):
    bad = tmp_path / "x.tlog"
    bad.write_bytes(b"abc")
    with pytest.raises(Exception, match="too short for a MAVLink tlog"):
        list(read_tlog(bad))
    with pytest.raises(FileNotFoundError, match="tlog not found"):
        TlogReader(tmp_path / "none.tlog")


def test_tlog_without_mavlink_messages_or_asked_types_is_an_error(tmp_path):
    from hw.errors import ReaderError
    from hw.recording import SkipCounter

    # before: each of these read as 0 messages without a word
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(ReaderError, match=r"empty file \(0 bytes\), not a MAVLink tlog"):
        list(read_tlog(empty))
    noise = tmp_path / "noise.tlog"
    noise.write_bytes(np.random.default_rng(3).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    with pytest.raises(ReaderError, match=r"noise\.tlog: no MAVLink messages found in 50000 bytes"):
        list(read_tlog(noise))
    # a type the log does not hold (a typo, or a type it never logged): the error lists the types it has
    log = _write_tlog(tmp_path / "x.tlog", [1.7e9 + 0.1 * k for k in range(10)])
    with pytest.raises(ReaderError, match=r"x\.tlog: message type\(s\) NOPE not in tlog; it has: HEARTBEAT$"):
        list(read_tlog(log, types=["HEARTBEAT", "NOPE"]))
    # damage is counted whatever types are asked for (it was hidden when a type was named)
    log = _write_tlog(tmp_path / "x.tlog", [1.7e9 + 0.1 * k for k in range(10)], junk_after=4)
    sk = SkipCounter()
    assert len(list(read_tlog(log, types=["HEARTBEAT"], skipped=sk))) == 10
    assert sk[("tlog", "bad checksum or framing")] >= 1


def _write_tlog(path, stamps_s, junk_after=None):
    """A tlog of heartbeats (system 1, component 1) at the given logger stamps (unix s); ``junk_after``: index of
    a message followed by bytes that frame nothing."""
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    for i, t in enumerate(stamps_s):
        hb = mav2.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3)
        out += int(round(t * 1e6)).to_bytes(8, "big") + hb.pack(m)
        if junk_after == i:
            out += int(round(t * 1e6)).to_bytes(8, "big") + b"\xfd\x09\x00\x00\x07\x01\x01\x00\x00\x00" + bytes(11)
    path.write_bytes(bytes(out))
    return path


def test_tlog_cut_short_inside_its_last_record_is_counted(tmp_path):
    # before: the bytes of a last record cut short were dropped with "nothing skipped" (pymavlink stops quietly)
    from hw.recording import SkipCounter

    log = _write_tlog(tmp_path / "x.tlog", [1.7e9 + 0.1 * k for k in range(10)])
    data = log.read_bytes()
    per = len(data) // 10
    for cut in (3, 8 + 5, per - 1):  # inside the stamp, the header, the checksum of the last record
        log.write_bytes(data[: len(data) - cut])
        sk = SkipCounter()
        assert len(list(read_tlog(log, skipped=sk))) == 9
        assert sk == {("tlog", f"truncated record at the end (byte {9 * per}, {per - cut} bytes)"): 1}, cut
    log.write_bytes(data)
    sk = SkipCounter()
    assert len(list(read_tlog(log, skipped=sk))) == 10 and not sk


def test_tlog_reader_counts_damage_and_keeps_its_stamps_in_order(tmp_path):
    from hw.errors import ReaderError
    from hw.recording import SkipCounter

    t0 = 1.7e9
    good = [t0 + 0.1 * k for k in range(40)]

    def read(stamps, **kw):
        sk = SkipCounter()
        got = [m.t_ns * 1e-9 - t0 for m in read_tlog(_write_tlog(tmp_path / "x.tlog", stamps, **kw), skipped=sk)]
        return np.round(got, 3), sk

    got, sk = read(good)
    assert len(got) == 40 and not sk
    # a damaged stamp (the 8 bytes carry no checksum): far ahead, a little ahead, behind, and the very first one
    for k, wrong in ((10, 1e6), (10, 3.0), (10, -3.0), (0, -2e4), (0, 4.0), (39, 60.0)):
        stamps = list(good)
        stamps[k] = good[k] + wrong
        got, sk = read(stamps)
        assert len(got) == 39 and np.all(np.diff(got) > 0), (k, wrong)
        assert sk == {("tlog", "logger stamps out of sequence"): 1}
        assert round(good[k] - t0, 3) not in got
    # a gap in the logging that the following stamps confirm is kept, and so is a stamp exactly repeated
    got, sk = read(good[:20] + [t + 30.0 for t in good[20:]])
    assert len(got) == 40 and not sk and got[20] - got[19] == pytest.approx(30.1)
    # a sparse stream (a type logged every 10 s, or one type read alone) is kept whole
    got, sk = read([t0 + 10.0 * k for k in range(8)])
    assert len(got) == 8 and not sk
    # bytes that frame no message are counted
    got, sk = read(good, junk_after=5)
    assert len(got) == 40 and sk[("tlog", "bad checksum or framing")] >= 1
    # a stamp days off followed by bad bytes: pymavlink alone then searches the rest of the file for a stamp near
    # the damaged one and yields nothing more; the reader keeps its reference sane and reads on to the end
    stamps = list(good)
    stamps[10] = good[10] + 1e6
    got, sk = read(stamps, junk_after=10)
    assert len(got) == 39 and got[-1] == pytest.approx(3.9) and sk[("tlog", "logger stamps out of sequence")] == 1
    # the logger's clock stepping back for good: one clear error naming the message
    with pytest.raises(ReaderError, match=r"logger clock steps back by 3\.\d{3} s at message 21 "):
        read(good[:20] + [t - 4.0 for t in good[20:]])


@pytest.mark.parametrize("stamp", [bytes(8), b"\xff" * 8])
@pytest.mark.parametrize("junk_after", [None, 0, 1])
def test_tlog_damaged_first_stamp_loses_only_the_first_message(tmp_path, stamp, junk_after):
    from hw.recording import SkipCounter

    t0 = 1.7e9
    path = _write_tlog(tmp_path / "x.tlog", [t0 + 0.1 * k for k in range(40)], junk_after=junk_after)
    data = bytearray(path.read_bytes())
    data[0:8] = stamp  # the first logger stamp overwritten (the 8 bytes carry no checksum)
    path.write_bytes(bytes(data))
    sk = SkipCounter()
    got = np.round([m.t_ns * 1e-9 - t0 for m in read_tlog(path, skipped=sk)], 3)
    # before: the damaged first stamp became the reference for finding a stamp after bad bytes, and the search for
    # one near it ran through the rest of the file (1 message read of 5499 in a real flight)
    assert len(got) == 39 and got[0] == pytest.approx(0.1) and got[-1] == pytest.approx(3.9), (got, sk)
    assert sk[("tlog", "logger stamps out of sequence")] == 1


@pytest.mark.parametrize("wrong", [1e6, -1e6, 60.0])
def test_tlog_damaged_second_stamp_does_not_take_the_first_message_along(tmp_path, wrong):
    from hw.recording import SkipCounter

    t0 = 1.7e9
    stamps = [t0 + 0.1 * k for k in range(40)]
    stamps[1] += wrong
    sk = SkipCounter()
    got = np.round([m.t_ns * 1e-9 - t0 for m in read_tlog(_write_tlog(tmp_path / "x.tlog", stamps), skipped=sk)], 3)
    # before: the first message was judged by the second one's stamp alone and dropped with it
    assert len(got) == 39 and got[0] == 0.0 and got[1] == pytest.approx(0.2)
    assert sk == {("tlog", "logger stamps out of sequence"): 1}


# ------------------------------------------------------------------------------------------- against the simulator
def _pump(link: MavlinkLink, seconds: float, fn=None) -> None:
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        link.tick()
        link.poll()
        if fn is not None:
            fn()
        time.sleep(0.02)


def _until(link: MavlinkLink, cond, timeout_s: float = 3.0, fn=None) -> bool:
    """Pump until ``cond()`` holds (True) or the timeout passes (False)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        link.tick()
        link.poll()
        if fn is not None:
            fn()
        if cond():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture()
def port():
    return free_udp_port()


def test_link_identifies_pins_and_requests_streams(port):
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}")) as link, AutopilotSim("arducopter", port) as sim:
        hb = link.wait_autopilot(5.0)
        assert (hb.sysid, hb.compid, hb.kind, hb.mode, hb.armed) == (1, 1, "ardupilot", "LOITER", True)
        _pump(link, 1.2)
        # ArduCopter sends no telemetry to a new link before SET_MESSAGE_INTERVAL
        assert link.local_position is None and link.attitude is None
        link.request_streams()
        _pump(link, 0.6)
        assert link.local_position is not None and link.attitude is not None
        assert link.acks[511].accepted
        # our heartbeats: onboard controller, component 191, about 1 Hz
        hbs = sim.heartbeats_from_companion
        assert {(s, c, t) for _, s, c, t in hbs} == {(1, 191, mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER)}
        dt = np.diff([h[0] for h in hbs])
        assert len(hbs) >= 2 and np.all(np.abs(dt - 1.0) < 0.25)


def test_velocity_setpoint_reaches_the_autopilot_in_enu(port):
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}")) as link, AutopilotSim("arducopter", port) as sim:
        link.wait_autopilot(5.0)
        link.request_streams()
        link.request_mode("GUIDED")
        assert _until(link, lambda: link.mode == "GUIDED") and link.acks[176].accepted
        _pump(link, 3.0, lambda: link.send_velocity([1.5, -0.5, 0.2], 0.25))
        st = sim.state()
        # the simulator converts NED back to ENU on its side: the vehicle flies east, a bit south and up
        np.testing.assert_allclose(st.velocity_enu_mps, [1.5, -0.5, 0.2], atol=0.05)
        assert st.yaw_rate_radps == pytest.approx(0.25, abs=0.01)
        assert {s.src for s in sim.setpoints} == {(1, 191)}
        # the companion's view of the vehicle (LOCAL_POSITION_NED decoded back to ENU) agrees
        np.testing.assert_allclose(link.local_position.velocity_enu_mps, st.velocity_enu_mps, atol=0.1)


def test_a_second_vehicle_with_the_same_ids_is_neither_heard_nor_commanded(port):
    # before: a listening UDP link (pymavlink's udpin) sends to every address that sent to it, so a second vehicle
    # with system 1 component 1 on the network flew our setpoints too, and its heartbeats and telemetry were mixed
    # into the pinned autopilot's (its mode taken as ours)
    cfg = MavlinkConfig(url=f"udpin:127.0.0.1:{port}")
    with MavlinkLink(cfg) as link, AutopilotSim("arducopter", port) as ours:
        link.wait_autopilot(5.0)
        link.request_streams()
        with AutopilotSim("arducopter", port, start_mode="STABILIZE") as twin, \
                AutopilotSim("arducopter", port, sysid=7) as other:  # another vehicle, its own id
            _pump(link, 1.5)
            twin.intervals_s[mavutil.mavlink.MAVLINK_MSG_ID_ATTITUDE] = 0.05  # it streams too (asked by another)
            _pump(link, 1.5, lambda: link.send_velocity([1.0, 0.0, 0.0]))
            assert link.mode == "LOITER" and link.heartbeat.mode == "LOITER"  # never the twin's STABILIZE
            assert len(ours.setpoints) > 20 and twin.setpoints == [] and other.setpoints == []
            assert twin.commands == [] and twin.heartbeats_from_companion == []
            assert link.twin_datagrams > 20 and link.twin_address is not None
            ports = {a[1] for a in link.foreign_datagrams}  # both dropped by address, the twin's counted as such
            assert ports == {twin.conn.port.getsockname()[1], other.conn.port.getsockname()[1]}
            assert link.twin_address[1] == twin.conn.port.getsockname()[1]
            assert link.attitude is not None and link.attitude.t_ns > 0


@pytest.mark.parametrize("transport", ["tcp", "serial"])
def test_link_over_tcp_and_a_serial_line(transport):
    """The same link over the other two transports: TCP to a server (ArduPilot SITL, mavlink-router) and a serial
    line at the expansion UART's 57600 baud (a pty: the simulator on the master side, the link opens the slave)."""
    master = slave = None
    if transport == "tcp":
        tport = free_tcp_port()
        sim = AutopilotSim("arducopter", 0, url=f"tcpin:127.0.0.1:{tport}").start()  # listening before we connect
        cfg = MavlinkConfig(url=f"tcp:127.0.0.1:{tport}")
    else:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        sim = AutopilotSim("arducopter", 0, pty_fd=master).start()
        cfg = MavlinkConfig(url=os.ttyname(slave), baud=57600)
    try:
        with MavlinkLink(cfg) as link:
            assert link.fileno() is not None  # it joins the live loop's select()
            hb = link.wait_autopilot(5.0)
            assert (hb.sysid, hb.kind, hb.mode) == (1, "ardupilot", "LOITER")
            link.request_streams()
            link.request_mode("GUIDED")
            assert _until(link, lambda: link.mode == "GUIDED") and link.acks[176].accepted
            _pump(link, 2.5, lambda: link.send_velocity([1.0, 0.5, 0.0], 0.0))
            np.testing.assert_allclose(sim.state().velocity_enu_mps, [1.0, 0.5, 0.0], atol=0.05)
            assert link.local_position is not None and {s.src for s in sim.setpoints} == {(1, 191)}
            assert len(sim.heartbeats_from_companion) >= 2
    finally:
        sim.stop()
        for fd in (master, slave):
            if fd is not None:
                os.close(fd)


def test_a_refused_tcp_link_is_retried_quietly_then_one_error(capfd, monkeypatch):
    """pymavlink printed "[Errno 111] Connection refused sleeping" twice before the error; a server that starts
    within the retries is reached."""
    import hw.mavlink as hm

    sleeps = []
    monkeypatch.setattr(hm, "_retry_sleep", sleeps.append)  # the 1 s waits between attempts, not slept here
    tport = free_tcp_port()
    with pytest.raises(MavlinkError, match=rf"^cannot open MAVLink link tcp:127.0.0.1:{tport}: \[Errno 111\] "
                                          r"Connection refused \(4 attempts 1 s apart\)$"):
        MavlinkLink(MavlinkConfig(url=f"tcp:127.0.0.1:{tport}")).open()
    assert sleeps == [1.0, 1.0, 1.0] and capfd.readouterr().out == ""

    sim = None

    def start_late(_s):  # the autopilot's TCP server comes up during the first wait
        nonlocal sim
        if sim is None:
            sim = AutopilotSim("arducopter", 0, url=f"tcpin:127.0.0.1:{tport}").start()

    monkeypatch.setattr(hm, "_retry_sleep", start_late)
    try:
        with MavlinkLink(MavlinkConfig(url=f"tcp:127.0.0.1:{tport}")) as link:
            assert link.wait_autopilot(5.0).kind == "ardupilot"
    finally:
        if sim is not None:
            sim.stop()
    assert capfd.readouterr().out == ""


def test_a_tcp_link_closed_by_the_autopilot_goes_quiet_and_reconnects(capfd):
    """pymavlink printed "EOF on TCP socket" and "Connection reset or closed by peer" on every poll (20 lines a
    second at the live loop's rate) and its socket stayed readable, so select() would spin."""
    tport = free_tcp_port()
    sim = AutopilotSim("arducopter", 0, url=f"tcpin:127.0.0.1:{tport}").start()
    with MavlinkLink(MavlinkConfig(url=f"tcp:127.0.0.1:{tport}")) as link:
        link.wait_autopilot(5.0)
        sim.stop()
        for _ in range(20):
            link.poll()
            link.send_velocity([0.0, 0.0, 0.0], 0.0)  # dropped while the link is down, without an error
            time.sleep(0.02)
        assert link.lost in ("closed by the other end", "reset by the other end") and link.fileno() is None
        assert link.n_lost == 1 and link.last_lost == link.lost  # one loss, however many reads saw it
        hb = link.last_heartbeat_ns
        sim = AutopilotSim("arducopter", 0, url=f"tcpin:127.0.0.1:{tport}").start()  # the server is back
        try:
            assert _until(link, lambda: link.lost is None and link.last_heartbeat_ns > hb, timeout_s=5.0)
            assert link.fileno() is not None and link.n_lost == 1 and link.last_lost is not None
        finally:
            sim.stop()
    assert capfd.readouterr().out == ""


def test_odometry_frames_are_local_frd_with_body_frd_velocity():
    """ArduPilot (and PX4) take ODOMETRY as pose in LOCAL_FRD and velocity in BODY_FRD; the world frame is FLU-like
    (x forward at the localizer's start, y left, z up)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("ZYX", [30.0, -10.0, 0.0], degrees=True).as_matrix()  # yawed 30 deg left, nose up 10
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1.0, 2.0, 3.0]
    p, q, v = odometry_frd(T, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(p, [1.0, -2.0, -3.0])  # 2 m left is -2 m right, 3 m up is -3 m down
    yaw, pitch, roll = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_euler("ZYX", degrees=True)
    assert (yaw, pitch, roll) == pytest.approx((-30.0, 10.0, 0.0), abs=1e-9)  # FRD: clockwise yaw, nose-up pitch
    assert q[0] > 0 and np.linalg.norm(q) == pytest.approx(1.0)
    # a world-x velocity seen from a body turned 30 deg left: ahead and to the right, and down for the nose-up
    np.testing.assert_allclose(v, [math.cos(math.radians(30)) * math.cos(math.radians(10)), 0.5,
                                   math.cos(math.radians(30)) * math.sin(math.radians(10))], atol=1e-12)
    for yaw_deg in (179.9, -179.9, 90.0):  # the quaternion branch near a half turn
        Rz = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
        T[:3, :3] = Rz
        _, q, _ = odometry_frd(T, np.zeros(3))
        assert Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_euler("ZYX", degrees=True)[0] == pytest.approx(
            -yaw_deg, abs=1e-6)


def test_odometry_reaches_the_autopilot_as_external_navigation(port):
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}")) as link, AutopilotSim("arducopter", port) as sim:
        link.wait_autopilot(5.0)
        T = np.eye(4)
        T[:3, 3] = [4.0, 1.0, 10.0]
        assert _until(link, lambda: bool(sim.odometry), fn=lambda: link.send_odometry(
            123_456_789_000, T, [1.0, 0.5, -0.2], [0.01, 0.02, 0.03], None, reset_counter=2, quality=50))
        _, m = sim.odometry[-1]
        assert m["time_usec"] == 123_456_789 and (m["x"], m["y"], m["z"]) == pytest.approx((4.0, -1.0, -10.0))
        assert (m["vx"], m["vy"], m["vz"]) == pytest.approx((1.0, -0.5, 0.2)) and math.isnan(m["rollspeed"])
        assert m["pose_covariance"][0] == pytest.approx(0.01) and m["pose_covariance"][6] == pytest.approx(0.02)
        assert math.isnan(m["velocity_covariance"][0])  # unknown
        assert (m["reset_counter"], m["estimator_type"], m["quality"]) == (2, 7, 50)  # MAV_ESTIMATOR_TYPE_LIDAR
        assert sim.odometry_refused == 0 and link.n_odometry >= 1
        with pytest.raises(MavlinkError, match="odometry is not finite"):
            link.send_odometry(1, T, [float("nan"), 0.0, 0.0])


def test_px4_is_detected_and_its_modes_decoded(port):
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}")) as link, AutopilotSim("px4", port) as sim:
        hb = link.wait_autopilot(5.0)
        assert hb.kind == "px4" and hb.mode == "POSCTL"
        link.request_mode("OFFBOARD")  # without a setpoint stream PX4 refuses
        assert _until(link, lambda: 176 in link.acks)
        assert link.acks[176].result == mavutil.mavlink.MAV_RESULT_DENIED and link.mode == "POSCTL"
        _pump(link, 1.5, lambda: link.send_velocity([0.0, 0.0, 0.0], 0.0))
        link.request_mode("OFFBOARD")
        assert _until(link, lambda: link.mode == "OFFBOARD", fn=lambda: link.send_velocity([0.0, 1.0, 0.0], 0.0))
        assert sim.mode == "OFFBOARD"
        link.request_mode("AUTO.LOITER")
        assert _until(link, lambda: link.mode == "AUTO.LOITER")


def test_other_system_ids_are_ignored(port):
    # a second vehicle (system 2) on the same link: the configured autopilot (system 1) is pinned
    cfg = MavlinkConfig(url=f"udpin:127.0.0.1:{port}", autopilot_sysid=1)
    with MavlinkLink(cfg) as link, AutopilotSim("px4", port, sysid=2, start_mode="AUTO.LOITER"):
        with pytest.raises(MavlinkError, match=r"no autopilot heartbeat .* within 1.5 s \(traffic seen from system ids \[2\]\)"):
            link.wait_autopilot(1.5)
        with AutopilotSim("arducopter", port) as sim1:
            hb = link.wait_autopilot(5.0)
            assert (hb.sysid, hb.kind) == (1, "ardupilot")
            # once pinned, system 2's datagrams are dropped by address, unparsed (not a twin: its own id)
            n0 = sum(link.foreign_datagrams.values())
            assert _until(link, lambda: sum(link.foreign_datagrams.values()) >= n0 + 2) and link.twin_datagrams == 0
            assert link.mode == "LOITER" and link.kind == "ardupilot"  # system 2 is in AUTO.LOITER: never seen
            link.request_mode("GUIDED")
            assert _until(link, lambda: sim1.mode == "GUIDED")


def test_every_heartbeat_between_two_looks_is_kept_in_order(port):
    # before: only the last heartbeat's mode and armed flag were kept, so a switch to LOITER and back to GUIDED (or a
    # disarm and re-arm) that arrived between two supervisor steps left no trace
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}")) as link:
        ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        try:
            ml = mavutil.mavlink
            for custom, armed in ((4, True), (5, True), (4, True), (4, False), (4, True)):  # GUIDED, LOITER, ...
                ap.mav.heartbeat_send(ml.MAV_TYPE_QUADROTOR, ml.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                      89 | (ml.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0), custom, ml.MAV_STATE_ACTIVE)
            time.sleep(0.1)
            link.poll()  # all five in one poll
        finally:
            ap.close()
        assert (link.mode, link.armed) == ("GUIDED", True)
        assert link.take_heartbeats() == (("GUIDED", True), ("LOITER", True), ("GUIDED", True), ("GUIDED", False),
                                          ("GUIDED", True))
        assert link.take_heartbeats() == ()


def test_arming_needs_the_explicit_option(port):
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}")) as link, AutopilotSim("arducopter", port,
                                                                                          armed=False) as sim:
        link.wait_autopilot(5.0)
        with pytest.raises(MavlinkError, match=r"arming refused: .*--allow-arm"):
            link.arm()
        _pump(link, 0.3)
        assert not sim.state().armed
    port2 = free_udp_port()
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port2}", allow_arm=True)) as link, AutopilotSim(
            "arducopter", port2, armed=False) as sim:
        link.wait_autopilot(5.0)
        link.arm()
        assert _until(link, lambda: bool(link.armed)) and sim.state().armed


def test_signing(port, tmp_path):
    key = bytes.fromhex(KEY_HEX)
    (tmp_path / "key").write_text(KEY_HEX)
    signed = MavlinkConfig(url=f"udpin:127.0.0.1:{port}", signing_key_file=tmp_path / "key")
    # both sides signed: commands work
    with MavlinkLink(signed) as link, AutopilotSim("arducopter", port, signing_key=key) as sim:
        link.wait_autopilot(5.0)
        link.request_mode("GUIDED")
        assert _until(link, lambda: sim.mode == "GUIDED") and sim.rejected_unsigned == 0
    # an unsigned companion: the signed autopilot refuses every command it sends
    port2 = free_udp_port()
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port2}")) as link, AutopilotSim(
            "arducopter", port2, signing_key=key) as sim:
        # the link reads the signed heartbeats (signing does not hide them) ...
        assert _until(link, lambda: link.heartbeat is not None)
        link.request_mode("GUIDED")
        _pump(link, 0.8, lambda: link.send_velocity([1.0, 0.0, 0.0]))
        assert sim.mode == "LOITER" and not sim.setpoints and sim.rejected_unsigned > 0  # ... but cannot command
    # a signed companion and an unsigned sender: everything it sends is dropped, nothing is pinned
    port3 = free_udp_port()
    with MavlinkLink(signed.model_copy(update={"url": f"udpin:127.0.0.1:{port3}"})) as link, AutopilotSim(
            "arducopter", port3):
        with pytest.raises(MavlinkError, match="no autopilot heartbeat"):
            link.wait_autopilot(1.5)
        assert link.rejected_signatures >= 1


def test_mavlink_urls_are_checked_before_the_link_is_used():
    from hw.mavlink import MavlinkConfig, MavlinkError, MavlinkLink

    for bad in ("udpin:127.0.0.1:99999", "udp:1.2.3.4:x", "udpout::14550", "udpin:14540"):
        with pytest.raises(ValueError, match="expected HOST:PORT with a port in 1..65535"):
            MavlinkConfig(url=bad)
    assert MavlinkConfig(url="udpin::14540").url == "udpin::14540"  # listening on every interface
    # before: 10 s later "no autopilot heartbeat (no traffic at all)", the name never mentioned
    with pytest.raises(MavlinkError, match=r"cannot resolve host 'nosuchhost.invalid'"):
        MavlinkLink(MavlinkConfig(url="udpout:nosuchhost.invalid:14550")).open()


def test_boot_clock_map_takes_the_sample_time_from_the_latency_floor():
    from hw.mavlink import BootClockMap

    rng = np.random.default_rng(1)
    m = BootClockMap(window=100)
    offset_ns = 5_000_000_000_000  # this host's clock at the autopilot's boot
    errors = []
    for k in range(400):
        boot_ms = 1000 + 50 * k
        latency_ns = int(2e6 + rng.exponential(15e6))  # 2 ms floor, then up to tens of ms waiting for the loop
        got = m.update(offset_ns + boot_ms * 1_000_000 + latency_ns, boot_ms)
        if k >= 50:
            errors.append(got - (offset_ns + boot_ms * 1_000_000))
    errors = np.abs(np.array(errors)) * 1e-6
    assert np.max(errors) < 3.0 and np.median(errors) < 2.5  # ms, against arrival jitter of up to ~100 ms
    # the autopilot rebooted: its stamps start again, and so does the map
    assert m.update(offset_ns + 99_000_000_000, 10) == offset_ns + 99_000_000_000


# ------------------------------------------------------------------- the link's upkeep, on a test clock and a fake wire
class _FakeAutopilot:
    """The autopilot's end of a link, held in the test: what the link sends is recorded, what it reads is queued
    (real pymavlink messages from system 1 component 1, an ArduCopter), and the clock is the test's (ns)."""

    def __init__(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav2

        self.mav2 = mav2
        self._enc = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        self._inbox: list = []
        self.t_ns = 1_000_000_000_000
        self.intervals: list[tuple[int, int, float]] = []  # SET_MESSAGE_INTERVAL received: (t_ns, message id, us)
        self.port = None

        def command_long_send(_sys, _comp, command, _conf, p1, p2, *_rest) -> None:
            if command == mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.intervals.append((self.t_ns, int(p1), p2))

        self.mav = type("Mav", (), {"command_long_send": staticmethod(command_long_send),
                                    "heartbeat_send": staticmethod(lambda *a: None)})()

    def clock_ns(self) -> int:
        return self.t_ns

    def recv_msg(self):
        return self._inbox.pop(0) if self._inbox else None

    def send(self, msg) -> None:
        msg.pack(self._enc)
        self._inbox.append(msg)

    def heartbeat(self) -> None:
        self.send(self.mav2.MAVLink_heartbeat_message(2, 3, 89 | 128, 4, 4, 3))  # ArduCopter, GUIDED, armed

    def attitude(self, time_boot_ms: int) -> None:
        self.send(self.mav2.MAVLink_attitude_message(time_boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def landed(self, state: int) -> None:
        self.send(self.mav2.MAVLink_extended_sys_state_message(0, state))

    def rounds(self) -> list[int]:
        """When the link asked for the streams (one time per round of requests)."""
        return sorted({t for t, _, _ in self.intervals})


def _fake_link(ap: _FakeAutopilot, **cfg) -> MavlinkLink:
    link = MavlinkLink(MavlinkConfig(**cfg), clock_ns=ap.clock_ns)
    link._conn = ap
    ap.heartbeat()
    link.poll()
    assert link.kind == "ardupilot"
    return link


def _run(link: MavlinkLink, ap: _FakeAutopilot, seconds: float, feed=None, dt_s: float = 0.05) -> None:
    """``seconds`` of the loop on the test clock: ``feed(k)`` queues what the autopilot sends in step k, then the link
    ticks and polls, as the live loop does."""
    for k in range(round(seconds / dt_s)):
        ap.t_ns += int(dt_s * 1e9)
        if feed is not None:
            feed(k)
        link.tick()
        link.poll()


def _streaming(ap: _FakeAutopilot, boot_ms: int):
    """A feed for _run: ATTITUDE every 50 ms step (its time_boot_ms from ``boot_ms`` on), a heartbeat every second;
    and the boot stamp, in a one-element list the test may change (a reboot)."""
    boot = [boot_ms]

    def feed(k: int) -> None:
        boot[0] += 50
        ap.attitude(boot[0])
        if k % 20 == 0:
            ap.heartbeat()

    return feed, boot


def test_a_stream_that_never_comes_is_asked_for_again_ever_less_often():
    # a message the autopilot cannot send (here VFR_HUD never comes) must not flood the link with requests: the
    # first one again after 2 s, then after 4, 8, 16 and at most every 30 s; every round asks for all the streams
    ap = _FakeAutopilot()
    link = _fake_link(ap, streams_hz={"ATTITUDE": 20.0, "VFR_HUD": 4.0})
    _run(link, ap, 5.0)  # no request yet: the link does not ask for streams nobody asked for
    assert ap.intervals == [] and link.stream_rerequests == 0
    link.request_streams()
    t0 = ap.t_ns
    feed, boot = _streaming(ap, 0)
    _run(link, ap, 150.0, feed)
    rounds = [(t - t0) * 1e-9 for t in ap.rounds()]
    assert rounds[0] == 0.0 and len(ap.intervals) == 2 * len(rounds)
    np.testing.assert_allclose(np.diff(rounds), [2.05, 4.05, 8.05, 16.05, 30.05, 30.05, 30.05], atol=0.06)
    assert link.stream_rerequests == len(rounds) - 1 == 7
    assert link.last_rerequest == "VFR_HUD not received 30.1 s after asking while the autopilot's heartbeats arrive"
    assert link.attitude.time_boot_ms == boot[0]  # the one that comes was never in question


def test_streams_are_asked_for_again_once_the_autopilot_is_heard_again_and_after_a_reboot():
    ap = _FakeAutopilot()
    link = _fake_link(ap, streams_hz={"ATTITUDE": 20.0, "HEARTBEAT": 1.0})
    link.request_streams()
    streaming, boot = _streaming(ap, 600_000)
    _run(link, ap, 10.0, streaming)
    assert link.stream_rerequests == 0 and len(ap.rounds()) == 1  # all arriving: asked once
    # the autopilot is gone (no heartbeat): nothing asked for however long the streams are silent ...
    _run(link, ap, 20.0)
    assert link.stream_rerequests == 0
    # ... and back without its streams (a reboot): asked for again as soon as its heartbeat is heard
    t_back = ap.t_ns
    _run(link, ap, 0.2, lambda k: ap.heartbeat() if k == 0 else None)
    assert link.stream_rerequests == 1 and ap.rounds()[-1] - t_back <= 0.1e9
    assert link.last_rerequest == "ATTITUDE silent for 20.1 s while the autopilot's heartbeats arrive"
    # its boot clock starts again (a reboot seen in the stamps, the streams still coming at the rates it boots
    # with): asked for again at once; a stamp a little back (another message type's) is no reboot
    _run(link, ap, 5.0, streaming)
    n = link.stream_rerequests
    ap.attitude(boot[0] - 200)
    _run(link, ap, 0.1)
    assert link.stream_rerequests == n and link.decoder.reboots == 0
    before = boot[0]
    boot[0] = 3_000
    t_reboot = ap.t_ns
    _run(link, ap, 1.0, streaming)
    assert link.decoder.reboots == 1 and link.stream_rerequests == n + 1 and ap.rounds()[-1] - t_reboot <= 0.1e9
    assert link.last_rerequest == (f"the autopilot rebooted (time_boot_ms went back from {before - 200} to 3050 ms)")
    _run(link, ap, 10.0, streaming)
    assert link.stream_rerequests == n + 1  # and not again while everything arrives


def test_the_landed_state_ages_out():
    # before: the last EXTENDED_SYS_STATE held for ever, so an autopilot that stopped reporting it left a stale
    # "in_air" or "on_ground" deciding in the supervisor
    ap = _FakeAutopilot()
    link = _fake_link(ap)
    assert link.landed_state is None  # nothing said yet
    ap.landed(mavutil.mavlink.MAV_LANDED_STATE_IN_AIR)
    link.poll()
    _run(link, ap, 3.0)
    assert link.landed_state == "in_air"  # 3 s old: still holds (landed_state_max_age_s 3 s)
    _run(link, ap, 0.05)
    assert link.landed_state == "stale"  # older: reported, then no more (the supervisor waits)
    ap.landed(mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND)
    link.poll()
    assert link.landed_state == "on_ground"
    ap.landed(mavutil.mavlink.MAV_LANDED_STATE_UNDEFINED)
    link.poll()
    assert link.landed_state is None
    # configurable, and never shorter than the period of the stream asked for
    link = _fake_link(ap, landed_state_max_age_s=1.5)
    ap.landed(mavutil.mavlink.MAV_LANDED_STATE_IN_AIR)
    link.poll()
    _run(link, ap, 1.45)
    assert link.landed_state == "in_air"
    _run(link, ap, 0.1)
    assert link.landed_state == "stale"
    with pytest.raises(ValueError, match=r"landed_state_max_age_s \(0\.5 s\) must be longer than the period of the "
                       r"EXTENDED_SYS_STATE stream asked for \(1 s at 1 Hz\)"):
        MavlinkConfig(landed_state_max_age_s=0.5)
    assert MavlinkConfig(landed_state_max_age_s=0.5, streams_hz={"ATTITUDE": 20.0}).landed_state_max_age_s == 0.5


# ------------------------------------------------------------------------- the autopilot reboots (the simulator)
def _interval_ids(cfg: MavlinkConfig) -> set[int]:
    return {getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{n}") for n in cfg.streams_hz}


@pytest.mark.parametrize("down_s", [0.0, 2.0])
def test_arducopter_streams_come_back_after_it_reboots(port, down_s):
    # before: streams were asked for once; a rebooted ArduCopter forgets SET_MESSAGE_INTERVAL and streamed nothing
    # again, its heartbeats going on
    cfg = MavlinkConfig(url=f"udpin:127.0.0.1:{port}")
    with MavlinkLink(cfg) as link, AutopilotSim("arducopter", port) as sim:
        link.wait_autopilot(5.0)
        link.request_streams()
        assert _until(link, lambda: link.attitude is not None and link.landed_state == "in_air")
        _pump(link, 1.0)
        assert link.stream_rerequests == 0
        t_reboot = sim.reboot(down_s)
        t_reboot_ns = int((sim._t0 + t_reboot) * 1e9)  # the link's clock (monotonic)
        assert _until(link, lambda: link.attitude.t_ns > t_reboot_ns + 100_000_000, timeout_s=down_s + 5.0)
        back = sim.now() - t_reboot
        assert down_s <= back < down_s + 3.5  # silent for 2 s (heartbeats heard), then asked for again
        assert link.attitude.time_boot_ms <= (back - down_s) * 1000 + 100  # a fresh boot's
        # once; twice when the first went out in the last moments of the reboot, its last heartbeat not yet 2 s old
        n = link.stream_rerequests
        assert n == 1 or (down_s > 0 and n == 2), link.last_rerequest
        assert re.fullmatch(r"[A-Z_]+ (\(and [A-Z_, ]+\) )?silent for \d\.\d s while the autopilot's heartbeats arrive",
                            link.last_rerequest)
        # everything asked for again, the 5 Hz heartbeat too
        assert _until(link, lambda: set(sim.intervals_s) == _interval_ids(cfg))
        assert _until(link, lambda: link.landed_state == "in_air")
        _pump(link, 2.5)
        assert link.stream_rerequests == n  # and not again when the streams come back with a fresh boot's stamps


def test_px4_reboot_is_seen_in_its_boot_clock(port):
    # PX4 streams its default set at once after a reboot: nothing goes silent but what was asked beyond it; the
    # boot clock going back tells at once
    cfg = MavlinkConfig(url=f"udpin:127.0.0.1:{port}")
    with MavlinkLink(cfg) as link, AutopilotSim("px4", port) as sim:
        link.wait_autopilot(5.0)
        link.request_streams()
        assert _until(link, lambda: link.landed_state == "in_air")
        _pump(link, 1.5)
        assert link.stream_rerequests == 0
        sim.reboot()
        t0 = time.monotonic()
        assert _until(link, lambda: link.stream_rerequests == 1)
        assert time.monotonic() - t0 < 1.0 and link.last_rerequest.startswith("the autopilot rebooted (time_boot_ms")
        assert _until(link, lambda: set(sim.intervals_s) == _interval_ids(cfg))
        assert _until(link, lambda: link.landed_state == "in_air")
        _pump(link, 2.5)
        assert link.stream_rerequests == 1


def test_an_ardupilot_that_is_not_a_copter_is_never_pinned_nor_decoded_with_arducopters_modes(port):
    # before: the first ArduPilot heartbeat was pinned whatever its vehicle type, and decoded with ArduCopter's mode
    # numbers: an AntennaTracker on the telemetry network (its GUIDED is 4) or an ArduPlane in ACRO (4) showed as
    # "GUIDED", so the supervisor took command of it, and a request for GUIDED (4) asked a plane for ACRO
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    ml = mavutil.mavlink

    def hb(sysid: int, mav_type: int, autopilot: int = ml.MAV_AUTOPILOT_ARDUPILOTMEGA, custom: int = 4):
        msg = mav2.MAVLink_heartbeat_message(mav_type, autopilot, 89 | 128, custom, 4, 3)
        msg.pack(mav2.MAVLink(None, srcSystem=sysid, srcComponent=1))
        return msg

    dec = TelemetryDecoder()
    assert dec.decode(hb(2, ml.MAV_TYPE_ANTENNA_TRACKER), 1) is None and not dec.pinned
    assert dec.decode(hb(3, ml.MAV_TYPE_FIXED_WING), 2) is None and not dec.pinned
    assert dec.decode(hb(4, ml.MAV_TYPE_VTOL_TILTROTOR), 3) is None and not dec.pinned
    assert dec.ignored[(3, "HEARTBEAT of an ArduPilot that is not a copter (MAV_TYPE 1)")] == 1
    rec = dec.decode(hb(1, ml.MAV_TYPE_HEXAROTOR, custom=5), 4)
    assert dec.pinned and (rec.sysid, rec.kind, rec.mode) == (1, "ardupilot", "LOITER")
    # configured ids do not make a plane a copter
    dec = TelemetryDecoder(3, 1)
    assert dec.decode(hb(3, ml.MAV_TYPE_FIXED_WING), 1) is None and not dec.pinned
    # every copter frame ArduCopter reports, and PX4 (one mode numbering for every vehicle type), as before
    for t in (ml.MAV_TYPE_QUADROTOR, ml.MAV_TYPE_OCTOROTOR, ml.MAV_TYPE_HELICOPTER, ml.MAV_TYPE_TRICOPTER,
              ml.MAV_TYPE_COAXIAL, ml.MAV_TYPE_DODECAROTOR, ml.MAV_TYPE_DECAROTOR, ml.MAV_TYPE_GENERIC):
        dec = TelemetryDecoder()
        assert dec.decode(hb(1, t), 1).mode == "GUIDED" and dec.pinned
    dec = TelemetryDecoder()
    assert dec.decode(hb(1, ml.MAV_TYPE_VTOL_TILTROTOR, ml.MAV_AUTOPILOT_PX4, 6 << 16), 1).mode == "OFFBOARD"
    # on the link: the wait names what it ignored
    with MavlinkLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}")) as link:
        plane = AutopilotSim("arducopter", port, vehicle_type=ml.MAV_TYPE_FIXED_WING).start()
        try:
            with pytest.raises(MavlinkError, match=r"ignored: HEARTBEAT of an ArduPilot that is not a copter "
                                                   r"\(MAV_TYPE 1\): live mode flies ArduCopter or PX4"):
                link.wait_autopilot(1.5)
        finally:
            plane.stop()
        assert link.target is None and link.n_setpoints == 0
