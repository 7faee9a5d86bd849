"""`fly --sim`'s stand-in for the hardware: twin, mock Tello, simulated Motive and mocap bridge, in a child
process.

The flight talks to it only through the real protocols (djitellopy over UDP
to the mock Tello, NatNet over UDP from the simulated Motive to the bridge,
Zenoh from the bridge to the flight's pose source). It runs in its own
process, as the drone and Motive are other machines: the twin's physics,
rendering and H.264 encoding then never hold the flight loop's GIL.

Protocol with the parent (`SimStack`), one JSON object per line: the child
prints `{"ready": ...}` with the addresses and the layout once everything
listens; afterwards a `report` line on its stdin answers with the twin's
ground truth (phase, crash, what it hit, position, minimum clearance and
bounds distance over the flight, what the mock saw); closing stdin or
SIGTERM stops it.

Surprise obstacles (`surprise`, `fly --sim --surprise N`): N boxes the
arena file does not have, added to the twin's layout (`surprise_layout`,
seeded by the flight's seed) so that the flight meets what its map lacks,
as a real lab does when someone leaves a box in the room. The parent hands
the flight's supervisor only the mapped obstacles (`mapped_obstacles`) and
judges clearance against everything the twin holds (`obstacles`).

The child builds the rig that `tello-npe twin` builds too (sim/rig.py), with Motive and the bridge. The parent
side (`SimStack`) imports nothing heavy; only the child imports the twin (and PyBullet).
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path


def _free_tcp_port(host: str) -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.bind((host, 0))
        return s.getsockname()[1]
    finally:
        s.close()


class SimStack:
    """Parent side: starts the child and waits until it is ready."""

    def __init__(self, arena: str, seed: int, faults: str | None, host: str = "127.0.0.20",
                 goal: str | None = None, tello_port: int = 9889, ready_timeout: float = 60.0,
                 surprise: int = 0, target: tuple[float, float] | None = None, camera: str | None = None,
                 video_latency_s: float | None = None, video_jitter_s: float | None = None):
        """`surprise`: that many unmapped boxes in the twin, near the line from the start to `target` (the
        flight's goal; default the layout's). `camera`: a camera.toml the twin renders with. `video_latency_s`,
        `video_jitter_s`: the mock Tello's video delay (None: the rig's, sim.mock_tello.RIG_VIDEO_LATENCY_S, ...)."""
        self.arena, self.seed, self.faults, self.host, self.goal = arena, seed, faults, host, goal
        self.tello_port, self.ready_timeout = tello_port, ready_timeout
        self.surprise, self.target, self.camera = int(surprise), target, camera
        self.video_latency_s, self.video_jitter_s = video_latency_s, video_jitter_s
        self.proc: subprocess.Popen | None = None
        self.info: dict = {}
        self.final: dict | None = None

    def start(self) -> "SimStack":
        cmd = [sys.executable, "-m", "sim.stack", "--arena", self.arena, "--seed", str(self.seed),
               "--host", self.host, "--tello-port", str(self.tello_port)]
        if self.faults:
            cmd += ["--faults", self.faults]
        if self.goal:
            cmd += ["--goal", self.goal]
        if self.surprise:
            cmd += ["--surprise", str(self.surprise)]
        if self.target is not None:
            cmd += [f"--target={float(self.target[0])!r},{float(self.target[1])!r}"]
        if self.camera:
            cmd += ["--camera", str(self.camera)]
        if self.video_latency_s is not None:
            cmd += ["--video-latency", repr(float(self.video_latency_s))]
        if self.video_jitter_s is not None:
            cmd += ["--video-jitter", repr(float(self.video_jitter_s))]
        root = str(Path(__file__).resolve().parents[1])
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                                     start_new_session=True)  # a Ctrl-C in the terminal is the flight's, not the drone's
        line = self._read_line(self.ready_timeout)
        if line is None or "ready" not in line:
            self.stop()
            raise RuntimeError(f"the simulated devices did not start ({line.get('error') if line else 'no answer'})")
        self.info = line["ready"]
        return self

    def _read_line(self, timeout: float) -> dict | None:
        """The next JSON object the child prints (other output, e.g. a library's banner, is skipped)."""
        out: list = []

        def read():
            while True:
                line = self.proc.stdout.readline()
                if not line:
                    return
                try:
                    obj = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(obj, dict):
                    out.append(obj)
                    return

        t = threading.Thread(target=read, daemon=True)
        t.start()
        t.join(timeout)
        return out[0] if out else None

    @property
    def tello_address(self) -> tuple[str, int]:
        host, port = self.info["tello"]
        return host, int(port)

    @property
    def zenoh_config(self) -> str:
        return "loopback"

    @property
    def zenoh_connect(self) -> list[str]:
        return list(self.info["zenoh_connect"])

    @property
    def obstacles(self):
        """Everything the twin holds (what clearance and collisions are judged against)."""
        from tello_npe.flight.summary import obstacles_from_json

        return obstacles_from_json(self.info["obstacles"])

    @property
    def surprise_obstacles(self):
        """The twin's obstacles that the arena file does not have (the last of `obstacles`)."""
        from tello_npe.flight.summary import obstacles_from_json

        return obstacles_from_json(self.info.get("surprise", []))

    @property
    def mapped_obstacles(self):
        """The twin's obstacles the arena file has (at their drawn positions): what the supervisor may know."""
        everything = self.obstacles
        return everything[: len(everything) - len(self.info.get("surprise", []))]

    @property
    def body_radius(self) -> float:
        return float(self.info["body_radius"])

    def report(self, announce: bool = False) -> dict | None:
        """The twin's ground truth now (also kept in `final`); `announce` prints it on stderr as `twin: {...}`."""
        if self.proc is None or self.proc.poll() is not None:
            return None
        time.sleep(0.5)  # let the devices take in the last datagrams sent (an emergency just before exit)
        try:
            self.proc.stdin.write("report\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            return None
        line = self._read_line(10.0)
        if line and "report" in line:
            self.final = line["report"]
            if announce:
                print("twin: " + json.dumps(self.final, sort_keys=True), file=sys.stderr, flush=True)
        return self.final

    def stop(self) -> None:
        if self.proc is None:
            return
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None


# -- the child --------------------------------------------------------------------------------------


def _child(argv: list[str]) -> int:
    import argparse
    import dataclasses
    import signal

    import numpy as np

    parser = argparse.ArgumentParser(prog="python -m sim.stack")
    parser.add_argument("--arena", default="lab")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--faults", default=None)
    parser.add_argument("--host", default="127.0.0.20")
    parser.add_argument("--tello-port", type=int, default=9889)
    parser.add_argument("--goal", default=None)
    parser.add_argument("--surprise", type=int, default=0)
    parser.add_argument("--target", default=None, help="X,Y: where the surprises' line ends (the flight's goal)")
    parser.add_argument("--camera", default=None)
    parser.add_argument("--video-latency", type=float, default=None)
    parser.add_argument("--video-jitter", type=float, default=None)
    args = parser.parse_args(argv)

    def say(obj) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    try:
        from sim.mock_tello import RIG_VIDEO_JITTER_S, RIG_VIDEO_LATENCY_S, MockConfig
        from sim.motive import MotiveFaults, SimulatedMotive
        from sim.rig import Rig, RigSpec
        from tello_npe.flight.summary import obstacles_to_json

        def motive(poses, fault_section):
            return SimulatedMotive(poses, address=args.host, command_port=0, rate_hz=120.0,
                                   faults=MotiveFaults.from_dict(fault_section))

        endpoint = f"tcp/{args.host}:{_free_tcp_port(args.host)}"
        mock = MockConfig(host=args.host, port=args.tello_port,
                          video_latency_s=RIG_VIDEO_LATENCY_S if args.video_latency is None else args.video_latency,
                          video_jitter_s=RIG_VIDEO_JITTER_S if args.video_jitter is None else args.video_jitter)
        target = tuple(float(v) for v in args.target.split(",")) if args.target else None
        from tello_npe.arena import load_arena

        # the flight's goal body; a goal of its own (X,Y) or a body the arena has no goal for: the first goal
        goal = args.goal if args.goal in load_arena(args.arena).goals else None
        rig = Rig(RigSpec(arena=args.arena, seed=args.seed, goal=goal, faults=args.faults,
                          surprise=args.surprise, target=target, camera=args.camera, mock=mock, motive=motive,
                          bridge_listen=endpoint))
    except Exception as e:
        say({"error": f"{type(e).__name__}: {e}"})
        return 1
    arena, twin, layout, lock, mock, motive = rig.arena, rig.twin, rig.layout, rig.lock, rig.mock, rig.motive
    surprise, mapped = rig.surprise, rig.mapped_count

    truth = {"min_clearance": float("inf"), "min_wall_distance": float("inf"), "max_altitude": 0.0,
             "flew": False, "crash_position": None, "crash_yaw": None}
    stop = threading.Event()

    def watch() -> None:  # ground truth while flying, sampled at 50 Hz
        while not stop.wait(0.02):
            with lock:
                st = twin.state
                if st.phase in ("flying", "taking_off", "landing"):
                    truth["flew"] = True
                    truth["min_clearance"] = min(truth["min_clearance"], twin.clearance())
                    px, py = float(st.position[0]), float(st.position[1])
                    lo, hi = arena.bounds_min, arena.bounds_max
                    wall = min(px - lo[0], hi[0] - px, py - lo[1], hi[1] - py)
                    truth["min_wall_distance"] = min(truth["min_wall_distance"], float(wall))
                    truth["max_altitude"] = max(truth["max_altitude"], float(st.position[2]))
                if st.crashed and truth["crash_position"] is None:  # where it touched (it then falls straight down)
                    truth["crash_position"] = [round(float(v), 3) for v in st.position]
                    truth["crash_yaw"] = round(float(st.yaw), 4)

    threading.Thread(target=watch, daemon=True).start()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    g = layout.goal
    say({"ready": {"tello": [args.host, args.tello_port], "zenoh_connect": [endpoint],
                   "obstacles": obstacles_to_json(layout.obstacles), "surprise": obstacles_to_json(surprise),
                   "body_radius": twin.motion.body_radius, "camera": dataclasses.asdict(twin.camera),
                   "video_size": list(mock.config.video_size), "render_size": list(mock.config.render_size),
                   "video_latency_s": mock.config.video_latency_s, "video_jitter_s": mock.config.video_jitter_s,
                   "goal": {"name": g.name, "position": list(g.position), "radius": g.radius},
                   "start": {"xy": list(layout.start_xy), "yaw": layout.start_yaw}, "seed": args.seed,
                   "faults": args.faults or "none", "motive": list(motive.command_address)}})

    def report() -> dict:
        with lock:
            st = twin.state
            gx, gy = g.position[0], g.position[1]
            out = {"phase": st.phase, "crashed": bool(st.crashed), "crash_reason": st.crash_reason,
                   "position": [round(float(v), 3) for v in st.position], "battery": round(float(st.battery), 1),
                   "goal_distance": round(float(np.hypot(st.position[0] - gx, st.position[1] - gy)), 3)}
        out.update({k: (round(v, 3) if isinstance(v, float) else v) for k, v in truth.items()})
        out["collided_with"] = None
        if st.crashed and st.crash_reason == "hit an obstacle" and truth["crash_position"] is not None:
            from tello_npe.geometry import bearing_of_nearest

            # what it hit, and where that lay from the nose: beyond half the camera's horizontal view, the
            # policy could not see it then (docs/lab-notes/blind-side-round.md)
            hit, bearing, _ = bearing_of_nearest(truth["crash_position"], truth["crash_yaw"], layout.obstacles)
            k = next(i for i, o in enumerate(layout.obstacles) if o is hit)
            degrees = math.degrees(bearing)
            out["collided_with"] = {"index": k, "surprise": k >= mapped, "kind": getattr(hit, "kind", hit.shape),
                                    "x": round(hit.x, 3), "y": round(hit.y, 3), "bearing_deg": round(degrees, 1),
                                    "in_view": twin.camera.sees_bearing(degrees)}
        out["mock"] = {"rc": mock.stats.rc, "commands": mock.stats.commands, "auto_lands": mock.stats.auto_lands,
                       "video_frames": mock.stats.video_frames, "events": [e for _, e in mock.stats.events][-20:]}
        return out

    try:
        while not stop.is_set():
            line = sys.stdin.readline()
            if not line:
                break
            if line.strip() == "report":
                say({"report": report()})
    finally:
        stop.set()
        for problem in rig.close():
            print(f"simstack: {problem}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(_child(sys.argv[1:]))
