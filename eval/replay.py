"""``saa replay RECORDING --to-live``: stream a recording to this machine's live interfaces in real time.

- LIDAR: VLP-16 data packets as UDP datagrams to ``127.0.0.1`` (data port 2368, position port 8308 by default).
  A ``.pcap`` is sent packet for packet as captured; a recording of point clouds (a simulated or ROS bag) is
  encoded into VLP-16 packets with :func:`hw.velodyne.encode_vlp16_packets`. Each packet leaves at its own time.
- VN-200: binary output packets (:func:`hw.vectornav.encode_binary_packet`: TimeStartup, compensated accel and
  angular rate in the sensor's FRD frame, the attitude quaternion when the record has one; GNSS fixes as a second
  output) written to the master side of a pseudo-terminal whose slave device the live app opens as its serial port.
  Configuration commands the live driver writes are read back and echoed, as the sensor does.

Pacing is real time (``speed`` x), against the monotonic clock; the streamer runs in a thread, stops by itself at
the end of the recording or after ``max_duration_s``, and each stream can be paused (the failsafe tests use that).
"""

from __future__ import annotations

import errno
import heapq
import itertools
import math
import os
import socket
import threading
import time
import tty
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hw.errors import ConfigError, SaaError
from hw.recording import SkipCounter

__all__ = [
    "LiveStreamer",
    "ReplayError",
    "ReplayStats",
    "StreamerProcess",
    "blind_packet",
    "shift_packet_clock",
    "gnss_packet",
    "imu_packet",
    "static_hover_records",
]

_R_FLU_FRD = np.diag([1.0, -1.0, -1.0])
_R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


class ReplayError(SaaError):
    """The recording cannot be streamed (no LIDAR or IMU in it, a port in use, a pty that cannot be made)."""


def _q_wxyz_to_R(q) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _R_to_q_xyzw(R: np.ndarray) -> np.ndarray:
    from hw.bag_writer import quat_wxyz_from_rotation

    w, x, y, z = quat_wxyz_from_rotation(R)
    return np.array([x, y, z, w])


def imu_packet(rec, sensor_t_ns: int) -> bytes:
    """A VN-200 binary packet for an :class:`hw.records.ImuSample` (body FLU, world ENU) at TimeStartup ``sensor_t_ns``."""
    from hw.vectornav import encode_binary_packet

    f = {
        "time.TimeStartup": int(sensor_t_ns),
        "imu.Accel": _R_FLU_FRD @ np.asarray(rec.accel_mps2),
        "imu.AngularRate": _R_FLU_FRD @ np.asarray(rec.gyro_radps),
    }
    if rec.q_wxyz_world_imu is not None:
        # records hold R_enu_flu; the sensor reports R_ned_frd
        R = _R_NED_ENU @ _q_wxyz_to_R(rec.q_wxyz_world_imu) @ _R_FLU_FRD
        f["attitude.Quaternion"] = _R_to_q_xyzw(R)
    return encode_binary_packet(f)


def gnss_packet(rec, sensor_t_ns: int) -> bytes:
    """A VN-200 binary packet for a :class:`hw.records.GnssFix` (3-D fix, ENU covariance -> NED sigmas)."""
    from hw.vectornav import encode_binary_packet

    c = np.asarray(rec.position_covariance_m2)
    sig_ned = np.sqrt(np.clip([c[1, 1], c[0, 0], c[2, 2]], 0.0, None))
    return encode_binary_packet({
        "time.TimeStartup": int(sensor_t_ns),
        "gnss1.Fix": 3,
        "gnss1.PosLla": np.array([rec.lat_deg, rec.lon_deg, rec.alt_m]),
        "gnss1.PosU": sig_ned,
    })


def blind_packet(packet: bytes) -> bytes:
    """The same VLP-16 data packet with every distance zeroed (no returns), headers and timestamp kept."""
    a = np.frombuffer(packet, np.uint8).copy()
    blocks = a[:1200].reshape(12, 100)
    meas = blocks[:, 4:].reshape(12, 32, 3)
    meas[:, :, 0:2] = 0
    blocks[:, 4:] = meas.reshape(12, 96)
    a[:1200] = blocks.reshape(-1)
    return a.tobytes()


def shift_packet_clock(packet: bytes, shift_ns: int, kind: str = "lidar") -> bytes:
    """A Velodyne packet with its microseconds-past-the-hour stamp moved by ``shift_ns`` (data: bytes 1200-1203,
    position: bytes 198-201), wrapping at the hour."""
    at = 1200 if kind == "lidar" else 198
    if len(packet) < at + 4:
        return packet
    toh = int.from_bytes(packet[at:at + 4], "little")
    toh = (toh + shift_ns // 1000) % 3_600_000_000
    return packet[:at] + toh.to_bytes(4, "little") + packet[at + 4:]


def static_hover_records(duration_s: float, seed: int = 0, period_s: float = 1.0,
                         intruder_at_lidar_m: Sequence[float] | None = None) -> Iterator:
    """A static hover over the simulated city, ``duration_s`` long, in time order: no intruder, or with
    ``intruder_at_lidar_m`` a drone hovering still at that position in the LIDAR frame (m).

    One ``period_s`` of the simulator's hover (LIDAR sweeps back to back, IMU, GNSS) is simulated once and repeated
    with shifted stamps: the scene and the pose do not change, so the repetition is seamless and cheap.
    """
    from eval.sim.config import FlightConfig, IntruderConfig
    from eval.sim.flight import simulate_flight
    from hw.records import GnssFix, ImuSample, LidarScan

    hover = None if intruder_at_lidar_m is None else tuple(float(x) for x in intruder_at_lidar_m)
    cfg = FlightConfig(seed=seed, duration_s=period_s, hover_s=period_s + 10.0, intruder=hover is not None,
                       intruder_cfg=IntruderConfig(hover_at_lidar_m=hover))
    base = [r for r in simulate_flight(cfg) if isinstance(r, LidarScan | ImuSample | GnssFix)]
    if not base:
        raise ReplayError("static_hover_records: the simulator produced no records")
    t0 = cfg.start_time_ns
    period_ns = int(round(period_s * 1e9))
    n = int(np.ceil(duration_s / period_s))
    for k in range(n):
        dt = k * period_ns
        for r in base:
            t = r.t_ns + dt
            if t - t0 >= duration_s * 1e9:
                return
            if isinstance(r, LidarScan):
                yield LidarScan(t, r.points_xyz, r.t_offset_ns, r.intensity, r.ring, r.frame_id)
            elif isinstance(r, ImuSample):
                yield ImuSample(t, r.accel_mps2, r.gyro_radps, r.q_wxyz_world_imu, r.frame_id)
            else:
                yield GnssFix(t, r.lat_deg, r.lon_deg, r.alt_m, r.position_covariance_m2, r.status, r.frame_id)


@dataclass
class ReplayStats:
    """What was sent."""

    lidar_packets: int = 0
    position_packets: int = 0
    imu_packets: int = 0
    gnss_packets: int = 0
    paused_lidar_packets: int = 0
    paused_imu_packets: int = 0
    pty_bytes_dropped: int = 0
    scans_encoded: int = 0
    encode_errors: int = 0
    late_s_max: float = 0.0
    schedule_resets: int = 0
    commands_received: list[bytes] = field(default_factory=list)
    t_first_sent: float | None = None
    t_last_sent: float | None = None
    skipped: SkipCounter = field(default_factory=SkipCounter)  # damage in the source, counted and not sent


class LiveStreamer:
    """Stream records (or raw pcap datagrams) to the live interfaces. Use as a context manager.

    source: a recording path (anything :func:`hw.recording.open_recording` reads, or a ``.pcap``), an iterable
        of records already in time order, or ``{"static_hover_s": D, "seed": k}`` (optionally
        ``"intruder_at_lidar_m": (x, y, z)``) for :func:`static_hover_records`.
    lidar_port / position_port: UDP destination ports on ``host`` (127.0.0.1).
    vn: True makes a pseudo-terminal (``vn_device`` is its slave path); False sends no IMU.
    speed: 1.0 = real time. max_duration_s: stop after this much recording time. max_late_s: when this process was
        stalled longer than this, the schedule moves on instead of bursting the backlog out.
    """

    def __init__(
        self,
        source: str | Path | Iterable,
        *,
        host: str = "127.0.0.1",
        lidar_port: int = 2368,
        position_port: int | None = 8308,
        vn: bool = True,
        speed: float = 1.0,
        max_duration_s: float | None = None,
        start_delay_s: float = 0.0,
        echo_commands: bool = True,
        max_late_s: float = 0.2,
    ) -> None:
        if not speed > 0:
            raise ConfigError(f"replay speed must be positive, got {speed}")
        # checked here, not at the first sendto() (OverflowError, EINVAL) or in the schedule (NaN, a wait for ever)
        for what, port in (("lidar port", lidar_port), ("position port", position_port)):
            if port is not None and not 1 <= port <= 65535:
                raise ConfigError(f"replay {what}: expected a UDP port in 1..65535, got {port}")
        if not (math.isfinite(start_delay_s) and start_delay_s >= 0):
            raise ConfigError(f"replay start delay: expected a finite number of seconds >= 0, got {start_delay_s}")
        if max_duration_s is not None and not (math.isfinite(max_duration_s) and max_duration_s > 0):
            raise ConfigError(f"replay duration: expected a finite number of seconds > 0, got {max_duration_s}")
        if host not in ("127.0.0.1", "localhost", "::1") and not host.startswith("127."):
            raise ConfigError(f"replay sends to this machine only (loopback), not to {host!r}")
        self.source = source
        self.host, self.lidar_port, self.position_port = host, lidar_port, position_port
        self.speed = float(speed)
        self.max_duration_s = max_duration_s
        self.start_delay_s = float(start_delay_s)
        self.echo_commands = echo_commands
        self.max_late_s = float(max_late_s)
        self.stats = ReplayStats()
        self.paused: set[str] = set()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._master = self._slave = None
        self.vn_device: str | None = None
        if vn:
            self._master, self._slave = os.openpty()
            tty.setraw(self._master)
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.vn_device = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None
        self.done = threading.Event()
        self._cmd_buf = b""
        self._shift_ns = 0

    # ------------------------------------------------------------------ control
    def pause(self, stream: str) -> None:
        """Stop sending 'lidar' or 'imu' (records still pass by in time, unsent: a silent sensor), or send LIDAR
        packets without returns ('lidar_returns': a blinded sensor, alive but seeing nothing)."""
        if stream not in ("lidar", "imu", "lidar_returns"):
            raise ConfigError(f"pause: stream must be 'lidar', 'imu' or 'lidar_returns', got {stream!r}")
        self.paused.add(stream)

    def resume(self, stream: str) -> None:
        self.paused.discard(stream)

    def start(self) -> LiveStreamer:
        self._thread = threading.Thread(target=self._run_guarded, name="replay", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3.0)

    def close(self) -> None:
        self.stop()
        self._sock.close()
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self) -> LiveStreamer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.done.wait(timeout_s)

    # --------------------------------------------------------------- sources
    def _events(self) -> Iterator[tuple[int, str, object]]:
        """(t_ns, kind, payload) in time order: 'lidar'/'pos' datagrams, 'imu'/'gnss' records."""
        src = self.source
        if isinstance(src, str | Path) and Path(src).suffix.lower() in (".pcap", ".pcapng"):
            from hw.pcap import iter_udp
            from hw.recording import drop_stamp_glitches

            # a capture time thrown far off would hold the schedule for hours (or send everything at once)
            sk = self.stats.skipped
            for d in drop_stamp_glitches(iter_udp(Path(src), sk), lambda d: d.host_t_ns, sk, "pcap", "datagrams"):
                if d.dst_port == 2368:
                    yield d.host_t_ns, "lidar", d.payload
                elif d.dst_port == 8308:
                    yield d.host_t_ns, "pos", d.payload
            return
        if isinstance(src, dict):  # {"static_hover_s": D, "seed": k, ...}: picklable for StreamerProcess
            records: Iterable = static_hover_records(float(src["static_hover_s"]), int(src.get("seed", 0)),
                                                     intruder_at_lidar_m=src.get("intruder_at_lidar_m"))
        elif isinstance(src, str | Path):
            from hw.recording import open_recording

            records = open_recording(src, kinds=["lidar", "imu", "gnss"])
            self.stats.skipped = records.skipped  # the reader counts as it goes
        else:
            records = src
        # scans are stamped at their start and expand into packets spread over the sweep: merge by packet time
        counter = itertools.count()
        heap: list = []
        for r in records:
            kind = type(r).__name__
            if kind == "LidarScan":
                for t, pk in self._encode(r):
                    heapq.heappush(heap, (t, next(counter), "lidar", pk))
            elif kind == "ImuSample":
                heapq.heappush(heap, (r.t_ns, next(counter), "imu", r))
            elif kind == "GnssFix":
                heapq.heappush(heap, (r.t_ns, next(counter), "gnss", r))
            # everything stamped before this record's time is final (a later scan starts later)
            while heap and heap[0][0] <= r.t_ns:
                t, _, k, p = heapq.heappop(heap)
                yield t, k, p
        while heap:
            t, _, k, p = heapq.heappop(heap)
            yield t, k, p

    def _encode(self, scan) -> list[tuple[int, bytes]]:
        from hw.errors import RecordError
        from hw.velodyne import encode_vlp16_packets

        try:
            pk = encode_vlp16_packets(scan, drop_collisions=True)
        except RecordError:
            self.stats.encode_errors += 1
            return []
        self.stats.scans_encoded += 1
        return pk

    # ------------------------------------------------------------------- loop
    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as err:  # surfaced to the caller through .error
            self.error = err
        finally:
            self.done.set()

    def run(self) -> ReplayStats:
        """Stream in the calling thread until the end (or stop()); returns the stats."""
        t0_rec: int | None = None
        wall0 = time.monotonic() + self.start_delay_s
        sensor0: int | None = None
        for t, kind, payload in self._events():
            if self._stop.is_set():
                break
            if t0_rec is None:
                t0_rec = t
                sensor0 = t
            rel_s = (t - t0_rec) * 1e-9
            if self.max_duration_s is not None and rel_s > self.max_duration_s:
                break
            due = wall0 + rel_s / self.speed
            while True:
                self._service_pty()
                rest = due - time.monotonic()
                if rest <= 0 or self._stop.is_set():
                    break
                time.sleep(min(rest, 0.002))
            late = time.monotonic() - due
            self.stats.late_s_max = max(self.stats.late_s_max, late)
            if late > self.max_late_s:
                # a real sensor never bursts: after a stall of this process, drop the schedule debt, and move the
                # sensors' own clocks on with it (a real sensor's clock runs on through a stall of its receiver)
                wall0 += late
                self._shift_ns += int(late * self.speed * 1e9)
                self.stats.schedule_resets += 1
            self._send(kind, payload, t - sensor0 + 1_000_000_000 + self._shift_ns)
        self._service_pty()
        return self.stats

    def _send(self, kind: str, payload, sensor_t_ns: int) -> None:
        st = self.stats
        now = time.monotonic()
        if kind in ("lidar", "pos"):
            if "lidar" in self.paused:
                st.paused_lidar_packets += 1
                return
            port = self.lidar_port if kind == "lidar" else self.position_port
            if port is None:
                return
            if kind == "lidar" and "lidar_returns" in self.paused:
                payload = blind_packet(payload)
            if self._shift_ns:
                payload = shift_packet_clock(payload, self._shift_ns, kind)
            self._sock.sendto(payload, (self.host, port))
            if kind == "lidar":
                st.lidar_packets += 1
            else:
                st.position_packets += 1
        elif kind in ("imu", "gnss"):
            if self._master is None:
                return
            if "imu" in self.paused:
                st.paused_imu_packets += 1
                return
            data = imu_packet(payload, sensor_t_ns) if kind == "imu" else gnss_packet(payload, sensor_t_ns)
            self._write_pty(data)
            if kind == "imu":
                st.imu_packets += 1
            else:
                st.gnss_packets += 1
        st.t_first_sent = now if st.t_first_sent is None else st.t_first_sent
        st.t_last_sent = now

    def _write_pty(self, data: bytes) -> None:
        try:
            n = os.write(self._master, data)
        except OSError as err:
            if err.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                n = 0  # nobody reads the line: the bytes are lost, as on a real serial port
            else:
                raise
        if n < len(data):
            self.stats.pty_bytes_dropped += len(data) - n

    def _service_pty(self) -> None:
        """Read what the live driver wrote (configuration commands) and echo each command, like the sensor."""
        if self._master is None:
            return
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, OSError):
            return
        self._cmd_buf += data
        while b"\n" in self._cmd_buf:
            line, self._cmd_buf = self._cmd_buf.split(b"\n", 1)
            line = line.strip()
            if not line:
                continue
            self.stats.commands_received.append(line)
            if self.echo_commands and line.startswith(b"$VNWRG"):
                self._write_pty(line + b"\r\n")


def duration_s(path: str | Path) -> float | None:
    """Span of a recording in seconds (first to last record), for progress display; None when unknown."""
    try:
        from hw.recording import open_recording

        with open_recording(path, kinds=["imu"]) as rec:
            first = last = None
            for r in rec:
                first = r.t_ns if first is None else first
                last = r.t_ns
            return None if first is None else (last - first) * 1e-9
    except SaaError:
        return None



def _streamer_proc(source, kwargs: dict, conn) -> None:
    """Child process body of :class:`StreamerProcess`: stream, obey pause/resume/stop, report stats at the end."""
    st = LiveStreamer(source, **kwargs)
    try:
        conn.send(("ready", st.vn_device))
        st.start()
        while not st.done.is_set():
            if conn.poll(0.01):
                cmd, arg = conn.recv()
                if cmd == "pause":
                    st.pause(arg)
                elif cmd == "resume":
                    st.resume(arg)
                elif cmd == "stop":
                    st.stop()
                    break
        st.done.wait(3.0)
        s = st.stats
        conn.send(("done", None if st.error is None else repr(st.error), {
            "lidar_packets": s.lidar_packets, "imu_packets": s.imu_packets, "gnss_packets": s.gnss_packets,
            "scans_encoded": s.scans_encoded, "encode_errors": s.encode_errors, "late_s_max": s.late_s_max,
            "schedule_resets": s.schedule_resets,
            "pty_bytes_dropped": s.pty_bytes_dropped, "commands_received": [c.decode() for c in s.commands_received],
            "skipped": s.skipped.summary(),
        }))
    finally:
        st.close()


class StreamerProcess:
    """A :class:`LiveStreamer` in its own process (so that it does not compete with the live loop for Python's
    lock). ``vn_device`` is known after ``start()``; ``pause``/``resume``/``stop`` reach it through a pipe."""

    def __init__(self, source, **kwargs) -> None:
        ctx = __import__("multiprocessing").get_context("spawn")
        self._conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_streamer_proc, args=(str(source) if isinstance(source, Path) else source,
                                                             kwargs, child), name="saa-replay", daemon=True)
        self.vn_device: str | None = None
        self.result: dict | None = None
        self.error: str | None = None

    def start(self, timeout_s: float = 30.0) -> StreamerProcess:
        self.proc.start()
        if not self._conn.poll(timeout_s):
            raise ReplayError(f"replay process did not start within {timeout_s:g} s")
        tag, dev = self._conn.recv()
        self.vn_device = dev
        return self

    def pause(self, stream: str) -> None:
        self._conn.send(("pause", stream))

    def resume(self, stream: str) -> None:
        self._conn.send(("resume", stream))

    def finish(self, timeout_s: float = 5.0) -> dict | None:
        """Stop streaming and collect the stats (None if the process did not answer)."""
        try:
            self._conn.send(("stop", None))
        except (BrokenPipeError, OSError):
            pass
        if self._conn.poll(timeout_s):
            _, self.error, self.result = self._conn.recv()
        self.proc.join(timeout=timeout_s)
        if self.proc.is_alive():
            self.proc.terminate()  # our own child, by handle
            self.proc.join(timeout=1.0)
        return self.result

    def wait_done(self, timeout_s: float) -> dict | None:
        """Wait for the end of the recording (the process reports and exits)."""
        if self._conn.poll(timeout_s):
            _, self.error, self.result = self._conn.recv()
            self.proc.join(timeout=5.0)
        return self.result
