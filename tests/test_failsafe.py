"""Safe under every fault: what the drone hears first when the link comes back, how long a command may stay in
force, and landed meaning the Tello said so (a fall is a crash).

Pure supervisor ticks first (no sockets, no clocks); then two `fly --sim` flights in child processes: the
`link-loss` probe of the issue (the last rc stayed in force, the drone hit the room and the log said
`LANDED on the ground (pose)`), and a flight into a box the supervisor did not know (a fall: CRASHED).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings, strategies as st

from test_fly import open_arena
from tello_npe.arena import Box
from tello_npe.flight.supervisor import (FALL_SPEED, STATE_HOLD_AGE, Action, Command, Geofence, Inputs, State,
                                         Supervisor, SupervisorConfig, SupervisorConfigError, held_free_distance,
                                         keep_out_velocity, predicted_position)
from tello_npe.flight.tello_link import AUTO_LAND_S, LINK_OUTAGE_S, RC_HOLD_S, rc_hold_seconds

ROOT = Path(__file__).resolve().parents[1]
BOUNDS_MIN, BOUNDS_MAX = (-4.0, -3.5, 0.0), (4.0, 3.5, 4.0)
CFG = SupervisorConfig()
FENCE = Geofence.from_bounds(BOUNDS_MIN, BOUNDS_MAX, CFG.geofence_margin)
GOAL = (3.0, 0.0, 0.5)


def tick(now: float, **kw) -> Inputs:
    """A healthy tick in the air: fresh pose at 1 m, video, state (the Tello's own height 1 m), battery, goal."""
    base = dict(now=now, position=(-3.0, 0.0, 1.0), yaw=0.0, pose_age=0.01, video_age=0.03, state_age=0.05,
                battery=80.0, goal=GOAL, goal_radius=1.0, velocity=(0.5, 0.0, 0.0, 0.0), tello_height=1.0,
                tello_tof=1.0, tello_vz=0.0)
    base.update(kw)
    return Inputs(**base)


def flying(hold_horizon=None, obstacles=(), body_radius=0.0) -> Supervisor:
    s = Supervisor(CFG, FENCE, obstacles=obstacles, body_radius=body_radius, hold_horizon=hold_horizon)
    assert s.step(tick(0.0, position=(-3.0, 0.0, 0.05), tello_height=0.0, tello_tof=0.1)).state is State.TAKING_OFF
    assert s.step(tick(0.2, takeoff_result="ok")).state is State.FLYING
    return s


def ground(now: float, **kw) -> Inputs:
    """The drone standing: pose at the floor, the Tello's own height 0 and tof 10 cm (what it reports standing)."""
    return tick(now, **{"position": (-3.0, 0.0, 0.0), "tello_height": 0.0, "tello_tof": 0.1, **kw})


# -- rc 0 0 0 0 first -----------------------------------------------------------------------------------


def test_every_land_goes_out_after_a_stop_and_every_tick_between_is_a_stop():
    s = flying()
    d = s.step(tick(1.0, signals=("SIGINT",)))
    assert d.state is State.LANDING and d.command.action is Action.LAND and d.command.stop_first
    assert d.command.sdk() == ("rc 0 0 0 0", "land") and d.command.rc() is None
    sent = [s.step(tick(1.0 + 0.05 * k)).command.sdk() for k in range(1, 60)]
    assert sent.count(("rc 0 0 0 0", "land")) == 2 and set(sent) == {("rc 0 0 0 0",), ("rc 0 0 0 0", "land")}
    assert Command(Action.HOVER).sdk() == ("rc 0 0 0 0",) and Command(Action.NONE).sdk() == ()
    assert Command(Action.TAKEOFF).sdk() == ("takeoff",) and Command(Action.EMERGENCY).sdk() == ("emergency",)


def test_late_tello_state_stops_the_drone_before_the_link_counts_as_lost():
    """The link in doubt (no state for STATE_HOLD_AGE): rc 0 at once, so that rc 0 is what a link coming back
    carries; no state for `state_land_age`: land (after a stop)."""
    s = flying()
    assert s.step(tick(1.0, state_age=0.3)).command.action is Action.RC
    d = s.step(tick(1.1, state_age=STATE_HOLD_AGE + 0.05))
    assert d.state is State.HOLDING and d.command.sdk() == ("rc 0 0 0 0",) and "Tello state late" in d.reason
    assert s.step(tick(1.2, state_age=0.05)).state is State.FLYING  # it came back: fly on
    s.step(tick(1.3, state_age=0.6))
    d = s.step(tick(1.8, state_age=CFG.state_land_age + 0.05))
    assert d.state is State.LANDING and d.command.sdk() == ("rc 0 0 0 0", "land")


# -- how long a command may stay in force -----------------------------------------------------------------


def test_the_flights_hold_horizon_is_the_outage_it_rides_out_plus_a_stop(tmp_path):
    from tello_npe.flight.fly import load_config

    assert RC_HOLD_S == pytest.approx(LINK_OUTAGE_S + 1.0) and LINK_OUTAGE_S >= 5.0 and AUTO_LAND_S == 15.0
    assert SupervisorConfig().link_outage == LINK_OUTAGE_S and rc_hold_seconds(LINK_OUTAGE_S) == RC_HOLD_S
    path = tmp_path / "flight.toml"
    path.write_text("[supervisor]\nlink_outage = 2.0\n")
    assert rc_hold_seconds(load_config(str(path))[0].link_outage) == pytest.approx(3.0)
    path.write_text("[supervisor]\nlink_outage = 20.0\n")
    with pytest.raises(SupervisorConfigError, match="link_outage"):
        load_config(str(path))


def test_a_shorter_outage_lets_a_command_towards_the_wall_fly_faster():
    """The rule's price: 1 m from the fence, heading at it, the flight's default lets 1/6 m/s through, an
    outage of 2 s a third of a metre per second."""
    pos = (0.0, FENCE.hi[1] - 1.0, 1.0)
    speeds = []
    for outage in (LINK_OUTAGE_S, 2.0):
        s = flying(rc_hold_seconds(outage))
        speeds.append(s.clamped_command(pos, math.pi / 2, (1.0, 0.0, 0.0, 0.0)).velocity[0])
    assert speeds == pytest.approx([1.0 / 6.0, 1.0 / 3.0], abs=1e-6)


def test_the_link_loss_probe_command_is_slowed_so_that_held_it_stays_inside():
    """The probe's case: 2.2 m from the +y face of the fence, 1 m/s towards it. Without a hold horizon the
    clamp lets it fly on at 1 m/s (1 s ahead is inside); held for 5 s of link loss that is 2.8 m past the
    fence, into the wall. With the flight's horizon, held RC_HOLD_S it ends on the fence."""
    pos = (0.0, 1.0, 1.0)
    plain = flying().step(tick(1.0, position=pos, yaw=math.pi / 2, velocity=(1.0, 0.0, 0.0, 0.0)))
    assert plain.command.velocity[0] == pytest.approx(1.0)
    assert predicted_position(pos, math.pi / 2, plain.command.velocity, LINK_OUTAGE_S)[1] > BOUNDS_MAX[1]
    held = flying(RC_HOLD_S).step(tick(1.0, position=pos, yaw=math.pi / 2, velocity=(1.0, 0.0, 0.0, 0.0)))
    assert held.command.fenced
    assert held.command.velocity[0] == pytest.approx((FENCE.hi[1] - 1.0) / RC_HOLD_S, abs=1e-6)
    assert predicted_position(pos, math.pi / 2, held.command.velocity, RC_HOLD_S)[1] <= FENCE.hi[1]




@settings(max_examples=300, deadline=None)
@given(st.floats(-3.6, 3.6), st.floats(-3.1, 3.1), st.floats(0.35, 3.6), st.floats(-math.pi, math.pi),
       st.floats(-2, 2), st.floats(-2, 2), st.floats(-1, 1), st.floats(1.0, 15.0))
def test_a_command_held_for_the_hold_horizon_never_leaves_the_fence(x, y, z, yaw, vx, vy, vz, hold):
    s = flying(hold)
    if math.hypot(x - GOAL[0], y - GOAL[1]) < 1.0:
        return
    d = s.step(tick(1.0, position=(x, y, z), yaw=yaw, velocity=(vx, vy, vz, 0.0), goal=GOAL))
    assert d.command.action is Action.RC
    for t in (0.5, hold / 2, hold):
        p = predicted_position((x, y, z), yaw, d.command.velocity, t)
        assert all(FENCE.lo[i] - 1e-9 <= p[i] <= FENCE.hi[i] + 1e-9 for i in range(3)), (t, p)


BOX = Box(0.0, 0.0, (0.6, 0.6, 1.8))


@settings(max_examples=300, deadline=None)
@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(1.0, 15.0))
def test_a_command_held_for_the_hold_horizon_never_touches_an_obstacle(x, y, vx, vy, hold):
    from tello_npe.geometry import horizontal_nearest_point

    r = 0.1
    gap0 = horizontal_nearest_point(x, y, BOX)[2] - r
    if gap0 <= 0:
        return
    (ox, oy), _ = keep_out_velocity((x, y, 1.0), (vx, vy), [BOX], 0.15, 0.5, r, hold_horizon=hold)
    for k in range(1, 41):
        t = hold * k / 40
        assert horizontal_nearest_point(x + ox * t, y + oy * t, BOX)[2] - r >= -1e-9, t


def test_the_fence_clamp_cannot_turn_a_held_path_into_a_box():
    """Seen in a link-loss flight: (0.7, -0.7) m/s passes below a box; the fence's per-axis clamp (the -y face
    2 m away, held 6 s) cut the y part to -0.35 and turned the path into the box, which the keep-out, before
    the fence, never saw. The held-path check goes last."""
    box = Box(0.925, -1.335, (0.6, 0.6, 1.8))
    s = flying(RC_HOLD_S, obstacles=[box], body_radius=0.1)
    d = s.step(tick(1.0, position=(-0.43, -1.13, 1.0), velocity=(1.0, -1.0, 0.0, 0.0), goal=(-3.0, 3.0, 0.5)))
    v = d.command.velocity
    assert d.command.fenced and d.command.kept_out
    assert held_free_distance((-0.43, -1.13), (v[0] / math.hypot(*v[:2]), v[1] / math.hypot(*v[:2])), [box], 0.1,
                              10.0) >= math.hypot(*v[:2]) * RC_HOLD_S


@settings(max_examples=300, deadline=None)
@given(st.floats(-3.6, 3.6), st.floats(-3.1, 3.1), st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5),
       st.floats(-1.5, 1.5))
def test_the_supervisors_held_command_neither_leaves_the_fence_nor_touches_a_box(x, y, yaw, vx, vy):
    from tello_npe.geometry import body_to_world, horizontal_nearest_point

    boxes = [Box(0.9, -1.3, (0.6, 0.6, 1.8)), Box(-0.8, 0.2, (0.6, 0.6, 1.8), yaw=0.4)]
    if min(horizontal_nearest_point(x, y, b)[2] for b in boxes) <= 0.1 or math.hypot(x - GOAL[0], y - GOAL[1]) < 1:
        return
    s = flying(RC_HOLD_S, obstacles=boxes, body_radius=0.1)
    d = s.step(tick(1.0, position=(x, y, 1.0), yaw=yaw, velocity=(vx, vy, 0.0, 0.0)))
    assert d.command.action is Action.RC
    wx, wy = body_to_world(d.command.velocity[0], d.command.velocity[1], yaw)
    for k in range(1, 61):
        t = RC_HOLD_S * k / 60
        px, py = x + wx * t, y + wy * t
        assert FENCE.lo[0] - 1e-9 <= px <= FENCE.hi[0] + 1e-9 and FENCE.lo[1] - 1e-9 <= py <= FENCE.hi[1] + 1e-9
        assert min(horizontal_nearest_point(px, py, b)[2] for b in boxes) - 0.1 >= -1e-9, (t, px, py)


def test_without_a_hold_horizon_the_keep_out_is_as_before():
    assert keep_out_velocity((-1.0, 0.1, 1.0), (1.0, 0.4), [BOX], 0.15, 0.5, 0.1) == \
        keep_out_velocity((-1.0, 0.1, 1.0), (1.0, 0.4), [BOX], 0.15, 0.5, 0.1, hold_horizon=None)
    (vx, vy), changed = keep_out_velocity((-1.0, 0.0, 1.0), (1.0, 0.0), [BOX], 0.15, 0.5, 0.1, hold_horizon=6.0)
    # 0.6 m of clearance, 0.45 m to the keep-out's 0.15 m: held 6 s, it stops that far short
    assert changed and vx == pytest.approx(0.45 / 6.0, abs=1e-3) and vy == 0.0
    # passing beside it costs nothing
    assert keep_out_velocity((-1.0, 0.9, 1.0), (1.0, 0.0), [BOX], 0.15, 0.5, 0.1, hold_horizon=6.0) == \
        ((1.0, 0.0), False)
    assert held_free_distance((-1.0, 0.0), (1.0, 0.0), [BOX], 0.1, 5.0) == pytest.approx(0.6, abs=1e-3)
    assert held_free_distance((-0.4, 0.0), (-1.0, 0.0), [BOX], 0.1, 5.0) == 5.0  # touching, moving away
    assert held_free_distance((-0.4, 0.0), (1.0, 0.0), [BOX], 0.1, 5.0) == 0.0  # touching, moving in


# -- landed on the Tello's word; a fall is a crash ------------------------------------------------------------


def test_a_low_pose_alone_is_not_a_landing():
    s = flying()
    s.step(tick(1.0, signals=("SIGTERM",)))
    for k in range(1, 40):  # a gentle descent, then 2 s standing in the pose, the Tello silent about it
        t = 1.0 + 0.1 * k
        z = max(0.0, 1.0 - 0.5 * (t - 1.0))
        d = s.step(tick(t, position=(-3.0, 0.0, z), tello_height=None, tello_tof=None, tello_vz=None))
    assert d.state is State.LANDING


def test_the_tellos_own_state_on_the_ground_is_a_landing():
    s = flying()
    s.step(tick(1.0, signals=("SIGTERM",)))
    for k in range(1, 31):
        t = 1.0 + 0.1 * k
        z = max(0.0, 1.0 - 0.5 * (t - 1.0))
        d = s.step(tick(t, position=(-3.0, 0.0, z), tello_height=z, tello_tof=max(0.1, z),
                        tello_vz=-0.5 if z > 0 else 0.0))
    assert d.state is State.LANDED and s.landing_confirmed, d.reason
    assert d.reason.startswith("on the ground, said the Tello's state (h 0 cm, tof 10 cm)")
    assert str(s.outcome) == "aborted: SIGTERM received"


def test_the_land_reply_is_a_landing():
    s = flying()
    s.step(tick(1.0, signals=("SIGTERM",)))
    d = s.step(tick(3.0, landed=True))
    assert d.state is State.LANDED and d.reason == "landing confirmed by the Tello (land: ok)" and s.landing_confirmed


def test_a_landing_the_tello_never_confirms_is_no_success():
    s = flying()
    s.step(tick(1.0, position=(2.2, 0.0, 1.0)))  # goal reached (radius 1 m)
    d = s.step(tick(1.6, position=(2.2, 0.0, 1.0)))
    assert d.state is State.LANDING and s.outcome.success
    d = s.step(tick(1.7 + CFG.landing_timeout, position=(2.2, 0.0, 0.0), state_age=5.0))
    assert d.state is State.LANDED and not s.landing_confirmed
    assert str(s.outcome) == "aborted: landing not confirmed by the Tello (goal reached)"


def free_fall(s: Supervisor, t0: float, z0: float, tick_hz: float = 30.0, pose_hz: float = 120.0,
              **kw) -> tuple[list, float]:
    """Feed ticks while the drone falls from z0 at g (mocap at pose_hz, the loop at tick_hz); the decisions."""
    out, t = [], t0
    while True:
        t += 1.0 / tick_hz
        fall_t = math.floor((t - t0) * pose_hz) / pose_hz  # the newest pose's sample time
        z = max(0.0, z0 - 4.905 * fall_t ** 2)
        out.append(s.step(tick(t, position=(0.3, 3.3, z), pose_age=t - t0 - fall_t, **kw)))
        if z == 0.0:
            return out, t


def test_the_probe_a_fall_after_the_link_is_lost_is_a_crash_not_a_landing():
    """The issue's probe, tick by tick: the link lost, the drone flies its last rc into the wall and falls
    from 1 m; then the link comes back and the Tello reports itself on the ground (h 0, tof 10 cm): the same
    as after a landing. Today's rule ("a pose below 0.15 m for 1 s") said LANDED on the ground (pose)."""
    s = flying()
    d = s.step(tick(1.0, position=(0.3, 2.5, 1.0), state_age=1.05))
    assert d.state is State.LANDING and "no Tello state" in d.reason
    seen, t = free_fall(s, 1.2, 1.0, state_age=2.0, tello_height=None, tello_tof=None, tello_vz=None)
    assert any(e.startswith("fall: dropped at") for d in seen for e in d.events)
    assert all(d.command.action in (Action.HOVER, Action.LAND) for d in seen)  # stop, and land, throughout
    for k in range(1, 40):  # the link is back: the Tello's state says it stands
        d = s.step(ground(t + 0.05 * k, position=(0.3, 3.3, 0.0)))
        if s.done:
            break
    assert d.state is State.CRASHED and d.reason.startswith("crashed: dropped at")
    assert s.outcome.kind == "crashed" and "while landing (no Tello state" in s.outcome.reason
    assert not s.landing_confirmed


def test_a_fall_in_flight_is_a_crash_and_the_drone_is_still_told_to_land():
    s = flying()
    s.step(tick(1.0, position=(0.3, 2.5, 1.0)))
    seen, t = free_fall(s, 1.0, 1.0)
    first = next(d for d in seen if d.state is State.LANDING)
    assert first.reason.startswith("fall: dropped at") and first.command.sdk() == ("rc 0 0 0 0", "land")
    assert first.outcome.kind == "crashed"
    for k in range(1, 40):
        d = s.step(ground(t + 0.05 * k, position=(0.3, 3.3, 0.0)))
    assert d.state is State.CRASHED and s.done


def test_a_fall_seen_by_the_tello_alone_when_mocap_is_lost():
    s = flying()
    s.step(tick(1.0))
    d = s.step(tick(1.1, pose_age=0.5, tello_vz=-(FALL_SPEED + 1.0)))
    assert d.state is State.LANDING and "the Tello's state" in d.reason and s.outcome.kind == "crashed"


def _stalled_landing(s: Supervisor, with_capture_time: bool) -> list:
    """A landing at 0.5 m/s, poses taken at 120 Hz, the loop at 30 Hz. From t 2.0 the bridge's host stalls for
    0.33 s, then hands on the 40 poses it held in 0.1 s (one every 2.5 ms); each tick sees the newest arrived."""
    out, t, stall, z0 = [], 1.0, 2.0, 1.0
    s.step(tick(t, signals=("SIGINT",)))
    while t < 2.6:
        t += 1 / 30
        if t < stall:
            sample = arrival = math.floor(t * 120) / 120
        elif t < stall + 0.33:
            sample = arrival = math.floor(stall * 120) / 120  # nothing new arrives
        else:
            k = min(40, int((t - stall - 0.33) / 0.0025))  # poses of the burst arrived so far
            sample, arrival = stall + k / 120, stall + 0.33 + 0.0025 * k
            if k == 40:  # the burst is over: live again
                sample = arrival = math.floor(t * 120) / 120
        out.append(s.step(tick(t, position=(-3.0, 0.0, z0 - 0.5 * (sample - 1.0)), pose_age=t - arrival,
                               pose_time=sample if with_capture_time else None)))
    return out


def test_a_burst_of_poses_after_a_stall_is_no_fall_when_timed_by_capture():
    """Timed by arrival, the burst's 0.17 m of descent lands in 0.1 s of arrivals: 1.6 m/s, a fall. Timed by the
    cameras' exposure (the bridge's capture time), it is the landing's 0.5 m/s."""
    by_arrival = _stalled_landing(flying(), with_capture_time=False)
    assert any(e.startswith("fall: dropped at") for d in by_arrival for e in d.events)  # the old rule's mistake
    by_capture = _stalled_landing(flying(), with_capture_time=True)
    assert not any(e.startswith("fall") for d in by_capture for e in d.events)


def test_a_fall_is_seen_by_capture_time_too():
    s = flying()
    s.step(tick(1.0, position=(0.3, 2.5, 1.0)))
    seen, t = free_fall_captured(s, 1.0, 1.0)
    assert any(d.reason.startswith("fall: dropped at") for d in seen)


def free_fall_captured(s: Supervisor, t0: float, z0: float) -> tuple[list, float]:
    """free_fall, with each pose's capture time on a clock 1,000 s from the loop's (only differences count)."""
    out, t = [], t0
    while True:
        t += 1.0 / 30
        fall_t = math.floor((t - t0) * 120) / 120
        z = max(0.0, z0 - 4.905 * fall_t ** 2)
        out.append(s.step(tick(t, position=(0.3, 3.3, z), pose_age=t - t0 - fall_t, pose_time=1000.0 + t0 + fall_t)))
        if z == 0.0:
            return out, t


@pytest.mark.parametrize("speed", [0.5, 1.0])
def test_a_landing_and_a_quick_descent_are_not_falls(speed):
    """The Tello lands at about 0.5 m/s; even 1 m/s (twice the rc cap) is no fall. Mocap at 120 Hz, the loop
    at 30 Hz, a millimetre of noise."""
    import random

    rng = random.Random(1)
    s = flying()
    s.step(tick(1.0, signals=("SIGINT",)))
    t, d = 1.0, None
    while t < 1.0 + 1.0 / speed + 2.0 and not s.done:
        t += 1 / 30
        sample = math.floor(t * 120) / 120
        z = max(0.0, 1.0 - speed * (sample - 1.0)) + rng.gauss(0.0, 0.001)
        on_ground = z <= 0.002
        d = s.step(tick(t, position=(-3.0, 0.0, z), pose_age=t - sample, tello_height=max(0.0, z),
                        tello_tof=max(0.1, z), tello_vz=0.0 if on_ground else -speed))
    assert d.state is State.LANDED and s.outcome.kind == "aborted" and s._fall is None


def test_a_non_finite_q_lands_at_once():
    s = flying()
    d = s.step(tick(1.0, velocity=(math.nan, math.nan, 0.0, 0.0), policy_fault="non-finite Q-values"))
    assert d.state is State.LANDING and d.reason == "policy output unusable: non-finite Q-values"
    assert d.command.sdk() == ("rc 0 0 0 0", "land") and s.nonfinite_count == 1


# -- the probes, flown -----------------------------------------------------------------------------------------


def _netns_ok() -> bool:
    if not shutil.which("unshare") or not shutil.which("ip"):
        return False
    return subprocess.run(["unshare", "-rn", "sh", "-c", "ip link set lo up"], capture_output=True).returncode == 0


NETNS = _netns_ok()


def fly(*args: str, timeout: float = 150.0):
    cmd = [sys.executable, "-m", "tello_npe.cli", "fly", "--sim", "--quiet", *args]
    if NETNS:
        cmd = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$@"', "sh", *cmd]
    else:
        from sim.ports import wait_for_djitellopy_ports

        if wait_for_djitellopy_ports(60.0):
            pytest.skip("djitellopy's UDP ports are held by another process")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    twin = next((json.loads(line[6:]) for line in p.stderr.splitlines() if line.startswith("twin: ")), None)
    return p.returncode, p.stdout, p.stderr, twin


def _last_change(log_path):
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    data = read_flight_log(log_path)
    changes = [m.data for m in data.topic(flog.SUPERVISOR) if m.data.get("changed")]
    return data, changes[-1]


@pytest.mark.slow
def test_the_link_loss_probe_lands_inside_the_room(tmp_path):
    """`fly --sim --goal box --arena lab --faults link-loss --seed 0` (the shipped policy): everything stops 10 s
    after `command`, for 5 s. Before: the last rc stayed in force, the twin hit the room's boundary and the log
    said LANDED on the ground (pose). Now the twin lands, inside the fence, and the Tello confirms it."""
    log_path = tmp_path / "linkloss.mcap"
    code, out, err, twin = fly("--goal", "box", "--arena", "lab", "--faults", "link-loss", "--seed", "0",
                               "--log", str(log_path))
    assert twin is not None, err[-3000:]
    assert not twin["crashed"] and twin["phase"] == "landed", twin
    assert twin["min_wall_distance"] > 0.2, twin  # the fence is 0.3 m in; the body 0.1 m
    assert code == 1 and out.startswith("outcome: aborted: no Tello state"), (code, out)
    data, last = _last_change(log_path)
    assert last["state"] == "LANDED" and last["reason"].startswith("landing confirmed by the Tello"), last
    assert data.summary["crashed"] is False
    lands = [m for m in data.topic("/rc") if m.data["kind"] == "land"]
    assert lands and all(m.data["rc"] == [0, 0, 0, 0] for m in lands)  # each land after a stop




@pytest.mark.slow
def test_a_fall_is_a_crash_in_the_log_the_summary_and_the_exit_status(tmp_path):
    """The goal seeker (blind) into a box the supervisor does not know: the drone touches it and falls. The
    supervisor sees the fall in the poses: CRASHED, `crashed: the drone fell` in the summary, exit 1."""
    from tello_npe.flight.reference_policy import build

    model = build(tmp_path / "seeker.onnx")
    arena = tmp_path / "open.toml"
    arena.write_text(open_arena(jitter=0.0, radius=0.5))
    log_path = tmp_path / "fall.mcap"
    code, out, err, twin = fly("--arena", str(arena), "--goal=3.0,0.0", "--model", str(model), "--seed", "0",
                               "--surprise", "1", "--log", str(log_path))
    assert twin is not None and twin["crashed"], err[-3000:]
    assert code == 1, (code, out)
    data, last = _last_change(log_path)
    assert last["state"] == "CRASHED" and last["reason"].startswith("crashed: dropped at"), last
    assert data.summary["crashed"] is True and "supervisor: crashed: the drone fell" in data.summary["outcome"]
    assert "crashed: the drone fell" in out
