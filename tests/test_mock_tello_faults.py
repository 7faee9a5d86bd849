"""Each fault kind of the mock Tello has the effect it names, seen through the unmodified djitellopy."""

from __future__ import annotations

import socket
import time

import pytest
from djitellopy import TelloException

from sim.faults import BatterySag, TelloFaults, VideoFreeze, Window

pytestmark = pytest.mark.tello


def state_arrivals(tello, seconds: float) -> list[float]:
    """Times at which djitellopy received a state packet (it replaces its state dict on each one)."""
    import djitellopy.tello as dt

    host = tello.address[0]
    times, last = [], dt.drones[host]["state"]
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        cur = dt.drones[host]["state"]
        if cur is not last:
            times.append(time.monotonic() - t0)
            last = cur
        time.sleep(0.004)
    return times


def frame_arrivals(reader, seconds: float) -> list[float]:
    times, last = [], reader.frame
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        cur = reader.frame
        if cur is not last:
            times.append(time.monotonic() - t0)
            last = cur
        time.sleep(0.004)
    return times


def test_dropped_commands_get_no_reply_and_no_action(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    mock.set_faults(TelloFaults(seed=1, drop_commands=0.5))
    answers = [tello.send_command_with_return("battery?", timeout=1) for _ in range(10)]
    answered = sum(1 for a in answers if a.isdigit())
    dropped = mock.stats.commands_dropped
    assert answered + dropped == 10 and 2 <= dropped <= 8, answers
    assert all(a.isdigit() or a.startswith("Aborting") for a in answers)
    mock.set_faults(TelloFaults(drop_commands=1.0))
    assert tello.send_command_with_return("takeoff", timeout=1).startswith("Aborting")
    time.sleep(0.3)
    assert tello_rig.state().phase == "landed"  # a lost command does nothing


def test_commands_lost_the_first_time_only(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    mock.set_faults(TelloFaults(lose_first=("battery?",)))
    first = tello.send_command_with_return("battery?", timeout=1)
    assert first.startswith("Aborting") and mock.stats.commands_dropped == 1
    assert tello.query_battery() > 0 and tello.query_battery() > 0  # then answered every time


@pytest.mark.quiet  # wall-clock bounds on a reply: a loaded machine (the other test processes) stretches them
def test_delayed_replies(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    t0 = time.monotonic()
    tello.query_battery()
    quick = time.monotonic() - t0
    mock.set_faults(TelloFaults(reply_delay_s=0.6))
    t0 = time.monotonic()
    assert tello.query_battery() > 0
    slow = time.monotonic() - t0
    assert quick < 0.3 and 0.6 <= slow < 1.0, (quick, slow)


def test_error_replies_to_chosen_commands(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    mock.set_faults(TelloFaults(error_commands=("takeoff",), error_reply="error Motor stop"))
    with pytest.raises(TelloException, match="error Motor stop"):
        tello.takeoff()
    assert tello_rig.state().phase == "landed"  # and it did nothing
    assert tello.query_battery() > 0  # other commands unaffected


def test_dropped_state_packets(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    clean = len(state_arrivals(tello, 1.0))
    mock.set_faults(TelloFaults(seed=2, drop_state=0.5))
    sent0, dropped0 = mock.stats.state_sent, mock.stats.state_dropped
    lossy = len(state_arrivals(tello, 3.0))
    sent, dropped = mock.stats.state_sent - sent0, mock.stats.state_dropped - dropped0
    assert 8 <= clean <= 12  # ~10 Hz
    assert abs(lossy - sent) <= 1 and 8 <= dropped <= 22 and lossy <= 22, (lossy, sent, dropped)


@pytest.mark.quiet
def test_video_frozen_for_n_seconds(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    tello.streamon()
    reader = tello.get_frame_read()
    assert tello_rig.wait_until(lambda: reader.frame.shape == (720, 960, 3), 3.0)
    mock.set_faults(TelloFaults(video_freeze=VideoFreeze(after_s=0.5, duration_s=2.0)))
    times = frame_arrivals(reader, 3.5)
    gaps = [b - a for a, b in zip(times, times[1:])]
    longest = max(gaps)
    assert 1.7 <= longest <= 2.4, longest  # stalled ~2 s ...
    after = [t for t in times if t > 2.7]
    assert len(after) >= 15  # ... then 30 fps again


def test_dropped_video_datagrams(tello_rig):
    """Counted on a plain socket: djitellopy moves the stream with `port`, the mock sends there."""
    tello, mock = tello_rig.tello, tello_rig.mock
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 11113))
    rx.settimeout(0.2)
    try:
        tello.set_network_ports(8890, 11113)
        mock.set_faults(TelloFaults(seed=3, drop_video=0.3))
        tello.streamon()
        # Count until 150 datagrams were offered, not for a fixed time: a loaded machine renders fewer frames
        # a second, and the drop ratio needs the sample, not the rate.
        got = 0
        deadline = time.monotonic() + 30.0
        while mock.stats.video_datagrams + mock.stats.video_datagrams_dropped < 150:
            assert time.monotonic() < deadline, "the mock offered under 150 video datagrams in 30 s"
            try:
                data = rx.recv(2048)
            except socket.timeout:
                continue
            assert len(data) <= 1460
            got += 1
        tello.streamoff()
        time.sleep(0.2)
        while True:
            try:
                rx.recv(2048)
                got += 1
            except socket.timeout:
                break
    finally:
        rx.close()
    sent, dropped = mock.stats.video_datagrams, mock.stats.video_datagrams_dropped
    assert got == sent and sent + dropped >= 150
    assert 0.2 < dropped / (sent + dropped) < 0.4, (sent, dropped)


def test_battery_sag_and_takeoff_refused_on_a_nearly_empty_battery(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    before = tello.get_battery()
    mock.set_faults(TelloFaults(battery_sag=BatterySag(percent=95.0)))
    assert tello_rig.wait_until(lambda: tello.get_battery() <= before - 95, 1.0)
    assert int(tello.send_read_command("battery?")) <= 5
    with pytest.raises(TelloException, match="battery low"):
        tello.takeoff()
    assert tello_rig.state().phase == "landed"


def test_link_loss_stops_everything(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    tello.streamon()
    reader = tello.get_frame_read()
    assert tello_rig.wait_until(lambda: reader.frame.shape == (720, 960, 3), 3.0)
    mock.set_faults(TelloFaults(link_loss=Window(after_s=0.3, duration_s=2.5)))
    time.sleep(0.4)
    frames0 = mock.stats.video_frames
    assert tello.send_command_with_return("battery?", timeout=1).startswith("Aborting")  # no reply
    assert state_arrivals(tello, 0.6) == []  # no state
    assert mock.stats.video_frames == frames0  # no video
    time.sleep(max(0.0, 2.9 - 0.4 - 1.6))
    assert tello_rig.wait_until(lambda: len(state_arrivals(tello, 0.3)) > 0, 1.5)
    assert tello.query_battery() > 0  # and back
    assert tello_rig.wait_until(lambda: mock.stats.video_frames > frames0 + 10, 1.5)


def test_video_frozen_in_repeat_mode_keeps_sending_the_same_picture(tello_rig):
    import numpy as np

    from tello_npe.arena import Box, Layout, load_arena

    tello, mock, twin = tello_rig.tello, tello_rig.mock, tello_rig.twin
    goal = load_arena("lab").goals["box"]
    with mock.lock:
        twin.reset(layout=Layout(obstacles=(), start_xy=(-3.0, 0.0), start_yaw=0.0, goal=goal))
    tello.streamon()
    reader = tello.get_frame_read()
    assert tello_rig.wait_until(lambda: reader.frame.shape == (720, 960, 3), 3.0)
    time.sleep(0.3)
    before = reader.frame.copy()
    mock.set_faults(TelloFaults(video_freeze=VideoFreeze(after_s=0.0, duration_s=1.5, mode="repeat")))
    time.sleep(0.1)
    with mock.lock:  # the scene changes while the picture is frozen
        twin.reset(layout=Layout(obstacles=(Box(x=-2.0, y=0.0, size=(0.6, 0.6, 1.8)),), start_xy=(-3.0, 0.0),
                                 start_yaw=0.0, goal=goal))
    arrivals = frame_arrivals(reader, 0.8)
    during = reader.frame.copy()
    time.sleep(1.2)
    after = reader.frame.copy()
    centre = (slice(240, 480), slice(320, 640))

    def diff(a, b):
        return np.abs(a[centre].astype(int) - b[centre].astype(int)).mean()

    assert len(arrivals) >= 5  # frames keep coming (24 at 30 fps; a stall sends none) ...
    assert diff(during, before) < 3  # ... showing the old picture
    assert diff(after, before) > 25  # and the new scene once the freeze ends
