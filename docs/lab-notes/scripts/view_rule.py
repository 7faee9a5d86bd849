"""Exploratory (not product code): a decision-time rule that keeps the policy's motion where its camera looks.

    python docs/lab-notes/scripts/view_rule.py MODEL ARENA EVAL_SEED CONE_DEG CREEP [SURPRISE]

The policy's best-ranked joint action (tello_npe.flight.shield.ranked_actions, best first by Q_forward +
Q_lateral) whose velocity lies within ± CONE_DEG of the nose, or hovers; with CREEP "creep", an action whose
levels are both at most half speed is allowed in any direction too. CONE_DEG 0: the greedy action, unchanged.
Prints one JSON line: the summary as `tello-npe eval` computes it, with the collision report.
"""
import json
import math
import sys

from tello_npe.actions import LEVELS
from tello_npe.flight.shield import ranked_actions
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import eval_seeds, policy_env, summarise
from tello_npe.policy.runtime import Policy

model, arena, seed, cone, creep = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), sys.argv[5] == "creep"
surprise = int(sys.argv[6]) if len(sys.argv) > 6 else 0
half = math.radians(cone)


def allowed(f: int, l: int) -> bool:
    vf, vl = LEVELS[f], LEVELS[l]
    if vf == 0.0 and vl == 0.0:
        return True
    if creep and max(abs(vf), abs(vl)) <= 0.5:
        return True
    return vf > 0.0 and math.atan2(abs(vl), vf) <= half + 1e-9


policy = Policy(model)
env = policy_env(policy, arena, surprise=surprise)
changed = [0, 0]


def act(image, goal):
    a = policy.act(image, goal)
    changed[1] += 1
    if not cone:
        return a.forward, a.lateral
    for f, l in ranked_actions(a.q_forward, a.q_lateral):
        if allowed(f, l):
            changed[0] += (f, l) != (a.forward, a.lateral)
            return f, l
    return 2, 2


try:
    results = run_episodes(act, env, eval_seeds(seed, 100))
finally:
    env.close()
s = summarise(results)
print(json.dumps({"arena": arena, "seed": seed, "cone": cone, "creep": creep, "surprise": surprise,
                  "changed_fraction": round(changed[0] / max(1, changed[1]), 3),
                  **{k: s[k] for k in ("success_rate", "collision_rate", "timeout_rate", "hits_out_of_view",
                                        "hits_wall", "hits_surprise") if k in s}}))
