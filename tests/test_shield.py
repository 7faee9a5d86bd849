"""The shield (tello_npe.flight.shield): the policy's best action that the supervisor lets through."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tello_npe.actions import HOVER_INDEX, action_to_velocity
from tello_npe.arena import Box
from tello_npe.flight.shield import STALL_SPEED, ranked_actions, shielded_action, speeds_under
from tello_npe.flight.supervisor import Geofence, Supervisor, SupervisorConfig
from tello_npe.flight.tello_link import RC_HOLD_S

CFG = SupervisorConfig()
FENCE = Geofence.from_bounds((-4.0, -3.5, 0.0), (4.0, 3.5, 4.0), CFG.geofence_margin)
BOX = Box(0.0, 0.0, (0.6, 1.0, 1.8))  # faces at x = +-0.3, y = +-0.5


def test_ranked_actions_orders_joint_actions_by_the_sum_of_the_heads():
    qf = np.array([0.0, 0.1, 0.2, 0.3, 1.0])
    ql = np.array([0.0, 0.5, 0.4, 0.0, 0.0])
    ranked = ranked_actions(qf, ql)
    assert len(ranked) == 25 and len(set(ranked)) == 25
    assert ranked[0] == (4, 1) and ranked[1] == (4, 2)
    sums = [qf[f] + ql[l] for f, l in ranked]
    assert sums == sorted(sums, reverse=True)
    # ties go to the lower indices: the order never depends on anything but the values
    assert ranked_actions(np.zeros(5), np.zeros(5))[:3] == [(0, 0), (0, 1), (0, 2)]


def _speeds(rule, by_obstacle=True):
    """(asked, flown, cut by an obstacle) for the level pair under a made-up supervisor: `rule(f, l, asked)` is
    the flown speed."""
    def speeds(f, l):
        vx, vy = action_to_velocity(f, l, 1.0)
        asked = math.hypot(vx, vy)
        flown = rule(f, l, asked)
        return asked, flown, by_obstacle and flown < asked
    return speeds


def test_shielded_action_steps_in_only_at_a_stall():
    qf = np.array([0.0, 0.1, 0.2, 0.3, 1.0])  # full speed ahead, then half speed ahead
    ql = np.array([0.0, 0.3, 0.5, 0.3, 0.0])  # no sideways, then either side
    calls = []

    def everything_passes(f, l, asked):
        calls.append((f, l))
        return asked

    assert shielded_action((4, 2), qf, ql, _speeds(everything_passes)) == ((4, 2), False)
    assert calls == [(4, 2)]  # a choice that moves costs one question
    # slowed but still moving is not a stall: the supervisor's slowing flies
    assert shielded_action((4, 2), qf, ql, _speeds(lambda f, l, a: STALL_SPEED)) == ((4, 2), False)
    # ahead is held still; the best action that moves is half speed back (0.1 + 0.5), above sideways
    # (0.2 + 0.3); never the hover (0.2 + 0.5), which does not move
    ahead_held = _speeds(lambda f, l, a: 0.02 if f > HOVER_INDEX else a)
    assert shielded_action((4, 2), qf, ql, ahead_held) == ((1, 2), True)
    # a hover the policy chose is its own choice, not a stall
    assert shielded_action((HOVER_INDEX, HOVER_INDEX), qf, ql, ahead_held) == ((2, 2), False)
    # the decision rule's choice need not be the greedy one (a cautious forward): it is asked first
    assert shielded_action((3, 2), qf, ql, _speeds(lambda f, l, a: a)) == ((3, 2), False)
    # held still by the geofence alone: a goal near a wall is reached by that creep, so it is not a stall
    assert shielded_action((4, 2), qf, ql, _speeds(lambda f, l, a: 0.02 if f > HOVER_INDEX else a,
                                                   by_obstacle=False)) == ((4, 2), False)
    # nothing moves (boxed in): the choice stays, and the supervisor's cut is what flies
    assert shielded_action((4, 2), qf, ql, _speeds(lambda f, l, a: 0.0)) == ((4, 2), False)


def _airborne_supervisor():
    return Supervisor(CFG, FENCE, obstacles=[BOX], body_radius=0.1, hold_horizon=RC_HOLD_S)


def test_speeds_under_the_real_supervisor_in_front_of_a_box():
    """The drone 0.5 m in front of a box's face, facing it (yaw 0, +x ahead): straight on is held nearly still,
    sideways and back move."""
    s = _airborne_supervisor()
    here = (-0.8, 0.0, 1.0)

    def flown(forward, lateral):
        vx, vy = action_to_velocity(forward, lateral, 1.0)
        asked, out, by_obstacle = speeds_under(s, here, 0.0, (vx, vy, 0.0, 0.0))
        assert asked == pytest.approx(math.hypot(vx, vy))
        return out

    assert flown(4, 2) < STALL_SPEED and flown(3, 2) < STALL_SPEED
    assert speeds_under(s, here, 0.0, (1.0, 0.0, 0.0, 0.0))[2]  # the box is what holds it
    assert flown(2, 3) >= STALL_SPEED and flown(2, 1) >= STALL_SPEED  # half speed along the face
    assert flown(0, 2) >= STALL_SPEED  # backing away
    assert flown(2, 2) == 0.0
    # far from every obstacle and wall, nothing is cut
    assert speeds_under(s, (-2.0, 2.0, 1.0), -math.pi / 2, (0.5, 0.0, 0.0, 0.0)) == (0.5, pytest.approx(0.5), False)
    # at the geofence, flying out is held still, by the fence and not by an obstacle
    asked, flown, by_obstacle = speeds_under(s, (3.65, 0.0, 1.0), 0.0, (1.0, 0.0, 0.0, 0.0))
    assert flown < STALL_SPEED and not by_obstacle
    # a dry run does not steer: nothing to keep out of
    dry = Supervisor(CFG, FENCE, dry_run=True, obstacles=[BOX], body_radius=0.1, hold_horizon=RC_HOLD_S)
    assert speeds_under(dry, here, 0.0, (1.0, 0.0, 0.0, 0.0))[1] >= 0.5


def test_the_shield_turns_a_head_on_stall_into_a_slide():
    """The stall it exists for: the policy wants full speed ahead at the box, then ahead and to the left. The
    supervisor alone holds the drone in front of the face; the shield flies the best action it lets move."""
    s = _airborne_supervisor()
    here = (-0.8, 0.0, 1.0)
    qf = np.array([-2.0, -1.0, 0.0, 0.5, 1.0])
    ql = np.array([-1.0, 0.0, 0.2, 0.6, -0.5])  # lateral level 3: half speed to the left

    def speeds(forward, lateral):
        vx, vy = action_to_velocity(forward, lateral, 1.0)
        return speeds_under(s, here, 0.0, (vx, vy, 0.0, 0.0))

    (forward, lateral), shielded = shielded_action((4, 2), qf, ql, speeds)
    assert shielded and speeds(forward, lateral)[1] >= STALL_SPEED
    vx, vy = action_to_velocity(forward, lateral, 1.0)
    assert vy > 0.0  # to the left, as the policy's lateral head prefers
