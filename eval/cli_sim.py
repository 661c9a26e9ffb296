"""``saa sim ...``: simulated sensor-suite flights and the KITTI replay; ``saa bench sim``: simulator speed."""

from __future__ import annotations

from pathlib import Path

import typer

sim_app = typer.Typer(help="Simulate recordings (flight over a generated city, KITTI replay).", no_args_is_help=True)

TOPICS = {
    "lidar": "/velodyne_points",
    "imu": "/imu/data",
    "gnss": "/gnss/fix",
    "body": "/truth/body",
    "intruder": "/truth/intruder",
    "camera": "/camera/image_raw",
}
STRESS_NAMES = {"spins": "spins", "blackout": "blackout", "feature-poor": "feature_poor", "feature_poor": "feature_poor"}


def topic_of(rec) -> str:
    """The bag topic of a simulator record."""
    from hw.records import CameraFrame, GnssFix, ImuSample, LidarScan, PoseStamped

    if isinstance(rec, LidarScan):
        return TOPICS["lidar"]
    if isinstance(rec, ImuSample):
        return TOPICS["imu"]
    if isinstance(rec, GnssFix):
        return TOPICS["gnss"]
    if isinstance(rec, CameraFrame):
        return TOPICS["camera"]
    if isinstance(rec, PoseStamped):
        return TOPICS["intruder"] if rec.child_frame == "intruder" else TOPICS["body"]
    raise TypeError(f"not a simulator record: {type(rec).__name__}")


def parse_stress(text: str | None) -> dict[str, bool]:
    """``"spins,blackout,feature-poor"`` -> StressConfig flags; unknown names raise ConfigError."""
    from hw.errors import ConfigError

    out: dict[str, bool] = {}
    for part in (text or "").split(","):
        name = part.strip().lower()
        if not name:
            continue
        if name not in STRESS_NAMES:
            raise ConfigError(f"--stress: unknown segment '{name}' (known: spins, blackout, feature-poor)")
        out[STRESS_NAMES[name]] = True
    return out


RIG_TOPIC = "/saa/rig"


def write_records(
    out: Path, records, total_s: float, t0_ns: int, storage: str = "mcap", camera_jpeg: bool = False,
    T_body_lidar=None,
    imu_noise=None,
):
    """Write simulator records into a ROS 2 bag with a progress bar over simulated time.

    T_body_lidar: the LIDAR mounting the simulation used, written once on ``/saa/rig`` (JSON) so that the
    evaluation localizes with the same extrinsic (the KITTI replay mounts the VLP-16 where KITTI's HDL-64E was);
    imu_noise: the IMU's noise model when it is not the rig's VN200 (the KITTI replay's OXTS), on the same message.

    Returns (counts per topic, simulated span in s, path length of the body truth in m)."""
    import numpy as np
    from tqdm import tqdm

    from hw.bag_writer import BagWriter

    counts: dict[str, int] = {}
    last_p = None
    path_len = 0.0
    first_ns = last_ns = None
    with BagWriter(out, storage=storage, image_format="jpeg" if camera_jpeg else "raw") as bag, tqdm(
        total=round(total_s, 1), unit="sim s", desc=f"writing {out.name}", leave=False, disable=None
    ) as bar:
        shown = 0.0
        if T_body_lidar is not None:
            rig = {"T_body_lidar": np.asarray(T_body_lidar, float).tolist()}
            if imu_noise is not None:
                rig["imu_noise"] = imu_noise.model_dump()
            bag.write_json(RIG_TOPIC, t0_ns, rig)
        for rec in records:
            topic = topic_of(rec)
            bag.write(topic, rec)
            counts[topic] = counts.get(topic, 0) + 1
            first_ns = rec.t_ns if first_ns is None else first_ns
            last_ns = rec.t_ns
            if topic == TOPICS["body"]:
                p = rec.position_m
                if last_p is not None:
                    path_len += float(np.linalg.norm(p - last_p))
                last_p = p
            now = round((rec.t_ns - t0_ns) * 1e-9, 1)
            if now > shown:
                bar.update(now - shown)
                shown = now
    span = 0.0 if first_ns is None else (last_ns - first_ns) * 1e-9
    return counts, span, path_len


def _summary(title: str, out: Path, counts: dict[str, int], span_s: float, path_m: float, wall_s: float,
             extra: dict[str, str] | None = None) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    table.add_column("topic")
    table.add_column("messages", justify="right")
    for t, n in counts.items():
        table.add_row(t, str(n))
    con = Console()
    con.print(table)
    con.print(f"bag: {out}")
    con.print(
        f"simulated {span_s:.1f} s, path length {path_m:.0f} m, wall time {wall_s:.1f} s "
        f"({wall_s / max(span_s, 1e-9):.3f} x real time)"
    )
    for k, v in (extra or {}).items():
        con.print(f"{k}: {v}")


@sim_app.command("flight")
def flight(
    out: Path = typer.Option(..., "--out", help="Bag folder to create (must not exist)."),
    seed: int = typer.Option(None, "--seed", min=0, help="Random seed, >= 0 (default 0)."),
    duration: float = typer.Option(None, "--duration", help="Flight duration, s (default 60)."),
    intruder: bool = typer.Option(None, "--intruder/--no-intruder", help="Intruder drone (default on)."),
    camera: bool = typer.Option(None, "--camera/--no-camera", help="Render 640x360 images at 5 Hz (default off)."),
    stress: str = typer.Option("", "--stress", help="Comma-separated: spins, blackout, feature-poor."),
    imu_rate: float = typer.Option(None, "--imu-rate", help="IMU rate, Hz (default 200, up to 800)."),
    config: Path = typer.Option(None, "--config", help="FlightConfig YAML; options given on the line override it."),
    storage: str = typer.Option("mcap", "--storage", help="mcap or sqlite3."),
) -> None:
    """Simulate a hexacopter flight over a generated city and write it as a ROS 2 bag."""
    import time

    from eval.config_files import read_yaml_mapping, validate_model, write_model_yaml
    from eval.sim import FlightConfig, plan_flight, simulate_flight
    from hw.errors import ConfigError

    base = read_yaml_mapping(config, "FlightConfig") if config is not None else {}
    st = base.get("stress") or {}
    if not isinstance(st, dict):
        raise ConfigError(f"{config}: stress: expected a mapping of flags (spins, blackout, feature_poor)")
    st = dict(st)
    st.update(parse_stress(stress))
    base["stress"] = st
    given = {"seed": seed, "duration_s": duration, "intruder": intruder, "camera": camera, "imu_rate_hz": imu_rate}
    base.update({k: v for k, v in given.items() if v is not None})
    cfg = validate_model(FlightConfig, base, "flight config" if config is None else f"{config}: flight config")
    t = time.perf_counter()
    plan = plan_flight(cfg)
    counts, span, path_m = write_records(
        out, simulate_flight(cfg, plan), cfg.duration_s, cfg.start_time_ns, storage, T_body_lidar=cfg.rig.T_body_lidar
    )
    wall = time.perf_counter() - t
    write_model_yaml(out / "sim_config.yaml", cfg)
    segs = {k: f"{a:.1f}-{b:.1f} s" for k, (a, b) in plan.segments.items()}
    _summary("saa sim flight", out, counts, span, path_m, wall, {"stress segments": str(segs or "none")})


@sim_app.command("kitti-replay")
def kitti_replay(
    kitti: Path = typer.Option(..., "--kitti", help="The kitti00 folder (KittiEquivBiasedImu.txt, poses, calib)."),
    out: Path = typer.Option(..., "--out", help="Bag folder to create (must not exist)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the street scene and the LIDAR noise (>= 0)."),
    duration: float = typer.Option(None, "--duration", help="Replay only the first S seconds of the truth."),
    storage: str = typer.Option("mcap", "--storage", help="mcap or sqlite3."),
) -> None:
    """Real KITTI IMU/GPS and truth motion with VLP-16 scans ray-cast from a street scene along the real path."""
    import time

    from eval.config_files import validate_model, write_model_yaml
    from eval.sim.kitti_replay import KittiReplayConfig, plan_kitti_replay, simulate_kitti_replay

    cfg = validate_model(KittiReplayConfig, {"seed": seed, "duration_s": duration}, "kitti-replay options")
    t = time.perf_counter()
    plan = plan_kitti_replay(kitti, cfg)
    counts, span, _ = write_records(
        out, simulate_kitti_replay(plan), plan.duration_s + 2.0, plan.t0_ns - 2_000_000_000, storage,
        T_body_lidar=plan.T_body_lidar, imu_noise=plan.imu_noise,
    )
    wall = time.perf_counter() - t
    write_model_yaml(out / "sim_config.yaml", cfg)
    _summary("saa sim kitti-replay", out, counts, span, plan.path_length_m, wall, plan.notes)


def bench_sim(
    duration: float = typer.Option(10.0, "--duration", help="Simulated seconds to time."),
    seed: int = typer.Option(0, "--seed", min=0),
    camera: bool = typer.Option(False, "--camera/--no-camera"),
    naive_rays: int = typer.Option(300, "--naive-rays", help="Rays for the per-ray baseline sample."),
) -> None:
    """Simulator speed: seconds per simulated second, and the vectorised caster against a per-ray baseline.

    Wall and process CPU time are both printed: on a shared machine the CPU time is what an idle core would take."""
    import os
    import time

    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from eval.config_files import validate_model
    from eval.sim import FlightConfig, plan_flight, simulate_flight
    from eval.sim.lidar import sweep_pattern

    cfg = validate_model(FlightConfig, {"seed": seed, "duration_s": duration, "camera": camera}, "bench sim options")
    t = time.perf_counter()
    plan = plan_flight(cfg)
    t_plan = time.perf_counter() - t
    n_scans = 0
    t, c = time.perf_counter(), time.process_time()
    for rec in simulate_flight(cfg, plan):
        n_scans += type(rec).__name__ == "LidarScan"
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    # Caster alone on full sweeps from the middle of the flight, then the per-ray baseline on a sample of them.
    pat = sweep_pattern(cfg.rig.lidar)
    tm = min(duration / 2, duration - 0.2)
    T = plan.T_world_lidar(np.array([tm]))[0]
    d = pat.dir_lidar @ T[:3, :3].T
    o = np.broadcast_to(T[:3, 3], d.shape)
    ts = np.full(len(d), tm)
    reps = 5
    t = time.perf_counter()
    for _ in range(reps):
        fast = plan.scene.raycast_hits(o, d, ts, cfg.rig.lidar.max_range_m)
    per_ray_fast = (time.perf_counter() - t) / reps / len(d)
    idx = np.random.default_rng(0).choice(len(d), size=min(naive_rays, len(d)), replace=False)
    t = time.perf_counter()
    slow = plan.scene.raycast_hits(o[idx], d[idx], ts[idx], cfg.rig.lidar.max_range_m, naive=True)
    per_ray_naive = (time.perf_counter() - t) / len(idx)
    agree = bool(np.array_equal(slow.object_id, fast.object_id[idx]))
    table = Table(title=f"saa bench sim (seed {seed}, {duration:.0f} s, camera {'on' if camera else 'off'})")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_row("planning (city, route, intruder)", f"{t_plan:.3f} s")
    table.add_row("simulation wall time", f"{wall:.2f} s for {duration:.1f} sim s ({n_scans} sweeps)")
    table.add_row("seconds per simulated second", f"{wall / duration:.3f} wall, {cpu / duration:.3f} CPU")
    table.add_row("speed vs real time", f"{duration / wall:.2f} x faster (wall), {duration / cpu:.2f} x (CPU)")
    table.add_row("load average (1 min, shared machine)", f"{os.getloadavg()[0]:.1f}")
    table.add_row("vectorised caster, per ray", f"{per_ray_fast * 1e6:.2f} us ({len(d)} rays x {reps})")
    table.add_row("naive per-ray loop, per ray", f"{per_ray_naive * 1e6:.1f} us ({len(idx)} rays)")
    table.add_row("speed-up over naive", f"{per_ray_naive / per_ray_fast:.0f} x")
    table.add_row("naive and vectorised agree (ids)", str(agree))
    table.add_row("scene objects", str(plan.scene.n_objects))
    Console().print(table)


def register(app: typer.Typer) -> None:
    from eval.cli_bench import bench_app

    bench_app.command("sim")(bench_sim)
    app.add_typer(sim_app, name="sim")
