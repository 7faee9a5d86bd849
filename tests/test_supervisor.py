"""The safety supervisor, rule by rule: pure ticks in, decisions out (no sockets, no clocks)."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from hypothesis import given, strategies as st

from tello_npe.arena import Box, Cylinder
from tello_npe.flight.supervisor import (Action, Geofence, Inputs, State, Supervisor, SupervisorConfig,
                                         SupervisorConfigError, keep_out_velocity, predicted_position)

BOUNDS_MIN, BOUNDS_MAX = (-4.0, -3.5, 0.0), (4.0, 3.5, 4.0)
CFG = SupervisorConfig()
FENCE = Geofence.from_bounds(BOUNDS_MIN, BOUNDS_MAX, CFG.geofence_margin)
GOAL = (3.0, 0.0, 0.5)


def ok(now: float, **kw) -> Inputs:
    """A healthy tick: fresh pose at the start, fresh video and state, good battery, known goal."""
    base = dict(now=now, position=(-3.0, 0.0, 1.0), yaw=0.0, pose_age=0.01, video_age=0.03, state_age=0.05,
                battery=80.0, goal=GOAL, goal_radius=1.0, velocity=(0.5, 0.0, 0.0, 0.0))
    base.update(kw)
    return Inputs(**base)


def airborne(config: SupervisorConfig = CFG, dry_run: bool = False, t0: float = 0.0) -> Supervisor:
    """A supervisor that has passed preflight and taken off (now FLYING at t0 + 0.2)."""
    s = Supervisor(config, Geofence.from_bounds(BOUNDS_MIN, BOUNDS_MAX, config.geofence_margin), dry_run=dry_run)
    d = s.step(ok(t0, position=(-3.0, 0.0, 0.05)))
    if dry_run:
        assert d.state is State.FLYING
        return s
    assert d.state is State.TAKING_OFF and d.command.action is Action.TAKEOFF
    d = s.step(ok(t0 + 0.1, position=(-3.0, 0.0, 0.6)))
    assert d.state is State.TAKING_OFF and d.command.action is Action.NONE
    d = s.step(ok(t0 + 0.2, takeoff_result="ok"))
    assert d.state is State.FLYING
    return s


# -- preflight -----------------------------------------------------------------------------------


def test_preflight_passes_and_takes_off_once():
    s = Supervisor(CFG, FENCE)
    d = s.step(ok(0.0, position=(-3.0, 0.0, 0.05)))
    assert d.state is State.TAKING_OFF and d.command.action is Action.TAKEOFF and d.changed
    d = s.step(ok(0.05, position=(-3.0, 0.0, 0.3)))
    assert d.command.action is Action.NONE  # the takeoff is in progress, nothing else is sent
    d = s.step(ok(0.1, takeoff_result="ok"))
    assert d.state is State.FLYING and d.command.action is Action.HOVER


@pytest.mark.parametrize("change, message", [
    (dict(battery=10.0), "battery 10% is below the 25% needed"),
    (dict(position=(-5.0, 0.0, 0.05)), "outside the geofence"),
    (dict(goal=(9.0, 0.0, 0.5)), "goal at (9.00, 0.00) is outside the geofence"),
    (dict(model_error="models/x.json: field 'sha256' mismatch"), "model invalid: models/x.json"),
    (dict(position=(2.5, 0.0, 0.05)), "already within the goal's radius"),
])
def test_preflight_refuses_at_once_with_a_reason(change, message):
    s = Supervisor(CFG, FENCE)
    d = s.step(ok(0.0, **change))
    assert d.state is State.LANDED and d.command.action is Action.NONE
    assert d.outcome.kind == "refused" and message in d.outcome.reason, d.outcome.reason


@pytest.mark.parametrize("change, message", [
    (dict(pose_age=None, position=None, yaw=None), "no fresh pose of the drone (last never)"),
    (dict(pose_age=0.5), "no fresh pose of the drone (last 0.50 s ago)"),
    (dict(video_age=None), "no video"),
    (dict(video_age=1.5), "no video"),
    (dict(goal=None), "goal unknown"),
    (dict(goal_age=1.5), "no fresh pose of the goal (last 1.50 s ago)"),
    (dict(battery=None, state_age=None), "no Tello state"),
])
def test_preflight_waits_then_refuses_with_a_reason(change, message):
    s = Supervisor(CFG, FENCE)
    for t in (0.0, 5.0, 9.9):
        d = s.step(ok(t, **change))
        assert d.state is State.PREFLIGHT and d.command.action is Action.NONE
        assert any(message in w for w in d.waiting), d.waiting
    d = s.step(ok(10.0, **change))
    assert d.state is State.LANDED and d.outcome.kind == "refused" and message in d.outcome.reason


def test_preflight_recovers_when_what_it_waits_for_arrives():
    s = Supervisor(CFG, FENCE)
    assert s.step(ok(0.0, video_age=None)).state is State.PREFLIGHT
    assert s.step(ok(3.0)).state is State.TAKING_OFF


def test_interrupt_before_takeoff_ends_without_flying():
    s = Supervisor(CFG, FENCE)
    s.step(ok(0.0, video_age=None))
    d = s.step(ok(0.1, video_age=None, signals=("SIGINT",)))
    assert d.state is State.LANDED and d.outcome.kind == "aborted" and "before takeoff" in d.outcome.reason


# -- staleness failsafes ---------------------------------------------------------------------------


def test_stale_pose_hovers_then_recovers_then_lost_pose_lands():
    s = airborne()
    assert s.step(ok(1.0)).command.action is Action.RC
    d = s.step(ok(1.1, pose_age=0.31))
    assert d.state is State.HOLDING and d.command.action is Action.HOVER and "pose stale" in d.reason
    d = s.step(ok(1.2, pose_age=0.02))
    assert d.state is State.FLYING and d.command.action is Action.RC
    d = s.step(ok(1.3, pose_age=1.9))
    assert d.command.action is Action.HOVER
    d = s.step(ok(1.4, pose_age=2.01))
    assert d.state is State.LANDING and d.command.action is Action.LAND and "pose lost" in d.reason
    assert d.outcome.kind == "aborted"


def test_video_stall_hovers_at_1s_and_lands_at_3s():
    s = airborne()
    assert s.step(ok(1.0, video_age=0.9)).command.action is Action.RC
    d = s.step(ok(1.1, video_age=1.05))
    assert d.state is State.HOLDING and "video stalled" in d.reason and d.command.action is Action.HOVER
    assert s.step(ok(1.2, video_age=2.9)).command.action is Action.HOVER
    d = s.step(ok(1.3, video_age=3.05))
    assert d.state is State.LANDING and "video lost" in d.reason


def test_no_tello_state_lands_and_keeps_trying():
    s = airborne()
    d = s.step(ok(1.0, state_age=1.2))
    assert d.state is State.LANDING and d.command.action is Action.LAND and "no Tello state" in d.reason
    sent = [s.step(ok(1.0 + 0.1 * k, state_age=1.2 + 0.1 * k)).command.action for k in range(1, 41)]
    assert sent.count(Action.LAND) == 4  # once a second (land_retry) until confirmed
    d = s.step(ok(6.0, landed=True))
    assert d.state is State.LANDED and d.outcome.kind == "aborted"


def test_drifting_out_of_the_fence_while_landing_spoils_a_success():
    s = airborne()
    s.step(ok(1.0, position=(2.5, 0.0, 1.0)))
    d = s.step(ok(1.6, position=(2.6, 0.0, 1.0)))
    assert d.state is State.LANDING and d.outcome.success
    d = s.step(ok(2.0, position=(3.85, 0.0, 0.6)))  # commands lost, the drone kept going
    assert any("while landing" in e for e in d.events)
    d = s.step(ok(3.0, position=(3.9, 0.0, 0.0), landed=True))
    assert d.state is State.LANDED and str(d.outcome) == "aborted: geofence breach while landing"


def _descend(s, t0: float, t1: float, tello_state: bool):
    """Ticks every 0.1 s of a landing at 0.5 m/s from 1 m (a Tello lands at about that speed); the last decision."""
    d, t = None, t0
    while t <= t1 + 1e-9:
        z = max(0.1, 1.0 - 0.5 * (t - t0))
        extra = dict(tello_height=max(0.0, z - 0.1), tello_tof=z) if tello_state else {}
        d = s.step(ok(round(t, 2), position=(-3.0, 0.0, z), **extra))
        t += 0.1
    return d


def test_landing_confirmed_by_the_tellos_own_state_after_settling():
    s = airborne()
    s.step(ok(1.0, signals=("SIGTERM",)))
    d = _descend(s, 1.1, 5.0, tello_state=True)
    assert d.state is State.LANDED and "the Tello's state" in d.reason


def test_a_low_pose_alone_is_no_landing():
    """A drone that fell also ends low: without the Tello's word (its state or the land reply) it is not landed."""
    s = airborne()
    s.step(ok(1.0, signals=("SIGTERM",)))
    assert _descend(s, 1.1, 5.0, tello_state=False).state is State.LANDING


def test_landing_gives_up_waiting_after_the_timeout():
    s = airborne()
    s.step(ok(1.0, fault="RuntimeError: boom"))
    d = s.step(ok(1.0 + CFG.landing_timeout + 0.1))
    assert d.state is State.LANDED and "landing not confirmed" in d.events


def test_non_finite_policy_output_hovers_records_and_lands_when_it_persists():
    s = airborne()
    d = s.step(ok(1.0, velocity=(math.nan, 0.0, 0.0, 0.0)))
    assert d.state is State.HOLDING and d.command.action is Action.HOVER and "non-finite" in d.reason
    assert any("non-finite" in e for e in d.events) and s.nonfinite_count == 1
    d = s.step(ok(1.1))
    assert d.state is State.FLYING
    for k in range(CFG.nonfinite_land_count - 1):
        d = s.step(ok(2.0 + 0.1 * k, velocity=(0.0, math.inf, 0.0, 0.0)))
        assert d.state is State.HOLDING
    d = s.step(ok(3.5, velocity=(0.0, 0.0, -math.inf, 0.0)))
    assert d.state is State.LANDING and "non-finite" in d.reason
    assert s.nonfinite_count == 1 + CFG.nonfinite_land_count


def test_no_new_decision_keeps_the_last_command_reclamped():
    s = airborne()
    d = s.step(ok(1.0, velocity=(0.5, 0.2, 0.0, 0.0)))
    assert d.command.velocity[:2] == pytest.approx((0.5, 0.2))
    d = s.step(ok(1.05, velocity=None))
    assert d.command.action is Action.RC and d.command.velocity[:2] == pytest.approx((0.5, 0.2))
    d = s.step(ok(1.1, velocity=None, position=(3.6, 0.0, 1.0), goal=(-3.0, 2.0, 0.5)))
    assert d.command.clamped and predicted_position((3.6, 0.0, 1.0), 0.0, d.command.velocity,
                                                    CFG.prediction_horizon)[0] <= FENCE.hi[0]


# -- goal, limits, signals ---------------------------------------------------------------------------


def test_goal_reached_hovers_then_lands_with_success():
    s = airborne()
    d = s.step(ok(1.0, position=(2.05, 0.1, 1.0)))  # horizontal distance 0.955 < radius 1.0
    assert d.state is State.HOLDING and d.reason == "goal reached" and d.command.action is Action.HOVER
    assert s.step(ok(1.3, position=(2.1, 0.1, 1.0))).command.action is Action.HOVER
    d = s.step(ok(1.0 + CFG.goal_hold, position=(2.1, 0.1, 1.0)))
    assert d.state is State.LANDING and d.command.action is Action.LAND and d.outcome.success
    d = s.step(ok(3.0, landed=True))
    assert d.state is State.LANDED and d.outcome.success and str(d.outcome) == "success"


def test_goal_is_horizontal_only():
    s = airborne()
    d = s.step(ok(1.0, position=(3.0, 0.0, 3.0)))  # right above the goal, 2.5 m higher
    assert d.reason == "goal reached"


def test_flight_time_limit_lands():
    s = airborne()
    assert s.step(ok(CFG.max_flight_time - 0.1)).state is State.FLYING
    d = s.step(ok(CFG.max_flight_time + 0.01))
    assert d.state is State.LANDING and "flight time limit" in d.reason


def test_low_battery_in_flight_lands():
    s = airborne()
    assert s.step(ok(1.0, battery=13.0)).state is State.FLYING
    d = s.step(ok(1.1, battery=11.0))
    assert d.state is State.LANDING and "battery low" in d.reason


@pytest.mark.parametrize("signal", ["SIGINT", "SIGTERM"])
def test_first_signal_lands_second_cuts_the_motors(signal):
    s = airborne()
    d = s.step(ok(1.0, signals=(signal,)))
    assert d.state is State.LANDING and d.command.action is Action.LAND and signal in d.reason
    d = s.step(ok(1.1, signals=(signal,)))
    assert d.state is State.LANDING
    d = s.step(ok(1.2, signals=(signal, "SIGINT")))
    assert d.state is State.EMERGENCY and d.command.action is Action.EMERGENCY
    assert d.outcome.kind == "aborted" and "emergency" in d.outcome.reason
    assert s.step(ok(1.3, signals=(signal, "SIGINT"))).command.action is Action.EMERGENCY


def test_two_signals_at_once_while_taking_off_cut_the_motors():
    s = Supervisor(CFG, FENCE)
    s.step(ok(0.0, position=(-3.0, 0.0, 0.05)))
    assert s.step(ok(0.1, signals=("SIGINT", "SIGINT"))).state is State.EMERGENCY


def test_exception_lands():
    s = airborne()
    d = s.step(ok(1.0, fault="ValueError: bad frame"))
    assert d.state is State.LANDING and d.reason == "exception: ValueError: bad frame"


def test_takeoff_failure_and_timeout_land():
    s = Supervisor(CFG, FENCE)
    s.step(ok(0.0, position=(-3.0, 0.0, 0.05)))
    d = s.step(ok(0.5, takeoff_result="error Motor stop"))
    assert d.state is State.LANDING and "takeoff failed: error Motor stop" in d.reason
    s = Supervisor(CFG, FENCE)
    s.step(ok(0.0))
    d = s.step(ok(CFG.takeoff_timeout + 0.1))
    assert d.state is State.LANDING and "takeoff not confirmed" in d.reason


# -- geofence ------------------------------------------------------------------------------------------


def test_command_toward_a_wall_is_clamped_and_slides_along_it():
    s = airborne()
    # 0.2 m from the fence's +x face, heading +x (yaw 0), asking 0.8 m/s forward and 0.5 left
    d = s.step(ok(1.0, position=(3.5, -2.0, 1.0), velocity=(0.8, 0.5, 0.0, 0.0), goal=(-3.0, 3.0, 0.5)))
    assert d.command.action is Action.RC and d.command.clamped and d.command.fenced
    assert d.events == ("geofence clamp",)
    vx, vy = d.command.velocity[:2]
    assert vx == pytest.approx((FENCE.hi[0] - 3.5) / CFG.prediction_horizon, abs=1e-6)
    assert vy == pytest.approx(0.5)  # the lateral part is untouched


def test_clamp_works_in_the_world_frame_whatever_the_heading():
    s = airborne()
    # facing -y (yaw -90 deg): "forward" is toward the -y wall
    d = s.step(ok(1.0, position=(0.0, -3.0, 1.0), yaw=-math.pi / 2, velocity=(1.0, 0.0, 0.0, 0.0)))
    p = predicted_position((0.0, -3.0, 1.0), -math.pi / 2, d.command.velocity, CFG.prediction_horizon)
    assert d.command.clamped and p[1] >= FENCE.lo[1]


# -- obstacle keep-out -----------------------------------------------------------------------------

BOX = Box(0.0, 0.0, (0.6, 0.6, 1.8))  # faces at x, y = ±0.3


def test_keep_out_limits_only_the_approach_to_a_face():
    # body 0.1 m, keep-out 0.15 m, horizon 0.5 s; the face at x = -0.3, the drone's centre at x = -1.0
    far, changed = keep_out_velocity((-1.5, 0.0, 1.0), (1.0, 0.0), [BOX], 0.15, 0.5, 0.1)
    assert far == (1.0, 0.0) and not changed  # 1.1 m of body clearance: 0.5 m ahead is still outside
    (vx, vy), changed = keep_out_velocity((-1.0, 0.1, 1.0), (1.0, 0.4), [BOX], 0.15, 0.5, 0.1)
    assert changed and vx == pytest.approx((0.6 - 0.15) / 0.5) and vy == pytest.approx(0.4)
    (vx, vy), changed = keep_out_velocity((-0.5, 0.0, 1.0), (0.8, 0.3), [BOX], 0.15, 0.5, 0.1)
    assert changed and vx == pytest.approx(0.0, abs=1e-12) and vy == pytest.approx(0.3)  # inside: slide only
    away, changed = keep_out_velocity((-0.5, 0.0, 1.0), (-0.8, 0.3), [BOX], 0.15, 0.5, 0.1)
    assert away == (-0.8, 0.3) and not changed  # backing away is always allowed


def test_keep_out_ignores_what_can_be_flown_over_and_handles_round_things():
    chair = Box(0.0, 0.0, (0.5, 0.5, 0.45))
    v, changed = keep_out_velocity((-0.4, 0.0, 1.0), (1.0, 0.0), [chair], 0.15, 0.5, 0.1)
    assert v == (1.0, 0.0) and not changed  # its top is 0.45 m below the body
    post = Cylinder(0.0, 0.0, 0.2, 2.0)
    (vx, vy), changed = keep_out_velocity((-0.6, -0.6, 1.0), (1.0, 1.0), [post], 0.15, 0.5, 0.1)
    gap = math.hypot(0.6, 0.6) - 0.2 - 0.1
    assert changed and (vx + vy) / math.sqrt(2) == pytest.approx((gap - 0.15) / 0.5)


@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))
def test_keep_out_never_speeds_up_and_bounds_the_approach(x, y, vx, vy):
    from tello_npe.geometry import horizontal_nearest_point

    (ox, oy), _ = keep_out_velocity((x, y, 1.0), (vx, vy), [BOX], 0.15, 0.5, 0.1)
    assert math.hypot(ox, oy) <= math.hypot(vx, vy) + 1e-9
    qx, qy, signed = horizontal_nearest_point(x, y, BOX)
    if signed > 1e-6:
        nx, ny = (x - qx) / signed, (y - qy) / signed
        assert -(ox * nx + oy * ny) <= max(0.0, (signed - 0.1 - 0.15) / 0.5) + 1e-9


def test_supervisor_applies_the_keep_out_and_reports_it_once():
    s = Supervisor(CFG, FENCE, obstacles=[BOX], body_radius=0.1)
    s.step(ok(0.0, position=(-3.0, 0.0, 0.05)))
    s.step(ok(0.2, takeoff_result="ok"))
    d = s.step(ok(1.0, position=(-0.9, 0.0, 1.0), velocity=(1.0, 0.0, 0.0, 0.0)))
    assert d.command.kept_out and d.command.clamped and not d.command.fenced
    assert d.events == ("obstacle keep-out clamp",)
    assert d.command.velocity[0] == pytest.approx((0.5 - CFG.obstacle_keep_out) / CFG.obstacle_horizon)
    d = s.step(ok(1.1, position=(-0.85, 0.0, 1.0), velocity=(1.0, 0.0, 0.0, 0.0)))
    assert d.command.kept_out and d.events == () and s.keep_out_count == 2
    d = s.step(ok(1.2, position=(-0.85, 0.0, 1.0), velocity=(0.0, 1.0, 0.0, 0.0)))
    assert not d.command.kept_out and d.command.velocity[1] == pytest.approx(1.0)
    with pytest.raises(SupervisorConfigError, match="obstacle_horizon"):
        SupervisorConfig.from_dict({"obstacle_horizon": 0.0})


def test_a_stale_goal_pose_is_reported_once_and_flown_to():
    s = airborne()
    d = s.step(ok(1.0, goal_age=0.1))
    assert d.events == () and d.command.action is Action.RC
    d = s.step(ok(1.1, goal_age=2.5))
    assert d.command.action is Action.RC and d.events == ("goal pose stale (2.50 s ago): flying to its last position",)
    assert s.step(ok(1.2, goal_age=2.6)).events == ()


def test_breach_hovers_then_lands():
    s = airborne()
    d = s.step(ok(1.0, position=(3.85, 0.0, 1.0), goal=(-3.0, 0.0, 0.5)))  # fence at 3.7, tolerance 0.1
    assert d.state is State.HOLDING and "geofence breach" in d.reason and d.command.action is Action.HOVER
    d = s.step(ok(1.5, position=(3.8, 0.0, 1.0), goal=(-3.0, 0.0, 0.5)))
    assert d.command.action is Action.HOVER
    d = s.step(ok(2.0, position=(3.75, 0.0, 1.0), goal=(-3.0, 0.0, 0.5)))
    assert d.state is State.LANDING and "geofence breach" in d.outcome.reason


def test_drift_within_the_breach_tolerance_only_allows_moving_back_in():
    s = airborne()
    d = s.step(ok(1.0, position=(3.75, 0.0, 1.0), velocity=(0.5, 0.0, 0.0, 0.0), goal=(-3.0, 0.0, 0.5)))
    assert d.state is State.FLYING and d.command.velocity[0] < 0


def test_vertical_clamp_against_floor_and_ceiling():
    s = airborne()
    d = s.step(ok(1.0, position=(0.0, 2.0, 0.5), velocity=(0.0, 0.0, -0.5, 0.0)))
    assert d.command.velocity[2] == pytest.approx((FENCE.lo[2] - 0.5) / CFG.prediction_horizon, abs=1e-6)


def test_commands_as_tello_rc():
    s = airborne()
    d = s.step(ok(1.0, position=(0.0, 0.0, 1.0), velocity=(0.5, 0.25, 0.1, 0.2)))
    a, b, c, dd = d.command.rc()
    assert (a, b) == (-6, 12) and c == 10 and dd < 0  # left is a negative a, CCW yaw a negative d
    assert s.step(ok(1.1, pose_age=0.5)).command.rc() == (0, 0, 0, 0)
    assert s.step(ok(1.2, signals=("SIGINT",))).command.rc() is None


def test_speed_caps():
    s = airborne()
    d = s.step(ok(1.0, position=(0.0, 0.0, 1.5), velocity=(3.0, 4.0, 2.0, 5.0)))
    vx, vy, vz, wz = d.command.velocity
    assert math.hypot(vx, vy) == pytest.approx(CFG.max_horizontal_speed)
    assert vz == pytest.approx(CFG.max_vertical_speed) and wz == pytest.approx(CFG.max_yaw_rate)


def test_dry_run_never_takes_off_and_ignores_the_floor():
    s = airborne(dry_run=True)
    d = s.step(ok(1.0, position=(-3.0, 0.0, 0.05)))
    assert d.state is State.FLYING and d.command.action is Action.RC
    d = s.step(ok(1.1, position=(-3.0, 0.0, 0.05), signals=("SIGINT",)))
    assert d.state is State.LANDED and d.command.action is Action.NONE


def test_a_dry_run_ends_by_itself_with_dry_run_ok():
    s = airborne(dry_run=True)
    for k in range(1, 60):
        d = s.step(ok(k * 0.1))
    assert d.state is State.LANDED and s.outcome.success
    assert str(s.outcome).startswith("success: dry run ok: preflight passed and the policy decided")
    assert CFG.dry_run_time == 5.0 and s.dry_run_decisions >= 45


def test_a_dry_run_whose_policy_never_decides_fails():
    s = airborne(dry_run=True)
    for k in range(1, 60):
        d = s.step(ok(k * 0.1, velocity=None))
    assert d.state is State.LANDED and not s.outcome.success
    assert "the policy never decided" in str(s.outcome)


def test_transitions_are_recorded_with_times_and_reasons():
    s = airborne()
    s.step(ok(1.0, pose_age=0.5))
    s.step(ok(1.1))
    s.step(ok(1.2, signals=("SIGINT",)))
    s.step(ok(2.0, landed=True))
    seen = [(t.state, t.time) for t in s.transitions]
    assert seen == [(State.TAKING_OFF, 0.0), (State.FLYING, 0.2), (State.HOLDING, 1.0), (State.FLYING, 1.1),
                    (State.LANDING, 1.2), (State.LANDED, 2.0)]


# -- thresholds are configurable ---------------------------------------------------------------------


def test_thresholds_are_configurable():
    cfg = replace(CFG, pose_hold_age=0.1, pose_land_age=0.5, video_hold_age=0.2, video_land_age=0.4,
                  state_land_age=0.3, min_battery_flight=40.0, min_battery_takeoff=50.0, max_flight_time=5.0)
    s = airborne(cfg)
    assert s.step(ok(1.0, pose_age=0.15)).state is State.HOLDING
    assert s.step(ok(1.1, video_age=0.25)).state is State.HOLDING
    assert s.step(ok(1.2, pose_age=0.6)).state is State.LANDING
    for change, why in ((dict(video_age=0.45), "video lost"), (dict(state_age=0.35), "no Tello state"),
                        (dict(battery=39.0), "battery low"), (dict(now=5.5), "flight time")):
        s = airborne(cfg)
        tick = ok(1.0, **{k: v for k, v in change.items() if k != "now"})
        if "now" in change:
            tick = replace(tick, now=change["now"])
        d = s.step(tick)
        assert d.state is State.LANDING and why in d.reason


def test_config_from_toml(tmp_path):
    path = tmp_path / "flight.toml"
    path.write_text("[supervisor]\npose_hold_age = 0.2\nmax_yaw_rate_deg = 45\nnonfinite_land_count = 3\n")
    cfg = SupervisorConfig.from_toml(path)
    assert cfg.pose_hold_age == 0.2 and cfg.max_yaw_rate == pytest.approx(math.pi / 4)
    assert cfg.nonfinite_land_count == 3 and cfg.video_land_age == CFG.video_land_age
    assert SupervisorConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize("text, message", [
    ("[supervisor]\npose_hold_ag = 0.2\n", "unknown key 'pose_hold_ag'"),
    ("[supervisor]\npose_hold_age = 'x'\n", "key 'pose_hold_age' must be a number"),
    ("[supervisor]\npose_hold_age = 3.0\n", "'pose_hold_age' (3.0) must not exceed 'pose_land_age'"),
    ("[supervisor]\nmax_yaw_rate = 1.0\n", "write 'max_yaw_rate_deg'"),
    ("[supervisor]\nprediction_horizon = 0\n", "[supervisor] key 'prediction_horizon' must be within 0.05..5 s, got 0"),
    ("[supervisor\n", "not valid TOML"),
    ("[supervisor]\npose_hold_age = nan\n", "[supervisor] key 'pose_hold_age' must be a finite number, got nan"),
    ("[supervisor]\nmax_horizontal_speed = 50\n", "key 'max_horizontal_speed' must be within 0.05..5 m/s, got 50"),
    ("[supervisor]\nmax_yaw_rate_deg = 720\n", "key 'max_yaw_rate_deg' must be within 1..360 deg/s, got 720"),
    ("[supervisor]\nmin_battery_takeoff = 150\n", "key 'min_battery_takeoff' must be within 0..100 %, got 150"),
    ("[supervisor]\ngeofence_margin = -0.1\n", "key 'geofence_margin' must be within 0..5 m, got -0.1"),
    ("[supervisor]\nnonfinite_land_count = 2.5\n", "key 'nonfinite_land_count' must be a whole number, got 2.5"),
    ("[supervisor]\nnonfinite_land_count = 0\n", "key 'nonfinite_land_count' must be within 1..1000, got 0"),
    ("supervisor = 3\n", "[supervisor] must be a table, got 3"),
])
def test_bad_config_names_file_and_key(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SupervisorConfigError) as e:
        SupervisorConfig.from_toml(path)
    assert str(path) in str(e.value) and message in str(e.value)


def test_geofence_margin_must_leave_room():
    with pytest.raises(ValueError, match="leaves nothing"):
        Geofence.from_bounds((0, 0, 0), (1, 1, 1), 0.6)


def test_every_setting_has_a_range_its_default_lies_in():
    from dataclasses import fields

    for f in fields(SupervisorConfig):
        lo, hi = f.metadata["range"]
        value = getattr(CFG, f.name)
        assert lo <= (math.degrees(value) if f.metadata.get("degrees") else value) <= hi, f.name


def test_a_stream_of_nan_poses_lands_by_the_pose_loss_rule():
    """Fresh but NaN: it holds at once and lands once the poses have been NaN for pose_land_age, not at 90 s."""
    s = airborne()
    t, d = 1.0, None
    while t < 1.0 + CFG.pose_land_age + 0.5:
        d = s.step(ok(t, position=(math.nan, 0.0, 1.0)))
        t += 0.05
    assert d.state is State.LANDING and "not finite" in d.reason


def test_one_nan_pose_only_holds():
    s = airborne()
    d = s.step(ok(1.0, position=(math.nan, 0.0, 1.0)))
    assert d.state is State.HOLDING
    d = s.step(ok(1.1))
    assert d.state is State.FLYING


def test_landing_sends_stop_between_land_commands():
    """Under link loss the last rc stays in force: while landing, every tick that is not a land retry is rc 0."""
    s = airborne()
    d = s.step(ok(1.0, signals=("SIGINT",)))
    assert d.state is State.LANDING and d.command.action is Action.LAND
    actions = [s.step(ok(1.0 + 0.05 * k, position=(-3.0, 0.0, 0.9))).command.action for k in range(1, 80)]
    assert Action.LAND in actions  # retried
    assert set(actions) == {Action.LAND, Action.HOVER}  # and rc 0 0 0 0 in between
