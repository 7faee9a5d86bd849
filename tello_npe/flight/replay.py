"""`tello-npe replay flights/X.mcap [--model models/OTHER.onnx]`: what happened, and what another policy
would have done.

Without `--model` it prints the supervisor's timeline (every state with its
reason and time), the outcome, durations, distance flown, the minimum
clearance (where the log knows the obstacles), decision rate and latency.

With `--model` it runs another exported policy on the logged observations
and reports how often it would have chosen the logged action, per head and
for both heads together. When the other model takes the same input as the
one flown (image size, frame stack), the exact logged policy inputs (the
lossless `/observation/image` frames) are used; otherwise the observation is
rebuilt from the logged camera JPEGs with the other model's preprocessing
(close, not exact: JPEG is lossy), and the report says which.

`--plot [DIR]` draws the flight (tello_npe/flight/replay_plot.py: the trajectory on the arena's map and
the time plots), `--video OUT.mp4` writes the camera frames with the policy's action, Q-values and the
distance to the goal drawn over them (tello_npe/flight/replay_video.py), and `--twin` flies the logged
commands open loop in the twin from the logged start and reports how far it ends up from the logged
trajectory (sim/open_loop.py, imported in that branch only: flight code never loads PyBullet).

Works on logs cut short (SIGKILL): it reports what was flushed. Mistakes (no such file, not a flight log,
no camera frames for --video, an arena the log names that does not exist here for --twin) are one line on
stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from tello_npe.flight import log as flog
from tello_npe.flight.log import FlightLogData, read_flight_log
from tello_npe.flight.replay_plot import video_gaps
from tello_npe.flight.summary import FlightSummary, min_clearance, obstacles_from_json, path_length, percentile

TERMINAL = ("LANDED", "CRASHED", "EMERGENCY")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="a flight log (flights/*.mcap)")
    parser.add_argument("--model", help="another exported policy (models/NAME.onnx, card beside it) to compare")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument("--plot", nargs="?", const="", default=None, metavar="DIR",
                        help="write PNGs of the flight (trajectory on the arena map, time plots; with --twin the "
                             "twin comparison) next to the log, or into DIR")
    parser.add_argument("--video", metavar="OUT.mp4",
                        help="write the camera frames with the action, Q-values and distance to goal drawn over")
    parser.add_argument("--twin", action="store_true",
                        help="fly the logged commands open loop in the twin and report the position error against "
                             "the logged trajectory (the sim-to-real gap; needs PyBullet)")


def _t(ns: int, t0: int) -> float:
    return (ns - t0) / 1e9


def analyse(data: FlightLogData) -> dict:
    """The report of one flight log, as plain data."""
    all_times = [m.log_time for msgs in data.messages.values() for m in msgs]
    t0 = min(all_times) if all_times else 0
    t_end = max(all_times) if all_times else 0
    records = data.topic(flog.SUPERVISOR)
    sup = []  # the state changes (the channel also carries event-only records)
    for m in records:
        if m.data.get("changed") is False:
            continue
        if sup and (sup[-1].data.get("state"), sup[-1].data.get("reason")) == (m.data.get("state"),
                                                                               m.data.get("reason")):
            continue
        sup.append(m)
    events: dict[str, int] = {}
    for m in records:
        for e in m.data.get("events", []):
            key = e.split(" by ")[0].split(" (")[0]
            events[key] = events.get(key, 0) + 1
    timeline = [{"t": round(_t(m.log_time, t0), 3), "state": m.data.get("state"), "reason": m.data.get("reason", "")}
                for m in sup]
    start = next((m.log_time for m in sup if m.data.get("state") in ("TAKING_OFF",)), None)
    if start is None:
        start = next((m.log_time for m in sup if m.data.get("state") == "FLYING"), None)
    end = next((m.log_time for m in sup if m.data.get("state") in TERMINAL), None)
    outcome = None
    summary = data.summary or {}
    if summary.get("outcome"):
        outcome = summary["outcome"]
    else:
        outcomes = [m.data.get("outcome") for m in sup if m.data.get("outcome")]
        outcome = outcomes[-1] if outcomes else None
        if outcome is None or end is None:
            outcome = f"{outcome or 'unknown'} (log ends before the flight did)"
    drone = data.meta("flight", "drone", "tello1")
    poses = data.topic(flog.pose_topic(drone))
    lo = start if start is not None else t0
    hi = end if end is not None else t_end
    flown = [(p.data.pose.position.x, p.data.pose.position.y, p.data.pose.position.z)
             for p in poses if lo <= p.log_time <= hi] if start is not None else []
    obstacles = obstacles_from_json(data.meta("flight", "obstacles", []) or [])
    clearance = min_clearance(flown, obstacles, float(data.meta("flight", "body_radius", 0.0) or 0.0))
    duration = _t(hi, lo) if start is not None else 0.0
    held = 0.0
    for a, b in zip(sup, sup[1:] + [None]):
        if a.data.get("state") == "HOLDING":
            held += _t((b.log_time if b else t_end), a.log_time)
    policy = data.topic(flog.POLICY)
    rcs = data.topic(flog.RC)
    latencies = [m.data["latency_ms"] for m in rcs if isinstance(m.data.get("latency_ms"), (int, float))]
    rc_kinds: dict[str, int] = {}
    for m in rcs:
        rc_kinds[m.data.get("kind", "?")] = rc_kinds.get(m.data.get("kind", "?"), 0) + 1
    span = _t(policy[-1].log_time, policy[0].log_time) if len(policy) > 1 else 0.0
    sent = [m.log_time for m in rcs if m.data.get("kind") in ("rc", "hover")]
    sent_span = _t(sent[-1], sent[0]) if len(sent) > 1 else 0.0
    battery = [float(b) for b in ((m.data.get("fields") or {}).get("bat") for m in data.topic(flog.TELLO_STATE))
               if isinstance(b, (int, float)) and not isinstance(b, bool)]
    frame_times = [_t(m.log_time, t0) for m in data.topic(flog.CAMERA)]
    gaps = video_gaps(frame_times)
    pct = (lambda q: None if not latencies else round(percentile(latencies, q), 3))  # noqa: E731
    report = {
        "log": str(data.path),
        "complete": data.complete,
        "cut_short": None if data.complete else data.error,
        "damage": data.damage_note(),
        "twin": data.meta("flight", "twin"),
        "model": data.meta("flight", "model"),
        "arena": data.meta("flight", "arena"),
        "goal": data.meta("flight", "goal"),
        "timeline": timeline,
        "outcome": outcome,
        "log_duration_s": round(_t(t_end, t0), 3),
        "flight_duration_s": round(duration, 3),
        "holding_s": round(held, 3),
        "distance_m": round(path_length(flown), 3),
        "min_clearance_m": None if clearance is None else round(clearance, 3),
        "decisions": len(policy),
        "shielded_decisions": sum(bool(m.data.get("shielded")) for m in policy),
        "decision_rate_hz": round((len(policy) - 1) / span, 2) if span > 0 else None,
        "latency_ms_p50": pct(50),
        "latency_ms_p90": pct(90),
        "latency_ms_p99": pct(99),
        "latency_ms_max": None if not latencies else round(max(latencies), 3),
        "command_rate_hz": round((len(sent) - 1) / sent_span, 2) if sent_span > 0 else None,
        "battery_start_pct": battery[0] if battery else None,
        "battery_end_pct": battery[-1] if battery else None,
        "battery_used_pct": round(battery[0] - battery[-1], 3) if battery else None,
        "commands": rc_kinds,
        "events": events,
        "nonfinite_outputs": sum(1 for m in policy if m.data.get("finite") is False),
        "camera_frames": len(data.topic(flog.CAMERA)),
        "video_gaps": [{"t": round(t, 3), "s": round(d, 3)} for t, d in gaps],
    }
    return report


def stacked_goal_features(times_ns: np.ndarray, rows: list[tuple[float, float]], newest_ns: int,
                          newest: tuple[float, float], depth: int, interval_ns: int, scale: float) -> np.ndarray:
    """The goal features a policy stacking `depth` goal vectors `interval_ns` apart would have had at newest_ns.

    `times_ns` (sorted) and `rows` (distance, bearing) are the logged decisions; each older slot takes the
    newest one at or before its time (the first logged where none is that old, as the flight's TimedStack
    fills), the newest slot `newest`, the decision's own. Oldest first, as `goal_features` per slot.
    """
    from tello_npe.observation import goal_features

    parts = []
    for k in range(depth - 1, 0, -1):
        i = int(np.searchsorted(times_ns, newest_ns - k * interval_ns, side="right")) - 1
        parts.append(goal_features(*rows[max(i, 0)], scale))
    parts.append(goal_features(*newest, scale))
    return np.concatenate(parts)


def logged_goal_vector(record: dict) -> tuple[float, float]:
    """The (distance, bearing) the flown policy was fed at a decision."""
    return float(record["distance"]), float(record["bearing"])


def goal_input_of(data: FlightLogData, goal_input: str):
    """`record -> (distance, bearing)`: a decision's goal vector as a policy with `goal_input` (its card's
    goal_features.input) would have been fed it: the logged one where the flight fed that input, else rebuilt
    from the decision's logged pose and goal (for `route`, through the walls the supervisor knew, planned as `fly`
    plans them). ValueError where the log lacks what that needs (a log from before decisions logged their pose)."""
    from tello_npe.geometry import goal_vector
    from tello_npe.route import REPLAN_DISTANCE, WallRoute, mapped_walls

    flown = data.meta("flight", "goal_input", "goal") or "goal"  # logs from before the setting: the goal
    walls = mapped_walls(obstacles_from_json(data.meta("flight", "supervisor_obstacles", []) or []))
    if goal_input == flown or not walls:  # with no mapped wall the two inputs are the same numbers
        return logged_goal_vector
    bounds = data.meta("flight", "arena_bounds", None)
    if goal_input == "route" and bounds is None:
        raise ValueError("the policy's goal input is route, and this log does not record the arena's bounds "
                         "(metadata flight.arena_bounds) to plan it")
    clearance = float(data.meta("flight", "collision_clearance", 0.0) or 0.0)
    radius = float(data.meta("flight", "goal_radius", 0.0) or 0.0)
    altitude = float((data.meta("flight", "config", {}) or {}).get("flight", {}).get("altitude", 1.0))
    current: list[WallRoute] = []  # the route in force, planned again as `fly` plans it

    def rebuilt(record: dict) -> tuple[float, float]:
        if "position" not in record or "goal" not in record:
            raise ValueError(f"the policy's goal input is {goal_input} and the flight fed {flown}; this log's "
                             "decisions do not record the pose and goal to rebuild it (logs from before this release)")
        xy, yaw, goal = record["position"][:2], float(record["yaw"]), tuple(record["goal"][:2])
        if goal_input == "goal":
            return goal_vector(xy, yaw, goal)
        if not current or math.dist(current[0].goal_xy, goal) > REPLAN_DISTANCE:
            current[:] = [WallRoute.plan(bounds[0], bounds[1], clearance, walls, goal, radius, altitude)]
        return current[0].goal_vector(xy, yaw)

    return rebuilt


def agreement(data: FlightLogData, policy) -> dict:
    """How often `policy` (a tello_npe.policy.runtime.Policy) picks the logged action."""
    from tello_npe.observation import DEFAULT_DISTANCE_SCALE, preprocess_frame

    records = [m for m in data.topic(flog.POLICY) if m.data.get("action") and m.data.get("stack_ns")]
    obs_meta = data.meta("flight", "observation", {}) or {}
    interval_ns = int(round(policy.frame_interval * 1e9))  # the other policy's own frame spacing
    exact = (int(obs_meta.get("image_size", -1)) == policy.image_size
             and int(obs_meta.get("frame_stack", -1)) == policy.frame_stack
             and abs(float(obs_meta.get("interval", -1.0)) - policy.frame_interval) < 1e-6)
    raw = {flog.stamp_ns(m.data): m.data for m in data.topic(flog.OBSERVATION)} if exact else {}
    cams = {m.log_time: m.data for m in data.topic(flog.CAMERA)} if not exact else {}
    cam_times = np.array(sorted(cams), dtype=np.int64)
    scale = float(policy.goal_features.get("distance_scale", DEFAULT_DISTANCE_SCALE))
    policy_goal_vector = goal_input_of(data, policy.goal_input)
    same_goal_input = policy_goal_vector is logged_goal_vector  # else rebuilt from the logged poses
    cache: dict[int, np.ndarray] = {}
    # a policy that stacks goal vectors gets the logged ones at its own frames' times
    frame_time = (lambda r: int(r.get("frame_ns", r["stack_ns"][-1])))  # noqa: E731
    goal_times = np.array([frame_time(m.data) for m in records], dtype=np.int64)
    order = np.argsort(goal_times, kind="stable")
    goal_times = goal_times[order]
    goal_rows = [policy_goal_vector(records[i].data) for i in order]

    # the policy's episode starts at the flight's first decision, whose newest frame fills the stack (fly's
    # `_restart_stacks`): older frames (the ground, the climb) are never stacked
    start = min((int(m.data["stack_ns"][-1]) for m in records), default=0)

    def camera_frame(t: int) -> np.ndarray | None:
        """The policy's preprocessed frame from the newest camera frame at or before t (not before the start)."""
        if len(cam_times) == 0:
            return None
        i = int(np.searchsorted(cam_times, max(t, start), side="right")) - 1
        stamp = int(cam_times[max(i, 0)])
        if stamp not in cache:
            cache[stamp] = preprocess_frame(flog.decode_jpeg(cams[stamp]), policy.image_size)
        return cache[stamp]

    same = [0, 0, 0]
    used = skipped = 0
    for m in records:
        r = m.data
        if exact:
            frames = [raw.get(int(s)) for s in r["stack_ns"]]
            if any(f is None for f in frames):
                skipped += 1
                continue
            image = np.concatenate([flog.decode_raw(f) for f in frames], axis=0)
        else:
            newest = int(r["stack_ns"][-1])
            frames = [camera_frame(newest - k * interval_ns) for k in range(policy.frame_stack - 1, -1, -1)]
            if any(f is None for f in frames):
                skipped += 1
                continue
            image = np.concatenate(frames, axis=0)
        logged_goal = r.get("goal_features") or []
        if exact and same_goal_input and len(logged_goal) == 2 * policy.goal_stack:  # the stack the flight fed, as it was
            goal = np.asarray(logged_goal, dtype=np.float32)
        else:  # rebuilt from the decisions' goal vectors at this policy's frame times
            goal = stacked_goal_features(goal_times, goal_rows, frame_time(r),
                                         policy_goal_vector(r), policy.goal_stack, interval_ns,
                                         scale)
        act = policy.act(image, goal)
        logged = [int(v) for v in r["action"]]
        f_ok, l_ok = act.forward == logged[0], act.lateral == logged[1]
        same[0] += f_ok
        same[1] += l_ok
        same[2] += f_ok and l_ok
        used += 1
    rate = (lambda k: None if used == 0 else round(same[k] / used, 4))
    observations = "exact logged inputs" if exact else "rebuilt from camera JPEGs (approximate)"
    if not same_goal_input:
        observations += f"; its goal input ({policy.goal_input}) rebuilt from the logged poses"
    return {"model": str(policy.model_path), "observations": observations, "decisions": used, "skipped": skipped,
            "forward": rate(0), "lateral": rate(1), "both": rate(2)}


def _times(n: int) -> str:
    return "once" if n == 1 else "twice" if n == 2 else f"{n} times"


def _ms(v) -> str:
    return "n/a" if v is None else f"{v:.1f} ms"


def summary_lines(report: dict) -> list[str]:
    """The flight in words: outcome, duration, distance, energy, clearance, events, loop rate, latency, video."""
    r = report
    out = [f"  outcome      {r['outcome'] or 'unknown'}"]
    landed = bool(r["timeline"]) and r["timeline"][-1]["state"] in TERMINAL
    dur = (f"{r['flight_duration_s']:.1f} s from the takeoff command to "
           f"{r['timeline'][-1]['state'].lower() if landed else 'the end of the log'}"
           if r["flight_duration_s"] else "no takeoff in this log")
    out.append(f"  duration     {dur} (the log spans {r['log_duration_s']:.1f} s)"
               + (f"; {r['holding_s']:.1f} s of it holding" if r["holding_s"] else ""))
    out.append(f"  distance     {r['distance_m']:.2f} m flown (mocap path, airborne part)")
    if r.get("battery_start_pct") is None:
        out.append("  energy       n/a (no battery readings in the Tello state)")
    else:
        used = r["battery_used_pct"]
        rate = (f", {used / r['flight_duration_s'] * 60:.1f} %/min of flight"
                if r["flight_duration_s"] and used > 0 else "")
        out.append(f"  energy       battery {r['battery_start_pct']:g} % at the start, {r['battery_end_pct']:g} % at "
                   f"the end: {used:g} % used{rate}")
    out.append("  clearance    " + ("n/a (the log knows no obstacles)" if r["min_clearance_m"] is None else
                                    f"{r['min_clearance_m']:.2f} m at the closest approach to a known obstacle"))
    events = r.get("events") or {}
    out.append("  events       " + (", ".join(f"{k} {_times(v)}" for k, v in sorted(events.items()))
                                    if events else "none"))
    rate = "" if r["decision_rate_hz"] is None else f" at {r['decision_rate_hz']:.1f} Hz"
    kinds = r.get("commands") or {}
    sent = sum(kinds.values())
    what = ", ".join(f"{n} {k}" for k, n in sorted(kinds.items(), key=lambda kv: (-kv[1], kv[0])))
    crate = "" if r.get("command_rate_hz") is None else f"; rc and hover at {r['command_rate_hz']:.1f} Hz"
    shielded = r.get("shielded_decisions") or 0
    out.append(f"  loop         {r['decisions']} policy decisions{rate}"
               + (f" ({shielded} changed by the shield)" if shielded else "") + f"; {sent} commands sent"
               + (f" ({what}){crate}" if sent else ""))
    if r["latency_ms_p50"] is None:
        out.append("  latency      n/a (no policy decision reached the drone)")
    else:
        out.append(f"  latency      frame arrival to rc sent: median {_ms(r['latency_ms_p50'])}, "
                   f"p90 {_ms(r.get('latency_ms_p90'))}, p99 {_ms(r['latency_ms_p99'])}, "
                   f"max {_ms(r.get('latency_ms_max'))}")
    gaps = r.get("video_gaps") or []
    video = f"{r['camera_frames']} camera frames"
    if gaps:
        longest = max(gaps, key=lambda g: g["s"])
        video += (f"; {len(gaps)} gap{'s' if len(gaps) > 1 else ''} in the video, the longest {longest['s']:.2f} s "
                  f"from {longest['t']:.2f} s")
    elif r["camera_frames"]:
        video += "; no gap in the video"
    if r["nonfinite_outputs"]:
        video += f"; {r['nonfinite_outputs']} non-finite policy outputs"
    out.append(f"  video        {video}")
    return out


def twin_lines(t: dict) -> list[str]:
    st = t["error"]
    cm = (lambda v: "n/a" if v is None else f"{100 * v:.1f} cm")  # noqa: E731
    lines = [f"twin, open loop ({t['commands']} logged commands flown in a twin of arena {t['arena']} from the first "
             f"pose, {t['samples']} poses over {t['duration_s']:.1f} s):",
             f"  position error mean {cm(st['mean_m'])}, max {cm(st['max_m'])}"
             + ("" if st["max_at_s"] is None else f" (at {st['max_at_s'] + t['offset_s']:.1f} s)")
             + f", at the end {cm(st['end_m'])} (horizontal {cm(st['end_horizontal_m'])}, "
               f"vertical {cm(st['end_vertical_m'])})",
             f"  the twin's drone ended {t['phase']}" + (f" ({t['crash']})" if t.get("crash") else "")]
    lines += [f"  note: {n}" for n in t.get("notes", [])]
    return lines


def format_report(report: dict) -> str:
    lines = [f"flight log {report['log']}" + ("" if report["complete"] else f" (cut short: {report['cut_short']})")]
    goal = report["goal"]
    if isinstance(goal, (list, tuple)):
        goal = "at (" + ", ".join(f"{float(v):.2f}" for v in goal) + ") m"
    lines.append(f"  {'in the twin (fly --sim)' if report['twin'] else 'real drone'}, arena {report['arena']}, "
                 f"goal {goal}, model {report['model']}")
    lines.append("timeline:")
    for row in report["timeline"]:
        lines.append(f"  {row['t']:8.2f} s  {row['state']:<11} {row['reason']}")
    lines.append("summary:")
    lines += summary_lines(report)
    if "agreement" in report:
        a = report["agreement"]
        pct = (lambda v: "n/a" if v is None else f"{100 * v:.1f}%")
        lines.append(f"other policy {a['model']} on {a['decisions']} decisions ({a['observations']}): agrees with "
                     f"the logged action forward {pct(a['forward'])}, lateral {pct(a['lateral'])}, "
                     f"both {pct(a['both'])}" + (f"; {a['skipped']} skipped (frames missing)" if a["skipped"] else ""))
    if "twin_replay" in report:
        lines += twin_lines(report["twin_replay"])
    for path in report.get("outputs", []):
        lines.append(f"wrote {path}")
    s = FlightSummary(report["outcome"], report["flight_duration_s"], report["distance_m"],
                      report["min_clearance_m"], report["log"])
    lines.append(s.line())
    return "\n".join(lines)


def _fail(message: str) -> int:
    print(f"tello-npe replay: {message}", file=sys.stderr)
    return 2


def load_log_arena(data: FlightLogData):
    """The arena the log names: its source file where that exists here, else the name (a built-in arena).
    Raises ArenaError (one line) when neither exists."""
    from tello_npe.arena import ArenaError, load_arena

    name, source = data.meta("flight", "arena"), data.meta("flight", "arena_source")
    if isinstance(source, str) and source and Path(source).is_file():
        return load_arena(source)
    if not isinstance(name, str) or not name:
        raise ArenaError(f"{data.path}: the log names no arena")
    try:
        return load_arena(name)
    except ArenaError as e:
        where = f" (flown from {source})" if source else ""
        raise ArenaError(f"{data.path}: the log's arena '{name}'{where} does not exist here: {e}") from None


def _twin_report(data: FlightLogData, arena, result) -> dict:
    poses = data.topic(flog.pose_topic(data.meta("flight", "drone", "tello1") or "tello1"))
    t0 = min(m.log_time for msgs in data.messages.values() for m in msgs)
    st = result.stats
    return {"arena": arena.name, "commands": result.commands, "samples": st["samples"],
            "duration_s": round(st["duration_s"], 3), "offset_s": round((poses[0].log_time - t0) / 1e9, 3),
            "start": result.start, "phase": result.phase, "crash": result.crash, "notes": result.notes,
            "error": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in st.items()
                      if k not in ("samples", "duration_s")}}


def run(args: argparse.Namespace) -> int:
    path = Path(args.log)
    if not path.exists():
        return _fail(f"{path}: no such file")
    if path.is_dir():
        return _fail(f"{path}: a directory, not a flight log")
    try:
        data = read_flight_log(path)
    except flog.FlightLogError as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"{path}: {e.strerror or e}")
    plot_dir = None
    if args.plot is not None:
        plot_dir = Path(args.plot) if args.plot else None
        if plot_dir is not None and plot_dir.exists() and not plot_dir.is_dir():
            return _fail(f"--plot {plot_dir}: exists and is not a directory")
    video = Path(args.video) if args.video else None
    if video is not None:
        if video.suffix.lower() != ".mp4":
            return _fail(f"--video {video}: the output must be an .mp4 file")
        if video.is_dir():
            return _fail(f"--video {video}: a directory, not a file")
        if not data.topic(flog.CAMERA):
            return _fail(f"{path}: the log has no camera frames ({flog.CAMERA}): nothing to make a video of")
    arena = None
    if args.twin or args.plot is not None:
        from tello_npe.arena import ArenaError

        try:
            arena = load_log_arena(data)
        except ArenaError as e:
            if args.twin:
                return _fail(f"--twin: {e}")
            print(f"tello-npe replay: {e}; the map shows the log's obstacles without the room", file=sys.stderr)
    report = analyse(data)
    if args.model:
        from tello_npe.policy.runtime import ModelCardError, Policy

        try:
            policy = Policy.load(args.model)
        except ModelCardError as e:
            return _fail(str(e))
        try:
            report["agreement"] = agreement(data, policy)
        except ValueError as e:  # the log lacks what the policy's own goal input needs
            return _fail(f"{args.log}: --model {args.model}: {e}")
    twin_result = None
    if args.twin:
        try:
            from sim.open_loop import replay_log  # PyBullet: only here, never on the flight's import path
        except ImportError as e:
            return _fail(f"--twin needs the twin (pip install -e '.[sim]'): {e}")
        try:
            twin_result = replay_log(data, arena)
        except ValueError as e:
            return _fail(f"--twin: {path}: {e}")
        report["twin_replay"] = _twin_report(data, arena, twin_result)
    outputs: list[str] = []
    try:
        if args.plot is not None:
            try:
                from tello_npe.flight.replay_plot import plot_flight

                outputs += [str(p) for p in plot_flight(data, plot_dir, arena, twin_result)]
            except ImportError as e:
                return _fail(f"--plot needs matplotlib (pip install matplotlib): {e}")
        if video is not None:
            from tello_npe.flight.replay_video import write_video
            from tello_npe.flight.replay_plot import series

            try:
                written = write_video(data, video, goal=series(data, arena).goal)
            except ValueError as e:
                return _fail(str(e))
            except ImportError as e:
                return _fail(f"--video needs PyAV (pip install av): {e}")
            report["video"] = written
            outputs.append(str(video))
    except OSError as e:
        return _fail(f"cannot write {e.filename or ''}: {e.strerror or e}")
    if outputs:
        report["outputs"] = outputs
    if args.json:
        print(json.dumps(report, indent=2, default=lambda v: None if isinstance(v, float) and math.isnan(v) else v))
    else:
        print(format_report(report))
    if data.damage:  # what was shown is less than the file holds
        print(f"tello-npe replay: {data.damage_note()}", file=sys.stderr)
        return 1
    return 0
