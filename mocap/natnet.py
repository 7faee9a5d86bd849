"""OptiTrack NatNet messages: pure parse and pack, bitstream 3.0 to 4.x.

No sockets, no clocks, no threads: bytes in, values out (and back). The
layouts follow the public NatNet description (REFERENCE.md §4):

* every message is ``u16 message id, u16 payload length`` then the
  little-endian payload;
* a frame of data (id 7) is: frame number; marker sets; legacy unlabeled
  markers; rigid bodies (38 bytes each); skeletons; assets (4.1+); labeled
  markers (26 bytes each); force plates; devices; then the suffix (timecode,
  subframe, f64 timestamp, three u64 host-tick stamps, 4.1+: u32 pair of
  precision time, i16 params, i32 end tag). From 4.1 every section count is
  followed by an i32 byte size of the section, which we check against what
  the layout says.

Strictness: every count and length is checked against the bytes that are
left before it is used (so nothing is allocated from an unchecked count),
the header's payload length must match the datagram, and a message must be
consumed exactly. Any violation raises :class:`NatNetError`, which names the
byte offset (from the start of the datagram) and the field. Nothing else is
raised for any input bytes.

Speed: the frame parser uses precompiled :class:`struct.Struct` objects and
``unpack_from``/``iter_unpack`` on a memoryview; a frame with a few rigid
bodies parses in about 5-7 µs in CPython (see ``python -m mocap.bench parse``):
marker arrays are bounds-checked at parse time but decoded only when read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from collections.abc import Sequence
from typing import NamedTuple, Union

__all__ = [
    "NatNetError", "Version", "SUPPORTED_MIN", "SUPPORTED_MAX",
    "NAT_CONNECT", "NAT_SERVERINFO", "NAT_REQUEST", "NAT_RESPONSE", "NAT_REQUEST_MODELDEF",
    "NAT_MODELDEF", "NAT_REQUEST_FRAMEOFDATA", "NAT_FRAMEOFDATA", "NAT_MESSAGESTRING",
    "NAT_DISCONNECT", "NAT_KEEPALIVE", "NAT_ECHOREQUEST", "NAT_ECHORESPONSE", "NAT_DISCOVERY",
    "NAT_UNRECOGNIZED_REQUEST", "COMMAND_PORT", "DATA_PORT", "MULTICAST_GROUP",
    "RigidBody", "LabeledMarker", "MarkerSet", "Skeleton", "Asset", "AnalogDevice",
    "FrameOfData", "ServerInfo", "RigidBodyMarker", "RigidBodyDescription",
    "MarkerSetDescription", "SkeletonDescription", "OtherDescription", "ModelDefinitions",
    "Connect", "Discovery", "KeepAlive", "RequestModelDefinitions", "RequestFrame",
    "Disconnect", "EchoRequest", "EchoResponse", "Request", "Response", "MessageString",
    "UnrecognizedRequest", "Packed", "DD_MARKERSET", "DD_RIGIDBODY", "DD_SKELETON", "DD_FORCEPLATE",
    "DD_DEVICE", "DD_CAMERA", "DD_ASSET", "message_id", "parse", "parse_frame", "parse_server_info",
    "parse_model_definitions", "pack_frame", "pack_server_info", "pack_model_definitions",
    "pack_connect", "pack_discovery", "pack_keep_alive", "pack_request_model_definitions",
    "pack_request_frame", "pack_disconnect", "pack_echo_request", "pack_echo_response",
    "pack_request", "pack_response", "pack_message_string", "pack_unrecognized_request",
    "pack", "version_tuple",
]

# --- message ids and ports --------------------------------------------------

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_ECHOREQUEST = 12
NAT_ECHORESPONSE = 13
NAT_DISCOVERY = 14
NAT_UNRECOGNIZED_REQUEST = 100

COMMAND_PORT = 1510
DATA_PORT = 1511
MULTICAST_GROUP = "239.255.42.99"

# Data-description (model definition) kinds.
DD_MARKERSET = 0
DD_RIGIDBODY = 1
DD_SKELETON = 2
DD_FORCEPLATE = 3
DD_DEVICE = 4
DD_CAMERA = 5
DD_ASSET = 6

Version = tuple  # (major, minor)
SUPPORTED_MIN = (3, 0)
SUPPORTED_MAX = (4, 255)   # any 4.x

MAX_DATAGRAM = 65535 + 4


class NatNetError(ValueError):
    """A malformed NatNet datagram: names the byte offset and the field."""

    def __init__(self, offset: int, fieldname: str, problem: str):
        self.offset = offset
        self.field = fieldname
        self.problem = problem
        super().__init__(f"NatNet: {fieldname} at byte offset {offset}: {problem}")


def version_tuple(version) -> tuple[int, int]:
    """(major, minor) from a tuple/list of >= 2 ints or a "4.1" string."""
    if isinstance(version, str):
        parts = version.split(".")
        try:
            major, minor = int(parts[0]), int(parts[1]) if len(parts) > 1 else 0
        except ValueError:
            raise ValueError(f"bad NatNet version {version!r}") from None
    else:
        major, minor = int(version[0]), int(version[1])
    if not (SUPPORTED_MIN <= (major, minor) <= SUPPORTED_MAX):
        raise ValueError(f"NatNet bitstream {major}.{minor} not supported (3.0 .. 4.x)")
    return major, minor


# --- precompiled structs -----------------------------------------------------

_HDR = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_II = struct.Struct("<ii")
_I16 = struct.Struct("<h")
_F32 = struct.Struct("<f")
_U64 = struct.Struct("<Q")
_QQ = struct.Struct("<QQ")
_XYZ = struct.Struct("<3f")
_XYZW = struct.Struct("<4f")
_RB = struct.Struct("<i3f4ffh")        # 38 bytes: id, xyz, qxqyqzqw, mean error, params
_LM = struct.Struct("<i3ffhf")         # 26 bytes: id, xyz, size, params, residual
_SUFFIX_30 = struct.Struct("<IIdQQQhi")     # 46 bytes
_SUFFIX_41 = struct.Struct("<IIdQQQIIhi")   # 54 bytes
_SERVERINFO_FIXED = struct.Struct("<256s4B4B")       # 264
_SERVERINFO_CLOCK = struct.Struct("<QHB4B")           # 15
_CONNECT = struct.Struct("<256s4B4B")

RB_SIZE = _RB.size
LM_SIZE = _LM.size
assert RB_SIZE == 38 and LM_SIZE == 26
assert _SUFFIX_30.size == 46 and _SUFFIX_41.size == 54


# --- values ------------------------------------------------------------------


class RigidBody(NamedTuple):
    """One rigid body in a frame, in Motive's frame (metres)."""

    id: int
    position: tuple          # (x, y, z)
    orientation: tuple       # (qx, qy, qz, qw)
    error: float             # mean marker error (m)
    params: int              # bit 0: tracking valid

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & 1)


class LabeledMarker(NamedTuple):
    id: int                  # model id << 16 | marker id
    position: tuple
    size: float
    params: int              # bit 0 occluded, 1 point-cloud solved, 2 model solved
    residual: float

    @property
    def model_id(self) -> int:
        return (self.id >> 16) & 0xFFFF

    @property
    def marker_id(self) -> int:
        return self.id & 0xFFFF

    @property
    def occluded(self) -> bool:
        return bool(self.params & 1)

    @property
    def point_cloud_solved(self) -> bool:
        return bool(self.params & 2)

    @property
    def model_solved(self) -> bool:
        return bool(self.params & 4)


class MarkerSet(NamedTuple):
    name: str
    markers: tuple           # of (x, y, z); a Packed sequence when parsed


class Skeleton(NamedTuple):
    id: int
    rigid_bodies: tuple      # of RigidBody


class Asset(NamedTuple):
    id: int
    rigid_bodies: tuple      # of RigidBody
    markers: tuple           # of LabeledMarker (same 26-byte layout)


class AnalogDevice(NamedTuple):
    """A force plate or a device: id and, per channel, its analog samples."""

    id: int
    channels: tuple          # of tuple[float, ...]


class FrameOfData(NamedTuple):
    """A frame. When parsed, the marker arrays (``unlabeled_markers``,
    ``labeled_markers``, each marker set's and asset's markers) are
    :class:`Packed` sequences: checked, decoded when read, equal to tuples."""

    frame_number: int
    marker_sets: tuple = ()
    unlabeled_markers: tuple = ()
    rigid_bodies: tuple = ()
    skeletons: tuple = ()
    assets: tuple = ()               # 4.1+ only
    labeled_markers: tuple = ()
    force_plates: tuple = ()
    devices: tuple = ()
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0           # seconds since Motive started streaming
    stamp_camera_mid_exposure: int = 0   # host ticks (divide by ServerInfo.clock_frequency)
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_secs: int = 0    # 4.1+
    precision_timestamp_frac_secs: int = 0
    params: int = 0                  # bit 0 recording, bit 1 tracked models changed

    @property
    def is_recording(self) -> bool:
        return bool(self.params & 1)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & 2)


@dataclass(frozen=True)
class ServerInfo:
    application: str = "Motive"
    application_version: tuple = (0, 0, 0, 0)
    natnet_version: tuple = (3, 0, 0, 0)
    # NatNet 3.0+ connection info; None when the server sent the short form.
    clock_frequency: int | None = None     # host ticks per second
    data_port: int | None = None
    multicast: bool | None = None
    multicast_address: str | None = None

    @property
    def bitstream(self) -> tuple[int, int]:
        return (self.natnet_version[0], self.natnet_version[1])


class RigidBodyMarker(NamedTuple):
    offset: tuple             # (x, y, z) in the body's frame
    active_label: int
    name: str = ""            # 4.0+


@dataclass(frozen=True)
class RigidBodyDescription:
    name: str
    id: int
    parent_id: int = -1
    offset: tuple = (0.0, 0.0, 0.0)
    markers: tuple = ()                       # of RigidBodyMarker
    orientation: tuple = (0.0, 0.0, 0.0, 1.0)  # 4.2+ only on the wire


@dataclass(frozen=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple = ()


@dataclass(frozen=True)
class SkeletonDescription:
    name: str
    id: int
    rigid_bodies: tuple = ()                  # of RigidBodyDescription


@dataclass(frozen=True)
class OtherDescription:
    """A description of a kind we do not use (force plate, device, camera, asset):
    its kind and name, skipped by its layout."""

    kind: int
    name: str
    raw: bytes = b""          # the description's bytes as sent


@dataclass(frozen=True)
class ModelDefinitions:
    rigid_bodies: tuple = ()                  # of RigidBodyDescription
    marker_sets: tuple = ()
    skeletons: tuple = ()
    others: tuple = ()
    order: tuple = ()         # kinds in the order sent, for exact re-packing

    def names_by_id(self) -> dict[int, str]:
        return {rb.id: rb.name for rb in self.rigid_bodies}


@dataclass(frozen=True)
class Connect:
    name: str = "NatNetLib"
    application_version: tuple = (0, 0, 0, 0)
    natnet_version: tuple = (0, 0, 0, 0)
    raw: bytes = b""          # payload as sent (the 4.x sample clients vary it)


@dataclass(frozen=True)
class Discovery(Connect):
    pass


@dataclass(frozen=True)
class KeepAlive:
    pass


@dataclass(frozen=True)
class RequestModelDefinitions:
    pass


@dataclass(frozen=True)
class RequestFrame:
    pass


@dataclass(frozen=True)
class Disconnect:
    pass


@dataclass(frozen=True)
class EchoRequest:
    client_stamp: int         # opaque to the server, echoed back (we use monotonic ns)


@dataclass(frozen=True)
class EchoResponse:
    client_stamp: int
    server_stamp: int         # server host ticks when it answered


@dataclass(frozen=True)
class Request:
    command: str              # e.g. "Bitstream,4.1", "FrameRate"


@dataclass(frozen=True)
class Response:
    payload: bytes            # a string, or a 4-byte int, depending on the request

    @property
    def text(self) -> str:
        return self.payload.split(b"\0", 1)[0].decode("utf-8", "replace")


@dataclass(frozen=True)
class MessageString:
    text: str


@dataclass(frozen=True)
class UnrecognizedRequest:
    payload: bytes = b""


Message = Union[FrameOfData, ServerInfo, ModelDefinitions, Connect, Discovery, KeepAlive,
                RequestModelDefinitions, RequestFrame, Disconnect, EchoRequest, EchoResponse,
                Request, Response, MessageString, UnrecognizedRequest]


# --- helpers -----------------------------------------------------------------


def _need(n: int, o: int, k: int, fieldname: str) -> None:
    if o + k > n:
        raise NatNetError(o, fieldname, f"needs {k} bytes, {max(n - o, 0)} left")


def _count(buf, n: int, o: int, elem: int, fieldname: str) -> int:
    """Read an i32 count at o and check count * elem bytes can follow."""
    if o + 4 > n:
        raise NatNetError(o, fieldname, f"needs 4 bytes, {max(n - o, 0)} left")
    c = _I32.unpack_from(buf, o)[0]
    if c < 0:
        raise NatNetError(o, fieldname, f"negative count {c}")
    if c * elem > n - o - 4:
        raise NatNetError(o, fieldname, f"count {c} needs at least {c * elem} bytes, {n - o - 4} left")
    return c


def _cstr(buf, n: int, o: int, fieldname: str) -> tuple[str, int]:
    """A NUL-terminated string at o: (text, offset after the NUL)."""
    end = buf.find(b"\0", o, n) if isinstance(buf, (bytes, bytearray)) else bytes(buf[o:n]).find(b"\0") + o
    if end < o:
        raise NatNetError(o, fieldname, "string has no terminating NUL before the end")
    return bytes(buf[o:end]).decode("utf-8", "replace"), end + 1


def _fixed_str(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def _header(data, expect_id: int | None = None) -> tuple[int, int]:
    n = len(data)
    if n < 4:
        raise NatNetError(0, "header", f"datagram of {n} bytes is shorter than the 4-byte header")
    mid, length = _HDR.unpack_from(data, 0)
    if length != n - 4:
        raise NatNetError(2, "payload length", f"header says {length} bytes, datagram carries {n - 4}")
    if expect_id is not None and mid != expect_id:
        raise NatNetError(0, "message id", f"expected {expect_id}, got {mid}")
    return mid, n


def message_id(data) -> int:
    """The message id of a datagram (checks only that the header is there)."""
    if len(data) < 4:
        raise NatNetError(0, "header", f"datagram of {len(data)} bytes is shorter than the 4-byte header")
    return _HDR.unpack_from(data, 0)[0]


# --- frame of data -------------------------------------------------------------


_tnew = tuple.__new__


def _rigid_bodies(buf, o: int, c: int) -> tuple:
    # caller has checked o + 38 * c <= n
    return tuple([_tnew(RigidBody, (r[0], (r[1], r[2], r[3]), (r[4], r[5], r[6], r[7]), r[8], r[9]))
                  for r in _RB.iter_unpack(buf[o:o + RB_SIZE * c])])


def _lm_from_raw(r) -> LabeledMarker:
    return _tnew(LabeledMarker, (r[0], (r[1], r[2], r[3]), r[4], r[5], r[6]))


class Packed(Sequence):
    """A checked, not yet decoded array of fixed-size records (markers): decoded
    when read, so a frame's marker sections cost almost nothing to parse.
    Compares equal to the tuple of its records."""

    __slots__ = ("_raw", "_struct", "_make")

    def __init__(self, raw: bytes, st: struct.Struct, make=None):
        self._raw, self._struct, self._make = raw, st, make

    def __len__(self) -> int:
        return len(self._raw) // self._struct.size

    def __iter__(self):
        make = self._make
        if make is None:
            return self._struct.iter_unpack(self._raw)
        return map(make, self._struct.iter_unpack(self._raw))

    def __getitem__(self, i):
        if isinstance(i, slice):
            return tuple(self)[i]
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError("index out of range")
        r = self._struct.unpack_from(self._raw, i * self._struct.size)
        return r if self._make is None else self._make(r)

    def __eq__(self, other):
        if isinstance(other, (Packed, tuple, list)):
            return tuple(self) == tuple(other)
        return NotImplemented

    def __hash__(self):
        return hash(tuple(self))

    def __repr__(self):
        return repr(tuple(self))


def _labeled(buf, o: int, c: int) -> Packed:
    return Packed(bytes(buf[o:o + LM_SIZE * c]), _LM, _lm_from_raw)


def _xyz_array(buf, o: int, c: int) -> Packed:
    return Packed(bytes(buf[o:o + 12 * c]), _XYZ)


_EMPTY_LM = Packed(b"", _LM, _lm_from_raw)
_EMPTY_XYZ = Packed(b"", _XYZ)


def _analog(buf, n: int, o: int, c: int, what: str) -> tuple[tuple, int]:
    """Force plates or devices: c x (i32 id, i32 channels, channels x (i32 frames, frames x f32))."""
    out = []
    for i in range(c):
        _need(n, o, 8, f"{what}[{i}] id and channel count")
        dev_id, nch = _II.unpack_from(buf, o)
        if nch < 0 or nch * 4 > n - o - 8:
            raise NatNetError(o + 4, f"{what}[{i}] channel count", f"bad count {nch} for {n - o - 8} bytes left")
        o += 8
        chans = []
        for j in range(nch):
            nf = _count(buf, n, o, 4, f"{what}[{i}] channel[{j}] frame count")
            o += 4
            chans.append(struct.unpack_from(f"<{nf}f", buf, o) if nf else ())
            o += 4 * nf
        out.append(AnalogDevice(dev_id, tuple(chans)))
    return tuple(out), o


def parse_frame(data, version=(3, 0)) -> FrameOfData:
    """Parse a NAT_FRAMEOFDATA datagram (header included) for a bitstream version."""
    major, minor = version[0], version[1]
    if not ((3, 0) <= (major, minor) <= SUPPORTED_MAX):
        raise ValueError(f"NatNet bitstream {major}.{minor} not supported (3.0 .. 4.x)")
    sized = major > 4 or (major == 4 and minor >= 1)
    n = len(data)
    if n < 4:
        raise NatNetError(0, "header", f"datagram of {n} bytes is shorter than the 4-byte header")
    mid, length = _HDR.unpack_from(data, 0)
    if mid != NAT_FRAMEOFDATA:
        raise NatNetError(0, "message id", f"expected {NAT_FRAMEOFDATA}, got {mid}")
    if length != n - 4:
        raise NatNetError(2, "payload length", f"header says {length} bytes, datagram carries {n - 4}")
    buf = data if isinstance(data, bytes) else bytes(data)
    I32 = _I32.unpack_from
    II = _II.unpack_from
    o = 4
    if n < 8:
        raise NatNetError(4, "frame number", f"needs 4 bytes, {n - 4} left")
    frame_number = I32(buf, 4)[0]
    o = 8

    # -- each section: count (and, 4.1+, byte size), then its elements
    def section(o, name, elem):
        if sized:
            if o + 8 > n:
                raise NatNetError(o, f"{name} count and size", f"needs 8 bytes, {max(n - o, 0)} left")
            c, size = II(buf, o)
            if c < 0:
                raise NatNetError(o, f"{name} count", f"negative count {c}")
            if size < 0 or size > n - o - 8:
                raise NatNetError(o + 4, f"{name} size", f"size {size} with {n - o - 8} bytes left")
            if c * elem > size:
                raise NatNetError(o, f"{name} count", f"count {c} needs at least {c * elem} bytes, size is {size}")
            return c, o + 8, o + 8 + size
        if o + 4 > n:
            raise NatNetError(o, f"{name} count", f"needs 4 bytes, {max(n - o, 0)} left")
        c = I32(buf, o)[0]
        if c < 0:
            raise NatNetError(o, f"{name} count", f"negative count {c}")
        if c * elem > n - o - 4:
            raise NatNetError(o, f"{name} count", f"count {c} needs at least {c * elem} bytes, {n - o - 4} left")
        return c, o + 4, -1

    def close(o, end, name):
        if end >= 0 and o != end:
            raise NatNetError(o, f"{name} size", f"section ends at {o}, its size says {end}")

    # marker sets
    c, o, end = section(o, "marker set", 5)
    if c:
        sets = []
        for i in range(c):
            name, o = _cstr(buf, n, o, f"marker set[{i}] name")
            k = _count(buf, n, o, 12, f"marker set[{i}] marker count")
            o += 4
            sets.append(MarkerSet(name, _xyz_array(buf, o, k)))
            o += 12 * k
        marker_sets = tuple(sets)
    else:
        marker_sets = ()
    close(o, end, "marker set")

    # legacy unlabeled ("other") markers
    c, o, end = section(o, "unlabeled marker", 12)
    unlabeled = _xyz_array(buf, o, c) if c else ()
    o += 12 * c
    close(o, end, "unlabeled marker")

    # rigid bodies
    c, o, end = section(o, "rigid body", RB_SIZE)
    rigid_bodies = _rigid_bodies(buf, o, c) if c else ()
    o += RB_SIZE * c
    close(o, end, "rigid body")

    # skeletons
    c, o, end = section(o, "skeleton", 8)
    skeletons = ()
    if c:
        sk = []
        for i in range(c):
            _need(n, o, 8, f"skeleton[{i}] id and rigid body count")
            sid, k = II(buf, o)
            if k < 0 or k * RB_SIZE > n - o - 8:
                raise NatNetError(o + 4, f"skeleton[{i}] rigid body count", f"bad count {k} for {n - o - 8} bytes left")
            o += 8
            sk.append(Skeleton(sid, _rigid_bodies(buf, o, k)))
            o += RB_SIZE * k
        skeletons = tuple(sk)
    close(o, end, "skeleton")

    # assets (4.1+)
    assets = ()
    if sized:
        c, o, end = section(o, "asset", 12)
        if c:
            al = []
            for i in range(c):
                _need(n, o, 8, f"asset[{i}] id and rigid body count")
                aid, k = II(buf, o)
                if k < 0 or k * RB_SIZE > n - o - 8:
                    raise NatNetError(o + 4, f"asset[{i}] rigid body count", f"bad count {k} for {n - o - 8} bytes left")
                o += 8
                rbs = _rigid_bodies(buf, o, k)
                o += RB_SIZE * k
                m = _count(buf, n, o, LM_SIZE, f"asset[{i}] marker count")
                o += 4
                al.append(Asset(aid, rbs, _labeled(buf, o, m)))
                o += LM_SIZE * m
            assets = tuple(al)
        close(o, end, "asset")

    # labeled markers
    c, o, end = section(o, "labeled marker", LM_SIZE)
    labeled = _labeled(buf, o, c) if c else ()
    o += LM_SIZE * c
    close(o, end, "labeled marker")

    # force plates, devices
    c, o, end = section(o, "force plate", 8)
    force_plates = ()
    if c:
        force_plates, o = _analog(buf, n if end < 0 else end, o, c, "force plate")
    close(o, end, "force plate")
    c, o, end = section(o, "device", 8)
    devices = ()
    if c:
        devices, o = _analog(buf, n if end < 0 else end, o, c, "device")
    close(o, end, "device")

    # suffix
    if sized:
        if n - o != 54:
            raise NatNetError(o, "frame suffix", f"4.1+ suffix is 54 bytes, {n - o} left")
        (tc, tcs, ts, s_mid, s_rx, s_tx, p_s, p_f, params, eod) = _SUFFIX_41.unpack_from(buf, o)
    else:
        if n - o != 46:
            raise NatNetError(o, "frame suffix", f"3.0-4.0 suffix is 46 bytes, {n - o} left")
        (tc, tcs, ts, s_mid, s_rx, s_tx, params, eod) = _SUFFIX_30.unpack_from(buf, o)
        p_s = p_f = 0
    if eod != 0:
        raise NatNetError(n - 4, "end-of-data tag", f"expected 0, got {eod}")
    return _tnew(FrameOfData, (frame_number, marker_sets, unlabeled, rigid_bodies, skeletons, assets,
                               labeled, force_plates, devices, tc, tcs, ts, s_mid, s_rx, s_tx, p_s, p_f,
                               params))


def _pack_rb(rb) -> bytes:
    return _RB.pack(rb.id, *rb.position, *rb.orientation, rb.error, rb.params)


def _pack_lm(m) -> bytes:
    return _LM.pack(m.id, *m.position, m.size, m.params, m.residual)


def _pack_analog(devs) -> bytes:
    parts = []
    for d in devs:
        parts.append(_II.pack(d.id, len(d.channels)))
        for ch in d.channels:
            parts.append(_I32.pack(len(ch)))
            parts.append(struct.pack(f"<{len(ch)}f", *ch))
    return b"".join(parts)


def pack_frame(frame: FrameOfData, version=(3, 0)) -> bytes:
    """The NAT_FRAMEOFDATA datagram for a frame at a bitstream version."""
    major, minor = version_tuple(version)
    sized = major > 4 or (major == 4 and minor >= 1)

    def sect(count: int, body: bytes) -> bytes:
        return (_II.pack(count, len(body)) if sized else _I32.pack(count)) + body

    parts = [_I32.pack(frame.frame_number)]
    ms = b"".join(m.name.encode() + b"\0" + _I32.pack(len(m.markers))
                  + b"".join(_XYZ.pack(*p) for p in m.markers) for m in frame.marker_sets)
    parts.append(sect(len(frame.marker_sets), ms))
    parts.append(sect(len(frame.unlabeled_markers),
                      b"".join(_XYZ.pack(*p) for p in frame.unlabeled_markers)))
    parts.append(sect(len(frame.rigid_bodies), b"".join(_pack_rb(rb) for rb in frame.rigid_bodies)))
    sk = b"".join(_II.pack(s.id, len(s.rigid_bodies)) + b"".join(_pack_rb(rb) for rb in s.rigid_bodies)
                  for s in frame.skeletons)
    parts.append(sect(len(frame.skeletons), sk))
    if sized:
        a = b"".join(_II.pack(x.id, len(x.rigid_bodies)) + b"".join(_pack_rb(rb) for rb in x.rigid_bodies)
                     + _I32.pack(len(x.markers)) + b"".join(_pack_lm(m) for m in x.markers)
                     for x in frame.assets)
        parts.append(sect(len(frame.assets), a))
    elif frame.assets:
        raise ValueError(f"assets need bitstream 4.1+, not {major}.{minor}")
    parts.append(sect(len(frame.labeled_markers), b"".join(_pack_lm(m) for m in frame.labeled_markers)))
    parts.append(sect(len(frame.force_plates), _pack_analog(frame.force_plates)))
    parts.append(sect(len(frame.devices), _pack_analog(frame.devices)))
    if sized:
        parts.append(_SUFFIX_41.pack(frame.timecode, frame.timecode_sub, frame.timestamp,
                                     frame.stamp_camera_mid_exposure, frame.stamp_data_received,
                                     frame.stamp_transmit, frame.precision_timestamp_secs,
                                     frame.precision_timestamp_frac_secs, frame.params, 0))
    else:
        parts.append(_SUFFIX_30.pack(frame.timecode, frame.timecode_sub, frame.timestamp,
                                     frame.stamp_camera_mid_exposure, frame.stamp_data_received,
                                     frame.stamp_transmit, frame.params, 0))
    return _with_header(NAT_FRAMEOFDATA, b"".join(parts))


def _with_header(mid: int, payload: bytes) -> bytes:
    if len(payload) > 65535:
        raise ValueError(f"NatNet payload of {len(payload)} bytes exceeds the u16 length field")
    return _HDR.pack(mid, len(payload)) + payload


# --- server info ---------------------------------------------------------------


def parse_server_info(data) -> ServerInfo:
    _, n = _header(data, NAT_SERVERINFO)
    if n - 4 not in (264, 279):
        raise NatNetError(2, "payload length", f"server info is 264 or 279 bytes, not {n - 4}")
    raw_name, a0, a1, a2, a3, v0, v1, v2, v3 = _SERVERINFO_FIXED.unpack_from(data, 4)
    kw = {}
    if n - 4 == 279:
        freq, port, mc, m0, m1, m2, m3 = _SERVERINFO_CLOCK.unpack_from(data, 268)
        if mc > 1:
            raise NatNetError(278, "multicast flag", f"expected 0 or 1, got {mc}")
        kw = dict(clock_frequency=freq, data_port=port, multicast=bool(mc),
                  multicast_address=f"{m0}.{m1}.{m2}.{m3}")
    return ServerInfo(_fixed_str(raw_name), (a0, a1, a2, a3), (v0, v1, v2, v3), **kw)


def _ipv4(text: str) -> tuple[int, int, int, int]:
    parts = [int(p) for p in text.split(".")]
    if len(parts) != 4 or not all(0 <= p <= 255 for p in parts):
        raise ValueError(f"bad IPv4 address {text!r}")
    return tuple(parts)  # type: ignore[return-value]


def _name256(name: str) -> bytes:
    raw = name.encode()
    if len(raw) > 255:
        raise ValueError("name longer than 255 bytes")
    return raw


def pack_server_info(info: ServerInfo) -> bytes:
    payload = _SERVERINFO_FIXED.pack(_name256(info.application), *info.application_version,
                                     *info.natnet_version)
    if info.clock_frequency is not None:
        payload += _SERVERINFO_CLOCK.pack(info.clock_frequency,
                                          DATA_PORT if info.data_port is None else info.data_port,
                                          1 if info.multicast else 0,
                                          *_ipv4(info.multicast_address or MULTICAST_GROUP))
    return _with_header(NAT_SERVERINFO, payload)


# --- model definitions -------------------------------------------------------------


def _rb_description(buf, n, o, version, where) -> tuple[RigidBodyDescription, int]:
    major, minor = version
    name, o = _cstr(buf, n, o, f"{where} name")
    _need(n, o, 20, f"{where} id, parent and offset")
    rid, parent = _II.unpack_from(buf, o)
    off = _XYZ.unpack_from(buf, o + 8)
    o += 20
    orient = (0.0, 0.0, 0.0, 1.0)
    if (major, minor) >= (4, 2):
        _need(n, o, 16, f"{where} orientation")
        orient = _XYZW.unpack_from(buf, o)
        o += 16
    k = _count(buf, n, o, 16, f"{where} marker count")
    o += 4
    offsets = list(_XYZ.iter_unpack(buf[o:o + 12 * k]))
    o += 12 * k
    labels = [x[0] for x in _I32.iter_unpack(buf[o:o + 4 * k])]
    o += 4 * k
    names = [""] * k
    if major >= 4:
        for i in range(k):
            names[i], o = _cstr(buf, n, o, f"{where} marker[{i}] name")
    markers = tuple(RigidBodyMarker(offsets[i], labels[i], names[i]) for i in range(k))
    return RigidBodyDescription(name, rid, parent, off, markers, orient), o


def _skip_strings(buf, n, o, k, where) -> int:
    for i in range(k):
        _, o = _cstr(buf, n, o, f"{where}[{i}]")
    return o


def _skip_description(kind, buf, n, o, version, where) -> tuple[str, int]:
    """Walk a force plate / device / camera / asset description by its layout."""
    if kind == DD_FORCEPLATE:
        _need(n, o, 4, f"{where} id")
        o += 4
        name, o = _cstr(buf, n, o, f"{where} serial")
        # width, length, origin(3), calibration 12x12, corners 4x3, plate type, channel data type
        _need(n, o, 4 * (2 + 3 + 144 + 12) + 8, f"{where} geometry")
        o += 4 * (2 + 3 + 144 + 12) + 8
        k = _count(buf, n, o, 1, f"{where} channel count")
        o = _skip_strings(buf, n, o + 4, k, f"{where} channel name")
        return name, o
    if kind == DD_DEVICE:
        _need(n, o, 4, f"{where} id")
        o += 4
        name, o = _cstr(buf, n, o, f"{where} name")
        _, o = _cstr(buf, n, o, f"{where} serial")
        _need(n, o, 8, f"{where} device and channel data type")
        o += 8
        k = _count(buf, n, o, 1, f"{where} channel count")
        o = _skip_strings(buf, n, o + 4, k, f"{where} channel name")
        return name, o
    if kind == DD_CAMERA:
        name, o = _cstr(buf, n, o, f"{where} name")
        _need(n, o, 28, f"{where} pose")
        return name, o + 28
    if kind == DD_ASSET:
        name, o = _cstr(buf, n, o, f"{where} name")
        _need(n, o, 8, f"{where} type and id")
        o += 8
        k = _count(buf, n, o, 20, f"{where} rigid body count")
        o += 4
        for i in range(k):
            _, o = _rb_description(buf, n, o, version, f"{where} rigid body[{i}]")
        k = _count(buf, n, o, 23, f"{where} marker count")
        o += 4
        for i in range(k):
            _, o = _cstr(buf, n, o, f"{where} marker[{i}] name")
            _need(n, o, 22, f"{where} marker[{i}]")   # id, xyz, size, params
            o += 22
        return name, o
    raise NatNetError(o - 4, f"{where} type", f"unknown description kind {kind}")


def parse_model_definitions(data, version=(3, 0)) -> ModelDefinitions:
    """Parse NAT_MODELDEF: rigid bodies, marker sets and skeletons kept; others skipped."""
    version = version_tuple(version)
    sized = version >= (4, 1)
    _, n = _header(data, NAT_MODELDEF)
    buf = memoryview(data).cast("B") if not isinstance(data, (bytes, bytearray)) else data
    c = _count(buf, n, 4, 4, "description count")
    o = 8
    rbs, sets, skels, others, order = [], [], [], [], []
    for i in range(c):
        where = f"description[{i}]"
        _need(n, o, 4, f"{where} type")
        kind = _I32.unpack_from(buf, o)[0]
        o += 4
        end = -1
        if sized:
            _need(n, o, 4, f"{where} size")
            size = _I32.unpack_from(buf, o)[0]
            if size < 0 or size > n - o - 4:
                raise NatNetError(o, f"{where} size", f"size {size} with {n - o - 4} bytes left")
            o += 4
            end = o + size
        start = o
        lim = n if end < 0 else end
        if kind == DD_MARKERSET:
            name, o = _cstr(buf, lim, o, f"{where} marker set name")
            k = _count(buf, lim, o, 1, f"{where} marker count")
            o += 4
            names = []
            for j in range(k):
                s, o = _cstr(buf, lim, o, f"{where} marker[{j}] name")
                names.append(s)
            sets.append(MarkerSetDescription(name, tuple(names)))
        elif kind == DD_RIGIDBODY:
            rb, o = _rb_description(buf, lim, o, version, f"{where} rigid body")
            rbs.append(rb)
        elif kind == DD_SKELETON:
            name, o = _cstr(buf, lim, o, f"{where} skeleton name")
            _need(lim, o, 4, f"{where} skeleton id")
            sid = _I32.unpack_from(buf, o)[0]
            k = _count(buf, lim, o + 4, 20, f"{where} skeleton rigid body count")
            o += 8
            bones = []
            for j in range(k):
                rb, o = _rb_description(buf, lim, o, version, f"{where} bone[{j}]")
                bones.append(rb)
            skels.append(SkeletonDescription(name, sid, tuple(bones)))
        elif sized and kind not in (DD_FORCEPLATE, DD_DEVICE, DD_CAMERA, DD_ASSET):
            # 4.1+: a kind we do not know can still be skipped by its size
            others.append(OtherDescription(kind, "", bytes(buf[start:end])))
            o = end
        else:
            name, o = _skip_description(kind, buf, lim, o, version, where)
            others.append(OtherDescription(kind, name, bytes(buf[start:o])))
        if end >= 0 and o != end:
            raise NatNetError(o, f"{where} size", f"description ends at {o}, its size says {end}")
        order.append(kind)
    if o != n:
        raise NatNetError(o, "model definitions", f"{n - o} bytes after the last description")
    return ModelDefinitions(tuple(rbs), tuple(sets), tuple(skels), tuple(others), tuple(order))


def _pack_rb_description(rb: RigidBodyDescription, version) -> bytes:
    major, minor = version
    out = [rb.name.encode() + b"\0", _II.pack(rb.id, rb.parent_id), _XYZ.pack(*rb.offset)]
    if (major, minor) >= (4, 2):
        out.append(_XYZW.pack(*rb.orientation))
    out.append(_I32.pack(len(rb.markers)))
    out.extend(_XYZ.pack(*m.offset) for m in rb.markers)
    out.extend(_I32.pack(m.active_label) for m in rb.markers)
    if major >= 4:
        out.extend(m.name.encode() + b"\0" for m in rb.markers)
    return b"".join(out)


def pack_model_definitions(defs: ModelDefinitions, version=(3, 0)) -> bytes:
    """NAT_MODELDEF. Descriptions go in ``defs.order`` if given, else marker sets,
    rigid bodies, skeletons, others."""
    version = version_tuple(version)
    sized = version >= (4, 1)
    queues = {DD_MARKERSET: list(defs.marker_sets), DD_RIGIDBODY: list(defs.rigid_bodies),
              DD_SKELETON: list(defs.skeletons)}
    others = list(defs.others)
    order = list(defs.order) or ([DD_MARKERSET] * len(defs.marker_sets) + [DD_RIGIDBODY] * len(defs.rigid_bodies)
                                 + [DD_SKELETON] * len(defs.skeletons) + [x.kind for x in others])
    parts = [_I32.pack(len(order))]
    for kind in order:
        if kind == DD_MARKERSET:
            m = queues[kind].pop(0)
            body = (m.name.encode() + b"\0" + _I32.pack(len(m.marker_names))
                    + b"".join(s.encode() + b"\0" for s in m.marker_names))
        elif kind == DD_RIGIDBODY:
            body = _pack_rb_description(queues[kind].pop(0), version)
        elif kind == DD_SKELETON:
            s = queues[kind].pop(0)
            body = (s.name.encode() + b"\0" + _II.pack(s.id, len(s.rigid_bodies))
                    + b"".join(_pack_rb_description(b, version) for b in s.rigid_bodies))
        else:
            body = others.pop(0).raw
        parts.append(_I32.pack(kind))
        if sized:
            parts.append(_I32.pack(len(body)))
        parts.append(body)
    return _with_header(NAT_MODELDEF, b"".join(parts))


# --- small messages ------------------------------------------------------------------


def _parse_connect(data, n, cls):
    raw = bytes(data[4:n])
    if n - 4 >= 264:
        name, a0, a1, a2, a3, v0, v1, v2, v3 = _CONNECT.unpack_from(data, 4)
        return cls(_fixed_str(name), (a0, a1, a2, a3), (v0, v1, v2, v3), raw)
    # shorter forms (some 4.x clients send a short string): keep the text
    return cls(_fixed_str(raw), (0, 0, 0, 0), (0, 0, 0, 0), raw)


def _pack_connect(mid: int, name: str, application_version, natnet_version) -> bytes:
    return _with_header(mid, _CONNECT.pack(_name256(name), *application_version, *natnet_version))


def pack_connect(name: str = "NatNetLib", application_version=(3, 0, 0, 0),
                 natnet_version=(3, 0, 0, 0)) -> bytes:
    return _pack_connect(NAT_CONNECT, name, application_version, natnet_version)


def pack_discovery(name: str = "NatNetLib", application_version=(3, 0, 0, 0),
                   natnet_version=(3, 0, 0, 0)) -> bytes:
    return _pack_connect(NAT_DISCOVERY, name, application_version, natnet_version)


def pack_keep_alive() -> bytes:
    return _with_header(NAT_KEEPALIVE, b"")


def pack_request_model_definitions() -> bytes:
    return _with_header(NAT_REQUEST_MODELDEF, b"")


def pack_request_frame() -> bytes:
    return _with_header(NAT_REQUEST_FRAMEOFDATA, b"")


def pack_disconnect() -> bytes:
    return _with_header(NAT_DISCONNECT, b"")


def pack_echo_request(client_stamp: int) -> bytes:
    return _with_header(NAT_ECHOREQUEST, _U64.pack(client_stamp))


def pack_echo_response(client_stamp: int, server_stamp: int) -> bytes:
    return _with_header(NAT_ECHORESPONSE, _QQ.pack(client_stamp, server_stamp))


def pack_request(command: str) -> bytes:
    return _with_header(NAT_REQUEST, command.encode() + b"\0")


def pack_response(payload: bytes | str | int) -> bytes:
    if isinstance(payload, int):
        payload = _I32.pack(payload)
    elif isinstance(payload, str):
        payload = payload.encode() + b"\0"
    return _with_header(NAT_RESPONSE, payload)


def pack_message_string(text: str) -> bytes:
    return _with_header(NAT_MESSAGESTRING, text.encode() + b"\0")


def pack_unrecognized_request(payload: bytes = b"") -> bytes:
    return _with_header(NAT_UNRECOGNIZED_REQUEST, payload)


def _empty(data, n, what, cls):
    if n != 4:
        raise NatNetError(4, what, f"expected an empty payload, got {n - 4} bytes")
    return cls()


def _text(data, n, what) -> str:
    raw = bytes(data[4:n])
    if raw and raw[-1:] != b"\0" and b"\0" not in raw:
        # NatNet strings are NUL-terminated; tolerate a missing NUL at the very end
        return raw.decode("utf-8", "replace")
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def parse(data, version=(3, 0)) -> Message:
    """Parse any NatNet datagram. ``version`` is the bitstream version, needed for
    frames and model definitions (from ServerInfo.bitstream)."""
    mid, n = _header(data)
    if mid == NAT_FRAMEOFDATA:
        return parse_frame(data, version)
    if mid == NAT_SERVERINFO:
        return parse_server_info(data)
    if mid == NAT_MODELDEF:
        return parse_model_definitions(data, version)
    if mid == NAT_CONNECT:
        return _parse_connect(data, n, Connect)
    if mid == NAT_DISCOVERY:
        return _parse_connect(data, n, Discovery)
    if mid == NAT_KEEPALIVE:
        return _empty(data, n, "keep-alive payload", KeepAlive)
    if mid == NAT_REQUEST_MODELDEF:
        return _empty(data, n, "model definition request payload", RequestModelDefinitions)
    if mid == NAT_REQUEST_FRAMEOFDATA:
        return _empty(data, n, "frame request payload", RequestFrame)
    if mid == NAT_DISCONNECT:
        return _empty(data, n, "disconnect payload", Disconnect)
    if mid == NAT_ECHOREQUEST:
        if n - 4 < 8:
            raise NatNetError(4, "echo request stamp", f"needs 8 bytes, {n - 4} left")
        return EchoRequest(_U64.unpack_from(data, 4)[0])
    if mid == NAT_ECHORESPONSE:
        if n - 4 != 16:
            raise NatNetError(4, "echo response stamps", f"needs 16 bytes, got {n - 4}")
        a, b = _QQ.unpack_from(data, 4)
        return EchoResponse(a, b)
    if mid == NAT_REQUEST:
        return Request(_text(data, n, "request"))
    if mid == NAT_RESPONSE:
        return Response(bytes(data[4:n]))
    if mid == NAT_MESSAGESTRING:
        return MessageString(_text(data, n, "message string"))
    if mid == NAT_UNRECOGNIZED_REQUEST:
        return UnrecognizedRequest(bytes(data[4:n]))
    raise NatNetError(0, "message id", f"unknown message id {mid}")


def pack(message, version=(3, 0)) -> bytes:
    """Pack any message value that :func:`parse` returns."""
    if isinstance(message, FrameOfData):
        return pack_frame(message, version)
    if isinstance(message, ServerInfo):
        return pack_server_info(message)
    if isinstance(message, ModelDefinitions):
        return pack_model_definitions(message, version)
    if isinstance(message, (Connect, Discovery)):
        mid = NAT_DISCOVERY if isinstance(message, Discovery) else NAT_CONNECT
        if message.raw:
            return _with_header(mid, message.raw)
        return _pack_connect(mid, message.name, message.application_version, message.natnet_version)
    simple = {KeepAlive: NAT_KEEPALIVE, RequestModelDefinitions: NAT_REQUEST_MODELDEF,
              RequestFrame: NAT_REQUEST_FRAMEOFDATA, Disconnect: NAT_DISCONNECT}
    if type(message) in simple:
        return _with_header(simple[type(message)], b"")
    if isinstance(message, EchoRequest):
        return pack_echo_request(message.client_stamp)
    if isinstance(message, EchoResponse):
        return pack_echo_response(message.client_stamp, message.server_stamp)
    if isinstance(message, Request):
        return pack_request(message.command)
    if isinstance(message, Response):
        return pack_response(message.payload)
    if isinstance(message, MessageString):
        return pack_message_string(message.text)
    if isinstance(message, UnrecognizedRequest):
        return pack_unrecognized_request(message.payload)
    raise TypeError(f"not a NatNet message: {type(message).__name__}")
