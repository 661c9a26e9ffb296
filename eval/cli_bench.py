"""``saa bench ...``: benchmarks. Each prints its figures next to a baseline measured in the same run, as ratios.

Other modules add their benchmark with ``bench_app.command("name")(function)`` in their own ``register``;
``saa bench camera`` (the camera confirmation rates of :mod:`eval.camera_rates`) lives here.
"""

from __future__ import annotations

import os
from pathlib import Path

import typer

bench_app = typer.Typer(help="Benchmarks: figures printed as ratios to a baseline run beside them.", no_args_is_help=True)

ROOT = Path(__file__).resolve().parents[1]
PAIR = "camera_lidar/lidar2camera_manual_calib"


def _shared_data() -> Path:
    return Path(os.environ.get("SAA_SHARED_DATA", ROOT.parent / "shared" / "data"))


def _parse_colours(items: list[str] | None) -> list[tuple[str, tuple[int, int, int]]] | None:
    """``name=B,G,R`` items (0-255) as (name, BGR); None when none were given."""
    from hw.errors import ConfigError

    if not items:
        return None
    out = []
    for item in items:
        name, _, bgr = item.partition("=")
        try:
            vals = tuple(int(v) for v in bgr.split(","))
        except ValueError:
            vals = ()
        if not name or len(vals) != 3 or not all(0 <= v <= 255 for v in vals):
            raise ConfigError(f"--colour: expected NAME=B,G,R with values 0-255 like black=15,15,15, got {item!r}")
        out.append((name, vals))
    return out


def bench_camera(
    trials: int = typer.Option(300, "--trials", min=1, help="Boxes placed wholly in the image per range and dt."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the placements, detection noise and drone attitudes."),
    ranges: str = typer.Option("4,6,8,10,12,15", "--ranges", help="Target ranges from the camera (m), comma-separated."),
    dts: str = typer.Option("0,0.017", "--dts", help="Scan-to-frame offsets (s); 0.017: a 30 Hz webcam's worst."),
    scale: float = typer.Option(
        1.0, "--scale", help="Resample the image and its intrinsics by this factor first (e.g. 0.433 = fx 914 px, "
        "the rig's 720p webcam).",
    ),
    colour: list[str] = typer.Option(
        None, "--colour", help="Drone colour NAME=B,G,R (repeat); default dark=40,40,40 and light=190,190,190.",
    ),
    exact: bool = typer.Option(
        False, "--exact-position", help="Detections at the drone (no LIDAR position noise): the image test alone.",
    ),
    json_out: Path = typer.Option(None, "--json", help="Also write every count and rate to this JSON file."),
) -> None:
    """Camera confirmation on the real LIDAR-camera pair's image: how often a drone-sized LIDAR box is confirmed
    where there is no drone (false rate) and around a Phantom 4 silhouette drawn into the image (true rate, dark
    and light grey), per range and scan-to-frame offset. Background real, target synthetic. Time per confirmation
    is printed against the baseline of one full-frame BGR-to-Lab conversion measured in the same run."""
    import time

    import cv2
    import numpy as np
    from rich.console import Console
    from rich.table import Table
    from tqdm import tqdm

    from eval import camera_rates as cr
    from eval.jsonio import dumps_json
    from hw.camera_files import read_extrinsic_json, read_image, read_intrinsics
    from hw.errors import ConfigError

    try:
        ranges_m = [float(v) for v in ranges.split(",")]
        dts_s = [float(v) for v in dts.split(",")]
    except ValueError as err:
        raise ConfigError(f"--ranges / --dts: expected comma-separated numbers, got {ranges!r} / {dts!r}") from err
    colours = _parse_colours(colour) or [("dark", cr.DARK_BGR), ("light", cr.LIGHT_BGR)]
    folder = _shared_data() / PAIR
    if not folder.is_dir():
        raise cr.CameraRatesError(f"bench camera: the real LIDAR-camera pair {folder} is not there (set "
                                  f"SAA_SHARED_DATA to the shared data folder)")
    image = read_image(folder / "0.png")
    # The image is 1920x1200 although the JSON says 1080 rows (shared data README): the given K at the image's size.
    intr = read_intrinsics(folder / "center_camera-intrinsic.json", (image.shape[1], image.shape[0]))
    T_cam_lidar = read_extrinsic_json(folder / "top_center_lidar-to-center_camera-extrinsic.json")
    image, intr, cut = cr.trim_dead_border(image, intr)
    image, intr = cr.scale_camera(image, intr, scale)
    T_world_cam = np.linalg.inv(T_cam_lidar)  # world = the LIDAR frame (level on the car: z up)

    lab_s = []
    for _ in range(20):
        t0 = time.perf_counter()
        cv2.cvtColor(image, cv2.COLOR_BGR2LAB)
        lab_s.append(time.perf_counter() - t0)
    lab_ms = float(np.median(lab_s)) * 1e3
    with tqdm(total=len(ranges_m) * len(dts_s), desc="bench camera", unit=" cells", leave=False, disable=None) as bar:
        res = cr.confirm_rates(image, intr, T_world_cam, ranges_m, dts_s, trials, seed, colours=colours,
                               detection_noise=not exact, timer=time.perf_counter, progress=lambda: bar.update(1))

    def rate(t: dict) -> str:
        return f"{t['rate']:.3f} {t['confirmed']}/{t['judged']}" if t["judged"] else "-"

    names = [n for n, _ in colours]
    trimmed = ", ".join(f"{k} {v}" for k, v in cut.items() if v) or "none"
    con = Console()
    table = Table(title=f"camera confirmation on the real image {intr.width_px}x{intr.height_px} px, fx "
                        f"{intr.K[0, 0]:.0f} px (dead border lines trimmed: {trimmed}); Phantom 4 box "
                        f"{' x '.join(f'{e:.3g}' for e in res['extent_m'])} m, {trials} boxes per row, seed {seed}"
                        f"{', detections at the drone' if exact else ''}; background real, drone drawn")
    for col in ("range m", "span px", "dt s", "false", *(f"true {n}" for n in names), "ms", "x Lab"):
        table.add_column(col, justify="right")
    for c in res["cells"]:
        ms = c["s_per_confirmation"] * 1e3
        table.add_row(f"{c['range_m']:g}", f"{c['span_px']:.0f}", f"{c['dt_s']:g}", rate(c["false"]),
                      *(rate(c["true"][n]) for n in names), f"{ms:.1f}", f"{ms / lab_ms:.2f}")
    for t in res["totals"]:
        table.add_row("all", "", f"{t['dt_s']:g}", rate(t["false"]), *(rate(t["true"][n]) for n in names), "", "",
                      style="bold")
    con.print(table)
    sides = Table(title="all ranges, by where the target is: above / below the camera's horizon")
    for col in ("dt s", "side", "false", *(f"true {n}" for n in names)):
        sides.add_column(col, justify="right")
    for t in res["totals"]:
        for side in ("above", "below"):
            sides.add_row(f"{t['dt_s']:g}", side, rate(t["false"]["by_side"][side]),
                          *(rate(t["true"][n]["by_side"][side]) for n in names))
    con.print(sides)
    not_judged = {}
    for t in res["totals"]:
        for tally in (t["false"], *t["true"].values()):
            for k, v in tally["not_judged"].items():
                not_judged[k] = not_judged.get(k, 0) + v
    redrawn = sum(c["redrawn"] for c in res["cells"])
    con.print(f"not judged (left out of the rates): {not_judged or 'none'}; placements drawn again because their "
              f"grown box left the image: {redrawn}. ms: mean time of one confirm_in_image; x Lab: that over the baseline, "
              f"BGR-to-Lab of the whole frame, {lab_ms:.1f} ms (median of 20). 95 % intervals and the above/below "
              f"split of every row: --json")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        res["image"] = {"folder": str(folder), "trimmed_lines": cut, "scale": scale, "lab_frame_ms": lab_ms}
        json_out.write_text(dumps_json(res, indent=1))
        con.print(f"wrote {json_out}")


bench_app.command("camera")(bench_camera)


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
