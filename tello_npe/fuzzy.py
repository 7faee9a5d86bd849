"""Fuzzy discretisation of the teacher's continuous velocity onto action levels.

Each level a has a triangular membership centred on a. Values beyond the
outer levels saturate to them. The level of highest membership wins; on a
tie the forward head takes the smaller |a| (caution: slow down when unsure)
and the lateral head the larger |a| (commit to the side step).

REFERENCE §1 gives the authors' triangles as (a - 0.25, a, a + 0.25). With
levels 0.5 apart those triangles touch only at their feet, so at a midpoint
every membership is 0 and "highest membership" means nothing. We use the
standard fuzzy partition, half-width = the level spacing (0.5): adjacent
memberships then sum to 1, the winner is the same as the authors' everywhere
except at the midpoints, and at the midpoints the tie rules decide as they
intended.
"""

from __future__ import annotations

import numpy as np

from tello_npe.actions import LEVELS

HALF_WIDTH = 0.5  # level spacing, as fraction of max speed


def membership(v: float, level: float, half_width: float = HALF_WIDTH) -> float:
    """Triangular membership of v (fraction of max speed) in a level."""
    return max(0.0, 1.0 - abs(v - level) / half_width)


def _discretise(v: float, prefer_larger: bool) -> int:
    if v != v:  # NaN: no opinion, hold still
        return LEVELS.index(0.0)
    v = min(max(v, LEVELS[0]), LEVELS[-1])  # saturate
    best, best_index = -1.0, 0
    for i, level in enumerate(LEVELS):
        m = membership(v, level)
        if m > best + 1e-12:
            best, best_index = m, i
        elif abs(m - best) <= 1e-12:
            current = abs(LEVELS[best_index])
            if (abs(level) > current) if prefer_larger else (abs(level) < current):
                best_index = i
    return best_index


def memberships(v, max_speed: float = 1.0) -> np.ndarray:
    """Membership of velocities v (m/s, any shape) in each level: shape (..., len(LEVELS)), float32.

    The same saturated triangles as the discretisation, so each row sums to 1 and its largest entry is the
    level `discretise_*` picks (up to the tie rules at midpoints, where two levels get 0.5 each). NaN (no
    opinion) is all "hold still". The soft targets of `--imitation-targets fuzzy`.
    """
    frac = np.asarray(v, dtype=np.float64) / max_speed
    nan = np.isnan(frac)
    frac = np.clip(np.where(nan, 0.0, frac), LEVELS[0], LEVELS[-1])[..., None]
    m = np.maximum(0.0, 1.0 - np.abs(frac - np.asarray(LEVELS)) / HALF_WIDTH)
    return (m / m.sum(axis=-1, keepdims=True)).astype(np.float32)


def discretise_forward(v: float, max_speed: float = 1.0) -> int:
    """Level index for a forward velocity (m/s); ties go to the smaller |level|."""
    return _discretise(v / max_speed, prefer_larger=False)


def discretise_lateral(v: float, max_speed: float = 1.0) -> int:
    """Level index for a lateral velocity (m/s); ties go to the larger |level|."""
    return _discretise(v / max_speed, prefer_larger=True)
