"""The non-expert teacher: an artificial potential field (REFERENCE §1).

It reads the true obstacle layout (never the camera), so it is cheap and
often right, and stalls in local minima: good enough to guide early
learning, not good enough to deploy. Pure functions of their inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from tello_npe.fuzzy import discretise_forward, discretise_lateral
from tello_npe.geometry import horizontal_nearest_point, nearest_obstacle, world_to_body


@dataclass(frozen=True)
class APFParams:
    attraction_gain: float = 1.0
    attraction_radius: float = 2.0  # m: proportional to the offset inside, constant outside
    attraction_far_magnitude: float = 2.0  # force magnitude beyond attraction_radius
    repulsion_gain: float = 1.0
    influence_radius: float = 5.0  # m (rho_0): obstacles farther than this exert nothing
    max_force: float = 1.0  # the summed force is clipped to this norm
    mass: float = 1.48  # kg, the authors' hector_quadrotor
    output_gain: float = 1.8  # body velocity = gain * force / mass
    min_distance: float = 0.05  # m: floor for the repulsion's 1/d terms
    safety_margin: float = 0.0  # m: repel from the obstacle inflated by this much (0 = the authors' APF)
    tangential_gain: float = 0.0  # swirl around the obstacle, as a fraction of the repulsion (0 = authors')
    view_half_angle: float | None = None  # rad: repel only from obstacles seen within ± this of the heading
    escape_side: str = "goal"  # which way the tangential term slides: see `escape_sign`


def in_view(drone_xy, yaw: float, obstacles, half_angle: float) -> frozenset[int]:
    """Indices of the obstacles whose nearest point lies within ± half_angle of the heading."""
    kept = set()
    for i, o in enumerate(obstacles):
        x, y, _ = horizontal_nearest_point(drone_xy[0], drone_xy[1], o)
        bx, by = world_to_body(x - drone_xy[0], y - drone_xy[1], yaw)
        if abs(math.atan2(by, bx)) <= half_angle:
            kept.add(i)
    return frozenset(kept)


def remembered(seen_per_step, depth: int, spacing: int) -> frozenset[int]:
    """The obstacles in view at the times of a frame stack: steps t, t - spacing, ... (depth of them).

    `seen_per_step` holds one `in_view` set per step of the episode, the newest last; steps before the
    first count as the first (the stack repeats its first frame).
    """
    if not seen_per_step:
        return frozenset()
    newest = len(seen_per_step) - 1
    known: set[int] = set()
    for j in range(depth):
        known |= seen_per_step[max(newest - j * spacing, 0)]
    return frozenset(known)


ESCAPE_SIDES = ("goal", "drone")


def escape_sign(rule: str, drone_xy, goal_xy, obstacle, ux: float, uy: float) -> float:
    """+1: slide counter-clockwise round the obstacle, -1: clockwise; (ux, uy) points from it to the drone.

    "goal" (the first teacher): towards the side the goal lies, seen from the drone. In front of a flat
    face the repulsion points straight back, so that side flips as the drone crosses the line to the
    goal, and the drone hovers there: the teacher's stall in front of the lab's first box.
    "drone": round the side of the line from the obstacle's centre to the goal that the drone is
    already on, which keeps its sign while the drone slides (left on a tie).
    """
    if rule == "goal":
        dx, dy = goal_xy[0] - drone_xy[0], goal_xy[1] - drone_xy[1]
        return 1.0 if (-uy * dx + ux * dy) >= 0.0 else -1.0
    if rule == "drone":
        gx, gy = goal_xy[0] - obstacle.x, goal_xy[1] - obstacle.y
        px, py = drone_xy[0] - obstacle.x, drone_xy[1] - obstacle.y
        # Seen from the centre, the goal lies clockwise of a drone left of the centre-to-goal line, so it
        # goes clockwise (-1): round the obstacle's left flank as the drone faces the goal (also on a tie).
        left = gx * py - gy * px >= 0.0
        return -1.0 if left else 1.0
    raise ValueError(f"APFParams.escape_side must be one of {ESCAPE_SIDES}, got {rule!r}")


def apf_force(drone_xy, goal_xy, obstacles, params: APFParams = APFParams(),
              yaw: float | None = None) -> tuple[float, float]:
    """World-frame horizontal force on the drone (`yaw` is needed only with a view limit)."""
    if params.view_half_angle is not None:
        if yaw is None:
            raise ValueError("APFParams.view_half_angle needs the drone's yaw")
        seen = in_view(drone_xy, yaw, obstacles, params.view_half_angle)
        obstacles = [o for i, o in enumerate(obstacles) if i in seen]
    dx, dy = goal_xy[0] - drone_xy[0], goal_xy[1] - drone_xy[1]
    dist = math.hypot(dx, dy)
    if dist <= params.attraction_radius:
        fx, fy = params.attraction_gain * dx, params.attraction_gain * dy
    else:
        k = params.attraction_gain * params.attraction_far_magnitude / dist
        fx, fy = k * dx, k * dy

    # Repulsion from the nearest obstacle only; distance to its surface.
    nearest, point, d = nearest_obstacle(drone_xy, obstacles)
    if point is not None and d < params.influence_radius:
        d = max(d - params.safety_margin, params.min_distance)
        rx, ry = drone_xy[0] - point[0], drone_xy[1] - point[1]
        norm = math.hypot(rx, ry)
        if norm > 1e-9:
            magnitude = params.repulsion_gain * 0.5 * (1.0 / d - 1.0 / params.influence_radius) / (d * d)
            ux, uy = rx / norm, ry / norm
            fx += magnitude * ux
            fy += magnitude * uy
            if params.tangential_gain:
                side = escape_sign(params.escape_side, drone_xy, goal_xy, nearest, ux, uy)
                fx += params.tangential_gain * magnitude * side * -uy
                fy += params.tangential_gain * magnitude * side * ux

    f = math.hypot(fx, fy)
    if f > params.max_force:
        fx, fy = fx * params.max_force / f, fy * params.max_force / f
    return fx, fy


def apf_velocity(drone_xy, yaw: float, goal_xy, obstacles,
                 params: APFParams = APFParams()) -> tuple[float, float]:
    """The teacher's continuous body-frame velocity (vx forward, vy left), m/s."""
    fx, fy = apf_force(drone_xy, goal_xy, obstacles, params, yaw)
    bx, by = world_to_body(fx, fy, yaw)
    k = params.output_gain / params.mass
    return k * bx, k * by


def apf_action(drone_xy, yaw: float, goal_xy, obstacles, max_speed: float = 1.0,
               params: APFParams = APFParams()) -> tuple[int, int]:
    """The teacher's discrete action (forward level index, lateral level index)."""
    return velocity_levels(*apf_velocity(drone_xy, yaw, goal_xy, obstacles, params), max_speed)


def velocity_levels(vx: float, vy: float, max_speed: float = 1.0) -> tuple[int, int]:
    """The level indices of a body-frame velocity (m/s): the fuzzy discretisation of each head."""
    return discretise_forward(vx, max_speed), discretise_lateral(vy, max_speed)
