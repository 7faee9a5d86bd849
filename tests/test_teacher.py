"""The fuzzy discretisation and the APF teacher (REFERENCE §1)."""

import math

import pytest
from hypothesis import given, strategies as st

from tello_npe.actions import LEVELS, RcScale, action_to_velocity, rc_to_velocity, velocity_to_rc
from tello_npe.apf import APFParams, apf_action, apf_force, apf_velocity, escape_sign
from tello_npe.arena import Box, Cylinder
from tello_npe.fuzzy import discretise_forward, discretise_lateral, membership, memberships

speeds = st.floats(-5, 5, allow_nan=False)


@given(speeds)
def test_saturation_and_nearest_level(v):
    for f in (discretise_forward, discretise_lateral):
        level = LEVELS[f(v)]
        clipped = min(max(v, -1.0), 1.0)
        assert abs(level - clipped) <= 0.25 + 1e-9  # nearest level, within half a step
    if v >= 1.0:
        assert LEVELS[discretise_forward(v)] == 1.0 and LEVELS[discretise_lateral(v)] == 1.0
    if v <= -1.0:
        assert LEVELS[discretise_forward(v)] == -1.0 and LEVELS[discretise_lateral(v)] == -1.0


@pytest.mark.parametrize("v,forward,lateral", [
    (0.25, 0.0, 0.5), (-0.25, 0.0, -0.5), (0.75, 0.5, 1.0), (-0.75, -0.5, -1.0)])
def test_ties_forward_smaller_lateral_larger(v, forward, lateral):
    assert LEVELS[discretise_forward(v)] == forward
    assert LEVELS[discretise_lateral(v)] == lateral


@given(st.floats(-0.99, 0.99).filter(lambda v: all(abs(abs(v) - m) > 1e-6 for m in (0.25, 0.75))))
def test_symmetry_away_from_ties(v):
    assert LEVELS[discretise_forward(-v)] == -LEVELS[discretise_forward(v)]
    assert LEVELS[discretise_lateral(-v)] == -LEVELS[discretise_lateral(v)]


def test_memberships_partition_unity():
    for v in (-0.8, -0.3, 0.1, 0.6):
        assert sum(membership(v, a) for a in LEVELS) == pytest.approx(1.0)


@given(st.floats(-3, 3, allow_nan=False), st.floats(0.2, 2.0))
def test_soft_memberships_sum_to_one_and_peak_at_the_discrete_level(v, max_speed):
    m = memberships(v, max_speed)
    assert m.shape == (len(LEVELS),) and m.min() >= 0.0 and m.sum() == pytest.approx(1.0, abs=1e-6)
    assert m[discretise_forward(v, max_speed)] == pytest.approx(m.max(), abs=1e-6)  # ties: either of the two
    assert m[discretise_lateral(v, max_speed)] == pytest.approx(m.max(), abs=1e-6)


def test_soft_memberships_by_hand_and_vectorised():
    m = memberships([[0.9, -0.25], [float("nan"), 7.0]])
    assert m.shape == (2, 2, 5)
    assert m[0, 0].tolist() == pytest.approx([0, 0, 0, 0.2, 0.8])  # slowing: already 0.2 "half speed"
    assert m[0, 1].tolist() == pytest.approx([0, 0.5, 0.5, 0, 0])
    assert m[1, 0].tolist() == [0, 0, 1, 0, 0] and m[1, 1].tolist() == [0, 0, 0, 0, 1]  # NaN: hold; saturated


def test_max_speed_scales_levels():
    assert LEVELS[discretise_forward(0.4, max_speed=0.5)] == 1.0
    assert action_to_velocity(4, 0, 0.5) == (0.5, -0.5)


def test_rc_signs_and_round_trip():
    # body left velocity -> negative a; CCW yaw -> negative d (DESIGN.md)
    a, b, c, d = velocity_to_rc(0.4, 0.2, 0.1, 0.5)
    assert a < 0 and b > 0 and c > 0 and d < 0
    vx, vy, vz, yr = rc_to_velocity(a, b, c, d)
    assert vx == pytest.approx(0.4) and vy == pytest.approx(0.2) and vz == pytest.approx(0.1)
    assert yr == pytest.approx(0.5, abs=RcScale().yaw_rate_per_unit)
    assert velocity_to_rc(100, 0, 0, 0)[1] == 100  # clamped
    with pytest.raises(ValueError, match="non-finite"):
        velocity_to_rc(float("nan"), 0, 0, 0)


def test_attraction_saturates_far_and_scales_near():
    far = apf_force((0, 0), (10, 0), [], APFParams(max_force=100))
    near = apf_force((0, 0), (1, 0), [], APFParams(max_force=100))
    assert far == pytest.approx((2.0, 0.0)) and near == pytest.approx((1.0, 0.0))


def test_repulsion_pushes_away_and_velocity_is_bounded():
    obstacle = Cylinder(1.0, 0.3, 0.5, 2.0)
    fx, fy = apf_force((0, 0), (5, 0), [obstacle], APFParams(max_force=100))
    assert fy < 0  # pushed away from the obstacle on the left
    vx, vy = apf_velocity((0, 0), 0.0, (5, 0), [obstacle])
    assert math.hypot(vx, vy) <= 1.8 / 1.48 + 1e-9


def test_teacher_in_body_frame():
    # Facing +y with the goal at +x: the goal is to the right (negative lateral).
    forward, lateral = apf_action((0, 0), math.pi / 2, (10, 0), [])
    assert LEVELS[forward] == 0.0 and LEVELS[lateral] == -1.0


def test_swirl_breaks_the_head_on_minimum():
    obstacle = Cylinder(1.2, 0.0, 0.5, 2.0)  # dead ahead, goal behind it
    plain = apf_velocity((0, 0), 0.0, (6, 0), [obstacle])
    swirl = apf_velocity((0, 0), 0.0, (6, 0), [obstacle], APFParams(tangential_gain=1.0, safety_margin=0.4))
    assert plain[1] == pytest.approx(0.0, abs=1e-9)  # the authors' field: no way round
    assert abs(swirl[1]) > 0.3


def test_drone_side_escape_keeps_sliding_past_a_flat_face():
    # The lab's first box dead ahead, the goal straight behind it, the drone 0.1 m left of the line.
    box = Box(0.0, 0.0, (0.6, 0.6, 1.8))
    goal = (4.0, 0.0)
    params = dict(tangential_gain=1.0, safety_margin=0.4)
    for y in (0.1, -0.1):
        drone = (-1.2, y)  # the nearest point is on the face: the repulsion points straight back
        by_goal = apf_velocity(drone, 0.0, goal, [box], APFParams(**params, escape_side="goal"))
        by_drone = apf_velocity(drone, 0.0, goal, [box], APFParams(**params, escape_side="drone"))
        assert math.copysign(1, by_goal[1]) == -math.copysign(1, y)  # back towards the line: the stall
        assert math.copysign(1, by_drone[1]) == math.copysign(1, y)  # on round the flank it is nearer
    # exactly on the line: the drone's left (counter-clockwise is +1, so the left flank is clockwise)
    assert escape_sign("drone", (-1.2, 0.0), goal, box, -1.0, 0.0) == -1.0
    assert apf_velocity((-1.2, 0.0), 0.0, goal, [box], APFParams(**params, escape_side="drone"))[1] > 0
    # a round obstacle: both rules agree off the line
    post = Cylinder(0.0, 0.0, 0.3, 2.0)
    for y in (0.2, -0.2):
        a = apf_velocity((-1.2, y), 0.0, goal, [post], APFParams(**params, escape_side="goal"))
        b = apf_velocity((-1.2, y), 0.0, goal, [post], APFParams(**params, escape_side="drone"))
        assert math.copysign(1, a[1]) == math.copysign(1, b[1]) == math.copysign(1, y)
    with pytest.raises(ValueError, match="escape_side"):
        apf_force((-1.2, 0.1), goal, [box], APFParams(**params, escape_side="left"))


def _first_reaction(params, box, goal, lateral_offset=0.15):
    """Surface distance (m) at which the teacher first leaves 'full speed, straight on' flying at a face."""
    face = box.x - box.size[0] / 2
    for i in range(400):
        x = face - 4.0 + i * 0.01
        if apf_action((x, lateral_offset), 0.0, goal, [box], 1.0, params) != (4, 2):
            return face - x
    return 0.0


def test_a_stronger_wider_field_reacts_earlier_by_sliding():
    """Gain 3, 0.2 m more margin and swirl 3 (the "wide berth" teacher, whose students flew no better: no longer a
    training setting) turn away about 1 m earlier than the shipped teacher, sideways rather than braking."""
    box, goal, clearance = Box(0.0, 0.0, (0.6, 1.0, 1.8)), (6.0, 0.0), 0.5
    shipped = APFParams(tangential_gain=1.0, safety_margin=clearance, escape_side="drone")
    wide = APFParams(tangential_gain=3.0, repulsion_gain=3.0, safety_margin=clearance + 0.2, escape_side="drone")
    assert _first_reaction(shipped, box, goal) == pytest.approx(1.5, abs=0.05)
    assert _first_reaction(wide, box, goal) == pytest.approx(2.55, abs=0.05)
    # at its first reaction it steps sideways at full speed ahead: a dodge, not a brake
    d = _first_reaction(wide, box, goal)
    forward, lateral = apf_action((-0.3 - d, 0.15), 0.0, goal, [box], 1.0, wide)
    assert LEVELS[forward] == 1.0 and LEVELS[lateral] > 0  # left: the side of the line the drone is on


def test_view_limited_teacher_ignores_what_is_behind():
    behind = Cylinder(-1.0, 0.2, 0.5, 2.0)  # close, but behind the drone facing +x
    params = APFParams(view_half_angle=math.radians(60))
    assert apf_velocity((0, 0), 0.0, (10, 0), [behind], params) == pytest.approx(apf_velocity((0, 0), 0.0, (10, 0), []))
    ahead = Cylinder(1.0, 0.2, 0.5, 2.0)
    assert apf_velocity((0, 0), 0.0, (10, 0), [ahead], params)[1] < 0  # still dodges what is in front
    with pytest.raises(ValueError, match="yaw"):
        apf_force((0, 0), (10, 0), [ahead], params)


def test_in_view_and_what_a_frame_stack_remembers():
    from tello_npe.apf import in_view, remembered

    obstacles = [Cylinder(2.0, 0.0, 0.3, 1.0), Cylinder(0.0, 2.0, 0.3, 1.0), Cylinder(-2.0, 0.0, 0.3, 1.0)]
    assert in_view((0, 0), 0.0, obstacles, math.radians(35)) == {0}  # ahead only
    assert in_view((0, 0), math.pi / 2, obstacles, math.radians(35)) == {1}  # turned left: the one on the left
    seen = [frozenset({0}), frozenset(), frozenset({1}), frozenset(), frozenset(), frozenset({2})]
    assert remembered(seen, depth=1, spacing=1) == {2}
    assert remembered(seen, depth=2, spacing=3) == {2, 1}  # steps 5 and 2
    assert remembered(seen, depth=3, spacing=2) == {2}  # steps 5, 3, 1
    assert remembered(seen, depth=4, spacing=2) == {2, 0}  # before the first step counts as the first
    assert remembered([], depth=4, spacing=3) == frozenset()


def test_memory_teacher_reacts_only_to_what_the_stack_could_show():
    """In the environment: an obstacle beside the drone that was never in view is ignored by the memory
    teacher, while the all-seeing teacher reacts to it."""
    import numpy as np

    from tello_npe.arena import load_arena
    from sim.envs import TelloNPEEnv

    arena = load_arena("lab")
    kw = dict(arena=arena, image_size=16, frame_stack=4, frame_spacing=3)
    with pytest.raises(ValueError, match="teacher_view_deg"):
        TelloNPEEnv(teacher_memory=True, **kw)
    blind = TelloNPEEnv(teacher_view_deg=35, teacher_memory=True, **kw)
    seeing = TelloNPEEnv(**kw)
    for env in (blind, seeing):
        env.reset(seed=0)
    start = blind.twin.position[:2]
    side = Cylinder(float(start[0]), float(start[1]) + 0.9, 0.3, 2.0)  # just left of the drone: never in view
    layout = blind.twin.layout
    for env in (blind, seeing):
        env.reset(seed=0, options={"layout": type(layout)(**{**layout.__dict__, "obstacles": (side,)})})
    assert blind._seen and all(not s for s in blind._seen)
    empty = TelloNPEEnv(**kw)
    empty.reset(seed=0, options={"layout": type(layout)(**{**layout.__dict__, "obstacles": ()})})
    assert np.array_equal(blind.teacher_action(), empty.teacher_action())
    assert not np.array_equal(seeing.teacher_action(), empty.teacher_action())
