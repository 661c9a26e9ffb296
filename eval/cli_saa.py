"""``saa saa-eval``: the closed-loop encounter battery of issue 7 (none vs potential field vs predictive)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import typer

ROOT = Path(__file__).resolve().parents[1]


def _default_tracks() -> Path:
    return Path(os.environ.get("SAA_SHARED_DATA", ROOT.parent / "shared" / "data")) / "uav_tracks"


def saa_eval(
    encounters: int = typer.Option(1000, "--encounters", min=1, help="Number of encounters."),
    seed: int = typer.Option(0, "--seed", min=0, help="Random seed of the encounter draw (>= 0)."),
    out: Path = typer.Option(..., "--out", help="Output folder (created)."),
    workers: int = typer.Option(0, "--workers", min=0, help="Processes (0 = all CPUs)."),
    ray: str = typer.Option(None, "--ray", help="Run on Ray: cluster address, or 'local' for a local Ray."),
    config: Path = typer.Option(
        None, "--config", help="Root config YAML (saa config show): its guidance section is flown, the other "
        "sections are checked; it may also hold an 'encounters:' section.",
    ),
    tracks: Path = typer.Option(
        None, "--tracks", help="Folder of real drone tracks (default: uav_tracks in $SAA_SHARED_DATA, else in "
        "../shared/data).",
    ),
    tracker: str = typer.Option(None, "--tracker", help="factor_graph (default), cv_kf, thesis_kf or simple_cv."),
    sensing: str = typer.Option(
        None, "--sensing", help="detection_model (default: the VLP-16 detection model) or lidar (every sweep "
        "ray-cast and the perception chain run on the points; about 10x slower).",
    ),
    examples: int = typer.Option(6, "--examples", min=0, help="Encounters drawn top-down in examples.png."),
    only: str = typer.Option(
        None, "--only", help="Fly only these encounter indices of the N drawn (comma-separated, e.g. 28,69): rerun "
        "single encounters of a battery exactly as they were drawn.",
    ),
) -> None:
    """Fly N encounters under all three policies and write metrics.json, report.json, encounters.csv and plots."""
    import contextlib
    import time

    import yaml
    from pydantic import ValidationError
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    from eval import encounters as enc
    from eval.config import SaaConfig, config_from_mapping
    from eval.config_files import read_yaml_mapping, validation_text
    from eval.jsonio import dumps_json
    from hw.errors import ConfigError
    from saa_guidance.config import GuidanceConfig

    console = Console()
    raw = {}
    if config is not None:
        raw = read_yaml_mapping(config, "config")
        root = set(SaaConfig.model_fields)
        unknown = set(raw) - root - {"encounters"}
        if unknown:
            raise ConfigError(f"{config}: unknown section(s) {sorted(unknown)} (expected encounters and the root "
                              f"configuration's {', '.join(root)})")
    others = sorted(set(raw) - {"guidance", "encounters"})
    if others:
        # the root configuration (saa config show), which drives every command: checked whole, its guidance used
        gcfg = config_from_mapping({k: v for k, v in raw.items() if k != "encounters"}, str(config)).guidance
        console.print(f"[dim]{config}: the battery flies its own simulated vehicle and sensing: it uses the guidance "
                      f"and encounters sections; {', '.join(others)} checked, not used[/dim]")
    else:
        gcfg = GuidanceConfig.from_mapping(raw.get("guidance"), where=f"{config or 'defaults'}: guidance")
    section = raw.get("encounters") or {}
    if not isinstance(section, dict):  # in the words config show gives for it
        raise ConfigError(f"{config}: encounters: Input should be a valid dictionary or instance of EncounterConfig")
    ecfg_raw = dict(section)
    if tracker is not None:
        ecfg_raw["tracker"] = tracker
    if sensing is not None:
        ecfg_raw["sensing"] = sensing
    try:
        ecfg = enc.EncounterConfig.model_validate(ecfg_raw)
    except ValidationError as err:
        raise ConfigError(f"{config or 'defaults'}: encounters: {validation_text(err)}") from err

    picked = None
    if only is not None:
        try:
            picked = sorted({int(x) for x in only.split(",") if x.strip()})
        except ValueError as err:
            raise ConfigError(f"--only: expected comma-separated encounter indices, got {only!r}") from err
        if not picked or any(not 0 <= i < encounters for i in picked):
            raise ConfigError(f"--only: indices must be in 0..{encounters - 1}, got {only!r}")

    tracks_dir = tracks or _default_tracks()
    real = None
    if tracks_dir.is_dir():
        from hw.recording import SkipCounter

        track_skips = SkipCounter()
        real = enc.load_uav_tracks(tracks_dir, ecfg.dt_s, track_skips)
        if track_skips:
            console.print(f"[yellow]real tracks: skipped {track_skips.summary()}[/]")
    elif tracks is not None and tracks.exists():
        raise NotADirectoryError(f"--tracks {tracks}: not a folder (expected a folder of *.csv drone tracks)")
    elif tracks is not None:
        raise FileNotFoundError(f"tracks folder not found: {tracks}")
    else:
        console.print(f"[yellow]no real tracks at {tracks_dir}: the real_track encounter kind is left out[/]")

    specs = enc.generate_encounters(encounters, seed, ecfg, real)
    if picked is not None:
        specs = [specs[i] for i in picked]
    if ray is not None:  # a missing Ray, or a cluster that does not answer, fails here and in bounded time
        from eval.distributed import connect_ray, require_ray

        require_ray()
        if ray not in ("", "local"):  # run_battery starts the local one itself
            connect_ray(ray)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: is a file, not a folder")
    # The folder is made before the battery (a path that cannot be made fails now, not after an hour of flying), and
    # removed again if the battery does not finish: config.yaml is written with the results, so a folder holding
    # one describes a finished run (and a rerun into an old run's folder never leaves its results under a new config).
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    n_workers = workers or (os.cpu_count() or 1)
    where = f"Ray ({ray})" if ray is not None else f"{n_workers} process(es)"
    console.print(f"{len(specs)} encounters x {len(enc.POLICIES)} policies on {where}, tracker {ecfg.tracker}, "
                  f"sensing {ecfg.sensing}")
    t0 = time.perf_counter()
    try:
        with tqdm(total=len(specs), unit="enc") as bar:
            rows = enc.run_battery(specs, ecfg, gcfg, workers=n_workers, ray_address=ray, progress=bar.update)
    except BaseException:  # an error or Ctrl-C: nothing of this run was written into the folder
        if created:
            with contextlib.suppress(OSError):  # not empty: someone else wrote there meanwhile, leave it
                out.rmdir()
        raise
    wall = time.perf_counter() - t0
    metrics, report = enc.aggregate(rows)
    report["wall_time_s"] = wall
    report["workers"] = n_workers if ray is None else f"ray:{ray}"
    (out / "config.yaml").write_text(
        yaml.safe_dump({"guidance": gcfg.model_dump(mode="json"), "encounters": ecfg.model_dump(mode="json"),
                        "encounters_n": encounters, "seed": seed, "tracks": str(tracks_dir) if real else None},
                       sort_keys=False)
    )
    (out / "metrics.json").write_text(dumps_json(metrics))
    (out / "report.json").write_text(dumps_json(report))
    enc.write_encounter_table(rows, out / "encounters.csv")
    enc.write_plots(rows, specs, out, ecfg, gcfg, n_examples=examples)

    table = Table(title=f"saa-eval: {len(specs)} encounters, {metrics['feasible']} feasible ({wall:.0f} s)")
    for col in ("policy", "NMAC rate", "LoWC rate", "NMAC RR", "NMAC in env.", "RR in env.", "min sep p5",
                "dev p95", "return p95", "jerk p95"):
        table.add_column(col, justify="right")
    for p in enc.POLICIES:
        m = metrics["policies"][p]
        f = report["feasible"].get(p, {})
        table.add_row(
            p, f"{m['nmac_rate']:.3f}", f"{m['lowc_rate']:.3f}", f"{m['risk_ratio_nmac']:.3f}",
            str(f.get("nmac_count", "-")), f"{f.get('risk_ratio_nmac', float('nan')):.3f}",
            f"{m['min_sep_p5_m']:.2f} m", f"{m['max_dev_p95_m']:.2f} m",
            f"{m['return_time_p95_s']:.1f} s" if math.isfinite(m["return_time_p95_s"]) else "not bounded",
            f"{m['peak_jerk_p95_mps3']:.2f}",
        )
    console.print(table)
    al = report["all"]
    console.print(
        "not back on the path when the encounter ended (return p95 counts them as never returned; at their "
        "excursion so far it would be): " + ", ".join(
            f"{p} {al[p]['not_returned_count']} ({al[p]['return_time_p95_observed_s']:.1f} s)" for p in enc.POLICIES)
    )
    console.print("feasibility: " + ", ".join(f"{k}: {v}" for k, v in report["feasibility_reasons"].items()))
    fj = report["feasible_jerk_aware"]
    console.print(
        f"jerk-aware envelope (issue's formula + v_c a_max/(2 j_max)): {metrics['feasible_jerk_aware']} feasible; "
        + ", ".join(f"{p} NMAC {fj[p]['nmac_count']} (RR {fj[p]['risk_ratio_nmac']:.3f})" for p in enc.POLICIES
                    if p in fj)
    )
    hs = report["feasible"].get("predictive", {}).get("nmac_hindsight")
    if hs is not None:
        console.print("predictive NMACs inside the envelope, in hindsight (a probe with the intruder's track had a "
                      "candidate clear of its true path / the first such probe was already too late / never "
                      "tracked): " + ", ".join(f"{k}: {v}" for k, v in hs.items()))
    rs = report["feasible"].get("predictive", {}).get("nmac_resolvable")
    if rs is not None:
        console.print("predictive NMACs inside the envelope, with perfect knowledge (some constant setpoint from the "
                      "first detectable scan, through the latency and the autopilot model, clears the true path / "
                      "none does): " + ", ".join(f"{k}: {v}" for k, v in rs.items() if k != "not checked"))
    console.print(f"wrote {out}/metrics.json, report.json, encounters.csv, config.yaml and plots")


def _same(a, b) -> bool:
    """Deep equality of two battery rows (NaN equals NaN, arrays element-wise)."""
    import math

    import numpy as np

    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def bench_encounters(
    encounters: int = typer.Option(24, "--encounters", min=1, help="Encounters to time: the first N of the draw."),
    seed: int = typer.Option(7, "--seed", min=0, help="Seed of the draw (of 1000 encounters, as the official battery)."),
    workers: int = typer.Option(0, "--workers", min=0, help="Processes of the parallel run (0 = all CPUs)."),
) -> None:
    """Battery throughput: the same encounters (all three policies each) run serially in this process as the
    baseline, then over worker processes; the rows must be identical. Prints seconds per encounter, the speed-up
    against the serial run and the projected time of a 1000-encounter battery."""
    import time

    from rich.console import Console
    from rich.table import Table

    from eval import encounters as enc
    from hw.errors import SaaError

    console = Console()
    ecfg = enc.EncounterConfig()
    tracks_dir = _default_tracks()
    real = enc.load_uav_tracks(tracks_dir, ecfg.dt_s) if tracks_dir.is_dir() else None
    # the first N of a 1000-encounter draw: the same encounters as the official battery's first N
    specs = enc.generate_encounters(max(1000, encounters), seed, ecfg, real)[:encounters]
    n_workers = workers or (os.cpu_count() or 1)
    t0 = time.perf_counter()
    serial = enc.run_battery(specs, ecfg, workers=1)
    t_serial = time.perf_counter() - t0
    t0 = time.perf_counter()
    parallel = enc.run_battery(specs, ecfg, workers=n_workers)
    t_par = time.perf_counter() - t0
    differ = ([a["index"] for a, b in zip(serial, parallel, strict=True) if not _same(a, b)]
              if len(serial) == len(parallel) else [r["index"] for r in serial])
    table = Table(title=f"encounter battery, first {encounters} of seed {seed} ({len(enc.POLICIES)} policies each"
                        f"{'' if real else ', no real tracks'})")
    for col in ("run", "wall s", "s / encounter", "x serial", "1000 encounters"):
        table.add_column(col, justify="right")
    for name, t in (("serial (baseline)", t_serial), (f"{n_workers} processes", t_par)):
        table.add_row(name, f"{t:.1f}", f"{t / encounters:.2f}", f"{t_serial / t:.2f}",
                      f"{t / encounters * 1000 / 60:.1f} min")
    console.print(table)
    if differ:
        raise SaaError(f"bench encounters: the parallel run's rows differ from the serial run's for encounter(s) "
                       f"{differ[:10]}")
    console.print(f"the {encounters} rows of the parallel run are identical to the serial run's; parallel "
                  f"efficiency {t_serial / t_par / n_workers:.2f} per process")


def register(app: typer.Typer) -> None:
    from eval.cli_bench import bench_app

    app.command("saa-eval")(saa_eval)
    bench_app.command("encounters")(bench_encounters)
