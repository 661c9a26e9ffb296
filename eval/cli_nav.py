"""``saa localize RECORDING --out FILE.tum`` (a quick localization run) and ``saa bench nav RECORDING`` (fused vs
KISS-ICP-only on the same scans in one run: latency, throughput, ATE, and resident-memory growth over a long run).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import typer

from eval.cli_bench import bench_app


def _load_nav_config(config: Path | None):
    """NavConfig from an optional YAML file (defaults: the thesis rig): the root configuration that drives every
    command (``saa config show``; its nav section with the top-level rig), or a nav section alone. Errors are one line
    naming the file and the fields."""
    from eval.config import SaaConfig, config_from_mapping
    from eval.config_files import read_yaml_mapping, validate_model
    from saa_nav import NavConfig

    if config is None:
        return NavConfig()
    data = read_yaml_mapping(config, "config")
    if set(data) & (set(SaaConfig.model_fields) - set(NavConfig.model_fields)):  # nav, perception, ..., live
        return config_from_mapping(data, str(config)).nav
    return validate_model(NavConfig, data, f"{config}: invalid nav config")


def _nav_config(nav_cfg, rec):
    """The NavConfig with the recording's own LIDAR mounting when it carries one (KITTI's calibration, a simulated
    bag's ``/saa/rig``), exactly as ``saa eval-traj`` does."""
    from eval.eval_traj import _nav_config_for

    return _nav_config_for(rec, nav_cfg)


def _write_tum(path: Path, states, option: str = "--out") -> None:
    """TUM trajectory: ``t_s x y z qx qy qz qw`` per line (t in seconds of the recording clock)."""
    from scipy.spatial.transform import Rotation

    from eval.outputs import writing

    with writing(option, path):
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as fh:
            for s in states:
                q = Rotation.from_matrix(s.T_world_body[:3, :3]).as_quat()  # x, y, z, w
                x, y, z = s.T_world_body[:3, 3]
                fh.write(f"{s.t_ns * 1e-9:.9f} {x:.6f} {y:.6f} {z:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def umeyama_ate(est_xyz: np.ndarray, ref_xyz: np.ndarray) -> tuple[float, str]:
    """Position RMSE (m) after the best rigid SE(3) alignment (Umeyama, no scale) of est onto ref, and "" ; NaN and
    the reason when the positions cannot be aligned (a hover or a straight line: the rotation is not determined)."""
    from eval.trajectory import EvalError, align_se3

    try:
        al = align_se3(est_xyz, ref_xyz)
    except EvalError as err:
        return float("nan"), str(err).split(";")[0]
    return float(np.sqrt(np.mean(np.sum((est_xyz @ al.R.T + al.t - ref_xyz) ** 2, axis=1)))), ""


def _recording_skips(rec) -> str:
    """What the reader skipped (damaged messages, stamps off their neighbours, ...), with its example when it keeps
    one: the localizer's own skip count does not include it, so a run on a damaged recording would not say so."""
    line = f"skipped in the recording: {rec.skipped.summary()}"
    example = getattr(rec, "last_error", None) or next(iter(getattr(rec, "errors", None) or ()), None)
    return line + (f" (e.g. {example})" if rec.skipped and example else "")


def _ate_against(truth_t: np.ndarray, truth_p: np.ndarray, states) -> tuple[float, str]:
    """ATE of the states against truth positions interpolated at their times (states outside the truth dropped),
    and "" ; NaN and the reason when it cannot be computed."""
    if truth_t.size < 2:
        return float("nan"), "the recording has no body truth (a PoseStamped stream of child frame 'body')"
    if len(states) < 3:
        return float("nan"), f"{len(states)} scan states (3 needed)"
    t = np.array([s.t_ns for s in states], dtype=np.int64)
    ok = (t >= truth_t[0]) & (t <= truth_t[-1])
    if ok.sum() < 3:
        return float("nan"), f"{int(ok.sum())} scan states inside the truth's time span (3 needed)"
    P = np.array([s.position_m for s in states])[ok]
    ref = np.stack([np.interp(t[ok], truth_t, truth_p[:, i]) for i in range(3)], axis=1)
    return umeyama_ate(P, ref)


def localize(
    recording: Path = typer.Argument(..., help="A bag, ROS 2 bag folder, KITTI folder or other recording."),
    out: Path = typer.Option(..., "--out", help="TUM file of the per-scan states."),
    mode: str = typer.Option("fused", "--mode", help="fused or lidar_only."),
    config: Path = typer.Option(None, "--config", help="Config YAML: the root configuration or its nav section alone."),
    imu_out: Path = typer.Option(None, "--imu-out", help="TUM file of the IMU-rate states (fused mode)."),
) -> None:
    """Localize a recording without GNSS and write the trajectory as TUM."""
    from collections import Counter

    from rich.console import Console
    from tqdm import tqdm

    from eval.eval_traj import require_streams
    from eval.outputs import check_output_file
    from hw import open_recording
    from hw.errors import ConfigError
    from hw.records import LidarScan
    from saa_nav import Localizer
    from saa_nav.localizer import MODES

    if mode not in MODES:
        raise ConfigError(f"--mode: expected one of {', '.join(MODES)}, got {mode!r}")
    check_output_file(out, "--out")  # before the run, not after it
    if imu_out is not None and mode == "lidar_only":
        raise ConfigError("--imu-out: the lidar_only mode has no IMU-rate states (use --mode fused)")
    if imu_out is not None:
        check_output_file(imu_out, "--imu-out")
        if imu_out.resolve() == out.resolve():
            raise ConfigError(f"--imu-out {imu_out} is the --out file: the IMU-rate states would replace the scan states")
    console = Console()
    nav_cfg = _load_nav_config(config)  # a bad file is reported before the recording is opened
    with open_recording(recording) as rec:
        require_streams(rec, recording, ("lidar",) if mode == "lidar_only" else ("lidar", "imu"),
                        f"the {mode} localizer")
        cfg = _nav_config(nav_cfg, rec)
        loc = Localizer(cfg, mode=mode)
        by_kind: dict[str, list] = {"scan": [], "imu": [], "keyframe": []}
        t0 = time.perf_counter()
        with tqdm(unit=" scans", desc=f"localize ({mode})", leave=False) as bar:
            for r in rec:
                for s in loc.process(r):
                    by_kind[s.kind].append(s)
                if isinstance(r, LidarScan):
                    bar.update(1)
            for s in loc.finish():
                by_kind[s.kind].append(s)
        wall = time.perf_counter() - t0
    scans, imus = by_kind["scan"], by_kind["imu"]
    _write_tum(out, scans)
    if imu_out is not None:
        _write_tum(imu_out, imus, "--imu-out")
    health = Counter(s.health.value for s in scans)
    console.print(f"{len(scans)} scan states -> {out} ({wall:.1f} s wall); health: {dict(health)}")
    console.print(_recording_skips(rec))
    console.print(f"skipped: {loc.skipped.summary()}; re-initialisations: {loc.reinitializations}")
    never = mode == "fused" and scans and health["initializing"] == len(scans)
    if never:
        console.print(f"[yellow]warning[/yellow] the fused localizer never finished its initialisation: all "
                      f"{len(scans)} states in {out} are LIDAR odometry alone, no IMU was fused")
    if imu_out is not None and not imus:
        console.print(f"[yellow]warning[/yellow] no IMU-rate states: {imu_out} is empty"
                      + (" (the localizer never left its initialisation)" if never else ""))


def _rss_mb() -> float:
    """Current resident set size of this process (MB), from /proc."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def bench_nav(
    recording: Path = typer.Argument(..., help="Recording with LIDAR and IMU (e.g. a `saa sim flight` bag)."),
    config: Path = typer.Option(None, "--config", help="Config YAML: the root configuration or its nav section alone."),
    max_scans: int = typer.Option(0, "--max-scans", help="Stop the comparison after this many scans (0 = all)."),
    memory_minutes: float = typer.Option(
        30.0, "--memory-minutes", help="Length of the simulated flight of the memory run (0 = skip it)."
    ),
    memory_seed: int = typer.Option(11, "--memory-seed", min=0, help="Seed of the memory run's simulated flight."),
) -> None:
    """Fused vs KISS-ICP-only on the same scans: per-scan latency, throughput, ATE, and RSS growth over a long run.

    Both localizers see every record in the same order, interleaved, so that load from other processes hits both
    alike. Latency of a scan = the time of the ``process`` call that completed it (scan in to state out; the fused
    mode's map maintenance for that scan runs in its next call, before the next registration); throughput = scans per
    second of all processing time (IMU handling and map maintenance included). The memory run feeds the fused localizer one continuous simulated
    flight of ``--memory-minutes`` (generated while it runs, nothing stored: a looped recording would teleport the
    vehicle at every loop and measure re-initialisations instead of a flight).
    """
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    from eval.eval_traj import require_streams
    from hw import open_recording
    from hw.records import LidarScan, PoseStamped
    from saa_nav import Localizer

    console = Console()
    nav_cfg = _load_nav_config(config)
    with open_recording(recording) as rec:
        require_streams(rec, recording, ("lidar", "imu"), "bench nav")
        cfg = _nav_config(nav_cfg, rec)
        locs = {"fused": Localizer(cfg, "fused"), "kiss_icp_only": Localizer(cfg, "lidar_only")}
        lat = {k: [] for k in locs}
        total = {k: 0.0 for k in locs}
        states = {k: [] for k in locs}
        truth_t, truth_p = [], []
        n_scans = 0
        first_ns = last_ns = None
        with tqdm(unit=" scans", desc="bench nav", leave=False) as bar:
            for r in rec:
                first_ns = r.t_ns if first_ns is None else first_ns
                last_ns = r.t_ns
                if isinstance(r, PoseStamped) and r.child_frame == "body":
                    truth_t.append(r.t_ns)
                    truth_p.append(r.position_m)
                for name, loc in locs.items():
                    t0 = time.perf_counter()
                    out = loc.process(r)
                    dt = time.perf_counter() - t0
                    total[name] += dt
                    scan_out = [s for s in out if s.kind == "scan"]
                    if scan_out:
                        lat[name].append(dt / len(scan_out))
                        states[name].extend(scan_out)
                if isinstance(r, LidarScan):
                    n_scans += 1
                    bar.update(1)
                    if max_scans and n_scans >= max_scans:
                        break
        for name, loc in locs.items():
            t0 = time.perf_counter()
            states[name].extend(s for s in loc.finish() if s.kind == "scan")
            total[name] += time.perf_counter() - t0
    span_s = (last_ns - first_ns) * 1e-9 if first_ns is not None else 0.0
    tt = np.array(truth_t, dtype=np.int64)
    tp = np.array(truth_p).reshape(-1, 3)

    table = Table(title=f"saa bench nav {recording} ({n_scans} scans, {span_s:.1f} s)")
    for col in ("mode", "scans out", "median ms", "p95 ms", "throughput scans/s", "ATE m (SE3)", "re-inits"):
        table.add_column(col, justify="right")
    res = {}
    ate_why: dict[str, str] = {}
    for name in locs:
        ms = np.array(lat[name]) * 1e3
        med = float(np.median(ms)) if ms.size else float("nan")
        p95 = float(np.percentile(ms, 95)) if ms.size else float("nan")
        thr = len(states[name]) / total[name] if total[name] > 0 else float("nan")
        ate, ate_why[name] = _ate_against(tt, tp, states[name])
        res[name] = (med, p95, thr, ate)
        table.add_row(
            name,
            str(len(states[name])),
            f"{med:.2f}",
            f"{p95:.2f}",
            f"{thr:.1f}",
            f"{ate:.3f}",
            str(locs[name].reinitializations),
        )
    console.print(table)
    f, k = res["fused"], res["kiss_icp_only"]

    def ratio(a: float, b: float) -> float:  # NaN, not a ZeroDivisionError, when a side gave no scan state
        return a / b if b != 0 and np.isfinite(b) else float("nan")

    console.print(
        f"ratio fused / KISS-ICP-only: median latency {ratio(f[0], k[0]):.3f} (target <= 1.25), "
        f"p95 {ratio(f[1], k[1]):.3f}, processing time per scan {ratio(k[2], f[2]):.3f}; "
        f"ATE {ratio(f[3], k[3]):.3f} (target <= 0.6)"
    )
    for name in locs:
        if not states[name]:
            console.print(f"[yellow]warning[/yellow] {name} gave no scan state in {n_scans} scans (still "
                          f"initialising: {locs[name].skipped.summary()}); its ratios are nan")
    for name, why in ate_why.items():
        if why:
            console.print(f"ATE of {name} not computed: {why}")
    console.print(f"fused median latency {f[0]:.2f} ms per scan (target <= 20 ms per VLP-16 scan)")
    console.print(_recording_skips(rec))
    console.print(f"skipped (fused): {locs['fused'].skipped.summary()}")
    del locs, states

    if memory_minutes <= 0:
        return
    # A fresh process: the comparison above has already raised this one's heap to its own high-water mark, which
    # would hide the memory run's growth (measured: +7 MB peak after the 1200-scan comparison, +40 MB fresh).
    import multiprocessing

    proc = multiprocessing.get_context("spawn").Process(
        target=_memory_run_child, args=(config, memory_minutes, memory_seed)
    )
    proc.start()
    proc.join()
    if proc.exitcode != 0:
        raise typer.Exit(proc.exitcode or 1)


def _memory_run_child(config: Path | None, minutes: float, seed: int) -> None:
    from rich.console import Console

    _memory_run(Console(), config, minutes, seed)


def _budget_text(loc) -> str:
    b = loc.cfg.kiss.map_max_points
    return "none" if b is None else f"{b} points"


def _memory_run(console, config: Path | None, minutes: float, seed: int) -> None:
    """Resident-memory growth of the fused localizer over one continuous simulated flight (thesis rig, city)."""
    from tqdm import tqdm

    from eval.sim.config import FlightConfig
    from eval.sim.flight import plan_flight, simulate_flight
    from hw.records import LidarScan, PoseStamped
    from saa_nav import Localizer

    sim = FlightConfig(seed=seed, duration_s=minutes * 60.0, intruder=False)
    cfg = _load_nav_config(config).with_extrinsics(T_body_lidar=sim.rig.T_body_lidar)
    loc = Localizer(cfg, "fused")
    warm_s = min(60.0, 0.1 * sim.duration_s)  # imports, map and smoother window filled
    rss0 = None
    samples = []  # (sim minute, RSS MB)
    next_sample_s = 0.0
    t_wall = time.perf_counter()
    n_scans = 0
    last_s = 0.0
    with tqdm(total=round(sim.duration_s), unit=" sim s", desc="memory run", leave=False) as bar:
        for r in simulate_flight(sim, plan_flight(sim)):
            if isinstance(r, PoseStamped):
                continue
            loc.process(r)
            if not isinstance(r, LidarScan):
                continue
            n_scans += 1
            t_s = (r.t_ns - sim.start_time_ns) * 1e-9
            bar.update(max(0, round(t_s) - round(last_s)))
            last_s = t_s
            if rss0 is None and t_s >= warm_s:
                rss0 = _rss_mb()
            if t_s >= next_sample_s:
                samples.append((t_s / 60.0, _rss_mb()))
                next_sample_s += max(30.0, sim.duration_s / 30.0)
    loc.finish()
    wall = time.perf_counter() - t_wall
    rss1 = _rss_mb()
    if rss0 is None:
        rss0 = samples[0][1] if samples else rss1
    peak = max([rss1] + [v for m, v in samples if m * 60.0 >= warm_s])
    console.print(
        f"memory: one continuous simulated flight of {last_s / 60:.1f} min ({n_scans} scans, seed {seed}) in "
        f"{wall:.0f} s wall; RSS after the first {warm_s:.0f} s {rss0:.1f} MB, at the end {rss1:.1f} MB, growth "
        f"{rss1 - rss0:+.1f} MB; max {peak:.1f} MB, peak growth {peak - rss0:+.1f} MB (target < 50 MB); "
        f"re-initialisations {loc.reinitializations}; map trims to the point budget {loc.front.map_trims} "
        f"(budget {_budget_text(loc)})"
    )
    console.print("RSS (min: MB): " + ", ".join(f"{m:.1f}: {v:.1f}" for m, v in samples))


def register(app: typer.Typer) -> None:
    app.command("localize")(localize)
    bench_app.command("nav")(bench_nav)
