"""Camera confirmation of LIDAR detections (saa_perception.camera_confirm): synthetic images with known content,
clutter that hid drones from the former ring rule (a pole, a dead image line, a block beyond the drone), thin lines
and wide windows that must not confirm, a simulated flight with the intruder in the camera's view, boxes on empty sky
and ground, frames too far in time, the false-confirmation rate on boxes away from the intruder, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hw.records import CameraFrame, LidarScan
from saa_perception.camera_confirm import CameraConfirmer, confirm_in_image, grown_box
from saa_perception.config import CameraConfirmConfig, PerceptionConfig
from saa_perception.fusion import CameraIntrinsics, ProjectionError
from saa_perception.pipeline import IntruderPipeline
from saa_perception.tracking import TrackerConfig
from saa_perception.types import Detection

W, H, F = 320, 240, 300.0
INTR = CameraIntrinsics(K=[[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]], dist=np.zeros(5), width_px=W, height_px=H)
# World = camera frame rotated into FLU-like axes is not needed here: the camera sits at the world origin, OpenCV axes.
T_WC = np.eye(4)


def _det(p_cam, extent=(0.35, 0.35, 0.1), sigma=0.05, t_ns=0) -> Detection:
    return Detection(t_ns, np.asarray(p_cam, float), np.eye(3) * sigma**2, extent_m=np.asarray(extent, float),
                     n_points=6, range_m=float(np.linalg.norm(p_cam)))


def _grey(level=150) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = np.full((H, W, 3), level, np.float64) + rng.normal(0, 3.0, (H, W, 3))  # sensor noise
    return np.clip(img, 0, 255).astype(np.uint8)


def _paint(img, p_cam, half_w_m, half_h_m, bgr):
    u = F * p_cam[0] / p_cam[2] + (W - 1) / 2
    v = F * p_cam[1] / p_cam[2] + (H - 1) / 2
    du, dv = F * half_w_m / p_cam[2], F * half_h_m / p_cam[2]
    out = img.copy()
    out[int(round(v - dv)) : int(round(v + dv)) + 1, int(round(u - du)) : int(round(u + du)) + 1] = bgr
    return out, (u, v)


# ---------------------------------------------------------------------- synthetic images, known content
def test_dark_compact_object_in_the_box_is_confirmed_and_located():
    p = np.array([0.5, -0.3, 8.0])
    img, (u, v) = _paint(_grey(), p, 0.2, 0.05, (60, 60, 60))  # a 0.4 x 0.1 m dark airframe at 8 m
    res = confirm_in_image(_det(p), img, T_WC, INTR)
    assert res.confirmed and res.reason == "confirmed"
    b = res.blob_box
    assert b[0] - 1 <= u <= b[2] + 1 and b[1] - 1 <= v <= b[3] + 1  # the blob found is the painted object
    assert 60 < res.score < 200  # ~90 Lab units of lightness between grey 60 and 150
    assert res.box[0] <= b[0] and b[2] <= res.box[2] and res.box[1] <= b[1] and b[3] <= res.box[3]


def test_uniform_background_or_object_running_out_of_the_box_is_not_confirmed():
    p = np.array([0.5, -0.3, 8.0])
    assert confirm_in_image(_det(p), _grey(), T_WC, INTR).reason == "no_compact_blob"
    # A horizontal bar across the whole image (a roof edge, a wire) passes through the box: not compact.
    bar = _grey()
    v = int(round(F * p[1] / p[2] + (H - 1) / 2))
    bar[v - 2 : v + 3] = (60, 60, 60)
    res = confirm_in_image(_det(p), bar, T_WC, INTR)
    assert not res.confirmed and res.reason == "no_compact_blob"
    # A two-coloured background (checker of 150 and 110 grey) holds no drone: each colour is found one drone size
    # away and around any piece of it.
    yy, xx = np.mgrid[0:H, 0:W]
    checker = np.where(((xx // 7 + yy // 7) % 2)[..., None] == 1, np.uint8(110), _grey())
    assert not confirm_in_image(_det(p), checker.astype(np.uint8), T_WC, INTR).confirmed


def test_low_contrast_or_tiny_object_is_not_confirmed():
    p = np.array([0.5, -0.3, 8.0])
    faint, _ = _paint(_grey(), p, 0.2, 0.05, (135, 135, 135))  # 15 grey levels: below the contrast threshold
    assert not confirm_in_image(_det(p), faint, T_WC, INTR).confirmed
    tiny, _ = _paint(_grey(), p, 0.001, 0.001, (0, 0, 0))  # one pixel: below min_blob_px and the projected area
    assert not confirm_in_image(_det(p), tiny, T_WC, INTR).confirmed


def test_box_grows_with_time_offset_and_is_none_behind_or_outside():
    p = np.array([0.0, 0.0, 6.0])
    b0 = grown_box(_det(p), T_WC, INTR, 0.0)
    b1 = grown_box(_det(p), T_WC, INTR, 0.1)
    w0, w1 = b0[2] - b0[0], b1[2] - b1[0]
    # 8 m/s x 0.1 s = 0.8 m more on each side, seen at about 6 m (the near face at 5.2 m): > 2 x 0.8 x F / 6.
    assert w1 - w0 > 2 * 0.8 * F / 6.0
    assert grown_box(_det([0.0, 0.0, -5.0]), T_WC, INTR) is None  # behind the camera
    assert grown_box(_det([20.0, 0.0, 5.0]), T_WC, INTR) is None  # beyond the lens's field


def test_frame_far_in_time_gives_no_decision_and_mono_frames_work():
    p = np.array([0.5, -0.3, 8.0])
    img, _ = _paint(_grey(), p, 0.2, 0.05, (60, 60, 60))
    cc = CameraConfirmer(INTR, np.eye(4))
    cc.add_frame(CameraFrame(500_000_000, img), np.eye(4))
    d, res = cc.confirm(_det(p, t_ns=0))  # 0.5 s before the only frame: beyond max_time_offset_s (0.1 s)
    assert res.reason == "no_frame" and not d.camera_confirmed and math.isnan(d.camera_score)
    d, res = cc.confirm(_det(p, t_ns=450_000_000))  # 50 ms: judged
    assert res.confirmed and d.camera_confirmed and d.camera_score == res.score and res.dt_s == pytest.approx(0.05)
    assert d.n_points == 6 and np.array_equal(d.position_world_m, p)  # everything else kept
    mono = CameraConfirmer(INTR, np.eye(4))
    mono.add_frame(CameraFrame(0, img[:, :, 0].copy()), np.eye(4))
    assert mono.confirm(_det(p, t_ns=0))[1].confirmed
    assert cc.decidable(450_000_000, 0) and not cc.decidable(600_000_000, 650_000_000)
    assert cc.decidable(600_000_000, 700_000_000)  # the stream has passed t + max offset


# ---------------------------------------------------------------------- clutter that hid drones from the former rule
# The former rule called a box pixel foreground when it was far from every pixel of a ring half the grown box wide:
# any pixel of the drone's colour in that ring (a pole, a dead image line, a block beyond the drone) hid it.
def _former_ring_holds(img, box, colour, thr=30.0):
    """Does the former background ring (half the box's larger side wide) hold a pixel within ``thr`` Lab of
    ``colour``? The premise of the tests below: the former rule saw nothing there."""
    import cv2

    u0, v0, u1, v1 = box
    ring = int(math.ceil(0.5 * max(u1 - u0 + 1, v1 - v0 + 1)))
    U0, V0, U1, V1 = max(u0 - ring, 0), max(v0 - ring, 0), min(u1 + ring, W - 1), min(v1 + ring, H - 1)
    lab = cv2.cvtColor(img[V0 : V1 + 1, U0 : U1 + 1], cv2.COLOR_BGR2LAB).astype(float)
    outside = np.ones(lab.shape[:2], bool)
    outside[v0 - V0 : v1 - V0 + 1, u0 - U0 : u1 - U0 + 1] = False
    ref = cv2.cvtColor(np.uint8([[colour]]), cv2.COLOR_BGR2LAB).astype(float)[0, 0]
    return bool((np.linalg.norm(lab[outside] - ref, axis=1) < thr).any())


def test_a_pole_of_the_drones_colour_beside_it_does_not_hide_it():
    """A dark airframe against a uniform sky with a dark pole of the same colour (2 px, 5 cm at 8 m, the image's
    full height) 0.3-0.8 m beside it: in the box, in the drone's annulus, at the candidate offset (cutting the drone
    in two), or beyond. Confirmed every time, the blob on the airframe."""
    p = np.array([0.5, -0.3, 8.0])
    box = grown_box(_det(p), T_WC, INTR)
    for d_m in (0.3, 0.4, 0.5, 0.55, 0.6, 0.7, 0.8):
        img, (u, v) = _paint(_grey(200), p, 0.2, 0.05, (60, 60, 60))
        col = int(round(u + d_m * F / p[2]))
        img[:, col : col + 2] = (60, 60, 60)
        assert _former_ring_holds(img, box, (60, 60, 60))
        res = confirm_in_image(_det(p), img, T_WC, INTR)
        assert res.confirmed, d_m
        b = res.blob_box
        assert u - 0.2 * F / p[2] - 1 <= b[0] and b[2] <= u + 0.2 * F / p[2] + 1 and b[2] < col, (d_m, b)


def test_the_background_does_not_widen_with_the_motion_allowance():
    """A block of the drone's colour 1.0-1.3 m beside it lies outside the drone's own surroundings: the verdict is
    the same for a frame taken with the scan and 50 or 100 ms later (the box grown by 0.4 / 0.8 m per side). The
    former ring grew with the box and took the block in from 50 ms on."""
    p = np.array([0.5, -0.3, 8.0])
    img, (u, v) = _paint(_grey(200), p, 0.2, 0.05, (60, 60, 60))
    k = F / p[2]
    img[int(v - 0.3 * k) : int(v + 0.3 * k), int(round(u + 1.0 * k)) : int(round(u + 1.3 * k))] = (60, 60, 60)
    assert not _former_ring_holds(img, grown_box(_det(p), T_WC, INTR, 0.0), (60, 60, 60))
    assert _former_ring_holds(img, grown_box(_det(p), T_WC, INTR, 0.05), (60, 60, 60))
    for dt in (0.0, 0.05, 0.1):
        res = confirm_in_image(_det(p), img, T_WC, INTR, dt)
        assert res.confirmed and res.blob_box[2] < u + 0.3 * k, dt


def test_a_dead_image_border_does_not_hide_a_dark_drone():
    """A near-black last row (a dead sensor line; the real pair's 0.png has one) a few pixels below a very dark
    drone. At the crop's edge the median of the annulus mirrors the image instead of replicating that row (which
    would fill half a window with it and survive the median)."""
    p = np.array([0.5, (220 - (H - 1) / 2) * 8.0 / F, 8.0])  # row 220 of 240
    img, _ = _paint(_grey(150), p, 0.2, 0.05, (20, 20, 20))
    img[-1] = (8, 8, 8)
    box = grown_box(_det(p), T_WC, INTR)
    assert box[3] < H - 1 and _former_ring_holds(img, box, (20, 20, 20), thr=20.0)
    assert confirm_in_image(_det(p), img, T_WC, INTR).confirmed


def test_a_thin_line_at_any_angle_is_not_a_drone():
    """A light road marking (2 px) across the box on asphalt, at any angle: its pixels find its colour one drone
    size along it (the structure tensor's direction), or what is left of it is a thin piece (max_elongation). A
    light airframe on the same asphalt is confirmed."""
    import cv2

    p = np.array([0.5, -0.3, 8.0])
    asphalt = _grey(75)
    u, v = F * p[0] / p[2] + (W - 1) / 2, F * p[1] / p[2] + (H - 1) / 2
    for deg in range(0, 180, 10):
        d = 300 * np.array([math.cos(math.radians(deg)), math.sin(math.radians(deg))])
        img = asphalt.copy()
        cv2.line(img, tuple(np.round((u, v) - d).astype(int)), tuple(np.round((u, v) + d).astype(int)),
                 (190, 190, 190), 2)
        for dt in (0.0, 0.05):
            assert not confirm_in_image(_det(p), img, T_WC, INTR, dt).confirmed, (deg, dt)
    light, _ = _paint(asphalt, p, 0.2, 0.05, (190, 190, 190))
    assert confirm_in_image(_det(p), light, T_WC, INTR).confirmed


def test_a_faint_blob_needs_more_contrast_in_a_wider_window():
    """An airframe 29 Lab units below its background: confirmed in the window of a frame taken with the scan (8
    drone-sized positions), not in the window grown by 0.1 s of motion (100 positions: the verification threshold
    rises by window_penalty per doubling beyond window_reference, to 41)."""
    p = np.array([0.5, -0.3, 8.0])
    faint, _ = _paint(_grey(150), p, 0.2, 0.05, (120, 120, 120))
    near = confirm_in_image(_det(p), faint, T_WC, INTR, 0.0)
    assert near.confirmed and 20 < near.score < 35
    assert not confirm_in_image(_det(p), faint, T_WC, INTR, 0.1).confirmed
    # With the penalty off the wide window confirms it: the rise is what rejects it.
    flat = CameraConfirmConfig(window_penalty=0.0)
    assert confirm_in_image(_det(p), faint, T_WC, INTR, 0.1, flat).confirmed


# ---------------------------------------------------------------------- bad input
def test_bad_input_raises_clear_errors():
    T = np.eye(4)
    with pytest.raises(ProjectionError, match=r"^camera confirmation: missing camera calibration \(intrinsics\)$"):
        CameraConfirmer(None, T)
    with pytest.raises(ProjectionError, match=r"^camera confirmation: missing camera extrinsic T_body_cam$"):
        CameraConfirmer(INTR, None)
    with pytest.raises(ProjectionError, match="camera confirmation: T_body_cam: rotation block is not a proper rotation"):
        CameraConfirmer(INTR, np.diag([1.0, 1.0, -1.0, 1.0]))
    cc = CameraConfirmer(INTR, T)
    with pytest.raises(ProjectionError, match=r"^camera frame at t_ns=5: image is 160x120 px but the camera model is "
                                              r"320x240 px$"):
        cc.add_frame(CameraFrame(5, np.zeros((120, 160, 3), np.uint8)), T)
    cc.add_frame(CameraFrame(10, _grey()), T)
    with pytest.raises(ProjectionError, match="frame at t_ns=9 is older than the previous one"):
        cc.add_frame(CameraFrame(9, _grey()), T)
    with pytest.raises(ProjectionError, match="camera confirmation: image is 160x120 px"):
        confirm_in_image(_det([0, 0, 5.0]), np.zeros((120, 160, 3), np.uint8), T, INTR)
    with pytest.raises(ValueError, match="contrast_threshold"):
        CameraConfirmConfig(contrast_threshold=0)
    with pytest.raises(ProjectionError, match="must hold 2 x max_time_offset_s"):
        CameraConfirmer(INTR, T, buffer_s=0.1)


# ---------------------------------------------------------------------- a simulated flight
SEED, DURATION_S = 31, 3.6  # seed 31: the intruder is 6-7 m ahead, in the camera's view, from 1.2 s to 4.6 s


@pytest.fixture(scope="module")
def sim31():
    from eval.sim.config import FlightConfig
    from eval.sim.flight import plan_flight, simulate_flight

    fc = FlightConfig(duration_s=DURATION_S, seed=SEED, camera=True, imu_rate_hz=50.0)
    plan = plan_flight(fc)
    return fc, plan, list(simulate_flight(fc, plan))


# The detector confirming a candidate against the previous scan only (confirm_window_scans 1, the default until session
# 29): seed 31's intruder is then detected on about one scan in three at first, the sparse case in which the camera's
# early confirmation shows (with the 3-scan window the LIDAR alone confirms it within a scan of the camera).
SPARSE = {"detection": {"confirm_window_scans": 1}}


def _run(fc, plan, recs, camera: bool, tracker=None, perception=None):
    intr = CameraIntrinsics.from_rig(fc.rig.camera)
    cc = CameraConfirmer(intr, fc.rig.T_body_cam) if camera else None
    pipe = IntruderPipeline(perception, T_body_lidar=fc.rig.T_body_lidar, camera=cc, tracker=tracker)
    dets, verdicts, tracks = [], [], []
    for r in recs:
        if not isinstance(r, LidarScan | CameraFrame):
            continue
        t_s = (r.t_ns - fc.start_time_ns) * 1e-9
        if isinstance(r, CameraFrame):
            verdicts += pipe.add_camera_frame(r, plan.trajectory.poses(np.array([t_s]))[0])
            continue
        step = pipe.step(r, plan.T_world_lidar(np.array([t_s + 0.1]))[0])
        dets += step.detections
        verdicts += step.camera
        tracks.append(step.tracks)
    verdicts += pipe.flush_camera()
    return dets, verdicts, tracks


def test_sim_flight_intruder_in_view_is_confirmed_where_it_is(sim31):
    fc, plan, recs = sim31
    dets, verdicts, _ = _run(fc, plan, recs, camera=True)
    assert len(verdicts) == len(dets)  # every detection decided exactly once
    assert sorted(v.index for _, v in verdicts) == list(range(len(dets)))
    cam = fc.rig.camera
    true_judged = confirmed = 0
    for d, v in verdicts:
        t_s = (d.t_ns - fc.start_time_ns) * 1e-9
        _, p = plan.intruder_pose_fn(np.array([t_s]))
        is_true = np.linalg.norm(d.position_world_m - p[0]) < 1.0
        assert d.camera_confirmed == v.confirmed and abs(v.dt_s) <= 0.1 + 1e-9
        if v.confirmed:
            assert is_true  # no false detection of this flight is confirmed
        if not is_true or v.reason not in ("confirmed", "no_compact_blob"):
            continue
        true_judged += 1
        confirmed += v.confirmed
        # The blob is where the camera saw the intruder at the frame's time.
        tf = (v.frame_t_ns - fc.start_time_ns) * 1e-9
        _, pf = plan.intruder_pose_fn(np.array([tf]))
        Tcw = np.linalg.inv(plan.trajectory.poses(np.array([tf]))[0] @ fc.rig.T_body_cam)
        pc = Tcw[:3, :3] @ pf[0] + Tcw[:3, 3]
        u, v_px = cam.fx * pc[0] / pc[2] + cam.cx - 0.5, cam.fy * pc[1] / pc[2] + cam.cy - 0.5
        b = v.blob_box
        assert b[0] - 2 <= u <= b[2] + 2 and b[1] - 2 <= v_px <= b[3] + 2
        assert v.score > CameraConfirmConfig().contrast_threshold
    assert true_judged >= 4 and confirmed == true_judged


def test_tracking_is_the_same_with_and_without_the_camera_when_it_may_not_confirm(sim31):
    fc, plan, recs = sim31
    off = TrackerConfig(camera_confirms=False)
    d0, v0, tr0 = _run(fc, plan, recs, camera=False, tracker=off)
    d1, _, tr1 = _run(fc, plan, recs, camera=True, tracker=off)
    assert v0 == [] and len(d0) == len(d1) > 0
    for a, b in zip(d0, d1, strict=True):
        assert a.t_ns == b.t_ns and np.array_equal(a.position_world_m, b.position_world_m)
    for a, b in zip(tr0, tr1, strict=True):
        assert [(t.track_id, t.status) for t in a] == [(t.track_id, t.status) for t in b]
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x.position_m, y.position_m)
    # Without a camera the default (camera_confirms) changes nothing either.
    _, _, tr2 = _run(fc, plan, recs, camera=False)
    assert [[(t.track_id, t.status) for t in a] for a in tr2] == [[(t.track_id, t.status) for t in a] for a in tr0]


def _intruder_confirmed_scans(fc, plan, tracks):
    """Indices of the scans with a confirmed track within 2 m of the intruder's truth."""
    out = []
    for k, a in enumerate(tracks):
        for t in a:
            _, p = plan.intruder_pose_fn(np.array([(t.t_ns - fc.start_time_ns) * 1e-9]))
            if t.confirmed and np.linalg.norm(t.position_m - p[0]) < 2.0:
                out.append(k)
                break
    return out


def test_a_camera_confirmed_detection_confirms_its_track_at_once(sim31):
    """Seed 31's intruder is detected on about one scan in three at first, so M-of-N (3 of 4) confirms its track
    only at 3.2 s. The simulator's camera runs at 5 Hz: its verdicts come with their scan or later (through
    Tracker.camera_confirm), and the first one (at 1.0 s) confirms the intruder's track, which then stays."""
    fc, plan, recs = sim31
    m_of_n = TrackerConfig(confirm_m=3, confirm_n=4)
    sparse = PerceptionConfig.model_validate(SPARSE)
    _, _, tr0 = _run(fc, plan, recs, camera=True, tracker=m_of_n.model_copy(update={"camera_confirms": False}),
                     perception=sparse)
    _, v1, tr1 = _run(fc, plan, recs, camera=True, tracker=m_of_n, perception=sparse)
    c0 = _intruder_confirmed_scans(fc, plan, tr0)
    conf = _intruder_confirmed_scans(fc, plan, tr1)
    assert c0 and len(conf) >= len(c0) + 10 and conf[0] + 10 < c0[0]
    # not before the first camera-confirmed detection, and within a camera period (0.2 s) of it
    t_cam = min(d.t_ns for d, v in v1 if v.confirmed)
    t_trk = max(t.t_ns for t in tr1[conf[0]])
    assert t_cam <= t_trk <= t_cam + 300_000_000


def _rays_hit(plan, T_wc, cam, box, t_s, ring_px):
    """Object ids hit by the rays through the box and ``ring_px`` around it (what the test's premise needs)."""
    from eval.sim.camera import pixel_rays_cam

    u0, v0, u1, v1 = box
    U0, V0 = max(u0 - ring_px, 0), max(v0 - ring_px, 0)
    U1, V1 = min(u1 + ring_px, cam.width_px - 1), min(v1 + ring_px, cam.height_px - 1)
    rays = pixel_rays_cam(cam).reshape(cam.height_px, cam.width_px, 3)[V0 : V1 + 1, U0 : U1 + 1].reshape(-1, 3)
    d = rays @ T_wc[:3, :3].T
    hits = plan.scene.raycast_hits(np.broadcast_to(T_wc[:3, 3], d.shape), d, t_s=np.full(len(d), t_s),
                                   max_range_m=250.0)
    return np.unique(hits.object_id)


def test_boxes_on_empty_sky_and_ground_are_not_confirmed(sim31):
    fc, plan, recs = sim31
    cam = fc.rig.camera
    intr = CameraIntrinsics.from_rig(cam)
    frame = next(r for r in recs if isinstance(r, CameraFrame) and r.t_ns - fc.start_time_ns >= 2_000_000_000)
    t_s = (frame.t_ns - fc.start_time_ns) * 1e-9
    T_wc = plan.trajectory.poses(np.array([t_s]))[0] @ fc.rig.T_body_cam
    cfg = CameraConfirmConfig()
    found = {"sky": 0, "ground": 0}
    for u in np.linspace(40, cam.width_px - 40, 12):
        for v in (20.0, 45.0, cam.height_px - 45.0, cam.height_px - 20.0):
            ray = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
            p_w = T_wc[:3, :3] @ (ray * 10.0) + T_wc[:3, 3]
            det = Detection(frame.t_ns, p_w, np.eye(3) * 0.1**2, extent_m=np.array([0.35, 0.35, 0.1]))
            res = confirm_in_image(det, frame.image, T_wc, intr, 0.0, cfg)
            if res.box is None:
                continue
            b = res.box
            ids = _rays_hit(plan, T_wc, cam, b, t_s, 0)  # what the box holds (the ring may hold anything)
            kind = "sky" if set(ids) == {-1} else "ground" if set(ids) == {0} else None
            if kind is None:
                continue  # something else is in the box or ring: not this test's premise
            found[kind] += 1
            assert not res.confirmed, (kind, u, v, res)
    assert found["sky"] >= 2 and found["ground"] >= 2


def test_false_confirmation_rate_on_boxes_away_from_the_intruder():
    """Boxes of a drone-sized detection at 3-15 m placed at random in simulated city frames, away from the
    intruder (trees, poles, facades, roofs, sky and ground in them): few are confirmed."""
    rate, n = false_confirmation_rate(seeds=(1, 3), frames=4, boxes=15)
    assert n >= 80
    assert rate <= 0.05


def false_confirmation_rate(seeds=(1, 2, 3), frames=10, boxes=20, dts=(0.0, 0.05, 0.09), config=None):
    """(confirmed fraction, boxes judged) over ``boxes`` random boxes per frame, ``frames`` random frames per
    seed's 60 s flight; boxes whose grown window (+30 px) holds the intruder's projection are left out."""
    from eval.sim.camera import pixel_rays_cam, render
    from eval.sim.config import FlightConfig
    from eval.sim.flight import plan_flight

    cfg = config or CameraConfirmConfig()
    n = hits = 0
    for seed in seeds:
        fc = FlightConfig(duration_s=60, seed=seed, camera=True)
        plan, cam = plan_flight(fc), fc.rig.camera
        intr = CameraIntrinsics.from_rig(cam)
        rays = pixel_rays_cam(cam)
        rng = np.random.default_rng(seed)
        for ts in rng.uniform(2, 58, frames):
            T_wc = plan.trajectory.poses(np.array([ts]))[0] @ fc.rig.T_body_cam
            img = render(plan.scene, cam, T_wc, float(ts), 0, rays).image
            _, pi = plan.intruder_pose_fn(np.array([ts]))
            T_cw = np.linalg.inv(T_wc)
            pc = T_cw[:3, :3] @ pi[0] + T_cw[:3, 3]
            ui, vi = cam.fx * pc[0] / pc[2] + cam.cx, cam.fy * pc[1] / pc[2] + cam.cy
            for _ in range(boxes):
                u, v = rng.uniform(20, cam.width_px - 20), rng.uniform(20, cam.height_px - 20)
                depth = rng.uniform(3, 15)
                p_w = T_wc[:3, :3] @ (np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0]) * depth)
                p_w = p_w + T_wc[:3, 3]
                sig = 0.05 + 0.01 * depth
                det = Detection(0, p_w, np.eye(3) * sig**2, extent_m=np.array([0.3, 0.3, 0.1]), range_m=depth)
                res = confirm_in_image(det, img, T_wc, intr, float(rng.choice(dts)), cfg)
                b = res.box
                if b is None or (pc[2] > 0 and b[0] - 30 <= ui <= b[2] + 30 and b[1] - 30 <= vi <= b[3] + 30):
                    continue
                n += 1
                hits += res.confirmed
    return hits / max(n, 1), n


def test_track_flight_on_a_bag_with_camera(sim31, tmp_path):
    """The evaluation's wiring: a bag with camera frames, posed by a trajectory; without the camera model the
    summary is what it was, with it the detections carry the verdicts and the summary the camera keys."""
    from eval.cli_sim import write_records
    from eval.flight_perception import track_flight
    from eval.trajectory import Trajectory
    from hw.records import PoseStamped

    fc, plan, recs = sim31
    bag = tmp_path / "cam.bag"
    write_records(bag, iter(recs), DURATION_S, fc.start_time_ns)
    body = [r for r in recs if isinstance(r, PoseStamped) and r.child_frame == "body"]
    traj = Trajectory.from_poses(np.array([b.t_ns for b in body]), np.stack([b.T_world_body for b in body]), "truth")
    cfg = PerceptionConfig()
    s0, d0, _ = track_flight(bag, traj, fc.rig.T_body_lidar, perception=cfg)
    cam = dict(camera=CameraIntrinsics.from_rig(fc.rig.camera), T_body_cam=fc.rig.T_body_cam)
    s1, d1, _ = track_flight(bag, traj, fc.rig.T_body_lidar, perception=cfg, **cam)
    off = TrackerConfig(camera_confirms=False)
    s2, _, _ = track_flight(bag, traj, fc.rig.T_body_lidar, perception=cfg, tracker=off, **cam)
    s3, _, _ = track_flight(bag, traj, fc.rig.T_body_lidar, perception=cfg, tracker=off)
    assert s3 == s0  # the default tracker's camera rule changes nothing without a camera
    assert {k: v for k, v in s2.items() if not k.startswith("camera_")} == s0
    # with the camera rule, the track is confirmed no later
    assert s1["time_to_confirm_s"] <= s0["time_to_confirm_s"]
    assert not any(d.camera_confirmed for d in d0)
    assert s1["camera_frames"] == round(DURATION_S * fc.rig.camera.rate_hz)
    assert s1["camera_confirmed_true"] >= 3 and s1["camera_confirm_rate_true"] == 1.0
    assert s1["camera_confirmed_false"] == 0
    assert sum(d.camera_confirmed for d in d1) == s1["camera_confirmed_true"]
    with pytest.raises(ProjectionError, match="missing camera calibration"):
        track_flight(bag, traj, fc.rig.T_body_lidar, perception=cfg, T_body_cam=fc.rig.T_body_cam)


def test_the_live_perception_worker_confirms_with_the_camera_as_the_offline_pipeline_does(sim31):
    """The live mode's perception work (``eval.live.PerceptionWork``: what its worker process runs on the decoded
    scans and the frames the loop passes on) with a camera: the same detections, verdicts and tracks as the offline
    pipeline on the same records, and its counts say so. Without ``live.pipeline.camera_confirm`` it judges
    nothing and tracks as without a camera."""
    from eval.config import SaaConfig
    from eval.live import PerceptionWork

    fc, plan, recs = sim31
    m_of_n = {"confirm_m": 3, "confirm_n": 4}

    def live_run(camera_confirm: bool, judge_confirmed: bool = False):
        cfg = SaaConfig.model_validate({"rig": fc.rig.model_dump(), "tracker": m_of_n, "perception": SPARSE,
                                        "live": {"camera": {}, "pipeline": {"camera_confirm": camera_confirm,
                                                                            "camera_judge_confirmed": judge_confirmed}}})
        work = PerceptionWork(cfg)
        tracks = []
        for r in recs:
            t_s = (r.t_ns - fc.start_time_ns) * 1e-9
            if isinstance(r, CameraFrame):
                work.frame(r, plan.trajectory.poses(np.array([t_s]))[0])
            elif isinstance(r, LidarScan):
                tracks.append(work.scan(r, plan.T_world_lidar(np.array([t_s + 0.1]))[0], None)[0])
        return work, tracks

    dets, verdicts, tr_off = _run(fc, plan, recs, camera=True, tracker=TrackerConfig(**m_of_n),
                                  perception=PerceptionConfig.model_validate(SPARSE))
    n_frames = sum(isinstance(r, CameraFrame) for r in recs)
    for judge_confirmed in (True, False):
        work, tr_live = live_run(True, judge_confirmed)
        # the same tracks whether or not the detections confirmed tracks take are judged
        assert len(tr_live) == len(tr_off)
        for a, b in zip(tr_live, tr_off, strict=True):
            assert [(t.track_id, t.status) for t in a] == [(t.track_id, t.status) for t in b]
            for ta, tb in zip(a, b, strict=True):
                np.testing.assert_allclose(ta.position_m, tb.position_m, atol=1e-9)
        assert _intruder_confirmed_scans(fc, plan, tr_live)[0] == _intruder_confirmed_scans(fc, plan, tr_off)[0]
        c = work.camera_counts
        assert c["frames"] == n_frames and c["frame_errors"] == 0
        if judge_confirmed:
            # every detection judged once (the last frame comes after the last scan: the flush has nothing left)
            # and confirmed as offline
            assert c["judged"] == len(dets) == len(verdicts) and c["not_judged"] == 0
            assert c["confirmed"] == sum(v.confirmed for _, v in verdicts) >= 4
        else:
            # the live default: what a confirmed or coasting track takes is not judged, the rest is, as offline
            assert c["not_judged"] > 0 and c["judged"] + c["not_judged"] == len(dets)
            assert 1 <= c["confirmed"] < sum(v.confirmed for _, v in verdicts)
    off, tr_nocam = live_run(False)
    assert off.camera_counts == {"frames": 0, "frame_errors": 0, "judged": 0, "confirmed": 0, "not_judged": 0}
    assert _intruder_confirmed_scans(fc, plan, tr_nocam)[0] > _intruder_confirmed_scans(fc, plan, tr_live)[0] + 10
    # A frame of another size is refused with one error naming it, and counted.
    small = CameraFrame(recs[0].t_ns + 1, np.zeros((120, 160, 3), np.uint8))
    work2 = PerceptionWork(SaaConfig.model_validate({"rig": fc.rig.model_dump(), "live": {"camera": {}}}))
    with pytest.raises(ProjectionError, match="camera frame at t_ns"):
        work2.frame(small, np.eye(4))
    assert work2.camera_counts["frame_errors"] == 1
