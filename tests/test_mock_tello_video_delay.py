"""The mock Tello's video latency and jitter (`MockConfig.video_latency_s`, `video_jitter_s`; `sim.video.VideoDelay`).

The pure delay first (times passed in), then the mock itself through djitellopy's own frame reader: each frame
carries the time it was rendered (a stamp in its corner, as `tello-npe bench tello` does), and arrives about
`video_latency_s` later than it does without the setting.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from sim.video import VideoDelay

FPS = 30.0


def _run(delay: VideoDelay, seconds: float = 3.0, start: float = 100.0) -> list[tuple[float, float]]:
    """Render and take at 30 fps; (send time, render time of the picture sent) for every frame sent."""
    out = []
    for k in range(int(seconds * FPS)):
        now = start + k / FPS
        delay.push(now, now)  # the picture is its own render time
        taken = delay.take(now)
        if taken is not None:
            out.append((now, taken))
    return out


def test_a_fixed_latency_shows_the_scene_of_that_long_ago():
    sent = _run(VideoDelay(0.2))
    ages = [now - t for now, t in sent]
    assert sent[0][0] == pytest.approx(100.0 + 0.2, abs=0.5 / FPS)  # the first frame is on its way 0.2 s
    assert all(abs(a - 0.2) <= 0.5 / FPS + 1e-9 for a in ages)  # the nearest rendered picture: within half a frame
    assert np.mean(ages) == pytest.approx(0.2, abs=0.01)
    assert len(sent) >= 3 * FPS - 0.2 * FPS - 1  # one frame per tick once the delay is filled


def test_jitter_delays_each_frame_within_its_span_and_never_goes_back_in_time():
    sent = _run(VideoDelay(0.1, 0.1, seed=4), seconds=6.0)
    ages = [now - t for now, t in sent]
    assert min(ages) >= 0.1 - 0.5 / FPS - 1e-9 and max(ages) <= 0.2 + 0.5 / FPS + 1e-9
    assert np.std(ages) > 0.015  # it does vary
    shown = [t for _, t in sent]
    assert all(b > a for a, b in zip(shown, shown[1:]))  # no scene twice, none older than the one before
    assert len(sent) < 6 * FPS - 0.1 * FPS  # jitter makes gaps rather than repeats
    assert _run(VideoDelay(0.1, 0.1, seed=4), seconds=6.0) == sent  # seeded


def test_no_latency_is_inactive_and_clear_forgets_what_was_in_flight():
    assert not VideoDelay().active and VideoDelay(0.0, 0.05).active
    d = VideoDelay(0.2)
    for k in range(10):
        d.push(k / FPS, k)
    d.clear()
    assert d.take(1.0) is None  # nothing rendered 0.2 s before now any more
    with pytest.raises(ValueError):
        VideoDelay(-0.1)


STAMP_MOD = 1 << 24


def _stamp_now() -> int:
    return (time.monotonic_ns() // 100_000) % STAMP_MOD  # 0.1 ms units


def _stamp(rgb, _index):
    from sim.video import embed_stamp

    embed_stamp(rgb, _stamp_now())


@pytest.mark.tello
@pytest.mark.quiet
@pytest.mark.parametrize("tello_rig, latency", [
    ({"frame_hook": _stamp}, 0.0),
    ({"frame_hook": _stamp, "video_latency_s": 0.25}, 0.25),
], indirect=["tello_rig"], ids=["none", "0.25s"])
def test_frames_reach_djitellopy_later_by_about_the_setting(tello_rig, latency):
    from sim.video import read_stamp

    tello = tello_rig.tello
    tello.streamon()
    reader = tello.get_frame_read()
    assert tello_rig.mock.config.video_latency_s == latency
    ages, last, seen = [], None, set()
    deadline = time.monotonic() + 4.0
    time.sleep(0.5)  # past the probe's burst
    while time.monotonic() < deadline:
        frame = reader.frame
        if frame is not last:
            last = frame
            v = read_stamp(frame)
            if v is not None and v not in seen:
                seen.add(v)
                ages.append(((_stamp_now() - v) % STAMP_MOD) / 1e4)
        time.sleep(0.001)
    tello.streamoff()
    assert len(ages) > 40, len(ages)
    p50 = float(np.median(ages))
    # the mock's own path (render, encode, UDP, decode) adds ~10 ms on loopback; a loaded machine more
    assert latency - 0.5 / FPS <= p50 <= latency + 0.06, (p50, latency)
