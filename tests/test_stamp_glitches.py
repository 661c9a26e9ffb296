"""Stamps thrown far off their stream (a damaged clock field that fails no checksum): dropped and counted, told by
their neighbours, in every reader and in the real-time replay; real gaps and slow streams are kept."""

from __future__ import annotations

import socket
import struct

import numpy as np
import pytest

from hw.recording import SkipCounter, drop_stamp_glitches, merge_in_time
from hw.records import ImuSample
from tests.conftest import data_file
from tests.test_cli_bad_input import run_saa

S = 1_000_000_000


def _kept(stamps_s, **kw) -> tuple[list[float], SkipCounter]:
    sk = SkipCounter()
    out = list(drop_stamp_glitches([int(round(t * S)) for t in stamps_s], lambda t: t, sk, "x", **kw))
    return [t / S for t in out], sk


def test_a_stamp_thrown_ahead_or_back_is_dropped_and_counted():
    base = [i * 0.01 for i in range(20)]
    for bad in (1e5, 3.0, -50.0, -1e5):
        stamps = base[:10] + [bad] + base[10:]
        kept, sk = _kept(stamps)
        assert kept == pytest.approx(base), bad
        assert sk == {("x", "records with a stamp far off their neighbours"): 1}
    # a burst of two glitched stamps
    kept, sk = _kept(base[:10] + [1e5, 1e5 + 0.01] + base[10:])
    assert kept == pytest.approx(base) and sum(sk.values()) == 2


def test_real_gaps_slow_streams_and_a_clock_stepping_back_are_kept():
    gap = [i * 0.01 for i in range(10)] + [30.0 + i * 0.01 for i in range(10)]
    assert _kept(gap) == (pytest.approx(gap), SkipCounter())
    gps = [i * 1.0 + 0.02 * (-1) ** i for i in range(30)]  # 1 Hz with jitter: every step is more than 1 s
    assert _kept(gps) == (pytest.approx(gps), SkipCounter())
    gnss = [0.0] + [300.0 + i for i in range(10)]  # a first fix, then five minutes without one
    assert _kept(gnss) == (pytest.approx(gnss), SkipCounter())
    back = [100 + i * 0.01 for i in range(10)] + [50 + i * 0.01 for i in range(10)]
    assert _kept(back) == (pytest.approx(back), SkipCounter())  # the caller's ordering decides on these
    short = [0.0, 5.0]  # too few to tell: kept
    assert _kept(short) == (pytest.approx(short), SkipCounter())


def test_the_first_and_last_stamps_are_judged_against_the_rest():
    base = [i * 0.01 for i in range(20)]
    kept, sk = _kept([1e5] + base)  # ahead of everything: keeping it would make the rest out of order
    assert kept == pytest.approx(base) and sum(sk.values()) == 1
    kept, sk = _kept([-1e5] + base)
    assert kept == pytest.approx(base) and sum(sk.values()) == 1
    kept, sk = _kept(base + [1e5])
    assert kept == pytest.approx(base) and sum(sk.values()) == 1
    kept, sk = _kept(base + [base[-1] + 60.0])  # a last record a minute on: a real gap may end a recording
    assert len(kept) == 21 and not sk


def test_merge_in_time_drops_the_glitch_instead_of_sorting_it_to_the_end():
    def imu(t_s):
        return ImuSample(int(round(t_s * S)), np.array([0.0, 0.0, 9.8]), np.zeros(3))

    stamps = [i * 0.005 for i in range(100)]
    stream = [imu(t) for t in stamps[:50]] + [imu(1e5)] + [imu(t) for t in stamps[50:]]
    sk = SkipCounter()
    out = list(merge_in_time({"imu": stream, "imu2": [imu(t + 0.001) for t in stamps]}, sk))
    assert len(out) == 200 and max(r.t_ns for r in out) < S
    assert sk == {("imu", "records with a stamp far off their neighbours"): 1}


def test_merge_in_time_drops_a_message_logged_twice_in_the_middle_of_a_stream():
    # before: only a duplicate still in the re-order window at the end of the stream was dropped; one in the middle
    # (a message logged twice, five times here) was yielded every time, so an IMU stream gave samples 0 s apart
    def imu(t_s):
        return ImuSample(int(round(t_s * S)), np.array([0.0, 0.0, 9.8]), np.zeros(3))

    stamps = [i * 0.005 for i in range(200)]
    stream = [imu(t) for t in stamps[:100]] + [imu(stamps[100])] * 4 + [imu(t) for t in stamps[100:]]
    sk = SkipCounter()
    out = [r.t_ns for r in merge_in_time({"imu": stream}, sk)]
    assert out == [int(round(t * S)) for t in stamps]
    assert sk == {("imu", "duplicate stamps"): 4}


def test_merge_in_time_refuses_a_clock_that_steps_back_for_good_instead_of_losing_the_rest():
    # before: every record after the step was dropped as out of order (counted, but the rest of the stream lost)
    from hw.errors import ReaderError

    def imu(t_s):
        return ImuSample(int(round(t_s * S)), np.array([0.0, 0.0, 9.8]), np.zeros(3))

    ahead = [imu(100 + i * 0.01) for i in range(50)]
    with pytest.raises(ReaderError, match=r"^rec\.bag: stream imu: the clock steps back by 50\.490 s at record 51 and "
                       r"stays back \(20 records so far\)"):
        list(merge_in_time({"imu": ahead + [imu(50 + i * 0.01) for i in range(100)]}, SkipCounter(), where="rec.bag"))
    # a step back that the stream catches up with inside 20 records is dropped and counted, as before
    sk = SkipCounter()
    out = list(merge_in_time({"imu": ahead + [imu(98.995 + i * 0.1) for i in range(30)]}, sk))
    # (the 13 older than the 200 ms re-order window behind the newest; 5 of them more than 1 s behind)
    assert len(out) == 50 + 17 and sk == {("imu", "out-of-order stamps"): 13}


def _pcap_records(data: bytes) -> list[int]:
    """Byte offsets of the record headers of a classic little-endian pcap."""
    assert data[:4] == b"\xd4\xc3\xb2\xa1"
    offs, o = [], 24
    while o + 16 <= len(data):
        offs.append(o)
        o += 16 + struct.unpack_from("<I", data, o + 8)[0]
    return offs


@pytest.mark.parametrize("damage", ["capture +100000 s", "capture -100000 s", "sensor stamp +3000 s"])
def test_pcap_packet_with_a_thrown_stamp_is_skipped_not_made_a_scan(shared_data, tmp_path, monkeypatch, capsys,
                                                                    damage):
    src = data_file(shared_data, "lidar_pcap/vlp16.pcap").read_bytes()
    code, clean, err = run_saa(monkeypatch, capsys, "info", data_file(shared_data, "lidar_pcap/vlp16.pcap"))
    assert code == 0, err
    b = bytearray(src)
    o = _pcap_records(src)[47]
    if damage.startswith("capture"):
        struct.pack_into("<I", b, o, struct.unpack_from("<I", b, o)[0] + (100000 if "+" in damage else -100000))
    else:  # the data packet's microseconds past the hour (UDP payload byte 1200, after 42 bytes of headers)
        at = o + 16 + 42 + 1200
        struct.pack_into("<I", b, at, (struct.unpack_from("<I", b, at)[0] + 3_000_000_000) % 3_600_000_000)
    bad = tmp_path / "glitch.pcap"
    bad.write_bytes(bytes(b))
    code, out, err = run_saa(monkeypatch, capsys, "info", bad)
    assert code == 0, err
    span = [ln for ln in clean.splitlines() if ln.startswith("lidar:")]
    assert span and span == [ln for ln in out.splitlines() if ln.startswith("lidar:")]  # "lidar: 2 over 0.100 s"
    assert "udp:2368: 1 data packets with a stamp far off their neighbours" in " ".join(out.split())


def test_replay_of_a_pcap_with_a_thrown_capture_time_does_not_wait_for_it(shared_data, tmp_path):
    from eval.replay import LiveStreamer

    src = data_file(shared_data, "lidar_pcap/vlp16.pcap").read_bytes()
    b = bytearray(src)
    o = _pcap_records(src)[47]
    struct.pack_into("<I", b, o, struct.unpack_from("<I", b, o)[0] + 100000)
    bad = tmp_path / "glitch.pcap"
    bad.write_bytes(bytes(b))
    n = len(_pcap_records(src))
    # max_duration_s only guards the test: without the filter the glitched datagram is due 100000 s in
    sinks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for s in sinks:
            s.bind(("127.0.0.1", 0))
        ports = [s.getsockname()[1] for s in sinks]
        with LiveStreamer(bad, vn=False, speed=5.0, max_duration_s=5.0, lidar_port=ports[0],
                          position_port=ports[1]) as st:
            stats = st.run()
    finally:
        for s in sinks:
            s.close()
    assert stats.lidar_packets + stats.position_packets == n - 1
    assert stats.skipped == {("pcap", "datagrams with a stamp far off their neighbours"): 1}
