"""Guidance: mission spline + path follower + one avoidance policy -> a velocity setpoint with a reason code.

One :class:`Guidance` per flight; call :meth:`Guidance.step` at the fixed output rate (10 Hz by default) with the latest
navigation estimate and the latest tracker output. Each call returns a :class:`GuidanceOutput`: the world-ENU velocity
(m/s), a yaw rate (rad/s, ENU, counter-clockwise positive) and the reason:

- ``following``: on the mission spline;
- ``avoiding``: steering around a predicted conflict (predictive) or pushed by the field (potential field);
- ``returning``: heading back to the mission (predictive: on a re-planned spline onto the nominal trajectory);
- ``holding``: zero velocity because the navigation estimate is missing, invalid or stale, or because an avoiding
  policy has no fresh tracker output (no track data when it is needed is treated as unsafe, not as "no intruder").

Mission clock. The mission spline is time-parameterised. While following, its clock runs in real time. While the
predictive policy avoids, the clock follows the ownship's projection onto the path, so no along-track error builds up;
the hand-back is a cubic (eq. 4.2) from the current position and velocity to the mission point ``T_ret`` ahead, with
the mission's velocity there, so position and velocity stay continuous (no jump). While holding, the clock stops.
The potential field keeps the clock running (the thesis's baseline), which is what makes its return abrupt.

Passing (session 7). While the predictive policy avoids traffic that neither comes at the ownship along the path
nor crosses it fast (in-trail, hovering, lingering), the search's reference speed along the path is the mission's
plus ``pass_speed_boost_mps``: the intruder is passed quickly instead of trailed or crept past. The hand-back
re-plan joins the mission where the ownship's own along-path speed carries it (``return_keep_speed``) and must keep
well clear of each intruder also held where it is now (``handback_hover_check``): a coasting track's velocity jumps,
and a return that turns into an intruder still beside or ahead waits until it is passed.

Yielding (session 27). Traffic overtaking from behind along the path (``yield_overtaking``: a confirmed track behind
the ownship, faster along the path than the mission, flying within ``yield_max_angle_deg`` of it) is let pass: the
search's reference is the mission velocity slowed to ``yield_speed_scale`` (stopped, by default) and each candidate
pays for staying in the intruder's lane (:func:`saa_guidance.predictive.choose_velocity`, ``yield_tracks``), so the
ownship steps out of the lane, waits while the intruder goes by and hands back. Running ahead of it instead (the pass
boost and the faster path candidates are conflict-free and cheap) never ends the encounter: the ownship ran to the
end of its mission and had to step aside there with the intruder still behind. Once the intruder is past, no pass
boost chases it and the hand-back's hover check leaves it out (:meth:`Guidance._departing`).
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from hw.config_base import require_config
from hw.errors import RecordError, SaaError
from saa_guidance.config import GuidanceConfig
from saa_guidance.follower import CommandShaper, PathFollower, clip_velocity
from saa_guidance.potential_field import repulsion_velocity
from saa_guidance.predictive import choose_velocity, fit_velocity, probe_path_margin
from saa_guidance.spline import CubicSplineTrajectory
from saa_perception.types import TrackEstimate

__all__ = ["Guidance", "GuidanceError", "GuidanceOutput", "NavState", "Reason"]


class GuidanceError(SaaError):
    """Guidance was driven wrongly (time going backwards, a mission that cannot be flown)."""


class Reason(enum.StrEnum):
    """Why the setpoint is what it is (logged and shown by the live mode)."""

    FOLLOWING = "following"
    AVOIDING = "avoiding"
    RETURNING = "returning"
    HOLDING = "holding"


@dataclass(frozen=True, slots=True)
class NavState:
    """Ownship navigation estimate: world-ENU position (m), velocity (m/s), yaw (rad, ENU) at ``t_ns``.

    ``valid`` is the navigation filter's own health flag (a bool); an invalid estimate makes guidance hold.
    ``yaw_rad`` None: no heading (no yaw-rate command); otherwise finite.
    """

    t_ns: int
    position_m: np.ndarray
    velocity_mps: np.ndarray
    yaw_rad: float | None = None
    valid: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.t_ns, bool) or not isinstance(self.t_ns, int | np.integer):
            raise RecordError(f"NavState.t_ns must be integer ns, got {type(self.t_ns).__name__}")
        object.__setattr__(self, "t_ns", int(self.t_ns))
        for name in ("position_m", "velocity_mps"):
            a = np.array(getattr(self, name), dtype=np.float64)
            if a.shape != (3,):
                raise RecordError(f"NavState.{name}: expected shape (3,), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise RecordError(f"NavState.{name}: non-finite value(s)")
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        if self.yaw_rad is not None:
            # a NaN yaw became a NaN yaw-rate setpoint; a string failed deep in the follower
            if isinstance(self.yaw_rad, bool) or not isinstance(self.yaw_rad, int | float | np.integer | np.floating):
                raise RecordError(f"NavState.yaw_rad: expected a number (rad) or None, got {type(self.yaw_rad).__name__}")
            if not np.isfinite(self.yaw_rad):
                raise RecordError(f"NavState.yaw_rad: non-finite value {self.yaw_rad}")
            object.__setattr__(self, "yaw_rad", float(self.yaw_rad))
        if not isinstance(self.valid, bool | np.bool_):  # valid="no" was truthy: a valid estimate
            raise RecordError(f"NavState.valid: expected a bool, got {type(self.valid).__name__}")
        object.__setattr__(self, "valid", bool(self.valid))


@dataclass(frozen=True, slots=True)
class GuidanceOutput:
    """One setpoint: world-ENU velocity (m/s), yaw rate (rad/s), reason, mission clock (s), and why it holds."""

    t_ns: int
    velocity_enu_mps: np.ndarray
    yaw_rate_radps: float
    reason: Reason
    mission_time_s: float
    hold_cause: str = ""


def _carried(tr: TrackEstimate, t_ns: int) -> np.ndarray:
    """Where a track's last estimate extrapolates to at ``t_ns`` at its velocity (m)."""
    return tr.position_m + tr.velocity_mps * ((t_ns - tr.t_ns) * 1e-9)


def _hovering(tr: TrackEstimate) -> TrackEstimate:
    """The track held at its present position (zero velocity, its position covariance only)."""
    cov = np.zeros((6, 6))
    cov[:3, :3] = tr.cov_pv[:3, :3]
    return replace(tr, velocity_mps=np.zeros(3), acceleration_mps2=np.zeros(3), cov_pv=cov, predictions=())


class Guidance:
    """Mission following with the configured avoidance policy (``cfg.policy``); see the module docstring."""

    def __init__(self, mission: CubicSplineTrajectory, cfg: GuidanceConfig | None = None) -> None:
        self.cfg = require_config("Guidance: cfg", cfg, GuidanceConfig)
        if not isinstance(mission, CubicSplineTrajectory):
            raise GuidanceError(
                f"Guidance: mission must be a CubicSplineTrajectory (e.g. CubicSplineTrajectory.from_waypoints), got "
                f"{type(mission).__name__}"
            )
        self.mission = mission
        self.follower = PathFollower(self.cfg.follower, self.cfg.limits)
        self.shaper = CommandShaper(self.cfg.limits)
        self.tau_s = mission.t_start_s  # mission clock
        self._last_t_ns: int | None = None
        self._mode = Reason.FOLLOWING
        self._holding = True  # the first valid step starts the shaper from the vehicle's velocity
        self._clear_s = 0.0
        self._return: CubicSplineTrajectory | None = None
        self._return_t0_s = 0.0
        self._tau_join_s = 0.0
        self._tau_at_return_s = 0.0
        self._off_path = False  # after avoiding, until back within return_tolerance_m
        self._clock_s = 0.0
        self.last_choice = None  # the last predictive search result (for logs)
        self.last_tracks: list[TrackEstimate] = []
        # (t_ns, position m, velocity m/s, nominal m/s, previous command m/s, actuation latency s) of the last probe
        self.last_probe: tuple | None = None  # what the predictive policy last avoided (memory, velocity fits)
        self._hits: dict[int, tuple[int, int]] = {}  # track id -> (last detection time, detections seen)
        self._first_hit: dict[int, int] = {}  # track id -> its first detection time seen, ns
        self._inherited: dict[int, int] = {}  # track id -> detections of the lost tracks it re-acquired
        # last estimate of each confirmed track seen and how long it is remembered, s (predictive track memory)
        self._memory: dict[int, tuple[TrackEstimate, float, int]] = {}  # id -> (last estimate, memory s, detections)
        # track id -> [(detection time ns, position estimate at it)] over PredictiveConfig.velocity_window_s
        self._pos_hist: dict[int, list[tuple[int, np.ndarray]]] = {}
        self._escape = False  # this step's command bypasses the guidance-side shaping (emergency escape)
        self._lead_gain = 0.0  # share of PredictiveConfig.autopilot_lead_s applied (faded in/out while avoiding)
        self._lag0_s = 0.0  # clock minus mission clock when the present avoidance began (the lag it adds, s)
        self._yielded: set[int] = set()  # ids of the tracks yielded to in the present avoidance (yield_overtaking)

    # ------------------------------------------------------------------------------------------------- main
    def step(
        self,
        t_ns: int,
        nav: NavState | None,
        tracks: Sequence[TrackEstimate] | None = None,
        tracks_t_ns: int | None = None,
    ) -> GuidanceOutput:
        """One setpoint at ``t_ns`` from the navigation estimate and the tracker output of ``tracks_t_ns``.

        ``tracks`` None (or a tracker output older than ``track_timeout_s``) means no track data: the avoiding
        policies hold. An empty sequence means the tracker ran and sees nobody. Times are integer ns.
        """
        cfg = self.cfg
        for name, t in (("t_ns", t_ns), ("tracks_t_ns", tracks_t_ns)):
            # int() truncated a float stamp; a NaN tracks_t_ns compared as fresh track data (no hold)
            if (t is not None or name == "t_ns") and (isinstance(t, bool) or not isinstance(t, int | np.integer)):
                raise GuidanceError(f"Guidance.step: {name} must be integer ns, got {type(t).__name__}")
        if nav is not None and not isinstance(nav, NavState):
            raise GuidanceError(
                f"Guidance.step: nav must be a saa_guidance.guidance.NavState or None, got {type(nav).__name__} "
                "(from a localizer state: NavState(s.t_ns, s.position_m, s.v_world_mps, yaw_rad, valid))"
            )
        if tracks is not None:
            if isinstance(tracks, TrackEstimate) or not isinstance(tracks, Iterable):
                raise GuidanceError(
                    f"Guidance.step: tracks must be a sequence of TrackEstimate or None, got {type(tracks).__name__}"
                )
            tracks = list(tracks)
            for k, tr in enumerate(tracks):
                if not isinstance(tr, TrackEstimate):
                    raise GuidanceError(f"Guidance.step: tracks[{k}] is a {type(tr).__name__}, not a TrackEstimate")
        t_ns = int(t_ns)
        if self._last_t_ns is not None and t_ns <= self._last_t_ns:
            raise GuidanceError(f"Guidance.step: time must increase, got t_ns={t_ns} after {self._last_t_ns}")
        dt = cfg.dt_s if self._last_t_ns is None else min((t_ns - self._last_t_ns) * 1e-9, 1.0)
        self._last_t_ns = t_ns
        self._clock_s += dt

        # A stamp further ahead of the clock than a stale one is behind is a clock fault, not fresh data: it would
        # stay "fresh" for as long as it is ahead.
        if nav is None or not nav.valid or abs(t_ns - nav.t_ns) * 1e-9 > cfg.nav_timeout_s:
            why = ("no navigation estimate" if nav is None else "navigation invalid" if not nav.valid else
                   "navigation stale" if nav.t_ns < t_ns else "navigation stamped ahead of the clock")
            return self._hold(t_ns, why)
        if cfg.policy != "none" and (tracks is None or tracks_t_ns is None
                                     or abs(t_ns - tracks_t_ns) * 1e-9 > cfg.track_timeout_s):
            return self._hold(t_ns, "no track data" if tracks is None or tracks_t_ns is None else
                              "track data stale" if tracks_t_ns < t_ns else "track data stamped ahead of the clock")

        # Position carried forward to now (nav is up to nav_timeout_s old).
        p = nav.position_m + nav.velocity_mps * ((t_ns - nav.t_ns) * 1e-9)
        v = nav.velocity_mps
        if self._holding:
            self.shaper.reset(v)
            self._holding = False
            if cfg.policy == "predictive" and self._distance_to_path(p) > cfg.return_tolerance_m:
                self._start_return(p, self.shaper.v)

        active = [tr for tr in (tracks or ()) if tr.confirmed or cfg.predictive.use_tentative_tracks]
        if cfg.policy != "none":
            active = self._counted(active, p)
        self._escape = False
        if cfg.policy == "predictive":
            active = self._remember(t_ns, active, p)
            self.last_tracks = active
            v_target, reason = self._predictive(t_ns, dt, p, v, self._closing_hypotheses(active, p))
        else:
            self.tau_s += dt
            p_d, v_d, a_d = self.mission.sample(self.tau_s)
            v_target = self.follower.target(p_d, v_d, a_d, p)
            reason = Reason.FOLLOWING
            if cfg.policy == "potential_field":
                rep, on = repulsion_velocity(p, active, t_ns, cfg.potential_field)
                v_target = clip_velocity(v_target + rep, cfg.limits)
                if on:
                    reason, self._off_path = Reason.AVOIDING, True
                elif self._off_path:
                    if float(np.linalg.norm(p - p_d)) <= cfg.return_tolerance_m:
                        self._off_path = False
                    else:
                        reason = Reason.RETURNING
        if self._escape:
            # Emergency escape: the setpoint goes straight to the autopilot, whose own acceleration and jerk limits
            # still shape the vehicle's motion; a second jerk ramp here would add ~a_max / j_max of delay.
            v_cmd = clip_velocity(v_target, cfg.limits)
            self.shaper.reset(v_cmd)
        else:
            # While avoiding (and on the return re-plan, lead_while_returning), lead the autopilot's own velocity
            # shaping (faded in and out, so the lead itself makes no step): the vehicle then follows the
            # jerk-limited reference instead of lagging it by ~0.5 s.
            pc = cfg.predictive
            leading = (Reason.AVOIDING, Reason.RETURNING) if pc.lead_while_returning else (Reason.AVOIDING,)
            goal = 1.0 if (cfg.policy == "predictive" and reason in leading) else 0.0
            # The fade itself moves the setpoint by d(gain) x lead x a: bounded (PredictiveConfig.lead_fade_accel_mps2).
            a_h_now = float(np.hypot(self.shaper.a[0], self.shaper.a[1]))
            step = pc.lead_fade_accel_mps2 * dt / max(pc.autopilot_lead_s * a_h_now, 1e-9)
            self._lead_gain = min(goal, self._lead_gain + step) if goal > self._lead_gain else max(
                goal, self._lead_gain - step)
            v_cmd = self.shaper.step(v_target, dt, self._lead_gain * pc.autopilot_lead_s)
        _, v_d_now, _ = self.mission.sample(self.tau_s)
        yaw_rate = self.follower.yaw_rate(v_d_now, nav.yaw_rad)
        return GuidanceOutput(t_ns, v_cmd, yaw_rate, reason, float(self.tau_s))

    # ------------------------------------------------------------------------------------------------- parts
    def _counted(self, tracks: list[TrackEstimate], p: np.ndarray) -> list[TrackEstimate]:
        """The tracks both avoiding policies act on: confirmed ones, and tentative ones from ``tentative_min_hits``
        detections, or at once inside ``reflex_range_m`` of the ownship at ``p`` (m; imminent-threat reflex:
        position only, the probe's covariance covers the velocity). A lone detection is mostly clutter, and under
        the battery's 2-of-15 confirmation its tentative track lives 1.5 s. The detection counts (kept whatever
        ``tentative_min_hits``; the track memory's ``pending_memory_min_hits`` reads them) are the distinct detection
        times seen in the tracker outputs, so guidance must step at least at the scan rate (both 10 Hz)."""
        pc = self.cfg.predictive
        for tr in tracks:  # detections per track = distinct detection times seen in the tracker outputs
            last, n = self._hits.get(tr.track_id, (None, 0))
            if tr.t_last_detection_ns != last:
                self._hits[tr.track_id] = (tr.t_last_detection_ns, n + 1)
                self._first_hit.setdefault(tr.track_id, tr.t_last_detection_ns)
        live = {tr.track_id for tr in tracks}
        self._hits = {i: h for i, h in self._hits.items() if i in live}
        self._first_hit = {i: t for i, t in self._first_hit.items() if i in live}
        if pc.pair_max_gap_s > 0.0:
            # Two detections far apart in time, and no more, are thin evidence (two clutter points the tracker
            # associated, confirmed under 2-of-15): not acted on until a third.
            gap_ns = pc.pair_max_gap_s * 1e9
            tracks = [tr for tr in tracks if self._hits[tr.track_id][1] != 2
                      or self._hits[tr.track_id][0] - self._first_hit[tr.track_id] <= gap_ns]
        if pc.tentative_min_hits <= 1:
            return tracks
        return [tr for tr in tracks if tr.confirmed or self._hits[tr.track_id][1] >= pc.tentative_min_hits
                or float(np.linalg.norm(tr.position_m - p)) < pc.reflex_range_m]

    def _remember(self, t_ns: int, tracks: list[TrackEstimate], p: np.ndarray) -> list[TrackEstimate]:
        """The tracks plus confirmed ones that vanished less than ``track_memory_s`` ago (``close_memory_s`` when last
        seen inside ``close_memory_range_m`` of the ownship at ``p``, m), extrapolated from their last estimate by the
        probe, whose covariance keeps growing: detection between VLP-16 beams is intermittent, a close intruder
        leaves the vertical field of view, and a track that drops out must not make the intruder disappear
        mid-manoeuvre. A remembered track whose closest approach (along the mission velocity) is still ahead is
        kept up to ``pending_memory_s`` after its last estimate: lost before the pass, the intruder is most likely
        still there (``pending_hover``: also while the place it was last seen is ahead; ``lineage_radius_m``: a
        track born where a lost one extrapolates to counts that one's detections as well); with
        ``supersede_radius_m`` it is dropped once a fresh confirmed track lies where it
        extrapolates to (the intruder re-acquired under a new id). ``tracks`` come from :meth:`_counted`."""
        pc = self.cfg.predictive

        def close(tr: TrackEstimate, r_m: float) -> bool:
            return float(np.linalg.norm(tr.position_m - p)) < r_m

        if pc.velocity_window_s > 0.0:
            tracks = self._fit_velocities(tracks)
        mem_s = pc.track_memory_s
        if mem_s <= 0.0:
            return tracks
        now_ids = {tr.track_id for tr in tracks}
        if pc.lineage_radius_m > 0.0:
            # A confirmed track born where a lost one extrapolates to is the same intruder re-acquired under a new
            # id: it carries the lost one's detections for the pending memory (each copy alone may have only the
            # pair that confirmed it, and the intruder was then forgotten while still ahead).
            for tr in tracks:
                if not tr.confirmed or tr.track_id in self._inherited:
                    continue
                n = 0
                for i, (old, _, hits) in self._memory.items():
                    if i in now_ids:
                        continue
                    if float(np.linalg.norm(_carried(old, t_ns) - tr.position_m)) <= pc.lineage_radius_m:
                        n = max(n, hits)
                self._inherited[tr.track_id] = n
        for tr in tracks:
            # A tentative track that vanishes is mostly clutter: remembering it only adds swerves (and, optionally,
            # a track confirmed on a single camera-confirmed detection: memory_min_hits).
            own = self._hits.get(tr.track_id, (None, 0))[1]
            if tr.confirmed and own >= pc.memory_min_hits:
                self._memory[tr.track_id] = (tr, max(mem_s, pc.close_memory_s) if close(tr, pc.close_memory_range_m)
                                             else mem_s, own + self._inherited.get(tr.track_id, 0))
        keep = {}
        pend_s = pc.pending_memory_s
        v_path = self.mission.sample(self.tau_s)[1] if (pend_s > 0.0 and self._memory) else None
        miss = 2.0 * self.cfg.volumes.well_clear_h_m
        for i, (tr, m, hits) in self._memory.items():
            age = (t_ns - tr.t_ns) * 1e-9
            # Lost before it was passed: an intruder that drops out between two beams while the ownship is still
            # closing on it is most likely still there (seed-7 LIDAR encounter 23: the track of an intruder 8 m
            # ahead was deleted, the ownship returned to the path into it, NMAC at 0.38 m). Keep it while its
            # closest approach along the mission velocity is still ahead (however far), up to pending_memory_s.
            # Only for a track with more than the pair of detections that confirms it under 2 of 15: a pair of
            # clutter points confirms too, and kept pending it held the ownship off the path for 5 s more.
            # With pending_hover, also while the place it was last seen is still ahead: unseen (below the field of
            # view, between beams) it may have stopped or turned back, and its stale velocity carries the copy away.
            if age <= m or (i not in now_ids and age <= pend_s and hits >= pc.pending_memory_min_hits
                            and self._cpa_pending(t_ns, p, v_path, [tr, _hovering(tr)] if pc.pending_hover else [tr],
                                                  miss, horizon_s=np.inf)):
                keep[i] = (tr, m, hits)
        if pc.supersede_radius_m > 0.0:
            # Re-acquired under a new id: a confirmed track just updated where a lost one extrapolates to.
            fresh = [tr.position_m for tr in tracks if tr.confirmed and tr.t_last_detection_ns == tr.t_ns]
            lost = [i for i in keep if i not in now_ids] if fresh else []
            for i in lost:
                at = _carried(keep[i][0], t_ns)
                if min(float(np.linalg.norm(f - at)) for f in fresh) <= pc.supersede_radius_m:
                    del keep[i]
        self._memory = keep
        if self._inherited:
            self._inherited = {i: n for i, n in self._inherited.items() if i in now_ids or i in keep}
        return tracks + [tr for i, (tr, _, _) in self._memory.items() if i not in now_ids]

    def _closing_hypotheses(self, tracks: list[TrackEstimate], p: np.ndarray) -> list[TrackEstimate]:
        """The tracks plus, for each one whose velocity is not measured yet (at most ``closing_max_hits`` detections
        and a horizontal velocity sigma at least ``closing_min_sigma_mps``), copies of it flying at its velocity plus
        ``closing_k`` sigmas towards the ownship at ``p`` (m), and ``closing_angles_deg`` off that line, at constant
        velocity from its present position.

        A track confirmed on its first detection (by the camera) carries the tracker's birth velocity, about zero with
        a 2 m/s sigma; the probe caps the sigma (``max_sigma_m``), so alone it is a hovering target, while the
        intruder may as well be coming straight in. The search then keeps clear of both; the copy goes once the
        detections measure a velocity. Copies keep the track's id (they are hypotheses of one intruder)."""
        pc = self.cfg.predictive
        if pc.closing_k <= 0.0 or not tracks:
            return tracks
        out = list(tracks)
        for tr in tracks:
            hits = self._hits.get(tr.track_id, (None, None))[1]
            if hits is None:  # remembered, no longer in the tracker output: its count when it was stored
                hits = self._memory[tr.track_id][2] if tr.track_id in self._memory else pc.closing_max_hits + 1
            if hits > pc.closing_max_hits:
                continue
            sig = float(np.sqrt(max(np.linalg.eigvalsh(tr.cov_pv[3:5, 3:5])[-1], 0.0)))  # as _fit_velocities
            los = p[:2] - tr.position_m[:2]
            if sig < pc.closing_min_sigma_mps or float(np.hypot(los[0], los[1])) < 1e-6:
                continue
            base = float(np.arctan2(los[1], los[0]))
            for ang in pc.closing_angles_deg:
                psi = base + np.deg2rad(ang)
                vel = tr.velocity_mps + pc.closing_k * sig * np.array([np.cos(psi), np.sin(psi), 0.0])
                vel[2] = tr.velocity_mps[2]
                out.append(replace(tr, velocity_mps=vel, acceleration_mps2=np.zeros(3), predictions=()))
        return out

    def _fit_velocities(self, tracks: list[TrackEstimate]) -> list[TrackEstimate]:
        """Each track, with its velocity replaced by a constant-velocity least-squares fit to its own position
        estimates at its detection times (the last ``velocity_window_s``) when that fit is the more certain.

        The fit's per-axis variance is the position variance over the spread of the sample times plus the lag of a
        window fitted to an intruder accelerating at ``velocity_fit_accel_mps2`` ((a span / 2)^2), so it wins for a
        young track, whose tracker velocity is loose and jumps from scan to scan, and loses for a mature one. A
        replaced track predicts at constant velocity (no sampled predictions) with the fit's velocity covariance.
        Coasting outputs (no detection at the track time) add no sample: they only extrapolate the tracker's velocity.
        """
        pc = self.cfg.predictive
        win_ns = int(pc.velocity_window_s * 1e9)
        live = set()
        out = []
        for tr in tracks:
            live.add(tr.track_id)
            h = self._pos_hist.setdefault(tr.track_id, [])
            if tr.t_last_detection_ns == tr.t_ns and (not h or h[-1][0] != tr.t_ns):
                h.append((tr.t_ns, tr.position_m.copy()))
            while h and tr.t_ns - h[0][0] > win_ns:
                h.pop(0)
            if len(h) < 3 or (h[-1][0] - h[0][0]) * 1e-9 < pc.velocity_fit_min_span_s:
                out.append(tr)
                continue
            vel, var_v = fit_velocity([(ti - h[-1][0]) * 1e-9 for ti, _ in h], [pi for _, pi in h],
                                      np.diag(tr.cov_pv)[:3], pc.velocity_fit_accel_mps2)
            w_tr = np.linalg.eigvalsh(tr.cov_pv[3:5, 3:5])[-1]
            if float(var_v[:2].max()) >= float(w_tr):
                out.append(tr)
                continue
            # The fit's velocity extrapolated from the track's present position (which is the tracker's, at t_ns).
            cov = np.zeros((6, 6))
            cov[:3, :3] = tr.cov_pv[:3, :3]
            cov[3:, 3:] = np.diag(var_v)
            out.append(replace(tr, velocity_mps=vel, cov_pv=cov, acceleration_mps2=np.zeros(3), predictions=()))
        self._pos_hist = {i: h for i, h in self._pos_hist.items() if i in live}
        return out

    def _pass_velocity(self, v_d: np.ndarray, tracks: Sequence[TrackEstimate], t_ns: int, p: np.ndarray) -> np.ndarray:
        """The mission velocity ``v_d`` (m/s) sped up along itself by ``pass_speed_boost_mps`` (capped at
        ``pass_max_speed_mps``) when no track comes at the ownship at ``p`` (m) along the path or crosses it fast;
        else ``v_d``. With ``yield_overtaking``, also ``v_d`` while a track it yielded to has overtaken it and moves
        on (:meth:`_departing`): chasing it never passes it."""
        pc = self.cfg.predictive
        sp = float(np.hypot(v_d[0], v_d[1]))
        if pc.pass_speed_boost_mps <= 0.0 or sp < 1e-6:
            return v_d
        for tr in tracks:
            _, along, cross, _ = self._along(tr, t_ns, p, v_d)
            if along < pc.pass_min_along_mps or cross > pc.pass_max_cross_mps or self._departing(tr, t_ns, p, 0.0):
                return v_d
        s_new = max(sp, min(sp + pc.pass_speed_boost_mps, pc.pass_max_speed_mps))
        return np.array([v_d[0] * s_new / sp, v_d[1] * s_new / sp, v_d[2]])

    def _along(self, tr: TrackEstimate, t_ns: int, p: np.ndarray, v_d: np.ndarray):
        """(mission speed m/s, the track's speed along the mission velocity ``v_d`` m/s, its speed across it m/s, how
        far ahead of the ownship at ``p`` along it the track is now m), or None when the mission is not moving."""
        sp = float(np.hypot(v_d[0], v_d[1]))
        if sp < 1e-6:
            return None
        u = v_d[:2] / sp
        along = float(tr.velocity_mps[:2] @ u)
        return sp, along, float(np.hypot(*(tr.velocity_mps[:2] - along * u))), float((_carried(tr, t_ns) - p)[:2] @ u)

    def _overtaking(self, tr: TrackEstimate, sp: float, along: float, cross: float) -> bool:
        """``yield_overtaking``: the track moves along the path faster than the mission by ``yield_min_closing_mps``
        (crossing it no faster than ``pass_max_cross_mps``); or it was yielded to in this avoidance and still passes a
        yielding ownship (its velocity estimate jumps as detections drop out beside the ownship)."""
        pc = self.cfg.predictive
        if cross > pc.pass_max_cross_mps:
            return False
        if along >= sp + pc.yield_min_closing_mps:
            return True
        return tr.track_id in self._yielded and along >= pc.yield_speed_scale * sp + pc.yield_min_closing_mps

    def _yield_tracks(self, t_ns: int, p: np.ndarray, v_d: np.ndarray,
                      tracks: Sequence[TrackEstimate]) -> list[TrackEstimate]:
        """The tracks overtaking the ownship from behind along the mission velocity ``v_d`` (m/s) that are not yet
        ``yield_pass_margin_m`` ahead of the ownship at ``p`` (``PredictiveConfig.yield_overtaking``)."""
        pc = self.cfg.predictive
        if not pc.yield_overtaking:
            return []
        out = []
        for tr in tracks:
            a = self._along(tr, t_ns, p, v_d)
            if a is None:
                continue
            sp, along, cross, ahead = a
            if ahead >= pc.yield_pass_margin_m or not self._overtaking(tr, sp, along, cross):
                continue
            # Yielding begins only for a confirmed track still behind the ownship, at least yield_start_range_m away,
            # flying within yield_max_angle_deg of the path direction: a turning or crossing intruder that moves
            # along the path for a moment is not overtaking (a 30 deg crossing from behind is let cross by speed
            # control), and one already close is best effort's, not a lane change's.
            r_h = float(np.hypot(*(_carried(tr, t_ns) - p)[:2]))
            if tr.track_id in self._yielded or (
                    tr.confirmed and ahead < 0.0 and r_h >= pc.yield_start_range_m
                    and cross <= np.tan(np.radians(pc.yield_max_angle_deg)) * along):
                out.append(tr)
                self._yielded.add(tr.track_id)
        return out

    def _passed_tracks(self, t_ns: int, p: np.ndarray, v_d: np.ndarray,
                       tracks: Sequence[TrackEstimate]) -> list[TrackEstimate]:
        """``pass_lane``: confirmed tracks in the ownship's way along the path that it overtakes (slower along the
        mission velocity ``v_d`` than the mission by ``yield_min_closing_mps``, crossing it no faster than 0.5 m/s,
        not coming at it, not yet ``yield_pass_margin_m`` behind it)."""
        pc = self.cfg.predictive
        if not pc.pass_lane:
            return []
        out = []
        for tr in tracks:
            a = self._along(tr, t_ns, p, v_d)
            if a is None or not tr.confirmed:
                continue
            sp, along, cross, ahead = a
            if -0.5 <= along <= sp - pc.yield_min_closing_mps and cross <= 0.5 and ahead > -pc.yield_pass_margin_m:
                out.append(tr)
        return out

    def _departing(self, tr: TrackEstimate, t_ns: int, p: np.ndarray, ahead_m: float) -> bool:
        """``yield_overtaking``: the track was yielded to, has overtaken the ownship at ``p`` (m) and is at least
        ``ahead_m`` ahead of it along the path, moving on (see :meth:`_overtaking`)."""
        if not self.cfg.predictive.yield_overtaking or tr.track_id not in self._yielded:
            return False
        a = self._along(tr, t_ns, p, self.mission.sample(self.tau_s)[1])
        return a is not None and a[3] >= ahead_m and self._overtaking(tr, *a[:3])

    def _cpa_pending(self, t_ns: int, p: np.ndarray, v_own: np.ndarray, tracks: Sequence[TrackEstimate],
                     miss_m: float, horizon_s: float | None = None) -> bool:
        """True while some intruder has not yet passed its closest approach to the ownship flying ``v_own`` (m/s)
        from ``p`` (m), within ``horizon_s`` (default the look-ahead) and with a predicted horizontal miss (constant
        velocities) inside ``miss_m`` (m)."""
        horizon = self.cfg.predictive.lookahead_s if horizon_s is None else horizon_s
        for tr in tracks:
            age = max((t_ns - tr.t_ns) * 1e-9, 0.0)
            r = (tr.position_m + tr.velocity_mps * age - p)[:2]
            vr = (tr.velocity_mps - v_own)[:2]
            vv = float(vr @ vr)
            if vv < 1e-6:
                continue
            t_cpa = -float(r @ vr) / vv
            if 0.0 < t_cpa <= horizon and float(np.linalg.norm(r + t_cpa * vr)) < miss_m:
                return True
        return False

    def _actuation_latency_s(self, t_ns: int, tracks: Sequence[TrackEstimate]) -> float:
        """Time from now until a new command moves the vehicle, s: the sensing-to-actuation latency minus the part
        already spent (the freshest track's age: the probe extrapolates the intruder over it), plus the response lag.

        Never less than one guidance period: the command goes out at the next step at the earliest."""
        age = min(max((t_ns - tr.t_ns) * 1e-9, 0.0) for tr in tracks)
        rest = max(self.cfg.latency_s - age, self.cfg.dt_s)
        return rest + self.cfg.predictive.response_lag_s

    def _inside_well_clear(self, t_ns: int, p: np.ndarray, tracks: Sequence[TrackEstimate]) -> bool:
        """True when some track's present position (carried forward over its age) is inside the well-clear cylinder
        around the ownship at ``p`` (m)."""
        vol = self.cfg.volumes
        for tr in tracks:
            r = tr.position_m + tr.velocity_mps * max((t_ns - tr.t_ns) * 1e-9, 0.0) - p
            if float(np.hypot(r[0], r[1])) < vol.well_clear_h_m and abs(float(r[2])) < vol.well_clear_v_m:
                return True
        return False

    def _escaping(self, choice) -> bool:
        """Emergency escape: well clear cannot be kept and the nominal runs into NMAC soon (see PredictiveConfig)."""
        pc = self.cfg.predictive
        return bool(pc.escape and choice is not None and choice.level == 1
                    and choice.nominal_nmac_s <= pc.escape_horizon_s)

    def _hold(self, t_ns: int, why: str) -> GuidanceOutput:
        self._holding = True
        self._lead_gain = 0.0
        self.shaper.reset(np.zeros(3))
        return GuidanceOutput(t_ns, np.zeros(3), 0.0, Reason.HOLDING, float(self.tau_s), why)

    def _distance_to_path(self, p: np.ndarray) -> float:
        return float(np.linalg.norm(p - self.mission.sample(self.tau_s)[0]))

    def _project(self, p: np.ndarray) -> None:
        """Move the mission clock to the ownship's projection on the path (never backwards, at most 5 s ahead)."""
        self.tau_s = max(self.tau_s, self.mission.closest_time(p, self.tau_s, self.tau_s + 5.0))

    def _start_return(self, p: np.ndarray, v: np.ndarray) -> CubicSplineTrajectory:
        """Re-plan a cubic from (p, v) onto the mission, timed so that speed and acceleration stay within limits."""
        cfg, pc = self.cfg, self.cfg.predictive
        self._project(p)
        e = self._distance_to_path(p)
        lim = cfg.limits
        if pc.return_timing == "limits":
            # The shortest re-plan the vehicle can fly comfortably: from the floor up in fine steps.
            T, grow = pc.return_min_s, 1.1
        else:
            T, grow = float(np.clip(2.0 * e / pc.return_speed_mps, pc.return_min_s, pc.return_max_s)), 1.25
        p_m, v_m, _ = self.mission.sample(self.tau_s)
        sp_m = float(np.linalg.norm(v_m))
        # Never faster than the limit, or than the vehicle already is (a return starting at 5.01 m/s against a 5 m/s
        # limit was stretched to return_max_s).
        v_cap = max(lim.max_speed_mps, float(np.linalg.norm(v)) + 1e-6)
        while True:
            tau_join = min(self.tau_s + T, self.mission.t_end_s)
            if pc.return_keep_speed and sp_m > 0.1:
                # Join where the ownship's own along-path speed, eased onto the mission's, carries it in T: a
                # vehicle that passed fast (or braked) is not made to brake (or sprint) back onto the mission clock.
                u = v_m / sp_m
                arc = 0.5 * (max(float(v @ u), 0.0) + sp_m) * T
                tau_join = min(self.mission.closest_time(p_m + arc * u, self.tau_s, self.tau_s + 3.0 * T + 5.0),
                               self.mission.t_end_s)
            p1, v1, _ = self.mission.sample(tau_join)
            ret = CubicSplineTrajectory.from_boundary(p, v, p1, v1, T)
            ts = np.linspace(0.0, T, 21)
            _, rv, ra = ret.sample(ts)
            ok = (np.linalg.norm(rv, axis=1).max() <= v_cap and
                  np.linalg.norm(ra, axis=1).max() <= pc.return_accel_fraction * lim.max_accel_mps2)
            if ok and pc.return_timing == "limits":
                # A cubic's jerk is constant (6 a3); a return that used the whole limit would leave the shaper and
                # the follower's correction nothing.
                ok = float(np.linalg.norm(ret.jerk(0.0))) <= pc.return_jerk_fraction * lim.max_jerk_mps3
            if ok or T >= pc.return_max_s:
                break
            T = min(T * grow, pc.return_max_s)
        self._return, self._return_t0_s, self._tau_join_s = ret, self._clock_s, tau_join
        self._tau_at_return_s = self.tau_s
        self._mode = Reason.RETURNING
        self._off_path = True
        return ret

    def _return_margin(self, t_ns: int, tracks: Sequence[TrackEstimate]) -> float:
        """Worst predicted well-clear margin along the rest of the return spline."""
        pc = self.cfg.predictive
        taus = np.arange(0.0, pc.lookahead_s + 1e-9, pc.probe_dt_s)
        s = self._clock_s - self._return_t0_s
        path = self._return.sample(s + taus)[0]
        commit = self._actuation_latency_s(t_ns, tracks)
        keep = taus >= commit
        m = probe_path_margin(path[keep], tracks, t_ns, taus[keep], self.cfg.volumes, pc, now_m=path[0])
        if pc.handback_hover_check:
            # An intruder that has overtaken and moves on is left out: held where it is, it sits on the path
            # ahead, where every return joins, and the ownship waited off the path until it was out of sight.
            # Should it stop, its track shows it and this probe's own prediction turns back to avoiding.
            hover = [_hovering(tr) for tr in tracks
                     if not self._departing(tr, t_ns, path[0], self.cfg.predictive.yield_pass_margin_m)]
            if hover:
                m = min(m, probe_path_margin(path[keep], hover, t_ns, taus[keep], self.cfg.volumes, pc,
                                             now_m=path[0]))
        return m

    def _predictive(self, t_ns, dt, p, v, tracks) -> tuple[np.ndarray, Reason]:
        cfg = self.cfg
        if self._mode == Reason.RETURNING and self._return is not None:
            s = self._clock_s - self._return_t0_s
            T = self._return.t_end_s
            if s < T:
                if tracks and self._return_margin(t_ns, tracks) < 0.0:
                    self._mode, self._return, self._clear_s = Reason.AVOIDING, None, 0.0
                else:
                    # The mission clock runs towards the join time while the return spline is flown.
                    self.tau_s = self._tau_at_return_s + (self._tau_join_s - self._tau_at_return_s) * (s / T)
                    p_d, v_d, a_d = self._return.sample(s)
                    return self.follower.target(p_d, v_d, a_d, p), Reason.RETURNING
            else:
                self.tau_s, self._return, self._mode = self._tau_join_s, None, Reason.FOLLOWING

        if self._mode == Reason.AVOIDING:
            self._project(p)
        else:
            self.tau_s += dt
        p_d, v_d, a_d = self.mission.sample(self.tau_s)
        v_nom = self.follower.target(p_d, v_d, a_d, p)
        if not tracks:
            choice = None
            conflict = False
        else:
            # While avoiding, deviation is measured from the mission's own velocity, not from the follower's pull
            # back to the path: the way back is the return re-plan's job, and a pull-back inside the search makes
            # the ownship weave in and out of the conflict.
            avoiding = self._mode == Reason.AVOIDING
            # The previous choice (not the shaped command) anchors the jerk and commitment terms.
            prev = self.last_choice.velocity_mps if (avoiding and self.last_choice is not None) else self.shaper.v
            lat = self._actuation_latency_s(t_ns, tracks)
            yielding = self._yield_tracks(t_ns, p, v_d, tracks) if avoiding else []
            if yielding:
                v_search = clip_velocity(np.array([v_d[0], v_d[1], 0.0]) * cfg.predictive.yield_speed_scale
                                         + np.array([0.0, 0.0, v_d[2]]), cfg.limits)
            else:
                v_search = (clip_velocity(self._pass_velocity(v_d, tracks, t_ns, p), cfg.limits) if avoiding
                            else v_nom)
            lanes = yielding + (self._passed_tracks(t_ns, p, v_d, tracks) if avoiding else [])
            choice = choose_velocity(
                t_ns, p, v, v_search, prev, tracks, lat, cfg.limits, cfg.volumes, cfg.predictive,
                search_always=avoiding, path_ref=(p_d, v_d), v_pipeline_mps=self.shaper.v,
                lag_s=max(self._clock_s - self.tau_s - self._lag0_s, 0.0) if avoiding else 0.0,
                yield_tracks=lanes,
            )
            # The probe's inputs, for logs and the battery's hindsight check (eval.encounters).
            self.last_probe = (t_ns, p.copy(), np.array(v, dtype=np.float64), v_search, np.array(prev), lat)
            conflict = choice.nominal_conflict
        if choice is not None or not self._mode == Reason.AVOIDING:
            self.last_choice = choice

        if self._mode == Reason.FOLLOWING:
            if conflict:
                self._mode, self._clear_s = Reason.AVOIDING, 0.0
                self._lag0_s = self._clock_s - self.tau_s
                self._yielded = set()
                self._escape = self._escaping(choice)
                return choice.velocity_mps, Reason.AVOIDING
            if self._off_path:  # finishing the hand-back on the mission spline itself
                if self._distance_to_path(p) <= cfg.return_tolerance_m:
                    self._off_path = False
                else:
                    return v_nom, Reason.RETURNING
            return v_nom, Reason.FOLLOWING

        # AVOIDING: keep the least-deviating safe velocity until the nominal has been conflict-free for a while.
        if cfg.predictive.cpa_handback and tracks:
            wc = cfg.volumes.well_clear_h_m
            # A probe flicker (a young track's velocity jumping) must not end the manoeuvre before the intruder has
            # passed; once it has passed and the range opens, the inflated margin must not keep the ownship out.
            conflict = (conflict and self._cpa_pending(t_ns, p, v_d, tracks, 2.0 * wc)) or self._cpa_pending(
                t_ns, p, v_d, tracks, wc)
        if tracks and self._inside_well_clear(t_ns, p, tracks):
            # No hand-back while an intruder is still inside well clear: a coasting track's velocity goes stale as
            # its detections drop out at close range (below the lowest beam), and its "passed and diverging"
            # prediction is then the least trustworthy exactly when the return would turn into it.
            conflict = True
        self._clear_s = 0.0 if conflict else self._clear_s + dt
        if self._clear_s >= cfg.predictive.clear_hold_s:
            self._start_return(p, self.shaper.v)
            if tracks and self._return_margin(t_ns, tracks) < 0.0:
                self._mode, self._return = Reason.AVOIDING, None  # the hand-back itself would conflict: wait
            else:
                p_d, v_d, a_d = self._return.sample(0.0)
                return self.follower.target(p_d, v_d, a_d, p), Reason.RETURNING
        self._off_path = True
        self._escape = self._escaping(choice)
        return (choice.velocity_mps if choice is not None else v_nom), Reason.AVOIDING
