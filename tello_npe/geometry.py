"""Geometry in the world frame (right-handed, z up, metres) and the body frame
(x forward along the camera, y left, z up). Pure functions, no state.

Obstacles are the arena's `Cylinder` and `Box` (vertical extrusions from the
floor), so every distance here is exact and analytic: the twin's collision
test, the APF teacher and the flight's clearance report all use these.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np


def wrap_angle(angle: float) -> float:
    """Wrap an angle in radians to [-pi, pi]."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def body_to_world(vx: float, vy: float, yaw: float) -> tuple[float, float]:
    """Rotate a body-frame horizontal vector (x forward, y left) into the world frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * vx - s * vy, s * vx + c * vy


def world_to_body(wx: float, wy: float, yaw: float) -> tuple[float, float]:
    """Rotate a world-frame horizontal vector into the body frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * wx + s * wy, -s * wx + c * wy


def goal_vector(drone_xy, yaw: float, goal_xy) -> tuple[float, float]:
    """(distance in m, bearing in rad from the body x axis, CCW positive, wrapped)."""
    dx = float(goal_xy[0]) - float(drone_xy[0])
    dy = float(goal_xy[1]) - float(drone_xy[1])
    return math.hypot(dx, dy), wrap_angle(math.atan2(dy, dx) - yaw)


def yaw_from_quaternion(qx: float, qy: float, qz: float, qw: float) -> float:
    """Yaw (rotation about world z) of a unit quaternion, z-up world."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a pure rotation about z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def _box_local(px: float, py: float, box) -> tuple[float, float]:
    """A world point in the box's own horizontal frame (centred, unrotated)."""
    return world_to_body(px - box.x, py - box.y, box.yaw)


def horizontal_nearest_point(px: float, py: float, obstacle) -> tuple[float, float, float]:
    """Nearest point of an obstacle's footprint to (px, py): (x, y, signed distance).

    The distance is negative inside the footprint (its depth of penetration).
    """
    if obstacle.shape == "cylinder":
        dx, dy = px - obstacle.x, py - obstacle.y
        r = math.hypot(dx, dy)
        if r < 1e-12:
            return obstacle.x + obstacle.radius, obstacle.y, -obstacle.radius
        k = obstacle.radius / r
        return obstacle.x + dx * k, obstacle.y + dy * k, r - obstacle.radius
    hx, hy = obstacle.size[0] / 2.0, obstacle.size[1] / 2.0
    lx, ly = _box_local(px, py, obstacle)
    cx, cy = min(max(lx, -hx), hx), min(max(ly, -hy), hy)
    if abs(lx) <= hx and abs(ly) <= hy:  # inside: nearest face
        gaps = (hx - lx, hx + lx, hy - ly, hy + ly)
        i = int(np.argmin(gaps))
        cx, cy = ((hx, ly), (-hx, ly), (lx, hy), (lx, -hy))[i]
        wx, wy = body_to_world(cx, cy, obstacle.yaw)
        return obstacle.x + wx, obstacle.y + wy, -gaps[i]
    wx, wy = body_to_world(cx, cy, obstacle.yaw)
    return obstacle.x + wx, obstacle.y + wy, math.hypot(lx - cx, ly - cy)


def distance_to_obstacle(point, obstacle) -> float:
    """Exact distance from a 3-D point to a vertical obstacle (negative inside)."""
    px, py, pz = float(point[0]), float(point[1]), float(point[2])
    _, _, horizontal = horizontal_nearest_point(px, py, obstacle)
    above = pz - obstacle.height
    below = -pz
    vertical = max(above, below)  # > 0 when outside the slab 0..height
    if horizontal <= 0.0 and vertical <= 0.0:
        return max(horizontal, vertical)
    return math.hypot(max(horizontal, 0.0), max(vertical, 0.0))


def clearance(point, obstacles: Iterable, body_radius: float = 0.0) -> float:
    """Smallest distance from a sphere of `body_radius` at `point` to any obstacle (inf if none)."""
    best = math.inf
    for obstacle in obstacles:
        best = min(best, distance_to_obstacle(point, obstacle))
    return best - body_radius


def bearing_of_nearest(point, yaw: float, obstacles: Iterable):
    """Where the obstacle nearest to a 3-D point is, seen from a drone there with heading `yaw`: (obstacle,
    bearing in rad of its footprint's nearest point from the body x axis, CCW positive; distance, as
    `distance_to_obstacle`). (None, nan, inf) when there are none. The point is taken to be outside the footprint
    (a drone's centre, which collides before it gets in).

    At a collision it says which way the drone was looking when it hit: a bearing beyond half the camera's
    horizontal field of view is an obstacle the camera could not see then.
    """
    best, distance = None, math.inf
    for obstacle in obstacles:
        d = distance_to_obstacle(point, obstacle)
        if d < distance:
            best, distance = obstacle, d
    if best is None:
        return None, math.nan, math.inf
    px, py = float(point[0]), float(point[1])
    x, y, _ = horizontal_nearest_point(px, py, best)
    if math.hypot(x - px, y - py) < 1e-9:  # on the footprint's edge: its centre gives the side
        x, y = best.x, best.y
    bx, by = world_to_body(x - px, y - py, yaw)
    return best, math.atan2(by, bx), distance


def nearest_obstacle(point_xy, obstacles: Iterable):
    """The obstacle whose footprint is nearest to a horizontal point: (obstacle, (x, y), distance).

    Returns (None, None, inf) when there are none.
    """
    px, py = float(point_xy[0]), float(point_xy[1])
    best = (None, None, math.inf)
    for obstacle in obstacles:
        x, y, d = horizontal_nearest_point(px, py, obstacle)
        if d < best[2]:
            best = (obstacle, (x, y), d)
    return best


def _ray_hits(ox: float, oy: float, dx: float, dy: float, obstacle) -> float:
    """Distance along a unit horizontal ray to an obstacle's footprint (0 from inside, inf if missed)."""
    if obstacle.shape == "cylinder":
        fx, fy = ox - obstacle.x, oy - obstacle.y
        c = fx * fx + fy * fy - obstacle.radius ** 2
        if c <= 0.0:
            return 0.0
        b = fx * dx + fy * dy
        disc = b * b - c
        if b >= 0.0 or disc < 0.0:  # pointing away, or passing by
            return math.inf
        return -b - math.sqrt(disc)
    lx, ly = _box_local(ox, oy, obstacle)
    ldx, ldy = world_to_body(dx, dy, obstacle.yaw)
    t_near, t_far = 0.0, math.inf
    for o, d, h in ((lx, ldx, obstacle.size[0] / 2.0), (ly, ldy, obstacle.size[1] / 2.0)):
        if abs(d) < 1e-12:
            if abs(o) > h:
                return math.inf
            continue
        t1, t2 = (-h - o) / d, (h - o) / d
        t_near, t_far = max(t_near, min(t1, t2)), min(t_far, max(t1, t2))
        if t_near > t_far:
            return math.inf
    return t_near


def ray_distances(point_xy, yaw: float, angles, obstacles: Iterable, bounds_min, bounds_max,
                  max_range: float) -> np.ndarray:
    """Horizontal distance from a point to the nearest obstacle or wall along body-frame directions.

    `angles` (rad, counter-clockwise from the body x axis); each distance is clipped to `max_range`.
    A training-only target (what a depth sensor at the camera would read), never an input.
    """
    ox, oy = float(point_xy[0]), float(point_xy[1])
    obstacles = list(obstacles)
    out = np.empty(len(angles))
    for i, a in enumerate(angles):
        dx, dy = math.cos(yaw + a), math.sin(yaw + a)
        best = max_range
        for axis_o, axis_d, lo, hi in ((ox, dx, bounds_min[0], bounds_max[0]), (oy, dy, bounds_min[1], bounds_max[1])):
            if axis_d > 1e-12:
                best = min(best, max(0.0, (hi - axis_o) / axis_d))
            elif axis_d < -1e-12:
                best = min(best, max(0.0, (lo - axis_o) / axis_d))
        for o in obstacles:
            best = min(best, _ray_hits(ox, oy, dx, dy, o))
        out[i] = best
    return out


def distance_to_bounds(point, bounds_min, bounds_max) -> float:
    """Distance from a point to the nearest face of the bounds box (negative outside)."""
    p = np.asarray(point, dtype=float)[: len(bounds_min)]
    return float(np.min(np.minimum(p - np.asarray(bounds_min), np.asarray(bounds_max) - p)))


class ObstacleField:
    """Obstacles packed into arrays for vectorised, exact clearance of many points.

    Same answers as `clearance` (tested), about 50x faster for a batch: the
    twin checks every physics sub-step of a control step in one call.
    """

    def __init__(self, obstacles):
        cyl = [o for o in obstacles if o.shape == "cylinder"]
        box = [o for o in obstacles if o.shape == "box"]
        self.cylinders = np.array([(o.x, o.y, o.radius, o.height) for o in cyl], dtype=float).reshape(-1, 4)
        self.boxes = np.array([(o.x, o.y, math.cos(o.yaw), math.sin(o.yaw), o.size[0] / 2, o.size[1] / 2,
                                o.size[2]) for o in box], dtype=float).reshape(-1, 7)

    def clearance(self, points, body_radius: float = 0.0) -> np.ndarray:
        """Distance from each point (n, 3) to the nearest obstacle, minus body_radius."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        x, y, z = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        best = np.full(len(p), np.inf)
        if len(self.cylinders):
            c = self.cylinders
            horizontal = np.hypot(x - c[:, 0], y - c[:, 1]) - c[:, 2]
            best = np.minimum(best, _extrusion_distance(horizontal, z, c[:, 3]))
        if len(self.boxes):
            b = self.boxes
            dx, dy = x - b[:, 0], y - b[:, 1]
            lx = np.abs(b[:, 2] * dx + b[:, 3] * dy) - b[:, 4]
            ly = np.abs(-b[:, 3] * dx + b[:, 2] * dy) - b[:, 5]
            outside = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
            horizontal = np.where((lx <= 0) & (ly <= 0), np.maximum(lx, ly), outside)
            best = np.minimum(best, _extrusion_distance(horizontal, z, b[:, 6]))
        return best - body_radius


def _extrusion_distance(horizontal: np.ndarray, z: np.ndarray, height: np.ndarray) -> np.ndarray:
    """Signed distance to a vertical extrusion 0..height of a footprint, per obstacle; min over them."""
    vertical = np.maximum(z - height, -z)
    inside = (horizontal <= 0) & (vertical <= 0)
    d = np.where(inside, np.maximum(horizontal, vertical),
                 np.hypot(np.maximum(horizontal, 0.0), np.maximum(vertical, 0.0)))
    return d.min(axis=1)


def footprint_radius(obstacle) -> float:
    """The radius (m) of the smallest circle about the obstacle's (x, y) that holds its whole footprint."""
    if obstacle.shape == "cylinder":
        return float(obstacle.radius)
    return 0.5 * math.hypot(obstacle.size[0], obstacle.size[1])


class ObstacleIndex:
    """The obstacles, with each footprint's bounding circle, to find the few that can matter near a point or
    along a path without computing an exact distance to every one. Pure: built once, then only read.

    Every answer is a superset of what can matter, in the obstacles' own order: an obstacle is left out only
    when its bounding circle (centre (x, y), `footprint_radius`) proves it farther than asked, so that an exact
    computation over the answer (the supervisor's keep-out and held-command check, `clearance`) gives the same
    result as over all obstacles, bit for bit (tests/test_flight_latency.py). The footprint lies inside its
    circle, so its signed distance from a point is at least the distance to the centre less the radius, and
    (the centre lies inside the footprint) at most the distance to the centre.

    The circles are sorted along the axis their centres spread most on: a query reads only the slab of
    centres within reach on that axis (a binary search), then bounds those few with arrays. Obstacles larger
    than `BIG` (walls) are in every slab. With `SMALL` obstacles or fewer (a room of a few boxes) the same bounds
    are taken one obstacle at a time, without arrays, which would cost more than they save there. 10,000 posts:
    about 50 us a query.
    """

    SMALL = 16
    BIG = 2.0
    """m: a footprint radius above this (a wall) puts the obstacle in every slab, so that the slabs stay narrow."""
    SLACK = 1e-9
    """m added in favour of keeping an obstacle, for the floating-point difference between the arrays' distances
    and the exact ones (1e-13 m at 500 m from the origin)."""

    def __init__(self, obstacles):
        self.obstacles = tuple(obstacles)
        obs = self.obstacles
        cx = np.array([float(o.x) for o in obs], dtype=float)
        cy = np.array([float(o.y) for o in obs], dtype=float)
        r = np.array([footprint_radius(o) for o in obs], dtype=float) + self.SLACK
        self._cx, self._cy, self._r = cx, cy, r
        self._h = np.array([float(o.height) for o in obs], dtype=float)
        self._axis = 0 if len(obs) == 0 or np.ptp(cx) >= np.ptp(cy) else 1
        along = cx if self._axis == 0 else cy
        big = r > self.BIG
        self._big = np.flatnonzero(big)
        small = np.flatnonzero(~big)
        order = np.argsort(along[small], kind="stable")
        self._order = small[order]  # the small ones' indices, by their centre on the axis
        self._along = along[self._order]
        self._reach = float(r[small].max()) if len(small) else 0.0  # the largest small footprint radius
        self._circles = tuple(zip(cx.tolist(), cy.tolist(), r.tolist()))  # for the few-obstacle queries

    def __len__(self) -> int:
        return len(self.obstacles)

    def _slab(self, lo: float, hi: float) -> np.ndarray:
        """Indices of the obstacles whose circle may reach the axis interval lo..hi (unsorted)."""
        i0 = int(np.searchsorted(self._along, lo - self._reach, "left"))
        i1 = int(np.searchsorted(self._along, hi + self._reach, "right"))
        part = self._order[i0:i1]
        return np.concatenate((part, self._big)) if len(self._big) else part

    def _pick(self, index: np.ndarray, keep: np.ndarray) -> tuple:
        obs = self.obstacles
        return tuple(obs[i] for i in np.sort(index[keep]))

    def near_point(self, px: float, py: float, distance: float) -> tuple:
        """The obstacles whose footprint may come within `distance` (m) of (px, py), horizontally."""
        if not (math.isfinite(px) and math.isfinite(py)):
            return self.obstacles
        if len(self.obstacles) <= self.SMALL:
            hypot, cut = math.hypot, distance + self.SLACK
            return tuple(o for o, (cx, cy, r) in zip(self.obstacles, self._circles)
                         if not hypot(cx - px, cy - py) - r >= cut)
        p = px if self._axis == 0 else py
        idx = self._slab(p - distance, p + distance)
        lower = np.hypot(self._cx[idx] - px, self._cy[idx] - py) - self._r[idx]
        return self._pick(idx, ~(lower >= distance + self.SLACK))

    def near_path(self, px: float, py: float, ux: float, uy: float, length: float, distance: float) -> tuple:
        """The obstacles whose footprint may come within `distance` (m) of the segment from (px, py) along the
        unit direction (ux, uy) for `length` m, horizontally."""
        if not all(map(math.isfinite, (px, py, ux, uy, length))):
            return self.obstacles
        length = max(0.0, length)
        if len(self.obstacles) <= self.SMALL:
            out, cut = [], distance + self.SLACK
            for o, (cx, cy, r) in zip(self.obstacles, self._circles):
                dx, dy = cx - px, cy - py
                t = min(max(dx * ux + dy * uy, 0.0), length)
                if not math.hypot(dx - t * ux, dy - t * uy) - r >= cut:
                    out.append(o)
            return tuple(out)
        p, u = (px, ux) if self._axis == 0 else (py, uy)
        idx = self._slab(min(p, p + u * length) - distance, max(p, p + u * length) + distance)
        dx, dy = self._cx[idx] - px, self._cy[idx] - py
        t = np.clip(dx * ux + dy * uy, 0.0, length)
        lower = np.hypot(dx - t * ux, dy - t * uy) - self._r[idx]
        return self._pick(idx, ~(lower >= distance + self.SLACK))

    def clearance(self, point, body_radius: float = 0.0) -> float:
        """`clearance(point, obstacles, body_radius)`, the same number, from the few obstacles that can be nearest."""
        px, py, pz = float(point[0]), float(point[1]), float(point[2])
        if len(self.obstacles) <= self.SMALL or not all(map(math.isfinite, (px, py, pz))):
            return clearance(point, self.obstacles, body_radius)
        p = px if self._axis == 0 else py

        def bounds(idx):
            centre = np.hypot(self._cx[idx] - px, self._cy[idx] - py)
            vertical = np.maximum(pz - self._h[idx], -pz)
            # distance_to_obstacle is at least the lower and at most the upper (the centre is in the footprint)
            return np.maximum(centre - self._r[idx], vertical), np.hypot(centre, np.maximum(vertical, 0.0))

        first = self._slab(p - 1.0, p + 1.0)  # those within a metre on the axis give a first upper bound
        if not len(first):
            first = np.arange(len(self.obstacles))
        cut = float(np.min(bounds(first)[1]))
        idx = self._slab(p - cut, p + cut)  # beyond it every lower bound exceeds the cut
        lower, _ = bounds(idx)
        return clearance(point, self._pick(idx, lower <= cut + self.SLACK), body_radius)
