"""The multi-target tracker: wires a per-track estimator factory, a hypothesiser, an initiator and a deleter
(Stone Soup style: every part comes in through the constructor, so the filters under test share all management).

Per scan ``step(t_ns, detections)``:

1. check the input (scans strictly increasing in time, detections inside their scan, finite values);
2. gate and associate detections to live tracks (:class:`.hypothesiser.MahalanobisGNN`);
3. update associated tracks (recording the NIS); the others miss the scan: a confirmed one is then *coasting*;
4. confirm or drop tentative tracks (:class:`.management.MofNInitiator`; with its ``camera_confirms``, a
   camera-confirmed detection confirms the track it updates or starts at once), delete stale ones
   (:class:`.management.TrackDeleter`) and coasting duplicates of updated ones (:class:`.management.DuplicateMerger`,
   when given);
5. start tentative tracks from unclaimed detections;
6. return one :class:`saa_perception.types.TrackEstimate` per live track, with predictions at the horizons and
   along the sampled path.

A camera verdict that comes after its scan was stepped (the nearest frame arrived later) goes in through
:meth:`Tracker.camera_confirm`, which confirms the tentative track that took that detection.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from saa_perception.tracking.base import StateEstimator, TrackingError, check_detection
from saa_perception.tracking.hypothesiser import MahalanobisGNN
from saa_perception.tracking.management import DuplicateMerger, MofNInitiator, Track, TrackDeleter
from saa_perception.types import Detection, PredictedState, TrackEstimate

__all__ = ["Tracker"]


class Tracker:
    """Multi-target tracker (see module docstring).

    estimator_factory: builds a track's :class:`.base.StateEstimator` from its first detection.
    horizons_s: prediction horizons (s); path_step_s, path_max_s: the sampled predicted path (s).
    detection_check: raises :class:`.base.TrackingError` for a detection the estimators cannot take (e.g. the
    factor-graph chain's :func:`.factor_graph.check_detection_covariance`); run on every detection of a scan before
    anything changes, so that a refused scan leaves the tracker as it was.
    """

    def __init__(
        self,
        estimator_factory: Callable[[Detection], StateEstimator],
        hypothesiser: MahalanobisGNN | None = None,
        initiator: MofNInitiator | None = None,
        deleter: TrackDeleter | None = None,
        merger: DuplicateMerger | None = None,
        horizons_s: Sequence[float] = (0.5, 1.0, 2.0, 3.0),
        path_step_s: float = 0.5,
        path_max_s: float = 3.0,
        detection_check: Callable[[Detection], None] | None = None,
    ) -> None:
        self.factory = estimator_factory
        self.detection_check = detection_check
        self.hypothesiser = hypothesiser or MahalanobisGNN()
        self.initiator = initiator or MofNInitiator()
        self.deleter = deleter or TrackDeleter()
        self.merger = merger
        path = np.arange(1, int(round(path_max_s / path_step_s)) + 1) * path_step_s if path_step_s > 0 else []
        self.dts_s = np.unique(np.round(np.concatenate([np.asarray(horizons_s, float), path]), 9))
        self.tracks: list[Track] = []
        self.deleted: list[Track] = []
        self.last_nis: dict[int, float] = {}
        self._next_id = 1
        self._t_ns: int | None = None

    def _check(self, t_ns: int, detections: Sequence[Detection]) -> None:
        if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
            raise TrackingError(f"Tracker.step: t_ns must be integer nanoseconds, got {type(t_ns).__name__}")
        if self._t_ns is not None and t_ns <= self._t_ns:
            raise TrackingError(
                f"Tracker.step: detections out of time order: scan at t_ns={t_ns} is not after the previous scan "
                f"at t_ns={self._t_ns}"
            )
        for k, det in enumerate(detections):
            if not isinstance(det, Detection):
                raise TrackingError(
                    f"Tracker.step: scan t_ns={t_ns}, detection {k} is a {type(det).__name__}, not a Detection"
                )
            check_detection(det, f"Tracker.step: scan t_ns={t_ns}, detection {k}")
            if self.detection_check is not None:
                self.detection_check(det)
            if det.t_ns > t_ns or (self._t_ns is not None and det.t_ns <= self._t_ns):
                raise TrackingError(
                    f"Tracker.step: detections out of time order: detection {k} at t_ns={det.t_ns} lies outside "
                    f"its scan ({self._t_ns}, {t_ns}]"
                )

    def step(self, t_ns: int, detections: Sequence[Detection]) -> list[TrackEstimate]:
        """Process one scan's detections (world frame) at ``t_ns``; return the live tracks' estimates."""
        if detections is None or isinstance(detections, Detection | str | bytes):
            raise TrackingError(
                f"Tracker.step: detections must be a sequence of Detection (empty: none seen), got "
                f"{type(detections).__name__}"
            )
        if not isinstance(detections, Sequence):
            detections = list(detections)  # a generator would be used up by the checks, its detections lost
        self._check(t_ns, detections)
        t_ns = int(t_ns)
        self._t_ns = t_ns
        self.last_nis = {}
        pairs = self.hypothesiser.associate(t_ns, [tr.estimator for tr in self.tracks], detections)
        claimed = {j for _, j in pairs}
        hit_tracks = {i: j for i, j in pairs}
        keep: list[Track] = []
        for i, tr in enumerate(self.tracks):
            if i in hit_tracks:
                det = detections[hit_tracks[i]]
                nis = tr.estimator.update(det)
                tr.nis_sum += nis
                tr.n_updates += 1
                self.last_nis[tr.track_id] = nis
                tr.t_last_detection_ns = det.t_ns
                if tr.status == "tentative":
                    tr.det_keys.append(_det_key(det))
                tr.camera_hits += bool(det.camera_confirmed)
                if len(tr.hits) < self.initiator.n:
                    tr.hits.append(True)
                if tr.status == "coasting":
                    tr.status = "confirmed"  # re-acquired
            else:
                if len(tr.hits) < self.initiator.n:
                    tr.hits.append(False)
                if tr.status == "confirmed":
                    tr.status = "coasting"
            alive = self.initiator.review(tr, t_ns) and not self.deleter.should_delete(tr, t_ns)
            (keep if alive else self.deleted).append(tr)
        if self.merger is not None:
            dup = self.merger.duplicates(keep, {self.tracks[i].track_id for i in hit_tracks}, t_ns)
            self.deleted.extend(tr for tr in keep if tr.track_id in dup)
            keep = [tr for tr in keep if tr.track_id not in dup]
        for j, det in enumerate(detections):
            if j not in claimed:
                tr = Track(self._next_id, self.factory(det), det.t_ns, det.t_ns, camera_hits=int(det.camera_confirmed),
                           det_keys=[_det_key(det)])
                if det.camera_confirmed:
                    self.initiator.review(tr, t_ns)  # camera_confirms: confirmed on its first detection
                keep.append(tr)
                self._next_id += 1
        self.tracks = keep
        return [self._estimate(tr, t_ns) for tr in self.tracks]

    def takers(self, t_ns: int, detections: Sequence[Detection]) -> list[str | None]:
        """The status ("tentative", "confirmed", "coasting") of the track each detection would update if the next
        step were at ``t_ns`` with these detections (None: it would start a track). Nothing changes: it is the
        association :meth:`step` makes, asked ahead (a camera verdict on a detection a confirmed or coasting track
        takes changes nothing in tracking)."""
        out: list[str | None] = [None] * len(detections)
        for i, j in self.hypothesiser.associate(int(t_ns), [tr.estimator for tr in self.tracks], detections):
            out[j] = self.tracks[i].status
        return out

    def camera_confirm(self, det: Detection) -> int | None:
        """A late camera verdict: ``det`` (a detection already stepped, with ``camera_confirmed``) counts for the
        track that took it; with the initiator's ``camera_confirms`` a tentative one is confirmed now (its estimates
        say so from the next step). Returns that track's id, None when no live tentative track took ``det``."""
        if not det.camera_confirmed:
            return None
        key = _det_key(det)
        for tr in self.tracks:
            if tr.status == "tentative" and key in tr.det_keys:
                tr.camera_hits += 1
                self.initiator.review(tr, self._t_ns)
                return tr.track_id
        return None

    def _estimate(self, tr: Track, t_ns: int) -> TrackEstimate:
        p, v, a, cov = tr.estimator.estimate(t_ns)
        pos, pcov, vel = tr.estimator.predict_ahead(t_ns, self.dts_s)
        preds = tuple(
            PredictedState(
                dt_s=float(d), position_m=pos[k], cov_pos_m2=0.5 * (pcov[k] + pcov[k].T), velocity_mps=vel[k]
            )
            for k, d in enumerate(self.dts_s)
        )
        return TrackEstimate(
            track_id=tr.track_id,
            t_ns=t_ns,
            position_m=p,
            velocity_mps=v,
            cov_pv=0.5 * (cov + cov.T),
            acceleration_mps2=a,
            predictions=preds,
            status=tr.status,
            t_last_detection_ns=tr.t_last_detection_ns,
        )


def _det_key(det: Detection) -> tuple:
    """Identity of a detection across ``dataclasses.replace`` (the camera verdict copies it): stamp and position."""
    return int(det.t_ns), det.position_world_m.tobytes()
