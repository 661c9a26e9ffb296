"""Evaluation truth: GNSS fixes to a local ENU trajectory (exact WGS-84), or truth poses.

GNSS is used here only, to judge the estimate; it never enters the localizer.

- Geodetic to ENU with ``pymap3d.geodetic2enu`` around the first valid fix (exact ellipsoid maths; a flat-earth
  shortcut is metres off over a kilometre).
- The antenna lever arm (body frame, m) is removed when the estimate's attitude is known: truth for the body origin
  is ``p_antenna - R_world_body @ lever_arm``; without attitude it is reported as not applied.
- Quality flags: NO_FIX fixes are dropped, and so are fixes no receiver on a drone gives (ellipsoid height outside
  ``ALT_RANGE_M``), counted; an outlier first fix is not the origin; dropouts (gaps longer than ``max_gap_s``) are reported and never bridged;
  outliers (residual to a robust local fit above ``outlier_sigma`` x the noise floor) are flagged and removed.
- Noise floor: the RMS of the residual of each fix to a local quadratic fit over its neighbours (window of
  ``floor_window_s``), scaled for the fit's degrees of freedom: the error an estimate cannot be shown to beat.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from eval.trajectory import EvalError, Trajectory
from hw.records import GnssFix, GnssStatus, PoseStamped

__all__ = ["GnssTruth", "gnss_truth", "pose_truth"]


@dataclass(frozen=True)
class GnssTruth:
    """A truth trajectory built from GNSS, with its quality report."""

    trajectory: Trajectory
    origin_lla: tuple[float, float, float]
    n_fixes: int
    n_no_fix: int
    n_outliers: int
    dropouts: list[tuple[float, float]] = field(default_factory=list)  # (start s, length s) from the first fix
    noise_floor_m: float | None = None
    reported_sigma_m: float | None = None
    max_gap_s: float = 0.0
    n_implausible: int = 0  # fixes dropped as impossible (see ALT_RANGE_M), beside n_no_fix


# Ellipsoid heights a fix on a drone can have (m): the Dead Sea shore is -430 m, the geoid departs from the ellipsoid
# by about +-100 m, and the vehicle flies below 20 km. A fix outside is a corrupt value, not a place: a first fix of
# 1e9 m height made the whole truth trajectory relative to it (found in review: no error, every figure wrong).
ALT_RANGE_M = (-1000.0, 20000.0)


def _plausible(f: GnssFix) -> bool:
    # (GnssFix itself holds latitude and longitude in range and every value finite)
    return ALT_RANGE_M[0] <= float(f.alt_m) <= ALT_RANGE_M[1]


def _local_quadratic_residuals(t_s: np.ndarray, p: np.ndarray, window_s: float, usable: np.ndarray) -> np.ndarray:
    """Leave-one-out residual of each point to a quadratic fit of its usable neighbours within +/- window_s / 2."""
    n = len(t_s)
    res = np.full(n, np.nan)
    lo = np.searchsorted(t_s, t_s - window_s / 2)
    hi = np.searchsorted(t_s, t_s + window_s / 2, side="right")
    for i in range(n):  # per fix (a few thousand at most), each a tiny least-squares solve
        idx = np.r_[lo[i] : i, i + 1 : hi[i]]
        idx = idx[usable[idx]]
        if idx.size < 5:
            continue
        dt = t_s[idx] - t_s[i]
        A = np.stack([np.ones_like(dt), dt, dt**2], axis=1)
        coef, *_ = np.linalg.lstsq(A, p[idx], rcond=None)
        res[i] = float(np.linalg.norm(p[i] - coef[0]))
    return res


def _flag_outliers(t_s, p, window_s, outlier_sigma, max_rounds=20):
    """Iteratively flag fixes far from the fit of their neighbours.

    Only a fix that is the worst within its own window is flagged in a round: an outlier also inflates its
    neighbours' residuals, which must not be flagged with it. Returns (outlier mask, final residuals).
    """
    outliers = np.zeros(len(p), dtype=bool)
    for _ in range(max_rounds):
        res = _local_quadratic_residuals(t_s, p, window_s, ~outliers)
        good = np.isfinite(res) & ~outliers
        if np.count_nonzero(good) < 5:
            return outliers, res
        med = np.median(res[good])
        mad = np.median(np.abs(res[good] - med)) * 1.4826
        thresh = med + outlier_sigma * max(mad, 0.05 * med, 1e-3)
        cand = np.flatnonzero(good & (res > thresh))
        if cand.size == 0:
            return outliers, res
        r = np.where(good, res, -np.inf)
        lo = np.searchsorted(t_s, t_s[cand] - window_s / 2)
        hi = np.searchsorted(t_s, t_s[cand] + window_s / 2, side="right")
        worst = [c for c, a, b in zip(cand, lo, hi, strict=True) if r[c] >= np.max(r[a:b])]
        outliers[worst] = True
    return outliers, res


def gnss_truth(
    fixes: Sequence[GnssFix],
    origin_lla: tuple[float, float, float] | None = None,
    max_gap_s: float = 2.0,
    outlier_sigma: float = 5.0,
    floor_window_s: float = 4.0,
) -> GnssTruth:
    """Turn GNSS fixes into an ENU truth trajectory of the antenna, with dropouts, outliers and noise floor."""
    import pymap3d

    fixed = [f for f in fixes if f.status != GnssStatus.NO_FIX]
    n_no_fix = len(fixes) - len(fixed)
    valid = [f for f in fixed if _plausible(f)]
    if len(valid) < 3:
        raise EvalError(f"too few GNSS fixes for a truth trajectory: {len(valid)} valid of {len(fixes)}"
                        + (f" ({len(fixed) - len(valid)} with impossible positions)" if len(valid) < len(fixed) else ""))
    t_ns = np.array([f.t_ns for f in valid], dtype=np.int64)
    order = np.argsort(t_ns, kind="stable")
    t_ns = t_ns[order]
    keep = np.r_[True, np.diff(t_ns) > 0]
    lla = np.array([[f.lat_deg, f.lon_deg, f.alt_m] for f in valid])[order][keep]
    t_ns = t_ns[keep]
    o = origin_lla if origin_lla is not None else tuple(float(v) for v in lla[0])
    e, n, u = pymap3d.geodetic2enu(lla[:, 0], lla[:, 1], lla[:, 2], o[0], o[1], o[2])
    p = np.stack([e, n, u], axis=1)
    sig = np.array([np.sqrt(np.trace(f.position_covariance_m2)) for f in valid])[order][keep]

    t_s = (t_ns - t_ns[0]) / 1e9
    outliers, res = _flag_outliers(t_s, p, floor_window_s, outlier_sigma)
    if origin_lla is None and outliers[0] and not outliers.all():
        # The origin is the first fix that is no outlier: an outlier origin put every position metres to kilometres
        # off. (ENU around another point is a rigid motion of these, so the flags and residuals do not change.)
        o = tuple(float(v) for v in lla[int(np.argmin(outliers))])
        e, n, u = pymap3d.geodetic2enu(lla[:, 0], lla[:, 1], lla[:, 2], o[0], o[1], o[2])
        p = np.stack([e, n, u], axis=1)
    inl = np.isfinite(res) & ~outliers
    floor = None
    if np.count_nonzero(inl) >= 5:
        # Leave-one-out residual variance of a 3-parameter fit to k neighbours ~ sigma^2 (1 + 3/k).
        k = max(int(round(floor_window_s * (len(t_s) / max(t_s[-1], 1e-9)))), 6)
        floor = float(np.sqrt(np.mean(res[inl] ** 2) / (1.0 + 3.0 / k)))
    gaps = np.diff(t_s)
    dropouts = [(float(t_s[i]), float(gaps[i])) for i in np.flatnonzero(gaps > max_gap_s)]
    keep_idx = ~outliers
    traj = Trajectory(t_ns[keep_idx], p[keep_idx], None, "gnss")
    return GnssTruth(
        trajectory=traj,
        origin_lla=(float(o[0]), float(o[1]), float(o[2])),
        n_fixes=len(fixes),
        n_no_fix=n_no_fix,
        n_outliers=int(np.count_nonzero(outliers)),
        dropouts=dropouts,
        noise_floor_m=floor,
        reported_sigma_m=float(np.median(sig)) if sig.size else None,
        max_gap_s=float(np.max(gaps)) if gaps.size else 0.0,
        n_implausible=len(fixed) - len(valid),
    )


def pose_truth(poses: Sequence[PoseStamped], child_frame: str = "body") -> Trajectory:
    """A truth trajectory from truth poses of one child frame, sorted, duplicates dropped."""
    sel = [p for p in poses if p.child_frame == child_frame]
    if len(sel) < 2:
        raise EvalError(f"too few truth poses for frame {child_frame!r}: {len(sel)}")
    sel.sort(key=lambda p: p.t_ns)
    t = np.array([p.t_ns for p in sel], dtype=np.int64)
    keep = np.r_[True, np.diff(t) > 0]
    T = np.stack([p.T_world_body for p in sel])[keep]
    return Trajectory.from_poses(t[keep], T, name=f"truth:{child_frame}")


def remove_lever_arm(antenna: Trajectory, est_aligned: Trajectory, lever_arm_m) -> Trajectory:
    """Body-origin truth from antenna positions, using the (aligned, associated) estimate's attitude."""
    la = np.asarray(lever_arm_m, dtype=float)
    if not np.any(la) or not est_aligned.has_orientation:
        return antenna
    offset = est_aligned.rotations.apply(la)
    return Trajectory(antenna.t_ns, antenna.positions_xyz - offset, None, antenna.name)
