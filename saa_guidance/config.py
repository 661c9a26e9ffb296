"""Guidance configuration: one validated pydantic tree with defaults for a Freefly ALTA-class hexacopter meeting a
small drone (issue 7). Distances are between vehicle centres.

Defaults:
- limits like ArduCopter/PX4 multirotor defaults: 2.5 m/s^2 (WPNAV_ACCEL), 5 m/s^3 (PSC_JERK_XY);
- 0.5 s from the LIDAR scan that sees the intruder to the autopilot acting on the setpoint;
- contact 1.2 m, NMAC 2 m horizontal / 1 m vertical, well clear 4 m horizontal / 2 m vertical.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, ValidationError, model_validator

from hw.config_base import StrictConfig
from hw.errors import ConfigError

__all__ = [
    "AvoidanceVolumes",
    "FollowerConfig",
    "GuidanceConfig",
    "PotentialFieldConfig",
    "PredictiveConfig",
    "VehicleLimits",
]

Policy = Literal["none", "potential_field", "predictive"]


_Strict = StrictConfig  # extra keys forbidden, frozen, floats finite


class VehicleLimits(_Strict):
    """Kinematic limits every setpoint stream respects."""

    max_speed_mps: float = Field(5.0, gt=0, description="horizontal + vertical speed limit, m/s")
    max_vertical_speed_mps: float = Field(1.5, gt=0, description="climb/descent limit, m/s")
    max_accel_mps2: float = Field(2.5, gt=0, description="m/s^2")
    max_jerk_mps3: float = Field(5.0, gt=0, description="m/s^3")
    max_vertical_accel_mps2: float | None = Field(
        1.0, gt=0,
        description="vertical acceleration limit, m/s^2 (ArduCopter WPNAV_ACCEL_Z; None: max_accel_mps2 on the 3-D "
        "norm, which asks the autopilot for more climb acceleration than it gives and spikes its vertical jerk)",
    )
    max_yaw_rate_radps: float = Field(0.5, gt=0, description="rad/s")

    def channel_limits(self) -> tuple[float, float, float | None, float | None]:
        """(horizontal accel m/s^2, horizontal jerk m/s^3, vertical accel, vertical jerk) of the shaped command.

        With a vertical limit the two channels are shaped separately and the 3-D limits are split between them
        so that both at their limit stay within ``max_accel_mps2`` / ``max_jerk_mps3``: the vertical channel
        gets ``a_z`` and ``j a_z / a`` (its ramp takes as long as the horizontal one), the horizontal one the
        rest (``sqrt(a^2 - a_z^2)``, ``sqrt(j^2 - j_z^2)``). Without one: the 3-D limits on the 3-D vector, (a, j,
        None, None).
        """
        a, j, a_z = self.max_accel_mps2, self.max_jerk_mps3, self.max_vertical_accel_mps2
        if a_z is None:
            return a, j, None, None
        a_z = min(a_z, a)
        j_z = j * a_z / a
        return float(np.sqrt(max(a * a - a_z * a_z, 1e-12))), float(np.sqrt(max(j * j - j_z * j_z, 1e-12))), a_z, j_z


class AvoidanceVolumes(_Strict):
    """Separation thresholds (m), between centres."""

    contact_m: float = Field(1.2, gt=0)
    nmac_h_m: float = Field(2.0, gt=0)
    nmac_v_m: float = Field(1.0, gt=0)
    well_clear_h_m: float = Field(4.0, gt=0)
    well_clear_v_m: float = Field(2.0, gt=0)

    @model_validator(mode="after")
    def _nested(self) -> AvoidanceVolumes:
        if not self.contact_m <= self.nmac_h_m <= self.well_clear_h_m:
            raise ValueError(
                f"AvoidanceVolumes: need contact_m <= nmac_h_m <= well_clear_h_m, got "
                f"{self.contact_m} / {self.nmac_h_m} / {self.well_clear_h_m}"
            )
        if self.nmac_v_m > self.well_clear_v_m:
            raise ValueError(
                f"AvoidanceVolumes: need nmac_v_m <= well_clear_v_m, got {self.nmac_v_m} / {self.well_clear_v_m}"
            )
        return self


class FollowerConfig(_Strict):
    """Path following: v_cmd = v_d + k_p (p_d - p), shaped to the vehicle limits."""

    position_gain_per_s: float = Field(0.8, gt=0, le=5.0, description="k_p, 1/s")
    feedforward_lead_s: float = Field(
        0.5, ge=0, le=2.0,
        description="t_ff in v_d + t_ff a_d: the command leads the mission's speed changes by about the autopilot's "
        "velocity lag, s. 0.3 until session 27: the fitted ArduCopter lags more, and an ownship that arrived at the "
        "end of its mission early (after passing fast) overshot the last waypoint by 0.5 m, off the path when the "
        "encounter ended. Seed 7, 1000, predictive: the same NMACs, LoWC 412 -> 415, not back 38 -> 30, return p95 "
        "13.5 -> 12.5 s, dev p95 7.60 -> 7.50 m; the field's return p95 11.8 -> 11.7 s; 60 unequipped flights: mean "
        "max deviation at the corner 0.165 -> 0.111 m (0.7: 0.064 m, peak jerk 1.60 -> 2.07 m/s^3)",
    )
    yaw_gain_per_s: float = Field(1.0, ge=0, description="yaw-rate gain towards the path heading, 1/s")
    min_speed_for_heading_mps: float = Field(0.3, ge=0, description="below this the heading is held")


class PotentialFieldConfig(_Strict):
    """The thesis baseline: repulsion k / d^2 away from the intruder inside ``threshold_m``."""

    threshold_m: float = Field(8.0, gt=0, description="repulsion acts inside this 3-D distance, m")
    gain_m3ps: float = Field(12.0, gt=0, description="k in v_rep = k / d^2, m^3/s")
    min_distance_m: float = Field(0.5, gt=0, description="d is floored here so the field stays finite, m")


class PredictiveConfig(_Strict):
    """Predictive avoidance: conflict probe over a look-ahead and a sampled least-deviation velocity search."""

    vertical_prediction: bool = Field(False, description="use the predicted climb of the intruder (else its height now)")
    vertical_prediction_confirmed: bool = Field(
        False,
        description="use the predicted climb of confirmed tracks (young ones' climb rates are spurious). It fixed a "
        "climbing intruder held at its height below the field of view being re-met on the hand-back, but off by "
        "default: with the four options below on, 43 envelope NMACs against 37 off (1000 encounters, seed 7)",
    )
    use_tentative_tracks: bool = Field(
        True, description="also avoid tentative tracks: 0.2 s earlier, at the price of the odd clutter-driven swerve"
    )
    lookahead_s: float = Field(
        6.0, gt=0, le=30.0,
        description="conflict probe horizon, s. Shorter (session 18, seed 7, the 691 envelope encounters, predictive; "
        "6 s: 15 NMACs, LoWC 174, return p95 11.85 s, dev p95 7.88 m, the field's dev p95 there 8.34 m): 5.5: 14 (899 "
        "new; 752, 855 fixed), LoWC 181, 11.65 s, 8.13 m; 5.0: 13 (752, 855 fixed, none new), 169, 11.6 s, 8.35 m; "
        "4.5: 13 (the same), 168, 11.8 s, 8.94 m; with the camera at its rates, 4.5: 12 against 12, dev 7.86 -> 8.97 "
        "m. Later avoidance needs larger deviations, and at 5.5 four hand-built encounter tests fail (the crossing "
        "intruder let pass, the return lead, the slow in-trail and slow encounters passed), so 6 stays",
    )
    probe_dt_s: float = Field(
        0.2, gt=0, le=1.0,
        description="probe time step, s (a sampled closest approach errs by about (v_rel dt / 2)^2 / (2 d): 3 cm at "
        "5 m/s and 4 m, against half the search's cost at 0.1 s)",
    )
    uncertainty: Literal["sigma_points", "inflate"] = Field(
        "inflate",
        description="velocity sigma-point paths, or one path shrunk by its position sigma. sigma_points (session 28, "
        "the issue's 1500 encounters, seed 7, predictive, against inflate): envelope NMACs 27 -> 42 (17 new, 211 and "
        "773 fixed), LoWC 659 -> 622, not back on the path at the end 26 -> 178 (return p95 never), dev p95 7.80 -> "
        "9.57 m, 1.7x the time",
    )
    sigma_scale: float = Field(2.0, ge=0, description="separation is reduced by this many position sigmas")
    max_sigma_m: float = Field(
        1.0, ge=0,
        description="cap on the per-axis sigma used (far-horizon covariance would block every escape), m. 0.75 "
        "(session 15, 400 encounters, seed 11): return p95 12.0 -> 10.8 s, dev p95 7.68 -> 6.75 m, but 3 new "
        "envelope NMACs and LoWC 172 -> 198 of 400. 0.9 (session 19): seed 11 return p95 12.0 -> 11.5 s (the "
        "field's 11.5), dev p95 7.68 -> 7.24 m, LoWC 172 -> 186, envelope NMACs 11 (none new); seed 7, 1000: "
        "envelope NMACs 15 -> 20 (102, 741, 747, 899, 921 new), LoWC 412 -> 422, return p95 11.3 -> 11.2 s",
    )
    n_headings: int = Field(24, ge=4, le=180, description="sampled horizontal directions")
    speed_fractions: tuple[float, ...] = Field((0.1, 0.25, 0.45, 0.7, 1.0), description="of max_speed_mps")
    nominal_scales: tuple[float, ...] = Field((0.25, 0.5, 0.75), description="slowed copies of the nominal velocity")
    vertical_speeds_mps: tuple[float, ...] = Field(
        (0.0, -1.0, 1.0, -1.5, 1.5), description="sampled climb rates, m/s (clipped to max_vertical_speed_mps)"
    )
    jerk_weight: float = Field(0.5, ge=0, description="weight of the command change (jerk proxy) in the cost")
    commit_weight: float = Field(
        0.05, ge=0,
        description="best effort: penalty per (m/s)^2 of change from the last choice (on entering best effort: "
        "the last command, the nominal). Measured in session 16, only against a previous best-effort choice (on "
        "entry, reversing in front of a slow head-on paid 0.8 for a margin gain of 0.1): seed 7, 691 envelope "
        "encounters, 15 NMACs (154, 747 new; 394, 855 fixed), LoWC 174 -> 175, envelope return p95 11.85 -> "
        "11.95 s, dev p95 7.88 -> 8.00 m; not adopted. Session 22, against side flips like 292's: the way out (side "
        "of the intruder passed x climb / level / descent) chosen first, on the best quantile-0.25 NMAC margin over "
        "64 seeded sampled futures (velocity and position from the track covariance, turns +-0.4 rad/s; weight 10, "
        "cap 0.5), the inflated ranking within it: seed 7, 1000: envelope NMACs 14 -> 13 (292 fixed), LoWC 412 both, "
        "but all NMACs 212 -> 214 (354, 366, 481, 517 new, crossings outside the envelope where small differences "
        "in the classes' sampled scores, 366: 0.16 against 0.14, decided against the inflated ranking), 1.7x the "
        "battery's time; with a dead band on the class scores or only among classes the inflated ranking ties, 292 "
        "is not fixed; with constant-velocity futures mixed in, the same 214; not adopted. Session 24, a score "
        "penalty of 0.3 on best-effort candidates that pass a close track on the other side than the previous "
        "best-effort choice: 292 no longer flips (min separation 1.71 -> 1.90 m, still an NMAC: every candidate's "
        "worst margin is then about -1.26 and the change penalty keeps the lateral escape at 1.6-2.0 m/s); seed 7, "
        "1000: envelope NMACs 14 -> 15 (849 new, none fixed), LoWC 412 -> 409, dev p95 7.60 -> 7.67 m; not adopted. "
        "Session 28, the same penalty on the issue's 1500 encounters (seed 7): 27 -> 28 (849 new, none fixed; "
        "1003, a young track's velocity flipping the side, passes at 0.39 m against 0.51), return p95 11.8 -> 12.3 s",
    )
    best_effort_mean_weight: float = Field(
        0.2, ge=0,
        description="best effort: weight of the mean NMAC margin over the look-ahead; when the worst margin is the "
        "same for every candidate (the intruder arrives before any command acts) it is what makes the escape big. "
        "Ranking by the worst margin alone instead (this and the other terms only among the candidates at the best "
        "worst margin; session 16, seed 7, 691 envelope encounters): 14 NMACs (205, 508 new; 773, 778, 855 "
        "fixed), LoWC 174 -> 134, but envelope dev p95 7.88 -> 11.0 m and return p95 11.85 -> 13.3 s; within 0.05 "
        "or 0.15 of the best, or only when the nominal is inside NMAC within 2-3 s: none of the 15 fixed",
    )
    best_effort_cost_weight: float = Field(0.002, ge=0, description="share of J in the best-effort ranking")
    best_effort_offset_cost: bool = Field(
        True,
        description="best effort: the cost share in the ranking includes the offset_weight term (else the velocity "
        "cost only, as before the offset cost). Kept: the velocity cost alone gave LoWC rate 0.560 against 0.557, 11 "
        "envelope NMACs against 10, dev p95 8.55 m against 7.58 (300 encounters, seed 3)",
    )
    best_effort_wc_weight: float = Field(
        0.5, ge=0,
        description="best effort: weight of the mean well-clear intrusion depth over the look-ahead; without it an "
        "escape that merely stays ahead of an overtaking intruder (NMAC kept, well clear never regained) wins for ever",
    )
    progress_weight: float = Field(
        7.0, ge=0,
        description="extra weight on falling behind the nominal along-track speed (else it stops in front of a "
        "hovering intruder for ever; in-trail traffic at half the speed or more has its own speed-matched "
        "candidate). 3 until session 10, when the slow encounters' long excursions were traced to it: braking or "
        "creeping sideways at the mission speed in front of a slow or hovering intruder was cheaper than "
        "sidestepping and passing. 1000 encounters, seed 7, predictive only, against 3 (envelope NMACs 29, LoWC "
        "469, return p95 13.1 s, dev p95 7.89 m; potential field 12.2 s / 7.91 m): 5: 28 (none new), 460, 12.0 s, "
        "7.81 m; 6: 28, 463, 11.6 s, 7.61 m; 7: 28 (2 new, 3 fixed), 459, 11.2 s, 7.65 m; 10: 30, 460, 11.1 s, "
        "7.66 m. 400 encounters, seed 11, 3 -> 7: envelope NMACs 16 -> 15 of 271, LoWC rate 0.477 -> 0.470, return "
        "p95 13.9 -> 11.8 s (potential field 12.5 s), dev p95 7.63 -> 7.68 m (7.87 m)",
    )
    progress_lag_s: float = Field(
        0.0, ge=0,
        description="the progress weight grows as 1 + (lag / this)^2 with the mission time lost in the present "
        "avoidance (0: constant), s. Meant against waiting for ever in front of a hovering intruder at a large "
        "offset_weight; off: with offset_weight 2 at 3 s it took dev p95 4.6 -> 5.5 m and return p95 12.7 -> 12.9 s "
        "(with path_candidates 14.3 s) on the seed-3 battery",
    )
    vertical_weight: float = Field(2.0, ge=0, description="extra weight on vertical deviation (altitude is mission)")
    offset_weight: float = Field(
        0.5, ge=0,
        description="weight of the candidate's mean squared predicted offset from the mission path line over the "
        "look-ahead (backing away along it counts), per m^2 (the deviation the battery measures; 0: velocity cost "
        "only, the default until session 4, when a small swerve ahead of a crossing intruder was cheaper than "
        "letting it pass and the ownship ran ahead of it 10-15 m off the path). (150-encounter batteries, seeds 3 / 11: committed defaults dev p95 9.9 / 10.5 m, return p95 18.7 / 17.9 s, 8 / 7 envelope NMACs; potential field 9.6 / 7.7 m, 12.8 / 12.6 s): 0.5 with path_candidates: "
        "7.2 / 8.0 m, 15.9 / 17.0 s, 4 / 8 NMACs; 1: 6.1 m, 15.8 s, 5 (seed 3); 2: 4.6 / 3.9 m, 12.7 / 13.3 s, "
        "7 / 11 NMACs, and it waits for ever in front of a hovering intruder; 3: 4.3 m, 12.3 s, 9 (seed 3). The "
        "price of 0.5: the constant-velocity candidates drift less when they side-step slowly, so slow encounters "
        "creep (the hand-built hovering intruder is passed at 3.83 m instead of 4.15 m, a 1.3 m/s head-on keeps "
        "the ownship 27 s off the path instead of 15 s)",
    )
    path_candidates: bool = Field(
        True,
        description="path-relative candidates beside the absolute heading grid: the path's feed-forward velocity "
        "sped up (path_speed_scales), plus sidesteps across it and up/down (path_sidestep_mps) and moves back "
        "towards the path at those speeds. Seed-3 battery: with offset_weight 0.5 7 -> 4 envelope NMACs "
        "(dev p95 7.4 -> 7.3 m, return p95 15.6 -> 16.1 s); alone (offset_weight 0) 8 -> 6 NMACs but dev p95 "
        "9.9 -> 10.7 m, return p95 18.7 -> 19.2 s",
    )
    path_speed_scales: tuple[float, ...] = Field(
        (1.25, 1.5), description="path_candidates: the feed-forward velocity times these (clipped to the limits)"
    )
    path_sidestep_mps: tuple[float, ...] = Field(
        (0.5, 1.0, 2.0), description="path_candidates: lateral, vertical and back-to-path speeds added to it, m/s"
    )
    path_offsets: bool = Field(
        False,
        description="offset planner first: candidates are the mission path shifted sideways / up or down by "
        "offset_lateral_m x offset_vertical_m and flown at offset_speed_scales of the path speed (the ownship holds "
        "the offset instead of drifting on a constant velocity); the least cost conflict-free one is flown, the "
        "velocity search only runs when none is conflict-free. Off: on the seed-3 battery dev p95 9.7 m, return "
        "p95 16.3 s, 7 envelope NMACs (committed defaults 9.9 m, 18.7 s, 8): it picks the nearest offset that is "
        "conflict-free over the look-ahead, often the side a crossing intruder is heading to, and falls back to "
        "best effort when that closes",
    )
    offset_lateral_m: tuple[float, ...] = Field(
        (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 6.5, 7.0, 8.0, 10.0),
        description="path_offsets: lateral offsets tried on either side, m",
    )
    offset_vertical_m: tuple[float, ...] = Field((0.0, 1.5, 2.5), description="path_offsets: up and down, m")
    offset_speed_scales: tuple[float, ...] = Field(
        (0.5, 1.0, 1.5),
        description="path_offsets: along-path speed as a share of the path's (0 is left out: stopping in front of a "
        "hovering intruder stays conflict-free over any look-ahead, and it waited there for ever)"
    )
    offset_cost_weight: float = Field(
        1.0, ge=0, description="path_offsets: cost per m^2 of lateral offset (vertical: times vertical_weight^2)"
    )
    offset_margin: float = Field(
        0.05, ge=0, description="path_offsets: an offset plan needs this well-clear margin (share of well clear)"
    )
    offset_gain_per_s: float = Field(1.0, gt=0, description="path_offsets: offset error to sideways speed, 1/s")
    offset_max_speed_mps: float = Field(3.0, gt=0, description="path_offsets: sideways speed cap, m/s")
    offset_deadband_m: float = Field(
        0.0, ge=0,
        description="offset_weight counts only the offset beyond this, m (0: all of it). Off: with offset_weight 2 "
        "on the seed-3 battery 3 m gave dev p95 5.8 m, return p95 19.9 s, 10 envelope NMACs; 4 m 6.1 m, 19.0 s, 8 "
        "(2 without a dead band: 4.6 m, 12.7 s, 7)",
    )
    wc_buffer: float = Field(
        0.15, ge=0, le=1.0,
        description="the least-cost conflict-free candidate is chosen among those whose worst predicted well-clear "
        "margin is at least this share of well clear (0.15: 4.6 m / 2.3 m), falling back to plain well clear when "
        "none does; the conflict probe itself is unchanged (0: off). Against the offset cost pulling the escape to "
        "the edge of well clear. 1000 encounters, seed 7, 0 -> 0.15: LoWC rate 0.551 -> 0.520, 38 -> 36 envelope "
        "NMACs (6 new, 8 fixed), dev p95 7.46 -> 7.44 m, return p95 16.4 -> 16.3 s, jerk max 4.77 -> 4.80 m/s^3. "
        "300-encounter batteries, seeds 3 / 11, against 0: LoWC rate 0.557 / 0.580 -> 0.540 / 0.560, envelope NMACs "
        "10 / 14 -> 11 / 14 (dev p95 7.58 / 7.47 -> 7.58 / 7.46 m, return p95 16.7 / 17.2 -> 16.9 / 16.9 s); 0.1 gave "
        "0.550 / 0.560 and 12 / 12. 0.2 waits for ever in front of the hand-built hovering intruder (stopping keeps "
        "the buffer, passing does not)",
    )
    pass_speed_boost_mps: float = Field(
        1.5, ge=0,
        description="while avoiding traffic that is not coming at the ownship (every track's velocity along the "
        "path at least pass_min_along_mps, none crossing it faster than pass_max_cross_mps), the search's reference along-path speed is the mission's plus this "
        "(capped at pass_max_speed_mps): slow, in-trail and hovering intruders are passed quickly instead of being "
        "trailed, m/s (0: off). 1000 encounters, seed 7, predictive only, against the session-6 defaults (return p95 "
        "15.7 s, 35 envelope NMACs, dev p95 7.44 m): 1.5 alone 12.6 s, 33, 7.24 m; 1.0: 14.2 s, 34; 2.5 (cap 5): 13.9 "
        "s, 33; with handback_hover_check on, 2.0: 12.6 s, 34 against 1.5: 12.5 s, 32",
    )
    pass_max_speed_mps: float = Field(4.0, gt=0, description="pass_speed_boost_mps: cap on the boosted speed, m/s")
    pass_max_cross_mps: float = Field(
        1.0, ge=0,
        description="pass_speed_boost_mps: boost only when no track crosses the path faster than this, m/s (a "
        "crossing intruder is let pass by slowing; speeding up ran ahead of it, 4.9 m off the path in the "
        "hand-built 30 deg overtaking-crossing test). Its price on the seed-7 battery with everything else on: "
        "return p95 12.6 -> 13.0 s, dev p95 7.50 -> 7.85 m, 29 -> 30 envelope NMACs",
    )
    pass_min_along_mps: float = Field(
        -0.5, description="pass_speed_boost_mps: boost only when every track moves along the path at least this fast, m/s"
    )
    yield_overtaking: bool = Field(
        True,
        description="yield to traffic overtaking from behind: while avoiding a track that moves along the path at "
        "least yield_min_closing_mps faster than the mission and is not yet yield_pass_margin_m ahead of the "
        "ownship, the search's reference is the mission velocity times yield_speed_scale (let it pass, instead of "
        "running ahead of it for the rest of the encounter), the path-relative sidesteps are added at that slowed "
        "speed, and each candidate pays yield_lane_weight x its mean squared shortfall of lateral distance from "
        "the track's lane below the distance the probe needs (well clear with wc_buffer plus the sigma shrink); "
        "the offset cost then counts only the offset beyond that distance. Session 27, seed 7, 1000 encounters, "
        "with the follower's 0.5 s feed-forward lead, against off: the same 14 envelope and 212 NMACs, LoWC 415 -> "
        "414, flights not back on the path 30 -> 15, return p95 12.5 -> 11.5 s (the field's 11.7), dev p95 7.50 -> "
        "7.57 m (8.02). Before the start conditions (confirmed, behind, yield_start_range_m, yield_max_angle_deg) it "
        "also yielded to turning and 30 deg crossing intruders: 3 new envelope NMACs (249, 492, 795); with "
        "yield_speed_scale 0.3 instead of 0, 58 encounters over 11.8 s against 55 off",
    )
    yield_speed_scale: float = Field(
        0.0, ge=0, le=1.0, description="yield_overtaking: along-path reference speed as a share of the mission's"
    )
    yield_min_closing_mps: float = Field(
        0.3, ge=0, description="yield_overtaking: the track's along-path speed must exceed the mission's by this, m/s"
    )
    yield_pass_margin_m: float = Field(
        4.0, ge=0, description="yield_overtaking: yielding ends once the track is this far ahead along the path, m"
    )
    yield_start_range_m: float = Field(
        6.0, ge=0, description="yield_overtaking: yielding begins only for a confirmed track behind the ownship at "
        "least this far (horizontal), m"
    )
    yield_max_angle_deg: float = Field(
        15.0, ge=0, le=90.0,
        description="yield_overtaking: yielding begins only for a track flying within this angle of the path direction"
    )
    pass_lane: bool = Field(
        False,
        description="the yield_overtaking lane cost also for confirmed slower in-trail tracks the ownship overtakes "
        "(hovering ones too). Off: session 27, predictive, against off: seed 7, 1000: return p95 11.5 -> 11.1 s, but "
        "envelope NMACs 14 -> 15 (453 new, a real track: 3.45 -> 1.90 m), dev p95 7.57 -> 7.70 m; seed 11, 400: "
        "12.6 -> 12.1 s, 11 -> 12 (252 new), dev p95 7.67 -> 8.04 m (the field's 7.74)",
    )
    yield_lane_weight: float = Field(
        2.0, ge=0, description="yield_overtaking: weight per m^2 of the lateral shortfall from the track's lane"
    )
    handback_hover_check: bool = Field(
        True,
        description="the hand-back re-plan must also keep well clear of each intruder held where it is now (a "
        "small multirotor can stop at any time, and a coasting track's velocity jumps): a return that turns into "
        "an intruder still beside or ahead waits until it is passed (seed-7 battery with the pass boost: return p95 "
        "12.6 -> 12.5 s, envelope NMACs 33 -> 32)",
    )
    timing_robust: bool = Field(
        True,
        description="a conflict-free candidate must also be conflict-free if it acted at once (after the jerk ramp "
        "only, not the sensing-to-actuation latency): a vehicle that answers sooner than assumed must not be "
        "turned into the intruder by a choice that was clear only on the later response (the hand-built hovering "
        "intruder was passed at 3.87 m with the pass boost; 4.15 m with this). Seed-7 battery, against off: return "
        "p95 12.3 -> 12.6 s, dev p95 7.01 -> 7.50 m, envelope NMACs 28 -> 29, LoWC 471 -> 464",
    )
    timing_robust_share: float = Field(
        0.0, ge=0, le=1.0,
        description="timing_robust: the early response acts after this share of the latency, plus the jerk ramp "
        "(0.3 on the seed-7 battery: return p95 13.0 s and 30 envelope NMACs as with 0, dev p95 7.61 against 7.85 m)",
    )
    clear_hold_s: float = Field(0.5, ge=0, description="conflict-free time before handing back to the mission, s")
    response_lag_s: float = Field(
        0.25, ge=0, le=3.0,
        description="extra ownship response delay in the prediction beyond latency_s (the autopilot's transport delay, "
        "the 10 Hz setpoint hold and what the lead leaves of the autopilot's own shaping lag), s. Against the fitted "
        "ArduCopter model behind the command shaper (step commands from a 2.9 m/s cruise), 0.1 matches the response "
        "best and 0.25 predicts 0.3-0.5 m less displacement at 2 s (session 26); the margin is kept: seed 7, 1000, "
        "predictive: 0.1 gives 16 envelope NMACs (54, 508, 741, 747 new; 394, 855 fixed), LoWC 412 -> 400, dev p95 "
        "7.60 -> 8.48 m, return p95 11.3 -> 11.8 s; 0.35 gives 14 (741, 747 new; 394, 855 fixed), all NMACs 212 -> "
        "214, LoWC 416, return p95 11.6 s",
    )
    tentative_min_hits: int = Field(
        2, ge=1, le=10,
        description="a tentative track is avoided once it has this many detections, by both avoiding policies (1: "
        "at once; 2 rejects most single-scan clutter at the price of one scan). 1 (session 16, seed 7, the 691 "
        "envelope encounters): 22 NMACs against 15 (5 fixed, 12 new: escapes from single clutter detections), "
        "return p95 11.85 -> 15.1 s, 106 flights not back on the path",
    )
    pair_max_gap_s: float = Field(
        0.0, ge=0,
        description="a track with exactly two detections further apart than this is not acted on until its third, "
        "s (0: off). Against clutter pairs confirmed under 2-of-15 (seed 11, 340: two detections 1.2 s apart, 8 m to "
        "the side, avoided for 4.6 s while the track coasted). Off: session 27, 0.5 s, seed 11, 400, predictive: "
        "return p95 12.6 -> 12.3 s, but envelope NMACs 11 -> 12 (84 new), all NMACs 97 -> 101, LoWC 177 -> 185: the "
        "thin pairs are also real intruders at the edge of detection range",
    )
    track_memory_s: float = Field(
        1.5, ge=0, le=5.0,
        description="a track that vanishes from the tracker output is still avoided (extrapolated) for this long, s",
    )
    reflex_range_m: float = Field(
        0.0, ge=0,
        description="imminent-threat reflex: a tentative track is avoided on its first detection (before "
        "tentative_min_hits) when it is this close (3-D, m; 0: no reflex). Off by default: measured on the "
        "150-encounter battery at 8 m it gained nothing inside the envelope (9 NMACs against 8 without) and the "
        "detection model's clutter, all within 8 m, made it swerve and re-enter avoiding during hand-backs. "
        "Session 22, 8 m, seed 7, 1000 encounters: all NMACs 212 -> 206 (25 fixed, 22 of them outside the "
        "envelope, where one scan matters; 19 new), but envelope NMACs 14 -> 23 (17, 211, 535 fixed; 12 new), LoWC "
        "412 -> 441, return p95 11.3 -> 14.3 s, 38 -> 155 flights not back on the path. Traced (637): a single clutter "
        "detection 3 m ahead put best effort in charge and it sped up into the head-on intruder. Only inside a "
        "45 deg cone ahead of the velocity (45 chosen encounters: the 14, neighbours, 10 of the 12): 17 and 535 "
        "fixed, 64, 513, 521, 596, 637, 747 and 931 new; the reflex's lone detection taken as hovering (velocity 0, "
        "sigma 0.3 or 1 m/s) instead of unknown: 3 fixed, 9 new on the same 45. Session 23, the lone detection "
        "avoided only on the scan that made it (an avoidance begun on it alone ended, with no hand-back, when the next "
        "scan did not detect it again) at 30 m, i.e. every first detection; seed 7, 1000: envelope NMACs 14 -> 16 "
        "(201, 217, 747 new; 292 fixed), all 212 -> 215, LoWC 412 -> 419, return p95 11.3 -> 11.6 s: one scan "
        "sooner on a track with no measured velocity buys almost no lateral motion (encounter 8: 0.1 m/s at first)",
    )
    close_memory_s: float = Field(
        4.0, ge=0, le=10.0,
        description="a confirmed track last seen inside close_memory_range_m is remembered this long instead of "
        "track_memory_s: close intruders leave the VLP-16's +-15 deg field of view (2 m below at 7 m) exactly when "
        "they matter, s",
    )
    close_memory_range_m: float = Field(8.0, ge=0, description="see close_memory_s, m (3-D at the last estimate)")
    pending_memory_s: float = Field(
        5.0, ge=0, le=10.0,
        description="a remembered track whose closest approach (along the mission velocity, predicted miss within "
        "2 x well clear) is still ahead stays remembered up to this long after its last estimate, s (0: off): lost "
        "before the pass, an intruder is most likely still there. 1000 encounters, seed 7, against off: envelope "
        "NMACs 30 -> 29 (none new), LoWC 478 -> 469, dev p95 7.85 -> 7.89 m, return p95 13.0 -> 13.1 s; 10 s: 30 "
        "(1 new), 465, 7.90 m, 13.4 s",
    )
    pending_hover: bool = Field(
        True,
        description="pending_memory_s: a lost track is also kept while the place it was last seen (held there) is "
        "still ahead, not only its extrapolation (an intruder unseen below the field of view may stop or turn back). "
        "With lineage_radius_m (session 20, against both off; seed 7, the 691 envelope encounters): 15 -> 14 NMACs "
        "(752 fixed, none new), LoWC 174 both, return p95 11.85 s both, dev p95 7.88 -> 7.91 m; seed 11, 400: every "
        "figure the same. 752 needs both: a real climbing track lost below the beams, re-acquired as a pair of "
        "detections and lost again, was forgotten 1.5 s later while still ahead; kept, its extrapolation (a stale "
        "velocity) passed the ownship and the return descended onto the intruder, which had turned back",
    )
    lineage_radius_m: float = Field(
        4.0, ge=0,
        description="a confirmed track first seen within this distance (m) of where a lost, remembered track "
        "extrapolates to is taken as the same intruder re-acquired: its detection count for pending_memory_min_hits "
        "includes the lost track's (0: off)",
    )
    pending_memory_min_hits: int = Field(
        3, ge=1, le=20,
        description="pending_memory_s only for a track with at least this many detections (1: every confirmed "
        "track). Under the 2-of-15 confirmation two clutter points confirm a track, and kept pending it holds the "
        "ownship off the path. 3 against 1: seed 11, 400 encounters: return p95 12.2 -> 12.0 s, not back on the "
        "path 13 -> 11, envelope NMACs 11 (none new), LoWC 172 both; seed 7, 1000: 15 NMACs (none new), LoWC 411 -> "
        "412, dev p95 7.60 -> 7.57 m, return p95 11.3 s both. Dropping such a pair from track_memory_s as well "
        "(seed 11): return p95 11.9 s but LoWC 177, so it stays remembered for that 1.5 s",
    )
    memory_min_hits: int = Field(
        1, ge=1, le=20,
        description="track_memory_s / close_memory_s only for a confirmed track with at least this many detections. "
        "Without a camera every confirmed track has at least 2 (2 of 15), so 1 and 2 fly the same battery. 2 would "
        "forget a track confirmed on one camera-confirmed detection, mostly clutter the camera confirmed falsely, "
        "which remembered (4 s when close) holds the ownship off the path; but the true intruder's first confirmed "
        "detection is often followed by misses near the range limit. Measured (session 18, seed 7, the 691 envelope "
        "encounters, camera at its rates, predictive): 15 NMACs against 12 with 1 (67, 70, 942 new), return p95 "
        "12.35 against 12.2 s, LoWC 164 against 161; a head-on at 4 m/s closing with a camera that confirms every "
        "intruder detection passed at 1.99 m against 4.0 m",
    )
    supersede_radius_m: float = Field(
        0.0, ge=0,
        description="a remembered track is forgotten once a confirmed track, updated by a detection at its own time, "
        "lies within this distance (m) of where the remembered one extrapolates to (constant velocity): the tracker "
        "has the intruder again under a new id, and the lost copy, with its metres-wide covariance, would only make "
        "the ownship avoid one intruder twice (0: never). Off by default: 1000 encounters, seed 7, 4 m against off: "
        "envelope NMACs 26 -> 27 (1 new, none fixed), LoWC 457 -> 460, dev p95 7.65 -> 7.51 m, return p95 11.2 -> "
        "11.1 s (seed-7 encounter 34: 11.5 -> 5.3 m off the path); a lost copy kept is the conservative side",
    )
    velocity_window_s: float = Field(
        0.0, ge=0, le=5.0,
        description="young-track velocity: a constant-velocity least-squares fit to the track's own position "
        "estimates at its detection times over this window replaces the tracker's velocity when it is the more "
        "certain one (0: off). The factor-graph tracker's constant-jerk state leaves a young track's velocity "
        "loose (sigma 0.6-0.9 m/s for its first 1-2 s) and it jumps by ~1 m/s from scan to scan, which flipped "
        "head-on escapes from side to side. Off: 2 s (with lead_while_returning) stopped the speed hunting behind a "
        "slow in-trail intruder whose flickering track velocity toggled the conflict, and cut LoWC rate 0.520 -> "
        "0.482, but gave 42 envelope NMACs against 36 (13 new, 7 fixed; 1000 encounters, seed 7). Session 28, 2 s on "
        "the issue's 1500 encounters (seed 7, 1018 inside the envelope): envelope NMACs 27 -> 31 (67, 508, 899, 1220 "
        "new, none fixed), LoWC 659 -> 607, return p95 11.8 -> 12.4 s; still off, s",
    )
    velocity_fit_accel_mps2: float = Field(
        1.0, ge=0,
        description="model error of that fit: an intruder accelerating at this much makes the window's velocity lag "
        "by accel x span / 2, added to its sigma (so a mature track's velocity, which follows turns, is kept), m/s^2",
    )
    velocity_fit_min_span_s: float = Field(0.3, gt=0, description="shortest span of detections for the fit, s")
    closing_k: float = Field(
        0.0, ge=0, le=5.0,
        description="closing hypothesis of a track whose velocity is not measured yet: besides its own prediction it "
        "is also probed flying at its velocity plus closing_k horizontal velocity sigmas towards the ownship (along "
        "closing_angles_deg off that line), at constant velocity (0: off). A track born on one detection carries the "
        "tracker's velocity prior, 0 +- 2 m/s, and the capped sigma (max_sigma_m) alone makes it a hovering target; "
        "after 2-3 detections the factor-graph track's velocity still lags a 4 m/s head-on intruder's by half "
        "(-1.9 +- 1.5 m/s after 2, -2.7 +- 0.9 after 3). Off by default: it made every escape larger (session 18, "
        "seed 7, the 691 envelope encounters, predictive; against the same run without it). With the camera at its "
        "measured rates (EncounterConfig.camera {}: 12 NMACs, LoWC 161, return p95 12.2 s, dev p95 7.86 m): k 2: 17 "
        "NMACs (67, 651, 747, 866, 942 new), LoWC 154, return p95 13.6 s, dev p95 9.33 m; k 1: 17 (95, 421, 682, 747, "
        "899 new), 161, 13.5 s, 8.16 m. Without a camera, k 2 on tracks of up to 3 detections with sigma >= 1 m/s: 17 "
        "NMACs against 15 (58, 59, 117, 538, 665 new; 211, 752, 855 fixed), return p95 11.85 -> 14.0 s, dev p95 7.88 "
        "-> 9.19 m, 73 flights not back on the path",
    )
    closing_min_sigma_mps: float = Field(
        1.9, ge=0,
        description="closing_k: the closing hypothesis is added to tracks whose horizontal velocity sigma is at least "
        "this (1.9: the 2 m/s birth prior), m/s, and that have at most closing_max_hits detections. A coasting "
        "track's velocity sigma grows too: by the sigma alone (no hit limit, k 2) 60 seed-7 encounters without a "
        "camera gave LoWC 17 -> 21 and return p95 11.4 -> 14.2 s",
    )
    closing_max_hits: int = Field(
        1, ge=1, le=10,
        description="closing_k: only tracks with at most this many detections (distinct detection times seen by "
        "guidance) get the closing hypothesis. 1: a track born on its latest detection; with tentative_min_hits 2 the only such "
        "tracks acted on are confirmed on one camera-confirmed detection (TrackerConfig.camera_confirms), so without "
        "a camera the battery is unchanged",
    )
    closing_angles_deg: tuple[float, ...] = Field(
        (0.0,), description="directions of the closing hypotheses, deg off the line from the track to the ownship"
    )
    cpa_handback: bool = Field(
        True,
        description="while avoiding, the conflict lasts exactly until the closest approach (along the nominal "
        "velocity) is passed: a probe flicker cannot end it early, an inflated margin cannot stretch it past the CPA",
    )
    sigma_scale_confirmed: float | None = Field(
        None, ge=0, description="sigma_scale for confirmed tracks (None: sigma_scale for all tracks)"
    )
    best_effort_sigma_factor: float = Field(
        1.0, ge=0, le=1.0,
        description="best effort: share of the sigma shrink applied to the NMAC margins that rank the candidates "
        "(1: the full k sigma of the well-clear probe). 0 lets climbs and descents rank (a 2 m shrink on the 1 m "
        "vertical NMAC half-height makes them look useless), meant with the velocity fit and the turning "
        "hypotheses; together they did not reduce NMACs (seeds 3, 7, 11), so 1 stays the default. The vertical shrink "
        "alone off (horizontal kept; session 26, seed 7, 1000): 28 envelope NMACs against 14 (15 new, 778 fixed), "
        "all NMACs 212 -> 234: a descent under a co-altitude track is only safe with its climb-rate uncertainty",
    )
    manoeuvre_turn_rate_radps: float = Field(
        0.0, ge=0, le=2.0,
        description="best effort: the NMAC margin that ranks the candidates is the worst over the predicted path "
        "and that path bent by a turn at +-this rate from now (an intruder may manoeuvre; 0: straight only), rad/s. "
        "0.4 (the battery's largest drawn turn rate; session 15, the 691 seed-7 envelope encounters): 19 NMACs "
        "against 15 (7 new, 3 fixed)",
    )
    manoeuvre_probe_turn_rate_radps: float = Field(
        0.0, ge=0, le=2.0,
        description="the same turning hypotheses in the well-clear probe itself (conflict detection and the choice "
        "among conflict-free candidates; 0: straight paths only), rad/s. 0.4 (session 15, the 691 seed-7 envelope "
        "encounters): 22 NMACs against 15 (11 new, 4 fixed: 211, 292, 773, 855), dev p95 7.9 -> 9.7 m; only for "
        "tracks coasting 0.5 s or more: 17 (3 new, 1 fixed)",
    )
    proximity_weight: float = Field(
        0.0, ge=0,
        description="conflict-free choice: cost per unit of the mean squared shortfall of the candidate's well-clear "
        "margin below proximity_margin over the look-ahead (0: off). Against escapes that run beside a crossing "
        "intruder: a constant-velocity escape along its direction of travel stays conflict-free over the "
        "look-ahead while the separation never opens (seed-11 encounter 71, -90 deg crossing at 1.2 m/s: 17.3 m "
        "off the path, return 17.6 s; with it 7.1 m, 10.8 s). Session 23, predictive, against 0 in the same "
        "battery: seed 7, 1000 encounters: envelope NMACs 14 -> 15 (54, 67 new: slow overtaken Tellos; 855 fixed), "
        "all NMACs 212 both, LoWC 412 -> 392, return p95 11.3 -> 11.4 s (the field's 11.8), dev p95 7.60 -> 7.65 m "
        "(8.03); encounters 1000-1499 of the 1500 draw: envelope NMACs 13 both (the same 13), all 138 -> 139, LoWC "
        "245 -> 232; seed 11, 400: envelope NMACs 11 both (the same), all 97 both, LoWC 172 -> 169, return p95 "
        "12.0 -> 11.4 s (the field's 11.5), dev p95 7.68 -> 7.39 m (7.78), flights not back on the path 11 -> 8. "
        "5: seed 7 envelope NMACs 16, LoWC 400; seed 11 return p95 11.8 s; 2: encounter 71 17.6 s, 18.8 m. Off "
        "by default: at 10 the slow overtakes that the progress weight had fixed wait again (seed 7: 326 11.0 -> "
        "17.8 s, 957 10.6 -> 12.9 s to return; tests/test_encounters.py), and the envelope NMACs do not fall",
    )
    proximity_margin: float = Field(
        1.0, ge=0,
        description="proximity_weight: the well-clear margin (share of well clear: 1 = twice the 4 m / 2 m "
        "cylinder) below which the shortfall costs",
    )
    best_effort_margin_cap: float | None = Field(
        1.0, description="best effort: NMAC margins above this count alike (then the cost decides; None: no cap)"
    )
    autopilot_lead_s: float = Field(
        0.2, ge=0, le=1.0,
        description="while avoiding, the horizontal setpoint leads the jerk-limited command by this times its "
        "acceleration: the autopilot's own velocity shaping lags a ramp by accel/jerk (ArduCopter 2.72/5.26 = 0.52 s); "
        "0.2 keeps the vehicle's response jerk under 5 m/s^3 with the 10 Hz setpoint hold (0.25 reached 5.1-5.3 "
        "m/s^3 in 1-5 % of the battery's encounters, at jerk reversals and the hand-back; 0: plain shaped "
        "setpoints), s",
    )
    lead_while_returning: bool = Field(
        True,
        description="the autopilot lead also while flying the return re-plan (else avoiding only): the vehicle "
        "then follows the return spline instead of lagging it and swinging past the path (slow head-on: 0.85 -> "
        "0.53 m past it, time to return 15.6 -> 12.7 s). 1000 encounters, seed 7, against off: return p95 16.3 -> "
        "15.7 s (mean 7.9 -> 7.2 s), envelope NMACs 36 -> 35 (1 new, 2 fixed), LoWC rate 0.520 -> 0.521, dev p95 "
        "7.44 m both, vehicle jerk p95 4.32 -> 4.29 m/s^3 (max 4.80 -> 4.42)",
    )
    lead_fade_accel_mps2: float = Field(
        0.2, gt=0,
        description="the lead is faded in and out so that the fade adds at most this much acceleration to the "
        "setpoint (d(gain)/dt x lead x a): at once when the command is not accelerating (an escape's onset), slowly "
        "at full acceleration (a 1 s fade at 2.5 m/s^2 added 0.6 m/s^2 and drove the autopilot into its own "
        "5.26 m/s^3 jerk limit, above the vehicle's 5 m/s^3), m/s^2",
    )
    escape: bool = Field(
        False,
        description="emergency escape: bypass the guidance command shaping when no candidate keeps well clear and "
        "the nominal is predicted inside NMAC within escape_horizon_s (the autopilot then answers with its own "
        "jerk limit, 5.26 m/s^3 on the fitted ArduCopter: above the 5 m/s^3 limit; the lead does the same job within "
        "it). On (session 16, the 15 envelope NMACs of seed 7): 340 fixed, none new, but vehicle jerk up to 7.2 "
        "m/s^3",
    )
    escape_horizon_s: float = Field(3.0, gt=0, le=30.0, description="time-to-NMAC that triggers the escape, s")
    return_min_s: float = Field(2.0, gt=0, description="shortest return re-plan, s")
    return_max_s: float = Field(20.0, gt=0, description="longest return re-plan, s")
    return_speed_mps: float = Field(
        2.5, gt=0,
        description="average speed used to time the return spline, m/s. 3.0 (session 26): seed 7, 1000: the same "
        "NMACs and LoWC, return p95 11.3 -> 11.5 s, dev p95 7.60 -> 7.63 m; seed 11, 400: return p95 12.0 -> 11.7 s "
        "(the field's 11.5)",
    )
    return_timing: Literal["speed", "limits"] = Field(
        "speed",
        description="speed: the return spline lasts 2 e / return_speed_mps (e: the offset, m), stretched until its "
        "acceleration is within return_accel_fraction of the limit; limits: the shortest duration from return_min_s "
        "up whose peak acceleration and jerk stay within return_accel_fraction / return_jerk_fraction of the limits",
    )
    return_keep_speed: bool = Field(
        True,
        description="the return re-plan joins the mission where the ownship's along-path speed, eased onto the "
        "mission's, carries it (the mission clock moves with it); else T seconds ahead on the mission clock, which "
        "made a vehicle that passed fast brake back onto the clock and stretched its return (with the return speed "
        "fix, seed-7 battery with the pass boost: return p95 12.5 -> 12.3 s, envelope NMACs 32 -> 28)",
    )
    # return_timing "limits" measured on the seed-3 battery with offset_weight 2: return p95 12.7 -> 12.2 s, but
    # the peak vehicle jerk reached 5.00 m/s^3 (4.94 with "speed"): off. Session 15 (jerk max 4.46-4.51 m/s^3, NMACs
    # unchanged): return p95 seed 11 12.0 -> 11.8 s, seed 7 11.3 -> 11.5 s, seed 3 11.9 -> 12.2 s: noise, still off.
    return_accel_fraction: float = Field(0.8, gt=0, le=1.0, description="share of max_accel_mps2 the return may use")
    return_jerk_fraction: float = Field(
        0.5, gt=0, le=1.0, description="return_timing=limits: share of max_jerk_mps3 the return spline's own jerk may use"
    )

    @model_validator(mode="after")
    def _check(self) -> PredictiveConfig:
        if not self.speed_fractions or any(not 0.0 <= f <= 1.0 for f in self.speed_fractions):
            raise ValueError(f"PredictiveConfig.speed_fractions: each must be in [0, 1], got {self.speed_fractions}")
        if not self.vertical_speeds_mps:
            raise ValueError("PredictiveConfig.vertical_speeds_mps: at least one value needed (0.0 = level)")
        if self.return_min_s > self.return_max_s:
            raise ValueError(
                f"PredictiveConfig: return_min_s {self.return_min_s} > return_max_s {self.return_max_s}"
            )
        if self.probe_dt_s > self.lookahead_s:
            raise ValueError(f"PredictiveConfig: probe_dt_s {self.probe_dt_s} > lookahead_s {self.lookahead_s}")
        return self


class GuidanceConfig(_Strict):
    """The whole guidance tree (``saa_guidance``)."""

    policy: Policy = "predictive"
    rate_hz: float = Field(10.0, gt=0, le=100.0, description="setpoint output rate, Hz")
    cruise_speed_mps: float = Field(2.0, gt=0, description="average speed that times the spline segments, m/s")
    latency_s: float = Field(0.5, ge=0, le=5.0, description="sensing-to-actuation latency, s")
    nav_timeout_s: float = Field(0.3, gt=0, description="older nav estimates count as missing -> holding, s")
    track_timeout_s: float = Field(0.5, gt=0, description="older track updates count as missing -> holding, s")
    return_tolerance_m: float = Field(0.5, gt=0, description="back on the path when closer than this, m")
    limits: VehicleLimits = VehicleLimits()
    volumes: AvoidanceVolumes = AvoidanceVolumes()
    follower: FollowerConfig = FollowerConfig()
    potential_field: PotentialFieldConfig = PotentialFieldConfig()
    predictive: PredictiveConfig = PredictiveConfig()

    @model_validator(mode="after")
    def _check(self) -> GuidanceConfig:
        if self.cruise_speed_mps > self.limits.max_speed_mps:
            raise ValueError(
                f"GuidanceConfig: cruise_speed_mps {self.cruise_speed_mps} exceeds limits.max_speed_mps "
                f"{self.limits.max_speed_mps}"
            )
        if self.predictive.return_speed_mps > self.limits.max_speed_mps:
            raise ValueError(
                f"GuidanceConfig: predictive.return_speed_mps {self.predictive.return_speed_mps} exceeds "
                f"limits.max_speed_mps {self.limits.max_speed_mps}"
            )
        return self

    @property
    def dt_s(self) -> float:
        """Setpoint period, s."""
        return 1.0 / self.rate_hz

    @classmethod
    def from_mapping(cls, data: dict | None, where: str = "guidance config") -> GuidanceConfig:
        """Build from a plain mapping (e.g. parsed YAML); any invalid value raises one :class:`ConfigError`."""
        try:
            return cls.model_validate(data or {})
        except ValidationError as err:
            first = err.errors()[0]
            loc = ".".join(str(x) for x in first["loc"]) or "(root)"
            raise ConfigError(f"{where}: {loc}: {first['msg']}") from err
