"""Arenas: the room, its obstacles, the start and the goals, from a TOML file.

One description serves the twin (its walls, bodies and camera scene), the
training environment (layouts drawn from a seed each episode) and the flight
(its geofence and known obstacles). World frame, z up, metres; angles in the
file are degrees and named `*_deg`.

A bad file is refused with an `ArenaError` naming the file, the key and what
is wrong, before anything flies. The schema is documented in docs/arenas.md.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Union

import numpy as np

from tello_npe.geometry import clearance as _clearance, horizontal_nearest_point
from tello_npe.tomlfile import read_toml

ARENA_DIR = Path(__file__).with_name("arenas")
BUILTIN_ARENAS = ("simple", "complex", "lab")
DEFAULT_ALTITUDE = 1.0  # m; the flight settings may choose another


class ArenaError(ValueError):
    """An arena file that cannot be used; the message names file, key and problem."""


@dataclass(frozen=True)
class Cylinder:
    x: float
    y: float
    radius: float
    height: float
    color: tuple[float, float, float] | None = None
    shape: str = field(default="cylinder", init=False)


@dataclass(frozen=True)
class Box:
    x: float  # centre of the base
    y: float
    size: tuple[float, float, float]  # extents along its own x, y and z before yaw
    yaw: float = 0.0  # rad, CCW
    color: tuple[float, float, float] | None = None
    kind: str = "box"  # what it stands for (table, shelf, ...), for pictures
    shape: str = field(default="box", init=False)

    @property
    def height(self) -> float:
        return self.size[2]


Obstacle = Union[Cylinder, Box]


@dataclass(frozen=True)
class Goal:
    name: str
    position: tuple[float, float, float]
    radius: float  # reached when the horizontal distance is below this
    jitter: float = 0.0  # uniform ±m on x and y per episode
    size: tuple[float, float, float] = (0.4, 0.4, 0.4)  # the visible marker box in the twin


@dataclass(frozen=True)
class Layout:
    """One episode's concrete room: what the twin shows and the teacher knows."""

    obstacles: tuple[Obstacle, ...]
    start_xy: tuple[float, float]
    start_yaw: float
    goal: Goal


@dataclass(frozen=True)
class Generator:
    """Obstacles drawn from a seed each episode (the `[layout]` table)."""

    kind: str  # "cylinders" or "furniture"
    count: int
    region_min: tuple[float, float]
    region_max: tuple[float, float]
    min_spacing: float  # between footprints, m
    keep_clear: float  # around the start and every goal, m
    radius: float = 0.5  # cylinders
    height: float = 2.0  # cylinders
    pieces: tuple[dict, ...] = ()  # furniture catalogue: name, shape, weight, size_min, size_max, color
    count_max: int | None = None  # furniture: the count is drawn from count..count_max (clutter of random density)
    walls: "WallSpec | None" = None  # interior walls with a gap each, placed before the pieces


@dataclass(frozen=True)
class WallSpec:
    """Interior walls across the room (along y), each with one gap to fly through (`[layout.walls]`)."""

    count: int
    x_min: float  # walls stand at x drawn in x_min..x_max, at least `spacing` apart
    x_max: float
    spacing: float
    gap_min: float  # m, the opening's width
    gap_max: float
    thickness: float = 0.2
    height: float = 2.5
    yaw_max: float = 0.0  # rad: each wall turned by up to this either way
    gap_margin: float = 0.0  # m: the gap's edges keep at least this far from the region's sides


@dataclass(frozen=True)
class Arena:
    name: str
    bounds_min: np.ndarray
    bounds_max: np.ndarray
    start_xy: tuple[float, float]
    start_yaw: float
    start_jitter: float
    goals: dict[str, Goal]
    obstacles: tuple[Obstacle, ...]
    obstacle_jitter: float = 0.0
    generator: Generator | None = None
    collision_clearance: float = 0.5
    geofence_margin: float = 0.3
    floor_color: tuple[float, float, float] = (0.55, 0.55, 0.5)
    wall_color: tuple[float, float, float] = (0.8, 0.8, 0.78)
    obstacle_color: tuple[float, float, float] = (0.9, 0.9, 0.9)
    description: str = ""
    source: str = "<memory>"

    @property
    def default_goal(self) -> str:
        return next(iter(self.goals))

    def sample_layout(self, rng: np.random.Generator, goal: str | None = None,
                      altitude: float = DEFAULT_ALTITUDE, max_tries: int = 200) -> Layout:
        """Draw one episode's layout; every layout keeps start and goal reachable."""
        goal_spec = self.goal(goal)
        for _ in range(max_tries):
            sx, sy = self.start_xy
            if self.start_jitter:
                sx += rng.uniform(-self.start_jitter, self.start_jitter)
                sy += rng.uniform(-self.start_jitter, self.start_jitter)
            gx, gy, gz = goal_spec.position
            if goal_spec.jitter:
                gx += rng.uniform(-goal_spec.jitter, goal_spec.jitter)
                gy += rng.uniform(-goal_spec.jitter, goal_spec.jitter)
            g = replace(goal_spec, position=(gx, gy, gz))
            if self.generator is not None:
                obstacles = _generate(self.generator, rng, [(sx, sy), (gx, gy)])
            else:
                obstacles = tuple(_jitter(o, rng, self.obstacle_jitter) for o in self.obstacles)
            layout = Layout(obstacles, (sx, sy), self.start_yaw, g)
            if self.is_feasible(layout, altitude):
                return layout
        raise ArenaError(f"{self.source}: no feasible layout in {max_tries} draws "
                         "(start or goal blocked or unreachable); loosen [layout] or [random]")

    def goal(self, name: str | None = None) -> Goal:
        name = name or self.default_goal
        if name not in self.goals:
            raise ArenaError(f"{self.source}: no goal named {name!r} (have: {', '.join(self.goals)})")
        return self.goals[name]

    def is_feasible(self, layout: Layout, altitude: float = DEFAULT_ALTITUDE) -> bool:
        start = (*layout.start_xy, altitude)
        goal = (*layout.goal.position[:2], altitude)
        if _clearance(start, layout.obstacles) <= self.collision_clearance:
            return False
        if _clearance(goal, layout.obstacles) <= self.collision_clearance:
            return False
        return reachable(self, layout, altitude)


# ---------------------------------------------------------------- layouts

def _jitter(o: Obstacle, rng: np.random.Generator, amount: float) -> Obstacle:
    if not amount:
        return o
    dx, dy = rng.uniform(-amount, amount, size=2)
    return replace(o, x=o.x + dx, y=o.y + dy)


def _footprint_radius(o: Obstacle) -> float:
    return o.radius if o.shape == "cylinder" else 0.5 * math.hypot(o.size[0], o.size[1])


def _walls(spec: WallSpec, gen: Generator, rng: np.random.Generator) -> list[Obstacle]:
    """Walls across the region's y extent at random x, each split by one gap at a random place."""
    xs: list[float] = []
    for _ in range(50 * max(1, spec.count)):
        if len(xs) == spec.count:
            break
        x = rng.uniform(spec.x_min, spec.x_max)
        if all(abs(x - q) >= spec.spacing for q in xs):
            xs.append(x)
    y0, y1 = gen.region_min[1], gen.region_max[1]
    walls: list[Obstacle] = []
    for x in sorted(xs):
        gap = rng.uniform(spec.gap_min, spec.gap_max)
        edge = gap / 2 + spec.gap_margin
        centre = rng.uniform(y0 + edge, y1 - edge) if y1 - y0 > 2 * edge else (y0 + y1) / 2
        yaw = rng.uniform(-spec.yaw_max, spec.yaw_max) if spec.yaw_max else 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        for a, b in ((y0, centre - gap / 2), (centre + gap / 2, y1)):
            if b - a < 0.05:
                continue
            mid = (a + b) / 2  # along the wall's own axis, measured from x at y = 0 of the turned wall
            walls.append(Box(x - s * mid, c * mid, (spec.thickness, b - a, spec.height), yaw=yaw, kind="wall"))
    return walls


def _generate(gen: Generator, rng: np.random.Generator, keep_clear_points) -> tuple[Obstacle, ...]:
    """Rejection-sample the obstacles in the region, spaced and away from start/goals.

    Spacing between pieces is checked on bounding circles, which is
    conservative for boxes; against walls it is checked on the wall's footprint.
    """
    walls = _walls(gen.walls, gen, rng) if gen.walls is not None else []
    count = gen.count if gen.count_max is None else int(rng.integers(gen.count, gen.count_max + 1))
    placed: list[Obstacle] = []
    attempts = 0
    while len(placed) < count and attempts < 100 * count:
        attempts += 1
        x = rng.uniform(gen.region_min[0], gen.region_max[0])
        y = rng.uniform(gen.region_min[1], gen.region_max[1])
        if gen.kind == "cylinders":
            o: Obstacle = Cylinder(x, y, gen.radius, gen.height)
        else:
            weights = np.array([p["weight"] for p in gen.pieces], dtype=float)
            piece = gen.pieces[int(rng.choice(len(gen.pieces), p=weights / weights.sum()))]
            lo, hi = np.array(piece["size_min"]), np.array(piece["size_max"])
            size = tuple(float(v) for v in rng.uniform(lo, hi))
            if piece.get("shape", "box") == "cylinder":  # size: diameter, (unused), height
                o = Cylinder(x, y, size[0] / 2, size[2], color=piece.get("color"))
            else:
                o = Box(x, y, size, yaw=float(rng.uniform(-math.pi, math.pi)),
                        color=piece.get("color"), kind=piece["name"])
        r = _footprint_radius(o)
        if any(math.hypot(x - px, y - py) < r + gen.keep_clear for px, py in keep_clear_points):
            continue
        if any(math.hypot(x - p.x, y - p.y) < r + _footprint_radius(p) + gen.min_spacing for p in placed):
            continue
        if any(horizontal_nearest_point(x, y, w)[2] < r + gen.min_spacing for w in walls):
            continue
        placed.append(o)
    return tuple(walls + placed)


def free_space_grid(arena: Arena, obstacles, altitude: float, resolution: float = 0.2):
    """Boolean grid of horizontal cells where the drone at `altitude` is collision-free.

    Returns (free, xs, ys) with free[i, j] for (xs[j], ys[i]).
    """
    lo, hi = arena.bounds_min, arena.bounds_max
    xs = np.arange(lo[0] + resolution / 2, hi[0], resolution)
    ys = np.arange(lo[1] + resolution / 2, hi[1], resolution)
    gx, gy = np.meshgrid(xs, ys)
    margin = arena.collision_clearance
    free = np.minimum.reduce([gx - lo[0], hi[0] - gx, gy - lo[1], hi[1] - gy]) > margin
    for o in obstacles:
        vertical_gap = altitude - o.height
        if vertical_gap > margin:
            continue  # low furniture the drone passes over
        if o.shape == "cylinder":
            d = np.hypot(gx - o.x, gy - o.y) - o.radius
        else:
            c, s = math.cos(o.yaw), math.sin(o.yaw)
            lx = c * (gx - o.x) + s * (gy - o.y)
            ly = -s * (gx - o.x) + c * (gy - o.y)
            ox = np.maximum(np.abs(lx) - o.size[0] / 2, 0.0)
            oy = np.maximum(np.abs(ly) - o.size[1] / 2, 0.0)
            d = np.hypot(ox, oy)
        if vertical_gap > 0:
            d = np.hypot(d, vertical_gap)
        free &= d > margin
    return free, xs, ys


def reachable(arena: Arena, layout: Layout, altitude: float = DEFAULT_ALTITUDE,
              resolution: float = 0.2) -> bool:
    """Is there a collision-free horizontal path from the start to the goal?"""
    free, xs, ys = free_space_grid(arena, layout.obstacles, altitude, resolution)

    def cell(x, y):
        return int(np.clip(np.searchsorted(ys, y) , 0, len(ys) - 1)), \
               int(np.clip(np.searchsorted(xs, x), 0, len(xs) - 1))

    si, sj = cell(*layout.start_xy)
    gi, gj = cell(*layout.goal.position[:2])
    if not free[si, sj]:
        return False
    # Flood fill by repeated dilation inside the free mask (vectorised, no Python BFS).
    reach = np.zeros_like(free)
    reach[si, sj] = True
    while True:
        grown = reach.copy()
        grown[1:, :] |= reach[:-1, :]
        grown[:-1, :] |= reach[1:, :]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown &= free
        if grown[gi, gj]:
            return True
        if np.array_equal(grown, reach):
            return False
        reach = grown


# ---------------------------------------------------------------- loading

class _Table:
    """A TOML table that remembers where it is, so every error names its key."""

    def __init__(self, data: dict, where: str, source: str):
        self.data, self.where, self.source = data, where, source
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def fail(self, name: str, problem: str) -> ArenaError:
        return ArenaError(f"{self.source}: key '{self.key(name)}': {problem}")

    def get(self, name: str, default: Any = ..., kind=None):
        self.used.add(name)
        if name not in self.data:
            if default is ...:
                # A misspelt key is the likelier mistake: name it before calling the real one missing.
                unused = [k for k in self.data if k not in self.used]
                close = difflib.get_close_matches(name, unused, n=1, cutoff=0.6)
                if close:
                    raise self.fail(close[0], f"unknown key (did you mean '{name}'?)")
                raise self.fail(name, "missing")
            return default
        value = self.data[name]
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise self.fail(name, f"expected a number, got {value!r}")
            if not math.isfinite(value):
                raise self.fail(name, f"expected a finite number, got {value!r}")
            return float(value)
        if kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.fail(name, f"expected an integer, got {value!r}")
            return value
        if kind is str and not isinstance(value, str):
            raise self.fail(name, f"expected a string, got {value!r}")
        return value

    def number(self, name, default: Any = ..., minimum=None, positive=False):
        v = self.get(name, default, float)
        if v is None:
            return v
        if positive and v <= 0:
            raise self.fail(name, f"must be positive, got {v}")
        if minimum is not None and v < minimum:
            raise self.fail(name, f"must be at least {minimum}, got {v}")
        return v

    def vector(self, name, n, default: Any = ..., positive=False):
        v = self.get(name, default)
        if v is default and default is not ...:
            return v
        if not isinstance(v, list) or len(v) != n or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise self.fail(name, f"expected {n} numbers, got {v!r}")
        if positive and any(x <= 0 for x in v):
            raise self.fail(name, f"sizes must be positive, got {v!r}")
        return tuple(float(x) for x in v)

    def table(self, name, required=True) -> "_Table | None":
        self.used.add(name)
        if name not in self.data:
            if required:
                raise self.fail(name, "missing table")
            return None
        value = self.data[name]
        if not isinstance(value, dict):
            raise self.fail(name, "expected a table")
        return _Table(value, self.key(name), self.source)

    def done(self):
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.fail(unknown[0], f"unknown key (known here: {', '.join(sorted(self.used))})")


def _color(t: _Table, name: str, default=None):
    c = t.vector(name, 3, default)
    if c is not None and c is not default and not all(0.0 <= x <= 1.0 for x in c):
        raise t.fail(name, f"colour components must be in 0..1, got {c!r}")
    return c


def _obstacle(t: _Table) -> Obstacle:
    shape = t.get("shape", kind=str)
    color = _color(t, "color", None)
    if shape == "cylinder":
        x, y = t.vector("position", 2)
        o: Obstacle = Cylinder(x, y, t.number("radius", positive=True),
                               t.number("height", positive=True), color)
    elif shape == "box":
        x, y = t.vector("position", 2)
        size = t.vector("size", 3, positive=True)
        o = Box(x, y, size, math.radians(t.number("yaw_deg", 0.0)), color,
                kind=t.get("kind", "box", str))
    else:
        raise t.fail("shape", f"unknown shape {shape!r} (known: cylinder, box)")
    t.done()
    return o


def _generator(t: _Table) -> Generator:
    kind = t.get("generator", kind=str)
    if kind not in ("cylinders", "furniture"):
        raise t.fail("generator", f"unknown generator {kind!r} (known: cylinders, furniture)")
    gen = dict(
        kind=kind,
        count=t.get("count", kind=int),
        region_min=t.vector("region_min", 2),
        region_max=t.vector("region_max", 2),
        min_spacing=t.number("min_spacing", 0.0, minimum=0.0),
        keep_clear=t.number("keep_clear", 1.0, minimum=0.0),
    )
    if gen["count"] < 0:
        raise t.fail("count", f"must not be negative, got {gen['count']}")
    if any(a >= b for a, b in zip(gen["region_min"], gen["region_max"])):
        raise t.fail("region_max", "must be greater than region_min on each axis")
    if kind == "cylinders":
        gen["radius"] = t.number("radius", positive=True)
        gen["height"] = t.number("height", positive=True)
    else:
        count_max = t.get("count_max", None, int)
        if count_max is not None and count_max < gen["count"]:
            raise t.fail("count_max", f"must be at least count ({gen['count']}), got {count_max}")
        gen["count_max"] = count_max
        pieces_table = t.table("pieces")
        pieces = []
        for name in pieces_table.data:
            p = pieces_table.table(name)
            shape = p.get("shape", "box", str)
            if shape not in ("box", "cylinder"):
                raise p.fail("shape", f"unknown shape {shape!r} (known: box, cylinder)")
            lo = p.vector("size_min", 3, positive=True)
            hi = p.vector("size_max", 3, positive=True)
            if any(a > b for a, b in zip(lo, hi)):
                raise p.fail("size_max", "must be at least size_min on each axis")
            pieces.append(dict(name=name, shape=shape, weight=p.number("weight", 1.0, positive=True),
                               size_min=lo, size_max=hi, color=_color(p, "color", None)))
            p.done()
        if not pieces:
            raise t.fail("pieces", "a furniture generator needs at least one piece")
        gen["pieces"] = tuple(pieces)
        w = t.table("walls", required=False)
        if w is not None:
            spec = dict(count=w.get("count", kind=int), x_min=w.number("x_min"), x_max=w.number("x_max"),
                        spacing=w.number("spacing", 2.0, minimum=0.0), gap_min=w.number("gap_min", positive=True),
                        gap_max=w.number("gap_max", positive=True), thickness=w.number("thickness", 0.2, positive=True),
                        height=w.number("height", 2.5, positive=True),
                        yaw_max=math.radians(w.number("yaw_max_deg", 0.0, minimum=0.0)),
                        gap_margin=w.number("gap_margin", 0.0, minimum=0.0))
            if spec["count"] < 0:
                raise w.fail("count", f"must not be negative, got {spec['count']}")
            if spec["x_min"] > spec["x_max"]:
                raise w.fail("x_max", "must be at least x_min")
            if spec["gap_min"] > spec["gap_max"]:
                raise w.fail("gap_max", "must be at least gap_min")
            w.done()
            gen["walls"] = WallSpec(**spec)
    t.done()
    return Generator(**gen)


def _inside(point, lo, hi) -> bool:
    return all(a <= p <= b for p, a, b in zip(point, lo, hi))


def parse_arena(data: dict, source: str = "<memory>") -> Arena:
    """Build and validate an Arena from parsed TOML (`source` names it in errors)."""
    root = _Table(data, "", source)
    name = root.get("name", kind=str)
    description = root.get("description", "", str)
    b = root.table("bounds")
    lo, hi = np.array(b.vector("min", 3)), np.array(b.vector("max", 3))
    if np.any(lo >= hi):
        raise b.fail("max", f"must exceed bounds.min on every axis ({list(lo)} vs {list(hi)})")
    b.done()

    s = root.table("start")
    start_xy = s.vector("position", 2)
    start_yaw = math.radians(s.number("yaw_deg", 0.0))
    start_jitter = s.number("jitter", 0.0, minimum=0.0)
    s.done()
    if not _inside(start_xy, lo[:2], hi[:2]):
        raise s.fail("position", f"start {list(start_xy)} is outside the bounds")

    goals_table = root.table("goals")
    goals: dict[str, Goal] = {}
    for goal_name in goals_table.data:
        g = goals_table.table(goal_name)
        pos = g.vector("position", 3)
        goal = Goal(goal_name, pos, g.number("radius", positive=True),
                    g.number("jitter", 0.0, minimum=0.0),
                    g.vector("size", 3, (0.4, 0.4, 0.4), positive=True))
        g.done()
        if not _inside(pos, lo, hi):
            raise g.fail("position", f"goal {list(pos)} is outside the bounds")
        goals[goal_name] = goal
    if not goals:
        raise root.fail("goals", "at least one goal is needed")

    root.used.add("obstacles")
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise root.fail("obstacles", "expected an array of tables ([[obstacles]])")
    obstacles = []
    for i, item in enumerate(raw_obstacles):
        if not isinstance(item, dict):
            raise root.fail(f"obstacles[{i}]", "expected a table")
        obstacles.append(_obstacle(_Table(item, f"obstacles[{i}]", source)))

    r = root.table("random", required=False)
    obstacle_jitter = 0.0
    if r is not None:
        obstacle_jitter = r.number("obstacle_jitter", 0.0, minimum=0.0)
        r.done()

    lay = root.table("layout", required=False)
    generator = _generator(lay) if lay is not None else None
    if generator is not None and not (_inside(generator.region_min, lo[:2], hi[:2]) and
                                      _inside(generator.region_max, lo[:2], hi[:2])):
        raise lay.fail("region_max" if _inside(generator.region_min, lo[:2], hi[:2]) else "region_min",
                       f"the region {list(generator.region_min)} .. {list(generator.region_max)} is not inside the "
                       f"bounds {list(lo[:2])} .. {list(hi[:2])}")

    sa = root.table("safety", required=False)
    collision_clearance, geofence_margin = 0.5, 0.3
    if sa is not None:
        collision_clearance = sa.number("collision_clearance", 0.5, minimum=0.0)
        geofence_margin = sa.number("geofence_margin", 0.3, minimum=0.0)
        sa.done()

    look = root.table("appearance", required=False)
    colors = {}
    if look is not None:
        for key in ("floor_color", "wall_color", "obstacle_color"):
            c = _color(look, key, None)
            if c is not None:
                colors[key] = c
        look.done()
    root.done()

    for i, o in enumerate(obstacles):
        if not (lo[0] < o.x < hi[0] and lo[1] < o.y < hi[1]):  # a wall may touch the room's sides; its centre is in
            raise ArenaError(f"{source}: key 'obstacles[{i}].position': the obstacle at {[o.x, o.y]} is not inside "
                             f"the bounds {list(lo[:2])} .. {list(hi[:2])}: the map would lose it and the supervisor "
                             "would not keep the drone off it")
        for what, point in (("start", (*start_xy, 0.0)), *((f"goal '{k}'", v.position) for k, v in goals.items())):
            if horizontal_nearest_point(point[0], point[1], o)[2] < 0 and point[2] <= o.height:
                raise ArenaError(f"{source}: key 'obstacles[{i}]': {what} at {list(point)} is inside this obstacle")
    return Arena(name=name, bounds_min=lo, bounds_max=hi, start_xy=start_xy, start_yaw=start_yaw,
                 start_jitter=start_jitter, goals=goals, obstacles=tuple(obstacles),
                 obstacle_jitter=obstacle_jitter, generator=generator,
                 collision_clearance=collision_clearance, geofence_margin=geofence_margin,
                 description=description, source=source, **colors)


def arena_path(name_or_path: str | Path) -> Path:
    """The file behind a built-in name or a path."""
    p = Path(name_or_path)
    if str(name_or_path) in BUILTIN_ARENAS:
        return ARENA_DIR / f"{name_or_path}.toml"
    if p.suffix != ".toml" and not p.exists() and (ARENA_DIR / f"{p}.toml").exists():
        return ARENA_DIR / f"{p}.toml"
    return p


def load_arena(name_or_path: str | Path) -> Arena:
    """Load a built-in arena by name (simple, complex, lab) or any arena TOML file."""
    path = arena_path(name_or_path)
    if not path.exists():
        raise ArenaError(f"{path}: no such arena file (built-in arenas: {', '.join(BUILTIN_ARENAS)})")
    return parse_arena(read_toml(path, ArenaError), str(path))
