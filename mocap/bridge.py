"""NatNet -> Zenoh bridge: ``tello-npe bridge`` and ``python -m mocap``.

Receives Motive's frames with :class:`mocap.client.NatNetClient`, converts each
named rigid body to the world frame (z up; see :mod:`mocap.frames` for the
exact map from Motive's y-up) and publishes it on
``mocap/rigid_bodies/<name>/pose`` as the payload of :mod:`mocap.wire`.
Bodies whose tracking is lost are published with the tracking-valid flag
clear. Health goes on ``mocap/status`` every ``status_interval`` seconds.

Each put carries an attachment (:func:`mocap.wire.attachment`): a random
stream id for this run and, with the local profile, a signature made with
the per-user credentials file's key (:mod:`mocap.credentials`) that the
flight's :class:`mocap.pose_source.PoseSource` checks. At most
``max_bodies_per_frame`` rigid bodies of one frame are published, each id
once (the rest are counted in ``bodies_over_cap`` / ``duplicate_bodies``),
so one datagram cannot turn into an unbounded number of puts. ``None`` or
``"loopback"`` as the Zenoh config means the listening local profile
``loopback-bridge`` (:func:`mocap.zenoh_config.bridge_spec`).

Use it in-process (the flight's ``--sim`` mode, tests) as::

    with Bridge("127.0.0.1", zenoh_config="loopback") as bridge:
        ...

It needs only ``mocap/`` and the ``eclipse-zenoh`` package.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import signal
import threading
import time
from typing import Callable

from mocap import natnet as nn
from mocap import wire
from mocap.client import NatNetClient
from mocap.frames import to_world

log = logging.getLogger("mocap.bridge")


def _percentile(sorted_values: list, q: float):
    if not sorted_values:
        return None
    i = min(len(sorted_values) - 1, max(0, int(round(q * (len(sorted_values) - 1)))))
    return sorted_values[i]


class Bridge:
    """The bridge as an object: ``start()``, ``stop()``, ``status()``."""

    def __init__(self, server: str = "127.0.0.1", *, multicast: bool = False, local_address: str = "",
                 command_port: int = nn.COMMAND_PORT, data_port: int = nn.DATA_PORT,
                 multicast_group: str = nn.MULTICAST_GROUP, up_axis: str = "y",
                 zenoh_config=None, session=None, zenoh_listen: list[str] | None = None,
                 zenoh_connect: list[str] | None = None, bitstream: str | None = None,
                 echo_interval: float = 1.0, keepalive_interval: float = 1.0,
                 status_interval: float = 1.0, max_bodies_per_frame: int = 64, credentials="auto",
                 on_published: Callable[[nn.FrameOfData, int], None] | None = None):
        """``credentials``: the key poses are signed with: ``"auto"`` (the per-user file with the local
        profile, i.e. ``zenoh_config`` None or ``"loopback"``; none for a session, a zenoh.Config or another
        profile), ``None``, ``True``, a path or a ``mocap.credentials.Credentials``."""
        if up_axis not in ("y", "z"):
            raise ValueError(f"up axis must be 'y' or 'z', not {up_axis!r}")
        self.up_axis = up_axis
        self.status_interval = status_interval
        self.on_published = on_published
        self._zenoh_spec = zenoh_config
        self._zenoh_listen = zenoh_listen
        self._zenoh_connect = zenoh_connect
        self._session = session
        self._own_session = session is None
        self._publishers: dict[str, object] = {}
        self._status_pub = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._status_thread: threading.Thread | None = None
        # per-interval samples (ns) and counters
        self._latency = collections.deque(maxlen=8192)        # mid-exposure -> received
        self._processing = collections.deque(maxlen=8192)     # received -> last put returned
        self._server_latency = collections.deque(maxlen=8192)  # mid-exposure -> transmit (server)
        self._frames_in_interval = 0
        self.published = 0
        self.skipped_unnamed = 0
        self.nonfinite_poses = 0  # rigid bodies whose pose held a NaN or infinity: not published
        self.publish_errors = 0
        self.max_bodies_per_frame = max_bodies_per_frame
        self.bodies_over_cap = 0     # rigid bodies past max_bodies_per_frame in one frame: not published
        self.duplicate_bodies = 0    # a rigid-body id listed again in the same frame: not published again
        self.bodies: dict[str, dict] = {}
        self._credentials_spec = credentials
        self.credentials = None
        self._key: bytes | None = None
        self.stream_id = os.urandom(wire.STREAM_ID_SIZE)
        self._wall_minus_mono = time.time_ns() - time.monotonic_ns()
        self.client = NatNetClient(server, multicast=multicast, local_address=local_address,
                                   command_port=command_port, data_port=data_port,
                                   multicast_group=multicast_group, bitstream=bitstream,
                                   keepalive_interval=keepalive_interval,
                                   echo_interval=echo_interval, on_frame=self._on_frame)
        self.last_status: dict | None = None

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> "Bridge":
        import zenoh

        from mocap.zenoh_config import AUTO, bridge_spec, load_config, resolve_credentials

        spec = self._zenoh_spec
        if self._session is None and not isinstance(spec, zenoh.Config):
            spec = bridge_spec(spec)
            self.credentials = resolve_credentials(spec, self._credentials_spec)
        elif self._credentials_spec != AUTO:
            self.credentials = resolve_credentials(None, self._credentials_spec)
        self._key = None if self.credentials is None else self.credentials.pose_key
        if self._session is None:
            cfg = spec if isinstance(spec, zenoh.Config) else load_config(
                spec, listen=self._zenoh_listen, connect=self._zenoh_connect, credentials=self.credentials)
            try:
                self._session = zenoh.open(cfg)
            except Exception as exc:       # zenoh.ZError: most often the listening port is taken
                try:
                    listen = json.loads(cfg.get_json("listen/endpoints"))
                except Exception:
                    listen = "?"
                raise RuntimeError(f"cannot open the Zenoh session (listening on {listen}): {exc}. If another "
                                   "program holds that endpoint the bridge will not share it: stop that "
                                   "program, or give another endpoint with --zenoh-listen (see SECURITY.md)"
                                   ) from exc
            self._own_session = True
        try:
            self._status_pub = self._session.declare_publisher(
                wire.STATUS_KEY, congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA)
            self._stop.clear()
            self.client.start()
        except Exception:
            if self._own_session:
                self._session.close()
                self._session = None
            raise
        self._status_thread = threading.Thread(target=self._status_loop, name="mocap-status", daemon=True)
        self._status_thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.client.stop()
        if self._status_thread is not None:
            self._status_thread.join(timeout=2.0)
            self._status_thread = None
        with self._lock:
            for pub in self._publishers.values():
                try:
                    pub.undeclare()
                except Exception:
                    pass
            self._publishers.clear()
        if self._status_pub is not None:
            try:
                self._status_pub.undeclare()
            except Exception:
                pass
            self._status_pub = None
        if self._own_session and self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def session(self):
        return self._session

    # -- per frame (the client's receive thread) -------------------------------------------

    def _publisher(self, name: str):
        pub = self._publishers.get(name)
        if pub is None:
            import zenoh

            with self._lock:
                pub = self._session.declare_publisher(
                    wire.pose_key(name), congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.REAL_TIME, express=True)
                self._publishers[name] = pub
        return pub

    def _on_frame(self, frame: nn.FrameOfData, received_ns: int) -> None:
        client = self.client
        names = client.names
        capture_mono, synced = client.capture_time_local_ns(frame, received_ns)
        capture_wall = capture_mono + self._wall_minus_mono
        base_flags = (wire.FLAG_FROM_YUP if self.up_axis == "y" else 0) | (wire.FLAG_CLOCK_SYNCED if synced else 0)
        up = self.up_axis
        key, sid = self._key, self.stream_id
        bodies = frame.rigid_bodies
        if len(bodies) > self.max_bodies_per_frame:
            self.bodies_over_cap += len(bodies) - self.max_bodies_per_frame
            bodies = bodies[:self.max_bodies_per_frame]
        seen = set()
        for rb in bodies:
            if rb.id in seen:
                self.duplicate_bodies += 1
                continue
            seen.add(rb.id)
            name = names.get(rb.id)
            if name is None:
                self.skipped_unnamed += 1
                continue
            pos, quat = to_world(rb.position, rb.orientation, up)
            flags = base_flags | (wire.FLAG_TRACKING_VALID if rb.params & 1 else 0)
            try:
                payload = wire.encode_pose(wire.Pose(name, rb.id, frame.frame_number, capture_wall, pos, quat, flags))
            except wire.WireError:  # a NaN pose is counted and skipped: the flight sees tracking lost, not NaN
                self.nonfinite_poses += 1
                continue
            try:
                kexpr = wire.pose_key(name)
                self._publisher(name).put(payload, attachment=wire.attachment(sid, kexpr, payload, key))
                self.published += 1
            except Exception as exc:
                self.publish_errors += 1
                log.warning("publish %s: %s", name, exc)
            self.bodies[name] = {"id": rb.id, "tracking_valid": bool(rb.params & 1),
                                 "frame": frame.frame_number}
        done = time.monotonic_ns()
        self._frames_in_interval += 1
        self._processing.append(done - received_ns)
        if synced:
            self._latency.append(received_ns - capture_mono)
        info = client.server_info
        if info and info.clock_frequency and frame.stamp_transmit >= frame.stamp_camera_mid_exposure > 0:
            self._server_latency.append((frame.stamp_transmit - frame.stamp_camera_mid_exposure)
                                        * 1_000_000_000 // info.clock_frequency)
        if self.on_published is not None:
            self.on_published(frame, received_ns)

    # -- health --------------------------------------------------------------------------------

    def status(self, interval_s: float | None = None) -> dict:
        """Health since the last call (frame rate, latencies in ms) and totals."""
        def stats_ms(dq):
            vals = []
            while dq:
                vals.append(dq.popleft())
            vals.sort()
            if not vals:
                return None
            return {"p50": _percentile(vals, 0.5) / 1e6, "p99": _percentile(vals, 0.99) / 1e6,
                    "max": vals[-1] / 1e6, "n": len(vals)}

        c = self.client
        st = c.stats
        frames = self._frames_in_interval
        self._frames_in_interval = 0
        info = c.server_info
        return {
            "time_ns": time.time_ns(),
            "connected": info is not None,
            "server": c.server,
            "multicast": c.multicast,
            "application": None if info is None else f"{info.application} {'.'.join(map(str, info.application_version))}",
            "bitstream": None if c.version is None else "%d.%d" % c.version,
            "up_axis": self.up_axis,
            "frame_rate": None if not interval_s else frames / interval_s,
            "latency_ms": stats_ms(self._latency),
            "server_latency_ms": stats_ms(self._server_latency),
            "processing_ms": stats_ms(self._processing),
            "clock_synced": c.clock.synced,
            "echo_rtt_ms": None if c.clock.rtt_ns is None else c.clock.rtt_ns / 1e6,
            "datagrams": st.datagrams,
            "frames": st.frames,
            "dropped_frames": st.dropped_frames,
            "malformed_datagrams": st.malformed,
            "unexpected_datagrams": st.unexpected,
            "foreign_datagrams": st.foreign,
            "last_foreign": st.last_foreign,
            "unsolicited_models": st.unsolicited,
            "out_of_order": st.out_of_order,
            "bodies_over_cap": self.bodies_over_cap,
            "duplicate_bodies": self.duplicate_bodies,
            "signed": self._key is not None,
            "last_error": st.last_error,
            "published": self.published,
            "publish_errors": self.publish_errors,
            "skipped_unnamed": self.skipped_unnamed,
            "nonfinite_poses": self.nonfinite_poses,
            "bodies": dict(self.bodies),
            "last_frame": c.last_frame_number,
        }

    def _status_loop(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.status_interval):
            now = time.monotonic()
            status = self.status(now - last)
            last = now
            self.last_status = status
            try:
                if self._status_pub is not None:
                    payload = wire.encode_status(status)
                    self._status_pub.put(payload, attachment=wire.attachment(
                        self.stream_id, wire.STATUS_KEY, payload, self._key))
            except Exception as exc:
                log.warning("status publish: %s", exc)


# --- command line ------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, help="Motive's address (its command port gets NAT_CONNECT)")
    parser.add_argument("--multicast", action="store_true",
                        help="receive frames on the multicast group (Motive's 'Multicast' transmission)")
    parser.add_argument("--zenoh", default=None, metavar="CONFIG",
                        help="Zenoh config: loopback (default: listen on 127.0.0.1:7447, log in with the "
                             "per-user credentials file, sign poses), production-bridge, or a .json5 path")
    parser.add_argument("--up-axis", choices=("y", "z"), default="y",
                        help="the up axis Motive streams (its Streaming > Up Axis setting; default y)")
    parser.add_argument("--local-address", default="",
                        help="local address to bind and join multicast on (default: the one routing to --server)")
    parser.add_argument("--command-port", type=int, default=nn.COMMAND_PORT, help="Motive's command port")
    parser.add_argument("--data-port", type=int, default=nn.DATA_PORT, help="multicast data port")
    parser.add_argument("--multicast-group", default=nn.MULTICAST_GROUP)
    parser.add_argument("--bitstream", default=None, help="ask Motive (unicast, 4.0+) for this bitstream, e.g. 4.1")
    parser.add_argument("--echo-interval", type=float, default=1.0,
                        help="seconds between clock-sync echoes (0: off; latency is then server-side only)")
    parser.add_argument("--status-interval", type=float, default=1.0)
    parser.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                        help="override the config's Zenoh listen endpoints (repeatable; 'none': no listener)")
    parser.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                        help="override the config's Zenoh connect endpoints (repeatable; 'none': connect nowhere)")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: run until Ctrl-C)")
    parser.add_argument("--quiet", action="store_true", help="do not print the status line")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    def endpoints(values):
        return None if values is None else [v for v in values if v != "none"]

    try:
        bridge = Bridge(args.server, multicast=args.multicast, local_address=args.local_address,
                        command_port=args.command_port, data_port=args.data_port,
                        multicast_group=args.multicast_group, up_axis=args.up_axis,
                        zenoh_config=args.zenoh, zenoh_listen=endpoints(args.zenoh_listen),
                        zenoh_connect=endpoints(args.zenoh_connect), bitstream=args.bitstream,
                        echo_interval=args.echo_interval, status_interval=args.status_interval)
        bridge.start()
    except Exception as exc:       # OSError (sockets, files), ValueError, zenoh.ZError
        print(f"bridge: cannot start: {exc}")
        return 1
    stop = threading.Event()

    def _sig(*_):
        stop.set()

    old = signal.signal(signal.SIGINT, _sig)
    signal.signal(signal.SIGTERM, _sig)
    t_end = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        while not stop.wait(max(args.status_interval, 0.2)):
            s = bridge.last_status
            if s is not None and not args.quiet:
                lat = s["latency_ms"] or s["server_latency_ms"] or {}
                print(f"[bridge] connected={s['connected']} bitstream={s['bitstream']} "
                      f"rate={s['frame_rate'] or 0:.1f}Hz latency_p50={lat.get('p50', float('nan')):.2f}ms "
                      f"dropped={s['dropped_frames']} malformed={s['malformed_datagrams']} "
                      f"foreign={s['foreign_datagrams']} bodies={sorted(s['bodies'])}", flush=True)
            if t_end is not None and time.monotonic() >= t_end:
                break
    finally:
        signal.signal(signal.SIGINT, old)
        bridge.stop()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mocap", description="bridge OptiTrack NatNet to Zenoh poses")
    add_arguments(parser)
    return run(parser.parse_args(argv))
