"""Intruder tracking in the world frame: a constant-jerk GTSAM factor chain with predictions for guidance, the
thesis's Kalman filter and two simple baselines, all behind one multi-target tracker (see :mod:`.tracker`).

The configuration and the error type are imported with the package; the estimators and the tracker (GTSAM, SciPy's
optimize and stats: about a second) on first use of their names, so that reading a configuration stays cheap.
"""

from importlib import import_module

from saa_perception.tracking.base import StateEstimator, TrackingError
from saa_perception.tracking.config import TRACKER_KINDS, TrackerConfig, build_tracker

_LAZY = {
    "ConstantJerkChain": "factor_graph",
    "ConstantVelocityKF": "filters",
    "HoldLastDetection": "filters",
    "ThesisKF": "filters",
    "MahalanobisGNN": "hypothesiser",
    "MofNInitiator": "management",
    "Track": "management",
    "TrackDeleter": "management",
    "ModelBankPredictor": "prediction",
    "Tracker": "tracker",
}

__all__ = [
    "TRACKER_KINDS",
    "ConstantJerkChain",
    "ConstantVelocityKF",
    "HoldLastDetection",
    "MahalanobisGNN",
    "ModelBankPredictor",
    "MofNInitiator",
    "StateEstimator",
    "ThesisKF",
    "Track",
    "TrackDeleter",
    "Tracker",
    "TrackerConfig",
    "TrackingError",
    "build_tracker",
]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # once loaded, a plain module attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
