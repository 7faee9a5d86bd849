"""`tello-npe calibrate flights/*.mcap`: measure how this drone answers rc commands, from flights it flew.

The policy's velocity levels reach the Tello as rc units through the rc
scale of `--config` (`[flight] rc_speed_per_unit`, ...), whose defaults are
the paper's mapping (0.04 m/s per unit), not a measurement of this drone,
battery or firmware. A drone that flies slower or faster than the scale
says flies a policy that sees the world move at a speed it never trained on.

This command reads the rc commands sent and the mocap poses of one or more
flight logs (any flight: a policy flight commands enough variety), fits a
first-order response per axis (`rc_fit.py`), and prints the measured scale,
the response time and delay, how well the model explains the motion, and
the `[flight]` lines to put in the config. Several flights fit together.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from tello_npe.flight import log as flog
from tello_npe.flight.rc_fit import Segment, fit_rc_response, horizontal_scale
from tello_npe.geometry import yaw_from_quaternion

AIRBORNE = ("FLYING", "HOLDING")  # supervisor states in which rc commands steer the drone
UNITS = {"forward": "m/s", "lateral": "m/s", "vertical": "m/s", "yaw": "deg/s"}


class CalibrationError(ValueError):
    """A log that cannot be calibrated from; the message names the file and what it lacks."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", help="flight logs (flights/*.mcap) of the drone to calibrate")
    parser.add_argument("--drone", help="its rigid body name (default: the one each log flew)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def segments_of(data: flog.FlightLogData, drone: str | None = None) -> list[Segment]:
    """The airborne stretches of one log as `Segment`s (commands and poses, seconds since the first record)."""
    path = data.path
    drone = drone or data.meta("flight", "drone")
    if not drone:
        raise CalibrationError(f"{path}: metadata 'flight' names no drone: give --drone")
    config = data.meta("flight", "config", {}) or {}
    yaw_offset = float((config.get("flight") or {}).get("yaw_offset", 0.0))
    poses = data.topic(flog.pose_topic(drone))
    if not poses:
        raise CalibrationError(f"{path}: no poses on {flog.pose_topic(drone)}")
    rcs = [m for m in data.topic(flog.RC) if m.data.get("kind") in ("rc", "hover") and len(m.data.get("rc", ())) == 4]
    if not rcs:
        raise CalibrationError(f"{path}: no rc commands on {flog.RC} (a dry run, or a flight that never flew)")
    t0 = min(poses[0].log_time, rcs[0].log_time)
    windows, start = [], None  # airborne spans from the supervisor's state changes
    for m in data.topic(flog.SUPERVISOR):
        if m.data.get("changed") is False:
            continue
        up = m.data.get("state") in AIRBORNE
        if up and start is None:
            start = m.log_time
        elif not up and start is not None:
            windows.append((start, m.log_time))
            start = None
    if start is not None:  # a log cut off in the air
        windows.append((start, max(poses[-1].log_time, rcs[-1].log_time)))

    pose_t = np.array([(m.log_time - t0) / 1e9 for m in poses])
    positions = np.array([(m.data.pose.position.x, m.data.pose.position.y, m.data.pose.position.z) for m in poses])
    yaws = np.array([yaw_from_quaternion(m.data.pose.orientation.x, m.data.pose.orientation.y,
                                         m.data.pose.orientation.z, m.data.pose.orientation.w) for m in poses])
    yaws = yaws + yaw_offset
    rc_t = np.array([(m.log_time - t0) / 1e9 for m in rcs])
    rc = np.array([m.data["rc"] for m in rcs], dtype=int)
    out = []
    for lo, hi in windows:
        lo_s, hi_s = (lo - t0) / 1e9, (hi - t0) / 1e9
        r = (rc_t >= lo_s) & (rc_t <= hi_s)
        p = (pose_t >= lo_s) & (pose_t <= hi_s)
        if r.sum() >= 2 and p.sum() >= 2:
            out.append(Segment(rc_t[r], rc[r], pose_t[p], positions[p], yaws[p]))
    return out


def calibrate(paths: list[str | Path], drone: str | None = None) -> dict:
    """Fit the logs together; the result as plain data (fits, suggested settings, the scale they flew with)."""
    segments, flown_with, seconds, damage = [], [], 0.0, []
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise CalibrationError(f"{path}: no such file")
        data = flog.read_flight_log(path)
        if data.damage:
            damage.append(data.damage_note())
        segs = segments_of(data, drone)
        segments += segs
        seconds += sum(float(s.rc_times[-1] - s.rc_times[0]) for s in segs)
        flight = ((data.meta("flight", "config", {}) or {}).get("flight") or {})
        flown_with.append(flight.get("rc_speed_per_unit"))
    if not segments:
        raise CalibrationError("no airborne stretch with commands and poses in " + ", ".join(map(str, paths)))
    fits = fit_rc_response(segments)
    horizontal, warning = horizontal_scale(fits)
    suggested = {}
    if horizontal is not None:
        suggested["rc_speed_per_unit"] = round(horizontal, 5)
    if fits["vertical"].per_unit is not None and not fits["vertical"].reason:
        suggested["rc_vertical_per_unit"] = round(fits["vertical"].per_unit, 5)
    if fits["yaw"].per_unit is not None and not fits["yaw"].reason:
        suggested["rc_yaw_rate_per_unit_deg"] = round(math.degrees(fits["yaw"].per_unit), 4)
    known = [v for v in flown_with if v is not None]
    return {"logs": [str(p) for p in paths], "airborne_seconds": round(seconds, 2),
            "fits": {k: f.to_dict() for k, f in fits.items()}, "horizontal_per_unit": horizontal,
            "warning": warning, "suggested_flight_settings": suggested,
            "flown_with_rc_speed_per_unit": known[0] if known and all(v == known[0] for v in known) else None,
            "damage": damage}


def _fmt(f: dict, axis: str) -> str:
    if f["per_unit"] is None:
        return f"{axis:<9} -                                         commands sd {f['excitation']:5.1f}  {f['reason']}"
    per = math.degrees(f["per_unit"]) if axis == "yaw" else f["per_unit"]
    return (f"{axis:<9} {per:8.4f} {UNITS[axis]:<6} tau {f['tau']:.2f} s  delay {f['delay']:.2f} s  "
            f"R^2 {f['r2']:.2f}  commands sd {f['excitation']:5.1f}  {f['reason']}").rstrip()


def report_text(result: dict) -> str:
    lines = [f"rc response from {len(result['logs'])} log(s), {result['airborne_seconds']:.1f} s airborne",
             "axis      per rc unit"]
    lines += [_fmt(f, axis) for axis, f in result["fits"].items()]
    h, flown = result["horizontal_per_unit"], result["flown_with_rc_speed_per_unit"]
    if h is not None and flown:
        lines.append(f"horizontal: {h:.4f} m/s per unit, flown with {flown:.4f}: the drone moved "
                     f"{h / flown:.2f} x the speed the policy asked for")
    if result["warning"]:
        lines.append(f"warning: {result['warning']}")
    if result["suggested_flight_settings"]:
        lines.append("put in the --config file:")
        lines.append("[flight]")
        lines += [f"{k} = {v}" for k, v in result["suggested_flight_settings"].items()]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    try:
        result = calibrate(args.logs, args.drone)
    except (CalibrationError, flog.FlightLogError) as e:
        print(f"tello-npe calibrate: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2) if args.json else report_text(result))
    for note in result["damage"]:  # the fit used less than the logs hold: say so, and do not pass it as whole
        print(f"tello-npe calibrate: {note}", file=sys.stderr)
    return 0 if result["horizontal_per_unit"] is not None and not result["damage"] else 1

