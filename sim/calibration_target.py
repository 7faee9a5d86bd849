"""Pictures of a checkerboard as the twin's camera would take them: the test target of `tello-npe camera calibrate`.

The point of rendering the board here, rather than drawing it with OpenCV's
own projection, is that the pictures come from *the twin's* camera model:
the per-pixel rays are built with the formula of `Twin._ray_grid` (a pinhole
of the camera's vertical field of view and aspect, pixel centres at
i + 0.5) and the camera's basis with that of `Twin._camera_frame` (yaw about
world z, pitch of the optical axis, + up). A calibration that recovers the
field of view and pitch from these pictures therefore recovers the camera
the twin renders with (tests/test_camera.py also checks the two formulas
against a live Twin).

The board is a plane, so each ray is intersected with it analytically; the
picture is rendered at `supersample` x the resolution and box-filtered down,
which gives the grey edges that subpixel corner detection needs. A white
margin surrounds the squares (OpenCV looks for the board's outer border).
A texture (`charuco_texture`: a ChArUco board's squares and markers) can
replace the plain squares.

World frame: z up, the twin's. numpy only, but for OpenCV drawing the
ChArUco markers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tello_npe.camera import CameraParams


def camera_basis(yaw: float, pitch_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(forward, right, up) of a camera at `yaw` (rad) pitched `pitch_deg` (+ up): Twin._camera_frame's formula."""
    c, s = math.cos(yaw), math.sin(yaw)
    pitch = math.radians(pitch_deg)
    cp, sp = math.cos(pitch), math.sin(pitch)
    forward = np.array([c * cp, s * cp, sp])
    right = np.array([s, -c, 0.0])
    up = np.array([-c * sp, -s * sp, cp])
    return forward, right, up


def ray_coefficients(camera: CameraParams, width: int, height: int, n: int = 1,
                     box: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Twin._ray_grid's formula: the right coefficients of the columns' rays (1, W) and the up ones of the rows' (H, 1).

    With `n` > 1, n x n samples per pixel (the same formula at n times the
    resolution); `box` (x0, x1, y0, y1) keeps only those pixels' samples.
    """
    x0, x1, y0, y1 = box or (0, width, 0, height)
    tan_v = math.tan(math.radians(camera.vertical_fov_deg) / 2)
    kx = (2 * (np.arange(x0 * n, x1 * n) + 0.5) / (width * n) - 1) * tan_v * camera.aspect
    ky = (1 - 2 * (np.arange(y0 * n, y1 * n) + 0.5) / (height * n)) * tan_v
    return kx[None, :], ky[:, None]


def ray_grid(camera: CameraParams, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel (height, width), the right and up coefficients of its ray (forward coefficient 1), as the twin's."""
    kx, ky = ray_coefficients(camera, width, height)
    return np.broadcast_to(kx, (height, width)), np.broadcast_to(ky, (height, width))


def intrinsics(camera: CameraParams, width: int, height: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in OpenCV's pixel convention (pixel i's centre at x = i) of that ray grid.

    Column i's ray has right coefficient (2 (i + 0.5) / W - 1) tan_v aspect =
    (i - (W / 2 - 0.5)) / fx, so fx = W / (2 tan_v aspect), cx = W / 2 - 0.5;
    rows likewise, with up = -y.
    """
    tan_v = math.tan(math.radians(camera.vertical_fov_deg) / 2)
    return width / (2 * tan_v * camera.aspect), height / (2 * tan_v), width / 2 - 0.5, height / 2 - 0.5


@dataclass(frozen=True)
class BoardPose:
    """Where the board stands, world frame.

    At yaw = tilt = roll = 0 the board is vertical and faces a camera looking
    along +x (the twin's yaw 0): its rows run along world -y (the camera's
    right), its columns down (world -z), so the board's own z axis, rows x
    columns, points along +x, away from such a camera: OpenCV's convention for
    an upright board seen straight on. Then, in this order: `roll` turns the
    board in its own plane (about world x), `tilt` leans its top away from the
    camera (about world y, 0: vertical), `yaw` turns it about world z.
    """

    center: tuple[float, float, float] = (0.5, 0.0, 0.0)
    """m: the centre of the squares (not of the white margin)"""
    yaw_deg: float = 0.0
    tilt_deg: float = 0.0
    roll_deg: float = 0.0

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The board's (row direction, column direction, normal) in the world."""
        cr, sr = math.cos(math.radians(self.roll_deg)), math.sin(math.radians(self.roll_deg))
        ct, st = math.cos(math.radians(self.tilt_deg)), math.sin(math.radians(self.tilt_deg))
        cy, sy = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[ct, 0, st], [0, 1, 0], [-st, 0, ct]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        rot = rz @ ry @ rx
        base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: rows, columns, normal
        world = rot @ base
        return world[:, 0], world[:, 1], world[:, 2]


def corner_points(pose: BoardPose, pattern: tuple[int, int], square: float) -> np.ndarray:
    """The inner corners in the world, (rows * cols, 3), in OpenCV's object-point order (along a row first)."""
    cols, rows = pattern
    a, b, _ = pose.axes()
    u = (np.arange(cols) - (cols - 1) / 2) * square
    v = (np.arange(rows) - (rows - 1) / 2) * square
    uu, vv = np.meshgrid(u, v)
    return np.asarray(pose.center) + uu.reshape(-1, 1) * a + vv.reshape(-1, 1) * b


def project(points: np.ndarray, camera: CameraParams, width: int, height: int, eye=(0.0, 0.0, 0.0),
            yaw: float = 0.0) -> np.ndarray:
    """Where world points land in the picture, OpenCV pixel coordinates (N, 2): the truth for tests."""
    forward, right, up = camera_basis(yaw, camera.pitch_deg)
    rel = np.asarray(points, dtype=float) - np.asarray(eye, dtype=float)
    depth = rel @ forward
    fx, fy, cx, cy = intrinsics(camera, width, height)
    return np.stack([cx + fx * (rel @ right) / depth, cy - fy * (rel @ up) / depth], axis=1)


def render_board(camera: CameraParams, pose: BoardPose, pattern: tuple[int, int] = (9, 6), square: float = 0.025,
                 width: int | None = None, height: int | None = None, eye=(0.0, 0.0, 0.0), yaw: float = 0.0,
                 margin: float = 1.0, supersample: int = 4, background: int = 110,
                 texture: np.ndarray | None = None) -> np.ndarray:
    """A grey uint8 (height, width) picture of a checkerboard of `pattern` (columns x rows) inner corners.

    The camera is at `eye`, turned `yaw` (rad) about world z and pitched by
    `camera.pitch_deg`; `width` x `height` default to the camera's. The board
    has (cols + 1) x (rows + 1) squares of `square` m, the corner square dark,
    inside a white margin of `margin` squares; everything else is `background`.
    `texture`, a grey picture of the squares' area (e.g. `charuco_texture`),
    replaces the plain squares.
    """
    width = camera.width if width is None else int(width)
    height = camera.height if height is None else int(height)
    n = max(1, int(supersample))
    cols, rows = pattern
    picture = np.full((height, width), float(background))
    box = _paper_box(camera, pose, pattern, square, margin, width, height, eye, yaw)
    if box is None:
        return picture.astype(np.uint8)
    x0, x1, y0, y1 = box
    kx, ky = ray_coefficients(camera, width, height, n, box)
    forward, right, up = camera_basis(yaw, camera.pitch_deg)
    a, b, normal = pose.axes()
    rel = np.asarray(pose.center, dtype=float) - np.asarray(eye, dtype=float)
    # ray d = forward + kx right + ky up meets the plane at t = (rel . n) / (d . n);
    # there, in board coordinates, (hit - centre) . a = t (d . a) - rel . a (and . b)
    dn = forward @ normal + kx * (right @ normal) + ky * (up @ normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (rel @ normal) / dn
        su = (t * (forward @ a + kx * (right @ a) + ky * (up @ a)) - rel @ a) / square + (cols + 1) / 2
        sv = (t * (forward @ b + kx * (right @ b) + ky * (up @ b)) - rel @ b) / square + (rows + 1) / 2
    # su, sv count squares from the board's corner: the inner corners sit at whole numbers 1..cols, 1..rows
    hit = (t > 0) & np.isfinite(t)
    on_paper = hit & (su >= -margin) & (su <= cols + 1 + margin) & (sv >= -margin) & (sv <= rows + 1 + margin)
    on_squares = on_paper & (su >= 0) & (su < cols + 1) & (sv >= 0) & (sv < rows + 1)
    fine = np.where(on_paper, 255.0, float(background))
    with np.errstate(invalid="ignore"):
        iu, iv = np.floor(su), np.floor(sv)
    if texture is None:
        with np.errstate(invalid="ignore"):
            dark = on_squares & ((iu.astype(np.int64) + iv.astype(np.int64)) % 2 == 0)
        fine[dark] = 0.0
    else:  # nearest texel: the texture is finer than the samples
        th, tw = texture.shape[:2]
        su_, sv_ = np.broadcast_arrays(su, sv)
        tx = np.clip(su_[on_squares] * (tw / (cols + 1)), 0, tw - 1).astype(np.int64)
        ty = np.clip(sv_[on_squares] * (th / (rows + 1)), 0, th - 1).astype(np.int64)
        fine[on_squares] = texture[ty, tx]
    # box filter n x n -> 1: the area average of each pixel's samples
    picture[y0:y1, x0:x1] = fine.reshape(y1 - y0, n, x1 - x0, n).mean(axis=(1, 3))
    return np.clip(np.rint(picture), 0, 255).astype(np.uint8)


def _paper_box(camera, pose, pattern, square, margin, width, height, eye, yaw):
    """The pixel box (x0, x1, y0, y1) that holds the board's paper, or None when none of it is in view.

    The paper is a flat quadrilateral: wholly in front of the camera, its
    picture lies inside that of its four corners. A paper that crosses the
    camera's plane is rendered over the whole picture.
    """
    cols, rows = pattern
    a, b, _ = pose.axes()
    hu, hv = ((cols + 1) / 2 + margin) * square, ((rows + 1) / 2 + margin) * square
    paper = np.array([np.asarray(pose.center) + su * hu * a + sv * hv * b for su in (-1, 1) for sv in (-1, 1)])
    forward, _, _ = camera_basis(yaw, camera.pitch_deg)
    if np.any((paper - np.asarray(eye, dtype=float)) @ forward <= 1e-6):
        return 0, width, 0, height
    px = project(paper, camera, width, height, eye, yaw)
    x0, y0 = np.floor(px.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 2
    x0, x1 = max(0, x0), min(width, x1)
    y0, y1 = max(0, y0), min(height, y1)
    if x0 >= x1 or y0 >= y1:
        return None
    return int(x0), int(x1), int(y0), int(y1)


def charuco_texture(pattern: tuple[int, int] = (9, 6), square: float = 0.025, marker: float | None = None,
                    dictionary: str = "DICT_4X4_50", pixels_per_square: int = 120) -> np.ndarray:
    """The squares of the ChArUco board `tello-npe camera calibrate --board charuco` looks for, as a texture."""
    from tello_npe.camera_calibration import Board, charuco_board

    cols, rows = pattern
    board = charuco_board(Board(pattern, square, "charuco", marker, dictionary))
    size = ((cols + 1) * pixels_per_square, (rows + 1) * pixels_per_square)
    return board.generateImage(size, marginSize=0, borderBits=1)


def calibration_poses(camera: CameraParams, count: int, seed: int = 0, pattern: tuple[int, int] = (9, 6),
                      square: float = 0.025, width: int | None = None, height: int | None = None,
                      fill: float = 0.45, max_angle_deg: float = 40.0, margin: float = 1.0) -> list[BoardPose]:
    """`count` varied board poses, all wholly in the picture: what a person taking calibration views does.

    The board's centre is put on the ray of a random pixel, at the distance
    where it spans about `fill` of the picture's width, and turned up to
    `max_angle_deg` about each axis; a pose whose paper leaves the picture is
    drawn again. The camera is at the origin with yaw 0 and its own pitch.
    """
    width = camera.width if width is None else int(width)
    height = camera.height if height is None else int(height)
    rng = np.random.default_rng(seed)
    fx, _, _, _ = intrinsics(camera, width, height)
    cols, rows = pattern
    paper_width = (cols + 1 + 2 * margin) * square
    forward, right, up = camera_basis(0.0, camera.pitch_deg)
    kx, ky = ray_coefficients(camera, width, height)
    poses: list[BoardPose] = []
    for _ in range(200 * count):
        if len(poses) == count:
            break
        px, py = rng.uniform(0.2, 0.8) * width, rng.uniform(0.25, 0.75) * height
        ray = forward + kx[0, int(px)] * right + ky[int(py), 0] * up
        distance = fx * paper_width / (fill * width) * rng.uniform(0.85, 1.2)
        center = ray / np.linalg.norm(ray) * distance
        angles = rng.uniform(-max_angle_deg, max_angle_deg, 3) * (1.0, 1.0, 0.5)  # yaw, tilt, a gentler roll
        pose = BoardPose(tuple(center), *angles)
        a, b, _ = pose.axes()
        hu, hv = ((cols + 1) / 2 + margin) * square, ((rows + 1) / 2 + margin) * square
        paper = np.array([center + su * hu * a + sv * hv * b for su in (-1, 1) for sv in (-1, 1)])
        if np.any(paper @ forward <= 0.05):
            continue
        corners = project(paper, camera, width, height)
        if np.all((corners >= 4) & (corners <= (width - 5, height - 5))):
            poses.append(pose)
    if len(poses) < count:
        raise ValueError(f"found only {len(poses)} of {count} poses that keep the board in view")
    return poses
