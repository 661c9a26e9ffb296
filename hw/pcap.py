"""A small reader for packet captures (classic pcap and pcapng) that yields the UDP/IPv4 payloads inside.

Written here rather than taken from dpkt or scapy: a Velodyne capture needs only the record framing, four link
layers and the IPv4/UDP headers, and owning the ~150 lines lets every damaged byte be reported with its file offset
(dpkt raises bare struct errors) and keeps a runtime dependency out of ``hw``.

Supported: classic pcap in both byte orders, micro- and nanosecond magic; pcapng (SHB, IDB with ``if_tsresol``,
EPB, SPB); link types Ethernet (with 802.1Q/802.1ad tags), Linux cooked SLL and SLL2, raw IPv4, BSD loopback.
Frames that are not UDP over IPv4, IP fragments and frames shorter than their headers say are skipped and counted.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hw.errors import ReaderError
from hw.recording import SkipCounter

__all__ = ["UdpDatagram", "iter_udp"]

_LINK_ETHERNET = 1
_LINK_RAW = (101, 12, 14)
_LINK_LOOP = 0
_LINK_SLL = 113
_LINK_SLL2 = 276
_LINKS = {_LINK_ETHERNET: "Ethernet", **{k: "raw IPv4" for k in _LINK_RAW}, _LINK_LOOP: "BSD loopback",
          _LINK_SLL: "Linux cooked", _LINK_SLL2: "Linux cooked v2"}
_RESYNC_SPAN = 1 << 22  # how far past a corrupt record header the next good one is searched for, bytes
_MAX_RECORD = 1 << 18  # larger than any sane snaplen: a header claiming more is corrupt, not a big packet


@dataclass(frozen=True, slots=True)
class UdpDatagram:
    """One UDP payload: capture time (ns since the Unix epoch), ports, payload bytes and the record's file offset."""

    host_t_ns: int
    src_port: int
    dst_port: int
    payload: bytes
    offset: int


def _ipv4_udp(frame: bytes, start: int, skipped: SkipCounter, stream: str):
    """Return (src_port, dst_port, payload) of a UDP/IPv4 packet at ``frame[start:]`` or None (counted)."""
    if len(frame) < start + 20:
        skipped.skip(stream, "truncated packets")
        return None
    vihl = frame[start]
    if vihl >> 4 != 4:
        skipped.skip(stream, "non-IPv4 frames")
        return None
    ihl = (vihl & 0x0F) * 4
    total_len = int.from_bytes(frame[start + 2 : start + 4], "big")
    flags_frag = int.from_bytes(frame[start + 6 : start + 8], "big")
    if frame[start + 9] != 17:
        skipped.skip(stream, "non-UDP packets")
        return None
    if flags_frag & 0x3FFF:  # more-fragments flag or a fragment offset: Velodyne packets never fragment
        skipped.skip(stream, "IP fragments")
        return None
    u = start + ihl
    if ihl < 20 or len(frame) < u + 8 or total_len < ihl + 8:
        skipped.skip(stream, "truncated packets")
        return None
    # (a zero checksum field is left unfilled, as capture tools and checksum offload do: not checked)
    if frame[start + 10 : start + 12] != b"\x00\x00" and _ones_complement_sum(frame[start : start + ihl]) != 0xFFFF:
        skipped.skip(stream, "bad IPv4 header checksums")
        return None
    sport, dport, ulen = struct.unpack_from(">HHH", frame, u)
    end = u + ulen
    if ulen < 8 or end > len(frame) or end > start + total_len:
        skipped.skip(stream, "truncated packets")
        return None
    ucsum = int.from_bytes(frame[u + 6 : u + 8], "big")
    if ucsum:  # 0: the sender computed none (Velodyne data packets); else it must verify over the pseudo-header
        pseudo = bytes(frame[start + 12 : start + 20]) + b"\x00\x11" + ulen.to_bytes(2, "big")
        if _ones_complement_sum(pseudo + bytes(frame[u:end])) != 0xFFFF:
            skipped.skip(stream, "bad UDP checksums")
            return None
    return sport, dport, bytes(frame[u + 8 : end])


def _ones_complement_sum(data: bytes) -> int:
    """The 16-bit one's-complement sum of ``data`` (RFC 1071); 0xFFFF over a header with its checksum means good."""
    if len(data) % 2:
        data = bytes(data) + b"\x00"
    s = int(np.frombuffer(data, dtype=">u2").sum(dtype=np.uint64))
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return s


def _network_start(link: int, frame: bytes) -> int | None:
    """Offset of the IPv4 header in a frame of this link type, or None when the frame carries something else."""
    if link == _LINK_ETHERNET:
        off, etype = 12, None
        while len(frame) >= off + 2:
            etype = int.from_bytes(frame[off : off + 2], "big")
            if etype in (0x8100, 0x88A8):  # VLAN tags: skip 4 bytes each
                off += 4
                continue
            break
        return off + 2 if etype == 0x0800 else None
    if link == _LINK_SLL:
        return 16 if len(frame) >= 16 and frame[14:16] == b"\x08\x00" else None
    if link == _LINK_SLL2:
        return 20 if len(frame) >= 20 and frame[0:2] == b"\x08\x00" else None
    if link in _LINK_RAW:
        return 0
    if link == _LINK_LOOP:
        return 4 if len(frame) >= 4 and frame[0:4] in (b"\x02\x00\x00\x00", b"\x00\x00\x00\x02") else None
    return None


def _udp_from_frame(link, frame, t_ns, offset, skipped, stream) -> UdpDatagram | None:
    start = _network_start(link, frame)
    if start is None:
        skipped.skip(stream, "non-IPv4 frames")
        return None
    got = _ipv4_udp(frame, start, skipped, stream)
    if got is None:
        return None
    return UdpDatagram(t_ns, got[0], got[1], got[2], offset)


def iter_udp(path: Path, skipped: SkipCounter, stream: str = "pcap") -> Iterator[UdpDatagram]:
    """Yield every UDP/IPv4 datagram of a pcap or pcapng file in file order.

    Damage confined to one frame is counted in ``skipped`` under ``stream`` (bad IPv4 header and UDP checksums
    included, where the sender filled them in: Velodyne data packets carry no UDP checksum); a file cut short
    inside its last record is counted as "truncated records" (everything before it is good). A corrupt header that
    makes the rest unreadable raises :class:`ReaderError` naming the file and the byte offset.
    """
    path = Path(path)
    with path.open("rb") as f:
        head = f.read(4)
        if len(head) < 4:
            raise ReaderError(f"{path}: not a pcap file: only {len(head)} bytes (need a 24-byte header at offset 0)")
        if head == b"\x0a\x0d\x0d\x0a":
            yield from _iter_pcapng(path, f, skipped, stream)
            return
        magic = {
            b"\xd4\xc3\xb2\xa1": ("<", 1000),
            b"\xa1\xb2\xc3\xd4": (">", 1000),
            b"\x4d\x3c\xb2\xa1": ("<", 1),
            b"\xa1\xb2\x3c\x4d": (">", 1),
        }.get(head)
        if magic is None:
            raise ReaderError(
                f"{path}: not a pcap/pcapng file: magic {head.hex()} at offset 0 "
                "(expected d4c3b2a1, a1b2c3d4, 4d3cb2a1 or 0a0d0d0a)"
            )
        endian, frac_ns = magic
        rest = f.read(20)
        if len(rest) < 20:
            raise ReaderError(f"{path}: pcap global header truncated at byte {4 + len(rest)} (need 24 bytes)")
        link = struct.unpack(endian + "I", rest[16:20])[0] & 0x0FFFFFFF
        _check_link(path, link, "the global header")
        offset = 24
        rec_fmt = struct.Struct(endian + "IIII")
        frac_max = 1_000_000_000 // frac_ns
        last_sec: int | None = None
        while True:
            hdr = f.read(16)
            if not hdr:
                return
            if len(hdr) < 16:
                skipped.skip(stream, f"truncated records (file ends at byte {offset + len(hdr)})")
                return
            sec, frac, incl, _orig = rec_fmt.unpack(hdr)
            if incl > _MAX_RECORD or frac >= frac_max:
                # A damaged record header (one flipped bit in a length) would lose the rest of the capture: look
                # for the next header that is sane and followed by another sane one (or the end of the file).
                nxt, end = _resync(f, offset + 1, rec_fmt, frac_max, last_sec)
                if nxt is None and end is not None:  # the damage is in the last record(s)
                    skipped.skip(stream, "records lost to a corrupt record header")
                    skipped.skip(stream, "bytes skipped resynchronising", end - offset)
                    return
                if nxt is None:
                    raise ReaderError(
                        f"{path}: corrupt pcap record header at byte {offset} (captured length {incl}, sub-second "
                        f"field {frac}); no good record header in the next {_RESYNC_SPAN} bytes"
                    )
                skipped.skip(stream, "records lost to a corrupt record header")
                skipped.skip(stream, "bytes skipped resynchronising", nxt - offset)
                offset = nxt
                f.seek(offset)
                continue
            last_sec = sec
            frame = f.read(incl)
            if len(frame) < incl:
                skipped.skip(stream, f"truncated records (file ends at byte {offset + 16 + len(frame)})")
                return
            t_ns = sec * 1_000_000_000 + frac * frac_ns
            d = _udp_from_frame(link, frame, t_ns, offset, skipped, stream)
            if d is not None:
                yield d
            offset += 16 + incl


def _check_link(path: Path, link: int, where: str) -> None:
    if link not in _LINKS:
        known = ", ".join(f"{k} {v}" for k, v in sorted(_LINKS.items()))
        raise ReaderError(f"{path}: link type {link} in {where} is not supported (known: {known})")


def _sane_record(sec: int, frac: int, incl: int, _orig: int, frac_max: int, last_sec: int | None) -> bool:
    """A classic pcap record header found by :func:`_resync` among packet bytes: a captured length within reason,
    its time within an hour of the previous record's. The original length is information only."""
    return 0 < incl <= _MAX_RECORD and frac < frac_max and (last_sec is None or abs(sec - last_sec) <= 3600)


def _resync(f, start: int, rec_fmt: struct.Struct, frac_max: int, last_sec: int | None
            ) -> tuple[int | None, int | None]:
    """(offset of the first sane record header after ``start`` whose record is followed by another sane header or
    by the end of the file, None when there is none within ``_RESYNC_SPAN`` bytes; the file's size when the search
    reached its end, else None)."""
    f.seek(start)
    buf = f.read(_RESYNC_SPAN + 2 * (16 + _MAX_RECORD))
    at_end = len(buf) < _RESYNC_SPAN + 2 * (16 + _MAX_RECORD)
    hits: set[int] = set()
    if last_sec is None:  # the first record's header: every offset near it is a candidate
        hits.update(range(min(len(buf), 1 << 16)))
    # Candidates: the previous record's second (and the next few) as the header's first field.
    for sec in ([] if last_sec is None else range(max(last_sec - 1, 0), last_sec + 60)):
        pat = rec_fmt.pack(sec, 0, 0, 0)[:4]
        i = buf.find(pat)
        while 0 <= i < _RESYNC_SPAN:
            hits.add(i)
            i = buf.find(pat, i + 1)
    for i in sorted(hits):
        if i + 16 > len(buf):
            break
        sec, frac, incl, orig = rec_fmt.unpack_from(buf, i)
        if not _sane_record(sec, frac, incl, orig, frac_max, last_sec):
            continue
        j = i + 16 + incl
        end = start + len(buf) if at_end else None
        if j == len(buf) and at_end:
            return start + i, end
        if j + 16 <= len(buf) and _sane_record(*rec_fmt.unpack_from(buf, j), frac_max, sec):
            return start + i, end
    return None, (start + len(buf) if at_end else None)


def _iter_pcapng(path: Path, f, skipped: SkipCounter, stream: str) -> Iterator[UdpDatagram]:
    """pcapng blocks, read one at a time: the section header sets the byte order, interface blocks the link type
    and clock unit of the packets that follow."""
    f.seek(0)
    offset = 0
    endian = "<"
    ifaces: list[tuple[int, float]] = []  # (link type, ns per timestamp tick)
    while True:
        head = f.read(12)
        if not head:
            return
        if len(head) < 12:
            skipped.skip(stream, f"truncated records (file ends at byte {offset + len(head)})")
            return
        if head[:4] == b"\x0a\x0d\x0d\x0a":
            bom = head[8:12]
            if bom == b"\x4d\x3c\x2b\x1a":
                endian = "<"
            elif bom == b"\x1a\x2b\x3c\x4d":
                endian = ">"
            else:
                raise ReaderError(f"{path}: pcapng section header with bad byte-order magic at byte {offset}")
            ifaces = []
        btype, blen = struct.unpack_from(endian + "II", head, 0)
        if blen < 12 or blen % 4 or blen > _MAX_RECORD + 64:
            raise ReaderError(f"{path}: corrupt pcapng block header at byte {offset} (block length {blen})")
        rest = f.read(blen - 12)
        if len(rest) < blen - 12:
            skipped.skip(stream, f"truncated records (file ends at byte {offset + 12 + len(rest)})")
            return
        body = (head[8:] + rest)[: blen - 12]  # block body without type, length and trailing length
        if btype == 1:  # interface description
            link = struct.unpack_from(endian + "H", body, 0)[0]
            ns_per_tick = 1000.0  # default resolution 1 us
            opt = 8
            while opt + 4 <= len(body):
                code, olen = struct.unpack_from(endian + "HH", body, opt)
                if code == 0:
                    break
                if code == 9 and olen >= 1 and opt + 4 < len(body):  # if_tsresol: 10^-x or 2^-x seconds
                    r = body[opt + 4]
                    ns_per_tick = 1e9 * (2.0 ** -(r & 0x7F) if r & 0x80 else 10.0**-r)
                opt += 4 + ((olen + 3) // 4) * 4
            _check_link(path, link, f"interface block {len(ifaces)}")
            ifaces.append((link, ns_per_tick))
        elif btype == 6:  # enhanced packet
            if len(body) < 20:
                skipped.skip(stream, "truncated packets")
            else:
                iface, th, tl, incl, _orig = struct.unpack_from(endian + "IIIII", body, 0)
                if iface >= len(ifaces) or 20 + incl > len(body):
                    skipped.skip(stream, "corrupt pcapng packet blocks")
                else:
                    link, ns_per_tick = ifaces[iface]
                    ticks = (th << 32) | tl
                    t_ns = ticks * int(ns_per_tick) if ns_per_tick >= 1 else int(ticks * ns_per_tick)
                    d = _udp_from_frame(link, body[20 : 20 + incl], t_ns, offset, skipped, stream)
                    if d is not None:
                        yield d
        elif btype == 3:  # simple packet: no timestamp, so it cannot be placed in time
            skipped.skip(stream, "pcapng simple packets (no timestamp)")
        offset += blen
