"""ROS 2 bag writer: exact write-then-read round trips, crash safety under SIGKILL, raw Velodyne scans, bad use."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hw import CameraFrame, GnssFix, GnssStatus, ImuSample, LidarScan, PoseStamped, open_recording
from hw.bag_writer import BagWriter, BagWriterError, quat_wxyz_from_rotation
from hw.rig import transform_from_xyz_rpy
from hw.rosbag import JsonMessage, RosbagRecording

ROOT = Path(__file__).resolve().parents[1]
T0 = 1_765_500_000_123_456_789


def make_records(seed: int = 0) -> list[tuple[str, object]]:
    rng = np.random.default_rng(seed)
    out: list[tuple[str, object]] = []
    for i in range(20):
        q = rng.normal(size=4)
        out.append(
            (
                "/imu/data",
                ImuSample(
                    T0 + i * 5_000_000,
                    rng.normal(size=3),
                    rng.normal(size=3),
                    q / np.linalg.norm(q) if i % 2 else None,
                    frame_id="imu_link",
                ),
            )
        )
    for k in range(2):
        n = 2000
        off = np.sort(rng.integers(0, 100_000_000, n))
        off[0] = 0
        out.append(
            (
                "/velodyne_points",
                LidarScan(
                    T0 + k * 100_000_000,
                    rng.uniform(-50, 50, (n, 3)),
                    off,
                    rng.uniform(0, 255, n).astype(np.float32),
                    rng.integers(0, 16, n).astype(np.uint16),
                    frame_id="velodyne",
                ),
            )
        )
    cov = np.array([[2.0, 0.1, 0.0], [0.1, 3.0, 0.0], [0.0, 0.0, 9.0]])
    out.append(("/fix", GnssFix(T0 + 7, 48.137154, 11.576124, 519.5, cov, GnssStatus.FIX)))
    out.append(("/fix", GnssFix(T0 + 200_000_007, 48.1372, 11.5762, 519.0, status=GnssStatus.NO_FIX)))
    for i in range(3):
        T = transform_from_xyz_rpy(rng.normal(size=3) * 10, rng.uniform(-3, 3, 3))
        out.append(("/truth/body", PoseStamped(T0 + 11 + i * 50_000_000, T)))
        out.append(("/truth/intruder", PoseStamped(T0 + 13 + i * 50_000_000, T, child_frame="intruder")))
    out.append(("/cam/image", CameraFrame(T0 + 17, rng.integers(0, 256, (36, 64, 3), dtype=np.uint8), "cam0")))
    out.append(("/cam/mono", CameraFrame(T0 + 19, rng.integers(0, 256, (36, 64), dtype=np.uint8), "cam1")))
    return out


def assert_same(a, b) -> None:
    assert type(a) is type(b) and a.t_ns == b.t_ns
    if isinstance(a, ImuSample):
        np.testing.assert_array_equal(a.accel_mps2, b.accel_mps2)
        np.testing.assert_array_equal(a.gyro_radps, b.gyro_radps)
        assert (a.q_wxyz_world_imu is None) == (b.q_wxyz_world_imu is None)
        if a.q_wxyz_world_imu is not None:
            np.testing.assert_array_equal(a.q_wxyz_world_imu, b.q_wxyz_world_imu)
        assert a.frame_id == b.frame_id
    elif isinstance(a, LidarScan):
        np.testing.assert_array_equal(b.points_xyz, a.points_xyz.astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(b.intensity, a.intensity)
        np.testing.assert_array_equal(b.ring, a.ring)
        # time float32 seconds: < 4 ns rounding at 0.1 s
        assert np.max(np.abs(b.t_offset_ns - a.t_offset_ns)) <= 4
        assert a.frame_id == b.frame_id
    elif isinstance(a, GnssFix):
        assert (a.lat_deg, a.lon_deg, a.alt_m, a.status) == (b.lat_deg, b.lon_deg, b.alt_m, b.status)
        np.testing.assert_array_equal(a.position_covariance_m2, b.position_covariance_m2)
    elif isinstance(a, PoseStamped):
        np.testing.assert_allclose(b.T_world_body, a.T_world_body, atol=1e-12)
        assert a.child_frame == b.child_frame
    elif isinstance(a, CameraFrame):
        np.testing.assert_array_equal(a.image, b.image)
        assert a.camera_id == b.camera_id


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_every_record_type(tmp_path, storage):
    recs = make_records()
    path = tmp_path / "bag"
    with BagWriter(path, storage=storage) as w:
        for topic, r in recs:
            w.write(topic, r)
        w.write_json("/mavlink/setpoints", T0 + 23, {"vx": 1.5, "mode": "GUIDED", "seq": [1, 2]})
        w.write_json("/mavlink/setpoints", T0 + 23, {"vx": 1.0})  # same tick: both are kept
    assert (path / "metadata.yaml").exists()
    with open_recording(path) as rec:
        kinds = {s.name: (s.kind, s.count) for s in rec.streams()}
        got = list(rec)
        assert not rec.skipped
    assert kinds == {
        "/cam/image": ("camera", 1),
        "/cam/mono": ("camera", 1),
        "/fix": ("gnss", 2),
        "/imu/data": ("imu", 20),
        "/truth/body": ("truth", 3),
        "/truth/intruder": ("truth", 3),
        "/velodyne_points": ("lidar", 2),
    }
    want = sorted(recs, key=lambda tr: (tr[1].t_ns, tr[0]))
    assert len(got) == len(want)
    for (_, a), b in zip(want, got, strict=True):
        assert_same(a, b)
    with open_recording(path, topics=["/mavlink/setpoints", "/fix"]) as rec:
        sel = list(rec)
    assert sel[1] == JsonMessage(T0 + 23, "/mavlink/setpoints", {"vx": 1.5, "mode": "GUIDED", "seq": [1, 2]})
    assert sel[2] == JsonMessage(T0 + 23, "/mavlink/setpoints", {"vx": 1.0})
    assert [type(r).__name__ for r in sel] == ["GnssFix", "JsonMessage", "JsonMessage", "GnssFix"]


def test_jpeg_images_and_ros2_reader_of_rosbags(tmp_path):
    img = np.zeros((48, 64, 3), np.uint8)
    img[:, 32:] = (0, 200, 50)
    path = tmp_path / "j"
    with BagWriter(path, image_format="jpeg") as w:
        w.write("/cam", CameraFrame(T0, img))
    with RosbagRecording(path) as rec:
        assert rec.topics == {"/cam": "sensor_msgs/msg/CompressedImage"}
        (frame,) = list(rec)
    assert frame.image.shape == img.shape and np.abs(frame.image.astype(int) - img).mean() < 3


def test_quaternion_from_rotation_round_trip():
    from hw.rosbag import _rotation_from_wxyz

    rng = np.random.default_rng(1)
    for rpy in list(rng.uniform(-np.pi, np.pi, (50, 3))) + [(np.pi, 0, 0), (0, np.pi, 0), (0, 0, np.pi)]:
        R = transform_from_xyz_rpy((0, 0, 0), rpy)[:3, :3]
        q = quat_wxyz_from_rotation(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(_rotation_from_wxyz(q), R, atol=1e-12)


CHILD = r"""
import sys, time
import numpy as np
from hw.bag_writer import BagWriter
from hw.records import ImuSample
w = BagWriter(sys.argv[1], storage=sys.argv[2], durable_every_s=1.0).open()
k = 0
while True:
    w.write("/imu", ImuSample(time.time_ns(), np.array([0.0, 0.0, 9.81]), np.array([0.0, 0.0, k * 1e-3])))
    k += 1
    if k == 1:
        print("writing", flush=True)
    time.sleep(0.005)
"""


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_sigkill_loses_at_most_about_one_second(tmp_path, storage):
    path = tmp_path / "live"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), storage], stdout=subprocess.PIPE, cwd=ROOT, env=env
    )
    try:
        assert proc.stdout.readline().strip() == b"writing"
        time.sleep(2.6)
        t_kill = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (path / "metadata.yaml").exists()  # the bag was never closed
    with open_recording(path) as rec:
        got = list(rec)
    k = [round(r.gyro_radps[2] * 1e3) for r in got]  # the sample index, in mrad/s (within any IMU's range)
    assert k == list(range(len(k)))  # nothing lost before the last durable point, no gap
    lost_s = (t_kill - got[-1].t_ns) * 1e-9
    # durable_every_s = 1.0; the margin covers a timer tick delayed on a loaded 2-core machine
    assert lost_s < 1.6, f"lost {lost_s:.2f} s"
    assert len(got) > 100


def test_velodyne_scan_packets_round_trip(shared_data, tmp_path):
    from conftest import data_file

    from hw.pcap import iter_udp
    from hw.recording import SkipCounter
    from hw.velodyne import DATA_PACKET_SIZE, VelodyneDecoder

    pcap = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    grams = [g for g in iter_udp(pcap, SkipCounter()) if len(g.payload) == DATA_PACKET_SIZE][:40]
    packets = [(g.host_t_ns, g.payload) for g in grams]
    path = tmp_path / "v"
    with BagWriter(path) as w:
        w.write_velodyne_scan("/velodyne_packets", packets[0][0], packets)
        with pytest.raises(BagWriterError, match="packet 0 has 10 bytes, expected 1206"):
            w.write_velodyne_scan("/velodyne_packets", packets[0][0], [(1, b"x" * 10)])
    with open_recording(path) as rec:
        assert [s.msgtype for s in rec.streams()] == ["velodyne_msgs/msg/VelodyneScan"]
        (scan,) = list(rec)
    ref = VelodyneDecoder("VLP16").decode([p for _, p in packets], [t for t, _ in packets])
    order = np.argsort(ref.t_ns, kind="stable")
    assert scan.n_points == ref.n_points > 1000
    # Firing times relative to the scan as decoded; absolute times on the packet stamps' clock (this capture's
    # sensor clock is ~29 min away from the capture host's, which a top-of-hour merge would not notice).
    np.testing.assert_array_equal(scan.t_offset_ns, ref.t_ns[order] - ref.t_ns[order][0])
    assert 0 <= packets[0][0] - scan.t_ns < 5_000_000
    np.testing.assert_array_equal(scan.points_xyz, ref.xyz[order])
    np.testing.assert_array_equal(scan.ring, ref.ring[order])


def test_bad_use_is_one_clear_error(tmp_path):
    path = tmp_path / "b"
    with BagWriter(path) as w:
        w.write("/imu", ImuSample(T0, np.zeros(3), np.zeros(3)))
        with pytest.raises(BagWriterError, match="topic /imu carries sensor_msgs/msg/Imu, cannot also carry"):
            w.write("/imu", GnssFix(T0, 1.0, 2.0, 3.0))
        with pytest.raises(BagWriterError, match="a 'intruder' pose needs a topic name with 'intruder'"):
            w.write("/truth", PoseStamped(T0, np.eye(4), child_frame="intruder"))
        with pytest.raises(BagWriterError, match="cannot write a str"):
            w.write("/x", "hello")
        with pytest.raises(BagWriterError, match="not JSON-serialisable"):
            w.write_json("/j", T0, {"x": object()})
    with pytest.raises(BagWriterError, match="exists already"):
        BagWriter(path).open()
    with pytest.raises(BagWriterError, match="storage must be 'mcap' or 'sqlite3'"):
        BagWriter(tmp_path / "c", storage="zip")
    w = BagWriter(tmp_path / "d")
    with pytest.raises(BagWriterError, match="writer is not open"):
        w.write_json("/j", T0, {})


@pytest.mark.parametrize("closed", [True, False])
def test_ros2_bag_folder_named_dot_bag(tmp_path, closed):
    path = tmp_path / "flight.bag"
    w = BagWriter(path).open()
    w.write("/imu", ImuSample(T0, np.zeros(3), np.ones(3)))
    w.flush()
    if closed:
        w.close()
    with open_recording(path) as rec:
        assert [s.msgtype for s in rec.streams()] == ["sensor_msgs/msg/Imu"]
        (imu,) = list(rec)
    assert imu.t_ns == T0
    w.close()


def _with_chunk_crcs(mcap: Path) -> list[tuple[int, int]]:
    """Fill in the CRC of every (uncompressed) chunk of ``mcap``, as ros2 bag's own mcap writer does (rosbags writes
    0, "no CRC"); returns each chunk's records as (offset, length)."""
    import binascii
    import struct

    b = bytearray(mcap.read_bytes())
    pos, chunks = 8, []
    while pos + 9 <= len(b):
        op, (length,) = b[pos], struct.unpack_from("<Q", b, pos + 1)
        if op == 0x06:
            body = pos + 9
            (clen,) = struct.unpack_from("<I", b, body + 28)
            assert bytes(b[body + 32 : body + 32 + clen]) == b""  # uncompressed
            (rlen,) = struct.unpack_from("<Q", b, body + 32 + clen)
            rec0 = body + 40 + clen
            struct.pack_into("<I", b, body + 24, binascii.crc32(bytes(b[rec0 : rec0 + rlen])))
            chunks.append((rec0, rlen))
        if op in (0x0F, 0x02):  # DataEnd, Footer
            break
        pos += 9 + length
    mcap.write_bytes(bytes(b))
    return chunks


def test_a_damaged_checksummed_mcap_chunk_is_skipped_and_counted(tmp_path):
    # A ros2 bag's mcap carries a CRC per chunk. rosbags stops the whole read at a chunk whose CRC fails (before:
    # "cannot read past ... Chunk checksum mismatch", every later message lost); now that chunk alone is skipped.
    path = tmp_path / "c"
    with BagWriter(path) as w:
        for k in range(30):
            w.write("/imu", ImuSample(T0 + k * 10_000_000, np.zeros(3), np.array([0.0, 0.0, float(k)])))
            if k % 10 == 9:
                w.flush()  # closes the chunk: three chunks of ten samples
    mcap = next(path.glob("*.mcap"))
    chunks = _with_chunk_crcs(mcap)
    assert len(chunks) == 3
    with open_recording(path) as rec:
        assert len(list(rec)) == 30 and not rec.skipped  # good CRCs read as before
    rec0, rlen = chunks[1]
    data = bytearray(mcap.read_bytes())
    data[rec0 + rlen - 3] ^= 0xFF  # inside the last sample of the middle chunk
    mcap.write_bytes(bytes(data))
    with open_recording(path) as rec:
        gyro_z = [r.gyro_radps[2] for r in rec]
        assert rec.skipped == {(path.name, "mcap chunks with a bad checksum"): 1, (path.name, "messages in them"): 10}
    assert gyro_z == [float(k) for k in (*range(10), *range(20, 30))]


def test_mcap_chunks_carry_their_crc_so_a_damaged_one_is_skipped_and_counted(tmp_path):
    """rosbags' mcap writer leaves each chunk's CRC at 0 ("not computed"); ours fills it in, so a flipped byte in
    a recording costs its chunk, counted, instead of being decoded as good data."""
    path = tmp_path / "bag"
    with BagWriter(path) as w:
        for i in range(8000):
            w.write("/imu", ImuSample(1_700_000_000_000_000_000 + i * 5_000_000, np.array([0.0, 0.0, 9.8]),
                                      np.zeros(3)))
    rec = open_recording(path)
    assert sum(1 for _ in rec) == 8000 and not rec.skipped
    f = next(path.glob("*.mcap"))
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0xFF
    f.write_bytes(bytes(b))
    rec = open_recording(path)
    n = sum(1 for _ in rec)
    lost = rec.skipped[("bag", "messages in them")]
    assert rec.skipped[("bag", "mcap chunks with a bad checksum")] == 1
    assert 0 < lost < 8000 and n == 8000 - lost
