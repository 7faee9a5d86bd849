"""Arena files: the three shipped arenas load and lay out; bad files are refused clearly."""

import math

import numpy as np
import pytest

from tello_npe.arena import ArenaError, load_arena, parse_arena, reachable
from tello_npe.geometry import clearance

GOOD = """
name = "t"
[bounds]
min = [-4.0, -3.5, 0.0]
max = [4.0, 3.5, 4.0]
[start]
position = [-3.0, 0.0]
yaw_deg = 0.0
jitter = 0.3
[goals.box]
position = [3.0, 0.0, 0.5]
radius = 1.0
[[obstacles]]
shape = "cylinder"
position = [0.0, 1.0]
radius = 0.5
height = 2.0
[[obstacles]]
shape = "box"
position = [1.0, -1.0]
size = [0.6, 0.6, 1.8]
yaw_deg = 30.0
[random]
obstacle_jitter = 0.2
"""


def write(tmp_path, text, name="arena.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_issue_schema_loads(tmp_path):
    arena = load_arena(write(tmp_path, GOOD))
    assert arena.name == "t"
    assert arena.obstacles[0].shape == "cylinder" and arena.obstacles[1].shape == "box"
    assert arena.obstacles[1].yaw == pytest.approx(math.radians(30))
    assert arena.goals["box"].radius == 1.0
    assert arena.start_jitter == 0.3 and arena.obstacle_jitter == 0.2


@pytest.mark.parametrize("name,count", [("simple", 10), ("complex", 14), ("lab", 3)])
def test_builtin_arenas_lay_out_reachable(name, count):
    arena = load_arena(name)
    rng = np.random.default_rng(0)
    for _ in range(10):
        layout = arena.sample_layout(rng)
        assert len(layout.obstacles) == count
        assert reachable(arena, layout)
        start = (*layout.start_xy, 1.0)
        assert clearance(start, layout.obstacles) > arena.collision_clearance


def test_simple_cylinders_match_the_issue():
    layout = load_arena("simple").sample_layout(np.random.default_rng(1))
    assert all(o.shape == "cylinder" and o.radius == 0.5 and o.height == 2.0 for o in layout.obstacles)
    arena = load_arena("simple")
    assert np.allclose(arena.bounds_max[:2] - arena.bounds_min[:2], [30, 15])


def test_complex_furniture_heights():
    rng = np.random.default_rng(2)
    heights = [o.height for _ in range(20) for o in load_arena("complex").sample_layout(rng).obstacles]
    assert min(heights) >= 0.4 and max(heights) <= 2.0
    assert min(heights) < 0.8 and max(heights) > 1.5  # both flown-over and flown-round pieces occur


def test_layouts_are_seeded():
    arena = load_arena("complex")
    a = arena.sample_layout(np.random.default_rng(7))
    b = arena.sample_layout(np.random.default_rng(7))
    c = arena.sample_layout(np.random.default_rng(8))
    assert a == b and a != c


@pytest.mark.parametrize("change,key,problem", [
    (('shape = "cylinder"', 'shape = "cone"'), "obstacles[0].shape", "unknown shape"),
    (("size = [0.6, 0.6, 1.8]", "size = [0.6, -0.6, 1.8]"), "obstacles[1].size", "positive"),
    (("position = [3.0, 0.0, 0.5]", "position = [9.0, 0.0, 0.5]"), "goals.box.position", "outside the bounds"),
    (("position = [-3.0, 0.0]", "position = [-5.0, 0.0]"), "start.position", "outside the bounds"),
    (("position = [0.0, 1.0]", "position = [3.0, 0.0]"), "obstacles[0]", "inside this obstacle"),
    (("position = [0.0, 1.0]", "position = [-3.0, 0.2]"), "obstacles[0]", "start"),
    (("radius = 0.5\n", ""), "obstacles[0].radius", "missing"),
    (("[start]\n", "[start]\nyaw = 3\n"), "start.yaw", "unknown key"),
    (("radius = 1.0", 'radius = "big"'), "goals.box.radius", "expected a number"),
])
def test_bad_arena_names_file_key_and_problem(tmp_path, change, key, problem):
    path = write(tmp_path, GOOD.replace(*change, 1), "broken.toml")
    with pytest.raises(ArenaError) as err:
        load_arena(path)
    message = str(err.value)
    assert "broken.toml" in message and f"'{key}" in message and problem in message


def test_missing_table_and_bad_toml(tmp_path):
    with pytest.raises(ArenaError, match=r"key 'bounds': missing table"):
        load_arena(write(tmp_path, 'name = "x"\n'))
    with pytest.raises(ArenaError, match="not valid TOML"):
        load_arena(write(tmp_path, "name = \n"))
    with pytest.raises(ArenaError, match="no such arena file"):
        load_arena(tmp_path / "nope.toml")


def test_unreachable_goal_is_refused():
    data = {
        "name": "wall", "bounds": {"min": [-4, -2, 0], "max": [4, 2, 3]},
        "start": {"position": [-3, 0]}, "goals": {"g": {"position": [3, 0, 0.5], "radius": 0.5}},
        "obstacles": [{"shape": "box", "position": [0, 0], "size": [0.4, 4.0, 2.5]}],
    }
    arena = parse_arena(data, "wall.toml")
    with pytest.raises(ArenaError, match="wall.toml: no feasible layout"):
        arena.sample_layout(np.random.default_rng(0))
