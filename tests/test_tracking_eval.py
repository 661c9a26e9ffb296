"""The tracking evaluation: track-file reading and resampling, detections files, metrics.json, the CLI, and one
real motion-capture track."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from eval import track_eval as te

NS = 1_000_000_000


def _write_track(path, t_s, pos, header="rosbagTimestamp,secs,nsecs,x,y,z"):
    lines = [header]
    for t, p in zip(t_s, pos, strict=True):
        secs = int(math.floor(t))
        lines.append(f"0,{secs},{int(round((t - secs) * 1e9))},{p[0]},{p[1]},{p[2]}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _figure_eight(t):
    return np.c_[3 + 2 * np.sin(0.5 * t), 5 + 1.5 * np.sin(1.0 * t), 1.2 + 0.2 * np.sin(0.3 * t)]


def test_missing_column_is_named(tmp_path):
    p = _write_track(tmp_path / "t.csv", [0.0, 0.01], np.zeros((2, 3)), header="rosbagTimestamp,secs,nsecs,x,y,q")
    p.write_text(p.read_text())
    with pytest.raises(te.TrackFileError, match=r"t.csv: missing column\(s\) z \(expected secs,nsecs,x,y,z\)"):
        te.read_track_csv(p)


def test_nan_row_and_missing_file(tmp_path):
    pos = np.zeros((3, 3))
    pos[1, 0] = np.nan
    p = _write_track(tmp_path / "n.csv", [0.0, 0.01, 0.02], pos)
    with pytest.raises(te.TrackFileError, match="n.csv, line 3: NaN/inf position"):
        te.read_track_csv(p)
    with pytest.raises(FileNotFoundError, match="track file not found"):
        te.read_track_csv(tmp_path / "absent.csv")


def test_resampling_survives_bunched_stamps_gaps_and_glitches():
    # 100 Hz with the TIERS stamp bunching (pairs 10 us apart), a 1 s hole and a single 5 m glitch
    t = np.arange(0, 10, 0.01)
    t[1::2] = t[0::2][: t[1::2].size] + 1e-5
    pos = _figure_eight(t)
    keep = (t < 4.0) | (t > 5.0)
    t, pos = t[keep], pos[keep]
    pos[300] += [5.0, 0, 0]
    g, p, valid, vel, glitches = te.resample_track((t * NS).astype(np.int64), pos, 10.0, 0.25, 20.0)
    assert glitches == 1
    assert np.all(np.diff(g) == 100_000_000)
    gs = (g - g[0]) / NS
    hole = (gs > 3.99) & (gs < 5.01)  # interpolated between the samples either side of the hole
    assert not valid[hole].any() and valid[~hole].all()
    ok = valid
    assert np.abs(p[ok] - _figure_eight(gs[ok] + t[0])).max() < 0.01
    inner = ok & np.isfinite(vel[:, 0])
    true_v = np.c_[np.cos(0.5 * gs), 1.5 * np.cos(gs), 0.06 * np.cos(0.3 * gs)]
    assert np.abs(vel[inner] - true_v[inner]).max() < 0.05


def test_detections_file_errors(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("t_ns,x,y,z\n200,1,2,3\n100,1,2,3\n")
    with pytest.raises(te.TrackFileError, match=r"d.csv, line 3: detections out of time order \(t_ns 100 after 200\)"):
        te.read_detections_csv(p)
    p.write_text("t_ns,x,y,z\n100,1,nan,3\n")
    with pytest.raises(te.TrackFileError, match="d.csv, line 2: NaN/inf position or covariance"):
        te.read_detections_csv(p)
    p.write_text("t_ns,x,y\n100,1,2\n")
    with pytest.raises(te.TrackFileError, match=r"missing column\(s\) z"):
        te.read_detections_csv(p)


def _small_cfg(**kw):
    base = dict(cv_q_grid=(0.1, 0.3, 1.0), factor_graph_q=1.0)
    base.update(kw)
    return te.EvalConfig(**base)


def test_evaluation_writes_exactly_the_issue_keys(tmp_path):
    t = np.arange(0, 30, 0.01)
    p = _write_track(tmp_path / "eight.csv", t + 100.0, _figure_eight(t))
    cfg = _small_cfg(factor_graph_q=None, factor_graph_q_grid=(1.0, 2.0))
    tr = te.load_track(p, cfg)
    te.simulate_detections(tr, cfg, te.default_detection_model(cfg), np.random.default_rng(0))
    res, logs = te.evaluate([tr], cfg)
    te.write_outputs(tmp_path / "out", [tr], res, logs, cfg)
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert set(m) == {"factor_graph", "thesis_kf", "cv_kf", "hold_last", "tracks"}
    for k in ("factor_graph", "thesis_kf", "cv_kf"):
        assert set(m[k]) == {"pos_rmse_m", "pred_rmse_m", "nees_mean", "nees_band"}
        assert set(m[k]["pred_rmse_m"]) == {"0.5", "1", "2", "3"}
        assert m[k]["nees_band"][0] < 3.0 < m[k]["nees_band"][1]
    assert set(m["hold_last"]) == {"pred_rmse_m"} and m["tracks"] == 1
    fg = m["factor_graph"]["pred_rmse_m"]
    assert fg["0.5"] < fg["1"] < fg["2"] < fg["3"]
    assert m["factor_graph"]["pos_rmse_m"] < 0.75 * 0.2 * math.sqrt(3)  # filtered: below the raw 3-D noise
    assert fg["1"] < m["thesis_kf"]["pred_rmse_m"]["1"]
    assert (tmp_path / "out" / "track_eight.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "out" / "config.json").read_text())["noise_sigma_m"] == 0.2
    details = json.loads((tmp_path / "out" / "details.json").read_text())
    nis = details["factor_graph_q_nis"]
    assert details["factor_graph_q"] == min((1.0, 2.0), key=lambda q: abs(math.log(nis[str(q)] / 3.0)))


def test_detections_from_a_file_join_their_scans(tmp_path):
    t = np.arange(0, 5, 0.01)
    p = _write_track(tmp_path / "s.csv", t + 10.0, _figure_eight(t))
    cfg = _small_cfg()
    tr = te.load_track(p, cfg)
    t0 = int(tr.t_ns[0])
    rows = ["t_ns,x,y,z"] + [
        f"{t0 + k * 100_000_000 - 30_000_000},{x},{y},{z}" for k, (x, y, z) in enumerate(tr.truth_m) if k > 0
    ]
    rows.append(f"{t0 + 10 * NS},0,0,0")
    (tmp_path / "d.csv").write_text("\n".join(rows) + "\n")
    dropped = te.attach_detections(tr, te.read_detections_csv(tmp_path / "d.csv"))
    assert dropped == 1
    assert len(tr.detections[0]) == 0 and all(len(d) == 1 for d in tr.detections[1:])
    assert all(d[0].t_ns <= int(tr.t_ns[k]) for k, d in enumerate(tr.detections) if d)


def test_cli_reports_a_bad_track_file(tmp_path):
    from typer.testing import CliRunner

    from eval.cli import app

    bad = _write_track(tmp_path / "bad.csv", [0.0, 0.01], np.zeros((2, 3)), header="secs,nsecs,x,y")
    result = CliRunner().invoke(app, ["track-eval", str(bad), "--out", str(tmp_path / "o")])
    assert result.exit_code != 0
    assert isinstance(result.exception, te.TrackFileError)
    assert "missing column(s) z" in str(result.exception)


def test_real_track_factor_graph_beats_the_baselines(shared_data):
    path = shared_data / "uav_tracks" / "holybro_track_4.csv"
    if not path.is_file():
        pytest.skip("uav_tracks/holybro_track_4.csv not present")
    cfg = _small_cfg()
    tr = te.load_track(path, cfg)
    assert tr.valid.mean() > 0.99
    te.simulate_detections(tr, cfg, te.default_detection_model(cfg), np.random.default_rng(0))
    res, _ = te.evaluate([tr], cfg)
    o = res["overall"]
    fg = o["factor_graph"]["pred"]["1"]["rmse_m"]
    # the CV filter is grid-searched on this one track here, so only "better" is asked; the issue's 0.9 x is over
    # all tracks (saa track-eval)
    assert fg < o["cv_kf"]["pred"]["1"]["rmse_m"]
    # holybro_track_4 is the gentlest flight (the thesis filter's best case); the issue's 0.5 x is over all tracks
    assert fg <= 0.75 * o["thesis_kf"]["pred"]["1"]["rmse_m"]
    assert fg < o["hold_last"]["pred"]["1"]["rmse_m"]
    assert o["factor_graph"]["pos_rmse_m"] < 0.75 * 0.2 * math.sqrt(3)
    assert o["thesis_kf"]["nees_mean"] > o["factor_graph"]["nees_mean"]  # the thesis filter is overconfident


def _edit_row(path, row, col, value):
    """Set column ``col`` of data row ``row`` (0 = first after the header) of a track CSV written by _write_track."""
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    cells = lines[row + 1].split(",")
    cells[head.index(col)] = value(cells[head.index(col)]) if callable(value) else value
    lines[row + 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_bad_fields_name_the_line_and_column(tmp_path):
    t = np.arange(0, 1, 0.01)
    for col, value, msg in (
        ("x", "", r"line 12, column x: empty$"),  # before: "bad number: could not convert string to float: ''"
        ("secs", "12a", r"line 12, column secs: '12a' is not an integer$"),
        ("nsecs", "1999999999", r"line 12, column nsecs: 1999999999 is outside 0..999999999$"),  # before: accepted
        ("nsecs", "-5", r"line 12, column nsecs: -5 is outside 0..999999999$"),
        # before: the whole field repeated in the message (8 kB on one line for a 2 kB zero-filled region)
        ("x", "1.5" + "\0" * 2000, r"line 12, column x: '1.5\\x00.*\\x00'\.\.\. \(2003 characters\) is not a number$"),
    ):
        p = _edit_row(_write_track(tmp_path / "b.csv", t + 100.0, _figure_eight(t)), 10, col, value)
        with pytest.raises(te.TrackFileError, match=r"b.csv, " + msg):
            te.read_track_csv(p)


def test_stamps_beyond_the_int64_clock_name_the_line_and_column(tmp_path):
    # before: an OverflowError traceback from np.array(stamps, dtype=np.int64) (track), and a t_ns of 1e20 taken as
    # a detection outside the track's span (detections)
    t = np.arange(0, 1, 0.01)
    for secs in ("99999999999999999999", "-9300000000"):
        p = _edit_row(_write_track(tmp_path / "b.csv", t + 100.0, _figure_eight(t)), 10, "secs", secs)
        with pytest.raises(te.TrackFileError, match=rf"b.csv, line 12, column secs: '{secs}' is beyond the int64 "
                                                    r"nanosecond clock \(\|secs\| < 9.2e9\)$"):
            te.read_track_csv(p)
    p = tmp_path / "d.csv"
    p.write_text("t_ns,x,y,z\n100,1,2,3\n99999999999999999999,1,2,3\n")
    with pytest.raises(te.TrackFileError, match=r"d.csv, line 3, column t_ns: '99999999999999999999' does not fit "
                                                r"int64 nanoseconds$"):
        te.read_detections_csv(p)


def test_a_row_of_more_fields_than_the_header_names_the_line(tmp_path):
    # before: only a row of fewer fields was refused; one of more was read from its first fields, so two rows run
    # together where a line break was lost gave one sample (its z with the next row's first field glued on) and
    # lost the other without a word
    t = np.arange(0, 1, 0.01)
    p = _write_track(tmp_path / "m.csv", t + 100.0, _figure_eight(t))
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:11] + [lines[11] + lines[12]] + lines[13:]) + "\n")
    with pytest.raises(te.TrackFileError, match=r"m.csv, line 12: 11 fields, header has 6$"):
        te.read_track_csv(p)
    p.write_text("\n".join(lines[:11] + [lines[11] + ",7"] + lines[12:]) + "\n")
    with pytest.raises(te.TrackFileError, match=r"m.csv, line 12: 7 fields, header has 6$"):
        te.read_track_csv(p)


def test_detections_rows_of_the_wrong_field_count_or_a_bad_field_name_line_and_column(tmp_path):
    # before: a row of more fields than the header (two rows run together) was read from its first ones and the
    # other lost without a word; one of fewer said "bad number: float() argument must be a string or a real
    # number, not 'NoneType'"; a bad field "bad number: could not convert string to float: ..." with the whole field
    p = tmp_path / "d.csv"
    for body, msg in (
        ("100,1,2,3\n200,1,2,3300,1,2,3\n", r"d.csv, line 3: 7 fields, header has 4$"),
        ("100,1,2,3\n200,1,2\n", r"d.csv, line 3: 3 fields, header has 4$"),
        ("100,1,2,3\n200,1,x,3\n", r"d.csv, line 3, column y: 'x' is not a number$"),
        ("100,1,2,3\n2e2,1,2,3\n", r"d.csv, line 3, column t_ns: '2e2' is not an integer$"),
    ):
        p.write_text("t_ns,x,y,z\n" + body)
        with pytest.raises(te.TrackFileError, match=r"detections file .*" + msg):
            te.read_detections_csv(p)
    p.write_text("t_ns,x,y,z\n100,1,2,3\n200,1,2,3\n")
    assert sorted(te.read_detections_csv(p)) == [100, 200]


def test_a_stamp_far_off_its_neighbours_is_skipped_and_counted(tmp_path):
    # before: a row 100000 s ahead sorted last and the 10 Hz grid covered 100000 s (the run never ended); a row
    # 1000 s behind sorted first (a 1000 s grid) and nothing was reported
    t = np.arange(0, 5, 0.01)
    cfg = _small_cfg()
    clean = te.load_track(_write_track(tmp_path / "c.csv", t + 100.0, _figure_eight(t)), cfg)
    for jump in (+100000, -1000):
        p = _write_track(tmp_path / "j.csv", t + 100.0, _figure_eight(t))
        _edit_row(p, 200, "secs", lambda s, j=jump: str(int(s) + j))
        tr = te.load_track(p, cfg)
        assert tr.skipped == {("j.csv", "samples with a stamp far off their neighbours"): 1}
        np.testing.assert_array_equal(tr.t_ns, clean.t_ns)
        assert np.abs(tr.truth_m - clean.truth_m).max() < 1e-3
    # the first row 1000 s behind, or the last 100000 s ahead: a lone end sample, also skipped and counted
    for row, jump in ((0, -1000), (t.size - 1, +100000)):
        p = _write_track(tmp_path / "e.csv", t + 100.0, _figure_eight(t))
        _edit_row(p, row, "secs", lambda s, j=jump: str(int(s) + j))
        tr = te.load_track(p, cfg)
        assert sum(tr.skipped.values()) == 1 and tr.t_ns.size <= clean.t_ns.size


def test_a_long_hole_is_reported_not_gridded(tmp_path):
    # before: a 1 h hole gave a 36000-scan grid, 15 s of tracker runs on scans without truth
    t = np.r_[np.arange(0, 4, 0.01), 3600 + np.arange(0, 4, 0.01)]
    p = _write_track(tmp_path / "g.csv", t + 100.0, _figure_eight(t))
    with pytest.raises(te.TrackFileError, match=r"g.csv: no sample for 3596.0 s between line 401 and line 402 "
                                                r"\(more than 60 s\)"):
        te.read_track_csv(p)


def test_a_glitch_in_the_last_sample_is_dropped():
    # before: the glitch filter never looked at the first or last sample
    t = np.arange(0, 3, 0.01)
    pos = _figure_eight(t)
    for k in (0, -1):
        p = pos.copy()
        p[k] += [0.0, 1e30, 0.0]
        g, truth, valid, vel, glitches = te.resample_track((t * NS).astype(np.int64), p, 10.0, 0.25, 20.0)
        assert glitches == 1 and np.abs(truth).max() < 10.0


def test_cli_prints_the_dropped_and_skipped_samples(tmp_path, monkeypatch, capsys):
    import sys

    from eval.cli import main

    t = np.arange(0, 4, 0.01)
    p = _write_track(tmp_path / "k.csv", t + 100.0, _figure_eight(t))
    _edit_row(p, 150, "x", "1e30")  # before: counted in details.json only
    _edit_row(p, 250, "secs", lambda s: str(int(s) + 100000))
    monkeypatch.setattr(sys, "argv", ["saa", "track-eval", str(p), "--out", str(tmp_path / "o"), "--fg-q", "1"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code in (0, None)
    out = capsys.readouterr().out
    assert "skipped: k.csv: 1 samples with a stamp far off their neighbours" in out
    assert "k.csv: 1 motion-capture glitch sample(s) dropped (faster than 20 m/s against their neighbours)" in out
    per = json.loads((tmp_path / "o" / "details.json").read_text())["per_track"]["k"]
    assert per["glitches_dropped"] == 1
    assert per["samples_skipped"] == {"samples with a stamp far off their neighbours": 1}


def _strict_json(text):
    """json.loads that fails on the bare NaN / Infinity words JSON does not have."""

    def refuse(word):
        raise AssertionError(f"not JSON: {word}")

    return json.loads(text, parse_constant=refuse)


def test_detections_that_give_nothing_usable_are_an_error(tmp_path):
    # before: exit 0, an all-NaN table and a metrics.json of 28 NaN literals
    t = np.arange(0, 3, 0.01)
    tr = te.load_track(_write_track(tmp_path / "s.csv", t + 10.0, _figure_eight(t)), _small_cfg())
    (tmp_path / "h.csv").write_text("t_ns,x,y,z\n")
    with pytest.raises(te.TrackFileError, match=r"h.csv: no data rows$"):
        te.read_detections_csv(tmp_path / "h.csv")
    (tmp_path / "off.csv").write_text("t_ns,x,y,z\n1000000000,1,2,3\n1100000000,1,2,3\n")
    with pytest.raises(te.TrackFileError, match=r"^detections file off.csv: none of its 2 detection\(s\) \(t_ns "
                                                r"1000000000..1100000000\) falls in the time span of track s \(t_ns "
                                                r"10000000000..12900000000\)$"):
        te.attach_detections(tr, te.read_detections_csv(tmp_path / "off.csv"), "detections file off.csv")


def test_metrics_without_a_figure_are_null_never_nan(tmp_path):
    from eval.jsonio import dumps_json

    assert dumps_json({"a": float("nan"), "b": [np.float32(np.inf), np.int64(3)], "c": np.array([1.5, np.nan])},
                      indent=None) == '{"a": null, "b": [null, 3], "c": [1.5, null]}'
    # a target never detected: no tracker has a track, every error figure is undefined
    t = np.arange(0, 3, 0.01)
    cfg = _small_cfg(pd_override=0.0, clutter_rate=0.0)
    tr = te.load_track(_write_track(tmp_path / "s.csv", t + 10.0, _figure_eight(t)), cfg)
    te.simulate_detections(tr, cfg, te.default_detection_model(cfg), np.random.default_rng(0))
    res, logs = te.evaluate([tr], cfg)
    assert math.isnan(res["overall"]["factor_graph"]["pos_rmse_m"])
    te.write_outputs(tmp_path / "o", [tr], res, logs, cfg)
    m = _strict_json((tmp_path / "o" / "metrics.json").read_text())
    assert m["factor_graph"]["pos_rmse_m"] is None and m["tracks"] == 1
    _strict_json((tmp_path / "o" / "details.json").read_text())


def test_cli_refuses_a_negative_seed(tmp_path, monkeypatch, capsys):
    # before: "ValueError: expected non-negative integer" from numpy's default_rng
    from tests.test_cli_bad_input import run_saa

    t = np.arange(0, 3, 0.01)
    p = _write_track(tmp_path / "s.csv", t + 10.0, _figure_eight(t))
    code, _, err = run_saa(monkeypatch, capsys, "track-eval", p, "--out", tmp_path / "o", "--seed=-1")
    assert code == 2 and "Invalid value for '--seed': Input should be greater than or equal to 0" in err, err
    assert not (tmp_path / "o").exists()


def test_cli_refuses_a_run_with_no_target_detection_and_says_why(tmp_path, monkeypatch, capsys):
    # before: exit 0, an all-NaN table and "wrote 5 files"
    from tests.test_cli_bad_input import one_error

    t = np.arange(0, 3, 0.01)
    p = _write_track(tmp_path / "s.csv", t + 10.0, _figure_eight(t))
    out = tmp_path / "o"
    assert one_error(monkeypatch, capsys, "track-eval", p, "--out", out, "--pd", "0") == (
        "saa: error: no detection of the target on any track (s): the detection probability is 0 (--pd 0); "
        "nothing to score"
    )
    line = one_error(monkeypatch, capsys, "track-eval", p, "--out", out, "--pd", "model", "--ownship-offset",
                     "10000,0,0")
    assert line.startswith("saa: error: no detection of the target on any track (s): every track is out of the "
                           "detection model's range (1-100 m) from the ownship: the target is 99"), line
    assert line.endswith("m away (ownship offset (10000.0, 0.0, 0.0) m from the track centroid); nothing to score")
    assert not out.exists()
    # the library check itself: one detected scan on one track is enough
    from hw.errors import ConfigError

    cfg = _small_cfg(pd_override=0.0, clutter_rate=0.0)
    tr = te.load_track(p, cfg)
    model = te.default_detection_model(cfg)
    te.simulate_detections(tr, cfg, model, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="the detection probability is 0"):
        te.check_target_detected([tr], cfg, model)
    cfg1 = _small_cfg(pd_override=1.0, clutter_rate=0.0)
    te.simulate_detections(tr, cfg1, model, np.random.default_rng(0))
    te.check_target_detected([tr], cfg1, model)


def test_cli_caps_the_clutter_rate_at_what_the_scoring_can_tell_from_the_target(tmp_path, monkeypatch, capsys):
    # before: --clutter-rate 1e6 ran for ever without a word (a million detections per scan through four trackers)
    from tests.test_cli_bad_input import one_error

    t = np.arange(0, 3, 0.01)
    p = _write_track(tmp_path / "s.csv", t + 10.0, _figure_eight(t))
    assert one_error(monkeypatch, capsys, "track-eval", p, "--out", tmp_path / "o", "--clutter-rate", "1e6") == (
        "saa: error: --clutter-rate: expected at most 16 false detections per scan, got 1e+06 (at 16, one falls on "
        "average within the 2 m association radius of any point of the 8 m clutter disc)"
    )
    assert not (tmp_path / "o").exists()


def test_bench_track_takes_its_default_track_from_saa_shared_data(tmp_path, monkeypatch, capsys):
    # README: SAA_SHARED_DATA points every command at another data folder. Before, bench track looked only in
    # ../shared/data: the real track there (or, in a plain clone, the synthetic figure-eight) was timed instead.
    import sys

    from eval.cli import main

    t = np.arange(0, 4, 0.01)
    (tmp_path / "uav_tracks").mkdir()
    _write_track(tmp_path / "uav_tracks" / "holybro_track_1.csv", t + 100.0, _figure_eight(t))
    monkeypatch.setenv("SAA_SHARED_DATA", str(tmp_path))
    monkeypatch.setattr(sys, "argv", ["saa", "bench", "track", "--scans", "600"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code in (0, None)
    assert "tracker update time, 40 scans of holybro_track_1.csv" in " ".join(capsys.readouterr().out.split())
    monkeypatch.setenv("SAA_SHARED_DATA", str(tmp_path / "empty"))  # no track there: the synthetic one
    monkeypatch.setattr(sys, "argv", ["saa", "bench", "track", "--scans", "30"])
    with pytest.raises(SystemExit):
        main()
    assert "30 scans of synthetic figure-eight" in " ".join(capsys.readouterr().out.split())
