"""Exploratory measurement for docs/lab-notes/blind-side-round.md (not product code): the routed teacher built on
only the obstacles its frames showed (within 35 deg, at the 4 stacked frames' times), re-routed when that set
changes, its velocity kept within a cone about the nose (the part outside dropped).

    python docs/lab-notes/scripts/seen_route_teacher.py ARENA CONE_DEG [SURPRISE]

100 layouts of eval seed 500 (not the suite's seed 0)."""
import math, sys, json, dataclasses, numpy as np
from sim.envs import TelloNPEEnv
from tello_npe.apf import apf_velocity, remembered
from tello_npe.route import RouteField
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import eval_seeds, summarise
CONE = math.radians(float(sys.argv[2]))

def cone(vx, vy):
    a = math.atan2(vy, vx)
    if abs(a) <= CONE or math.hypot(vx, vy) < 1e-9:
        return np.array([vx, vy])
    ex, ey = math.cos(CONE), math.copysign(math.sin(CONE), a)
    s = max(0.0, vx * ex + vy * ey)
    return np.array([s * ex, s * ey])

class SeenRouted(TelloNPEEnv):
    _cache = None
    def teacher_velocity(self):
        known = remembered(self._seen, self.frame_stack, self.frame_spacing)
        obstacles = [o for i, o in enumerate(self.twin.layout.obstacles) if i in known]
        key = (id(self.twin.layout), frozenset(known))
        if self._cache is None or self._cache[0] != key:
            layout = dataclasses.replace(self.twin.layout, obstacles=tuple(obstacles))
            self._cache = (key, RouteField.build(self.arena, layout, self.altitude))
        g = self._cache[1].carrot(self.twin.position[:2])
        params = dataclasses.replace(self.apf_params, view_half_angle=None)
        vx, vy = apf_velocity(self.twin.position[:2], self.twin.yaw, g[:2], obstacles, params)
        return cone(vx, vy)

arena = sys.argv[1]
env = SeenRouted(arena=arena, image_size=48, frame_stack=4, frame_spacing=3, max_steps=400, teacher="apf",
                 teacher_escape="drone", teacher_view_deg=35.0, teacher_memory=True,
                 surprise=int(sys.argv[3]) if len(sys.argv) > 3 else 0, render_frames=False)
res = run_episodes(None, env, eval_seeds(500, 100), use_teacher=True)
env.close()
s = summarise(res)
print(json.dumps({"arena": arena, "cone_deg": sys.argv[2], "surprise": sys.argv[3] if len(sys.argv) > 3 else 0,
                  "success": s["success_rate"], "collision": s["collision_rate"], "timeout": s["timeout_rate"],
                  "hits_out_of_view": s["hits_out_of_view"], "hits": s["hits"]}))
