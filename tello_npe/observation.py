"""What the policy sees: a stack of recent camera frames and the goal vector.

The training environment and the flight both build observations here, so a
real Tello frame goes through exactly the steps a twin frame went through.

Image: RGB uint8, resized to size x size (the Tello's 4:3 frame is squashed,
as the twin's camera renders 4:3 optics into a square image), stacked
channels-first oldest to newest: (depth * 3, size, size). Scaling to [0, 1]
happens inside the network, so memory and the flight keep uint8.
"""

from __future__ import annotations

import collections
import math

import cv2
import numpy as np

DEFAULT_DISTANCE_SCALE = 10.0  # m: goal distance is fed to the network as distance / scale


def preprocess_frame(rgb: np.ndarray, size: int, view: "CanonicalView | None" = None) -> np.ndarray:
    """One RGB frame (H, W, 3) uint8 to (3, size, size) uint8: area-resized, or re-projected by `view` into the
    camera the policy was trained to see."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 frame (H, W, 3), got {rgb.dtype} {rgb.shape}")
    if view is not None:
        rgb = view(rgb)
    elif rgb.shape[0] != size or rgb.shape[1] != size:
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(rgb.transpose(2, 0, 1))


class CanonicalView:
    """Frames of a measured camera, re-projected into the canonical camera the policy sees.

    A drone's lens and tilt (camera.toml) differ from the twin's; a pinhole that only turns and zooms about its
    centre maps onto another exactly, so the policy sees every obstacle where it would through the canonical
    camera (the card's `preprocessing.canonical_camera`), and what the real lens does not cover is left black.
    Training draws cameras, renders with them and re-projects here, with the camera believed a little off, as
    a calibration is; the flight re-projects the real frames with its camera.toml. The frame is first shrunk
    by area to 4x the output, so that the re-projection does not alias.
    """

    OVERSAMPLE = 4

    def __init__(self, camera, canonical, size: int):
        self.camera, self.canonical, self.size = camera, canonical, size
        self._maps: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, tuple[int, int] | None]] = {}

    def _map_for(self, h: int, w: int):
        key = (h, w)
        if key not in self._maps:
            from tello_npe.camera import view_map

            # shrink the source to about OVERSAMPLE output pixels per output pixel of its own field
            shrink = min(1.0, self.OVERSAMPLE * self.size / max(h, w))
            sw, sh = max(1, round(w * shrink)), max(1, round(h * shrink))
            mx, my = view_map(self.camera, self.canonical, self.size * self.OVERSAMPLE, self.size * self.OVERSAMPLE,
                              sw, sh)
            self._maps[key] = (mx, my, None if (sw, sh) == (w, h) else (sw, sh))
        return self._maps[key]

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        mx, my, shrink_to = self._map_for(*rgb.shape[:2])
        if shrink_to is not None:
            rgb = cv2.resize(rgb, shrink_to, interpolation=cv2.INTER_AREA)
        big = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        return cv2.resize(big, (self.size, self.size), interpolation=cv2.INTER_AREA)


class StepStack:
    """`depth` arrays, `spacing` steps apart, ending with the newest, concatenated along axis 0 oldest first.

    spacing 1 stacks the `depth` newest arrays; spacing 3 stacks t, t-3, t-6, ...: the same input size
    remembers three times as far back. The first array of an episode fills every slot.
    """

    def __init__(self, depth: int, spacing: int = 1):
        if depth < 1 or spacing < 1:
            raise ValueError(f"{type(self).__name__}: depth {depth} and spacing {spacing} must be >= 1")
        self.depth, self.spacing = depth, spacing
        self._items: collections.deque[np.ndarray] = collections.deque(maxlen=(depth - 1) * spacing + 1)

    def _prepare(self, item) -> np.ndarray:
        return np.asarray(item)

    def reset(self, item) -> np.ndarray:
        """Start a new episode: the first array fills every slot."""
        item = self._prepare(item)
        self._items.clear()
        self._items.extend([item] * self._items.maxlen)
        return self.stacked()

    def push(self, item) -> np.ndarray:
        if not self._items:
            return self.reset(item)
        self._items.append(self._prepare(item))
        return self.stacked()

    def stacked(self) -> np.ndarray:
        items = list(self._items)
        return np.concatenate(items[::-1][::self.spacing][::-1], axis=0)  # every spacing-th, oldest first


class FrameStack(StepStack):
    """Camera frames in a StepStack (training: one frame per env step): (depth * 3, size, size) uint8.

    Spacing 3 remembers what the drone saw beside it before it left the camera's view.
    """

    def __init__(self, depth: int, size: int, spacing: int = 1):
        super().__init__(depth, spacing)
        self.size = size

    def _prepare(self, rgb) -> np.ndarray:
        return preprocess_frame(rgb, self.size)


class TimedStack:
    """A stack for a loop faster than the policy's training step.

    The flight decides at the video rate (30 Hz) but the policy was trained on
    observations one step (e.g. 0.3 s) apart. This keeps a short history and
    stacks the newest entry at or before t, t - dt, t - 2 dt, ... so that the
    spacing matches training.
    """

    def __init__(self, depth: int, interval: float, max_fps: float = 60.0):
        self.depth, self.interval = depth, interval
        self._history: collections.deque[tuple[float, np.ndarray]] = collections.deque(
            maxlen=int(math.ceil(depth * interval * max_fps)) + 2)

    def _prepare(self, item) -> np.ndarray:
        return np.asarray(item)

    def push(self, t: float, item) -> None:
        self._history.append((t, self._prepare(item)))

    def __len__(self) -> int:
        return len(self._history)

    @property
    def capacity(self) -> int:
        """How many entries it keeps: enough for `depth` entries `interval` apart at up to `max_fps`."""
        return self._history.maxlen

    @property
    def newest_time(self) -> float:
        return self._history[-1][0]

    def restart(self) -> None:
        """Start an episode: keep only the newest entry, which then fills every older slot of the stacks until
        newer entries are `interval` apart, as the first frame of a training episode fills its stack
        (FrameStack.reset). `fly` restarts when the policy first decides in the air, so the frames of the
        ground and the climb, which training never shows, are not stacked."""
        while len(self._history) > 1:
            self._history.popleft()

    def stacked(self, t: float | None = None) -> np.ndarray:
        if not self._history:
            raise ValueError("no entry yet")
        t = self._history[-1][0] if t is None else t
        items = []
        for k in range(self.depth - 1, -1, -1):  # oldest first
            target = t - k * self.interval
            chosen = self._history[0][1]
            for stamp, item in reversed(self._history):
                if stamp <= target + 1e-9:
                    chosen = item
                    break
            items.append(chosen)
        return np.concatenate(items, axis=0)


class TimedFrameStack(TimedStack):
    """Camera frames in a TimedStack, preprocessed as they arrive."""

    def __init__(self, depth: int, size: int, interval: float, max_fps: float = 60.0):
        super().__init__(depth, interval, max_fps)
        self.size = size

    def _prepare(self, rgb) -> np.ndarray:
        return preprocess_frame(rgb, self.size)

    def stacked(self, t: float | None = None) -> np.ndarray:
        if not self._history:
            raise ValueError("no frame yet")
        return super().stacked(t)


def goal_features(distance: float, bearing: float, distance_scale: float = DEFAULT_DISTANCE_SCALE) -> np.ndarray:
    """The goal vector as the network takes it: [distance / scale, bearing / pi]."""
    return np.array([distance / distance_scale, bearing / math.pi], dtype=np.float32)
