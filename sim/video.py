"""H.264 video for the mock Tello: encoder, Annex-B helpers, packetiser, frame stamps.

The Tello sends its camera as raw H.264 (Annex-B byte stream, no container)
in UDP datagrams of at most 1460 bytes to the client's port 11111. What the
client (djitellopy -> PyAV -> FFmpeg's raw h264 demuxer) needs from us:

- the stream must start on an IDR frame preceded by SPS and PPS, or the
  open (which probes a few dozen frames) fails;
- one access unit per frame, and an access-unit delimiter (AUD, NAL type 9)
  *after* each frame: the raw h264 parser only knows a frame is complete when
  the next access unit begins, so without the trailing AUD every frame would
  wait for the next one (one frame period, 33 ms at 30 fps, of latency).

Pure parts (``split_nals``, ``nal_type``, ``packetise``, ``embed_stamp``,
``read_stamp``, ``VideoDelay``) have no I/O and are unit-tested; ``H264Encoder`` wraps PyAV's
libx264 (ultrafast + zerolatency, no B-frames, no lookahead).

The real Tello's picture reaches the client late (camera, encoder, Wi-Fi,
decoder: docs/mock_tello.md); the mock's own path adds only ~10 ms on
loopback. ``VideoDelay`` holds rendered pictures back so that the frame sent
at a tick shows the scene of about ``latency`` (+ jitter) earlier: the
latency is in what a frame shows, while frames keep leaving at the video
rate in stream order (an H.264 stream cannot be reordered).
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

#: Access-unit delimiter: start code, NAL header (type 9), primary_pic_type=7 ("any").
AUD = b"\x00\x00\x00\x01\x09\xf0"

#: Largest video datagram the Tello sends.
MAX_DATAGRAM = 1460

NAL_SLICE = 1
NAL_IDR = 5
NAL_SEI = 6
NAL_SPS = 7
NAL_PPS = 8
NAL_AUD = 9


def split_nals(stream: bytes) -> list[bytes]:
    """Split an Annex-B byte stream into NAL units, each with its start code.

    Start codes are 00 00 01 or 00 00 00 01; bytes before the first start
    code (none in a well-formed stream) are returned as their own chunk so
    that nothing is lost.
    """
    data = bytes(stream)
    starts: list[int] = []
    i = 0
    n = len(data)
    while True:
        j = data.find(b"\x00\x00\x01", i)
        if j < 0:
            break
        s = j - 1 if j > 0 and data[j - 1] == 0 else j
        starts.append(s)
        i = j + 3
    if not starts:
        return [data] if data else []
    out = []
    if starts[0] > 0:
        out.append(data[: starts[0]])
    for k, s in enumerate(starts):
        e = starts[k + 1] if k + 1 < len(starts) else n
        out.append(data[s:e])
    return out


def nal_type(nal: bytes) -> int:
    """The nal_unit_type (0..31) of one NAL unit given with its start code."""
    if nal.startswith(b"\x00\x00\x00\x01"):
        k = 4
    elif nal.startswith(b"\x00\x00\x01"):
        k = 3
    else:
        raise ValueError("NAL unit does not begin with an Annex-B start code")
    if len(nal) <= k:
        raise ValueError("NAL unit has a start code but no header byte")
    return nal[k] & 0x1F


def packetise(access_unit: bytes, max_size: int = MAX_DATAGRAM) -> list[bytes]:
    """Cut one access unit into datagram payloads of at most ``max_size`` bytes.

    The receiver concatenates datagrams into one byte stream, so the cut
    points need not fall on NAL boundaries; every byte is kept, in order.
    """
    if max_size <= 0:
        raise ValueError(f"max_size must be positive, got {max_size}")
    data = bytes(access_unit)
    return [data[i : i + max_size] for i in range(0, len(data), max_size)]


# --- frame stamps (for latency measurement) --------------------------------

#: Stamp layout: 32 cells of 16x16 px in two rows of 16 in the top-left
#: corner (macroblock-aligned so that the encoder keeps them crisp); cells
#: 0..23 hold a 24-bit value, 24..31 an 8-bit check.
STAMP_CELL = 16
STAMP_BITS = 24
_STAMP_COLS = 16


def _stamp_bits(value: int) -> list[int]:
    v = int(value) & ((1 << STAMP_BITS) - 1)
    bits = [(v >> k) & 1 for k in range(STAMP_BITS)]
    check = (v ^ (v >> 8) ^ (v >> 16) ^ 0xA5) & 0xFF
    return bits + [(check >> k) & 1 for k in range(8)]


def embed_stamp(rgb: np.ndarray, value: int) -> None:
    """Write ``value`` (24 bits) into the top-left corner of ``rgb`` in place."""
    for k, bit in enumerate(_stamp_bits(value)):
        r, c = divmod(k, _STAMP_COLS)
        y, x = r * STAMP_CELL, c * STAMP_CELL
        rgb[y : y + STAMP_CELL, x : x + STAMP_CELL] = 255 if bit else 0


def read_stamp(rgb: np.ndarray) -> int | None:
    """The value written by ``embed_stamp``, or None when the check fails."""
    h = STAMP_CELL
    need_h, need_w = 2 * h, _STAMP_COLS * h
    if rgb.ndim != 3 or rgb.shape[0] < need_h or rgb.shape[1] < need_w:
        return None
    # sample each cell's centre (4x4), all channels
    bits = []
    for k in range(STAMP_BITS + 8):
        r, c = divmod(k, _STAMP_COLS)
        y, x = r * h + h // 2, c * h + h // 2
        bits.append(1 if rgb[y - 2 : y + 2, x - 2 : x + 2].mean() > 127 else 0)
    value = sum(b << k for k, b in enumerate(bits[:STAMP_BITS]))
    return value if _stamp_bits(value)[STAMP_BITS:] == bits[STAMP_BITS:] else None


# --- the link's latency --------------------------------------------------------


class VideoDelay:
    """Rendered pictures, held back by the video link's latency and jitter. Pure: times are passed in.

    ``push(t, picture)`` each picture with the time it was rendered (the camera's "glass"); ``take(now)``
    gives the picture a frame sent at ``now`` shows: the one rendered nearest to ``now - delay``, where
    ``delay = latency_s + uniform(0, jitter_s)`` is drawn per call (seeded), never one older than or the
    same as the picture taken before (a stream does not go back in time, so jitter skips or repeats no
    scene: it makes gaps). None while no picture is old enough yet, or nothing newer is due. Meant for
    pictures rendered at a steady rate: `clear()` when the rendering stops (the mock does on streamoff and
    on a video freeze), or the nearest picture after a long gap could be younger than the delay.
    """

    def __init__(self, latency_s: float = 0.0, jitter_s: float = 0.0, seed: int = 0):
        import random

        if not (latency_s >= 0 and jitter_s >= 0):
            raise ValueError(f"video latency {latency_s!r} and jitter {jitter_s!r} must be >= 0 seconds")
        self.latency_s, self.jitter_s = float(latency_s), float(jitter_s)
        self._rng = random.Random(seed)
        self._items: list[tuple[float, object]] = []
        self._last_t: float | None = None

    @property
    def active(self) -> bool:
        return self.latency_s > 0 or self.jitter_s > 0

    def clear(self) -> None:
        self._items.clear()
        self._last_t = None

    def push(self, t: float, picture) -> None:
        self._items.append((float(t), picture))

    def take(self, now: float):
        delay = self.latency_s + (self._rng.uniform(0.0, self.jitter_s) if self.jitter_s > 0 else 0.0)
        target = now - delay
        items = self._items
        # the newest at or before the target, or the one just after it if that is nearer
        k = max((i for i, (t, _) in enumerate(items) if t <= target + 1e-9), default=None)
        if k is None:
            return None  # nothing rendered that long ago yet: the first frame is still on its way
        if k + 1 < len(items) and items[k + 1][0] - target < target - items[k][0]:
            k += 1
        t, picture = items[k]
        if self._last_t is not None and t <= self._last_t:
            return None  # nothing newer due: a gap in the stream
        self._last_t = t
        del items[:k]  # keep the one taken (and everything newer); older pictures are never shown
        return picture


# --- encoder ------------------------------------------------------------------


class H264Encoder:
    """libx264 through PyAV: RGB frames in, one Annex-B access unit (plus AUD) out.

    ``gop`` is the key-frame interval in frames (SPS/PPS are repeated before
    every IDR); ``request_keyframe()`` makes the next frame an IDR.
    ``bitrate_mbps`` 0 means x264's default constant-quality mode.
    """

    def __init__(self, width: int, height: int, fps: int = 30, gop: int = 30,
                 bitrate_mbps: float = 0.0, threads: int = 1):
        import av  # imported here: the pure helpers above need no PyAV

        if width % 2 or height % 2:
            raise ValueError(f"H.264 4:2:0 needs an even frame size, got {width}x{height}")
        self.width, self.height, self.fps = int(width), int(height), int(fps)
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height = self.width, self.height
        ctx.pix_fmt = "yuv420p"
        ctx.time_base = Fraction(1, self.fps)
        ctx.framerate = Fraction(self.fps, 1)
        ctx.gop_size = int(gop)
        ctx.max_b_frames = 0
        if bitrate_mbps > 0:
            ctx.bit_rate = int(bitrate_mbps * 1_000_000)
        ctx.options = {
            "preset": "ultrafast",
            "tune": "zerolatency",
            "forced-idr": "1",
            "threads": str(int(threads)),
            "x264-params": "repeat-headers=1",
        }
        ctx.open()
        self._av = av
        self._ctx = ctx
        self._pts = 0
        self._want_key = True  # the very first frame is an IDR anyway
        self.frames = 0

    def request_keyframe(self) -> None:
        self._want_key = True

    def encode(self, rgb: np.ndarray) -> bytes:
        """Encode one RGB frame of the encoder's size; returns the access unit + AUD."""
        import cv2

        if rgb.shape[:2] != (self.height, self.width):
            raise ValueError(f"frame is {rgb.shape[1]}x{rgb.shape[0]}, encoder is {self.width}x{self.height}")
        yuv = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YUV_I420)
        frame = self._av.VideoFrame.from_ndarray(yuv, format="yuv420p")
        frame.pts = self._pts
        self._pts += 1
        if self._want_key:
            frame.pict_type = self._av.video.frame.PictureType.I
            self._want_key = False
        packets = self._ctx.encode(frame)
        data = b"".join(bytes(p) for p in packets)
        self.frames += 1
        return data + AUD

    def close(self) -> None:
        ctx, self._ctx = self._ctx, None
        if ctx is not None:
            try:
                ctx.encode(None)  # flush; zerolatency has nothing buffered
            except Exception:
                pass
            if hasattr(ctx, "close"):
                ctx.close()
