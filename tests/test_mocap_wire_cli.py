"""The pose payload and keys, and the bridge's command line (`python -m mocap`,
`tello-npe bridge`) run as a real process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mocap import wire
from mocap.pose_source import PoseSource
from sim.motive import SimulatedMotive
from test_mocap_helpers import zenoh_endpoint

REPO = Path(__file__).resolve().parents[1]
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)  # a non-finite pose is refused (below)


@given(rid=st.integers(-(2**31), 2**31 - 1), frame=st.integers(0, 2**32 - 1), t=st.integers(-(2**63), 2**63 - 1),
       pos=st.tuples(f32, f32, f32), q=st.tuples(f32, f32, f32, f32), flags=st.integers(0, 7))
def test_pose_payload_round_trip(rid, frame, t, pos, q, flags):
    pose = wire.Pose("tello1", rid, frame, t, pos, q, flags)
    data = wire.encode_pose(pose)
    assert len(data) == wire.POSE_SIZE == 48
    assert wire.decode_pose(data, "tello1") == pose
    assert pose.tracking_valid == bool(flags & 1)


def test_pose_payload_is_strict():
    good = wire.encode_pose(wire.Pose("a", 1, 2, 3, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
    with pytest.raises(wire.WireError, match="48 bytes"):
        wire.decode_pose(good[:-1])
    with pytest.raises(wire.WireError, match="version 2"):
        wire.decode_pose(b"\x02" + good[1:])
    with pytest.raises(wire.WireError, match="reserved"):
        wire.decode_pose(good[:1] + b"\x80" + good[2:])
    with pytest.raises(wire.WireError):
        wire.encode_pose(wire.Pose("a", 1, 2, 3, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0x40))


def test_keys():
    assert wire.pose_key("tello1") == "mocap/rigid_bodies/tello1/pose"
    assert wire.pose_key("my body/1*") == "mocap/rigid_bodies/my_body_1_/pose"
    assert wire.name_from_key("mocap/rigid_bodies/box/pose") == "box"
    with pytest.raises(wire.WireError):
        wire.name_from_key("mocap/status")
    assert wire.decode_status(wire.encode_status({"frame_rate": 240.0}))["frame_rate"] == 240.0
    with pytest.raises(wire.WireError):
        wire.decode_status(b"{")


def _env():
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))


@pytest.mark.parametrize("command", [[sys.executable, "-m", "mocap"],
                                     [sys.executable, "-m", "tello_npe", "bridge"]])
def test_bridge_command_line_end_to_end(command):
    poses = {"tello1": ((0.5, 1.5, 1.0), (0.0, 0.0, 0.0, 1.0))}
    ep = zenoh_endpoint("127.0.0.15")
    with SimulatedMotive(lambda: poses, address="127.0.0.10", rate_hz=120) as motive:
        proc = subprocess.Popen(
            command + ["--server", "127.0.0.10", "--command-port", str(motive.command_address[1]),
                       "--local-address", "127.0.0.15", "--data-port", "0", "--zenoh-listen", ep,
                       "--zenoh-connect", "none", "--up-axis", "y", "--duration", "4",
                       "--status-interval", "0.5"],
            cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            with PoseSource(None, listen=[], connect=[ep]) as source:
                pose = source.wait_for("tello1", 8.0)
                assert pose is not None and pose.position == pytest.approx((0.5, 1.5, 1.0))
            out, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 0, out
    assert "[bridge] connected=True bitstream=3.0" in out and "tello1" in out


def test_bridge_help_lists_the_flags():
    out = subprocess.run([sys.executable, "-m", "mocap", "--help"], cwd=REPO, env=_env(),
                         capture_output=True, text=True, check=True).stdout
    for flag in ("--server", "--multicast", "--zenoh", "--up-axis", "--local-address", "--bitstream"):
        assert flag in out
    r = subprocess.run([sys.executable, "-m", "mocap", "--server", "127.0.0.10", "--zenoh", "/no/such.json5"],
                       cwd=REPO, env=_env(), capture_output=True, text=True)
    assert r.returncode == 1 and "no/such.json5" in r.stdout


def test_mocap_stands_alone():
    """mocap imports nothing of tello_npe or sim (it runs on the Motive PC by itself)."""
    code = ("import sys, mocap.natnet, mocap.client, mocap.wire, mocap.frames, mocap.pcapng, mocap.bridge, "
            "mocap.pose_source, mocap.zenoh_config, mocap.bench, mocap.__main__\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('tello_npe', 'sim'))\n"
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=_env(), capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
