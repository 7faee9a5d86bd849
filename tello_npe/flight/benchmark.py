"""Flight benchmarks, measured on real `tello-npe fly --sim` flights (each its own process):

    tello-npe bench flight latency --model models/NAME.onnx [--flights 3]
    tello-npe bench flight success --model models/NAME.onnx --seeds 20 [--arena lab --goal box]
        [--surprise N] [--video-latency S]
    (--reference instead of --model: the hand-written goal seeker of tello_npe.flight.reference_policy)

latency: decision latency from a camera frame's arrival (djitellopy's decoder
hands over the RGB frame) to the rc datagram leaving `sendto`, over every
decision of the flights, p50/p99/max; with the parts before inference
(preprocessing, stacking) and the inference itself; and the decision rate
while flying against the video rate.

success: seeded flights (layout and start drawn from the seed), each judged
by the twin's ground truth (landed, no crash, horizontal distance to the goal
within its radius) and the supervisor's outcome; geofence breaches counted
both from the logs (supervisor breach events) and from the twin (closest
approach to a wall below the fence's breach tolerance). `--surprise N` puts
N boxes the supervisor does not know in each flight's twin (`fly --sim
--surprise`); collisions are the twin's, and those with a surprise box are
counted apart. `--video-latency` sets the mock Tello's video delay.

Each flight runs in its own network namespace when the kernel allows it
(`unshare -rn`), so benchmarks do not fight other djitellopy users of the
host for UDP 8889/8890/11111.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _netns() -> bool:
    if not shutil.which("unshare") or not shutil.which("ip"):
        return False
    return subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up"], capture_output=True).returncode == 0


def fly_sim(args: list[str], timeout: float = 180.0, netns: bool | None = None) -> tuple[int, str, str, dict | None]:
    """Run one `tello-npe fly --sim` flight; (exit status, stdout, stderr, the twin's ground truth)."""
    cmd = [sys.executable, "-m", "tello_npe.cli", "fly", "--sim", "--quiet", *args]
    if _netns() if netns is None else netns:
        cmd = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *cmd]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    twin = None
    for line in p.stderr.splitlines():
        if line.startswith("twin: "):
            twin = json.loads(line[len("twin: "):])
    return p.returncode, p.stdout, p.stderr, twin


def _pct(values, q):
    from tello_npe.flight.summary import percentile

    return None if not values else round(percentile(values, q), 3)


def latency(model: str, flights: int, arena: str, goal: str, out_dir: Path, config: str | None = None) -> dict:
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    lat, pre, inf, rates, video = [], [], [], [], []
    for k in range(flights):
        path = out_dir / f"latency-{k}.mcap"
        code, out, err, twin = fly_sim(["--arena", arena, f"--goal={goal}", "--model", model, "--seed", str(k),
                                        "--log", str(path), "--force"] + (["--config", config] if config else []))
        data = read_flight_log(path)
        lat += [m.data["latency_ms"] for m in data.topic(flog.RC) if isinstance(m.data.get("latency_ms"), float)]
        pol = [m for m in data.topic(flog.POLICY)]
        pre += [m.data["since_frame_ms"] for m in pol if m.data.get("since_frame_ms") is not None]
        inf += [m.data["inference_ms"] for m in pol]
        if len(pol) > 1:
            rates.append((len(pol) - 1) / ((pol[-1].log_time - pol[0].log_time) / 1e9))
        cams = data.topic(flog.CAMERA)
        if len(cams) > 1:
            video.append((len(cams) - 1) / ((cams[-1].log_time - cams[0].log_time) / 1e9))
        print(f"  flight {k}: {out.strip().splitlines()[-1] if out.strip() else err[-300:]}", file=sys.stderr)
    return {"decisions": len(lat), "flights": flights,
            "latency_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "max": _pct(lat, 100)},
            "frame_to_inference_ms": {"p50": _pct(pre, 50), "p99": _pct(pre, 99)},
            "inference_ms": {"p50": _pct(inf, 50), "p99": _pct(inf, 99)},
            "decision_rate_hz": round(sum(rates) / len(rates), 2) if rates else None,
            "video_rate_hz": round(sum(video) / len(video), 2) if video else None}


def success(model: str, seeds: int, arena: str, goal: str, out_dir: Path, first_seed: int = 0,
            config: str | None = None, surprise: int = 0, extra: list[str] | None = None) -> dict:
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log
    from tello_npe.flight.supervisor import SupervisorConfig

    tolerance = SupervisorConfig().breach_tolerance
    rows = []
    for seed in range(first_seed, first_seed + seeds):
        path = out_dir / f"success-{seed}.mcap"
        t0 = time.monotonic()
        code, out, err, twin = fly_sim(["--arena", arena, f"--goal={goal}", "--model", model, "--seed", str(seed),
                                        "--log", str(path)] + (["--config", config] if config else [])
                                       + (["--surprise", str(surprise)] if surprise else []) + list(extra or []))
        data = read_flight_log(path)
        margin = data.meta("flight", "config")["supervisor"]["geofence_margin"]
        events = [e for m in data.topic(flog.SUPERVISOR) for e in m.data.get("events", [])]
        breaches_log = sum(1 for e in events if "breach" in e)
        keep_outs = sum(1 for e in events if e == "obstacle keep-out clamp")  # times the keep-out began
        wall = None if twin is None else twin.get("min_wall_distance")
        breach_twin = wall is not None and wall < margin - tolerance
        summary = data.summary or {}
        ok = (code == 0 and twin is not None and twin["phase"] == "landed" and not twin["crashed"]
              and summary.get("outcome") == "success")
        hit = None if twin is None else twin.get("collided_with")
        rows.append({"seed": seed, "success": ok, "exit": code, "outcome": summary.get("outcome"),
                     "crashed": None if twin is None else twin["crashed"],
                     "crash_reason": None if twin is None else twin.get("crash_reason"),
                     "surprise_collision": bool(hit and hit.get("surprise")),
                     "hit_bearing_deg": hit.get("bearing_deg") if hit else None,
                     "hit_in_view": hit.get("in_view") if hit else None,
                     "goal_distance": None if twin is None else twin.get("goal_distance"),
                     "duration_s": summary.get("duration_s"), "distance_m": summary.get("distance_m"),
                     "min_clearance_m": summary.get("min_clearance_m"), "breach_events": breaches_log,
                     "keep_out_events": keep_outs, "twin_breach": breach_twin, "wall_s": round(time.monotonic() - t0, 1), "log": str(path)})
        r = rows[-1]
        seen = "" if hit is None else (f", hit at {r['hit_bearing_deg']} deg from the nose, "
                                       f"{'in' if r['hit_in_view'] else 'out of'} the camera's view")
        print(f"  seed {seed}: {'ok ' if ok else 'FAIL'} {r['outcome']} (crash: {r['crash_reason']}{seen}), "
              f"{r['duration_s'] or 0:.1f} s, min clearance {r['min_clearance_m']}, keep-out clamps {keep_outs}",
              file=sys.stderr)
    n = len(rows)
    ok = sum(r["success"] for r in rows)
    return {"flights": n, "successes": ok, "success_rate": round(ok / n, 4) if n else None,
            "collisions": sum(1 for r in rows if r["crashed"]),
            "surprise_collisions": sum(1 for r in rows if r["surprise_collision"]), "surprise": surprise,
            # of the obstacle hits, those outside the camera's view as the drone hit (the twin's account)
            "hits_out_of_view": sum(1 for r in rows if r["hit_in_view"] is False),
            "min_clearance_m": min((r["min_clearance_m"] for r in rows if r["min_clearance_m"] is not None),
                                   default=None),
            # a drone that hit an obstacle falls through the fence's floor: that is the collision, not a breach
            "geofence_breaches": sum(r["breach_events"] + r["twin_breach"] for r in rows if not r["crashed"]),
            "keep_out_events": sum(r["keep_out_events"] for r in rows),
            "rows": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tello-npe bench flight", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[7:24]))
    parser.add_argument("what", choices=("latency", "success"),
                        help="latency: decision latency over whole flights; success: seeded flights judged by the twin")
    parser.add_argument("--model", help="the policy to fly (.onnx with its card)")
    parser.add_argument("--reference", action="store_true",
                        help="fly the hand-written goal seeker instead of --model (a check of the rig, not a policy)")
    parser.add_argument("--arena", default="lab", help="arena name or .toml (default lab)")
    parser.add_argument("--goal", default="box", help="the goal body or X,Y (default box)")
    parser.add_argument("--flights", type=int, default=3, help="latency: how many flights (default 3)")
    parser.add_argument("--seeds", type=int, default=20, help="success: how many seeded flights (default 20)")
    parser.add_argument("--first-seed", type=int, default=0, help="success: the first seed (default 0)")
    parser.add_argument("--config", default=None, help="a flight.toml passed to every flight (`fly --config`)")
    parser.add_argument("--surprise", type=int, default=0, metavar="N",
                        help="success: N boxes per flight that the supervisor does not know (`fly --sim --surprise`)")
    parser.add_argument("--video-latency", type=float, default=None, metavar="S",
                        help="success: the mock Tello's video latency (`fly --sim --video-latency`; default the rig's)")
    parser.add_argument("--out", default=None, help="directory for the flight logs (default: a temporary one)")
    parser.add_argument("--json", default=None, help="also write the result here")
    args = parser.parse_args(argv)
    out_dir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="tello-npe-bench-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    model = args.model
    if args.reference:
        from tello_npe.flight.reference_policy import build

        model = str(build(out_dir / "reference-goal-seeker.onnx"))
    if not model:
        parser.error("--model or --reference")
    from tello_npe.policy.runtime import ModelCardError, Policy, resolve_model

    model = str(resolve_model(model))
    try:
        Policy(model)  # a model fly would refuse is refused here, before any flight
    except ModelCardError as e:
        print(f"tello-npe bench flight: {e}", file=sys.stderr)
        return 2
    if args.what == "latency":
        result = latency(model, args.flights, args.arena, args.goal, out_dir, args.config)
    else:
        if args.surprise < 0:
            parser.error("--surprise must be >= 0")
        extra = [] if args.video_latency is None else ["--video-latency", repr(args.video_latency)]
        result = success(model, args.seeds, args.arena, args.goal, out_dir, args.first_seed, args.config,
                         surprise=args.surprise, extra=extra)
    result.update({"model": model, "arena": args.arena, "goal": args.goal, "logs": str(out_dir)})
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    if args.what == "latency" and not result["decisions"]:
        print("tello-npe bench flight: no decision was logged: the flights did not fly (see their logs above)",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
