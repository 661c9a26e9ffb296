"""VLP-16 detection model: geometry invariants, noise statistics, clutter, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from saa_perception.detection_model import (
    CameraModelConfig,
    DetectionModel,
    DetectionModelConfig,
    DetectionModelError,
    Slab,
    TargetSpec,
)


@pytest.fixture(scope="module")
def model() -> DetectionModel:
    return DetectionModel(DetectionModelConfig(mc_samples=3000))


def test_pd_falls_with_range_and_size(model):
    ranges = [1.5, 3.0, 5.0, 8.0, 12.0]
    table = model.pd_table(ranges)
    for name, pds in table.items():
        assert all(a >= b - 0.03 for a, b in zip(pds, pds[1:], strict=False)), (name, pds)
    assert table["phantom4"][0] == pytest.approx(1.0)
    # bigger silhouette, more often seen; Tello, the smallest, least often
    for i in range(1, len(ranges)):
        assert table["phantom4"][i] >= table["mavic"][i] - 0.02 >= table["tello"][i] - 0.04


def test_pd_zero_outside_the_sensor_range(model):
    assert model.pd(0.5, "phantom4") == 0.0  # below the VLP-16's 1 m minimum
    assert model.pd(150.0, "phantom4") == 0.0


def test_expected_returns_scale_as_inverse_square_of_range(model):
    # both the beam count crossing the target and the azimuth samples per beam fall as 1/r
    n4, n8 = model.expected_points(4.0, "phantom4"), model.expected_points(8.0, "phantom4")
    assert n4 / n8 == pytest.approx(4.0, rel=0.25)


def test_target_taller_than_two_beam_gaps_is_always_seen():
    r = 6.0
    gap = r * math.tan(math.radians(2.0))
    big = TargetSpec(name="wall", span_m=1.0, slabs=(Slab(height_m=2.2 * gap, width_m=1.0, fill=1.0),))
    m = DetectionModel(DetectionModelConfig(min_points=1, attitude_jitter_deg=0.0, mc_samples=2000))
    # elevations near the FOV edge leave part of the target outside the beams: stay 2 deg inside
    assert m.pd(r, big) >= 0.93


def test_simulated_noise_matches_the_configured_sigma():
    m = DetectionModel(DetectionModelConfig(noise_sigma_m=0.2, clutter_rate=0.0))
    n = 3000
    t = (np.arange(n) * 100_000_000).astype(np.int64)
    truth = np.c_[np.linspace(0, 30, n), np.full(n, 3.0), np.full(n, 1.0)]
    own = np.zeros((n, 3))
    scans = m.simulate(truth, t, own, np.random.default_rng(3), pd_override=1.0)
    assert all(len(s) == 1 for s in scans)
    err = np.array([s[0].position_world_m for s in scans]) - truth
    assert np.abs(err.mean(axis=0)).max() < 0.02
    assert err.std(axis=0) == pytest.approx([0.2, 0.2, 0.2], rel=0.08)
    assert all(s[0].t_ns == int(t[k]) for k, s in enumerate(scans))


def test_range_dependent_covariance_is_oriented_along_the_bearing(model):
    spec = model.target("phantom4")
    exact = DetectionModel(DetectionModelConfig(ownship_pos_sigma_m=0.0, ownship_att_sigma_rad=0.0))
    cov = exact.position_cov(np.array([[5.0, 0.0, 0.0], [0.0, 5.0, 0.0]]), np.array([20, 20]), spec)
    # along the line of sight the depth spread dominates; across it only the 0.2 deg azimuth step
    assert cov[0, 0, 0] > 2 * cov[0, 1, 1]
    assert cov[1, 1, 1] > 2 * cov[1, 0, 0]
    assert cov[0, 0, 0] == pytest.approx(cov[1, 1, 1])
    near = model.position_cov(np.array([[5.0, 0.0, 0.0]]), np.array([20]), spec)
    far = model.position_cov(np.array([[20.0, 0.0, 0.0]]), np.array([20]), spec)
    assert far[0, 1, 1] > 4 * (near[0, 1, 1] - 0.05**2)  # the attitude error times range grows


def test_clutter_rate_is_poisson():
    m = DetectionModel(DetectionModelConfig(clutter_rate=0.5))
    n = 4000
    t = (np.arange(n) * 100_000_000).astype(np.int64)
    scans = m.simulate(np.full((n, 3), 5.0), t, np.zeros((n, 3)), np.random.default_rng(1), pd_override=0.0)
    counts = np.array([len(s) for s in scans])
    assert counts.mean() == pytest.approx(0.5, abs=0.05)
    assert all(d.source == "clutter-sim" for s in scans for d in s)
    r = np.array([np.linalg.norm(d.position_body_m[:2]) for s in scans for d in s])
    assert r.max() <= m.config.clutter_radius_m + 1e-9


def test_geometric_detection_needs_a_beam_crossing():
    m = DetectionModel(DetectionModelConfig(attitude_jitter_deg=0.0, clutter_rate=0.0))
    n = 50
    t = (np.arange(n) * 100_000_000).astype(np.int64)
    # 5 m ahead at the sensor's height: the +/-1 deg beams pass 8.7 cm above and below the centre of a 0.196 m
    # tall Phantom 4 -> always seen; a 0.041 m Tello there falls between them -> never seen
    truth = np.tile([5.0, 0.0, 0.0], (n, 1))
    own = np.zeros((n, 3))
    assert all(len(s) == 1 for s in m.simulate(truth, t, own, np.random.default_rng(0), target="phantom4"))
    assert all(len(s) == 0 for s in m.simulate(truth, t, own, np.random.default_rng(0), target="tello"))


def test_camera_confirms_in_view_at_its_rates_and_leaves_the_lidar_draws_alone():
    cam = CameraModelConfig(p_confirm_true=0.7, p_confirm_false=0.25)
    n = 3000
    t = (np.arange(n) * 100_000_000).astype(np.int64)
    own = np.zeros((n, 3))
    ang = np.radians(np.linspace(-180.0, 180.0, n, endpoint=False))
    truth = np.c_[6.0 * np.cos(ang), 6.0 * np.sin(ang), np.zeros(n)]  # all round the ownship, at its height
    yaw = np.full(n, math.radians(30.0))  # looking 30 deg left of east
    base = DetectionModelConfig(clutter_rate=0.5)
    plain = DetectionModel(base).simulate(truth, t, own, np.random.default_rng(3), pd_override=1.0)
    with_cam = DetectionModel(base.model_copy(update={"camera": cam})).simulate(
        truth, t, own, np.random.default_rng(3), pd_override=1.0, ownship_yaw_rad=yaw,
        camera_rng=np.random.default_rng(9),
    )
    # the same LIDAR detections, only the camera flag differs
    assert [[(d.t_ns, d.source, tuple(d.position_world_m)) for d in s] for s in plain] == [
        [(d.t_ns, d.source, tuple(d.position_world_m)) for d in s] for s in with_cam
    ]
    assert not any(d.camera_confirmed for s in plain for d in s)

    def rates(source):
        inside, outside = [], []
        for k, s in enumerate(with_cam):
            for d in s:
                if d.source != source:
                    continue
                rel = truth[k] - own[k] if source == "lidar-sim" else d.position_body_m
                az = (math.atan2(rel[1], rel[0]) - yaw[k] + math.pi) % (2 * math.pi) - math.pi
                el = math.atan2(rel[2], math.hypot(rel[0], rel[1]))
                seen = abs(az) <= math.radians(cam.half_hfov_deg) and abs(el) <= math.radians(cam.half_vfov_deg)
                (inside if seen else outside).append(d.camera_confirmed)
        return np.mean(inside), len(inside), outside

    r_true, n_true, out_true = rates("lidar-sim")
    r_false, n_false, out_false = rates("clutter-sim")
    assert n_true == pytest.approx(n * 70 / 360, rel=0.02)  # +-35 deg of the 360
    assert r_true == pytest.approx(0.7, abs=0.04) and not any(out_true)
    assert n_false > 100 and r_false == pytest.approx(0.25, abs=0.1) and not any(out_false)


def test_camera_needs_enough_pixels_and_a_heading():
    cam = CameraModelConfig(p_confirm_true=1.0, min_span_px=20.0)  # 0.35 m spans 20 px at 16 m (f = 914 px)
    m = DetectionModel(DetectionModelConfig(clutter_rate=0.0, camera=cam))
    t = np.array([0, 100_000_000], dtype=np.int64)
    truth = np.array([[10.0, 0.0, 0.0], [25.0, 0.0, 0.0]])
    out = m.simulate(truth, t, np.zeros((2, 3)), np.random.default_rng(0), pd_override=1.0,
                     ownship_yaw_rad=np.zeros(2))
    assert [d.camera_confirmed for s in out for d in s] == [True, False]
    with pytest.raises(DetectionModelError, match="the camera model needs ownship_yaw_rad"):
        m.simulate(truth, t, np.zeros((2, 3)), np.random.default_rng(0))
    with pytest.raises(DetectionModelError, match="ownship_yaw_rad must be 2 finite headings"):
        m.simulate(truth, t, np.zeros((2, 3)), np.random.default_rng(0), ownship_yaw_rad=np.array([0.0, np.nan]))


def test_bad_input_messages(model):
    t = np.array([0, 100, 50], dtype=np.int64)
    p = np.zeros((3, 3))
    with pytest.raises(DetectionModelError, match=r"t_ns not strictly increasing at index 2 \(100 -> 50\)"):
        model.simulate(p + 5, t, p, np.random.default_rng(0))
    bad = p + 5
    bad[1, 2] = np.nan
    with pytest.raises(DetectionModelError, match="truth_positions_world has a non-finite position at index 1"):
        model.simulate(bad, np.array([0, 1, 2]), p, np.random.default_rng(0))
    with pytest.raises(DetectionModelError, match=r"must have shape \(T, 3\)"):
        model.simulate(np.zeros((3, 2)), np.array([0, 1, 2]), p, np.random.default_rng(0))
    with pytest.raises(DetectionModelError, match="unknown target 'cessna'"):
        model.pd(3.0, "cessna")
    with pytest.raises(DetectionModelError, match="range_m must be a positive finite number"):
        model.pd(float("nan"), "phantom4")


def test_consistent_range_orders_the_targets(model):
    # the thesis's ordering (Phantom 4 further than Mavic further than Tello); the distances themselves are the
    # model's own (see the module docstring: it does not reproduce the thesis's 6.5 m / 4.2 m)
    r = {t: model.consistent_range_m(t, 0.9, step_m=0.2) for t in ("phantom4", "mavic", "tello")}
    assert r["phantom4"] >= r["mavic"] >= r["tello"] >= 1.0
    assert model.pd(r["phantom4"], "phantom4") >= 0.9 > model.pd(r["phantom4"] + 0.4, "phantom4")
