"""A tiny pcapng reader: UDP datagrams out of a capture file, no dependency.

Enough of the format (section header, interface description, enhanced and
simple packet blocks; Ethernet or raw IPv4 link types; IPv4 + UDP) to get
the NatNet datagrams out of a Wireshark capture, for tests and benchmarks.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import Iterator, NamedTuple

SHB = 0x0A0D0D0A
IDB = 0x00000001
SPB = 0x00000003
EPB = 0x00000006
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101


class PcapngError(ValueError):
    pass


class UdpDatagram(NamedTuple):
    timestamp: float          # seconds (interface resolution assumed microseconds)
    src: str
    sport: int
    dst: str
    dport: int
    payload: bytes


def _blocks(data: bytes) -> Iterator[tuple[int, bytes, str]]:
    o, n, endian = 0, len(data), "<"
    while o < n:
        if o + 12 > n:
            raise PcapngError(f"truncated block header at offset {o}")
        btype = struct.unpack_from(endian + "I", data, o)[0]
        if btype == SHB:
            magic = data[o + 8:o + 12]
            if magic == b"\x4d\x3c\x2b\x1a":
                endian = "<"
            elif magic == b"\x1a\x2b\x3c\x4d":
                endian = ">"
            else:
                raise PcapngError(f"bad byte-order magic at offset {o + 8}")
        length = struct.unpack_from(endian + "I", data, o + 4)[0]
        if length < 12 or length % 4 or o + length > n:
            raise PcapngError(f"bad block length {length} at offset {o + 4}")
        trailer = struct.unpack_from(endian + "I", data, o + length - 4)[0]
        if trailer != length:
            raise PcapngError(f"block at offset {o}: trailing length {trailer} != {length}")
        yield btype, data[o + 8:o + length - 4], endian
        o += length


def _ip(b: bytes) -> str:
    return ".".join(str(x) for x in b)


def _udp_from_ipv4(pkt: bytes) -> tuple[str, int, str, int, bytes] | None:
    if len(pkt) < 20 or pkt[0] >> 4 != 4:
        return None
    ihl = (pkt[0] & 0x0F) * 4
    total = struct.unpack_from(">H", pkt, 2)[0]
    flags_frag = struct.unpack_from(">H", pkt, 6)[0]
    if pkt[9] != 17 or flags_frag & 0x3FFF:      # not UDP, or a fragment
        return None
    ip = pkt[:total]
    if len(ip) < ihl + 8:
        return None
    sport, dport, ulen = struct.unpack_from(">HHH", ip, ihl)
    payload = ip[ihl + 8:ihl + ulen]
    if len(payload) != ulen - 8:
        return None
    return _ip(ip[12:16]), sport, _ip(ip[16:20]), dport, payload


def udp_datagrams(path: str | Path) -> list[UdpDatagram]:
    """Every complete, unfragmented UDP/IPv4 datagram in a pcapng file, in order."""
    data = Path(path).read_bytes()
    links: list[int] = []
    out: list[UdpDatagram] = []
    for btype, body, e in _blocks(data):
        if btype == SHB:
            links = []
        elif btype == IDB:
            links.append(struct.unpack_from(e + "H", body, 0)[0])
        elif btype in (EPB, SPB):
            if btype == EPB:
                iface, ts_hi, ts_lo, cap = struct.unpack_from(e + "IIII", body, 0)
                frame = body[20:20 + cap]
                ts = ((ts_hi << 32) | ts_lo) * 1e-6
            else:
                iface, ts = 0, 0.0
                frame = body[4:]
            if iface >= len(links):
                raise PcapngError(f"packet on undeclared interface {iface}")
            link = links[iface]
            if link == LINKTYPE_ETHERNET:
                o = 12
                ethertype = struct.unpack_from(">H", frame, o)[0]
                while ethertype in (0x8100, 0x88A8):      # VLAN tags
                    o += 4
                    ethertype = struct.unpack_from(">H", frame, o)[0]
                if ethertype != 0x0800:
                    continue
                ip = frame[o + 2:]
            elif link == LINKTYPE_RAW:
                ip = frame
            else:
                continue
            udp = _udp_from_ipv4(ip)
            if udp is not None:
                out.append(UdpDatagram(ts, *udp))
    return out
