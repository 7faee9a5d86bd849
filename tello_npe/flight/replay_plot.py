"""`tello-npe replay FLIGHT.mcap --plot [DIR]`: the flight as pictures.

Two PNGs (three with `--twin`), named after the log and written next to it or into DIR:

- `<log>.trajectory.png`: the flight from above on the arena's map: its bounds and geofence, the obstacles
  the log knows (the twin's surprises hatched), the goal and its radius, the mocap path coloured by speed,
  and the supervisor's state changes and events as numbered marks, listed with their times beside the map;
- `<log>.timeseries.png`: against time since the log's start, with the supervisor's states shaded behind:
  the rc commands sent, altitude, distance to the goal, battery, decision latency, pose age and the video's
  frame intervals (gaps marked);
- `<log>.twin.png` (with `--twin`): the logged path and the twin's open-loop replay of the logged commands
  (sim/open_loop.py), from above and in altitude, and the position error over time.

The pure parts (what is read out of the log, speed along a path, video gaps, the age of the newest sample)
need no matplotlib; matplotlib is imported inside the drawing functions only, with the Agg backend, so that
nothing of the flight ever loads it.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tello_npe.flight import log as flog

STATE_COLORS = {  # the supervisor's states, shaded behind the time plots
    "PREFLIGHT": "#e8e8e8", "TAKING_OFF": "#cfe3f7", "FLYING": "#ffffff", "HOLDING": "#fbe7a1",
    "LANDING": "#f9cfa6", "LANDED": "#d9d9d9", "EMERGENCY": "#f4a6a6",
}
RC_NAMES = ("a: right", "b: forward", "c: up", "d: yaw cw")
CLUSTER_M = 0.3  # m: marks closer than this on the map share one label
MIN_GAP_S = 0.2  # a video interval counts as a gap when longer than this and 3 x the median interval


# -- pure parts ------------------------------------------------------------------------------------------


def path_speed(t, xyz, window: float = 0.2) -> np.ndarray:
    """Speed (m/s) at each sample of a path: the distance between the samples about `window` s apart around
    it (at least one sample each side), over their time apart; 0 where the times do not advance."""
    t, xyz = np.asarray(t, dtype=float), np.asarray(xyz, dtype=float)
    n = len(t)
    if n < 2:
        return np.zeros(n)
    lo = np.searchsorted(t, t - window / 2, side="left")
    hi = np.searchsorted(t, t + window / 2, side="right") - 1
    idx = np.arange(n)
    lo = np.minimum(lo, np.maximum(idx - 1, 0))
    hi = np.maximum(hi, np.minimum(idx + 1, n - 1))
    dt = t[hi] - t[lo]
    dist = np.linalg.norm(xyz[hi] - xyz[lo], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dt > 0, dist / np.where(dt > 0, dt, 1.0), 0.0)


def frame_intervals(times) -> np.ndarray:
    """Seconds from each frame to the next (one fewer than the frames)."""
    return np.diff(np.asarray(times, dtype=float))


def video_gaps(times, threshold: float | None = None) -> list[tuple[float, float]]:
    """(start, duration) of each interval between consecutive frames longer than `threshold` s (default:
    3 x the median interval, at least MIN_GAP_S): where the video stalled."""
    times = np.asarray(times, dtype=float)
    if len(times) < 2:
        return []
    gaps = frame_intervals(times)
    if threshold is None:
        threshold = max(MIN_GAP_S, 3.0 * float(np.median(gaps)))
    return [(float(times[i]), float(gaps[i])) for i in np.flatnonzero(gaps > threshold)]


def age_since(sample_times, query_times) -> np.ndarray:
    """At each query time, how long since the newest sample at or before it (s); nan before the first."""
    s = np.asarray(sample_times, dtype=float)
    q = np.asarray(query_times, dtype=float)
    if len(s) == 0:
        return np.full(len(q), np.nan)
    i = np.searchsorted(s, q, side="right") - 1
    out = q - s[np.maximum(i, 0)]
    out[i < 0] = np.nan
    return out


def horizontal_distance(xyz, goal) -> np.ndarray:
    """Horizontal distance (m) from each position to the goal (the flight's goal vector is horizontal)."""
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    return np.hypot(xyz[:, 0] - goal[0], xyz[:, 1] - goal[1])


def at_times(t, values, query) -> np.ndarray:
    """Linear interpolation of per-sample rows `values` (N, k) at `query` times, held at the ends."""
    t, values = np.asarray(t, dtype=float), np.asarray(values, dtype=float)
    query = np.atleast_1d(np.asarray(query, dtype=float))
    if len(t) == 0:
        return np.full((len(query), values.shape[1] if values.ndim > 1 else 1), np.nan)
    if values.ndim == 1:
        return np.interp(query, t, values)
    return np.stack([np.interp(query, t, values[:, k]) for k in range(values.shape[1])], axis=1)


@dataclass
class Mark:
    """A supervisor state change or event, for the map and the time plots."""

    t: float
    text: str
    state_change: bool


@dataclass
class FlightSeries:
    """What the plots and the video read out of a flight log; times in s since the log's first message."""

    t0_ns: int
    drone: str
    pose_t: np.ndarray
    pose_xyz: np.ndarray  # (N, 3)
    goal: tuple[float, float, float] | None
    goal_radius: float | None
    rc_t: np.ndarray
    rc: np.ndarray  # (M, 4) rc and hover commands
    commands: list[tuple[float, str]]  # takeoff, land, emergency
    latency_t: np.ndarray
    latency_ms: np.ndarray
    battery_t: np.ndarray
    battery: np.ndarray  # %
    frame_t: np.ndarray
    policy_t: np.ndarray
    states: list[tuple[float, str, str]]  # (t, state, reason), changes only
    marks: list[Mark]
    end_t: float
    obstacles: list = field(default_factory=list)
    surprises: list = field(default_factory=list)
    altitude: float | None = None  # the altitude the flight held
    thresholds: dict = field(default_factory=dict)  # the supervisor's: video_hold_age, pose_hold_age, ...
    arena_name: str | None = None
    twin: bool = False
    outcome: str | None = None

    def state_spans(self) -> list[tuple[float, float, str]]:
        """(start, end, state) for each state from the first change to the end of the log."""
        out = []
        for (t, state, _), nxt in zip(self.states, self.states[1:] + [None]):
            end = nxt[0] if nxt else self.end_t
            if out and out[-1][2] == state:
                out[-1] = (out[-1][0], end, state)
            else:
                out.append((t, end, state))
        return out

    def position_at(self, t: float):
        if len(self.pose_t) == 0:
            return None
        return at_times(self.pose_t, self.pose_xyz, [t])[0]


def _event_key(text: str) -> str:
    return text.split(" by ")[0].split(" (")[0]


def series(data: flog.FlightLogData, arena=None) -> FlightSeries:
    """Read the plots' series out of a log (pure; `arena`, if known, gives the goal's radius)."""
    from tello_npe.flight.summary import obstacles_from_json

    all_times = [m.log_time for msgs in data.messages.values() for m in msgs]
    t0 = min(all_times) if all_times else 0
    end = (max(all_times) - t0) / 1e9 if all_times else 0.0
    sec = (lambda ns: (ns - t0) / 1e9)  # noqa: E731
    drone = data.meta("flight", "drone", "tello1") or "tello1"
    poses = data.topic(flog.pose_topic(drone))
    pose_t = np.array([sec(p.log_time) for p in poses])
    pose_xyz = np.array([[p.data.pose.position.x, p.data.pose.position.y, p.data.pose.position.z]
                         for p in poses]).reshape(-1, 3)
    goal = _goal(data, arena)
    config = data.meta("flight", "config", {}) or {}
    sup_cfg = config.get("supervisor") or {}
    flight_cfg = config.get("flight") or {}
    goal_name = data.meta("flight", "goal")
    sim_goal = (data.meta("flight", "sim", {}) or {}).get("goal") or {}
    goal_radius = None
    if arena is not None and isinstance(goal_name, str) and goal_name in arena.goals:
        goal_radius = float(arena.goals[goal_name].radius)
    elif sim_goal.get("radius") is not None:
        goal_radius = float(sim_goal["radius"])
    elif sup_cfg.get("goal_radius") is not None:
        goal_radius = float(sup_cfg["goal_radius"])
    rc_t, rc, commands, lat_t, lat = [], [], [], [], []
    for m in data.topic(flog.RC):
        kind, values = m.data.get("kind"), m.data.get("rc") or []
        if kind in ("rc", "hover") and len(values) == 4:
            rc_t.append(sec(m.log_time))
            rc.append([float(v) for v in values])
        elif kind in ("takeoff", "land", "emergency"):
            commands.append((sec(m.log_time), kind))
        if isinstance(m.data.get("latency_ms"), (int, float)):
            lat_t.append(sec(m.log_time))
            lat.append(float(m.data["latency_ms"]))
    bat_t, bat = [], []
    for m in data.topic(flog.TELLO_STATE):
        v = (m.data.get("fields") or {}).get("bat")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            bat_t.append(sec(m.log_time))
            bat.append(float(v))
    states, marks = [], []
    for m in data.topic(flog.SUPERVISOR):
        t = sec(m.log_time)
        state, reason = m.data.get("state"), m.data.get("reason", "")
        changed = m.data.get("changed") is not False and (not states or states[-1][1:] != (state, reason))
        events = [str(e) for e in m.data.get("events", [])]
        if changed:  # the events of a state change go with it (one mark), unless they only repeat its reason
            states.append((t, state, reason))
            extra = [e for e in events if e != reason]
            text = (f"{state}: {reason}" if reason else str(state)) + (f" [{', '.join(extra)}]" if extra else "")
            marks.append(Mark(t, text, True))
        else:
            marks.extend(Mark(t, e, False) for e in events)
    try:
        obstacles = obstacles_from_json(data.meta("flight", "obstacles", []) or [])
        surprises = obstacles_from_json(data.meta("flight", "surprise_obstacles", []) or [])
    except (KeyError, TypeError, ValueError):
        obstacles, surprises = [], []
    summary = data.summary or {}
    return FlightSeries(
        t0_ns=t0, drone=drone, pose_t=pose_t, pose_xyz=pose_xyz, goal=goal, goal_radius=goal_radius,
        rc_t=np.array(rc_t), rc=np.array(rc).reshape(-1, 4), commands=commands, latency_t=np.array(lat_t),
        latency_ms=np.array(lat), battery_t=np.array(bat_t), battery=np.array(bat),
        frame_t=np.array([sec(m.log_time) for m in data.topic(flog.CAMERA)]),
        policy_t=np.array([sec(m.log_time) for m in data.topic(flog.POLICY)]),
        states=states, marks=marks, end_t=end, obstacles=list(obstacles), surprises=list(surprises),
        altitude=flight_cfg.get("altitude"), thresholds=sup_cfg, arena_name=data.meta("flight", "arena"),
        twin=bool(data.meta("flight", "twin")), outcome=summary.get("outcome"))


def _goal(data, arena) -> tuple[float, float, float] | None:
    """The goal's last logged pose, else the log's goal position, else the arena goal it names."""
    body = data.meta("flight", "goal_body")
    if isinstance(body, str) and body:
        poses = data.topic(flog.pose_topic(body))
        if poses:
            p = poses[-1].data.pose.position
            return (float(p.x), float(p.y), float(p.z))
    pos = data.meta("flight", "goal_position")
    if isinstance(pos, (list, tuple)) and len(pos) >= 2:
        return (float(pos[0]), float(pos[1]), float(pos[2]) if len(pos) > 2 else 0.0)
    sim_goal = (data.meta("flight", "sim", {}) or {}).get("goal") or {}
    if sim_goal.get("position"):
        return tuple(float(v) for v in sim_goal["position"])
    name = data.meta("flight", "goal")
    if arena is not None and isinstance(name, str) and name in arena.goals:
        return tuple(float(v) for v in arena.goals[name].position)
    return None


def map_marks(s: FlightSeries, limit: int = 24) -> list[tuple[int, Mark, int]]:
    """The marks numbered for the map: every state change, and each kind of event at its first time (with how
    many times it came), at most `limit`. (number, mark, count)."""
    out, seen = [], {}
    for m in s.marks:
        if m.state_change:
            out.append([m, 1])
            continue
        key = _event_key(m.text)
        if key in seen:
            seen[key][1] += 1
            continue
        seen[key] = [m, 1]
        out.append(seen[key])
    return [(i + 1, m, n) for i, (m, n) in enumerate(out[:limit])]


# -- drawing ---------------------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _obstacle_patch(o, **kw):
    from matplotlib.patches import Circle, Polygon

    if o.shape == "cylinder":
        return Circle((o.x, o.y), o.radius, **kw)
    hx, hy = o.size[0] / 2, o.size[1] / 2
    c, sn = math.cos(o.yaw), math.sin(o.yaw)
    corners = [(o.x + c * x - sn * y, o.y + sn * x + c * y) for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
    return Polygon(corners, closed=True, **kw)


def _draw_room(ax, s: FlightSeries, arena, extra_xy=()) -> None:
    """Bounds, geofence, obstacles, goal; axes limits and labels."""
    from matplotlib.patches import Circle, Rectangle

    if arena is not None:
        lo, hi = np.asarray(arena.bounds_min[:2], float), np.asarray(arena.bounds_max[:2], float)
        ax.add_patch(Rectangle(lo, *(hi - lo), fill=False, lw=2.2, ec="black", label="bounds (walls)", zorder=1))
        margin = float(s.thresholds.get("geofence_margin", arena.geofence_margin))
        ax.add_patch(Rectangle(lo + margin, *(hi - lo - 2 * margin), fill=False, lw=1, ls="--", ec="tab:red",
                               label=f"geofence (bounds - {margin:g} m)", zorder=1))
    else:
        pts = [s.pose_xyz[:, :2]] if len(s.pose_xyz) else []
        pts += [np.array([[o.x, o.y] for o in s.obstacles + s.surprises]).reshape(-1, 2)]
        if s.goal is not None:
            pts.append(np.array([s.goal[:2]]))
        pts += [np.asarray(p, float).reshape(-1, 2) for p in extra_xy]
        allp = np.concatenate([p for p in pts if len(p)]) if any(len(p) for p in pts) else np.zeros((1, 2))
        lo, hi = allp.min(axis=0) - 1.0, allp.max(axis=0) + 1.0
    for i, o in enumerate(s.obstacles):
        ax.add_patch(_obstacle_patch(o, fc="0.82", ec="0.2", lw=1.2, zorder=2,
                                     label="obstacle (known), its height" if i == 0 else None))
        ax.annotate(f"{o.height:.1f} m", (o.x, o.y), ha="center", va="center", fontsize=7, color="0.15", zorder=3)
    for i, o in enumerate(s.surprises):
        ax.add_patch(_obstacle_patch(o, fc="#f6c7c7", ec="tab:red", hatch="//", lw=1.2, zorder=2,
                                     label="surprise obstacle (not in the map)" if i == 0 else None))
    if s.goal is not None:
        ax.plot(s.goal[0], s.goal[1], "*", ms=17, color="tab:orange", mec="0.2", zorder=6, label="goal")
        if s.goal_radius:
            ax.add_patch(Circle(s.goal[:2], s.goal_radius, fill=False, ec="tab:orange", lw=1.5, ls="-", zorder=2,
                                label=f"goal radius {s.goal_radius:g} m"))
    span = hi - lo
    ax.set_xlim(lo[0] - 0.04 * span[0], hi[0] + 0.04 * span[0])
    ax.set_ylim(lo[1] - 0.04 * span[1], hi[1] + 0.04 * span[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)


def _title(s: FlightSeries, path: Path, what: str) -> str:
    where = "twin (fly --sim)" if s.twin else "real drone"
    return (f"{path.name}: {what}\n{where}, arena {s.arena_name or '?'}"
            + (f", outcome: {s.outcome}" if s.outcome else ""))


def plot_trajectory(s: FlightSeries, out: Path, log_path: Path, arena=None) -> Path:
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    fig = plt.figure(figsize=(14.0, 7.6), dpi=110)
    ax = fig.add_axes([0.06, 0.09, 0.58, 0.80])
    side = fig.add_axes([0.70, 0.09, 0.29, 0.80])
    side.axis("off")
    _draw_room(ax, s, arena)
    if len(s.pose_xyz) >= 2:
        speed = path_speed(s.pose_t, s.pose_xyz)
        pts = s.pose_xyz[:, :2]
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        vmax = max(0.5, float(np.nanpercentile(speed, 99)))
        lc = LineCollection(segs, cmap="viridis", norm=plt.Normalize(0.0, vmax), lw=3.0, zorder=4,
                            capstyle="round")
        lc.set_array(0.5 * (speed[:-1] + speed[1:]))
        ax.add_collection(lc)
        cb = fig.colorbar(lc, ax=ax, fraction=0.035, pad=0.01)
        cb.set_label("speed along the path (m/s, 3-D, over 0.2 s)")
        ax.plot(*pts[0], "o", ms=10, mfc="white", mec="tab:blue", mew=2.5, zorder=6, label="start (first pose)")
        ax.plot(*pts[-1], "X", ms=11, color="tab:purple", mec="white", zorder=6, label="end (last pose)")
    else:
        ax.text(0.5, 0.5, "no mocap poses of the drone in this log", transform=ax.transAxes, ha="center",
                fontsize=12, color="tab:red")
    marks = map_marks(s)
    placed = []  # (x, y, [numbers], colour): marks within CLUSTER_M of each other share one label
    for n, m, _ in marks:
        p = s.position_at(m.t)
        if p is None:
            continue
        color = "tab:red" if m.state_change else "tab:brown"
        ax.plot(p[0], p[1], "o", ms=6, mfc=color, mec="white", mew=1.0, zorder=7)
        near = next((c for c in placed if math.hypot(c[0] - p[0], c[1] - p[1]) < CLUSTER_M), None)
        if near is None:
            placed.append([float(p[0]), float(p[1]), [n], color])
        else:
            near[2].append(n)
    for k, (x, y, numbers, color) in enumerate(placed):
        dx, dy = ((14, 14), (14, -18), (-22, 14), (-22, -18))[k % 4]
        ax.annotate(",".join(map(str, numbers)), (x, y), xytext=(dx, dy), textcoords="offset points",
                    fontsize=8, fontweight="bold", color=color, zorder=8, ha="left" if dx > 0 else "right",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec=color, lw=0.8, alpha=0.9),
                    arrowprops=dict(arrowstyle="-", color=color, lw=0.8))
    side.text(0.0, 1.0, "supervisor: state changes (red), events (brown)", fontsize=9.5, fontweight="bold",
              va="top", transform=side.transAxes)
    row = 0
    for n, m, count in marks:
        color = "tab:red" if m.state_change else "tab:brown"
        label = m.text if count == 1 else f"{m.text}, {count} times from here"
        wrapped = textwrap.wrap(label, 40) or [""]
        for j, part in enumerate(wrapped[:3]):
            head = f"{n:>2} {m.t:6.2f} s  " if j == 0 else " " * 12
            side.text(0.0, 0.955 - row * 0.031, head + part, fontsize=8, family="monospace", color=color,
                      va="top", transform=side.transAxes)
            row += 1
    handles, labels = ax.get_legend_handles_labels()
    side.legend(handles, labels, loc="lower left", fontsize=8, frameon=False, ncol=2)
    what = "trajectory from above (mocap), coloured by speed"
    if arena is None:
        what += f" (arena '{s.arena_name}' not found here: no room drawn)"
    ax.set_title(_title(s, log_path, what), fontsize=10)
    fig.savefig(out)
    plt.close(fig)
    return out


def _shade_states(ax, s: FlightSeries) -> None:
    for a, b, state in s.state_spans():
        ax.axvspan(a, b, color=STATE_COLORS.get(state, "#ffffff"), lw=0, zorder=0)
    for t, _ in s.commands:
        ax.axvline(t, color="0.35", lw=0.8, ls=":", zorder=1)


def _legend(ax) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, frameon=False, borderaxespad=0.0)


def _no_data(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in this log", transform=ax.transAxes, ha="center", va="center", color="0.4")


def plot_timeseries(s: FlightSeries, out: Path, log_path: Path) -> Path:
    plt = _pyplot()
    from matplotlib.patches import Patch

    fig, axes = plt.subplots(7, 1, figsize=(13.5, 17.0), dpi=100, sharex=True)
    for ax in axes:
        _shade_states(ax, s)
        ax.grid(True, lw=0.3, alpha=0.6)
    ax = axes[0]
    if len(s.rc_t):
        for k, (name, color) in enumerate(zip(RC_NAMES, ("tab:blue", "tab:orange", "tab:green", "tab:purple"))):
            ax.step(s.rc_t, s.rc[:, k], where="post", lw=1.2, color=color, label=name)
        lim = max(10.0, float(np.abs(s.rc).max()) * 1.15)
        ax.set_ylim(-lim, lim)
        _legend(ax)
    else:
        _no_data(ax, "rc commands")
    ymax = ax.get_ylim()[1]
    for t, kind in s.commands:
        ax.annotate(kind, (t, ymax), xytext=(2, -2), textcoords="offset points", fontsize=7.5, va="top",
                    color="0.25", rotation=90)
    ax.set_ylabel("rc command\n(units, ±100)")
    ax = axes[1]
    if len(s.pose_t):
        ax.plot(s.pose_t, s.pose_xyz[:, 2], color="tab:blue", lw=1.4, label="mocap z")
        if s.altitude is not None:
            ax.axhline(float(s.altitude), color="0.3", ls="--", lw=0.9, label=f"held altitude {s.altitude:g} m")
        _legend(ax)
    else:
        _no_data(ax, "mocap poses")
    ax.set_ylabel("altitude (m)")
    ax = axes[2]
    if len(s.pose_t) and s.goal is not None:
        ax.plot(s.pose_t, horizontal_distance(s.pose_xyz, s.goal), color="tab:green", lw=1.4,
                label="horizontal distance to the goal")
        if s.goal_radius:
            ax.axhline(s.goal_radius, color="tab:orange", ls="--", lw=0.9, label=f"goal radius {s.goal_radius:g} m")
        ax.set_ylim(bottom=0)
        _legend(ax)
    else:
        _no_data(ax, "poses or goal")
    ax.set_ylabel("distance to\ngoal (m)")
    ax = axes[3]
    if len(s.battery_t):
        ax.step(s.battery_t, s.battery, where="post", color="tab:red", lw=1.4, label="Tello state 'bat'")
        lo, hi = float(s.battery.min()), float(s.battery.max())
        ax.set_ylim(max(0.0, lo - 3), min(101.0, hi + 3))
        _legend(ax)
    else:
        _no_data(ax, "battery readings (Tello state)")
    ax.set_ylabel("battery (%)")
    ax = axes[4]
    if len(s.latency_t):
        ax.plot(s.latency_t, s.latency_ms, ".", ms=3.5, color="tab:purple", label="frame arrival -> rc sent")
        p50, p99 = np.percentile(s.latency_ms, [50, 99])
        ax.axhline(p50, color="0.3", ls="--", lw=0.9, label=f"p50 {p50:.1f} ms")
        ax.axhline(p99, color="0.3", ls=":", lw=0.9, label=f"p99 {p99:.1f} ms")
        ax.set_ylim(0, max(1.0, float(s.latency_ms.max()) * 1.15))
        _legend(ax)
    else:
        _no_data(ax, "policy decisions")
    ax.set_ylabel("decision\nlatency (ms)")
    ax = axes[5]
    ticks = np.union1d(s.rc_t, s.policy_t)
    if len(s.pose_t) and len(ticks):
        age = age_since(s.pose_t, ticks) * 1e3
        ax.plot(ticks, age, ".", ms=3.5, color="tab:cyan", label="since the last new pose,\nat each command")
        hold = s.thresholds.get("pose_hold_age")
        top = float(np.nanmax(age)) * 1.2 if np.isfinite(np.nanmax(age)) else 1.0
        if hold is not None and hold * 1e3 <= top * 1.5:
            ax.axhline(hold * 1e3, color="tab:red", ls="--", lw=0.9, label=f"hold at {hold * 1e3:.0f} ms")
            top = max(top, hold * 1e3 * 1.1)
        elif hold is not None:
            ax.plot([], [], " ", label=f"(the supervisor holds at\n{hold * 1e3:.0f} ms: off this scale)")
        ax.set_ylim(0, max(top, 1.0))
        _legend(ax)
    else:
        _no_data(ax, "poses and commands")
    ax.set_ylabel("pose age (ms)")
    ax = axes[6]
    if len(s.frame_t) >= 2:
        gaps = frame_intervals(s.frame_t) * 1e3
        ax.plot(s.frame_t[1:], gaps, ".", ms=3, color="tab:gray", label="interval to the previous frame")
        ax.set_yscale("log")
        for t, d in video_gaps(s.frame_t):
            ax.axvspan(t, t + d, color="tab:red", alpha=0.25, lw=0)
            ax.annotate(f"gap {d:.2f} s", (t + d / 2, d * 1e3), xytext=(0, 4), textcoords="offset points",
                        ha="center", fontsize=8, color="tab:red")
        for key, style in (("video_hold_age", "--"), ("video_land_age", ":")):
            v = s.thresholds.get(key)
            if v is not None:
                ax.axhline(v * 1e3, color="tab:red", ls=style, lw=0.9,
                           label=f"{'hold' if 'hold' in key else 'land'} at {v:g} s")
        ax.set_ylim(max(1.0, float(gaps.min()) * 0.5), max(float(gaps.max()) * 3, 5000.0))
        _legend(ax)
    else:
        _no_data(ax, "camera frames")
    ax.set_ylabel("video frame\ninterval (ms)")
    ax.set_xlabel("time since the log's start (s)")
    ax.set_xlim(0, max(s.end_t, 1e-3))
    handles = [Patch(fc=STATE_COLORS[k], ec="0.6", label=k) for k in STATE_COLORS
               if any(st == k for _, _, st in s.state_spans())]
    fig.legend(handles=handles, loc="upper center", ncol=len(handles) or 1, fontsize=8.5,
               bbox_to_anchor=(0.435, 0.965), title="supervisor state (dotted lines: takeoff / land commands)",
               title_fontsize=8.5)
    fig.suptitle(_title(s, log_path, "time plots"), fontsize=11, y=0.995)
    fig.subplots_adjust(left=0.08, right=0.79, top=0.915, bottom=0.035, hspace=0.1)
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_twin(s: FlightSeries, result, offset_s: float, out: Path, log_path: Path, arena=None) -> Path:
    """The logged path against the twin's open-loop replay (sim.open_loop.OpenLoopResult, its times from the
    first pose: `offset_s` after the log's start)."""
    plt = _pyplot()

    fig = plt.figure(figsize=(13.0, 9.0), dpi=100)
    ax = fig.add_axes([0.06, 0.36, 0.52, 0.55])
    _draw_room(ax, s, arena, extra_xy=[result.twin[:, :2]])
    ax.plot(result.logged[:, 0], result.logged[:, 1], "-", color="black", lw=2.2, label="logged (mocap)", zorder=4)
    ax.plot(result.twin[:, 0], result.twin[:, 1], "--", color="tab:blue", lw=2.0, label="twin, open loop", zorder=5)
    ax.plot(*result.logged[0, :2], "o", ms=9, mfc="white", mec="black", mew=2, zorder=6, label="start")
    ax.plot(*result.logged[-1, :2], "X", ms=10, color="black", zorder=6)
    ax.plot(*result.twin[-1, :2], "X", ms=10, color="tab:blue", zorder=6)
    ax.legend(loc="upper left", fontsize=7.5, framealpha=0.85)
    ax.set_title("from above", fontsize=10)
    t = result.t + offset_s
    az = fig.add_axes([0.65, 0.36, 0.32, 0.55])
    _shade_states(az, s)
    az.plot(t, result.logged[:, 2], color="black", lw=1.8, label="logged z")
    az.plot(t, result.twin[:, 2], "--", color="tab:blue", lw=1.6, label="twin z")
    az.set_xlabel("time since the log's start (s)")
    az.set_ylabel("altitude (m)")
    az.set_title("altitude", fontsize=10)
    az.grid(True, lw=0.3, alpha=0.6)
    from matplotlib.patches import Patch

    states = [k for k in STATE_COLORS if any(st == k for _, _, st in s.state_spans())]
    handles = az.get_legend_handles_labels()[0] + [Patch(fc=STATE_COLORS[k], ec="0.6", label=k) for k in states]
    az.legend(handles=handles, loc="lower center", fontsize=7.5, framealpha=0.9, ncol=2)
    ae = fig.add_axes([0.06, 0.06, 0.91, 0.22])
    _shade_states(ae, s)
    st = result.stats
    ae.plot(t, result.error * 100, color="tab:red", lw=1.5, label="3-D position error")
    horiz = np.hypot(*(result.logged[:, :2] - result.twin[:, :2]).T) * 100
    ae.plot(t, horiz, color="tab:orange", lw=1.0, ls="--", label="horizontal part")
    if st["mean_m"] is not None:
        ae.axhline(st["mean_m"] * 100, color="0.3", ls=":", lw=1.0, label=f"mean {st['mean_m'] * 100:.1f} cm")
        ae.plot(st["max_at_s"] + offset_s, st["max_m"] * 100, "v", color="tab:red", ms=8,
                label=f"max {st['max_m'] * 100:.1f} cm at {st['max_at_s'] + offset_s:.1f} s")
    ae.set_ylim(0, max(1.0, float(result.error.max()) * 100 * 1.3) if len(result.error) else 1.0)
    ae.set_xlim(0, max(s.end_t, float(t[-1]) if len(t) else 1.0))
    ae.set_xlabel("time since the log's start (s)")
    ae.set_ylabel("position error,\ntwin vs log (cm)")
    ae.grid(True, lw=0.3, alpha=0.6)
    ae.legend(loc="upper left", fontsize=8, ncol=4)
    what = ("the twin flying the logged rc open loop" + (" (rc zeroed)" if result.zero_rc else "")
            + f": error mean {st['mean_m'] * 100:.1f} cm, max {st['max_m'] * 100:.1f} cm, "
              f"end {st['end_m'] * 100:.1f} cm")
    fig.suptitle(_title(s, log_path, what), fontsize=10.5)
    fig.savefig(out)
    plt.close(fig)
    return out


def output_paths(log_path: Path, out_dir: Path | None) -> dict[str, Path]:
    base = (out_dir if out_dir is not None else log_path.parent) / log_path.stem
    return {k: base.with_name(f"{base.name}.{k}.png") for k in ("trajectory", "timeseries", "twin")}


def plot_flight(data: flog.FlightLogData, out_dir: Path | None = None, arena=None, twin_result=None) -> list[Path]:
    """Write the PNGs of one flight log (next to it, or into `out_dir`); the paths written."""
    log_path = Path(data.path)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    paths = output_paths(log_path, out_dir)
    s = series(data, arena)
    written = [plot_trajectory(s, paths["trajectory"], log_path, arena),
               plot_timeseries(s, paths["timeseries"], log_path)]
    if twin_result is not None:
        drone_poses = data.topic(flog.pose_topic(s.drone))
        offset = (drone_poses[0].log_time - s.t0_ns) / 1e9 if drone_poses else 0.0
        written.append(plot_twin(s, twin_result, offset, paths["twin"], log_path, arena))
    return written


__all__ = ["FlightSeries", "Mark", "age_since", "at_times", "frame_intervals", "horizontal_distance", "map_marks",
           "output_paths", "path_speed", "plot_flight", "plot_timeseries", "plot_trajectory", "plot_twin", "series",
           "video_gaps"]
