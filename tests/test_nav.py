"""Unit tests of saa_nav's parts: config, initialisation, preintegration, registration quality, front-end guards."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from hw.errors import ConfigError, SaaError
from hw.records import ImuSample, LidarScan
from hw.rig import RigConfig, transform_from_xyz_rpy
from saa_nav import Localizer, NavConfig, NavError
from saa_nav.config import KissSettings, LidarNoiseConfig
from saa_nav.initialization import analyse_window, rotation_from_gravity
from saa_nav.lidar_odometry import (
    GuidedKissICP,
    PlaneReference,
    RegistrationResult,
    plane_features,
    registration_quality,
    relative_timestamps,
)
from saa_nav.preintegration import make_pim_params, new_pim, propagate_covariance
from saa_nav.smoother import FusionSmoother

G = 9.80665


# ---------------------------------------------------------------------------- config
def test_config_defaults_come_from_the_rig():
    cfg = NavConfig()
    assert cfg.rig.imu == RigConfig().imu
    assert np.array_equal(cfg.body_from_lidar(), RigConfig().T_body_lidar)
    assert cfg.smoother.lag_s == pytest.approx(3.0)
    # rotation is weighed at the lever that makes the two default sigmas equal
    assert cfg.lidar_noise.lever_m * cfg.lidar_noise.sigma_rot_rad == pytest.approx(cfg.lidar_noise.sigma_trans_m)


def test_config_rejects_unknown_and_invalid_fields():
    with pytest.raises(ValidationError):
        NavConfig(lag=3.0)
    with pytest.raises(ConfigError, match="invalid nav config"):
        NavConfig.from_yaml_dict({"smoother": {"lag_s": -1.0}})
    with pytest.raises(ValidationError, match="min_range_m"):
        KissSettings(min_range_m=5.0, max_range_m=2.0)


def test_with_extrinsics_sets_and_checks_the_matrix():
    T = transform_from_xyz_rpy([0.8, -0.3, 0.8], [0.01, -0.02, 0.03])
    cfg = NavConfig().with_extrinsics(T_body_lidar=T)
    assert np.allclose(cfg.body_from_lidar(), T)
    bad = T.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(ConfigError, match=r"NavConfig\.T_body_lidar: rotation block is not a proper rotation"):
        NavConfig().with_extrinsics(T_body_lidar=bad)


def test_localizer_rejects_bad_mode_and_non_records():
    with pytest.raises(NavError, match="mode must be one of fused, lidar_only, got 'kiss'"):
        Localizer(NavConfig(), mode="kiss")
    loc = Localizer(NavConfig(), mode="lidar_only")
    with pytest.raises(NavError, match="Localizer.process: not a record: str"):
        loc.process("scan")
    assert issubclass(NavError, SaaError)


def _box_scan(t_ns: int, n: int = 4000, seed: int = 0) -> LidarScan:
    """Points on the walls of a 20 x 16 x 8 m box around the sensor (equal spacing in time)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    lo, hi = np.array([-10.0, -8.0, -3.0]), np.array([12.0, 8.0, 5.0])
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, hi / d, lo / d)
    r = np.min(np.where(t > 0, t, np.inf), axis=1)
    pts = d * r[:, None]
    off = np.linspace(0, 99_000_000, n).astype(np.int64)
    return LidarScan(t_ns, pts, off, np.zeros(n, np.float32), np.zeros(n, np.uint16))


def test_fused_mode_without_imu_raises_one_clear_error():
    loc = Localizer(NavConfig(), mode="fused")
    with pytest.raises(NavError, match=r"3 LIDAR scans .* and no IMU sample: the fused mode needs the IMU"):
        for k in range(3):
            loc.process(_box_scan(k * 100_000_000))


# ---------------------------------------------------------------------------- initialisation
@pytest.mark.parametrize("roll,pitch", [(0.0, 0.0), (0.2, -0.1), (-0.4, 0.3)])
def test_rotation_from_gravity_recovers_roll_and_pitch(roll, pitch):
    R = transform_from_xyz_rpy([0, 0, 0], [roll, pitch, 0.0])[:3, :3]
    f_body = R.T @ np.array([0.0, 0.0, G])
    R_est = rotation_from_gravity(f_body)
    assert np.allclose(R_est, R, atol=1e-12)
    assert np.allclose(R_est @ f_body, [0.0, 0.0, G], atol=1e-9)


def test_static_window_detection():
    cfg = NavConfig().init
    t = np.arange(0, 200) * 5_000_000
    rng = np.random.default_rng(1)
    acc = np.array([0.0, 0.0, G]) + rng.normal(0, 0.01, (200, 3))
    gyr = np.array([0.003, -0.002, 0.001]) + rng.normal(0, 0.001, (200, 3))
    win = analyse_window(t, acc, gyr, cfg)
    assert win.is_static and win.duration_s == pytest.approx(0.995)
    assert np.allclose(win.gyro_mean_radps, [0.003, -0.002, 0.001], atol=5e-4)
    spinning = gyr + np.array([0.0, 0.0, 0.5])  # a steady turn is not a bias
    assert not analyse_window(t, acc, spinning, cfg).is_static
    shaking = acc + rng.normal(0, 0.5, (200, 3))
    assert not analyse_window(t, shaking, gyr, cfg).is_static
    assert not analyse_window(t[:50], acc[:50], gyr[:50], cfg).is_static  # too short


# ---------------------------------------------------------------------------- preintegration
def test_stationary_imu_integrates_to_zero_motion_with_growing_covariance():
    import gtsam

    cfg = NavConfig()
    params = make_pim_params(cfg)
    pim = new_pim(params, np.zeros(3), np.zeros(3))
    state = gtsam.NavState(gtsam.Rot3(), np.zeros(3), np.zeros(3))
    bias = gtsam.imuBias.ConstantBias()
    cov0 = np.diag([1e-6] * 3 + [1e-4] * 3 + [1e-4] * 3)
    stds = []
    for _ in range(100):
        pim.integrateMeasurement(np.array([0.0, 0.0, cfg.rig.gravity_mps2]), np.zeros(3), 0.01)
        stds.append(np.sqrt(np.diag(propagate_covariance(cov0, np.eye(3), pim))[3]))
    pred = pim.predict(state, bias)
    assert np.allclose(pred.position(), 0.0, atol=1e-9)
    assert np.allclose(pred.velocity(), 0.0, atol=1e-9)
    assert np.all(np.diff(stds) > 0)  # position uncertainty grows while only the IMU is used
    assert stds[-1] > 1e-2  # 0.01 m at t=0 plus 1 s of velocity uncertainty 0.01 m/s


def test_propagated_covariance_matches_monte_carlo_of_initial_velocity_error():
    """dp_j = dt * dv_i: a velocity error of sigma maps to a position error of sigma * dt (no IMU noise)."""
    cfg = NavConfig()
    pim = new_pim(make_pim_params(cfg), np.zeros(3), np.zeros(3))
    for _ in range(50):
        pim.integrateMeasurement(np.array([0.0, 0.0, G]), np.zeros(3), 0.01)
    cov0 = np.zeros((9, 9))
    cov0[6:9, 6:9] = np.eye(3) * 0.2**2
    cov = propagate_covariance(cov0, np.eye(3), pim)
    assert np.sqrt(cov[3, 3]) == pytest.approx(0.2 * 0.5, rel=1e-2)


# ---------------------------------------------------------------------------- registration quality
def _plane_points(normal, offset, n, rng, span=15.0):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-span, span, (n, 2))
    return normal * offset + uv[:, :1] * a + uv[:, 1:] * b


def test_plane_features_recover_the_plane_normal():
    rng = np.random.default_rng(0)
    n = np.array([0.3, -0.2, 0.93])
    n /= np.linalg.norm(n)
    f = plane_features(_plane_points(n, 2.0, 20000, rng), 2.0)
    assert f.size > 50
    assert np.all(np.abs(np.abs(f.normals @ n) - 1.0) < 1e-6)


def test_corridor_is_degenerate_along_its_axis_and_box_is_not():
    rng = np.random.default_rng(2)
    noise = LidarNoiseConfig()
    T_bl = np.eye(4)
    corridor = np.concatenate(
        [
            _plane_points([0, 1, 0], 3.0, 6000, rng),
            _plane_points([0, 1, 0], -3.0, 6000, rng),
            _plane_points([0, 0, 1], -2.0, 6000, rng),
        ]
    )
    corridor = corridor[np.abs(corridor[:, 1]) <= 3.0 + 1e-9]
    ref = plane_features(corridor, noise.feature_voxel_m)
    q = registration_quality(corridor[::3], np.eye(4), T_bl, ref, noise)
    assert q.covariance is not None and q.residual_rms_m < 0.02  # patches where two planes meet are not exact
    assert q.n_degenerate >= 1
    # the least constrained direction is translation along x (the corridor axis)
    v = q.eigenvectors[:, 0]
    assert abs(v[3]) > 0.95
    assert np.sqrt(q.covariance[3, 3]) > 10.0 and np.sqrt(q.covariance[4, 4]) < 0.1
    box = np.concatenate(
        [corridor, _plane_points([1, 0, 0], 8.0, 3000, rng), _plane_points([1, 0, 0], -9.0, 3000, rng)]
    )
    ref_b = plane_features(box, noise.feature_voxel_m)
    qb = registration_quality(box[::3], np.eye(4), T_bl, ref_b, noise)
    assert qb.n_degenerate == 0
    assert np.all(np.sqrt(np.diag(qb.covariance))[3:] < 0.2)


def _beam_lines(normal_axis: int, offset: float, rng, beam_step_m: float = 3.0, step_m: float = 0.49):
    """A far facade as a VLP-16 sees it: horizontal beam lines ``beam_step_m`` apart, a point every ``step_m``
    along them (0.4 deg azimuth, the 20 Hz mode, at 70 m), with 2 cm range noise."""
    z = np.arange(-12.0, 12.0 + 1e-9, beam_step_m)
    u = np.arange(-40.0, 40.0, step_m)
    pts = np.zeros((z.size * u.size, 3))
    other = 1 - normal_axis if normal_axis < 2 else 0
    pts[:, normal_axis] = offset
    pts[:, other] = np.tile(u, z.size)
    pts[:, 2] = np.repeat(z, u.size)
    return pts + rng.normal(0.0, 0.02, pts.shape)


def test_far_facades_are_matched_at_a_coarser_feature_voxel():
    """Beam lines 3 m apart with 4 points per 2 m: no 2 m voxel yields a plane, so without the coarser levels the
    scan gives no LIDAR factor at all; a 4-8 m voxel spans two lines and finds the facades (which observe x and y,
    not z: the coarse levels require two-dimensional support, so no beam line is taken for a horizontal plane)."""
    rng = np.random.default_rng(5)
    noise = LidarNoiseConfig()
    pts = np.concatenate([_beam_lines(0, 70.0, rng), _beam_lines(1, -60.0, rng), _beam_lines(0, -80.0, rng)])
    src = pts + rng.normal(0.0, 0.02, pts.shape)
    fine = registration_quality(src, np.eye(4), np.eye(4), plane_features(pts, noise.feature_voxel_m), noise)
    assert fine.covariance is None and fine.n_matches < noise.min_matches
    assert registration_quality(src, np.eye(4), np.eye(4), PlaneReference(pts, 2.0, 1), noise).covariance is None
    ref = PlaneReference(pts, noise.feature_voxel_m, noise.feature_levels)
    q = registration_quality(src, np.eye(4), np.eye(4), ref, noise)
    assert q.covariance is not None and q.n_matches >= noise.min_matches
    sd = np.sqrt(np.diag(q.covariance))[3:]
    assert sd[0] < 0.2 and sd[1] < 0.2 and sd[2] > 10.0
    # without the two-dimensional support test the coarse level takes beam lines for horizontal planes
    spurious = plane_features(pts, 2.0 * noise.feature_voxel_m)
    assert np.count_nonzero(np.abs(spurious.normals[:, 2]) > 0.9) >= 5
    assert not np.any(np.abs(ref.features(1).normals[:, 2]) > 0.9)


@pytest.mark.parametrize("factorization", ["QR", "CHOLESKY"])
def test_loose_restart_prior_beside_the_bias_walk_is_solvable(factorization):
    """A re-initialisation's 0.15 m pose prior next to one scan's bias random walk (information ~1e11): Cholesky
    squares that condition number and reports an indeterminate system on this well-posed graph; QR (the default)
    solves it. This is the graph every restart started with in a feature-poor area, so every restart failed."""
    cfg = NavConfig()
    pim = new_pim(make_pim_params(cfg), np.zeros(3), np.zeros(3))
    for _ in range(20):
        pim.integrateMeasurement(np.array([0.0, 0.0, G]), np.zeros(3), 0.005)
    import gtsam

    v0 = np.array([5.0, 0.0, 0.0])
    pred = pim.predict(gtsam.NavState(gtsam.Rot3(), np.zeros(3), v0), gtsam.imuBias.ConstantBias())
    sm = FusionSmoother(cfg.smoother.model_copy(update={"factorization": factorization}))
    sm.initialize(0, np.eye(4), v0, np.zeros(3), np.zeros(3), np.array([0.0157] * 3 + [0.15] * 3), 0.5, 0.0196, 0.0024)
    if factorization == "CHOLESKY":
        with pytest.raises(RuntimeError, match="Indeterminant|Indeterminate"):
            sm.add_state(100_000_000, pim, pred)
        return
    assert cfg.smoother.factorization == "QR"
    sm.add_state(100_000_000, pim, pred)
    st = sm.state()
    assert np.allclose(st.v_world_mps, v0, atol=1e-6)
    assert np.allclose(st.T_world_body[:3, 3], v0 * 0.1, atol=1e-6)


def test_residual_inflates_the_covariance():
    rng = np.random.default_rng(3)
    noise = LidarNoiseConfig()
    pts = np.concatenate(
        [_plane_points(n, o, 4000, rng) for n, o in (([1, 0, 0], 8), ([0, 1, 0], 6), ([0, 0, 1], -2), ([1, 1, 0], -7))]
    )
    ref = plane_features(pts, noise.feature_voxel_m)
    clean = registration_quality(pts[::2], np.eye(4), np.eye(4), ref, noise)
    noisy_pts = pts[::2] + rng.normal(0, 0.2, pts[::2].shape)
    noisy = registration_quality(noisy_pts, np.eye(4), np.eye(4), ref, noise)
    assert noisy.residual_rms_m > 0.1 > clean.residual_rms_m
    assert np.trace(noisy.covariance) > 1.5 * np.trace(clean.covariance)


# ---------------------------------------------------------------------------- front-end guards
def test_relative_timestamps_disable_deskew_for_equal_times():
    assert relative_timestamps(np.zeros(10, np.int64), True).size == 0
    assert relative_timestamps(np.arange(10, dtype=np.int64), False).size == 0
    ts = relative_timestamps(np.array([0, 50_000_000, 100_000_000]), True)
    assert np.allclose(ts, [0.0, 0.05, 0.1])


def test_guided_icp_survives_equal_timestamps_and_nan_points():
    """All-equal point times with deskew on abort the process inside KISS-ICP; the wrapper must not pass them."""
    scan = _box_scan(0)
    icp = GuidedKissICP(KissSettings(voxel_size_m=0.5))
    pts = np.array(scan.points_xyz)
    pts[::50] = np.nan
    ts = np.zeros(pts.shape[0])  # all equal: must not reach Sophus
    r0 = icp.register(pts, ts, np.eye(4), np.eye(4))
    icp.integrate(r0, np.eye(4))
    T_true = transform_from_xyz_rpy([0.3, -0.2, 0.05], [0.0, 0.0, 0.03])
    moved = (np.array(scan.points_xyz) - T_true[:3, 3]) @ T_true[:3, :3]  # the sensor moved by T_true
    r1 = icp.register(
        moved,
        relative_timestamps(scan.t_offset_ns, True),
        T_true @ transform_from_xyz_rpy([0.1, 0.1, 0], [0, 0, 0.01]),
        np.eye(4),
    )
    assert np.linalg.norm(r1.T_world_lidar[:3, 3] - T_true[:3, 3]) < 0.05
    with pytest.raises(NavError, match="3 timestamps for"):
        icp.register(moved, np.array([0.0, 0.1, 0.2]), np.eye(4), np.eye(4))


_NAN_MOTION_SCRIPT = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_nav import _box_scan
from saa_nav import NavError
from saa_nav.config import KissSettings
from saa_nav.lidar_odometry import GuidedKissICP, relative_timestamps
scan = _box_scan(0)
icp = GuidedKissICP(KissSettings(voxel_size_m=0.5))
ts = relative_timestamps(scan.t_offset_ns, True)
icp.integrate(icp.register(scan.points_xyz, ts, np.eye(4), np.eye(4)), np.eye(4))
for guess, motion in ((np.eye(4), np.full((4, 4), np.nan)), (np.full((4, 4), np.inf), np.eye(4))):
    try:
        icp.register(scan.points_xyz, ts, guess, motion)
    except NavError as err:
        print(err)
"""


def test_a_non_finite_guess_or_scan_motion_is_a_nav_error_not_an_abort():
    # An IMU prediction that overflowed (finite samples of 1e300 m/s^2 or 1e150 rad/s) reached Sophus inside KISS-ICP,
    # which aborted the interpreter ("SO3: R is not orthogonal", exit 134): run in a child so that cannot take pytest.
    import subprocess
    import sys
    from pathlib import Path

    code = _NAN_MOTION_SCRIPT.format(tests=str(Path(__file__).parent))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert len(lines) == 2 and all(
        line.startswith("GuidedKissICP.register: the pose guess or the scan motion is not finite") for line in lines)


def test_confident_guess_registers_a_sparser_source_to_the_same_pose():
    """A confident IMU guess uses the sparser source and looser convergence (speed); the pose must not move."""
    scan = _box_scan(0)
    settings = KissSettings(voxel_size_m=0.5)
    T_true = transform_from_xyz_rpy([0.3, -0.2, 0.05], [0.0, 0.0, 0.03])
    moved = (np.array(scan.points_xyz) - T_true[:3, 3]) @ T_true[:3, :3]
    guess = T_true @ transform_from_xyz_rpy([0.04, -0.03, 0.01], [0, 0, 0.004])  # a few cm off, like an IMU guess
    poses, sizes = [], []
    for confident in (False, True):
        icp = GuidedKissICP(settings)
        r0 = icp.register(np.array(scan.points_xyz), np.zeros(0), np.eye(4), np.eye(4))
        icp.integrate(r0, np.eye(4))
        r1 = icp.register(moved, np.zeros(0), guess, np.eye(4), threshold_m=0.3, confident=confident)
        poses.append(r1.T_world_lidar)
        sizes.append(r1.source_lidar.shape[0])
    assert sizes[1] < 0.6 * sizes[0]  # 3x instead of 1.5x the map voxel
    for T in poses:
        assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.01
    assert np.linalg.norm(poses[1][:3, 3] - poses[0][:3, 3]) < 0.005


def test_imu_sample_out_of_order_and_duplicates_are_counted():
    loc = Localizer(NavConfig(), mode="fused")
    acc, gyr = np.array([0.0, 0.0, G]), np.zeros(3)
    for t in (0, 5_000_000, 5_000_000, 3_000_000, 10_000_000):
        loc.process(ImuSample(t, acc, gyr))
    assert loc.skipped[("imu", "duplicate stamps")] == 1
    assert loc.skipped[("imu", "out-of-order stamps")] == 1


# ---------------------------------------------------------------------------- health
def test_persistent_edge_of_gate_agreement_degrades_the_health():
    """Each scan passes the gate, yet the 2 s mean distance is far above a consistent filter's (6 dof: 6; the
    simulated city flight: 1.0): one of the sensors is wrong, and the flag must say so instead of 'ok'."""
    from saa_nav.config import HealthConfig
    from saa_nav.health import HealthMonitor
    from saa_nav.states import Health

    cfg = HealthConfig()
    mon = HealthMonitor(cfg)
    t = 0
    mon.imu(t, 0.005)
    mon.reset(t)
    for _ in range(cfg.consistency_scans):
        t += 100_000_000
        mon.imu(t, 0.005)
        mon.lidar_accepted(t, False, 2.0)
    assert mon.assess(t) == Health.OK
    for k in range(cfg.consistency_scans):
        t += 100_000_000
        mon.imu(t, 0.005)
        mon.lidar_accepted(t, False, 20.0)  # below the 40 gate every time
        if k < cfg.consistency_scans // 3:
            assert mon.assess(t) == Health.OK  # a few high values are noise, not a verdict
    assert mon.inconsistent and mon.assess(t) == Health.DEGRADED
    mon.reset(t)  # a re-initialisation starts the window again
    assert not mon.inconsistent and mon.assess(t) == Health.OK


def test_fused_map_is_held_to_its_point_budget_nearest_points_kept():
    """A drifting estimate lays the same facade into new voxels scan after scan; KISS-ICP's distance bound does not
    stop that (the drift stays inside max_range), the point budget does: the map never holds more than the budget
    plus one scan, and a trim keeps the points nearest to the sensor."""
    budget = 6000
    front = GuidedKissICP(KissSettings(map_max_points=budget))
    rng = np.random.default_rng(2)
    facade = np.c_[rng.uniform(-30, 30, 3000), np.full(3000, 12.0), rng.uniform(0, 20, 3000)]
    sizes = []
    for k in range(40):
        T = np.eye(4)
        T[0, 3] = 0.7 * k  # along-track drift: the facade lands 0.7 m further each scan
        reg = RegistrationResult(T, T, facade, facade, facade.shape[0])
        front.integrate(reg, T, update_threshold=False)
        sizes.append(front.local_map.point_cloud().shape[0])
    assert front.map_trims >= 2
    assert max(sizes) <= budget + facade.shape[0]
    pts = front.local_map.point_cloud()
    # the kept part is the near one: nothing left of the first scans' far end (x < -25 m + 0 drift)
    assert np.min(pts[:, 0]) > -30.0 + 0.7 * 5
    unbounded = GuidedKissICP(KissSettings(map_max_points=None))
    for k in range(40):
        T = np.eye(4)
        T[0, 3] = 0.7 * k
        unbounded.integrate(RegistrationResult(T, T, facade, facade, facade.shape[0]), T, update_threshold=False)
    assert unbounded.local_map.point_cloud().shape[0] > 2 * budget and unbounded.map_trims == 0


def test_localization_result_refuses_an_unknown_kind_instead_of_giving_the_imu_states():
    from saa_nav import Health, LocalizationResult, NavStateEstimate

    def state(t_ns, x, kind):
        T = np.eye(4)
        T[0, 3] = x
        return NavStateEstimate(t_ns, T, np.zeros(3), None, Health.OK, kind)

    res = LocalizationResult("fused", scan_states=[state(1, 1.0, "scan")], imu_states=[state(2, 2.0, "imu")],
                             keyframe_states=[state(3, 3.0, "keyframe")])
    # before: every kind but "scan" read imu_states, so "keyframe" (or a typo) gave the IMU-rate states
    assert res.positions_m("keyframe")[:, 0].tolist() == [3.0] and res.times_ns("keyframe").tolist() == [3]
    assert res.positions_m("imu")[:, 0].tolist() == [2.0] and res.times_ns().tolist() == [1]
    with pytest.raises(ValueError, match="LocalizationResult: kind must be one of scan, imu, keyframe, got 'imus'"):
        res.positions_m("imus")
    with pytest.raises(ValueError, match="kind must be one of scan, imu, keyframe, got 'Scan'"):
        res.times_ns("Scan")


def test_a_config_of_the_wrong_type_is_refused_naming_the_section_to_pass():
    # before: AttributeError ('SaaConfig' object has no attribute 'body_from_lidar' / 'follower' / 'kind'), and
    # Guidance(mission, {}) flew the defaults
    from eval.config import SaaConfig
    from saa_guidance.guidance import Guidance, GuidanceError
    from saa_guidance.spline import CubicSplineTrajectory
    from saa_perception.detection import IntruderDetector
    from saa_perception.tracking import build_tracker

    root = SaaConfig()
    with pytest.raises(ConfigError, match=r"Localizer: config: expected a NavConfig or None, got SaaConfig \(a whole "
                                          r"configuration tree\? pass its .nav\)"):
        Localizer(root)
    mission = CubicSplineTrajectory.from_waypoints([[0, 0, 10], [10, 0, 10]], 2.0)
    with pytest.raises(ConfigError, match=r"Guidance: cfg: expected a GuidanceConfig or None, got SaaConfig .* .guidance"):
        Guidance(mission, root)
    with pytest.raises(ConfigError, match="Guidance: cfg: expected a GuidanceConfig or None, got dict"):
        Guidance(mission, {})
    with pytest.raises(GuidanceError, match="Guidance: mission must be a CubicSplineTrajectory .* got list"):
        Guidance([[0, 0, 10], [10, 0, 10]])
    with pytest.raises(ConfigError, match=r"build_tracker: config: expected a TrackerConfig or None, got SaaConfig .* "
                                          r"pass its .tracker"):
        build_tracker(root)
    with pytest.raises(ConfigError, match="IntruderDetector: config: expected a PerceptionConfig or None, got dict"):
        IntruderDetector({"detection": {}})
    # the sections themselves, and None, work as before
    assert Localizer(root.nav).cfg is root.nav and Guidance(mission, None).cfg == root.guidance
    assert build_tracker(root.tracker) is not None and IntruderDetector(root.perception).config is root.perception
