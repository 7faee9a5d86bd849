"""The routed teacher's distance field and carrot (tello_npe.route): pure, no sockets, no twin."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from tello_npe.apf import APFParams, apf_velocity
from tello_npe.arena import Box, Goal, Layout
from tello_npe.geometry import body_to_world, clearance
from tello_npe.route import RouteField, geodesic_distance, surface_distance_grid


def _room(x=10.0, y=6.0, clearance_m=0.4):
    return SimpleNamespace(bounds_min=np.array([0.0, 0.0, 0.0]), bounds_max=np.array([x, y, 3.0]),
                           collision_clearance=clearance_m)


def _layout(obstacles, start=(1.0, 3.0), goal=(9.0, 3.0)):
    return Layout(tuple(obstacles), start, 0.0, Goal("box", (*goal, 1.0), 0.3))


def test_open_grid_distance_is_the_octile_distance():
    cost = np.ones((7, 11))
    src = np.zeros_like(cost, dtype=bool)
    src[0, 0] = True
    d = geodesic_distance(cost, src, 0.5)
    for i in range(7):
        for j in range(11):
            lo, hi = sorted((i, j))
            assert d[i, j] == pytest.approx(0.5 * ((hi - lo) + math.sqrt(2.0) * lo))


def test_a_wall_with_a_gap_is_passed_through_the_gap_and_a_closed_cell_is_unreachable():
    cost = np.ones((9, 9))
    cost[:, 4] = np.inf  # a wall down column 4 ...
    cost[8, 4] = 1.0  # ... with a gap in the last row
    cost[1:4, 6:9] = np.inf
    cost[2, 7] = 1.0  # a free cell walled in on all sides
    src = np.zeros_like(cost, dtype=bool)
    src[0, 0] = True
    d = geodesic_distance(cost, src, 1.0)
    assert np.isinf(d[:8, 4]).all()
    assert np.isinf(d[2, 7])
    # (0, 8) is reached only round the gap at (8, 4): down 8 rows, through, and back up
    assert d[0, 8] >= 8 + 8 - 1e-9
    assert np.isfinite(d[0, 8])


def test_surface_distance_counts_walls_boxes_and_flies_over_low_furniture():
    room = _room()
    low = Box(5.0, 3.0, (1.0, 1.0, 0.5))
    tall = Box(2.0, 3.0, (1.0, 1.0, 2.0))
    d, xs, ys = surface_distance_grid(room.bounds_min, room.bounds_max, [low, tall], 1.0, 0.25)
    j, i = int(np.argmin(abs(xs - 5.125))), int(np.argmin(abs(ys - 3.125)))
    assert d[i, j] == pytest.approx(0.5, abs=1e-9)  # above the low box: 0.5 m over its top
    j = int(np.argmin(abs(xs - 2.875)))
    assert d[i, j] == pytest.approx(0.375, abs=1e-9)  # beside the tall one
    assert d[0, 0] == pytest.approx(0.125)  # the walls


def _fly(velocity_of, start, goal, obstacles, steps=400, dt=0.1):
    """Move a point along a teacher's world velocity; returns (reached, minimum clearance)."""
    xy, yaw = np.array(start, float), 0.0
    least = math.inf
    for _ in range(steps):
        vx, vy = velocity_of(xy, yaw)
        wx, wy = body_to_world(vx, vy, yaw)
        xy = xy + dt * np.array([wx, wy])
        least = min(least, clearance((*xy, 1.0), obstacles))
        if math.hypot(*(np.array(goal) - xy)) < 0.3:
            return True, least
    return False, least


def test_a_box_on_the_line_holds_the_plain_field_and_the_routed_one_flies_round_it():
    room = _room()
    box = Box(5.0, 3.0, (0.6, 2.4, 2.0))  # a flat face square to the line from start to goal
    layout = _layout([box])
    goal = layout.goal.position[:2]
    params = APFParams(safety_margin=room.collision_clearance, tangential_gain=1.0)
    reached, _ = _fly(lambda xy, yaw: apf_velocity(xy, yaw, goal, [box], APFParams(
        safety_margin=room.collision_clearance)), layout.start_xy, goal, [box])
    assert not reached  # the authors' field stalls in front of the face
    field = RouteField.build(room, layout, 1.0)
    carrot = field.carrot(layout.start_xy)
    assert math.hypot(carrot[0] - 1.0, carrot[1] - 3.0) == pytest.approx(1.5, abs=0.25)
    reached, least = _fly(lambda xy, yaw: apf_velocity(xy, yaw, field.carrot(xy), [box], params),
                          layout.start_xy, goal, [box])
    assert reached and least > room.collision_clearance


def test_the_carrot_is_the_goal_near_it_and_a_free_cell_from_inside_the_margin():
    room = _room()
    box = Box(5.0, 3.0, (0.6, 2.4, 2.0))
    layout = _layout([box])
    field = RouteField.build(room, layout, 1.0)
    assert field.carrot((8.2, 3.3)) == (9.0, 3.0)
    inside_margin = (4.45, 3.0)  # 0.25 m from the face, nearer than the route keeps
    assert not math.isfinite(field.path_length(*inside_margin))
    c = field.carrot(inside_margin)
    assert math.isfinite(field.path_length(*c)) and clearance((*c, 1.0), [box]) > room.collision_clearance
    assert field.path_length(*c) < field.path_length(1.0, 3.0)  # it leads on towards the goal


def test_a_room_with_no_way_through_gives_the_goal_as_carrot():
    room = _room()
    wall = Box(5.0, 3.0, (0.3, 6.0, 2.0))  # wall to wall
    layout = _layout([wall])
    field = RouteField.build(room, layout, 1.0)
    assert not math.isfinite(field.path_length(1.0, 3.0))
    assert field.carrot((1.0, 3.0)) == (9.0, 3.0)
