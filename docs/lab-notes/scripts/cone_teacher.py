"""Exploratory measurement for docs/lab-notes/blind-side-round.md (not product code): the APF teacher with its
motion kept inside a cone about the nose.

    python docs/lab-notes/scripts/cone_teacher.py ARENA CONE_DEG CREEP_M_S full|plain|memory [SURPRISE]

full: the routed teacher with the whole map; plain: the plain field with the whole map; memory: the plain field
knowing only the obstacles seen within 35 deg in the frame stack's frames (teacher_view_deg 35, teacher_memory).
100 layouts of eval seed 500 (not the suite's seed 0)."""
import math, sys, json, numpy as np
from sim.envs import TelloNPEEnv
from tello_npe.learn.episodes import run_episodes
from tello_npe.learn.evaluate import eval_seeds, summarise

CONE = math.radians(float(sys.argv[2]))   # half-angle the teacher may move within
CREEP = float(sys.argv[3])                 # m/s allowed outside it (0: none)
MEMORY = sys.argv[4] == "memory"           # teacher knows only obstacles seen in the stack's frames

class ConeTeacher(TelloNPEEnv):
    def teacher_velocity(self):
        vx, vy = super().teacher_velocity()
        a = math.atan2(vy, vx)
        if abs(a) <= CONE or math.hypot(vx, vy) < 1e-9:
            return np.array([vx, vy])
        ex, ey = math.cos(CONE), math.copysign(math.sin(CONE), a)
        s = max(0.0, vx * ex + vy * ey)
        px, py = vx - s * ex, vy - s * ey          # the part outside the cone
        n = math.hypot(px, py)
        k = min(1.0, CREEP / n) if n > 0 else 0.0
        return np.array([s * ex + k * px, s * ey + k * py])

arena = sys.argv[1]
kw = dict(teacher_view_deg=35.0, teacher_memory=True) if MEMORY else {}
env = ConeTeacher(arena=arena, image_size=48, frame_stack=4, frame_spacing=3, max_steps=400, teacher="apf" if MEMORY or sys.argv[4] == "plain" else "routed",
                  teacher_escape="drone", surprise=int(sys.argv[5]) if len(sys.argv) > 5 else 0,
                  render_frames=False, **kw)
res = run_episodes(None, env, eval_seeds(500, 100), use_teacher=True)
env.close()
s = summarise(res)
print(json.dumps({"arena": arena, "cone_deg": sys.argv[2], "creep": CREEP, "memory": MEMORY,
                  "success": s["success_rate"], "collision": s["collision_rate"], "timeout": s["timeout_rate"],
                  "hits_out_of_view": s["hits_out_of_view"], "hits": s["hits"]}))
