"""`tello-npe replay --plot / --video / --twin`: the pure parts, the open-loop twin replay on a log the twin
itself flew, the video's frames and times, and the one-line mistakes."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tello_npe import cli
from tello_npe.flight.log import FlightLogWriter, read_flight_log
from tello_npe.flight.replay_plot import (age_since, at_times, horizontal_distance, map_marks, path_speed, series,
                                          video_gaps)
from tello_npe.flight.summary import obstacles_to_json
from tello_npe.geometry import quaternion_from_yaw

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"


# -- pure parts ------------------------------------------------------------------------------------------


def test_path_speed_of_a_straight_line_and_of_a_hover():
    t = np.arange(0, 3, 1 / 30)
    line = np.stack([0.5 * t, np.zeros_like(t), np.ones_like(t)], axis=1)
    np.testing.assert_allclose(path_speed(t, line), 0.5, rtol=1e-9)
    np.testing.assert_allclose(path_speed(t, np.ones((len(t), 3))), 0.0)
    # uneven sample times: still the speed, not the step per sample
    rng = np.random.default_rng(0)
    tu = np.cumsum(rng.uniform(0.01, 0.08, 100))
    diag = np.stack([0.3 * tu, 0.4 * tu, np.zeros_like(tu)], axis=1)
    np.testing.assert_allclose(path_speed(tu, diag), 0.5, rtol=1e-9)
    assert path_speed([0.0], [[0, 0, 0]]).tolist() == [0.0]
    assert path_speed([1.0, 1.0], [[0, 0, 0], [1, 0, 0]]).tolist() == [0.0, 0.0]  # time does not advance


def test_video_gaps_find_the_stall():
    t = np.concatenate([np.arange(0, 1, 0.033), 2.5 + np.arange(0, 1, 0.033)])
    gaps = video_gaps(t)
    assert len(gaps) == 1
    start, duration = gaps[0]
    assert start == pytest.approx(t[np.argmax(np.diff(t))]) and duration == pytest.approx(2.5 - t[30], abs=1e-9)
    assert video_gaps(np.arange(0, 2, 0.033)) == []
    assert video_gaps([0.0]) == [] and video_gaps([]) == []
    assert len(video_gaps([0, 0.1, 0.2, 0.5], threshold=0.25)) == 1  # an explicit threshold


def test_age_since_the_newest_sample():
    ages = age_since([1.0, 2.0, 2.5], [0.5, 1.0, 1.7, 2.6, 10.0])
    assert math.isnan(ages[0])
    np.testing.assert_allclose(ages[1:], [0.0, 0.7, 0.1, 7.5])
    assert np.isnan(age_since([], [1.0, 2.0])).all()


def test_horizontal_distance_and_interpolation():
    np.testing.assert_allclose(horizontal_distance([[0, 0, 1], [3, 4, 0]], (0, 0, 5)), [0.0, 5.0])
    np.testing.assert_allclose(at_times([0, 1], [[0, 0, 0], [2, 4, 6]], [0.5, 2.0]), [[1, 2, 3], [2, 4, 6]])


def test_error_summary_is_time_weighted():
    from sim.open_loop import error_summary, position_error

    logged = np.zeros((4, 3))
    twin = np.array([[0.0, 0, 0], [0.3, 0.4, 0], [0, 0, 0.5], [0.1, 0, 0]])
    err = position_error(logged, twin)
    np.testing.assert_allclose(err, [0.0, 0.5, 0.5, 0.1])
    st = error_summary(np.array([0.0, 1.0, 2.0, 3.0]), err, logged, twin)
    assert st["max_m"] == pytest.approx(0.5) and st["max_at_s"] == 1.0 and st["end_m"] == pytest.approx(0.1)
    assert st["mean_m"] == pytest.approx((0.0 * 0.5 + 0.5 + 0.5 + 0.1 * 0.5) / 3.0)
    assert st["end_horizontal_m"] == pytest.approx(0.1) and st["end_vertical_m"] == 0.0
    # the long span to a late sample counts by its length (trapezoid over time: 4.95 / 10), not as one sample of
    # three (a plain mean would say 0.33)
    slow = error_summary(np.array([0.0, 0.1, 10.0]), np.array([0.0, 0.0, 1.0]))
    assert slow["mean_m"] == pytest.approx(0.495)
    assert error_summary(np.zeros(0), np.zeros(0))["mean_m"] is None
    with pytest.raises(ValueError):
        position_error(np.zeros((2, 3)), np.zeros((3, 3)))


def test_commands_from_records_keep_what_the_twin_can_fly():
    from sim.open_loop import commands_from_records
    from tello_npe.flight.log import LoggedMessage

    recs = [LoggedMessage("/rc", 3_000_000_000, {"kind": "rc", "rc": [1, 2, 3, 4]}),
            LoggedMessage("/rc", 1_000_000_000, {"kind": "takeoff", "rc": []}),
            LoggedMessage("/rc", 2_000_000_000, {"kind": "hover", "rc": [0, 0, 0, 0]}),
            LoggedMessage("/rc", 2_500_000_000, {"kind": "rc", "rc": [1, 2]}),  # malformed: skipped
            LoggedMessage("/rc", 4_000_000_000, {"kind": "flip"})]
    got = commands_from_records(recs, 1_000_000_000)
    assert [(c.t, c.kind, c.rc) for c in got] == [(0.0, "takeoff", (0, 0, 0, 0)), (1.0, "hover", (0, 0, 0, 0)),
                                                 (2.0, "rc", (1, 2, 3, 4))]


# -- a log the twin flew ---------------------------------------------------------------------------------

T0 = 1_000_000_000_000
STEP_NS = 33_333_333


def _rc_at(k: int) -> tuple[int, int, int, int]:
    if k < 30:
        return (0, 25, 0, 0)  # forward 1 m/s
    if k < 60:
        return (-12, 10, 5, 30)  # left, slower, climbing, turning clockwise
    return (0, 0, 0, 0)


def write_twin_log(path: Path, arena: str = "lab", camera: bool = False, frames: int = 90, start_yaw: float = 0.6,
                   gap_after: int | None = None) -> dict:
    """A log written from the twin itself: its poses at 30 Hz while it flies the rc commands logged beside
    them (hovering at 1 m from the start). Replaying it open loop must give the same path."""
    from sim.twin import Twin
    from tello_npe.arena import Layout, load_arena

    lab = load_arena("lab")
    twin = Twin(lab, seed=0)
    twin.reset(layout=Layout(lab.obstacles, (-2.5, -0.5), start_yaw, lab.goal()), flying=True, altitude=1.0)
    meta = {"twin": True, "drone": "tello1", "arena": arena, "goal": "box", "goal_body": "box",
            "obstacles": obstacles_to_json(lab.obstacles), "body_radius": 0.1,
            "model_card": {"action_levels": [-1.0, -0.5, 0.0, 0.5, 1.0], "max_speed": 1.0},
            "config": {"supervisor": {"video_hold_age": 1.0, "pose_hold_age": 0.3, "goal_radius": 0.5},
                       "flight": {"altitude": 1.0, "yaw_offset": 0.0}}}
    w = FlightLogWriter(path, metadata=meta, max_pending_frames=10_000)  # keep every frame (no loop to spare)
    w.supervisor(T0, {"state": "FLYING", "reason": "policy", "events": []})
    positions = []
    for k in range(frames):
        t = T0 + k * STEP_NS
        if gap_after is not None and k > gap_after:
            t += 2_000_000_000  # the camera (and everything) paused for 2 s
        pos = twin.position.copy()
        positions.append(pos)
        w.pose(t, "tello1", pos, quaternion_from_yaw(twin.yaw))
        w.pose(t, "box", (3.0, 0.0, 0.5), (0, 0, 0, 1))
        w.tello_state(t, {"bat": 90 - k // 30})
        if camera:
            rgb = np.full((72, 96, 3), (k * 3) % 256, dtype=np.uint8)
            rgb[:, : 10 + k % 80] = (200, 30, 30)
            w.camera(t, rgb)
            if k % 2 == 0:  # decisions on every other frame
                q = [float(np.sin(k + i)) for i in range(5)]
                w.policy(t + 1_000_000, {"frame_ns": t, "stack_ns": [t], "distance": 1.0, "bearing": 0.0,
                                         "q_forward": q, "q_lateral": q[::-1], "action": [int(np.argmax(q)),
                                                                                          int(np.argmax(q[::-1]))]})
        rc = _rc_at(k)
        w.rc(t + 1000, {"kind": "rc", "rc": list(rc), "latency_ms": 2.0 + k % 3})
        if k == 40:
            w.supervisor(t + 2000, {"state": "FLYING", "reason": "policy", "events": ["obstacle keep-out clamp"],
                                    "changed": False})
        twin.set_rc(*rc)
        nxt = T0 + (k + 1) * STEP_NS + (2_000_000_000 if gap_after is not None and k + 1 > gap_after else 0)
        twin.step((nxt - t - 1000) / 1e9 + 1e-6)
    w.supervisor(T0 + frames * STEP_NS, {"state": "LANDED", "reason": "on the ground (pose)", "events": []})
    w.close(summary={"outcome": "success"})
    twin.close()
    return {"positions": np.array(positions)}


@pytest.fixture(scope="module")
def twin_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("twinlog") / "flown.mcap"
    truth = write_twin_log(path)
    return path, truth


def test_open_loop_replay_of_a_twin_flight_retraces_it(twin_log):
    from sim.open_loop import replay_log
    from tello_npe.arena import load_arena

    path, truth = twin_log
    data = read_flight_log(path)
    r = replay_log(data, load_arena("lab"))
    assert r.stats["samples"] == 90 and r.commands == 90
    assert not r.start["on_floor"] and r.start["yaw_deg"] == pytest.approx(math.degrees(0.6), abs=1e-4)
    travelled = float(np.linalg.norm(truth["positions"][-1] - truth["positions"][0]))
    assert travelled > 1.0
    assert r.stats["max_m"] < 0.01, r.stats  # the same physics from the same start: the same path
    # the replay must use the logged commands, the start pose and its heading: without any, it is far off
    zero = replay_log(data, load_arena("lab"), zero_rc=True)
    assert zero.stats["end_m"] > 0.8 * travelled and zero.stats["end_m"] > 50 * r.stats["end_m"]
    first = data.topic("/mocap/tello1")[0].data.pose.orientation  # the start heading: the rc is in the body frame
    first.z, first.w = 0.0, 1.0
    assert replay_log(data, load_arena("lab")).stats["max_m"] > 0.3


def test_twin_cli_reports_finite_numbers_and_plots(twin_log, tmp_path, capsys):
    path, _ = twin_log
    assert cli.main(["replay", str(path), "--twin", "--plot", str(tmp_path / "png"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    err = r["twin_replay"]["error"]
    assert all(math.isfinite(err[k]) for k in ("mean_m", "max_m", "end_m"))
    assert err["max_m"] < 0.01
    names = sorted(Path(p).name for p in r["outputs"])
    assert names == ["flown.timeseries.png", "flown.trajectory.png", "flown.twin.png"]
    for p in r["outputs"]:
        blob = Path(p).read_bytes()
        assert blob[:8] == PNG and len(blob) > 20_000


def test_series_and_map_marks(twin_log):
    path, truth = twin_log
    s = series(read_flight_log(path))
    assert len(s.pose_t) == 90 and s.goal == (3.0, 0.0, 0.5) and s.goal_radius == 0.5
    np.testing.assert_allclose(s.pose_xyz, truth["positions"], atol=1e-6)
    assert s.rc.shape == (90, 4) and s.battery[0] == 90 and s.battery[-1] == 88
    marks = map_marks(s)
    assert [m.text for _, m, _ in marks] == ["FLYING: policy", "obstacle keep-out clamp",
                                             "LANDED: on the ground (pose)"]
    assert [n for n, _, _ in marks] == [1, 2, 3]


def test_summary_is_in_words(twin_log, capsys):
    path, _ = twin_log
    assert cli.main(["replay", str(path)]) == 0
    out = capsys.readouterr().out
    assert "{" not in out and "}" not in out  # no Python dicts
    assert "commands sent (90 rc)" in out
    assert "energy       battery 90 % at the start, 88 % at the end: 2 % used" in out
    assert "latency      frame arrival to rc sent: median" in out
    assert "events       obstacle keep-out clamp once" in out


# -- video -----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def camera_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("camlog") / "cam.mcap"
    write_twin_log(path, camera=True, frames=40, gap_after=20)
    return path


def test_frame_annotations_match_decisions_to_frames(camera_log):
    from tello_npe.flight.replay_video import frame_annotations

    data = read_flight_log(camera_log)
    infos = frame_annotations(data, (3.0, 0.0, 0.5))
    assert len(infos) == 40
    assert all(i.current for i in infos[::2]) and not any(i.current for i in infos[1::2])
    assert infos[1].decision_t == pytest.approx(infos[0].t)
    assert infos[21].gap_before == pytest.approx(2.0 + STEP_NS / 1e9, abs=1e-6)
    assert all(i.distance is not None and 4.0 < i.distance < 7.0 for i in infos)


def test_video_has_every_frame_at_its_logged_time(camera_log, tmp_path, capsys):
    import av

    out = tmp_path / "v" / "cam.mp4"
    assert cli.main(["replay", str(camera_log), "--video", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["video"]["frames"] == 40 and r["outputs"] == [str(out)]
    with av.open(str(out)) as c:
        frames = list(c.decode(video=0))
        times = np.array([float(f.time) for f in frames])
        first = frames[0].to_ndarray(format="rgb24")
    assert len(frames) == 40
    gaps = np.diff(times)
    assert gaps.max() == pytest.approx(2.0 + STEP_NS / 1e9, abs=0.002) and np.median(gaps) == pytest.approx(
        STEP_NS / 1e9, abs=0.002)
    assert first.shape[1] == 720 and first.shape[0] % 2 == 0


def test_draw_overlay_keeps_size_and_draws(camera_log):
    from tello_npe.flight.replay_video import FrameInfo, draw_overlay

    rgb = np.full((360, 480, 3), 128, dtype=np.uint8)
    info = FrameInfo(1.0, "FLYING", "policy", 2.5, 1.0, (4, 0), [0.1, 0.2, 0.3, 0.4, 0.9],
                     [0.5, 0.1, 0.0, -0.2, -0.3], True, 0.03)
    img = draw_overlay(rgb, info, [-1.0, -0.5, 0.0, 0.5, 1.0], 1.0)
    assert img.shape == (540, 720, 3) and img.dtype == np.uint8
    assert (img != 128).mean() > 0.1  # panels and text drawn
    bare = draw_overlay(rgb, FrameInfo(1.0, None, "", None, None, None, None, None, False, 0.0), [0.0], 1.0)
    assert bare.shape == (540, 720, 3)


# -- mistakes: one line, exit 2 --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nowhere_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("nowhere") / "nowhere.mcap"
    write_twin_log(path, arena="no-such-arena", frames=20)
    return path


def _one_line_fail(capsys, *argv) -> str:
    assert cli.main(["replay", *map(str, argv)]) == 2
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err and cap.out == ""
    return err


def test_mistakes_are_one_line(nowhere_log, twin_log, tmp_path, capsys):
    path, _ = twin_log
    assert "no camera frames" in _one_line_fail(capsys, path, "--video", tmp_path / "x.mp4")
    assert not (tmp_path / "x.mp4").exists()
    assert "'no-such-arena'" in _one_line_fail(capsys, nowhere_log, "--twin")
    assert ".mp4" in _one_line_fail(capsys, path, "--video", tmp_path / "x.avi")
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert "not a directory" in _one_line_fail(capsys, path, "--plot", a_file)
    assert "no such file" in _one_line_fail(capsys, tmp_path / "none.mcap", "--plot")
    assert "not a readable MCAP" in _one_line_fail(capsys, a_file, "--twin")
    assert "a directory" in _one_line_fail(capsys, tmp_path, "--plot")


def test_plot_without_the_arena_still_draws(nowhere_log, tmp_path, capsys):
    assert cli.main(["replay", str(nowhere_log), "--plot", str(tmp_path)]) == 0
    cap = capsys.readouterr()
    assert "no-such-arena" in cap.err and "without the room" in cap.err
    assert (tmp_path / "nowhere.trajectory.png").read_bytes()[:8] == PNG


def test_flight_path_imports_no_matplotlib_av_or_sim():
    code = ("import sys, tello_npe.flight.fly, tello_npe.flight.replay, tello_npe.flight.replay_plot, "
            "tello_npe.flight.replay_video; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('matplotlib', 'sim', 'pybullet', 'av', 'torch')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
