"""Camera calibration from pictures of a board: the arithmetic behind `tello-npe camera calibrate`.

Functions of arrays, no file or network I/O (camera_cli.py is that edge):
find the board's corners in a picture, calibrate with OpenCV (intrinsics,
distortion, reprojection error), turn the focal lengths into fields of view,
and measure the optical axis' pitch from one view of a vertical board.

Pitch, exactly: in the level view the board stands vertical (its plane
contains the world's up direction) with its squares' edges horizontal and
vertical, landscape or portrait, turned about the vertical any way that keeps
it in view, and the drone stands level. `cv2.solvePnP` gives the board's axes
in the camera frame (OpenCV's: x right, y down, z the optical axis); of the
board's two in-plane axes, the vertical one is the one nearer the picture's
vertical, and its sign is chosen to point up in the picture. That is the
world's up, u, in camera coordinates, and

    pitch = asin(u . z) = asin(u_z)   (+: the camera looks above the horizon)

which is CameraParams.pitch_deg's sign. A board leaning back by d degrees
shifts the pitch by d: stand it against a plumb line or a spirit level. The
board's vertical should look vertical in the picture too; how far it leans
there (`roll_deg`) is reported as a check of the set-up.

Boards: a checkerboard of COLS x ROWS inner corners (OpenCV's pattern size),
or a ChArUco board with the same inner corners, i.e. (COLS + 1) x (ROWS + 1)
squares, whose corners are found even when part of it is out of the picture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from tello_npe.camera import CameraParams, diagonal_fov_from_focal


class CalibrationError(ValueError):
    """The pictures cannot give a calibration; the message says why (the caller adds the file or folder)."""


MIN_VIEWS = 3  # OpenCV's minimum for a planar target is 2; 3 is the least that also constrains the distortion
MIN_CHARUCO_CORNERS = 8  # a partial ChArUco view with fewer says little and can make OpenCV's initial guess fail


def parse_pattern(text: str) -> tuple[int, int]:
    """'9x6' -> (9, 6): inner corners along a row, and along a column."""
    parts = str(text).lower().replace("*", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"pattern {text!r}: expected COLSxROWS inner corners, e.g. 9x6") from None
    if cols < 2 or rows < 2:
        raise ValueError(f"pattern {text!r}: needs at least 2 inner corners each way")
    return cols, rows


@dataclass(frozen=True)
class Board:
    """The printed target; `square` and `marker` in metres."""

    pattern: tuple[int, int] = (9, 6)
    """inner corners: along a row, along a column"""
    square: float = 0.025
    kind: str = "checkerboard"
    """'checkerboard' or 'charuco'"""
    marker: float | None = None
    """ChArUco: the markers' side (default 0.7 of a square)"""
    dictionary: str = "DICT_4X4_50"
    """ChArUco: OpenCV's name of the markers' dictionary"""
    legacy: bool = False
    """ChArUco: the pattern of OpenCV < 4.6 and calib.io (differs only for an even number of square rows)"""

    def object_points(self) -> np.ndarray:
        """Every inner corner on the board, (rows * cols, 3) float32, in OpenCV's order: along a row first."""
        cols, rows = self.pattern
        grid = np.zeros((rows * cols, 3), np.float32)
        grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * self.square
        return grid

    def label(self) -> str:
        return f"{self.pattern[0]}x{self.pattern[1]} {self.kind}"


def charuco_board(board: Board):
    """OpenCV's CharucoBoard for `board` (its corner ids follow Board.object_points' order)."""
    cols, rows = board.pattern
    name = board.dictionary.upper()
    if not name.startswith("DICT_"):
        name = "DICT_" + name
    if not hasattr(cv2.aruco, name):
        raise CalibrationError(f"unknown ArUco dictionary {board.dictionary!r} (e.g. DICT_4X4_50, DICT_6X6_250)")
    marker = board.marker if board.marker is not None else 0.7 * board.square
    if not 0 < marker < board.square:
        raise CalibrationError(f"marker side {marker:g} m must be less than the square's {board.square:g} m")
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    needed = (cols + 1) * (rows + 1) // 2  # a marker in every other square
    if needed > len(dictionary.bytesList):
        raise CalibrationError(f"{name} has {len(dictionary.bytesList)} markers; {cols + 1}x{rows + 1} squares "
                               f"need {needed}")
    b = cv2.aruco.CharucoBoard((cols + 1, rows + 1), board.square, marker, dictionary)
    b.setLegacyPattern(board.legacy)
    return b


def to_gray(image: np.ndarray) -> np.ndarray:
    """8-bit grey from grey, BGR(A) or RGB pictures (the channel order hardly matters for finding a board)."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image


def find_corners(image: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray] | None:
    """(object points (N, 3), image points (N, 2)), float32, of the board's corners found in the picture; or None."""
    gray = to_gray(image)
    if board.kind == "charuco":
        return _find_charuco(gray, board)
    if board.kind != "checkerboard":
        raise CalibrationError(f"unknown board kind {board.kind!r} (checkerboard or charuco)")
    pattern = tuple(board.pattern)
    found, corners = cv2.findChessboardCorners(
        gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
    if found:
        corners = _refine(gray, corners.reshape(-1, 2), pattern)
    else:  # the sector-based detector copes better with blur and compression, at ~50 x the time
        found, corners = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        corners = corners.reshape(-1, 2)
    return board.object_points(), corners.astype(np.float32)


def _refine(gray: np.ndarray, corners: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """Subpixel corners; the search window stays inside the smallest square (it must not reach a neighbour)."""
    cols, rows = pattern
    grid = corners.reshape(rows, cols, 2)
    spacing = min(np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
                  np.linalg.norm(np.diff(grid, axis=0), axis=2).min())
    half = int(np.clip(round(0.3 * spacing), 2, 11))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    return cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2).astype(np.float32), (half, half), (-1, -1),
                            criteria).reshape(-1, 2)


def _find_charuco(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray] | None:
    detector = cv2.aruco.CharucoDetector(charuco_board(board))
    corners, ids, _, _ = detector.detectBoard(gray)
    if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
        return None
    ids = ids.reshape(-1)
    obj = board.object_points()[ids]
    img = corners.reshape(-1, 2).astype(np.float32)
    # all found corners on one line of the board give no homography: not a view
    if np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(axis=0), tol=1e-9) < 2:
        return None
    return obj, img


@dataclass
class Calibration:
    """OpenCV's calibration of one camera at one picture size."""

    width: int
    height: int
    camera_matrix: np.ndarray
    dist: np.ndarray
    """OpenCV's (k1, k2, p1, p2, k3)"""
    rms_px: float
    """reprojection error over all the views used, pixels RMS"""
    used_views: list[int] = field(default_factory=list)
    """indices into the views given of those calibrated with"""
    view_rms_px: list[float] = field(default_factory=list)
    """reprojection error of each view used, pixels RMS"""
    rejected_views: list[int] = field(default_factory=list)
    """indices into the views given of those dropped as outliers"""

    @property
    def fx(self) -> float:
        return float(self.camera_matrix[0, 0])

    @property
    def fy(self) -> float:
        return float(self.camera_matrix[1, 1])

    @property
    def cx(self) -> float:
        return float(self.camera_matrix[0, 2])

    @property
    def cy(self) -> float:
        return float(self.camera_matrix[1, 2])

    @property
    def diagonal_fov_deg(self) -> float:
        return diagonal_fov_from_focal(self.fx, self.fy, self.width, self.height)

    @property
    def horizontal_fov_deg(self) -> float:
        return math.degrees(2 * math.atan(self.width / (2 * self.fx)))

    @property
    def vertical_fov_deg(self) -> float:
        return math.degrees(2 * math.atan(self.height / (2 * self.fy)))


def calibrate(views: list[tuple[np.ndarray, np.ndarray]], image_size: tuple[int, int],
              outlier_factor: float = 3.0) -> Calibration:
    """Calibrate from views of (object points, image points) in pictures of `image_size` (width, height).

    k3 is held at 0: a few views of a flat board cannot tell it from k1 and
    k2 on a narrow lens, and camera.toml keeps k1, k2 only. A view whose
    reprojection error exceeds `outlier_factor` x the median (and 1 px) is
    dropped once and the rest calibrated again: one blurred or mis-detected
    picture should not bend the result.
    """
    if len(views) < MIN_VIEWS:
        raise CalibrationError(f"{len(views)} usable view(s); calibration needs at least {MIN_VIEWS}")
    width, height = (int(v) for v in image_size)
    keep = list(range(len(views)))
    rejected: list[int] = []
    for attempt in range(2):
        rms, matrix, dist, per_view = _calibrate(views, keep, (width, height))
        limit = max(1.0, outlier_factor * float(np.median(per_view)))
        worst = [i for i, e in zip(keep, per_view, strict=True) if e > limit]
        if attempt or not worst or len(keep) - len(worst) < MIN_VIEWS:
            break
        rejected = worst
        keep = [i for i in keep if i not in worst]
    return Calibration(width, height, matrix, dist.reshape(-1)[:5], float(rms), keep, per_view, rejected)


def _calibrate(views, keep, size):
    obj = [views[i][0].reshape(-1, 1, 3).astype(np.float32) for i in keep]
    img = [views[i][1].reshape(-1, 1, 2).astype(np.float32) for i in keep]
    try:
        rms, matrix, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=cv2.CALIB_FIX_K3)
    except cv2.error as e:
        raise CalibrationError(f"OpenCV could not calibrate: {str(e).strip().splitlines()[-1]}") from None
    per_view = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        projected, _ = cv2.projectPoints(o, r, t, matrix, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((projected - i) ** 2, axis=2)))))
    return rms, matrix, dist, per_view


def board_pose(view: tuple[np.ndarray, np.ndarray], cal: Calibration) -> tuple[np.ndarray, np.ndarray, float]:
    """(rvec, tvec, reprojection error px RMS) of the board in one view, with the calibrated camera."""
    obj, img = (np.asarray(a, np.float64) for a in view)
    ok, rvec, tvec = cv2.solvePnP(obj, img, cal.camera_matrix, cal.dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError("solvePnP found no pose for the board")
    projected, _ = cv2.projectPoints(obj, rvec, tvec, cal.camera_matrix, cal.dist)
    error = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - img) ** 2, axis=1))))
    return rvec.reshape(3), tvec.reshape(3), error


def pitch_from_rvec(rvec: np.ndarray) -> tuple[float, float]:
    """(pitch, roll) in degrees of a camera that sees a vertical board with rotation `rvec` (see the module doc).

    pitch: the optical axis above the horizon (+ up); roll: how far the board's
    vertical leans in the picture (+: its top to the right), 0 for a level
    camera and an upright board.
    """
    rot, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    in_plane = (rot[:, 0], rot[:, 1])  # the board's rows and columns in camera coordinates
    up = max(in_plane, key=lambda axis: abs(axis[1]))  # the one nearer the picture's vertical (y)
    if up[1] > 0:  # picture y points down; the world's up points up in the picture
        up = -up
    up = up / np.linalg.norm(up)
    pitch = math.degrees(math.asin(float(np.clip(up[2], -1.0, 1.0))))
    roll = math.degrees(math.atan2(float(up[0]), float(-up[1])))
    return pitch, roll


def camera_params(cal: Calibration, pitch_deg: float = 0.0, base: CameraParams | None = None) -> CameraParams:
    """The CameraParams of a calibration: its diagonal field of view, the pictures' aspect, k1, k2, the pitch.

    The twin renders a pinhole with its principal point at the centre; cx,
    cy and the tangential terms are recorded in camera.toml's [calibration]
    table, not rendered. The other fields come from `base` (the defaults).
    """
    base = base or CameraParams()
    return CameraParams(
        diagonal_fov_deg=round(cal.diagonal_fov_deg, 4), aspect=cal.width / cal.height,
        pitch_deg=round(float(pitch_deg), 4), width=cal.width, height=cal.height,
        k1=round(float(cal.dist[0]), 6), k2=round(float(cal.dist[1]), 6),
        forward_offset=base.forward_offset, near=base.near, far=base.far)
