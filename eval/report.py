"""Plots (matplotlib, no display) and the Markdown report of a trajectory evaluation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_plots", "write_report"]

COLORS = {"fused": "tab:blue", "lidar_only": "tab:orange", "estimate": "tab:green"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(plot_dir: Path, arrays: dict, metrics: dict) -> list[Path]:
    """Top-down paths over truth, position error against time, altitude against time. Returns the PNG paths."""
    plt = _plt()
    plot_dir.mkdir(parents=True, exist_ok=True)
    truth = arrays["_truth"]
    names = [k for k in arrays if not k.startswith("_")]
    t0 = truth.t_ns[0]
    out = []

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.plot(truth.positions_xyz[:, 0], truth.positions_xyz[:, 1], "k-", lw=2.0, alpha=0.5, label=f"truth ({metrics['truth']['source']})")
    for n in names:
        p = arrays[n]["est"].positions_xyz
        ax.plot(p[:, 0], p[:, 1], "-", color=COLORS.get(n, None), lw=1.2,
                label=f"{n} (ATE {metrics[n]['ate_rmse_m']:.2f} m)")
    ax.set_xlabel("east x (m)")
    ax.set_ylabel("north y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(f"Top-down path, {metrics['alignment']} aligned")
    out.append(plot_dir / "path_topdown.png")
    fig.savefig(out[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4))
    for n in names:
        a = arrays[n]
        ax.plot((a["t_ns"] - t0) / 1e9, a["err"], color=COLORS.get(n, None), lw=1.0, label=n)
    floor = metrics["truth"].get("noise_floor_m")
    if floor:
        ax.axhline(floor, color="k", ls="--", lw=0.8, label="GNSS noise floor")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position error (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title("Absolute position error against time")
    out.append(plot_dir / "error_time.png")
    fig.savefig(out[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot((truth.t_ns - t0) / 1e9, truth.positions_xyz[:, 2], "k-", alpha=0.5, lw=2.0, label="truth")
    for n in names:
        a = arrays[n]
        ax.plot((a["t_ns"] - t0) / 1e9, a["est"].positions_xyz[:, 2], color=COLORS.get(n, None), lw=1.0, label=n)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("up z (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    ax.set_title("Altitude")
    out.append(plot_dir / "altitude.png")
    fig.savefig(out[-1], dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


def _fmt(v, digits=3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float | np.floating):
        return f"{v:.{digits}f}"
    return str(v)


ROWS = [
    ("ATE RMSE (m)", "ate_rmse_m"),
    ("ATE mean (m)", "ate_mean_m"),
    ("ATE median (m)", "ate_median_m"),
    ("ATE max (m)", "ate_max_m"),
    ("ATE horizontal RMSE (m)", "ate_horizontal_rmse_m"),
    ("ATE vertical RMSE (m)", "ate_vertical_rmse_m"),
    ("RPE 1 s translation RMSE (m)", "rpe_trans_rmse_m_1s"),
    ("RPE 1 s rotation RMSE (deg)", "rpe_rot_rmse_deg_1s"),
    ("RPE 10 m translation (%)", "rpe_trans_pct_10m"),
    ("RPE 10 m rotation (deg/m)", "rpe_rot_deg_per_m_10m"),
    ("RPE 100 m translation (%)", "rpe_trans_pct_100m"),
    ("RPE 100 m rotation (deg/m)", "rpe_rot_deg_per_m_100m"),
    ("KITTI drift (%)", "kitti_drift_pct"),
    ("KITTI drift (deg/m)", "kitti_drift_deg_per_m"),
    ("End-to-end drift (m)", "end_drift_m"),
    ("End-to-end drift (% of path)", "end_drift_pct"),
    ("Matched poses", "matched_poses"),
    ("Wall time per scan (ms)", "wall_ms_per_scan"),
]


def estimate_names(metrics: dict) -> list[str]:
    return [k for k, v in metrics.items() if isinstance(v, dict) and "ate_rmse_m" in v]


def write_report(path: Path, metrics: dict, plots: list[Path]) -> None:
    """A Markdown report: truth summary, the metrics table for every estimate, the plots."""
    names = estimate_names(metrics)
    tr = metrics["truth"]
    lines = [
        f"# Trajectory evaluation: {Path(metrics.get('recording', '')).name}",
        "",
        f"- Recording: `{metrics.get('recording', '')}`",
        f"- Truth: {tr['source']}, {tr['length_m']:.1f} m over {tr['duration_s']:.1f} s",
        f"- Alignment: {metrics['alignment']}"
        + (f" on the first {metrics['align_first_s']} s" if metrics.get("align_first_s") else ""),
    ]
    if tr["source"] == "gps":
        lines += [
            f"- GNSS: {tr['n_fixes']} fixes, {tr['n_no_fix']} without fix, "
            + (f"{tr['n_implausible']} with impossible positions dropped, " if tr.get("n_implausible") else "")
            + f"{tr['n_outliers']} outliers flagged and "
            f"not used, {len(tr['dropouts'])} dropouts; noise floor {_fmt(tr.get('noise_floor_m'))} m "
            "(an estimate closer to GNSS than this cannot be shown better by it)",
        ]
    never = metrics.get("fused_never_initialized", False)
    if never:
        n = sum(metrics["fused"].get("health_counts", {}).values())
        lines.append(f"- **The fused localizer never finished its initialisation**: all {n} of its poses are LIDAR "
                     "odometry alone, no IMU was fused (see Skipped input), so its column is not a fused result")
    if metrics.get("fused_over_lidar_only_ate") is not None:
        ratio = metrics["fused_over_lidar_only_ate"]
        lines.append(f"- Fused / LIDAR-only ATE RMSE: {ratio:.3f} (not a fused result)" if never
                     else f"- Fused / LIDAR-only ATE RMSE: **{ratio:.3f}**")
    lines += ["", "| metric | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for label, key in ROWS:
        lines.append(f"| {label} | " + " | ".join(_fmt(metrics[n].get(key)) for n in names) + " |")
    lines += ["", f"Skipped input: {metrics.get('skipped', 'n/a')}", ""]
    for p in plots:
        lines += [f"![{p.stem}](plots/{p.name})", ""]
    path.write_text("\n".join(lines))
