"""Exploratory (not product code): `tello-npe eval --surprise 2` with always two surprise boxes, as a flight has.

    python docs/lab-notes/scripts/exact_surprise.py MODEL [EVAL_SEED] [supervised]

An evaluation episode with `--surprise 2` draws 0, 1 or 2 boxes (sim/envs.py); `fly --sim --surprise 2` always
has two, near its line from the start to the goal box (sim/surprise.py). Here each of 100 lab layouts (goal
`box`) gets exactly two (one where two do not fit), and the policy flies them as eval does: unsupervised, or
with "supervised" through the flight's supervisor and shield as `eval --supervised` does (a collision is then
the body within the arena's collision clearance, which the keep-out lets the drone reach: not contact).
Prints one JSON line: the summary with the collision report.
"""
import json
import sys

import numpy as np

from sim.envs import TelloNPEEnv
from sim.surprise import surprise_layout
from tello_npe.flight.shield import shielded_action
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import EVAL_MAX_STEPS, eval_seeds, summarise
from tello_npe.policy.runtime import Policy

model, seed = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 0
supervised = sys.argv[3:] == ["supervised"]
counts = []


class TwoSurprises(TelloNPEEnv):
    def reset(self, *, seed=None, options=None):
        layout = self.arena.sample_layout(np.random.default_rng(seed), "box")
        for k in (2, 1):
            try:
                layout = surprise_layout(self.arena, layout, k, seed)[0]
                counts.append(k)
                break
            except ValueError:
                continue
        return super().reset(seed=seed, options={"layout": layout})


policy = Policy(model)
env = TwoSurprises(arena="lab", image_size=policy.image_size, frame_stack=policy.frame_stack,
                   max_steps=EVAL_MAX_STEPS, step_seconds=policy.step_seconds, frame_spacing=policy.frame_spacing,
                   max_speed=policy.max_speed, canonical=policy.canonical_camera,
                   reproject=policy.canonical_camera is not None, supervised=supervised)


def act(image, goal):
    a = policy.act(image, goal)
    if not supervised:
        return a.forward, a.lateral
    return shielded_action((a.forward, a.lateral), a.q_forward, a.q_lateral, env.supervisor_speeds)[0]


try:
    results = run_episodes(act, env, eval_seeds(seed, 100))
finally:
    env.close()
s = summarise(results)
print(json.dumps({"model": model, "seed": seed, "supervised": supervised, "boxes": {k: counts.count(k) for k in (1, 2)},
                  **{k: s[k] for k in ("success_rate", "collision_rate", "timeout_rate", "hits", "hits_out_of_view",
                                        "hits_wall", "hits_surprise") if k in s}}))
