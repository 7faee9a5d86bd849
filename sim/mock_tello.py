"""A mock Tello EDU: the Tello SDK 2.0 over real UDP, driven by the PyBullet twin.

The unmodified djitellopy client flies it. What it does, and where it
follows the drone or djitellopy's quirks (REFERENCE.md §3):

- Listens on ``host:port`` (default 127.0.0.2:9889, never djitellopy's own
  8889, which djitellopy binds on all interfaces) and answers from that
  address: djitellopy accepts replies only from the exact host IP it was
  given. Point djitellopy at it with ``Tello(host="127.0.0.2")`` and then
  ``tello.address = ("127.0.0.2", 9889)`` (djitellopy always sends to port 8889).
- Ignores everything before ``command``. State (every SDK key, ~10 Hz) and
  video go to the IP that sent ``command``, ports 8890 and 11111 or those set
  by ``port``.
- ``rc a b c d`` sets the twin's velocity targets and is never answered
  (a reply would be eaten by djitellopy's next command: its replies are
  matched first-in first-out). ``emergency`` is not answered either, for the
  same reason (djitellopy sends it without waiting); ``answer_emergency``
  turns the reply on.
- Control commands answer when done, as the drone does: ``takeoff`` once the
  twin hovers, ``land`` once it stands, moves once they arrive.
- The drone's own behaviours: it lands after 15 s without a command, refuses
  takeoff below ``min_takeoff_battery`` percent, and ``emergency`` stops the
  motors (the twin's drone falls).
- Video: the twin's forward camera rendered at ``render_size`` (default
  320x240, what the twin sustains at 30 fps on this machine class), scaled up
  with OpenCV to ``video_size`` (default 960x720) and encoded as H.264; only
  between ``streamon`` and ``streamoff``. A new stream starts with an IDR and
  SPS/PPS; an IDR repeats every ``gop`` frames. When the receiver's port
  starts answering (on loopback a closed port makes sends fail with
  ECONNREFUSED, so the mock sees when djitellopy's reader opens it) the mock
  sends an IDR and then ``burst_frames`` copies of it unpaced, so that the
  reader's ~50-frame probe finishes in a fraction of a second instead of ~2 s.
  ``video_latency_s`` / ``video_jitter_s`` hold the pictures back
  (``sim.video.VideoDelay``): a frame shows the scene of that long ago, as
  the real drone's late video does; 0 in ``MockConfig``, the real Tello's
  reported figure in the rig (``RIG_VIDEO_LATENCY_S``).

Threads: one receives commands, one steps the twin in real time (wall-clock
paced at ``control_hz``; it also runs moves, the auto-land timer, delayed
replies and the state stream), one renders and streams video. Every use of
the twin holds ``lock`` (pass the same lock to anything else that reads the
twin, e.g. the simulated Motive). ``close()`` joins all three and closes the
sockets.

The pure parts (``parse_command``, ``validate``, ``telemetry``,
``format_state``, ``read_reply``) take values and return values.
"""

from __future__ import annotations

import errno
import heapq
import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from sim.faults import TelloFaultInjector, TelloFaults
from sim.video import H264Encoder, VideoDelay, packetise

log = logging.getLogger("sim.mock_tello")

DEFAULT_HOST = "127.0.0.2"
DEFAULT_PORT = 9889
STATE_PORT = 8890
VIDEO_PORT = 11111

MOVE_WORDS = ("up", "down", "left", "right", "forward", "back")
READ_COMMANDS = ("battery?", "speed?", "time?", "height?", "temp?", "attitude?", "baro?", "tof?",
                 "wifi?", "sdk?", "sn?", "acceleration?")
ACCEPTED_SETTINGS = ("port", "setfps", "setresolution", "setbitrate", "wifi", "ap", "keepalive",
                     "motoron", "motoroff", "mon", "moff", "mdirection", "downvision")
UNSUPPORTED = ("flip", "curve", "jump", "throwfly", "reboot", "EXT")

# The video link's latency in the simulated rig (`tello-npe twin`, `fly --sim`); docs/mock_tello.md says where
# the figure comes from. MockConfig itself defaults to none, so that the mock's own transport stays measurable
# (`tello-npe bench tello`) and a test that sets nothing gets nothing.
REAL_TELLO_VIDEO_LATENCY_S = 0.17
"""s, camera to decoded frame, reported for the real Tello (a clock filmed through it; an estimate, not ours)."""
MOCK_PATH_LATENCY_S = 0.01
"""s, what the mock's own render, encode, UDP and decode path already adds on loopback (measured here)."""
RIG_VIDEO_LATENCY_S = round(REAL_TELLO_VIDEO_LATENCY_S - MOCK_PATH_LATENCY_S, 3)
"""s, the delay the rig adds so that a frame arrives about as late as the real Tello's. On by default: the lab
bench flights still succeed with it (5/5; docs/mock_tello.md)."""
RIG_VIDEO_JITTER_S = 0.0
"""s, extra uniform delay per frame in the rig: no published figure to take one from, so none by default."""

FPS_SETTINGS = {"low": 5, "middle": 15, "high": 30}
RESOLUTION_SETTINGS = {"low": (640, 480), "high": (960, 720)}

ERR_NOT_FLYING = "error not flying"
ERR_RANGE = "error out of range"
ERR_PARAM = "error invalid parameter"
ERR_BATTERY = "error battery low"


# ================================================================= pure parts


@dataclass(frozen=True)
class Command:
    text: str  # as received, stripped
    word: str  # first word, e.g. "forward" or "battery?"
    args: tuple[str, ...]


def parse_command(data: bytes | str) -> Command | None:
    """Split one datagram into a command; None for an empty or undecodable one."""
    if isinstance(data, bytes):
        try:
            data = data.decode("utf-8")
        except UnicodeDecodeError:
            return None
    text = data.strip()
    if not text:
        return None
    parts = text.split()
    return Command(text=text, word=parts[0], args=tuple(parts[1:]))


def _ints(args: tuple[str, ...], n: int) -> list[int] | None:
    if len(args) != n:
        return None
    try:
        return [int(a) for a in args]
    except ValueError:
        return None


def parse_rc(cmd: Command) -> tuple[int, int, int, int] | None:
    """The four rc values if the command is a valid ``rc a b c d`` (each -100..100), else None."""
    v = _ints(cmd.args, 4)
    if v is None or any(x < -100 or x > 100 for x in v):
        return None
    return v[0], v[1], v[2], v[3]


def validate(cmd: Command, flying: bool) -> str | None:
    """The SDK's range checks for moves and settings: an ``error ...`` reply or None if acceptable."""
    w, a = cmd.word, cmd.args
    if w in MOVE_WORDS:
        v = _ints(a, 1)
        if v is None:
            return ERR_PARAM
        if not 20 <= v[0] <= 500:
            return ERR_RANGE
        return None if flying else ERR_NOT_FLYING
    if w in ("cw", "ccw"):
        v = _ints(a, 1)
        if v is None:
            return ERR_PARAM
        if not 1 <= v[0] <= 360:
            return ERR_RANGE
        return None if flying else ERR_NOT_FLYING
    if w == "go":
        if len(a) == 5:
            return "error mission pads not simulated"
        v = _ints(a, 4)
        if v is None:
            return ERR_PARAM
        x, y, z, s = v
        if any(not -500 <= c <= 500 for c in (x, y, z)) or not 10 <= s <= 100:
            return ERR_RANGE
        if all(-20 <= c <= 20 for c in (x, y, z)):
            return ERR_RANGE
        return None if flying else ERR_NOT_FLYING
    if w == "speed":
        v = _ints(a, 1)
        if v is None:
            return ERR_PARAM
        return None if 10 <= v[0] <= 100 else ERR_RANGE
    if w == "port":
        v = _ints(a, 2)
        if v is None:
            return ERR_PARAM
        return None if all(1025 <= p <= 65535 for p in v) else ERR_RANGE
    if w == "setfps":
        return None if len(a) == 1 and a[0] in FPS_SETTINGS else ERR_PARAM
    if w == "setresolution":
        return None if len(a) == 1 and a[0] in RESOLUTION_SETTINGS else ERR_PARAM
    if w == "setbitrate":
        v = _ints(a, 1)
        if v is None:
            return ERR_PARAM
        return None if 0 <= v[0] <= 5 else ERR_RANGE
    if w in ("wifi", "ap"):
        return None if len(a) == 2 else ERR_PARAM
    if w == "mdirection":
        v = _ints(a, 1)
        return None if v is not None and v[0] in (0, 1, 2) else ERR_PARAM
    if w == "downvision":
        v = _ints(a, 1)
        return None if v is not None and v[0] in (0, 1) else ERR_PARAM
    return None


@dataclass(frozen=True)
class Telemetry:
    """The values a Tello reports, in its units (see ``telemetry``)."""

    pitch: int = 0  # deg
    roll: int = 0  # deg
    yaw: int = 0  # deg, clockwise positive, relative to the heading at power-on
    vgx: int = 0  # dm/s, along the power-on heading
    vgy: int = 0  # dm/s, to its right
    vgz: int = 0  # dm/s, down
    templ: int = 60  # deg C
    temph: int = 62
    tof: int = 10  # cm, to the floor (10 when standing)
    h: int = 0  # cm above the take-off point
    bat: int = 100  # percent
    baro: float = 0.0  # m (absolute, arbitrary datum)
    time: int = 0  # s with motors on
    agx: float = 0.0  # milli-g, body frame x forward, y right, z down
    agy: float = 0.0
    agz: float = -1000.0
    mission_pads: bool = False


def telemetry(state: Any, yaw0: float, ground_z: float = 0.0, battery_offset: float = 0.0,
              baro_datum: float = 100.0, mission_pads: bool = False) -> Telemetry:
    """Convert a twin ``DroneState`` to the Tello's state values.

    Frames: the twin's world is z-up, yaw counter-clockwise; the Tello's
    velocities are in the power-on frame (x along the power-on heading
    ``yaw0``, y to its right, z down) and its accelerations in the body frame
    (x forward, y right, z down) as milli-g of specific force, so hovering or
    standing reads agz ≈ -1000 and free fall ≈ 0.
    """
    c0, s0 = math.cos(yaw0), math.sin(yaw0)
    vx, vy, vz = (float(v) for v in state.velocity_world)
    fwd0 = c0 * vx + s0 * vy
    left0 = -s0 * vx + c0 * vy
    ax, ay, az = (float(a) for a in state.acceleration_world)
    az += 9.81  # specific force = acceleration - gravity (gravity is -9.81 z)
    c, s = math.cos(state.yaw), math.sin(state.yaw)
    fb = c * ax + s * ay
    lb = -s * ax + c * ay
    mg = 1000.0 / 9.81
    dyaw = math.atan2(math.sin(state.yaw - yaw0), math.cos(state.yaw - yaw0))
    yaw_deg = int(round(-math.degrees(dyaw)))
    if yaw_deg == -180:
        yaw_deg = 180
    z = float(state.position[2])
    temp = 60 + min(30, int(state.flight_time / 20.0))
    return Telemetry(
        pitch=int(round(math.degrees(state.pitch))), roll=int(round(math.degrees(state.roll))), yaw=yaw_deg,
        vgx=int(round(fwd0 * 10)), vgy=int(round(-left0 * 10)), vgz=int(round(-vz * 10)),
        templ=temp, temph=temp + 2, tof=max(10, int(round((z - ground_z) * 100))),
        h=int(round((z - ground_z) * 100)), bat=int(max(0.0, min(100.0, state.battery - battery_offset))),
        baro=baro_datum + z, time=int(state.flight_time),
        agx=fb * mg, agy=-lb * mg, agz=-az * mg, mission_pads=mission_pads)


def format_state(t: Telemetry) -> str:
    """The state datagram's text, keys in the SDK 2.0 order, ending in CR LF."""
    if t.mission_pads:
        mid, mx, my, mz = -1, -100, -100, -100
    else:
        mid, mx, my, mz = -2, -200, -200, -200
    return (f"mid:{mid};x:{mx};y:{my};z:{mz};mpry:0,0,0;pitch:{t.pitch};roll:{t.roll};yaw:{t.yaw};"
            f"vgx:{t.vgx};vgy:{t.vgy};vgz:{t.vgz};templ:{t.templ};temph:{t.temph};tof:{t.tof};h:{t.h};"
            f"bat:{t.bat};baro:{t.baro:.2f};time:{t.time};agx:{t.agx:.2f};agy:{t.agy:.2f};agz:{t.agz:.2f};\r\n")


def read_reply(word: str, t: Telemetry, speed_cm_s: float, serial: str, snr: int = 90) -> str:
    """The answer to a read command, in the drone's formats (units included, as the drone sends them)."""
    if word == "battery?":
        return str(t.bat)
    if word == "speed?":
        return f"{float(speed_cm_s):.1f}"
    if word == "time?":
        return f"{t.time}s"
    if word == "height?":
        return f"{int(round(t.h / 10))}dm"
    if word == "temp?":
        return f"{t.templ}~{t.temph}C"
    if word == "attitude?":
        return f"pitch:{t.pitch};roll:{t.roll};yaw:{t.yaw};"
    if word == "baro?":
        return f"{t.baro:.6f}"
    if word == "tof?":
        return f"{t.tof * 10}mm"
    if word == "acceleration?":
        return f"agx:{t.agx:.2f};agy:{t.agy:.2f};agz:{t.agz:.2f};"
    if word == "wifi?":
        return str(snr)
    if word == "sdk?":
        return "20"
    if word == "sn?":
        return serial
    raise ValueError(f"not a read command: {word!r}")


def serial_for(host: str, port: int) -> str:
    """A 14-character serial number unique to a mock's address (a Tello's is 14 characters too)."""
    last = int(host.rsplit(".", 1)[-1]) if host.rsplit(".", 1)[-1].isdigit() else 0
    return f"0TQMOCK{last:03d}{port % 10000:04d}"


# ================================================================= the server


@dataclass(frozen=True)
class MockConfig:
    """How the mock Tello behaves; defaults are the Tello's."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    video_size: tuple[int, int] = (960, 720)  # (width, height) sent
    fps: int = 30
    render_size: tuple[int, int] = (320, 240)  # (width, height) the twin renders, scaled up to video_size
    gop: int = 30  # frames between IDRs
    bitrate_mbps: float = 0.0  # 0 = x264 constant quality
    encoder_threads: int = 1
    burst_frames: int = 40  # unpaced copies of an IDR sent when a receiver appears (0 = off)
    state_hz: float = 10.0
    control_hz: float = 100.0  # twin stepping rate (wall clock)
    auto_land_s: float = 15.0  # lands after this long without a command (0 = never)
    min_takeoff_battery: float = 10.0  # percent: takeoff below this answers `error battery low`
    default_speed_cm_s: float = 100.0  # `speed?` before any `speed x`; also the move speed
    yaw_rate_deg_s: float = 90.0  # cw/ccw rotation speed
    answer_emergency: bool = False
    serial: str | None = None
    frame_hook: Callable[[np.ndarray, int], None] | None = None  # called on each upscaled RGB frame (bench stamps)
    video_latency_s: float = 0.0  # s: a frame shows the scene this long before it is sent (sim.video.VideoDelay)
    video_jitter_s: float = 0.0  # s: plus uniform 0..jitter, drawn per frame (seeded by video_seed)
    video_seed: int = 0


@dataclass
class MockStats:
    commands: int = 0
    commands_dropped: int = 0
    commands_ignored: int = 0  # before `command`, or during link loss
    replies: int = 0
    replies_lost: int = 0  # due during link loss
    rc: int = 0
    state_sent: int = 0
    state_dropped: int = 0
    video_frames: int = 0
    video_datagrams: int = 0
    video_datagrams_dropped: int = 0
    video_bytes: int = 0
    video_bursts: int = 0
    video_frozen_frames: int = 0
    auto_lands: int = 0
    render_s: float = 0.0
    encode_s: float = 0.0
    events: list[tuple[float, str]] = field(default_factory=list)


@dataclass
class _Action:
    """A control command in progress; answered when ``done``."""

    kind: str  # "takeoff", "land", "move", "rotate"
    addr: tuple[str, int]
    started: float
    deadline: float
    target: np.ndarray | None = None  # world position for moves
    yaw_target: float = 0.0
    speed: float = 1.0  # m/s for moves


class MockTello:
    """A Tello EDU on ``config.host:config.port`` flying ``twin``.

    ``start()`` binds and starts the threads (or use it as a context manager);
    ``close()`` stops and joins them and closes the sockets.
    """

    def __init__(self, twin: Any, config: MockConfig | None = None, faults: TelloFaults | None = None,
                 lock: threading.RLock | None = None, clock: Callable[[], float] = time.monotonic):
        self.twin = twin
        self.config = config or MockConfig()
        self.faults = TelloFaultInjector(faults)
        self.lock = lock or threading.RLock()
        self.clock = clock
        self.stats = MockStats()
        self.serial = self.config.serial or serial_for(self.config.host, self.config.port)
        self._sock: socket.socket | None = None
        self._vsock: socket.socket | None = None
        self._vdest: tuple[str, int] | None = None
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._video_wake = threading.Event()
        self._mu = threading.Lock()  # guards the mock's own fields below
        # link and protocol state
        self._sdk_mode = False
        self._client_ip: str | None = None
        self._state_port = STATE_PORT
        self._video_port = VIDEO_PORT
        self._t_command: float | None = None
        self._t_streamon: float | None = None
        self._t_faults: float | None = None  # when set_faults() last changed the faults
        self._streaming = False
        self._last_command = clock()
        self._action: _Action | None = None
        self._replies: list[tuple[float, int, bytes, tuple[str, int]]] = []  # heap: due, seq, data, addr
        self._seq = 0
        self._speed_cm_s = self.config.default_speed_cm_s
        self._mission_pads = False
        self._fps = self.config.fps
        self._video_size = tuple(self.config.video_size)
        self._bitrate = self.config.bitrate_mbps
        self._video_generation = 0  # bumped when the encoder must be rebuilt
        self._sag_applied = 0.0
        with self.lock:
            st = twin.state
        self._yaw0 = float(st.yaw)
        self._ground_z = float(st.position[2])

    # ------------------------------------------------------------ lifecycle

    @property
    def address(self) -> tuple[str, int]:
        return self.config.host, self.config.port

    def start(self) -> "MockTello":
        if self._sock is not None:
            raise RuntimeError("mock Tello already started")
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((self.config.host, self.config.port))
        except OSError as e:
            s.close()
            raise OSError(e.errno, f"mock Tello cannot listen on {self.config.host}:{self.config.port}: "
                                   f"{e.strerror}") from None
        s.settimeout(0.05)
        self._sock = s
        v = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        v.bind((self.config.host, 0))
        v.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self._vsock = v
        self._stop.clear()
        for name, target in (("rx", self._rx_loop), ("sim", self._sim_loop), ("video", self._video_loop)):
            t = threading.Thread(target=target, name=f"mock-tello-{self.config.host}-{name}", daemon=True)
            self._threads.append(t)
        for t in self._threads:
            t.start()
        log.info("mock Tello listening on %s:%d", *self.address)
        return self

    def close(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._video_wake.set()
        for t in self._threads:
            t.join(timeout)
        alive = [t.name for t in self._threads if t.is_alive()]
        self._threads = []
        for s in (self._sock, self._vsock):
            if s is not None:
                s.close()
        self._sock = self._vsock = None
        if alive:
            raise RuntimeError(f"mock Tello threads did not stop: {alive}")

    def __enter__(self) -> "MockTello":
        return self.start() if self._sock is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ introspection (tests, launcher)

    @property
    def streaming(self) -> bool:
        return self._streaming

    @property
    def client(self) -> tuple[str, int, int] | None:
        """(client ip, state port, video port) once `command` arrived."""
        with self._mu:
            return None if self._client_ip is None else (self._client_ip, self._state_port, self._video_port)

    def event(self, what: str) -> None:
        self.stats.events.append((self.clock(), what))
        log.info("mock Tello %s: %s", self.config.host, what)

    def set_faults(self, faults: TelloFaults | None) -> None:
        """Replace the faults while running; their windows then count from now
        (or from `command` / `streamon`, if those come later)."""
        with self._mu:
            self.faults = TelloFaultInjector(faults)
            self._t_faults = self.clock()
            self._sag_applied = 0.0

    # ------------------------------------------------------------ helpers

    def _since(self, t0: float | None) -> float | None:
        if t0 is None:
            return None
        if self._t_faults is not None:
            t0 = max(t0, self._t_faults)
        return self.clock() - t0

    def _link_down(self) -> bool:
        return self.faults.link_down(self._since(self._t_command))

    def _send(self, data: bytes, addr: tuple[str, int]) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            sock.sendto(data, addr)
        except OSError as e:  # the client's port may be closed; the drone does not care
            if e.errno not in (errno.ECONNREFUSED, errno.EBADF):
                log.debug("send to %s failed: %s", addr, e)

    def _reply(self, text: str, addr: tuple[str, int]) -> None:
        delay = self.faults.reply_delay()
        data = text.encode("utf-8")
        if delay <= 0:
            if self._link_down():
                self.stats.replies_lost += 1
                return
            self._send(data, addr)
            self.stats.replies += 1
            return
        with self._mu:
            self._seq += 1
            heapq.heappush(self._replies, (self.clock() + delay, self._seq, data, addr))

    def _telemetry(self) -> Telemetry:
        with self.lock:
            st = self.twin.state
        return telemetry(st, self._yaw0, self._ground_z, 0.0, mission_pads=self._mission_pads)

    # ------------------------------------------------------------ commands

    def _rx_loop(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(2048)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    break
                continue
            try:
                self._handle(data, addr)
            except Exception:  # a bad datagram must not kill the drone
                log.exception("mock Tello: error handling %r from %s", data[:64], addr)

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        cmd = parse_command(data)
        if cmd is None:
            return
        if self._link_down():
            self.stats.commands_ignored += 1
            return
        if self.faults.drop_command(cmd.text):
            self.stats.commands_dropped += 1
            return
        self.stats.commands += 1
        if cmd.word == "command":
            with self._mu:
                first = not self._sdk_mode
                self._sdk_mode = True
                self._client_ip = addr[0]
                self._last_command = self.clock()
                if self._t_command is None:
                    self._t_command = self.clock()
            if first:
                self.event(f"SDK mode, client {addr[0]}")
            self._reply("ok", addr)
            return
        if not self._sdk_mode:
            self.stats.commands_ignored += 1
            return
        with self._mu:
            self._last_command = self.clock()
            self._client_ip = addr[0]
        if cmd.word == "rc":
            self.stats.rc += 1
            rc = parse_rc(cmd)
            if rc is not None:
                with self.lock:
                    if self._action is None or self._action.kind not in ("move", "rotate"):
                        self.twin.set_rc(*rc)
            return  # never answered
        if cmd.word == "emergency":
            with self.lock:
                self.twin.emergency()
                self._action = None
            self.event("emergency: motors stopped")
            if self.config.answer_emergency:
                self._reply("ok", addr)
            return
        err = self.faults.error_reply(cmd.text)
        if err is not None:
            self._reply(err, addr)
            return
        self._dispatch(cmd, addr)

    def _dispatch(self, cmd: Command, addr: tuple[str, int]) -> None:
        w = cmd.word
        with self.lock:
            st = self.twin.state
        flying = st.phase == "flying"
        if w in READ_COMMANDS:
            self._reply(read_reply(w, self._telemetry(), self._speed_cm_s, self.serial), addr)
            return
        problem = validate(cmd, flying)
        if problem is not None:
            self._reply(problem, addr)
            return
        now = self.clock()
        if w == "takeoff":
            if st.phase != "landed":
                self._reply("error already flying" if st.flying else "error motors stopped", addr)
                return
            if st.battery < self.config.min_takeoff_battery:
                self._reply(ERR_BATTERY, addr)
                return
            with self.lock:
                ok = self.twin.takeoff()
                if ok:
                    self._action = _Action("takeoff", addr, now, now + 15.0)
            if not ok:
                self._reply("error", addr)
            else:
                self.event("takeoff")
            return
        if w == "land":
            if st.phase not in ("flying", "taking_off"):
                self._reply(ERR_NOT_FLYING, addr)
                return
            with self.lock:
                self.twin.land()
                self._action = _Action("land", addr, now, now + 10.0)
            self.event("land")
            return
        if w == "stop":
            with self.lock:
                if self._action is not None and self._action.kind in ("move", "rotate"):
                    self._action = None
                if st.phase == "flying":
                    self.twin.set_velocity_target(0.0, 0.0, 0.0, 0.0)
            self._reply("ok", addr)
            return
        if w in MOVE_WORDS or w == "go":
            if w == "go":
                x, y, z, s = (int(v) for v in cmd.args)
                body = (x / 100.0, y / 100.0, z / 100.0)
                speed = s / 100.0
            else:
                d = int(cmd.args[0]) / 100.0
                body = {"up": (0, 0, d), "down": (0, 0, -d), "left": (0, d, 0), "right": (0, -d, 0),
                        "forward": (d, 0, 0), "back": (-d, 0, 0)}[w]
                speed = self._speed_cm_s / 100.0
            c, s_ = math.cos(st.yaw), math.sin(st.yaw)
            target = np.array([st.position[0] + c * body[0] - s_ * body[1],
                               st.position[1] + s_ * body[0] + c * body[1],
                               st.position[2] + body[2]])
            dist = float(np.linalg.norm(np.asarray(body, dtype=float)))
            with self.lock:
                self._action = _Action("move", addr, now, now + dist / max(speed, 0.1) + 5.0, target=target,
                                       speed=speed)
            return
        if w in ("cw", "ccw"):
            deg = int(cmd.args[0])
            sign = -1.0 if w == "cw" else 1.0  # the twin's yaw is counter-clockwise
            with self.lock:
                self._action = _Action("rotate", addr, now, now + deg / self.config.yaw_rate_deg_s + 5.0,
                                       yaw_target=st.yaw + sign * math.radians(deg))
            return
        if w == "speed":
            self._speed_cm_s = float(int(cmd.args[0]))
            self._reply("ok", addr)
            return
        if w == "streamon":
            with self._mu:
                if not self._streaming:
                    self._streaming = True
                    self._t_streamon = self.clock()
                    self._video_generation += 1
            self._video_wake.set()
            self.event("streamon")
            self._reply("ok", addr)
            return
        if w == "streamoff":
            with self._mu:
                self._streaming = False
            self.event("streamoff")
            self._reply("ok", addr)
            return
        if w in ACCEPTED_SETTINGS:
            self._apply_setting(cmd)
            self._reply("ok", addr)
            return
        if w in UNSUPPORTED:
            self._reply(f"error {w} not simulated", addr)
            return
        self._reply(f"unknown command: {cmd.text}", addr)

    def _apply_setting(self, cmd: Command) -> None:
        w, a = cmd.word, cmd.args
        with self._mu:
            if w == "port":
                self._state_port, self._video_port = int(a[0]), int(a[1])
            elif w == "setfps":
                self._fps = FPS_SETTINGS[a[0]]
                self._video_generation += 1
            elif w == "setresolution":
                self._video_size = RESOLUTION_SETTINGS[a[0]]
                self._video_generation += 1
            elif w == "setbitrate":
                self._bitrate = float(int(a[0]))
                self._video_generation += 1
            elif w == "mon":
                self._mission_pads = True
            elif w == "moff":
                self._mission_pads = False
        if w in ("port", "setfps", "setresolution", "setbitrate"):
            self.event(cmd.text)

    # ------------------------------------------------------------ twin stepping, actions, state

    def _sim_loop(self) -> None:
        period = 1.0 / self.config.control_hz
        state_period = 1.0 / self.config.state_hz
        last = self.clock()
        next_tick = last + period
        next_state = last
        while not self._stop.is_set():
            now = self.clock()
            dt = min(now - last, 0.1)  # after a stall, do not jump the drone
            last = now
            try:
                with self.lock:
                    self._apply_battery_sag()
                    if dt > 0:
                        self.twin.step(dt)
                    self._run_action(now)
                    self._auto_land(now)
                self._send_due_replies(now)
                if now >= next_state:
                    next_state = max(next_state + state_period, now)
                    self._send_state()
            except Exception:
                log.exception("mock Tello: sim loop error")
            next_tick += period
            delay = next_tick - self.clock()
            if delay < -0.1:
                next_tick = self.clock() + period
                delay = period
            if delay > 0:
                self._stop.wait(delay)

    def _apply_battery_sag(self) -> None:
        want = self.faults.battery_offset(self._since(self._t_command))
        extra = want - self._sag_applied
        if extra > 0:
            sag = getattr(self.twin, "battery_sag", None)
            if sag is not None:
                sag(extra)
            self._sag_applied = want

    def _finish(self, text: str) -> None:
        a, self._action = self._action, None
        if a is not None:
            self._last_command = self.clock()  # the 15 s count starts when a command has been carried out
            self._reply(text, a.addr)

    def _run_action(self, now: float) -> None:
        a = self._action
        if a is None:
            return
        st = self.twin.state
        if st.phase in ("falling", "crashed") and a.kind != "land":
            self._finish("error motors stopped")
            return
        if a.kind == "takeoff":
            if st.phase == "flying":
                self._finish("ok")
            elif now > a.deadline:
                self._finish("error takeoff timed out")
            return
        if a.kind == "land":
            if st.phase == "landed":
                self._finish("ok")
            elif st.phase == "crashed":
                self._finish("error motors stopped")
            elif now > a.deadline:
                self._finish("error land timed out")
            return
        if a.kind == "move":
            err = a.target - st.position
            dist = float(np.linalg.norm(err))
            speed = float(np.linalg.norm(st.velocity_world))
            if dist < 0.03 and speed < 0.1:
                self.twin.set_velocity_target(0.0, 0.0, 0.0, 0.0)
                self._finish("ok")
                return
            if now > a.deadline:
                self.twin.set_velocity_target(0.0, 0.0, 0.0, 0.0)
                self._finish("error move timed out")
                return
            # proportional approach, capped at the move speed; body frame for the twin
            v = err * 2.0
            n = float(np.linalg.norm(v))
            if n > a.speed:
                v *= a.speed / n
            c, s = math.cos(st.yaw), math.sin(st.yaw)
            self.twin.set_velocity_target(c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2], 0.0)
            return
        if a.kind == "rotate":
            e = math.atan2(math.sin(a.yaw_target - st.yaw), math.cos(a.yaw_target - st.yaw))
            if abs(e) < math.radians(1.0) and abs(st.yaw_rate) < math.radians(5):
                self.twin.set_velocity_target(0.0, 0.0, 0.0, 0.0)
                self._finish("ok")
                return
            if now > a.deadline:
                self.twin.set_velocity_target(0.0, 0.0, 0.0, 0.0)
                self._finish("error rotate timed out")
                return
            cap = math.radians(self.config.yaw_rate_deg_s)
            self.twin.set_velocity_target(0.0, 0.0, 0.0, max(-cap, min(cap, 4.0 * e)))

    def _auto_land(self, now: float) -> None:
        lim = self.config.auto_land_s
        if lim <= 0 or self._action is not None:
            return
        if now - self._last_command > lim and self.twin.state.phase == "flying":
            self.twin.land()
            self.stats.auto_lands += 1
            self.event(f"auto-land: no command for {lim:.0f} s")

    def _send_due_replies(self, now: float) -> None:
        due = []
        with self._mu:
            while self._replies and self._replies[0][0] <= now:
                due.append(heapq.heappop(self._replies))
        for _, _, data, addr in due:
            if self._link_down():
                self.stats.replies_lost += 1
                continue
            self._send(data, addr)
            self.stats.replies += 1

    def _send_state(self) -> None:
        with self._mu:
            ip, port = self._client_ip, self._state_port
        if ip is None or self._link_down():
            return
        if self.faults.drop_state():
            self.stats.state_dropped += 1
            return
        self._send(format_state(self._telemetry()).encode("ascii"), (ip, port))
        self.stats.state_sent += 1

    # ------------------------------------------------------------ video

    def _video_loop(self) -> None:
        enc: H264Encoder | None = None
        generation = -1
        present = False  # the receiver's port answers
        clean_frames = 0  # consecutive frames sent without ECONNREFUSED
        last_rgb: np.ndarray | None = None
        c = self.config
        delay = VideoDelay(c.video_latency_s, c.video_jitter_s, seed=c.video_seed)
        next_t = self.clock()
        try:
            while not self._stop.is_set():
                with self._mu:
                    streaming, ip, vport = self._streaming, self._client_ip, self._video_port
                    fps, size, gen = self._fps, self._video_size, self._video_generation
                if ip is None or self._link_down() or not streaming:
                    if enc is not None and not streaming:
                        enc.close()
                        enc, present, clean_frames = None, False, 0
                    delay.clear()  # pictures in flight when the stream stops are lost
                    self._video_wake.wait(0.05)
                    self._video_wake.clear()
                    next_t = self.clock()
                    continue
                if enc is None or gen != generation:
                    if enc is not None:
                        enc.close()
                    enc = H264Encoder(size[0], size[1], fps, gop=self.config.gop, bitrate_mbps=self._bitrate,
                                      threads=self.config.encoder_threads)
                    generation, present, clean_frames = gen, False, 0
                    last_rgb = None  # the size may have changed
                    delay.clear()
                    next_t = self.clock()
                frozen = self.faults.video_freeze(self._since(self._t_streamon))
                if frozen:
                    delay.clear()  # the pipeline stopped: what was in flight is lost, the next picture comes late
                if frozen == "stall":
                    self.stats.video_frozen_frames += 1
                else:
                    if frozen == "repeat" and last_rgb is not None:
                        rgb = last_rgb
                        self.stats.video_frozen_frames += 1
                    else:
                        rgb = self._frame(size)
                        if delay.active:  # send the scene of `latency` ago (None: nothing due yet)
                            now = self.clock()
                            delay.push(now, rgb)
                            rgb = delay.take(now)
                        if rgb is not None:
                            last_rgb = rgb
                    if rgb is not None:
                        t0 = time.perf_counter()
                        au = enc.encode(rgb)
                        self.stats.encode_s += time.perf_counter() - t0
                        ok = self._send_video(au, (ip, vport))
                        self.stats.video_frames += 1
                        clean_frames = clean_frames + 1 if ok else 0
                        if not ok:
                            present = False
                        elif clean_frames >= 2 and not present:
                            present = True
                            self._burst(enc, rgb, (ip, vport))
                            next_t = self.clock()
                next_t += 1.0 / fps
                wait = next_t - self.clock()
                if wait < -1.0 / fps:  # fell behind: skip rather than catch up
                    next_t = self.clock()
                elif wait > 0:
                    self._stop.wait(wait)
        finally:
            if enc is not None:
                enc.close()

    def _frame(self, size: tuple[int, int]) -> np.ndarray:
        import cv2

        rw, rh = self.config.render_size
        t0 = time.perf_counter()
        with self.lock:
            small = self.twin.render(rw, rh)
        self.stats.render_s += time.perf_counter() - t0
        if (rw, rh) != tuple(size):
            rgb = cv2.resize(small, tuple(size), interpolation=cv2.INTER_LINEAR)
        else:
            rgb = np.ascontiguousarray(small)
        if self.config.frame_hook is not None:
            self.config.frame_hook(rgb, self.stats.video_frames)
        return rgb

    def _burst(self, enc: H264Encoder, rgb: np.ndarray, dest: tuple[str, int]) -> None:
        """A receiver just appeared: restart on an IDR and fill its probe quickly."""
        if self.config.burst_frames <= 0:
            enc.request_keyframe()
            return
        self.stats.video_bursts += 1
        enc.request_keyframe()
        for _ in range(self.config.burst_frames):
            if self._stop.is_set():
                return
            self._send_video(enc.encode(rgb), dest)

    def _send_video(self, au: bytes, dest: tuple[str, int]) -> bool:
        """Send one access unit; False if the destination port refused (nobody listening)."""
        v = self._vsock
        if v is None:
            return False
        if self._vdest != dest:  # connected, so that a closed port shows as ECONNREFUSED
            try:
                v.connect(dest)
                self._vdest = dest
            except OSError:
                return False
        ok = True
        for d in packetise(au):
            if self.faults.drop_video_datagram():
                self.stats.video_datagrams_dropped += 1
                continue
            try:
                v.send(d)
            except ConnectionRefusedError:
                ok = False
            except OSError as e:
                if e.errno == errno.ENOBUFS:
                    time.sleep(0.001)
                ok = False
            self.stats.video_datagrams += 1
            self.stats.video_bytes += len(d)
        return ok


def run_in_background(twin: Any, **config: Any) -> MockTello:
    """Start a mock on ``twin`` with ``MockConfig(**config)``; the caller closes it."""
    faults = config.pop("faults", None)
    lock = config.pop("lock", None)
    return MockTello(twin, replace(MockConfig(), **config), faults=faults, lock=lock).start()
