"""The policy's actions and how they become Tello rc commands.

The method's action is two independent discrete heads, body-frame forward and
lateral velocity, 5 levels each (REFERENCE §1). The same functions turn an
action into a velocity in training (the twin) and in flight (rc to the drone),
so the policy sees in flight what it saw in training.

Tello rc (DESIGN.md): a = right, b = forward, c = up, d = yaw clockwise, each
-100..100. Our body frame has y to the LEFT and yaw counter-clockwise
positive, so a = -vy and d = -yaw_rate (scaled).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

LEVELS: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)  # fraction of max speed, per head
N_LEVELS = len(LEVELS)
HOVER_INDEX = LEVELS.index(0.0)


@dataclass(frozen=True)
class RcScale:
    """How fast the Tello moves per rc unit.

    Defaults follow the paper's deployment, which mapped the simulated ±1 m/s
    levels onto ±25 rc units on the real Tello (0.04 m/s per unit); the
    vertical and yaw scales are the Tello's published top rates in its normal
    mode (about 1 m/s climb, 100 deg/s yaw) over 100 units. Calibrate them for
    your drone and firmware.
    """

    speed_per_unit: float = 0.04  # m/s per rc unit, horizontal (a, b)
    vertical_per_unit: float = 0.01  # m/s per rc unit (c)
    yaw_rate_per_unit: float = math.radians(1.0)  # rad/s per rc unit (d)


def level_velocity(index: int, max_speed: float) -> float:
    """Velocity (m/s) of one head's level index."""
    if not 0 <= index < N_LEVELS:
        raise ValueError(f"action level index {index} outside 0..{N_LEVELS - 1}")
    return LEVELS[index] * max_speed


def action_to_velocity(forward_index: int, lateral_index: int, max_speed: float) -> tuple[float, float]:
    """Body-frame (vx forward, vy left) in m/s for an action pair."""
    return level_velocity(int(forward_index), max_speed), level_velocity(int(lateral_index), max_speed)


def _units(value: float, per_unit: float) -> int:
    if not math.isfinite(value):
        raise ValueError(f"non-finite velocity {value!r} cannot become an rc command")
    return int(max(-100, min(100, round(value / per_unit))))


def velocity_to_rc(vx: float, vy: float, vz: float, yaw_rate: float,
                   scale: RcScale = RcScale()) -> tuple[int, int, int, int]:
    """Body velocity (m/s, rad/s; y left, yaw CCW) to Tello rc (a right, b fwd, c up, d CW)."""
    return (
        _units(-vy, scale.speed_per_unit),
        _units(vx, scale.speed_per_unit),
        _units(vz, scale.vertical_per_unit),
        _units(-yaw_rate, scale.yaw_rate_per_unit),
    )


def rc_to_velocity(a: int, b: int, c: int, d: int, scale: RcScale = RcScale()) -> tuple[float, float, float, float]:
    """Tello rc to body velocity targets (vx forward, vy left, vz up, yaw rate CCW)."""
    clamp = lambda v: max(-100, min(100, int(v)))  # noqa: E731 - the drone clamps too
    return (
        clamp(b) * scale.speed_per_unit,
        -clamp(a) * scale.speed_per_unit,
        clamp(c) * scale.vertical_per_unit,
        -clamp(d) * scale.yaw_rate_per_unit,
    )


# Altitude and heading are not the policy's: training (sim/envs.py) and flight (tello_npe/flight/fly.py) both
# hold them with this one pair of proportional controllers, so the policy sees in flight the vertical and yaw
# behaviour it saw in training. The gains are not flight settings: a flight with other gains would fly a loop
# the policy was never trained in.
ALTITUDE_GAIN = 1.5  # 1/s: vz = gain * (altitude - z)
HEADING_GAIN = 2.0  # 1/s: yaw rate = gain * wrapped(heading - yaw)


def limit(value: float, bound: float) -> float:
    """`value` clipped to [-bound, bound] (bound >= 0; math.inf: unchanged). A NaN stays NaN, for the supervisor
    to see (min/max would turn it into a bound)."""
    if value > bound:
        return bound
    if value < -bound:
        return -bound
    return value


def body_command(forward: int, lateral: int, z: float, yaw: float, *, altitude: float, heading: float,
                 max_speed: float, max_vertical_speed: float = math.inf,
                 max_yaw_rate: float = math.inf) -> tuple[float, float, float, float]:
    """The body velocity (vx, vy, vz, yaw rate; m/s, rad/s) an action asks for at the pose (z, yaw): the levels,
    and the altitude and `heading` held, each hold capped by its limit. Training (sim/envs.py) and the flight
    (tello_npe/flight/fly.py) both command through this one function."""
    vx, vy = action_to_velocity(forward, lateral, max_speed)
    vz, yaw_rate = hold_altitude_and_heading(z, yaw, altitude, heading, max_vertical_speed, max_yaw_rate)
    return vx, vy, vz, yaw_rate


def hold_altitude_and_heading(z: float, yaw: float, altitude: float, heading: float,
                              max_vertical_speed: float = math.inf,
                              max_yaw_rate: float = math.inf) -> tuple[float, float]:
    """(vz, yaw rate) that hold `altitude` (m) and `heading` (rad), from the measured z and yaw.

    vz = ALTITUDE_GAIN * (altitude - z), yaw rate = HEADING_GAIN * (heading - yaw wrapped to [-pi, pi]), each
    clipped to its limit (m/s, rad/s; none by default: the twin applies its own in training, the flight passes
    the supervisor's caps so that the hold's own commands are not counted as clamped).
    """
    vz = ALTITUDE_GAIN * (altitude - z)
    # math.remainder is exact for small angles (no rounding through +pi and back), so training's values are kept
    yaw_rate = HEADING_GAIN * math.remainder(heading - yaw, 2 * math.pi)
    return limit(vz, max_vertical_speed), limit(yaw_rate, max_yaw_rate)
