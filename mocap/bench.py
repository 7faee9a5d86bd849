"""Benchmarks and the fuzz command for mocap. Prints its figures.

    python -m mocap.bench parse     # parse cost per frame: ours vs the `natnet` PyPI package
    python -m mocap.bench latency   # bridge added latency, datagram received -> Zenoh subscriber, 240 Hz
    python -m mocap.bench fuzz      # >= 1,000,000 mutated datagrams through the parser
    python -m mocap.bench all

Only mocap and eclipse-zenoh are needed (the latency bench plays a minimal
Motive itself with mocap's packer), so it also runs on the Motive PC.
"""

from __future__ import annotations

import argparse
import random
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from mocap import natnet as nn

DEFAULT_CAPTURE = (Path(__file__).resolve().parents[2] / "shared" / "vectors" / "natnet-3.0-motive-2.1"
                   / "raw" / "traffic.pcapng")


# --- inputs ----------------------------------------------------------------------------


def capture_frames(path: Path = DEFAULT_CAPTURE) -> list[bytes]:
    from mocap.pcapng import udp_datagrams

    return [d.payload for d in udp_datagrams(path) if nn.message_id(d.payload) == nn.NAT_FRAMEOFDATA]


def capture_datagrams(path: Path = DEFAULT_CAPTURE) -> list[bytes]:
    from mocap.pcapng import udp_datagrams

    return [d.payload for d in udp_datagrams(path)]


def synthetic_frame(n_bodies: int, frame_number: int = 1, labeled: int = 0) -> nn.FrameOfData:
    rbs = tuple(nn.RigidBody(i + 1, (0.1 * i, 1.0, -0.5), (0.0, 0.38268343, 0.0, 0.92387953), 0.0003, 1)
                for i in range(n_bodies))
    lms = tuple(nn.LabeledMarker(((i % n_bodies + 1) << 16) | (i + 1), (0.1 * i, 1.0, -0.4), 0.014, 2, 0.0001)
                for i in range(labeled))
    return nn.FrameOfData(frame_number=frame_number, rigid_bodies=rbs, labeled_markers=lms, timestamp=12.5,
                          stamp_camera_mid_exposure=10_000, stamp_data_received=20_000, stamp_transmit=30_000,
                          precision_timestamp_secs=1_765_000_000, precision_timestamp_frac_secs=123_456,
                          params=frame_number % 4)


def synthetic_model_definitions(n_bodies: int) -> nn.ModelDefinitions:
    return nn.ModelDefinitions(
        rigid_bodies=tuple(nn.RigidBodyDescription(f"body{i + 1}", i + 1, -1, (0.0, 0.0, 0.0),
                                                   (nn.RigidBodyMarker((0.05, 0.0, 0.0), 0, "m1"),))
                           for i in range(n_bodies)),
        marker_sets=(nn.MarkerSetDescription("all", ("m1", "m2")),))


# --- parse cost ---------------------------------------------------------------------------


def time_per_call(fn, items, min_time: float = 0.5, repeats: int = 5) -> tuple[float, float]:
    """(best, median) seconds per item over ``repeats`` passes of at least ``min_time``."""
    loops = 1
    while True:
        t = time.perf_counter()
        for _ in range(loops):
            for it in items:
                fn(it)
        dt = time.perf_counter() - t
        if dt >= min_time / repeats:
            break
        loops *= 2
    per = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(loops):
            for it in items:
                fn(it)
        per.append((time.perf_counter() - t) / (loops * len(items)))
    return min(per), statistics.median(per)


def natnet_pkg_parser():
    """A callable parsing one datagram with the `natnet` PyPI package, or None and why."""
    try:
        import natnet as pkg
        from natnet.packet_buffer import PacketBuffer
    except Exception as exc:  # not installed
        return None, f"not importable: {exc}"
    version = getattr(pkg, "__version__", None)
    if version is None:
        try:
            from importlib.metadata import version as v

            version = v("natnet")
        except Exception:
            version = "?"

    def parse_with(v):
        pv = pkg.Version(*v)

        def parse(data):
            buf = PacketBuffer(data)
            buf.pointer = 4
            return pkg.DataFrame.read_from_buffer(buf, pv)
        return parse
    return (parse_with, version), None


def misreading(parse, frames: list[bytes], v: tuple) -> str | None:
    """How another parser misreads these frames against mocap.natnet's reading (None: it reads them alike)."""
    for d in frames:
        try:
            got = parse(d)
        except Exception as exc:
            return f"raises {type(exc).__name__}: {exc}"
        want = nn.parse_frame(d, v)
        g = [(r.id_num, tuple(r.pos), tuple(r.rot)) for r in got.rigid_bodies]
        w = [(r.id, r.position, r.orientation) for r in want.rigid_bodies]
        if g != w:
            return "decodes different rigid bodies (misreads this bitstream)"
        sfx = got.suffix
        if (sfx.stamp_transmit, sfx.param & 0xFFFF, sfx.tracked_models_changed) != \
                (want.stamp_transmit, want.params & 0xFFFF, want.tracked_models_changed):
            return (f"misreads the frame suffix: params {sfx.param} / models changed "
                    f"{sfx.tracked_models_changed}, sent {want.params} / {want.tracked_models_changed}")
    return None


def bench_parse(capture: Path = DEFAULT_CAPTURE, min_time: float = 1.0) -> list[str]:
    lines = ["== parse cost per frame (CPython %s; best / median of 5 passes)" % sys.version.split()[0]]
    sets: list[tuple[str, tuple, list[bytes]]] = []
    if capture.is_file():
        sets.append(("real capture, Motive 2.1, bitstream 3.0 (1 body, 5 unlabeled + 6 labeled markers)",
                     (3, 0), capture_frames(capture)))
    else:
        lines.append(f"(no capture at {capture}: synthetic frames only)")
    for v in ((3, 0), (4, 1)):
        for n in (2, 5):
            sets.append((f"synthetic, bitstream {v[0]}.{v[1]}, {n} rigid bodies, {2 * n} labeled markers", v,
                         [nn.pack_frame(synthetic_frame(n, i, 2 * n), v) for i in range(64)]))
    other, why = natnet_pkg_parser()
    for label, v, frames in sets:
        ours = lambda d, v=v: nn.parse_frame(d, v)  # noqa: E731
        best, med = time_per_call(ours, frames, min_time)
        lines.append(f"{label}: {len(frames)} frames")
        lines.append(f"  ours (mocap.natnet.parse_frame):   {best * 1e6:7.2f} us best, {med * 1e6:7.2f} us median")
        if other is None:
            lines.append(f"  natnet (PyPI): {why}")
            continue
        parse_with, version = other
        theirs = parse_with(v)
        problem = misreading(theirs, frames, v)  # checked before it is timed
        if problem:
            lines.append(f"  natnet {version} (PyPI): cannot parse these frames: {problem}")
            continue
        best2, med2 = time_per_call(theirs, frames, min_time)
        lines.append(f"  natnet {version} (PyPI):              {best2 * 1e6:7.2f} us best, {med2 * 1e6:7.2f} us median"
                     f"   ({med2 / med:.1f}x ours)")
    return lines


# --- bridge latency --------------------------------------------------------------------------


class _MiniMotive:
    """Just enough Motive for the latency bench: answers connect, model definitions
    and echo on a command socket, streams frames of ``n_bodies`` at ``rate_hz``."""

    def __init__(self, address: str, rate_hz: float, n_bodies: int, version=(3, 0)):
        self.rate_hz, self.n_bodies, self.version = rate_hz, n_bodies, version
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((address, 0))
        self.sock.settimeout(0.02)
        self.client = None
        self.sent = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._cmd, daemon=True), threading.Thread(target=self._stream, daemon=True)]

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def start(self):
        for t in self._threads:
            t.start()
        return self

    def stop(self):
        self._stop.set()
        for t in self._threads:
            t.join(2)
        self.sock.close()

    @staticmethod
    def ticks() -> int:
        return time.monotonic_ns() // 100          # 10 MHz

    def _cmd(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except (socket.timeout, OSError):
                continue
            try:
                msg = nn.parse(data, self.version)
            except nn.NatNetError:
                continue
            if isinstance(msg, nn.Connect):
                self.client = addr
                self.sock.sendto(nn.pack_server_info(nn.ServerInfo(
                    "Motive", (3, 1, 0, 0), (*self.version, 0, 0), 10_000_000, 1511, False, nn.MULTICAST_GROUP)), addr)
            elif isinstance(msg, nn.RequestModelDefinitions):
                self.sock.sendto(nn.pack_model_definitions(synthetic_model_definitions(self.n_bodies), self.version), addr)
            elif isinstance(msg, nn.EchoRequest):
                self.sock.sendto(nn.pack_echo_response(msg.client_stamp, self.ticks()), addr)

    def _stream(self):
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        fn = 0
        while not self._stop.is_set():
            nxt += period
            d = nxt - time.monotonic()
            if d > 0 and self._stop.wait(d):
                return
            if self.client is None:
                continue
            fn += 1
            t = self.ticks()
            frame = synthetic_frame(self.n_bodies, fn, 2 * self.n_bodies)._replace(
                stamp_camera_mid_exposure=t - 40_000, stamp_data_received=t - 10_000, stamp_transmit=t)
            try:
                self.sock.sendto(nn.pack_frame(frame, self.version), self.client)
                self.sent += 1
            except OSError:
                pass


def _free_port(address: str) -> int:
    s = socket.socket()
    s.bind((address, 0))
    p = s.getsockname()[1]
    s.close()
    return p


def _subscriber_main(argv) -> int:
    """Child process: subscribe to body1's pose, print 'frame monotonic_ns' per sample."""
    import zenoh

    from mocap import wire
    from mocap.zenoh_config import load_config

    endpoint, seconds = argv[0], float(argv[1])
    session = zenoh.open(load_config(None, listen=[], connect=[endpoint]))
    out = []

    def cb(sample):
        t = time.monotonic_ns()
        out.append((wire.decode_pose(sample.payload.to_bytes()).frame_number, t))

    sub = session.declare_subscriber(wire.pose_key("body1"), cb)
    print("ready", flush=True)
    time.sleep(seconds)
    sub.undeclare()
    session.close()
    sys.stdout.write("".join(f"{f} {t}\n" for f, t in out))
    return 0


def _motive_main(argv) -> int:
    """Child process: the minimal Motive, until stdin closes."""
    address, rate_hz, n_bodies = argv[0], float(argv[1]), int(argv[2])
    motive = _MiniMotive(address, rate_hz, n_bodies).start()
    print(f"port {motive.port}", flush=True)
    sys.stdin.read()
    motive.stop()
    print(f"sent {motive.sent}", flush=True)
    return 0


class _MotiveProcess:
    def __init__(self, address, rate_hz, n_bodies):
        self.proc = subprocess.Popen([sys.executable, "-m", "mocap.bench", "_motive", address, str(rate_hz),
                                      str(n_bodies)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.port = int(self.proc.stdout.readline().split()[1])
        self.sent = 0

    def stop(self):
        out, _ = self.proc.communicate(timeout=10)
        self.sent = int(out.split()[-1]) if out.strip() else 0


def bench_latency(seconds: float = 10.0, rate_hz: float = 240.0, n_bodies: int = 2,
                  separate_process: bool = True, address: str = "127.0.0.12") -> list[str]:
    """`measure_latency`'s figures as the lines `mocap.bench latency` prints."""
    m = measure_latency(seconds, rate_hz, n_bodies, separate_process, address)
    lat, warm = m["latency_ms"], m["warm_s"]
    where = ("Motive stand-in, bridge and subscriber in 3 processes" if separate_process
             else "Motive stand-in, bridge and subscriber in one process")
    lines = [f"== bridge added latency: datagram received -> Zenoh subscriber ({where})",
             f"   {rate_hz:.0f} Hz, {n_bodies} bodies, loopback TCP, {seconds:.0f} s after {warm:.0f} s warm-up"]
    if not lat:
        return lines + ["   no samples arrived"]
    lines.append(f"   samples {len(lat)}  p50 {quantile(lat, 0.5):.3f} ms  p90 {quantile(lat, 0.9):.3f} ms  "
                 f"p99 {quantile(lat, 0.99):.3f} ms  max {lat[-1]:.3f} ms")
    proc_ms = m["bridge_ms"]
    if proc_ms:
        lines.append(f"   of which in the bridge (received -> {n_bodies} puts returned): "
                     f"p50 {quantile(proc_ms, 0.5):.3f} ms  p99 {quantile(proc_ms, 0.99):.3f} ms")
    status = m["status"]
    lines.append(f"   frames sent {m['sent']}, bridge frames {status['frames']}, dropped {status['dropped_frames']}, "
                 f"malformed {status['malformed_datagrams']}")
    return lines


def quantile(ordered: list[float], p: float) -> float:
    """The p-quantile of a sorted list (nearest rank)."""
    return ordered[min(len(ordered) - 1, int(round(p * (len(ordered) - 1))))]


def measure_latency(seconds: float = 10.0, rate_hz: float = 240.0, n_bodies: int = 2,
                    separate_process: bool = True, address: str = "127.0.0.12") -> dict:
    """Motive stand-in, bridge and subscriber each in their own process (as in the
    lab: Motive and the flight on other machines), or all in one with
    ``separate_process=False``. Sorted latencies (ms) datagram -> subscriber and inside the bridge."""
    import zenoh

    from mocap import wire
    from mocap.bridge import Bridge
    from mocap.zenoh_config import load_config

    endpoint = f"tcp/{address}:{_free_port(address)}"
    motive = _MotiveProcess(address, rate_hz, n_bodies) if separate_process else \
        _MiniMotive(address, rate_hz, n_bodies).start()
    received: dict[int, int] = {}
    processing: list[int] = []

    def on_published(frame, received_ns):
        received[frame.frame_number] = received_ns
        processing.append(time.monotonic_ns() - received_ns)

    bridge = Bridge(address, command_port=motive.port, local_address=address, data_port=0,
                    zenoh_listen=[endpoint], zenoh_connect=[], on_published=on_published).start()
    arrivals: list[tuple[int, int]] = []
    proc = sub = session = None
    warm = 1.0
    try:
        if separate_process:
            proc = subprocess.Popen([sys.executable, "-m", "mocap.bench", "_subscribe", endpoint, str(seconds + warm)],
                                    stdout=subprocess.PIPE, text=True)
            assert proc.stdout.readline().strip() == "ready"
        else:
            session = zenoh.open(load_config(None, listen=[], connect=[endpoint]))
            sub = session.declare_subscriber(
                wire.pose_key("body1"),
                lambda s: arrivals.append((wire.decode_pose(s.payload.to_bytes()).frame_number, time.monotonic_ns())))
        time.sleep(seconds + warm)
        if proc is not None:
            out, _ = proc.communicate(timeout=30)
            arrivals = [tuple(map(int, line.split())) for line in out.splitlines() if line.strip()]
    finally:
        if sub is not None:
            sub.undeclare()
        if session is not None:
            session.close()
        status = bridge.status(None)
        bridge.stop()
        motive.stop()
    t_warm = min((t for _, t in arrivals), default=0) + int(warm * 1e9)
    lat = sorted((t - received[f]) / 1e6 for f, t in arrivals if f in received and t >= t_warm)
    return {"latency_ms": lat, "bridge_ms": sorted(v / 1e6 for v in processing), "status": status,
            "sent": motive.sent, "warm_s": warm}


# --- fuzz ------------------------------------------------------------------------------------

_EXTREMES = (0, 1, -1, 2**31 - 1, -(2**31), 38, 26, 255, 65535, 2**24)


def mutate(data: bytes, rng: random.Random) -> bytes:
    """One random mutation of a datagram; the header's length is usually fixed up
    afterwards so the mutation reaches the body."""
    b = bytearray(data)
    n = len(b)
    op = rng.randrange(8)
    if op == 0 and n:
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(n)
            b[i] ^= 1 << rng.randrange(8)
    elif op == 1 and n:
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(n)] = rng.randrange(256)
    elif op == 2 and n >= 4:
        i = rng.randrange(4, n - 3) if n > 8 else 0
        struct.pack_into("<i", b, i, rng.choice(_EXTREMES))
    elif op == 3:
        del b[rng.randrange(n + 1):]
    elif op == 4:
        b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    elif op == 5 and n > 4:
        i = rng.randrange(4, n)
        del b[i:i + rng.randint(1, 40)]
    elif op == 6 and n > 4:
        i = rng.randrange(4, n)
        j = min(n, i + rng.randint(1, 40))
        b[i:i] = b[i:j]
    elif op == 7 and n > 8:
        # a count-like field: overwrite an aligned i32 with a small or huge count
        i = 4 + 4 * rng.randrange((n - 8) // 4)
        struct.pack_into("<i", b, i, rng.choice((rng.randint(-3, 300), rng.randint(2**20, 2**31 - 1))))
    if len(b) >= 4 and rng.random() < 0.85:
        struct.pack_into("<H", b, 2, (len(b) - 4) & 0xFFFF)
    return bytes(b)


def fuzz_seeds(capture: Path = DEFAULT_CAPTURE) -> list[tuple[bytes, tuple]]:
    seeds: list[tuple[bytes, tuple]] = []
    if capture.is_file():
        seeds += [(d, (3, 0)) for d in capture_datagrams(capture)[::5]]
    for v in ((3, 0), (4, 0), (4, 1), (4, 2)):
        fr = synthetic_frame(3, 7, 4)._replace(
            marker_sets=(nn.MarkerSet("all", ((1.0, 2.0, 3.0),)),),
            unlabeled_markers=((0.5, 0.5, 0.5),),
            skeletons=(nn.Skeleton(1, synthetic_frame(2).rigid_bodies),),
            force_plates=(nn.AnalogDevice(1, ((1.0, 2.0), (3.0,))),),
            devices=(nn.AnalogDevice(2, ((4.0,),)),))
        if v >= (4, 1):
            fr = fr._replace(assets=(nn.Asset(3, synthetic_frame(1).rigid_bodies, synthetic_frame(1, labeled=2).labeled_markers),))
        seeds.append((nn.pack_frame(fr, v), v))
        seeds.append((nn.pack_model_definitions(synthetic_model_definitions(3), v), v))
    seeds.append((nn.pack_server_info(nn.ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, True,
                                                    nn.MULTICAST_GROUP)), (4, 1)))
    seeds.append((nn.pack_echo_response(1, 2), (3, 0)))
    return seeds


def fuzz(count: int, seed: int = 0, capture: Path = DEFAULT_CAPTURE) -> dict:
    """Parse ``count`` mutated datagrams; any exception other than NatNetError is
    collected (with the datagram) and fails the run."""
    rng = random.Random(seed)
    seeds = fuzz_seeds(capture)
    versions = ((3, 0), (4, 0), (4, 1), (4, 2))
    ok = rejected = 0
    failures: list[tuple[bytes, tuple, str]] = []
    parse = nn.parse
    NatNetError = nn.NatNetError
    t = time.perf_counter()
    for i in range(count):
        data, v = seeds[rng.randrange(len(seeds))]
        if rng.random() < 0.1:
            v = versions[rng.randrange(4)]
        m = mutate(data, rng)
        try:
            parse(m, v)
            ok += 1
        except NatNetError:
            rejected += 1
        except Exception as exc:           # the one thing that must never happen
            failures.append((m, v, f"{type(exc).__name__}: {exc}"))
            if len(failures) >= 20:
                break
    dt = time.perf_counter() - t
    return {"count": ok + rejected + len(failures), "parsed": ok, "rejected": rejected, "failures": failures,
            "seconds": dt, "rate": (ok + rejected + len(failures)) / dt if dt else 0.0}


def bench_fuzz(count: int, seed: int) -> tuple[list[str], bool]:
    r = fuzz(count, seed)
    lines = [f"== fuzz: {r['count']:,} mutated datagrams (seed {seed}) in {r['seconds']:.1f} s "
             f"= {r['rate']:,.0f} per s",
             f"   parsed {r['parsed']:,}, rejected with NatNetError {r['rejected']:,}, other errors {len(r['failures'])}"]
    for m, v, err in r["failures"][:5]:
        lines.append(f"   FAIL v{v[0]}.{v[1]} {err}: {m.hex()}")
    return lines, not r["failures"]


# --- command line ----------------------------------------------------------------------------


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "_subscribe":
        return _subscriber_main(argv[1:])
    if argv and argv[0] == "_motive":
        return _motive_main(argv[1:])
    p = argparse.ArgumentParser(prog="python -m mocap.bench", description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("parse", "latency", "fuzz", "all"))
    p.add_argument("--capture", type=Path, default=DEFAULT_CAPTURE, help="pcapng of real Motive traffic")
    p.add_argument("--seconds", type=float, default=10.0, help="latency: measuring time")
    p.add_argument("--rate", type=float, default=240.0, help="latency: frames per second")
    p.add_argument("--bodies", type=int, default=2, help="latency: rigid bodies per frame")
    p.add_argument("--same-process", action="store_true", help="latency: subscriber in the bridge's process")
    p.add_argument("--count", type=int, default=1_000_000, help="fuzz: mutated datagrams")
    p.add_argument("--seed", type=int, default=0, help="fuzz: random seed")
    a = p.parse_args(argv)
    print("note: timings on a shared machine are noisy; compare figures from the same run")
    ok = True
    if a.what in ("parse", "all"):
        print("\n".join(bench_parse(a.capture)), flush=True)
    if a.what in ("latency", "all"):
        print("\n".join(bench_latency(a.seconds, a.rate, a.bodies, not a.same_process)), flush=True)
    if a.what in ("fuzz", "all"):
        lines, ok = bench_fuzz(a.count, a.seed)
        print("\n".join(lines), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
