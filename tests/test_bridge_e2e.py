"""Simulated Motive -> bridge -> Zenoh -> pose source, over real sockets on loopback."""

from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest

from mocap import natnet as nn
from mocap import wire
from mocap.bridge import Bridge
from mocap.pose_source import PoseSource
from sim.motive import MotiveFaults, SimulatedMotive
from test_mocap_helpers import quat_from_euler, wait_until, zenoh_endpoint

MOTIVE_ADDR = "127.0.0.10"
BRIDGE_ADDR = "127.0.0.11"

TELLO = ((1.25, -0.5, 0.9), quat_from_euler(0.1, -0.2, 2.0))
BOX = ((3.0, 1.5, 0.35), quat_from_euler(0.0, 0.0, -0.7))


class Rig:
    def __init__(self, poses=None, *, bitstream="3.0", up_axis="y", rate_hz=240.0, faults=None,
                 bridge_bitstream=None, echo_interval=0.2, status_interval=0.25):
        self.poses_value = {"tello1": TELLO, "box": BOX}
        self.motive = SimulatedMotive(poses or (lambda: self.poses_value), address=MOTIVE_ADDR,
                                      rate_hz=rate_hz, bitstream=bitstream, up_axis=up_axis, faults=faults)
        self.endpoint = zenoh_endpoint(BRIDGE_ADDR)
        self.up_axis = up_axis
        self.bridge_kw = dict(local_address=BRIDGE_ADDR, data_port=0, zenoh_listen=[self.endpoint],
                              zenoh_connect=[], up_axis=up_axis, bitstream=bridge_bitstream,
                              echo_interval=echo_interval, status_interval=status_interval)

    def __enter__(self):
        self.motive.start()
        self.bridge = Bridge(MOTIVE_ADDR, command_port=self.motive.command_address[1], **self.bridge_kw).start()
        self.source = PoseSource(None, listen=[], connect=[self.endpoint], stale_after=0.1)
        return self

    def __exit__(self, *exc):
        self.source.close()
        self.bridge.stop()
        self.motive.stop()


def f32(v):
    return np.array(v, dtype=np.float32).astype(float)


def same_rotation(q1, q2, tol=1e-6):
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


@pytest.mark.parametrize("bitstream,up_axis", [("3.0", "y"), ("4.1", "y"), ("3.0", "z"), ("4.1", "z")])
def test_poses_arrive_in_the_world_frame(bitstream, up_axis):
    with Rig(bitstream=bitstream, up_axis=up_axis) as rig:
        src = rig.source
        for name, (pos, quat) in (("tello1", TELLO), ("box", BOX)):
            pose = src.wait_for(name, 5.0)
            assert pose is not None, f"no pose of {name}"
            assert pose.name == name and pose.tracking_valid
            np.testing.assert_allclose(pose.position, f32(pos), rtol=0, atol=1e-6)
            assert same_rotation(pose.orientation, f32(quat))
            assert bool(pose.flags & wire.FLAG_FROM_YUP) == (up_axis == "y")
        first = src.latest("tello1").frame_number
        later = src.wait_for("tello1", 2.0, newer_than=first + 20)
        assert later is not None
        assert src.age("tello1") < 0.1 and not src.is_stale("tello1")
        assert rig.bridge.client.version == nn.version_tuple(bitstream)
        assert rig.bridge.client.stats.malformed == 0


def test_moving_body_and_status_health():
    t0 = time.monotonic()

    def poses():
        t = time.monotonic() - t0
        return {"tello1": ((0.5 * t, 0.0, 1.0), quat_from_euler(0, 0, 0.3 * t))}

    with Rig(poses, rate_hz=240.0) as rig:
        src = rig.source
        assert src.wait_for("tello1", 5.0)
        time.sleep(1.0)
        p = src.latest("tello1")
        # the pose is fresh: position matches the motion within a few frames' worth
        t_now = time.monotonic() - t0
        assert abs(p.position[0] - 0.5 * t_now) < 0.05
        assert wait_until(lambda: src.status is not None and src.status["clock_synced"]
                          and src.status["frame_rate"], 3.0)
        time.sleep(0.3)
        st = src.status
        assert st["connected"] and st["bitstream"] == "3.0" and st["up_axis"] == "y"
        assert 180 < st["frame_rate"] < 300
        assert st["malformed_datagrams"] == 0 and st["dropped_frames"] == 0
        # the simulated system latency is 4 ms; receipt adds a little on loopback
        assert 3.5 < st["latency_ms"]["p50"] < 20
        assert st["server_latency_ms"]["p50"] == pytest.approx(4.0, abs=0.2)
        assert "tello1" in st["bodies"]
        # capture time is the exposure, a few ms before the bridge sent it
        age = src.capture_age("tello1")
        assert 0.0 < age < 0.5


def test_tracking_lost_is_flagged_then_recovers():
    with Rig() as rig:
        src = rig.source
        assert src.wait_for("tello1", 5.0)
        rig.motive.lose_tracking(0.4, ["tello1"])
        assert wait_until(lambda: not src.latest("tello1").tracking_valid, 1.0)
        assert src.is_stale("tello1")            # not tracked counts as stale
        assert src.latest("box").tracking_valid  # the other body is unaffected
        assert wait_until(lambda: src.latest("tello1").tracking_valid, 2.0)
        assert not src.is_stale("tello1")


def test_dropped_and_malformed_datagrams_are_counted_and_skipped():
    with Rig(faults=MotiveFaults(drop_frames=0.2, jitter_ms=1.0, seed=3)) as rig:
        src = rig.source
        assert src.wait_for("tello1", 5.0)
        # garbage at the bridge's NatNet sockets
        bad = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        bad.bind((MOTIVE_ADDR, 0))
        target = rig.bridge.client.command_address
        frame = nn.pack_frame(nn.FrameOfData(frame_number=1), (3, 0))
        garbage = [b"\x07\x00", frame[:-3], b"\x07\x00" + struct.pack("<H", 10) + b"\xff" * 10,
                   frame[:16] + struct.pack("<i", 10_000) + frame[20:]]
        for g in garbage:
            bad.sendto(g, target)
        bad.close()
        assert wait_until(lambda: rig.bridge.client.stats.malformed >= len(garbage), 2.0)
        before = src.latest("tello1").frame_number
        assert src.wait_for("tello1", 2.0, newer_than=before + 10)      # still flowing
        assert wait_until(lambda: (src.status or {}).get("malformed_datagrams", 0) >= len(garbage), 3.0)
        st = src.status
        assert st["malformed_datagrams"] >= len(garbage)
        assert st["dropped_frames"] >= 1


def test_new_body_is_named_after_a_model_refresh():
    with Rig() as rig:
        src = rig.source
        assert src.wait_for("tello1", 5.0)
        assert src.latest("goal2") is None
        rig.poses_value = {**rig.poses_value, "goal2": ((0.0, 2.0, 0.5), (0.0, 0.0, 0.0, 1.0))}
        pose = src.wait_for("goal2", 3.0)
        assert pose is not None and pose.position == pytest.approx((0.0, 2.0, 0.5))
        assert rig.bridge.client.stats.model_updates >= 2
        assert rig.bridge.client.names[pose.id] == "goal2"


def test_requested_bitstream_is_used():
    with Rig(bitstream="4.1", bridge_bitstream="3.0") as rig:
        assert rig.source.wait_for("tello1", 5.0)
        assert wait_until(lambda: rig.bridge.client.version == (3, 0), 2.0)
        n = rig.bridge.client.stats.frames
        assert wait_until(lambda: rig.bridge.client.stats.frames > n + 20, 2.0)


def test_pose_goes_stale_when_motive_stops():
    with Rig() as rig:
        src = rig.source
        assert src.wait_for("tello1", 5.0)
        rig.motive.stop()
        time.sleep(0.3)
        assert src.age("tello1") > 0.2
        assert src.is_stale("tello1")
        report = src.staleness()
        assert report["tello1"]["stale"] and report["tello1"]["age"] > 0.2
        assert src.is_stale("nobody") and src.age("nobody") is None


def test_bridge_and_pose_source_share_one_session():
    """In-process use (the flight's --sim mode): one Zenoh session for both."""
    from mocap.zenoh_config import open_session

    session = open_session(None, listen=[], connect=[])
    motive = SimulatedMotive(lambda: {"tello1": TELLO}, address=MOTIVE_ADDR, rate_hz=120).start()
    try:
        with Bridge(MOTIVE_ADDR, command_port=motive.command_address[1], local_address=BRIDGE_ADDR,
                    data_port=0, session=session) as bridge, PoseSource(session) as source:
            pose = source.wait_for("tello1", 5.0)
            assert pose is not None and pose.position == pytest.approx(TELLO[0], abs=1e-6)
            assert bridge.session is session
        assert not session.is_closed()      # neither closed a session it did not open
    finally:
        motive.stop()
        session.close()
