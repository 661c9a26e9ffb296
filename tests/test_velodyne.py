"""Velodyne decoding: peer agreement with velodyne-decoder on the real captures, timing and geometry invariants,
scan assembly, the VLP-16 encoder round trip, pcap/pcapng framing and bad input."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from conftest import data_file

from hw.errors import ConfigError, DecodeError, ReaderError, RecordError
from hw.pcap import iter_udp
from hw.recording import SkipCounter, open_recording
from hw.records import LidarScan
from hw.velodyne import (
    RETURN_DUAL,
    RETURN_LAST,
    RETURN_STRONGEST,
    PcapRecording,
    ScanAssembler,
    VelodyneDecoder,
    decode_position_packet,
    detect_model,
    encode_vlp16_packets,
    packet_family,
    resolve_hour,
)

HOUR_NS = 3_600_000_000_000


# ---------------------------------------------------------------------------------------------------------------
# helpers: tiny capture writers (the inverse of hw.pcap) and a peer decode


def _udp_frame(payload: bytes, dport: int = 2368, link: int = 1) -> bytes:
    ip_len = 20 + 8 + len(payload)
    ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, ip_len, 0, 0x4000, 64, 17, 0, bytes([192, 168, 1, 201]),
                     bytes([255, 255, 255, 255]))  # fmt: skip
    udp = struct.pack(">HHHH", dport, dport, 8 + len(payload), 0)
    if link == 1:
        l2 = b"\xff" * 6 + b"\x60\x76\x88\x00\x00\x00" + b"\x08\x00"
    elif link == 113:  # Linux cooked: packet type, ARPHRD, address length, address (8), protocol
        l2 = struct.pack(">HHH8sH", 0, 1, 6, b"\x60\x76\x88\x00\x00\x00\x00\x00", 0x0800)
    else:
        raise ValueError(link)
    return l2 + ip + udp + payload


def write_pcap(path: Path, items: list[tuple[int, bytes]], link: int = 1, dport: int = 2368) -> Path:
    """Classic little-endian microsecond pcap of (t_ns, UDP payload)."""
    out = bytearray(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, link))
    for t_ns, payload in items:
        frame = _udp_frame(payload, dport, link)
        out += struct.pack("<IIII", t_ns // 1_000_000_000, (t_ns // 1000) % 1_000_000, len(frame), len(frame))
        out += frame
    path.write_bytes(bytes(out))
    return path


def write_pcapng(path: Path, items: list[tuple[int, bytes]]) -> Path:
    """pcapng: section header, one Ethernet interface with nanosecond resolution, enhanced packet blocks."""

    def block(btype: int, body: bytes) -> bytes:
        body += b"\x00" * (-len(body) % 4)
        n = 12 + len(body)
        return struct.pack("<II", btype, n) + body + struct.pack("<I", n)

    out = block(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1))
    opts = struct.pack("<HHB3x", 9, 1, 9) + struct.pack("<HH", 0, 0)  # if_tsresol = 10^-9
    out += block(1, struct.pack("<HHI", 1, 0, 65535) + opts)
    for t_ns, payload in items:
        frame = _udp_frame(payload)
        out += block(6, struct.pack("<IIIII", 0, t_ns >> 32, t_ns & 0xFFFFFFFF, len(frame), len(frame)) + frame)
    path.write_bytes(out)
    return path


def _packets(path: Path) -> tuple[list[bytes], list[int]]:
    pk, ht = [], []
    for d in iter_udp(path, SkipCounter()):
        if d.dst_port == 2368 and len(d.payload) == 1206:
            pk.append(d.payload)
            ht.append(d.host_t_ns)
    return pk, ht


def _peer(packets: list[bytes], host_t_ns: list[int], product_id: int | None = None):
    """velodyne-decoder's points of a packet stream: xyz, absolute time (s), ring, intensity, scan sizes."""
    vd = pytest.importorskip("velodyne_decoder")
    dec = vd.StreamDecoder(vd.Config())
    out = []
    for p, t in zip(packets, host_t_ns, strict=True):
        if product_id is not None:
            p = p[:1205] + bytes([product_id])
        r = dec.decode(t / 1e9, p, True)
        if r is not None:
            out.append(r)
    r = dec.finish(True)
    if r is not None:
        out.append(r)
    pts = np.concatenate([c for _, c in out])
    t = np.concatenate([st.device + c["time"].astype(np.float64) for st, c in out])
    xyz = np.stack((pts["x"], pts["y"], pts["z"]), axis=1).astype(np.float64)
    return xyz, t, pts["ring"].astype(int), pts["intensity"], [len(c) for _, c in out]


def _concat(scans: list[LidarScan]):
    return (
        np.concatenate([s.points_xyz for s in scans]),
        np.concatenate([s.point_t_ns for s in scans]),
        np.concatenate([s.ring for s in scans]).astype(int),
        np.concatenate([s.intensity for s in scans]),
    )


def _check_against_peer(scans, peer, ties: np.ndarray | None = None):
    mx, mt, mr, mi = _concat(scans)
    vx, vt, vr, vi, _ = peer
    assert mx.shape == vx.shape
    np.testing.assert_array_equal(mr, vr)
    np.testing.assert_array_equal(mi, vi)
    # The peer keeps point times as float32 seconds after its scan stamp (resolution ~0.25 us here).
    assert np.max(np.abs(mt / 1e9 - vt)) < 1e-6
    err = np.linalg.norm(mx - vx, axis=1)
    ok = err < 1e-3
    if ties is not None:
        # Points whose interpolated azimuth sits within 0.01 of the 0.005 deg rounding boundary may round the other
        # way in the peer's float32 arithmetic: one 0.01 deg step, never more.
        rng = np.linalg.norm(mx, axis=1)
        assert np.all(ok | (ties & (err < rng * np.radians(0.0101) + 1e-4)))
    else:
        assert np.all(ok), f"{np.count_nonzero(~ok)} points differ by > 1 mm (max {err.max() * 1e3:.2f} mm)"
    return err


def _ties(path: Path) -> np.ndarray:
    pk, ht = _packets(path)
    exact = VelodyneDecoder("VLP16").decode(pk, ht)
    frac = np.mod(exact.azimuth_deg * 100.0, 1.0)
    return np.abs(frac - 0.5) < 0.01


# ---------------------------------------------------------------------------------------------------------------
# real data: peer agreement


def test_vlp16_pcap_matches_velodyne_decoder(shared_data):
    """vlp16.pcap, decoded as the VLP-16 it is, agrees with velodyne-decoder point for point (1 mm, 1 us).

    The file's product-id byte says 0x21 (HDL-32E), although its packets come every 1327 us (the VLP-16's 12 x
    110.592 us; an HDL-32E sends every 553 us) and channel j repeats channel j + 16 (two firings of 16 lasers per
    block): velodyne-decoder refuses to decode it as a VLP-16 unless the byte is 0x22, so the peer is fed that.
    """
    path = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    rec = open_recording(path)
    assert isinstance(rec, PcapRecording) and rec.model == "VLP16"
    ros = PcapRecording(path, model="VLP16", ros_azimuth=True)
    scans = list(ros)
    pk, ht = _packets(path)
    peer = _peer(pk, ht, product_id=0x22)
    assert peer[4] == [18154, 1425]
    err = _check_against_peer(scans, peer, ties=_ties(path))
    assert np.count_nonzero(err >= 1e-3) <= 5  # only the rounding ties
    assert sum(s.n_points for s in scans) == 18154 + 1425 == 19579

    # The default (exact) azimuth interpolation differs from the peer's 0.01 deg rounding by at most half a step.
    exact = list(rec)
    mx, *_ = _concat(exact)
    rng = np.linalg.norm(mx, axis=1)
    e = np.linalg.norm(mx - peer[0], axis=1)
    assert np.all(e <= rng * np.radians(0.00505) + 5e-5)
    assert rec.skipped.summary() == "nothing skipped"
    assert len(rec.position_packets) == 16


def test_vlp16_pcap_as_hdl32e_reproduces_the_peer_default(shared_data):
    """What velodyne-decoder does with vlp16.pcap by default (trusting the 0x21 byte: HDL-32E geometry, 32 rings,
    one rotation of 18154 points plus a partial one) is reproduced by the HDL-32E decoder within 1 mm and 1 us."""
    path = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    pk, ht = _packets(path)
    peer = _peer(pk, ht)
    assert peer[4] == [18154, 1425]
    scans = list(PcapRecording(path, model="HDL32E", ros_azimuth=True, check_model=False))
    _check_against_peer(scans, peer)


def test_a_model_the_packet_period_contradicts_is_refused(shared_data):
    # before: open_recording(hdl32.pcap, lidar_model="VLP16") decoded HDL-32E packets with the VLP-16's 16 beams
    # without a word; the period (553 us against 1327 us a packet) tells the two families apart, the byte may lie
    hdl, vlp = data_file(shared_data, "lidar_pcap/hdl32.pcap"), data_file(shared_data, "lidar_pcap/vlp16.pcap")
    for path, model, family in ((hdl, "VLP16", "an HDL-32E"), (hdl, "PUCK_HIRES", "an HDL-32E"),
                                (vlp, "HDL32E", "the 16-laser family")):
        with pytest.raises(ReaderError, match=rf"{path}: model {model} given, but its packets come at the period "
                                              rf"of {family}"):
            open_recording(path, lidar_model=model)
    assert open_recording(hdl, lidar_model="HDL32E").model == "HDL32E"
    assert open_recording(vlp, lidar_model="PUCK_HIRES").model == "PUCK_HIRES"  # same family: the user's call
    assert PcapRecording(hdl, model="VLP16", check_model=False).model == "VLP16"  # as told
    assert packet_family(_packets(vlp)[0][:1]) is None  # one packet: no period


def test_hdl32_and_example_pcaps_match_velodyne_decoder(shared_data):
    for rel, model in (("lidar_pcap/hdl32.pcap", "HDL32E"), ("lidar_pcap/velodyne_example.pcap", "VLP16")):
        path = data_file(shared_data, rel)
        rec = PcapRecording(path, ros_azimuth=True)
        assert rec.model == model
        scans = list(rec)
        pk, ht = _packets(path)
        peer = _peer(pk, ht)
        ties = _ties(path) if model == "VLP16" else None
        _check_against_peer(scans, peer, ties=ties)


def test_hdl32_pcap_is_sane(shared_data):
    path = data_file(shared_data, "lidar_pcap/hdl32.pcap")
    rec = open_recording(path)
    scans = list(rec)
    assert rec.model == "HDL32E"
    assert len(scans) == 6  # five full rotations from the first point's azimuth, and the rest
    full = scans[:-1]
    for s in full:
        r = np.linalg.norm(s.points_xyz, axis=1)
        assert 0.1 <= r.min() and r.max() <= 131.1
        assert set(np.unique(s.ring)) == set(range(32))
        # This capture spins at 11.7 Hz (within the HDL-32E's 5-20 Hz): every rotation lasts the same 85.7 ms.
        assert abs(s.t_offset_ns[-1] / 1e9 - 0.0857) < 0.001
        assert 40_000 < s.n_points < 50_000
        assert np.all(np.diff(s.t_offset_ns) >= 0)
    starts = np.array([s.t_ns for s in scans])
    assert np.all(np.diff(starts) > 0)
    # Lowest beam -30.67 deg, highest +10.67 deg, once the beam origins' vertical offsets (17.17 mm, -5.45 mm) are
    # taken off.
    s = full[0]
    xy = np.hypot(s.points_xyz[:, 0], s.points_xyz[:, 1])
    for ring, el_deg, off in ((0, -30.67, 0.01717), (31, 10.67, -0.00545)):
        m = s.ring == ring
        el = np.degrees(np.arctan2(s.points_xyz[m, 2] - off, xy[m]))
        np.testing.assert_allclose(el, el_deg, atol=1e-6)
    # Its position packets carry a valid $GPRMC (Velodyne's sample drive in California) and a locked PPS.
    pos = rec.position_packets
    assert len(pos) == 100
    assert pos[0].nmea.startswith("$GPRMC,") and pos[0].fix_valid
    assert abs(pos[0].lat_deg - (37 + 8.5809 / 60)) < 1e-9 and abs(pos[0].lon_deg + (121 + 39.7813 / 60)) < 1e-9


def test_model_detection_uses_the_packet_period(shared_data):
    pk16, _ = _packets(data_file(shared_data, "lidar_pcap/vlp16.pcap"))
    pk32, _ = _packets(data_file(shared_data, "lidar_pcap/hdl32.pcap"))
    assert pk16[0][1205] == 0x21  # the lying byte
    assert detect_model(pk16) == "VLP16"
    assert detect_model(pk32) == "HDL32E"
    assert detect_model(pk16[:1]) == "HDL32E"  # one packet: only the byte to go by
    with pytest.raises(DecodeError, match="no 1206-byte data packet"):
        detect_model([b"x" * 100])


def test_vlp16_timing_and_rings_follow_the_manual(shared_data):
    pk, ht = _packets(data_file(shared_data, "lidar_pcap/velodyne_example.pcap"))
    dec = VelodyneDecoder("VLP16", min_range_m=0.0)
    pts = dec.decode(pk[:1], ht[:1])
    toh_us = int.from_bytes(pk[0][1200:1204], "little")
    off = (pts.t_ns % HOUR_NS) - toh_us * 1000
    # Every slot of a VLP-16 packet: 24 firing sequences of 55.296 us, lasers 2.304 us apart.
    seq, laser_t = np.divmod(off, 55_296)
    assert set(np.unique(laser_t)) <= {2_304 * i for i in range(16)}
    assert seq.min() == 0 and seq.max() <= 23
    # Ring = elevation order; laser l fires at 2.304 us * l with elevation -15, 1, -13, 3, ...
    laser = laser_t // 2_304
    ring = np.where(laser % 2 == 0, laser // 2, laser // 2 + 8)
    np.testing.assert_array_equal(pts.ring, ring)
    assert dec.product_id_mismatches == 0


def test_hour_resolution_wraps_both_ways():
    host = np.array([10 * HOUR_NS + 100_000_000, 10 * HOUR_NS + HOUR_NS - 100_000_000, 10 * HOUR_NS + 1_800_000])
    toh = np.array([HOUR_NS - 100_000_000, 100_000_000, 1_000_000])
    t = resolve_hour(toh, host)
    np.testing.assert_array_equal(t, [10 * HOUR_NS - 100_000_000, 11 * HOUR_NS + 100_000_000, 10 * HOUR_NS + 1_000_000])


# ---------------------------------------------------------------------------------------------------------------
# synthetic packets


def _packet(az_cdeg, dist, refl=None, toh_us=1_000_000, mode=RETURN_STRONGEST, product=0x22) -> bytes:
    """A data packet from 12 block azimuths (0.01 deg) and a (12, 32) distance array (2 mm units)."""
    refl = np.full((12, 32), 7) if refl is None else refl
    out = bytearray()
    for b in range(12):
        out += b"\xff\xee" + struct.pack("<H", int(az_cdeg[b]) % 36000)
        for c in range(32):
            out += struct.pack("<HB", int(dist[b][c]), int(refl[b][c]))
    out += struct.pack("<IBB", toh_us, mode, product)
    assert len(out) == 1206
    return bytes(out)


def test_single_return_geometry_and_interpolation():
    az = 9000 + 40 * np.arange(12)  # 90 deg, 0.4 deg per block: 10 Hz
    dist = np.zeros((12, 32), int)
    dist[0, 0] = 5000  # 10 m, laser 0 (-15 deg), first firing of block 0
    dist[0, 16 + 15] = 5000  # laser 15 (+15 deg) in the second firing of block 0
    pts = VelodyneDecoder("VLP16").decode([_packet(az, dist)], [3 * HOUR_NS + 1_000_000_000])
    assert pts.n_points == 2
    # Azimuth 90 deg is to the right: -y. Elevation -15 deg; beam origin +11.23 mm.
    np.testing.assert_allclose(pts.xyz[0], [0.0, -10 * np.cos(np.radians(15)), -10 * np.sin(np.radians(15)) + 0.01123],
                               atol=1e-9)  # fmt: skip
    # Second point: 55.296 + 15 * 2.304 us into the block, 0.4 deg per 110.592 us.
    frac = (55_296 + 15 * 2_304) / 110_592
    assert pts.azimuth_deg[1] == pytest.approx(90.0 + 0.4 * frac, abs=1e-12)
    assert pts.t_ns.tolist() == [3 * HOUR_NS + 1_000_000_000, 3 * HOUR_NS + 1_000_000_000 + 55_296 + 15 * 2_304]
    assert pts.ring.tolist() == [0, 15]
    assert pts.return_type.tolist() == [RETURN_STRONGEST] * 2


def test_dual_return_pairs_share_firings_and_drop_repeated_echoes():
    az = np.repeat(9000 + 40 * np.arange(6), 2)  # block pairs at one azimuth
    dist = np.zeros((12, 32), int)
    refl = np.full((12, 32), 7)
    dist[2, 3], dist[3, 3] = 5000, 2500  # pair 1, laser 3: last echo at 10 m, strongest at 5 m
    dist[4, 5], dist[5, 5] = 4000, 4000  # pair 2, laser 5: one echo, reported twice
    pts = VelodyneDecoder("VLP16").decode([_packet(az, dist, refl, toh_us=0, mode=RETURN_DUAL)], [0])
    assert pts.n_points == 3
    r = np.linalg.norm(pts.xyz - [[0, 0, o] for o in (-0.0022, -0.0022, -0.00367)], axis=1)
    np.testing.assert_allclose(sorted(r), [5.0, 8.0, 10.0], atol=1e-9)
    by_range = dict(zip(np.rint(r).astype(int).tolist(), pts.t_ns.tolist(), strict=True))
    # Pair k starts 110.592 us * k after the packet; laser l fires 2.304 us * l later; both echoes at once.
    assert by_range[10] == by_range[5] == 110_592 + 3 * 2_304
    assert by_range[8] == 2 * 110_592 + 5 * 2_304
    types = dict(zip(np.rint(r).astype(int).tolist(), pts.return_type.tolist(), strict=True))
    assert types == {10: RETURN_LAST, 5: RETURN_STRONGEST, 8: RETURN_LAST}
    assert np.all(np.diff(pts.t_ns) >= 0)


def test_bad_packets_are_counted_or_raise_with_their_index():
    good = _packet(40 * np.arange(12), np.full((12, 32), 1000))
    bad_flag = b"\x00\x00" + good[2:]
    bad_az = good[:2] + struct.pack("<H", 36500) + good[4:]
    bad_mode = good[:1204] + b"\x00" + good[1205:]
    dec = VelodyneDecoder("VLP16")
    pts = dec.decode([good, good[:1000], bad_flag, bad_az, bad_mode, good], [0] * 6)
    assert pts.n_points == 2 * 384
    assert set(pts.packet_index.tolist()) == {0, 5}
    assert dec.skipped.summary() == (
        "velodyne: 1 data packets of wrong length; velodyne: 1 packets with a bad block flag (not 0xFFEE); "
        "velodyne: 1 packets with an azimuth >= 360 deg; velodyne: 1 packets with an unknown return mode"
    )
    with pytest.raises(DecodeError, match=r"^velodyne: packet 1: 1000 bytes, expected a 1206-byte data packet$"):
        dec.decode([good, good[:1000]], strict=True)
    with pytest.raises(DecodeError, match=r"^velodyne: packet 2: packets with a bad block flag \(not 0xFFEE\)$"):
        dec.decode([good, good, bad_flag], strict=True)


def _synthetic_scan(n_rot: float = 1.0, rpm: float = 600.0, t0_ns: int = 5 * HOUR_NS + 123_456_000) -> LidarScan:
    """Points on the VLP-16 firing grid of a sensor spinning at constant rate inside a 20 m cylinder."""
    n_seq = int(n_rot * 60.0 / rpm / 55.296e-6)
    k, laser = np.meshgrid(np.arange(n_seq), np.arange(16), indexing="ij")
    k, laser = k.ravel(), laser.ravel()
    t_off = k * 55_296 + laser * 2_304
    az = np.radians(np.mod(17.0 + rpm * 6.0 * t_off * 1e-9, 360.0))
    el = np.radians(np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15.0]))[laser]
    ring = np.where(laser % 2 == 0, laser // 2, laser // 2 + 8)
    r = 20.0 / np.cos(el) + 0.3 * np.sin(3 * az)
    off = np.array([11.23, -0.73, 9.68, -2.2, 8.15, -3.67, 6.64, -5.15, 5.15, -6.64, 3.67, -8.15, 2.2, -9.68, 0.73,
                    -11.23])[laser] / 1000  # fmt: skip
    xyz = np.stack((r * np.cos(el) * np.cos(az), -r * np.cos(el) * np.sin(az), r * np.sin(el) + off), axis=1)
    return LidarScan(t0_ns, xyz, t_off, (np.arange(k.size) % 200).astype(np.float32), ring)


def test_encode_decode_round_trip_synthetic():
    scan = _synthetic_scan()
    pk = encode_vlp16_packets(scan)
    assert len(pk) == int(np.ceil(scan.n_points / 384))
    assert all(len(p) == 1206 for _, p in pk)
    times = [t for t, _ in pk]
    assert np.all(np.diff(times) > 0)
    dec = VelodyneDecoder("VLP16")
    pts = dec.decode([p for _, p in pk], [t + 500_000 for t in times])  # received 0.5 ms later
    assert pts.n_points == scan.n_points
    # Within the format's resolution: 2 mm range steps (1 mm rounding), 0.01 deg azimuth.
    err = np.linalg.norm(pts.xyz - scan.points_xyz, axis=1)
    assert err.max() < 1e-3 + 20.5 * np.radians(0.01)
    dr = np.abs(np.linalg.norm(pts.xyz - [0, 0, 0], axis=1) - np.linalg.norm(scan.points_xyz, axis=1))
    assert dr.max() <= 1.0e-3 + 1e-9
    daz = np.mod(np.degrees(np.arctan2(-pts.xyz[:, 1], pts.xyz[:, 0]) - np.arctan2(-scan.points_xyz[:, 1],
                                                                                    scan.points_xyz[:, 0])) + 180, 360) - 180  # fmt: skip
    assert np.abs(daz).max() <= 0.01
    assert np.abs(pts.t_ns - scan.point_t_ns).max() < 1000  # packet times are whole microseconds
    np.testing.assert_array_equal(pts.ring, scan.ring)
    np.testing.assert_array_equal(pts.intensity, scan.intensity)


def test_encode_decode_round_trip_real_scan(shared_data):
    scans = list(PcapRecording(data_file(shared_data, "lidar_pcap/vlp16.pcap"), model="VLP16"))
    scan = scans[0]
    pk = encode_vlp16_packets(scan)
    pts = VelodyneDecoder("VLP16").decode([p for _, p in pk], [t for t, _ in pk])
    assert pts.n_points == scan.n_points
    assert np.abs(pts.t_ns - scan.point_t_ns).max() == 0  # packet starts are recovered exactly
    err = np.linalg.norm(pts.xyz - scan.points_xyz, axis=1)
    rng = np.linalg.norm(scan.points_xyz, axis=1)
    assert np.all(err <= 1e-3 + rng * np.radians(0.01))
    np.testing.assert_array_equal(pts.ring, scan.ring)


def test_encoder_rejects_what_a_vlp16_cannot_send():
    scan = _synthetic_scan(0.05)
    with pytest.raises(RecordError, match="ring 16 out of the VLP-16 range 0-15"):
        encode_vlp16_packets(LidarScan(scan.t_ns, scan.points_xyz, scan.t_offset_ns, scan.intensity, scan.ring + 1))
    far = scan.points_xyz * 10
    with pytest.raises(RecordError, match="exceeds the packet's 131.07 m"):
        encode_vlp16_packets(LidarScan(scan.t_ns, far, scan.t_offset_ns, scan.intensity, scan.ring))
    # Two points 1 us apart on one laser fall into one firing slot.
    two = LidarScan(0, [[5.0, 0, -1.3], [5.0, 0.01, -1.3]], [0, 1000], [1.0, 1.0], [0, 0])
    with pytest.raises(RecordError, match=r"1 point\(s\) share a firing slot"):
        encode_vlp16_packets(two)
    assert len(encode_vlp16_packets(two, drop_collisions=True)) == 1


def test_scan_assembler_cuts_full_rotations():
    scan = _synthetic_scan(2.5)
    pk = encode_vlp16_packets(scan)
    asm = ScanAssembler(VelodyneDecoder("VLP16"))
    out = []
    for t, p in pk:
        out += asm.add(p, t)
    assert len(out) == 2  # two complete rotations so far
    out += asm.flush()
    assert len(out) == 3
    assert sum(s.n_points for s in out) == scan.n_points
    for s in out[:2]:
        az = np.mod(np.degrees(np.arctan2(-s.points_xyz[:, 1], s.points_xyz[:, 0])) - 17.0, 360.0)
        assert az.min() < 0.01 and az.max() > 359.8  # starts and ends at the first point's azimuth
        assert abs(s.t_offset_ns[-1] / 1e9 - 0.1) < 1e-3
        assert np.all(np.diff(s.t_offset_ns) >= 0)
    assert out[0].t_ns == scan.t_ns // 1000 * 1000
    # A fixed cut angle: the first scan is the partial rotation up to it.
    asm90 = ScanAssembler(VelodyneDecoder("VLP16"), cut_angle_deg=90.0)
    parts = asm90.add_many([p for _, p in pk], [t for t, _ in pk]) + asm90.flush()
    assert len(parts) == 4
    first_az = np.degrees(np.arctan2(-parts[1].points_xyz[0, 1], parts[1].points_xyz[0, 0]))
    assert abs(first_az - 90.0) < 0.2
    assert abs(parts[0].t_offset_ns[-1] / 1e9 - 73.0 / 3600.0) < 1e-3  # 17 -> 90 deg at 3600 deg/s


def test_position_packet_fields_and_errors():
    nmea = b"$GPRMC,220243,A,3708.5809,N,12139.7813,W,028.8,158.3,111212,013.8,E,D*03\r\n"
    data = bytearray(512)
    data[198:202] = (1_234_567_890).to_bytes(4, "little")
    data[202] = 2
    data[206 : 206 + len(nmea)] = nmea
    p = decode_position_packet(bytes(data))
    assert p.toh_us == 1_234_567_890 and p.pps_locked and p.fix_valid
    assert p.utc_time_of_day_s == 22 * 3600 + 2 * 60 + 43
    assert p.speed_mps == pytest.approx(28.8 * 0.514444)
    bad = bytearray(data)
    bad[206 + 10] = ord("9")
    with pytest.raises(DecodeError, match=r"^position packet: bad NMEA checksum in '\$GPRMC,220943,A"):
        decode_position_packet(bytes(bad))
    with pytest.raises(DecodeError, match="^position packet: 511 bytes, expected 512$"):
        decode_position_packet(bytes(data[:511]))
    empty = decode_position_packet(bytes(512))
    assert empty.nmea == "" and empty.lat_deg is None and not empty.pps_locked


# ---------------------------------------------------------------------------------------------------------------
# capture framing and damaged files


def test_pcapng_and_linux_cooked_decode_like_pcap(tmp_path):
    pk = encode_vlp16_packets(_synthetic_scan(1.2))
    base = list(PcapRecording(write_pcap(tmp_path / "a.pcap", pk)))
    for path in (write_pcapng(tmp_path / "b.pcapng", pk), write_pcap(tmp_path / "c.pcap", pk, link=113)):
        rec = open_recording(path)
        got = list(rec)
        assert rec.skipped.summary() == "nothing skipped"
        assert [s.n_points for s in got] == [s.n_points for s in base]
        assert len(base) == 2
        for a, b in zip(base, got, strict=True):
            np.testing.assert_array_equal(a.points_xyz, b.points_xyz)
            np.testing.assert_array_equal(a.point_t_ns, b.point_t_ns)


def test_checksummed_frames_are_verified_and_damaged_ones_counted(tmp_path):
    # Velodyne data packets carry no UDP checksum (0); other senders (the HDL-32E's position packets) do, and every
    # IPv4 header does. A frame whose checksums fail is counted and skipped; the good ones around it are kept.
    from hw.pcap import _ones_complement_sum, iter_udp

    def checksummed(payload: bytes) -> bytes:
        frame = bytearray(_udp_frame(payload))
        ip, u = 14, 34
        frame[ip + 10 : ip + 12] = (0xFFFF - _ones_complement_sum(bytes(frame[ip:u]))).to_bytes(2, "big")
        pseudo = bytes(frame[ip + 12 : ip + 20]) + b"\x00\x11" + (8 + len(payload)).to_bytes(2, "big")
        frame[u + 6 : u + 8] = (0xFFFF - _ones_complement_sum(pseudo + bytes(frame[u:]))).to_bytes(2, "big")
        return bytes(frame)

    good = [checksummed(bytes([k]) * 512) for k in range(4)]
    bad_payload = bytearray(good[1])
    bad_payload[100] ^= 0x40
    bad_header = bytearray(good[2])
    bad_header[14 + 8] ^= 0x01  # the TTL: still a sane UDP/IPv4 packet, but its header checksum fails
    out = bytearray(struct.pack("<IHHiIII", 0xA1B2C3D4, 2, 4, 0, 0, 65535, 1))
    for k, frame in enumerate([good[0], bytes(bad_payload), bytes(bad_header), good[3]]):
        out += struct.pack("<IIII", 1_700_000_000 + k, 0, len(frame), len(frame)) + frame
    path = tmp_path / "sums.pcap"
    path.write_bytes(bytes(out))
    skipped = SkipCounter()
    got = [d.payload for d in iter_udp(path, skipped)]
    assert got == [bytes([0]) * 512, bytes([3]) * 512]
    assert skipped == {("pcap", "bad UDP checksums"): 1, ("pcap", "bad IPv4 header checksums"): 1}
    skipped = SkipCounter()
    assert len(list(iter_udp(write_pcap(tmp_path / "zero.pcap", [(0, b"x" * 64)]), skipped))) == 1 and not skipped


def test_truncated_and_corrupt_captures(tmp_path):
    pk = encode_vlp16_packets(_synthetic_scan(1.2))
    path = write_pcap(tmp_path / "ok.pcap", pk)
    data = path.read_bytes()
    rec_len = 16 + 42 + 1206

    cut = tmp_path / "cut.pcap"
    cut.write_bytes(data[: 24 + 10 * rec_len + 500])
    rec = PcapRecording(cut, model="VLP16")
    n = sum(s.n_points for s in rec)
    assert 0 < n <= 10 * 384
    assert rec.skipped.summary() == f"udp:2368: 1 truncated records (file ends at byte {24 + 10 * rec_len + 500})"

    bad_magic = tmp_path / "magic.pcap"
    bad_magic.write_bytes(b"\x00\x01\x02\x03" + data[4:])
    with pytest.raises(ReaderError, match=r"magic.pcap: not a pcap/pcapng file: magic 00010203 at offset 0"):
        PcapRecording(bad_magic)

    bad_rec = tmp_path / "rec.pcap"
    b = bytearray(data)
    b[24 + rec_len + 8 : 24 + rec_len + 12] = (10**7).to_bytes(4, "little")  # second record's captured length
    bad_rec.write_bytes(bytes(b))
    # a damaged record header costs its record: the next good header is found and the rest read
    skipped = SkipCounter()
    assert len(list(iter_udp(bad_rec, skipped))) == len(pk) - 1
    assert skipped == {("pcap", "records lost to a corrupt record header"): 1,
                       ("pcap", "bytes skipped resynchronising"): rec_len}
    for at in (24, 24 + (len(pk) - 1) * rec_len):  # the first record's header, the last one's
        b = bytearray(data)
        b[at + 8 : at + 12] = (2**32 - 16).to_bytes(4, "little")
        bad_rec.write_bytes(bytes(b))
        skipped = SkipCounter()
        assert len(list(iter_udp(bad_rec, skipped))) == len(pk) - 1, at
        assert skipped[("pcap", "records lost to a corrupt record header")] == 1
    # with no good header in the 4 MB after the damage (garbage to the end within it is counted, like a cut), an error
    b = bytearray(data)
    b[24 + rec_len :] = bytes([0xA5]) * (len(b) - 24 - rec_len)
    bad_rec.write_bytes(bytes(b) + bytes(5 << 20))
    with pytest.raises(ReaderError, match=rf"rec.pcap: corrupt pcap record header at byte {24 + rec_len} .*"
                       r"no good record header in the next 4194304 bytes"):
        list(iter_udp(bad_rec, SkipCounter()))
    link = bytearray(data)
    link[20:24] = (147).to_bytes(4, "little")
    bad_rec.write_bytes(bytes(link))
    with pytest.raises(ReaderError, match=r"rec.pcap: link type 147 in the global header is not supported"):
        list(iter_udp(bad_rec, SkipCounter()))

    short = tmp_path / "short.pcap"
    short.write_bytes(data[:10])
    with pytest.raises(ReaderError, match=r"short.pcap: pcap global header truncated at byte 10"):
        PcapRecording(short)

    # A data packet cut short inside its UDP payload (captured length smaller than the UDP length field).
    snap = bytearray(data)
    off = 24
    incl = 42 + 1206
    snap[off + 8 : off + 12] = (incl - 6).to_bytes(4, "little")
    snap = snap[: off + 16 + incl - 6] + snap[off + 16 + incl :]
    (tmp_path / "snap.pcap").write_bytes(bytes(snap))
    rec = PcapRecording(tmp_path / "snap.pcap", model="VLP16")
    list(rec)
    assert rec.skipped[("udp:2368", "truncated packets")] == 1


def test_pcap_without_velodyne_packets_says_so(tmp_path):
    path = write_pcap(tmp_path / "dns.pcap", [(0, b"hello")], dport=53)
    with pytest.raises(ReaderError, match=r"dns.pcap: no 1206-byte Velodyne data packets on UDP port 2368"):
        PcapRecording(path)
    rec = PcapRecording(path, model="VLP16")
    assert list(rec) == []
    assert rec.skipped.summary() == "udp:2368: 1 other UDP datagrams"


def test_truncated_pcapng_bad_position_packet_and_unknown_model(tmp_path):
    pk = encode_vlp16_packets(_synthetic_scan(0.3))
    data = write_pcapng(tmp_path / "t.pcapng", pk).read_bytes()
    cut = tmp_path / "cut.pcapng"
    cut.write_bytes(data[:-100])
    rec = PcapRecording(cut, model="VLP16")
    assert sum(s.n_points for s in rec) > 0
    assert rec.skipped.summary() == f"udp:2368: 1 truncated records (file ends at byte {len(data) - 100})"
    with pytest.raises(ConfigError, match=r"^unknown Velodyne model 'VLP64'; supported: VLP16, PUCK_HIRES, HDL32E$"):
        PcapRecording(tmp_path / "t.pcapng", model="VLP64")

    nmea = b"$GPRMC,220243,A,3708.5809,N,12139.7813,W,028.8,158.3,111212,013.8,E,D*04"  # checksum is 03
    pos = bytearray(512)
    pos[206 : 206 + len(nmea)] = nmea
    path = tmp_path / "pos.pcap"
    items = pk[:3]
    write_pcap(path, items)
    extra = write_pcap(tmp_path / "p.pcap", [(pk[0][0], bytes(pos))], dport=8308).read_bytes()[24:]
    path.write_bytes(path.read_bytes() + extra)
    rec = PcapRecording(path, model="VLP16")
    list(rec)
    assert rec.skipped.summary() == "udp:8308: 1 bad position packets"
    assert rec.position_errors == [
        f"{path}: byte {24 + 3 * (16 + 42 + 1206)}: position packet: bad NMEA checksum in '{nmea.decode()}'"
    ]
    assert rec.n_position_packets == 0


def test_encoder_grid_starts_at_the_earliest_firing():
    # Off-grid times: laser 0 (-15 deg) at 0 and laser 15 (+15 deg) 1 us later. On the grid laser 15 fires 34.56 us
    # into a sequence, so its nearest slot is in the sequence before laser 0's: the grid must start there, and every
    # point keep its time to within half a sequence.
    el = np.radians([-15.0, 15.0])
    xyz = [[10 * np.cos(e), 0.0, 10 * np.sin(e) + o] for e, o in zip(el, (0.01123, -0.01123), strict=True)]
    scan = LidarScan(1_000_000_000, xyz, [0, 1_000], [1.0, 2.0], [0, 15])
    pk = encode_vlp16_packets(scan)
    pts = VelodyneDecoder("VLP16").decode([p for _, p in pk], [t for t, _ in pk])
    assert pts.n_points == 2
    got = {int(r): int(t) for r, t in zip(pts.ring, pts.t_ns, strict=True)}
    assert abs(got[0] - scan.t_ns) <= 1_000
    assert abs(got[15] - (scan.t_ns + 1_000)) <= 27_648 + 1_000
    assert got[0] - got[15] == 55_296 - 34_560  # laser 15 of the sequence before, laser 0 of the next


def test_a_pcap_honours_kinds_like_the_other_readers(shared_data):
    # before: kinds was not passed to the pcap reader: kinds=["imu"] still yielded every LidarScan
    path = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    with open_recording(path, kinds=["imu"]) as rec:
        assert rec.streams() == [] and list(rec) == []
    with open_recording(path, kinds=["lidar", "imu"]) as rec:
        assert [s.kind for s in rec.streams()] == ["lidar"] and len(list(rec)) == 2


def test_open_recording_refuses_a_bare_string_for_topics_or_kinds(shared_data):
    # before: a string was taken character by character ('kinds ['i', 'm', 'u'] unknown', 'topics /, i, m, u ...')
    path = data_file(shared_data, "lidar_pcap/vlp16.pcap")
    with pytest.raises(ReaderError, match=r"vlp16.pcap: kinds must be a list of names, got the string 'lidar' "
                                          r"\(use \['lidar'\]\)"):
        open_recording(path, kinds="lidar")
    with pytest.raises(ReaderError, match="vlp16.pcap: topics must be a list of names, got the string 'udp:2368'"):
        open_recording(path, topics="udp:2368")
