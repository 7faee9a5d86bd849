"""NatNet UDP client for Motive: unicast or multicast, one receive thread.

What it does, in order:

1. sends NAT_CONNECT to the server's command port (1510) until NAT_SERVERINFO
   comes back: that gives the bitstream version frames are parsed with and
   the server's clock frequency;
2. (unicast, optional) asks for another bitstream with ``Bitstream,X.Y``;
3. requests the model definitions (NAT_REQUEST_MODELDEF) and maps rigid-body
   ids to names; requests them again when a frame says the tracked models
   changed, or when a frame carries an id it has no name for;
4. receives frames: unicast on the command socket (Motive answers the address
   the connect came from; a second socket on an ephemeral port is read too),
   multicast on the data socket, bound to the data port and joined to
   239.255.42.99 on the local address;
5. sends NAT_KEEPALIVE every ``keepalive_interval`` (unicast) and, if
   ``echo_interval`` > 0, echo requests to estimate the server clock offset
   (minimum round trip of the last few pings), from which the latency from
   camera mid-exposure to receipt follows.

A datagram that does not parse is counted in ``stats.malformed`` and skipped.
Frames are handed to ``on_frame(frame, received_ns)`` on the receive thread,
with ``received_ns`` from ``time.monotonic_ns()`` taken right after recvfrom.

Only the server is listened to: a frame must come from the server's address
(any port: Motive's data socket is 1511 for multicast, the command socket or
another for unicast), any other message from the server's command address
(address and port the connect went to). Everything else is counted in
``stats.foreign`` (the sender in ``stats.last_foreign``) and skipped. Model
definitions are taken only as the answer to a request: one per request sent,
within ``MODEL_REPLY_WINDOW_S`` of it (others count as ``stats.unsolicited``). A frame
whose number does not advance on the last one (by at most ``REORDER_WINDOW``
frames, within ``RESTART_AFTER_S`` of it) is late and is not handed on
(``stats.out_of_order``): what the bridge publishes per body always advances,
which is what lets the flight tell two interleaved streams apart
(mocap/pose_checks.py). A larger step back is Motive restarting its count.
Spoofed source addresses are not detected here (see SECURITY.md).
"""

from __future__ import annotations

import collections
import logging
import selectors
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable

from mocap import natnet as nn

log = logging.getLogger("mocap.client")

MODEL_REPLY_WINDOW_S = 5.0    # model definitions are taken this long after a request for them
REORDER_WINDOW = 16           # frames: a step back at most this far (and soon) is a late frame, not a restart
RESTART_AFTER_S = 0.5         # a step back after this long without frames is a restart
_FRAME_ID = bytes((nn.NAT_FRAMEOFDATA, 0))


@dataclass
class ClientStats:
    datagrams: int = 0
    frames: int = 0
    malformed: int = 0
    dropped_frames: int = 0       # gaps in the frame numbers
    out_of_order: int = 0
    unexpected: int = 0           # well-formed but not for us (or before server info)
    foreign: int = 0              # from an address that is not the server's: skipped unread
    last_foreign: str = ""        # the last such sender, "address:port"
    unsolicited: int = 0          # model definitions nobody asked for (skipped)
    model_requests: int = 0
    model_updates: int = 0
    echo_sent: int = 0
    echo_received: int = 0
    last_error: str = ""


class ClockSync:
    """Server host ticks -> this host's monotonic ns, from echo round trips.

    Each echo gives t0 (sent), t1 (received) and the server's tick count s; the
    server read s about half-way through, so offset = (t0 + t1) / 2 - s / f.
    The estimate from the smallest round trip among the last ``window`` echoes
    is kept (least queueing)."""

    def __init__(self, window: int = 16):
        self.samples: collections.deque = collections.deque(maxlen=window)

    def add(self, t0_ns: int, t1_ns: int, server_ticks: int, frequency: int) -> None:
        if frequency <= 0 or t1_ns < t0_ns:
            return
        server_ns = server_ticks * 1_000_000_000 // frequency
        self.samples.append((t1_ns - t0_ns, (t0_ns + t1_ns) // 2 - server_ns))

    @property
    def synced(self) -> bool:
        return bool(self.samples)

    @property
    def rtt_ns(self) -> int | None:
        return min(self.samples)[0] if self.samples else None

    @property
    def offset_ns(self) -> int | None:
        return min(self.samples)[1] if self.samples else None

    def to_local_ns(self, server_ticks: int, frequency: int) -> int | None:
        off = self.offset_ns
        if off is None or not frequency:
            return None
        return server_ticks * 1_000_000_000 // frequency + off


def route_address(server: str, port: int = nn.COMMAND_PORT) -> str:
    """The local address the kernel would send to ``server`` from (no packet is sent)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.connect((server, port))
        return s.getsockname()[0]
    except OSError:
        return "0.0.0.0"
    finally:
        s.close()


class NatNetClient:
    def __init__(self, server: str, *, multicast: bool = False, local_address: str = "",
                 command_port: int = nn.COMMAND_PORT, data_port: int = nn.DATA_PORT,
                 multicast_group: str = nn.MULTICAST_GROUP, bitstream: str | None = None,
                 keepalive_interval: float = 1.0, echo_interval: float = 1.0,
                 connect_interval: float = 1.0, model_refresh_min_interval: float = 0.5,
                 on_frame: Callable[[nn.FrameOfData, int], None] | None = None,
                 on_models: Callable[[dict[int, str]], None] | None = None):
        self.server = server
        self.multicast = multicast
        self.local_address = local_address
        self.command_port = command_port
        self.data_port = data_port
        self.multicast_group = multicast_group
        self.requested_bitstream = nn.version_tuple(bitstream) if bitstream else None
        self.keepalive_interval = keepalive_interval
        self.echo_interval = echo_interval
        self.connect_interval = connect_interval
        self.model_refresh_min_interval = model_refresh_min_interval
        self.on_frame = on_frame
        self.on_models = on_models

        self.stats = ClientStats()
        self.clock = ClockSync()
        self.server_info: nn.ServerInfo | None = None
        self.version: tuple[int, int] | None = None
        self.models: nn.ModelDefinitions | None = None
        self.names: dict[int, str] = {}
        self.last_frame_number: int | None = None
        self._echo_pending: dict[int, int] = {}
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._models_ready = threading.Event()
        self._next_model_request = 0.0
        self._models_wanted = True
        self._model_requested_at: float | None = None
        self._model_requests_pending = 0
        self._last_frame_ns: int | None = None
        self._server_ip: str | None = None

    # -- lifecycle ------------------------------------------------------------------

    @property
    def command_address(self) -> tuple[str, int]:
        assert self._cmd is not None
        return self._cmd.getsockname()

    @property
    def data_address(self) -> tuple[str, int]:
        assert self._data is not None
        return self._data.getsockname()

    def start(self) -> "NatNetClient":
        if self._thread is not None:
            raise RuntimeError("client already started")
        # no local address given: the one that routes to the server (loopback for a
        # local Motive), never every interface
        bind = self.local_address or route_address(self.server, self.command_port)
        try:
            self._server_ip = socket.gethostbyname(self.server)
        except OSError:
            self._server_ip = self.server
        cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cmd.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        cmd.bind((bind, 0))
        data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        data.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self.multicast:
            data.bind(("", self.data_port))
            iface = socket.inet_aton(bind)
            mreq = socket.inet_aton(self.multicast_group) + iface
            data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        else:
            # unicast: Motive answers the command socket's address; this socket only
            # catches frames a server might send elsewhere, on an ephemeral port
            data.bind((bind, 0))
        cmd.setblocking(False)
        data.setblocking(False)
        self._cmd, self._data = cmd, data
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="natnet-client", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for s in (self._cmd, self._data):
            if s is not None:
                try:
                    if s is self._cmd and self.server_info is not None:
                        s.sendto(nn.pack_disconnect(), (self.server, self.command_port))
                except OSError:
                    pass
                s.close()
        self._cmd = self._data = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def wait_connected(self, timeout: float) -> bool:
        return self._connected.wait(timeout)

    def wait_models(self, timeout: float) -> bool:
        return self._models_ready.wait(timeout)

    def request_models(self) -> None:
        """Ask for the model definitions again (rate-limited)."""
        self._models_wanted = True

    # -- the receive loop -------------------------------------------------------------

    def _send(self, payload: bytes) -> None:
        try:
            self._cmd.sendto(payload, (self.server, self.command_port))
        except OSError as exc:
            self.stats.last_error = f"send: {exc}"

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._cmd, selectors.EVENT_READ)
        sel.register(self._data, selectors.EVENT_READ)
        next_connect = next_keepalive = next_echo = 0.0
        mono = time.monotonic
        mono_ns = time.monotonic_ns
        try:
            while not self._stop.is_set():
                now = mono()
                if self.server_info is None and now >= next_connect:
                    self._send(nn.pack_connect())
                    next_connect = now + self.connect_interval
                if self.server_info is not None:
                    if self._models_wanted and now >= self._next_model_request:
                        self._send(nn.pack_request_model_definitions())
                        self.stats.model_requests += 1
                        self._model_requested_at = now
                        self._model_requests_pending = min(self._model_requests_pending + 1, 4)
                        self._models_wanted = False
                        self._next_model_request = now + self.model_refresh_min_interval
                    if not self.multicast and self.keepalive_interval > 0 and now >= next_keepalive:
                        self._send(nn.pack_keep_alive())
                        next_keepalive = now + self.keepalive_interval
                    if self.echo_interval > 0 and now >= next_echo:
                        t0 = mono_ns()
                        self._echo_pending[t0] = t0
                        if len(self._echo_pending) > 64:
                            self._echo_pending.pop(next(iter(self._echo_pending)))
                        self._send(nn.pack_echo_request(t0))
                        self.stats.echo_sent += 1
                        next_echo = now + self.echo_interval
                for key, _ in sel.select(timeout=0.05):
                    recv = key.fileobj.recvfrom
                    while True:             # drain what is there
                        try:
                            data, addr = recv(65536)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError as exc:
                            if self._stop.is_set():
                                return
                            self.stats.last_error = f"recv: {exc}"
                            break
                        self._handle(data, mono_ns(), addr)
        finally:
            sel.close()

    def from_server(self, data: bytes, addr) -> bool:
        """Whether a datagram from ``addr`` may be read: a frame from the server's address, anything
        else from its command address."""
        if addr is None:
            return True
        ip = self._server_ip or self.server
        if data[:2] == _FRAME_ID:
            return addr[0] == ip
        return addr[0] == ip and addr[1] == self.command_port

    def _handle(self, data: bytes, received_ns: int, addr=None) -> None:
        st = self.stats
        st.datagrams += 1
        if not self.from_server(data, addr):
            st.foreign += 1
            st.last_foreign = f"{addr[0]}:{addr[1]}"
            if st.foreign in (1, 10, 100, 1000) or st.foreign % 10000 == 0:
                log.warning("skipped %d datagram(s) not from the server %s, the last from %s",
                            st.foreign, self.server, st.last_foreign)
            return
        try:
            if len(data) >= 4 and data[0] == nn.NAT_FRAMEOFDATA and data[1] == 0:
                if self.version is None:
                    st.unexpected += 1          # cannot parse before server info
                    return
                frame = nn.parse_frame(data, self.version)
                self._on_frame(frame, received_ns)
                return
            msg = nn.parse(data, self.version or (3, 0))
        except nn.NatNetError as exc:
            st.malformed += 1
            st.last_error = str(exc)
            return
        if isinstance(msg, nn.ServerInfo):
            first = self.server_info is None
            self.server_info = msg
            if self.version is None or first:
                self.version = msg.bitstream if nn.SUPPORTED_MIN <= msg.bitstream <= nn.SUPPORTED_MAX else None
            if self.version is None:
                st.last_error = f"server streams unsupported bitstream {msg.bitstream}"
                return
            if first and self.requested_bitstream and not self.multicast \
                    and self.requested_bitstream != self.version:
                self._send(nn.pack_request("Bitstream,%d.%d" % self.requested_bitstream))
            self._connected.set()
        elif isinstance(msg, nn.ModelDefinitions):
            asked = self._model_requested_at
            if not self._model_requests_pending or asked is None \
                    or time.monotonic() - asked > MODEL_REPLY_WINDOW_S:
                st.unsolicited += 1         # nobody asked: it could rename the bodies
                return
            self._model_requests_pending -= 1
            self.models = msg
            self.names = msg.names_by_id()
            st.model_updates += 1
            self._models_ready.set()
            if self.on_models is not None:
                self.on_models(dict(self.names))
        elif isinstance(msg, nn.EchoResponse):
            t0 = self._echo_pending.pop(msg.client_stamp, None)
            if t0 is not None and self.server_info and self.server_info.clock_frequency:
                self.clock.add(t0, received_ns, msg.server_stamp, self.server_info.clock_frequency)
                st.echo_received += 1
        elif isinstance(msg, nn.Response):
            # answer to "Bitstream,X.Y": 0 = accepted (4-byte int) or a text reply
            if self.requested_bitstream and len(msg.payload) == 4 \
                    and struct.unpack("<i", msg.payload)[0] == 0:
                self.version = self.requested_bitstream
                self._models_wanted = True
        else:
            st.unexpected += 1

    def _on_frame(self, frame: nn.FrameOfData, received_ns: int) -> None:
        st = self.stats
        st.frames += 1
        last = self.last_frame_number
        fn = frame.frame_number
        if last is not None:
            step = fn - last
            if step > 1:
                st.dropped_frames += step - 1
            elif step <= 0 and -step <= REORDER_WINDOW and self._last_frame_ns is not None \
                    and received_ns - self._last_frame_ns < RESTART_AFTER_S * 1e9:
                st.out_of_order += 1        # late (or repeated): not handed on, the last one stays
                return
        self.last_frame_number = fn
        self._last_frame_ns = received_ns
        if frame.tracked_models_changed:
            self._models_wanted = True
        elif self.names is not None:
            for rb in frame.rigid_bodies:
                if rb.id not in self.names:
                    self._models_wanted = True
                    break
        if self.on_frame is not None:
            self.on_frame(frame, received_ns)

    # -- conversions --------------------------------------------------------------------

    def capture_time_local_ns(self, frame: nn.FrameOfData, received_ns: int) -> tuple[int, bool]:
        """Camera mid-exposure on this host's monotonic clock: (ns, from clock sync?).
        Without sync it is receipt minus the server's own mid-exposure->transmit."""
        info = self.server_info
        freq = info.clock_frequency if info else None
        if freq and frame.stamp_camera_mid_exposure:
            t = self.clock.to_local_ns(frame.stamp_camera_mid_exposure, freq)
            if t is not None:
                return t, True
            if frame.stamp_transmit >= frame.stamp_camera_mid_exposure:
                server_latency = (frame.stamp_transmit - frame.stamp_camera_mid_exposure) * 1_000_000_000 // freq
                return received_ns - server_latency, False
        return received_ns, False
