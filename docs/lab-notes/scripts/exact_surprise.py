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
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import eval_seeds, policy_actor, policy_env, summarise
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
env = policy_env(policy, "lab", env_class=TwoSurprises, supervised=supervised)
try:
    results = run_episodes(policy_actor(policy, env), env, eval_seeds(seed, 100))
finally:
    env.close()
s = summarise(results)
print(json.dumps({"model": model, "seed": seed, "supervised": supervised, "boxes": {k: counts.count(k) for k in (1, 2)},
                  **{k: s[k] for k in ("success_rate", "collision_rate", "timeout_rate", "hits", "hits_out_of_view",
                                        "hits_wall", "hits_surprise") if k in s}}))
