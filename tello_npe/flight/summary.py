"""What a flight amounted to: outcome, duration, distance, minimum clearance. Pure functions.

The flight computes these live for its summary line; replay recomputes them
from the log (which also works for a log cut short by SIGKILL).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Iterable, Sequence

PATH_STEP = 0.02
"""Distance counts a move once the drone is this far (m) from the last counted point, so that
mocap jitter while hovering does not add up to metres."""


def path_length(positions: Iterable[Sequence[float]], step: float = PATH_STEP) -> float:
    total, last = 0.0, None
    for p in positions:
        p = (float(p[0]), float(p[1]), float(p[2]))
        if last is None:
            last = p
            continue
        d = math.dist(p, last)
        if d >= step:
            total += d
            last = p
    return total


class PathMeter:
    """Distance flown, incrementally (the same rule as `path_length`)."""

    def __init__(self, step: float = PATH_STEP):
        self.step, self.total, self._last = step, 0.0, None

    def add(self, p: Sequence[float]) -> float:
        p = (float(p[0]), float(p[1]), float(p[2]))
        if self._last is None:
            self._last = p
        else:
            d = math.dist(p, self._last)
            if d >= self.step:
                self.total += d
                self._last = p
        return self.total


def obstacles_to_json(obstacles) -> list[dict]:
    """Arena obstacles (Box, Cylinder) as plain dicts, for a log's metadata."""
    out = []
    for o in obstacles:
        d = {k: v for k, v in asdict(o).items() if k not in ("color",)}
        d["shape"] = o.shape
        out.append(d)
    return out


def obstacles_from_json(items: list[dict]):
    from tello_npe.arena import Box, Cylinder

    out = []
    for d in items or ():
        if d.get("shape") == "cylinder":
            out.append(Cylinder(float(d["x"]), float(d["y"]), float(d["radius"]), float(d["height"])))
        elif d.get("shape") == "box":
            out.append(Box(float(d["x"]), float(d["y"]), tuple(float(v) for v in d["size"]), float(d.get("yaw", 0.0)),
                           kind=str(d.get("kind", "box"))))
        else:
            raise ValueError(f"obstacle with unknown shape {d.get('shape')!r}: {d}")
    return out


def min_clearance(positions: Iterable[Sequence[float]], obstacles, body_radius: float = 0.0) -> float | None:
    """Smallest clearance along the path (None when no obstacles are known)."""
    if not obstacles:
        return None
    from tello_npe.geometry import clearance

    best = math.inf
    for p in positions:
        best = min(best, clearance((float(p[0]), float(p[1]), float(p[2])), obstacles, body_radius))
    return None if best == math.inf else best


@dataclass
class FlightSummary:
    outcome: str  # success | aborted: why | crashed: how | refused: why (a twin's collision first, with --sim)
    duration_s: float  # from the takeoff command to landed (or the end of the log)
    distance_m: float
    min_clearance_m: float | None
    log_path: str = ""
    landing: str = ""
    """How the flight came down: the Tello's confirmation ("landing confirmed by the Tello (land: ok)", "on the
    ground, said the Tello's state ..."), "crashed", "not confirmed by the Tello", or "" (it never took off)."""
    crashed: bool = False
    """A fall was seen (the supervisor's CRASHED), or the twin reports a collision."""

    def line(self) -> str:
        clear = "n/a" if self.min_clearance_m is None else f"{self.min_clearance_m:.2f} m"
        landing = f" | landing {self.landing}" if self.landing and not self.landing.startswith("landing confirmed") \
            else ""
        return (f"outcome: {self.outcome} | duration {self.duration_s:.1f} s | distance {self.distance_m:.2f} m | "
                f"min clearance {clear}{landing} | log {self.log_path}")

    def to_dict(self) -> dict:
        return asdict(self)


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100), linear between order statistics; nan for no values."""
    if not values:
        return math.nan
    s = sorted(values)
    k = (len(s) - 1) * q / 100.0
    lo, hi = math.floor(k), math.ceil(k)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)
