"""Exploratory (not product code): one flight beside the twin's episode on the same layout.

    python docs/lab-notes/scripts/flight_vs_twin.py FLIGHT.mcap MODEL SEED [latency=0.16]

The flight is a `tello-npe bench flight success --surprise 2` flight of seed SEED; the episode is
exact_surprise.py's (`seeds=flight supervised contact`): the same layout and surprise boxes, flown by the
stepped environment through the flight's supervisor and shield. Prints both paths every 0.3 s from the moment
each starts to move at its altitude (the flight: the first decision), with the action each flew.
"""
import sys

import numpy as np

from sim.randomize import NOMINAL
from tello_npe.flight import log as flog
from tello_npe.flight.log import read_flight_log
from tello_npe.learn.evaluate import policy_actor, policy_env
from tello_npe.policy.runtime import Policy

path, model, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
options = dict(a.split("=", 1) for a in sys.argv[4:] if "=" in a)
latency = float(options.get("latency", 0.16))

data = read_flight_log(path)
drone = data.meta("flight", "drone", "tello1")
poses = [(m.log_time * 1e-9, m.data.pose.position.x, m.data.pose.position.y, m.data.pose.position.z)
         for m in data.topic(flog.pose_topic(drone))]
decisions = [(m.log_time * 1e-9, m.data.get("flown")) for m in data.topic(flog.POLICY)]
t0 = decisions[0][0]
times = np.array([p[0] for p in poses])
flight = []
for k in range(400):
    t = t0 + 0.3 * k
    if t > times[-1]:
        break
    i = int(np.searchsorted(times, t))
    i = min(i, len(poses) - 1)
    j = max(0, int(np.searchsorted([d[0] for d in decisions], t, side="right")) - 1)
    flight.append((poses[i][1], poses[i][2], decisions[j][1]))

# the twin's episode (exact_surprise.py's TwoSurprises, imported by path)
sys.argv = ["exact_surprise.py"]
import importlib.util  # noqa: E402

spec = importlib.util.spec_from_file_location("exact", __file__.replace("flight_vs_twin.py", "exact_surprise.py"))
policy = Policy(model)
source = open(spec.origin).read().split("\npolicy = Policy(model)")[0]
namespace: dict = {}
sys.argv = ["exact_surprise.py", model, "supervised", "contact"]
exec(compile(source, spec.origin, "exec"), namespace)
env = policy_env(policy, "lab", env_class=namespace["TwoSurprises"], supervised=True,
                 randomization=NOMINAL.fixed(latency_s=latency))
act = policy_actor(policy, env)
obs, info = env.reset(seed=seed)
twin = [(float(env.twin.position[0]), float(env.twin.position[1]), None)]
while True:
    a = act(obs["image"], obs["goal"])
    twin[-1] = (*twin[-1][:2], list(a))
    obs, r, term, trunc, info = env.step(a)
    twin.append((float(env.twin.position[0]), float(env.twin.position[1]), None))
    if term or trunc:
        break
env.close()
print(f"seed {seed}: flight {data.summary.get('outcome') if data.summary else '?'}; twin {info['outcome']}")
print(" step |  flight x     y   action |  twin x     y   action")
for k in range(max(len(flight), len(twin))):
    f = flight[k] if k < len(flight) else (np.nan, np.nan, None)
    w = twin[k] if k < len(twin) else (np.nan, np.nan, None)
    print(f"{k:5d} | {f[0]:7.2f} {f[1]:5.2f} {str(f[2]):8s} | {w[0]:6.2f} {w[1]:5.2f} {str(w[2]):8s}")
