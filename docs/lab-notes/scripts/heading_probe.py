"""How often the routed teacher moves where the camera does not look, with the nose held or following the motion.

    python docs/lab-notes/scripts/heading_probe.py [ARENAS] [EPISODES]

"hold" is how every policy flies (tello_npe.actions.body_command). "follow" is the heading round's deleted rule,
re-created here: the yaw rate is FOLLOW_GAIN * atan2(vy, |vx|) of the commanded body velocity (in the code at
commit 169be9e). For each, the routed teacher (escape side "drone") flies EPISODES layouts of each arena (seeds
500...) with up to two unmapped boxes; a step that moves the drone more than 5 cm is blind when its direction
lies more than 35 deg off the nose at the step's end (the twin camera's half-width). Prints the blind share and
the teacher's own success per rule and arena (docs/lab-notes/heading-round.md).
"""
import math
import sys

from sim.envs import TelloNPEEnv

FOLLOW_GAIN = 0.9  # 1/s: a pure slide turns at 81 deg/s, under the flight's 90 deg/s yaw cap


class FollowEnv(TelloNPEEnv):
    def _command(self, forward, lateral):
        vx, vy, vz, _ = super()._command(forward, lateral)
        return vx, vy, vz, (FOLLOW_GAIN * math.atan2(vy, abs(vx)) if (vx or vy) else 0.0)


arenas = (sys.argv[1] if len(sys.argv) > 1 else "lab,rooms").split(",")
episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 30
for mode, env_class in (("hold", TelloNPEEnv), ("follow", FollowEnv)):
    for arena in arenas:
        env = env_class(arena=arena, image_size=48, frame_stack=1, teacher="routed", teacher_escape="drone",
                        surprise=2, max_steps=400, render_frames=False)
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
