"""Live VectorNav VN-200 over a serial port (pyserial): configure its binary output, parse, restamp, watch the rate.

- Configuration (``configure=True``): ASCII asynchronous output off (register 6 = 0), then binary output 1
  (register 75) with the IMU fields at ``rate_hz`` and binary output 2 (register 76) with the GNSS fields at
  ``gnss_rate_hz``, each command built by :func:`hw.vectornav.binary_output_command`. The sensor's replies
  (``$VNWRG,...`` or ``$VNERR,...``) are read for ``ack_timeout_s``; a ``$VNERR`` raises, silence is counted.
- Parsing: :class:`hw.vectornav.VnBinaryParser` resynchronises after a bad CRC or a partial frame by searching for
  the next sync byte; its counters are exposed in :class:`VnSerialStats`.
- Clock: packets carry the sensor's TimeStartup (ns since power-up). They are moved onto the live app's clock
  (monotonic by default) with the smallest (receive time - sensor time) seen, which is the least delayed packet; the
  minimum leaks upwards by ``drift_ppm`` so that the two crystals' drift is followed. A TimeStartup going backwards
  (the sensor restarted) resets the alignment.
- Rate and gaps: from consecutive IMU sensor times; an interval above ``gap_factor`` output periods is a gap, and
  the packets missing in it are counted.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from pydantic import Field, model_validator

from hw.config_base import StrictConfig
from hw.errors import ConfigError, ReaderError
from hw.recording import SkipCounter
from hw.records import GnssFix, ImuSample, Record

__all__ = ["VnSerialConfig", "VnSerialDriver", "VnSerialError", "VnSerialStats", "packet_bytes"]

DEFAULT_IMU_GROUPS = {"time": ["TimeStartup"], "imu": ["Accel", "AngularRate"], "attitude": ["Quaternion"]}
DEFAULT_GNSS_GROUPS = {"time": ["TimeStartup"], "gnss1": ["Fix", "PosLla", "PosU"]}


class VnSerialError(ReaderError):
    """The VN-200 serial port could not be opened, configured or read."""


def _group_fields(gname: str) -> dict | None:
    """Field name -> field of the VectorNav binary group ``gname``; None for an unknown group."""
    from hw.vectornav import GROUPS

    for name, fields in GROUPS:
        if name == gname:
            return {fd.name: fd for fd in fields.values()}
    return None


def packet_bytes(groups: dict[str, list[str]]) -> int:
    """Size on the wire (bytes) of a binary packet with these fixed-size fields."""
    import struct

    n = 2 + 2  # sync + group byte, CRC
    for gname, names in groups.items():
        table = _group_fields(gname)
        if table is None:
            raise ConfigError(f"unknown VectorNav group {gname!r}")
        n += 2
        for name in names:
            if name not in table or not table[name].fmt:
                raise ConfigError(f"unknown or variable-length VectorNav field {gname}.{name}")
            n += struct.calcsize("<" + table[name].fmt)
    return n


def _output_keys(groups: dict[str, list[str]]) -> set[str]:
    """The 'group.Name' keys a packet of these groups decodes to (a compound field gives its parts)."""
    keys: set[str] = set()
    for gname, names in groups.items():
        table = _group_fields(gname) or {}  # an unknown group: packet_bytes names it
        for fd in (table[n] for n in names if n in table):
            if fd.parts:
                keys.update(f"{gname}.{p}" for p, _, _ in fd.parts)
            else:
                keys.add(f"{gname}.{fd.name}")
    return keys


def _missing_for_driver(groups: dict[str, list[str]], imu_source: str | None) -> list[str]:
    """What an output lacks for the driver to make records of it: a time field, and an accelerometer and gyro
    pair (IMU output, ``imu_source`` given) or a GNSS position (GNSS output)."""
    from hw.vectornav import TIME_KEYS, imu_pairs

    keys = _output_keys(groups)
    missing = []
    if not keys & set(TIME_KEYS):
        missing.append("a time field (time.TimeStartup, the driver's clock)")
    if imu_source is not None:
        pairs = imu_pairs(imu_source)
        if not any(a in keys and g in keys for a, g in pairs):
            missing.append(f"an accelerometer and gyro pair for imu_source {imu_source!r} (" +
                           ", ".join(f"{a}+{g.split('.')[1]}" for a, g in pairs) + ")")
    elif not keys & {"gnss1.PosLla", "gnss2.PosLla"}:
        missing.append("a GNSS position (gnss1.PosLla)")
    return missing


class VnSerialConfig(StrictConfig):
    """The VN-200's serial port and binary outputs."""

    port: str = "/dev/ttyUSB0"
    baud: int = Field(230400, gt=0, description="the sensor's configured baud rate (register 5)")
    configure: bool = True
    rate_hz: float = Field(200.0, gt=0.0)
    imu_rate_hz: float = Field(800.0, gt=0.0, description="the sensor's internal IMU rate (VN-200: 800 Hz)")
    imu_groups: dict[str, list[str]] = Field(default_factory=lambda: {k: list(v) for k, v in DEFAULT_IMU_GROUPS.items()})
    gnss_rate_hz: float | None = Field(5.0, gt=0.0, description="None: no GNSS output")
    gnss_groups: dict[str, list[str]] = Field(default_factory=lambda: {k: list(v) for k, v in DEFAULT_GNSS_GROUPS.items()})
    serial_port_number: int = Field(1, ge=1, le=2, description="which of the sensor's ports this cable is")
    imu_source: str = "compensated"
    gap_factor: float = Field(2.5, gt=1.0, description="an interval above this many periods is a gap")
    drift_ppm: float = Field(100.0, ge=0.0, description="how fast the clock alignment may follow drift")
    ack_timeout_s: float = Field(0.3, ge=0.0)
    read_chunk: int = Field(4096, ge=64)

    @model_validator(mode="after")
    def _bandwidth(self) -> VnSerialConfig:
        # 10 bits per byte (8N1): the outputs must fit the line or the sensor silently drops packets
        bps = packet_bytes(self.imu_groups) * self.rate_hz
        if self.gnss_rate_hz is not None:
            bps += packet_bytes(self.gnss_groups) * self.gnss_rate_hz
        if bps * 10 > 0.9 * self.baud:
            raise ValueError(
                f"binary outputs need {bps * 10:.0f} bit/s, more than 90% of {self.baud} baud: raise the baud rate "
                "or lower rate_hz"
            )
        return self

    @model_validator(mode="after")
    def _outputs_carry_what_the_driver_reads(self) -> VnSerialConfig:
        # A groups mapping given in a config replaces the default whole (a register's content is what is listed,
        # so a group can be left out); one that lost the time or the IMU fields would stream packets that make no
        # record, which the live app would only see as a silent IMU.
        outputs = [("imu_groups", self.imu_groups, self.imu_source, DEFAULT_IMU_GROUPS)]
        if self.gnss_rate_hz is not None:
            outputs.append(("gnss_groups", self.gnss_groups, None, DEFAULT_GNSS_GROUPS))
        for name, groups, source, default in outputs:
            missing = _missing_for_driver(groups, source)
            if missing:
                raise ValueError(
                    f"{name} lacks {' and '.join(missing)}; a groups mapping replaces the default whole, so list "
                    f"every group (default: {default})"
                )
        return self


@dataclass
class VnSerialStats:
    """Counters of the live stream."""

    bytes_read: int = 0
    packets: int = 0
    imu_samples: int = 0
    gnss_fixes: int = 0
    gaps: int = 0
    missing_packets: int = 0
    sensor_restarts: int = 0
    acks: int = 0
    ack_timeouts: int = 0
    last_sample_ns: int | None = None
    skipped: SkipCounter = field(default_factory=SkipCounter)
    _recent: deque = field(default_factory=lambda: deque(maxlen=400), repr=False)

    def rate_hz(self) -> float:
        """IMU output rate over the recent samples (sensor clock), Hz."""
        if len(self._recent) < 2:
            return 0.0
        span = (self._recent[-1] - self._recent[0]) * 1e-9
        return (len(self._recent) - 1) / span if span > 0 else 0.0


class VnSerialDriver:
    """Read a VN-200 on a serial port (non-blocking). :meth:`poll` returns the records on the live clock.

    on_bytes(t_ns, data): every chunk read (the recorder may keep the raw stream); records are returned by poll.
    """

    def __init__(
        self,
        config: VnSerialConfig | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_bytes: Callable[[int, bytes], None] | None = None,
    ) -> None:
        from hw.vectornav import VnBinaryParser

        self.config = config or VnSerialConfig()
        self.clock_ns = clock_ns
        self.on_bytes = on_bytes
        self.parser = VnBinaryParser()
        self.stats = VnSerialStats()
        self._serial = None
        from hw.lidar_udp import MinOffsetClock

        self.clock = MinOffsetClock(self.config.drift_ppm)
        self._last_sensor_ns: int | None = None
        self._last_imu_sensor_ns: int | None = None

    # --------------------------------------------------------------- port
    def open(self) -> VnSerialDriver:
        import serial

        c = self.config
        try:
            self._serial = serial.Serial(c.port, c.baud, timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as err:
            raise VnSerialError(f"cannot open VN-200 serial port {c.port} at {c.baud} baud: {err}") from err
        if c.configure:
            self.configure()
        return self

    def close(self) -> None:
        if self._serial is not None:
            self._serial.close()
            self._serial = None

    def __enter__(self) -> VnSerialDriver:
        return self.open() if self._serial is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    def fileno(self) -> int | None:
        return None if self._serial is None else self._serial.fileno()

    def commands(self) -> list[bytes]:
        """The configuration commands, in the order sent."""
        from hw.vectornav import ascii_checksum, binary_output_command

        c = self.config
        body = "VNWRG,06,0"
        out = [f"${body}*{ascii_checksum(body):02X}\r\n".encode("ascii")]
        out.append(binary_output_command(c.imu_groups, c.rate_hz, c.imu_rate_hz, c.serial_port_number, 75))
        if c.gnss_rate_hz is not None:
            out.append(binary_output_command(c.gnss_groups, c.gnss_rate_hz, c.imu_rate_hz, c.serial_port_number, 76))
        return out

    def configure(self) -> None:
        """Send the configuration; read each reply for ``ack_timeout_s`` (a $VNERR raises VnSerialError)."""
        import serial

        ser = self._serial
        if ser is None:
            raise VnSerialError("VN-200 port is not open")
        for cmd in self.commands():
            try:
                ser.write(cmd)
                ser.flush()
            except (serial.SerialException, OSError) as err:
                raise VnSerialError(f"{self.config.port}: cannot write {cmd[:20]!r}: {err}") from err
            reply = self._read_reply(cmd[1:6])
            if reply is None:
                self.stats.ack_timeouts += 1
            elif reply.startswith(b"$VNERR"):
                raise VnSerialError(f"{self.config.port}: the sensor refused {cmd.strip().decode()}: {reply.decode()}")
            else:
                self.stats.acks += 1

    def _read_reply(self, prefix: bytes) -> bytes | None:
        """Wait up to ack_timeout_s for a $VNWRG/$VNERR line; bytes around it are fed to the binary parser."""
        t_end = time.monotonic() + self.config.ack_timeout_s
        buf = b""
        while time.monotonic() < t_end:
            chunk = self._serial.read(256)
            if chunk:
                buf += chunk
                for tag in (b"$" + prefix, b"$VNERR"):
                    i = buf.find(tag)
                    j = buf.find(b"\n", i) if i >= 0 else -1
                    if i >= 0 and j >= 0:
                        self._feed(self.clock_ns(), buf[:i] + buf[j + 1 :])
                        return buf[i:j].strip()
            else:
                time.sleep(0.002)
        if buf:
            self._feed(self.clock_ns(), buf)
        return None

    # -------------------------------------------------------------- receive
    def poll(self) -> list[tuple[str, Record]]:
        """Read what is waiting; return (stream, record) pairs ('imu', ImuSample) / ('gnss1', GnssFix)."""
        import serial

        if self._serial is None:
            raise VnSerialError("VN-200 port is not open")
        out: list[tuple[str, Record]] = []
        for _ in range(64):
            try:
                data = self._serial.read(self.config.read_chunk)
            except (serial.SerialException, OSError) as err:
                raise VnSerialError(f"{self.config.port}: read failed: {err}") from err
            if not data:
                break
            out.extend(self._feed(self.clock_ns(), data))
            if len(data) < self.config.read_chunk:
                break
        return out

    def feed(self, t_ns: int, data: bytes) -> list[tuple[str, Record]]:
        """Bytes received at ``t_ns`` (poll() calls this; tests may too) -> records on the live clock."""
        return self._feed(t_ns, data)

    def _align(self, t_recv_ns: int, t_sensor_ns: int) -> int:
        return t_sensor_ns + self.clock.update(t_recv_ns, t_sensor_ns)

    def _feed(self, t_ns: int, data: bytes) -> list[tuple[str, Record]]:
        from hw.errors import DecodeError
        from hw.vectornav import packet_to_records

        st = self.stats
        st.bytes_read += len(data)
        if self.on_bytes is not None:
            self.on_bytes(t_ns, data)
        out: list[tuple[str, Record]] = []
        for pkt in self.parser.feed(data):
            st.packets += 1
            ts = pkt.t_ns
            if ts is None:
                st.skipped.skip("vn200", "packets without a time field")
                continue
            if self._last_sensor_ns is not None and ts < self._last_sensor_ns - 1_000_000_000:
                # TimeStartup went back by more than a second: the sensor restarted, the old alignment is void
                st.sensor_restarts += 1
                self.clock.reset()
                self._last_imu_sensor_ns = None
            self._last_sensor_ns = ts
            t_live = self._align(t_ns, ts)
            try:
                recs = packet_to_records(pkt, self.config.imu_source, st.skipped)
            except (DecodeError, ValueError) as err:
                st.skipped.skip("vn200", f"packets with invalid values ({type(err).__name__})")
                continue
            for stream, rec in recs:
                if isinstance(rec, ImuSample):
                    self._rate(ts)
                    rec = ImuSample(t_live, rec.accel_mps2, rec.gyro_radps, rec.q_wxyz_world_imu, rec.frame_id)
                    st.imu_samples += 1
                    st.last_sample_ns = t_live
                elif isinstance(rec, GnssFix):
                    rec = GnssFix(t_live, rec.lat_deg, rec.lon_deg, rec.alt_m, rec.position_covariance_m2,
                                  rec.status, rec.frame_id)
                    st.gnss_fixes += 1
                out.append((stream, rec))
        return out

    def _rate(self, ts: int) -> None:
        st = self.stats
        period_ns = 1e9 / self.config.rate_hz
        if self._last_imu_sensor_ns is not None:
            dt = ts - self._last_imu_sensor_ns
            if dt > self.config.gap_factor * period_ns:
                st.gaps += 1
                st.missing_packets += max(0, int(round(dt / period_ns)) - 1)
        self._last_imu_sensor_ns = ts
        st._recent.append(ts)

    @property
    def parser_counters(self) -> dict[str, int]:
        p = self.parser
        return {"packets": p.packets, "crc_errors": p.crc_errors, "resyncs": p.resyncs,
                "bytes_skipped": p.bytes_skipped, "bad_values": p.bad_values}
