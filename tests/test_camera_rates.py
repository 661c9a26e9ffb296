"""Camera confirmation rates (eval.camera_rates, ``saa bench camera``): a strong drone on a plain image is always
confirmed and a plain image never is, the drawn silhouette has the Phantom 4's projected size, the scaled and
trimmed cameras project where they should, the rates agree with the buffered confirmer's, bad input, and the real
LIDAR-camera pair's image."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from conftest import data_file

from eval.camera_rates import (
    PHANTOM4_EXTENT_M,
    CameraRatesError,
    confirm_rates,
    draw_drone,
    scale_camera,
    trim_dead_border,
)
from hw.records import CameraFrame
from saa_perception.camera_confirm import CameraConfirmer, confirm_in_image
from saa_perception.detection_model import DEFAULT_TARGETS, DetectionModel
from saa_perception.fusion import CameraIntrinsics
from saa_perception.types import Detection

W, H, F = 640, 480, 500.0
INTR = CameraIntrinsics(K=[[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]], dist=np.zeros(5), width_px=W,
                        height_px=H)
# World FLU-like (z up), the camera at the origin looking along world +x: cam z = x, cam x = -y, cam y = -z.
T_WC = np.eye(4)
T_WC[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
BLACK, FAINT = ("black", (20, 20, 20)), ("faint", (160, 160, 160))
PAIR = "camera_lidar/lidar2camera_manual_calib"


def _grey(level=150, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.clip(level + rng.normal(0, 3.0, (H, W, 3)), 0, 255).astype(np.uint8)  # sensor noise


def _yaw(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _run(img, **kw):
    args = dict(ranges_m=(4.0, 10.0), dts_s=(0.0, 0.017), trials=12, seed=3, colours=(BLACK, FAINT))
    args.update(kw)
    return confirm_rates(img, INTR, T_WC, **args)


def _check_counts(res, trials):
    for c in res["cells"]:
        assert c["placed"] == trials
        for t in (c["false"], *c["true"].values()):
            assert t["judged"] + sum(t["not_judged"].values()) == trials
            assert 0 <= t["confirmed"] <= t["judged"]
            assert 0.0 <= t["rate"] <= 1.0 and t["ci95"][0] <= t["rate"] <= t["ci95"][1]
            assert sum(s["judged"] for s in t["by_side"].values()) == t["judged"]


# ---------------------------------------------------------------------- plain images, known answers
def test_strong_drone_on_a_plain_image_is_always_confirmed_and_a_plain_image_never():
    res = _run(_grey(), detection_noise=False)
    _check_counts(res, 12)
    for c in res["cells"]:
        assert c["false"]["rate"] == 0.0  # nothing in the box: never confirmed
        assert c["true"]["black"]["rate"] == 1.0  # a black Phantom on grey 150, the box around it: always
        assert c["true"]["faint"]["rate"] == 0.0  # 10 grey levels above the background: below the contrast test
    # With the LIDAR's position noise the box is sometimes off the drone, by its covariance's tails only.
    noisy = _run(_grey())
    _check_counts(noisy, 12)
    assert all(t["false"]["rate"] == 0.0 for t in noisy["totals"])
    assert all(t["true"]["black"]["rate"] >= 0.9 for t in noisy["totals"])
    # Same seed, same counts (no timer: times are NaN).
    assert json.dumps(noisy) == json.dumps(_run(_grey()))


def test_drawn_silhouette_has_the_phantom4_projected_size():
    img = np.full((H, W, 3), 200, np.uint8)
    depth = 5.0
    sizes = {}
    for yaw in (0.0, 45.0):
        out = draw_drone(img, T_WC, INTR, (depth, 0.0, 0.0), _yaw(yaw), noise_sigma=0.0, blur_px=0.0)
        cover = (200.0 - out[..., 0]) / (200.0 - 40.0)  # the drone's coverage of each pixel
        v, u = np.nonzero(cover > 0.5)
        sizes[yaw] = (u.max() - u.min() + 1, v.max() - v.min() + 1, cover.sum() * (depth / F) ** 2)
    # Height: the 0.196 m stack. Width seen along the body x axis: motors at +-0.124 m + 0.014 m radius = 0.276 m;
    # along the diagonal: the 0.35 m span + 0.028 m.
    assert abs(sizes[0.0][1] - F * 0.196 / depth) <= 1.5
    assert abs(sizes[0.0][0] - F * 0.276 / depth) <= 1.5
    assert abs(sizes[45.0][0] - F * 0.378 / depth) <= 1.5
    # Area side-on: about the fill of the detection model's Phantom 4 slabs (0.027 m^2).
    slabs = sum(s.height_m * s.width_m * s.fill for s in DEFAULT_TARGETS["phantom4"].slabs)
    assert 0.7 * slabs < sizes[0.0][2] < 1.3 * slabs
    # Behind the camera: nothing drawn; the input image is not modified.
    np.testing.assert_array_equal(draw_drone(img, T_WC, INTR, (-depth, 0.0, 0.0)), img)
    assert (img == 200).all()


def test_rates_agree_with_the_buffered_confirmer_frame_after_the_scan():
    """A frame 17 ms after the scan in :class:`CameraConfirmer` is what ``confirm_rates`` judges with dt 0.017 s."""
    p = np.array([8.0, 0.4, 0.2])
    img = draw_drone(_grey(), T_WC, INTR, p, _yaw(20.0), bgr=BLACK[1])
    cov = DetectionModel().position_cov(p, np.array([5]), DEFAULT_TARGETS["phantom4"])[0]
    det = Detection(1_000_000_000, p, cov, extent_m=np.array(PHANTOM4_EXTENT_M), n_points=5)
    conf = CameraConfirmer(INTR, np.eye(4))
    conf.add_frame(CameraFrame(det.t_ns + 17_000_000, img), T_WC)
    _, res = conf.confirm(det)
    direct = confirm_in_image(det, img, T_WC, INTR, 0.017)
    assert res.confirmed and direct.confirmed
    assert res.dt_s == pytest.approx(0.017) and res.box == direct.box and res.blob_box == direct.blob_box


def test_scaled_and_trimmed_cameras_project_where_they_should():
    p_cam = np.array([[0.7, -0.3, 4.0]])
    import cv2

    uv = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), INTR.K, INTR.dist)[0].reshape(2)
    small, intr_s = scale_camera(_grey(), INTR, 0.5)
    assert small.shape == (240, 320, 3) and intr_s.size_wh == (320, 240)
    uv_s = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), intr_s.K, intr_s.dist)[0].reshape(2)
    np.testing.assert_allclose(uv_s, (uv + 0.5) * 0.5 - 0.5, atol=1e-9)  # pixel centres of the halved grid
    with pytest.raises(CameraRatesError, match=r"scale must be in \(0, 1\], got 0"):
        scale_camera(_grey(), INTR, 0.0)
    # A black last row and first column go; the principal point moves with the first column.
    img = _grey()
    img[-1], img[:, 0] = 5, 3
    out, intr_t, cut = trim_dead_border(img, INTR)
    assert cut == {"top": 0, "bottom": 1, "left": 1, "right": 0} and out.shape == (H - 1, W - 1, 3)
    assert intr_t.K[0, 2] == INTR.K[0, 2] - 1 and intr_t.K[1, 2] == INTR.K[1, 2]
    np.testing.assert_array_equal(out, img[:-1, 1:])
    # A dark image is not a dead border: nothing goes.
    assert trim_dead_border(_grey(10), INTR)[2] == {"top": 0, "bottom": 0, "left": 0, "right": 0}


def test_bad_input_raises_clear_errors():
    img = _grey()
    with pytest.raises(CameraRatesError, match="trials must be a positive integer, got 0"):
        confirm_rates(img, INTR, T_WC, trials=0)
    with pytest.raises(CameraRatesError, match=r"ranges_m must be finite and beyond min_depth_m 0.5 m, got \[-1\]"):
        confirm_rates(img, INTR, T_WC, ranges_m=[-1])
    with pytest.raises(CameraRatesError, match=r"dts_s must be finite and within max_time_offset_s 0.1 s"):
        confirm_rates(img, INTR, T_WC, dts_s=[0.5])
    with pytest.raises(CameraRatesError, match="extent_m must be 3 positive sizes"):
        confirm_rates(img, INTR, T_WC, extent_m=(0.35, 0.2))
    with pytest.raises(CameraRatesError, match=r"colour names must differ, got \['a', 'a'\]"):
        confirm_rates(img, INTR, T_WC, colours=(("a", (0, 0, 0)), ("a", (9, 9, 9))))
    with pytest.raises(CameraRatesError, match="1.5 m box grown for dt 0 s almost never fits in the 640x480 image"):
        confirm_rates(img, INTR, T_WC, ranges_m=[1.5], dts_s=[0.0], trials=1, extent_m=(3.0, 3.0, 3.0))
    with pytest.raises(Exception, match="image is 320x240 px but the camera model is 640x480 px"):
        confirm_rates(img[::2, ::2], INTR, T_WC)


# ---------------------------------------------------------------------- the command
def _saa(monkeypatch, capsys, *args):
    from eval.cli import main

    monkeypatch.setattr(sys, "argv", ["saa", *map(str, args)])
    with pytest.raises(SystemExit) as exc:
        main()
    out = capsys.readouterr()
    return (0 if exc.value.code is None else int(exc.value.code)), out.out, out.err


def test_bench_camera_without_the_data_is_one_error_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SAA_SHARED_DATA", str(tmp_path))
    code, _, err = _saa(monkeypatch, capsys, "bench", "camera", "--trials", "2")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 1 and lines == [f"saa: error: bench camera: the real LIDAR-camera pair {tmp_path / PAIR} is not "
                                   f"there (set SAA_SHARED_DATA to the shared data folder)"]
    code, _, err = _saa(monkeypatch, capsys, "bench", "camera", "--colour", "red=0,0,300")
    assert code == 1 and "saa: error: --colour: expected NAME=B,G,R with values 0-255" in err


# ---------------------------------------------------------------------- the real pair
def _real(shared_data):
    from hw.camera_files import read_extrinsic_json, read_image, read_intrinsics

    img = read_image(data_file(shared_data, f"{PAIR}/0.png"))
    intr = read_intrinsics(data_file(shared_data, f"{PAIR}/center_camera-intrinsic.json"), (img.shape[1], img.shape[0]))
    T = read_extrinsic_json(data_file(shared_data, f"{PAIR}/top_center_lidar-to-center_camera-extrinsic.json"))
    return img, intr, np.linalg.inv(T)


def test_real_image_rates(shared_data):
    img, intr, T_wc = _real(shared_data)
    img, intr, cut = trim_dead_border(img, intr)
    assert cut == {"top": 0, "bottom": 1, "left": 0, "right": 1}  # 0.png's black last row and column
    res = confirm_rates(img, intr, T_wc, ranges_m=(6.0, 12.0), dts_s=(0.0,), trials=30, seed=0)
    _check_counts(res, 30)
    tot = res["totals"][0]
    best_true = max(t["rate"] for t in tot["true"].values())
    assert tot["false"]["rate"] <= 0.05  # an intruder-free real street: (almost) never confirmed
    assert best_true > tot["false"]["rate"]
    assert {s: v["judged"] for s, v in tot["false"]["by_side"].items()}["above"] > 0  # both halves of the image


def test_bench_camera_on_the_real_pair_writes_its_counts(shared_data, tmp_path, monkeypatch, capsys):
    data_file(shared_data, f"{PAIR}/0.png")
    monkeypatch.setenv("SAA_SHARED_DATA", str(shared_data))
    out = tmp_path / "rates.json"
    code, stdout, err = _saa(monkeypatch, capsys, "bench", "camera", "--trials", "3", "--ranges", "10", "--dts", "0",
                             "--json", out)
    assert code == 0, err
    assert "true dark" in stdout and "true light" in stdout
    res = json.loads(out.read_text())
    assert [c["range_m"] for c in res["cells"]] == [10.0] and res["cells"][0]["false"]["judged"] == 3
    assert res["image"]["trimmed_lines"]["bottom"] == 1 and res["cells"][0]["s_per_confirmation"] > 0
