"""Arenas: the room, its obstacles, the start and the goals, from a TOML file.

One description serves the twin (its walls, bodies and camera scene), the
training environment (layouts drawn from a seed each episode) and the flight
(its geofence and known obstacles). World frame, z up, metres; angles in the
file are degrees and named `*_deg`.

A bad file is refused with an `ArenaError` naming the file, the key and what
is wrong, before anything flies. The schema is documented in docs/arenas.md.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Union

import numpy as np

from tello_npe.geometry import clearance as _clearance, horizontal_nearest_point
from tello_npe.tomlfile import dataclass_from_table, read_toml, within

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


@dataclass(frozen=True, kw_only=True)
class WallSpec:
    """Interior walls across the room (along y), each with one gap to fly through (`[layout.walls]`)."""

    count: int = field(metadata=within(0, 50))
    x_min: float = field(metadata=within(-500, 500, "m"))  # walls stand at x drawn in x_min..x_max,
    x_max: float = field(metadata=within(-500, 500, "m"))
    spacing: float = field(default=2.0, metadata=within(0, 100, "m"))  # at least this far apart
    gap_min: float = field(metadata=within(0.1, 20, "m"))  # m, the opening's width
    gap_max: float = field(metadata=within(0.1, 20, "m"))
    thickness: float = field(default=0.2, metadata=within(0.01, 5, "m"))
    height: float = field(default=2.5, metadata=within(0.1, 20, "m"))
    # rad (TOML `yaw_max_deg`): each wall turned by up to this either way
    yaw_max: float = field(default=0.0, metadata=within(0, 90, "deg", degrees=True))
    # m: the gap's edges keep at least this far from the region's sides
    gap_margin: float = field(default=0.0, metadata=within(0, 20, "m"))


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
#
# Each table of an arena file is a dataclass below (WallSpec is its own): its keys, types and ranges
# (`tomlfile.within`). Errors read `FILE: [TABLE] key 'KEY' ...`; the n-th [[obstacles]] table is
# `[[obstacles]] #n`, counted from 1 as in the file.

MAX_ARENA_SIZE = (100.0, 100.0, 20.0)
"""The largest room, m: the free-space grid (0.2 m cells) of a larger one takes gigabytes (4 x 4 km: 2.98 GiB)."""
_COORD = within(-500, 500, "m")  # any point of an arena, from the mocap origin
_COLOR = within(0, 1)  # RGB
_SHAPES = ("cylinder", "box")


@dataclass(frozen=True)
class _Bounds:
    min: tuple[float, float, float] = field(metadata=_COORD)
    max: tuple[float, float, float] = field(metadata=_COORD)


@dataclass(frozen=True)
class _Start:
    position: tuple[float, float] = field(metadata=_COORD)
    yaw: float = field(default=0.0, metadata=within(-180, 180, "deg", degrees=True))
    jitter: float = field(default=0.0, metadata=within(0, 5, "m"))


@dataclass(frozen=True)
class _GoalTable:
    position: tuple[float, float, float] = field(metadata=_COORD)
    radius: float = field(metadata=within(0.05, 10, "m"))
    jitter: float = field(default=0.0, metadata=within(0, 5, "m"))
    size: tuple[float, float, float] = field(default=(0.4, 0.4, 0.4), metadata=within(0.01, 5, "m"))


@dataclass(frozen=True)
class _CylinderTable:
    shape: str = field(metadata={"choices": _SHAPES})
    position: tuple[float, float] = field(metadata=_COORD)
    radius: float = field(metadata=within(0.01, 50, "m"))
    height: float = field(metadata=within(0.01, 20, "m"))
    color: tuple[float, float, float] | None = field(default=None, metadata=_COLOR)


@dataclass(frozen=True)
class _BoxTable:
    shape: str = field(metadata={"choices": _SHAPES})
    position: tuple[float, float] = field(metadata=_COORD)
    size: tuple[float, float, float] = field(metadata=within(0.01, 100, "m"))
    yaw: float = field(default=0.0, metadata=within(-180, 180, "deg", degrees=True))
    color: tuple[float, float, float] | None = field(default=None, metadata=_COLOR)
    kind: str = "box"


@dataclass(frozen=True, kw_only=True)
class _PieceTable:
    """One furniture piece; a cylinder's size is [diameter, (unused), height]."""

    shape: str = field(default="box", metadata={"choices": ("box", "cylinder")})
    weight: float = field(default=1.0, metadata=within(0.001, 1000))
    size_min: tuple[float, float, float] = field(metadata=within(0.01, 20, "m"))
    size_max: tuple[float, float, float] = field(metadata=within(0.01, 20, "m"))
    color: tuple[float, float, float] | None = field(default=None, metadata=_COLOR)


@dataclass(frozen=True, kw_only=True)
class _LayoutTable:
    generator: str = field(metadata={"choices": ("cylinders", "furniture")})
    count: int = field(metadata=within(0, 500))
    region_min: tuple[float, float] = field(metadata=_COORD)
    region_max: tuple[float, float] = field(metadata=_COORD)
    min_spacing: float = field(default=0.0, metadata=within(0, 20, "m"))
    keep_clear: float = field(default=1.0, metadata=within(0, 20, "m"))


@dataclass(frozen=True, kw_only=True)
class _CylindersLayout(_LayoutTable):
    radius: float = field(metadata=within(0.01, 10, "m"))
    height: float = field(metadata=within(0.01, 20, "m"))


@dataclass(frozen=True, kw_only=True)
class _FurnitureLayout(_LayoutTable):
    pieces: dict[str, _PieceTable]
    count_max: int | None = field(default=None, metadata=within(0, 500))
    walls: WallSpec | None = None


@dataclass(frozen=True)
class _Random:
    obstacle_jitter: float = field(default=0.0, metadata=within(0, 5, "m"))


@dataclass(frozen=True)
class _Safety:
    collision_clearance: float = field(default=0.5, metadata=within(0, 5, "m"))
    geofence_margin: float = field(default=0.3, metadata=within(0, 5, "m"))


@dataclass(frozen=True)
class _Appearance:
    floor_color: tuple[float, float, float] | None = field(default=None, metadata=_COLOR)
    wall_color: tuple[float, float, float] | None = field(default=None, metadata=_COLOR)
    obstacle_color: tuple[float, float, float] | None = field(default=None, metadata=_COLOR)


@dataclass(frozen=True)
class _ArenaFile:
    name: str
    bounds: _Bounds
    start: _Start
    goals: dict[str, _GoalTable]
    description: str = ""
    obstacles: list = field(default_factory=list)  # of tables, read by their shape
    random: _Random = field(default_factory=_Random)
    layout: dict | None = None  # read by its generator
    safety: _Safety = field(default_factory=_Safety)
    appearance: _Appearance = field(default_factory=_Appearance)


def _obstacle(item: Any, where: str, source: str) -> Obstacle:
    """One [[obstacles]] table, read as its shape's table."""
    if not isinstance(item, dict):
        raise ArenaError(f"{source}: {where}must be a table, got {item!r}")
    t = dataclass_from_table(_BoxTable if item.get("shape") == "box" else _CylinderTable, item, source, where,
                             ArenaError)
    if isinstance(t, _BoxTable):
        return Box(*t.position, t.size, t.yaw, t.color, kind=t.kind)
    return Cylinder(*t.position, t.radius, t.height, t.color)


def _generator(table: dict, source: str) -> Generator:
    """The [layout] table, read as its generator's table; the values checked against each other."""
    where = "[layout] "
    t = dataclass_from_table(_FurnitureLayout if table.get("generator") == "furniture" else _CylindersLayout,
                             table, source, where, ArenaError)
    if any(a >= b for a, b in zip(t.region_min, t.region_max)):
        raise ArenaError(f"{source}: {where}key 'region_max' must be greater than region_min on each axis, got "
                         f"{list(t.region_max)} vs {list(t.region_min)}")
    common = dict(kind=t.generator, count=t.count, region_min=t.region_min, region_max=t.region_max,
                  min_spacing=t.min_spacing, keep_clear=t.keep_clear)
    if isinstance(t, _CylindersLayout):
        return Generator(**common, radius=t.radius, height=t.height)
    if t.count_max is not None and t.count_max < t.count:
        raise ArenaError(f"{source}: {where}key 'count_max' must be at least count ({t.count}), got {t.count_max}")
    for name, p in t.pieces.items():
        if any(a > b for a, b in zip(p.size_min, p.size_max)):
            raise ArenaError(f"{source}: [layout.pieces.{name}] key 'size_max' must be at least size_min on each "
                             f"axis, got {list(p.size_max)} vs {list(p.size_min)}")
    if not t.pieces:
        raise ArenaError(f"{source}: {where}key 'pieces': a furniture generator needs at least one piece")
    w = t.walls
    if w is not None and w.x_min > w.x_max:
        raise ArenaError(f"{source}: [layout.walls] key 'x_max' must be at least x_min ({w.x_min:g}), got {w.x_max:g}")
    if w is not None and w.gap_min > w.gap_max:
        raise ArenaError(f"{source}: [layout.walls] key 'gap_max' must be at least gap_min ({w.gap_min:g}), got "
                         f"{w.gap_max:g}")
    pieces = tuple({"name": name, **asdict(p)} for name, p in t.pieces.items())
    return Generator(**common, pieces=pieces, count_max=t.count_max, walls=w)


def _xy(point) -> str:
    """[x, y] as a user wrote it (plain numbers, not numpy's reprs)."""
    return "[" + ", ".join(f"{float(v):g}" for v in point[:2]) + "]"


def _inside(point, lo, hi) -> bool:
    return all(a <= p <= b for p, a, b in zip(point, lo, hi))


def parse_arena(data: dict, source: str = "<memory>") -> Arena:
    """Build and validate an Arena from parsed TOML (`source` names it in errors)."""
    f = dataclass_from_table(_ArenaFile, data, source, "", ArenaError)
    lo, hi = np.array(f.bounds.min), np.array(f.bounds.max)
    if np.any(lo >= hi):
        raise ArenaError(f"{source}: [bounds] key 'max' must exceed min on every axis, got {list(hi)} vs {list(lo)}")
    size = " x ".join(f"{v:g}" for v in hi - lo)
    if np.any(hi - lo > MAX_ARENA_SIZE):
        raise ArenaError(f"{source}: [bounds] key 'max': the room is {size} m, larger than the largest arena, "
                         f"{' x '.join(f'{v:g}' for v in MAX_ARENA_SIZE)} m (its free-space grid would not fit in "
                         "memory)")
    if 2 * f.safety.geofence_margin >= float(np.min(hi - lo)):
        raise ArenaError(f"{source}: [safety] key 'geofence_margin' = {f.safety.geofence_margin:g} m leaves no "
                         f"geofence inside the bounds ({size} m): it must be below half the smallest side, "
                         f"{float(np.min(hi - lo)) / 2:g} m")
    if not _inside(f.start.position, lo[:2], hi[:2]):
        raise ArenaError(f"{source}: [start] key 'position': start {list(f.start.position)} is outside the bounds")
    if not f.goals:
        raise ArenaError(f"{source}: key 'goals': at least one goal is needed")
    goals: dict[str, Goal] = {}
    for name, g in f.goals.items():
        if not _inside(g.position, lo, hi):
            raise ArenaError(f"{source}: [goals.{name}] key 'position': goal {list(g.position)} is outside the bounds")
        goals[name] = Goal(name, g.position, g.radius, g.jitter, g.size)
    obstacles = [_obstacle(item, f"[[obstacles]] #{i + 1} ", source) for i, item in enumerate(f.obstacles)]
    generator = _generator(f.layout, source) if f.layout is not None else None
    if generator is not None:
        for key in ("region_min", "region_max"):
            if not _inside(getattr(generator, key), lo[:2], hi[:2]):
                raise ArenaError(f"{source}: [layout] key '{key}': the region {_xy(generator.region_min)} .. "
                                 f"{_xy(generator.region_max)} is not inside the bounds {_xy(lo)} .. {_xy(hi)}")
    for i, o in enumerate(obstacles):
        where = f"[[obstacles]] #{i + 1} key 'position'"
        if not (lo[0] < o.x < hi[0] and lo[1] < o.y < hi[1]):  # a wall may touch the room's sides; its centre is in
            raise ArenaError(f"{source}: {where}: the obstacle at {_xy((o.x, o.y))} is not inside the bounds "
                             f"{_xy(lo)} .. {_xy(hi)}: the map would lose it and the supervisor would not "
                             "keep the drone off it")
        for what, point in (("start", (*f.start.position, 0.0)),
                            *((f"goal '{k}'", v.position) for k, v in goals.items())):
            if horizontal_nearest_point(point[0], point[1], o)[2] < 0 and point[2] <= o.height:
                raise ArenaError(f"{source}: {where}: {what} at {list(point)} is inside this obstacle")
    colors = {k: v for k, v in asdict(f.appearance).items() if v is not None}
    return Arena(name=f.name, bounds_min=lo, bounds_max=hi, start_xy=f.start.position, start_yaw=f.start.yaw,
                 start_jitter=f.start.jitter, goals=goals, obstacles=tuple(obstacles),
                 obstacle_jitter=f.random.obstacle_jitter, generator=generator,
                 collision_clearance=f.safety.collision_clearance, geofence_margin=f.safety.geofence_margin,
                 description=f.description, source=source, **colors)


def arena_path(name_or_path: str | Path) -> Path:
    """The file behind a built-in name or a path."""
    p = Path(name_or_path)
    if str(name_or_path) in BUILTIN_ARENAS:
        return ARENA_DIR / f"{name_or_path}.toml"
    if p.suffix != ".toml" and not p.exists() and (ARENA_DIR / f"{p}.toml").exists():
        return ARENA_DIR / f"{p}.toml"
    return p


HELDOUT_DIR = ARENA_DIR / "heldout"


def is_held_out(name_or_path: str | Path) -> bool:
    """Whether the arena is one of the held-out families (tello_npe/arenas/heldout/), which no training uses."""
    return arena_path(name_or_path).resolve().parent == HELDOUT_DIR.resolve()


def load_arena(name_or_path: str | Path) -> Arena:
    """Load a built-in arena by name (simple, complex, lab) or any arena TOML file."""
    path = arena_path(name_or_path)
    if not path.exists():
        raise ArenaError(f"{path}: no such arena file (built-in arenas: {', '.join(BUILTIN_ARENAS)})")
    return parse_arena(read_toml(path, ArenaError), str(path))
