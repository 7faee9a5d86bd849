"""`tello-npe twin`: the PyBullet twin of an arena with a mock Tello (and a simulated Motive).

    tello-npe twin --arena lab [--tello 127.0.0.2:9889] [--faults PROFILE] [--motive]
                   [--surprise N] [--camera camera.toml] [--video-latency S] [--video-jitter S]

runs until Ctrl-C (or ``--duration``) and prints how to point djitellopy at
the mock. A user's own djitellopy script then flies the twin unchanged, apart
from the two lines that say where the drone is. ``--surprise N`` adds N boxes
the arena file does not have (sim.surprise.surprise_layout), ``--camera`` renders
with a measured camera, ``--video-latency``/``--video-jitter`` delay the
picture as the real Tello's link does (docs/mock_tello.md).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time

from sim.mock_tello import DEFAULT_HOST, DEFAULT_PORT, RIG_VIDEO_JITTER_S, RIG_VIDEO_LATENCY_S


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host:
        host, port = text, str(DEFAULT_PORT)
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--tello {text!r}: the port must be a number") from None
    if not host.startswith("127."):
        raise argparse.ArgumentTypeError(f"--tello {text!r}: the mock listens on loopback (127.x.x.x) only")
    if p in (8889, 8890, 11111):
        raise argparse.ArgumentTypeError(
            f"--tello {text!r}: port {p} is one djitellopy binds on all interfaces; use another (9889)")
    return host, p


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 320x240") from None
    if w <= 0 or h <= 0 or w % 2 or h % 2:
        raise argparse.ArgumentTypeError(f"size {text!r}: width and height must be positive and even")
    return w, h


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected seconds, e.g. 0.16") from None
    if not 0.0 <= v <= 10.0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be within 0..10 s")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 0")
    return v


def add_video_delay_arguments(parser: argparse.ArgumentParser, prefix: str = "") -> None:
    """--video-latency and --video-jitter (also `fly --sim`'s)."""
    parser.add_argument("--video-latency", type=_seconds, default=RIG_VIDEO_LATENCY_S, metavar="S",
                        help=f"{prefix}the picture reaches the client this late (default {RIG_VIDEO_LATENCY_S:g} s: "
                             "the real Tello's reported ~0.17 s less the ~0.01 s of the mock's own path; "
                             "docs/mock_tello.md)")
    parser.add_argument("--video-jitter", type=_seconds, default=RIG_VIDEO_JITTER_S, metavar="S",
                        help=f"{prefix}plus a uniform 0..S per frame (default {RIG_VIDEO_JITTER_S:g} s)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arena", default="lab", help="arena name (simple, complex, lab) or a .toml path")
    parser.add_argument("--seed", type=int, default=0, help="seed for the layout and the faults")
    parser.add_argument("--goal", default=None, help="goal name (default: the arena's first)")
    parser.add_argument("--tello", type=_address, default=(DEFAULT_HOST, DEFAULT_PORT), metavar="HOST:PORT",
                        help=f"where the mock Tello listens (default {DEFAULT_HOST}:{DEFAULT_PORT})")
    parser.add_argument("--faults", default=None, metavar="PROFILE",
                        help="fault profile: a built-in name (none, lossy, laggy, video-freeze, low-battery, "
                             "link-loss, refuse-takeoff) or a .toml/.json file")
    parser.add_argument("--video-size", type=_size, default=(960, 720), metavar="WxH", help="video sent")
    parser.add_argument("--render-size", type=_size, default=(320, 240), metavar="WxH",
                        help="size the twin renders at, scaled up to --video-size")
    parser.add_argument("--fps", type=int, default=30, help="video frame rate")
    parser.add_argument("--auto-land", type=float, default=15.0, metavar="S",
                        help="land after this long without a command (0: never)")
    parser.add_argument("--duration", type=float, default=0.0, metavar="S", help="stop after S seconds (0: Ctrl-C)")
    parser.add_argument("--verbose", "-v", action="store_true", help="log every mock event")
    parser.add_argument("--surprise", type=_count, default=0, metavar="N",
                        help="add N boxes the arena file does not have, near the line from start to goal")
    parser.add_argument("--camera", default=None, metavar="FILE",
                        help="camera.toml the twin renders with (tello-npe camera calibrate); default the twin's")
    add_video_delay_arguments(parser)
    # --- simulated Motive (sim/motive.py) -------------------------------------------------
    try:
        from sim.motive import add_motive_arguments
    except ImportError:  # pragma: no cover - the Motive is optional
        parser.add_argument("--motive", action="store_true", help="(sim/motive.py not available)")
    else:
        add_motive_arguments(parser)


def usage_text(host: str, port: int) -> str:
    return (
        f"Point djitellopy at it (djitellopy always sends to port 8889, so set the address after construction):\n"
        f"    from djitellopy import Tello\n"
        f"    tello = Tello(host=\"{host}\", retry_count=1)\n"
        f"    tello.address = (\"{host}\", {port})\n"
        f"    tello.connect()\n"
        f"Give the host as the exact IP \"{host}\" (djitellopy keeps only replies from that string). "
        f"One djitellopy process per host at a time: it binds UDP 8889, 8890 and 11111 on all interfaces.")


def run(args: argparse.Namespace) -> int:
    from sim.mock_tello import MockConfig
    from sim.rig import Rig, RigError, RigSpec

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("sim.mock_tello").setLevel(logging.INFO)  # events (takeoff, auto-land, ...) are useful
    host, port = args.tello
    motive_factory = None
    if getattr(args, "motive", False):
        from sim.motive import motive_from_args

        def motive_factory(poses, fault_section):
            return motive_from_args(args, poses, fault_section=fault_section)

    mock = MockConfig(host=host, port=port, video_size=tuple(args.video_size), render_size=tuple(args.render_size),
                      fps=args.fps, auto_land_s=args.auto_land, video_latency_s=args.video_latency,
                      video_jitter_s=args.video_jitter)
    spec = RigSpec(arena=args.arena, seed=args.seed, goal=args.goal, faults=args.faults, surprise=args.surprise,
                   camera=args.camera, mock=mock, motive=motive_factory)
    try:
        rig = Rig(spec)
    except (RigError, ValueError, OSError) as e:
        print(f"tello-npe twin: {e}", file=sys.stderr)
        return 2 if isinstance(e, ValueError) else 1
    arena, profile, camera, surprise, motive = rig.arena, rig.profile, rig.camera, rig.surprise, rig.motive
    config, mock = rig.mock.config, rig.mock
    try:
        done = threading.Event()
        # Ctrl-C and SIGTERM stop the same way, from before the "Ctrl-C stops" line on. SIGINT gets its own
        # handler because a process started in the background by a non-interactive shell inherits SIGINT
        # ignored, and Python then raises no KeyboardInterrupt: the launcher would never stop on Ctrl-C.
        previous = {sig: signal.signal(sig, lambda *_: done.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
        print(f"Twin of {arena.name!r} (seed {args.seed}); mock Tello on {host}:{port}; "
              f"video {config.video_size[0]}x{config.video_size[1]} at {config.fps} fps, rendered at "
              f"{config.render_size[0]}x{config.render_size[1]}, {config.video_latency_s:g} s late "
              f"(+0..{config.video_jitter_s:g} s); faults: {profile.name}"
              + (f" ({profile.description})" if profile.description else "") + ".")
        if camera is not None:
            print(f"Camera {args.camera}: {camera.diagonal_fov_deg:g} deg diagonal, pitch {camera.pitch_deg:g} deg.")
        if surprise:
            print(f"{len(surprise)} surprise obstacle(s) not in the arena file: "
                  + ", ".join(f"({o.x:.2f}, {o.y:.2f}) {o.size[0]:.2f}x{o.size[1]:.2f}x{o.size[2]:.2f} m"
                              for o in surprise) + ".")
        if motive is not None:
            ca = motive.command_address
            print(f"Simulated Motive: NatNet command port {ca[0]}:{ca[1]}, {motive.rate_hz:g} Hz, "
                  f"bitstream {'.'.join(map(str, motive.version[:2]))}, {motive.up_axis}-up.")
        print(usage_text(host, port))
        print("Ctrl-C stops." if not args.duration else f"Stopping after {args.duration:g} s.", flush=True)

        try:
            deadline = time.monotonic() + args.duration if args.duration > 0 else None
            while not done.is_set():
                if deadline is not None and time.monotonic() >= deadline:
                    break
                done.wait(0.2)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        s = mock.stats
        print(f"Stopped: {s.commands} commands ({s.rc} rc), {s.state_sent} state packets, "
              f"{s.video_frames} video frames.")
        return 0
    finally:
        for problem in rig.close():
            print(f"tello-npe twin: while stopping: {problem}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.launcher", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
