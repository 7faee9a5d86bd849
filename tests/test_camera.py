"""camera.toml and `tello-npe camera calibrate`: the calibration recovers the twin's camera from its own pictures.

The pictures are checkerboards rendered by sim/calibration_target.py with the
twin's pinhole model (checked against a live Twin below), so recovering the
field of view and pitch to within 1 deg from them is recovering the camera
the twin renders with.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from sim.calibration_target import (BoardPose, calibration_poses, camera_basis, charuco_texture, corner_points,
                                    project, ray_grid, render_board)
from tello_npe import camera_calibration as cc
from tello_npe import cli
from tello_npe.camera import CameraError, CameraParams, camera_toml, load_camera

ROOT = Path(__file__).resolve().parents[1]
SIZE = (640, 480)  # small pictures keep the renders quick; the optics are the camera's


def small(cam: CameraParams) -> CameraParams:
    return replace(cam, width=SIZE[0], height=SIZE[1])


def level_view(cam: CameraParams, board_yaw_deg: float = 15.0, roll_deg: float = 0.0, texture=None) -> np.ndarray:
    """A vertical board half a metre along the optical axis, turned about the vertical."""
    forward, _, _ = camera_basis(0.0, cam.pitch_deg)
    return render_board(cam, BoardPose(tuple(forward * 0.5), board_yaw_deg, 0.0, roll_deg), texture=texture)


def calibrated(cam: CameraParams, count: int = 14, seed: int = 0, board: cc.Board | None = None, texture=None):
    board = board or cc.Board()
    pictures = [render_board(cam, pose, texture=texture) for pose in calibration_poses(cam, count, seed)]
    views = [cc.find_corners(p, board) for p in pictures]
    assert all(v is not None for v in views)
    return cc.calibrate(views, SIZE)


# ------------------------------------------------------------------ camera.toml


def test_camera_toml_round_trip(tmp_path):
    cam = CameraParams(diagonal_fov_deg=66.25, pitch_deg=-11.5, width=960, height=720, k1=-0.12, k2=0.031)
    path = tmp_path / "camera.toml"
    path.write_text(camera_toml(cam, {"calibration": {"fx": 700.5, "dist": [0.1, -0.2, 0.0, 0.0, 0.0],
                                                      "pattern": "9x6", "pitch_measured": True}}, "a\nb"))
    assert load_camera(path) == cam


@pytest.mark.parametrize("table, key, problem", [
    ({"camera": {"diagonal_fov_deg": 80.0, "zoom": 2.0}}, "camera.zoom", "unknown key"),
    ({"camera": {"pitch_deg": -75.0}}, "camera.pitch_deg", "outside"),
    ({"camera": {"width": 640.5}}, "camera.width", "integer"),
    ({"calibration": {"fx": 1.0}}, "camera", "missing table"),
])
def test_camera_toml_errors_name_file_and_key(tmp_path, table, key, problem):
    path = tmp_path / "bad.toml"
    lines = []
    for name, items in table.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {v!r}" for k, v in items.items()]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(CameraError) as e:
        load_camera(path)
    assert str(path) in str(e.value) and f"'{key}'" in str(e.value) and problem in str(e.value)


def test_missing_camera_file_is_named(tmp_path):
    with pytest.raises(CameraError, match="nope.toml: file not found"):
        load_camera(tmp_path / "nope.toml")


# ------------------------------------------------------------------ the target is the twin's camera


def test_target_uses_the_twins_rays_and_camera_frame():
    pytest.importorskip("pybullet")
    from sim.twin import Twin
    from tello_npe.arena import Layout, parse_arena

    arena = parse_arena({"name": "empty", "bounds": {"min": [-5, -5, 0], "max": [5, 5, 3]},
                         "start": {"position": [0, 0]}, "goals": {"g": {"position": [4, 0, 0.5], "radius": 0.5}}},
                        "empty")
    cam = CameraParams(diagonal_fov_deg=66.0, pitch_deg=-11.0)
    with Twin(arena, camera=cam) as twin:
        twin.reset(layout=Layout((), (0.0, 0.0), 0.7, arena.goal()), flying=True)
        _, *basis = twin._camera_frame()
        for mine, theirs in zip(camera_basis(twin.yaw, cam.pitch_deg), basis, strict=True):
            np.testing.assert_allclose(mine, theirs, atol=1e-12)
        for mine, theirs in zip(ray_grid(cam, 64, 48), twin._ray_grid(64, 48), strict=True):
            np.testing.assert_allclose(mine, theirs, atol=1e-6)  # the twin caches float32


def test_corners_found_where_the_pinhole_puts_them():
    """No half-pixel slip between the renderer and OpenCV's pixel convention (pixel i's centre at x = i)."""
    cam = small(CameraParams())
    pose = BoardPose((0.45, 0.03, -0.02), yaw_deg=25.0, tilt_deg=-20.0, roll_deg=8.0)
    _, found = cc.find_corners(render_board(cam, pose), cc.Board())
    truth = project(corner_points(pose, (9, 6), 0.025), cam, *SIZE)
    if np.abs(found[::-1] - truth).max() < np.abs(found - truth).max():
        found = found[::-1]  # OpenCV may list the corners from the other end
    error = found - truth
    assert np.sqrt(np.mean(np.sum(error ** 2, axis=1))) < 0.15
    assert np.abs(error.mean(axis=0)).max() < 0.03


# ------------------------------------------------------------------ calibration recovers the camera


@pytest.mark.parametrize("diagonal", [82.6, 66.0])
def test_calibration_recovers_the_field_of_view(diagonal):
    cam = small(CameraParams(diagonal_fov_deg=diagonal))
    cal = calibrated(cam)
    assert abs(cal.diagonal_fov_deg - diagonal) < 1.0
    assert abs(cal.vertical_fov_deg - cam.vertical_fov_deg) < 1.0
    assert abs(cal.horizontal_fov_deg - cam.horizontal_fov_deg) < 1.0
    assert cal.rms_px < 1.0
    assert abs(cal.cx - (SIZE[0] / 2 - 0.5)) < 3 and abs(cal.cy - (SIZE[1] / 2 - 0.5)) < 3
    assert abs(cal.dist[0]) < 0.02  # the twin's pinhole has no distortion
    written = cc.camera_params(cal, 0.0)
    assert abs(written.diagonal_fov_deg - diagonal) < 1.0 and written.aspect == pytest.approx(4 / 3)


@pytest.mark.parametrize("pitch, board_yaw, roll", [(-11.0, 15.0, 0.0), (4.0, -25.0, 0.0), (-11.0, 0.0, 90.0)])
def test_pitch_from_a_vertical_board(pitch, board_yaw, roll):
    """Landscape or portrait, turned about the vertical: the pitch is the optical axis' elevation."""
    cam = small(CameraParams(pitch_deg=pitch))
    cal = calibrated(cam, count=12, seed=1)
    rvec, _, error = cc.board_pose(cc.find_corners(level_view(cam, board_yaw, roll), cc.Board()), cal)
    measured, lean = cc.pitch_from_rvec(rvec)
    assert abs(measured - pitch) < 1.0
    assert abs(lean) < 1.0 and error < 1.0


def test_pitch_sign_and_lean_from_rotations():
    # camera level looking at an upright board: identity; pitched up by p: the board appears rotated by -p about x
    assert cc.pitch_from_rvec(np.zeros(3)) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert cc.pitch_from_rvec(np.array([-math.radians(10), 0.0, 0.0]))[0] == pytest.approx(10.0)
    assert cc.pitch_from_rvec(np.array([0.0, 0.0, math.pi]))[0] == pytest.approx(0.0, abs=1e-9)  # upside-down ids
    # turned 5 deg about the optical axis (clockwise in the picture): the board's top leans right
    assert cc.pitch_from_rvec(np.array([0.0, 0.0, math.radians(5)]))[1] == pytest.approx(5.0)


def test_charuco_board_calibrates_and_gives_the_pitch():
    cam = small(CameraParams(diagonal_fov_deg=75.0, pitch_deg=-6.0))
    board = cc.Board(kind="charuco")
    texture = charuco_texture()
    cal = calibrated(cam, count=10, seed=2, board=board, texture=texture)
    assert abs(cal.diagonal_fov_deg - 75.0) < 1.0 and cal.rms_px < 1.0
    rvec, _, _ = cc.board_pose(cc.find_corners(level_view(cam, 20.0, texture=texture), board), cal)
    assert abs(cc.pitch_from_rvec(rvec)[0] + 6.0) < 1.0


def test_a_misdetected_view_is_dropped():
    cam = small(CameraParams())
    views = [cc.find_corners(render_board(cam, pose), cc.Board()) for pose in calibration_poses(cam, 8, seed=4)]
    obj, img = views[5]
    views[5] = (obj, img + np.random.default_rng(0).normal(0, 4.0, img.shape).astype(np.float32))
    cal = cc.calibrate(views, SIZE)
    assert cal.rejected_views == [5] and 5 not in cal.used_views and len(cal.used_views) == 7
    assert cal.rms_px < 0.5 and abs(cal.diagonal_fov_deg - 82.6) < 1.0


def test_pattern_and_views_are_checked():
    assert cc.parse_pattern("9x6") == (9, 6) and cc.parse_pattern("7X5") == (7, 5)
    for bad in ("9", "9x", "1x6", "axb"):
        with pytest.raises(ValueError):
            cc.parse_pattern(bad)
    with pytest.raises(cc.CalibrationError, match="at least 3"):
        cc.calibrate([], SIZE)
    with pytest.raises(cc.CalibrationError, match="need"):
        cc.charuco_board(cc.Board((20, 20), kind="charuco"))
    assert cc.find_corners(np.full((480, 640), 128, np.uint8), cc.Board()) is None


# ------------------------------------------------------------------ the command


def write_views(folder: Path, cam: CameraParams, count: int = 12, seed: int = 3) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, pose in enumerate(calibration_poses(cam, count, seed)):
        cv2.imwrite(str(folder / f"view_{i:02d}.png"), render_board(cam, pose))


def test_cli_calibrates_and_writes_camera_toml(tmp_path, capsys):
    cam = small(CameraParams(diagonal_fov_deg=82.6, pitch_deg=-11.0))
    write_views(tmp_path / "views", cam)
    cv2.imwrite(str(tmp_path / "level.jpg"), level_view(cam), [cv2.IMWRITE_JPEG_QUALITY, 95])
    out = tmp_path / "camera.toml"
    argv = ["camera", "calibrate", "--images", str(tmp_path / "views"), "--level-image", str(tmp_path / "level.jpg"),
            "--out", str(out)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    for word in ("fx", "fy", "cx", "cy", "k1", "px RMS", "deg diagonal", "pitch: -11.0", f"wrote {out}"):
        assert word in printed, word
    written = load_camera(out)
    assert abs(written.diagonal_fov_deg - 82.6) < 1.0 and abs(written.pitch_deg + 11.0) < 1.0
    assert (written.width, written.height) == SIZE and written.aspect == pytest.approx(4 / 3)
    import tomllib

    info = tomllib.loads(out.read_text())["calibration"]
    assert info["images_used"] == 12 and info["images_rejected"] == 0 and info["pitch_measured"] is True
    assert info["pattern"] == "9x6" and info["square_m"] == 0.025 and len(info["dist"]) == 5
    assert info["rms_px"] < 1.0 and {"fx", "fy", "cx", "cy", "date"} <= set(info)

    # an existing file is kept unless --force; without --level-image the pitch is 0 and marked not measured
    assert cli.main(argv[:-4] + ["--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli.main(argv[:-4] + ["--out", str(out), "--force"]) == 0
    assert load_camera(out).pitch_deg == 0.0
    assert tomllib.loads(out.read_text())["calibration"]["pitch_measured"] is False


def test_cli_board_writes_a_printable_board_that_is_found(tmp_path, capsys):
    for kind in ("checkerboard", "charuco"):
        out = tmp_path / f"{kind}.png"
        assert cli.main(["camera", "board", "--board", kind, "--dpi", "100", "--out", str(out)]) == 0
        picture = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
        assert picture.shape == (9 * 98, 12 * 98)  # 25 mm at 100 dpi: 98 dots; 10 x 7 squares and a margin
        assert cc.find_corners(picture, cc.Board(kind=kind)) is not None


def run_cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "tello_npe", "camera", "calibrate", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60, check=False)


def test_cli_bad_input_is_one_line_naming_the_folder(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        cv2.imwrite(str(blank / f"{i}.png"), np.full((480, 640), 90 + 40 * i, np.uint8))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.jpg").write_bytes(b"not a picture")
    for folder, words, name in ((empty, "no .png", str(empty)), (blank, "no 9x6 checkerboard found", str(blank)),
                                (broken, "cannot read", str(broken / "a.jpg"))):
        done = run_cli("--images", str(folder), "--out", str(tmp_path / "camera.toml"))
        assert done.returncode != 0
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and name in lines[0] and words in lines[0], done.stderr
        assert "Traceback" not in done.stderr + done.stdout
    assert not (tmp_path / "camera.toml").exists()


def test_cli_too_few_views_and_a_level_image_without_a_board(tmp_path, capsys):
    cam = small(CameraParams())
    write_views(tmp_path / "two", cam, count=2)
    assert cli.main(["camera", "calibrate", "--images", str(tmp_path / "two"), "--out", str(tmp_path / "c.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert "only 2 of 2" in err and str(tmp_path / "two") in err and len(err.splitlines()) == 1
    write_views(tmp_path / "views", cam, count=4)
    cv2.imwrite(str(tmp_path / "level.png"), np.full((480, 640), 128, np.uint8))
    assert cli.main(["camera", "calibrate", "--images", str(tmp_path / "views"),
                     "--level-image", str(tmp_path / "level.png"), "--out", str(tmp_path / "c.toml")]) == 2
    err = capsys.readouterr().err.strip()
    assert str(tmp_path / "level.png") in err and "no 9x6 checkerboard" in err
    assert not (tmp_path / "c.toml").exists()


def test_cli_tello_arguments_parse_without_a_drone():
    args = cli.build_parser("camera").parse_args(["camera", "calibrate", "--tello", "192.168.10.1", "--frames", "20"])
    assert args.tello == "192.168.10.1" and args.frames == 20 and args.images is None and args.interval == 0.5
    with pytest.raises(SystemExit):  # one source, not both
        cli.build_parser("camera").parse_args(["camera", "calibrate", "--tello", "h", "--images", "d"])
    with pytest.raises(SystemExit):
        cli.build_parser("camera").parse_args(["camera", "calibrate", "--images", "d", "--pattern", "9"])
