"""Trajectory metrics, pure maths: alignment (SE(3) Umeyama, 4-DOF), ATE, RPE, KITTI drift, path length.

Definitions follow evo (``evo_ape`` / ``evo_rpe``) so that the numbers agree with it on the same TUM files:

- ATE: after aligning the estimate to the reference (``p_ref ~ R p_est + t``), the per-pose position error
  ``e_i = |R p_est_i + t - p_ref_i|``; RMSE, mean, median, max; horizontal (x, y) and vertical (z) parts separately.
- RPE at a delta (frames, seconds or metres of reference path): for consecutive pairs (i, j) chosen on the reference,
  ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q the reference and P the estimated poses; translation error ``|t(E)|``,
  rotation error ``angle(R(E))``. As a ratio: mean translation error / delta (%), mean angle / delta (deg/m).
  With a position-only reference (GNSS) the orientation is unknown, so the translation error is measured in the
  aligned world frame: ``|(p_j - p_i)_est - (p_j - p_i)_ref|`` and no rotation error is reported.
- KITTI drift: the KITTI devkit's average over all sub-paths of 100, 200, ..., 800 m starting every 10th pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from hw.errors import SaaError

__all__ = [
    "Alignment",
    "EvalError",
    "Trajectory",
    "align_4dof",
    "align_se3",
    "associate",
    "ate",
    "kitti_drift",
    "path_length",
    "position_errors",
    "rpe",
]


class EvalError(SaaError):
    """A trajectory evaluation cannot be done (too short, no overlap, degenerate alignment)."""


@dataclass(frozen=True)
class Trajectory:
    """Timed positions (N, 3) in metres, with optional orientations as quaternions (N, 4) w, x, y, z."""

    t_ns: np.ndarray
    positions_xyz: np.ndarray
    orientations_quat_wxyz: np.ndarray | None = None
    name: str = ""

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns, dtype=np.int64)
        p = np.asarray(self.positions_xyz, dtype=np.float64).reshape(-1, 3)
        if t.shape != (p.shape[0],):
            raise EvalError(f"trajectory {self.name!r}: {t.shape[0]} stamps for {p.shape[0]} positions")
        if t.size and np.any(np.diff(t) <= 0):
            raise EvalError(f"trajectory {self.name!r}: stamps are not strictly increasing")
        if not np.all(np.isfinite(p)):
            raise EvalError(f"trajectory {self.name!r}: non-finite positions")
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "positions_xyz", p)
        if self.orientations_quat_wxyz is not None:
            q = np.asarray(self.orientations_quat_wxyz, dtype=np.float64).reshape(-1, 4)
            if q.shape[0] != p.shape[0]:
                raise EvalError(f"trajectory {self.name!r}: {q.shape[0]} orientations for {p.shape[0]} positions")
            q = q / np.linalg.norm(q, axis=1, keepdims=True)
            object.__setattr__(self, "orientations_quat_wxyz", q)

    @classmethod
    def from_poses(cls, t_ns, T_world_body: np.ndarray, name: str = "") -> Trajectory:
        T = np.asarray(T_world_body, dtype=np.float64).reshape(-1, 4, 4)
        q_xyzw = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        return cls(t_ns, T[:, :3, 3], np.roll(q_xyzw, 1, axis=1), name)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def has_orientation(self) -> bool:
        return self.orientations_quat_wxyz is not None

    @property
    def rotations(self) -> Rotation:
        if self.orientations_quat_wxyz is None:
            raise EvalError(f"trajectory {self.name!r} has no orientations")
        return Rotation.from_quat(np.roll(self.orientations_quat_wxyz, -1, axis=1))

    @property
    def duration_s(self) -> float:
        return float((self.t_ns[-1] - self.t_ns[0]) / 1e9) if len(self) else 0.0

    def poses(self) -> np.ndarray:
        """(N, 4, 4) poses; identity rotations where the trajectory has no orientation."""
        T = np.tile(np.eye(4), (len(self), 1, 1))
        if self.has_orientation:
            T[:, :3, :3] = self.rotations.as_matrix()
        T[:, :3, 3] = self.positions_xyz
        return T

    def subset(self, idx) -> Trajectory:
        q = None if self.orientations_quat_wxyz is None else self.orientations_quat_wxyz[idx]
        return Trajectory(self.t_ns[idx], self.positions_xyz[idx], q, self.name)

    def transformed(self, R: np.ndarray, t: np.ndarray) -> Trajectory:
        """The trajectory moved by ``p -> R p + t`` (orientations rotated by R)."""
        p = self.positions_xyz @ R.T + t
        q = None
        if self.has_orientation:
            q = np.roll((Rotation.from_matrix(R) * self.rotations).as_quat(), 1, axis=1)
        return Trajectory(self.t_ns, p, q, self.name)


@dataclass(frozen=True)
class Alignment:
    """``p_ref ~ R @ p_est + t``; ``kind`` is "se3" or "4dof"; ``n_used`` poses were used."""

    R: np.ndarray
    t: np.ndarray
    kind: str
    n_used: int


def _check_pair(est: np.ndarray, ref: np.ndarray, need: int) -> None:
    if est.shape != ref.shape:
        raise EvalError(f"alignment needs matched positions, got {est.shape} and {ref.shape}")
    if est.shape[0] < need:
        raise EvalError(f"too short to align: {est.shape[0]} matched poses, need at least {need}")


def align_se3(est_xyz: np.ndarray, ref_xyz: np.ndarray) -> Alignment:
    """Umeyama (1991) rotation + translation without scale, least squares ``ref ~ R est + t`` (as evo ``-a``)."""
    _check_pair(est_xyz, ref_xyz, 3)
    mu_e, mu_r = est_xyz.mean(axis=0), ref_xyz.mean(axis=0)
    cov = (ref_xyz - mu_r).T @ (est_xyz - mu_e) / est_xyz.shape[0]
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(float).eps) < 2:
        raise EvalError(
            "degenerate SE(3) alignment: the matched positions are (nearly) a single point or a straight line; "
            "use 4-DOF alignment (--align 4dof) or a longer path"
        )
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    return Alignment(R, mu_r - R @ mu_e, "se3", est_xyz.shape[0])


def align_4dof(est_xyz: np.ndarray, ref_xyz: np.ndarray) -> Alignment:
    """Yaw + translation least squares (closed form): the right alignment for a gravity-aware estimate."""
    _check_pair(est_xyz, ref_xyz, 2)
    mu_e, mu_r = est_xyz.mean(axis=0), ref_xyz.mean(axis=0)
    e, r = est_xyz - mu_e, ref_xyz - mu_r
    s = np.sum(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0])
    c = np.sum(e[:, 0] * r[:, 0] + e[:, 1] * r[:, 1])
    if np.hypot(s, c) < 1e-12:
        raise EvalError("degenerate 4-DOF alignment: no horizontal motion")
    yaw = np.arctan2(s, c)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return Alignment(R, mu_r - R @ mu_e, "4dof", est_xyz.shape[0])


def align(est: Trajectory, ref: Trajectory, kind: str = "se3", first_s: float | None = None) -> Alignment:
    """Align matched trajectories (same length), optionally on the first ``first_s`` seconds only."""
    n = len(est)
    if first_s is not None:
        if not (np.isfinite(first_s) and first_s > 0):
            raise EvalError(f"align on the first N s: expected a finite duration > 0 s, got {first_s}")
        # a duration longer than the trajectory covers all of it (and beyond int64 nanoseconds cannot be converted)
        span_ns = int(est.t_ns[-1] - est.t_ns[0]) if n else 0
        first_ns = span_ns if first_s * 1e9 >= span_ns else int(first_s * 1e9)
        n = int(np.searchsorted(est.t_ns, est.t_ns[0] + first_ns, side="right")) if n else 0
    fn = {"se3": align_se3, "4dof": align_4dof}.get(kind)
    if fn is None:
        raise EvalError(f"unknown alignment {kind!r}; use se3 or 4dof")
    return fn(est.positions_xyz[:n], ref.positions_xyz[:n])


@dataclass(frozen=True)
class Association:
    est: Trajectory
    ref: Trajectory
    max_gap_s: float
    n_dropped: int = 0
    notes: list[str] = field(default_factory=list)


def associate(est: Trajectory, ref: Trajectory, max_gap_s: float = 1.0) -> Association:
    """Interpolate the reference at the estimate's stamps (linear positions, slerp orientations).

    Estimates outside the reference's time span, or inside a reference gap longer than ``max_gap_s``, are dropped
    (counted). Returns the matched pair and the largest reference gap that was bridged by interpolation.
    """
    if len(ref) < 2 or len(est) < 1:
        raise EvalError(f"cannot associate: reference has {len(ref)} poses, estimate {len(est)}")
    t_ref = ref.t_ns
    t = est.t_ns
    inside = (t >= t_ref[0]) & (t <= t_ref[-1])
    k = np.clip(np.searchsorted(t_ref, t, side="right"), 1, len(t_ref) - 1)
    gap = (t_ref[k] - t_ref[k - 1]) / 1e9
    ok = inside & (gap <= max_gap_s)
    if np.count_nonzero(ok) < 2:
        raise EvalError(
            f"no time overlap between estimate ({t[0] / 1e9:.3f}-{t[-1] / 1e9:.3f} s) and reference "
            f"({t_ref[0] / 1e9:.3f}-{t_ref[-1] / 1e9:.3f} s) within gaps of {max_gap_s} s"
        )
    t_ok, k_ok = t[ok], k[ok]
    w = ((t_ok - t_ref[k_ok - 1]) / (t_ref[k_ok] - t_ref[k_ok - 1]).astype(np.float64))[:, None]
    p = (1.0 - w) * ref.positions_xyz[k_ok - 1] + w * ref.positions_xyz[k_ok]
    q = None
    if ref.has_orientation:
        q = np.roll(Slerp(t_ref.astype(np.float64), ref.rotations)(t_ok.astype(np.float64)).as_quat(), 1, axis=1)
    ref_i = Trajectory(t_ok, p, q, ref.name)
    return Association(est.subset(ok), ref_i, float(np.max(gap[ok])), int(np.count_nonzero(~ok)))


def _stats(err: np.ndarray) -> dict[str, float]:
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mean": float(np.mean(err)),
        "median": float(np.median(err)),
        "max": float(np.max(err)),
        "std": float(np.std(err)),
    }


def ate(est_aligned: Trajectory, ref: Trajectory) -> dict[str, float]:
    """Absolute trajectory error of an already aligned, associated estimate (m)."""
    d = est_aligned.positions_xyz - ref.positions_xyz
    out = _stats(np.linalg.norm(d, axis=1))
    out["horizontal_rmse"] = float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1))))
    out["vertical_rmse"] = float(np.sqrt(np.mean(d[:, 2] ** 2)))
    return out


def position_errors(est_aligned: Trajectory, ref: Trajectory) -> np.ndarray:
    """Per-pose position error (m) of an aligned, associated estimate."""
    return np.linalg.norm(est_aligned.positions_xyz - ref.positions_xyz, axis=1)


def path_length(traj: Trajectory) -> float:
    """Travelled distance (m), sum of position increments."""
    return float(np.sum(np.linalg.norm(np.diff(traj.positions_xyz, axis=0), axis=1)))


def _pairs_by_path(positions: np.ndarray, delta_m: float) -> list[tuple[int, int]]:
    """Consecutive pairs each ``delta_m`` of path apart (evo's ``filter_pairs_by_path`` without all_pairs)."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    ids = [0]
    acc = 0.0
    for i, s in enumerate(steps, start=1):  # a loop over poses (thousands), not points
        acc += float(s)
        if acc >= delta_m:
            ids.append(i)
            acc = 0.0
    return list(zip(ids, ids[1:], strict=False))


def _pairs_by_time(t_ns: np.ndarray, delta_s: float) -> list[tuple[int, int]]:
    ids = [0]
    for i in range(1, len(t_ns)):
        if (t_ns[i] - t_ns[ids[-1]]) / 1e9 >= delta_s:
            ids.append(i)
    return list(zip(ids, ids[1:], strict=False))


def rpe(est: Trajectory, ref: Trajectory, delta: float, unit: str = "m") -> dict[str, float] | None:
    """Relative pose error over consecutive reference pairs ``delta`` apart (unit "m", "s" or "frames").

    Returns translation stats (m) and, with full poses on both sides, rotation stats (deg); ``trans_pct`` and
    ``rot_deg_per_m`` divide the mean errors by the reference distance of each pair. None when no pair fits.
    """
    if unit == "m":
        pairs = _pairs_by_path(ref.positions_xyz, delta)
    elif unit == "s":
        pairs = _pairs_by_time(ref.t_ns, delta)
    elif unit == "frames":
        d = int(delta)
        pairs = [(i, i + d) for i in range(0, len(ref) - d, d)]
    else:
        raise EvalError(f"unknown RPE unit {unit!r}")
    if not pairs:
        return None
    i, j = np.array(pairs).T
    full = est.has_orientation and ref.has_orientation
    dist = np.linalg.norm(ref.positions_xyz[j] - ref.positions_xyz[i], axis=1)
    if full:
        P, Q = est.poses(), ref.poses()
        Q_rel = np.linalg.inv(Q[i]) @ Q[j]
        P_rel = np.linalg.inv(P[i]) @ P[j]
        E = np.linalg.inv(Q_rel) @ P_rel
        t_err = np.linalg.norm(E[:, :3, 3], axis=1)
        cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        r_err = np.degrees(np.arccos(cos))
    else:
        d_est = est.positions_xyz[j] - est.positions_xyz[i]
        d_ref = ref.positions_xyz[j] - ref.positions_xyz[i]
        t_err = np.linalg.norm(d_est - d_ref, axis=1)
        r_err = None
    out = {f"trans_{k}": v for k, v in _stats(t_err).items()}
    out["pairs"] = len(pairs)
    moving = dist > 1e-6
    out["trans_pct"] = float(np.mean(t_err[moving] / dist[moving]) * 100.0) if np.any(moving) else None
    if r_err is not None:
        out.update({f"rot_{k}_deg": v for k, v in _stats(r_err).items()})
        out["rot_deg_per_m"] = float(np.mean(r_err[moving] / dist[moving])) if np.any(moving) else None
    return out


def kitti_drift(
    est: Trajectory, ref: Trajectory, lengths=(100, 200, 300, 400, 500, 600, 700, 800), step: int = 10
) -> dict[str, float] | None:
    """The KITTI odometry metric: mean relative translation error (%) and rotation error (deg/m) over sub-paths.

    As the KITTI devkit: start every ``step`` poses, end at the first pose whose reference path distance exceeds the
    start's by the length. With a position-only reference the translation error is measured in the aligned world
    frame and no rotation error is given. None when the path is shorter than the shortest length.
    """
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref.positions_xyz, axis=0), axis=1))])
    full = est.has_orientation and ref.has_orientation
    P, Q = (est.poses(), ref.poses()) if full else (None, None)
    t_errs, r_errs = [], []
    for L in lengths:
        starts = np.arange(0, len(ref), step)
        ends = np.searchsorted(dist, dist[starts] + L, side="right")  # devkit: first pose strictly beyond
        ok = ends < len(ref)
        i, j = starts[ok], ends[ok]
        if i.size == 0:
            continue
        if full:
            E = np.linalg.inv(np.linalg.inv(Q[i]) @ Q[j]) @ (np.linalg.inv(P[i]) @ P[j])
            t_errs.append(np.linalg.norm(E[:, :3, 3], axis=1) / L)
            cos = np.clip((np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
            r_errs.append(np.degrees(np.arccos(cos)) / L)
        else:
            d_est = est.positions_xyz[j] - est.positions_xyz[i]
            d_ref = ref.positions_xyz[j] - ref.positions_xyz[i]
            t_errs.append(np.linalg.norm(d_est - d_ref, axis=1) / L)
    if not t_errs:
        return None
    t_all = np.concatenate(t_errs)
    out = {"trans_pct": float(np.mean(t_all) * 100.0), "segments": int(t_all.size)}
    out["rot_deg_per_m"] = float(np.mean(np.concatenate(r_errs))) if r_errs else None
    return out
