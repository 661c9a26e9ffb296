"""Bad input to the landed ``saa`` commands: each ends in one line ``saa: error: ...`` (exit 1) naming the file or
option and what is wrong, or in a successful run that reports what it skipped. Never a traceback.

The commands run in-process through :func:`eval.cli.main` (the same error handling as the installed ``saa``), which
keeps the file fast; one test runs the real subprocess to pin the whole path.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

PNG_HEAD = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(64)


def run_saa(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``saa ARGS`` run in this process."""
    from eval.cli import main

    monkeypatch.setattr(sys, "argv", ["saa", *map(str, args)])
    with pytest.raises(SystemExit) as exc:
        main()
    out = capsys.readouterr()
    code = exc.value.code
    return (0 if code is None else int(code)), out.out, out.err


def one_error(monkeypatch, capsys, *args: str) -> str:
    """The single error line of a failing ``saa ARGS``; fails unless it is exit 1 with exactly that one line."""
    code, _, err = run_saa(monkeypatch, capsys, *args)
    lines = [ln for ln in err.splitlines() if ln.strip() and "\r" not in ln]  # tqdm redraws are not messages
    assert code == 1, err
    assert len(lines) == 1 and lines[0].startswith("saa: error: "), err
    return lines[0]


# ---------------------------------------------------------------------------------------------- saa info
def test_info_wrong_file_types_name_the_file_and_format(tmp_path, monkeypatch, capsys):
    png = tmp_path / "photo.bag"
    png.write_bytes(PNG_HEAD)
    # before: "cannot open bag: 'utf-8' codec can't decode byte 0x89 in position 0: invalid start byte"
    line = one_error(monkeypatch, capsys, "info", png)
    assert f"{png}: not a ROS 1 bag: starts with b'\\x89PNG" in line and "expected b'#ROSBAG V2.0\\n'" in line
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    assert one_error(monkeypatch, capsys, "info", empty) == f"saa: error: {empty}: empty file (0 bytes), not a ROS 1 bag"
    bad_mcap = tmp_path / "x.mcap"
    bad_mcap.write_bytes(PNG_HEAD)
    assert f"{bad_mcap}: not an mcap file" in one_error(monkeypatch, capsys, "info", bad_mcap)
    assert one_error(monkeypatch, capsys, "info", tmp_path / "nope.bag") == (
        f"saa: error: recording not found: {tmp_path / 'nope.bag'}"
    )


def test_info_on_a_telemetry_log_lists_its_messages_and_what_was_skipped(tmp_path, monkeypatch, capsys):
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    out = bytearray()
    for k in range(30):
        t = 1.7e9 + 0.1 * k + (5e5 if k == 12 else 0.0)  # one damaged logger stamp
        out += int(round(t * 1e6)).to_bytes(8, "big") + mav2.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3).pack(m)
        if k == 20:
            out += bytes(8) + b"\xfd\x09\x00\x00\x07\x01\x01\x00\x00\x00" + bytes(11)  # a frame with a bad CRC
    log = tmp_path / "flight.tlog"
    log.write_bytes(bytes(out))
    code, text, err = run_saa(monkeypatch, capsys, "info", log)
    assert code == 0, err
    assert "HEARTBEAT" in text and "29 MAVLink messages over 2.900 s" in text
    assert "1 logger stamps out of sequence" in text and "bad checksum or framing" in text
    tiny = tmp_path / "tiny.tlog"
    tiny.write_bytes(b"abc")
    assert one_error(monkeypatch, capsys, "info", tiny) == f"saa: error: {tiny}: too short for a MAVLink tlog (3 bytes)"


def test_info_tlog_without_messages_or_with_an_unknown_type_is_one_line(tmp_path, monkeypatch, capsys):
    from pymavlink.dialects.v20 import ardupilotmega as mav2

    # before: "0 MAVLink messages", exit 0, for each of them
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert one_error(monkeypatch, capsys, "info", empty) == f"saa: error: {empty}: empty file (0 bytes), not a MAVLink tlog"
    bag = tmp_path / "renamed.tlog"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 40)
    assert f"{bag}: no MAVLink messages found in 10253 bytes" in one_error(monkeypatch, capsys, "info", bag)
    m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    log = tmp_path / "flight.tlog"
    log.write_bytes(b"".join(int((1.7e9 + 0.1 * k) * 1e6).to_bytes(8, "big")
                             + mav2.MAVLink_heartbeat_message(2, 3, 81, 4, 3, 3).pack(m) for k in range(10)))
    assert one_error(monkeypatch, capsys, "info", log, "--topic", "NOPE") == (
        f"saa: error: {log}: message type(s) NOPE not in tlog; it has: HEARTBEAT"
    )


def test_info_bag_folder_with_broken_metadata_is_one_line(tmp_path, monkeypatch, capsys):
    bag = tmp_path / "b"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    (bag / "b_0.db3").write_bytes(b"SQLite format 3\x00" + bytes(100))
    # before: the YAML parser's message over four lines
    line = one_error(monkeypatch, capsys, "info", bag)
    assert line.startswith(f"saa: error: {bag}: cannot open bag: ") and "metadata.yaml" in line


@pytest.mark.parametrize(("content", "what"), [
    ("", "empty (no YAML document)"),
    ("- a\n- b\n", "the top level is a list, not a mapping"),
    ("version: 9\n", "no rosbag2_bagfile_information (top-level keys: version)"),
    ("rosbag2_bagfile_information: 3\n", "rosbag2_bagfile_information is a number, not a mapping"),
    ("rosbag2_bagfile_information: {version: 9}\n", "missing key 'relative_file_paths'"),
])
def test_info_bag_folder_with_metadata_of_the_wrong_shape_names_it(tmp_path, monkeypatch, capsys, content, what):
    import numpy as np

    from hw import ImuSample
    from hw.bag_writer import BagWriter

    bag = tmp_path / "b"
    with BagWriter(bag) as w:
        w.write("/imu", ImuSample(1_700_000_000_000_000_000, np.zeros(3), np.zeros(3)))
    (bag / "metadata.yaml").write_text(content)
    # before: "Invalid bag metadata: 'NoneType' object is not subscriptable." (or "list indices must be integers")
    assert one_error(monkeypatch, capsys, "info", bag) == f"saa: error: {bag}: cannot open bag: metadata.yaml: {what}"


def test_info_file_compressed_bag_cut_short_is_one_line_not_interrupted(tmp_path, monkeypatch, capsys):
    # before: a zstd file-compressed bag cut short said "saa: interrupted" with exit code 130 (the decompressor's
    # EOFError, which click takes for end of input at a prompt), and one whose data is no zstd a ZstdError traceback
    import numpy as np
    import yaml

    from hw import ImuSample
    from hw.bag_writer import BagWriter

    try:  # where rosbags takes zstd from
        from compression import zstd
    except ImportError:
        from backports import zstd
    bag = tmp_path / "b"
    with BagWriter(bag) as w:
        for k in range(50):
            w.write("/imu", ImuSample(1_700_000_000_000_000_000 + k * 5_000_000, np.zeros(3), np.zeros(3)))
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    (storage,) = info["relative_file_paths"]
    packed = zstd.compress((bag / storage).read_bytes())
    (bag / storage).unlink()
    info.update(compression_format="zstd", compression_mode="file", relative_file_paths=[storage + ".zstd"])
    for f in info["files"]:
        f["path"] = storage + ".zstd"
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    (bag / (storage + ".zstd")).write_bytes(packed)
    code, out, err = run_saa(monkeypatch, capsys, "info", bag)
    assert code == 0 and "imu: 50 over" in out, err
    (bag / (storage + ".zstd")).write_bytes(packed[: len(packed) // 2])
    assert one_error(monkeypatch, capsys, "info", bag) == (
        f"saa: error: {bag}: cannot open bag: its zstd-compressed storage file is cut short (EOFError: Compressed "
        "file ended before the end-of-stream marker was reached)")
    (bag / (storage + ".zstd")).write_bytes(b"not zstd at all" * 10)
    assert one_error(monkeypatch, capsys, "info", bag).startswith(
        f"saa: error: {bag}: cannot open bag: its zstd-compressed storage file is damaged (ZstdError: ")


def test_info_bag_lists_topics_it_does_not_read_and_what_metadata_gets_wrong(tmp_path, monkeypatch, capsys):
    import numpy as np
    import yaml

    from hw import ImuSample
    from hw.bag_writer import BagWriter

    bag = tmp_path / "b"
    with BagWriter(bag) as w:
        for k in range(20):
            w.write("/imu", ImuSample(1_700_000_000_000_000_000 + k * 5_000_000, np.zeros(3), np.zeros(3)))
            w.write("/imu2", ImuSample(1_700_000_000_000_000_000 + k * 5_000_000, np.zeros(3), np.zeros(3)))
        w.write_json("/saa/rig", 1_700_000_000_000_000_000, {"rig": "test"})
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    by = {t["topic_metadata"]["name"]: t for t in meta["rosbag2_bagfile_information"]["topics_with_message_count"]}
    by["/imu"]["topic_metadata"]["type"] = "sensor_msgs/msg/Foo"
    by["/imu2"]["message_count"] = 5000
    (bag / "metadata.yaml").write_text(yaml.safe_dump(meta))
    monkeypatch.setenv("COLUMNS", "200")
    code, text, err = run_saa(monkeypatch, capsys, "info", bag)
    assert code == 0, err
    rows = {ln.split("│")[1].strip(): [c.strip() for c in ln.split("│")[2:5]] for ln in text.splitlines() if "│" in ln}
    # before: /imu and /saa/rig were left out of the table, and /imu2 showed metadata's 5000 where 20 were read
    assert rows["/imu"] == ["-", "sensor_msgs/msg/Foo", "0 (not read: no reader for this type)"]
    assert rows["/saa/rig"] == ["json", "std_msgs/msg/String", "1 (not read: read only when its topic is asked for)"]
    assert rows["/imu2"] == ["imu", "sensor_msgs/msg/Imu", "20"]
    assert "note: /imu2: metadata.yaml says 5000 messages, the storage holds 20" in text
    assert "note: /imu: metadata.yaml says 20 messages of sensor_msgs/msg/Foo" in text and "imu: 20 over" in text


def test_info_truncated_ros1_bag_says_what_happened(shared_data, tmp_path, monkeypatch, capsys):
    src = (shared_data / "ros_bags" / "husky_imu_gps.bag").read_bytes()
    half = tmp_path / "half.bag"
    half.write_bytes(src[: len(src) // 2])
    line = one_error(monkeypatch, capsys, "info", half)
    assert f"{half}: cannot open bag:" in line and "truncated or unclosed ROS 1 bag?" in line


def test_info_truncated_pcap_and_vnbin_report_the_skip(shared_data, tmp_path, monkeypatch, capsys):
    pcap = (shared_data / "lidar_pcap" / "vlp16.pcap").read_bytes()
    (tmp_path / "half.pcap").write_bytes(pcap[: len(pcap) // 2 + 37])  # cut inside a packet record
    code, out, err = run_saa(monkeypatch, capsys, "info", tmp_path / "half.pcap")
    assert code == 0, err
    assert "skipped: udp:2368: 1 truncated records" in out
    vn = (shared_data / "vectornav" / "VectorNav_Static" / "vn310-imu.vnbin").read_bytes()
    (tmp_path / "half.vnbin").write_bytes(vn[: len(vn) // 2 + 5])
    code, out, err = run_saa(monkeypatch, capsys, "info", tmp_path / "half.vnbin")
    assert code == 0, err
    assert "1 truncated frame at the end" in out
    (tmp_path / "rand.pcap").write_bytes(b"\xee\x31\x88\xdb" + bytes(60))
    assert "not a pcap/pcapng file: magic ee3188db at offset 0" in one_error(
        monkeypatch, capsys, "info", tmp_path / "rand.pcap"
    )


def test_info_truncated_kitti_scan_is_counted(shared_data, tmp_path, monkeypatch, capsys):
    k = tmp_path / "kitti"
    (k / "velodyne_first10").mkdir(parents=True)
    for f in (shared_data / "kitti00").glob("*.txt"):
        (k / f.name).symlink_to(f)  # the shared layout, with 3 of its scans, the middle one cut short
    scans = sorted((shared_data / "kitti00" / "velodyne_first10").glob("*.bin"))[:3]
    for i, s in enumerate(scans):
        data = s.read_bytes()
        (k / "velodyne_first10" / s.name).write_bytes(data if i != 1 else data[: len(data) // 2 + 3])
    code, out, err = run_saa(monkeypatch, capsys, "info", k)
    assert code == 0, err
    text = " ".join(out.split())
    assert "velodyne_first10: 1 truncated .bin scans (size not a multiple of 16 bytes)" in text
    assert "lidar: 2," in text


# ---------------------------------------------------------------------------------------------- saa sim
@pytest.mark.parametrize(
    ("content", "message"),
    [
        # before: "not valid YAML: while parsing a flow node" followed by three more lines
        (b"nope: [\n", "not valid YAML at line 2, column 1: expected the node content, but found '<stream end>'"),
        (b"- 1\n- 2\n", "expected a mapping of FlightConfig fields at the top level, got a list"),
        # before: a TypeError traceback from dict([1])
        (b"stress: [1]\n", "stress: expected a mapping of flags (spins, blackout, feature_poor)"),
        (b"duration_s: 5\nwings: 2\n", "flight config: wings: Extra inputs are not permitted"),
        (PNG_HEAD, "not a text (YAML) file: byte 0 is not UTF-8"),
    ],
    ids=["bad-yaml", "list", "stress-list", "unknown-field", "binary"],
)
def test_sim_flight_bad_config_file(tmp_path, monkeypatch, capsys, content, message):
    cfg = tmp_path / "flight.yaml"
    cfg.write_bytes(content)
    assert one_error(monkeypatch, capsys, "sim", "flight", "--out", tmp_path / "o", "--config", cfg) == (
        f"saa: error: {cfg}: {message}"
    )
    assert not (tmp_path / "o").exists()  # nothing half-written


def test_sim_flight_out_of_range_option(tmp_path, monkeypatch, capsys):
    assert one_error(monkeypatch, capsys, "sim", "flight", "--out", tmp_path / "o", "--imu-rate", "5000") == (
        "saa: error: flight config: imu_rate_hz: Input should be less than or equal to 800"
    )


def test_sim_kitti_replay_and_bench_sim_options(tmp_path, monkeypatch, capsys):
    # before: pydantic ValidationError tracebacks
    assert one_error(
        monkeypatch, capsys, "sim", "kitti-replay", "--kitti", tmp_path, "--out", tmp_path / "o", "--duration", "-2"
    ) == "saa: error: kitti-replay options: duration_s: Input should be greater than 0"
    assert one_error(monkeypatch, capsys, "bench", "sim", "--duration", "-1") == (
        "saa: error: bench sim options: duration_s: Input should be greater than 0"
    )
    assert one_error(monkeypatch, capsys, "sim", "kitti-replay", "--kitti", tmp_path / "no", "--out", tmp_path / "o") == (
        f"saa: error: KITTI folder not found: {tmp_path / 'no'}"
    )


# ---------------------------------------------------------------------------------------------- saa track-eval
def _track_csv(path: Path, n: int = 400, nan_row: int | None = None, drop: str | None = None) -> Path:
    cols = ["secs", "nsecs", "x", "y", "z"]
    t = 1_690_000_000_000_000_000 + np.arange(n) * 10_000_000
    rows = []
    for i, ti in enumerate(t):
        vals = {"secs": str(ti // 10**9), "nsecs": str(ti % 10**9), "x": f"{np.sin(i / 50):.4f}", "y": "1.0",
                "z": "nan" if i == nan_row else "2.0"}
        rows.append(",".join(vals[c] for c in cols if c != drop))
    path.write_text(",".join(c for c in cols if c != drop) + "\n" + "\n".join(rows) + "\n")
    return path


def test_track_eval_bad_files_and_options(tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    good = _track_csv(tmp_path / "good.csv")
    png = tmp_path / "t.csv"
    png.write_bytes(PNG_HEAD)
    # before: UnicodeDecodeError traceback
    assert one_error(monkeypatch, capsys, "track-eval", png, "--out", out) == (
        f"saa: error: track file {png}: not a CSV text file (byte 0 is not UTF-8)"
    )
    noz = _track_csv(tmp_path / "noz.csv", drop="z")
    assert one_error(monkeypatch, capsys, "track-eval", noz, "--out", out) == (
        f"saa: error: track file {noz}: missing column(s) z (expected secs,nsecs,x,y,z)"
    )
    nan = _track_csv(tmp_path / "nan.csv", nan_row=7)
    assert one_error(monkeypatch, capsys, "track-eval", nan, "--out", out) == (
        f"saa: error: track file {nan}, line 9: NaN/inf position"
    )
    # before: "track-eval options: 1 validation error for EvalConfig" and three more lines
    assert one_error(monkeypatch, capsys, "track-eval", good, "--out", out, "--pd", "2") == (
        "saa: error: track-eval options: pd_override: Input should be less than or equal to 1"
    )
    # before: accepted silently and run with the range-dependent noise model
    assert one_error(monkeypatch, capsys, "track-eval", good, "--out", out, "--noise-sigma", "-1") == (
        "saa: error: --noise-sigma: expected a number >= 0, got -1.0"
    )
    assert one_error(monkeypatch, capsys, "track-eval", good, "--out", out, "--detections", png) == (
        f"saa: error: detections file {png}: not a CSV text file (byte 0 is not UTF-8)"
    )
    # before: "input file(s) not found: ..." of a folder that is there
    assert one_error(monkeypatch, capsys, "track-eval", tmp_path, "--out", out) == (
        f"saa: error: input file(s) {tmp_path}: a folder, expected a CSV file"
    )
    assert one_error(monkeypatch, capsys, "track-eval", tmp_path / "nope.csv", "--out", out) == (
        f"saa: error: input file(s) not found: {tmp_path / 'nope.csv'}"
    )
    assert not out.exists()


# ---------------------------------------------------------------------------------------------- saa eval-traj
def test_eval_traj_options_checked_before_work(tmp_path, monkeypatch, capsys):
    rec = tmp_path / "r.bag"
    rec.write_bytes(b"#ROSBAG V2.0\n")
    out = tmp_path / "o"
    # before: "too short to align: 0 matched poses, need at least 3" after localizing the whole recording
    assert one_error(monkeypatch, capsys, "eval-traj", rec, "--out", out, "--align-first", "-3") == (
        "saa: error: --align-first: expected a duration > 0 s, got -3.0"
    )
    assert one_error(monkeypatch, capsys, "eval-traj", rec, "--out", out, "--workers", "-2") == (
        "saa: error: --workers: expected 0 (one per core) or a positive count, got -2"
    )
    # before: an OverflowError traceback in trajectory.align after the whole run (inf, 1e308)
    for v in ("inf", "1e308"):
        assert one_error(monkeypatch, capsys, "eval-traj", rec, "--out", out, f"--align-first={v}") == (
            f"saa: error: --align-first: expected at most 1000000 s (a recording's length), got {float(v)}"
        )
    # before: accepted; after the run "degenerate SE(3) alignment" or "trajectory 'gnss': non-finite positions"
    for v in ("nan,0,0", "0,inf,0"):
        assert one_error(monkeypatch, capsys, "eval-traj", rec, "--out", out, "--lever-arm", v) == (
            f"saa: error: --lever-arm: every value must be finite, got '{v}'"
        )
    bad = tmp_path / "c.yaml"
    bad.write_text("nav: [\n")
    line = one_error(monkeypatch, capsys, "eval-traj", rec, "--out", out, "--config", bad)
    assert line.startswith(f"saa: error: {bad}: not valid YAML")


def test_localize_without_the_streams_it_needs_writes_nothing(shared_data, tmp_path, monkeypatch, capsys):
    # before: "0 scan states -> out.tum" and an empty trajectory file, as if the recording had been localized
    bag = shared_data / "ros_bags" / "husky_imu_gps.bag"
    if not bag.is_file():
        pytest.skip("shared data: ros_bags/husky_imu_gps.bag not present")
    out = tmp_path / "out.tum"
    line = one_error(monkeypatch, capsys, "localize", bag, "--out", out)
    assert line.startswith(f"saa: error: {bag}: no LIDAR stream; the fused localizer needs LIDAR and IMU")
    assert "/imu/data (imu)" in line
    line = one_error(monkeypatch, capsys, "localize", bag, "--out", out, "--mode", "lidar_only")
    assert "no LIDAR stream; the lidar_only localizer needs LIDAR (streams" in line
    assert one_error(monkeypatch, capsys, "localize", bag, "--out", out, "--mode", "icp") == (
        "saa: error: --mode: expected one of fused, lidar_only, got 'icp'"
    )
    assert "no LIDAR stream; bench nav needs LIDAR and IMU" in one_error(monkeypatch, capsys, "bench", "nav", bag)
    assert not out.exists()


def test_localize_config_is_the_root_file_or_its_nav_section(tmp_path, monkeypatch, capsys):
    from eval.cli_nav import _load_nav_config
    from eval.config import load_config

    # before: the root file ``saa config show`` prints was refused ("nav: Extra inputs are not permitted")
    root = tmp_path / "root.yaml"
    root.write_text("rig:\n  gravity_mps2: 9.81\nnav:\n  kiss:\n    voxel_size_m: 0.7\nguidance:\n  policy: none\n")
    nav = _load_nav_config(root)
    assert nav == load_config(root).nav and nav.kiss.voxel_size_m == 0.7 and nav.rig.gravity_mps2 == 9.81
    section = tmp_path / "section.yaml"  # saa config show --section nav
    section.write_text("nav:\n  kiss:\n    voxel_size_m: 0.7\n")
    assert _load_nav_config(section).kiss.voxel_size_m == 0.7
    bare = tmp_path / "bare.yaml"  # a nav section alone, as before
    bare.write_text("kiss:\n  voxel_size_m: 0.7\n")
    assert _load_nav_config(bare).kiss.voxel_size_m == 0.7

    rec = tmp_path / "never-opened.bag"  # the file is checked before the recording is opened
    for content, message in [
        ("a: [1, 2\n", "not valid YAML at line 2, column 1: expected ',' or ']'"),
        ("- 1\n- 2\n", "expected a mapping of config fields at the top level, got a list"),
        ("kiss:\n  voxel_size_m: -1\n", "invalid nav config: kiss.voxel_size_m: Input should be greater than 0"),
        ("nav:\n  kiss:\n    voxel_size_m: -1\n",
         "invalid configuration: nav.kiss.voxel_size_m: Input should be greater than 0"),
    ]:
        cfg = tmp_path / "c.yaml"
        cfg.write_text(content)
        line = one_error(monkeypatch, capsys, "localize", rec, "--out", tmp_path / "o.tum", "--config", cfg)
        assert line.startswith(f"saa: error: {cfg}: {message}"), line
    assert not (tmp_path / "o.tum").exists()


def test_output_paths_are_checked_before_the_run(tmp_path, monkeypatch, capsys):
    rec = tmp_path / "never-opened.bag"  # every check below comes before the recording is opened
    folder = tmp_path / "folder"
    folder.mkdir()
    a_file = tmp_path / "file"
    a_file.write_text("")
    # before: "[Errno 21] Is a directory" after the whole run, without naming --out; a FileExistsError traceback
    assert one_error(monkeypatch, capsys, "localize", rec, "--out", folder) == (
        f"saa: error: --out {folder}: is a directory, expected a file path"
    )
    assert one_error(monkeypatch, capsys, "localize", rec, "--out", a_file / "x.tum") == (
        f"saa: error: --out {a_file / 'x.tum'}: {a_file} is a file, not a folder"
    )
    assert one_error(monkeypatch, capsys, "localize", rec, "--out", tmp_path / "k.tum", "--imu-out", folder) == (
        f"saa: error: --imu-out {folder}: is a directory, expected a file path"
    )
    same = tmp_path / "k.tum"
    assert one_error(monkeypatch, capsys, "localize", rec, "--out", same, "--imu-out", same) == (
        f"saa: error: --imu-out {same} is the --out file: the IMU-rate states would replace the scan states"
    )
    # before: a traceback after the whole evaluation
    assert one_error(monkeypatch, capsys, "eval-traj", rec, "--out", a_file) == (
        f"saa: error: --out {a_file}: is a file, expected a folder"
    )
    assert one_error(monkeypatch, capsys, "eval-traj", rec, rec, "--out", a_file / "sub") == (
        f"saa: error: --out {a_file / 'sub'}: {a_file} is a file, not a folder"
    )
    # the library too (a batch's subfolder that is a file fails that recording before its run)
    from eval.eval_traj import evaluate_estimate, evaluate_recording
    from eval.outputs import OutputError

    with pytest.raises(OutputError, match="^output folder .*: is a file, expected a folder$"):
        evaluate_recording(rec, a_file)
    with pytest.raises(OutputError, match="^output folder .*: is a file, expected a folder$"):
        evaluate_estimate(rec, a_file, "x.tum")
    assert not same.exists() and a_file.read_text() == ""


def test_localize_write_error_is_one_line():
    from types import SimpleNamespace

    from eval.cli_nav import _write_tum
    from eval.outputs import OutputError

    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full on this system")
    state = SimpleNamespace(t_ns=1_000_000_000, T_world_body=np.eye(4))
    # before: an OSError traceback (ENOSPC)
    with pytest.raises(OutputError, match=r"^--out /dev/full: cannot write: No space left on device$"):
        _write_tum(Path("/dev/full"), [state] * 2000)


def test_localize_kitti_start_without_imu_says_so(shared_data, tmp_path, monkeypatch, capsys):
    kitti = shared_data / "kitti00"
    if not (kitti / "velodyne_first10").is_dir():
        pytest.skip("shared data: kitti00 not present")
    out, imu_out = tmp_path / "k.tum", tmp_path / "kimu.tum"
    # before: an empty kimu.tum without a word, and no sign that no scan was fused with the IMU (KITTI's first 10
    # scans fall in a real 1.9 s gap of its IMU)
    code, stdout, _ = run_saa(monkeypatch, capsys, "localize", kitti, "--out", out, "--imu-out", imu_out)
    text = " ".join(stdout.split())
    assert code == 0 and "10 scan states" in text and len(out.read_text().splitlines()) == 10
    assert ("warning the fused localizer never finished its initialisation: all 10 states in "
            f"{out} are LIDAR odometry alone, no IMU was fused") in text
    assert f"warning no IMU-rate states: {imu_out} is empty (the localizer never left its initialisation)" in text
    assert imu_out.read_text() == ""
    assert one_error(monkeypatch, capsys, "localize", kitti, "--out", out, "--imu-out", imu_out,
                     "--mode", "lidar_only") == (
        "saa: error: --imu-out: the lidar_only mode has no IMU-rate states (use --mode fused)"
    )


def test_localize_and_bench_nav_report_what_the_reader_skipped(shared_data, tmp_path, monkeypatch, capsys):
    # before: only the localizer's own skips were printed, so a run on a damaged recording (a scan cut short here;
    # 9 mcap chunks with a bad checksum and 1083 messages in them, or 1619 sqlite pages lost) did not say so
    kitti = shared_data / "kitti00"
    if not (kitti / "velodyne_first10").is_dir():
        pytest.skip("shared data: kitti00 not present")
    k = tmp_path / "kitti"
    (k / "velodyne_first10").mkdir(parents=True)
    for f in kitti.glob("*.txt"):
        (k / f.name).symlink_to(f)
    for i, s in enumerate(sorted((kitti / "velodyne_first10").glob("*.bin"))[:4]):
        data = s.read_bytes()
        (k / "velodyne_first10" / s.name).write_bytes(data if i != 2 else data[: len(data) // 2 + 3])
    want = "skipped in the recording: velodyne_first10: 1 truncated .bin scans (size not a multiple of 16 bytes)"
    code, out, err = run_saa(monkeypatch, capsys, "localize", k, "--out", tmp_path / "k.tum", "--mode", "lidar_only")
    assert code == 0, err
    assert want in " ".join(out.split()) and len((tmp_path / "k.tum").read_text().splitlines()) == 3
    code, out, err = run_saa(monkeypatch, capsys, "bench", "nav", k, "--memory-minutes", "0")
    assert code == 0, err
    assert want in " ".join(out.split())


def test_bench_detect_kitti_reads_its_scans_and_poses_through_the_kitti_checks(tmp_path, monkeypatch, capsys):
    # before: a scan cut short ("cannot reshape array") and a ragged pose line ("the number of columns changed")
    # were tracebacks, a NaN pose was used as it was, a NaN point ended in "LidarScan.points_xyz: 1 non-finite
    # value(s)" naming no file; all of it after the simulated sweeps had been timed
    k = tmp_path / "k"
    (k / "velodyne_first10").mkdir(parents=True)
    rng = np.random.default_rng(1)
    for i in range(2):
        pts = np.column_stack([rng.uniform(-20, 20, (200, 3)), rng.uniform(0, 1, 200)]).astype(np.float32)
        pts.tofile(k / "velodyne_first10" / f"{i:06d}.bin")
    pose = "1 0 0 0 0 1 0 0 0 0 1 0\n"
    (k / "KITTI_00_gt_poses_evo.txt").write_text(pose * 2)
    args = ("bench", "detect", "--kitti", k, "--scans", "1", "--flight-s", "0", "--trials", "0")
    bad = k / "velodyne_first10" / "000001.bin"
    good = bad.read_bytes()
    bad.write_bytes(good[:-5])
    assert one_error(monkeypatch, capsys, *args) == (
        f"saa: error: {bad}: truncated .bin scan: 3195 bytes is not a whole number of 16-byte points "
        "(float32 x, y, z, reflectance)")
    bad.write_bytes(good)
    (k / "KITTI_00_gt_poses_evo.txt").write_text(pose + "1 0 0 nan 0 1 0 0 0 0 1 0\n")
    assert one_error(monkeypatch, capsys, *args).startswith(
        f"saa: error: {k / 'KITTI_00_gt_poses_evo.txt'}: cannot parse ground-truth poses: line 2 has a non-finite")
    (k / "KITTI_00_gt_poses_evo.txt").write_text(pose + "1 0 0 0 0 1 0 0 0 0 1\n")
    assert "line 2 is not 12 numbers" in one_error(monkeypatch, capsys, *args)
    (k / "KITTI_00_gt_poses_evo.txt").write_text(pose)
    assert one_error(monkeypatch, capsys, *args) == (
        f"saa: error: {k / 'KITTI_00_gt_poses_evo.txt'}: 1 poses for 2 scans in velodyne_first10")


# ---------------------------------------------------------------------------------------------- perception
def test_project_lidar_and_calib_options(tmp_path, monkeypatch, capsys):
    f = tmp_path / "x"
    f.write_text("")
    common = ["--pcd", f, "--image", f, "--intrinsics", f, "--extrinsic", f, "--out", tmp_path / "o"]
    lst = tmp_path / "p.yaml"
    lst.write_text("- 1\n")
    # before: "invalid perception config: 1 validation error for PerceptionConfig" and three more lines
    assert one_error(monkeypatch, capsys, "project-lidar", *common, "--config", lst) == (
        f"saa: error: {lst}: expected a mapping of PerceptionConfig fields at the top level, got a list"
    )
    # before: a usage box and exit code 2
    assert one_error(monkeypatch, capsys, "project-lidar", *common, "--image-size", "12") == (
        "saa: error: --image-size: expected WIDTHxHEIGHT in pixels, e.g. 1920x1200, got '12'"
    )
    img = tmp_path / "a.png"
    img.write_bytes(PNG_HEAD)
    calib = ["calib", "camera", img, "--board", "7x5", "--out", tmp_path / "c"]
    # before: a 9 s corner search, then "needs the board in at least 3 images"
    assert one_error(monkeypatch, capsys, *calib, "--square", "-1") == (
        "saa: error: --square: expected the square edge in metres > 0, got -1.0"
    )
    # before: pydantic ValidationError traceback
    assert one_error(monkeypatch, capsys, *calib, "--square", "0.1", "--model", "weird") == (
        "saa: error: calib camera options: model: String should match pattern '^(standard|rational|fisheye)$'"
    )
    assert one_error(monkeypatch, capsys, "bench", "detect", "--scans", "0") == (
        "saa: error: --scans: expected a count >= 1, got 0"
    )


def test_pcd_with_nan_points_is_counted_and_truncated_pcd_named(tmp_path):
    from hw.camera_files import read_pcd
    from hw.errors import ReaderError

    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n"
    (tmp_path / "a.pcd").write_text(head + "1 2 3\nnan nan nan\n4 5 6\n")
    c = read_pcd(tmp_path / "a.pcd")
    assert c.n_dropped == 1 and c.points_xyz.shape == (2, 3)
    # before: kept, and projected into numpy overflow RuntimeWarnings ("overflow encountered in square"): a point
    # at 1e308 m (ascii), or 1e37 m (a float32 whose exponent byte was hit), is damage
    (tmp_path / "f.pcd").write_text(head + "1 2 3\n-1e308 2 3\n4 5 6\n")
    c = read_pcd(tmp_path / "f.pcd")
    assert (c.n_dropped, c.n_far) == (0, 1) and c.points_xyz.tolist() == [[1, 2, 3], [4, 5, 6]]
    binary = head.replace("DATA ascii", "DATA binary").encode()
    (tmp_path / "g.pcd").write_bytes(binary + np.array([[1, 2, 3], [1e37, 0, 1], [np.nan, 0, 0]], "<f4").tobytes())
    c = read_pcd(tmp_path / "g.pcd")
    assert (c.n_dropped, c.n_far) == (1, 1) and c.points_xyz.tolist() == [[1, 2, 3]]
    (tmp_path / "b.pcd").write_text(head + "1 2 3\n")
    with pytest.raises(ReaderError, match=r"b.pcd: PCD says 3 points of 3 fields, data holds"):
        read_pcd(tmp_path / "b.pcd")
    # cut short inside a row, or a field that is not a number: the point is named (before: numpy's loadtxt text,
    # "the number of columns changed from 3 to 2 at row 2; use `usecols` to select a subset")
    (tmp_path / "c.pcd").write_text(head + "1 2 3\n4 5")
    with pytest.raises(ReaderError, match=r"c.pcd: PCD ascii point 2 of the 3 the header declares has 2 of 3 "
                                          r"fields \(the file is cut short\)$"):
        read_pcd(tmp_path / "c.pcd")
    (tmp_path / "d.pcd").write_text(head + "1 2 3\n4 5 x6\n7 8 9\n")
    with pytest.raises(ReaderError, match=r"d.pcd: PCD ascii point 2: 'x6' is not a number$"):
        read_pcd(tmp_path / "d.pcd")


def test_intrinsics_fields_are_plain_and_checked(tmp_path):
    from hw.camera_files import read_intrinsics_fields
    from hw.errors import ReaderError

    y = tmp_path / "k.yaml"
    y.write_text(
        "image_width: 640\nimage_height: 480\ncamera_matrix: {data: [500, 0, 320, 0, 500, 240, 0, 0, 1]}\n"
        "distortion_coefficients: {data: [0.1, 0, 0, 0]}\n"
    )
    f = read_intrinsics_fields(y, (800, 600))
    assert (f["width_px"], f["height_px"], f["model"]) == (800, 600, "pinhole")
    assert isinstance(f["K"], np.ndarray) and f["K"][0, 0] == 500.0
    y.write_text("image_width: 640\nimage_height: 480\ncamera_matrix: {data: [1, 2]}\ndistortion_coefficients: {data: []}\n")
    with pytest.raises(ReaderError, match=r"k.yaml: camera_matrix.data: expected 3x3 values"):
        read_intrinsics_fields(y)
    y.write_text("image_width: wide\nimage_height: 480\ncamera_matrix: {data: [1, 0, 0, 0, 1, 0, 0, 0, 1]}\n"
                 "distortion_coefficients: {data: []}\n")
    with pytest.raises(ReaderError, match=r"k.yaml: image_width: expected a whole number of pixels, got 'wide'"):
        read_intrinsics_fields(y)


def test_calibration_json_that_names_a_key_twice_is_refused(tmp_path):
    # before: json kept the last value silently (the camera became 640 px wide, the extrinsic another one)
    from hw.camera_files import read_extrinsic_json, read_intrinsics_json
    from hw.errors import ReaderError

    k = tmp_path / "cam-intrinsic.json"
    k.write_text('{"cam": {"param": {"img_dist_w": 1920, "img_dist_h": 1080, "img_dist_w": 640, '
                 '"cam_K": {"data": [[1000, 0, 960], [0, 1000, 540], [0, 0, 1]]}, "cam_dist": {"data": [[0, 0, 0, 0]]}}}}')
    with pytest.raises(ReaderError, match=r"cam-intrinsic.json: duplicate key 'img_dist_w' in one object$"):
        read_intrinsics_json(k)
    k.write_text(k.read_text().replace(', "img_dist_w": 640', ""))
    assert read_intrinsics_json(k).width_px == 1920
    e = tmp_path / "l-to-c-extrinsic.json"
    eye = "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]"
    e.write_text(f'{{"x": {{"param": {{"sensor_calib": {{"data": {eye}}}}}}}, "x": {{}}}}')
    with pytest.raises(ReaderError, match=r"l-to-c-extrinsic.json: duplicate key 'x' in one object$"):
        read_extrinsic_json(e)


def test_config_files_helpers(tmp_path):
    from pydantic import BaseModel, Field

    from eval.config_files import load_model_yaml, one_line, read_yaml_mapping
    from hw.errors import ConfigError

    class M(BaseModel):
        model_config = {"extra": "forbid"}
        a: float = Field(1.0, gt=0)

    assert load_model_yaml(M, None).a == 1.0
    p = tmp_path / "m.yaml"
    p.write_text("")
    assert read_yaml_mapping(p) == {}
    p.write_text("a: -1\nb: 2\n")
    with pytest.raises(ConfigError) as err:
        load_model_yaml(M, p)
    assert str(err.value) == f"{p}: invalid M: a: Input should be greater than 0; b: Extra inputs are not permitted"
    with pytest.raises(FileNotFoundError, match="config file not found"):
        read_yaml_mapping(tmp_path / "none.yaml")
    assert one_line("a\n  b\tc ") == "a b c"


def test_installed_command_prints_one_line_no_traceback(tmp_path):
    png = tmp_path / "t.csv"
    png.write_bytes(PNG_HEAD)
    r = subprocess.run(
        [sys.executable, "-m", "eval", "track-eval", str(png), "--out", str(tmp_path / "o")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 1
    assert r.stderr.strip() == f"saa: error: track file {png}: not a CSV text file (byte 0 is not UTF-8)"


def test_eval_traj_external_estimate_with_bad_poses(shared_data, tmp_path, monkeypatch, capsys):
    bag = shared_data / "ros_bags" / "husky_imu_gps.bag"
    nan = tmp_path / "nan.tum"
    nan.write_text("0.0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n0.2 1 0 0 0 0 0 1\n")
    # before: "trajectory 'estimate': non-finite positions", with no file named
    assert one_error(monkeypatch, capsys, "eval-traj", bag, "--out", tmp_path / "o", "--estimate", nan) == (
        f"saa: error: {nan}: trajectory 'estimate': non-finite positions"
    )
    zq = tmp_path / "zq.tum"
    zq.write_text("0.0 0 0 0 0 0 0 1\n0.1 1 0 0 0 0 0 0\n")
    # before: a RuntimeWarning, NaN orientations, then a misleading "no time overlap" error
    assert one_error(monkeypatch, capsys, "eval-traj", bag, "--out", tmp_path / "o", "--estimate", zq) == (
        f"saa: error: {zq}: pose #2 has a zero or non-finite quaternion"
    )


def test_eval_traj_estimate_that_is_no_file_and_no_topic_of_the_recording(shared_data, tmp_path, monkeypatch, capsys):
    kitti = shared_data / "kitti00"
    if not (kitti / "KITTI_00_gt_poses_evo.txt").is_file():
        pytest.skip("shared data: kitti00 not present")
    out = tmp_path / "o"
    # before: exit 0 and ATE 0.637 m: the KITTI reader ignores the topic, so its ground truth was the "estimate"
    line = one_error(monkeypatch, capsys, "eval-traj", kitti, "--out", out, "--estimate", "/no/such/topic")
    assert line.startswith(f"saa: error: {kitti}: estimate '/no/such/topic' is neither a TUM file nor a "
                           "pose/odometry topic of this recording (streams: ")
    assert "KITTI_00_gt_poses_evo.txt (truth)" in line
    folder = tmp_path / "folder"
    folder.mkdir()
    assert one_error(monkeypatch, capsys, "eval-traj", kitti, "--out", out, "--estimate", folder) == (
        f"saa: error: estimate {folder}: is a directory; expected a TUM file or a pose/odometry topic of {kitti}"
    )
    bag = shared_data / "ros_bags" / "husky_imu_gps.bag"
    if bag.is_file():  # a topic of the bag that holds no poses
        line = one_error(monkeypatch, capsys, "eval-traj", bag, "--out", out, "--estimate", "/imu/data")
        assert line.endswith("neither a TUM file nor a pose/odometry topic of this recording (streams: /imu/data (imu))")
    assert not out.exists()


def test_pcd_header_is_checked_against_itself(tmp_path):
    import warnings

    from hw.camera_files import read_pcd
    from hw.errors import ReaderError

    head = ("VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\n"
            "POINTS 3\n")
    rows = "1 2 3 4\n5 6 7 8\n9 10 11 12\n"
    # before: each of these was accepted (the WIDTH one only because it was never read)
    for old, new, msg in (
        ("TYPE F F F F", "TYPE F F F Q", r"PCD field intensity: TYPE Q SIZE 4 is not a PCD type"),
        ("COUNT 1 1 1 1", "COUNT 1 1 1", r"PCD COUNT has 3 entries for the 4 FIELDS \(x y z intensity\)$"),
        ("WIDTH 3", "WIDTH 3x", r"PCD WIDTH '3x' is not a whole number$"),
        ("WIDTH 3", "WIDTH 4", r"PCD WIDTH 4 x HEIGHT 1 is not its POINTS 3$"),
        ("POINTS 3", "POINTS 3x", r"PCD POINTS '3x' is not a whole number$"),  # before: a ValueError traceback
    ):
        (tmp_path / "h.pcd").write_text(head.replace(old, new) + "DATA ascii\n" + rows)
        with pytest.raises(ReaderError, match=r"h.pcd: " + msg):
            read_pcd(tmp_path / "h.pcd")
    # header only: before "data holds (0, 1)" after a numpy UserWarning line
    for kind in ("ascii", "binary"):
        (tmp_path / "e.pcd").write_text(head + f"DATA {kind}\n")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            with pytest.raises(ReaderError, match=r"e.pcd: PCD header declares 3 points, but there are no points "
                                                  r"after the header$"):
                read_pcd(tmp_path / "e.pcd")
    # ASCII rows under a DATA binary line: before, 3 garbage points read from the text's bytes
    (tmp_path / "l.pcd").write_text(head + "DATA binary\n" + rows * 2)
    with pytest.raises(ReaderError, match=r"l.pcd: PCD binary data is 54 bytes, but 3 points of 16 bytes are 48: "
                                          r"the data does not match the header"):
        read_pcd(tmp_path / "l.pcd")


def test_project_lidar_refuses_when_nothing_projects(tmp_path, monkeypatch, capsys):
    import json

    import cv2

    img = tmp_path / "i.png"
    cv2.imwrite(str(img), np.full((48, 64, 3), 128, np.uint8))
    intr = tmp_path / "k.json"
    K = [[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]]
    intr.write_text(json.dumps({"cam": {"param": {"img_dist_w": 64, "img_dist_h": 48, "cam_K": {"data": K},
                                                  "cam_dist": {"data": [[0.0, 0.0, 0.0, 0.0]]}}}}))
    ext = tmp_path / "e.json"
    ext.write_text(json.dumps({"x": {"param": {"sensor_calib": {"data": np.eye(4).tolist()}}}}))
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n"
    pcd = tmp_path / "c.pcd"
    out = tmp_path / "o"
    args = ["project-lidar", "--pcd", pcd, "--image", img, "--intrinsics", intr, "--extrinsic", ext, "--out", out]
    # before: "0 points (2 non-finite dropped) ... edge alignment nan", overlays written, exit 0
    pcd.write_text(head + "nan nan nan\nnan 0 1\n")
    assert one_error(monkeypatch, capsys, *args) == (
        f"saa: error: {pcd}: no finite point to project (2 non-finite point(s) dropped)"
    )
    pcd.write_text(head + "nan nan nan\n1e30 0 1\n")
    assert one_error(monkeypatch, capsys, *args) == (
        f"saa: error: {pcd}: no finite point to project (1 non-finite point(s) dropped, 1 beyond 10000 m dropped)"
    )
    pcd.write_text(head + "0 0 -5\n1 0 -5\n")  # both behind the camera
    assert one_error(monkeypatch, capsys, *args) == (
        f"saa: error: none of the 2 points of {pcd} projects into the 64x48 image with {intr} and {ext} "
        f"(spherical model: 0); check the extrinsic and the distortion"
    )
    assert not out.exists()
    pcd.write_text(head + "0 0 5\n0.5 0 5\n")  # in view: a run, its edge score n/a without a depth edge
    code, stdout, _ = run_saa(monkeypatch, capsys, *args)
    assert code == 0 and "pinhole: 2 in the 64x48 image" in stdout and "nan" not in stdout



def _show_error(monkeypatch, capsys, p, text: str) -> str:
    p.write_text(text)
    return one_error(monkeypatch, capsys, "config", "show", "--config", p)


def test_configs_refuse_non_finite_floats(tmp_path, monkeypatch, capsys):
    import math

    from pydantic import BaseModel, ValidationError

    import eval.config  # noqa: F401 - imports every section
    from hw.config_base import StrictConfig
    from saa_perception.tracking.config import TrackerConfig

    p = tmp_path / "c.yaml"
    # before: all three accepted and printed as .inf
    assert _show_error(monkeypatch, capsys, p, "rig:\n  lidar:\n    rpm: .inf\n") == (
        f"saa: error: {p}: invalid configuration: rig.lidar.rpm: must be finite, got inf"
    )
    assert _show_error(monkeypatch, capsys, p, "nav:\n  kiss:\n    voxel_size_m: .inf\n").endswith(
        "invalid configuration: nav.kiss.voxel_size_m: must be finite, got inf"
    )
    assert _show_error(monkeypatch, capsys, p, "tracker:\n  lag_s: .inf\n").endswith(
        "invalid configuration: tracker.lag_s: must be finite, got inf"
    )
    # before: "Input should be greater than 0" / "less than or equal to 1000"
    assert _show_error(monkeypatch, capsys, p, "tracker:\n  q_jerk: .nan\n").endswith(
        "invalid configuration: tracker.q_jerk: must be finite, got nan"
    )

    # every config model of the project derives from the one strict base
    def subclasses(c):
        for s in c.__subclasses__():
            yield s
            yield from subclasses(s)

    ours = ("hw", "saa_nav", "saa_perception", "saa_guidance", "eval")
    models = [m for m in subclasses(BaseModel) if m.__module__.split(".")[0] in ours]
    loose = sorted(m.__name__ for m in models if not issubclass(m, StrictConfig))
    assert loose == [], loose
    # the one field where inf means something (no metric cap on the gate) keeps it; NaN still fails
    assert TrackerConfig(max_innovation_m=math.inf).max_innovation_m == math.inf
    with pytest.raises(ValidationError):
        TrackerConfig(max_innovation_m=math.nan)


def test_configs_refuse_a_boolean_where_a_number_is_due(tmp_path, monkeypatch, capsys):
    # before: pydantic's lax mode took each as a number without a word (min_range_m: no -> 0.0 m, rate_hz: yes ->
    # 1 Hz, a lever arm of [true, 0, 0] -> 1 m)
    p = tmp_path / "c.yaml"
    for text, where, value in (
        ("rig:\n  lidar:\n    min_range_m: no\n", "rig.lidar: min_range_m", "false"),
        ("rig:\n  imu:\n    rate_hz: yes\n", "rig.imu: rate_hz", "true"),
        ("rig:\n  gnss_lever_arm_m: [true, 0, 0]\n", "rig: gnss_lever_arm_m[0]", "true"),
        ("rig:\n  lidar:\n    elevations_deg: [-1.0, false]\n", "rig.lidar: elevations_deg[1]", "false"),
        ("live:\n  pipeline:\n    max_nav_backlog: true\n", "live.pipeline: max_nav_backlog", "true"),
        ("live:\n  mavlink:\n    streams_hz: {ATTITUDE: true}\n", "live.mavlink: streams_hz.ATTITUDE", "true"),
    ):
        assert _show_error(monkeypatch, capsys, p, text) == (
            f"saa: error: {p}: invalid configuration: {where}: expected a number, got a boolean ({value})"
        )
    # a boolean where one is due, and numbers where numbers are, are read as before
    p.write_text("live:\n  record:\n    camera_jpeg: no\n  pipeline:\n    max_nav_backlog: 3\nrig:\n  imu:\n"
                 "    rate_hz: 100\n")
    code, out, err = run_saa(monkeypatch, capsys, "config", "show", "--config", p)
    assert code == 0 and "camera_jpeg: false" in out and "max_nav_backlog: 3" in out and "rate_hz: 100.0" in out


def test_a_nav_section_that_is_no_mapping_is_named_not_a_traceback(tmp_path, monkeypatch, capsys):
    # before: "nav: 5" and "nav: [1, 2]" ended in a TypeError traceback from dict(5) in the rig merge, "nav: abc" in
    # "(root): dictionary update sequence element #0 has length 1; 2 is required"; a bad nav.rig was reported as
    # "(root): ..." or "bogus: ..." without the section
    p = tmp_path / "c.yaml"
    for text in ("nav: 5\n", "nav: [1, 2]\n", "nav: abc\n", "nav: [[a, 1]]\n"):
        assert _show_error(monkeypatch, capsys, p, text) == (
            f"saa: error: {p}: invalid configuration: nav: Input should be a valid dictionary or instance of NavConfig"
        ), text
    assert _show_error(monkeypatch, capsys, p, "nav: {rig: 5}\n").endswith(
        "invalid configuration: nav.rig: Input should be a valid dictionary or instance of RigConfig")
    assert _show_error(monkeypatch, capsys, p, "nav: {rig: {bogus: 1}}\n").endswith(
        "invalid configuration: nav.rig.bogus: Extra inputs are not permitted")
    assert _show_error(monkeypatch, capsys, p, "nav: {rig: {body_from_lidar: {xyz_m: [0, 0, 0.5]}}}\n").endswith(
        "nav.rig differs from the top-level rig: give the rig once, at the top")


def test_config_yaml_refuses_duplicate_keys_and_names_a_directory(tmp_path, monkeypatch, capsys):
    from hw.config_base import load_yaml

    p = tmp_path / "c.yaml"
    # before: the last value silently won
    assert _show_error(monkeypatch, capsys, p, "rig:\n  gravity_mps2: 9.8\nrig:\n  gravity_mps2: 2\n") == (
        f"saa: error: {p}: not valid YAML at line 3, column 1: duplicate key 'rig' (first at line 1)"
    )
    assert _show_error(monkeypatch, capsys, p, "rig:\n  imu:\n    rate_hz: 200\n    rate_hz: 100\n") == (
        f"saa: error: {p}: not valid YAML at line 4, column 5: duplicate key 'rate_hz' (first at line 3)"
    )
    # the intrinsics YAML and saa localize's NavConfig go through the same loader
    from hw.camera_files import read_intrinsics_fields
    from hw.errors import ReaderError

    k = tmp_path / "k.yaml"
    k.write_text("image_width: 640\nimage_width: 320\n")
    with pytest.raises(ReaderError, match=r"k.yaml: not valid YAML: .*duplicate key 'image_width' \(first at line 1\)"):
        read_intrinsics_fields(k)
    # before: "config file not found"
    assert one_error(monkeypatch, capsys, "config", "show", "--config", tmp_path) == (
        f"saa: error: config file {tmp_path} is a directory, expected a YAML file"
    )
    # merge keys may still be overridden, as YAML allows
    assert load_yaml("a: &b {x: 1, y: 2}\nc:\n  <<: *b\n  x: 3\n")["c"] == {"x": 3, "y": 2}


def test_os_errors_and_ctrl_c_are_one_line(tmp_path, monkeypatch, capsys):
    import eval.cli

    afile = tmp_path / "afile"
    afile.write_text("")
    # before: FileExistsError tracebacks (saa-eval now checks its --out up front)
    assert one_error(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--workers", "1", "--out", afile) == (
        f"saa: error: --out {afile}: is a file, not a folder"
    )

    def mkdir_under_a_file(**kwargs):
        (afile / "x").mkdir(parents=True, exist_ok=True)  # what a command's output folder does

    monkeypatch.setattr(eval.cli, "app", mkdir_under_a_file)
    with pytest.raises(SystemExit) as exc:
        eval.cli.main()
    assert exc.value.code == 1
    assert capsys.readouterr().err == f"saa: error: {afile / 'x'}: {afile} is a file where a folder is needed\n"
    assert eval.cli._os_error_text(FileExistsError(17, "File exists", str(afile / "x" / "y"))) == (
        f"{afile / 'x' / 'y'}: {afile} is a file where a folder is needed"
    )
    assert eval.cli._os_error_text(OSError(28, "No space left on device", "/dev/full")) == (
        "/dev/full: No space left on device"
    )

    # Ctrl-C inside a command: typer hands back 130 (not standalone), main says so
    import typer

    tiny = typer.Typer()

    @tiny.command()
    def slow() -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(eval.cli, "app", tiny)
    monkeypatch.setattr(sys, "argv", ["saa"])
    with pytest.raises(SystemExit) as exc:
        eval.cli.main()
    assert exc.value.code == 130 and capsys.readouterr().err == "saa: interrupted\n"


@pytest.mark.parametrize(("argv", "line"), [
    (["track-eval"], "saa: error: Missing argument 'tracks'. (see 'saa track-eval --help')"),
    (["nosuch"], "saa: error: No such command 'nosuch'. (see 'saa --help')"),
    (["info", "--bogus", "x"], "saa: error: No such option: --bogus (see 'saa info --help')"),
    (["saa-eval", "--encounters", "abc"], "saa: error: Invalid value for '--encounters': Input should be a valid "
     "integer, unable to parse string as an integer (see 'saa saa-eval --help')"),
])
def test_usage_errors_are_one_line_with_exit_code_2(argv, line, monkeypatch, capsys):
    # before: typer's two usage lines and a boxed panel (a wrapped message split across its lines)
    import eval.cli

    monkeypatch.setattr(sys, "argv", ["saa", *argv])
    with pytest.raises(SystemExit) as exc:
        eval.cli.main()
    assert exc.value.code == 2
    assert capsys.readouterr().err == line + "\n"


def test_help_and_version_still_exit_0_and_bare_groups_print_their_help(monkeypatch, capsys):
    import eval.cli

    for argv, code, text in ((["--version"], 0, "saa 0.1.0"), (["info", "--help"], 0, "Usage"),
                             ([], 2, "Usage"), (["calib"], 2, "Usage")):
        monkeypatch.setattr(sys, "argv", ["saa", *argv])
        with pytest.raises(SystemExit) as exc:
            eval.cli.main()
        out = capsys.readouterr()
        assert exc.value.code == code and text in out.out and out.err == "", (argv, out)


def test_one_root_config_file_drives_config_show_and_saa_eval(tmp_path, monkeypatch, capsys):
    # before: saa-eval refused the file `saa config show` writes ("unknown section(s) ['live', 'nav', ...]"), and the
    # root config refused an encounters section
    code, root, err = run_saa(monkeypatch, capsys, "config", "show")
    assert code in (0, None), err
    cfg = tmp_path / "all.yaml"
    cfg.write_text(root + "encounters:\n  own_speed_mps: [1.0, 2.0]\n")
    code, out, err = run_saa(monkeypatch, capsys, "config", "show", "--config", cfg)
    assert code in (0, None) and out == root, err
    code, out, err = run_saa(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--workers", "1", "--examples", "0",
                             "--config", cfg, "--out", tmp_path / "run")
    assert code in (0, None), err
    assert "uses the guidance and encounters sections; live, nav, perception, rig, tracker checked, not used" in (
        " ".join(out.split()))
    assert (tmp_path / "run" / "metrics.json").is_file()
    cfg.write_text(root + "encounters:\n  own_speed_mps: [3.0, 1.0]\n")  # the section is checked by both
    assert one_error(monkeypatch, capsys, "config", "show", "--config", cfg).endswith(
        "invalid configuration: encounters: own_speed_mps: expected (low, high) with 0 < low <= high, m/s, got "
        "(3.0, 1.0)")


def test_saa_eval_encounters_section_that_is_no_mapping_is_one_line(tmp_path, monkeypatch, capsys):
    # before: a TypeError traceback from dict(5) / dict([1]), after the guidance section had been checked
    cfg = tmp_path / "c.yaml"
    for text in ("encounters: 5\n", "encounters: [1]\n", "guidance: {}\nencounters: abc\n"):
        cfg.write_text(text)
        assert one_error(monkeypatch, capsys, "saa-eval", "--encounters", "1", "--config", cfg, "--out",
                         tmp_path / "run") == (
            f"saa: error: {cfg}: encounters: Input should be a valid dictionary or instance of EncounterConfig"), text
    assert not (tmp_path / "run").exists()


def test_damaged_png_is_one_line_without_libpng_chatter(tmp_path, capfd):
    import cv2

    from hw.camera_files import read_image
    from hw.errors import ReaderError

    img = (np.arange(64 * 48 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), img)
    np.testing.assert_array_equal(read_image(good), img)
    data = good.read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) - 30])
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    (tmp_path / "flip.png").write_bytes(bytes(flipped))
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(ReaderError, match=r"cut.png: PNG cut short at byte \d+, inside its IDAT chunk"):
        read_image(tmp_path / "cut.png")
    with pytest.raises(ReaderError, match=r"flip.png: PNG chunk IDAT at byte \d+ fails its CRC \(the file is damaged\)"):
        read_image(tmp_path / "flip.png")
    with pytest.raises(ReaderError, match=r"empty.png: empty file \(0 bytes\), not an image"):
        read_image(tmp_path / "empty.png")
    assert "libpng" not in capfd.readouterr().err  # before: "libpng error: Read Error" from OpenCV first
