"""Schedules of the training loop: the TD/imitation mix alpha, epsilon, and teacher acting.

Pure functions of a step counter, so a resumed run continues exactly where it stopped.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AlphaSchedule:
    """alpha = min(cap, start + increment * (grad_step // interval)).

    The loss is alpha * TD + (1 - alpha) * imitation. The paper's defaults: 0.1
    rising by 0.05 every 500 gradient steps, capped at 0.9. D3QN without a
    teacher is `AlphaSchedule.constant(1.0)`.
    """

    start: float = 0.1
    increment: float = 0.05
    interval: int = 500
    cap: float = 0.9

    def __post_init__(self) -> None:
        for name in ("start", "cap"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"AlphaSchedule: {name} must be in [0, 1], got {v}")
        if self.interval < 1:
            raise ValueError(f"AlphaSchedule: interval must be >= 1, got {self.interval}")

    @classmethod
    def constant(cls, value: float) -> "AlphaSchedule":
        return cls(start=value, increment=0.0, interval=1, cap=value)

    def __call__(self, grad_step: int) -> float:
        value = self.start + self.increment * (int(grad_step) // self.interval)
        return float(min(self.cap, value) if self.increment >= 0 else max(self.cap, value))


def linear(start: float, end: float, duration: int, t: int) -> float:
    """Linear from `start` at t=0 to `end` at t=duration, constant after."""
    if duration <= 0:
        return float(end)
    frac = min(max(t / duration, 0.0), 1.0)
    return float(start + (end - start) * frac)
