"""Poses are checked before the flight uses them (mocap/pose_checks.py, used by PoseSource).

The forgeries an adversarial probe made on the Zenoh side: a `box` pose 4.9 m from the real one, a `tello1`
offset toward the wall, frames numbered above the real ones that locked the genuine ones out, and nothing noticed
or logged. Each one is now refused, counted, reported by `PoseSource.take_events()`, and the body counts as lost.
The PoseSource tests publish on one in-process Zenoh session (no signature check: that is test_zenoh_auth.py),
so what is checked here is what stands when signatures are off or the forger holds the key.
"""

from __future__ import annotations

import math
import time

import pytest

from mocap import pose_checks as pc
from mocap import wire
from mocap.pose_checks import PoseChecker, PoseLimits
from test_mocap_helpers import wait_until

MS = 1_000_000
Q = (0.0, 0.0, 0.0, 1.0)


def pose(frame, pos, valid=True, rid=1, t=0):
    return wire.Pose("x", rid, frame, t, tuple(float(v) for v in pos), Q,
                     wire.FLAG_TRACKING_VALID if valid else 0)


def stream(checker, name, n, *, start_frame=1000, t0=0, period_ns=4_166_667, pos=lambda i: (1.0, 2.0, 1.0),
           source=None):
    """n genuine 240 Hz frames; returns the verdicts and the time after the last one."""
    out = []
    for i in range(n):
        t = t0 + i * period_ns
        out.append(checker.check(name, pose(start_frame + i, pos(i), t=t), t, source))
    return out, t0 + n * period_ns


# --- pure functions ---------------------------------------------------------------------------------------------

def test_values():
    assert pc.check_values((1.0, 2.0, 3.0), Q) is None
    assert "non-finite" in pc.check_values((math.nan, 0.0, 0.0), Q)
    assert "non-finite" in pc.check_values((0.0, 0.0, 0.0), (0.0, 0.0, math.inf, 1.0))
    assert "from the origin" in pc.check_values((0.0, 1e6, 0.0), Q)
    assert "unit quaternion" in pc.check_values((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0))
    assert pc.check_values((0.0, 0.0, 0.0), (0.0, 0.0, 0.6, 0.8)) is None


def test_frame_advance_and_wrap():
    assert pc.frame_delta(5, 3) == 2 and pc.frame_delta(3, 5) == -2
    assert pc.frame_delta(2, (1 << 32) - 2) == 4              # u32 wrap
    assert pc.check_frame_advance(101, 100, 0.004) is None
    assert "does not advance" in pc.check_frame_advance(100, 100, 0.004)
    assert "does not advance" in pc.check_frame_advance(99, 100, 0.004)
    # 1000 Hz x 4 ms + 24 frames of slack = 28 frames
    assert pc.check_frame_advance(128, 100, 0.004) is None
    assert "ahead" in pc.check_frame_advance(1 << 30, 100, 0.004)
    assert pc.check_frame_advance(100 + 1000, 100, 1.0) is None  # a second later: fine


def test_jump_limits():
    # 8 m/s x (4 ms + 50 ms) + 5 cm = 0.482 m
    assert pc.check_jump((0, 0, 1), (0.48, 0, 1), 0.004) is None
    assert "jumped" in pc.check_jump((0, 0, 1), (0.5, 0, 1), 0.004)
    assert pc.check_jump((0, 0, 1), (4.9, 0, 1), 1.0) is None    # 8 m/s for a second
    assert "static body moved" in pc.check_static((3, 1, 0), (3.2, 1, 0))
    assert pc.check_static((3, 1, 0), (3.05, 1, 0)) is None


# --- the state machine ------------------------------------------------------------------------------------------

def test_genuine_streams_pass():
    """A 240 Hz stream at 7.9 m/s with dropped frames, jitter, a 100 ms pause then a burst, a lost-tracking
    stretch (Motive repeats the pose with the flag clear; zeros before the body was first seen) and a restart
    after a silence: no forgery."""
    ck = PoseChecker(static_bodies={"box"})
    t = 0
    fn = 500
    x = 0.0
    verdicts = []
    verdicts.append(ck.check("box", pose(fn, (0, 0, 0), valid=False), t))      # never seen yet: zeros
    for i in range(2000):
        dt = 4_166_667 + (i * 7919 % 3) * 300_000                             # jitter
        if i == 700:
            dt += 100 * MS                                                     # a pause...
        if 701 <= i < 724:
            dt = 50_000                                                        # ...then a burst
        t += dt
        step = 2 if i % 10 == 0 else 1                                         # dropped frames
        fn += step
        x += 7.9 * step / 240 * (1 if (i // 400) % 2 == 0 else -1)             # motion by the camera's clock
        valid = not (1200 <= i < 1300)
        verdicts.append(ck.check("tello1", pose(fn, (x, 0.0, 1.0), valid=valid), t))
        verdicts.append(ck.check("box", pose(fn, (3.0, 1.0, 0.02 * (i % 2)), rid=2), t))
    t += 2_000 * MS                                                            # Motive restarts its count
    verdicts.append(ck.check("tello1", pose(3, (x + 1.0, 0.0, 1.0)), t))
    assert all(v.problem is None for v in verdicts), [v.problem for v in verdicts if v.problem][:3]
    assert not ck.suspect("tello1", t) and not ck.suspect("box", t)


def test_far_ahead_frame_is_refused_and_does_not_lock_out():
    ck = PoseChecker()
    _, t = stream(ck, "tello1", 50)
    v = ck.check("tello1", pose(1 << 30, (1.0, 2.0, 1.0)), t)
    assert not v.accept and "ahead" in v.problem and v.kind == "frame"
    assert ck.suspect("tello1", t)
    # the genuine frames that follow are still taken (no lockout), and the body recovers after the hold
    verdicts, t2 = stream(ck, "tello1", 300, start_frame=1050, t0=t + 4 * MS)
    assert all(v.accept for v in verdicts)
    assert not ck.suspect("tello1", t2)


def test_interleaved_higher_frames_are_detected_then_genuine_recovers():
    ck = PoseChecker()
    _, t = stream(ck, "tello1", 50)
    # a forger puts a frame a little above the real one, with the drone 0.4 m toward the wall
    v = ck.check("tello1", pose(1055, (1.0, 2.4, 1.0)), t)
    assert v.accept                       # alone, plausible
    v = ck.check("tello1", pose(1050, (1.0, 2.0, 1.0)), t + 1 * MS)        # the genuine frame
    assert v.problem and "does not advance" in v.problem
    assert ck.suspect("tello1", t + 1 * MS)
    verdicts, t2 = stream(ck, "tello1", 300, start_frame=1051, t0=t + 4 * MS)
    assert all(v.accept for v in verdicts[1:])
    assert not ck.suspect("tello1", t2)


def test_same_frame_twice_different_pose_is_a_forgery_but_a_duplicate_is_not():
    ck = PoseChecker()
    _, t = stream(ck, "tello1", 5)
    same = pose(1004, (1.0, 2.0, 1.0), t=(5 - 1) * 4_166_667)
    assert ck.check("tello1", same, t).problem is None                    # an exact repeat: ignored
    v = ck.check("tello1", pose(1004, (1.1, 2.0, 1.0)), t)
    assert v.problem and ck.suspect("tello1", t)


def test_offset_jump_is_a_forgery():
    ck = PoseChecker()
    _, t = stream(ck, "tello1", 20)
    v = ck.check("tello1", pose(1020, (1.0, 2.6, 1.0)), t)
    assert v.problem and v.kind == "jump"


def test_static_goal_stays_put():
    ck = PoseChecker(static_bodies={"box"})
    _, t = stream(ck, "box", 20, pos=lambda i: (3.0, 1.5, 0.35))
    # the probe's forgery: box 4.9 m away, even as a lone stream after a silence
    v = ck.check("box", pose(5000, (3.0 - 4.9, 1.5, 0.35)), t + 3000 * MS)
    assert v.problem and v.kind == "static"
    # a slow drift, each step plausible for speed, is still caught once past the tolerance
    problems = []
    for i in range(40):
        problems.append(ck.check("box", pose(6000 + i, (3.0 + 0.005 * i, 1.5, 0.35)),
                                 t + 4000 * MS + i * 4 * MS).problem)
    assert problems[0] is None and any(p and "static" in p for p in problems)


def test_second_source_is_a_forgery():
    ck = PoseChecker()
    _, t = stream(ck, "tello1", 20, source=b"A" * 8)
    v = ck.check("tello1", pose(1021, (1.0, 2.0, 1.0)), t, b"B" * 8)
    assert v.problem and v.kind == "source"
    assert ck.check("tello1", pose(1020, (1.0, 2.0, 1.0)), t + 1 * MS, b"A" * 8).accept
    # after a silence a new source (a restarted bridge) is taken, with a note for the log
    v = ck.check("tello1", pose(1, (1.0, 2.0, 1.0)), t + 2000 * MS, b"C" * 8)
    assert v.accept and "new source" in v.note


def test_limits_are_configurable():
    ck = PoseChecker(PoseLimits(max_speed=1.0, time_slack_s=0.0, jump_slack_m=0.0))
    _, t = stream(ck, "tello1", 2)
    assert ck.check("tello1", pose(1002, (1.0, 2.5, 1.0)), t + 100 * MS).kind == "jump"


# --- through PoseSource (one in-process session, no signatures) -----------------------------------------------------

@pytest.fixture
def session():
    from mocap.zenoh_config import open_session

    s = open_session(None, listen=[], connect=[])
    yield s
    s.close()


class Feed:
    """A genuine 240 Hz stream of tello1 and box on a session, and a forger on the same session."""

    def __init__(self, session):
        self.session = session
        self.frame = 100_000
        self.sid = b"genuine!"

    def put(self, name, frame, pos, sid=None, valid=True):
        payload = wire.encode_pose(wire.Pose(name, 1, frame, time.time_ns(), pos, Q,
                                             wire.FLAG_TRACKING_VALID if valid else 0))
        key = wire.pose_key(name)
        self.session.put(key, payload, attachment=wire.attachment(sid or self.sid, key, payload))

    def genuine(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.frame += 1
            self.put("tello1", self.frame, (1.0, 0.5, 1.0))
            self.put("box", self.frame, (3.0, 1.5, 0.35))
            time.sleep(1 / 240)


def test_pose_source_refuses_forgeries_and_reports_them(session):
    from mocap.pose_source import PoseSource

    feed = Feed(session)
    with PoseSource(session) as src:
        feed.genuine(0.3)
        assert src.wait_for("box", 1.0) and src.wait_for("tello1", 1.0)
        assert src.take_events() == [] and src.forgeries == 0
        # the probe's box: 4.9 m from the real goal, numbered above the real frames
        feed.put("box", feed.frame + 1, (3.0 - 4.9, 1.5, 0.35), sid=b"forger!!")
        # tello1 offset 0.4 m toward the wall, numbered far ahead to lock the genuine frames out
        feed.put("tello1", feed.frame + 100_000, (1.0, 0.9, 1.0), sid=b"forger!!")
        assert wait_until(lambda: src.forgeries >= 2, 1.0)
        # both bodies count as lost: the flight's pose-loss rule applies
        assert src.is_stale("box", max_age=10) and src.is_stale("tello1", max_age=10)
        assert not src.latest("box").tracking_valid
        assert src.latest("box").position == pytest.approx((3.0, 1.5, 0.35))     # never the forged one
        events = src.take_events()
        assert any("box" in e and "lost" in e for e in events), events
        assert any("tello1" in e for e in events), events
        assert src.take_events() == []                                           # new events only
        # the genuine stream was not locked out: after the hold the bodies are tracked again
        feed.genuine(src.checker.limits.lost_hold_s + 0.3)
        assert not src.is_stale("tello1") and not src.is_stale("box")
        assert src.latest("tello1").position == pytest.approx((1.0, 0.5, 1.0))
        assert any("consistent again" in e for e in src.take_events())
        c = src.counters()
        assert c["forgeries"] >= 2 and set(c["forgeries_by_body"]) == {"box", "tello1"}


def test_pose_source_interleaved_forger_keeps_the_body_lost(session):
    """A forger that copies the source id and puts each genuine frame number first, 10 cm off, never gets its
    pose used: the body stays lost while it runs, and is tracked again once it stops."""
    from mocap.pose_source import PoseSource

    feed = Feed(session)
    with PoseSource(session) as src:
        feed.genuine(0.2)
        assert src.wait_for("tello1", 1.0)
        stale, used = [], []
        end = time.monotonic() + 0.8
        while time.monotonic() < end:
            feed.frame += 1
            feed.put("tello1", feed.frame, (1.0, 0.6, 1.0))      # forged first, same number and source id
            feed.put("tello1", feed.frame, (1.0, 0.5, 1.0))
            time.sleep(1 / 240)
            stale.append(src.is_stale("tello1", max_age=10))
            p = src.latest("tello1")
            used.append(p.tracking_valid and p.position[1] > 0.55)
        assert src.forgeries > 20
        assert sum(stale[10:]) == len(stale[10:]) and not any(used[10:])
        assert len(src.take_events()) <= 6            # one line per body and kind per second, not per sample
        feed.genuine(1.4)
        assert not src.is_stale("tello1")


def test_undecodable_payloads_become_events(session):
    from mocap.pose_source import PoseSource

    with PoseSource(session) as src:
        session.put(wire.pose_key("tello1"), b"garbage")
        session.put(wire.STATUS_KEY, b"{")
        assert wait_until(lambda: src.rejected >= 2, 1.0)
        events = src.take_events()
        assert any("tello1" in e and "rejected" in e for e in events) and any("status" in e for e in events)


def test_pose_source_keeps_no_state_for_endless_names(session, monkeypatch):
    import mocap.pose_source as ps

    monkeypatch.setattr(ps, "MAX_BODIES", 8)
    feed = Feed(session)
    with ps.PoseSource(session) as src:
        for i in range(40):
            feed.put(f"junk{i}", 1, (0.0, 0.0, 0.0))
        assert wait_until(lambda: src.forgeries >= 32, 1.0)
        assert len(src.checker.bodies) == 8 and len(src.names()) == 8
        assert any("more than 8" in e for e in src.take_events())
