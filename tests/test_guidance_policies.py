"""The avoidance policies on hand-built intruder tracks: potential field, the predictive probe and search, and the
predictive state machine (avoid, then return on a re-planned spline without a jump)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from saa_guidance.config import GuidanceConfig, PotentialFieldConfig
from saa_guidance.guidance import Guidance, NavState, Reason
from saa_guidance.potential_field import repulsion_velocity
from saa_guidance.predictive import choose_velocity, ownship_positions, probe_margins, track_path
from saa_guidance.spline import CubicSplineTrajectory
from saa_perception.types import PredictedState, TrackEstimate

S = 1_000_000_000


def _track(p, v, t_ns=0, sigma_p=0.1, sigma_v=0.1, horizons=(0.5, 1.0, 2.0, 3.0), status="confirmed"):
    p, v = np.asarray(p, float), np.asarray(v, float)
    cov = np.diag([sigma_p**2] * 3 + [sigma_v**2] * 3)
    preds = tuple(
        PredictedState(h, p + h * v, np.eye(3) * (sigma_p**2 + (h * sigma_v) ** 2), v) for h in horizons
    )
    return TrackEstimate(1, t_ns, p, v, cov, predictions=preds, status=status, t_last_detection_ns=t_ns)


# ------------------------------------------------------------------------------------------------ potential field
def test_potential_field_is_inverse_square_away_from_the_intruder_inside_its_threshold():
    cfg = PotentialFieldConfig(threshold_m=8.0, gain_m3ps=12.0)
    own = np.array([0.0, 0, 10])
    v, on = repulsion_velocity(own, [_track([4.0, 0, 10], [0, 0, 0])], 0, cfg)
    assert on
    np.testing.assert_allclose(v, [-12.0 / 16.0, 0, 0])
    v2, _ = repulsion_velocity(own, [_track([2.0, 0, 10], [0, 0, 0])], 0, cfg)
    assert np.linalg.norm(v2) == pytest.approx(4 * np.linalg.norm(v))  # half the distance, four times the push
    v3, on3 = repulsion_velocity(own, [_track([9.0, 0, 10], [0, 0, 0])], 0, cfg)
    assert not on3 and np.all(v3 == 0)
    # the track is carried to "now" at its velocity: 1 s later an intruder at 9 m closing at 5 m/s is at 4 m
    v4, on4 = repulsion_velocity(own, [_track([9.0, 0, 10], [-5.0, 0, 0])], S, cfg)
    assert on4
    np.testing.assert_allclose(v4, v)


# ------------------------------------------------------------------------------------------------ predictive
def test_vectorised_track_path_matches_the_record_interpolation():
    tr = _track([3, 4, 10], [1, -2, 0.5], sigma_v=0.3)
    dts = np.array([0.0, 0.2, 0.5, 0.9, 1.7, 2.5, 3.0, 4.2])
    mu, cov = track_path(tr, dts)
    for k, dt in enumerate(dts):
        p, c = tr.predict_position(float(dt))
        np.testing.assert_allclose(mu[k], p, atol=1e-12)
        np.testing.assert_allclose(cov[k], c, atol=1e-12)


def test_ownship_probe_keeps_the_velocity_until_the_command_acts_then_accelerates_at_the_limit():
    taus = np.arange(0, 6.01, 0.1)
    own = ownship_positions([0, 0, 10], [2, 0, 0], np.array([[0.0, 2.0, 0.0]]), taus, commit_s=0.5, accel_mps2=2.0)
    np.testing.assert_allclose(own[0, taus <= 0.5, 0], 2 * taus[taus <= 0.5], atol=1e-12)
    np.testing.assert_allclose(own[0, taus <= 0.5, 1], 0, atol=1e-12)
    v = np.diff(own[0], axis=0) / 0.1
    np.testing.assert_allclose(v[-5:], [[0.0, 2.0, 0.0]] * 5, atol=1e-9)  # |dv| = 2.83 m/s reached at 1.91 s
    assert np.max(np.linalg.norm(np.diff(v, axis=0) / 0.1, axis=1)) <= 2.0 + 1e-6


def test_head_on_conflict_is_detected_and_the_chosen_velocity_keeps_well_clear():
    cfg = GuidanceConfig()
    own, v = np.array([0.0, 0, 10]), np.array([1.0, 0, 0])
    intruder = _track([12.0, 0.0, 10.0], [-0.5, 0, 0])
    ch = choose_velocity(0, own, v, v, v, [intruder], cfg.latency_s, cfg.limits, cfg.volumes, cfg.predictive)
    assert ch.nominal_conflict and ch.feasible
    taus = np.arange(0, cfg.predictive.lookahead_s + 1e-9, cfg.predictive.probe_dt_s)
    path = ownship_positions(own, v, ch.velocity_mps[None], taus, 0.75, cfg.limits.max_accel_mps2)
    m = probe_margins(path, [intruder], 0, taus, cfg.volumes, cfg.predictive)
    assert m.min() >= 0.0  # predicted separation incl. 2 sigma stays outside the 4 m / 2 m cylinder
    assert np.linalg.norm(ch.velocity_mps) <= cfg.limits.max_speed_mps + 1e-9
    # a diverging intruder behind is no conflict: the nominal comes back untouched
    away = _track([-6.0, 0.0, 10.0], [-1.0, 0, 0])
    ch2 = choose_velocity(0, own, v, v, v, [away], cfg.latency_s, cfg.limits, cfg.volumes, cfg.predictive)
    assert not ch2.nominal_conflict
    np.testing.assert_array_equal(ch2.velocity_mps, v)


def _fly(policy: str, intruder_fn, t_end_s=40.0, pred: dict | None = None):
    """Guidance on a straight mission with a perfect velocity-tracking vehicle and a given intruder truth."""
    mission = CubicSplineTrajectory.from_waypoints(np.array([[0, 0, 10], [60, 0, 10.0]]), 1.5,
                                                   max_accel_mps2=2.0)
    # The vehicle here follows each setpoint exactly: no response lag beyond the command shaping itself, so no lag
    # for the setpoint to lead either.
    g = Guidance(mission, GuidanceConfig.from_mapping(
        {"policy": policy, "predictive": {"response_lag_s": 0.0, "autopilot_lead_s": 0.0, **(pred or {})}}))
    p, v = np.array([0.0, 0, 10]), np.zeros(3)
    log = []
    for k in range(int(t_end_s / 0.1)):
        t_ns = k * S // 10
        q, qv = intruder_fn(k * 0.1)
        tracks = [_track(q, qv, t_ns)] if np.linalg.norm(q - p) < 8.0 else []  # seen inside 8 m
        out = g.step(t_ns, NavState(t_ns, p, v), tracks, t_ns)
        v = out.velocity_enu_mps
        p = p + v * 0.1
        log.append((out.reason, p.copy(), v.copy(), np.linalg.norm(q - p), np.hypot(*(q - p)[:2])))
    return mission, log


def test_predictive_avoids_a_hovering_intruder_and_returns_smoothly_onto_the_path():
    # Without the offset cost (the defaults until session 4) well clear is kept with 0.15 m to spare.
    _, log0 = _fly("predictive", lambda t: (np.array([20.0, 0.3, 10.0]), np.zeros(3)),
                   pred={"offset_weight": 0.0, "path_candidates": False})
    assert min(h for *_, h in log0) >= 4.0
    # ... and it creeps: the mission (40 s nominal) ends 6 m short at 40 s, so it is given 50 s here.
    mission, log = _fly("predictive", lambda t: (np.array([20.0, 0.3, 10.0]), np.zeros(3)), t_end_s=50.0)
    reasons = [r for r, *_ in log]
    first = {r: reasons.index(r) for r in (Reason.AVOIDING, Reason.RETURNING)}
    assert Reason.FOLLOWING == reasons[0] and first[Reason.AVOIDING] < first[Reason.RETURNING]
    assert reasons[-1] == Reason.FOLLOWING  # handed back to the mission
    h_sep = np.array([h for *_, h in log])
    # The offset cost (offset_weight 0.5) alone creeps past closer (3.83 m, the edge of what the probe calls clear);
    # the well-clear buffer (wc_buffer 0.15) keeps the full 4 m again (4.02 m; 4.15 m since the pass boost and the
    # timing-robust probe, session 7).
    assert h_sep.min() >= 4.0
    v = np.array([vv for _, _, vv, _, _ in log])
    a = np.diff(v, axis=0) / 0.1
    assert np.max(np.linalg.norm(a, axis=1)) <= 2.5 + 1e-6  # no jump anywhere, including the hand-back
    assert np.max(np.linalg.norm(np.diff(a, axis=0) / 0.1, axis=1)) <= 5.0 + 1e-6
    p_end = log[-1][1]
    assert np.linalg.norm(p_end - mission.knots_m[-1]) < 0.5  # mission completed


def test_unequipped_flies_straight_into_a_hovering_intruder_and_the_field_pushes_away():
    _, none = _fly("none", lambda t: (np.array([20.0, 0.3, 10.0]), np.zeros(3)))
    _, pf = _fly("potential_field", lambda t: (np.array([20.0, 0.3, 10.0]), np.zeros(3)))
    assert min(s for *_, s, _ in none) < 1.2  # contact
    assert all(r == Reason.FOLLOWING for r, *_ in none)
    assert min(s for *_, s, _ in pf) > min(s for *_, s, _ in none)
    assert Reason.AVOIDING in [r for r, *_ in pf]
    assert min(s for *_, s, _ in pf) < 4.0  # the field alone does not keep well clear (thesis baseline)


# ------------------------------------------------------------------------------------------------ predictive options
def _straight_guidance(pred: dict):
    mission = CubicSplineTrajectory.from_waypoints(np.array([[0, 0, 10], [60, 0, 10.0]]), 2.0, max_accel_mps2=2.0,
                                                   start_velocity_mps=np.array([2.0, 0, 0]))
    return Guidance(mission, GuidanceConfig.from_mapping({"predictive": pred}))


def test_a_track_with_no_measured_velocity_is_also_avoided_as_coming_straight_at_the_ownship():
    # closing_k (off by default, measured): a track born on one (camera-confirmed) detection 12 m ahead, 6.5 m to the
    # side, has the tracker's prior velocity, 0 +- 2 m/s. As a hovering target inside the capped 2-sigma blob it
    # passes 6.5 m off, outside well clear (4 m + 2 m shrink); flying at the ownship at 2 x 2 m/s, as it may, not.
    p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
    born = _track([12.0, 6.5, 10.0], [0, 0, 0], 0, sigma_v=2.0, horizons=())
    on = {"closing_k": 2.0}

    def first_step(track, choice=False, **pred):
        g = _straight_guidance(pred)
        out = g.step(0, NavState(0, p, v), [track], 0)
        return (out, g.last_choice) if choice else out

    assert first_step(born).reason == Reason.FOLLOWING  # off (the default): the hovering blob only
    out, choice = first_step(born, choice=True, **on)
    assert out.reason == Reason.AVOIDING and choice.nominal_conflict
    assert choice.velocity_mps[1] < -1.0  # steps away from its line of approach
    # The same track once its velocity is measured (at rest, sigma 0.3 m/s): no closing copy, no conflict.
    measured = _track([12.0, 6.5, 10.0], [0, 0, 0], 0, sigma_v=0.3, horizons=())
    assert first_step(measured, **on).reason == Reason.FOLLOWING
    # A measured velocity with a sigma above closing_min_sigma_mps gets the copy too: that is the threshold.
    loose = _track([12.0, 6.5, 10.0], [0, 0, 0], 0, sigma_v=1.2, horizons=())
    assert first_step(loose, closing_min_sigma_mps=1.0, **on).reason == Reason.AVOIDING
    assert first_step(loose, **on).reason == Reason.FOLLOWING
    # A track guidance has seen detected more often than closing_max_hits (1) gets no copy, whatever its sigma: a
    # tentative one, acted on from its second detection (tentative_min_hits 2).
    def second_detection(**pred):
        g = _straight_guidance({**on, **pred})
        for k in range(2):
            t = k * S // 10
            tr = _track([12.0, 6.5, 10.0], [0, 0, 0], t, sigma_v=2.0, horizons=(), status="tentative")
            out = g.step(t, NavState(t, p + v * 0.1 * k, v), [tr], t)
        return out.reason

    assert second_detection() == Reason.FOLLOWING
    assert second_detection(closing_max_hits=2) == Reason.AVOIDING


def test_a_single_scan_tentative_track_is_ignored_until_its_second_detection():
    g = _straight_guidance({"tentative_min_hits": 2, "reflex_range_m": 0.0})
    p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
    first = _track([5.0, 0.0, 10.0], [0, 0, 0], 0, status="tentative")
    out = g.step(0, NavState(0, p, v), [first], 0)
    assert out.reason == Reason.FOLLOWING  # one detection: most likely clutter
    second = _track([5.0, 0.0, 10.0], [0, 0, 0], S // 10, status="tentative")  # same id, detected again
    out = g.step(S // 10, NavState(S // 10, p + 0.2 * v / 2, v), [second], S // 10)
    assert out.reason == Reason.AVOIDING  # the same track detected again: real, avoid before confirmation
    # tentative_min_hits 1: avoided on the first detection
    g1 = _straight_guidance({"tentative_min_hits": 1})
    assert g1.step(0, NavState(0, p, v), [first], 0).reason == Reason.AVOIDING


def test_the_potential_field_too_ignores_a_lone_detection_until_its_second():
    # Both avoiding policies act on the same tracks: under the battery's 2-of-15 confirmation a lone clutter
    # detection's tentative track lives 1.5 s, and the field pushed away from every one of them (seed 7: 131 of
    # 1000 flights ended off the path, 13 under 2 of 5).
    mission = CubicSplineTrajectory.from_waypoints(np.array([[0, 0, 10], [60, 0, 10.0]]), 2.0, max_accel_mps2=2.0,
                                                   start_velocity_mps=np.array([2.0, 0, 0]))
    g = Guidance(mission, GuidanceConfig.from_mapping({"policy": "potential_field"}))
    p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
    lone = _track([3.0, 0.5, 10.0], [0, 0, 0], 0, status="tentative")
    out = g.step(0, NavState(0, p, v), [lone], 0)
    assert out.reason == Reason.FOLLOWING and abs(out.velocity_enu_mps[1]) < 1e-9
    again = _track([3.0, 0.5, 10.0], [0, 0, 0], S // 10, status="tentative")  # the same track detected again
    out = g.step(S // 10, NavState(S // 10, p + 0.1 * v, v), [again], S // 10)
    assert out.reason == Reason.AVOIDING and out.velocity_enu_mps[1] < 0.0  # pushed away (to -y)


def test_the_reflex_escapes_a_close_unconfirmed_detection_at_once_but_not_a_far_one():
    # Imminent threat: a single detection 5 m ahead (tentative, velocity unknown) is avoided on the scan that sees
    # it; the same single detection at 9 m (outside reflex_range_m) waits for its second detection.
    p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
    close = _track([5.0, 0.0, 10.0], [0, 0, 0], 0, status="tentative", sigma_v=2.0)
    far = _track([9.0, 0.0, 10.0], [0, 0, 0], 0, status="tentative", sigma_v=2.0)
    g = _straight_guidance({"tentative_min_hits": 2, "reflex_range_m": 8.0})
    out = g.step(0, NavState(0, p, v), [close], 0)
    assert out.reason == Reason.AVOIDING
    # it moves away from the detection: the command slows the approach or turns off the line at once
    assert out.velocity_enu_mps[0] < 2.0 - 1e-6 or abs(out.velocity_enu_mps[1]) > 1e-6
    g2 = _straight_guidance({"tentative_min_hits": 2, "reflex_range_m": 8.0})
    assert g2.step(0, NavState(0, p, v), [far], 0).reason == Reason.FOLLOWING
    # flown on (perfect velocity tracking), the reflex keeps the detection outside NMAC although it never confirms
    g3 = _straight_guidance({"tentative_min_hits": 2, "reflex_range_m": 8.0})
    q = np.array([5.0, 0.0, 10.0])
    for k in range(30):
        t = k * S // 10
        out = g3.step(t, NavState(t, p, v), [_track(q, [0, 0, 0], t, status="tentative", sigma_v=2.0)], t)
        v = out.velocity_enu_mps
        p = p + v * 0.1
        assert np.hypot(*(q - p)[:2]) > 2.0


def test_a_confirmed_track_that_drops_out_is_still_avoided_within_the_track_memory():
    # Detected once or twice; with memory_min_hits 2 a track confirmed on one (camera-confirmed) detection is not.
    cases = ((1.5, 2, {}, Reason.AVOIDING), (0.0, 2, {}, Reason.RETURNING), (1.5, 1, {}, Reason.AVOIDING),
             (1.5, 1, {"memory_min_hits": 2}, Reason.RETURNING), (1.5, 2, {"memory_min_hits": 2}, Reason.AVOIDING))
    for mem, n_det, extra, expect in cases:
        g = _straight_guidance({"track_memory_s": mem, **extra})
        p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
        for k in range(n_det):
            t = k * S // 10
            tr = _track([9.0 - 0.1 * k, 0.0, 10.0], [-1.0, 0, 0], t)
            assert g.step(t, NavState(t, p + v * k * 0.1, v), [tr], t).reason == Reason.AVOIDING
        # the intruder falls between two VLP-16 beams: the tracker output is empty for a few scans
        reasons = []
        for k in range(n_det, n_det + 5):
            t = k * S // 10
            reasons.append(g.step(t, NavState(t, p + v * k * 0.1, v), [], t).reason)
        assert reasons[-1] == expect, (mem, n_det, extra, reasons)


def test_a_track_lost_before_the_pass_is_kept_until_its_closest_approach():
    """An in-trail intruder 12 m ahead at 1 m/s (the ownship at 2 m/s) is seen for 1 s, then drops out between two
    beams for good. With pending_memory_s the guidance keeps avoiding it (extrapolated) while its closest approach
    is still ahead and passes it well clear; with only the 1.5 s track memory it forgets it, turns back onto the
    path and runs into it. Once the remembered intruder has been passed, it is let go and the ownship returns."""
    runs = {}
    for pend in (10.0, 0.0):
        g = _straight_guidance({"pending_memory_s": pend})
        p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
        q, u = np.array([12.0, 0.3, 10.0]), np.array([1.0, 0.0, 0.0])
        reasons, remembered, sep, behind = [], [], [], []
        for k in range(200):
            t = k * S // 10
            tr = [_track(q + u * k * 0.1, u, t)] if k <= 10 else []
            out = g.step(t, NavState(t, p, v), tr, t)
            v = out.velocity_enu_mps  # a vehicle that follows its setpoints exactly
            p = p + v * 0.1
            reasons.append(out.reason)
            remembered.append(bool(g.last_tracks))
            sep.append(float(np.hypot(*(q + u * (k + 1) * 0.1 - p)[:2])))
            behind.append(float((q + u * (k + 1) * 0.1 - p) @ u) < 0.0)
        runs[pend] = (reasons, remembered, min(sep), behind.index(True) if any(behind) else len(behind))
    reasons, remembered, sep, k_pass = runs[10.0]
    assert k_pass < 150 and all(remembered[11:k_pass]), "forgotten before the pass"
    assert sep > 4.0, sep  # the unseen intruder is passed outside well clear
    assert reasons[-1] in (Reason.FOLLOWING, Reason.RETURNING) and not remembered[-1]  # let go after the pass
    reasons0, remembered0, sep0, _ = runs[0.0]
    assert not any(remembered0[30:]) and Reason.RETURNING in reasons0[20:40]  # forgotten 1.5 s after the last
    assert sep0 < 2.0, sep0  # ... and then run into: an NMAC


def test_a_track_confirmed_by_only_its_detection_pair_is_not_kept_pending_after_it_is_lost():
    """The in-trail intruder above, but the tracker's confirmed output between k = 0 and 10 rests on two detections
    (a 2-of-15 confirmation, as a pair of clutter points confirms) or on three. Lost for good after k = 10, the pair is
    forgotten after the plain track memory (1.5 s); the track with a third detection is kept pending until its
    closest approach, as above. ``pending_memory_min_hits`` 1 keeps the pair pending too."""
    from dataclasses import replace

    def remembered_after_loss(detected_at, pred):
        g = _straight_guidance(pred)
        p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
        q, u = np.array([12.0, 0.3, 10.0]), np.array([1.0, 0.0, 0.0])
        last, kept = None, []
        for k in range(60):
            t = k * S // 10
            last = t if k in detected_at else last
            tr = [replace(_track(q + u * k * 0.1, u, t), t_last_detection_ns=last)] if k <= 10 else []
            out = g.step(t, NavState(t, p, v), tr, t)
            v = out.velocity_enu_mps
            p = p + v * 0.1
            kept.append(bool(g.last_tracks))
        return kept

    pair = remembered_after_loss((0, 5), {})
    assert all(pair[11:25]) and not any(pair[27:]), pair  # the 1.5 s memory, then gone
    three = remembered_after_loss((0, 5, 10), {})
    assert all(three[11:60]), three  # pending: its closest approach (~10 s away) is still ahead
    assert all(remembered_after_loss((0, 5), {"pending_memory_min_hits": 1})[11:60])


def test_a_track_re_acquired_under_a_new_id_carries_the_lost_ones_detections_for_the_pending_memory():
    """The in-trail intruder above, seen as two tracks on two detections each: id 1 (k = 0, 3), lost, then id 2 born
    where id 1 extrapolates to (k = 8, 11), lost for good after k = 11. Each pair alone is forgotten after the plain
    track memory; with lineage_radius_m id 2 counts id 1's detections too (four), so it is kept pending until its
    closest approach. A track born 6 m from where the lost one extrapolates to is another object and inherits none."""
    from dataclasses import replace

    def kept_after_loss(radius, offset_m=0.0):
        g = _straight_guidance({"lineage_radius_m": radius})
        p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
        q, u = np.array([12.0, 0.3, 10.0]), np.array([1.0, 0.0, 0.0])
        kept = []
        for k in range(70):
            t = k * S // 10
            if k <= 4:
                tr = [replace(_track(q + u * k * 0.1, u, t), track_id=1, t_last_detection_ns=(3 if k >= 3 else 0) * S // 10)]
            elif 8 <= k <= 11:
                tr = [replace(_track(q + u * k * 0.1 + np.array([0, offset_m, 0]), u, t), track_id=2,
                              t_last_detection_ns=(11 if k >= 11 else 8) * S // 10)]
            else:
                tr = []
            out = g.step(t, NavState(t, p, v), tr, t)
            v = out.velocity_enu_mps
            p = p + v * 0.1
            kept.append(bool(g.last_tracks))
        return kept

    on = kept_after_loss(4.0)
    assert all(on[12:55]), on  # pending: the closest approach (passed at about k = 60 here) is still ahead
    off = kept_after_loss(0.0)
    assert all(off[12:25]) and not any(off[28:]), off  # the 1.5 s memory, then gone
    far = kept_after_loss(4.0, offset_m=6.0)
    assert not any(far[28:]), far


def test_a_lost_track_is_kept_while_the_place_it_was_last_seen_is_still_ahead():
    """A confirmed intruder 10 m ahead, seen for 1 s with a stale velocity of -3 m/s along the path (it is below the
    field of view, hovering, and its estimate still says it is coming back past the ownship), then lost. Its
    extrapolated copy passes the ownship within 2 s, which alone would end the pending memory there; with
    pending_hover (on) it is kept until the ownship has passed the place it was last seen as well, and then let go."""
    def run(hover):
        g = _straight_guidance({"pending_hover": hover})
        p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
        q, u = np.array([10.0, 0.0, 6.5]), np.array([-3.0, 0.0, 0.0])
        kept, xs = [], []
        for k in range(120):
            t = k * S // 10
            tr = [_track(q, u, t)] if k <= 10 else []
            out = g.step(t, NavState(t, p, v), tr, t)
            v = out.velocity_enu_mps
            p = p + v * 0.1
            kept.append(bool(g.last_tracks))
            xs.append(float(p[0]))
        return kept, xs

    kept, xs = run(True)
    k_pass = next(k for k, x in enumerate(xs) if x > 10.0)
    assert all(kept[11:k_pass - 5]) and not any(kept[k_pass + 10:]), (k_pass, kept)
    kept0, _ = run(False)
    assert not any(kept0[k_pass - 10:]), kept0


def test_a_lost_track_is_forgotten_once_the_tracker_has_the_intruder_again_under_a_new_id():
    """A hovering intruder 10 m ahead: its first track (id 1, young, with the sideways velocity a young track's
    estimate jumps to) is deleted by the tracker after 0.4 s, and a new track (id 2) confirms on it 0.3 s later.
    The lost copy is remembered (pending memory: its closest approach is still ahead) until then; once id 2, fresh
    from a detection, lies within supersede_radius_m of where id 1 extrapolates to, id 1 is dropped. With the
    radius 0 the guidance avoids both, one of them a phantom drifting sideways with a metres-wide covariance (seed-7
    battery encounter 34 ended 11.5 m off the path that way). A confirmed track 6 m away is another object and
    supersedes nothing."""
    from dataclasses import replace

    q = np.array([10.0, 0.0, 10.0])

    def run(radius, second_at):
        g = _straight_guidance({"supersede_radius_m": radius})
        p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
        seen = []
        for k in range(12):
            t = k * S // 10
            if k <= 3:
                tr = [_track(q, [0.0, 1.0, 0.0], t, sigma_v=1.0)]
            elif k >= 7:
                tr = [replace(_track(second_at, [0.0, 0.0, 0.0], t), track_id=2)]
            else:
                tr = []
            g.step(t, NavState(t, p + v * k * 0.1, v), tr, t)
            seen.append(sorted(x.track_id for x in g.last_tracks))
        return seen

    seen = run(4.0, q)
    assert seen[5] == [1]  # lost, still remembered
    assert seen[7:] == [[2]] * 5  # re-acquired as id 2: the copy is gone
    assert run(0.0, q)[7:] == [[1, 2]] * 5  # without the rule the lost copy is avoided as well
    assert run(4.0, q + [0.0, 6.0, 0.0])[7:] == [[1, 2]] * 5  # a track 6 m away is not the lost one


def test_vertical_channel_is_shaped_to_its_own_lower_acceleration_limit():
    from saa_guidance.config import VehicleLimits
    from saa_guidance.follower import CommandShaper

    lim = VehicleLimits(max_vertical_accel_mps2=1.0)
    sh = CommandShaper(lim)
    sh.reset(np.array([2.0, 0.0, 0.0]))
    vs = np.array([sh.step(np.array([0.0, 2.0, 1.5]), 0.1) for _ in range(60)])
    a = np.diff(np.vstack([[2.0, 0, 0], vs]), axis=0) / 0.1
    assert np.max(np.abs(a[:, 2])) <= 1.0 + 1e-9
    assert np.max(np.linalg.norm(a[:, :2], axis=1)) <= 2.5 + 1e-9
    j = np.diff(a, axis=0) / 0.1
    assert np.max(np.linalg.norm(j[:, :2], axis=1)) <= 5.0 + 1e-6 and np.max(np.abs(j[:, 2])) <= 5.0 + 1e-6
    np.testing.assert_allclose(vs[-1], [0.0, 2.0, 1.5], atol=1e-6)  # arrives, no overshoot left
    assert np.abs(a[:, 2]).max() > 0.99  # and uses its limit (the test is not vacuous)


def test_ownship_probe_respects_the_vertical_acceleration_limit():
    taus = np.arange(0, 4.01, 0.1)
    own = ownship_positions([0, 0, 10], [0, 0, 0], np.array([[0.0, 0.0, 1.5]]), taus, commit_s=0.0, accel_mps2=2.5,
                            accel_z_mps2=1.0)
    vz = np.diff(own[0, :, 2]) / 0.1
    k = int(np.argmax(vz >= 1.5 - 1e-9))
    assert taus[k + 1] == pytest.approx(1.5, abs=0.11)  # 1.5 m/s at 1.0 m/s^2, not at 2.5 m/s^2 (0.6 s)


def test_confirmed_tracks_may_use_their_predicted_climb_young_ones_not():
    from saa_guidance.config import PredictiveConfig

    own = np.array([0.0, 0.0, 10.0])
    taus = np.arange(0, 3.01, 0.1)
    climbing = _track([6.0, 0.0, 7.0], [0, 0, 1.0])  # 3 m below, climbing at 1 m/s, 6 m ahead
    young = _track([6.0, 0.0, 7.0], [0, 0, 1.0], status="tentative")
    path = np.repeat(own[None], len(taus), axis=0)[None]
    cfg = PredictiveConfig(vertical_prediction_confirmed=True, sigma_scale=0.0)
    m_conf = probe_margins(path, [climbing], 0, taus, GuidanceConfig().volumes, cfg)[0]
    m_young = probe_margins(path, [young], 0, taus, GuidanceConfig().volumes, cfg)[0]
    assert m_young.min() == pytest.approx(max(6.0 / 4.0, 3.0 / 2.0) - 1.0)  # kept at its present height
    assert m_conf[-1] == pytest.approx(6.0 / 4.0 - 1.0)  # it climbs to our height: only the horizontal 6 m remains


def _head_on(pred: dict, closing_mps=5.0, t_end_s=4.0):
    """Fast head-on, intruder first seen at 7 m (too late to keep well clear), perfect velocity-tracking vehicle."""
    g = _straight_guidance(pred)
    p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
    qv = np.array([-(closing_mps - 2.0), 0.0, 0.0])
    q = np.array([7.0, 0.1, 10.0])
    log = []
    for k in range(int(t_end_s / 0.1)):
        t_ns = k * S // 10
        out = g.step(t_ns, NavState(t_ns, p, v), [_track(q, qv, t_ns)], t_ns)
        v = out.velocity_enu_mps
        p, q = p + v * 0.1, q + qv * 0.1
        # NMAC needs both: inside 2 m horizontally and 1 m vertically (a climb over the intruder avoids it too)
        nmac = float(np.hypot(*(q - p)[:2])) < 2.0 and abs(float(q[2] - p[2])) < 1.0
        log.append((out.reason, v.copy(), nmac, g.last_choice))
    return log


def test_escape_bypasses_the_command_shaping_on_a_fast_head_on():
    # 3 m/s closing, first seen at 7 m: inside the feasible envelope (0.5 s x 3 + 9 / 5 + 2 = 5.3 m) but too late
    # for well clear, so the search is best effort and the nominal runs into NMAC within the escape horizon.
    shaped = _head_on({"escape": False, "autopilot_lead_s": 0.0}, closing_mps=3.0)
    escape = _head_on({"escape": True}, closing_mps=3.0)
    c0 = escape[0][3]
    assert escape[0][0] == Reason.AVOIDING and c0.level == 1 and c0.nominal_nmac_s <= 3.0
    dv0 = np.linalg.norm(escape[0][1] - np.array([2.0, 0, 0]))
    assert dv0 > 0.3  # the escape velocity goes out at once (the autopilot's own limits shape it)
    np.testing.assert_allclose(escape[0][1], c0.velocity_mps)
    assert np.linalg.norm(shaped[0][1] - np.array([2.0, 0, 0])) < 0.05 + 1e-9  # shaped: j dt^2 / 2 = 0.025 m/s
    assert not any(n for *_, n, _ in escape) and not any(n for *_, n, _ in shaped)  # no NMAC either way


def test_the_lead_makes_the_autopilot_fly_the_shaped_reference_sooner_within_the_jerk_limit():
    # ArduCopter's own velocity shaping lags a jerk-limited ramp by ~accel/jerk; the lead on the setpoint takes part
    # of that back. The shaped reference keeps its limits; the vehicle's jerk (10 Hz, as the battery measures it)
    # stays within 5 m/s^3; the lateral escape gets further in the same time.
    from eval.autopilot_model import AutopilotModel, VelocitySetpoint, arducopter_params
    from saa_guidance.config import VehicleLimits
    from saa_guidance.follower import CommandShaper

    lim = VehicleLimits()
    out = {}
    for lead in (0.0, 0.25):
        ap = AutopilotModel("arducopter", arducopter_params(substep_s=0.02), velocity_enu_mps=(2.0, 0.0, 0.0))
        sh = CommandShaper(lim)
        sh.reset([2.0, 0.0, 0.0])
        ref, vel, ys = [], [], []
        for k in range(40):
            target = [2.0, -2.0, 0.0] if k < 12 else [2.0, 2.5, 0.0]  # swerve right, then reverse to the left
            st = ap.step(0.1, VelocitySetpoint(sh.step(np.array(target), 0.1, lead)))
            ref.append(sh.v.copy())
            vel.append(st.velocity_enu_mps)
            ys.append(st.position_enu_m[1])
        a_ref = np.diff(np.array(ref), axis=0) / 0.1
        assert np.linalg.norm(a_ref, axis=1).max() <= lim.max_accel_mps2 + 1e-9
        assert np.linalg.norm(np.diff(a_ref, axis=0), axis=1).max() / 0.1 <= lim.max_jerk_mps3 + 1e-6
        jerk = np.linalg.norm(np.diff(np.array(vel), n=2, axis=0), axis=1) / 0.01
        assert jerk.max() <= lim.max_jerk_mps3
        out[lead] = ys
    assert out[0.25][9] < 1.5 * out[0.0][9] < 0.0  # 1 s in: half as far again out to the right with the lead


def test_the_shaper_gives_a_level_escape_the_whole_acceleration_and_shares_it_with_a_climb():
    # No fixed per-channel split: held height -> the horizontal channel reaches the full 2.5 m/s^2 (a fixed split
    # gave it sqrt(2.5^2 - 1^2) = 2.29); climbing at the same time -> the 3-D norm stays within 2.5 m/s^2 and 5 m/s^3.
    from saa_guidance.config import VehicleLimits
    from saa_guidance.follower import CommandShaper

    lim = VehicleLimits(max_vertical_accel_mps2=1.0)
    for target, climbs in (([-3.0, 0.0, 0.0], False), ([-3.0, 0.0, 1.5], True)):
        sh = CommandShaper(lim)
        sh.reset([2.0, 0.0, 0.0])
        vs = np.array([sh.step(np.array(target), 0.1) for _ in range(50)])
        a = np.diff(np.vstack([[2.0, 0, 0], vs]), axis=0) / 0.1
        j = np.diff(a, axis=0) / 0.1
        assert np.linalg.norm(a, axis=1).max() <= 2.5 + 1e-9
        assert np.linalg.norm(j, axis=1).max() <= 5.0 + 1e-6
        assert np.abs(a[:, 2]).max() <= 1.0 + 1e-9
        np.testing.assert_allclose(vs[-1], target, atol=1e-6)
        if climbs:
            assert np.abs(a[:, 2]).max() > 0.99
        else:
            assert np.linalg.norm(a[:, :2], axis=1).max() > 2.49


def test_fit_velocity_recovers_a_constant_velocity_and_counts_the_lag_of_an_accelerating_target():
    from saa_guidance.predictive import fit_velocity

    t = np.arange(6) * 0.1
    v_true = np.array([-2.5, 0.4, 0.0])
    P = np.array([1.0, 2.0, 10.0]) + t[:, None] * v_true
    vel, var = fit_velocity(t, P, np.full(3, 0.01), 0.0)
    assert np.allclose(vel, v_true, atol=1e-9)
    # no residual: the position variance over sum((t - mean)^2) = 0.01 / 0.175
    assert np.allclose(var, 0.01 / 0.175)
    _, var_a = fit_velocity(t, P, np.full(3, 0.01), 1.0)
    assert np.allclose(var_a - var, (0.5 * 1.0 * 0.5) ** 2)  # accel x span / 2 of lag, squared
    with pytest.raises(ValueError, match="n >= 3"):
        fit_velocity(t[:2], P[:2], np.full(3, 0.01), 1.0)
    with pytest.raises(ValueError, match="not all be equal"):
        fit_velocity(np.zeros(3), P[:3], np.full(3, 0.01), 1.0)


def test_a_young_tracks_jumping_velocity_is_replaced_by_the_fit_of_its_positions_a_mature_one_is_kept():
    # A head-on intruder at -2.5 m/s whose young-track velocity estimate jumps +-1 m/s sideways from scan to scan
    # (sigma 0.7 m/s, like the factor-graph tracker's first seconds): the probe sees the fitted velocity instead.
    g = _straight_guidance({"velocity_window_s": 1.0})
    p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
    q0 = np.array([14.0, 0.3, 10.0])
    for k in range(8):
        t = k * S // 10
        q = q0 + np.array([-2.5, 0.0, 0.0]) * k * 0.1
        jump = np.array([-2.5, 1.0 if k % 2 else -1.0, 0.4])
        tr = _track(q, jump, t, sigma_p=0.1, sigma_v=0.7)
        g.step(t, NavState(t, p + v * k * 0.1, v), [tr], t)
    used = g.last_tracks[0]
    assert np.allclose(used.velocity_mps, [-2.5, 0.0, 0.0], atol=1e-6)
    assert used.predictions == ()  # predicted at constant velocity from the fit
    assert np.diag(used.cov_pv)[3] < 0.7**2
    # a mature track (sigma 0.1 m/s) keeps the tracker's velocity and predictions
    g2 = _straight_guidance({"velocity_window_s": 1.0})
    for k in range(8):
        t = k * S // 10
        q = q0 + np.array([-2.5, 0.0, 0.0]) * k * 0.1
        tr = _track(q, [-2.4, 0.1, 0.0], t, sigma_p=0.1, sigma_v=0.1)
        g2.step(t, NavState(t, p + v * k * 0.1, v), [tr], t)
    assert np.allclose(g2.last_tracks[0].velocity_mps, [-2.4, 0.1, 0.0])
    assert len(g2.last_tracks[0].predictions) == 4
    # velocity_window_s 0 (the default): the tracker's velocity as it is
    g3 = _straight_guidance({})
    for k in range(8):
        t = k * S // 10
        q = q0 + np.array([-2.5, 0.0, 0.0]) * k * 0.1
        tr = _track(q, [-2.5, 1.0 if k % 2 else -1.0, 0.4], t, sigma_p=0.1, sigma_v=0.7)
        g3.step(t, NavState(t, p + v * k * 0.1, v), [tr], t)
    assert g3.last_tracks[0].velocity_mps[1] in (1.0, -1.0)


def test_the_climb_rate_never_overshoots_when_a_horizontal_reversal_shares_the_jerk():
    # Escapes that reverse horizontally while changing the climb rate: the 3-D jerk limit used to cut the vertical
    # braking in proportion and the climb rate overshot its target, past the 1.5 m/s limit (by 0.2 m/s here),
    # where the autopilot stops it abruptly (6 m/s^3 on the vehicle in the battery). The horizontal part is cut first.
    from saa_guidance.follower import CommandShaper

    lim = GuidanceConfig().limits
    _, _, _, j_z = lim.channel_limits()
    s = CommandShaper(lim)
    s.reset(np.array([-2.386, 2.303, -0.017]))
    targets = [(0.25, 1.47, 0.0), (0.92, 0.79, 1.0), (-1.35, -0.47, 1.0), (-1.92, -1.2, 1.5), (0.19, 2.0, 1.5),
               (-1.38, 1.8, 1.5)]
    a_prev = s.a.copy()
    for tgt in targets:
        for _ in range(5):
            s.step(np.array(tgt), 0.1)
            assert abs(s.v[2]) <= lim.max_vertical_speed_mps + 1e-9
            da = (s.a - a_prev) / 0.1
            assert np.linalg.norm(da) <= lim.max_jerk_mps3 + 1e-6 and abs(da[2]) <= j_z + 1e-6
            a_prev = s.a.copy()
    assert s.v[2] == pytest.approx(1.5, abs=0.05)  # and it still gets there


def test_turning_hypotheses_see_an_intruder_that_may_turn_into_the_ownship():
    # Hovering ownship; an intruder 6.5 m east flying north at 2 m/s never comes closer than 6.5 m in a straight
    # line, but turning left at 0.5 rad/s (radius 4 m) it crosses the ownship's position 4.4 s from now.
    lim, vol = GuidanceConfig().limits, GuidanceConfig().volumes
    tr = _track([6.5, -4.0 * np.sin(2.22), 10.0], [0.0, 2.0, 0.0], 0, horizons=())
    p, v0 = np.array([0.0, 0.0, 10.0]), np.zeros(3)
    for w, conflict in ((0.0, False), (0.5, True)):
        cfg = GuidanceConfig.from_mapping({"predictive": {"manoeuvre_probe_turn_rate_radps": w}}).predictive
        ch = choose_velocity(0, p, v0, v0, v0, [tr], 0.5, lim, vol, cfg)
        assert ch.nominal_conflict is conflict, w
        if conflict:  # the chosen velocity keeps well clear of the straight and both turning paths
            taus = np.arange(0.0, cfg.lookahead_s + 1e-9, cfg.probe_dt_s)
            a_h, j_h, a_z, _ = lim.channel_limits()
            own = ownship_positions(p, v0, ch.velocity_mps[None], taus, 0.5 + 0.5 * a_h / j_h, a_h, a_z)
            assert ch.feasible and probe_margins(own, [tr], 0, taus, vol, cfg).min() >= -1e-9


# ------------------------------------------------------------------------------------------------ session 5: deviation
def test_path_candidates_hold_the_offset_step_across_it_and_lead_back_to_the_path():
    from saa_guidance.config import PredictiveConfig, VehicleLimits
    from saa_guidance.predictive import path_candidates

    lim = VehicleLimits()
    pc = PredictiveConfig(path_candidates=True)
    vd = np.array([2.0, 0.0, 0.0])
    # 3 m left of and 1 m above a path along +x
    cand = path_candidates([5.0, 3.0, 11.0], ([5.0, 0.0, 10.0], vd), lim, pc)
    speeds = np.linalg.norm(cand, axis=1)
    assert np.all(speeds <= lim.max_speed_mps + 1e-9) and np.all(np.abs(cand[:, 2]) <= lim.max_vertical_speed_mps + 1e-9)
    has = lambda v: bool(np.any(np.all(np.abs(cand - v) < 1e-9, axis=1)))  # noqa: E731
    for s in pc.path_speed_scales:
        assert has(s * vd)  # along the path only: the offset is held
    back = np.array([0.0, -3.0, -1.0]) / np.sqrt(10.0)  # from the ownship straight back to the path line
    for c in pc.path_sidestep_mps:
        assert has(vd + [0, c, 0]) and has(vd - [0, c, 0])  # across the path, either side
        v_back = vd + c * back
        v_back[2] = np.clip(v_back[2], -lim.max_vertical_speed_mps, lim.max_vertical_speed_mps)
        assert has(v_back * min(1.0, lim.max_speed_mps / np.linalg.norm(v_back)))
    # on the path itself there is no "back" direction: only the along and sidestep families
    on = path_candidates([5.0, 0.0, 10.0], ([5.0, 0.0, 10.0], vd), lim, pc)
    assert len(on) == len(pc.path_speed_scales) + 4 * len(pc.path_sidestep_mps)


def test_the_limits_timed_return_is_the_shortest_within_the_acceleration_and_jerk_shares():
    for timing in ("speed", "limits"):
        g = _straight_guidance({"return_timing": timing, "return_min_s": 1.0})
        g.step(0, NavState(0, np.array([0.0, 0, 10]), np.array([2.0, 0, 0])), [], 0)
        p, v = np.array([10.0, 3.0, 10.0]), np.array([2.0, 0.5, 0.0])
        ret = g._start_return(p, v)
        T = ret.t_end_s
        np.testing.assert_allclose(ret.sample(0.0)[0], p, atol=1e-9)  # starts where the vehicle is, as it moves
        np.testing.assert_allclose(ret.sample(0.0)[1], v, atol=1e-9)
        _, _, a = ret.sample(np.linspace(0.0, T, 21))
        assert np.linalg.norm(a, axis=1).max() <= 0.8 * 2.5 + 1e-9
        if timing == "speed":
            T_speed = T
            continue
        assert np.linalg.norm(ret.jerk(0.0)) <= 0.5 * 5.0 + 1e-9
        # the speed timing is already near the acceleration share here (3.75 s against 3.80 s on the 10 % grid)
        assert abs(T - T_speed) < 0.1 * T_speed
        # one 10 % step shorter breaks a limit: it is the shortest on its grid
        g2 = _straight_guidance({"return_timing": "limits", "return_min_s": T / 1.1 - 1e-6, "return_max_s": T / 1.1})
        g2.step(0, NavState(0, np.array([0.0, 0, 10]), np.array([2.0, 0, 0])), [], 0)
        short = g2._start_return(p, v)
        _, _, a2 = short.sample(np.linspace(0.0, short.t_end_s, 21))
        assert (np.linalg.norm(a2, axis=1).max() > 0.8 * 2.5 or np.linalg.norm(short.jerk(0.0)) > 0.5 * 5.0)


def _fly_delayed(pred: dict, q0, qv, speed: float, t_end_s: float, delay_steps: int = 5):
    """Straight mission along +x; the vehicle flies each setpoint ``delay_steps`` x 0.1 s late (the 0.5 s latency the
    guidance assumes); the intruder (truth q0 + qv t) is tracked perfectly inside 8 m."""
    mission = CubicSplineTrajectory.from_waypoints(np.array([[0, 0, 10], [90, 0, 10.0]]), speed, max_accel_mps2=2.0)
    g = Guidance(mission, GuidanceConfig.from_mapping(
        {"predictive": {"response_lag_s": 0.0, "autopilot_lead_s": 0.0, **pred}}))
    p, v = np.array([0.0, 0, 10]), np.zeros(3)
    fifo = [np.zeros(3)] * delay_steps
    P, H = [], []
    for k in range(int(t_end_s / 0.1)):
        t_ns = k * S // 10
        q = np.asarray(q0, float) + np.asarray(qv, float) * k * 0.1
        tracks = [_track(q, qv, t_ns)] if np.linalg.norm(q - p) < 8.0 else []
        out = g.step(t_ns, NavState(t_ns, p, v), tracks, t_ns)
        fifo.append(out.velocity_enu_mps)
        v = fifo.pop(0)
        p = p + v * 0.1
        P.append(p.copy())
        H.append(np.hypot(*(q - p)[:2]))
    return np.array(P), np.array(H)


def test_the_offset_cost_lets_a_crossing_intruder_pass_instead_of_running_ahead_of_it():
    # An intruder overtaking at 30 deg from behind on the right, 0.4 m/s slower along the path: the velocity cost alone
    # picks the cheap small swerve to the left, in front of it, and then keeps running ahead of it (15 m off the
    # path); counting the predicted offset itself, the ownship lets it cross ahead by speed control on the path.
    # the defaults until session 4 (the pass boost and the timing-robust probe came in session 7)
    old = {"offset_weight": 0.0, "path_candidates": False, "pass_speed_boost_mps": 0.0, "timing_robust": False}
    P0, H0 = _fly_delayed(old, [2.0, -13.0, 10.0], [2.6, 1.6, 0.0], 3.0, 30.0)
    assert np.abs(P0[:, 1]).max() > 10.0
    for pred in ({}, {"offset_weight": 2.0}):  # today's defaults (0.5) and a heavier weight
        P2, H2 = _fly_delayed(pred, [2.0, -13.0, 10.0], [2.6, 1.6, 0.0], 3.0, 30.0)
        # The well-clear buffer (wc_buffer 0.15) costs a small sidestep (1.34 m at 0.5, 0.47 m at 2.0; 0.09 / 0.03 m
        # without it) and keeps the full well clear (4.44 / 4.75 m; 3.94 / 3.98 m without it). Session 7 (the
        # timing-robust probe): 1.48 / 0.44 m at 4.66 / 4.82 m. Session 10 (progress_weight 3 -> 7: slowing down
        # costs more, so it sidesteps a little further instead): 2.05 / 1.05 m at 4.73 / 4.82 m. Session 27 (the
        # follower's feed-forward lead 0.3 -> 0.5 s: it is up to speed sooner from the rest start, and meets the
        # intruder a little earlier): 2.51 / 0.79 m at 4.60 / 4.82 m.
        assert np.abs(P2[:, 1]).max() < 2.6 and np.abs(P2[:, 2] - 10.0).max() < 0.5, pred
        assert H2.min() > 4.0, pred
        assert P2[-1, 0] > 60.0, pred  # and it got on with the mission
    assert H0.min() > 3.9


def test_staying_near_a_crossing_intruder_costs_with_proximity_weight():
    # A slow ownship (1 m/s) and an intruder crossing its path from the left at 1.2 m/s: the escape that runs along
    # beside it, in its direction of travel, is conflict-free over the look-ahead, but the separation stays small
    # for long and the ownship ends far off the path (seed-11 encounter 71: 17 m). With proximity_weight 10 (off by
    # default) the near time and the sideways run are shorter: 4.2 s within 6 m, 3.8 m off the path, against 4.9 s
    # and 4.5 m without.
    runs = {}
    for w in (10.0, 0.0):
        P, H = _fly_delayed({"proximity_weight": w}, [10.0, 12.0, 10.0], [0.0, -1.2, 0.0], 1.0, 40.0)
        runs[w] = (0.1 * np.sum(H < 6.0), -P[:, 1].min(), H.min())
    (near_on, side_on, h_on), (near_off, side_off, h_off) = runs[10.0], runs[0.0]
    assert near_on < near_off - 0.5 and side_on < side_off - 0.5
    assert h_on > 4.0 and h_on >= h_off - 0.05


def test_backing_away_along_the_path_counts_as_offset():
    # A slow head-on intruder coming down the path: with a large offset weight and an offset measured across the
    # path only, backing away in front of it was "no offset" and conflict-free for any look-ahead (it retreated 20 m
    # in the battery); counted as offset, the ownship steps aside and passes.
    P, H = _fly_delayed({"offset_weight": 2.0}, [16.0, 0.2, 10.0], [-1.0, 0.0, 0.0], 1.0, 30.0)
    assert H.min() > 2.0
    x_max_so_far = np.maximum.accumulate(P[:, 0])
    # never more than ~2 m back along the path (2.16 m since the timing-robust probe, session 7)
    assert np.max(x_max_so_far - P[:, 0]) < 2.5
    assert P[-1, 0] > 20.0  # passed the intruder (which started 16 m ahead) and went on


def test_offset_path_candidates_hold_their_offset_and_settle_on_it_without_overshoot():
    from saa_guidance.config import PredictiveConfig, VehicleLimits
    from saa_guidance.predictive import offset_candidates

    lim = VehicleLimits()
    pc = PredictiveConfig(path_offsets=True)
    taus = np.arange(0.0, 12.0 + 1e-9, 0.2)
    vd = np.array([2.0, 0.0, 0.0])
    # 3 m left of a path along +x, flying along it at the path speed
    p0, v0 = np.array([10.0, 3.0, 10.0]), vd.copy()
    first, pos, offs = offset_candidates(p0, v0, ([10.0, 0.0, 10.0], vd), taus, 0.75, lim, pc)
    assert pos.shape == (len(offs), len(taus), 3) and first.shape == (len(offs), 3)

    def pick(dy, dz, s):
        return int(np.flatnonzero(np.all(np.abs(offs - [dy, dz, s]) < 1e-9, axis=1))[0])

    hold = pick(3.0, 0.0, 1.0)  # the present offset is always a candidate: no drift, no sideways command
    np.testing.assert_allclose(pos[hold, :, 1], 3.0, atol=1e-9)
    np.testing.assert_allclose(first[hold], vd, atol=1e-9)
    np.testing.assert_allclose(np.diff(pos[hold, :, 0]) / 0.2, 2.0, atol=1e-9)
    for dy in (0.0, 6.0):
        y = pos[pick(dy, 0.0, 1.0), :, 1]
        assert abs(y[-1] - dy) < 0.05  # settled on the shifted path ...
        assert (np.all(y >= dy - 1e-6) if dy < 3.0 else np.all(y <= dy + 1e-6))  # ... without overshooting it
        vy = np.diff(y) / 0.2
        assert np.abs(vy).max() <= pc.offset_max_speed_mps + 1e-6
    # the vertical offsets respect the climb limit; the along-speed share is flown
    up = pos[pick(0.0, 2.5, 1.0)]
    assert abs(up[-1, 2] - 12.5) < 0.05 and np.abs(np.diff(up[:, 2]) / 0.2).max() <= lim.max_vertical_speed_mps + 1e-6
    slow = pos[pick(3.0, 0.0, 0.5)]
    assert abs((slow[-1, 0] - slow[-6, 0]) / 1.0 - 1.0) < 1e-6


def test_a_progress_weight_growing_with_the_lost_time_gets_past_a_hovering_intruder():
    # With a heavy offset cost, stopping in front of a hovering intruder on the path is the cheapest conflict-free
    # plan for ever; a progress weight that grows with the mission time lost ends the wait.
    q = [20.0, 0.3, 10.0]
    # (at the earlier progress weight, 3: today's heavier default alone already gets past it, 4.69 m clear)
    old = {"offset_weight": 2.0, "progress_weight": 3.0}
    P0, _ = _fly_delayed({**old, "progress_lag_s": 0.0}, q, [0, 0, 0], 1.5, 40.0)
    P6, H6 = _fly_delayed({**old, "progress_lag_s": 6.0}, q, [0, 0, 0], 1.5, 40.0)
    assert P0[:, 0].max() < 17.0  # never passes it
    assert P6[-1, 0] > 30.0 and H6.min() > 3.5  # passes it (closer than well clear after waiting at its edge)


def test_a_well_clear_buffer_picks_an_escape_that_keeps_it_and_falls_back_to_plain_well_clear():
    # Head-on at 3.5 m/s closing: the cheapest conflict-free escape (offset cost on) passes with 6 % of well clear
    # to spare without the buffer; with wc_buffer 0.1 the choice keeps 10 %, at a larger deviation from the nominal.
    own, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])
    intruder = _track([14.0, 0.3, 10.0], [-1.5, 0, 0])

    def choose(wc_buffer, track=intruder):
        cfg = GuidanceConfig.from_mapping({"predictive": {"wc_buffer": wc_buffer}})
        return choose_velocity(0, own, v, v, v, [track], cfg.latency_s, cfg.limits, cfg.volumes, cfg.predictive,
                               path_ref=(np.array([0.0, 0, 10]), v))

    plain, buffered = choose(0.0), choose(0.1)
    assert plain.feasible and buffered.feasible
    assert 0.0 <= plain.min_margin < 0.1 <= buffered.min_margin
    assert np.linalg.norm(buffered.velocity_mps - v) > np.linalg.norm(plain.velocity_mps - v)
    # Closer (10 m), no candidate keeps even 10 %: the buffer falls back to plain well clear, the same choice as
    # without it (conflict-free, not best effort).
    near = _track([10.0, 0.3, 10.0], [-1.5, 0, 0])
    ch = [choose(w, near) for w in (0.0, 0.1)]
    assert ch[1].feasible and ch[1].level == 0 and 0.0 <= ch[1].min_margin < 0.1
    np.testing.assert_array_equal(ch[0].velocity_mps, ch[1].velocity_mps)


def test_the_hand_back_waits_for_an_intruder_still_ahead_whose_track_says_it_is_leaving():
    # The ownship flies 5.5 m right of the path beside an intruder 3 m ahead on it, whose coasting track velocity
    # has jumped to 3 m/s sideways away from the path (the VLP-16 detections drop out at close range). On that
    # velocity alone the return re-plan onto the path looks clear; held where it is, the intruder is in the way.
    def run(check: bool, seconds: float):
        # (no pass boost: at 3.5 m/s the ownship would be past the intruder within the first second)
        g = _straight_guidance({"handback_hover_check": check, "pass_speed_boost_mps": 0.0})
        p, v = np.array([10.0, -5.5, 10.0]), np.array([2.0, 0.0, 0.0])
        q = np.array([13.0, 0.0, 10.0])
        log = []
        for k in range(int(seconds / 0.1)):
            t = k * S // 10
            out = g.step(t, NavState(t, p, v), [_track(q, [0.0, 3.0, 0.0], t)], t)
            v = out.velocity_enu_mps
            p = p + v * 0.1
            q = q + np.array([0.5, 0.0, 0.0]) * 0.1  # the truth: slow, along the path
            log.append((out.reason, float(q[0] - p[0]), float(np.hypot(*(q - p)[:2]))))
        return log

    assert run(False, 1.0)[0][0] == Reason.RETURNING  # the leaving track's prediction clears the return at once
    assert all(r == Reason.AVOIDING for r, *_ in run(True, 1.0))
    # Flown on, the ownship hands back only once the intruder is behind it, and the return keeps well clear.
    log = run(True, 14.0)
    k = [r for r, *_ in log].index(Reason.RETURNING)
    assert log[k][1] < 0.0
    assert min(h for *_, h in log[k:]) >= 4.0
    trusting = run(False, 14.0)
    assert min(h for *_, h in trusting) < 4.0  # without the check the return cuts in front of it


def test_a_return_starting_at_the_speed_limit_is_not_stretched_to_the_longest_re_plan():
    # A pass can leave the vehicle a hair above the 5 m/s limit (the lead and the autopilot's overshoot). The
    # return re-plan used to demand that its whole spline stay under the limit, which its first point never
    # does: every duration failed and the return took return_max_s (20 s) to cover 5 m.
    times = {}
    for speed in (4.9, 5.01):
        g = _straight_guidance({})
        p, v = np.array([10.0, 5.0, 10.0]), np.array([speed, 0.0, 0.0])
        for k in range(200):
            t = k * S // 10
            out = g.step(t, NavState(t, p, v), [], t)
            v = out.velocity_enu_mps
            p = p + v * 0.1
            if abs(p[1]) < 0.5 and abs(p[2] - 10.0) < 0.5:
                break
        times[speed] = k * 0.1
        assert out.reason in (Reason.RETURNING, Reason.FOLLOWING)
    assert times[5.01] < 8.0
    assert abs(times[5.01] - times[4.9]) < 1.0


def test_yielding_lets_an_overtaking_intruder_pass_instead_of_running_ahead_of_it_to_the_mission_end():
    # An intruder 14 m behind on the path, 1.2 m/s faster than the 1.5 m/s mission. Without yielding the ownship
    # runs ahead of it (the pass boost and the faster path candidates keep it conflict-free) until the mission ends,
    # and has to step aside there with the intruder still behind it.
    P0, H0 = _fly_delayed({"yield_overtaking": False}, [-14.0, 0.3, 10.0], [2.7, 0.0, 0.0], 1.5, 40.0)
    ahead0 = -14.0 + 2.7 * 39.9 - P0[-1, 0]
    assert H0.min() > 4.0 and abs(P0[-1, 1]) > 4.0 and ahead0 < 4.0
    # Yielding (the default), it steps out of the intruder's lane, stops while it passes and is back on the path
    # within 20 s.
    P, H = _fly_delayed({}, [-14.0, 0.3, 10.0], [2.7, 0.0, 0.0], 1.5, 40.0)
    assert H.min() > 4.0
    off = np.flatnonzero(np.abs(P[:, 1]) > 0.5)
    assert off.size and off[-1] * 0.1 < 20.0 and abs(P[-1, 1]) < 0.1 and np.abs(P[:, 2] - 10.0).max() < 0.5
    assert -14.0 + 2.7 * 39.9 - P[-1, 0] > 20.0  # the intruder is well ahead, gone on its way
    assert np.abs(P[:, 1]).max() < 7.0


def test_the_lane_cost_charges_only_the_shortfall_from_the_yielded_intruders_lane():
    from saa_guidance.config import AvoidanceVolumes, PredictiveConfig
    from saa_guidance.predictive import _lane_cost, _lane_distance

    cfg = PredictiveConfig(yield_lane_weight=2.0)
    taus = np.arange(0.0, 2.01, 0.5)
    tr = _track([0.0, 0.0, 10.0], [2.0, 0.0, 0.0], sigma_p=0.0, sigma_v=0.0)
    mu, need = _lane_distance([tr], 0, taus, AvoidanceVolumes(), cfg)
    assert np.allclose(need, 4.0 * (1.0 + cfg.wc_buffer))  # no sigma: well clear with its buffer
    # Candidate paths 0, 2 and 6 m beside the lane (along the path direction +x), anywhere along it.
    own = np.stack([mu[0] + np.array([7.0, y, 0.0]) for y in (0.0, 2.0, 6.0)])
    cost = _lane_cost(own, mu, need, [1.5, 0.0, 0.0], cfg)
    assert np.allclose(cost, 2.0 * np.array([4.6**2, 2.6**2, 0.0]))


def test_the_lane_cost_steps_out_of_a_slower_intruders_lane_and_gets_past_sooner():
    # A slow intruder (0.5 m/s) 14 m ahead on the path of a 2 m/s mission. Without the lane cost the cheapest
    # conflict-free escape creeps sideways while passing (off the path 5.7-14.3 s); paying for staying in the
    # intruder's lane, the ownship steps out at once, passes and is back 2.5 s sooner, further from it.
    P0, H0 = _fly_delayed({"pass_lane": False}, [14.0, 0.2, 10.0], [0.5, 0.0, 0.0], 2.0, 40.0)
    P1, H1 = _fly_delayed({"pass_lane": True}, [14.0, 0.2, 10.0], [0.5, 0.0, 0.0], 2.0, 40.0)
    off0, off1 = (np.flatnonzero(np.abs(P[:, 1]) > 0.5) for P in (P0, P1))
    assert H0.min() > 4.0 and H1.min() > H0.min()
    assert (off1[-1] - off1[0]) * 0.1 < (off0[-1] - off0[0]) * 0.1 - 1.5
    assert abs(P1[-1, 1]) < 0.1 and np.abs(P1[:, 1]).max() < 5.5


def test_a_detection_pair_far_apart_in_time_is_not_acted_on_until_a_third_detection():
    # pair_max_gap_s: two detections 1.2 s apart (two clutter points the tracker associated) are thin evidence;
    # the same pair 0.1 s apart, or a third detection, is acted on.
    p, v = np.array([0.0, 0, 10]), np.array([2.0, 0, 0])

    def reasons(detections_s, gap_s, steps_s):
        g = _straight_guidance({"pair_max_gap_s": gap_s, "reflex_range_m": 0.0})
        out = []
        for k in range(int(round(steps_s / 0.1)) + 1):
            t = k * S // 10
            seen = [d for d in detections_s if d <= k * 0.1 + 1e-9]
            if not seen:
                continue
            last = int(round(seen[-1] * 10)) * S // 10
            q = p + v * 0.1 * k + np.array([5.0, 0.0, 0.0])
            tr = _track(q, [0, 0, 0], t, status="confirmed" if len(seen) >= 2 else "tentative")
            tr = replace(tr, t_last_detection_ns=last)
            out.append(g.step(t, NavState(t, p + v * 0.1 * k, v), [tr], t).reason)
        return out

    assert reasons([0.0, 1.2], 0.5, 1.3)[-1] == Reason.FOLLOWING
    assert reasons([0.0, 1.2], 0.0, 1.3)[-1] == Reason.AVOIDING  # off: acted on at the second detection
    assert reasons([0.0, 0.1], 0.5, 0.2)[-1] == Reason.AVOIDING
    assert reasons([0.0, 1.2, 1.3], 0.5, 1.3)[-1] == Reason.AVOIDING
