"""Intruder detection on small ray-cast VLP-16 sweeps (own ray caster: ground plane + boxes), covariance algebra,
static-world rejection, bad input, and the 10 real KITTI scans (no drone: false detections)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import data_file

from hw.records import LidarScan
from saa_perception.config import PerceptionConfig
from saa_perception.detection import DetectionError, IntruderDetector, voxel_clusters

ELEV = np.radians(np.arange(-15.0, 16.0, 2.0))
AZ = np.radians(np.arange(0.0, 360.0, 0.2))
PHANTOM = np.array([0.35, 0.35, 0.09])
_D = PerceptionConfig()
# One scan on its own (no two-scan confirmation): what most tests here look at.
SINGLE = _D.model_copy(update={"detection": _D.detection.model_copy(update={"confirm_scans": 1})})


def vlp16_scan(sensor, boxes, noise=0.01, seed=0, t_ns=0):
    """One noise-perturbed sweep from ``sensor`` (level, axes = world) over ground z = 0 and axis-aligned boxes
    given as (centre, size). Returns the LidarScan (lidar frame) and T_world_lidar."""
    el, az = np.meshgrid(ELEV, AZ)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    o = np.asarray(sensor, float)
    t = np.full(d.shape[0], np.inf)
    down = d[:, 2] < -1e-9
    t[down] = -o[2] / d[down, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        for c, s in boxes:
            lo = (np.asarray(c) - np.asarray(s) / 2 - o) / d
            hi = (np.asarray(c) + np.asarray(s) / 2 - o) / d
            tn = np.nanmax(np.minimum(lo, hi), axis=1)
            tf = np.nanmin(np.maximum(lo, hi), axis=1)
            hit = (tn <= tf) & (tf > 0)
            t = np.where(hit & (tn > 0) & (tn < t), tn, t)
    ok = np.isfinite(t) & (t >= 1.0) & (t <= 100.0)
    r = t[ok] + np.random.default_rng(seed).normal(0, noise, int(ok.sum()))
    pts = d[ok] * r[:, None]
    n = pts.shape[0]
    scan = LidarScan(t_ns, pts, np.arange(n, dtype=np.int64) * 3000, np.full(n, 100.0, np.float32),
                     np.zeros(n, np.uint16))
    T = np.eye(4)
    T[:3, 3] = o
    return scan, T


STREET = [
    ((12.0, 0.0, 5.0), (4.0, 20.0, 10.0)),  # building face at x = 10
    ((4.0, -6.0, 3.0), (0.2, 0.2, 6.0)),  # pole
    ((-5.0, 6.0, 0.8), (4.0, 1.8, 1.6)),  # car
    ((-8.0, -8.0, 3.5), (2.5, 2.5, 3.0)),  # tree crown (a box here)
]


def _near(dets, p, tol=0.35):
    return [d for d in dets if np.linalg.norm(d.position_world_m - p) < tol]


def test_intruder_found_with_position_body_frame_and_covariance():
    sensor = np.array([0.0, 0.0, 3.0])
    # 4 m away, level with the +1 deg beam (3 + 4 tan 1 deg = 3.07 m).
    p = np.array([0.0, 4.0, 3.07])
    scan, T = vlp16_scan(sensor, STREET + [(p, PHANTOM)])
    T_body_lidar = np.eye(4)
    T_body_lidar[:3, 3] = (0.0, 0.0, 0.15)
    det = IntruderDetector(SINGLE, T_body_lidar=T_body_lidar)
    dets = det.detect(scan, T)
    assert len(dets) == 1, det.last.rejected
    d = dets[0]
    assert np.linalg.norm(d.position_world_m[:2] - p[:2]) < 0.2 and abs(d.position_world_m[2] - p[2]) < 0.06
    # body = lidar + 0.15 m up (the lidar frame is the world frame shifted to the sensor here)
    np.testing.assert_allclose(d.position_body_m, d.position_world_m - sensor + [0, 0, 0.15], atol=1e-9)
    assert d.n_points >= 10 and d.range_m == pytest.approx(4.0, abs=0.2)
    assert np.all(d.extent_m <= PHANTOM + 0.05)
    assert np.all(np.linalg.eigvalsh(d.cov_world_m2) > 0)
    # the pole, building, car and crown are static structure, not intruders
    assert not _near(dets, np.array([4.0, -6.0, 3.0]), 3.0)


def test_no_intruder_no_detection_and_range_limits():
    scan, T = vlp16_scan([0.0, 0.0, 3.0], STREET)
    det = IntruderDetector(SINGLE)
    assert det.detect(scan, T) == []
    # A drone-sized box 12 m away is reported with the default 15 m limit, not with a 10 m one.
    scan, T = vlp16_scan([0.0, 0.0, 3.0], STREET + [((-12.0, 0.0, 3.0 + 12 * np.tan(np.radians(1))), PHANTOM)])
    assert len(det.detect(scan, T)) == 1
    near = SINGLE.model_copy(update={"detection": SINGLE.detection.model_copy(update={"max_range_m": 10.0})})
    assert IntruderDetector(near).detect(scan, T) == []
    # Two-scan confirmation (the default): nothing from the first scan, the intruder from the second.
    conf = IntruderDetector()
    assert conf.detect(scan, T) == [] and conf.last.rejected["unconfirmed"] == 1
    assert len(conf.detect(scan, T)) == 1


def test_a_target_seen_every_other_scan_is_confirmed_within_the_window():
    # An intruder at range is often crossed by one beam in one sweep and by none in the next (the VLP-16's 2 deg gap).
    # With the previous scan only (confirm_window_scans 1, until session 29) such a target seen in scans 0, 2, 4 is
    # never reported; with a window of 3 (the default) the candidate two scans back confirms it (the gate grows by confirm_gate_m per scan elapsed).
    # A one-scan blip is never reported either way.
    sensor = [0.0, 0.0, 3.0]
    p = np.array([-12.0, 0.0, 3.0 + 12 * np.tan(np.radians(1))])
    seen, empty = vlp16_scan(sensor, STREET + [(p, PHANTOM)]), vlp16_scan(sensor, STREET)
    windowed = _D.model_copy(update={"detection": _D.detection.model_copy(update={"confirm_window_scans": 3})})
    previous = _D.model_copy(update={"detection": _D.detection.model_copy(update={"confirm_window_scans": 1})})
    assert _D.detection.confirm_window_scans == 3  # the default since session 29

    def reported(cfg, pattern):
        det = IntruderDetector(cfg)
        return [len(_near(det.detect(*(seen if on else empty)), p)) for on in pattern]

    assert reported(previous, [1, 0, 1, 0, 1]) == [0, 0, 0, 0, 0]
    assert reported(windowed, [1, 0, 1, 0, 1]) == [0, 0, 1, 0, 1]
    assert reported(windowed, [1, 0, 0, 1]) == [0, 0, 0, 1]  # three scans back: still inside the window
    assert reported(windowed, [1, 0, 0, 0, 1]) == [0, 0, 0, 0, 0]  # four: outside it
    assert reported(windowed, [0, 1, 0, 0]) == [0, 0, 0, 0] and reported(previous, [1, 1]) == [0, 1]


def test_covariance_grows_with_range_and_folds_in_pose():
    det = IntruderDetector(T_body_lidar=np.eye(4))
    cfg = det.config.detection
    R = np.eye(3)
    c4 = det.covariance(np.array([4.0, 0, 0]), 20, R, np.array([4.0, 0, 0]), R, None)
    c8 = det.covariance(np.array([8.0, 0, 0]), 20, R, np.array([8.0, 0, 0]), R, None)
    assert c8[1, 1] > c4[1, 1] and c8[2, 2] > c4[2, 2]
    assert c4[1, 1] == pytest.approx((4.0 * cfg.azimuth_sigma_rad) ** 2 + cfg.centroid_sigma_m**2)
    assert c4[0, 0] == pytest.approx(cfg.range_sigma_m**2 / 20 + cfg.centroid_sigma_m**2)
    # 6x6 Pose3 covariance (rotation first): 0.01 rad of yaw and 0.1 m of x translation.
    P = np.diag([0.0, 0.0, 0.01**2, 0.1**2, 0.0, 0.0])
    c = det.covariance(np.array([8.0, 0, 0]), 20, R, np.array([8.0, 0, 0]), R, P)
    np.testing.assert_allclose(np.diag(c - c8), [0.1**2, (8 * 0.01) ** 2, 0.0], atol=1e-12)
    # ... checked against the exact map p_world = R_wb exp(w) p_body + t on sampled pose errors.
    rng = np.random.default_rng(0)
    w = rng.normal(0, 0.01, (20000, 1)) * [[0, 0, 1.0]]
    v = rng.normal(0, 0.1, 20000)
    from scipy.spatial.transform import Rotation

    pw = Rotation.from_rotvec(w).apply([8.0, 0, 0]) + np.c_[v, np.zeros((20000, 2))]
    np.testing.assert_allclose(np.cov(pw.T), c - c8, atol=3e-4)
    c3 = det.covariance(np.array([8.0, 0, 0]), 20, R, np.array([8.0, 0, 0]), R, np.eye(3) * 0.04)
    np.testing.assert_allclose(c3 - c8, np.eye(3) * 0.04, atol=1e-12)


def test_static_map_and_memory_reject_static_structure():
    sensor = np.array([0.0, 0.0, 3.0])
    p = np.array([0.0, 5.0, 3.0 + 5 * np.tan(np.radians(1.0))])
    scan, T = vlp16_scan(sensor, STREET + [(p, PHANTOM)])
    # The localizer's map already holds points there: static.
    smap = p + np.random.default_rng(1).uniform(-0.15, 0.15, (200, 3)) * [1, 1, 0.3]
    det = IntruderDetector(SINGLE)
    assert det.detect(scan, T, static_map_world=smap) == [] and det.last.rejected["map"] == 1
    assert len(IntruderDetector(SINGLE).detect(scan, T, static_map_world=smap + [30.0, 0, 0])) == 1
    # Persistence: where an earlier scan saw a large object (a 2 m crown), a drone-sized fragment is static.
    det = IntruderDetector(SINGLE)
    # (its face towards the sensor is where the drone's face is)
    big, T1 = vlp16_scan(sensor, STREET + [((p[0], p[1] - 0.175 + 0.8, p[2] + 0.3), (1.6, 1.6, 1.6))], t_ns=0)
    assert det.detect(big, T1) == []
    assert det.detect(scan, T) == [] and det.last.rejected["memory"] == 1
    det.reset()
    assert len(det.detect(scan, T)) == 1


def test_voxel_clusters_bridge_beam_gaps_at_range():
    sensor = np.zeros(3)
    pole = np.array([[20.0, 0.0, z] for z in (0.05, 1.15, 2.25)])  # three beams 1.1 m apart (0.5 m voxels 0, 2, 4)
    assert len(np.unique(voxel_clusters(pole, 0.5, sensor, 0.0))) == 3
    assert len(np.unique(voxel_clusters(pole, 0.5, sensor, np.tan(np.radians(2.0)) * 1.5))) == 1
    near = pole - [17.0, 0.0, 0.0]  # the same gaps at 3 m are real gaps
    assert len(np.unique(voxel_clusters(near, 0.5, sensor, np.tan(np.radians(2.0)) * 1.5))) == 3


def test_bad_input_errors():
    det = IntruderDetector()
    empty = LidarScan(5, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.uint16))
    with pytest.raises(DetectionError, match=r"empty scan \(0 points\) at t_ns=5"):
        det.detect(empty, np.eye(4))
    scan, T = vlp16_scan([0.0, 0.0, 3.0], STREET)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(DetectionError, match="T_world_lidar: rotation block is not a proper rotation"):
        det.detect(scan, bad)
    with pytest.raises(DetectionError, match=r"pose_cov must be 3x3 .* got \(2, 2\)"):
        det.detect(scan, T, pose_cov=np.eye(2))
    with pytest.raises(DetectionError, match=r"static_map_world must be \(M, 3\)"):
        det.detect(scan, T, static_map_world=np.zeros((4, 2)))
    with pytest.raises(DetectionError, match="expected a LidarScan"):
        det.detect(np.zeros((10, 3)), T)


def test_kitti_street_has_no_intruder(shared_data):
    """The 10 real KITTI scans (HDL-64E, a street with cars, trees, poles, no drone) with their true poses, the
    localizer's map emulated from the earlier scans, candidates confirmed over two scans: no false detection."""
    from eval.cli_perception import kitti_false_detections

    data_file(shared_data, "kitti00/velodyne_first10/000000.bin")
    fp, _, det = kitti_false_detections(shared_data / "kitti00", PerceptionConfig(), confirm_scans=2)
    assert len(fp) == 10
    assert sum(fp) == 0, f"false detections per scan: {fp}"
    assert det.last.ground_source == "segmentation" and det.last.n_clusters > 10  # cars, trees, poles were seen


def test_simulator_intruder_crossing_is_tracked_scan_after_scan():
    """The simulator's own ray caster (eval.sim): a Phantom-sized box crossing 5 m ahead at 3 m/s while the ownship
    drifts; found in every sweep it is confirmed in, at the right place, with nothing else reported."""
    sim_lidar = pytest.importorskip("eval.sim.lidar")
    from eval.sim.raycast import FlatGround, MovingBox
    from eval.sim.scene import SceneBuilder
    from hw.rig import LidarModel

    sb = SceneBuilder()
    sb.box((20.0, 0.0, 6.0), (3.0, 10.0, 6.0))
    sb.cylinder(6.0, -7.0, 0.0, 7.0, 0.12, "pole")
    sb.tree(-9.0, 8.0, 0.0, np.random.default_rng(0))
    z = 4.0 + 5.0 * np.tan(np.radians(1.0))  # on the +1 deg beam of a sensor 4 m up

    def pose(t):
        t = np.atleast_1d(t)
        p = np.stack([np.full(t.size, 5.0), -1.5 + 3.0 * t, np.full(t.size, z)], 1)
        return np.broadcast_to(np.eye(3), (t.size, 3, 3)), p

    scene = sb.build(FlatGround(0.0), seed=0, intruder=MovingBox(np.array([0.175, 0.175, 0.045]), pose, 5.0))
    model = LidarModel()
    pat = sim_lidar.sweep_pattern(model)
    det = IntruderDetector(T_body_lidar=np.eye(4))
    rng = np.random.default_rng(2)
    found = []
    for k in range(10):
        t0 = 0.1 * k

        def T_at(t, t0=t0):
            T = np.broadcast_to(np.eye(4), (np.size(t), 4, 4)).copy()
            T[:, :3, 3] = np.stack([0.2 * np.asarray(t), np.zeros(np.size(t)), np.full(np.size(t), 4.0)], 1)
            return T

        scan = sim_lidar.simulate_sweep(scene, pat, model, t0, int(t0 * 1e9), T_at, rng)
        T_mid = T_at(np.array([t0 + 0.05]))[0]
        ds = det.detect(scan, T_mid)
        truth = pose(np.array([t0 + 0.05]))[1][0]
        assert all(np.linalg.norm(d.position_world_m - truth) < 0.4 for d in ds), [d.position_world_m for d in ds]
        found.append(len(ds))
    assert found[0] == 0  # the first sweep only proposes (confirm_scans = 2)
    assert sum(found[1:]) >= 8, found


def test_a_hovering_intruder_stays_out_of_the_pipelines_static_map():
    """IntruderPipeline on ray-cast sweeps: the ownship flies at 2.5 m/s towards a Phantom-sized drone hovering
    25 m ahead, 0.3 m above its height (on the +1 deg beam from 23 m to 11.5 m). A drone-sized cluster clear of the
    ground never enters the delayed static map, so the hovering drone is tracked before the pass. (When the map took every point of each scan,
    the drone's returns from beyond the reporting range were in the map once it came in range: it was "static",
    first detected after the ownship had passed it, seed-7 encounter 27 of the LIDAR battery.)"""
    sim_lidar = pytest.importorskip("eval.sim.lidar")
    from eval.sim.raycast import FlatGround, MovingBox
    from eval.sim.scene import SceneBuilder
    from hw.rig import LidarModel
    from saa_perception.pipeline import IntruderPipeline

    hover = np.array([25.0, 0.3, 5.3])

    def pose(t):
        t = np.atleast_1d(t)
        return np.broadcast_to(np.eye(3), (t.size, 3, 3)), np.broadcast_to(hover, (t.size, 3)).copy()

    scene = SceneBuilder().build(FlatGround(0.0), seed=0,
                                 intruder=MovingBox(np.array([0.175, 0.175, 0.1]), pose, 5.0))
    model = LidarModel()
    pat = sim_lidar.sweep_pattern(model)
    pipe = IntruderPipeline(T_body_lidar=np.eye(4))
    rng = np.random.default_rng(4)

    def T_at(t):
        T = np.broadcast_to(np.eye(4), (np.size(t), 4, 4)).copy()
        T[:, :3, 3] = np.stack([2.5 * np.asarray(t), np.zeros(np.size(t)), np.full(np.size(t), 5.0)], 1)
        return T

    first = None
    for k in range(95):  # 9.5 s: the ownship closes to 1.25 m short of the drone
        t0 = 0.1 * k
        scan = sim_lidar.simulate_sweep(scene, pat, model, t0, int(t0 * 1e9), T_at, rng)
        step = pipe.step(scan, T_at(np.array([t0 + 0.05]))[0])
        near = [tr for tr in step.tracks if tr.confirmed and np.linalg.norm(tr.position_m - hover) < 0.5]
        if near and first is None:
            first = float(hover[0] - T_at(np.array([t0 + 0.1]))[0][0, 3])
        assert all(np.linalg.norm(d.position_world_m - hover) < 0.5 for d in step.detections)  # nothing else
    assert pipe.map.points.shape[0] > 1000  # the ground did go into the map
    assert np.min(np.linalg.norm(pipe.map.points - hover, axis=1)) > 1.0  # the drone did not
    assert first is not None and first >= 10.0, f"first confirmed track {first} m ahead"


def test_the_pipeline_refuses_an_out_of_order_scan_before_the_detector_or_map_take_it():
    from saa_perception.pipeline import IntruderPipeline
    from saa_perception.tracking import TrackingError

    pipe = IntruderPipeline(T_body_lidar=np.eye(4), map_delay_scans=0)
    s1, T1 = vlp16_scan((0, 0, 2), STREET, t_ns=2_000_000_000)
    pipe.step(s1, T1)
    n_map, n_scans = pipe.map.points.shape[0], pipe.detector._scan_index
    s0, T0 = vlp16_scan((5, 5, 2), STREET, t_ns=1_000_000_000)
    # before: the tracker refused it, but only after the detector's memory and the static map had taken the scan
    with pytest.raises(TrackingError, match=r"IntruderPipeline.step: scans out of time order: scan ending at "
                                            r"t_ns=\d+ is not after the previous scan's end at t_ns=\d+"):
        pipe.step(s0, T0)
    assert pipe.map.points.shape[0] == n_map and pipe.detector._scan_index == n_scans
    with pytest.raises(TrackingError, match="IntruderPipeline.step: expected a LidarScan, got ndarray"):
        pipe.step(s1.points_xyz, T1)  # before: AttributeError 't_end_ns'
    s2, T2 = vlp16_scan((0, 0, 2), STREET, t_ns=2_100_000_000, seed=1)
    assert pipe.step(s2, T2).t_ns == s2.t_end_ns


def test_the_pipeline_takes_a_nested_list_pose_and_refuses_a_bad_one_before_anything_changes():
    from saa_perception.pipeline import IntruderPipeline

    s1, T1 = vlp16_scan((0, 0, 2), STREET, t_ns=2_000_000_000)
    ref = IntruderPipeline(T_body_lidar=np.eye(4), map_delay_scans=0).step(s1, T1)
    pipe = IntruderPipeline(T_body_lidar=np.eye(4), map_delay_scans=0)
    with pytest.raises(DetectionError, match=r"intruder detection: T_world_lidar: expected shape \(4x4\), got \(3, 3\)"):
        pipe.step(s1, np.eye(3))
    assert pipe.map.points.shape[0] == 0 and pipe.detector._scan_index == 0
    # before: TypeError 'list indices must be integers or slices, not tuple' from the static map, after detection
    out = pipe.step(s1, np.asarray(T1).tolist())
    assert len(out.detections) == len(ref.detections) and pipe.map.points.shape[0] > 0


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        # before: one point per 0 m voxel collapsed the map to a single point (numpy divide/cast warnings)
        ("map_voxel_m", 0, "voxel_m must be a finite number of metres > 0, got 0"),
        ("map_voxel_m", float("nan"), "voxel_m must be a finite number of metres > 0, got nan"),
        ("map_radius_m", -1.0, r"radius_m must be a number of metres > 0 \(inf: no bound\), got -1.0"),  # was: empty
        ("map_delay_scans", 2.7, r"delay_scans must be an integer >= 0 \(scans\), got 2.7"),  # was: truncated to 2
        ("map_delay_scans", -1, "delay_scans must be an integer >= 0"),
        ("map_delay_scans", "x", "delay_scans must be an integer >= 0"),  # was int()'s ValueError
    ],
)
def test_the_pipelines_static_map_refuses_bad_parameters(option, value, message):
    from hw.errors import ConfigError
    from saa_perception.pipeline import DelayedStaticMap, IntruderPipeline

    with pytest.raises(ConfigError, match=f"DelayedStaticMap: {message}"):
        IntruderPipeline(T_body_lidar=np.eye(4), **{option: value})
    m = DelayedStaticMap(np.int64(0), 0.5, np.inf)
    m.add(np.array([[1.0, 0, 0], [1.1, 0, 0], [900.0, 0, 0]]), np.zeros(3))
    assert m.points.shape == (2, 3)
