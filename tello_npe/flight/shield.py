"""The shield: when the supervisor would hold the drone still, the policy's best action that moves it.

The supervisor (supervisor.py) cuts a command that would take the drone too near a mapped obstacle or out of
the geofence, or that, held for the Tello's rc hold time with nothing after it, would end there. It never
chooses another action: it slows or slides the one it was given. A policy whose favourite action is cut keeps
asking for it, because the state it sees does not change: in front of a mapped box, a hover held off the face
until the flight's time limit lands the drone (3 of 10 `fly --sim` flights of the mapped lab with the
routed-teacher policy; docs/lab-notes/shield-round.md).

The shield asks the supervisor first, as shielded reinforcement learning does (Alshiekh et al., "Safe
Reinforcement Learning via Shielding", AAAI 2018), and steps in only at such a stall: when the decision rule's
action asks to move but an obstacle's keep-out would let it move slower than `STALL_SPEED`, the drone flies the
policy's best-ranked action that the supervisor lets move at least that fast. A hover the policy chose itself
is left alone. Actions are ranked by the sum of the two heads' Q-values: for a policy trained by imitation,
softmax(Q / T) per head is its belief about the teacher's level, so the sum orders joint actions by that
belief; for a TD-trained one it is the usual branching-heads estimate of the joint value. The obstacles are the
ones the supervisor knows (the arena file's): the shield adds nothing where an obstacle is unmapped.

Pure: the supervisor's verdict comes in as a function.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

STALL_SPEED = 0.15
"""m/s: an action that asks for more horizontal speed than this and that the supervisor would slow below it is a
stall (the policy's levels are 0.5 and 1 m/s a head)."""


def horizontal_speed(velocity: Sequence[float]) -> float:
    return math.hypot(float(velocity[0]), float(velocity[1]))


def speeds_under(supervisor, position: Sequence[float], yaw: float, asked: Sequence[float],
                 steer: bool | None = None) -> tuple[float, float, bool]:
    """(asked, flown) horizontal speed (m/s) of the body velocity `asked` (vx, vy, vz, yaw rate) under
    `supervisor.clamped_command` at this pose (`steer` as there), and whether an obstacle's keep-out or held
    check cut it (not only the geofence)."""
    command = supervisor.clamped_command(position, yaw, asked, steer)
    return horizontal_speed(asked), horizontal_speed(command.velocity), bool(command.kept_out)


def ranked_actions(q_forward: np.ndarray, q_lateral: np.ndarray) -> list[tuple[int, int]]:
    """Every joint (forward, lateral) level pair, best first by Q_forward + Q_lateral (ties: the lower indices
    first, so the order is deterministic)."""
    qf = np.asarray(q_forward, dtype=np.float64).reshape(-1)
    ql = np.asarray(q_lateral, dtype=np.float64).reshape(-1)
    joint = (qf[:, None] + ql[None, :]).reshape(-1)
    order = np.argsort(-joint, kind="stable")
    n = len(ql)
    return [(int(k // n), int(k % n)) for k in order]


def shielded_action(chosen: tuple[int, int], q_forward: np.ndarray, q_lateral: np.ndarray,
                    speeds: Callable[[int, int], tuple[float, float, bool]],
                    stall: float = STALL_SPEED) -> tuple[tuple[int, int], bool]:
    """The action to fly and whether the shield replaced `chosen` (the decision rule's action).

    `speeds(forward, lateral)` is that action's (asked, flown) horizontal speed under the supervisor at this
    pose and whether an obstacle cut it (`speeds_under`). Only an obstacle's hold is a stall: the geofence's
    held check also slows every approach to a wall to a creep, and a goal near a wall is reached by creeping."""
    asked, flown, by_obstacle = speeds(*chosen)
    if asked <= stall or flown >= stall or not by_obstacle:
        return chosen, False
    for action in ranked_actions(q_forward, q_lateral):
        if action != chosen and speeds(*action)[1] >= stall:
            return action, True
    return chosen, False  # nothing moves (boxed in): the supervisor's cut is what flies
