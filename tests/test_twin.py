"""The PyBullet twin: signs end to end, exact clearance, Tello-like behaviour, determinism."""

import math

import numpy as np
import pytest

from tello_npe.arena import Cylinder, Goal, Layout, load_arena, parse_arena
from sim.twin import Twin

EMPTY = parse_arena({
    "name": "empty", "bounds": {"min": [-10, -10, 0], "max": [10, 10, 4]},
    "start": {"position": [0, 0]}, "goals": {"g": {"position": [8, 0, 0.5], "radius": 0.5}},
}, "empty")


@pytest.fixture
def twin():
    with Twin(EMPTY, seed=0) as t:
        yield t


def fly(t, rc, seconds=2.0):
    t.set_rc(*rc)
    t.step(seconds)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, -2.5, math.pi])
def test_rc_right_moves_to_the_drones_right_and_forward_ahead(yaw):
    layout = Layout((), (0.0, 0.0), yaw, EMPTY.goal())
    with Twin(EMPTY) as t:
        t.reset(layout=layout, flying=True)
        fly(t, (30, 0, 0, 0))  # a = right
        right = np.array([math.sin(yaw), -math.cos(yaw)])  # body -y in the world
        moved = t.position[:2]
        assert moved @ right > 1.0 and abs(moved @ np.array([math.cos(yaw), math.sin(yaw)])) < 0.05
        t.reset(layout=layout, flying=True)
        fly(t, (0, 30, 0, 0))  # b = forward
        assert t.position[:2] @ np.array([math.cos(yaw), math.sin(yaw)]) > 1.0


def test_rc_up_and_yaw_clockwise(twin):
    twin.reset(flying=True)
    fly(twin, (0, 0, 50, 0), 1.0)
    assert twin.position[2] > 1.2
    fly(twin, (0, 0, 0, 50), 1.0)  # d > 0 = clockwise = negative yaw
    assert twin.yaw < -0.3


def test_first_order_lag_time_constant(twin):
    twin.reset(flying=True)
    twin.set_velocity_target(1.0, 0, 0, 0)
    twin.step(twin.motion.tau_horizontal)
    assert twin.state.velocity_world[0] == pytest.approx(1 - math.exp(-1), abs=0.02)
    twin.step(3.0)
    assert twin.state.velocity_world[0] == pytest.approx(1.0, abs=1e-3)


def test_speed_limit(twin):
    twin.reset(flying=True)
    twin.set_velocity_target(50.0, 0, 0, 0)
    twin.step(1.5)
    assert twin.state.velocity_world[0] == pytest.approx(twin.motion.max_horizontal_speed, rel=5e-3)


def test_takeoff_land_and_battery(twin):
    twin.reset()
    assert twin.state.phase == "landed" and twin.position[2] == 0
    assert twin.takeoff()
    twin.step(4.0)
    s = twin.state
    assert s.phase == "flying" and 0.9 < s.position[2] < 1.1
    assert s.battery < 100 and s.flight_time > 3.9
    assert twin.land()
    twin.step(4.0)
    assert twin.state.phase == "landed" and twin.position[2] == 0


def test_emergency_falls(twin):
    twin.reset(flying=True)
    twin.emergency()
    twin.step(1.0)
    assert twin.position[2] == 0.0 and twin.state.phase == "crashed"


def test_takeoff_refused_on_empty_battery(twin):
    twin.reset()
    twin.battery_sag(100)
    assert not twin.takeoff()


def test_collision_makes_it_fall():
    arena = parse_arena({
        "name": "pole", "bounds": {"min": [-5, -5, 0], "max": [5, 5, 4]}, "start": {"position": [-2, 0]},
        "goals": {"g": {"position": [3, 0, 0.5], "radius": 0.5}},
        "obstacles": [{"shape": "cylinder", "position": [0, 0], "radius": 0.3, "height": 2.0}]}, "pole")
    with Twin(arena) as t:
        t.reset(flying=True)
        fly(t, (0, 50, 0, 0), 3.0)
        s = t.state
        assert s.crashed and s.crash_reason == "hit an obstacle"
        assert t.position[0] < 0  # stopped at the pole, did not fly through


@pytest.mark.parametrize("name", ["simple", "complex", "lab"])
def test_clearance_matches_pybullet_closest_points(name):
    with Twin(load_arena(name), seed=3) as t:
        rng = np.random.default_rng(0)
        for _ in range(5):
            t.reset(flying=True)
            for _ in range(4):
                t.set_velocity_target(*rng.uniform(-1, 1, 2), 0.0, 0.0)
                t.step(0.5)
                if t.state.crashed:
                    break
                assert t.clearance() == pytest.approx(t.closest_points_distance(), abs=2e-3)


def test_reset_moves_bodies_and_reuses_them():
    with Twin(load_arena("simple"), seed=1) as t:
        bodies = {b for _, b in t._obstacle_bodies}
        for _ in range(5):
            t.reset()
        assert {b for _, b in t._obstacle_bodies} == bodies  # same bodies, moved


def test_camera_sees_an_obstacle_in_front():
    layout_clear = Layout((), (0.0, 0.0), 0.0, EMPTY.goal())
    layout_pole = Layout((Cylinder(1.5, 0.0, 0.4, 2.0, color=(0.1, 0.2, 0.9)),), (0.0, 0.0), 0.0, EMPTY.goal())
    with Twin(EMPTY) as t:
        t.reset(layout=layout_clear, flying=True)
        clear = t.render(160, 120).astype(int)
        t.reset(layout=layout_pole, flying=True)
        pole = t.render(160, 120).astype(int)
    assert clear.shape == (120, 160, 3)
    centre = (slice(40, 80), slice(70, 90))
    assert pole[centre][..., 2].mean() - pole[centre][..., 0].mean() > 50  # blue pole dead ahead
    assert np.abs(pole - clear)[centre].mean() > 40
    assert np.abs(pole - clear)[:, :20].mean() < 1  # edges unchanged


def test_camera_field_of_view():
    t = Twin(EMPTY)
    assert t.camera.vertical_fov_deg == pytest.approx(55.6, abs=0.1)
    h = 2 * math.degrees(math.atan(math.tan(math.radians(t.camera.vertical_fov_deg / 2)) * 4 / 3))
    assert h == pytest.approx(70.2, abs=0.1)
    t.close()


def test_seeded_twin_is_deterministic():
    def run(seed):
        with Twin(load_arena("complex"), seed=seed, randomize_appearance=True) as t:
            t.reset(flying=True)
            t.set_rc(10, 20, 0, 5)
            t.step(1.0)
            return t.position.copy(), t.render(32, 32), [(o.x, o.y) for o in t.layout.obstacles]
    a, b, c = run(5), run(5), run(6)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert a[2] != c[2]


def test_rigid_body_poses_for_motive():
    with Twin(load_arena("lab")) as t:
        t.reset(flying=True)
        poses = t.rigid_body_poses()
        assert set(poses) == {"tello1", "box"}
        pos, quat = poses["tello1"]
        assert np.allclose(pos, t.position) and quat.shape == (4,)
