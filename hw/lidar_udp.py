"""Live Velodyne VLP-16 over UDP: data packets on port 2368, position packets on port 8308.

Packets are decoded by the same :class:`hw.velodyne.VelodyneDecoder` as the pcap and bag readers. A scan is the run
of whole packets from one azimuth wrap (past ``cut_angle_deg``) to the next, or up to a gap in the stream; cutting
at packet boundaries (not inside a packet, as :class:`hw.velodyne.ScanAssembler` does) keeps each scan equal to the
packets recorded for it, so a bag's ``VelodyneScan`` message decodes offline into exactly the live scan.

Clock: every datagram is stamped on receipt with the caller's clock (monotonic by default). A VLP-16 without GPS/PPS
counts microseconds past an hour of its own (from power-on), unrelated to the host clock, so point times are moved
onto the host clock with a :class:`MinOffsetClock`: the offset is the smallest (receive time - end of packet) seen,
the least delayed packet, following drift slowly; a stall of the receiver does not move it. (The VN-200 driver
aligns its clock the same way, so both sensors land on the host clock with their smallest latency.) A recorded
``VelodyneScan`` carries the host-clock start of its first packet as its header stamp, from which
:func:`scan_from_velodyne_message` gives back the live scan exactly.
"""

from __future__ import annotations

import errno
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from hw.config_base import StrictConfig
from hw.errors import ReaderError
from hw.recording import SkipCounter
from hw.records import LidarScan

__all__ = [
    "LidarUdpConfig",
    "PacketBatch",
    "LidarUdpError",
    "LidarUdpStats",
    "VelodyneUdpDriver",
    "host_clock_offset_ns",
    "live_bag_recording",
    "make_decoder",
    "scan_from_packets",
    "scan_from_velodyne_message",
    "MinOffsetClock",
]

DATA_PACKET_SIZE = 1206
POSITION_PACKET_SIZE = 512
_HOUR_NS = 3_600_000_000_000
_VLP16_PACKET_NS = 12 * 2 * 55_296  # 12 blocks of two 55.296 us firing sequences


class LidarUdpError(ReaderError):
    """The LIDAR sockets could not be opened or read."""


class LidarUdpConfig(StrictConfig):
    """Where the VLP-16 sends to, and how scans are cut.

    bind_address: local address to listen on. The VLP-16 sends to 255.255.255.255 by default, which only a socket
        bound to 0.0.0.0 (or the broadcast address) receives; use the interface's address or 127.0.0.1 otherwise.
    sensor_address: accept datagrams only from this source address (None: any).
    """

    bind_address: str = "0.0.0.0"
    data_port: int = Field(2368, ge=0, le=65535, description="0: any free port (tests)")
    position_port: int | None = Field(8308, ge=0, le=65535)
    sensor_address: str | None = None
    model: str = "VLP16"
    cut_angle_deg: float = Field(0.0, ge=0.0, lt=360.0)
    max_gap_s: float = Field(0.05, gt=0.0, description="a longer silence ends the scan")
    min_range_m: float = Field(0.3, ge=0.0)
    max_range_m: float = Field(130.0, gt=0.0)
    receive_buffer_bytes: int = Field(4 << 20, ge=1 << 16)
    drift_ppm: float = Field(100.0, ge=0.0, description="how fast the clock alignment may follow drift")


@dataclass
class LidarUdpStats:
    """Counters of the live stream (packets, scans, gaps, rates)."""

    data_packets: int = 0
    position_packets: int = 0
    scans: int = 0
    gaps: int = 0
    foreign_datagrams: int = 0
    wrong_size: int = 0
    clock_resets: int = 0
    first_packet_ns: int | None = None
    last_packet_ns: int | None = None
    last_position: object | None = None
    skipped: SkipCounter = field(default_factory=SkipCounter)

    def packet_rate_hz(self) -> float:
        if self.first_packet_ns is None or self.last_packet_ns is None or self.data_packets < 2:
            return 0.0
        return (self.data_packets - 1) / max((self.last_packet_ns - self.first_packet_ns) * 1e-9, 1e-9)


class MinOffsetClock:
    """Maps a sensor's own clock onto the receive clock: offset = the smallest (receive - sensor time) seen.

    The least delayed message bounds the offset from above with the smallest latency; a stall of the receiver
    only makes samples larger, so it never moves the estimate. The minimum leaks upwards by ``drift_ppm`` of
    elapsed time so that the two crystals' drift (tens of ppm) is followed. ``reset()`` after a sensor restart.
    """

    def __init__(self, drift_ppm: float = 100.0) -> None:
        self.drift = float(drift_ppm) * 1e-6
        self.offset_ns: float | None = None
        self._t_ns: int | None = None

    def update(self, t_recv_ns: int, t_sensor_ns: int) -> int:
        """Add one (receive, sensor) pair; return the current offset (ns)."""
        sample = float(t_recv_ns - t_sensor_ns)
        if self.offset_ns is None:
            self.offset_ns = sample
        else:
            self.offset_ns = min(self.offset_ns + (t_recv_ns - self._t_ns) * self.drift, sample)
        self._t_ns = t_recv_ns
        return int(round(self.offset_ns))

    def reset(self) -> None:
        self.offset_ns = None
        self._t_ns = None


def _toh_ns(packets: Sequence[bytes]) -> np.ndarray:
    raw = np.frombuffer(b"".join(p[1200:1204] for p in packets), dtype="<u4")
    return raw.astype(np.int64) * 1000


def host_clock_offset_ns(packets: Sequence[tuple[int, bytes]]) -> int:
    """The shift (ns) that puts the packets' own times (past the sensor's hour) on the receive clock.

    packets: (receive time ns, 1206-byte data packet). Offset = min over packets of (receive - end of packet), the
    packet ends taken past the sensor hour and unwrapped around the first packet (so an hour rollover inside the
    scan does not split it).
    """
    if not packets:
        raise LidarUdpError("host_clock_offset_ns: no packets")
    recv = np.fromiter((t for t, _ in packets), np.int64, len(packets))
    end = _toh_ns([p for _, p in packets]) + _VLP16_PACKET_NS
    raw = recv - end
    raw = raw[0] + np.mod(raw - raw[0] + _HOUR_NS // 2, _HOUR_NS) - _HOUR_NS // 2
    return int(raw.min())


def scan_from_packets(
    decoder, packets: Sequence[tuple[int, bytes]], offset_ns: int | None = None, frame_id: str = "lidar"
) -> LidarScan | None:
    """Decode one scan's packets and put it on the receive clock (see the module docstring); None if no points.

    decoder: a :class:`hw.velodyne.VelodyneDecoder`. offset_ns: sensor-to-host clock offset (the live driver's
    :class:`MinOffsetClock`); None estimates it from these packets alone with :func:`host_clock_offset_ns`. Points
    are decoded with their times past the sensor's hour, unwrapped around the first packet and shifted by it.
    """
    if not packets:
        return None
    offset = host_clock_offset_ns(packets) if offset_ns is None else int(offset_ns)
    pts = decoder.decode([p for _, p in packets], None)
    if pts.n_points == 0:
        return None
    t = np.asarray(pts.t_ns, dtype=np.int64)
    # times past the hour: unwrap around the first packet, then move onto the receive clock
    t0_pkt = int(_toh_ns([packets[0][1]])[0])
    t = t0_pkt + np.mod(t - t0_pkt + _HOUR_NS // 2, _HOUR_NS) - _HOUR_NS // 2 + offset
    order = np.argsort(t, kind="stable")
    t = t[order]
    return LidarScan(
        t_ns=int(t[0]),
        points_xyz=np.asarray(pts.xyz, dtype=np.float64)[order],
        t_offset_ns=t - t[0],
        intensity=np.asarray(pts.intensity, dtype=np.float32)[order],
        ring=np.asarray(pts.ring, dtype=np.uint16)[order],
        frame_id=frame_id,
    )


@dataclass(frozen=True)
class PacketBatch:
    """The packets of one rotation as received: (receive time ns, 1206-byte packet), and the clock offset.

    start_ns / end_ns: host-clock times of the first packet's start and the last packet's end; arrival_ns: when the
    last packet was received (the scan's arrival).
    """

    packets: list[tuple[int, bytes]]
    offset_ns: int

    @property
    def arrival_ns(self) -> int:
        return self.packets[-1][0]

    @property
    def start_ns(self) -> int:
        return int(_toh_ns([self.packets[0][1]])[0]) + self.offset_ns

    @property
    def end_ns(self) -> int:
        t0 = int(_toh_ns([self.packets[0][1]])[0])
        t1 = int(_toh_ns([self.packets[-1][1]])[0])
        t1 = t0 + (t1 - t0 + _HOUR_NS // 2) % _HOUR_NS - _HOUR_NS // 2
        return t1 + _VLP16_PACKET_NS + self.offset_ns


def scan_from_velodyne_message(decoder, header_stamp_ns: int, packets: Sequence[tuple[int, bytes]],
                               frame_id: str = "lidar") -> LidarScan | None:
    """The live scan back from a recorded ``velodyne_msgs/VelodyneScan``: its header stamp is the host-clock start
    of its first packet (:attr:`PacketBatch.start_ns`), which gives the offset the live driver used."""
    if not packets:
        return None
    offset = int(header_stamp_ns) - int(_toh_ns([packets[0][1]])[0])
    return scan_from_packets(decoder, packets, offset, frame_id)


def make_decoder(config: LidarUdpConfig, skipped: SkipCounter | None = None):
    """The :class:`hw.velodyne.VelodyneDecoder` of a live configuration (every consumer decodes alike)."""
    from hw.velodyne import VelodyneDecoder

    return VelodyneDecoder(config.model, min_range_m=config.min_range_m, max_range_m=config.max_range_m,
                           skipped=skipped, stream="lidar_udp")


class VelodyneUdpDriver:
    """Receive VLP-16 packets, cut them into scans on the host clock. Non-blocking: call :meth:`poll` often.

    clock_ns: the live app's one clock (monotonic by default). on_scan_packets(t_ns, packets): called with the
    packets of every completed scan (the recorder writes them as a VelodyneScan); on_position(t_ns, packet_bytes).
    """

    def __init__(
        self,
        config: LidarUdpConfig | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_scan_packets: Callable[[int, list[tuple[int, bytes]]], None] | None = None,
        on_position: Callable[[int, bytes], None] | None = None,
    ) -> None:
        self.config = config or LidarUdpConfig()
        c = self.config
        self.clock_ns = clock_ns
        self.on_scan_packets = on_scan_packets
        self.on_position = on_position
        self.stats = LidarUdpStats()
        self.decoder = make_decoder(c, self.stats.skipped)
        self._data: socket.socket | None = None
        self._pos: socket.socket | None = None
        self._pending: list[tuple[int, bytes]] = []
        self._last_az: float | None = None
        self._buf = bytearray(2048)
        self.last_scan_arrival_ns: int | None = None
        # the sensor clock (hours unwrapped) onto the receive clock; the newest packet's end on the sensor clock
        self.clock = MinOffsetClock(self.config.drift_ppm)
        self._hours = 0
        self._last_toh: int | None = None
        self._pend_end: int | None = None
        self._last_scan_end_ns: int | None = None

    # ---------------------------------------------------------------- sockets
    def _socket(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            # no SO_REUSEADDR: a second receiver on the port (another driver) would silently take half the packets
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.config.receive_buffer_bytes)
            s.bind((self.config.bind_address, port))
        except OSError as err:
            s.close()
            raise LidarUdpError(f"cannot listen for LIDAR packets on {self.config.bind_address}:{port}: {err}") from err
        s.setblocking(False)
        return s

    def open(self) -> VelodyneUdpDriver:
        c = self.config
        self._data = self._socket(c.data_port)
        if c.position_port is not None:
            try:
                self._pos = self._socket(c.position_port)
            except LidarUdpError:
                self._data.close()
                self._data = None
                raise
        return self

    def close(self) -> None:
        for s in (self._data, self._pos):
            if s is not None:
                s.close()
        self._data = self._pos = None

    def __enter__(self) -> VelodyneUdpDriver:
        return self.open() if self._data is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    def filenos(self) -> list[int]:
        return [s.fileno() for s in (self._data, self._pos) if s is not None]

    @property
    def ports(self) -> tuple[int, int | None]:
        """The bound (data, position) ports (useful when configured as 0 = any)."""
        if self._data is None:
            raise LidarUdpError("LIDAR driver is not open")
        return self._data.getsockname()[1], None if self._pos is None else self._pos.getsockname()[1]

    # ---------------------------------------------------------------- receive
    def _drain(self, sock: socket.socket, max_n: int) -> list[tuple[int, bytes]]:
        out = []
        want = self.config.sensor_address
        for _ in range(max_n):
            try:
                n, addr = sock.recvfrom_into(self._buf)
            except BlockingIOError:
                break
            except OSError as err:
                if err.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                raise LidarUdpError(f"LIDAR socket receive failed: {err}") from err
            t = self.clock_ns()
            if want is not None and addr[0] != want:
                self.stats.foreign_datagrams += 1
                continue
            out.append((t, bytes(self._buf[:n])))
        return out

    def poll(self, max_packets: int = 2000) -> list[LidarScan]:
        """Read every waiting datagram (at most ``max_packets``); return the scans completed by them."""
        return [scan for batch in self.poll_batches(max_packets) if (scan := self.decode(batch)) is not None]

    def poll_batches(self, max_packets: int = 2000) -> list[PacketBatch]:
        """Like :meth:`poll` but without decoding: the packets of each completed rotation (the live app hands them
        to its worker processes, which decode them with :meth:`decode`'s function :func:`scan_from_packets`)."""
        if self._data is None:
            raise LidarUdpError("LIDAR driver is not open")
        if self._pos is not None:
            for t, data in self._drain(self._pos, 64):
                if len(data) != POSITION_PACKET_SIZE:
                    self.stats.wrong_size += 1
                    continue
                self.stats.position_packets += 1
                self._position(t, data)
        return self.add_packets(self._drain(self._data, max_packets))

    def decode(self, batch: PacketBatch) -> LidarScan | None:
        """The scan of a batch on the receive clock (None when it has no point; counted)."""
        scan = scan_from_packets(self.decoder, batch.packets, batch.offset_ns)
        if scan is None:
            self.stats.skipped.skip("lidar_udp", "scans without points")
        return scan

    def _position(self, t: int, data: bytes) -> None:
        from hw.errors import DecodeError
        from hw.velodyne import decode_position_packet

        if self.on_position is not None:
            self.on_position(t, data)
        try:
            self.stats.last_position = decode_position_packet(data)
        except DecodeError:
            self.stats.skipped.skip("lidar_udp", "bad position packets")

    def add_packets(self, packets: Sequence[tuple[int, bytes]]) -> list[PacketBatch]:
        """Feed received (t_ns, datagram) pairs; return the completed rotations. (poll calls this; tests may too.)"""
        scans: list[PacketBatch] = []
        gap_ns = int(self.config.max_gap_s * 1e9)
        for t, data in packets:
            if len(data) != DATA_PACKET_SIZE:
                self.stats.wrong_size += 1
                continue
            st = self.stats
            st.data_packets += 1
            if st.first_packet_ns is None:
                st.first_packet_ns = t
            # first block's azimuth (0.01 deg) decides where rotations wrap
            az = ((data[2] | (data[3] << 8)) / 100.0 - self.config.cut_angle_deg) % 360.0
            if self._pending:
                gap = st.last_packet_ns is not None and t - st.last_packet_ns > gap_ns
                if gap:
                    st.gaps += 1
                if gap or (self._last_az is not None and az < self._last_az - 180.0):
                    scan = self._emit()
                    if scan is not None:
                        scans.append(scan)
            self._pending.append((t, data))
            toh = int.from_bytes(data[1200:1204], "little") * 1000
            if self._last_toh is not None:
                if toh < self._last_toh - _HOUR_NS // 2:
                    self._hours += 1  # the sensor's hour rolled over
                elif toh > self._last_toh + _HOUR_NS // 2:
                    self._hours -= 1  # a late packet from before the rollover
            self._last_toh = toh
            end = self._hours * _HOUR_NS + toh + _VLP16_PACKET_NS
            if self._pend_end is not None and end < self._pend_end - 10**9:
                self.clock.reset()  # the sensor clock jumped back by > 1 s (power cycle, PPS lock)
                self.stats.clock_resets += 1
            self._pend_end = end
            self.clock.update(t, end)
            self._last_az = az
            st.last_packet_ns = t
        return scans

    def watermark_ns(self) -> int | None:
        """Host-clock time up to which LIDAR data has been received (end of the newest packet), or None.

        Every scan emitted later ends after this instant, so a record stamped at or before it can be passed on
        before that scan without breaking the scans-by-end order the localizer needs.
        """
        if self._pend_end is not None and self.clock.offset_ns is not None:
            return self._pend_end + int(round(self.clock.offset_ns))
        return self._last_scan_end_ns

    def _emit(self) -> PacketBatch | None:
        pk, self._pending = self._pending, []
        if not pk or self.clock.offset_ns is None:
            return None
        offset = int(round(self.clock.offset_ns))
        # the offset is on the unwrapped sensor clock; PacketBatch works past the first packet's own hour
        batch = PacketBatch(pk, offset + self._hours_of(pk[0][1]) * _HOUR_NS)
        end_host = self._pend_end + offset if self._pend_end is not None else None
        if self.on_scan_packets is not None:
            self.on_scan_packets(batch.start_ns, pk)
        self.stats.scans += 1
        self.last_scan_arrival_ns = batch.arrival_ns
        self._last_scan_end_ns = end_host
        return batch

    def _hours_of(self, packet: bytes) -> int:
        """Hours (of the unwrapped sensor clock) of a pending packet: the current count, less one if it precedes
        the last rollover."""
        toh = int.from_bytes(packet[1200:1204], "little") * 1000
        if self._last_toh is not None and toh > self._last_toh + _HOUR_NS // 2:
            return self._hours - 1
        return self._hours

    def flush(self) -> list[PacketBatch]:
        """Emit the pending packets as a (partial) rotation."""
        batch = self._emit()
        self._last_az = None
        return [] if batch is None else [batch]


def live_bag_recording(path, lidar: LidarUdpConfig | None = None, **options):
    """Open a bag recorded by the live app (``hw.rosbag.RosbagRecording``) with its ``VelodyneScan`` messages
    decoded onto the live clock through their header stamps (:func:`scan_from_velodyne_message`), so the records
    are the ones the live app processed. Other topics read as usual; ``lidar`` gives the live decoder settings."""
    from hw.rosbag import RosbagRecording

    lidar = lidar or LidarUdpConfig()

    class LiveBagRecording(RosbagRecording):
        def _conv_VelodyneScan(self, topic, msg, _t_rec):  # noqa: N802 - the reader's converter naming
            dec = self._velodyne.get(topic)
            if dec is None:
                dec = self._velodyne[topic] = make_decoder(lidar, self.skipped)
            packets = [(int(p.stamp.sec) * 1_000_000_000 + int(p.stamp.nanosec),
                        np.asarray(p.data, dtype=np.uint8).tobytes()) for p in msg.packets]
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            scan = scan_from_velodyne_message(dec, stamp, packets, msg.header.frame_id or "lidar")
            if scan is None:
                self.skipped.skip(topic, "empty scans")
            return scan

    return LiveBagRecording(path, **options)
