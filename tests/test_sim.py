"""Simulator physics and invariants: IMU = exact specific force and rate, scans on surfaces, timing, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from eval.sim import FlightConfig, SceneBuilder, StressConfig, plan_flight, simulate_flight
from eval.sim.lidar import sweep_pattern
from eval.sim.raycast import Boxes, Cylinders, FlatGround, MovingBox, Spheres, cast, cast_naive
from eval.sim.trajectory import se3_exp, se3_interpolate, se3_log, so3_exp
from hw.errors import ConfigError
from hw.records import GnssFix, ImuSample, LidarScan, PoseStamped


def _records(cfg):
    return list(simulate_flight(cfg))


def _rk4_integrate(t, acc, gyr, R0, v0, p0, g):
    """Strapdown RK4 with step 2/rate: samples k, k+1, k+2 are the start, middle and end of a step."""

    def f(R, v, a_b, w_b):
        return R @ _hat(w_b), R @ a_b - np.array([0, 0, g]), v

    R, v, p = R0.copy(), v0.copy(), p0.copy()
    for k in range(0, len(t) - 2, 2):
        h = t[k + 2] - t[k]
        a0, a1, a2 = acc[k], acc[k + 1], acc[k + 2]
        w0, w1, w2 = gyr[k], gyr[k + 1], gyr[k + 2]
        k1 = f(R, v, a0, w0)
        k2 = f(R + h / 2 * k1[0], v + h / 2 * k1[1], a1, w1)
        k3 = f(R + h / 2 * k2[0], v + h / 2 * k2[1], a1, w1)
        k4 = f(R + h * k3[0], v + h * k3[1], a2, w2)
        p = p + h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
        v = v + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        R = R + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        u, _, vt = np.linalg.svd(R)
        R = u @ vt
    return R, v, p


def _hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def test_noise_free_imu_integrates_to_the_truth_trajectory():
    """800 Hz noise-free IMU, RK4 over 10 s of flight including 200 deg/s yaw spins: < 1 cm and < 0.01 deg."""
    cfg = FlightConfig(seed=4, duration_s=12.5, imu_rate_hz=800, imu_noise=False, lidar=False, intruder=False,
                       stress=StressConfig(spins=True, spin_start_s=5.0, spin_turns=1.0))
    plan = plan_flight(cfg)
    recs = _records(cfg)
    imu = [r for r in recs if isinstance(r, ImuSample)]
    t = np.array([(r.t_ns - cfg.start_time_ns) * 1e-9 for r in imu])
    sel = (t >= 2.0) & (t <= 12.0 + 1e-9)
    t = t[sel]
    acc = np.array([r.accel_mps2 for r in imu])[sel]
    gyr = np.array([r.gyro_radps for r in imu])[sel]
    st0 = plan.trajectory.state(t[:1])
    R, v, p = _rk4_integrate(t, acc, gyr, st0.R_world_body[0], st0.v_mps[0], st0.p_m[0], cfg.rig.gravity_mps2)
    end = plan.trajectory.state(t[-1:])
    assert np.linalg.norm(end.p_m[0] - st0.p_m[0]) > 10.0  # it really moved
    assert np.linalg.norm(p - end.p_m[0]) < 0.01
    assert np.linalg.norm(v - end.v_mps[0]) < 0.005
    dR = R.T @ end.R_world_body[0]
    assert math.degrees(math.acos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.01
    assert np.max(np.abs(gyr[:, 2])) > math.radians(180)  # the spins were in the integrated window


def test_imu_reads_exactly_gravity_during_the_start_hover():
    cfg = FlightConfig(seed=1, duration_s=2.0, imu_noise=False, lidar=False, intruder=False)
    imu = [r for r in _records(cfg) if isinstance(r, ImuSample)]
    assert len(imu) == 400
    acc = np.array([r.accel_mps2 for r in imu])
    gyr = np.array([r.gyro_radps for r in imu])
    np.testing.assert_allclose(acc, np.tile([0.0, 0.0, cfg.rig.gravity_mps2], (400, 1)), atol=1e-12)
    np.testing.assert_allclose(gyr, 0.0, atol=1e-12)


def test_imu_noise_matches_the_vn200_densities():
    cfg = FlightConfig(seed=2, duration_s=2.0, lidar=False, intruder=False)
    imu = [r for r in _records(cfg) if isinstance(r, ImuSample)]
    acc = np.array([r.accel_mps2 for r in imu])
    gyr = np.array([r.gyro_radps for r in imu])
    n = cfg.rig.imu
    rate = cfg.imu_rate_hz
    # The hover is exactly static, so the readings are bias + white noise; first differences remove the bias.
    np.testing.assert_allclose(np.std(np.diff(acc, axis=0), axis=0) / math.sqrt(2),
                               n.accel_noise_density * math.sqrt(rate), rtol=0.12)
    np.testing.assert_allclose(np.std(np.diff(gyr, axis=0), axis=0) / math.sqrt(2),
                               n.gyro_noise_density * math.sqrt(rate), rtol=0.12)


def test_determinism_per_seed_and_streams_independent_of_the_camera():
    cfg = FlightConfig(seed=7, duration_s=1.0)
    a, b = _records(cfg), _records(cfg)
    assert [type(r) for r in a] == [type(r) for r in b]
    for x, y in zip(a, b, strict=True):
        assert x.t_ns == y.t_ns
        if isinstance(x, LidarScan):
            np.testing.assert_array_equal(x.points_xyz, y.points_xyz)
            np.testing.assert_array_equal(x.intensity, y.intensity)
        elif isinstance(x, ImuSample):
            np.testing.assert_array_equal(x.accel_mps2, y.accel_mps2)
    c = _records(cfg.model_copy(update={"seed": 8}))
    sa = [r for r in a if isinstance(r, LidarScan)][3]
    sc = [r for r in c if isinstance(r, LidarScan)][3]
    assert sa.n_points != sc.n_points or not np.array_equal(sa.points_xyz, sc.points_xyz)
    # Turning the camera on adds frames but changes no other stream.
    cfg_c = cfg.model_copy(update={"camera": True, "duration_s": 0.4})
    d = [r for r in simulate_flight(cfg_c) if type(r).__name__ != "CameraFrame"]
    a = [r for r in a if r.t_ns < cfg.start_time_ns + 400_000_000]
    imu_a = np.array([r.accel_mps2 for r in a if isinstance(r, ImuSample)])
    imu_d = np.array([r.accel_mps2 for r in d if isinstance(r, ImuSample)])
    np.testing.assert_array_equal(imu_a, imu_d)


def test_records_are_time_ordered_and_streams_have_their_rates():
    cfg = FlightConfig(seed=3, duration_s=1.0, camera=True)
    recs = _records(cfg)
    t = np.array([r.t_ns for r in recs])
    assert np.all(np.diff(t) >= 0)
    kinds = {}
    for r in recs:
        key = f"{type(r).__name__}:{getattr(r, 'child_frame', '')}"
        kinds[key] = kinds.get(key, 0) + 1
    assert kinds == {
        "ImuSample:": 200, "PoseStamped:body": 100, "PoseStamped:intruder": 100, "GnssFix:": 5,
        "LidarScan:": 10, "CameraFrame:": 5,
    }
    cam = next(r for r in recs if type(r).__name__ == "CameraFrame")
    assert cam.image.shape == (360, 640, 3)
    assert len(np.unique(cam.image.reshape(-1, 3), axis=0)) > 50  # not a blank frame


def test_scan_points_lie_on_scene_surfaces_with_the_modelled_noise():
    cfg = FlightConfig(seed=5, duration_s=3.0)
    plan = plan_flight(cfg)
    scans = [r for r in simulate_flight(cfg, plan) if isinstance(r, LidarScan)]
    scan = scans[-1]  # 2.9 s: the ownship is accelerating out of the hover
    assert scan.n_points > 10000
    t_pts = (scan.point_t_ns - cfg.start_time_ns) * 1e-9
    T = plan.T_world_lidar(t_pts)
    r_meas = np.linalg.norm(scan.points_xyz, axis=1)
    d = np.einsum("nij,nj->ni", T[:, :3, :3], scan.points_xyz / r_meas[:, None])
    hits = plan.scene.raycast_hits(T[:, :3, 3], d, t_s=t_pts)
    err = r_meas - hits.range_m
    sigma = cfg.rig.lidar.range_noise_m
    assert np.all(np.isfinite(err))
    assert abs(np.mean(err)) < 0.003
    assert 0.85 * sigma < np.std(err) < 1.15 * sigma
    assert np.max(np.abs(err)) < 6 * sigma
    # Dropout share is the model's: about 1 % of the returns that would have been in range.
    assert scan.ring.max() == 15 and scan.ring.min() == 0


def test_scan_timing_spans_one_revolution_and_motion_distortion_is_real():
    from eval.sim.lidar import simulate_sweep

    cfg = FlightConfig(seed=6, duration_s=8.0, lidar_noise=False, intruder=False)
    plan = plan_flight(cfg)
    t_ns = cfg.start_time_ns + 7_000_000_000
    s = simulate_sweep(plan.scene, sweep_pattern(cfg.rig.lidar), cfg.rig.lidar, 7.0, t_ns, plan.T_world_lidar, None)
    off = s.t_offset_ns
    assert np.all(np.diff(off) >= 0)
    assert 0.0995e9 < off[-1] - off[0] <= 0.1e9
    pat = sweep_pattern(cfg.rig.lidar)
    assert pat.t_offset_ns.size == 28800 and pat.t_offset_ns[16] - pat.t_offset_ns[0] == 55556
    # Re-projecting with a single pose (the sweep start) instead of per-firing poses leaves decimetre errors when
    # moving: the distortion is in the data.
    t_pts = (s.point_t_ns - cfg.start_time_ns) * 1e-9
    speed = np.linalg.norm(plan.trajectory.state(t_pts[:1]).v_mps[0])
    assert speed > 2.0
    T_true = plan.T_world_lidar(t_pts)
    T0 = plan.T_world_lidar(t_pts[:1])[0]
    p_true = np.einsum("nij,nj->ni", T_true[:, :3, :3], s.points_xyz) + T_true[:, :3, 3]
    p_rigid = s.points_xyz @ T0[:3, :3].T + T0[:3, 3]
    shift = np.linalg.norm(p_true - p_rigid, axis=1)
    assert np.max(shift) > 0.8 * speed * 0.09
    # And the per-firing poses are what the points were made with: noise-free, they re-cast to zero error.
    r = np.linalg.norm(s.points_xyz, axis=1)
    d = np.einsum("nij,nj->ni", T_true[:, :3, :3], s.points_xyz / r[:, None])
    hit = plan.scene.raycast_hits(T_true[:, :3, 3], d)
    assert np.max(np.abs(hit.range_m - r)) < 1e-6


def test_casting_agrees_with_the_naive_per_ray_reference():
    cfg = FlightConfig(seed=9, duration_s=10.0)
    plan = plan_flight(cfg)
    rng = np.random.default_rng(1)
    n = 400
    o = plan.trajectory.poses(np.array([6.0]))[0][:3, 3] + rng.normal(0, 0.4, (n, 3))
    d = rng.normal(size=(n, 3)) * [1, 1, 0.4]
    ts = np.full(n, 6.0)
    fast = plan.scene.raycast_hits(o, d, ts, 100.0)
    slow = plan.scene.raycast_hits(o, d, ts, 100.0, naive=True)
    np.testing.assert_array_equal(fast.object_id, slow.object_id)
    np.testing.assert_allclose(fast.range_m, slow.range_m)
    assert np.mean(fast.object_id > 0) > 0.2  # the rays did meet buildings, poles, trees


def test_primitives_closed_forms():
    boxes = Boxes(np.array([[10.0, 0.0, 0.0]]), np.array([[1.0, 2.0, 3.0]]), np.array([math.pi / 2]))
    cyl = Cylinders(np.array([[0.0, 10.0]]), np.array([-1.0]), np.array([1.0]), np.array([0.5]))
    sph = Spheres(np.array([[-10.0, 0.0, 0.0]]), np.array([2.0]))
    o = np.zeros((5, 3))
    d = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, 0, -1], [0, 0, 1]], float)
    h = cast(o, d, [(1, boxes), (2, cyl), (3, sph)], FlatGround(-2.0))
    # The box is turned 90 deg: its 2 m half size faces the ray.
    np.testing.assert_allclose(h.range_m, [8.0, 9.5, 8.0, 2.0, np.inf])
    np.testing.assert_array_equal(h.object_id, [1, 2, 3, 0, -1])
    np.testing.assert_allclose(h.normal[:4], [[-1, 0, 0], [0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    n = cast_naive(o, d, [(1, boxes), (2, cyl), (3, sph)], FlatGround(-2.0))
    np.testing.assert_allclose(n.range_m, h.range_m)


def _intruder_scene(p):
    box = MovingBox(np.array([0.175, 0.175, 0.045]), lambda t: (np.tile(np.eye(3), (np.size(t), 1, 1)),
                                                                np.tile(p, (np.size(t), 1))))
    return SceneBuilder().build(None, intruder=box)


@pytest.mark.parametrize(
    ("dist", "elev_deg", "expect_hit"),
    [(2.0, 0.0, True), (5.0, 1.0, True), (40.0, 0.0, False), (40.0, 2.0, False)],
)
def test_intruder_is_seen_at_short_range_and_falls_between_beams_far_away(dist, elev_deg, expect_hit):
    from eval.sim.lidar import simulate_sweep

    model = FlightConfig().rig.lidar
    e = math.radians(elev_deg)
    scene = _intruder_scene(np.array([dist * math.cos(e), 0.0, dist * math.sin(e)]))
    scan = simulate_sweep(scene, sweep_pattern(model), model, 0.0, 0, lambda t: np.tile(np.eye(4), (len(t), 1, 1)),
                          None)
    assert (scan.n_points > 0) == expect_hit
    if expect_hit:
        # 0.35 m span over 0.2 deg steps
        assert scan.n_points >= int(0.3 / (dist * math.radians(0.2)))
        assert np.all(np.abs(np.linalg.norm(scan.points_xyz, axis=1) - dist) < 0.2)


def test_flight_limits_buildings_speed_altitude_yaw_rate():
    cfg = FlightConfig(seed=11, duration_s=120.0, lidar=False)
    plan = plan_flight(cfg)
    t = np.arange(0.0, cfg.duration_s, 0.05)
    st = plan.trajectory.state(t)
    assert not np.any(plan.scene.inside_building(st.p_m, margin_m=1.0))
    speed = np.linalg.norm(st.v_mps, axis=1)
    assert speed.max() <= 8.0 + 1e-9
    assert np.percentile(speed[t > 10], 50) > 2.0
    agl = st.p_m[:, 2] - plan.scene.ground_height(st.p_m[:, :2])
    assert agl.min() >= 5.0 and agl.max() <= 60.0
    yaw_rate = np.degrees(plan.trajectory.yaw_rate(t))
    assert np.abs(yaw_rate).max() <= 90.0
    assert np.abs(yaw_rate).max() > 20.0
    tilt = np.degrees(np.arccos(st.R_world_body[:, 2, 2]))
    assert tilt.max() < 35.0
    # The hover: exactly static for hover_s.
    assert np.all(speed[t <= cfg.hover_s] == 0.0)
    # The intruder never comes closer than its minimum miss distance minus its own size.
    R, p = plan.intruder_pose_fn(t)
    miss = np.linalg.norm(p - st.p_m, axis=1)
    assert miss.min() >= cfg.intruder_cfg.min_miss_m - 1e-6
    assert miss.min() < 10.0  # and it does come close


def test_stress_segments():
    st = StressConfig(spins=True, spin_start_s=4.0, blackout=True, blackout_start_s=1.0, feature_poor=True,
                      feature_poor_start_s=10.0, feature_poor_duration_s=6.0)
    cfg = FlightConfig(seed=12, duration_s=40.0, stress=st, intruder=False)
    plan = plan_flight(cfg)
    t = np.arange(0.0, cfg.duration_s, 0.02)
    yaw_rate = np.degrees(plan.trajectory.yaw_rate(t))
    assert yaw_rate.max() >= 180.0
    assert set(plan.segments) == {"spins", "blackout", "feature_poor"}
    a, b = plan.segments["feature_poor"]
    assert b - a > 5.0
    p = plan.trajectory.position(np.arange(a, b, 0.5))
    # Far from every building while over the field.
    assert not np.any(plan.scene.inside_building(p, margin_m=80.0))
    scans = [r for r in simulate_flight(cfg.model_copy(update={"duration_s": 3.5}), plan)
             if isinstance(r, LidarScan)]
    t_scan = np.array([(s.t_ns - cfg.start_time_ns) * 1e-9 for s in scans])
    assert not np.any((t_scan > 1.0 - 0.1 + 1e-6) & (t_scan < 3.0))
    assert len(scans) == 35 - 20  # the 20 sweeps of [1, 3) s are missing; [0.9, 1.0) and [3.0, 3.1) are there


def test_gnss_is_metre_level_around_the_origin():
    import pymap3d

    cfg = FlightConfig(seed=13, duration_s=20.0, lidar=False, intruder=False)
    plan = plan_flight(cfg)
    fixes = [r for r in simulate_flight(cfg, plan) if isinstance(r, GnssFix)]
    assert len(fixes) == 100
    t = np.array([(f.t_ns - cfg.start_time_ns) * 1e-9 for f in fixes])
    g = cfg.gnss
    enu = np.column_stack(pymap3d.geodetic2enu([f.lat_deg for f in fixes], [f.lon_deg for f in fixes],
                                               [f.alt_m for f in fixes], g.origin_lat_deg, g.origin_lon_deg,
                                               g.origin_alt_m))
    st = plan.trajectory.state(t)
    ant = st.p_m + np.einsum("nij,j->ni", st.R_world_body, np.asarray(cfg.rig.gnss_lever_arm_m))
    err = enu - ant
    assert 0.6 < np.std(err[:, 0]) < 1.5 and 0.9 < np.std(err[:, 2]) < 2.2


def test_truth_poses_match_the_trajectory():
    cfg = FlightConfig(seed=14, duration_s=1.0, lidar=False)
    plan = plan_flight(cfg)
    poses = [r for r in simulate_flight(cfg, plan) if isinstance(r, PoseStamped) and r.child_frame == "body"]
    t = np.array([(r.t_ns - cfg.start_time_ns) * 1e-9 for r in poses])
    np.testing.assert_allclose(np.array([r.T_world_body for r in poses]), plan.trajectory.poses(t), atol=1e-12)
    np.testing.assert_allclose(poses[0].T_world_body, np.eye(4), atol=1e-12)  # world origin = body at t = 0


def test_se3_helpers_round_trip():
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(20, 6))
    xi[:, 3:] *= 0.8
    np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-9)
    R = so3_exp(xi[:, 3:])
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.tile(np.eye(3), (20, 1, 1)), atol=1e-12)
    T = se3_exp(xi[:2])
    mid = se3_interpolate(np.array([0.0, 1.0]), T, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(mid[0], T[0], atol=1e-12)
    np.testing.assert_allclose(mid[2], T[1], atol=1e-9)


def test_bad_config_and_inputs_raise_clear_errors():
    with pytest.raises(ValidationError, match="altitude_range_m must satisfy 5 <= low < high <= 60"):
        FlightConfig(altitude_range_m=(2.0, 30.0))
    with pytest.raises(ValidationError, match="Extra inputs are not permitted"):
        FlightConfig(sped=3)
    from eval.sim.config import IntruderConfig

    with pytest.raises(ValidationError, match="hover_at_lidar_m.0\n  Input should be a finite number"):
        IntruderConfig(hover_at_lidar_m=(float("nan"), 0.0, 0.0))
    with pytest.raises(ValidationError, match="body frame is at the IMU"):
        from hw.rig import Extrinsic
        FlightConfig(rig=FlightConfig().rig.model_copy(update={"body_from_imu": Extrinsic(xyz_m=(0.1, 0, 0))}))
    plan = plan_flight(FlightConfig(seed=1, duration_s=5.0))
    with pytest.raises(ConfigError, match="pass t_s"):
        plan.scene.raycast(np.zeros((1, 3)), np.array([[1.0, 0, 0]]))
    from eval.cli_sim import parse_stress

    assert parse_stress("spins, feature-poor") == {"spins": True, "feature_poor": True}
    with pytest.raises(ConfigError, match="unknown segment 'spin'"):
        parse_stress("spin")


def test_camera_shows_the_intruder_where_it_projects():
    from eval.sim.camera import render

    cfg = FlightConfig(seed=15, duration_s=60.0, camera=True)
    plan = plan_flight(cfg)
    cam = cfg.rig.camera
    t = np.arange(3.0, 59.0, 0.1)
    T_wc = plan.trajectory.poses(t) @ cfg.rig.T_body_cam
    _, p_int = plan.intruder_pose_fn(t)
    p_c = np.einsum("nji,nj->ni", T_wc[:, :3, :3], p_int - T_wc[:, :3, 3])
    u = cam.fx * p_c[:, 0] / p_c[:, 2] + cam.cx
    v = cam.fy * p_c[:, 1] / p_c[:, 2] + cam.cy
    ok = (p_c[:, 2] > 2.0) & (p_c[:, 2] < 12.0) & (u > 40) & (u < cam.width_px - 40) & (v > 40) & (v < cam.height_px - 40)
    # Not hidden behind a tree or pole: a ray from the camera to the intruder's centre hits the intruder.
    d = p_int - T_wc[:, :3, 3]
    _, ids = plan.scene.raycast(T_wc[:, :3, 3], d, t_s=t)
    ok &= ids == plan.scene.intruder_id
    assert np.any(ok), "the intruder never comes into view in this flight"
    k = int(np.nonzero(ok)[0][0])
    frame = render(plan.scene, cam, T_wc[k], float(t[k]), 0)
    img = frame.image.astype(int)
    red = (img[..., 2] > 150) & (img[..., 1] < 40) & (img[..., 0] < 40)
    ys, xs = np.nonzero(red)
    assert red.sum() >= 4
    # The red blob sits where the intruder's centre projects (within its own apparent size).
    assert abs(np.median(xs) - u[k]) < 30 and abs(np.median(ys) - v[k]) < 30


def test_a_shorter_flight_is_exactly_the_start_of_a_longer_one():
    short = _records(FlightConfig(seed=16, duration_s=0.6))
    long = [r for r in _records(FlightConfig(seed=16, duration_s=1.4)) if r.t_ns < short[-1].t_ns + 1]
    assert len(short) == len(long)
    for a, b in zip(short, long, strict=True):
        assert type(a) is type(b) and a.t_ns == b.t_ns
        if isinstance(a, LidarScan):
            np.testing.assert_array_equal(a.points_xyz, b.points_xyz)
        if isinstance(a, PoseStamped):
            np.testing.assert_array_equal(a.T_world_body, b.T_world_body)
        if isinstance(a, ImuSample):
            np.testing.assert_array_equal(a.accel_mps2, b.accel_mps2)
            np.testing.assert_array_equal(a.gyro_radps, b.gyro_radps)
        if isinstance(a, GnssFix):
            assert (a.lat_deg, a.lon_deg, a.alt_m) == (b.lat_deg, b.lon_deg, b.alt_m)


def test_static_hover_with_a_hovering_intruder_sees_it_on_every_sweep():
    """The benchmarks' hover (eval.replay.static_hover_records): with ``intruder_at_lidar_m`` a drone hovers still
    at that LIDAR-frame position, so every repeated sweep (points in the sensor frame) has returns on it; without it
    nothing is there."""
    from eval.replay import static_hover_records

    at = np.array([8.0, 0.0, 8.0 * math.tan(math.radians(3.0))])  # on the +3 deg beam

    def near(recs):
        scans = [r for r in recs if isinstance(r, LidarScan)]
        n = []
        for s in scans:
            d = np.linalg.norm(s.points_xyz - at, axis=1)
            n.append(int(np.sum(d < 0.3)))
        return scans, n

    scans, n = near(static_hover_records(2.5, intruder_at_lidar_m=tuple(at)))
    assert len(scans) >= 24 and min(n) >= 2, n
    _, n0 = near(static_hover_records(1.0))
    assert max(n0) == 0, n0


def test_a_negative_seed_is_refused_in_one_line(tmp_path, monkeypatch, capsys):
    # before: "ValueError: expected non-negative integer" tracebacks from numpy's SeedSequence
    from eval.sim.kitti_replay import KittiReplayConfig
    from tests.test_cli_bad_input import run_saa

    with pytest.raises(ValidationError, match="seed\n  Input should be greater than or equal to 0"):
        FlightConfig(seed=-3)
    with pytest.raises(ValidationError, match="seed\n  Input should be greater than or equal to 0"):
        KittiReplayConfig(seed=-1)
    cfg = tmp_path / "fc.yaml"
    cfg.write_text("seed: -3\n")
    code, _, err = run_saa(monkeypatch, capsys, "sim", "flight", "--out", tmp_path / "o", "--config", cfg)
    assert (code, err.strip()) == (1, f"saa: error: {cfg}: flight config: seed: Input should be greater than or "
                                      "equal to 0")
    for args in (("sim", "flight", "--out", tmp_path / "o", "--duration", "0.5", "--seed", "-1"),
                 ("sim", "kitti-replay", "--kitti", tmp_path, "--out", tmp_path / "o", "--seed", "-1"),
                 ("bench", "sim", "--seed", "-1")):
        code, _, err = run_saa(monkeypatch, capsys, *args)
        assert code == 2 and "Invalid value for '--seed': Input should be greater than or equal to 0" in err, err
    assert not (tmp_path / "o").exists()


def test_kitti_replay_on_a_file_says_it_is_not_a_folder(tmp_path, monkeypatch, capsys):
    # before: "KITTI folder not found: x.bag" for a file that is there
    from tests.test_cli_bad_input import one_error

    bag = tmp_path / "x.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")
    assert one_error(monkeypatch, capsys, "sim", "kitti-replay", "--kitti", bag, "--out", tmp_path / "o") == (
        f"saa: error: {bag}: a file, not a KITTI folder (expected a folder with KittiEquivBiasedImu.txt, the "
        "ground-truth poses and the calibration)"
    )
    assert not (tmp_path / "o").exists()
