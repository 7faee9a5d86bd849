"""Flight logs: MCAP files, written as the flight goes, readable even when cut short.

A flight log holds everything needed to see afterwards what happened and
why: camera frames (JPEG, `foxglove.CompressedImage`), the policy's input
frames (`foxglove.RawImage`, lossless, so a replay sees exactly what the
policy saw), poses from mocap (`foxglove.PoseInFrame`), Tello state, the goal
vector, Q-values and chosen action, the rc sent, the supervisor's states with
their reasons (JSON channels with JSON Schemas), human-readable events
(`foxglove.Log`), and metadata records (config, model card, versions, whether
the flight was in the twin; at the end, a summary). Foxglove opens the file
as it is; `read_flight_log` reads it back here.

Written as it goes: a writer thread encodes and writes, and closes a chunk
at least every `flush_interval` seconds (0.5 by default), so a process killed
with SIGKILL leaves a file whose every complete chunk is readable: it lacks
at most its last `flush_interval`. `read_flight_log` tolerates the missing
footer and summary of such a file (it reads records in order until the first
one that is cut off).

The flight loop never waits for the disk: each call only queues the data;
JPEG encoding happens on the writer thread (OpenCV releases the GIL), and
camera frames are dropped (and counted) rather than queued without bound if
the disk falls behind.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

PROFILE = ""  # no ROS profile: foxglove protobuf + JSON channels
LIBRARY = "tello-npe flight log"

# topics
CAMERA = "/camera/image"
OBSERVATION = "/observation/image"
TELLO_STATE = "/tello/state"
POLICY = "/policy"
RC = "/rc"
SUPERVISOR = "/supervisor"
EVENTS = "/log"


def pose_topic(name: str) -> str:
    return f"/mocap/{name}"


# -- JSON schemas of our own channels ---------------------------------------------------------------

_NUM = {"type": "number"}
_NUMS = {"type": "array", "items": _NUM}
_JSON_SCHEMAS: dict[str, tuple[str, dict]] = {
    TELLO_STATE: ("tello_npe.TelloState", {
        "type": "object", "title": "Tello SDK 2.0 state packet (key:value pairs)",
        "properties": {"age_s": _NUM, "fields": {"type": "object", "additionalProperties": True}},
    }),
    POLICY: ("tello_npe.PolicyStep", {
        "type": "object", "title": "One policy decision: the pose and goal it saw, its goal input, Q-values per head, the policy's action and the one flown",
        "properties": {
            "frame_ns": {"type": "integer"}, "stack_ns": {"type": "array", "items": {"type": "integer"}},
            "distance": _NUM, "bearing": _NUM, "goal_features": _NUMS,
            "position": _NUMS, "yaw": _NUM, "goal": _NUMS,
            "q_forward": _NUMS, "q_lateral": _NUMS,
            "action": {"type": "array", "items": {"type": "integer"}},
            "flown": {"type": "array", "items": {"type": "integer"}}, "shielded": {"type": "boolean"},
            "velocity": _NUMS, "finite": {"type": "boolean"}, "inference_ms": _NUM,
        },
    }),
    RC: ("tello_npe.RcSent", {
        "type": "object", "title": "What was sent to the Tello",
        "properties": {"kind": {"type": "string"}, "rc": {"type": "array", "items": {"type": "integer"}},
                       "velocity": _NUMS, "latency_ms": _NUM, "clamped": {"type": "boolean"}},
    }),
    SUPERVISOR: ("tello_npe.SupervisorState", {
        "type": "object", "title": "The safety supervisor's state at a tick (logged when it changes)",
        "properties": {"state": {"type": "string"}, "reason": {"type": "string"}, "outcome": {"type": "string"},
                       "events": {"type": "array", "items": {"type": "string"}}, "time_s": _NUM},
    }),
}


def _descriptor_set(message_class) -> bytes:
    """A serialized FileDescriptorSet holding the message's file and everything it imports."""
    from google.protobuf import descriptor_pb2

    out = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        proto = out.file.add()
        fd.CopyToProto(proto)

    add(message_class.DESCRIPTOR.file)
    return out.SerializeToString()


def _foxglove(name: str):
    """A foxglove protobuf message class by its short name (CompressedImage, PoseInFrame, ...)."""
    import importlib

    module = importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2")
    return getattr(module, name)


def _stamp(msg_ts, t_ns: int) -> None:
    msg_ts.seconds, msg_ts.nanos = divmod(int(t_ns), 1_000_000_000)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else str(v)  # JSON has no NaN/inf: keep them visible as text
    return value


# -- writer -----------------------------------------------------------------------------------------


class FlightLogWriter:
    """Writes one flight's MCAP log on a background thread. Every method only queues; `close` finishes."""

    def __init__(self, path: str | Path, metadata: dict[str, Any] | None = None, flush_interval: float = 0.5,
                 camera_width: int | None = 480, jpeg_quality: int = 80, max_pending_frames: int = 30):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval = flush_interval
        self.camera_width = camera_width
        self.jpeg_quality = int(jpeg_quality)
        self.max_pending_frames = max_pending_frames
        self.dropped_frames = 0
        self.error: BaseException | None = None
        self._pending_frames = 0
        self._file = open(self.path, "wb")
        # LZ4: cheap on the JPEG bytes that make most of a log, still shrinks the JSON and raw frames
        self._mcap = Writer(self._file, chunk_size=4 * 1024 * 1024, compression=CompressionType.LZ4)
        self._mcap.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self._lock = threading.Lock()
        if metadata:
            self._write_metadata("flight", metadata)
        self._mcap.flush()
        self._thread = threading.Thread(target=self._run, name="flight-log", daemon=True)
        self._thread.start()

    # -- what the flight calls (any thread) ----------------------------------------------------------

    def camera(self, t_ns: int, rgb: np.ndarray) -> None:
        """A camera frame (RGB uint8 HxWx3); JPEG-encoded on the writer thread."""
        with self._lock:
            if self._pending_frames >= self.max_pending_frames:
                self.dropped_frames += 1
                return
            self._pending_frames += 1
        self._put(("camera", CAMERA, t_ns, rgb))

    def observation(self, t_ns: int, frame_chw: np.ndarray) -> None:
        """One preprocessed policy input frame (3, S, S) uint8, stamped with its capture time."""
        self._put(("raw", OBSERVATION, t_ns, frame_chw))

    def pose(self, t_ns: int, name: str, position, quaternion_xyzw) -> None:
        self._put(("pose", pose_topic(name), t_ns, (tuple(map(float, position)), tuple(map(float, quaternion_xyzw)))))

    def tello_state(self, t_ns: int, fields: dict, age_s: float | None = None) -> None:
        self.json(TELLO_STATE, t_ns, {"fields": dict(fields), "age_s": age_s})

    def policy(self, t_ns: int, record: dict) -> None:
        self.json(POLICY, t_ns, record)

    def rc(self, t_ns: int, record: dict) -> None:
        self.json(RC, t_ns, record)

    def supervisor(self, t_ns: int, record: dict) -> None:
        self.json(SUPERVISOR, t_ns, record)

    def event(self, t_ns: int, text: str, level: str = "INFO") -> None:
        """A line for Foxglove's log panel (level DEBUG, INFO, WARNING, ERROR, FATAL)."""
        self._put(("log", EVENTS, t_ns, (level, text)))

    def json(self, topic: str, t_ns: int, record: dict) -> None:
        self._put(("json", topic, t_ns, record))

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        self._put(("metadata", name, 0, data))

    def close(self, summary: dict[str, Any] | None = None, timeout: float = 10.0) -> None:
        """Write what is queued, the summary metadata record and the MCAP footer; idempotent."""
        if self._closed:
            return
        if summary is not None:
            self.metadata("summary", summary)
        self._put(("close", "", 0, None))
        self._thread.join(timeout)
        self._closed = True

    def __enter__(self) -> "FlightLogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- writer thread -------------------------------------------------------------------------------

    def _put(self, item) -> None:
        if not self._closed:
            self._queue.put(item)

    def _run(self) -> None:
        last_flush = time.monotonic()
        dirty = False
        while True:
            timeout = max(0.0, self.flush_interval - (time.monotonic() - last_flush)) if dirty else None
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is not None and item[0] == "close":
                break
            if item is not None:
                try:
                    self._write(item)
                    dirty = True
                except Exception as e:  # keep logging the rest; remember the first failure
                    self.error = self.error or e
                finally:
                    if item[0] == "camera":
                        with self._lock:
                            self._pending_frames -= 1
            if dirty and time.monotonic() - last_flush >= self.flush_interval:
                self._mcap.flush()
                last_flush, dirty = time.monotonic(), False
        try:
            self._mcap.finish()
        finally:
            self._file.close()

    def _channel(self, topic: str, kind: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        if kind == "json":
            name, schema = _JSON_SCHEMAS.get(topic, (f"tello_npe{topic.replace('/', '.')}", {"type": "object"}))
            sid = self._mcap.register_schema(name, "jsonschema", json.dumps(schema).encode())
            cid = self._mcap.register_channel(topic, "json", sid)
        else:
            cls = _foxglove({"camera": "CompressedImage", "raw": "RawImage", "pose": "PoseInFrame",
                             "log": "Log"}[kind])
            sid = self._mcap.register_schema(cls.DESCRIPTOR.full_name, "protobuf", _descriptor_set(cls))
            cid = self._mcap.register_channel(topic, "protobuf", sid)
        self._channels[topic] = cid
        return cid

    def _write_metadata(self, name: str, data: dict[str, Any]) -> None:
        text = {str(k): (v if isinstance(v, str) else json.dumps(_jsonable(v))) for k, v in data.items()}
        self._mcap.add_metadata(name, text)

    def _write(self, item) -> None:
        kind, topic, t_ns, payload = item
        if kind == "metadata":
            self._write_metadata(topic, payload)
            return
        t_ns = int(t_ns if t_ns is not None else time.time_ns())
        if kind == "json":
            data = json.dumps(_jsonable(payload), allow_nan=False).encode()
        elif kind == "camera":
            import cv2

            rgb = payload
            if self.camera_width and rgb.shape[1] > self.camera_width:
                h = int(round(rgb.shape[0] * self.camera_width / rgb.shape[1]))
                rgb = cv2.resize(rgb, (self.camera_width, h), interpolation=cv2.INTER_AREA)
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            msg = _foxglove("CompressedImage")(frame_id="camera", format="jpeg", data=jpeg.tobytes())
            _stamp(msg.timestamp, t_ns)
            data = msg.SerializeToString()
        elif kind == "raw":
            frame = np.ascontiguousarray(np.asarray(payload, dtype=np.uint8).transpose(1, 2, 0))
            h, w = frame.shape[:2]
            msg = _foxglove("RawImage")(frame_id="camera", width=w, height=h, encoding="rgb8", step=w * 3,
                                        data=frame.tobytes())
            _stamp(msg.timestamp, t_ns)
            data = msg.SerializeToString()
        elif kind == "pose":
            (px, py, pz), (qx, qy, qz, qw) = payload
            msg = _foxglove("PoseInFrame")(frame_id="world")
            _stamp(msg.timestamp, t_ns)
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = px, py, pz
            o = msg.pose.orientation
            o.x, o.y, o.z, o.w = qx, qy, qz, qw
            data = msg.SerializeToString()
        elif kind == "log":
            level, text = payload
            cls = _foxglove("Log")
            msg = cls(level=getattr(cls, level, cls.INFO), message=str(text), name="tello-npe fly")
            _stamp(msg.timestamp, t_ns)
            data = msg.SerializeToString()
        else:  # pragma: no cover - internal
            raise ValueError(f"unknown log item kind {kind!r}")
        cid = self._channel(topic, kind)
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = seq + 1
        self._mcap.add_message(cid, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)


# -- reader -----------------------------------------------------------------------------------------


@dataclass
class LoggedMessage:
    topic: str
    log_time: int  # ns
    data: Any  # dict (JSON channels) or a protobuf message
    sequence: int = 0


@dataclass(frozen=True)
class Damage:
    """A record of the log that could not be read and was skipped (a flipped bit, a torn write)."""

    offset: int
    """byte offset of the record in the file"""
    length: int
    """bytes skipped"""
    what: str
    """the record's kind and what was wrong with it"""


@dataclass
class FlightLogData:
    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: dict[str, list[LoggedMessage]] = field(default_factory=dict)
    complete: bool = False  # the footer was read: the writer closed the file
    error: str | None = None  # why reading stopped early (a cut-off file)
    damage: list = field(default_factory=list)  # Damage: records skipped because they could not be read

    @property
    def skipped_bytes(self) -> int:
        return sum(d.length for d in self.damage)

    def damage_note(self) -> str | None:
        """One line on what was skipped, or None when every record read."""
        if not self.damage:
            return None
        first = self.damage[0]
        return (f"{self.path}: {len(self.damage)} damaged record(s) skipped, {self.skipped_bytes:,} of "
                f"{self.path.stat().st_size:,} bytes (first at byte offset {first.offset:,}: {first.what}); "
                "the rest of the log was read")

    def topic(self, name: str) -> list[LoggedMessage]:
        return self.messages.get(name, [])

    def meta(self, record: str, key: str, default: Any = None) -> Any:
        """A metadata value, JSON-decoded where it is JSON."""
        value = self.metadata.get(record, {}).get(key)
        if value is None:
            return default
        try:
            return json.loads(value)
        except (json.JSONDecodeError, TypeError):
            return value

    @property
    def summary(self) -> dict | None:
        if "summary" not in self.metadata:
            return None
        return {k: self.meta("summary", k) for k in self.metadata["summary"]}


class FlightLogError(ValueError):
    """A file that is not a flight log at all (not MCAP, or cut before its first record)."""


MCAP_MAGIC = b"\x89MCAP0\r\n"


def _parse_record(opcode: int, content: bytes) -> list:
    """The records one MCAP record holds (a chunk holds many), parsed by mcap's own record readers."""
    import io

    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import breakup_chunk

    stream = ReadDataStream(io.BytesIO(content))
    if opcode == Opcode.CHUNK:
        return breakup_chunk(Chunk.read(stream), validate_crc=True)
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(content))]
    readers = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata, Opcode.FOOTER: Footer,
               Opcode.HEADER: Header}
    reader = readers.get(opcode)
    return [reader.read(stream)] if reader is not None else []  # indexes and statistics: not needed here


def _next_chunk(data: bytes, start: int) -> int | None:
    """Where the next record that reads as a chunk begins after `start` (after a record whose length field
    itself was damaged), or None."""
    from mcap.opcode import Opcode

    i = data.find(bytes([Opcode.CHUNK]), start)
    while i != -1:
        if i + 9 <= len(data):
            length = int.from_bytes(data[i + 1:i + 9], "little")
            if i + 9 + length <= len(data):
                try:
                    _parse_record(Opcode.CHUNK, data[i + 9:i + 9 + length])
                    return i
                except Exception:
                    pass
        i = data.find(bytes([Opcode.CHUNK]), i + 1)
    return None


def iter_flight_log(path: str | Path, decode: bool = True) -> Iterator[tuple[str, Any]]:
    """Records in file order as ("metadata", (name, dict)), ("message", LoggedMessage), or finally
    ("end", (complete, error, damage)). A cut-off tail ends the reading quietly (`error` says so); a damaged
    record in the middle (a chunk whose CRC fails, a length field that points nowhere) is skipped and listed
    in `damage`, and reading goes on with the next record that reads."""
    from mcap.records import Channel, Footer, Message, Metadata, Schema

    path = Path(path)
    if path.is_dir():
        raise FlightLogError(f"{path}: a directory, not a flight log")
    data = path.read_bytes()
    if not data.startswith(MCAP_MAGIC):
        raise FlightLogError(f"{path}: not a readable MCAP file (it does not begin with the MCAP magic bytes)")
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, Any] = {}
    complete, error, damage = False, None, []
    pos, first = len(MCAP_MAGIC), True
    while pos < len(data) and not complete:
        if pos + 9 > len(data):
            error = "file ends inside a record"
            break
        opcode, length = data[pos], int.from_bytes(data[pos + 1:pos + 9], "little")
        end = pos + 9 + length
        if end > len(data):
            resume = _next_chunk(data, pos + 1)
            if resume is None:  # the last record was cut short (the flight was killed, the disk filled)
                error = "file ends inside a record"
                break
            damage.append(Damage(pos, resume - pos, f"record 0x{opcode:02x}: its length points past the end"))
            pos = resume
            continue
        try:
            records = _parse_record(opcode, data[pos + 9:end])
        except Exception as e:
            if first:
                raise FlightLogError(f"{path}: not a readable MCAP file ({type(e).__name__}: {e})") from None
            damage.append(Damage(pos, end - pos, f"record 0x{opcode:02x}: {type(e).__name__}: {e}"))
            pos = end
            continue
        first = False
        pos = end
        for record in records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Metadata):
                yield "metadata", (record.name, dict(record.metadata))
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    continue
                value: Any = record.data
                if decode:
                    value = _decode(channel, schemas.get(channel.schema_id), record.data, decoders)
                yield "message", LoggedMessage(channel.topic, record.log_time, value, record.sequence)
            elif isinstance(record, Footer):
                complete = True
    if not complete and error is None:
        error = "file ends without a footer"
    yield "end", (complete, error, damage)


def _decode(channel, schema, data: bytes, cache: dict) -> Any:
    if channel.message_encoding == "json":
        return json.loads(data)
    if channel.message_encoding == "protobuf" and schema is not None:
        cls = cache.get(schema.id)
        if cls is None:
            short = schema.name.rsplit(".", 1)[-1]
            try:
                cls = _foxglove(short)
            except (ImportError, AttributeError):
                cls = False
            cache[schema.id] = cls
        if cls:
            msg = cls()
            msg.ParseFromString(data)
            return msg
    return data


def read_flight_log(path: str | Path, topics: set[str] | None = None) -> FlightLogData:
    """Read a flight log, complete or cut short (SIGKILL, power loss): whatever was flushed is returned.

    `topics` limits the messages kept (metadata is always read).
    """
    out = FlightLogData(Path(path))
    for kind, value in iter_flight_log(path):
        if kind == "metadata":
            name, data = value
            out.metadata.setdefault(name, {}).update(data)
        elif kind == "message":
            if topics is None or value.topic in topics:
                out.messages.setdefault(value.topic, []).append(value)
        else:
            out.complete, out.error, out.damage = value
    return out


def decode_jpeg(msg) -> np.ndarray:
    """A foxglove.CompressedImage (JPEG) back to RGB uint8."""
    import cv2

    bgr = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("camera frame is not a decodable JPEG")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_raw(msg) -> np.ndarray:
    """A foxglove.RawImage (rgb8) back to the policy's (3, H, W) uint8 frame."""
    if msg.encoding != "rgb8":
        raise ValueError(f"observation frame encoding {msg.encoding!r}, expected 'rgb8'")
    frame = np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.step // 3, 3)[:, : msg.width]
    return np.ascontiguousarray(frame.transpose(2, 0, 1))


def stamp_ns(msg) -> int:
    """The timestamp field of a foxglove protobuf message, in ns."""
    return int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)


__all__ = ["CAMERA", "EVENTS", "OBSERVATION", "POLICY", "RC", "SUPERVISOR", "TELLO_STATE", "FlightLogData",
           "FlightLogError", "FlightLogWriter", "LoggedMessage", "decode_jpeg", "decode_raw", "iter_flight_log",
           "pose_topic", "read_flight_log", "stamp_ns"]
