"""Tracking: motion-model maths, the GTSAM chain against a Kalman / RTS reference, the thesis filter as written,
track management, predictions, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from saa_perception.tracking import (
    ConstantJerkChain,
    ConstantVelocityKF,
    ModelBankPredictor,
    ThesisKF,
    TrackerConfig,
    TrackingError,
    build_tracker,
)
from saa_perception.tracking.models import cj_F, cj_Q
from saa_perception.types import Detection

NS = 1_000_000_000


def det(t_s: float, p, sigma: float = 0.2) -> Detection:
    return Detection(
        t_ns=int(round(t_s * NS)), position_world_m=np.asarray(p, float), cov_world_m2=np.eye(3) * sigma**2
    )


# ------------------------------------------------------------------------------------------------ models
def test_constant_jerk_Q_is_the_integral_of_the_propagated_noise():
    T, q = 0.1, 2.5
    s = np.linspace(0.0, T, 4001)
    G = np.array([0.0, 0.0, 0.0, 1.0])
    integrand = np.array([np.outer(cj_F(T - si) @ G, cj_F(T - si) @ G) for si in s])
    num = q * np.trapezoid(integrand, s, axis=0)
    assert np.allclose(cj_Q(T, q), num, rtol=1e-6, atol=1e-18)
    # the field notes' closed form, entry by entry
    assert cj_Q(T, q)[0, 0] == pytest.approx(q * T**7 / 252)
    assert cj_Q(T, q)[0, 3] == pytest.approx(q * T**4 / 24)
    assert cj_Q(T, q)[1, 2] == pytest.approx(q * T**4 / 8)
    ev = np.linalg.eigvalsh(cj_Q(T, q))
    assert ev.max() / ev.min() > 1e10  # the conditioning problem the chain has to solve


def test_transition_composes():
    assert np.allclose(cj_F(0.3) @ cj_F(0.2), cj_F(0.5))


# ------------------------------------------------------------------------------------------------ chain vs KF/RTS
def _kf_rts(dets, q, p0_sigmas=(2.0, 2.0, 5.0)):
    I3 = np.eye(3)
    H = np.zeros((3, 12))
    H[:, :3] = I3
    x = np.zeros(12)
    x[:3] = dets[0].position_world_m
    P = np.zeros((12, 12))
    P[:3, :3] = dets[0].cov_world_m2
    for i, s in enumerate(p0_sigmas, start=1):
        P[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = s**2 * I3
    xs, Ps, xps, Pps, Fs = [x], [P], [None], [None], [None]
    for k in range(1, len(dets)):
        dt = (dets[k].t_ns - dets[k - 1].t_ns) / NS
        F, Q = np.kron(cj_F(dt), I3), np.kron(cj_Q(dt, q), I3)
        x, P = F @ x, F @ P @ F.T + Q
        xps.append(x)
        Pps.append(P)
        Fs.append(F)
        R = np.asarray(dets[k].cov_world_m2)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        x = x + K @ (dets[k].position_world_m - H @ x)
        P = (np.eye(12) - K @ H) @ P
        xs.append(x)
        Ps.append(P)
    sm = [None] * len(dets)
    sm[-1] = xs[-1]
    for k in range(len(dets) - 2, -1, -1):
        C = Ps[k] @ Fs[k + 1].T @ np.linalg.inv(Pps[k + 1])
        sm[k] = xs[k] + C @ (sm[k + 1] - xps[k + 1])
    return np.array(xs), Ps, np.array(sm)


def _window_dets(n=25, seed=4):
    rng = np.random.default_rng(seed)
    t = 1.0 + 0.1 * np.arange(n)
    t[12:] += 0.2  # two missed scans: one motion factor over 0.3 s
    p = np.c_[np.sin(t), 0.5 * t, 0.2 * np.cos(2 * t)] + rng.normal(0, 0.2, (n, 3))
    R = np.array([[0.04, 0.01, 0.0], [0.01, 0.05, 0.0], [0.0, 0.0, 0.03]])  # correlated, as from the range model
    return [
        Detection(t_ns=int(round(ti * NS)), position_world_m=pi, cov_world_m2=R) for ti, pi in zip(t, p, strict=True)
    ]


def test_chain_matches_kalman_filter_and_rts_smoother_to_1e9():
    dets = _window_dets()
    q = 1.0
    p0 = TrackerConfig().p0_sigmas
    chain = ConstantJerkChain(dets[0], q=q, lag_s=100.0, p0_sigmas=p0)  # window holds everything: smoothed == RTS
    filt, Ps, smooth = _kf_rts(dets, q, p0)
    for k in range(1, len(dets)):
        chain.update(dets[k])
        x, P = chain._state()
        assert np.abs(x - filt[k]).max() < 1e-9
        assert np.abs(P - Ps[k]).max() < 1e-9
    t, window = chain.smoothed_window()
    assert np.array_equal(t, [d.t_ns for d in dets])
    assert np.abs(window - smooth).max() < 1e-9


def test_fixed_lag_keeps_only_the_window_and_stays_the_filter():
    dets = _window_dets(40)
    chain = ConstantJerkChain(dets[0], q=1.0, lag_s=1.0)  # the default prior
    filt, _, _ = _kf_rts(dets, 1.0, TrackerConfig().p0_sigmas)
    for d in dets[1:]:
        chain.update(d)
    t, _ = chain.smoothed_window()
    assert (t[-1] - t[0]) / NS <= 1.0 + 0.1 + 1e-9
    assert len(t) < len(dets)
    x, _ = chain._state()
    assert np.abs(x - filt[-1]).max() < 1e-8  # marginalising the old states does not change the filtered one


def test_cholesky_on_this_chain_fails_where_qr_succeeds():
    dets = _window_dets(15)
    with pytest.raises(RuntimeError, match="Indeterminate"):
        chain = ConstantJerkChain(dets[0], q=1.0, lag_s=100.0, factorization="CHOLESKY")
        for d in dets[1:]:
            chain.update(d)


# ------------------------------------------------------------------------------------------------ thesis KF
def test_thesis_filter_is_the_written_equations_per_axis():
    dets = _window_dets(12)
    kf = ThesisKF(dets[0])
    x = np.zeros((3, 4))
    x[:, 0] = dets[0].position_world_m  # x0 = [first position, 0, 0, 0]
    P = [np.diag([0.3, 0.1, 0.2, 0.1]) for _ in range(3)]
    Q, R, H = np.diag([0, 0, 0, 1e-5]), 0.04, np.array([1.0, 0, 0, 0])
    for k in range(1, len(dets)):
        T = (dets[k].t_ns - dets[k - 1].t_ns) / NS
        F = np.array([[1, T, T**2 / 2, T**3 / 6], [0, 1, T, T**2 / 2], [0, 0, 1, T], [0, 0, 0, 1]])  # eq. 4.2
        for a in range(3):
            xa, Pa = F @ x[a], F @ P[a] @ F.T + Q  # 4.7, 4.8
            K = Pa @ H / (H @ Pa @ H + R)  # 4.9
            x[a] = xa + K * (dets[k].position_world_m[a] - H @ xa)  # 4.10
            P[a] = (np.eye(4) - np.outer(K, H)) @ Pa
        kf.update(dets[k])
    est = kf.x.reshape(4, 3).T
    assert np.allclose(est, x, atol=1e-12)
    # its predictions are the full cubic extrapolation
    pos, _, _ = kf.predict_ahead(kf.t_ns, np.array([1.0]))
    assert np.allclose(pos[0], x[:, 0] + x[:, 1] + x[:, 2] / 2 + x[:, 3] / 6)


def test_cv_filter_recovers_a_constant_velocity():
    v = np.array([1.0, -0.5, 0.2])
    dets = [det(0.1 * k, v * 0.1 * k, sigma=0.01) for k in range(100)]
    kf = ConstantVelocityKF(dets[0], q=0.01)
    for d in dets[1:]:
        kf.update(d)
    p, vel, _, _ = kf.estimate(kf.t_ns)
    assert np.allclose(vel, v, atol=0.01)
    pos, _, _ = kf.predict_ahead(kf.t_ns, np.array([1.0]))
    assert np.allclose(pos[0], v * (9.9 + 1.0), atol=0.02)


# ------------------------------------------------------------------------------------------------ management
@pytest.mark.parametrize("kind", ["factor_graph", "thesis_kf", "cv_kf", "hold_last"])
def test_confirm_coast_reacquire_delete(kind):
    tr = build_tracker(TrackerConfig(kind=kind, confirm_m=3, confirm_n=4, max_coast_s=1.0))
    v = np.array([0.5, 0.0, 0.0])
    statuses, sig = [], []
    for k in range(60):
        t = 0.1 * (k + 1)
        seen = not (20 <= k < 25) and k < 40  # a 0.5 s dropout, re-acquired; then lost for good
        ests = tr.step(int(round(t * NS)), [det(t, v * t, sigma=0.05)] if seen else [])
        mine = [e for e in ests if e.track_id == 1]
        statuses.append(mine[0].status if mine else "deleted")
        if mine:
            sig.append(float(np.trace(mine[0].cov_pv[:3, :3])))
    assert statuses[:2] == ["tentative", "tentative"] and statuses[2] == "confirmed"  # 3 of 4
    assert statuses[20:25] == ["coasting"] * 5
    assert sig[24] > sig[20] > sig[19]  # the covariance grows while coasting
    assert statuses[25] == "confirmed"  # re-acquired, same id
    assert statuses[40] == "coasting" and statuses[-1] == "deleted"
    assert all(e.track_id == 1 for e in tr.step(int(61 * 0.1 * NS), [])) is True


@pytest.mark.parametrize("kind", ["factor_graph", "cv_kf"])
def test_a_camera_confirmed_detection_confirms_a_young_track_at_once(kind):
    from dataclasses import replace

    v = np.array([0.5, 0.0, 0.0])
    ts = [0.1 * (k + 1) for k in range(6)]
    seen = [True, True, False, False, True, False]  # the LIDAR sees it on 3 of 6 scans: 3 of 4 never confirms

    def run(cfg, camera_at=(), late=()):
        tr = build_tracker(cfg)
        out = []
        for k, t in enumerate(ts):
            d = [det(t, v * t, sigma=0.05)] if seen[k] else []
            if k in camera_at:
                d = [replace(x, camera_confirmed=True) for x in d]
            ests = tr.step(int(round(t * NS)), d)
            if k in late:  # the verdict on this scan's detection comes after the step
                assert tr.camera_confirm(replace(d[0], camera_confirmed=True)) == 1
            out.append([(e.track_id, e.status) for e in ests])
        return out, tr

    m_of_n = TrackerConfig(kind=kind, confirm_m=3, confirm_n=4)
    plain, _ = run(m_of_n)
    assert plain[0] == [(1, "tentative")] and all(st == "tentative" for s in plain for _, st in s)
    # confirmed on its first detection, when the camera confirms that one
    now, tr = run(m_of_n, camera_at={0})
    assert now[0] == [(1, "confirmed")] and now[2:4] == [[(1, "coasting")]] * 2 and now[4] == [(1, "confirmed")]
    assert tr.tracks[0].t_confirmed_ns == int(round(0.1 * NS))
    # a late verdict: the step's estimate still says tentative, the next one confirmed
    late, _ = run(m_of_n, late={0})
    assert late[0] == [(1, "tentative")] and late[1] == [(1, "confirmed")] and late[4] == [(1, "confirmed")]
    # a track that updates on a camera-confirmed detection later in its young life
    mid, _ = run(m_of_n, camera_at={1})
    assert mid[0] == [(1, "tentative")] and mid[1] == [(1, "confirmed")] and mid[4] == [(1, "confirmed")]
    # the rule off: the camera flag changes nothing
    off, _ = run(m_of_n.model_copy(update={"camera_confirms": False}), camera_at={0, 1, 4})
    assert off == plain
    # a late verdict on a detection no live tentative track took, or one that does not confirm: nothing happens
    tr = build_tracker(m_of_n)
    d0 = det(0.1, [1.0, 2.0, 3.0])
    tr.step(int(0.1 * NS), [d0])
    assert tr.camera_confirm(d0) is None  # not camera-confirmed
    assert tr.camera_confirm(replace(det(0.1, [1.0, 2.0, 3.5]), camera_confirmed=True)) is None  # not taken
    assert tr.tracks[0].status == "tentative"


@pytest.mark.parametrize("kind", ["factor_graph", "cv_kf"])
def test_takers_name_the_track_each_detection_goes_to_without_changing_anything(kind):
    """Tracker.takers asks the next step's association ahead: the status of the track a detection would update
    (None: a new track), and the tracker steps afterwards exactly as if it had not been asked."""
    v = np.array([0.5, 0.0, 0.0])

    def scan(k):
        t = 0.1 * (k + 1)
        return int(round(t * NS)), [det(t, v * t, sigma=0.05), det(t, [20.0, -5.0, 1.0 + 0.1 * k], sigma=0.05)]

    cfg = TrackerConfig(kind=kind, confirm_m=3, confirm_n=4)
    asked, plain = build_tracker(cfg), build_tracker(cfg)
    seen = []
    for k in range(5):
        t_ns, d = scan(k)
        seen.append(asked.takers(t_ns, d))
        assert asked.takers(t_ns, d) == seen[-1]  # asking twice changes nothing
        a, b = asked.step(t_ns, d), plain.step(t_ns, d)
        assert [(e.track_id, e.status) for e in a] == [(e.track_id, e.status) for e in b]
        for ea, eb in zip(a, b, strict=True):
            np.testing.assert_array_equal(ea.position_m, eb.position_m)
    assert seen[0] == [None, None]  # no tracks yet: both would start one
    assert seen[1] == ["tentative", "tentative"]
    assert seen[3][0] == "confirmed"  # 3 of 4 from the third scan on
    t_ns, _ = scan(5)
    far = det(0.6, [50.0, 50.0, 50.0], sigma=0.05)
    assert asked.takers(t_ns, [far]) == [None] and asked.takers(t_ns, []) == []


def test_clutter_never_confirms_and_does_not_steal_the_target():
    rng = np.random.default_rng(0)
    tr = build_tracker(TrackerConfig(kind="factor_graph"))
    confirmed_ids = set()
    for k in range(100):
        t = 0.1 * (k + 1)
        target = det(t, [0.3 * t, 2.0, 1.0])
        clutter = [det(t, rng.uniform(-8, 8, 3) + [0, 0, 5], sigma=0.15) for _ in range(rng.poisson(0.5))]
        for e in tr.step(int(round(t * NS)), [target, *clutter]):
            if e.confirmed:
                confirmed_ids.add(e.track_id)
                assert np.linalg.norm(e.position_m - target.position_world_m) < 1.0
    assert confirmed_ids == {1}


@pytest.mark.parametrize(
    ("kind", "extra"),
    # the chain with the loose prior it had when seed-7 encounter 360 failed (its covariance grows the fastest)
    [("factor_graph", {"p0_sigmas": (2.0, 2.0, 5.0)}), ("hold_last", {"hold_q": 4.0}), ("cv_kf", {"cv_q": 10.0})],
)
@pytest.mark.parametrize("cap_m", [math.inf, 4.0])
def test_a_coasting_track_does_not_take_clutter_metres_away(kind, extra, cap_m):
    """A young track coasts 0.7 s; its covariance is then metres wide, and a clutter detection 5 m from its
    prediction lies well inside the chi-square gate. Without the metric bound the track takes it and jumps 5 m (seed-7
    battery encounter 360: the track then ran off at 9 m/s, and the intruder went untracked into an NMAC); with it, the
    clutter starts its own track, and the target, back the next scan, re-acquires the old one."""
    from saa_perception.tracking.hypothesiser import MahalanobisGNN

    cfg = TrackerConfig(kind=kind, max_innovation_m=cap_m, **extra)
    tr = build_tracker(cfg)
    v = np.array([2.0, 0.0, 0.0])
    for k in range(14):
        t = 0.1 * (k + 1)
        tr.step(int(round(t * NS)), [det(t, v * t)] if k < 8 else [])
    t_ns = int(1.5 * NS)
    est = tr.tracks[0].estimator
    z_pred, _ = est.predict_position(t_ns)
    clutter = det(1.5, z_pred + [0.0, 5.0, 0.0], sigma=0.15)
    chi2_only = MahalanobisGNN(cfg.gate_prob)
    d2, _ = chi2_only.distances(t_ns, [est], [clutter])
    assert d2[0, 0] < chi2_only.gate  # the chi-square gate alone would allow the pairing
    mine = {e.track_id: e for e in tr.step(t_ns, [clutter])}
    if math.isinf(cap_m):
        assert np.linalg.norm(mine[1].position_m - z_pred) > 4.5 and len(mine) == 1  # taken: the track jumped
        return
    assert len(mine) == 2 and mine[1].status == "coasting"
    assert np.allclose(mine[1].position_m, z_pred)
    back = {e.track_id: e for e in tr.step(int(1.6 * NS), [det(1.6, v * 1.6)])}
    assert back[1].status == "confirmed" and np.linalg.norm(back[1].position_m - v * 1.6) < 0.5


@pytest.mark.parametrize("kind", ["factor_graph", "cv_kf"])
@pytest.mark.parametrize("merge_prob", [0.0, 0.99])
def test_a_coasting_copy_of_an_updated_track_is_deleted(kind, merge_prob):
    """One target, two confirmed tracks on it (its cluster split in two for the first scans); then one detection per
    scan: one track takes it, the other coasts on the same path. With the merger the coasting copy goes at once
    (saa track-eval autel_track_2: two copies took turns at the target's detections for 3 s); without it, it stays
    until its coast runs out."""
    tr = build_tracker(TrackerConfig(kind=kind, merge_prob=merge_prob, confirm_m=3, confirm_n=4))
    v = np.array([1.5, 0.5, 0.0])
    live = []
    for k in range(20):
        t = 0.1 * (k + 1)
        p = v * t
        dets = [det(t, p + [0.15, 0, 0]), det(t, p - [0.15, 0, 0])] if k < 6 else [det(t, p)]
        live.append({e.track_id: e.status for e in tr.step(int(round(t * NS)), dets)})
    assert live[5] == {1: "confirmed", 2: "confirmed"}
    if merge_prob > 0.0:
        assert all(len(x) == 1 and "confirmed" in x.values() for x in live[6:])
    else:
        assert all(len(x) == 2 and sorted(x.values()) == ["coasting", "confirmed"] for x in live[6:])


def test_two_targets_crossing_keep_their_tracks_when_one_is_missed_at_the_crossing():
    """The merger compares velocities too: two intruders meeting head-on are not one, when one of them misses the
    scans where they pass."""
    tr = build_tracker(TrackerConfig(kind="factor_graph"))
    for k in range(40):
        t = 0.1 * (k + 1)
        a, b = det(t, [-4.0 + 2.0 * t, 0.0, 1.0]), det(t, [4.0 - 2.0 * t, 0.3, 1.0])
        ests = tr.step(int(round(t * NS)), [a] if 18 <= k < 22 else [a, b])  # b missed while they pass
        assert {e.track_id for e in ests if e.status != "tentative"} == ({1, 2} if k >= 2 else set())
    pos = {e.track_id: e.position_m for e in ests}
    assert pos[1][0] == pytest.approx(4.0, abs=0.5) and pos[2][0] == pytest.approx(-4.0, abs=0.5)


def test_a_young_track_has_a_steady_velocity():
    """A straight head-on target (2.5 m/s, 0.15 m detection noise): over its scans 6-15 the factor-graph track's
    lateral velocity errs by 0.56 m/s rms with the old loose prior on acceleration and jerk (2, 5), and 0.28 with
    the default (0.5, 1); on seed-7 battery encounters that noise flipped the side of head-on escapes."""
    rng = np.random.default_rng(1)

    def lateral_rms(p0):
        err = []
        for _ in range(40):
            tr = build_tracker(TrackerConfig(kind="factor_graph", p0_sigmas=p0, confirm_m=1, confirm_n=1))
            for k in range(16):
                t = 0.1 * (k + 1)
                z = np.array([12.0 - 2.5 * t, 0.0, 1.0]) + rng.normal(0.0, 0.15, 3)
                (e,) = tr.step(int(round(t * NS)), [det(t, z, sigma=0.15)])
                if k >= 5:
                    err.append(e.velocity_mps[1])
        return float(np.sqrt(np.mean(np.square(err))))

    loose, default = lateral_rms((2.0, 2.0, 5.0)), lateral_rms(TrackerConfig().p0_sigmas)
    assert loose > 0.45 and default < 0.38


def test_two_targets_keep_their_ids():
    tr = build_tracker(TrackerConfig(kind="cv_kf"))
    for k in range(50):
        t = 0.1 * (k + 1)
        a, b = det(t, [t, 0, 1]), det(t, [-t, 3, 1])
        ests = tr.step(int(round(t * NS)), [b, a] if k % 2 else [a, b])
    pos = {e.track_id: e.position_m for e in ests}
    assert set(pos) == {1, 2}
    assert pos[1][1] == pytest.approx(0.0, abs=0.5) and pos[2][1] == pytest.approx(3.0, abs=0.5)


def test_estimates_carry_sorted_predictions_at_the_horizons():
    tr = build_tracker(TrackerConfig(kind="factor_graph"))
    for k in range(30):
        t = 0.1 * (k + 1)
        ests = tr.step(int(round(t * NS)), [det(t, [t, 0, 1])])
    dts = [p.dt_s for p in ests[0].predictions]
    assert dts == sorted(dts)
    for h in (0.5, 1.0, 2.0, 3.0):
        assert h in dts
    covs = [np.trace(p.cov_pos_m2) for p in ests[0].predictions]
    assert covs[-1] > covs[0]


# ------------------------------------------------------------------------------------------------ prediction
def test_bank_learns_to_extrapolate_a_straight_flight_and_to_hold_a_hover():
    # straight at 1.1 m/s: holding the last detection would be 1.1 m off at 1 s; the residual is velocity noise
    for vel, tol in ((np.array([1.0, 0.5, 0.0]), 0.15), (np.zeros(3), 0.05)):
        tr = build_tracker(TrackerConfig(kind="factor_graph"))
        rng = np.random.default_rng(2)
        errs = []
        for k in range(300):
            t = 0.1 * (k + 1)
            ests = tr.step(int(round(t * NS)), [det(t, vel * t + rng.normal(0, 0.02, 3), sigma=0.02)])
            if k > 200:
                p1 = next(p for p in ests[0].predictions if p.dt_s == 1.0)
                errs.append(np.linalg.norm(p1.position_m - vel * (t + 1.0)))
        assert np.sqrt(np.mean(np.square(errs))) < tol


def test_bank_beats_full_cubic_extrapolation_on_a_turning_noisy_target():
    # a target that reverses every few seconds, seen with 0.2 m noise: the thesis-style cubic extrapolation loses
    rng = np.random.default_rng(5)
    trk = {k: build_tracker(TrackerConfig(kind=k)) for k in ("factor_graph", "thesis_kf")}
    err = {k: [] for k in trk}
    truth = lambda t: np.array([2 * math.sin(0.8 * t), math.sin(0.5 * t), 1.0])  # noqa: E731
    for k in range(400):
        t = 0.1 * (k + 1)
        d = det(t, truth(t) + rng.normal(0, 0.2, 3))
        for name, tr in trk.items():
            ests = [e for e in tr.step(int(round(t * NS)), [d]) if e.confirmed]
            if k > 50 and ests:
                p1 = next(p for p in ests[0].predictions if p.dt_s == 1.0)
                err[name].append(np.sum((p1.position_m - truth(t + 1.0)) ** 2))
    assert math.sqrt(np.mean(err["factor_graph"])) < 0.5 * math.sqrt(np.mean(err["thesis_kf"]))


def test_bank_prediction_covariance_is_roughly_calibrated():
    rng = np.random.default_rng(9)
    tr = build_tracker(TrackerConfig(kind="factor_graph"))
    truth = lambda t: np.array([2 * math.sin(0.6 * t), 1.5 * math.cos(0.4 * t), 1.0 + 0.3 * math.sin(t)])  # noqa: E731
    d2 = []
    for k in range(500):
        t = 0.1 * (k + 1)
        ests = tr.step(int(round(t * NS)), [det(t, truth(t) + rng.normal(0, 0.2, 3))])
        if k > 100:
            p1 = next(p for p in ests[0].predictions if p.dt_s == 1.0)
            e = p1.position_m - truth(t + 1.0)
            d2.append(e @ np.linalg.solve(p1.cov_pos_m2, e))
    assert 1.5 < np.mean(d2) < 6.0  # 3 for a perfectly calibrated 3-D Gaussian


def test_bank_defaults_before_evidence():
    b = ModelBankPredictor()
    first = det(0.0, [1.0, 2.0, 3.0])
    b.observe(first, (first.position_world_m, np.zeros(3), np.zeros(3)))
    pos, cov, vel = b.predict(
        np.array([1.0]), (first.position_world_m, np.zeros(3), np.zeros(3)), np.eye(3)[None] * 0.5, np.eye(3) * 0.04
    )
    assert np.allclose(pos[0], [1, 2, 3]) and np.allclose(cov[0], np.eye(3) * 0.5) and np.allclose(vel, 0)


# ------------------------------------------------------------------------------------------------ bad input
def test_out_of_order_scans_are_refused():
    tr = build_tracker()
    tr.step(2 * NS, [det(2.0, [0, 0, 1])])
    with pytest.raises(
        TrackingError,
        match=r"detections out of time order: scan at t_ns=1000000000 is not after "
        r"the previous scan at t_ns=2000000000",
    ):
        tr.step(1 * NS, [])
    with pytest.raises(
        TrackingError,
        match=r"detection 0 at t_ns=1500000000 lies outside its scan "
        r"\(2000000000, 3000000000\]",
    ):
        tr.step(3 * NS, [det(1.5, [0, 0, 1])])


def test_nan_detections_are_refused():
    from hw.errors import RecordError

    with pytest.raises(RecordError, match="Detection.position_world_m: non-finite"):
        det(1.0, [np.nan, 0, 0])
    d = det(1.0, [0, 0, 0])
    bad = np.array([0.0, np.nan, 0.0])
    object.__setattr__(d, "position_world_m", bad)  # a record built around its own checks
    with pytest.raises(
        TrackingError,
        match=r"scan t_ns=1000000000, detection 0: detection at t_ns=1000000000 has a "
        r"NaN/inf position",
    ):
        build_tracker().step(NS, [d])


def test_bad_detection_covariances_are_refused_and_rounding_is_not():
    from hw.errors import RecordError

    def with_cov(c):
        return Detection(t_ns=NS, position_world_m=np.zeros(3), cov_world_m2=np.array(c, dtype=float))

    with pytest.raises(RecordError, match="Detection.cov_world_m2: not symmetric"):
        with_cov([[0.04, 0.01, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.04]])
    with pytest.raises(RecordError, match="Detection.cov_world_m2: not positive semi-definite"):
        with_cov(np.diag([0.04, -0.01, 0.04]))
    with pytest.raises(RecordError, match="Detection.cov_world_m2: non-finite"):
        with_cov(np.diag([0.04, np.inf, 0.04]))
    with pytest.raises(RecordError, match=r"Detection.cov_world_m2: expected shape \(3, 3\)"):
        with_cov(np.eye(2))
    # Asymmetry within rounding (1e-6 relative) passes, as np.allclose(a, a.T, rtol=1e-6, atol=1e-12) did.
    c = np.diag([0.04, 0.04, 0.04])
    c[0, 1], c[1, 0] = 0.01, 0.01 * (1.0 + 5e-7)
    assert with_cov(c).cov_world_m2[1, 0] == c[1, 0]


def test_detection_flags_and_counts_are_checked():
    from hw.errors import RecordError

    # before: "no" is truthy, so the detection counted as camera-confirmed and confirmed its track on its own
    with pytest.raises(RecordError, match="Detection.camera_confirmed: expected a bool, got str"):
        Detection(NS, np.zeros(3), np.eye(3), camera_confirmed="no")
    with pytest.raises(RecordError, match=r"Detection.n_points: expected a point count \(integer >= 0\), got 2.5"):
        Detection(NS, np.zeros(3), np.eye(3), n_points=2.5)
    with pytest.raises(RecordError, match="Detection.n_points: .* got -1"):
        Detection(NS, np.zeros(3), np.eye(3), n_points=-1)
    with pytest.raises(RecordError, match=r"Detection.range_m: expected a number \(NaN: unknown\), got '12'"):
        Detection(NS, np.zeros(3), np.eye(3), range_m="12")
    with pytest.raises(RecordError, match="Detection.camera_score: expected a number"):  # was float()'s ValueError
        Detection(NS, np.zeros(3), np.eye(3), camera_score="x")
    d = Detection(NS, np.zeros(3), np.eye(3), n_points=np.int64(7), range_m=np.float32(3.5),
                  camera_confirmed=np.bool_(True))
    assert (d.n_points, d.range_m, d.camera_confirmed) == (7, 3.5, True) and type(d.camera_confirmed) is bool
    assert math.isnan(det(1.0, [0, 0, 0]).range_m) and math.isnan(det(1.0, [0, 0, 0]).camera_score)


def test_detections_that_are_not_a_sequence_of_detection_are_refused_and_a_generator_is_not_lost():
    tr = build_tracker(TrackerConfig(kind="cv_kf", confirm_m=1, confirm_n=1))
    with pytest.raises(TrackingError, match="detections must be a sequence of Detection .* got NoneType"):
        tr.step(NS, None)
    with pytest.raises(TrackingError, match="detections must be a sequence of Detection .* got Detection"):
        tr.step(NS, det(1.0, [0, 0, 1]))
    with pytest.raises(TrackingError, match="scan t_ns=1000000000, detection 1 is a ndarray, not a Detection"):
        tr.step(NS, [det(1.0, [0, 0, 1]), np.zeros(3)])  # before: AttributeError 'position_world_m'
    # before: the checks used a generator up and the tracker saw no detection
    assert len(tr.step(NS, (d for d in [det(1.0, [0, 0, 1])]))) == 1


def test_factor_graph_refuses_a_singular_detection_covariance_before_changing_anything():
    # A zero covariance is a valid Detection (PSD) and the Kalman filters take it, but the chain whitens by Cholesky:
    # before, numpy's LinAlgError 'Matrix is not positive definite' came out of the middle of Tracker.step.
    tr = build_tracker(TrackerConfig(kind="factor_graph"))
    tr.step(NS, [det(1.0, [0, 0, 1])])
    flat = Detection(int(1.1 * NS), np.array([0.1, 0, 1.0]), np.diag([0.04, 0.04, 0.0]))
    with pytest.raises(TrackingError, match=r"detection at t_ns=1100000000 has a covariance that is not positive "
                                            r"definite \(eigenvalues \[0.0, 0.04, 0.04\] m\^2\)"):
        tr.step(int(1.1 * NS), [det(1.1, [5, 5, 1]), flat])
    with pytest.raises(TrackingError, match="not positive definite"):
        ConstantJerkChain(Detection(NS, np.zeros(3), np.zeros((3, 3))))
    # the refused scan changed nothing: the same scan with good detections goes through
    out = tr.step(int(1.1 * NS), [det(1.1, [0.1, 0, 1])])
    assert [o.track_id for o in out] == [1] and tr.tracks[0].n_updates == 1
    assert len(build_tracker(TrackerConfig(kind="thesis_kf")).step(flat.t_ns, [flat])) == 1  # the KFs still take it


def test_track_estimates_refuse_float_stamps_and_bad_predictions():
    from hw.errors import RecordError
    from saa_perception.types import PredictedState, TrackEstimate

    def track(t_ns=NS, preds=(), t_last=NS):
        return TrackEstimate(1, t_ns, np.zeros(3), np.zeros(3), np.eye(6), predictions=preds, t_last_detection_ns=t_last)

    # before: int() truncated 1.7 s of ns silently, and NaN failed with Python's 'cannot convert float NaN'
    with pytest.raises(RecordError, match="TrackEstimate.t_ns must be integer ns, got float"):
        track(t_ns=1.7)
    with pytest.raises(RecordError, match="TrackEstimate.t_ns must be integer ns, got float"):
        track(t_ns=float("nan"))
    with pytest.raises(RecordError, match="TrackEstimate.t_last_detection_ns must be integer ns, got float"):
        track(t_last=0.5)
    # before: a NaN horizon passed the sort check (NaN compares false) and a negative one broke predict_position
    with pytest.raises(RecordError, match="PredictedState.dt_s: must be a finite time >= 0 s after the track's, got nan"):
        PredictedState(float("nan"), np.zeros(3), np.eye(3))
    with pytest.raises(RecordError, match="PredictedState.dt_s: .* got -1.0"):
        PredictedState(-1.0, np.zeros(3), np.eye(3))
    with pytest.raises(RecordError, match=r"TrackEstimate.predictions\[1\]: expected a PredictedState, got tuple"):
        track(preds=(PredictedState(0.5, np.zeros(3), np.eye(3)), (1.0, np.zeros(3))))
    assert track(t_ns=np.int64(NS)).t_ns == NS and type(track(t_ns=np.int64(NS)).t_ns) is int


def test_predict_position_refuses_a_nan_negative_or_non_number_horizon():
    from hw.errors import RecordError
    from saa_perception.types import PredictedState, TrackEstimate

    preds = (PredictedState(1.0, np.array([1.0, 0, 0]), np.eye(3), np.array([1.0, 0, 0])),)
    for p in ((), preds):
        tr = TrackEstimate(1, NS, np.zeros(3), np.array([1.0, 0, 0]), np.eye(6), predictions=p)
        # before: NaN positions and covariance; -1 s was the present position with sampled predictions and
        # the position 1 s back without them
        for bad in (float("nan"), float("inf"), -1.0, "1", None):
            with pytest.raises(RecordError, match=r"predict_position: dt_s must be a finite time >= 0 s ahead, got "):
                tr.predict_position(bad)
        np.testing.assert_allclose(tr.predict_position(0.5)[0], [0.5, 0, 0])
        np.testing.assert_allclose(tr.predict_position(np.int64(2))[0], [2.0, 0, 0])


def test_reading_the_tracker_config_imports_neither_gtsam_nor_scipy_stats_or_optimize():
    # before: importing TrackerConfig (eval.config does, for every command) loaded GTSAM, scipy.stats and
    # scipy.optimize through the estimators: about a second of the 1.8 s eval.config took
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import eval.config\n"
        "from saa_perception.tracking import TrackerConfig, TrackingError\n"
        "heavy = sorted(m for m in ('gtsam', 'scipy.stats', 'scipy.optimize') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
        "from saa_perception.tracking import ConstantJerkChain, Tracker, build_tracker\n"
        "assert isinstance(build_tracker(TrackerConfig()), Tracker) and 'gtsam' in sys.modules\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    import saa_perception.tracking as tracking

    with pytest.raises(AttributeError, match="has no attribute 'Trakcer'"):
        tracking.Trakcer  # noqa: B018 - a misspelt name still fails
    assert set(tracking.__all__) <= set(dir(tracking))


def test_config_rejects_impossible_confirmation():
    with pytest.raises(ValueError, match="confirm_m"):
        TrackerConfig(confirm_m=5, confirm_n=3)


class _FakeEstimator:
    """A stand-in state estimator: holds the last detection, variance grows 1 m^2 per second."""

    def __init__(self, d: Detection) -> None:
        self.z, self.t_ns = d.position_world_m, d.t_ns

    def predict_position(self, t_ns):
        return self.z, np.eye(3) * (0.01 + (t_ns - self.t_ns) / NS)

    def innovation_cov(self, t_ns, d):
        z, P = self.predict_position(t_ns)
        return d.position_world_m - z, P + d.cov_world_m2

    def update(self, d):
        self.z, self.t_ns = d.position_world_m, d.t_ns
        return 1.0

    def estimate(self, t_ns):
        z, P = self.predict_position(t_ns)
        cov = np.eye(6)
        cov[:3, :3] = P
        return z, np.zeros(3), np.zeros(3), cov

    def predict_ahead(self, t_ns, dts):
        z, P = self.predict_position(t_ns)
        return np.tile(z, (len(dts), 1)), np.array([P + np.eye(3) * h for h in dts]), np.zeros((len(dts), 3))


def test_management_with_a_fake_estimator_deletes_on_uncertainty():
    from saa_perception.tracking import MahalanobisGNN, MofNInitiator, TrackDeleter, Tracker

    tr = Tracker(
        _FakeEstimator, MahalanobisGNN(), MofNInitiator(2, 2), TrackDeleter(max_coast_s=10.0, max_pos_sigma_m=1.0)
    )
    for k in range(3):
        ests = tr.step((k + 1) * NS // 10, [det(0.1 * (k + 1), [1.0, 2.0, 3.0])])
    assert [e.status for e in ests] == ["confirmed"]
    # sigma passes 1 m once the variance 0.01 + dt exceeds 1: after 0.99 s without a detection
    alive = [bool(tr.step(int((0.3 + 0.1 * j) * NS), [])) for j in range(1, 13)]
    assert alive[:9] == [True] * 9 and alive[-1] is False
    assert tr.deleted[-1].track_id == 1 and tr.deleted[-1].n_updates == 2
