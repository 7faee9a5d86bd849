"""Surprise obstacles: boxes in the twin that the arena file (and so the flight's supervisor) does not have.

The placement (`sim.surprise.surprise_layout`) is pure and seeded; the rig (`SimStack`) holds N more obstacles than
it hands the supervisor; and a flight that hits one is reported as a collision by its summary and its log,
because the twin says it crashed, although the supervisor never knew the box was there.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sim.stack import SimStack
from sim.surprise import SURPRISE_CORRIDOR, SURPRISE_KEEP_CLEAR, SURPRISE_SPACING, flight_layout, surprise_layout
from tello_npe.arena import load_arena, parse_arena
from tello_npe.geometry import horizontal_nearest_point

LAB = load_arena("lab")


def _line_distance(x, y, a, b) -> float:
    (ax, ay), (bx, by) = a, b
    t = ((x - ax) * (bx - ax) + (y - ay) * (by - ay)) / ((bx - ax) ** 2 + (by - ay) ** 2)
    t = min(1.0, max(0.0, t))
    return math.hypot(x - ax - t * (bx - ax), y - ay - t * (by - ay))


@pytest.mark.parametrize("seed", range(8))
def test_surprises_stand_in_the_way_clear_of_start_goal_and_the_mapped_obstacles(seed):
    layout = LAB.sample_layout(np.random.default_rng(seed))
    new, boxes = surprise_layout(LAB, layout, 2, seed)
    assert len(boxes) == 2 and new.obstacles == (*layout.obstacles, *boxes)  # appended: the mapped ones unchanged
    assert (new.start_xy, new.start_yaw, new.goal) == (layout.start_xy, layout.start_yaw, layout.goal)
    start, goal = layout.start_xy, layout.goal.position[:2]
    for b in boxes:
        assert b.shape == "box" and b.kind == "surprise"
        assert 0.45 <= b.size[0] <= 0.55 and 0.45 <= b.size[1] <= 0.55 and 1.2 <= b.size[2] <= 1.8
        for p in (start, goal):
            assert horizontal_nearest_point(*p, b)[2] >= SURPRISE_KEEP_CLEAR
        r = 0.5 * math.hypot(b.size[0], b.size[1])
        for o in new.obstacles:
            if o is not b:
                assert horizontal_nearest_point(b.x, b.y, o)[2] >= r + SURPRISE_SPACING - 1e-9
        assert _line_distance(b.x, b.y, start, goal) <= SURPRISE_CORRIDOR + 1e-9  # in the way
    assert LAB.is_feasible(new)
    assert surprise_layout(LAB, layout, 2, seed) == (new, boxes)  # seeded
    assert surprise_layout(LAB, layout, 2, seed + 100)[1] != boxes


def test_the_line_ends_at_the_flights_own_goal():
    layout = LAB.sample_layout(np.random.default_rng(0))
    target = (-1.5, -2.5)
    _, boxes = surprise_layout(LAB, layout, 1, 0, target=target)
    assert _line_distance(boxes[0].x, boxes[0].y, layout.start_xy, target) <= SURPRISE_CORRIDOR + 1e-9
    assert horizontal_nearest_point(*target, boxes[0])[2] >= SURPRISE_KEEP_CLEAR


def test_a_room_too_small_for_them_says_so():
    tiny = parse_arena({"name": "tiny", "bounds": {"min": [0, 0, 0], "max": [3.2, 2.2, 3]},
                        "start": {"position": [0.8, 1.1]},
                        "goals": {"g": {"position": [2.4, 1.1, 0.5], "radius": 0.5}}})
    layout = tiny.sample_layout(np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"--surprise 1: only 0 surprise obstacle\(s\) fit in arena 'tiny'"):
        surprise_layout(tiny, layout, 1, 0, tries=60)
    assert surprise_layout(tiny, layout, 0, 0) == (layout, ())


def test_a_flights_layout_is_its_seeds_draw_with_the_surprises_appended():
    layout, boxes = flight_layout(LAB, 7, "box", 2)
    drawn = LAB.sample_layout(np.random.default_rng(7), "box")
    assert layout == surprise_layout(LAB, drawn, 2, 7)[0] and len(boxes) == 2
    assert flight_layout(LAB, 7, "box") == (drawn, ())
    with pytest.raises(ValueError, match="--surprise 40"):
        flight_layout(LAB, 7, "box", 40)


def test_the_rig_holds_more_obstacles_than_it_hands_the_supervisor():
    """The simulated devices themselves (their own process; no djitellopy here)."""
    pytest.importorskip("pybullet")
    plain = SimStack(arena="lab", seed=5, faults=None, host="127.0.0.24", tello_port=9885).start()
    try:
        mapped_alone = plain.obstacles
    finally:
        plain.stop()
    rig = SimStack(arena="lab", seed=5, faults=None, host="127.0.0.24", tello_port=9885, surprise=2).start()
    try:
        assert len(rig.obstacles) == len(LAB.obstacles) + 2 == len(rig.mapped_obstacles) + 2
        assert rig.mapped_obstacles == mapped_alone  # the same seeded layout, the surprises appended
        assert rig.obstacles[-2:] == rig.surprise_obstacles and len(rig.surprise_obstacles) == 2
        assert all(o.kind == "surprise" for o in rig.surprise_obstacles)
        # the layout is sim.surprise.flight_layout's, which the twin's stand-in for these flights flies
        drawn, boxes = flight_layout(LAB, 5, None, 2)
        assert [(round(o.x, 6), round(o.y, 6)) for o in rig.obstacles] == \
            [(round(o.x, 6), round(o.y, 6)) for o in drawn.obstacles]
        truth = rig.report()
        assert truth["crashed"] is False and truth["collided_with"] is None
    finally:
        rig.stop()


@pytest.mark.tello
@pytest.mark.slow
def test_a_flight_into_a_surprise_box_is_reported_as_a_collision(tmp_path):
    """The goal seeker flies straight at the goal of an empty room; the surprise box (seed 0) stands on its line.
    The supervisor knows no obstacle (no keep-out ever), the twin crashes, and the summary, the exit status and
    the log all say it was a collision with the surprise box."""
    from test_fly import OPEN_ARENA, fly

    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log
    from tello_npe.flight.reference_policy import build

    model = build(tmp_path / "seeker.onnx")
    arena = tmp_path / "open.toml"
    arena.write_text(OPEN_ARENA)
    log_path = tmp_path / "surprise.mcap"
    code, out, err, twin = fly("--arena", str(arena), "--goal=3.0,0.0", "--model", str(model), "--seed", "0",
                               "--surprise", "1", "--log", str(log_path))
    assert code == 1, err[-3000:]
    assert twin["crashed"] and twin["crash_reason"] == "hit an obstacle"
    assert twin["collided_with"]["surprise"] is True and twin["collided_with"]["kind"] == "surprise"
    # flown straight at it: the box was ahead, in the camera's view, as it hit
    assert abs(twin["collided_with"]["bearing_deg"]) < 20 and twin["collided_with"]["in_view"] is True
    assert out.startswith("outcome: collision: hit an obstacle (surprise obstacle at"), out
    data = read_flight_log(log_path)
    assert data.complete
    assert len(data.meta("flight", "obstacles")) == 1 and data.meta("flight", "supervisor_obstacles") == []
    assert data.meta("flight", "surprise_obstacles") == data.meta("flight", "obstacles")
    s = data.summary
    assert s["outcome"].startswith("collision: hit an obstacle (surprise obstacle")
    assert s["min_clearance_m"] is not None and s["min_clearance_m"] <= 0.02  # judged against the surprise too
    assert s["keep_out_commands"] == 0  # the supervisor never knew
    assert s["twin"]["collided_with"]["surprise"] is True
    assert any(type(m.data).Level.Name(m.data.level) == "ERROR" and m.data.message.startswith("collision: hit an")
               for m in data.topic(flog.EVENTS))


@pytest.mark.tello
@pytest.mark.slow
def test_the_success_bench_says_where_the_surprise_it_hit_lay(tmp_path):
    """`tello-npe bench flight success`'s rows name the hit and its bearing from the nose: the goal seeker flies
    straight into the box on its line, so it was in view; the flight is no success."""
    from test_fly import OPEN_ARENA

    from tello_npe.flight.benchmark import success
    from tello_npe.flight.reference_policy import build

    model = build(tmp_path / "seeker.onnx")
    arena = tmp_path / "open.toml"
    arena.write_text(OPEN_ARENA)
    result = success(str(model), 1, str(arena), "3.0,0.0", tmp_path, surprise=1)
    (row,) = result["rows"]
    assert not row["success"] and row["surprise_collision"] and result["surprise_collisions"] == 1
    assert abs(row["hit_bearing_deg"]) < 20 and row["hit_in_view"] is True and result["hits_out_of_view"] == 0


@pytest.mark.tello
@pytest.mark.slow
def test_the_success_bench_flies_with_the_camera_it_is_given(tmp_path):
    """`bench flight success --camera FILE`: the flight flies with that camera (its log says so), not the twin's
    default."""
    from test_fly import OPEN_ARENA

    from tello_npe.camera import CameraParams, camera_toml
    from tello_npe.flight.log import read_flight_log

    arena = tmp_path / "open.toml"
    arena.write_text(OPEN_ARENA)
    camera = tmp_path / "camera.toml"
    camera.write_text(camera_toml(CameraParams(diagonal_fov_deg=66.0, pitch_deg=-11.0)))
    out = tmp_path / "result.json"
    p = subprocess.run([sys.executable, "-m", "tello_npe.cli", "bench", "flight", "success", "--reference", "--arena",
                        str(arena), "--goal", "3.0,0.0", "--seeds", "1", "--camera", str(camera), "--out",
                        str(tmp_path / "logs"), "--json", str(out)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-1500:]
    (row,) = json.loads(out.read_text())["rows"]
    flown = read_flight_log(row["log"]).meta("flight", "camera")
    assert flown["file"] == str(camera)  # (the goal seeker has no canonical camera, so nothing is re-projected)
    assert abs(flown["diagonal_fov_deg"] - 66.0) < 1e-6 and abs(flown["pitch_deg"] + 11.0) < 1e-6


def test_the_twins_stand_in_flies_the_flights_layout_and_judges_as_a_flight(tmp_path):
    """`tello-npe bench flight twin`: the goal seeker flies into the surprise box on its line (it grazes its
    near corner, ahead of the drone's side) and the episode ends at contact; a surprise count that does not fit
    is a refused layout, as the rig refuses the flight."""
    pytest.importorskip("pybullet")
    from test_fly import OPEN_ARENA

    from tello_npe.flight.benchmark import twin
    from tello_npe.flight.reference_policy import build

    model = build(tmp_path / "seeker.onnx")
    arena = tmp_path / "open.toml"
    arena.write_text(OPEN_ARENA)
    result = twin(str(model), 2, str(arena), "box", first_seed=3, surprise=1)
    assert result["flights"] == 2 and [r["seed"] for r in result["rows"]] == [3, 4]
    assert result["outcomes"] == "cc" and result["surprise_collisions"] == 2
    assert all(r["hit"]["what"] == "surprise" and abs(r["hit"]["bearing_deg"]) < 90 for r in result["rows"])
    assert result["hits_out_of_view"] == sum(not r["hit"]["in_view"] for r in result["rows"])
    assert result["min_clearance_m"] <= 0.0 and result["video_latency_s"] == pytest.approx(0.17)
    refused = twin(str(model), 2, str(arena), "box", surprise=40)
    assert refused["flights"] == 0 and refused["refused_seeds"] == [0, 1] and refused["success_rate"] is None
    with pytest.raises(ValueError, match="goal '3.0,0.0'"):
        twin(str(model), 1, str(arena), "3.0,0.0")
