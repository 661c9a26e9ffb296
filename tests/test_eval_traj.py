"""``saa eval-traj`` end to end: outputs, agreement with evo on the written files, and every bad-input case."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pymap3d
import pytest
from conftest import data_file

from eval.trajectory import Trajectory
from eval.tum import read_tum, write_tum
from hw.bag_writer import BagWriter
from hw.records import GnssFix, ImuSample, LidarScan, PoseStamped

SAA = [sys.executable, "-m", "eval"]


def saa(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*SAA, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=900)


@pytest.fixture(scope="module")
def sim_records():
    from eval.sim import FlightConfig, simulate_flight

    # 20 s with a turn (seed 3): long enough to align in SE(3), short enough for the suite.
    return list(simulate_flight(FlightConfig(seed=3, duration_s=20.0, intruder=False)))


def _write(path: Path, records, keep=lambda r: True, topic_of=None):
    from eval.cli_sim import topic_of as sim_topic

    with BagWriter(path) as bag:
        for r in records:
            if keep(r):
                bag.write((topic_of or sim_topic)(r), r)
    return path


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory, sim_records):
    return _write(tmp_path_factory.mktemp("bags") / "flight.bag", sim_records)


def test_full_evaluation_writes_everything_and_agrees_with_evo(tmp_path, sim_bag):
    out = tmp_path / "ev"
    r = saa("eval-traj", sim_bag, "--out", out)
    assert r.returncode == 0, r.stderr
    for f in ("metrics.json", "fused.tum", "lidar_only.tum", "truth.tum", "config.yaml", "report.md",
              "plots/path_topdown.png", "plots/error_time.png", "plots/altitude.png"):
        assert (out / f).exists(), f
    m = json.loads((out / "metrics.json").read_text())
    for est in ("fused", "lidar_only"):
        assert set(m[est]) >= {"ate_rmse_m", "ate_max_m", "rpe_trans_pct_100m", "rpe_rot_deg_per_m_100m", "kitti_drift_pct"}
        assert m[est]["rpe_trans_pct_100m"] is None  # the path is too short for 100 m segments: null, not a number
    assert m["truth"]["source"] == "poses" and m["truth"]["length_m"] > 20 and m["alignment"] == "se3"
    # The fused estimate follows the truth closely on this clean flight.
    assert m["fused"]["ate_rmse_m"] < 0.5
    assert "Trajectory evaluation" in r.stdout and "report:" in r.stdout

    # evo on the files we wrote gives the same ATE (the files are the contract).
    from evo.core import metrics, sync
    from evo.main_ape import ape
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(out / "truth.tum"))
    est = file_interface.read_tum_trajectory_file(str(out / "fused.tum"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=1e-6)
    assert est.num_poses == m["fused"]["matched_poses"]
    res = ape(ref, est, metrics.PoseRelation.translation_part, align=True)
    for ours, theirs in (("ate_rmse_m", "rmse"), ("ate_max_m", "max"), ("ate_median_m", "median")):
        assert res.stats[theirs] == pytest.approx(m["fused"][ours], rel=1e-6)

    cfg = (out / "config.yaml").read_text()
    assert "nav:" in cfg and "rig:" in cfg
    fused, truth = read_tum(out / "fused.tum"), read_tum(out / "truth.tum")
    assert len(fused) > 150 and len(truth) > len(fused)


def test_recording_without_lidar_says_so(tmp_path, shared_data):
    bag = data_file(shared_data, "ros_bags/husky_imu_gps.bag")
    r = saa("eval-traj", bag, "--out", tmp_path / "ev")
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr
    assert "no LIDAR stream; the localizer needs LIDAR and IMU" in lines[0] and "/fix (gnss)" in lines[0]


def test_husky_wheel_odometry_against_its_gnss(tmp_path, shared_data):
    """The real GNSS-to-ENU and association path: the bag's wheel odometry judged against its NavSatFix."""
    bag = data_file(shared_data, "ros_bags/husky_imu_gps.bag")
    out = tmp_path / "ev"
    r = saa("eval-traj", bag, "--out", out, "--estimate", "/husky_velocity_controller/odom", "--align", "4dof")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["truth"]["source"] == "gps" and m["truth"]["n_fixes"] == 989
    assert m["truth"]["noise_floor_m"] is not None
    # Wheel odometry over 395 s outdoors: metres of error, not millimetres and not kilometres.
    assert 0.3 < m["estimate"]["ate_rmse_m"] < 100.0
    assert m["estimate"]["matched_poses"] > 1000
    assert (out / "truth.tum").exists() and (out / "estimate.tum").exists()


def test_an_external_estimate_is_judged_against_the_truth_that_truth_names(tmp_path, sim_bag, sim_records):
    # --truth auto means truth poses when present, else GNSS (eval-traj --help), for --estimate as for the
    # localizers. Before, --estimate was always judged against GNSS: --truth was ignored, and the bag's own truth
    # given back as the estimate scored the GNSS noise instead of zero.
    truth = [r for r in sim_records if isinstance(r, PoseStamped) and r.child_frame == "body"]
    tum = tmp_path / "truth_as_estimate.tum"
    write_tum(tum, Trajectory.from_poses(np.array([p.t_ns for p in truth]), np.stack([p.T_world_body for p in truth])))

    def judged(*options: str) -> dict:
        out = tmp_path / f"ev{len(list(tmp_path.iterdir()))}"
        r = saa("eval-traj", sim_bag, "--out", out, *options)
        assert r.returncode == 0, r.stderr
        return json.loads((out / "metrics.json").read_text())

    for options in ((), ("--truth", "/truth/body")):
        m = judged("--estimate", tum, *options)
        assert m["truth"]["source"] == "poses" and m["truth"]["stream"] == "/truth/body"
        assert m["estimate"]["ate_rmse_m"] < 1e-3
    m = judged("--estimate", tum, "--truth", "gps")
    assert m["truth"]["source"] == "gps" and m["estimate"]["ate_rmse_m"] > 0.1
    # against GNSS the rig's antenna lever arm (0.2 m up) comes off, as for the localizers (before: never, unless
    # --lever-arm was given)
    assert m["estimate"] == judged("--estimate", tum, "--truth", "gps", "--lever-arm", "0,0,0.2")["estimate"]
    assert m["estimate"] != judged("--estimate", tum, "--truth", "gps", "--lever-arm", "0,0,0")["estimate"]
    # a pose topic as the estimate is never its own truth: auto falls back to GNSS, naming it is refused
    assert judged("--estimate", "/truth/body")["truth"]["source"] == "gps"
    r = saa("eval-traj", sim_bag, "--out", tmp_path / "self", "--estimate", "/truth/body", "--truth", "/truth/body")
    assert r.returncode == 1 and r.stderr.strip() == (
        f"saa: error: {sim_bag}: --truth /truth/body is the estimate itself; choose another truth")


def test_recording_without_imu(tmp_path, sim_records):
    bag = _write(tmp_path / "noimu.bag", sim_records, keep=lambda r: not isinstance(r, ImuSample))
    r = saa("eval-traj", bag, "--out", tmp_path / "ev")
    assert r.returncode == 1 and "no IMU stream; the localizer needs LIDAR and IMU" in r.stderr
    assert "Traceback" not in r.stderr


def test_recording_without_gnss_or_truth(tmp_path, sim_records):
    bag = _write(tmp_path / "bare.bag", sim_records, keep=lambda r: isinstance(r, LidarScan | ImuSample))
    r = saa("eval-traj", bag, "--out", tmp_path / "ev")
    assert r.returncode == 1 and "no GNSS and no truth poses: nothing to evaluate against" in r.stderr


def test_unknown_truth_topic_lists_the_pose_streams(tmp_path, sim_bag):
    r = saa("eval-traj", sim_bag, "--out", tmp_path / "ev", "--truth", "/nope")
    assert r.returncode == 1
    assert f"{sim_bag}: no truth pose stream '/nope' (pose streams: /truth/body)" in r.stderr


def test_too_short_to_align(tmp_path, sim_records):
    t_end = sim_records[0].t_ns + 2_500_000_000  # the hover only: the drone has not moved
    bag = _write(tmp_path / "short.bag", sim_records, keep=lambda r: r.t_ns < t_end)
    r = saa("eval-traj", bag, "--out", tmp_path / "ev")
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert ("too short to align" in r.stderr) or ("degenerate SE(3) alignment" in r.stderr)


def _gnss_bag(path: Path, n=300, outliers=(), dropout=None, seed=0):
    """A bag holding GNSS only, along a known ENU path, and the matching perfect estimate as a TUM file."""
    rng = np.random.default_rng(seed)
    t = 1_000_000_000 + np.arange(n) * 200_000_000
    s = np.arange(n) * 0.2
    p = np.stack([30 * np.sin(s / 15), 20 * np.sin(s / 9), 2 + 0.05 * s], axis=1)
    noisy = p + 0.5 * rng.standard_normal(p.shape)
    for i in outliers:
        noisy[i] += [30.0, -20.0, 5.0]
    keep = np.ones(n, bool)
    if dropout:
        keep[dropout[0] : dropout[1]] = False
    origin = (47.0, 8.0, 400.0)
    lat, lon, alt = pymap3d.enu2geodetic(noisy[:, 0], noisy[:, 1], noisy[:, 2], *origin)
    with BagWriter(path) as bag:
        for i in np.flatnonzero(keep):
            bag.write("/gnss/fix", GnssFix(int(t[i]), float(lat[i]), float(lon[i]), float(alt[i])))
    tum = path.with_suffix(".tum")
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    write_tum(tum, Trajectory(t, p, q))
    return path, tum


def test_gnss_outliers_and_dropouts_are_flagged(tmp_path):
    bag, tum = _gnss_bag(tmp_path / "g.bag", outliers=(50, 120), dropout=(200, 220))
    out = tmp_path / "ev"
    r = saa("eval-traj", bag, "--out", out, "--estimate", tum, "--lever-arm", "0,0,0")
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["truth"]["n_outliers"] == 2
    assert len(m["truth"]["dropouts"]) == 1 and m["truth"]["dropouts"][0]["length_s"] == pytest.approx(4.2)
    # A perfect estimate is only as close to GNSS as the GNSS noise: it is at the floor, not beyond.
    assert m["estimate"]["ate_rmse_m"] == pytest.approx(m["truth"]["noise_floor_m"], rel=0.3)
    # Estimates inside the dropout are not matched against interpolated GNSS.
    assert m["estimate"]["unmatched_poses"] >= 19


def test_4dof_alignment_option(tmp_path):
    bag, tum = _gnss_bag(tmp_path / "g.bag")
    r = saa("eval-traj", bag, "--out", tmp_path / "ev", "--estimate", tum, "--align", "4dof")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["alignment"] == "4dof"
    r = saa("eval-traj", bag, "--out", tmp_path / "ev", "--estimate", tum, "--align", "sim3")
    assert r.returncode == 1 and "--align: expected se3 or 4dof, got 'sim3'" in r.stderr


def test_bad_options_are_one_line(tmp_path, sim_bag):
    r = saa("eval-traj", sim_bag, "--out", tmp_path / "ev", "--lever-arm", "1,2")
    assert r.returncode == 1 and r.stderr.strip() == "saa: error: --lever-arm: expected 3 values X,Y,Z, got 2"
    r = saa("eval-traj", tmp_path / "missing.bag", "--out", tmp_path / "ev")
    assert r.returncode == 1 and "recording not found" in r.stderr
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("nav:\n  smoother:\n    lag_s: -3\n")
    r = saa("eval-traj", sim_bag, "--out", tmp_path / "ev", "--config", cfg)
    assert r.returncode == 1 and "bad.yaml: invalid configuration: nav.smoother.lag_s" in r.stderr


def _run_result(fused_health: dict[str, int]):
    """A RunResult of both modes on a 30 m path with truth poses, without running the localizers."""
    from eval.eval_traj import RunResult
    from hw.records import PoseStamped

    n = 30
    t = 1_000_000_000 + np.arange(n) * 100_000_000
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3], T[:, 1, 3] = np.arange(n) * 1.0, np.sin(np.arange(n) / 5.0)
    run = RunResult(recording="r.bag", truth_poses=[PoseStamped(int(a), b) for a, b in zip(t, T, strict=True)])
    for m, shift in (("fused", 0.05), ("lidar_only", 0.1)):
        T_est = T.copy()
        T_est[:, 2, 3] += shift * np.sin(np.arange(n))
        run.estimates[m] = Trajectory.from_poses(t, T_est, m)
    run.health = {"fused": fused_health, "lidar_only": {"ok": n}}
    run.counts = {"lidar": n, "imu": 3, "gnss": 0}
    return run


def test_a_fused_run_that_never_initialised_is_not_reported_as_fused(tmp_path):
    from eval.eval_traj import EvalOptions, evaluate_run, write_outputs

    # before: "Fused / LIDAR-only ATE RMSE: **0.991**" on KITTI's 10 scans, all inside a gap of its IMU, although
    # every fused pose was LIDAR odometry alone ("initializing")
    metrics, arrays = evaluate_run(_run_result({"initializing": 30}), EvalOptions())
    assert metrics["fused_never_initialized"] is True
    run = _run_result({"initializing": 30})
    write_outputs(tmp_path / "never", metrics, arrays, run, "")
    report = (tmp_path / "never" / "report.md").read_text()
    assert "**The fused localizer never finished its initialisation**: all 30 of its poses are LIDAR" in report
    assert f"Fused / LIDAR-only ATE RMSE: {metrics['fused_over_lidar_only_ate']:.3f} (not a fused result)" in report
    assert "ATE RMSE: **" not in report

    metrics, arrays = evaluate_run(_run_result({"initializing": 5, "ok": 25}), EvalOptions())
    assert "fused_never_initialized" not in metrics
    write_outputs(tmp_path / "fused", metrics, arrays, run, "")
    report = (tmp_path / "fused" / "report.md").read_text()
    assert f"Fused / LIDAR-only ATE RMSE: **{metrics['fused_over_lidar_only_ate']:.3f}**" in report
    assert "never finished" not in report


def test_batch_over_a_folder_in_parallel(tmp_path, sim_bag):
    folder = tmp_path / "recs"
    folder.mkdir()
    shutil.copytree(sim_bag, folder / "a.bag")
    shutil.copytree(sim_bag, folder / "b.bag")
    r = saa("eval-traj", folder, "--out", tmp_path / "ev", "--workers", "2")
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert len(summary) == 2
    # Same input, same pipeline: the same numbers from both processes (up to the summation order of KISS-ICP's
    # multi-threaded reductions, which is not fixed).
    assert summary[0]["fused"]["ate_rmse_m"] == pytest.approx(summary[1]["fused"]["ate_rmse_m"], rel=1e-6)
    assert (tmp_path / "ev" / "a" / "report.md").exists() and (tmp_path / "ev" / "b" / "report.md").exists()


def test_batch_recordings_of_the_same_name_get_their_own_folders(tmp_path):
    # before: both wrote ev/g/, the second over the first (report.md said b/g.bag, a/g.bag's results were gone)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    bag_a, tum = _gnss_bag(tmp_path / "a" / "g.bag", seed=1)
    bag_b, _ = _gnss_bag(tmp_path / "b" / "g.bag", seed=2)
    out = tmp_path / "ev"
    r = saa("eval-traj", bag_a, bag_b, "--out", out, "--estimate", tum, "--workers", "1")
    assert r.returncode == 0, r.stderr
    assert f"{bag_b}: results in {out / 'g-2'}" in " ".join(r.stdout.split())
    summary = json.loads((out / "summary.json").read_text())
    assert [(s["recording"], s["out_dir"]) for s in summary] == [(str(bag_a), "g"), (str(bag_b), "g-2")]
    for s in summary:
        m = json.loads((out / s["out_dir"] / "metrics.json").read_text())
        assert m["recording"] == s["recording"] and m["estimate"]["ate_rmse_m"] == s["estimate"]["ate_rmse_m"]
    assert summary[0]["estimate"]["ate_rmse_m"] != summary[1]["estimate"]["ate_rmse_m"]  # two different results


def test_batch_on_ray_local(tmp_path):
    pytest.importorskip("ray")
    folder = tmp_path / "recs"
    folder.mkdir()
    for i in range(2):
        _gnss_bag(folder / f"g{i}.bag", seed=i)
    tum = folder / "g0.tum"
    r = saa("eval-traj", folder / "g0.bag", folder / "g1.bag", "--out", tmp_path / "ev", "--estimate", tum, "--ray", "local")
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "ev" / "summary.json").read_text())
    assert [Path(s["recording"]).name for s in summary] == ["g0.bag", "g1.bag"]
    assert all(s["truth"]["source"] == "gps" for s in summary)


def test_recording_carries_its_lidar_mounting(tmp_path):
    """A simulated bag states where its LIDAR was (/saa/rig); the evaluation localizes with that, and refuses a
    config that says otherwise rather than silently picking one."""
    from eval.cli_sim import RIG_TOPIC
    from eval.eval_traj import EvalError, _nav_config_for
    from hw import open_recording
    from saa_nav import NavConfig

    T = np.eye(4)
    T[:3, 3] = (-0.81, 0.32, 0.80)  # the KITTI replay's mounting, not the thesis rig's
    path = tmp_path / "rig.bag"
    with BagWriter(path) as bag:
        bag.write_json(RIG_TOPIC, 1_000, {"T_body_lidar": T.tolist()})
        bag.write("/imu/data", ImuSample(2_000, np.array([0, 0, 9.8]), np.zeros(3)))
    with open_recording(path) as rec:
        assert np.allclose(_nav_config_for(rec, NavConfig()).body_from_lidar(), T)
        other = np.eye(4)
        with pytest.raises(EvalError, match="nav.T_body_lidar differs from the recording's own LIDAR mounting"):
            _nav_config_for(rec, NavConfig().with_extrinsics(T_body_lidar=other))
    plain = tmp_path / "plain.bag"
    with BagWriter(plain) as bag:
        bag.write("/imu/data", ImuSample(2_000, np.array([0, 0, 9.8]), np.zeros(3)))
    with open_recording(plain) as rec:
        assert np.allclose(_nav_config_for(rec, NavConfig()).body_from_lidar(), NavConfig().body_from_lidar())


def test_bench_nav_prints_both_modes_their_ratios_and_the_memory_run(sim_bag):
    """``saa bench nav`` on the same scans for both modes, then a short memory run: every figure the issue asks for
    is printed (latency ratio, fused median against 20 ms, ATE ratio, RSS growth and its peak, map trims)."""
    r = saa("bench", "nav", sim_bag, "--memory-minutes", "0.3")  # all 200 scans: the turn makes ATE defined
    assert r.returncode == 0, r.stderr
    out = " ".join(r.stdout.split())  # rich wraps lines at the terminal width
    assert "ratio fused / KISS-ICP-only: median latency" in out
    ate = float(out.split("ATE ")[-1].split(" (target <= 0.6)")[0])
    assert np.isfinite(ate) and ate > 0
    assert "fused median latency" in out and "(target <= 20 ms per VLP-16 scan)" in out
    assert "memory: one continuous simulated flight of 0.3 min" in out
    assert "peak growth" in out and "map trims to the point budget 0 (budget 350000 points)" in out


def test_bench_nav_on_fewer_scans_than_the_fused_start_needs_is_no_traceback(sim_bag):
    # before: --max-scans 5 (the fused localizer's static start window) ended in a ZeroDivisionError traceback from
    # the throughput ratio, the fused side having given no scan state
    r = saa("bench", "nav", sim_bag, "--max-scans", "5", "--memory-minutes", "0")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    out = " ".join(r.stdout.split())
    assert "processing time per scan nan; ATE nan (target <= 0.6)" in out
    assert "warning fused gave no scan state in 5 scans (still initialising: lidar: 5 scans before the static " \
        "window completed); its ratios are nan" in out


def test_bench_nav_ate_says_why_it_is_not_a_number():
    # before: a short straight recording printed "ATE nan" with no reason
    from types import SimpleNamespace

    from eval.cli_nav import _ate_against

    t = np.arange(10, dtype=np.int64) * 100_000_000
    line = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    states = [SimpleNamespace(t_ns=int(ti), position_m=p + 0.01) for ti, p in zip(t, line, strict=True)]
    ate, why = _ate_against(np.array([], dtype=np.int64), np.zeros((0, 3)), states)
    assert np.isnan(ate) and "no body truth" in why
    ate, why = _ate_against(t, line, states)
    assert np.isnan(ate) and "straight line" in why
    ate, why = _ate_against(t + 10_000_000_000, line, states)
    assert np.isnan(ate) and "0 scan states inside the truth's time span" in why
    turn = np.stack([np.arange(10.0), 0.1 * np.arange(10.0) ** 2, np.zeros(10)], axis=1)
    states = [SimpleNamespace(t_ns=int(ti), position_m=p) for ti, p in zip(t, turn, strict=True)]
    ate, why = _ate_against(t, turn, states)
    assert ate < 1e-9 and why == ""
