"""The live companion-computer app: sensors -> localizer -> perception (+ camera confirmation) -> tracker -> guidance ->
supervisor -> MAVLink.

Processes and clock. Everything is stamped on one clock, ``time.monotonic_ns`` (system-wide, so the worker
processes share it); the sensors' own clocks are mapped onto it by the drivers (``hw.lidar_udp.MinOffsetClock``).
When a worker is behind real time (more than ``max_nav_backlog`` / ``max_perception_backlog`` scans waiting) new
scans are skipped for it, counted, and (for the localizer) logged in the recording, so that lag cannot grow. The
main process runs a single-threaded loop that never waits on computation: it polls the sensor drivers (VLP-16 UDP, VN-200 serial, camera), the MAVLink link and two worker processes, and sends a setpoint
every ``1 / setpoint_rate_hz`` and as soon as perception has finished a scan. The localizer (KISS-ICP + GTSAM,
the slow part) and perception + tracking run in their own processes, because both hold Python's lock for most of
their work and would otherwise stall the setpoint stream; the recording is written by a thread (``_Recorder``), the
loop only enqueues.

Latency. A scan's latency is from the arrival of its last packet to the first setpoint sent after its result
reached the loop: perception's (detector + tracker), or the localizer's when perception is off. Perception is given
the newest navigation state carried to the scan's end at its velocity (``_pose_at``), so it never waits for the
localizer to finish that scan, and its result triggers a setpoint at once. ``LiveReport`` keeps the latencies, the
part after the worker's result, and the loop's busy time per iteration (wall and CPU); ``saa bench live`` prints them.

Camera. With ``live.camera`` and ``live.pipeline.camera_confirm`` (the default), the loop passes every camera frame
of ``rig.camera``'s calibrated size, with the body pose carried to its stamp, to the perception worker, which runs
the same chain as the offline ``track_flight`` (:class:`PerceptionWork`: detector, delayed static map, tracker, and
the camera confirmation of each detection against its nearest frame). Frames of another size, before the first
navigation state or beyond ``max_camera_backlog`` waiting are counted and skipped (``LiveReport``). A 720p frame
costs the queue's feeder thread about 4.5 ms to pickle, about 2 % of the loop at the camera's default 5 Hz.

Ordering for the localizer. A scan is stamped with its first point but complete only at its end; the localizer
processes a scan when the IMU passes its end. Scans are passed on when complete and IMU samples are held back while
they are newer than the LIDAR data received so far (the LIDAR driver's watermark), so the localizer always sees a
scan before any IMU sample later than its end, as it would reading the recording in time order. Under load an IMU
sample can still be released (after ``imu_hold_max_s``) before the scan it follows; the exact order the localizer
saw is logged (``/saa/nav_feed``: per localized scan, the newest IMU stamp handed over before it), and
:func:`live_nav_inputs` replays a recording in that order, so an offline run reproduces the live estimate exactly.

Recording. Every raw input and every setpoint goes into a ROS 2 bag (``hw.bag_writer.BagWriter``, crash-safe to
``durable_every_s``): LIDAR packets as ``velodyne_msgs/VelodyneScan`` (one message per live scan, packets stamped
with their receive time, the header with the host-clock start of the scan: ``hw.lidar_udp.live_bag_recording``
reads the scans back exactly as the live app decoded them),
IMU and GNSS as ``sensor_msgs``, camera frames, MAVLink telemetry and setpoints as JSON strings, plus the
localizer's per-scan states, tracks and supervisor events. The run folder gets the configuration used
(``config.yaml``: the whole root configuration, so ``saa eval-traj --config`` replays with the same one).
"""

from __future__ import annotations

import gc
import heapq
import math
import multiprocessing as mp
import os
import queue
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eval.config import LiveConfig, SaaConfig
from hw.errors import ConfigError, SaaError
from hw.mavlink import AttitudeTelemetry, BootClockMap, MavlinkConfig
from saa_guidance.frames import HeadingAlignment

__all__ = ["LiveApp", "LiveConfig", "LiveError", "LiveReport", "SaaConfig", "TOPICS", "live_nav_inputs"]

TOPICS = {
    "lidar": "/velodyne_packets",
    "lidar_position": "/velodyne_position",
    "imu": "/imu/data",
    "gnss": "/gnss/fix",
    "camera": "/camera/image_raw",
    "telemetry": "/mavlink/telemetry",
    "setpoint": "/saa/setpoints",
    "events": "/saa/events",
    "nav": "/saa/nav",
    "nav_feed": "/saa/nav_feed",
    "tracks": "/saa/tracks",
}


class LiveError(SaaError):
    """The live app could not start or a part of it failed."""


# ------------------------------------------------------------------------------------------------ worker processes

def _work_items(inq, parent_pid: int):
    """Items from a worker's input queue until the ``None`` sentinel, or until the parent process is gone."""
    while True:
        try:
            item = inq.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent_pid:
                return
            continue
        if item is None:
            return
        yield item

def _worker_main(kind: str, cfg_json: str, inq, outq, parent_pid: int) -> None:
    """Body of a worker process: ``nav`` (the localizer) or ``perception`` (detector + tracker). Records come in
    through ``inq`` (a queue), results go out through ``outq`` (the sending end of a pipe)."""
    try:
        cfg = SaaConfig.model_validate_json(cfg_json)
        if kind == "nav":
            from hw.lidar_udp import make_decoder, scan_from_packets
            from saa_nav.localizer import Localizer

            decoder = make_decoder(cfg.live.lidar)
            loc = Localizer(cfg.nav, mode=cfg.live.pipeline.nav_mode)
            imu_every_ns = int(1e9 / cfg.live.pipeline.imu_output_hz)
            last_imu_out = -(1 << 62)
            outq.send(("ready", kind))
            for item in _work_items(inq, parent_pid):
                rec, arrival_ns = item
                t_start, cpu0 = time.monotonic_ns(), time.process_time_ns()
                out = []
                try:
                    if isinstance(rec, tuple):  # a rotation's (packets, clock offset): decoded here, off the loop
                        rec = scan_from_packets(decoder, rec[0], rec[1])
                    states = loc.process(rec) if rec is not None else []
                except SaaError as err:  # one record it cannot use: report it and go on
                    outq.send(("warn", kind, f"{type(err).__name__}: {err}"))
                    states = []
                for s in states:
                    if s.kind == "imu":
                        if s.t_ns - last_imu_out < imu_every_ns:
                            continue
                        last_imu_out = s.t_ns
                    out.append(s)
                is_scan = arrival_ns is not None
                if out or is_scan:
                    outq.send(("nav", out, is_scan, arrival_ns, time.monotonic_ns(), t_start,
                               time.process_time_ns() - cpu0))
        elif kind == "perception":
            from hw.lidar_udp import make_decoder, scan_from_packets

            decoder = make_decoder(cfg.live.lidar)
            work = PerceptionWork(cfg)
            outq.send(("ready", kind))
            for item in _work_items(inq, parent_pid):
                if item[0] == "frame":  # a camera frame and the body pose at its stamp
                    try:
                        work.frame(item[1], item[2])
                    except SaaError as err:
                        if work.camera_counts["frame_errors"] == 1:  # the first one is reported, the rest counted
                            outq.send(("warn", kind, f"camera frames not used: {type(err).__name__}: {err}"))
                    continue
                (packets, offset_ns), T_world_lidar, pose_cov, arrival_ns = item
                t_start, cpu0 = time.monotonic_ns(), time.process_time_ns()
                scan = scan_from_packets(decoder, packets, offset_ns)
                try:
                    if scan is None:
                        raise LiveError("a rotation without any LIDAR return")
                    tracks, n_det = work.scan(scan, T_world_lidar, pose_cov)
                except SaaError as err:
                    outq.send(("warn", kind, f"{type(err).__name__}: {err}"))
                    outq.send(("tracks", None, None, None, 0, time.monotonic_ns(), t_start, 0,
                               dict(work.camera_counts)))  # frees its slot
                    continue
                outq.send(("tracks", scan.t_end_ns, arrival_ns, tracks, n_det, time.monotonic_ns(), t_start,
                           time.process_time_ns() - cpu0, dict(work.camera_counts)))
        else:
            raise LiveError(f"unknown worker kind {kind!r}")
    except BaseException as err:  # the parent must learn why its worker died
        import traceback

        try:
            outq.send(("error", kind, f"{type(err).__name__}: {err}", traceback.format_exc()))
        except (OSError, ValueError):
            pass  # the parent is gone: nobody to tell


class PerceptionWork:
    """What the perception worker does with decoded records: the perception chain
    (:class:`saa_perception.pipeline.IntruderPipeline`: detector, delayed static map, tracker, the same chain as the
    offline ``track_flight``), with camera confirmation when ``live.camera`` is set and
    ``live.pipeline.camera_confirm`` is on: frames (with the body pose at their stamp) judge the detections, and a
    camera-confirmed detection confirms its young track at once (``TrackerConfig.camera_confirms``).

    ``camera_counts``: frames used, frames refused (``frame_errors``: wrong size, out of order), detections judged,
    detections confirmed, detections not judged because a confirmed or coasting track takes them (``not_judged``,
    unless ``live.pipeline.camera_judge_confirmed``); sent back with every scan's result."""

    def __init__(self, cfg: SaaConfig) -> None:
        from saa_perception.camera_confirm import CameraConfirmer
        from saa_perception.fusion import CameraIntrinsics
        from saa_perception.pipeline import IntruderPipeline

        confirmer = None
        if cfg.live.camera is not None and cfg.live.pipeline.camera_confirm:
            confirmer = CameraConfirmer(CameraIntrinsics.from_rig(cfg.rig.camera), cfg.rig.T_body_cam,
                                        cfg.perception.camera_confirm, cfg.perception.fusion)
        self.pipe = IntruderPipeline(cfg.perception, cfg.tracker, T_body_lidar=cfg.nav.body_from_lidar(),
                                     camera=confirmer,
                                     camera_skip_confirmed=not cfg.live.pipeline.camera_judge_confirmed)
        self.camera_counts = {"frames": 0, "frame_errors": 0, "judged": 0, "confirmed": 0, "not_judged": 0}

    def _count(self, decided) -> None:
        self.camera_counts["judged"] += len(decided)
        self.camera_counts["confirmed"] += sum(1 for _, v in decided if v.confirmed)
        self.camera_counts["not_judged"] = self.pipe.camera_skipped

    def frame(self, frame, T_world_body: np.ndarray) -> None:
        """One camera frame; raises :class:`hw.errors.SaaError` (counted in ``frame_errors``) if it cannot be used."""
        if self.pipe.camera is None:
            return
        try:
            decided = self.pipe.add_camera_frame(frame, T_world_body)
        except SaaError:
            self.camera_counts["frame_errors"] += 1
            raise
        self.camera_counts["frames"] += 1
        self._count(decided)

    def scan(self, scan, T_world_lidar: np.ndarray, pose_cov) -> tuple[list, int]:
        """One LIDAR scan (the lidar's pose at it, the position covariance): the tracks and the detection count."""
        step = self.pipe.step(scan, T_world_lidar, pose_cov)
        self._count(step.camera)
        return step.tracks, len(step.detections)


class _Worker:
    def __init__(self, kind: str, cfg: SaaConfig) -> None:
        ctx = mp.get_context("spawn")  # no fork: the parent has threads (bag writer, camera)
        self.kind = kind
        self.inq = ctx.Queue(maxsize=2000)
        # results come back through a pipe: its descriptor joins the loop's select(), so they are picked up at once
        self.rx, tx = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=_worker_main, args=(kind, cfg.model_dump_json(), self.inq, tx, os.getpid()),
                                name=f"saa-{kind}", daemon=True)
        self.dropped = 0

    def start(self) -> None:
        self.proc.start()

    def put(self, item) -> None:
        try:
            self.inq.put_nowait(item)
        except queue.Full:
            self.dropped += 1  # the worker cannot keep up: drop rather than stall the control loop

    def drain(self, max_items: int = 1000) -> list:
        out = []
        for _ in range(max_items):
            try:
                if not self.rx.poll():
                    break
                out.append(self.rx.recv())
            except (EOFError, OSError):
                break  # the worker is gone; the caller checks proc.is_alive()
        return out

    def stop(self, timeout_s: float = 3.0) -> None:
        if self.proc.pid is None:  # never started
            return
        try:
            self.inq.put(None, timeout=0.5)
        except (queue.Full, ValueError, OSError):
            pass
        self.proc.join(timeout=timeout_s)
        if self.proc.is_alive():
            self.proc.terminate()  # our own child, by handle
            self.proc.join(timeout=1.0)
        self.inq.cancel_join_thread()
        self.inq.close()
        self.rx.close()


# ------------------------------------------------------------------------------------------------------ the report
@dataclass
class LiveReport:
    """What a live session did, with the timing figures ``saa bench live`` prints (times ns on the live clock)."""

    setpoint_t_ns: list[int] = field(default_factory=list)
    # per scan whose result made a setpoint: the last packet's arrival -> that setpoint sent, and the part of it
    # after the worker's result was ready (the main loop's share), ns
    scan_to_setpoint_ns: list[int] = field(default_factory=list)
    # live.external_nav: per ODOMETRY sent, its localizer state's time to sending, ns
    odometry_delay_ns: list[int] = field(default_factory=list)
    result_to_setpoint_ns: list[int] = field(default_factory=list)
    latency_source: str = ""
    # the main loop's busy time per iteration (polling, recording, commanding; everything but the wait), ns: on the
    # wall clock, and on the thread's CPU clock (the difference is time spent descheduled or waiting on a lock)
    loop_busy_ns: list[int] = field(default_factory=list)
    loop_cpu_ns: list[int] = field(default_factory=list)
    # per scan a worker handled: (scan arrival -> the worker took it, the worker's wall time on it, its CPU time), ns
    nav_timing_ns: list[tuple[int, int, int]] = field(default_factory=list)
    perception_timing_ns: list[tuple[int, int, int]] = field(default_factory=list)
    supervisor_history: list[tuple[int, str, str]] = field(default_factory=list)
    events: list[tuple[int, str]] = field(default_factory=list)
    mode_requests: list[tuple[int, str]] = field(default_factory=list)
    first_hold_ns: int | None = None
    stopped_ns: int | None = None
    setpoints_limited: int = 0  # guidance setpoints cut to guidance.limits before sending (LiveApp._within_limits)
    n_scans: int = 0
    n_imu: int = 0
    n_nav_states: int = 0
    n_tracks_updates: int = 0
    nav_dropped: int = 0
    nav_skipped_scans: int = 0
    worker_warnings: int = 0
    perception_skipped_scans: int = 0
    perception_dropped: int = 0
    # camera confirmation: the perception worker's counts (frames used / refused, detections judged / confirmed),
    # and the frames the loop did not pass on (size: not the calibrated camera's; no_pose: before navigation;
    # backlog: the worker behind)
    camera_counts: dict = field(default_factory=dict)
    camera_frames_skipped: dict = field(default_factory=lambda: {"size": 0, "no_pose": 0, "backlog": 0})
    parts: list[str] = field(default_factory=list)
    counters: dict = field(default_factory=dict)
    run_dir: Path | None = None

    def setpoint_intervals_s(self) -> np.ndarray:
        t = np.asarray(self.setpoint_t_ns, dtype=np.int64)
        return np.diff(t) * 1e-9 if t.size > 1 else np.zeros(0)


def live_nav_inputs(bag: str | Path, cfg: SaaConfig | None = None, hold_s: float = 2.0):
    """The IMU samples and LIDAR scans of a live recording in the order the live localizer received them.

    Reads ``/saa/nav_feed`` (which scans were localized, and the newest IMU stamp handed over before each) and yields
    every IMU sample and each localized scan right after the IMU sample it followed live; scans the live app did not
    localize (behind real time, before the IMU) are left out. Fed to a fresh :class:`saa_nav.localizer.Localizer`
    this reproduces the live per-scan states. IMU samples are held back ``hold_s`` of recording time to allow for a
    scan that followed an older IMU sample; a recording without a feed log raises :class:`LiveError`."""
    from hw.lidar_udp import live_bag_recording
    from hw.records import ImuSample, LidarScan
    from hw.rosbag import RosbagRecording

    cfg = cfg or SaaConfig()
    with RosbagRecording(bag, topics=[TOPICS["nav_feed"]]) as jr:
        feed = {int(m.value["scan_start_ns"]): m.value.get("imu_fed_until_ns") for m in jr}
    if not feed:
        raise LiveError(f"{bag}: no {TOPICS['nav_feed']} messages: not a live recording with a localizer feed log")
    starts = np.array(sorted(feed), dtype=np.int64)
    hold_ns = int(hold_s * 1e9)
    # order key: an IMU sample at its stamp, a scan just after the IMU sample it followed; items are released once
    # the recording has moved hold_s past them
    heap: list = []
    used: set[int] = set()
    seq = 0
    with live_bag_recording(bag, lidar=cfg.live.lidar, kinds=["imu", "lidar"]) as rec:
        for r in rec:
            if isinstance(r, ImuSample):
                heapq.heappush(heap, (r.t_ns, 0, seq, r))
            elif isinstance(r, LidarScan):
                # A scan starts at its first point, never before the logged start of its first packet: its feed
                # entry is the latest start at or before it, taken by the first scan after that start. (Scans
                # read from a socket backlog at start-up can lie within a millisecond of each other on the host
                # clock, so a tolerance alone would hand one feed entry to several.)
                k = int(np.searchsorted(starts, r.t_ns, side="right")) - 1
                if k < 0 or r.t_ns - int(starts[k]) >= 2_000_000 or int(starts[k]) in used:
                    continue  # the live app did not localize this scan
                used.add(int(starts[k]))
                until = feed[int(starts[k])]
                heapq.heappush(heap, (-(1 << 62) if until is None else int(until), 1, seq, r))
            seq += 1
            while heap and heap[0][0] < r.t_ns - hold_ns:
                yield heapq.heappop(heap)[3]
    while heap:
        yield heapq.heappop(heap)[3]


# ---------------------------------------------------------------------------------------------------------- the app
class _Recorder:
    """The session's bag, written by a thread of its own: the control loop only enqueues. Writing a LIDAR scan
    (75 packet messages to build and serialize), encoding a camera frame, a message type's first use (rosbags
    generates its serializer then: ~60 ms) and the bag's periodic fsync (under the writer's lock) would otherwise
    stall the setpoint stream. Items wait here for milliseconds, well inside the bag's 1 s crash budget; past
    ``max_backlog`` (the disk has stalled for seconds) new items are dropped and counted rather than let memory grow.
    A failed write stops the recorder; the loop raises it at its next write (``check``)."""

    def __init__(self, bag, max_backlog: int = 20000) -> None:
        self.bag = bag
        self.max_backlog = max_backlog
        self.dropped = 0
        self.error: BaseException | None = None
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="saa-recorder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            name, args = item
            try:
                getattr(self.bag, name)(*args)
            except BaseException as err:  # noqa: BLE001 - handed to the loop, which raises it
                self.error = err
                return

    def _put(self, name: str, *args) -> None:
        self.check()
        if self._q.qsize() >= self.max_backlog:
            self.dropped += 1
            return
        self._q.put((name, args))

    def check(self) -> None:
        if self.error is not None:
            raise LiveError(f"recording failed: {type(self.error).__name__}: {self.error}") from self.error

    def write(self, topic: str, record) -> None:
        self._put("write", topic, record)

    def write_json(self, topic: str, t_ns: int, obj) -> None:
        self._put("write_json", topic, t_ns, obj)

    def write_velodyne_scan(self, topic: str, t_ns: int, packets) -> None:
        self._put("write_velodyne_scan", topic, t_ns, packets)

    def close(self) -> None:
        """Write what is queued, then close the bag."""
        self._q.put(None)
        self._thread.join()
        self.bag.close()
        self.check()


class _ImuGate:
    """Holds IMU samples newer than the LIDAR watermark (see the module docstring), at most ``hold_max_ns``."""

    def __init__(self, hold_max_ns: int) -> None:
        self.hold_max_ns = hold_max_ns
        self.buf: deque = deque()

    def add(self, rec, recv_ns: int) -> None:
        self.buf.append((rec, recv_ns))

    def release(self, now_ns: int, watermark_ns: int | None) -> list:
        out = []
        while self.buf:
            rec, recv = self.buf[0]
            if watermark_ns is not None and rec.t_ns > watermark_ns and now_ns - recv < self.hold_max_ns:
                break
            out.append(self.buf.popleft()[0])
        return out


# the position and velocity variances on the diagonal of a NavStateEstimate's 9x9 covariance (saa_nav.states)
_NAV_COV_POS = slice(3, 6)
_NAV_COV_VEL = slice(6, 9)


class NavWatch:
    """The live loop's own check of the localizer's output, beside the health it reports of itself: a state is
    unhealthy when it is farther than ``max_distance_m`` from the world origin, faster than ``max_speed_mps``, or
    when its pose has repeated exactly for ``frozen_s`` (a frozen localizer re-stamping one state). Feed every state
    taken as the latest with :meth:`add` (in time order); :meth:`why` gives the reason, '' when plausible."""

    def __init__(self, frozen_s: float, max_speed_mps: float, max_distance_m: float) -> None:
        self.frozen_ns = int(frozen_s * 1e9)
        self.max_speed_mps = float(max_speed_mps)
        self.max_distance_m = float(max_distance_m)
        self._T: np.ndarray | None = None
        self._moved_ns: int | None = None  # stamp of the state that last changed the pose

    def add(self, s) -> None:
        T = np.asarray(s.T_world_body, dtype=np.float64)
        if self._T is None or not np.array_equal(T, self._T):
            self._T = T.copy()
            self._moved_ns = int(s.t_ns)

    def why(self, s) -> str:
        d = float(np.linalg.norm(np.asarray(s.T_world_body, dtype=np.float64)[:3, 3]))
        if not d <= self.max_distance_m:
            return f"navigation position {d:.3g} m from the origin (live.pipeline.nav_max_distance_m {self.max_distance_m:g})"
        v = float(np.linalg.norm(np.asarray(s.v_world_mps, dtype=np.float64)))
        if not v <= self.max_speed_mps:
            return f"navigation speed {v:.3g} m/s (live.pipeline.nav_max_speed_mps {self.max_speed_mps:g})"
        if self._moved_ns is not None and s.t_ns - self._moved_ns >= self.frozen_ns:
            return (f"navigation pose unchanged for {(s.t_ns - self._moved_ns) * 1e-9:.1f} s with fresh stamps: "
                    "a frozen localizer")
        return ""


def _yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


class LiveApp:
    """One live session. ``open()`` starts the workers and opens every interface; ``run()`` loops until the
    duration ends, ``stop()`` is called, or Ctrl-C; ``close()`` stops everything and closes the recording.

    cfg: the root configuration; its ``live`` section sets the links, drivers and supervisor, its ``nav`` /
    ``perception`` / ``tracker`` / ``guidance`` sections the pipeline. clock_ns: the one clock (monotonic).
    on_tick(app, now_ns): called once per loop (tests and the bench use it).
    """

    def __init__(
        self,
        cfg: SaaConfig,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_tick: Callable[[LiveApp, int], None] | None = None,
    ) -> None:
        if not isinstance(cfg, SaaConfig):
            raise LiveError(f"LiveApp takes the root configuration (eval.config.SaaConfig, whose live section holds "
                            f"the links and drivers), got a {type(cfg).__name__}")
        self.cfg = cfg
        self.clock_ns = clock_ns
        self.on_tick = on_tick
        self.report = LiveReport()
        self._stop = False
        self.link = None
        self.lidar = None
        self.vn = None
        self.camera = None
        self.bag = None
        self.nav_worker: _Worker | None = None
        self.perc_worker: _Worker | None = None
        self.guidance = None
        self.supervisor = None
        self.nav_latest = None  # NavStateEstimate
        self.nav_watch = self._new_nav_watch()
        self.nav_origin = None  # position where the companion took control (the mission is relative to it)
        self.alignment = HeadingAlignment(cfg.live.alignment)  # world frame -> the autopilot's local frame
        self._recording_dir: Path | None = None  # the run folder opened by _open_recording
        self._odom_last_ns: int | None = None  # the last state sent as ODOMETRY (live.external_nav)
        self._odom_resets = 0  # ODOMETRY reset_counter: one more for each fresh localizer
        self._offset_seen: bool | None = None  # heading alignment: None never measured, then usable or not
        self._ap_clock = BootClockMap()  # ATTITUDE time_boot_ms -> this host's clock
        self._made_run_dir = False
        self.tracks = None
        self.tracks_t_ns: int | None = None
        self.lidar_last_ns: int | None = None
        self.imu_last_ns: int | None = None
        self._gate = _ImuGate(int(cfg.live.imu_hold_max_s * 1e9))
        self._fresh_arrivals: list[tuple[int, int]] = []  # (scan arrival, result ready) of new results, ns
        self._nav_in_flight = 0
        self._perc_in_flight = 0
        self._imu_to_nav = False
        self._imu_fed_ns: int | None = None
        pl = cfg.live.pipeline
        # the worker was built with the camera confirmer (PerceptionWork); set_camera_confirm can pause the frames
        self._camera_confirm_built = cfg.live.camera is not None and pl.perception and pl.camera_confirm
        self._camera_confirm = self._camera_confirm_built
        self._frames_sent = 0  # camera frames handed to the perception worker
        self._camera_worker_counts: dict = {}  # the worker's camera counts (PerceptionWork.camera_counts), cumulative
        self._camera_counts_base: dict = {}  # ... at the start of this session (the report counts the session's)
        self.last_decision = None
        self.last_guidance = None
        self._link_lost: str | None = None
        self._twin_told = False  # a second vehicle with the autopilot's ids (an event once a session)
        self._n_lost_seen = 0  # the link's n_lost at the last look
        self._rerequests_base = 0  # the link's stream_rerequests at the start of this session
        self._rerequest_told = False  # the session's first one is an event
        self.errors: list[str] = []

    # ----------------------------------------------------------------------------------------------- life cycle
    def open(self) -> LiveApp:
        from hw.camera_live import CameraCapture
        from hw.lidar_udp import VelodyneUdpDriver
        from hw.mavlink import MavlinkLink
        from hw.vn_serial import VnSerialDriver

        c, lc = self.cfg, self.cfg.live
        parts = ["lidar_udp", "vn200_serial", "mavlink", "supervisor", f"localizer({lc.pipeline.nav_mode})"]
        try:
            if lc.record.dir is not None:
                self._open_recording(lc.record.dir)
            self.nav_worker = _Worker("nav", c)
            self.nav_worker.start()
            if lc.pipeline.perception:
                self.perc_worker = _Worker("perception", c)
                self.perc_worker.start()
                parts += ["detector", "static_map", f"tracker({c.tracker.kind})"]
            self._wait_ready()
            parts.append(f"guidance({c.guidance.policy})")
            if lc.camera is not None:
                self.camera = CameraCapture(lc.camera, self.clock_ns).open()
                parts.append("camera")
                if self._camera_confirm:
                    parts.append("camera_confirm")
            self.link = MavlinkLink(lc.mavlink, self.clock_ns, on_message=self._on_mavlink).open()
            self.lidar = VelodyneUdpDriver(lc.lidar, self.clock_ns, on_scan_packets=self._on_scan_packets,
                                           on_position=self._on_lidar_position).open()
            self.vn = VnSerialDriver(lc.vn200, self.clock_ns).open()
        except BaseException:
            self.close()
            self._discard_recording()
            raise
        self.report.parts = parts
        return self

    def _open_recording(self, run_dir: Path) -> None:
        from hw.bag_writer import BagWriter

        run_dir = Path(run_dir)
        bag_dir = run_dir / "bag"
        if bag_dir.exists():  # before anything is written: its config.yaml is that recording's
            raise LiveError(f"{bag_dir}: a recording already exists there; choose a new run folder")
        self._made_run_dir = not run_dir.exists()
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(self.cfg.to_yaml())
        self._recording_dir = run_dir
        r = self.cfg.live.record
        self.bag = _Recorder(BagWriter(bag_dir, storage=r.storage, durable_every_s=r.durable_every_s,
                                       image_format="jpeg" if r.camera_jpeg else "raw").open())
        self.report.run_dir = run_dir

    def _discard_recording(self) -> None:
        """A start that failed recorded nothing: remove what :meth:`_open_recording` made (the empty bag, its
        config.yaml, the run folder when it made it), so that no folder looks like a flight that never was."""
        import shutil

        run_dir, self._recording_dir = self._recording_dir, None
        if run_dir is None:
            return
        shutil.rmtree(run_dir / "bag", ignore_errors=True)
        (run_dir / "config.yaml").unlink(missing_ok=True)
        if self._made_run_dir:
            try:
                run_dir.rmdir()  # only when empty
            except OSError:
                pass
        self.report.run_dir = None

    def _wait_ready(self, timeout_s: float = 60.0) -> None:
        want = {w.kind: w for w in (self.nav_worker, self.perc_worker) if w is not None}
        t_end = time.monotonic() + timeout_s
        while want and time.monotonic() < t_end:
            for kind, w in list(want.items()):
                for item in w.drain(10):
                    if item[0] == "ready":
                        want.pop(kind, None)
                    elif item[0] == "error":
                        raise LiveError(f"{item[1]} worker failed to start: {item[2]}")
                if not w.proc.is_alive() and kind in want:
                    raise LiveError(f"{kind} worker exited at start (exit code {w.proc.exitcode})")
            time.sleep(0.01)
        if want:
            raise LiveError(f"worker(s) {', '.join(want)} not ready after {timeout_s:g} s")

    def reset_navigation(self) -> None:
        """Start the localizer afresh (a new worker): between sessions, e.g. after it lost itself in a blackout."""
        if self.nav_worker is not None:
            self.report.nav_dropped += self.nav_worker.dropped
            self.nav_worker.stop()
        self.nav_worker = _Worker("nav", self.cfg)
        self.nav_worker.start()
        perc, self.perc_worker = self.perc_worker, None
        try:
            self._wait_ready()
        finally:
            self.perc_worker = perc
        self.nav_latest = self.nav_origin = None
        self.nav_watch = self._new_nav_watch()
        # a fresh localizer is a fresh world frame: the heading to the autopilot's frame is measured again, and
        # the autopilot is told the external estimate jumped
        self.alignment = HeadingAlignment(self.cfg.live.alignment)
        self._odom_resets += 1
        self._odom_last_ns = None
        self._nav_in_flight = 0
        self._imu_to_nav = False
        self._imu_fed_ns = None
        self._gate.buf.clear()

    def reconnect(self, mavlink: MavlinkConfig | None = None) -> None:
        """Close the MAVLink link and open it again (optionally elsewhere): the next run() waits for an autopilot
        and pins it afresh."""
        from hw.mavlink import MavlinkLink

        if mavlink is not None:
            self.cfg = self.cfg.model_copy(update={"live": self.cfg.live.model_copy(update={"mavlink": mavlink})})
        if self.link is not None:
            self.link.close()
        self.link = MavlinkLink(self.cfg.live.mavlink, self.clock_ns, on_message=self._on_mavlink).open()
        # another autopilot: its clock and its frame are its own
        self._n_lost_seen = 0
        self._rerequests_base = 0
        self._ap_clock = BootClockMap()
        self.alignment = HeadingAlignment(self.cfg.live.alignment)
        self._offset_seen = None

    def _new_nav_watch(self) -> NavWatch:
        c = self.cfg.live.pipeline
        return NavWatch(c.nav_frozen_s, c.nav_max_speed_mps, c.nav_max_distance_m)

    def nav_healthy_now(self) -> bool:
        """Whether the navigation estimate is healthy right now (drains the workers first)."""
        self._drain_workers()
        return self._nav_health(self.clock_ns())[0]

    def pump(self, seconds: float) -> None:
        """Run the inputs (sensors, workers, MAVLink) without commanding, between sessions."""
        t_end = self.clock_ns() + int(seconds * 1e9)
        while self.clock_ns() < t_end:
            self._poll_inputs(self.clock_ns())
            self._wait(5_000_000)

    def stop(self) -> None:
        """Ask the loop to end (from on_tick or another thread)."""
        self._stop = True

    def close(self) -> None:
        for w in (self.nav_worker, self.perc_worker):
            if w is not None:
                self.report.nav_dropped += w.dropped if w is self.nav_worker else 0
                self.report.perception_dropped += w.dropped if w is self.perc_worker else 0
                w.stop()
        self.nav_worker = self.perc_worker = None
        for part in ("camera", "lidar", "vn", "link"):
            obj = getattr(self, part)
            if obj is not None:
                try:
                    obj.close()
                finally:
                    setattr(self, part, None)
        if self.bag is not None:
            try:
                self.bag.close()
            finally:
                self.bag = None

    def __enter__(self) -> LiveApp:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------------ recording
    def _rec_json(self, topic: str, t_ns: int, obj) -> None:
        if self.bag is not None:
            self.bag.write_json(TOPICS[topic], t_ns, obj)

    def _on_mavlink(self, t_ns: int, msg) -> None:
        if self.bag is not None:
            from hw.mavlink import message_to_json

            d = message_to_json(msg)
            d["t_ns"] = t_ns
            self.bag.write_json(TOPICS["telemetry"], t_ns, d)

    def _on_scan_packets(self, t_ns: int, packets) -> None:
        if self.bag is not None:
            self.bag.write_velodyne_scan(TOPICS["lidar"], t_ns, packets)

    def _on_lidar_position(self, t_ns: int, data: bytes) -> None:
        self._rec_json("lidar_position", t_ns, {"t_ns": t_ns, "packet_hex": data.hex()})

    # ----------------------------------------------------------------------------------------------------- loop
    def run(self, duration_s: float | None = None, *, hand_over: bool = True) -> LiveReport:
        """Connect to the autopilot and run the loop; returns the report (also on Ctrl-C). Each call is a new
        session; ``stop()`` ends the current one. A session that ends while commanding hands the vehicle over in
        hold (zero velocity, the hold mode asked for: :meth:`_hand_over`); ``hand_over=False`` leaves it as it is at
        the end of the duration or at ``stop()`` (sessions against the test simulator that follow each other), but
        never on an error or Ctrl-C."""
        from saa_guidance.supervisor import Supervisor

        if self.link is None:
            raise LiveError("LiveApp.run: open() first")
        # every run is a new session: a fresh supervisor (authority is never carried over) and mission
        self._stop = False
        self.report = LiveReport(parts=self.report.parts, run_dir=self.report.run_dir)
        self._camera_counts_base = dict(self._camera_worker_counts)
        self.supervisor = Supervisor(self.cfg.live.supervisor)
        self.link.take_heartbeats()  # those of an earlier session or between sessions are not this one's
        self._n_lost_seen = self.link.n_lost  # (and so are the link's losses)
        self._rerequests_base, self._rerequest_told = getattr(self.link, "stream_rerequests", 0), False
        self._twin_told = False
        self.guidance = None
        self.nav_origin = None  # set when the supervisor first has control (the mission is relative to it)
        if self.link.heartbeat is None:
            hb = self.link.wait_autopilot(self.cfg.live.connect_timeout_s)
            self._event(self.clock_ns(), f"autopilot {hb.kind} system {hb.sysid} component {hb.compid}, mode "
                                         f"{hb.mode}, {'armed' if hb.armed else 'disarmed'}")
            self.link.request_streams()
        period_ns = int(1e9 / self.cfg.live.setpoint_rate_hz)
        # Python's full collection walks every object alive (numpy, scipy, pymavlink, rosbags ... loaded by now): a
        # 50-300 ms stall of the loop whenever it runs. What exists at this point lives for the session anyway, so
        # it is moved out of the collector's reach; later collections see only the objects made since.
        gc.collect()
        gc.freeze()
        t_start = self.clock_ns()
        t_end = None if duration_s is None else t_start + int(duration_s * 1e9)
        next_tick = t_start
        ended = "stopped"
        try:
            while not self._stop:
                now = t_iter = self.clock_ns()
                cpu_iter = time.thread_time_ns()
                if t_end is not None and now >= t_end:
                    ended = f"its {duration_s:g} s are over"
                    break
                self._poll_inputs(now)
                now = self.clock_ns()
                if now >= next_tick or self._fresh_arrivals:
                    self._control(now)
                    if now >= next_tick:
                        next_tick += period_ns
                        if next_tick < now:  # fell behind (a stall): restart the grid instead of bursting
                            next_tick = now + period_ns
                self.report.loop_busy_ns.append(self.clock_ns() - t_iter)
                self.report.loop_cpu_ns.append(time.thread_time_ns() - cpu_iter)
                if self.on_tick is not None:
                    self.on_tick(self, now)
                self._wait(min(next_tick, now + 5_000_000) - self.clock_ns())
        except KeyboardInterrupt:
            self._hand_over("interrupted")
            self._event(self.clock_ns(), "interrupted")
        except BaseException as err:
            self._hand_over(f"{type(err).__name__}: {err}".splitlines()[0])
            raise
        else:
            if hand_over:  # the end of the duration or stop(): not the last setpoint flown on until a timeout either
                self._hand_over(ended)
        self.report.supervisor_history = list(self.supervisor.history)
        self.report.first_hold_ns = self.supervisor.first_hold_ns
        self.report.stopped_ns = self.supervisor.stopped_ns
        self.report.counters = self._counters()
        return self.report

    def _hand_over(self, why: str) -> None:
        """The session ends (its duration, stop(), an error: a worker died, the VN-200 was unplugged, the
        recording failed; or Ctrl-C) while the companion commands the vehicle: send zero velocity and ask for the
        position-hold mode, as the supervisor's failsafe does. Without it the autopilot flew the last setpoint on
        until its own timeout
        (ArduCopter GUID_TIMEOUT 3 s, PX4 COM_OF_LOSS_T 1 s) with nothing sensing for it. Each part is tried on its
        own: the link or the recording may be what failed. Nothing is sent when the link has heard a mode other than
        OFFBOARD/GUIDED since the supervisor's last step: the pilot's choice stands."""
        from saa_guidance.supervisor import COMMAND_MODES, SupervisorState

        sup, link = self.supervisor, self.link
        if sup is None or link is None or sup.state not in (SupervisorState.ACTIVE, SupervisorState.FAILSAFE):
            return
        # The supervisor's state is that of its last step; the link may have heard since (the loop polls it every
        # iteration, the supervisor steps at the setpoint rate, and an error or Ctrl-C comes anywhere). A mode other
        # than OFFBOARD/GUIDED heard since is the pilot's or a ground station's: it is not overridden by the hold mode.
        try:
            heard = [m for m, _ in link.take_heartbeats()] + [link.mode]
        except Exception:  # noqa: BLE001 - the link may be what failed; the hand-over still goes on
            heard = []
        left = next((m for m in heard if m is not None and link.kind in COMMAND_MODES
                     and m not in COMMAND_MODES[link.kind]), None)
        if left is not None:
            self._hand_over_event(f"session ended while commanding ({why}): the autopilot is in {left} now (the "
                                  "pilot's or a ground station's mode): nothing sent; stopped commanding")
            return
        mode = self.cfg.live.supervisor.hold_mode(link.kind)
        done = []
        try:
            sp = link.send_velocity(np.zeros(3), 0.0)
            self.report.setpoint_t_ns.append(sp.t_ns)
            done.append("zero velocity sent")
        except Exception:  # noqa: BLE001 - the link itself may be what failed; the mode request is still tried
            pass
        try:
            link.request_mode(mode)
            self.report.mode_requests.append((self.clock_ns(), mode))
            done.append(f"{mode} asked for")
        except Exception:  # noqa: BLE001 - as above
            pass
        self._hand_over_event(f"session ended while commanding ({why}): " + (", ".join(done) or "nothing could be "
                              "sent") + "; stopped commanding")

    def _hand_over_event(self, text: str) -> None:
        """The hand-over's event: in the report whatever happens, in the recording when that still works."""
        t = self.clock_ns()
        self.report.events.append((t, text))
        try:
            self._rec_json("events", t, {"t_ns": t, "event": text})
        except Exception:  # noqa: BLE001 - a failed recording: the report has it
            pass

    def _wait(self, dt_ns: int) -> None:
        if dt_ns <= 0:
            return
        fds = list(self.lidar.filenos())
        for w in (self.nav_worker, self.perc_worker):
            if w is not None:
                fds.append(w.rx.fileno())
        for f in (self.vn.fileno(), self.link.fileno()):
            if f is not None:
                fds.append(f)
        try:
            select.select(fds, [], [], dt_ns * 1e-9)
        except (OSError, ValueError):
            time.sleep(dt_ns * 1e-9)

    def _counters(self) -> dict:
        d = {
            "lidar": {k: v for k, v in vars(self.lidar.stats).items() if isinstance(v, int | float)} if self.lidar else {},
            "vn200": dict(self.vn.parser_counters, gaps=self.vn.stats.gaps, missing=self.vn.stats.missing_packets,
                          rate_hz=round(self.vn.stats.rate_hz(), 2)) if self.vn else {},
            "mavlink_ignored": {f"{k[0]}:{k[1]}": v for k, v in self.link.decoder.ignored.items()} if self.link else {},
            "setpoints_sent": self.link.n_setpoints if self.link else 0,
            "stream_rerequests": getattr(self.link, "stream_rerequests", 0) - self._rerequests_base,
            "mavlink_foreign_datagrams": sum(getattr(self.link, "foreign_datagrams", {}).values()),
            "mavlink_twin_datagrams": getattr(self.link, "twin_datagrams", 0),
            "setpoints_limited": self.report.setpoints_limited,
            "rejected_signatures": self.link.rejected_signatures if self.link else 0,
            "recording_dropped": self.bag.dropped if self.bag else 0,
        }
        return d

    def _make_mission(self, origin: np.ndarray, offset_rad: float):
        """The session's guidance: the mission's waypoints (offsets in the autopilot's ENU) from ``origin`` (world
        frame), turned into the world frame by ``offset_rad``, the heading offset the caller found usable."""
        from saa_guidance.guidance import Guidance
        from saa_guidance.spline import CubicSplineTrajectory

        g = self.cfg.guidance
        wps = self.cfg.live.pipeline.mission_waypoints_m
        t0 = 0.0
        if wps:
            # the offsets are in the autopilot's ENU (east, north, up): into the world frame
            # (the offset checked by the caller: asked again at a later time it may have become unusable)
            back = -offset_rad
            W = np.vstack([origin, origin + np.array([HeadingAlignment.rotate(w, back) for w in wps])])
            mission = CubicSplineTrajectory.from_waypoints(W, g.cruise_speed_mps, t0_s=t0,
                                                           max_accel_mps2=g.limits.max_accel_mps2)
        else:
            # station keeping: a "mission" that stays at the start point
            mission = CubicSplineTrajectory([0.0, 1e6], [origin, origin], [np.zeros(3), np.zeros(3)])
        self.guidance = Guidance(mission, g)

    def _external_nav(self, s) -> None:
        """Send a localizer state to the autopilot as ODOMETRY (``live.external_nav``): healthy states only, that
        :class:`NavWatch` passes too (an unhealthy localizer sends nothing, and the autopilot's EKF times its external
        source out), at most ``rate_hz``, newest first. The delay from the state's time to sending is kept for the report (the autopilot's
        VISO_DELAY_MS / EKF2_EV_DELAY)."""
        from saa_nav.states import Health

        c = self.cfg.live.external_nav
        if not c.enabled or self.link is None or s.health not in (Health.OK, Health.DEGRADED):
            return
        if self.nav_watch.why(s):  # frozen, absurd: the EKF would take it as truth
            return
        if self._odom_last_ns is not None and s.t_ns - self._odom_last_ns < 1e9 / c.rate_hz - 2_000_000:
            return
        cov = None if s.covariance is None else np.asarray(s.covariance)
        var_p = None if cov is None else np.clip(np.diag(cov)[_NAV_COV_POS], 0.0, None)
        var_v = None if cov is None else np.clip(np.diag(cov)[_NAV_COV_VEL], 0.0, None)
        self.link.send_odometry(s.t_ns, s.T_world_body, s.v_world_mps, var_p, var_v, self._odom_resets,
                                100 if s.health == Health.OK else 50)
        self._odom_last_ns = s.t_ns
        self.report.odometry_delay_ns.append(self.clock_ns() - s.t_ns)

    def _watch_alignment(self, now: int) -> None:
        """An event when the heading to the autopilot's frame is first measured, and when it is lost and found
        again: the operator sees it before take-off (an offset far from what the mounting implies is a wrong
        configuration)."""
        if not self.alignment.enabled:
            return
        offset, _ = self.alignment.offset(now)
        if (offset is None) == (self._offset_seen is None or not self._offset_seen):
            return
        if offset is not None:
            again = self._offset_seen is not None
            self._event(now, f"heading to the autopilot's frame {'measured again' if again else 'measured'}: "
                        f"{math.degrees(offset):+.1f} deg (the autopilot's ENU from the localizer's world frame)")
        self._offset_seen = offset is not None

    def _watch_link(self, now: int) -> None:
        """An event when a tcp autopilot link is closed by the other end, and when it is back
        (:attr:`hw.mavlink.MavlinkLink.lost`); the heartbeat timeout meanwhile stops commanding, as on any link."""
        lost = getattr(self.link, "lost", None)
        if lost != self._link_lost:
            self._event(now, f"autopilot link {lost}: reconnecting" if lost else "autopilot link reconnected")
            self._link_lost = lost
        twin = getattr(self.link, "twin_address", None)
        if twin is not None and not self._twin_told:
            # (hw.mavlink.MavlinkLink._watch_udp: its datagrams are dropped and nothing is sent to it)
            sysid, compid = self.link.target
            self._event(now, f"another vehicle with system {sysid} component {compid} sends from {twin[0]}:{twin[1]}: "
                        "ignored, nothing is sent to it (give each vehicle its own SYSID_THISMAV / MAV_SYS_ID)")
            self._twin_told = True

    def _watch_streams(self, now: int) -> None:
        """An event the first time in a session that the link asks for the autopilot's telemetry again (it rebooted,
        or a stream went silent: :meth:`hw.mavlink.MavlinkLink.tick`), saying why; the report counts them all."""
        n = getattr(self.link, "stream_rerequests", 0)
        if not self._rerequest_told and n > self._rerequests_base:
            self._event(now, "autopilot telemetry asked for again (MAV_CMD_SET_MESSAGE_INTERVAL): "
                        f"{getattr(self.link, 'last_rerequest', None)}; later ones are counted")
            self._rerequest_told = True

    def _link_lost_since(self) -> str | None:
        """Why the autopilot link is down, or was lost since the last look (a tcp link reopened meanwhile: within
        the heartbeat timeout the supervisor would not have noticed); None when it has not been."""
        n = getattr(self.link, "n_lost", 0)
        lost = getattr(self.link, "lost", None)
        if n != self._n_lost_seen:
            self._n_lost_seen = n
            return lost or f"{getattr(self.link, 'last_lost', None) or 'lost'} (reconnected)"
        return lost

    def _event(self, t_ns: int, text: str) -> None:
        self.report.events.append((t_ns, text))
        self._rec_json("events", t_ns, {"t_ns": t_ns, "event": text})

    def _poll_inputs(self, now: int) -> None:
        from hw.records import GnssFix, ImuSample

        # LIDAR
        for batch in self.lidar.poll_batches():
            self.report.n_scans += 1
            arrival = batch.arrival_ns
            if not self._imu_to_nav:
                # the fused localizer starts from the IMU: scans before the first IMU sample are of no use to it
                self.report.nav_skipped_scans += 1
                self._rec_json("events", arrival, {"t_ns": arrival, "event": "scan not localized (before the IMU)",
                                                   "scan_start_ns": batch.start_ns})
            elif self._nav_in_flight >= self.cfg.live.pipeline.max_nav_backlog:
                # the localizer is behind real time: skip this scan rather than let its lag grow without bound
                self.report.nav_skipped_scans += 1
                self._rec_json("events", arrival, {"t_ns": arrival, "event": "scan not localized (backlog)",
                                                   "scan_start_ns": batch.start_ns})
            else:
                self._nav_in_flight += 1
                self.nav_worker.put(((batch.packets, batch.offset_ns), arrival))
                self._rec_json("nav_feed", arrival, {"t_ns": arrival, "scan_start_ns": batch.start_ns,
                                                     "imu_fed_until_ns": self._imu_fed_ns})
            if self.perc_worker is not None:
                pose = self._pose_at(batch.end_ns)
                if self._perc_in_flight >= self.cfg.live.pipeline.max_perception_backlog:
                    self.report.perception_skipped_scans += 1  # behind real time: the newest scan matters most
                elif pose is not None:
                    self._perc_in_flight += 1
                    T_wb, cov = pose
                    self.perc_worker.put(((batch.packets, batch.offset_ns), T_wb @ self.cfg.nav.body_from_lidar(), cov,
                                          arrival))
        if self.lidar.stats.last_packet_ns is not None:
            self.lidar_last_ns = self.lidar.stats.last_packet_ns
        # VN-200
        for _stream, rec in self.vn.poll():
            if isinstance(rec, ImuSample):
                self.report.n_imu += 1
                self.imu_last_ns = self.clock_ns()
                self._gate.add(rec, self.imu_last_ns)
                if self.bag is not None:
                    self.bag.write(TOPICS["imu"], rec)
            elif isinstance(rec, GnssFix) and self.bag is not None:
                self.bag.write(TOPICS["gnss"], rec)  # truth only: never enters the estimate
        for rec in self._gate.release(self.clock_ns(), self.lidar.watermark_ns()):
            self.nav_worker.put((rec, None))
            self._imu_to_nav = True
            self._imu_fed_ns = rec.t_ns
        # camera
        if self.camera is not None:
            for frame in self.camera.poll():
                if self.bag is not None:
                    self.bag.write(TOPICS["camera"], frame)
                if self._camera_confirm:
                    self._frame_to_perception(frame)
        # autopilot
        self.link.tick()
        for rec in self.link.poll():
            if isinstance(rec, AttitudeTelemetry):  # paired at its sample time, not its arrival
                self.alignment.add_autopilot(self._ap_clock.update(rec.t_ns, rec.time_boot_ms), rec.yaw_enu_rad)
        # workers
        self._drain_workers()

    def set_camera_confirm(self, on: bool) -> None:
        """Send camera frames to the perception worker (``on``) or only capture and record them, from the next loop
        iteration (``saa bench live --camera`` flies its baseline so). Only an app opened with camera confirmation
        (``live.camera``, perception and ``live.pipeline.camera_confirm``) can turn it on."""
        if on and not self._camera_confirm_built:
            raise ConfigError("camera confirmation needs live.camera, live.pipeline.perception and "
                              "live.pipeline.camera_confirm when the app is opened")
        self._camera_confirm = bool(on)

    def _frame_to_perception(self, frame) -> None:
        """Pass a camera frame, with the body pose at its stamp, to the perception worker for camera confirmation.
        Frames not of the calibrated camera's size (``rig.camera``), frames before the first navigation state and
        frames while the worker is behind are counted and skipped (the first wrong-size one also as an event)."""
        cam, rep = self.cfg.rig.camera, self.report
        if frame.size_wh != (cam.width_px, cam.height_px):
            rep.camera_frames_skipped["size"] += 1
            if rep.camera_frames_skipped["size"] == 1:
                self._event(self.clock_ns(), f"camera frames are {frame.size_wh[0]}x{frame.size_wh[1]} px, the "
                            f"calibrated camera (rig.camera) {cam.width_px}x{cam.height_px}: no camera confirmation")
            return
        pose = self._pose_at(frame.t_ns)
        if pose is None:
            rep.camera_frames_skipped["no_pose"] += 1
            return
        done = self._camera_worker_counts
        if self._frames_sent - done.get("frames", 0) - done.get("frame_errors", 0) >= \
                self.cfg.live.pipeline.max_camera_backlog:
            rep.camera_frames_skipped["backlog"] += 1
            return
        self._frames_sent += 1
        self.perc_worker.put(("frame", frame, pose[0]))

    def _pose_at(self, t_ns: int):
        """The newest navigation pose carried to ``t_ns`` at its velocity, with its 3x3 position covariance."""
        s = self.nav_latest
        if s is None:
            return None
        T = np.array(s.T_world_body, dtype=float)
        T[:3, 3] += np.asarray(s.v_world_mps) * ((t_ns - s.t_ns) * 1e-9)
        cov = None
        if s.covariance is not None:
            cov = np.array(s.covariance[3:6, 3:6], dtype=float)
            cov = 0.5 * (cov + cov.T)
        return T, cov

    def _drain_workers(self) -> None:
        for w in (self.nav_worker, self.perc_worker):
            if w is None:
                continue
            for item in w.drain():
                tag = item[0]
                if tag == "error":
                    raise LiveError(f"{item[1]} worker failed: {item[2]}\n{item[3]}")
                if tag == "warn":
                    self.report.worker_warnings += 1
                    if self.report.worker_warnings <= 20:
                        self._event(self.clock_ns(), f"{item[1]}: {item[2]}")
                    continue
                if tag == "nav":
                    _, states, is_scan, arrival, t_done, t_start, cpu_ns = item
                    if is_scan:
                        self._nav_in_flight -= 1
                        self.report.nav_timing_ns.append((t_start - arrival, t_done - t_start, cpu_ns))
                        if self.cfg.live.pipeline.perception:
                            arrival = None  # the latency figure follows perception then
                    for s in states:
                        if self.nav_latest is None or s.t_ns >= self.nav_latest.t_ns:
                            self.nav_latest = s
                            self.nav_watch.add(s)
                        self.alignment.add_nav(s.t_ns, _yaw_of(np.asarray(s.T_world_body)))
                        self._external_nav(s)
                        if s.kind == "scan":
                            self.report.n_nav_states += 1
                            self._rec_json("nav", s.t_ns, {
                                "t_ns": s.t_ns, "T_world_body": np.asarray(s.T_world_body).round(9).tolist(),
                                "v_world_mps": np.asarray(s.v_world_mps).round(9).tolist(), "health": s.health.value,
                            })
                    if arrival is not None:
                        self._fresh_arrivals.append((arrival, t_done))
                elif tag == "tracks":
                    _, t_scan_end, arrival, tracks, n_det, t_done, t_start, cpu_ns, cam = item
                    self._perc_in_flight -= 1
                    self._camera_worker_counts = cam
                    self.report.camera_counts = {k: n - self._camera_counts_base.get(k, 0) for k, n in cam.items()}
                    if t_scan_end is None:
                        continue
                    self.report.perception_timing_ns.append((t_start - arrival, t_done - t_start, cpu_ns))
                    self.tracks, self.tracks_t_ns = tracks, t_scan_end
                    self.report.n_tracks_updates += 1
                    if arrival is not None:
                        self._fresh_arrivals.append((arrival, t_done))
                    if tracks:
                        self._rec_json("tracks", t_scan_end, {
                            "t_ns": t_scan_end, "n_detections": n_det,
                            "tracks": [{"id": tr.track_id, "status": tr.status,
                                        "position_m": np.asarray(tr.position_m).round(6).tolist(),
                                        "velocity_mps": np.asarray(tr.velocity_mps).round(6).tolist()}
                                       for tr in tracks],
                        })
            if not w.proc.is_alive():
                raise LiveError(f"{w.kind} worker died (exit code {w.proc.exitcode})")

    def _nav_health(self, now: int) -> tuple[bool, str]:
        from saa_nav.states import Health

        s = self.nav_latest
        if s is None:
            return False, "no navigation estimate yet"
        age = (now - s.t_ns) * 1e-9
        if age > self.cfg.live.pipeline.nav_max_age_s:
            return False, f"navigation estimate {age:.2f} s old"
        if -age > self.cfg.live.pipeline.nav_max_age_s:  # a clock fault: it would count as fresh while it is ahead
            return False, "navigation estimate stamped ahead of the clock"
        if s.health not in (Health.OK, Health.DEGRADED):
            return False, f"navigation {s.health.value}"
        why = self.nav_watch.why(s)
        if why:
            return False, why
        offset, why = self.alignment.offset(now)
        if offset is None:  # the direction of a setpoint is not known
            return False, f"heading to the autopilot's frame: {why}"
        return True, ""

    def _within_limits(self, g_out, now: int):
        """A guidance setpoint inside ``guidance.limits`` (speed, vertical speed, yaw rate) before it reaches the
        supervisor and the autopilot. Guidance keeps its target inside them, but the lead it adds to its shaped
        command while avoiding (``predictive.autopilot_lead_s`` x the command's acceleration) is not limited: at full
        speed in a turn it reached 5.1 m/s against a 5.0 m/s limit. Setpoints cut here are counted (the session's
        ``setpoints_limited``; the first one is an event)."""
        from dataclasses import replace

        from saa_guidance.follower import clip_velocity

        if g_out is None:
            return None
        lim = self.cfg.guidance.limits
        v = np.asarray(g_out.velocity_enu_mps, dtype=np.float64)
        v_in = clip_velocity(v, lim)
        yr = float(g_out.yaw_rate_radps)
        yr_in = min(max(yr, -lim.max_yaw_rate_radps), lim.max_yaw_rate_radps)
        if np.array_equal(v_in, v) and yr_in == yr:
            return g_out
        self.report.setpoints_limited += 1
        if self.report.setpoints_limited == 1:
            self._event(now, f"guidance setpoint {np.round(v, 2).tolist()} m/s, yaw rate {yr:.2f} rad/s cut to the "
                        f"limits (guidance.limits: {lim.max_speed_mps:g} m/s, vertical {lim.max_vertical_speed_mps:g} "
                        f"m/s, yaw rate {lim.max_yaw_rate_radps:g} rad/s); later ones are counted")
        return replace(g_out, velocity_enu_mps=v_in, yaw_rate_radps=yr_in)

    def _control(self, now: int) -> None:
        from saa_guidance.guidance import GuidanceError, NavState
        from saa_guidance.supervisor import Action, SupervisorInputs, SupervisorState

        offset_now = self.alignment.offset(now)[0]
        if (self.guidance is None and self.supervisor.state == SupervisorState.ACTIVE and self.nav_latest is not None
                and offset_now is not None and getattr(self.supervisor, "ground", None) is None):
            # The mission starts where and when the companion has control. (It was made from the session's first
            # navigation state: on the ground for a session started before take-off, its clock running meanwhile.
            # In OFFBOARD/GUIDED on the ground the supervisor holds until the vehicle is in the air: it starts then.)
            self.nav_origin = np.array(self.nav_latest.position_m, dtype=float)
            self._make_mission(self.nav_origin, offset_now)
            self._event(now, "mission started at the position where the companion took control: "
                        + ", ".join(f"{c:.2f}" for c in self.nav_origin) + " m (world ENU)")
        g_out = None
        s = self.nav_latest
        if self.guidance is not None:
            nav = None
            if s is not None:
                nav = NavState(s.t_ns, s.position_m, s.v_world_mps, _yaw_of(np.asarray(s.T_world_body)),
                               valid=self._nav_health(now)[0])
            try:
                g_out = self.guidance.step(now, nav, self.tracks, self.tracks_t_ns)
            except GuidanceError as err:
                self.errors.append(str(err))
                g_out = None
        g_out = self._within_limits(g_out, now)
        self.last_guidance = g_out
        healthy, why = self._nav_health(now)
        link = self.link
        self._watch_link(now)
        self._watch_streams(now)
        self._watch_alignment(now)
        x = SupervisorInputs(
            t_ns=now, lidar_last_ns=self.lidar_last_ns, imu_last_ns=self.imu_last_ns, nav_healthy=healthy,
            autopilot_kind=link.kind, autopilot_mode=link.mode, armed=link.armed,
            heartbeat_last_ns=link.last_heartbeat_ns,
            setpoint_enu_mps=None if g_out is None else g_out.velocity_enu_mps,
            yaw_rate_radps=0.0 if g_out is None else g_out.yaw_rate_radps, nav_reason=why,
            landed_state=getattr(link, "landed_state", None), heartbeats_seen=link.take_heartbeats(),
            link_lost=self._link_lost_since(),
        )
        d = self.supervisor.step(x)
        self.last_decision = d
        for e in d.events:
            self._event(now, e)
        if d.request_mode is not None:
            link.request_mode(d.request_mode)
            self.report.mode_requests.append((now, d.request_mode))
        if d.request_arm:
            link.arm()
        arrivals, self._fresh_arrivals = self._fresh_arrivals, []
        if d.action in (Action.COMMAND, Action.HOLD):
            # world -> the autopilot's local ENU (its heading: saa_guidance.frames); a hold's zero stays zero
            offset = self.alignment.offset(now)[0]
            v_send = (HeadingAlignment.rotate(d.velocity_enu_mps, offset) if offset is not None
                      else np.zeros(3))
            sp = link.send_velocity(v_send, d.yaw_rate_radps if offset is not None else 0.0)
            self.report.setpoint_t_ns.append(sp.t_ns)
            for a, t_done in arrivals:
                self.report.scan_to_setpoint_ns.append(sp.t_ns - a)
                self.report.result_to_setpoint_ns.append(sp.t_ns - t_done)
            j = sp.to_json()
            j.update(action=str(d.action), state=str(d.state), reason=d.reason,
                     guidance_reason=None if g_out is None else str(g_out.reason),
                     velocity_world_mps=np.asarray(d.velocity_enu_mps, dtype=float).round(6).tolist(),
                     heading_offset_rad=None if offset is None else round(offset, 6))
            self._rec_json("setpoint", sp.t_ns, j)
        self.report.latency_source = "perception result" if self.cfg.live.pipeline.perception else "localizer scan state"
