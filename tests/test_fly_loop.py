"""The flight loop (`Flight`) against a stand-in drone and Motive in this process: no UDP, no djitellopy.

The stand-ins are only the drone (kinematic, answering takeoff/land at once) and Motive (its poses); the
loop, the supervisor, the policy runtime, the observation code and the MCAP log are the real ones. This
covers what the `--sim` tests cannot reach cheaply: an exception inside the loop, and a loop that keeps
failing.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from mocap.wire import Pose
from tello_npe.arena import load_arena
from tello_npe.flight import log as flog
from tello_npe.flight.fly import FlightSettings, Flight, FrameSlot, parse_goal
from tello_npe.flight.log import read_flight_log
from tello_npe.flight.supervisor import State, SupervisorConfig

pytest.importorskip("onnx")


class StandInDrone:
    """Takes rc as velocity (0.04 m/s per unit), takeoff/land in 0.2 s, a state packet per poll."""

    def __init__(self):
        self.position = np.array([-3.0, 0.0, 0.0])
        self.velocity = np.zeros(3)
        self.takeoff_result = None
        self.land_confirmed = False
        self.sent: list = []
        self._t = time.perf_counter()
        self._lock = threading.Lock()

    def step(self) -> None:
        with self._lock:
            now = time.perf_counter()
            self.position += self.velocity * (now - self._t)
            self._t = now

    def poll_state(self, now):
        return {"bat": 80, "h": int(self.position[2] * 100)}, 0.01, True

    def send_rc(self, a, b, c, d):
        self.step()
        self.sent.append(("rc", a, b, c, d))
        with self._lock:
            self.velocity = np.array([b * 0.04, -a * 0.04, c * 0.01])  # yaw stays 0: body = world

    def request_takeoff(self):
        self.sent.append(("takeoff",))
        self.position[2] = 1.0
        self.takeoff_result = "ok"

    def request_land(self):
        self.sent.append(("land",))
        with self._lock:
            self.velocity[:] = 0
            self.position[2] = 0.0
        self.land_confirmed = True

    def land_now(self):
        self.sent.append(("land-now",))

    def emergency(self):
        self.sent.append(("emergency",))


class StandInMotive:
    def __init__(self, drone: StandInDrone, fail_after: int | None = None, fail_always_after: int | None = None,
                 orientation=(0.0, 0.0, 0.0, 1.0)):
        self.drone, self.calls, self.frame = drone, 0, 0
        self.fail_after, self.fail_always_after = fail_after, fail_always_after
        self.orientation = orientation  # of the rigid body; the stand-in drone's nose is always along +x

    def latest_with_age(self, name):
        self.calls += 1
        if self.fail_after is not None and self.calls == self.fail_after:
            raise RuntimeError("mocap exploded")
        if self.fail_always_after is not None and self.calls >= self.fail_always_after:
            raise RuntimeError("mocap keeps exploding")
        self.drone.step()
        self.frame += 1
        return Pose(name, 1, self.frame, 0, tuple(self.drone.position), self.orientation), 0.005

    events: tuple[str, ...] = ()

    def take_events(self):
        """What mocap.pose_source.PoseSource reports (forgeries, refused samples): `events`, once."""
        out, self.events = list(self.events), ()
        return out

    def counters(self):
        return {"received": self.calls, "rejected": 0, "unauthenticated": 0, "forgeries": 0}


SEEKER = object()
"""`_flight`'s default policy: the reference goal seeker at 32 px."""


def _flight(tmp_path, motive_kw: dict, settings: FlightSettings = FlightSettings(), stream=None, goal_stack=1,
            policy=SEEKER, model_error=None, obstacles=(), goal_input="goal", **flight_kw):
    """A Flight of the stand-in drone and Motive in lab to (-1.5, -2.5), fed 30 Hz frames until `stop` is set:
    (flight, drone, stop). `policy` None with a `model_error` is a model that failed to load; `obstacles` are
    what the supervisor knows; `goal_input` the seeker card's; `flight_kw` go to Flight (e.g. guard)."""
    from tello_npe.flight.reference_policy import build
    from tello_npe.policy.runtime import Policy

    arena = load_arena("lab")
    drone = StandInDrone()
    wake = threading.Event()
    frames = FrameSlot(wake)
    if policy is SEEKER:
        policy = Policy(build(tmp_path / "seeker.onnx", image_size=32, goal_stack=goal_stack, goal_input=goal_input))
    flight = Flight(arena=arena, goal=parse_goal("-1.5,-2.5", arena), link=drone,
                    poses=StandInMotive(drone, **motive_kw), policy=policy, model_error=model_error,
                    supervisor_config=SupervisorConfig(), settings=settings, drone="tello1", dry_run=False,
                    log_path=tmp_path / "loop.mcap", metadata={"twin": False, "drone": "tello1"}, obstacles=obstacles,
                    body_radius=0.1, wake=wake, frames=frames, quiet=stream is None,
                    **({} if stream is None else {"stream": stream}), **flight_kw)
    stop = threading.Event()

    def camera():  # 30 Hz frames
        rgb = np.full((72, 96, 3), 90, np.uint8)
        while not stop.wait(1 / 30):
            frames.put(rgb, time.perf_counter())

    threading.Thread(target=camera, daemon=True).start()
    return flight, drone, stop


def test_pose_source_events_reach_the_log_and_its_counters_the_summary(tmp_path):
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    flight, drone, stop = _flight(tmp_path, {})
    forgery = "mocap: tello1: pose refused (jump of 4.20 m in 0.01 s): counted as a forgery, tracking lost"
    flight.poses.events = (forgery,)
    try:
        flight.run()
    finally:
        stop.set()
    data = read_flight_log(tmp_path / "loop.mcap")
    logged = [(type(m.data).Level.Name(m.data.level), m.data.message) for m in data.topic(flog.EVENTS)]
    assert ("WARNING", forgery) in logged
    assert data.summary["poses"]["rejected"] == 0 and data.summary["poses"]["received"] > 10


@pytest.mark.parametrize("body_yaw, offset", [(0.0, 0.0), (-math.pi / 2, math.pi / 2)], ids=["aligned", "askew"])
def test_the_loop_flies_the_stand_in_to_the_goal(tmp_path, body_yaw, offset):
    """askew: the drone's rigid body was created with its x axis 90 degrees right of the nose (mocap yaw -90
    deg); `yaw_offset_deg = 90` puts the heading back, and the flight reaches the goal as the aligned one does."""
    from tello_npe.geometry import quaternion_from_yaw

    flight, drone, stop = _flight(tmp_path, {"orientation": quaternion_from_yaw(body_yaw)},
                                  FlightSettings(yaw_offset=offset))
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == 0 and str(flight.supervisor.outcome) == "success"
    assert math.hypot(drone.position[0] + 1.5, drone.position[1] + 2.5) < 0.5
    kinds = [s[0] for s in drone.sent]
    assert kinds[0] == "takeoff" and kinds[-1] == "land" and kinds.count("rc") > 20


def _fly_round_a_mapped_wall(tmp_path):
    """A route seeker's flight in lab to (-1.5, -2.5) behind a mapped wall from the west side to x = -0.5:
    (flight, drone, exit status, the wall)."""
    from tello_npe.arena import Box

    wall = Box(-2.25, -1.2, (3.5, 0.15, 2.0), kind="wall")
    flight, drone, stop = _flight(tmp_path, {}, obstacles=(wall,), goal_input="route")
    try:
        code = flight.run()
    finally:
        stop.set()
    return flight, drone, code, wall


def test_a_route_policy_flies_through_the_door_of_a_mapped_wall_to_the_goal(tmp_path):
    """Card goal_features.input "route": the goal (-1.5, -2.5) lies behind a mapped wall across the room from the
    west side to x = -0.5; the flight plans the route through the door (tello_npe.route.WallRoute), feeds the
    seeker the carrot's bearing, and the seeker, which only steers by that bearing, reaches the goal without
    coming near the wall. Each decision's logged goal vector is the route's at its logged pose."""
    from tello_npe.route import WallRoute, obstacle_distance

    flight, drone, code, wall = _fly_round_a_mapped_wall(tmp_path)
    assert code == 0 and str(flight.supervisor.outcome) == "success"
    assert len(flight.route_plans) == 1  # a fixed goal: planned once, before takeoff
    data = read_flight_log(tmp_path / "loop.mcap")
    pol = [m.data for m in data.topic(flog.POLICY)]
    xs = np.array([r["position"][0] for r in pol])
    ys = np.array([r["position"][1] for r in pol])
    assert xs.max() > -0.5  # it went round the wall's end, through the door
    assert float(obstacle_distance(wall, xs, ys, 1.0).min()) > 0.3
    arena = load_arena("lab")
    route = WallRoute.plan(arena.bounds_min, arena.bounds_max, arena.collision_clearance, (wall,), (-1.5, -2.5),
                           flight.goal_radius, 1.0)
    blocked = 0
    for r in pol:
        assert (r["distance"], r["bearing"]) == pytest.approx(route.goal_vector(r["position"][:2], r["yaw"]))
        blocked += route.sight_blocked(r["position"][:2])
    assert 0 < blocked < len(pol)  # the carrot behind the wall, the goal itself once it was in sight
    assert any("route planned" in m.data.message for m in data.topic(flog.EVENTS))
    assert data.summary["route_plans_ms"] == [pytest.approx(flight.route_plans[0], abs=0.1)]

    # replay: a goal-input policy is fed the goal itself, rebuilt from each decision's logged pose; the route
    # policy flown gets the logged vectors back; a log without the pose cannot rebuild another input
    from tello_npe.flight.reference_policy import build
    from tello_npe.flight.replay import agreement, goal_input_of, logged_goal_vector
    from tello_npe.geometry import goal_vector
    from tello_npe.policy.runtime import Policy

    assert goal_input_of(data, "route") is logged_goal_vector
    as_goal = goal_input_of(data, "goal")
    for r in pol:
        assert as_goal(r) == goal_vector(r["position"][:2], r["yaw"], (-1.5, -2.5))
    with pytest.raises(ValueError, match="do not record the pose and goal"):
        as_goal({"distance": 1.0, "bearing": 0.0})
    seeker = Policy(build(tmp_path / "goal-seeker.onnx", image_size=32))
    report = agreement(data, seeker)
    assert report["decisions"] == len(pol) and "its goal input (goal) rebuilt from the logged poses" in report["observations"]
    assert report["lateral"] < 0.9  # behind the wall, the goal seeker would have slid the other way


@pytest.mark.quiet  # which frames a loaded machine decides on moves the stack's frames off the logged ones
def test_a_policy_that_stacks_goal_vectors_gets_them_at_its_frames_times(tmp_path):
    """Card goal_features.stack 4: the flight feeds the goal vectors of the frames' times, oldest first, and the
    newest last (the stand-in steers by the last two features and still reaches the goal)."""
    from tello_npe.observation import goal_features

    flight, drone, stop = _flight(tmp_path, {}, FlightSettings(rate_hz=30.0), goal_stack=4)  # every frame
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == 0 and str(flight.supervisor.outcome) == "success"
    pol = [m.data for m in read_flight_log(tmp_path / "loop.mcap").topic(flog.POLICY)]
    assert len(pol) > 30 and all(len(r["goal_features"]) == 8 for r in pol)
    newest = {r["frame_ns"]: r["goal_features"][-2:] for r in pol}
    interval_ns = 0.3e9  # the reference card: frames one 0.3 s step apart
    for r in pol[len(pol) // 2:]:
        assert r["goal_features"][-2:] == pytest.approx(list(goal_features(r["distance"], r["bearing"], 10.0)))
        for k, older in zip((3, 2, 1), (r["goal_features"][0:2], r["goal_features"][2:4], r["goal_features"][4:6])):
            before = [t for t in newest if t <= r["frame_ns"] - k * interval_ns + 1e3]  # newest at or before
            assert before, "the flight ran long enough to fill the stack"
            assert older == pytest.approx(newest[max(before)], abs=1e-6)


def test_an_exception_in_the_loop_lands(tmp_path):
    flight, drone, stop = _flight(tmp_path, {"fail_after": 40})
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == 1
    assert str(flight.supervisor.outcome) == "aborted: exception: RuntimeError: mocap exploded"
    assert ("land",) in drone.sent and flight.supervisor.state is State.LANDED
    data = read_flight_log(tmp_path / "loop.mcap")
    assert data.complete
    assert any("exception: RuntimeError: mocap exploded" in m.data.message for m in data.topic(flog.EVENTS))
    assert data.summary["outcome"] == "aborted: exception: RuntimeError: mocap exploded"


def test_a_loop_that_keeps_failing_lands_by_hand_and_still_closes_its_log(tmp_path):
    flight, drone, stop = _flight(tmp_path, {"fail_always_after": 40})
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == 1
    assert drone.sent.count(("land-now",)) >= 3
    # every failed tick stopped the drone at once; the hand landing came after the configured 5 failures
    first_land = drone.sent.index(("land-now",))
    hovers = [i for i, c in enumerate(drone.sent) if c == ("rc", 0, 0, 0, 0)]
    assert drone.sent[first_land - 1] == ("rc", 0, 0, 0, 0)
    assert len([i for i in hovers if i < first_land]) >= FlightSettings().failures_before_hand_landing
    data = read_flight_log(tmp_path / "loop.mcap")
    assert data.complete and data.summary is not None


@pytest.mark.parametrize("settings, low, high", [(FlightSettings(), 2.8, 3.45), (FlightSettings(rate_hz=10.0), 8.0, 10.5)],
                         ids=["the card's step", "a configured 10 Hz"])
def test_the_policy_decides_once_per_its_training_step_or_at_a_configured_rate(tmp_path, settings, low, high):
    """The reference card's step is 0.3 s: by default the loop ticks at every 30 Hz frame but decides about 3.3
    times a second; `rate_hz` sets another rate. The first decision's stack is that decision's frame alone (the
    policy's episode starts in the air)."""
    flight, drone, stop = _flight(tmp_path, {}, settings)
    try:
        code = flight.run()
    finally:
        stop.set()
    assert code == 0
    pol = read_flight_log(tmp_path / "loop.mcap").topic(flog.POLICY)
    rate = (len(pol) - 1) / ((pol[-1].log_time - pol[0].log_time) / 1e9)
    assert low <= rate <= high, rate
    assert len(set(pol[0].data["stack_ns"])) == 1


def test_the_status_line_shows_state_goal_action_rate_latency_battery_and_pose_age(tmp_path):
    import io
    import re

    out = io.StringIO()
    flight, drone, stop = _flight(tmp_path, {}, stream=out)
    try:
        flight.run()
    finally:
        stop.set()
    lines = [line for line in out.getvalue().splitlines() if line.startswith("FLYING")]
    assert lines
    line = lines[len(lines) // 2]
    assert re.search(r"goal \d+\.\d m \| fwd [+-]\d\.\d lat [+-]\d\.\d m/s \| decision \d+\.\d ms \| loop \d+ Hz \| "
                     r"battery 80% \| pose age \d+ ms", line), line


def test_a_route_that_cannot_be_planned_refuses_the_flight_before_takeoff(tmp_path, monkeypatch):
    """Planning the route policy's goal input fails (here: forced): a preflight error, no takeoff, a closed log
    that says why; a plan that fails in the air is a policy fault, which lands (the supervisor's rule)."""
    from tello_npe.route import WallRoute

    def broken(*args, **kwargs):
        raise RuntimeError("geodesic_distance: not converged")

    monkeypatch.setattr(WallRoute, "plan", classmethod(lambda cls, *a, **k: broken()))
    flight, drone, code, _ = _fly_round_a_mapped_wall(tmp_path)
    assert code != 0 and ("takeoff",) not in drone.sent
    assert any("route to the goal (-1.50, -2.50) not planned" in e for e in flight.preflight_errors)
    events = [m.data.message for m in read_flight_log(tmp_path / "loop.mcap").topic(flog.EVENTS)]
    assert any("not converged" in m for m in events)
