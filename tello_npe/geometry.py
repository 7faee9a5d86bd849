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
