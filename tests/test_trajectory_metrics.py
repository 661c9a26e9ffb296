"""Trajectory metrics: invariants, and agreement with evo's APE/RPE on the TUM files we write."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eval.trajectory import (
    EvalError,
    Trajectory,
    align,
    align_4dof,
    align_se3,
    associate,
    ate,
    kitti_drift,
    path_length,
    rpe,
)
from eval.tum import read_tum, write_tum


def _truth(n=600, seed=0) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 100_000_000 + 1_000_000_000
    s = np.arange(n) * 0.1
    p = np.stack([20 * np.sin(0.05 * s), 15 * np.sin(0.08 * s + 0.3), 10 + 2 * np.sin(0.1 * s)], axis=1)
    yaw = 0.3 * s + 0.01 * rng.standard_normal(n).cumsum()
    R = Rotation.from_euler("zyx", np.stack([yaw, 0.05 * np.sin(s), 0.03 * np.cos(s)], axis=1))
    return Trajectory(t, p, np.roll(R.as_quat(), 1, axis=1), "truth")


def _estimate(ref: Trajectory, seed=1, yaw=0.4, shift=(3.0, -2.0, 0.5), drift=0.002) -> Trajectory:
    rng = np.random.default_rng(seed)
    n = len(ref)
    p = ref.positions_xyz + 0.05 * rng.standard_normal((n, 3)) + drift * np.arange(n)[:, None]
    R_err = Rotation.from_rotvec(0.002 * rng.standard_normal((n, 3)).cumsum(axis=0))
    R = R_err * ref.rotations
    est = Trajectory(ref.t_ns, p, np.roll(R.as_quat(), 1, axis=1), "est")
    Rz = Rotation.from_euler("z", yaw).as_matrix()
    return est.transformed(Rz, np.array(shift))


def test_identical_trajectories_have_zero_error():
    ref = _truth()
    al = align_se3(ref.positions_xyz, ref.positions_xyz)
    assert np.allclose(al.R, np.eye(3), atol=1e-9) and np.allclose(al.t, 0, atol=1e-9)
    assert ate(ref, ref)["rmse"] == pytest.approx(0.0, abs=1e-12)
    r = rpe(ref, ref, 10.0, "m")
    assert r["trans_max"] == pytest.approx(0.0, abs=1e-9) and r["rot_max_deg"] == pytest.approx(0.0, abs=1e-6)


def test_rigidly_moved_trajectory_aligns_back_exactly():
    ref = _truth()
    Rz = Rotation.from_euler("z", 1.1).as_matrix()
    moved = ref.transformed(Rz, np.array([5.0, 7.0, -1.0]))
    for fn in (align_se3, align_4dof):
        al = fn(moved.positions_xyz, ref.positions_xyz)
        back = moved.transformed(al.R, al.t)
        assert ate(back, ref)["max"] < 1e-9


def test_4dof_keeps_gravity_direction():
    ref = _truth()
    tilt = Rotation.from_euler("x", 0.2).as_matrix()
    tilted = ref.transformed(tilt, np.zeros(3))
    al = align_4dof(tilted.positions_xyz, ref.positions_xyz)
    assert np.allclose(al.R[2], [0, 0, 1])  # yaw only: never rotates z
    assert ate(tilted.transformed(al.R, al.t), ref)["rmse"] > 0.1


def test_too_short_to_align_is_a_clear_error():
    ref = _truth(n=2)
    with pytest.raises(EvalError, match="too short to align: 2 matched poses"):
        align_se3(ref.positions_xyz, ref.positions_xyz)


def test_align_on_the_first_seconds_checks_the_duration():
    ref = _truth()
    est = _estimate(ref)
    whole = align(est, ref, "se3")
    assert align(est, ref, "se3", 10.0).n_used == 101  # t0 .. t0 + 10 s inclusive, at 10 Hz
    # before: OverflowError (1e308 s, inf do not fit in int64 nanoseconds); longer than the path means all of it
    for first_s in (60.0, 1e12, 1e308):
        al = align(est, ref, "se3", first_s)
        assert al.n_used == len(est) and np.array_equal(al.R, whole.R)
    for bad in (float("inf"), float("nan"), 0.0, -1.0):
        with pytest.raises(EvalError, match="expected a finite duration > 0 s"):
            align(est, ref, "se3", bad)


def test_association_interpolates_and_reports_gaps():
    ref = _truth()
    keep = np.r_[0:200, 230:600]  # a 3.1 s gap in the reference
    gappy = ref.subset(keep)
    est = ref.subset(np.arange(0, 600, 3))
    a = associate(est, gappy, max_gap_s=1.0)
    assert a.n_dropped > 0 and a.max_gap_s == pytest.approx(0.1)
    assert np.allclose(a.ref.positions_xyz, a.est.positions_xyz, atol=1e-9)
    b = associate(est, gappy, max_gap_s=5.0)
    assert b.max_gap_s == pytest.approx(3.1)


def test_kitti_drift_of_scaled_path():
    # On a straight path a 1 % scale error gives 1 % KITTI translation drift and no rotation drift.
    n = 3000
    t = np.arange(n) * 100_000_000
    p = np.stack([np.arange(n) * 0.5, np.zeros(n), np.zeros(n)], axis=1)
    ref = Trajectory(t, p, np.tile([1.0, 0, 0, 0], (n, 1)))
    est = Trajectory(ref.t_ns, ref.positions_xyz * 1.01, ref.orientations_quat_wxyz)
    d = kitti_drift(est, ref, lengths=(100, 200))
    assert d["trans_pct"] == pytest.approx(1.0, rel=0.02)
    assert d["rot_deg_per_m"] == pytest.approx(0.0, abs=1e-9)
    assert kitti_drift(est.subset(np.arange(10)), ref.subset(np.arange(10))) is None


def test_tum_round_trip_is_exact(tmp_path):
    est = _estimate(_truth())
    write_tum(tmp_path / "e.tum", est)
    back = read_tum(tmp_path / "e.tum")
    assert np.array_equal(back.t_ns, est.t_ns)
    assert np.array_equal(back.positions_xyz, est.positions_xyz)
    assert np.allclose(back.orientations_quat_wxyz, est.orientations_quat_wxyz, atol=1e-15)


def test_bad_tum_file_names_the_line(tmp_path):
    f = tmp_path / "bad.tum"
    f.write_text("# c\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0\n")
    with pytest.raises(Exception, match=r"bad.tum:3: expected 8 columns"):
        read_tum(f)


def test_tum_stamps_in_exponent_form_or_negative_are_read_exactly(tmp_path):
    # before: NumPy's savetxt stamps ('1.403636580013555527e+09') were refused ("invalid literal for int() with base
    # 10: '403636580013555527e+09'"), '-1.5' was read as -0.5 s, and -0.5 s was written as '-1.500000000'
    from hw.errors import ReaderError

    f = tmp_path / "np.tum"
    np.savetxt(f, [[1403636580.013555527, 1, 2, 3, 0, 0, 0, 1], [1403636580.113555527, 1, 2, 3, 0, 0, 0, 1]])
    assert f.read_text().split()[::8] == ["1.403636580013555527e+09", "1.403636580113555431e+09"]
    assert read_tum(f).t_ns.tolist() == [1403636580013555527, 1403636580113555431]
    f.write_text("-1.5 0 0 0 0 0 0 1\n-0.000000001 0 0 0 0 0 0 1\n+2 0 0 0 0 0 0 1\n")
    assert read_tum(f).t_ns.tolist() == [-1_500_000_000, -1, 2_000_000_000]
    est = Trajectory(np.array([-1_500_000_000, -500_000_000, -1, 0, 7]), np.zeros((5, 3)), np.tile([1.0, 0, 0, 0], (5, 1)))
    write_tum(tmp_path / "n.tum", est)
    assert (tmp_path / "n.tum").read_text().split()[::8] == ["-1.500000000", "-0.500000000", "-0.000000001",
                                                            "0.000000000", "0.000000007"]
    assert np.array_equal(read_tum(tmp_path / "n.tum").t_ns, est.t_ns)
    # before: a decimal.Overflow traceback for 1e999999 (beyond Decimal's exponent limit once times 1e9)
    for bad, why in (("1e400", "is out of the int64 nanosecond range"), ("1e999999", "is out of the int64 nanosecond "
                     "range"), ("-1e999999", "is out of the int64 nanosecond range"), ("nan", "is not finite"),
                     ("1,5", "is not a number")):
        f.write_text(f"{bad} 0 0 0 0 0 0 1\n")
        with pytest.raises(ReaderError, match=f"np.tum:1: timestamp '{bad}' {why}$"):
            read_tum(f)


def test_binary_tum_file_is_one_error_naming_the_byte(tmp_path):
    # before: a UnicodeDecodeError traceback from eval-traj --estimate on a file that is not text
    from hw.errors import ReaderError

    f = tmp_path / "png.tum"
    f.write_bytes(b"0.0 0 0 0 0 0 0 1\n\x89PNG\r\n\x1a\n" + bytes(32))
    with pytest.raises(ReaderError, match=r"png.tum:2: not a TUM text file \(byte 18 is not UTF-8\)$"):
        read_tum(f)


def test_metrics_agree_with_evo(tmp_path):
    evo_main = pytest.importorskip("evo.main_ape")
    from evo.core import metrics, sync
    from evo.main_rpe import rpe as evo_rpe
    from evo.tools import file_interface

    ref = _truth(n=1200)
    est = _estimate(ref)
    write_tum(tmp_path / "ref.tum", ref)
    write_tum(tmp_path / "est.tum", est)

    def load():  # evo's metrics may change the trajectories in place: read fresh copies for each call
        r = file_interface.read_tum_trajectory_file(str(tmp_path / "ref.tum"))
        e = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
        return sync.associate_trajectories(r, e)

    ref_e, est_e = load()

    # APE with SE(3) alignment (evo_ape tum ref est -a).
    res = evo_main.ape(ref_e, est_e, metrics.PoseRelation.translation_part, align=True, correct_scale=False)
    a = associate(read_tum(tmp_path / "est.tum"), read_tum(tmp_path / "ref.tum"))
    al = align(a.est, a.ref, "se3")
    ours = ate(a.est.transformed(al.R, al.t), a.ref)
    for key in ("rmse", "mean", "median", "max"):
        assert ours[key] == pytest.approx(res.stats[key], rel=1e-6)

    # RPE over 10 m of reference path, translation and rotation parts (pairs chosen on the reference).
    for rel, ours_key in ((metrics.PoseRelation.translation_part, "trans"), (metrics.PoseRelation.rotation_angle_deg, "rot")):
        r = evo_rpe(*load(), rel, delta=10.0, delta_unit=metrics.Unit.meters, all_pairs=False,
                    pairs_from_reference=True)
        mine = rpe(a.est, a.ref, 10.0, "m")
        suffix = "_deg" if ours_key == "rot" else ""
        for key in ("rmse", "mean", "max"):
            assert mine[f"{ours_key}_{key}{suffix}"] == pytest.approx(r.stats[key], rel=1e-6)


def test_path_length_of_a_square():
    t = np.arange(5) * 1_000_000_000
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]], float)
    assert path_length(Trajectory(t, p)) == pytest.approx(4.0)
