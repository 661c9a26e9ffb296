"""The localizer on the 10 real KITTI 00 HDL-64E scans (the first second of the drive) against the ground truth.

Data fact this test pins down: the shared ``KittiEquivBiasedImu.txt`` has one sample at 46534.478 s and then
nothing until 46536.398 s, so the real IMU does not cover these ten scans (46534.95-46535.95 s). The fused mode
must notice that and run its LIDAR-only odometry (re-initialisation path) instead of integrating a held sample
over a 1.9 s hole; it still has to follow the truth.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import data_file
from test_nav_synth import umeyama_ate

from hw.records import ImuSample, LidarScan, PoseStamped
from saa_nav import Localizer, NavConfig


@pytest.fixture(scope="module")
def kitti_first_second(shared_data):
    from hw.kitti import KittiRecording

    folder = data_file(shared_data, "kitti00/velodyne_first10").parent
    rec = KittiRecording(folder, kinds=["lidar", "imu", "truth"])
    recs = []
    for r in rec:
        recs.append(r)
        if isinstance(r, ImuSample) and r.t_ns > 46536.5e9:
            break
    cfg = NavConfig().with_extrinsics(T_body_lidar=rec.T_body_lidar)
    return recs, cfg


def _against_truth(recs, res):
    truth = [r for r in recs if isinstance(r, PoseStamped)]
    tt = np.array([r.t_ns for r in truth])
    tp = np.array([r.position_m for r in truth])
    ts = res.times_ns()
    ref = np.stack([np.interp(ts, tt, tp[:, i]) for i in range(3)], axis=1)
    return res.positions_m(), ref


@pytest.mark.parametrize("mode", ["fused", "lidar_only"])
def test_kitti_first_ten_scans_follow_the_ground_truth(kitti_first_second, mode):
    recs, cfg = kitti_first_second
    assert sum(isinstance(r, LidarScan) for r in recs) == 10
    res = Localizer(cfg, mode).run(recs)
    P, ref = _against_truth(recs, res)
    assert len(P) == 10
    ate = umeyama_ate(P, ref)
    assert ate < 0.4, ate  # measured 0.25 m for both modes over the 7.7 m of the first second
    travelled, truth_travelled = np.linalg.norm(P[-1] - P[0]), np.linalg.norm(ref[-1] - ref[0])
    assert truth_travelled > 7.0
    assert abs(travelled - truth_travelled) < 0.12 * truth_travelled
    if mode == "fused":
        assert res.skipped["lidar: scans without IMU (LIDAR-only odometry)"] == 10
        assert res.skipped["imu: outages (not integrated)"] == 1


def test_run_records_the_localizers_effective_config(shared_data, tmp_path):
    """A KITTI folder brings its own LIDAR mounting and IMU model: the run says which configuration the localizers
    really used (nav_effective.yaml), not only the one given (the thesis rig's 0.15 m LIDAR mast)."""
    import yaml

    from eval.eval_traj import evaluate_run, run_localizers, write_outputs
    from hw.kitti import KittiRecording

    folder = data_file(shared_data, "kitti00/velodyne_first10").parent
    run = run_localizers(folder, NavConfig(), modes=("lidar_only",))
    rec = KittiRecording(folder, kinds=["imu"])
    np.testing.assert_allclose(np.asarray(run.nav_config.T_body_lidar), rec.T_body_lidar, atol=1e-12)
    assert run.nav_config.rig.imu == rec.imu_noise
    from eval.eval_traj import EvalOptions, load_truth_poses

    run.truth_poses = load_truth_poses(folder, "kitti")
    metrics, arrays = evaluate_run(run, EvalOptions(truth="kitti"))
    write_outputs(tmp_path, metrics, arrays, run, "nav: {}\n")
    eff = yaml.safe_load((tmp_path / "nav_effective.yaml").read_text())["nav"]
    np.testing.assert_allclose(eff["T_body_lidar"], rec.T_body_lidar, atol=1e-12)
    assert eff["rig"]["imu"]["accel_bias_random_walk"] == rec.imu_noise.accel_bias_random_walk
