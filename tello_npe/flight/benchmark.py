"""Flight benchmarks, measured on real `tello-npe fly --sim` flights (each its own process), and their stand-in:

    tello-npe bench flight latency --model models/NAME.onnx [--flights 3]
    tello-npe bench flight success --model models/NAME.onnx --seeds 20 [--arena lab --goal box]
        [--surprise N] [--video-latency S] [--camera FILE]
    tello-npe bench flight twin --model models/NAME.onnx --seeds 200 [the same options]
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
counted apart. `--video-latency` sets the mock Tello's video delay. `--camera FILE` (latency and success)
flies every flight as `fly --sim --camera FILE`: the twin renders with that camera and the flight re-projects
its frames with it, as a flight with the drone's measured camera.toml does.

twin: success's seeds flown as episodes of the twin's environment with the
flight's layouts, colours, video delay, supervisor, shield and judgement
(no mock, no threads: about a tenth of a second a flight), to rank policies
and settings on hundreds of layouts before they are flown.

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


def latency(model: str, flights: int, arena: str, goal: str, out_dir: Path, config: str | None = None,
            extra: list[str] | None = None) -> dict:
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    lat, pre, inf, rates, video = [], [], [], [], []
    for k in range(flights):
        path = out_dir / f"latency-{k}.mcap"
        code, out, err, twin = fly_sim(["--arena", arena, f"--goal={goal}", "--model", model, "--seed", str(k),
                                        "--log", str(path), "--force"] + (["--config", config] if config else [])
                                       + list(extra or []))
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


def twin(model: str, seeds: int, arena: str, goal: str, first_seed: int = 0, config: str | None = None,
         surprise: int = 0, video_latency: float | None = None, camera: str | None = None) -> dict:
    """The stand-in for `success`: the same seeds' flights flown as episodes of the twin's environment, in
    seconds instead of minutes, by the parts of the flight that decide where the drone goes.

    Each seed gets its flight's layout and surprise boxes (sim.surprise.flight_layout, what the rig draws), the
    arena file's exact colours (the rig's twin does not jitter them), the flight's video delay (the rig's plus
    the mock's path, or `video_latency` plus the path), the flight.toml's supervisor and altitude, the flight's
    shield choosing among the policy's actions, and the flight's judgement: a collision is contact, a timeout is
    the supervisor's flight time limit. What it leaves out: the takeoff and the climb, the real-time threads, the
    video codec and the mock's link (docs/flight.md says how far its figures follow the flights')."""
    import math

    from sim.mock_tello import MOCK_PATH_LATENCY_S, RIG_VIDEO_LATENCY_S
    from sim.randomize import NOMINAL
    from sim.surprise import flight_layout
    from tello_npe.arena import load_arena
    from tello_npe.camera import load_camera
    from tello_npe.flight.fly import load_config
    from tello_npe.learn.episodes import run_episodes
    from tello_npe.learn.evaluate import policy_actor, policy_env, summarise
    from tello_npe.policy.runtime import Policy

    the_arena = load_arena(arena)
    if goal not in the_arena.goals:  # a flight to coordinates draws its surprises towards them: not modelled here
        raise ValueError(f"goal {goal!r} is not one of arena {the_arena.name!r}'s goals "
                         f"({', '.join(the_arena.goals)})")
    supervisor, flight = load_config(config, the_arena)
    layouts, refused = {}, []
    for seed in range(first_seed, first_seed + seeds):
        try:
            layouts[seed] = flight_layout(the_arena, seed, goal, surprise)[0]
        except ValueError:  # the flight would not start either (the rig refuses it)
            refused.append(seed)
    latency = (RIG_VIDEO_LATENCY_S if video_latency is None else video_latency) + MOCK_PATH_LATENCY_S
    policy = Policy(model)
    env = policy_env(policy, the_arena, max_steps=int(math.ceil(supervisor.max_flight_time / policy.step_seconds)),
                     altitude=flight.altitude, supervised=True, supervisor=supervisor,
                     collision="contact", camera=load_camera(camera) if camera else None,
                     randomization=NOMINAL.fixed(palette="arena", latency_s=latency))
    try:
        results = run_episodes(policy_actor(policy, env), env, sorted(layouts), layouts=layouts)
    finally:
        env.close()
    s = summarise(results) if results else {}
    return {"flights": len(results), "successes": sum(r["outcome"] == "success" for r in results),
            "success_rate": round(s["success_rate"], 4) if results else None,
            "collisions": sum(r["outcome"] in ("collision", "out_of_bounds") for r in results),
            "surprise_collisions": s.get("hits_surprise", 0), "hits_out_of_view": s.get("hits_out_of_view", 0),
            "timeouts": sum(r["outcome"] == "timeout" for r in results), "surprise": surprise,
            "video_latency_s": round(latency, 3), "refused_seeds": refused,
            "min_clearance_m": round(s["min_clearance"], 3) if results else None,
            # one letter a flight, in seed order: s success, c collision, o out of bounds, t timeout
            "outcomes": "".join(r["outcome"][0] for r in results),
            "rows": [{"seed": r["seed"], "outcome": r["outcome"], "steps": r["steps"],
                      **({"hit": r["hit"]} if "hit" in r else {})} for r in results]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tello-npe bench flight", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[8:27]))
    parser.add_argument("what", choices=("latency", "success", "twin"),
                        help="latency: decision latency over whole flights; success: seeded flights judged by the "
                             "twin; twin: success's flights as episodes of the twin's environment (seconds each)")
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
    parser.add_argument("--camera", default=None, metavar="FILE",
                        help="the camera.toml the twin renders with and the flight re-projects with "
                             "(`fly --sim --camera`)")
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
    if args.surprise < 0:
        parser.error("--surprise must be >= 0")
    camera = []
    if args.camera:
        from tello_npe.camera import CameraError, load_camera

        try:
            load_camera(args.camera)  # a bad file is refused here, in one line, before any flight
        except (CameraError, OSError) as e:
            print(f"tello-npe bench flight: {e}", file=sys.stderr)
            return 2
        camera = ["--camera", str(Path(args.camera).resolve())]  # the flights run in the project's root
    if args.what == "latency":
        result = latency(model, args.flights, args.arena, args.goal, out_dir, args.config, extra=camera)
    elif args.what == "twin":
        try:
            result = twin(model, args.seeds, args.arena, args.goal, args.first_seed, args.config, args.surprise,
                          args.video_latency, args.camera)
        except (ValueError, OSError) as e:  # the arena's, the camera's and the config's errors are ValueErrors
            print(f"tello-npe bench flight twin: {e}", file=sys.stderr)
            return 2
        rate = "-" if result["success_rate"] is None else f"{100 * result['success_rate']:.1f}%"
        print(f"twin stand-in: {result['successes']}/{result['flights']} reach the goal ({rate}); collisions "
              f"{result['collisions']} (surprise boxes {result['surprise_collisions']}, outside the camera's view "
              f"{result['hits_out_of_view']}), timeouts {result['timeouts']}, refused layouts "
              f"{len(result['refused_seeds'])}", file=sys.stderr)
    else:
        extra = ([] if args.video_latency is None else ["--video-latency", repr(args.video_latency)]) + camera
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
