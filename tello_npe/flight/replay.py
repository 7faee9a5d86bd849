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

Works on logs cut short (SIGKILL): it reports what was flushed.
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
from tello_npe.flight.summary import FlightSummary, min_clearance, obstacles_from_json, path_length, percentile

TERMINAL = ("LANDED", "EMERGENCY")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="a flight log (flights/*.mcap)")
    parser.add_argument("--model", help="another exported policy (models/NAME.onnx, card beside it) to compare")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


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
    report = {
        "log": str(data.path),
        "complete": data.complete,
        "cut_short": None if data.complete else data.error,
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
        "decision_rate_hz": round((len(policy) - 1) / span, 2) if span > 0 else None,
        "latency_ms_p50": None if not latencies else round(percentile(latencies, 50), 3),
        "latency_ms_p99": None if not latencies else round(percentile(latencies, 99), 3),
        "commands": rc_kinds,
        "events": events,
        "nonfinite_outputs": sum(1 for m in policy if m.data.get("finite") is False),
        "camera_frames": len(data.topic(flog.CAMERA)),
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
    cache: dict[int, np.ndarray] = {}
    # a policy that stacks goal vectors gets the logged ones at its own frames' times
    frame_time = (lambda r: int(r.get("frame_ns", r["stack_ns"][-1])))  # noqa: E731
    goal_times = np.array([frame_time(m.data) for m in records], dtype=np.int64)
    order = np.argsort(goal_times, kind="stable")
    goal_times = goal_times[order]
    goal_rows = [(float(records[i].data["distance"]), float(records[i].data["bearing"])) for i in order]

    def camera_frame(t: int) -> np.ndarray | None:
        """The policy's preprocessed frame from the newest camera frame at or before t."""
        if len(cam_times) == 0:
            return None
        i = int(np.searchsorted(cam_times, t, side="right")) - 1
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
        if exact and len(logged_goal) == 2 * policy.goal_stack:  # the stack the flight fed, as it was
            goal = np.asarray(logged_goal, dtype=np.float32)
        else:  # rebuilt from the decisions' goal vectors at this policy's frame times
            goal = stacked_goal_features(goal_times, goal_rows, frame_time(r),
                                         (float(r["distance"]), float(r["bearing"])), policy.goal_stack, interval_ns,
                                         scale)
        act = policy.act(image, goal)
        logged = [int(v) for v in r["action"]]
        f_ok, l_ok = act.forward == logged[0], act.lateral == logged[1]
        same[0] += f_ok
        same[1] += l_ok
        same[2] += f_ok and l_ok
        used += 1
    rate = (lambda k: None if used == 0 else round(same[k] / used, 4))
    return {"model": str(policy.model_path), "observations": "exact logged inputs" if exact else
            "rebuilt from camera JPEGs (approximate)", "decisions": used, "skipped": skipped,
            "forward": rate(0), "lateral": rate(1), "both": rate(2)}


def format_report(report: dict) -> str:
    lines = [f"flight log {report['log']}" + ("" if report["complete"] else f" (cut short: {report['cut_short']})")]
    lines.append(f"  {'twin' if report['twin'] else 'real drone'}, arena {report['arena']}, goal {report['goal']}, "
                 f"model {report['model']}")
    lines.append("timeline:")
    for row in report["timeline"]:
        lines.append(f"  {row['t']:8.2f} s  {row['state']:<11} {row['reason']}")
    s = FlightSummary(report["outcome"], report["flight_duration_s"], report["distance_m"],
                      report["min_clearance_m"], report["log"])
    lines.append(s.line())
    lat = ("n/a" if report["latency_ms_p50"] is None
           else f"p50 {report['latency_ms_p50']:.2f} ms, p99 {report['latency_ms_p99']:.2f} ms")
    rate = "n/a" if report["decision_rate_hz"] is None else f"{report['decision_rate_hz']:.1f} Hz"
    lines.append(f"decisions: {report['decisions']} at {rate}; decision latency {lat}; holding "
                 f"{report['holding_s']:.1f} s; commands {report['commands']}; non-finite outputs "
                 f"{report['nonfinite_outputs']}; camera frames {report['camera_frames']}")
    if report.get("events"):
        lines.append("supervisor events: " + ", ".join(f"{k} x{v}" for k, v in sorted(report["events"].items())))
    if "agreement" in report:
        a = report["agreement"]
        pct = (lambda v: "n/a" if v is None else f"{100 * v:.1f}%")
        lines.append(f"other policy {a['model']} on {a['decisions']} decisions ({a['observations']}): agrees with "
                     f"the logged action forward {pct(a['forward'])}, lateral {pct(a['lateral'])}, "
                     f"both {pct(a['both'])}" + (f"; {a['skipped']} skipped (frames missing)" if a["skipped"] else ""))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    path = Path(args.log)
    if not path.exists():
        print(f"tello-npe replay: {path}: no such file", file=sys.stderr)
        return 2
    try:
        data = read_flight_log(path)
    except flog.FlightLogError as e:
        print(f"tello-npe replay: {e}", file=sys.stderr)
        return 2
    report = analyse(data)
    if args.model:
        from tello_npe.policy.runtime import ModelCardError, Policy

        try:
            policy = Policy.load(args.model)
        except ModelCardError as e:
            print(f"tello-npe replay: {e}", file=sys.stderr)
            return 2
        report["agreement"] = agreement(data, policy)
    if args.json:
        print(json.dumps(report, indent=2, default=lambda v: None if isinstance(v, float) and math.isnan(v) else v))
    else:
        print(format_report(report))
    return 0
