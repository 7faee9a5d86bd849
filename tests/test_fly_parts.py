"""The flight's pure parts (no drone, no sockets): goals, settings, frame-stack stamps, import hygiene."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tello_npe.actions import RcScale
from tello_npe.arena import load_arena
from tello_npe.flight.fly import FlightSettings, _stack_stamps, load_config, parse_goal
from tello_npe.flight.supervisor import SupervisorConfigError
from tello_npe.flight.tello_link import parse_address
from tello_npe.observation import TimedFrameStack, TimedStack

LAB = load_arena("lab")


def test_goal_forms():
    g = parse_goal("box", LAB)
    assert g.body == "box" and g.position is None and g.radius == LAB.goals["box"].radius
    g = parse_goal("mocap:marker7", LAB)
    assert g.body == "marker7" and g.radius is None
    assert parse_goal("1.5,-2", LAB).position == (1.5, -2.0, 0.0)
    assert parse_goal(" 1,2,0.5 ", LAB).position == (1.0, 2.0, 0.5)


@pytest.mark.parametrize("text, message", [
    ("1,x", "coordinates must be numbers"),
    ("1,2,3,4", "expected X,Y or X,Y,Z"),
    ("nan,1", "expected X,Y or X,Y,Z"),
    ("kitchen", "not a rigid body"),
    ("mocap:", "no rigid body name"),
])
def test_bad_goals_say_why(text, message):
    with pytest.raises(ValueError, match=message):
        parse_goal(text, LAB)


def test_tello_address():
    assert parse_address("192.168.10.1") == ("192.168.10.1", 8889)
    assert parse_address("127.0.0.21:9000") == ("127.0.0.21", 9000)
    for bad in ("", ":80", "h:x", "h:70000"):
        with pytest.raises(ValueError):
            parse_address(bad)


def test_config_file_has_both_tables(tmp_path):
    p = tmp_path / "flight.toml"
    p.write_text("[supervisor]\nvideo_hold_age = 0.5\n[flight]\nrate_hz = 10\nheading_deg = 90\naltitude = 1.2\n"
                 "yaw_offset_deg = -4.5\nrc_speed_per_unit = 0.03\nrc_yaw_rate_per_unit_deg = 1.2\n")
    sup, flight = load_config(str(p), LAB)
    assert sup.video_hold_age == 0.5 and sup.geofence_margin == LAB.geofence_margin
    assert flight.rate_hz == 10 and flight.heading == pytest.approx(math.pi / 2) and flight.altitude == 1.2
    assert flight.yaw_offset == pytest.approx(math.radians(-4.5))
    # a calibrated rc scale replaces the default one (vertical: not set, so the default)
    assert flight.rc_scale == RcScale(0.03, RcScale().vertical_per_unit, math.radians(1.2))
    p.write_text("[supervisor]\ngeofence_margin = 0.8\n")
    assert load_config(str(p), LAB)[0].geofence_margin == 0.8  # the file wins over the arena
    assert load_config(None, LAB)[1] == FlightSettings()


@pytest.mark.parametrize("text, message", [
    ("[flight]\nrate = 3\n", "[flight] unknown key 'rate'"),
    ("[flight]\nheading = 1\n", "[flight] key 'heading': angles in config files are degrees, write 'heading_deg'"),
    ("[flight]\nyaw_offset = 1\n", "write 'yaw_offset_deg'"),
    ("[flight]\nrc_yaw_rate_per_unit = 0.02\n", "write 'rc_yaw_rate_per_unit_deg'"),
    ("[flight]\nrc_speed_per_unit = 0\n", "[flight] key 'rc_speed_per_unit' must be within 0.001..0.2 m/s, got 0"),
    ("[flight]\naltitude = 'x'\n", "must be a number"),
    ("[fly]\nx = 1\n", "unknown table(s) ['fly']"),
    ("[supervisor]\nvideo_land_age = 0.1\n", "must not exceed 'video_land_age'"),
    # each of these once flew (or crashed the loop): now one line naming the file and key, before takeoff
    ("[flight]\nwatchdog = 0\n", "[flight] key 'watchdog' must be within 0.01..0.5 s, got 0"),
    ("[flight]\nkp_altitude = -5\n", "[flight] key 'kp_altitude': not a flight setting any more"),
    ("[flight]\ncamera_log_width = -5\n", "[flight] key 'camera_log_width' must be within 0..4096 px, got -5"),
    ("[flight]\ngil_switch_interval = 0\n", "[flight] key 'gil_switch_interval' must be within 1e-06..0.1 s, got 0"),
    ("[flight]\nrc_vertical_per_unit = -0.01\n", "[flight] key 'rc_vertical_per_unit' must be within 0.001..0.1 m/s"),
    ("[flight]\nrc_yaw_rate_per_unit_deg = 90\n", "key 'rc_yaw_rate_per_unit_deg' must be within 0.05..10 deg/s"),
    ("[flight]\nheading_deg = 270\n", "[flight] key 'heading_deg' must be within -180..180 deg, got 270"),
    ("[flight]\njpeg_quality = 0\n", "[flight] key 'jpeg_quality' must be within 1..100, got 0"),
    ("[flight]\ncamera_log_width = 240.5\n", "[flight] key 'camera_log_width' must be a whole number, got 240.5"),
    ("[flight]\nstatus_interval = nan\n", "[flight] key 'status_interval' must be a finite number, got nan"),
    ("[flight]\nlog_dir = 3\n", "[flight] key 'log_dir' must be a string, got 3"),
    ("flight = 3\n", "key 'flight' must be a table"),
    # the lab is 8 x 7 x 4 m: a 4 m margin leaves no geofence (the fence would be built, and fail, at takeoff)
    ("[supervisor]\ngeofence_margin = 4.0\n", "[supervisor] key 'geofence_margin' = 4 m leaves no geofence inside "
     "the arena 'lab' (8 x 7 x 4 m): it must be below half its smallest side, 2 m"),
    ("[supervisor]\ngeofence_margin = 1.5\n", "[flight] key 'altitude' = 1 m is outside the geofence's heights "
     "1.5..2.5 m"),
])
def test_bad_config_names_file_and_key(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(SupervisorConfigError) as e:
        load_config(str(p), LAB)
    assert str(e.value).startswith(f"{p}: ") and message in str(e.value) and "\n" not in str(e.value)


def test_every_flight_setting_number_has_a_range_its_default_lies_in():
    from dataclasses import fields

    for f in fields(FlightSettings):
        value = getattr(FlightSettings(), f.name)
        if f.name == "log_dir":
            continue
        lo, hi = f.metadata["range"]
        assert value is None or lo <= (math.degrees(value) if f.metadata.get("degrees") else value) <= hi, f.name


def test_a_margin_larger_than_the_room_is_refused_by_fly_not_a_traceback(tmp_path, capsys):
    """`tello-npe fly` answers a margin that leaves no geofence with its usage exit and one line, before takeoff."""
    from tello_npe.flight.fly import EXIT_USAGE, add_arguments, run

    p = tmp_path / "wide.toml"
    p.write_text("[supervisor]\ngeofence_margin = 3.6\n")
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--arena", "lab", "--goal", "box", "--config", str(p), "--dry-run"])
    assert run(args) == EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"tello-npe fly: {p}: [supervisor] key 'geofence_margin' = 3.6 m leaves no geofence inside the "
                   "arena 'lab' (8 x 7 x 4 m): it must be below half its smallest side, 2 m"]


def test_logged_stack_stamps_are_the_frames_the_stack_uses():
    """The log names the frames of each decision's stack; they must be exactly what TimedFrameStack stacked."""
    rng = np.random.default_rng(0)
    stack = TimedFrameStack(depth=4, size=8, interval=0.3)
    history: list[tuple[float, int]] = []
    frames: dict[int, np.ndarray] = {}
    t = 0.0
    for k in range(120):
        t += rng.uniform(0.02, 0.06)  # jittery 30 Hz video with gaps
        rgb = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
        stack.push(t, rgb)
        history.append((t, k))
        frames[k] = rgb.transpose(2, 0, 1)
        del history[: max(0, len(history) - stack._history.maxlen)]
        stamps = _stack_stamps(history, t, 4, 0.3)
        expected = np.concatenate([frames[s] for s in stamps], axis=0)
        assert np.array_equal(stack.stacked(t), expected), k


def test_timed_stack_restart_fills_the_stack_with_the_newest_entry():
    """An episode's first frame fills the stack (as FrameStack.reset does in training): after restart, the older
    slots hold the newest entry, not what came before it (the flight's ground and climb), until newer entries
    are `interval` apart."""
    stack = TimedStack(depth=3, interval=1.0)
    for t in range(5):
        stack.push(float(t), np.full((1, 1), t))
    assert stack.stacked(4.0).ravel().tolist() == [2, 3, 4]
    stack.restart()
    assert len(stack) == 1 and stack.stacked(4.0).ravel().tolist() == [4, 4, 4]
    stack.push(5.0, np.full((1, 1), 5))
    assert stack.stacked(5.0).ravel().tolist() == [4, 4, 5]

def test_flight_code_imports_no_torch_pybullet_or_sim():
    code = ("import sys, tello_npe.flight.fly, tello_npe.flight.replay, tello_npe.flight.log, "
            "tello_npe.flight.supervisor, tello_npe.flight.tello_link, "
            "tello_npe.flight.summary, tello_npe.flight.calibrate, tello_npe.policy.runtime; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'pybullet', 'sim', 'gymnasium')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stdout + r.stderr


def test_fly_usage_errors_exit_2(capsys):
    from tello_npe import cli

    assert cli.main(["fly", "--goal", "kitchen", "--model", "x.onnx"]) == 2
    assert "not a rigid body" in capsys.readouterr().err
    assert cli.main(["fly", "--faults", "lossy", "--model", "x.onnx"]) == 2
    assert "--faults needs --sim" in capsys.readouterr().err
    assert cli.main(["fly", "--tello", "h:x", "--model", "x.onnx"]) == 2


def test_a_goal_in_a_known_obstacle_is_refused():
    from tello_npe.arena import load_arena
    from tello_npe.flight.fly import parse_goal

    lab = load_arena("lab")
    with pytest.raises(ValueError, match=r"--goal '-0.8,0.2': inside obstacle #1 of arena lab \(box at \[-0.8, 0.2\]\)"):
        parse_goal("-0.8,0.2", lab)
    assert parse_goal("9,0", lab).position == (9.0, 0.0, 0.0)  # outside the fence: preflight refuses it, logged
    assert parse_goal("3,0", lab).position == (3.0, 0.0, 0.0)


def test_the_log_name_takes_no_path_from_an_arena_or_goal_name():
    from tello_npe.flight.fly import file_name_part

    assert file_name_part("../../etc/passwd") == "etc_passwd"
    assert file_name_part("mocap:box") == "mocap_box" and file_name_part("3.0,-1.5") == "3.0_-1.5"
    assert file_name_part("/..") == "unnamed"
