"""Exploratory (not product code): the flights' stand-in (`tello-npe bench flight twin`) with one part of the
flight's supervision changed, to see which part costs the policy its boxes. docs/lab-notes/link-outage-round.md.

    python docs/lab-notes/scripts/supervision_parts.py VARIANT [FLIGHTS=400] [MODEL=models/npe.onnx]

VARIANT: as-shipped | noshield (the policy's own action, no shield) | nofence (the geofence out: the walls end
the episode) | none (no supervisor, no shield) | uniform (the geofence's clamp scales the horizontal command,
keeping its direction, instead of cutting each axis) | nokeepout (the mapped boxes' keep-out at 0) |
outageS (`[supervisor] link_outage = S`, e.g. outage2) | rcS (the drone flies S times what it is told, as the
world's rc scale does) | teacher (the training's routed APF teacher flies instead of the policy, knowing
every box, the unmapped ones too). Parts join with "+": nofence+rc0.5. Lab, goal box, two unmapped boxes, seeds 0..FLIGHTS-1.
Prints one line: the summary with the collision report.
"""
import dataclasses
import sys

from sim.envs import TelloNPEEnv
from sim.mock_tello import MOCK_PATH_LATENCY_S, RIG_VIDEO_LATENCY_S
from sim.randomize import NOMINAL
from sim.surprise import flight_layout
from tello_npe.arena import load_arena
from tello_npe.flight import supervisor as S
from tello_npe.flight.fly import load_config
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import policy_actor, policy_env, summarise
from tello_npe.policy.runtime import Policy

variant = sys.argv[1]
parts = set(variant.split("+"))
rc_scale = next((float(p[2:]) for p in parts if p.startswith("rc")), 1.0)
flights = int(sys.argv[2]) if len(sys.argv) > 2 else 400
model = sys.argv[3] if len(sys.argv) > 3 else "models/npe.onnx"
arena = load_arena("lab")
config, flight = load_config(None, arena)
if "nokeepout" in parts:
    config = dataclasses.replace(config, obstacle_keep_out=0.0)
for part in parts:
    if part.startswith("outage"):
        config = dataclasses.replace(config, link_outage=float(part[len("outage"):]))
if "nofence" in parts:
    S.Geofence.clamp_world_velocity = lambda self, position, velocity, horizon, axes=3: (tuple(velocity), False)
if "uniform" in parts:
    per_axis = S.Geofence.clamp_world_velocity

    def scaled(self, position, velocity, horizon, axes=3):
        """Scale (vx, vy) by the largest factor that keeps each held axis inside; z as before."""
        out, scale = [float(v) for v in velocity], 1.0
        for i in range(min(axes, 2)):
            lo, hi = (self.lo[i] + S._EPS - position[i]) / horizon, (self.hi[i] - S._EPS - position[i]) / horizon
            if lo > 0 or hi < 0:  # outside on this axis: the per-axis clamp brings it back
                return per_axis(self, position, velocity, horizon, axes)
            if out[i] > hi:
                scale = min(scale, hi / out[i])
            elif out[i] < lo:
                scale = min(scale, lo / out[i])
        (_, _, vz), z_changed = per_axis(self, position, (0.0, 0.0, out[2]), horizon, axes)
        return (out[0] * scale, out[1] * scale, vz), scale < 1.0 or z_changed

    S.Geofence.clamp_world_velocity = scaled
layouts = {seed: flight_layout(arena, seed, "box", 2)[0] for seed in range(flights)}
policy = Policy(model)
env = policy_env(policy, arena, max_steps=int(config.max_flight_time / policy.step_seconds), env_class=TelloNPEEnv,
                 altitude=flight.altitude, supervised="none" not in parts, supervisor=config,
                 collision="contact", teacher="routed" if "teacher" in parts else "apf",
                 randomization=NOMINAL.fixed(palette="arena", latency_s=RIG_VIDEO_LATENCY_S + MOCK_PATH_LATENCY_S,
                                             rc_scale=rc_scale))
act = policy_actor(policy, env)
if parts & {"noshield", "none"}:
    def act(image, goal):
        a = policy.act(image, goal)
        return a.forward, a.lateral
results = run_episodes(act, env, sorted(layouts), use_teacher="teacher" in parts, layouts=layouts)
env.close()
s = summarise(results)
print(variant, {k: round(s[k], 4) for k in ("success_rate", "timeout_rate", "hits", "hits_surprise", "hits_wall",
                                            "hits_out_of_view", "kept_out_fraction")})
