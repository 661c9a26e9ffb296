"""Property tests: random and mutated bytes never crash the Velodyne and VectorNav decoders (only DecodeError /
ReaderError, or skip-and-count) and never yield non-finite values."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hw.errors import DecodeError, ReaderError
from hw.recording import SkipCounter
from hw.records import GnssFix, ImuSample, LidarScan
from hw.vectornav import (
    VectorNavRecording,
    VnBinaryParser,
    ascii_checksum,
    crc16,
    encode_binary_packet,
    packet_to_records,
    parse_ascii,
)
from hw.velodyne import (
    PcapRecording,
    ScanAssembler,
    VelodyneDecoder,
    decode_position_packet,
    encode_vlp16_packets,
)

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _valid_packets() -> list[tuple[int, bytes]]:
    n_seq = 200
    k, laser = np.meshgrid(np.arange(n_seq), np.arange(16), indexing="ij")
    k, laser = k.ravel(), laser.ravel()
    t_off = k * 55_296 + laser * 2_304
    az = np.radians(np.mod(3.6e-6 * t_off, 360.0))
    el = np.radians(np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15.0]))[laser]
    r = 10.0 + 5 * np.sin(5 * az)
    xyz = np.stack((r * np.cos(el) * np.cos(az), -r * np.cos(el) * np.sin(az), r * np.sin(el)), axis=1)
    ring = np.where(laser % 2 == 0, laser // 2, laser // 2 + 8)
    scan = LidarScan(7 * 3_600_000_000_000 + 10**9, xyz, t_off, np.full(k.size, 9.0, np.float32), ring)
    return encode_vlp16_packets(scan, drop_collisions=True)


VALID = _valid_packets()


def _assert_finite_points(pts) -> None:
    assert np.all(np.isfinite(pts.xyz)) and np.all(np.isfinite(pts.azimuth_deg))
    assert np.all(np.isfinite(pts.intensity))
    assert np.all(np.linalg.norm(pts.xyz, axis=1) < 132.0)
    assert np.all((pts.azimuth_deg >= 0) & (pts.azimuth_deg < 360))


@FUZZ
@given(st.lists(st.binary(min_size=0, max_size=1300), min_size=1, max_size=4))
def test_velodyne_random_bytes(chunks):
    dec = VelodyneDecoder("VLP16")
    pts = dec.decode(chunks, [0] * len(chunks))
    _assert_finite_points(pts)
    try:
        VelodyneDecoder("HDL32E").decode(chunks, strict=True)
    except DecodeError:
        pass


@FUZZ
@given(
    st.integers(0, len(VALID) - 1),
    st.lists(st.tuples(st.integers(0, 1205), st.integers(0, 255)), min_size=1, max_size=30),
    st.sampled_from(["VLP16", "HDL32E", "PUCK_HIRES"]),
)
def test_velodyne_mutated_packets(i, edits, model):
    pkt = bytearray(VALID[i][1])
    for pos, val in edits:
        pkt[pos] = val
    dec = VelodyneDecoder(model)
    pts = dec.decode([bytes(pkt), VALID[(i + 1) % len(VALID)][1]], [VALID[i][0], VALID[(i + 1) % len(VALID)][0]])
    _assert_finite_points(pts)
    assert pts.n_points <= 2 * 384


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 1205), st.integers(0, 255)), max_size=40), st.integers(1, 40))
def test_scan_assembler_survives_mutated_streams(edits, batch):
    """Corrupt azimuths, timestamps and distances in a packet stream: every emitted scan is a valid LidarScan."""
    pkts = [bytearray(p) for _, p in VALID]
    for n, (pos, val) in enumerate(edits):
        pkts[(n * 7) % len(pkts)][pos] = val
    asm = ScanAssembler(VelodyneDecoder("VLP16"))
    scans = []
    for s in range(0, len(pkts), batch):
        scans += asm.add_many([bytes(p) for p in pkts[s : s + batch]], [t for t, _ in VALID[s : s + batch]])
    scans += asm.flush()
    for sc in scans:
        assert isinstance(sc, LidarScan) and sc.n_points > 0  # construction checked finiteness and ordering


@FUZZ
@given(st.binary(min_size=0, max_size=600))
def test_position_packet_random(data):
    if len(data) >= 206 and data[:1] == b"\x01":  # also try well-formed NMEA with random content
        body = "GPRMC," + data[206:260].decode("latin-1")
        nmea = f"${body}*{ascii_checksum(body.encode('ascii', 'replace').decode()):02X}".encode("ascii", "replace")
        data = (data[:206] + nmea + bytes(512))[:512]
    try:
        p = decode_position_packet(data)
    except DecodeError:
        return
    for v in (p.lat_deg, p.lon_deg, p.utc_time_of_day_s, p.speed_mps, p.course_deg):
        assert v is None or np.isfinite(v)


@FUZZ
@given(st.binary(max_size=3000), st.integers(0, 3))
def test_pcap_random_and_mutated_files(tmp_path_factory, noise, mode):
    from test_velodyne import write_pcap

    path = tmp_path_factory.mktemp("fz") / "f.pcap"
    if mode == 0:
        path.write_bytes(noise)
    else:
        write_pcap(path, VALID[:6])
        data = bytearray(path.read_bytes())
        for j, b in enumerate(noise[:50]):
            data[(j * 997 + b * 13) % len(data)] = b
        if mode == 3:
            data = data[: len(data) - len(noise) % 1200]
        path.write_bytes(bytes(data))
    try:
        rec = PcapRecording(path, model="VLP16")
        scans = list(rec)
    except ReaderError:
        return
    for sc in scans:
        assert np.all(np.isfinite(sc.points_xyz))


# --------------------------------------------------------------------------------------------------------------
# VectorNav


def _vn_valid() -> bytes:
    out = b""
    for i in range(5):
        out += encode_binary_packet({
            "time.TimeStartup": 1_000_000 * (i + 1),
            "imu.Accel": [0.1, 0.2, -9.8],
            "imu.AngularRate": [0.0, 0.01, 0.02],
            "attitude.Quaternion": [0.0, 0.0, 0.0, 1.0],
            "gnss1.Fix": 3,
            "gnss1.PosLla": [48.0, 9.0, 300.0],
            "gnss1.PosU": [1.0, 1.0, 2.0],
        })  # fmt: skip
    return out


VN = _vn_valid()


def _check_vn_packets(pkts) -> None:
    for p in pkts:
        for k, v in p.fields.items():
            assert np.all(np.isfinite(np.asarray(v, dtype=np.float64))), k
        try:
            recs = packet_to_records(p, skipped=SkipCounter())
        except (DecodeError, ValueError):
            continue
        for _, r in recs:
            if isinstance(r, ImuSample):
                assert np.all(np.isfinite(r.accel_mps2)) and np.all(np.isfinite(r.gyro_radps))
            else:
                assert isinstance(r, GnssFix)


@FUZZ
@given(st.binary(max_size=2000))
def test_vn_parser_random_bytes(data):
    p = VnBinaryParser()
    _check_vn_packets(p.feed(data))
    assert p.bytes_skipped + p.pending_bytes <= len(data)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, len(VN) - 1), st.integers(0, 255)), min_size=1, max_size=20),
       st.booleans(), st.integers(1, 64))  # fmt: skip
def test_vn_parser_mutated_stream(edits, fix_crc, step):
    """Mutated frames, optionally with their CRC recomputed (so that the damage reaches the field decoding), fed
    in pieces: no exception, finite values, and at least the untouched packets come out."""
    data = bytearray(VN)
    n = len(VN) // 5
    touched = set()
    for pos, val in edits:
        data[pos] = val
        touched.add(pos // n)
    if fix_crc:
        for k in touched:
            frame = data[k * n : (k + 1) * n]
            if frame[0] == 0xFA:
                data[(k + 1) * n - 2 : (k + 1) * n] = struct.pack(">H", crc16(bytes(frame[1:-2])))
    p = VnBinaryParser()
    pkts = [q for s in range(0, len(data), step) for q in p.feed(bytes(data[s : s + step]))]
    _check_vn_packets(pkts)
    assert len(pkts) >= 5 - len(touched) - 1  # a corrupted length can swallow at most the next frame's sync


@FUZZ
@given(st.binary(max_size=1500), st.booleans())
def test_vn_recording_never_crashes(tmp_path_factory, data, ascii_file):
    d = tmp_path_factory.mktemp("vn")
    if ascii_file:
        path = d / "f.txt"
        path.write_bytes(b"1700000000.0 $VNYMR," + data + b"*00\n" + data)
    else:
        path = d / "f.vnbin"
        path.write_bytes(VN[:50] + data + VN[50:])
    try:
        rec = VectorNavRecording(path)
        recs = list(rec)
    except ReaderError:
        return
    for r in recs:
        assert isinstance(r, ImuSample | GnssFix)


@FUZZ
@given(st.text(max_size=200), st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), max_size=14),
       st.sampled_from(["VNYMR", "VNIMU", "VNINS", "VNQMR", "VNXXX"]))  # fmt: skip
def test_ascii_random(text, numbers, kind):
    for sentence in (text, "$" + text, f"{kind}," + ",".join(repr(x) for x in numbers)):
        if sentence.startswith(kind):
            body = sentence
            sentence = f"${body}*{ascii_checksum(body):02X}"
        try:
            m = parse_ascii(sentence)
        except DecodeError:
            continue
        assert all(np.isfinite(v) for v in m.values.values())


@pytest.mark.parametrize("step", [1, 7, 10_000])
def test_vn_damaged_length_does_not_hold_later_packets_hostage(step):
    """Found by the fuzzer: one damaged mask byte made the first header claim more bytes than the stream had, and the
    parser waited for them, so none of the four good packets after it came out."""
    data = bytearray(VN)
    data[7] = 96
    p = VnBinaryParser()
    pkts = [q for s in range(0, len(data), step) for q in p.feed(bytes(data[s : s + step]))]
    assert len(pkts) == 4
    assert any("header length overruns a later valid packet" in e for e in p.errors)
