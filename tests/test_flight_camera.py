"""The drone's camera in the flight: `fly --camera FILE` (real and `--sim`) and `tello-npe twin --camera FILE`.

Before takeoff the flight compares the camera (the file, or the twin's default when there is none) with what the
policy trained on, from its model card's world (ranges, or the one camera); outside it, a WARNING line and a
WARNING event in the log, not a refusal. With `--sim` the twin renders, and the mock Tello streams, with that
camera. A bad camera file is one line naming file and key, and exit 2, before anything starts.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tello_npe.camera import CameraParams
from tello_npe.flight.fly import CAMERA_TOLERANCE_DEG, camera_warnings, trained_camera_range
from tello_npe.policy.runtime import card_world

ROOT = Path(__file__).resolve().parents[1]
TRAINING_WORLD = {"randomization": "training",
                  "ranges": {"diagonal_fov_deg": [52.0, 92.0], "pitch_deg": [-20.0, 8.0], "altitude": [0.8, 1.4]},
                  "camera": {"diagonal_fov_deg": 82.6, "pitch_deg": 0.0, "width": 960, "height": 720}}


def _cam(fov: float = 82.6, pitch: float = 0.0) -> CameraParams:
    return CameraParams(diagonal_fov_deg=fov, pitch_deg=pitch)


def test_within_the_trained_ranges_no_warning_outside_one_per_field():
    assert camera_warnings(_cam(55.0, -11.0), TRAINING_WORLD, "cam.toml") == []
    assert camera_warnings(_cam(), TRAINING_WORLD, "cam.toml") == []
    (w,) = camera_warnings(_cam(100.0, -11.0), TRAINING_WORLD, "cam.toml")
    assert w.startswith("WARNING: camera cam.toml: diagonal field of view 100.0 deg is outside the 52.0..92.0 deg")
    assert "randomization 'training'" in w
    (w,) = camera_warnings(_cam(60.0, -25.0), TRAINING_WORLD, "cam.toml")
    assert "pitch -25.0 deg is outside the -20.0..8.0 deg" in w
    assert len(camera_warnings(_cam(40.0, 12.0), TRAINING_WORLD, "cam.toml")) == 2


def test_an_older_card_trained_on_the_twins_default_camera_within_3_deg():
    ranges, source = trained_camera_range(None)
    assert ranges == {"diagonal_fov_deg": (82.6 - CAMERA_TOLERANCE_DEG, 82.6 + CAMERA_TOLERANCE_DEG),
                      "pitch_deg": (-CAMERA_TOLERANCE_DEG, CAMERA_TOLERANCE_DEG)}
    assert "no world ranges" in source
    assert camera_warnings(_cam(), None, "x") == [] and camera_warnings(_cam(85.0, 2.5), None, "x") == []
    # the video stream's reported 66 deg and 11 deg down: both outside
    warnings = camera_warnings(_cam(66.0, -11.0), None, "tello.toml")
    assert len(warnings) == 2 and "79.6..85.6" in warnings[0] and "-3.0..3.0" in warnings[1]


def test_a_range_left_at_the_nominal_one_means_the_cards_own_camera():
    """The environment renders its own camera where a range is left at the nominal 82.6 deg, level."""
    world = {"randomization": "nominal", "ranges": {"diagonal_fov_deg": [82.6, 82.6], "pitch_deg": [0.0, 0.0]},
             "camera": {"diagonal_fov_deg": 66.0, "pitch_deg": -11.0}}
    assert camera_warnings(_cam(66.0, -11.0), world, "x") == []
    assert len(camera_warnings(_cam(), world, "x")) == 2  # the default camera is not the one it trained on
    fixed = {"ranges": {"diagonal_fov_deg": [70.0, 70.0]}}  # fixed at another value: that one, +-3
    assert trained_camera_range(fixed)[0]["diagonal_fov_deg"] == (67.0, 73.0)


def test_an_ensemble_of_members_from_different_worlds_trained_on_all_their_cameras():
    one_camera = {"randomization": "training", "camera": {"diagonal_fov_deg": 66.2, "pitch_deg": -10.8},
                  "ranges": {"diagonal_fov_deg": [62.2, 70.2], "pitch_deg": [-14.8, -6.8]}}
    wide = {"randomization": "training", "ranges": {"diagonal_fov_deg": [75.0, 88.0], "pitch_deg": [-5.0, 6.0]}}
    world = {**wide, "members": [wide, one_camera]}
    ranges, source = trained_camera_range(world)
    assert ranges == {"diagonal_fov_deg": (62.2, 88.0), "pitch_deg": (-14.8, 6.0)} and "all 2 members'" in source
    assert camera_warnings(_cam(66.0, -11.0), world, "x") == []  # the second member's camera
    assert camera_warnings(_cam(66.0, -11.0), wide, "x") != []  # the first member's world alone would warn


@pytest.mark.parametrize("world", [
    {"ranges": {"diagonal_fov_deg": "wide", "pitch_deg": [5.0, -5.0]}},
    {"ranges": {"diagonal_fov_deg": [True, 90.0], "pitch_deg": [float("nan"), 1.0]}},
    {"ranges": [1, 2], "camera": "x"},
    "not a table",
])
def test_a_malformed_world_reads_as_the_default_camera(world):
    assert trained_camera_range(world)[0] == trained_camera_range(None)[0]


def test_where_cards_keep_their_world():
    assert card_world({"world": TRAINING_WORLD}) is TRAINING_WORLD
    assert card_world({"training": {"settings": {"world": TRAINING_WORLD}}}) is TRAINING_WORLD
    assert card_world({"env": {"world": TRAINING_WORLD}}) is TRAINING_WORLD
    assert card_world({"training": {"settings": {"randomization": "training"}}}) is None
    assert card_world(None) is None and card_world({"world": [1]}) is None
    shipped = json.loads((ROOT / "models" / "npe.json").read_text())
    assert card_world(shipped) == shipped.get("world")  # what export wrote, or None for the older cards


def _bad_camera(tmp_path) -> Path:
    bad = tmp_path / "bad_camera.toml"
    bad.write_text("[camera]\ndiagonal_fov_deg = 66.0\npitch_deg = 'down'\n")
    return bad


def test_fly_refuses_a_bad_camera_file_in_one_line_before_anything_starts(tmp_path, capsys):
    from tello_npe import cli

    bad = _bad_camera(tmp_path)
    assert cli.main(["fly", "--camera", str(bad), "--model", "x.onnx"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "camera.pitch_deg" in err
    assert cli.main(["fly", "--sim", "--camera", str(tmp_path / "none.toml"), "--model", "x.onnx"]) == 2
    assert "none.toml: file not found" in capsys.readouterr().err


def test_twin_refuses_a_bad_camera_file(tmp_path, capsys):
    from tello_npe import cli

    bad = _bad_camera(tmp_path)
    assert cli.main(["twin", "--camera", str(bad), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "camera.pitch_deg" in err


def test_sim_only_flags_need_sim(capsys):
    from tello_npe import cli

    for flag in (["--surprise", "2"], ["--video-latency", "0.2"], ["--video-jitter", "0.1"]):
        assert cli.main(["fly", *flag, "--model", "x.onnx"]) == 2
        assert f"{flag[0]} needs --sim" in capsys.readouterr().err


# -- end to end: the refused flights stop before takeoff, after the camera check ------------------------------


@pytest.fixture(scope="module")
def tello_camera(tmp_path_factory):
    d = tmp_path_factory.mktemp("camera")
    path = d / "tello.toml"
    path.write_text("[camera]\ndiagonal_fov_deg = 66.0\npitch_deg = -11.0\nwidth = 640\nheight = 480\n")
    return path


def _events(log_path):
    from tello_npe.flight import log as flog
    from tello_npe.flight.log import read_flight_log

    data = read_flight_log(log_path)
    return data, [(type(m.data).Level.Name(m.data.level), m.data.message) for m in data.topic(flog.EVENTS)]


@pytest.mark.tello
def test_sim_flight_renders_with_the_camera_and_warns_before_takeoff(tmp_path, tello_camera):
    from test_fly import fly

    log_path = tmp_path / "cam.mcap"
    # npe_nominal's card has no world ranges: it trained on the default 82.6 deg, level camera
    code, out, err, twin = fly("--arena", "lab", "--goal=9,0", "--model", str(ROOT / "models" / "npe_nominal.onnx"),
                               "--camera", str(tello_camera), "--log", str(log_path))
    assert code == 3 and not twin["flew"], err[-3000:]  # refused for the goal, after the camera check
    lines = [line for line in err.splitlines() if line.startswith("WARNING: camera")]
    assert len(lines) == 2 and "diagonal field of view 66.0 deg" in lines[0] and "pitch -11.0 deg" in lines[1]
    assert "camera not measured" not in err
    data, events = _events(log_path)
    assert [m for level, m in events if level == "WARNING" and m.startswith("WARNING: camera")] == lines
    assert data.meta("flight", "camera")["file"] == str(tello_camera)
    sim = data.meta("flight", "sim")
    assert sim["camera"]["diagonal_fov_deg"] == 66.0 and sim["camera"]["pitch_deg"] == -11.0  # the twin's own
    assert sim["video_size"] == [640, 480] and sim["render_size"] == [320, 240]


@pytest.mark.tello
def test_without_a_camera_file_the_default_is_assumed_once_and_fits_an_older_card(tmp_path):
    from test_fly import fly

    code, out, err, twin = fly("--arena", "lab", "--goal=9,0", "--model", str(ROOT / "models" / "npe.onnx"),
                               "--log", str(tmp_path / "nocam.mcap"))
    assert code == 3
    assert err.count("camera not measured: the twin's default assumed") == 1 and "WARNING: camera" not in err
    data, events = _events(tmp_path / "nocam.mcap")
    assert data.meta("flight", "camera")["file"] == "" and data.meta("flight", "sim")["video_size"] == [960, 720]


@pytest.mark.tello
@pytest.mark.slow
def test_a_real_flight_warns_too(tmp_path, tello_camera):
    """No --sim: the same check, before the flight finds that no Tello answers."""
    from test_fly import finish, start_fly

    log_path = tmp_path / "real.mcap"
    proc = start_fly("--tello", "127.0.0.29", "--arena", "lab", "--goal", "box", "--camera", str(tello_camera),
                     "--model", str(ROOT / "models" / "npe_nominal.onnx"), "--log", str(log_path), sim=False)
    code, out, err, _ = finish(proc, timeout=60)
    assert code == 3 and "does not answer" in out
    assert sum(line.startswith("WARNING: camera") for line in err.splitlines()) == 2
    data, events = _events(log_path)
    assert sum(level == "WARNING" and m.startswith("WARNING: camera") for level, m in events) == 2
    assert data.meta("flight", "twin") is False and data.meta("flight", "camera_warnings")


def test_the_shipped_card_covers_the_reported_tello_camera(tello_camera):
    """The shipped policy trained on 58-88 deg and -16 to +6 deg: the reported 66 deg, -11 deg camera is inside,
    a 45 deg lens is not."""
    from tello_npe.camera import CameraParams, load_camera
    from tello_npe.flight.fly import camera_warnings
    from tello_npe.policy.runtime import Policy

    world = Policy(ROOT / "models" / "npe.onnx").world
    assert camera_warnings(load_camera(tello_camera), world, "camera.toml") == []
    far = camera_warnings(CameraParams(diagonal_fov_deg=45.0), world, "camera.toml")
    assert len(far) == 1 and "diagonal field of view 45.0 deg" in far[0]
