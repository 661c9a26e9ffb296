"""saa_guidance: the thesis spline (eqs 4.1-4.2), the path follower's limits, config validation, holding."""

from __future__ import annotations

import numpy as np
import pytest

from hw.errors import ConfigError, RecordError
from saa_guidance.config import GuidanceConfig, VehicleLimits
from saa_guidance.follower import CommandShaper, PathFollower
from saa_guidance.guidance import Guidance, GuidanceError, NavState, Reason
from saa_guidance.spline import CubicSplineTrajectory, hermite_coefficients

S = 1_000_000_000


# ------------------------------------------------------------------------------------------------ spline
def test_hermite_segment_meets_its_four_boundary_conditions_exactly():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p0, v0, p1, v1 = rng.normal(size=(4, 3)) * [[10], [2], [10], [2]]
        T = float(rng.uniform(0.3, 20.0))
        tr = CubicSplineTrajectory.from_boundary(p0, v0, p1, v1, T, t0_s=3.0)
        p_a, v_a, _ = tr.sample(np.array([3.0, 3.0 + T]))
        np.testing.assert_allclose(p_a, [p0, p1], rtol=0, atol=1e-9)
        np.testing.assert_allclose(v_a, [v0, v1], rtol=0, atol=1e-9)
        c = hermite_coefficients(p0, v0, p1, v1, T)  # eq. 4.2 written out, evaluated as the polynomial of eq. 4.1
        np.testing.assert_allclose(c[0] + c[1] * T + c[2] * T**2 + c[3] * T**3, p1, atol=1e-9)
        np.testing.assert_allclose(c[1] + 2 * c[2] * T + 3 * c[3] * T**2, v1, atol=1e-9)


def test_waypoint_trajectory_passes_every_knot_with_continuous_velocity_and_rests_at_the_end():
    W = np.array([[0, 0, 10], [30, 0, 10], [30, 25, 12], [0, 25, 12.0]])
    tr = CubicSplineTrajectory.from_waypoints(W, 2.0, max_segment_m=10.0)
    p, v, _ = tr.sample(tr.knot_times_s)
    np.testing.assert_allclose(p, tr.knots_m, atol=1e-9)
    np.testing.assert_allclose(v, tr.knot_velocities_mps, atol=1e-9)
    for w in W:  # the waypoints themselves are knots
        assert np.min(np.linalg.norm(tr.knots_m - w, axis=1)) < 1e-12
    # velocity continuous across every interior knot (left and right limits agree)
    eps = 1e-7
    _, v_l, _ = tr.sample(tr.knot_times_s[1:-1] - eps)
    _, v_r, _ = tr.sample(tr.knot_times_s[1:-1] + eps)
    np.testing.assert_allclose(v_l, v_r, atol=1e-5)
    np.testing.assert_allclose(tr.sample(tr.t_end_s)[1], 0.0, atol=1e-12)
    np.testing.assert_allclose(tr.sample(tr.t_start_s)[1], 0.0, atol=1e-12)
    # segment times from the average speed (no acceleration stretch requested)
    np.testing.assert_allclose(np.diff(tr.knot_times_s), np.linalg.norm(np.diff(tr.knots_m, axis=0), axis=1) / 2.0)
    # intermediate points on a straight leg keep the curve on the leg
    t = np.linspace(tr.t_start_s, tr.knot_times_s[2], 200)  # up to the last point before the corner
    assert np.max(np.abs(tr.sample(t)[0][:, 1])) < 1e-9


def test_acceleration_stretch_keeps_the_spline_within_the_limit():
    W = np.array([[0, 0, 10], [4, 0, 10], [4, 4, 10.0]])
    loose = CubicSplineTrajectory.from_waypoints(W, 3.0)
    tight = CubicSplineTrajectory.from_waypoints(W, 3.0, max_accel_mps2=1.5)
    t = np.linspace(tight.t_start_s, tight.t_end_s, 2000)
    assert np.max(np.linalg.norm(tight.sample(t)[2], axis=1)) <= 1.5 + 1e-9
    tl = np.linspace(loose.t_start_s, loose.t_end_s, 2000)
    assert np.max(np.linalg.norm(loose.sample(tl)[2], axis=1)) > 1.5


@pytest.mark.parametrize(
    ("waypoints", "speed", "message"),
    [
        (np.zeros((1, 3)), 1.0, "waypoints must be (M>=2, 3), got shape (1, 3)"),
        (np.array([[0, 0, 0], [0, 0, 0.0]]), 1.0, "waypoints 0 and 1 coincide"),
        (np.array([[0, 0, 0], [1, 0, 0.0]]), 0.0, "avg_speed_mps must be > 0, got 0.0"),
        (np.array([[0, 0, 0], [np.nan, 0, 0.0]]), 1.0, "non-finite waypoint"),
    ],
)
def test_bad_waypoints_raise_one_clear_error(waypoints, speed, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        CubicSplineTrajectory.from_waypoints(waypoints, speed)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        # before: segments stretched 60 times by 10 % without error (the 25 s, 50 m mission took 51 min)
        ({"max_accel_mps2": 0.0}, "from_waypoints: max_accel_mps2 must be > 0, got 0.0"),
        ({"max_accel_mps2": -2.0}, "from_waypoints: max_accel_mps2 must be > 0, got -2.0"),
        ({"max_accel_mps2": float("nan")}, "from_waypoints: max_accel_mps2 must be finite, got nan"),
        # before: OverflowError / ValueError from int(); a negative one was ignored (no intermediate points)
        ({"max_segment_m": 0.0}, "from_waypoints: max_segment_m must be > 0, got 0.0"),
        ({"max_segment_m": -5.0}, "from_waypoints: max_segment_m must be > 0, got -5.0"),
        ({"max_segment_m": float("nan")}, "from_waypoints: max_segment_m must be finite, got nan"),
        # before: 'non-finite knot time' (inf), TypeError (str), numpy's 'truth value ... ambiguous' (array)
        ({"avg_speed_mps": float("inf")}, "from_waypoints: avg_speed_mps must be finite, got inf"),
        ({"avg_speed_mps": "2"}, "from_waypoints: avg_speed_mps must be a number > 0, got '2'"),
        ({"avg_speed_mps": np.array([1.0, 2.0])}, "from_waypoints: avg_speed_mps must be a number > 0"),
        # before: numpy's 'cannot reshape array of size 2 into shape (3,)'
        ({"start_velocity_mps": [1.0, 0.0]}, "from_waypoints: start_velocity_mps must have shape (3,), got (2,)"),
        # before: numpy's 'setting an array element with a sequence'
        ({"waypoints_m": [[0, 0, 0], [1, 1]]}, "from_waypoints: waypoints must be (M>=2, 3) metres: setting an array"),
    ],
)
def test_bad_mission_options_raise_one_clear_error(kwargs, message):
    args = {"waypoints_m": [[0, 0, 10], [50, 0, 10]], "avg_speed_mps": 2.0, **kwargs}
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        CubicSplineTrajectory.from_waypoints(**args)


def test_spline_helpers_refuse_a_non_positive_step_and_bad_boundary_shapes():
    tr = _mission()
    with pytest.raises(ConfigError, match="dense: step_s must be > 0, got 0"):  # before: ZeroDivisionError
        tr.dense(0)
    with pytest.raises(ConfigError, match="closest_time: step_s must be > 0, got 0"):  # before: ZeroDivisionError
        tr.closest_time([1.0, 0, 10], 0.0, 10.0, step_s=0)
    with pytest.raises(ConfigError, match="from_boundary: p0, v0, p1, v1 must each be 3 numbers"):
        CubicSplineTrajectory.from_boundary([0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], 1.0)


def test_spline_queries_refuse_non_finite_times_and_a_point_that_is_not_3d():
    tr = _mission()
    nan = float("nan")
    # before: NaN position, velocity and acceleration (inf: inf * 0 = NaN past the end), a jerk of the last segment
    for t in (nan, float("inf"), np.float64(nan)):
        with pytest.raises(ConfigError, match="sample: t_s must be a finite time in s, got "):
            tr.sample(t)
    with pytest.raises(ConfigError, match="sample: t_s must be finite times in s, got 1 non-finite"):
        tr.sample(np.array([0.0, nan, 1.0]))
    with pytest.raises(ConfigError, match="jerk: t_s must be finite times in s"):
        tr.jerk(nan)
    # before: 'cannot convert float NaN to integer', numpy's 'operands could not be broadcast together'
    with pytest.raises(ConfigError, match="closest_time: t_lo_s and t_hi_s must be finite times in s, got nan, 10"):
        tr.closest_time([1.0, 0, 10], nan, 10)
    with pytest.raises(ConfigError, match=r"closest_time: point_m must be 3 coordinates \(m\), got shape \(2,\)"):
        tr.closest_time([1.0, 0], 0.0, 10.0)
    with pytest.raises(ConfigError, match="from_boundary: duration_s must be a number > 0, got 'x'"):  # was ValueError
        CubicSplineTrajectory.from_boundary([0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], "x")
    p, v, a = tr.sample(np.array([0.0, 1.0]))
    assert p.shape == (2, 3) and np.allclose(tr.sample(1.0)[0], p[1]) and tr.jerk(1.0).shape == (3,)
    assert 0.0 <= tr.closest_time([1.0, 0, 10], 0.0, 10.0) <= 10.0


def test_hermite_rejects_non_positive_duration():
    with pytest.raises(ConfigError, match="duration_s must be > 0, got 0"):
        hermite_coefficients(np.zeros(3), np.zeros(3), np.ones(3), np.zeros(3), 0)


# ------------------------------------------------------------------------------------------------ follower
def test_shaper_respects_speed_acceleration_and_jerk_limits_and_settles_without_overshoot():
    lim = VehicleLimits()
    sh = CommandShaper(lim)
    dt = 0.1
    targets = [np.array([4.0, 0, 0])] * 40 + [np.array([-3.0, 3.0, 1.0])] * 40 + [np.array([9.0, 9.0, 5.0])] * 40
    vs = np.array([sh.step(t, dt) for t in targets])
    v = np.vstack([np.zeros(3), vs])
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    assert np.max(np.linalg.norm(a, axis=1)) <= lim.max_accel_mps2 + 1e-9
    assert np.max(np.linalg.norm(j, axis=1)) <= lim.max_jerk_mps3 + 1e-6
    assert np.max(np.linalg.norm(vs, axis=1)) <= lim.max_speed_mps + 0.02  # targets are clipped, no overshoot
    assert np.max(np.abs(vs[:, 2])) <= lim.max_vertical_speed_mps + 0.02
    assert np.max(vs[:40, 0]) <= 4.0 + 0.05  # no real overshoot of a step
    np.testing.assert_allclose(vs[39], [4.0, 0, 0], atol=0.02)
    np.testing.assert_allclose(vs[79], [-3.0, 3.0, 1.0], atol=0.05)


def test_follower_corrects_position_error_and_feeds_forward():
    f = PathFollower(GuidanceConfig().follower, VehicleLimits(), feedforward_lead_s=0.3)
    v = f.target(p_d=[10, 0, 10], v_d=[2, 0, 0], a_d=[1, 0, 0], p=[10, 1, 10])
    np.testing.assert_allclose(v, [2.3, -0.8, 0.0])
    assert np.linalg.norm(f.target([100, 0, 10], [2, 0, 0], [0, 0, 0], [0, 0, 10])) <= 5.0 + 1e-12
    assert f.yaw_rate([0, 2, 0], yaw_rad=0.0) == pytest.approx(0.5)  # turning left, clipped at 0.5 rad/s
    assert f.yaw_rate([0.0, 0.1, 0], yaw_rad=0.0) == 0.0  # too slow to define a heading


def test_closed_loop_following_stays_on_a_curved_mission_within_limits():
    """Guidance + a perfect velocity-tracking vehicle: the path is followed within a few decimetres."""
    W = np.array([[0, 0, 10], [20, 0, 10], [20, 20, 10.0]])
    mission = CubicSplineTrajectory.from_waypoints(W, 2.0, max_accel_mps2=2.0)
    g = Guidance(mission, GuidanceConfig(policy="none"))
    p, dt = W[0].copy(), 0.1
    cmds, errs = [], []
    for k in range(int(mission.t_end_s / dt) + 30):
        out = g.step(k * S // 10, NavState(k * S // 10, p, cmds[-1] if cmds else np.zeros(3)), [], k * S // 10)
        assert out.reason == Reason.FOLLOWING
        cmds.append(out.velocity_enu_mps)
        p = p + out.velocity_enu_mps * dt
        errs.append(np.linalg.norm(p - mission.sample(out.mission_time_s)[0]))
    assert max(errs) < 0.6
    np.testing.assert_allclose(p, W[-1], atol=0.3)


# ------------------------------------------------------------------------------------------------ config
def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="guidance config: foo: Extra inputs are not permitted"):
        GuidanceConfig.from_mapping({"foo": 1})
    with pytest.raises(ConfigError, match="cruise_speed_mps 9.0 exceeds limits.max_speed_mps 5.0"):
        GuidanceConfig.from_mapping({"cruise_speed_mps": 9})
    with pytest.raises(ConfigError, match="need contact_m <= nmac_h_m <= well_clear_h_m"):
        GuidanceConfig.from_mapping({"volumes": {"nmac_h_m": 5.0}})
    with pytest.raises(ConfigError, match="policy"):
        GuidanceConfig.from_mapping({"policy": "magic"})
    c = GuidanceConfig()
    assert (c.volumes.contact_m, c.volumes.nmac_h_m, c.volumes.nmac_v_m) == (1.2, 2.0, 1.0)
    assert (c.volumes.well_clear_h_m, c.volumes.well_clear_v_m, c.latency_s) == (4.0, 2.0, 0.5)
    assert (c.limits.max_accel_mps2, c.limits.max_jerk_mps3, c.rate_hz) == (2.5, 5.0, 10.0)


# ------------------------------------------------------------------------------------------------ holding
def _mission():
    return CubicSplineTrajectory.from_waypoints(np.array([[0, 0, 10], [50, 0, 10.0]]), 2.0)


def _nav(t_ns, valid=True):
    return NavState(t_ns, np.array([0, 0, 10.0]), np.array([1.0, 0, 0]), 0.0, valid)


@pytest.mark.parametrize("policy", ["none", "potential_field", "predictive"])
def test_holding_without_a_valid_fresh_navigation_estimate(policy):
    g = Guidance(_mission(), GuidanceConfig(policy=policy))
    out = g.step(0, None, [], 0)
    assert (out.reason, out.hold_cause) == (Reason.HOLDING, "no navigation estimate")
    np.testing.assert_array_equal(out.velocity_enu_mps, 0.0)
    out = g.step(S // 10, _nav(S // 10, valid=False), [], S // 10)
    assert (out.reason, out.hold_cause) == (Reason.HOLDING, "navigation invalid")
    out = g.step(S, _nav(S // 2), [], S)  # 0.5 s old > 0.3 s nav timeout
    assert (out.reason, out.hold_cause) == (Reason.HOLDING, "navigation stale")
    np.testing.assert_array_equal(out.velocity_enu_mps, 0.0)
    out = g.step(S + S // 10, _nav(S + S // 10), [], S + S // 10)
    assert out.reason == Reason.FOLLOWING and out.velocity_enu_mps[0] > 0
    # a stamp 10 s ahead of the clock (a clock fault) is not fresh: before, it counted as fresh for 10 s
    out = g.step(2 * S, _nav(12 * S), [], 2 * S)
    assert (out.reason, out.hold_cause) == (Reason.HOLDING, "navigation stamped ahead of the clock")
    assert g.step(2 * S + S // 10, _nav(2 * S + S // 20), [], 2 * S + S // 10).reason == Reason.FOLLOWING


@pytest.mark.parametrize("policy", ["potential_field", "predictive"])
def test_avoiding_policies_hold_without_fresh_track_data(policy):
    g = Guidance(_mission(), GuidanceConfig(policy=policy))
    out = g.step(0, _nav(0), None, None)
    assert (out.reason, out.hold_cause) == (Reason.HOLDING, "no track data")
    out = g.step(S, _nav(S), [], S // 3)  # tracker output 0.67 s old > 0.5 s timeout
    assert (out.reason, out.hold_cause) == (Reason.HOLDING, "track data stale")
    np.testing.assert_array_equal(out.velocity_enu_mps, 0.0)
    assert g.step(S + 1, _nav(S + 1), [], S + 1).reason == Reason.FOLLOWING  # empty but fresh: nobody around
    out = g.step(2 * S, _nav(2 * S), [], 12 * S)  # tracker output stamped 10 s ahead: a clock fault
    assert (out.reason, out.hold_cause) == (Reason.HOLDING, "track data stamped ahead of the clock")


def test_unequipped_policy_needs_no_track_data_and_time_must_increase():
    g = Guidance(_mission(), GuidanceConfig(policy="none"))
    assert g.step(0, _nav(0), None, None).reason == Reason.FOLLOWING
    with pytest.raises(GuidanceError, match="time must increase, got t_ns=0 after 0"):
        g.step(0, _nav(0), None, None)


def test_nav_state_checks_its_fields():
    with pytest.raises(RecordError, match=r"NavState.position_m: expected shape \(3,\), got \(2,\)"):
        NavState(0, np.zeros(2), np.zeros(3))
    with pytest.raises(RecordError, match="NavState.velocity_mps: non-finite"):
        NavState(0, np.zeros(3), np.array([np.nan, 0, 0]))
    with pytest.raises(RecordError, match="NavState.t_ns must be integer ns, got float"):
        NavState(0.5, np.zeros(3), np.zeros(3))


def test_nav_state_refuses_a_nan_or_non_numeric_yaw_and_a_non_bool_valid():
    # before: a NaN yaw became a NaN yaw-rate setpoint, and valid="no" (truthy) counted as a valid estimate
    with pytest.raises(RecordError, match="NavState.yaw_rad: non-finite value nan"):
        NavState(0, np.zeros(3), np.zeros(3), float("nan"))
    with pytest.raises(RecordError, match=r"NavState.yaw_rad: expected a number \(rad\) or None, got str"):
        NavState(0, np.zeros(3), np.zeros(3), "0.1")
    with pytest.raises(RecordError, match="NavState.valid: expected a bool, got str"):
        NavState(0, np.zeros(3), np.zeros(3), 0.0, "no")
    assert NavState(0, np.zeros(3), np.zeros(3), np.float32(0.5), np.bool_(False)).valid is False
    assert NavState(0, np.zeros(3), np.zeros(3)).yaw_rad is None


def test_guidance_step_refuses_float_stamps_and_inputs_of_the_wrong_type():
    from saa_nav.states import Health, NavStateEstimate
    from saa_perception.types import TrackEstimate

    g = Guidance(_mission(), GuidanceConfig(policy="predictive"))
    # before: int() truncated a float t_ns, and a NaN tracks_t_ns compared as fresh track data: following, no hold
    with pytest.raises(GuidanceError, match="Guidance.step: t_ns must be integer ns, got float"):
        g.step(0.5, _nav(0), [], 0)
    with pytest.raises(GuidanceError, match="Guidance.step: tracks_t_ns must be integer ns, got float"):
        g.step(0, _nav(0), [], float("nan"))
    # before: AttributeError ('NavStateEstimate' object has no attribute 'valid', 'ndarray' ... 'confirmed')
    est = NavStateEstimate(0, np.eye(4), np.zeros(3), None, Health.OK)
    with pytest.raises(GuidanceError, match="nav must be a saa_guidance.guidance.NavState or None, got NavStateEstimate"):
        g.step(0, est, [], 0)
    track = TrackEstimate(1, 0, np.array([30.0, 0, 10]), np.zeros(3), np.eye(6), status="confirmed")
    with pytest.raises(GuidanceError, match="tracks must be a sequence of TrackEstimate or None, got TrackEstimate"):
        g.step(0, _nav(0), track, 0)
    with pytest.raises(GuidanceError, match=r"tracks\[1\] is a ndarray, not a TrackEstimate"):
        g.step(0, _nav(0), [track, np.zeros(3)], 0)
    # nothing refused changed the guidance: the first good step goes through, numpy ints and a generator too
    assert g.step(np.int64(0), _nav(0), (t for t in [track]), np.int64(0)).reason != Reason.HOLDING
