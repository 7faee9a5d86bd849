"""The pose on Zenoh: key expressions and the payload, shared by both sides.

Key expressions
    ``mocap/rigid_bodies/<name>/pose``   one pose per rigid body per frame
    ``mocap/status``                     bridge health, about once a second (JSON)

Pose payload, version 1: 48 bytes, little-endian ::

    offset size  field
    0      1     u8   version (1)
    1      1     u8   flags: bit 0 tracking valid, bit 1 converted from Motive y-up,
                            bit 2 capture time estimated by echo clock sync
    2      2     u16  reserved, 0
    4      4     i32  Motive rigid-body id
    8      4     u32  Motive frame number
    12     8     i64  capture time, ns since the Unix epoch (bridge host clock):
                      the camera mid-exposure, estimated (see docs/mocap.md)
    20     12    3 x f32 position x, y, z in the world frame (m, z up)
    32     16    4 x f32 orientation quaternion qx, qy, qz, qw (world frame)

A body whose tracking is lost is still published, with the tracking-valid
flag clear (Motive then repeats its last pose); a consumer must check
:attr:`Pose.tracking_valid`. Decoding is strict: wrong size, unknown version
or reserved bits set raise :class:`WireError`.

Attachment (the Zenoh sample's attachment, poses and status alike) ::

    0   4   b"TNP1"
    4   8   stream id: random, one per bridge run (which source a pose came from)
    12  16  optional: HMAC-SHA256(key, b"TNP1" + stream id + key expression + b"\\0" + payload)[:16]

The 12-byte form names the source only; the 28-byte form also proves that the
sender holds the key (``mocap.credentials``; the local profile signs). A
consumer that has the key refuses anything without a valid tag.
"""

from __future__ import annotations

import hmac
import json
import math
import struct
from typing import NamedTuple

VERSION = 1
FLAG_TRACKING_VALID = 0x01
FLAG_FROM_YUP = 0x02
FLAG_CLOCK_SYNCED = 0x04
_KNOWN_FLAGS = FLAG_TRACKING_VALID | FLAG_FROM_YUP | FLAG_CLOCK_SYNCED

PREFIX = "mocap"
RIGID_BODIES = f"{PREFIX}/rigid_bodies"
ALL_POSES = f"{RIGID_BODIES}/*/pose"
STATUS_KEY = f"{PREFIX}/status"
STATUS_VERSION = 1

_POSE = struct.Struct("<BBHiIq3f4f")
POSE_SIZE = _POSE.size
assert POSE_SIZE == 48

_BAD_CHARS = set("/*$?#\0 \t\r\n")


class WireError(ValueError):
    pass


class Pose(NamedTuple):
    name: str
    id: int
    frame_number: int
    capture_time_ns: int
    position: tuple          # (x, y, z) world, m
    orientation: tuple       # (qx, qy, qz, qw) world
    flags: int = FLAG_TRACKING_VALID

    @property
    def tracking_valid(self) -> bool:
        return bool(self.flags & FLAG_TRACKING_VALID)


def key_chunk(name: str) -> str:
    """A Motive name as one key-expression chunk: characters Zenoh reserves
    (``/ * $ ? #``) and whitespace become ``_``."""
    if not name:
        raise WireError("empty rigid body name")
    return "".join("_" if c in _BAD_CHARS else c for c in name)


def pose_key(name: str) -> str:
    return f"{RIGID_BODIES}/{key_chunk(name)}/pose"


def name_from_key(key: str) -> str:
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != PREFIX or parts[1] != "rigid_bodies" or parts[3] != "pose":
        raise WireError(f"not a pose key: {key!r}")
    return parts[2]


def _check_finite(position, orientation) -> None:
    """A NaN or infinite coordinate is no pose: refused on both sides of the wire."""
    if not all(math.isfinite(v) for v in (*position, *orientation)):
        raise WireError(f"non-finite pose: position {list(position)}, orientation {list(orientation)}")


def encode_pose(pose: Pose) -> bytes:
    if pose.flags & ~_KNOWN_FLAGS:
        raise WireError(f"unknown flags 0x{pose.flags:02x}")
    _check_finite(pose.position, pose.orientation)
    return _POSE.pack(VERSION, pose.flags, 0, pose.id, pose.frame_number & 0xFFFFFFFF,
                      pose.capture_time_ns, *pose.position, *pose.orientation)


def decode_pose(payload: bytes, name: str = "") -> Pose:
    if len(payload) != POSE_SIZE:
        raise WireError(f"pose payload is {POSE_SIZE} bytes, got {len(payload)}")
    v, flags, reserved, rid, frame, t, x, y, z, qx, qy, qz, qw = _POSE.unpack(payload)
    if v != VERSION:
        raise WireError(f"pose payload version {v}, this reader knows {VERSION}")
    if reserved or flags & ~_KNOWN_FLAGS:
        raise WireError(f"reserved bits set (flags 0x{flags:02x}, reserved {reserved})")
    _check_finite((x, y, z), (qx, qy, qz, qw))
    return Pose(name, rid, frame, t, (x, y, z), (qx, qy, qz, qw), flags)


def encode_status(status: dict) -> bytes:
    return json.dumps({"version": STATUS_VERSION, **status}, separators=(",", ":")).encode()


def decode_status(payload: bytes) -> dict:
    try:
        d = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise WireError(f"status is not JSON: {exc}") from None
    if not isinstance(d, dict) or d.get("version") != STATUS_VERSION:
        raise WireError(f"status version {d.get('version') if isinstance(d, dict) else None}, "
                        f"this reader knows {STATUS_VERSION}")
    return d


# --- attachment: source id and authentication tag ------------------------------------------

ATTACHMENT_MAGIC = b"TNP1"
STREAM_ID_SIZE = 8
TAG_SIZE = 16
_UNSIGNED_SIZE = len(ATTACHMENT_MAGIC) + STREAM_ID_SIZE
_SIGNED_SIZE = _UNSIGNED_SIZE + TAG_SIZE


def _tag(key: bytes, head: bytes, key_expr: str, payload: bytes) -> bytes:
    return hmac.digest(key, head + str(key_expr).encode() + b"\0" + payload, "sha256")[:TAG_SIZE]


def attachment(stream_id: bytes, key_expr: str, payload: bytes, key: bytes | None = None) -> bytes:
    """The attachment for one put: the stream id, and a tag over key and payload when ``key`` is given."""
    if len(stream_id) != STREAM_ID_SIZE:
        raise WireError(f"stream id is {STREAM_ID_SIZE} bytes, got {len(stream_id)}")
    head = ATTACHMENT_MAGIC + stream_id
    return head if key is None else head + _tag(key, head, key_expr, payload)


def stream_id(att: bytes | None) -> bytes | None:
    """The stream id an attachment names (not checked), or None."""
    if att is None or len(att) not in (_UNSIGNED_SIZE, _SIGNED_SIZE) or not att.startswith(ATTACHMENT_MAGIC):
        return None
    return bytes(att[len(ATTACHMENT_MAGIC):_UNSIGNED_SIZE])


def verify(key: bytes, key_expr: str, payload: bytes, att: bytes | None) -> bytes:
    """The stream id of a correctly signed sample; :class:`WireError` for a missing or wrong tag."""
    if att is None:
        raise WireError("no attachment: unsigned")
    if len(att) != _SIGNED_SIZE or not att.startswith(ATTACHMENT_MAGIC):
        raise WireError(f"attachment of {len(att)} bytes is not a signed one")
    head = bytes(att[:_UNSIGNED_SIZE])
    if not hmac.compare_digest(bytes(att[_UNSIGNED_SIZE:]), _tag(key, head, key_expr, payload)):
        raise WireError("bad signature")
    return head[len(ATTACHMENT_MAGIC):]
