"""The live sensor drivers with real data: the VLP-16 pcap over UDP loopback, a VectorNav .vnbin over a pty, a camera
from a video file, and the replay tool's encoders."""

from __future__ import annotations

import os
import socket
import time
import tty

import numpy as np
import pytest
from conftest import data_file

from hw.errors import ConfigError
from hw.lidar_udp import LidarUdpConfig, LidarUdpError, VelodyneUdpDriver, host_clock_offset_ns, make_decoder
from hw.pcap import iter_udp
from hw.recording import SkipCounter
from hw.records import ImuSample, LidarScan
from hw.vectornav import VectorNavRecording, VnBinaryParser, encode_binary_packet, packet_to_records
from hw.vn_serial import VnSerialConfig, VnSerialDriver, VnSerialError


def _udp_driver(**kw) -> VelodyneUdpDriver:
    return VelodyneUdpDriver(LidarUdpConfig(bind_address="127.0.0.1", data_port=0, position_port=0, **kw)).open()


def _send_paced(datagrams, drv: VelodyneUdpDriver, speed: float = 1.0):
    dp, pp = drv.ports
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    batches = []
    t0, w0 = datagrams[0].host_t_ns, time.monotonic_ns()
    try:
        for d in datagrams:
            while time.monotonic_ns() - w0 < (d.host_t_ns - t0) / speed:
                batches += drv.poll_batches()
            tx.sendto(d.payload, ("127.0.0.1", dp if d.dst_port == 2368 else pp))
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            batches += drv.poll_batches()
    finally:
        tx.close()
    return batches + drv.flush()


def test_real_vlp16_pcap_over_udp_loopback(shared_data):
    path = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    dg = list(iter_udp(path, SkipCounter()))
    data = [d.payload for d in dg if d.dst_port == 2368]
    assert len(data) == 84 and sum(d.dst_port == 8308 for d in dg) == 16
    with _udp_driver() as drv:
        t_send = time.monotonic_ns()
        batches = _send_paced(dg, drv)
        scans = [drv.decode(b) for b in batches]
        st = drv.stats
    assert st.data_packets == 84 and st.position_packets == 16 and st.gaps == 0 and st.wrong_size == 0
    assert st.last_position is not None and st.last_position.pps_status == 0  # no GPS on this capture
    # every packet arrived, in order, cut where the azimuth wraps: the same points as decoding the capture at once
    assert sum(len(b.packets) for b in batches) == 84
    assert [p for b in batches for _, p in b.packets] == data
    ref = make_decoder(LidarUdpConfig()).decode(data, None)
    got = np.vstack([s.points_xyz for s in scans])
    assert got.shape == ref.xyz.shape
    np.testing.assert_array_equal(np.sort(got, axis=0), np.sort(ref.xyz, axis=0))
    # 0.11 s of capture = 1.1 rotations, cut where the azimuth wraps through 0 (straight ahead)
    assert len(scans) == 2
    az = [np.degrees(np.arctan2(-s.points_xyz[:, 1], s.points_xyz[:, 0])) % 360 for s in scans]
    tail0 = az[0][-50:]
    # whole packets: the first scan may end up to one packet (< 5 deg) past the wrap
    assert np.all((tail0 > 350) | (tail0 < 5)) and az[1][:50].max() < 10 and az[1][:50].min() < 5
    # times are on the receive (monotonic) clock: each scan ends just before its last packet arrived
    for b, s in zip(batches, scans, strict=True):
        assert 0 <= b.arrival_ns - s.t_end_ns < 50_000_000
        assert s.t_ns >= t_send - 10_000_000
    # point times follow the sensor's own packet clock: the spin rate comes out at the VLP-16's 600 rpm
    s = scans[1]
    rate_dps = (az[1][-1] - az[1][0]) / ((s.t_end_ns - s.t_ns) * 1e-9)
    assert rate_dps == pytest.approx(3600.0, rel=0.05)


def test_host_clock_offset_follows_the_least_delayed_packet():
    from hw.velodyne import encode_vlp16_packets

    rng = np.random.default_rng(1)
    n = 2000
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.column_stack([10 * np.cos(az), -10 * np.sin(az), np.zeros(n)])
    ring = np.full(n, 8, np.uint16)
    off = np.round(np.linspace(0, 0.099e9, n) / 55_296).astype(np.int64) * 55_296 * 2 + 2_304 * 1
    scan = LidarScan(3_600_000_000_000 * 5 + 123_456_000, pts, off, np.zeros(n, np.float32), ring)
    packets = encode_vlp16_packets(scan, drop_collisions=True)
    shift = 987_654_321_000
    delays = rng.uniform(0.2e6, 3e6, len(packets)).astype(np.int64)
    delays[7] = 50_000  # the least delayed packet
    recv = [(t + 1_327_104 + shift + int(d), p) for (t, p), d in zip(packets, delays, strict=True)]
    off_est = host_clock_offset_ns(recv)
    # the sensor's hour is unknown, the offset is exact modulo the hour and the smallest delay
    assert (off_est - shift - 50_000) % 3_600_000_000_000 == 0


def test_lidar_driver_errors():
    with _udp_driver() as a:
        port = a.ports[0]
        with pytest.raises(LidarUdpError, match=rf"cannot listen for LIDAR packets on 127.0.0.1:{port}"):
            VelodyneUdpDriver(LidarUdpConfig(bind_address="127.0.0.1", data_port=port, position_port=None)).open()
    drv = VelodyneUdpDriver(LidarUdpConfig())
    with pytest.raises(LidarUdpError, match="not open"):
        drv.poll()


def test_lidar_driver_ignores_foreign_sources_and_wrong_sizes():
    with _udp_driver(sensor_address="127.0.0.2") as drv:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(b"\x00" * 1206, ("127.0.0.1", drv.ports[0]))
        tx.close()
        time.sleep(0.05)
        assert drv.poll() == [] and drv.stats.foreign_datagrams == 1 and drv.stats.data_packets == 0
    with _udp_driver() as drv:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.sendto(b"\x00" * 100, ("127.0.0.1", drv.ports[0]))
        tx.close()
        time.sleep(0.05)
        drv.poll()
        assert drv.stats.wrong_size == 1


# ------------------------------------------------------------------------------------------------------ VN-200
@pytest.fixture()
def pty_pair():
    m, s = os.openpty()
    tty.setraw(m)
    tty.setraw(s)
    yield m, os.ttyname(s)
    os.close(m)
    os.close(s)


def _feed_pty(master: int, data: bytes, drv: VnSerialDriver, chunk: int = 700, pause_s: float = 0.002):
    """Write fast (faster than the sensor would): the measurements, not the stamps, are what this checks."""
    out = []
    for i in range(0, len(data), chunk):
        os.write(master, data[i:i + chunk])
        time.sleep(pause_s)
        out += drv.poll()
    t_end = time.monotonic() + 0.2
    while time.monotonic() < t_end:
        out += drv.poll()
        time.sleep(0.01)
    return out


def _feed_realtime(master: int, packets: list[bytes], period_s: float, drv: VnSerialDriver):
    """Write one packet per period, as the sensor does."""
    out = []
    t0 = time.monotonic()
    for k, p in enumerate(packets):
        while time.monotonic() < t0 + k * period_s:
            out += drv.poll()
            time.sleep(0.001)
        os.write(master, p)
    time.sleep(0.05)
    return out + drv.poll()


def test_real_vnbin_over_a_pty(shared_data, pty_pair):
    path = data_file(shared_data, "vectornav/VectorNav_Static/vn310-imu.vnbin")
    data = path.read_bytes()
    master, dev = pty_pair
    cfg = VnSerialConfig(port=dev, baud=115200, rate_hz=20.0, gnss_rate_hz=None, ack_timeout_s=0.05)
    with VnSerialDriver(cfg) as drv:
        cmds = os.read(master, 4096).split(b"\r\n")
        assert cmds[0] == b"$VNWRG,06,0*6C"  # ASCII output off first, then binary output 1 at 800/40 = 20 Hz
        assert cmds[1].startswith(b"$VNWRG,75,1,40,")
        recs = _feed_pty(master, data, drv)
        imu = [r for k, r in recs if k == "imu"]
        ref = [r for r in VectorNavRecording(path, kinds=["imu"])]
        assert len(imu) == len(ref) == 690
        # the same measurements as the file reader, bit for bit; the stamps moved onto the monotonic clock
        np.testing.assert_array_equal(np.array([r.accel_mps2 for r in imu]), np.array([r.accel_mps2 for r in ref]))
        np.testing.assert_array_equal(np.array([r.gyro_radps for r in imu]), np.array([r.gyro_radps for r in ref]))
        assert drv.stats.gaps == 0 and drv.parser_counters["crc_errors"] == 0
        assert drv.stats.rate_hz() == pytest.approx(20.0, rel=0.01)  # from the sensor's own clock
    # at the sensor's pace, the stamps land on the monotonic clock with the sensor's intervals
    parser = VnBinaryParser()
    frames = []
    for pkt in parser.feed(data)[:30]:
        frames.append(data[pkt.offset:pkt.offset + len(encode_binary_packet(dict(pkt.fields)))])
    with VnSerialDriver(cfg.model_copy(update={"configure": False})) as drv:
        t_start = time.monotonic_ns()
        recs = [r for k, r in _feed_realtime(master, frames, 0.05, drv) if k == "imu"]
    assert len(recs) == 30
    t = np.array([r.t_ns for r in recs])
    assert t_start <= t[0] <= t_start + 0.1e9 and t[-1] <= time.monotonic_ns()
    d = np.diff(t) - np.diff([r.t_ns for r in ref[:30]])
    assert np.median(np.abs(d)) < 1e6 and np.abs(d).max() < 30e6


def _imu_stream(n: int, rate_hz: float = 200.0, t0_ns: int = 5_000_000_000) -> list[bytes]:
    dt = int(1e9 / rate_hz)
    return [encode_binary_packet({"time.TimeStartup": t0_ns + k * dt, "imu.Accel": [0.1 * k, 0.0, -9.81],
                                  "imu.AngularRate": [0.0, 0.01, 0.0]}) for k in range(n)]


def test_vn_resync_after_bad_crc_and_partial_frame_and_gap_detection(pty_pair):
    master, dev = pty_pair
    pk = _imu_stream(400)
    bad = bytearray(pk[50])
    bad[10] ^= 0xFF  # a flipped byte: bad CRC
    stream = b"".join(pk[:50]) + bytes(bad) + pk[51][:7] + b"".join(pk[52:300]) + b"".join(pk[340:])
    cfg = VnSerialConfig(port=dev, configure=False)
    with VnSerialDriver(cfg) as drv:
        recs = _feed_pty(master, stream, drv)
        imu = [r for k, r in recs if k == "imu"]
        got = [int(round(r.accel_mps2[0] / 0.1)) for r in imu]
        # everything except the corrupt packet, the cut one and the 40 left out
        assert got == list(range(50)) + list(range(52, 300)) + list(range(340, 400))
        c = drv.parser_counters
        assert c["crc_errors"] >= 1 and c["resyncs"] >= 1
        # gaps: 49 -> 52 is 3 periods (> 2.5: a gap, 2 missing) and 299 -> 340 (40 missing)
        assert drv.stats.gaps == 2 and drv.stats.missing_packets == 2 + 40


def test_vn_restart_resets_the_alignment(pty_pair):
    master, dev = pty_pair
    first = _imu_stream(100, t0_ns=50_000_000_000)
    second = _imu_stream(100, t0_ns=1_000_000_000)  # the sensor restarted: TimeStartup from ~0 again
    with VnSerialDriver(VnSerialConfig(port=dev, configure=False)) as drv:
        recs = _feed_realtime(master, first + second, 0.005, drv)
    t = np.array([r.t_ns for _, r in recs])
    assert len(t) == 200 and drv.stats.sensor_restarts == 1
    # without the reset the second half would be stamped 49 s in the past
    assert np.all(np.diff(t) > -0.05e9) and abs(t[100] - t[99]) < 0.05e9


def test_vn_errors(tmp_path):
    with pytest.raises(VnSerialError, match="cannot open VN-200 serial port /nonexistent"):
        VnSerialDriver(VnSerialConfig(port="/nonexistent", configure=False)).open()
    with pytest.raises(ValueError, match="more than 90% of 115200 baud"):
        VnSerialConfig(baud=115200, rate_hz=400.0)
    with pytest.raises(ConfigError, match="does not divide the 800.0 Hz IMU rate"):
        VnSerialDriver(VnSerialConfig(rate_hz=30.0, baud=921600)).commands()


def test_vn_error_reply_raises(pty_pair):
    master, dev = pty_pair
    import threading

    def answer():
        time.sleep(0.05)
        os.write(master, b"$VNERR,03*72\r\n")

    th = threading.Thread(target=answer)
    th.start()
    with pytest.raises(VnSerialError, match=r"the sensor refused \$VNWRG,06,0\*6C: \$VNERR,03"):
        VnSerialDriver(VnSerialConfig(port=dev, ack_timeout_s=0.5)).open()
    th.join()


# ------------------------------------------------------------------------------------------------ replay encoders
def test_replay_imu_packet_round_trips_through_the_parser():
    from eval.replay import gnss_packet, imu_packet
    from hw.records import GnssFix

    q = np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])  # yaw 0.6 rad about up (ENU)
    rec = ImuSample(10, np.array([0.1, 0.2, 9.8]), np.array([0.01, -0.02, 0.03]), q)
    pkts = VnBinaryParser().feed(imu_packet(rec, 123_000_000) + gnss_packet(
        GnssFix(10, 34.6, -112.4, 1580.0, np.diag([1.0, 4.0, 9.0])), 123_500_000))
    (k, back), = packet_to_records(pkts[0])
    assert k == "imu" and back.t_ns == 123_000_000
    np.testing.assert_allclose(back.accel_mps2, rec.accel_mps2, atol=1e-6)
    np.testing.assert_allclose(back.gyro_radps, rec.gyro_radps, atol=1e-7)
    np.testing.assert_allclose(np.abs(back.q_wxyz_world_imu @ q), 1.0, atol=1e-6)
    (k, fix), = packet_to_records(pkts[1])
    assert k == "gnss1" and fix.lat_deg == pytest.approx(34.6) and fix.alt_m == pytest.approx(1580.0)
    np.testing.assert_allclose(np.diag(fix.position_covariance_m2), [1.0, 4.0, 9.0], rtol=1e-6)


def test_blind_packet_keeps_the_clock_and_drops_the_returns(shared_data):
    from eval.replay import blind_packet

    path = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    pk = [d.payload for d in iter_udp(path, SkipCounter()) if d.dst_port == 2368][:10]
    dec = make_decoder(LidarUdpConfig())
    blind = [blind_packet(p) for p in pk]
    assert dec.decode(pk, None).n_points > 1000 and dec.decode(blind, None).n_points == 0
    assert all(b[1200:] == p[1200:] and b[2:4] == p[2:4] for b, p in zip(blind, pk, strict=True))


def test_camera_from_a_video_file(tmp_path):
    import cv2

    from hw.camera_live import CameraCapture, CameraLiveConfig, CameraLiveError

    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (64, 48))
    for k in range(20):
        w.write(np.full((48, 64, 3), k * 10, np.uint8))
    w.release()
    with CameraCapture(CameraLiveConfig(device=str(path), rate_hz=100.0)) as cam:
        frames = []
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end and not (cam.ended and not frames[-1:] == []):
            frames += cam.poll()
            if cam.ended:
                frames += cam.poll()
                break
            time.sleep(0.02)
    assert len(frames) + cam.frames_dropped == 20 and cam.error is None
    assert frames[0].image.shape == (48, 64, 3)
    t = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(t) > 0) and (t[-1] - t[0]) > 0.5e9  # played at its own 20 fps
    with pytest.raises(CameraLiveError, match="cannot open camera"):
        CameraCapture(CameraLiveConfig(device=str(tmp_path / "none.avi"))).open()


def test_the_live_loop_passes_camera_frames_to_perception_with_their_pose_and_counts_the_rest():
    """The loop side of live camera confirmation: a frame of the calibrated size goes to the perception worker with
    the body pose carried to its stamp; wrong-size frames (one event), frames before navigation and frames beyond the
    worker's backlog are counted and skipped; camera confirmation off (or no perception) passes nothing."""
    from types import SimpleNamespace

    from eval.config import SaaConfig
    from eval.live import LiveApp
    from hw.records import CameraFrame

    class Worker:
        def __init__(self):
            self.items = []

        def put(self, item):
            self.items.append(item)

    cfg = SaaConfig.model_validate({"live": {"camera": {}, "pipeline": {"max_camera_backlog": 3}}})
    app = LiveApp(cfg, clock_ns=lambda: 5)
    app.perc_worker = Worker()
    W, H = cfg.rig.camera.width_px, cfg.rig.camera.height_px
    frame = CameraFrame(2_000_000_000, np.zeros((H, W, 3), np.uint8))
    app._frame_to_perception(frame)  # no navigation state yet
    assert app.report.camera_frames_skipped == {"size": 0, "no_pose": 1, "backlog": 0} and not app.perc_worker.items
    app.nav_latest = SimpleNamespace(t_ns=1_500_000_000, T_world_body=np.eye(4), v_world_mps=np.array([2.0, 0, 0]),
                                     covariance=None)
    for _ in range(2):
        app._frame_to_perception(CameraFrame(1, np.zeros((48, 64, 3), np.uint8)))
    assert app.report.camera_frames_skipped["size"] == 2 and not app.perc_worker.items
    assert len([e for _, e in app.report.events if "64x48 px" in e and f"{W}x{H}" in e]) == 1
    app._frame_to_perception(frame)
    tag, sent, T_wb = app.perc_worker.items[0]
    assert tag == "frame" and sent is frame
    np.testing.assert_allclose(T_wb[:3, 3], [1.0, 0.0, 0.0])  # carried 0.5 s at 2 m/s to the frame's stamp
    for _ in range(4):
        app._frame_to_perception(frame)
    assert len(app.perc_worker.items) == 3 and app.report.camera_frames_skipped["backlog"] == 2
    app._camera_worker_counts = {"frames": 2, "frame_errors": 0, "judged": 0, "confirmed": 0}  # the worker used 2
    app._frame_to_perception(frame)
    assert len(app.perc_worker.items) == 4
    for pipeline, policy in (({"camera_confirm": False}, "predictive"), ({"perception": False}, "none")):
        off = LiveApp(SaaConfig.model_validate({"live": {"camera": {}, "pipeline": pipeline},
                                                "guidance": {"policy": policy}}))
        assert not off._camera_confirm
        with pytest.raises(ConfigError, match="needs live.camera, live.pipeline.perception"):
            off.set_camera_confirm(True)  # nothing to confirm with: the worker was built without the confirmer
        off.set_camera_confirm(False)
    assert not LiveApp(SaaConfig())._camera_confirm  # no camera
    app.set_camera_confirm(False)  # saa bench live --camera's baseline: captured and recorded, not sent
    assert not app._camera_confirm
    app.set_camera_confirm(True)
    assert app._camera_confirm


def test_the_live_benchmark_camera_video(tmp_path):
    """saa bench live --camera plays a synthetic MJPG video of the calibrated camera's size: it opens through the
    live camera driver, holds the asked number of frames, and has texture (not one flat colour)."""
    import cv2

    from eval.cli_live import _bench_video

    video = _bench_video(tmp_path / "cam.avi", 1280, 720, seconds=2.0, fps=5.0)
    cap = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    assert len(frames) == 10 and frames[0].shape == (720, 1280, 3)
    assert float(frames[0].std()) > 20.0


def test_a_negative_camera_index_is_refused_before_opencv_sees_it():
    # OpenCV's VideoCapture(-1) ("any camera") segfaulted `saa live` where no camera is found
    from hw.camera_live import CameraLiveConfig

    with pytest.raises(ValueError, match=r"camera index must be 0 or more \(got -1\)"):
        CameraLiveConfig(device=-1)
    with pytest.raises(ValueError, match="camera device path is empty"):
        CameraLiveConfig(device=" ")
    assert CameraLiveConfig(device=0).device == 0 and CameraLiveConfig(device="/dev/video2").device == "/dev/video2"
