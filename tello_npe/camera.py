"""The drone's forward camera: one definition for the twin, training, evaluation and the flight.

A camera is its optics (field of view, aspect, distortion), where it looks
(pitch of the optical axis, + up) and its resolution. It is written to and
read from `camera.toml` (`tello-npe camera calibrate` measures one); the twin
renders with it, the model card records the range a policy was trained on,
and `fly` checks the drone's camera against that range before takeoff.

Pure: no PyBullet, no torch; flight code imports it (numpy only).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from tello_npe.tomlfile import read_toml


class CameraError(ValueError):
    """A camera file that cannot be used; the message names file, key and problem."""


@dataclass(frozen=True)
class CameraParams:
    """A forward camera.

    Default: DJI's photo figure for the Tello, 82.6 deg diagonal on a 4:3
    sensor (70.2 x 55.6 deg), looking straight ahead. Reports of the video
    stream put it nearer 55 x 43 deg and about 11 deg below the horizon; a
    `camera.toml` measured on your drone replaces both guesses.
    """

    diagonal_fov_deg: float = 82.6
    """diagonal field of view, degrees"""
    aspect: float = 4.0 / 3.0
    """width / height of the picture"""
    pitch_deg: float = 0.0
    """optical axis above the horizon, degrees (negative: looking down)"""
    width: int = 960
    """pixels of the drone's video frames"""
    height: int = 720
    """pixels of the drone's video frames"""
    k1: float = 0.0
    """radial distortion (OpenCV's k1), for the record: the twin renders a pinhole"""
    k2: float = 0.0
    """radial distortion (OpenCV's k2), for the record"""
    forward_offset: float = 0.13
    """m: lens ahead of the body centre (outside the twin's 0.1 m body sphere)"""
    near: float = 0.05
    """m: the renderer's near plane"""
    far: float = 40.0
    """m: the renderer's far plane"""

    @property
    def vertical_fov_deg(self) -> float:
        half_diag = math.tan(math.radians(self.diagonal_fov_deg) / 2)
        return math.degrees(2 * math.atan(half_diag / math.hypot(self.aspect, 1.0)))

    @property
    def horizontal_fov_deg(self) -> float:
        half_diag = math.tan(math.radians(self.diagonal_fov_deg) / 2)
        return math.degrees(2 * math.atan(half_diag * self.aspect / math.hypot(self.aspect, 1.0)))

    def sees_bearing(self, bearing_deg: float) -> bool:
        """Whether a bearing from the nose (deg) lies inside the horizontal field of view."""
        return abs(bearing_deg) <= self.horizontal_fov_deg / 2.0

    def with_fov(self, diagonal_fov_deg: float | None = None, pitch_deg: float | None = None) -> "CameraParams":
        change = {}
        if diagonal_fov_deg is not None:
            change["diagonal_fov_deg"] = float(diagonal_fov_deg)
        if pitch_deg is not None:
            change["pitch_deg"] = float(pitch_deg)
        return replace(self, **change)


def diagonal_fov_from_focal(fx: float, fy: float, width: int, height: int) -> float:
    """The diagonal field of view (deg) of a pinhole with focal lengths fx, fy (pixels) and that picture size."""
    half_w, half_h = width / (2 * fx), height / (2 * fy)
    return math.degrees(2 * math.atan(math.hypot(half_w, half_h)))


_RANGES = {  # key -> (low, high) accepted in a camera.toml: a physical camera, not a typo
    "diagonal_fov_deg": (20.0, 170.0),
    "aspect": (0.2, 5.0),
    "pitch_deg": (-60.0, 60.0),
    "width": (16, 10_000),
    "height": (16, 10_000),
    "k1": (-5.0, 5.0),
    "k2": (-5.0, 5.0),
    "forward_offset": (0.0, 1.0),
    "near": (0.001, 1.0),
    "far": (1.0, 1000.0),
}


def parse_camera(data: dict, source: str = "<memory>") -> CameraParams:
    """A CameraParams from a camera.toml's tables (`[camera]`, other tables such as `[calibration]` are kept as
    information); CameraError names the file, the key and the problem."""
    if "camera" not in data or not isinstance(data["camera"], dict):
        raise CameraError(f"{source}: key 'camera': missing table")
    table = data["camera"]
    known = {f.name: f for f in fields(CameraParams)}
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise CameraError(f"{source}: key 'camera.{unknown[0]}': unknown key (known: {', '.join(known)})")
    values = {}
    for name, value in table.items():
        want_int = known[name].type in (int, "int")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (want_int and not isinstance(value, int)):
            raise CameraError(f"{source}: key 'camera.{name}': expected {'an integer' if want_int else 'a number'}, "
                              f"got {value!r}")
        lo, hi = _RANGES[name]
        if not (math.isfinite(value) and lo <= value <= hi):
            raise CameraError(f"{source}: key 'camera.{name}': {value!r} is outside {lo}..{hi}")
        values[name] = value if want_int else float(value)
    cam = CameraParams(**values)
    if cam.near >= cam.far:
        raise CameraError(f"{source}: key 'camera.far': must exceed camera.near")
    return cam


def load_camera(path: str | Path) -> CameraParams:
    """Read a camera.toml."""
    return parse_camera(read_toml(path, CameraError), str(path))


def camera_toml(cam: CameraParams, extra: dict[str, dict] | None = None, comment: str = "") -> str:
    """The camera.toml text for `cam`; `extra` tables (e.g. calibration results) are written after it."""
    lines = [f"# {line}" for line in comment.splitlines()] + ["[camera]"]
    for name, value in asdict(cam).items():
        lines.append(f"{name} = {value!r}" if isinstance(value, int) else f"{name} = {float(value)!r}")
    for table, items in (extra or {}).items():
        lines += ["", f"[{table}]"]
        for k, v in items.items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if isinstance(v, int) else f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _basis(pitch_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward, right and up of a camera pitched by `pitch_deg` (+ up), in the body frame (x fwd, y left, z up):
    the twin's `_camera_frame` at yaw 0."""
    p = math.radians(pitch_deg)
    return (np.array([math.cos(p), 0.0, math.sin(p)]), np.array([0.0, -1.0, 0.0]),
            np.array([-math.sin(p), 0.0, math.cos(p)]))


def view_map(src: CameraParams, dst: CameraParams, out_w: int, out_h: int, src_w: int, src_h: int):
    """Where each pixel of a `dst` picture (out_w x out_h) looks in a `src` picture (src_w x src_h).

    Both are pinholes on the same lens centre (only field of view, aspect and pitch differ), with the twin's
    pixel model: the optics fill the picture whatever its pixel shape. Returns float32 (map_x, map_y) for
    cv2.remap; a ray that leaves the src picture (or points behind it) maps outside it.
    """
    def grid(cam: CameraParams, w: int, h: int):
        tan_v = math.tan(math.radians(cam.vertical_fov_deg) / 2)
        kx = (2 * (np.arange(w) + 0.5) / w - 1) * tan_v * cam.aspect
        ky = (1 - 2 * (np.arange(h) + 0.5) / h) * tan_v
        return np.meshgrid(kx, ky), tan_v

    (kx, ky), _ = grid(dst, out_w, out_h)
    f0, r0, u0 = _basis(dst.pitch_deg)
    rays = f0[:, None, None] + kx[None] * r0[:, None, None] + ky[None] * u0[:, None, None]  # (3, H, W)
    f1, r1, u1 = _basis(src.pitch_deg)
    depth = np.tensordot(f1, rays, axes=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        kx1 = np.tensordot(r1, rays, axes=1) / depth
        ky1 = np.tensordot(u1, rays, axes=1) / depth
    tan_v1 = math.tan(math.radians(src.vertical_fov_deg) / 2)
    map_x = ((kx1 / (tan_v1 * src.aspect)) + 1) * src_w / 2 - 0.5
    map_y = (1 - ky1 / tan_v1) * src_h / 2 - 0.5
    behind = ~(depth > 1e-6)
    map_x[behind] = -1e6
    map_y[behind] = -1e6
    return map_x.astype(np.float32), map_y.astype(np.float32)


def same_view(a: CameraParams, b: CameraParams, tolerance_deg: float = 1e-6) -> bool:
    """Do the two cameras see the same picture (field of view, aspect and pitch)?"""
    return (abs(a.diagonal_fov_deg - b.diagonal_fov_deg) <= tolerance_deg and abs(a.pitch_deg - b.pitch_deg)
            <= tolerance_deg and abs(a.aspect - b.aspect) <= 1e-9)
