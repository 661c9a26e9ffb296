"""Gating and association: Mahalanobis gate, then global nearest neighbour.

For track ``i`` and detection ``j`` at the scan time: ``d2_ij = nu^T S^-1 nu`` with ``nu = z_j - H x_i-`` and
``S = H P_i- H^T + R_j``. Pairs with ``d2 > gate`` (chi-square, 3 dof, ``gate_prob``) are impossible; the rest are
assigned one-to-one minimising the summed ``d2 + ln det S`` (the negative log-likelihood up to a constant, so a
diffuse coasting track does not win every detection merely by being wide) with ``scipy.optimize.linear_sum_assignment``.

The gate is also bounded in metres (``max_innovation_m``, the classic maximum gate size): a coasting track's covariance
grows to metres, and its 5-sigma gate with it (at 1.9 m per axis it reaches 9.7 m), wide enough to take clutter or
another object metres away and run off after it, leaving the target untracked. A detection farther than that from the
prediction starts its own track instead; when it is the target after a hard manoeuvre, the new track confirms and the
old one coasts out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

from saa_perception.tracking.base import StateEstimator
from saa_perception.types import Detection

__all__ = ["MahalanobisGNN"]


class MahalanobisGNN:
    """Hypothesiser: ``associate(t_ns, estimators, detections) -> [(track_index, detection_index), ...]``."""

    def __init__(self, gate_prob: float = 0.999, max_innovation_m: float = math.inf) -> None:
        # gate_prob = 1: no gate (every pairing allowed; the thesis filter ran that way)
        self.gate = float(chi2.ppf(gate_prob, 3)) if gate_prob < 1.0 else float("inf")
        self.max_innovation_m2 = max_innovation_m**2

    def distances(self, t_ns: int, estimators: Sequence[StateEstimator], detections: Sequence[Detection]):
        """(T, D) squared Mahalanobis distances and (T, D) association costs (inf outside the gate)."""
        nt, nd = len(estimators), len(detections)
        d2 = np.full((nt, nd), np.inf)
        cost = np.full((nt, nd), np.inf)
        for i, est in enumerate(estimators):
            for j, det in enumerate(detections):
                nu, S = est.innovation_cov(t_ns, det)
                L = np.linalg.cholesky(S)
                w = np.linalg.solve(L, nu)
                d2[i, j] = float(w @ w)
                if d2[i, j] <= self.gate and float(nu @ nu) <= self.max_innovation_m2:
                    cost[i, j] = d2[i, j] + 2.0 * float(np.sum(np.log(np.diag(L))))
        return d2, cost

    def associate(self, t_ns: int, estimators: Sequence[StateEstimator], detections: Sequence[Detection]):
        if not estimators or not detections:
            return []
        _, cost = self.distances(t_ns, estimators, detections)
        finite = np.isfinite(cost)
        if not finite.any():
            return []
        big = np.where(finite, cost, 0.0).max() + 1e6  # stand-in for "impossible", dropped after the assignment
        rows, cols = linear_sum_assignment(np.where(finite, cost, big))
        return [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if finite[r, c]]
