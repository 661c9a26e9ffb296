"""ROS 1 ``.bag`` and ROS 2 bag (sqlite3, mcap) reader yielding :mod:`hw.records` in header-stamp order.

Streams are found by message type (table below); ``topics=[...]`` overrides the search. Time is always
``header.stamp`` (the sensor driver's stamp), never the bag's record time, which is when a logger got the message.

==================================  =======  =====================================================================
message type                        kind     record
==================================  =======  =====================================================================
sensor_msgs/PointCloud2             lidar    LidarScan (see :mod:`hw.pointcloud2` for the layouts and per-point time)
velodyne_msgs/VelodyneScan          lidar    LidarScan decoded from the raw packets by :mod:`hw.velodyne`
sensor_msgs/Imu                     imu      ImuSample (orientation only when orientation_covariance[0] != -1)
sensor_msgs/NavSatFix               gnss     GnssFix (NO_FIX kept as status; covariance default when "unknown")
geometry_msgs/PoseStamped           truth    PoseStamped, child "intruder" if the topic name contains it, else "body"
nav_msgs/Odometry                   truth    PoseStamped of ``pose.pose`` (same child rule)
sensor_msgs/Image, CompressedImage  camera   CameraFrame, BGR8 or mono8 (decoded with OpenCV)
std_msgs/String                     json     only when its topic is asked for: :class:`JsonMessage` (record time)
==================================  =======  =====================================================================

Bags that were never closed (a writer killed by SIGKILL, see :mod:`hw.bag_writer`) are read too: an mcap without
its summary and footer is salvaged up to its last complete record into a temporary copy (so is one whose summary, the
index at its end, is damaged: its records are scanned instead, and that is counted in ``skipped``), and an sqlite3 database
with a left-over ``-wal``/``-journal`` file is recovered by SQLite itself in a temporary copy (the original may be
read-only). A truncated sqlite3 file (a copy cut short, a full disk) is salvaged page by page into a temporary copy
(:func:`salvage_sqlite`): the missing pages, and the messages lost with them where the bag's metadata row tells, are
counted in ``skipped``. A folder without ``metadata.yaml`` is read from the storage file inside it. Where a folder's
``metadata.yaml`` disagrees with its storage files (counts, types, topics), the counts of what is read come from the
storage and ``RosbagRecording.notes`` says what disagrees; topics that are not read are listed by ``unread_topics``.

Damage confined to one message (undecodable payload, NaN points, a stamp that goes backwards, an empty scan) is
skipped and counted in ``skipped``, and so is an mcap chunk whose CRC fails, a ROS 1 chunk that does not
decompress (their messages are counted as lost, the other chunks are read) and a ROS 1 message record that does not
parse; damage that stops the file from being read raises one :class:`ReaderError` naming the file, the
topic/connection and the message index.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import re
import shutil
import sqlite3
import struct
import tempfile
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hw.errors import ConfigError, DecodeError, ReaderError, RecordError
from hw.pointcloud2 import _UNIT_NS, decode_cloud
from hw.recording import Recording, StreamInfo, merge_in_time
from hw.records import (
    MAX_IMU_ACCEL_MPS2,
    MAX_IMU_GYRO_RADPS,
    CameraFrame,
    GnssFix,
    GnssStatus,
    ImuSample,
    PoseStamped,
    Record,
)

__all__ = ["JsonMessage", "RosbagRecording", "VELODYNE_MSG_DEFS", "register_custom_types"]

MSGTYPE_KIND = {
    "sensor_msgs/msg/PointCloud2": "lidar",
    "velodyne_msgs/msg/VelodyneScan": "lidar",
    "sensor_msgs/msg/Imu": "imu",
    "sensor_msgs/msg/NavSatFix": "gnss",
    "geometry_msgs/msg/PoseStamped": "truth",
    "nav_msgs/msg/Odometry": "truth",
    "sensor_msgs/msg/Image": "camera",
    "sensor_msgs/msg/CompressedImage": "camera",
    "std_msgs/msg/String": "json",
}
# Kinds found automatically; json topics only when named.
AUTO_KINDS = ("lidar", "imu", "gnss", "camera", "truth")

# velodyne_msgs (ROS 1 and ROS 2 definitions are the same text).
VELODYNE_MSG_DEFS = {
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    "velodyne_msgs/msg/VelodyneScan": "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
}

_MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True, slots=True)
class JsonMessage:
    """A ``std_msgs/String`` carrying JSON (telemetry, setpoints). ``t_ns`` is the bag record time (no header)."""

    t_ns: int
    topic: str
    value: Any


ROS1_MAGIC = b"#ROSBAG V2.0\n"


def register_custom_types(typestore) -> None:
    """Register the message types this project reads that the stock typestores lack (velodyne_msgs)."""
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for name, text in VELODYNE_MSG_DEFS.items():
        if name not in typestore.fielddefs:
            types.update(get_types_from_msg(text, name))
    if types:
        typestore.register(types)


def _stamp_ns(header) -> int:
    ns = int(header.stamp.nanosec)
    if not 0 <= ns < 1_000_000_000:  # a damaged field would shift the stamp by seconds, silently
        raise DecodeError(f"header stamp nanoseconds {ns} not in [0, 1e9)")
    return int(header.stamp.sec) * 1_000_000_000 + ns


def _quat_xyzw_to_wxyz(q) -> np.ndarray | None:
    """Unit quaternion (w, x, y, z) from a message's (x, y, z, w); None when it is not near unit (unset)."""
    arr = np.array([q.w, q.x, q.y, q.z], dtype=np.float64)
    n = float(np.linalg.norm(arr))
    if not np.isfinite(n) or abs(n - 1.0) > 1e-2:
        return None
    # keep an exactly-unit quaternion bit for bit; renormalise those a float32 driver rounded
    return arr if abs(n - 1.0) < 1e-12 else arr / n


def _rotation_from_wxyz(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# ------------------------------------------------------------------------------------------------ unclosed bags


def _mcap_has_footer(path: Path) -> bool:
    size = path.stat().st_size
    if size < 8 + 37:
        return False
    with path.open("rb") as f:
        f.seek(-37, 2)
        tail = f.read(37)
    return tail[-8:] == _MCAP_MAGIC and tail[0] == 0x02


def salvage_mcap(path: Path, out_dir: Path) -> tuple[Path, int]:
    """Copy the complete records of an mcap without a valid footer into ``out_dir`` and close the copy properly.

    Returns (path of the copy, number of bytes dropped at the end). The copy has a DataEnd record and a footer
    without summary, which rosbags reads by scanning. Raises ReaderError when not even the header is intact.
    """
    data = path.read_bytes()
    if data[:8] != _MCAP_MAGIC:
        raise ReaderError(f"{path}: not an mcap file (bad magic at offset 0)")
    pos = 8
    good_end = None
    while pos + 9 <= len(data):
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > len(data) or op in (0x00, 0x02, 0x0F) or op > 0x0F:
            break  # incomplete record, or the start of a (damaged) summary/footer: keep what precedes it
        if op == 0x01:
            good_end = end
        elif good_end is None:
            raise ReaderError(f"{path}: offset {pos}: first record is not an mcap header")
        else:
            good_end = end
        pos = end
    if good_end is None:
        raise ReaderError(f"{path}: offset 8: mcap header record incomplete")
    out = out_dir / path.name
    with out.open("wb") as f:
        f.write(data[:good_end])
        f.write(b"\x0f" + struct.pack("<QI", 4, 0))  # DataEnd, no CRC
        f.write(b"\x02" + struct.pack("<QQQI", 20, 0, 0, 0))  # Footer: no summary
        f.write(_MCAP_MAGIC)
    return out, len(data) - good_end


def recover_sqlite(path: Path, out_dir: Path) -> Path:
    """Let SQLite replay a left-over WAL (or roll back a hot journal) in a copy of ``path`` inside ``out_dir``."""
    out = out_dir / path.name
    shutil.copy2(path, out)
    for suffix in ("-wal", "-journal"):
        side = path.with_name(path.name + suffix)
        if side.exists():
            shutil.copy2(side, out.with_name(out.name + suffix))
    try:
        conn = sqlite3.connect(str(out))
        try:
            conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            conn.execute("SELECT count(*) FROM messages").fetchone()
            conn.execute("PRAGMA journal_mode=DELETE")
        finally:
            conn.close()
    except sqlite3.DatabaseError as err:
        raise ReaderError(f"{path}: sqlite3 database cannot be recovered: {err}") from err
    return out


def _sqlite_missing_pages(path: Path) -> int:
    """Pages an sqlite3 file's header says it has that are not in the file (0: complete, or nothing to tell by)."""
    with path.open("rb") as f:
        head = f.read(100)
    if len(head) < 100 or head[:16] != b"SQLite format 3\x00":
        return 0  # the magic check names what it is
    (page_size,) = struct.unpack_from(">H", head, 16)
    page_size = 65536 if page_size == 1 else page_size
    (n_pages,) = struct.unpack_from(">I", head, 28)
    # the header's page count holds only when its "version valid for" matches the change counter
    if page_size < 512 or head[24:28] != head[92:96]:
        return 0
    return max(0, n_pages - path.stat().st_size // page_size)


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    """An sqlite3 varint at ``pos``: (value, position after it)."""
    v = 0
    for i in range(8):
        b = buf[pos + i]
        v = (v << 7) | (b & 0x7F)
        if b < 0x80:
            return v, pos + i + 1
    return (v << 8) | buf[pos + 8], pos + 9


_INT_WIDTHS = {1: 1, 2: 2, 3: 3, 4: 4, 5: 6, 6: 8, 8: 0, 9: 0}  # sqlite3 record serial type -> integer bytes


def _leaf_messages(data, page_size: int, reserved: int) -> Iterator[tuple[int, int, int, bytes]]:
    """(id, topic_id, timestamp, data) of every rosbag2 ``messages`` row stored on a table leaf page of ``data``
    (whole pages of an sqlite3 file), read from the pages themselves: a row whose page SQLite cannot reach any more
    (an interior page of the tree was cut off) is found here. A row is taken only when it has the messages table's
    shape (rowid alias, two integers, a blob) and its payload, overflow pages included, is complete."""
    usable = page_size - reserved
    n_pages = len(data) // page_size
    max_local = usable - 35
    min_local = (usable - 12) * 32 // 255 - 23
    for page in range(n_pages):
        base = page * page_size
        hdr = base + (100 if page == 0 else 0)
        if data[hdr] != 0x0D:
            continue
        (n_cells,) = struct.unpack_from(">H", data, hdr + 3)
        for c in range(n_cells):
            try:
                (off,) = struct.unpack_from(">H", data, hdr + 8 + 2 * c)
                pos = base + off
                size, pos = _varint(data, pos)
                rowid, pos = _varint(data, pos)
                if size <= max_local:
                    payload = data[pos: pos + size]
                else:
                    k = min_local + (size - min_local) % (usable - 4)
                    local = k if k <= max_local else min_local
                    parts = [data[pos: pos + local]]
                    (nxt,) = struct.unpack_from(">I", data, pos + local)
                    got, hops = local, 0
                    while got < size and 0 < nxt <= n_pages and hops < n_pages:
                        o = (nxt - 1) * page_size
                        take = min(usable - 4, size - got)
                        parts.append(data[o + 4: o + 4 + take])
                        got += take
                        (nxt,) = struct.unpack_from(">I", data, o)
                        hops += 1
                    payload = b"".join(parts)
                if len(payload) != size:
                    continue  # an overflow page past the cut
                hsize, q = _varint(payload, 0)
                types = []
                while q < hsize and len(types) < 5:
                    t, q = _varint(payload, q)
                    types.append(t)
                if len(types) != 4 or types[0] != 0 or not all(t in _INT_WIDTHS for t in types[1:3]) \
                        or types[3] < 12 or types[3] % 2:
                    continue
                q = hsize
                ints = []
                for t in types[1:3]:  # serial types 8 and 9 are the constants 0 and 1, with no bytes
                    w = _INT_WIDTHS[t]
                    ints.append(int.from_bytes(payload[q: q + w], "big", signed=True) if w else t - 8)
                    q += w
                blob = payload[q: q + (types[3] - 12) // 2]
                if len(blob) == (types[3] - 12) // 2:
                    yield rowid, ints[0], ints[1], blob
            except (IndexError, struct.error):
                continue  # a cell pointer into garbage


def salvage_sqlite(path: Path, out_dir: Path) -> tuple[Path, int, int | None]:
    """Copy what a truncated sqlite3 bag still holds into a complete database in ``out_dir``.

    SQLite refuses the whole file ("database disk image is malformed") when its header counts pages the file does
    not have. The complete pages are copied with the header's count made to match, the small tables (topics,
    schema, metadata) are copied whole, and every message whose page (and overflow pages) survived: through SQLite
    up to the first one on a missing page, then from the leaf pages themselves (:func:`_leaf_messages`), since a cut
    interior page hides leaves that are still there. Messages stream through in batches (the file is mapped, not
    read into memory). Returns (path of the copy, messages copied, messages the bag's own metadata row says it held,
    or None).
    """
    import mmap

    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(100)
    (page_size,) = struct.unpack_from(">H", head, 16)
    page_size = 65536 if page_size == 1 else page_size
    n_have = size // page_size
    if n_have < 1:
        raise ReaderError(f"{path}: sqlite3 bag cut short inside its first page ({size} bytes)")
    raw = out_dir / ("raw-" + path.name)
    shutil.copyfile(path, raw)
    with raw.open("r+b") as f:
        f.truncate(n_have * page_size)
        f.seek(28)
        f.write(struct.pack(">I", n_have))
    out = out_dir / path.name
    total = None
    n_messages = 0
    try:
        src = sqlite3.connect(f"file:{raw}?mode=ro", uri=True)
        dst = sqlite3.connect(str(out))
        try:
            objects = src.execute(
                "SELECT type, name, sql FROM sqlite_master WHERE sql IS NOT NULL AND name NOT LIKE 'sqlite_%'"
            ).fetchall()
            tables = [n for t, n, _ in objects if t == "table"]
            if "messages" not in tables:
                raise ReaderError(f"{path}: truncated sqlite3 bag has no messages table left")
            for t, _, sql in objects:
                if t == "table":
                    dst.execute(sql)
            seen: set[int] = set()
            for name in tables:
                cols = len(src.execute(f'SELECT * FROM "{name}" LIMIT 0').description)
                insert = f'INSERT INTO "{name}" VALUES ({", ".join("?" * cols)})'
                if name != "messages":
                    dst.executemany(insert, src.execute(f'SELECT * FROM "{name}"').fetchall())
                    continue
                batch: list = []

                def keep(row, batch=batch, insert=insert) -> None:
                    nonlocal n_messages
                    seen.add(row[0])
                    batch.append(row)
                    n_messages += 1
                    if len(batch) >= 256:
                        dst.executemany(insert, batch)
                        batch.clear()

                try:
                    for row in src.execute("SELECT * FROM messages"):  # one by one: all before a missing page
                        keep(row)
                except sqlite3.DatabaseError:
                    pass  # the first message on a missing page
                # the rows on pages the tree no longer reaches (a cut interior page), from the pages themselves
                topics = {r[0] for r in src.execute("SELECT id FROM topics")}
                with raw.open("rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as pages:
                    for row in _leaf_messages(pages, page_size, pages[20]):
                        if row[0] not in seen and row[1] in topics:
                            keep(row)
                dst.executemany(insert, batch)
            for t, _, sql in objects:
                if t == "index":
                    dst.execute(sql)
            dst.commit()
            if "metadata" in tables:  # a closed bag's own metadata row (rosbag2 version >= 8) says how many it held
                import yaml

                try:
                    total = int(yaml.safe_load(src.execute("SELECT metadata FROM metadata").fetchone()[0])
                                ["message_count"])
                except (yaml.YAMLError, sqlite3.DatabaseError, TypeError, KeyError, ValueError, IndexError):
                    total = None
        finally:
            src.close()
            dst.close()
    except sqlite3.DatabaseError as err:
        raise ReaderError(f"{path}: truncated sqlite3 bag cannot be salvaged: {err}") from err
    finally:
        raw.unlink(missing_ok=True)
    return out, n_messages, total


@contextlib.contextmanager
def _mcap_bad_chunks_skipped(on_bad):
    """While active, an indexed mcap read through rosbags skips (and reports to ``on_bad(chunk, n_messages)``) a chunk
    whose CRC does not match instead of ending the whole read there: the chunk's messages are lost, the others are
    read. rosbags checks the CRC in the module-level ``msgsrc`` generator it makes per chunk when a read starts; the
    wrapper is what those generators are made from while this is active (reading is single-threaded)."""
    from rosbags.rosbag2 import storage_mcap as sm

    orig = sm.msgsrc

    def checked(chunk, channel_map, start, stop, bio):
        gen = orig(chunk, channel_map, start, stop, bio)
        yield next(gen)  # the chunk's start-time marker: nothing read yet
        try:
            rest = list(gen)  # rosbags itself holds a chunk's messages in a list, so this costs no more memory
        except sm.ReaderError as err:
            if "checksum" not in str(err).lower():
                raise
            on_bad(chunk, sum(chunk.channel_count.get(cid, 0) for cid in channel_map))
            return
        yield from rest

    sm.msgsrc = checked
    try:
        yield
    finally:
        sm.msgsrc = orig


def _sqlite_damage(err: Exception) -> bool:
    """Whether ``err`` is SQLite's (apsw's, through rosbags) word for a damaged database page."""
    return "malformed" in str(err).lower() or type(err).__name__ == "CorruptError"


# What rosbags' mcap reader raises on opening a file whose summary is damaged, besides its own AnyReaderError: a
# length read from garbage (MemoryError, OverflowError: a read of 2**64 bytes), a record cut by it (struct.error),
# text that is no UTF-8 (a ValueError), a seek before the start (OSError), a channel with no schema (KeyError).
_MCAP_INDEX_ERRORS = (MemoryError, OverflowError, struct.error, OSError, KeyError, ValueError)


def _open_error_text(err: BaseException) -> str:
    """rosbags' error on one line (its YAML errors span lines); a length or offset read from garbage says so."""
    reason = " ".join(str(err).split())
    if isinstance(err, MemoryError | OverflowError | struct.error):
        return f"a damaged length or offset field ({type(err).__name__}{': ' + reason if reason else ''})"
    return reason


def _zstd_error() -> type[Exception]:
    """The zstd module's error class, from where rosbags takes zstd (Python 3.14's, else the backport)."""
    try:
        from compression import zstd
    except ImportError:
        from backports import zstd
    return zstd.ZstdError


class _NotDecompressed(bytes):
    """The raw bytes of a message-compressed bag's message that do not decompress, with the decompressor's error."""

    error = ""


@contextlib.contextmanager
def _undecompressable_messages_kept():
    """While active, a ROS 2 bag compressed per message (compression_mode: message) yields a message whose zstd data
    does not decompress as :class:`_NotDecompressed` instead of ending the whole read there (rosbags decompresses
    inside its message generator, which an exception would end): the decoder counts it and the read goes on."""
    from rosbags.rosbag2 import reader as r2

    orig = r2.zstd
    errors = (_zstd_error(), EOFError)

    class Kept:
        def __getattr__(self, name):
            return getattr(orig, name)

        @staticmethod
        def decompress(data):
            try:
                return orig.decompress(data)
            except errors as err:
                out = _NotDecompressed(data)
                out.error = f"{type(err).__name__}: {err}"
                return out

    r2.zstd = Kept()
    try:
        yield
    finally:
        r2.zstd = orig


class _Ros1BadChunks:
    """Damage in a ROS 1 bag that rosbags cannot read past, taken out of its index so that a new read (from the
    last stamp yielded) goes past it: a chunk whose bz2/lz4 data does not decompress (each chunk's decompressor is
    wrapped to note a failure), or one message record that does not parse. rosbags reads the messages of the
    selected connections in the order of their merged index entries, so after ``n_read`` good messages the one that
    failed is entry ``n_read`` of that order. Not a ROS 1 reader: does nothing."""

    def __init__(self, any_reader) -> None:
        from rosbags.rosbag1 import Reader as Reader1

        readers = getattr(any_reader, "readers", [])
        self.reader = readers[0] if len(readers) == 1 and isinstance(readers[0], Reader1) else None
        self.failed: list[int] = []
        if self.reader is not None:
            for pos, ch in list(self.reader.chunks.items()):
                self.reader.chunks[pos] = ch._replace(decompressor=self._noting(pos, ch.decompressor))

    def _noting(self, pos: int, decompress):
        def run(data: bytes) -> bytes:
            try:
                return decompress(data)
            except Exception:
                self.failed.append(pos)
                raise

        return run

    def drop_failed(self, conns, n_read: int, err: Exception) -> tuple[str, int | None] | None:
        """(what was dropped, messages of ``conns`` lost with a dropped chunk, None for one record) after the read
        failed with ``err``, now out of the index; None when this is not a ROS 1 bag, nothing is left to drop, or
        ``err`` is not damage to one chunk or record (a file that cannot be read at all)."""
        if self.reader is None:
            return None
        from io import BytesIO

        from rosbags.rosbag1 import ReaderError as Ros1Error

        if not self.failed and not isinstance(err, Ros1Error | AssertionError | struct.error | KeyError):
            return None

        wanted = {c.id for c in conns}
        order = sorted(e for cid in wanted for e in self.reader.indexes.get(cid, ()))
        if n_read >= len(order):
            return None
        bad = order[n_read]
        chunk = self.failed.pop() if self.failed else None
        self.failed.clear()
        # rosbags closed the chunk it had open before trying the failed one: no chunk is open now
        self.reader.current_chunk = (-1, BytesIO())
        lost = 0
        for cid, entries in self.reader.indexes.items():
            kept = [e for e in entries if (e.chunk_pos != chunk if chunk is not None else e != bad)]
            lost += (len(entries) - len(kept)) if cid in wanted else 0
            self.reader.indexes[cid] = kept
        if chunk is not None:
            return "chunks that do not decompress", lost
        return "message records that do not parse", None


# ------------------------------------------------------------------------------------------------ the reader


MAX_SCAN_PERIOD_S = 1.0  # a spinning LIDAR turns at 5-20 Hz; a longer "period" is a unit slip (ms, ns)


def _check_options(scan_period_s, point_time_unit, point_time_absolute, reorder_window_ns) -> None:
    """:class:`ConfigError` naming a bad reader option. Unchecked, a NaN scan_period_s stamped azimuth-timed scans
    at -7.8e18 ns (numpy cast warning), one in ns made a sweep last three years, point_time_absolute="no" was truthy
    (relative times read as absolute), an unknown point_time_unit counted every cloud as a damaged message, and a
    reorder window in seconds (0.2) became 0 ns."""
    where = "RosbagRecording"
    if (isinstance(scan_period_s, bool) or not isinstance(scan_period_s, int | float | np.integer | np.floating)
            or not (np.isfinite(scan_period_s) and 0.0 < scan_period_s <= MAX_SCAN_PERIOD_S)):
        raise ConfigError(
            f"{where}: scan_period_s must be a sweep time in (0, {MAX_SCAN_PERIOD_S:g}] s, got {scan_period_s!r}")
    if point_time_unit is not None and point_time_unit not in _UNIT_NS:
        raise ConfigError(f"{where}: point_time_unit must be one of {', '.join(_UNIT_NS)} or None (detect), "
                          f"got {point_time_unit!r}")
    if point_time_absolute is not None and not isinstance(point_time_absolute, bool | np.bool_):
        raise ConfigError(f"{where}: point_time_absolute must be True, False or None (detect), "
                          f"got {point_time_absolute!r}")
    if (isinstance(reorder_window_ns, bool) or not isinstance(reorder_window_ns, int | np.integer)
            or reorder_window_ns < 0):
        raise ConfigError(f"{where}: reorder_window_ns must be an integer >= 0 (ns), got {reorder_window_ns!r}")


class RosbagRecording(Recording):
    """Records from a ROS 1 or ROS 2 bag, merged in header-stamp order.

    topics: explicit topics to read (each must exist and have a supported type); None finds them by type.
    kinds: keep only these record kinds.
    options:
      scan_period_s (0.1): sweep duration for point clouds without a per-point time field;
      point_time_unit (None = detect) 's'|'ms'|'us'|'ns', point_time_absolute (None = detect) for the time field;
      lidar_model ('VLP16'): model passed to the Velodyne packet decoder for VelodyneScan topics;
      reorder_window_ns (200 ms): how far a stream's stamps may jitter backwards before a record is dropped.
    """

    def __init__(
        self,
        path: str | Path,
        topics: Sequence[str] | None = None,
        kinds: Sequence[str] | None = None,
        *,
        scan_period_s: float = 0.1,
        point_time_unit: str | None = None,
        point_time_absolute: bool | None = None,
        lidar_model: str = "VLP16",
        reorder_window_ns: int = 200_000_000,
    ) -> None:
        super().__init__(Path(path))
        _check_options(scan_period_s, point_time_unit, point_time_absolute, reorder_window_ns)
        self.scan_period_s = float(scan_period_s)
        self.point_time_unit = point_time_unit
        self.point_time_absolute = None if point_time_absolute is None else bool(point_time_absolute)
        self.lidar_model = lidar_model
        self.reorder_window_ns = int(reorder_window_ns)
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._salvaged = False
        self._sqlite_salvaged = False  # read from a salvaged copy of a db3 with damaged pages (done at most once)
        self._typestore = None
        self._reader = None
        self._velodyne: dict = {}
        # per lidar topic: the field the point times came from ('time', 't', ...) or 'azimuth' (computed)
        self.time_sources: dict[str, str] = {}
        # the last skipped message's error, "topic message #i: reason", to show next to the skip summary
        self.last_error: str | None = None
        # where a ROS 2 bag's metadata.yaml disagrees with its storage files (what is read follows the storage)
        self.notes: list[str] = []
        self._open(topics, kinds)

    # -- opening ---------------------------------------------------------------------------------------------

    def _storage_path(self) -> Path:
        """The path handed to rosbags, after recovering an unclosed bag into a temporary copy."""
        p = self.path
        if p.is_dir():
            if (p / "metadata.yaml").exists():
                files = [f for f in sorted(p.iterdir()) if f.suffix in (".mcap", ".db3")]
                needs_fix = any(
                    (f.suffix == ".mcap" and not _mcap_has_footer(f))
                    or (f.suffix == ".db3" and (self._has_sidecar(f) or _sqlite_missing_pages(f) > 0))
                    for f in files
                )
                if not needs_fix:
                    if p.suffix.lower() != ".bag":
                        return p
                    # rosbags takes any path ending in .bag for ROS 1; a ROS 2 bag folder named x.bag (as
                    # `saa sim flight --out x.bag` writes) goes in through a suffix-free link to it
                    self._tmp = tempfile.TemporaryDirectory(prefix="saa-bag-")
                    link = Path(self._tmp.name) / (p.stem or "bag")
                    link.symlink_to(p.resolve(), target_is_directory=True)
                    return link
            files = sorted(list(p.glob("*.mcap")) + list(p.glob("*.db3")))
            if not files:
                raise ReaderError(f"{p}: ROS 2 bag folder holds no .mcap or .db3 storage file")
            if len(files) > 1:
                raise ReaderError(
                    f"{p}: no usable metadata.yaml and {len(files)} storage files "
                    f"({', '.join(f.name for f in files)}); run 'ros2 bag reindex' or open one file"
                )
            p = files[0]
        if p.suffix == ".mcap" and not _mcap_has_footer(p):
            self._tmp = tempfile.TemporaryDirectory(prefix="saa-mcap-")
            fixed, dropped = salvage_mcap(p, Path(self._tmp.name))
            self._salvaged = True
            if dropped:
                self.skipped.skip(p.name, "bytes of an incomplete last record (unclosed mcap)", dropped)
            return fixed
        if p.suffix == ".db3" and self._has_sidecar(p):
            self._tmp = tempfile.TemporaryDirectory(prefix="saa-db3-")
            return recover_sqlite(p, Path(self._tmp.name))
        if p.suffix == ".db3" and (missing := _sqlite_missing_pages(p)):
            self._tmp = tempfile.TemporaryDirectory(prefix="saa-db3-")
            fixed, copied, total = salvage_sqlite(p, Path(self._tmp.name))
            self.skipped.skip(p.name, "pages missing from a truncated sqlite3 bag", missing)
            if total is not None and total > copied:
                self.skipped.skip(p.name, "messages lost with those pages (the bag's metadata count)", total - copied)
            return fixed
        return p

    def _check_magic(self, storage: Path) -> None:
        """A single file must start like the format its name says (a PNG named x.bag fails here, by name)."""
        if not storage.is_file():
            return
        expected = {".bag": ROS1_MAGIC, ".mcap": b"\x89MCAP0\r\n", ".db3": b"SQLite format 3\x00"}.get(
            storage.suffix.lower()
        )
        if expected is None:
            return
        with storage.open("rb") as fh:
            head = fh.read(len(expected))
        if head != expected:
            kind = {ROS1_MAGIC: "ROS 1 bag", b"SQLite format 3\x00": "sqlite3 (ROS 2) bag"}.get(expected, "mcap file")
            self.close()
            raise ReaderError(
                f"{self.path}: not a {kind}: starts with {head[:16]!r} at offset 0 (expected {expected!r})"
                if head
                else f"{self.path}: empty file (0 bytes), not a {kind}"
            )

    def _check_metadata(self, storage: Path) -> None:
        """A ROS 2 bag folder's metadata.yaml must be a mapping holding ``rosbag2_bagfile_information`` (rosbags
        reports anything else in Python's words: "'NoneType' object is not subscriptable" for an empty file)."""
        meta = storage / "metadata.yaml"
        if not meta.is_file():
            return
        import yaml

        try:
            doc = yaml.safe_load(meta.read_bytes())
        except yaml.YAMLError:
            return  # rosbags' own YAML error names the file and the line

        def kind(v) -> str:
            return {list: "a list", str: "a string", int: "a number", float: "a number", bool: "a boolean"}.get(
                type(v), type(v).__name__)

        info = doc.get("rosbag2_bagfile_information") if isinstance(doc, dict) else None
        if doc is None:
            what = "empty (no YAML document)"
        elif not isinstance(doc, dict):
            what = f"the top level is {kind(doc)}, not a mapping"
        elif "rosbag2_bagfile_information" not in doc:
            what = f"no rosbag2_bagfile_information (top-level keys: {', '.join(map(str, doc)) or 'none'})"
        elif info is None:
            what = "rosbag2_bagfile_information is empty"
        elif not isinstance(info, dict):
            what = f"rosbag2_bagfile_information is {kind(info)}, not a mapping"
        else:
            return
        self.close()
        raise ReaderError(f"{self.path}: cannot open bag: metadata.yaml: {what}")

    def _message_counts(self, by_topic: dict[str, list]) -> dict[str, int]:
        """Messages per topic that a read will give. rosbags takes a ROS 2 bag folder's topics, types and counts from
        metadata.yaml and reads, of each storage file, only the messages of a connection that matches one listed
        there (topic, type, serialization and type hash); the storage files know their own counts. Where the two
        disagree (an edited or damaged metadata.yaml) the storage's count of what will be read is used (so a topic
        the metadata undercounts is read to its end) and ``notes`` says what disagrees."""
        from rosbags.rosbag2 import Reader as Reader2
        from rosbags.rosbag2.reader import DirectoryReader

        counts = {t: sum(c.msgcount for c in cs) for t, cs in by_topic.items()}
        for reader in self._reader.readers:
            if not (isinstance(reader, Reader2) and isinstance(reader.storage, DirectoryReader)):
                continue  # a ROS 1 bag's index, or one storage file read alone: its counts are its own
            listed = reader.storage.connections
            readable = dict.fromkeys(counts, 0)
            unlisted: dict[str, list] = {}
            for st in reader.storage.storages:
                for x in st.connections:
                    if any(y.topic == x.topic and y.msgtype == x.msgtype and y.ext == x.ext
                           and (not x.digest or not y.digest or y.digest == x.digest) for y in listed):
                        readable[x.topic] += x.msgcount
                    else:
                        unlisted.setdefault(x.topic, []).append(x)
            for t, n in readable.items():
                extra = unlisted.pop(t, [])
                if n != counts[t] or extra:
                    mtype = by_topic[t][0].msgtype
                    note = f"{t}: metadata.yaml says {counts[t]} messages"
                    if extra:
                        note += f" of {mtype}, the storage holds {n} of that type"
                        note += "".join(f", and {x.msgcount} of {x.msgtype}" + (
                            " with another type hash" if x.msgtype == mtype else "") + " (not read)" for x in extra)
                    else:
                        note += f", the storage holds {n}"
                    self.notes.append(note)
                counts[t] = n
            for t, xs in sorted(unlisted.items()):
                for x in xs:
                    self.notes.append(f"{t}: {x.msgcount} messages of {x.msgtype} in the storage that metadata.yaml "
                                      "does not list (not read)")
        return counts

    def _sqlite_file(self) -> Path | None:
        """The one sqlite3 storage file of this bag (a .db3, or a folder holding one and nothing else to read), when
        it has not been salvaged yet; None otherwise."""
        if self._sqlite_salvaged:
            return None
        p = self.path
        if p.is_file():
            db = p if p.suffix.lower() == ".db3" else None
        else:
            files = sorted(p.glob("*.db3"))
            db = files[0] if len(files) == 1 and not any(p.glob("*.mcap")) else None
        if db is None:
            return None
        with db.open("rb") as f:
            return db if f.read(16) == b"SQLite format 3\x00" else None

    def _open_scanned_mcap(self, err: BaseException) -> None:
        """Open the bag's one mcap file, whose summary (the index at its end) did not read, from a copy of its
        records (:func:`salvage_mcap`), scanned in file order as an unclosed one is; ``err`` is raised again when
        there is no such file or the copy does not open either (the damage is not the summary's)."""
        from rosbags.highlevel import AnyReader

        p = self.path
        files = [p] if p.is_file() else sorted(p.glob("*.mcap")) if not any(p.glob("*.db3")) else []
        if self._salvaged or len(files) != 1 or files[0].suffix.lower() != ".mcap":
            raise err
        mc = files[0]
        try:  # the file alone: when it opens, the damage is elsewhere (the folder's metadata.yaml), said by err
            probe = AnyReader([mc], default_typestore=self._typestore)
            probe.open()
        except Exception:  # noqa: BLE001 - its summary does not read: scanned below
            pass
        else:
            probe.close()
            raise err
        if self._reader is not None:
            with contextlib.suppress(Exception):  # the reader that failed to open: closing it must not mask err
                self._reader.close()
            self._reader = None
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="saa-mcap-")
        out_dir = Path(self._tmp.name) / "scanned"
        out_dir.mkdir(exist_ok=True)
        try:
            fixed, dropped = salvage_mcap(mc, out_dir)
            reader = AnyReader([fixed], default_typestore=self._typestore)
            reader.open()
        except Exception as scan_err:  # noqa: BLE001 - rosbags raises ReaderError, struct.error, zlib errors ...
            self.close()
            raise ReaderError(f"{self.path}: cannot open bag: its mcap summary (index) does not read "
                              f"({_open_error_text(err)}), nor do its records when scanned "
                              f"({_open_error_text(scan_err)})") from err
        self._reader, self._salvaged = reader, True
        self.skipped.skip(mc.name, "mcap files whose summary (index) does not read: their records scanned instead")
        with mc.open("rb") as fh:  # the copy ends where the records stop: at DataEnd (nothing lost) or at damage
            fh.seek(mc.stat().st_size - dropped)
            if fh.read(1) != b"\x0f":
                self.skipped.skip(mc.name, "bytes not read after a damaged mcap record", dropped)

    def _salvaged_sqlite(self, db: Path) -> Path:
        """A complete copy of ``db`` with every message its pages still hold (:func:`salvage_sqlite`: through SQLite
        up to a damaged page, then from the leaf pages), what was lost counted."""
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="saa-db3-")
        out_dir = Path(self._tmp.name) / "salvaged"
        out_dir.mkdir(exist_ok=True)
        fixed, copied, total = salvage_sqlite(db, out_dir)
        self._sqlite_salvaged = True
        self.skipped.skip(db.name, "sqlite3 bags with damaged pages (read from what they still hold)")
        if total is not None and total > copied:
            self.skipped.skip(db.name, "messages lost with those pages (the bag's metadata count)", total - copied)
        return fixed

    def _reopen_salvaged(self, db: Path) -> None:
        """Go on reading from a salvaged copy of ``db``: its reader and connections replace the damaged file's."""
        from rosbags.highlevel import AnyReader

        reader = AnyReader([self._salvaged_sqlite(db)], default_typestore=self._typestore)
        reader.open()
        by_topic: dict[str, list] = {}
        for c in reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        old, self._reader = self._reader, reader
        self._connections = {t: by_topic.get(t, []) for t in self._selected}
        try:
            old.close()
        except Exception:  # noqa: BLE001 - the damaged file's reader: closing it must not mask the read
            pass

    @staticmethod
    def _has_sidecar(db: Path) -> bool:
        return any(db.with_name(db.name + s).exists() for s in ("-wal", "-journal"))

    def _open(self, topics: Sequence[str] | None, kinds: Sequence[str] | None) -> None:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        default = get_typestore(Stores.ROS2_HUMBLE)
        register_custom_types(default)
        self._typestore = default
        storage = self._storage_path()
        self._check_magic(storage)
        self._check_metadata(storage)
        try:
            try:
                self._reader = AnyReader([storage], default_typestore=default)
                self._reader.open()
            except AnyReaderError as err:
                db = self._sqlite_file() if _sqlite_damage(err) else None
                if db is None:
                    self._open_scanned_mcap(err)
                else:
                    # a db3 whose damaged pages SQLite refuses at opening: read what its pages still hold
                    self._reader = AnyReader([self._salvaged_sqlite(db)], default_typestore=default)
                    self._reader.open()
            except _MCAP_INDEX_ERRORS as err:
                self._open_scanned_mcap(err)
        except (EOFError, _zstd_error()) as err:
            # a file-compressed bag (compression_mode: file) is decompressed whole on opening. EOFError must not
            # escape: click takes it for end of input at a prompt, and the CLI would say "saa: interrupted"
            self.close()
            what = "cut short" if isinstance(err, EOFError) else "damaged"
            raise ReaderError(f"{self.path}: cannot open bag: its zstd-compressed storage file is {what} "
                              f"({type(err).__name__}: {err})") from err
        except (AnyReaderError, *_MCAP_INDEX_ERRORS) as err:
            self.close()
            reason = _open_error_text(err)
            # rosbags' own words for a key missing from metadata.yaml, or one of the wrong type, do not name the file
            if missing := re.fullmatch(r"A metadata key is missing KeyError\((.*)\)\.?", reason):
                reason = f"metadata.yaml: missing key {missing.group(1)}"
            elif reason.startswith("Invalid bag metadata"):
                reason = f"metadata.yaml: {reason}"
            if storage.is_file() and storage.suffix.lower() == ".bag" and "index" in reason.lower():
                reason += " (truncated or unclosed ROS 1 bag? 'rosbag reindex' rebuilds the index)"
            raise ReaderError(f"{self.path}: cannot open bag: {reason}") from err
        by_topic: dict[str, list] = {}
        for c in self._reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        self._all_topics = {t: cs[0].msgtype for t, cs in sorted(by_topic.items())}
        self._counts = self._message_counts(by_topic)
        listing = ", ".join(f"{t}: {m}" for t, m in self._all_topics.items()) or "no topics"
        if topics:
            missing = [t for t in topics if t not in by_topic]
            if missing:
                self.close()
                raise ReaderError(f"{self.path}: topic(s) {', '.join(missing)} not in bag; it has: {listing}")
            unsupported = [t for t in topics if self._all_topics[t] not in MSGTYPE_KIND]
            if unsupported:
                self.close()
                raise ReaderError(
                    f"{self.path}: topic(s) {', '.join(f'{t} ({self._all_topics[t]})' for t in unsupported)} "
                    f"have no reader; supported types: {', '.join(sorted(MSGTYPE_KIND))}"
                )
            selected = list(dict.fromkeys(topics))
        else:
            selected = [t for t, m in self._all_topics.items() if MSGTYPE_KIND.get(m) in AUTO_KINDS]
        if kinds is not None:
            selected = [t for t in selected if MSGTYPE_KIND[self._all_topics[t]] in kinds]
        self._selected = selected
        self._connections = {t: by_topic[t] for t in selected}

    # -- API -------------------------------------------------------------------------------------------------

    @property
    def topics(self) -> dict[str, str]:
        """Every topic in the bag with its message type (selected or not)."""
        return dict(self._all_topics)

    def streams(self) -> list[StreamInfo]:
        return [
            StreamInfo(
                name=t,
                kind=MSGTYPE_KIND[self._all_topics[t]],
                msgtype=self._all_topics[t],
                count=self._counts[t],
            )
            for t in self._selected
        ]

    def unread_topics(self) -> list[tuple[StreamInfo, str]]:
        """The bag's topics that are not read, each with the reason: no reader for its type, read only when its
        topic is asked for (std_msgs/String), or not selected (``topics``/``kinds``)."""
        out = []
        for t, m in self._all_topics.items():
            if t in self._selected:
                continue
            kind = MSGTYPE_KIND.get(m)
            why = "no reader for this type" if kind is None else (
                "read only when its topic is asked for" if kind not in AUTO_KINDS else "not selected")
            out.append((StreamInfo(name=t, kind=kind or "", msgtype=m, count=self._counts[t]), why))
        return out

    def close(self) -> None:
        super().close()
        if self._reader is not None:
            try:
                self._reader.close()
            except Exception:  # noqa: BLE001 - closing a half-open reader must not mask the real error
                pass
            self._reader = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __iter__(self) -> Iterator[Record]:
        if self._reader is None:
            raise ReaderError(f"{self.path}: recording is closed")
        if not self._selected:
            return iter(())
        counts = {t: self._counts[t] for t in self._selected}
        demux = _Demux(self._raw_messages(), counts)
        streams = {t: self._decode_stream(t, demux.stream(t)) for t in self._selected if counts[t] > 0}
        sensor = {t: it for t, it in streams.items() if MSGTYPE_KIND[self._all_topics[t]] != "json"}
        logs = [it for t, it in streams.items() if t not in sensor]
        merged = merge_in_time(sensor, self.skipped, self.reorder_window_ns, where=str(self.path))
        if not logs:
            return merged
        # JSON logs are stamped with the bag record time (already in order) and may share a stamp legitimately
        # (two setpoints in one tick): merged as they are, without the sensor streams' duplicate-stamp check
        return heapq.merge(merged, *logs, key=lambda r: r.t_ns)

    # -- reading ---------------------------------------------------------------------------------------------

    def _raw_messages(self) -> Iterator[tuple[str, int, int, bytes]]:
        """(topic, index in topic, record time ns, raw bytes, msgtype) in file order; read errors -> ReaderError."""
        conns = [c for t in self._selected for c in self._connections[t]]
        reader = self._reader
        if self._salvaged:
            # An unindexed (salvaged) mcap is scanned in file order, which need not be time order: the per-stream
            # re-ordering downstream takes care of that, so bypass rosbags' ordered-only check.
            from rosbags.rosbag2.storage_mcap import McapReader

            storage = reader.readers[0].storage
            if not isinstance(storage, McapReader):
                raise ReaderError(f"{self.path}: salvaged copy did not open as an mcap file")
            src = storage.messages_scan(conns)
        else:
            src = reader.messages(connections=conns)
        counts = dict.fromkeys(self._selected, 0)
        last = "start of file"

        def bad_chunk(chunk, n_messages: int) -> None:
            self.skipped.skip(self.path.name, "mcap chunks with a bad checksum")
            self.skipped.skip(self.path.name, "messages in them", n_messages)
            self.last_error = f"{self.path.name}: chunk at byte {chunk.chunk_start_offset}: checksum mismatch"

        ros1 = _Ros1BadChunks(reader)
        t_last, n_at_last, resume_skip = None, 0, 0
        # record-level failures with no message read in between: a fourth ends the read. A dropped chunk resets the
        # count: it leaves the index for good, so there are at most as many of them as chunks (damaged neighbours).
        stuck_at, stuck = -1, 0
        while True:
            if self._reader is None:  # closed under a live iterator: rosbags would fail as if the file were damaged
                raise ReaderError(f"{self.path}: recording was closed while it was being read")
            try:
                with _mcap_bad_chunks_skipped(bad_chunk), _undecompressable_messages_kept():
                    conn, t_rec, raw = next(src)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - rosbags raises ReaderError, OSError, struct.error, zlib ...
                n_read = sum(counts.values())
                stuck = stuck + 1 if n_read == stuck_at else 1
                stuck_at = n_read
                dropped = ros1.drop_failed(conns, n_read, err) if stuck <= 3 else None
                if dropped is not None:
                    # ROS 1: the chunk that does not decompress, or the one message record that does not parse,
                    # is dropped from the index and the read resumes at the last stamp yielded, past the messages
                    # already yielded at it.
                    what, lost = dropped
                    self.skipped.skip(self.path.name, what)
                    if lost is not None:  # a whole chunk
                        self.skipped.skip(self.path.name, "messages in them", lost)
                        stuck = 0
                    self.last_error = f"{self.path.name}: after {last}: {type(err).__name__}: {err}"
                    src = ros1.reader.messages(connections=conns, start=t_last)
                    resume_skip = n_at_last if t_last is not None else 0
                    continue
                db = self._sqlite_file() if _sqlite_damage(err) else None
                if db is not None:
                    # a damaged page of a db3 met mid-read: go on from a salvaged copy, from the last stamp
                    # yielded, past the messages already yielded at it (those before it are not read again)
                    self._reopen_salvaged(db)
                    self.last_error = f"{self.path.name}: after {last}: {type(err).__name__}: {err}"
                    conns = [c for t in self._selected for c in self._connections[t]]
                    reader = self._reader
                    src = reader.messages(connections=conns, start=t_last)
                    resume_skip = n_at_last if t_last is not None else 0
                    continue
                raise ReaderError(
                    f"{self.path}: cannot read past {last} "
                    f"({sum(counts.values())} messages read): {type(err).__name__}: {err}"
                ) from err
            if resume_skip and t_rec == t_last:
                resume_skip -= 1
                continue
            resume_skip = 0
            n_at_last = n_at_last + 1 if t_rec == t_last else 1
            t_last = t_rec
            i = counts[conn.topic]
            counts[conn.topic] = i + 1
            last = f"topic {conn.topic} message #{i} (connection {conn.id})"
            yield conn.topic, i, int(t_rec), raw, conn.msgtype

    def _decode_stream(self, topic: str, items: Iterator) -> Iterator[Record]:
        msgtype = self._all_topics[topic]
        convert = getattr(self, "_conv_" + msgtype.split("/")[-1])
        for _, i, t_rec, raw, mtype in items:
            if self._reader is None:
                raise ReaderError(f"{self.path}: recording was closed while it was being read")
            if isinstance(raw, _NotDecompressed):
                self.skipped.skip(topic, "messages that do not decompress (zstd)")
                self.last_error = f"{topic} message #{i}: {raw.error}"
                continue
            try:
                msg = self._reader.deserialize(raw, mtype)
            except Exception as err:  # noqa: BLE001 - any serde failure is damage to this one message
                self.skipped.skip(topic, "undecodable messages")
                self.last_error = f"{topic} message #{i}: {err}"
                continue
            try:
                rec = convert(topic, msg, t_rec)
            except (DecodeError, RecordError, ValueError) as err:
                self.skipped.skip(topic, f"bad messages ({type(err).__name__})")
                self.last_error = f"{topic} message #{i}: {err}"
                continue
            if rec is not None:
                yield rec

    def _conv_Imu(self, topic, msg, _t_rec):  # noqa: N802 - named after the message type
        q = None
        if float(msg.orientation_covariance[0]) != -1.0:
            q = _quat_xyzw_to_wxyz(msg.orientation)
            if q is None:
                self.skipped.skip(topic, "orientations not unit (dropped, sample kept)")
        a, w = msg.linear_acceleration, msg.angular_velocity
        if max(abs(a.x), abs(a.y), abs(a.z)) > MAX_IMU_ACCEL_MPS2 or max(abs(w.x), abs(w.y), abs(w.z)) > MAX_IMU_GYRO_RADPS:
            raise DecodeError(f"acceleration ({a.x:.6g}, {a.y:.6g}, {a.z:.6g}) m/s^2 or angular rate ({w.x:.6g}, "
                              f"{w.y:.6g}, {w.z:.6g}) rad/s beyond any IMU's range")
        return ImuSample(
            t_ns=_stamp_ns(msg.header),
            accel_mps2=np.array([a.x, a.y, a.z]),
            gyro_radps=np.array([w.x, w.y, w.z]),
            q_wxyz_world_imu=q,
            frame_id=msg.header.frame_id or "imu",
        )

    def _conv_NavSatFix(self, topic, msg, _t_rec):  # noqa: N802
        cov = np.asarray(msg.position_covariance, dtype=np.float64).reshape(3, 3)
        kwargs = {}
        if int(msg.position_covariance_type) != 0 and np.all(np.isfinite(cov)):
            kwargs["position_covariance_m2"] = 0.5 * (cov + cov.T)
        if not all(np.isfinite([msg.latitude, msg.longitude, msg.altitude])):
            self.skipped.skip(topic, "fixes without a finite position")
            return None
        return GnssFix(
            t_ns=_stamp_ns(msg.header),
            lat_deg=float(msg.latitude),
            lon_deg=float(msg.longitude),
            alt_m=float(msg.altitude),
            status=GnssStatus(int(msg.status.status)),
            frame_id=msg.header.frame_id or "gnss",
            **kwargs,
        )

    def _pose(self, topic, stamp_ns, pose):
        q = _quat_xyzw_to_wxyz(pose.orientation)
        if q is None:
            self.skipped.skip(topic, "poses with a non-unit quaternion")
            return None
        T = np.eye(4)
        T[:3, :3] = _rotation_from_wxyz(q)
        T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
        return PoseStamped(
            t_ns=stamp_ns, T_world_body=T, child_frame="intruder" if "intruder" in topic.lower() else "body"
        )

    def _conv_PoseStamped(self, topic, msg, _t_rec):  # noqa: N802
        return self._pose(topic, _stamp_ns(msg.header), msg.pose)

    def _conv_Odometry(self, topic, msg, _t_rec):  # noqa: N802
        return self._pose(topic, _stamp_ns(msg.header), msg.pose.pose)

    def _conv_PointCloud2(self, topic, msg, _t_rec):  # noqa: N802
        res = decode_cloud(
            msg,
            _stamp_ns(msg.header),
            scan_period_s=self.scan_period_s,
            time_unit=self.point_time_unit,
            time_absolute=self.point_time_absolute,
            frame_id=msg.header.frame_id or "lidar",
        )
        if res.n_nonfinite:
            self.skipped.skip(topic, "non-finite points", res.n_nonfinite)
        self.time_sources[topic] = res.time_source
        if res.scan is None:
            self.skipped.skip(topic, "empty scans")
        return res.scan

    def _conv_VelodyneScan(self, topic, msg, _t_rec):  # noqa: N802

        dec = self._velodyne.get(topic)
        if dec is None:
            try:
                from hw.velodyne import VelodyneDecoder
            except ImportError as err:
                raise ReaderError(f"{self.path}: topic {topic}: Velodyne packet decoder unavailable: {err}") from err
            # bad packets inside a scan are skipped and counted by the decoder under this topic
            dec = self._velodyne[topic] = VelodyneDecoder(self.lidar_model, skipped=self.skipped, stream=topic)
        if not msg.packets:
            self.skipped.skip(topic, "empty scans")
            return None
        from hw.lidar_udp import scan_from_packets

        # The sensor's own clock (microseconds past its hour) is put on the clock of the packet stamps with the
        # smallest (stamp - firing time) over the message's packets: exact for GPS-synchronised stamps, and the
        # receive latency bound for host receive stamps (ROS driver or this product's live recorder alike). Taking
        # the hour from the stamps instead would mix clocks whenever the sensor is not PPS-synchronised.
        packets = [(_stamp_ns(p), np.asarray(p.data, dtype=np.uint8).tobytes()) for p in msg.packets]
        scan = scan_from_packets(dec, packets, None, msg.header.frame_id or "lidar")
        if scan is None:
            self.skipped.skip(topic, "empty scans")
        return scan

    def _conv_Image(self, topic, msg, _t_rec):  # noqa: N802
        import cv2

        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        enc = msg.encoding.lower()
        chans = {
            "mono8": 1,
            "8uc1": 1,
            "bgr8": 3,
            "rgb8": 3,
            "8uc3": 3,
            "bgra8": 4,
            "rgba8": 4,
            "mono16": 1,
            "16uc1": 1,
        }
        if enc not in chans:
            raise DecodeError(f"image encoding '{msg.encoding}' not supported (use mono8, bgr8, rgb8, mono16 ...)")
        bpp = chans[enc] * (2 if "16" in enc else 1)
        buf = np.asarray(msg.data, dtype=np.uint8)
        if h == 0 or w == 0 or step < w * bpp or buf.size < h * step:
            raise DecodeError(f"image {w}x{h} step {step}: payload of {buf.size} bytes is too short")
        rows = buf[: h * step].reshape(h, step)[:, : w * bpp]
        if "16" in enc:
            dt = ">u2" if msg.is_bigendian else "<u2"
            img = (np.ascontiguousarray(rows).view(dt).reshape(h, w) >> 8).astype(np.uint8)
        else:
            img = rows.reshape(h, w, chans[enc]) if chans[enc] > 1 else rows.reshape(h, w)
            if enc == "rgb8":
                img = img[:, :, ::-1]
            elif enc == "bgra8":
                img = img[:, :, :3]
            elif enc == "rgba8":
                img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGBA2BGR)
        return CameraFrame(
            t_ns=_stamp_ns(msg.header), image=np.ascontiguousarray(img), camera_id=msg.header.frame_id or "cam0"
        )

    def _conv_CompressedImage(self, topic, msg, _t_rec):  # noqa: N802
        import cv2

        img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DecodeError(f"compressed image (format '{msg.format}') could not be decoded")
        if img.dtype != np.uint8:
            img = (img >> 8).astype(np.uint8)
        if img.ndim == 3 and img.shape[2] == 4:
            img = img[:, :, :3]
        elif img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        return CameraFrame(t_ns=_stamp_ns(msg.header), image=img, camera_id=msg.header.frame_id or "cam0")

    def _conv_String(self, topic, msg, t_rec):  # noqa: N802
        try:
            value = json.loads(msg.data)
        except json.JSONDecodeError:
            value = msg.data  # plain text is kept as text
        return JsonMessage(t_ns=t_rec, topic=topic, value=value)


class _Demux:
    """Split one file-order message iterator into per-topic iterators, buffering what another topic reads ahead.

    One pass over the file serves every stream (bag readers cannot run several cursors at once); the buffers stay
    short because record times and header stamps of a bag advance together. A stream ends as soon as it has given
    the message count of the bag's index, so a topic that stops early does not make the others read ahead to the
    end of the file (if an index undercounts, the stream still reads on until the file ends).
    """

    def __init__(self, source: Iterator[tuple], counts: dict[str, int]) -> None:
        self._src = source
        self._queues: dict[str, deque] = {t: deque() for t in counts}
        self._left = dict(counts)
        self._done = False

    def stream(self, topic: str) -> Iterator[tuple]:
        q = self._queues[topic]
        while True:
            if q:
                self._left[topic] -= 1
                yield q.popleft()
                continue
            if self._done or (self._left[topic] <= 0 and not self._undercounted(topic)):
                return
            try:
                item = next(self._src)
            except StopIteration:
                self._done = True
                continue
            self._queues[item[0]].append(item)

    def _undercounted(self, topic: str) -> bool:
        # more messages than indexed were already seen: the index is not to be trusted for this topic
        return self._left[topic] < 0
