"""How the drone answers rc commands, fitted from what a flight sent and what mocap saw.

The Tello runs its own velocity loop: an rc value is a velocity set-point,
which the drone approaches with roughly first-order lag, a little late. The
policy's levels become rc units through `RcScale` (m/s per unit), whose
defaults are the paper's mapping, not a measurement of this drone. This
module measures it. Per axis, on a grid of step `dt`:

    v[k+1] = a * v[k] + b * u[k - d] + c

with u the rc units sent (held between commands), v the body-frame velocity
from differentiated mocap positions (or yaw), d a transport delay chosen by
least squares. Then the steady-state gain is b / (1 - a) (m/s or rad/s per
unit) and the time constant tau = -dt / ln(a).

The parameters minimise the error of the model simulated from the commands
alone against the measured velocity (output error), which noise in the
differentiated mocap does not bias; R^2 is of that simulation, not of a
one-step prediction, which the lag makes look good regardless.

Pure: arrays in, numbers out. The log reading lives in `calibrate.py`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

# axis -> Tello rc channel: a right, b forward, c up, d yaw clockwise. Velocities are measured in the same
# directions (right, not our body frame's left; clockwise, not counter-clockwise), so each gain is positive.
AXES: dict[str, int] = {"lateral": 0, "forward": 1, "vertical": 2, "yaw": 3}
MIN_EXCITATION = 5.0  # rc units: an axis whose commands spread less than this says nothing about its gain
MIN_SAMPLES = 40


@dataclass(frozen=True)
class AxisFit:
    """One axis's measured response. `per_unit`: m/s per rc unit (rad/s for yaw)."""

    axis: str
    per_unit: float | None
    tau: float | None  # s
    delay: float | None  # s
    r2: float | None  # open-loop simulation of the fitted model against the measured velocity
    samples: int
    excitation: float  # rc units: standard deviation of the commands on this axis
    reason: str = ""  # why there is no fit, or what makes it doubtful

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Segment:
    """One stretch of flight: commands and poses over the same span, times in seconds.

    `rc_times` (N,), `rc` (N, 4) in Tello order (a, b, c, d); `pose_times` (M,), `positions` (M, 3) world
    metres, z up; `yaws` (M,) rad, the camera's heading (mocap yaw plus the flight's yaw offset).
    """

    rc_times: np.ndarray
    rc: np.ndarray
    pose_times: np.ndarray
    positions: np.ndarray
    yaws: np.ndarray


def grid_series(seg: Segment, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Commands held and velocities on a common grid: (u (K, 4), v (K, 4)), both in rc channel order: units
    of (a, b, c, d) and velocity (right, forward, up: m/s; clockwise: rad/s). None: the segment is too short."""
    t0 = max(float(seg.rc_times[0]), float(seg.pose_times[0])) + dt
    t1 = min(float(seg.rc_times[-1]), float(seg.pose_times[-1])) - dt
    if t1 - t0 < 3 * dt:
        return None
    grid = np.arange(t0, t1, dt)
    held = np.searchsorted(seg.rc_times, grid, side="right") - 1  # the command in force at each grid time
    u = seg.rc[held].astype(float)
    yaw = np.unwrap(seg.yaws)
    # central differences of positions interpolated a grid step either side: velocity at the grid time
    def at(times):
        p = np.stack([np.interp(times, seg.pose_times, seg.positions[:, i]) for i in range(3)], axis=1)
        return p, np.interp(times, seg.pose_times, yaw)

    p_before, yaw_before = at(grid - dt)
    p_after, yaw_after = at(grid + dt)
    v_world = (p_after - p_before) / (2 * dt)
    heading = np.interp(grid, seg.pose_times, yaw)
    c, s = np.cos(heading), np.sin(heading)  # geometry.world_to_body, over arrays (that one takes scalars)
    forward = c * v_world[:, 0] + s * v_world[:, 1]
    left = -s * v_world[:, 0] + c * v_world[:, 1]
    yaw_rate = (yaw_after - yaw_before) / (2 * dt)
    return u, np.stack([-left, forward, v_world[:, 2], -yaw_rate], axis=1)


def _filtered(pole: np.ndarray, x: np.ndarray) -> np.ndarray:
    """For each candidate pole a (P,), the filter y[k+1] = a y[k] + x[k], y[0] = 0, over x (K,): (P, K+1)."""
    out = np.zeros((len(pole), len(x) + 1))
    for k, xk in enumerate(x):
        out[:, k + 1] = pole * out[:, k] + xk
    return out


def _output_error(pole: np.ndarray, us: list[np.ndarray], vs: list[np.ndarray], delays: range):
    """Per delay d and candidate pole a: the least-squares gain b and offset c of the model simulated from
    the commands alone, and its squared error. Returns {d: (b, c, sse, targets)} with arrays over poles.

    With x[k] = u[k - d] driving v[k + 1] and the simulation started at the measured v[d],
    s[k] = a^k v[d] + b * (filtered x)[k] + c * (1 - a^k) / (1 - a) is linear in b and c once a is fixed,
    so each pole is one small linear solve. Noise in the measured v does not bias it, as it would bias a
    regression on v[k] (the one-step form). The filtered commands are the same for every delay (only the
    velocity they are compared with shifts), so they are computed once.
    """
    filtered = [_filtered(pole, u) for u in us]
    out = {}
    for d in delays:
        fu_parts, f1_parts, y_parts = [], [], []
        for u, v, fu in zip(us, vs, filtered):
            m = len(u) - d - 1  # steps simulated
            if m < 1:
                continue
            powers = pole[:, None] ** np.arange(1, m + 1)[None, :]
            fu_parts.append(fu[:, 1:m + 1])
            f1_parts.append((1.0 - powers) / (1.0 - pole[:, None]))
            y_parts.append(v[None, d + 1:d + 1 + m] - powers * v[d])
        if not fu_parts:
            continue
        fu, f1, y = (np.concatenate(r, axis=1) for r in (fu_parts, f1_parts, y_parts))
        suu, su1, s11 = (fu * fu).sum(1), (fu * f1).sum(1), (f1 * f1).sum(1)
        suy, s1y = (fu * y).sum(1), (f1 * y).sum(1)
        det = suu * s11 - su1 ** 2
        det = np.where(np.abs(det) < 1e-12, np.nan, det)
        b = (suy * s11 - s1y * su1) / det
        c = (s1y * suu - suy * su1) / det
        sse = ((y - b[:, None] * fu - c[:, None] * f1) ** 2).sum(1)
        out[d] = (b, c, np.where(np.isfinite(sse), sse, np.inf), y)
    return out


def fit_axis(axis: str, series: list[tuple[np.ndarray, np.ndarray]], dt: float, max_delay: float = 0.3) -> AxisFit:
    """Fit one axis over grid series from one or more segments (`grid_series`'s u and v columns)."""
    channel = AXES[axis]
    us = [u[:, channel] for u, _ in series]
    vs = [v[:, channel] for _, v in series]
    n = sum(len(u) for u in us)
    excitation = float(np.std(np.concatenate(us))) if n else 0.0
    none = dict(axis=axis, per_unit=None, tau=None, delay=None, r2=None, samples=n, excitation=excitation)
    if n < MIN_SAMPLES:
        return AxisFit(**none, reason=f"{n} samples, fewer than {MIN_SAMPLES}")
    if excitation < MIN_EXCITATION:
        return AxisFit(**none, reason=f"commands spread {excitation:.1f} rc units (< {MIN_EXCITATION:g}): "
                                      "this axis was hardly commanded")
    coarse = np.geomspace(0.02, 3.0, 60)  # s: from near-instant to sluggish
    delays = range(int(round(max_delay / dt)) + 1)
    best = None  # (sse, delay, b, tau, targets)
    for taus in (coarse, None):
        if taus is None:  # refine around the best time constant of the coarse search, at its delay
            taus, delays = np.linspace(best[3] * 0.9, best[3] * 1.1, 41), range(best[1], best[1] + 1)
        for d, (b, _, sse, y) in _output_error(np.exp(-dt / taus), us, vs, delays).items():
            i = int(np.argmin(sse))
            if np.isfinite(sse[i]) and (best is None or sse[i] < best[0]):
                best = (float(sse[i]), d, float(b[i]), float(taus[i]), y[i])
        if best is None:
            return AxisFit(**none, reason="segments shorter than the delay searched")
    sse, d, b, tau, y = best
    total = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - sse / total if total > 0 else None
    reason = "" if r2 is not None and r2 >= 0.5 else "the fitted model explains little of the motion (R^2 < 0.5)"
    if not reason and not coarse[0] * 1.01 < tau < coarse[-1] * 0.99:
        reason = f"time constant at the edge of the range searched ({tau:.2f} s): doubtful"
    return AxisFit(axis=axis, per_unit=b / (1.0 - math.exp(-dt / tau)), tau=tau, delay=d * dt, r2=r2,
                   samples=n, excitation=excitation, reason=reason)


def fit_rc_response(segments: list[Segment], dt: float = 0.05, max_delay: float = 0.3) -> dict[str, AxisFit]:
    """Every axis's fit over the segments (several flights together give a tighter answer)."""
    series = [s for s in (grid_series(seg, dt) for seg in segments) if s is not None]
    return {axis: fit_axis(axis, series, dt, max_delay) for axis in AXES}


def horizontal_scale(fits: dict[str, AxisFit], agree: float = 0.15) -> tuple[float | None, str]:
    """One m/s-per-unit figure for rc a and b (RcScale has one): the mean of forward and lateral, with a
    warning when they differ by more than `agree` (a fraction), or the one axis that fitted."""
    got = [f.per_unit for f in (fits["forward"], fits["lateral"]) if f.per_unit is not None and f.per_unit > 0]
    if not got:
        return None, "neither horizontal axis could be fitted"
    mean = sum(got) / len(got)
    if len(got) == 2 and abs(got[0] - got[1]) > agree * mean:
        return mean, (f"forward ({got[0]:.4f}) and lateral ({got[1]:.4f}) differ by more than "
                      f"{agree:.0%}: one rc scale serves both, check the drone")
    return mean, "" if len(got) == 2 else "only one horizontal axis fitted"
