"""Simulated OptiTrack Motive: real NatNet datagrams over UDP, from a pose callable.

    motive = SimulatedMotive(twin.rigid_body_poses, address="127.0.0.1", rate_hz=240)
    motive.start()          # command socket on (address, command_port); frames at rate_hz
    ...
    motive.stop()

``poses()`` returns ``{name: (position (3,), quaternion xyzw (4,))}`` in the
world frame (right-handed, z up, m), e.g. ``Twin.rigid_body_poses``. Motive
streams y-up unless told z-up, so by default the poses are converted to
Motive's y-up frame with :func:`mocap.frames.world_to_yup` (the exact inverse
of the bridge's map) and the bridge must run with ``--up-axis y``.

It answers on its command port: NAT_CONNECT / NAT_DISCOVERY with server info,
NAT_REQUEST_MODELDEF with the rigid-body definitions (ids from 1 in the order
bodies first appear), NAT_ECHOREQUEST with the echo and its own host ticks,
NAT_KEEPALIVE silently, NAT_REQUEST ``Bitstream,X.Y`` (unicast: switches that
client's bitstream), ``FrameRate``; anything else gets NAT_UNRECOGNIZED_REQUEST.
Unicast: frames go to the address each client connected from (kept while
it sends keep-alives or echoes; dropped after ``client_timeout`` s).
Multicast: frames go to the group and data port, in the server's bitstream.

Faults (:class:`MotiveFaults`): tracking lost for some milliseconds (the body
is sent with its last pose and the tracking-valid flag clear, as Motive
does), dropped frames (a fraction never sent; frame numbers still advance)
and jitter (each frame sent up to ``jitter_ms`` late).

Everything uses :mod:`mocap.natnet`'s packer; the host ticks are this host's
monotonic clock at ``clock_frequency``.
"""

from __future__ import annotations

import argparse
import random
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from mocap import natnet as nn
from mocap.frames import from_world
from tello_npe.tomlfile import dataclass_from_table, within

PoseFn = Callable[[], dict]


@dataclass
class MotiveFaults:
    """What can go wrong with the simulated Motive; times relative to start(). A fault profile's `[motive]`."""

    tracking_lost_ms: float = field(default=0.0, metadata=within(0, 60_000, "ms"))  # a window of lost tracking...
    tracking_lost_after_s: float = field(default=0.0, metadata=within(0, 3600, "s"))  # ...starting this long in
    tracking_lost_bodies: tuple[str, ...] = ()  # names; empty = every body
    drop_frames: float = field(default=0.0, metadata=within(0, 1))  # fraction of frames never sent
    jitter_ms: float = field(default=0.0, metadata=within(0, 1000, "ms"))  # each frame sent 0..jitter_ms late
    seed: int = field(default=0, metadata=within(0, None))

    @classmethod
    def from_dict(cls, d: dict, source: str = "fault profile") -> "MotiveFaults":
        """The faults of a `[motive]` table; a bad key or value raises ValueError naming `source` and the key."""
        return dataclass_from_table(cls, d, source, "[motive] ", ValueError)


@dataclass
class MotiveStats:
    frames_sent: int = 0
    frames_dropped: int = 0
    datagrams_sent: int = 0
    requests: dict = field(default_factory=dict)


class _Client:
    __slots__ = ("addr", "version", "last_seen")

    def __init__(self, addr, version, now):
        self.addr, self.version, self.last_seen = addr, version, now


class SimulatedMotive:
    def __init__(self, poses: PoseFn, *, address: str = "127.0.0.1", command_port: int = 0,
                 rate_hz: float = 120.0, bitstream: str = "3.0", up_axis: str = "y",
                 multicast: bool = False, multicast_group: str = nn.MULTICAST_GROUP,
                 data_port: int = nn.DATA_PORT, faults: MotiveFaults | None = None,
                 clock_frequency: int = 10_000_000, system_latency_s: float = 0.004,
                 application_version=(3, 1, 0, 0), body_ids: dict[str, int] | None = None,
                 client_timeout: float = 10.0):
        if up_axis not in ("y", "z"):
            raise ValueError(f"up axis must be 'y' or 'z', not {up_axis!r}")
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        self.poses = poses
        self.address = address
        self.command_port = command_port
        self.rate_hz = float(rate_hz)
        self.version = nn.version_tuple(bitstream)
        self.up_axis = up_axis
        self.multicast = multicast
        self.multicast_group = multicast_group
        self.data_port = data_port
        self.faults = faults or MotiveFaults()
        self.clock_frequency = int(clock_frequency)
        self.system_latency_s = system_latency_s
        self.application_version = tuple(application_version)
        self.client_timeout = client_timeout
        self.body_ids: dict[str, int] = dict(body_ids or {})
        self.stats = MotiveStats()
        self.frame_number = 0
        self._clients: dict[tuple, _Client] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cmd: socket.socket | None = None
        self._mc: socket.socket | None = None
        self._last_pose: dict[str, tuple] = {}
        self._models_changed = False
        self._rng = random.Random(self.faults.seed)
        self._t0 = 0.0
        self._lost_until: dict[str | None, float] = {}

    # -- clock ------------------------------------------------------------------------

    def ticks(self, t_ns: int | None = None) -> int:
        t = time.monotonic_ns() if t_ns is None else t_ns
        return t * self.clock_frequency // 1_000_000_000

    # -- lifecycle --------------------------------------------------------------------

    @property
    def command_address(self) -> tuple[str, int]:
        assert self._cmd is not None, "not started"
        return self._cmd.getsockname()

    def start(self) -> "SimulatedMotive":
        if self._threads:
            raise RuntimeError("already started")
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cmd.bind((self.address, self.command_port))
        cmd.settimeout(0.05)
        self._cmd = cmd
        if self.multicast:
            mc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.address))
            mc.bind((self.address, 0))
            self._mc = mc
        self._stop.clear()
        self._t0 = time.monotonic()
        f = self.faults
        if f.tracking_lost_ms > 0:
            self.lose_tracking(f.tracking_lost_ms / 1000.0, f.tracking_lost_bodies or None,
                               after_s=f.tracking_lost_after_s)
        self._threads = [threading.Thread(target=self._command_loop, name="motive-cmd", daemon=True),
                         threading.Thread(target=self._frame_loop, name="motive-frames", daemon=True)]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        for s in (self._cmd, self._mc):
            if s is not None:
                s.close()
        self._cmd = self._mc = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- faults at run time -----------------------------------------------------------

    def lose_tracking(self, duration_s: float, bodies=None, after_s: float = 0.0) -> None:
        """Lose tracking of ``bodies`` (names; None = all) for ``duration_s`` from
        ``after_s`` seconds after now (or after start() when called before it)."""
        base = time.monotonic() if self._threads else self._t0 or time.monotonic()
        start = base + after_s
        with self._lock:
            for name in (bodies or [None]):
                self._lost_until[name] = (start, start + duration_s)

    def _tracked(self, name: str, now: float) -> bool:
        for key in (name, None):
            w = self._lost_until.get(key)
            if w is not None and w[0] <= now < w[1]:
                return False
        return True

    # -- messages ---------------------------------------------------------------------

    def server_info(self) -> nn.ServerInfo:
        return nn.ServerInfo("Motive", self.application_version, (*self.version, 0, 0),
                             self.clock_frequency, self.data_port, self.multicast, self.multicast_group)

    def model_definitions(self) -> nn.ModelDefinitions:
        with self._lock:
            items = sorted(self.body_ids.items(), key=lambda kv: kv[1])
        rbs = tuple(nn.RigidBodyDescription(name, rid, -1, (0.0, 0.0, 0.0), ()) for name, rid in items)
        sets = tuple(nn.MarkerSetDescription(name, (f"{name}_1",)) for name, _ in items) + (
            nn.MarkerSetDescription("all", tuple(f"{name}_1" for name, _ in items)),)
        return nn.ModelDefinitions(rigid_bodies=rbs, marker_sets=sets)

    def _body_id(self, name: str) -> int:
        rid = self.body_ids.get(name)
        if rid is None:
            with self._lock:
                rid = self.body_ids[name] = max(self.body_ids.values(), default=0) + 1
            self._models_changed = True
        return rid

    def build_frame(self, now_ns: int | None = None) -> nn.FrameOfData:
        """The next frame from ``poses()`` (advances the frame number)."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        now = now_ns / 1e9
        self.frame_number += 1
        rbs, sets, labeled = [], [], []
        for name, (pos, quat) in sorted(self.poses().items()):
            rid = self._body_id(name)
            p, q = from_world(tuple(float(v) for v in pos), tuple(float(v) for v in quat), self.up_axis)
            if self._tracked(name, now):
                self._last_pose[name] = (p, q)
                params = 1
            else:
                p, q = self._last_pose.get(name, ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
                params = 0
            rbs.append(nn.RigidBody(rid, p, q, 0.0002 if params else 0.0, params))
            sets.append(nn.MarkerSet(name, (p,)))
            labeled.append(nn.LabeledMarker((rid << 16) | 1, p, 0.014, 0x2 if params else 0x1, 0.0001))
        sets.append(nn.MarkerSet("all", tuple(s.markers[0] for s in sets)))
        ticks = self.ticks(now_ns)
        mid = ticks - int(self.system_latency_s * self.clock_frequency)
        params = 0x2 if self._models_changed else 0
        self._models_changed = False
        wall = time.time()
        return nn.FrameOfData(
            frame_number=self.frame_number, marker_sets=tuple(sets), rigid_bodies=tuple(rbs),
            labeled_markers=tuple(labeled), timestamp=(now - self._t0),
            stamp_camera_mid_exposure=mid,
            stamp_data_received=mid + int(0.7 * self.system_latency_s * self.clock_frequency),
            stamp_transmit=ticks, precision_timestamp_secs=int(wall),
            precision_timestamp_frac_secs=int((wall % 1.0) * (1 << 32)) & 0xFFFFFFFF, params=params)

    # -- threads ----------------------------------------------------------------------

    def _send(self, sock, data: bytes, addr) -> None:
        try:
            sock.sendto(data, addr)
            self.stats.datagrams_sent += 1
        except OSError:
            pass

    def _command_loop(self) -> None:
        sock = self._cmd
        while not self._stop.is_set():
            try:
                data, addr = sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            now = time.monotonic()
            try:
                msg = nn.parse(data, self.version)
            except nn.NatNetError:
                self._send(sock, nn.pack_unrecognized_request(), addr)
                continue
            kind = type(msg).__name__
            self.stats.requests[kind] = self.stats.requests.get(kind, 0) + 1
            with self._lock:
                client = self._clients.get(addr)
            if isinstance(msg, (nn.Connect, nn.Discovery)):
                if isinstance(msg, nn.Connect):
                    with self._lock:
                        self._clients[addr] = client = _Client(addr, self.version, now)
                self._send(sock, nn.pack_server_info(self.server_info()), addr)
            elif isinstance(msg, nn.RequestModelDefinitions):
                v = client.version if client else self.version
                self._send(sock, nn.pack_model_definitions(self.model_definitions(), v), addr)
            elif isinstance(msg, nn.EchoRequest):
                if client:
                    client.last_seen = now
                self._send(sock, nn.pack_echo_response(msg.client_stamp, self.ticks()), addr)
            elif isinstance(msg, nn.KeepAlive):
                if client:
                    client.last_seen = now
            elif isinstance(msg, nn.Disconnect):
                with self._lock:
                    self._clients.pop(addr, None)
            elif isinstance(msg, nn.Request):
                self._answer_request(sock, msg.command, client, addr)
            else:
                self._send(sock, nn.pack_unrecognized_request(), addr)

    def _answer_request(self, sock, command: str, client, addr) -> None:
        words = command.split(",")
        if words[0] == "Bitstream" and len(words) == 2:
            try:
                v = nn.version_tuple(words[1])
            except ValueError:
                self._send(sock, nn.pack_response(-1), addr)
                return
            if client is None or self.multicast:
                self._send(sock, nn.pack_response(-1), addr)     # multicast: Motive's own bitstream only
                return
            client.version = v
            self._send(sock, nn.pack_response(0), addr)
        elif command == "FrameRate":
            self._send(sock, nn.pack_response(struct.pack("<f", self.rate_hz)), addr)
        else:
            self._send(sock, nn.pack_unrecognized_request(), addr)

    def _frame_loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        f = self.faults
        while not self._stop.is_set():
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                if self._stop.wait(delay):
                    return
            elif delay < -10 * period:       # fell far behind (suspended): do not burst
                next_t = time.monotonic()
            try:
                frame = self.build_frame()
            except Exception:                # a broken poses() must not kill the stream silently
                self.stats.frames_dropped += 1
                continue
            if f.drop_frames and self._rng.random() < f.drop_frames:
                self.stats.frames_dropped += 1
                continue
            if f.jitter_ms:
                time.sleep(self._rng.uniform(0.0, f.jitter_ms) / 1000.0)
            self._emit(frame)

    def _emit(self, frame: nn.FrameOfData) -> None:
        packed: dict[tuple, bytes] = {}
        now = time.monotonic()
        if self.multicast and self._mc is not None:
            packed[self.version] = nn.pack_frame(frame, self.version)
            self._send(self._mc, packed[self.version], (self.multicast_group, self.data_port))
        else:
            with self._lock:
                for addr, c in list(self._clients.items()):
                    if now - c.last_seen > self.client_timeout:
                        del self._clients[addr]
                clients = list(self._clients.values())
            for c in clients:
                data = packed.get(c.version)
                if data is None:
                    data = packed[c.version] = nn.pack_frame(frame, c.version)
                self._send(self._cmd, data, c.addr)
        self.stats.frames_sent += 1


# --- launcher helpers -------------------------------------------------------------------


def add_motive_arguments(parser: argparse.ArgumentParser, prefix: str = "motive") -> None:
    """Flags for running a simulated Motive beside the twin (``--motive`` etc.)."""
    g = parser.add_argument_group("simulated Motive")
    g.add_argument(f"--{prefix}", action="store_true", help="run a simulated OptiTrack Motive (NatNet over UDP)")
    g.add_argument(f"--{prefix}-address", default="127.0.0.1", help="address its command port binds")
    g.add_argument(f"--{prefix}-port", type=int, default=nn.COMMAND_PORT, help="its command port (0: any)")
    g.add_argument(f"--{prefix}-rate", type=float, default=120.0, choices=(120.0, 240.0), help="frames per second")
    g.add_argument(f"--{prefix}-bitstream", default="3.0", choices=("3.0", "4.1"), help="NatNet bitstream")
    g.add_argument(f"--{prefix}-up-axis", default="y", choices=("y", "z"), help="up axis it streams")
    g.add_argument(f"--{prefix}-multicast", action="store_true", help="stream to the multicast group")
    g.add_argument(f"--{prefix}-drop", type=float, default=0.0, help="fraction of frames dropped")
    g.add_argument(f"--{prefix}-jitter-ms", type=float, default=0.0, help="send each frame up to this late")
    g.add_argument(f"--{prefix}-lose-tracking-ms", type=float, default=0.0,
                   help="lose tracking of every body for this long...")
    g.add_argument(f"--{prefix}-lose-tracking-after", type=float, default=0.0, help="...starting this many s in")


def motive_from_args(args: argparse.Namespace, poses: PoseFn, prefix: str = "motive",
                     fault_section: dict | None = None) -> SimulatedMotive | None:
    """A SimulatedMotive from :func:`add_motive_arguments`'s flags (None if not asked for).
    ``fault_section`` is a fault profile's ``[motive]`` table; flags add to it."""
    a = vars(args)
    key = prefix.replace("-", "_")
    if not a.get(key):
        return None
    faults = MotiveFaults.from_dict(dict(fault_section or {}))
    if a[f"{key}_drop"]:
        faults.drop_frames = a[f"{key}_drop"]
    if a[f"{key}_jitter_ms"]:
        faults.jitter_ms = a[f"{key}_jitter_ms"]
    if a[f"{key}_lose_tracking_ms"]:
        faults.tracking_lost_ms = a[f"{key}_lose_tracking_ms"]
        faults.tracking_lost_after_s = a[f"{key}_lose_tracking_after"]
    return SimulatedMotive(poses, address=a[f"{key}_address"], command_port=a[f"{key}_port"],
                           rate_hz=a[f"{key}_rate"], bitstream=a[f"{key}_bitstream"],
                           up_axis=a[f"{key}_up_axis"], multicast=a[f"{key}_multicast"], faults=faults)
