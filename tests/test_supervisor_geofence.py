"""Property test: whatever the policy asks and wherever the drone is inside the fence, the clamped
command's predicted position never leaves the geofence."""

from __future__ import annotations

import math

from hypothesis import given, settings, strategies as st

from tello_npe.flight.supervisor import (Action, Geofence, Inputs, State, Supervisor, SupervisorConfig,
                                         predicted_position)

coord = st.floats(min_value=-20, max_value=20, allow_nan=False)
speed = st.floats(min_value=-50, max_value=50, allow_nan=False)


@st.composite
def scenario(draw):
    lo = [draw(st.floats(-10, 0)) for _ in range(3)]
    size = [draw(st.floats(1.0, 12.0)) for _ in range(3)]
    hi = [a + b for a, b in zip(lo, size)]
    margin = draw(st.floats(0.0, 0.45))
    fence = Geofence.from_bounds(lo, hi, margin)
    pos = [draw(st.floats(fence.lo[i], fence.hi[i])) for i in range(3)]
    yaw = draw(st.floats(-4 * math.pi, 4 * math.pi))
    velocity = (draw(speed), draw(speed), draw(speed), draw(speed))
    horizon = draw(st.floats(0.05, 3.0))
    return lo, hi, margin, fence, pos, yaw, velocity, horizon


@settings(max_examples=400, deadline=None)
@given(scenario())
def test_clamped_prediction_stays_inside(case):
    lo, hi, margin, fence, pos, yaw, velocity, horizon = case
    cfg = SupervisorConfig(geofence_margin=margin, prediction_horizon=horizon, max_horizontal_speed=100.0,
                           max_vertical_speed=100.0, goal_radius=0.01)
    s = Supervisor(cfg, fence)
    goal = (fence.lo[0], fence.lo[1], 0.0)
    common = dict(yaw=yaw, pose_age=0.0, video_age=0.0, state_age=0.0, battery=90.0, goal=goal)
    if math.hypot(pos[0] - goal[0], pos[1] - goal[1]) < cfg.goal_radius:
        return
    s.step(Inputs(now=0.0, position=pos, **common))
    s.step(Inputs(now=0.1, position=pos, takeoff_result="ok", **common))
    assert s.state is State.FLYING
    d = s.step(Inputs(now=0.2, position=pos, velocity=velocity, **common))
    assert d.command.action is Action.RC
    p = predicted_position(pos, yaw, d.command.velocity, horizon)
    for i in range(3):
        assert fence.lo[i] <= p[i] <= fence.hi[i], (i, p, fence)


@settings(max_examples=300, deadline=None)
@given(st.lists(coord, min_size=3, max_size=3), st.lists(speed, min_size=3, max_size=3),
       st.floats(0.05, 3.0))
def test_world_clamp_never_moves_further_out(pos, vel, horizon):
    """Even from outside the fence, the clamp only lets the drone come back, never go further."""
    fence = Geofence.from_bounds((-4, -3.5, 0), (4, 3.5, 4), 0.3)
    v, _ = fence.clamp_world_velocity(pos, vel, horizon)
    for i in range(3):
        p = pos[i] + v[i] * horizon
        assert p <= max(fence.hi[i], pos[i]) + 1e-9 and p >= min(fence.lo[i], pos[i]) - 1e-9
        if fence.lo[i] <= pos[i] <= fence.hi[i]:
            assert fence.lo[i] <= p <= fence.hi[i]
