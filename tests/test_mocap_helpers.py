"""Shared helpers for the mocap tests (not a test module)."""

from __future__ import annotations

import math
import socket
import time


def free_port(address: str, kind=socket.SOCK_STREAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind((address, 0))
    port = s.getsockname()[1]
    s.close()
    return port


def zenoh_endpoint(address: str = "127.0.0.11") -> str:
    return f"tcp/{address}:{free_port(address)}"


def quat_from_euler(roll: float, pitch: float, yaw: float) -> tuple:
    """xyzw for R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def wait_until(pred, timeout: float, step: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


def test_the_wire_refuses_a_non_finite_pose_both_ways():
    import struct

    import pytest

    from mocap import wire

    pose = wire.Pose("tello1", 1, 7, 0, (math.nan, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0), 0)
    with pytest.raises(wire.WireError, match="non-finite pose"):
        wire.encode_pose(pose)
    good = wire.encode_pose(wire.Pose("tello1", 1, 7, 0, (1.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0), 0))
    bad = bytearray(good)
    bad[-28:-24] = struct.pack("<f", math.inf)  # x, the first of the payload's seven trailing float32
    with pytest.raises(wire.WireError, match="non-finite pose"):
        wire.decode_pose(bytes(bad), "tello1")
