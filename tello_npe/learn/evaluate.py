"""`tello-npe eval`: an exported policy (or the APF teacher) on seeded layouts no training saw.

The policy runs through `tello_npe.policy.runtime` -- the same code and the
same ONNX file the flight uses -- inside the Gymnasium twin environment.
Episode i of `--seed S` uses layout seed 10,000,000 + S * 10,000 + i;
training uses S * 100,000 + episode (S < 100) and validation 5,000,000 + i,
so evaluation layouts are never trained on.

Metrics per run: success, collision (including leaving the area) and
timeout rates; mean steps; mean path length and energy of the successful
episodes (energy as the environment defines it, see sim/envs.py); minimum
clearance (mean over episodes of each episode's minimum, and the overall
minimum).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import shlex
import sys
from pathlib import Path

import numpy as np

from tello_npe.apf import ESCAPE_SIDES
from tello_npe.flight.shield import shielded_action
from tello_npe.route import TEACHERS, check_teacher
from tello_npe.learn.episodes import eval_seeds, run_episodes

EVAL_MAX_STEPS = 400  # the paper evaluates with a 400-step limit (200 in training)


def summarise(results: list[dict]) -> dict:
    n = len(results)
    outcomes = [r["outcome"] for r in results]
    ok = [r for r in results if r["outcome"] == "success"]
    hits = [r["hit"] for r in results if "hit" in r]
    mean = lambda xs: float(np.mean(xs)) if len(xs) else float("nan")  # noqa: E731
    return {
        "episodes": n,
        "success_rate": outcomes.count("success") / n,
        "collision_rate": (outcomes.count("collision") + outcomes.count("out_of_bounds")) / n,
        "out_of_bounds_rate": outcomes.count("out_of_bounds") / n,
        "timeout_rate": outcomes.count("timeout") / n,
        "mean_steps": mean([r["steps"] for r in results]),
        "mean_steps_success": mean([r["steps"] for r in ok]),
        "mean_path_length_success": mean([r["path_length"] for r in ok]),
        "mean_energy_success": mean([r["energy"] for r in ok]),
        "mean_min_clearance": mean([r["min_clearance"] for r in results]),
        "min_clearance": float(min(r["min_clearance"] for r in results)) if results else float("nan"),
        # of all steps, those whose command the flight's supervisor changed (0 unless --supervised)
        "kept_out_fraction": sum(r.get("kept_out_steps", 0) for r in results)
        / max(1, sum(r["steps"] for r in results)),
        # the collisions (walls included), those outside the camera's view as the drone hit (sim/envs.py,
        # hit_report), and what was hit
        "hits": len(hits),
        "hits_out_of_view": sum(not h["in_view"] for h in hits),
        "hits_wall": sum(h["what"] == "wall" for h in hits),
        "hits_surprise": sum(h["what"] == "surprise" for h in hits),
    }


def policy_env(policy, arena: str, max_steps: int = EVAL_MAX_STEPS, env_class=None, **kwargs):
    """The twin's environment (sim.envs.TelloNPEEnv, or `env_class`) as `policy`'s card sees and flies it: its
    image size, frame stack and spacing, step, speed, canonical camera and goal input; `kwargs` set the rest (world,
    surprises, supervision)."""
    from sim.envs import TelloNPEEnv

    return (env_class or TelloNPEEnv)(
        arena=arena, image_size=policy.image_size, frame_stack=policy.frame_stack, max_steps=max_steps,
        step_seconds=policy.step_seconds, frame_spacing=policy.frame_spacing, max_speed=policy.max_speed,
        canonical=policy.canonical_camera, reproject=policy.canonical_camera is not None,
        goal_input=policy.goal_input, **kwargs)


def policy_actor(policy, env):
    """`act(image, goal) -> (forward, lateral)` for run_episodes: the policy's decision, through the flight's
    shield (tello_npe.flight.shield) when `env` is supervised, as `fly` chooses."""
    def act(image, goal):
        a = policy.act(image, goal)
        if not env.supervised:
            return (a.forward, a.lateral)
        return shielded_action((a.forward, a.lateral), a.q_forward, a.q_lateral, env.supervisor_speeds)[0]
    return act


def evaluate(model: str | None, arena: str, episodes: int, seed: int, method: str = "policy",
             max_steps: int = EVAL_MAX_STEPS, image_size: int = 64, frame_stack: int = 1, frame_spacing: int = 1,
             teacher_view_deg: float | None = None, teacher_memory: bool = False,
             teacher_escape: str = "goal", forward_quantile: float | None = None,
             max_speed: float = 1.0, world=None, camera=None, teacher: str = "apf",
             surprise: int = 0, supervised: bool = False, fenced: bool = False) -> tuple[dict, list[dict]]:
    """Run the episodes; returns (summary, per-episode results).

    With method "apf" the teacher flies (`teacher`: apf, the plain field, or routed, tello_npe.route);
    `teacher_view_deg` limits it to obstacles within that angle of the heading, and `teacher_memory` to those in view at the times of a `frame_stack` x `frame_spacing` stack;
    `max_speed` (m/s of the outer levels) is the teacher's only: a policy flies its card's. `world` (a
    sim.randomize.Randomization) draws each episode's camera, picture, colours and drone, seeded by its layout
    seed, so the teacher and every policy meet the same worlds; `camera` (tello_npe.camera.CameraParams) is the
    camera of a nominal world. `surprise` adds 0 to that many boxes to each layout, mostly on the line to the goal
    (sim/surprise.py, drawn from the layout seed as training draws them). `supervised`: every command goes through
    the flight's supervisor (the keep-out of the arena's obstacles, not the surprises; sim/envs.py), and a policy's
    actions through the flight's shield (tello_npe.flight.shield), as in `fly`. `fenced`: the same supervisor
    handed no obstacles (its speed caps, the geofence and the held-command fence clamp only), as `fly` flies a
    room whose boxes nobody mapped: every obstacle stays the policy's to see.
    """
    from sim.envs import TelloNPEEnv

    if supervised and fenced:
        raise ValueError("evaluate: supervised and fenced are two modes of the flight's supervisor; pick one")
    supervision = {"supervised": supervised or fenced, "map_obstacles": not fenced}

    if method == "apf":
        env = TelloNPEEnv(arena=arena, image_size=image_size, frame_stack=frame_stack, max_steps=max_steps,
                          frame_spacing=frame_spacing, teacher_view_deg=teacher_view_deg,
                          teacher_memory=teacher_memory, teacher_escape=teacher_escape, teacher=teacher,
                          max_speed=max_speed, randomization=world, camera=camera, surprise=surprise,
                          **supervision)
        act = None
    else:
        from tello_npe.policy.runtime import Policy

        policy = Policy(model)
        if forward_quantile is not None:  # try a cautious reading before it goes into the card (export)
            from tello_npe.policy.runtime import DecisionRule

            settings = policy.card.get("training", {}).get("settings", {})
            policy = policy.with_decision(DecisionRule.cautious_for(settings, forward_quantile))
        if policy.goal_stack > 1:
            raise ValueError(f"{model}: its card stacks {policy.goal_stack} goal vectors (goal_features.stack); the "
                             "twin's environment gives the newest only (goal stacking was deleted from training)")
        env = policy_env(policy, arena, max_steps, randomization=world, camera=camera, surprise=surprise,
                         **supervision)
        act = policy_actor(policy, env)

    try:
        results = run_episodes(act, env, eval_seeds(seed, episodes), use_teacher=(method == "apf"))
    finally:
        env.close()
    return summarise(results), results


def format_table(rows: list[tuple[str, dict]]) -> str:
    cols = [("success", "success_rate", "{:.0%}"), ("collision", "collision_rate", "{:.0%}"),
            ("timeout", "timeout_rate", "{:.0%}"), ("steps", "mean_steps", "{:.1f}"),
            ("path m", "mean_path_length_success", "{:.2f}"), ("energy", "mean_energy_success", "{:.2f}"),
            ("clear mean", "mean_min_clearance", "{:.2f}"), ("clear min", "min_clearance", "{:.2f}")]
    head = ["", "episodes"] + [c[0] for c in cols]
    lines = [head]
    for name, s in rows:
        lines.append([name, str(s["episodes"])] + [
            ("-" if isinstance(s[k], float) and math.isnan(s[k]) else fmt.format(s[k])) for _, k, fmt in cols])
    widths = [max(len(r[i]) for r in lines) for i in range(len(head))]
    out = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", help="exported policy (models/NAME.onnx, card beside it); not needed with --method apf")
    parser.add_argument("--arena", default="simple", help="arena name or TOML file; several separated by commas")
    parser.add_argument("--episodes", type=int, default=100, help="episodes (layouts) per arena")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed (layouts disjoint from training's)")
    parser.add_argument("--method", choices=["policy", "apf"], default="policy",
                        help="policy: the ONNX model; apf: the non-expert teacher alone, through the same code")
    parser.add_argument("--forward-quantile", type=float, default=None,
                        help="read the policy's forward level cautiously at this quantile instead of its card's rule "
                             "(tello_npe.policy.runtime.cautious_forward; export --forward-quantile writes it)")
    parser.add_argument("--max-steps", type=int, default=EVAL_MAX_STEPS, help="episode time limit in steps")
    apf = parser.add_argument_group("the teacher alone (--method apf)")
    apf.add_argument("--teacher", choices=list(TEACHERS), default="apf",
                     help="apf: the paper's non-expert field, pulled straight at the goal; routed: the same field "
                          "pulled at a carrot on the shortest path (tello_npe.route), the shipped policy's teacher")
    apf.add_argument("--teacher-view-deg", type=float, default=None,
                     help="repel only from obstacles within this angle of the heading (the camera: about 35)")
    apf.add_argument("--teacher-memory", action="store_true",
                     help="with --teacher-view-deg: also from those in view at the times of the frame stack below")
    apf.add_argument("--max-speed", type=float, default=1.0,
                     help="m/s of its outer action levels (a policy flies its card's max_speed)")
    apf.add_argument("--frame-stack", type=int, default=1, help="frames of that stack")
    apf.add_argument("--frame-spacing", type=int, default=1, help="steps between its frames")
    apf.add_argument("--teacher-escape", choices=list(ESCAPE_SIDES), default="goal",
                     help="which way it slides round an obstacle (tello_npe.apf.escape_sign; goal: the first teacher)")
    parser.add_argument("--world", choices=["nominal", "training", "stress"], default="nominal",
                        help="the world each episode is drawn in (sim/randomize.py): nominal (the twin's camera, the "
                             "arena's colours jittered per layout), training (the shipped policy's training ranges), stress (everything "
                             "at once, beyond training where the real world may be)")
    parser.add_argument("--camera", help="camera.toml the twin renders with (tello-npe camera calibrate)")
    parser.add_argument("--surprise", type=int, default=0, metavar="N",
                        help="add 0 to N boxes to each layout, mostly on the line to the goal (sim/surprise.py; the "
                             "policy has no map in the twin, so these are boxes in the way)")
    parser.add_argument("--supervised", action="store_true",
                        help="fly every command through the flight's supervisor, as `fly` does: the keep-out of the "
                             "arena's obstacles (not the surprise boxes), the geofence, the held-command check")
    parser.add_argument("--fenced", action="store_true",
                        help="fly every command through the flight's supervisor with no obstacles mapped: its speed "
                             "caps, the geofence and the held-command fence clamp only, as `fly` flies a room nobody "
                             "mapped; with --suite, the policy's cells (the teacher flies free)")
    parser.add_argument("--suite", choices=["robustness"], default=None,
                        help="robustness: the policy and its teacher on the home arenas, the held-out room families, "
                             "each perturbation alone and everything at once (tello_npe/learn/suite.py); --arena, "
                             "--supervised, --world and --method are then ignored (--fenced is not)")
    parser.add_argument("--jobs", type=int, default=2, help="--suite: processes running cells side by side")
    parser.add_argument("--plot", help="--suite: write a PNG heat map of the table here")
    parser.add_argument("--teacher-from", metavar="SUITE.json",
                        help="--suite: take the teacher's figures from another model's suite --json on the same "
                             "layouts and worlds (the teacher never sees the policy)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--update-card", action="store_true",
                        help="record the results in the model card (models/NAME.json) under evaluation.ARENA")


def _json_safe(value):
    """NaN and infinities as null: strict JSON readers reject them."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def run_suite_command(args: argparse.Namespace, camera) -> int:
    from tello_npe.learn import suite
    from tello_npe.policy.runtime import Policy

    settings = Policy(args.model).card.get("training", {}).get("settings", {})
    escape = settings.get("teacher_escape", "goal")  # the teacher the policy learnt from
    teacher = settings.get("teacher", "apf")  # cards from before the routed teacher learnt from the plain APF
    cells = suite.robustness_cells()
    progress = (lambda line: print(line, file=sys.stderr, flush=True))  # noqa: E731
    lent = None
    if args.teacher_from:
        data = json.loads(Path(args.teacher_from).read_text())
        lent = data.get("cells", []) if isinstance(data, dict) else []
    rows = suite.run_suite(args.model, cells, args.episodes, args.seed, args.jobs, escape, camera, progress, lent,
                           teacher, policy_fenced=args.fenced)
    if args.plot:
        suite.heat_map(rows, Path(args.plot), f"{args.model}: {args.episodes} layouts a cell, seed {args.seed}")
    if args.json:
        print(json.dumps(_json_safe({"model": args.model, "episodes": args.episodes, "seed": args.seed,
                                     "teacher": teacher, "teacher_escape": escape, "policy_fenced": args.fenced,
                                     "cells": rows}), indent=2))
    else:
        print(f"{args.model}{' through the flight geofence' if args.fenced else ''} and its teacher ({teacher} APF, "
              f"escape {escape}): {args.episodes} layouts a cell, seed {args.seed}")
        print(suite.format_suite(rows))
    return 0


def run(args: argparse.Namespace) -> int:
    """A user's mistake (a file that is no model, an edited card, a missing arena or camera) is one line."""
    from tello_npe.arena import ArenaError
    from tello_npe.camera import CameraError
    from tello_npe.policy.runtime import ModelCardError, resolve_model

    if args.model:
        args.model = str(resolve_model(args.model))
    try:
        return _run(args)
    except (ModelCardError, ArenaError, CameraError, FileNotFoundError) as e:
        print(f"tello-npe eval: error: {e}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if (args.method == "policy" or args.suite) and not args.model:
        print("tello-npe eval: error: --model is required (or --method apf)", file=sys.stderr)
        return 2
    if args.supervised and args.fenced:
        print("tello-npe eval: error: --supervised and --fenced are two modes of the flight's supervisor (with and "
              "without the arena's obstacles); pick one", file=sys.stderr)
        return 2
    if not 0 <= args.surprise <= 5:
        print(f"tello-npe eval: error: --surprise {args.surprise}: 0 to 5 boxes", file=sys.stderr)
        return 2
    try:  # the environment would refuse it too, after the model and the arena have loaded
        check_teacher(args.teacher, args.teacher_view_deg, args.teacher_memory)
    except ValueError as e:
        print(f"tello-npe eval: error: {e} (--teacher, --teacher-view-deg, --teacher-memory)", file=sys.stderr)
        return 2
    camera = None
    if args.camera:
        from tello_npe.camera import load_camera

        camera = load_camera(args.camera)  # a CameraError is reported by run()
    if args.suite:
        return run_suite_command(args, camera)
    from sim.randomize import PRESETS as WORLDS

    world = WORLDS[args.world]
    if args.update_card and args.method == "policy" and args.forward_quantile is not None:
        print("error: --update-card records the card's own decision rule; drop --forward-quantile "
              "(export --forward-quantile writes it)", file=sys.stderr)
        return 2
    arenas = [a.strip() for a in args.arena.split(",") if a.strip()]
    rows = []
    for arena in arenas:
        summary, _ = evaluate(args.model, arena, args.episodes, args.seed, args.method, args.max_steps,
                              frame_stack=args.frame_stack, frame_spacing=args.frame_spacing,
                              teacher_view_deg=args.teacher_view_deg, teacher_memory=args.teacher_memory,
                              teacher_escape=args.teacher_escape, forward_quantile=args.forward_quantile,
                              max_speed=args.max_speed, world=world, camera=camera, teacher=args.teacher,
                              surprise=args.surprise, supervised=args.supervised, fenced=args.fenced)
        summary.update({"arena": arena, "seed": args.seed, "max_steps": args.max_steps, "method": args.method,
                        "world": args.world, "surprise": args.surprise, "supervised": args.supervised,
                        "fenced": args.fenced})
        rows.append((Path(arena).stem if arena.endswith(".toml") else arena, summary))
    if args.update_card and args.method == "policy":
        from tello_npe.policy.runtime import card_path_for, load_card

        card_path = card_path_for(args.model)
        card = load_card(card_path)
        cmd = "tello-npe eval " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""
        for name, summary in rows:
            card.setdefault("evaluation", {})[name] = dict(
                summary, command=cmd, date=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
        card_path.write_text(json.dumps(card, indent=2) + "\n")
    if args.json:
        print(json.dumps(_json_safe({name: s for name, s in rows}), indent=2))
    else:
        title = ("routed APF teacher" if args.teacher == "routed" else "APF teacher") if args.method == "apf" \
            else args.model
        if args.method == "apf" and args.teacher_view_deg:
            title += f" (view ±{args.teacher_view_deg:g} deg" + (
                f", memory {args.frame_stack} frames {args.frame_spacing} steps apart)" if args.teacher_memory else ")")
        extra = f", up to {args.surprise} boxes in the way" if args.surprise else ""
        extra += ", through the flight's supervisor" if args.supervised else ""
        extra += ", through the flight's geofence (no obstacles mapped)" if args.fenced else ""
        print(f"{title}: {args.episodes} episodes per arena, seed {args.seed}, limit {args.max_steps} steps{extra}")
        print(format_table(rows))
        for name, s in rows:
            if s["hits"]:
                print(f"{name}: {s['hits_out_of_view']} of {s['hits']} collisions hit what lay outside the camera's "
                      f"view at that moment ({s['hits_wall']} walls, {s['hits_surprise']} surprise boxes, "
                      f"{s['hits'] - s['hits_wall'] - s['hits_surprise']} the arena's obstacles, in or out of view)")
    return 0
