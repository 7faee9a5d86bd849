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


def surface_distance_grid(bounds_min, bounds_max, obstacles, altitude: float, resolution: float):
    """Horizontal distance from each cell centre to the nearest obstacle (that reaches `altitude`) or wall.

    Returns (distance, xs, ys) with distance[i, j] for the point (xs[j], ys[i]). Obstacles lower than the
    altitude count by their 3-D distance (the drone flies over low furniture, as `arena.free_space_grid`).
    """
    lo, hi = bounds_min, bounds_max
    xs = np.arange(lo[0] + resolution / 2, hi[0], resolution)
    ys = np.arange(lo[1] + resolution / 2, hi[1], resolution)
    gx, gy = np.meshgrid(xs, ys)
    d = np.minimum.reduce([gx - lo[0], hi[0] - gx, gy - lo[1], hi[1] - gy])
    for o in obstacles:
        if o.shape == "cylinder":
            h = np.maximum(np.hypot(gx - o.x, gy - o.y) - o.radius, 0.0)
        else:
            c, s = math.cos(o.yaw), math.sin(o.yaw)
            lx = c * (gx - o.x) + s * (gy - o.y)
            ly = -s * (gx - o.x) + c * (gy - o.y)
            h = np.hypot(np.maximum(np.abs(lx) - o.size[0] / 2, 0.0), np.maximum(np.abs(ly) - o.size[1] / 2, 0.0))
        gap = altitude - o.height
        if gap > 0:
            h = np.hypot(h, gap)
        d = np.minimum(d, h)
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
        surface, xs, ys = surface_distance_grid(arena.bounds_min, arena.bounds_max, layout.obstacles, altitude,
                                                resolution)
        keep = arena.collision_clearance + margin
        cost = 1.0 + ROUTE_PROXIMITY_COST * np.clip((keep + ROUTE_COMFORT - surface) / ROUTE_COMFORT, 0.0, 1.0)
        cost = np.where(surface > keep, cost, np.inf)
        gx, gy = (float(v) for v in layout.goal.position[:2])
        near_goal = np.hypot(*np.meshgrid(xs - gx, ys - gy)) <= max(layout.goal.radius, resolution)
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
