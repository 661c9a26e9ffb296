"""Velodyne VLP-16 / Puck Hi-Res / HDL-32E UDP packets: decoding, scan assembly, pcap reading and VLP-16 encoding.

Data packet (1206 bytes, VLP-16 and HDL-32E manuals): 12 blocks of 100 bytes (flag 0xFFEE, azimuth uint16 in
0.01 deg, 32 x (distance uint16 in 2 mm, reflectivity uint8)), then a uint32 timestamp in microseconds past the top
of the hour (the time of the packet's first firing), then two factory bytes: return mode (0x37 strongest, 0x38
last, 0x39 dual) and product id (0x21 HDL-32E, 0x22 VLP-16, 0x24 Puck Hi-Res, 0x28 VLP-32C).

Timing (exact, integer nanoseconds):
- VLP-16 / Puck Hi-Res: a block holds two firing sequences of 16 lasers; a sequence lasts 55.296 us and laser l
  fires 2.304 us * l after its start. Single return: block b starts 2 * 55.296 us * b after the packet timestamp;
  dual return: blocks 2k (last echo) and 2k+1 (strongest echo) hold the same firings, starting 2 * 55.296 us * k.
- HDL-32E: a block is one 46.08 us firing sequence: 32 lasers fired one after another 1.152 us apart (channel c
  at 1.152 us * c), then 9.216 us of recharge (HDL-32E manual; velodyne-decoder uses the same table).

Azimuth: each block carries the azimuth of its first firing. A point's azimuth is that plus the spin rate times its
firing time after the block start (the VLP-16 manual's "precision azimuth"), with the rate taken over the whole
packet (mean block-to-block step), because one step is quantised to 0.01 deg. ``ros_azimuth=True`` also rounds the
result to 0.01 deg, as the ROS ``velodyne_pointcloud`` driver and velodyne-decoder (derived from it) do; point
clouds recorded as PointCloud2 on a ROS rig carry that quantisation.

Beam origins: each laser's origin sits a few mm above or below the sensor origin (the manuals' "vertical
correction", up to 11 mm on the VLP-16, 17 mm on the HDL-32E); it is added to z.

Frame: x forward (azimuth 0), y left, z up; the azimuth grows clockwise seen from above, so y = -r cos(el) sin(az).

Absolute time: the packet gives microseconds past an unknown hour. It is combined with a reference clock
``host_t_ns`` (the pcap capture time or the live receive time): the hour is the one that puts the packet time within
half an hour of the reference (so a packet stamped 59:59.9 received at 00:00.1 lands in the previous hour). A sensor
without GPS/PPS counts from power-on, so its time is then only consistent with the host clock modulo the hour; a
PPS-locked sensor is UTC to a microsecond. Without a reference the times are nanoseconds past the (unknown) hour.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hw.errors import ConfigError, DecodeError, ReaderError, RecordError
from hw.recording import Recording, SkipCounter, StreamInfo, drop_stamp_glitches
from hw.records import LidarScan

__all__ = [
    "DATA_PACKET_SIZE",
    "POSITION_PACKET_SIZE",
    "RETURN_DUAL",
    "RETURN_LAST",
    "RETURN_STRONGEST",
    "PacketPoints",
    "PcapRecording",
    "PositionPacket",
    "ScanAssembler",
    "VelodyneDecoder",
    "decode_position_packet",
    "detect_model",
    "encode_vlp16_packets",
    "packet_family",
]

DATA_PACKET_SIZE = 1206
POSITION_PACKET_SIZE = 512
RETURN_STRONGEST = 0x37
RETURN_LAST = 0x38
RETURN_DUAL = 0x39
_RETURN_NAMES = {RETURN_STRONGEST: "strongest", RETURN_LAST: "last", RETURN_DUAL: "dual"}
_BLOCK_FLAG = 0xEEFF  # bytes FF EE, little-endian
_HOUR_NS = 3_600_000_000_000
_DIST_M = 0.002
_MAX_GAP_CDEG = 1000  # 10 deg between blocks is impossible below 300 Hz spin: a corrupt azimuth


@dataclass(frozen=True)
class _Model:
    name: str
    product_ids: tuple[int, ...]
    elevations_deg: tuple[float, ...]  # by laser id
    vert_offset_mm: tuple[float, ...]  # by laser id: height of the beam's origin above the sensor frame origin
    channel_laser: np.ndarray  # (32,) laser id of each channel of a block
    channel_t_ns: np.ndarray  # (32,) firing time of each channel after the block start
    block_ns: int  # duration of one block (single return): the azimuth gap spans this time

    @property
    def n_lasers(self) -> int:
        return len(self.elevations_deg)

    @property
    def packet_ns(self) -> int:
        """Duration of one single-return packet (12 blocks)."""
        return 12 * self.block_ns


def _vlp16_like(name: str, product_ids: tuple[int, ...], elevations: tuple[float, ...], offsets) -> _Model:
    c = np.arange(32)
    return _Model(
        name=name,
        product_ids=product_ids,
        elevations_deg=elevations,
        vert_offset_mm=offsets,
        channel_laser=(c % 16).astype(np.int64),
        channel_t_ns=(55_296 * (c // 16) + 2_304 * (c % 16)).astype(np.int64),
        block_ns=2 * 55_296,
    )


_VLP16_ELEV = (-15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0)
_HIRES_ELEV = (-10.0, 0.667, -8.667, 2.0, -7.333, 3.333, -6.0, 4.667, -4.667, 6.0, -3.333, 7.333, -2.0, 8.667, -0.667,
               10.0)  # fmt: skip
# Vertical beam-origin offsets (mm, added to z): the manuals' "vertical correction" tables, at the precision of the
# VeloView calibrations that velodyne-decoder bundles. They are real geometry (up to 17 mm for the HDL-32E).
_VLP16_OFF = (11.23, -0.73, 9.68, -2.2, 8.15, -3.67, 6.64, -5.15, 5.15, -6.64, 3.67, -8.15, 2.2, -9.68, 0.73, -11.23)
_HIRES_OFF = (7.4, -0.9, 6.5, -1.8, 5.5, -2.7, 4.6, -3.7, 3.7, -4.6, 2.7, -5.5, 1.8, -6.5, 0.9, -7.4)
_HDL32_OFF = (
    17.17, 4.76, 16.27, 4.07, 15.4, 3.38, 14.54, 2.7, 13.71, 2.02, 12.89, 1.35, 12.09, 0.67, 11.31, 0.0, 10.54, -0.67,
    9.78, -1.35, 9.04, -2.02, 8.3, -2.7, 7.58, -3.38, 6.86, -4.07, 6.15, -4.76, 5.45, -5.45,
)  # fmt: skip
_HDL32_ELEV = (
    -30.67, -9.33, -29.33, -8.00, -28.00, -6.67, -26.67, -5.33, -25.33, -4.00, -24.00, -2.67, -22.67, -1.33,
    -21.33, 0.00, -20.00, 1.33, -18.67, 2.67, -17.33, 4.00, -16.00, 5.33, -14.67, 6.67, -13.33, 8.00, -12.00,
    9.33, -10.67, 10.67,
)  # fmt: skip

MODELS: dict[str, _Model] = {
    "VLP16": _vlp16_like("VLP16", (0x22,), _VLP16_ELEV, _VLP16_OFF),
    "PUCK_HIRES": _vlp16_like("PUCK_HIRES", (0x24,), _HIRES_ELEV, _HIRES_OFF),
    "HDL32E": _Model(
        name="HDL32E",
        product_ids=(0x21,),
        elevations_deg=_HDL32_ELEV,
        vert_offset_mm=_HDL32_OFF,
        channel_laser=np.arange(32, dtype=np.int64),
        channel_t_ns=(1_152 * np.arange(32)).astype(np.int64),
        block_ns=46_080,
    ),
}
_PRODUCT_NAMES = {0x21: "HDL-32E", 0x22: "VLP-16", 0x24: "Puck Hi-Res", 0x28: "VLP-32C", 0x31: "Velarray",
                  0xA1: "VLS-128"}  # fmt: skip


def _model(name: str) -> _Model:
    key = name.upper().replace("-", "").replace("_", "")
    aliases = {"VLP16": "VLP16", "PUCKLITE": "VLP16", "PUCK": "VLP16", "PUCKHIRES": "PUCK_HIRES", "HDL32E": "HDL32E",
               "HDL32": "HDL32E"}  # fmt: skip
    if key not in aliases:
        raise ConfigError(f"unknown Velodyne model {name!r}; supported: VLP16, PUCK_HIRES, HDL32E")
    return MODELS[aliases[key]]


@dataclass(frozen=True, slots=True)
class PacketPoints:
    """Points decoded from a batch of data packets, in firing-time order (stable: ties keep channel order).

    xyz: (N, 3) float64 metres in the lidar frame (x forward, y left, z up).
    t_ns: (N,) int64 absolute firing time of each point (see the module docstring for the clock).
    azimuth_deg: (N,) float64 in [0, 360), clockwise from x seen from above.
    intensity: (N,) float32 calibrated reflectivity 0-255.
    ring: (N,) uint16 beam index by elevation, 0 = lowest.
    return_type: (N,) uint8, RETURN_STRONGEST (0x37) or RETURN_LAST (0x38).
    packet_index: (N,) int32 index of the packet in the decoded batch.
    """

    xyz: np.ndarray
    t_ns: np.ndarray
    azimuth_deg: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    return_type: np.ndarray
    packet_index: np.ndarray

    @property
    def n_points(self) -> int:
        return int(self.t_ns.shape[0])

    @staticmethod
    def empty() -> PacketPoints:
        return PacketPoints(
            np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.float32), np.zeros(0, np.uint16),
            np.zeros(0, np.uint8), np.zeros(0, np.int32),
        )  # fmt: skip

    def take(self, idx) -> PacketPoints:
        """The points selected by an index array or slice."""
        return PacketPoints(*(getattr(self, f)[idx] for f in _PP_FIELDS))

    @staticmethod
    def concat(parts: Sequence[PacketPoints]) -> PacketPoints:
        parts = [p for p in parts if p.n_points]
        if not parts:
            return PacketPoints.empty()
        if len(parts) == 1:
            return parts[0]
        return PacketPoints(*(np.concatenate([getattr(p, f) for p in parts]) for f in _PP_FIELDS))


_PP_FIELDS = ("xyz", "t_ns", "azimuth_deg", "intensity", "ring", "return_type", "packet_index")


_MEAS_DTYPE = np.dtype([("dist", "<u2"), ("refl", "u1")])  # 3 bytes, unaligned on the wire
_BLOCK_DTYPE = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("m", _MEAS_DTYPE, (32,))])
_PACKET_DTYPE = np.dtype([("blocks", _BLOCK_DTYPE, (12,)), ("toh_us", "<u4"), ("mode", "u1"), ("product", "u1")])
assert _PACKET_DTYPE.itemsize == DATA_PACKET_SIZE


def _u32(cols: np.ndarray) -> np.ndarray:
    """Little-endian uint32 from an (N, 4) uint8 array."""
    c = cols.astype(np.int64)
    return c[:, 0] | (c[:, 1] << 8) | (c[:, 2] << 16) | (c[:, 3] << 24)


def resolve_hour(toh_ns: np.ndarray, host_t_ns: np.ndarray) -> np.ndarray:
    """Absolute ns from ns-past-the-hour and a reference clock: the hour that lands within +/-30 min of the reference."""
    t = (host_t_ns // _HOUR_NS) * _HOUR_NS + toh_ns
    d = t - host_t_ns
    t = np.where(d > _HOUR_NS // 2, t - _HOUR_NS, t)
    return np.where(d < -_HOUR_NS // 2, t + _HOUR_NS, t)


def _packet_time_ns(payload: bytes, host_t_ns: int) -> int:
    """One data packet's absolute time (ns): :func:`resolve_hour` of its past-the-hour stamp, in plain integers."""
    toh_ns = int.from_bytes(payload[1200:1204], "little") * 1000
    t = (host_t_ns // _HOUR_NS) * _HOUR_NS + toh_ns
    d = t - host_t_ns
    if d > _HOUR_NS // 2:
        return t - _HOUR_NS
    return t + _HOUR_NS if d < -_HOUR_NS // 2 else t


class VelodyneDecoder:
    """Vectorised decoder of Velodyne data packets (single and dual return).

    model: "VLP16" (also the Puck LITE), "PUCK_HIRES" or "HDL32E". The factory product-id byte is not trusted to
        pick the geometry (real captures carry wrong ones, e.g. the shared vlp16.pcap says HDL-32E); mismatches
        are counted in ``product_id_mismatches``.
    min_range_m, max_range_m: returns outside are dropped (zero range = no return is always dropped).
    ros_azimuth: reproduce the ROS driver's azimuth quantisation (see the module docstring).
    skipped: where rejected packets are counted (a fresh counter by default), under ``stream``.
    """

    def __init__(
        self,
        model: str = "VLP16",
        min_range_m: float = 0.1,
        max_range_m: float = 200.0,
        ros_azimuth: bool = False,
        skipped: SkipCounter | None = None,
        stream: str = "velodyne",
    ) -> None:
        self.model = _model(model)
        if not 0.0 <= min_range_m < max_range_m:
            raise ConfigError(f"VelodyneDecoder: need 0 <= min_range_m < max_range_m, got {min_range_m}, {max_range_m}")
        self.min_range_m = float(min_range_m)
        self.max_range_m = float(max_range_m)
        self.ros_azimuth = bool(ros_azimuth)
        self.skipped = SkipCounter() if skipped is None else skipped
        self.stream = stream
        self.product_id_mismatches = 0
        m = self.model
        el = np.radians(np.asarray(m.elevations_deg, dtype=np.float64))
        self._cos_el = np.cos(el)[m.channel_laser]
        self._sin_el = np.sin(el)[m.channel_laser]
        self._z_off = (np.asarray(m.vert_offset_mm, dtype=np.float64) / 1000.0)[m.channel_laser]
        ring_of_laser = np.empty(m.n_lasers, np.uint16)
        ring_of_laser[np.argsort(np.asarray(m.elevations_deg), kind="stable")] = np.arange(m.n_lasers)
        self._ring = ring_of_laser[m.channel_laser]
        self.ring_of_laser = ring_of_laser

    def _reject(self, bad: np.ndarray, reason: str, strict: bool, index: np.ndarray) -> None:
        n = int(np.count_nonzero(bad))
        if not n:
            return
        if strict:
            raise DecodeError(f"{self.stream}: packet {int(index[np.flatnonzero(bad)[0]])}: {reason}")
        self.skipped.skip(self.stream, reason, n)

    def decode(
        self, packets: Sequence[bytes], host_t_ns: Sequence[int] | None = None, strict: bool = False
    ) -> PacketPoints:
        """Decode a batch of data packets into points (see :class:`PacketPoints`).

        host_t_ns: per-packet reference clock (ns since the epoch) that supplies the hour; None leaves the times
            as ns past the hour.
        strict: raise :class:`DecodeError` on the first bad packet (naming its index) instead of skipping and
            counting it in ``self.skipped``.
        """
        n_pk = len(packets)
        if n_pk == 0:
            return PacketPoints.empty()
        lens = np.fromiter((len(p) for p in packets), np.int64, n_pk)
        index = np.arange(n_pk)
        bad_len = lens != DATA_PACKET_SIZE
        if bad_len.any():
            if strict:
                i = int(np.flatnonzero(bad_len)[0])
                raise DecodeError(
                    f"{self.stream}: packet {i}: {int(lens[i])} bytes, expected a {DATA_PACKET_SIZE}-byte data packet"
                )
            self.skipped.skip(self.stream, "data packets of wrong length", int(bad_len.sum()))
            index = index[~bad_len]
            if index.size == 0:
                return PacketPoints.empty()
            raw = b"".join(packets[i] for i in index)
        else:
            raw = b"".join(packets)
        pkt = np.frombuffer(raw, _PACKET_DTYPE)  # zero-copy field views of the wire layout
        host = None if host_t_ns is None else np.asarray(host_t_ns, dtype=np.int64)
        if host is not None and host.shape != (n_pk,):
            raise DecodeError(f"{self.stream}: host_t_ns has shape {host.shape}, expected ({n_pk},)")

        flag = pkt["blocks"]["flag"]
        az = pkt["blocks"]["azimuth"].astype(np.int64)
        toh_us = pkt["toh_us"].astype(np.int64)
        mode = pkt["mode"]
        product = pkt["product"]

        ok = np.ones(pkt.shape[0], bool)
        for bad, reason in (
            ((flag != _BLOCK_FLAG).any(axis=1), "packets with a bad block flag (not 0xFFEE)"),
            ((az >= 36000).any(axis=1), "packets with an azimuth >= 360 deg"),
            (~np.isin(mode, (RETURN_STRONGEST, RETURN_LAST, RETURN_DUAL)), "packets with an unknown return mode"),
            (toh_us >= 3_600_000_000, "packets with a timestamp past one hour"),
        ):
            bad = bad & ok
            self._reject(bad, reason, strict, index)
            ok &= ~bad
        if not ok.all():
            pkt, az, toh_us, mode, product, index = (a[ok] for a in (pkt, az, toh_us, mode, product, index))
            if host is not None:
                host = host[index]
        elif host is not None and host.shape[0] != pkt.shape[0]:
            host = host[index]
        n = pkt.shape[0]
        if n == 0:
            return PacketPoints.empty()
        self.product_id_mismatches += int(np.count_nonzero(~np.isin(product, self.model.product_ids)))

        m = self.model
        dist = pkt["blocks"]["m"]["dist"]  # (n, 12, 32) uint16, 2 mm
        refl = pkt["blocks"]["m"]["refl"]
        dual = (mode == RETURN_DUAL)[:, None]

        # Spin rate over the packet: the mean of its 11 block-to-block azimuth steps (dual: 5 pair steps). One
        # step is quantised to 0.01 deg (e.g. 39 or 40 for a true 39.7), so the mean interpolates 11x finer.
        steps1 = (az[:, 1:] - az[:, :-1]) % 36000  # (n, 11)
        steps2 = (az[:, 2::2] - az[:, 0:-2:2]) % 36000  # (n, 5) block pairs
        span = np.where(dual[:, 0], steps2.mean(axis=1), steps1.mean(axis=1))
        bad_gap = np.where(dual[:, 0], (steps2 > _MAX_GAP_CDEG).any(axis=1), (steps1 > _MAX_GAP_CDEG).any(axis=1))
        if bad_gap.any():
            # A corrupt azimuth inside the packet: use the median step rather than smear points over a sector.
            med = np.where(dual[:, 0], np.median(steps2, axis=1), np.median(steps1, axis=1))
            span = np.where(bad_gap, np.where(med > _MAX_GAP_CDEG, 0.0, med), span)
        gap = span[:, None]  # (n, 1) centi-degrees per block period

        keep = dist > 0
        if self.min_range_m > 0 or self.max_range_m < 0xFFFF * _DIST_M:
            keep &= (dist >= self.min_range_m / _DIST_M) & (dist <= self.max_range_m / _DIST_M)
        is_dual = bool(dual.any())
        if is_dual:
            # A single echo is reported in both blocks of a dual pair: keep it once (as the last return).
            same = np.zeros((n, 12, 32), bool)
            same[:, 1::2] = (dist[:, 1::2] == dist[:, 0::2]) & (refl[:, 1::2] == refl[:, 0::2])
            keep &= ~(same & dual[:, :, None])
        # Everything below is computed for the returns only (about half the slots of a typical packet).
        pi, bi, ci = np.nonzero(keep)
        dual_p = dual[pi, 0]
        block_start = np.where(dual_p, (bi // 2) * m.block_ns, bi * m.block_ns)
        frac = m.channel_t_ns / m.block_ns  # (32,) share of the block's gap swept before each channel fires
        az_c = az[pi, bi] + gap[pi, 0] * frac[ci]
        if self.ros_azimuth:
            az_c = np.floor(az_c + 0.5)
        az_c = np.mod(az_c, 36000.0)
        toh_ns = toh_us * 1000
        base = toh_ns if host is None else resolve_hour(toh_ns, host)
        t = base[pi] + block_start + m.channel_t_ns[ci]
        if is_dual:
            rtype = np.where(dual_p, np.where(bi % 2 == 0, RETURN_LAST, RETURN_STRONGEST), mode[pi]).astype(np.uint8)
        else:
            rtype = mode[pi].astype(np.uint8)

        az_rad = az_c * (math.pi / 18000.0)
        rr = dist[pi, bi, ci] * _DIST_M
        xy = rr * self._cos_el[ci]
        xyz = np.stack((xy * np.cos(az_rad), -xy * np.sin(az_rad), rr * self._sin_el[ci] + self._z_off[ci]), axis=1)
        out = PacketPoints(
            xyz=xyz,
            t_ns=t,
            azimuth_deg=az_c / 100.0,
            intensity=refl[pi, bi, ci].astype(np.float32),
            ring=self._ring[ci],
            return_type=rtype,
            packet_index=index[pi].astype(np.int32),
        )
        if out.n_points > 1 and np.any(np.diff(out.t_ns) < 0):
            out = out.take(np.argsort(out.t_ns, kind="stable"))
        return out


def packet_family(packets: Sequence[bytes]) -> str | None:
    """The laser family of a run of data packets by their period in the device clock: "VLP16" (1327 us per
    single-return packet, 663.6 us dual; the VLP-16, Puck LITE and Puck Hi-Res) or "HDL32E" (553 / 276.5 us); None
    when fewer than two packets or no period tells. A VLP-32C's period raises :class:`DecodeError` (not supported)."""
    good = [p for p in packets if len(p) == DATA_PACKET_SIZE]
    if len(good) < 2:
        return None
    buf = np.frombuffer(b"".join(good), np.uint8).reshape(-1, DATA_PACKET_SIZE)
    dual = int(np.count_nonzero(buf[:, 1204] == RETURN_DUAL)) * 2 > buf.shape[0]
    dt = np.diff(_u32(buf[:, 1200:1204]))
    dt = dt[(dt > 0) & (dt < 100_000)]
    if not dt.size:
        return None
    period_us = float(np.median(dt)) * (2 if dual else 1)
    for name in ("VLP16", "HDL32E"):
        if abs(period_us - MODELS[name].packet_ns / 1000) < 15:
            return name
    if abs(period_us - 663.552) < 15:
        product = int(np.bincount(buf[:, 1205]).argmax())
        raise DecodeError(
            f"Velodyne packets every {period_us / (2 if dual else 1):.1f} us look like a VLP-32C "
            f"(product id 0x{product:02x}), which this decoder does not support"
        )
    return None


def detect_model(packets: Sequence[bytes]) -> str:
    """Guess the sensor model of a run of data packets (at least one).

    The factory product-id byte is not enough (the shared vlp16.pcap is a VLP-16 whose byte says HDL-32E), so
    the packet period in the device clock decides the family: 1327 us per single-return packet (663.6 us dual)
    is the 16-laser family, 553 us (276.5 us dual) the HDL-32E; the byte then separates VLP-16 from Puck Hi-Res.
    With one packet only, the byte decides.
    """
    good = [p for p in packets if len(p) == DATA_PACKET_SIZE]
    if not good:
        raise DecodeError("cannot detect the Velodyne model: no 1206-byte data packet")
    buf = np.frombuffer(b"".join(good), np.uint8).reshape(-1, DATA_PACKET_SIZE)
    product = int(np.bincount(buf[:, 1205]).argmax())
    family = packet_family(good)
    if family is None:
        by_byte = {0x21: "HDL32E", 0x22: "VLP16", 0x24: "PUCK_HIRES"}
        if product not in by_byte:
            raise DecodeError(
                f"cannot detect the Velodyne model: product id 0x{product:02x} "
                f"({_PRODUCT_NAMES.get(product, 'unknown')}) is not supported; pass model= explicitly"
            )
        return by_byte[product]
    if family == "VLP16" and product == 0x24:
        return "PUCK_HIRES"
    return family


class ScanAssembler:
    """Cut a stream of data packets into full rotations.

    A scan ends where the azimuth wraps past ``cut_angle_deg`` (0 = straight ahead; None, the default = the azimuth
    of the stream's first point, so that every scan but the last is a full rotation) or where the stream has a gap
    longer than ``max_gap_s``. Each emitted :class:`LidarScan` has ``t_ns`` = its first point's time and
    non-decreasing ``t_offset_ns`` (points sorted stably by time). The first and last scans of a stream are
    usually partial rotations with a fixed cut angle; with the default only the last one is.
    """

    def __init__(
        self,
        decoder: VelodyneDecoder,
        cut_angle_deg: float | None = None,
        max_gap_s: float = 0.05,
        max_buffered_packets: int = 96,
    ) -> None:
        self.decoder = decoder
        self.cut_angle_deg = None if cut_angle_deg is None else float(cut_angle_deg) % 360.0
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.max_buffered_packets = max(1, int(max_buffered_packets))
        self._pending: list[PacketPoints] = []
        self._last_a: float | None = None
        self._last_t: int | None = None
        self._raw: list[bytes] = []
        self._raw_t: list[int] = []
        self._raw_cut: float | None = None
        self._raw_prev_a: float | None = None

    def add(self, packet: bytes, host_t_ns: int) -> list[LidarScan]:
        """Add one data packet received at ``host_t_ns``; return the scans it completed (usually none).

        Packets are buffered and decoded together (decoding one at a time costs ~10x more per packet) as soon as
        a packet's first azimuth shows that the cut angle was passed, so a scan comes out one packet (~1.3 ms for
        a VLP-16) after the packet that completes it.
        """
        self._raw.append(packet)
        self._raw_t.append(int(host_t_ns))
        drain = len(self._raw) >= self.max_buffered_packets
        if len(packet) == DATA_PACKET_SIZE:
            az = (packet[2] | (packet[3] << 8)) / 100.0
            if az < 360.0:
                if self._raw_cut is None:
                    self._raw_cut = az if self.cut_angle_deg is None else self.cut_angle_deg
                a = (az - self._raw_cut) % 360.0
                if self._raw_prev_a is not None and a < self._raw_prev_a - 180.0:
                    drain = True
                self._raw_prev_a = a
        if not drain:
            return []
        return self.add_many([], [])

    def add_many(self, packets: Sequence[bytes], host_t_ns: Sequence[int] | None) -> list[LidarScan]:
        """Add a batch of packets (decoded together, much faster than one by one); return completed scans.

        host_t_ns: one reference time per packet (see the module docstring), or None for times past the hour.
        """
        if self._raw:
            if host_t_ns is None and packets:
                raise DecodeError("ScanAssembler.add_many: host_t_ns=None after add() with host times")
            packets = [*self._raw, *packets]
            host_t_ns = [*self._raw_t, *(host_t_ns or [])]
            self._raw, self._raw_t = [], []
        if not packets:
            return []
        pts = self.decoder.decode(packets, host_t_ns)
        if pts.n_points == 0:
            return []
        if self._last_t is not None and pts.t_ns[0] < self._last_t:
            # Packets arrived out of order across batches: merge them into the pending rotation by time.
            merged = PacketPoints.concat([*self._pending, pts])
            pts = merged.take(np.argsort(merged.t_ns, kind="stable"))
            self._pending = []
            self._last_a = None
            self._last_t = None
        if self.cut_angle_deg is None:
            self.cut_angle_deg = float(pts.azimuth_deg[0])
        a = np.mod(pts.azimuth_deg - self.cut_angle_deg, 360.0)
        prev_a = np.concatenate(([a[0] if self._last_a is None else self._last_a], a[:-1]))
        prev_t = np.concatenate(([pts.t_ns[0] if self._last_t is None else self._last_t], pts.t_ns[:-1]))
        cuts = np.flatnonzero((a < prev_a - 180.0) | (pts.t_ns - prev_t > self.max_gap_ns))
        scans: list[LidarScan] = []
        start = 0
        for c in cuts:
            self._pending.append(pts.take(slice(start, c)))
            scan = self._emit()
            if scan is not None:
                scans.append(scan)
            start = int(c)
        self._pending.append(pts.take(slice(start, None)))
        self._last_a = float(a[-1])
        self._last_t = int(pts.t_ns[-1])
        return scans

    def _emit(self) -> LidarScan | None:
        pts = PacketPoints.concat(self._pending)
        self._pending = []
        if pts.n_points == 0:
            return None
        t0 = int(pts.t_ns[0])
        return LidarScan(
            t_ns=t0,
            points_xyz=pts.xyz,
            t_offset_ns=pts.t_ns - t0,
            intensity=pts.intensity,
            ring=pts.ring,
        )

    def flush(self) -> list[LidarScan]:
        """Decode what is buffered and emit it, the last (partial) rotation included."""
        scans = self.add_many([], [])
        scan = self._emit()
        self._raw_prev_a = None
        self._last_a = None
        self._last_t = None
        return scans if scan is None else [*scans, scan]


# --------------------------------------------------------------------------------------------------------------
# Position (telemetry) packets


@dataclass(frozen=True, slots=True)
class PositionPacket:
    """A 512-byte position packet.

    toh_us: microseconds past the top of the hour; pps_status: 0 absent, 1 synchronising, 2 locked, 3 error;
    nmea: the NMEA sentence ('' without a GPS receiver). From a valid $GPRMC: fix_valid, lat_deg, lon_deg,
    utc_time_of_day_s, speed_mps, course_deg, date_ddmmyy.
    """

    toh_us: int
    pps_status: int
    nmea: str
    fix_valid: bool = False
    lat_deg: float | None = None
    lon_deg: float | None = None
    utc_time_of_day_s: float | None = None
    speed_mps: float | None = None
    course_deg: float | None = None
    date_ddmmyy: str | None = None

    @property
    def pps_locked(self) -> bool:
        return self.pps_status == 2


def _nmea_checksum_ok(sentence: str) -> bool:
    star = sentence.rfind("*")
    if not sentence.startswith("$") or star < 0 or len(sentence) < star + 3:
        return False
    x = 0
    for ch in sentence[1:star].encode("ascii", "replace"):
        x ^= ch
    try:
        return x == int(sentence[star + 1 : star + 3], 16)
    except ValueError:
        return False


def _nmea_angle(value: str, hemi: str, deg_digits: int) -> float:
    deg = float(value[:deg_digits]) + float(value[deg_digits:]) / 60.0
    return -deg if hemi in ("S", "W") else deg


def decode_position_packet(data: bytes) -> PositionPacket:
    """Decode a VLP-16/HDL-32E position packet (512-byte UDP payload, port 8308).

    Layout (VLP-16 manual, position packet): timestamp uint32 LE (us past the hour) at byte 198, PPS status at
    202, NMEA sentence (NUL-padded, up to 128 bytes) at 206. A $GPRMC sentence is parsed; a bad NMEA checksum or a
    malformed sentence raises :class:`DecodeError`.
    """
    if len(data) != POSITION_PACKET_SIZE:
        raise DecodeError(f"position packet: {len(data)} bytes, expected {POSITION_PACKET_SIZE}")
    toh_us = int.from_bytes(data[198:202], "little")
    if toh_us >= 3_600_000_000:
        raise DecodeError(f"position packet: timestamp {toh_us} us is past one hour")
    pps = data[202]
    raw = bytes(data[206 : 206 + 128]).split(b"\x00", 1)[0]
    nmea = raw.decode("ascii", "replace").strip()
    if not nmea:
        return PositionPacket(toh_us, pps, "")
    if not _nmea_checksum_ok(nmea):
        raise DecodeError(f"position packet: bad NMEA checksum in {nmea[:80]!r}")
    if not nmea.startswith(("$GPRMC,", "$GNRMC,")):
        return PositionPacket(toh_us, pps, nmea)
    f = nmea[: nmea.rfind("*")].split(",")
    try:
        hhmmss = f[1]
        tod = int(hhmmss[0:2]) * 3600 + int(hhmmss[2:4]) * 60 + float(hhmmss[4:])
        valid = f[2] == "A"
        lat = _nmea_angle(f[3], f[4], 2) if f[3] else None
        lon = _nmea_angle(f[5], f[6], 3) if f[5] else None
        speed = float(f[7]) * 0.514444 if f[7] else None  # knots
        course = float(f[8]) if f[8] else None
        date = f[9] or None
    except (IndexError, ValueError) as err:
        raise DecodeError(f"position packet: malformed $GPRMC {nmea[:80]!r}: {err}") from err
    for v in (tod, lat, lon, speed, course):
        if v is not None and not math.isfinite(v):
            raise DecodeError(f"position packet: non-finite value in $GPRMC {nmea[:80]!r}")
    return PositionPacket(toh_us, pps, nmea, valid, lat, lon, tod, speed, course, date)


# --------------------------------------------------------------------------------------------------------------
# Encoding (simulated scans -> real VLP-16 packets)


def encode_vlp16_packets(
    scan: LidarScan,
    *,
    product_id: int = 0x22,
    rpm_fallback: float = 600.0,
    drop_collisions: bool = False,
) -> list[tuple[int, bytes]]:
    """Encode a scan as VLP-16 single-return (strongest) data packets: the inverse of :class:`VelodyneDecoder`.

    Each point goes to the firing slot (sequence k, laser of its ring) nearest its time, k counted in 55.296 us
    from the scan start; its range (|p|, 2 mm units) and intensity are stored there. Block azimuths are fitted to
    the points' azimuths (their spin rate from a least-squares fit of azimuth against time, or ``rpm_fallback``
    when the scan is too short), so that the decoder's interpolation gives the points back. Elevation is the
    laser's (ring r of the VLP-16 table), as on the real sensor.

    Returns (t_ns, packet) per packet: ``t_ns`` is the absolute time of the packet's first firing, which its
    timestamp field holds as microseconds past the hour. Packets run from the scan's first to its last slot.

    Raises RecordError for a ring outside 0-15, a range beyond 131 m, or (unless ``drop_collisions``) two points
    in one firing slot, which happens when the per-point times do not follow the VLP-16 firing grid.
    """
    m = MODELS["VLP16"]
    n = scan.n_points
    if n == 0:
        return []
    ring = scan.ring.astype(np.int64)
    if ring.max() > 15:
        raise RecordError(f"encode_vlp16_packets: ring {int(ring.max())} out of the VLP-16 range 0-15")
    laser_of_ring = np.argsort(np.asarray(m.elevations_deg), kind="stable")
    laser = laser_of_ring[ring]
    p = scan.points_xyz
    z_off = np.asarray(m.vert_offset_mm, dtype=np.float64)[laser] / 1000.0
    rng = np.linalg.norm(p - np.stack((np.zeros(n), np.zeros(n), z_off), axis=1), axis=1)
    dist = np.rint(rng / _DIST_M).astype(np.int64)
    if dist.max() > 0xFFFF:
        raise RecordError(f"encode_vlp16_packets: range {rng.max():.2f} m exceeds the packet's 131.07 m")
    az = np.mod(np.degrees(np.arctan2(-p[:, 1], p[:, 0])), 360.0)

    t_abs = scan.point_t_ns
    t_first = int(t_abs.min()) - 2_304 * int(laser[np.argmin(t_abs)])  # start of the earliest point's sequence
    for _ in range(2):  # a point of a low laser may round into the sequence before: move the grid back to it
        t_us0 = t_first // 1000  # the grid is anchored to a whole microsecond, as packet timestamps are
        t0 = t_us0 * 1000
        k = np.rint((t_abs - t0 - 2_304 * laser) / 55_296).astype(np.int64)
        if k.min() >= 0:
            break
        t_first += int(k.min()) * 55_296
    slot = k * 16 + laser
    order = np.argsort(slot, kind="stable")
    dup = np.zeros(n, bool)
    dup[order[1:]] = slot[order[1:]] == slot[order[:-1]]
    if dup.any() and not drop_collisions:
        i = int(np.flatnonzero(dup)[0])
        raise RecordError(
            f"encode_vlp16_packets: {int(dup.sum())} point(s) share a firing slot with another (first: ring "
            f"{int(ring[i])} at +{int(scan.t_offset_ns[i])} ns); the scan's times do not follow the VLP-16 grid"
        )
    keep = ~dup & (dist > 0)

    # Spin rate (centi-degrees per ns) from the unwrapped azimuth sequence in time order.
    t_slot = k * 55_296 + 2_304 * laser  # ns after t0, the time the decoder will give back
    ts = np.argsort(t_slot, kind="stable")
    az_un = np.degrees(np.unwrap(np.radians(az[ts]))) * 100.0
    tt = t_slot[ts].astype(np.float64)
    if n >= 2 and tt[-1] - tt[0] > 1e6:
        rate = float(np.polyfit(tt, az_un, 1)[0])
    else:
        rate = rpm_fallback * 36000.0 / 60e9
    # The azimuth each point implies for its block start (the block's own azimuth), averaged per block.
    n_packets = int(k.max()) // 24 + 1
    n_blocks = n_packets * 12
    blk = k // 2
    dt_in_block = t_slot - blk * m.block_ns
    implied = az[keep] * 100.0 - rate * dt_in_block[keep]
    ref = implied[0]
    implied = ref + np.mod(implied - ref + 18000.0, 36000.0) - 18000.0  # unwrap around the first point
    blk_k = blk[keep]
    sums = np.bincount(blk_k, weights=implied - (ref + rate * blk_k * m.block_ns), minlength=n_blocks)
    cnt = np.bincount(blk_k, minlength=n_blocks)
    resid = np.where(cnt > 0, sums / np.maximum(cnt, 1), 0.0)
    block_az = np.mod(np.rint(ref + rate * np.arange(n_blocks) * m.block_ns + resid), 36000).astype(np.int64)

    pk = np.zeros((n_packets, 12, 32, 3), np.uint8)
    kk, ll = k[keep], laser[keep]
    pi, bi, ci = kk // 24, (kk % 24) // 2, (kk % 2) * 16 + ll
    d = dist[keep]
    pk[pi, bi, ci, 0] = d & 0xFF
    pk[pi, bi, ci, 1] = d >> 8
    pk[pi, bi, ci, 2] = np.clip(np.rint(scan.intensity[keep]), 0, 255).astype(np.uint8)
    head = np.zeros((n_packets, 12, 4), np.uint8)
    head[:, :, 0], head[:, :, 1] = 0xFF, 0xEE
    baz = block_az.reshape(n_packets, 12)
    head[:, :, 2], head[:, :, 3] = baz & 0xFF, baz >> 8
    body = np.concatenate((head, pk.reshape(n_packets, 12, 96)), axis=2).reshape(n_packets, 1200)
    # Packet start times: those the points imply (exact for points decoded from real packets, whose starts are
    # whole microseconds not exactly 1327.104 us apart), else the nominal grid; floored to whole microseconds.
    nominal = t0 + np.arange(n_packets) * m.packet_ns
    implied_start = t_abs - (55_296 * (k % 24) + 2_304 * laser)
    start = np.full(n_packets, np.iinfo(np.int64).max)
    np.minimum.at(start, k[keep] // 24, implied_start[keep])
    has = np.bincount(k[keep] // 24, minlength=n_packets) > 0
    start = np.where(has & (np.abs(start - nominal) < 27_648), start, nominal)
    t_pk_us = start // 1000
    toh = np.mod(t_pk_us, 3_600_000_000)
    tail = np.zeros((n_packets, 6), np.uint8)
    for i in range(4):
        tail[:, i] = (toh >> (8 * i)) & 0xFF
    tail[:, 4], tail[:, 5] = RETURN_STRONGEST, product_id
    out = np.concatenate((body, tail), axis=1)
    return [(int(t_pk_us[i]) * 1000, out[i].tobytes()) for i in range(n_packets)]


# --------------------------------------------------------------------------------------------------------------
# pcap recordings


class PcapRecording(Recording):
    """A Velodyne UDP capture (classic pcap or pcapng) as a recording of :class:`LidarScan` in time order.

    model: "auto" (default: from the packet period and product byte, see :func:`detect_model`), "VLP16",
        "PUCK_HIRES" or "HDL32E"; ``lidar_model`` is the same option under the name open_recording documents.
    port: UDP destination port of data packets; position_port: of position packets (decoded: the first 1000 are
        kept in ``position_packets``, all are counted in ``n_position_packets``). Other datagrams are counted as
        skipped.
    Times: the pcap capture time supplies the hour of each packet's top-of-hour timestamp (module docstring).
    kinds: record kinds to yield, as for the other readers: without "lidar" the recording is empty.
    check_model: a model given that the packets' period contradicts (an HDL-32E's for a 16-laser model, or the
        other way round) is a :class:`ReaderError`, since every point would take the wrong beam geometry without a
        word; False decodes as told (reproducing a peer tool that trusts a wrong product byte).
    """

    def __init__(
        self,
        path: str | Path,
        model: str = "auto",
        port: int = 2368,
        position_port: int = 8308,
        lidar_model: str | None = None,
        min_range_m: float = 0.1,
        max_range_m: float = 200.0,
        cut_angle_deg: float | None = None,
        ros_azimuth: bool = False,
        batch_packets: int = 256,
        kinds: Sequence[str] | None = None,
        check_model: bool = True,
    ) -> None:
        super().__init__(Path(path))
        if not self.path.is_file():
            raise FileNotFoundError(f"pcap not found: {self.path}")
        self.lidar_wanted = kinds is None or "lidar" in kinds
        self.port = int(port)
        self.position_port = int(position_port)
        self.min_range_m, self.max_range_m = min_range_m, max_range_m
        self.cut_angle_deg = cut_angle_deg
        self.ros_azimuth = ros_azimuth
        self.batch_packets = max(1, int(batch_packets))
        self.position_packets: list[PositionPacket] = []
        self.n_position_packets = 0
        self.position_errors: list[str] = []
        self._counts: Counter | None = None
        want = given = (lidar_model or model).upper()
        if want == "AUTO":
            first = self._first_data_packets(64)
            if not first:
                raise ReaderError(f"{self.path}: no {DATA_PACKET_SIZE}-byte Velodyne data packets on UDP port {port}")
            try:
                want = detect_model(first)
            except DecodeError as err:
                raise ReaderError(f"{self.path}: {err}") from err
        self.model = _model(want).name
        if given != "AUTO" and check_model:
            # A model given that the packets' own period contradicts decodes every point with the wrong beam
            # geometry, without a word: refused (the product-id byte may lie, the period does not).
            try:
                family = packet_family(self._first_data_packets(64))
            except DecodeError as err:
                raise ReaderError(f"{self.path}: {err}") from err
            mine = "HDL32E" if self.model == "HDL32E" else "VLP16"
            if family is not None and family != mine:
                raise ReaderError(
                    f"{self.path}: model {self.model} given, but its packets come at the period of "
                    f"{'an HDL-32E' if family == 'HDL32E' else 'the 16-laser family (VLP-16, Puck LITE, Puck Hi-Res)'}: "
                    "leave the model out (auto) or give the right one"
                )

    @property
    def stream_name(self) -> str:
        return f"udp:{self.port}"

    def _first_data_packets(self, n: int) -> list[bytes]:
        from hw.pcap import iter_udp

        out: list[bytes] = []
        for d in iter_udp(self.path, SkipCounter(), self.stream_name):
            if d.dst_port == self.port and len(d.payload) == DATA_PACKET_SIZE:
                out.append(d.payload)
                if len(out) >= n:
                    break
        return out

    def streams(self) -> list[StreamInfo]:
        if not self.lidar_wanted:
            return []
        if self._counts is None:
            from hw.pcap import iter_udp

            c: Counter = Counter()
            for d in iter_udp(self.path, SkipCounter(), self.stream_name):
                if d.dst_port == self.port and len(d.payload) == DATA_PACKET_SIZE:
                    c["data"] += 1
                elif d.dst_port == self.position_port and len(d.payload) == POSITION_PACKET_SIZE:
                    c["position"] += 1
            self._counts = c
        c = self._counts
        return [
            StreamInfo(
                self.stream_name,
                "lidar",
                f"velodyne {self.model} ({c['data']} data packets, {c['position']} position packets)",
                None,
            )
        ]

    def __iter__(self) -> Iterator[LidarScan]:
        self._check_open()
        return self._iter_scans()

    def _iter_scans(self) -> Iterator[LidarScan]:
        if not self.lidar_wanted:
            return
        from hw.pcap import iter_udp

        name = self.stream_name
        self.position_packets = []
        self.n_position_packets = 0
        self.position_errors = []
        dec = VelodyneDecoder(
            self.model, self.min_range_m, self.max_range_m, self.ros_azimuth, skipped=self.skipped, stream=name
        )
        asm = ScanAssembler(dec, cut_angle_deg=self.cut_angle_deg)
        batch: list[bytes] = []
        stamps: list[int] = []
        last_t: int | None = None

        def ordered(scans: list[LidarScan]) -> Iterator[LidarScan]:
            nonlocal last_t
            for s in scans:
                if last_t is not None and s.t_ns <= last_t:
                    self.skipped.skip(name, "out-of-order scans")
                    continue
                last_t = s.t_ns
                yield s

        def data_packets() -> Iterator[tuple[bytes, int]]:
            """(payload, capture time) of the data packets; position packets are decoded on the way."""
            for d in iter_udp(self.path, self.skipped, name):
                if d.dst_port == self.port:
                    if len(d.payload) != DATA_PACKET_SIZE:
                        self.skipped.skip(name, "data packets of wrong length")
                        continue
                    yield d.payload, d.host_t_ns
                elif d.dst_port == self.position_port:
                    try:
                        pos = decode_position_packet(d.payload)
                    except DecodeError as err:
                        self.skipped.skip(f"udp:{self.position_port}", "bad position packets")
                        if len(self.position_errors) < 20:
                            self.position_errors.append(f"{self.path}: byte {d.offset}: {err}")
                        continue
                    self.n_position_packets += 1
                    if len(self.position_packets) < 1000:
                        self.position_packets.append(pos)
                else:
                    self.skipped.skip(name, "other UDP datagrams")

        # A packet whose time (its own past-the-hour stamp on the capture clock's hour) is thrown far off its
        # neighbours would otherwise become a scan of its own hours away.
        for payload, host_t_ns in drop_stamp_glitches(data_packets(), lambda d: _packet_time_ns(*d), self.skipped,
                                                      name, "data packets"):
            batch.append(payload)
            stamps.append(host_t_ns)
            if len(batch) >= self.batch_packets:
                yield from ordered(asm.add_many(batch, stamps))
                batch, stamps = [], []
        if batch:
            yield from ordered(asm.add_many(batch, stamps))
        yield from ordered(asm.flush())
