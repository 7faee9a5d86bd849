"""Exploratory (not product code): the policy fed a goal on the route through the room's walls, not the goal.

    python docs/lab-notes/scripts/carrot_goal.py MODEL ARENA[,ARENA...] [episodes=100] [seed=0] [mode=carrot]

The room-families round's lead (docs/lab-notes/room-families-round.md): a wall across a room with a door in it
is what a lab maps, a moved chair is not. Here the route (tello_npe.route.RouteField, the routed teacher's) is
planned on the layout's walls only (obstacles of kind "wall": partitions, shelving rows, a corridor's walls),
as a planner with the mapped room would plan it, and the policy's goal input says, each step:

- mode=carrot: bearing to the carrot 1.5 m down that route, distance the route's length to the goal;
- mode=goal: the goal itself (what the policy trained with), for the same layouts and the same code.

Everything else (furniture, boxes) stays the policy's to see. Free flight, nominal world, eval's layouts and
400-step limit. Prints one line per arena: success, collisions, timeouts.
"""
import dataclasses
import math
import sys

from sim.envs import TelloNPEEnv
from tello_npe.geometry import goal_vector
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import EVAL_MAX_STEPS, eval_seeds, policy_actor, policy_env, summarise
from tello_npe.observation import goal_features
from tello_npe.policy.runtime import Policy
from tello_npe.route import RouteField


class WallRouteEnv(TelloNPEEnv):
    """The twin's environment whose goal input points down the route planned on the walls alone."""

    def reset(self, *args, **kwargs):
        self._wall_route = None  # built lazily: the layout is drawn inside reset
        return super().reset(*args, **kwargs)

    def _goal_features(self):
        if self._wall_route is None:
            layout = self.twin.layout
            walls = tuple(o for o in layout.obstacles if getattr(o, "kind", None) == "wall")
            self._wall_route = RouteField.build(self.arena, dataclasses.replace(layout, obstacles=walls),
                                                self.altitude)
        x, y = float(self.twin.position[0]), float(self.twin.position[1])
        carrot = self._wall_route.carrot((x, y))
        _, bearing = goal_vector((x, y), self.twin.yaw, carrot)
        length = self._wall_route.path_length(x, y)
        distance = length if math.isfinite(length) else self._goal()[0]
        return goal_features(distance, bearing, self.distance_scale)


def main(argv):
    model, arenas = argv[0], argv[1].split(",")
    opts = dict(a.split("=", 1) for a in argv[2:])
    episodes, seed, mode = int(opts.get("episodes", 100)), int(opts.get("seed", 0)), opts.get("mode", "carrot")
    policy = Policy(model)
    for arena in arenas:
        env = policy_env(policy, arena, EVAL_MAX_STEPS, env_class=WallRouteEnv if mode == "carrot" else None)
        try:
            results = run_episodes(policy_actor(policy, env), env, eval_seeds(seed, episodes), use_teacher=False)
        finally:
            env.close()
        s = summarise(results)
        print(f"{mode} {arena}: success {s['success_rate']:.0%}, collisions {s['collision_rate']:.0%} "
              f"({s['hits_out_of_view']} of {s['hits']} out of view), timeouts {s['timeout_rate']:.0%}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
