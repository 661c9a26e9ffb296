"""``saa demo``: the built-in default run.

Simulates a hexacopter flight with an intruder over the generated city (a real ROS 2 bag, as ``saa sim flight``
writes), evaluates the GPS-independent localizer and the KISS-ICP-only baseline on it exactly as ``saa eval-traj``
does, detects and tracks the intruder with the fused poses, flies a short closed-loop encounter battery under the
three guidance policies (as ``saa saa-eval`` does, :mod:`eval.encounters`), and prints where the report is.

Parallel by default (the machine this must run in 3 minutes on has 2 cores): the encounter battery needs nothing
from the flight and runs in a worker process from the start; the KISS-ICP-only baseline runs in a second worker while
this process runs the fused localizer on the same bag (each localizer is independent of the other: ``saa eval-traj``
merely streams the recording once through both). The metrics are those of ``evaluate_recording``; ``parallel=False``
runs everything in this process, one stage after the other.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from eval.jsonio import dumps_json
from eval.trajectory import EvalError

__all__ = ["AVOIDANCE_ENCOUNTERS", "run_demo", "run_demo_avoidance"]

AVOIDANCE_ENCOUNTERS = 24  # 4 x the 6 kinds' share, a few seconds each: the demo's summary, not a statistic


def run_demo(
    out: Path,
    seed: int = 7,
    duration_s: float = 60.0,
    encounters: int = AVOIDANCE_ENCOUNTERS,
    parallel: bool = True,
) -> dict:
    """Run the demo into ``out`` (created; a previous demo's bag there is replaced). Returns the metrics, with
    ``intruder_tracking``, ``avoidance`` and ``timings`` (wall and CPU seconds per stage) added.

    encounters: size of the avoidance battery (0: none). parallel: run the battery and the KISS-ICP-only
    localizer in two worker processes (see the module docstring); False: all in this process, in turn.
    """
    from rich.console import Console

    from eval.cli_eval import summary_table
    from eval.cli_sim import write_records
    from eval.config import SaaConfig
    from eval.eval_traj import EvalOptions, evaluate_recording
    from eval.sim import FlightConfig, simulate_flight

    if not 60.0 <= duration_s <= 120.0:
        raise EvalError(f"demo duration must be 60-120 s, got {duration_s}")
    if encounters < 0:
        raise EvalError(f"demo encounters must be >= 0, got {encounters}")
    console = Console()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "flight.bag"
    if bag.exists():
        # Only ever our own previous output: a bag folder written by an earlier demo into this folder.
        if not (bag.is_dir() and ((bag / "metadata.yaml").exists() or any(bag.glob("*.mcap")))):
            raise EvalError(f"{bag} exists and is not a bag written by the demo; choose another --out")
        shutil.rmtree(bag)
    timings: dict[str, dict] = {}
    t_all, c_all = time.perf_counter(), time.process_time()
    worker_cpu = 0.0

    pool = fut = None
    avoid_dir = out / "avoidance"
    if parallel:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # Both workers are forked now, before any thread (progress bars, TBB) or the localizer's libraries exist.
        pool = ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("fork"))
        for f in [pool.submit(_noop) for _ in range(2)]:
            f.result()
    if encounters and pool is not None:
        fut = pool.submit(run_demo_avoidance, str(avoid_dir), encounters, seed)
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        cfg = FlightConfig(seed=seed, duration_s=duration_s, intruder=True)
        console.print(f"[bold]1/4[/bold] simulating a {duration_s:.0f} s flight with an intruder (seed {seed}) -> {bag}")
        records = simulate_flight(cfg)
        first = next(records)
        counts, span, path_m = write_records(bag, _chain(first, records), duration_s, first.t_ns)
        timings["simulation"] = _stage(t0, c0)
        console.print(f"    {sum(counts.values())} messages, {span:.1f} s, path {path_m:.0f} m, in "
                      f"{timings['simulation']['wall_s']:.1f} s")

        console.print("[bold]2/4[/bold] localizing (fused and KISS-ICP-only) and evaluating against truth")
        t1, c1 = time.perf_counter(), time.process_time()
        saa_cfg = SaaConfig()
        if pool is not None:
            metrics, worker_cpu = _evaluate_split(bag, out, saa_cfg, pool)
        else:
            metrics = evaluate_recording(bag, out, saa_cfg, EvalOptions())
        timings["evaluation"] = _stage(t1, c1, worker_cpu)
        console.print(summary_table([metrics]))
        ratio = metrics.get("fused_over_lidar_only_ate")
        if ratio is not None:
            console.print(f"fused / KISS-ICP-only ATE RMSE: {ratio:.3f}")

        console.print("[bold]3/4[/bold] detecting and tracking the intruder with the fused poses")
        t2, c2 = time.perf_counter(), time.process_time()
        tracking = _tracking_summary(bag, out, saa_cfg)
        timings["tracking"] = _stage(t2, c2)
        metrics["intruder_tracking"] = tracking
        (out / "tracking.json").write_text(dumps_json(tracking) + "\n")
        console.print(_table("Intruder detection and tracking", tracking))
        with open(out / "report.md", "a") as fh:
            fh.write("\n## Intruder detection and tracking (fused poses)\n\n| metric | value |\n|---|---|\n")
            for k, v in tracking.items():
                fh.write(f"| {k} | {_fmt(v)} |\n")

        if encounters:
            console.print(f"[bold]4/4[/bold] avoidance: {encounters} encounters x 3 policies "
                          f"({'in a worker process since the start' if fut is not None else 'now'})")
            t3 = time.perf_counter()
            avoid = fut.result() if fut is not None else run_demo_avoidance(str(avoid_dir), encounters, seed)
            # Wall: what the demo waited for here; the battery's own wall/CPU come from its process.
            timings["avoidance"] = {"wall_s": avoid.pop("wall_s"), "cpu_s": avoid.pop("cpu_s"),
                                    "waited_s": time.perf_counter() - t3}
            metrics["avoidance"] = avoid
            console.print(_avoidance_table(avoid))
            _append_avoidance_report(out / "report.md", avoid)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    # CPU of this process plus the workers' (the KISS-ICP-only localizer, the battery when it ran in a worker).
    worker_cpu += timings["avoidance"]["cpu_s"] if fut is not None else 0.0
    timings["total"] = {"wall_s": time.perf_counter() - t_all, "cpu_s": time.process_time() - c_all + worker_cpu}
    metrics["timings"] = timings
    (out / "timings.json").write_text(dumps_json(timings) + "\n")
    console.print("time (wall / CPU s): " + ", ".join(
        f"{k} {v['wall_s']:.1f} / {v['cpu_s']:.1f}" for k, v in timings.items()))
    console.print(f"report: {out / 'report.md'}")
    return metrics


def _stage(t0: float, c0: float, extra_cpu_s: float = 0.0) -> dict:
    return {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0 + extra_cpu_s}


def _noop() -> None:
    return None


def _localize_in_worker(bag: str, mode: str, nav_cfg):
    """One localizer over the demo's bag (top-level: runs in a worker process). Returns (RunResult, CPU s)."""
    from eval.eval_traj import run_localizers

    c0 = time.process_time()
    run = run_localizers(bag, nav_cfg, modes=(mode,))
    return run, time.process_time() - c0


def _evaluate_split(bag: Path, out: Path, saa_cfg, pool) -> tuple[dict, float]:
    """``evaluate_recording(bag, out, saa_cfg, EvalOptions())`` with the KISS-ICP-only localizer in a worker
    process and the fused one here; the same steps otherwise (the demo's bag always holds truth poses).
    Returns (metrics, the worker's CPU seconds)."""
    from eval.eval_traj import (
        EvalOptions,
        choose_truth_stream,
        evaluate_run,
        load_truth_poses,
        run_localizers,
        write_outputs,
    )

    opts = EvalOptions(lever_arm_m=tuple(saa_cfg.rig.gnss_lever_arm_m))  # as evaluate_recording fills it in
    other = pool.submit(_localize_in_worker, str(bag), "lidar_only", saa_cfg.nav)
    run = run_localizers(bag, saa_cfg.nav, modes=("fused",))
    lo, lo_cpu = other.result()
    run.estimates.update(lo.estimates)
    run.health.update(lo.health)
    run.wall_s.update(lo.wall_s)
    run.skipped += "".join(f"; localizer {p}" for p in lo.skipped.split("; localizer ")[1:])
    stream = choose_truth_stream(run.streams, opts.truth, str(bag))
    if stream is not None:
        run.truth_poses = load_truth_poses(bag, stream)
        run.truth_note = stream
    metrics, arrays = evaluate_run(run, opts)
    write_outputs(out, metrics, arrays, run, saa_cfg.to_yaml())
    return metrics, lo_cpu


def run_demo_avoidance(out_dir: str, encounters: int, seed: int) -> dict:
    """The demo's encounter battery (``eval.encounters`` defaults, synthetic kinds only so that the demo needs no
    shared data) into ``out_dir``: metrics.json, report.json, encounters.csv, config.yaml and the battery's plots.

    Returns a summary: per policy NMAC and loss-of-well-clear rates, NMAC risk ratio, 5th-percentile separation,
    95th-percentile deviation and return time; the feasible count; the process's wall and CPU seconds.
    (Top-level so that a process pool can run it.)"""
    import yaml

    from eval import encounters as enc
    from saa_guidance.config import GuidanceConfig

    t0, c0 = time.perf_counter(), time.process_time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ecfg, gcfg = enc.EncounterConfig(), GuidanceConfig()
    (out / "config.yaml").write_text(yaml.safe_dump(
        {"guidance": gcfg.model_dump(mode="json"), "encounters": ecfg.model_dump(mode="json"),
         "encounters_n": encounters, "seed": seed, "tracks": None}, sort_keys=False))
    specs = enc.generate_encounters(encounters, seed, ecfg, None)
    rows = enc.run_battery(specs, ecfg, gcfg, workers=1)
    metrics, report = enc.aggregate(rows)
    (out / "metrics.json").write_text(dumps_json(metrics))
    (out / "report.json").write_text(dumps_json(report))
    enc.write_encounter_table(rows, out / "encounters.csv")
    enc.write_plots(rows, specs, out, ecfg, gcfg, n_examples=3)
    keys = ("nmac_rate", "lowc_rate", "risk_ratio_nmac", "min_sep_p5_m", "max_dev_p95_m", "return_time_p95_s")
    return {
        "encounters": metrics["encounters"],
        "feasible": metrics["feasible"],
        "policies": {p: {k: metrics["policies"][p][k] for k in keys} for p in enc.POLICIES},
        "nmac_in_envelope": {p: report["feasible"].get(p, {}).get("nmac_count") for p in enc.POLICIES},
        "dir": str(out),
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
    }


def _avoidance_table(av: dict):
    from rich.table import Table

    t = Table(title=f"Avoidance: {av['encounters']} encounters, {av['feasible']} feasible")
    # Short headers (units in the caption): the table must fit an 80-column terminal.
    t.add_column("policy", no_wrap=True)
    for col in ("NMAC", "LoWC", "RR", "env.", "sep p5", "dev p95", "ret p95"):
        t.add_column(col, justify="right")
    for p, m in av["policies"].items():
        t.add_row(p, _fmt(m["nmac_rate"]), _fmt(m["lowc_rate"]), _fmt(m["risk_ratio_nmac"]),
                  _fmt(av["nmac_in_envelope"][p]), _fmt(m["min_sep_p5_m"], digits=2), _fmt(m["max_dev_p95_m"], digits=2),
                  _fmt(m["return_time_p95_s"], digits=1))
    t.caption = ("NMAC / LoWC: rates over all encounters; RR: NMAC risk ratio against no avoidance; env.: NMACs"
                 " inside the feasibility envelope; sep p5 (m): 5th-percentile minimum separation; dev p95 (m),"
                 " ret p95 (s): 95th-percentile path deviation and return time")
    return t


def _append_avoidance_report(path: Path, av: dict) -> None:
    with open(path, "a") as fh:
        fh.write(f"\n## Avoidance (closed-loop encounter battery, {av['encounters']} encounters, "
                 f"{av['feasible']} inside the feasibility envelope)\n\n")
        fh.write("| policy | NMAC rate | LoWC rate | NMAC risk ratio | NMAC in envelope | min sep p5 (m) "
                 "| deviation p95 (m) | return p95 (s) |\n|---|---|---|---|---|---|---|---|\n")
        for p, m in av["policies"].items():
            fh.write(f"| {p} | {_fmt(m['nmac_rate'])} | {_fmt(m['lowc_rate'])} | {_fmt(m['risk_ratio_nmac'])} | "
                     f"{_fmt(av['nmac_in_envelope'][p])} | {_fmt(m['min_sep_p5_m'])} | {_fmt(m['max_dev_p95_m'])} | "
                     f"{_fmt(m['return_time_p95_s'])} |\n")
        fh.write("\n![separation](avoidance/separation_hist.png)\n![examples](avoidance/examples.png)\n"
                 "![envelope](avoidance/feasibility_envelope.png)\n\nAll files: `avoidance/` (metrics.json, "
                 "report.json, encounters.csv, config.yaml); a full battery: `saa saa-eval --encounters 1000`.\n")


def _tracking_summary(bag: Path, out: Path, saa_cfg) -> dict:
    """Detection and tracking on the flight, with the ownship pose from the fused estimate (never the truth)."""
    from eval.flight_perception import track_flight, write_track_files
    from eval.trajectory import align, associate
    from eval.tum import read_tum

    fused = read_tum(out / "fused.tum")
    a = associate(fused, read_tum(out / "truth.tum"))
    al = align(a.est, a.ref, "se3")  # only to move the intruder's truth into the estimate's world for scoring
    summary, dets, truth = track_flight(
        bag, fused, saa_cfg.nav.body_from_lidar(), (al.R, al.t), perception=saa_cfg.perception, tracker=saa_cfg.tracker
    )
    write_track_files(out, dets, truth)  # for `saa track-eval intruder_truth.csv --detections detections.csv`
    return summary


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return "n/a" if v != v else f"{v:.{digits}f}"
    return str(v)


def _table(title: str, tr: dict):
    from rich.table import Table

    t = Table(title=title)
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in tr.items():
        t.add_row(k, _fmt(v))
    return t


def _chain(first, rest):
    yield first
    yield from rest
