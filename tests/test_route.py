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


# -- the `route` goal input (WallRoute) -----------------------------------------------------------


def _walled(door_y=(4.5, 6.0)):
    """A 10 x 6 m room cut at x = 5 by a wall (kind "wall") with a door at door_y; a crate beside it."""
    from tello_npe.route import mapped_walls

    lo, hi = door_y
    walls = [Box(5.0, lo / 2, (0.2, lo, 2.0), kind="wall")]
    if hi < 6.0:
        walls.append(Box(5.0, (hi + 6.0) / 2, (0.2, 6.0 - hi, 2.0), kind="wall"))
    crate = Box(2.0, 1.0, (0.5, 0.5, 1.0), kind="crate")
    return (*walls, crate), mapped_walls((*walls, crate))


def test_mapped_walls_are_the_obstacles_of_kind_wall_and_a_bad_goal_input_is_refused():
    from tello_npe.route import check_goal_input, mapped_walls

    from tello_npe.flight.summary import obstacles_from_json, obstacles_to_json

    everything, walls = _walled()
    assert len(walls) == 1 and walls[0].kind == "wall" and len(everything) == 2
    # as `fly --sim` receives the twin's mapped layout, and replay reads a log's: the kind survives
    assert mapped_walls(obstacles_from_json(obstacles_to_json(everything))) == walls
    for name in ("goal", "route"):
        check_goal_input(name)
    with pytest.raises(ValueError, match="goal_input 'carrot' is none of goal, route"):
        check_goal_input("carrot")


def test_with_no_wall_mapped_or_the_goal_in_sight_the_route_input_is_the_goal_vector():
    from tello_npe.geometry import goal_vector
    from tello_npe.route import WallRoute

    room = _room()
    open_room = WallRoute.plan(room.bounds_min, room.bounds_max, 0.4, (), (9.0, 3.0), 0.3, 1.0)
    assert open_room.carrot_field is None
    for xy, yaw in (((1.0, 3.0), 0.0), ((4.0, 0.7), 1.2), ((8.5, 5.5), -2.0)):
        assert open_room.goal_vector(xy, yaw) == goal_vector(xy, yaw, (9.0, 3.0))
    _, walls = _walled()
    # past the wall, or looking through its door (at y 4.5-6): the goal in sight
    for xy, goal in (((7.0, 3.0), (9.0, 1.0)), ((2.0, 5.25), (9.0, 5.25))):
        route = WallRoute.plan(room.bounds_min, room.bounds_max, 0.4, walls, goal, 0.3, 1.0)
        assert not route.sight_blocked(xy)
        assert route.goal_vector(xy, 0.3) == goal_vector(xy, 0.3, goal)
    # grazing the door's jamb nearer than the collision clearance: blocked
    assert WallRoute.plan(room.bounds_min, room.bounds_max, 0.4, walls, (9.0, 1.0), 0.3, 1.0).sight_blocked((4.0, 5.5))


def test_behind_a_wall_the_route_input_points_at_the_door_and_says_the_way_round():
    from tello_npe.geometry import goal_vector
    from tello_npe.route import WallRoute

    room = _room()
    _, walls = _walled(door_y=(4.5, 6.0))  # the door is the top 1.5 m of the wall
    r = WallRoute.plan(room.bounds_min, room.bounds_max, 0.4, walls, (9.0, 1.0), 0.3, 1.0)
    xy = (2.0, 2.5)
    assert r.sight_blocked(xy)
    distance, bearing = r.goal_vector(xy, 0.0)
    straight, straight_bearing = goal_vector(xy, 0.0, (9.0, 1.0))
    assert straight_bearing < 0 < bearing  # the goal lies to the right, the door to the left (north-east)
    # the shortest way passes the jamb (5, 4.5) at the route's 0.5 m, by (5, 5): 3.9 + 5.66 = 9.56 m (a path on
    # the 8-connected grid is up to 8% longer), against 7.16 m straight through the wall
    assert 9.5 < distance < 9.56 * 1.08
    # heading turns the bearing, not the distance
    d2, b2 = r.goal_vector(xy, 0.5)
    assert d2 == distance and b2 == pytest.approx(bearing - 0.5)


def test_the_policy_card_names_its_goal_input_and_one_the_flight_cannot_compute_is_refused(tmp_path):
    import json

    from tello_npe.flight.reference_policy import build
    from tello_npe.policy.runtime import ModelCardError, Policy

    assert Policy(build(tmp_path / "goal.onnx", image_size=16)).goal_input == "goal"  # a card without the field
    assert Policy(build(tmp_path / "route.onnx", image_size=16, goal_input="route")).goal_input == "route"
    path = build(tmp_path / "bad.onnx", image_size=16)
    card = json.loads(path.with_suffix(".json").read_text())
    card["goal_features"]["input"] = "carrot"
    path.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ModelCardError, match=r"goal_features.input.*'carrot'.*goal, route"):
        Policy(path)
