"""`tello-npe fly`: fly the Tello to a goal with the exported policy, safely, and record it all.

    tello-npe fly --goal box --arena lab --model models/NAME.onnx            # the real drone
    tello-npe fly --sim --goal box --arena lab --model models/NAME.onnx      # the twin, same code path

The loop is driven by arriving camera frames, never by a fixed sleep per
step; a short watchdog wakes it when nothing arrives, so the supervisor still
decides when the video stalls. The policy decides once per its training step
(the card's `step_seconds`, over the newest frame; `--rate` sets another
rate), and the supervisor re-clamps the held command at every frame, as in a
supervised training step. The policy's episode starts at its first decision
in the air: that frame fills the image stack, as an episode's first frame
does in training. Each frame goes through the training
observation code (`tello_npe.observation`), the policy runtime, the action
mapping (`tello_npe.actions`), small P controllers holding altitude and
heading from mocap, and then the safety supervisor, which decides every
command that is sent (`tello_npe.flight.supervisor`). Everything goes to an
MCAP log in `flights/` (`tello_npe.flight.log`).

Altitude and heading hold: the training environment's own controllers
(`tello_npe.actions.body_command`, one definition for both), capped
by the supervisor's limits:

    vz       = clip(1.5 /s * (altitude - z), ±max_vertical_speed)
    yaw_rate = clip(2.0 /s * wrap(heading - yaw), ±max_yaw_rate)

The gains are not settings: a `[flight]` table that still sets `kp_altitude`
or `kp_heading` is refused, since the policy would fly a loop it was not
trained in. The heading held is the yaw at the end of the takeoff unless
`heading_deg` is set.

Every way out lands: the supervisor lands on a first SIGINT/SIGTERM or on
any exception in the loop, a second interrupt sends `emergency` (motors off)
at once, and the log is closed with its summary on the way out. `--dry-run`
runs everything except takeoff (and sends no rc), to check a setup with the
drone on the ground.

Before takeoff the drone's camera (`--camera FILE`, or the twin's default)
is compared with the one the policy trained on (its card's world): outside
it, a WARNING line and log event, not a refusal (`camera_warnings`).

`--sim` starts the twin, the mock Tello, the simulated Motive and the mocap
bridge in a child process (`sim.stack`, imported only for --sim), then flies exactly
this code: djitellopy over UDP, NatNet over UDP, poses over Zenoh. Nothing
here imports torch, PyBullet or `sim`. `--surprise N` puts N boxes in the
twin that the supervisor is not told of; the twin's crash report (asked
before the log closes) makes a collision the flight's outcome.
"""

from __future__ import annotations

import argparse
import bisect
import gc
import math
import os
import platform
import shutil
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from tello_npe.actions import HOVER_INDEX, RcScale, action_to_velocity, body_command
from tello_npe.flight.supervisor import (Action, Decision, Geofence, Inputs, State, Supervisor, SupervisorConfig,
                                         SupervisorConfigError)
from tello_npe.flight.log import FlightLogWriter
from tello_npe.flight.shield import shielded_action, speeds_under
from tello_npe.flight.summary import FlightSummary, PathMeter, obstacles_to_json, percentile
from tello_npe.flight.tello_link import rc_hold_seconds
from tello_npe.geometry import ObstacleIndex, goal_vector, yaw_from_quaternion
from tello_npe.observation import (DEFAULT_DISTANCE_SCALE, CanonicalView, TimedFrameStack, TimedStack, goal_features,
                                   preprocess_frame)
from tello_npe.route import REPLAN_DISTANCE, WallRoute, mapped_walls
from tello_npe.tomlfile import dataclass_from_table, read_toml, within

EXIT_SUCCESS, EXIT_ABORTED, EXIT_REFUSED, EXIT_USAGE = 0, 1, 3, 2


@dataclass(frozen=True)
class FlightSettings:
    """How the loop runs (TOML table `[flight]` of `--config`). SI units; angles as `*_deg` in TOML.

    Each setting's range (`tomlfile.within`) is what a Tello flight can use: a value outside it is refused with
    the file and key before takeoff (a 0 s watchdog would flood the drone with rc datagrams)."""

    rate_hz: float = field(default=0.0, metadata=within(0, 60, "Hz"))
    """Decide at this rate over the newest frame (0: once per the policy's training step, 1 / its card's
    `step_seconds`, 3.3 Hz for 0.3 s; 30 or more: at every new video frame). Between decisions the command is
    held and the supervisor re-clamps it at every frame, as in a supervised training step."""
    altitude: float = field(default=1.0, metadata=within(0.2, 10, "m"))
    """Altitude held (m), as in training; it must lie inside the geofence, which `load_config` checks."""
    heading: float | None = field(default=None, metadata=within(-180, 180, "deg", degrees=True))
    """Heading held (rad; TOML `heading_deg`); default: the yaw when the takeoff completes."""
    yaw_offset: float = field(default=0.0, metadata=within(-180, 180, "deg", degrees=True))
    """Added to the drone's mocap yaw (rad; TOML `yaw_offset_deg`): the angle from its rigid body's x axis to the
    Tello's camera, when the body was not created with the nose along Motive's +x (docs/mocap.md)."""
    rc_speed_per_unit: float = field(default=RcScale.speed_per_unit, metadata=within(0.001, 0.2, "m/s"))
    """How fast this drone flies per horizontal rc unit (m/s; rc a and b). The default is the paper's mapping
    (±1 m/s onto ±25 units); measure yours with `tello-npe calibrate FLIGHT.mcap` (docs/flight.md)."""
    rc_vertical_per_unit: float = field(default=RcScale.vertical_per_unit, metadata=within(0.001, 0.1, "m/s"))
    """Climb rate per rc unit (m/s; rc c)."""
    rc_yaw_rate_per_unit: float = field(default=RcScale.yaw_rate_per_unit,
                                        metadata=within(0.05, 10, "deg/s", degrees=True))
    """Yaw rate per rc unit (rad/s; TOML `rc_yaw_rate_per_unit_deg` in deg/s; rc d)."""
    watchdog: float = field(default=0.05, metadata=within(0.01, 0.5, "s"))
    """The loop wakes at least this often (s) when no frame arrives, so that stalls are noticed."""
    status_interval: float = field(default=0.25, metadata=within(0.05, 60, "s"))
    """Seconds between status-line updates."""
    log_dir: str = "flights"
    """Where flight logs go."""
    camera_log_width: int = field(default=480, metadata=within(0, 4096, "px"))
    """Camera frames are logged scaled down to this width (0: full size)."""
    jpeg_quality: int = field(default=80, metadata=within(1, 100))
    """JPEG quality of logged camera frames."""
    log_flush_interval: float = field(default=0.5, metadata=within(0.05, 10, "s"))
    """The log closes a chunk at least this often (s): a killed flight loses at most this much."""
    failures_before_hand_landing: int = field(default=5, metadata=within(1, 100))
    """Consecutive loop failures (each already answered by a hover command) after which the loop stops trying and
    lands by hand: about 5 x (watchdog + 10 ms) = 0.3 s with the defaults."""
    gil_switch_interval: float = field(default=0.0001, metadata=within(1e-6, 0.1, "s"))
    """Python's thread switch interval during the flight (s; default 5 ms): short, so that the loop gets the
    GIL back quickly after onnxruntime and OpenCV release it, instead of waiting on the decoder, Zenoh and
    log threads."""

    @classmethod
    def from_dict(cls, data: dict, source: str) -> "FlightSettings":
        """Settings from a `[flight]` table; a key, value or range that cannot be used names `source` and the key."""
        for key in data:
            if key in _TRAINING_GAINS:
                raise SupervisorConfigError(
                    f"{source}: [flight] key '{key}': not a flight setting any more: the altitude and heading hold "
                    f"gains come from the training definition (tello_npe.actions.{_TRAINING_GAINS[key]}), so that "
                    "the policy flies the loop it was trained in; remove the key")
        return dataclass_from_table(cls, data, source, "[flight] ", SupervisorConfigError)

    @property
    def rc_scale(self) -> RcScale:
        return RcScale(self.rc_speed_per_unit, self.rc_vertical_per_unit, self.rc_yaw_rate_per_unit)


_TRAINING_GAINS = {"kp_altitude": "ALTITUDE_GAIN", "kp_heading": "HEADING_GAIN"}  # removed settings -> their source


def load_config(path: str | None, arena=None) -> tuple[SupervisorConfig, FlightSettings]:
    """Settings from a TOML file; the geofence margin is the arena's unless the file sets one. With an arena, the
    geofence its bounds and the margin leave must exist and hold the flight altitude."""
    default = SupervisorConfig() if arena is None else SupervisorConfig(geofence_margin=arena.geofence_margin)
    if path is None:
        return default, FlightSettings()
    p = Path(path)
    data = read_toml(p, SupervisorConfigError)
    unknown = set(data) - {"supervisor", "flight"}
    if unknown:
        raise SupervisorConfigError(f"{p}: unknown table(s) {sorted(unknown)} (known: [supervisor], [flight])")
    for name in ("supervisor", "flight"):
        if not isinstance(data.get(name, {}), dict):
            raise SupervisorConfigError(f"{p}: key '{name}' must be a table [{name}], got {data[name]!r}")
    table = dict(data.get("supervisor", {}))
    if arena is not None and "geofence_margin" not in table:
        table["geofence_margin"] = arena.geofence_margin
    sup = SupervisorConfig.from_dict(table, str(p))
    flight = FlightSettings.from_dict(data.get("flight", {}), str(p))
    if arena is not None:
        _check_fence(sup, flight, arena, p)
    return sup, flight


def _check_fence(sup: SupervisorConfig, flight: FlightSettings, arena, path: Path) -> None:
    """Refuse a margin that leaves no geofence inside the arena (the arena's own margin is checked when the arena
    is read), and an altitude outside the fence's heights, before anything flies."""
    lo, hi = np.asarray(arena.bounds_min, dtype=float), np.asarray(arena.bounds_max, dtype=float)
    size, margin = " x ".join(f"{v:g}" for v in hi - lo), sup.geofence_margin
    if 2 * margin >= float(np.min(hi - lo)):
        raise SupervisorConfigError(
            f"{path}: [supervisor] key 'geofence_margin' = {margin:g} m leaves no geofence inside the arena "
            f"{arena.name!r} ({size} m): it must be below half its smallest side, {float(np.min(hi - lo)) / 2:g} m")
    low, high = lo[2] + margin, hi[2] - margin
    if not low <= flight.altitude <= high:
        raise SupervisorConfigError(
            f"{path}: [flight] key 'altitude' = {flight.altitude:g} m is outside the geofence's heights "
            f"{low:g}..{high:g} m (the arena {arena.name!r} is {size} m, geofence_margin {margin:g} m)")


# -- goals ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GoalSpec:
    """Where to fly: a tracked rigid body (live pose) or fixed coordinates."""

    text: str
    body: str | None = None  # live rigid body name
    position: tuple[float, float, float] | None = None  # fixed
    radius: float | None = None  # None: the supervisor's goal_radius


def file_name_part(text: str) -> str:
    """`text` as one piece of a file name: letters, digits, '.', '_' and '-' only (an arena named '../x' must
    not put the log outside the log folder)."""
    import re

    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "unnamed"


def _check_goal_point(text: str, xyz, arena) -> None:
    """A goal the drone can stand at: in no known obstacle. (A goal outside the geofence is preflight's to refuse,
    with the flight's log saying so.)"""
    from tello_npe.geometry import horizontal_nearest_point

    x, y = xyz[0], xyz[1]
    for i, o in enumerate(arena.obstacles):
        if horizontal_nearest_point(x, y, o)[2] < 0:
            raise ValueError(f"--goal {text!r}: inside obstacle #{i + 1} of arena {arena.name} "
                             f"({o.shape} at [{o.x:g}, {o.y:g}])")


def parse_goal(text: str, arena) -> GoalSpec:
    """`box` (or `mocap:NAME`): the live pose of that rigid body; `X,Y[,Z]`: coordinates; NAME: the arena's goal."""
    text = text.strip()
    if "," in text:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise ValueError(f"--goal {text!r}: coordinates must be numbers, X,Y[,Z]") from None
        if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
            raise ValueError(f"--goal {text!r}: expected X,Y or X,Y,Z")
        if len(values) == 2:
            values.append(0.0)
        _check_goal_point(text, values, arena)
        return GoalSpec(text, position=tuple(values))
    if text.startswith("mocap:") or text == "box":
        body = text.split(":", 1)[-1]
        if not body:
            raise ValueError(f"--goal {text!r}: no rigid body name")
        g = arena.goals.get(body)
        return GoalSpec(text, body=body, radius=None if g is None else g.radius)
    g = arena.goals.get(text)
    if g is None:
        raise ValueError(f"--goal {text!r}: not a rigid body (box, mocap:NAME), coordinates (X,Y[,Z]) nor a goal "
                         f"of arena {arena.name} (goals: {', '.join(sorted(arena.goals))})")
    return GoalSpec(text, position=tuple(float(v) for v in g.position), radius=g.radius)


# -- the camera against the policy's training ------------------------------------------------------

CAMERA_TOLERANCE_DEG = 3.0
"""deg: a camera within this of the one fixed camera a policy trained on counts as that camera (a measurement's
error, and what a policy trained on one camera tolerates); a trained range is taken as it is."""

_CAMERA_FIELDS = (("diagonal_fov_deg", "diagonal field of view"), ("pitch_deg", "pitch"))


def trained_camera_range(world: dict | None) -> tuple[dict[str, tuple[float, float]], str]:
    """{field: (low, high)} of the camera (diagonal fov, pitch; deg) a policy trained on, and where that comes from.

    From the card's world (`Policy.world`): its `ranges` where they vary; a range fixed at one value, or left at
    the environment's nominal one (82.6 deg, level: the environment then renders its own `camera`), is that one
    camera +- CAMERA_TOLERANCE_DEG. An ensemble whose members trained in different worlds (`world.members`)
    trained on the union of theirs. A card without world ranges (older models) trained on the twin's default
    camera (tello_npe.camera.CameraParams: 82.6 deg diagonal, level). Anything malformed counts as absent.
    """
    from tello_npe.camera import CameraParams

    default = CameraParams()
    world = world if isinstance(world, dict) else {}
    members = world.get("members")
    if isinstance(members, list) and members and all(isinstance(m, dict) for m in members):
        spans = [trained_camera_range(m)[0] for m in members]  # an ensemble of members from different worlds
        union = {name: (min(s[name][0] for s in spans), max(s[name][1] for s in spans)) for name, _ in _CAMERA_FIELDS}
        return union, f"the model card's world ranges, all {len(members)} members'"
    ranges = world.get("ranges") if isinstance(world.get("ranges"), dict) else {}
    camera = world.get("camera") if isinstance(world.get("camera"), dict) else {}

    def number(v):
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None

    out: dict[str, tuple[float, float]] = {}
    for name, _ in _CAMERA_FIELDS:
        nominal = float(getattr(default, name))
        fixed = number(camera.get(name))
        fixed = nominal if fixed is None else fixed
        span = ranges.get(name)
        lo = hi = None
        if isinstance(span, (list, tuple)) and len(span) == 2:
            lo, hi = number(span[0]), number(span[1])
        if lo is None or hi is None or lo > hi or (lo == hi == nominal):  # absent, malformed, or the nominal: fixed
            lo = hi = fixed
        if hi - lo < 1e-9:
            lo, hi = lo - CAMERA_TOLERANCE_DEG, hi + CAMERA_TOLERANCE_DEG
        out[name] = (lo, hi)
    if ranges:
        name = world.get("randomization")
        source = "the model card's world ranges" + (f" (randomization {name!r})" if isinstance(name, str) else "")
    elif camera:
        source = "the model card's world camera"
    else:
        source = "no world ranges in the model card: the twin's default camera, 82.6 deg diagonal, level"
    return out, source


def camera_warnings(camera, world: dict | None, camera_source: str) -> list[str]:
    """One line per camera field (diagonal fov, pitch) outside what the policy trained on; pure."""
    ranges, source = trained_camera_range(world)
    out = []
    for name, label in _CAMERA_FIELDS:
        lo, hi = ranges[name]
        value = float(getattr(camera, name))
        if not lo - 1e-9 <= value <= hi + 1e-9:
            out.append(f"WARNING: camera {camera_source}: {label} {value:.1f} deg is outside the {lo:.1f}..{hi:.1f} "
                       f"deg the policy was trained on ({source}); it may not see the room as it learned to")
    return out


# -- the loop ---------------------------------------------------------------------------------------


class FrameSlot:
    """The newest camera frame, handed from djitellopy's decoder thread to the loop."""

    def __init__(self, wake: threading.Event):
        self._lock = threading.Lock()
        self._wake = wake
        self._frame: np.ndarray | None = None
        self._t: float | None = None
        self.count = 0
        self.last_arrival: float | None = None  # perf_counter

    def put(self, rgb: np.ndarray, t: float) -> None:
        with self._lock:
            self._frame, self._t = rgb, t
            self.count += 1
            self.last_arrival = t
        self._wake.set()

    def take(self) -> tuple[np.ndarray | None, float | None]:
        with self._lock:
            frame, t, self._frame = self._frame, self._t, None
        return frame, t


def command_velocity(forward: int, lateral: int, z: float, yaw: float, heading: float, *, altitude: float,
                     max_speed: float, max_vertical_speed: float,
                     max_yaw_rate: float) -> tuple[float, float, float, float]:
    """The velocity (vx, vy, vz, yaw rate; body frame, m/s and rad/s) a decision asks for: the policy's action
    levels, altitude and heading through training's own `tello_npe.actions.body_command`, the holds capped by the
    supervisor's limits. Pure: `Flight._decide` calls it."""
    return body_command(forward, lateral, z, yaw, altitude=altitude, heading=heading, max_speed=max_speed,
                        max_vertical_speed=max_vertical_speed, max_yaw_rate=max_yaw_rate)


class Flight:
    """One flight: the loop, its inputs and outputs. `run()` returns the exit status."""

    def __init__(self, *, arena, goal: GoalSpec, link, poses, policy, model_error: str | None,
                 supervisor_config: SupervisorConfig, settings: FlightSettings, drone: str, dry_run: bool,
                 log_path: Path, metadata: dict, obstacles, body_radius: float, wake: threading.Event,
                 frames: FrameSlot, preflight_errors: tuple[str, ...] = (), quiet: bool = False,
                 stream=sys.stderr, clearance_obstacles=None, ground_truth=None, warnings: tuple[str, ...] = (),
                 view: CanonicalView | None = None, guard=None):
        """`obstacles`: what the supervisor's keep-out knows (the arena file's, or the twin's mapped ones);
        `clearance_obstacles`: what the clearance is judged against (default the same; with `--sim`, everything
        the twin holds, surprises included). `ground_truth`: with `--sim`, a callable returning the twin's report
        (phase, crashed, crash_reason, collided_with), asked once the flight ends, before the log closes.
        `warnings`: preflight warnings, written to the log as WARNING events. `guard`: the guard process's
        `GuardLink` (tello_npe.flight.guard), told the state at every tick and at the end. A command may stay in
        force with nothing after it for the config's `link_outage` and a stop (`tello_link.rc_hold_seconds`)."""
        self.arena, self.goal_spec, self.link, self.poses, self.policy = arena, goal, link, poses, policy
        self.view = view  # the measured camera's frames re-projected into the policy's canonical camera
        self.model_error, self.cfg, self.settings, self.drone = model_error, supervisor_config, settings, drone
        self.dry_run, self.body_radius = dry_run, body_radius
        self.obstacles = list(obstacles if clearance_obstacles is None else clearance_obstacles)
        self._clearance_index = ObstacleIndex(self.obstacles)
        self.ground_truth, self.truth = ground_truth, None
        self.wake, self.frames = wake, frames
        self.preflight_errors = tuple(preflight_errors)
        self.quiet, self.stream = quiet, stream
        self.rc_scale = settings.rc_scale
        fence = Geofence.from_bounds(arena.bounds_min, arena.bounds_max, supervisor_config.geofence_margin)
        self.supervisor = Supervisor(supervisor_config, fence, dry_run=dry_run, obstacles=obstacles,
                                     body_radius=body_radius,
                                     hold_horizon=rc_hold_seconds(supervisor_config.link_outage))
        self.guard = guard
        self.policy_fault: str | None = None  # this tick's: the policy's output cannot be flown
        self.signals: list[str] = []
        self.fault: str | None = None
        self.latencies_ms: list[float] = []
        self.inference_ms: list[float] = []
        self.decisions = 0
        self.log_path = log_path
        self._mono0, self._wall0 = time.perf_counter(), time.time_ns()

        # what the policy's goal vector pointed at (tello_npe.route.GOAL_INPUTS), for replay to feed another policy
        # and what the supervisor knew of the room, which a route input is planned on
        metadata = {**metadata, "goal_input": getattr(policy, "goal_input", "goal"),
                    "supervisor_obstacles": obstacles_to_json(obstacles),
                    "arena_bounds": [list(map(float, arena.bounds_min)), list(map(float, arena.bounds_max))],
                    "collision_clearance": float(arena.collision_clearance), "goal_radius": self.goal_radius}
        self.log = FlightLogWriter(log_path, metadata=metadata, flush_interval=settings.log_flush_interval,
                                   camera_width=settings.camera_log_width or None,
                                   jpeg_quality=settings.jpeg_quality)
        for text in warnings:
            self.log.event(self.ns(time.perf_counter()), text, "WARNING")
        self.path = PathMeter()
        self.min_clearance = math.inf
        self._stack = None
        self._goal_stack = None
        self._stack_stamps: list[tuple[float, int]] = []
        if policy is not None:

            self._interval = policy.frame_interval
            self._stack = TimedFrameStack(policy.frame_stack, policy.image_size, self._interval)
            self._scale = float(policy.goal_features.get("distance_scale", DEFAULT_DISTANCE_SCALE))
            if policy.goal_stack > 1:  # the goal vector at the stacked frames' times too (card goal_features.stack)

                self._goal_stack = TimedStack(policy.goal_stack, self._interval)
        self._last_decision_t = -math.inf
        self._last_decision_frame_t = -math.inf  # the frame the last decision used
        # the policy decides once per its training step unless told otherwise, as it was trained
        # (docs/lab-notes/decision-rate-round.md measured it against deciding at every frame)
        self._decision_rate_hz = settings.rate_hz or (1.0 / policy.step_seconds if policy is not None
                                                      else VIDEO_RATE_HZ)
        self._heading = settings.heading
        self._goal_last: tuple[float, float, float] | None = goal.position
        self._last_pose_frame: dict[str, int] = {}
        self._valid_pose: dict[str, tuple] = {}
        self._last_status = 0.0
        self._last_action = None
        self.shielded_count = 0  # decisions whose action the shield replaced (tello_npe.flight.shield)
        self._last_decision: Decision | None = None
        self._loop_times: list[float] = []
        self._battery: float | None = None
        self._emergency_sent = 0
        self._preprocess_ms = None
        self._ticks = 0
        self.warm_ups = 0  # inferences before the first decision, answers thrown away (_warm_up)
        self.arena_check_ms: float | None = None
        self._check_arena_cost(arena, settings, goal)
        # a `route` policy's goal vector points down the route through the walls the supervisor knows
        # (tello_npe.route.WallRoute, as training planned it through the layout's walls): planned once per goal
        # position, again when a live goal moves (REPLAN_DISTANCE)
        self._walls = mapped_walls(obstacles) if getattr(policy, "goal_input", "goal") == "route" else None
        self._route: WallRoute | None = None
        self._route_error: str | None = None  # a plan that failed: the flight lands (policy_fault), no re-plan
        self.route_plans: list[float] = []  # ms each plan took
        # before takeoff: the fixed goal, or the arena file's place of a tracked one (a live goal that is not
        # there is planned again in the loop, once)
        planned_at = goal.position if goal.position is not None else \
            getattr(arena.goals.get(goal.body or ""), "position", None)
        if self._walls is not None and planned_at is not None:
            self._goal_vector(arena.start_xy, 0.0, planned_at[:2])
            if self._route_error:
                self.preflight_errors = (*self.preflight_errors, self._route_error)

    def _check_arena_cost(self, arena, settings: FlightSettings, goal: GoalSpec) -> None:
        """Before takeoff: what the arena's obstacles cost one decision (`arena_check_seconds`, at the start pose
        and on the way to the goal). Over the loop's budget the flight is refused, with the arena and its obstacle
        count named; over the latency target it is a WARNING (stderr and the log)."""
        known = self.supervisor.obstacles
        if not known and not self.obstacles:
            return
        start = (*(float(v) for v in arena.start_xy), settings.altitude)
        target = goal.position
        if target is None and goal.body is not None and goal.body in arena.goals:
            target = arena.goals[goal.body].position
        points = [start] if target is None else [
            (start[0] + f * (target[0] - start[0]), start[1] + f * (target[1] - start[1]), start[2])
            for f in (0.0, 0.25, 0.5, 0.75, 1.0)]
        # the supervisor (and a decision's shield) runs within one video frame's pass, however rarely it decides
        period = 1.0 / max(self._decision_rate_hz, VIDEO_RATE_HZ)
        seconds = arena_check_seconds(self.supervisor, self._clearance_index, points, self.body_radius,
                                      stop_above=period * ARENA_BUDGET_FRACTION)
        self.arena_check_ms = seconds * 1e3
        refusal, warning = arena_cost_verdict(seconds, period, str(arena.source), arena.name,
                                              max(len(known), len(self.obstacles)), ARENA_BUDGET_FRACTION)
        if refusal:
            self.preflight_errors += (refusal,)
        if warning:
            print(warning, file=self.stream)
            self.log.event(self.ns(time.perf_counter()), warning, "WARNING")

    # -- helpers -------------------------------------------------------------------------------------

    def ns(self, t: float) -> int:
        """perf_counter seconds -> wall-clock ns for the log."""
        return self._wall0 + int((t - self._mono0) * 1e9)

    def on_signal(self, signum, _frame) -> None:
        name = signal.Signals(signum).name
        self.signals.append(name)
        if len(self.signals) >= 2 and not self.dry_run:
            try:  # at once, from the handler: do not wait for the loop
                self.link.emergency()
                self._emergency_sent += 1
            except Exception:
                pass
        self.wake.set()

    def _pose(self, name: str):
        """The newest pose Motive was tracking, and its age (s). While tracking is lost Motive repeats the
        last pose with the tracking flag clear: those do not count, so the age keeps growing."""
        pose, age = self.poses.latest_with_age(name)
        now = time.perf_counter()
        if pose is not None and pose.tracking_valid:
            self._valid_pose[name] = (pose, now - age)
        entry = self._valid_pose.get(name)
        if entry is None:
            return None, None
        return entry[0], now - entry[1]

    # -- one tick ------------------------------------------------------------------------------------

    def tick(self) -> Decision:
        """One pass of the loop: sense, decide, supervise, send, record. The command goes out before the
        bookkeeping, so that logging never delays it."""
        now = time.perf_counter()
        sensed = self._sense(now)
        velocity, record, t_frame, chw = self._think(now, sensed)
        if self.guard is not None and self.guard.took_over and self.fault is None:
            self.fault = f"the guard took over ({self.guard.took_over})"
            self.log.event(self.ns(now), self.fault, "ERROR")
        decision = self.supervisor.step(self._inputs(now, sensed, velocity))
        try:
            rc = self._execute(decision, sensed.state_age)
            t_sent = time.perf_counter()
        finally:  # the heartbeat (this process is alive and deciding), once the command is out: writing the
            # guard's pipe wakes the guard process, which on a busy machine can take this core before `sendto`
            if self.guard is not None:
                self.guard.beat(self.guard_mode(), decision.state.value)
        latency = None  # of a decision that flies: a hover the supervisor put in its place carries none
        if velocity is not None and rc is not None and t_frame is not None and decision.command.action is Action.RC:
            latency = (t_sent - t_frame) * 1e3
            self.latencies_ms.append(latency)
        self._record(now, sensed, chw, decision, record, rc, t_sent, latency)
        self._status(now, decision, sensed.goal, sensed.position, sensed.pose_age, record)
        if velocity is None and chw is not None and self._warm_up_due(decision):
            self._warm_up(t_frame, sensed)
        self._ticks += 1
        if gc.get_count()[0] > 700:
            gc.collect(0 if self._ticks % 50 else 1)
        return decision

    def _sense(self, now: float) -> "Sensed":
        """The newest frame, the drone's and the goal's poses, the Tello's state, and how old each is."""
        frame, t_frame = self.frames.take()
        pose, pose_age = self._pose(self.drone)
        position = yaw = None
        if pose is not None:
            position = tuple(float(v) for v in pose.position)
            yaw = math.remainder(yaw_from_quaternion(*pose.orientation) + self.settings.yaw_offset, 2 * math.pi)
        goal_pose = goal_age = None
        if self.goal_spec.body is not None:
            goal_pose, goal_age = self._pose(self.goal_spec.body)
            if goal_pose is not None:
                self._goal_last = tuple(float(v) for v in goal_pose.position)
        state, state_age, state_new = self.link.poll_state(now)
        if state and "bat" in state:
            self._battery = float(state["bat"])
        video_age = None if self.frames.last_arrival is None else now - self.frames.last_arrival
        return Sensed(frame, t_frame, pose, pose_age, position, yaw, goal_pose, self._goal_last, goal_age,
                      state, state_age, state_new, video_age)

    def _think(self, now: float, s: "Sensed"):
        """Preprocess a new frame into the stacks and, when a decision is due in the air, run the policy:
        (velocity or None, the policy's log record or None, the decision's frame time, the frame's CHW)."""
        t_frame, chw = s.t_frame, None
        if s.frame is not None and self._stack is not None:
            chw = preprocess_frame(s.frame, self.policy.image_size, self.view)
            self._preprocess_ms = (time.perf_counter() - t_frame) * 1e3  # from the frame's arrival
            self._stack.push(t_frame, chw.transpose(1, 2, 0))
            self._stack_stamps.append((t_frame, self.ns(t_frame)))
            del self._stack_stamps[: max(0, len(self._stack_stamps) - self._stack.capacity)]
            if self._goal_stack is not None and s.position is not None and s.goal is not None:
                # the goal vector of every frame, as the image stack keeps every frame (both stacks hold what the
                # drone saw and where it was, whatever rate the policy decides at; the first decision in the air
                # restarts both, `_restart_stacks`)
                self._push_goal(t_frame, s.position, s.yaw, s.goal, self._goal_vector)
        if self._decision_rate_hz >= VIDEO_RATE_HZ:  # at the video rate: on every new frame
            due = s.frame is not None
        else:  # at the policy's step (or a configured rate), over the newest frame (its arrival starts the
            # latency clock), and only on a frame no decision has used: a frozen video gets no decisions on its
            # last picture, as at the video rate (the supervisor holds the command, then hovers on the video's age)
            due = bool(self._stack_stamps) and self._stack_stamps[-1][0] > self._last_decision_frame_t and \
                now - self._last_decision_t >= 1.0 / self._decision_rate_hz - 1e-4
            if due:
                t_frame = self._stack_stamps[-1][0]
        airborne = self.supervisor.state in (State.FLYING, State.HOLDING)
        if due and airborne and self.policy is not None and s.position is not None and s.goal is not None:
            if self._last_decision_t == -math.inf:  # the policy's episode starts: its first frame fills the stack
                self._restart_stacks()  # t_frame is the newest frame already, the one the stack keeps
            self._last_decision_t, self._last_decision_frame_t = now, t_frame
            velocity, record = self._decide(t_frame, s.position, s.yaw, s.goal, self._goal_vector)
            return velocity, record, t_frame, chw
        return None, None, t_frame, chw

    def _restart_stacks(self) -> None:
        """The first decision in the air starts the policy's episode, as a training episode starts in the air
        with its first frame filling the stack: the frames (and goal vectors) of the ground and the climb are
        dropped, the newest kept (TimedStack.restart; docs/lab-notes/decision-rate-round.md)."""
        self._stack.restart()
        del self._stack_stamps[:-1]
        if self._goal_stack is not None:
            self._goal_stack.restart()

    def _inputs(self, now: float, s: "Sensed", velocity) -> Inputs:
        """What the supervisor decides from."""
        fault, self.policy_fault = self.policy_fault, None
        tello = tello_readings(s.state)
        return Inputs(
            now=now, position=s.position, yaw=s.yaw, pose_age=s.pose_age, video_age=s.video_age,
            pose_time=None if s.pose is None else s.pose.capture_time_ns * 1e-9,
            state_age=s.state_age, battery=self._battery, goal=s.goal, goal_radius=self.goal_spec.radius,
            goal_age=s.goal_age, velocity=velocity, signals=tuple(self.signals), fault=self.fault,
            model_error=self.model_error, preflight_errors=self.preflight_errors,
            takeoff_result=self.link.takeoff_result, landed=self.link.land_confirmed, policy_fault=fault, **tello)

    def _record(self, now: float, s: "Sensed", chw, decision: Decision, record, rc, t_sent: float,
                latency) -> None:
        """Everything the log keeps of this pass, after the command went out."""
        if decision.state is State.FLYING and self._heading is None and s.yaw is not None:
            self._heading = s.yaw
        for event in self.poses.take_events():  # forged or refused poses: the log keeps every one
            self.log.event(self.ns(now), event, "WARNING")
        if s.frame is not None:
            self.log.camera(self.ns(s.t_frame), s.frame)
            if chw is not None:
                self.log.observation(self.ns(s.t_frame), chw)
        if s.pose is not None and self._last_pose_frame.get(self.drone) != s.pose.frame_number:
            self._last_pose_frame[self.drone] = s.pose.frame_number
            self.log.pose(self.ns(now), self.drone, s.pose.position, s.pose.orientation)
            if self.supervisor.state in (State.TAKING_OFF, State.FLYING, State.HOLDING, State.LANDING):
                self.path.add(s.position)
                if self.obstacles:  # the index: the same number as over every obstacle, from the few nearest
                    self.min_clearance = min(self.min_clearance,
                                             self._clearance_index.clearance(s.position, self.body_radius))
        gpose = s.goal_pose
        if gpose is not None and self._last_pose_frame.get(self.goal_spec.body) != gpose.frame_number:
            self._last_pose_frame[self.goal_spec.body] = gpose.frame_number
            self.log.pose(self.ns(now), self.goal_spec.body, gpose.position, gpose.orientation)
        if s.state_new:
            self.log.tello_state(self.ns(now), s.state)
        if record is not None:
            self.decisions += 1
            self.log.policy(self.ns(now), record)
        if rc is not None:
            kind, values = rc
            self.log.rc(self.ns(t_sent), {"kind": kind, "rc": list(values), "latency_ms": latency,
                                         "velocity": list(decision.command.velocity),
                                         "clamped": decision.command.clamped})
        if decision.changed or decision.events:
            self.log.supervisor(self.ns(now), {
                "state": decision.state.value, "reason": decision.reason,
                "outcome": "" if decision.outcome is None else str(decision.outcome),
                "events": list(decision.events), "changed": decision.changed,
                "time_s": round(now - self._mono0, 4)})
            if decision.changed:
                level = "WARNING" if decision.state in (State.HOLDING, State.LANDING) else "INFO"
                if decision.state is State.EMERGENCY:
                    level = "ERROR"
                self.log.event(self.ns(now), f"{decision.state.value}: {decision.reason}", level)
        self._last_decision = decision
        self._loop_times.append(now)

    def _warm_up_due(self, decision: Decision) -> bool:
        """Whether to run the policy once more before its first decision: on every new frame before takeoff and
        while taking off (not in the air, where each frame is a decision)."""
        return decision.state in (State.PREFLIGHT, State.TAKING_OFF) and self.policy is not None \
            and self._stack is not None and len(self._stack) > 0

    def _warm_up(self, t_frame, s: "Sensed") -> None:
        """One inference on the real stack, its answer thrown away, after this tick's command went out: the first
        decision in the air then finds onnxruntime's buffers and the caches warm instead of as the model's load left
        them seconds before (docs/flight.md, Benchmarks). Never fails a tick: a broken model shows at its first
        real decision, which lands."""
        if s.position is None or s.yaw is None or s.goal is None:
            return
        try:
            if self._goal_stack is not None:
                if not len(self._goal_stack):
                    return
                gf = self._goal_stack.stacked(t_frame)
            else:
                gf = goal_features(*self._goal_vector(s.position[:2], s.yaw, s.goal[:2]), self._scale)
            self.policy.act(self._stack.stacked(t_frame), gf)
            self.warm_ups += 1
        except Exception:
            pass

    @property
    def goal_radius(self) -> float:
        """m: within this of the goal the flight has arrived (the goal's own radius, else the supervisor's)."""
        return self.cfg.goal_radius if self.goal_spec.radius is None else float(self.goal_spec.radius)

    def _goal_vector(self, xy, yaw: float, goal_xy) -> tuple[float, float]:
        """(distance m, bearing rad) of the policy's goal input (its card's `goal_features.input`): the goal
        itself, or for `route` the goal down the route through the known walls (tello_npe.route.WallRoute)."""
        if self._walls is None:
            return goal_vector(xy, yaw, goal_xy)
        gx, gy = float(goal_xy[0]), float(goal_xy[1])
        if self._route_error:  # the supervisor lands on the fault; the policy's answers meanwhile are not flown
            self.policy_fault = self._route_error
            return goal_vector(xy, yaw, goal_xy)
        r = self._route
        if r is None or math.hypot(gx - r.goal_xy[0], gy - r.goal_xy[1]) > REPLAN_DISTANCE:
            t0 = time.perf_counter()
            a = self.arena
            try:
                r = self._route = WallRoute.plan(a.bounds_min, a.bounds_max, a.collision_clearance, self._walls,
                                                 (gx, gy), self.goal_radius, self.settings.altitude)
            except Exception as e:  # noqa: BLE001 - any failure to plan is the same fault: no goal input
                self._route_error = self.policy_fault = f"route to the goal ({gx:.2f}, {gy:.2f}) not planned: {e}"
                self.log.event(self.ns(time.perf_counter()), self._route_error, "ERROR")
                return goal_vector(xy, yaw, goal_xy)
            self.route_plans.append((time.perf_counter() - t0) * 1e3)
            self.log.event(self.ns(time.perf_counter()),
                           f"route planned to ({gx:.2f}, {gy:.2f}) through {len(self._walls)} mapped walls in "
                           f"{self.route_plans[-1]:.0f} ms", "INFO")
        return r.goal_vector(xy, yaw)

    def _push_goal(self, t_frame, position, yaw, goal, goal_vector) -> None:

        self._goal_stack.push(t_frame, goal_features(*goal_vector(position[:2], yaw, goal[:2]), self._scale))

    def _decide(self, t_frame, position, yaw, goal, goal_vector):

        distance, bearing = goal_vector(position[:2], yaw, goal[:2])
        image = self._stack.stacked(t_frame)
        stamps = _stack_stamps(self._stack_stamps, t_frame, self._stack.depth, self._interval)
        gf = goal_features(distance, bearing, self._scale)
        if self._goal_stack is not None:
            if not len(self._goal_stack) or self._goal_stack.newest_time < t_frame:
                self._goal_stack.push(t_frame, gf)  # no pose at that frame's arrival: this decision's own
            gf = self._goal_stack.stacked(t_frame)
        t0 = time.perf_counter()
        try:
            act = self.policy.act(image, gf)
        except ValueError as e:  # runtime.ModelOutputError: outputs unlike the card, no action can be read
            self.policy_fault = str(e)
            return None, None
        inference = (time.perf_counter() - t0) * 1e3
        self.inference_ms.append(inference)
        finite = bool(np.all(np.isfinite(act.q_forward)) and np.all(np.isfinite(act.q_lateral)))
        if not finite:  # a model that answers NaN once is broken, not unlucky: the supervisor lands
            self.policy_fault = "non-finite Q-values"
        heading = yaw if self._heading is None else self._heading

        def velocity_of(forward: int, lateral: int) -> tuple[float, float, float, float]:
            return command_velocity(forward, lateral, position[2], yaw, heading, altitude=self.settings.altitude,
                                    max_speed=self.policy.max_speed, max_vertical_speed=self.cfg.max_vertical_speed,
                                    max_yaw_rate=self.cfg.max_yaw_rate)

        def speeds(forward: int, lateral: int) -> tuple[float, float, bool]:  # asked, let through, by an obstacle
            return speeds_under(self.supervisor, position, yaw, velocity_of(forward, lateral))

        forward, lateral, shielded = HOVER_INDEX, HOVER_INDEX, False
        if finite:
            (forward, lateral), shielded = shielded_action((act.forward, act.lateral), act.q_forward, act.q_lateral,
                                                           speeds)
            self.shielded_count += shielded
        vx, vy, vz, wz = velocity_of(forward, lateral)
        if not finite:
            vx = vy = math.nan  # the supervisor hovers on it and counts it
        velocity = (vx, vy, vz, wz)
        self._last_action = (forward, lateral)
        record = {"frame_ns": self.ns(t_frame), "stack_ns": stamps, "distance": distance, "bearing": bearing,
                  "position": [float(v) for v in position[:3]], "yaw": float(yaw), "goal": [float(v) for v in goal[:2]],
                  "goal_features": gf, "q_forward": act.q_forward, "q_lateral": act.q_lateral,
                  "action": [act.forward, act.lateral], "flown": [forward, lateral], "shielded": shielded,
                  "velocity": list(velocity), "finite": finite,
                  "inference_ms": inference, "since_frame_ms": (t0 - t_frame) * 1e3,
                  "preprocess_ms": self._preprocess_ms}
        return velocity, record

    def _execute(self, d: Decision, state_age) -> tuple[str, tuple] | None:
        """Send what the supervisor decided; returns what was sent (for the log)."""
        a = d.command.action
        if a is Action.NONE:
            return None
        if a is Action.EMERGENCY:
            if not self.dry_run:
                self.link.emergency()
                self._emergency_sent += 1
            return ("emergency", ())
        if self.dry_run:
            return None  # everything but moving the drone
        if a in (Action.RC, Action.HOVER):
            values = d.command.rc(self.rc_scale)
            self.link.send_rc(*values)
            return (a.value, values)
        if a is Action.TAKEOFF:
            self.link.request_takeoff()
            return ("takeoff", ())
        if a is Action.LAND:
            if d.command.stop_first:  # rc 0 first: whatever the Tello hears first when the link comes back
                self.link.send_rc(0, 0, 0, 0)
            self.link.request_land()
            return ("land", (0, 0, 0, 0) if d.command.stop_first else ())
        return None

    def _status(self, now, d: Decision, goal, position, pose_age, record) -> None:
        if self.quiet or now - self._last_status < self.settings.status_interval:
            return
        self._last_status = now
        recent = [t for t in self._loop_times[-200:] if now - t <= 1.0]
        self._loop_times = self._loop_times[-200:]
        velocity = None
        if self._last_action is not None and self.policy is not None:
            velocity = action_to_velocity(*self._last_action, self.policy.max_speed)
        line_fields = StatusFields(
            state=d.state.value, reason=d.reason,
            distance=None if goal is None or position is None else math.hypot(goal[0] - position[0],
                                                                                goal[1] - position[1]),
            velocity=velocity, decision_ms=self.latencies_ms[-1] if self.latencies_ms else None,
            loop_hz=len(recent), battery=self._battery, pose_age_ms=None if pose_age is None else pose_age * 1e3)
        if self.stream.isatty():
            width = shutil.get_terminal_size((80, 24)).columns - 1
            self.stream.write("\r" + status_line(line_fields, width).ljust(width))
        else:
            self.stream.write(status_line(line_fields, 10_000) + "\n")
        self.stream.flush()

    # -- the whole flight ----------------------------------------------------------------------------

    def run(self) -> int:
        old = {s: signal.signal(s, self.on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(self.settings.gil_switch_interval)
        # garbage collection off the critical path: collected by hand after each command went out
        gc.freeze()
        gc_was_enabled = gc.isenabled()
        gc.disable()
        errors_in_a_row = 0
        try:
            while not self.supervisor.done:
                self.wake.wait(self.settings.watchdog)
                self.wake.clear()
                try:
                    self.tick()
                    errors_in_a_row = 0
                except Exception as e:  # any exception: stop moving now; the supervisor lands on the next tick
                    errors_in_a_row += 1
                    self._hover_now()
                    if self.fault is None:
                        self.fault = f"{type(e).__name__}: {e}"
                        self.log.event(self.ns(time.perf_counter()), f"exception: {self.fault}", "ERROR")
                    if errors_in_a_row >= self.settings.failures_before_hand_landing:
                        self._last_resort()
                        break
                    time.sleep(0.01)  # do not spin on a persistent error
            if self.supervisor.state is State.EMERGENCY and not self.dry_run:
                for _ in range(3):
                    self.link.emergency()
        finally:
            sys.setswitchinterval(old_switch)
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            for s, h in old.items():
                signal.signal(s, h)
            if not self.supervisor.done and not self.dry_run:
                self._last_resort()
            if self.guard is not None:  # in the air still (a loop that failed, a landing never confirmed): it lands
                self.guard.end(self.guard_mode(), self.supervisor.state.value)
            self._ask_ground_truth()
            summary = self.summary()
            truth = {} if self.truth is None else {"twin": self.truth}
            self.log.close(summary=summary.to_dict() | self._figures() | truth)
            if not self.quiet and self.stream.isatty():
                self.stream.write("\n")
            print(summary.line(), flush=True)
            if self.log.error is not None:
                print(f"warning: the flight log had a write error: {self.log.error}", file=sys.stderr)
        outcome = self.supervisor.outcome
        if self.collision is not None:
            return EXIT_ABORTED  # whatever the supervisor concluded, the twin's drone hit something
        if outcome is not None and outcome.success:
            return EXIT_SUCCESS
        if outcome is not None and outcome.kind == "refused":
            return EXIT_REFUSED
        if self.dry_run and outcome is not None and self.fault is None and any(
                t.state is State.FLYING for t in self.supervisor.transitions):
            return EXIT_SUCCESS  # a dry run that passed preflight and ran until stopped
        return EXIT_ABORTED

    def guard_mode(self) -> str:
        """What the guard is told: `air` while the drone may be in the air (a landing the Tello never confirmed
        included), `emergency`, or `ground` (before takeoff, landed on the Tello's word, crashed, a dry run)."""
        sup = self.supervisor
        if sup.state is State.EMERGENCY:
            return "emergency"
        if self.dry_run or sup.state in (State.PREFLIGHT, State.CRASHED):
            return "ground"
        if sup.state is State.LANDED:
            took_off = any(t.state is State.TAKING_OFF for t in sup.transitions)
            return "air" if took_off and not sup.landing_confirmed else "ground"
        return "air"

    def _ask_ground_truth(self) -> None:
        """With --sim: the twin's account of the flight; a crash becomes the flight's outcome and an ERROR event."""
        if self.ground_truth is None:
            return
        try:
            self.truth = self.ground_truth()
        except Exception as e:  # the twin's report is a check, never a reason not to close the log
            self.truth = {"error": f"{type(e).__name__}: {e}"}
        if self.collision is not None:
            self.log.event(self.ns(time.perf_counter()), self.collision, "ERROR")

    @property
    def collision(self) -> str | None:
        """What the twin says the drone hit (None: nothing, or no twin). A fall after `emergency` is no collision."""
        t = self.truth
        if not isinstance(t, dict) or not t.get("crashed") or not str(t.get("crash_reason") or "").startswith("hit"):
            return None
        what = str(t["crash_reason"])
        hit = t.get("collided_with")
        if isinstance(hit, dict) and hit.get("surprise"):
            what += f" (surprise obstacle at {hit.get('x')}, {hit.get('y')}, not in the arena the supervisor knew)"
        elif isinstance(hit, dict):
            what += f" (mapped obstacle at {hit.get('x')}, {hit.get('y')})"
        return f"collision: {what}, said the twin"

    def _hover_now(self) -> None:
        """rc 0 0 0 0: a Tello keeps flying its last rc command, so a failed tick must not leave one standing."""
        if self.dry_run:
            return
        try:
            self.link.send_rc(0, 0, 0, 0)
        except Exception:
            pass

    def _last_resort(self) -> None:
        """The loop itself failed: stop, then land by hand."""
        self._hover_now()
        for _ in range(3):
            try:
                self.link.land_now()
            except Exception:
                pass
            time.sleep(0.05)

    def _figures(self) -> dict:

        lat = self.latencies_ms
        return {"decisions": self.decisions, "latency_ms_p50": percentile(lat, 50) if lat else None,
                "latency_ms_p99": percentile(lat, 99) if lat else None,
                "inference_ms_p50": percentile(self.inference_ms, 50) if self.inference_ms else None,
                "camera_frames": self.frames.count, "dropped_log_frames": self.log.dropped_frames,
                "nonfinite_outputs": self.supervisor.nonfinite_count, "clamped_commands": self.supervisor.clamp_count,
                "keep_out_commands": self.supervisor.keep_out_count, "shielded_decisions": self.shielded_count,
                "poses": self.poses.counters(), "route_plans_ms": [round(v, 1) for v in self.route_plans],
                "transitions": [[round(t.time - self._mono0, 3), t.state.value, t.reason]
                                for t in self.supervisor.transitions]}

    def summary(self):
        sup = self.supervisor
        start = next((t.time for t in sup.transitions if t.state in (State.TAKING_OFF, State.FLYING)), None)
        end = next((t.time for t in sup.transitions if t.state in (State.LANDED, State.CRASHED, State.EMERGENCY)),
                   None)
        duration = 0.0 if start is None else (end if end is not None else time.perf_counter()) - start
        outcome = str(sup.outcome) if sup.outcome is not None else "aborted: the loop ended early"
        if self.collision is not None:
            outcome = f"{self.collision}; supervisor: {outcome}"
        closest = None if not self.obstacles or self.min_clearance == math.inf else self.min_clearance
        if sup.state is State.LANDED and sup.landing_confirmed:
            landing = sup.reason
        elif sup.state is State.CRASHED:
            landing = "crashed"
        elif sup.state is State.LANDED and any(t.state is State.LANDING for t in sup.transitions):
            landing = "not confirmed by the Tello"
        else:
            landing = ""
        crashed = sup.state is State.CRASHED or self.collision is not None
        return FlightSummary(outcome, duration, self.path.total, closest, str(self.log_path), landing=landing,
                             crashed=crashed)


VIDEO_RATE_HZ = 30.0
"""Hz: the Tello's video rate, at which the loop ticks (supervisor, log); it decides at the policy's step."""
ARENA_BUDGET_FRACTION = 0.25
"""Of the decision period (33 ms at the video rate): the most the arena's obstacle checks may take per decision
before takeoff is refused. Inference, preprocessing and a busy machine need the rest; beyond it the loop falls
behind the video (29 -> 5.8 decisions/s was seen with 10,000 obstacles and no index)."""
ARENA_WARN_S = 0.001
"""s: obstacle checks slower than this per decision get a WARNING: half the 2 ms decision-latency target."""


def arena_check_seconds(supervisor: Supervisor, clearance_index: ObstacleIndex, points, body_radius: float,
                        speed: float | None = None, repeats: int = 3, stop_above: float = math.inf) -> float:
    """The CPU time (s) one decision spends on the arena's obstacles: the supervisor's command clamp (keep-out
    and held-command check; `Supervisor.clamped_command`, as if flying, a dry run too) at full speed in eight
    headings, plus the clearance report of one pose. The worst over `points` (x, y, z) and headings, each the
    fastest of `repeats` runs (this thread's CPU clock: time the machine gives other work does not count). Stops
    early once above `stop_above`."""
    speed = supervisor.config.max_horizontal_speed if speed is None else speed
    worst = 0.0
    for point in points:
        for k in range(8):
            yaw = k * math.pi / 4
            best = math.inf
            for _ in range(repeats):
                t0 = time.thread_time_ns()
                supervisor.clamped_command(point, yaw, (speed, 0.0, 0.0, 0.0), steer=True)
                clearance_index.clearance(point, body_radius)
                best = min(best, (time.thread_time_ns() - t0) * 1e-9)
            worst = max(worst, best)
            if worst > stop_above:
                return worst
    return worst


def arena_cost_verdict(seconds: float, period: float, source: str, name: str, count: int,
                       budget_fraction: float = ARENA_BUDGET_FRACTION,
                       warn_above: float = ARENA_WARN_S) -> tuple[str | None, str | None]:
    """(a preflight refusal or None, a warning or None) for obstacle checks costing `seconds` per decision in
    the arena `name` read from `source` with `count` obstacles, the loop deciding every `period` s. Pure."""
    budget = budget_fraction * period
    what = f"arena {name!r} ({source}, {count} obstacles)"
    if seconds > budget:
        return (f"{what}: its obstacle checks take {seconds * 1e3:.1f} ms per decision at the start pose or on the "
                f"way to the goal, over the loop's budget of {budget * 1e3:.1f} ms ({budget_fraction:.0%} of the "
                f"{period * 1e3:.0f} ms decision period): the loop could not keep its rate; fly with fewer "
                "obstacles (only those of the room)"), None
    if seconds > warn_above:
        return None, (f"WARNING: {what}: its obstacle checks take {seconds * 1e3:.1f} ms per decision (more than "
                      f"{warn_above * 1e3:.1f} ms): the decision latency will be longer by that much")
    return None, None


def canonical_view(camera, policy) -> CanonicalView | None:
    """How the flight's frames reach the policy: re-projected from the measured camera into the policy's canonical
    camera when both are known and differ; None (resized as they come) for an unmeasured camera or an older card."""
    from tello_npe.camera import same_view

    canonical = policy.canonical_camera
    if camera is None or canonical is None or same_view(camera, canonical):
        return None
    return CanonicalView(camera, canonical, policy.image_size)


@dataclass(frozen=True)
class Sensed:
    """What one pass of the loop read: the newest frame, the poses, the Tello's state, and their ages (s)."""

    frame: np.ndarray | None  # RGB, new since the last pass
    t_frame: float | None  # its arrival (perf_counter)
    pose: object | None  # the drone's newest pose (mocap.pose_source), None when lost
    pose_age: float | None
    position: tuple[float, float, float] | None
    yaw: float | None  # with the configured yaw offset
    goal_pose: object | None
    goal: tuple[float, float, float] | None  # the goal's last known position
    goal_age: float | None
    state: dict | None  # the Tello's state packet
    state_age: float | None
    state_new: bool
    video_age: float | None


@dataclass(frozen=True)
class StatusFields:
    """What the live status line shows (None: not known yet)."""

    state: str
    reason: str
    distance: float | None  # m to the goal
    velocity: tuple[float, float] | None  # m/s commanded, body forward and left
    decision_ms: float | None
    loop_hz: int
    battery: float | None  # percent
    pose_age_ms: float | None


def status_line(f: StatusFields, width: int) -> str:
    """The status line in words, the most important first, cut to `width` columns: the state, the distance to
    the goal and the commanded velocity always; then the decision latency, loop rate, battery and pose age as
    room allows; the reason gets what is left."""
    parts = [f.state]
    if f.distance is not None:
        parts.append(f"goal {f.distance:.1f} m")
    if f.velocity is not None:
        parts.append(f"fwd {f.velocity[0]:+.1f} lat {f.velocity[1]:+.1f} m/s")
    optional = []
    if f.decision_ms is not None:
        optional.append(f"decision {f.decision_ms:.1f} ms")
    optional.append(f"loop {f.loop_hz} Hz")
    if f.battery is not None:
        optional.append(f"battery {f.battery:.0f}%")
    if f.pose_age_ms is not None:
        optional.append(f"pose age {f.pose_age_ms:.0f} ms")
    sep = " | "
    for part in optional:
        if len(sep.join(parts + [part])) <= width:
            parts.append(part)
    line = sep.join(parts)
    room = width - len(line) - len(sep)
    if f.reason and room >= 12:
        reason = f.reason if len(f.reason) <= room else f.reason[:room - 3] + "..."
        line = line + sep + reason
    return line[:width]


def _stack_stamps(history: list[tuple[float, int]], t: float, depth: int, interval: float) -> list[int]:
    """The log stamps of the frames TimedFrameStack.stacked(t) picks (newest at or before each target; the
    oldest when none is). `history` is in arrival order, so a bisection finds what a backwards scan would."""
    out = []
    for k in range(depth - 1, -1, -1):
        i = bisect.bisect_right(history, t - k * interval + 1e-9, key=_stamp_time) - 1
        out.append(history[max(i, 0)][1])
    return out


def _stamp_time(entry: tuple[float, int]) -> float:
    return entry[0]


def tello_readings(state: dict | None) -> dict:
    """The Tello's own height, floor distance (m) and vertical speed (m/s up) from a state packet, for the
    supervisor (`Inputs.tello_height`, `tello_tof`, `tello_vz`); None where a field is missing or not a number.
    SDK units: `h` and `tof` cm, `vgz` dm/s positive down."""
    def number(key, scale):
        v = (state or {}).get(key)
        return float(v) * scale if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) \
            else None

    return {"tello_height": number("h", 0.01), "tello_tof": number("tof", 0.01), "tello_vz": number("vgz", -0.1)}


# -- CLI --------------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--goal", default="box",
                        help="box (the live pose of rigid body 'box'), mocap:NAME (another rigid body), X,Y[,Z] "
                             "(world coordinates, m) or NAME (a goal of the arena file); default box")
    parser.add_argument("--arena", default="lab", help="lab | simple | complex | FILE.toml: geofence and obstacles")
    parser.add_argument("--tello", default="192.168.10.1:8889", metavar="HOST[:PORT]",
                        help="the Tello's address (default its own 192.168.10.1:8889)")
    parser.add_argument("--zenoh", default=None, metavar="CONFIG",
                        help="Zenoh config for the mocap poses: loopback (default), production-client, or a file")
    parser.add_argument("--model", default=None,
                        help="exported policy (models/NAME.onnx, card beside it); default models/npe.onnx")
    parser.add_argument("--drone", default="tello1", help="the drone's rigid-body name in Motive (default tello1)")
    parser.add_argument("--config", default=None, metavar="TOML",
                        help="settings file with [supervisor] thresholds and [flight] loop settings")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="decide at this rate over the newest frame (default: once per the policy's training "
                             "step, 1 / its card's step_seconds; 30: at every video frame)")
    parser.add_argument("--dry-run", action="store_true", help="run everything except takeoff (drone on the ground)")
    parser.add_argument("--sim", action="store_true",
                        help="fly the PyBullet twin through a mock Tello, simulated Motive and the bridge")
    parser.add_argument("--faults", default=None, metavar="PROFILE",
                        help="--sim only: fault profile (built-in name or TOML file, see sim/faults.py)")
    parser.add_argument("--seed", type=int, default=0, help="--sim only: seed of the layout and faults")
    parser.add_argument("--surprise", type=int, default=0, metavar="N",
                        help="--sim only: N boxes in the twin that the arena (and so the supervisor) does not know, "
                             "near the line from start to goal (seeded by --seed)")
    parser.add_argument("--camera", default=None, metavar="FILE",
                        help="the drone's camera.toml (tello-npe camera calibrate): checked against the policy's "
                             "training before takeoff; with --sim the twin renders with it")
    parser.add_argument("--video-latency", type=float, default=None, metavar="S",
                        help="--sim only: the mock Tello's picture arrives this late (default: the real Tello's "
                             "reported latency, sim.mock_tello.RIG_VIDEO_LATENCY_S; docs/mock_tello.md)")
    parser.add_argument("--video-jitter", type=float, default=None, metavar="S",
                        help="--sim only: plus a uniform 0..S per frame (default sim.mock_tello.RIG_VIDEO_JITTER_S)")
    parser.add_argument("--log", default=None, metavar="FILE.mcap",
                        help="log file (default flights/<time>.mcap); an existing file is refused")
    parser.add_argument("--force", action="store_true", help="with --log: overwrite an existing file")
    parser.add_argument("--sim-host", default="127.0.0.20", help=argparse.SUPPRESS)
    parser.add_argument("--quiet", action="store_true", help="no live status line")
    parser.add_argument("--no-guard", action="store_true",
                        help="fly without the guard process that lands the drone if this one dies or hangs "
                             "(tello_npe.flight.guard; by default a flight without it is refused)")


def _versions() -> dict:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("tello-npe", "djitellopy", "numpy", "onnxruntime", "mcap", "eclipse-zenoh", "opencv-python-headless",
                 "av", "foxglove-schemas-protobuf"):
        try:
            from importlib.metadata import version

            out[name] = version(name)
        except Exception:
            pass
    return out


def run(args: argparse.Namespace) -> int:
    from tello_npe.arena import ArenaError, load_arena
    from tello_npe.camera import CameraError, load_camera
    from tello_npe.flight.tello_link import TelloLink, parse_address

    try:
        arena = load_arena(args.arena)
        sup_cfg, settings = load_config(args.config, arena)
        if args.rate is not None:
            if not args.rate > 0:
                raise ValueError(f"--rate {args.rate}: must be > 0")
            settings = replace(settings, rate_hz=float(args.rate))
        goal = parse_goal(args.goal, arena)
        host, port = parse_address(args.tello)
        if args.faults and not args.sim:
            raise ValueError("--faults needs --sim (faults are injected by the simulated devices)")
        for flag, value in (("--surprise", args.surprise), ("--video-latency", args.video_latency),
                            ("--video-jitter", args.video_jitter)):
            if value and not args.sim:
                raise ValueError(f"{flag} needs --sim (it changes the simulated devices)")
            if value is not None and not (0 <= value < 1000):
                raise ValueError(f"{flag} {value}: must be >= 0")
        camera = load_camera(args.camera) if args.camera else None
        if args.log and Path(args.log).exists() and not args.force:
            raise ValueError(f"--log {args.log}: the file exists; a flight never overwrites a log (another path, "
                             "or --force)")
    except (SupervisorConfigError, ArenaError, CameraError, ValueError, FileNotFoundError) as e:
        print(f"tello-npe fly: {e}", file=sys.stderr)
        return EXIT_USAGE

    policy, model_error = None, None
    try:
        from tello_npe.policy.runtime import DEFAULT_MODEL, Policy

        if args.model is None:
            args.model = str(DEFAULT_MODEL)
        policy = Policy.load(args.model)
    except Exception as e:  # ModelCardError names file and field; anything else too
        model_error = str(e)

    # the camera against what the policy trained on: a warning, not a refusal (the supervisor keeps it safe)
    warnings: list[str] = []
    view = None
    if camera is None:
        from tello_npe.camera import CameraParams

        print("tello-npe fly: camera not measured: the twin's default assumed (--camera FILE from "
              "`tello-npe camera calibrate`)", file=sys.stderr)
        camera_checked, camera_source = CameraParams(), "(not measured: the twin's default)"
    else:
        camera_checked, camera_source = camera, args.camera
    if policy is not None:
        warnings = camera_warnings(camera_checked, policy.world, camera_source)
        try:
            view = canonical_view(camera, policy)
        except ValueError as e:  # ModelCardError: a malformed canonical_camera; preflight refuses the model
            model_error = str(e)
    for text in warnings:
        print(text, file=sys.stderr)

    sim = None
    zenoh_spec, zenoh_connect = args.zenoh, None
    obstacles, body_radius, twin_meta = arena.obstacles, 0.1, {}
    known, surprise = arena.obstacles, []
    if args.sim:
        from sim.stack import SimStack  # imports nothing heavy of sim until the child starts

        try:
            sim = SimStack(arena=args.arena, seed=args.seed, faults=args.faults, host=args.sim_host,
                           goal=goal.body or None, surprise=args.surprise,
                           target=goal.position[:2] if goal.position is not None else None,
                           camera=str(Path(args.camera).resolve()) if args.camera else None,
                           video_latency_s=args.video_latency,
                           video_jitter_s=args.video_jitter).start()
        except Exception as e:
            print(f"tello-npe fly: --sim: {e}", file=sys.stderr)
            return EXIT_ABORTED
        host, port = sim.tello_address
        zenoh_spec, zenoh_connect = sim.zenoh_config, sim.zenoh_connect
        obstacles = sim.obstacles  # everything in the twin: what clearance and collisions are judged against
        known = sim.mapped_obstacles  # the twin's drawn layout of the arena's obstacles: known exactly
        surprise = sim.surprise_obstacles  # in the twin, unknown to the supervisor
        body_radius = sim.body_radius
        twin_meta = sim.info

    stamp = time.strftime("%Y%m%d-%H%M%S")
    log_path = Path(args.log) if args.log else Path(settings.log_dir) / (
        f"{stamp}-{'sim-' if args.sim else ''}{file_name_part(arena.name)}-{file_name_part(goal.text)}.mcap")
    if log_path.exists() and not args.log:
        log_path = log_path.with_name(log_path.stem + f"-{os.getpid()}.mcap")
    card = None if policy is None else policy.card
    metadata = {
        "twin": bool(args.sim), "argv": sys.argv, "arena": arena.name, "arena_source": str(arena.source),
        "goal": goal.text, "goal_body": goal.body or "", "goal_position": goal.position, "drone": args.drone,
        "model": args.model or "", "model_card": card or {}, "model_error": model_error or "",
        "config": {"supervisor": sup_cfg.to_dict(), "flight": asdict(settings)}, "versions": _versions(),
        "obstacles": obstacles_to_json(obstacles),  # Flight adds the supervisor's (`known`)
        "surprise_obstacles": obstacles_to_json(surprise), "body_radius": body_radius, "dry_run": bool(args.dry_run),
        "camera": {"file": args.camera or "", **asdict(camera_checked), "reprojected": view is not None},
        "camera_warnings": warnings,
        "observation": {} if policy is None else {
            "image_size": policy.image_size, "frame_stack": policy.frame_stack,
            "interval": policy.frame_interval, "goal_stack": policy.goal_stack,
            "distance_scale": float(policy.goal_features.get("distance_scale", DEFAULT_DISTANCE_SCALE))},
        "sim": twin_meta, "seed": args.seed if args.sim else None, "faults": args.faults or "",
        "tello": f"{host}:{port}",
    }

    wake = threading.Event()
    frames = FrameSlot(wake)
    link = poses = guard = None
    flight = None
    preflight_errors: list[str] = []
    try:
        try:
            from mocap.pose_source import PoseSource

            poses = PoseSource(zenoh_spec, connect=zenoh_connect)
            if goal.body:  # the goal stands still: a goal pose that jumps is a forgery, and counts as lost
                poses.mark_static(goal.body)
        except Exception as e:
            print(f"tello-npe fly: Zenoh ({zenoh_spec or 'loopback'}): {e}", file=sys.stderr)
            return EXIT_ABORTED
        try:
            link = TelloLink(host, port, on_frame=frames.put, takeoff_timeout=sup_cfg.takeoff_timeout)
        except OSError as e:
            print(f"tello-npe fly: djitellopy cannot bind its UDP ports 8889/8890/11111 ({e}); is another "
                  "program using a Tello on this host?", file=sys.stderr)
            return EXIT_ABORTED
        try:
            link.connect()
            link.start_video()
        except Exception as e:  # TelloException: no answer, no state
            preflight_errors.append(f"the Tello at {host}:{port} does not answer ({e})")
        if not args.dry_run and not args.no_guard:
            from tello_npe.flight.guard import GuardLink

            try:
                guard = GuardLink.start(host, port)
            except Exception as e:
                preflight_errors.append(f"the guard process did not start ({e}); --no-guard flies without it")
        flight = Flight(arena=arena, goal=goal, link=link, poses=poses, policy=policy, model_error=model_error,
                        supervisor_config=sup_cfg, settings=settings, drone=args.drone, dry_run=args.dry_run,
                        log_path=log_path, metadata=metadata, obstacles=known, clearance_obstacles=obstacles,
                        body_radius=body_radius, wake=wake, frames=frames, preflight_errors=tuple(preflight_errors),
                        quiet=args.quiet, warnings=tuple(warnings), view=view, guard=guard,
                        ground_truth=None if sim is None else (lambda: sim.report(announce=True)))
        return flight.run()
    finally:
        if guard is not None and flight is None:  # never flew: nothing for it to guard
            guard.end("ground", "PREFLIGHT")
        if link is not None:
            link.close()
        if poses is not None:
            try:
                poses.close()
            except Exception:
                pass
        if sim is not None:
            sim.stop()
