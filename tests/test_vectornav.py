"""VectorNav decoding: the real .vnbin files against their CSV exports field by field, the vn100_circle ASCII
sentences against their CSV, frame conventions at rest, streaming resynchronisation, checksums and bad input."""

from __future__ import annotations

import csv
import re
import struct

import numpy as np
import pytest
from conftest import data_file

from hw.errors import ConfigError, DecodeError, ReaderError
from hw.recording import open_recording
from hw.records import GnssFix, GnssStatus, ImuSample
from hw.vectornav import (
    VectorNavRecording,
    VnBinaryParser,
    ascii_checksum,
    binary_output_command,
    crc16,
    encode_binary_packet,
    looks_like_vn_ascii,
    packet_to_records,
    parse_ascii,
)

VNBIN = (
    "vectornav/VectorNav_FixedSize/vn310-imu",
    "vectornav/VectorNav_FixedSize/vn310-gnss",
    "vectornav/VectorNav_Static/vn310-imu",
)

# --------------------------------------------------------------------------------------------------------------
# CSV export column -> decoded field (INSTINCT's naming: GROUP::Field::Component [unit])

_GROUP = {"Time": "time", "IMU": "imu", "GNSS1": "gnss1", "GNSS2": "gnss2", "Att": "attitude", "INS": "ins"}
_AXIS = {"X": 0, "Y": 1, "Z": 2, "N": 0, "E": 1, "D": 2, "latitude": 0, "longitude": 1, "altitude": 2}
_UTC = {k: i for i, k in enumerate(("year", "month", "day", "hour", "min", "sec", "ms"))}
_DOP = {k: i for i, k in enumerate("gptvhne")}
_QUAT = {"x": 0, "y": 1, "z": 2, "w": 3}  # the CSV lists w first; the wire order is x, y, z, w
_YPR = {"Y": 0, "P": 1, "R": 2}
_TSTATUS = {"timeOk": 0, "dateOk": 1, "utcTimeValid": 2}
_INS = {"Mode": (0, 2), "GpsFix": (2, 1), "Error::IMU": (4, 1), "Error::MagPres": (5, 1), "Error::GNSS": (6, 1),
        "GpsHeadingIns": (8, 1), "GpsCompass": (9, 1)}  # fmt: skip


def _bits(v, bit, width=1):
    return (int(v) >> bit) & ((1 << width) - 1)


def column_value(col: str, pkt):
    """The decoded value a CSV column shows; KeyError for the exporter's own columns (Time [s], GpsCycle...)."""
    parts = re.sub(r"\s*\[.*\]$", "", col).split("::")
    if parts[0] not in _GROUP or len(parts) < 2:
        raise KeyError(col)
    g, f, rest = _GROUP[parts[0]], parts[1], parts[2:]
    if f in ("TimeUTC", "UTC"):
        return pkt[f"{g}.UTC"][_UTC[rest[0]]]
    if f == "TimeStatus":
        return _bits(pkt["time.TimeStatus"], _TSTATUS[rest[0]])
    if f == "TimeInfo":
        if rest[0] == "LeapSeconds":
            return pkt[f"{g}.LeapSeconds"]
        return _bits(pkt[f"{g}.TimeStatus"], _TSTATUS[rest[1]])
    if f == "InsStatus":
        return _bits(pkt["ins.InsStatus"], *_INS["::".join(rest)])
    v = pkt[f"{g}.{f}"]
    if not rest:
        return v
    table = {"Quaternion": _QUAT, "YawPitchRoll": _YPR, "YprU": _YPR, "DOP": _DOP}.get(f, _AXIS)
    return v[table[rest[0]]]


def _csv_rows(path):
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    # The FixedSize imu export ends with a row cut short (5 of 53 columns): not a sample.
    return [r for r in rows if None not in r.values() and None not in r]


@pytest.mark.parametrize("rel", VNBIN)
def test_vnbin_matches_csv_export_field_by_field(shared_data, rel):
    raw = data_file(shared_data, rel + ".vnbin").read_bytes()
    parser = VnBinaryParser()
    packets = parser.feed(raw)
    assert (parser.crc_errors, parser.resyncs, parser.bytes_skipped, parser.pending_bytes) == (0, 0, 0, 0)
    rows = _csv_rows(data_file(shared_data, rel + ".csv"))
    assert (
        len(packets)
        == len(rows)
        == {"FixedSize/vn310-imu": 18, "FixedSize/vn310-gnss": 12}.get(rel.split("VectorNav_")[1], 690)
    )
    by_t = {int(p["time.TimeStartup"]): p for p in packets}
    n_cmp = 0
    for row in rows:
        pkt = by_t[int(row["Time::TimeStartup [ns]"])]
        for col, txt in row.items():
            try:
                got = column_value(col, pkt)
            except KeyError:
                continue
            assert txt != "", col
            want = float(txt)
            if isinstance(got, (int, np.integer)):
                assert int(got) == int(want), col
            else:
                # The export prints float32 fields with 8 significant digits, float64 ones with 17.
                assert float(got) == pytest.approx(want, rel=1e-7, abs=1e-30), col
            n_cmp += 1
        # The exporter's own columns: GPS week split into 1024-week cycles, time of week in seconds.
        if row["GpsCycle"] and pkt["time.GpsWeek"]:  # the exporter also fills them before the sensor has GPS time
            assert int(row["GpsCycle"]) * 1024 + int(row["GpsWeek"]) == pkt["time.GpsWeek"]
            assert float(row["GpsTow [s]"]) == pytest.approx(pkt["time.GpsTow"] / 1e9, abs=2e-6)
    assert n_cmp >= 48 * len(rows)


def test_vnbin_recordings_yield_records(shared_data):
    imu = open_recording(data_file(shared_data, "vectornav/VectorNav_Static/vn310-imu.vnbin"))
    assert [(s.name, s.kind, s.count) for s in imu.streams()] == [("imu", "imu", 690)]
    samples = list(imu)
    assert len(samples) == 690 and all(isinstance(s, ImuSample) for s in samples)
    t = np.array([s.t_ns for s in samples])
    assert np.all(np.abs(np.diff(t) - 50_000_000) <= 5_000)  # 20 Hz on the TimeStartup clock, us jitter
    assert imu.skipped.summary() == "nothing skipped"

    gnss = open_recording(data_file(shared_data, "vectornav/VectorNav_FixedSize/vn310-gnss.vnbin"))
    assert [(s.name, s.count) for s in gnss.streams()] == [("gnss1", 12), ("gnss2", 12)]
    fixes = list(gnss)
    assert len(fixes) == 24 and all(isinstance(f, GnssFix) for f in fixes)
    f0 = fixes[0]
    assert f0.frame_id == "gnss1" and f0.status == GnssStatus.SBAS_FIX  # Fix = 4
    assert (f0.lat_deg, f0.lon_deg, f0.alt_m) == (48.739926652999998, 8.9212790529999992, 576.90600000000006)
    # PosU is (N, E, D) 1-sigma; the record covariance is ENU.
    np.testing.assert_allclose(np.diag(f0.position_covariance_m2), np.array([2.3637588, 3.2110248, 6.0670466]) ** 2,
                               rtol=1e-6)  # fmt: skip
    only_gnss = VectorNavRecording(gnss.path, kinds=["imu"])
    assert only_gnss.streams() == [] and list(only_gnss) == []


def test_static_imu_in_body_flu_and_orientation_consistent(shared_data):
    """At rest: specific force +g along body z up (FLU), tiny rates; the orientation from the quaternion rotates
    world up into the measured specific-force direction, and agrees with the yaw/pitch/roll of the same packets."""
    packets = VnBinaryParser().feed(data_file(shared_data, "vectornav/VectorNav_Static/vn310-imu.vnbin").read_bytes())
    recs = [packet_to_records(p)[0][1] for p in packets]
    acc = np.array([r.accel_mps2 for r in recs])
    gyr = np.array([r.gyro_radps for r in recs])
    assert 9.70 < np.linalg.norm(acc.mean(axis=0)) < 9.90
    assert acc[:, 2].mean() > 9.6  # z up
    assert np.abs(gyr).max() < 0.01
    # Same packets, orientation from the yaw/pitch/roll field instead of the quaternion.
    for p, r in zip(packets[::50], recs[::50], strict=True):
        f = dict(p.fields)
        del f["attitude.Quaternion"]
        from hw.vectornav import VnPacket

        q_ypr = packet_to_records(VnPacket(f, p.groups, p.masks))[0][1].q_wxyz_world_imu
        assert min(np.abs(q_ypr - r.q_wxyz_world_imu).max(), np.abs(q_ypr + r.q_wxyz_world_imu).max()) < 1e-5
        w, x, y, z = r.q_wxyz_world_imu
        R = np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ])  # fmt: skip
        up_in_body = R.T @ [0.0, 0.0, 1.0]
        a = r.accel_mps2 / np.linalg.norm(r.accel_mps2)
        assert np.degrees(np.arccos(np.clip(up_in_body @ a, -1, 1))) < 0.5
        # Heading: VN yaw -61.86 deg (clockwise from north) is +151.86 deg from east, counter-clockwise in ENU.
        fwd = R @ [1.0, 0.0, 0.0]
        yaw_enu = np.degrees(np.arctan2(fwd[1], fwd[0]))
        assert abs(((90.0 - p["attitude.YawPitchRoll"][0]) - yaw_enu + 180) % 360 - 180) < 0.5


def test_vn100_circle_ymr_sentences_parse_to_the_csv_columns(shared_data):
    path = data_file(shared_data, "vectornav/vn100_circle/circle_data_0_imu.csv")
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2530
    for row in rows:
        m = parse_ascii(row["raw_vnymr"])
        assert m.kind == "VNYMR"
        np.testing.assert_array_equal(m.vec("Gyro"), [float(row[k]) for k in ("gyro_x", "gyro_y", "gyro_z")])
        np.testing.assert_array_equal(m.vec("Accel"), [float(row[k]) for k in ("acc_x", "acc_y", "acc_z")])
        # The CSV converted the magnetometer from Gauss to tesla.
        np.testing.assert_allclose(m.vec("Mag") * 1e-4, [float(row[k]) for k in ("mag_x", "mag_y", "mag_z")],
                                   rtol=1e-12)  # fmt: skip
    assert looks_like_vn_ascii(path)
    rec = open_recording(path)
    samples = list(rec)
    assert len(samples) == 2530 and rec.skipped.summary() == "nothing skipped"
    t = np.array([s.t_ns for s in samples])
    assert t[0] == 1763590172750467500  # the host stamp at the start of the row
    assert abs(np.median(np.diff(t)) / 1e9 - 1 / 40) < 1e-3
    acc = np.array([s.accel_mps2 for s in samples])
    assert 9.5 < acc[:, 2].mean() < 10.1  # a car on a level road: +g up in FLU


# --------------------------------------------------------------------------------------------------------------
# checksums, commands and the encoder


def test_crc16_is_vectornavs():
    assert crc16(b"123456789") == 0x31C3  # CRC-16/XMODEM check value: polynomial 0x1021, initial 0
    pkt = encode_binary_packet({"time.TimeStartup": 123})
    assert crc16(pkt[1:]) == 0
    # The manual's example sentence: $VNRRG,01*72 (XOR) and the same body's CRC form.
    assert ascii_checksum("VNRRG,01") == 0x72


def test_binary_output_command():
    cmd = binary_output_command(
        {"time": ["TimeStartup"], "imu": ["Accel", "AngularRate"], "attitude": ["Quaternion"]}, rate_hz=200.0
    )
    assert (
        cmd
        == b"$VNWRG,75,1,4,16,0001,0600,0004*"
        + f"{ascii_checksum('VNWRG,75,1,4,16,0001,0600,0004'):02X}".encode()
        + b"\r\n"
    )
    with pytest.raises(ConfigError, match="300.0 Hz does not divide the 800.0 Hz IMU rate"):
        binary_output_command({"imu": ["Accel"]}, rate_hz=300.0)
    with pytest.raises(ConfigError, match=r"unknown field imu.Acel; known: ImuStatus"):
        binary_output_command({"imu": ["Acel"]})
    with pytest.raises(ConfigError, match="unknown group 'gps'"):
        binary_output_command({"gps": ["Fix"]})


def test_encode_parse_round_trip():
    fields = {
        "time.TimeStartup": 1_000_000_000,
        "time.GpsWeek": 2233,
        "time.UTC": np.array([24, 7, 6, 7, 43, 34, 654]),
        "imu.Accel": np.array([0.1, -0.2, -9.81]),
        "imu.AngularRate": np.array([0.01, 0.02, -0.03]),
        "imu.DeltaTime": 0.005,
        "imu.DeltaTheta": np.array([0.1, 0.2, 0.3]),
        "attitude.Quaternion": np.array([0.0, 0.0, 0.0, 1.0]),
        "gnss1.Fix": 3,
        "gnss1.PosLla": np.array([48.1234567890123, 9.1, 300.5]),
        "gnss1.PosU": np.array([1.0, 2.0, 3.0]),
        "ins.InsStatus": 0x205,
    }
    pkt = encode_binary_packet(fields)
    (out,) = VnBinaryParser().feed(pkt)
    assert set(out.fields) == set(fields)
    for k, v in fields.items():
        np.testing.assert_allclose(out[k], v, rtol=1e-7)
    assert out["gnss1.PosLla"][0] == 48.1234567890123  # float64 on the wire
    assert out.unit("imu.AngularRate") == "rad/s" and out.unit("time.TimeStartup") == "ns"
    recs = dict(packet_to_records(out))
    assert recs["imu"].accel_mps2.tolist() == pytest.approx([0.1, 0.2, 9.81])  # FRD -> FLU
    assert recs["imu"].gyro_radps.tolist() == pytest.approx([0.01, -0.02, 0.03])
    # Identity attitude (body FRD aligned with NED) is, in ENU/FLU, a 90 deg yaw: facing north.
    np.testing.assert_allclose(recs["imu"].q_wxyz_world_imu, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(np.diag(recs["gnss1"].position_covariance_m2), [4.0, 1.0, 9.0])
    with pytest.raises(ConfigError, match=r"imu.DeltaTheta also needs imu.DeltaTime"):
        encode_binary_packet({"imu.DeltaTheta": [1, 2, 3]})
    with pytest.raises(ConfigError, match=r"unknown field 'imu.Nope'"):
        encode_binary_packet({"imu.Nope": 1})


# --------------------------------------------------------------------------------------------------------------
# streaming: resync, partial frames, damage


def _imu_packet(t: int) -> bytes:
    return encode_binary_packet(
        {"time.TimeStartup": t, "imu.Accel": [0.0, 0.0, -9.8], "imu.AngularRate": [0.0, 0.0, 0.1]}
    )


def test_parser_resynchronises_and_counts():
    a, b, c = _imu_packet(1), _imu_packet(2), _imu_packet(3)
    bad = bytearray(b)
    bad[10] ^= 0xFF  # a flipped payload byte: CRC fails
    stream = b"\x01\x02garbage$VNYMR" + a + bytes(bad) + c + a[:7]
    p = VnBinaryParser()
    got = p.feed(stream)
    assert [q["time.TimeStartup"] for q in got] == [1, 3]
    assert p.crc_errors == 1
    assert p.pending_bytes == 7  # the start of a next frame, waiting for its end
    assert p.errors[0] == f"bad CRC at byte {15 + len(a)}"
    assert p.bytes_skipped >= 14
    got2 = p.feed(a[7:])
    assert [q["time.TimeStartup"] for q in got2] == [1]
    # Byte-by-byte feeding finds the same packets.
    q = VnBinaryParser()
    one = [pk for i in range(len(stream)) for pk in q.feed(stream[i : i + 1])]
    assert [x["time.TimeStartup"] for x in one] == [1, 3]
    assert (q.crc_errors, q.bytes_skipped) == (p.crc_errors, p.bytes_skipped)


def test_parser_drops_frames_with_non_finite_values():
    pkt = bytearray(_imu_packet(5))
    # Put a NaN into accel x (payload starts after sync, groups, 2 masks) and fix the CRC so that only the value
    # is wrong.
    start = 1 + 1 + 4 + 8
    pkt[start : start + 4] = struct.pack("<f", float("nan"))
    pkt[-2:] = struct.pack(">H", crc16(bytes(pkt[1:-2])))
    p = VnBinaryParser()
    assert p.feed(bytes(pkt)) == []
    assert p.bad_values == 1 and p.errors == ["vectornav packet at byte 0: non-finite value in imu.Accel"]


def test_truncated_and_corrupt_vnbin_files(tmp_path):
    data = b"".join(_imu_packet(i * 5_000_000) for i in range(1, 11))
    n = len(_imu_packet(0))
    cut = tmp_path / "cut.vnbin"
    cut.write_bytes(data[: 9 * n + 10])
    rec = VectorNavRecording(cut)
    assert len(list(rec)) == 9
    assert rec.skipped.summary() == f"cut.vnbin: 1 truncated frame at the end (byte {9 * n})"
    flipped = bytearray(data)
    flipped[3 * n + 12] ^= 0x55
    (tmp_path / "flip.vnbin").write_bytes(bytes(flipped))
    rec = VectorNavRecording(tmp_path / "flip.vnbin")
    assert len(list(rec)) == 9
    assert rec.skipped[("flip.vnbin", "frames with a bad CRC")] == 1
    assert rec.skipped[("flip.vnbin", "bytes skipped resynchronising")] == n
    junk = tmp_path / "junk.vnbin"
    junk.write_bytes(b"\x00\x01" * 100)
    with pytest.raises(ReaderError, match=r"junk.vnbin: no valid VectorNav binary packet \(0xFA sync"):
        list(VectorNavRecording(junk))


def test_vnbin_skips_are_counted_as_the_file_is_read_not_at_its_end(tmp_path):
    # before: CRC errors, resynchronisation and non-finite frames were added to ``skipped`` only after the last
    # packet, so a reader left early (saa replay --duration 2 of a damaged file) said "skipped: nothing skipped"
    import itertools

    n = len(_imu_packet(0))
    data = bytearray(b"".join(_imu_packet(i * 5_000_000) for i in range(1, 2001)))  # 10 s at 200 Hz
    data[2 * n + 12] ^= 0x55
    (tmp_path / "f.vnbin").write_bytes(bytes(data))
    with VectorNavRecording(tmp_path / "f.vnbin") as rec:
        first = list(itertools.islice(iter(rec), 20))
        assert len(first) == 20
        assert rec.skipped == {("f.vnbin", "frames with a bad CRC"): 1, ("f.vnbin", "bytes skipped resynchronising"): n}
    with VectorNavRecording(tmp_path / "f.vnbin") as rec:  # read whole: counted once
        assert len(list(rec)) == 1999
        assert rec.skipped == {("f.vnbin", "frames with a bad CRC"): 1, ("f.vnbin", "bytes skipped resynchronising"): n}


# --------------------------------------------------------------------------------------------------------------
# ASCII


def _sentence(body: str, crc: bool = False) -> str:
    if crc:
        return f"${body}*{crc16(body.encode()):04X}"
    return f"${body}*{ascii_checksum(body):02X}"


YMR = "VNYMR,+066.172,+003.948,+002.132,+00.2653,-00.0791,+00.3577,+00.558,+00.250,-10.355,+00.037773,+00.029186,-00.272747"


def test_ascii_sentences_and_both_checksums():
    for crc in (False, True):
        m = parse_ascii(_sentence(YMR, crc) + "\r\n")
        assert m.kind == "VNYMR" and m.values["Yaw"] == 66.172 and m.values["GyroZ"] == -0.272747
    imu = parse_ascii(_sentence("VNIMU,+0.1,+0.2,+0.3,+00.558,+00.250,-09.800,+0.001,+0.002,+0.003,+25.5,+101.3"))
    assert imu.values["Temp"] == 25.5 and imu.vec("Accel")[2] == -9.8
    ins = parse_ascii(_sentence("VNINS,200632.654,2165,0205,-072.44,+060.26,+005.63,+48.73992665,+008.92127905,"
                                "+00576.906,+001.636,-003.615,-001.285,03.6,02.4,00.2"))  # fmt: skip
    assert ins.values["InsStatus"] == 0x205 and ins.values["Latitude"] == 48.73992665
    qmr = parse_ascii(_sentence("VNQMR,0.0,0.0,0.0,1.0,0.1,0.2,0.3,0.0,0.0,-9.8,0.0,0.0,0.0"))
    assert qmr.values["Qw"] == 1.0


def test_ascii_errors_say_what_is_wrong():
    good = _sentence(YMR)
    with pytest.raises(DecodeError, match=r"^bad checksum \*6F \(computed 6E\) in '\$VNYMR,\+066.172"):
        parse_ascii(good[:-2] + "6F")
    with pytest.raises(DecodeError, match=r"^bad CRC \*0000 \(computed [0-9A-F]{4}\)"):
        parse_ascii(good[:-3] + "*0000")
    with pytest.raises(DecodeError, match=r"^\$VNYMR: 11 fields, expected 12"):
        parse_ascii(_sentence(YMR.rsplit(",", 1)[0]))
    with pytest.raises(DecodeError, match=r"^\$VNYMR: field Roll is not a number: 'abc'"):
        parse_ascii(_sentence(YMR.replace("+002.132", "abc")))
    with pytest.raises(DecodeError, match=r"^\$VNYMR: field Yaw is not finite: 'nan'"):
        parse_ascii(_sentence(YMR.replace("+066.172", "nan")))
    with pytest.raises(DecodeError, match=r"^unsupported VectorNav sentence \$VNGPS"):
        parse_ascii(_sentence("VNGPS,1,2"))
    with pytest.raises(DecodeError, match=r"^not a VectorNav sentence"):
        parse_ascii("VNYMR,1,2")


def test_ascii_files_skip_and_count_bad_lines(tmp_path):
    good = _sentence(YMR)
    lines = [f"{1700000000 + i * 0.025:.4f} {good}" for i in range(5)]
    lines[2] = lines[2][:-2] + "00"  # bad checksum
    lines.insert(3, "some log chatter")
    path = tmp_path / "vn.log"
    path.write_text("\n".join(lines) + "\n")
    rec = open_recording(path)
    samples = list(rec)
    assert len(samples) == 4
    assert [s.t_ns for s in samples][:2] == [1_700_000_000_000_000_000, 1_700_000_000_025_000_000]
    assert rec.skipped.summary() == "vn.log: 1 sentences with bad checksums or fields"
    assert rec.errors[0] == f"{path}: line 3: bad checksum *00 (computed 6E) in {good[:60]!r}"

    bare = tmp_path / "bare.txt"
    bare.write_text(f"{good}\r\n{good}\r\n")
    with pytest.raises(ReaderError, match=r"bare.txt: no \$VN sentence has a host timestamp at the start of its "
                       r"line .*the first, line 1, a \$VNYMR.*ascii_rate_hz"):
        list(open_recording(bare))
    timed = list(VectorNavRecording(bare, ascii_rate_hz=40.0))
    assert [s.t_ns for s in timed] == [0, 25_000_000]

    (tmp_path / "empty.csv").write_bytes(b"")
    with pytest.raises(ReaderError, match=r"empty.csv: empty file \(0 bytes\), no VectorNav ASCII sentences"):
        open_recording(tmp_path / "empty.csv")

    # one line whose stamp is damaged (NaN, cut) costs that sentence only, counted
    lines = [f"{1700000000 + i * 0.025:.4f},{good}" for i in range(6)]
    lines[2] = f"nan,{good}"
    lines[4] = f"1700000000.x,{good}"
    one = tmp_path / "one.csv"
    one.write_text("t,raw\n" + "\n".join(lines) + "\n")
    rec = open_recording(one)
    assert len(list(rec)) == 4
    assert rec.skipped.summary() == "one.csv: 2 sentences without a line timestamp"


def test_leading_host_stamps_in_any_unit():
    from hw.vectornav import _line_time_ns

    t = 1_700_000_000_123_456_789
    assert _line_time_ns("1700000000.123456789 ") == t
    assert _line_time_ns(f"{t}\t") == t
    assert _line_time_ns(f"{t // 1000},") == t // 1000 * 1000
    assert _line_time_ns(f"{t // 1_000_000};") == t // 1_000_000 * 1_000_000
    assert _line_time_ns("1700000000 ") == 1_700_000_000_000_000_000
    assert _line_time_ns("12,") is None and _line_time_ns("$VNYMR") is None


def test_values_beyond_the_sensors_range_are_counted_not_used(tmp_path):
    """A checksum that passes does not make +999 deg of yaw or 1e7 m/s^2 a measurement."""
    good = _sentence(YMR)
    bad_yaw = _sentence(YMR.replace("+066.172", "+999.999"))
    bad_acc = _sentence(YMR.replace("+00.558", "+9999999"))
    bad_gyro = _sentence(YMR.replace("+00.037773", "+99.0"))
    lines = [f"{1700000000 + i * 0.025:.4f},{s}" for i, s in enumerate([good, bad_yaw, good, bad_acc, bad_gyro, good])]
    path = tmp_path / "vn.csv"
    path.write_text("t,raw\n" + "\n".join(lines) + "\n")
    rec = open_recording(path)
    assert len(list(rec)) == 3
    assert rec.skipped.summary() == "vn.csv: 3 sentences with invalid values"
    assert "yaw/pitch/roll (999.999, 3.948, 2.132) deg out of range" in rec.errors[0]
    assert "acceleration 1e+07 m/s^2 beyond the sensor's range" in rec.errors[1]
    assert "angular rate 99 rad/s beyond the sensor's range" in rec.errors[2]


def test_a_stream_name_a_reader_does_not_have_is_an_error_not_ignored(tmp_path):
    # before: readers that select by kind (VectorNav, pcap, KITTI) ignored topics and yielded everything
    from hw.recording import StreamSelectionError

    path = tmp_path / "vn.csv"
    path.write_text("t,raw\n" + "\n".join(f"{1700000000 + i * 0.025:.4f},{_sentence(YMR)}" for i in range(3)) + "\n")
    with pytest.raises(StreamSelectionError, match=r"vn.csv: stream\(s\) /odom not in this recording \(streams: imu\)"):
        open_recording(path, topics=["/odom"])
    assert len(list(open_recording(path, topics=["imu"]))) == 3
