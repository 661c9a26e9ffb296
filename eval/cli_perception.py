"""Perception commands: ``saa calib camera``, ``saa project-lidar`` and ``saa bench detect``.

Heavy imports (OpenCV, matplotlib, the simulator) stay inside the command bodies so that ``saa --help`` is fast.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer

calib_app = typer.Typer(help="Sensor calibration (camera intrinsics from chessboard images).", no_args_is_help=True)

# Thesis Table 5.1: range (m) up to which each drone was detected consistently by the VLP-16 (None: never).
THESIS_CONSISTENT_RANGE_M = {"phantom4": 6.5, "mavic": 4.2, "tello": None}


def _far_text(cloud) -> str:
    """", N beyond 10000 m dropped" for a PCD cloud that had points too far to be returns, else nothing."""
    from hw.camera_files import PCD_MAX_POINT_RANGE_M

    return f", {cloud.n_far} beyond {PCD_MAX_POINT_RANGE_M:g} m dropped" if cloud.n_far else ""


def _parse_size(text: str | None) -> tuple[int, int] | None:
    from hw.errors import ConfigError

    if text is None:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as err:
        raise ConfigError(f"--image-size: expected WIDTHxHEIGHT in pixels, e.g. 1920x1200, got {text!r}") from err
    if w <= 0 or h <= 0:
        raise ConfigError(f"--image-size: width and height must be positive, got {text!r}")
    return w, h


def _write_config(out: Path, cfg) -> None:
    from eval.config_files import write_model_yaml

    write_model_yaml(out / "perception_config.yaml", cfg)


def _load_config(path: Path | None):
    from eval.config_files import load_model_yaml
    from saa_perception.config import PerceptionConfig

    return load_model_yaml(PerceptionConfig, path)


# ---------------------------------------------------------------------- saa calib camera
def calib_camera(
    images: list[Path] = typer.Argument(..., help="Chessboard photos (all of one camera, same size)."),
    board: str = typer.Option(..., "--board", help="Inner corners COLSxROWS, e.g. 17x15."),
    square: float = typer.Option(..., "--square", help="Square edge in metres (any value if unknown: K is unaffected)."),
    out: Path = typer.Option(..., "--out", help="Output folder: intrinsics.yaml, reprojection_error.png, ..."),
    model: str = typer.Option(None, "--model", help="standard | rational | fisheye (default: config)."),
    detector: str = typer.Option(None, "--detector", help="sb | classic (default: config)."),
    distances: str = typer.Option(
        None, "--distances", help="Known camera-board distances (m), comma separated, in image order: Fig 5.6."
    ),
    config: Path = typer.Option(None, "--config", help="PerceptionConfig YAML."),
) -> None:
    """Calibrate a camera from chessboard images; write intrinsics YAML and the per-image error plot (Fig 5.5)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    from hw.camera_files import read_image, write_intrinsics_yaml
    from hw.errors import ConfigError
    from saa_perception.calibration import (
        BoardView,
        CalibrationError,
        calibrate_camera,
        detect_chessboard,
        linear_region,
        parse_board,
    )

    cfg = _load_config(config)
    upd = {k: v for k, v in (("model", model), ("detector", detector)) if v is not None}
    if upd:
        from eval.config_files import validate_model
        from saa_perception.config import CalibrationConfig

        calib = validate_model(CalibrationConfig, {**cfg.calibration.model_dump(), **upd}, "calib camera options")
        cfg = cfg.model_copy(update={"calibration": calib})
    if not (np.isfinite(square) and square > 0):
        raise ConfigError(f"--square: expected the square edge in metres > 0, got {square}")
    pattern = parse_board(board)
    known = None
    if distances is not None:
        try:
            known = np.array([float(v) for v in distances.split(",")])
        except ValueError as err:
            raise CalibrationError(f"--distances {distances!r}: expected comma-separated metres") from err
        if known.size != len(images):
            raise CalibrationError(f"--distances gives {known.size} values for {len(images)} images")
    views, size = [], None
    for i, p in enumerate(tqdm(images, desc="corners", unit="img", disable=None)):
        g = read_image(p, gray=True)
        if size is None:
            size = (g.shape[1], g.shape[0])
        elif (g.shape[1], g.shape[0]) != size:
            raise CalibrationError(f"{p}: image is {g.shape[1]}x{g.shape[0]}, the first was {size[0]}x{size[1]}")
        views.append(BoardView(i, detect_chessboard(g, pattern, cfg.calibration)))
    res = calibrate_camera(views, size, pattern, square, cfg.calibration)
    out.mkdir(parents=True, exist_ok=True)
    _write_config(out, cfg)
    names = [Path(images[i]).name for i in res.used]
    write_intrinsics_yaml(
        out / "intrinsics.yaml",
        res.intrinsics,
        res.rms_px,
        res.per_image_rms_px,
        extra={"images": names, "board_inner_corners": list(pattern), "square_m": square, "model": res.model},
    )
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.bar(range(len(names)), res.per_image_rms_px, color="tab:blue")
    ax.axhline(res.rms_px, color="tab:red", ls="--", label=f"overall RMS {res.rms_px:.3f} px")
    ax.set_xticks(range(len(names)), names, rotation=45, ha="right")
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title(f"Per-image reprojection error ({res.model} model, {pattern[0]}x{pattern[1]} corners)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "reprojection_error.png", dpi=120)
    plt.close(fig)

    con = Console()
    t = Table(title=f"camera calibration: {len(res.used)}/{len(images)} images used")
    for c in ("image", "RMS px", "board distance (scales with --square)"):
        t.add_column(c)
    dist = res.board_distance_m
    for n, e, d in zip(names, res.per_image_rms_px, dist, strict=True):
        t.add_row(n, f"{e:.3f}", f"{d:.3f} m")
    con.print(t)
    K = res.intrinsics.K
    con.print(f"overall RMS {res.rms_px:.4f} px; fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f};"
              f" dist {np.array2string(res.intrinsics.dist, precision=5)}")
    missing = [Path(images[v.index]).name for v in views if v.corners_px is None]
    if missing:
        con.print(f"board not found in: {', '.join(missing)}")
    if known is not None:
        lr = linear_region(known[res.used], dist, cfg.calibration.linear_tolerance)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(known[res.used], dist, "o", label="estimated")
        xs = np.linspace(known.min(), known.max(), 50)
        ax.plot(xs, lr.slope * xs + lr.intercept_m, "-", label=f"fit {lr.slope:.3f} d + {lr.intercept_m:.3f}")
        ax.axvspan(lr.lo_m, lr.hi_m, color="tab:green", alpha=0.15, label="linear region")
        ax.set_xlabel("known distance (m)")
        ax.set_ylabel("estimated distance (m)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "linear_region.png", dpi=120)
        plt.close(fig)
        con.print(f"linear region {lr.lo_m:.2f}-{lr.hi_m:.2f} m (slope {lr.slope:.4f}, tolerance "
                  f"{cfg.calibration.linear_tolerance:.0%})")
    con.print(f"wrote {out / 'intrinsics.yaml'}, {out / 'reprojection_error.png'}")


# ---------------------------------------------------------------------- saa project-lidar
def _rot_cam(axis: int, deg: float) -> np.ndarray:
    """4x4 rotation by ``deg`` about camera axis ``axis`` (0 = x: pitch, 1 = y: yaw, 2 = z: roll)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = ((1, 2), (0, 2), (0, 1))[axis]
    R = np.eye(4)
    R[i, i] = R[j, j] = c
    R[i, j], R[j, i] = -s, s
    return R


def project_lidar(
    pcd: Path = typer.Option(..., "--pcd", help="LIDAR cloud (.pcd, ascii or binary)."),
    image: Path = typer.Option(..., "--image", help="The matching camera image."),
    intrinsics: Path = typer.Option(..., "--intrinsics", help="Camera intrinsics (.json SensorsCalibration or .yaml)."),
    extrinsic: Path = typer.Option(..., "--extrinsic", help="LIDAR-to-camera extrinsic .json (T_cam_lidar)."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    image_size: str = typer.Option(
        None, "--image-size", help="WIDTHxHEIGHT the intrinsics hold for, when the file's own size is wrong."
    ),
    config: Path = typer.Option(None, "--config", help="PerceptionConfig YAML."),
) -> None:
    """Project a LIDAR cloud into its camera image with both models; write overlays and the coloured cloud, and
    check the extrinsic by how well depth edges meet image edges (against it rotated by 3 deg)."""
    from rich.console import Console

    from hw.camera_files import (
        read_extrinsic_json,
        read_image,
        read_intrinsics_fields,
        read_pcd,
        write_image,
        write_ply,
    )
    from hw.errors import ReaderError
    from saa_perception.fusion import (
        CameraIntrinsics,
        ProjectionError,
        SphericalFovModel,
        colorize_points,
        edge_alignment,
        overlay_points,
        project_pinhole,
        transform_points,
    )

    cfg = _load_config(config)
    size = _parse_size(image_size)  # options first, before any file is read
    con = Console()
    cloud = read_pcd(pcd)
    if cloud.points_xyz.shape[0] == 0:
        raise ReaderError(f"{pcd}: no finite point to project ({cloud.n_dropped} non-finite point(s) dropped"
                          f"{_far_text(cloud)})")
    img = read_image(image)
    try:
        intr = CameraIntrinsics(**read_intrinsics_fields(intrinsics, size))
    except ProjectionError as err:
        raise ReaderError(f"{intrinsics}: {err}") from err
    intr.check_image(img, f"{image}")  # a wrong size is an error: pass --image-size to say which size K holds for
    T = read_extrinsic_json(extrinsic)
    pc = transform_points(T, cloud.points_xyz)
    proj = project_pinhole(pc, intr, cfg.fusion)
    sph = SphericalFovModel.matched_to(intr).project(pc, cfg.fusion.min_depth_m)
    if proj.n_valid == 0:
        # overlays and an edge score of nothing would look like a result
        raise ProjectionError(
            f"none of the {pc.shape[0]} points of {pcd} projects into the {intr.width_px}x{intr.height_px} image with "
            f"{intrinsics} and {extrinsic} (spherical model: {sph.n_valid}); check the extrinsic and the distortion"
        )
    out.mkdir(parents=True, exist_ok=True)
    _write_config(out, cfg)
    write_image(out / "overlay_pinhole.png", overlay_points(img, proj, intr))
    write_image(out / "overlay_spherical.png", overlay_points(img, sph, intr))
    bgr = colorize_points(img, proj, intr)
    write_ply(out / "colored_cloud.ply", cloud.points_xyz[proj.valid], bgr[proj.valid][:, ::-1])
    both = proj.valid & sph.valid
    diff = np.linalg.norm(proj.uv[both] - sph.uv[both], axis=1)
    off = np.degrees(np.arctan2(np.linalg.norm(pc[both, :2], axis=1), pc[both, 2]))
    central = off < 5.0
    score = edge_alignment(img, proj)
    perturbed = {}
    for axis, name in ((0, "pitch"), (1, "yaw"), (2, "roll")):
        for deg in (-3.0, 3.0):
            perturbed[f"{name} {deg:+g} deg"] = edge_alignment(
                img, project_pinhole(transform_points(_rot_cam(axis, deg) @ T, cloud.points_xyz), intr, cfg.fusion)
            )
    con.print(f"{cloud.points_xyz.shape[0]} points ({cloud.n_dropped} non-finite dropped{_far_text(cloud)}); "
              f"pinhole: {proj.n_valid} in"
              f" the {intr.width_px}x{intr.height_px} image, spherical: {sph.n_valid}")
    if central.any():
        con.print(f"models agree within 5 deg of the axis: median {np.median(diff[central]):.2f} px,"
                  f" max {diff[central].max():.2f} px ({int(central.sum())} points); over the whole image median"
                  f" {np.median(diff):.1f} px, max {diff.max():.1f} px")
    def fmt(v: float) -> str:
        return f"{v:.1f}" if np.isfinite(v) else "n/a (no depth edge)"

    con.print(f"edge alignment (mean |dI/du| at depth edges, higher is better): {fmt(score)} with the extrinsic; "
              + ", ".join(f"{k}: {fmt(v)}" for k, v in perturbed.items()))
    con.print(f"wrote {out}/overlay_pinhole.png, overlay_spherical.png, colored_cloud.ply")


# ---------------------------------------------------------------------- saa bench detect
def _sim_available() -> bool:
    try:
        import eval.sim.lidar  # noqa: F401
        import eval.sim.scene  # noqa: F401
    except ImportError:
        return False
    return True


def _static_pose_fn(T: np.ndarray):
    return lambda t: np.broadcast_to(T, (np.size(t), 4, 4))


def _measured_pd(cfg, targets: dict, ranges: list[float], trials: int, seed: int) -> dict[str, list[float]]:
    """Pd of this detector on ray-cast VLP-16 sweeps: target at a random azimuth and elevation in the field of view
    (as the model's Monte Carlo draws it), an open field with a few buildings beyond 25 m, sensor 8 m up."""
    from eval.sim.lidar import simulate_sweep, sweep_pattern
    from eval.sim.raycast import FlatGround, MovingBox
    from eval.sim.scene import SceneBuilder
    from hw.rig import LidarModel
    from saa_perception.detection import IntruderDetector

    rng = np.random.default_rng(seed)
    # Per-scan Pd, as the model and the thesis table count it: no two-scan confirmation.
    cfg = cfg.model_copy(update={"detection": cfg.detection.model_copy(update={"confirm_scans": 1})})
    model = LidarModel()
    pat = sweep_pattern(model)
    sensor = np.array([0.0, 0.0, 8.0])
    T = np.eye(4)
    T[:3, 3] = sensor
    sb = SceneBuilder()
    for ang in np.linspace(0, 2 * np.pi, 6, endpoint=False):
        c = 32.0 * np.array([np.cos(ang), np.sin(ang)])
        sb.box((c[0], c[1], 6.0), (5.0, 5.0, 6.0), yaw=float(ang))
    out = {}
    for name, (span, height) in targets.items():
        det = IntruderDetector(cfg, T_body_lidar=np.eye(4))
        row = []
        for r in ranges:
            hits = 0
            for _ in range(trials):
                az = rng.uniform(-np.pi, np.pi)
                el = np.radians(rng.uniform(model.elevations_deg[0], model.elevations_deg[-1]))
                pos = sensor + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
                yaw = rng.uniform(0, np.pi)
                Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1.0]])
                box = MovingBox(
                    half=np.array([span / 2, span / 2, height / 2]),
                    pose_fn=lambda t, R=Rz, p=pos: (np.broadcast_to(R, (np.size(t), 3, 3)),
                                                    np.broadcast_to(p, (np.size(t), 3))),
                    max_speed_mps=0.0,
                )
                scene = sb.build(FlatGround(0.0), seed=1, intruder=box)
                scan = simulate_sweep(scene, pat, model, 0.0, 0, _static_pose_fn(T), rng)
                ds = det.detect(scan, T)
                if any(np.linalg.norm(d.position_world_m - pos) < 0.5 for d in ds):
                    hits += 1
            row.append(hits / trials)
        out[name] = row
    return out


def _city_scans(n: int, seed: int):
    """VLP-16 sweeps along a street of the simulator's city, 5-12 m up (poses and scans)."""
    from eval.sim.config import CityConfig
    from eval.sim.lidar import simulate_sweep, sweep_pattern
    from eval.sim.raycast import FlatGround
    from eval.sim.scene import build_city
    from hw.rig import LidarModel

    rng = np.random.default_rng(seed)
    city = build_city(CityConfig(blocks_x=4, blocks_y=4), rng)
    scene = city.builder.build(FlatGround(0.0), seed=seed)
    model = LidarModel()
    pat = sweep_pattern(model)
    y = float(city.ys[1])
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, 3] = (city.xs[0] + 10.0 + 4.0 * k, y + rng.uniform(-3, 3), rng.uniform(5.0, 12.0))
        out.append((T, simulate_sweep(scene, pat, model, 0.1 * k, int(1e8) * k, _static_pose_fn(T), rng)))
    return out


def _kitti_scans(kitti: Path):
    """The 10 real KITTI scans with their ground-truth poses as T_world_velo (world = the first velodyne frame)."""
    from hw.errors import ReaderError
    from hw.kitti import read_kitti_bin, read_kitti_poses
    from hw.records import LidarScan

    vel = sorted((kitti / "velodyne_first10").glob("*.bin"))
    if not vel:
        raise ReaderError(f"{kitti / 'velodyne_first10'}: no .bin scans (the kitti00 folder's first 10 scans)")
    poses = kitti / "KITTI_00_gt_poses_evo.txt"
    if not poses.is_file():
        raise FileNotFoundError(f"--kitti: {poses} not found")
    gt = read_kitti_poses(poses)[: len(vel), :3].reshape(-1, 12)  # rotation-checked; errors name file and line
    if gt.shape[0] < len(vel):
        raise ReaderError(f"{poses}: {gt.shape[0]} poses for {len(vel)} scans in velodyne_first10")
    # Velodyne -> camera 0: the calibration's Tr when the file has it; the shared copy holds only P0..P3, so the
    # nominal axis permutation (velo x forward = cam z, y left = -cam x, z up = -cam y) stands in. Its ~0.3 m and
    # sub-degree differences from the true Tr move these 1 s of nearly straight driving by centimetres.
    tr = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    calib = kitti / "calib_odometry_seq00.txt"
    if calib.exists():
        for line in calib.read_text().splitlines():
            if line.startswith("Tr:"):
                tr = np.r_[np.array(line.split()[1:], float).reshape(3, 4), [[0, 0, 0, 1.0]]]
    out = []
    for k, f in enumerate(vel):
        a, _ = read_kitti_bin(f)  # a scan cut short is an error naming it; damaged points are left out
        if a.shape[0] == 0:
            raise ReaderError(f"{f}: no undamaged point in the scan")
        P = np.r_[gt[k].reshape(3, 4), [[0, 0, 0, 1.0]]]
        T = np.linalg.inv(tr) @ P @ tr
        U, _, Vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = U @ Vt  # the text file's 6-digit rotations are orthonormal only to ~1e-6
        n = a.shape[0]
        scan = LidarScan(int(k * 1e8), a[:, :3].astype(np.float64), np.zeros(n, np.int64),
                         a[:, 3] * 255.0, np.zeros(n, np.uint16))
        out.append((T, scan))
    return out


def kitti_false_detections(
    kitti: Path, cfg, confirm_scans: int, map_delay_scans: int = 1, scans: list | None = None
) -> tuple[list[int], list[float], object]:
    """Detections per scan on the 10 real KITTI scans (a street, no drone), as the detector runs on the drone: with
    the static map the pipeline keeps (what the detector judged static in earlier scans, in world, one point per
    0.2 m voxel, from the scans at least ``map_delay_scans`` old) and the own vehicle excluded (3 m: the car's bonnet is
    2.7 m ahead of the scanner). Returns the counts,
    the wall time per scan (s) and the last detector (its ``last`` diagnostics)."""
    import time

    from saa_perception.detection import IntruderDetector
    from saa_perception.pipeline import DelayedStaticMap

    d = cfg.detection.model_copy(update={"min_range_m": max(cfg.detection.min_range_m, 3.0),
                                         "confirm_scans": confirm_scans})
    det = IntruderDetector(cfg.model_copy(update={"detection": d}), T_body_lidar=np.eye(4))
    # DelayedStaticMap's delay counts the scans held back after the newest; "at least N old" holds back N - 1
    smap = DelayedStaticMap(delay_scans=max(map_delay_scans - 1, 0), voxel_m=0.2, radius_m=np.inf)
    counts, times = [], []
    for T, scan in scans if scans is not None else _kitti_scans(kitti):
        w0 = time.perf_counter()
        counts.append(len(det.detect(scan, T, static_map_world=smap.points if smap.points.shape[0] else None)))
        times.append(time.perf_counter() - w0)
        smap.add(det.last.static_world, T[:3, 3])
    return counts, times, det


def sim_flight_detection(
    duration_s: float, seed: int, cfg, use_map: bool = True, map_delay_scans: int = 10, map_radius_m: float = 40.0
):
    """Run the detector on a simulated flight with an intruder (``eval.sim.flight``). Per sweep: (t_s, range of the
    intruder m, returns from it in the sweep, detected, false detections). The pipeline's static map (what the
    detector judged static) is kept from the sweeps at least ``map_delay_scans`` old (within ``map_radius_m`` of the
    ownship) when ``use_map`` (see :mod:`saa_perception.pipeline`)."""
    from eval.sim.config import FlightConfig
    from eval.sim.flight import plan_flight, simulate_flight
    from hw.records import LidarScan
    from saa_perception.detection import IntruderDetector
    from saa_perception.pipeline import DelayedStaticMap

    fc = FlightConfig(duration_s=duration_s, seed=seed, imu_rate_hz=50.0)
    plan = plan_flight(fc)
    det = IntruderDetector(cfg, T_body_lidar=fc.rig.T_body_lidar)
    half = np.array([fc.intruder_cfg.span_m, fc.intruder_cfg.span_m, fc.intruder_cfg.height_m]) / 2
    smap = DelayedStaticMap(delay_scans=max(map_delay_scans - 1, 0), voxel_m=0.2, radius_m=map_radius_m)
    rows = []
    for rec in simulate_flight(fc, plan):
        if not isinstance(rec, LidarScan) or rec.n_points == 0:
            continue
        tm = (rec.t_ns - fc.start_time_ns) * 1e-9 + 0.05  # mid-sweep pose and intruder position
        T = plan.T_world_lidar(np.array([tm]))[0]
        ds = det.detect(rec, T, static_map_world=smap.points if (use_map and smap.points.shape[0]) else None)
        R, p = plan.intruder_pose_fn(np.array([tm]))
        pw = rec.points_xyz @ T[:3, :3].T + T[:3, 3]
        local = np.abs((pw - p[0]) @ R[0])  # in the intruder's box frame
        n_ret = int(np.all(local <= half + 0.1, axis=1).sum())
        hit = [d for d in ds if np.linalg.norm(d.position_world_m - p[0]) < 0.6]
        rows.append((tm, float(np.linalg.norm(p[0] - T[:3, 3])), n_ret, bool(hit), len(ds) - len(hit)))
        if use_map:
            smap.add(det.last.static_world, T[:3, 3])
    return np.array(rows, dtype=float).reshape(-1, 5)


def bench_detect(
    scans: int = typer.Option(20, "--scans", help="Simulated city sweeps timed."),
    flight_s: float = typer.Option(20.0, "--flight-s", help="Simulated flight with an intruder (s; 0: skip)."),
    flight_seed: int = typer.Option(1, "--flight-seed", min=0, help="Seed of that flight (1: several close passes)."),
    trials: int = typer.Option(10, "--trials", help="Ray-cast sweeps per target and range for the measured Pd."),
    kitti: Path = typer.Option(None, "--kitti", help="kitti00 folder: false detections on the 10 real scans."),
    seed: int = typer.Option(3, "--seed", min=0),
    config: Path = typer.Option(None, "--config", help="PerceptionConfig YAML."),
) -> None:
    """Pd vs range (VLP-16 model, thesis Table 5.1, this detector on ray-cast sweeps) and the time per scan of
    segmentation + detection against a per-voxel Python-loop plane fit measured in the same run."""
    import time

    from rich.console import Console
    from rich.table import Table

    from hw.errors import ConfigError
    from saa_perception.detection import IntruderDetector
    from saa_perception.segmentation import VoxelSegmenter, voxel_planes_loop

    for flag, val in (("--scans", scans), ("--trials", trials)):
        if val < 0 or (flag == "--scans" and val == 0):
            raise ConfigError(f"{flag}: expected a count {'>= 1' if flag == '--scans' else '>= 0'}, got {val}")
    if not (np.isfinite(flight_s) and flight_s >= 0):
        raise ConfigError(f"--flight-s: expected seconds >= 0, got {flight_s}")
    if kitti is not None and not kitti.is_dir():
        raise FileNotFoundError(f"--kitti: KITTI folder not found: {kitti}")
    kitti_scans = _kitti_scans(kitti) if kitti is not None else None  # read (and checked) before the timed work

    cfg = _load_config(config)
    con = Console()
    ranges = [2.0, 3.0, 4.0, 5.0, 6.0, 6.5, 7.0, 8.0, 10.0, 12.0]
    sizes = {"phantom4": (0.35, 0.196), "mavic": (0.335, 0.083), "tello": (0.098, 0.041)}
    try:
        from saa_perception.detection_model import DetectionModel

        dm = DetectionModel()
        table = dm.pd_table(ranges)
        sizes = {k: (dm.target(k).span_m, dm.target(k).height_m) for k in sizes}
    except ImportError:
        table = None
        con.print("saa_perception.detection_model is not available: no model Pd column")
    measured = None
    if _sim_available() and trials > 0:
        t0 = time.perf_counter()
        measured = _measured_pd(cfg, sizes, ranges, trials, seed)
        con.print(f"measured Pd: {trials} ray-cast sweeps per cell in {time.perf_counter() - t0:.0f} s")
    elif trials > 0:
        con.print("eval.sim is not available: no measured Pd")
    t = Table(title="Detection probability per scan vs range (VLP-16)")
    t.add_column("range m")
    for name in sizes:
        if table is not None:
            t.add_column(f"{name} model")
        if measured is not None:
            t.add_column(f"{name} measured")
    for i, r in enumerate(ranges):
        row = [f"{r:g}"]
        for name in sizes:
            if table is not None:
                row.append(f"{table[name][i]:.2f}")
            if measured is not None:
                row.append(f"{measured[name][i]:.2f}")
        t.add_row(*row)
    con.print(t)
    con.print("thesis Table 5.1 (consistent detection up to): "
              + ", ".join(f"{k} {'never' if v is None else f'{v} m'}" for k, v in THESIS_CONSISTENT_RANGE_M.items()))

    if not _sim_available():
        con.print("eval.sim is not available: no timing")
        return
    data = _city_scans(scans, seed)
    det = IntruderDetector(cfg, T_body_lidar=np.eye(4))
    seg = VoxelSegmenter(cfg.segmentation)
    wall, cpu, fit_wall, loop_wall, n_det = [], [], [], [], 0
    for T, scan in data:
        w0, c0 = time.perf_counter(), time.process_time()
        n_det += len(det.detect(scan, T))
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        pw = scan.points_xyz @ T[:3, :3].T + T[:3, 3]
        w0 = time.perf_counter()
        seg._octree(pw)
        fit_wall.append(time.perf_counter() - w0)
        w0 = time.perf_counter()
        voxel_planes_loop(pw, cfg.segmentation.voxel_size_m)
        loop_wall.append(time.perf_counter() - w0)
    npts = int(np.median([s.n_points for _, s in data]))
    med, loop, fit = (float(np.median(x)) * 1e3 for x in (wall, loop_wall, fit_wall))
    t = Table(title=f"time per VLP-16 scan (median of {len(data)}, {npts} points)")
    for c in ("what", "ms", "ratio to loop"):
        t.add_column(c)
    t.add_row("segmentation + detection (wall)", f"{med:.1f}", f"{loop / med:.2f}x faster")
    t.add_row("segmentation + detection (CPU)", f"{np.median(cpu) * 1e3:.1f}", "")
    t.add_row("vectorised voxel + octree plane fit", f"{fit:.1f}", f"{loop / fit:.1f}x faster")
    t.add_row("baseline: per-voxel Python-loop plane fit (1 m)", f"{loop:.1f}", "1")
    con.print(t)
    import os

    cpu_med = float(np.median(cpu)) * 1e3
    con.print(f"target <= 20 ms median: wall {med:.1f} ms {'met' if med <= 20.0 else 'NOT met'}, CPU {cpu_med:.1f} ms"
              f" {'met' if cpu_med <= 20.0 else 'NOT met'} (load average {os.getloadavg()[0]:.1f} on"
              f" {os.cpu_count()} cores: wall time includes waiting for a core); detections on intruder-free city"
              f" sweeps: {n_det} in {len(data)} scans")
    if flight_s > 0:
        w0 = time.perf_counter()
        rows = sim_flight_detection(flight_s, flight_seed, cfg)
        t = Table(title=f"simulated flight with an intruder ({flight_s:g} s, seed {flight_seed}, {len(rows)} sweeps)")
        for c in ("intruder range m", "sweeps", "visible (>= 5 returns)", "detected | visible", "detected | all"):
            t.add_column(c)
        vis = rows[:, 2] >= 5
        for lo, hi in ((0, 3), (3, 5), (5, 7), (7, 10), (10, 15), (15, 1e9)):
            m = (rows[:, 1] >= lo) & (rows[:, 1] < hi)
            if m.any():
                mv = m & vis
                t.add_row(f"{lo:g}-{hi:g}" if hi < 1e9 else f">{lo:g}", str(int(m.sum())), str(int(mv.sum())),
                          f"{rows[mv, 3].mean():.2f}" if mv.any() else "-", f"{rows[m, 3].mean():.2f}")
        con.print(t)
        con.print(f"false detections: {int(rows[:, 4].sum())} in {len(rows)} sweeps "
                  f"({time.perf_counter() - w0:.0f} s to simulate and detect)")
    if kitti is not None:
        for confirm in (1, 2):
            fp, times, kd = kitti_false_detections(kitti, cfg, confirm, scans=kitti_scans)
            seg0 = kd.last.segmentation
            g = seg0.ground_region()
            con.print(f"KITTI 10 real scans (no drone), confirm_scans={confirm}: false detections per scan {fp} "
                      f"(mean {np.mean(fp):.2f}); {np.median(times) * 1e3:.0f} ms median per HDL-64 scan; last scan:"
                      f" ground {'found' if g is not None else 'not found'}, {len(seg0.vertical_regions())} vertical"
                      f" planes")


def register(app: typer.Typer) -> None:
    from eval.cli_bench import bench_app

    calib_app.command("camera")(calib_camera)
    app.add_typer(calib_app, name="calib")
    app.command("project-lidar")(project_lidar)
    bench_app.command("detect")(bench_detect)
