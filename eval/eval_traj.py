"""Offline trajectory evaluation: run the fused localizer and the KISS-ICP-only baseline on one recording, judge
both against truth (GNSS or truth poses), and write metrics, TUM files, plots and a report.

App logic callable as a library (``evaluate_recording``); the CLI in ``eval.cli_eval`` is a thin wrapper.
The recording is read once and streamed: both localizers see the same records in the same order, nothing but the
estimated states and the truth is kept in memory.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eval.jsonio import dumps_json
from eval.trajectory import (
    EvalError,
    Trajectory,
    align,
    associate,
    ate,
    kitti_drift,
    path_length,
    position_errors,
    rpe,
)
from eval.truth import GnssTruth, gnss_truth, pose_truth, remove_lever_arm
from hw.records import GnssFix, ImuSample, LidarScan, PoseStamped

__all__ = ["EvalOptions", "RunResult", "evaluate_recording", "evaluate_run", "run_localizers"]

MODES = ("fused", "lidar_only")


@dataclass(frozen=True)
class EvalOptions:
    """How to judge: truth source ("auto", "gps" or a truth topic / "kitti"), alignment, lever arm, thresholds."""

    truth: str = "auto"
    alignment: str = "se3"
    align_first_s: float | None = None
    lever_arm_m: tuple[float, float, float] | None = None
    max_gap_s: float = 1.0
    estimate: str | None = None  # evaluate only this external estimate (TUM file or pose/odometry topic)


@dataclass
class RunResult:
    """What one pass over a recording produced."""

    recording: str
    estimates: dict[str, Trajectory] = field(default_factory=dict)
    gnss: list[GnssFix] = field(default_factory=list)
    truth_poses: list[PoseStamped] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    skipped: str = ""
    wall_s: dict[str, float] = field(default_factory=dict)
    health: dict[str, dict[str, int]] = field(default_factory=dict)
    streams: list = field(default_factory=list)
    truth_note: str = ""
    nav_config: object = None  # the NavConfig the localizers ran with (the recording's mounting and IMU model)


_TRUTH_WORDS = ("truth", "ground_truth", "groundtruth", "gt_poses", "/gt", "gt/", "mocap", "vicon")


def choose_truth_stream(streams, want: str, where: str = "this recording") -> str | None:
    """The pose stream to use as truth, or None for GNSS.

    "auto" takes a pose stream that is named as truth (``/truth/body``, ``ground_truth``, KITTI's poses) and never an
    arbitrary odometry topic: a wheel or visual odometry is an estimate, not truth. "gps" always means GNSS.
    """
    poses = [s for s in streams if s.kind == "truth"]
    if want == "gps":
        return None
    if want not in ("auto", "kitti"):
        if want not in [s.name for s in poses]:
            listing = ", ".join(s.name for s in poses) or "none"
            raise EvalError(f"{where}: no truth pose stream {want!r} (pose streams: {listing})")
        return want
    named = [
        s for s in poses
        if "intruder" not in s.name.lower() and (s.msgtype == "kitti" or any(w in s.name.lower() for w in _TRUTH_WORDS))
    ]
    if want == "kitti" and not named:
        raise EvalError(f"{where}: no KITTI ground truth (asked for --truth kitti)")
    return named[0].name if named else None


def load_truth_poses(path: str | Path, stream: str) -> list[PoseStamped]:
    """Read the body truth poses of one stream."""
    from hw import open_recording
    from hw.kitti import KittiRecording

    with open_recording(path, kinds=["truth"]) as probe:
        is_kitti = isinstance(probe, KittiRecording)
    topics = None if is_kitti else [stream]
    with open_recording(path, topics=topics, kinds=["truth"]) as rec:
        return [r for r in rec if isinstance(r, PoseStamped) and r.child_frame == "body"]


def _nav_config_for(rec, nav_cfg):
    """Use the recording's own LIDAR mounting when it carries one: KITTI folders (their calibration) and bags with a
    ``/saa/rig`` message (the simulator's, e.g. the KITTI replay's VLP-16 where KITTI's HDL-64E was). An explicit
    ``nav.T_body_lidar`` in the user's config that disagrees with it is an error, never silently replaced."""
    from hw import open_recording
    from hw.errors import ReaderError
    from hw.kitti import KittiRecording
    from hw.rig import ImuNoise
    from hw.rosbag import JsonMessage, RosbagRecording

    T = None
    imu = None
    if isinstance(rec, KittiRecording):
        T = np.asarray(rec.T_body_lidar, float)
        imu = rec.imu_noise
    elif isinstance(rec, RosbagRecording):
        try:
            with open_recording(rec.path, topics=["/saa/rig"]) as r:
                msgs = [m for m in r if isinstance(m, JsonMessage)]
        except ReaderError:  # no /saa/rig topic: a recording without its own mounting
            msgs = []
        if msgs and isinstance(msgs[0].value, dict) and "T_body_lidar" in msgs[0].value:
            T = np.asarray(msgs[0].value["T_body_lidar"], float)
            if isinstance(msgs[0].value.get("imu_noise"), dict):
                imu = ImuNoise.model_validate(msgs[0].value["imu_noise"])
    if imu is not None and nav_cfg.rig.imu == ImuNoise():
        # The recording's own IMU (KITTI's OXTS) replaces the default VN200 model; an IMU model set in the user's
        # configuration is kept (an explicit choice).
        nav_cfg = nav_cfg.model_copy(update={"rig": nav_cfg.rig.model_copy(update={"imu": imu})})
    if T is None:
        return nav_cfg
    if nav_cfg.T_body_lidar is not None and not np.allclose(np.asarray(nav_cfg.T_body_lidar, float), T, atol=1e-9):
        raise EvalError(
            f"{rec.path}: the configuration's nav.T_body_lidar differs from the recording's own LIDAR mounting; "
            "remove it from the config to use the recording's"
        )
    return nav_cfg.with_extrinsics(T_body_lidar=T)


def require_streams(rec, path, needed: Sequence[str] = ("lidar", "imu"), who: str = "the localizer") -> None:
    """Raise :class:`EvalError` naming the recording and the streams it has when one of ``needed`` is missing."""
    kinds = rec.kinds()
    missing = [k for k in needed if k not in kinds]
    if missing:
        listing = ", ".join(f"{s.name} ({s.kind})" for s in rec.streams()) or "none"
        raise EvalError(
            f"{path}: no {' and no '.join(m.upper() for m in missing)} stream; "
            f"{who} needs {' and '.join(k.upper() for k in needed)} (streams found: {listing})"
        )


def run_localizers(
    path: str | Path,
    nav_cfg,
    modes=MODES,
    topics=None,
    progress: Callable[[int], None] | None = None,
) -> RunResult:
    """Stream a recording once through the localizer in each mode; collect estimates and truth.

    progress: called with the number of LIDAR scans processed so far (for a progress bar).
    Raises EvalError when the recording has no LIDAR or no IMU stream (the localizer needs both).
    """
    from hw import open_recording
    from saa_nav import Localizer

    out = RunResult(recording=str(path))
    with open_recording(path, topics=topics) as rec:
        require_streams(rec, path, ("lidar", "imu"))
        out.streams = rec.streams()
        cfg = _nav_config_for(rec, nav_cfg)
        out.nav_config = cfg
        locs = {m: Localizer(cfg, mode=m) for m in modes}
        states: dict[str, list] = {m: [] for m in modes}
        wall = dict.fromkeys(modes, 0.0)
        n_scans = n_imu = 0
        for r in rec:
            if isinstance(r, GnssFix):
                out.gnss.append(r)
                continue  # GNSS is truth only: it never reaches the localizer
            if not isinstance(r, LidarScan | ImuSample):
                continue
            for m, loc in locs.items():
                t0 = time.perf_counter()
                states[m].extend(s for s in loc.process(r) if s.kind == "scan")
                wall[m] += time.perf_counter() - t0
            if isinstance(r, LidarScan):
                n_scans += 1
                if progress is not None:
                    progress(n_scans)
            else:
                n_imu += 1
        for m, loc in locs.items():
            states[m].extend(s for s in loc.finish() if s.kind == "scan")
        out.skipped = rec.skipped.summary()
        for m, loc in locs.items():
            if loc.skipped:
                out.skipped += f"; localizer {m}: {loc.skipped.summary()}"
    out.counts = {"lidar": n_scans, "imu": n_imu, "gnss": len(out.gnss)}
    out.wall_s = wall
    for m in modes:
        st = states[m]
        if len(st) < 2:
            raise EvalError(f"{path}: the {m} localizer produced {len(st)} pose(s); nothing to evaluate")
        t = np.array([s.t_ns for s in st], dtype=np.int64)
        T = np.stack([s.T_world_body for s in st])
        keep = np.r_[True, np.diff(t) > 0]
        out.estimates[m] = Trajectory.from_poses(t[keep], T[keep], name=m)
        hc: dict[str, int] = {}
        for s in st:
            hc[s.health.value] = hc.get(s.health.value, 0) + 1
        out.health[m] = hc
    return out


def _truth_trajectory(run: RunResult, opts: EvalOptions) -> tuple[Trajectory, dict, GnssTruth | None]:
    """Truth poses from a stream named as truth (or the one asked for), else GNSS."""
    if run.truth_poses:
        traj = pose_truth(run.truth_poses, "body")
        return traj, {"source": "kitti" if opts.truth == "kitti" else "poses", "stream": run.truth_note}, None
    if opts.truth not in ("auto", "gps"):
        raise EvalError(f"{run.recording}: truth stream {opts.truth!r} holds no body poses")
    if not run.gnss:
        others = [s.name for s in run.streams if s.kind == "truth"]
        hint = f" (pose streams not named as truth: {', '.join(others)}; pass --truth TOPIC to use one)" if others else ""
        raise EvalError(
            f"{run.recording}: no GNSS fixes and no truth poses: nothing to evaluate against{hint}"
        )
    g = gnss_truth(run.gnss, max_gap_s=2.0)
    info = {
        "source": "gps",
        "origin_lla": list(g.origin_lla),
        "n_fixes": g.n_fixes,
        "n_no_fix": g.n_no_fix,
        "n_outliers": g.n_outliers,
        "n_implausible": g.n_implausible,
        "dropouts": [{"start_s": a, "length_s": b} for a, b in g.dropouts],
        "noise_floor_m": g.noise_floor_m,
        "reported_sigma_m": g.reported_sigma_m,
    }
    return g.trajectory, info, g


def _metrics(est: Trajectory, truth: Trajectory, opts: EvalOptions, lever_arm, is_gnss: bool) -> tuple[dict, dict]:
    a = associate(est, truth, max_gap_s=opts.max_gap_s if not is_gnss else max(opts.max_gap_s, 2.0))
    ref = a.ref
    al = align(a.est, ref, opts.alignment, opts.align_first_s)
    est_al = a.est.transformed(al.R, al.t)
    if is_gnss and lever_arm is not None:
        ref = remove_lever_arm(ref, est_al, lever_arm)
        al = align(a.est, ref, opts.alignment, opts.align_first_s)
        est_al = a.est.transformed(al.R, al.t)
    at = ate(est_al, ref)
    length = path_length(ref)
    r100 = rpe(est_al, ref, 100.0, "m") if length >= 200.0 else None
    r10 = rpe(est_al, ref, 10.0, "m") if length >= 20.0 else None
    r1s = rpe(est_al, ref, 1.0, "s")
    kd = kitti_drift(est_al, ref) if length >= 100.0 else None
    end = float(np.linalg.norm(est_al.positions_xyz[-1] - ref.positions_xyz[-1]))
    m = {
        "ate_rmse_m": at["rmse"],
        "ate_mean_m": at["mean"],
        "ate_median_m": at["median"],
        "ate_max_m": at["max"],
        "ate_horizontal_rmse_m": at["horizontal_rmse"],
        "ate_vertical_rmse_m": at["vertical_rmse"],
        "rpe_trans_pct_100m": r100["trans_pct"] if r100 else None,
        "rpe_rot_deg_per_m_100m": r100.get("rot_deg_per_m") if r100 else None,
        "rpe_trans_pct_10m": r10["trans_pct"] if r10 else None,
        "rpe_rot_deg_per_m_10m": r10.get("rot_deg_per_m") if r10 else None,
        "rpe_trans_rmse_m_1s": r1s["trans_rmse"] if r1s else None,
        "rpe_rot_rmse_deg_1s": r1s.get("rot_rmse_deg") if r1s else None,
        "kitti_drift_pct": kd["trans_pct"] if kd else None,
        "kitti_drift_deg_per_m": kd["rot_deg_per_m"] if kd else None,
        "end_drift_m": end,
        "end_drift_pct": 100.0 * end / length if length > 0 else None,
        "matched_poses": len(a.est),
        "unmatched_poses": a.n_dropped,
        "max_truth_gap_s": a.max_gap_s,
    }
    arrays = {"t_ns": a.est.t_ns, "est": est_al, "ref": ref, "ref_raw": a.ref, "err": position_errors(est_al, ref)}
    return m, arrays


def evaluate_run(run: RunResult, opts: EvalOptions) -> tuple[dict, dict]:
    """Metrics of every estimate in ``run`` against the chosen truth: (metrics dict, plot arrays per estimate)."""
    truth, info, g = _truth_trajectory(run, opts)
    is_gnss = g is not None
    lever = opts.lever_arm_m
    info.update({"length_m": path_length(truth), "duration_s": truth.duration_s})
    metrics: dict = {"truth": info, "alignment": opts.alignment, "recording": run.recording}
    if opts.align_first_s is not None:
        metrics["align_first_s"] = opts.align_first_s
    arrays = {}
    for name, est in run.estimates.items():
        metrics[name], arrays[name] = _metrics(est, truth, opts, lever, is_gnss)
        if name in run.health:
            metrics[name]["health_counts"] = run.health[name]
        if name in run.wall_s and run.counts.get("lidar"):
            metrics[name]["wall_ms_per_scan"] = 1000.0 * run.wall_s[name] / run.counts["lidar"]
    hc = run.health.get("fused", {})
    if hc and hc.get("initializing", 0) == sum(hc.values()):
        # Every fused pose is from the (re-)initialisation, i.e. LIDAR odometry alone: no IMU was fused (KITTI's
        # first 10 scans, all inside a 1.9 s gap of its IMU). Its numbers are not a fused result.
        metrics["fused_never_initialized"] = True
    if "fused" in metrics and "lidar_only" in metrics:
        lo = metrics["lidar_only"]["ate_rmse_m"]
        metrics["fused_over_lidar_only_ate"] = metrics["fused"]["ate_rmse_m"] / lo if lo > 0 else None
    if is_gnss and g.noise_floor_m is not None:
        for name in run.estimates:
            metrics[name]["below_gnss_noise_floor"] = bool(metrics[name]["ate_rmse_m"] <= g.noise_floor_m)
    metrics["counts"] = run.counts
    metrics["skipped"] = run.skipped
    arrays["_truth"] = truth
    return metrics, arrays


def _truth_at_estimate_stamps(arrays: dict) -> Trajectory:
    """The associated truth of every estimate, merged on the union of their stamps."""
    parts = [a["ref_raw"] for k, a in arrays.items() if not k.startswith("_")]
    t = np.concatenate([p.t_ns for p in parts])
    _, first = np.unique(t, return_index=True)
    pos = np.concatenate([p.positions_xyz for p in parts])[first]
    q = None
    if all(p.has_orientation for p in parts):
        q = np.concatenate([p.orientations_quat_wxyz for p in parts])[first]
    return Trajectory(t[first], pos, q, "truth")


def write_outputs(out_dir: Path, metrics: dict, arrays: dict, run: RunResult, config_yaml: str) -> None:
    """metrics.json, fused/lidar_only/truth .tum, config.yaml, nav_effective.yaml, plots/*.png and report.md."""
    from eval.outputs import writing

    with writing("output folder", out_dir):  # a full disk or a read-only file system: one line naming the folder
        _write_outputs(out_dir, metrics, arrays, run, config_yaml)


def _write_outputs(out_dir: Path, metrics: dict, arrays: dict, run: RunResult, config_yaml: str) -> None:
    from eval.report import write_plots, write_report
    from eval.tum import write_tum

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(dumps_json(metrics) + "\n")
    for name, est in run.estimates.items():
        write_tum(out_dir / f"{name}.tum", est)
    # truth.tum holds the truth at every estimate stamp (interpolated exactly as the metrics did), so that evo's
    # nearest-stamp association on these files sees the same pairs; the truth as recorded is truth_raw.tum.
    write_tum(out_dir / "truth.tum", _truth_at_estimate_stamps(arrays))
    write_tum(out_dir / "truth_raw.tum", arrays["_truth"])
    (out_dir / "config.yaml").write_text(config_yaml)
    if run.nav_config is not None:
        import yaml

        # config.yaml is the configuration as given; a recording with its own LIDAR mounting or IMU model (KITTI,
        # the KITTI replay's /saa/rig) replaces those, and this file shows what the localizers really used.
        (out_dir / "nav_effective.yaml").write_text(
            yaml.safe_dump({"nav": run.nav_config.model_dump(mode="json")}, sort_keys=False)
        )
    plots = write_plots(out_dir / "plots", arrays, metrics)
    write_report(out_dir / "report.md", metrics, plots)


def _check_truth_available(path, opts: EvalOptions, topics) -> None:
    from hw import open_recording

    with open_recording(path, topics=topics) as rec:
        streams = rec.streams()
    kinds = {s.kind for s in streams}
    missing = [k.upper() for k in ("lidar", "imu") if k not in kinds]
    if missing:
        listing = ", ".join(f"{s.name} ({s.kind})" for s in streams) or "none"
        raise EvalError(
            f"{path}: no {' and no '.join(missing)} stream; the localizer needs LIDAR and IMU "
            f"(streams found: {listing}); to judge an existing estimate against its GNSS use --estimate"
        )
    stream = choose_truth_stream(streams, opts.truth, str(path))
    if stream is None and "gnss" not in kinds:
        others = [s.name for s in streams if s.kind == "truth"]
        hint = f"; pose streams not named as truth: {', '.join(others)} (pass --truth TOPIC to use one)" if others else ""
        raise EvalError(f"{path}: no GNSS and no truth poses: nothing to evaluate against{hint}")


def evaluate_recording(
    path: str | Path,
    out_dir: str | Path,
    config=None,
    opts: EvalOptions = EvalOptions(),
    topics=None,
    progress: Callable[[int], None] | None = None,
) -> dict:
    """Run both localizers on ``path``, evaluate, write ``out_dir``; returns the metrics dict."""
    from eval.config import SaaConfig
    from eval.outputs import check_output_dir

    cfg = config if config is not None else SaaConfig()
    if opts.estimate is not None:
        raise EvalError("external estimates are evaluated with evaluate_estimate()")
    check_output_dir(out_dir, "output folder")
    if opts.lever_arm_m is None:
        opts = EvalOptions(**{**opts.__dict__, "lever_arm_m": tuple(cfg.rig.gnss_lever_arm_m)})
    _check_truth_available(path, opts, topics)  # fail before minutes of localization, not after
    run = run_localizers(path, cfg.nav, topics=topics, progress=progress)
    stream = choose_truth_stream(run.streams, opts.truth, str(path))
    if stream is not None:
        run.truth_poses = load_truth_poses(path, stream)
        run.truth_note = stream
    metrics, arrays = evaluate_run(run, opts)
    write_outputs(Path(out_dir), metrics, arrays, run, cfg.to_yaml())
    return metrics


def _read_estimate_tum(path, read_tum) -> Trajectory:
    """An external TUM estimate; a bad pose (NaN, a zero quaternion, stamps out of order) is named with the file."""
    with np.errstate(invalid="ignore", divide="ignore"):  # a zero quaternion is reported below, not warned about
        try:
            traj = read_tum(path, name="estimate")
        except EvalError as err:
            raise EvalError(f"{path}: {err}") from err
    q = traj.orientations_quat_wxyz
    if q is not None and not np.all(np.isfinite(q)):
        row = int(np.argmax(~np.all(np.isfinite(q), axis=1)))
        raise EvalError(f"{path}: pose #{row + 1} has a zero or non-finite quaternion")
    return traj


def evaluate_estimate(
    path: str | Path, out_dir: str | Path, estimate: str, opts: EvalOptions = EvalOptions(), config=None
) -> dict:
    """Judge an external estimate (a TUM file, or a pose/odometry topic of the recording) against the recording's
    truth, chosen by ``opts.truth`` as for the localizers (truth poses when present, else GNSS; never the estimate's
    own topic).

    This is also the path for recordings without LIDAR (e.g. a wheel-odometry bag): the localizers do not run.
    """
    from eval.config import SaaConfig
    from eval.outputs import check_output_dir
    from eval.tum import read_tum
    from hw import open_recording

    cfg = config if config is not None else SaaConfig()
    check_output_dir(out_dir, "output folder")
    if opts.lever_arm_m is None:  # the rig's antenna lever arm, as for the localizers (evaluate_recording)
        opts = EvalOptions(**{**opts.__dict__, "lever_arm_m": tuple(cfg.rig.gnss_lever_arm_m)})
    run = RunResult(recording=str(path))
    if Path(estimate).is_dir():
        raise EvalError(f"estimate {estimate}: is a directory; expected a TUM file or a pose/odometry topic of {path}")
    topic = None
    if Path(estimate).suffix == ".tum" or Path(estimate).is_file():
        run.estimates["estimate"] = _read_estimate_tum(estimate, read_tum)
    else:
        topic = estimate
        if opts.truth == topic:
            raise EvalError(f"{path}: --truth {topic} is the estimate itself; choose another truth")
        from hw.recording import StreamSelectionError

        try:
            with open_recording(path, topics=[estimate]) as rec:
                streams = rec.streams()
        except StreamSelectionError as err:  # a reader that selects by kind: the name is not one of its streams
            streams = err.streams
        names = [s.name for s in streams if s.kind == "truth"]
        if estimate not in names:
            listing = ", ".join(f"{s.name} ({s.kind})" for s in streams) or "none"
            raise EvalError(
                f"{path}: estimate {estimate!r} is neither a TUM file nor a pose/odometry topic of this recording "
                f"(streams: {listing})"
            )
        with open_recording(path, topics=[estimate], kinds=["truth"]) as rec:
            poses = [r for r in rec if isinstance(r, PoseStamped)]
        if len(poses) < 2:
            raise EvalError(f"{path}: topic {estimate!r} gave {len(poses)} poses; need a pose or odometry topic")
        run.estimates["estimate"] = Trajectory.from_poses(
            np.array([p.t_ns for p in poses]), np.stack([p.T_world_body for p in poses]), name="estimate"
        )
    with open_recording(path, kinds=["gnss"]) as rec:
        run.gnss = [r for r in rec if isinstance(r, GnssFix)]
        skipped = rec.skipped.summary()
    run.skipped = skipped
    run.counts = {"gnss": len(run.gnss), "estimate": len(run.estimates["estimate"])}
    # The truth as for the localizers (--truth; before, always GNSS, even with truth poses or --truth TOPIC given).
    with open_recording(path) as rec:
        run.streams = [s for s in rec.streams() if s.name != topic]
    stream = choose_truth_stream(run.streams, opts.truth, str(path))
    if stream is not None:
        run.truth_poses = load_truth_poses(path, stream)
        run.truth_note = stream
    metrics, arrays = evaluate_run(run, opts)
    write_outputs(Path(out_dir), metrics, arrays, run, cfg.to_yaml())
    return metrics
