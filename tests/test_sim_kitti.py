"""KITTI replay on the real kitti00 folder: clock, gravity alignment, scene clearance, sweeps, bag round trip."""

from __future__ import annotations

import numpy as np
import pytest

from hw.records import ImuSample, LidarScan, PoseStamped


@pytest.fixture(scope="module")
def plan(shared_data):
    from eval.sim.kitti_replay import KittiReplayConfig, plan_kitti_replay

    return plan_kitti_replay(shared_data / "kitti00", KittiReplayConfig(duration_s=3.0))


@pytest.fixture(scope="module")
def plan_full(shared_data):
    """The whole drive (its IMU list spans every dropout; the sweeps are not cast here)."""
    from eval.sim.kitti_replay import plan_kitti_replay

    return plan_kitti_replay(shared_data / "kitti00")


def test_truth_clock_matches_the_gyro_at_46535_00(plan):
    """Truth yaw rate against the real gyro z over the whole drive, for clock offsets of -100..+100 ms."""
    # KITTI's truth starts at 46535.00 s (checked by the planner); the replay starts at the first truth frame inside
    # continuous IMU coverage (the OXTS file's first row is followed by a 1.9 s gap)
    assert plan.cfg.truth_t0_s == 46535.0 and 46536_400_000_000 < plan.t0_ns < 46536_500_000_000
    assert "from 1.45 s" in plan.notes["truth refinement"]
    offs, rms = plan.clock_offsets_s, plan.clock_rms_radps
    assert abs(offs[np.argmin(rms)]) <= 0.0101
    assert rms.min() < 0.02 and rms[0] > 1.3 * rms.min() and rms[-1] > 1.3 * rms.min()


def test_replay_world_is_level_and_the_scene_keeps_clear_of_the_road(plan):
    assert "rotated level" in plan.notes["gravity alignment"]
    tilt = float(plan.notes["gravity alignment"].split("tilted ")[1].split(" deg")[0])
    assert 2.0 < tilt < 3.5  # KITTI's first camera frame is tilted by ~2.8 deg
    T = plan.truth.T
    assert np.ptp(T[:, 2, 3]) < 10.0  # level world: the 3.7 km drive spans a few metres of height, not ~26 m
    assert len(plan.scene.boxes) > 200
    p = T[:, :3, 3]
    b = plan.scene.boxes
    rel = p[:, None, :2] - b.center[None, :, :2]
    c, s = np.cos(b.yaw)[None], np.sin(b.yaw)[None]
    lx = np.abs(c * rel[..., 0] + s * rel[..., 1]) - b.half[None, :, 0]
    ly = np.abs(-s * rel[..., 0] + c * rel[..., 1]) - b.half[None, :, 1]
    dist = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
    # 5 m clearance from the 1 m path samples, so at least 4.5 m from any truth position.
    assert dist.min() > 4.5
    # The road is under the wheels: ground 0.93 m below the IMU. Where the drive revisits a street, KITTI's truth
    # disagrees with itself in height (0.3 m median, up to 1.1 m), so one static ground matches within ~1 m there.
    agl = p[:, 2] - plan.scene.ground_height(p[:, :2])
    assert abs(np.median(agl) - 0.93) < 0.05
    assert np.all(np.abs(agl - 0.93) < 1.0)


def test_replay_streams_real_imu_and_ray_cast_sweeps(plan, shared_data):
    from eval.sim.kitti_replay import simulate_kitti_replay

    recs = list(simulate_kitti_replay(plan))
    t = np.array([r.t_ns for r in recs])
    assert np.all(np.diff(t) >= 0)
    scans = [r for r in recs if isinstance(r, LidarScan)]
    assert len(scans) == 30
    imu = [r for r in recs if isinstance(r, ImuSample)]
    raw = np.loadtxt(shared_data / "kitti00" / "KittiEquivBiasedImu.txt", skiprows=1)
    row = np.nonzero(np.rint(raw[:, 0] * 1e9).astype(np.int64) == imu[5].t_ns)[0]
    assert row.size == 1
    np.testing.assert_array_equal(imu[5].accel_mps2, raw[row[0], 2:5])  # the real samples, untouched
    truth = [r for r in recs if isinstance(r, PoseStamped)]
    assert len(truth) == 29 and truth[0].t_ns == plan.t0_ns  # KITTI frames are ~0.1036 s apart
    # Points lie on the scene: re-cast from the interpolated truth pose at each firing time.
    s = scans[25]
    assert s.n_points > 15000
    tp = s.point_t_ns * 1e-9
    TL = plan.truth(tp) @ plan.T_body_lidar
    r = np.linalg.norm(s.points_xyz, axis=1)
    d = np.einsum("nij,nj->ni", TL[:, :3, :3], s.points_xyz / r[:, None])
    hit = plan.scene.raycast_hits(TL[:, :3, 3], d)
    err = r - hit.range_m
    assert np.all(np.isfinite(err)) and np.std(err) < 0.04 and np.max(np.abs(err)) < 0.2
    kinds = {plan.scene.kind_of(int(i)) for i in np.unique(hit.object_id)}
    assert {"ground", "building"} <= kinds


def test_kitti_replay_bag_reads_back(shared_data, tmp_path):
    pytest.importorskip("hw.bag_writer", reason="hw.bag_writer not there yet")
    from typer.testing import CliRunner

    from eval.cli import app
    from hw import open_recording, record_kind

    out = tmp_path / "kitti.bag"
    res = CliRunner().invoke(app, ["sim", "kitti-replay", "--kitti", str(shared_data / "kitti00"), "--out", str(out),
                                   "--duration", "0.5"])
    assert res.exit_code == 0, res.output
    counts: dict[str, int] = {}
    with open_recording(out) as rec:
        for r in rec:
            counts[record_kind(r)] = counts.get(record_kind(r), 0) + 1
    assert counts["lidar"] == 5 and counts["truth"] == 5
    assert counts["imu"] > 0 and counts["gnss"] >= 1


def _imu_prediction_errors(truth, imu, t_starts_s, horizon_s=1.0):
    """Position error (m) after ``horizon_s`` of integrating the real IMU from the truth state (velocity by central
    difference of the truth) at each start time, against the truth there."""
    import gtsam

    ti = np.array([r.t_ns for r in imu]) * 1e-9
    acc = np.array([r.accel_mps2 for r in imu])
    gyr = np.array([r.gyro_radps for r in imu])
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(9.80665)
    out = []
    for t0 in t_starts_s:
        T0, T1 = truth(np.array([t0]))[0], truth(np.array([t0 + horizon_s]))[0]
        v0 = (truth(np.array([t0 + 0.02]))[0, :3, 3] - truth(np.array([t0 - 0.02]))[0, :3, 3]) / 0.04
        pim = gtsam.PreintegratedCombinedMeasurements(p, gtsam.imuBias.ConstantBias())
        j = int(np.searchsorted(ti, t0, side="right")) - 1
        t = t0
        while t < t0 + horizon_s - 1e-9:
            t_next = min(ti[j + 1], t0 + horizon_s)
            pim.integrateMeasurement(acc[j], gyr[j], t_next - t)
            t, j = t_next, j + 1
        pred = pim.predict(gtsam.NavState(gtsam.Rot3(T0[:3, :3]), T0[:3, 3], v0), gtsam.imuBias.ConstantBias())
        out.append(float(np.linalg.norm(pred.position() - T1[:3, 3])))
    return np.array(out)


def test_refined_truth_agrees_with_the_real_imu_where_kittis_poses_do_not(plan, plan_full, shared_data):
    """KITTI's poses move in steps 36-38 s into the drive (constant speed for 1.5 s, then a jump); the real IMU
    disagrees with them there by decimetres over a second. The replay's refined truth follows the IMU."""
    from eval.sim.kitti_replay import TruthInterpolator, _load

    _, imu, _, truth = _load(shared_data / "kitti00")
    ts = np.array([r.t_ns for r in truth]) * 1e-9
    raw = TruthInterpolator(ts, plan.R_align_T() @ np.array([r.T_world_body for r in truth]))
    starts = ts[0] + np.arange(34.0, 39.0, 0.5)
    e_raw = _imu_prediction_errors(raw, imu, starts)
    # the replay's own IMU: KITTI's dropout at 35.9-37.5 s is bridged with re-synthesised rows (see below)
    e_ref = _imu_prediction_errors(plan.truth, plan_full.imu, starts)
    assert e_raw.max() > 0.3 and np.ptp(e_raw) > 0.4
    # the refined truth's residual is steady (~0.1 m: the accelerometer bias, not removed here), without the steps
    assert e_ref.max() < 0.15 and np.ptp(e_ref) < 0.05, (e_ref.round(3), e_raw.round(3))
    assert np.median(e_ref) < 0.5 * np.median(e_raw)


def _gyro_vs_truth_deg(truth, imu, t0: float, t1: float) -> float:
    """Largest axis (deg) of the rotation the gyro integrates over [t0, t1] s against the truth's rotation there."""
    from eval.sim.trajectory import so3_exp, so3_log

    ti = np.array([r.t_ns for r in imu]) * 1e-9
    gyr = np.array([r.gyro_radps for r in imu])
    j = np.nonzero((ti >= t0) & (ti < t1))[0]
    R = np.eye(3)
    for a, b, w in zip(ti[j], np.r_[ti[j[1:]], t1], gyr[j], strict=True):
        R = R @ so3_exp(w * (b - a))
    Ta, Tb = truth(np.array([ti[j[0]], t1]))
    return float(np.degrees(np.abs(so3_log(R.T @ Ta[:3, :3].T @ Tb[:3, :3])).max()))


def test_interpolated_imu_spans_finds_the_straight_stretches_only():
    from eval.sim.kitti_replay import interpolated_imu_spans

    rng = np.random.default_rng(3)
    t = 100.0 + 0.01 * np.arange(2000) + rng.uniform(-1e-4, 1e-4, 2000)
    acc = rng.normal(0.0, 0.1, (2000, 3)) + [0.0, 0.0, 9.81]
    gyr = rng.normal(0.0, 2e-3, (2000, 3))
    assert interpolated_imu_spans(t, acc, gyr).shape == (0, 2)  # measured noise bends every sample
    for a, b in ((500, 660), (1200, 1206)):  # a 1.6 s dropout and one of 5 rows
        s = (t[a:b + 1] - t[a]) / (t[b] - t[a])
        acc[a:b + 1] = acc[a] + s[:, None] * (acc[b] - acc[a])
        gyr[a:b + 1] = gyr[a] + s[:, None] * (gyr[b] - gyr[a])
    spans = interpolated_imu_spans(t, acc, gyr)
    np.testing.assert_allclose(spans, [[t[500], t[660]]])  # the short one is below min_samples


def test_hermite_bridge_meets_both_states_and_its_imu_integrates_across():
    """The dropout curve starts and ends at the two states (pose, velocity), and the IMU re-synthesised from it
    (noise-free) integrates from the first state to the second."""
    import gtsam

    from eval.sim.kitti_replay import _HermiteBridge
    from eval.sim.trajectory import so3_exp

    T0, T1 = np.eye(4), np.eye(4)
    T0[:3, :3], T0[:3, 3] = so3_exp(np.array([0.02, -0.01, 0.3])), [1.0, 2.0, 0.1]
    T1[:3, :3], T1[:3, 3] = so3_exp(np.array([-0.01, 0.03, 1.1])), [9.0, 10.0, 0.3]
    v0, v1, w0, w1 = np.array([6.0, 2.0, 0.1]), np.array([3.0, 7.0, 0.0]), [0.0, 0.01, 0.4], [0.02, 0.0, 0.6]
    c = _HermiteBridge(10.0, T0, v0, w0, 11.6, T1, v1, w1)
    np.testing.assert_allclose(c.pose(np.array([10.0, 11.6])), [T0, T1], atol=1e-12)
    np.testing.assert_allclose(c.body_rate(np.array([10.0]))[0], w0, atol=1e-6)
    t = 10.0 + 0.001 * np.arange(1600)
    R = c.pose(t)[:, :3, :3]
    g = np.array([0.0, 0.0, -9.80665])
    f = np.einsum("nji,nj->ni", R, c.accel(t + 0.0005) - g)
    w = c.body_rate(t + 0.0005)
    pim = gtsam.PreintegratedCombinedMeasurements(gtsam.PreintegrationCombinedParams.MakeSharedU(9.80665),
                                                  gtsam.imuBias.ConstantBias())
    for fk, wk in zip(f, w, strict=True):
        pim.integrateMeasurement(fk, wk, 0.001)
    pred = pim.predict(gtsam.NavState(gtsam.Rot3(T0[:3, :3]), T0[:3, 3], v0), gtsam.imuBias.ConstantBias())
    assert np.linalg.norm(pred.position() - T1[:3, 3]) < 0.01
    assert np.linalg.norm(pred.velocity() - v1) < 0.02
    assert np.degrees(np.linalg.norm(gtsam.Rot3.Logmap(pred.attitude().between(gtsam.Rot3(T1[:3, :3]))))) < 0.05


def test_replay_bridges_kittis_imu_dropouts_with_rows_that_measure_the_motion(plan_full, shared_data):
    """KITTI 00's IMU file draws straight lines across 8 dropouts of the unit (12.6 s); across them the rows
    contradict the measured poses on either side by up to 11 deg of yaw. The replay's rows there are re-synthesised
    from the motion it casts the sweeps along: the gyro then agrees with the truth's rotation across every dropout,
    and so does the accelerometer with its path."""
    from eval.sim.kitti_replay import _load

    note = plan_full.notes["IMU dropouts"]
    assert note.startswith("8 stretches of interpolated IMU rows (12.6 s: 35.9, 198.2, 202.6, 219.2, 235.8, 278.5")
    _, raw_imu, _, _ = _load(shared_data / "kitti00")
    t0 = plan_full.cfg.truth_t0_s
    raw, rep = [], []
    for a in (35.9, 198.2, 202.6, 219.2, 235.8, 278.5, 305.1, 307.3):
        raw.append(_gyro_vs_truth_deg(plan_full.truth, raw_imu, t0 + a - 0.3, t0 + a + 2.0))
        rep.append(_gyro_vs_truth_deg(plan_full.truth, plan_full.imu, t0 + a - 0.3, t0 + a + 2.0))
    assert max(raw) > 5.0, raw  # the interpolated rows miss a turn by degrees
    assert max(rep) < 0.3, rep  # gyro bias (~0.02 deg/s) and noise over 2.3 s
    starts = t0 + np.array([198.0, 202.4, 219.0, 278.3, 305.0, 307.1])
    e_rep = _imu_prediction_errors(plan_full.truth, plan_full.imu, starts, horizon_s=2.0)
    e_raw = _imu_prediction_errors(plan_full.truth, raw_imu, starts, horizon_s=2.0)
    assert e_rep.max() < 0.1 and e_raw.max() > 1.0, (e_rep.round(3), e_raw.round(3))


def test_damage_the_reader_skips_in_the_kitti_folder_is_reported(shared_data, tmp_path):
    # before: a damaged IMU row (1e30 m/s^2) or a GPS row thrown two hours ahead was dropped by the reader and the
    # replay said nothing of it
    from eval.sim.kitti_replay import KittiReplayConfig, plan_kitti_replay

    src = shared_data / "kitti00"
    if not (src / "KittiEquivBiasedImu.txt").is_file():
        pytest.skip("shared data: kitti00 not present")
    k = tmp_path / "k"
    k.mkdir()
    for f in src.iterdir():
        if f.name not in ("KittiEquivBiasedImu.txt", "velodyne_first10"):
            (k / f.name).symlink_to(f)
    rows = (src / "KittiEquivBiasedImu.txt").read_text().splitlines()
    vals = rows[5000].split()
    vals[2] = "1e30"
    rows[5000] = " ".join(vals)
    (k / "KittiEquivBiasedImu.txt").write_text("\n".join(rows) + "\n")
    plan = plan_kitti_replay(k, KittiReplayConfig(duration_s=1.0))
    assert plan.notes["skipped in the KITTI folder"] == "KittiEquivBiasedImu.txt: 1 rows beyond any IMU's range"
