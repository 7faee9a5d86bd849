"""A simulated 2-D laser range scan (the seed's `/demo/laser/out`, ../shared/seeds/001: REFERENCE.md §2).

Pure functions, numpy-vectorised over rays x obstacles. The scan plane is horizontal at the drone's
altitude `z`; rays start at the drone's centre and stop at the first of:

- a `Cylinder` (circle of its radius) or a `Box` (its footprint, turned by its yaw) that reaches the scan
  plane (height >= z: low furniture the drone flies over is not seen, as the twin does not hit it);
- the arena's bounds (the walls of the room, `bounds_min` .. `bounds_max` in x and y; from outside them every
  ray reads 0, as from inside an obstacle);
- `max_range` (a ray that hits nothing reads `max_range`, as a LaserScan's out-of-range reading clipped).

Angles follow the body frame (x forward, y left, counter-clockwise positive, tello_npe.geometry). With
`fov_deg` 360 the `rays` angles are -pi, -pi + 2 pi / rays, ... (no ray twice); otherwise they run evenly from
-fov/2 (right) to +fov/2 (left), both ends included; one ray looks straight ahead. Ranges are metres.

Noise (optional): Gaussian `noise_std` (m) on the rays that return (hit something within range), clipped to
[0, max_range]; rays with no return keep `max_range`. `dropout` is the probability that a ray returns nothing
(reads `max_range`). Both draw from the `rng` given (no hidden state).

`geometry.ray_distances` is the scalar reference (tested equal); this is about 50-100x faster.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np


@dataclass(frozen=True)
class LaserParams:
    """What the scanner is: ray count, field of view, range and noise."""

    rays: int = 36
    fov_deg: float = 360.0
    max_range: float = 5.0
    noise_std: float = 0.0  # m, Gaussian on returning rays
    dropout: float = 0.0  # probability a ray returns nothing

    def __post_init__(self):
        if self.rays < 1:
            raise ValueError(f"LaserParams: rays must be >= 1, got {self.rays}")
        if not 0.0 < self.fov_deg <= 360.0:
            raise ValueError(f"LaserParams: fov_deg must lie in (0, 360], got {self.fov_deg}")
        if not self.max_range > 0.0:
            raise ValueError(f"LaserParams: max_range must be > 0, got {self.max_range}")
        if self.noise_std < 0.0 or not 0.0 <= self.dropout <= 1.0:
            raise ValueError(f"LaserParams: noise_std >= 0 and dropout in [0, 1], got {self.noise_std}, "
                             f"{self.dropout}")


def scan_angles(rays: int, fov_deg: float = 360.0) -> np.ndarray:
    """Body-frame angles of the rays, rad, right to left (increasing)."""
    if rays < 1:
        raise ValueError(f"scan_angles: rays must be >= 1, got {rays}")
    fov = math.radians(fov_deg)
    if fov_deg >= 360.0:
        return -math.pi + 2.0 * math.pi * np.arange(rays) / rays
    if rays == 1:
        return np.zeros(1)
    return np.linspace(-fov / 2.0, fov / 2.0, rays)


@dataclass(frozen=True)
class PackedObstacles:
    """Obstacles as arrays (what `laser_scan` reads; pack once per layout with `pack_obstacles`)."""

    cylinders: np.ndarray  # (n, 4): x, y, radius, height
    boxes: np.ndarray  # (m, 7): x, y, cos yaw, sin yaw, half size x, half size y, height


def pack_obstacles(obstacles: Iterable) -> PackedObstacles:
    """An arena layout's obstacles (Cylinder, Box) as arrays."""
    obstacles = list(obstacles)
    cyl = [(o.x, o.y, o.radius, o.height) for o in obstacles if o.shape == "cylinder"]
    box = [(o.x, o.y, math.cos(o.yaw), math.sin(o.yaw), o.size[0] / 2.0, o.size[1] / 2.0, o.size[2])
           for o in obstacles if o.shape == "box"]
    return PackedObstacles(np.array(cyl, dtype=float).reshape(-1, 4), np.array(box, dtype=float).reshape(-1, 7))


def _cylinder_ranges(ox, oy, dx, dy, c: np.ndarray) -> np.ndarray:
    """(rays, n) distance along each ray to each circle: 0 from inside, inf when missed."""
    fx, fy = ox - c[:, 0], oy - c[:, 1]  # (n,)
    cc = fx * fx + fy * fy - c[:, 2] ** 2  # > 0 outside
    b = dx[:, None] * fx + dy[:, None] * fy  # (rays, n)
    disc = b * b - cc
    hit = (disc >= 0.0) & (b < 0.0)
    t = np.where(hit, -b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    return np.where(cc <= 0.0, 0.0, t)


def _box_ranges(ox, oy, dx, dy, b: np.ndarray) -> np.ndarray:
    """(rays, m) distance along each ray to each turned rectangle (slab test): 0 from inside, inf when missed."""
    c, s = b[:, 2], b[:, 3]
    px, py = ox - b[:, 0], oy - b[:, 1]
    lx, ly = c * px + s * py, -s * px + c * py  # origin in the box's frame (m,)
    ldx = dx[:, None] * c + dy[:, None] * s  # ray direction in the box's frame (rays, m)
    ldy = -dx[:, None] * s + dy[:, None] * c
    tiny = 1e-300
    ldx = np.where(ldx == 0.0, tiny, ldx)
    ldy = np.where(ldy == 0.0, tiny, ldy)
    hx, hy = b[:, 4], b[:, 5]
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        ax1, ax2 = (-hx - lx) / ldx, (hx - lx) / ldx
        ay1, ay2 = (-hy - ly) / ldy, (hy - ly) / ldy
    near = np.maximum(np.minimum(ax1, ax2), np.minimum(ay1, ay2))
    far = np.minimum(np.maximum(ax1, ax2), np.maximum(ay1, ay2))
    hit = (near <= far) & (far >= 0.0)
    return np.where(hit, np.maximum(near, 0.0), np.inf)


def laser_scan(x: float, y: float, yaw: float, obstacles, bounds_min, bounds_max, rays: int = 36,
               fov_deg: float = 360.0, max_range: float = 5.0, z: float | None = None, noise_std: float = 0.0,
               dropout: float = 0.0, rng: np.random.Generator | None = None,
               angles: np.ndarray | None = None) -> np.ndarray:
    """Ranges (m, float64, shape (rays,)) from (x, y) with heading `yaw` along `scan_angles(rays, fov_deg)`.

    `obstacles`: Cylinders and Boxes, or a `PackedObstacles`. `z`: the scan plane's height (obstacles lower than
    it are not seen); None sees every obstacle. `angles` (body frame, rad) replaces the rays and fov when given.
    Noise and dropout need `rng`.
    """
    packed = obstacles if isinstance(obstacles, PackedObstacles) else pack_obstacles(obstacles)
    a = scan_angles(rays, fov_deg) if angles is None else np.asarray(angles, dtype=float)
    theta = yaw + a
    dx, dy = np.cos(theta), np.sin(theta)
    ox, oy = float(x), float(y)
    # the bounds: the nearest of the two walls each direction points at, from inside (0 outside)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 1e-12, (bounds_max[0] - ox) / dx, np.where(dx < -1e-12, (bounds_min[0] - ox) / dx, np.inf))
        ty = np.where(dy > 1e-12, (bounds_max[1] - oy) / dy, np.where(dy < -1e-12, (bounds_min[1] - oy) / dy, np.inf))
    best = np.minimum(np.maximum(np.minimum(tx, ty), 0.0), max_range)
    if not (bounds_min[0] <= ox <= bounds_max[0] and bounds_min[1] <= oy <= bounds_max[1]):
        best[:] = 0.0  # outside the room: in (or behind) a wall
    cyl, box = packed.cylinders, packed.boxes
    if z is not None:
        cyl, box = cyl[cyl[:, 3] >= z], box[box[:, 6] >= z]
    if len(cyl):
        best = np.minimum(best, _cylinder_ranges(ox, oy, dx, dy, cyl).min(axis=1))
    if len(box):
        best = np.minimum(best, _box_ranges(ox, oy, dx, dy, box).min(axis=1))
    if noise_std > 0.0 or dropout > 0.0:
        if rng is None:
            raise ValueError("laser_scan: noise_std or dropout needs an rng")
        returned = best < max_range
        if noise_std > 0.0:
            best = np.where(returned, np.clip(best + rng.normal(0.0, noise_std, best.shape), 0.0, max_range), best)
        if dropout > 0.0:
            best = np.where(rng.random(best.shape) < dropout, max_range, best)
    return best


def scan_with(params: LaserParams, x: float, y: float, yaw: float, obstacles, bounds_min, bounds_max,
              z: float | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
    """`laser_scan` with a `LaserParams`."""
    return laser_scan(x, y, yaw, obstacles, bounds_min, bounds_max, params.rays, params.fov_deg, params.max_range,
                      z, params.noise_std, params.dropout, rng)


def rays_per_ms(rays: int = 360, obstacles=None, repeat: int = 200) -> float:
    """Measured throughput of `laser_scan` (rays per millisecond) on a layout of 10 cylinders and 10 turned boxes."""
    import time

    from tello_npe.arena import Box, Cylinder

    if obstacles is None:
        rng = np.random.default_rng(0)
        obstacles = [Cylinder(*rng.uniform(-4, 4, 2), 0.3, 2.0) for _ in range(10)] + \
                    [Box(*rng.uniform(-4, 4, 2), (0.8, 0.4, 1.5), float(rng.uniform(-3, 3))) for _ in range(10)]
    packed = pack_obstacles(obstacles)
    lo, hi = np.array([-5.0, -5.0]), np.array([5.0, 5.0])
    t = time.perf_counter()
    for k in range(repeat):
        laser_scan(0.1 * (k % 7), 0.0, 0.01 * k, packed, lo, hi, rays=rays)
    return rays * repeat / ((time.perf_counter() - t) * 1e3)
