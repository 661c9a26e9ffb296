"""The localizer end to end on small exact synthetic flights (see test_nav_synth): accuracy against the KISS-ICP
baseline on the same input, static initialisation, IMU-rate output, GNSS independence, LIDAR blackout, fast spins,
damaged IMU streams and the controlled re-initialisation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_nav_synth import FlightSpec, make_flight, truth_T, umeyama_ate

from hw.records import GnssFix, ImuSample, LidarScan
from saa_nav import Health, Localizer, NavConfig

# The synthetic world frame starts at the body pose at t = 0: R = I, p = (0, 0, 1); the localizer's world is the
# body at initialisation (gravity-aligned, yaw 0), i.e. the same axes shifted by p0 while hovering still.
P0 = np.array([0.0, 0.0, 1.0])


def _errors(res, spec, kind="scan"):
    ts = res.times_ns(kind)
    P = res.positions_m(kind)
    return ts, P, np.linalg.norm(P - (truth_T(ts, spec)[:, :3, 3] - P0), axis=1)


def _ate(res, spec, kind="scan"):
    ts = res.times_ns(kind)
    return umeyama_ate(res.positions_m(kind), truth_T(ts, spec)[:, :3, 3])


@pytest.fixture(scope="module")
def basic():
    spec = FlightSpec(duration_s=6.5, seed=1)
    recs = make_flight(spec)
    fused = Localizer(NavConfig(), "fused").run(recs)
    lidar = Localizer(NavConfig(), "lidar_only").run(recs)
    return spec, recs, fused, lidar


def test_fused_beats_kiss_icp_alone_on_the_same_input(basic):
    spec, _, fused, lidar = basic
    ate_f, ate_l = _ate(fused, spec), _ate(lidar, spec)
    assert ate_f < 0.15
    assert ate_f <= 0.6 * ate_l, (ate_f, ate_l)
    assert fused.reinitializations == 0
    health = [s.health for s in fused.scan_states]
    assert all(h in (Health.OK, Health.DEGRADED) for h in health)  # degraded: a scan with a degenerate direction
    assert health.count(Health.OK) >= 0.9 * len(health)


def test_static_start_gives_gravity_aligned_world_and_gyro_bias(basic):
    spec, _, fused, _ = basic
    first = fused.scan_states[0]
    # a static start: no scan is used before the static window is complete
    assert first.t_ns * 1e-9 >= NavConfig().init.static_window_s
    # roll/pitch from gravity are off by the unobservable accelerometer bias (0.02 m/s^2 / g = 0.12 deg here)
    tilt = np.linalg.norm(np.asarray(spec.accel_bias_mps2)[:2]) / 9.80665
    assert np.allclose(first.T_world_body[:3, :3], np.eye(3), atol=tilt + math.radians(0.05))
    assert np.allclose(first.position_m, 0.0, atol=1e-6)
    assert np.allclose(first.gyro_bias_radps, spec.gyro_bias_radps, atol=3e-4)
    _, _, err = _errors(fused, spec)
    assert np.max(err) < 0.25  # no alignment needed: world = body at start, ENU-level


def test_scan_states_are_at_scan_ends_and_imu_states_at_imu_rate(basic):
    spec, recs, fused, _ = basic
    ends = {r.t_end_ns for r in recs if type(r).__name__ == "LidarScan"}
    assert {s.t_ns for s in fused.scan_states} <= ends
    ti = fused.times_ns("imu")
    assert np.all(np.diff(ti) > 0)
    rate = (len(ti) - 1) / ((ti[-1] - ti[0]) * 1e-9)
    assert rate == pytest.approx(spec.imu_rate_hz, rel=0.02)
    cov = fused.imu_states[len(ti) // 2].covariance
    assert cov.shape == (9, 9) and np.all(np.linalg.eigvalsh(cov) > 0)
    assert _ate(fused, spec, "imu") < 0.15


_GNSS_SCRIPT = """
import sys
import numpy as np
from test_nav_synth import FlightSpec, make_flight
from hw.records import GnssFix
from saa_nav import Localizer, NavConfig
from saa_nav.config import KissSettings
cfg = NavConfig(kiss=KissSettings(max_num_threads=1))
recs = make_flight(FlightSpec(duration_s=4.0, seed=5))
assert sum(isinstance(r, GnssFix) for r in recs) >= 10
a = Localizer(cfg, "fused").run(recs)
b = Localizer(cfg, "fused").run([r for r in recs if not isinstance(r, GnssFix)])
assert len(a.scan_states) == len(b.scan_states) > 20 and len(a.imu_states) == len(b.imu_states) > 400
for x, y in zip(a.scan_states + a.imu_states + a.keyframe_states, b.scan_states + b.imu_states + b.keyframe_states):
    assert x.t_ns == y.t_ns and x.health == y.health
    assert np.array_equal(x.T_world_body, y.T_world_body) and np.array_equal(x.v_world_mps, y.v_world_mps)
    assert np.array_equal(x.covariance, y.covariance)
print("identical", len(a.scan_states), len(a.imu_states))
"""


def test_gnss_never_enters_the_estimate():
    """Bit-identical estimates with and without the GNSS records.

    Run in a fresh process with one TBB thread: KISS-ICP's multi-threaded reduction sums in a varying order, so
    two runs on identical input differ in the last bits, and TBB's thread count is fixed once per process.
    """
    import subprocess
    import sys
    from pathlib import Path

    here = Path(__file__).resolve().parent
    out = subprocess.run(
        [sys.executable, "-c", _GNSS_SCRIPT],
        cwd=here,
        capture_output=True,
        text=True,
        timeout=300,
        env={"PYTHONPATH": f"{here}:{here.parent}", "PATH": "/usr/bin:/bin"},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("identical")


def test_gnss_records_are_ignored_by_process():
    loc = Localizer(NavConfig(), "fused")
    assert loc.process(GnssFix(1, 48.0, 9.0, 300.0)) == []
    assert not loc.skipped  # not even counted: nothing about GNSS reaches the localizer's state


def test_lidar_blackout_is_bridged_by_the_imu_and_reacquired_without_jump():
    spec = FlightSpec(duration_s=7.0, seed=2, blackout=(3.5, 5.5))
    res = Localizer(NavConfig(), "fused").run(make_flight(spec))
    assert res.reinitializations == 0
    a, b = spec.blackout
    during = [s for s in res.imu_states if (a + 0.4) * 1e9 < s.t_ns < b * 1e9]
    std = np.array([s.position_std_m.max() for s in during])
    assert std[-1] > 1.5 * std[0]  # covariance grows while only the IMU carries the estimate
    assert np.all(np.diff(std) > -1e-9)
    health = {s.health for s in during}
    assert Health.STALE in health and Health.OK not in health
    assert len(res.keyframe_states) >= 3  # IMU-only smoother states during the outage
    # Re-acquisition: the first scan after the blackout is accepted (registered from the IMU prediction, not gated
    # out, no re-initialisation) and corrects the IMU drift, which stayed small (VN200 grade: < 0.35 m in 2 s).
    after = next(s for s in res.scan_states if s.t_ns > b * 1e9)
    before = [s for s in res.imu_states if s.t_ns < after.t_ns][-1]
    dt = (after.t_ns - before.t_ns) * 1e-9
    correction = np.linalg.norm(after.position_m - before.position_m - before.v_world_mps * dt)
    assert correction < 0.35
    assert res.skipped.get("lidar: scans gated out (disagree with IMU)", 0) == 0
    ts, _, err = _errors(res, spec, "imu")
    assert np.max(err) < 0.35
    assert np.max(err[ts > after.t_ns + 500_000_000]) < 0.2  # back to the pre-blackout accuracy (unaligned)
    assert after.health in (Health.OK, Health.DEGRADED)


def test_fast_yaw_spin_is_survived():
    spec = FlightSpec(duration_s=6.0, seed=3, spin_start_s=2.5, spin_rate_radps=math.radians(240.0))
    recs = make_flight(spec)
    gz = max(abs(r.gyro_radps[2]) for r in recs if isinstance(r, ImuSample))
    assert gz > math.radians(230.0)
    res = Localizer(NavConfig(), "fused").run(recs)
    assert res.reinitializations == 0
    _, _, err = _errors(res, spec)
    assert np.max(err) < 0.3
    assert _ate(res, spec) < 0.15


def test_damaged_imu_stream_duplicates_out_of_order_and_gap(basic):
    spec, recs, fused, _ = basic
    damaged = []
    imu_seen = 0
    for r in recs:
        if isinstance(r, ImuSample):
            imu_seen += 1
            if 3.0e9 <= r.t_ns < 3.04e9:  # a 40 ms gap
                continue
            if imu_seen % 97 == 0:
                damaged.append(r)  # duplicate
            if imu_seen % 113 == 0 and damaged and isinstance(damaged[-1], ImuSample):
                damaged.insert(len(damaged) - 1, r)  # swap with the previous IMU sample: out of order
                continue
        damaged.append(r)
    loc = Localizer(NavConfig(), "fused")
    res = loc.run(damaged)
    assert res.skipped.get("imu: duplicate stamps", 0) >= 5
    assert res.skipped.get("imu: out-of-order stamps", 0) >= 3
    assert res.reinitializations == 0
    _, _, err = _errors(res, spec)
    assert np.max(err) < 0.25
    assert _ate(res, spec) < 1.5 * _ate(fused, spec) + 0.02


def test_a_scan_with_no_point_inside_the_range_limits_is_skipped_not_fatal(basic):
    # A covered window or a sensor that returns only from the airframe: every point inside kiss.min_range_m. Before,
    # the fused mode raised NavError('no points left after range filtering') and the run ended; lidar_only went on.
    spec, recs, fused, _ = basic
    scans = [r for r in recs if isinstance(r, LidarScan)]
    bad = scans[len(scans) // 2]
    near = LidarScan(bad.t_ns, bad.points_xyz * (0.5 / np.linalg.norm(bad.points_xyz, axis=1))[:, None],
                     bad.t_offset_ns, bad.intensity, bad.ring)
    res = Localizer(NavConfig(), "fused").run([near if r is bad else r for r in recs])
    assert res.skipped["lidar: scans with no point inside the range limits"] == 1
    assert len(res.scan_states) == len(fused.scan_states) - 1 and res.reinitializations == 0
    _, _, err = _errors(res, spec)
    assert np.max(err) < 0.25


def test_divergence_triggers_a_reinitialisation_that_keeps_the_world_frame():
    spec = FlightSpec(duration_s=8.0, seed=4)
    recs = []
    for r in make_flight(spec):
        if isinstance(r, ImuSample) and 3.5e9 <= r.t_ns < 4.5e9:
            r = ImuSample(r.t_ns, r.accel_mps2 + np.array([8.0, 0.0, 0.0]), r.gyro_radps)  # an accelerometer fault
        recs.append(r)
    res = Localizer(NavConfig(), "fused").run(recs)
    assert res.reinitializations >= 1
    assert any(s.health is Health.DIVERGED for s in res.scan_states)
    ts, _, err = _errors(res, spec)
    late = ts > 5.5e9
    assert late.any()
    # Back on the truth in the ORIGINAL world frame: a restart at the origin would be metres off.
    assert np.max(err[late]) < 0.25
    assert res.scan_states[-1].health is Health.OK


def test_imu_that_stops_is_not_bridged_forever(basic):
    """After the IMU dies the scans go on as LIDAR-only odometry in the same world frame (no held-sample fiction)."""
    spec, recs, _, _ = basic
    cut = [r for r in recs if not (isinstance(r, ImuSample) and r.t_ns > 4.0e9)]
    res = Localizer(NavConfig(), "fused").run(cut)
    assert res.skipped["lidar: scans without IMU (LIDAR-only odometry)"] >= 15
    assert res.skipped.get("imu: scans bridged without IMU", 0) <= 5  # only within imu_stale_s of the last sample
    late = [s for s in res.scan_states if s.t_ns > 4.6e9]
    assert late and all(s.health is Health.INITIALIZING for s in late)
    ts, _, err = _errors(res, spec)
    assert np.max(err[ts > 4.6e9]) < 0.3


def _tilt_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Angle between the estimated and the true body 'up' axes in the world (roll/pitch error, yaw ignored)."""
    a, b = R_est.T @ np.array([0.0, 0.0, 1.0]), R_true.T @ np.array([0.0, 0.0, 1.0])
    return math.degrees(math.acos(min(1.0, float(a @ b))))


def test_in_motion_start_levels_the_world_from_lidar_and_imu():
    """An in-motion start whose only early IMU sample is stale and tilted (KITTI 00's first OXTS row: one sample,
    10 deg of apparent pitch, then a gap) must not build its map tilted: gravity is re-estimated from the LIDAR
    odometry and the IMU over the first second and the world (poses, map) rotated level."""
    spec = FlightSpec(duration_s=5.0, static_s=0.0, seed=4)
    recs = make_flight(spec, with_gnss=False, with_truth=False)
    stale = ImuSample(0, np.array([1.70, 0.17, 9.66]), np.zeros(3))
    recs = [stale] + [r for r in recs if not (isinstance(r, ImuSample) and r.t_ns < 600_000_000)]

    def first_running(cfg):
        loc = Localizer(cfg, "fused")
        for r in recs:
            for s in loc.process(r):
                if s.kind == "scan" and s.health in (Health.OK, Health.DEGRADED):
                    R_true = truth_T(np.array([s.t_ns]), spec)[0, :3, :3]
                    return loc, _tilt_deg(s.T_world_body[:3, :3], R_true)
        raise AssertionError("never started")

    loc, tilt = first_running(NavConfig())
    assert loc.levelling["applied"] and loc.levelling["steps"] == NavConfig().init.gravity_scans
    assert abs(loc.levelling["gravity_mps2"] - 9.80665) < 0.2
    assert loc.levelling["tilt_deg"] > 5.0  # the provisional world was that far off ...
    assert tilt < 1.0, tilt  # ... and the levelled one is within a degree of the truth
    cfg_off = NavConfig().model_copy(update={"init": NavConfig().init.model_copy(update={"gravity_scans": 0})})
    loc_off, tilt_off = first_running(cfg_off)
    assert loc_off.levelling is None and tilt_off > 5.0  # without the levelling the stale sample's tilt stays
