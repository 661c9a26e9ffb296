"""Predictive avoidance: conflict probe on the tracker's predicted intruder path and a sampled least-deviation
velocity search.

Conflict probe. Over the look-ahead, at times tau_k = 0, dt, ..., T_la after now, the ownship's future positions
(from a candidate velocity, or an explicit planned path) are compared with each intruder's predicted position
mu(tau) and covariance Sigma(tau). Separation is judged against the well-clear cylinder, shrunk by the uncertainty::

    d_h(tau) = |p_h - mu_h| - k sigma_h,   sigma_h = sqrt(lambda_max(Sigma_hh))
    d_v(tau) = |p_z - mu_z| - k sigma_v,   sigma_v = sqrt(Sigma_zz)
    margin(tau) = max(d_h / WC_h, d_v / WC_v) - 1

(k = ``sigma_scale``; both sigmas capped at ``max_sigma_m``; by default the intruder is kept at its present height,
``vertical_prediction``; ``uncertainty="sigma_points"`` replaces the shrink by velocity sigma-point paths).
``margin < 0`` means predicted loss of well clear; a conflict is any such tau after the command can act, or, when
well clear is already lost now, any tau where the intrusion gets deeper than it is now (:func:`relative_worst`).

Candidate motion. A commanded velocity only acts after the sensing-to-actuation latency plus the jerk ramp
(t_c = latency + a_max / (2 j_max)); until then the ownship keeps its current velocity, after it the velocity moves in
a straight line towards the candidate at a_max. Candidates: the nominal (mission) velocity, the previous choice,
slowed copies of the nominal, hover, and ``n_headings`` x ``speed_fractions`` x ``vertical_speeds_mps`` samples (plus
the path-relative ones). Among candidates whose margin stays >= 0 after t_c, the cheapest by::

    J = |W (v - v_nom)|^2 + w_p max(0, |v_nom,h| - v . u_nom)^2 + w_j |v - v_cmd_prev|^2 + w_o mean_tau |off(tau)|^2
    W = diag(1, 1, w_z), off = the predicted offset from the path line (and any distance back along it)

is chosen (deviation, a progress term against trailing a slow intruder for ever, and a jerk proxy: the change from
the current command). If none qualifies (common at LIDAR ranges: the intruder is often inside 4 m when first seen),
best effort: the candidate maximising its worst NMAC-cylinder margin (with uncertainty) plus 0.2 x its mean margin,
plus ``best_effort_wc_weight`` x its mean well-clear intrusion (negative part of the well-clear margin), minus
``best_effort_cost_weight`` x J, minus ``commit_weight`` x |v - v_prev|^2 so that it does not flip sides.

Manoeuvres and uncertainty (session 4). The intruder may turn: with ``manoeuvre_probe_turn_rate_radps`` (well-clear
probe) and ``manoeuvre_turn_rate_radps`` (best-effort NMAC ranking) each track also contributes its predicted path
bent by a coordinated turn at +-w from now, and a candidate must hold against all three. The best-effort NMAC
margin uses ``best_effort_sigma_factor`` x the sigma shrink (0 lets vertical escapes rank: the shrink, up to 2 m,
exceeds the 1 m NMAC half-height; 1, the full shrink, is the default, as 0 did not reduce NMACs). A young track's
loose, jumping velocity is replaced upstream by a constant-velocity fit to its own positions (``Guidance``,
``PredictiveConfig.velocity_window_s``; see :func:`fit_velocity`).

Deviation (session 5). ``offset_weight`` (0.5) adds to J the candidate's mean squared predicted offset from the
mission path line over the look-ahead (backing away along the line counts as offset too): with the velocity cost
alone a small swerve in front of a crossing intruder was cheaper than letting it pass, and the ownship then ran
ahead of it, 10-15 m off the path. Path-relative candidates (:func:`path_candidates`, on) add the path velocity
sped up, side-steps across it and moves back towards it to the absolute grid. Optional, off by default: an
offset-path planner tried before the velocity search (:func:`offset_candidates`, ``path_offsets``), a progress
weight growing with the mission time lost (``progress_lag_s``), a dead band on the offset cost, a well-clear buffer
the chosen escape must keep when any candidate does (``wc_buffer``: the offset cost pulls the cheapest escape to
the edge of well clear).

Timing (session 7). ``timing_robust`` (on): a candidate counts as conflict-free only if it also is when it acts at
once (after the jerk ramp only): the latency is an assumption, and a turn back towards the path beside an intruder
that was clear only because the ownship "keeps drifting outwards for another 0.5 s" took a vehicle that answered
sooner into well clear. The pass boost and the hand-back checks live in :class:`saa_guidance.guidance.Guidance`.

Yielding (session 27). For tracks the ownship lets overtake it (``Guidance``, ``yield_overtaking``) the reference is
the slowed mission velocity, sidesteps at that speed join the candidates, and J gains ``yield_lane_weight`` x the
mean squared shortfall of the candidate's lateral distance from each such intruder below the distance the probe
needs (well clear with ``wc_buffer`` plus the sigma shrink); the offset cost then counts only the offset beyond it.

Unmeasured velocity (session 18, off). ``closing_k`` adds, for a track born on its latest detection (e.g. confirmed
by the camera), a copy flying at the ownship at ``closing_k`` velocity sigmas (``Guidance._closing_hypotheses``);
measured, it made escapes larger and NMACs no fewer, so it is off (see its description).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from saa_guidance.config import AvoidanceVolumes, PredictiveConfig, VehicleLimits
from saa_perception.types import TrackEstimate

__all__ = [
    "AvoidanceChoice",
    "candidate_cost",
    "candidate_velocities",
    "choose_velocity",
    "fit_velocity",
    "offset_candidates",
    "ownship_positions",
    "path_candidates",
    "probe_margins",
    "probe_path_margin",
    "relative_worst",
    "track_path",
]


@dataclass(frozen=True)
class AvoidanceChoice:
    """Outcome of one velocity search.

    velocity_mps: the chosen velocity (m/s); min_margin: its worst well-clear margin (relative to the floor of
    :func:`relative_worst`); feasible: it keeps well clear (no deeper intrusion); nominal_conflict /
    nominal_min_margin: the nominal's probe; level: 0 = well clear kept, 1 = best effort (largest NMAC margin).
    """

    velocity_mps: np.ndarray
    min_margin: float
    feasible: bool
    nominal_conflict: bool
    nominal_min_margin: float
    level: int = 0
    nominal_nmac_s: float = float("inf")  # best effort: first predicted NMAC (mean paths) on the nominal, s
    offset: np.ndarray | None = None  # PredictiveConfig.path_offsets: the chosen (lateral m, vertical m, speed share)


def track_path(track: TrackEstimate, dts_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted intruder positions (T, 3) m and covariances (T, 3, 3) m^2 at ``dts_s`` after the track time.

    Vectorised version of :meth:`TrackEstimate.predict_position` (same interpolation and extrapolation).
    """
    dts_s = np.asarray(dts_s, dtype=np.float64)
    if not track.predictions:
        cov = track.cov_pv[:3, :3] + (dts_s**2)[:, None, None] * track.cov_pv[3:, 3:]
        return track.position_m + dts_s[:, None] * track.velocity_mps, cov
    knots = np.array([0.0] + [p.dt_s for p in track.predictions])
    pos = np.vstack([track.position_m] + [p.position_m for p in track.predictions])
    covs = np.stack([track.cov_pv[:3, :3]] + [p.cov_pos_m2 for p in track.predictions])
    d = np.clip(dts_s, 0.0, knots[-1])
    i = np.clip(np.searchsorted(knots, d, side="right") - 1, 0, len(knots) - 2)
    w = (d - knots[i]) / np.maximum(knots[i + 1] - knots[i], 1e-12)
    p = (1 - w)[:, None] * pos[i] + w[:, None] * pos[i + 1]
    c = (1 - w)[:, None, None] * covs[i] + w[:, None, None] * covs[i + 1]
    extra = np.maximum(dts_s - knots[-1], 0.0)
    p = p + extra[:, None] * track.predictions[-1].velocity_mps
    c = c + (extra**2)[:, None, None] * track.cov_pv[3:, 3:]
    return p, c


def fit_velocity(t_s, positions_m, pos_var_m2, accel_mps2: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity least-squares fit to positions (n, 3) m at times ``t_s`` (n,) s: velocity (3,) m/s and its
    per-axis variance (3,) (m/s)^2.

    The variance is the position variance (the larger of ``pos_var_m2`` (3,) and the fit's residual variance) over
    the spread of the times, plus the lag of a window fitted to a target accelerating at ``accel_mps2``: a CV fit over
    a span T lags such a target's velocity by about accel T / 2.
    """
    t = np.asarray(t_s, dtype=np.float64)
    P = np.asarray(positions_m, dtype=np.float64)
    if t.ndim != 1 or P.shape != (len(t), 3) or len(t) < 3:
        raise ValueError(f"fit_velocity: need n >= 3 times (n,) and positions (n, 3), got {t.shape} / {P.shape}")
    tc = t - t.mean()
    stt = float(tc @ tc)
    if stt <= 0.0:
        raise ValueError("fit_velocity: the sample times must not all be equal")
    d = P - P.mean(axis=0)
    vel = (tc @ d) / stt
    res = d - tc[:, None] * vel[None]
    var_p = np.maximum(np.asarray(pos_var_m2, dtype=np.float64), np.sum(res**2, axis=0) / max(len(t) - 2, 1))
    return vel, var_p / stt + (0.5 * accel_mps2 * (t.max() - t.min())) ** 2


def ownship_positions(
    p0_m, v0_mps, v_cand_mps: np.ndarray, taus_s: np.ndarray, commit_s: float, accel_mps2: float,
    accel_z_mps2: float | None = None,
) -> np.ndarray:
    """Ownship positions (K, T, 3) m for K candidate velocities (K, 3) at probe times ``taus_s`` (T,) s.

    Current velocity ``v0_mps`` until ``commit_s``, then a straight-line velocity change at ``accel_mps2`` (m/s^2, one
    value or one per candidate; with ``accel_z_mps2`` the change lasts long enough for both the horizontal and the
    vertical limit).
    """
    p0 = np.asarray(p0_m, dtype=np.float64)
    v0 = np.asarray(v0_mps, dtype=np.float64)
    vc = np.atleast_2d(np.asarray(v_cand_mps, dtype=np.float64))
    dv = vc - v0  # (K, 3)
    accel_mps2 = np.broadcast_to(np.asarray(accel_mps2, dtype=np.float64), dv.shape[:1])  # one per candidate
    if accel_z_mps2 is None:
        t_ramp = np.linalg.norm(dv, axis=1) / accel_mps2  # (K,)
    else:
        t_ramp = np.maximum(np.hypot(dv[:, 0], dv[:, 1]) / accel_mps2, np.abs(dv[:, 2]) / accel_z_mps2)
    s = np.maximum(taus_s - commit_s, 0.0)[None, :]  # (1, T) time since the command acts
    r = np.minimum(s, t_ramp[:, None])  # time spent ramping so far
    with np.errstate(invalid="ignore", divide="ignore"):
        frac_acc = np.where(t_ramp[:, None] > 1e-9, r**2 / (2.0 * np.maximum(t_ramp[:, None], 1e-9)), 0.0)
    # p = p0 + v0 tau + dv * [r^2 / (2 t_ramp) + (s - r)]
    gain = frac_acc + (s - r)  # (K, T)
    out = gain[:, :, None] * dv[:, None, :]
    out += p0 + taus_s[:, None] * v0  # in place: the (K, T, 3) sum was half this function's time
    return out


def _intruder_bands(
    tracks: Sequence[TrackEstimate], t_ns: int, taus_s: np.ndarray, cfg: PredictiveConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intruder hypotheses' means (H, T, 3) and k-sigma horizontal (H, T) / vertical (H, T) shrink terms at now + taus.

    ``uncertainty="inflate"``: one hypothesis per track, shrunk by its predicted position sigma (capped).
    ``uncertainty="sigma_points"``: per track the predicted path plus four paths whose velocity is offset by
    +-k sigma along the principal axes of the horizontal velocity covariance, each shrunk by the present position
    sigma only. A young track with an unknown velocity then includes "coming straight at me" instead of a round
    blob, which is what makes the ownship step aside rather than brake in front of a head-on intruder.
    """
    mus, sh, sv = [], [], []
    for tr in tracks:
        # A mature (confirmed) track's velocity is known well enough for a smaller (or no) inflation; a young one's
        # is not (spurious climb rates, a velocity from two or three scans).
        k = cfg.sigma_scale_confirmed if (cfg.sigma_scale_confirmed is not None and tr.confirmed) else cfg.sigma_scale
        age = max((t_ns - tr.t_ns) * 1e-9, 0.0)  # the track is older than now by the sensing latency
        mu, cov = track_path(tr, taus_s + age)
        if not (cfg.vertical_prediction or (cfg.vertical_prediction_confirmed and tr.confirmed)):
            # A young track's climb rate is poorly known and a wrong one "predicts" vertical separation that is
            # not there: keep the intruder at its present height, the conservative choice for co-altitude traffic.
            mu[:, 2] = tr.position_m[2]
        if cfg.uncertainty == "inflate":
            a, b, d = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]  # largest eigenvalue of each 2x2 block, closed form
            lam = 0.5 * (a + d) + np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b**2, 0.0))
            mus.append(mu)
            sh.append(k * np.minimum(np.sqrt(np.maximum(lam, 0.0)), cfg.max_sigma_m))
            sv.append(k * np.minimum(np.sqrt(np.maximum(cov[:, 2, 2], 0.0)), cfg.max_sigma_m))
            continue
        P = tr.cov_pv
        lam_p = np.linalg.eigvalsh(P[:2, :2])[-1]
        s_h = np.full(len(taus_s), k * min(np.sqrt(max(lam_p, 0.0)), cfg.max_sigma_m))
        s_v = np.full(len(taus_s), k * min(np.sqrt(max(P[2, 2], 0.0)), cfg.max_sigma_m))
        w, V = np.linalg.eigh(P[3:5, 3:5])
        t_eff = taus_s + age
        mus.append(mu)
        sh.append(s_h)
        sv.append(s_v)
        for i in range(2):
            dv = k * np.sqrt(max(w[i], 0.0)) * V[:, i]
            for sgn in (1.0, -1.0):
                mus.append(mu + sgn * t_eff[:, None] * np.array([dv[0], dv[1], 0.0]))
                sh.append(s_h)
                sv.append(s_v)
    return np.stack(mus), np.stack(sh), np.stack(sv)


def probe_path_margin(
    path_m: np.ndarray, tracks: Sequence[TrackEstimate], t_ns: int, taus_s: np.ndarray,
    volumes: AvoidanceVolumes, cfg: PredictiveConfig, now_m=None,
) -> float:
    """Conflict margin of one explicit ownship path (T, 3) m sampled at ``taus_s`` (e.g. a return spline).

    The worst well-clear margin relative to the present one at ``now_m`` (the ownship position now, m; default the
    path's first point), see :func:`relative_worst`; < 0 means the path is in conflict.
    """
    path = np.asarray(path_m, dtype=np.float64)
    m = probe_margins(path[None], tracks, t_ns, taus_s, volumes, cfg)
    p0 = path[0] if now_m is None else np.asarray(now_m, dtype=np.float64)
    now = probe_margins(p0[None, None], tracks, t_ns, np.zeros(1), volumes, cfg)[0, 0]
    return float(relative_worst(m, now)[0])


def relative_worst(margins: np.ndarray, now: np.ndarray | float = 0.0) -> np.ndarray:
    """Worst margin (K,) of each path over time relative to the floor ``min(0, now)``, ``now`` = the margin of the
    present geometry (t = 0, the same for every candidate).

    Outside well clear the floor is 0: any predicted loss of well clear is a conflict. Already inside (an intruder
    first seen at 3 m, or one lingering behind), the floor is the present margin: a path is acceptable when it
    never makes the intrusion deeper than it is now, so a diverging intruder does not pin the ownship in
    "avoiding" for ever, while an approaching one still is a conflict.
    """
    floor = np.minimum(np.asarray(now, dtype=np.float64), 0.0)
    return margins.min(axis=1) - floor


def _turn_hypotheses(mu: np.ndarray, sh: np.ndarray, sv: np.ndarray, tracks: Sequence[TrackEstimate], t_ns: int,
                     taus_s: np.ndarray, turn_rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bands plus, per track, its predicted path bent by a constant turn at +-``turn_rate`` (rad/s) from now.

    Each hypothesis adds to the tracker's own prediction the difference between a coordinated turn and the straight
    line at the track's horizontal velocity: x(tau) = (v_x sin(w tau) - v_y (1 - cos(w tau))) / w, likewise y. Only
    tracks of the ``inflate`` bands (one per track, in order) are bent.
    """
    if turn_rate <= 0.0 or len(mu) != len(tracks):
        return mu, sh, sv
    mus, shs, svs = [mu], [sh], [sv]
    for i, tr in enumerate(tracks):
        age = max((t_ns - tr.t_ns) * 1e-9, 0.0)
        tt = taus_s + age
        vx, vy = float(tr.velocity_mps[0]), float(tr.velocity_mps[1])
        for w in (turn_rate, -turn_rate):
            sn, cs = np.sin(w * tt), 1.0 - np.cos(w * tt)
            dx = (vx * sn - vy * cs) / w - vx * tt
            dy = (vy * sn + vx * cs) / w - vy * tt
            mus.append((mu[i] + np.stack([dx, dy, np.zeros_like(tt)], axis=1))[None])
            shs.append(sh[i][None])
            svs.append(sv[i][None])
    return np.concatenate(mus), np.concatenate(shs), np.concatenate(svs)


def _separations(own: np.ndarray, tracks: Sequence[TrackEstimate], t_ns: int, taus_s: np.ndarray,
                 cfg: PredictiveConfig, turn_rate: float = 0.0):
    """Horizontal (K, N, T) and vertical (K, N, T) predicted distances (m) and the sigma terms (N, T) of N intruder
    hypotheses (one per track, plus two turning ones per track with ``turn_rate`` > 0, rad/s)."""
    mu, sh, sv = _intruder_bands(tracks, t_ns, taus_s, cfg)
    mu, sh, sv = _turn_hypotheses(mu, sh, sv, tracks, t_ns, taus_s, turn_rate)
    diff = own[:, None, :, :] - mu[None]  # (K, N, T, 3)
    return np.hypot(diff[..., 0], diff[..., 1]), np.abs(diff[..., 2]), sh, sv


def _margin(dh, dv, sh, sv, h_lim: float, v_lim: float, use_sigma: bool) -> np.ndarray:
    """Cylinder margin (K, T), min over tracks: max(d_h / H, d_v / V) - 1 with the sigma shrink if asked."""
    if use_sigma:
        dh, dv = dh - sh[None], dv - sv[None]
    return (np.maximum(dh / h_lim, dv / v_lim) - 1.0).min(axis=1)


def probe_margins(
    own_m: np.ndarray,
    tracks: Sequence[TrackEstimate],
    t_ns: int,
    taus_s: np.ndarray,
    volumes: AvoidanceVolumes,
    cfg: PredictiveConfig,
) -> np.ndarray:
    """Well-clear margin (K, T) of K ownship paths (K, T, 3) m against all tracks (min over intruders); < 0 = conflict."""
    own = np.asarray(own_m, dtype=np.float64)
    if own.ndim == 2:
        own = own[None]
    if not tracks:
        return np.full(own.shape[:2], np.inf)
    dh, dv, sh, sv = _separations(own, tracks, t_ns, taus_s, cfg)
    return _margin(dh, dv, sh, sv, volumes.well_clear_h_m, volumes.well_clear_v_m, True)


def candidate_velocities(v_nom_mps, v_cmd_prev_mps, limits: VehicleLimits, cfg: PredictiveConfig) -> np.ndarray:
    """Candidate velocities (K, 3) m/s: nominal first, the previous command, the nominal with each climb rate and
    slowed down, hovering with each climb rate, then the heading x speed x climb-rate grid."""
    ang = np.linspace(0.0, 2.0 * np.pi, cfg.n_headings, endpoint=False)
    sp = np.array([f for f in cfg.speed_fractions if f > 0.0]) * limits.max_speed_mps
    vz = np.clip(np.array(cfg.vertical_speeds_mps, dtype=np.float64), -limits.max_vertical_speed_mps,
                 limits.max_vertical_speed_mps)
    A, S, Z = np.meshgrid(ang, sp, vz, indexing="ij")
    grid = np.stack([S * np.cos(A), S * np.sin(A), Z], axis=-1).reshape(-1, 3)
    hover = np.stack([np.zeros_like(vz), np.zeros_like(vz), vz], axis=-1)
    v_nom = np.asarray(v_nom_mps, dtype=np.float64)
    nom_vz = np.stack([np.full_like(vz, v_nom[0]), np.full_like(vz, v_nom[1]), vz], axis=-1)
    slowed = np.array(cfg.nominal_scales, dtype=np.float64)[:, None] * v_nom  # e.g. follow a slower intruder
    cand = np.vstack([v_nom, np.asarray(v_cmd_prev_mps, dtype=np.float64), nom_vz, slowed, hover, grid])
    # Keep every candidate inside the total speed limit.
    n = np.linalg.norm(cand, axis=1)
    scale = np.minimum(1.0, limits.max_speed_mps / np.maximum(n, 1e-12))
    return cand * scale[:, None]


def path_candidates(p_m, path_ref: tuple, limits: VehicleLimits, cfg: PredictiveConfig) -> np.ndarray:
    """Path-relative candidate velocities (K, 3) m/s from the ownship at ``p_m`` (m) and ``path_ref`` (a point on the
    mission path (m), the path's velocity there (m/s)).

    The absolute grid has no velocity that holds an offset once the path is not along a grid heading, nor one that
    moves back to the path at a chosen speed: here the path velocity v_d sped up (``path_speed_scales``), and v_d
    plus ``path_sidestep_mps`` to either side across the path, up and down, and straight back towards the path.
    """
    q0 = np.asarray(path_ref[0], dtype=np.float64)
    vd = np.asarray(path_ref[1], dtype=np.float64)
    speed = float(np.hypot(vd[0], vd[1]))
    side = np.array([-vd[1], vd[0], 0.0]) / speed if speed > 1e-6 else np.array([0.0, 1.0, 0.0])
    o = np.asarray(p_m, dtype=np.float64) - q0
    n3 = float(np.linalg.norm(vd))
    if n3 > 1e-6:
        o = o - (o @ vd) / n3**2 * vd  # the offset across the path
    c = np.array([x for x in cfg.path_sidestep_mps if x > 0.0], dtype=np.float64)[:, None]
    parts = [np.array(cfg.path_speed_scales, dtype=np.float64)[:, None] * vd,
             vd + c * side, vd - c * side, vd + c * np.array([0.0, 0.0, 1.0]), vd - c * np.array([0.0, 0.0, 1.0])]
    on = float(np.linalg.norm(o))
    if on > 0.1:
        parts.append(vd - c * (o / on))
    cand = np.vstack(parts)
    cand[:, 2] = np.clip(cand[:, 2], -limits.max_vertical_speed_mps, limits.max_vertical_speed_mps)
    n = np.linalg.norm(cand, axis=1)
    return cand * np.minimum(1.0, limits.max_speed_mps / np.maximum(n, 1e-12))[:, None]


def offset_candidates(
    p_m, v_mps, path_ref: tuple, taus_s: np.ndarray, commit_s: float, limits: VehicleLimits, cfg: PredictiveConfig,
    v_pipeline_mps=None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offset-path candidates: (first velocity commands (K, 3) m/s, predicted positions (K, T, 3) m at ``taus_s``,
    offsets (K, 3): lateral m, vertical m, along-speed share).

    path_ref: (a point on the mission path (m), the path velocity there (m/s)), taken as a straight line over the
    look-ahead. Candidate k flies that line shifted by (lateral d_y, vertical d_z) at s x the path speed: the
    sideways command is the square-root law ``sign(e) min(v_max, k |e|, sqrt(2 a_b |e|))`` on the offset error e
    (k = ``offset_gain_per_s``, a_b half the horizontal acceleration limit, so it settles on the offset without
    overshoot), vertical the same within the climb limit. Until ``commit_s`` (s) the prediction flies the commands
    already on their way (``v_pipeline_mps``, the last command sent, m/s; default: the present velocity held), then
    moves the velocity towards each step's command within the acceleration limits. (Holding the present velocity
    instead let successive re-plans each turn back in a little sooner than the last one predicted: the commands in
    the pipeline were already turning, and a hovering intruder's well clear was lost by 0.6 m on the hand-built test.)
    """
    q0 = np.asarray(path_ref[0], dtype=np.float64)
    vd = np.asarray(path_ref[1], dtype=np.float64)
    p0 = np.asarray(p_m, dtype=np.float64)
    v0 = np.asarray(v_mps, dtype=np.float64)
    speed = float(np.hypot(vd[0], vd[1]))
    if speed > 1e-6:
        u = np.array([vd[0], vd[1], 0.0]) / speed
    else:  # hovering on the path: any horizontal frame will do, the along-speed share is then moot
        u = np.array([1.0, 0.0, 0.0])
    n = np.array([-u[1], u[0], 0.0])
    z = np.array([0.0, 0.0, 1.0])
    rel = p0 - q0
    y0, z0 = float(rel @ n), float(rel @ z)
    lat = np.array(sorted({0.0} | {x for d in cfg.offset_lateral_m for x in (d, -d)} | {round(y0, 2)}))
    ver = np.array(sorted({0.0} | {x for d in cfg.offset_vertical_m for x in (d, -d)} | {round(z0, 2)}))
    sc = np.array(cfg.offset_speed_scales, dtype=np.float64)
    D_y, D_z, S = (a.ravel() for a in np.meshgrid(lat, ver, sc, indexing="ij"))
    a_h, _, a_z, _ = limits.channel_limits()
    a_z = a_h if a_z is None else a_z
    v_along = np.minimum(S * speed, limits.max_speed_mps)
    v_side_max = np.minimum(cfg.offset_max_speed_mps, np.sqrt(np.maximum(limits.max_speed_mps**2 - v_along**2, 0.0)))
    v_up_max = limits.max_vertical_speed_mps
    k = cfg.offset_gain_per_s

    def side_cmd(e, vmax, a_b):
        m = np.abs(e)
        return np.sign(e) * np.minimum(np.minimum(vmax, k * m), np.sqrt(2.0 * a_b * m))

    def command(y, zz):
        return (v_along[:, None] * u + side_cmd(D_y - y, v_side_max, 0.5 * a_h)[:, None] * n
                + (vd[2] + side_cmd(D_z - zz, v_up_max, 0.5 * a_z))[:, None] * z)

    K, T = len(D_y), len(taus_s)
    first = command(np.full(K, y0), np.full(K, z0))
    pos = np.empty((K, T, 3))
    p = np.broadcast_to(p0, (K, 3)).copy()
    v = np.broadcast_to(v0, (K, 3)).copy()
    v_pipe = v0 if v_pipeline_mps is None else np.asarray(v_pipeline_mps, dtype=np.float64)
    t_prev = 0.0
    for i, tau in enumerate(taus_s):  # T ~ 30 steps, vectorised over the K candidates
        dt = float(tau) - t_prev
        t_prev = float(tau)
        if dt > 0.0:
            if tau > commit_s + 1e-9 or v_pipeline_mps is not None:
                if tau > commit_s + 1e-9:
                    r = p - q0
                    dv = command(r @ n, r @ z) - v
                else:
                    dv = v_pipe - v
                dh = dv - (dv @ z)[:, None] * z
                nh = np.linalg.norm(dh, axis=1)
                dh *= np.minimum(1.0, a_h * dt / np.maximum(nh, 1e-12))[:, None]
                dz = np.clip(dv @ z, -a_z * dt, a_z * dt)
                v_new = v + dh + dz[:, None] * z
                p = p + 0.5 * (v + v_new) * dt
                v = v_new
            else:
                p = p + v * dt
        pos[:, i] = p
    return first, pos, np.stack([D_y, D_z, S], axis=1)


def candidate_cost(cand_mps: np.ndarray, v_nom_mps, v_cmd_prev_mps, cfg: PredictiveConfig,
                   lag_s: float = 0.0) -> np.ndarray:
    """Cost J (K,) of candidate velocities (K, 3) m/s: weighted deviation from the nominal, a progress term for
    falling behind the nominal along its own direction, and the change from the previous command (jerk proxy).

    lag_s: mission time already lost in this avoidance (s); with ``progress_lag_s`` > 0 the progress weight grows
    as (1 + (lag_s / progress_lag_s)^2), so waiting for a crossing intruder is cheap for a few seconds but waiting
    in front of a hovering one is not cheap for ever."""
    v_nom = np.asarray(v_nom_mps, dtype=np.float64)
    w = np.array([1.0, 1.0, cfg.vertical_weight])
    cost = np.sum((w * (cand_mps - v_nom)) ** 2, axis=1)
    speed = float(np.hypot(v_nom[0], v_nom[1]))
    if speed > 1e-6:
        u = np.array([v_nom[0], v_nom[1], 0.0]) / speed
        w_p = cfg.progress_weight * (1.0 + (lag_s / cfg.progress_lag_s) ** 2 if cfg.progress_lag_s > 0.0 else 1.0)
        cost += w_p * np.maximum(speed - cand_mps @ u, 0.0) ** 2
    return cost + cfg.jerk_weight * np.sum((cand_mps - np.asarray(v_cmd_prev_mps)) ** 2, axis=1)


def _choose_offset(t_ns, p_m, v_mps, v_cmd_prev_mps, path_ref, tracks, taus, after, commit, now, limits, volumes,
                   cfg: PredictiveConfig, v_pipeline_mps=None):
    """The least-cost conflict-free offset-path candidate: (velocity command m/s, its margin, offset (3,)) or None.

    Cost: ``offset_cost_weight`` (d_y^2 + (vertical_weight d_z)^2) for the deviation itself, ``progress_weight``
    (1 - s)^2 |v_d|^2 for falling behind (s^2 - 1 above the path speed, unweighted), and ``jerk_weight`` x the change
    of the command from the previous one.
    """
    first, pos, offs = offset_candidates(p_m, v_mps, path_ref, taus, commit, limits, cfg, v_pipeline_mps)
    dh, dv, sh, sv = _separations(pos[:, after], tracks, t_ns, taus[after], cfg, cfg.manoeuvre_probe_turn_rate_radps)
    worst = relative_worst(_margin(dh, dv, sh, sv, volumes.well_clear_h_m, volumes.well_clear_v_m, True), now)
    ok = worst >= cfg.offset_margin
    if not np.any(ok):
        return None
    vd = np.asarray(path_ref[1], dtype=np.float64)
    sp2 = float(vd[0] ** 2 + vd[1] ** 2)
    s = offs[:, 2]
    cost = cfg.offset_cost_weight * (offs[:, 0] ** 2 + (cfg.vertical_weight * offs[:, 1]) ** 2)
    cost += cfg.progress_weight * np.maximum(1.0 - s, 0.0) ** 2 * sp2 + np.maximum(s - 1.0, 0.0) ** 2 * sp2
    cost += cfg.jerk_weight * np.sum((first - np.asarray(v_cmd_prev_mps, dtype=np.float64)) ** 2, axis=1)
    k = int(np.argmin(np.where(ok, cost, np.inf)))
    return first[k].copy(), float(worst[k]), offs[k].copy()


def _lane_distance(tracks: Sequence[TrackEstimate], t_ns: int, taus_s: np.ndarray, volumes: AvoidanceVolumes,
                   cfg: PredictiveConfig) -> tuple[np.ndarray, np.ndarray]:
    """Intruder hypotheses' predicted positions (H, T, 3) m and the lateral distance (H, T) m the probe needs from
    each: well clear with the ``wc_buffer`` share plus the sigma shrink."""
    mu, sh, _ = _intruder_bands(tracks, t_ns, taus_s, cfg)
    return mu, volumes.well_clear_h_m * (1.0 + cfg.wc_buffer) + sh


def _lane_cost(own_m: np.ndarray, mu_m: np.ndarray, need_m: np.ndarray, v_path_mps, cfg: PredictiveConfig) -> np.ndarray:
    """``yield_lane_weight`` x the mean squared shortfall (K,) of each candidate path's (K, T, 3) lateral distance,
    across the path direction ``v_path_mps``, from each yielded intruder (H, T, 3) below ``need_m`` (H, T), summed
    over the intruders: running ahead of an overtaking intruder in its lane keeps well clear but never ends the
    encounter, stepping out of the lane and letting it pass does."""
    vd = np.asarray(v_path_mps, dtype=np.float64)
    sp = float(np.hypot(vd[0], vd[1]))
    n = np.array([-vd[1], vd[0], 0.0]) / sp if sp > 1e-6 else np.array([0.0, 1.0, 0.0])
    lat = np.abs((own_m[:, None, :, :] - mu_m[None]) @ n)  # (K, H, T)
    short = np.maximum(need_m[None] - lat, 0.0)
    return cfg.yield_lane_weight * np.sum(np.mean(short**2, axis=2), axis=1)


def choose_velocity(
    t_ns: int,
    p_m,
    v_mps,
    v_nom_mps,
    v_cmd_prev_mps,
    tracks: Sequence[TrackEstimate],
    latency_s: float,
    limits: VehicleLimits,
    volumes: AvoidanceVolumes,
    cfg: PredictiveConfig,
    search_always: bool = False,
    path_ref: tuple | None = None,
    v_pipeline_mps=None,
    lag_s: float = 0.0,
    yield_tracks: Sequence[TrackEstimate] = (),
) -> AvoidanceChoice:
    """Least-deviating conflict-free velocity (m/s) for the ownship at ``p_m`` (m) moving at ``v_mps`` (m/s).

    v_nom_mps: the mission's velocity target; v_cmd_prev_mps: the last command (jerk proxy); latency_s: sensing to
    actuation (s). The nominal is returned untouched when it is conflict-free, unless ``search_always``.
    path_ref: (a point on the mission path (m), the path's velocity there (m/s)); with ``cfg.offset_weight`` > 0 the
    cost also counts each candidate's mean squared predicted offset from that path line (m^2) over the look-ahead,
    the cross-track deviation itself: a velocity cost alone ranks "run alongside the intruder at 1 m/s for 10 s"
    below "slow down for 3 s".
    yield_tracks: tracks overtaking from behind that the ownship lets pass (``PredictiveConfig.yield_overtaking``;
    ``v_nom_mps`` is then the slowed reference): sidesteps at the reference speed join the candidates, and each
    candidate pays for its lateral shortfall from the tracks' lanes (see :func:`_lane_cost`).
    """
    taus = np.arange(0.0, cfg.lookahead_s + 1e-9, cfg.probe_dt_s)
    a_h, j_h, a_z, _ = limits.channel_limits()
    # The probe plans with the split horizontal share a_h although the shaper gives the horizontal channel the whole
    # 3-D acceleration while the height is held: the margin goes to the unmodelled wind-down and autopilot lag
    # (planning with the full 2.5 m/s^2 let a hovering intruder into well clear by 0.1 m on the hand-built test).
    commit = latency_s + 0.5 * a_h / j_h
    after = taus >= commit - 1e-9  # before the command acts nothing can change
    v_nom = np.asarray(v_nom_mps, dtype=np.float64)
    wc = (volumes.well_clear_h_m, volumes.well_clear_v_m, True)
    # The nominal alone first: without a conflict the search is not needed (the common case, and cheap).
    own0 = ownship_positions(p_m, v_mps, v_nom[None], taus, commit, a_h, a_z)
    if not tracks:
        return AvoidanceChoice(v_nom.copy(), float("inf"), True, False, float("inf"), 0)
    sep_now = _separations(np.asarray(p_m, dtype=np.float64)[None, None], tracks, t_ns, np.zeros(1), cfg)
    now = float(_margin(*sep_now, *wc)[0, 0])  # the present geometry: the floor when already inside well clear
    w_probe = cfg.manoeuvre_probe_turn_rate_radps
    nominal_margin = float(relative_worst(_margin(*_separations(own0[:, after], tracks, t_ns, taus[after], cfg,
                                                                w_probe), *wc), now)[0])
    if nominal_margin >= 0.0 and not search_always:
        return AvoidanceChoice(v_nom.copy(), nominal_margin, True, False, nominal_margin, 0)
    if path_ref is not None and cfg.path_offsets:
        off = _choose_offset(t_ns, p_m, v_mps, v_cmd_prev_mps, path_ref, tracks, taus, after, commit, now, limits,
                             volumes, cfg, v_pipeline_mps)
        if off is not None:
            return AvoidanceChoice(off[0], off[1], True, nominal_margin < 0.0, nominal_margin, 0, offset=off[2])
    cand = candidate_velocities(v_nom, v_cmd_prev_mps, limits, cfg)
    speed = float(np.hypot(v_nom[0], v_nom[1]))
    if speed > 1e-6:
        # Speed control: the nominal direction at each intruder's along-track speed (in-trail traffic is resolved
        # by matching its speed, with no cross-track deviation at all).
        u = np.array([v_nom[0], v_nom[1], 0.0]) / speed
        along = np.clip([float(tr.velocity_mps @ u) for tr in tracks], 0.0, limits.max_speed_mps)
        # Only traffic that moves along the path at half the nominal speed or more: stopping behind a hovering
        # or crawling intruder would be "no deviation" for ever.
        along = along[along >= 0.5 * speed]
        across = v_nom - float(v_nom @ u) * u  # keep the nominal's cross-track (path-keeping) part
        cand = np.vstack([cand, along[:, None] * u + across])
    if path_ref is not None and cfg.path_candidates:
        cand = np.vstack([cand, path_candidates(p_m, path_ref, limits, cfg)])
    lane_d = None
    if yield_tracks and path_ref is not None:
        if cfg.path_candidates and speed > 1e-6:  # the sidesteps at the slowed reference speed
            cand = np.vstack([cand, path_candidates(p_m, (path_ref[0], v_nom), limits, cfg)])
        lane_d = _lane_distance(yield_tracks, t_ns, taus, volumes, cfg)
    own = ownship_positions(p_m, v_mps, cand, taus, commit, a_h, a_z)
    dh, dv, sh, sv = _separations(own[:, after], tracks, t_ns, taus[after], cfg, w_probe)
    cost = candidate_cost(cand, v_nom, v_cmd_prev_mps, cfg, lag_s)
    cost_v = cost  # the velocity cost alone (best effort may rank by it, best_effort_offset_cost)
    if path_ref is not None and cfg.offset_weight > 0.0:
        q0 = np.asarray(path_ref[0], dtype=np.float64)
        vd = np.asarray(path_ref[1], dtype=np.float64)
        n = float(np.linalg.norm(vd))
        d = own - q0  # (K, T, 3) from the path point; the offset is the part across the path direction
        back = np.zeros(d.shape[:2])
        if n > 1e-6:
            u3 = vd / n
            along = d @ u3
            d = d - along[..., None] * u3
            # Backing away along the path is no offset from its line, but it is no resolution either: in front of a
            # head-on intruder it is conflict-free for any look-ahead and it retreated 20 m (offset_weight 2).
            back = np.minimum(along, 0.0) ** 2
        off2 = np.sum(d**2, axis=2) + back
        band = cfg.offset_deadband_m if lane_d is None else max(cfg.offset_deadband_m, float(lane_d[1].max()))
        if band > 0.0:
            # The offset any sidestep needs costs nothing; running far off (ahead of a crossing intruder) does.
            off2 = np.maximum(np.sqrt(off2) - band, 0.0) ** 2
        cost = cost + cfg.offset_weight * np.mean(off2, axis=1)
    if lane_d is not None:
        cost = cost + _lane_cost(own[:, after], lane_d[0][:, after], lane_d[1][:, after], path_ref[1], cfg)
    m_wc = _margin(dh, dv, sh, sv, *wc)  # (K, T) well-clear margin after the command acts
    worst = relative_worst(m_wc, now)
    fast = cfg.timing_robust_share * latency_s + 0.5 * a_h / j_h
    if cfg.timing_robust and fast < commit - 1e-9:  # (with no latency left the two responses are the same)
        # The same candidates acting at once (after the jerk ramp only): a vehicle that answers sooner than the
        # assumed latency turns in sooner too, and a turn back towards the path beside the intruder that is clear
        # only because the ownship "keeps drifting outwards for 0.5 s" is not clear.
        af = taus >= fast - 1e-9
        own_f = ownship_positions(p_m, v_mps, cand, taus, fast, a_h, a_z)
        worst = np.minimum(worst, relative_worst(_margin(*_separations(own_f[:, af], tracks, t_ns, taus[af], cfg,
                                                                      w_probe), *wc), now))
    ok = worst >= 0.0
    if cfg.proximity_weight > 0.0:
        # Staying near the intruder costs too: an escape that runs along beside a crossing intruder is conflict-free
        # over the look-ahead, but the separation never opens and the ownship ends far off the path.
        cost = cost + cfg.proximity_weight * np.mean(np.maximum(cfg.proximity_margin - m_wc, 0.0) ** 2, axis=1)
    if np.any(ok):
        if cfg.wc_buffer > 0.0 and np.any(worst >= cfg.wc_buffer):
            # The offset cost pulls the cheapest escape to the edge of well clear, where small prediction errors
            # lose it: prefer those that keep a buffer, plain well clear only when none does.
            ok = worst >= cfg.wc_buffer
        k = int(np.argmin(np.where(ok, cost, np.inf)))
        return AvoidanceChoice(cand[k].copy(), float(worst[k]), True, nominal_margin < 0.0, nominal_margin, 0)
    # No candidate avoids a deeper intrusion: keep the NMAC cylinder (with uncertainty) as far off as possible, the
    # mean margin over the look-ahead breaking ties (a candidate that gets out sooner), plus a share of the cost so
    # that the choice stays steady from step to step.
    f = cfg.best_effort_sigma_factor
    if cfg.manoeuvre_turn_rate_radps > 0.0:
        # The NMAC margin must hold whichever way the intruder turns (worst over the straight and turning paths).
        dh_t, dv_t, sh_t, sv_t = _separations(own[:, after], tracks, t_ns, taus[after], cfg,
                                              cfg.manoeuvre_turn_rate_radps)
        m_n = _margin(dh_t, dv_t, f * sh_t, f * sv_t, volumes.nmac_h_m, volumes.nmac_v_m, True)
    else:
        m_n = _margin(dh, dv, f * sh, f * sv, volumes.nmac_h_m, volumes.nmac_v_m, True)
    worst_n = m_n.min(axis=1)
    if cfg.best_effort_margin_cap is not None:
        # Beyond the cap every candidate is safe enough: the cost, not the margin, should then pick (else the
        # ownship runs as far as it can, which is deviation without benefit).
        worst_n = np.minimum(worst_n, cfg.best_effort_margin_cap)
    score = worst_n + cfg.best_effort_mean_weight * np.minimum(m_n, 1.0).mean(axis=1)
    # ... and regaining well clear soon: the mean well-clear intrusion over the look-ahead (an escape that keeps the
    # NMAC margin by outrunning an overtaking intruder never ends the conflict; stepping aside or up does).
    score = score + cfg.best_effort_wc_weight * np.minimum(m_wc, 0.0).mean(axis=1)
    # Commitment: in a symmetric geometry (head-on) left and right score alike and noise flips the choice every
    # step, which the command shaping averages into no turn at all; changing one's mind must pay.
    change = np.sum((cand - np.asarray(v_cmd_prev_mps, dtype=np.float64)) ** 2, axis=1)
    be_cost = cost if cfg.best_effort_offset_cost else cost_v
    k = int(np.argmax(score - cfg.best_effort_cost_weight * be_cost - cfg.commit_weight * change))
    # The escape trigger: the nominal's (candidate 0) mean predicted path inside NMAC, without the sigma shrink (with
    # it, a young track's 2 m of shrink makes every close pass look like an NMAC).
    m_nom = _margin(dh[:1], dv[:1], sh, sv, volumes.nmac_h_m, volumes.nmac_v_m, False)[0]
    hit = np.flatnonzero(m_nom < 0.0)
    t_nmac = float(taus[after][hit[0]]) if hit.size else float("inf")
    return AvoidanceChoice(cand[k].copy(), float(worst[k]), False, nominal_margin < 0.0, nominal_margin, 1, t_nmac)

