"""The common shape of every recording reader, and ``open_recording`` which picks the right one.

A reader yields :mod:`hw.records` in time order (by ``t_ns``, the sensor's stamp, never a logger's record time).
Damage confined to one message (bad checksum, NaN points, a stamp that goes backwards) is skipped and counted in
``Recording.skipped``; damage that makes the rest of a file unreadable raises :class:`hw.errors.ReaderError` naming
the file, stream and offset.
"""

from __future__ import annotations

import abc
import heapq
import itertools
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from hw.errors import ReaderError
from hw.records import CameraFrame, GnssFix, ImuSample, LidarScan, PoseStamped, Record

__all__ = ["Recording", "SkipCounter", "StreamInfo", "StreamSelectionError", "drop_stamp_glitches", "merge_in_time", "open_recording",
           "record_kind", "with_next"]

KINDS = ("lidar", "imu", "gnss", "camera", "truth")
T = TypeVar("T")


def _stamp(rec: Record) -> int:
    return rec.t_ns


def record_kind(rec: Record) -> str:
    """The stream kind of a record: lidar, imu, gnss, camera or truth (json for a bag's JSON String message)."""
    if isinstance(rec, LidarScan):
        return "lidar"
    if isinstance(rec, ImuSample):
        return "imu"
    if isinstance(rec, GnssFix):
        return "gnss"
    if isinstance(rec, CameraFrame):
        return "camera"
    if isinstance(rec, PoseStamped):
        return "truth"
    from hw.rosbag import JsonMessage  # logged telemetry (std_msgs/String), yielded only when its topic is asked for

    if isinstance(rec, JsonMessage):
        return "json"
    raise TypeError(f"not a record: {type(rec).__name__}")


class SkipCounter(Counter):
    """Counts skipped items by ``(stream, reason)``; ``summary()`` gives one line for the end of a run."""

    def skip(self, stream: str, reason: str, n: int = 1) -> None:
        self[(stream, reason)] += n

    def summary(self) -> str:
        if not self:
            return "nothing skipped"
        return "; ".join(f"{stream}: {n} {reason}" for (stream, reason), n in sorted(self.items()))


@dataclass(frozen=True)
class StreamInfo:
    """One stream of a recording: its name (topic or file), record kind, message type and count when known."""

    name: str
    kind: str
    msgtype: str = ""
    count: int | None = None


class Recording(abc.ABC):
    """A readable recording. Iterate it for time-ordered records; use as a context manager to close files."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.skipped = SkipCounter()
        self._closed = False

    @abc.abstractmethod
    def streams(self) -> list[StreamInfo]:
        """The streams this reader will yield (after topic selection)."""

    @abc.abstractmethod
    def __iter__(self) -> Iterator[Record]:
        """Records of all selected streams, merged in time order."""

    def kinds(self) -> set[str]:
        return {s.kind for s in self.streams()}

    def close(self) -> None:
        """Release the reader's files; a closed recording refuses to be read again (as a bag must)."""
        self._closed = True

    def _check_open(self) -> None:
        if self._closed:
            raise ReaderError(f"{self.path}: recording is closed")

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def with_next(items: Iterable[T], n: int) -> Iterator[tuple[T, list[T]]]:
    """Each item with (up to) the ``n`` that follow it, reading at most ``n`` ahead (for neighbour votes)."""
    window: list[T] = []
    source = iter(items)
    done = False
    while True:
        while not done and len(window) < n + 1:
            try:
                window.append(next(source))
            except StopIteration:
                done = True
        if not window:
            return
        yield window[0], window[1:]
        window.pop(0)


STAMP_GLITCH_GAP_NS = 1_000_000_000  # a step (either way) longer than this must be confirmed by the next items
STAMP_GLITCH_END_GAP_NS = 600_000_000_000  # the first and last items: a step of more than this from the rest
STAMP_GLITCH_VOTES = 4  # items after each one that vote on its stamp
# Records in a row more than STAMP_GLITCH_GAP_NS behind the stream: its clock stepped back for good (a driver or
# sensor clock reset), and every later record would be dropped as out of order, counted but lost. One error instead.
STAMP_STEP_BACK_RECORDS = 20


def drop_stamp_glitches(
    items: Iterable[T],
    stamp_of: Callable[[T], int],
    skipped: SkipCounter,
    stream: str,
    what: str = "records",
    gap_ns: int = STAMP_GLITCH_GAP_NS,
    end_gap_ns: int = STAMP_GLITCH_END_GAP_NS,
    votes: int = STAMP_GLITCH_VOTES,
) -> Iterator[T]:
    """Drop (count) items whose stamp was thrown far off the stream's, told by their neighbours.

    A stamp can be damaged without failing any checksum (a logger's or a capture's clock field, a sensor counter
    that glitched). One thrown ahead would sort to the end of the stream (a recording "spanning" 27 hours, a real-time
    replay that waits for it), and one at the start would make every later item look out of order. So each item is
    judged by the next ``votes``: one more than ``gap_ns`` ahead of the last kept stamp is dropped when most of them
    are more than ``gap_ns`` before it, one more than ``gap_ns`` behind when most of them are more than ``gap_ns``
    after it (a real gap in the stream is kept: the next items carry on from it; so is a clock that steps back for
    good, left to the caller's ordering). The first item is dropped when most of the next ones are more than
    ``gap_ns`` before it, or more than ``end_gap_ns`` after it; the last one when it is more than ``end_gap_ns``
    after the one before, or more than ``gap_ns`` before it.
    """
    last: int | None = None
    def most_before(nxt, lim: int) -> bool:
        return 2 * sum(a < lim for a, _ in nxt) > len(nxt)

    def most_after(nxt, lim: int) -> bool:
        return 2 * sum(a > lim for a, _ in nxt) > len(nxt)

    for (t, item), nxt in with_next(((int(stamp_of(it)), it) for it in items), votes):
        if last is not None and abs(t - last) <= gap_ns:  # the common case: nothing to vote on
            glitch = False
        elif last is None:
            glitch = bool(nxt) and (most_before(nxt, t - gap_ns) or most_after(nxt, t + end_gap_ns))
        elif t > last:  # ahead: a glitch when the next ones are back before it
            glitch = most_before(nxt, t - gap_ns) if nxt else t - last > end_gap_ns
        else:  # behind: a glitch when the next ones do not carry on from it
            glitch = most_after(nxt, t + gap_ns) if nxt else True
        if glitch:
            skipped.skip(stream, f"{what} with a stamp far off their neighbours")
        else:
            last = t
            yield item


def _ordered(name: str, records: Iterable[Record], skipped: SkipCounter, window_ns: int,
             where: str | None = None) -> Iterator[Record]:
    """Re-order one stream within ``window_ns`` and drop (count) records that arrive later than that.

    Exact duplicates of a stamp already emitted are dropped too: two IMU samples at one instant are one sample
    logged twice. Stamps thrown far ahead are dropped first (:func:`drop_stamp_glitches`). A clock that steps back
    for good (``STAMP_STEP_BACK_RECORDS``) raises ReaderError, prefixed with ``where`` (the file).
    """
    heap: list[tuple[int, int, Record]] = []
    last_out: int | None = None
    counter = itertools.count()
    n_back, back_t = 0, 0  # records in a row far behind the stream (a clock stepped back?), the first one's stamp
    newest = None  # the newest stamp taken
    for n, rec in enumerate(drop_stamp_glitches(records, _stamp, skipped, name)):
        t = rec.t_ns
        if last_out is not None and t <= last_out:
            skipped.skip(name, "duplicate stamps" if t == last_out else "out-of-order stamps")
            n_back, back_t = (n_back + 1, back_t if n_back else t) if t < last_out - STAMP_GLITCH_GAP_NS else (0, 0)
            if n_back >= STAMP_STEP_BACK_RECORDS:
                raise ReaderError(
                    f"{where + ': ' if where else ''}stream {name}: the clock steps back by "
                    f"{(newest - back_t) * 1e-9:.3f} s at record {n - n_back + 2} and stays back ({n_back} records so "
                    "far): every later record would be dropped as out of order; split the recording there")
            continue
        n_back = 0
        newest = t if newest is None else max(newest, t)
        heapq.heappush(heap, (t, next(counter), rec))
        while heap and heap[0][0] < t - window_ns:
            tt, _, r = heapq.heappop(heap)
            if last_out is not None and tt == last_out:  # its twin was still in the window when it came
                skipped.skip(name, "duplicate stamps")
                continue
            last_out = tt
            yield r
    while heap:
        tt, _, r = heapq.heappop(heap)
        if last_out is not None and tt == last_out:
            skipped.skip(name, "duplicate stamps")
            continue
        last_out = tt
        yield r


def merge_in_time(
    streams: dict[str, Iterable[Record]], skipped: SkipCounter, reorder_window_ns: int = 200_000_000,
    where: str | None = None,
) -> Iterator[Record]:
    """Merge per-stream iterables into one time-ordered iterator.

    Each stream is first re-ordered within ``reorder_window_ns`` (driver stamps jitter), then the streams are merged
    with a heap, ties broken by stream name so that the output is deterministic. ``where`` (the file) prefixes the
    error of a stream whose clock steps back for good.
    """

    def keyed(name: str, it: Iterable[Record]) -> Iterator[tuple[int, str, int, Record]]:
        # a function, not a nested generator expression: that would bind ``name`` late (every stream would get
        # the last stream's name, and equal stamps would then compare records)
        for i, rec in enumerate(_ordered(name, it, skipped, reorder_window_ns, where)):
            yield rec.t_ns, name, i, rec

    ordered = [keyed(name, it) for name, it in sorted(streams.items())]
    for _, _, _, rec in heapq.merge(*ordered):
        yield rec


def _named(rec: Recording, topics: Sequence[str] | None) -> Recording:
    """``rec`` when ``topics`` is None or names exactly its streams; else one error. Only bags select streams by
    name: the other readers select by kind, and a name they were handed used to be ignored silently (a KITTI folder
    asked for ``/odom`` yielded its ground truth)."""
    if not topics:
        return rec
    streams = rec.streams()
    names = [s.name for s in streams]
    missing = [t for t in topics if t not in names]
    if missing or set(topics) != set(names):
        rec.close()
        what = (f"stream(s) {', '.join(missing)} not in this recording" if missing
                else "this reader selects its streams by kind, not by name")
        raise StreamSelectionError(f"{rec.path}: {what} (streams: {', '.join(names) or 'none'})", streams)
    return rec


class StreamSelectionError(ReaderError):
    """Streams asked for by name that a reader without name selection does not have (``streams``: what it has)."""

    def __init__(self, message: str, streams: list[StreamInfo]) -> None:
        super().__init__(message)
        self.streams = streams


def open_recording(
    path: str | Path,
    topics: Sequence[str] | None = None,
    kinds: Sequence[str] | None = None,
    **options,
) -> Recording:
    """Open a recording and return a :class:`Recording` that yields time-ordered records.

    Recognised: ROS 1 ``.bag``; ROS 2 bag folders (sqlite3 or mcap) and bare ``.mcap``/``.db3`` files; KITTI
    folders (odometry and raw layouts); Velodyne ``.pcap`` captures; VectorNav binary (``.vnbin``) and ASCII
    (``.txt``/``.log`` of ``$VN...`` sentences) streams.

    topics: explicit topic (or stream) names to read, overriding the by-message-type search.
    kinds: keep only these record kinds (lidar, imu, gnss, camera, truth).
    options: reader-specific keyword options, passed to the reader's constructor (an unknown one is a TypeError):
    :class:`hw.rosbag.RosbagRecording` (``scan_period_s``, ``point_time_unit``, ``lidar_model``, ...),
    :class:`hw.kitti.KittiRecording` (``truth_t0_s``, ``gnss_origin_lla``, ``time_offset_s``, ``scan_period_s``,
    ``sequence``), :class:`hw.velodyne.PcapRecording` (``lidar_model``, ``port``, ``min_range_m``, ...),
    :class:`hw.vectornav.VectorNavRecording` (``imu_source``, ``ascii_rate_hz``).
    """
    p = Path(path)
    for what, names in (("topics", topics), ("kinds", kinds)):
        if isinstance(names, str | bytes):
            # a bare string is a sequence of characters: '/imu' asked for topics '/', 'i', 'm', 'u'
            raise ReaderError(f"{p}: {what} must be a list of names, got the string {names!r} (use [{names!r}])")
    if not p.exists():
        raise FileNotFoundError(f"recording not found: {p}")
    if kinds is not None:
        unknown = set(kinds) - set(KINDS)
        if unknown:
            raise ReaderError(f"{p}: unknown record kind(s) {sorted(unknown)}; known: {', '.join(KINDS)}")
    suffix = p.suffix.lower()
    if p.is_dir():
        if (p / "metadata.yaml").exists() or any(p.glob("*.mcap")) or any(p.glob("*.db3")):
            from hw.rosbag import RosbagRecording

            return RosbagRecording(p, topics=topics, kinds=kinds, **options)
        from hw.kitti import is_kitti_folder

        if is_kitti_folder(p):
            from hw.kitti import KittiRecording

            return _named(KittiRecording(p, kinds=kinds, **options), topics)
        raise ReaderError(
            f"{p}: folder is neither a ROS 2 bag (metadata.yaml, *.mcap, *.db3) nor a KITTI folder "
            "(velodyne/ or oxts/ or KittiEquivBiasedImu.txt)"
        )
    if suffix in (".bag", ".mcap", ".db3"):
        from hw.rosbag import RosbagRecording

        return RosbagRecording(p, topics=topics, kinds=kinds, **options)
    if suffix in (".pcap", ".pcapng"):
        from hw.velodyne import PcapRecording

        return _named(PcapRecording(p, kinds=kinds, **options), topics)
    if suffix in (".vnbin", ".vn"):
        from hw.vectornav import VectorNavRecording

        return _named(VectorNavRecording(p, kinds=kinds, **options), topics)
    if suffix in (".txt", ".log", ".nmea", ".csv"):
        from hw.vectornav import VectorNavRecording, looks_like_vn_ascii

        if looks_like_vn_ascii(p):
            return _named(VectorNavRecording(p, kinds=kinds, **options), topics)
        if p.stat().st_size == 0:
            raise ReaderError(f"{p}: empty file (0 bytes), no VectorNav ASCII sentences")
    if suffix == ".tlog":  # saa info lists one, so a user tries open_recording on it
        raise ReaderError(
            f"{p}: a MAVLink telemetry log holds autopilot telemetry, not sensor records: read it with "
            "hw.mavlink.TlogReader (decoded telemetry) or hw.mavlink.read_tlog (raw messages)"
        )
    raise ReaderError(
        f"{p}: unrecognised recording format '{suffix or p.name}' "
        "(expected .bag, ROS 2 bag folder/.mcap/.db3, KITTI folder, .pcap, .vnbin or VectorNav ASCII)"
    )
