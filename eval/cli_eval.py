"""``saa eval-traj`` (offline trajectory evaluation against GPS or truth) and ``saa demo`` (the built-in default)."""

from __future__ import annotations

import math
from pathlib import Path

import typer

SUMMARY_KEYS = [
    ("ATE RMSE m", "ate_rmse_m"),
    ("ATE max m", "ate_max_m"),
    ("RPE 100m %", "rpe_trans_pct_100m"),
    ("KITTI %", "kitti_drift_pct"),
    ("end drift m", "end_drift_m"),
]


# --align-first beyond this (11.6 days, longer than any recording this evaluates) is a typo or inf, not a duration
MAX_ALIGN_FIRST_S = 1e6


def _parse_lever_arm(text: str | None):
    from hw.errors import ConfigError

    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError as err:
        raise ConfigError(f"--lever-arm: expected X,Y,Z in metres, got {text!r}") from err
    if len(vals) != 3:
        raise ConfigError(f"--lever-arm: expected 3 values X,Y,Z, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"--lever-arm: every value must be finite, got {text!r}")
    return vals


def expand_recordings(paths: list[Path]) -> list[Path]:
    """Recordings named directly, plus the recordings found one level inside folders that are not one themselves."""
    from hw.errors import ReaderError
    from hw.kitti import is_kitti_folder

    out: list[Path] = []
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"recording not found: {p}")
        is_bag_dir = p.is_dir() and ((p / "metadata.yaml").exists() or any(p.glob("*.mcap")) or any(p.glob("*.db3")))
        if p.is_file() or is_bag_dir or is_kitti_folder(p):
            out.append(p)
            continue
        found = sorted(
            c for c in p.iterdir()
            if c.suffix in (".bag", ".mcap") or (c.is_dir() and ((c / "metadata.yaml").exists() or is_kitti_folder(c)))
        )
        if not found:
            raise ReaderError(f"{p}: folder holds no recordings (.bag, .mcap, ROS 2 bag folders, KITTI folders)")
        out.extend(found)
    return out


def batch_folder_names(paths: list[Path]) -> list[str]:
    """One output subfolder name per recording of a batch: its stem, and ``stem-2``, ``stem-3`` ... for later
    recordings of the same stem (``a/f`` and ``b/f``, ``x.bag`` and ``x.mcap``), so that no result overwrites
    another's."""
    used: set[str] = set()
    names = []
    for p in paths:
        name, k = p.stem, 1
        while name in used:
            k += 1
            name = f"{p.stem}-{k}"
        used.add(name)
        names.append(name)
    return names


def _one(path: str, out_dir: str, config_path: str | None, opts_dict: dict) -> dict:
    """Evaluate one recording (a top-level function so that process pools and Ray can run it)."""
    from eval.config import load_config
    from eval.eval_traj import EvalOptions, evaluate_estimate, evaluate_recording

    cfg = load_config(config_path)
    opts = EvalOptions(**opts_dict)
    if opts.estimate is not None:
        return evaluate_estimate(path, out_dir, opts.estimate, opts, cfg)
    return evaluate_recording(path, out_dir, cfg, opts)


def _safe_one(path: str, out_dir: str, config_path: str | None, opts_dict: dict) -> dict:
    """Like ``_one`` but a library error becomes {"error": line}, so one bad recording does not sink a batch."""
    from hw.errors import SaaError

    try:
        return _one(path, out_dir, config_path, opts_dict)
    except (SaaError, FileNotFoundError) as exc:
        return {"error": str(exc), "recording": path}


def summary_table(results: list[dict]):
    from rich.table import Table

    from eval.report import estimate_names

    t = Table(title="Trajectory evaluation")
    t.add_column("recording")
    t.add_column("estimate")
    t.add_column("truth")
    for label, _ in SUMMARY_KEYS:
        t.add_column(label, justify="right")
    for r in results:
        name = Path(r.get("recording", "?")).name
        if r.get("out_dir", Path(name).stem) != Path(name).stem:
            name += f" ({r['out_dir']}/)"  # two recordings of the same name: tell their rows apart
        if "error" in r:
            t.add_row(name, "[red]error[/red]", "", r["error"][:60], *[""] * (len(SUMMARY_KEYS) - 1))
            continue
        for est in estimate_names(r):
            vals = [r[est].get(k) for _, k in SUMMARY_KEYS]
            t.add_row(name, est, r["truth"]["source"], *("n/a" if v is None else f"{v:.3f}" for v in vals))
    return t


def eval_traj(
    recordings: list[Path] = typer.Argument(..., help="Recordings (bags, ROS 2 bag folders, KITTI folders) or folders of them."),
    out: Path = typer.Option(..., "--out", help="Output folder (one subfolder per recording when several)."),
    config: Path | None = typer.Option(None, "--config", help="YAML configuration (defaults: the thesis rig)."),
    truth: str = typer.Option("auto", "--truth", help="auto | gps | kitti | TOPIC (truth poses when present, else GNSS)."),
    lever_arm: str | None = typer.Option(None, "--lever-arm", help="GNSS antenna position in the body frame, X,Y,Z metres."),
    alignment: str = typer.Option("se3", "--align", help="se3 (Umeyama, no scale) or 4dof (yaw + translation)."),
    align_first: float | None = typer.Option(None, "--align-first", help="Align on the first N seconds only."),
    estimate: str | None = typer.Option(None, "--estimate", help="Judge this external estimate (TUM file or pose/odometry topic) instead of running the localizers."),
    workers: int = typer.Option(0, "--workers", help="Parallel processes for several recordings (0 = one per core)."),
    ray: str | None = typer.Option(None, "--ray", help="Run the batch on a Ray cluster at this address ('local' for Ray's local mode)."),
) -> None:
    """Run the fused localizer and the KISS-ICP-only baseline on recordings and judge both against truth."""
    import os

    from rich.console import Console

    from eval.config import load_config
    from eval.config_files import one_line
    from eval.jsonio import dumps_json
    from eval.outputs import check_output_dir, writing
    from hw.errors import ConfigError

    console = Console()
    if alignment not in ("se3", "4dof"):
        raise ConfigError(f"--align: expected se3 or 4dof, got {alignment!r}")
    if align_first is not None and not align_first > 0:
        raise ConfigError(f"--align-first: expected a duration > 0 s, got {align_first}")
    if align_first is not None and not align_first <= MAX_ALIGN_FIRST_S:
        raise ConfigError(f"--align-first: expected at most {MAX_ALIGN_FIRST_S:.0f} s (a recording's length), "
                          f"got {align_first}")
    if workers < 0:
        raise ConfigError(f"--workers: expected 0 (one per core) or a positive count, got {workers}")
    check_output_dir(out, "--out")  # before the run, not after it
    try:
        load_config(config)  # validate before any work starts
    except ConfigError as err:  # YAML parser messages span lines: the CLI prints one
        raise ConfigError(one_line(err)) from err
    paths = expand_recordings(recordings)
    opts = {
        "truth": truth,
        "alignment": alignment,
        "align_first_s": align_first,
        "lever_arm_m": _parse_lever_arm(lever_arm),
        "estimate": estimate,
    }
    cfg_s = str(config) if config else None
    if len(paths) == 1:
        results = [_one_with_progress(paths[0], out, cfg_s, opts)]
    else:
        names = batch_folder_names(paths)
        for p, name in zip(paths, names, strict=True):
            if name != p.stem:
                console.print(f"{p}: results in {out / name} (another recording of this batch is also named {p.stem})")
        jobs = [(str(p), str(out / name), cfg_s, opts) for p, name in zip(paths, names, strict=True)]
        results = _run_batch(jobs, workers or os.cpu_count() or 1, ray)
        for r, name in zip(results, names, strict=True):
            r["out_dir"] = name  # summary.json maps every recording to its subfolder
        with writing("--out", out):
            out.mkdir(parents=True, exist_ok=True)
            (out / "summary.json").write_text(dumps_json(results, default=str) + "\n")
    console.print(summary_table(results))
    for r in results:
        if r.get("fused_never_initialized"):
            console.print(f"[yellow]warning[/yellow] {r['recording']}: the fused localizer never finished its "
                          "initialisation (no IMU fused): its rows are LIDAR-only odometry, not a fused result")
    errors = [r for r in results if "error" in r]
    for r in errors:
        console.print(f"[red]error[/red] {r['error']}")
    console.print(f"report: {out / 'report.md' if len(paths) == 1 else out / 'summary.json'}")
    if errors:
        raise typer.Exit(1)


def _one_with_progress(path: Path, out: Path, cfg_s, opts) -> dict:
    from tqdm import tqdm

    from eval.config import load_config
    from eval.eval_traj import EvalOptions, evaluate_estimate, evaluate_recording

    cfg = load_config(cfg_s)
    o = EvalOptions(**opts)
    if o.estimate is not None:
        return evaluate_estimate(path, out, o.estimate, o, cfg)
    with tqdm(desc=f"{path.name}: scans", unit="scan", leave=False, disable=None, mininterval=1.0) as bar:

        def progress(n: int) -> None:
            bar.update(n - bar.n)

        return evaluate_recording(path, out, cfg, o, progress=progress)


def _run_batch(jobs, workers: int, ray_address: str | None) -> list[dict]:
    from tqdm import tqdm

    if ray_address:
        from eval.distributed import run_on_ray

        return run_on_ray(_safe_one, jobs, ray_address)
    from concurrent.futures import ProcessPoolExecutor, as_completed

    results: list[dict | None] = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=max(1, min(workers, len(jobs)))) as pool:
        futs = {pool.submit(_safe_one, *job): i for i, job in enumerate(jobs)}
        for f in tqdm(as_completed(futs), total=len(futs), desc="recordings", unit="rec", disable=None):
            results[futs[f]] = f.result()
    return results  # type: ignore[return-value]


def demo(
    out: Path = typer.Option(Path("saa-demo"), "--out", help="Output folder."),
    seed: int = typer.Option(7, "--seed", min=0, help="Simulation seed (also seeds the encounter battery)."),
    duration: float = typer.Option(60.0, "--duration", help="Flight duration in seconds (60-120)."),
    encounters: int = typer.Option(
        24, "--encounters", min=0, help="Encounters of the avoidance battery under the 3 policies (0: skip)."
    ),
    serial: bool = typer.Option(
        False, "--serial", help="One process, stages in turn (default: battery and KISS-ICP-only localizer in 2 workers)."
    ),
) -> None:
    """The built-in default: simulate a hexacopter flight with an intruder over the generated city, evaluate the
    localizer on it, track the intruder, and fly a short avoidance battery under the three guidance policies."""
    from eval.demo import run_demo

    run_demo(out, seed=seed, duration_s=duration, encounters=encounters, parallel=not serial)


def register(app: typer.Typer) -> None:
    app.command("eval-traj")(eval_traj)
    app.command("demo")(demo)
