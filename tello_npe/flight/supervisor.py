"""The flight's safety supervisor: a pure state machine.

Every command the flight sends to the Tello is decided here, once per tick,
from what the loop observed (pose and its age, video age, Tello state age,
battery, goal, the policy's velocity, signals, exceptions). The supervisor
owns safety the way a framework does, so that the flight loop (or any other
script driving the drone) cannot forget a failsafe: the loop only reports
what it sees and sends what it is told.

Pure: no sockets, no threads, no clocks. Time is the `now` of each tick (a
monotonic clock in seconds, chosen by the caller), so every rule is testable
by feeding ticks.

States::

    PREFLIGHT --checks pass--> TAKING_OFF --takeoff ok--> FLYING <--> HOLDING
        |                          |                        |           |
        +--refused--> LANDED       +-------> LANDING <------+-----------+
                                               |
                                               +--the Tello says landed--> LANDED
                                               +--a fall was seen, down--> CRASHED
    any state in the air --second signal--> EMERGENCY

HOLDING is a hover (rc 0 0 0 0) with a reason. Some holds clear by
themselves (stale pose, late Tello state, stalled video, a non-finite policy
output); some lead to a landing after a short hover (a geofence breach, the
goal reached).

Fail-safe commands: a Tello flies its last rc until it hears another command
(up to its own auto-land after 15 s without one), so whenever the
supervisor leaves normal flight, or the link, state or pose is in doubt, it
sends rc 0 0 0 0: every hold is rc 0, a `land` goes out after an rc 0 (one
`Command`, `stop_first`), and every tick between land retries is rc 0, so
that a link that comes back carries "stop" first. With a `hold_horizon`
(the flight's: `tello_link.rc_hold_seconds(link_outage)`) every rc is clamped so that, held
that long, it neither leaves the geofence nor touches a known obstacle.

Landed means the Tello said so (its `ok` to a land, or its own state on the
ground), never the pose alone: a drone that fell is low too. A drop faster
than FALL_SPEED (mocap, else the Tello's vertical speed) is a fall: a crash.

Outcomes: ``success`` (goal reached, landed), ``aborted: <reason>`` (landed
or cut for any other reason, or a landing the Tello never confirmed),
``crashed: <how>`` (a fall was seen), ``refused: <reasons>`` (never took off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import Enum
from pathlib import Path
from typing import Sequence

import numpy as np

from tello_npe.geometry import ObstacleIndex, body_to_world, horizontal_nearest_point, world_to_body
from tello_npe.tomlfile import read_toml, table_values, within


class SupervisorConfigError(ValueError):
    """A supervisor setting that cannot be used; the message names the file and key."""


@dataclass(frozen=True)
class SupervisorConfig:
    """Every threshold of the supervisor. SI units (m, s, rad); TOML key `[supervisor]`, angles as `*_deg`.

    Each setting's range (`tomlfile.within`) is what a lab flight can use; a value outside it is a typo or a
    unit mistake and is refused with the file and key. How the settings relate is `__post_init__`'s.
    """

    min_battery_takeoff: float = field(default=25.0, metadata=within(0, 100, "%"))
    """Preflight refuses to take off below this battery level (percent)."""
    min_battery_flight: float = field(default=12.0, metadata=within(0, 100, "%"))
    """In flight, the drone lands when the battery falls below this level (percent)."""
    pose_hold_age: float = field(default=0.3, metadata=within(0.02, 5, "s"))
    """Drone pose older than this (s): hover until a fresh pose arrives. Also preflight's freshness."""
    pose_land_age: float = field(default=2.0, metadata=within(0.05, 10, "s"))
    """Drone pose older than this (s): land."""
    video_hold_age: float = field(default=1.0, metadata=within(0.05, 10, "s"))
    """No new video frame for this long (s): hover. Also preflight's freshness for video."""
    video_land_age: float = field(default=3.0, metadata=within(0.1, 30, "s"))
    """No new video frame for this long (s): land."""
    state_land_age: float = field(default=1.0, metadata=within(0.1, 15, "s"))
    """No Tello state packet for this long (s): land (the land command is retried)."""
    geofence_margin: float = field(default=0.3, metadata=within(0, 5, "m"))
    """The geofence is the arena's bounds shrunk by this much on every side (m); it must leave room inside
    them, which `tello_npe.flight.fly.load_config` checks against the arena."""
    breach_tolerance: float = field(default=0.1, metadata=within(0, 1, "m"))
    """How far (m) the drone may drift past the geofence (momentum) before it counts as a breach."""
    prediction_horizon: float = field(default=1.0, metadata=within(0.05, 5, "s"))
    """Commands are clamped so that position + velocity * horizon stays inside the geofence (s)."""
    breach_hold: float = field(default=1.0, metadata=within(0, 10, "s"))
    """After a geofence breach, hover this long (s), then land."""
    goal_radius: float = field(default=0.5, metadata=within(0.05, 5, "m"))
    """Goal reached when the horizontal distance to it is below this (m), unless the goal has its own radius."""
    goal_hold: float = field(default=0.5, metadata=within(0, 10, "s"))
    """After reaching the goal, hover this long (s), then land."""
    obstacle_keep_out: float = field(default=0.15, metadata=within(0, 2, "m"))
    """Known obstacles (the arena file's, or the twin's): the velocity towards each is clamped so that the
    drone's body stays this far (m) from its surface `obstacle_horizon` seconds ahead; it may still slide
    along or back away. 0 keeps it only out of the obstacle itself."""
    obstacle_horizon: float = field(default=0.5, metadata=within(0.05, 5, "s"))
    """Look-ahead (s) of the obstacle keep-out: at 1 m/s the clamp begins this many metres before it."""
    link_outage: float = field(default=5.0, metadata=within(0, 15, "s"))
    """The longest Wi-Fi outage (s) the flight rides out without leaving the geofence or touching a known obstacle:
    a Tello flies its last rc until it hears another command, so every rc is slowed until, held this long plus a
    stop (`tello_link.rc_hold_seconds`), it stays clear. The default is the mock's `link-loss` outage
    (`tello_link.LINK_OUTAGE_S`). It is paid for in speed: in the 8 x 7 m lab it slows nearly every command, and
    the policy, which trained at full speed, then misses more boxes nobody mapped (docs/flight.md, "The link
    outage a flight rides out")."""
    max_flight_time: float = field(default=90.0, metadata=within(1, 900, "s"))
    """Land after this long in the air (s), counted from the takeoff command (a Tello battery lasts ~13 min)."""
    dry_run_time: float = field(default=5.0, metadata=within(0.5, 600, "s"))
    """A dry run (`fly --dry-run`) lets the policy decide this long (s) with the motors off, then ends: "dry run
    ok" when it decided at least once, aborted when it never could."""
    max_horizontal_speed: float = field(default=1.0, metadata=within(0.05, 5, "m/s"))
    """Horizontal speed commands are capped to this norm (m/s)."""
    max_vertical_speed: float = field(default=0.5, metadata=within(0.05, 2, "m/s"))
    """Vertical speed commands are capped to this (m/s)."""
    max_yaw_rate: float = field(default=math.radians(90.0), metadata=within(1, 360, "deg/s", degrees=True))
    """Yaw rate commands are capped to this (rad/s; TOML `max_yaw_rate_deg` in deg/s)."""
    nonfinite_land_count: int = field(default=10, metadata=within(1, 1000))
    """This many non-finite policy outputs in a row: land (fewer: hover, record, continue)."""
    preflight_timeout: float = field(default=10.0, metadata=within(0.5, 120, "s"))
    """Preflight waits this long (s) for pose, video, Tello state and goal before refusing."""
    takeoff_timeout: float = field(default=15.0, metadata=within(1, 60, "s"))
    """The takeoff command must be confirmed within this long (s), else land."""
    land_retry: float = field(default=1.0, metadata=within(0.1, 10, "s"))
    """While landing, resend the land command this often (s) until it is confirmed."""
    landed_height: float = field(default=0.15, metadata=within(0, 1, "m"))
    """A fresh pose below this height (m) for `landed_settle` counts as landed."""
    landed_settle: float = field(default=1.0, metadata=within(0, 10, "s"))
    """How long (s) the drone must stay below `landed_height` to count as landed."""
    landing_timeout: float = field(default=20.0, metadata=within(1, 120, "s"))
    """Give up waiting for the landing to be confirmed after this long (s) (the Tello lands by itself after 15 s without commands)."""

    def __post_init__(self) -> None:
        """The settings against each other (each on its own is checked when read, by its range)."""
        for low, high in (("pose_hold_age", "pose_land_age"), ("video_hold_age", "video_land_age"),
                          ("min_battery_flight", "min_battery_takeoff")):
            if getattr(self, low) > getattr(self, high):
                raise SupervisorConfigError(
                    f"supervisor setting '{low}' ({getattr(self, low)}) must not exceed '{high}' ({getattr(self, high)})")

    @classmethod
    def from_dict(cls, data: dict, source: str = "<memory>") -> "SupervisorConfig":
        """Settings from a mapping (a TOML table); unknown keys and bad values name `source` and the key."""
        values = table_values(cls, data, source, "[supervisor] ", SupervisorConfigError)
        try:
            return cls(**values)
        except SupervisorConfigError as e:
            raise SupervisorConfigError(f"{source}: [supervisor] {e}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> "SupervisorConfig":
        """Read the `[supervisor]` table of a TOML file (a file with only top-level keys also works)."""
        data = read_toml(path, SupervisorConfigError)
        table = data.get("supervisor", data)
        if not isinstance(table, dict):
            raise SupervisorConfigError(f"{path}: [supervisor] must be a table, got {table!r}")
        return cls.from_dict(table, str(path))

    def to_dict(self) -> dict:
        """The settings as TOML keys (angles in degrees), e.g. for a flight log's metadata."""
        out = {}
        for f in fields(self):
            value, degrees = getattr(self, f.name), f.metadata.get("degrees")
            out[f"{f.name}_deg" if degrees else f.name] = math.degrees(value) if degrees else value
        return out


# -- geofence ---------------------------------------------------------------------------------------

_EPS = 1e-9  # m

# -- what the supervisor takes for a fall, and for a link in doubt (not [supervisor] settings yet) --------

FALL_SPEED = 1.5
"""m/s: a drop faster than this (over FALL_WINDOW) is a fall, not a landing: the Tello lands at about 0.5 m/s and
the rc descent is capped at `max_vertical_speed` (0.5 m/s); a Tello that hits something tumbles down at g (from
1 m it reaches 1.5 m/s after 0.15 m, 0.3 s before the floor)."""
FALL_WINDOW = 0.1
"""s: the drop is measured between poses at least this far apart (one mocap glitch is not a fall)."""
STATE_HOLD_AGE = 0.5
"""s: no Tello state packet for this long (it sends 10 a second): the link is in doubt: hover (rc 0 0 0 0) until
state comes again, and land at `state_land_age`. Also how fresh the Tello's state must be to count as its word."""


@dataclass(frozen=True)
class Geofence:
    """An axis-aligned box in the world frame that the drone must stay inside."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @classmethod
    def from_bounds(cls, bounds_min: Sequence[float], bounds_max: Sequence[float], margin: float) -> "Geofence":
        """The arena's bounds shrunk by `margin` on every side."""
        lo = np.asarray(bounds_min, dtype=float).reshape(3) + margin
        hi = np.asarray(bounds_max, dtype=float).reshape(3) - margin
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(f"geofence bounds must be finite, got {bounds_min} .. {bounds_max}")
        if np.any(lo > hi):
            raise ValueError(f"geofence margin {margin} m leaves nothing of the bounds {list(bounds_min)} .. "
                             f"{list(bounds_max)}")
        return cls(tuple(float(v) for v in lo), tuple(float(v) for v in hi))

    def excess(self, position: Sequence[float], horizontal_only: bool = False) -> float:
        """How far (m) a position lies outside the fence on its worst axis (<= 0 inside)."""
        n = 2 if horizontal_only else 3
        worst = -math.inf
        for i in range(n):
            p = float(position[i])
            worst = max(worst, self.lo[i] - p, p - self.hi[i])
        if horizontal_only:  # still never above the ceiling
            worst = max(worst, float(position[2]) - self.hi[2])
        return worst

    def contains(self, position: Sequence[float], horizontal_only: bool = False, tolerance: float = 0.0) -> bool:
        return self.excess(position, horizontal_only) <= tolerance

    def clamp_world_velocity(self, position: Sequence[float], velocity: Sequence[float], horizon: float,
                             axes: int = 3) -> tuple[tuple[float, float, float], bool]:
        """Clamp a world velocity so that position + velocity * horizon stays inside the fence.

        Each axis is clamped on its own (the drone slides along a wall rather
        than stopping). A drone already outside on an axis is only allowed to
        move back in. Returns the clamped velocity and whether it changed.
        """
        out = [float(v) for v in velocity]
        changed = False
        for i in range(axes):
            p = float(position[i])
            # aim a nanometre inside, so that floating-point rounding (here, and in the rotation
            # back to the body frame) can never put the prediction outside
            lo, hi = self.lo[i] + _EPS, self.hi[i] - _EPS
            if lo > hi:
                lo = hi = 0.5 * (self.lo[i] + self.hi[i])
            v = min(max(out[i], (lo - p) / horizon), (hi - p) / horizon)
            if v != out[i]:
                changed = True
                out[i] = v
        return (out[0], out[1], out[2]), changed


def keep_out_velocity(position: Sequence[float], velocity: Sequence[float], obstacles, keep_out: float,
                      horizon: float, body_radius: float = 0.0,
                      hold_horizon: float | None = None) -> tuple[tuple[float, float], bool]:
    """Clamp a world horizontal velocity so that no obstacle comes within `keep_out` of the body `horizon` ahead.

    Per obstacle (nearest first), only the component towards its nearest point is limited, to
    (clearance - keep_out) / horizon, or 0 once inside the keep-out: the drone slides along a face
    or backs away, as along the geofence. Obstacles whose top is below the body by more than
    `keep_out` can be flown over and are ignored. Returns the velocity and whether it changed.

    `hold_horizon` (s): the command may stay in force this long when nothing follows it (a Tello flies
    its last rc until it hears another command). The velocity (after the keep-out above) is then
    also slowed, keeping its direction, so that the straight path it flies in `hold_horizon` keeps
    `keep_out` from every one of these obstacles (`held_velocity`): passing beside an obstacle costs
    nothing, heading at one costs speed.
    """
    px, py, pz = float(position[0]), float(position[1]), float(position[2])
    vx, vy = float(velocity[0]), float(velocity[1])
    near = []
    for o in obstacles:
        if pz - body_radius - o.height > keep_out:
            continue
        qx, qy, signed = horizontal_nearest_point(px, py, o)
        near.append((signed - body_radius, qx, qy, signed, o))
    changed = False
    for gap, qx, qy, signed, o in sorted(near, key=lambda n: n[0]):
        nx, ny = px - qx, py - qy  # outward normal at the nearest point (inward when inside)
        norm = math.hypot(nx, ny)
        if norm < 1e-9:
            nx, ny = px - o.x, py - o.y
            norm = math.hypot(nx, ny)
            if norm < 1e-9:
                continue
        elif signed < 0.0:
            nx, ny = -nx, -ny
        nx, ny = nx / norm, ny / norm
        approach = -(vx * nx + vy * ny)  # m/s towards the obstacle
        allowed = max(0.0, (gap - keep_out) / horizon)
        if approach > allowed:
            vx, vy = vx + (approach - allowed) * nx, vy + (approach - allowed) * ny
            changed = True
    if hold_horizon is not None:
        (vx, vy), held = held_velocity(position, (vx, vy), obstacles, hold_horizon, body_radius, keep_out)
        changed = changed or held
    return (vx, vy), changed


def held_velocity(position: Sequence[float], velocity: Sequence[float], obstacles, hold_horizon: float,
                  body_radius: float = 0.0, keep_out: float = 0.0) -> tuple[tuple[float, float], bool]:
    """Slow a world horizontal velocity, keeping its direction, so that held for `hold_horizon` its straight
    path ends before the body comes within `keep_out` of an obstacle (`held_free_distance`): the keep-out's
    clearance is the margin for what the straight line leaves out (the drone's velocity lag bending the
    start of the path, the rc's whole units). Obstacles whose top is below the body by more than `keep_out`
    are flown over, as in `keep_out_velocity`. Scaling towards zero keeps every bound the velocity met
    before (a keep-out's approach limits, a geofence clamp from inside or outside), so this goes last.
    Returns the velocity and whether it changed."""
    px, py, pz = float(position[0]), float(position[1]), float(position[2])
    vx, vy = float(velocity[0]), float(velocity[1])
    speed = math.hypot(vx, vy)
    reach = speed * hold_horizon
    if reach <= 1e-9:
        return (vx, vy), False
    near = [o for o in obstacles if pz - body_radius - o.height <= keep_out]
    free = held_free_distance((px, py), (vx / speed, vy / speed), near, body_radius + keep_out, reach)
    if free >= reach:
        return (vx, vy), False
    k = max(0.0, free - _HELD_MARGIN) / reach
    return (vx * k, vy * k), True


_HELD_MARGIN = 1e-3  # m: a held path ends this much short of contact (the tracing's own tolerance)


def held_free_distance(start: Sequence[float], direction: Sequence[float], obstacles, body_radius: float,
                       limit: float) -> float:
    """How far (m, up to `limit`) a body of `body_radius` can move from `start` along the unit horizontal
    `direction` before it touches one of `obstacles`' footprints. Pure.

    Per obstacle, by sphere tracing: step by the current clearance, which nothing can be nearer than,
    until the clearance is (nearly) 0 (contact there) or the path is past `limit`. The footprints are
    convex, so along a straight line the clearance first falls then rises: a body already touching
    one that moves away from it is free. A path that grazes an obstacle without converging in 100
    steps counts as touching where it stopped (conservative)."""
    px, py = float(start[0]), float(start[1])
    ux, uy = float(direction[0]), float(direction[1])
    best = limit
    for o in obstacles:
        qx, qy, signed = horizontal_nearest_point(px, py, o)
        gap = signed - body_radius
        if gap <= 1e-6:
            nx, ny = px - qx, py - qy
            if signed < 0.0:
                nx, ny = -nx, -ny
            if nx * ux + ny * uy >= 0.0:  # touching (or inside) and moving away, or along
                continue
            return 0.0
        t = 0.0
        for _ in range(100):
            if t >= best:
                break
            gap = horizontal_nearest_point(px + ux * t, py + uy * t, o)[2] - body_radius
            if gap < 1e-4:
                best = min(best, t)
                break
            t += gap
        else:
            best = min(best, t)
    return best


# -- ticks in, decisions out ------------------------------------------------------------------------


class State(str, Enum):
    PREFLIGHT = "PREFLIGHT"
    TAKING_OFF = "TAKING_OFF"
    FLYING = "FLYING"
    HOLDING = "HOLDING"
    LANDING = "LANDING"
    LANDED = "LANDED"
    CRASHED = "CRASHED"
    EMERGENCY = "EMERGENCY"


class Action(str, Enum):
    """What to send to the drone this tick."""

    NONE = "none"  # nothing (waiting on the ground, a takeoff or land in progress)
    RC = "rc"  # the (clamped) velocity in Command.velocity
    HOVER = "hover"  # rc 0 0 0 0
    TAKEOFF = "takeoff"
    LAND = "land"  # rc 0 0 0 0, then land: a Tello that hears the land late (link back) has stopped first
    EMERGENCY = "emergency"  # motors off


@dataclass(frozen=True)
class Command:
    action: Action
    velocity: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    """Body frame: vx forward, vy left, vz up (m/s), yaw rate CCW (rad/s). Zero unless action is RC."""
    clamped: bool = False
    """True when the geofence or a speed cap changed the requested velocity."""
    fenced: bool = False
    """True when the geofence clamp changed it."""
    kept_out: bool = False
    """True when the obstacle keep-out changed it."""

    def rc(self, scale=None) -> tuple[int, int, int, int] | None:
        """The Tello rc values to send (a right, b forward, c up, d yaw clockwise), or None for actions that
        are not rc (takeoff, land, emergency, nothing)."""
        if self.action is Action.HOVER:
            return (0, 0, 0, 0)
        if self.action is not Action.RC:
            return None
        from tello_npe.actions import RcScale, velocity_to_rc

        return velocity_to_rc(*self.velocity, scale or RcScale())

    @property
    def stop_first(self) -> bool:
        """Send rc 0 0 0 0 before this command (a land): a Tello keeps flying its last rc until told otherwise,
        and a link that comes back must hear "stop" first, whichever datagram it carries first."""
        return self.action is Action.LAND

    def sdk(self, scale=None) -> tuple[str, ...]:
        """The SDK datagrams this command means, in order (what the flight loop sends)."""
        if self.action is Action.NONE:
            return ()
        if self.action in (Action.RC, Action.HOVER):
            return ("rc {} {} {} {}".format(*self.rc(scale)),)
        return (("rc 0 0 0 0",) if self.stop_first else ()) + (self.action.value,)


@dataclass(frozen=True)
class Outcome:
    kind: str  # "success" | "aborted" | "refused" | "crashed" (the drone fell: mocap or the Tello saw it)
    reason: str = ""

    @property
    def success(self) -> bool:
        return self.kind == "success"

    def __str__(self) -> str:
        return self.kind if not self.reason else f"{self.kind}: {self.reason}"


@dataclass(frozen=True)
class Inputs:
    """What the flight loop observed at one tick. Ages are seconds since the newest sample; None: never."""

    now: float
    position: Sequence[float] | None = None  # drone, world (x, y, z) m
    yaw: float | None = None  # drone heading, rad CCW
    pose_age: float | None = None
    pose_time: float | None = None
    """s: the drone pose's camera exposure on the bridge's clock (wire.Pose.capture_time_ns); only differences
    between poses are read (the fall rule), so no clock agreement is needed. None: time poses by arrival."""
    video_age: float | None = None
    state_age: float | None = None  # Tello state packets
    battery: float | None = None  # percent
    goal: Sequence[float] | None = None  # goal position, world; None: unknown
    goal_radius: float | None = None  # None: the config's goal_radius
    goal_age: float | None = None  # of a tracked goal's pose; None: fixed coordinates (never stale)
    velocity: Sequence[float] | None = None
    """The policy's command this tick (vx, vy body m/s, vz m/s, yaw rate rad/s); None: no new decision
    (the last command is kept, re-clamped against the current pose)."""
    signals: Sequence[str] = ()  # names of the interrupts received so far (SIGINT, SIGTERM)
    fault: str | None = None  # an exception in the loop, as text
    model_error: str | None = None  # the policy could not be loaded or checked
    preflight_errors: Sequence[str] = ()  # other reasons found by the loop not to take off (drone not answering)
    takeoff_result: str | None = None  # None: pending; "ok"; anything else: the error
    landed: bool = False  # the Tello answered `ok` to a land command
    tello_height: float | None = None  # m, the Tello's own height (state `h`, above the takeoff point)
    tello_tof: float | None = None  # m, its time-of-flight sensor to the floor (state `tof`; 0.1 standing)
    tello_vz: float | None = None  # m/s up, its own vertical speed (state `vgz`, which is positive down)
    policy_fault: str | None = None
    """The policy's output this tick cannot be flown (non-finite Q-values, outputs unlike its card): land."""


@dataclass(frozen=True)
class Decision:
    state: State
    reason: str
    command: Command
    outcome: Outcome | None = None
    changed: bool = False  # the state or its reason changed at this tick
    events: tuple[str, ...] = ()  # notable things at this tick, for the log
    waiting: tuple[str, ...] = ()  # preflight: what it is still waiting for


@dataclass(frozen=True)
class Transition:
    time: float
    state: State
    reason: str


_HOVER = Command(Action.HOVER)
_NONE = Command(Action.NONE)


def _finite(values) -> bool:
    try:
        return all(math.isfinite(float(v)) for v in values)
    except (TypeError, ValueError):
        return False


def _age(age: float | None) -> str:
    return "never" if age is None else f"{age:.2f} s ago"


def _for(age: float | None) -> str:
    return "ever" if age is None else f"{age:.2f} s"


class Supervisor:
    """Decides every command of one flight. Call `step(inputs)` once per loop tick.

    `hold_horizon` (s): how long a command may stay in force when nothing follows it (a Tello flies its
    last rc until it hears another command, up to its own auto-land; `tello_link.rc_hold_seconds`). The geofence
    clamp then keeps `position + v * hold_horizon` inside the fence (instead of `prediction_horizon`, when
    longer) and the keep-out keeps the held command off every obstacle. None: only `prediction_horizon`
    and `obstacle_horizon`, for a drone that stops by itself when its commands stop.

    The obstacles are indexed once (`tello_npe.geometry.ObstacleIndex`): at each tick the keep-out and the
    held-command check run over the few obstacles that can act on that command (`_near_keep_out`,
    `_near_held`), which gives the command computed over all of them, bit for bit
    (tests/test_flight_latency.py), at a cost that does not grow with the arena.
    """

    def __init__(self, config: SupervisorConfig, geofence: Geofence, dry_run: bool = False,
                 obstacles: Sequence = (), body_radius: float = 0.0, hold_horizon: float | None = None):
        if hold_horizon is not None and not (math.isfinite(hold_horizon) and hold_horizon > 0):
            raise ValueError(f"hold_horizon must be a positive number of seconds, got {hold_horizon!r}")
        self.hold_horizon = hold_horizon
        self.config = config
        self.geofence = geofence
        self.obstacles, self.body_radius = tuple(obstacles), float(body_radius)  # for the keep-out
        self.index = ObstacleIndex(self.obstacles)  # the few obstacles that can matter at a tick (_clamp)
        self.dry_run = dry_run
        self.state = State.PREFLIGHT
        self.reason = "waiting for preflight checks"
        self.outcome: Outcome | None = None
        self.transitions: list[Transition] = []
        self.nonfinite_count = 0  # over the whole flight
        self.clamp_count = 0  # ticks whose command the geofence clamped
        self.keep_out_count = 0  # ticks whose command the obstacle keep-out clamped
        self._fencing = False
        self._keeping_out = False
        self._goal_stale = False
        self._started: float | None = None
        self._takeoff_time: float | None = None
        self.dry_run_decisions = 0  # policy decisions a dry run saw
        self._bad_pose_since: float | None = None  # since when the drone's poses are not finite
        self._landing_since: float | None = None
        self._last_land_sent: float | None = None
        self._low_since: float | None = None
        self._latched: tuple[str, float] | None = None  # ("breach" | "goal", since)
        self._nonfinite_run = 0
        self._last_velocity = (0.0, 0.0, 0.0, 0.0)
        self._goal_reached = False
        self._landing_breach = False
        self._heights: list[tuple[float, float]] = []  # (sample time, z) of the fresh drone poses, last second
        self._fall: str | None = None  # how the drone was seen to fall (a crash)
        self._tello_low_since: float | None = None
        self._seen_falling: str | None = None  # this tick's fall, if any (see _watch_fall)
        self._confirmed = False  # LANDED on the Tello's word

    # -- public --------------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self.state in (State.LANDED, State.CRASHED, State.EMERGENCY)

    @property
    def landing_confirmed(self) -> bool:
        """The flight ended on the ground by the Tello's own word (its `land` reply or its state)."""
        return self.state is State.LANDED and self._confirmed

    def flight_time(self, now: float) -> float:
        return 0.0 if self._takeoff_time is None else now - self._takeoff_time

    def step(self, x: Inputs) -> Decision:
        if self._started is None:
            self._started = x.now
        before = (self.state, self.reason)
        events: list[str] = []
        handler = {
            State.PREFLIGHT: self._preflight,
            State.TAKING_OFF: self._taking_off,
            State.FLYING: self._airborne,
            State.HOLDING: self._airborne,
            State.LANDING: self._landing,
            State.LANDED: self._landed,
            State.CRASHED: self._landed,
            State.EMERGENCY: self._emergency,
        }[self.state]
        if self.state in (State.TAKING_OFF, State.FLYING, State.HOLDING, State.LANDING) and not self.dry_run:
            self._seen_falling = self._watch_fall(x)
        else:
            self._seen_falling = None
        command, waiting = handler(x, events)
        changed = (self.state, self.reason) != before
        if changed:
            self.transitions.append(Transition(x.now, self.state, self.reason))
        return Decision(self.state, self.reason, command, self.outcome, changed, tuple(events), tuple(waiting))

    # -- transitions ---------------------------------------------------------------------------------

    def _go(self, state: State, reason: str) -> None:
        self.state, self.reason = state, reason

    def _land(self, x: Inputs, reason: str, events: list[str]) -> tuple[Command, tuple]:
        if self.outcome is None:
            self.outcome = Outcome("success") if self._goal_reached else Outcome("aborted", reason)
        self._go(State.LANDING, reason)
        self._landing_since = x.now
        self._low_since = None
        if self.dry_run:
            self._go(State.LANDED, f"{reason} (dry run: nothing to land)")
            return _NONE, ()
        self._last_land_sent = x.now
        events.append("land command")
        return Command(Action.LAND), ()

    def _emergency_now(self, reason: str) -> tuple[Command, tuple]:
        self.outcome = Outcome("aborted", reason)
        self._go(State.EMERGENCY, reason)
        return Command(Action.EMERGENCY), ()

    def _signal_or_fault(self, x: Inputs, events: list[str]):
        """The common exits: a second signal cuts the motors, a first one or a fault lands."""
        if len(x.signals) >= 2:
            return self._emergency_now(f"second interrupt ({x.signals[1]}): emergency stop")
        if len(x.signals) == 1:
            return self._land(x, f"{x.signals[0]} received", events)
        if x.fault:
            return self._land(x, f"exception: {x.fault}", events)
        return None

    # -- per state -----------------------------------------------------------------------------------

    def _preflight_problems(self, x: Inputs) -> tuple[list[str], list[str]]:
        """(final refusals, things still awaited)."""
        c, final, waiting = self.config, [], []
        if x.model_error:
            final.append(f"model invalid: {x.model_error}")
        final.extend(x.preflight_errors)
        if x.battery is None or x.state_age is None or x.state_age > c.state_land_age:
            waiting.append(f"no Tello state (last {_age(x.state_age)})")
        elif x.battery < c.min_battery_takeoff:
            final.append(f"battery {x.battery:.0f}% is below the {c.min_battery_takeoff:.0f}% needed to take off")
        pose_ok = x.position is not None and x.yaw is not None and x.pose_age is not None \
            and x.pose_age <= c.pose_hold_age and _finite(x.position) and _finite([x.yaw])
        if not pose_ok:
            waiting.append(f"no fresh pose of the drone (last {_age(x.pose_age)})")
        elif not self.geofence.contains(x.position, horizontal_only=True):
            p = x.position
            final.append(f"drone at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) is outside the geofence "
                         f"{_box(self.geofence)}")
        if x.video_age is None or x.video_age > c.video_hold_age:
            waiting.append(f"no video (last frame {_age(x.video_age)})")
        if x.goal is None or not _finite(x.goal):
            waiting.append("goal unknown")
        elif x.goal_age is not None and x.goal_age > c.pose_hold_age:
            waiting.append(f"no fresh pose of the goal (last {_age(x.goal_age)})")  # tracked now, not once
        else:
            g = x.goal
            if not self.geofence.contains((g[0], g[1], self.geofence.lo[2]), horizontal_only=True):
                final.append(f"goal at ({g[0]:.2f}, {g[1]:.2f}) is outside the geofence {_box(self.geofence)}")
            elif pose_ok and self._at_goal(x):
                final.append("the drone is already within the goal's radius")
        return final, waiting

    def _preflight(self, x: Inputs, events: list[str]):
        if x.signals or x.fault:
            why = f"{x.signals[0]} received" if x.signals else f"exception: {x.fault}"
            self.outcome = Outcome("aborted", f"{why} before takeoff")
            self._go(State.LANDED, self.outcome.reason)
            return _NONE, ()
        final, waiting = self._preflight_problems(x)
        if final or (waiting and x.now - self._started >= self.config.preflight_timeout):
            reasons = final + waiting
            self.outcome = Outcome("refused", "; ".join(reasons))
            self._go(State.LANDED, f"preflight refused: {'; '.join(reasons)}")
            return _NONE, reasons
        if waiting:
            self.reason = "waiting: " + "; ".join(waiting)
            return _NONE, waiting
        self._takeoff_time = x.now
        if self.dry_run:
            self._go(State.FLYING, "dry run: preflight passed, takeoff skipped")
            return _HOVER, ()
        self._go(State.TAKING_OFF, "preflight passed")
        events.append("takeoff command")
        return Command(Action.TAKEOFF), ()

    def _taking_off(self, x: Inputs, events: list[str]):
        c = self.config
        out = self._signal_or_fault(x, events)
        if out:
            return out
        if self._seen_falling:
            return self._crash(x, self._seen_falling, events)
        if x.takeoff_result is not None and x.takeoff_result != "ok":
            return self._land(x, f"takeoff failed: {x.takeoff_result}", events)
        if x.state_age is None or x.state_age > c.state_land_age:
            return self._land(x, f"no Tello state for {_for(x.state_age)}", events)
        if x.pose_age is None or x.pose_age > c.pose_land_age:
            return self._land(x, f"drone pose lost ({_age(x.pose_age)})", events)
        if x.video_age is None or x.video_age > c.video_land_age:
            return self._land(x, f"video lost ({_age(x.video_age)})", events)
        if x.position is not None and not self.geofence.contains(x.position, True, c.breach_tolerance):
            return self._land(x, "geofence breach during takeoff", events)
        if x.takeoff_result == "ok":
            self._go(State.FLYING, "takeoff complete")
            return _HOVER, ()
        if x.now - self._takeoff_time > c.takeoff_timeout:
            return self._land(x, f"takeoff not confirmed within {c.takeoff_timeout:.0f} s", events)
        return _NONE, ()

    def _hold(self, reason: str) -> tuple[Command, tuple]:
        self._go(State.HOLDING, reason)
        return _HOVER, ()

    def _airborne(self, x: Inputs, events: list[str]):
        c = self.config
        out = self._signal_or_fault(x, events)
        if out:
            return out
        if self._seen_falling:
            return self._crash(x, self._seen_falling, events)
        if x.policy_fault:  # a model that answers NaN (or off its card) once is broken, not unlucky: land at once
            self.nonfinite_count += "non-finite" in x.policy_fault
            events.append(f"policy fault: {x.policy_fault}")
            return self._land(x, f"policy output unusable: {x.policy_fault}", events)
        if x.state_age is None or x.state_age > c.state_land_age:
            return self._land(x, f"no Tello state for {_for(x.state_age)}", events)
        if x.battery is not None and x.battery < c.min_battery_flight:
            return self._land(x, f"battery low ({x.battery:.0f}% < {c.min_battery_flight:.0f}%)", events)
        if self.flight_time(x.now) > c.max_flight_time:
            return self._land(x, f"flight time limit ({c.max_flight_time:.0f} s)", events)
        if self.dry_run:
            if x.velocity is not None:
                self.dry_run_decisions += 1
            if self.flight_time(x.now) > c.dry_run_time:
                n = self.dry_run_decisions
                self.outcome = Outcome("success", f"dry run ok: preflight passed and the policy decided {n} times "
                                                  f"in {c.dry_run_time:g} s with the motors off") if n else \
                    Outcome("aborted", f"dry run: the policy never decided in {c.dry_run_time:g} s (no frame, pose or "
                                       "goal reached it)")
                return self._land(x, "dry run over", events)
        if x.pose_age is None or x.pose_age > c.pose_land_age or x.position is None or x.yaw is None:
            return self._land(x, f"drone pose lost ({_age(x.pose_age)})", events)
        finite_pose = _finite(x.position) and _finite([x.yaw])
        if finite_pose:
            self._bad_pose_since = None
        else:  # a stream of NaN poses is no pose at all: it lands by the pose-loss rule, fresh or not
            self._bad_pose_since = x.now if self._bad_pose_since is None else self._bad_pose_since
            if x.now - self._bad_pose_since > c.pose_land_age:
                return self._land(x, f"drone pose not finite for {x.now - self._bad_pose_since:.1f} s", events)
        if x.video_age is None or x.video_age > c.video_land_age:
            return self._land(x, f"video lost (last frame {_age(x.video_age)})", events)
        if self._latched is not None:
            kind, since = self._latched
            hold = c.breach_hold if kind == "breach" else c.goal_hold
            if x.now - since >= hold:
                return self._land(x, "goal reached" if kind == "goal" else self.reason, events)
            return _HOVER, ()
        if x.pose_age > c.pose_hold_age or not (_finite(x.position) and _finite([x.yaw])):
            return self._hold(f"drone pose stale (older than {c.pose_hold_age:g} s)")
        late = min(STATE_HOLD_AGE, c.state_land_age)
        if x.state_age > late:  # the link is in doubt: stop now, so that rc 0 is what a link coming back carries
            return self._hold(f"Tello state late (none for {late:g} s)")
        excess = self.geofence.excess(x.position, horizontal_only=self.dry_run)
        if excess > c.breach_tolerance:
            self._latched = ("breach", x.now)
            events.append(f"geofence breach by {excess:.2f} m")
            p = x.position
            return self._hold(f"geofence breach at ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}), {excess:.2f} m outside")
        if x.goal is not None and _finite(x.goal) and self._at_goal(x):
            self._goal_reached = True
            self.outcome = Outcome("success")
            self._latched = ("goal", x.now)
            events.append("goal reached")
            return self._hold("goal reached")
        if x.video_age > c.video_hold_age:
            return self._hold(f"video stalled (no frame for {c.video_hold_age:g} s)")
        goal_stale = x.goal_age is not None and x.goal_age > c.pose_land_age
        if goal_stale and not self._goal_stale:  # a goal box stands still: fly on to its last pose
            events.append(f"goal pose stale ({_age(x.goal_age)}): flying to its last position")
        self._goal_stale = goal_stale
        velocity = self._last_velocity if x.velocity is None else tuple(x.velocity)
        if len(velocity) != 4 or not _finite(velocity):
            self.nonfinite_count += 1
            self._nonfinite_run += 1
            events.append(f"non-finite policy output {list(velocity)!r}")
            if self._nonfinite_run >= c.nonfinite_land_count:
                return self._land(x, f"{self._nonfinite_run} non-finite policy outputs in a row", events)
            return self._hold("non-finite policy output")
        self._nonfinite_run = 0
        command = self._clamp(x, velocity)
        if x.velocity is not None:
            self._last_velocity = tuple(float(v) for v in x.velocity)
        if command.fenced:
            self.clamp_count += 1
            if not self._fencing:  # one event when a clamp starts, not one per tick
                events.append("geofence clamp")
        self._fencing = command.fenced
        if command.kept_out:
            self.keep_out_count += 1
            if not self._keeping_out:
                events.append("obstacle keep-out clamp")
        self._keeping_out = command.kept_out
        self._go(State.FLYING, "dry run" if self.dry_run else "policy")
        return command, ()

    def _landing(self, x: Inputs, events: list[str]):
        """Land, and say how it ended by the Tello's word, never by the pose alone: a drone that fell is low too.

        LANDED when the Tello answers `ok` to a land, or when its own state (fresh) puts it on the ground (`h`
        and `tof` below `landed_height`, not moving vertically) for `landed_settle`, and no fall was seen.
        CRASHED when a fall was seen (mocap dropping faster than FALL_SPEED, or the Tello's own vertical speed
        saying so), once the drone is down. Until then: `land` (after rc 0 0 0 0) every `land_retry` s and rc
        0 0 0 0 on every tick between, so that a link that comes back carries "stop" first."""
        c = self.config
        if len(x.signals) >= 2:
            return self._emergency_now(f"second interrupt ({x.signals[1]}): emergency stop")
        if x.landed and self._fall is None:
            self._confirmed = True
            self._go(State.LANDED, "landing confirmed by the Tello (land: ok)")
            return _NONE, ()
        if self._seen_falling and self._fall is None:
            self._record_fall(self._seen_falling, events)
        fresh = x.position is not None and x.pose_age is not None and x.pose_age <= c.pose_hold_age \
            and _finite(x.position)
        if fresh and not self._landing_breach:
            excess = self.geofence.excess(x.position, horizontal_only=True)
            if excess > c.breach_tolerance:  # drifting out while landing (e.g. commands lost): not a success
                self._landing_breach = True
                events.append(f"geofence breach by {excess:.2f} m while landing")
                if self.outcome is not None and self.outcome.success:
                    self.outcome = Outcome("aborted", "geofence breach while landing")
        pose_low = fresh and float(x.position[2]) < c.landed_height
        self._low_since = (x.now if self._low_since is None else self._low_since) if pose_low else None
        tello_low = self._tello_on_ground(x)
        self._tello_low_since = (x.now if self._tello_low_since is None else self._tello_low_since) \
            if tello_low else None
        settled = lambda since: since is not None and x.now - since >= c.landed_settle  # noqa: E731
        if self._fall is not None:
            if x.landed or settled(self._low_since) or settled(self._tello_low_since):
                self._go(State.CRASHED, f"crashed: {self._fall}")
                return _NONE, ()
        elif settled(self._tello_low_since):
            self._confirmed = True
            self._go(State.LANDED, f"on the ground, said the Tello's state (h {x.tello_height * 100:.0f} cm"
                                   + ("" if x.tello_tof is None else f", tof {x.tello_tof * 100:.0f} cm") + ")")
            return _NONE, ()
        if x.now - self._landing_since > c.landing_timeout:
            if self._fall is not None:
                self._go(State.CRASHED, f"crashed: {self._fall} (not seen on the ground within "
                                        f"{c.landing_timeout:.0f} s)")
                return _NONE, ()
            events.append("landing not confirmed")
            if self.outcome is not None and self.outcome.success:  # on the ground or not, the Tello never said
                self.outcome = Outcome("aborted", "landing not confirmed by the Tello (goal reached)")
            self._go(State.LANDED, f"landing not confirmed within {c.landing_timeout:.0f} s")
            return _NONE, ()
        if x.now - self._last_land_sent >= c.land_retry:
            self._last_land_sent = x.now
            events.append("land command (retry)")
            return Command(Action.LAND), ()
        # Between land commands, rc 0 0 0 0: a Tello keeps flying its last rc until told otherwise, and a link
        # that comes back must hear "stop" first (a landing Tello ignores rc; a lost land command is retried).
        return _HOVER, ()

    def _landed(self, x: Inputs, events: list[str]):
        return _NONE, ()

    def _emergency(self, x: Inputs, events: list[str]):
        return Command(Action.EMERGENCY), ()

    # -- falls -----------------------------------------------------------------------------------------

    def _watch_fall(self, x: Inputs) -> str | None:
        """How the drone is falling at this tick, or None. Pure: from the poses' capture times (`pose_time`; without
        it, arrival: now - age). Arrival would time a burst of poses held up by a stalled host as if they were
        taken in the instant they arrived, and a landing's 0.5 m/s would read as a fall.

        Mocap first: the newest fresh pose against the newest one at least FALL_WINDOW older; a drop faster
        than FALL_SPEED is a fall (a landing descends at about 0.5 m/s, the rc descent is capped at
        `max_vertical_speed`; a Tello that touches something tumbles down at g). Without a fresh pose, the
        Tello's own vertical speed from a fresh state packet."""
        c = self.config
        if x.position is not None and x.pose_age is not None and x.pose_age <= c.pose_hold_age \
                and _finite(x.position) and _finite([x.pose_age]):
            captured = x.pose_time is not None and _finite([x.pose_time])
            t, z = (float(x.pose_time) if captured else x.now - x.pose_age), float(x.position[2])
            h = self._heights
            if h and t < h[-1][0] - 1.0:  # the clock went back (the bridge restarted): start the history again
                h.clear()
            if not h or t > h[-1][0] + 1e-6:
                h.append((t, z))
            while h and h[0][0] < t - 1.0:
                h.pop(0)
            t1, z1 = h[-1]
            for t0, z0 in reversed(h[:-1]):
                if t1 - t0 >= FALL_WINDOW:
                    rate = (z0 - z1) / (t1 - t0)
                    if rate >= FALL_SPEED:
                        return f"dropped at {rate:.1f} m/s from {z0:.2f} m (mocap)"
                    break
            return None
        if x.tello_vz is not None and _finite([x.tello_vz]) and x.state_age is not None \
                and x.state_age <= STATE_HOLD_AGE and -float(x.tello_vz) >= FALL_SPEED:
            return f"dropping at {-float(x.tello_vz):.1f} m/s (the Tello's state; no fresh pose)"
        return None

    def _record_fall(self, how: str, events: list[str]) -> None:
        self._fall = how
        events.append(f"fall: {how}")
        during = f" while landing ({self.reason})" if self.state is State.LANDING else ""
        self.outcome = Outcome("crashed", f"the drone fell, {how}{during}")

    def _crash(self, x: Inputs, how: str, events: list[str]) -> tuple[Command, tuple]:
        """A fall in the air: a crash whatever happens next; stop and land until it is seen on the ground."""
        self._record_fall(how, events)
        return self._land(x, f"fall: {how}", events)

    def _tello_on_ground(self, x: Inputs) -> bool:
        """The Tello's own fresh state puts it on the ground: `h` (and `tof`, where known) low, not descending."""
        c = self.config
        if x.tello_height is None or x.state_age is None or x.state_age > STATE_HOLD_AGE:
            return False
        if not _finite([x.tello_height]) or float(x.tello_height) > c.landed_height:
            return False
        if x.tello_tof is not None and (not _finite([x.tello_tof]) or float(x.tello_tof) > c.landed_height):
            return False
        return x.tello_vz is None or abs(float(x.tello_vz)) < 0.2

    # -- helpers -------------------------------------------------------------------------------------

    def _at_goal(self, x: Inputs) -> bool:
        radius = self.config.goal_radius if x.goal_radius is None else x.goal_radius
        return math.hypot(float(x.goal[0]) - float(x.position[0]), float(x.goal[1]) - float(x.position[1])) < radius

    def clamped_command(self, position: Sequence[float], yaw: float, velocity: Sequence[float],
                        steer: bool | None = None) -> Command:
        """The command FLYING sends for the body velocity (vx, vy, vz, yaw rate) at this pose: speed caps, obstacle
        keep-out, geofence, held-command check. Pure, and changes no state. `steer` True: with the obstacle checks
        even in a dry run (what a flight would cost, for the flight's preflight timing)."""
        return self._clamp(Inputs(now=0.0, position=position, yaw=yaw), velocity, steer)

    def _clamp(self, x: Inputs, velocity, steer: bool | None = None) -> Command:
        c = self.config
        vx, vy, vz, wz = (float(v) for v in velocity)
        clamped = False
        speed = math.hypot(vx, vy)
        if speed > c.max_horizontal_speed:
            vx, vy = vx * c.max_horizontal_speed / speed, vy * c.max_horizontal_speed / speed
            clamped = True
        if abs(vz) > c.max_vertical_speed:
            vz, clamped = math.copysign(c.max_vertical_speed, vz), True
        if abs(wz) > c.max_yaw_rate:
            wz, clamped = math.copysign(c.max_yaw_rate, wz), True
        yaw = float(x.yaw)
        wx, wy = body_to_world(vx, vy, yaw)
        kept_out = False
        hold = self.hold_horizon
        if steer is None:
            steer = not self.dry_run  # a dry run is carried by hand: nothing to steer
        steer = steer and bool(self.obstacles)
        if steer:
            (wx, wy), kept_out = keep_out_velocity(x.position, (wx, wy), self._near_keep_out(x.position, wx, wy),
                                                   c.obstacle_keep_out, c.obstacle_horizon, self.body_radius)
        # the geofence after the keep-out: it never lets a keep-out slide push the drone out. Held for
        # `hold_horizon` (the link lost right after this command), the command still ends inside the fence.
        horizon = c.prediction_horizon if hold is None else max(c.prediction_horizon, hold)
        (wx2, wy2, vz2), fenced = self.geofence.clamp_world_velocity(
            x.position, (wx, wy, vz), horizon, axes=2 if self.dry_run else 3)
        if steer and hold is not None:  # last: the fence's per-axis clamp may have turned the path towards a box
            (wx2, wy2), held = held_velocity(x.position, (wx2, wy2), self._near_held(x.position, wx2, wy2, hold),
                                             hold, self.body_radius, c.obstacle_keep_out)
            kept_out = kept_out or held
        if fenced or kept_out:
            clamped = True
            vx, vy = world_to_body(wx2, wy2, yaw)
            vz = vz2
        return Command(Action.RC, (vx, vy, vz, wz), clamped, fenced, kept_out)


    # -- the obstacles that can matter at this tick (the rest provably change nothing) ------------------

    def _near_keep_out(self, position, vx: float, vy: float) -> tuple:
        """The obstacles `keep_out_velocity` can act on for the world velocity (vx, vy): those whose footprint
        may lie within keep_out + speed * obstacle_horizon of the body. Any other allows more approach speed than
        the whole speed (its gap less the keep-out, over the horizon), and the keep-out never makes the velocity
        faster, so leaving it out changes nothing: the command is the one computed over every obstacle."""
        c = self.config
        reach = c.obstacle_keep_out + math.hypot(vx, vy) * c.obstacle_horizon + self.body_radius
        return self.index.near_point(float(position[0]), float(position[1]), reach)

    def _near_held(self, position, vx: float, vy: float, hold: float) -> tuple:
        """The obstacles `held_velocity` can act on for (vx, vy) held `hold` s: those whose footprint may come
        within body_radius + keep_out + max(reach / 90, 2e-4) of the straight path (reach = speed * hold). Along
        the path, every other obstacle is at least that margin m away from the body: its sphere trace never finds
        contact (m > 1e-4) and passes `reach` within 91 of its 100 steps (each >= m >= reach / 90), so it leaves
        the free distance as it is."""
        speed = math.hypot(vx, vy)
        reach = speed * hold
        if reach <= 1e-9:
            return ()  # held_velocity has nothing to slow
        margin = max(reach / 90.0, 2e-4)
        return self.index.near_path(float(position[0]), float(position[1]), vx / speed, vy / speed, reach,
                                    self.body_radius + self.config.obstacle_keep_out + margin)


def _box(fence: Geofence) -> str:
    lo, hi = fence.lo, fence.hi
    return f"[{lo[0]:.2f}..{hi[0]:.2f}] x [{lo[1]:.2f}..{hi[1]:.2f}] x [{lo[2]:.2f}..{hi[2]:.2f}]"


def predicted_position(position: Sequence[float], yaw: float, velocity: Sequence[float],
                       horizon: float) -> tuple[float, float, float]:
    """Where a body-frame velocity command would take the drone in `horizon` seconds."""
    wx, wy = body_to_world(float(velocity[0]), float(velocity[1]), yaw)
    return (float(position[0]) + wx * horizon, float(position[1]) + wy * horizon,
            float(position[2]) + float(velocity[2]) * horizon)


__all__ = ["Action", "Command", "Decision", "FALL_SPEED", "Geofence", "Inputs", "Outcome", "STATE_HOLD_AGE", "State", "Supervisor",
           "SupervisorConfig", "SupervisorConfigError", "Transition", "held_free_distance", "keep_out_velocity",
           "predicted_position"]
