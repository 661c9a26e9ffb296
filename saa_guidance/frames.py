"""The heading between the localizer's world frame and the autopilot's local frame, for the setpoints sent to it.

The localizer's ``world`` frame is gravity-aligned with the body's heading at initialisation as its x axis (nothing
in it observes absolute yaw: GNSS never enters). The autopilot takes ``SET_POSITION_TARGET_LOCAL_NED`` velocities in
its own local frame, whose heading comes from its compass and GNSS. A setpoint computed in the world frame and sent
unrotated flies in a direction turned by the difference between the two headings: an avoidance to the left can go
towards the intruder. :class:`HeadingAlignment` measures that difference from the two estimates of the same body's
yaw, the localizer's states and the autopilot's ``ATTITUDE``, and rotates what is sent.

    offset = yaw_autopilot_enu - autopilot_yaw_in_body - yaw_world        (wrapped to (-pi, pi])
    v_autopilot_enu = Rz(offset) v_world

Each ``ATTITUDE`` is paired with the localizer's yaw at its time (interpolated between the two nearest states;
none within ``pair_tolerance_s``: not paired), once the localizer's states have reached that time. The offset is the circular mean of the pairs of the last ``window_s``.
It is unusable (the supervisor then holds, as for a stale estimate) when no pair is younger than ``max_age_s``,
when fewer than ``min_pairs`` are in the window, or when they spread by more than ``max_spread_deg`` (a compass
disturbance or a localizer heading jump: either way the direction of a setpoint is not known).

Pure: times are the caller's ``t_ns`` (one clock for both inputs), no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Literal

import numpy as np
from pydantic import Field

from hw.config_base import StrictConfig

__all__ = ["HeadingAlignment", "HeadingAlignmentConfig"]


class HeadingAlignmentConfig(StrictConfig):
    """How the setpoints' frame is matched to the autopilot's (``live.alignment``)."""

    mode: Literal["autopilot_attitude", "none"] = Field(
        "autopilot_attitude",
        description="autopilot_attitude: measure the heading between the localizer's world frame and the autopilot's "
        "local frame from its ATTITUDE yaw and rotate every setpoint (and the mission's waypoints, given in the "
        "autopilot's ENU) by it; none: the two frames share their heading (an autopilot fed the localizer's own "
        "odometry as its heading source), nothing is rotated",
    )
    autopilot_yaw_in_body_deg: float = Field(
        0.0, ge=-180.0, le=180.0,
        description="heading of the autopilot's forward axis in the body frame (the IMU's FLU axes), deg, "
        "counter-clockwise: 0 when the flight controller and the VN200 point the same way",
    )
    window_s: float = Field(2.0, gt=0.0, description="pairs averaged into the offset, s")
    max_age_s: float = Field(
        5.0, gt=0.0,
        description="no pair younger than this: offset unusable, s. The offset itself drifts only as slowly as the "
        "localizer's heading, so a short telemetry gap keeps it; a lost link is the supervisor's heartbeat timeout "
        "(2 s), which comes first",
    )
    min_pairs: int = Field(5, ge=1, description="pairs needed in the window")
    max_spread_deg: float = Field(5.0, gt=0.0, description="circular spread of the window's pairs above this: unusable")
    pair_tolerance_s: float = Field(0.05, gt=0.0, description="an ATTITUDE farther than this from a state: not paired")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class HeadingAlignment:
    """The heading offset from the world frame to the autopilot's local ENU frame; see the module docstring."""

    def __init__(self, cfg: HeadingAlignmentConfig | None = None) -> None:
        self.cfg = cfg or HeadingAlignmentConfig()
        self._nav: deque[tuple[int, float]] = deque()  # (t_ns, world yaw rad), a little over window_s
        self._pairs: deque[tuple[int, float]] = deque()  # (t_ns, offset sample rad)
        self._att: deque[tuple[int, float]] = deque()  # ATTITUDE (t_ns, ENU yaw rad) newer than the last state
        self.n_pairs = 0
        self.n_unpaired = 0
        self._memo: tuple | None = None  # ((t_ns, n_pairs, pairs kept), offset())

    @property
    def enabled(self) -> bool:
        return self.cfg.mode == "autopilot_attitude"

    def add_nav(self, t_ns: int, yaw_world_rad: float) -> None:
        """One localizer state's yaw in the world frame (call in time order)."""
        if not math.isfinite(yaw_world_rad):
            return
        t_ns = int(t_ns)
        if self._nav and t_ns <= self._nav[-1][0]:
            return  # a state older than the last: its attitude pairs were made already
        self._nav.append((t_ns, float(yaw_world_rad)))
        keep_ns = int((self.cfg.max_age_s + self.cfg.pair_tolerance_s + 1.0) * 1e9)
        while self._nav and self._nav[0][0] < t_ns - keep_ns:
            self._nav.popleft()
        self._pair()

    def _world_yaw_at(self, t_ns: int) -> float | None:
        tol = int(self.cfg.pair_tolerance_s * 1e9)
        before = after = None
        for t, y in reversed(self._nav):
            if t <= t_ns:
                before = (t, y)
                break
            after = (t, y)
        if before is not None and after is not None and after[0] - before[0] <= 2 * tol:
            f = (t_ns - before[0]) / (after[0] - before[0])
            return before[1] + f * _wrap(after[1] - before[1])
        near = min((p for p in (before, after) if p is not None), key=lambda p: abs(p[0] - t_ns), default=None)
        return near[1] if near is not None and abs(near[0] - t_ns) <= tol else None

    def add_autopilot(self, t_ns: int, yaw_enu_rad: float) -> None:
        """The autopilot's yaw of its forward axis in its local ENU frame (ATTITUDE, converted), at ``t_ns``. It is
        paired once the localizer's states reach its time (they come later, from the localizer's worker)."""
        if not math.isfinite(yaw_enu_rad):
            return
        self._att.append((int(t_ns), float(yaw_enu_rad)))
        self._pair()

    def _pair(self) -> None:
        c = self.cfg
        newest = self._nav[-1][0] if self._nav else None
        while self._att:
            t, yaw = self._att[0]
            if newest is None or t > newest:
                # waits for the localizer; one it can no longer reach within max_age_s is dropped
                if newest is not None and self._att[-1][0] - t > c.max_age_s * 1e9:
                    self._att.popleft()
                    self.n_unpaired += 1
                    continue
                break
            self._att.popleft()
            yw = self._world_yaw_at(t)
            if yw is None:
                self.n_unpaired += 1
                continue
            self._pairs.append((t, _wrap(yaw - math.radians(c.autopilot_yaw_in_body_deg) - yw)))
            self.n_pairs += 1
        while self._pairs and self._pairs[0][0] < self._pairs[-1][0] - int(c.window_s * 1e9):
            self._pairs.popleft()

    def offset(self, t_ns: int) -> tuple[float | None, str]:
        """(offset rad, "") or (None, why it is unusable) at ``t_ns``; (0, "") when the mode is ``none``. Asked
        again at the same time with no new pair, the answer is the one already computed (the live loop asks for
        its health, its events, the mission and the setpoint in one tick)."""
        if not self.enabled:
            return 0.0, ""
        t_ns = int(t_ns)
        key = (t_ns, self.n_pairs, len(self._pairs))
        if self._memo is not None and self._memo[0] == key:
            return self._memo[1]
        out = self._offset(t_ns)
        self._memo = (key, out)
        return out

    def _offset(self, t_ns: int) -> tuple[float | None, str]:
        c = self.cfg
        recent = [o for t, o in self._pairs if t >= t_ns - int(c.window_s * 1e9)]
        # (the reasons carry no running numbers: the supervisor logs every change of its reason)
        if not self._pairs or t_ns - self._pairs[-1][0] > c.max_age_s * 1e9:
            return None, ("no autopilot ATTITUDE paired with a localizer state yet" if not self._pairs else
                          f"no autopilot ATTITUDE paired with a localizer state for over {c.max_age_s:g} s")
        if len(recent) < c.min_pairs:
            return None, f"fewer than {c.min_pairs} autopilot ATTITUDE pairs in the last {c.window_s:g} s"
        s, co = float(np.mean(np.sin(recent))), float(np.mean(np.cos(recent)))
        r = math.hypot(s, co)
        spread = math.degrees(math.sqrt(max(-2.0 * math.log(max(r, 1e-12)), 0.0)))  # circular standard deviation
        if spread > c.max_spread_deg:
            return None, (f"autopilot and localizer headings disagree: their difference spreads by over "
                          f"{c.max_spread_deg:g} deg in {c.window_s:g} s")
        return math.atan2(s, co), ""

    @staticmethod
    def rotate(v_mps, offset_rad: float) -> np.ndarray:
        """``v`` (3,) rotated by ``offset_rad`` about the vertical (world -> autopilot ENU for a positive offset)."""
        v = np.asarray(v_mps, dtype=np.float64)
        c, s = math.cos(offset_rad), math.sin(offset_rad)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
