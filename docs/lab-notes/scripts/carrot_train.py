"""Exploratory (not product code): `tello-npe train` with the goal input of carrot_goal.py.

    python docs/lab-notes/scripts/carrot_train.py TRAIN-ARGS...

Every training environment's goal input points at the carrot 1.5 m down the route planned on the layout's
walls alone, with the route's length as the distance (carrot_goal.WallRouteEnv); the teacher, its labels and
everything else are `tello-npe train`'s. The exported card does not say so: such a policy is flown by
carrot_goal.py, not by `fly`.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import sim.envs  # noqa: E402
from carrot_goal import WallRouteEnv  # noqa: E402
from tello_npe import cli  # noqa: E402

sim.envs.TelloNPEEnv = WallRouteEnv  # train.make_env imports it at call time
sys.exit(cli.main(["train", *sys.argv[1:]]))
