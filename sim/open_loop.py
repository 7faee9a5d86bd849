"""A flight log's rc commands flown open loop in the twin, compared with the logged mocap trajectory.

`tello-npe replay FLIGHT.mcap --twin` (tello_npe/flight/replay.py imports this module inside its `--twin`
branch only: flight code never loads PyBullet at module level). The twin (`sim.twin.Twin`, its nominal
`MotionParams` unless given others) starts where the log's first pose of the drone is (standing when that pose
is below `LANDED_HEIGHT`, else hovering there), in a room with the log's obstacles (`flight.obstacles`: all the
twin held for a `--sim` flight, the arena's known ones for a real one), and is stepped through the log's time:
each logged command (`/rc`: takeoff, rc and hover values, land, emergency) is applied at its logged time, and
the twin's position is read at every logged pose time. No feedback: the twin never sees the mocap poses after
the start, so the difference grows with everything the twin's motion model gets wrong about the drone (rc
scale, response lag, drift, wind) and with the command-to-pose delays of the real rig. That is the sim-to-real
gap of a real flight; on a `--sim` flight it is the rig's own delays (and any `[drone]` fault).

The comparison (`position_error`, `error_summary`) is pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LANDED_HEIGHT = 0.15  # m: a first pose below this starts the twin on the floor (the supervisor's landed_height)
COMMAND_KINDS = ("takeoff", "land", "rc", "hover", "emergency")


@dataclass(frozen=True)
class Command:
    t: float  # s from the replay's start
    kind: str  # one of COMMAND_KINDS
    rc: tuple[int, int, int, int] = (0, 0, 0, 0)


@dataclass
class OpenLoopResult:
    """The twin's positions at the logged pose times, and how far they are from the logged ones."""

    t: np.ndarray  # (N,) s from the start (the first logged pose)
    logged: np.ndarray  # (N, 3) m
    twin: np.ndarray  # (N, 3) m
    error: np.ndarray  # (N,) m, 3-D distance
    stats: dict  # error_summary
    start: dict  # position, yaw, on the floor or not
    commands: int  # applied
    phase: str  # the twin's phase at the end
    crash: str | None  # why the twin's drone crashed, if it did
    zero_rc: bool = False
    notes: list[str] = field(default_factory=list)


def position_error(logged: np.ndarray, twin: np.ndarray) -> np.ndarray:
    """Per sample, the 3-D distance (m) between two (N, 3) trajectories sampled at the same times."""
    logged, twin = np.asarray(logged, dtype=float), np.asarray(twin, dtype=float)
    if logged.shape != twin.shape:
        raise ValueError(f"trajectories of different shapes {logged.shape} and {twin.shape}")
    return np.linalg.norm(logged - twin, axis=-1) if len(logged) else np.zeros(0)


def error_summary(t: np.ndarray, error: np.ndarray, logged: np.ndarray | None = None,
                  twin: np.ndarray | None = None) -> dict:
    """Mean (time-weighted over the samples' spans), max (and when), end, and the horizontal and vertical parts
    at the end, of an error series. Empty: all None."""
    t, error = np.asarray(t, dtype=float), np.asarray(error, dtype=float)
    if len(error) == 0:
        return {"samples": 0, "mean_m": None, "max_m": None, "max_at_s": None, "end_m": None, "rms_m": None,
                "end_horizontal_m": None, "end_vertical_m": None, "duration_s": 0.0}
    if len(error) > 1 and t[-1] > t[0]:
        # each sample stands for half the span to each neighbour (the trapezoid rule over time): uneven pose
        # rates, or a pause in the poses, do not bias the mean
        w = np.empty_like(error)
        w[1:-1] = (t[2:] - t[:-2]) / 2
        w[0], w[-1] = (t[1] - t[0]) / 2, (t[-1] - t[-2]) / 2
        w = np.clip(w, 0.0, None)
    else:
        w = np.ones_like(error)
    k = int(np.argmax(error))
    out = {"samples": int(len(error)), "mean_m": float(np.average(error, weights=w)), "max_m": float(error[k]),
           "max_at_s": float(t[k]), "end_m": float(error[-1]),
           "rms_m": float(math.sqrt(np.average(error ** 2, weights=w))),
           "end_horizontal_m": None, "end_vertical_m": None, "duration_s": float(t[-1] - t[0])}
    if logged is not None and twin is not None and len(logged):
        d = np.asarray(logged, dtype=float)[-1] - np.asarray(twin, dtype=float)[-1]
        out["end_horizontal_m"] = float(math.hypot(d[0], d[1]))
        out["end_vertical_m"] = float(abs(d[2]))
    return out


def commands_from_records(records, t0_ns: int) -> list[Command]:
    """`/rc` log records (LoggedMessage with dict data) as Commands, in time order; unknown kinds skipped."""
    out = []
    for m in records:
        kind = m.data.get("kind")
        if kind not in COMMAND_KINDS:
            continue
        rc = tuple(int(v) for v in (m.data.get("rc") or ())[:4]) if kind in ("rc", "hover") else ()
        if kind in ("rc", "hover") and len(rc) != 4:
            continue
        out.append(Command((m.log_time - t0_ns) / 1e9, kind, rc or (0, 0, 0, 0)))
    out.sort(key=lambda c: c.t)
    return out


def fly_open_loop(twin, commands: list[Command], times: np.ndarray, zero_rc: bool = False) -> np.ndarray:
    """Step `twin` (already reset at the start, its time 0) through `times` (s, ascending), applying each
    command at its time; the twin's position at each time, (N, 3). `zero_rc`: rc values sent as 0 (hover)."""
    times = np.asarray(times, dtype=float)
    out = np.empty((len(times), 3))
    events = sorted([(c.t, 0, i) for i, c in enumerate(commands)] + [(float(t), 1, i) for i, t in enumerate(times)])
    now = 0.0
    for t, what, i in events:
        if t > now:
            twin.step(t - now)
            now = t
        if what == 1:
            out[i] = twin.position
            continue
        c = commands[i]
        if c.kind == "takeoff":
            twin.takeoff()
        elif c.kind == "land":
            twin.land()
        elif c.kind == "emergency":
            twin.emergency()
        else:
            twin.set_rc(*((0, 0, 0, 0) if zero_rc else c.rc))
    return out


def replay_log(data, arena, motion=None, zero_rc: bool = False) -> OpenLoopResult:
    """Fly `data`'s (a FlightLogData) commands open loop in a twin of `arena` (a tello_npe.arena.Arena) and
    compare with its mocap poses. Raises ValueError (one line) when the log lacks what it takes."""
    from dataclasses import replace

    from tello_npe.arena import Goal, Layout
    from tello_npe.flight import log as flog
    from tello_npe.flight.summary import obstacles_from_json
    from tello_npe.geometry import yaw_from_quaternion
    from sim.twin import MotionParams, Twin

    drone = data.meta("flight", "drone", "tello1") or "tello1"
    poses = data.topic(flog.pose_topic(drone))
    if len(poses) < 2:
        raise ValueError(f"the log has {len(poses)} mocap pose(s) of the drone '{drone}': nothing to compare with")
    records = data.topic(flog.RC)
    t0 = poses[0].log_time
    commands = [c for c in commands_from_records(records, t0) if c.t >= 0.0]
    if not commands:
        raise ValueError("the log has no commands (/rc) after its first pose of the drone: nothing to fly")
    t = np.array([(p.log_time - t0) / 1e9 for p in poses])
    logged = np.array([[p.data.pose.position.x, p.data.pose.position.y, p.data.pose.position.z] for p in poses])
    keep = np.concatenate([[True], np.diff(t) > 0])  # one sample per time
    t, logged = t[keep], logged[keep]
    q = poses[0].data.pose.orientation
    config = data.meta("flight", "config", {}) or {}
    yaw_offset = float((config.get("flight") or {}).get("yaw_offset", 0.0) or 0.0)
    yaw = math.remainder(yaw_from_quaternion(q.x, q.y, q.z, q.w) + yaw_offset, 2 * math.pi)
    start = logged[0]
    on_floor = bool(start[2] < LANDED_HEIGHT)
    try:
        obstacles = tuple(obstacles_from_json(data.meta("flight", "obstacles", []) or []))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"the log's obstacles cannot be read: {e}") from None
    goal_name = data.meta("flight", "goal_body") or data.meta("flight", "goal")
    goal_xyz = _goal_position(data, arena)
    try:
        base = arena.goal(goal_name if isinstance(goal_name, str) and goal_name in arena.goals else None)
        goal = replace(base, position=tuple(goal_xyz) if goal_xyz is not None else base.position, jitter=0.0)
    except Exception:
        goal = Goal("goal", tuple(goal_xyz) if goal_xyz is not None else (0.0, 0.0, 0.5), 0.5)
    notes = []
    lo, hi = arena.bounds_min, arena.bounds_max
    if not (np.all(start[:2] > lo[:2]) and np.all(start[:2] < hi[:2])):
        notes.append(f"the start ({start[0]:.2f}, {start[1]:.2f}) is outside arena '{arena.name}''s bounds")
    twin = Twin(arena, seed=0, motion=motion or MotionParams())
    try:
        layout = Layout(obstacles, (float(start[0]), float(start[1])), float(yaw), goal)
        twin.reset(layout=layout, flying=not on_floor, altitude=float(start[2]) if not on_floor else 1.0)
        twin.time = 0.0
        positions = fly_open_loop(twin, commands, t, zero_rc=zero_rc)
        if on_floor:  # the twin stands at z 0; the marker stood this high above the floor (heights count from it)
            positions[:, 2] += float(start[2])
        st = twin.state
    finally:
        twin.close()
    err = position_error(logged, positions)
    return OpenLoopResult(t=t, logged=logged, twin=positions, error=err,
                          stats=error_summary(t, err, logged, positions),
                          start={"position": [float(v) for v in start], "yaw_deg": math.degrees(yaw),
                                 "on_floor": on_floor},
                          commands=len(commands), phase=st.phase, crash=st.crash_reason if st.crashed else None,
                          zero_rc=zero_rc, notes=notes)


def _goal_position(data, arena):
    """Where the goal was: the last logged pose of the goal's rigid body, else the log's goal position, else the
    arena goal the log names."""
    from tello_npe.flight import log as flog

    body = data.meta("flight", "goal_body")
    if isinstance(body, str) and body:
        poses = data.topic(flog.pose_topic(body))
        if poses:
            p = poses[-1].data.pose.position
            return (p.x, p.y, p.z)
    pos = data.meta("flight", "goal_position")
    if isinstance(pos, (list, tuple)) and len(pos) >= 2:
        return (float(pos[0]), float(pos[1]), float(pos[2]) if len(pos) > 2 else 0.5)
    name = data.meta("flight", "goal")
    if isinstance(name, str) and name in arena.goals:
        return arena.goals[name].position
    return None


__all__ = ["COMMAND_KINDS", "Command", "LANDED_HEIGHT", "OpenLoopResult", "commands_from_records",
           "error_summary", "fly_open_loop", "position_error", "replay_log"]
