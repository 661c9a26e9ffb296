"""Tracker configuration (pydantic) and the factory that assembles a :class:`.tracker.Tracker` of any kind.

Kinds (all behind the same management, so they see the same gating, confirmation and deletion):

* ``factor_graph``: the constant-jerk GTSAM chain with the evidence-selected prediction bank;
* ``thesis_kf``: the thesis's discretised constant-jerk KF, exactly as written;
* ``cv_kf``: constant-velocity KF with white-acceleration density ``cv_q`` (the evaluation grid-searches it);
* ``hold_last``: the last detection as estimate and prediction.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import Field, model_validator

from hw.config_base import StrictConfig, require_config
from saa_perception.tracking.models import DEFAULT_P0_SIGMAS

if TYPE_CHECKING:
    from saa_perception.tracking.tracker import Tracker

__all__ = ["TRACKER_KINDS", "VLP16_CONFIRM_M_OF_N", "TrackerConfig", "build_tracker"]

TRACKER_KINDS = ("factor_graph", "thesis_kf", "cv_kf", "hold_last")


# M-of-N confirmation for a VLP-16 looking at small drones: 2 detections within 15 scans (1.5 s, the coasting time
# max_coast_s). At 6-11 m such a target falls between the 2 deg beams on most scans, and a shorter window deletes a
# lone detection before the next one comes (the encounter battery's figures: eval.encounters.EncounterConfig).
# TrackerConfig keeps 3 of 4, the setting of the tracking comparison on the dense recorded tracks; the live app and
# the battery use this one.
VLP16_CONFIRM_M_OF_N: tuple[int, int] = (2, 15)


class TrackerConfig(StrictConfig):
    """Every tracker parameter, with the defaults used by ``saa track-eval``."""

    kind: Literal["factor_graph", "thesis_kf", "cv_kf", "hold_last"] = "factor_graph"
    q_jerk: float = Field(1.0, gt=0, description="jerk-rate density of the chain, m^2/s^7")
    p0_sigmas: tuple[float, float, float] = Field(
        DEFAULT_P0_SIGMAS,
        description="the chain's prior sigmas on a new track's [velocity m/s, acceleration m/s^2, jerk m/s^3] (its "
        "position prior is the first detection's covariance). A loose acceleration prior leaves a young track's "
        "velocity free to follow the detection noise for its first second: (2, 2, 5) gave head-on tracks lateral "
        "velocities jumping by ~1 m/s from scan to scan",
    )
    lag_s: float = Field(2.0, gt=0, description="fixed-lag smoother window, s")
    nominal_dt_s: float = Field(0.1, gt=0, description="scan period: state scaling and thesis-KF Q accumulation")
    aux_q: tuple[float, ...] = (0.3, 1.0, 3.0)
    bank_forget: float = Field(0.99, gt=0, lt=1)
    cv_q: float = Field(0.3, gt=0, description="CV KF white-acceleration density, m^2/s^3")
    hold_q: float = Field(1.0, gt=0, description="hold-last covariance growth, m^2/s")
    gate_prob: float = Field(0.99999, gt=0, le=1, description="chi-square gate probability; 1 = no gate")
    max_innovation_m: float = Field(
        4.0,
        gt=0,
        allow_inf_nan=True,  # inf has a meaning here (no cap); NaN still fails gt=0
        description="largest distance (m) between a track's prediction and a detection it may take, whatever its "
        "covariance: a coasting track's chi-square gate grows to metres and would take clutter that far away "
        "(inf: chi-square gate only). Battery, 1000 encounters seed 7, predictive envelope NMACs: inf 28, 4 m 26, "
        "3 m 27; saa track-eval: factor graph, CV and thesis figures the same at all three, hold-last drops 2 / 1 / 1",
    )
    merge_prob: float = Field(
        0.99, ge=0, lt=1,
        description="duplicate tracks: a coasting track inside this 6-dof chi-square gate (position and velocity) "
        "of a confirmed track updated on the same scan is deleted as a second copy of that target (0: never). "
        "saa track-eval with the tighter p0_sigmas: factor-graph drops 5 without, 2 with (autel_track_2's two "
        "copies took turns at its detections for 3 s); in the battery (1000 encounters, seed 7) it acts on 3 encounters, "
        "none of them near well clear, and no aggregate figure moves",
    )
    confirm_m: int = Field(3, ge=1, description="M of M-of-N: detections that confirm a young track")
    confirm_n: int = Field(
        4, ge=1, description="N of M-of-N: within its first this many scans (the live app: VLP16_CONFIRM_M_OF_N)"
    )
    camera_confirms: bool = Field(
        True,
        description="a camera-confirmed detection (Detection.camera_confirmed) confirms the young track it updates or "
        "starts at once, without waiting for M of N (the thesis's LIDAR-camera fusion against LIDAR clutter). "
        "Detections without a camera verdict never carry the flag, so without a camera nothing changes",
    )
    max_coast_s: float = Field(1.5, gt=0)
    max_pos_sigma_m: float = Field(3.0, gt=0)
    horizons_s: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)
    path_step_s: float = Field(0.5, ge=0, description="sampled predicted path step, s (0: horizons only)")
    path_max_s: float = Field(3.0, gt=0)

    @model_validator(mode="after")
    def _check(self):
        if not all(s > 0 for s in self.p0_sigmas):
            raise ValueError(f"p0_sigmas must be three positive sigmas [v, a, j], got {self.p0_sigmas}")
        if self.confirm_m > self.confirm_n:
            raise ValueError(f"confirm_m ({self.confirm_m}) must not exceed confirm_n ({self.confirm_n})")
        if (
            not self.horizons_s
            or any(h <= 0 for h in self.horizons_s)
            or list(self.horizons_s) != sorted(self.horizons_s)
        ):
            raise ValueError("horizons_s must be positive and increasing")
        return self


def build_tracker(config: TrackerConfig | None = None) -> Tracker:
    """Assemble the tracker of ``config.kind``."""
    # Imported here: GTSAM and SciPy's optimize/stats take about a second to import, and reading a configuration
    # (every command does, through eval.config) does not need them.
    from saa_perception.tracking.estimators import PredictiveEstimator
    from saa_perception.tracking.factor_graph import ConstantJerkChain, check_detection_covariance
    from saa_perception.tracking.filters import ConstantVelocityKF, HoldLastDetection, ThesisKF
    from saa_perception.tracking.hypothesiser import MahalanobisGNN
    from saa_perception.tracking.management import DuplicateMerger, MofNInitiator, TrackDeleter
    from saa_perception.tracking.prediction import ModelBankPredictor
    from saa_perception.tracking.tracker import Tracker

    cfg = require_config("build_tracker: config", config, TrackerConfig)
    if cfg.kind == "factor_graph":

        def factory(det):
            core = ConstantJerkChain(det, q=cfg.q_jerk, lag_s=cfg.lag_s, dt0_s=cfg.nominal_dt_s,
                                     p0_sigmas=cfg.p0_sigmas)
            bank = ModelBankPredictor(
                horizons_s=cfg.horizons_s, aux_q=cfg.aux_q, forget=cfg.bank_forget, tol_s=0.5 * cfg.nominal_dt_s
            )
            return PredictiveEstimator(core, bank, det)
    elif cfg.kind == "thesis_kf":

        def factory(det):
            return ThesisKF(det, nominal_dt_s=cfg.nominal_dt_s)
    elif cfg.kind == "cv_kf":

        def factory(det):
            return ConstantVelocityKF(det, q=cfg.cv_q)
    else:

        def factory(det):
            return HoldLastDetection(det, q_hold=cfg.hold_q)

    return Tracker(
        factory,
        hypothesiser=MahalanobisGNN(cfg.gate_prob, cfg.max_innovation_m),
        initiator=MofNInitiator(cfg.confirm_m, cfg.confirm_n, cfg.camera_confirms),
        deleter=TrackDeleter(cfg.max_coast_s, cfg.max_pos_sigma_m),
        merger=DuplicateMerger(cfg.merge_prob) if cfg.merge_prob > 0.0 else None,
        horizons_s=cfg.horizons_s,
        path_step_s=cfg.path_step_s,
        path_max_s=cfg.path_max_s,
        detection_check=check_detection_covariance if cfg.kind == "factor_graph" else None,
    )
