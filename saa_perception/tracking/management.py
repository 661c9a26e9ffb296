"""Track life cycle: M-of-N initiation/confirmation and deletion.

* A detection no track claims starts a *tentative* track.
* Confirmation: a tentative track becomes *confirmed* once it was associated in ``m`` of its first ``n`` scans; one that
  can no longer reach ``m`` is deleted (that is how isolated clutter dies).
  With ``camera_confirms``, one camera-confirmed detection confirms it at once (LIDAR-camera fusion).
* A confirmed track that misses a scan is *coasting*: its state is extrapolated and its covariance grows; a detection
  inside the (growing) gate re-acquires it and it is confirmed again.
* Deletion: a coasting track is deleted when it has gone ``max_coast_s`` without a detection or its position sigma
  exceeds ``max_pos_sigma_m``.
* Duplicates (:class:`DuplicateMerger`): a coasting track whose position and velocity agree, within a chi-square gate
  on their summed covariance, with a confirmed track that took a detection on the same scan is a second copy of that
  target (the target left one track's gate for a scan, a new track formed on it and now takes its detections): it is
  deleted. Two targets that meet keep their tracks, because their velocities differ.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from saa_perception.tracking.base import StateEstimator

__all__ = ["DuplicateMerger", "MofNInitiator", "Track", "TrackDeleter"]


@dataclass
class Track:
    """One track's bookkeeping (mutable, internal to the tracker)."""

    track_id: int
    estimator: StateEstimator
    t_first_ns: int
    t_last_detection_ns: int
    status: str = "tentative"
    hits: list[bool] = field(default_factory=lambda: [True])  # first scans only: what M-of-N needs
    t_confirmed_ns: int | None = None
    nis_sum: float = 0.0
    n_updates: int = 0
    camera_hits: int = 0  # detections the camera confirmed (saa_perception.camera_confirm)
    det_keys: list = field(default_factory=list)  # keys of the detections taken while tentative (late camera verdicts)


class MofNInitiator:
    """M-of-N confirmation (defaults 3 of 4 scans).

    camera_confirms: a tentative track is also confirmed as soon as one of its detections is camera-confirmed
    (``Detection.camera_confirmed``, :mod:`saa_perception.camera_confirm`): the LIDAR cluster and a compact blob in
    the image agree, which is the evidence the M-of-N rule waits several scans for.
    """

    def __init__(self, m: int = 3, n: int = 4, camera_confirms: bool = False) -> None:
        if not 1 <= m <= n:
            raise ValueError(f"M-of-N needs 1 <= m <= n, got m={m}, n={n}")
        self.m, self.n = m, n
        self.camera_confirms = bool(camera_confirms)

    def review(self, track: Track, t_ns: int) -> bool:
        """Update ``track.status`` after a scan; return False when a tentative track must be dropped."""
        if track.status != "tentative":
            return True
        hits = track.hits[: self.n]
        if sum(hits) >= self.m or (self.camera_confirms and track.camera_hits > 0):
            track.status = "confirmed"
            track.t_confirmed_ns = t_ns
            return True
        return sum(hits) + (self.n - len(hits)) >= self.m


class TrackDeleter:
    """Deletes coasting tracks that are stale or too uncertain."""

    def __init__(self, max_coast_s: float = 1.5, max_pos_sigma_m: float = 3.0) -> None:
        self.max_coast_ns = int(max_coast_s * 1e9)
        self.max_var = max_pos_sigma_m**2

    def should_delete(self, track: Track, t_ns: int) -> bool:
        if track.status == "tentative":
            return False
        if t_ns - track.t_last_detection_ns > self.max_coast_ns:
            return True
        _, P = track.estimator.predict_position(t_ns)
        return float(np.max(np.linalg.eigvalsh(P))) > self.max_var


class DuplicateMerger:
    """Finds coasting tracks that duplicate a freshly updated confirmed one (see the module docstring).

    prob: probability of the 6-dof chi-square gate on the [position, velocity] difference of the two estimates,
    with the sum of their covariances. Two copies of one target share detections, so treating them as independent
    overstates the covariance of their difference and the gate is looser than an exact one would be; what keeps two
    real intruders that meet apart is the velocity half of the test (a position-only gate deletes one of them).
    """

    def __init__(self, prob: float = 0.99) -> None:
        if not 0.0 < prob < 1.0:
            raise ValueError(f"DuplicateMerger: prob must lie in (0, 1), got {prob}")
        self.gate = float(chi2.ppf(prob, 6))

    def duplicates(self, tracks: list[Track], updated_ids: set[int], t_ns: int) -> set[int]:
        """Ids of the coasting tracks among ``tracks`` that duplicate a confirmed track updated on this scan."""
        fresh = [tr for tr in tracks if tr.status == "confirmed" and tr.track_id in updated_ids]
        stale = [tr for tr in tracks if tr.status == "coasting"]  # coasting: it missed this scan
        if not fresh or not stale:
            return set()

        def state(tr: Track) -> tuple[np.ndarray, np.ndarray]:
            p, v, _, P = tr.estimator.estimate(t_ns)
            return np.concatenate([p, v]), P

        fresh_states = [state(tr) for tr in fresh]
        out = set()
        for tr in stale:
            x, P = state(tr)
            for xf, Pf in fresh_states:
                d = x - xf
                if float(d @ np.linalg.solve(P + Pf, d)) <= self.gate:
                    out.add(tr.track_id)
                    break
        return out
