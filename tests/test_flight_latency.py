"""What one decision costs: the per-tick work made cheaper gives the same answers, and a big arena either flies
at the loop's rate or is refused before takeoff (docs/flight.md, "What a decision costs").

- `ObstacleIndex`: the few obstacles that can matter near a point or along a path; over them the clearance,
  the keep-out and the held-command check are the numbers computed over every obstacle, bit for bit.
- `Flight`: the guard's heartbeat goes after the command, the policy is warmed up before its first decision,
  pose events are logged after the command, the stack's stamps are found by bisection as the scan found them.
- A 10,000-obstacle arena: the supervisor's checks stay within the loop's budget, the stand-in flight decides
  on (nearly) every frame; an arena over the budget is refused in preflight, named with its obstacle count.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tello_npe.arena import Box, Cylinder, load_arena, parse_arena
from tello_npe.flight.supervisor import Geofence, State, Supervisor, SupervisorConfig
from tello_npe.flight.tello_link import RC_HOLD_S
from tello_npe.geometry import ObstacleIndex, clearance, horizontal_nearest_point

LAB = load_arena("lab")
CONFIG = SupervisorConfig(geofence_margin=LAB.geofence_margin)
FENCE = Geofence.from_bounds(LAB.bounds_min, LAB.bounds_max, CONFIG.geofence_margin)

obstacle = st.one_of(
    st.builds(Cylinder, st.floats(-3.5, 3.5), st.floats(-3, 3), st.floats(0.02, 0.6), st.floats(0.2, 2.5)),
    st.builds(Box, st.floats(-3.5, 3.5), st.floats(-3, 3),
              st.tuples(st.floats(0.02, 1.5), st.floats(0.02, 1.5), st.floats(0.2, 2.5)), st.floats(-3.2, 3.2)))
clutter = st.lists(obstacle, min_size=1, max_size=60)  # below ObstacleIndex.SMALL too: the few-obstacle path
xy = st.tuples(st.floats(-3.6, 3.6), st.floats(-3.1, 3.1))


class _Everything(ObstacleIndex):
    """An index that answers with every obstacle: the computation before the index."""

    def near_point(self, px, py, distance):
        return self.obstacles

    def near_path(self, px, py, ux, uy, length, distance):
        return self.obstacles


def _everything(index: ObstacleIndex) -> ObstacleIndex:
    index.__class__ = _Everything
    return index


def _supervisors(obstacles, dry_run=False):
    def make(full):
        s = Supervisor(CONFIG, FENCE, dry_run=dry_run, obstacles=obstacles, body_radius=0.1, hold_horizon=RC_HOLD_S)
        if full:
            _everything(s.index)
        return s
    return make(False), make(True)


# -- the index ------------------------------------------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(clutter, xy, st.floats(0.0, 2.5), st.floats(0.0, 0.3))
def test_the_index_clearance_is_the_clearance_over_every_obstacle(obstacles, p, z, body_radius):
    point = (p[0], p[1], z)
    assert ObstacleIndex(obstacles).clearance(point, body_radius) == clearance(point, obstacles, body_radius)


@settings(max_examples=60, deadline=None)
@given(clutter, xy, st.floats(-math.pi, math.pi), st.floats(0.0, 6.0), st.floats(0.0, 1.0))
def test_the_index_keeps_every_obstacle_near_the_point_and_the_path(obstacles, p, heading, length, distance):
    index = ObstacleIndex(obstacles)
    near = index.near_point(p[0], p[1], distance)
    for o in obstacles:
        if horizontal_nearest_point(p[0], p[1], o)[2] < distance:
            assert o in near
    ux, uy = math.cos(heading), math.sin(heading)
    along = index.near_path(p[0], p[1], ux, uy, length, distance)
    for t in np.linspace(0.0, length, 61):
        for o in obstacles:
            if horizontal_nearest_point(p[0] + ux * t, p[1] + uy * t, o)[2] < distance:
                assert o in along
    assert [o for o in obstacles if o in along] == list(along)  # in the obstacles' own order


def test_the_index_leaves_out_what_is_far_and_keeps_what_it_cannot_judge():
    boxes = LAB.obstacles  # at (-0.8, 0.2), (0.8, -1.5), (0.9, 1.4), 0.6 m square
    for index in (ObstacleIndex(boxes), ObstacleIndex(list(boxes) * 10)):  # one at a time, and with arrays
        assert index.near_point(-3.0, 0.2, 1.0) == () and index.near_point(-1.5, 0.2, 0.5) == tuple(boxes[:1]) * (
            len(index) // 3)
        assert index.near_path(-3.0, 0.2, 1.0, 0.0, 6.0, 0.3) == tuple(boxes[:1]) * (len(index) // 3)
        assert index.near_path(-3.0, 0.2, -1.0, 0.0, 0.5, 0.3) == ()
        assert index.near_point(math.nan, 0.0, 0.1) == index.obstacles  # a NaN pose: everything, as before
    assert ObstacleIndex(()).clearance((0, 0, 1)) == math.inf == clearance((0, 0, 1), ())


# -- the supervisor over the index: the same commands -------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(clutter, xy, st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5),
       st.floats(0.3, 2.0))
def test_the_supervisors_command_over_the_index_is_the_command_over_every_obstacle(obstacles, p, yaw, vx, vy, z):
    indexed, full = _supervisors(obstacles)
    for position in ((p[0], p[1], z), (p[0], p[1], 1.0)):
        a = indexed.clamped_command(position, yaw, (vx, vy, 0.1, 0.2))
        b = full.clamped_command(position, yaw, (vx, vy, 0.1, 0.2))
        assert a == b


def test_the_index_sees_the_box_in_the_way_and_the_cluttered_corner():
    """Hand-picked: heading at a box (keep-out and held check act), grazing one, and a corner of 200 posts."""
    posts = [Cylinder(2.0 + 0.1 * (i % 20), -2.9 + 0.1 * (i // 20), 0.02, 1.8) for i in range(200)]
    obstacles = list(LAB.obstacles) + posts
    indexed, full = _supervisors(obstacles)
    cases = [((-1.8, 0.2, 1.0), 0.0, (1.0, 0.0)), ((-1.8, 0.55, 1.0), 0.0, (1.0, 0.0)),
             ((1.4, -2.5, 1.0), 0.0, (1.0, -0.2)), ((1.6, -1.8, 1.0), -0.7, (0.8, 0.6)),
             ((-0.4, 0.2, 1.0), 0.0, (1.0, 0.0))]
    kept = 0
    for position, yaw, (vx, vy) in cases:
        a = indexed.clamped_command(position, yaw, (vx, vy, 0.0, 0.0))
        assert a == full.clamped_command(position, yaw, (vx, vy, 0.0, 0.0))
        kept += a.kept_out
    assert kept >= 3


# -- big arenas ---------------------------------------------------------------------------------------------

GRID = 101  # 101 x 101 posts, 0.99 m apart, in a 100 x 100 m hall: 10,201 less the few by the stand-in's path


def big_arena_table(grid: int = GRID) -> dict:
    """A 100 x 100 m hall with a post every metre, clear of the stand-in flight's line (-3, 0) -> (-1.5, -2.5)."""
    posts = []
    for i in range(grid):
        for j in range(grid):
            x, y = -49.5 + i * 0.99, -49.5 + j * 0.99
            # distance to the segment the stand-in flies, and to the start and goal
            ax, ay, bx, by = -3.0, 0.0, -1.5, -2.5
            t = max(0.0, min(1.0, ((x - ax) * (bx - ax) + (y - ay) * (by - ay)) / ((bx - ax) ** 2 + (by - ay) ** 2)))
            if math.hypot(x - ax - t * (bx - ax), y - ay - t * (by - ay)) < 1.2:
                continue
            posts.append({"shape": "cylinder", "position": [x, y], "radius": 0.05, "height": 2.0})
    return {"name": "hall", "bounds": {"min": [-50.0, -50.0, 0.0], "max": [50.0, 50.0, 4.0]},
            "start": {"position": [-3.0, 0.0], "yaw_deg": 0.0},
            "goals": {"box": {"position": [-1.5, -2.5, 0.5], "radius": 0.5}}, "obstacles": posts}


@pytest.fixture(scope="module")
def hall():
    return parse_arena(big_arena_table(), "tests/hall-10k.toml")


def test_ten_thousand_obstacles_cost_a_decision_a_fraction_of_its_budget(hall):
    from tello_npe.flight.fly import ARENA_BUDGET_FRACTION, VIDEO_RATE_HZ, arena_check_seconds

    assert len(hall.obstacles) >= 10_000
    sup = Supervisor(SupervisorConfig(), Geofence.from_bounds(hall.bounds_min, hall.bounds_max, 0.3),
                     obstacles=hall.obstacles, body_radius=0.1, hold_horizon=RC_HOLD_S)
    points = [(-3.0, 0.0, 1.0), (-2.25, -1.25, 1.0), (10.3, 10.6, 1.0)]  # start, the way, among the posts
    seconds = arena_check_seconds(sup, ObstacleIndex(hall.obstacles), points, 0.1)
    assert seconds < ARENA_BUDGET_FRACTION / VIDEO_RATE_HZ / 4, seconds  # measured ~0.4 ms
    full = Supervisor(SupervisorConfig(), sup.geofence, obstacles=hall.obstacles, body_radius=0.1,
                      hold_horizon=RC_HOLD_S)
    _everything(full.index)
    for p in points:  # and the commands are the ones over every obstacle
        for yaw in (0.0, 1.0, 2.5):
            assert sup.clamped_command(p, yaw, (1.0, 0.1, 0.0, 0.0)) == full.clamped_command(p, yaw, (1.0, 0.1, 0, 0))


def test_the_verdict_refuses_over_the_budget_warns_over_the_target_and_names_the_arena():
    from tello_npe.flight.fly import arena_cost_verdict

    refusal, warning = arena_cost_verdict(0.2, 1 / 30, "arenas/hall.toml", "hall", 10201)
    assert warning is None and "arena 'hall' (arenas/hall.toml, 10201 obstacles)" in refusal
    assert "200.0 ms per decision" in refusal and "8.3 ms" in refusal
    refusal, warning = arena_cost_verdict(0.003, 1 / 30, "arenas/hall.toml", "hall", 10201)
    assert refusal is None and warning.startswith("WARNING: arena 'hall'") and "3.0 ms" in warning
    assert arena_cost_verdict(0.0002, 1 / 30, "x.toml", "x", 3) == (None, None)


def _stand_in(tmp_path, arena, goal="-1.5,-2.5", obstacles=None, guard=None):
    """test_fly_loop's stand-in drone and Motive in `arena`, the supervisor knowing `obstacles` (the arena's)."""
    from test_fly_loop import StandInDrone, StandInMotive

    from tello_npe.flight.fly import Flight, FlightSettings, FrameSlot, parse_goal
    from tello_npe.flight.reference_policy import build
    from tello_npe.policy.runtime import Policy

    drone = StandInDrone()
    wake = threading.Event()
    frames = FrameSlot(wake)
    flight = Flight(arena=arena, goal=parse_goal(goal, arena), link=drone, poses=StandInMotive(drone),
                    policy=Policy(build(tmp_path / "seeker.onnx", image_size=32)), model_error=None,
                    supervisor_config=SupervisorConfig(geofence_margin=arena.geofence_margin),
                    settings=FlightSettings(rate_hz=30.0),  # a decision every frame: the loop's heaviest rate
                    drone="tello1", dry_run=False, log_path=tmp_path / "loop.mcap",
                    metadata={"twin": False}, obstacles=arena.obstacles if obstacles is None else obstacles,
                    body_radius=0.1, wake=wake, frames=frames, quiet=True, guard=guard)
    stop = threading.Event()

    def camera():
        rgb = np.full((72, 96, 3), 90, np.uint8)
        while not stop.wait(1 / 30):
            frames.put(rgb, time.perf_counter())

    threading.Thread(target=camera, daemon=True).start()
    return flight, drone, stop


def test_a_ten_thousand_obstacle_arena_flies_at_the_video_rate(tmp_path, hall):
    flight, drone, stop = _stand_in(tmp_path, hall)
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == 0 and str(flight.supervisor.outcome) == "success", flight.supervisor.outcome
    assert flight.arena_check_ms is not None and flight.arena_check_ms < 2.0
    flying = [t for t in flight.supervisor.transitions if t.state is State.FLYING]
    assert flight.decisions > 20
    # every frame that came while flying was decided on (none left behind in the slot for a slow tick)
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    data = read_flight_log(tmp_path / "loop.mcap")
    pol = data.topic(flog.POLICY)
    rate = (len(pol) - 1) / ((pol[-1].log_time - pol[0].log_time) / 1e9)
    assert rate > 20.0, f"{rate:.1f} decisions/s against 30 frames/s ({len(flying)} FLYING transitions)"
    assert not any("obstacle checks" in m.data.message for m in data.topic(flog.EVENTS))


def test_an_arena_over_the_loops_budget_is_refused_before_takeoff(tmp_path, hall, monkeypatch):
    import tello_npe.flight.fly as fly

    monkeypatch.setattr(fly, "ARENA_BUDGET_FRACTION", 1e-7)  # any arena is over a budget of 3 ns
    flight, drone, stop = _stand_in(tmp_path, hall)
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == fly.EXIT_REFUSED and not drone.sent
    outcome = str(flight.supervisor.outcome)
    assert outcome.startswith("refused: ") and "arena 'hall' (tests/hall-10k.toml, " in outcome
    assert f"{len(hall.obstacles)} obstacles)" in outcome and "obstacle checks take" in outcome


# -- the loop ---------------------------------------------------------------------------------------------


class OrderGuard:
    """A GuardLink that notes when it was told, against the commands the stand-in drone got."""

    took_over = None

    def __init__(self):
        self.order: list = []

    def beat(self, mode, state):
        self.order.append(("beat", state))

    def end(self, mode, state):
        pass


def test_the_heartbeat_goes_after_the_command_and_the_policy_is_warm_before_its_first_decision(tmp_path):
    guard = OrderGuard()
    flight, drone, stop = _stand_in(tmp_path, LAB, obstacles=(), guard=guard)
    sent = drone.send_rc

    def send_rc(*values):
        guard.order.append(("rc",))
        sent(*values)

    drone.send_rc = send_rc
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == 0
    flying = [i for i, e in enumerate(guard.order) if e == ("beat", "FLYING")]
    assert flying and all(guard.order[i - 1] == ("rc",) for i in flying)  # each tick: its rc, then its beat
    assert flight.warm_ups > 0  # inferences before the first decision, not logged as decisions
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    assert len(read_flight_log(tmp_path / "loop.mcap").topic(flog.POLICY)) == flight.decisions


def _scan(history, t, depth, interval):
    """fly._stack_stamps as it was: a backwards scan per stacked frame."""
    out = []
    for k in range(depth - 1, -1, -1):
        target = t - k * interval
        chosen = history[0][1]
        for stamp, ns in reversed(history):
            if stamp <= target + 1e-9:
                chosen = ns
                break
        out.append(chosen)
    return out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.001, 0.2), min_size=1, max_size=80), st.integers(1, 6), st.floats(0.05, 1.0),
       st.floats(-0.5, 1.0))
def test_the_stack_stamps_by_bisection_are_the_scans(gaps, depth, interval, ahead):
    from tello_npe.flight.fly import _stack_stamps

    times = np.cumsum(gaps).tolist()
    history = [(t, k) for k, t in enumerate(times)]
    for t in (times[-1], times[-1] + ahead, times[len(times) // 2], times[0] - 0.1):
        assert _stack_stamps(history, t, depth, interval) == _scan(history, t, depth, interval)
