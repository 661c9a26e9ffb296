"""Tracking evaluation (app logic of ``saa track-eval``): real drone trajectories -> simulated VLP-16 detections ->
the four trackers on the same detections -> metrics, plots.

File I/O lives here (the tracking package is pure):

* :func:`read_track_csv`: a motion-capture track (``secs,nsecs,x,y,z`` columns, metres, world frame; other columns
  ignored), sorted by time;
* :func:`resample_track`: onto the LIDAR scan grid (10 Hz). The TIERS captures deliver their header stamps in bursts
  (pairs 10 us apart, then 20 ms gaps) and have real gaps of up to 1.5 s and the odd single-sample glitch, so:
  samples implying more than ``max_speed_mps`` against both neighbours are dropped (counted), the grid is linearly
  interpolated, and grid times interpolated across a hole longer than ``max_gap_s`` are marked invalid (no truth:
  no detection is simulated and no error is scored there);
* :func:`read_detections_csv`: detections from elsewhere (e.g. a simulated flight): ``t_ns,x,y,z`` plus optional
  ``cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz`` (world, m / m^2), one row per detection, scans grouped by ``t_ns``.

Scoring (per track file, then over all of them): at every scan the tracker's track for the intruder is the confirmed
or coasting track nearest the truth within ``assoc_radius_m``. Errors are scored on the scans where *every* tracker
has such a track (so no tracker looks better by dropping hard stretches), predictions at ``t + h`` only where the
truth at ``t + h`` is valid.

* position / velocity RMSE of the estimate; prediction RMSE and 95th percentile at each horizon;
* NEES of the position (3 dof) and NIS of the associated updates, averaged, against the two-sided 95 % band of the
  time average, ``[chi2_{3K}(0.025) / K, chi2_{3K}(0.975) / K]`` for K samples (Bar-Shalom et al., 5.4.2); the
  samples are correlated in time, which this textbook band ignores, so it is a strict test;
* time to confirm (first target detection to first confirmed track on it) and track drops (changes of the track id
  following the target after the first confirmation).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field

from eval.jsonio import dumps_json
from hw.config_base import StrictConfig
from hw.errors import ConfigError, ReaderError, SaaError
from hw.recording import SkipCounter, drop_stamp_glitches
from saa_perception.detection_model import DetectionModel, DetectionModelConfig
from saa_perception.tracking import TrackerConfig, build_tracker
from saa_perception.types import Detection

__all__ = [
    "EvalConfig",
    "TrackData",
    "TrackFileError",
    "attach_detections",
    "calibrate_fg_q",
    "check_target_detected",
    "evaluate",
    "grid_search_cv",
    "load_track",
    "metrics_json",
    "tracker_configs",
    "default_detection_model",
    "read_detections_csv",
    "read_track_csv",
    "resample_track",
    "run_tracker",
    "simulate_detections",
    "write_outputs",
]

REQUIRED_COLUMNS = ("secs", "nsecs", "x", "y", "z")
# The TIERS tracks' stamps only ever step forwards, by at most 1.52 s (tello_track_3); a stamp thrown more than
# STAMP_JUMP_S off the stream (the samples after it do not follow it) is corrupt, and a hole longer than MAX_HOLE_S
# (a 10 Hz grid of 600 scans without truth) is not one flight
STAMP_JUMP_S = 1.0
MAX_HOLE_S = 60.0
HORIZON_KEYS = ("0.5", "1", "2", "3")


class TrackFileError(ReaderError):
    """A track or detections file that cannot be read: missing file or columns, bad numbers."""


class EvalConfig(StrictConfig):
    """Settings of a tracking evaluation (written into the run folder)."""

    rate_hz: float = Field(10.0, gt=0, description="LIDAR scan rate the tracks are resampled to")
    max_gap_s: float = Field(0.25, gt=0, description="grid times inside a longer sample hole have no truth")
    max_speed_mps: float = Field(20.0, gt=0, description="motion-capture glitch threshold")
    target: str = "phantom4"
    ownship_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    pd_override: float | None = Field(1.0, ge=0, le=1, description="None: the geometric VLP-16 Pd")
    noise_sigma_m: float | None = Field(0.2, gt=0, description="None: the range-dependent noise model")
    clutter_rate: float = Field(0.02, ge=0)
    seed: int = Field(0, ge=0)
    assoc_radius_m: float = Field(2.0, gt=0)
    horizons_s: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0)
    cv_q_grid: tuple[float, ...] = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0)
    factor_graph_q: float | None = Field(None, gt=0, description="None: chosen by NIS from factor_graph_q_grid")
    factor_graph_q_grid: tuple[float, ...] = (0.5, 1.0, 2.0)
    lag_s: float = Field(2.0, gt=0)


# ---------------------------------------------------------------------------------------------------------- reading
def _open_text(path: Path, what: str):
    """``path`` as text for the csv module, after checking it is UTF-8 text (a binary file fails here, by name)."""
    import io

    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise TrackFileError(f"{what} {path}: not a CSV text file (byte {err.start} is not UTF-8)") from None
    return io.StringIO(text, newline="")


_INT64_MIN, _INT64_MAX = int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).max)


def _shown(text: str) -> str:
    """A field as quoted in an error: whole up to 40 characters, else its start and length (a zeroed region)."""
    return repr(text) if len(text) <= 40 else f"{text[:40]!r}... ({len(text)} characters)"


def _track_number(text: str, conv, path: Path, line_no: int, col: str, what_file: str = "track file"):
    """One field of a track (or detections) row as ``conv`` (int or float); a bad field names the file, line and
    column."""
    try:
        return conv(text)
    except ValueError:
        what = "empty" if not text.strip() else f"{_shown(text)} is not {'an integer' if conv is int else 'a number'}"
        raise TrackFileError(f"{what_file} {path}, line {line_no}, column {col}: {what}") from None


def read_track_csv(path: Path, skipped: SkipCounter | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns (N,) int64 sorted, positions (N, 3) m) from a motion-capture CSV with columns secs,nsecs,x,y,z.

    A row whose field count is not the header's (cut short, or two rows run together where a line break was lost),
    a field that is not a number, a NaN/inf position or an ``nsecs`` outside 0..999999999 is an error naming the
    line and column. Damaged stamps are counted in ``skipped`` (stream: the file name) and left out: a stamp thrown
    more than ``STAMP_JUMP_S`` off the stream, told by the samples after it in file order
    (:func:`hw.recording.drop_stamp_glitches`), and a lone first or last sample beyond a hole longer than
    ``MAX_HOLE_S``. Any other hole longer than ``MAX_HOLE_S`` is an error (two
    recordings in one file: split it), never a grid across it.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"track file not found: {path}")
    skipped = SkipCounter() if skipped is None else skipped
    with _open_text(path, "track file") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise TrackFileError(
                f"track file {path}: empty (expected a header with {','.join(REQUIRED_COLUMNS)})"
            ) from None
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise TrackFileError(
                f"track file {path}: missing column(s) {', '.join(missing)} (expected {','.join(REQUIRED_COLUMNS)})"
            )
        idx = [header.index(c) for c in REQUIRED_COLUMNS]
        stamps, rows, lines = [], [], []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):  # one cut short, or two run together where a line break was lost
                raise TrackFileError(
                    f"track file {path}, line {line_no}: {len(row)} fields, header has {len(header)}"
                )
            vals = [row[i] for i in idx]
            secs = _track_number(vals[0], int, path, line_no, "secs")
            nsecs = _track_number(vals[1], int, path, line_no, "nsecs")
            if not 0 <= nsecs < 1_000_000_000:
                raise TrackFileError(
                    f"track file {path}, line {line_no}, column nsecs: {nsecs} is outside 0..999999999"
                )
            if not _INT64_MIN <= secs * 1_000_000_000 + nsecs <= _INT64_MAX:  # numpy would raise OverflowError
                raise TrackFileError(f"track file {path}, line {line_no}, column secs: {_shown(vals[0])} is beyond "
                                     "the int64 nanosecond clock (|secs| < 9.2e9)")
            xyz = [_track_number(v, float, path, line_no, c) for v, c in zip(vals[2:], REQUIRED_COLUMNS[2:], strict=True)]
            if not all(math.isfinite(v) for v in xyz):
                raise TrackFileError(f"track file {path}, line {line_no}: NaN/inf position")
            stamps.append(secs * 1_000_000_000 + nsecs)
            rows.append(xyz)
            lines.append(line_no)
    if not rows:
        raise TrackFileError(f"track file {path}: no data rows")
    t = np.array(stamps, dtype=np.int64)
    pos = np.array(rows, dtype=np.float64)
    line = np.array(lines, dtype=np.int64)
    # damaged stamps, told by their neighbours in file order (the readers' rule, hw.recording)
    good = np.fromiter(drop_stamp_glitches(range(t.size), t.__getitem__, skipped, path.name, "samples",
                                           gap_ns=int(STAMP_JUMP_S * 1e9)), dtype=np.int64, count=-1)
    t, pos, line = t[good], pos[good], line[good]
    order = np.argsort(t, kind="stable")
    t, pos, line = t[order], pos[order], line[order]
    hole_ns = int(MAX_HOLE_S * 1e9)
    for end in (0, -1):  # a lone sample beyond a long hole at either end: nothing to interpolate it with
        if t.size >= 3 and abs(int(t[end]) - int(t[1 if end == 0 else -2])) > hole_ns:
            skipped.skip(path.name, f"lone end sample(s) beyond a hole of more than {MAX_HOLE_S:g} s")
            keep = np.ones(t.size, dtype=bool)
            keep[end] = False
            t, pos, line = t[keep], pos[keep], line[keep]
    gaps = np.diff(t)
    if gaps.size and gaps.max() > hole_ns:
        k = int(np.argmax(gaps))
        raise TrackFileError(
            f"track file {path}: no sample for {gaps[k] * 1e-9:.1f} s between line {line[k]} and line {line[k + 1]} "
            f"(more than {MAX_HOLE_S:g} s): two recordings in one file? split it at the hole"
        )
    return t, pos


def read_detections_csv(path: Path) -> dict[int, list[Detection]]:
    """Detections grouped by scan time from a CSV ``t_ns,x,y,z[,cov_xx,cov_xy,cov_xz,cov_yy,cov_yz,cov_zz]``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detections file not found: {path}")
    with _open_text(path, "detections file") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        missing = [c for c in ("t_ns", "x", "y", "z") if c not in cols]
        if missing:
            raise TrackFileError(f"detections file {path}: missing column(s) {', '.join(missing)}")
        cov_cols = ("cov_xx", "cov_xy", "cov_xz", "cov_yy", "cov_yz", "cov_zz")
        has_cov = all(c in cols for c in cov_cols)
        scans: dict[int, list[Detection]] = {}
        last_t = None
        for line_no, row in enumerate(reader, start=2):
            # DictReader puts the fields beyond the header under None and fills a short row with None
            extra, given = row.pop(None, []), [v for v in row.values() if v is not None]
            if extra or len(given) != len(cols):  # cut short, or two rows run together
                raise TrackFileError(
                    f"detections file {path}, line {line_no}: {len(given) + len(extra)} fields, header has {len(cols)}")

            def num(c, conv=float, row=row, line_no=line_no):
                return _track_number(row[c], conv, path, line_no, c, "detections file")

            t = num("t_ns", int)
            if not _INT64_MIN <= t <= _INT64_MAX:
                raise TrackFileError(f"detections file {path}, line {line_no}, column t_ns: {_shown(row['t_ns'])} "
                                     "does not fit int64 nanoseconds")
            p = np.array([num(c) for c in ("x", "y", "z")])
            if has_cov:
                xx, xy, xz, yy, yz, zz = (num(c) for c in cov_cols)
                cov = np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])
            else:
                cov = np.eye(3) * 0.04
            if not (np.all(np.isfinite(p)) and np.all(np.isfinite(cov))):
                raise TrackFileError(f"detections file {path}, line {line_no}: NaN/inf position or covariance")
            if last_t is not None and t < last_t:
                raise TrackFileError(
                    f"detections file {path}, line {line_no}: detections out of time order (t_ns {t} after {last_t})"
                )
            last_t = t
            try:
                det = Detection(t_ns=t, position_world_m=p, cov_world_m2=cov, source="file")
            except SaaError as err:
                raise TrackFileError(f"detections file {path}, line {line_no}: {err}") from err
            scans.setdefault(t, []).append(det)
    if not scans:
        raise TrackFileError(f"detections file {path}: no data rows")
    return scans


# ---------------------------------------------------------------------------------------------------------- truth
@dataclass
class TrackData:
    """One trajectory on the scan grid: times, truth, validity, and the simulated (or loaded) detections."""

    name: str
    t_ns: np.ndarray
    truth_m: np.ndarray
    valid: np.ndarray
    vel_mps: np.ndarray
    glitches: int = 0
    detections: list[list[Detection]] = field(default_factory=list)
    ownship_m: np.ndarray | None = None
    skipped: SkipCounter = field(default_factory=SkipCounter)  # damaged stamps left out by read_track_csv


def glitch_free(t_ns: np.ndarray, pos: np.ndarray, max_speed_mps: float) -> np.ndarray:
    """Mask of the motion-capture samples that are not glitches: a glitch sample is far from both neighbours at an
    implausible speed (more than ``max_speed_mps``)."""
    t = (t_ns - t_ns[0]) * 1e-9
    keep = np.ones(t.size, dtype=bool)
    if t.size >= 3:
        # bunched stamps (dt ~ 0) are not glitches, so the speed uses at least one nominal sample period. An end
        # sample has one neighbour: it is the glitch when that step is implausible and the neighbour's next one is not
        dt_prev = np.maximum(np.diff(t), 0.01)
        with np.errstate(over="ignore", invalid="ignore"):  # a 1e30 m sample: its steps are inf, so fast
            step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
            fast = ~(step / dt_prev <= max_speed_mps)
        keep[1:-1] = ~(fast[:-1] & fast[1:])
        keep[0] = not (fast[0] and not fast[1])
        keep[-1] = not (fast[-1] and not fast[-2])
    return keep


def resample_track(t_ns: np.ndarray, pos: np.ndarray, rate_hz: float, max_gap_s: float, max_speed_mps: float):
    """(grid t_ns, positions (G, 3), valid (G,), velocity (G, 3), dropped glitch count) on a ``rate_hz`` grid."""
    t = (t_ns - t_ns[0]) * 1e-9
    keep = glitch_free(t_ns, pos, max_speed_mps)
    glitches = int((~keep).sum())
    t, pos = t[keep], pos[keep]
    period = 1.0 / rate_hz
    grid = np.arange(0.0, t[-1] + 1e-12, period)
    p = np.stack([np.interp(grid, t, pos[:, i]) for i in range(3)], axis=1)
    # a grid time is valid when the two samples it is interpolated between are at most max_gap_s apart
    j = np.clip(np.searchsorted(t, grid, side="right"), 1, t.size - 1)
    valid = (t[j] - t[j - 1] <= max_gap_s) | (np.abs(grid - t[j - 1]) < 1e-9)
    vel = np.gradient(p, period, axis=0)
    valid_v = valid.copy()
    valid_v[1:] &= valid[:-1]
    valid_v[:-1] &= valid[1:]
    vel[~valid_v] = np.nan
    return t_ns[0] + np.round(grid * 1e9).astype(np.int64), p, valid, vel, glitches


def load_track(path: Path, cfg: EvalConfig) -> TrackData:
    """Read and resample one motion-capture track."""
    skipped = SkipCounter()
    t, pos = read_track_csv(path, skipped)
    if t.size < 2 or t[-1] - t[0] < 1e9 / cfg.rate_hz:
        raise TrackFileError(f"track file {path}: too short to resample ({t.size} samples)")
    g, p, valid, vel, glitches = resample_track(t, pos, cfg.rate_hz, cfg.max_gap_s, cfg.max_speed_mps)
    return TrackData(
        name=Path(path).stem, t_ns=g, truth_m=p, valid=valid, vel_mps=vel, glitches=glitches, skipped=skipped
    )


def simulate_detections(track: TrackData, cfg: EvalConfig, model: DetectionModel, rng: np.random.Generator) -> None:
    """Fill ``track.detections`` with VLP-16 model detections; the ownship hovers at the track centroid + offset."""
    centre = track.truth_m[track.valid].mean(axis=0)
    own = np.broadcast_to(centre + np.asarray(cfg.ownship_offset_m), track.truth_m.shape)
    track.ownship_m = own[0].copy()
    dets = model.simulate(track.truth_m, track.t_ns, own, rng, target=cfg.target, pd_override=cfg.pd_override)
    # no truth, no target detection (clutter stays: the sensor keeps seeing things)
    track.detections = [
        d if ok else [x for x in d if x.source == "clutter-sim"] for d, ok in zip(dets, track.valid, strict=True)
    ]


def check_target_detected(tracks: Sequence[TrackData], cfg: EvalConfig, model: DetectionModel) -> None:
    """Raise :class:`hw.errors.ConfigError` when no scan of any track holds a target detection (clutter aside):
    no tracker could follow the target, every figure would be undefined, and a run folder of them looks like a
    result. The message says why: a detection probability of 0, or every track out of the detection model's range
    from the ownship."""
    if any(x.source != "clutter-sim" for tr in tracks for scan in tr.detections for x in scan):
        return
    n_scans = sum(int(tr.valid.sum()) for tr in tracks)
    ranges = np.concatenate([np.linalg.norm(tr.truth_m[tr.valid] - tr.ownship_m, axis=1) for tr in tracks
                             if tr.ownship_m is not None] or [np.zeros(0)])
    span = f"{ranges.min():.1f}-{ranges.max():.1f} m" if ranges.size else "unknown"
    lo, hi = model.config.lidar.min_range_m, model.config.lidar.max_range_m
    if cfg.pd_override == 0:
        reason = "the detection probability is 0 (--pd 0)"
    elif cfg.pd_override is None and ranges.size and np.all((ranges < lo) | (ranges > hi)):
        reason = (f"every track is out of the detection model's range ({lo:g}-{hi:g} m) from the ownship: the target "
                  f"is {span} away (ownship offset {tuple(cfg.ownship_offset_m)} m from the track centroid)")
    else:
        pd = "the geometric VLP-16 Pd" if cfg.pd_override is None else f"pd {cfg.pd_override:g}"
        reason = f"{pd} gave none in {n_scans} scans with truth (target {span} from the ownship)"
    names = ", ".join(tr.name for tr in tracks)
    raise ConfigError(f"no detection of the target on any track ({names}): {reason}; nothing to score")


def attach_detections(track: TrackData, scans: dict[int, list[Detection]], source: str = "detections") -> int:
    """Use detections from a file (e.g. a simulated flight) for ``track``: each joins the first scan at or after its
    time (``t_{k-1} < t_det <= t_k``). Returns how many fell outside the track's time span and were dropped; none
    inside it is an error (``source`` names the file: its clock or its pairing with the track is wrong), since every
    tracker would score NaN."""
    g = track.t_ns
    track.detections = [[] for _ in range(g.size)]
    dropped = 0
    for t, dets in sorted(scans.items()):
        k = int(np.searchsorted(g, t, side="left"))
        if t < g[0] or k >= g.size:
            dropped += len(dets)
            continue
        track.detections[k].extend(dets)
    if scans and dropped == sum(len(d) for d in scans.values()):
        raise TrackFileError(
            f"{source}: none of its {dropped} detection(s) (t_ns {min(scans)}..{max(scans)}) falls in the time span "
            f"of track {track.name} (t_ns {int(g[0])}..{int(g[-1])})"
        )
    return dropped


# ---------------------------------------------------------------------------------------------------------- running
@dataclass
class RunLog:
    """What one tracker produced on one track, per scan (NaN where it had no track on the target)."""

    pos: np.ndarray
    vel: np.ndarray
    cov_p: np.ndarray
    pred: np.ndarray  # (G, H, 3)
    track_id: np.ndarray
    confirmed_at: int | None
    nis: list[float]
    update_s: list[float]


def run_tracker(
    track: TrackData, tcfg: TrackerConfig, cfg: EvalConfig, clock: Callable[[], float] | None = None
) -> RunLog:
    """Run one tracker over a track's detections and keep, per scan, the track that follows the target."""
    tracker = build_tracker(tcfg)
    g = track.t_ns.size
    nh = len(cfg.horizons_s)
    pos = np.full((g, 3), np.nan)
    vel = np.full((g, 3), np.nan)
    cov = np.full((g, 3, 3), np.nan)
    pred = np.full((g, nh, 3), np.nan)
    ids = np.zeros(g, dtype=np.int64)
    nis: list[float] = []
    times: list[float] = []
    confirmed_at = None
    hz = np.asarray(cfg.horizons_s)
    for k in range(g):
        t0 = clock() if clock else 0.0
        ests = tracker.step(int(track.t_ns[k]), track.detections[k])
        if clock:
            times.append(clock() - t0)
        if not track.valid[k]:
            continue
        best, best_d = None, cfg.assoc_radius_m
        for e in ests:
            if e.confirmed:
                d = float(np.linalg.norm(e.position_m - track.truth_m[k]))
                if d <= best_d:
                    best, best_d = e, d
        if best is None:
            continue
        pos[k], vel[k], cov[k] = best.position_m, best.velocity_mps, best.cov_pv[:3, :3]
        dts = np.array([p.dt_s for p in best.predictions])
        for i, h in enumerate(hz):
            j = int(np.argmin(np.abs(dts - h)))
            pred[k, i] = best.predictions[j].position_m
        ids[k] = best.track_id
        if confirmed_at is None:
            confirmed_at = k
        if best.track_id in tracker.last_nis:
            nis.append(tracker.last_nis[best.track_id])
    return RunLog(pos, vel, cov, pred, ids, confirmed_at, nis, times)


def _band(k: int, dof: int = 3) -> list[float]:
    from scipy.stats import chi2

    if k <= 0:
        return [math.nan, math.nan]
    return [float(chi2.ppf(0.025, dof * k) / k), float(chi2.ppf(0.975, dof * k) / k)]


def _rmse(e2: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e2))) if e2.size else math.nan


def _score(tracks: Sequence[TrackData], logs: dict[str, list[RunLog]], cfg: EvalConfig) -> dict:
    """Per-tracker, per-track and overall figures on the common scored scans."""
    steps = [int(round(h * cfg.rate_hz)) for h in cfg.horizons_s]
    out: dict = {"overall": {}, "per_track": {}}
    acc: dict[str, dict[str, list]] = {
        k: {"e2": [], "ev2": [], "nees": [], "nis": [], "pred": [[] for _ in steps]} for k in logs
    }
    for ti, tr in enumerate(tracks):
        common = tr.valid.copy()
        for runs in logs.values():
            common &= np.isfinite(runs[ti].pos[:, 0])
        per: dict = {
            "scored_scans": int(common.sum()),
            "scans": int(tr.t_ns.size),
            "glitches_dropped": tr.glitches,
            "samples_skipped": {reason: n for (_, reason), n in sorted(tr.skipped.items())},
        }
        first_det = next((k for k, d in enumerate(tr.detections) if any(x.source != "clutter-sim" for x in d)), None)
        for kind, runs in logs.items():
            r = runs[ti]
            e2 = np.sum((r.pos[common] - tr.truth_m[common]) ** 2, axis=1)
            vok = common & np.isfinite(tr.vel_mps[:, 0])
            ev2 = np.sum((r.vel[vok] - tr.vel_mps[vok]) ** 2, axis=1)
            err = (r.pos - tr.truth_m)[common]
            nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(r.cov_p[common]), err) if err.size else np.zeros(0)
            preds = {}
            for i, (s, hk) in enumerate(zip(steps, HORIZON_KEYS, strict=False)):
                src = np.zeros(tr.t_ns.size, dtype=bool)
                src[: tr.t_ns.size - s] = common[: tr.t_ns.size - s] & tr.valid[s:]
                idx = np.flatnonzero(src)
                pe = np.linalg.norm(r.pred[idx, i] - tr.truth_m[idx + s], axis=1)
                acc[kind]["pred"][i].append(pe)
                preds[hk] = {"rmse_m": _rmse(pe**2), "p95_m": float(np.percentile(pe, 95)) if pe.size else math.nan}
            ids = r.track_id[r.track_id > 0]
            drops = int(np.count_nonzero(np.diff(ids) != 0)) if ids.size else 0
            ttc = None
            if r.confirmed_at is not None and first_det is not None:
                ttc = (int(tr.t_ns[r.confirmed_at]) - int(tr.t_ns[first_det])) * 1e-9
            per[kind] = {
                "pos_rmse_m": _rmse(e2),
                "vel_rmse_mps": _rmse(ev2),
                "pred": preds,
                "nees_mean": float(nees.mean()) if nees.size else math.nan,
                "nis_mean": float(np.mean(r.nis)) if r.nis else math.nan,
                "time_to_confirm_s": ttc,
                "track_drops": drops,
                "coverage": float(np.isfinite(r.pos[tr.valid, 0]).mean()) if tr.valid.any() else 0.0,
            }
            acc[kind]["e2"].append(e2)
            acc[kind]["ev2"].append(ev2)
            acc[kind]["nees"].append(nees)
            acc[kind]["nis"].append(np.asarray(r.nis))
        out["per_track"][tr.name] = per
    for kind, a in acc.items():
        nees = np.concatenate(a["nees"])
        nis = np.concatenate(a["nis"])
        pred = {}
        for i, hk in enumerate(HORIZON_KEYS[: len(steps)]):
            pe = np.concatenate(a["pred"][i])
            pred[hk] = {"rmse_m": _rmse(pe**2), "p95_m": float(np.percentile(pe, 95)) if pe.size else math.nan}
        out["overall"][kind] = {
            "pos_rmse_m": _rmse(np.concatenate(a["e2"])),
            "vel_rmse_mps": _rmse(np.concatenate(a["ev2"])),
            "pred": pred,
            "nees_mean": float(nees.mean()) if nees.size else math.nan,
            "nees_band": _band(nees.size),
            "nis_mean": float(nis.mean()) if nis.size else math.nan,
            "nis_band": _band(nis.size),
            "track_drops": int(sum(out["per_track"][t.name][kind]["track_drops"] for t in tracks)),
        }
    return out


def grid_search_cv(tracks: Sequence[TrackData], cfg: EvalConfig, progress=None) -> tuple[float, dict[float, float]]:
    """The CV KF's process noise minimising the overall 1 s prediction RMSE on these very tracks (optimistic)."""
    base = TrackerConfig(kind="cv_kf", horizons_s=cfg.horizons_s, path_step_s=0.0, max_coast_s=1.5)
    step = int(round(1.0 * cfg.rate_hz))
    i1 = int(np.argmin(np.abs(np.asarray(cfg.horizons_s) - 1.0)))
    scores = {}
    for q in cfg.cv_q_grid:
        e2 = []
        for tr in tracks:
            r = run_tracker(tr, base.model_copy(update={"cv_q": q}), cfg)
            ok = np.isfinite(r.pred[:-step, i1, 0]) & tr.valid[step:]
            e2.append(np.sum((r.pred[:-step, i1][ok] - tr.truth_m[step:][ok]) ** 2, axis=1))
        scores[q] = _rmse(np.concatenate(e2))
        if progress:
            progress()
    return min(scores, key=scores.get), scores


def calibrate_fg_q(tracks: Sequence[TrackData], cfg: EvalConfig, progress=None) -> tuple[float, dict[float, float]]:
    """The chain's jerk density whose mean NIS over all updates is nearest its expectation (3): a calibration that
    needs no truth (covariance matching on the innovations), so it could run online on real detections."""
    scores = {}
    for q in cfg.factor_graph_q_grid:
        tcfg = tracker_configs(cfg, 1.0, q)["factor_graph"].model_copy(update={"path_step_s": 0.0})
        nis = []
        for tr in tracks:
            nis += run_tracker(tr, tcfg, cfg).nis
            if progress:
                progress()
        scores[q] = float(np.mean(nis)) if nis else math.nan
    best = min(scores, key=lambda q: abs(np.log(scores[q] / 3.0)) if np.isfinite(scores[q]) else np.inf)
    return best, scores


def tracker_configs(cfg: EvalConfig, cv_q: float, fg_q: float | None = None) -> dict[str, TrackerConfig]:
    """The four trackers of the comparison (the thesis filter ungated and never merged, as it ran in the thesis)."""
    common = {"horizons_s": cfg.horizons_s}
    q = fg_q if fg_q is not None else (cfg.factor_graph_q or 1.0)
    return {
        "factor_graph": TrackerConfig(
            kind="factor_graph", q_jerk=q, lag_s=cfg.lag_s, nominal_dt_s=1.0 / cfg.rate_hz, **common
        ),
        "thesis_kf": TrackerConfig(
            kind="thesis_kf", nominal_dt_s=1.0 / cfg.rate_hz, gate_prob=1.0, max_innovation_m=math.inf,
            merge_prob=0.0, **common
        ),
        "cv_kf": TrackerConfig(kind="cv_kf", cv_q=cv_q, **common),
        "hold_last": TrackerConfig(kind="hold_last", **common),
    }


def evaluate(tracks: Sequence[TrackData], cfg: EvalConfig, progress=None, clock=None) -> tuple[dict, dict]:
    """Grid-search the CV filter, run the four trackers on the same detections, score. Returns (results, logs)."""
    cv_q, cv_scores = grid_search_cv(tracks, cfg, progress)
    if cfg.factor_graph_q is None:
        fg_q, fg_scores = calibrate_fg_q(tracks, cfg, progress)
    else:
        fg_q, fg_scores = cfg.factor_graph_q, {}
    logs: dict[str, list[RunLog]] = {}
    for kind, tcfg in tracker_configs(cfg, cv_q, fg_q).items():
        logs[kind] = []
        for tr in tracks:
            logs[kind].append(run_tracker(tr, tcfg, cfg, clock))
            if progress:
                progress()
    res = _score(tracks, logs, cfg)
    res["cv_q_grid"] = {str(k): v for k, v in cv_scores.items()}
    res["cv_q"] = cv_q
    res["factor_graph_q_nis"] = {str(k): v for k, v in fg_scores.items()}
    res["factor_graph_q"] = fg_q
    if clock:
        res["update_ms_median"] = {
            k: float(np.median(np.concatenate([r.update_s for r in v])) * 1e3) for k, v in logs.items()
        }
    return res, logs


def metrics_json(res: dict, n_tracks: int) -> dict:
    """The issue's ``metrics.json``: exactly its keys."""
    out: dict = {}
    for kind in ("factor_graph", "thesis_kf", "cv_kf"):
        o = res["overall"][kind]
        out[kind] = {
            "pos_rmse_m": o["pos_rmse_m"],
            "pred_rmse_m": {h: o["pred"][h]["rmse_m"] for h in HORIZON_KEYS},
            "nees_mean": o["nees_mean"],
            "nees_band": o["nees_band"],
        }
    out["hold_last"] = {"pred_rmse_m": {h: res["overall"]["hold_last"]["pred"][h]["rmse_m"] for h in HORIZON_KEYS}}
    out["tracks"] = n_tracks
    return out


# ---------------------------------------------------------------------------------------------------------- output
def write_outputs(out_dir: Path, tracks: Sequence[TrackData], res: dict, logs: dict, cfg: EvalConfig) -> list[Path]:
    """metrics.json (issue keys), details.json (everything), config.json, one plot per track and a summary plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    # a figure that could not be computed (no scored scan, no update) is null, never a bare NaN
    (out_dir / "metrics.json").write_text(dumps_json(metrics_json(res, len(tracks))))
    (out_dir / "details.json").write_text(dumps_json(res))
    (out_dir / "config.json").write_text(cfg.model_dump_json(indent=2))
    written += [out_dir / "metrics.json", out_dir / "details.json", out_dir / "config.json"]
    colours = {"factor_graph": "tab:blue", "thesis_kf": "tab:red", "cv_kf": "tab:green", "hold_last": "tab:gray"}
    i1 = int(np.argmin(np.abs(np.asarray(cfg.horizons_s) - 1.0)))
    s1 = int(round(cfg.rate_hz * cfg.horizons_s[i1]))
    for ti, tr in enumerate(tracks):
        fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 5.5))
        ax0.plot(tr.truth_m[tr.valid, 0], tr.truth_m[tr.valid, 1], "k-", lw=1.2, label="truth")
        fg = logs["factor_graph"][ti]
        ax0.plot(fg.pos[:, 0], fg.pos[:, 1], "-", color=colours["factor_graph"], lw=0.8, label="factor graph estimate")
        # every 2 s: a segment from the estimate to its 1 s prediction, and a cross at the truth 1 s later
        every = int(round(2.0 * cfg.rate_hz))
        for kind in ("factor_graph", "thesis_kf"):
            r = logs[kind][ti]
            ks = [k for k in range(0, tr.t_ns.size - s1, every) if np.isfinite(r.pos[k, 0]) and tr.valid[k + s1]]
            for n, k in enumerate(ks):
                ax0.plot(
                    [r.pos[k, 0], r.pred[k, i1, 0]],
                    [r.pos[k, 1], r.pred[k, i1, 1]],
                    "-",
                    color=colours[kind],
                    lw=1.0,
                    alpha=0.8,
                    label=f"{kind}: 1 s prediction" if n == 0 else None,
                )
        ks = np.arange(0, tr.t_ns.size - s1, every)
        ks = ks[tr.valid[ks + s1]]
        ax0.plot(tr.truth_m[ks + s1, 0], tr.truth_m[ks + s1, 1], "kx", ms=4, label="truth 1 s later")
        if tr.ownship_m is not None:
            ax0.plot(*tr.ownship_m[:2], "k^", ms=9, label="ownship")
        ax0.set_xlabel("x world (m)")
        ax0.set_ylabel("y world (m)")
        ax0.axis("equal")
        ax0.legend(fontsize=7)
        t = (tr.t_ns - tr.t_ns[0]) * 1e-9
        for kind, runs in logs.items():
            r = runs[ti]
            e = np.full(t.size, np.nan)
            e[: t.size - s1] = np.linalg.norm(r.pred[: t.size - s1, i1] - tr.truth_m[s1:], axis=1)
            e[: t.size - s1][~tr.valid[s1:]] = np.nan
            ax1.plot(t, e, lw=0.7, color=colours[kind], label=kind)
        ax1.set_xlabel("time (s)")
        ax1.set_ylabel("1 s prediction error (m)")
        ax1.set_ylim(0, 4)
        ax1.legend(fontsize=7)
        fig.suptitle(tr.name)
        fig.tight_layout()
        p = out_dir / f"track_{tr.name}.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    hs = np.asarray(cfg.horizons_s)
    for kind in logs:
        ov = res["overall"][kind]["pred"]
        ax.plot(hs, [ov[h]["rmse_m"] for h in HORIZON_KEYS[: hs.size]], "o-", color=colours[kind], label=kind)
    ax.set_xlabel("horizon (s)")
    ax.set_ylabel("prediction RMSE (m), all tracks")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out_dir / "prediction_rmse.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    written.append(p)
    return written


def default_detection_model(cfg: EvalConfig) -> DetectionModel:
    """The VLP-16 model with the evaluation's noise and clutter settings."""
    return DetectionModel(DetectionModelConfig(noise_sigma_m=cfg.noise_sigma_m, clutter_rate=cfg.clutter_rate))
