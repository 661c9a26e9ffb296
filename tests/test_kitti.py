"""KITTI reader: the shared kitti00 folder on one clock, odometry and raw layouts built in tmp_path, bad input."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from hw import GnssFix, ImuSample, LidarScan, PoseStamped, ReaderError, open_recording
from hw.kitti import (
    KITTI_NOMINAL_ORIGIN_LLA,
    KITTI_TR_SEQ00_02,
    KittiRecording,
    is_kitti_folder,
    kitti_scan_to_lidar_scan,
)

TRUTH_T0_NS = 46_535_000_000_000


@pytest.fixture(scope="module")
def kitti00(shared_data):
    d = shared_data / "kitti00"
    if not d.is_dir():
        pytest.skip("kitti00 not present")
    with open_recording(d) as rec:
        recs = list(rec)
        assert not rec.skipped, rec.skipped.summary()
        return rec, recs


def _rates_body(T: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame angular rate between successive poses (rad/s) at the interval mid times."""
    from scipy.spatial.transform import Rotation

    R = T[:, :3, :3]
    rel = Rotation.from_matrix(np.einsum("nji,njk->nik", R[:-1], R[1:])).as_rotvec()
    return rel / np.diff(t_s)[:, None], 0.5 * (t_s[:-1] + t_s[1:])


def test_kitti00_streams_on_one_clock(kitti00):
    rec, recs = kitti00
    assert is_kitti_folder(rec.path) and rec.layout == "shared"
    counts = {s.kind: s.count for s in rec.streams()}
    assert counts == {"imu": 46968, "gnss": 470, "truth": 4541, "lidar": 10}
    t = np.array([r.t_ns for r in recs])
    assert np.all(np.diff(t) >= 0)
    imu = [r for r in recs if isinstance(r, ImuSample)]
    truth = [r for r in recs if isinstance(r, PoseStamped)]
    scans = [r for r in recs if isinstance(r, LidarScan)]
    gps = [r for r in recs if isinstance(r, GnssFix)]
    assert imu[0].t_ns == 46_534_478_375_790  # time of day 46534.47837579 s
    assert gps[0].t_ns == 46_534_478_375_790
    # first truth pose: identity at 46535.00 s
    assert truth[0].t_ns == TRUTH_T0_NS
    np.testing.assert_array_equal(truth[0].T_world_body, np.eye(4))
    # the 10 scans: the lidar faces forward (mid-sweep) at the camera frame times 0.0 .. 0.93 s
    truth_t = np.array([p.t_ns for p in truth])
    mid = np.array([s.t_ns for s in scans]) + 50_000_000
    np.testing.assert_array_equal(mid, truth_t[:10])
    assert 0 <= (mid[0] - TRUTH_T0_NS) and (mid[-1] - TRUTH_T0_NS) * 1e-9 < 0.95
    for s in scans:
        assert s.n_points > 100_000
        assert np.all(np.diff(s.t_offset_ns) >= 0) and s.t_offset_ns[0] < 1e6 and s.t_offset_ns[-1] > 99e6
        assert len(np.unique(s.t_offset_ns)) > 1000  # never all-equal (KISS-ICP deskew would abort)
        assert s.ring.max() >= 50 and 0 <= s.intensity.min() and s.intensity.max() <= 255
        # points facing forward (|azimuth| < 1 deg) fire half a sweep in
        az = np.degrees(np.arctan2(s.points_xyz[:, 1], s.points_xyz[:, 0]))
        fwd = s.t_offset_ns[np.abs(az) < 1.0]
        assert np.all(np.abs(fwd - 50_000_000) < 300_000)
    # gravity: the car at the start of the drive, specific force ~ +9.8 on z (FLU body = IMU)
    acc = np.array([r.accel_mps2 for r in imu[:100]])
    assert 9.7 < acc[:, 2].mean() < 9.95 and abs(np.linalg.norm(acc.mean(0)) - 9.81) < 0.15


def test_kitti00_truth_matches_gyro_at_the_documented_offset(kitti00):
    rec, recs = kitti00
    imu = [r for r in recs if isinstance(r, ImuSample)]
    truth = [r for r in recs if isinstance(r, PoseStamped)]
    ti = np.array([r.t_ns for r in imu]) * 1e-9
    gyr = np.array([r.gyro_radps for r in imu])
    T = np.array([p.T_world_body for p in truth])
    w, tm = _rates_body(T, np.array([p.t_ns for p in truth]) * 1e-9)
    m = tm > ti[1] + 0.5  # the IMU has a 1.9 s gap at its start

    def rms(shift_s: float, axis: int) -> float:
        g = np.interp(tm[m] + shift_s, ti, gyr[:, axis])
        return float(np.sqrt(np.mean((g - w[m, axis]) ** 2)))

    # body = IMU axes: every gyro axis follows the truth's body rate
    for axis in range(3):
        assert np.corrcoef(np.interp(tm[m], ti, gyr[:, axis]), w[m, axis])[0, 1] > 0.97
    # yaw rate: the residual is smallest at the documented clock offset (46535.00 s), not 0.1 s either side
    assert rms(0.0, 2) < 0.02
    assert rms(0.0, 2) < rms(-0.1, 2) and rms(0.0, 2) < rms(0.1, 2)


def test_kitti00_calibration_and_gps(kitti00, shared_data):
    import pymap3d

    rec, recs = kitti00
    assert any("no 'Tr' line" in n for n in rec.calib_notes)
    np.testing.assert_allclose(rec.T_lidar_cam0, np.linalg.inv(KITTI_TR_SEQ00_02), atol=1e-6)
    # imu_to_velo T: the IMU sits 0.81 m behind, 0.32 m right and 0.80 m below... the velodyne seen from it
    np.testing.assert_allclose(rec.T_body_lidar[:3, 3], [0.8105, -0.3071, 0.8027], atol=1e-3)
    gps = [r for r in recs if isinstance(r, GnssFix)]
    raw = np.loadtxt(shared_data / "kitti00" / "KittiGps_converted.txt", skiprows=1, delimiter=",")
    e, n, u = pymap3d.geodetic2enu(
        [g.lat_deg for g in gps], [g.lon_deg for g in gps], [g.alt_m for g in gps], *KITTI_NOMINAL_ORIGIN_LLA
    )
    np.testing.assert_allclose(np.stack([e, n, u], 1), raw[:, 1:4], atol=1e-6)


def test_scan_timing_from_azimuth():
    # one point each facing back (left side), left, forward, right, back (right side)
    az = np.radians([179.9, 90.0, 0.0, -90.0, -179.9])
    pts = np.zeros((5, 4), np.float32)
    pts[:, 0], pts[:, 1], pts[:, 3] = 10 * np.cos(az), 10 * np.sin(az), 0.5
    pts = pts[[2, 0, 4, 1, 3]]  # storage order is not firing order
    scan, n_bad = kitti_scan_to_lidar_scan(pts, 1000, 0.1)
    assert n_bad == 0 and scan.t_ns == 1000
    np.testing.assert_allclose(scan.t_offset_ns, [27_778, 25e6, 50e6, 75e6, 99_972_222], atol=2)
    np.testing.assert_allclose(scan.intensity, 127.5)
    nan = pts.copy()
    nan[1, 2] = np.nan
    scan, n_bad = kitti_scan_to_lidar_scan(nan, 0)
    assert n_bad == 1 and scan.n_points == 4
    assert kitti_scan_to_lidar_scan(np.zeros((0, 4), np.float32), 0) == (None, 0)


# ------------------------------------------------------------------------------------------------ built layouts


def _pose_rows(n: int) -> np.ndarray:
    """KITTI camera poses of a car driving forward (camera z) and turning slowly (about camera y)."""
    rows = []
    for i in range(n):
        a = 0.02 * i
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        rows.append(np.hstack([R, [[0.1 * i], [0.0], [1.0 * i]]]).reshape(-1))
    return np.array(rows)


def _write_scan(path: Path, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-30, 30, (n, 3)), rng.uniform(0, 1, n)]).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    pts.tofile(path)


def _odometry_folder(root: Path) -> Path:
    seq = root / "sequences" / "05"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    n = 4
    np.savetxt(seq / "times.txt", np.arange(n) * 0.1036)
    tr = " ".join(f"{v:.12e}" for v in KITTI_TR_SEQ00_02[:3].reshape(-1))
    (seq / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: " + tr + "\n")
    np.savetxt(root / "poses" / "05.txt", _pose_rows(n))
    for i in range(n):
        _write_scan(seq / "velodyne" / f"{i:06d}.bin", 500, i)
    return seq


def test_odometry_layout(tmp_path):
    seq = _odometry_folder(tmp_path)
    assert is_kitti_folder(seq)
    with open_recording(seq) as rec:
        assert rec.layout == "odometry" and {s.kind for s in rec.streams()} == {"truth", "lidar"}
        recs = list(rec)
    truth = [r for r in recs if isinstance(r, PoseStamped)]
    scans = [r for r in recs if isinstance(r, LidarScan)]
    np.testing.assert_array_equal(truth[0].T_world_body, np.eye(4))
    # body = lidar here (no IMU calibration): camera z forward 1 m per frame = lidar x forward
    np.testing.assert_allclose(truth[1].position_m[0], 1.0 * np.cos(0.0) + 0.0, atol=0.05)
    assert abs(truth[1].position_m[2]) < 0.05
    assert [s.t_ns for s in scans] == [int(round(i * 0.1036e9)) - 50_000_000 for i in range(4)]
    # the dataset root works too, choosing the sequence
    with open_recording(tmp_path) as rec:
        assert len(list(rec)) == len(recs)
    _odometry_folder(tmp_path / "two")
    (tmp_path / "two" / "sequences" / "06").mkdir()
    with pytest.raises(ReaderError, match="pass sequence=... to choose one of the sequences: 05, 06"):
        open_recording(tmp_path / "two")
    with open_recording(tmp_path / "two", sequence="05") as rec:
        assert len(list(rec)) == len(recs)


def test_scan_points_with_a_damaged_exponent_are_counted_and_dropped(tmp_path):
    # before: a reflectance of 8.5e37 (a flipped exponent byte) overflowed the 0-255 intensity scale and the read
    # ended with "LidarScan.intensity: 1 non-finite value(s)", naming no file, after an overflow warning; a point
    # 1e37 m away was kept as it was
    seq = _odometry_folder(tmp_path)
    f = seq / "velodyne" / "000002.bin"
    pts = np.fromfile(f, np.float32).reshape(-1, 4)
    pts[10, 3] = 8.5e37
    pts[11, 0] = 1e37
    pts[12, 3] = -0.5
    pts.tofile(f)
    with open_recording(seq, kinds=["lidar"]) as rec:
        scans = list(rec)
        assert rec.skipped == {("velodyne", "non-finite or out-of-range points"): 3}
    assert [s.n_points for s in scans] == [500, 500, 497, 500]
    assert np.abs(scans[2].points_xyz).max() < 30.0 and scans[2].intensity.max() <= 255.0
    scan, n_bad = kitti_scan_to_lidar_scan(pts, 0)
    assert n_bad == 3 and scan.n_points == 497


def test_raw_layout(tmp_path, shared_data):
    src = shared_data / "camera_lidar" / "kitti_raw_calib"
    if not src.is_dir():
        pytest.skip("kitti_raw_calib not present")
    date = tmp_path / "2011_09_26"
    shutil.copytree(src / "2011_09_26", date)
    drive = date / "2011_09_26_drive_0001_sync"
    (drive / "oxts" / "data").mkdir(parents=True)
    line = (src / "2011_09_26_drive_0001_sync" / "oxts" / "data" / "0000000000.txt").read_text().split()
    stamps = (src / "2011_09_26_drive_0001_sync" / "oxts" / "timestamps.txt").read_text().splitlines()[:3]
    for i in range(3):
        vals = [float(v) for v in line]
        vals[0] += 1e-5 * i  # 1.1 m north per sample
        (drive / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(repr(v) for v in vals))
    (drive / "oxts" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    vsrc = src / "2011_09_26_drive_0001_sync" / "velodyne_points"
    (drive / "velodyne_points").mkdir()
    for f in ("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt"):
        shutil.copy(vsrc / f, drive / "velodyne_points" / f)
    _write_scan(drive / "velodyne_points" / "data" / "0000000000.bin", 300, 0)
    _write_scan(drive / "velodyne_points" / "data" / "0000000001.bin", 0, 1)  # an empty scan
    with open_recording(drive) as rec:
        assert rec.layout == "raw"
        recs = list(rec)
        assert rec.skipped[("velodyne_points", "empty scans")] == 1
    imu = [r for r in recs if isinstance(r, ImuSample)]
    gps = [r for r in recs if isinstance(r, GnssFix)]
    truth = [r for r in recs if isinstance(r, PoseStamped)]
    (scan,) = [r for r in recs if isinstance(r, LidarScan)]
    assert imu[0].t_ns == 1317042145964389445  # 2011-09-26 13:02:25.964389445 taken as UTC
    np.testing.assert_allclose(imu[0].accel_mps2, [float(v) for v in line[11:14]])
    np.testing.assert_allclose(imu[0].gyro_radps, [float(v) for v in line[17:20]])
    assert imu[0].q_wxyz_world_imu is not None
    assert gps[0].lat_deg == float(line[0]) and gps[2].lat_deg == float(line[0]) + 2e-5
    np.testing.assert_array_equal(truth[0].T_world_body, np.eye(4))
    assert abs(np.linalg.norm(truth[2].position_m) - 2.2239) < 0.01  # 2e-5 deg of latitude
    assert scan.t_ns == 1317042145899635528  # timestamps_start
    assert scan.t_offset_ns.max() < 2 * 51_563_810  # within the start..end sweep (0.103 s)
    np.testing.assert_allclose(rec.T_body_lidar[:3, 3], [0.8105, -0.3071, 0.8027], atol=1e-3)


def test_missing_and_bad_files_name_the_file(tmp_path):
    d = tmp_path / "k"
    d.mkdir()
    (d / "KittiEquivBiasedImu.txt").write_text(
        "Time dt accelX accelY accelZ omegaX omegaY omegaZ\n1.0 0.01 0 0 9.8 0 0 0\n1.01 0.01 0 0 9.8 0 0 0\n"
    )
    np.savetxt(d / "KITTI_00_gt_poses_evo.txt", _pose_rows(2))
    with pytest.raises(ReaderError) as ei:
        open_recording(d)
    assert str(ei.value) == f"{d / 'KITTI_00_gt_times_evo.txt'}: missing KITTI file (ground-truth times)"
    np.savetxt(d / "KITTI_00_gt_times_evo.txt", [0.0, 0.1])
    with pytest.raises(ReaderError, match="calib_odometry_seq00.txt: missing KITTI file"):
        open_recording(d)
    (d / "calib_odometry_seq00.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (d / "calib_imu_to_velo_2011_10_03.txt").write_text("R: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(ReaderError, match=r"calib_imu_to_velo_2011_10_03.txt: expected 'R:' \(9 numbers\) and 'T:'"):
        open_recording(d)
    (d / "calib_imu_to_velo_2011_10_03.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    np.savetxt(d / "KITTI_00_gt_times_evo.txt", [0.0, 0.1, 0.2])
    with pytest.raises(ReaderError, match="2 poses but KITTI_00_gt_times_evo.txt has 3 times"):
        open_recording(d)
    np.savetxt(d / "KITTI_00_gt_times_evo.txt", [0.0, 0.1])
    (d / "velodyne_first10").mkdir()
    _write_scan(d / "velodyne_first10" / "000000.bin", 100, 0)
    (d / "velodyne_first10" / "000001.bin").write_bytes(b"\0" * 20)  # truncated mid-point
    with KittiRecording(d, truth_t0_s=1.0) as rec:
        kinds = [type(r).__name__ for r in rec]
        assert rec.skipped[("velodyne_first10", "truncated .bin scans (size not a multiple of 16 bytes)")] == 1
    assert kinds.count("LidarScan") == 1 and kinds.count("PoseStamped") == 2 and kinds.count("ImuSample") == 2
    # a damaged IMU row (cut short, a bad field, NaN) is one sample: counted and dropped, the others kept
    imu_head = "Time dt accelX accelY accelZ omegaX omegaY omegaZ\n"
    (d / "KittiEquivBiasedImu.txt").write_text(
        imu_head + "1.0 0.01 0 0 9.8 0 0 0\n1.01 0.01 0 0\n1.02 0.01 0 0 9.8 0 0x 0\n1.03 0.01 0 0 nan 0 0 0\n"
        "1.04 0.01 0 0 9.8 0 0 0\n"
    )
    with KittiRecording(d, truth_t0_s=1.0) as rec:
        imu = [r.t_ns for r in rec if isinstance(r, ImuSample)]
        assert rec.skipped[("KittiEquivBiasedImu.txt", "malformed rows")] == 3
    assert imu == [1_000_000_000, 1_040_000_000]
    (d / "KittiEquivBiasedImu.txt").write_text("Time dt\n1.0 oops\n")
    with pytest.raises(ReaderError, match="KittiEquivBiasedImu.txt: cannot parse IMU: no row of 8 numbers"):
        open_recording(d)
    # the truth rows must line up with the times: a damaged one is an error naming its line
    rows = _pose_rows(2)
    (d / "KITTI_00_gt_poses_evo.txt").write_text(" ".join(map(str, rows[0])) + "\n1 0 0 0 0 1\n")
    (d / "KittiEquivBiasedImu.txt").write_text(imu_head + "1.0 0.01 0 0 9.8 0 0 0\n")
    with pytest.raises(ReaderError, match=r"gt_poses_evo.txt: cannot parse ground-truth poses: line 2 is not 12 "
                                          r"numbers: '1 0 0 0 0 1'"):
        open_recording(d)
    with pytest.raises(ReaderError, match="neither a ROS 2 bag"):
        open_recording(tmp_path / "k" / "velodyne_first10")


def test_kitti_imu_model_floors_the_accelerometer_bias_walk_for_the_localizer():
    """The localizer's model of KITTI's OXTS output lets the bias follow its mounting misalignment; the replay's
    truth refinement keeps the dataset's own values."""
    from hw.kitti import KITTI_ACCEL_BIAS_WALK_FLOOR, kitti_imu_noise

    meta = {"AccelerometerSigma": 0.01, "GyroscopeSigma": 1.75e-4, "AccelerometerBiasSigma": 1.67e-4,
            "GyroscopeBiasSigma": 2.91e-6, "AverageDeltaT": 0.0100395}
    nav = kitti_imu_noise(meta)
    raw = kitti_imu_noise(meta, bias_walk_floor=False)
    assert nav.accel_bias_random_walk == KITTI_ACCEL_BIAS_WALK_FLOOR > raw.accel_bias_random_walk == 1.67e-4
    assert nav.gyro_bias_random_walk == raw.gyro_bias_random_walk == 2.91e-6
    assert kitti_imu_noise({**meta, "AccelerometerBiasSigma": 0.05}).accel_bias_random_walk == 0.05  # a floor only


# ------------------------------------------------------------------------------------------------ damaged input

IMU_HEAD = "Time dt accelX accelY accelZ omegaX omegaY omegaZ\n"


def _shared_folder(d: Path, n: int = 4) -> Path:
    """A minimal shared-layout folder: two IMU rows, ``n`` poses and times 0.1 s apart, both calibration files."""
    d.mkdir(parents=True, exist_ok=True)
    (d / "KittiEquivBiasedImu.txt").write_text(IMU_HEAD + "1.0 0.01 0 0 9.8 0 0 0\n1.01 0.01 0 0 9.8 0 0 0\n")
    np.savetxt(d / "KITTI_00_gt_poses_evo.txt", _pose_rows(n))
    np.savetxt(d / "KITTI_00_gt_times_evo.txt", np.arange(n) * 0.1)
    (d / "calib_odometry_seq00.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (d / "calib_imu_to_velo_2011_10_03.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: -0.81 0.32 -0.80\n")
    return d


def _set_line(path: Path, lineno: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_nan_in_poses_or_times_is_an_error_naming_the_line(tmp_path):
    d = _shared_folder(tmp_path / "k")
    with KittiRecording(d, truth_t0_s=1.0) as rec:
        assert [s.count for s in rec.streams() if s.kind == "truth"] == [4]
    # before: numpy's "SVD did not converge" traceback from the orthonormalisation
    poses = d / "KITTI_00_gt_poses_evo.txt"
    _set_line(poses, 3, " ".join(["nan", *poses.read_text().splitlines()[2].split()[1:]]))
    with pytest.raises(ReaderError, match=r"gt_poses_evo.txt: cannot parse ground-truth poses: line 3 has a "
                                          r"non-finite value: 'nan "):
        KittiRecording(d, truth_t0_s=1.0)
    _shared_folder(d)
    # before: NaN cast to int64 (a span of 1.8e10 s, a pose 6e10 m away), or a pose miscounted as out of order
    _set_line(d / "KITTI_00_gt_times_evo.txt", 2, "nan")
    with pytest.raises(ReaderError, match=r"gt_times_evo.txt: cannot parse ground-truth times: line 2 has a "
                                          r"non-finite value: 'nan'"):
        KittiRecording(d, truth_t0_s=1.0)
    _set_line(d / "KITTI_00_gt_times_evo.txt", 2, "inf")
    with pytest.raises(ReaderError, match="line 2 has a non-finite value: 'inf'"):
        KittiRecording(d, truth_t0_s=1.0)


@pytest.mark.parametrize("name", ["KittiEquivBiasedImu.txt", "KITTI_00_gt_poses_evo.txt", "KITTI_00_gt_times_evo.txt"])
def test_an_empty_table_is_one_error_saying_so_without_numpy_warnings(tmp_path, name):
    # before: NumPy's "loadtxt: input contained no data" warning (two more lines on the CLI's stderr), then for the
    # IMU "no row of 8 numbers", for the poses "expected 12 numbers (3x4 row-major) per pose, got 1", for the times
    # "4 poses but KITTI_00_gt_times_evo.txt has 0 times" (the empty file not named as the cause)
    d = _shared_folder(tmp_path / "k")
    (d / name).write_text("Time dt accelX accelY accelZ omegaX omegaY omegaZ\n" if name.startswith("KittiE") else "")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ReaderError) as ei:
            KittiRecording(d, truth_t0_s=1.0)
    assert str(ei.value).startswith(f"{d / name}: cannot parse ")
    assert str(ei.value).endswith("numbers (the file has no data lines)")
    (d / name).write_text("time\nabc\n" if name.startswith("KittiE") else "abc\n")
    with pytest.raises(ReaderError, match=f"{name}: cannot parse .*(line 1 is not a row of numbers: .abc.|no row of 8 numbers)$"):
        KittiRecording(d, truth_t0_s=1.0)


def test_truth_times_that_do_not_increase_are_an_error_naming_the_line(tmp_path):
    d = _shared_folder(tmp_path / "k")
    times = d / "KITTI_00_gt_times_evo.txt"
    times.write_text("0.0\n0.1\n\n-50\n0.3\n")  # before: read as 4 poses over 50.3 s, nothing said
    with pytest.raises(ReaderError) as ei:
        KittiRecording(d, truth_t0_s=1.0)
    assert str(ei.value) == (
        f"{times}: ground-truth times do not increase: line 4 (-50.000000 s) is not after line 2 (0.100000 s)"
    )
    times.write_text("0.0\n9e4\n0.2\n0.3\n")  # one time thrown ahead: both lines are named
    with pytest.raises(ReaderError, match=r"line 3 \(0.200000 s\) is not after line 2 \(90000.000000 s\)"):
        KittiRecording(d, truth_t0_s=1.0)
    times.write_text("0.0\n0.1\n0.1\n0.3\n")  # a repeated time cannot be two frames either
    with pytest.raises(ReaderError, match=r"line 3 \(0.100000 s\) is not after line 2"):
        KittiRecording(d, truth_t0_s=1.0)
    # the odometry layout's times.txt lines up with its poses and scans the same way
    seq = _odometry_folder(tmp_path / "odo")
    (seq / "times.txt").write_text("0.0\n0.2\n0.1\n0.3\n")
    with pytest.raises(ReaderError, match=r"times.txt: frame times do not increase: line 3 \(0.100000 s\)"):
        KittiRecording(seq)
    (seq / "times.txt").write_text("0.0\nnan\n0.2\n0.3\n")
    with pytest.raises(ReaderError, match=r"times.txt: cannot parse frame times: line 2 has a non-finite value"):
        KittiRecording(seq)


def test_calibration_must_be_finite_and_a_rotation(tmp_path):
    d = _shared_folder(tmp_path / "k")
    imu_velo, cam = d / "calib_imu_to_velo_2011_10_03.txt", d / "calib_odometry_seq00.txt"
    # rounding as printed (4 digits of a 0.1 rad turn) is accepted and put back on SO(3)
    c, s = np.cos(0.1), np.sin(0.1)
    imu_velo.write_text(f"calib_time: 15-Mar-2012 11:45:23\nR: {c:.4f} {-s:.4f} 0 {s:.4f} {c:.4f} 0 0 0 1\nT: 1 2 3\n")
    with KittiRecording(d, truth_t0_s=1.0) as rec:
        R = np.linalg.inv(rec.T_body_lidar)[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R, [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-4)
    # before: numpy's "SVD did not converge" traceback
    imu_velo.write_text("calib_time: 15-Mar-2012 11:45:23\nR: nan 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    with pytest.raises(ReaderError) as ei:
        KittiRecording(d, truth_t0_s=1.0)
    assert str(ei.value) == f"{imu_velo}: line 2: 'R' has a non-finite value (nan at number 1)"
    imu_velo.write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 inf 0\n")
    with pytest.raises(ReaderError, match=r"line 2: 'T' has a non-finite value \(inf at number 2\)"):
        KittiRecording(d, truth_t0_s=1.0)
    # before: an all-zero R silently became the identity, a mirror silently a rotation
    imu_velo.write_text("R: 0 0 0 0 0 0 0 0 0\nT: 0 0 0\n")
    with pytest.raises(ReaderError) as ei:
        KittiRecording(d, truth_t0_s=1.0)
    assert str(ei.value) == f"{imu_velo}: line 1: 'R' is not a rotation (max |R^T R - I| = 1, det = 0)"
    imu_velo.write_text("R: 1 0 0 0 1 0 0 0 -1\nT: 0 0 0\n")
    with pytest.raises(ReaderError, match=r"'R' is not a rotation \(max \|R\^T R - I\| = 0, det = -1\)"):
        KittiRecording(d, truth_t0_s=1.0)
    imu_velo.write_text("R: 1 0 0 0 1 0 0 0 1\nT: 0 0 0\n")
    cam.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: nan 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ReaderError, match=r"calib_odometry_seq00.txt: line 2: 'Tr' has a non-finite value"):
        KittiRecording(d, truth_t0_s=1.0)
    cam.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 2 0 0 0 0 2 0 0 0 0 2 0\n")
    with pytest.raises(ReaderError, match=r"line 2: 'Tr' is not a rotation \(max \|R\^T R - I\| = 3, det = 8\)"):
        KittiRecording(d, truth_t0_s=1.0)
    # the odometry layout's calib.txt goes through the same check
    seq = _odometry_folder(tmp_path / "odo")
    (seq / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 0 0 0 0 0 0 0 0 0 0 0 0\n")
    with pytest.raises(ReaderError, match=r"calib.txt: line 2: 'Tr' is not a rotation"):
        KittiRecording(seq)


def test_a_pose_whose_rotation_is_not_one_is_an_error_naming_the_line(tmp_path):
    d = _shared_folder(tmp_path / "k")
    poses = d / "KITTI_00_gt_poses_evo.txt"
    _set_line(poses, 2, "0 0 0 1 0 0 0 2 0 0 0 3")  # before: silently the identity rotation
    with pytest.raises(ReaderError) as ei:
        KittiRecording(d, truth_t0_s=1.0)
    assert str(ei.value) == (
        f"{poses}: ground-truth poses: line 2: the 3x3 block is not a rotation (max |R^T R - I| = 1, det = 0)"
    )


# one real OXTS row (KITTI raw 2011_09_26_drive_0001 oxts/data/0000000000.txt): lat lon alt roll pitch yaw vn ve vf
# vl vu ax ay az af al au wx wy wz wf wl wu pos_accuracy vel_accuracy navstat numsats posmode velmode orimode
OXTS_ROW = (
    "49.015003823272 8.4342971002335 116.43032836914 0.035752 0.00903 -2.6087069803847 -6.811441479104 "
    "-11.275641809511 13.172716663769 -0.12475264293164 -0.032919903047354 -0.44519814607457 0.042957369847256 "
    "10.209865300506 -0.34030092211055 -0.31686915378551 10.209117821189 0.0090951755733632 -0.023140741253985 "
    "-0.017909034508194 0.0089018002187228 -0.022495299354602 -0.018809330937153 0.027658633371879 "
    "0.012727922061358 4 11 6 6 6"
)
RAW_T0_NS = 1_317_042_145_964_389_445  # 2011-09-26 13:02:25.964389445


def _stamp(t_ns: int) -> str:
    import datetime as dt

    day = dt.datetime.fromtimestamp(t_ns // 1_000_000_000, dt.UTC)
    return f"{day:%Y-%m-%d %H:%M:%S}.{t_ns % 1_000_000_000:09d}"


def _raw_drive(root: Path, n_oxts: int = 3, n_scans: int = 2) -> Path:
    """A KITTI raw drive built from synthetic data: ``n_oxts`` OXTS rows 0.1 s apart (1.1 m north each) and
    ``n_scans`` scans (0.103 s sweeps starting 0.05 s before each row), with an IMU-to-velodyne calibration."""
    drive = root / "2011_09_26_drive_0001_sync"
    (drive / "oxts" / "data").mkdir(parents=True)
    (root / "calib_imu_to_velo.txt").write_text("R: 1 0 0 0 1 0 0 0 1\nT: -0.81 0.32 -0.80\n")
    for i in range(n_oxts):
        vals = OXTS_ROW.split()
        vals[0] = repr(float(vals[0]) + 1e-5 * i)
        (drive / "oxts" / "data" / f"{i:010d}.txt").write_text(" ".join(vals) + "\n")
    t = [RAW_T0_NS + i * 100_000_000 for i in range(max(n_oxts, n_scans))]
    (drive / "oxts" / "timestamps.txt").write_text("".join(_stamp(x) + "\n" for x in t[:n_oxts]))
    velo = drive / "velodyne_points"
    for name, shift in (("timestamps_start", -50_000_000), ("timestamps", 1_500_000), ("timestamps_end", 53_000_000)):
        (velo / "data").mkdir(parents=True, exist_ok=True)
        (velo / f"{name}.txt").write_text("".join(_stamp(x + shift) + "\n" for x in t[:n_scans]))
    for i in range(n_scans):
        _write_scan(velo / "data" / f"{i:010d}.bin", 300, i)
    return drive


def _kinds(rec) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in rec:
        out[type(r).__name__] = out.get(type(r).__name__, 0) + 1
    return out


def test_raw_scan_not_named_by_its_index_and_binary_text_name_the_file(tmp_path):
    drive = _raw_drive(tmp_path)
    with KittiRecording(drive) as rec:
        assert _kinds(rec) == {"ImuSample": 3, "GnssFix": 3, "PoseStamped": 3, "LidarScan": 2}
        assert not rec.skipped
    velo = drive / "velodyne_points"
    (velo / "data" / "0000000001.bin").rename(velo / "data" / "scan_b.bin")  # before: int() ValueError traceback
    with pytest.raises(ReaderError) as ei:
        KittiRecording(drive)
    assert str(ei.value) == (
        f"{velo / 'data'}: scan file scan_b.bin is not named by its frame index (0000000042.bin)"
    )
    (velo / "data" / "scan_b.bin").rename(velo / "data" / "0000000001.bin")
    # before: UnicodeDecodeError tracebacks
    stamps = drive / "oxts" / "timestamps.txt"
    good = stamps.read_bytes()
    stamps.write_bytes(good[:40] + b"\x97\xff" + good[42:])
    with pytest.raises(ReaderError) as ei:
        KittiRecording(drive)
    assert str(ei.value) == f"{stamps}: cannot parse timestamps: line 2 (byte 40) is not UTF-8 text"
    stamps.write_bytes(good)
    (velo / "timestamps_end.txt").write_bytes(b"\x00\x97" * 20)
    with pytest.raises(ReaderError, match=r"timestamps_end.txt: cannot parse timestamps: line 1 \(byte 1\)"):
        KittiRecording(drive)
    (tmp_path / "calib_imu_to_velo.txt").write_bytes(b"R: 1 0 0 0 1 0 0 0 1\nT: \xe9\n")
    with pytest.raises(ReaderError, match=r"calib_imu_to_velo.txt: cannot parse calibration: line 2 \(byte 24\)"):
        KittiRecording(drive)


def _set_oxts(drive: Path, i: int, col: int | None = None, value: str = "", raw: bytes | None = None) -> None:
    f = drive / "oxts" / "data" / f"{i:010d}.txt"
    if raw is not None:
        f.write_bytes(raw)
        return
    vals = f.read_text().split()
    vals[col] = value
    f.write_text(" ".join(vals) + "\n")


def test_raw_damaged_oxts_rows_are_counted_and_dropped_from_the_streams_that_use_them(tmp_path):
    """One oxts/data file is one sample: a bad value loses the records made from it, counted by stream and reason
    (before: numpy's SVD traceback for a NaN angle, a record error naming no file after the table for NaN
    lat/accel or lat 999, a UnicodeDecodeError traceback for binary bytes)."""
    cases = [
        ("roll_nan", 1, 3, "nan", {"oxts": 1, "oxts_pose": 1}, "rows with non-finite values"),
        ("accel_nan", 1, 11, "nan", {"oxts": 1}, "rows with non-finite values"),
        ("gyro_inf", 1, 19, "-inf", {"oxts": 1}, "rows with non-finite values"),
        ("lat_nan", 1, 0, "nan", {"oxts_gps": 1, "oxts_pose": 1}, "rows with non-finite values"),
        ("lat_999", 1, 0, "999", {"oxts_gps": 1, "oxts_pose": 1}, "rows with latitude/longitude out of range"),
        ("lon_-200", 1, 1, "-200", {"oxts_gps": 1, "oxts_pose": 1}, "rows with latitude/longitude out of range"),
        ("text", 1, 5, "yaw?", {"oxts": 1, "oxts_gps": 1, "oxts_pose": 1}, "malformed rows"),
    ]
    for name, row, col, value, lost, reason in cases:
        drive = _raw_drive(tmp_path / name, n_scans=0)
        _set_oxts(drive, row, col, value)
        with KittiRecording(drive) as rec:
            recs = list(rec)
            assert dict(rec.skipped) == {(s, reason): n for s, n in lost.items()}, name
            counts = {s.name: s.count for s in rec.streams()}
        assert counts == {s: 3 - lost.get(s, 0) for s in ("oxts", "oxts_gps", "oxts_pose")}, name
        for kind, stream in ((ImuSample, "oxts"), (GnssFix, "oxts_gps"), (PoseStamped, "oxts_pose")):
            t = [r.t_ns for r in recs if isinstance(r, kind)]
            want = [RAW_T0_NS + i * 100_000_000 for i in range(3) if not (stream in lost and i == row)]
            assert t == want, (name, stream)
    # binary bytes, a file cut short: the whole sample; 25..29 numbers (the unused status fields missing) are read
    drive = _raw_drive(tmp_path / "files", n_scans=0)
    _set_oxts(drive, 0, raw=b"\x97\x00\xff" * 40)
    _set_oxts(drive, 1, raw=OXTS_ROW[:60].encode())
    _set_oxts(drive, 2, raw=" ".join(OXTS_ROW.split()[:27]).encode())
    with KittiRecording(drive) as rec:
        recs = list(rec)
        assert dict(rec.skipped) == {(s, "malformed rows"): 2 for s in ("oxts", "oxts_gps", "oxts_pose")}
    assert _kinds(recs) == {"ImuSample": 1, "GnssFix": 1, "PoseStamped": 1}
    # the first pose damaged: world is the first usable one
    drive = _raw_drive(tmp_path / "first", n_scans=0)
    _set_oxts(drive, 0, 4, "nan")
    with KittiRecording(drive, kinds=["truth"]) as rec:
        truth = list(rec)
        assert dict(rec.skipped) == {("oxts_pose", "rows with non-finite values"): 1}  # only the streams read
    assert [p.t_ns for p in truth] == [RAW_T0_NS + 100_000_000, RAW_T0_NS + 200_000_000]
    np.testing.assert_array_equal(truth[0].T_world_body, np.eye(4))
    assert abs(np.linalg.norm(truth[1].position_m) - 1.112) < 0.01  # 1e-5 deg of latitude
    for i in range(3):
        _set_oxts(drive, i, raw=b"")
    with pytest.raises(ReaderError, match=r"oxts/data: no file of 30 numbers \(see oxts/dataformat.txt\)"):
        KittiRecording(drive)


def test_imu_rows_beyond_any_imus_range_are_counted_and_dropped(tmp_path):
    # before: an accelerometer value of 1e30 m/s^2 (or a gyro of 1e4 rad/s) was yielded as a sample, with nothing
    # skipped, where a bag's IMU message with it is refused ("beyond any IMU's range")
    d = _shared_folder(tmp_path / "k")
    rows = [f"{1.0 + 0.01 * i:.2f} 0.01 0 0 9.8 0 0 0.1" for i in range(6)]
    rows[2] = "1.02 0.01 1e30 0 9.8 0 0 0.1"
    rows[4] = "1.04 0.01 0 0 9.8 0 -1e4 0.1"
    (d / "KittiEquivBiasedImu.txt").write_text(IMU_HEAD + "\n".join(rows) + "\n")
    with KittiRecording(d, kinds=["imu"], truth_t0_s=1.0) as rec:
        imu = list(rec)
        assert dict(rec.skipped) == {("KittiEquivBiasedImu.txt", "rows beyond any IMU's range"): 2}
    assert [r.t_ns for r in imu] == [1_000_000_000, 1_010_000_000, 1_030_000_000, 1_050_000_000]
    # the raw layout's oxts rows the same way (only the IMU stream loses the row)
    drive = _raw_drive(tmp_path / "raw", n_scans=0)
    _set_oxts(drive, 1, 12, "-3e5")
    with KittiRecording(drive) as rec:
        recs = list(rec)
        assert dict(rec.skipped) == {("oxts", "rows beyond any IMU's range"): 1}
    assert _kinds(recs) == {"ImuSample": 2, "GnssFix": 3, "PoseStamped": 3}


def test_raw_oxts_stamps_out_of_sequence_are_counted_and_dropped(tmp_path):
    """Before: one oxts stamp set 60 s back was sorted to the front: 'over 60.100 s', nothing skipped."""
    step = 100_000_000
    cases = [
        ("back", [0, -60_000_000_000, 2 * step, 3 * step], [0, 2 * step, 3 * step]),
        ("ahead_first", [60_000_000_000, step, 2 * step, 3 * step], [step, 2 * step, 3 * step]),
        ("ahead", [0, step, 60_000_000_000, 3 * step], [0, step, 3 * step]),
        ("repeated", [0, step, step, 3 * step], [0, step, 3 * step]),
    ]
    for name, stamps, kept in cases:
        drive = _raw_drive(tmp_path / name, n_oxts=4, n_scans=0)
        (drive / "oxts" / "timestamps.txt").write_text("".join(_stamp(RAW_T0_NS + s) + "\n" for s in stamps))
        with KittiRecording(drive) as rec:
            recs = list(rec)
            assert dict(rec.skipped) == {(s, "out-of-order stamps"): 1 for s in ("oxts", "oxts_gps", "oxts_pose")}
        for kind in (ImuSample, GnssFix, PoseStamped):
            assert [r.t_ns - RAW_T0_NS for r in recs if isinstance(r, kind)] == kept, (name, kind)
        truth = [r for r in recs if isinstance(r, PoseStamped)]
        np.testing.assert_array_equal(truth[0].T_world_body, np.eye(4))


def test_raw_scan_with_an_implausible_end_stamp_is_counted_and_timed_by_the_nominal_period(tmp_path):
    """Before: an end stamp an hour after the start spread scan 1's points over 3600.1 s, nothing reported (and one
    before the start fell back to the nominal period silently)."""
    drive = _raw_drive(tmp_path, n_oxts=0, n_scans=4)
    velo = drive / "velodyne_points"
    start = [RAW_T0_NS - 50_000_000 + i * 100_000_000 for i in range(4)]
    end = [t + 103_000_000 for t in start]
    end[1] += 3600 * 10**9
    end[2] = start[2] - 1_000_000
    end[3] = start[3] + 210_000_000  # 2.1 revolutions of the 0.1 s nominal period
    (velo / "timestamps_end.txt").write_text("".join(_stamp(t) + "\n" for t in end))
    shutil.rmtree(drive / "oxts")
    with KittiRecording(drive) as rec:
        scans = list(rec)
        reason = "scans with an implausible start-to-end time (point times from the nominal period)"
        assert dict(rec.skipped) == {("velodyne_points", reason): 3}
    assert [s.t_ns for s in scans] == start
    spans = [s.t_offset_ns.max() for s in scans]
    assert 0.09e9 < spans[0] < 0.103e9  # the real sweep time (0.103 s) where it is plausible
    assert all(0.09e9 < x < 0.1e9 for x in spans[1:])
    (velo / "timestamps_end.txt").write_text("".join(_stamp(t) + "\n" for t in end[:3]))
    with pytest.raises(ReaderError, match="timestamps_end.txt: 3 stamps but timestamps_start.txt has 4"):
        KittiRecording(drive)


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        # before: INT64_MIN truth stamps with a numpy cast warning, all but one pose dropped as duplicates
        ("truth_t0_s", float("nan"), "truth_t0_s must be a finite time in seconds, got nan"),
        ("truth_t0_s", 46_535_000_000_000, r"truth_t0_s is 46535000000000 s, beyond the int64 ns clock \(a time in ns\?\)"),
        ("truth_t0_s", "46535", "truth_t0_s must be a number of seconds, got '46535'"),
        ("time_offset_s", float("inf"), "time_offset_s must be a finite time in seconds"),
        # before: 'cannot convert float NaN to integer'; a period in ns put the scans 5e7 s before the truth
        ("scan_period_s", float("nan"), "scan_period_s must be a finite time in seconds"),
        ("scan_period_s", 100_000_000, r"scan_period_s must be in \(0, 1\] s, got 100000000 \(a value in ms or ns\?\)"),
        ("scan_period_s", -0.1, r"scan_period_s must be in \(0, 1\] s, got -0.1"),
        # before: 'not enough values to unpack', or a latitude of 200 deg used as it was
        ("gnss_origin_lla", (49.0, 8.4), r"gnss_origin_lla must be three finite numbers .*got \(49.0, 8.4\)"),
        ("gnss_origin_lla", (200.0, 8.4, 115.0), "gnss_origin_lla must be three finite numbers"),
        ("gnss_origin_lla", "49 8.4 115", "gnss_origin_lla must be"),
    ],
)
def test_bad_options_are_one_config_error_naming_the_option(tmp_path, option, value, message):
    from hw.errors import ConfigError

    d = _shared_folder(tmp_path / "k")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy cast warning on the way
        with pytest.raises(ConfigError, match=f"KittiRecording: {message}"):
            open_recording(d, **{option: value})
    with KittiRecording(d, truth_t0_s=np.float64(1.0), scan_period_s=0.1, gnss_origin_lla=[49, 8, 100]) as rec:
        assert rec.truth_t0_s == 1.0 and rec.gnss_origin_lla == (49.0, 8.0, 100.0)
