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


@pytest.mark.parametrize("change,where,problem", [
    (('shape = "cylinder"', 'shape = "cone"'), "[[obstacles]] #1 key 'shape'",
     "must be one of cylinder, box, got 'cone'"),
    (("size = [0.6, 0.6, 1.8]", "size = [0.6, -0.6, 1.8]"), "[[obstacles]] #2 key 'size'",
     "must be 3 numbers within 0.01..100 m, got [0.6, -0.6, 1.8]"),
    (("position = [3.0, 0.0, 0.5]", "position = [9.0, 0.0, 0.5]"), "[goals.box] key 'position'", "outside the bounds"),
    (("position = [-3.0, 0.0]", "position = [-5.0, 0.0]"), "[start] key 'position'", "outside the bounds"),
    (("position = [0.0, 1.0]", "position = [3.0, 0.0]"), "[[obstacles]] #1 key 'position'", "inside this obstacle"),
    (("position = [0.0, 1.0]", "position = [-3.0, 0.2]"), "[[obstacles]] #1 key 'position'", "start"),
    (("radius = 0.5\n", ""), "[[obstacles]] #1 key 'radius'", "is missing"),
    (("[start]\n", "[start]\nyaw = 3\n"), "[start] key 'yaw'", "angles in config files are degrees, write 'yaw_deg'"),
    (("radius = 1.0", 'radius = "big"'), "[goals.box] key 'radius'", "must be a number, got 'big'"),
    (("radius = 1.0", "radius = nan"), "[goals.box] key 'radius'", "must be a finite number, got nan"),
    (("yaw_deg = 30.0", "yaw_deg = 400.0"), "[[obstacles]] #2 key 'yaw_deg'",
     "must be within -180..180 deg, got 400.0"),
    (("jitter = 0.3", "jitter = -0.3"), "[start] key 'jitter'", "must be within 0..5 m, got -0.3"),
    (("obstacle_jitter = 0.2", "obstacle_jitter = inf"), "[random] key 'obstacle_jitter'", "must be a finite number"),
])
def test_bad_arena_names_file_key_and_problem(tmp_path, change, where, problem):
    path = write(tmp_path, GOOD.replace(*change, 1), "broken.toml")
    with pytest.raises(ArenaError) as err:
        load_arena(path)
    message = str(err.value)
    assert message.startswith(f"{path}: {where}") and problem in message and "\n" not in message


def test_missing_table_and_bad_toml(tmp_path):
    with pytest.raises(ArenaError, match=r"arena.toml: key 'bounds' is missing"):
        load_arena(write(tmp_path, 'name = "x"\n'))
    with pytest.raises(ArenaError, match="not valid TOML"):
        load_arena(write(tmp_path, "name = \n"))
    with pytest.raises(ArenaError, match="no such arena file"):
        load_arena(tmp_path / "nope.toml")


def test_a_room_too_large_for_the_free_space_grid_is_refused(tmp_path):
    """4 x 4 km would ask for 2.98 GiB per free-space array: refused when read, before anything is allocated."""
    text = GOOD.replace("min = [-4.0, -3.5, 0.0]", "min = [-400.0, -400.0, 0.0]").replace(
        "max = [4.0, 3.5, 4.0]", "max = [400.0, 400.0, 4.0]")
    with pytest.raises(ArenaError, match=r"arena.toml: \[bounds\] key 'max': the room is 800 x 800 x 4 m, larger "
                                         r"than the largest arena, 100 x 100 x 20 m"):
        load_arena(write(tmp_path, text))
    with pytest.raises(ArenaError, match=r"\[bounds\] key 'max' must be 3 numbers within -500..500 m"):
        load_arena(write(tmp_path, GOOD.replace("max = [4.0, 3.5, 4.0]", "max = [4000.0, 4000.0, 4.0]")))


def test_a_geofence_margin_that_leaves_no_room_is_refused(tmp_path):
    with pytest.raises(ArenaError, match=r"arena.toml: \[safety\] key 'geofence_margin' = 2 m leaves no geofence "
                                         r"inside the bounds \(8 x 7 x 4 m\): it must be below half the smallest "
                                         r"side, 2 m"):
        load_arena(write(tmp_path, GOOD + "[safety]\ngeofence_margin = 2.0\n"))
    assert load_arena(write(tmp_path, GOOD + "[safety]\ngeofence_margin = 1.9\n")).geofence_margin == 1.9


def test_unreachable_goal_is_refused():
    data = {
        "name": "wall", "bounds": {"min": [-4, -2, 0], "max": [4, 2, 3]},
        "start": {"position": [-3, 0]}, "goals": {"g": {"position": [3, 0, 0.5], "radius": 0.5}},
        "obstacles": [{"shape": "box", "position": [0, 0], "size": [0.4, 4.0, 2.5]}],
    }
    arena = parse_arena(data, "wall.toml")
    with pytest.raises(ArenaError, match="wall.toml: no feasible layout"):
        arena.sample_layout(np.random.default_rng(0))


def _walled(**walls):
    spec = {"count": 2, "x_min": -4.0, "x_max": 4.0, "spacing": 4.0, "gap_min": 1.5, "gap_max": 2.0, **walls}
    return parse_arena({
        "name": "walled", "bounds": {"min": [-8, -3, 0], "max": [8, 3, 3]},
        "start": {"position": [-7, 0]}, "goals": {"g": {"position": [7, 0, 0.5], "radius": 0.8}},
        "layout": {"generator": "furniture", "count": 1, "count_max": 4, "region_min": [-5, -3],
                   "region_max": [5, 3], "min_spacing": 0.8, "keep_clear": 1.5,
                   "walls": spec,
                   "pieces": {"crate": {"size_min": [0.4, 0.4, 1], "size_max": [0.8, 0.8, 2]},
                              "post": {"shape": "cylinder", "size_min": [0.3, 0.3, 2], "size_max": [0.6, 0.6, 2]}}},
    }, "walled")


def test_walls_with_one_gap_each_and_clutter_of_random_density():
    import numpy as np

    arena = _walled(gap_margin=0.5)
    counts, shapes = set(), set()
    for seed in range(12):
        layout = arena.sample_layout(np.random.default_rng(seed))
        walls = [o for o in layout.obstacles if getattr(o, "kind", "") == "wall"]
        pieces = [o for o in layout.obstacles if getattr(o, "kind", "") != "wall"]
        xs = sorted({round(w.x, 6) for w in walls})
        assert len(xs) == 2 and xs[1] - xs[0] >= 4.0
        for x in xs:  # two segments per wall; what they leave open is the gap, away from the sides
            segs = sorted((w.y - w.size[1] / 2, w.y + w.size[1] / 2) for w in walls if round(w.x, 6) == x)
            assert len(segs) == 2 and segs[0][0] == pytest.approx(-3) and segs[1][1] == pytest.approx(3)
            gap = segs[1][0] - segs[0][1]
            assert 1.5 - 1e-9 <= gap <= 2.0 + 1e-9
            assert segs[0][1] >= -3 + 0.5 - 1e-9 and segs[1][0] <= 3 - 0.5 + 1e-9
        counts.add(len(pieces))
        shapes |= {o.shape for o in pieces}
        assert arena.is_feasible(layout)
    assert len(counts) > 1 and shapes == {"box", "cylinder"}


@pytest.mark.parametrize("change, where, problem", [
    ({"count_max": 0}, r"\[layout\] key 'count_max'", r"must be at least count \(1\), got 0"),
    ({"walls": {"count": 1, "x_min": 0, "x_max": 1, "gap_min": 2, "gap_max": 1}}, r"\[layout.walls\] key 'gap_max'",
     r"must be at least gap_min \(2\), got 1"),
    ({"walls": {"count": 1, "x_min": 0, "x_max": 1, "gap_min": 1, "gap_max": 2, "yaw_max": 5}},
     r"\[layout.walls\] key 'yaw_max':", "angles in config files are degrees, write 'yaw_max_deg'"),
    ({"walls": {"count": 1, "x_min": 0, "x_max": 1, "gap_min": 1, "gap_max": 2, "yaw_max_deg": 120}},
     r"\[layout.walls\] key 'yaw_max_deg'", r"must be within 0..90 deg, got 120"),
    ({"pieces": {"crate": {"shape": "cone", "size_min": [1, 1, 1], "size_max": [1, 1, 1]}}},
     r"\[layout.pieces.crate\] key 'shape'", "must be one of box, cylinder, got 'cone'"),
    ({"pieces": {"crate": {"size_min": [1, 1, 1], "size_max": [1, 1, 1], "weight": 0}}},
     r"\[layout.pieces.crate\] key 'weight'", "must be within 0.001..1000, got 0"),
    ({"pieces": {}}, r"\[layout\] key 'pieces':", "a furniture generator needs at least one piece"),
    ({"count": -1}, r"\[layout\] key 'count'", "must be within 0..500, got -1"),
    ({"generator": "spheres"}, r"\[layout\] key 'generator'", "must be one of cylinders, furniture, got 'spheres'"),
])
def test_generator_extensions_name_the_bad_key(change, where, problem):
    data = {"name": "w", "bounds": {"min": [-8, -3, 0], "max": [8, 3, 3]}, "start": {"position": [-7, 0]},
            "goals": {"g": {"position": [7, 0, 0.5], "radius": 0.8}},
            "layout": {"generator": "furniture", "count": 1, "region_min": [-5, -3], "region_max": [5, 3],
                       "pieces": {"crate": {"size_min": [0.4, 0.4, 1], "size_max": [0.8, 0.8, 2]}}}}
    data["layout"].update(change)
    with pytest.raises(ArenaError, match=f"^w.toml: {where} {problem}$"):
        parse_arena(data, "w.toml")


@pytest.mark.parametrize("name", ["rooms", "corridor", "columns", "halls", "depots", "heldout/office",
                                  "heldout/warehouse", "heldout/storeroom", "heldout/lounge"])
def test_room_families_load_and_lay_out(name):
    import numpy as np

    from tello_npe.arena import ARENA_DIR, load_arena

    arena = load_arena(ARENA_DIR / f"{name}.toml")
    for seed in range(3):
        assert arena.is_feasible(arena.sample_layout(np.random.default_rng(seed)))


def _lab_like(**obstacle):
    return {"name": "r", "bounds": {"min": [-4, -3.5, 0], "max": [4, 3.5, 4]}, "start": {"position": [-3, 0]},
            "goals": {"box": {"position": [3, 0, 0.5], "radius": 1.0}},
            "obstacles": [{"shape": "box", "position": [0.8, 1.4], "size": [0.6, 0.6, 1.8], **obstacle}]}


def test_an_obstacle_outside_the_bounds_is_refused():
    with pytest.raises(ArenaError, match=r"room.toml: \[\[obstacles\]\] #1 key 'position': .* not inside the bounds"):
        parse_arena(_lab_like(position=[0.9, 9.2]), "room.toml")
    with pytest.raises(ArenaError, match="not inside the bounds"):
        parse_arena(_lab_like(position=[-4.2, 0.0]), "room.toml")
    parse_arena(_lab_like(position=[0.0, 0.0], size=[0.2, 7.0, 2.0]), "room.toml")  # a wall across the room is fine


def test_a_misspelt_required_key_is_named_before_the_missing_one():
    data = {"name": "r", "bounds": {"min": [-4, -3.5, 0], "max": [4, 3.5, 4]}, "start": {"position": [-3, 0]},
            "goals": {"box": {"position": [3, 0, 0.5], "radius": 1.0}},
            "obstacles": [{"shape": "cylinder", "position": [0, 1], "raduis": 0.3, "height": 1.0}]}
    with pytest.raises(ArenaError,
                       match=r"room.toml: \[\[obstacles\]\] #1 unknown key 'raduis' \(did you mean 'radius'\?\)"):
        parse_arena(data, "room.toml")


def test_a_generator_region_outside_the_bounds_is_refused():
    data = {"name": "r", "bounds": {"min": [-4, -3.5, 0], "max": [4, 3.5, 4]}, "start": {"position": [-3, 0]},
            "goals": {"box": {"position": [3, 0, 0.5], "radius": 1.0}},
            "layout": {"generator": "cylinders", "count": 2, "region_min": [-2, -2], "region_max": [2, 9],
                       "radius": 0.3, "height": 1.0}}
    with pytest.raises(ArenaError, match=r"room.toml: \[layout\] key 'region_max': the region"):
        parse_arena(data, "room.toml")
