"""Exploratory (not product code): `tello-npe eval --surprise 2` with always two surprise boxes, as a flight has.

    python docs/lab-notes/scripts/exact_surprise.py MODEL [EVAL_SEED] [supervised] [contact] [cap=M_PER_S]
        [boxes=2] [episodes=100] [seeds=flight] [latency=S] [colors=arena]

An evaluation episode with `--surprise 2` draws 0, 1 or 2 boxes (sim/envs.py); `fly --sim --surprise 2` always
has two, near its line from the start to the goal box (sim/surprise.py). Here each of 100 lab layouts (goal
`box`) gets exactly two (one where two do not fit; `boxes=` sets how many, 0 for the mapped lab), and the policy flies them as eval does: unsupervised, or
with "supervised" through the flight's supervisor and shield as `eval --supervised` does (a collision is then
the body within the arena's collision clearance, which the keep-out lets the drone reach: not contact).
"contact" ends an episode at contact only (the body touching a surface), as `tello-npe bench flight success`
judges a flight by the twin's crash; the layouts are drawn with the arena's own clearance all the same.
"cap=0.6" sets the supervisor's `max_horizontal_speed` (a flight.toml's `[supervisor]`; default 1.0).
`latency=0.16` delays the video as the rig does (sim.mock_tello.RIG_VIDEO_LATENCY_S). `seeds=flight` flies the layouts (and surprise boxes) of `tello-npe bench flight success --first-seed EVAL_SEED`'s
flights instead of eval's: layout seed EVAL_SEED + k for episode k.
Prints one JSON line: the summary with the collision report.
"""
import dataclasses
import json
import sys

import numpy as np

from sim.envs import TelloNPEEnv
from sim.randomize import NOMINAL
from sim.surprise import surprise_layout
from tello_npe.flight.supervisor import SupervisorConfig
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import eval_seeds, policy_actor, policy_env, summarise
from tello_npe.policy.runtime import Policy

positional = [a for a in sys.argv[1:] if "=" not in a and a not in ("supervised", "contact")]
options = dict(a.split("=", 1) for a in sys.argv[1:] if "=" in a)
model, seed = positional[0], int(positional[1]) if len(positional) > 1 else 0
supervised, contact = "supervised" in sys.argv[1:], "contact" in sys.argv[1:]
config = SupervisorConfig(**({"max_horizontal_speed": float(options["cap"])} if "cap" in options else {}))
episodes = int(options.get("episodes", 100))
boxes = int(options.get("boxes", 2))
latency = float(options.get("latency", 0.0))  # s of video latency (the rig's default: sim.mock_tello.RIG_VIDEO_LATENCY_S)
flight_seeds = options.get("seeds") == "flight"
# colors=arena: the arena file's own colours, as the flight rig's twin renders them; by default TelloNPEEnv's twin
# jitters every layout's colours (Twin(randomize_appearance=True)), the nominal world of eval and training
arena_colors = options.get("colors") == "arena"  # layouts 0..episodes-1: bench flight success's seeds' layouts
counts = []


class TwoSurprises(TelloNPEEnv):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.layout_arena = self.arena  # layouts and surprises are drawn with the arena's own clearance
        if contact:  # the episode ends where the twin's body touches (the flight's judgement)
            self.arena = dataclasses.replace(self.arena, collision_clearance=self.twin.motion.body_radius)

    def reset(self, *, seed=None, options=None):
        layout = self.layout_arena.sample_layout(np.random.default_rng(seed), "box")
        for k in range(boxes, 0, -1):
            try:
                layout = surprise_layout(self.layout_arena, layout, k, seed)[0]
                counts.append(k)
                break
            except ValueError:
                continue
        return super().reset(seed=seed, options={"layout": layout})


policy = Policy(model)
env = policy_env(policy, "lab", env_class=TwoSurprises, supervised=supervised, supervisor=config,
                 randomization=NOMINAL.fixed(latency_s=latency) if latency else None,
                 randomize_appearance=not arena_colors)
try:
    seeds = range(seed, seed + episodes) if flight_seeds else eval_seeds(seed, episodes)
    results = run_episodes(policy_actor(policy, env), env, seeds)
finally:
    env.close()
s = summarise(results)
print(json.dumps({"model": model, "seed": seed, "seeds": "flight" if flight_seeds else "eval", "supervised": supervised, "contact": contact,
                  "cap": config.max_horizontal_speed, "latency_s": latency, "colors": "arena" if arena_colors else "jittered", "boxes": {k: counts.count(k) for k in range(1, boxes + 1)},
                  **{k: s[k] for k in ("success_rate", "collision_rate", "timeout_rate", "hits", "hits_out_of_view",
                                        "hits_wall", "hits_surprise") if k in s},
                  # one letter an episode, in seed order: s success, c collision, o out of bounds, t timeout
                  "outcomes": "".join(r["outcome"][0] for r in results)}))
