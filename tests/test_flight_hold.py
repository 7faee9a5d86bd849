"""Altitude and heading hold: one definition for training and flight.

The same (z, yaw, altitude, heading) states go through the training environment's code path (the function
`sim/envs.py` calls, and a real `TelloNPEEnv.step`) and through the flight's decision path (`Flight._decide` on
a real Flight, whose pure part is `fly.command_velocity`); both must ask for the same (vz, yaw rate). The
flight caps the hold at the supervisor's limits (which the supervisor would clamp anyway): the states below
the caps must agree exactly, those above them agree once the environment's command is capped the same way.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from tello_npe import actions
from tello_npe.arena import load_arena
from tello_npe.flight.fly import Flight, FlightSettings, FrameSlot, command_velocity, load_config, parse_goal
from tello_npe.flight.supervisor import SupervisorConfig, SupervisorConfigError
from tello_npe.geometry import goal_vector

CFG = SupervisorConfig()
LAB = load_arena("lab")

# (z, yaw, altitude, heading): climbs, descents, both ways round, across the ±pi seam; all below the caps
STATES = [
    (1.0, 0.0, 1.0, 0.0),
    (0.9, 0.1, 1.0, 0.0),
    (1.2, -0.3, 1.0, 0.0),
    (0.85, 0.2, 1.1, 0.35),
    (1.05, 3.05, 1.0, -3.1),  # heading just across the seam: a small turn, not a full one
    (0.95, -3.12, 1.0, 3.12),
    (1.3, 1.5, 1.4, 1.3),
    (0.8, -1.0, 0.8, -1.2),
]
# beyond the supervisor's caps (0.5 m/s, 90 deg/s): far below the altitude, facing away from the heading
BEYOND = [(0.2, 0.0, 1.0, 0.0), (1.0, 2.0, 1.0, 0.0), (1.9, -2.5, 1.0, 0.5)]


def _flight(tmp_path, altitude: float):
    """A real Flight around the reference policy, with nothing connected: only `_decide` is called."""
    pytest.importorskip("onnx")
    from tello_npe.flight.reference_policy import build
    from tello_npe.policy.runtime import Policy

    policy = Policy(build(tmp_path / f"seeker-{altitude}.onnx", image_size=16))
    wake = threading.Event()
    flight = Flight(arena=LAB, goal=parse_goal("2,0", LAB), link=None, poses=None, policy=policy,
                    model_error=None, supervisor_config=CFG, settings=FlightSettings(altitude=altitude),
                    drone="tello1", dry_run=True, log_path=tmp_path / f"hold-{altitude}.mcap",
                    metadata={"twin": False}, obstacles=(), body_radius=0.1, wake=wake, frames=FrameSlot(wake),
                    quiet=True)
    return flight


def _flight_hold(tmp_path, states) -> list[tuple[float, float]]:
    """(vz, yaw rate) that Flight._decide asks for in each state."""
    out, flights = [], {}
    try:
        for z, yaw, altitude, heading in states:
            flight = flights.get(altitude) or flights.setdefault(altitude, _flight(tmp_path, altitude))
            flight._heading = heading
            t = time.perf_counter()
            flight._stack.push(t, np.zeros((16, 16, 3), np.uint8))
            flight._stack_stamps.append((t, flight.ns(t)))  # as tick() does
            velocity, record = flight._decide(t, (0.0, 0.0, z), yaw, (2.0, 0.0, 0.0), goal_vector)
            assert record["velocity"] == list(velocity)
            out.append((velocity[2], velocity[3]))
    finally:
        for flight in flights.values():
            flight.log.close()
    return out


def _env_hold(states) -> list[tuple[float, float]]:
    """(vz, yaw rate) of the function the training environment calls, called as it calls it."""
    import sim.envs

    return [sim.envs.body_command(actions.HOVER_INDEX, actions.HOVER_INDEX, z, yaw, altitude=altitude, heading=heading,
                                  max_speed=1.0)[2:] for z, yaw, altitude, heading in states]


def _capped(v: tuple[float, float]) -> tuple[float, float]:
    return (max(-CFG.max_vertical_speed, min(CFG.max_vertical_speed, v[0])),
            max(-CFG.max_yaw_rate, min(CFG.max_yaw_rate, v[1])))


def test_the_environment_and_the_flight_command_the_same_hold(tmp_path):
    env = _env_hold(STATES)
    assert all(abs(vz) < CFG.max_vertical_speed and abs(wz) < CFG.max_yaw_rate for vz, wz in env)
    assert any(abs(vz) > 0.1 for vz, _ in env) and any(abs(wz) > 0.2 for _, wz in env)  # the states matter
    assert _flight_hold(tmp_path, STATES) == env  # exactly: one function
    # the seam: a 0.06 rad turn the short way, not a 6.2 rad one
    assert env[4][1] == pytest.approx(actions.HEADING_GAIN * (2 * math.pi - 6.15), abs=1e-9)


def test_beyond_the_supervisors_caps_the_flight_asks_for_the_environments_command_capped(tmp_path):
    env = _env_hold(BEYOND)
    assert all(abs(vz) > CFG.max_vertical_speed or abs(wz) > CFG.max_yaw_rate for vz, wz in env)
    assert _flight_hold(tmp_path, BEYOND) == [_capped(v) for v in env]


def test_a_training_episode_s_states_get_the_same_hold_in_flight(tmp_path, monkeypatch):
    """Record what a real TelloNPEEnv.step holds with (the drone turned off its heading and below its altitude
    first, so that the hold works), then ask the flight's decision for the same states."""
    pytest.importorskip("pybullet")
    import sim.envs

    calls: list = []
    real = sim.envs.body_command

    def spy(forward, lateral, z, yaw, **kw):
        result = real(forward, lateral, z, yaw, **kw)
        calls.append(((z, yaw, kw["altitude"], kw["heading"]), result[2:]))
        return result

    monkeypatch.setattr(sim.envs, "body_command", spy)
    env = sim.envs.TelloNPEEnv("lab", image_size=16, frame_stack=1, seed=3)
    try:
        env.reset(seed=3)
        twin = env.twin
        twin.reset(layout=twin.layout, flying=True, altitude=0.75)  # below the held 1.0 m
        twin.set_velocity_target(0.0, 0.0, 0.0, 0.6)
        twin.step(0.6)  # turned off the heading it holds
        for _ in range(12):
            env.step(np.array([actions.HOVER_INDEX, actions.HOVER_INDEX]))
    finally:
        env.close()
    states = [args for args, _ in calls]
    assert len(states) == 12 and states[0][2] == env.altitude
    assert abs(calls[0][1][0]) > 0.2 and abs(calls[0][1][1]) > 0.3
    assert _flight_hold(tmp_path, states) == [_capped(result) for _, result in calls]


def test_command_velocity_is_the_action_mapping_and_the_hold():
    v = command_velocity(4, 1, 0.9, 0.2, 0.0, altitude=1.0, max_speed=1.0, max_vertical_speed=0.5,
                         max_yaw_rate=math.radians(90))
    assert v[:2] == actions.action_to_velocity(4, 1, 1.0) == (1.0, -0.5)
    assert v[2:] == actions.hold_altitude_and_heading(0.9, 0.2, 1.0, 0.0)
    assert v[2] == pytest.approx(1.5 * 0.1) and v[3] == pytest.approx(-2.0 * 0.2)


def test_the_shared_hold_limits_but_keeps_a_nan():
    assert actions.hold_altitude_and_heading(0.0, 0.0, 1.0, 0.0, 0.5, 1.0) == (0.5, 0.0)
    assert actions.hold_altitude_and_heading(0.0, 1.0, 0.0, 0.0, 0.5, 1.0) == (0.0, -1.0)
    vz, _ = actions.hold_altitude_and_heading(math.nan, 0.0, 1.0, 0.0, 0.5, 1.0)
    assert math.isnan(vz)


@pytest.mark.parametrize("key", ["kp_altitude", "kp_heading"])
def test_a_config_that_still_sets_a_hold_gain_is_refused(tmp_path, key):
    p = tmp_path / "old.toml"
    p.write_text(f"[flight]\nrate_hz = 10\n{key} = 1.0\n")
    with pytest.raises(SupervisorConfigError) as e:
        load_config(str(p), LAB)
    text = str(e.value)
    assert str(p) in text and f"key '{key}'" in text and "training definition" in text
    assert not hasattr(FlightSettings(), key)
