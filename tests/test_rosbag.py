"""ROS bag reader: real husky bag against a direct rosbags read, point-cloud layouts, and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import data_file

from hw import GnssStatus, ImuSample, LidarScan, PoseStamped, ReaderError, open_recording
from hw.pointcloud2 import azimuth_times_ns, point_times_ns
from hw.rosbag import JsonMessage, RosbagRecording, salvage_mcap

T0 = 1_432_235_498_000_000_000  # an epoch-scale stamp, as real bags carry


# ------------------------------------------------------------------------------------------------ helpers


class Ros1Bag:
    """Build a tiny ROS 1 bag with rosbags' own writer and typestore (what a ROS 1 recorder produces)."""

    def __init__(self, path: Path, bz2_chunk_bytes: int | None = None) -> None:
        from rosbags.rosbag1 import Writer
        from rosbags.typesys import Stores, get_typestore

        self.ts = get_typestore(Stores.ROS1_NOETIC)
        self.T = self.ts.types
        self.w = Writer(path)
        if bz2_chunk_bytes is not None:  # bz2-compressed chunks of about this many bytes, as `rosbag record -j`
            self.w.set_compression(Writer.CompressionFormat.BZ2)
            self.w.chunk_threshold = bz2_chunk_bytes
        self.w.open()
        self.conns: dict[str, object] = {}

    def header(self, t_ns: int, frame: str = "base"):
        sec, nsec = divmod(t_ns, 1_000_000_000)
        return self.T["std_msgs/msg/Header"](
            seq=0, stamp=self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
        )

    def put(self, topic: str, msgtype: str, msg, t_rec: int) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        self.w.write(self.conns[topic], t_rec, self.ts.serialize_ros1(msg, msgtype))

    def imu(self, topic: str, t_ns: int, t_rec: int | None = None, ocov0: float = -1.0, q=(0.0, 0.0, 0.0, 1.0)):
        V, Q = self.T["geometry_msgs/msg/Vector3"], self.T["geometry_msgs/msg/Quaternion"]
        cov = np.zeros(9)
        cov[0] = ocov0
        msg = self.T["sensor_msgs/msg/Imu"](
            header=self.header(t_ns, "imu_link"),
            orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3]),
            orientation_covariance=cov,
            angular_velocity=V(x=0.1, y=0.2, z=0.3),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V(x=0.0, y=0.0, z=9.81),
            linear_acceleration_covariance=np.zeros(9),
        )
        self.put(topic, "sensor_msgs/msg/Imu", msg, t_ns if t_rec is None else t_rec)

    def cloud(self, topic: str, t_ns: int, arr: np.ndarray, t_rec: int | None = None):
        codes = {"f4": 7, "f8": 8, "u2": 4, "u4": 6, "u8": 8, "i4": 5}
        PF = self.T["sensor_msgs/msg/PointField"]
        fields = []
        for name in arr.dtype.names:
            dt, off = arr.dtype.fields[name][:2]
            fields.append(PF(name=name, offset=off, datatype=codes[dt.str[1:]], count=1))
        msg = self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t_ns, "velodyne"),
            height=1,
            width=arr.shape[0],
            fields=fields,
            is_bigendian=False,
            point_step=arr.dtype.itemsize,
            row_step=arr.dtype.itemsize * arr.shape[0],
            data=np.frombuffer(arr.tobytes(), np.uint8),
            is_dense=False,
        )
        self.put(topic, "sensor_msgs/msg/PointCloud2", msg, t_ns if t_rec is None else t_rec)

    def close(self) -> None:
        self.w.close()


def vlp16_points(n: int, times_s: np.ndarray, seed: int = 0) -> np.ndarray:
    """A structured array in the VLP-16 ROS driver layout (x, y, z, intensity, ring, time)."""
    rng = np.random.default_rng(seed)
    dt = np.dtype(
        {
            "names": ["x", "y", "z", "intensity", "ring", "time"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
            "offsets": [0, 4, 8, 12, 16, 18],
            "itemsize": 22,
        }
    )
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = (rng.uniform(-20, 20, n) for _ in range(3))
    a["intensity"] = rng.uniform(0, 255, n)
    a["ring"] = rng.integers(0, 16, n)
    a["time"] = times_s
    return a


# ------------------------------------------------------------------------------------------------ real data


def test_husky_bag_matches_direct_rosbags_read(shared_data):
    from rosbags.highlevel import AnyReader

    bag = data_file(shared_data, "ros_bags/husky_imu_gps.bag")
    want: dict[str, list[int]] = {"/imu/data": [], "/fix": []}
    first_acc = None
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.topic in want]
        for c, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, c.msgtype)
            want[c.topic].append(m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec)
            if c.topic == "/imu/data" and first_acc is None:
                first_acc = [m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z]
    with open_recording(bag, kinds=["imu", "gnss"]) as rec:
        info = {s.name: s for s in rec.streams()}
        assert info["/imu/data"].kind == "imu" and info["/imu/data"].count == 11865
        assert info["/fix"].kind == "gnss" and info["/fix"].count == 989
        recs = list(rec)
        assert not rec.skipped, rec.skipped.summary()
    imu = [r for r in recs if isinstance(r, ImuSample)]
    fix = [r for r in recs if not isinstance(r, ImuSample)]
    assert len(imu) == 11865 and len(fix) == 989
    # header stamps, not record times: the bag's record time of the first IMU message is 36 ms later
    assert [r.t_ns for r in imu] == sorted(want["/imu/data"])
    assert [r.t_ns for r in fix] == sorted(want["/fix"])
    assert imu[0].t_ns == 1432235497988949113
    np.testing.assert_array_equal(imu[0].accel_mps2, first_acc)
    assert imu[0].q_wxyz_world_imu is not None and imu[0].frame_id == "imu_link"
    assert abs(fix[0].lat_deg - 42.375812) < 1e-9 and fix[0].status == GnssStatus.SBAS_FIX
    np.testing.assert_allclose(np.diag(fix[0].position_covariance_m2), [0.81, 0.81, 3.24])
    t = np.array([r.t_ns for r in recs])
    assert np.all(np.diff(t) >= 0)


def test_husky_bag_corrupt_chunk_is_skipped_and_the_rest_read(shared_data, tmp_path):
    # before: "cannot read past topic /imu/data message #..." and every later message lost
    bag = data_file(shared_data, "ros_bags/husky_imu_gps.bag")
    bad = tmp_path / "corrupt.bag"
    data = bytearray(bag.read_bytes())
    data[400_000:400_100] = b"\xff" * 100  # inside a bz2-compressed chunk
    bad.write_bytes(bytes(data))
    with open_recording(bag) as rec:
        good = [(type(r).__name__, r.t_ns) for r in rec]
    with open_recording(bad) as rec:
        got = [(type(r).__name__, r.t_ns) for r in rec]
        skipped = dict(rec.skipped)
    assert skipped[("corrupt.bag", "chunks that do not decompress")] == 1
    lost = skipped[("corrupt.bag", "messages in them")]
    assert 0 < lost == len(good) - len(got)
    assert set(got) <= set(good) and len(set(got)) == len(got)  # nothing invented, nothing twice
    assert got[-1] == good[-1]  # read to the end
    assert [t for _, t in got] == sorted(t for _, t in got)


def test_ros1_neighbouring_chunks_that_do_not_decompress_are_all_skipped(tmp_path):
    # before: a fourth failure with no message read in between ended the read, so four damaged chunks in a row
    # (the first four here) made the bag unreadable ("cannot read past start of file"), the good chunks after them
    # lost with it, while three were skipped. Each dropped chunk leaves the index for good: it is progress.
    from rosbags.rosbag1 import Reader as Reader1

    path = tmp_path / "j.bag"
    b = Ros1Bag(path, bz2_chunk_bytes=4096)
    for k in range(400):
        b.imu("/imu", T0 + k * 10_000_000)
    b.close()
    with Reader1(path) as r:
        chunks = sorted((ch.datapos, ch.datasize) for ch in r.chunks.values())
        per_chunk = [sum(1 for e in r.indexes[0] if e.chunk_pos == pos) for pos in sorted(r.chunks)]
    assert len(chunks) >= 8
    data = bytearray(path.read_bytes())
    for datapos, size in chunks[:5]:
        data[datapos + size // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with open_recording(path) as rec:
        got = [r.t_ns for r in rec]
        skipped = dict(rec.skipped)
    assert skipped == {("j.bag", "chunks that do not decompress"): 5, ("j.bag", "messages in them"): sum(per_chunk[:5])}
    assert got == [T0 + k * 10_000_000 for k in range(sum(per_chunk[:5]), 400)]


def test_ros2_message_compressed_bag_with_one_message_that_does_not_decompress(tmp_path):
    # before: "cannot read past topic /imu message #38 (39 messages read): ZstdError: ..." and the 60 good messages
    # after the damaged one lost: rosbags decompresses inside its message generator, which the error ended
    import sqlite3

    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.writer import CompressionFormat, CompressionMode
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    bag = tmp_path / "z"
    w = Writer(bag, version=8, storage_plugin=StoragePlugin.SQLITE3)
    w.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
    w.open()
    conn = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
    V = T["geometry_msgs/msg/Vector3"]
    for k in range(100):
        sec, ns = divmod(T0 + k * 5_000_000, 1_000_000_000)
        msg = T["sensor_msgs/msg/Imu"](
            header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns), frame_id="imu"),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=np.zeros(9),
            angular_velocity=V(x=0.0, y=0.0, z=0.0), angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V(x=0.0, y=0.0, z=9.8), linear_acceleration_covariance=np.zeros(9))
        w.write(conn, T0 + k * 5_000_000, ts.serialize_cdr(msg, "sensor_msgs/msg/Imu"))
    w.close()
    with open_recording(bag) as rec:
        assert len(list(rec)) == 100 and not rec.skipped
    (db,) = bag.glob("*.db3")
    con = sqlite3.connect(db)
    data = con.execute("select data from messages where id = 40").fetchone()[0]
    con.execute("update messages set data = ? where id = 40", (b"garbage" + data[7:],))
    con.commit()
    con.close()
    with open_recording(bag) as rec:
        got = [r.t_ns for r in rec]
        assert rec.skipped == {("/imu", "messages that do not decompress (zstd)"): 1}
        assert rec.last_error.startswith("/imu message #39: ZstdError: ")
    assert got == [T0 + k * 5_000_000 for k in range(100) if k != 39]


def test_sqlite3_bag_with_a_damaged_page_is_read_from_what_its_pages_hold(tmp_path):
    # before: a zero-filled page of a message's data ended the read ("cannot read past topic /points message #N ...:
    # CorruptError: database disk image is malformed"), every later message lost; one in the table's tree made
    # SQLite refuse the file at opening ("cannot open bag: ... database disk image is malformed")
    from hw.bag_writer import BagWriter

    bag = tmp_path / "b"
    rng = np.random.default_rng(0)
    with BagWriter(bag, storage="sqlite3") as w:
        for k in range(20):  # 2000-point clouds: their data spans overflow pages, read only when the row is
            n = 2000
            w.write("/points", LidarScan(t_ns=T0 + k * 100_000_000, points_xyz=rng.uniform(-20, 20, (n, 3)),
                                         t_offset_ns=np.sort(rng.integers(0, 99_000_000, n)),
                                         intensity=np.zeros(n, np.float32), ring=np.zeros(n, np.uint16)))
            for j in range(20):
                w.write("/imu", ImuSample(T0 + k * 100_000_000 + j * 5_000_000, np.array([0.0, 0.0, 9.8]), np.zeros(3)))
    with open_recording(bag) as rec:
        good = [(type(r).__name__, r.t_ns) for r in rec]
    (db,) = bag.glob("*.db3")
    orig = db.read_bytes()
    page = int.from_bytes(orig[16:18], "big")
    salvaged = "sqlite3 bags with damaged pages (read from what they still hold)"
    lost_key = (db.name, "messages lost with those pages (the bag's metadata count)")
    paths = set()
    for k in range(2, len(orig) // page, 7):
        data = bytearray(orig)
        data[k * page : (k + 1) * page] = bytes(page)
        db.write_bytes(bytes(data))
        with open_recording(bag) as rec:
            got = [(type(r).__name__, r.t_ns) for r in rec]
            skipped = dict(rec.skipped)
            if (db.name, salvaged) in skipped:
                paths.add("mid-read" if "CorruptError" in (rec.last_error or "") else "at opening")
                assert len(got) == len(good) - skipped.get(lost_key, 0) and len(got) < len(good), k
                assert set(got) <= set(good), k  # nothing invented (a zeroed page the read never fails on is
                # beyond any check: sqlite3 pages carry no checksum)
        assert len(set(got)) == len(got) and [t for _, t in got] == sorted(t for _, t in got), k
    assert paths == {"mid-read", "at opening"}


def test_ros1_message_record_that_does_not_parse_is_skipped(tmp_path):
    # An uncompressed chunk whose one message record is damaged: that message alone is lost.
    from rosbags.rosbag1 import Reader as Reader1

    path = tmp_path / "r.bag"
    b = Ros1Bag(path)
    for k in range(20):
        b.imu("/imu", T0 + k * 10_000_000)
    b.close()
    with Reader1(path) as r:
        (entries,) = r.indexes.values()
        chunk = r.chunks[entries[7].chunk_pos]
        at = chunk.datapos + entries[7].offset
    data = bytearray(path.read_bytes())
    data[at + 4 : at + 8] = b"\xff\xff\xff\x7f"  # the record's first header field claims 2 GB
    path.write_bytes(bytes(data))
    with open_recording(path) as rec:
        got = [r.t_ns for r in rec]
        assert rec.skipped == {("r.bag", "message records that do not parse"): 1}
    assert got == [T0 + k * 10_000_000 for k in range(20) if k != 7]


# ------------------------------------------------------------------------------------------------ bad input


def test_truncated_bag_error_names_file(tmp_path):
    path = tmp_path / "t.bag"
    b = Ros1Bag(path)
    for i in range(50):
        b.imu("/imu", T0 + i * 5_000_000)
    b.close()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ReaderError) as ei:
        open_recording(cut)
    assert str(ei.value).startswith(f"{cut}: cannot open bag: ")
    assert "damaged" in str(ei.value)


def test_unknown_topic_lists_what_is_there(tmp_path):
    path = tmp_path / "t.bag"
    b = Ros1Bag(path)
    b.imu("/imu", T0)
    b.cloud("/velodyne_points", T0, vlp16_points(10, np.zeros(10)))
    b.close()
    with pytest.raises(ReaderError) as ei:
        open_recording(path, topics=["/lidar"])
    assert str(ei.value) == (
        f"{path}: topic(s) /lidar not in bag; it has: "
        "/imu: sensor_msgs/msg/Imu, /velodyne_points: sensor_msgs/msg/PointCloud2"
    )
    with open_recording(path, topics=["/imu"]) as rec:
        assert [s.name for s in rec.streams()] == ["/imu"]
        assert all(isinstance(r, ImuSample) for r in rec)


def test_ros1_velodyne_cloud_stamped_at_end_nan_points_dropped_with_their_times(tmp_path):
    n = 200
    # ROS 1 velodyne driver: header.stamp at the END of the sweep, relative times in [-0.1, 0]
    times = np.linspace(-0.1, 0.0, n).astype(np.float32)
    pts = vlp16_points(n, times)
    pts["x"][[3, 50]] = np.nan
    pts["z"][120] = np.inf
    path = tmp_path / "v.bag"
    b = Ros1Bag(path)
    b.cloud("/velodyne_points", T0, pts)
    b.close()
    with open_recording(path) as rec:
        scans = list(rec)
        assert rec.skipped[("/velodyne_points", "non-finite points")] == 3
        assert rec.time_sources == {"/velodyne_points": "time"}
    (scan,) = scans
    keep = np.ones(n, bool)
    keep[[3, 50, 120]] = False
    assert scan.n_points == n - 3
    t_abs = T0 + np.rint(times[keep].astype(np.float64) * 1e9).astype(np.int64)
    assert scan.t_ns == t_abs.min() and abs(scan.t_ns - (T0 - 100_000_000)) <= 2  # float32 seconds
    np.testing.assert_array_equal(scan.point_t_ns, t_abs)  # each point kept its own time
    np.testing.assert_array_equal(scan.points_xyz[:, 0], pts["x"][keep].astype(np.float64))
    np.testing.assert_array_equal(scan.ring, pts["ring"][keep])


def test_cloud_with_a_point_time_no_int64_holds_is_one_counted_bad_message(tmp_path):
    # before: numpy's "RuntimeWarning: invalid value encountered in cast" on stderr (saa info, localize), the times
    # became INT64_MIN and the message was dropped later as a RecordError of the scan
    import warnings

    times = np.linspace(-0.1, 0.0, 50).astype(np.float32)
    times[7] = 4e23  # an exponent byte hit: finite, but beyond int64 in any unit
    path = tmp_path / "v.bag"
    b = Ros1Bag(path)
    b.cloud("/velodyne_points", T0, vlp16_points(50, times))
    b.cloud("/velodyne_points", T0 + 100_000_000, vlp16_points(50, np.linspace(-0.1, 0.0, 50).astype(np.float32)))
    b.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with open_recording(path) as rec:
            scans = list(rec)
            assert dict(rec.skipped) == {("/velodyne_points", "bad messages (DecodeError)"): 1}
            assert rec.last_error == ("/velodyne_points message #0: point time field: 1 value(s) beyond the int64 ns "
                                      "clock, e.g. 4e+23 ns")
    assert len(scans) == 1 and abs(scans[0].t_ns - T0) <= 2  # float32 seconds


def test_unsorted_integer_ns_time_field_is_sorted_stably(tmp_path):
    n = 100
    rng = np.random.default_rng(3)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<u4")])
    a = np.zeros(n, dt)
    a["x"], a["y"], a["z"] = rng.normal(size=(3, n)) * 10
    a["t"] = rng.integers(0, 5, n) * 20_000_000  # Ouster-style uint32 ns, with ties, out of order
    path = tmp_path / "o.bag"
    b = Ros1Bag(path)
    b.cloud("/os_cloud", T0, a)
    b.close()
    (scan,) = list(open_recording(path))
    order = np.argsort(a["t"], kind="stable")
    assert np.all(np.diff(scan.t_offset_ns) >= 0)
    np.testing.assert_array_equal(scan.t_offset_ns, a["t"][order].astype(np.int64) - int(a["t"].min()))
    np.testing.assert_array_equal(scan.points_xyz[:, 1], a["y"][order].astype(np.float64))


def test_point_time_detection():
    stamp = T0
    # relative float seconds, stamp at start
    assert int(point_times_ns(np.array([0.0, 0.05]), stamp)[1] - stamp) == 50_000_000
    # absolute float64 epoch seconds (Hesai)
    v = np.array([stamp / 1e9 - 0.02, stamp / 1e9 + 0.03])
    got = point_times_ns(v, stamp)
    assert abs(int(got[0]) - (stamp - 20_000_000)) < 1000 and abs(int(got[1]) - (stamp + 30_000_000)) < 1000
    # absolute integer ns (Livox)
    v = np.array([stamp - 7, stamp + 99_999_999], np.uint64)
    np.testing.assert_array_equal(point_times_ns(v, stamp), v.astype(np.int64))
    # relative integer microseconds: a 0.1 s sweep spans 1e5
    assert int(point_times_ns(np.array([0, 100_000], np.uint32), stamp)[1] - stamp) == 100_000_000
    # a stamp near zero (a simulator clock) with relative times stays relative
    assert int(point_times_ns(np.array([0.0, 0.1]), 300_000_000)[1]) == 400_000_000


def test_cloud_without_time_field_gets_azimuth_times(tmp_path):
    # points around the circle in firing (clockwise) order, starting facing forward
    ang = -np.linspace(0, 2 * np.pi, 360, endpoint=False)
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    a = np.zeros(ang.size, dt)
    a["x"], a["y"] = 10 * np.cos(ang), 10 * np.sin(ang)
    path = tmp_path / "a.bag"
    b = Ros1Bag(path)
    b.cloud("/points", T0, a)
    b.close()
    with RosbagRecording(path, scan_period_s=0.1) as rec:
        (scan,) = list(rec)
        assert rec.time_sources["/points"] == "azimuth"
    assert scan.t_ns == T0
    np.testing.assert_allclose(scan.t_offset_ns, np.arange(360) * 0.1e9 / 360, atol=50)
    assert scan.t_offset_ns[-1] < 100_000_000
    np.testing.assert_array_equal(azimuth_times_ns(np.zeros((0, 3)), 0.1), np.zeros(0, np.int64))


def test_empty_scan_and_out_of_order_stamps_are_counted(tmp_path):
    path = tmp_path / "e.bag"
    b = Ros1Bag(path)
    b.cloud("/points", T0, vlp16_points(0, np.zeros(0)))
    allnan = vlp16_points(4, np.zeros(4))
    allnan["y"] = np.nan
    b.cloud("/points", T0 + 100_000_000, allnan)
    b.cloud("/points", T0 + 200_000_000, vlp16_points(5, np.linspace(0, 0.01, 5)))
    for i in range(60):
        b.imu("/imu", T0 + i * 10_000_000)
    b.imu("/imu", T0 + 590_000_000, t_rec=T0 + 595_000_000)  # the same stamp logged twice
    b.imu("/imu", T0 + 100_000_000 + 1, t_rec=T0 + 600_000_000)  # 0.5 s late: beyond the 0.2 s re-order window
    b.imu("/imu", T0 + 550_000_000 + 1, t_rec=T0 + 600_000_000)  # 0.04 s late: re-ordered, kept
    b.close()
    with open_recording(path) as rec:
        recs = list(rec)
        sk = dict(rec.skipped)
    assert sk[("/points", "empty scans")] == 2
    assert sk[("/points", "non-finite points")] == 4
    assert sk[("/imu", "out-of-order stamps")] == 1
    assert sk[("/imu", "duplicate stamps")] == 1
    assert sum(isinstance(r, LidarScan) for r in recs) == 1
    imu_t = [r.t_ns for r in recs if isinstance(r, ImuSample)]
    assert len(imu_t) == 61 and imu_t == sorted(imu_t) and T0 + 550_000_001 in imu_t
    assert "/points: 2 empty scans" in rec.skipped.summary()


def test_imu_orientation_only_when_covariance_says_so(tmp_path):
    path = tmp_path / "i.bag"
    b = Ros1Bag(path)
    b.imu("/imu", T0, ocov0=-1.0, q=(0.0, 0.0, 0.0, 1.0))
    s = np.sqrt(0.5)
    b.imu("/imu", T0 + 5_000_000, ocov0=0.01, q=(0.0, 0.0, s, s))
    b.close()
    a, c = list(open_recording(path))
    assert a.q_wxyz_world_imu is None
    np.testing.assert_allclose(c.q_wxyz_world_imu, [s, 0.0, 0.0, s])


def test_ros2_message_types_navsat_odometry_images_strings(tmp_path):
    import cv2
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    path = tmp_path / "r2"

    def hdr(t):
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9), frame_id="f"
        )

    img = np.zeros((40, 60, 3), np.uint8)
    img[:, :30] = (255, 0, 0)  # blue left half in BGR
    ok, jpg = cv2.imencode(".jpg", img)
    assert ok
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cs = {
            n: w.add_connection(n, m, typestore=ts)
            for n, m in (
                ("/fix", "sensor_msgs/msg/NavSatFix"),
                ("/intruder/odom", "nav_msgs/msg/Odometry"),
                ("/cam/compressed", "sensor_msgs/msg/CompressedImage"),
                ("/cam/rgb", "sensor_msgs/msg/Image"),
                ("/telemetry", "std_msgs/msg/String"),
            )
        }
        fix = T["sensor_msgs/msg/NavSatFix"](
            header=hdr(T0),
            status=T["sensor_msgs/msg/NavSatStatus"](status=-1, service=1),
            latitude=48.0,
            longitude=11.0,
            altitude=500.0,
            position_covariance=np.zeros(9),
            position_covariance_type=0,
        )
        w.write(cs["/fix"], T0, ts.serialize_cdr(fix, "sensor_msgs/msg/NavSatFix"))
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        )
        odo = T["nav_msgs/msg/Odometry"](
            header=hdr(T0 + 1),
            child_frame_id="x",
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](
                    linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                ),
                covariance=np.zeros(36),
            ),
        )
        w.write(cs["/intruder/odom"], T0 + 1, ts.serialize_cdr(odo, "nav_msgs/msg/Odometry"))
        ci = T["sensor_msgs/msg/CompressedImage"](header=hdr(T0 + 2), format="jpeg", data=jpg.reshape(-1))
        w.write(cs["/cam/compressed"], T0 + 2, ts.serialize_cdr(ci, "sensor_msgs/msg/CompressedImage"))
        rgb = T["sensor_msgs/msg/Image"](
            header=hdr(T0 + 3),
            height=40,
            width=60,
            encoding="rgb8",
            is_bigendian=0,
            step=64 * 3,  # padded rows
            data=np.pad(img[:, :, ::-1], ((0, 0), (0, 4), (0, 0))).reshape(-1),
        )
        w.write(cs["/cam/rgb"], T0 + 3, ts.serialize_cdr(rgb, "sensor_msgs/msg/Image"))
        s = T["std_msgs/msg/String"](data=json.dumps({"mode": "GUIDED"}))
        w.write(cs["/telemetry"], T0 + 4, ts.serialize_cdr(s, "std_msgs/msg/String"))

    with open_recording(path) as rec:
        assert "/telemetry" not in {s.name for s in rec.streams()}  # String topics only when asked for
        fix_r, odo_r, comp_r, rgb_r = list(rec)
    assert fix_r.status == GnssStatus.NO_FIX and fix_r.lat_deg == 48.0
    np.testing.assert_array_equal(fix_r.position_covariance_m2, np.diag([4.0, 4.0, 9.0]))  # "unknown" -> default
    assert isinstance(odo_r, PoseStamped) and odo_r.child_frame == "intruder"
    np.testing.assert_array_equal(odo_r.position_m, [1.0, 2.0, 3.0])
    assert comp_r.image.shape == (40, 60, 3) and np.abs(comp_r.image.astype(int) - img).mean() < 3
    np.testing.assert_array_equal(rgb_r.image, img)
    with open_recording(path, topics=["/telemetry"]) as rec:
        (js,) = list(rec)
    assert js == JsonMessage(t_ns=T0 + 4, topic="/telemetry", value={"mode": "GUIDED"})


def test_unclosed_and_truncated_mcap_is_salvaged_up_to_last_complete_chunk(tmp_path):
    from hw.bag_writer import BagWriter

    path = tmp_path / "m"
    snapshot = tmp_path / "unclosed.mcap"
    with BagWriter(path, storage="mcap", durable_every_s=3600.0) as w:
        for i in range(300):
            w.write("/imu", ImuSample(T0 + i * 5_000_000, np.zeros(3), np.full(3, i / 10.0)))  # gyro: the index
            if i in (99, 199):
                w.flush()  # closes a chunk and flushes the file
            if i == 199:
                shutil.copy(path / "m.mcap", snapshot)  # what a SIGKILL here would leave
    full = (path / "m.mcap").read_bytes()
    with open_recording(path) as rec:
        assert len(list(rec)) == 300
    n = snapshot.stat().st_size
    # plus the first 500 bytes of the next chunk record: a write cut short
    snapshot.write_bytes(full[: n + 500])
    with open_recording(snapshot) as rec:
        got = list(rec)
        assert rec.skipped[("unclosed.mcap", "bytes of an incomplete last record (unclosed mcap)")] == 500
    assert [round(r.gyro_radps[0] * 10) for r in got] == list(range(200))
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"garbage" * 10)
    with pytest.raises(ReaderError, match="bad.mcap: not an mcap file"):
        salvage_mcap(bad, tmp_path)


def test_mcap_with_a_damaged_summary_is_read_by_scanning_its_records(tmp_path):
    # before: a MemoryError (zeroed summary: a record length read as 2**63) or OverflowError (0xff lengths) traceback
    # from rosbags' index read, although every message record before the summary was intact
    import struct

    from hw.bag_writer import BagWriter

    path = tmp_path / "m"
    with BagWriter(path, storage="mcap") as w:
        for i in range(300):
            w.write("/imu", ImuSample(T0 + i * 5_000_000, np.zeros(3), np.full(3, i / 10.0)))
            if i in (99, 199):
                w.flush()
    mc = path / "m.mcap"
    full = mc.read_bytes()
    (summary_start,) = struct.unpack_from("<Q", full, len(full) - 37 + 9)  # the footer's summary offset
    for damaged in (full[:summary_start] + bytes(64) + full[summary_start + 64:],
                    full[:summary_start + 1] + b"\xff" * 8 + full[summary_start + 9:]):
        mc.write_bytes(damaged)
        for target in (path, mc):
            with open_recording(target) as rec:
                got = list(rec)
                assert dict(rec.skipped) == {
                    ("m.mcap", "mcap files whose summary (index) does not read: their records scanned instead"): 1}
            assert [round(r.gyro_radps[0] * 10) for r in got] == list(range(300))
    # bytes inserted into a chunk: the summary offsets are off, and the chunk fails its CRC when scanned
    mc.write_bytes(full[:summary_start // 2] + bytes(100) + full[summary_start // 2:])
    with pytest.raises(ReaderError, match=r"m.mcap: cannot open bag: its mcap summary \(index\) does not read "
                                          r"\(.*\), nor do its records when scanned \(.*\)$"):
        open_recording(mc)


@pytest.mark.parametrize("cut", [0.97, 0.6, 0.15])
def test_truncated_sqlite3_bag_is_salvaged_page_by_page(tmp_path, cut):
    """SQLite refused a cut .db3 whole ("database disk image is malformed"); now every message whose pages survived is
    read (scans with overflow pages too, also the ones the tree no longer reaches), and the loss is counted."""
    from hw.bag_writer import BagWriter

    path = tmp_path / "b"
    rng = np.random.default_rng(0)
    written = {}
    with BagWriter(path, storage="sqlite3") as w:
        for i in range(2000):
            t = T0 + i * 5_000_000
            w.write("/imu", ImuSample(t, np.zeros(3), np.array([i / 100.0, 0.0, 0.0])))
            written[("imu", t)] = i
            if i % 100 == 50:  # a 3000-point scan: ~50 kB, most of it on overflow pages
                pts = rng.uniform(-20, 20, (3000, 3))
                w.write("/scan", LidarScan(t, pts, np.arange(3000, dtype=np.int64), np.zeros(3000, np.float32),
                                           np.zeros(3000, np.uint16)))
                written[("scan", t)] = pts
    db = path / "b.db3"
    full = db.read_bytes()
    db.write_bytes(full[: int(len(full) * cut)])
    for target in (path, db):  # the folder (its metadata.yaml still there) and the file alone
        with open_recording(target) as rec:
            got = list(rec)
            skipped = dict(rec.skipped)
        for r in got:
            if isinstance(r, LidarScan):
                np.testing.assert_allclose(r.points_xyz, written[("scan", r.t_ns)], atol=1e-5)
            else:
                assert round(r.gyro_radps[0] * 100) == written[("imu", r.t_ns)]
        assert [r.t_ns for r in got] == sorted(r.t_ns for r in got)
        lost = skipped[("b.db3", "messages lost with those pages (the bag's metadata count)")]
        assert len(got) + lost == 2020 and skipped[("b.db3", "pages missing from a truncated sqlite3 bag")] > 0
        # what survives is about the part of the file that is left (the messages are spread evenly over it)
        assert len(got) >= 2020 * cut - 80, (cut, len(got))
    with pytest.raises(ReaderError, match=r"b.db3: sqlite3 bag cut short inside its first page \(100 bytes\)"):
        db.write_bytes(full[:100])
        open_recording(db)


def test_folder_without_storage_is_an_error(tmp_path):
    d = tmp_path / "bag"
    d.mkdir()
    (d / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    with pytest.raises(ReaderError) as ei:
        open_recording(d)
    assert str(ei.value).startswith(f"{d}: ")


def test_many_storage_files_without_metadata(tmp_path):
    d = tmp_path / "bag"
    d.mkdir()
    for n in ("a.db3", "b.db3"):
        shutil.copy(Path(__file__), d / n)
    with pytest.raises(ReaderError, match=r"no usable metadata.yaml and 2 storage files \(a.db3, b.db3\)"):
        open_recording(d)


def test_cloud_layout_row_padding_big_endian_and_short_payload():
    from types import SimpleNamespace

    from hw import DecodeError
    from hw.pointcloud2 import cloud_to_structured

    fields = [SimpleNamespace(name=n, offset=8 * i, datatype=8, count=1) for i, n in enumerate("xyz")]
    pts = np.arange(12, dtype=">f8").reshape(4, 3)  # 2 rows x 2 points, big-endian float64
    rows = pts.reshape(2, 6).view(np.uint8)  # (2, 48) bytes
    data = np.concatenate([rows, np.zeros((2, 8), np.uint8)], axis=1).reshape(-1)  # 8 padding bytes per row
    arr = cloud_to_structured(fields, data, width=2, height=2, point_step=24, row_step=56, is_bigendian=True)
    np.testing.assert_array_equal(np.stack([arr["x"], arr["y"], arr["z"]], 1), pts)
    with pytest.raises(DecodeError, match=r"payload has 100 bytes, expected 112 \(2x2 points\)"):
        cloud_to_structured(fields, data[:100], width=2, height=2, point_step=24, row_step=56, is_bigendian=True)
    with pytest.raises(DecodeError, match="field 'z' \\(offset 16\\) runs past point_step 20"):
        cloud_to_structured(fields, data, width=2, height=2, point_step=20, row_step=56, is_bigendian=True)


def test_cloud_whose_fields_overlap_is_skipped_not_decoded(tmp_path):
    arr = vlp16_points(50, np.linspace(0.0, 0.09, 50))
    # x declared FLOAT64 (8 bytes from offset 0) over y at offset 4: the same bytes, one datatype code changed
    names = list(arr.dtype.names)
    wrong = np.dtype({"names": names, "formats": ["<f8"] + [arr.dtype[n] for n in names[1:]],
                      "offsets": [arr.dtype.fields[n][1] for n in names], "itemsize": arr.dtype.itemsize})
    b = Ros1Bag(tmp_path / "x.bag")
    b.cloud("/velodyne_points", T0, arr)
    b.cloud("/velodyne_points", T0 + 100_000_000, np.frombuffer(arr.tobytes(), dtype=wrong))
    b.cloud("/velodyne_points", T0 + 200_000_000, arr)
    b.close()
    with open_recording(tmp_path / "x.bag") as rec:
        got = list(rec)
        # before: "nothing skipped", with x of the middle cloud read as float64 garbage (5e-315 .. 3e13 m)
        assert [s.t_ns for s in got] == [T0, T0 + 200_000_000]
        assert all(np.abs(s.points_xyz).max() <= 20.0 for s in got)
        assert rec.skipped == {("/velodyne_points", "bad messages (DecodeError)"): 1}
        assert rec.last_error == "/velodyne_points message #1: field 'x' (offset 0, 8 bytes) overlaps field 'y' (offset 4)"


def _bag_with_edited_metadata(path, edit):
    """A ROS 2 bag (20 IMU samples on /imu, one JSON string on /saa/rig) whose metadata.yaml topic list is edited."""
    import yaml

    from hw.bag_writer import BagWriter

    with BagWriter(path) as w:
        for k in range(20):
            w.write("/imu", ImuSample(T0 + k * 5_000_000, np.array([0.0, 0.0, 9.81]), np.zeros(3)))
        w.write_json("/saa/rig", T0, {"rig": "test"})
    meta = yaml.safe_load((path / "metadata.yaml").read_text())
    topics = meta["rosbag2_bagfile_information"]["topics_with_message_count"]
    edit({t["topic_metadata"]["name"]: t for t in topics}, topics)
    (path / "metadata.yaml").write_text(yaml.safe_dump(meta))
    return path


@pytest.mark.parametrize(("edit", "n_read", "note"), [
    (lambda by, _: by["/imu"].update(message_count=5000), 20, "/imu: metadata.yaml says 5000 messages, the storage holds 20"),
    (lambda by, _: by["/imu"].update(message_count=0), 20, "/imu: metadata.yaml says 0 messages, the storage holds 20"),
    (lambda by, ts: ts.remove(by["/saa/rig"]), 20,
     "/saa/rig: 1 messages of std_msgs/msg/String in the storage that metadata.yaml does not list (not read)"),
    (lambda by, _: by["/imu"]["topic_metadata"].update(type="sensor_msgs/msg/Foo"), 0,
     "/imu: metadata.yaml says 20 messages of sensor_msgs/msg/Foo, the storage holds 0 of that type, "
     "and 20 of sensor_msgs/msg/Imu (not read)"),
])
def test_metadata_that_disagrees_with_the_storage_is_noted_and_what_is_read_counted(tmp_path, edit, n_read, note):
    bag = _bag_with_edited_metadata(tmp_path / "b", edit)
    with open_recording(bag) as rec:
        got = list(rec)
        # before: the table showed metadata's count (5000 where 200 were read), a count of 0 was not read at all,
        # and nothing said that metadata.yaml and the storage disagree
        assert len(got) == n_read and rec.notes == [note]
        assert [s.count for s in rec.streams()] == ([20] if n_read else [])
        unread = {s.name: (s.msgtype, why) for s, why in rec.unread_topics()}
    if n_read == 0:  # a type without a reader is listed as such (it was left out of the streams without a word)
        assert unread["/imu"] == ("sensor_msgs/msg/Foo", "no reader for this type")


def test_damaged_messages_are_skipped_and_counted(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    from hw.bag_writer import BagWriter

    ts = get_typestore(Stores.ROS2_HUMBLE)
    good = tmp_path / "good"
    scan = LidarScan(T0, np.ones((3, 3)), np.array([0, 1, 2]), np.zeros(3, np.float32), np.zeros(3, np.uint16))
    with BagWriter(good) as w:
        w.write("/points", scan)
    with RosbagRecording(good) as rec:
        raw_cloud = next(iter(rec._reader.messages()))[2]
    path = tmp_path / "bad"
    with Writer(path, version=9) as w:
        imu = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=ts)
        pts = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        w.write(imu, T0, b"\x00\x01\x00\x00garbage")  # not a CDR Imu
        msg = ts.deserialize_cdr(raw_cloud, "sensor_msgs/msg/PointCloud2")
        msg.data = msg.data[:40]  # a valid message whose payload is shorter than width * point_step
        w.write(pts, T0, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
        w.write(pts, T0 + 100_000_000, raw_cloud)
    with open_recording(path) as rec:
        got = list(rec)
        assert rec.skipped[("/imu", "undecodable messages")] == 1
        assert rec.skipped[("/points", "bad messages (DecodeError)")] == 1
        assert rec.last_error == "/points message #0: payload has 40 bytes, expected 66 (1x3 points)"
    assert len(got) == 1 and isinstance(got[0], LidarScan)


def test_ros1_velodyne_scan_packets_decoded_like_the_decoder(shared_data, tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from hw.pcap import iter_udp
    from hw.recording import SkipCounter
    from hw.rosbag import register_custom_types
    from hw.velodyne import VelodyneDecoder

    pcap = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    grams = [g for g in iter_udp(pcap, SkipCounter()) if len(g.payload) == 1206][:12]
    ts = get_typestore(Stores.ROS1_NOETIC)
    register_custom_types(ts)
    T = ts.types

    def tm(t):
        return T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)

    path = tmp_path / "velo.bag"
    with Writer(path) as w:
        c = w.add_connection("/velodyne_packets", "velodyne_msgs/msg/VelodyneScan", typestore=ts)
        pk = [
            T["velodyne_msgs/msg/VelodynePacket"](stamp=tm(g.host_t_ns), data=np.frombuffer(g.payload, np.uint8))
            for g in grams
        ]
        hdr = T["std_msgs/msg/Header"](seq=1, stamp=tm(grams[0].host_t_ns), frame_id="velodyne")
        msg = T["velodyne_msgs/msg/VelodyneScan"](header=hdr, packets=pk)
        w.write(c, grams[0].host_t_ns, ts.serialize_ros1(msg, "velodyne_msgs/msg/VelodyneScan"))
    with open_recording(path) as rec:
        (scan,) = list(rec)
        assert not rec.skipped
    ref = VelodyneDecoder("VLP16").decode([g.payload for g in grams], [g.host_t_ns for g in grams])
    order = np.argsort(ref.t_ns, kind="stable")
    assert scan.n_points == ref.n_points > 1000
    # Same firing times relative to the scan; absolute times on the packet stamps' clock: the first firing
    # precedes the first packet's receive stamp by at most one packet duration plus the receive latency.
    np.testing.assert_array_equal(scan.t_offset_ns, ref.t_ns[order] - ref.t_ns[order][0])
    lag = grams[0].host_t_ns - scan.t_ns
    assert 0 <= lag < 5_000_000
    np.testing.assert_array_equal(scan.points_xyz, ref.xyz[order])
    np.testing.assert_array_equal(scan.intensity, ref.intensity[order])


def test_velodyne_scan_follows_the_clock_of_its_packet_stamps(shared_data, tmp_path):
    """Packets stamped on another clock (a live recorder's monotonic clock): the scan lands on that clock."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from hw.pcap import iter_udp
    from hw.recording import SkipCounter
    from hw.rosbag import register_custom_types

    pcap = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    grams = [g for g in iter_udp(pcap, SkipCounter()) if len(g.payload) == 1206][:12]
    ts = get_typestore(Stores.ROS1_NOETIC)
    register_custom_types(ts)
    T = ts.types
    starts = []
    for shift in (0, 12_345_678_900 - grams[0].host_t_ns):  # the capture's wall clock, and a clock 12 s after boot
        path = tmp_path / f"velo{len(starts)}.bag"

        def tm(t):
            return T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)

        with Writer(path) as w:
            c = w.add_connection("/velodyne_packets", "velodyne_msgs/msg/VelodyneScan", typestore=ts)
            pk = [T["velodyne_msgs/msg/VelodynePacket"](stamp=tm(g.host_t_ns + shift),
                                                         data=np.frombuffer(g.payload, np.uint8)) for g in grams]
            hdr = T["std_msgs/msg/Header"](seq=1, stamp=tm(grams[0].host_t_ns + shift), frame_id="velodyne")
            msg = T["velodyne_msgs/msg/VelodyneScan"](header=hdr, packets=pk)
            w.write(c, grams[0].host_t_ns + shift, ts.serialize_ros1(msg, "velodyne_msgs/msg/VelodyneScan"))
        with open_recording(path) as rec:
            (scan,) = list(rec)
        starts.append(scan.t_ns - shift)
    assert starts[0] == starts[1]


def test_imu_with_a_stamp_field_out_of_range_or_values_beyond_any_imu_is_counted(tmp_path):
    """A nanosecond field of 2e9 would shift the stamp by 2 s, an acceleration of 1e9 m/s^2 would go into the
    preintegration: both are damage to that message, counted, the rest read."""
    path = tmp_path / "r.bag"
    b = Ros1Bag(path)
    for k in range(10):
        b.imu("/imu", T0 + k * 10_000_000)
    V = b.T["geometry_msgs/msg/Vector3"]
    good = b.T["sensor_msgs/msg/Imu"](
        header=b.header(T0 + 100_000_000, "imu_link"), orientation=b.T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.r_[-1.0, np.zeros(8)], angular_velocity=V(x=0.1, y=0.2, z=0.3),
        angular_velocity_covariance=np.zeros(9), linear_acceleration=V(x=0.0, y=0.0, z=9.81),
        linear_acceleration_covariance=np.zeros(9))
    sec = (T0 + 100_000_000) // 1_000_000_000
    bad_ns = b.T["std_msgs/msg/Header"](seq=0, stamp=b.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=2 * 10**9),
                                        frame_id="imu_link")
    b.put("/imu", "sensor_msgs/msg/Imu", type(good)(**{**good.__dict__, "header": bad_ns}), T0 + 100_000_000)
    b.put("/imu", "sensor_msgs/msg/Imu", type(good)(**{**good.__dict__, "header": b.header(T0 + 110_000_000),
                                                       "linear_acceleration": V(x=1e9, y=0.0, z=9.81)}),
          T0 + 110_000_000)
    b.imu("/imu", T0 + 120_000_000)
    b.close()
    with open_recording(path) as rec:
        got = [r.t_ns for r in rec]
        assert rec.skipped == {("/imu", "bad messages (DecodeError)"): 2}
        assert "beyond any IMU's range" in rec.last_error
    assert got == [T0 + k * 10_000_000 for k in range(10)] + [T0 + 120_000_000]


def test_an_iterator_outliving_its_closed_bag_says_the_bag_was_closed(shared_data):
    # before: the next read failed like damage: "cannot read past topic /fix message #5 ... KeyError: 4117"
    with open_recording(data_file(shared_data, "ros_bags/husky_imu_gps.bag")) as rec:
        it = iter(rec)
        first = [next(it) for _ in range(100)]
    assert len(first) == 100
    with pytest.raises(ReaderError, match="husky_imu_gps.bag: recording was closed while it was being read"):
        for _ in range(1000):  # records already decoded and queued come first
            next(it)
    with pytest.raises(ReaderError, match="husky_imu_gps.bag: recording is closed"):
        iter(rec)


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        # before: azimuth-timed scans stamped at -7.8e18 ns (numpy cast warning), nothing skipped
        ("scan_period_s", float("nan"), r"scan_period_s must be a sweep time in \(0, 1\] s, got nan"),
        ("scan_period_s", 100_000_000, r"scan_period_s must be a sweep time in \(0, 1\] s, got 100000000"),  # 3-year sweep
        # before: every cloud counted as a damaged message ('unknown point time unit')
        ("point_time_unit", "msec", "point_time_unit must be one of s, ms, us, ns or None"),
        ("point_time_absolute", "no", "point_time_absolute must be True, False or None"),  # was truthy: absolute
        ("reorder_window_ns", 0.2, r"reorder_window_ns must be an integer >= 0 \(ns\), got 0.2"),  # was int(): 0 ns
    ],
)
def test_bad_reader_options_are_one_config_error_naming_the_option(tmp_path, option, value, message):
    from hw.errors import ConfigError

    ang = -np.linspace(0, 2 * np.pi, 360, endpoint=False)
    a = np.zeros(ang.size, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]))
    a["x"], a["y"] = 10 * np.cos(ang), 10 * np.sin(ang)
    path = tmp_path / "a.bag"
    b = Ros1Bag(path)
    b.cloud("/points", T0, a)
    b.close()
    with pytest.raises(ConfigError, match=f"RosbagRecording: {message}"):
        open_recording(path, **{option: value})
    with open_recording(path, scan_period_s=np.float64(0.1), point_time_absolute=np.bool_(False),
                        reorder_window_ns=np.int64(0)) as rec:
        (scan,) = list(rec)
    assert scan.t_ns == T0 and scan.t_offset_ns[-1] < 100_000_000
