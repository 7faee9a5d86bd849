"""Surprise obstacles: boxes the arena file does not have, put in the twin's layout (pure, seeded).

A real lab meets what its map lacks: a box someone left, a chair moved. The
flight rig (`fly --sim --surprise N`, sim/stack.py) adds them to the twin and
hands the supervisor only the mapped obstacles; training (`surprise` in the
recipe, sim/envs.py) adds up to that many to its episodes, so that the policy
learns to see obstacles rather than to remember where a room's boxes stand.
"""

from __future__ import annotations

SURPRISE_FOOTPRINT = (0.45, 0.55)
"""m: each side of a surprise box's footprint is drawn in this range (a moving box, a chair stack)."""
SURPRISE_HEIGHT = (1.2, 1.8)
"""m: its height; above the 1 m flight altitude, so that it must be flown round."""
SURPRISE_KEEP_CLEAR = 1.0
"""m: no surprise footprint comes nearer than this to the start or the goal (the flight can take off and land)."""
SURPRISE_SPACING = 0.3
"""m: between a surprise footprint and any other obstacle's: it does not overlap or merge with what is mapped."""
SURPRISE_CORRIDOR = 0.4
"""m either side of the straight line from start to goal: where the first half of the draws go, so that the
surprises stand in the way (a box beside the route would test nothing)."""


def surprise_layout(arena, layout, count: int, seed: int, target=None, altitude: float | None = None,
                    tries: int = 400):
    """`layout` with `count` surprise boxes appended to its obstacles, and the boxes; pure (seeded).

    Each box is drawn first near the line from the layout's start to `target` (default the layout's goal),
    then anywhere in the room, and kept only if it stays `SURPRISE_KEEP_CLEAR` from start, goal and target,
    `SURPRISE_SPACING` from every other obstacle, inside the room, and the layout stays feasible (start and
    goal clear and connected, `Arena.is_feasible`). ValueError when fewer than `count` fit.
    """
    import dataclasses
    import math

    import numpy as np

    from tello_npe.arena import DEFAULT_ALTITUDE, Box
    from tello_npe.geometry import horizontal_nearest_point

    altitude = DEFAULT_ALTITUDE if altitude is None else altitude
    if count < 0:
        raise ValueError(f"surprise count {count}: must be >= 0")
    rng = np.random.default_rng((int(seed), 0x5E2B015E))  # its own stream: the layout's draws are unchanged
    sx, sy = (float(v) for v in layout.start_xy)
    gx, gy = (float(v) for v in layout.goal.position[:2])
    tx, ty = (gx, gy) if target is None else (float(target[0]), float(target[1]))
    length = math.hypot(tx - sx, ty - sy)
    ux, uy = ((tx - sx) / length, (ty - sy) / length) if length > 1e-9 else (1.0, 0.0)
    lo, hi = arena.bounds_min, arena.bounds_max
    goals = [dataclasses.replace(layout.goal, position=(tx, ty, layout.goal.position[2]))] \
        if (tx, ty) != (gx, gy) else []
    placed: list = []
    for k in range(count):
        for attempt in range(tries):
            size = (float(rng.uniform(*SURPRISE_FOOTPRINT)), float(rng.uniform(*SURPRISE_FOOTPRINT)),
                    float(rng.uniform(*SURPRISE_HEIGHT)))
            yaw = float(rng.uniform(-math.pi, math.pi))
            r = 0.5 * math.hypot(size[0], size[1])
            margin = SURPRISE_KEEP_CLEAR + r
            if attempt < tries // 2 and length > 2 * margin:  # in the way
                along = float(rng.uniform(margin, length - margin))
                side = float(rng.uniform(-SURPRISE_CORRIDOR, SURPRISE_CORRIDOR))
                x, y = sx + along * ux - side * uy, sy + along * uy + side * ux
            else:  # anywhere in the room
                x = float(rng.uniform(lo[0] + r, hi[0] - r))
                y = float(rng.uniform(lo[1] + r, hi[1] - r))
            box = Box(x, y, size, yaw=yaw, kind="surprise")
            if not (lo[0] + r + SURPRISE_SPACING <= x <= hi[0] - r - SURPRISE_SPACING
                    and lo[1] + r + SURPRISE_SPACING <= y <= hi[1] - r - SURPRISE_SPACING):
                continue
            if any(horizontal_nearest_point(px, py, box)[2] < SURPRISE_KEEP_CLEAR
                   for px, py in ((sx, sy), (gx, gy), (tx, ty))):
                continue
            if any(horizontal_nearest_point(x, y, o)[2] < r + SURPRISE_SPACING
                   for o in (*layout.obstacles, *placed)):
                continue
            trial = dataclasses.replace(layout, obstacles=(*layout.obstacles, *placed, box))
            if not arena.is_feasible(trial, altitude) or not all(
                    arena.is_feasible(dataclasses.replace(trial, goal=g), altitude) for g in goals):
                continue
            placed.append(box)
            break
        else:
            raise ValueError(f"--surprise {count}: only {k} surprise obstacle(s) fit in arena {arena.name!r} "
                             f"(clear of start and goal by {SURPRISE_KEEP_CLEAR} m, of the other obstacles by "
                             f"{SURPRISE_SPACING} m, the goal still reachable)")
    return dataclasses.replace(layout, obstacles=(*layout.obstacles, *placed)), tuple(placed)


def flight_layout(arena, seed: int, goal: str | None = None, surprise: int = 0, target=None):
    """The layout `fly --sim --seed SEED --goal GOAL --surprise N` flies (sim/rig.py), and its surprise boxes;
    pure (seeded). Drawn from the seed at the default altitude, then N boxes near the line from the start to
    `target` (default the goal). ValueError when N do not fit."""
    import numpy as np

    from tello_npe.arena import DEFAULT_ALTITUDE

    layout = arena.sample_layout(np.random.default_rng(int(seed)), goal, DEFAULT_ALTITUDE)
    if not surprise:
        return layout, ()
    return surprise_layout(arena, layout, surprise, seed, target)
