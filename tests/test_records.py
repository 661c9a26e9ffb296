"""Record construction checks at the library boundary: what a cast would silently change is refused."""

from __future__ import annotations

import numpy as np
import pytest

from hw.errors import RecordError
from hw.records import LidarScan


def _scan(offsets, ring):
    n = len(offsets)
    return LidarScan(1_000, np.ones((n, 3)), offsets, np.zeros(n, np.float32), ring)


def test_lidar_scan_refuses_offsets_that_are_not_integer_nanoseconds():
    # seconds instead of ns: the int64 cast made every offset 0 (deskew silently off)
    with pytest.raises(RecordError, match=r"LidarScan.t_offset_ns: expected int64 integers, got float64 values with a "
                                          r"fraction \(e.g. 0.05\)"):
        _scan(np.array([0.0, 0.05, 0.1]), [0, 1, 2])
    with pytest.raises(RecordError, match="LidarScan.t_offset_ns: non-finite"):
        _scan(np.array([0.0, np.nan]), [0, 1])
    with pytest.raises(RecordError, match="LidarScan.t_offset_ns: values .* outside the int64 range"):
        _scan(np.array([0.0, 1e30]), [0, 1])
    # whole numbers in a float array, and any integer dtype, are exact: kept
    scan = _scan(np.array([0.0, 1000.0, 2000.0]), np.array([0, 1, 2], np.int32))
    assert scan.t_offset_ns.dtype == np.int64 and scan.t_offset_ns.tolist() == [0, 1000, 2000]


def test_lidar_scan_refuses_rings_the_uint16_cast_would_wrap_or_truncate():
    with pytest.raises(RecordError, match=r"LidarScan.ring: values -1..3 outside the uint16 range 0..65535"):
        _scan([0, 1], np.array([-1, 3]))  # became 65535
    with pytest.raises(RecordError, match=r"LidarScan.ring: expected uint16 integers, got float64 values with a "
                                          r"fraction \(e.g. 1.5\)"):
        _scan([0, 1], [1.5, 2.0])
    assert _scan([0, 1], [0, 15]).ring.tolist() == [0, 15]


def test_gnss_fix_names_a_field_that_is_not_a_number():
    from hw.records import GnssFix

    # before: Python's bare "could not convert string to float: 'x'" (which field?), and "48.1" was parsed
    with pytest.raises(RecordError, match="GnssFix.lon_deg: expected a number, got 'x'"):
        GnssFix(1, 48.1, "x", 100.0)
    with pytest.raises(RecordError, match="GnssFix.lat_deg: expected a number, got '48.1'"):
        GnssFix(1, "48.1", 8.4, 100.0)
    with pytest.raises(RecordError, match="GnssFix.alt_m: expected a number, got None"):
        GnssFix(1, 48.1, 8.4, None)
    assert GnssFix(1, np.float32(48.5), 8, 100).lat_deg == 48.5


@pytest.mark.parametrize("rel", ["kitti00", "lidar_pcap/vlp16.pcap", "vectornav/VectorNav_Static/vn310-imu.vnbin"])
def test_every_reader_refuses_to_be_read_after_close_as_a_bag_does(shared_data, rel):
    # before: KITTI, pcap and VectorNav readers silently reopened their files after close
    from conftest import data_file

    from hw.errors import ReaderError
    from hw.recording import open_recording

    rec = open_recording(data_file(shared_data, rel))
    with rec:
        assert next(iter(rec)) is not None
    with pytest.raises(ReaderError, match="recording is closed"):
        iter(rec)


def test_open_recording_on_a_tlog_says_which_reader_takes_it(tmp_path):
    from hw.errors import ReaderError
    from hw.recording import open_recording

    p = tmp_path / "flight.tlog"
    p.write_bytes(b"\0" * 64)
    # before: "unrecognised recording format '.tlog'" (while saa info takes one), with no word of the tlog reader
    with pytest.raises(ReaderError, match=r"flight.tlog: a MAVLink telemetry log holds autopilot telemetry, not sensor "
                                          r"records: read it with hw.mavlink.TlogReader"):
        open_recording(p)
