"""``saa live`` / ``saa replay`` command lines and the live configuration's checks."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import data_file
from pydantic import BaseModel
from typer.testing import CliRunner

from eval.cli import app
from eval.config import LiveConfig, SaaConfig, config_from_mapping, load_config
from hw.errors import ConfigError
from hw.lidar_udp import LidarUdpConfig, VelodyneUdpDriver
from hw.pcap import iter_udp
from hw.recording import SkipCounter
from hw.vn_serial import VnSerialConfig

SAA = str(Path(sys.executable).with_name("saa"))


def test_the_live_tracker_confirms_tracks_as_the_encounter_battery_does(tmp_path):
    from eval.encounters import EncounterConfig

    battery = EncounterConfig().tracker_confirm_m_of_n
    assert (SaaConfig().tracker.confirm_m, SaaConfig().tracker.confirm_n) == battery == (2, 15)
    # a tracker section that leaves the confirmation out keeps it (not TrackerConfig's 3 of 4); one that sets it wins
    (tmp_path / "t.yaml").write_text("tracker:\n  kind: cv_kf\n")
    c = load_config(tmp_path / "t.yaml").tracker
    assert c.kind == "cv_kf" and (c.confirm_m, c.confirm_n) == battery
    (tmp_path / "t4.yaml").write_text("tracker:\n  confirm_m: 3\n  confirm_n: 4\n")
    c = load_config(tmp_path / "t4.yaml").tracker
    assert (c.confirm_m, c.confirm_n) == (3, 4)


def test_live_config_is_a_section_of_the_root_config(tmp_path):
    cfg = SaaConfig()
    (tmp_path / "ok.yaml").write_text(cfg.to_yaml())
    assert load_config(tmp_path / "ok.yaml") == cfg
    # one file drives every command: the live section next to the pipeline sections it shares with eval-traj
    (tmp_path / "root.yaml").write_text(
        "rig:\n  body_from_lidar:\n    xyz_m: [0.0, 0.0, 0.2]\nnav:\n  smoother:\n    lag_s: 2.0\n"
        "live:\n  mavlink:\n    url: /dev/ttyS1\n  lidar:\n    data_port: 2369\n  setpoint_rate_hz: 25\n")
    c = load_config(tmp_path / "root.yaml")
    assert c.live.mavlink.url == "/dev/ttyS1" and c.live.lidar.data_port == 2369 and c.live.setpoint_rate_hz == 25
    assert c.nav.smoother.lag_s == 2.0 and c.nav.body_from_lidar()[2, 3] == 0.2  # the one rig, at the top
    assert c.live.vn200 == VnSerialConfig() and c.live.supervisor == LiveConfig().supervisor
    (tmp_path / "bad.yaml").write_text("live:\n  mavlink:\n    url: http://x\n  setpoint_rate_hz: 5\n")
    with pytest.raises(ConfigError, match=r"bad.yaml: invalid configuration: live.mavlink.url: .*unsupported MAVLink "
                                          r"url.*live.setpoint_rate_hz: Input should be greater than or equal to 10"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "combo.yaml").write_text("live:\n  pipeline:\n    perception: false\n")
    with pytest.raises(ConfigError, match="guidance.policy 'predictive' avoids intruders: it needs "
                                          r"live.pipeline.perception \(or set guidance.policy none\)"):
        load_config(tmp_path / "combo.yaml")
    (tmp_path / "nolidar.yaml").write_text("live:\n  lidar: null\n")
    with pytest.raises(ConfigError, match="live: live mode needs both lidar and vn200"):
        load_config(tmp_path / "nolidar.yaml")
    (tmp_path / "arm.yaml").write_text("live:\n  supervisor:\n    allow_arm: true\n")
    with pytest.raises(ConfigError, match="supervisor.allow_arm and mavlink.allow_arm must agree"):
        load_config(tmp_path / "arm.yaml")
    with pytest.raises(FileNotFoundError, match="config file not found"):
        load_config(tmp_path / "none.yaml")
    from eval.live import LiveApp, LiveError

    with pytest.raises(LiveError, match="LiveApp takes the root configuration .*got a LiveConfig"):
        LiveApp(LiveConfig())  # the section alone does not say which rig and pipeline to fly


def test_a_partial_section_fills_in_over_the_documented_defaults(tmp_path):
    # README: --config loads a partial YAML over the defaults. Before, a section given as a mapping fell back to its
    # class's defaults where its field's differ: README's own live example (supervisor: lidar_timeout_s and
    # imu_timeout_s) cut live.supervisor.startup_grace_s from 20 s to 2 s, body_from_cam: {xyz_m: ...} turned the
    # camera's rotation into the identity, body_from_lidar: {rpy_rad: ...} moved the VLP-16 down to the IMU.
    (tmp_path / "c.yaml").write_text(
        "rig:\n  body_from_cam: {xyz_m: [0.12, 0.0, 0.05]}\n  body_from_lidar: {rpy_rad: [0.0, 0.0, 0.01]}\n"
        "live:\n  supervisor: {lidar_timeout_s: 0.5, imu_timeout_s: 0.1}\n")
    c, d = load_config(tmp_path / "c.yaml"), SaaConfig()
    assert c.live.supervisor == d.live.supervisor and c.live.supervisor.startup_grace_s == 20.0
    assert c.rig.body_from_cam.xyz_m == (0.12, 0.0, 0.05) and c.rig.body_from_cam.rpy_rad == d.rig.body_from_cam.rpy_rad
    assert np.allclose(c.rig.T_body_cam[:3, 2], [1.0, 0.0, 0.0])  # cam z (forward) is still body x
    assert c.rig.body_from_lidar.rpy_rad == (0.0, 0.0, 0.01) and c.nav.body_from_lidar()[2, 3] == 0.15

    def sections(model, path=()):
        for name in type(model).model_fields:
            value = getattr(model, name)
            if isinstance(value, BaseModel):
                yield (*path, name)
                yield from sections(value, (*path, name))

    for path in sections(d):  # every section, given empty, is its default
        data: dict = {}
        node = data
        for key in path:
            node = node.setdefault(key, {})
        assert config_from_mapping(data, "x") == d, ".".join(path)
    from eval.sim.config import FlightConfig

    # the simulator's rig renders its camera at 640x360, 5 Hz: a rig section that does not touch it keeps that
    assert FlightConfig.model_validate({"rig": {"lidar": {"rpm": 600.0}}}).rig == FlightConfig().rig


def test_old_live_only_files_are_refused_with_how_to_convert(tmp_path):
    old = tmp_path / "old.yaml"
    old.write_text("mavlink:\n  url: /dev/ttyS1\nlidar:\n  data_port: 2369\nnav:\n  rig: {}\n"
                   "guidance:\n  policy: none\n")
    with pytest.raises(ConfigError) as exc:
        load_config(old)
    assert str(exc.value) == (
        f"{old}: a live-only config (the old layout, with mavlink, lidar at the top level); convert it to the root "
        "layout: indent mavlink, lidar under a new top-level live: (nav, perception, tracker, guidance stay at the "
        "top); move nav.rig to a top-level rig:")
    # converted as the message says, it loads with the same meaning
    old.write_text("live:\n  mavlink:\n    url: /dev/ttyS1\n  lidar:\n    data_port: 2369\nrig: {}\n"
                   "guidance:\n  policy: none\n")
    c = load_config(old)
    assert c.live.mavlink.url == "/dev/ttyS1" and c.live.lidar.data_port == 2369 and c.guidance.policy == "none"
    mixed = tmp_path / "mixed.yaml"
    mixed.write_text("live:\n  record:\n    dir: /tmp/x\nsetpoint_rate_hz: 20\n")
    with pytest.raises(ConfigError, match=r"mixed.yaml: setpoint_rate_hz belong in the live section: move them "
                                          "under live:$"):
        load_config(mixed)


def test_saa_config_show_prints_the_live_section(tmp_path):
    (tmp_path / "c.yaml").write_text("live:\n  lidar:\n    data_port: 2369\n")
    r = CliRunner().invoke(app, ["config", "show", "--config", str(tmp_path / "c.yaml"), "--section", "live"])
    assert r.exit_code == 0, r.output
    shown = yaml.safe_load(r.output)
    assert list(shown) == ["live"] and shown["live"]["lidar"]["data_port"] == 2369
    assert shown["live"]["mavlink"]["source_component"] == 191
    r = CliRunner().invoke(app, ["config", "show"])
    assert r.exit_code == 0 and SaaConfig.model_validate(yaml.safe_load(r.output)) == SaaConfig()
    r = CliRunner().invoke(app, ["config", "show", "--section", "mavlink"])
    assert isinstance(r.exception, ConfigError) and str(r.exception) == (
        "no config section 'mavlink': the sections are rig, nav, perception, tracker, guidance, live")


def test_cli_errors_are_one_line(tmp_path):
    (tmp_path / "bad.yaml").write_text("live:\n  lidar: null\n")
    r = subprocess.run([SAA, "live", "--config", str(tmp_path / "bad.yaml")], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 1 and r.stderr.strip().startswith("saa: error:") and "needs both lidar and vn200" in r.stderr
    r = CliRunner().invoke(app, ["replay", str(tmp_path / "none.bag"), "--to-live"])
    assert isinstance(r.exception, FileNotFoundError) and "recording not found" in str(r.exception)
    r = CliRunner().invoke(app, ["bench", "live", "--help"])
    assert r.exit_code == 0 and "setpoint interval p99" in r.output


def test_saa_replay_sends_the_real_pcap_to_the_live_driver(shared_data, tmp_path):
    path = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    want = [d.payload for d in iter_udp(path, SkipCounter()) if d.dst_port == 2368]
    with VelodyneUdpDriver(LidarUdpConfig(bind_address="127.0.0.1", data_port=0, position_port=0)) as drv:
        dp, pp = drv.ports
        dev_file = tmp_path / "dev"
        proc = subprocess.Popen([SAA, "replay", str(path), "--to-live", "--lidar-port", str(dp), "--position-port",
                                 str(pp), "--device-file", str(dev_file), "--delay", "0.5"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        batches = []
        t_end = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < t_end:
            batches += drv.poll_batches()
            time.sleep(0.002)
        batches += drv.poll_batches() + drv.flush()
        out = proc.communicate(timeout=10)[1]
    assert proc.returncode == 0, out
    assert dev_file.read_text().startswith("/dev/pts/")  # the VN-200 pty it offered
    got = [p for b in batches for _, p in b.packets]
    assert got == want and drv.stats.position_packets == 16
    # paced like the capture: 84 packets over its 0.11 s, not in one burst
    t = np.array([t for b in batches for t, _ in b.packets])
    assert 0.08e9 < t[-1] - t[0] < 0.5e9
    assert "sent 84 LIDAR packets" in out


def test_recorder_thread_writes_in_order_and_reports_a_failed_write(tmp_path):
    """The live loop only enqueues; the recorder thread writes in the order given, and a failed write (a full disk)
    is raised at the loop's next write, naming the cause."""
    from eval.live import LiveError, _Recorder
    from hw.bag_writer import BagWriter, BagWriterError
    from hw.rosbag import RosbagRecording

    rec = _Recorder(BagWriter(tmp_path / "bag").open())
    for k in range(200):
        rec.write_json("/t", 1_000 + k, {"k": k})
    rec.close()  # drains the queue first
    with RosbagRecording(tmp_path / "bag", topics=["/t"]) as r:
        assert [m.value["k"] for m in r] == list(range(200))

    class FullDisk:
        def write_json(self, topic, t_ns, obj):
            raise BagWriterError("bag.mcap: No space left on device")

        def close(self):
            pass

    rec = _Recorder(FullDisk())
    rec.write_json("/t", 1, {})
    rec._thread.join(timeout=5.0)  # the thread stops at the failed write
    with pytest.raises(LiveError, match="recording failed: BagWriterError: bag.mcap: No space left on device"):
        rec.write_json("/t", 2, {})


def test_replay_order_gives_each_feed_entry_to_one_scan(shared_data, tmp_path):
    """Scans read from a socket backlog at start-up can lie within a millisecond of each other on the host clock.
    Only the one the live localizer got (logged in /saa/nav_feed) is replayed, after the IMU sample it followed."""
    from eval.live import TOPICS, live_nav_inputs
    from hw.bag_writer import BagWriter
    from hw.records import ImuSample, LidarScan

    pk = [d.payload for d in iter_udp(data_file(shared_data, "lidar_pcap/vlp16.pcap"), SkipCounter())
          if d.dst_port == 2368]
    s0 = 5_000_000_000
    starts = [s0, s0 + 300_000, s0 + 600_000]  # three backlogged rotations, 0.3 ms apart on the host clock
    with BagWriter(tmp_path / "bag") as bag:
        for k in range(40):  # IMU at 200 Hz around them
            bag.write(TOPICS["imu"], ImuSample(s0 - 100_000_000 + k * 5_000_000, np.array([0.0, 0.0, 9.8]),
                                               np.zeros(3)))
        for s in starts:
            bag.write_velodyne_scan(TOPICS["lidar"], s, [(s + i * 1_000, p) for i, p in enumerate(pk)])
        # the live app localized only the last one, after the IMU sample of s0 - 5 ms
        bag.write_json(TOPICS["nav_feed"], starts[2], {"t_ns": starts[2], "scan_start_ns": starts[2],
                                                        "imu_fed_until_ns": s0 - 5_000_000})
    out = list(live_nav_inputs(tmp_path / "bag"))
    scans = [r for r in out if isinstance(r, LidarScan)]
    assert len(scans) == 1 and 0 <= scans[0].t_ns - starts[2] < 2_000_000
    before = [r.t_ns for r in out[:out.index(scans[0])]]
    assert before[-1] == s0 - 5_000_000 and len(out) == 41  # every IMU sample, the scan right after its own


@pytest.mark.parametrize(
    ("args", "message"),
    [
        # before: OverflowError / OSError [Errno 22] tracebacks at the first sendto()
        (("--lidar-port=70000",), "replay lidar port: expected a UDP port in 1..65535, got 70000"),
        (("--lidar-port=0",), "replay lidar port: expected a UDP port in 1..65535, got 0"),
        (("--position-port=-1",), "replay position port: expected a UDP port in 1..65535, got -1"),
        # before: a ValueError traceback (nan), a wait for ever (inf), "1 stalls skipped over" (-1)
        (("--delay=nan",), "replay start delay: expected a finite number of seconds >= 0, got nan"),
        (("--delay=inf",), "replay start delay: expected a finite number of seconds >= 0, got inf"),
        (("--delay=-1",), "replay start delay: expected a finite number of seconds >= 0, got -1.0"),
        # before: exit 0 after sending 1 and 0 packets; nan streamed the whole recording
        (("--duration", "0"), "replay duration: expected a finite number of seconds > 0, got 0.0"),
        (("--duration=-1",), "replay duration: expected a finite number of seconds > 0, got -1.0"),
        (("--duration=nan",), "replay duration: expected a finite number of seconds > 0, got nan"),
    ],
)
def test_replay_options_are_checked_before_anything_is_sent(tmp_path, monkeypatch, capsys, args, message):
    from tests.test_cli_bad_input import one_error

    rec = tmp_path / "r.pcap"
    rec.write_bytes(b"")  # never opened: the options fail first
    assert one_error(monkeypatch, capsys, "replay", rec, "--to-live", *args) == f"saa: error: {message}"


def test_replay_device_file_is_checked_before_the_pty_and_a_write_error_names_it(tmp_path, monkeypatch, capsys):
    # before: checked only after the pty and sockets were up (the banner printed first), and a full disk gave
    # "saa: error: [Errno 28] No space left on device", naming no file
    from tests.test_cli_bad_input import one_error, run_saa

    rec = tmp_path / "r.pcap"
    rec.write_bytes(b"")  # never opened: the option fails first
    (tmp_path / "f").write_text("")
    assert one_error(monkeypatch, capsys, "replay", rec, "--to-live", "--device-file", tmp_path / "f" / "dev") == (
        f"saa: error: --device-file {tmp_path / 'f' / 'dev'}: {tmp_path / 'f'} is a file, not a folder")
    assert one_error(monkeypatch, capsys, "replay", rec, "--to-live", "--device-file", tmp_path) == (
        f"saa: error: --device-file {tmp_path}: is a directory, expected a file path")
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    from hw.vectornav import encode_binary_packet

    vn = tmp_path / "r.vnbin"
    vn.write_bytes(b"".join(encode_binary_packet({"time.TimeStartup": k * 5_000_000, "imu.Accel": [0.0, 0.0, -9.8],
                                                  "imu.AngularRate": [0.0, 0.0, 0.0]}) for k in range(1, 40)))
    code, _, err = run_saa(monkeypatch, capsys, "replay", vn, "--to-live", "--duration", "0.05", "--device-file",
                           "/dev/full")
    assert code == 1 and err.splitlines()[-1] == "saa: error: --device-file /dev/full: cannot write: No space left on device"


def test_replay_of_a_recording_with_nothing_readable_is_one_error_before_the_banner(tmp_path, monkeypatch, capsys):
    # before: the banner ("VN-200 -> /dev/pts/N (use it as vn200.port)") came first, then the error line
    from tests.test_cli_bad_input import one_error

    vn = tmp_path / "bad.vnbin"
    vn.write_bytes(bytes(range(256)) * 20)  # no 0xFA-synced packet with a valid CRC anywhere
    err = one_error(monkeypatch, capsys, "replay", vn, "--to-live", "--duration", "0.05")
    assert err.startswith(f"saa: error: {vn}: no valid VectorNav binary packet") and "VN-200 ->" not in err


def test_a_tcp_autopilot_link_closed_and_back_is_an_event_each_way():
    import types

    from eval.live import LiveApp

    app = LiveApp.__new__(LiveApp)  # only the link watch: the link's own behaviour is in tests/test_mavlink.py
    app._link_lost = None
    app.link = types.SimpleNamespace(lost=None)
    seen = []
    app._event = lambda t, text: seen.append((t, text))
    app._watch_link(1)
    app.link.lost = "closed by the other end"
    app._watch_link(2)
    app._watch_link(3)  # still down: once
    app.link.lost = None
    app._watch_link(4)
    assert seen == [(2, "autopilot link closed by the other end: reconnecting"), (4, "autopilot link reconnected")]


def test_a_start_that_fails_leaves_no_run_folder_and_never_touches_an_old_one(tmp_path):
    # before: a failed start (here the autopilot's host does not resolve) left run/ with an empty bag and a
    # config.yaml, like a flight that never was; and a run folder already holding a bag had its config.yaml
    # overwritten before the refusal
    from autopilot_sim import free_udp_port

    from eval.live import LiveApp, LiveError
    from hw.mavlink import MavlinkError

    def app(run: Path) -> LiveApp:
        return LiveApp(SaaConfig(live=LiveConfig(
            mavlink={"url": "udpout:host-that-does-not-exist.invalid:14550"},
            lidar=LidarUdpConfig(bind_address="127.0.0.1", data_port=free_udp_port(), position_port=free_udp_port()),
            vn200=VnSerialConfig(port="/dev/null-vn200"), record={"dir": str(run)},
            pipeline={"perception": False}), guidance={"policy": "none"}))

    run = tmp_path / "flights" / "run1"
    with pytest.raises(MavlinkError, match="cannot resolve host"):
        app(run).open()
    assert not run.exists() and (tmp_path / "flights").exists()  # only what it made is removed
    old = tmp_path / "old"
    (old / "bag").mkdir(parents=True)
    (old / "config.yaml").write_text("the old flight's config\n")
    with pytest.raises(LiveError, match="a recording already exists there"):
        app(old).open()
    assert (old / "config.yaml").read_text() == "the old flight's config\n" and (old / "bag").is_dir()


def test_external_nav_on_a_serial_link_must_fit_its_baud_rate():
    ok = LiveConfig(mavlink={"url": "/dev/ttyAMA0", "baud": 57600}, external_nav={"enabled": True})
    assert ok.external_nav.rate_hz == 8.0
    with pytest.raises(ValueError, match=r"external_nav.rate_hz 20 with setpoint_rate_hz 20 sends 6221 bytes/s, over "
                                         r"80 % of the 57600-baud serial link \(4608 bytes/s\)"):
        LiveConfig(mavlink={"url": "/dev/ttyAMA0", "baud": 57600}, external_nav={"enabled": True, "rate_hz": 20})
    LiveConfig(mavlink={"url": "/dev/ttyAMA0", "baud": 921600}, external_nav={"enabled": True, "rate_hz": 20})
    LiveConfig(mavlink={"url": "udpin:0.0.0.0:14550"}, external_nav={"enabled": True, "rate_hz": 50})


def test_external_nav_sends_healthy_states_at_its_rate_with_their_quality():
    import types

    from eval.live import LiveApp, LiveReport
    from saa_nav.states import Health

    app = LiveApp.__new__(LiveApp)  # only the ODOMETRY feed: the link's message is in tests/test_mavlink.py
    app.cfg = SaaConfig(live=LiveConfig(external_nav={"enabled": True, "rate_hz": 10}))
    app.report = LiveReport()
    app._odom_last_ns, app._odom_resets = None, 3
    app.clock_ns = lambda: 10_000_000_000
    sent = []
    app.link = types.SimpleNamespace(send_odometry=lambda *a: sent.append(a))
    app.nav_watch = app._new_nav_watch()
    cov = np.diag(np.arange(1.0, 10.0))

    def state(t_ms, health):
        return types.SimpleNamespace(t_ns=t_ms * 1_000_000, T_world_body=np.eye(4), v_world_mps=np.zeros(3),
                                     covariance=cov, health=health)

    for t_ms in range(0, 1000, 20):  # 50 Hz IMU-rate states
        app._external_nav(state(t_ms, Health.OK if t_ms < 600 else Health.DEGRADED))
    app._external_nav(state(1000, Health.DIVERGED))  # an unhealthy localizer: nothing
    app._external_nav(state(1100, Health.INITIALIZING))
    assert [a[0] // 1_000_000 for a in sent] == list(range(0, 1000, 100))  # 10 Hz
    assert [a[6] for a in sent] == [100] * 6 + [50] * 4 and {a[5] for a in sent} == {3}
    np.testing.assert_array_equal(sent[0][3], [4.0, 5.0, 6.0])  # position variances (covariance rows 3-5)
    np.testing.assert_array_equal(sent[0][4], [7.0, 8.0, 9.0])
    assert len(app.report.odometry_delay_ns) == 10
    app.cfg = SaaConfig()  # off by default
    app._external_nav(state(5000, Health.OK))
    assert len(sent) == 10


def test_a_navigation_estimate_stamped_ahead_of_the_clock_is_not_healthy():
    # before: only an old estimate counted as unhealthy; one stamped 10 s ahead (a clock fault) passed as fresh
    import types

    from eval.live import LiveApp
    from saa_guidance.frames import HeadingAlignment, HeadingAlignmentConfig
    from saa_nav.states import Health

    app = LiveApp.__new__(LiveApp)
    app.cfg = SaaConfig()
    app.alignment = HeadingAlignment(HeadingAlignmentConfig(mode="none"))
    app.nav_watch = app._new_nav_watch()
    now = 100_000_000_000
    app.nav_latest = types.SimpleNamespace(t_ns=now - 100_000_000, health=Health.OK, T_world_body=np.eye(4),
                                           v_world_mps=np.zeros(3))
    assert app._nav_health(now) == (True, "")
    app.nav_latest.t_ns = now + 10_000_000_000
    assert app._nav_health(now) == (False, "navigation estimate stamped ahead of the clock")
    app.nav_latest.t_ns = now + 100_000_000  # within nav_max_age_s: a mapping jitter, not a fault
    assert app._nav_health(now) == (True, "")


def test_a_frozen_or_absurd_navigation_estimate_is_not_healthy_and_not_sent_to_the_autopilot():
    # Review: a localizer frozen at one pose with fresh stamps, flagged healthy by itself, passed (its position
    # fed to the autopilot as ODOMETRY, the mission flown from it), and so did a finite position of 1e9 m.
    import types

    from eval.live import LiveApp, LiveReport
    from saa_guidance.frames import HeadingAlignment, HeadingAlignmentConfig
    from saa_nav.states import Health

    app = LiveApp.__new__(LiveApp)
    app.cfg = SaaConfig(live=LiveConfig(external_nav={"enabled": True, "rate_hz": 10}))
    app.alignment = HeadingAlignment(HeadingAlignmentConfig(mode="none"))
    app.report = LiveReport()
    app._odom_last_ns, app._odom_resets = None, 0
    app.clock_ns = lambda: 0
    sent = []
    app.link = types.SimpleNamespace(send_odometry=lambda *a: sent.append(a[0]))
    app.nav_watch = app._new_nav_watch()
    rng = np.random.default_rng(0)

    def state(t_ns, T, v=(0.0, 0.0, 0.0)):
        return types.SimpleNamespace(t_ns=t_ns, T_world_body=T, v_world_mps=np.asarray(v), covariance=None,
                                     health=Health.OK)

    def feed(s):
        app.nav_latest = s
        app.nav_watch.add(s)
        app._external_nav(s)
        return app._nav_health(s.t_ns)

    T = np.eye(4)
    for k in range(20):  # hovering: a pose that moves by noise only, at 10 Hz, is healthy
        T = T.copy()
        T[:3, 3] += 1e-4 * rng.standard_normal(3)
        assert feed(state(k * 100_000_000, T)) == (True, "")
    assert len(sent) == 20
    for k in range(20, 40):  # then the same pose re-stamped
        ok, why = feed(state(k * 100_000_000, T.copy(), (1.0, 0.0, 0.0)))
        assert ok == (k < 29)  # the last change was at k = 19: unhealthy from 1.0 s after it
        if not ok:
            assert why == f"navigation pose unchanged for {(k - 19) / 10:.1f} s with fresh stamps: a frozen localizer"
    assert len(sent) == 29  # and not sent on as ODOMETRY either
    T = T.copy()
    T[0, 3] += 0.01
    assert feed(state(4_000_000_000, T)) == (True, "")  # it moves again: healthy again
    far = np.eye(4)
    far[0, 3] = 1e9
    assert feed(state(4_100_000_000, far)) == (
        False, "navigation position 1e+09 m from the origin (live.pipeline.nav_max_distance_m 50000)")
    T = T.copy()
    T[1, 3] += 0.01
    assert feed(state(4_200_000_000, T, (0.0, 45.0, 0.0))) == (
        False, "navigation speed 45 m/s (live.pipeline.nav_max_speed_mps 30)")
    assert len(sent) == 30


def test_the_heading_to_the_autopilots_frame_is_an_event_when_measured_lost_and_found():
    import math
    import types

    from eval.live import LiveApp

    app = LiveApp.__new__(LiveApp)
    app._offset_seen = None
    answers = iter([None, None, math.radians(62.34), math.radians(62.3), None, None, math.radians(-5.0)])
    app.alignment = types.SimpleNamespace(enabled=True, offset=lambda now: (next(answers), ""))
    seen = []
    app._event = lambda t, text: seen.append((t, text))
    for t in range(7):
        app._watch_alignment(t)
    tail = " (the autopilot's ENU from the localizer's world frame)"
    assert seen == [(2, "heading to the autopilot's frame measured: +62.3 deg" + tail),
                    (6, "heading to the autopilot's frame measured again: -5.0 deg" + tail)]


def test_a_partial_vn200_groups_mapping_that_lost_what_the_driver_reads_is_refused_by_name(tmp_path):
    # a groups mapping replaces the default whole (a register holds what is listed); before, one that left out the
    # time group was accepted and the live IMU would have streamed packets making no sample
    (tmp_path / "notime.yaml").write_text("live:\n  vn200:\n    imu_groups:\n      imu: [Accel, AngularRate]\n")
    with pytest.raises(ConfigError, match=r"notime.yaml: invalid configuration: live.vn200.*imu_groups lacks a time "
                                          r"field.*list every group \(default: "):
        load_config(tmp_path / "notime.yaml")
    (tmp_path / "nogyro.yaml").write_text(
        "live:\n  vn200:\n    imu_source: uncompensated\n    imu_groups:\n      time: [TimeStartup]\n"
        "      imu: [Accel, AngularRate]\n")
    with pytest.raises(ConfigError, match=r"imu_groups lacks an accelerometer and gyro pair for imu_source "
                                          r"'uncompensated'"):
        load_config(tmp_path / "nogyro.yaml")
    (tmp_path / "nopos.yaml").write_text("live:\n  vn200:\n    gnss_groups:\n      time: [TimeStartup]\n")
    with pytest.raises(ConfigError, match=r"gnss_groups lacks a GNSS position"):
        load_config(tmp_path / "nopos.yaml")
    # a complete mapping is taken as given, and a GNSS output that is off needs no GNSS fields
    (tmp_path / "ok.yaml").write_text(
        "live:\n  vn200:\n    imu_source: uncompensated\n    gnss_rate_hz: null\n    gnss_groups: {}\n"
        "    imu_groups:\n      common: [TimeStartup, Imu]\n")
    c = load_config(tmp_path / "ok.yaml")
    assert c.live.vn200.imu_groups == {"common": ["TimeStartup", "Imu"]} and c.live.vn200.gnss_rate_hz is None


def test_setpoints_beyond_the_guidance_limits_are_cut_before_the_autopilot():
    # before: the lead guidance adds to its shaped command while avoiding (autopilot_lead_s x the command's
    # acceleration) went to the autopilot unlimited: 5.11 m/s in a full-speed turn against max_speed_mps 5.0
    import types

    from eval.live import LiveApp
    from saa_guidance.config import GuidanceConfig
    from saa_guidance.follower import CommandShaper
    from saa_guidance.guidance import GuidanceOutput, Reason
    from saa_guidance.supervisor import Supervisor
    from saa_nav.states import Health

    g = GuidanceConfig()
    shaper, peak = CommandShaper(g.limits), np.zeros(3)
    for target in ([5.0, 0.0, 0.0], [0.0, 5.0, 0.0]):  # full speed east, then a turn north
        for _ in range(100):
            v = shaper.step(np.array(target), 0.05, g.predictive.autopilot_lead_s)
            peak = v if np.linalg.norm(v) > np.linalg.norm(peak) else peak
    assert np.linalg.norm(peak) > g.limits.max_speed_mps + 0.05  # what guidance can hand over

    cfg = SaaConfig(live=LiveConfig(alignment={"mode": "none"}))
    app = LiveApp(cfg)
    now = 50_000_000_000
    sent = []

    def send_velocity(v, yr):
        sent.append((np.asarray(v, dtype=float), yr))
        return types.SimpleNamespace(t_ns=now, to_json=dict)

    app.link = types.SimpleNamespace(kind="ardupilot", mode="GUIDED", armed=True, last_heartbeat_ns=now,
                                     landed_state=None, lost=None, n_lost=0, take_heartbeats=tuple,
                                     send_velocity=send_velocity)
    app.supervisor = Supervisor(cfg.live.supervisor)
    app.lidar_last_ns = app.imu_last_ns = now
    app.nav_latest = types.SimpleNamespace(t_ns=now, health=Health.OK, position_m=np.zeros(3),
                                           v_world_mps=np.zeros(3), T_world_body=np.eye(4))
    out = iter([(peak, 0.9), (np.array([0.0, 0.0, -3.0]), -0.1), (np.array([1.0, 2.0, 0.5]), 0.2)])
    app.guidance = types.SimpleNamespace(
        step=lambda t, nav, tracks, t_tracks: GuidanceOutput(t, *next(out), Reason.AVOIDING, 0.0))
    for k in range(3):
        app._control(now + k * 50_000_000)
    assert [str(app.supervisor.state)] == ["active"] and len(sent) == 3
    (v0, yr0), (v1, yr1), (v2, yr2) = sent
    assert np.linalg.norm(v0) == pytest.approx(g.limits.max_speed_mps) and yr0 == g.limits.max_yaw_rate_radps
    np.testing.assert_allclose(v0 / np.linalg.norm(v0), peak / np.linalg.norm(peak))  # its direction kept
    np.testing.assert_array_equal(v1, [0.0, 0.0, -g.limits.max_vertical_speed_mps])
    np.testing.assert_array_equal(v2, [1.0, 2.0, 0.5])  # inside the limits: as guidance gave it
    assert (yr1, yr2) == (-0.1, 0.2) and app.report.setpoints_limited == 2
    assert [e for _, e in app.report.events if "cut to the limits" in e] == [
        f"guidance setpoint {np.round(peak, 2).tolist()} m/s, yaw rate 0.90 rad/s cut to the limits (guidance.limits: "
        "5 m/s, vertical 1.5 m/s, yaw rate 0.5 rad/s); later ones are counted"]


def test_the_mission_is_turned_by_the_heading_offset_found_usable_when_control_is_taken():
    # before: the mission's waypoints were turned by the heading offset asked for again at a later clock reading;
    # when that one had just become unusable (a pair leaving the 2 s window) the taking of control ended the session
    # with "TypeError: bad operand type for unary -: 'NoneType'"
    import math
    import types

    from eval.live import LiveApp
    from saa_guidance.frames import HeadingAlignment
    from saa_guidance.supervisor import Supervisor
    from saa_nav.states import Health

    cfg = SaaConfig(live=LiveConfig(pipeline={"mission_waypoints_m": [[10.0, 0.0, 0.0]]}))
    app = LiveApp(cfg)
    now = 50_000_000_000
    app.alignment = types.SimpleNamespace(
        enabled=True, offset=lambda t: (math.radians(30.0), "") if t in (now, now + 50_000_000) else
        (None, "fewer than 5 pairs"))
    app.link = types.SimpleNamespace(kind="ardupilot", mode="GUIDED", armed=True, last_heartbeat_ns=now,
                                     landed_state=None, lost=None, n_lost=0, take_heartbeats=tuple,
                                     send_velocity=lambda v, yr: types.SimpleNamespace(t_ns=now, to_json=dict))
    app.supervisor = Supervisor(cfg.live.supervisor)
    app.lidar_last_ns = app.imu_last_ns = now
    app.nav_latest = types.SimpleNamespace(t_ns=now, health=Health.OK, position_m=np.array([1.0, 2.0, 3.0]),
                                           v_world_mps=np.zeros(3), T_world_body=np.eye(4))
    app._control(now)  # the supervisor takes control ...
    app._control(now + 50_000_000)  # ... and the mission starts at the next step
    assert str(app.supervisor.state) == "active" and app.guidance is not None
    end = app.guidance.mission.sample(1e6)[0] - app.nav_origin
    np.testing.assert_allclose(end, HeadingAlignment.rotate([10.0, 0.0, 0.0], -math.radians(30.0)), atol=1e-9)


def _fake_app(mode: str = "GUIDED"):
    """A LiveApp with a stand-in link (what it was asked to send is in ``sent``) and navigation, not opened."""
    import types

    from eval.live import LiveApp
    from saa_guidance.supervisor import Supervisor
    from saa_nav.states import Health

    cfg = SaaConfig(live=LiveConfig(alignment={"mode": "none"}))
    app = LiveApp(cfg)
    now = 50_000_000_000
    sent: list = []
    pending: list = []

    def send_velocity(v, yr):
        sent.append(("velocity", np.asarray(v, dtype=float).tolist(), yr))
        return types.SimpleNamespace(t_ns=now, to_json=dict)

    def take_heartbeats():
        out = tuple(pending)
        pending.clear()
        return out

    app.link = types.SimpleNamespace(kind="ardupilot", mode=mode, armed=True, last_heartbeat_ns=now,
                                     landed_state=None, lost=None, n_lost=0, take_heartbeats=take_heartbeats,
                                     send_velocity=send_velocity,
                                     request_mode=lambda m: sent.append(("mode", m)))
    app.supervisor = Supervisor(cfg.live.supervisor)
    app.lidar_last_ns = app.imu_last_ns = now
    app.nav_latest = types.SimpleNamespace(t_ns=now, health=Health.OK, position_m=np.zeros(3),
                                           v_world_mps=np.zeros(3), T_world_body=np.eye(4))
    return app, now, sent, pending


def test_a_session_ending_after_the_pilot_changed_mode_does_not_ask_for_the_hold_mode():
    # before: a session that ended (its duration, stop(), an error, Ctrl-C) between the link's poll of the pilot's
    # heartbeat and the supervisor's next step asked for LOITER: the pilot's RTL (or LAND, ALT_HOLD) was overridden
    app, now, sent, pending = _fake_app()
    app._control(now)
    assert str(app.supervisor.state) == "active"
    sent.clear()
    app.link.mode = "RTL"  # the pilot's switch, polled; the supervisor has not stepped since
    pending.append(("RTL", True))
    app._hand_over("stopped")
    assert [s for s in sent if s[0] == "mode"] == [] and app.report.mode_requests == []
    assert app.report.events[-1][1] == ("session ended while commanding (stopped): the autopilot is in RTL now (the "
                                        "pilot's or a ground station's mode): nothing sent; stopped commanding")
    # a mode left and back between the last step and the end counts too
    app, now, sent, pending = _fake_app()
    app._control(now)
    sent.clear()
    pending.extend([("ALT_HOLD", True), ("GUIDED", True)])
    app._hand_over("stopped")
    assert sent == [] and "the autopilot is in ALT_HOLD now" in app.report.events[-1][1]
    # still in GUIDED: zero velocity and LOITER, as before
    app, now, sent, pending = _fake_app()
    app._control(now)
    sent.clear()
    app._hand_over("stopped")
    assert sent == [("velocity", [0.0, 0.0, 0.0], 0.0), ("mode", "LOITER")]


def test_in_guided_on_the_ground_the_mission_starts_once_the_vehicle_is_in_the_air():
    # the supervisor holds a vehicle in OFFBOARD/GUIDED on the ground (take-off is the pilot's): the mission (station
    # keeping here) must start where the vehicle is once in the air, not at the spot it took off from
    app, now, sent, _ = _fake_app()
    app.link.landed_state = "on_ground"

    def step(k: int) -> None:
        t = now + k * 50_000_000
        app.lidar_last_ns = app.imu_last_ns = app.link.last_heartbeat_ns = app.nav_latest.t_ns = t
        app._control(t)

    for k in range(3):
        step(k)
    assert str(app.supervisor.state) == "active" and app.guidance is None
    assert sent and all(s == ("velocity", [0.0, 0.0, 0.0], 0.0) for s in sent)
    app.link.landed_state = "in_air"
    app.nav_latest.position_m = np.array([0.0, 0.0, 10.0])  # taken off (by a ground station's take-off)
    for k in range(3, 5):
        step(k)
    assert str(app.supervisor.state) == "active" and app.guidance is not None
    np.testing.assert_array_equal(app.nav_origin, [0.0, 0.0, 10.0])
