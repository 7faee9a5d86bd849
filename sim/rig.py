"""The simulated rig, assembled in one place: the twin of an arena, the mock Tello that flies it, and on request
a simulated Motive streaming the twin's rigid bodies and the mocap bridge publishing them on Zenoh.

Both users of the rig build it here: `tello-npe twin` (sim/launcher.py, in the foreground, for a user's own
script) and `fly --sim`'s child process (sim/stack.py). What differs between them is data in `RigSpec`, so a
fix to the rig (the lock around the twin, the surprise boxes, the camera's video size, the order of closing)
reaches both.

The twin is stepped by the mock's thread and read by Motive's: both go through `Rig.lock`.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass, field
from typing import Callable

from sim.mock_tello import RIG_VIDEO_JITTER_S, RIG_VIDEO_LATENCY_S, MockConfig


class RigError(ValueError):
    """A rig that cannot be built from what it was given (one line naming the file or value)."""


MotiveFactory = Callable[[Callable[[], dict], dict], object]
"""(poses, the fault profile's [motive] table) -> an unstarted SimulatedMotive."""


@dataclass(frozen=True)
class RigSpec:
    """What to build. The mock's own settings (address, video size, latency, ...) are `mock`."""

    arena: str = "lab"
    """arena name or .toml path"""
    seed: int = 0
    """the layout's, the faults' and the video jitter's seed"""
    goal: str | None = None
    """name of the goal the layout is drawn for (None: the arena's first)"""
    faults: str | None = None
    """fault profile name or file (None: none)"""
    surprise: int = 0
    """boxes the arena file does not have, near the line from the start to `target` (sim.surprise)"""
    target: tuple[float, float] | None = None
    """where the surprises' line ends (None: the layout's goal)"""
    camera: str | None = None
    """camera.toml the twin renders with; the video then has the camera's resolution"""
    mock: MockConfig = field(default_factory=lambda: MockConfig(video_latency_s=RIG_VIDEO_LATENCY_S,
                                                               video_jitter_s=RIG_VIDEO_JITTER_S))
    """the mock Tello's settings (the rig's default delays the video as the real link does)"""
    motive: MotiveFactory | None = None
    """builds the simulated Motive (None: no Motive, and no bridge)"""
    bridge_listen: str | None = None
    """a Zenoh endpoint (tcp/HOST:PORT) the bridge listens on; None: no bridge"""


def video_config(config: MockConfig, camera) -> MockConfig:
    """The mock's video at the camera's resolution: the render keeps its width and takes the camera's aspect."""
    if camera is None:
        return config
    w, h = int(camera.width) // 2 * 2, int(camera.height) // 2 * 2  # H.264 4:2:0 needs even sizes
    rw = config.render_size[0]
    return dataclasses.replace(config, video_size=(w, h), render_size=(rw, max(2, int(round(rw * h / w / 2)) * 2)))


class Rig:
    """The assembled rig; `close()` stops everything in the reverse order of starting."""

    def __init__(self, spec: RigSpec):
        """Loads the arena, fault profile and camera, draws the layout and starts the devices.
        Raises RigError for what the user gave (arena, profile, camera, surprise), OSError for a taken port."""
        from sim.faults import FaultProfileError, load_profile
        from sim.surprise import flight_layout
        from sim.twin import MotionParams, Twin
        from tello_npe.arena import ArenaError, load_arena
        from tello_npe.camera import CameraError, load_camera

        self.spec = spec
        self.lock = threading.RLock()
        self._closers: list[Callable[[], None]] = []
        try:
            self.arena = load_arena(spec.arena)
            self.profile = load_profile(spec.faults, seed=spec.seed if spec.faults else None)
            self.camera = load_camera(spec.camera) if spec.camera else None
        except (ArenaError, FaultProfileError, CameraError, OSError) as e:
            raise RigError(str(e)) from None
        self.twin = Twin(self.arena, seed=spec.seed, motion=MotionParams().varied(self.profile.drone),
                         camera=self.camera)
        self._closers.append(self.twin.close)
        if spec.goal is not None and spec.goal not in self.arena.goals:
            self.twin.close()
            raise RigError(f"arena {self.arena.name!r} has no goal {spec.goal!r} (it has: "
                           f"{', '.join(self.arena.goals)})")
        try:
            try:  # one definition with the twin's stand-in for these flights (`tello-npe bench flight twin`)
                layout, self.surprise = flight_layout(self.arena, spec.seed, spec.goal, spec.surprise, spec.target)
            except (ArenaError, ValueError) as e:
                raise RigError(str(e)) from None
            self.layout = self.twin.reset(seed=spec.seed, layout=layout)
            self._start_devices()
        except BaseException:
            self.close()
            raise

    def _start_devices(self) -> None:
        from sim.mock_tello import MockTello

        spec = self.spec
        config = dataclasses.replace(video_config(spec.mock, self.camera), video_seed=spec.seed)
        self.mock = MockTello(self.twin, config, faults=self.profile.tello, lock=self.lock).start()
        self._closers.append(self.mock.close)
        self.motive = None
        self.bridge = None
        if spec.motive is None:
            return
        self.motive = spec.motive(self.poses, dict(self.profile.motive))
        self.motive.start()
        self._closers.append(self.motive.stop)
        if spec.bridge_listen is None:
            return
        from mocap.bridge import Bridge

        host = self.motive.command_address[0]
        self.bridge = Bridge(host, command_port=self.motive.command_address[1], up_axis=self.motive.up_axis,
                             zenoh_config="loopback", zenoh_listen=[spec.bridge_listen], zenoh_connect=[]).start()
        self._closers.append(self.bridge.stop)

    def poses(self) -> dict:
        """The twin's rigid bodies now (what Motive streams)."""
        with self.lock:
            return self.twin.rigid_body_poses()

    @property
    def mapped_count(self) -> int:
        """How many of the layout's obstacles the arena file has (the rest are the surprises, last)."""
        return len(self.layout.obstacles) - len(self.surprise)

    def close(self) -> list[str]:
        """Stops every device, newest first, and keeps going past a failing one; returns what failed."""
        problems = []
        while self._closers:
            closer = self._closers.pop()
            try:
                closer()
            except Exception as e:  # keep closing the rest
                problems.append(f"{type(e).__name__}: {e}")
        return problems

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
