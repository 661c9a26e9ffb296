"""Write :mod:`hw.records` into a ROS 2 bag (rosbags writer, typestore ROS2_HUMBLE), crash-safe.

Message mapping (the thesis rig's ROS types, readable by ``hw.open_recording`` and by ROS 2 tools):

- ImuSample -> sensor_msgs/msg/Imu (orientation_covariance[0] = -1 when the sample has no orientation);
- LidarScan -> sensor_msgs/msg/PointCloud2 in the VLP-16 ROS driver layout (x, y, z, intensity float32, ring uint16,
  time float32 seconds relative to header.stamp = scan start, point_step 22);
- GnssFix -> sensor_msgs/msg/NavSatFix (covariance type KNOWN); PoseStamped -> geometry_msgs/msg/PoseStamped
  (frame_id ``world``; an intruder pose must go to a topic whose name contains "intruder", which is how the reader
  tells them apart);
- CameraFrame -> sensor_msgs/msg/Image (bgr8/mono8) or, with ``image_format="jpeg"``, CompressedImage;
- ``write_velodyne_scan`` -> velodyne_msgs/msg/VelodyneScan (raw 1206-byte packets, type registered here);
- ``write_json`` -> std_msgs/msg/String holding JSON (telemetry, setpoints).

Every message's bag timestamp is its header stamp, so record time and sensor time agree.

Crash safety: a writer process killed with SIGKILL loses at most the last ``durable_every_s`` of data.

- mcap (default): the pending chunk is closed and the file flushed and fsync'ed every ``durable_every_s`` (by a
  background thread, so data written just before a pause is not left in memory). A killed writer leaves an mcap
  without summary and footer; :mod:`hw.rosbag` salvages every complete chunk.
- sqlite3: the database runs in WAL mode and is committed every ``durable_every_s``; a killed writer leaves the
  database plus its ``-wal`` file, which the reader lets SQLite replay in a temporary copy.

``metadata.yaml`` is written by rosbags when the bag is closed; until then the folder holds only the storage file,
which ``open_recording`` reads directly (``ros2 bag reindex`` regenerates the metadata for ROS tools).
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import struct
import threading
import zlib
from pathlib import Path

import numpy as np

from hw.errors import SaaError
from hw.pointcloud2 import VLP16_FIELDS, VLP16_POINT_STEP, encode_vlp16_cloud
from hw.records import CameraFrame, GnssFix, ImuSample, LidarScan, PoseStamped

__all__ = ["BagWriter", "BagWriterError", "quat_wxyz_from_rotation"]

VELODYNE_PACKET_BYTES = 1206


_MCAP_CHUNK_CRC_AT = 1 + 8 + 3 * 8  # opcode, record length, message start/end times, uncompressed size


def _fill_chunk_crcs(storage) -> None:
    """Make rosbags' mcap writer fill in each chunk's CRC-32 of its records (it writes 0, "not computed"), so that
    a reader can tell a damaged chunk (``hw.rosbag`` skips and counts it) instead of decoding it as good."""
    close_chunk = storage.close_chunk

    def with_crc() -> None:
        crc = zlib.crc32(storage.chunk.bio.getvalue())
        start = storage.bio.tell()
        close_chunk()
        end = storage.bio.tell()
        storage.bio.seek(start + _MCAP_CHUNK_CRC_AT)
        storage.bio.write(struct.pack("<I", crc))
        storage.bio.seek(end)

    storage.close_chunk = with_crc


class BagWriterError(SaaError):
    """A bag could not be written (bad path, a record that does not fit its topic, writer closed)."""


def quat_wxyz_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a 3x3 rotation matrix (Shepperd's method, w >= 0)."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    cands = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


class BagWriter:
    """A ROS 2 bag being written. Use as a context manager; ``close()`` writes the summary and metadata.yaml.

    path: the bag folder to create (must not exist); the storage file inside is ``<name>.mcap`` or ``<name>.db3``.
    storage: "mcap" or "sqlite3".
    durable_every_s: at most this much recent data (s of wall time) is lost if the process is killed.
    image_format: "raw" (sensor_msgs/Image) or "jpeg" (sensor_msgs/CompressedImage) for CameraFrame records.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        storage: str = "mcap",
        durable_every_s: float = 1.0,
        image_format: str = "raw",
        jpeg_quality: int = 90,
    ) -> None:
        if storage not in ("mcap", "sqlite3"):
            raise BagWriterError(f"{path}: storage must be 'mcap' or 'sqlite3', got '{storage}'")
        if image_format not in ("raw", "jpeg"):
            raise BagWriterError(f"{path}: image_format must be 'raw' or 'jpeg', got '{image_format}'")
        if not durable_every_s > 0:
            raise BagWriterError(f"{path}: durable_every_s must be positive, got {durable_every_s}")
        self.path = Path(path)
        self.storage = storage
        self.durable_every_s = float(durable_every_s)
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self._writer = None
        self._conns: dict[str, tuple[str, object]] = {}
        self._lock = threading.Lock()
        self._dirty = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._thread_error: Exception | None = None
        self.counts: dict[str, int] = {}

    # -- life cycle ------------------------------------------------------------------------------------------

    def open(self) -> BagWriter:
        """Create the bag folder and storage file and start the durability timer."""
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
        from rosbags.typesys import Stores, get_typestore

        from hw.rosbag import register_custom_types

        self._ts = get_typestore(Stores.ROS2_HUMBLE)
        register_custom_types(self._ts)
        if self.path.exists():
            raise BagWriterError(f"{self.path}: exists already; a bag is never overwritten")
        plugin = StoragePlugin.MCAP if self.storage == "mcap" else StoragePlugin.SQLITE3
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = Writer(self.path, version=9, storage_plugin=plugin)
            self._writer.open()
        except (WriterError, OSError) as err:
            raise BagWriterError(f"{self.path}: cannot create bag: {err}") from err
        if self.storage == "mcap":
            # put the mcap header on disk now: a writer killed before its first flush leaves a readable empty bag
            self._writer.storage.bio.flush()
            _fill_chunk_crcs(self._writer.storage)
        if self.storage == "sqlite3":
            st = self._writer.storage
            # rosbags' connection refuses use from another thread; reopen it so the timer thread may commit.
            # WAL keeps committed data in the -wal file until a checkpoint, so a kill never tears the database.
            st.conn.commit()
            st.conn.close()
            st.conn = sqlite3.connect(str(st.path), check_same_thread=False)
            st.conn.execute("PRAGMA journal_mode=WAL")
            st.conn.execute("PRAGMA synchronous=NORMAL")
            st.cursor = st.conn.cursor()
        self._thread = threading.Thread(target=self._durability_loop, name="bag-durable", daemon=True)
        self._thread.start()
        return self

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()

    def close(self) -> None:
        """Finish the bag: stop the timer, write the mcap summary/footer or final commit, and metadata.yaml."""
        if self._writer is None:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            writer, self._writer = self._writer, None
            if self.storage == "sqlite3":
                writer.storage.conn.commit()
                writer.storage.conn.execute("PRAGMA journal_mode=DELETE")
            writer.close()

    def flush(self) -> None:
        """Make everything written so far durable now (normally done every ``durable_every_s``)."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        if self._writer is None or not self._dirty:
            return
        st = self._writer.storage
        if self.storage == "mcap":
            if st.chunk.bio.tell():
                st.close_chunk()
            st.bio.flush()
            os.fsync(st.bio.fileno())
        else:
            st.conn.commit()
        self._dirty = False

    def _durability_loop(self) -> None:
        while not self._stop.wait(self.durable_every_s):
            with self._lock:
                try:
                    self._flush_locked()
                except Exception as err:  # noqa: BLE001 - handed to the writing thread, which raises it
                    self._thread_error = err
                    return

    # -- writing ---------------------------------------------------------------------------------------------

    def _conn(self, topic: str, msgtype: str):
        have = self._conns.get(topic)
        if have is not None:
            if have[0] != msgtype:
                raise BagWriterError(f"{self.path}: topic {topic} carries {have[0]}, cannot also carry {msgtype}")
            return have[1]
        conn = self._writer.add_connection(topic, msgtype, typestore=self._ts)
        self._conns[topic] = (msgtype, conn)
        self.counts[topic] = 0
        return conn

    def _put(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        data = self._ts.serialize_cdr(msg, msgtype)
        with self._lock:
            if self._writer is None:
                raise BagWriterError(f"{self.path}: writer is not open")
            if self._thread_error is not None:
                # a failed flush (disk full, file removed) means nothing written since is durable: stop loudly
                raise BagWriterError(
                    f"{self.path}: flushing the bag failed: {self._thread_error}"
                ) from self._thread_error
            conn = self._conn(topic, msgtype)
            self._writer.write(conn, int(t_ns), data)
            self.counts[topic] += 1
            self._dirty = True

    def _header(self, t_ns: int, frame_id: str):
        T = self._ts.types
        if t_ns < 0:
            raise BagWriterError(f"{self.path}: negative stamp {t_ns} ns cannot be a ROS time")
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
        )

    def write(self, topic: str, record) -> None:
        """Write one record to ``topic`` (message type chosen by the record's type, see the module doc)."""
        T = self._ts.types if self._writer is not None else None
        if T is None:
            raise BagWriterError(f"{self.path}: writer is not open")
        if isinstance(record, ImuSample):
            self._write_imu(topic, record, T)
        elif isinstance(record, LidarScan):
            self._write_scan(topic, record, T)
        elif isinstance(record, GnssFix):
            self._write_fix(topic, record, T)
        elif isinstance(record, PoseStamped):
            self._write_pose(topic, record, T)
        elif isinstance(record, CameraFrame):
            self._write_image(topic, record, T)
        else:
            raise BagWriterError(f"{self.path}: topic {topic}: cannot write a {type(record).__name__}")

    def _write_imu(self, topic, r: ImuSample, T) -> None:
        V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        ocov = np.zeros(9)
        if r.q_wxyz_world_imu is None:
            q = Q(x=0.0, y=0.0, z=0.0, w=1.0)
            ocov[0] = -1.0  # ROS: orientation not provided
        else:
            w, x, y, z = (float(v) for v in r.q_wxyz_world_imu)
            q = Q(x=x, y=y, z=z, w=w)
        msg = T["sensor_msgs/msg/Imu"](
            header=self._header(r.t_ns, r.frame_id),
            orientation=q,
            orientation_covariance=ocov,
            angular_velocity=V(x=float(r.gyro_radps[0]), y=float(r.gyro_radps[1]), z=float(r.gyro_radps[2])),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=V(x=float(r.accel_mps2[0]), y=float(r.accel_mps2[1]), z=float(r.accel_mps2[2])),
            linear_acceleration_covariance=np.zeros(9),
        )
        self._put(topic, "sensor_msgs/msg/Imu", r.t_ns, msg)

    def _write_scan(self, topic, r: LidarScan, T) -> None:
        payload, n = encode_vlp16_cloud(r)
        PF = T["sensor_msgs/msg/PointField"]
        msg = T["sensor_msgs/msg/PointCloud2"](
            header=self._header(r.t_ns, r.frame_id),
            height=1,
            width=n,
            fields=[PF(name=name, offset=off, datatype=code, count=1) for name, off, code in VLP16_FIELDS],
            is_bigendian=False,
            point_step=VLP16_POINT_STEP,
            row_step=VLP16_POINT_STEP * n,
            data=np.frombuffer(payload, dtype=np.uint8),
            is_dense=True,
        )
        self._put(topic, "sensor_msgs/msg/PointCloud2", r.t_ns, msg)

    def _write_fix(self, topic, r: GnssFix, T) -> None:
        msg = T["sensor_msgs/msg/NavSatFix"](
            header=self._header(r.t_ns, r.frame_id),
            status=T["sensor_msgs/msg/NavSatStatus"](status=int(r.status), service=1),
            latitude=r.lat_deg,
            longitude=r.lon_deg,
            altitude=r.alt_m,
            position_covariance=np.asarray(r.position_covariance_m2, dtype=np.float64).reshape(9).copy(),
            position_covariance_type=3,  # COVARIANCE_TYPE_KNOWN
        )
        self._put(topic, "sensor_msgs/msg/NavSatFix", r.t_ns, msg)

    def _write_pose(self, topic, r: PoseStamped, T) -> None:
        is_intruder_topic = "intruder" in topic.lower()
        if (r.child_frame == "intruder") != is_intruder_topic:
            raise BagWriterError(
                f"{self.path}: topic {topic}: a '{r.child_frame}' pose needs a topic name "
                f"{'with' if r.child_frame == 'intruder' else 'without'} 'intruder' (the reader tells them apart by it)"
            )
        w, x, y, z = quat_wxyz_from_rotation(r.T_world_body[:3, :3])
        p = r.T_world_body[:3, 3]
        msg = T["geometry_msgs/msg/PoseStamped"](
            header=self._header(r.t_ns, "world"),
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
            ),
        )
        self._put(topic, "geometry_msgs/msg/PoseStamped", r.t_ns, msg)

    def _write_image(self, topic, r: CameraFrame, T) -> None:
        img = np.ascontiguousarray(r.image)
        if self.image_format == "jpeg":
            import cv2

            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise BagWriterError(f"{self.path}: topic {topic}: JPEG encoding failed")
            msg = T["sensor_msgs/msg/CompressedImage"](
                header=self._header(r.t_ns, r.camera_id), format="jpeg", data=buf.reshape(-1)
            )
            self._put(topic, "sensor_msgs/msg/CompressedImage", r.t_ns, msg)
            return
        h, w = img.shape[:2]
        ch = 1 if img.ndim == 2 else 3
        msg = T["sensor_msgs/msg/Image"](
            header=self._header(r.t_ns, r.camera_id),
            height=h,
            width=w,
            encoding="mono8" if ch == 1 else "bgr8",
            is_bigendian=0,
            step=w * ch,
            data=img.reshape(-1),
        )
        self._put(topic, "sensor_msgs/msg/Image", r.t_ns, msg)

    def write_velodyne_scan(self, topic: str, t_ns: int, packets: list[tuple[int, bytes]]) -> None:
        """Write raw Velodyne packets (host receive time ns, 1206-byte UDP payload) as one VelodyneScan at t_ns."""
        if self._writer is None:
            raise BagWriterError(f"{self.path}: writer is not open")
        T = self._ts.types
        pk = []
        for i, (pt, data) in enumerate(packets):
            if len(data) != VELODYNE_PACKET_BYTES:
                raise BagWriterError(
                    f"{self.path}: topic {topic}: packet {i} has {len(data)} bytes, expected {VELODYNE_PACKET_BYTES}"
                )
            sec, nsec = divmod(int(pt), 1_000_000_000)
            pk.append(
                T["velodyne_msgs/msg/VelodynePacket"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    data=np.frombuffer(bytes(data), dtype=np.uint8),
                )
            )
        msg = T["velodyne_msgs/msg/VelodyneScan"](header=self._header(t_ns, "velodyne"), packets=pk)
        self._put(topic, "velodyne_msgs/msg/VelodyneScan", t_ns, msg)

    def write_json(self, topic: str, t_ns: int, obj) -> None:
        """Write ``obj`` as JSON text in a std_msgs/msg/String stamped t_ns (bag record time)."""
        if self._writer is None:
            raise BagWriterError(f"{self.path}: writer is not open")
        if t_ns < 0:
            raise BagWriterError(f"{self.path}: negative stamp {t_ns} ns")
        try:
            text = json.dumps(obj, allow_nan=False, separators=(",", ":"))
        except (TypeError, ValueError) as err:
            raise BagWriterError(f"{self.path}: topic {topic}: not JSON-serialisable: {err}") from err
        self._put(topic, "std_msgs/msg/String", t_ns, self._ts.types["std_msgs/msg/String"](data=text))
