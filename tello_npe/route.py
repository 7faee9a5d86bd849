"""The teacher's route: a geodesic distance field to the goal, and a carrot on it (pure, numpy).

The APF teacher (tello_npe.apf) pulls straight at the goal, so a box on the line to the goal, a wall
with a door or a cup holds it in a local minimum (lab with two boxes in the way: 28% of 40 layouts,
65% timeouts). A routed teacher keeps the same field but pulls at a *carrot*: the point `lookahead`
metres down the shortest collision-free path to the goal. The path comes from a distance field on a
grid of the room: cells nearer a surface than the arena's collision clearance (plus `margin`) are
walls, cells near one cost more (so the route keeps to the middle of a gap), and every free cell holds
its cost-weighted path length to the goal. Walking downhill from the drone's cell gives the carrot.

Computed once per layout (`RouteField.build`), a lookup per step (`RouteField.carrot`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tello_npe.geometry import goal_vector

TEACHERS = ("apf", "routed")
"""The teachers a student can learn from: apf, the paper's non-expert field pulled straight at the goal; routed,
the same field pulled at `RouteField.carrot`."""



def check_teacher(teacher: str, view_deg: float | None = None, memory: bool = False) -> None:
    """Refuse a teacher that does not exist or a limit it cannot take (ValueError naming the setting):
    `memory` (the obstacles in view at the stacked frames' times) needs a view limit, and limits the plain APF
    only, since the routed teacher plans on the whole map."""
    if memory and not view_deg:
        raise ValueError("teacher_memory needs teacher_view_deg")
    if teacher not in TEACHERS:
        raise ValueError(f"teacher {teacher!r} is none of {', '.join(TEACHERS)}")
    if teacher == "routed" and memory:
        raise ValueError("teacher_memory limits the plain APF teacher; the routed one reads the map")


ROUTE_RESOLUTION = 0.15
"""m: grid cell side. Finer than the narrowest gap the generators leave (a 2 m door, 0.9 m aisles)."""
ROUTE_MARGIN = 0.1
"""m beyond the arena's collision clearance that the route keeps from every surface."""
ROUTE_COMFORT = 0.8
"""m beyond that within which a cell costs more, rising to 1 + ROUTE_PROXIMITY_COST at the margin."""
ROUTE_PROXIMITY_COST = 3.0
ROUTE_LOOKAHEAD = 1.5
"""m down the route where the carrot stands."""

_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))


def obstacle_distance(o, px: np.ndarray, py: np.ndarray, altitude: float) -> np.ndarray:
    """Horizontal distance from the points (px, py) to obstacle `o` (a box or a cylinder). One lower than
    `altitude` counts by its 3-D distance (the drone flies over low furniture, as `arena.free_space_grid`)."""
    if o.shape == "cylinder":
        h = np.maximum(np.hypot(px - o.x, py - o.y) - o.radius, 0.0)
    else:
        c, s = math.cos(o.yaw), math.sin(o.yaw)
        lx = c * (px - o.x) + s * (py - o.y)
        ly = -s * (px - o.x) + c * (py - o.y)
        h = np.hypot(np.maximum(np.abs(lx) - o.size[0] / 2, 0.0), np.maximum(np.abs(ly) - o.size[1] / 2, 0.0))
    gap = altitude - o.height
    return np.hypot(h, gap) if gap > 0 else h


def surface_distance_grid(bounds_min, bounds_max, obstacles, altitude: float, resolution: float):
    """Horizontal distance from each cell centre to the nearest obstacle (that reaches `altitude`) or wall.

    Returns (distance, xs, ys) with distance[i, j] for the point (xs[j], ys[i]).
    """
    lo, hi = bounds_min, bounds_max
    xs = np.arange(lo[0] + resolution / 2, hi[0], resolution)
    ys = np.arange(lo[1] + resolution / 2, hi[1], resolution)
    gx, gy = np.meshgrid(xs, ys)
    d = np.minimum.reduce([gx - lo[0], hi[0] - gx, gy - lo[1], hi[1] - gy])
    for o in obstacles:
        d = np.minimum(d, obstacle_distance(o, gx, gy, altitude))
    return d, xs, ys


def geodesic_distance(cost: np.ndarray, sources: np.ndarray, resolution: float,
                      max_sweeps: int = 100000) -> np.ndarray:
    """Cost-weighted shortest path length from every cell to the nearest source cell (8-connected).

    `cost` is the per-metre cost of each cell (np.inf: blocked); `sources` a boolean mask of cells at
    distance 0. A move between neighbours costs the mean of their two costs times the step's length.
    Relaxed by vectorised sweeps over all cells until nothing changes (a Bellman-Ford on the grid:
    exact, and fast enough for rooms of a few hundred cells across).
    """
    dist = np.where(sources & np.isfinite(cost), 0.0, np.inf)
    rows, cols = cost.shape
    for _ in range(max_sweeps):
        before = dist
        dist = dist.copy()
        for di, dj in _NEIGHBOURS:
            step = resolution * (math.sqrt(2.0) if di and dj else 1.0)
            # dst cells [a0:a1, b0:b1] take from their neighbour at (i + di, j + dj)
            a0, a1 = max(0, -di), rows - max(0, di)
            b0, b1 = max(0, -dj), cols - max(0, dj)
            src = before[a0 + di:a1 + di, b0 + dj:b1 + dj]
            edge = 0.5 * (cost[a0:a1, b0:b1] + cost[a0 + di:a1 + di, b0 + dj:b1 + dj]) * step
            np.minimum(dist[a0:a1, b0:b1], src + edge, out=dist[a0:a1, b0:b1])
        if np.array_equal(dist, before):
            return dist
    raise RuntimeError(f"geodesic_distance: not converged in {max_sweeps} sweeps")


@dataclass(frozen=True)
class RouteField:
    """A layout's distance field to its goal; `carrot` reads it."""

    distance: np.ndarray  # (rows, cols) path length to the goal, m (np.inf: blocked or cut off)
    xs: np.ndarray
    ys: np.ndarray
    resolution: float
    goal_xy: tuple[float, float]

    @classmethod
    def build(cls, arena, layout, altitude: float, resolution: float = ROUTE_RESOLUTION,
              margin: float = ROUTE_MARGIN) -> "RouteField":
        """The field of `layout` (every obstacle it holds) in `arena`'s room at `altitude`."""
        return cls.plan(arena.bounds_min, arena.bounds_max, arena.collision_clearance, layout.obstacles,
                        layout.goal.position[:2], layout.goal.radius, altitude, resolution, margin)

    @classmethod
    def plan(cls, bounds_min, bounds_max, clearance: float, obstacles, goal_xy, goal_radius: float,
             altitude: float, resolution: float = ROUTE_RESOLUTION, margin: float = ROUTE_MARGIN,
             unit_cost: bool = False) -> "RouteField":
        """The field to `goal_xy` round `obstacles` in the room `bounds_min`..`bounds_max`: cells nearer a surface
        than `clearance + margin` are blocked. `unit_cost`: every free cell costs 1 per metre, so the field holds
        path lengths in metres (otherwise a cell near a surface costs more, to keep the route mid-gap)."""
        surface, xs, ys = surface_distance_grid(bounds_min, bounds_max, obstacles, altitude, resolution)
        keep = clearance + margin
        cost = 1.0 + ROUTE_PROXIMITY_COST * np.clip((keep + ROUTE_COMFORT - surface) / ROUTE_COMFORT, 0.0, 1.0)
        if unit_cost:
            cost = np.ones_like(surface)
        cost = np.where(surface > keep, cost, np.inf)
        gx, gy = (float(v) for v in goal_xy[:2])
        near_goal = np.hypot(*np.meshgrid(xs - gx, ys - gy)) <= max(goal_radius, resolution)
        if not (near_goal & np.isfinite(cost)).any():  # the goal hugs a surface: take the free cells nearest it
            free = np.isfinite(cost)
            if free.any():
                d = np.where(free, np.hypot(*np.meshgrid(xs - gx, ys - gy)), np.inf)
                near_goal = d <= d.min() + resolution
        return cls(geodesic_distance(cost, near_goal, resolution), xs, ys, resolution, (gx, gy))

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        j = int(np.clip(round((x - self.xs[0]) / self.resolution), 0, len(self.xs) - 1))
        i = int(np.clip(round((y - self.ys[0]) / self.resolution), 0, len(self.ys) - 1))
        return i, j

    def path_length(self, x: float, y: float) -> float:
        """The field's value at the cell of (x, y) (np.inf where blocked)."""
        return float(self.distance[self._cell(x, y)])

    def carrot(self, xy, lookahead: float = ROUTE_LOOKAHEAD) -> tuple[float, float]:
        """The point `lookahead` m down the route from `xy` (the goal once it is nearer than that).

        From a blocked cell (the drone nearer a surface than the route keeps) the walk starts at the
        reachable cell nearest it within 1 m; with none, or with no route at all, the carrot is the goal
        (the plain APF's pull).
        """
        x, y = float(xy[0]), float(xy[1])
        gx, gy = self.goal_xy
        if math.hypot(gx - x, gy - y) <= lookahead:
            return gx, gy
        i, j = self._cell(x, y)
        rows, cols = self.distance.shape
        if not math.isfinite(self.distance[i, j]):
            r = int(math.ceil(1.0 / self.resolution))
            i0, i1, j0, j1 = max(0, i - r), min(rows, i + r + 1), max(0, j - r), min(cols, j + r + 1)
            window = self.distance[i0:i1, j0:j1]
            ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
            reach = np.where(np.isfinite(window), np.hypot(ii - i, jj - j), np.inf)
            if not np.isfinite(reach).any():
                return gx, gy
            k = np.unravel_index(int(np.argmin(reach)), reach.shape)
            i, j = i0 + int(k[0]), j0 + int(k[1])
        walked = 0.0
        while walked < lookahead:
            best, step = self.distance[i, j], None
            for di, dj in _NEIGHBOURS:
                a, b = i + di, j + dj
                if 0 <= a < rows and 0 <= b < cols and self.distance[a, b] < best:
                    best, step = self.distance[a, b], (a, b, math.hypot(di, dj) * self.resolution)
            if step is None:  # at the goal region
                break
            i, j, length = step
            walked += length
        if self.distance[i, j] == 0.0:
            return gx, gy
        return float(self.xs[j]), float(self.ys[i])


# ---------------------------------------------------------------- the policy's goal input

GOAL_INPUTS = ("goal", "route")
"""What a policy's goal input points at (its card's `goal_input`, `tello-npe train --goal-input`):

- goal: the goal itself, distance and bearing (every policy before this setting);
- route: the goal seen down the route through the room's *mapped walls* (`WallRoute`). Where the straight line
  to the goal crosses a mapped wall, the bearing is to the carrot ROUTE_LOOKAHEAD m down the route through the
  walls' doors and the distance is the route's length; elsewhere it is the goal itself, as `goal`. The planner
  knows only what a lab maps (walls, partitions, shelving rows: obstacles of kind "wall"); everything else,
  furniture, boxes, a chair moved, stays the policy's to see."""

REPLAN_DISTANCE = 0.3
"""m a live goal may move before its route is planned again (two route cells: a box carried across the room is
re-planned, mocap jitter is not)."""

WALL_KIND = "wall"
"""The obstacle kind a route plans on: an arena generator's walls and partitions, or an arena file's obstacle
written with `kind = "wall"`."""


def mapped_walls(obstacles) -> tuple:
    """The obstacles a `route` goal input plans on: those of kind WALL_KIND."""
    return tuple(o for o in obstacles if getattr(o, "kind", None) == WALL_KIND)


def check_goal_input(goal_input: str) -> None:
    """Refuse a goal input that does not exist (ValueError naming the choices)."""
    if goal_input not in GOAL_INPUTS:
        raise ValueError(f"goal_input {goal_input!r} is none of {', '.join(GOAL_INPUTS)}")


@dataclass(frozen=True)
class WallRoute:
    """The route to one goal through the mapped walls, and the goal input it gives (`goal_vector`).

    Built once per goal (`plan`: two distance fields, 5-150 ms for a 8 x 7 to 18 x 14 m room), a lookup per
    step. With no wall mapped it holds no field and gives the goal itself."""

    goal_xy: tuple[float, float]
    walls: tuple
    sight_clearance: float  # m: the straight line to the goal is open when it passes every wall by more
    altitude: float
    carrot_field: RouteField | None  # keeps mid-door (cost rises near a surface)
    length_field: RouteField | None  # path length in metres (unit cost)

    @classmethod
    def plan(cls, bounds_min, bounds_max, clearance: float, walls, goal_xy, goal_radius: float,
             altitude: float) -> "WallRoute":
        """The route to `goal_xy` through `walls` (`mapped_walls` of what is known) in the room
        `bounds_min`..`bounds_max` whose collision clearance is `clearance`."""
        walls = tuple(walls)
        gxy = (float(goal_xy[0]), float(goal_xy[1]))
        if not walls:
            return cls(gxy, walls, clearance, altitude, None, None)
        fields = [RouteField.plan(bounds_min, bounds_max, clearance, walls, gxy, goal_radius, altitude,
                                  unit_cost=unit) for unit in (False, True)]
        return cls(gxy, walls, clearance, altitude, *fields)

    def sight_blocked(self, xy) -> bool:
        """Whether the straight line from `xy` to the goal passes a mapped wall nearer than the collision
        clearance (a flying drone is farther than that from every wall, so its own end never counts)."""
        if not self.walls:
            return False
        x, y = float(xy[0]), float(xy[1])
        gx, gy = self.goal_xy
        n = max(2, int(math.hypot(gx - x, gy - y) / (ROUTE_RESOLUTION / 2)) + 1)
        t = np.linspace(0.0, 1.0, n)
        px, py = x + t * (gx - x), y + t * (gy - y)
        return any(bool((obstacle_distance(w, px, py, self.altitude) < self.sight_clearance).any())
                   for w in self.walls)

    def goal_vector(self, xy, yaw: float) -> tuple[float, float]:
        """(distance m, bearing rad) of the `route` goal input at `xy` heading `yaw`."""
        straight = goal_vector(xy, yaw, self.goal_xy)
        if self.carrot_field is None or not self.sight_blocked(xy):
            return straight
        _, bearing = goal_vector(xy, yaw, self.carrot_field.carrot(xy))
        length = self.length_field.path_length(float(xy[0]), float(xy[1]))
        return (length if math.isfinite(length) else straight[0]), bearing
