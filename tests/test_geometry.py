"""Geometry: frames, the goal vector and exact clearance."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tello_npe.arena import Box, Cylinder
from tello_npe.geometry import (ObstacleField, body_to_world, clearance, distance_to_obstacle, goal_vector,
                                quaternion_from_yaw, world_to_body, wrap_angle, yaw_from_quaternion)

angles = st.floats(-20, 20, allow_nan=False)
coords = st.floats(-10, 10, allow_nan=False)


@given(angles)
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -math.pi <= w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9) and math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


@given(coords, coords, angles)
def test_body_world_round_trip(x, y, yaw):
    wx, wy = body_to_world(x, y, yaw)
    bx, by = world_to_body(wx, wy, yaw)
    assert bx == pytest.approx(x, abs=1e-9) and by == pytest.approx(y, abs=1e-9)


def test_body_frame_signs():
    # Facing world +y (yaw 90 deg CCW): body forward is world +y, body left is world -x.
    assert body_to_world(1, 0, math.pi / 2) == pytest.approx((0, 1))
    assert body_to_world(0, 1, math.pi / 2) == pytest.approx((-1, 0))


def test_goal_vector_bearing_ccw_positive():
    assert goal_vector((0, 0), 0.0, (0, 2)) == pytest.approx((2, math.pi / 2))  # goal to the left
    assert goal_vector((0, 0), 0.0, (0, -2)) == pytest.approx((2, -math.pi / 2))
    d, b = goal_vector((1, 1), math.pi, (0, 1))  # facing -x, goal straight ahead
    assert d == pytest.approx(1) and b == pytest.approx(0, abs=1e-12)


@given(angles)
def test_yaw_quaternion_round_trip(yaw):
    assert wrap_angle(yaw_from_quaternion(*quaternion_from_yaw(yaw)) - yaw) == pytest.approx(0, abs=1e-9)


def test_cylinder_and_box_distances():
    c = Cylinder(0, 0, 0.5, 2.0)
    assert distance_to_obstacle((2, 0, 1), c) == pytest.approx(1.5)
    assert distance_to_obstacle((0, 0, 3), c) == pytest.approx(1.0)  # above the top
    assert distance_to_obstacle((0.2, 0, 1), c) == pytest.approx(-0.3)  # inside: depth
    b = Box(0, 0, (2.0, 1.0, 1.0), yaw=math.pi / 2)  # rotated: long side along world y
    assert distance_to_obstacle((0, 2, 0.5), b) == pytest.approx(1.0)
    assert distance_to_obstacle((1, 0, 0.5), b) == pytest.approx(0.5)
    assert distance_to_obstacle((1.5, 2, 0.5), b) == pytest.approx(math.hypot(1.0, 1.0))  # corner


obstacle_strategy = st.one_of(
    st.builds(Cylinder, coords, coords, st.floats(0.1, 2), st.floats(0.2, 3)),
    st.builds(Box, coords, coords, st.tuples(st.floats(0.1, 3), st.floats(0.1, 3), st.floats(0.2, 3)),
              st.floats(-4, 4)),
)


@settings(max_examples=200)
@given(st.lists(obstacle_strategy, min_size=1, max_size=6),
       st.lists(st.tuples(coords, coords, st.floats(0, 4)), min_size=1, max_size=8))
def test_obstacle_field_matches_scalar_clearance(obstacles, points):
    field = ObstacleField(obstacles)
    batch = field.clearance(np.array(points), body_radius=0.1)
    for p, d in zip(points, batch):
        assert d == pytest.approx(clearance(p, obstacles, body_radius=0.1), abs=1e-9)


def test_depth_rays_hit_boxes_cylinders_and_walls():
    from tello_npe.arena import Box, Cylinder
    from tello_npe.geometry import ray_distances

    box, post = Box(2.0, 0.0, (1.0, 1.0, 2.0)), Cylinder(0.0, 3.0, 0.5, 2.0)
    ahead_left_right_back = [0.0, math.pi / 2, -math.pi / 2, math.pi]
    d = ray_distances((0.0, 0.0), 0.0, ahead_left_right_back, [box, post], (-5, -5), (5, 5), 4.0)
    assert d == pytest.approx([1.5, 2.5, 4.0, 4.0])  # box face, post, then clipped at the range
    d = ray_distances((0.0, 0.0), 0.0, ahead_left_right_back, [], (-5, -2), (5, 5), 4.0)
    assert d == pytest.approx([4.0, 4.0, 2.0, 4.0])  # a wall 2 m to the right
    turned = Box(2.0, 0.0, (1.0, 1.0, 2.0), yaw=math.pi / 4)  # a corner points at the drone
    assert ray_distances((0.0, 0.0), 0.0, [0.0], [turned], (-5, -5), (5, 5), 4.0)[0] == pytest.approx(2 - math.sqrt(0.5))
    # the body frame: facing +y, "right" is +x
    assert ray_distances((0.0, 0.0), math.pi / 2, [-math.pi / 2], [box], (-5, -5), (5, 5), 4.0)[0] == pytest.approx(1.5)
    assert ray_distances((2.0, 0.0), 0.0, [0.0], [box], (-5, -5), (5, 5), 4.0)[0] == 0.0  # from inside
    assert ray_distances((0.0, 0.0), 0.0, [0.0], [Box(2.0, 3.0, (1.0, 1.0, 2.0))], (-5, -5), (5, 5), 4.0)[0] == 4.0


def test_bearing_of_nearest_is_the_nearest_footprints_side_seen_from_the_nose():
    import math

    from tello_npe.arena import Box, Cylinder
    from tello_npe.geometry import bearing_of_nearest

    post = Cylinder(x=0.0, y=1.0, radius=0.3, height=2.0)
    shelf = Box(x=2.0, y=0.0, size=(1.0, 1.0, 2.0))
    obstacle, bearing, distance = bearing_of_nearest((0.0, 0.0, 1.0), 0.0, [shelf, post])
    assert obstacle is post and math.isclose(bearing, math.pi / 2) and math.isclose(distance, 0.7)
    # turned to face +y, the post is straight ahead; turned to face -x, it is on the right
    assert math.isclose(bearing_of_nearest((0.0, 0.0, 1.0), math.pi / 2, [shelf, post])[1], 0.0, abs_tol=1e-12)
    assert math.isclose(bearing_of_nearest((0.0, 0.0, 1.0), math.pi, [shelf, post])[1], -math.pi / 2)
    # a box's nearest point, not its centre: beside a long box's end, the side it lies on
    wall = Box(x=0.0, y=-1.0, size=(6.0, 0.2, 2.0))
    assert math.isclose(bearing_of_nearest((2.5, 0.0, 1.0), 0.0, [wall])[1], -math.pi / 2)
    # the nearest in 3-D: a low table under the drone is farther than a post beside it
    table = Box(x=0.0, y=0.0, size=(1.0, 1.0, 0.4))
    assert bearing_of_nearest((0.0, 0.0, 1.2), 0.0, [table, Cylinder(x=0.7, y=0.0, radius=0.1, height=2.0)])[1] == 0.0
    assert bearing_of_nearest((0.0, 0.0, 1.0), 0.0, [])[0] is None
