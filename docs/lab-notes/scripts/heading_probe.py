"""How often the routed teacher moves where the camera does not look, with the nose held or following the motion.

    python docs/lab-notes/scripts/heading_probe.py [ARENAS] [EPISODES]

For each heading mode (tello_npe.actions.HEADING_MODES) the routed teacher (escape side "drone") flies EPISODES
layouts of each arena (seeds 500...) with up to two unmapped boxes; a step that moves the drone more than 5 cm
is blind when its direction lies more than 35 deg off the nose at the step's end (the twin camera's half-width).
Prints the blind share and the teacher's own success per mode and arena (heading-round.md).
"""
import math
import sys

import numpy as np

from sim.envs import TelloNPEEnv
from tello_npe.actions import HEADING_MODES

arenas = (sys.argv[1] if len(sys.argv) > 1 else "lab,rooms").split(",")
episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 30
for mode in HEADING_MODES:
    for arena in arenas:
        env = TelloNPEEnv(arena=arena, image_size=48, frame_stack=1, teacher="routed", teacher_escape="drone",
                          surprise=2, max_steps=400, render_frames=False, heading_mode=mode)
        blind = moving = reached = 0
        for episode in range(episodes):
            _, info = env.reset(seed=500 + episode)
            done = False
            while not done:
                before = env.twin.position.copy()
                _, _, terminated, truncated, info = env.step(info["teacher_action"])
                step = env.twin.position - before
                if math.hypot(step[0], step[1]) > 0.05:
                    moving += 1
                    off_nose = math.remainder(math.atan2(step[1], step[0]) - env.twin.yaw, 2 * math.pi)
                    blind += abs(off_nose) > math.radians(35)
                done = terminated or truncated
            reached += info["outcome"] == "success"
        env.close()
        print(f"{mode:6s} {arena:10s} blind {blind}/{moving} = {blind / moving:.2f}   teacher reached "
              f"{reached}/{episodes}", flush=True)
