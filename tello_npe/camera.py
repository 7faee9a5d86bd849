"""The drone's forward camera: one definition for the twin, training, evaluation and the flight.

A camera is its optics (field of view, aspect, distortion), where it looks
(pitch of the optical axis, + up) and its resolution. It is written to and
read from `camera.toml` (`tello-npe camera calibrate` measures one); the twin
renders with it, the model card records the range a policy was trained on,
and `fly` checks the drone's camera against that range before takeoff.

Pure: no PyBullet, no torch; flight code imports it.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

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
