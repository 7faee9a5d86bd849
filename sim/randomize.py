"""The world an episode is flown in, drawn at random: camera, picture, colours, light, drone.

A policy trained on one camera in three rooms meets, tomorrow, a real Tello
whose lens and tilt were guessed, a room lit differently and furniture of
colours it never saw. `Randomization` holds the ranges each of those is
drawn from; `Randomization.draw` gives one episode's `Conditions`; the
environment applies them (sim/envs.py): the camera to the twin's renderer,
the colours and light to its scene, `apply_picture` to every frame, the
latency, rc scale and lag to the drone, the altitude to the hold.

`TRAINING` is what the shipped policy trains with, recorded in its card;
`NOMINAL` is the twin as it was (one camera, the arena's colours jittered per layout). The
robustness suite (tello_npe/learn/suite.py) fixes one field at a time at the
edges of its realistic range, and draws everything at once from `STRESS`,
which reaches beyond the training ranges where the real world may.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import asdict, dataclass, field, fields, replace

import cv2
import numpy as np

Span = tuple[float, float]


def _draw(rng: np.random.Generator, span: Span) -> float:
    lo, hi = span
    return float(lo) if hi <= lo else float(rng.uniform(lo, hi))


@dataclass(frozen=True)
class Conditions:
    """One episode's world (concrete values; what a log or a suite cell records)."""

    diagonal_fov_deg: float = 82.6
    pitch_deg: float = 0.0
    brightness: float = 1.0  # gain on the picture
    contrast: float = 1.0  # about the picture's mean
    color_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)  # white balance, per RGB channel
    gamma: float = 1.0
    blur_px: float = 0.0  # Gaussian sigma at the network's resolution
    noise_std: float = 0.0  # per pixel and frame, in 0..255 units
    jpeg_quality: int = 0  # 0: no compression; else the JPEG quality of every frame
    palette: str = "jitter"  # arena | jitter | muted | vivid (see Randomization.palette)
    palette_seed: int = 0
    light_elevation_deg: float = 60.0  # the scene's light, above the horizon
    light_azimuth_deg: float = 37.0
    latency_s: float = 0.0  # the frame a decision sees was taken this long before it
    rc_scale: float = 1.0  # the drone's speed per command, relative to the nominal
    tau_horizontal: float = 0.25  # s: the drone's response lag
    altitude: float = 1.0  # m: the height the hold keeps
    calibration_error: tuple[float, float] = (0.0, 0.0)  # deg: believed minus true field of view and pitch

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Randomization:
    """Ranges (low, high) the episode's Conditions are drawn from; low == high fixes a value."""

    diagonal_fov_deg: Span = (82.6, 82.6)
    """camera diagonal field of view, degrees"""
    pitch_deg: Span = (0.0, 0.0)
    """camera optical axis above the horizon, degrees (negative: down)"""
    brightness: Span = (1.0, 1.0)
    """gain on the whole picture"""
    contrast: Span = (1.0, 1.0)
    """contrast about the picture's mean"""
    color_gain: float = 0.0
    """each channel's gain drawn from 1 ± this (white balance)"""
    gamma: Span = (1.0, 1.0)
    """picture gamma"""
    blur_px: Span = (0.0, 0.0)
    """Gaussian blur sigma, pixels at the network's resolution"""
    noise_std: Span = (0.0, 0.0)
    """per-pixel noise, 0..255 units, drawn per episode, applied per frame"""
    jpeg_quality: Span = (0.0, 0.0)
    """JPEG quality of every frame (0: none)"""
    jpeg_probability: float = 0.0
    """probability that an episode's frames are compressed at all"""
    palette: tuple[str, ...] = ("jitter",)
    """colour schemes to draw from: arena (the file's colours exactly, as the flight rig's twin renders them),
    jitter (them, jittered per layout by the twin: x0.75-1.25 and +-0.15 a channel), muted (random colours of
    saturation up to 0.55), vivid (saturation 0.75-1: never trained on)"""
    light: bool = False
    """draw the light's direction (elevation 25-85, any azimuth) instead of the fixed one"""
    latency_s: Span = (0.0, 0.0)
    """video latency, seconds (at most one step)"""
    rc_scale: Span = (1.0, 1.0)
    """drone speed per command relative to nominal"""
    tau_horizontal: Span = (0.25, 0.25)
    """drone response lag, seconds"""
    altitude: Span = (1.0, 1.0)
    """flight altitude the hold keeps, m"""
    calibration_error_deg: float = 0.0
    """the camera the frames are re-projected with (its camera.toml) is off by up to this in field of view and
    in pitch, as a calibration is (tello_npe.observation.CanonicalView)"""
    nominal_probability: float = 0.0
    """probability that an episode is flown in the nominal world instead (the nominal camera below, the arena's
    colours): the skill in the home arenas is kept while the rest is learnt"""
    nominal_camera: tuple[float, float] = (82.6, 0.0)
    """the nominal world's camera: diagonal field of view and pitch, degrees (the twin's, or a lab's own:
    `around_camera`)"""
    narrow_fov_deg: Span = (0.0, 0.0)
    """a second range of the diagonal field of view, inside `diagonal_fov_deg`, drawn instead of it with
    `narrow_fov_probability`: more of the episodes at the narrow lenses where the policy sees least"""
    narrow_fov_probability: float = 0.0

    def draw(self, rng: np.random.Generator) -> Conditions:
        if self.nominal_probability and rng.random() < self.nominal_probability:
            fov, pitch = self.nominal_camera
            return Conditions(palette="jitter", diagonal_fov_deg=float(fov), pitch_deg=float(pitch))
        gains = tuple(float(g) for g in 1.0 + rng.uniform(-self.color_gain, self.color_gain, 3)) \
            if self.color_gain else (1.0, 1.0, 1.0)
        jpeg = int(round(_draw(rng, self.jpeg_quality))) if rng.random() < self.jpeg_probability else 0
        fov = _draw(rng, self.diagonal_fov_deg)
        if self.narrow_fov_probability:  # no draw without it: the worlds of every other preset stay as they were
            narrow = _draw(rng, self.narrow_fov_deg)
            fov = narrow if rng.random() < self.narrow_fov_probability else fov
        return Conditions(
            diagonal_fov_deg=fov, pitch_deg=_draw(rng, self.pitch_deg),
            brightness=_draw(rng, self.brightness), contrast=_draw(rng, self.contrast), color_gain=gains,
            gamma=_draw(rng, self.gamma), blur_px=_draw(rng, self.blur_px), noise_std=_draw(rng, self.noise_std),
            jpeg_quality=jpeg, palette=str(self.palette[int(rng.integers(len(self.palette)))]),
            palette_seed=int(rng.integers(2**31)),
            light_elevation_deg=_draw(rng, (25.0, 85.0)) if self.light else 60.0,
            light_azimuth_deg=_draw(rng, (-180.0, 180.0)) if self.light else 37.0,
            latency_s=_draw(rng, self.latency_s), rc_scale=_draw(rng, self.rc_scale),
            tau_horizontal=_draw(rng, self.tau_horizontal), altitude=_draw(rng, self.altitude),
            calibration_error=tuple(float(v) for v in rng.uniform(-1, 1, 2) * self.calibration_error_deg)
            if self.calibration_error_deg else (0.0, 0.0))

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "Randomization":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"randomization: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})

    def around_camera(self, diagonal_fov_deg: float, pitch_deg: float, margin_deg: float) -> "Randomization":
        """These ranges with the camera drawn within `margin_deg` of one camera (a lab's measured camera.toml) in
        field of view and in pitch, and the nominal episodes flown with that camera: a fine-tune for one drone."""
        m = float(margin_deg)
        return replace(self, diagonal_fov_deg=(diagonal_fov_deg - m, diagonal_fov_deg + m),
                       pitch_deg=(pitch_deg - m, pitch_deg + m), nominal_camera=(diagonal_fov_deg, pitch_deg))

    def fixed(self, **values) -> "Randomization":
        """These ranges with some fields fixed at one value (a suite cell)."""
        change = {}
        for k, v in values.items():
            if k == "palette":
                change[k] = (v,) if isinstance(v, str) else tuple(v)
            elif isinstance(getattr(self, k), tuple) and not isinstance(v, tuple):
                change[k] = (float(v), float(v))
            else:
                change[k] = v
        return replace(self, **change)


NOMINAL = Randomization()
"""The twin's one camera (82.6 deg diagonal, level) and the arena's colours jittered per layout (palette jitter);
`NOMINAL.fixed(palette="arena")` is the flight rig's world: the arena file's colours exactly."""

TRAINING = Randomization(
    diagonal_fov_deg=(58.0, 88.0), pitch_deg=(-16.0, 6.0),
    brightness=(0.55, 1.5), contrast=(0.6, 1.35), color_gain=0.2, gamma=(0.75, 1.35),
    blur_px=(0.0, 1.0), noise_std=(0.0, 8.0), jpeg_quality=(30.0, 90.0), jpeg_probability=0.3,
    palette=("jitter", "muted", "muted"), light=True, latency_s=(0.0, 0.25), rc_scale=(0.7, 1.35),
    tau_horizontal=(0.18, 0.4), altitude=(0.8, 1.3), calibration_error_deg=1.5, nominal_probability=0.25)
"""What the shipped policy trains with: the real Tello's guessed camera (55 x 43 deg, i.e. 69 deg diagonal, about
11 deg down, or DJI's 82.6 deg) with a few degrees to spare, the picture's exposure and white balance, the link's
compression and latency, the drone's response, colours of low and medium saturation; a quarter of the episodes in
the nominal world. (A first run drew the camera from 52-92 deg and -20 to +8 deg with latency to 0.3 s and rc scale
x0.6-1.4, all episodes randomised: after 12 minutes it flew 16-30% of its episodes; docs/lab-notes.)"""

STRESS = replace(
    TRAINING, diagonal_fov_deg=(60.0, 85.0), pitch_deg=(-15.0, 5.0), brightness=(0.45, 1.7),
    palette=("muted", "vivid"), jpeg_probability=0.5, latency_s=(0.0, 0.3), rc_scale=(0.5, 1.5),
    tau_horizontal=(0.15, 0.45), calibration_error_deg=1.5, nominal_probability=0.0)
"""Everything at once for the suite: the realistic ranges, some beyond training's (vivid colours, darker and
brighter light, rc scale x0.5 to x1.5)."""

TRAINING_NARROW = replace(TRAINING, narrow_fov_deg=(58.0, 72.0), narrow_fov_probability=0.5)
"""TRAINING with half of its randomised episodes' lenses drawn from 58-72 deg (the Tello's reported video
camera, about 66 deg diagonal, with margin): two of the four members of models/npe.onnx trained in it
(docs/lab-notes/narrow-camera-round.md, one-camera-round.md)."""

PRESETS = {"nominal": NOMINAL, "training": TRAINING, "stress": STRESS, "training-narrow": TRAINING_NARROW}


# ---------------------------------------------------------------- colours

def palette_colors(conditions: Conditions, floor, wall, obstacles: list) -> tuple:
    """(floor, wall, [obstacle colours]) for the conditions' palette; the arena's colours come in."""
    rng = np.random.default_rng(conditions.palette_seed)
    mode = conditions.palette
    if mode in ("arena", "jitter"):  # jitter: the twin's own (Twin(randomize_appearance=True)) on these
        return tuple(floor), tuple(wall), [tuple(c) for c in obstacles]
    if mode not in ("muted", "vivid"):
        raise ValueError(f"palette: unknown scheme {mode!r} (known: arena, jitter, muted, vivid)")
    sat = (0.0, 0.55) if mode == "muted" else (0.75, 1.0)

    def color(value=(0.15, 0.95)):
        h, s, v = rng.uniform(0, 1), rng.uniform(*sat), rng.uniform(*value)
        return tuple(float(x) for x in colorsys.hsv_to_rgb(h, s, v))

    # The floor darker than the walls more often than not, as in most rooms; obstacles anything.
    return color((0.15, 0.7)), color((0.3, 0.95)), [color() for _ in obstacles]


def light_direction(conditions: Conditions) -> np.ndarray:
    """Unit vector towards the scene's light."""
    el, az = math.radians(conditions.light_elevation_deg), math.radians(conditions.light_azimuth_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


# ---------------------------------------------------------------- the picture

def apply_picture(frame: np.ndarray, c: Conditions, rng: np.random.Generator) -> np.ndarray:
    """The camera's picture under these conditions: exposure, white balance, gamma, contrast, blur, noise, JPEG.

    `frame` is uint8 (H, W, 3) as rendered; returns uint8 of the same shape. A nominal Conditions returns the
    frame unchanged (same object).
    """
    nominal = (c.brightness == 1.0 and c.contrast == 1.0 and c.color_gain == (1.0, 1.0, 1.0) and c.gamma == 1.0
               and c.blur_px <= 0.0 and c.noise_std <= 0.0 and not c.jpeg_quality)
    if nominal:
        return frame
    x = frame.astype(np.float32) * (1.0 / 255.0)
    if c.gamma != 1.0:
        np.power(x, c.gamma, out=x)
    if c.contrast != 1.0:
        mean = float(x.mean())
        x = (x - mean) * c.contrast + mean
    x *= np.asarray(c.color_gain, np.float32) * c.brightness
    x *= 255.0
    if c.blur_px > 0.05:
        x = cv2.GaussianBlur(x, (0, 0), c.blur_px)
    if c.noise_std > 0:
        x += rng.normal(0.0, c.noise_std, x.shape).astype(np.float32)
    out = np.clip(x, 0, 255).astype(np.uint8)
    if c.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(c.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
        if out.ndim == 2:
            out = np.repeat(out[:, :, None], 3, axis=2)
    return out
