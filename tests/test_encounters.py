"""The encounter battery: generation, the kinematic feasibility envelope, closed-loop flights through the real
detection model, tracker and ArduCopter model, the saa-eval command and its outputs."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from eval.encounters import (
    KINDS,
    POLICIES,
    EncounterConfig,
    EncounterSpec,
    SimpleCVTracker,
    _path_distance,
    aggregate,
    feasibility,
    generate_encounters,
    load_uav_tracks,
    run_all_policies,
    run_battery,
    run_encounter,
)
from hw.errors import ConfigError, ReaderError
from saa_guidance.config import GuidanceConfig
from saa_perception.types import Detection


def _head_on(v_own: float, v_int: float, target: str = "phantom4", t_cpa: float = 10.0, after: float = 10.0):
    t = np.arange(int(round((t_cpa + after) / 0.1)) + 1) * 0.1
    cpa = np.array([v_own * t_cpa, 0.0, 10.0])
    intruder = cpa + (t - t_cpa)[:, None] * np.array([-v_int, 0.0, 0.0])
    wp = np.array([[0, 0, 10.0], [v_own * (t_cpa + after + 5), 0, 10.0]])
    return EncounterSpec(index=0, kind="head_on", target=target, seed=3, own_speed_mps=v_own, waypoints_m=wp,
                         intruder_m=intruder, t_cpa_s=t_cpa, closing_speed_nominal_mps=v_own + v_int)


def test_generation_is_reproducible_and_covers_every_kind():
    a = generate_encounters(80, 5)
    b = generate_encounters(80, 5)
    assert [s.kind for s in a] == [s.kind for s in b]
    np.testing.assert_array_equal(a[17].intruder_m, b[17].intruder_m)
    assert {s.kind for s in a} == set(KINDS) - {"real_track"}  # no real tracks given
    cfg = EncounterConfig()
    for s in a:  # at the nominal CPA time the intruder is at the ownship's nominal position plus the drawn miss
        t = np.arange(len(s.intruder_m)) * cfg.dt_s
        at = np.array([np.interp(s.t_cpa_s, t, s.intruder_m[:, i]) for i in range(3)])
        off = at - np.array([s.own_speed_mps * s.t_cpa_s, 0.0, cfg.altitude_m])
        assert abs(off[0]) < 0.02 and abs(off[1]) <= cfg.miss_h_max_m + 0.02 and abs(off[2]) <= cfg.miss_v_max_m + 0.02
    with pytest.raises(ConfigError, match="unknown kind"):
        generate_encounters(3, 0, EncounterConfig(kind_weights={"loop": 1.0}))


def test_feasibility_follows_the_kinematic_definition():
    g = GuidanceConfig()
    own = np.c_[np.linspace(0, 20, 201), np.zeros(201), np.full(201, 10.0)]
    slow = own + np.c_[np.linspace(15, -5, 201), np.zeros(201), np.zeros(201)]  # closing at 1 m/s
    f = feasibility(own, slow, "phantom4", 0.1, g, 3)
    assert f["feasible"] and f["reason"] == "ok"
    assert f["closing_speed_mps"] == pytest.approx(1.0, abs=1e-6)
    assert f["required_range_m"] == pytest.approx(1.0 * 0.5 + 1.0 / 5.0 + 2.0)
    # the jerk-aware envelope beside it: the jerk ramp's lag v_c a_max / (2 j_max) = 1 x 2.5 / 10 m more
    assert f["required_range_jerk_m"] == pytest.approx(f["required_range_m"] + 0.25)
    assert f["feasible_jerk"] == (f["detect_range_m"] >= f["required_range_jerk_m"])
    assert 4.0 < f["detect_range_m"] < 7.0  # co-altitude Phantom: only the +-1 deg beams reach it
    fast = own + np.c_[np.linspace(60, -60, 201), np.zeros(201), np.zeros(201)]  # closing at 6 m/s
    f = feasibility(own, fast, "phantom4", 0.1, g, 3)
    assert not f["feasible"] and f["reason"] == "detected too late for the closing speed"
    assert f["required_range_m"] == pytest.approx(6 * 0.5 + 36 / 5.0 + 2.0)
    f = feasibility(own, slow, "tello", 0.1, g, 3)
    assert not f["feasible"] and f["reason"] == "never detectable"


def test_closed_loop_head_on_at_low_closing_speed_predictive_keeps_well_clear_unequipped_collides():
    # 14 s after the CPA: with the full 0.5 s sensing-to-actuation latency simulated (session 3) the 6 m
    # avoidance and its hand-back take longer than the 10 s this test used to allow. 24 s since session 5: the
    # offset cost (PredictiveConfig.offset_weight 0.5) makes it side-step this slow (1.3 m/s closing) head-on
    # intruder slowly, 4.6 m instead of 6.5 m off the path but 27 s off it instead of 15 s; since session 6 (the
    # well-clear buffer and the lead on the return) 5.1 m off it for 12.7 s; since session 7 (the pass boost, the
    # return at the ownship's own speed) 5.2 m for 10.0 s
    spec = _head_on(1.0, 0.3, after=24.0)
    cfg = EncounterConfig()
    res = {p: run_encounter(spec, p, cfg) for p in ("none", "predictive")}
    assert res["none"]["contact"] and res["none"]["nmac"]
    assert not res["predictive"]["lowc"] and not res["predictive"]["nmac"]
    assert res["predictive"]["min_sep_h_m"] >= 4.0
    assert res["predictive"]["returned"]  # back within 0.5 m of the path before the end
    # The vehicle's jerk (10 Hz, from the autopilot model's velocity) within the limit. The setpoint stream itself
    # is not: while avoiding it leads the jerk-limited reference to undo the autopilot's own shaping lag
    # (PredictiveConfig.autopilot_lead_s); without the lead it is the shaped reference.
    assert res["predictive"]["peak_jerk_mps3"] <= 5.0
    plain = run_encounter(spec, "predictive", cfg, GuidanceConfig.from_mapping({"predictive": {"autopilot_lead_s": 0}}))
    assert plain["peak_cmd_jerk_mps3"] <= 5.0 + 1e-6 and plain["peak_jerk_mps3"] <= 5.0
    assert res["predictive"]["frac_holding"] == 0.0


def test_leading_the_autopilot_on_the_return_cuts_the_overshoot_past_the_path():
    # The slow head-on above, flown through the fitted ArduCopter model: without the lead on the return re-plan the
    # vehicle lags the spline by the autopilot's shaping delay and swings past the path after the hand-back (a
    # second excursion that lengthens the time to return). With the intruder's first track (2 detections, lost at
    # 4.1 s and re-acquired as a second one) kept pending (pending_memory_min_hits 1), the ownship steps 7.0 m aside
    # and swings 0.85 m past, 0.52 m with the lead (return 11.7 / 10.9 s). Under the default the lost pair is
    # dropped, the step aside is 6.5 m and the swing 0.52 / 0.44 m (return 10.8 / 9.1 s): too small an overshoot
    # to show the lead's effect on it, so the overshoot is tested on the former and the return time on both.
    # Session 27: the follower's feed-forward lead (0.3 -> 0.5 s) tracks the return spline better by itself. The
    # former now swings 0.62 m past, 0.44 m with the lead (return 11.2 / 9.5 s); under the default 0.43 / 0.46 m
    # (9.0 / 9.1 s): there the return lead no longer gains anything, and costs no more than a scan.
    spec = _head_on(1.0, 0.3, after=24.0)
    out = {}
    for pm in (1, None):
        for lead in (False, True):
            pred = {"lead_while_returning": lead} | ({"pending_memory_min_hits": pm} if pm else {})
            r = run_encounter(spec, "predictive", EncounterConfig(), GuidanceConfig.from_mapping({"predictive": pred}),
                              keep_series=True)
            dev, _ = _path_distance(r["series"]["own_m"], r["series"]["nominal_m"])
            after_peak = dev[int(np.argmax(dev)):]
            back = np.flatnonzero(after_peak < 0.5)
            assert back.size and r["returned"] and not r["lowc"] and r["peak_jerk_mps3"] <= 5.0
            out[pm, lead] = (float(after_peak[back[0]:].max()), r["return_time_s"])
    assert out[1, False][0] > 0.55 and out[1, True][0] < 0.75 * out[1, False][0], out
    assert out[1, True][1] < out[1, False][1] - 0.5, out
    assert out[None, True][1] <= out[None, False][1] + 0.15 and max(out[None, False][0], out[None, True][0]) < 0.5, out


def test_the_full_lidar_simulation_senses_through_the_point_cloud_and_the_perception_chain():
    # sensing="lidar": every 10 Hz sweep is ray-cast (28 800 firings, the ownship moving and tilting with its
    # acceleration through it) against the ground and the intruder's box, and the project's segmentation and
    # tracker run on the points. The slow head-on above is resolved through it as through the detection model
    # (6.1 m and 5.2 m of horizontal separation).
    spec = _head_on(1.0, 0.3, after=24.0)
    cfg = EncounterConfig(sensing="lidar")
    res = {p: run_encounter(spec, p, cfg) for p in ("none", "predictive")}
    assert res["none"]["nmac"] and res["none"]["n_detections"] == 0  # unequipped: nothing sensed
    r = res["predictive"]
    assert r["n_detections"] > 20  # detections within 1 m of the intruder, from the points themselves
    assert not r["lowc"] and r["min_sep_h_m"] >= 4.0 and r["returned"] and r["peak_jerk_mps3"] <= 5.0
    with pytest.raises(ConfigError, match="sensing 'lidar' runs the project's perception chain"):
        run_encounter(spec, "predictive", EncounterConfig(sensing="lidar", tracker="simple_cv"))


def _in_trail(v_own: float, v_int: float, t_cpa: float = 20.0, after: float = 25.0):
    """A slower intruder straight ahead on the path, flying along it (the ownship overtakes)."""
    t = np.arange(int(round((t_cpa + after) / 0.1)) + 1) * 0.1
    cpa = np.array([v_own * t_cpa, 0.0, 10.0])
    intruder = cpa + (t - t_cpa)[:, None] * np.array([v_int, 0.0, 0.0])
    wp = np.array([[0, 0, 10.0], [v_own * (t_cpa + after + 5), 0, 10.0]])
    return EncounterSpec(index=0, kind="overtaking", target="phantom4", seed=3, own_speed_mps=v_own, waypoints_m=wp,
                         intruder_m=intruder, t_cpa_s=t_cpa, closing_speed_nominal_mps=v_own - v_int)


def test_a_slow_in_trail_intruder_is_passed_well_clear_instead_of_trailed():
    # 0.7 m/s closing from behind. Without the pass boost the cheapest conflict-free velocity is the intruder's own
    # speed: the ownship trails it on the path for the rest of the flight. With it (the default) the search's
    # reference along-path speed is the mission's + 1.5 m/s, and the ownship steps aside, passes and returns.
    # (At 0.8 m/s closing, as until session 13, the boost-less ownship under the battery's 2-of-15 track
    # confirmation crept past alongside instead, 3.3 m ahead at the end and still off the path.)
    spec = _in_trail(1.5, 0.8)
    out = {}
    for boost in (0.0, None):
        g = GuidanceConfig.from_mapping({"predictive": {"pass_speed_boost_mps": boost}} if boost is not None else {})
        r = run_encounter(spec, "predictive", EncounterConfig(), g, keep_series=True)
        ahead = r["series"]["own_m"][-1, 0] - spec.intruder_m[-1, 0]
        out[boost] = (r, ahead)
    trailed, ahead0 = out[0.0]
    passed, ahead1 = out[None]
    assert ahead0 < 0.0 and not trailed["lowc"]  # still behind it at the end
    assert ahead1 > 4.0  # passed
    assert not passed["lowc"] and passed["returned"] and passed["peak_jerk_mps3"] <= 5.0


def test_slow_encounters_are_passed_instead_of_waited_out_in_front_of_the_intruder(shared_data):
    # Three of the seed-7 battery's longest excursions at the session-9 progress weight (3): two slow overtakes
    # (326, 957) and a real-track intruder (401). With braking or creeping sideways at the mission speed cheaper than
    # a sidestep, the ownship was 17-20 s off the path; at today's weight (7) it steps aside and passes in 10-11 s,
    # still outside well clear (session 12: 11.0 / 10.6 / 9.9 s against 20.1 / 17.5 / 19.3 s). The encounters are
    # chaotic in the tracker's details: session 10 had the slow crossing 37 here, session 11 the overtake 791 and the
    # real track 798; under the tracker's tighter acceleration prior (session 12) those three are back in 10.7-14.0 s
    # at the old weight too.
    specs = generate_encounters(1000, 7, real_tracks=load_uav_tracks(shared_data / "uav_tracks", 0.1))
    old = GuidanceConfig.from_mapping({"predictive": {"progress_weight": 3.0}})
    for i in (326, 957, 401):
        now = run_encounter(specs[i], "predictive", EncounterConfig())
        before = run_encounter(specs[i], "predictive", EncounterConfig(), old)
        assert before["return_time_s"] > 15.0, (i, before["return_time_s"])
        assert now["return_time_s"] < 12.0 and not now["lowc"] and now["returned"], (i, now["return_time_s"])
        assert now["peak_jerk_mps3"] <= 5.0


def test_all_policies_share_one_encounter_and_the_aggregate_keeps_every_encounter():
    cfg = EncounterConfig()
    specs = [_head_on(1.0, 0.3), _head_on(2.5, 3.0)]
    specs[1].index = 1
    rows = run_battery(specs, cfg, workers=1)
    assert [r["index"] for r in rows] == [0, 1]
    assert rows[1]["feasibility"]["feasible"] is False  # 5.5 m/s head-on: too late for a 4-6 m LIDAR
    metrics, report = aggregate(rows)
    # the keys plus the labelled jerk-aware envelope count
    assert set(metrics) == {"policies", "encounters", "feasible", "feasible_jerk_aware"}
    assert (metrics["encounters"], metrics["feasible"]) == (2, 1)
    assert metrics["feasible_jerk_aware"] <= metrics["feasible"]  # the jerk-aware envelope is the stricter one
    assert report["feasible_jerk_aware"]["encounters"] == metrics["feasible_jerk_aware"]
    keys = {"nmac_rate", "lowc_rate", "risk_ratio_nmac", "min_sep_p5_m", "max_dev_p95_m", "return_time_p95_s",
            "peak_jerk_p95_mps3"}
    assert set(metrics["policies"]) == set(POLICIES)
    for p in POLICIES:
        assert set(metrics["policies"][p]) == keys
    assert metrics["policies"]["none"]["nmac_rate"] == 1.0  # both unequipped flights collide, none dropped
    m = metrics["policies"]["predictive"]
    assert m["risk_ratio_nmac"] == pytest.approx(m["nmac_rate"] / metrics["policies"]["none"]["nmac_rate"])
    assert report["feasible"]["encounters"] == 1 and report["infeasible"]["encounters"] == 1
    assert report["feasible"]["predictive"]["nmac_count"] == 0
    # every predictive NMAC gets a hindsight label, the others none
    for r in rows:
        pr = r["results"]["predictive"]
        assert (pr["hindsight"] in ("avoidable", "unavoidable", "never tracked")) == pr["nmac"]
    hs = report["all"]["predictive"]["nmac_hindsight"]
    assert sum(hs.values()) == report["all"]["predictive"]["nmac_count"]
    # the perfect-knowledge check runs only on predictive NMACs inside the envelope (none here); the split counts
    # every predictive NMAC, the ones outside the envelope as "not checked"
    assert all("resolvable_margin" not in r["results"]["predictive"] for r in rows)
    rs = report["all"]["predictive"]["nmac_resolvable"]
    assert rs["not checked"] == report["all"]["predictive"]["nmac_count"]
    assert rs["resolvable"] == rs["unresolvable"] == 0


def test_resolvable_margin_tells_a_resolvable_encounter_from_one_no_setpoint_can_save():
    from eval.encounters import resolvable_margin

    cfg = EncounterConfig()
    spec = _head_on(2.0, 2.0)  # closing at 4 m/s, range 4 (10 - t) m, dead centre
    grid = dict(n_headings=12, speed_fractions=(1.0,))
    # first usable scan at 16 m: a sidestep or a reversal clears the NMAC cylinder with room to spare
    early = resolvable_margin(spec, cfg, None, 60, **grid)
    # at 4.8 m the 0.5 s latency alone eats 2 m of it: no full-authority setpoint clears the cylinder (-0.79; from
    # 8 m one does, just: +0.05, against the envelope formula's 7.2 m at 4 m/s)
    late = resolvable_margin(spec, cfg, None, 88, **grid)
    assert early > 0.5 and late < 0.0
    assert resolvable_margin(spec, cfg, None, 88) < 0.0  # the default, finer grid does not find a way out either
    # the margin counts the nominal flight between the scan and the first setpoint that can act on it: a scan
    # taken inside the NMAC cylinder is unresolvable whatever follows
    assert resolvable_margin(spec, cfg, None, 99, **grid) < -0.5
    with pytest.raises(ValueError, match="detect_step -1 outside"):
        resolvable_margin(spec, cfg, None, -1, **grid)


def test_an_envelope_nmac_of_the_predictive_policy_gets_its_perfect_knowledge_verdict(monkeypatch):
    import eval.encounters as enc

    # The 5.5 m/s head-on is detected too late (the envelope leaves it out); declared feasible from the scan at 6 m,
    # its predictive NMAC is checked, found unresolvable and counted so.
    spec = _head_on(2.5, 3.0)
    real = enc.feasibility
    monkeypatch.setattr(enc, "feasibility", lambda *a, **k: {**real(*a, **k), "feasible": True, "detect_step": 89})
    row = enc.run_all_policies(spec, EncounterConfig())
    pr = row["results"]["predictive"]
    assert pr["nmac"] and pr["resolvable_margin"] < 0.0
    assert "resolvable_margin" not in row["results"]["potential_field"]
    _, report = enc.aggregate([row])
    assert report["feasible"]["predictive"]["nmac_resolvable"] == {"resolvable": 0, "unresolvable": 1,
                                                                   "not checked": 0}


def test_ray_is_optional_and_says_so_in_one_line(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):  # this machine may have ray; the message for one without it is what counts
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ConfigError, match="--ray needs the optional 'ray' package, which is not installed"):
        run_battery([_head_on(1.0, 0.3)], EncounterConfig(), ray_address="local")


def test_fallback_tracker_confirms_a_straight_track_with_its_velocity():
    trk = SimpleCVTracker()
    rng = np.random.default_rng(1)
    out = []
    for k in range(30):
        p = np.array([10.0 - 1.5 * 0.1 * k, 2.0, 10.0]) + rng.normal(0, 0.05, 3)
        out = trk.update(k * 100_000_000, [Detection(k * 100_000_000, p, np.eye(3) * 0.05**2)])
    assert len(out) == 1 and out[0].status == "confirmed"
    np.testing.assert_allclose(out[0].velocity_mps, [-1.5, 0, 0], atol=0.3)
    with pytest.raises(ConfigError, match="time must increase"):
        trk.update(0, [])


def test_the_battery_tracker_confirms_an_intruder_seen_only_on_scattered_scans():
    """At 8-11 m a small drone falls between the VLP-16's 2 deg beams on most scans (seed-7 encounter 576: one
    detection at 12.8 m, one at 9.4 m, none between). A second detection 0.6 s after the first must confirm the
    track, with the velocity the two give: the battery's 2 of 15 scans (1.5 s, the tracker's coasting time) does;
    2 of 5 deleted the first tentative track before the second detection came, and the intruder was first tracked
    at 5.6 m."""
    from eval.encounters import _make_tracker

    def first_confirmed(m_of_n):
        trk, _ = _make_tracker(EncounterConfig(tracker_confirm_m_of_n=m_of_n))
        rng = np.random.default_rng(4)
        for k in range(19):
            t_ns = k * 100_000_000
            p = np.array([12.0 - 3.0 * 0.1 * k, 0.0, 10.0])
            dets = [Detection(t_ns, p + rng.normal(0, 0.05, 3), np.eye(3) * 0.05**2)] if k % 6 == 0 else []
            confirmed = [tr for tr in trk.update(t_ns, dets) if tr.confirmed]
            if confirmed:
                return k, confirmed[0]
        return None, None

    assert EncounterConfig().tracker_confirm_m_of_n == (2, 15)
    k, tr = first_confirmed((2, 15))
    assert k == 6
    assert abs(tr.velocity_mps[0] + 3.0) < 0.6 and abs(tr.velocity_mps[1]) < 0.6
    assert first_confirmed((2, 5)) == (None, None)


def test_a_camera_that_confirms_makes_the_battery_act_on_the_first_detection():
    """The battery's camera model (EncounterConfig.camera): with every intruder detection in view confirmed, the
    track is confirmed on its first detection and the predictive policy starts avoiding earlier; a camera that
    confirms nothing flies exactly the no-camera encounter (its draws do not touch the LIDAR's)."""
    from saa_perception.detection_model import CameraModelConfig

    spec = _head_on(2.0, 2.0, t_cpa=6.0, after=6.0)

    def first_avoiding(cam):
        r = run_encounter(spec, "predictive", EncounterConfig(camera=cam), keep_series=True)
        return next(k for k, x in enumerate(r["series"]["reasons"]) if x != "following"), r

    k0, r0 = first_avoiding(None)
    k1, r1 = first_avoiding(CameraModelConfig(p_confirm_true=1.0, p_confirm_false=0.0))
    assert k1 + 10 < k0  # 4 m/s closing: 2.1 s against 4.5 s here
    assert r1["min_sep_h_m"] > max(r0["min_sep_h_m"], 2.0)
    _, r2 = first_avoiding(CameraModelConfig(p_confirm_true=0.0, p_confirm_false=0.0))
    np.testing.assert_array_equal(r2["series"]["own_m"], r0["series"]["own_m"])
    assert r2["n_detections"] == r0["n_detections"]


def test_uav_track_glitches_and_thrown_stamps_are_left_out_and_counted(tmp_path):
    # before: a motion-capture glitch sample (1e30 m) was resampled into the track, so an encounter could put the
    # intruder there, and what the track reader left out was not said
    from hw.recording import SkipCounter

    d = tmp_path / "tracks"
    d.mkdir()
    rows = ["secs,nsecs,x,y,z"] + [f"{100 + k // 100},{(k % 100) * 10_000_000},{0.01 * k},0,1" for k in range(300)]
    (d / "a.csv").write_text("\n".join(rows) + "\n")
    clean = load_uav_tracks(d, 0.1)["a"]
    rows[151] = "101,500000000,1e30,0,1"
    rows[201] = "7300,0,2.0,0,1"  # its stamp two hours ahead
    (d / "a.csv").write_text("\n".join(rows) + "\n")
    sk = SkipCounter()
    got = load_uav_tracks(d, 0.1, sk)["a"]
    assert sk == {("a.csv", "motion-capture glitch samples (faster than 20 m/s against their neighbours)"): 1,
                  ("a.csv", "samples with a stamp far off their neighbours"): 1}
    assert np.abs(got).max() < 10.0
    np.testing.assert_allclose(got, clean, atol=1e-9)  # both holes bridged by the neighbours on a straight line


def test_uav_track_csv_round_trip_and_bad_header(tmp_path):
    d = tmp_path / "tracks"
    d.mkdir()
    rows = ["rosbagTimestamp,secs,nsecs,x,y,z"] + [f"0,{100 + k // 100},{(k % 100) * 10_000_000},{0.01 * k},0,1"
                                                   for k in range(300)]
    (d / "a.csv").write_text("\n".join(rows) + "\n")
    tr = load_uav_tracks(d, 0.1)
    assert list(tr) == ["a"]
    assert tr["a"].shape[1] == 3 and len(tr["a"]) == 30
    np.testing.assert_allclose(np.diff(tr["a"][:, 0]), 0.1, atol=1e-9)  # 1 m/s resampled at 10 Hz
    (d / "b.csv").write_text("secs,nsecs,x,y\n1,0,0,0\n")
    with pytest.raises(ReaderError, match=r"b.csv: missing column\(s\) z \(expected secs,nsecs,x,y,z\)"):
        load_uav_tracks(d, 0.1)
    (d / "b.csv").write_text("secs,nsecs,x,y,z\n1,0,0,0,\n")  # track-eval's reader: bad fields are named
    with pytest.raises(ReaderError, match=r"b.csv, line 2, column z: empty"):
        load_uav_tracks(d, 0.1)
    with pytest.raises(FileNotFoundError, match="uav_tracks folder not found"):
        load_uav_tracks(tmp_path / "nope")


def test_real_drone_tracks_load_as_intruder_paths(shared_data):
    tracks = load_uav_tracks(shared_data / "uav_tracks", 0.1)
    assert len(tracks) == 12
    for xyz in tracks.values():
        speed = np.linalg.norm(np.diff(xyz, axis=0), axis=1) / 0.1
        assert len(xyz) > 200 and np.percentile(speed, 99) < 8.0  # small indoor drones
    specs = generate_encounters(40, 2, real_tracks=tracks)
    real = [s for s in specs if s.kind == "real_track"]
    assert real and all(s.detail in tracks for s in real)
    r = run_all_policies(real[0], EncounterConfig())
    assert set(r["results"]) == set(POLICIES)


def test_saa_eval_command_writes_metrics_report_and_plots(tmp_path):
    from eval.cli import app

    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["saa-eval", "--encounters", "3", "--seed", "4", "--out", str(out), "--workers", "1",
                                   "--examples", "1", "--tracks", str(tmp_path / "none")])
    assert isinstance(res.exception, FileNotFoundError)  # an explicit tracks folder must exist
    res = CliRunner().invoke(app, ["saa-eval", "--encounters", "3", "--seed", "4", "--out", str(out), "--workers", "1",
                                   "--examples", "1"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["encounters"] == 3
    assert set(metrics) == {"policies", "encounters", "feasible", "feasible_jerk_aware"}
    for f in ("report.json", "encounters.csv", "config.yaml", "separation_hist.png", "examples.png",
              "feasibility_envelope.png"):
        assert (out / f).is_file(), f
    assert len((out / "encounters.csv").read_text().strip().splitlines()) == 1 + 3 * len(POLICIES)
    # --only reruns one encounter of the same draw: the same index and the same result as in the full battery
    one = tmp_path / "one"
    res = CliRunner().invoke(app, ["saa-eval", "--encounters", "3", "--seed", "4", "--out", str(one), "--workers", "1",
                                   "--examples", "0", "--only", "1"])
    assert res.exit_code == 0, res.output
    lines = (one / "encounters.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + len(POLICIES) and all(line.startswith("1,") for line in lines[1:])
    full = [line for line in (out / "encounters.csv").read_text().strip().splitlines() if line.startswith("1,")]
    assert lines[1:] == full


def test_bench_encounters_times_serial_against_parallel_and_finds_them_identical(monkeypatch):
    import eval.encounters as enc
    from eval.cli import app
    from eval.cli_saa import _same

    res = CliRunner().invoke(app, ["bench", "encounters", "--encounters", "2", "--workers", "2"])
    assert res.exit_code == 0, res.output
    assert "serial (baseline)" in res.output and "2 processes" in res.output
    assert "rows of the parallel run are identical to the serial run's" in res.output
    # the comparison itself: NaN equals NaN, arrays compare element-wise, any other difference counts
    a = {"x": float("nan"), "y": [1, np.array([0.5, np.nan])], "z": "ok"}
    assert _same(a, {"x": float("nan"), "y": [1, np.array([0.5, np.nan])], "z": "ok"})
    assert not _same(a, {"x": float("nan"), "y": [1, np.array([0.5, 0.0])], "z": "ok"})
    assert not _same(a, {"x": 0.0, "y": [1, np.array([0.5, np.nan])], "z": "ok"})
    assert not _same(a, {"x": float("nan"), "y": [1], "z": "ok"})
    # a parallel run that comes back different is an error, not a figure (stand-in rows: nothing is flown)
    calls = []

    def run_battery(specs, *a, **k):
        calls.append(k.get("workers"))
        return [{"index": s.index, "min_sep_m": 2.0 if len(calls) == 1 else 1.9} for s in specs]

    monkeypatch.setattr(enc, "run_battery", run_battery)
    res = CliRunner().invoke(app, ["bench", "encounters", "--encounters", "2", "--workers", "2"])
    assert res.exit_code != 0 and "differ from the serial run's" in str(res.exception)


def test_saa_eval_rejects_a_bad_config_before_flying(tmp_path):
    from eval.cli import app

    cfg = tmp_path / "c.yaml"
    cfg.write_text("guidance:\n  volumes:\n    nmac_h_m: 9.0\n")
    res = CliRunner().invoke(app, ["saa-eval", "--encounters", "2", "--out", str(tmp_path / "o"), "--config", str(cfg)])
    assert isinstance(res.exception, ConfigError)
    assert "need contact_m <= nmac_h_m <= well_clear_h_m" in str(res.exception)
    cfg.write_text("guidanse: {}\n")
    res = CliRunner().invoke(app, ["saa-eval", "--encounters", "2", "--out", str(tmp_path / "o"), "--config", str(cfg)])
    assert isinstance(res.exception, ConfigError) and "unknown section(s) ['guidanse']" in str(res.exception)
    res = CliRunner().invoke(app, ["saa-eval", "--encounters", "2", "--out", str(tmp_path / "o"), "--only", "0,5"])
    assert isinstance(res.exception, ConfigError) and "--only: indices must be in 0..1, got '0,5'" in str(res.exception)
    res = CliRunner().invoke(app, ["saa-eval", "--encounters", "2", "--out", str(tmp_path / "o"), "--sensing", "laser"])
    assert isinstance(res.exception, ConfigError)
    assert str(res.exception) == "defaults: encounters: sensing: Input should be 'detection_model' or 'lidar'"
    # broken YAML and a top level that is not a mapping: one line each, as every other config file
    for text, msg in (("guidance: [\n", "not valid YAML at line 2, column 1: expected the node content"),
                      ("- guidance\n", "expected a mapping of config fields at the top level, got a list")):
        cfg.write_text(text)
        res = CliRunner().invoke(app, ["saa-eval", "--encounters", "2", "--out", str(tmp_path / "o"), "--config",
                                       str(cfg)])
        assert isinstance(res.exception, ConfigError) and msg in str(res.exception)
        assert "\n" not in str(res.exception)
    assert not (tmp_path / "o").exists()


def test_the_simulated_sensing_to_actuation_latency_is_the_guidance_latency():
    # An intruder pops up 6 m ahead at t0 (before that it is far outside the sensor's range): the predictive
    # ownship's motion first differs from the unequipped one's 0.5 s (GuidanceConfig.latency_s) after the scan that
    # sees it, not earlier: scan -> tracker output 0.2 s -> setpoint -> link 0.25 s -> autopilot delay 0.05 s.
    cfg = EncounterConfig(clutter=False)
    v_own, t0 = 1.0, 3.0
    t = np.arange(121) * 0.1
    own_nom = np.c_[v_own * t, np.zeros_like(t), np.full_like(t, 10.0)]
    intruder = own_nom + np.array([6.0, 0.3, 0.0]) - (t - t0)[:, None] * np.array([1.0, 0.0, 0.0])
    intruder[t < t0 - 1e-9] = own_nom[t < t0 - 1e-9] + np.array([0.0, 300.0, 0.0])
    wp = np.array([[0, 0, 10.0], [40.0, 0, 10.0]])
    spec = EncounterSpec(index=0, kind="head_on", target="phantom4", seed=1, own_speed_mps=v_own, waypoints_m=wp,
                         intruder_m=intruder, t_cpa_s=t0 + 3.0, closing_speed_nominal_mps=2.0)
    runs = {p: run_encounter(spec, p, cfg, keep_series=True)["series"] for p in ("none", "predictive")}
    diff = np.linalg.norm(runs["predictive"]["own_m"] - runs["none"]["own_m"], axis=1)
    k = int(np.argmax(diff > 1e-9))
    assert diff.max() > 0.1  # it did react
    lat = GuidanceConfig().latency_s
    assert t[k] > t0 + lat - 1e-9  # never before the latency has passed ...
    assert t[k] <= t0 + lat + 0.1 + 0.3 + 1e-9  # ... and within one step (and a missed scan or two) after it
    cmd_diff = np.linalg.norm(runs["predictive"]["cmd_mps"] - runs["none"]["cmd_mps"], axis=1)
    assert t[int(np.argmax(cmd_diff > 1e-9))] >= t0 + EncounterConfig().sensing_delay_s - 1e-9


def test_return_time_is_the_longest_excursion_not_first_to_last_exit():
    # A 0.6 m blip at 1-1.5 s, back on the path for 8 s, then a 5 s avoidance: the time to return is 5 s (the longest
    # excursion), not the 14 s from the blip to the end of the avoidance; a re-exit within return_settle_s of a
    # rejoin belongs to the same return.
    from eval.encounters import _metrics
    from saa_guidance.spline import CubicSplineTrajectory

    cfg = EncounterConfig()
    t = np.arange(251) * 0.1
    own = np.c_[t * 1.0, np.zeros_like(t), np.full_like(t, 10.0)]
    own[(t >= 1.0) & (t < 1.5), 1] = 0.6
    own[(t >= 10.0) & (t < 15.0), 1] = 3.0
    spec = _head_on(1.0, 0.3)
    spec.intruder_m = own + np.array([0.0, 50.0, 0.0])
    mission = CubicSplineTrajectory.from_waypoints(np.array([[0, 0, 10.0], [30.0, 0, 10.0]]), 1.0,
                                                   start_velocity_mps=np.array([1.0, 0, 0]))
    z = np.zeros_like(own)
    m = _metrics(spec, own, z, z, z, ["following"] * len(t), mission, GuidanceConfig(), cfg)
    assert m["return_time_s"] == pytest.approx(5.0, abs=1e-9) and m["returned"]
    own[(t >= 15.5) & (t < 16.0), 1] = 0.7  # settling: 0.5 s back on the path, out again for 0.5 s
    m = _metrics(spec, own, z, z, z, ["following"] * len(t), mission, GuidanceConfig(), cfg)
    assert m["return_time_s"] == pytest.approx(6.0, abs=1e-9)


def test_hindsight_margin_tells_an_avoidable_probe_from_one_that_came_too_late():
    from eval.encounters import hindsight_best_margin

    g = GuidanceConfig()
    p, v = np.array([0.0, 0.0, 10.0]), np.array([2.0, 0.0, 0.0])
    probe = (0, p, v, v.copy(), v.copy(), 0.5)
    t = np.arange(100)[:, None] * 0.1
    # an intruder hovering 1.5 m ahead: inside NMAC before any command can act, whatever the guidance picks
    close = np.tile([1.5, 0.0, 10.0], (100, 1))
    assert hindsight_best_margin(g, probe, close, 0.1) < 0.0
    # the same intruder 12 m ahead: stopping or stepping aside keeps it outside NMAC (the nominal would not)
    far = np.tile([12.0, 0.0, 10.0], (100, 1))
    assert hindsight_best_margin(g, probe, far, 0.1) > 0.0
    # a head-on at 6 m/s closing from 8 m: the jerk ramp and latency leave no escape
    head_on = np.array([8.0, 0.0, 10.0]) + t * np.array([-4.0, 0.0, 0.0])
    assert hindsight_best_margin(g, probe, head_on, 0.1) < 0.0


def test_saa_eval_refuses_a_negative_seed_before_writing(tmp_path, monkeypatch, capsys):
    # before: "ValueError: expected non-negative integer" from numpy, with out/config.yaml already written
    from tests.test_cli_bad_input import run_saa

    for args in (("saa-eval", "--encounters", "1", "--seed=-1", "--workers", "1", "--out", tmp_path / "o"),
                 ("bench", "encounters", "--encounters", "1", "--seed", "-2")):
        code, _, err = run_saa(monkeypatch, capsys, *args)
        assert code == 2 and "Invalid value for '--seed': Input should be greater than or equal to 0" in err, err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    ("yaml_text", "message"),
    [
        # before: "ValueError: high - low < 0" tracebacks from rng.uniform, after config.yaml was written
        ("own_speed_mps: [3.0, 1.0]", "own_speed_mps: expected (low, high) with 0 < low <= high, m/s, "
                                      "got (3.0, 1.0)"),
        ("own_speed_mps: [-1, -2]", "own_speed_mps: expected (low, high) with 0 < low <= high, m/s, "
                                    "got (-1.0, -2.0)"),
        ("intruder_speed_mps: [2, 0.5]", "intruder_speed_mps: expected (low, high) with 0 <= low <= "
                                         "high, m/s, got (2.0, 0.5)"),
        # before: "ValueError: a cannot be empty unless no samples are taken" from rng.choice
        ("crossing_angles_deg: []\n  kind_weights: {crossing: 1}",
         "(root): crossing_angles_deg is empty but kind_weights gives crossing the weight 1: list at "
         "least one angle, or weight crossing 0"),
        # before: accepted, and a battery that drew no crossing ran; one that did crashed
        ("crossing_angles_deg: []", "crossing_angles_deg is empty but kind_weights gives crossing the weight 0.3"),
        # before: one line that named neither field, after config.yaml was written
        ("kind_weights: {head_on: -1}", "kind_weights: weights must be >= 0 with a positive sum, got "
                                        "{'head_on': -1.0}"),
        ("kind_weights: {head_on: 0, crossing: 0}", "kind_weights: weights must be >= 0 with a "
                                                    "positive sum"),
        # before: "unknown target 'boeing747'" from inside the battery, after config.yaml was written
        ("target_weights: {boeing747: 1}", "target_weights: unknown target(s) ['boeing747'] (known: "
                                           "phantom4, mavic, tello)"),
        ("target_weights: {tello: 0}", "target_weights: weights must be >= 0 with a positive sum"),
        ("tracker_confirm_m_of_n: [3, 2]", "tracker_confirm_m_of_n: expected (M, N) with 1 <= M <= N, "
                                           "got (3, 2)"),
        ("altitude_m: -5", "altitude_m: Input should be greater than 0"),
        ("altitude_m: .nan", "altitude_m: must be finite, got nan"),
    ],
)
def test_saa_eval_config_fields_the_draw_cannot_use_are_named(tmp_path, monkeypatch, capsys, yaml_text, message):
    from tests.test_cli_bad_input import one_error

    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"encounters:\n  {yaml_text}\n")
    line = one_error(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--workers", "1", "--config", cfg,
                     "--out", tmp_path / "o")
    assert line.startswith(f"saa: error: {cfg}: encounters: ") and message in line, line
    assert not (tmp_path / "o").exists()


def test_an_empty_crossing_list_is_fine_when_crossings_are_not_drawn():
    cfg = EncounterConfig(crossing_angles_deg=(), kind_weights={"head_on": 1.0, "crossing": 0.0},
                          intruder_speed_mps=(0.0, 0.0))
    assert {s.kind for s in generate_encounters(20, 0, cfg)} == {"head_on"}


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_ray_address_that_does_not_answer_fails_in_bounded_time(monkeypatch, capfd):
    # before: ray.init retried for minutes (past 60 s in the audit) on an address with no cluster
    import socket
    import sys
    import threading
    import types

    from eval.distributed import RayUnavailable, connect_ray

    port = _closed_port()
    with pytest.raises(RayUnavailable, match=rf"^cannot reach Ray at '127.0.0.1:{port}': nothing answers at "
                                             rf"127.0.0.1:{port} \(Connection refused\)$"):
        connect_ray(f"127.0.0.1:{port}")
    with pytest.raises(RayUnavailable, match=r"--ray: expected 'local', 'auto', HOST:PORT or ray://HOST:PORT, got "
                                             r"'head:x'"):
        connect_ray("head:x")
    # something listens but never answers as Ray: a stand-in ray.init that blocks, as the real one does there
    release = threading.Event()
    glog = b"[2026-12-25 03:34:13,753 W 3046 3051] rpc_client.h:153: Failed to connect to GCS at address x within 5 s\n"

    def blocks(**kw):  # Ray's C++ core writes its retries to file descriptor 2 while it blocks
        os.write(2, glog + b"something else on stderr\n")
        release.wait(30)

    fake = types.SimpleNamespace(is_initialized=lambda: False, init=blocks)
    monkeypatch.setitem(sys.modules, "ray", fake)
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        addr = f"ray://127.0.0.1:{srv.getsockname()[1]}"
        with pytest.raises(RayUnavailable, match=rf"^cannot reach Ray at '{addr}': no Ray cluster answered within "
                                                 r"0.3 s$"):
            connect_ray(addr, timeout_s=0.3)
    release.set()
    # before: Ray's "Failed to connect to GCS" lines came first; now only the error (other output is kept)
    assert capfd.readouterr().err == "something else on stderr\n"
    fake.init = lambda **kw: os.write(2, glog)  # a cluster that answers: its log lines are not held back
    assert connect_ray("auto") is True and capfd.readouterr().err == glog.decode()
    # a stand-in that fails at once: its error, on one line
    fake.init = lambda **kw: (_ for _ in ()).throw(ConnectionError("Could not find any running Ray\ninstance."))
    with pytest.raises(RayUnavailable, match=r"^cannot reach Ray at 'auto': Could not find any running Ray instance.$"):
        connect_ray("auto")


def test_saa_eval_leaves_no_run_folder_when_it_cannot_finish(tmp_path, monkeypatch, capsys):
    # before: out/config.yaml was written first, so a failed or interrupted run left a folder that looked like one
    import eval.encounters as enc
    from hw.errors import SaaError
    from tests.test_cli_bad_input import one_error, run_saa

    out = tmp_path / "o"
    port = _closed_port()
    assert one_error(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--ray", f"127.0.0.1:{port}", "--out",
                     out) == f"saa: error: cannot reach Ray at '127.0.0.1:{port}': nothing answers at 127.0.0.1:{port} " \
                             "(Connection refused)"
    assert not out.exists()

    def broken(*a, **k):
        raise SaaError("battery failed")

    monkeypatch.setattr(enc, "run_battery", broken)
    code, _, err = run_saa(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--workers", "1", "--out", out)
    assert code == 1 and err.strip().endswith("saa: error: battery failed") and "Traceback" not in err, err
    assert not out.exists()

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(enc, "run_battery", interrupted)
    code, _, _ = run_saa(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--workers", "1", "--out", out)
    assert code != 0 and not out.exists()  # click: "Aborted!"
    # an earlier run's folder keeps its files, its config.yaml included, untouched
    out.mkdir()
    (out / "config.yaml").write_text("old: run\n")
    run_saa(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--workers", "1", "--out", out)
    assert (out / "config.yaml").read_text() == "old: run\n"
    # paths that are files, named as such (before: "tracks folder not found", a FileExistsError traceback)
    f = tmp_path / "f"
    f.write_text("")
    assert one_error(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--tracks", f, "--out", out) == (
        f"saa: error: --tracks {f}: not a folder (expected a folder of *.csv drone tracks)"
    )
    assert one_error(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--out", f) == (
        f"saa: error: --out {f}: is a file, not a folder"
    )


def test_saa_eval_without_ray_installed_says_so_before_writing(tmp_path, monkeypatch, capsys):
    import sys

    from tests.test_cli_bad_input import one_error

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, as on a machine without it
    for address in ("local", "auto"):
        assert one_error(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--ray", address, "--out",
                         tmp_path / "o") == "saa: error: --ray needs Ray: pip install 'saa[ray]'"
    assert not (tmp_path / "o").exists()


def test_return_p95_counts_an_ownship_still_away_at_the_end_as_never_returned():
    # before: an encounter that ended with the ownship still off the path entered the p95 at its excursion so far
    # (a lower bound), which understated the p95 of the policy that is still away most often
    from eval.encounters import _p_censored, _policy_stats

    def row(ret_s, returned):
        return {"results": {"predictive": dict(nmac=False, lowc=False, min_sep_m=5.0, max_dev_m=1.0,
                                               return_time_s=ret_s, returned=returned, peak_jerk_mps3=1.0)}}

    back = [row(float(k), True) for k in range(1, 41)]  # 1..40 s, all back on the path
    assert _policy_stats(back, "predictive", None)["return_time_p95_s"] == pytest.approx(np.percentile(
        np.arange(1.0, 41.0), 95))
    # two short excursions still running at the end (2 s so far): counted as never returned, they move the p95 up
    # to the next observed times instead of adding two short ones at the bottom
    away = back[:38] + [row(2.0, False), row(2.0, False)]
    p_away = _policy_stats(away, "predictive", None)["return_time_p95_s"]
    assert p_away > np.percentile([r["results"]["predictive"]["return_time_s"] for r in away], 95)
    assert p_away == pytest.approx(_p_censored(list(range(1, 39)) + [np.inf, np.inf], [False] * 40, 95))
    # still away in more than 5 %: the p95 is not bounded by the record (infinite, null in metrics.json)
    assert _policy_stats(back[:30] + [row(2.0, False)] * 10, "predictive", None)["return_time_p95_s"] == np.inf
    assert np.isnan(_p_censored([], [], 95))
