"""``saa track-eval TRACKS... --out DIR`` and ``saa bench track``: the intruder-tracking evaluation and its timing."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from eval.cli_bench import bench_app


def _floats3(text: str, what: str) -> tuple[float, float, float]:
    from hw.errors import ConfigError

    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3:
        raise ConfigError(f"{what}: expected three comma-separated numbers like 0,-4,0.5, got {text!r}")
    return vals  # type: ignore[return-value]


def track_eval(
    tracks: list[Path] = typer.Argument(..., help="Motion-capture track CSVs (secs,nsecs,x,y,z; 100 Hz, metres)."),
    out: Path = typer.Option(..., "--out", help="Run folder for metrics.json, details.json, config.json, plots."),
    detections: list[Path] = typer.Option(
        None,
        "--detections",
        help="Detections CSV per track (t_ns,x,y,z[,cov_..]), e.g. from a simulated flight; "
        "repeat once per TRACK, in the same order. Without it, detections are simulated with the VLP-16 model.",
    ),
    target: str = typer.Option("phantom4", help="Target size for the detection model: phantom4, mavic, tello."),
    pd: str = typer.Option("1.0", help="Per-scan detection probability, or 'model' for the geometric VLP-16 Pd."),
    noise_sigma: float = typer.Option(0.2, help="Isotropic detection noise (m); 0 = the range-dependent model."),
    ownship_offset: str = typer.Option("0,0,0", help="Ownship (hovering) position relative to the track centroid, m."),
    clutter_rate: float = typer.Option(0.02, help="False detections per scan (Poisson)."),
    fg_q: float = typer.Option(0.0, help="Chain jerk density (m^2/s^7); 0 = chosen by NIS (truth-free)."),
    seed: int = typer.Option(0, min=0, help="Seed of the detection simulation (>= 0)."),
) -> None:
    """Run the factor-graph tracker, the thesis KF, a grid-searched CV KF and hold-last-detection on the same
    detections of real drone trajectories; write metrics and plots to DIR and print the comparison."""
    import json
    import sys
    import time

    import numpy as np
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    from eval import track_eval as te
    from eval.config_files import validate_model
    from hw.errors import ConfigError

    if detections and len(detections) != len(tracks):
        raise ConfigError(f"--detections given {len(detections)} times for {len(tracks)} track file(s): give one each")
    folders = [str(p) for p in list(tracks) + list(detections or []) if Path(p).is_dir()]
    if folders:  # before: "not found", of a path that is there
        raise IsADirectoryError(f"input file(s) {', '.join(folders)}: a folder, expected a CSV file")
    missing = [str(p) for p in list(tracks) + list(detections or []) if not Path(p).is_file()]
    if missing:
        raise FileNotFoundError(f"input file(s) not found: {', '.join(missing)}")
    if pd == "model":
        pd_override = None
    else:
        try:
            pd_override = float(pd)
        except ValueError:
            raise ConfigError(f"--pd: expected a probability or 'model', got {pd!r}") from None
    offset = _floats3(ownship_offset, "--ownship-offset")
    # 0 selects the model (noise) or the NIS choice (q); a negative value is a mistake, never "the model"
    for flag, val in (("--noise-sigma", noise_sigma), ("--fg-q", fg_q), ("--clutter-rate", clutter_rate)):
        if not np.isfinite(val) or val < 0:
            raise ConfigError(f"{flag}: expected a number >= 0, got {val}")
    cfg = validate_model(
        te.EvalConfig,
        {
            "target": target,
            "pd_override": pd_override,
            "noise_sigma_m": noise_sigma if noise_sigma > 0 else None,
            "ownship_offset_m": offset,
            "clutter_rate": clutter_rate,
            "factor_graph_q": fg_q if fg_q > 0 else None,
            "seed": seed,
        },
        "track-eval options",
    )
    console = Console(width=None if sys.stdout.isatty() else 170)  # a log file gets the whole table
    model = te.default_detection_model(cfg)
    model.target(cfg.target)  # unknown target names fail here, before any work
    # The model scatters clutter over a disc of clutter_radius_m around the ownship. At (radius / assoc_radius)^2
    # per scan one false detection falls, on average, within the scoring's association radius of any point of that
    # disc: the trackers then follow clutter as often as the target (and each scan costs the square of the count).
    max_clutter = (model.config.clutter_radius_m / cfg.assoc_radius_m) ** 2
    if clutter_rate > max_clutter:
        raise ConfigError(
            f"--clutter-rate: expected at most {max_clutter:g} false detections per scan, got {clutter_rate:g} (at "
            f"{max_clutter:g}, one falls on average within the {cfg.assoc_radius_m:g} m association radius of any "
            f"point of the {model.config.clutter_radius_m:g} m clutter disc)"
        )
    rng = np.random.default_rng(cfg.seed)
    data = []
    for i, path in enumerate(tracks):
        tr = te.load_track(path, cfg)
        if tr.skipped:
            console.print(f"skipped: {tr.skipped.summary()}")
        if tr.glitches:
            console.print(f"{path.name}: {tr.glitches} motion-capture glitch sample(s) dropped (faster than "
                          f"{cfg.max_speed_mps:g} m/s against their neighbours)")
        if detections:
            source = f"detections file {detections[i]} (for track file {path})"
            dropped = te.attach_detections(tr, te.read_detections_csv(detections[i]), source)
            if dropped:
                console.print(f"{path.name}: {dropped} detection(s) outside the track's time span ignored")
        else:
            te.simulate_detections(tr, cfg, model, rng)
        data.append(tr)
    te.check_target_detected(data, cfg, model)  # before any tracker runs or any file is written
    # progress ticks: one per CV grid value (all tracks), then one per track and run
    n_runs = len(cfg.cv_q_grid) + len(data) * (4 + (len(cfg.factor_graph_q_grid) if cfg.factor_graph_q is None else 0))
    t0 = time.perf_counter()
    with tqdm(total=n_runs, desc="tracker runs", unit="run", disable=None) as bar:
        res, logs = te.evaluate(data, cfg, progress=bar.update, clock=time.perf_counter)
    written = te.write_outputs(out, data, res, logs, cfg)

    table = Table(title=f"intruder tracking, {len(data)} track(s), same detections for all")
    for col in (
        "tracker",
        "pos RMSE m",
        "vel RMSE m/s",
        "pred 0.5 s",
        "pred 1 s",
        "p95 1 s",
        "pred 2 s",
        "pred 3 s",
        "NEES (band)",
        "NIS",
        "drops",
        "ms/update",
    ):
        table.add_column(col, justify="right")
    for kind, o in res["overall"].items():
        band = o["nees_band"]
        table.add_row(
            kind,
            f"{o['pos_rmse_m']:.3f}",
            f"{o['vel_rmse_mps']:.3f}",
            *(f"{o['pred'][h]['rmse_m']:.3f}" for h in ("0.5", "1")),
            f"{o['pred']['1']['p95_m']:.3f}",
            *(f"{o['pred'][h]['rmse_m']:.3f}" for h in ("2", "3")),
            f"{o['nees_mean']:.2f} ({band[0]:.2f}-{band[1]:.2f})",
            f"{o['nis_mean']:.2f}",
            str(o["track_drops"]),
            f"{res['update_ms_median'][kind]:.2f}",
        )
    console.print(table)
    fg, th, cv = (res["overall"][k]["pred"]["1"]["rmse_m"] for k in ("factor_graph", "thesis_kf", "cv_kf"))
    console.print(
        f"1 s prediction: factor graph / thesis KF = {fg / th:.3f} (target <= 0.5), factor graph / tuned CV KF "
        f"(q = {res['cv_q']}) = {fg / cv:.3f} (target <= 0.9); chain q = {res['factor_graph_q']} (NIS-calibrated: "
        f"{json.dumps(res['factor_graph_q_nis'])})"
    )
    console.print(f"wrote {len(written)} files to {out} in {time.perf_counter() - t0:.0f} s")


def bench_track(
    track: Path = typer.Option(
        None, help="A motion-capture CSV; default: a holybro track of the shared data ($SAA_SHARED_DATA, else "
        "../shared/data), else a synthetic figure-eight."
    ),
    scans: int = typer.Option(600, help="Scans to time (10 Hz)."),
) -> None:
    """Median time per tracker update (one scan: association, update, predictions, records) of the factor-graph
    tracker, with the thesis KF timed on the same scans as the baseline."""
    import time

    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from eval import track_eval as te

    cfg = te.EvalConfig()
    shared = Path(os.environ.get("SAA_SHARED_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
    default = shared / "uav_tracks" / "holybro_track_1.csv"
    path = track or (default if default.is_file() else None)
    if path is not None:
        tr = te.load_track(path, cfg)
        name = path.name
    else:
        t = np.arange(scans) * 0.1
        truth = np.c_[3 * np.sin(0.3 * t), 2 * np.sin(0.6 * t), 1.5 + 0.2 * np.sin(0.2 * t)]
        vel = np.gradient(truth, 0.1, axis=0)
        tr = te.TrackData("figure-eight", (t * 1e9).astype(np.int64), truth, np.ones(scans, bool), vel)
        name = "synthetic figure-eight"
    n = min(scans, tr.t_ns.size)
    tr = te.TrackData(tr.name, tr.t_ns[:n], tr.truth_m[:n], tr.valid[:n], tr.vel_mps[:n])
    te.simulate_detections(tr, cfg, te.default_detection_model(cfg), np.random.default_rng(0))
    confs = te.tracker_configs(cfg, 0.3, 1.0)
    med = {}
    for kind, tc in confs.items():
        r = te.run_tracker(tr, tc, cfg, time.perf_counter)
        med[kind] = float(np.median(r.update_s)) * 1e3
    table = Table(title=f"tracker update time, {n} scans of {name} (median per scan)")
    for col in ("tracker", "ms / update", "x thesis KF"):
        table.add_column(col, justify="right")
    for kind, ms in med.items():
        table.add_row(kind, f"{ms:.3f}", f"{ms / med['thesis_kf']:.2f}")
    console = Console()
    console.print(table)
    verdict = "meets" if med["factor_graph"] <= 2.0 else "misses"
    console.print(f"factor graph {med['factor_graph']:.3f} ms median per update: {verdict} the 2 ms target")


def register(app: typer.Typer) -> None:
    app.command("track-eval")(track_eval)
    bench_app.command("track")(bench_track)
