"""The rc response fit (tello_npe/flight/rc_fit.py) on synthetic flights with a known answer."""

import math

import numpy as np
import pytest

from tello_npe.flight.rc_fit import Segment, fit_rc_response, horizontal_scale


def synthetic_flight(gain=0.03, tau=0.3, delay=0.1, yaw_gain=math.radians(0.8), seconds=40.0, seed=0,
                     yaw_commands=True, noise=0.002):
    """A drone with first-order velocity response to rc set-points, flown by random 0.5 s steps on every
    channel, seen by a 100 Hz mocap with `noise` m of position jitter. Returns a Segment."""
    rng = np.random.default_rng(seed)
    step, rc_dt = 0.005, 0.1
    n = int(seconds / step)
    rc_times = np.arange(0.0, seconds, rc_dt)
    rc = np.zeros((len(rc_times), 4), dtype=int)
    for i in range(0, len(rc_times), 5):  # a new set-point every 0.5 s
        rc[i:i + 5, :3] = rng.integers(-30, 31, size=3)
        rc[i:i + 5, 3] = rng.integers(-40, 41) if yaw_commands else 0
    pos, vel = np.zeros(3), np.zeros(3)  # vel: body (forward, left, up)
    yaw, yaw_rate = 0.3, 0.0
    positions, yaws = [], []
    for k in range(n):
        t = k * step
        i = max(0, np.searchsorted(rc_times, t - delay, side="right") - 1)
        a, b, c, d = rc[i] if t >= delay else (0, 0, 0, 0)
        target = np.array([b * gain, -a * gain, c * gain * 0.5])
        vel += (target - vel) * step / tau
        yaw_rate += (-d * yaw_gain - yaw_rate) * step / tau
        cy, sy = math.cos(yaw), math.sin(yaw)
        pos += step * np.array([cy * vel[0] - sy * vel[1], sy * vel[0] + cy * vel[1], vel[2]])
        yaw += step * yaw_rate
        positions.append(pos.copy())
        yaws.append(math.remainder(yaw, 2 * math.pi))  # mocap reports wrapped yaw
    pose_times = np.arange(n) * step
    keep = slice(0, n, 2)  # 100 Hz
    jitter = rng.normal(0.0, noise, size=(n, 3))
    return Segment(rc_times, rc, pose_times[keep], (np.array(positions) + jitter)[keep], np.array(yaws)[keep])


def test_recovers_gain_time_constant_and_delay_on_every_axis():
    fits = fit_rc_response([synthetic_flight()])
    for axis, want in (("forward", 0.03), ("lateral", 0.03), ("vertical", 0.015)):
        f = fits[axis]
        assert f.per_unit == pytest.approx(want, rel=0.05), (axis, f)
        assert f.tau == pytest.approx(0.3, rel=0.15), (axis, f)
        assert f.delay == pytest.approx(0.1, abs=0.05), (axis, f)
        assert f.r2 > 0.9 and f.reason == ""
    assert fits["yaw"].per_unit == pytest.approx(math.radians(0.8), rel=0.05)


def test_signs_follow_tello_channels():
    """a is right and d is clockwise: the gains come out positive, where our body frame (y left, yaw CCW)
    would give negative ones."""
    fits = fit_rc_response([synthetic_flight(seed=3)])
    assert all(fits[a].per_unit > 0 for a in ("lateral", "yaw"))


def test_an_axis_hardly_commanded_has_no_fit_and_says_why():
    fits = fit_rc_response([synthetic_flight(yaw_commands=False)])
    assert fits["yaw"].per_unit is None and "hardly commanded" in fits["yaw"].reason
    assert fits["forward"].per_unit == pytest.approx(0.03, rel=0.05)


def test_several_flights_fit_together_and_a_short_one_is_left_out():
    short = synthetic_flight(seconds=0.12, seed=9)  # shorter than the grid needs: skipped, not an error
    fits = fit_rc_response([synthetic_flight(seconds=15, seed=1), synthetic_flight(seconds=15, seed=2), short])
    assert fits["forward"].per_unit == pytest.approx(0.03, rel=0.05)
    assert fits["forward"].samples < 2 * 15 / 0.05 + 1


def test_horizontal_scale_averages_and_warns_when_axes_disagree():
    fits = fit_rc_response([synthetic_flight()])
    scale, warning = horizontal_scale(fits)
    assert scale == pytest.approx(0.03, rel=0.05) and warning == ""
    from dataclasses import replace

    skewed = dict(fits, lateral=replace(fits["lateral"], per_unit=0.05))
    scale, warning = horizontal_scale(skewed)
    assert scale == pytest.approx((fits["forward"].per_unit + 0.05) / 2) and "differ" in warning
    none = {k: replace(f, per_unit=None) for k, f in fits.items()}
    assert horizontal_scale(none) == (None, "neither horizontal axis could be fitted")


def test_a_drone_that_does_not_follow_its_commands_is_reported_as_such():
    seg = synthetic_flight()
    rng = np.random.default_rng(5)
    unrelated = Segment(seg.rc_times, rng.permutation(seg.rc), seg.pose_times, seg.positions, seg.yaws)
    f = fit_rc_response([unrelated])["forward"]
    assert f.per_unit is None or (f.r2 is not None and f.r2 < 0.5 and f.reason)


# -- from a flight log (tello_npe/flight/calibrate.py) ------------------------------------------------------


def write_log(path, seg: Segment, *, drone="tello1", yaw_offset=0.0, rc_kind="rc", poses=True):
    """A flight log written by the flight's own writer: takeoff, FLYING over the segment, LANDING."""
    from tello_npe.flight.log import FlightLogWriter
    from tello_npe.geometry import quaternion_from_yaw

    ns = lambda t: int(round(t * 1e9)) + 1_000_000_000  # noqa: E731
    meta = {"drone": drone, "config": {"flight": {"yaw_offset": yaw_offset, "rc_speed_per_unit": 0.04}}}
    with FlightLogWriter(path, metadata=meta) as w:
        w.supervisor(ns(0.0), {"state": "TAKING_OFF", "changed": True})
        w.supervisor(ns(0.0), {"state": "FLYING", "changed": True})
        w.supervisor(ns(seg.pose_times[-1] / 2), {"state": "FLYING", "events": ["keep-out"], "changed": False})
        if poses:
            for t, p, yaw in zip(seg.pose_times, seg.positions, seg.yaws):
                w.pose(ns(t), drone, p, quaternion_from_yaw(yaw - yaw_offset))  # mocap: the body's own yaw
        for t, rc in zip(seg.rc_times, seg.rc):
            w.rc(ns(t), {"kind": rc_kind, "rc": [int(v) for v in rc]})
        w.supervisor(ns(seg.pose_times[-1]), {"state": "LANDING", "changed": True})
        w.rc(ns(seg.pose_times[-1] + 0.1), {"kind": "land", "rc": []})
    return path


def test_calibrate_reads_a_flight_log_and_applies_its_yaw_offset(tmp_path):
    from tello_npe.flight.calibrate import calibrate, report_text

    seg = synthetic_flight(seconds=20)
    # a rigid body created 30 deg off the camera's axis: the log's yaw offset turns it back
    result = calibrate([write_log(tmp_path / "a.mcap", seg, yaw_offset=math.radians(30))])
    assert result["horizontal_per_unit"] == pytest.approx(0.03, rel=0.05)
    assert result["fits"]["forward"]["per_unit"] == pytest.approx(0.03, rel=0.05)
    assert result["flown_with_rc_speed_per_unit"] == 0.04
    assert result["airborne_seconds"] == pytest.approx(20, abs=0.5)
    text = report_text(result)
    assert "[flight]\nrc_speed_per_unit = 0.0" in text and ("0.74 x" in text or "0.75 x" in text)


@pytest.mark.parametrize("kwargs, message", [
    (dict(poses=False), "no poses on /mocap/tello1"),
    (dict(rc_kind="takeoff"), "no rc commands on /rc"),
    (dict(drone=""), "names no drone"),
])
def test_calibrate_refuses_a_log_it_cannot_use_and_says_why(tmp_path, kwargs, message):
    from tello_npe.flight.calibrate import CalibrationError, calibrate

    path = write_log(tmp_path / "bad.mcap", synthetic_flight(seconds=2), **kwargs)
    with pytest.raises(CalibrationError) as e:
        calibrate([path])
    assert str(path) in str(e.value) and message in str(e.value)
