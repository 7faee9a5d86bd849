"""`tello-npe camera calibrate|board`: measure the drone's camera and write `camera.toml`.

`calibrate` finds a checkerboard (or ChArUco board) in pictures read from a
folder (`--images DIR`) or grabbed from the Tello's video (`--tello HOST`),
calibrates with OpenCV and writes the camera the twin should render with:
the diagonal field of view from the focal lengths, the pictures' aspect,
k1 and k2, and the optical axis' pitch measured in one picture of a board
standing vertical (`--level-image`; see tello_npe/camera_calibration.py for
the definition). OpenCV's full result goes to the file's [calibration]
table. `board` writes a printable board.

This module is the I/O edge (files, the drone, the terminal); the arithmetic
is in tello_npe/camera_calibration.py. An error is one line on stderr that
names the file or folder, and exit status 2.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import sys
import time
from pathlib import Path

import numpy as np

from tello_npe.camera import CameraError, camera_toml, parse_camera
from tello_npe.tomlfile import tomllib

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class CommandError(Exception):
    """One line for the user: what went wrong, naming the file or folder."""


def _pattern(text: str) -> tuple[int, int]:
    from tello_npe.camera_calibration import parse_pattern

    try:
        return parse_pattern(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return value


def _count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return value


def _board_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--board", choices=("checkerboard", "charuco"), default="checkerboard",
                   help="the target's kind (default checkerboard)")
    p.add_argument("--pattern", type=_pattern, default=(9, 6), metavar="COLSxROWS",
                   help="inner corners along a row and a column (default 9x6, i.e. 10x7 squares; "
                        "the same count for a ChArUco board)")
    p.add_argument("--square", type=_positive, default=0.025, metavar="M",
                   help="side of a square in metres, as printed (default 0.025)")
    p.add_argument("--marker", type=_positive, default=None, metavar="M",
                   help="ChArUco: side of a marker in metres (default 0.7 of a square)")
    p.add_argument("--dictionary", default="DICT_4X4_50",
                   help="ChArUco: OpenCV's ArUco dictionary of the markers (default DICT_4X4_50)")
    p.add_argument("--legacy", action="store_true",
                   help="ChArUco: the layout of OpenCV before 4.6 and of calib.io "
                        "(differs only for an even number of square rows)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    cal = sub.add_parser(
        "calibrate", help="calibrate from pictures of a board (writes camera.toml)",
        description="Calibrate the camera from 15-25 pictures of a board seen from varied angles and places, "
                    "and measure its pitch from one picture of the board standing vertical (--level-image).")
    source = cal.add_mutually_exclusive_group(required=True)
    source.add_argument("--images", metavar="DIR", help="a folder of .png / .jpg pictures")
    source.add_argument("--tello", metavar="HOST[:PORT]",
                        help="grab the pictures from a Tello's video (e.g. 192.168.10.1); move the board between them")
    cal.add_argument("--frames", type=_count, default=30, metavar="N",
                     help="--tello: how many frames to grab, one every --interval s (default 30)")
    cal.add_argument("--interval", type=_positive, default=0.5, metavar="S",
                     help="--tello: seconds between grabbed frames (default 0.5)")
    cal.add_argument("--save-frames", metavar="DIR",
                     help="--tello: also write the grabbed frames here as PNG (to pick a --level-image from, "
                          "or to calibrate again with --images)")
    _board_arguments(cal)
    cal.add_argument("--level-image", metavar="FILE",
                     help="a picture of the board standing vertical, taken with the drone level: gives the "
                          "camera's pitch (without it the pitch is written as 0 and marked not measured)")
    cal.add_argument("--out", default="camera.toml", metavar="FILE", help="where to write (default camera.toml)")
    cal.add_argument("--force", action="store_true", help="overwrite --out if it exists")

    board = sub.add_parser("board", help="write a printable board as PNG",
                           description="Write the board `camera calibrate` looks for, to print at --dpi "
                                       "(at 100%%, no fit-to-page), with a white margin of one square.")
    _board_arguments(board)
    board.add_argument("--dpi", type=_positive, default=300.0, help="printer dots per inch (default 300)")
    board.add_argument("--out", required=True, metavar="FILE", help="PNG file to write")
    board.add_argument("--force", action="store_true", help="overwrite --out if it exists")


def _board(args: argparse.Namespace):
    from tello_npe.camera_calibration import Board

    return Board(tuple(args.pattern), args.square, args.board, args.marker, args.dictionary, args.legacy)


def read_image(path: Path) -> np.ndarray:
    """A picture as an array (as stored: grey or BGR); CommandError naming the file when it cannot be decoded."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise CommandError(f"{path}: no such file")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise CommandError(f"{path}: cannot read as an image")
    return image


def images_from_dir(folder: Path) -> list[tuple[str, np.ndarray]]:
    """(file name, picture) of every .png / .jpg in the folder, sorted by name."""
    if not folder.is_dir():
        raise CommandError(f"{folder}: not a folder")
    files = sorted(f for f in folder.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
    if not files:
        raise CommandError(f"{folder}: no .png or .jpg pictures")
    return [(f.name, read_image(f)) for f in files]


def grab_tello(address: str, count: int, interval: float, board, save: Path | None) -> list[tuple[str, np.ndarray]]:
    """`count` frames of the Tello's video, one every `interval` s, telling as it goes whether each shows the board.

    djitellopy's frames are RGB; they are turned into BGR, the order of
    pictures read from files, so that saved frames look right.
    """
    import cv2
    from djitellopy import Tello

    from tello_npe.camera_calibration import find_corners
    from tello_npe.flight.tello_link import parse_address

    try:
        host, port = parse_address(address)
    except ValueError as e:
        raise CommandError(str(e)) from None
    if save is not None:
        save.mkdir(parents=True, exist_ok=True)
    frames: list[tuple[str, np.ndarray]] = []
    Tello.LOGGER.setLevel(logging.ERROR)  # its INFO and retry warnings would bury the one-line error
    tello = None
    try:
        tello = Tello(host=host)  # binds djitellopy's UDP ports: may fail too
        tello.address = (host, port)  # djitellopy always addresses port 8889; a mock may listen elsewhere
        print(f"connecting to the Tello at {host}:{port} ...", flush=True)
        tello.connect()
        tello.streamon()
        reader = tello.get_frame_read()
        last = None
        deadline = time.monotonic() + count * interval + 30.0
        print(f"grabbing {count} frames, one every {interval:g} s: move the board between them", flush=True)
        while len(frames) < count:
            if time.monotonic() > deadline:
                raise CommandError(f"--tello {address}: the video stopped after {len(frames)} frames")
            time.sleep(interval)
            frame = reader.frame
            if frame is None or frame is last or not frame.any():  # none yet, the same one, or the reader's blank
                continue
            last = frame
            name = f"frame_{len(frames):03d}.png"
            frames.append((name, cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR)))
            if save is not None:
                cv2.imwrite(str(save / name), frames[-1][1])
            seen = find_corners(frames[-1][1], board) is not None
            print(f"  {name}: {'board' if seen else 'no board'}", flush=True)
        tello.streamoff()
    except CommandError:
        raise
    except Exception as e:  # djitellopy's TelloException, PyAV's errors, sockets
        raise CommandError(f"--tello {address}: {type(e).__name__}: {e}") from None
    finally:
        if tello is not None:
            try:
                tello.end()
            except Exception:  # noqa: BLE001 - already gone: nothing more to close
                pass
    return frames


def calibrate_command(args: argparse.Namespace) -> int:
    from tello_npe import camera_calibration as cc

    out = Path(args.out)
    if out.exists() and not args.force:
        raise CommandError(f"{out}: exists (--force to overwrite)")
    board = _board(args)
    try:
        if board.kind == "charuco":
            cc.charuco_board(board)  # a bad dictionary or marker size is said before any picture is read
    except cc.CalibrationError as e:
        raise CommandError(f"--board charuco: {e}") from None
    if args.images is not None:
        source = str(Path(args.images))
        pictures = images_from_dir(Path(args.images))
    else:
        source = f"--tello {args.tello}"
        pictures = grab_tello(args.tello, args.frames, args.interval, board,
                              Path(args.save_frames) if args.save_frames else None)
        if not pictures:
            raise CommandError(f"{source}: no frames")

    size = (pictures[0][1].shape[1], pictures[0][1].shape[0])
    views, names, missed = [], [], []
    for name, picture in pictures:
        if (picture.shape[1], picture.shape[0]) != size:
            named = Path(args.images) / name if args.images is not None else f"{source}: {name}"
            raise CommandError(f"{named}: {picture.shape[1]}x{picture.shape[0]} pixels, the first "
                               f"picture has {size[0]}x{size[1]}: one calibration is for one picture size")
        found = cc.find_corners(picture, board)
        if found is None:
            missed.append(name)
        else:
            views.append(found)
            names.append(name)
    if not views:
        raise CommandError(f"{source}: no {board.label()} found in any of the {len(pictures)} pictures "
                           f"(check --pattern: inner corners, not squares)")
    if len(views) < cc.MIN_VIEWS:
        raise CommandError(f"{source}: board found in only {len(views)} of {len(pictures)} pictures; "
                           f"calibration needs at least {cc.MIN_VIEWS} (15-25 is good)")
    try:
        cal = cc.calibrate(views, size)
    except cc.CalibrationError as e:
        raise CommandError(f"{source}: {e}") from None
    outliers = [names[i] for i in cal.rejected_views]

    pitch, roll, level_error = 0.0, None, None
    if args.level_image:
        level_path = Path(args.level_image)
        level = read_image(level_path)
        if (level.shape[1], level.shape[0]) != size:
            raise CommandError(f"{level_path}: {level.shape[1]}x{level.shape[0]} pixels, the calibration "
                               f"pictures have {size[0]}x{size[1]}")
        found = cc.find_corners(level, board)
        if found is None:
            raise CommandError(f"{level_path}: no {board.label()} found")
        try:
            rvec, _, level_error = cc.board_pose(found, cal)
        except cc.CalibrationError as e:
            raise CommandError(f"{level_path}: {e}") from None
        pitch, roll = cc.pitch_from_rvec(rvec)

    cam = cc.camera_params(cal, pitch)
    calibration = {
        "fx": cal.fx, "fy": cal.fy, "cx": cal.cx, "cy": cal.cy,
        "dist": [float(d) for d in cal.dist],
        "rms_px": cal.rms_px,
        "images_used": len(cal.used_views),
        "images_rejected": len(missed) + len(outliers),
        "board": board.kind,
        "pattern": f"{board.pattern[0]}x{board.pattern[1]}",
        "square_m": board.square,
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "pitch_measured": bool(args.level_image),
    }
    if args.level_image:
        calibration.update(level_image=str(args.level_image), level_roll_deg=roll, level_rms_px=level_error)
    comment = (f"Measured by `tello-npe camera calibrate` from {source}.\n"
               "[camera] is what the twin renders (a pinhole, principal point at the centre);\n"
               "[calibration] is OpenCV's full result, for the record (dist: k1, k2, p1, p2, k3).")
    text = camera_toml(cam, {"calibration": calibration}, comment)
    try:  # what load_camera will read back: a wild result is refused here, not at the next training run
        parse_camera(tomllib.loads(text), str(out))
    except CameraError as e:
        raise CommandError(f"{source}: the calibration is not a usable camera ({e}); take the pictures again") \
            from None

    print(f"pictures: {len(pictures)} from {source}, board found in {len(views)}"
          + (f", not in {len(missed)} ({', '.join(missed[:5])}{', ...' if len(missed) > 5 else ''})" if missed else "")
          + (f"; dropped as outliers: {', '.join(outliers)}" if outliers else ""))
    print(f"picture size: {size[0]}x{size[1]}")
    print(f"focal length: fx {cal.fx:.2f}  fy {cal.fy:.2f} px;  principal point: cx {cal.cx:.2f}  cy {cal.cy:.2f} px")
    k1, k2, p1, p2, k3 = (float(d) for d in cal.dist)
    print(f"distortion: k1 {k1:.5f}  k2 {k2:.5f}  p1 {p1:.5f}  p2 {p2:.5f}  k3 {k3:.5f} (held at 0)")
    warn = "  (over 1 px: retake the blurred or bent pictures)" if cal.rms_px > 1 else ""
    print(f"reprojection error: {cal.rms_px:.3f} px RMS{warn}")
    print(f"field of view: {cal.diagonal_fov_deg:.2f} deg diagonal, "
          f"{cal.horizontal_fov_deg:.2f} x {cal.vertical_fov_deg:.2f} deg")
    if args.level_image:
        print(f"pitch: {pitch:+.2f} deg ({'up' if pitch >= 0 else 'down'}; from {args.level_image}: the board's "
              f"vertical leans {roll:+.2f} deg in the picture, {level_error:.3f} px RMS)")
    else:
        print("pitch: not measured (no --level-image): written as 0")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(f"wrote {out}")
    return 0


def board_command(args: argparse.Namespace) -> int:
    """A printable board: squares of args.square m at args.dpi, with a white margin of one square."""
    import cv2

    from tello_npe import camera_calibration as cc

    out = Path(args.out)
    if out.exists() and not args.force:
        raise CommandError(f"{out}: exists (--force to overwrite)")
    board = _board(args)
    cols, rows = board.pattern
    px = round(board.square / 0.0254 * args.dpi)
    if px < 8:
        raise CommandError(f"--square {board.square:g} at --dpi {args.dpi:g} is {px} dots: too small to print")
    if board.kind == "charuco":
        try:
            squares = cc.charuco_board(board).generateImage(((cols + 1) * px, (rows + 1) * px), marginSize=0,
                                                            borderBits=1)
        except cc.CalibrationError as e:
            raise CommandError(f"--board charuco: {e}") from None
    else:
        iy, ix = np.mgrid[0:(rows + 1) * px, 0:(cols + 1) * px] // px
        squares = np.where((ix + iy) % 2 == 0, 0, 255).astype(np.uint8)  # the corner square dark
    picture = cv2.copyMakeBorder(squares, px, px, px, px, cv2.BORDER_CONSTANT, value=255)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), picture):
        raise CommandError(f"{out}: cannot write (use a .png name)")
    width_mm, height_mm = (cols + 1) * board.square * 1000, (rows + 1) * board.square * 1000
    print(f"wrote {out}: {board.label()}, {cols + 1}x{rows + 1} squares of {board.square * 1000:g} mm "
          f"({width_mm:g} x {height_mm:g} mm), {picture.shape[1]}x{picture.shape[0]} px at {args.dpi:g} dpi; "
          f"print at 100% and measure a square: pass what you measure as --square")
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        if args.action == "board":
            return board_command(args)
        return calibrate_command(args)
    except CommandError as e:
        print(f"tello-npe camera {args.action}: {e}", file=sys.stderr)
        return 2
