"""Checks a pose must pass before the flight may use it: pure functions and one state machine.

Each received pose of a body is compared with the last one accepted for that
body, using this host's monotonic receipt clock (which no sender controls):

* values: finite, inside ``max_abs_coordinate_m`` of the origin, and a unit
  quaternion (norm within ``quaternion_norm_tolerance`` of 1);
* frame number: a single bridge publishes each body's frames in increasing
  order (the client drops late NatNet frames), so a frame number that does not
  advance, or a second, different pose for the same frame, means two streams
  are interleaved; a frame number further ahead than the clock allows
  (``max_frame_rate`` x elapsed + ``frame_slack``) is a forgery and is **not**
  taken as the new reference, so it cannot lock out the genuine frames that
  follow it;
* speed: a tracked position may be at most ``max_speed`` x (elapsed +
  ``time_slack_s``) + ``jump_slack_m`` from the last tracked one accepted
  (an untracked pose's position means nothing: Motive repeats the last one,
  or zeros before the body was ever seen);
* static bodies (the goal, e.g. ``box``): once a tracked position has been
  accepted, every tracked pose must stay within ``static_tolerance_m`` of it;
* one source per body: the stream id in the sample's attachment (see
  :mod:`mocap.wire`) must be the one the body's stream started with.

A violation is a *forgery*: it is counted, described in an event string, and
the body counts as lost (:meth:`PoseChecker.suspect`) until ``lost_hold_s``
after the last violation, so that the flight's pose-loss rule applies. A
stream that was silent for ``restart_after_s`` may start again anywhere (Motive
restarted, tracking came back elsewhere), except that a static body keeps its
position.

What the checks cannot catch: a forger that is the *only* source of a body
(nothing to compare with) and moves it plausibly. See SECURITY.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass(frozen=True)
class PoseLimits:
    # A Tello's top speed is 8 m/s (DJI's specification); nothing else in the arena moves faster.
    max_speed: float = 8.0              # m/s
    time_slack_s: float = 0.05          # s added to the elapsed time (receipt jitter, bursts after a pause)
    jump_slack_m: float = 0.05          # m added to the allowed displacement (noise)
    # Motive streams 100-360 Hz with the lab's cameras; 1000 Hz is above any camera's full-frame rate.
    max_frame_rate: float = 1000.0      # Hz
    frame_slack: int = 24               # frames a burst may be ahead of the clock (0.1 s at 240 Hz)
    static_tolerance_m: float = 0.10    # m a static body may wander from where it was first tracked
    max_abs_coordinate_m: float = 100.0  # m: no lab is larger
    quaternion_norm_tolerance: float = 0.05
    restart_after_s: float = 0.5        # s of silence after which a stream may restart anywhere
    lost_hold_s: float = 1.0            # s a body counts as lost after its last forgery


LIMITS = PoseLimits()

FRAME_MODULUS = 1 << 32


def frame_delta(new: int, old: int) -> int:
    """``new - old`` for u32 frame numbers that may wrap, in [-2**31, 2**31)."""
    return (new - old + (1 << 31)) % FRAME_MODULUS - (1 << 31)


def check_values(position, orientation, limits: PoseLimits = LIMITS) -> str | None:
    """None, or what is wrong with the numbers themselves. (Every pose message comes through here, on the
    subscriber's thread and under the pose source's lock: written out, without generators.)"""
    if len(position) != 3 or len(orientation) != 4:
        return f"non-finite or malformed pose {list(position)} {list(orientation)}"
    x, y, z = position
    qx, qy, qz, qw = orientation
    isfinite = math.isfinite
    if not (isfinite(x) and isfinite(y) and isfinite(z) and isfinite(qx) and isfinite(qy) and isfinite(qz)
            and isfinite(qw)):
        return f"non-finite or malformed pose {list(position)} {list(orientation)}"
    far = max(abs(x), abs(y), abs(z))
    if far > limits.max_abs_coordinate_m:
        return f"position {far:.1f} m from the origin (limit {limits.max_abs_coordinate_m:g} m)"
    norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if abs(norm - 1.0) > limits.quaternion_norm_tolerance:
        return f"orientation is not a unit quaternion (norm {norm:.3f})"
    return None


def check_frame_advance(new: int, old: int, elapsed_s: float, limits: PoseLimits = LIMITS) -> str | None:
    """None if frame ``new`` may follow ``old`` after ``elapsed_s`` seconds, else why not."""
    d = frame_delta(new, old)
    if d <= 0:
        return f"frame {new} does not advance on frame {old} (two interleaved streams?)"
    allowed = limits.max_frame_rate * max(elapsed_s, 0.0) + limits.frame_slack
    if d > allowed:
        return (f"frame {new} is {d} frames ahead of frame {old} after {elapsed_s * 1e3:.0f} ms "
                f"(the clock allows {allowed:.0f})")
    return None


def check_jump(old_position, new_position, elapsed_s: float, limits: PoseLimits = LIMITS) -> str | None:
    """None if a body can move from ``old_position`` to ``new_position`` in ``elapsed_s``."""
    dist = math.dist(old_position, new_position)
    allowed = limits.max_speed * (max(elapsed_s, 0.0) + limits.time_slack_s) + limits.jump_slack_m
    if dist > allowed:
        return (f"jumped {dist:.2f} m in {elapsed_s * 1e3:.0f} ms (at most {allowed:.2f} m at "
                f"{limits.max_speed:g} m/s)")
    return None


def check_static(anchor, position, limits: PoseLimits = LIMITS) -> str | None:
    """None if a static body at ``position`` is still where it was first seen (``anchor``)."""
    dist = math.dist(anchor, position)
    if dist > limits.static_tolerance_m:
        return (f"static body moved {dist:.2f} m from where it was first tracked "
                f"(tolerance {limits.static_tolerance_m:g} m)")
    return None


@dataclass
class BodyState:
    frame: int | None = None
    received_ns: int = 0
    tracked_position: tuple | None = None
    tracked_ns: int = 0
    pose: tuple | None = None           # the accepted pose's fields, to tell a duplicate from a second pose
    source: bytes | None = None
    anchor: tuple | None = None         # a static body's first tracked position
    lost_until_ns: int = 0
    forgeries: int = 0
    accepted: int = 0


@dataclass(frozen=True)
class Verdict:
    accept: bool                        # use the pose (it becomes the newest)
    problem: str | None = None          # a forgery: what was wrong
    note: str | None = None             # not a forgery, worth a log line (a new source after a silence)
    kind: str = ""                      # the check that failed: values, frame, jump, static, source, signature


ACCEPT = Verdict(True)
DUPLICATE = Verdict(False)


@dataclass
class PoseChecker:
    """Per-body state for the checks above. Not thread-safe: the caller holds a lock."""

    limits: PoseLimits = LIMITS
    static_bodies: set = field(default_factory=set)
    bodies: dict = field(default_factory=dict)

    def mark_static(self, name: str) -> None:
        self.static_bodies.add(name)

    def suspect(self, name: str, now_ns: int) -> bool:
        """Whether ``name`` counts as lost now because of a recent forgery."""
        st = self.bodies.get(name)
        return st is not None and now_ns < st.lost_until_ns

    def _forgery(self, st: BodyState, now_ns: int, kind: str, problem: str) -> Verdict:
        st.forgeries += 1
        st.lost_until_ns = now_ns + int(self.limits.lost_hold_s * 1e9)
        return Verdict(False, problem, kind=kind)

    def forged(self, name: str, now_ns: int, problem: str, kind: str = "signature") -> Verdict:
        """Record a forgery found elsewhere (a bad signature) against ``name``."""
        st = self.bodies.setdefault(name, BodyState())
        return self._forgery(st, now_ns, kind, problem)

    def check(self, name: str, pose, now_ns: int, source: bytes | None = None) -> Verdict:
        """``pose``: a :class:`mocap.wire.Pose` (``frame_number``, ``position``, ``orientation``,
        ``tracking_valid``); ``now_ns``: this host's monotonic receipt time; ``source``: the stream id."""
        lim = self.limits
        st = self.bodies.setdefault(name, BodyState())
        problem = check_values(pose.position, pose.orientation, lim)
        if problem is not None:
            return self._forgery(st, now_ns, "values", problem)
        position = tuple(map(float, pose.position))
        fields = (pose.frame_number, position, tuple(pose.orientation), pose.flags, pose.capture_time_ns, pose.id)
        static = name in self.static_bodies
        tracked = bool(pose.tracking_valid)
        if static and tracked and st.anchor is not None:
            problem = check_static(st.anchor, position, lim)
            if problem is not None:
                return self._forgery(st, now_ns, "static", problem)
        elapsed = (now_ns - st.received_ns) / 1e9
        note = None
        if st.frame is None or elapsed > lim.restart_after_s:
            if st.frame is not None and source != st.source:
                note = "a new source after %.1f s of silence" % elapsed
        else:
            if source != st.source:
                return self._forgery(st, now_ns, "source", "a second source publishes this body")
            if pose.frame_number == st.frame and fields == st.pose:
                return DUPLICATE
            problem = check_frame_advance(pose.frame_number, st.frame, elapsed, lim)
            if problem is not None:
                if frame_delta(pose.frame_number, st.frame) <= 0:
                    # a step back: one of two streams. Follow the newcomer's frame numbers (not its
                    # position), so that a genuine stream that a forged higher frame got ahead of is not
                    # locked out once the forger stops.
                    st.frame, st.received_ns, st.pose = pose.frame_number, now_ns, fields
                return self._forgery(st, now_ns, "frame", problem)
        if tracked and st.tracked_position is not None:
            problem = check_jump(st.tracked_position, position, (now_ns - st.tracked_ns) / 1e9, lim)
            if problem is not None:
                return self._forgery(st, now_ns, "jump", problem)
        self._take(st, pose, fields, position, now_ns, source, static)
        st.accepted += 1
        return Verdict(True, None, note) if note else ACCEPT

    @staticmethod
    def _take(st: BodyState, pose, fields, position, now_ns, source, static) -> None:
        st.frame, st.received_ns, st.pose, st.source = pose.frame_number, now_ns, fields, source
        if pose.tracking_valid:
            st.tracked_position, st.tracked_ns = position, now_ns
            if static and st.anchor is None:
                st.anchor = position
