"""GNSS truth: exact WGS-84 to ENU, dropouts, outliers and the noise floor."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from eval.trajectory import EvalError
from eval.truth import gnss_truth
from hw.records import GnssFix, GnssStatus

ORIGIN = (48.9825, 8.3904, 112.0)


def _fixes(p_enu: np.ndarray, t_ns: np.ndarray, status=None) -> list[GnssFix]:
    lat, lon, alt = pymap3d.enu2geodetic(p_enu[:, 0], p_enu[:, 1], p_enu[:, 2], *ORIGIN)
    st = status if status is not None else [GnssStatus.FIX] * len(t_ns)
    return [GnssFix(int(t), float(a), float(b), float(c), status=s) for t, a, b, c, s in zip(t_ns, lat, lon, alt, st, strict=True)]


def _path(n=600, rate_hz=5.0):
    t_ns = (np.arange(n) * (1e9 / rate_hz)).astype(np.int64) + 5_000_000_000
    s = np.arange(n) / rate_hz
    # 1.2 km out along a curve: far enough that a flat-earth shortcut would be visibly wrong.
    p = np.stack([10.0 * s, 300 * np.sin(s / 40.0), 5 + 0.1 * s], axis=1)
    return t_ns, p


def test_enu_is_exact_over_a_kilometre():
    t_ns, p = _path()
    g = gnss_truth(_fixes(p, t_ns), origin_lla=ORIGIN)
    assert np.max(np.abs(g.trajectory.positions_xyz - p)) < 1e-6
    assert g.n_outliers == 0 and g.dropouts == [] and g.n_no_fix == 0
    assert g.noise_floor_m is not None and g.noise_floor_m < 0.01  # noise-free input


def test_origin_defaults_to_first_fix():
    t_ns, p = _path(50)
    g = gnss_truth(_fixes(p, t_ns))
    assert np.allclose(g.trajectory.positions_xyz[0], 0.0, atol=1e-6)


def test_noise_floor_estimates_the_gnss_noise():
    t_ns, p = _path(1500)
    rng = np.random.default_rng(3)
    sigma = 0.8  # per axis
    g = gnss_truth(_fixes(p + sigma * rng.standard_normal(p.shape), t_ns), origin_lla=ORIGIN)
    assert g.noise_floor_m == pytest.approx(sigma * np.sqrt(3), rel=0.15)


def test_outliers_and_dropouts_are_flagged_not_used():
    t_ns, p = _path(500)
    rng = np.random.default_rng(4)
    noisy = p + 0.3 * rng.standard_normal(p.shape)
    noisy[[100, 300]] += np.array([[25.0, 0, 0], [0, -40.0, 10.0]])
    keep = np.r_[0:200, 220:500]  # a 4 s dropout
    status = [GnssStatus.FIX] * len(keep)
    status[5] = GnssStatus.NO_FIX
    g = gnss_truth(_fixes(noisy[keep], t_ns[keep], status), origin_lla=ORIGIN)
    assert g.n_outliers == 2 and g.n_no_fix == 1
    assert len(g.dropouts) == 1 and g.dropouts[0][1] == pytest.approx(4.2, abs=1e-6)
    assert np.max(np.linalg.norm(g.trajectory.positions_xyz - p[keep][np.r_[0:5, 6:len(keep)]][
        np.isin(t_ns[keep][np.r_[0:5, 6:len(keep)]], g.trajectory.t_ns)], axis=1)) < 3.0


def test_too_few_fixes():
    t_ns, p = _path(2)
    with pytest.raises(EvalError, match="too few GNSS fixes for a truth trajectory: 2 valid of 2"):
        gnss_truth(_fixes(p, t_ns))


def test_an_impossible_or_outlying_first_fix_is_not_the_origin():
    # Review: a first fix 1e9 m up (a corrupt value) became the origin, and every truth position was relative to it.
    t_ns, p = _path(200)
    bad = p.copy()
    bad[0, 2] = 1e9
    fixes = _fixes(bad, t_ns)
    g = gnss_truth(fixes)
    assert g.n_implausible == 1 and g.n_outliers == 0
    assert g.trajectory.t_ns[0] == t_ns[1]
    assert np.max(np.abs(g.trajectory.positions_xyz - (p[1:] - p[1]))) < 1e-3  # ENU around fix 1: near p - p[1]
    # a first fix 30 m off (possible, but an outlier): flagged, and the origin is the next fix
    bad = p.copy()
    bad[0] += np.array([30.0, 0.0, 0.0])
    g = gnss_truth(_fixes(bad, t_ns))
    assert g.n_outliers == 1 and g.n_implausible == 0
    assert np.allclose(g.trajectory.positions_xyz[0], 0.0, atol=1e-6)
    assert np.max(np.abs(g.trajectory.positions_xyz - (p[1:] - p[1]))) < 1e-3
    # impossible heights are counted, not used; too few left is one clear error
    fixes = _fixes(p[:4], t_ns[:4])
    fixes[1] = GnssFix(fixes[1].t_ns, fixes[1].lat_deg, fixes[1].lon_deg, 25000.0)
    fixes[2] = GnssFix(fixes[2].t_ns, fixes[2].lat_deg, fixes[2].lon_deg, -5000.0)
    with pytest.raises(EvalError, match=r"2 valid of 4 \(2 with impossible positions\)"):
        gnss_truth(fixes)
