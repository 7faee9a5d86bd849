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
                                               +--landed--> LANDED
    any state in the air --second signal--> EMERGENCY

HOLDING is a hover (rc 0 0 0 0) with a reason. Some holds clear by
themselves (stale pose, stalled video, a non-finite policy output); some lead
to a landing after a short hover (a geofence breach, the goal reached).

Outcomes: ``success`` (goal reached, landed), ``aborted: <reason>`` (landed
or cut for any other reason), ``refused: <reasons>`` (never took off).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from enum import Enum
from pathlib import Path
from typing import Sequence

import numpy as np

from tello_npe.geometry import body_to_world, horizontal_nearest_point, world_to_body
from tello_npe.tomlfile import read_toml


class SupervisorConfigError(ValueError):
    """A supervisor setting that cannot be used; the message names the file and key."""


@dataclass(frozen=True)
class SupervisorConfig:
    """Every threshold of the supervisor. SI units (m, s, rad); TOML key `[supervisor]`."""

    min_battery_takeoff: float = 25.0
    """Preflight refuses to take off below this battery level (percent)."""
    min_battery_flight: float = 12.0
    """In flight, the drone lands when the battery falls below this level (percent)."""
    pose_hold_age: float = 0.3
    """Drone pose older than this (s): hover until a fresh pose arrives. Also preflight's freshness."""
    pose_land_age: float = 2.0
    """Drone pose older than this (s): land."""
    video_hold_age: float = 1.0
    """No new video frame for this long (s): hover. Also preflight's freshness for video."""
    video_land_age: float = 3.0
    """No new video frame for this long (s): land."""
    state_land_age: float = 1.0
    """No Tello state packet for this long (s): land (the land command is retried)."""
    geofence_margin: float = 0.3
    """The geofence is the arena's bounds shrunk by this much on every side (m)."""
    breach_tolerance: float = 0.1
    """How far (m) the drone may drift past the geofence (momentum) before it counts as a breach."""
    prediction_horizon: float = 1.0
    """Commands are clamped so that position + velocity * horizon stays inside the geofence (s)."""
    breach_hold: float = 1.0
    """After a geofence breach, hover this long (s), then land."""
    goal_radius: float = 0.5
    """Goal reached when the horizontal distance to it is below this (m), unless the goal has its own radius."""
    goal_hold: float = 0.5
    """After reaching the goal, hover this long (s), then land."""
    obstacle_keep_out: float = 0.15
    """Known obstacles (the arena file's, or the twin's): the velocity towards each is clamped so that the
    drone's body stays this far (m) from its surface `obstacle_horizon` seconds ahead; it may still slide
    along or back away. 0 keeps it only out of the obstacle itself."""
    obstacle_horizon: float = 0.5
    """Look-ahead (s) of the obstacle keep-out: at 1 m/s the clamp begins this many metres before it."""
    max_flight_time: float = 90.0
    """Land after this long in the air (s), counted from the takeoff command."""
    dry_run_time: float = 5.0
    """A dry run (`fly --dry-run`) lets the policy decide this long (s) with the motors off, then ends: "dry run
    ok" when it decided at least once, aborted when it never could."""
    max_horizontal_speed: float = 1.0
    """Horizontal speed commands are capped to this norm (m/s)."""
    max_vertical_speed: float = 0.5
    """Vertical speed commands are capped to this (m/s)."""
    max_yaw_rate: float = math.radians(90.0)
    """Yaw rate commands are capped to this (rad/s; TOML `max_yaw_rate_deg` in deg/s)."""
    nonfinite_land_count: int = 10
    """This many non-finite policy outputs in a row: land (fewer: hover, record, continue)."""
    preflight_timeout: float = 10.0
    """Preflight waits this long (s) for pose, video, Tello state and goal before refusing."""
    takeoff_timeout: float = 15.0
    """The takeoff command must be confirmed within this long (s), else land."""
    land_retry: float = 1.0
    """While landing, resend the land command this often (s) until it is confirmed."""
    landed_height: float = 0.15
    """A fresh pose below this height (m) for `landed_settle` counts as landed."""
    landed_settle: float = 1.0
    """How long (s) the drone must stay below `landed_height` to count as landed."""
    landing_timeout: float = 20.0
    """Give up waiting for the landing to be confirmed after this long (s) (the Tello lands by itself after 15 s without commands)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise SupervisorConfigError(f"supervisor setting '{f.name}' must be a finite number, got {value!r}")
            if f.name in ("min_battery_takeoff", "min_battery_flight", "geofence_margin", "breach_tolerance",
                          "breach_hold", "goal_hold", "landed_height", "obstacle_keep_out"):
                if value < 0:
                    raise SupervisorConfigError(f"supervisor setting '{f.name}' must be >= 0, got {value!r}")
            elif value <= 0:
                raise SupervisorConfigError(f"supervisor setting '{f.name}' must be > 0, got {value!r}")
        for low, high in (("pose_hold_age", "pose_land_age"), ("video_hold_age", "video_land_age"),
                          ("min_battery_flight", "min_battery_takeoff")):
            if getattr(self, low) > getattr(self, high):
                raise SupervisorConfigError(
                    f"supervisor setting '{low}' ({getattr(self, low)}) must not exceed '{high}' ({getattr(self, high)})")

    @classmethod
    def from_dict(cls, data: dict, source: str = "<memory>") -> "SupervisorConfig":
        """Settings from a mapping (a TOML table); unknown keys and bad values name `source` and the key."""
        known = {f.name: f for f in fields(cls)}
        values: dict = {}
        for key, value in data.items():
            name = key
            if key == "max_yaw_rate_deg":
                name = "max_yaw_rate"
            elif key == "max_yaw_rate":
                raise SupervisorConfigError(f"{source}: [supervisor] key 'max_yaw_rate': angles in config files are "
                                            "degrees, write 'max_yaw_rate_deg'")
            if name not in known:
                raise SupervisorConfigError(
                    f"{source}: [supervisor] unknown key '{key}' (known: {', '.join(sorted(_toml_keys()))})")
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise SupervisorConfigError(f"{source}: [supervisor] key '{key}' must be a number, got {value!r}")
            if name == "nonfinite_land_count" and (not float(value).is_integer()):
                raise SupervisorConfigError(f"{source}: [supervisor] key '{key}' must be a whole number, got {value!r}")
            values[name] = math.radians(value) if key.endswith("_deg") else (
                int(value) if name == "nonfinite_land_count" else float(value))
        try:
            return cls(**values)
        except SupervisorConfigError as e:
            raise SupervisorConfigError(f"{source}: [supervisor] {e}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> "SupervisorConfig":
        """Read the `[supervisor]` table of a TOML file (a file with only top-level keys also works)."""
        path = Path(path)
        data = read_toml(path, SupervisorConfigError)
        table = data.get("supervisor", data if "supervisor" not in data else None)
        if not isinstance(table, dict):
            raise SupervisorConfigError(f"{path}: [supervisor] must be a table")
        if "supervisor" in data:
            table = data["supervisor"]
        return cls.from_dict(table, str(path))

    def to_dict(self) -> dict:
        """The settings as TOML keys (angles in degrees), e.g. for a flight log's metadata."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "max_yaw_rate":
                out["max_yaw_rate_deg"] = math.degrees(value)
            else:
                out[f.name] = value
        return out


def _toml_keys() -> list[str]:
    return [("max_yaw_rate_deg" if f.name == "max_yaw_rate" else f.name) for f in fields(SupervisorConfig)]


# -- geofence ---------------------------------------------------------------------------------------

_EPS = 1e-9  # m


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
                      horizon: float, body_radius: float = 0.0) -> tuple[tuple[float, float], bool]:
    """Clamp a world horizontal velocity so that no obstacle comes within `keep_out` of the body `horizon` ahead.

    Per obstacle (nearest first), only the component towards its nearest point is limited, to
    (clearance - keep_out) / horizon, or 0 once inside the keep-out: the drone slides along a face
    or backs away, as along the geofence. Obstacles whose top is below the body by more than
    `keep_out` can be flown over and are ignored. Returns the velocity and whether it changed.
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
    return (vx, vy), changed


# -- ticks in, decisions out ------------------------------------------------------------------------


class State(str, Enum):
    PREFLIGHT = "PREFLIGHT"
    TAKING_OFF = "TAKING_OFF"
    FLYING = "FLYING"
    HOLDING = "HOLDING"
    LANDING = "LANDING"
    LANDED = "LANDED"
    EMERGENCY = "EMERGENCY"


class Action(str, Enum):
    """What to send to the drone this tick."""

    NONE = "none"  # nothing (waiting on the ground, a takeoff or land in progress)
    RC = "rc"  # the (clamped) velocity in Command.velocity
    HOVER = "hover"  # rc 0 0 0 0
    TAKEOFF = "takeoff"
    LAND = "land"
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


@dataclass(frozen=True)
class Outcome:
    kind: str  # "success" | "aborted" | "refused"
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
    landed: bool = False  # the land command was confirmed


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
    """Decides every command of one flight. Call `step(inputs)` once per loop tick."""

    def __init__(self, config: SupervisorConfig, geofence: Geofence, dry_run: bool = False,
                 obstacles: Sequence = (), body_radius: float = 0.0):
        self.config = config
        self.geofence = geofence
        self.obstacles, self.body_radius = tuple(obstacles), float(body_radius)  # for the keep-out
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

    # -- public --------------------------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self.state in (State.LANDED, State.EMERGENCY)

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
            State.EMERGENCY: self._emergency,
        }[self.state]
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
        c = self.config
        if len(x.signals) >= 2:
            return self._emergency_now(f"second interrupt ({x.signals[1]}): emergency stop")
        if x.landed:
            self._go(State.LANDED, "landing confirmed")
            return _NONE, ()
        fresh = x.position is not None and x.pose_age is not None and x.pose_age <= c.pose_hold_age \
            and _finite(x.position)
        if fresh and not self._landing_breach:
            excess = self.geofence.excess(x.position, horizontal_only=True)
            if excess > c.breach_tolerance:  # drifting out while landing (e.g. commands lost): not a success
                self._landing_breach = True
                events.append(f"geofence breach by {excess:.2f} m while landing")
                if self.outcome is not None and self.outcome.success:
                    self.outcome = Outcome("aborted", "geofence breach while landing")
        low = (x.position is not None and x.pose_age is not None and x.pose_age <= c.pose_hold_age
               and _finite(x.position) and float(x.position[2]) < c.landed_height)
        if low:
            self._low_since = x.now if self._low_since is None else self._low_since
            if x.now - self._low_since >= c.landed_settle:
                self._go(State.LANDED, "on the ground (pose)")
                return _NONE, ()
        else:
            self._low_since = None
        if x.now - self._landing_since > c.landing_timeout:
            events.append("landing not confirmed")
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

    # -- helpers -------------------------------------------------------------------------------------

    def _at_goal(self, x: Inputs) -> bool:
        radius = self.config.goal_radius if x.goal_radius is None else x.goal_radius
        return math.hypot(float(x.goal[0]) - float(x.position[0]), float(x.goal[1]) - float(x.position[1])) < radius

    def _clamp(self, x: Inputs, velocity) -> Command:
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
        if self.obstacles and not self.dry_run:  # a dry run is carried by hand: nothing to steer
            (wx, wy), kept_out = keep_out_velocity(x.position, (wx, wy), self.obstacles, c.obstacle_keep_out,
                                                   c.obstacle_horizon, self.body_radius)
        # the geofence last: it never lets a keep-out slide push the drone out
        (wx2, wy2, vz2), fenced = self.geofence.clamp_world_velocity(
            x.position, (wx, wy, vz), c.prediction_horizon, axes=2 if self.dry_run else 3)
        if fenced or kept_out:
            clamped = True
            vx, vy = world_to_body(wx2, wy2, yaw)
            vz = vz2
        return Command(Action.RC, (vx, vy, vz, wz), clamped, fenced, kept_out)


def _box(fence: Geofence) -> str:
    lo, hi = fence.lo, fence.hi
    return f"[{lo[0]:.2f}..{hi[0]:.2f}] x [{lo[1]:.2f}..{hi[1]:.2f}] x [{lo[2]:.2f}..{hi[2]:.2f}]"


def predicted_position(position: Sequence[float], yaw: float, velocity: Sequence[float],
                       horizon: float) -> tuple[float, float, float]:
    """Where a body-frame velocity command would take the drone in `horizon` seconds."""
    wx, wy = body_to_world(float(velocity[0]), float(velocity[1]), yaw)
    return (float(position[0]) + wx * horizon, float(position[1]) + wy * horizon,
            float(position[2]) + float(velocity[2]) * horizon)


__all__ = ["Action", "Command", "Decision", "Geofence", "Inputs", "Outcome", "State", "Supervisor",
           "SupervisorConfig", "SupervisorConfigError", "Transition", "keep_out_velocity", "predicted_position"]
