"""The heading between the localizer's world frame and the autopilot's local frame (saa_guidance.frames)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from saa_guidance.frames import HeadingAlignment, HeadingAlignmentConfig

MS = 1_000_000


def _fly(al: HeadingAlignment, offset_deg: float, seconds: float = 3.0, yaw_rate: float = 0.3, nav_lag_ms: int = 0,
         mount_deg: float = 0.0, t0: int = 10_000 * MS, jump_at_s: float | None = None):
    """A body turning at ``yaw_rate``: the localizer's states at 50 Hz (arriving ``nav_lag_ms`` late), the
    autopilot's ATTITUDE at 20 Hz with its frame turned by ``offset_deg`` and its board by ``mount_deg``."""
    rng = np.random.default_rng(0)
    events = []
    for k in range(int(seconds * 50)):
        t = t0 + k * 20 * MS
        events.append((t + nav_lag_ms * MS, "nav", t, yaw_rate * (t - t0) / 1e9))
    for k in range(int(seconds * 20)):
        t = t0 + k * 50 * MS + 3 * MS
        jump = 20.0 if jump_at_s is not None and (t - t0) / 1e9 > jump_at_s else 0.0
        yaw_w = yaw_rate * (t - t0) / 1e9
        yaw_ap = yaw_w + math.radians(offset_deg + mount_deg + jump) + rng.normal(0, math.radians(0.3))
        events.append((t, "ap", t, math.atan2(math.sin(yaw_ap), math.cos(yaw_ap))))
    for _arrive, kind, t, yaw in sorted(events):
        (al.add_nav if kind == "nav" else al.add_autopilot)(t, yaw)
    return t0 + int(seconds * 1e9)


@pytest.mark.parametrize("offset_deg", [30.0, -100.0, 179.0])
def test_the_offset_is_measured_while_turning_and_with_the_localizer_late(offset_deg):
    al = HeadingAlignment()
    now = _fly(al, offset_deg, nav_lag_ms=200)  # the localizer's states come 200 ms after the ATTITUDE
    off, why = al.offset(now)
    assert why == "" and math.degrees(math.remainder(off - math.radians(offset_deg), 2 * math.pi)) == pytest.approx(
        0.0, abs=0.5)
    assert al.n_pairs >= 50
    # a setpoint along the world x axis goes to the autopilot turned by the offset; a hold's zero stays zero
    v = HeadingAlignment.rotate([2.0, 0.0, 0.5], off)
    np.testing.assert_allclose(v, [2 * math.cos(off), 2 * math.sin(off), 0.5])
    np.testing.assert_allclose(HeadingAlignment.rotate(v, -off), [2.0, 0.0, 0.5], atol=1e-12)


def test_a_board_mounted_turned_is_configured_not_measured():
    al = HeadingAlignment(HeadingAlignmentConfig(autopilot_yaw_in_body_deg=90.0))
    off, _ = al.offset(_fly(al, 30.0, mount_deg=90.0))
    assert math.degrees(off) == pytest.approx(30.0, abs=0.5)


def test_unusable_until_paired_when_stale_and_when_the_headings_disagree():
    al = HeadingAlignment()
    assert al.offset(0) == (None, "no autopilot ATTITUDE paired with a localizer state yet")
    al.add_autopilot(9_000 * MS, 0.5)  # an ATTITUDE 1 s before any localizer state waits, then cannot be paired
    assert al.offset(9_000 * MS)[0] is None
    now = _fly(al, 10.0, seconds=0.2)
    assert al.offset(now) == (None, "fewer than 5 autopilot ATTITUDE pairs in the last 2 s")
    now = _fly(al, 10.0, seconds=3.0, t0=now)
    assert al.offset(now)[0] is not None
    assert al.offset(now + 6_000 * MS) == (
        None, "no autopilot ATTITUDE paired with a localizer state for over 5 s")
    al = HeadingAlignment()
    now = _fly(al, 10.0, seconds=3.0, jump_at_s=2.0)  # a compass disturbance turns the autopilot's heading 20 deg
    assert al.offset(now) == (
        None, "autopilot and localizer headings disagree: their difference spreads by over 5 deg in 2 s")
    # NaN inputs are not pairs
    al = HeadingAlignment()
    al.add_nav(1, float("nan"))
    al.add_autopilot(2, float("nan"))
    assert al.n_pairs == 0 and al.offset(3)[0] is None


def test_mode_none_rotates_nothing():
    al = HeadingAlignment(HeadingAlignmentConfig(mode="none"))
    assert al.offset(123) == (0.0, "") and not al.enabled
