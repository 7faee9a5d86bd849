"""The simulated Motive speaks NatNet over real UDP: requests, answers, frames, faults."""

from __future__ import annotations

import argparse
import socket
import struct
import time

import pytest

from mocap import natnet as nn
from mocap.frames import world_to_yup
from sim.motive import MotiveFaults, SimulatedMotive, add_motive_arguments, motive_from_args

ADDR = "127.0.0.14"
POSES = {"tello1": ((1.0, 2.0, 0.75), (0.0, 0.0, 0.38268343, 0.92387953)),
         "box": ((3.0, -1.0, 0.25), (0.0, 0.0, 0.0, 1.0))}


class Peer:
    """A bare NatNet client socket, to talk to the simulated Motive directly."""

    def __init__(self, motive):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((ADDR, 0))
        self.sock.settimeout(2.0)
        self.server = motive.command_address

    def send(self, data: bytes):
        self.sock.sendto(data, self.server)

    def recv_until(self, mid: int, version=(3, 0), timeout=2.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            data, _ = self.sock.recvfrom(65536)
            if nn.message_id(data) == mid:
                return nn.parse(data, version), data
        raise AssertionError(f"no message {mid}")

    def close(self):
        self.sock.close()


@pytest.fixture
def motive():
    m = SimulatedMotive(lambda: POSES, address=ADDR, rate_hz=120, bitstream="4.1")
    m.start()
    yield m
    m.stop()


def test_handshake_models_echo_and_frames(motive):
    peer = Peer(motive)
    try:
        peer.send(nn.pack_connect())
        info, _ = peer.recv_until(nn.NAT_SERVERINFO)
        assert info.application == "Motive" and info.bitstream == (4, 1)
        assert info.clock_frequency == motive.clock_frequency and info.multicast is False
        frame, raw = peer.recv_until(nn.NAT_FRAMEOFDATA, (4, 1))
        assert len(raw) == len(nn.pack_frame(frame, (4, 1)))
        peer.send(nn.pack_request_model_definitions())
        defs, _ = peer.recv_until(nn.NAT_MODELDEF, (4, 1))
        names = defs.names_by_id()
        assert sorted(names.values()) == ["box", "tello1"]
        by_name = {names[rb.id]: rb for rb in frame.rigid_bodies}
        for name, (p, q) in POSES.items():
            yp, yq = world_to_yup(p, q)          # Motive streams y-up by default
            assert by_name[name].position == pytest.approx(yp)
            assert by_name[name].orientation == pytest.approx(yq)
            assert by_name[name].tracking_valid
        t0 = time.monotonic_ns()
        peer.send(nn.pack_echo_request(t0))
        echo, _ = peer.recv_until(nn.NAT_ECHORESPONSE)
        assert echo.client_stamp == t0
        now_ticks = motive.ticks()
        assert 0 <= now_ticks - echo.server_stamp < motive.clock_frequency     # within a second
        # the frame's stamps: exposure, then receipt, then transmit
        assert frame.stamp_camera_mid_exposure < frame.stamp_data_received < frame.stamp_transmit
        peer.send(nn.pack_request("FrameRate"))
        resp, _ = peer.recv_until(nn.NAT_RESPONSE)
        assert struct.unpack("<f", resp.payload)[0] == 120.0
        peer.send(nn.pack_request("Bitstream,3.0"))
        resp, _ = peer.recv_until(nn.NAT_RESPONSE)
        assert struct.unpack("<i", resp.payload)[0] == 0
        frame3, raw3 = peer.recv_until(nn.NAT_FRAMEOFDATA, (3, 0))
        assert frame3.frame_number > frame.frame_number
        peer.send(nn.pack_request("NoSuchCommand"))
        peer.recv_until(nn.NAT_UNRECOGNIZED_REQUEST)
        peer.send(b"\x07\x00\x05\x00abc")            # malformed: answered, not fatal
        peer.recv_until(nn.NAT_UNRECOGNIZED_REQUEST)
        peer.send(nn.pack_disconnect())
        time.sleep(0.1)
        assert motive.stats.requests["Connect"] == 1
    finally:
        peer.close()


def test_rate_is_kept():
    m = SimulatedMotive(lambda: POSES, address=ADDR, rate_hz=240).start()
    peer = Peer(m)
    try:
        peer.send(nn.pack_connect())
        peer.recv_until(nn.NAT_SERVERINFO)
        first, _ = peer.recv_until(nn.NAT_FRAMEOFDATA)
        t = time.monotonic()
        n = 0
        while time.monotonic() - t < 0.5:
            peer.recv_until(nn.NAT_FRAMEOFDATA)
            n += 1
        assert 90 < n < 150          # 240 Hz for 0.5 s, on a shared machine
    finally:
        peer.close()
        m.stop()


def test_z_up_streams_world_poses_and_faults():
    m = SimulatedMotive(lambda: POSES, address=ADDR, rate_hz=240, up_axis="z",
                        faults=MotiveFaults(drop_frames=0.5, seed=1, tracking_lost_ms=200,
                                            tracking_lost_bodies=("tello1",)))
    m.start()
    peer = Peer(m)
    try:
        peer.send(nn.pack_connect())
        peer.recv_until(nn.NAT_SERVERINFO)
        frames = [peer.recv_until(nn.NAT_FRAMEOFDATA)[0] for _ in range(20)]
        ids = [f.frame_number for f in frames]
        assert ids == sorted(ids) and ids[-1] - ids[0] > len(ids)       # gaps: frames were dropped
        rb = {r.id: r for r in frames[0].rigid_bodies}
        names = {v: k for k, v in m.body_ids.items()}
        assert not rb[m.body_ids["tello1"]].tracking_valid              # lost at start, for 200 ms
        assert rb[m.body_ids["box"]].tracking_valid
        assert rb[m.body_ids["box"]].position == pytest.approx(POSES["box"][0])   # z-up: as given
        time.sleep(0.3)
        later = peer.recv_until(nn.NAT_FRAMEOFDATA)[0]
        assert all(r.tracking_valid for r in later.rigid_bodies)
        assert m.stats.frames_dropped > 0 and names
    finally:
        peer.close()
        m.stop()


def test_faults_from_profile_section():
    assert MotiveFaults.from_dict({"drop_frames": 0.1, "jitter_ms": 2}).drop_frames == 0.1
    with pytest.raises(ValueError, match="unknown key 'drop'"):
        MotiveFaults.from_dict({"drop": 0.1})
    with pytest.raises(ValueError, match="drop_frames"):
        MotiveFaults.from_dict({"drop_frames": 2})
    assert MotiveFaults.from_dict({"tracking_lost_bodies": ["box"]}).tracking_lost_bodies == ("box",)


@pytest.mark.parametrize("section, message", [
    ({"drop_frame": 0.1}, "p.toml: [motive] unknown key 'drop_frame' (did you mean 'drop_frames'?)"),
    ({"drop_frames": 1.5}, "p.toml: [motive] key 'drop_frames' must be within 0..1, got 1.5"),
    ({"drop_frames": float("nan")}, "p.toml: [motive] key 'drop_frames' must be a finite number, got nan"),
    ({"jitter_ms": -1}, "p.toml: [motive] key 'jitter_ms' must be within 0..1000 ms, got -1"),
    ({"jitter_ms": float("inf")}, "p.toml: [motive] key 'jitter_ms' must be a finite number, got inf"),
    ({"tracking_lost_ms": 9e4}, "p.toml: [motive] key 'tracking_lost_ms' must be within 0..60000 ms, got 90000.0"),
    ({"tracking_lost_after_s": -2}, "p.toml: [motive] key 'tracking_lost_after_s' must be within 0..3600 s, got -2"),
    ({"tracking_lost_bodies": "box"}, "p.toml: [motive] key 'tracking_lost_bodies' must be a list of strings"),
    ({"seed": 1.0}, "p.toml: [motive] key 'seed' must be a whole number, got 1.0"),
])
def test_bad_motive_faults_name_the_source_and_key(section, message):
    with pytest.raises(ValueError) as e:
        MotiveFaults.from_dict(section, "p.toml")
    assert str(e.value).startswith(message)


def test_launcher_flags():
    parser = argparse.ArgumentParser()
    add_motive_arguments(parser)
    assert motive_from_args(parser.parse_args([]), lambda: POSES) is None
    args = parser.parse_args(["--motive", "--motive-port", "0", "--motive-address", ADDR, "--motive-rate", "240",
                              "--motive-bitstream", "4.1", "--motive-up-axis", "z", "--motive-drop", "0.1"])
    m = motive_from_args(args, lambda: POSES)
    assert (m.rate_hz, m.version, m.up_axis, m.faults.drop_frames) == (240.0, (4, 1), "z", 0.1)
    with m:
        assert m.command_address[0] == ADDR
