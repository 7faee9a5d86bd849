"""The mock Tello flown by the unmodified djitellopy over real UDP (run serially: `pytest -m tello`)."""

from __future__ import annotations

import math
import re
import time

import cv2
import numpy as np
import pytest
from djitellopy import TelloException

from tello_npe.arena import Box, Layout, load_arena

pytestmark = pytest.mark.tello


def empty_layout(obstacles=()):
    arena = load_arena("lab")
    return Layout(obstacles=tuple(obstacles), start_xy=(-3.0, 0.0), start_yaw=0.0, goal=arena.goals["box"])


def body_delta(p0, p1, yaw):
    """(forward, left) displacement in the body frame at heading yaw."""
    d = np.asarray(p1) - np.asarray(p0)
    c, s = math.cos(yaw), math.sin(yaw)
    return c * d[0] + s * d[1], -s * d[0] + c * d[1]


def take_off(rig):
    rig.tello.takeoff()
    assert rig.state().phase == "flying"


def test_connect_state_and_read_commands(tello_rig):
    tello, twin = tello_rig.tello, tello_rig.twin
    state = tello.get_current_state()
    assert set(state) >= {"pitch", "roll", "yaw", "vgx", "vgy", "vgz", "templ", "temph", "tof", "h", "bat",
                          "baro", "time", "agx", "agy", "agz", "mid", "x", "y", "z", "mpry"}
    battery = tello.query_battery()
    assert abs(battery - twin.state.battery) <= 1 and tello.get_battery() == battery
    assert tello.query_distance_tof() == 10.0  # standing: the ToF reads its 10 cm minimum
    assert tello.query_attitude() == {"pitch": 0, "roll": 0, "yaw": 0}
    assert tello.query_sdk_version() == "20"
    assert int(tello.query_wifi_signal_noise_ratio()) > 0
    assert re.fullmatch(r"[0-9A-Z]{14}", tello.query_serial_number())
    # the drone's own formats carry units, which djitellopy's int() helpers cannot parse: read the text
    assert tello.send_read_command("speed?") == "100.0"
    assert tello.send_read_command("time?") == "0s"
    assert tello.send_read_command("height?") == "0dm"
    assert re.fullmatch(r"\d+~\d+C", tello.send_read_command("temp?"))
    assert float(tello.send_read_command("baro?")) == pytest.approx(state["baro"], abs=0.05)
    assert tello.send_command_with_return("flyaway", timeout=2) == "unknown command: flyaway"


def test_commands_before_command_are_ignored(tello_rigs):
    rig = tello_rigs(connect=False)
    tello = rig.tello
    assert tello.send_command_with_return("battery?", timeout=1).startswith("Aborting")
    assert tello.get_current_state() == {}  # no state before `command` either
    tello.connect()
    assert tello.query_battery() > 0


def test_takeoff_reaches_about_one_metre_in_the_state_stream_and_lands(tello_rig):
    tello = tello_rig.tello
    with pytest.raises(TelloException, match="not flying"):
        tello.move_forward(50)
    take_off(tello_rig)
    assert tello_rig.wait_until(lambda: 85 <= tello.get_height() <= 125 and tello.get_distance_tof() >= 85, 1.0)
    assert tello.send_read_command("height?") in ("9dm", "10dm", "11dm", "12dm")
    assert tello.get_flight_time() >= 1
    tello.land()
    assert tello_rig.state().phase == "landed" and tello_rig.wait_until(lambda: tello.get_height() == 0, 0.5)


def test_rc_forward_moves_forward_and_rc_right_moves_right(tello_rig):
    tello = tello_rig.tello
    take_off(tello_rig)
    s0 = tello_rig.state()
    tello.send_rc_control(0, 20, 0, 0)
    assert tello_rig.wait_until(lambda: tello.get_speed_x() >= 5, 1.5)  # 0.8 m/s along the heading: vgx ~ 8 dm/s
    time.sleep(0.5)
    tello.send_rc_control(0, 0, 0, 0)
    time.sleep(0.8)
    s1 = tello_rig.state()
    fwd, left = body_delta(s0.position, s1.position, s0.yaw)
    assert fwd > 0.5 and abs(left) < 0.05, (fwd, left)
    tello.send_rc_control(20, 0, 0, 0)
    assert tello_rig.wait_until(lambda: tello.get_speed_y() >= 5, 1.5)  # vgy: to the right
    time.sleep(0.5)
    tello.send_rc_control(0, 0, 0, 0)
    time.sleep(0.8)
    s2 = tello_rig.state()
    fwd, left = body_delta(s1.position, s2.position, s1.yaw)
    assert left < -0.5 and abs(fwd) < 0.05, (fwd, left)  # right = negative body y
    tello.send_rc_control(0, 0, 0, 50)  # yaw clockwise
    time.sleep(0.8)
    tello.send_rc_control(0, 0, 0, 0)
    assert tello_rig.wait_until(lambda: tello.get_yaw() > 20, 1.0)  # the Tello's yaw is clockwise positive
    assert tello_rig.state().yaw < s2.yaw  # the twin's is counter-clockwise
    assert tello.query_battery() > 0  # no rc was answered: the next reply is still this command's
    assert tello_rig.mock.stats.rc == 6


def test_move_and_rotate_commands_answer_when_done(tello_rig):
    tello = tello_rig.tello
    take_off(tello_rig)
    s0 = tello_rig.state()
    t0 = time.monotonic()
    tello.move_forward(50)
    s1 = tello_rig.state()
    fwd, left = body_delta(s0.position, s1.position, s0.yaw)
    assert fwd == pytest.approx(0.5, abs=0.04) and abs(left) < 0.04
    assert time.monotonic() - t0 >= 0.5  # answered after the move, at <= 1 m/s
    tello.rotate_clockwise(90)
    assert tello.get_yaw() == pytest.approx(90, abs=2)
    tello.go_xyz_speed(0, 50, 30, 50)  # 50 cm to the left of the new heading, 30 cm up
    s2 = tello_rig.state()
    fwd, left = body_delta(s1.position, s2.position, s2.yaw)
    assert left == pytest.approx(0.5, abs=0.04) and s2.position[2] - s1.position[2] == pytest.approx(0.3, abs=0.04)
    for bad in ("forward 19", "cw 361", "go 10 10 10 50", "speed 5"):
        assert tello.send_command_with_return(bad, timeout=2) == "error out of range"


def test_video_frames_are_rgb_960x720_and_show_the_twins_scene(tello_rig):
    tello, twin, mock = tello_rig.tello, tello_rig.twin, tello_rig.mock
    with mock.lock:
        twin.reset(layout=empty_layout())
    tello.streamon()
    reader = tello.get_frame_read()

    def rendered():
        with mock.lock:
            small = twin.render(*mock.config.render_size)
        return cv2.resize(small, (960, 720), interpolation=cv2.INTER_LINEAR)

    def shows(picture):  # the stream has caught up with the twin (up to compression); a loaded CPU lags it
        return lambda: np.abs(reader.frame.astype(int) - picture.astype(int)).mean() < 8

    assert tello_rig.wait_until(lambda: reader.frame.shape == (720, 960, 3), 3.0)
    open_scene = rendered()
    assert tello_rig.wait_until(shows(open_scene), 5.0)
    open_view = reader.frame.copy()
    assert open_view.dtype == np.uint8
    with mock.lock:  # a box 1 m ahead of the camera
        twin.reset(layout=empty_layout([Box(x=-2.0, y=0.0, size=(0.6, 0.6, 1.8))]))
    assert tello_rig.wait_until(shows(rendered()), 5.0)
    blocked_view = reader.frame.copy()
    centre = (slice(240, 480), slice(320, 640))
    change = np.abs(blocked_view[centre].astype(int) - open_view[centre].astype(int)).mean()
    assert change > 25, change
    frames = mock.stats.video_frames
    tello.streamoff()  # nothing is sent after streamoff
    time.sleep(0.3)
    stopped_at = mock.stats.video_frames
    time.sleep(0.5)
    assert stopped_at == mock.stats.video_frames and stopped_at >= frames


def test_auto_land_after_15_s_without_a_command(tello_rig):
    tello, mock = tello_rig.tello, tello_rig.mock
    take_off(tello_rig)
    t_ok = time.monotonic()
    assert not tello_rig.wait_until(lambda: tello.get_height() < 80, 14.0, interval=0.1)  # hovers ~15 s ...
    assert tello_rig.wait_until(lambda: tello.get_height() < 80, 2.5, interval=0.05)  # ... then comes down
    landed_after = time.monotonic() - t_ok
    assert 14.5 < landed_after < 17.0, landed_after
    assert mock.stats.auto_lands == 1
    assert tello_rig.wait_until(lambda: tello_rig.state().phase == "landed", 3.0)


def test_emergency_stops_the_motors_and_the_drone_falls(tello_rig):
    tello = tello_rig.tello
    take_off(tello_rig)
    tello.emergency()  # djitellopy sends it without waiting; the mock does not answer it
    assert tello_rig.wait_until(lambda: tello.get_speed_z() > 5, 1.0)  # falling: vgz (down) grows
    assert tello_rig.wait_until(lambda: tello.get_height() == 0, 1.5)
    assert tello_rig.state().phase == "crashed"
    assert tello.query_battery() > 0  # the FIFO is not poisoned by a stray reply


def test_two_mocks_at_once(tello_rigs):
    a = tello_rigs(host="127.0.0.2", layout=empty_layout())
    b = tello_rigs(host="127.0.0.3", layout=empty_layout([Box(x=-2.0, y=0.0, size=(0.6, 0.6, 1.8))]))
    assert a.tello.query_serial_number() != b.tello.query_serial_number()
    b.tello.takeoff()
    assert b.wait_until(lambda: b.tello.get_height() >= 85, 1.0)
    assert a.tello.get_height() == 0 and a.state().phase == "landed"  # each state stream is its own drone's
    a.tello.streamon()
    b.tello.streamon()
    b.tello.change_vs_udp(11112)  # `port 8890 11112`: b's video to another port
    ra, rb = a.tello.get_frame_read(), b.tello.get_frame_read()
    assert a.wait_until(lambda: ra.frame.shape == (720, 960, 3) and rb.frame.shape == (720, 960, 3), 4.0)
    centre = (slice(240, 480), slice(320, 640))

    def b_sees_its_box():  # waited for, not slept on: a loaded CPU lags the streams
        return np.abs(ra.frame[centre].astype(int) - rb.frame[centre].astype(int)).mean() > 25

    assert a.wait_until(b_sees_its_box, 5.0)
    b.tello.land()
    assert a.tello.query_battery() > 0 and b.tello.query_battery() > 0


def test_clean_shutdown_leaves_no_thread_or_port_behind():
    import socket
    import threading

    from tello_fixtures import start_rig, stop_rig

    rig = start_rig(host="127.0.0.6")
    rig.tello.streamon()
    reader = rig.tello.get_frame_read()
    assert rig.wait_until(lambda: reader.frame.shape == (720, 960, 3), 3.0)
    rig.tello.streamoff()  # djitellopy's reader now blocks in decode, holding 11111
    stop_rig(rig)
    names = [t.name for t in threading.enumerate()]
    assert not [n for n in names if n.startswith("mock-tello-127.0.0.6")], names
    for addr in (("127.0.0.6", 9889), ("", 11111)):  # both free again
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(addr)
        finally:
            s.close()


@pytest.mark.quiet
def test_video_settings_apply_setresolution_setfps_setbitrate(tello_rig):
    from djitellopy import Tello

    tello, mock = tello_rig.tello, tello_rig.mock
    tello.set_video_resolution(Tello.RESOLUTION_480P)
    tello.set_video_fps(Tello.FPS_15)
    tello.set_video_bitrate(Tello.BITRATE_2MBPS)
    tello.streamon()
    reader = tello.get_frame_read()
    assert tello_rig.wait_until(lambda: reader.frame.shape == (480, 640, 3), 5.0)
    n0 = mock.stats.video_frames
    time.sleep(1.0)
    assert 13 <= mock.stats.video_frames - n0 <= 17  # 15 fps
    tello.set_video_resolution(Tello.RESOLUTION_720P)  # mid-stream: a new IDR with the new size
    tello.set_video_fps(Tello.FPS_30)
    assert tello_rig.wait_until(lambda: reader.frame.shape == (720, 960, 3), 3.0)
    tello.set_wifi_credentials("lab", "secret")  # accepted, nothing to reboot
    tello.connect_to_wifi("lab", "secret")
