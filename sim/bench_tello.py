"""Benchmark of the mock Tello's video as djitellopy sees it; prints its figures.

    python -m sim.bench_tello [--seconds 10] [--fps 30] [--video-size 960x720] [--render-size 320x240]

The mock (twin + mock Tello) runs in a child process, so that its CPU can be
measured alone (user + system time of that process over the measurement
window, from /proc, divided by wall time: 1.0 = one core). Each frame the
mock sends carries a stamp, written into its top-left corner right after the
twin's render has been scaled up: 24 bits of this host's monotonic clock in
0.1 ms units plus a check byte, in 16x16 px black/white cells. This process
flies the drone with the unmodified djitellopy (connect, streamon, takeoff,
an rc yaw, 30 by default, so that the picture keeps changing) and polls
``get_frame_read().frame`` every 0.5 ms; a frame's latency is the time from
its stamp to the moment djitellopy's reader has published it as an RGB
array (encode, packetise, UDP, FFmpeg demux and decode, RGB conversion, and
up to 0.5 ms of polling). fps is the number of distinct stamps djitellopy
delivered per second.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time

STAMP_MOD = 1 << 24


def _stamp_now() -> int:
    return (time.monotonic_ns() // 100_000) % STAMP_MOD


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


# ------------------------------------------------------------------ the child: twin + mock


def serve(args: argparse.Namespace) -> int:
    from sim.mock_tello import MockConfig, MockTello
    from sim.twin import Twin
    from sim.video import embed_stamp
    from tello_npe.arena import load_arena

    def stamp(rgb, _index):
        embed_stamp(rgb, _stamp_now())

    host, port = args.serve.rsplit(":", 1)
    twin = Twin(load_arena(args.arena), seed=0)
    cfg = MockConfig(host=host, port=int(port), fps=args.fps, video_size=args.video_size,
                     render_size=args.render_size, frame_hook=stamp, encoder_threads=args.encoder_threads)
    mock = MockTello(twin, cfg).start()
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    print("ready", flush=True)
    try:
        while not done.is_set():
            done.wait(0.1)
    except KeyboardInterrupt:
        pass
    mock.close()
    twin.close()
    s = mock.stats
    print(json.dumps({"video_frames": s.video_frames, "render_s": s.render_s, "encode_s": s.encode_s,
                      "video_bytes": s.video_bytes, "video_datagrams": s.video_datagrams,
                      "bursts": s.video_bursts}), flush=True)
    return 0


# ------------------------------------------------------------------ the parent: djitellopy


def _cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime, stime


def _wait_for_ports(timeout: float = 120.0) -> None:
    """djitellopy binds UDP 8889/8890/11111 host-wide: wait while another process holds them."""
    import djitellopy.tello as dt

    if dt.threads_initialized:  # this process already holds them
        return
    from sim.ports import wait_for_djitellopy_ports

    busy = wait_for_djitellopy_ports(timeout)
    if busy:
        raise RuntimeError(f"UDP port(s) {busy} held by another process (djitellopy needs them)")


def bench(args: argparse.Namespace) -> dict:
    from djitellopy import Tello

    from sim.video import read_stamp

    Tello.LOGGER.setLevel("WARNING")
    _wait_for_ports()
    host = args.host
    cmd = [sys.executable, "-m", "sim.bench_tello", "--serve", f"{host}:9889", "--fps", str(args.fps),
           "--video-size", "x".join(map(str, args.video_size)),
           "--render-size", "x".join(map(str, args.render_size)), "--arena", args.arena,
           "--encoder-threads", str(args.encoder_threads)]
    child = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        while True:
            line = child.stdout.readline()
            if not line:
                raise RuntimeError("the mock did not start")
            if line.strip() == "ready":
                break
        tello = Tello(host=host, retry_count=1)
        tello.address = (host, 9889)
        tello.connect()
        tello.streamon()
        t_open = time.monotonic()
        reader = tello.get_frame_read()
        open_s = time.monotonic() - t_open
        tello.takeoff()
        tello.send_rc_control(0, 0, 0, args.yaw)  # clockwise yaw: the scene keeps changing

        latencies: list[float] = []
        seen: set[int] = set()
        bad = 0
        last = None
        t_end_warm = time.monotonic() + args.warmup
        while time.monotonic() < t_end_warm:
            time.sleep(0.01)
        cpu0, wall0 = _cpu_seconds(child.pid), time.monotonic()
        proc0 = time.process_time()
        keepalive = wall0
        while time.monotonic() - wall0 < args.seconds:
            frame = reader.frame
            if frame is not last:
                now = _stamp_now()
                last = frame
                v = read_stamp(frame)
                if v is None:
                    bad += 1
                elif v not in seen:
                    seen.add(v)
                    latencies.append(((now - v) % STAMP_MOD) / 10.0)
            if time.monotonic() - keepalive > 1.0:  # rc keeps the 15 s auto-land away
                tello.send_rc_control(0, 0, 0, args.yaw)
                keepalive = time.monotonic()
            time.sleep(0.0005)
        wall = time.monotonic() - wall0
        cpu = _cpu_seconds(child.pid) - cpu0
        client_cpu = time.process_time() - proc0
        tello.send_rc_control(0, 0, 0, 0)
        tello.land()
        tello.end()
        reader_shape = list(last.shape) if last is not None else None
        _release_reader()
    finally:
        child.send_signal(signal.SIGTERM)
        try:
            out, _ = child.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            child.kill()
            out, _ = child.communicate()
    stats = {}
    for line in (out or "").splitlines():
        if line.startswith("{"):
            stats = json.loads(line)
    latencies.sort()

    def pct(q):
        return latencies[min(len(latencies) - 1, int(q * len(latencies)))] if latencies else float("nan")

    frames = stats.get("video_frames") or 1
    return {
        "video": f"{args.video_size[0]}x{args.video_size[1]} at {args.fps} fps, rendered at "
                 f"{args.render_size[0]}x{args.render_size[1]}",
        "frame_shape": reader_shape,
        "open_s": round(open_s, 3),
        "frames_measured": len(latencies),
        "unreadable_stamps": bad,
        "latency_ms_p50": round(pct(0.5), 2),
        "latency_ms_p90": round(pct(0.9), 2),
        "latency_ms_p99": round(pct(0.99), 2),
        "latency_ms_max": round(latencies[-1], 2) if latencies else None,
        "fps_delivered": round(len(latencies) / wall, 2),
        "mock_cpu_cores": round(cpu / wall, 3),
        "client_cpu_cores": round(client_cpu / wall, 3),
        "render_ms_per_frame": round(1000 * stats.get("render_s", 0) / frames, 2),
        "encode_ms_per_frame": round(1000 * stats.get("encode_s", 0) / frames, 2),
        "kbytes_per_frame": round(stats.get("video_bytes", 0) / frames / 1000, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


def _release_reader() -> None:
    """djitellopy's reader blocks once the stream stops; feed it frames so that it closes."""
    import socket
    import threading as th

    import numpy as np
    from djitellopy.tello import BackgroundFrameRead

    from sim.video import H264Encoder, packetise

    readers = [t for t in th.enumerate() if isinstance(getattr(getattr(t, "_target", None), "__self__", None),
                                                       BackgroundFrameRead)]
    if not readers:
        return
    enc = H264Encoder(160, 120, fps=30, gop=1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    deadline = time.monotonic() + 3
    while any(t.is_alive() for t in readers) and time.monotonic() < deadline:
        for d in packetise(enc.encode(np.zeros((120, 160, 3), np.uint8))):
            s.sendto(d, ("127.0.0.1", 11111))
        time.sleep(0.03)
    s.close()
    enc.close()


def parse_arguments(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="tello-npe bench tello", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measurement window")
    ap.add_argument("--warmup", type=float, default=2.0, help="seconds after takeoff before measuring")
    ap.add_argument("--fps", type=int, default=30, help="the mock's video frame rate")
    ap.add_argument("--video-size", type=_size, default=(960, 720), help="video sent, WxH")
    ap.add_argument("--render-size", type=_size, default=(320, 240), help="size the twin renders at, WxH")
    ap.add_argument("--encoder-threads", type=int, default=1, help="x264 threads in the mock")
    ap.add_argument("--arena", default="lab", help="arena name or .toml")
    ap.add_argument("--yaw", type=int, default=30, help="rc yaw (clockwise) while measuring, -100..100")
    ap.add_argument("--host", default="127.0.0.5", help="the mock's address (127.0.0.2-9)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--serve", default=None, help=argparse.SUPPRESS)  # internal: run the mock child
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_arguments(argv)
    if args.serve:
        return serve(args)
    r = bench(args)
    if args.json:
        print(json.dumps(r))
    else:
        for k, v in r.items():
            print(f"{k:22s} {v}")
    ok = r["latency_ms_p50"] <= 15 and r["fps_delivered"] >= 29 and r["mock_cpu_cores"] < 1.0
    print("targets (p50 <= 15 ms, 30 fps, mock < 1 core):", "met" if ok else "NOT met")
    return 0


if __name__ == "__main__":
    sys.exit(main())
